"""The vehicle's sensors in the step: a 1 kHz MEMS IMU and, without a ground
station, its own MOCAP-quality position sensor (the role GPS plays in PX4 SITL).

Randomness comes from the vehicle's row of standard normal numbers (``noise``,
drawn from its seeded Generator by :class:`sitl.fw.state.Fleet`, consumed in
order from ``IMU.ni``), so a seeded run is the same compiled, in Python or sharded.

Records: :data:`IMU` (noise levels, the true biases and their random walk, the last
sample); :data:`SENSOR` (rate and capture grid, latency, noise, the queue of
captured samples awaiting release, and the fault hooks freeze/drop/jump).
"""

from __future__ import annotations

import math

import numpy as np

from mavform.core import rotations
from mavform.flight import stages as flight
from sitl.fw import disturb, estimate

JIT = ("vibration", "imu_sample", "sensor_capture", "sensor_tick", "sensor_release", "sensor_step")

#: Most normal numbers one tick draws (IMU 6 + walk 6 + sensor 7 + the disturbances'
#: :data:`sitl.fw.disturb.DRAWS`).
DRAWS_PER_TICK = 19 + disturb.DRAWS
PEND = 8                  # captured samples awaiting release
#: Time tolerance (s) of schedule and latency comparisons (float round-off of t): the
#: one of the simulator (the MOCAP schedule, the parallel shards' capture instants).
T_EPS = 1e-9

V3 = ("f8", 3)
IMU = np.dtype([
    ("gyro_noise", "f8"), ("accel_noise", "f8"), ("bg", V3), ("ba", V3),
    ("walk_g", "f8"), ("walk_a", "f8"), ("gyro", V3), ("accel", V3), ("count", "i8"),
    ("ni", "i8"),
    # Rotor vibration: per rotor an amplitude at the reference speed, a direction and a phase.
    ("vib_on", "i8"), ("vib_a", "f8", (4, 3)), ("vib_g", "f8", (4, 3)), ("vib_ref", "f8"),
    ("vib_dt", "f8"), ("phase", "f8", 4),
], align=True)

#: Pending row: t_release, t_capture, pos(3), quat(4), tracked.
SENSOR = np.dtype([
    ("on", "i8"), ("period", "f8"), ("latency", "f8"), ("t_first", "f8"), ("n_next", "i8"),
    ("pos_noise", "f8"), ("att_noise", "f8"), ("dropout", "f8"),
    ("pend", "f8", (PEND, 10)), ("p_head", "i8"), ("p_n", "i8"),
    ("frozen", "i8"), ("freeze_until", "f8"), ("has_frozen", "i8"), ("frozen_pose", "f8", 7),
    ("dropped", "i8"), ("drop_until", "f8"), ("offset", V3),
    ("has_last", "i8"), ("last", "f8", 7), ("captures", "i8"),
], align=True)


def imu_sample(I, A, NZ, i):
    """One IMU sample of the airframe row ``i``: ``gyro = omega + b_g + n_g``,
    ``accel = f + b_a + n_a`` (body FRD), plus the rotors' vibration when the IMU has
    it (:func:`vibration`), then the biases' random walk."""
    m = I[i]
    a = A[i]
    n = NZ[i]
    j = m.ni
    sg, sa = m.gyro_noise, m.accel_noise
    for k in range(3):
        m.gyro[k] = a.omega[k] + m.bg[k] + sg * n[j + k]
        m.accel[k] = a.sf[k] + m.ba[k] + sa * n[j + 3 + k]
    j += 6
    if m.vib_on:
        vibration(I, A, i)
    if m.walk_g > 0.0 or m.walk_a > 0.0:
        for k in range(3):
            m.bg[k] += m.walk_g * n[j + k]
            m.ba[k] += m.walk_a * n[j + 3 + k]
        j += 6
    m.ni = j
    m.count += 1


