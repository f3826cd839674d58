"""The fleet's state: one row per vehicle in each stage's record array.

``Fleet(n)`` allocates them; readers take views (``fleet.af["pos"]`` is the (n, 3)
true position of every vehicle). The Python objects of a vehicle
(:class:`sitl.dynamics.Quad`, :class:`sitl.sensors.Imu`, :class:`sitl.estimator.Estimator`,
:class:`mavform.flight.shaping.ReferenceShaper`, :class:`mavform.flight.control.LQRController`)
are views over their rows, so the compiled step and the commander share one state.
"""

from __future__ import annotations

import numpy as np

from mavform.core import jit
from mavform.flight.stages import CTRL, SHAPER
from sitl.fw import disturb, estimate, physics, sense, step
from sitl.fw.estimate import EST
from sitl.fw.physics import AIRFRAME
from sitl.fw.sense import IMU, SENSOR
from sitl.fw.step import CMD, COMMANDER_EVERY

#: Not compiled itself: :func:`warm_up` calls the stages' entry points.
JIT = ()
#: Random numbers per refill of a vehicle's row (~5 s of flight at 12 a tick).
NOISE_WIDTH = 60000


class Fleet:
    """The record arrays of ``n`` vehicles and their random numbers."""

    #: Every array (a vehicle's rows of them are its whole firmware state).
    ARRAYS = ("af", "imu", "sensor", "est", "shaper", "ctrl", "cmd", "turb", "noise")

    def __init__(self, n: int, noise_width: int = NOISE_WIDTH):
        from sitl.fw import load

        load()
        self.n = int(n)
        self.af = np.zeros(n, AIRFRAME)
        self.imu = np.zeros(n, IMU)
        self.sensor = np.zeros(n, SENSOR)
        self.est = np.zeros(n, EST)
        self.shaper = np.zeros(n, SHAPER)
        self.ctrl = np.zeros(n, CTRL)
        self.cmd = np.zeros(n, CMD)
        self.turb = np.zeros(n, disturb.TURB)
        self.noise = np.zeros((n, noise_width))
        self.imu["ni"] = noise_width          # empty: filled before the first tick
        self.rngs: list = [None] * n
        self._args = None

    def arg(self, a):
        return jit.arg(a)

    def args(self) -> tuple:
        """The arrays in :func:`sitl.fw.step.fleet_run`'s order."""
        if self._args is None or self._args[-1] is not jit.compiled():
            a = jit.arg
            self._args = (a(self.af), a(self.imu), a(self.sensor), a(self.est), a(self.shaper),
                          a(self.ctrl), a(self.cmd), a(self.turb), self.noise, jit.compiled())
        return self._args[:-1]

    def refill(self, rows) -> None:
        """New random numbers for the rows that could not do a tick: drawn from each
        vehicle's own Generator, so the stream depends on nothing but its use."""
        from sitl.fw.sense import DRAWS_PER_TICK

        width = self.noise.shape[1]
        ni = self.imu["ni"]
        for i in rows:
            if ni[i] + DRAWS_PER_TICK > width:
                self.noise[i] = self.rngs[i].standard_normal(width)
                ni[i] = 0

    def advance(self, rows: np.ndarray, k: int, commander) -> None:
        """Advance ``rows`` (int64 array) by ``k`` ticks; ``commander()`` runs after
        every commander tick (the rows share their tick phase)."""
        run = jit.entry(step.fleet_run)
        args = self.args()
        tick = self.cmd["tick"]
        while k > 0:
            done, short = run(*args, rows, k)
            k -= done
            if done and tick[rows[0]] % COMMANDER_EVERY == 0:
                commander()
            if short:
                self.refill(rows)


def warm_up():
    """Call every entry point once on a one-vehicle fleet (compiled or loaded now)."""
    f = Fleet(1)
    rows = np.zeros(1, np.int64)
    step.fleet_run(*f.args(), rows, 1)
    a = f.arg
    estimate.fuse(a(f.est), 0, 0.0, 0.0, 0.0, 0.0, 0.0, True, 1.0, 0.0, 0.0, 0.0)
    estimate.reset(a(f.est), 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    estimate.predict(a(f.est), 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.81)
    estimate.state12(a(f.est), 0)
    estimate.lookup(a(f.est), 0, 0.0, False)
    sense.imu_sample(a(f.imu), a(f.af), f.noise, 0)
    sense.sensor_step(a(f.sensor), a(f.imu), a(f.af), a(f.est), f.noise, 0, 0.0)
    sense.sensor_tick(a(f.sensor), a(f.imu), a(f.af), f.noise, 0, 0.0)
    sense.sensor_release(a(f.sensor), 0, 0.0)
    physics.integrate(a(f.af), 0, 0.0, 0.0, 0.0, 0.0, 0.001)
    physics.forces(a(f.af), 0, 0.0, 0.0, 0.0, 0.0)
    disturb.turbulence(a(f.turb), a(f.af), a(f.imu), f.noise, 0)
    disturb.motor_noise(a(f.turb), a(f.af), a(f.imu), f.noise, 0, 0)
