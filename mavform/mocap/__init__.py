"""MOCAP sources: real systems (``motioncapture``), recorded logs and the simulator.

All produce :class:`~mavform.core.frames.MocapFrame` in NED with capture times; see
:mod:`mavform.mocap.sources`. ``mavform mocap`` publishes them on a bus.
"""

from mavform.mocap.sources import (
    AXES,
    BODY_AXES,
    MOTIONCAPTURE_SYSTEMS,
    FrameRecorder,
    MocapSource,
    MocapSourceError,
    MotionCaptureSource,
    ReplayFormatError,
    ReplaySource,
    SimulatedSource,
    axes_matrix,
    body_axes_matrix,
    body_correction,
    filter_bodies,
    read_frame_log,
    to_ned,
)

__all__ = [
    "AXES", "BODY_AXES", "MOTIONCAPTURE_SYSTEMS", "FrameRecorder", "MocapSource", "MocapSourceError",
    "MotionCaptureSource", "ReplayFormatError", "ReplaySource", "SimulatedSource",
    "axes_matrix", "body_axes_matrix", "body_correction", "filter_bodies", "read_frame_log",
    "to_ned",
]