def vibration(I, A, i):
    """The rotors' vibration on the last sample: each rotor ``r`` shakes the frame at
    its spin rate, ``a_r (sigma_r / sigma_ref)^2 sin(phi_r)`` along its own direction
    (an imbalance's force grows with the speed squared), ``phi_r`` advancing by
    ``sigma_r dt``: the narrow band at 70-90 Hz a real airframe's IMU log shows."""
    m = I[i]
    sg = A[i].sigma
    for r in range(4):
        ph = m.phase[r] + sg[r] * m.vib_dt
        while ph >= 2.0 * math.pi:
            ph -= 2.0 * math.pi
        m.phase[r] = ph
        w = sg[r] / m.vib_ref
        s = w * w * math.sin(m.phase[r])
        for k in range(3):
            m.accel[k] += s * m.vib_a[r, k]
            m.gyro[k] += s * m.vib_g[r, k]


def sensor_capture(S, I, A, NZ, i, t):
    """Sample the true pose now into the release queue (or an untracked sample)."""
    s = S[i]
    a = A[i]
    m = I[i]
    if s.p_n == PEND:                       # full (a latency of PEND periods): drop the oldest
        s.p_head = (s.p_head + 1) % PEND
        s.p_n -= 1
    row = s.pend[(s.p_head + s.p_n) % PEND]
    s.p_n += 1
    s.captures += 1
    row[0] = t + s.latency
    row[1] = t
    row[9] = 0.0
    if s.dropped:
        if s.drop_until != s.drop_until or t < s.drop_until - T_EPS:
            return
        s.dropped = 0
    if s.frozen and s.freeze_until == s.freeze_until and t >= s.freeze_until - T_EPS:
        s.frozen = 0
        s.has_frozen = 0
    if s.frozen and s.has_frozen:
        for k in range(7):
            row[2 + k] = s.frozen_pose[k]
        row[9] = 1.0
        return
    n = NZ[i]
    j = m.ni
    tracked = True
    if s.dropout > 0.0:
        u = 0.5 * (1.0 + math.erf(n[j] / math.sqrt(2.0)))
        j += 1
        tracked = u >= s.dropout
    if tracked:
        sp, sa = s.pos_noise, s.att_noise
        q = rotations.quat_normalize(rotations.quat_mul(
            (a.q[0], a.q[1], a.q[2], a.q[3]),
            rotations.quat_exp(sa * n[j + 3], sa * n[j + 4], sa * n[j + 5])))
        for k in range(3):
            row[2 + k] = a.pos[k] + sp * n[j + k] + s.offset[k]
        for k in range(4):
            row[5 + k] = q[k]
        j += 6
        row[9] = 1.0
        for k in range(7):
            s.last[k] = row[2 + k]
        s.has_last = 1
        if s.frozen:
            flight.copy1(s.frozen_pose, s.last)
            s.has_frozen = 1
    m.ni = j


def sensor_tick(S, I, A, NZ, i, t):
    """A capture when one is due at ``t`` on the sensor's grid (the first call starts
    the grid)."""
    s = S[i]
    if s.t_first != s.t_first:
        s.t_first = t
        s.n_next = 0
    if t >= s.t_first + s.n_next * s.period - T_EPS:
        s.n_next = int(math.floor((t - s.t_first) / s.period + T_EPS)) + 1
        sensor_capture(S, I, A, NZ, i, t)


def sensor_release(S, i, t):
    """The slot of the oldest queued sample due by ``t`` (taken off the queue), or -1."""
    s = S[i]
    if s.p_n and s.pend[s.p_head, 0] <= t + T_EPS:
        slot = s.p_head
        s.p_head = (s.p_head + 1) % PEND
        s.p_n -= 1
        return slot
    return -1


def sensor_step(S, I, A, E, NZ, i, t):
    """The on-board sensor at ``t``: a capture when due, then every tracked sample
    due is fused (its capture time as ``t_sample``). Returns how many were fused."""
    sensor_tick(S, I, A, NZ, i, t)
    fused = 0
    while True:
        slot = sensor_release(S, i, t)
        if slot < 0:
            return fused
        row = S[i].pend[slot]
        if row[9] != 0.0 and estimate.fuse(E, i, t, row[1], row[2], row[3], row[4], True,
                                           row[5], row[6], row[7], row[8]):
            fused += 1
