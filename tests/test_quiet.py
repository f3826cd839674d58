"""Quiet-tick runs of the fast co-simulation: the ticks on which only the vehicles
move are stepped at once (World.quiet_ticks, World.step(quiet=k), CoSim.quiet_ticks), and the
flight is the tick-by-tick flight, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavform.sim.cosim import CoSim
from mavform.sim.demo import DemoOptions, build
from mavform.sim.parallel import ParallelCoSim, fork_supported, world_fingerprints
from sitl.sensors import MocapSystem
from sitl.world import World, WorldConfig, tick_before


def _flight(quiet: bool, n=3, seed=2, plan="box", duration=14.0, workers=1,
            monkeypatch=None):
    monkeypatch.setattr(CoSim, "quiet_runs", quiet)
    _, world, cfgs = build(DemoOptions(plan=plan, vehicles=n, seed=seed, plots=False))
    if workers > 1:
        with ParallelCoSim(world, cfgs, workers=workers, commander_period=0.2) as sim:
            sim.run(duration, stop_when_done=False)
            return (sim.fingerprints(), [gs.events for gs in sim.stations],
                    sim.trace.arrays()[1], world.summary())
    sim = CoSim(world, cfgs, commander_period=0.2)
    runs = []
    if quiet:
        orig = world.step
        world.step = lambda quiet=0: (runs.append(quiet), orig(quiet))
    sim.run(duration, stop_when_done=False)
    if quiet:
        # Most ticks were stepped in runs (else this test tests nothing).
        assert sum(runs) > 0.4 * duration / world.dt
    return (world_fingerprints(world), [gs.events for gs in sim.stations],
            sim.trace.arrays()[1], world.summary())


def _same(a, b):
    assert a[0] == b[0]                 # every vehicle's full state
    assert a[1] == b[1]                 # every station event
    assert np.array_equal(a[2], b[2])   # the 50 Hz trace of true positions
    assert a[3] == b[3]


def test_quiet_runs_fly_the_tick_by_tick_flight(monkeypatch):
    _same(_flight(False, monkeypatch=monkeypatch), _flight(True, monkeypatch=monkeypatch))


def test_quiet_runs_of_a_hovering_pair(monkeypatch):
    a = _flight(False, n=2, plan="hover", duration=9.0, monkeypatch=monkeypatch)
    b = _flight(True, n=2, plan="hover", duration=9.0, monkeypatch=monkeypatch)
    _same(a, b)


@pytest.mark.skipif(not fork_supported(), reason="needs the fork start method")
def test_quiet_runs_on_two_processes(monkeypatch):
    a = _flight(False, n=4, duration=10.0, monkeypatch=monkeypatch)
    b = _flight(True, n=4, duration=10.0, workers=2, monkeypatch=monkeypatch)
    _same(a, b)


def test_world_quiet_ticks_never_skip_an_event():
    """Stepping tick by tick, every tick that World.quiet_ticks counted as quiet
    released no frame, polled nothing and was not a contact tick."""
    w = World(WorldConfig(n=2, seed=4))
    claimed = set()
    for _ in range(3000):
        q = w.quiet_ticks(50)
        claimed.update(range(w.ticks + 1, w.ticks + 1 + q))
        w.step()
        busy = bool(w.frames) or bool(w.outbox) or w.ticks % w._contact_every == 0
        assert not (busy and w.ticks in claimed), f"tick {w.ticks} was not quiet"
        w.frames.clear()
        w.outbox.clear()
    assert len(claimed) > 1000


def test_mocap_next_event_is_exact():
    rng = np.random.default_rng(0)
    m = MocapSystem(rng, rate_hz=50.0, latency=0.0135)
    m.add_body(1, lambda: ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0)))
    assert m.next_event() == -math.inf
    dt = 0.001
    n_frames = 0
    for tick in range(1, 2000):
        t = tick * dt
        te = m.next_event()
        seq = m.seq
        frames = m.step(t)
        acted = bool(frames) or m.seq != seq
        n_frames += len(frames)
        if tick < tick_before(te, dt):
            assert not acted, f"acted at {t} before its next event {te}"
        if acted:
            assert t >= te - 1e-9
    assert n_frames == 100            # captures at 1 ms + k 20 ms, released 13.5 ms later


def test_tick_before():
    dt = 0.001
    assert tick_before(0.010, dt) == 10
    assert tick_before(0.0105, dt) == 11
    assert tick_before(math.inf, dt) > 1 << 60
    assert tick_before(-math.inf, dt) < 0


def test_mocap_grid_origin():
    """t0 = 0: after the first call (which captures), frames on the 20 ms grid."""
    m = MocapSystem(np.random.default_rng(0), rate_hz=50.0, latency=0.01, t0=0.0)
    m.add_body(1, lambda: ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0)))
    caps = []
    for tick in range(1, 200):
        for f in m.step(tick * 0.001):
            caps.append(round(f.t_capture * 1e3))
    assert caps[:4] == [1, 20, 40, 60] and caps[-1] == 180
    with pytest.raises(ValueError, match="t0"):
        MocapSystem(np.random.default_rng(0), t0=math.nan)


def test_streams_start_on_the_10_ms_grid():
    """Streams are due on multiples of 10 ms (so most polls fall on commander ticks)."""
    from sitl.autopilot import ATTITUDE, STREAM_GRID

    w = World(WorldConfig(n=1, seed=1, links=("api",)))
    times = []
    for _ in range(300):
        w.step()
        for _, _, data in w.take_outbox():
            if data[7] == ATTITUDE:           # MAVLink 2: msgid low byte
                times.append(round(w.t * 1e3))
    assert len(times) >= 25
    assert all(t % round(STREAM_GRID * 1e3) == 0 for t in times)
