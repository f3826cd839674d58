"""The one message builder of the MCAP export and the live view (mavform.view.scene)."""

from __future__ import annotations

import json
import math

import pytest

from mavform.view.scene import (
    Publisher,
    SceneBuilder,
    Status,
    TrackingError,
    json_schema,
    sample_from_row,
)


def row(**kw):
    r = {"t": 1.0, "phase": "mission", "mode": "OFFBOARD", "armed": 1.0, "own_ok": 1.0,
         "own_x": 0.5, "own_y": -1.0, "own_z": -1.5, "own_yaw": math.pi / 2,
         "des_x": 0.4, "des_y": -1.0, "des_z": -1.5, "sp_x": 0.45, "sp_y": -1.0, "sp_z": -1.5,
         "sp_yaw": 0.0, "mocap_lat": 0.01}
    r.update(kw)
    return r


def test_schemas_come_from_the_dataclasses():
    s = json_schema(TrackingError)
    assert s["title"] == "mavform.TrackingError"
    assert s["properties"]["norm"]["type"] == "number"
    assert set(s["required"]) == {"t", "kind", "reference", "in_mission", "x", "y", "z", "norm"}
    st = json_schema(Status)
    assert st["properties"]["armed"]["type"] == ["boolean", "null"]
    assert st["properties"]["other"]["properties"]["x"]["type"] == ["number", "null"]
    assert "(s)" in st["properties"]["mocap_lat_s"]["description"]


def test_a_row_becomes_a_sample_and_its_messages():
    s = sample_from_row("f", row())
    assert s.pos == (0.5, -1.0, -1.5) and s.ref == (0.4, -1.0, -1.5)
    assert s.error == pytest.approx((0.1, 0.0, 0.0)) and s.in_mission
    topics = [t for t, _ in SceneBuilder().vehicle(s)]
    assert topics == ["/f/scene", "/tf", "/f/mocap", "/f/desired", "/f/setpoint", "/f/error",
                      "/f/status"]


def test_unknown_values_give_no_message_and_null_fields():
    nan = math.nan
    s = sample_from_row("f", row(own_x=nan, des_x=None, sp_x="", armed=nan, mocap_lat=None))
    assert s.pos is None and s.ref is None and s.error is None and s.setpoint is None
    assert s.status.armed is None and s.status.mocap_lat_s is None
    msgs = dict(SceneBuilder().vehicle(s))
    assert set(msgs) == {"/f/scene", "/f/status"}


def test_the_trail_keeps_the_last_seconds():
    b = SceneBuilder(trail_s=1.0, trail_every=0.1)
    for k in range(50):                       # 2.5 s at 20 Hz, moving north
        s = sample_from_row("f", row(t=k * 0.05, own_x=k * 0.05))
        b.scene(s)
    pts = b._trails["f"]
    assert 9 <= len(pts) <= 11 and pts[0][0] >= 2.45 - 1.0 - 1e-9


def test_the_publisher_logs_json_and_counts(tmp_path):
    foxglove = pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    ctx = foxglove.Context()
    pub = Publisher(ctx)
    w = foxglove.open_mcap(tmp_path / "x.mcap", context=ctx)
    b = SceneBuilder()
    pub.log_all(b.vehicle(sample_from_row("f", row())), 1.0)
    pub.log(*b.event("f", 1.5, "failsafe", "own body lost"), 1.5)
    w.close()
    pub.close()
    assert pub.counts["/f/error"] == 1 and pub.counts["/f/events"] == 1
    with open(tmp_path / "x.mcap", "rb") as f:
        msgs = {c.topic: (s.name, m) for s, c, m in make_reader(f).iter_messages()}
    name, m = msgs["/f/error"]
    assert name == "mavform.TrackingError" and m.log_time == 10**9
    assert json.loads(m.data)["x"] == pytest.approx(0.1)
    assert msgs["/f/events"][0] == "foxglove.Log"


def test_negative_times_are_refused():
    with pytest.raises(ValueError, match="t >= 0"):
        SceneBuilder().vehicle(sample_from_row("f", row(t=-1.0)))
