"""Protocol tests of sitl.autopilot.Autopilot against a small in-test vehicle.

Everything goes over the wire: the test client encodes with its own pymavlink
MAVLink object (sysid 245 / compid 190, like MAVSDK) and decodes what ``poll``
returns with another pymavlink parser.
"""

from __future__ import annotations

import math
import random
import struct
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.api import (
    NAN,
    ActuatorSetpoint,
    LandedState,
    PositionSetpoint,
    RateSetpoint,
    Result,
    VehicleStatus,
    VisionMeasurement,
)
from sitl.autopilot import (
    FLIGHT_SW_VERSION,
    NORMAL_RATES,
    ONBOARD_RATES,
    PX4_CAPABILITIES,
    Autopilot,
    custom_mode,
)
from sitl.params import ParamStore, decode_value, encode_value

GCS_SYS, GCS_COMP = 245, 190
SYSID = 1


# --------------------------------------------------------------------- test doubles


class FakeVehicle:
    """VehicleAPI with simple state; records calls and checks their arguments."""

    def __init__(self, sysid: int = SYSID):
        self.sysid = sysid
        self.params = ParamStore({"MAV_SYS_ID": sysid})
        self.st = VehicleStatus(pos_valid=True)
        self.calls: list[tuple] = []
        self.results: dict[str, tuple[Result, str]] = {}
        self.events: list[tuple[int, str]] = []
        self.violations: list[str] = []

    # helpers
    def _res(self, name):
        return self.results.get(name, (Result.ACCEPTED, ""))

    def _bad(self, what):
        self.violations.append(what)

    def status(self) -> VehicleStatus:
        return self.st

    def arm(self, t, force=False):
        return self._set_armed("arm", t, force, True)

    def disarm(self, t, force=False):
        return self._set_armed("disarm", t, force, False)

    def _set_armed(self, what, t, force, armed):
        if not isinstance(force, bool):
            self._bad(f"{what} force {force!r}")
        self.calls.append((what, t, force))
        r = self._res(what)
        if r[0] == Result.ACCEPTED:
            self.st.armed = armed
        return r

    def takeoff(self, t, altitude=None):
        if altitude is not None and not (math.isfinite(altitude) and 0 < altitude <= 1000):
            self._bad(f"takeoff altitude {altitude!r}")
        self.calls.append(("takeoff", t, altitude))
        return self._res("takeoff")

    def land(self, t):
        self.calls.append(("land", t))
        return self._res("land")

    def set_mode(self, t, main, sub):
        if not (
            isinstance(main, int) and isinstance(sub, int) and 1 <= main <= 10 and 0 <= sub <= 255
        ):
            self._bad(f"set_mode {main!r} {sub!r}")
        self.calls.append(("set_mode", t, main, sub))
        r = self._res("set_mode")
        if r[0] == Result.ACCEPTED:
            self.st.main_mode, self.st.sub_mode = main, sub
        return r

    def offboard_position(self, t, sp: PositionSetpoint):
        vals = (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yaw_rate)
        if any(math.isinf(v) for v in vals):
            self._bad(f"inf in setpoint {sp}")
        groups = [g for g in (sp.pos, sp.vel, sp.acc) if any(v == v for v in g)]
        if not groups:
            self._bad(f"all-NaN setpoint {sp}")
        if any(v == v and abs(v) > 1000 for v in sp.pos):
            self._bad(f"absurd position {sp}")
        if math.fsum(v * v for v in sp.vel if v == v) > 50.0**2 + 1e-6:
            self._bad(f"absurd velocity {sp}")
        if sp.yaw == sp.yaw and abs(sp.yaw) > math.pi + 1e-9:
            self._bad(f"unwrapped yaw {sp}")
        self.calls.append(("offboard_position", t, sp))

    def offboard_rates(self, t, sp: RateSetpoint):
        if not all(math.isfinite(v) for v in (*sp.rates, sp.thrust)) or not 0 <= sp.thrust <= 1:
            self._bad(f"rates {sp}")
        self.calls.append(("offboard_rates", t, sp))

    def offboard_actuators(self, t, sp: ActuatorSetpoint):
        if len(sp.motors) != 4 or not all(math.isfinite(v) and 0 <= v <= 1 for v in sp.motors):
            self._bad(f"actuators {sp}")
        self.calls.append(("offboard_actuators", t, sp))

    def vision(self, t, meas: VisionMeasurement):
        if not all(math.isfinite(v) for v in meas.pos) or not math.isfinite(meas.t_sample):
            self._bad(f"vision {meas}")
        if meas.t_sample > t + 1e-9:
            self._bad(f"vision from the future {meas}")
        if meas.quat is not None and (
            not all(math.isfinite(v) for v in meas.quat)
            or abs(math.fsum(v * v for v in meas.quat) - 1) > 1e-6
        ):
            self._bad(f"vision quat {meas}")
        if any(math.isinf(v) or (v == v and v < 0) for v in (*meas.pos_var, *meas.att_var)):
            self._bad(f"vision variances {meas}")
        self.calls.append(("vision", t, meas))

    def pop_events(self):
        ev, self.events = self.events, []
        return ev

    def called(self, name):
        return [c for c in self.calls if c[0] == name]


class Client:
    """A MAVSDK-like peer: its own encoder and parser."""

    def __init__(self, sysid: int = GCS_SYS, compid: int = GCS_COMP):
        self.enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = mavlink2.MAVLink(None, 0, 0)
        self.dec.robust_parsing = True

    def frame(self, msg, mavlink1: bool = False) -> bytes:
        b = msg.pack(self.enc, force_mavlink1=mavlink1)
        self.enc.seq = (self.enc.seq + 1) % 256
        return b

    def parse(self, out, link=None):
        msgs = []
        for lk, data in out:
            if link is None or lk == link:
                for m in self.dec.parse_buffer(data) or []:
                    assert m.get_type() != "BAD_DATA", m
                    msgs.append(m)
        return msgs


class Rig:
    def __init__(self, **kw):
        self.v = FakeVehicle()
        self.ap = Autopilot(self.v, **kw)
        self.c = Client()
        self.t = 0.0

    def send(self, msg, link="api", t=None, client=None):
        c = client or self.c
        self.ap.receive(self.t if t is None else t, link, c.frame(msg), sender=("127.0.0.1", 14540))

    def cmd(self, command, *params, link="api", target=(SYSID, 1), confirmation=0):
        p = list(params) + [NAN] * (7 - len(params))
        self.send(
            self.c.enc.command_long_encode(target[0], target[1], command, confirmation, *p),
            link=link,
        )

    def poll(self, link=None, t=None):
        return self.c.parse(self.ap.poll(self.t if t is None else t), link)

    def of(self, msgs, name):
        return [m for m in msgs if m.get_type() == name]

    def texts(self, msgs):
        """STATUSTEXT texts, MAVLink 2 chunks (same non-zero id) joined."""
        out, chunks = [], {}
        for m in self.of(msgs, "STATUSTEXT"):
            if m.id == 0:
                out.append(m.text)
            else:
                if m.id not in chunks:
                    chunks[m.id] = []
                    out.append(chunks[m.id])
                chunks[m.id].append(m.text)
        return ["".join(x) if isinstance(x, list) else x for x in out]

    def acks(self, link=None):
        return self.of(self.poll(link), "COMMAND_ACK")

    def run(self, seconds, dt=0.001, link=None):
        msgs = []
        n = round(seconds / dt)
        t0 = self.t
        for i in range(n):
            self.t = t0 + i * dt
            msgs += self.poll(link)
        self.t = t0 + n * dt
        return msgs


