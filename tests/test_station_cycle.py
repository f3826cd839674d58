"""The real-time station's 50 Hz cycle follows the MOCAP frames' phase
(mavform.cli.station.cycle_shift): each deadline a few ms after a frame is due."""

import math
import random

import pytest

from mavform.cli.station import FRAME_MARGIN_S, cycle_shift

P = 0.02


def grid_phase(origin: float, t: float) -> float:
    return (t - origin) % P


@pytest.mark.parametrize("phase", [0.0, 0.001, 0.0099, 0.0101, 0.017, 0.0199])
def test_deadlines_land_margin_after_jittered_frames_at_any_phase(phase):
    rng = random.Random(1)
    origin = 1000.0
    arrivals = [origin + 3.0 + phase + k * P + rng.gauss(0, 0.001) for k in range(25)]
    s = cycle_shift(arrivals, origin, P)
    assert -P / 2 < s <= P / 2
    # On the moved grid a frame arrives FRAME_MARGIN_S before a deadline (its cycle's),
    # never on the far side of it: no two frames in one cycle, none missing in the next.
    since = [grid_phase(origin + s, t) for t in arrivals]      # s since the last deadline
    mean = sum(since) / len(since)
    assert math.isclose(mean, P - FRAME_MARGIN_S, abs_tol=0.0005)
    assert all(P - 2 * FRAME_MARGIN_S < d < P - 0.001 for d in since)


def test_locks_through_the_jitter_of_a_busy_start():
    rng = random.Random(2)
    arrivals = [0.007 + k * P + rng.gauss(0, 0.003) for k in range(25)]
    s = cycle_shift(arrivals, 0.0, P)            # 12 ms later, that is 8 ms earlier
    assert math.isclose(s % P, 0.007 + FRAME_MARGIN_S, abs_tol=0.002)


def test_no_shift_without_a_common_phase_or_enough_frames():
    origin = 0.0
    assert cycle_shift([origin + 0.003 + k * P for k in range(9)], origin, P) == 0.0
    # MOCAP at other rates on a 50 Hz grid: the phases spread over the period, no lock.
    for hz in (40, 60, 100, 120):
        assert cycle_shift([origin + 0.0003 + k / hz for k in range(25)], origin, P) == 0.0, hz
    # Already locked: nothing to move.
    locked = [origin + k * P - FRAME_MARGIN_S for k in range(1, 60)]
    assert abs(cycle_shift(locked, origin, P)) < 1e-9
