"""Clocks and periodic schedules (mavform.core.clock): exact deadlines, no drift."""

from __future__ import annotations

import math
import random
import time
from itertools import pairwise

import pytest

from mavform.core.clock import Clock, Periodic, RealClock, Schedule, SimClock, _count_upto

# ---------------------------------------------------------------- SimClock


def test_simclock_is_a_clock_and_starts_where_told():
    assert isinstance(SimClock(), Clock)
    assert SimClock().now() == 0.0
    assert SimClock(12.5).now() == 12.5


def test_simclock_advance_and_set():
    c = SimClock()
    assert c.advance(0.25) == 0.25
    c.set(1.0)
    assert c.now() == 1.0
    c.set(1.0)  # same time is fine
    assert c.now() == 1.0


@pytest.mark.parametrize("bad", [-1e-9, math.nan, math.inf])
def test_simclock_advance_rejects_bad_dt(bad):
    c = SimClock(3.0)
    with pytest.raises(ValueError):
        c.advance(bad)
    assert c.now() == 3.0  # unchanged


def test_simclock_never_goes_backwards():
    c = SimClock(5.0)
    with pytest.raises(ValueError, match="backwards"):
        c.set(4.0)
    c.sleep_until(4.0)  # a past deadline: no-op, no error
    assert c.now() == 5.0


def test_simclock_sleep_until_jumps_without_waiting():
    c = SimClock()
    w0 = time.perf_counter()
    c.sleep_until(3600.0)
    assert c.now() == 3600.0
    assert time.perf_counter() - w0 < 1.0  # it did not wait an hour
    with pytest.raises(ValueError):
        c.sleep_until(math.nan)


# ---------------------------------------------------------------- RealClock


def test_realclock_starts_at_zero_and_is_monotonic():
    c = RealClock()
    assert isinstance(c, Clock)
    t = [c.now() for _ in range(1000)]
    assert 0.0 <= t[0] < 1.0
    assert all(b >= a for a, b in pairwise(t))
    assert 100.0 <= RealClock(start=100.0).now() < 101.0


def test_realclock_speed_scales_wall_time_exactly():
    # now() is speed * (wall time since the epoch): bracket it by wall readings.
    c = RealClock(speed=10.0)
    w_before = time.perf_counter() - c.epoch
    t = c.now()
    w_after = time.perf_counter() - c.epoch
    assert 10.0 * w_before - 1e-6 <= t <= 10.0 * w_after + 1e-6
    assert c.speed == 10.0
    assert c.to_wall(t) == pytest.approx(c.epoch + t / 10.0, abs=1e-9)


def test_realclock_speed_10_sleeps_a_tenth_of_the_time():
    c = RealClock(speed=10.0)
    w0 = time.perf_counter()
    s0 = c.now()
    time.sleep(0.2)  # 0.2 s wall
    elapsed_sim = c.now() - s0
    assert 1.9 <= elapsed_sim <= 10.0  # ~2 s of sim time; generous upper bound (busy machine)

    target = c.now() + 2.0  # 2 s of sim time = 0.2 s of wall time
    w0 = time.perf_counter()
    c.sleep_until(target)
    wall = time.perf_counter() - w0
    assert c.now() >= target
    assert 0.19 <= wall <= 2.0


def test_realclock_sleep_until_past_returns_at_once():
    c = RealClock()
    w0 = time.perf_counter()
    c.sleep_until(-1.0)
    assert time.perf_counter() - w0 < 0.5


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_realclock_rejects_bad_speed(bad):
    with pytest.raises(ValueError, match="speed"):
        RealClock(speed=bad)


# ---------------------------------------------------------------- Periodic


def test_periodic_due_counts_ticks_up_to_and_including_t():
    p = Periodic(50.0)
    assert p.due(-1.0) == 0
    assert p.due(0.0) == 1  # tick 0 at t = start
    assert p.due(0.0) == 0  # already reported
    assert p.due(0.019) == 0
    assert p.due(0.02) == 1  # a time equal to a deadline counts it
    assert p.due(0.1) == 4  # 0.04, 0.06, 0.08, 0.10: fell behind, all reported
    assert p.count == 6
    assert p.next_deadline == 0.12
    assert p.due(0.05) == 0  # the past changes nothing


