"""The clock of keyframed slots (issue 15): one clock, the leader's plan time.

A follower evaluates its keyframed slots (``slots = [[t, dx, dy, dz], ...]``) at its
leader's plan time: the mission time the leader publishes in its bus state
(``VehicleState.plan_t``, paused while the leader holds), extrapolated from the
state's time stamp between two states (at most ``slot_horizon``), and held still
while the leader's state says it is not flying its plan. So a fleet hold and resume
keeps the formation's shape in step with the leader's plan, and a follower whose
station (or planner) starts mid-mission picks up the slot of the leader's plan time,
not keyframe 0. A leader that publishes no plan time still starts the follower's
clock with its first ``mission`` state, as before.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from mavform.bus import InProcessBus, Kind, PayloadError, VehicleState, decode, encode
from mavform.station.groundstation import GroundStation, StationConfig
from mavform.station.planning import FollowerPlanner, follower_slot
from mavform.station.plans import Slots, load_fleet

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
V_LINE = EXAMPLES / "fleet-v-to-line.toml"
# The left wing of fleet-v-to-line.toml: V, forward into the line (5-9 s), back (14-18 s).
LEFT = Slots([[0.0, -0.6, -0.6, 0.0], [5.0, -0.6, -0.6, 0.0], [9.0, 0.0, -0.9, 0.0],
              [14.0, 0.0, -0.9, 0.0], [18.0, -0.6, -0.6, 0.0]])
LEAD = (1.0, 2.0, -1.0)


def hovering_leader(f: FollowerPlanner, t_end: float, t0: float = 0.0) -> None:
    for k in range(int((t_end - t0) / 0.02) + 1):
        f.update_leader(t0 + k * 0.02, LEAD, 0.0)


def leader_state(t, plan_t=None, phase="mission", name="lead", **kw) -> VehicleState:
    return VehicleState(name, 1, t, LEAD, phase=phase, armed=True, mode="OFFBOARD",
                        plan_t=plan_t, **kw)


# ----------------------------------------------------------------- the planner's clock


def test_slots_run_on_the_leaders_plan_time_extrapolated_clamped_and_held():
    f = FollowerPlanner(slots=LEFT, latency=0.0, slot_horizon=0.5)
    hovering_leader(f, 30.0, 19.0)
    assert f.slot_time(20.0) is None                          # nothing heard: keyframe 0
    assert f.target(20.0).pos == pytest.approx(follower_slot(LEAD, LEFT.first))
    assert f.sync_slots(20.0, 7.0)                            # the leader at 7 s of its plan
    assert f.slot_time(20.05) == pytest.approx(7.05)          # extrapolated
    assert f.slot_time(19.9) == pytest.approx(7.0)            # never before the state
    assert f.slot_time(25.0) == pytest.approx(7.5)            # at most slot_horizon ahead
    sp = f.target(20.05)
    assert sp.pos == pytest.approx(follower_slot(LEAD, LEFT, t=7.05), abs=1e-9)
    assert sp.vel == pytest.approx(LEFT.at(7.05)[1].tolist(), abs=1e-9)   # its rate fed forward
    assert f.target(25.0).vel == pytest.approx((0.0, 0.0, 0.0))            # clamped: at rest
    # The leader holds: its plan time stands still, and so does the slot.
    assert f.sync_slots(20.1, 7.1, running=False)
    for t in (20.1, 20.3, 24.0):
        assert f.slot_time(t) == pytest.approx(7.1)
        assert f.target(t).vel == pytest.approx((0.0, 0.0, 0.0))
    # It resumes where it paused; a state older than the last is ignored.
    assert f.sync_slots(25.0, 7.1)
    assert not f.sync_slots(24.9, 3.0)
    assert f.slot_time(25.2) == pytest.approx(7.3)


def test_a_planner_created_mid_mission_picks_up_the_leaders_plan_time():
    """(b) a follower's planner (its station restarted) created 12.3 s into the
    leader's plan: its first leader state gives it the slot of that plan time."""
    f = FollowerPlanner(slots=LEFT, latency=0.0)
    hovering_leader(f, 101.0, 100.0)
    f.sync_slots(100.5, 12.3)
    got = f.target(100.52).pos
    want = follower_slot(LEAD, LEFT, t=12.32)
    assert math.dist(got, want) < 1e-9
    assert math.dist(got, follower_slot(LEAD, LEFT.first)) > 0.5     # not keyframe 0


@pytest.mark.parametrize("t, plan_t", [(1.0, math.nan), (1.0, math.inf), (1.0, -0.5),
                                       (1.0, "7"), (1.0, True), (math.nan, 1.0), (1.0, None)])
