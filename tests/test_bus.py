"""The bus: in-process determinism, the payload codec, and MQTT against a real broker."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import statistics
import time

import numpy as np
import pytest

from mavform.bus import (
    ALL_KINDS,
    BusConnectionError,
    CommandKind,
    CommandTracker,
    FleetCommand,
    FleetCommander,
    FleetHeartbeat,
    HeartbeatMonitor,
    InProcessBus,
    Kind,
    MqttBus,
    PayloadError,
    Topics,
    VehicleState,
    decode,
    encode,
    make_bus,
    parse_mqtt_url,
)
from mavform.core.frames import MocapFrame, RigidBody
from mavform.testing.broker import Broker, available_impls, broker_fixture, free_port

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

broker = broker_fixture()


@contextlib.contextmanager
def bus_pair(url: str, **kw):
    """``(pub, rx)``: two MQTT buses on ``url`` (``MqttBus(url, **kw)``), closed at the end."""
    pub = MqttBus(url, **kw)
    rx = MqttBus(url, **kw)
    try:
        yield pub, rx
    finally:
        pub.close()
        rx.close()

Q90 = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))


def frame(seq: int, t: float | None = None, n: int = 2) -> MocapFrame:
    t = float(seq) * 0.02 if t is None else t
    return MocapFrame(seq, t, {i: RigidBody(i, (0.1 * i + seq, -0.2 * i, -1.0 - i), Q90 if i % 2 else
                                            (1.0, 0.0, 0.0, 0.0)) for i in range(1, n + 1)})


def state(name: str = "uav1", t: float = 1.0, **kw) -> VehicleState:
    d = {"name": name, "sysid": 2, "t": t, "pos": (1.0, 2.0, -3.0), "vel": (0.1, -0.2, 0.3), "yaw": 0.5,
         "armed": True, "mode": "OFFBOARD", "phase": "formation", "failsafe": None}
    d.update(kw)
    return VehicleState(**d)


def collect(sub, n: int, timeout: float = 5.0) -> list:
    out: list = []
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        out += sub.wait(0.1)
    return out


def wait_for(pred, timeout: float = 10.0, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ----------------------------------------------------------------------------------------
# In-process bus
# ----------------------------------------------------------------------------------------


def test_inproc_delivers_in_publish_order_to_every_subscriber_zero_copy():
    bus = InProcessBus()
    seen_cb: list = []
    a = bus.subscribe()
    bus.subscribe(callback=seen_cb.append)
    b = bus.subscribe({Kind.FRAME, Kind.COMMAND})
    msgs = [frame(0), state(t=0.01), FleetCommand("hold_all", 0.02, 0, "op"), frame(1),
            FleetHeartbeat(0.03, 0, "op", 0.2), state("uav2", t=0.04), frame(2)]
    for m in msgs:
        assert bus.publish(m) is True
    got = a.poll()
    assert got == msgs and all(x is y for x, y in zip(got, msgs))  # the very objects
    assert seen_cb == msgs
    assert b.poll() == [m for m in msgs if isinstance(m, (MocapFrame, FleetCommand))]
    assert a.poll() == []
    # a second identical run gives the identical sequence
    bus2 = InProcessBus()
    c = bus2.subscribe()
    for m in msgs:
        bus2.publish(m)
    assert c.poll() == got


def test_inproc_callback_publishing_keeps_one_global_order():
    bus = InProcessBus()
    order_a: list = []
    order_b: list = []

    def relay(msg):
        order_a.append(msg)
        if isinstance(msg, MocapFrame) and msg.seq == 0:
            bus.publish_state(state(t=0.5))  # published while frame 0 is being delivered

    bus.subscribe(callback=relay)
    bus.subscribe(callback=order_b.append)
    bus.publish_frame(frame(0))
    bus.publish_frame(frame(1))
    kinds_a = [type(m).__name__ for m in order_a]
    assert kinds_a == ["MocapFrame", "VehicleState", "MocapFrame"]
    assert order_b == order_a


def test_inproc_poll_returns_only_what_is_due_by_t():
    bus = InProcessBus()
    sub = bus.subscribe()
    late = MocapFrame(5, 1.00, {1: RigidBody(1, (0.0, 0.0, -1.0))}, t_received=1.03)  # 30 ms MOCAP latency
    bus.publish_frame(late)
    bus.publish_state(state(t=1.01))
    assert [type(m) for m in sub.poll(1.02)] == [VehicleState]
    assert sub.poll(1.025) == []
    assert sub.poll(1.03) == [late]


def test_inproc_refuses_bad_messages_without_raising():
    bus = InProcessBus()
    sub = bus.subscribe()
    assert bus.publish_state(state(pos=(1.0, math.nan, 0.0))) is False
    assert bus.publish_state(state(name="a/b")) is False
    assert bus.publish_state(state(sysid=300)) is False
    assert bus.publish_frame("not a frame") is False  # type: ignore[arg-type]
    assert bus.publish_frame(MocapFrame(1, math.inf)) is False
    assert bus.publish_heartbeat(FleetHeartbeat(math.nan, 0)) is False
    assert bus.publish(42) is False  # type: ignore[arg-type]
    assert sub.poll() == []
    refused = bus.stats().refused
    assert refused["nan"] == 3 and refused["bad_field"] == 2 and refused["wrong_type"] == 2
    # numpy scalars are fine
    assert bus.publish_state(state(t=np.float64(2.0), pos=tuple(np.array([1.0, 2.0, 3.0])), sysid=np.int64(3)))
    assert len(sub.poll()) == 1


def test_inproc_callback_errors_do_not_reach_the_publisher_or_other_subscribers():
    bus = InProcessBus()

    def bad(msg):
        raise RuntimeError("consumer bug")

    s_bad = bus.subscribe(callback=bad)
    good = bus.subscribe()
    for i in range(3):
        assert bus.publish_frame(frame(i))
    assert len(good.poll()) == 3 and s_bad.callback_errors == 3


def test_inproc_vehicle_filter_and_kind_names():
    bus = InProcessBus()
    sub = bus.subscribe(["state", "command"], vehicle="uav2")
    bus.publish_state(state("uav1"))
    bus.publish_state(state("uav2"))
    bus.publish_command(FleetCommand(CommandKind.LAND_ALL, 1.0, 0))
    got = sub.poll()
    assert [getattr(m, "name", None) for m in got] == ["uav2", None]
    with pytest.raises(ValueError, match="unknown message kind"):
        bus.subscribe("frames")


def test_inproc_inbox_is_bounded():
    bus = InProcessBus()
    sub = bus.subscribe(maxlen=10)
    for i in range(25):
        bus.publish_frame(frame(i))
    got = sub.poll()
    assert [f.seq for f in got] == list(range(15, 25)) and sub.overflow == 15


async def test_inproc_async_iteration():
    bus = InProcessBus()
    sub = bus.subscribe(Kind.FRAME)

    async def producer():
        for i in range(3):
            await asyncio.sleep(0.01)
            bus.publish_frame(frame(i))
        await asyncio.sleep(0.01)
        sub.close()

    task = asyncio.create_task(producer())
    got = [f.seq async for f in sub]
    await task
    assert got == [0, 1, 2]


# ----------------------------------------------------------------------------------------
# Codec, topics, URLs
# ----------------------------------------------------------------------------------------


def test_codec_round_trips_every_kind():
    f = MocapFrame(7, 12.5, {1: RigidBody(1, (1.23456, -2.0, -0.5), Q90),
                             2: RigidBody(2, (0.0, 0.0, 0.0), tracked=False),
                             3: RigidBody(3, (math.nan,) * 3, (math.nan,) * 4, tracked=False)})
    g = decode(Kind.FRAME, encode(f, 12.6), t_received=12.7)
    assert g.seq == 7 and g.t_capture == 12.5 and g.t_received == 12.7
    assert g.bodies[1].pos == pytest.approx((1.2346, -2.0, -0.5), abs=1e-9)
    assert g.bodies[1].quat == pytest.approx(Q90, abs=1e-6) and g.bodies[1].is_valid()
    assert g.bodies[2].tracked is False and g.bodies[2].pos == (0.0, 0.0, 0.0)
    assert g.bodies[3].tracked is False and g.body(3) is None
    s = state(failsafe="mocap lost")
    assert decode(Kind.STATE, encode(s, 1.0), vehicle="uav1") == s
    c = FleetCommand("land_all", 3.0, 4, "gcs", "geofence")
    assert decode(Kind.COMMAND, encode(c, 3.1)) == c
    h = FleetHeartbeat(5.0, 9, "gcs", 0.2)
    assert decode(Kind.HEARTBEAT, encode(h, 5.0)) == h


def test_frame_payload_is_small():
    f = MocapFrame(123456, 1718000000.123456, {i: RigidBody(i, (1.2345, -2.3456, -1.5), Q90) for i in range(1, 6)})
    n = len(encode(f, 1718000000.124))
    assert n < 450, n


@pytest.mark.parametrize("payload, reason", [
    (b"{not json", "malformed_json"),
    (b"\xff\xfe", "malformed_json"),
    (b"[1, 2]", "not_object"),
    (b'{"v": 2, "k": "frame", "seq": 1, "tc": 1.0, "b": []}', "bad_version"),
    (b'{"v": true, "k": "frame", "seq": 1, "tc": 1.0, "b": []}', "bad_version"),
    (b'{"v": 1, "k": "teleport", "seq": 1}', "unknown_kind"),
    (b'{"v": 1, "k": [], "seq": 1}', "unknown_kind"),
    (b'{"v": 1, "k": "state", "seq": 1}', "kind_mismatch"),
    (b'{"v": 1, "k": "frame", "seq": 1, "b": []}', "missing_field"),
    (b'{"v": 1, "k": "frame", "seq": 1, "tc": NaN, "b": []}', "nan"),
    (b'{"v": 1, "k": "frame", "seq": 1, "tc": 1e999, "b": []}', "nan"),
    (b'{"v": 1, "k": "frame", "seq": "1", "tc": 1.0, "b": []}', "bad_field"),
    (b'{"v": 1, "k": "frame", "seq": 1, "tc": 1.0, "b": [[1, 0.0, 0.0]]}', "bad_field"),
    (b'{"v": 1, "k": "frame", "seq": 1, "tc": 1.0, "b": [[1,0,0,0,1,0,0,0,1],[1,0,0,0,1,0,0,0,1]]}', "bad_field"),
    (b'{"v": 1, "k": "frame", "seq": 1, "tc": true, "b": []}', "bad_field"),
    (b"x" * 70000, "too_large"),
])
def test_decode_refuses_bad_frames(payload, reason):
    with pytest.raises(PayloadError) as e:
        decode(Kind.FRAME, payload)
    assert e.value.reason == reason


def test_decode_drops_a_nan_body_but_keeps_the_frame():
    dropped = []
    p = b'{"v":1,"k":"frame","seq":1,"tc":1.0,"b":[[1,1e999,0,0,1,0,0,0,1],[2,0,0,-1,1,0,0,0,1]]}'
    f = decode(Kind.FRAME, p, on_body_drop=lambda r, d: dropped.append(r))
    assert list(f.bodies) == [2] and dropped == ["nan"]


def test_decode_refuses_bad_states_and_commands():
    good = json.loads(encode(state(), 1.0))

    def bad(kind, **changes):
        d = dict(good if kind is Kind.STATE else json.loads(encode(FleetCommand("resume", 1.0, 0), 1.0)))
        for k, v in changes.items():
            if v is KeyError:
                d.pop(k)
            else:
                d[k] = v
        with pytest.raises(PayloadError) as e:
            decode(kind, json.dumps(d).encode(), vehicle="uav1" if kind is Kind.STATE else None)
        return e.value.reason

    assert bad(Kind.STATE, pos=[1, 2]) == "bad_field"
    assert bad(Kind.STATE, vel=KeyError) == "missing_field"
    assert bad(Kind.STATE, armed=1) == "bad_field"
    assert bad(Kind.STATE, name="uav9") == "name_mismatch"
    assert bad(Kind.STATE, yaw="north") == "bad_field"
    assert bad(Kind.STATE, sysid=999) == "bad_field"
    assert bad(Kind.COMMAND, cmd="self_destruct") == "unknown_command"
    assert bad(Kind.COMMAND, seq=-1) == "bad_field"


def test_topics_and_classification():
    t = Topics("lab")
    assert t.frame == "mavform/lab/mocap/frame"
    assert t.state("uav1") == "mavform/lab/vehicle/uav1/state"
    assert t.filter(Kind.STATE) == "mavform/lab/vehicle/+/state"
    assert t.command == "mavform/lab/fleet/command" and t.heartbeat == "mavform/lab/fleet/heartbeat"
    assert t.classify("mavform/lab/vehicle/uav1/state") == (Kind.STATE, "uav1")
    assert t.classify("mavform/other/mocap/frame") is None
    assert t.classify("mavform/lab/vehicle/a/b/state") is None
    with pytest.raises(ValueError, match="fleet name"):
        Topics("lab/+")


@pytest.mark.parametrize("url", ["", "http://x:1883", "mqtt://", "mqtt://host:99999", "mqtt://host:abc",
                                 "mqtt://host:1883/lab", "mqtt:/host"])
def test_bad_urls_are_one_line_errors(url):
    with pytest.raises(ValueError) as e:
        parse_mqtt_url(url)
    assert "\n" not in str(e.value) and "bad bus URL" in str(e.value)


def test_url_parsing_and_factory():
    u = parse_mqtt_url("mqtt://user:p%40ss@10.0.0.2")
    assert (u.host, u.port, u.username, u.password) == ("10.0.0.2", 1883, "user", "p@ss")
    assert isinstance(make_bus(None), InProcessBus) and isinstance(make_bus("inproc"), InProcessBus)
    with pytest.raises(ValueError, match="bad bus URL"):
        make_bus("udp://1.2.3.4:5")


# ----------------------------------------------------------------------------------------
# Dead-man timer and commander
# ----------------------------------------------------------------------------------------


def test_heartbeat_monitor():
    m = HeartbeatMonitor(timeout=1.0)
    assert not m.stale(100.0)  # never heard a commander, not armed
    m.feed(FleetHeartbeat(50.0, 0, "gcs", 0.2), t=10.0)  # issuer's clock differs: receive time counts
    assert not m.stale(10.9) and m.stale(11.01)
    assert "gcs" in m.reason(11.5) and m.reason(10.5) is None
    m.feed(FleetHeartbeat(51.0, 1, "gcs", 0.2, t_received=11.2))
    assert not m.stale(12.0)
    m2 = HeartbeatMonitor(0.5)
    m2.arm(3.0)
    assert m2.stale(3.6) and "since armed" in m2.reason(3.6)
    with pytest.raises(ValueError):
        HeartbeatMonitor(0)


def test_commander_beats_on_absolute_deadlines_and_numbers_commands():
    bus = InProcessBus()
    sub = bus.subscribe()
    cmdr = FleetCommander(bus, "gcs", period=0.2)
    beats = [t for t in np.arange(0.0, 1.001, 0.05) if cmdr.step(float(t)) is not None]
    assert beats == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    cmdr.land_all("operator", t=1.0)
    cmdr.resume(t=2.0)
    cmds = [m for m in sub.poll() if isinstance(m, FleetCommand)]
    assert [(c.command, c.seq, c.issuer) for c in cmds] == [(CommandKind.LAND_ALL, 0, "gcs"),
                                                          (CommandKind.RESUME, 1, "gcs")]
    with pytest.raises(ValueError, match="unknown fleet command"):
        FleetCommand("explode", 0.0, 0)


# ----------------------------------------------------------------------------------------
# MQTT against a real broker
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("impl", available_impls())
def test_mqtt_round_trip_every_kind_in_order(impl):
    with Broker(impl=impl) as b:
        with bus_pair(b.url, fleet="lab") as (pub, rx):
            sub = rx.subscribe()
            sent = []
            for i in range(50):
                sent.append(MocapFrame(i, 100.0 + 0.02 * i, {1: RigidBody(1, (0.5, -0.25, -1.5 - i * 0.01), Q90),
                                                             2: RigidBody(2, (1.0, 1.0, 0.0), tracked=False)}))
                if i % 10 == 0:
                    sent.append(state(t=100.0 + 0.02 * i + 0.001))
            sent.append(FleetCommand("land_all", 101.5, 3, "gcs", "test"))
            sent.append(FleetHeartbeat(101.6, 8, "gcs", 0.2))
            for m in sent:
                assert pub.publish(m)
            got = collect(sub, len(sent))
            frames_in = [m for m in got if isinstance(m, MocapFrame)]
            assert [f.seq for f in frames_in] == list(range(50))
            f0 = frames_in[7]
            assert f0.t_capture == pytest.approx(100.14, abs=1e-6) and math.isfinite(f0.t_received)
            assert f0.bodies[1].pos == pytest.approx((0.5, -0.25, -1.57), abs=1e-4)
            assert f0.bodies[1].quat == pytest.approx(Q90, abs=1e-6) and not f0.bodies[2].tracked
            states = [m for m in got if isinstance(m, VehicleState)]
            assert len(states) == 5 and states[0] == state(t=100.001, t_received=states[0].t_received)
            cmds = [m for m in got if isinstance(m, FleetCommand)]
            assert len(cmds) == 1 and (cmds[0].command, cmds[0].seq, cmds[0].reason) == ("land_all", 3, "test")
            hbs = [m for m in got if isinstance(m, FleetHeartbeat)]
            assert len(hbs) == 1 and hbs[0].period == 0.2 and hbs[0].issuer == "gcs"
            st = rx.stats()
            assert st.received == {"frame": 50, "state": 5, "command": 1, "heartbeat": 1} and not st.dropped
            assert math.isfinite(rx.last_rx) and rx.connected


def test_mqtt_two_subscribers_both_receive(broker):
    pub = MqttBus(broker.url)
    a = MqttBus(broker.url)
    b = MqttBus(broker.url)
    try:
        sa = a.subscribe(Kind.FRAME)
        sb = b.subscribe(Kind.FRAME)
        for i in range(20):
            pub.publish_frame(frame(i))
        ga = collect(sa, 20)
        gb = collect(sb, 20)
        assert [f.seq for f in ga] == [f.seq for f in gb] == list(range(20))
    finally:
        for x in (pub, a, b):
            x.close()


def test_mqtt_fleets_are_separate(broker):
    a = MqttBus(broker.url, fleet="red")
    b = MqttBus(broker.url, fleet="blue")
    try:
        sb = b.subscribe()
        a.publish_frame(frame(0))
        b.publish_frame(frame(1))
        got = collect(sb, 1, timeout=2.0)
        time.sleep(0.2)
        got += sb.poll()
        assert [f.seq for f in got] == [1]
    finally:
        a.close()
        b.close()


async def _raw_publish(url: str, items: list[tuple[str, bytes, bool]]) -> None:
    import aiomqtt

    u = parse_mqtt_url(url)
    async with aiomqtt.Client(u.host, u.port) as c:
        for topic, payload, retain in items:
            await c.publish(topic, payload, qos=1, retain=retain)


def test_mqtt_malformed_payloads_are_dropped_and_counted(broker):
    rx = MqttBus(broker.url, fleet="lab")
    try:
        seen = []
        sub = rx.subscribe()
        rx.subscribe(Kind.STATE, callback=seen.append)
        t = Topics("lab")
        good_state = encode(state(), 1.0)
        cmd = encode(FleetCommand("hold_all", 2.0, 5, "gcs"), 2.0)
        items = [
            (t.frame, b"{oops", False),
            (t.frame, b'{"v":1,"k":"frame","seq":1,"tc":NaN,"b":[]}', False),
            (t.frame, b'{"v":9,"k":"frame","seq":1,"tc":1.0,"b":[]}', False),
            (t.frame, b'{"v":1,"k":"warp","seq":1}', False),
            (t.state("uav1"), b'{"v":1,"k":"state","name":"uav1"}', False),
            (t.state("uav2"), good_state, False),  # name differs from the topic
            (t.command, b'{"v":1,"k":"command","cmd":"explode","seq":1,"t":1.0}', False),
            (t.command, cmd, False),
            (t.command, cmd, False),  # duplicate (QoS 1 redelivery)
            (t.heartbeat, b"", False),
            (t.frame, b'{"v":1,"k":"frame","seq":3,"tc":1.0,"b":[[1,1e999,0,0,1,0,0,0,1],[2,0,0,-1,1,0,0,0,1]]}', False),
            (t.state("uav1"), good_state, False),
        ]
        asyncio.run(_raw_publish(broker.url, items))
        got = collect(sub, 3)
        assert [type(m).__name__ for m in got] == ["FleetCommand", "MocapFrame", "VehicleState"]
        assert list(got[1].bodies) == [2]
        assert len(seen) == 1 and seen[0].name == "uav1"
        d = rx.stats().dropped
        assert d == {"malformed_json": 2, "nan": 2, "bad_version": 1, "unknown_kind": 1, "missing_field": 1,
                     "name_mismatch": 1, "unknown_command": 1, "duplicate": 1}, d
        assert rx.connected
    finally:
        rx.close()


def test_mqtt_retained_messages_are_dropped(broker):
    t = Topics("default")
    land = encode(FleetCommand("land_all", 1.0, 0, "old"), 1.0)
    asyncio.run(_raw_publish(broker.url, [(t.command, land, True)]))
    rx = MqttBus(broker.url)
    try:
        sub = rx.subscribe(Kind.COMMAND)
        assert wait_for(lambda: rx.stats().dropped.get("retained") == 1, 3.0)
        assert sub.poll() == []
    finally:
        rx.close()
        asyncio.run(_raw_publish(broker.url, [(t.command, b"", True)]))  # clear it


def test_mqtt_unreachable_broker_is_a_clear_error():
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(BusConnectionError) as e:
        MqttBus(f"mqtt://127.0.0.1:{port}", connect_timeout=0.5)
    assert time.monotonic() - t0 < 3.0
    msg = str(e.value)
    assert f"127.0.0.1:{port}" in msg and "\n" not in msg
    # without a timeout it starts disconnected and does not raise
    bus = MqttBus(f"mqtt://127.0.0.1:{port}", connect_timeout=None)
    try:
        assert not bus.connected and bus.publish_frame(frame(0))  # accepted, dropped as offline
        assert wait_for(lambda: bus.stats().offline.get("frame") == 1, 2.0)
        assert bus.status().error
    finally:
        bus.close()


def test_mqtt_broker_killed_then_back_on_the_same_port():
    with Broker() as b:
        # the publisher retries after ~3 s, the subscriber within 0.2 s: the subscriber is
        # back first, so the command queued while offline must reach it
        pub = MqttBus(b.url, backoff=(3.0, 3.0))
        rx = MqttBus(b.url, backoff=(0.05, 0.2))
        try:
            sub = rx.subscribe()
            pub.publish_frame(frame(0))
            assert [f.seq for f in collect(sub, 1)] == [0]
            t_last = rx.last_rx
            b.kill()
            assert wait_for(lambda: not rx.connected and not pub.connected, 5.0)
            st = rx.status()
            assert not st.connected and st.last_rx == t_last and math.isfinite(st.since) and st.error
            assert pub.publish_frame(frame(1))  # accepted, dropped: offline
            assert pub.publish_command(FleetCommand("land_all", 5.0, 1, "gcs"))  # kept for command_ttl
            b.start()
            assert wait_for(lambda: rx.connected, 5.0)
            assert wait_for(lambda: pub.connected, 10.0)
            assert rx.status().reconnects == 1 and pub.status().reconnects == 1
            pub.publish_frame(frame(2))
            got = collect(sub, 2)
            assert sorted(type(m).__name__ for m in got) == ["FleetCommand", "MocapFrame"]
            assert [m.seq for m in got if isinstance(m, MocapFrame)] == [2]
            assert pub.stats().offline == {"frame": 1, "command": 1}
            assert rx.last_rx > t_last
        finally:
            pub.close()
            rx.close()


def test_standing_order_in_heartbeats_and_the_tracker():
    bus = InProcessBus()
    sub = bus.subscribe()
    cmdr = FleetCommander(bus, "gcs", period=0.2)
    cmdr.step(0.0)
    cmdr.land_all("operator", t=0.1)
    cmdr.step(0.2)
    cmdr.step(0.4)
    msgs = sub.poll()
    hb0, cmd, hb1, hb2 = msgs
    assert hb0.last_command is None and hb1.last_command is CommandKind.LAND_ALL and hb1.last_seq == 0
    assert decode(Kind.HEARTBEAT, encode(hb1, 0.2)) == hb1
    # a station that heard everything acts once
    tr = CommandTracker()
    acted = [c for c in (tr.feed(m) for m in msgs) if c is not None]
    assert [(c.command, c.seq) for c in acted] == [(CommandKind.LAND_ALL, 0)]
    # a station that missed the command learns it from the next heartbeat, once
    tr2 = CommandTracker()
    acted2 = [c for c in (tr2.feed(m) for m in (hb0, hb1, hb2)) if c is not None]
    assert [(c.command, c.seq, c.t) for c in acted2] == [(CommandKind.LAND_ALL, 0, 0.1)]
    assert tr2.current.command is CommandKind.LAND_ALL
    # duplicates and older commands are ignored; a restarted issuer (seq from 0, later t) is not
    assert tr.feed(cmd) is None
    assert tr.feed(FleetCommand("resume", 0.05, 0, "gcs")) is None
    assert tr.feed(FleetCommand("resume", 9.0, 0, "gcs")).command is CommandKind.RESUME


def test_mqtt_close_flushes_a_last_command(broker):
    rx = MqttBus(broker.url)
    try:
        sub = rx.subscribe(Kind.COMMAND)
        pub = MqttBus(broker.url)
        FleetCommander(pub, "gcs").land_all("operator")
        pub.close()  # at once: the QoS 1 command must still go out
        got = collect(sub, 1)
        assert len(got) == 1 and got[0].command is CommandKind.LAND_ALL
    finally:
        rx.close()


def test_mqtt_subscribe_after_connect_and_vehicle_filter(broker):
    with bus_pair(broker.url) as (pub, rx):
        sub = rx.subscribe(Kind.STATE, vehicle="leader")
        pub.publish_state(state("follower"))
        pub.publish_state(state("leader", t=2.0))
        got = collect(sub, 1)
        time.sleep(0.1)
        got += sub.poll()
        assert [s.name for s in got] == ["leader"]


async def test_mqtt_async_face(broker):
    with bus_pair(broker.url) as (pub, rx):
        sub = rx.subscribe(Kind.HEARTBEAT)
        cmdr = FleetCommander(pub, "gcs", period=0.01)
        for _ in range(3):
            cmdr.step()
            await asyncio.sleep(0.015)
        seqs = []
        async with asyncio.timeout(5):
            async for hb in sub:
                seqs.append(hb.seq)
                if len(seqs) == 3:
                    break
        assert seqs == [0, 1, 2]


def test_mqtt_publish_cost_and_latency(broker):
    """50 Hz, 5 bodies: the caller's cost per publish_frame, and loopback latency."""
    with bus_pair(broker.url) as (pub, rx):
        sub = rx.subscribe(Kind.FRAME)
        bodies = {i: RigidBody(i, (1.0 + i, 2.0, -1.0), Q90) for i in range(1, 6)}
        costs = []
        t_next = time.perf_counter()
        for k in range(100):
            t_next += 0.01
            while time.perf_counter() < t_next:
                time.sleep(0.0005)
            f = MocapFrame(k, time.time(), bodies)
            t0 = time.perf_counter()
            assert pub.publish_frame(f)
            costs.append(time.perf_counter() - t0)
        got = collect(sub, 100)
        assert [f.seq for f in got] == list(range(100))
        lat = sorted(f.t_received - f.t_capture for f in got)
        cost_us = statistics.median(costs) * 1e6
        print(f"\npublish_frame cost: median {cost_us:.0f} us, mean {statistics.mean(costs) * 1e6:.0f} us; "
              f"latency p50 {lat[50] * 1e3:.2f} ms, p99 {lat[98] * 1e3:.2f} ms")
        assert cost_us < 500 and statistics.mean(costs) < 1e-3
        assert lat[50] < 0.02


def test_all_kinds_constant():
    assert ALL_KINDS == {Kind.FRAME, Kind.STATE, Kind.COMMAND, Kind.HEARTBEAT}
