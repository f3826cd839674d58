"""MOCAP sources: axis conventions, body mapping, recording/replay, the simulator adapter, the CLI."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavform.bus import Kind, MqttBus
from mavform.core.frames import MocapFrame, RigidBody
from mavform.mocap import (
    AXES,
    FrameRecorder,
    MocapSourceError,
    MotionCaptureSource,
    ReplayFormatError,
    ReplaySource,
    SimulatedSource,
    axes_matrix,
    body_axes_matrix,
    body_correction,
    read_frame_log,
    to_ned,
)
from mavform.testing.broker import broker_fixture, free_port

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

broker = broker_fixture()
ROOT = Path(__file__).resolve().parents[1]
S45 = math.sin(math.pi / 4)


# ----------------------------------------------------------------------------------------
# Fakes shaped like motioncapture's Python objects
# ----------------------------------------------------------------------------------------


class FakeQuat:
    """motioncapture.Quaternion: read-only w, x, y, z."""

    def __init__(self, w, x, y, z):
        self.w, self.x, self.y, self.z = w, x, y, z


class FakeBody:
    """motioncapture.RigidBody: name, position (numpy (3,) float32), rotation."""

    def __init__(self, name, pos, quat_wxyz):
        self.name = name
        self.position = np.array(pos, dtype=np.float32)
        self.rotation = FakeQuat(*quat_wxyz)


class FakeMocap:
    """motioncapture.MotionCapture: waitForNextFrame() blocks, rigidBodies is a name -> body dict."""

    def __init__(self, bodies, period=0.01):
        self.bodies = bodies
        self.period = period
        self.n = 0

    def waitForNextFrame(self):
        time.sleep(self.period)
        self.n += 1

    @property
    def rigidBodies(self):
        return {b.name: b for b in self.bodies}


def rotm(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def source(axes="z-up", **kw):
    return MotionCaptureSource("optitrack", "10.0.0.5", axes=axes, connection=FakeMocap([]), **kw)


# ----------------------------------------------------------------------------------------
# Axis conventions: known poses in, NED out
# ----------------------------------------------------------------------------------------


def test_z_up_known_pose():
    # 1 m forward, 2 m left, 3 m up; turned 90 deg left (about +z up)
    src = source("z-up")
    f = src.convert({"uav1": FakeBody("uav1", (1.0, 2.0, 3.0), (S45, 0.0, 0.0, S45))}, t_capture=5.0)
    b = f.bodies[1]
    assert b.pos == pytest.approx((1.0, -2.0, -3.0), abs=1e-6)  # north 1, west 2, up 3
    assert b.quat == pytest.approx((S45, 0.0, 0.0, -S45), abs=1e-6)
    assert b.yaw == pytest.approx(-math.pi / 2, abs=1e-6)  # facing west
    assert b.is_valid() and f.t_capture == 5.0


def test_y_up_optitrack_known_pose():
    # Motive y-up: x forward, y up, z right. 1 m forward, 2 m up, 3 m right; turned 90 deg left (+y)
    src = source("y-up")
    f = src.convert({"1": FakeBody("1", (1.0, 2.0, 3.0), (S45, 0.0, S45, 0.0))}, t_capture=0.0)
    b = f.bodies[1]
    assert b.pos == pytest.approx((1.0, 3.0, -2.0), abs=1e-6)  # north 1, east 3, 2 m above the floor
    assert b.quat == pytest.approx((S45, 0.0, 0.0, -S45), abs=1e-6)
    assert b.yaw == pytest.approx(-math.pi / 2, abs=1e-6)
    # nose up 30 deg in Motive: rotation about its z (right) axis by +30 deg -> pitch +30 deg in NED
    a = math.radians(30)
    f = src.convert({"1": FakeBody("1", (0, 0, 0), (math.cos(a / 2), 0, 0, math.sin(a / 2)))}, 0.0)
    r = rotm(f.bodies[1].quat)
    assert math.asin(-r[2, 0]) == pytest.approx(a, abs=1e-6)  # ZYX pitch


def test_enu_known_pose():
    src = source("enu")
    f = src.convert({"2": FakeBody("2", (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))}, 0.0)
    assert f.bodies[2].pos == pytest.approx((2.0, 1.0, -3.0), abs=1e-6)
    # ENU identity = body defined facing the world's +x (east), FLU axes: yaw +90 deg in NED
    assert f.bodies[2].yaw == pytest.approx(math.pi / 2, abs=1e-6)
    assert f.bodies[2].quat == pytest.approx((S45, 0.0, 0.0, S45), abs=1e-6)
    # facing north in ENU = turned +90 deg about up: yaw 0 in NED; nose-up pitch stays nose-up
    a = math.radians(20)
    q_north = (S45, 0.0, 0.0, S45)
    q_pitch_up = (math.cos(-a / 2), 0.0, math.sin(-a / 2), 0.0)  # FLU: nose up = negative about +y (left)
    w1, x1, y1, z1 = q_north
    w2, x2, y2, z2 = q_pitch_up
    q = (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)
    f = src.convert({"2": FakeBody("2", (0, 0, 0), q)}, 0.0)
    r = rotm(f.bodies[2].quat)
    assert f.bodies[2].yaw == pytest.approx(0.0, abs=1e-6)
    assert math.asin(-r[2, 0]) == pytest.approx(a, abs=1e-6)


@pytest.mark.parametrize("axes", sorted(AXES))
def test_attitude_conversion_is_c_r_bt(axes):
    """R_NED<-FRD = C R_sys B^T for random poses, through the source as used."""
    rng = np.random.default_rng(1)
    c = np.array(axes_matrix(axes))
    bm = np.array(body_axes_matrix(axes))
    for m in (c, bm):
        assert np.allclose(m @ m.T, np.eye(3)) and np.linalg.det(m) == pytest.approx(1.0)
    src = source(axes)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.normal(size=3)
        pn, qn = to_ned(c, p, q, body=body_correction(axes_matrix(axes), body_axes_matrix(axes)))
        assert np.allclose(pn, c @ p)
        assert np.allclose(rotm(qn), c @ rotm(q) @ bm.T, atol=1e-12)
        f = src.convert({"1": FakeBody("1", p, q)}, 0.0)
        assert np.allclose(rotm(f.bodies[1].quat), c @ rotm(q) @ bm.T, atol=1e-6)  # float32 input


def test_custom_axes_must_be_a_rotation():
    assert axes_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1]]) == AXES["enu"]
    with pytest.raises(ValueError, match="reflection"):
        axes_matrix([[1, 0, 0], [0, 1, 0], [0, 0, -1]])
    with pytest.raises(ValueError, match="orthonormal"):
        axes_matrix([[2, 0, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(ValueError, match="unknown axis convention"):
        axes_matrix("x-down")


# ----------------------------------------------------------------------------------------
# Body mapping and validity
# ----------------------------------------------------------------------------------------


def test_body_names_map_to_ids():
    src = source(body_map={"leader": 1, "follower": 2})
    bodies = {n: FakeBody(n, (0, 0, 1), (1, 0, 0, 0)) for n in ("leader", "follower", "cf7", "12", "wand")}
    f = src.convert(bodies, 0.0)
    assert sorted(f.bodies) == [1, 2, 7, 12]  # "wand" has no id: ignored


def test_body_filter_and_clashes():
    src = source(bodies=[1, 2], body_map={"a": 1})
    bodies = {n: FakeBody(n, (0, 0, 1), (1, 0, 0, 0)) for n in ("a", "uav1", "uav2", "uav3")}
    f = src.convert(bodies, 0.0)
    assert sorted(f.bodies) == [2]  # "a" and "uav1" both claim id 1: both dropped; 3 filtered out


def test_untracked_and_renormalised_bodies():
    src = source()
    bodies = {
        "1": FakeBody("1", (float("nan"),) * 3, (1, 0, 0, 0)),  # lost: NaN position
        "2": FakeBody("2", (0, 0, 1), (0.5, 0.0, 0.0, 0.0)),  # quaternion far from unit
        "3": FakeBody("3", (0, 0, 1), (1.004, 0.0, 0.0, 0.0)),  # float32 noise: renormalised
    }
    f = src.convert(bodies, 0.0)
    assert not f.bodies[1].tracked and f.body(1) is None
    assert not f.bodies[2].tracked
    assert f.bodies[3].tracked and f.bodies[3].quat == pytest.approx((1, 0, 0, 0))
    assert [src.convert({}, 0.0).seq for _ in range(2)] == [1, 2]  # sequence numbers count up


def test_motioncapture_source_reads_frames_from_a_connection():
    conn = FakeMocap([FakeBody("uav1", (1, 2, 3), (1, 0, 0, 0))], period=0.01)
    src = MotionCaptureSource("vicon", "host", connection=conn, latency=0.005, clock=time.monotonic)
    try:
        t0 = time.monotonic()
        frames = [src.read(timeout=1.0) for _ in range(5)]
        assert all(f is not None for f in frames)
        assert [f.seq for f in frames] == sorted(f.seq for f in frames)
        assert all(t0 - 0.01 < f.t_capture < time.monotonic() for f in frames)
        assert frames[-1].bodies[1].pos == pytest.approx((1, -2, -3))
    finally:
        src.close()


def test_motioncapture_connection_errors_are_one_line():
    class Broken(FakeMocap):
        def waitForNextFrame(self):
            raise RuntimeError("socket closed")

    src = MotionCaptureSource("vicon", "host", connection=Broken([]))
    with pytest.raises(MocapSourceError, match="vicon:host: socket closed"):
        src.read(timeout=1.0)
    with pytest.raises(MocapSourceError, match="socket closed"):  # and stays failed
        src.read(timeout=0.1)


def test_missing_motioncapture_package_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "motioncapture", None)  # import fails
    with pytest.raises(MocapSourceError) as e:
        MotionCaptureSource("optitrack", "10.0.0.5")
    assert "pip install 'mavform[mocap]'" in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------
# Recording and replay
# ----------------------------------------------------------------------------------------


def recorded(tmp_path, times, name="log.jsonl"):
    path = tmp_path / name
    with FrameRecorder(path, source="test") as rec:
        for i, t in enumerate(times):
            rec.write(MocapFrame(i, t, {1: RigidBody(1, (0.01 * i, 0.0, -1.0)),
                                        2: RigidBody(2, (1.0, 1.0, -1.0), tracked=False)}))
    return path


def test_recorder_and_reader_round_trip(tmp_path):
    times = [100.0, 100.02, 100.045, 100.06, 100.2]
    path = recorded(tmp_path, times)
    header, frames = read_frame_log(path)
    assert header["format"] == "mavform-frames" and header["source"] == "test"
    assert [f.t_capture for f in frames] == times
    assert frames[3].bodies[1].pos == pytest.approx((0.03, 0.0, -1.0)) and not frames[3].bodies[2].tracked


def test_recorder_flushes_within_a_second(tmp_path):
    path = tmp_path / "live.jsonl"
    rec = FrameRecorder(path, flush_interval=1.0)
    try:
        rec.write(MocapFrame(0, 1.0, {1: RigidBody(1, (0.0, 0.0, -1.0))}))
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline and len(path.read_text().splitlines()) < 2:
            time.sleep(0.05)
        assert len(path.read_text().splitlines()) == 2  # header + the frame, before close
    finally:
        rec.close()


class FakeClock:
    def __init__(self, t=1000.0):
        self.t = t
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt


@pytest.mark.parametrize("speed", [1.0, 2.0, 0.5])
def test_replay_reproduces_recorded_timing(tmp_path, speed):
    times = [50.0, 50.02, 50.041, 50.06, 50.5, 50.52]
    path = recorded(tmp_path, times)
    clk = FakeClock()
    src = ReplaySource(path, speed=speed, clock=clk, sleep=clk.sleep)
    out = list(src.frames())
    gaps = np.diff([f.t_capture for f in out])
    assert gaps == pytest.approx(np.diff(times) / speed, abs=1e-9)
    assert out[0].t_capture == 1000.0  # restamped on the playback clock
    assert sum(clk.sleeps) == pytest.approx((times[-1] - times[0]) / speed)
    kept = list(ReplaySource(path, speed=speed, restamp=False, clock=clk, sleep=clk.sleep).frames())
    assert [f.t_capture for f in kept] == times


def test_replay_in_real_time(tmp_path):
    times = [10.0 + 0.02 * i for i in range(26)]  # 0.5 s at 50 Hz
    path = recorded(tmp_path, times)
    src = ReplaySource(path, speed=2.0)
    t0 = time.time()
    arrivals = [(time.time(), f) for f in src.frames()]
    assert time.time() - t0 == pytest.approx(0.25, abs=0.05)
    lag = [ta - f.t_capture for ta, f in arrivals]  # emitted when due
    assert max(lag) < 0.02 and min(lag) > -0.001


def test_replay_step_loop_and_filter(tmp_path):
    path = recorded(tmp_path, [0.0, 0.1, 0.2])
    src = ReplaySource(path, loop=True, bodies=[1])
    assert [f.seq for f in src.step(5.0)] == [0]
    assert [f.seq for f in src.step(5.15)] == [1]
    got = src.step(5.55)  # a lap lasts the span + one mean gap: 0.3 s
    assert [f.seq for f in got] == [2, 3, 4, 5]  # second lap continues the numbering
    assert [f.t_capture for f in got] == pytest.approx([5.2, 5.3, 5.4, 5.5])
    assert all(list(f.bodies) == [1] for f in got)
    once = ReplaySource(path)
    once.step(0.0)
    once.step(1.0)
    assert once.done


@pytest.mark.parametrize("lines, match", [
    (['{"v":1,"k":"header","format":"mavform-frames"}', '{"v":1,"k":"frame","seq":0,"tc":1.0,"b":[]}',
      '{"v":1,"k":"frame","seq":1,"tc":'], r"log\.jsonl:3: not a JSON object"),
    (['{"v":1,"k":"frame","seq":0,"tc":1.0,"b":[]}'], r"log\.jsonl:1: not a mavform frame log"),
    (['{"v":1,"k":"header","format":"mavform-frames"}', '{"v":1,"k":"frame","seq":0,"tc":2.0,"b":[]}',
      '', '{"v":1,"k":"frame","seq":1,"tc":1.0,"b":[]}'], r"log\.jsonl:4: capture time .* goes back"),
    (['{"v":1,"k":"header","format":"mavform-frames"}', '{"v":1,"k":"frame","seq":0,"tc":1.0,"b":[[1,2]]}'],
     r"log\.jsonl:2: bad frame"),
    (['{"v":1,"k":"header","format":"mavform-frames"}', '{"v":1,"k":"frame","seq":0,"tc":NaN,"b":[]}'],
     r"log\.jsonl:2: not a JSON object \(JSON constant NaN\)"),
    (['{"v":1,"k":"header","format":"mavform-frames"}'], r"log\.jsonl: no frames"),
    ([], r"log\.jsonl:1: empty file"),
])
def test_corrupt_logs_name_file_and_line(tmp_path, lines, match):
    path = tmp_path / "log.jsonl"
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    with pytest.raises(ReplayFormatError, match=match) as e:
        ReplaySource(path)
    assert "\n" not in str(e.value)


def test_replay_rejects_bad_arguments(tmp_path):
    with pytest.raises(MocapSourceError, match="no such file"):
        ReplaySource(tmp_path / "missing.jsonl")
    (tmp_path / "bin.jsonl").write_bytes(b'{"v":1,"k":"header","format":"mavform-frames"}\n\xff\xfe\n')
    with pytest.raises(ReplayFormatError, match=r"bin\.jsonl:2: not UTF-8"):
        ReplaySource(tmp_path / "bin.jsonl")
    path = recorded(tmp_path, [0.0, 0.1])
    for bad in (0, -1.0, float("nan"), "fast"):
        with pytest.raises(ValueError, match="replay speed"):
            ReplaySource(path, speed=bad)


# ----------------------------------------------------------------------------------------
# Simulator adapter (duck-typed: anything with step(t) -> list[MocapFrame])
# ----------------------------------------------------------------------------------------


class FakeMocapSystem:
    """Shaped like sitl.sensors.MocapSystem: 50 Hz frames with a 5 ms latency."""

    def __init__(self):
        self.next_t = 0.0
        self.seq = 0

    def step(self, t):
        out = []
        while self.next_t <= t + 1e-12:
            tc = self.next_t
            out.append(MocapFrame(self.seq, tc, {1: RigidBody(1, (tc, 0.0, -1.0)), 2: RigidBody(2, (0.0, tc, -1.0))},
                                  t_received=tc + 0.005))
            self.seq += 1
            self.next_t = round(self.next_t + 0.02, 9)
        return out


def test_simulated_source_passes_frames_through():
    sim = SimulatedSource(FakeMocapSystem(), bodies=[2])
    got = []
    for k in range(101):  # 1 kHz for 0.1 s
        got += sim.step(k * 0.001)
    assert [f.seq for f in got] == [0, 1, 2, 3, 4, 5]
    assert all(list(f.bodies) == [2] for f in got) and got[1].t_received == pytest.approx(0.025)


def test_simulated_source_refuses_garbage_without_raising():
    class Bad:
        def __init__(self):
            self.k = 0

        def step(self, t):
            self.k += 1
            if self.k == 1:
                raise ZeroDivisionError("model bug")
            if self.k == 2:
                return [object(), MocapFrame(0, t)]
            return 42

    sim = SimulatedSource(Bad())
    assert sim.step(0.0) == []
    assert [f.seq for f in sim.step(0.1)] == [0]
    assert sim.step(0.2) == [] and sim.rejected == 3
    with pytest.raises(TypeError, match="step"):
        SimulatedSource(object())


def test_simulated_source_in_real_time_is_on_the_clock():
    clk = FakeClock(500.0)
    sim = SimulatedSource(FakeMocapSystem(), rate=100.0, clock=clk, sleep=clk.sleep)
    it = sim.frames()
    got = [next(it) for _ in range(3)]
    assert [f.t_capture for f in got] == pytest.approx([500.0, 500.02, 500.04])


# ----------------------------------------------------------------------------------------
# mavform mocap
# ----------------------------------------------------------------------------------------

# only this sub-command is registered, so these tests do not depend on the others
RUN = ("import sys; import mavform.cli as c; "
       "c.COMMANDS = tuple(x for x in c.COMMANDS if x.name == 'mocap'); "
       "sys.exit(c.main(sys.argv[1:]))")


def mavform_mocap(*args, timeout=60):
    return subprocess.run([sys.executable, "-c", RUN, "mocap", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, check=False)


def test_cli_replays_a_log_onto_mqtt(tmp_path, broker):
    path = recorded(tmp_path, [0.02 * i for i in range(25)])
    rx = MqttBus(broker.url, fleet="lab")
    try:
        sub = rx.subscribe(Kind.FRAME)
        r = mavform_mocap("--source", f"replay:{path}", "--speed", "2", "--bus", broker.url,
                          "--fleet", "lab", "--bodies", "1", "--json", "--record", str(tmp_path / "out.jsonl"))
        assert r.returncode == 0, r.stderr
        summary = json.loads(r.stdout)
        assert summary["frames"] == 25 and summary["bodies"] == {"1": {"frames": 25, "tracked": 25}}
        got = []
        deadline = time.monotonic() + 3
        while len(got) < 25 and time.monotonic() < deadline:
            got += sub.wait(0.1)
        assert [f.seq for f in got] == list(range(25)) and all(list(f.bodies) == [1] for f in got)
        gaps = np.diff([f.t_capture for f in got])
        assert gaps == pytest.approx(0.01, abs=5e-6)  # capture times travel with 1 us resolution
        assert len(read_frame_log(tmp_path / "out.jsonl")[1]) == 25
    finally:
        rx.close()


@pytest.mark.parametrize("args, match", [
    (["--source", "bogus:thing"], "bad --source 'bogus:thing'"),
    (["--source", "replay:/nonexistent/x.jsonl"], "no such file"),
    (["--source", "sim"], "mavform sitl"),
    (["--source", "motioncapture:optitrack"], "motioncapture:SYSTEM:HOST"),
    (["--source", "replay:x.jsonl", "--bus", "mqtt://host:notaport"], None),
])
def test_cli_bad_sources_are_one_line_errors(tmp_path, args, match):
    r = mavform_mocap(*args, "--bus", "inproc") if "--bus" not in args else mavform_mocap(*args)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mavform mocap: error:"), r.stderr
    if match:
        assert match in lines[0]


def test_cli_unreachable_broker_is_a_one_line_error(tmp_path):
    path = recorded(tmp_path, [0.0, 0.02])
    port = free_port()
    r = mavform_mocap("--source", f"replay:{path}", "--bus", f"mqtt://127.0.0.1:{port}",
                      "--connect-timeout", "0.5")
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot reach the MQTT broker at 127.0.0.1:{port}" in lines[0], r.stderr


def test_cli_dry_run_and_duration(tmp_path):
    path = recorded(tmp_path, [0.02 * i for i in range(500)])  # 10 s
    t0 = time.monotonic()
    r = mavform_mocap("--source", f"replay:{path}", "--bus", "inproc", "--duration", "0.5", "--json")
    assert r.returncode == 0, r.stderr
    assert time.monotonic() - t0 < 8
    s = json.loads(r.stdout)
    assert 15 <= s["frames"] <= 30 and s["bus"] == "inproc (dry run)"


def test_cli_ctrl_c_exits_cleanly(tmp_path, broker):
    path = recorded(tmp_path, [0.02 * i for i in range(3000)])  # 60 s
    p = subprocess.Popen([sys.executable, "-c", RUN, "mocap", "--source", f"replay:{path}", "--bus", broker.url],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        time.sleep(2.0)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "Traceback" not in err and "(interrupted)" in err and "frames" in err
