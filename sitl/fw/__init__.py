"""The simulated vehicle's firmware step, written once over fleet arrays.

One row per vehicle in a few record arrays (:mod:`sitl.fw.state`); one
numba-compatible function per stage: sense (:mod:`sitl.fw.sense`), estimate
(:mod:`sitl.fw.estimate`), shape, control and mix (:mod:`mavform.flight.stages`),
turbulence and rotor noise (:mod:`sitl.fw.disturb`), motors, drag, ground effect,
rigid body and floor (:mod:`sitl.fw.physics`), composed by :mod:`sitl.fw.step`.
:mod:`mavform.core.jit` compiles it (``MAVFORM_JIT=0``: the same functions as
Python). The commander is Python over the same rows
(:class:`sitl.commander.vehicle.Vehicle`).
"""

#: The step's compiled modules, callees first (after :data:`mavform.core.jit.CORE`).
MODULES = ("sitl.fw.physics", "sitl.fw.disturb", "sitl.fw.estimate", "sitl.fw.sense",
           "sitl.fw.step", "sitl.fw.state")


def load() -> dict:
    """Compile (or load from numba's cache) the whole step, once per process."""
    from mavform.core import jit

    return jit.load(*MODULES)