@pytest.fixture
def rig():
    r = Rig()
    r.poll()  # first heartbeats/streams out of the way
    return r


def q_yaw(yaw):
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


# --------------------------------------------------------------------- heartbeat

MODE_TABLE = [
    ("OFFBOARD", 6, 0, 393216),
    ("POSCTL", 3, 0, 196608),
    ("AUTO.TAKEOFF", 4, 2, 33816576),
    ("AUTO.LOITER", 4, 3, 50593792),
    ("AUTO.MISSION", 4, 4, 67371008),
    ("AUTO.RTL", 4, 5, 84148224),
    ("AUTO.LAND", 4, 6, 100925440),
    ("MANUAL", 1, 0, 65536),
    ("STABILIZED", 7, 0, 458752),
]


@pytest.mark.parametrize("name,main,sub,expected", MODE_TABLE)
@pytest.mark.parametrize("armed", [False, True])
def test_heartbeat_fields_and_custom_mode(name, main, sub, expected, armed):
    r = Rig()
    r.v.st.main_mode, r.v.st.sub_mode, r.v.st.armed = main, sub, armed
    r.v.st.system_status = 4 if armed else 3
    out = r.ap.poll(0.0)
    hbs = [
        (lk, m)
        for lk, b in out
        for m in r.c.dec.parse_buffer(b) or []
        if m.get_type() == "HEARTBEAT"
    ]
    assert {lk for lk, _ in hbs} == {"api", "gcs"}
    for lk, hb in hbs:
        assert hb.get_srcSystem() == SYSID and hb.get_srcComponent() == 1
        assert hb.type == 2 and hb.autopilot == 12
        assert hb.custom_mode == expected == custom_mode(main, sub)
        assert hb.base_mode & 1
        assert bool(hb.base_mode & 128) == armed
        assert hb.system_status == (4 if armed else 3)
        if main == 4:
            assert hb.base_mode & (4 | 8 | 16) == 4 | 8 | 16
        if main in (1, 3, 7):
            assert hb.base_mode & 64
    # MAVLink 2 on the wire
    assert all(b[0] == 0xFD for _, b in out)


def test_heartbeat_is_1hz_and_first_immediately():
    r = Rig()
    msgs = r.run(3.0)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(hb) == 2 * 3  # two links, t = 0, 1, 2


# --------------------------------------------------------------------- stream rates


def _counts(r: Rig, seconds: float):
    counts = {"api": Counter(), "gcs": Counter()}
    n = round(seconds / 0.001)
    t0 = r.t
    for i in range(n):
        out = r.ap.poll(t0 + i * 0.001)
        for lk, b in out:
            for m in r.c.dec.parse_buffer(b) or []:
                counts[lk][m.get_msgId()] += 1
    r.t = t0 + n * 0.001
    return counts


def _assert_rate(count, hz, seconds):
    expected = hz * seconds
    assert abs(count - expected) <= max(0.1 * expected, 1.0), (count, expected)


def test_default_stream_rates_per_link():
    r = Rig()
    r.v.st.target = PositionSetpoint(pos=(0.0, 0.0, -1.0))  # so POSITION_TARGET_LOCAL_NED has data
    counts = _counts(r, 10.0)
    for link, table in (("api", ONBOARD_RATES), ("gcs", NORMAL_RATES)):
        for mid, hz in table.items():
            _assert_rate(counts[link][mid], hz, 10.0)
        assert set(counts[link]) == set(table), (link, set(counts[link]) ^ set(table))
    # spot-check PX4's numbers
    assert ONBOARD_RATES[30] == 100 and ONBOARD_RATES[32] == 30 and ONBOARD_RATES[33] == 50
    assert NORMAL_RATES[30] == 50 and NORMAL_RATES[1] == 1 and NORMAL_RATES[242] == 0.5


def test_streams_need_position_and_home():
    r = Rig()
    r.v.st.pos_valid = False
    counts = _counts(r, 3.0)
    for lk in ("api", "gcs"):
        for mid in (32, 33, 242, 331):
            assert counts[lk][mid] == 0
        assert counts[lk][30] > 0  # attitude still flows


def test_set_message_interval_changes_rate_and_stops():
    r = Rig()
    r.cmd(511, 30, 100000, link="gcs")  # ATTITUDE 10 Hz on the GCS link
    counts = _counts(r, 5.0)
    _assert_rate(counts["gcs"][30], 10, 5.0)
    _assert_rate(counts["api"][30], 100, 5.0)  # other link untouched
    acks = [m for m in r.c.parse(r.ap.poll(r.t)) if m.get_type() == "COMMAND_ACK"]
    assert acks == []  # the ACK was delivered in the first poll already
    r.cmd(511, 30, -1, link="gcs")
    assert [(a.command, a.result) for a in r.acks("gcs")] == [(511, 0)]
    counts = _counts(r, 2.0)
    assert counts["gcs"][30] == 0
    r.cmd(511, 30, 0, link="gcs")  # back to default
    counts = _counts(r, 2.0)
    _assert_rate(counts["gcs"][30], 50, 2.0)
    # a stream that is off by default can be switched on (HIGHRES_IMU on the GCS link)
    r.cmd(511, 105, 200000, link="gcs")
    counts = _counts(r, 5.0)
    _assert_rate(counts["gcs"][105], 5, 5.0)


def test_set_message_interval_ack_and_failures(rig):
    rig.cmd(511, 245, 1e6)  # what MAVSDK's Action plugin sends
    a = rig.acks()
    assert [(x.command, x.result, x.target_system, x.target_component) for x in a] == [
        (511, 0, 245, 190)
    ]
    assert rig.ap.rate("api", 245) == pytest.approx(1.0)
    rig.cmd(511, 0, 1e6)  # HEARTBEAT cannot be changed
    assert [x.result for x in rig.acks()] == [Result.FAILED]
    rig.cmd(511, 30, 1e5, 1)  # param3 set: unsupported by PX4
    assert [x.result for x in rig.acks()] == [Result.FAILED]
    rig.cmd(510, 30)  # GET_MESSAGE_INTERVAL
    msgs = rig.poll()
    mi = rig.of(msgs, "MESSAGE_INTERVAL")
    assert mi and mi[0].message_id == 30 and mi[0].interval_us == 10000


# --------------------------------------------------------------------- commands


def test_arm_ack_targets_sender(rig):
    rig.cmd(400, 1)
    a = rig.acks()
    assert len(a) == 1
    ack = a[0]
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (400, 0, 245, 190)
    assert ack.get_srcSystem() == SYSID and ack.get_srcComponent() == 1
    assert rig.v.called("arm") == [("arm", rig.t, False)]


