"""Time synchronisation with one MAVLink peer, as PX4's ``lib/timesync`` does it.

PX4 asks each peer on an onboard link for its time (TIMESYNC with ``tc1 = 0`` at
10 Hz); the peer answers with ``tc1`` = its own time (ns) and ``ts1`` echoed. Each
answer whose round trip is under 10 ms updates a smoothed offset (local - remote);
after 500 such answers the filter has converged and a peer's time stamp ``usec``
is mapped to local time by adding the offset. Until then PX4 stamps a message with
its *arrival* time (``Timesync::sync_stamp``), so EKF2_EV_DELAY has to cover the
whole latency. A deviation of more than 100 ms from the estimate, 10 times in a
row, resets the filter ("Time jump detected"). The offset is smoothed with a gain
that falls from 0.05 to 0.003 over the convergence window (PX4 also estimates a
skew; a simulated clock has none, so this filter leaves it out).

Functional core: times are passed in (seconds on the vehicle's clock).
"""

from __future__ import annotations

import math

CONVERGENCE_WINDOW = 500          # answers before the offset is used
MAX_RTT = 0.010                   # s: slower answers are not used
MAX_DEVIATION = 0.100             # s: a jump, once converged
MAX_CONSECUTIVE_DEVIATION = 10
GAIN_INITIAL, GAIN_FINAL = 0.05, 0.003


def ns(t: float) -> int:
    """A time (s) as the integer nanoseconds TIMESYNC carries (to the nearest: two
    clocks of the same tick, summed and multiplied, differ by ~1e-17 s)."""
    return round(t * 1e9)


class Timesync:
    """Offset of one peer's clock (see the module docstring)."""

    __slots__ = ("offset", "samples", "high_rtt", "_deviations", "resets")

    def __init__(self) -> None:
        self.offset = 0.0         # s, local - remote
        self.samples = 0
        self.high_rtt = 0
        self.resets = 0
        self._deviations = 0

    @property
    def converged(self) -> bool:
        return self.samples >= CONVERGENCE_WINDOW

    def update(self, now: float, tc1_ns: int, ts1_ns: int) -> None:
        """A peer's answer at local time ``now``: ``tc1`` its time, ``ts1`` our request's.
        The round trip in integer time, as PX4's is (``mavlink_timesync.cpp`` hands
        ``hrt_absolute_time()``, integer us, to ``lib/timesync``): in floating seconds
        an answer in the tick of its request came out at -1e-17 s and was dropped."""
        rtt_ns = ns(now) - int(ts1_ns)
        if not 0 <= rtt_ns < MAX_RTT * 1e9:
            self.high_rtt += 1
            return
        off = (ts1_ns * 1e-9 + now) * 0.5 - tc1_ns * 1e-9
        if not math.isfinite(off):
            return
        if self.converged and abs(off - self.offset) > MAX_DEVIATION:
            self._deviations += 1
            if self._deviations > MAX_CONSECUTIVE_DEVIATION:
                self.offset, self.samples, self._deviations = 0.0, 0, 0
                self.resets += 1
            return
        self._deviations = 0
        if self.samples == 0:
            self.offset = off
        else:
            # A sigmoid from the initial to the final gain over the window (PX4's shape).
            x = min(self.samples / CONVERGENCE_WINDOW, 1.0)
            s = 1.0 / (1.0 + math.exp(-12.0 * (x - 0.5)))
            g = GAIN_INITIAL + (GAIN_FINAL - GAIN_INITIAL) * s
            self.offset += g * (off - self.offset)
        self.samples += 1

    def stamp(self, usec: int, now: float) -> float:
        """Local time (s) of a peer's time stamp ``usec``: arrival time ``now`` until
        converged (or for a zero stamp)."""
        if not self.converged or usec <= 0:
            return now
        return usec * 1e-6 + self.offset