def test_the_planner_refuses_a_bad_plan_time(t, plan_t):
    f = FollowerPlanner(slots=LEFT)
    f.sync_slots(0.5, 2.0)
    with pytest.raises(ValueError, match="plan time|time"):
        f.sync_slots(t, plan_t)
    assert f.slot_time(0.6) == pytest.approx(2.1)                    # unchanged


def test_without_a_plan_time_the_first_mission_state_starts_the_clock():
    """A leader that publishes no plan time (an older station): as before."""
    f = FollowerPlanner(slots=LEFT)
    f.start_slots(4.0)
    f.start_slots(4.5)                                     # the first start counts
    assert f.slot_time(10.0) == pytest.approx(6.0)         # on the follower's own clock
    f.sync_slots(10.0, 3.0)                                # a plan time wins
    assert f.slot_time(10.1) == pytest.approx(3.1)
    f.start_slots(11.0)                                    # and is not undone
    assert f.slot_time(10.1) == pytest.approx(3.1)


# ----------------------------------------------------------------- the bus


def test_plan_time_on_the_wire_round_trips_and_is_optional():
    s = leader_state(12.0, plan_t=3.25)
    p = encode(s, 12.0)
    assert json.loads(p)["pt"] == 3.25
    assert decode(Kind.STATE, p, vehicle="lead") == s
    # Without one (an older station): the key is absent, and absent decodes to None.
    old = leader_state(12.0)
    assert "pt" not in json.loads(encode(old, 12.0))
    d = json.loads(encode(old, 12.0))
    assert decode(Kind.STATE, json.dumps(d)).plan_t is None
    d["pt"] = None
    assert decode(Kind.STATE, json.dumps(d)).plan_t is None


@pytest.mark.parametrize("pt, reason", [('"3.0"', "bad_field"), ("true", "bad_field"),
                                        ("-1.0", "bad_field"), ("[1.0]", "bad_field"),
                                        ("1e999", "nan")])
def test_a_bad_plan_time_on_the_wire_is_refused(pt, reason):
    """(c) the receiving bus refuses the state (counted and logged once, see
    Bus._drop), the consumer never sees an exception."""
    text = encode(leader_state(12.0, plan_t=1.0), 12.0).decode().replace('"pt":1.0', f'"pt":{pt}')
    with pytest.raises(PayloadError) as e:
        decode(Kind.STATE, text.encode(), vehicle="lead")
    assert e.value.reason == reason and "pt" in e.value.detail


def test_the_bus_refuses_to_publish_a_bad_plan_time_with_a_log_line(caplog):
    bus = InProcessBus()
    sub = bus.subscribe(Kind.STATE)
    with caplog.at_level(logging.WARNING, logger="mavform.bus"):
        assert bus.publish_state(leader_state(1.0, plan_t=math.nan)) is False
        assert bus.publish_state(leader_state(1.0, plan_t=-2.0)) is False
        assert bus.publish_state(leader_state(1.0, plan_t="soon")) is False
    assert sub.poll() == []
    assert bus.stats().refused == {"nan": 1, "bad_field": 2}
    assert any("refused to publish a state" in r.getMessage() for r in caplog.records)
    assert bus.publish_state(leader_state(1.0, plan_t=np.float64(2.5)))
    assert sub.poll()[0].plan_t == 2.5


# ----------------------------------------------------------------- the station


def follower_station(slots=LEFT) -> GroundStation:
    cfg = StationConfig(name="left", role="follower", sysid=2, own_body=2, other_bodies=(1, 3),
                        leader_body=1, leader_name="lead", offset=slots.first, slots=slots)
    gs = GroundStation(cfg, mav=None)
    gs.t = 100.0
    hovering_leader(gs.planner, 101.0, 100.0)
    return gs


def test_a_station_started_mid_mission_flies_the_slot_of_the_leaders_plan_time():
    """(b) a follower's station (re)started while the leader is 7.3 s into its plan."""
    gs = follower_station()
    gs.on_bus_state(leader_state(100.0, plan_t=7.3))
    assert gs.planner.slot_time(100.04) == pytest.approx(7.34)
    assert gs.plan_time() == pytest.approx(7.3)             # what it publishes in turn
    assert gs.state_summary()["plan_t"] == pytest.approx(7.3)
    # The leader's fleet hold: the slot stands still until it resumes.
    gs.on_bus_state(leader_state(100.1, plan_t=7.4, phase="hold"))
    assert gs.planner.slot_time(103.0) == pytest.approx(7.4)
    # Another vehicle's state is not the clock.
    gs.on_bus_state(leader_state(103.0, plan_t=1.0, name="right"))
    assert gs.planner.slot_time(103.0) == pytest.approx(7.4)
    # An older leader, no plan time: its first mission state starts the clock (as before).
    old = follower_station()
    old.on_bus_state(leader_state(100.0))
    assert old.planner.slot_time(100.5) == pytest.approx(0.5)


