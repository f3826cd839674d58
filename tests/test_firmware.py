"""The firmware step is written once: compiled and as Python (``MAVFORM_JIT=0``) it flies
the same flight, byte for byte, in every control mode the vehicle has.

:func:`scenario` flies two vehicles of one fleet through position control (Hold,
Takeoff, Offboard position and velocity setpoints, integral action), a companion's
body rates and motor commands, their loss (the failsafe back to the on-board
controller), Land, vision loss (dead reckoning, the fallback to Descend) and its
return (re-acquisition, Land), a vision jump (gated, then reset), an airframe with
every disturbance of :class:`sitl.disturbances.Effects` (rotor, parasitic and linear
drag, wind and Dryden turbulence, ground effect, motor scatter and speed noise,
battery sag, a centre-of-mass offset), an external force, a weak motor and IMU bias
walks, and a crash. After each phase it
takes a digest of every byte of the fleet arrays and the commanders' events; this
process runs it compiled, a child process with ``MAVFORM_JIT=0``.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from sitl import fw

ROOT = Path(__file__).resolve().parents[1]


def scenario() -> list[tuple[str, str, str]]:
    from sitl.api import ActuatorSetpoint, PositionSetpoint, RateSetpoint, VisionMeasurement
    from sitl.commander.vehicle import Vehicle, VehicleConfig, step_vehicles
    from sitl.disturbances import Effects, Turbulence
    from sitl.fw.state import Fleet

    fleet = Fleet(2)
    world = Effects(rotor_drag=(1.2e-4, 2.3e-4), parasitic_drag=(5e-3, 5e-3, 1e-2),
                    linear_drag=0.3, ground_effect=True, kf_scale=(1.02, 0.98, 1.01, 0.99),
                    km_scale=(0.97, 1.0, 1.03, 1.0), tau_scale=(1.1, 0.9, 1.0, 1.05),
                    speed_noise=2.0, battery_sag=True, com=(0.003, -0.002, 0.01),
                    wind=(0.3, -0.1, 0.0),
                    turbulence=Turbulence((0.3, 0.3, 0.2), (1.5, 1.5, 1.0), 1.0, 0.4))
    cfgs = [VehicleConfig(sysid=1, start=(0.0, 0.0, 0.0), params={"MFM_EXT_CTRL": 1},
                          effects=world, imu={"bias_walk": (1e-3, 1e-2),
                                              "vibration": (0.5, 0.02)}),
            VehicleConfig(sysid=2, start=(2.0, 0.0, 0.0), yaw=0.5, vision="external",
                          params={"EKF2_NOAID_TOUT": 1000000})]
    vs = [Vehicle(c, rng=np.random.default_rng([7, i]), fleet=fleet, row=i)
          for i, c in enumerate(cfgs)]
    a, b = vs
    out = []
    state = {"vision": True, "jump": 0.0}

    def run(seconds: float, each=None) -> None:
        for _ in range(int(round(seconds / 0.001))):
            if each is not None:
                each()
            if state["vision"] and b._tick % 20 == 0:
                q = tuple(b.quad.q.tolist())
                p = b.quad.pos.tolist()
                b.vision(b.t, VisionMeasurement(t_sample=b.t - 0.01,
                                                pos=(p[0] + state["jump"], p[1], p[2]), quat=q))
            step_vehicles(vs, 1)

    def mark(label: str) -> None:
        h = hashlib.sha256()
        for arr in (fleet.af, fleet.imu, fleet.sensor, fleet.est, fleet.shaper, fleet.ctrl,
                    fleet.cmd, fleet.noise):
            h.update(arr.tobytes())
        ev = [(v.nav, v.control_mode, v.armed, v.landed, v.crashed, v.failsafe, v.pop_events())
              for v in vs]
        out.append((label, h.hexdigest(), repr(ev)))

    run(0.5)
    b.set_origin(b.t, 47.0, 8.0, 400.0)
    for v in vs:
        assert v.arm(v.t)[0] == 0, v.sysid
        v.takeoff(v.t, 1.0)
    run(2.5)
    mark("takeoff, hold")
    # a: offboard position, then velocity, with integral action.
    a.params.set("MFM_CTRL_INT", 1)
    sp = PositionSetpoint(pos=(1.0, 0.5, -1.2), yaw=0.3)
    a.offboard_position(a.t, sp)
    a.set_mode(a.t, 6, 0)
    run(1.0, lambda: a.offboard_position(a.t, sp))
    vel = PositionSetpoint(vel=(0.3, 0.0, 0.0), yaw_rate=0.2)
    run(0.5, lambda: a.offboard_position(a.t, vel))
    mark("offboard position, velocity, integral")
    # a: a companion's body rates, then its motor commands, then nothing (failsafe).
    run(0.3, lambda: a.offboard_rates(a.t, RateSetpoint((0.0, 0.05, 0.0), 0.55)))
    mark("rates")
    hover = a.model.hover_thrust / a.model.max_thrust
    mu = (hover ** 0.5,) * 4
    run(0.3, lambda: a.offboard_actuators(a.t, ActuatorSetpoint(mu)))
    mark("actuators")
    run(1.5)
    mark("companion lost")
    # b: a vision jump (gated, then a reset), then no vision at all (Descend).
    state["jump"] = 0.3
    run(0.6)
    state["jump"] = 0.0
    state["vision"] = False
    # a: wind, a gust and a weak motor, then it lands.
    a.quad.wind = (0.5, -0.2, 0.0)
    a.quad.ext_force = (0.3, 0.0, 0.0)
    a.quad.thrust_scale = (0.9, 1.0, 1.0, 1.0)
    a.land(a.t)
    run(2.5)
    mark("vision lost, disturbances, land")
    state["vision"] = True
    run(2.0)
    b.crash("test")
    run(0.3)
    mark("vision back, crash")
    return out


def test_compiled_and_python_steps_fly_the_same_flight_byte_for_byte():
    assert fw.load()["jit"], "the suite runs the compiled step"
    compiled = scenario()
    # Every control mode was flown (else this test tests less than it says).
    text = " ".join(ev for _, _, ev in compiled)
    for what in ("'rates'", "'actuators'", "'OFFBOARD'", "'LAND'", "'DESCEND'",
                 "Takeoff detected", "Failsafe activated", "Crash: test", "Landing detected"):
        assert what in text, what
    env = dict(os.environ, MAVFORM_JIT="0", PYTHONPATH=str(ROOT))
    code = ("import json, sys; sys.path.insert(0, 'tests'); import test_firmware as t; "
            "print(json.dumps(t.scenario()))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    python = [tuple(x) for x in json.loads(r.stdout.splitlines()[-1])]
    assert [x[0] for x in python] == [x[0] for x in compiled]
    for (label, hc, ec), (_, hp, ep) in zip(compiled, python):
        assert ec == ep, label
        assert hc == hp, f"fleet arrays differ after '{label}'"
