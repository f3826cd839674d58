"""The real-time loop (mavform.core.rt): absolute deadlines, skip policy, stop, statistics.

Everything but one smoke test runs on simulated clocks, so no assertion here
depends on how busy the machine is.
"""

from __future__ import annotations

import gc
import math
import sys
import threading
import time

import numpy as np
import pytest

from mavform.core.clock import Clock, RealClock, SimClock
from mavform.core.rt import LoopStats, RealTimeLoop

pytestmark = pytest.mark.exclusive      # a 1 kHz loop in wall time: nothing beside it (conftest)


class ScriptedClock(Clock):
    """A simulated clock whose waits overshoot by scripted amounts (s)."""

    def __init__(self, overshoot=lambda i: 0.0, start: float = 0.0):
        self.t = start
        self.overshoot = overshoot
        self.sleeps = 0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        if t > self.t:
            self.t = t + self.overshoot(self.sleeps)
        self.sleeps += 1


# ---------------------------------------------------------------- deadlines


def test_deadlines_are_exactly_t0_plus_k_over_rate_for_a_million_ticks():
    n, rate, t0 = 1_000_000, 1000.0, 12.345
    clock = SimClock()
    td_seen = np.empty(n)
    ta_seen = np.empty(n)
    k_seen = np.empty(n, dtype=np.int64)

    def step(k, td, ta):
        td_seen[k] = td
        ta_seen[k] = ta
        k_seen[k] = k

    stats = RealTimeLoop(rate, clock=clock).run(step, max_ticks=n, t0=t0)
    expected = t0 + np.arange(n) / rate  # one rounding per tick, as the loop does
    assert stats.ticks == n and stats.missed == 0
    assert np.array_equal(k_seen, np.arange(n))
    assert np.array_equal(td_seen, expected)
    assert np.array_equal(ta_seen, expected)  # a SimClock wakes exactly on time
    assert td_seen[-1] == t0 + 999.999
    assert stats.lateness_max_us == 0.0


def test_a_costly_step_does_not_shift_the_grid():
    # Each step takes 0.7 of a period: with sleep(dt) every tick would start
    # 0.7 ms later than the last; on absolute deadlines none does.
    rate = 1000.0
    clock = SimClock()
    starts = []

    def step(k, td, ta):
        starts.append(ta)
        clock.advance(0.7e-3)

    stats = RealTimeLoop(rate, clock=clock).run(step, duration=10.0)
    assert stats.ticks == 10_000 and stats.missed == 0
    assert starts == [k / rate for k in range(10_000)]
    assert stats.step_p50_us == pytest.approx(700.0, abs=1e-3)
    assert stats.mean_rate_hz == pytest.approx(1000.0, rel=1e-9)


def test_duration_runs_the_ticks_before_t0_plus_duration():
    seen = []
    RealTimeLoop(1000.0, clock=SimClock()).run(lambda k, td, ta: seen.append(k), duration=1.0)
    assert seen == list(range(1000))  # tick 1000 is at t0 + 1.0: not run
    seen.clear()
    RealTimeLoop(50.0, clock=SimClock(3.0)).run(lambda k, td, ta: seen.append(td),
                                                duration=0.1, t0=3.0)
    assert seen == [3.0 + k / 50.0 for k in range(5)]


def test_future_t0_waits_and_busy_wait_works_on_a_simulated_clock():
    clock = SimClock()
    seen = []
    loop = RealTimeLoop(100.0, busy_wait_s=0.004, clock=clock)
    loop.run(lambda k, td, ta: seen.append((td, ta)), max_ticks=3, t0=5.0)
    assert seen == [(5.0, 5.0), (5.01, 5.01), (5.02, 5.02)]
    assert loop.t0 == 5.0 and loop.deadline(2) == 5.02


# ---------------------------------------------------------------- falling behind


