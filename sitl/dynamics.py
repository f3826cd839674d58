"""Rigid-body quadrotor dynamics at 1 kHz: :class:`Quad`, the Python view of one
airframe row, which a test, a tool or a :class:`sitl.commander.vehicle.Vehicle` holds.

The physics (RK4 on a unit quaternion, exact first-order motor lag, Eq. 4's forces,
drag, the floor z = 0) is :mod:`sitl.fw.physics`. NED world, FRD body, quaternion
body to NED ``(w, x, y, z)``; :attr:`Quad.state` is Eq. 6's 12-state, ZYX Euler angles.
"""

from __future__ import annotations

import math
from typing import Sequence

from mavform.core import jit, rotations
from mavform.core.jit import field
from mavform.core.model import QuadParams
from sitl import fw
from sitl.fw import physics


class Quad(jit.Row):
    """One quadrotor's airframe (the *true* parameters, which the controller may not
    know).

    Parameters
    ----------
    params : QuadParams
    motor_tau : float
        Motor time constant (s), default 0.02.
    drag : float
        Linear drag coefficient (N s/m) on the velocity relative to the air.
    position : 3 floats
        Start position (NED, m); z = 0 is on the ground.
    yaw : float
        Start heading (rad).
    array, row :
        The airframe record array and row to live in (default: its own).

    Attributes (views of the row)
    ----------
    pos, vel (NED m, m/s); q (body-to-NED quaternion); omega (body rates, rad/s);
    sigma (rotor spin rates, rad/s); thrust_scale (per-motor thrust factor, 1 =
    healthy); ext_force (extra NED force, N); wind (air velocity, NED m/s, for the
    drag); on_ground; impact_speed (downward speed at the last touchdown, m/s);
    specific_force (what an accelerometer feels, body FRD, m/s^2; [0, 0, -g] at rest);
    turbulence (the gust on top of the wind, NED m/s); volt_scale (the battery's
    factor on commanded speeds). The other effects: :class:`sitl.disturbances.Effects`.
    """

    DTYPE = physics.AIRFRAME
    MODULES = fw.MODULES
    pos = field("pos")
    q = field("q")
    vel = field("vel")
    omega = field("omega")
    sigma = field("sigma")
    specific_force = field("sf")
    thrust_scale = field("thrust_scale")
    ext_force = field("ext_force")
    wind = field("wind")
    turbulence = field("turb")
    volt_scale = field("volt_scale")
    on_ground = field("on_ground", bool)
    impact_speed = field("impact_speed")
    motor_tau = field("motor_tau")
    drag = field("drag")

    def __init__(self, params: QuadParams = QuadParams(), motor_tau: float = 0.02,
                 drag: float = 0.0, position: Sequence[float] = (0.0, 0.0, 0.0),
                 yaw: float = 0.0, array=None, row: int = 0):
        if not (math.isfinite(motor_tau) and motor_tau > 0):
            raise ValueError(f"motor_tau must be > 0 s, got {motor_tau!r}")
        if not (math.isfinite(drag) and drag >= 0):
            raise ValueError(f"drag must be >= 0 N s/m, got {drag!r}")
        pos = [float(v) for v in position]
        if pos[2] > 0.0:
            raise ValueError(f"start position is below the ground (z = {pos[2]} > 0)")
        self._bind(array, row)
        self.params = params
        r = self.record
        r["motor_tau"], r["drag"] = float(motor_tau), float(drag)
        r["lag_dt"] = math.nan
        r["pos"] = pos
        r["vel"] = r["omega"] = r["sigma"] = r["ext_force"] = r["wind"] = 0.0
        r["q"] = rotations.quat_from_euler(float(yaw), 0.0, 0.0)
        r["thrust_scale"] = r["kf_scale"] = r["km_scale"] = r["tau_scale"] = r["ge"] = 1.0
        r["volt_scale"] = 1.0
        r["sig_noise"] = r["turb"] = r["com"] = 0.0
        r["aero_on"] = r["ground_on"] = 0
        r["on_ground"] = pos[2] >= 0.0
        r["impact_speed"] = 0.0
        r["sf"] = (0.0, 0.0, -params.g)

    @property
    def params(self) -> QuadParams:
        """The true airframe; assigning one (a payload dropped) changes the row."""
        return self._params

    @params.setter
    def params(self, p: QuadParams) -> None:
        self._params = p
        r = self.record
        r["m"], r["J"], r["kF"], r["kM"], r["l"], r["g"] = (p.m, (p.J1, p.J2, p.J3), p.kF, p.kM,
                                                            p.l, p.g)
        r["alpha"], r["beta"] = p.alpha, p.beta

    @property
    def euler(self) -> tuple[float, float, float]:
        """(yaw, pitch, roll) in rad."""
        return rotations.euler_from_quat(tuple(self.q.tolist()))

    @property
    def state(self) -> list[float]:
        """The 12-element state of Eq. 6."""
        return [*self.pos.tolist(), *self.euler, *self.vel.tolist(), *self.omega.tolist()]

    def set_state(self, x: Sequence[float]) -> None:
        """Set position, attitude, velocity and rates from a 12-element state."""
        x = [float(v) for v in x]
        if len(x) != 12 or not all(math.isfinite(v) for v in x):
            raise ValueError("state must be 12 finite numbers")
        self.pos = x[0:3]
        self.q = rotations.quat_from_euler(x[3], x[4], x[5])
        self.vel = x[6:9]
        self.omega = x[9:12]
        self.on_ground = x[2] >= 0.0 and x[8] >= 0.0

    def set_hover(self, position: Sequence[float], yaw: float = 0.0) -> None:
        """Put the vehicle in hover at ``position`` with rotors at hover speed."""
        self.set_state([*position, yaw, 0, 0, 0, 0, 0, 0, 0, 0])
        self.sigma = self.params.hover_sigma
        self.on_ground = False

    def step(self, sigma_cmd: Sequence[float], dt: float = 0.001) -> None:
        """Advance by ``dt`` (s) with commanded rotor spin rates (rad/s, 4)."""
        c = [float(v) for v in sigma_cmd]
        jit.call(physics.integrate, self._arg, self._i, c[0], c[1], c[2], c[3], float(dt))
