"""Safety under faults: every injected fault during a two-vehicle box flight.

Each scenario flies the leader/follower pair through ``mavform demo``'s fast
co-simulation (a short box: four 1 m legs at 0.5 m/s, 1 s holds) with one fault
injected at t = 10 s (mid-mission), and checks what a safety case needs: no
collision, separation >= 0.6 m, nobody outside the geofence, every vehicle landed
and disarmed at the end, the failsafe in the events CSV, no ground station crashed.
Times are simulated seconds. ``scenario_figures`` gives the numbers of the table in
``docs/safety.md`` (``python tests/test_faults.py`` prints it).

Plus the pieces on their own: fault parsing (one-line errors), the vehicle's
geofence (GF_* and a box, each GF_ACTION), the link impairment, ``mavform demo
--inject`` and ``mavform sitl --inject`` on the command line, and faults from a
fleet file.
"""

from __future__ import annotations

import functools
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from mavform.core.flightlog import read_log
from mavform.link import vehicle_failsafe
from mavform.sim.demo import DemoOptions, run_demo
from mavform.sim.faults import LinkImpairment, parse_fault, read_fleet_faults
from mavform.station.plans import DEFAULT_GEOFENCE, Plan, Waypoint

NAN = math.nan
FAULT_T = 10.0
MIN_SEP = 0.6
FENCE_TOL = 0.05   # m beyond the fleet's geofence (setpoints are clamped into it)