def test_arm_refused_gives_reason(rig):
    rig.v.results["arm"] = (Result.TEMPORARILY_REJECTED, "Arming denied: no position")
    rig.cmd(400, 1)
    msgs = rig.poll()
    assert [(a.command, a.result) for a in rig.of(msgs, "COMMAND_ACK")] == [(400, 1)]
    st = rig.of(msgs, "STATUSTEXT")
    assert len(st) == 2  # on both links
    assert st[0].text == "Arming denied: no position" and st[0].severity == 2
    assert rig.ap.refusals == 1


def test_force_arm_and_kill(rig):
    rig.cmd(400, 1, 21196)
    rig.t += 0.01
    rig.cmd(400, 0, 21196)
    assert [c[2] for c in rig.v.calls] == [True, True]
    assert [c[0] for c in rig.v.calls] == ["arm", "disarm"]
    rig.cmd(400, NAN)  # arm with unset param1: DENIED
    assert [a.result for a in rig.acks()][-1] == Result.DENIED


def test_target_rules(rig):
    rig.cmd(400, 1, target=(2, 1))  # another vehicle: no ACK
    rig.cmd(400, 1, target=(0, 0))  # broadcast: PX4 only accepts it for 520/519
    rig.cmd(400, 1, target=(1, 50))  # another component
    assert rig.acks() == [] and rig.v.calls == []
    rig.cmd(400, 1, target=(1, 0))  # component 0 is fine
    assert [a.result for a in rig.acks()] == [0]
    rig.cmd(520, 1, target=(0, 0))  # legacy capabilities request to everyone
    msgs = rig.poll()
    assert [(a.command, a.result) for a in rig.of(msgs, "COMMAND_ACK")] == [(520, 0)]
    assert len(rig.of(msgs, "AUTOPILOT_VERSION")) == 1


def test_commands_from_own_id_ignored(rig):
    own = Client(SYSID, 1)
    rig.send(own.enc.command_long_encode(1, 1, 400, 0, 1, NAN, NAN, NAN, NAN, NAN, NAN), client=own)
    assert rig.acks() == [] and rig.v.calls == []
    other_comp = Client(SYSID, 191)  # a companion on the vehicle is allowed
    rig.send(
        other_comp.enc.command_long_encode(1, 1, 400, 0, 1, NAN, NAN, NAN, NAN, NAN, NAN),
        client=other_comp,
    )
    a = rig.acks()
    assert [(x.result, x.target_system, x.target_component) for x in a] == [(0, SYSID, 191)]


def test_takeoff_nan_uses_mis_takeoff_alt_and_land(rig):
    rig.v.params.set("MIS_TAKEOFF_ALT", 3.5)
    rig.cmd(22)  # MAVSDK: every param NaN
    assert rig.v.called("takeoff") == [("takeoff", rig.t, 3.5)]
    rig.cmd(21)
    assert len(rig.v.called("land")) == 1
    assert [(a.command, a.result) for a in rig.acks()] == [(22, 0), (21, 0)]
    # param7 is AMSL in PX4: 490 m with home at 488 m AMSL is 2 m above home
    rig.t += 3
    rig.cmd(22, NAN, NAN, NAN, NAN, NAN, NAN, 490.0)
    assert rig.v.called("takeoff")[-1][2] == pytest.approx(2.0)
    rig.t += 3
    rig.cmd(22, NAN, NAN, NAN, NAN, NAN, NAN, 2.5)  # relative altitude by mistake
    msgs = rig.poll()
    assert rig.of(msgs, "COMMAND_ACK")[-1].result == Result.DENIED
    assert "AMSL" in rig.texts(msgs)[0]


def test_do_set_mode_forms(rig):
    rig.cmd(176, 1, 6, 0)  # OFFBOARD, as MAVSDK sends it
    rig.t += 3
    rig.cmd(176, 1 | 128, 4, 3)  # Hold while armed
    rig.t += 3
    rig.cmd(176, 4)  # base mode only: AUTO -> mission
    rig.t += 3
    rig.cmd(176, 64 | 8)  # base mode only: manual + guided -> POSCTL
    rig.t += 3
    rig.cmd(20)  # RTL
    assert [c[2:] for c in rig.v.called("set_mode")] == [(6, 0), (4, 3), (4, 4), (3, 0), (4, 5)]
    assert [a.result for a in rig.acks()] == [0] * 5
    rig.cmd(176, 1, 99, 0)
    assert [a.result for a in rig.acks()] == [Result.DENIED]


def test_set_mode_message(rig):
    rig.send(rig.c.enc.set_mode_encode(SYSID, 1, custom_mode(4, 6)))
    assert rig.v.called("set_mode")[-1][2:] == (4, 6)
    assert [(a.command, a.result) for a in rig.acks()] == [(176, 0)]


