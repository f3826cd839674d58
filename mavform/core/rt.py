"""A fixed-rate real-time loop on absolute deadlines, with its timing statistics.

:class:`RealTimeLoop` calls ``step(k, t_deadline, t_actual)`` at the deadlines
``t_k = t0 + k / rate_hz`` of a :class:`~mavform.core.clock.Clock`. Each deadline is
computed from the integer ``k``, so however late one tick is, the next one is
still on the grid: no drift accumulates (DESIGN.md, "Time is explicit").

Waiting for a deadline
    OS-sleep until ``busy_wait_s`` before the deadline (the OS wakes a thread
    ~50-250 us late on a busy Linux box), then busy-wait (spin on the clock)
    for the tail. The spin costs CPU (about ``busy_wait_s * rate_hz`` of one
    core, ~25 % at the defaults) and buys a lateness of a few microseconds
    instead of the OS's wake-up jitter. ``busy_wait_s=0`` sleeps only.

Falling behind: skip, don't burst
    When the loop is about to start a tick so late that the *next* deadline
    has also passed (the previous step overran, or the OS woke the loop, or
    let it run, more than a period late), it does not run the overdue ticks
    back to back. It jumps to the latest deadline that has passed, runs that
    tick at once, and counts the ones it jumped over as *missed*. The step
    sees the jump in ``k``. So every tick that runs starts less than one
    period after its deadline (lateness is in ``[0, period)``), and a 1 kHz
    controller never runs a burst of stale steps. ``LoopStats.behind_max_us``
    keeps the longest stall.

A run lasts ``duration`` (ticks whose deadline is before ``t0 + duration``),
``max_ticks`` steps, or until :meth:`RealTimeLoop.stop` (thread-safe; also
callable from the step itself), whichever comes first.

Hot path: nothing grows. Lateness and step duration go into preallocated
rings of ``history`` doubles (the statistics' percentiles are over the last
``history`` ticks; the maxima over the whole run). Optionally, for the run's
duration: ``gc.disable()`` (the default; re-enabled after if it was on),
a short GIL switch interval (the default: other Python threads of the
process would otherwise hold the loop off for up to 5 ms), a small timer
slack (the default; Linux ``prctl``), pinning to CPUs
(``os.sched_setaffinity``) and ``SCHED_FIFO`` priority; each one is tried,
falls back gracefully, is undone after, and :class:`LoopStats` reports
whether it took (and why not: ``fifo_error``, ``affinity_error``).

Real time when permitted
    ``fifo_priority=AUTO, cpus=AUTO`` (what ``mavform companion`` runs with unless
    told otherwise) asks for ``SCHED_FIFO`` at :data:`DEFAULT_FIFO_PRIORITY` and,
    if that took, pins the loop to :func:`default_cpu`. Without the permission
    (root or CAP_SYS_NICE) the loop runs under normal scheduling, unpinned (a
    normal thread does better free to move to an idle CPU). :func:`describe_realtime`
    says what a run got in one line.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import math
import os
import sys
import threading
import warnings
from array import array
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import ClassVar, Self

import numpy as np

from mavform.core.clock import Clock, RealClock, _count_upto

__all__ = [
    "AUTO",
    "DEFAULT_BUSY_WAIT_S",
    "DEFAULT_FIFO_PRIORITY",
    "DEFAULT_SWITCH_INTERVAL_S",
    "DEFAULT_TIMER_SLACK_NS",
    "LoopStats",
    "RealTimeLoop",
    "StepFn",
    "default_cpu",
    "describe_realtime",
]

StepFn = Callable[[int, float, float], object]
"""``step(k, t_deadline, t_actual)``: tick index, its deadline and the time it started (s)."""

#: Busy-wait tail (s). Covers the p99 of the OS wake-up latency measured on the
#: project's 2-core Linux VM with a 1 us timer slack (benchmarks/bench_rt.py).
DEFAULT_BUSY_WAIT_S = 300e-6

#: Timer slack (ns) for the loop's thread while it runs (Linux; the default is 50 us).
DEFAULT_TIMER_SLACK_NS = 1_000

#: GIL switch interval (s) during a run (Python's default is 5 ms). With another
#: CPU-bound Python thread in the process, a 1 kHz loop thread waits up to this
#: long for the GIL at each wake-up: measured 69 % of deadlines missed at 5 ms,
#: 0.3-6 % at 100 us (depending on load). With a single thread it costs nothing.
DEFAULT_SWITCH_INTERVAL_S = 100e-6

#: ``cpus`` / ``fifo_priority`` of :class:`RealTimeLoop`: real time when permitted
#: (see the module docstring).
AUTO = "auto"

#: The SCHED_FIFO priority :data:`AUTO` asks for: the one the rt loop's targets were
#: met with on the project's VM (benchmarks/README.md); Linux runs its threaded
#: interrupt handlers at 50 too, so the loop does not preempt them.
DEFAULT_FIFO_PRIORITY = 50

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


@dataclass(frozen=True)
class LoopStats:
    """Timing figures of one :meth:`RealTimeLoop.run`.

    Times are in the clock's seconds (so wall seconds for a ``RealClock()``);
    ``_us`` fields are in microseconds. Percentiles (numpy's default, linear)
    are over the last ``window`` ticks; maxima over the whole run. Fields are
    NaN when there are too few ticks to define them.
    """

    rate_hz: float  #: nominal rate (Hz)
    ticks: int  #: steps run
    missed: int  #: deadlines skipped (not run) because the loop fell behind
    missed_fraction: float  #: missed / (ticks + missed)
    duration_s: float  #: from t0 (first deadline) to the end of the run (s)
    mean_rate_hz: float  #: (ticks - 1) / (start of last tick - start of first tick)
    lateness_mean_us: float  #: mean of t_actual - t_deadline (us)
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float  #: < one period by the skip policy
    behind_max_us: float  #: worst delay of any deadline, run or skipped: the longest stall (us)
    step_p50_us: float  #: duration of the step call (us)
    step_p99_us: float
    step_max_us: float
    window: int  #: ticks the percentiles are computed over
    busy_wait_us: float  #: busy-wait tail used (us)
    gc_disabled: bool  #: the garbage collector was off during the run
    affinity: tuple[int, ...] | None  #: CPUs the loop was pinned to, None if not pinned
    fifo_priority: int | None  #: SCHED_FIFO priority in force, None if not real-time
    timer_slack_ns: int | None  #: timer slack in force, None if left unchanged
    switch_interval_us: float | None  #: GIL switch interval in force (us), None if unchanged
    fifo_error: str | None  #: why SCHED_FIFO was asked for and not got ("EPERM"), else None
    affinity_error: str | None  #: why the pinning asked for did not take, else None

    def as_dict(self) -> dict:
        """Plain dict (JSON-ready: NaN becomes None)."""
        d = asdict(self)
        for key, v in d.items():
            if isinstance(v, float) and math.isnan(v):
                d[key] = None
            elif isinstance(v, tuple):
                d[key] = list(v)
        return d

    def table(self) -> str:
        """Two-column text table of the figures."""
        rows = [
            ("rate (nominal)", f"{self.rate_hz:.1f} Hz"),
            ("ticks", f"{self.ticks}"),
            ("duration", f"{self.duration_s:.3f} s"),
            ("mean rate", f"{self.mean_rate_hz:.2f} Hz"),
            ("lateness p50", f"{self.lateness_p50_us:.1f} us"),
            ("lateness p99", f"{self.lateness_p99_us:.1f} us"),
            ("lateness max", f"{self.lateness_max_us:.1f} us"),
            ("lateness mean", f"{self.lateness_mean_us:.1f} us"),
            ("longest stall", f"{self.behind_max_us:.1f} us"),
            ("missed deadlines", f"{self.missed} ({100.0 * self.missed_fraction:.3f} %)"),
            ("step p50", f"{self.step_p50_us:.1f} us"),
            ("step p99", f"{self.step_p99_us:.1f} us"),
            ("step max", f"{self.step_max_us:.1f} us"),
            ("busy-wait tail", f"{self.busy_wait_us:.0f} us"),
            ("gc disabled", "yes" if self.gc_disabled else "no"),
            ("pinned to CPUs",
             "no" if self.affinity is None else ",".join(map(str, self.affinity))),
            ("SCHED_FIFO",
             "no" if self.fifo_priority is None else f"priority {self.fifo_priority}"),
            ("timer slack", "unchanged" if self.timer_slack_ns is None
             else f"{self.timer_slack_ns} ns"),
            ("GIL switch interval", "unchanged" if self.switch_interval_us is None
             else f"{self.switch_interval_us:g} us"),
            ("real time", describe_realtime(self.as_dict()).removeprefix("real time: ")),
        ]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{name:<{w}}  {value}" for name, value in rows)


class RealTimeLoop:
    """Call a step function at the absolute deadlines ``t0 + k / rate_hz`` of a clock.

    Parameters
    ----------
    rate_hz : float
        Tick rate (Hz, clock time).
    busy_wait_s : float
        Spin (instead of OS-sleeping) for this long before each deadline (s,
        clock time). 0 sleeps only.
    clock : Clock, optional
        Time base; a new ``RealClock()`` by default. With a simulated clock
        the loop runs as fast as the CPU allows (and the busy wait is a no-op).
    history : int
        Length of the lateness and step-duration rings (ticks).
    disable_gc : bool
        Turn the garbage collector off during the run (it is process-wide:
        other threads are affected too); restored after.
    cpus : iterable of int or AUTO, optional
        Pin the loop's thread to these CPUs during the run (Linux). ``AUTO``:
        to :func:`default_cpu` if the run got ``SCHED_FIFO``, else not pinned.
    fifo_priority : int or AUTO, optional
        Run the loop's thread under ``SCHED_FIFO`` at this priority (1-99;
        needs root or CAP_SYS_NICE; falls back to normal scheduling without).
        ``AUTO``: :data:`DEFAULT_FIFO_PRIORITY`. A busy-waiting FIFO thread takes the CPU
        from everything else on that core during its spin; keep ``busy_wait_s``
        well below the period, or the kernel's RT throttling stops the thread
        for ~50 ms every second (a warning says so).
    timer_slack_ns : int, optional
        Timer slack of the loop's thread during the run (Linux); None leaves it.
    switch_interval_s : float, optional
        ``sys.setswitchinterval`` during the run (process-wide; restored
        after); None leaves it. Keeps other Python threads of the process from
        holding the GIL for long when the loop wakes up.
    max_sleep_s : float
        Longest single sleep (s, clock time), so :meth:`stop` is seen within it
        even at a low rate.

    Notes
    -----
    On the project's shared 2-core VM, deadlines missed come mostly from the
    OS handing the CPU to other processes while the loop sleeps; pinning plus
    ``SCHED_FIFO`` (``cpus=[1], fifo_priority=50``, as root) is what keeps
    them under 0.1 % there when other work is running (benchmarks/bench_rt.py).
    Other Python threads of the same process compete for the GIL: run the
    1 kHz loop in its own process when the rest of the program is CPU-bound.

    Examples
    --------
    >>> from mavform.core.clock import SimClock
    >>> seen = []
    >>> loop = RealTimeLoop(100.0, clock=SimClock())
    >>> stats = loop.run(lambda k, td, t: seen.append(td), max_ticks=3)
    >>> seen, stats.ticks
    ([0.0, 0.01, 0.02], 3)
    """

    def __init__(
        self,
        rate_hz: float = 1000.0,
        busy_wait_s: float = DEFAULT_BUSY_WAIT_S,
        clock: Clock | None = None,
        *,
        history: int = 65_536,
        disable_gc: bool = True,
        cpus: Iterable[int] | str | None = None,
        fifo_priority: int | str | None = None,
        timer_slack_ns: int | None = DEFAULT_TIMER_SLACK_NS,
        switch_interval_s: float | None = DEFAULT_SWITCH_INTERVAL_S,
        max_sleep_s: float = 0.05,
    ) -> None:
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        if not (math.isfinite(busy_wait_s) and busy_wait_s >= 0.0):
            raise ValueError(f"busy_wait_s must be finite and >= 0, got {busy_wait_s!r}")
        if int(history) < 1:
            raise ValueError(f"history must be >= 1, got {history!r}")
        if not (math.isfinite(max_sleep_s) and max_sleep_s > 0.0):
            raise ValueError(f"max_sleep_s must be finite and > 0, got {max_sleep_s!r}")
        if fifo_priority is not None and fifo_priority != AUTO and \
                not 1 <= int(fifo_priority) <= 99:
            raise ValueError(f"fifo_priority must be in 1..99 or AUTO, got {fifo_priority!r}")
        if fifo_priority is not None and busy_wait_s >= 0.9 / rate_hz:
            warnings.warn(
                "RealTimeLoop: a SCHED_FIFO loop that busy-waits most of its period is "
                "throttled by the kernel (sched_rt_runtime_us: ~50 ms stopped every second); "
                "keep busy_wait_s well below the period", RuntimeWarning, stacklevel=2)
        if timer_slack_ns is not None and int(timer_slack_ns) < 1:
            raise ValueError(f"timer_slack_ns must be >= 1 (or None), got {timer_slack_ns!r}")
        if switch_interval_s is not None and not (
                math.isfinite(switch_interval_s) and switch_interval_s > 0.0):
            raise ValueError(f"switch_interval_s must be > 0 (or None), got {switch_interval_s!r}")
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.busy_wait_s = float(busy_wait_s)
        self.clock: Clock = RealClock() if clock is None else clock
        self.disable_gc = bool(disable_gc)
        self.cpus = (cpus if cpus is None or cpus == AUTO
                     else tuple(sorted({int(c) for c in cpus})))
        self.fifo_priority = (fifo_priority if fifo_priority is None or fifo_priority == AUTO
                              else int(fifo_priority))
        self.timer_slack_ns = None if timer_slack_ns is None else int(timer_slack_ns)
        self.switch_interval_s = None if switch_interval_s is None else float(switch_interval_s)
        self.max_sleep_s = float(max_sleep_s)
        n = int(history)
        self._late = array("d", bytes(8 * n))  # lateness ring (s)
        self._dur = array("d", bytes(8 * n))  # step duration ring (s)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # held while a run is in progress
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._reset_counters()

    # ------------------------------------------------------------------ control

    def stop(self) -> None:
        """Ask the loop to stop (thread-safe): it ends after the current step or wait."""
        self._stop.set()

    @property
    def running(self) -> bool:
        """True while a run is in progress."""
        return self._lock.locked()

    @property
    def environment(self) -> dict:
        """The OS settings of the current (from its first tick on) or last run: the
        ``LoopStats`` fields ``gc_disabled`` .. ``affinity_error``; see
        :func:`describe_realtime`."""
        return dict(self._env)

    @property
    def t0(self) -> float:
        """Deadline of tick 0 of the current or last run (s), NaN before any run."""
        return self._t0

    def deadline(self, k: int) -> float:
        """Deadline of tick ``k`` of the current or last run (s): ``t0 + k / rate_hz``."""
        return self._t0 + k / self.rate_hz

    def run(
        self,
        step: StepFn,
        duration: float | None = None,
        max_ticks: int | None = None,
        t0: float | None = None,
        *,
        on_start: Callable[[dict], object] | None = None,
    ) -> LoopStats:
        """Run ``step(k, t_deadline, t_actual)`` at each deadline, in this thread.

        Parameters
        ----------
        step : callable ``(k, t_deadline, t_actual) -> Any``
            Called once per tick that runs; ``k`` skips the missed ticks.
        duration : float, optional
            Run the ticks with deadline ``< t0 + duration`` (s, clock time).
        max_ticks : int, optional
            Stop after this many steps.
        t0 : float, optional
            Clock time of tick 0 (s); ``clock.now()`` at the start by default.
        on_start : callable ``(environment) -> Any``, optional
            Called once, with :attr:`environment`, when the OS settings are in force,
            before the first tick (e.g. to say what the run got).

        Returns
        -------
        LoopStats
            Also available afterwards from :meth:`stats`. An exception raised
            by ``step`` ends the run and propagates (statistics cover the ticks
            before it; process and thread settings are restored).
        """
        self._check_args(duration, max_ticks, t0)
        self._acquire()
        self._stop.clear()
        return self._run(step, duration, max_ticks, t0, on_start)

    def run_in_thread(
        self,
        step: StepFn,
        duration: float | None = None,
        max_ticks: int | None = None,
        t0: float | None = None,
        *,
        name: str = "mavform-rt",
        daemon: bool = True,
    ) -> threading.Thread:
        """Start :meth:`run` in a new thread and return it; see :meth:`join`."""
        self._check_args(duration, max_ticks, t0)
        self._acquire()  # here, so that a stop() right after this call is not lost
        self._stop.clear()
        self._error = None

        def target() -> None:
            try:
                self._run(step, duration, max_ticks, t0)
            except BaseException as exc:  # noqa: BLE001 - handed to join()
                self._error = exc

        try:
            self._thread = threading.Thread(target=target, name=name, daemon=daemon)
            self._thread.start()
        except BaseException:
            self._lock.release()
            raise
        return self._thread

    def join(self, timeout: float | None = None) -> LoopStats:
        """Wait for a :meth:`run_in_thread` run to end; re-raise its step's exception.

        Raises ``TimeoutError`` if it is still running after ``timeout`` s (wall).
        """
        th = self._thread
        if th is not None:
            th.join(timeout)
            if th.is_alive():
                raise TimeoutError(f"RealTimeLoop still running after {timeout} s")
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        return self.stats()

    # ------------------------------------------------------------------ the loop

    def _reset_counters(self) -> None:
        self._t0 = math.nan
        self._ticks = 0
        self._missed = 0
        self._late_max = math.nan
        self._step_max = math.nan
        self._behind_max = math.nan
        self._first_actual = math.nan
        self._last_actual = math.nan
        self._t_end = math.nan
        self._env: dict = dict(_Environment.NOTHING)

    @staticmethod
    def _check_args(duration: float | None, max_ticks: int | None, t0: float | None) -> None:
        if duration is not None and not (duration >= 0.0):
            raise ValueError(f"duration must be >= 0, got {duration!r}")
        if max_ticks is not None and int(max_ticks) < 0:
            raise ValueError(f"max_ticks must be >= 0, got {max_ticks!r}")
        if t0 is not None and not math.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {t0!r}")

    def _acquire(self) -> None:
        if not self._lock.acquire(blocking=False):
            raise RuntimeError("RealTimeLoop is already running")

    def _run(self, step: StepFn, duration: float | None, max_ticks: int | None,
             t0: float | None, on_start: Callable[[dict], object] | None = None) -> LoopStats:
        """One run; the caller holds ``self._lock``, released here (possibly in another thread)."""
        try:
            self._reset_counters()
            env = _Environment(self.disable_gc, self.cpus, self.fifo_priority,
                               self.timer_slack_ns, self.switch_interval_s)
            with env:
                self._env = env.report()
                if on_start is not None:
                    on_start(self.environment)
                self._loop(step, duration, max_ticks, t0)
        finally:
            self._lock.release()
        return self.stats()

    def _loop(self, step: StepFn, duration: float | None, max_ticks: int | None,
              t0: float | None) -> None:
        # Everything the loop touches is a local: attribute look-ups are slow,
        # and nothing here allocates more than transient floats and ints.
        # (`if a > m: m = a` rather than max(): no call in the hot path.)
        clock = self.clock
        now = clock.now
        sleep_until = clock.sleep_until
        is_set = self._stop.is_set
        rate = self.rate_hz
        bw = self.busy_wait_s
        max_sleep = self.max_sleep_s
        late_ring = self._late
        dur_ring = self._dur
        n_ring = len(late_ring)

        if t0 is None:
            t0 = now()
        self._t0 = t0
        # k_end: index of the first tick not to run (deadline >= t0 + duration).
        if duration is None:
            k_end = sys.maxsize
        else:
            t_stop = t0 + duration
            k_end = _count_upto(t0, rate, t_stop)
            if k_end and t0 + (k_end - 1) / rate >= t_stop:
                k_end -= 1
        tick_limit = sys.maxsize if max_ticks is None else int(max_ticks)

        k = 0
        ticks = 0
        missed = 0
        j = 0
        late_max = -math.inf
        step_max = -math.inf
        behind_max = 0.0
        t = t0
        try:
            while k < k_end and ticks < tick_limit and not is_set():
                td = t0 + k / rate
                t = now()
                if t < td:
                    t_wake = td - bw
                    while t < t_wake and not is_set():
                        sleep_until(t_wake if t_wake - t <= max_sleep else t + max_sleep)
                        t = now()
                    if is_set():
                        break
                    while t < td:  # busy-wait the tail
                        t_prev = t
                        t = now()
                        if t == t_prev:  # the clock is not moving on its own: simulated
                            sleep_until(td)
                            t = now()
                if t >= t0 + (k + 1) / rate:
                    # Behind by more than a period (the step, or the OS during the
                    # wait, overran): jump to the latest passed deadline, count the rest.
                    if t - td > behind_max:
                        behind_max = t - td
                    k_new = _count_upto(t0, rate, t) - 1
                    if k_new >= k_end:
                        missed += k_end - k
                        k = k_end
                        break
                    missed += k_new - k
                    k = k_new
                    td = t0 + k / rate
                step(k, td, t)
                t_done = now()
                lateness = t - td
                d = t_done - t
                late_ring[j] = lateness
                dur_ring[j] = d
                j += 1
                if j == n_ring:
                    j = 0
                if lateness > late_max:
                    late_max = lateness
                if d > step_max:
                    step_max = d
                if ticks == 0:
                    self._first_actual = t
                ticks += 1
                k += 1
                # Published every tick so stats() is live from another thread.
                self._ticks = ticks
                self._missed = missed
                self._last_actual = t
        finally:
            self._ticks = ticks
            self._missed = missed
            self._late_max = late_max if ticks else math.nan
            self._step_max = step_max if ticks else math.nan
            self._behind_max = max(behind_max, self._late_max) if ticks else behind_max
            self._t_end = now()

    # ------------------------------------------------------------------ results

    def stats(self) -> LoopStats:
        """Timing statistics of the current (live) or last run."""
        ticks = self._ticks
        n_ring = len(self._late)
        window = min(ticks, n_ring)
        late = np.frombuffer(self._late, dtype=np.float64)[:window].copy()
        dur = np.frombuffer(self._dur, dtype=np.float64)[:window].copy()
        missed = self._missed
        nan = math.nan

        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) * 1e6 if a.size else nan

        span = self._last_actual - self._first_actual
        mean_rate = (ticks - 1) / span if ticks >= 2 and span > 0.0 else nan
        t_end = self._t_end if not math.isnan(self._t_end) else self.clock.now()
        late_max = self._late_max
        step_max = self._step_max
        if math.isnan(late_max) and window:  # live: maxima over the ring so far
            late_max, step_max = float(late.max()), float(dur.max())
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=ticks,
            missed=missed,
            missed_fraction=missed / (ticks + missed) if ticks + missed else 0.0,
            duration_s=t_end - self._t0,
            mean_rate_hz=mean_rate,
            lateness_mean_us=float(late.mean()) * 1e6 if window else nan,
            lateness_p50_us=pct(late, 50.0),
            lateness_p99_us=pct(late, 99.0),
            lateness_max_us=late_max * 1e6,
            behind_max_us=(late_max if math.isnan(self._behind_max) else self._behind_max) * 1e6,
            step_p50_us=pct(dur, 50.0),
            step_p99_us=pct(dur, 99.0),
            step_max_us=step_max * 1e6,
            window=window,
            busy_wait_us=self.busy_wait_s * 1e6,
            **self._env,
        )

    def __repr__(self) -> str:
        return (f"RealTimeLoop(rate_hz={self.rate_hz:g}, busy_wait_s={self.busy_wait_s:g}, "
                f"clock={self.clock!r})")


# ---------------------------------------------------------------------- OS settings


def default_cpu() -> int | None:
    """The CPU an :data:`AUTO` real-time loop is pinned to: the last one this process
    may run on (Linux steers most interrupts and housekeeping to CPU 0); None with a
    single CPU or where affinity is not supported."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1] if len(cpus) > 1 else None