@pytest.mark.parametrize("bad", [math.nan, -1.0, "7.0", math.inf, (1.0,)])
def test_a_station_refuses_a_malformed_plan_time_with_a_log_line(bad):
    """(c) a state handed over without the bus's checks (the in-process path, a bug):
    the station refuses the plan time, logs it once, and keeps its clock."""
    gs = follower_station()
    gs.on_bus_state(leader_state(100.0, plan_t=5.0))
    gs.on_bus_state(leader_state(100.1, plan_t=bad))
    gs.on_bus_state(leader_state(100.2, plan_t=bad))
    said = [x for _, k, x in gs.events if "plan time" in x]
    assert len(said) == 1 and "lead" in said[0] and "refused" in said[0], gs.events
    assert gs.planner.slot_time(100.1) == pytest.approx(5.1)
    assert gs.bus_states["lead"].phase == "mission"          # the rest of the state is kept
    gs.on_bus_state(leader_state(100.3, plan_t=5.3))          # good again: taken
    assert gs.planner.slot_time(100.3) == pytest.approx(5.3)


def test_a_chain_passes_the_plan_time_on():
    """B follows the leader at a fixed offset, C follows B with keyframed slots (at
    the root's plan time, as preflight_fleet checks them): B's state carries the
    plan time it has from the leader, extrapolated to its own state's time."""
    cfg = StationConfig(name="B", role="follower", sysid=2, own_body=2, other_bodies=(1, 3),
                        leader_body=1, leader_name="lead", offset=(-1.0, 0.0, 0.0))
    b = GroundStation(cfg, mav=None)
    b.on_bus_state(leader_state(100.0, plan_t=4.0))
    b.t = 100.05
    assert b.state_summary()["plan_t"] == pytest.approx(4.05)
    c = follower_station()
    c.cfg.leader_name = "B"
    c.on_bus_state(VehicleState("B", 2, b.t, LEAD, phase="mission", plan_t=b.plan_time()))
    assert c.planner.slot_time(100.1) == pytest.approx(4.1)


# ----------------------------------------------------------------- a fleet hold in flight


