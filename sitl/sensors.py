"""Simulated sensors: a 1 kHz MEMS IMU, a motion-capture system and an on-board
position source.

* :class:`Imu` -- gyro and accelerometer of one vehicle (body FRD): white noise,
  turn-on biases, an optional bias random walk.
* :class:`MocapSystem` -- an OptiTrack/Vicon stand-in for rigid bodies 1..N: frames
  at a fixed rate, noise, a constant latency, a capture volume, random dropouts,
  and fault hooks (freeze, drop, jump, swap) for the failsafe tests.
* :class:`PositionSensor` -- the vehicle's own MOCAP-quality position source when no
  ground station feeds it (the role GPS plays in PX4 SITL).

:class:`Imu` and :class:`PositionSensor` are views over their rows of the vehicle's
state; their code is :mod:`sitl.fw.sense`. NED, body FRD, SI units, radians (degrees
only in ``att_noise_deg``), quaternions body-to-NED ``(w, x, y, z)``; the time ``t``
(s) is passed in. All randomness comes from the :class:`numpy.random.Generator` given
to the constructor, so a seeded run is repeatable sample for sample.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np

from mavform.core import jit, rotations
from mavform.core.frames import MocapFrame, RigidBody
from sitl import fw
from sitl.api import VisionMeasurement
from sitl.fw import sense as fsense
from sitl.fw.physics import AIRFRAME
from sitl.fw.state import NOISE_WIDTH

NAN = float("nan")
T_EPS = fsense.T_EPS
#: The paper's capture volume: x, y in [-1.5, 2.5] m, z in [-3, 0] m (NED).
PAPER_VOLUME = ((-1.5, 2.5), (-1.5, 2.5), (-3.0, 0.0))

PoseFn = Callable[[], tuple]


class _Block:
    """Random numbers drawn ``size`` at a time from a Generator ("normal": standard
    normal, "uniform": [0, 1)), served as Python floats from :attr:`buf`."""

    __slots__ = ("rng", "size", "kind", "buf", "i")

    def __init__(self, rng: np.random.Generator, size: int = 3000, kind: str = "normal"):
        self.rng, self.size, self.kind = rng, int(size), kind
        self.buf: list[float] = []
        self.i = 0

    def take(self, n: int) -> int:
        """Reserve ``n`` numbers; returns the start index into :attr:`buf`."""
        i = self.i
        if i + n > len(self.buf):
            draw = self.rng.standard_normal if self.kind == "normal" else self.rng.random
            self.buf = draw(self.size).tolist()
            i = 0
        self.i = i + n
        return i

    def one(self) -> float:
        i = self.take(1)            # (may draw a new buf)
        return self.buf[i]


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def number(name: str, v, lo: float | None = None, strict: bool = False,
           hi: float | None = None) -> float:
    """``v`` as a finite float, at least ``lo`` (above it when ``strict``) and at most
    ``hi``; else ValueError naming ``name``."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if lo is not None and (f <= lo if strict else f < lo):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo:g}, got {v!r}")
    if hi is not None and f > hi:
        raise ValueError(f"{name} must be <= {hi:g}, got {v!r}")
    return f


def box3(name: str, box) -> tuple:
    """``((xmin, xmax), (ymin, ymax), (zmin, zmax))`` as floats, each min < max."""
    try:
        b = tuple((float(lo), float(hi)) for lo, hi in box)
    except (TypeError, ValueError):
        b = ()
    if len(b) != 3 or not all(math.isfinite(lo) and math.isfinite(hi) and lo < hi
                              for lo, hi in b):
        raise ValueError(f"{name} must be ((xmin, xmax), (ymin, ymax), (zmin, zmax)) "
                         f"with finite min < max, got {box!r}")
    return b


def vec3(name: str, v) -> tuple[float, float, float]:
    """``v`` as 3 finite floats, else ValueError naming ``name``."""
    try:
        vals = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers, got {v!r}") from None
    if len(vals) != 3 or not all(math.isfinite(x) for x in vals):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return vals  # type: ignore[return-value]


