"""Plain pymavlink scripts fly ``python -m sitl`` over real UDP, as they fly PX4 SITL.

A real simulator process (tests/sitlproc.py, free loopback ports, ``--speed``) and
pymavlink's own ``mavutil`` connection, exactly as a user's script has them. All
"after N s" statements are checked on the vehicle's clock (``time_boot_ms``), never
on the wall clock, so a slow machine makes the test slower, not red.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from mavform.testing.procs import MavListener
from mavform.testing.sitl import sitl

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

NAN = math.nan
SPEED = 4.0
PREARM = 268435456
HOLD = (4 << 16) | (3 << 24)      # AUTO.LOITER: PX4 boots in Hold
OFFBOARD = 6 << 16
LOITER = (4 << 16) | (3 << 24)
LAND = (4 << 16) | (6 << 24)
ON_GROUND, IN_AIR, LANDING = 1, 2, 4
ARMED = 128
MASK_POS_YAW = 2552  # MAVSDK's set_position_ned
MASK_BODY_VEL = 1479  # MAVSDK's set_velocity_body (yaw rate used)


class Link(MavListener):
    """A pymavlink GCS (sysid 245, comp 190) on ``udpin:127.0.0.1:port``.

    A reader thread keeps every message from ``sysid`` (and notes any other sysid in
    :attr:`others`); :meth:`wait` looks at messages that arrived after a cursor.
    """

    def __init__(self, port: int, sysid: int = 1):
        self.sysid = sysid
        self.msgs: list = []
        self.texts: list[tuple[int, str]] = []  # (sim ms, text), chunks joined
        self.others: set[int] = set()
        self.sim_ms = 0  # latest vehicle time seen
        self._chunks: dict[int, list] = {}
        self.cond = threading.Condition()
        self.send_lock = threading.Lock()
        super().__init__(port, sysid=245, compid=190)
        self.c = self.m

    # -- plumbing
    def on_message(self, m):
        if m.get_srcSystem() != self.sysid:
            self.others.add(m.get_srcSystem())
            return
        with self.cond:
            tb = getattr(m, "time_boot_ms", None)
            if tb is not None and tb > self.sim_ms:
                self.sim_ms = tb
            if m.get_type() == "STATUSTEXT":
                if m.id == 0:
                    self.texts.append((self.sim_ms, m.text))
                else:
                    self._chunks.setdefault(m.id, []).append(m.text)
                    if len(m.text) < 50:
                        self.texts.append((self.sim_ms, "".join(self._chunks.pop(m.id))))
            self.msgs.append(m)
            self.cond.notify_all()

    def send(self, msg):
        with self.send_lock:
            self.c.mav.send(msg)

    def cursor(self) -> int:
        with self.cond:
            return len(self.msgs)

    def wait(self, typ, pred=lambda m: True, timeout=20.0, since=None):
        """The first ``typ`` message after ``since`` (default: now) with ``pred(m)``."""
        i = self.cursor() if since is None else since
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                while i < len(self.msgs):
                    m = self.msgs[i]
                    i += 1
                    if m.get_type() == typ and pred(m):
                        return m
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"vehicle {self.sysid}: no {typ} matching in {timeout} s")
                self.cond.wait(left)

    def latest(self, typ, timeout=10.0):
        return self.wait(typ, timeout=timeout)

    # -- protocol helpers
    def command(self, cmd, *p, timeout=5.0):
        p = list(p) + [0.0] * (7 - len(p))
        k = self.cursor()
        self.send(M.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *p))
        ack = self.wait("COMMAND_ACK", lambda a: a.command == cmd, timeout, since=k)
        assert (ack.target_system, ack.target_component) == (245, 190)
        return ack.result

    def text_with(self, word, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.cond:
                hit = [t for t in self.texts if word in t[1]]
            if hit:
                return hit[-1]
            time.sleep(0.02)
        raise AssertionError(f"no STATUSTEXT with {word!r}; got {self.texts}")

    def param_set(self, name, value, ptype):
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == 6 else value
        k = self.cursor()
        self.send(M.MAVLink_param_set_message(self.sysid, 1, name.encode(), raw, ptype))
        return self._param_value(name, k)

    def param_get(self, name):
        k = self.cursor()
        self.send(M.MAVLink_param_request_read_message(self.sysid, 1, name.encode(), -1))
        return self._param_value(name, k)

    def _param_value(self, name, k):
        m = self.wait("PARAM_VALUE", lambda m: m.param_id == name, 5.0, since=k)
        if m.param_type == 6:  # INT32, bytewise
            return m, struct.unpack("<i", struct.pack("<f", m.param_value))[0]
        return m, m.param_value

    def position(self):
        p = self.latest("LOCAL_POSITION_NED")
        return (p.x, p.y, p.z)

    def wait_at(self, target, tol=0.3, timeout=30.0):
        return self.wait(
            "LOCAL_POSITION_NED", lambda p: math.dist((p.x, p.y, p.z), target) < tol, timeout
        )

    def wait_mode(self, custom_mode, timeout=15.0):
        return self.wait("HEARTBEAT", lambda h: h.custom_mode == custom_mode, timeout)

    def wait_sim(self, seconds):
        """Let ``seconds`` of vehicle time pass."""
        t0 = self.latest("ATTITUDE").time_boot_ms
        return self.wait(
            "ATTITUDE", lambda a: a.time_boot_ms >= t0 + 1000 * seconds, timeout=10 + 3 * seconds
        )


class Stream:
    """Send ``make()`` every ``period`` s of wall time from a thread (absolute deadlines)."""

    def __init__(self, link, make, period=0.02):
        self.link, self.make, self.period = link, make, period
        self.evt = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        nxt = time.monotonic()
        while not self.evt.is_set():
            self.link.send(self.make())
            nxt += self.period
            self.evt.wait(max(0.0, nxt - time.monotonic()))

    def stop(self):
        self.evt.set()
        self.th.join(2)


def position_sp(sysid, sp):
    """SET_POSITION_TARGET_LOCAL_NED from a mutable ``sp = [x, y, z, yaw]`` or body velocity
    ``sp = ["body", vx, vy, vz]``."""

    def make():
        if sp[0] == "body":
            return M.MAVLink_set_position_target_local_ned_message(
                0, sysid, 1, M.MAV_FRAME_BODY_NED, MASK_BODY_VEL, 0, 0, 0, *sp[1:4], 0, 0, 0, 0, 0
            )
        x, y, z, yaw = sp
        return M.MAVLink_set_position_target_local_ned_message(
            0, sysid, 1, M.MAV_FRAME_LOCAL_NED, MASK_POS_YAW, x, y, z, 0, 0, 0, 0, 0, 0, yaw, 0
        )

    return make


def junk_datagrams(n=300):
    rnd = __import__("random").Random(3)
    out = [b"", b"\xfd", b"\xfe" * 300, bytes(60000)]
    good = M.MAVLink(None, srcSystem=245, srcComponent=190)
    frame = M.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0).pack(good)
    while len(out) < n:
        k = rnd.randrange(3)
        if k == 0:
            out.append(bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 280))))
        elif k == 1:
            out.append(frame[: rnd.randrange(1, len(frame))])  # truncated LAND
        else:
            b = bytearray(frame)
            b[rnd.randrange(1, len(b))] ^= 0x5A  # LAND with a bad CRC
            out.append(bytes(b))
    return out


# ------------------------------------------------------------------------ tests


@pytest.mark.timeout(150)
def test_pymavlink_flight():
    with sitl(1, speed=SPEED, extra=["--param", "COM_OF_LOSS_T=5"]) as s:
        g = Link(s["api"])
        try:
            # --- a PX4 quadrotor: HEARTBEAT type 2, autopilot 12, PX4 custom modes.
            hb = g.latest("HEARTBEAT")
            assert (hb.type, hb.autopilot) == (2, 12)
            assert hb.get_srcComponent() == 1 and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2
            assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.custom_mode == HOLD and (hb.custom_mode >> 16) & 0xFF == 4
            assert mavutil.mode_string_v10(hb) == "LOITER"
            assert hb.system_status == M.MAV_STATE_STANDBY
            # --- junk from another socket neither crashes it nor steals its stream.
            junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            junk.bind(("127.0.0.1", 0))
            junk.settimeout(0.5)
            for d in junk_datagrams():
                junk.sendto(d, ("127.0.0.1", s["api_local"]))
            g.wait("HEARTBEAT")
            g.wait("HEARTBEAT")
            with pytest.raises(socket.timeout):
                junk.recv(65535)
            junk.close()
            assert s["proc"].poll() is None
            # --- takeoff altitude: PARAM_REQUEST_READ / PARAM_SET (REAL32).
            m, alt = g.param_get("MIS_TAKEOFF_ALT")
            assert m.param_type == M.MAV_PARAM_TYPE_REAL32 and alt == pytest.approx(2.5)
            m, alt = g.param_set("MIS_TAKEOFF_ALT", 1.5, M.MAV_PARAM_TYPE_REAL32)
            assert alt == pytest.approx(1.5) and g.param_get("MIS_TAKEOFF_ALT")[1] == pytest.approx(
                1.5
            )
            assert g.param_get("COM_OF_LOSS_T")[1] == pytest.approx(5.0)  # --param
            assert g.latest("SYS_STATUS").onboard_control_sensors_health & PREARM
            # --- arm, take off to MIS_TAKEOFF_ALT.
            assert g.command(400, 1) == 0
            hb = g.wait("HEARTBEAT", lambda h: h.base_mode & ARMED)
            assert hb.system_status == M.MAV_STATE_ACTIVE
            assert g.command(22, *[NAN] * 7) == 0
            x0, y0, _ = g.position()
            g.wait_at((x0, y0, -1.5), tol=0.1)
            g.wait_mode(LOITER)  # takeoff complete: hold
            assert g.latest("EXTENDED_SYS_STATE").landed_state == IN_AIR
            # --- offboard: stream setpoints first, then switch.
            sp = [x0, y0, -1.5, 0.0]
            stream = Stream(g, position_sp(1, sp))
            try:
                g.wait_sim(0.3)
                assert g.command(176, 1, 6, 0) == 0
                hb = g.wait_mode(OFFBOARD)
                assert mavutil.mode_string_v10(hb) == "OFFBOARD"
                # --- a target 1.1 m away with a 90 deg turn, reached within 0.3 m.
                target = (x0 + 1.0, y0 + 0.5, -2.0)
                sp[:] = [*target, math.pi / 2]
                g.wait_at(target, tol=0.3)
                g.wait("ATTITUDE", lambda a: abs(a.yaw - math.pi / 2) < 0.05)
                g.wait_at(target, tol=0.1)
                pt = g.latest("POSITION_TARGET_LOCAL_NED")
                assert (pt.x, pt.y, pt.z) == pytest.approx(target, abs=1e-5)
                # --- BODY_NED velocity: 0.6 m/s forward = east at a 90 deg heading.
                p0 = g.latest("LOCAL_POSITION_NED")
                sp[:] = ["body", 0.6, 0.0, 0.0]
                p1 = g.wait(
                    "LOCAL_POSITION_NED",
                    lambda p: p.time_boot_ms >= p0.time_boot_ms + 2500,
                    timeout=30,
                )
                dx, dy, dz = p1.x - p0.x, p1.y - p0.y, p1.z - p0.z
                assert dy > 0.8, (dx, dy, dz)
                assert abs(dx) < 0.15 * dy and abs(dz) < 0.15
                assert p1.vy == pytest.approx(0.6, abs=0.15)
                # --- land with NAV_LAND (the stream may stop: setpoints only act in OFFBOARD).
                assert g.command(21, 0, 0, 0, NAN) == 0
            finally:
                stream.stop()
            g.wait_mode(LAND)
            g.wait("EXTENDED_SYS_STATE", lambda e: e.landed_state == LANDING)
            g.wait("EXTENDED_SYS_STATE", lambda e: e.landed_state == ON_GROUND, timeout=40)
            t_landed = g.text_with("Landing detected")[0]
            t_disarm = g.text_with("Auto-disarmed after landing", timeout=30)[0]
            assert 1.8 <= (t_disarm - t_landed) / 1000 <= 2.6  # COM_DISARM_LAND
            g.wait("HEARTBEAT", lambda h: not h.base_mode & ARMED)
            assert g.position()[2] == pytest.approx(0.0, abs=0.05)
            assert g.others == set()
        finally:
            g.close()
    assert s["proc"].returncode == 0 and "Traceback" not in s["stderr"]


@pytest.mark.timeout(150)
def test_two_vehicles_distinct_ids_flown_independently():
    with sitl(2, speed=2.0, extra=["--param", "COM_OF_LOSS_T=5"]) as s:
        g = [Link(s["api"], 1), Link(s["api"] + 1, 2)]
        try:
            for i, link in enumerate(g):
                hb = link.latest("HEARTBEAT")
                assert hb.get_srcSystem() == i + 1 and hb.get_srcComponent() == 1
                m, sysid = link.param_get("MAV_SYS_ID")
                assert m.param_type == M.MAV_PARAM_TYPE_INT32 and sysid == i + 1
            # per-vehicle parameters: different takeoff altitudes
            g[0].param_set("MIS_TAKEOFF_ALT", 1.0, M.MAV_PARAM_TYPE_REAL32)
            g[1].param_set("MIS_TAKEOFF_ALT", 1.6, M.MAV_PARAM_TYPE_REAL32)
            assert g[0].param_get("MIS_TAKEOFF_ALT")[1] == pytest.approx(1.0)
            # vehicle 1 only arms and takes off; vehicle 2 stays disarmed on the ground
            assert g[0].command(400, 1) == 0
            assert g[0].command(22, *[NAN] * 7) == 0
            x1, y1, _ = g[0].position()
            g[0].wait_at((x1, y1, -1.0), tol=0.1)
            hb2 = g[1].latest("HEARTBEAT")
            assert not hb2.base_mode & ARMED and hb2.custom_mode == HOLD
            x2, y2, z2 = g[1].position()
            assert z2 == pytest.approx(0.0, abs=0.02) and math.dist((x1, y1), (x2, y2)) > 1.0
            # now vehicle 2 takes off to its own altitude while vehicle 1 flies offboard
            assert g[1].command(400, 1) == 0
            assert g[1].command(22, *[NAN] * 7) == 0
            sp = [x1, y1, -1.0, 0.0]
            stream = Stream(g[0], position_sp(1, sp))
            try:
                g[0].wait_sim(0.3)
                assert g[0].command(176, 1, 6, 0) == 0
                g[0].wait_mode(OFFBOARD)
                target = (x1 + 0.6, y1 - 0.3, -1.3)
                sp[:] = [*target, 0.0]
                g[1].wait_at((x2, y2, -1.6), tol=0.1)
                g[0].wait_at(target, tol=0.1)
                assert g[1].latest("HEARTBEAT").custom_mode in (LOITER, (4 << 16) | (2 << 24))
                assert math.dist(g[1].position()[:2], (x2, y2)) < 0.1
                for link in g:
                    assert link.command(21, 0, 0, 0, NAN) == 0
            finally:
                stream.stop()
            for link in g:
                link.wait("EXTENDED_SYS_STATE", lambda e: e.landed_state == ON_GROUND, timeout=40)
            for i, link in enumerate(g):
                assert link.others == set(), f"link {i} saw other systems {link.others}"
        finally:
            for link in g:
                link.close()
    assert "Traceback" not in s["stderr"]
