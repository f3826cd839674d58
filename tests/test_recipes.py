"""The multi-process recipes of docs/real-time.md, run as written.

Each ```sh block there that starts with ``# recipe: NAME`` is read from the file and
run by bash, as a user's shell would run it, on a loopback of its own (the recipes
use the default ports: 1883, 14540 + i, ...; see tests/netns.py), in a fresh folder
with the repository's ``examples/``, and with ``mavform`` on PATH as this
interpreter's ``python -m mavform``. The flight log the stations write is then
checked: MOCAP at every station in flight at >= MIN_RATE_HZ, every station done, the
followers in their slots.

The rate is the frames a station took per second in flight (the log's ``mocap_n``):
the issue's 49 Hz. (Counted as distinct frames in the station's log, as before the
count existed, two frames that came in one cycle read as one, and the same flights
read 48.2-48.9 Hz inside the suite.) A broker without ``set_tcp_nodelay`` delivers
31 Hz. The measured figures are printed, recorded as the test's properties (in a
``--junitxml`` report) and quoted in docs/real-time.md.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from netns import Loopback, kill_group

from mavform.analysis.metrics import analyse_folder
from mavform.testing.broker import mosquitto_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the repository
DOC = Path(ROOT) / "docs" / "real-time.md"

pytestmark = [pytest.mark.skipif(mosquitto_path() is None, reason="needs mosquitto"),
              pytest.mark.realtime]      # wall-clock processes: one at a time (conftest)


def recipe(name: str) -> str:
    """The ```sh block of docs/real-time.md that begins with ``# recipe: NAME``."""
    blocks = re.findall(r"^```sh\n(.*?)^```", DOC.read_text(), re.S | re.M)
    found = [b for b in blocks if b.startswith(f"# recipe: {name}\n")]
    assert len(found) == 1, f"docs/real-time.md: {len(found)} blocks '# recipe: {name}'"
    return found[0]


def run_recipe(name: str, folder: Path, timeout: float, tcp=(1883,), udp=()) -> str:
    """Run the recipe in ``folder``; its output (stdout and stderr, interleaved)."""
    (folder / "examples").symlink_to(Path(ROOT) / "examples")
    bindir = folder / "bin"
    bindir.mkdir()
    shim = bindir / "mavform"
    shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m mavform "$@"\n')
    shim.chmod(0o755)
    script = folder / f"{name}.sh"
    script.write_text(recipe(name))
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "PATH": os.pathsep.join([str(bindir), os.path.dirname(mosquitto_path()),
                                    os.environ.get("PATH", "")]),
           "PYTHONPATH": os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")]))}
    out_path = folder / "output.txt"
    with Loopback(tcp=tcp, udp=udp) as net, open(out_path, "w") as out:
        proc = subprocess.Popen(net.wrap(["bash", str(script)]), cwd=folder, env=env,
                                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
        finally:
            timed_out = proc.poll() is None
            kill_group(proc)
    text = out_path.read_text(errors="replace")
    assert not timed_out, f"recipe {name} still running after {timeout:g} s:\n{text[-3000:]}"
    return text


#: The least MOCAP rate (Hz) a station may see in flight (see the module docstring).
MIN_RATE_HZ = 49.0


def flight_rate(s) -> float:
    """MOCAP frames a station took per second while its vehicle flew (takeoff to
    touchdown; the log's frame count ``mocap_n``, which counts two frames that came in
    one cycle as two): the rate the formation flies on, without the start-up."""
    air = s.airborne & np.isfinite(s.mocap_t) & np.isfinite(s.mocap_n)
    if air.sum() < 2:
        return 0.0
    t, n = s.t[air], s.mocap_n[air]
    return (n[-1] - n[0]) / (t[-1] - t[0])


def check_flight(folder: Path, text: str, names: list[str], record=None) -> dict:
    """The figures of the flight in ``folder/mavform-logs``; fails on a station that
    did not finish its flight or saw MOCAP below :data:`MIN_RATE_HZ`."""
    assert "Traceback" not in text, text[-3000:]
    res = analyse_folder(folder / "mavform-logs")
    assert sorted(res.per_vehicle) == sorted(names), text[-3000:]
    mocap = {n: res.per_vehicle[n]["mocap"] for n in names}
    rates = {n: flight_rate(res.series[n]) for n in names}
    print("\nMOCAP at the stations, in flight: " + ", ".join(
        f"{n} {rates[n]:.2f} Hz (whole log {m['rate_hz']:.2f} Hz, {m['dropouts']} gaps > 1.5 periods, longest "
        f"{m['longest_gap_s'] * 1e3:.0f} ms)" for n, m in mocap.items()))
    if record is not None:
        record("mocap_hz_in_flight", {n: round(float(r), 2) for n, r in rates.items()})
        record("mocap_longest_gap_ms", {n: round(float(m["longest_gap_s"]) * 1e3) for n, m in mocap.items()})
    for n in names:
        assert f"{n}: done;" in text, f"{n} did not finish:\n{text[-3000:]}"
        assert rates[n] >= MIN_RATE_HZ, f"{n}: MOCAP at {rates[n]:.1f} Hz (< {MIN_RATE_HZ:g})"
    return {"rates": rates, "res": res}


@pytest.mark.timeout(150)
@pytest.mark.exclusive      # the rate it checks is the machine's: nothing beside it
def test_pair_recipe_holds_50_hz_mocap(tmp_path, record_property):
    text = run_recipe("pair", tmp_path, timeout=120, udp=(14540, 14541, 14580, 14581))
    # Each station found its vehicle on its PX4 port without --connect.
    assert "leader: vehicle sysid 1 on udpin://127.0.0.1:14540" in text, text[-3000:]
    assert "follower: vehicle sysid 2 on udpin://127.0.0.1:14541" in text, text[-3000:]
    fig = check_flight(tmp_path, text, ["leader", "follower"], record_property)
    s = fig["res"].summary
    print(f"follower RMS {s['follower_rms_m'] * 100:.2f} cm, min separation "
          f"{s['min_separation_m']:.2f} m")
    assert s["follower_rms_m"] < 0.05
    assert "follower" in text and "MOCAP rate seen" in text      # mavform analyze's table


@pytest.mark.timeout(180)
@pytest.mark.exclusive      # seven processes on the machine: nothing beside them
def test_v5_recipe_seven_processes_hold_50_hz_mocap_and_the_slots(tmp_path, record_property):
    names = ["lead", "left1", "right1", "left2", "right2"]
    text = run_recipe("v5", tmp_path, timeout=150,
                      udp=[*range(14540, 14545), *range(14580, 14585)])
    for i, n in enumerate(names):
        assert f"{n}: vehicle sysid {i + 1} on udpin://127.0.0.1:{14540 + i}" in text, text[-3000:]
    fig = check_flight(tmp_path, text, names, record_property)
    res = fig["res"]
    rms = {n: res.per_vehicle[n]["formation"]["rms_m"] for n in names[1:]}
    print("follower RMS (cm): " + ", ".join(f"{n} {v * 100:.2f}" for n, v in rms.items())
          + f"; min separation {res.summary['min_separation_m']:.2f} m")
    for n, v in rms.items():
        assert v < 0.05, f"{n}: formation RMS {v * 100:.1f} cm"
    assert res.summary["min_separation_m"] >= 0.6