SHORT_BOX = Plan(
    waypoints=tuple(Waypoint(p) for p in ((0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (1.0, 1.0, -1.0),
                                          (0.0, 1.0, -1.3), (0.0, 0.0, -1.0))),
    name="shortbox", speed=0.5, hold=1.0,
    description="a short box for the fault scenarios (4 legs of 1 m at 0.5 m/s)")


@dataclass(frozen=True)
class Scenario:
    """One fault, what must show in the events CSV, and what the flight ends as.

    ``expect``: (station, substring) pairs that must be in that station's events of
    kind ``failsafe`` (``station=None``: any station, any kind). ``ride_through``:
    no failsafe at all (a fault below every threshold). ``crash_ok``: sysids whose
    ground impact is the documented outcome (a commanded kill).
    """

    name: str
    inject: tuple
    expect: tuple = ()
    ride_through: bool = False
    crash_ok: tuple = ()
    params: tuple = ()          # vehicle parameters, (name, value) pairs
    note: str = ""


SCENARIOS = (
    Scenario("mocap_drop_short", ("mocap_drop:body=2,at=10,for=0.15",), ride_through=True,
             note="0.15 s < every timeout: flown through"),
    Scenario("mocap_drop_one", ("mocap_drop:body=2,at=10,for=1.0",),
             expect=(("follower", "own body not seen"), ("leader", "body 2 lost")),
             note="1 s: the vehicle dead-reckons (EKF2_NOAID_TOUT 5 s), its station holds"),
    Scenario("mocap_drop_all", ("mocap_drop:body=all,at=10",),
             expect=(("leader", "own body not seen"), ("follower", "own body not seen"),
                     ("leader", "local position lost|own body lost"),
                     ("follower", "local position lost|own body lost"))),
    Scenario("mocap_freeze", ("mocap_freeze:body=2,at=10,for=2",),
             expect=(("follower", "own body frozen"), ("leader", "body 2 frozen"))),
    Scenario("mocap_jump", ("mocap_jump:body=2,dx=0.5,at=10",),
             expect=(("follower", "own body jumped"), ("leader", "body 2 jumped"))),
    Scenario("mocap_swap", ("mocap_swap:a=1,b=2,at=10,for=3",),
             expect=(("leader", "own body jumped"), ("follower", "own body jumped"))),
    Scenario("mocap_leave", ("mocap_leave:body=2,at=10,for=2",),
             expect=(("follower", "own body not seen"), ("leader", "body 2 lost"))),
    Scenario("link_loss", ("link_loss:vehicle=2,p=0.3,at=10,for=5",), ride_through=True,
             note="30 % loss for 5 s: 50 Hz streams ride through"),
    Scenario("link_delay", ("link_delay:vehicle=2,delay=0.05,at=10,for=5",), ride_through=True,
             note="50 ms both ways for 5 s: PX4 dates vision by its arrival (its timesync "
                  "needs < 10 ms round trips); 40 ms beyond EKF2_EV_DELAY are flown through"),
    Scenario("link_delay_long", ("link_delay:vehicle=2,delay=0.2,at=10,for=5",),
             expect=(("follower", "MAVLink round trip"),),
             note="0.2 s both ways: vision 190 ms later than EKF2_EV_DELAY; the station lands"),
    Scenario("link_cut", ("link_cut:vehicle=2,at=10",),
             expect=(("follower", "vehicle telemetry lost"),)),
    Scenario("station_kill_follower", ("station_kill:station=follower,at=10",),
             expect=((None, "ground station follower killed"),)),
    Scenario("station_kill_leader", ("station_kill:station=leader,at=10",),
             expect=((None, "ground station leader killed"),)),
    Scenario("station_hang", ("station_hang:station=follower,at=10,for=2",),
             expect=(("follower", "vehicle failsafe"),)),
    Scenario("bus_stop", ("bus_stop:at=10,for=2",),
             expect=(("leader", "own body not seen"), ("follower", "own body not seen"),
                     ("follower", "local position lost|own body lost"),
                     ("follower", "dead-man"))),
    Scenario("commander_stop", ("commander_stop:at=10",),
             expect=(("leader", "dead-man"), ("follower", "dead-man"))),
    Scenario("fleet_land_all", ("fleet:command=land_all,at=10",),
             expect=(("leader", "fleet command land_all"), ("follower", "fleet command land_all"))),
    Scenario("fleet_hold_resume", ("fleet:command=hold_all,at=10", "fleet:command=resume,at=14"),
             expect=(("leader", "fleet command hold_all"), ("follower", "fleet command hold_all"))),
    Scenario("fleet_kill_all", ("fleet:command=kill_all,at=10",),
             expect=(("leader", "fleet command kill_all"), ("follower", "fleet command kill_all")),
             crash_ok=(1, 2), note="commanded fleet kill over the bus: motors off, both fall"),
    Scenario("kill_follower", ("kill:station=follower,at=10",),
             expect=(("follower", "kill commanded"),), crash_ok=(2,),
             note="commanded kill: motors off, the follower falls (documented)"),
    Scenario("motor_weak", ("motor_weak:vehicle=2,motor=1,scale=0.8,at=10",), ride_through=True),
    Scenario("gust", ("gust:vehicle=2,fx=1.0,at=10,for=2",), ride_through=True,
             note="1 N toward the leader for 2 s: the leader's separation filter gives way"),
    Scenario("payload_drop", ("payload_drop:vehicle=2,scale=0.85,at=10",), ride_through=True),
    Scenario("battery_low", ("battery:vehicle=1,remaining=0.06,at=10",),
             expect=(("leader", "Battery critical"),)),
    Scenario("geofence_breach", ("gust:vehicle=2,fz=-2.5,at=10,for=3",),
             expect=(("follower", "geofence breach"),), params=(("GF_MAX_VER_DIST", 1.5),),
             note="2.5 N upwards for 3 s lifts the follower through GF_MAX_VER_DIST = 1.5 m"),
)
BY_NAME = {s.name: s for s in SCENARIOS}


@dataclass
class Result:
    summary: dict
    out: Path
    wall_s: float
    fault_t: float = FAULT_T
    first_reaction: float | None = None     # s after the fault: first failsafe anywhere
    landing_error: dict = field(default_factory=dict)   # sysid -> m
    max_fence_excess: dict = field(default_factory=dict)  # sysid -> m beyond the fence
    final: list = field(default_factory=list)           # per vehicle: landed, armed, crashed
    nav_log: list = field(default_factory=list)         # (t, sysid, nav) changes
    hover_drift: float | None = None


def _observer(res: Result):
    fence = DEFAULT_GEOFENCE

    def observe(sim):
        w = sim.world
        navs = [v.nav for v in w.vehicles]
        land0: dict = {}
        airborne = [False] * len(w.vehicles)

        def hook(t):
            if w.ticks % 10:
                return
            for i, v in enumerate(w.vehicles):
                q = v.quad.pos
                ex = max(max(fence.lo[a] - q[a], q[a] - fence.hi[a]) for a in range(3))
                if ex > res.max_fence_excess.get(v.sysid, -math.inf):
                    res.max_fence_excess[v.sysid] = ex
                if v.nav != navs[i]:
                    res.nav_log.append((round(t, 3), v.sysid, v.nav))
                    navs[i] = v.nav
                if t >= FAULT_T and res.first_reaction is None:
                    if v.failsafe or any(gs.failsafes for gs in sim.stations):
                        res.first_reaction = t - FAULT_T
                if not v.landed:
                    airborne[i] = True
                if v.nav in ("LAND", "DESCEND") and v.sysid not in land0 and not v.landed:
                    land0[v.sysid] = tuple(q)
                if airborne[i] and v.landed and v.sysid in land0 and v.sysid not in res.landing_error:
                    p0 = land0[v.sysid]
                    res.landing_error[v.sysid] = math.hypot(q[0] - p0[0], q[1] - p0[1])
        return hook
    return observe


@functools.cache
def run_scenario(name: str, out_root: str) -> Result:
    sc = BY_NAME[name]
    out = Path(out_root) / name
    res = Result(summary={}, out=out, wall_s=0.0)
    t0 = time.perf_counter()
    opts = DemoOptions(plan=SHORT_BOX, out=str(out), plots=False, seed=1, inject=list(sc.inject),
                       duration=60.0, params=dict(sc.params))
    res.summary = run_demo(opts, observe=_observer(res))
    res.wall_s = time.perf_counter() - t0
    return res


def scenario_figures(res: Result) -> dict:
    """The numbers of the safety table for one scenario."""
    s = res.summary
    return {
        "first_reaction_s": None if res.first_reaction is None else round(res.first_reaction, 3),
        "min_separation_m": round(s["min_separation_m"], 3),
        "landing_error_m": max(res.landing_error.values()) if res.landing_error else None,
        "max_fence_excess_m": max(res.max_fence_excess.values()),
        "all_landed": s["all_landed"], "stations": s["stations"],
        "failsafes": [f"{e['t']:.2f} {e['station']}: {e['text']}" for e in s["failsafes"]],
        "wall_s": round(res.wall_s, 2), "sim_s": s["sim_s"],
    }


@pytest.fixture(scope="module")
def out_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("faults"))


