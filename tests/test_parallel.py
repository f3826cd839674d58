"""mavform.sim.parallel: the same flight, bit for bit, on several processes; deterministic;
the demo's accuracy targets still met."""

from __future__ import annotations

import filecmp
import math
from pathlib import Path

import numpy as np
import pytest

from mavform.core.model import QuadParams
from mavform.sim.cosim import CoSim
from mavform.sim.demo import DemoOptions, build, run_demo
from mavform.sim.parallel import (
    ParallelCoSim,
    WorkerError,
    available_cpus,
    default_workers,
    fork_supported,
    make_cosim,
    shard_vehicles,
    world_fingerprints,
)
from sitl.sensors import MocapSystem
from sitl.world import MocapConfig, World, WorldConfig

pytestmark = pytest.mark.skipif(not fork_supported(), reason="needs the fork start method")

P = QuadParams()


def _same_logs(a: Path, b: Path) -> list[str]:
    """CSV files of two log folders that differ (and files missing from either)."""
    fa = sorted(p.name for p in a.glob("*.csv"))
    fb = sorted(p.name for p in b.glob("*.csv"))
    assert fa == fb and fa
    return [f for f in fa if not filecmp.cmp(a / f, b / f, shallow=False)]


# ------------------------------------------------------------------ the demo itself
@pytest.fixture(scope="module")
def box_pair(tmp_path_factory):
    """The 60 s box demo (seed 3, as tests/test_demo.py) in one process and on two."""
    a = tmp_path_factory.mktemp("single")
    b = tmp_path_factory.mktemp("parallel")
    sa = run_demo(DemoOptions(plan="box", out=str(a), seed=3, plots=False, workers=1))
    sb = run_demo(DemoOptions(plan="box", out=str(b), seed=3, plots=False, workers=2))
    return sa, sb, a, b


def test_parallel_demo_is_the_single_process_flight(box_pair):
    sa, sb, a, b = box_pair
    assert _same_logs(a, b) == []                       # every row of every CSV, byte for byte
    for k, v in sa.items():
        if k in ("wall_s", "realtime_factor", "out"):
            continue
        assert sb[k] == v or (isinstance(v, float) and math.isnan(v) and math.isnan(sb[k])), k


def test_parallel_demo_meets_the_demo_targets(box_pair):
    s = box_pair[1]
    assert s["all_landed"] and s["collisions"] == 0
    assert set(s["stations"].values()) == {"done"}
    assert s["follower_rms_m"] <= 0.10
    assert s["follower_std_m"] < s["paper_follower_std_m"] / 10
    assert s["leader_rms_m"] <= 0.05
    assert s["min_separation_m"] >= 0.6
    assert s["z_mean_error_m"] < 0.005


def test_parallel_runs_are_deterministic(tmp_path):
    outs = []
    for k, w in enumerate((2, 3, 2)):
        out = tmp_path / f"run{k}"
        s = run_demo(DemoOptions(plan="hover", vehicles=3, duration=14.0, out=str(out),
                                 seed=7, plots=False, workers=w))
        outs.append((out, s))
    for out, s in outs[1:]:
        assert _same_logs(outs[0][0], out) == []
        assert s["follower_rms_m"] == outs[0][1]["follower_rms_m"]


# --------------------------------------------------------- world state, exactly
def _demo_world(n=3, seed=1, plan="hover"):
    _, world, cfgs = build(DemoOptions(plan=plan, vehicles=n, seed=seed, plots=False))
    return world, cfgs


@pytest.mark.parametrize("workers", [2, 3])
def test_every_vehicle_state_equals_the_single_process(workers):
    wa, ca = _demo_world()
    single = CoSim(wa, ca, commander_period=0.2)
    single.run(9.0, stop_when_done=False)
    single.run(3.0, stop_when_done=False)          # a second run continues the flight
    wb, cb = _demo_world()
    with ParallelCoSim(wb, cb, workers=workers, commander_period=0.2) as par:
        par.run(9.0, stop_when_done=False)
        par.run(3.0, stop_when_done=False)
        assert par.fingerprints() == world_fingerprints(wa)
        assert [gs.phase for gs in par.stations] == [gs.phase for gs in single.stations]
        assert [gs.events for gs in par.stations] == [gs.events for gs in single.stations]
        assert par.stats["late_contacts"] == 0
        assert par.stats["skipped"] > 0
        ta, tb = single.trace.arrays(), par.trace.arrays()
        assert np.array_equal(ta[0], tb[0]) and np.array_equal(ta[1], tb[1])
        assert ta[2] == tb[2]
    assert wb.t == wa.t and wb.min_separation == wa.min_separation
    assert wb.summary() == wa.summary()