def test_overrun_skips_to_the_latest_deadline_and_counts_the_missed():
    rate = 1000.0
    clock = SimClock()
    seen = []
    cost = {10: 2.5e-3, 20: 100.2e-3}  # step k overruns by this much (s)

    def step(k, td, ta):
        seen.append((k, td, ta))
        clock.advance(cost.get(k, 1e-5))

    stats = RealTimeLoop(rate, clock=clock).run(step, duration=0.2)
    ks = [k for k, _, _ in seen]
    # 10 runs at 10 ms, ends at 12.5 ms: deadlines 11 and 12 passed -> 11 missed, 12 runs late.
    assert ks[:13] == list(range(13))[:11] + [12, 13]
    _, td12, ta12 = seen[11]
    assert td12 == 0.012 and ta12 - td12 == pytest.approx(0.5e-3)
    # 20 runs at ~20 ms and ends at ~120.2 ms: 21..119 missed, 120 runs 0.2 ms late.
    i20 = ks.index(20)
    assert ks[i20 + 1] == 120
    assert seen[i20 + 1][2] - seen[i20 + 1][1] == pytest.approx(0.2e-3, abs=1e-9)
    assert stats.missed == 1 + 99
    assert stats.ticks + stats.missed == 200  # every deadline is run or counted missed
    assert stats.missed_fraction == pytest.approx(100 / 200)
    # Lateness of a tick that runs is always under a period; the stall is kept apart.
    assert all(0.0 <= ta - td < 1.0 / rate for _, td, ta in seen)
    assert stats.lateness_max_us < 1000.0
    assert stats.behind_max_us == pytest.approx(100.2e3 - 1e3, abs=0.1)


def test_no_burst_after_a_stall():
    # After a stall the loop runs one tick, not one per missed deadline.
    clock = SimClock()
    calls_at = []

    def step(k, td, ta):
        calls_at.append(clock.now())
        if k == 5:
            clock.advance(0.05)  # 50 periods

    RealTimeLoop(1000.0, clock=clock).run(step, duration=0.1)
    after = [t for t in calls_at if t > 0.005]
    # No two calls at the same instant (a burst would call several at t = 55 ms).
    assert len(after) == len(set(after))


def test_late_wake_up_is_skipped_too():
    # The OS (here: the clock) wakes the loop 2.3 periods late at its 4th sleep.
    clock = ScriptedClock(overshoot=lambda i: 2.3e-3 if i == 3 else 0.0)
    seen = []
    stats = RealTimeLoop(1000.0, busy_wait_s=0.0, clock=clock).run(
        lambda k, td, ta: seen.append((k, ta - td)), duration=0.01, t0=0.0)
    ks = [k for k, _ in seen]
    assert 4 not in ks and 5 not in ks and 6 in ks
    assert stats.missed == 2
    assert all(0.0 <= late < 1e-3 for _, late in seen)


def test_skip_past_the_end_counts_only_ticks_of_the_run():
    clock = SimClock()

    def step(k, td, ta):
        if k == 7:
            clock.advance(1.0)  # far past the end of a 10-tick run

    stats = RealTimeLoop(1000.0, clock=clock).run(step, duration=0.01)
    assert stats.ticks == 8
    assert stats.missed == 2
    assert stats.ticks + stats.missed == 10


# ---------------------------------------------------------------- stopping


def test_max_ticks_and_stop_from_the_step():
    loop = RealTimeLoop(1000.0, clock=SimClock())
    assert loop.run(lambda k, td, ta: None, max_ticks=17).ticks == 17

    def step(k, td, ta):
        if k == 5:
            loop.stop()

    assert loop.run(step).ticks == 6  # no duration: runs until stop()
    assert loop.run(lambda k, td, ta: None, max_ticks=3).ticks == 3  # a new run clears stop


def test_stop_from_another_thread_real_clock():
    loop = RealTimeLoop(1000.0)
    th = loop.run_in_thread(lambda k, td, ta: None)
    deadline = time.monotonic() + 10.0
    while loop.stats().ticks < 10 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert loop.running
    loop.stop()
    stats = loop.join(timeout=10.0)
    assert not th.is_alive() and not loop.running
    assert stats.ticks >= 10


