"""The companion-side controller: the paper's 1 kHz LQR beside a MAVLink autopilot.

Functional core, no I/O: the shell (:mod:`mavform.cli.companion`) reads the
autopilot's telemetry, hands each message's numbers to these objects, steps them
on the absolute deadlines of a :class:`mavform.core.rt.RealTimeLoop`, and sends what
they return. The per-tick methods work on plain floats and preallocated lists (no
numpy, nothing that grows); only transient floats and small tuples are created.

* :class:`TimeOffset` maps the autopilot's boot time (``time_usec`` of its
  messages) to the companion's clock: the minimum of ``t_received - t_sample``
  over the samples (the least-delayed one), allowed to creep up slowly so that
  a clock drift or a link that got slower is followed.
* :class:`StatePredictor` keeps the latest state samples (ODOMETRY, or ATTITUDE +
  LOCAL_POSITION_NED; HIGHRES_IMU) and predicts the 12-state vector of the paper
  to any instant between samples: position and velocity with the measured
  acceleration (IMU specific force rotated to NED plus gravity) or constant
  velocity, attitude with constant body rates through the Euler-rate map.
* :class:`ReferenceManager` turns the target (a fixed ``--hold`` point, a step,
  or the POSITION_TARGET_LOCAL_NED the autopilot echoes from the ground station)
  into a flyable 1 kHz reference with :class:`mavform.flight.shaping.ReferenceShaper`,
  and holds the reference on the vehicle until the companion is engaged, so the
  hand-over is bumpless.
* :class:`CompanionController` runs :class:`mavform.flight.control.LQRController` and
  gives its result in one of two forms (:data:`OUTPUTS`):

  ``motors``
      SET_ACTUATOR_CONTROL_TARGET group 0: the four integer motor commands of the
      paper's mixer as ``mu / mu_max`` in [0, 1], motors 1-4 in the order of the
      mixer matrix (PAPER.md, Eq. 4). PX4 <= 1.13 had this message (where group 0
      meant roll/pitch/yaw/thrust *control inputs*, not motors, unless a
      pass-through mixer was loaded); PX4 >= 1.14 ignores it. The simulator
      accepts it with MFM_EXT_CTRL = 1.
  ``rates``
      SET_ATTITUDE_TARGET, type_mask 128 (attitude ignored): body rates (rad/s,
      FRD) and normalised collective thrust in [0, 1], which stock PX4 >= 1.14
      flies in OFFBOARD. Derivation below.
* :class:`FlightMetrics` records the tracking error at 50 Hz into preallocated
  arrays and summarises it per target segment (hover error, step settling).

Rates from the same LQR design
------------------------------
The LQR's torque rows are ``tau_i = -sum_j K_ij xc_j``; each has a body-rate
column ``K_i,w_i`` (``K[0, 9]``, ``K[1, 10]``, ``K[2, 11]``: 0.259, 0.259, 0.098
N m s/rad for the paper's gains). Let the autopilot's rate loop be the
proportional loop those columns define, ``tau_i = -K_i,w_i (w_i - w_cmd_i)``.
Equating it with the LQR row and solving for the rate command gives::

    w_cmd_i = w_i + tau_i / K_i,w_i  =  -(sum over j != w_i of K_ij xc_j) / K_i,w_i

(the measured ``w_i`` cancels: the command depends only on the position,
velocity, attitude and integral errors, and on the reference yaw rate). With
that inner loop the closed loop is *exactly* the full-state LQR: this is what
the simulator's rate mode does (it flies rates with the same K columns). A PX4
rate controller is stiffer than this P loop; the design is then the cascade
"outer LQR -> rate command, fast inner rate loop" whose outer loop is the LQR
with the rate states eliminated (singular perturbation), which keeps the LQR's
position, velocity and attitude poles as long as the inner loop is several times
faster than the attitude poles (~5 rad/s for the paper's gains; PX4's rate loop
is ~20-50 rad/s). Thrust: the LQR's collective thrust ``u4`` (N, with tilt
compensation and acceleration feed-forward) normalised with the hover thrust,
``thrust = u4 * hover_thrust / (m g)``, where ``hover_thrust`` is PX4's
MPC_THR_HOVER (read from the autopilot when it has it) or, by default,
``m g / max_thrust`` of the model, i.e. ``thrust = u4 / max_thrust`` -- the
simulator's convention.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Sequence

from mavform.core import rotations
from mavform.core.model import QuadParams
from mavform.flight.control import GainSet, IntegralConfig, LQRController, Reference
from mavform.flight.shaping import ReferenceShaper, ShapingLimits

__all__ = [
    "OUTPUTS",
    "CompanionController",
    "FlightMetrics",
    "ReferenceManager",
    "StatePredictor",
    "TimeOffset",
    "parse_position_target",
    "rate_gains",
]

#: Output forms of :class:`CompanionController`.
OUTPUTS = ("motors", "rates")

# MAV_FRAME values of ODOMETRY's frame_id / child_frame_id that we understand.
_FRAME_LOCAL_NED = 1
_FRAME_BODY_NED = 8
_FRAME_BODY_OFFSET_NED = 9
_FRAME_BODY_FRD = 12
_FRAME_LOCAL_FRD = 20
_LOCAL_FRAMES = (_FRAME_LOCAL_NED, _FRAME_LOCAL_FRD)
_BODY_FRAMES = (_FRAME_BODY_FRD, _FRAME_BODY_NED, _FRAME_BODY_OFFSET_NED)

_TWO_PI = 2.0 * math.pi


def rate_gains(gains: GainSet) -> tuple[float, float, float]:
    """The LQR's body-rate gains ``K[0, 9], K[1, 10], K[2, 11]`` (N m s/rad).

    Raises ValueError when one is not positive: the rate form divides by them.
    """
    K = gains.K
    kr = (float(K[0, 9]), float(K[1, 10]), float(K[2, 11]))
    for name, v in zip(("K[0,9] (w1)", "K[1,10] (w2)", "K[2,11] (w3)"), kr):
        if not (math.isfinite(v) and v > 1e-9):
            raise ValueError(f"gain set {gains.name!r}: rate output needs a positive body-rate "
                             f"gain {name}, got {v:g}")
    return kr


class TimeOffset:
    """Map a remote clock (the autopilot's boot time, s) to the local clock.

    ``offset`` is the least observed ``t_local_received - t_remote`` (the least
    delayed sample), so the mapped time of a sample is when it would have arrived
    over the fastest path. Between samples the estimate creeps up by ``creep``
    (s per s, default 200 ppm) so that a drifting clock or a slower link is
    followed; a sample with a smaller delay pulls it down at once. A jump larger
    than ``reset_s`` (the autopilot rebooted, a simulator restarted) resets it.
    """

    __slots__ = ("creep", "offset", "reset_s", "_t_last")

    def __init__(self, creep: float = 2e-4, reset_s: float = 1.0):
        self.creep = float(creep)
        self.reset_s = float(reset_s)
        self.offset = math.nan
        self._t_last = math.nan

    @property
    def valid(self) -> bool:
        return self.offset == self.offset

    def update(self, t_local: float, t_remote: float) -> float:
        """Feed one sample (receive time, sample time); returns its local time."""
        d = t_local - t_remote
        off = self.offset
        if off != off or abs(d - off) > self.reset_s:
            off = d
        else:
            off += self.creep * (t_local - self._t_last)
            if d < off:
                off = d
        self.offset = off
        self._t_last = t_local
        return t_remote + off

    def to_local(self, t_remote: float) -> float:
        return t_remote + self.offset


class StatePredictor:
    """The latest vehicle state, predicted to any instant (the paper's 12 states).

    Parameters
    ----------
    mode : str
        ``"imu"``: position and velocity follow the measured acceleration (the
        latest HIGHRES_IMU specific force, rotated to NED, plus gravity; constant
        velocity until an IMU sample arrives); ``"constant"``: constant velocity;
        ``"hold"``: no prediction (the last sample as it is). Attitude always
        follows the latest body rates, rates are held.
    g : float
        Gravity (m/s^2).
    max_predict : float
        Never extrapolate further than this (s); beyond it the state is frozen
        (and :meth:`age` tells the shell it is stale).

    Notes
    -----
    All ``on_*`` methods take the local receive time and the sample's remote
    time (s); the remote time is mapped to local time by a shared
    :class:`TimeOffset`. Angles in rad, NED, body FRD.
    """

    MODES = ("imu", "constant", "hold")

    def __init__(self, mode: str = "imu", g: float = 9.81, max_predict: float = 0.05):
        if mode not in self.MODES:
            raise ValueError(f"prediction mode must be one of {self.MODES}, got {mode!r}")
        self.mode = mode
        self.g = float(g)
        self.max_predict = float(max_predict)
        self.clock = TimeOffset()
        self.reset()

    def reset(self) -> None:
        nan = math.nan
        self.t_pos = nan      # local time of the position/velocity sample
        self.t_att = nan      # local time of the attitude/rates sample
        self.t_imu = nan
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.euler = [0.0, 0.0, 0.0]   # yaw, pitch, roll
        self.rates = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]     # NED acceleration from the IMU
        self.have_imu = False
        self.samples = {"odometry": 0, "attitude": 0, "local_position": 0, "imu": 0}
        self.rejected = 0

    # -------------------------------------------------------------- samples
    @property
    def ready(self) -> bool:
        """Both a position and an attitude sample have arrived."""
        return self.t_pos == self.t_pos and self.t_att == self.t_att

    def on_odometry(self, t_rx: float, t_sample: float, frame_id: int, child_frame_id: int,
                    pos: Sequence[float], q: Sequence[float], vel: Sequence[float],
                    rates: Sequence[float]) -> bool:
        """An ODOMETRY sample: position (frame_id LOCAL_NED/FRD), quaternion
        (w, x, y, z, body to local), velocity (in child_frame_id: local or body),
        body rates. Returns False (and ignores it) when it is not usable."""
        if frame_id not in _LOCAL_FRAMES:
            self.rejected += 1
            return False
        w, x, y, z = q[0], q[1], q[2], q[3]
        px, py, pz = pos[0], pos[1], pos[2]
        vx, vy, vz = vel[0], vel[1], vel[2]
        r0, r1, r2 = rates[0], rates[1], rates[2]
        if not math.isfinite(w + x + y + z + px + py + pz + vx + vy + vz + r0 + r1 + r2):
            self.rejected += 1
            return False
        n = w * w + x * x + y * y + z * z
        if abs(n - 1.0) > 0.01:
            self.rejected += 1
            return False
        if child_frame_id in _BODY_FRAMES:
            # Body velocity -> NED with R(q).
            a, b, c = vx, vy, vz
            vx = (1 - 2 * (y * y + z * z)) * a + 2 * (x * y - w * z) * b + 2 * (x * z + w * y) * c
            vy = 2 * (x * y + w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z - w * x) * c
            vz = 2 * (x * z - w * y) * a + 2 * (y * z + w * x) * b + (1 - 2 * (x * x + y * y)) * c
        elif child_frame_id not in _LOCAL_FRAMES:
            self.rejected += 1
            return False
        t = self.clock.update(t_rx, t_sample)
        yaw, pitch, roll = rotations.euler_from_quat((float(w), float(x), float(y), float(z)))
        self.t_pos = self.t_att = t
        p, v, e, r = self.pos, self.vel, self.euler, self.rates
        p[0], p[1], p[2] = px, py, pz
        v[0], v[1], v[2] = vx, vy, vz
        e[0], e[1], e[2] = yaw, pitch, roll
        r[0], r[1], r[2] = r0, r1, r2
        self.samples["odometry"] += 1
        return True

    def on_attitude(self, t_rx: float, t_sample: float, roll: float, pitch: float, yaw: float,
                    p: float, q: float, r: float) -> bool:
        """An ATTITUDE sample (rad, rad/s)."""
        t = self._store("attitude", t_rx, t_sample, self.euler, (yaw, pitch, roll),
                        self.rates, (p, q, r))
        if t is None:
            return False
        self.t_att = t
        return True

    def on_local_position(self, t_rx: float, t_sample: float, pos: Sequence[float],
                          vel: Sequence[float]) -> bool:
        """A LOCAL_POSITION_NED sample (m, m/s)."""
        t = self._store("local_position", t_rx, t_sample, self.pos, pos, self.vel, vel)
        if t is None:
            return False
        self.t_pos = t
        return True

    def _store(self, kind: str, t_rx: float, t_sample: float, a_dst: list, a: Sequence[float],
               b_dst: list, b: Sequence[float]) -> float | None:
        """Copy the two 3-vectors ``a`` and ``b`` of a ``kind`` sample into ``a_dst`` and
        ``b_dst`` and return its time on the vehicle clock; None (counted as rejected,
        nothing stored) when one of them is not finite."""
        a0, a1, a2, b0, b1, b2 = a[0], a[1], a[2], b[0], b[1], b[2]
        if not math.isfinite(a0 + a1 + a2 + b0 + b1 + b2):
            self.rejected += 1
            return None
        t = self.clock.update(t_rx, t_sample)
        a_dst[0], a_dst[1], a_dst[2] = a0, a1, a2
        b_dst[0], b_dst[1], b_dst[2] = b0, b1, b2
        self.samples[kind] += 1
        return t

    def on_imu(self, t_rx: float, t_sample: float, accel: Sequence[float]) -> bool:
        """A HIGHRES_IMU sample: specific force (m/s^2, body FRD)."""
        fx, fy, fz = accel[0], accel[1], accel[2]
        if not math.isfinite(fx + fy + fz):
            self.rejected += 1
            return False
        self.t_imu = self.clock.update(t_rx, t_sample)
        yaw, pitch, roll = self.euler
        cy, sy = math.cos(yaw), math.sin(yaw)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cr, sr = math.cos(roll), math.sin(roll)
        a = self.acc
        a[0] = cy * cp * fx + (cy * sp * sr - sy * cr) * fy + (cy * sp * cr + sy * sr) * fz
        a[1] = sy * cp * fx + (sy * sp * sr + cy * cr) * fy + (sy * sp * cr - cy * sr) * fz
        a[2] = -sp * fx + cp * sr * fy + cp * cr * fz + self.g
        self.have_imu = True
        self.samples["imu"] += 1
        return True

    # ------------------------------------------------------------ prediction
    def age(self, t: float) -> float:
        """Age (s) of the older of the position and attitude samples at local time ``t``
        (inf before both have arrived)."""
        tp, ta = self.t_pos, self.t_att
        if tp != tp or ta != ta:
            return math.inf
        return t - (tp if tp < ta else ta)

    def predict(self, t: float, out: list) -> None:
        """Write the 12-state estimate at local time ``t`` into ``out`` (a list of 12)."""
        p, v, e, w = self.pos, self.vel, self.euler, self.rates
        mode = self.mode
        hp = t - self.t_pos
        ha = t - self.t_att
        mp = self.max_predict
        if mode == "hold" or hp != hp:
            hp = 0.0
        if mode == "hold" or ha != ha:
            ha = 0.0
        hp = 0.0 if hp < 0.0 else mp if hp > mp else hp
        ha = 0.0 if ha < 0.0 else mp if ha > mp else ha
        if mode == "imu" and self.have_imu:
            a = self.acc
            hh = 0.5 * hp * hp
            out[0] = p[0] + v[0] * hp + a[0] * hh
            out[1] = p[1] + v[1] * hp + a[1] * hh
            out[2] = p[2] + v[2] * hp + a[2] * hh
            out[6] = v[0] + a[0] * hp
            out[7] = v[1] + a[1] * hp
            out[8] = v[2] + a[2] * hp
        else:
            out[0] = p[0] + v[0] * hp
            out[1] = p[1] + v[1] * hp
            out[2] = p[2] + v[2] * hp
            out[6], out[7], out[8] = v[0], v[1], v[2]
        yaw, pitch, roll = e[0], e[1], e[2]
        wx, wy, wz = w[0], w[1], w[2]
        if ha > 0.0:
            # Euler-rate map N(pitch, roll) (model.euler_rate_matrix), one step.
            cp = math.cos(pitch)
            if cp < 1e-3:
                cp = 1e-3
            cr, sr = math.cos(roll), math.sin(roll)
            tp = math.sin(pitch) / cp
            yaw += ha * (sr * wy + cr * wz) / cp
            pitch += ha * (cr * wy - sr * wz)
            roll += ha * (wx + (sr * wy + cr * wz) * tp)
            yaw = (yaw + math.pi) % _TWO_PI - math.pi
        out[3], out[4], out[5] = yaw, pitch, roll
        out[9], out[10], out[11] = wx, wy, wz


def parse_position_target(type_mask: int, vals: Sequence[float]):
    """A POSITION_TARGET_LOCAL_NED's fields with ignored ones as NaN.

    ``vals`` = (x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate). Returns
    ``(pos, vel, acc, yaw, yaw_rate)``; pos None when not controlled.
    """
    nan = math.nan
    m = int(type_mask)

    def grp(bits, i):
        if m & bits[0] and m & bits[1] and m & bits[2]:
            return None
        return tuple(nan if m & b else float(vals[i + k]) for k, b in enumerate(bits))

    pos = grp((1, 2, 4), 0)
    vel = grp((8, 16, 32), 3)
    acc = None if m & 512 else grp((64, 128, 256), 6)
    yaw = nan if m & 1024 else float(vals[9])
    yaw_rate = nan if m & 2048 else float(vals[10])
    return pos, vel, acc, yaw, yaw_rate


class ReferenceManager:
    """Targets in, a 1 kHz flyable :class:`~mavform.flight.control.Reference` out.

    Until :meth:`engage`, the reference sits on the vehicle (its position, zero
    velocity, its heading): what the companion streams then is "hold here",
    which is bumpless when the autopilot hands over. After it, the shaper moves
    the reference from where the vehicle was onto the target.

    Parameters
    ----------
    limits : ShapingLimits, optional
        Velocity/acceleration limits of the reference (PX4's MPC_* defaults).
    shaping : bool
        False: the target is passed through unshaped (a raw step).
    """

    def __init__(self, limits: ShapingLimits | None = None, shaping: bool = True):
        self.shaper = ReferenceShaper(limits or ShapingLimits(), period=0.004)
        self.shaping = bool(shaping)
        self.engaged = False
        self.target_pos: tuple | None = None    # raw target (NED m), None = none yet
        self.target_yaw = math.nan
        self._target = None                      # (pos, vel, acc, yaw, yaw_rate) last set
        self._t_target = 0.0
        self.ref = Reference()
        self.changes = 0                         # number of target changes

    def set_target(self, t: float, pos=None, vel=None, acc=None, yaw=None,
                   yaw_rate=None) -> bool:
        """A new target at time ``t`` (s); NaN/None fields are not controlled.

        Returns True when it differs from the current one (a repeated echo of
        the same setpoint changes nothing, so its velocity is not re-extrapolated
        from a later time)."""
        key = (None if pos is None else tuple(pos), None if vel is None else tuple(vel),
               None if acc is None else tuple(acc), yaw, yaw_rate)
        if self._target is not None and _same(key, self._target):
            return False
        for v in (pos, vel, acc):
            if v is not None and any(math.isinf(c) for c in v):
                raise ValueError(f"target must be finite or NaN, got {v}")
        self._target = key
        self._t_target = t
        if pos is not None and not any(math.isnan(c) for c in pos):
            self.target_pos = (float(pos[0]), float(pos[1]), float(pos[2]))
        else:
            self.target_pos = None
        self.target_yaw = math.nan if yaw is None else float(yaw)
        self.changes += 1
        if self.engaged:
            self.shaper.set_target(t, pos, vel, acc, yaw, yaw_rate)
        return True

    def engage(self, t: float, x: Sequence[float]) -> None:
        """Start flying: the reference starts at the vehicle's state ``x`` (12)."""
        self.engaged = True
        self.shaper.reset((x[0], x[1], x[2]), (0.0, 0.0, 0.0), x[3])
        if self._target is not None:
            pos, vel, acc, yaw, yaw_rate = self._target
            self.shaper.set_target(t, pos, vel, acc, yaw, yaw_rate)
        else:
            self.shaper.hold(t, (x[0], x[1], x[2]), x[3])
            self.target_pos = (x[0], x[1], x[2])
            self.target_yaw = x[3]
            self._target = (self.target_pos, None, None, x[3], None)

    def disengage(self) -> None:
        self.engaged = False

    def step(self, t: float, dt: float, x: Sequence[float]) -> Reference:
        """The reference at time ``t`` for a control step of ``dt`` (s)."""
        ref = self.ref
        if not self.engaged:
            ref.pos = (x[0], x[1], x[2])
            ref.vel = (0.0, 0.0, 0.0)
            ref.acc = (0.0, 0.0, 0.0)
            ref.yaw = x[3]
            ref.yaw_rate = 0.0
            return ref
        if not self.shaping and self._target is not None:
            pos, vel, acc, yaw, yaw_rate = self._target
            nan = math.nan
            has_pos = pos is not None and not any(math.isnan(c) for c in pos)
            ref.pos = pos if has_pos else (x[0], x[1], x[2])
            ref.vel = tuple(0.0 if (vel is None or c != c) else c for c in (vel or (nan,) * 3))
            ref.acc = tuple(0.0 if (acc is None or c != c) else c for c in (acc or (nan,) * 3))
            ref.yaw = x[3] if yaw is None or yaw != yaw else yaw
            ref.yaw_rate = 0.0 if yaw_rate is None or yaw_rate != yaw_rate else yaw_rate
            return ref
        r = self.shaper.step(t, dt)
        ref.pos, ref.vel, ref.acc, ref.yaw, ref.yaw_rate = r.pos, r.vel, r.acc, r.yaw, r.yaw_rate
        return ref


def _same(a, b) -> bool:
    """Equality of target tuples where NaN equals NaN."""
    if type(a) is not type(b):
        return False
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)
    return a == b


@dataclass
class OutputLimits:
    """Bounds on the rate form's commands."""

    roll_pitch_rate: float = 6.0   # rad/s
    yaw_rate: float = 3.0          # rad/s


class CompanionController:
    """The paper's LQR, giving motor commands or body rates + thrust.

    Parameters
    ----------
    gains : GainSet
        4x12, or 4x15 with integral action.
    output : str
        ``"motors"`` or ``"rates"`` (:data:`OUTPUTS`).
    params : QuadParams, optional
        The model (mass, mixer); default the gain set's.
    dt : float
        Control period (s).
    integral : IntegralConfig, optional
    hover_thrust : float, optional
        Normalised thrust that balances gravity (PX4's MPC_THR_HOVER) for the
        rate form; default ``m g / max_thrust`` of the model.
    limits : OutputLimits, optional

    Attributes
    ----------
    controls : list of 8 floats
        The last motor form (``mu / mu_max``, motors 1-4, then 0).
    rates : list of 3 floats
        The last body-rate command (rad/s).
    thrust : float
        The last normalised thrust.
    mu : list of 4 ints
        The last integer motor commands (motor form).
    """

    def __init__(self, gains: GainSet, output: str = "motors", params: QuadParams | None = None,
                 dt: float = 0.001, integral: IntegralConfig | None = None,
                 hover_thrust: float | None = None, limits: OutputLimits | None = None):
        if output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {output!r}")
        self.output = output
        self.gains = gains
        self.params = params or gains.params
        self.ctrl = LQRController(gains, params=self.params, dt=dt, integral=integral)
        p = self.params
        if hover_thrust is None:
            hover_thrust = p.hover_thrust / p.max_thrust
        if not (math.isfinite(hover_thrust) and 0.05 <= hover_thrust <= 0.95):
            raise ValueError(f"hover thrust must be in [0.05, 0.95], got {hover_thrust!r}")
        self.hover_thrust = float(hover_thrust)
        self._thrust_scale = self.hover_thrust / p.hover_thrust   # per N
        self.limits = limits or OutputLimits()
        self._kr = rate_gains(gains) if output == "rates" else (1.0, 1.0, 1.0)
        self.controls = [0.0] * 8
        self.rates = [0.0, 0.0, 0.0]
        self.thrust = 0.0
        self.mu = [0, 0, 0, 0]
        self.saturated = False

    def reset(self) -> None:
        """Clear the integrator and the mixer's dither (at engagement)."""
        self.ctrl.reset()

    def step(self, x: Sequence[float], ref: Reference) -> None:
        """One control step; the result is in :attr:`controls` or :attr:`rates`/:attr:`thrust`."""
        if self.output == "motors":
            mu = self.ctrl.step(x, ref)
            inv = 1.0 / self.params.mu_max
            c = self.controls
            c[0], c[1], c[2], c[3] = mu[0] * inv, mu[1] * inv, mu[2] * inv, mu[3] * inv
            self.mu = mu
            self.saturated = self.ctrl.saturated
            return
        ctrl = self.ctrl
        u = ctrl.control(x, ref)
        kr = self._kr
        L = self.limits
        rp, ry = L.roll_pitch_rate, L.yaw_rate
        r = self.rates
        sat = False
        for i, lim in ((0, rp), (1, rp), (2, ry)):
            w = x[9 + i] + u[i] / kr[i]
            if w > lim:
                w, sat = lim, True
            elif w < -lim:
                w, sat = -lim, True
            r[i] = w
        thr = u[3] * self._thrust_scale
        if thr > 1.0:
            thr, sat = 1.0, True
        elif thr < 0.0:
            thr, sat = 0.0, True
        self.thrust = thr
        self.saturated = sat
        ctrl.saturated = sat   # anti-windup of the integrator, as with the mixer


class FlightMetrics:
    """Tracking error at a fixed rate, summarised per target segment.

    :meth:`record` is called every control step and keeps one sample every
    ``every`` calls in preallocated arrays (no allocation while flying). A new
    segment starts whenever the raw target changes; per segment the summary
    gives the settling time (the error stays below ``settle_tol`` from then on)
    and the error statistics after settling.
    """

    def __init__(self, capacity_s: float = 3600.0, rate_hz: float = 50.0,
                 control_hz: float = 1000.0, settle_tol: float = 0.05):
        self.every = max(1, int(round(control_hz / rate_hz)))
        self.rate_hz = control_hz / self.every
        n = int(capacity_s * self.rate_hz) + 1
        self._t = array("d", bytes(8 * n))
        self._e = array("d", bytes(8 * 3 * n))
        self._n = 0
        self._cap = n
        self._count = 0
        self.settle_tol = float(settle_tol)
        self._segments: list[list] = []   # [t0, target, start index]
        self._seg_target = None

    def record(self, t: float, x: Sequence[float], target: tuple | None) -> None:
        self._count += 1
        if self._count < self.every or target is None:
            return
        self._count = 0
        i = self._n
        if i >= self._cap:
            return
        if target is not self._seg_target:
            self._seg_target = target
            self._segments.append([t, target, i])
        self._t[i] = t
        j = 3 * i
        e = self._e
        e[j] = x[0] - target[0]
        e[j + 1] = x[1] - target[1]
        e[j + 2] = x[2] - target[2]
        self._n = i + 1

    def summary(self) -> dict:
        """``{"segments": [...], "hover": first segment, "samples": n}`` (m, s)."""
        import numpy as np

        n = self._n
        t = np.frombuffer(self._t, dtype=np.float64)[:n]
        e = np.frombuffer(self._e, dtype=np.float64)[:3 * n].reshape(n, 3)
        segs = []
        prev_target = None
        for k, (t0, target, i0) in enumerate(self._segments):
            i1 = self._segments[k + 1][2] if k + 1 < len(self._segments) else n
            tt, ee = t[i0:i1], e[i0:i1]
            d = {"t0_s": round(float(t0), 3), "target": [round(float(v), 4) for v in target],
                 "duration_s": round(float(tt[-1] - t0), 3) if len(tt) else 0.0,
                 "size_m": None if prev_target is None else
                 round(math.dist(prev_target, target), 4)}
            prev_target = target
            if len(tt):
                norm = np.sqrt((ee * ee).sum(axis=1))
                above = np.nonzero(norm >= self.settle_tol)[0]
                if not len(above):
                    j = 0
                elif above[-1] + 1 < len(norm):
                    j = int(above[-1]) + 1
                else:
                    j = None
                d["settle_s"] = None if j is None else round(float(tt[j] - t0), 3)
                d["initial_error_m"] = round(float(norm[0]), 4)
                if j is not None:
                    s = norm[j:]
                    es = ee[j:]
                    d.update(rms_m=round(float(np.sqrt((s * s).mean())), 5),
                             max_m=round(float(s.max()), 5),
                             p95_m=round(float(np.percentile(s, 95)), 5),
                             mean_xyz_m=[round(float(v), 5) for v in es.mean(axis=0)],
                             std_xyz_m=[round(float(v), 5) for v in es.std(axis=0)])
            segs.append(d)
        return {"segments": segs, "hover": segs[0] if segs else None, "samples": n,
                "rate_hz": self.rate_hz, "settle_tol_m": self.settle_tol}
