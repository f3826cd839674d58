"""A real-time ground station's latency and setpoint stream, measured on the wire.

    python benchmarks/bench_station.py              # 20 s, table
    python benchmarks/bench_station.py --duration 10 --json

Three real pieces: an MQTT broker process (mosquitto, else amqtt), a
``mavform leader`` process (the real-time station), and this script, which plays
the MOCAP system (publishes frames on the broker at 50 Hz, ``t_capture`` = the
publish instant) and the vehicle (a UDP endpoint that answers like PX4: HEARTBEAT,
SYS_STATUS armable, COMMAND_ACK, OFFBOARD and ARMED once asked). The station goes
connect -> preflight -> arming -> takeoff and streams shaped setpoints (the fake
MOCAP body stays on the floor, so it keeps climbing) until ``--duration`` makes it
land.

Every datagram the station sends is time-stamped by the kernel on arrival
(SO_TIMESTAMPNS), so the figures do not include this script's own scheduling:

* **latency**: VISION_POSITION_ESTIMATE arrival minus its frame's ``t_capture``
  (carried in the message's ``usec``): bus hop, station loop, encode, UDP;
* **setpoint stream**: SET_POSITION_TARGET_LOCAL_NED rate and the jitter of the
  inter-arrival times (target 50 Hz, the station's cycle).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as M

OFFBOARD = 6 << 16
POSCTL = 3 << 16
#: Linux SO_TIMESTAMPNS (kernel receive time, struct timespec); Python does not name it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
TARGETS = {"latency_p50_ms": (2.0, "le"), "latency_p99_ms": (10.0, "le"),
           "setpoint_rate_hz": (49.5, "ge"), "setpoint_jitter_ms": (2.0, "le")}


def _pct(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, int(round(q / 100.0 * (len(xs) - 1)))))
    return xs[k]


class FakeVehicle:
    """A PX4-like MAVLink endpoint just good enough for a ground station to fly it."""

    def __init__(self, station_port: int, sysid: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.kernel_stamps = False
        if SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_stamps = True
            except OSError:
                pass
        self.dest = ("127.0.0.1", station_port)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = M.MAVLink(None)
        self.parser.robust_parsing = True
        self.mode = POSCTL
        self.armed = False
        self.disarm_at = None
        self.vision: list[tuple[float, float]] = []     # (arrival, t_capture)
        self.setpoints: list[float] = []                 # arrival times
        self.stop = False

    def send(self, msg) -> None:
        try:
            self.sock.sendto(msg.pack(self.mav), self.dest)
        except OSError:
            pass                                          # station not bound yet
        self.mav.seq = (self.mav.seq + 1) & 0xFF

    def telemetry(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, 12, base, self.mode, 4, 3))
        health = (1 << 28) | 0xFFFF
        self.send(M.MAVLink_sys_status_message(health, health, health, 500, 12000, -1, -1,
                                               0, 0, 0, 0, 0, 0))
        self.send(M.MAVLink_extended_sys_state_message(0, 2 if self.armed else 1))

    def handle(self, m, t_arrival: float) -> None:
        kind = m.get_type()
        if kind == "VISION_POSITION_ESTIMATE":
            self.vision.append((t_arrival, m.usec * 1e-6))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.setpoints.append(t_arrival)
        elif kind == "COMMAND_LONG":
            if m.command == 176:
                self.mode = (int(m.param2) << 16) | (int(m.param3) << 24)
            elif m.command == 400:
                self.armed = m.param1 > 0.5
            elif m.command == 21:
                self.disarm_at = time.monotonic() + 1.0
            self.send(M.MAVLink_command_ack_message(m.command, 0, 0, 0, m.get_srcSystem(),
                                                    m.get_srcComponent()))

    def run(self) -> None:
        next_tel = 0.0
        while not self.stop:
            now = time.monotonic()
            if now >= next_tel:
                self.telemetry()
                next_tel = now + 0.2
            if self.disarm_at is not None and now >= self.disarm_at:
                self.armed, self.disarm_at = False, None
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            while True:
                try:
                    data, anc, _, _ = self.sock.recvmsg(65535, 256, socket.MSG_DONTWAIT)
                except (BlockingIOError, InterruptedError):
                    break
                t_arr = time.time()
                for level, typ, cdata in anc:
                    if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS:
                        sec, nsec = struct.unpack("qq", cdata[:16])
                        t_arr = sec + nsec * 1e-9
                try:
                    msgs = self.parser.parse_buffer(data) or []
                except Exception:
                    continue
                for m in msgs:
                    if m.get_type() != "BAD_DATA":
                        self.handle(m, t_arr)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(duration: float = 20.0, rate_hz: float = 50.0) -> dict:
    """Run broker, station and fake MOCAP/vehicle for ``duration`` s; the figures."""
    from mavform.bus import MqttBus
    from mavform.core.frames import MocapFrame, RigidBody
    from mavform.testing.broker import Broker

    port = _free_udp_port()
    with Broker() as broker, tempfile.TemporaryDirectory() as tmp:
        veh = FakeVehicle(port)
        th = threading.Thread(target=veh.run, daemon=True)
        th.start()
        cmd = [sys.executable, "-m", "mavform", "leader", "--connect", f"udpin://127.0.0.1:{port}",
               "--bus", broker.url, "--plan", "hover", "--log", str(Path(tmp) / "log"),
               "--quiet", "--json", "--connect-timeout", str(duration + 30),
               "--duration", str(duration)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        bus = MqttBus(broker.url, connect_timeout=10.0)
        try:
            period = 1.0 / rate_hz
            t0 = time.monotonic()
            k = 0
            end = t0 + duration + 8.0
            while time.monotonic() < end and proc.poll() is None:
                k += 1
                due = t0 + k * period
                dt = due - time.monotonic()
                if dt > 0:
                    time.sleep(dt)
                bodies = {1: RigidBody(1, (0.5, 0.5, 0.0)), 2: RigidBody(2, (-0.5, 0.5, 0.0))}
                bus.publish_frame(MocapFrame(seq=k, t_capture=time.time(), bodies=bodies))
            try:
                out, err = proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
        finally:
            bus.close()
            veh.stop = True
            th.join(2)
            if proc.poll() is None:
                proc.kill()
    try:
        summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    except (json.JSONDecodeError, IndexError):
        summary = {}
    lat = [(a - c) * 1e3 for a, c in veh.vision]
    lat = lat[len(lat) // 10:]                      # skip the start-up second(s)
    sp = veh.setpoints
    gaps = [(b - a) * 1e3 for a, b in zip(sp, sp[1:])]
    gaps = gaps[5:-5] if len(gaps) > 20 else gaps
    span = (sp[-6] - sp[5]) if len(sp) > 20 else float("nan")
    return {
        "vision_messages": len(veh.vision),
        "latency_p50_ms": _pct(lat, 50), "latency_p99_ms": _pct(lat, 99),
        "latency_max_ms": max(lat) if lat else float("nan"),
        "setpoints": len(sp),
        "setpoint_rate_hz": (len(sp) - 11) / span if len(sp) > 20 else float("nan"),
        "setpoint_jitter_ms": statistics.pstdev(gaps) if len(gaps) > 2 else float("nan"),
        "setpoint_gap_p99_ms": _pct(gaps, 99), "setpoint_gap_max_ms": max(gaps) if gaps else 0,
        "kernel_timestamps": veh.kernel_stamps,
        "station_phase": summary.get("phase"), "station_missed_deadlines":
            summary.get("missed_deadlines"), "station_rc": proc.returncode,
        "station_stderr": (err or "")[-400:] if proc.returncode not in (0, None) else "",
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of flight")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = measure(a.duration)
    res["load"] = os.getloadavg()
    if a.json:
        print(json.dumps(res))
        return 0
    for k, v in res.items():
        t = TARGETS.get(k)
        print(f"{k:28s} {v}" + (f"   target {'<=' if t[1] == 'le' else '>='} {t[0]}" if t else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