def test_periodic_deadlines_come_from_integer_k():
    p = Periodic(50.0, start=2.0)
    assert p.deadline(0) == 2.0
    assert p.deadline(1_800_000) == 2.0 + 36000.0
    # Summing the period drifts; the grid does not.
    acc = 2.0
    for _ in range(1_800_000 // 100):
        acc += p.period
    assert acc != p.deadline(18_000)  # float sum has drifted off the grid
    assert p.deadline(18_000) == 2.0 + 18_000 / 50.0


def test_periodic_50hz_for_10_hours_is_exactly_1_800_000_ticks():
    # Poll at 10 Hz of sim time over [0, 10 h): t = i / 10 exactly, from an integer i.
    p = Periodic(50.0)
    total = 0
    n_polls = 10 * 3600 * 10
    for i in range(n_polls):
        total += p.due(i / 10.0)
    # The last poll is at 35999.9 s; the tick at 36000 s belongs to the next hour.
    total += p.due(36000.0 - 1e-9)
    assert total == 1_800_000
    assert p.due(36000.0) == 1  # tick 1 800 000, exactly at 10 h
    assert p.count == 1_800_001


def test_periodic_irregular_polling_loses_and_duplicates_nothing():
    rng = random.Random(1)
    p = Periodic(1000.0, start=0.5)
    t, total = 0.0, 0
    while t < 1000.0:
        t += rng.uniform(0.0, 0.0137)  # jittery, sometimes slower than the rate
        total += p.due(t)
    assert total == _count_upto(0.5, 1000.0, t)
    assert p.deadline(total - 1) <= t < p.deadline(total)


@pytest.mark.parametrize("rate", [1.0, 3.0, 50.0, 1000.0, 333.3, 0.1])
def test_count_upto_matches_the_computed_deadlines(rate):
    rng = random.Random(7)
    start = 1.25
    for _ in range(2000):
        t = start + rng.uniform(-1.0, 1e5 / rate)
        n = _count_upto(start, rate, t)
        assert n >= 0
        if n:
            assert start + (n - 1) / rate <= t
        assert start + n / rate > t
    # Exact deadlines, far out: each one counts itself.
    for k in (0, 1, 999, 10**6, 123_456_789):
        assert _count_upto(start, rate, start + k / rate) == k + 1


def test_periodic_on_a_simclock_1khz_for_1000_s():
    clock = SimClock()
    p = Periodic(1000.0)
    ticks = 0
    while True:
        td = p.next_deadline
        if td >= 1000.0:
            break
        clock.sleep_until(td)
        ticks += p.due(clock.now())
    assert ticks == 1_000_000
    assert clock.now() == 999.999


def test_periodic_due_deadlines_and_reset():
    p = Periodic(4.0)
    assert list(p.due_deadlines(0.6)) == [0.0, 0.25, 0.5]
    assert list(p.due_deadlines(0.6)) == []
    p.reset(start=10.0)
    assert p.count == 0 and p.next_deadline == 10.0
    assert p.due(10.0) == 1


@pytest.mark.parametrize("bad", [0.0, -50.0, math.nan, math.inf])
def test_periodic_rejects_bad_rate(bad):
    with pytest.raises(ValueError, match="rate_hz"):
        Periodic(bad)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_periodic_due_rejects_bad_time(bad):
    p = Periodic(50.0)
    with pytest.raises(ValueError):
        p.due(bad)
    assert p.count == 0


# ---------------------------------------------------------------- Schedule


def test_schedule_multi_rate_counts_over_10_s():
    s = Schedule({"control": 1000, "mocap": 50, "heartbeat": 1})
    totals = dict.fromkeys(s, 0)
    for i in range(10_000):  # a 1 kHz sim loop over [0, 10 s)
        for name, n in s.due(i / 1000.0).items():
            totals[name] += n
    assert totals == {"control": 10_000, "mocap": 500, "heartbeat": 10}
    assert s.next_deadline() == 10.0
    assert s["mocap"].next_deadline == 10.0
    assert len(s) == 3


def test_schedule_needs_a_rate():
    with pytest.raises(ValueError):
        Schedule({})
