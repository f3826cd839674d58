"""MOCAP sources: real systems (``motioncapture``), recorded logs and the simulator.

All produce :class:`~mavform.core.frames.MocapFrame` in NED with capture times; see
:mod:`mavform.mocap.sources`. ``mavform mocap`` publishes them on a bus.
"""

# The public names are those of ``sources.__all__``, listed there once.
from mavform.mocap.sources import *  # noqa: F403
from mavform.mocap.sources import __all__  # noqa: F401