@pytest.mark.parametrize("name", [s.name for s in SCENARIOS])
def test_fault_scenario(name, out_root):
    sc = BY_NAME[name]
    res = run_scenario(name, out_root)
    s = res.summary
    # The stations never crash.
    assert s["station_errors"] == {}, s["station_errors"]
    # No collision (a commanded kill's fall is its documented outcome, no contact).
    crashes = res.summary["collisions"]
    contacts = [c for c in _crashes(res) if "contact" in c["why"]]
    assert contacts == [], contacts
    others = [c for c in _crashes(res) if c["sysid"] not in sc.crash_ok]
    assert others == [], others
    assert crashes == len([c for c in _crashes(res) if c["sysid"] in sc.crash_ok])
    # Separation kept, fence kept.
    assert s["min_separation_m"] >= MIN_SEP, s["min_separation_m"]
    for sysid, ex in res.max_fence_excess.items():
        assert ex <= FENCE_TOL, f"vehicle {sysid} {ex:.3f} m beyond the fleet geofence"
    # Every vehicle ends on the floor, disarmed; no station left mid-flight.
    assert s["all_landed"], (s["stations"], res.nav_log)
    assert all(ph in ("done", "killed") for ph in s["stations"].values()), s["stations"]
    # The log is readable (a killed station's too) and holds the failsafes.
    _, logs = read_log(res.out)
    events = {v.name: v.events for v in logs}
    fs = {n: [e for e in ev if e[1] == "failsafe"] for n, ev in events.items()}
    for station, needle in sc.expect:
        alts = needle.split("|")
        if station is None:
            assert any(a in e[2] for a in alts for ev in events.values() for e in ev), \
                (needle, events)
        else:
            hits = [e for e in fs[station] if any(a in e[2] for a in alts)]
            assert hits, (station, needle, fs[station])
            assert hits[0][0] >= FAULT_T - 0.05     # logged with its time, after the fault
    if sc.ride_through:
        assert all(not v for v in fs.values()), fs
        assert set(s["stations"].values()) == {"done"}
        assert res.first_reaction is None
    else:
        assert res.first_reaction is not None and res.first_reaction < 3.5
    # Every fault is in the log too (kind "fault"), with its time.
    for ev in events.values():
        if ev and name not in ("station_kill_follower", "station_kill_leader"):
            assert any(e[1] == "fault" and abs(e[0] - FAULT_T) < 0.05 for e in ev)