def test_stop_interrupts_a_long_wait():
    # At 0.1 Hz a tick is 10 s away; stop() must not wait for it.
    loop = RealTimeLoop(0.1, max_sleep_s=0.02)
    loop.run_in_thread(lambda k, td, ta: None)
    time.sleep(0.1)
    w0 = time.perf_counter()
    loop.stop()
    stats = loop.join(timeout=5.0)
    assert time.perf_counter() - w0 < 5.0
    assert stats.ticks == 1  # tick 0 at t0 only


def test_step_exception_propagates_and_restores_gc():
    assert gc.isenabled()
    inside = []

    def step(k, td, ta):
        inside.append(gc.isenabled())
        if k == 3:
            raise RuntimeError("boom")

    loop = RealTimeLoop(1000.0, clock=SimClock())
    with pytest.raises(RuntimeError, match="boom"):
        loop.run(step)
    assert inside == [False] * 4  # gc off during the run
    assert gc.isenabled()  # and back on after
    assert loop.stats().ticks == 3  # the ticks before the failing one
    assert not loop.running

    loop.run_in_thread(step)
    with pytest.raises(RuntimeError, match="boom"):
        loop.join(timeout=10.0)


def test_gc_left_alone_when_asked():
    inside = []
    RealTimeLoop(1000.0, clock=SimClock(), disable_gc=False).run(
        lambda k, td, ta: inside.append(gc.isenabled()), max_ticks=2)
    assert inside == [True, True]


def test_a_loop_runs_once_at_a_time():
    loop = RealTimeLoop(1000.0, clock=SimClock())
    with pytest.raises(RuntimeError, match="already running"):
        loop.run(lambda k, td, ta: loop.run(lambda *a: None, max_ticks=1), max_ticks=1)


# ---------------------------------------------------------------- statistics


def test_stats_from_known_lateness_and_step_cost():
    n, rate = 1000, 1000.0
    late = np.array([(k % 10) * 50e-6 + (k % 3) * 7e-6 for k in range(n)])  # < period
    cost = np.array([100e-6 + (k % 7) * 10e-6 for k in range(n)])
    clock = ScriptedClock(overshoot=lambda i: late[i], start=0.9995)

    def step(k, td, ta):
        clock.t += cost[k]

    # t0 in the future: every tick (tick 0 too) is reached by one scripted sleep.
    stats = RealTimeLoop(rate, busy_wait_s=0.0, clock=clock).run(step, max_ticks=n, t0=1.0)
    assert stats.ticks == n and stats.missed == 0 and stats.missed_fraction == 0.0
    assert stats.window == n
    tol = 1e-6  # us: float noise of t_actual - t_deadline near t = 1 s
    assert stats.lateness_p50_us == pytest.approx(np.percentile(late, 50) * 1e6, abs=tol)
    assert stats.lateness_p99_us == pytest.approx(np.percentile(late, 99) * 1e6, abs=tol)
    assert stats.lateness_max_us == pytest.approx(late.max() * 1e6, abs=tol)
    assert stats.lateness_mean_us == pytest.approx(late.mean() * 1e6, abs=tol)
    assert stats.step_p50_us == pytest.approx(np.percentile(cost, 50) * 1e6, abs=tol)
    assert stats.step_p99_us == pytest.approx(np.percentile(cost, 99) * 1e6, abs=tol)
    assert stats.step_max_us == pytest.approx(cost.max() * 1e6, abs=tol)
    starts = 1.0 + np.arange(n) / rate + late
    assert stats.mean_rate_hz == pytest.approx((n - 1) / (starts[-1] - starts[0]), rel=1e-9)
    assert stats.duration_s == pytest.approx(starts[-1] + cost[-1] - 1.0, abs=1e-12)


def test_percentiles_over_the_ring_maxima_over_the_run():
    n, history = 1000, 64
    late = np.where(np.arange(n) < 10, 900e-6, 10e-6)  # bad start, then steady
    clock = ScriptedClock(overshoot=lambda i: late[i], start=0.9995)
    stats = RealTimeLoop(1000.0, busy_wait_s=0.0, clock=clock, history=history).run(
        lambda k, td, ta: None, max_ticks=n, t0=1.0)
    assert stats.window == history
    assert stats.lateness_p99_us == pytest.approx(10.0, abs=1e-6)  # last 64 ticks only
    assert stats.lateness_max_us == pytest.approx(900.0, abs=1e-6)  # whole run