def describe_realtime(env: dict, off: str | None = None) -> str:
    """One line saying what scheduling a run got, from :attr:`RealTimeLoop.environment`
    (or ``LoopStats.as_dict()``): ``"real time: SCHED_FIFO 50 on CPU 1"``,
    ``"real time: not permitted (EPERM), normal scheduling"``; ``off`` names why
    real time was not asked for (``"real time: off (--no-rt), normal scheduling"``)."""
    cpus = env.get("affinity")
    on = f" on CPU{'s' if cpus and len(cpus) > 1 else ''} {','.join(map(str, cpus))}" \
        if cpus else ""
    pin_err = f" (pinning refused: {env['affinity_error']})" if env.get("affinity_error") else ""
    if env.get("fifo_priority") is not None:
        return f"real time: SCHED_FIFO {env['fifo_priority']}{on}{pin_err}"
    if env.get("fifo_error"):
        return f"real time: not permitted ({env['fifo_error']}), normal scheduling{on}{pin_err}"
    return f"real time: {'off' if off is None else f'off ({off})'}, normal scheduling{on}{pin_err}"


def _errno_name(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno, str(exc.errno)) if exc.errno else str(exc)


class _Environment:
    """Apply the run's process/thread settings, each with a graceful fallback; undo on exit."""

    NOTHING: ClassVar[dict] = {"gc_disabled": False, "affinity": None, "fifo_priority": None,
                               "timer_slack_ns": None, "switch_interval_us": None,
                               "fifo_error": None, "affinity_error": None}

    def __init__(self, disable_gc: bool, cpus: tuple[int, ...] | str | None,
                 fifo_priority: int | str | None, timer_slack_ns: int | None,
                 switch_interval_s: float | None) -> None:
        self._want_switch = switch_interval_s
        self._old_switch: float | None = None
        self.switch_interval_us: float | None = None
        self._want_gc_off = disable_gc
        self._want_cpus = cpus
        self._want_fifo = fifo_priority
        self._want_slack = timer_slack_ns
        self._gc_was_enabled = False
        self._old_affinity: set[int] | None = None
        self._old_sched: tuple[int, int] | None = None
        self._old_slack: int | None = None
        self.gc_disabled = False
        self.affinity: tuple[int, ...] | None = None
        self.fifo_priority: int | None = None
        self.timer_slack_ns: int | None = None
        self.fifo_error: str | None = None
        self.affinity_error: str | None = None

    def report(self) -> dict:
        return {"gc_disabled": self.gc_disabled, "affinity": self.affinity,
                "fifo_priority": self.fifo_priority, "timer_slack_ns": self.timer_slack_ns,
                "switch_interval_us": self.switch_interval_us, "fifo_error": self.fifo_error,
                "affinity_error": self.affinity_error}

    def __enter__(self) -> Self:
        if self._want_gc_off:
            self._gc_was_enabled = gc.isenabled()
            gc.disable()
            self.gc_disabled = True
        if self._want_switch is not None:
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self._want_switch)
            self.switch_interval_us = round(sys.getswitchinterval() * 1e6, 3)
        fifo = DEFAULT_FIFO_PRIORITY if self._want_fifo == AUTO else self._want_fifo
        if fifo is not None:
            if not hasattr(os, "sched_setscheduler"):
                self.fifo_error = "not supported here"
            else:
                try:
                    old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
                    self._old_sched = old
                    self.fifo_priority = fifo
                except OSError as exc:  # EPERM: neither root nor CAP_SYS_NICE
                    self.fifo_error = _errno_name(exc)
        cpus = self._want_cpus
        if cpus == AUTO:  # pinned only when real time: a normal thread is better free to move
            cpu = default_cpu() if self.fifo_priority is not None else None
            cpus = None if cpu is None else (cpu,)
        if cpus is not None:
            if not hasattr(os, "sched_setaffinity"):
                self.affinity_error = "not supported here"
            else:
                try:
                    self._old_affinity = os.sched_getaffinity(0)  # 0: the calling thread
                    os.sched_setaffinity(0, cpus)
                    self.affinity = tuple(sorted(os.sched_getaffinity(0)))
                except OSError as exc:
                    self._old_affinity = None
                    self.affinity_error = _errno_name(exc)
        if self._want_slack is not None:
            prctl = _prctl()
            if prctl is not None:
                old = prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
                if old > 0 and prctl(_PR_SET_TIMERSLACK, self._want_slack, 0, 0, 0) == 0:
                    self._old_slack = old
                    self.timer_slack_ns = self._want_slack
        return self

    def __exit__(self, *exc: object) -> None:
        if self._old_slack is not None:
            prctl = _prctl()
            if prctl is not None:
                prctl(_PR_SET_TIMERSLACK, self._old_slack, 0, 0, 0)
        if self._old_sched is not None:
            try:
                policy, prio = self._old_sched
                os.sched_setscheduler(0, policy, os.sched_param(prio))
            except OSError:
                pass
        if self._old_affinity is not None:
            try:
                os.sched_setaffinity(0, self._old_affinity)
            except OSError:
                pass
        if self._old_switch is not None:
            sys.setswitchinterval(self._old_switch)
        if self.gc_disabled and self._gc_was_enabled:
            gc.enable()


_PRCTL: Callable[..., int] | None | bool = False  # False: not looked up yet


def _prctl() -> Callable[..., int] | None:
    """libc ``prctl`` (Linux), or None where there is none."""
    global _PRCTL
    if _PRCTL is False:
        _PRCTL = None
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
                fn = libc.prctl
                fn.restype = ctypes.c_int
                fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong,
                               ctypes.c_ulong]
                _PRCTL = fn
            except (OSError, AttributeError):
                _PRCTL = None
    return _PRCTL  # type: ignore[return-value]
