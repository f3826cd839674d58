"""mavform.sim.radio: the MAVLink radio of the co-simulation against closed forms (a
serial line's throughput and queueing delay, binomial loss, jitter without
reordering, the buffer's overflow), seeded; the link faults in the same queue; the
profiles' ``[radio]``; the demo flying through it; the stations' clock offset."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from mavform.sim.cosim import CoSim
from mavform.sim.demo import DemoOptions, build, run_demo
from mavform.sim.faults import FaultInjector, LinkImpairment, parse_faults
from mavform.sim.radio import RadioConfig, RadioLink, parse_baud
from mavform.station.plans import load_plan
from sitl.disturbances import load_profile, parse_profile

TICK = 0.001


def _drain(link: RadioLink, t0: float, t1: float, d: str = "up") -> list[tuple[float, object]]:
    """(tick time, item) of every datagram due out of ``link`` from ``t0`` to ``t1``."""
    out = []
    due = link.due_up if d == "up" else link.due_down
    for k in range(round(t0 / TICK), round(t1 / TICK) + 1):
        t = k * TICK
        out.extend((t, x) for x in due(t))
    return out


def _stream(link: RadioLink, duration: float, d: str = "up"):
    """A station's uplink for ``duration`` s, tick by tick: vision (128 B) and a setpoint
    (65 B) every 20 ms, TIMESYNC (25 B) every 100 ms, and a 2 kB burst of commands
    (44 B each) every 5 s; returns [(send time, item)] and [(delivery time, item)]."""
    send = link.up if d == "up" else link.down
    due = link.due_up if d == "up" else link.due_down
    sent, got = [], []
    seq = 0
    for k in range(round(duration / TICK)):
        t = k * TICK
        batch = []
        if k % 20 == 0:
            batch += [128, 65]
        if k % 100 == 0:
            batch.append(25)
        if k % 5000 == 2500:
            batch += [44] * 46
        for n in batch:
            item = seq.to_bytes(4, "big") + bytes(n - 4)
            seq += 1
            sent.append((t, item))
            if send(t, item):
                got.append((t, item))
        got.extend((t, x) for x in due(t))
    return sent, got


# ------------------------------------------------------------------ the serial line
@pytest.mark.parametrize("baud", [57600, 115200])
def test_throughput_never_exceeds_baud_over_ten_over_a_flight_long_stream(baud):
    rate = baud / 10.0                                   # 8N1: bytes/s
    link = RadioLink.seeded(RadioConfig(latency=0.03, baud=baud), 0, 1)
    duration = 60.0
    sent, got = _stream(link, duration)
    offered = sum(len(x) for _, x in sent) / duration
    st = link.stats(duration)["up"]
    if offered > rate:                                   # 57600: more than the line carries
        assert st["overflow"] > 0
        assert sum(len(x) for _, x in got) > 0.95 * rate * (duration - 0.1)
    else:
        assert st["overflow"] == 0 and st["delivered"] + st["in_flight"] == st["sent"]
    # Any window of 1 s: at most rate bytes, plus the datagram that straddles its start.
    times = [t for t, _ in got]
    sizes = [len(x) for _, x in got]
    j = 0
    acc = 0
    big = max(sizes)
    for i in range(len(got)):
        acc += sizes[i]
        while times[i] - times[j] >= 1.0:
            acc -= sizes[j]
            j += 1
        assert acc <= rate * 1.0 + big, (times[i], acc)
    assert st["bytes"] <= rate * duration + 4096        # taken in: sent, or still in the buffer
    assert st["load_Bps"] == pytest.approx(st["bytes"] / duration)


def test_a_burst_queues_for_its_bytes_times_ten_over_baud():
    baud, lat = 115200, 0.03
    link = RadioLink.seeded(RadioConfig(latency=lat, baud=baud), 0, 1)
    sizes = [100, 44, 250, 65, 128, 80, 200, 33, 100, 120]
    for i, n in enumerate(sizes):
        assert not link.down(1.0, bytes([i]) * n)
    cum = [sum(sizes[:k + 1]) * 10 / baud for k in range(len(sizes))]
    st = link.stats()["down"]
    assert st["queue_delay_max_s"] == pytest.approx(sum(sizes) * 10 / baud, rel=1e-12)
    assert st["queue_delay_mean_s"] == pytest.approx(sum(cum) / len(cum), rel=1e-12)
    got = _drain(link, 1.0, 1.2, "down")
    assert [x[0] for _, x in got] == list(range(len(sizes)))      # in order
    for (t, _), c in zip(got, cum):                               # each at its first tick
        assert t == pytest.approx(math.ceil((1.0 + c + lat - 1e-9) / TICK) * TICK)
    # Alone on an idle line a datagram queues only for its own bytes.
    link.down(2.0, bytes(50))
    assert link.stats()["down"]["queue_delay_max_s"] == pytest.approx(sum(sizes) * 10 / baud)
    assert link._d["down"].delay_sum == pytest.approx(sum(cum) + 50 * 10 / baud)


def test_udp_has_no_bandwidth_limit():
    link = RadioLink.seeded(RadioConfig(latency=0.01, baud="udp"), 0, 1)
    for _ in range(1000):
        link.up(1.0, bytes(280))
    st = link.stats()["up"]
    assert st["overflow"] == 0 and st["queue_delay_max_s"] == 0.0
    assert len(_drain(link, 1.0, 1.02)) == 1000
    assert parse_baud("udp") == parse_baud(0) == parse_baud("wifi") == 0
    assert parse_baud("57600") == 57600 and parse_baud(921600.0) == 921600
    for bad in (-1, "fast", 100, math.inf, True):
        with pytest.raises(ValueError, match="baud"):
            parse_baud(bad)


def test_the_buffer_overflows_and_counts_it():
    baud = 57600
    link = RadioLink.seeded(RadioConfig(baud=baud, buffer=4096), 0, 1)
    for _ in range(50):
        link.up(1.0, bytes(128))
    st = link.stats()["up"]
    assert (st["sent"], st["overflow"], st["dropped"]) == (50, 50 - 4096 // 128, 50 - 32)
    assert st["queue_delay_max_s"] == pytest.approx(4096 * 10 / baud)
    # The line drains 5760 bytes/s: 10 ms later 57.6 bytes have left (no room for 128),
    # once 128 have, one more fits.
    link.up(1.01, bytes(128))
    assert link.stats()["up"]["overflow"] == 19
    link.up(1.0 + 128 * 10 / baud + 1e-6, bytes(128))
    assert link.stats()["up"]["overflow"] == 19
    got = _drain(link, 1.0, 2.0)
    assert len(got) == 33 and got[-1][0] == pytest.approx(1.0 + 33 * 1280 / baud, abs=TICK)


# ----------------------------------------------------------------- the air
def test_jitter_spreads_the_latency_and_never_reorders():
    lat, jit = 0.05, 0.01
    link = RadioLink.seeded(RadioConfig(latency=lat, jitter=jit), 3, 2)
    sent = {}
    for k in range(5000):                     # every 20 ms: little clamping
        t = k * 0.02
        sent[k] = t
        link.down(t, k.to_bytes(4, "big"))
    got = _drain(link, 0.0, 5000 * 0.02 + 0.1, "down")
    seq = [int.from_bytes(x, "big") for _, x in got]
    assert seq == sorted(seq) and len(seq) == 5000
    delays = [t - sent[s] for (t, _), s in zip(got, seq)]
    assert min(delays) >= lat - jit - 1e-9 and max(delays) <= lat + jit + TICK + 1e-9
    assert min(delays) < lat - 0.8 * jit and max(delays) > lat + 0.8 * jit
    assert sum(delays) / len(delays) == pytest.approx(lat + TICK / 2, abs=0.001)
    # Datagrams one tick apart (the jitter ten times the gap): still in order.
    link = RadioLink.seeded(RadioConfig(latency=lat, jitter=jit), 3, 2)
    for k in range(3000):
        link.up(k * TICK, k.to_bytes(4, "big"))
    seq = [int.from_bytes(x, "big") for _, x in _drain(link, 0.0, 3.2)]
    assert seq == list(range(3000))


@pytest.mark.parametrize("p_radio, p_fault", [(0.05, 0.0), (0.02, 0.3)])
def test_loss_is_binomial(p_radio, p_fault):
    n = 20000
    link = RadioLink.seeded(RadioConfig(loss=p_radio), 0, 1)
    link.loss["up"] = p_fault
    for k in range(n):
        link.up(k * TICK, b"x" * 40)
    p = 1.0 - (1.0 - p_radio) * (1.0 - p_fault)
    lost = link.stats()["up"]["lost"]
    sd = math.sqrt(n * p * (1.0 - p))
    assert abs(lost - n * p) < 4.5 * sd, (lost, n * p)
    assert link.stats()["up"]["delivered"] == n - lost


def test_draws_are_seeded_by_seed_and_sysid_and_independent_per_direction():
    cfg = RadioConfig(latency=0.03, jitter=0.005, loss=0.1, baud=115200)

    def down_of(seed, sysid, with_up: bool):
        link = RadioLink.seeded(cfg, seed, sysid)
        for k in range(3000):
            t = k * TICK
            if with_up:
                link.up(t, bytes(60))
            if k % 3 == 0:
                link.down(t, k.to_bytes(4, "big") + bytes(36))
        return [(t, bytes(x)) for t, x in _drain(link, 0.0, 3.5, "down")], link.stats()["down"]

    a = down_of(0, 2, False)
    assert a == down_of(0, 2, False)
    assert a == down_of(0, 2, True)           # the uplink's traffic does not move the downlink's
    assert a[0] != down_of(0, 3, False)[0] and a[0] != down_of(1, 2, False)[0]


# -------------------------------------------------------------- faults in the radio
def test_fault_delay_and_cut_act_in_the_radios_queue():
    link = RadioLink.seeded(RadioConfig(latency=0.03, baud=115200), 0, 1)
    link.up(1.0, b"a" * 50)
    link.delay["up"] = 0.2                    # a link_delay fault: on top of the latency
    link.up(1.001, b"b" * 50)
    link.delay["up"] = 0.0
    link.up(1.002, b"c" * 50)                 # would be due first: waits for b (FIFO)
    link.cut["up"] = 1
    assert not link.up(1.003, b"d" * 50)
    link.cut["up"] = 0
    got = _drain(link, 1.0, 1.5)
    assert [x[:1] for _, x in got] == [b"a", b"b", b"c"]
    # b leaves the line after a's bytes and its own, then 30 + 200 ms; c right behind it.
    assert got[1][0] == got[2][0] == pytest.approx(1.0 + 1000 / 115200 + 0.23, abs=TICK)
    st = link.stats()["up"]
    assert (st["cut"], st["dropped"], st["delivered"]) == (1, 1, 3)
    assert LinkImpairment is RadioLink        # the fault API's class is the radio's


def test_link_faults_use_the_vehicles_radio_link():
    _, world, cfgs = build(DemoOptions(plan="hover", seed=0, plots=False, profile="lab"))
    radio = RadioConfig(**load_profile("lab").radio())
    sim = CoSim(world, cfgs, commander_period=0.2, radio=radio, radio_seed=0)
    links = dict(sim.impair)
    inj = FaultInjector(parse_faults(["link_cut:vehicle=2,dir=down,at=1,for=0.5"]), world, sim)
    sim.run(2.0, stop_when_done=False, hooks=inj.step)
    assert sim.impair == links                # no second queue: the fault cut the radio's
    st = sim.radio_stats()
    assert st[2]["down"]["cut"] > 10 and st[2]["up"]["cut"] == 0 and st[1]["down"]["cut"] == 0
    assert st[2]["down"]["lost"] > 0 and st[2]["up"]["delivered"] > 0


def test_quiet_runs_wait_for_the_radio_and_fly_the_tick_by_tick_flight(monkeypatch):
    """The co-simulation steps the ticks on which nothing is due in runs; a datagram due
    out of a radio ends a run (CoSim.quiet_ticks): the same flight as tick by tick."""
    from mavform.sim.parallel import world_fingerprints

    radio = RadioConfig(latency=0.03, jitter=0.005, loss=0.05, baud=115200, buffer=512)
    out = []
    for quiet in (False, True):
        monkeypatch.setattr(CoSim, "quiet_runs", quiet)
        _, world, cfgs = build(DemoOptions(plan="box", seed=5, plots=False))
        sim = CoSim(world, cfgs, commander_period=0.2, radio=radio, radio_seed=5)
        runs = []
        step = world.step
        world.step = lambda q=0: (runs.append(q), step(q))
        sim.run(9.0, stop_when_done=False)
        out.append((world_fingerprints(world), [gs.events for gs in sim.stations],
                    sim.radio_stats(), sum(runs)))
    assert out[0][:3] == out[1][:3]
    assert out[0][3] == 0 and out[1][3] > 2000           # (the runs happened)


# ------------------------------------------------------------------ profiles
def test_profiles_radio_sections():
    assert load_profile("ideal").radio() is None
    lab = load_profile("lab").radio()
    assert (lab["latency"], lab["jitter"], lab["loss"], lab["baud"]) == (0.03, 0.005, 0.05, 921600)
    out = load_profile("outdoor").radio()
    assert (out["latency"], out["jitter"], out["loss"], out["baud"]) == (0.05, 0.01, 0.02, 115200)
    assert RadioConfig(**out).buffer == 4096
    assert parse_profile({"radio": {"baud": "udp"}}).radio()["baud"] == 0
    assert parse_profile({"radio": {"baud": 0, "latency": 0.002}}).radio()["baud"] == 0


# ------------------------------------------------------------------ flying through it
def test_the_demo_flies_the_lab_profile_and_reports_its_radio(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--profile", "lab", "--plan",
                        "hover", "--duration", "20", "--no-plots", "--json", "--workers", "1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    saved = json.loads((tmp_path / "results.json").read_text())["summary"]
    assert saved["radio"] == s["radio"]
    assert json.loads((tmp_path / "manifest.json").read_text())["radio"]["baud"] == 921600
    assert s["collisions"] == 0 and s["follower_rms_m"] < 0.05
    assert set(s["radio"]) == {"leader", "follower"}
    for name, link in s["radio"].items():
        for d in ("up", "down"):
            e = link[d]
            assert e["sent"] > 500 and e["overflow"] == 0 and e["cut"] == 0, (name, d)
            assert 0.02 < e["lost"] / e["sent"] < 0.09, (name, d)
            assert e["delivered"] + e["dropped"] + e["in_flight"] == e["sent"]
            assert 0 < e["queue_delay_mean_s"] <= e["queue_delay_max_s"] < 0.01
            assert 1000 < e["load_Bps"] < 92160 / 4


def test_a_clock_offset_is_removed_by_timesync(tmp_path):
    """The stations' clock 0.35 s off the vehicles': the stations' round trip and MOCAP
    latency do not see it, PX4's timesync (500 answers at 10 Hz: 50 s) learns it, and
    the flight is the same to a fraction of a millimetre, before the timesync converges
    (vision dated by its arrival) and after (by its time stamp through the learnt
    offset). The box flies ~66 s: the last ~15 s on the converged offset."""
    plan = load_plan("box")
    runs = {}
    for off in (0.0, 0.35):
        seen = {}
        profile = parse_profile({"name": f"offset{off}", "radio": {"clock_offset": off}})
        s = run_demo(DemoOptions(plan=plan, profile=profile, out=str(tmp_path / str(off)),
                                 plots=False, workers=1), observe=lambda sim: seen.update(sim=sim))
        assert not seen["sim"].impair                 # a perfect link: only the clocks differ
        runs[off] = (s, seen["sim"])
    (s0, a), (s1, b) = runs[0.0], runs[0.35]
    assert s1["sim_s"] > 60.0
    assert [gs.clock_offset for gs in b.stations] == [0.35, 0.35]
    for ga, gb, apa, apb in zip(a.stations, b.stations, a.world.autopilots, b.world.autopilots):
        assert gb.link_rtt == pytest.approx(ga.link_rtt, abs=1e-6) and gb.link_rtt < 0.01
        assert gb.last_latency == pytest.approx(ga.last_latency, abs=1e-9)
        ta, tb = apa._links["api"].timesync, apb._links["api"].timesync
        assert ta.converged and tb.converged and ta.resets == tb.resets == 0
        assert tb.offset - ta.offset == pytest.approx(-0.35, abs=1e-6)   # vehicle - station
    for k in ("follower_rms_m", "leader_rms_m", "follower_std_m", "lag_s"):
        assert s1[k] == pytest.approx(s0[k], rel=1e-4, abs=1e-6), k
    assert s1["all_landed"] and set(s1["stations"].values()) == {"done"}


def test_a_lost_stream_request_is_asked_again():
    """SET_MESSAGE_INTERVAL is not acknowledged per stream: on a lossy radio a silenced
    stream that still arrives a second later is silenced again (a forgotten 30 Hz
    ODOMETRY is 7 kB/s: more than a 57600-baud radio carries)."""
    from pymavlink.dialects.v20 import common as mavlink2

    _, world, cfgs = build(DemoOptions(plan="hover", seed=0, plots=False))
    radio = RadioConfig(latency=0.02)
    sim = CoSim(world, cfgs[:1], commander_period=0.2, radio=radio, radio_seed=0)
    link = sim.impair[0]
    up = link.up
    dropped = []

    def up_losing_odometry_off(t, data):       # the request that silences ODOMETRY: lost
        if data[7] == mavlink2.MAVLINK_MSG_ID_COMMAND_LONG and not dropped:
            m = mavlink2.MAVLink(None).decode(bytearray(data))
            if m.command == 511 and m.param1 == 331 and m.param2 == -1:
                dropped.append(t)
                return False
        return up(t, data)

    link.up = up_losing_odometry_off
    odo = []
    down = link.down

    def down_watch(t, data):
        if data[7] | data[8] << 8 | data[9] << 16 == mavlink2.MAVLINK_MSG_ID_ODOMETRY:
            odo.append(t)
        return down(t, data)

    link.down = down_watch
    sim.run(6.0, stop_when_done=False)
    assert dropped and odo
    assert 1.0 < odo[-1] - dropped[0] < 1.2         # on for a second more, then off
    assert len(odo) < 40