def test_command_int(rig):
    rig.send(rig.c.enc.command_int_encode(SYSID, 1, 0, 400, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    assert len(rig.v.called("arm")) == 1
    rig.send(
        rig.c.enc.command_int_encode(SYSID, 1, 0, 22, 0, 0, 0, 0, 0, 0, 0x7FF80000, 0x7FF80000, 0)
    )
    assert [a.result for a in rig.acks()] == [0, Result.DENIED]


def test_unsupported_and_requests(rig):
    rig.cmd(183, 1, 1500)  # DO_SET_SERVO
    rig.cmd(512, 435)  # AVAILABLE_MODES
    rig.cmd(512, 395)  # COMPONENT_INFORMATION
    rig.cmd(192, NAN, 1, NAN, NAN, 47.4, 8.5, 500)  # DO_REPOSITION: no vehicle hook
    assert [(a.command, a.result) for a in rig.acks()] == [(183, 3), (512, 3), (512, 3), (192, 3)]


def test_autopilot_version_and_home_requests():
    r = Rig()
    r.v.st.pos_valid = False
    r.poll()
    r.cmd(512, 148)
    msgs = r.poll()
    assert [(a.command, a.result) for a in r.of(msgs, "COMMAND_ACK")] == [(512, 0)]
    av = r.of(msgs, "AUTOPILOT_VERSION")[0]
    assert av.capabilities == PX4_CAPABILITIES == 58575
    assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert not av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_FTP
    assert av.flight_sw_version == FLIGHT_SW_VERSION == 0x010F00FF
    assert av.uid != 0
    r.cmd(512, 242)  # no home yet
    assert [a.result for a in r.acks()] == [Result.DENIED]
    r.v.st.pos_valid = True
    r.cmd(512, 242)
    msgs = r.poll()
    assert [a.result for a in r.of(msgs, "COMMAND_ACK")] == [0]
    home = r.of(msgs, "HOME_POSITION")[0]
    assert home.latitude == round(47.397742e7) and home.altitude == 488000


def test_duplicates_reacked_not_reexecuted(rig):
    msg = rig.c.enc.command_long_encode(SYSID, 1, 22, 0, *[NAN] * 7)
    frame = rig.c.frame(msg)
    for k in range(4):  # MAVSDK: first try + 3 resends 0.5 s apart
        rig.ap.receive(rig.t + 0.5 * k, "api", frame)
    assert len(rig.v.called("takeoff")) == 1
    assert [(a.command, a.result) for a in rig.acks()] == [(22, 0)] * 4
    # a refused command is re-ACKed with the same result
    rig.v.results["land"] = (Result.TEMPORARILY_REJECTED, "not now")
    f2 = rig.c.frame(rig.c.enc.command_long_encode(SYSID, 1, 21, 0, *[NAN] * 7))
    rig.ap.receive(10.0, "api", f2)
    rig.ap.receive(10.5, "api", f2)
    assert len(rig.v.called("land")) == 1
    assert [a.result for a in rig.acks()] == [1, 1]
    # after the window, or with other params, it runs again
    rig.ap.receive(13.0, "api", f2)
    assert len(rig.v.called("land")) == 2
    rig.cmd(400, 1)
    rig.cmd(400, 0)
    rig.cmd(400, 1)
    assert [c[0] for c in rig.v.calls[-3:]] == ["arm", "disarm", "arm"]
    # requests are idempotent and are answered every time
    for _ in range(3):
        rig.cmd(512, 148)
    assert len(rig.of(rig.poll(), "AUTOPILOT_VERSION")) == 3


# --------------------------------------------------------------------- parameters


def _pv(msgs):
    return [m for m in msgs if m.get_type() == "PARAM_VALUE"]


def test_param_request_list_paced_with_hash():
    r = Rig()
    r.poll()
    r.send(r.c.enc.param_request_list_encode(SYSID, 1), link="gcs")
    first = _pv(r.poll())
    assert 0 < len(first) <= 5  # paced, not flooded
    msgs = first + _pv(r.run(1.0))
    n = len(r.v.params)
    values = [m for m in msgs if m.param_id != "_HASH_CHECK"]
    assert msgs[0].param_id == "_HASH_CHECK" and msgs[0].param_index == 65535
    assert sorted(m.param_index for m in values) == list(range(n))
    assert all(m.param_count == n for m in msgs)
    byname = {m.param_id: m for m in values}
    assert decode_value(byname["MAV_SYS_ID"].param_value, "INT32") == SYSID
    assert byname["MAV_SYS_ID"].param_type == 6
    assert byname["MIS_TAKEOFF_ALT"].param_type == 9
    assert byname["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)


def test_param_read_set_int32_bytewise(rig):
    enc = rig.c.enc
    rig.send(enc.param_request_read_encode(SYSID, 1, b"COM_OBL_RC_ACT", -1))
    (pv,) = _pv(rig.poll())
    assert pv.param_type == 6 and decode_value(pv.param_value, "INT32") == 0
    # set INT32 4 bytewise (the float is the int's bytes)
    raw = struct.unpack("<f", struct.pack("<i", 4))[0]
    assert raw == encode_value(4, "INT32") and raw != 4.0
    rig.send(enc.param_set_encode(SYSID, 1, b"COM_OBL_RC_ACT", raw, 6))
    (pv,) = _pv(rig.poll("api"))
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    assert rig.v.params["COM_OBL_RC_ACT"] == 4
    # REAL32 by index. PX4 stores a value beyond the range as sent and echoes it (so
    # MAVSDK's set_param sees its own value); the module using it constrains it.
    idx = rig.v.params.index("RTL_RETURN_ALT")
    rig.send(enc.param_set_encode(SYSID, 1, b"RTL_RETURN_ALT", 200.0, 9))
    (pv,) = _pv(rig.poll("api"))
    assert pv.param_value == pytest.approx(200.0) and pv.param_index == idx
    rig.send(enc.param_request_read_encode(SYSID, 1, b"", idx))
    (pv,) = _pv(rig.poll())
    assert pv.param_id == "RTL_RETURN_ALT" and pv.param_value == pytest.approx(200.0)
    assert rig.v.params["RTL_RETURN_ALT"] == 150.0


def test_param_set_broadcast_to_other_link(rig):
    rig.send(rig.c.enc.param_set_encode(SYSID, 1, b"MPC_XY_CRUISE", 3.0, 9), link="api")
    out = rig.ap.poll(rig.t)
    links = [
        lk
        for lk, b in out
        for m in rig.c.dec.parse_buffer(b) or []
        if m.get_type() == "PARAM_VALUE"
    ]
    assert sorted(links) == ["api", "gcs"]


def test_param_no_reply_for_unknown_or_mismatch(rig):
    enc = rig.c.enc
    rig.send(enc.param_set_encode(SYSID, 1, b"NOT_A_PARAM", 1.0, 9))
    rig.send(enc.param_request_read_encode(SYSID, 1, b"NOT_A_PARAM", -1))
    rig.send(enc.param_set_encode(SYSID, 1, b"MAV_SYS_ID", 3.0, 9))  # INT32 sent as REAL32
    rig.send(enc.param_set_encode(2, 1, b"MIS_TAKEOFF_ALT", 3.0, 9))  # not for us
    rig.send(enc.param_request_list_encode(0, 0))  # PX4 needs our sysid
    msgs = rig.run(0.2)
    assert _pv(msgs) == []
    assert rig.v.params["MAV_SYS_ID"] == SYSID and rig.v.params["MIS_TAKEOFF_ALT"] == 2.5
    # NaN value: refused, current value returned
    rig.send(enc.param_set_encode(SYSID, 1, b"MIS_TAKEOFF_ALT", NAN, 9))
    (pv,) = _pv(rig.poll("api"))
    assert pv.param_value == pytest.approx(2.5)


# --------------------------------------------------------------------- offboard


#: The fields of the SET_POSITION_TARGET_LOCAL_NED that _sp sends by default.
SP_VALUES = {"x": 1.0, "y": 2.0, "z": -3.0, "vx": 0.4, "vy": 0.5, "vz": 0.6,
             "afx": 0.7, "afy": 0.8, "afz": 0.9, "yaw": 0.3, "yaw_rate": 0.2}


def _only(**given):
    """Setpoint fields for _sp: ``given``, every other field 0."""
    return {**dict.fromkeys(SP_VALUES, 0.0), **given}


def _sp(rig, mask, frame=1, vals=None, target=(SYSID, 1)):
    v = vals or SP_VALUES
    rig.send(
        rig.c.enc.set_position_target_local_ned_encode(
            0,
            target[0],
            target[1],
            frame,
            mask,
            v["x"],
            v["y"],
            v["z"],
            v["vx"],
            v["vy"],
            v["vz"],
            v["afx"],
            v["afy"],
            v["afz"],
            v["yaw"],
            v["yaw_rate"],
        )
    )
    calls = rig.v.called("offboard_position")
    return calls[-1][2] if calls else None


def _pattern(sp):
    return tuple(v == v for v in (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yaw_rate))


T, F = True, False
MAVSDK_MASKS = [
    ("position", 2552, (T, T, T, F, F, F, F, F, F, T, F)),
    ("velocity", 2503, (F, F, F, T, T, T, F, F, F, T, F)),
    ("position+velocity", 2496, (T, T, T, T, T, T, F, F, F, T, F)),
    ("position+velocity+accel", 2048, (T, T, T, T, T, T, T, T, T, T, F)),
    ("acceleration", 3135, (F, F, F, F, F, F, T, T, T, F, F)),
    ("velocity_body", 1479, (F, F, F, T, T, T, F, F, F, F, T)),
]


@pytest.mark.parametrize("name,mask,pattern", MAVSDK_MASKS)
def test_type_mask_decoding(rig, name, mask, pattern):
    frame = 8 if name == "velocity_body" else 1
    sp = _sp(rig, mask, frame)
    assert sp is not None, name
    assert _pattern(sp) == pattern
    if frame == 1:
        got = (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yaw_rate)
        want = (1.0, 2.0, -3.0, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.3, 0.2)
        for g, w, used in zip(got, want, pattern):
            if used:
                assert g == pytest.approx(w, rel=1e-6)


def test_body_ned_rotation(rig):
    rig.v.st.quat = q_yaw(math.pi / 2)  # facing east
    sp = _sp(
        rig,
        1479,
        8,
        _only(vx=1.0, vz=0.5, yaw_rate=0.1),
    )
    assert sp.vel == pytest.approx((0.0, 1.0, 0.5), abs=1e-6)
    assert all(v != v for v in sp.pos)
    assert sp.yaw_rate == pytest.approx(0.1)
    # accel by the full attitude: roll 90 deg maps body +y to NED +z (down)
    r = math.pi / 2
    rig.v.st.quat = (math.cos(r / 2), math.sin(r / 2), 0.0, 0.0)
    sp = _sp(
        rig,
        0b000111111 | 2048,
        8,  # ignore position and velocity
        _only(afy=1.0, yaw=0.2),
    )
    assert sp.acc == pytest.approx((0.0, 0.0, 1.0), abs=1e-6)
    assert all(v != v for v in sp.vel)


def test_setpoint_refusals_rate_limited(rig):
    n0 = len(rig.v.called("offboard_position"))
    _sp(rig, 2552 | 512 & 0, 1)  # valid
    assert len(rig.v.called("offboard_position")) == n0 + 1
    rig.poll()
    bad = [
        {"mask": 0b111111111, "frame": 1},  # everything masked: invalid
        {"mask": 2048 & ~0, "frame": 1, "force": True},  # FORCE with accel
        {"mask": 2552, "frame": 9},  # BODY_OFFSET_NED: unsupported
        {"mask": 2552, "frame": 1, "vals": {"x": 2000.0}},  # 2 km away
        {"mask": 2503, "frame": 1, "vals": {"vx": 80.0}},  # 80 m/s
        {"mask": 2552, "frame": 1, "vals": {"x": NAN}},  # NaN in a used field
        {"mask": 2552, "frame": 1, "vals": {"z": math.inf}},
    ]
    texts = []
    for case in bad:
        vals = dict(SP_VALUES, **case.get("vals", {}))
        mask = case["mask"] | (512 if case.get("force") else 0)
        for k in range(5):  # a burst of the same bad message within 1 s
            rig.t += 0.05
            _sp(rig, mask, case["frame"], vals)
        texts += rig.texts(rig.poll("api"))
    assert len(rig.v.called("offboard_position")) == n0 + 1
    assert rig.ap.refusals == len(bad) * 5
    joined = " | ".join(texts)
    for word in ("invalid", "force", "frame 9", "1 km", "speed", "non-finite"):
        assert word in joined, word
    # one STATUSTEXT per reason per second: the NaN and inf cases share one
    assert len(texts) == len(bad) - 1, texts


def test_setpoint_wrong_target_and_fwdextsp(rig):
    assert _sp(rig, 2552, target=(2, 1)) is None
    rig.v.params.set("MAV_FWDEXTSP", 0)
    assert _sp(rig, 2552) is None
    rig.v.params.set("MAV_FWDEXTSP", 1)
    assert _sp(rig, 2552, target=(0, 0)) is not None


def test_attitude_target_rate_mode(rig):
    enc = rig.c.enc
    rig.send(enc.set_attitude_target_encode(0, SYSID, 1, 128, [1, 0, 0, 0], 0.1, -0.2, 0.3, 0.6))
    (c,) = rig.v.called("offboard_rates")
    assert c[2].rates == pytest.approx((0.1, -0.2, 0.3)) and c[2].thrust == pytest.approx(0.6)
    rig.send(
        enc.set_attitude_target_encode(0, SYSID, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    )  # attitude mode
    msgs = rig.poll()
    assert len(rig.v.called("offboard_rates")) == 1
    assert any("attitude" in x for x in rig.texts(msgs))
    rig.send(
        enc.set_attitude_target_encode(0, SYSID, 1, 128, [1, 0, 0, 0], 0, 0, 0, 3.0)
    )  # thrust 3
    assert len(rig.v.called("offboard_rates")) == 1


def test_actuator_control_only_with_mfm_ext_ctrl(rig):
    enc = rig.c.enc
    msg = enc.set_actuator_control_target_encode(0, 0, SYSID, 1, [0.5, 0.6, 0.7, 0.8, 0, 0, 0, 0])
    rig.v.params.set("MFM_EXT_CTRL", 0)
    rig.send(msg)
    assert rig.v.called("offboard_actuators") == []
    rig.v.params.set("MFM_EXT_CTRL", 1)
    rig.send(msg)
    (c,) = rig.v.called("offboard_actuators")
    assert c[2].motors == pytest.approx((0.5, 0.6, 0.7, 0.8))
    rig.send(
        enc.set_actuator_control_target_encode(0, 0, SYSID, 1, [-1, 0.6, 0.7, 0.8, 0, 0, 0, 0])
    )
    assert len(rig.v.called("offboard_actuators")) == 1


def test_global_setpoint(rig):
    # 0.0001 deg north of the origin, 2 m above home (relative-alt frame)
    lat = round((47.397742 + 0.0001) * 1e7)
    lon = round(8.545594 * 1e7)
    rig.send(
        rig.c.enc.set_position_target_global_int_encode(
            0, SYSID, 1, 6, 2552, lat, lon, 2.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    sp = rig.v.called("offboard_position")[-1][2]
    assert sp.pos[0] == pytest.approx(math.radians(0.0001) * 6371000.0, abs=0.02)
    assert sp.pos[1] == pytest.approx(0.0, abs=0.02) and sp.pos[2] == pytest.approx(-2.0)


# --------------------------------------------------------------------- vision


def _vpe(rig, usec, x=1.0, y=2.0, z=-0.5, rpy=(0.1, -0.05, 1.0), cov=None):
    cov = cov if cov is not None else [float(i) * 0.01 for i in range(21)]
    rig.send(rig.c.enc.vision_position_estimate_encode(usec, x, y, z, *rpy, cov, 3))
    calls = rig.v.called("vision")
    return calls[-1][2] if calls else None


def test_vision_stamped_on_arrival_until_timesync_converges(rig):
    """PX4 (mavlink_receiver.cpp, lib/timesync): a vision sample is dated by its arrival
    until timesync with the sender has converged (500 answers under 10 ms round trip),
    then by its own usec mapped to the vehicle's clock; EKF2_EV_DELAY earlier in both."""
    rig.v.params.set("EKF2_EV_DELAY", 30.0)
    rig.t = 20.0
    m = _vpe(rig, int(19.98e6))               # a plausible stamp is ignored too
    assert m.t_sample == pytest.approx(20.0 - 0.030)
    # The client answers PX4's requests: its clock is 100 s ahead; 2 ms round trip.
    for k in range(499):
        rig.t += 0.1
        ts1, tc1 = int((rig.t - 0.002) * 1e9), int((rig.t - 0.001 + 100.0) * 1e9)
        rig.send(rig.c.enc.timesync_encode(tc1, ts1))
    m = _vpe(rig, int((rig.t + 100.0 - 0.050) * 1e6))
    assert m.t_sample == pytest.approx(rig.t - 0.030)      # 499 answers: not yet
    # Slow answers (12 ms) do not count ...
    rig.t += 0.1
    rig.send(rig.c.enc.timesync_encode(int((rig.t + 99.99) * 1e9), int((rig.t - 0.012) * 1e9)))
    m = _vpe(rig, int((rig.t + 100.0 - 0.050) * 1e6))
    assert m.t_sample == pytest.approx(rig.t - 0.030)
    # ... the 500th good one does: usec + offset, then EKF2_EV_DELAY.
    rig.t += 0.1
    rig.send(rig.c.enc.timesync_encode(int((rig.t - 0.001 + 100.0) * 1e9),
                                       int((rig.t - 0.002) * 1e9)))
    m = _vpe(rig, int((rig.t + 100.0 - 0.050) * 1e6))
    assert m.t_sample == pytest.approx(rig.t - 0.050 - 0.030, abs=2e-4)
    m = _vpe(rig, int((rig.t + 100.5) * 1e6))                # from the future: arrival
    assert m.t_sample == pytest.approx(rig.t - 0.030)


def test_timesync_request_answered(rig):
    rig.t = 3.0
    rig.send(rig.c.enc.timesync_encode(0, 123456789))
    (ts,) = [m for m in rig.of(rig.poll("api"), "TIMESYNC") if m.tc1 != 0]
    assert ts.ts1 == 123456789 and ts.tc1 == int(3.0 * 1e9)


def test_vision_quaternion_and_variances(rig):
    m = _vpe(rig, 0, rpy=(0.0, 0.0, math.pi / 2))
    assert m.quat == pytest.approx(q_yaw(math.pi / 2), abs=1e-7)
    assert m.pos == pytest.approx((1.0, 2.0, -0.5))
    assert m.pos_var == pytest.approx((0.0, 0.06, 0.11))
    assert m.att_var == pytest.approx((0.15, 0.18, 0.20))
    assert m.reset_counter == 3
    m = _vpe(rig, 0, cov=[NAN] + [0.0] * 20)
    assert all(v != v for v in (*m.pos_var, *m.att_var))
    n = len(rig.v.called("vision"))
    _vpe(rig, 0, x=NAN)
    _vpe(rig, 0, x=5000.0)
    assert len(rig.v.called("vision")) == n


def _odom(rig, frame, est, q=(1.0, 0.0, 0.0, 0.0), usec=0):
    cov = [0.01] + [0.0] * 5 + [0.02] + [0.0] * 4 + [0.03] + [0.0] * 3 + [0.04, 0, 0, 0.05, 0, 0.06]
    rig.send(
        rig.c.enc.odometry_encode(
            usec, frame, 12, 1.0, 2.0, 3.0, q, 0, 0, 0, 0, 0, 0, cov, [NAN] * 21, 7, est, 100
        )
    )
    calls = rig.v.called("vision")
    return calls[-1][2] if calls else None


def test_odometry_accepted_frames(rig):
    for frame in (1, 20):
        for est in (0, 2, 3):
            rig.v.calls.clear()
            m = _odom(rig, frame, est, q=q_yaw(0.4))
            assert m is not None and m.quat == pytest.approx(q_yaw(0.4), abs=1e-7)
            assert m.pos_var == pytest.approx((0.01, 0.02, 0.03))
            assert m.att_var == pytest.approx((0.04, 0.05, 0.06))
    m = _odom(rig, 20, 1)  # NAIVE: PX4 does not copy variances
    assert all(v != v for v in m.pos_var)


def test_odometry_mocap_and_frame14_refused_once(rig):
    rig.v.calls.clear()
    for _ in range(3):
        _odom(rig, 20, 6)  # MAVSDK's default estimator type MOCAP
        _odom(rig, 14, 2)  # old MOCAP_NED frame
    msgs = rig.poll("api")
    assert rig.v.called("vision") == []
    texts = rig.texts(msgs)
    assert len(texts) == 2
    assert all("would not fuse" in x for x in texts)
    assert rig.ap.refusals == 6
    _odom(rig, 20, 6)
    assert rig.of(rig.poll(), "STATUSTEXT") == []


# --------------------------------------------------------------------- misc protocol


def test_ping_echo(rig):
    rig.send(rig.c.enc.ping_encode(123456789, 42, 0, 0))
    (p,) = rig.of(rig.poll(), "PING")
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (123456789, 42, 245, 190)
    assert p.get_srcComponent() == 1
    rig.send(rig.c.enc.ping_encode(1, 43, 7, 1))  # somebody's reply: not echoed
    assert rig.of(rig.poll(), "PING") == []


def test_timesync(rig):
    rig.t = 12.5
    rig.send(rig.c.enc.timesync_encode(0, 777))
    ts = [m for m in rig.of(rig.poll("api"), "TIMESYNC") if m.ts1 == 777]
    assert len(ts) == 1 and ts[0].tc1 == 12_500_000_000


def test_mission_protocol(rig):
    for mt in (0, 1, 2):
        rig.send(rig.c.enc.mission_request_list_encode(SYSID, 1, mt), link="gcs")
    mc = rig.of(rig.poll("gcs"), "MISSION_COUNT")
    assert [(m.count, m.mission_type, m.target_system, m.target_component) for m in mc] == [
        (0, 0, 245, 190),
        (0, 1, 245, 190),
        (0, 2, 245, 190),
    ]


def test_mocap_only_vehicle_has_vision_no_gps_no_global_position(rig):
    """External vision alone: SYS_STATUS names vision as the position source (MAVSDK's
    is_local_position_ok), no GPS; no GPS_RAW_INT; and without an origin no
    GLOBAL_POSITION_INT, HOME_POSITION or GPS_GLOBAL_ORIGIN (ekf2, streams/*.hpp)."""
    S = mavlink2
    rig.v.st.gps = False
    rig.v.st.origin = None
    msgs = rig.poll("gcs", t=2.0) + rig.poll("api", t=4.0)
    (ss, *_) = rig.of(msgs, "SYS_STATUS")
    assert ss.onboard_control_sensors_health & S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    assert not ss.onboard_control_sensors_present & S.MAV_SYS_STATUS_SENSOR_GPS
    assert rig.of(msgs, "LOCAL_POSITION_NED")
    for name in ("GPS_RAW_INT", "GLOBAL_POSITION_INT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"):
        assert not rig.of(msgs, name), name
    rig.v.st.origin = (47.0, 8.0, 400.0)
    msgs = rig.poll("api", t=6.0)
    assert rig.of(msgs, "GLOBAL_POSITION_INT") and not rig.of(msgs, "GPS_RAW_INT")


def test_sys_status_bits_and_battery(rig):
    S = mavlink2
    rig.v.st.battery_voltage = 15.2
    rig.v.st.battery_remaining = 0.62
    rig.t = 2.0
    msgs = rig.poll("gcs")
    (ss,) = rig.of(msgs, "SYS_STATUS")
    need = (
        S.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | S.MAV_SYS_STATUS_SENSOR_3D_MAG
        | S.MAV_SYS_STATUS_SENSOR_GPS
    )
    for field in (
        ss.onboard_control_sensors_present,
        ss.onboard_control_sensors_enabled,
        ss.onboard_control_sensors_health,
    ):
        assert field & need == need
        assert field & S.MAV_SYS_STATUS_EXTENSION_USED
        assert not field & S.MAV_SYS_STATUS_SENSOR_VISION_POSITION   # its GPS is the source
    assert ss.onboard_control_sensors_health & S.MAV_SYS_STATUS_PREARM_CHECK
    assert ss.voltage_battery == 15200 and ss.battery_remaining == 62
    rig.v.st.pos_valid = False
    rig.v.st.sensors_healthy = False
    rig.t = 3.0
    (ss,) = rig.of(rig.poll("gcs"), "SYS_STATUS")
    h = ss.onboard_control_sensors_health
    assert not h & (
        S.MAV_SYS_STATUS_SENSOR_GPS
        | S.MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S.MAV_SYS_STATUS_PREARM_CHECK
    )


def test_global_position_and_telemetry_values(rig):
    st = rig.v.st
    st.pos = (111.19492664455873, 0.0, -10.0)  # 0.001 deg north
    st.vel = (1.0, -2.0, 0.5)
    st.euler = (math.radians(-90.0), 0.0, 0.0)
    st.landed_state = LandedState.IN_AIR
    rig.t = 1.0
    msgs = rig.poll("gcs")
    (g,) = rig.of(msgs, "GLOBAL_POSITION_INT")
    assert g.lat == round((47.397742 + 0.001) * 1e7)
    assert g.lon == round(8.545594e7)
    assert g.alt == 498000 and g.relative_alt == 10000
    assert (g.vx, g.vy, g.vz) == (100, -200, 50)
    assert g.hdg == 27000
    (e,) = rig.of(msgs, "EXTENDED_SYS_STATE")
    assert e.landed_state == 2
    (a,) = rig.of(msgs, "ATTITUDE")
    assert a.yaw == pytest.approx(-math.pi / 2)
    (lp,) = rig.of(msgs, "LOCAL_POSITION_NED")
    assert (lp.x, lp.z, lp.vy) == pytest.approx((111.19492664455873, -10.0, -2.0))


def test_events_become_statustext(rig):
    rig.v.events.append((2, "Failsafe: vision lost, landing"))
    rig.v.events.append((6, "x" * 120))  # long: MAVLink 2 chunks
    msgs = rig.poll("api")
    st = rig.of(msgs, "STATUSTEXT")
    assert st[0].text == "Failsafe: vision lost, landing" and st[0].severity == 2
    chunks = [m for m in st[1:]]
    assert "".join(m.text for m in chunks) == "x" * 120
    assert len({m.id for m in chunks}) == 1 and chunks[0].id != 0


def test_sender_recorded_and_counters():
    r = Rig()
    r.ap.receive(
        0.0, "gcs", r.c.frame(r.c.enc.heartbeat_encode(6, 8, 0, 0, 4)), sender=("10.0.0.5", 14550)
    )
    r.ap.receive(0.0, "gcs", b"\x00garbage", sender=("6.6.6.6", 1))
    assert r.ap.peer("gcs") == ("10.0.0.5", 14550) and r.ap.peer("api") is None
    r.poll()
    s = r.ap.stats()
    assert s["rx"][0] == 1 and s["bad_frames"] >= 1 and s["tx"][0] == 2
    r.ap.receive(0.0, "nope", b"")
    assert r.ap.stats()["unknown_links"] == 1


def test_multiple_messages_in_one_datagram(rig):
    enc = rig.c.enc
    data = (
        rig.c.frame(enc.ping_encode(1, 1, 0, 0))
        + b"\x55\x00junk"
        + rig.c.frame(enc.ping_encode(2, 2, 0, 0))
        + rig.c.frame(enc.ping_encode(3, 3, 0, 0))[:-3]
    )
    rig.ap.receive(rig.t, "api", data)
    pings = rig.of(rig.poll(), "PING")
    assert [p.seq for p in pings] == [1, 2]
    assert rig.ap.bad_frames >= 2
    rig.send(enc.ping_encode(4, 4, 0, 0))  # the truncated tail does not poison the next datagram
    assert [p.seq for p in rig.of(rig.poll(), "PING")] == [4]


# --------------------------------------------------------------------- fuzz

HANDLED = [0, 4, 11, 20, 21, 23, 43, 45, 75, 76, 82, 84, 86, 102, 111, 138, 139, 331]
COMMANDS = [400, 22, 21, 176, 20, 17, 192, 511, 510, 512, 520, 519, 410, 183, 0, 65535]
_ALL_IDS = sorted(k for k in mavlink2.mavlink_map if k >= 0)
_SPECIAL = [
    NAN,
    math.inf,
    -math.inf,
    0.0,
    -0.0,
    1e38,
    -1e38,
    1e-40,
    3.4e38,
    2147483648.0,
    21196.0,
    1.0,
]


def _int_range(ftype: str) -> tuple[int, int]:
    """The range of a MAVLink integer field type: uint8_t -> (0, 255), int16_t -> (-32768, 32767)."""
    if ftype == "uint8_t_mavlink_version":
        ftype = "uint8_t"
    bits = int(ftype.removeprefix("u").removeprefix("int").removesuffix("_t"))
    if ftype.startswith("u"):
        return 0, 2**bits - 1
    return -(2 ** (bits - 1)), 2 ** (bits - 1) - 1


def _rand_value(rng, ftype, name):
    if ftype in ("float", "double"):
        if rng.random() < 0.3:
            return rng.choice(_SPECIAL)
        return rng.uniform(-3, 3) * 10 ** rng.randint(0, 4)
    lo, hi = _int_range(ftype)
    if name in ("target_system",):
        return rng.choice([SYSID, SYSID, 0, 2, 255])
    if name == "target_component":
        return rng.choice([1, 1, 0, 190])
    if name == "command":
        return rng.choice(COMMANDS)
    if name in ("type_mask",):
        return rng.choice([2552, 2503, 2496, 2048, 3135, 1479, 128, 7, 0, rng.randint(lo, hi)])
    if name in ("coordinate_frame", "frame_id", "frame"):
        return rng.choice([1, 8, 20, 14, 4, 5, 6, rng.randint(lo, hi)])
    if name == "estimator_type":
        return rng.randint(0, 10)
    return rng.randint(lo, hi) if rng.random() < 0.5 else rng.choice([lo, hi, 0, 1])


def _random_message(rng):
    mid = rng.choice(HANDLED) if rng.random() < 0.7 else rng.choice(_ALL_IDS)
    cls = mavlink2.mavlink_map[mid]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = lengths.get(name, 0)
        if ftype == "char":
            if name == "param_id" and rng.random() < 0.6:
                args.append(
                    rng.choice(
                        [
                            "MIS_TAKEOFF_ALT",
                            "MAV_SYS_ID",
                            "EKF2_EV_DELAY",
                            "_HASH_CHECK",
                            "MFM_EXT_CTRL",
                            "X" * 16,
                        ]
                    ).encode()
                )
            else:
                args.append(bytes(rng.randint(0, 255) for _ in range(rng.randint(0, max(n, 1)))))
        elif n:
            args.append([_rand_value(rng, ftype, name) for _ in range(n)])
        else:
            args.append(_rand_value(rng, ftype, name))
    return cls(*args)


def test_fuzz_no_exception_no_bad_vehicle_call():
    rng = random.Random(20240611)
    r = Rig()
    r.v.params.set("EKF2_EV_DELAY", 20.0)
    clients = [Client(), Client(255, 190), Client(SYSID, 1), Client(SYSID, 191), Client(0, 0)]
    n = 0
    t = 0.0
    frames_pool = []
    while n < 12000:
        t += 0.003
        c = rng.choice(clients)
        try:
            msg = _random_message(rng)
            frame = c.frame(msg, mavlink1=(msg.id < 256 and rng.random() < 0.1))
        except Exception:
            continue  # pymavlink refuses to pack some random values (e.g. out-of-range enums); fine
        frames_pool.append(frame)
        kind = rng.random()
        if kind < 0.45:
            data = frame
        elif kind < 0.6:  # bit flip -> bad CRC (or bad header)
            b = bytearray(frame)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif kind < 0.7:  # truncated
            data = frame[: rng.randrange(len(frame))]
        elif kind < 0.8:  # several frames plus junk
            data = b"".join(rng.choice(frames_pool[-50:]) for _ in range(rng.randint(2, 4)))
            if rng.random() < 0.5:
                data = bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 20))) + data
        elif kind < 0.9:  # random bytes, sometimes starting with a magic
            data = bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 300)))
            if rng.random() < 0.5:
                data = bytes([rng.choice([0xFD, 0xFE])]) + data
        else:  # valid header, random payload length claim
            data = frame[:1] + bytes([rng.randint(0, 255)]) + frame[2:]
        r.ap.receive(t, rng.choice(["api", "gcs"]), data, sender=("x", n))
        n += 1
        if n % 10 == 0:
            out = r.ap.poll(t)
            for _, b in out:
                assert b[0] == 0xFD
                for m in r.c.dec.parse_buffer(b) or []:
                    assert m.get_type() != "BAD_DATA"
        if n % 2000 == 0:  # random vehicle state, incl. invalid position and NaNs
            r.v.st.armed = rng.random() < 0.5
            r.v.st.pos_valid = rng.random() < 0.7
            r.v.st.main_mode = rng.choice([1, 2, 3, 4, 6, 7])
            r.v.st.battery_voltage = rng.choice([16.0, NAN, 1e9, -3.0])
            r.v.st.battery_remaining = rng.choice([0.5, NAN, math.inf, -1.0])
            r.v.st.pos = rng.choice([(0.0, 0.0, -1.0), (NAN, NAN, NAN), (1e12, -1e12, 1e30)])
    assert r.v.violations == [], r.v.violations[:5]
    assert r.ap.handler_errors == 0
    assert r.ap.bad_frames > 1000
    assert sum(r.ap.rx.values()) > 3000
    assert r.v.called("vision") and r.v.called("offboard_position")


