"""The live view (``--live``): Foxglove's WebSocket server streams the flight as it
flies, and a client speaking its protocol (foxglove.websocket.v1, which the SDK's
server calls foxglove.sdk.v1; the ``websockets`` library)
receives the vehicles' scene updates at the stations' rate with the flight log's
positions."""

from __future__ import annotations

import socket

import pytest
from foxdecode import connect, entity, receive

from mavform.cli import main
from mavform.core.flightlog import read_log
from mavform.testing.procs import finish, free_udp_block, python

pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")
pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rate(times: list[float]) -> float:
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0


async def test_demo_streams_scene_updates_with_the_logs_positions(tmp_path):
    port = free_tcp_port()
    out = tmp_path / "demo"
    proc = python("-m", "mavform", "demo", "--plan", "hover", "--duration", "7", "--out", str(out),
                  "--no-plots", "--json", "--live", f"127.0.0.1:{port}", "--live-pace", "1")
    got: dict[str, list] = {"/leader/scene": [], "/follower/scene": [], "/follower/error": []}
    try:
        ws = await connect(f"ws://127.0.0.1:{port}")
        assert ws.subprotocol == "foxglove.sdk.v1"          # foxglove.websocket.v1, renamed
        channels = await receive(ws, set(got), lambda topic, ns, wall, msg:
                                 got[topic].append((ns, wall, msg)), timeout=60)
    finally:
        rc, _, e = finish(proc, timeout=60)
    assert rc == 0, e[-2000:]
    assert channels["/leader/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/leader/scene"]["encoding"] == "protobuf"
    assert {"/tf", "/world/scene", "/leader/status", "/follower/events"} <= set(channels)
    _, logs = read_log(out)
    rates = {}
    for vl in logs:
        msgs = got[f"/{vl.name}/scene"]
        rates[vl.name] = rate([w for _, w, _ in msgs])
        assert len(msgs) > 100, (vl.name, len(msgs))
        # Every update carries the vehicle's body where the log has it, at the log's time.
        row_of = {round(t * 1e6): i for i, t in enumerate(vl["t"])}
        matched = 0
        for ns, _, upd in msgs:
            body = entity(upd, vl.name)
            assert body is not None
            stamp = body.timestamp.seconds * 10**9 + body.timestamp.nanos
            assert stamp == ns
            i = row_of[round(ns / 1e3)]
            p = body.arrows[0].pose.position
            assert (p.x, p.y, p.z) == pytest.approx(
                (vl["own_x"][i], vl["own_y"][i], vl["own_z"][i]), abs=2e-6)
            matched += 1
        assert matched == len(msgs)
    err_rate = rate([w for _, w, _ in got["/follower/error"]])
    print(f"\nlive rates (Hz, wall clock, pace 1): scene {rates}, /follower/error {err_rate:.1f}")
    assert min(rates.values()) >= 10.0, rates
    err = got["/follower/error"]
    assert err and {"x", "y", "z", "norm", "kind"} <= set(err[-1][2])
    assert err[-1][2]["kind"] == "formation"


async def test_sitl_streams_every_vehicle(tmp_path):
    port = free_tcp_port()
    base = free_udp_block(4)
    proc = python("-m", "mavform", "sitl", "-n", "2", "--duration", "3", "--no-gcs",
                  "--api-port", str(base), "--api-local-port", str(base + 2),
                  "--geofence=-2,-2,-3,3,3,0", "--live", f"127.0.0.1:{port}")
    got: dict[str, list] = {"/vehicle1/scene": [], "/vehicle2/scene": [], "/world/scene": []}
    try:
        ws = await connect(f"ws://127.0.0.1:{port}")
        await receive(ws, set(got), lambda topic, ns, wall, msg: got[topic].append((wall, msg)),
                      timeout=30)
    finally:
        rc, _, e = finish(proc, timeout=60)
    assert rc == 0, e[-2000:]
    room = got.pop("/world/scene")
    assert room and [e.id for e in room[-1][1].entities] == ["geofence"]
    for topic, msgs in got.items():
        assert len(msgs) > 20 and rate([w for w, _ in msgs]) >= 10.0, (topic, len(msgs))
        name = topic.split("/")[1]
        p = entity(msgs[-1][1], name).arrows[0].pose.position
        assert abs(p.z) < 0.2                  # on the ground, where the simulator starts it