# ------------------------------------------------------------ contacts and crashes
def _collision_world(n: int) -> World:
    """Vehicles i and i + n // 2 (in different shards) fly at each other at 5 m/s from
    1.2 m apart (they touch between two contact checks); with n odd the last one drops
    from 2.5 m (a hard ground impact)."""
    w = World(WorldConfig(n=n, seed=5, links=("api",), mocap=MocapConfig(volume=None)))
    m = n // 2
    for i, v in enumerate(w.vehicles):
        if i == 2 * m:
            v.quad.set_state([0.0, -5.0, -2.5, 0, 0, 0, 0, 0, 0, 0, 0, 0])
            continue
        x, vx = (0.6, -5.0) if i < m else (-0.6, 5.0)
        v.quad.set_state([x, 3.0 * (i % m), -2.0, 0, 0, 0, vx, 0, 0, 0, 0, 0])
    return w


@pytest.mark.parametrize("n,workers", [(5, 2), (5, 3), (15, 2)])
def test_contacts_crashes_and_separation_equal_the_single_process(n, workers):
    wa = _collision_world(n)
    CoSim(wa, []).run(1.2, stop_when_done=False)
    assert any("contact" in why for _, _, why in wa.crashes)
    assert any("ground impact" in why for _, _, why in wa.crashes)
    wb = _collision_world(n)
    with ParallelCoSim(wb, [], workers=workers) as par:
        par.run(1.2, stop_when_done=False)
        assert par.stats["mid_syncs"] > 0              # the close approach was checked in time
        assert par.stats["skipped"] > 0                # and the far apart ticks at the next barrier
        assert par.stats["late_contacts"] == 0
        assert par.fingerprints() == world_fingerprints(wa)
    assert wb.crashes == wa.crashes and wb.events == wa.events
    assert wb.min_separation == wa.min_separation


# ------------------------------------------------------------------ the pieces
def test_mocap_split_step_equals_step():
    """schedule / capture_frame / release (used with deferred poses) == step."""
    def system(seed):
        m = MocapSystem(np.random.default_rng(seed), dropout=0.2, volume=((-1, 1),) * 3)
        for b in (1, 2):
            m.add_body(b, lambda b=b, m=m: ((0.0, 0.5 * b * math.sin(m.seq), -0.5), (1, 0, 0, 0)))
        return m

    a, b = system(3), system(3)
    pending = []
    for k in range(1, 2001):
        t = k * 0.001
        fa = a.step(t)
        if b.schedule(t):
            pending.append(t)
        if k % 10 == 0:                                    # capture late, as the shards do
            for tc in pending:
                b.capture_frame(tc)
            pending.clear()
        fb = b.release(t)
        assert fa == fb
    assert a.seq == b.seq > 90


# --------------------------------------------------------------- entry points, errors
def test_make_cosim_and_worker_counts():
    w, c = _demo_world(n=2)
    assert isinstance(make_cosim(w, c, workers=1), CoSim)
    sim = make_cosim(w, c, workers=2)
    try:
        assert isinstance(sim, ParallelCoSim) and sim.workers == 2
    finally:
        sim.close()
    assert shard_vehicles(5, 2) == [[0, 1, 2], [3, 4]]
    assert shard_vehicles(2, 8) == [[0], [1]]
    assert 1 <= default_workers(100) <= 100 and default_workers(1) == 1
    if available_cpus() >= 2:
        # Few vehicles per worker: every worker needs an idle CPU; many: one idle CPU will do.
        assert default_workers(2, idle=2.0) == 2 and default_workers(2, idle=1.5) == 1
        assert default_workers(100, idle=1.2) == 2 and default_workers(100, idle=0.5) == 1
        assert default_workers(2, idle=None) == 2          # unknown load: one per CPU


def test_refusals():
    w, c = _demo_world(n=2)
    with ParallelCoSim(w, c, workers=2) as sim:
        with pytest.raises(ValueError, match="hooks"):
            sim.run(1.0, hooks=lambda t: None)
    with pytest.raises(ValueError, match="latency"):
        w2 = World(WorldConfig(n=2, mocap=MocapConfig(latency=0.0)))
        ParallelCoSim(w2, [], workers=2)


def test_a_failing_worker_is_reported():
    w, c = _demo_world(n=2)

    def log_factory(name):
        if name == "follower":          # built in the worker process
            raise RuntimeError("disk full")

    sim = ParallelCoSim(w, c, log_factory=log_factory, workers=2)
    with pytest.raises(WorkerError, match="disk full"):
        sim.run(1.0)
    sim.close()


