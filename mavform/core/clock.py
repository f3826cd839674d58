"""Clocks and multi-rate schedules: the one place where "what time is it" lives.

Every loop in mavform runs on *absolute deadlines* of a clock object, never on
``sleep(dt)`` (DESIGN.md, "Time is explicit"). A loop asks its clock for
``now()`` and waits with ``sleep_until(t)``; the same loop then runs against
wall time (:class:`RealClock`), against wall time sped up like PX4's
``PX4_SIM_SPEED_FACTOR`` (``RealClock(speed=10)``), or in the fast
co-simulation where nothing ever waits (:class:`SimClock`).

:class:`Periodic` turns a rate into a grid of deadlines ``start + k / rate``
computed from an integer ``k``, so that no float error accumulates however long
the run (50 Hz MOCAP, 1 kHz control, 1 Hz heartbeat); :class:`Schedule` groups
several of them.

All times are in seconds of the clock's own time base ("clock seconds"): sim
seconds for a sped-up :class:`RealClock` or a :class:`SimClock`.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping

__all__ = ["Clock", "Periodic", "RealClock", "Schedule", "SimClock"]

# Longest single time.sleep() a RealClock does; it re-reads the clock after each,
# so a long wait stays exact and a huge one does not overflow the OS call.
_MAX_SLEEP_S = 3600.0


def _positive(x, what: str) -> float:
    """``x`` as a float; ValueError unless it is a finite number > 0."""
    x = float(x)
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{what} must be a finite number > 0, got {x!r}")
    return x


def _finite_start(start, owner: str) -> float:
    """``start`` as a float; ValueError unless it is finite."""
    if not math.isfinite(start):
        raise ValueError(f"{owner} start must be finite, got {start!r}")
    return float(start)


class Clock(ABC):
    """A source of time that loops can wait on.

    Contract: ``now()`` never goes backwards, and ``sleep_until(t)`` returns
    only once ``now() >= t`` (at once if ``t`` is already past).
    """

    @abstractmethod
    def now(self) -> float:
        """Current time (s, clock time base)."""

    @abstractmethod
    def sleep_until(self, t: float) -> None:
        """Block (or, for a simulated clock, jump) until ``now() >= t``."""


class RealClock(Clock):
    """Monotonic wall time, optionally sped up, starting at 0.

    Parameters
    ----------
    speed : float
        Clock seconds per wall second (like ``PX4_SIM_SPEED_FACTOR``): at
        ``speed=10`` the clock advances 10 s for every wall second, and
        ``sleep_until`` sleeps ``1 / speed`` of the clock interval in wall time.
    start : float
        Value of ``now()`` at construction (s).

    Notes
    -----
    Based on ``time.perf_counter_ns`` (``CLOCK_MONOTONIC`` on Linux): not
    affected by NTP steps or a change of the system date.
    """

    __slots__ = ("_epoch_ns", "_scale", "_speed", "_start")

    def __init__(self, speed: float = 1.0, start: float = 0.0) -> None:
        speed = _positive(speed, "RealClock speed")
        self._start = _finite_start(start, "RealClock")
        self._speed = speed
        self._scale = speed * 1e-9  # clock seconds per wall nanosecond
        self._epoch_ns = time.perf_counter_ns()

    @property
    def speed(self) -> float:
        """Clock seconds per wall second."""
        return self._speed

    @property
    def epoch_ns(self) -> int:
        """``time.perf_counter_ns()`` reading at which ``now() == start``."""
        return self._epoch_ns

    @property
    def epoch(self) -> float:
        """``time.perf_counter()`` reading (wall s) at which ``now() == start``."""
        return self._epoch_ns * 1e-9

    def now(self) -> float:
        """Clock time (s): ``start + speed * (wall time since the epoch)``."""
        return self._start + (time.perf_counter_ns() - self._epoch_ns) * self._scale

    def to_wall(self, t: float) -> float:
        """Wall ``time.perf_counter()`` value (s) at which the clock will read ``t``."""
        return (self._epoch_ns + (t - self._start) / self._scale) * 1e-9

    def sleep_until(self, t: float) -> None:
        """Sleep until ``now() >= t`` (plain OS sleep: overshoots by the wake-up latency)."""
        if math.isnan(t):
            raise ValueError("sleep_until: t is NaN")
        while True:
            remaining = (t - self.now()) / self._speed  # wall seconds
            if remaining <= 0.0:
                return
            time.sleep(min(remaining, _MAX_SLEEP_S))

    def __repr__(self) -> str:
        return f"RealClock(speed={self._speed:g}, now={self.now():.6f})"


class SimClock(Clock):
    """Manual time for the co-simulation: it moves only when told to.

    ``sleep_until(t)`` does not wait, it sets the time to ``t``, so a loop
    written for a :class:`RealClock` runs as fast as the CPU allows.

    Parameters
    ----------
    start : float
        Initial time (s).

    Notes
    -----
    Time never goes backwards: :meth:`set` to an earlier time raises, and
    :meth:`sleep_until` an earlier time does nothing. Prefer ``set(k / rate)``
    (or :meth:`sleep_until` on a :class:`Periodic` deadline) to repeated
    ``advance(dt)``, whose float sum drifts over millions of steps.
    """

    __slots__ = ("_t",)

    def __init__(self, start: float = 0.0) -> None:
        self._t = _finite_start(start, "SimClock")

    def now(self) -> float:
        """Current simulated time (s)."""
        return self._t

    def advance(self, dt: float) -> float:
        """Move time forward by ``dt >= 0`` (s); returns the new time."""
        if not (dt >= 0.0 and math.isfinite(dt)):
            raise ValueError(f"SimClock.advance: dt must be finite and >= 0, got {dt!r}")
        self._t += dt
        return self._t

    def set(self, t: float) -> None:
        """Set the time to ``t`` (s); ``t`` must not be before ``now()``."""
        if not math.isfinite(t):
            raise ValueError(f"SimClock.set: t must be finite, got {t!r}")
        if t < self._t:
            raise ValueError(f"SimClock.set: time cannot go backwards ({t!r} < {self._t!r})")
        self._t = float(t)

    def sleep_until(self, t: float) -> None:
        """Jump to ``t`` if it is later than now; never waits."""
        if math.isnan(t):
            raise ValueError("sleep_until: t is NaN")
        if t > self._t:
            self._t = float(t)

    def __repr__(self) -> str:
        return f"SimClock(now={self._t!r})"


def _count_upto(start: float, rate: float, t: float) -> int:
    """Number of grid points ``start + k / rate`` (k = 0, 1, ...) that are ``<= t``.

    Consistent with the deadlines as computed (``start + k / rate``), not just
    with exact arithmetic: a time equal to a computed deadline counts it.
    """
    if math.isnan(t) or t == math.inf:
        raise ValueError(f"cannot count ticks up to t={t!r}")
    if t < start:
        return 0
    k = math.floor((t - start) * rate)  # estimate of the last index; off by at most one or two
    while start + (k + 1) / rate <= t:
        k += 1
    while k >= 0 and start + k / rate > t:
        k -= 1
    return k + 1


class Periodic:
    """A fixed-rate grid of absolute deadlines ``start + k / rate_hz``.

    The k-th deadline is computed from the integer ``k`` each time, never by
    summing periods, so it is exact to one rounding at any ``k``: 50 Hz for
    10 h of sim time is exactly 1 800 000 ticks.

    Parameters
    ----------
    rate_hz : float
        Tick rate (Hz), > 0.
    start : float
        Time of tick 0 (s).

    Examples
    --------
    >>> mocap = Periodic(50.0)
    >>> mocap.due(0.0), mocap.due(0.05), mocap.due(0.05)
    (1, 2, 0)
    """

    __slots__ = ("_k", "period", "rate_hz", "start")

    def __init__(self, rate_hz: float, start: float = 0.0) -> None:
        rate_hz = _positive(rate_hz, "Periodic rate_hz")
        start = _finite_start(start, "Periodic")
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.start = start
        self._k = 0  # index of the next tick not yet reported due

    @property
    def count(self) -> int:
        """Number of ticks reported due so far (= index of the next tick)."""
        return self._k

    @property
    def next_deadline(self) -> float:
        """Deadline (s) of the next tick not yet reported due."""
        return self.start + self._k / self.rate_hz

    def deadline(self, k: int) -> float:
        """Deadline (s) of tick ``k``: ``start + k / rate_hz``."""
        return self.start + k / self.rate_hz

    def due(self, t: float) -> int:
        """Report the ticks whose deadline is ``<= t`` and not yet reported.

        Returns how many (0 if none, more than 1 if the caller fell behind or
        polls slower than the rate) and advances past them.
        """
        n = _count_upto(self.start, self.rate_hz, t) - self._k
        if n <= 0:
            return 0
        self._k += n
        return n

    def due_deadlines(self, t: float) -> Iterator[float]:
        """Like :meth:`due`, but yield the deadline (s) of each due tick, oldest first."""
        k0 = self._k
        n = self.due(t)
        for k in range(k0, k0 + n):
            yield self.start + k / self.rate_hz

    def reset(self, start: float | None = None) -> None:
        """Start again at tick 0 (at ``start`` if given)."""
        if start is not None:
            self.start = _finite_start(start, "Periodic")
        self._k = 0

    def __repr__(self) -> str:
        return f"Periodic(rate_hz={self.rate_hz:g}, start={self.start!r}, count={self._k})"


class Schedule(Mapping[str, Periodic]):
    """Several named :class:`Periodic` grids on one time base.

    Parameters
    ----------
    rates : mapping of name -> rate (Hz)
        e.g. ``{"control": 1000, "mocap": 50, "heartbeat": 1}``.
    start : float
        Time of tick 0 of every grid (s).

    Examples
    --------
    >>> s = Schedule({"control": 1000, "mocap": 50})
    >>> s.due(0.02)
    {'control': 21, 'mocap': 2}
    >>> s.next_deadline()
    0.021
    """

    def __init__(self, rates: Mapping[str, float], start: float = 0.0) -> None:
        if not rates:
            raise ValueError("Schedule needs at least one rate")
        self._p = {name: Periodic(r, start) for name, r in rates.items()}

    def __getitem__(self, name: str) -> Periodic:
        return self._p[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._p)

    def __len__(self) -> int:
        return len(self._p)

    def due(self, t: float) -> dict[str, int]:
        """Ticks due up to ``t`` for each grid (see :meth:`Periodic.due`)."""
        return {name: p.due(t) for name, p in self._p.items()}

    def next_deadline(self) -> float:
        """Earliest deadline (s) not yet reported due, over all grids."""
        return min(p.next_deadline for p in self._p.values())

    def __repr__(self) -> str:
        inner = ", ".join(f"{n!r}: {p.rate_hz:g}" for n, p in self._p.items())
        return f"Schedule({{{inner}}})"
