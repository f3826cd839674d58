"""MAVLink 2 signing: with a key, the vehicle takes commands and setpoints only from a
client that signs with the same key, and says so when it refuses one.

In-process against :class:`sitl.world.World` (pymavlink encoders as the clients, the
world's outbox parsed by pymavlink), then over real UDP against ``mavform sitl
--signing-key`` with pymavlink ``mavutil`` clients, and the co-simulation flying a
whole formation signed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from mavform import link as ml
from mavform.testing.sitl import sitl
from sitl.world import World, WorldConfig

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
NAN = math.nan
REFUSED_UNSIGNED = "Signing: unsigned msg"
REFUSED_BAD = "Signing: bad signature"


class Client:
    """A pymavlink client (its own sysid) talking to vehicle 0 of a world."""

    def __init__(self, world, key=None, sysid=245, link_id=0):
        self.w = world
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        if key is not None:
            ml.setup_signing(self.enc, key, link_id=link_id)

    def send(self, msg):
        self.w.deliver(0, "api", msg.pack(self.enc), ("127.0.0.1", 14540))
        return msg

    def command(self, cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        return self.send(M.MAVLink_command_long_message(1, 1, cmd, 0, *p))


class Rig:
    def __init__(self, key=KEY):
        self.w = World(WorldConfig(n=1))
        self.ap = self.w.autopilots[0]
        if key is not None:
            self.ap.enable_signing(key)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            ml.setup_signing(self.rx, key, sign_outgoing=False)
        self.msgs = []
        self.raw = []

    def run(self, s):
        for _ in range(round(s / self.w.dt)):
            self.w.step()
        for i, link, data in self.w.take_outbox():
            if link == "api":
                self.raw.append(data)
                for m in self.rx.parse_buffer(data) or []:
                    self.msgs.append(m)

    def acks(self, cmd):
        return [m for m in self.msgs if m.get_type() == "COMMAND_ACK" and m.command == cmd]

    def texts(self):
        return [m.text for m in self.msgs if m.get_type() == "STATUSTEXT"]


def test_signed_command_accepted_and_telemetry_signed():
    r = Rig()
    r.run(0.5)
    good = Client(r.w, KEY)
    good.command(400, 1)              # arm
    r.run(0.05)
    assert [a.result for a in r.acks(400)] == [0]
    assert r.w.vehicles[0].armed
    # Everything the vehicle sends is signed with the key: the parser with the key
    # accepted it (no BAD_DATA) and every frame carries the signed flag.
    assert not [m for m in r.msgs if m.get_type() == "BAD_DATA"]
    assert r.raw and all(d[2] & 1 for d in r.raw)
    assert r.rx.signing.goodsig_count > 10 and r.rx.signing.badsig_count == 0
    assert r.ap.signing_refused == 0


@pytest.mark.parametrize("key, words", [(None, REFUSED_UNSIGNED), (OTHER, REFUSED_BAD)])
def test_unsigned_or_wrong_key_refused_and_said_once_a_second(key, words):
    r = Rig()
    r.run(0.5)
    bad = Client(r.w, key, sysid=246)
    for _ in range(20):              # a burst within one second: one STATUSTEXT
        bad.command(400, 1)
        r.run(0.02)
    assert r.acks(400) == [] and not r.w.vehicles[0].armed
    said = [t for t in r.texts() if words in t]
    assert len(said) == 1, r.texts()
    assert "msg 76 from 246" in said[0] and len(said[0]) <= 50
    assert r.ap.signing_refused == 20 and r.ap.stats()["signing_refused"] == 20
    r.run(1.0)
    bad.command(400, 1)
    r.run(0.02)
    assert len([t for t in r.texts() if words in t]) == 2      # again after a second


def test_unsigned_setpoints_are_no_proof_of_life_and_vision_is_not_fused():
    r = Rig()
    r.run(0.5)
    v = r.w.vehicles[0]
    bad = Client(r.w, None)
    t_before = v._sp_t
    for _ in range(25):
        bad.send(M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, 0.5, -1.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0))
        r.run(0.02)
    assert v._sp_t == t_before                 # the setpoints never reached it
    bad.command(176, 1, 6, 0)                         # OFFBOARD: refused for the signature
    r.run(0.05)
    assert r.acks(176) == [] and v.nav != "OFFBOARD"
    good = Client(r.w, KEY)
    for _ in range(25):
        good.send(M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, 0.5, -1.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0))
        r.run(0.02)
    assert v._sp_t > t_before
    good.command(176, 1, 6, 0)
    r.run(0.05)
    assert [a.result for a in r.acks(176)] == [0] and v.nav == "OFFBOARD"


def test_replay_refused_and_forged_timestamp_does_not_lock_out_the_key_holder():
    r = Rig()
    r.run(0.5)
    good = Client(r.w, KEY)
    frame = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(good.enc)
    r.w.deliver(0, "api", frame, None)
    r.run(0.05)
    assert len(r.acks(400)) == 1
    r.w.deliver(0, "api", frame, None)                # the same signed bytes again
    r.run(0.05)
    assert len(r.acks(400)) == 1 and any(REFUSED_BAD in t for t in r.texts())
    # An attacker with the wrong key, our ids and link id, and a time stamp far ahead:
    forger = Client(r.w, OTHER, sysid=245, link_id=0)
    forger.enc.signing.timestamp = good.enc.signing.timestamp + 10**9
    forger.command(400, 0)                            # disarm
    r.run(0.05)
    assert r.w.vehicles[0].armed
    good.command(400, 1)                              # the key holder still gets through
    r.run(0.05)
    assert len(r.acks(400)) == 2


def test_signing_off_accepts_everything_as_before():
    r = Rig(key=None)
    r.run(0.5)
    Client(r.w, None).command(400, 1)
    Client(r.w, OTHER, sysid=246).command(400, 0)     # signed frames: signature not checked
    r.run(0.05)
    assert [a.result for a in r.acks(400)] == [0, 0]


def test_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert ml.load_signing_key(raw) == KEY
    hx = tmp_path / "hex.key"
    hx.write_text(KEY.hex() + "\n")
    assert ml.load_signing_key(hx) == KEY
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    with pytest.raises(ValueError, match="32 raw bytes or 64 hex digits") as e:
        ml.load_signing_key(short)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="cannot read"):
        ml.load_signing_key(tmp_path / "missing.key")
    new = tmp_path / "new.key"
    r = subprocess.run([sys.executable, "-m", "mavform.link", "--new-key", str(new)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert len(ml.load_signing_key(new)) == 32 and (os.stat(new).st_mode & 0o077) == 0


def test_cosim_formation_flies_signed(tmp_path):
    from mavform.sim.demo import DemoOptions, run_demo

    key = tmp_path / "k"
    key.write_bytes(KEY)
    s = run_demo(DemoOptions(plan="hover", out=str(tmp_path / "out"), plots=False, duration=12.0,
                             signing_key=str(key)))
    assert s["collisions"] == 0 and s["station_errors"] == {}
    assert set(s["stations"].values()) <= {"mission", "done", "landing"}
    assert s["min_separation_m"] >= 0.6


# --------------------------------------------------------------- real UDP, mavutil
def _client(port, key=None, sysid=245):
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                   source_component=190)
    if key is not None:
        ml.setup_signing(c, key)
    return c


def _wait(c, typ, pred=lambda m: True, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.recv_match(type=typ, blocking=True, timeout=0.2)
        if m is not None and pred(m):
            return m
    return None


@pytest.mark.timeout(120)
@pytest.mark.realtime
def test_sitl_signing_key_over_udp(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_bytes(KEY)
    with sitl(1, speed=2.0, extra=["--signing-key", str(keyfile), "--no-gcs"]) as s:
        bad = _client(s["api"])           # unsigned: hears the vehicle (signatures unchecked)
        assert _wait(bad, "HEARTBEAT") is not None
        for _ in range(3):
            bad.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        text = _wait(bad, "STATUSTEXT", lambda m: REFUSED_UNSIGNED in m.text)
        assert text is not None
        assert _wait(bad, "COMMAND_ACK", timeout=1.0) is None
        bad.close()
        good = _client(s["api"], KEY)
        hb = _wait(good, "HEARTBEAT")
        assert hb is not None and hb._signed          # the vehicle signs what it sends
        ack = None
        for _ in range(20):                           # wait for a position, then arm
            good.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = _wait(good, "COMMAND_ACK", lambda m: m.command == 400, timeout=0.5)
            if ack is not None and ack.result == 0:
                break
        assert ack is not None and ack.result == 0
        good.close()
    d = json.loads(s["stdout"])
    assert d["signing_refused"][0] >= 3


def test_sitl_bad_key_file_one_line(tmp_path):
    from test_sitl_faults import assert_one_line_error, run_cli

    bad = tmp_path / "bad"
    bad.write_bytes(b"123")
    assert_one_line_error(run_cli("--signing-key", str(bad)), "--signing-key", "32 raw bytes")


# ------------------------------------------------ the signing relay (mavform.signproxy)
class _Udp:
    """A loopback UDP endpoint with a pymavlink codec (a fake vehicle or client)."""

    def __init__(self, sysid, compid, key=None, port=0):
        import socket

        self.s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.s.bind(("127.0.0.1", port))
        self.s.settimeout(2.0)
        self.addr = self.s.getsockname()
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            ml.setup_signing(self.enc, key)
            ml.setup_signing(self.rx, key, sign_outgoing=False)

    def send(self, msg, to, v1=False):
        data = msg.pack(self.enc, force_mavlink1=v1)
        self.enc.seq = (self.enc.seq + 1) % 256
        self.s.sendto(data, to)
        return data

    def recv(self, timeout=2.0):
        """(raw datagram, [messages]) or (None, [])."""
        self.s.settimeout(timeout)
        try:
            data, _ = self.s.recvfrom(65535)
        except TimeoutError:
            return None, []
        return data, self.rx.parse_buffer(data) or []

    def close(self):
        self.s.close()


@pytest.fixture
def relay_rig():
    from mavform.signproxy import SigningRelay, free_udp_port

    vport = free_udp_port()
    client = _Udp(245, 190)
    lines = []
    relay = SigningRelay(f"udpin://127.0.0.1:{vport}", KEY,
                         f"udpout://127.0.0.1:{client.addr[1]}", log=lines.append).start()
    vehicle = _Udp(1, 1, KEY)
    yield relay, vehicle, client, ("127.0.0.1", vport), relay._csock.getsockname(), lines
    relay.close()
    vehicle.close()
    client.close()


def test_relay_verifies_and_strips_the_vehicles_frames(relay_rig):
    relay, vehicle, client, vaddr, _, lines = relay_rig
    assert relay.client_url == f"udpin://127.0.0.1:{client.addr[1]}"
    hb = M.MAVLink_heartbeat_message(2, 12, 1 | 128, 393216, 4, 3)
    vehicle.enc.seq = 42
    signed = vehicle.send(hb, vaddr)
    data, msgs = client.recv()
    assert data is not None and not data[2] & 1            # passed on unsigned
    (m,) = msgs
    assert (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (
        "HEARTBEAT", 1, 1, 42)
    assert (m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status) == (
        2, 12, 129, 393216, 4)
    # Unsigned, another key, a replay: refused, counted, said; RADIO_STATUS passes unsigned.
    plain = _Udp(1, 1)
    other = _Udp(1, 1, OTHER)
    plain.send(hb, vaddr)
    other.send(hb, vaddr)
    vehicle.s.sendto(signed, vaddr)                         # the same signed bytes again
    plain.send(M.MAVLink_radio_status_message(200, 190, 100, 90, 80, 0, 0), vaddr)
    data, msgs = client.recv()
    assert [x.get_type() for x in msgs] == ["RADIO_STATUS"]
    assert client.recv(0.3) == (None, [])
    c = relay.counts
    assert c["refused_unsigned"] == 1 and c["refused_bad_signature"] == 2
    assert c["from_vehicle"] == 2
    assert any("unsigned" in ln for ln in lines) and any("bad signature" in ln for ln in lines)
    assert all("\n" not in ln for ln in lines)
    # A forged frame with a future time stamp does not lock out the vehicle.
    other.enc.signing.link_id = vehicle.enc.signing.link_id
    other.enc.signing.timestamp = vehicle.enc.signing.timestamp + 10**9
    other.send(hb, vaddr)
    vehicle.send(hb, vaddr)
    data, msgs = client.recv()
    assert [x.get_type() for x in msgs] == ["HEARTBEAT"]
    plain.close()
    other.close()


def test_relay_signs_the_clients_frames_keeping_ids_and_content(relay_rig):
    relay, vehicle, client, vaddr, raddr, _ = relay_rig
    vehicle.send(M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3), vaddr)   # the relay learns us
    assert client.recv()[0] is not None
    cmd = M.MAVLink_command_long_message(1, 1, 400, 0, 1.0, 21196.0, NAN, NAN, NAN, NAN, NAN)
    client.enc.seq = 17
    client.send(cmd, raddr)
    sp = M.MAVLink_set_position_target_local_ned_message(
        123, 1, 1, M.MAV_FRAME_LOCAL_NED, 2552, 0.5, -1.0, -1.0, 0, 0, 0, 0, 0, 0, 0.3, 0)
    client.send(sp, raddr, v1=True)                        # MAVLink 1: sent on as MAVLink 2
    got = []
    while len(got) < 2:
        data, msgs = vehicle.recv()
        assert data is not None, "nothing reached the vehicle"
        assert data[0] == 0xFD and data[2] & 1             # MAVLink 2, signed
        got += msgs
    assert vehicle.rx.signing.goodsig_count == 2 and vehicle.rx.signing.badsig_count == 0
    a, b = got
    assert (a.get_type(), a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
        "COMMAND_LONG", 245, 190, 17)
    assert (a.command, a.param1, a.param2) == (400, 1.0, 21196.0) and math.isnan(a.param3)
    assert (b.get_type(), b.get_srcSystem(), b.get_srcComponent(), b.get_seq()) == (
        "SET_POSITION_TARGET_LOCAL_NED", 245, 190, 18)
    assert (b.time_boot_ms, b.type_mask, b.x, b.y, b.z, b.yaw) == (
        123, 2552, 0.5, -1.0, -1.0, pytest.approx(0.3))
    assert relay.counts["to_vehicle"] == 2


def test_relay_latency_and_rate(relay_rig):
    """50 Hz vision + 50 Hz setpoints + telemetry pass with sub-millisecond delay."""
    relay, vehicle, client, vaddr, raddr, _ = relay_rig
    hb = M.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3)
    vehicle.send(hb, vaddr)
    assert client.recv()[0] is not None
    up, down = [], []
    for k in range(200):
        t0 = time.perf_counter()
        vehicle.send(M.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0, 0, 0), vaddr)
        assert client.recv()[0] is not None
        down.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        client.send(M.MAVLink_vision_position_estimate_message(
            k, 1.0, 2.0, 3.0, 0.0, 0.0, 0.1, [1e-6] * 21, 0), raddr)
        assert vehicle.recv()[0] is not None
        up.append(time.perf_counter() - t0)
    up.sort()
    down.sort()
    print(f"relay one-way incl. test sockets: median down {down[100] * 1e3:.3f} ms, "
          f"up {up[100] * 1e3:.3f} ms, p95 {down[190] * 1e3:.3f} / {up[190] * 1e3:.3f} ms")
    assert down[100] < 0.002 and up[100] < 0.002
    assert relay.counts["refused_unsigned"] == 0


def test_signproxy_cli_help_and_bad_key(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mavform.signproxy", "--help"],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0 and "--signing-key" in r.stdout and "--vehicle" in r.stdout
    bad = tmp_path / "bad"
    bad.write_bytes(b"123")
    r = subprocess.run([sys.executable, "-m", "mavform.signproxy", "--signing-key", str(bad)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "32 raw bytes" in r.stderr
    good = tmp_path / "good"
    good.write_bytes(KEY)
    r = subprocess.run([sys.executable, "-m", "mavform.signproxy", "--signing-key", str(good),
                        "--client", "udpin://0.0.0.0:14599"], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 2 and "only a 127.0.0.1 address" in r.stderr


@pytest.mark.parametrize("key, reaches", [(KEY, True), (None, False), (OTHER, False)])
def test_actuator_setpoints_only_when_signed(key, reaches):
    """SET_ACTUATOR_CONTROL_TARGET (the companion's motor output) reaches the vehicle
    only signed with its key."""
    r = Rig()
    r.run(0.2)
    c = Client(r.w, key)
    c.send(M.MAVLink_set_actuator_control_target_message(
        1000, 0, 1, 1, [0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]))
    r.run(0.01)
    v = r.w.vehicles[0]
    assert bool(v.fleet.cmd["has_act"][v.row]) is reaches
    assert r.ap.signing_refused == (0 if reaches else 1)


def test_a_mavlink1_frame_is_refused_as_unsigned_naming_its_message_and_sender():
    """MAVLink 1 has no signature: with signing on it is refused, and the text names the
    v1 header's message id and sender (not bytes read at MAVLink 2's offsets)."""
    from pymavlink.dialects.v10 import common as M1

    r = Rig()
    r.run(0.5)
    enc = M1.MAVLink(None, srcSystem=247, srcComponent=190)
    r.w.deliver(0, "api", M1.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                .pack(enc), ("127.0.0.1", 14540))
    r.run(0.1)
    assert not r.w.vehicles[0].armed and r.ap.signing_refused == 1
    said = [t for t in r.texts() if REFUSED_UNSIGNED in t]
    assert said == ["Signing: unsigned msg 76 from 247 refused"], r.texts()
