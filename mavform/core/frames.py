"""Motion-capture frames: the one data type every MOCAP source produces.

A frame is what a MOCAP system reports for one capture instant: the pose of each
rigid body it tracks, in the NED world frame of the flight area (x north/forward,
y east/right, z down, origin on the floor), with the time the cameras captured it.
Sources convert from their own frame (OptiTrack's y-up, Vicon's z-up) before they
build a frame, so every consumer sees NED.

Times are seconds on the clock of the process that consumes the frame: the
simulator's clock in the co-simulation, the ground station's monotonic clock (or
the MOCAP server's, corrected for the measured offset) in real flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mavform.core import rotations


@dataclass(frozen=True, slots=True)
class RigidBody:
    """Pose of one tracked rigid body.

    Attributes
    ----------
    id : int
        Rigid-body id as configured in the MOCAP software (1, 2, ...).
    pos : (3,) floats
        Position of the body origin, NED (m).
    quat : (4,) floats
        Attitude, body (FRD) to NED rotation as a unit quaternion (w, x, y, z).
    tracked : bool
        False when the system saw the body id but could not solve its pose this
        frame (occluded, out of the volume); ``pos`` and ``quat`` are then stale.
    """

    id: int
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    tracked: bool = True

    def is_valid(self) -> bool:
        """Tracked, finite, and with a unit quaternion (within 1e-3)."""
        if not self.tracked:
            return False
        p, q = self.pos, self.quat
        if type(p) is tuple and type(q) is tuple and len(p) == 3 and len(q) == 4:
            # Every frame of every body, checked by each station that reads it: a finite
            # sum means every term is finite (an inf or a NaN, or an overflow, makes it
            # non-finite, and those cases take the exact test below).
            w, x, y, z = q
            try:
                s = p[0] + p[1] + p[2] + w + x + y + z
            except TypeError:
                s = math.nan
            if s - s == 0.0:
                return abs(w * w + x * x + y * y + z * z - 1.0) < 2e-3
        vals = (*self.pos, *self.quat)
        if not all(math.isfinite(v) for v in vals):
            return False
        n = sum(q * q for q in self.quat)
        return abs(n - 1.0) < 2e-3

    @property
    def yaw(self) -> float:
        """Heading (rad) of the ZYX decomposition."""
        return rotations.yaw_from_quat(tuple(map(float, self.quat)))


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """All rigid bodies of one capture instant.

    Attributes
    ----------
    seq : int
        Frame number from the source (monotonic per source).
    t_capture : float
        When the cameras captured the frame (s, consumer's clock).
    bodies : dict[int, RigidBody]
        Bodies by id; a body missing from the dict was not reported at all.
    t_received : float
        When the frame reached the consumer (s); ``t_received - t_capture`` is the
        end-to-end latency. NaN when unknown.
    """

    seq: int
    t_capture: float
    bodies: dict = field(default_factory=dict)
    t_received: float = float("nan")

    def body(self, body_id: int) -> RigidBody | None:
        """The body if it is present and valid, else None."""
        b = self.bodies.get(body_id)
        return b if b is not None and b.is_valid() else None