def test_injected_faults_reach_the_airframe_rows_and_repeat():
    """Motor, gust and mass faults change the airframe mid-flight (its rows of the fleet
    arrays, which the compiled step reads); the same faults fly the same flight."""
    from mavform.sim.faults import FaultInjector, parse_faults

    inj = ["motor_weak:vehicle=2,motor=1,scale=0.85,at=8", "gust:vehicle=1,fx=1.5,at=9,for=2",
           "mass:vehicle=2,scale=0.9,at=10"]
    fps = []
    for _ in range(2):
        w, c = _demo_world(n=2, plan="box")
        sim = CoSim(w, c, commander_period=0.2)
        injector = FaultInjector(parse_faults(inj), w, sim, seed=0)
        sim.run(13.0, stop_when_done=False, hooks=injector.step)
        assert len(injector.applied) == 4
        assert w.fleet.af["thrust_scale"][1].tolist() == [0.85, 1.0, 1.0, 1.0]
        assert w.fleet.af["ext_force"][0].tolist() == [0.0, 0.0, 0.0]     # the gust is over
        fps.append(world_fingerprints(w))
    assert fps[0] == fps[1]


# ------------------------------------------------------------------------ the radio
#: A radio with every part at work: latency, jitter, loss, a serial line whose buffer
#: overflows at start (the vehicles' default streams), a clock offset.
RADIO = dict(latency=0.03, jitter=0.005, loss=0.05, baud=115200, buffer=512, clock_offset=0.35)


def test_a_radio_flies_the_same_on_two_processes():
    from mavform.sim.radio import RadioConfig

    radio = RadioConfig(**RADIO)
    wa, ca = _demo_world(n=3, plan="box")
    single = CoSim(wa, ca, commander_period=0.2, radio=radio, radio_seed=4)
    single.run(10.0, stop_when_done=False)
    single.run(2.0, stop_when_done=False)
    wb, cb = _demo_world(n=3, plan="box")
    with ParallelCoSim(wb, cb, workers=2, commander_period=0.2, radio=radio,
                       radio_seed=4) as par:
        par.run(10.0, stop_when_done=False)
        par.run(2.0, stop_when_done=False)
        assert par.fingerprints() == world_fingerprints(wa)
        assert [gs.events for gs in par.stations] == [gs.events for gs in single.stations]
        assert [gs.phase for gs in par.stations] == [gs.phase for gs in single.stations]
        assert par.radio_stats() == single.radio_stats()
        ta, tb = single.trace.arrays(), par.trace.arrays()
        assert np.array_equal(ta[1], tb[1])
    st = single.radio_stats()
    assert sorted(st) == [1, 2, 3]
    assert all(st[s]["down"]["overflow"] > 0 and st[s]["up"]["lost"] > 0 for s in st)
    assert [gs.phase for gs in single.stations] == ["mission"] * 3


def test_the_lab_demo_is_the_same_on_one_and_two_processes(tmp_path):
    a, b = tmp_path / "one", tmp_path / "two"
    sa = run_demo(DemoOptions(plan="hover", profile="lab", duration=14.0, out=str(a), seed=2,
                              plots=False, workers=1))
    sb = run_demo(DemoOptions(plan="hover", profile="lab", duration=14.0, out=str(b), seed=2,
                              plots=False, workers=2))
    assert _same_logs(a, b) == []
    assert sa["radio"] == sb["radio"] and set(sa["radio"]) == {"leader", "follower"}
    assert sa["follower_rms_m"] == sb["follower_rms_m"]


STACKED = """
[fleet]
name = "stacked"
plan = "low"

[[vehicle]]
name = "top"
system_id = 1
body = 1
role = "leader"
start = [0.5, 0.5, -2.0]

[[vehicle]]
name = "under"
system_id = 2
body = 2
role = "follower"
follows = "top"
offset = [0.45, 0.0, 1.1]
start = [1.3, 0.5, -0.9]
"""

LOW = """
[plan]
name = "low"
speed = 0.25
hold = 8.0
[[waypoint]]
pos = [0.5, 0.5, -2.0]
"""


def test_downwash_couples_shards_as_in_one_process(tmp_path):
    """A follower 1.1 m under its leader's rotors, in the lab world (downwash on): the
    jet's force, computed at each MOCAP capture from every vehicle's pose, is the same
    on one and on two processes, and it is felt (integral action holds the slot)."""
    (tmp_path / "low.toml").write_text(LOW)
    fleet = tmp_path / "stacked.toml"
    fleet.write_text(STACKED.replace('plan = "low"', f'plan = "{tmp_path / "low.toml"}"'))
    a, b = tmp_path / "one", tmp_path / "two"
    seen = []

    def watch(sim):
        af = sim.world.fleet.af
        return lambda t: seen.append(float(af["wash"][1, 2])) if t > 6.0 else None

    sa = run_demo(DemoOptions(fleet=str(fleet), profile="lab", duration=12.0, out=str(a),
                              seed=4, plots=False, workers=1), observe=watch)
    sb = run_demo(DemoOptions(fleet=str(fleet), profile="lab", duration=12.0, out=str(b),
                              seed=4, plots=False, workers=2))
    assert _same_logs(a, b) == []
    assert sa["follower_rms_m"] == sb["follower_rms_m"] and sa["collisions"] == 0
    assert seen and np.median(seen) > 0.3          # N, 0.45 m off the jet axis 1.1 m below