@pytest.mark.parametrize("address, code, needle", [
    ("127.0.0.1:http", 2, "expected HOST:PORT"),
    ("127.0.0.1:70000", 2, "out of range"),
    ("no-such-host.invalid:8765", 1, "cannot serve on no-such-host.invalid:8765"),
])
def test_bad_live_address_is_one_line(capsys, tmp_path, address, code, needle):
    rc = main(["demo", "--duration", "1", "--out", str(tmp_path), "--live", address])
    err = capsys.readouterr().err
    assert rc == code and needle in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_live_port_in_use_is_one_line(capsys, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["demo", "--duration", "1", "--out", str(tmp_path), "--live",
                   f"127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert rc == 1 and "in use" in err and len(err.strip().splitlines()) == 1, err


def test_pacer_holds_simulated_time_to_the_wall_clock():
    from mavform.view.live import Pacer

    wall = [0.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        wall[0] += dt

    p = Pacer(2.0, clock=lambda: wall[0], sleep=sleep)
    for k in range(1001):                      # 1 s of simulated time, 1 ms steps
        p(k * 0.001)
    assert wall[0] == pytest.approx(0.5, abs=0.011)
    fast = Pacer(0.0, clock=lambda: 0.0, sleep=lambda dt: pytest.fail("slept"))
    for k in range(100):
        fast(k * 0.001)


def test_live_default_binds_loopback_only():
    from mavform.view.live import parse_address

    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("9000") == ("127.0.0.1", 9000)
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:9001") == ("0.0.0.0", 9001)



async def test_a_station_streams_what_it_knows(tmp_path):
    """``mavform follower --live``: its own vehicle (the rows of its flight log) and the
    other body from MOCAP (the leader's, ``/body1/scene``), at the station's 50 Hz."""
    import asyncio

    from mavform.core.flightlog import read_log
    from mavform.testing import formation

    port = free_tcp_port()
    got: dict[str, list] = {"/follower/scene": [], "/body1/scene": []}
    with formation(log=tmp_path / "flight", start=False) as f:
        f.start_station("follower", "follower", 2, "--live", f"127.0.0.1:{port}")
        ws = await connect(f"ws://127.0.0.1:{port}")
        try:
            await asyncio.wait_for(receive(ws, set(got), lambda topic, ns, wall, msg:
                                           got[topic].append((ns, wall, msg)), timeout=3), 10)
        finally:
            await ws.close()
    rates = {t: rate([w for _, w, _ in m]) for t, m in got.items()}
    print(f"\nstation live rates (Hz, wall clock): {rates}")
    assert min(rates.values()) >= 10.0, rates
    lead = entity(got["/body1/scene"][-1][2], "body1").arrows[0].pose.position
    assert (lead.x, lead.y) == pytest.approx((0.5, 0.5), abs=0.05)       # the leader's start
    _, logs = read_log(tmp_path / "flight")
    fol = logs[0]
    row_of = {round(t * 1e6): i for i, t in enumerate(fol["t"])}
    matched = 0
    for ns, _, upd in got["/follower/scene"]:
        i = row_of.get(round(ns / 1e3))
        if i is None:
            continue                              # not yet flushed when the station stopped
        p = entity(upd, "follower").arrows[0].pose.position
        assert (p.x, p.y, p.z) == pytest.approx((fol["own_x"][i], fol["own_y"][i],
                                                 fol["own_z"][i]), abs=2e-6)
        matched += 1
    assert matched > 0.8 * len(got["/follower/scene"])


def test_the_shipped_layout_shows_the_topics_we_publish():
    """examples/foxglove-layout.json is the SDK-built layout of the paper's pair, and every
    topic and field it shows is one the builder publishes."""
    import dataclasses
    import json
    from pathlib import Path

    from mavform.view.layout import layout_json
    from mavform.view.scene import VEHICLE_TOPICS, WORLD_SCENE, Status, TrackingError

    path = Path(__file__).resolve().parent.parent / "examples" / "foxglove-layout.json"
    assert path.read_text() == layout_json(("leader", "follower"))
    d = json.loads(path.read_text())
    panels = {}

    def walk(c):
        if c.get("type") == "split":
            for it in c["items"]:
                walk(it["content"])
        else:
            panels[c["panelType"]] = c["config"]

    walk(d["content"])
    assert set(panels) == {"ThreeDee", "Plot", "StateTransitions", "Log"}
    assert set(panels["ThreeDee"]["topics"]) == {WORLD_SCENE, "/leader/scene", "/follower/scene"}
    fields = {"error": {f.name for f in dataclasses.fields(TrackingError)},
              "status": {f.name for f in dataclasses.fields(Status)}}
    paths = [s["value"] for s in panels["Plot"]["paths"]]
    assert "/follower/error.norm" in paths
    for cfg in (panels["Plot"], panels["StateTransitions"]):
        for s in cfg["paths"]:
            topic, _, fld = s["value"].partition(".")
            _, vehicle, kind = topic.split("/")
            assert kind in VEHICLE_TOPICS and fld in fields[kind], s["value"]