def _crashes(res: Result) -> list:
    """The crashes of the world, from the results file of the scenario."""
    return res.summary["crashes"]


def test_follower_holds_its_place_when_the_leader_is_lost(out_root):
    """Leader body unseen: the follower holds where it is (never chases the last point),
    then lands there."""
    res = run_scenario("mocap_drop_all", out_root)
    _, logs = read_log(res.out)
    f = next(v for v in logs if v.name == "follower")
    t = f["t"]
    hold = [(tt, k, x) for tt, k, x in f.events if k == "phase" and "-> hold" in x]
    assert hold, f.events
    t_hold = hold[0][0]
    during = (t >= t_hold) & (t <= t_hold + 0.7)
    x, y = f["true_x"][during], f["true_y"][during]
    assert max(math.hypot(a - x[0], b - y[0]) for a, b in zip(x, y)) < 0.15


def test_killed_station_leaves_a_readable_log(out_root):
    res = run_scenario("station_kill_follower", out_root)
    _, logs = read_log(res.out)
    f = next(v for v in logs if v.name == "follower")
    assert f["t"][-1] >= FAULT_T - 1.0          # rows up to the last second before the kill
    assert f["t"][-1] < FAULT_T + 0.05          # and nothing after it
    assert res.summary["stations"]["follower"] == "killed"
    # Its vehicle: the offboard-loss (and vision-loss) failsafe, then down and disarmed.
    navs = [(t, n) for t, s, n in res.nav_log if s == 2]
    assert navs and navs[0][0] - FAULT_T <= 1.0 + 0.5, navs
    assert res.summary["all_landed"]


def test_leader_lands_clear_of_a_vehicle_on_the_floor(out_root):
    """The follower, cut off, lands where it is; the leader's landing point at the end
    of the plan is right above it: the leader slides to a clear spot first."""
    res = run_scenario("link_cut", out_root)
    _, logs = read_log(res.out)
    lead = next(v for v in logs if v.name == "leader")
    assert any("clear landing spot" in x for _, k, x in lead.events if k == "phase")
    assert res.summary["min_separation_m"] >= MIN_SEP


