"""Plan and fleet file formats: shipped examples, built-ins, validation messages."""

import math
from pathlib import Path

import pytest

from mavform.station.plans import (
    BOX_CORNERS,
    CAPTURE_VOLUME,
    DEFAULT_GEOFENCE,
    Box,
    Fleet,
    VehicleSpec,
    builtin_plan,
    fleet_from_dict,
    load_fleet,
    load_plan,
    plan_from_dict,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def same_plan(a, b):
    assert [w.pos for w in a.waypoints] == [w.pos for w in b.waypoints]
    assert [a.speed_of(i) for i in range(len(a.waypoints))] == \
           [b.speed_of(i) for i in range(len(b.waypoints))]
    assert [a.hold_of(i) for i in range(len(a.waypoints))] == \
           [b.hold_of(i) for i in range(len(b.waypoints))]
    assert [a.yaw_of(i) for i in range(len(a.waypoints))] == \
           [b.yaw_of(i) for i in range(len(b.waypoints))]
    assert (a.accel, a.yaw_rate, a.yaw_accel, a.name) == (b.accel, b.yaw_rate, b.yaw_accel, b.name)
    assert a.fence == b.fence and a.volume == b.volume


# --------------------------------------------------------------------------- plans


def test_box_example_is_the_papers_box():
    p = load_plan(EXAMPLES / "box.toml")
    corners = [(x, y, z) for (x, y, z) in BOX_CORNERS]
    assert [w.pos for w in p.waypoints] == corners + [(0.0, 0.0, -1.0)]
    # PAPER.md order, spelled out.
    assert corners == [(0, 0, -1), (1, 0, -1), (1, 1, -1), (0, 1, -1),
                       (0, 1, -1.5), (1, 1, -1.5), (1, 0, -1.5), (0, 0, -1.5)]
    assert all(p.speed_of(i) == 0.25 for i in range(9))
    assert [p.hold_of(i) for i in range(9)] == [3.0] * 8 + [0.0]
    # Every corner of the box x, y in {0, 1}, z in {-1, -1.5} visited once.
    assert sorted(corners) == sorted((x, y, z) for x in (0.0, 1.0) for y in (0.0, 1.0)
                                     for z in (-1.5, -1.0))
    path = sum(math.dist(a.pos, b.pos) for a, b in zip(p.waypoints, p.waypoints[1:]))
    assert path == pytest.approx(7.0)
    assert path / 0.25 + 8 * 3.0 == pytest.approx(52.0)
    same_plan(p, builtin_plan("box"))


def test_hover_example_and_builtins():
    h = load_plan(EXAMPLES / "hover.toml")
    assert [w.pos for w in h.waypoints] == [(0.5, 0.5, -1.0)]
    same_plan(h, builtin_plan("hover"))
    same_plan(load_plan("box"), builtin_plan("box"))      # a bare built-in name needs no file
    assert load_plan("hover").source == "<builtin:hover>"
    with pytest.raises(ValueError, match="not a built-in plan"):
        load_plan("boxx")


def test_defaults_are_the_papers_volume_and_a_fence_inside_it():
    assert CAPTURE_VOLUME.lo == (-1.5, -1.5, -3.0) and CAPTURE_VOLUME.hi == (2.5, 2.5, 0.0)
    for i in range(3):
        assert CAPTURE_VOLUME.lo[i] < DEFAULT_GEOFENCE.lo[i]
        assert DEFAULT_GEOFENCE.hi[i] <= CAPTURE_VOLUME.hi[i]
    p = plan_from_dict({"waypoint": [{"pos": [0, 0, -1]}]})
    assert p.fence == DEFAULT_GEOFENCE and p.volume == CAPTURE_VOLUME


def test_plan_overrides_and_degrees():
    p = plan_from_dict({
        "plan": {"speed": 0.5, "hold": 1.0, "yaw": 90.0, "yaw_rate": 30.0},
        "waypoint": [{"pos": [0, 0, -1]}, {"pos": [1, 0, -1], "speed": 0.1, "hold": 0,
                                            "yaw": -45}],
        "geofence": {"min": [-1, -1, -2], "max": [2, 2, 0]},
    })
    assert p.speed_of(0) == 0.5 and p.speed_of(1) == 0.1
    assert p.hold_of(0) == 1.0 and p.hold_of(1) == 0.0
    assert p.yaw_of(0) == pytest.approx(math.pi / 2) and p.yaw_of(1) == pytest.approx(-math.pi / 4)
    assert p.yaw_rate == pytest.approx(math.radians(30))
    assert p.fence == Box((-1, -1, -2), (2, 2, 0))


BAD_PLANS = [
    ('[[waypoint]]\nspeed = 1.0\n', "waypoint[0].pos", "missing"),
    ('[[waypoint]]\npos = [0, 0, -1]\nspeed = "fast"\n', "waypoint[0].speed", "must be a number"),
    ('[[waypoint]]\npos = [0, 0, -1]\nspeed = -0.25\n', "waypoint[0].speed", "must be > 0"),
    ('[[waypoint]]\npos = [0, 0, -1]\nspeed = 0\n', "waypoint[0].speed", "must be > 0"),
    ('[[waypoint]]\npos = [0, nan, -1]\n', "waypoint[0].pos[1]", "finite"),
    ('[[waypoint]]\npos = [0, 0, -1]\nhold = inf\n', "waypoint[0].hold", "finite"),
    ('[[waypoint]]\npos = [0, 0, -1]\nhold = -1\n', "waypoint[0].hold", ">= 0"),
    ('[[waypoint]]\npos = [0, 0]\n', "waypoint[0].pos", "3 numbers"),
    ('[[waypoint]]\npos = [0, 0, true]\n', "waypoint[0].pos[2]", "must be a number"),
    ('[[waypoint]]\npos = [0, 0, -1]\nhodl = 2\n', "waypoint[0].hodl", "did you mean 'hold'"),
    ('[plan]\nsped = 1\n[[waypoint]]\npos = [0, 0, -1]\n', "plan.sped", "did you mean 'speed'"),
    ('[plan]\naccel = -1\n[[waypoint]]\npos = [0, 0, -1]\n', "plan.accel", "must be > 0"),
    ('[plan]\nyaw = nan\n[[waypoint]]\npos = [0, 0, -1]\n', "plan.yaw", "finite"),
    ('[plan]\nname = 3\n[[waypoint]]\npos = [0, 0, -1]\n', "plan.name", "must be a string"),
    ('[plan]\nspeed = 1\n', "waypoint", "missing"),
    ('waypoint = []\n', "waypoint", "non-empty"),
    ('[[waypoints]]\npos = [0, 0, -1]\n', "waypoints", "did you mean 'waypoint'"),
    ('[[waypoint]]\npos = [0, 0, -1]\n[geofence]\nmin = [0, 0, -1]\nmax = [1, -1, 0]\n',
     "geofence", "min.y (0) must be < max.y (-1)"),
    ('[[waypoint]]\npos = [0, 0, -1]\n[geofence]\nmin = [0, 0, -1]\n', "geofence.max", "missing"),
    (('[[waypoint]]\npos = [0, 0, -1]\n[geofence]\nmin = [-2, -1, -2]\nmax = [1, 1, 0]\n'
      '[capture_volume]\nmin = [-1.5, -1.5, -3]\nmax = [2.5, 2.5, 0]\n'),
     "geofence", "outside the capture_volume"),
]


def assert_one_line_error(load, path, key: str, what: str) -> None:
    """``load(path)`` raises a ValueError of one line that starts with the file and the key
    and says ``what``."""
    with pytest.raises(ValueError) as ei:
        load(path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: {key}"), msg
    assert what in msg, msg


@pytest.mark.parametrize("text,key,what", BAD_PLANS)
def test_bad_plan_is_one_line_naming_file_and_key(tmp_path, text, key, what):
    assert_one_line_error(load_plan, write(tmp_path, "bad.toml", text), key, what)


def test_unreadable_and_malformed_plan_files(tmp_path):
    with pytest.raises(ValueError, match=r"missing\.toml: cannot read plan file"):
        load_plan(tmp_path / "missing.toml")
    p = write(tmp_path, "broken.toml", "[[waypoint]\npos = [0,0,-1]\n")
    with pytest.raises(ValueError, match=r"broken\.toml: not valid TOML"):
        load_plan(p)


# --------------------------------------------------------------------------- fleets


def test_v5_fleet():
    f = load_fleet(EXAMPLES / "fleet-v5.toml")
    assert len(f.vehicles) == 5
    assert [v.name for v in f.leaders] == ["lead"]
    assert len({v.system_id for v in f.vehicles}) == 5 and len({v.body for v in f.vehicles}) == 5
    assert all(v.follows == "lead" for v in f.vehicles if not v.is_leader)
    same_plan(f.plans["lead"], builtin_plan("box"))
    assert (f.min_distance, f.margin) == (0.6, 0.15)
    # A V: mirror-symmetric in y, every follower behind the leader.
    offs = sorted(v.offset for v in f.vehicles if not v.is_leader)
    assert all(o[0] < 0 for o in offs)
    assert sorted((o[0], -o[1], o[2]) for o in offs) == offs


def test_chain3_fleet():
    f = load_fleet(EXAMPLES / "fleet-chain3.toml")
    assert [v.name for v in f.order()] == ["A", "B", "C"]
    assert f.vehicle("C").follows == "B" and f.vehicle("B").follows == "A"
    assert f.root_of("C").name == "A"
    assert all(v.offset_frame == "heading" for v in f.vehicles if not v.is_leader)


def fleet_text(*vehicles, head='[fleet]\nplan = "hover"\n'):
    out = head
    for v in vehicles:
        out += "[[vehicle]]\n" + "".join(f"{k} = {val}\n" for k, val in v.items())
    return out


LEAD = {"name": '"lead"', "system_id": 1, "body": 1, "role": '"leader"'}
WING = {"name": '"wing"', "system_id": 2, "body": 2, "role": '"follower"', "follows": '"lead"',
        "offset": "[-1.0, 0.0, 0.0]"}

BAD_FLEETS = [
    ([LEAD, {**WING, "name": '"lead"'}], "vehicle[1].name", "already used by vehicle 'lead'"),
    ([LEAD, {**WING, "system_id": 1}], "vehicle[1].system_id", "already used"),
    ([LEAD, {**WING, "body": 1}], "vehicle[1].body", "already used"),
    ([LEAD, {**WING, "follows": '"lead2"'}], "vehicle[1].follows", "'lead2' is not a vehicle"),
    ([LEAD, {**WING, "follows": '"wing"'}], "vehicle[1].follows", "cannot follow itself"),
    ([LEAD, {k: v for k, v in WING.items() if k != "offset"}], "vehicle[1].offset", "missing"),
    ([LEAD, {k: v for k, v in WING.items() if k != "follows"}], "vehicle[1].follows", "missing"),
    ([{**LEAD, "offset": "[1, 0, 0]"}], "vehicle[0].offset", "leader 'lead' cannot have"),
    ([LEAD, {**WING, "role": '"wingman"'}], "vehicle[1].role", "'leader' or 'follower'"),
    ([LEAD, {**WING, "offset_frame": '"body"'}], "vehicle[1].offset_frame", "'world' or 'heading'"),
    ([LEAD, {**WING, "system_id": 300}], "vehicle[1].system_id", "1..255"),
    ([LEAD, {**WING, "system_id": 2.0}], "vehicle[1].system_id", "must be an integer"),
    ([LEAD, {**WING, "offset": "[-1, nan, 0]"}], "vehicle[1].offset[1]", "finite"),
    ([LEAD, {**WING, "ofset": "[-1, 0, 0]"}], "vehicle[1].ofset", "did you mean 'offset'"),
    ([{k: v for k, v in LEAD.items() if k != "body"}], "vehicle[0].body", "missing"),
    ([LEAD, {**WING, "plan": '"box"'}], "vehicle[1].plan", "cannot have a plan"),
    ([{**LEAD, "name": '"a b"'}], "vehicle[0].name", "letters, digits"),
    ([LEAD, {**WING, "name": '"x"', "follows": '"y"', "system_id": 3, "body": 3},
      {**WING, "name": '"y"', "follows": '"x"', "system_id": 4, "body": 4}],
     "vehicle[1].follows", "cycle x -> y -> x has no leader"),
]


@pytest.mark.parametrize("vehicles,key,what", BAD_FLEETS)
def test_bad_fleet_is_one_line_naming_file_and_key(tmp_path, vehicles, key, what):
    path = write(tmp_path, "fleet.toml", fleet_text(*vehicles))
    assert_one_line_error(load_fleet, path, key, what)


def test_fleet_plan_errors_name_the_fleet_key(tmp_path):
    path = write(tmp_path, "fleet.toml", fleet_text(LEAD, head='[fleet]\nplan = "nope.toml"\n'))
    with pytest.raises(ValueError, match=r"fleet\.toml: fleet\.plan: .*nope\.toml: cannot read"):
        load_fleet(path)
    write(tmp_path, "mine.toml", '[[waypoint]]\npos = [0, 0, -1]\nspeed = -1\n')
    path = write(tmp_path, "fleet2.toml", fleet_text({**LEAD, "plan": '"mine.toml"'}, head=""))
    with pytest.raises(ValueError, match=r"vehicle\[0\]\.plan: .*mine\.toml: waypoint\[0\]\.speed"):
        load_fleet(path)


def test_fleet_plan_relative_to_the_fleet_file(tmp_path):
    write(tmp_path, "mine.toml", '[[waypoint]]\npos = [0.2, 0.3, -1.2]\n')
    path = write(tmp_path, "fleet.toml", fleet_text(LEAD, WING, head='[fleet]\nplan = "mine.toml"\n'))
    f = load_fleet(path)
    assert f.plans["lead"].waypoints[0].pos == (0.2, 0.3, -1.2)
    assert "wing" not in f.plans


def test_several_independent_leaders_and_chains_are_valid():
    vs = (VehicleSpec("a", 1, 1), VehicleSpec("b", 2, 2),
          VehicleSpec("a1", 3, 3, "follower", "a", (-1, 0, 0)),
          VehicleSpec("a2", 4, 4, "follower", "a1", (-1, 0, 0)),
          VehicleSpec("b1", 5, 5, "follower", "b", (0, -1, 0)))
    f = Fleet(vs)
    assert [v.name for v in f.leaders] == ["a", "b"]
    assert f.root_of("a2").name == "a" and f.root_of("b1").name == "b"
    order = [v.name for v in f.order()]
    assert order.index("a") < order.index("a1") < order.index("a2")


def test_fleet_from_dict_rejects_no_vehicles():
    with pytest.raises(ValueError, match="vehicle: missing"):
        fleet_from_dict({"fleet": {"name": "x"}}, source="f.toml")


_WING = ('[fleet]\nplan = "hover"\n[[vehicle]]\nname = "lead"\nsystem_id = 1\nbody = 1\n'
         'role = "leader"\n[[vehicle]]\nname = "wing"\nsystem_id = 2\nbody = 2\n'
         'role = "follower"\nfollows = "lead"\n')


def test_v_to_line_fleet_has_keyframed_slots():
    f = load_fleet(EXAMPLES / "fleet-v-to-line.toml")
    left = f.vehicle("left")
    assert left.slots is not None and left.offset == (-0.6, -0.6, 0.0)     # the first slot
    assert left.slots.rows()[2] == [9.0, 0.0, -0.9, 0.0]
    assert f.plans["lead"].source.endswith("box-flythrough.toml")


@pytest.mark.parametrize("slots, what", [
    ("[[0.0, -1.0, 0.0, 0.0], [2.0, -1.0, 1.0, 0.0], [2.0, 0.0, 1.0, 0.0]]",
     "vehicle[1].slots[2][0]: t must be > the previous keyframe's (2 s), got 2.0"),
    ("[[0.0, -1.0, 0.0, 0.0], [1.0, -1.0, 0.0]]",
     "vehicle[1].slots[1]: must be 4 numbers [t, dx, dy, dz] (s, m), got [1.0, -1.0, 0.0]"),
    ("[[0.0, -1.0, nan, 0.0]]", "vehicle[1].slots[0][2]: must be finite, got nan"),
    ("[[0.0, -1.0, inf, 0.0]]", "vehicle[1].slots[0][2]: must be finite, got inf"),
    ("[[-1.0, -1.0, 0.0, 0.0]]", "vehicle[1].slots[0][0]: t must be >= 0 s"),
    ("[]", "vehicle[1].slots: must be a list of keyframes"),
    ('[[0.0, "a", 0.0, 0.0]]', "vehicle[1].slots[0][1]: must be a number, got str 'a'"),
])
def test_bad_slots_are_one_line_naming_file_and_key(tmp_path, slots, what):
    p = write(tmp_path, "f.toml", _WING + f"slots = {slots}\n")
    with pytest.raises(ValueError) as e:
        load_fleet(p)
    assert str(e.value).startswith(str(p) + ": ") and what in str(e.value)
    assert "\n" not in str(e.value)


def test_slots_not_with_an_offset_nor_on_a_leader(tmp_path):
    p = write(tmp_path, "f.toml", _WING + 'offset = [-1.0, 0.0, 0.0]\nslots = [[0, -1, 0, 0]]\n')
    with pytest.raises(ValueError, match=r"vehicle\[1\]\.offset: not with slots"):
        load_fleet(p)
    p = write(tmp_path, "g.toml", _WING.replace('role = "leader"\n', 'role = "leader"\n'
                                                'slots = [[0, -1, 0, 0]]\n', 1)
              + 'offset = [-1.0, 0.0, 0.0]\n')
    with pytest.raises(ValueError, match=r"vehicle\[0\]\.slots: only a follower has slots"):
        load_fleet(p)
