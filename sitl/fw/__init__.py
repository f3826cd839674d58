"""The simulated vehicle's firmware step, written once over fleet arrays.

One row per vehicle in a few structured arrays (:mod:`sitl.fw.state`); one
numba-compatible function per stage: sense (:mod:`sitl.fw.sense`: IMU, on-board
position sensor), estimate and fuse vision (:mod:`sitl.fw.estimate`), shape,
control and mix (:mod:`mavform.flight.stages`), turbulence and rotor noise
(:mod:`sitl.fw.disturb`), motors, drag, ground effect, integrate and contact
(:mod:`sitl.fw.physics`), composed by :func:`sitl.fw.step.fleet_run`, which
advances any set of rows by ``k`` ticks in one call. :mod:`mavform.core.jit` compiles
it; with ``MAVFORM_JIT=0`` the same functions run as Python. The commander
(modes, arming, failsafes, 100 Hz) is Python over the same rows
(:class:`sitl.commander.vehicle.Vehicle`).
"""

#: The step's compiled modules, callees first (after :data:`mavform.core.jit.CORE`).
MODULES = ("sitl.fw.physics", "sitl.fw.disturb", "sitl.fw.estimate", "sitl.fw.sense",
           "sitl.fw.step", "sitl.fw.state")


def load() -> dict:
    """Compile (or load from numba's cache) the whole step, once per process."""
    from mavform.core import jit

    return jit.load(*MODULES)