def test_hold_all_hovers_in_place_until_resumed(out_root):
    res = run_scenario("fleet_hold_resume", out_root)
    _, logs = read_log(res.out)
    for v in logs:
        t = v["t"]
        during = (t >= FAULT_T + 0.5) & (t <= 14.0)
        x, y, z = v["true_x"][during], v["true_y"][during], v["true_z"][during]
        drift = max(math.dist((a, b, c), (x[0], y[0], z[0])) for a, b, c in zip(x, y, z))
        assert drift < 0.1, (v.name, drift)
        assert any("fleet resume" in e[2] for e in v.events)


# ---------------------------------------------------------------- parsing and pieces
@pytest.mark.parametrize("text, words", [
    ("nope:body=1", ["unknown kind"]),
    ("mocap_dorp:body=1", ["did you mean", "mocap_drop"]),
    ("mocap_drop", ["needs body"]),
    ("mocap_drop:body=x", ["body", "'all'"]),
    ("mocap_drop:bdy=2", ["unknown key 'bdy'"]),
    ("mocap_drop:body=2,at=-1", ["at"]),
    ("mocap_drop:body=2,for=0", ["for"]),
    ("link_loss:vehicle=1,p=2", ["p=", "[0, 1]"]),
    ("link_delay:vehicle=1,dir=sideways", ["dir", "both"]),
    ("station_kill:station=a,for=3", ["unknown key 'for'"]),
    ("fleet:command=dance", ["land_all"]),
    ("mocap_swap:a=1,b=1", ["two different"]),
    ("mocap_drop:body=1 2", ["body"]),
])
def test_bad_fault_text_is_one_line(text, words):
    with pytest.raises(ValueError) as e:
        parse_fault(text)
    msg = str(e.value)
    assert "\n" not in msg and text.split(":")[0] in msg
    for w in words:
        assert w in msg, msg


def test_fault_defaults():
    f = parse_fault("payload_drop:vehicle=2")
    assert (f.kind, f.at, f.duration, f.params["scale"]) == ("mass", 10.0, None, 0.85)
    assert parse_fault("mocap_jump:body=1").params["dx"] == 0.5
    assert parse_fault("station_hang:station=follower").duration == 2.0
    g = parse_fault("gust:vehicle=all,fz=-1,at=3,for=0.5")
    assert (g.params["fz"], g.at, g.end) == (-1.0, 3.0, 3.5)


def test_link_impairment_loss_delay_cut_in_order():
    imp = LinkImpairment()
    imp.delay["up"] = 0.2
    assert not imp.up(1.0, b"a") and not imp.up(1.01, b"b")
    imp.delay["up"] = 0.0
    assert not imp.up(1.02, b"c")                # nothing overtakes a delayed datagram
    assert imp.due_up(1.1) == []
    assert imp.due_up(1.21) == [b"a", b"b", b"c"]
    assert imp.up(1.3, b"d")
    imp.cut["down"] = 1
    assert not imp.down(1.3, b"x") and imp.dropped["down"] == 1
    imp.cut["down"] = 0
    imp.loss["down"] = 0.5
    n = sum(imp.down(2.0, b"y") for _ in range(2000))
    assert 850 < n < 1150


def test_unknown_targets_are_refused_before_flight(tmp_path):
    for text, word in (("mocap_drop:body=7", "no such rigid body"),
                       ("link_cut:vehicle=9", "no vehicle"),
                       ("station_kill:station=nobody", "no ground station")):
        with pytest.raises(ValueError, match=word):
            run_demo(DemoOptions(plan=SHORT_BOX, out=str(tmp_path), plots=False, inject=[text],
                                 duration=1.0))


def test_fleet_file_faults(tmp_path):
    src = Path(__file__).resolve().parents[1] / "examples" / "fleet-chain3.toml"
    text = src.read_text() + '\n[faults]\ninject = ["mocap_drop:body=3,at=2,for=1"]\n'
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    d, inject = read_fleet_faults(path)
    assert inject == ["mocap_drop:body=3,at=2,for=1"] and "faults" not in d
    (tmp_path / "bad.toml").write_text(src.read_text() + '\n[faults]\ninject = ["nope"]\n')
    with pytest.raises(ValueError, match="faults.inject.*unknown kind"):
        read_fleet_faults(tmp_path / "bad.toml")