def test_a_fleet_hold_mid_transition_keeps_the_slots_in_step_with_the_leaders_plan(tmp_path):
    """(a) fleet-v-to-line in the fast co-simulation: a fleet hold_all 6.5 s into the
    leader's plan (half way from the V into the line), 5 s long, then resume. After
    the resume each follower's slot is the slot at the leader's plan time.

    Measured (ideal world, seed 0): the slot error (follower_slot at the follower's
    slot time against follower_slot at the leader's plan time) is 0.0000 cm during
    the hold and after the resume, but for the follower's first step after each (the
    leader's next state came 19 ms later): 0.56 cm. That edge lasts until the
    leader's next state, at most one state period (0.1 s, up to 3 cm at the slots'
    0.31 m/s). The old clock (the follower's own, from the leader's first mission
    state) is 5 s ahead after the hold: 67 cm off the leader's plan at worst. The
    followers' true positions, from 3 s after the resume, are within 5.5 cm (2.3 cm
    rms) of their slot at the leader's plan time, and the flight log's analysis
    (the slots at the leader's logged plan_t) gives the wings' formation RMS
    2.8 / 3.0 cm over the whole mission (2.6 cm for both without a hold); at the
    time since the leader's mission start, as it was, it would give 29 cm."""
    from mavform.sim.demo import DemoOptions, run_demo

    fleet = load_fleet(V_LINE)
    HOLD_AT, HOLD_FOR = 6.5, 5.0
    m = {"hold": None, "resume": None, "first": {}, "err": [], "old": [], "pos": [],
         "held_pt": set()}

    def observe(sim):
        lead = sim.stations[sim.station_index("lead")]
        wings = [sim.stations[sim.station_index(n)] for n in ("left", "right")]
        m["stations"] = [lead, *wings]

        def leader_plan_time(t):
            p = lead.planner
            return t - p.t0 if lead.phase == "mission" else p.plan_t

        def hook(t):
            if lead.phase not in ("mission", "hold"):
                return
            for gs in wings:
                st = gs.bus_states.get("lead")
                if st is not None and st.phase == "mission":
                    m["first"].setdefault(gs.cfg.name, t)
            if m["hold"] is None and lead.phase == "mission" and t - lead.planner.t0 >= HOLD_AT:
                m["hold"] = t
                assert sim.fleet_command("hold_all", "test")
            elif m["hold"] is not None and m["resume"] is None and t >= m["hold"] + HOLD_FOR:
                m["resume"] = t
                assert sim.fleet_command("resume", "test")
            if int(round(t * 1000)) % 20:
                return
            tl = leader_plan_time(t)
            if lead.phase == "hold":
                m["held_pt"].add(lead.plan_time())
            for gs in wings:
                ts = gs.planner.slot_time(t)
                if ts is None or gs.phase not in ("mission", "hold"):
                    continue
                s, fr = fleet.vehicle(gs.cfg.name).slots, gs.cfg.offset_frame
                at = lambda tau: follower_slot(lead.own.pos, s, fr, lead.own.yaw, t=tau)  # noqa: E731
                m["err"].append((t, math.dist(at(ts), at(tl))))
                m["old"].append(math.dist(at(t - m["first"][gs.cfg.name]), at(tl)))
                if gs.phase == "mission" and lead.phase == "mission":
                    m["pos"].append((t, math.dist(gs.truth(), follower_slot(
                        lead.truth(), s, fr, lead.own.yaw, t=tl))))
        return hook

    res = run_demo(DemoOptions(fleet=str(V_LINE), profile="ideal", out=str(tmp_path),
                               plots=False, workers=1), observe=observe)
    assert m["hold"] is not None and m["resume"] is not None, m
    assert res["all_landed"] and res["collisions"] == 0 and not res["station_errors"]
    assert len(m["held_pt"]) == 1                           # the leader's plan time paused
    err = np.array(m["err"])
    settled = err[:, 0] >= m["resume"] + 0.1 + 0.02       # the leader's first state after it
    during = (err[:, 0] >= m["hold"] + 0.12) & (err[:, 0] < m["resume"])
    print(f"slot error: after the resume {err[settled, 1].max() * 100:.4f} cm, during the "
          f"hold {err[during, 1].max() * 100:.4f} cm, worst anywhere {err[:, 1].max() * 100:.2f} cm; "
          f"the old clock's worst {max(m['old']) * 100:.1f} cm")
    assert err[settled, 1].max() < 0.01                      # < 1 cm: in step
    assert err[during, 1].max() < 0.01                       # the slot held with the plan
    assert err[:, 1].max() < 0.05                            # one state period at the edges
    assert max(m["old"]) > 0.3                               # the defect this measures
    pos = np.array([e for t, e in m["pos"] if t > m["resume"] + 3.0])
    print(f"followers from their slot at the leader's plan time, from 3 s after the "
          f"resume: worst {pos.max() * 100:.1f} cm, rms {np.sqrt(np.mean(pos ** 2)) * 100:.1f} cm")
    assert len(pos) > 100 and pos.max() < 0.1
    # The flight log's analysis takes the slots at the leader's logged plan time.
    per = json.loads((tmp_path / "results.json").read_text())["per_vehicle"]
    rms = {n: per[n]["formation"]["rms_m"] for n in ("left", "right")}
    print(f"formation RMS from the log: {rms}")
    assert max(rms.values()) < 0.04


def test_the_real_time_station_publishes_the_plan_time_it_flies():
    """The real-time runner (``mavform follower``) publishes the station's own bus state,
    plan time included, at 10 Hz once MOCAP has seen the vehicle: the clock reaches the
    next follower of a chain between processes too."""
    from types import SimpleNamespace

    from mavform.cli.station import _StationLoop

    gs = follower_station()
    gs.on_bus_state(leader_state(100.0, plan_t=7.3))
    got = []
    runner = SimpleNamespace(gs=gs, last_state=-math.inf,
                             bus=SimpleNamespace(publish_state=got.append))
    _StationLoop._publish_state(runner, 100.0)            # the vehicle not seen yet: nothing
    assert got == []
    gs.own.pos = (0.0, 1.0, -1.0)
    gs.t = 100.04
    _StationLoop._publish_state(runner, 100.04)
    _StationLoop._publish_state(runner, 100.08)          # within 0.1 s: not again
    assert len(got) == 1 and got[0].plan_t == pytest.approx(7.34)
    assert got[0] == gs.bus_state(100.04)

