"""Soak: the two-vehicle formation in real time for minutes, every stream at full rate.

    python benchmarks/bench_soak.py                 # 10 minutes (the figure we promise)
    python benchmarks/bench_soak.py --minutes 2     # a shorter soak
    python benchmarks/bench_soak.py --json --out soak-log

Real processes, as users run them: an MQTT broker (mavform.testing.broker: mosquitto or
amqtt), ``mavform sitl`` (two MOCAP-only vehicles, MOCAP at 50 Hz on the bus, the API
link at PX4's ONBOARD rates and the GCS link at the SITL's 50 Hz NORMAL rates, read
by a listener here), ``mavform leader`` flying the box lap after lap and ``mavform
follower`` 1 m behind, both with ``--all-streams`` (the vehicle's streams left at
their full default rates instead of only what the station uses).

Figures: each process's resident memory (VmRSS) sampled every 5 s; the growth from
the first sample after a 60 s warm-up (or a fifth of the run, if shorter) to the end,
and the least-squares slope over that span (target: flat, growth < 5 MB); the
stations' 50 Hz cycles that missed their deadline (started after the next one was
due) and the worst lateness; the simulator's largest lag behind the wall clock; the
GCS stream rate received; and that the formation ended landed, with no collision.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from mavform.testing.broker import Broker
from mavform.testing.sitl import _free_block

GROWTH_TARGET_MB = 5.0
BOX = ((0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (1.0, 1.0, -1.0), (0.0, 1.0, -1.0),
       (0.0, 1.0, -1.5), (1.0, 1.0, -1.5), (1.0, 0.0, -1.5), (0.0, 0.0, -1.5))
LAP_S = 52.0     # 7 m at 0.25 m/s + 8 holds of 3 s (the paper's box)


def soak_plan(path: Path, seconds: float) -> int:
    """A plan file flying the paper's box lap after lap for at least ``seconds``."""
    laps = max(1, math.ceil(seconds / LAP_S))
    lines = ['[plan]', 'name = "soak"', f'description = "the paper\'s box, {laps} laps"',
             "speed = 0.25", "hold = 3.0", ""]
    for _ in range(laps):
        for p in BOX:
            lines += ["[[waypoint]]", f"pos = [{p[0]}, {p[1]}, {p[2]}]", ""]
    lines += ["[[waypoint]]", "pos = [0.0, 0.0, -1.0]", "hold = 0.0", ""]
    path.write_text("\n".join(lines))
    return laps


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class GcsReader(threading.Thread):
    """Reads (and counts) everything the simulator sends on its GCS link."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        from pymavlink import mavutil

        self.c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250,
                                            source_component=190)
        self.count = 0
        self.stop = False

    def run(self):
        while not self.stop:
            try:
                m = self.c.recv_match(blocking=True, timeout=0.2)
            except OSError:
                return
            if m is not None:
                self.count += 1


def slope(ts, ys) -> float:
    n = len(ts)
    if n < 2:
        return 0.0
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / den if den else 0.0


def run(minutes: float, out: Path | None, progress) -> dict:
    seconds = minutes * 60.0
    work = Path(tempfile.mkdtemp(prefix="mavform-soak-"))
    log = out or (work / "log")
    plan = work / "soak.toml"
    laps = soak_plan(plan, seconds + 60.0)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    api, local, gcs_local, gcs = _free_block(2), _free_block(2), _free_block(2), _free_block(1)
    procs: dict[str, subprocess.Popen] = {}
    samples: dict[str, list] = {}
    t_start = time.time()
    result: dict = {"minutes": minutes, "laps_planned": laps}
    with Broker() as broker:
        sitl_cmd = [sys.executable, "-m", "sitl", "--vehicles", "2", "--vision", "external",
                    "--api-port", str(api), "--api-local-port", str(local),
                    "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local),
                    "--bus", broker.url, "--start=0,0", "--start=-1,0",
                    "--battery-mah", "100000", "--json"]
        reader = GcsReader(gcs)
        reader.start()
        procs["sitl"] = subprocess.Popen(sitl_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                         text=True, env=env)
        time.sleep(0.5)
        common = ["--bus", broker.url, "--plan", str(plan), "--log", str(log), "--quiet",
                  "--json", "--all-streams", "--connect-timeout", "30"]
        procs["leader"] = subprocess.Popen(
            [sys.executable, "-m", "mavform", "leader", "--connect", f"udpin://127.0.0.1:{api}",
             "--duration", str(seconds), *common],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        procs["follower"] = subprocess.Popen(
            [sys.executable, "-m", "mavform", "follower", "--connect",
             f"udpin://127.0.0.1:{api + 1}", *common],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        pids = {name: p.pid for name, p in procs.items()}
        if broker.proc is not None:
            pids["broker"] = broker.proc.pid
        gcs_counts = []
        try:
            while procs["leader"].poll() is None or procs["follower"].poll() is None:
                now = time.time() - t_start
                for name, pid in pids.items():
                    mb = rss_mb(pid)
                    if mb is not None:
                        samples.setdefault(name, []).append((now, mb))
                gcs_counts.append((now, reader.count))
                if progress:
                    progress(now, seconds)
                if now > seconds + 180:
                    break
                time.sleep(5.0)
            outs = {}
            for name in ("leader", "follower"):
                p = procs[name]
                try:
                    o, e = p.communicate(timeout=60)
                except subprocess.TimeoutExpired:
                    p.kill()
                    o, e = p.communicate()
                outs[name] = (p.returncode, o, e)
        finally:
            for name in ("leader", "follower"):
                if procs[name].poll() is None:
                    procs[name].kill()
            procs["sitl"].terminate()
            try:
                so, _ = procs["sitl"].communicate(timeout=20)
            except subprocess.TimeoutExpired:
                procs["sitl"].kill()
                so, _ = procs["sitl"].communicate()
            reader.stop = True
    wall = time.time() - t_start
    warm = min(60.0, 0.2 * seconds)
    mem = {}
    for name, ss in samples.items():
        after = [(t, m) for t, m in ss if t >= warm]
        if len(after) < 2:
            continue
        mem[name] = {"rss_start_mb": round(after[0][1], 2), "rss_end_mb": round(after[-1][1], 2),
                     "rss_max_mb": round(max(m for _, m in ss), 2),
                     "growth_mb": round(after[-1][1] - after[0][1], 2),
                     "slope_mb_per_min": round(60.0 * slope([t for t, _ in after],
                                                            [m for _, m in after]), 3)}
    stations = {}
    for name, (rc, o, e) in outs.items():
        try:
            d = json.loads(o)
        except json.JSONDecodeError:
            d = {"error": (e or "").strip().splitlines()[-1:] or ["no output"]}
        d["returncode"] = rc
        stations[name] = {k: d.get(k) for k in ("returncode", "phase", "cycles", "missed_deadlines",
                                                "max_late_ms", "vision_sent", "setpoints_sent",
                                                "failsafes", "error")}
    try:
        sim = json.loads(so)
    except json.JSONDecodeError:
        sim = {}
    rate = None
    flying = [(t, c) for t, c in gcs_counts if warm <= t <= seconds]
    if len(flying) >= 2:
        rate = (flying[-1][1] - flying[0][1]) / (flying[-1][0] - flying[0][0])
    result.update({
        "wall_s": round(wall, 1), "memory": mem, "stations": stations,
        "sim_max_lag_ms": round(1e3 * sim.get("udp", {}).get("max_lag_s", math.nan), 2),
        "sim_datagrams": {"rx": sim.get("udp", {}).get("rx"), "tx": sim.get("udp", {}).get("tx")},
        "gcs_msgs_per_s": None if rate is None else round(rate, 1),
        "collisions": len(sim.get("crashes", [])) if sim else None,
        "vehicles": [{k: v.get(k) for k in ("sysid", "armed", "landed", "crashed", "battery")}
                     for v in sim.get("vehicles", [])],
        "max_growth_mb": max((m["growth_mb"] for m in mem.values()), default=None),
        "target_growth_mb": GROWTH_TARGET_MB,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "log": str(log) if out else None,
    })
    result["memory_ok"] = result["max_growth_mb"] is not None and \
        result["max_growth_mb"] < GROWTH_TARGET_MB
    if out is None:
        shutil.rmtree(work, ignore_errors=True)
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="flight time (default 10)")
    p.add_argument("--out", metavar="DIR", help="keep the flight log here")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = p.parse_args(argv)
    if not args.minutes > 0:
        print("bench_soak: error: --minutes must be > 0", file=sys.stderr)
        return 2

    def progress(t, total):
        print(f"\rsoak {t:6.0f} / {total:.0f} s", end="", file=sys.stderr, flush=True)

    r = run(args.minutes, Path(args.out) if args.out else None, progress)
    print(file=sys.stderr)
    if args.json:
        print(json.dumps(r))
        return 0 if r["memory_ok"] else 1
    print(f"soak: {r['minutes']:g} min of formation flight in real time ({r['machine']})")
    print(f"{'process':<10} {'RSS start':>10} {'RSS end':>10} {'growth':>9} {'slope':>12}")
    for name, m in r["memory"].items():
        print(f"{name:<10} {m['rss_start_mb']:>8.1f} MB {m['rss_end_mb']:>8.1f} MB "
              f"{m['growth_mb']:>+7.2f} MB {m['slope_mb_per_min']:>+8.3f} MB/min")
    for name, s in r["stations"].items():
        print(f"{name}: {s['phase']}, {s['cycles']} cycles at 50 Hz, {s['missed_deadlines']} missed "
              f"deadlines, worst {s['max_late_ms']} ms late; failsafes {s['failsafes']}")
    print(f"simulator: max lag {r['sim_max_lag_ms']} ms; GCS link {r['gcs_msgs_per_s']} msg/s; "
          f"collisions {r['collisions']}; vehicles {r['vehicles']}")
    print(f"memory growth {r['max_growth_mb']} MB (target < {GROWTH_TARGET_MB:g} MB): "
          f"{'OK' if r['memory_ok'] else 'NOT MET'}")
    return 0 if r["memory_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