def test_demo_cli_inject_prints_failsafes_and_refuses_bad_faults(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--plan", "hover", "--duration",
                        "14", "--no-plots", "--out", str(tmp_path / "a"),
                        "--inject", "commander_stop:at=9"],
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr
    assert "dead-man" in r.stdout and "fleet commander silent" in r.stdout
    r = subprocess.run([sys.executable, "-m", "mavform", "demo", "--inject", "mocap_drop:bdy=1",
                        "--out", str(tmp_path / "b")], capture_output=True, text=True, timeout=120,
                       check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown key 'bdy'" in lines[0]


# ------------------------------------------------------------- the vehicle's geofence
def _flying_rig(params, fence=None):
    from test_world import Rig

    from sitl.commander.vehicle import VehicleConfig
    from sitl.world import World, WorldConfig

    r = Rig(params={"MIS_TAKEOFF_ALT": 1.0, **params})
    if fence is not None:
        vc = VehicleConfig(sysid=1, start=(0.5, -1.0, 0.0), params={"MIS_TAKEOFF_ALT": 1.0, **params},
                           geofence=fence)
        r.w = World(WorldConfig(n=1, vehicles=[vc]))
    r.run(0.5)
    r.arm_and_takeoff()
    return r


@pytest.mark.parametrize("action, nav, text", [
    (2, "LOITER", "holding inside"), (3, "RTL", "returning"), (5, "LAND", "landing"),
    (4, "TERMINATION", "terminating"),
])
def test_geofence_breach_takes_gf_action(action, nav, text):
    r = _flying_rig({"GF_MAX_HOR_DIST": 0.35, "GF_ACTION": action})
    v = r.v()
    v.quad.ext_force = [1.5, 0.0, 0.0]           # a push outwards (~0.5 m off in LOITER)
    assert r.run(8.0, until=lambda r: any("geofence breach" in t for t in r.texts())), r.texts()
    assert v.nav == nav
    v.quad.ext_force = [0.0, 0.0, 0.0]
    assert any("GF_MAX_HOR_DIST" in t for t in r.texts()), r.texts()
    assert any(f"geofence breach, {text}" in t for t in r.texts()), r.texts()
    # What a ground station reads in it: the vehicle's failsafe acted.
    assert any(vehicle_failsafe(t) == "acted" for t in r.texts()), r.texts()
    if action == 4:
        assert not v.armed
        return
    r.run(4.0)
    d = math.hypot(v.quad.pos[0] - v.home[0], v.quad.pos[1] - v.home[1])
    if action == 2:        # back inside and holding there
        assert d < 0.35 and v.nav == "LOITER" and v.failsafe == "geofence breach"
    assert r.w.crashes == []


def test_geofence_box_and_warn_only():
    r = _flying_rig({"GF_ACTION": 1}, fence=((0.0, 0.8), (-5.0, 5.0), (-3.0, 1.0)))
    v = r.v()
    v.quad.ext_force = [0.0, 0.0, 0.0]
    r.run(1.0)
    assert v.nav == "LOITER" and not any("Geofence" in t for t in r.texts())
    v.quad.ext_force = [1.2, 0.0, 0.0]
    assert r.run(6.0, until=lambda r: any("Geofence: x" in t for t in r.texts()))
    assert v.nav == "LOITER" and v.failsafe is None      # warn only
    said = {vehicle_failsafe(t) for t in r.texts() if "Geofence" in t}
    assert said == {"warning"}, r.texts()
    with pytest.raises(ValueError, match="geofence"):
        from sitl.commander.vehicle import VehicleConfig

        VehicleConfig(geofence=((1, 0), (0, 1), (0, 1)))


# --------------------------------------------------------------------- mavform sitl
def test_sitl_inject_vehicle_faults_and_refuses_ground_faults():
    from test_sitl_faults import assert_one_line_error, run_cli

    p = run_cli("--inject", "station_kill:station=leader", "--duration", "1")
    assert_one_line_error(p, "ground-side fault")
    p = run_cli("--inject", "mocap_drop:body=5", "--duration", "1")
    assert_one_line_error(p, "no such rigid body")
    p = run_cli("--vehicles", "2", "--speed", "20", "--duration", "3", "--json",
                "--inject", "battery:vehicle=2,remaining=0.5,at=1",
                "--inject", "link_cut:vehicle=1,at=0.5", timeout=120)
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["vehicles"][1]["battery"] <= 0.5 and d["vehicles"][0]["battery"] > 0.9
    assert [f["fault"] for f in d["faults"]] == ["MAVLink of vehicle 1: cut for good",
                                                 "vehicle 2: battery suddenly at 50 %"]


def test_pilot_mode_switch_during_formation_stops_the_station_without_landing(tmp_path):
    """A pilot (QGC, or the RC) switches the follower to Hold mid-flight:
    its station logs it and stops commanding (no LAND over the pilot, no setpoints), but
    keeps forwarding MOCAP; the pilot lands it later and the station ends "done"."""
    from pymavlink.dialects.v20 import common as M

    gcs = M.MAVLink(None, srcSystem=255, srcComponent=190)       # QGroundControl's ids
    seen = {}

    def observe(sim):
        w = sim.world
        fol = next(gs for gs in sim.stations if gs.cfg.role == "follower")

        def hook(t):
            v = w.vehicles[1]
            if "switch" not in seen and t >= FAULT_T:
                w.deliver(1, "api", M.MAVLink_command_long_message(
                    2, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0).pack(gcs), ("127.0.0.1", 14550))
                seen["switch"] = t
            if "switch" in seen and "sp" not in seen and fol.phase == "pilot":
                seen["sp"], seen["vision"] = fol.setpoints_sent, fol.vision_sent
            if t >= FAULT_T + 8.0 and "land" not in seen:
                seen["navs"] = v.nav
                seen["sp_after"], seen["vision_after"] = fol.setpoints_sent, fol.vision_sent
                w.deliver(1, "api", M.MAVLink_command_long_message(
                    2, 1, 21, 0, 0, 0, 0, NAN, NAN, NAN, NAN).pack(gcs), ("127.0.0.1", 14550))
                seen["land"] = t
        return hook

    opts = DemoOptions(plan=SHORT_BOX, out=str(tmp_path), plots=False, seed=1, duration=40.0,
                       workers=1)
    s = run_demo(opts, observe=observe)
    ev = [e for e in s["failsafes"] if e["station"] == "follower"]
    assert ev == [], ev                                   # no failsafe, no landing by it
    assert seen["navs"] == "LOITER"                       # the pilot's Hold, 8 s later
    assert seen["sp_after"] == seen["sp"]                 # no setpoint since the switch
    assert seen["vision_after"] > seen["vision"] + 300    # MOCAP still forwarded (50 Hz)
    assert s["stations"]["follower"] == "done"            # landed by the pilot, disarmed
    events = (tmp_path / "follower-events.csv").read_text()
    assert "pilot or another ground station" in events and "-> landing" not in events


if __name__ == "__main__":   # the table of docs/safety.md
    import tempfile

    root = tempfile.mkdtemp()
    for sc in SCENARIOS:
        res = run_scenario(sc.name, root)
        f = scenario_figures(res)
        f["vehicle_modes"] = [f"{t:.2f} v{s} {n}" for t, s, n in res.nav_log if t >= FAULT_T]
        f["landing_error_by_vehicle"] = {k: round(v, 3) for k, v in res.landing_error.items()}
        print(json.dumps({"scenario": sc.name, **f}))