def test_minimal_profile_and_overrides():
    r = Rig(profiles={"gcs": "minimal"}, rates={"api": {30: 20.0, 105: 0}})
    counts = _counts(r, 10.0)
    _assert_rate(counts["gcs"][30], 10, 10.0)
    _assert_rate(counts["gcs"][33], 5, 10.0)
    assert counts["gcs"][32] == 0 and counts["gcs"][31] == 0
    _assert_rate(counts["api"][30], 20, 10.0)
    assert counts["api"][105] == 0
    r.cmd(511, 30, 0)  # "default" is the overridden rate
    assert r.ap.rate("api", 30) == pytest.approx(20.0)


def test_gps_global_origin_request_and_auto_without_sub(rig):
    rig.cmd(512, 49)
    msgs = rig.poll()
    (o,) = rig.of(msgs, "GPS_GLOBAL_ORIGIN")
    assert (o.latitude, o.longitude, o.altitude) == (473977420, 85455940, 488000)
    rig.cmd(176, 1, 4, 0)
    assert rig.v.called("set_mode")[-1][2:] == (4, 4)


def test_statustext_exact_multiple_of_50_is_terminated(rig):
    rig.v.events.append((6, "y" * 100))
    st = rig.of(rig.poll("api"), "STATUSTEXT")
    assert [len(m.text) for m in st] == [50, 50, 0] and st[-1].chunk_seq == 2