def test_stats_before_any_tick_and_as_dict():
    loop = RealTimeLoop(1000.0, clock=SimClock())
    s = loop.run(lambda k, td, ta: None, max_ticks=0)
    assert isinstance(s, LoopStats)
    assert s.ticks == 0 and s.missed == 0 and math.isnan(s.lateness_p50_us)
    d = s.as_dict()
    assert d["lateness_p50_us"] is None and d["ticks"] == 0
    s = loop.run(lambda k, td, ta: None, max_ticks=5)
    assert "mean rate" in s.table()
    assert s.as_dict()["ticks"] == 5


@pytest.mark.parametrize("kwargs", [
    {"rate_hz": 0.0}, {"rate_hz": math.nan}, {"busy_wait_s": -1e-6}, {"history": 0},
    {"fifo_priority": 0}, {"timer_slack_ns": 0}, {"max_sleep_s": 0.0},
])
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ValueError):
        RealTimeLoop(**kwargs)


def test_bad_run_arguments_are_rejected():
    loop = RealTimeLoop(clock=SimClock())
    with pytest.raises(ValueError):
        loop.run(lambda *a: None, duration=-1.0)
    with pytest.raises(ValueError):
        loop.run(lambda *a: None, max_ticks=-1)
    with pytest.raises(ValueError):
        loop.run(lambda *a: None, t0=math.nan)


# ---------------------------------------------------------------- real time


def test_real_time_smoke_half_a_second_at_1khz():
    # Very loose bounds only: this runs on a shared, noisy machine.
    rate = 1000.0
    lateness = []
    loop = RealTimeLoop(rate, clock=RealClock())
    stats = loop.run(lambda k, td, ta: lateness.append(ta - td), duration=0.5)
    assert stats.ticks > 400
    assert stats.ticks + stats.missed == 500  # each deadline is run or counted missed
    assert all(0.0 <= x < 1.0 / rate for x in lateness)  # the skip policy's invariant
    assert stats.mean_rate_hz > 500.0