class Imu(jit.Row):
    """A 1 kHz MEMS gyro + accelerometer of one vehicle, body FRD:
    ``gyro = omega + b_g + n_g`` and ``accel = f + b_a + n_a``, with ``omega`` the
    true body rates (rad/s) and ``f`` the true specific force (m/s^2; ``[0, 0, -g]``
    at rest, :attr:`sitl.dynamics.Quad.specific_force`).

    ``gyro_noise`` / ``accel_noise``: white noise, 1 sigma per sample (default 0.004
    rad/s and 0.03 m/s^2: a small MEMS IMU at 1 kHz, ~1.3e-4 rad/s/sqrt(Hz) and
    ~9.5e-4 m/s^2/sqrt(Hz)). ``gyro_bias`` / ``accel_bias``: a float is the 1 sigma of
    a constant turn-on bias drawn from ``rng`` per axis (default 0.003 rad/s, 0.05
    m/s^2), three floats set it exactly. ``bias_walk``: random-walk intensities
    ``(gyro rad/s/sqrt(s), accel m/s^2/sqrt(s))``, each sample the biases move by
    ``walk * sqrt(1 / rate_hz)`` standard normals (default 0: constant biases).
    ``vibration``: the rotors' vibration amplitudes at hover speed ``(accel m/s^2,
    gyro rad/s)`` (default 0: none), each rotor along its own random direction
    (:func:`sitl.fw.sense.vibration`); ``hover_sigma`` the speed they refer to.
    """

    DTYPE = fsense.IMU
    MODULES = fw.MODULES
    gyro_bias = jit.field("bg", doc="The true gyro bias (rad/s), body FRD.")
    accel_bias = jit.field("ba", doc="The true accelerometer bias (m/s^2), body FRD.")
    count = jit.field("count", int, doc="Samples taken.")
    gyro = jit.vector("gyro", "The last gyro sample (rad/s), body FRD.")
    accel = jit.vector("accel", "The last accelerometer sample (m/s^2), body FRD.")

    def __init__(self, rng: np.random.Generator, gyro_noise: float = 0.004,
                 accel_noise: float = 0.03, gyro_bias: float | Sequence[float] = 0.003,
                 accel_bias: float | Sequence[float] = 0.05,
                 bias_walk: Sequence[float] = (0.0, 0.0), rate_hz: float = 1000.0,
                 vibration: Sequence[float] = (0.0, 0.0), hover_sigma: float = 481.8,
                 array=None, row: int = 0, noise=None):
        self.rng = _check_rng(rng)
        self.gyro_noise = number("gyro_noise", gyro_noise, 0.0)
        self.accel_noise = number("accel_noise", accel_noise, 0.0)
        self.rate_hz = number("rate_hz", rate_hz, 0.0, strict=True)
        try:
            gw, aw = bias_walk
        except (TypeError, ValueError):
            raise ValueError(
                f"bias_walk must be (gyro, accel) intensities, got {bias_walk!r}") from None
        self.bias_walk = (number("bias_walk[0] (gyro)", gw, 0.0),
                          number("bias_walk[1] (accel)", aw, 0.0))
        self._bind(array, row)
        #: The random numbers this IMU draws from (a fleet's, or its own row).
        self.noise = noise if noise is not None else np.zeros((1, NOISE_WIDTH))
        r = self.record
        r["gyro_noise"], r["accel_noise"] = self.gyro_noise, self.accel_noise
        r["bg"] = self._turn_on("gyro_bias", gyro_bias)
        r["ba"] = self._turn_on("accel_bias", accel_bias)
        sq = math.sqrt(1.0 / self.rate_hz)
        r["walk_g"], r["walk_a"] = self.bias_walk[0] * sq, self.bias_walk[1] * sq
        r["ni"] = self.noise.shape[1]
        r["gyro"] = r["accel"] = 0.0
        r["count"] = 0
        self._vibration(vibration, hover_sigma)

    def _vibration(self, amplitudes, hover_sigma: float) -> None:
        try:
            va, vg = (number(f"vibration[{k}]", v, 0.0) for k, v in enumerate(amplitudes))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"vibration must be (accel, gyro) amplitudes: {exc}") from None
        r = self.record
        r["vib_on"] = int(va > 0.0 or vg > 0.0)
        r["vib_a"] = r["vib_g"] = r["phase"] = 0.0
        if r["vib_on"]:
            d = self.rng.standard_normal((2, 4, 3))
            d /= np.linalg.norm(d, axis=2, keepdims=True)
            r["vib_a"], r["vib_g"] = va * d[0], vg * d[1]
            r["phase"] = self.rng.uniform(0.0, 2.0 * math.pi, 4)
        r["vib_ref"] = number("hover_sigma", hover_sigma, 0.0, strict=True)
        r["vib_dt"] = 1.0 / self.rate_hz

    def _turn_on(self, name: str, spec) -> list[float]:
        if isinstance(spec, (int, float)):
            sigma = number(name, spec, 0.0)
            return [sigma * float(v) for v in self.rng.standard_normal(3)]
        return list(vec3(name, spec))

    def refill(self) -> None:
        """New random numbers when fewer than a tick's worth are left."""
        i = self._i
        ni = self._a["ni"]
        if ni[i] + fsense.DRAWS_PER_TICK > self.noise.shape[1]:
            self.noise[i] = self.rng.standard_normal(self.noise.shape[1])
            ni[i] = 0

    def measure(self, omega: Sequence[float], specific_force: Sequence[float]
                ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """One sample from true body rates (rad/s) and specific force (m/s^2), FRD."""
        af = np.zeros(self._i + 1, AIRFRAME)
        af["omega"][self._i] = vec3("omega", omega)
        af["sf"][self._i] = vec3("specific_force", specific_force)
        return self._sample(jit.arg(af))

    def sample(self, quad) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Sample ``quad`` (a :class:`sitl.dynamics.Quad` in the same row of its fleet, or
        any object with ``omega`` and ``specific_force``): ``(gyro(3), accel(3))``, FRD."""
        if getattr(quad, "_i", None) == self._i:
            return self._sample(quad._arg)
        return self.measure(quad.omega, quad.specific_force)

    def _sample(self, af):
        self.refill()
        jit.call(fsense.imu_sample, self._arg, af, self.noise, self._i)
        return self.gyro, self.accel


@dataclass(frozen=True)
class MocapImperfections:
    """What a real MOCAP system adds to noise and independent dropouts (all off at 0).

    latency_jitter : s, 1 sigma of each frame's extra delay (half-normal; frames stay
        in order, as on one Ethernet link);
    bias, bias_tau : m per axis and s: a slowly wandering offset of each body's
        reported position (Gauss-Markov, a calibration that drifts with temperature);
    occlusion_rate, occlusion_mean : bursts of lost tracking per second and body, and
        their mean length (s): a two-state Markov chain per body and frame;
    occlusion_near, occlusion_near_gain : within ``occlusion_near`` m of another body
        the burst rate is ``occlusion_near_gain`` times higher (markers hide each other);
    jump_rate, jump_size, jump_frames : rigid-body jumps per second and body (a marker
        mislabelled by the solver): the reported position is off by ``jump_size`` m
        in a random direction for ``jump_frames`` frames.
    """

    latency_jitter: float = 0.0
    bias: float = 0.0
    bias_tau: float = 10.0
    occlusion_rate: float = 0.0
    occlusion_mean: float = 0.2
    occlusion_near: float = 0.0
    occlusion_near_gain: float = 5.0
    jump_rate: float = 0.0
    jump_size: float = 0.05
    jump_frames: int = 3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            strict = f.name in ("bias_tau", "occlusion_mean", "occlusion_near_gain")
            number(f.name, v, 0.0, strict=strict)


class _Body:
    __slots__ = ("id", "pose_fn", "label", "last", "freeze_until", "frozen", "frozen_pose",
                 "drop_until", "dropped", "offset", "bias", "occluded", "jump", "jump_left")

    def __init__(self, body_id: int, pose_fn: PoseFn):
        self.id = body_id
        self.pose_fn = pose_fn
        self.label = body_id            # id it is reported under (swap exchanges labels)
        self.last: tuple | None = None  # last tracked report (pos, quat)
        self.frozen = False
        self.freeze_until: float | None = None
        self.frozen_pose: tuple | None = None
        self.dropped = False
        self.drop_until: float | None = None
        self.offset = (0.0, 0.0, 0.0)
        self.bias = (0.0, 0.0, 0.0)         # the drifting calibration (MocapImperfections)
        self.occluded = False
        self.jump = (0.0, 0.0, 0.0)
        self.jump_left = 0


class MocapSystem:
    """A simulated motion-capture system for rigid bodies 1..N.

    Call :meth:`step` every simulation step (1 kHz). At each capture instant (every
    ``1 / rate_hz`` s from the first call) it reads the true pose of every body,
    adds noise, stamps the frame with the capture time and queues it; frames come
    out of :meth:`step` once ``t_capture + latency <= t``, with ``t_received = t``.

    What is reported for a body each frame:

    * inside the volume: ``tracked=True``, noisy pose;
    * outside the volume, or lost to a random dropout: ``tracked=False``, and the
      pose is the last tracked report of that body (stale; NaN if never tracked),
      as :class:`mavform.core.frames.RigidBody` documents;
    * :meth:`drop`-ped: omitted from the frame altogether (the body id is absent
      from ``frame.bodies``), like a rigid body disabled in the MOCAP software.

    ``pos_noise`` (m, per axis) and ``att_noise_deg`` (per axis of a small body-frame
    rotation) are 1 sigma; ``latency`` (s) is capture to release; ``dropout`` the
    probability that a body is not tracked in a frame; ``volume`` (NED, m) the
    capture volume (default the paper's; None: unbounded); ``t0`` the origin (s) of
    the capture grid ``t0 + k / rate_hz`` (None: the first :meth:`step`, which
    always captures); ``imperfections`` what a real system adds
    (:class:`MocapImperfections`: latency jitter, a drifting bias, burst occlusions
    that are likelier when bodies are close, rigid-body jumps).
    """

    def __init__(self, rng: np.random.Generator, rate_hz: float = 50.0,
                 pos_noise: float = 0.0005, att_noise_deg: float = 0.1,
                 latency: float = 0.010, dropout: float = 0.0,
                 volume: Sequence[Sequence[float]] | None = PAPER_VOLUME,
                 t0: float | None = None,
                 imperfections: MocapImperfections = MocapImperfections()):
        self.rng = _check_rng(rng)
        self.imp = imperfections
        self.rate_hz = number("rate_hz", rate_hz, 0.0, strict=True)
        self.period = 1.0 / self.rate_hz
        self.pos_noise = number("pos_noise", pos_noise, 0.0)
        self.att_noise_deg = number("att_noise_deg", att_noise_deg, 0.0)
        self.att_noise = math.radians(self.att_noise_deg)
        self.latency = number("latency", latency, 0.0)
        self.dropout = number("dropout", dropout, 0.0, hi=1.0)
        self.volume = None if volume is None else box3("volume", volume)
        self._bodies: dict[int, _Body] = {}
        self._normal = _Block(self.rng, 3000)
        self._uniform = _Block(self.rng, 1000, kind="uniform")
        self._queue: deque = deque()
        if t0 is not None and not math.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {t0!r}")
        self._t0 = None if t0 is None else float(t0)
        self._t_first: float | None = None
        self._n_next = 0
        self._t_last: float | None = None
        self._released = -math.inf
        self.seq = 0

    # -- configuration -----------------------------------------------------------
    def add_body(self, body_id: int, pose_fn: PoseFn) -> None:
        """Track rigid body ``body_id`` (int >= 1).

        ``pose_fn() -> (pos(3), quat(4))`` returns the *true* pose at the moment of
        the call: NED position (m) and body-to-NED quaternion ``(w, x, y, z)``.
        """
        if isinstance(body_id, bool) or not isinstance(body_id, (int, np.integer)) or body_id < 1:
            raise ValueError(f"body_id must be an integer >= 1, got {body_id!r}")
        body_id = int(body_id)
        if body_id in self._bodies:
            raise ValueError(f"body_id {body_id} is already tracked")
        if not callable(pose_fn):
            raise ValueError("pose_fn must be callable: pose_fn() -> (pos(3), quat(4))")
        self._bodies[body_id] = _Body(body_id, pose_fn)

    @property
    def body_ids(self) -> list[int]:
        """The tracked body ids, in the order they were added."""
        return list(self._bodies)

    def _body(self, body_id: int) -> _Body:
        b = self._bodies.get(body_id)
        if b is None:
            raise ValueError(f"body_id {body_id!r} is not tracked (have {self.body_ids})")
        return b

    @staticmethod
    def _until(until) -> float | None:
        if until is None:
            return None
        u = float(until)
        if not math.isfinite(u):
            raise ValueError(f"until must be a finite time (s) or None, got {until!r}")
        return u

    # -- faults --------------------------------------------------------------------
    def freeze(self, body_id: int, until: float | None = None) -> None:
        """Report ``body_id``'s last reported pose again and again (``tracked=True``),
        as a stuck solver does, for captures before ``until`` (s, the clock of
        :meth:`step`; None = for good). With no earlier report, the first capture's
        pose is the one frozen."""
        b = self._body(body_id)
        b.freeze_until = self._until(until)
        b.frozen = True
        b.frozen_pose = b.last

    def drop(self, body_id: int, until: float | None = None) -> None:
        """Omit ``body_id`` from frames captured before ``until`` (None = for good)."""
        b = self._body(body_id)
        b.drop_until = self._until(until)
        b.dropped = True

    def jump(self, body_id: int, offset: Sequence[float]) -> None:
        """Add ``offset`` (3, NED, m) to ``body_id``'s reported position from the next
        capture on (cumulative; a wrong calibration, a re-zeroed origin)."""
        b = self._body(body_id)
        o = vec3("offset", offset)
        b.offset = (b.offset[0] + o[0], b.offset[1] + o[1], b.offset[2] + o[2])

    def swap(self, a: int, b: int) -> None:
        """Exchange the ids bodies ``a`` and ``b`` are reported under (a mislabelled
        pair of rigid bodies). Calling it again swaps them back."""
        ba, bb = self._body(a), self._body(b)
        if ba is bb:
            raise ValueError(f"swap needs two different bodies, got {a!r} twice")
        ba.label, bb.label = bb.label, ba.label

    def clear(self, body_id: int | None = None) -> None:
        """Remove every fault (freeze, drop, jump, swap) of one body, or of all."""
        bodies = self._bodies.values() if body_id is None else [self._body(body_id)]
        for b in bodies:
            b.frozen = b.dropped = False
            b.freeze_until = b.drop_until = None
            b.frozen_pose = None
            b.offset = (0.0, 0.0, 0.0)
            if b.label != b.id:
                other = next(o for o in self._bodies.values() if o.label == b.id)
                other.label, b.label = b.label, b.id

    # -- stepping ------------------------------------------------------------------
    def _noisy(self, pos, quat) -> tuple[tuple, tuple]:
        nb = self._normal
        i = nb.take(6)
        n = nb.buf
        sp, sa = self.pos_noise, self.att_noise
        p = (float(pos[0]) + sp * n[i], float(pos[1]) + sp * n[i + 1],
             float(pos[2]) + sp * n[i + 2])
        q = rotations.quat_mul((float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])),
                               rotations.quat_exp(sa * n[i + 3], sa * n[i + 4], sa * n[i + 5]))
        k = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        return p, (q[0] * k, q[1] * k, q[2] * k, q[3] * k)

    def _inside(self, pos) -> bool:
        vol = self.volume
        if vol is None:
            return True
        return (vol[0][0] <= pos[0] <= vol[0][1] and vol[1][0] <= pos[1] <= vol[1][1]
                and vol[2][0] <= pos[2] <= vol[2][1])

    def _occluded(self, b: _Body, pos, poses: dict) -> bool:
        """Body ``b``'s occlusion burst goes on or off this frame (a Markov chain)."""
        imp = self.imp
        u = self._uniform.one()
        if b.occluded:
            b.occluded = u >= 1.0 - math.exp(-self.period / imp.occlusion_mean)
            return b.occluded
        rate = imp.occlusion_rate
        if imp.occlusion_near > 0.0 and any(
                o is not b and math.dist(pos, p) < imp.occlusion_near for o, p in poses.items()):
            rate *= imp.occlusion_near_gain
        b.occluded = u < 1.0 - math.exp(-rate * self.period)
        return b.occluded

    def _imperfect(self, b: _Body, p: tuple) -> tuple:
        """``p`` with body ``b``'s drifting bias and any rigid-body jump on it."""
        imp = self.imp
        if imp.bias > 0.0:
            a = math.exp(-self.period / imp.bias_tau)
            k = imp.bias * math.sqrt(1.0 - a * a)
            i = self._normal.take(3)
            n = self._normal.buf
            b.bias = (a * b.bias[0] + k * n[i], a * b.bias[1] + k * n[i + 1],
                      a * b.bias[2] + k * n[i + 2])
            p = (p[0] + b.bias[0], p[1] + b.bias[1], p[2] + b.bias[2])
        if imp.jump_rate > 0.0:
            if b.jump_left == 0 and self._uniform.one() < 1.0 - math.exp(-imp.jump_rate *
                                                                           self.period):
                i = self._normal.take(3)
                n = self._normal.buf
                d = math.sqrt(n[i] ** 2 + n[i + 1] ** 2 + n[i + 2] ** 2) or 1.0
                b.jump = tuple(imp.jump_size * n[i + k] / d for k in range(3))
                b.jump_left = int(imp.jump_frames)
            if b.jump_left > 0:
                b.jump_left -= 1
                p = (p[0] + b.jump[0], p[1] + b.jump[1], p[2] + b.jump[2])
        return p

    def capture(self, t: float) -> dict[int, RigidBody]:
        """Sample all bodies now (time ``t``, s): the bodies of one frame, by reported id."""
        out: dict[int, RigidBody] = {}
        occl = self.imp.occlusion_rate > 0.0
        poses = {b: b.pose_fn()[0] for b in self._bodies.values()} if occl else {}
        for b in self._bodies.values():
            if b.dropped:
                if b.drop_until is None or t < b.drop_until - T_EPS:
                    continue
                b.dropped, b.drop_until = False, None
            if b.frozen and b.freeze_until is not None and t >= b.freeze_until - T_EPS:
                b.frozen, b.freeze_until, b.frozen_pose = False, None, None
            if b.frozen and b.frozen_pose is not None:
                pos, quat = b.frozen_pose
                out[b.label] = RigidBody(b.label, pos, quat, True)
                continue
            pos, quat = b.pose_fn()
            tracked = self._inside(pos)
            if tracked and self.dropout > 0.0:
                tracked = self._uniform.one() >= self.dropout
            if occl and self._occluded(b, pos, poses):
                tracked = False
            if tracked:
                p, q = self._noisy(pos, quat)
                o = b.offset
                p = self._imperfect(b, (p[0] + o[0], p[1] + o[1], p[2] + o[2]))
                b.last = (p, q)
                if b.frozen:
                    b.frozen_pose = b.last
                out[b.label] = RigidBody(b.label, p, q, True)
            else:
                p, q = b.last if b.last is not None else ((NAN, NAN, NAN), (NAN, NAN, NAN, NAN))
                out[b.label] = RigidBody(b.label, p, q, False)
        return out

    def step(self, t: float) -> list[MocapFrame]:
        """Advance to time ``t`` (s); returns the frames released at ``t``.

        At most one capture happens per call (the true pose is only known now);
        capture instants missed by a coarse caller are skipped, not back-filled.
        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t!r}")
        if self._t_last is not None and t < self._t_last - T_EPS:
            raise ValueError(f"t must not go backwards ({t!r} < {self._t_last!r})")
        self._t_last = t
        if self.schedule(t):
            self.capture_frame(t)
        return self.release(t)

    # The three halves of :meth:`step`, for a caller that reads the poses later than the
    # capture instant (the parallel co-simulation gathers them from other processes).
    def schedule(self, t: float) -> bool:
        """True when a capture is due at ``t`` (s); the capture grid then moves past ``t``.
        Follow it with :meth:`capture_frame` for that ``t`` (now or later)."""
        if self._t_first is None:
            # The first call captures; the grid starts at t0 (or here).
            if self._t0 is None or self._t0 > t:
                self._t_first = t
            else:
                self._t_first = self._t0
                self._n_next = math.floor((t - self._t0) / self.period + T_EPS)
        t_next = self._t_first + self._n_next * self.period
        if t >= t_next - T_EPS:
            # Next grid instant strictly after t.
            self._n_next = math.floor((t - self._t_first) / self.period + T_EPS) + 1
            return True
        return False

    def next_event(self) -> float:
        """The earliest time (s) at which :meth:`step` may capture or release a frame:
        the next capture instant or the oldest queued frame's release, whichever is
        first (``-inf`` before the first call: that call captures). Calls of
        :meth:`step` strictly before it do nothing, so a caller may skip them."""
        if self._t_first is None:
            return -math.inf
        te = self._t_first + self._n_next * self.period
        q = self._queue
        if q and q[0][0] < te:
            te = q[0][0]
        return te

    def capture_frame(self, t: float) -> None:
        """Capture every body now (poses read from their pose functions) as the frame of
        instant ``t`` (s) and queue it for release at ``t + latency`` (plus its jitter;
        never before an earlier frame)."""
        release = t + self.latency
        if self.imp.latency_jitter > 0.0:
            i = self._normal.take(1)
            release = max(release + self.imp.latency_jitter * abs(self._normal.buf[i]),
                          self._released)
        self._released = release
        self._queue.append((release, self.seq, t, self.capture(t)))
        self.seq += 1

    def release(self, t: float) -> list[MocapFrame]:
        """The queued frames due by ``t`` (s), stamped ``t_received = t``."""
        q = self._queue
        if not q or q[0][0] > t + T_EPS:
            return []
        out = []
        while q and q[0][0] <= t + T_EPS:
            _, seq, tc, bodies = q.popleft()
            out.append(MocapFrame(seq=seq, t_capture=tc, bodies=bodies, t_received=t))
        return out


class PositionSensor(jit.Row):
    """The vehicle's own position/attitude source (MOCAP quality, no ground station).

    Samples the airframe's true pose on a grid of ``rate_hz`` (from the first
    :meth:`step`), adds noise as :class:`MocapSystem` does, and releases each sample
    ``latency`` s later as a :class:`sitl.api.VisionMeasurement` stamped with its
    capture time (``t_sample``) and the sensor's noise as ``pos_var`` / ``att_var``.
    Untracked samples (``dropout``) and faults (:meth:`freeze`, :meth:`drop`,
    :meth:`jump`) yield no measurement or a faulty one.
    """

    DTYPE = fsense.SENSOR
    MODULES = fw.MODULES

    def __init__(self, rng: np.random.Generator, rate_hz: float = 50.0,
                 pos_noise: float = 0.0005, att_noise_deg: float = 0.1,
                 latency: float = 0.010, dropout: float = 0.0,
                 array=None, row: int = 0, imu: Imu | None = None):
        rate = number("rate_hz", rate_hz, 0.0, strict=True)
        self.latency = number("latency", latency, 0.0)
        if self.latency > (fsense.PEND - 1) / rate:
            raise ValueError(f"latency must be at most {(fsense.PEND - 1) / rate:g} s at "
                             f"{rate:g} Hz, got {latency!r}")
        drop = number("dropout", dropout, 0.0, hi=1.0)
        self._bind(array, row)
        #: Where the random numbers come from (the vehicle's IMU row: one stream).
        self.imu = imu if imu is not None else Imu(rng, gyro_bias=(0, 0, 0),
                                                   accel_bias=(0, 0, 0))
        r = self.record
        r["on"] = 1
        r["period"] = 1.0 / rate
        r["latency"] = self.latency
        r["t_first"] = math.nan
        r["pos_noise"] = number("pos_noise", pos_noise, 0.0)
        r["att_noise"] = math.radians(number("att_noise_deg", att_noise_deg, 0.0))
        r["dropout"] = drop
        r["freeze_until"] = r["drop_until"] = math.nan
        pv = float(r["pos_noise"]) ** 2
        av = float(r["att_noise"]) ** 2
        self.pos_var = (pv, pv, pv)
        self.att_var = (av, av, av)

    # -- faults (as MocapSystem's for a body) -----------------------------------------
    def freeze(self, until: float | None = None) -> None:
        """Report the last pose again and again (until ``until`` s, None: for good)."""
        r = self.record
        r["frozen"], r["has_frozen"] = 1, r["has_last"]
        r["frozen_pose"] = r["last"]
        r["freeze_until"] = math.nan if until is None else float(until)

    def drop(self, until: float | None = None) -> None:
        """No samples (until ``until`` s, None: for good)."""
        r = self.record
        r["dropped"] = 1
        r["drop_until"] = math.nan if until is None else float(until)

    def jump(self, offset: Sequence[float]) -> None:
        """Add ``offset`` (NED m) to every position from now on."""
        self._a["offset"][self._i] = vec3("offset", offset)

    def step(self, t: float, quad) -> list[VisionMeasurement]:
        """Advance to ``t`` (s) sampling ``quad`` (a :class:`sitl.dynamics.Quad` in the
        same row of its fleet); returns the measurements due now (usually none, one
        every 1/rate_hz s)."""
        self.imu.refill()
        a, i = self._arg, self._i
        jit.call(fsense.sensor_tick, a, self.imu._arg, quad._arg, self.imu.noise, i, float(t))
        out = []
        while True:
            slot = jit.call(fsense.sensor_release, a, i, float(t))
            if slot < 0:
                return out
            row = self._a["pend"][i][slot].tolist()
            if row[9]:
                out.append(VisionMeasurement(t_sample=row[1], pos=tuple(row[2:5]),
                                             quat=tuple(row[5:9]), pos_var=self.pos_var,
                                             att_var=self.att_var))