def test_ftp_requests_are_answered_with_a_nak_at_once(rig):
    """MAVProxy (and QGC) try MAVLink FTP before the parameter protocol; an FTP server
    with nothing to serve answers at once (PX4 mavlink_ftp.cpp: NAK FileNotFound for
    @PARAM/param.pck), so the client falls back without waiting out its timeouts."""
    path = b"@PARAM/param.pck?withdefaults=1"
    req = (7).to_bytes(2, "little") + bytes((0, 4, len(path), 0, 0, 0)) + bytes(4) + path
    rig.send(rig.c.enc.file_transfer_protocol_encode(0, SYSID, 1, list(req.ljust(251, b"\0"))))
    (ftp,) = rig.of(rig.poll("api"), "FILE_TRANSFER_PROTOCOL")
    p = bytes(ftp.payload)
    assert int.from_bytes(p[0:2], "little") == 8              # seq + 1
    assert (p[3], p[4], p[5], p[12]) == (129, 1, 4, 10)   # NAK, size 1, OpenFileRO, FileNotFound
    assert ftp.target_system == 245 and ftp.target_component == 190
    reset = (9).to_bytes(2, "little") + bytes((0, 2, 0, 0, 0, 0)) + bytes(4)
    rig.send(rig.c.enc.file_transfer_protocol_encode(0, SYSID, 1, list(reset.ljust(251, b"\0"))))
    (ftp,) = rig.of(rig.poll("api"), "FILE_TRANSFER_PROTOCOL")
    assert bytes(ftp.payload)[3] == 128                        # ACK


def test_timesync_takes_every_answer_of_the_request_tick():
    """PX4 computes the round trip in integer time: an answer in the tick of its request
    (0 ns) counts; 500 of them converge (in float seconds ~21 % were lost)."""
    from sitl.timesync import CONVERGENCE_WINDOW, Timesync, ns

    ts = Timesync()
    t = 0.0                     # the vehicle's clock: a sum of 1 ms steps
    for k in range(1, 100 * CONVERGENCE_WINDOW + 1):
        t += 0.001
        if k % 100 == 0:        # 10 Hz; the answer in the same tick, on the world's k / 1000
            ts.update(k / 1000, ns(t) - 350_000_000, ns(t))
    assert ts.high_rtt == 0 and ts.converged
    assert ts.offset == pytest.approx(0.35, abs=1e-6)