def _fifo_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (asked of a child, which then exits)."""
    import subprocess
    import sys

    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def test_auto_is_sched_fifo_and_pinned_when_permitted_else_normal_and_free():
    import os

    from mavform.core.rt import AUTO, DEFAULT_FIFO_PRIORITY, default_cpu, describe_realtime

    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    seen, started = [], []
    loop = RealTimeLoop(1000.0, busy_wait_s=0.0, cpus=AUTO, fifo_priority=AUTO)
    s = loop.run(lambda k, td, ta: seen.append((os.sched_getscheduler(0),
                                                os.sched_getaffinity(0))),
                 max_ticks=3, on_start=started.append)
    assert s.ticks == 3 and len(started) == 1 and started[0] == loop.environment
    line = describe_realtime(started[0])
    if _fifo_permitted():
        cpu = default_cpu()
        assert seen[0] == (os.SCHED_FIFO, {cpu} if cpu is not None else before[1])
        assert (s.fifo_priority, s.fifo_error) == (DEFAULT_FIFO_PRIORITY, None)
        want = f"real time: SCHED_FIFO {DEFAULT_FIFO_PRIORITY}"
        assert line == want + (f" on CPU {cpu}" if cpu is not None else "")
    else:
        assert seen[0] == before                      # normal scheduling, not pinned
        assert s.fifo_priority is None and s.affinity is None and s.fifo_error
        assert line == f"real time: not permitted ({s.fifo_error}), normal scheduling"
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before     # restored


def test_describe_realtime_lines():
    from mavform.core.rt import describe_realtime

    nothing = {"fifo_priority": None, "affinity": None, "fifo_error": None,
               "affinity_error": None}
    assert describe_realtime({**nothing, "fifo_priority": 50, "affinity": (1,)}) == \
        "real time: SCHED_FIFO 50 on CPU 1"
    assert describe_realtime({**nothing, "fifo_error": "EPERM"}) == \
        "real time: not permitted (EPERM), normal scheduling"
    assert describe_realtime(nothing, "--no-rt") == "real time: off (--no-rt), normal scheduling"
    assert describe_realtime({**nothing, "affinity": (0, 1)}) == \
        "real time: off, normal scheduling on CPUs 0,1"


def test_settings_fall_back_gracefully():
    # Pinning, SCHED_FIFO and timer slack are attempts: the run works whether they take.
    import os

    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    before = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    loop = RealTimeLoop(1000.0, clock=SimClock(), cpus=cpus[-1:], fifo_priority=1,
                        timer_slack_ns=1000)
    s = loop.run(lambda k, td, ta: None, max_ticks=10)
    assert s.ticks == 10
    assert s.affinity in (None, tuple(cpus[-1:]))
    assert s.fifo_priority in (None, 1)
    if before is not None:
        assert os.sched_getaffinity(0) == before  # restored
    if hasattr(os, "sched_getscheduler"):
        assert os.sched_getscheduler(0) != os.SCHED_FIFO  # restored


def test_run_in_thread_gives_live_stats_on_a_simulated_clock():
    clock = SimClock()
    gate = threading.Event()

    def step(k, td, ta):
        if k == 100:
            gate.wait(10.0)  # hold the loop so the main thread can look at it

    loop = RealTimeLoop(1000.0, clock=clock)
    loop.run_in_thread(step, max_ticks=200)
    deadline = time.monotonic() + 10.0
    while loop.stats().ticks < 100 and time.monotonic() < deadline:
        time.sleep(0.001)
    live = loop.stats()
    assert live.ticks == 100 and live.lateness_max_us == 0.0
    gate.set()
    assert loop.join(timeout=10.0).ticks == 200


def test_hot_path_allocates_nothing_that_lives():
    # Memory held after (and peak during) a long run does not grow with its length.
    import tracemalloc

    def peak_for(n):
        loop = RealTimeLoop(1000.0, clock=SimClock(), history=1024)
        tracemalloc.start()
        try:
            loop.run(lambda k, td, ta: None, max_ticks=n)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return peak

    peak_for(1_000)  # warm up: first-call imports and caches
    small, large = peak_for(1_000), peak_for(50_000)
    assert large < small + 16_384  # bytes: a few transient objects, not 50 000 of anything


def test_run_in_thread_refuses_a_second_run_and_checks_arguments_at_once():
    gate = threading.Event()
    loop = RealTimeLoop(1000.0, clock=SimClock())
    with pytest.raises(ValueError):
        loop.run_in_thread(lambda *a: None, duration=-1.0)
    loop.run_in_thread(lambda k, td, ta: gate.wait(10.0), max_ticks=2)
    with pytest.raises(RuntimeError, match="already running"):
        loop.run_in_thread(lambda *a: None)
    with pytest.raises(RuntimeError, match="already running"):
        loop.run(lambda *a: None)
    gate.set()
    assert loop.join(timeout=10.0).ticks == 2


def test_stop_right_after_run_in_thread_is_not_lost():
    loop = RealTimeLoop(1000.0, clock=SimClock())
    loop.run_in_thread(lambda k, td, ta: None)  # no end but stop()
    loop.stop()
    assert loop.join(timeout=10.0).ticks >= 0  # it ended


def test_fifo_with_a_full_period_spin_warns():
    with pytest.warns(RuntimeWarning, match="throttled"):
        RealTimeLoop(1000.0, busy_wait_s=1e-3, fifo_priority=10)


def test_gil_switch_interval_set_during_the_run_and_restored():
    before = sys.getswitchinterval()
    inside = []
    s = RealTimeLoop(1000.0, clock=SimClock(), switch_interval_s=2e-4).run(
        lambda k, td, ta: inside.append(sys.getswitchinterval()), max_ticks=2)
    assert inside == [pytest.approx(2e-4)] * 2
    assert s.switch_interval_us == pytest.approx(200.0)
    assert sys.getswitchinterval() == before
    s = RealTimeLoop(1000.0, clock=SimClock(), switch_interval_s=None).run(
        lambda k, td, ta: inside.append(sys.getswitchinterval()), max_ticks=1)
    assert inside[-1] == before and s.switch_interval_us is None
