"""``mavform analyze`` / ``mavform export``: numbers, figures and MCAP from real demo logs.

One short hover flight of the real demo (two vehicles, every message through
pymavlink) is recorded once per module; the tests analyse it, compare it with itself,
corrupt copies of it, split it into per-station folders and add a third vehicle.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import math
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavform.analysis.metrics import analyse_folder, mocap_quality
from mavform.cli import main
from mavform.core.flightlog import read_log
from mavform.sim.demo import DemoOptions, run_demo

SUMMARY_KEYS = ("follower_rms_m", "follower_std_m", "follower_p95_m", "leader_rms_m",
                "z_mean_error_m", "z_mean_after_10s_m", "lag_s", "min_separation_m")
PNG_SIZE = {  # default dpi 110 x plots.FIGSIZE
    "squared-error-histogram": (770, 440),
    "error-vs-time": (880, 660),
    "position-vs-desired": (880, 660),
    "tracks": (1210, 550),
    "separation": (880, 440),
}


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """(demo summary, log folder) of an 18 s hover: > 10 s of mission for the z numbers."""
    out = tmp_path_factory.mktemp("hover")
    s = run_demo(DemoOptions(plan="hover", duration=18, out=str(out), plots=False))
    return s, out


def run_cli(capsys, *args):
    rc = main(["analyze", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def same(a, b, tol=1e-9) -> bool:
    if a is None or b is None or (isinstance(a, float) and math.isnan(a)):
        return (a is None or math.isnan(a)) and (b is None or math.isnan(b))
    return abs(a - b) <= tol


# -- the numbers ---------------------------------------------------------------------------


def test_json_numbers_are_the_demos(flight, capsys):
    demo, log = flight
    rc, out, err = run_cli(capsys, log, "--json", "--no-plots")
    assert rc == 0, err
    d = json.loads(out)                      # stdout is one JSON object and nothing else
    (f,) = d["flights"]
    assert set(f["vehicles"]) == {"leader", "follower"}
    assert d["figures"] == []
    for k in SUMMARY_KEYS[:-1]:
        assert same(f["summary"][k], demo[k]), (k, f["summary"][k], demo[k])
    assert math.isfinite(demo["z_mean_after_10s_m"])   # the flight is long enough to test it
    # The demo's minimum separation also folds in the simulator's 1 kHz truth; from the
    # log (50 Hz) it is the analysis' own number, never below the truth's.
    sep = f["summary"]["min_separation_m"]
    assert same(sep, analyse_folder(log).summary["min_separation_m"])
    assert demo["min_separation_m"] - 1e-9 <= sep <= demo["min_separation_m"] + 1e-3
    # The per-vehicle table says the same as the summary.
    fol, lead = f["vehicles"]["follower"], f["vehicles"]["leader"]
    assert same(fol["rms_m"], demo["follower_rms_m"])
    assert same(fol["std_m"], demo["follower_std_m"])
    assert same(fol["p95_m"], demo["follower_p95_m"])
    assert same(abs(fol["mean_z_m"]), demo["z_mean_error_m"])
    assert same(abs(fol["z_ss_m"]), demo["z_mean_after_10s_m"])
    assert same(fol["lag_s"], demo["lag_s"])
    assert same(lead["rms_m"], demo["leader_rms_m"])
    assert fol["reference"] == "leader + offset" and lead["reference"] == "own desired point"
    assert lead["lag_s"] is None                           # NaN -> null: strict JSON
    # MOCAP as the stations saw it: 50 Hz, 10 ms latency, no dropouts in this flight.
    for v in (fol, lead):
        assert v["mocap_rate_hz"] == pytest.approx(50.0, abs=0.01)
        assert v["mocap_frames"] == pytest.approx(18 * 50, abs=2)
        assert v["latency_p50_ms"] == pytest.approx(10.0, abs=0.5)
        assert v["latency_p99_ms"] == pytest.approx(10.0, abs=0.5)
        assert v["dropouts"] == 0 and v["dropout_s"] == 0.0
        assert v["longest_gap_s"] == pytest.approx(0.02, abs=1e-6)
        assert v["min_separation_m"] == pytest.approx(sep)
        assert v["max_m"] >= v["p95_m"] >= 0 and v["samples"] > 400


def test_table_lists_every_vehicle_and_metric(flight, capsys):
    from mavform.analysis.metrics import VEHICLE_METRICS

    _, log = flight
    rc, out, err = run_cli(capsys, log, "--no-plots")
    assert rc == 0, err
    assert "leader" in out and "follower" in out and "formation summary" in out
    for _, label, _ in VEHICLE_METRICS:
        assert label in out, label
    assert "read " in err and "read " not in out        # status on stderr


def test_mocap_quality_counts_gaps_and_losses():
    t = np.arange(1, 201) * 0.02                  # station rows at 50 Hz, 4 s
    cap = t - 0.01                                # capture 10 ms earlier
    cap[50] = cap[49]                             # one frame missed: a 0.04 s gap
    cap[100:105] = cap[99]                        # five missed: 0.12 s
    ok = np.ones_like(t)
    ok[150:160] = 0                               # the station lost its body 10 rows
    cap[150:160] = cap[149]
    q = mocap_quality(t, cap, ok, np.full_like(t, 0.01), rate_hz=50.0)
    assert q["frames"] == 200 - 1 - 5 - 10
    assert q["dropouts"] == 3                     # the lost stretch counts once
    assert q["longest_gap_s"] == pytest.approx(0.22)
    assert q["dropout_s"] == pytest.approx(0.02 + 0.10 + 0.20)
    assert q["rate_hz"] == pytest.approx((q["frames"] - 1) / (cap[-1] - cap[0]))
    # MOCAP that never came back before the end of the log is a dropout too.
    cap2 = t - 0.01
    cap2[180:] = cap2[179]
    q2 = mocap_quality(t, cap2, None, np.full_like(t, 0.01), rate_hz=50.0)
    assert q2["dropouts"] == 1 and q2["longest_gap_s"] == pytest.approx(0.40)
    # Nothing to say without frames.
    q3 = mocap_quality(t, np.full_like(t, np.nan))
    assert q3["frames"] == 0 and math.isnan(q3["rate_hz"])


def test_mocap_quality_counts_the_frames_that_came_two_to_a_cycle():
    """A row shows the last frame of its cycle; the log's frame count (``mocap_n``)
    tells two frames in one cycle (no gap) from a frame missed (a gap)."""
    t = np.arange(1, 201) * 0.02
    cap = t - 0.01
    n = np.arange(1, 201, dtype=float)
    # Rows 50 and 120: the frame came late, into the next cycle, with the next one.
    for k in (50, 120):
        cap[k] = cap[k - 1]
        n[k] = n[k - 1]
    # Row 160: a frame really missed (the count does not grow over it).
    cap[160] = cap[159]
    n[160:] -= 1
    old = mocap_quality(t, cap, None, np.full_like(t, 0.01), rate_hz=50.0)
    assert old["dropouts"] == 3 and old["frames"] == 197
    q = mocap_quality(t, cap, None, np.full_like(t, 0.01), rate_hz=50.0, mocap_n=n)
    assert q["frames"] == 199                       # all but the one missed
    assert q["dropouts"] == 1 and q["longest_gap_s"] == pytest.approx(0.04)
    assert q["rate_hz"] == pytest.approx(198 / (cap[-1] - cap[0]))


# -- the figures -----------------------------------------------------------------------------


def test_figures_are_pngs_of_the_expected_size(flight, capsys, tmp_path):
    import matplotlib.image as mpimg

    _, log = flight
    out = tmp_path / "fig"
    rc, stdout, err = run_cli(capsys, log, "--out", out, "--json")
    assert rc == 0, err
    figures = [Path(p) for p in json.loads(stdout)["figures"]]
    names = {p.name for p in figures}
    for v in ("leader", "follower"):
        for kind in ("squared-error-histogram", "error-vs-time", "position-vs-desired"):
            assert f"{v}-{kind}.png" in names
    assert {"tracks.png", "separation.png"} <= names
    for p in figures:
        kind = next(k for k in PNG_SIZE if p.name.endswith(f"{k}.png"))
        assert p.stat().st_size > 10_000, p
        assert png_size(p) == PNG_SIZE[kind], p
        img = mpimg.imread(p)
        assert img.shape[:2] == PNG_SIZE[kind][::-1]
        assert img[..., :3].std() > 0.05, f"{p} looks blank"


def _shift_columns(src: Path, dst: Path, columns, delta: float) -> None:
    """Write the log CSV ``src`` to ``dst`` with ``delta`` added to the given columns
    (empty cells stay empty)."""
    rows = list(csv.reader(io.StringIO(src.read_text(), newline="")))
    idx = [rows[0].index(c) for c in columns]
    for r in rows[1:]:
        for i in idx:
            if r[i]:
                r[i] = f"{float(r[i]) + delta:.6f}"
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    dst.write_text(buf.getvalue())


def test_three_vehicles_and_a_vehicle_filter(flight, capsys, tmp_path):
    """A third vehicle (a copy of the follower 1 m further back): three pairs, three tables."""
    _, log = flight
    three = tmp_path / "three"
    shutil.copytree(log, three)
    _shift_columns(three / "follower.csv", three / "follower2.csv",
                   ("own_x", "des_x", "sp_x", "tel_x", "true_x"), -1.0)
    shutil.copy(three / "follower-events.csv", three / "follower2-events.csv")
    man = json.loads((three / "manifest.json").read_text())
    v2 = dict(next(v for v in man["vehicles"] if v["name"] == "follower"))
    v2.update(name="follower2", sysid=3, body=3, offset=[-2.0, 0.0, 0.0], csv="follower2.csv",
              events="follower2-events.csv")
    man["vehicles"].append(v2)
    (three / "manifest.json").write_text(json.dumps(man))

    rc, out, err = run_cli(capsys, three, "--json", "--out", tmp_path / "fig3", "--dpi", "40")
    assert rc == 0, err
    d = json.loads(out)
    f = d["flights"][0]
    assert set(f["vehicles"]) == {"leader", "follower", "follower2"}
    assert len(f["pairs"]) == 3
    # Same motion 1 m further back with a 2 m offset: the same formation error.
    assert f["vehicles"]["follower2"]["rms_m"] == pytest.approx(
        f["vehicles"]["follower"]["rms_m"], abs=1e-5)
    assert f["vehicles"]["follower2"]["min_separation_m"] == pytest.approx(1.0, abs=0.01)
    names = {Path(p).name for p in d["figures"]}
    assert "follower2-error-vs-time.png" in names and "separation.png" in names
    assert png_size(tmp_path / "fig3" / "tracks.png") == (440, 200)

    rc, out, err = run_cli(capsys, three, "--json", "--no-plots", "--vehicle", "follower2")
    assert rc == 0, err
    assert set(json.loads(out)["flights"][0]["vehicles"]) == {"follower2"}
    rc, _, err = run_cli(capsys, three, "--no-plots", "--vehicle", "nobody")
    assert rc == 2 and "nobody" in err


# -- comparing -------------------------------------------------------------------------------


def test_compare_a_run_with_itself_shows_zero_difference(flight, capsys, tmp_path):
    _, log = flight
    rc, out, err = run_cli(capsys, "--compare", log, log, "--json", "--out", tmp_path / "cmp")
    assert rc == 0, err
    d = json.loads(out)
    a, _ = d["flights"]
    cmp = d["compare"]
    assert cmp["only_in_a"] == [] and cmp["only_in_b"] == []
    assert set(cmp["vehicles"]) == {"leader", "follower"}
    n = 0
    for name, diffs in cmp["vehicles"].items():
        for k, v in diffs.items():
            if a["vehicles"][name][k] is None:
                assert v is None, (name, k)
            else:
                assert v == 0.0, (name, k, v)
                n += 1
    assert n > 30
    assert all(v in (0.0, None) for v in cmp["summary"].values())
    assert len(d["figures"]) == 8                        # both runs overlaid, same files
    rc, out, err = run_cli(capsys, "--compare", log, log, "--no-plots")
    assert rc == 0 and "B - A" in out and "+0.0000" in out


def test_compare_shows_what_changed(flight, capsys, tmp_path):
    """Run B = run A with the follower's log shifted 5 cm down: z error +5 cm, B - A."""
    _, log = flight
    shifted = tmp_path / "shifted"
    shutil.copytree(log, shifted)
    _shift_columns(shifted / "follower.csv", shifted / "follower.csv", ("own_z", "true_z"), 0.05)
    rc, out, err = run_cli(capsys, "--compare", log, shifted, "--json", "--no-plots")
    assert rc == 0, err
    diff = json.loads(out)["compare"]["vehicles"]["follower"]
    assert diff["mean_z_m"] == pytest.approx(0.05, abs=1e-5)
    assert diff["z_ss_m"] == pytest.approx(0.05, abs=1e-5)
    assert diff["mean_x_m"] == pytest.approx(0.0, abs=1e-9)


# -- real flights: one folder per station ----------------------------------------------------


def test_join_folders_of_one_flight(flight, capsys, tmp_path):
    """Two stations on two machines: each folder has its own CSV and its own manifest."""
    _, log = flight
    man = json.loads((log / "manifest.json").read_text())
    parts = []
    for v in man["vehicles"]:
        d = tmp_path / v["name"]
        d.mkdir()
        for f in (v["csv"], v["events"]):
            shutil.copy(log / f, d / f)
        (d / "manifest.json").write_text(json.dumps({**man, "vehicles": [v]}))
        parts.append(d)
    rc, out, err = run_cli(capsys, *parts, "--join", "--json", "--no-plots")
    assert rc == 0, err
    joined = json.loads(out)["flights"][0]
    rc, out, _ = run_cli(capsys, log, "--json", "--no-plots")
    whole = json.loads(out)["flights"][0]
    assert joined["summary"] == whole["summary"] and joined["vehicles"] == whole["vehicles"]
    # The follower's folder alone: its leader is missing, and analyze says so.
    rc, out, err = run_cli(capsys, parts[1], "--json", "--no-plots")
    assert rc == 0 and "leader 'leader' is not in this log" in err
    # A vehicle in two parts is refused.
    rc, _, err = run_cli(capsys, log, parts[1], "--join", "--no-plots")
    assert rc == 1 and "also in" in err


def test_a_real_flights_log_unix_time_and_no_truth(flight, capsys, tmp_path):
    """What the ground stations of a real flight write: UNIX times, MOCAP only."""
    _, log = flight
    real = tmp_path / "real"
    shutil.copytree(log, real)
    t0 = 1_765_680_000.0
    for name in ("leader", "follower"):
        p = real / f"{name}.csv"
        rows = list(csv.reader(io.StringIO(p.read_text(), newline="")))
        h = rows[0]
        for r in rows[1:]:
            for c in ("t", "mocap_t"):
                if r[h.index(c)]:
                    r[h.index(c)] = repr(float(r[h.index(c)]) + t0)
            for c in ("true_x", "true_y", "true_z"):
                r[h.index(c)] = ""
        buf = io.StringIO()
        csv.writer(buf).writerows(rows)
        p.write_text(buf.getvalue())
        p = real / f"{name}-events.csv"
        rows = list(csv.reader(io.StringIO(p.read_text(), newline="")))
        for r in rows[1:]:
            r[0] = repr(float(r[0]) + t0)
        buf = io.StringIO()
        csv.writer(buf).writerows(rows)
        p.write_text(buf.getvalue())
    m = json.loads((real / "manifest.json").read_text())
    m = {"format": m["format"], "source": "real", "vehicles": m["vehicles"]}
    (real / "manifest.json").write_text(json.dumps(m))

    rc, out, err = run_cli(capsys, "--compare", log, real, "--json", "--no-plots")
    assert rc == 0, err
    d = json.loads(out)
    sim, r = d["flights"][0]["vehicles"], d["flights"][1]["vehicles"]
    for name in ("leader", "follower"):
        assert r[name]["samples"] == sim[name]["samples"]
        assert r[name]["rms_m"] == pytest.approx(sim[name]["rms_m"], abs=1e-3)  # MOCAP noise
        for k in ("mocap_rate_hz", "latency_p50_ms", "dropouts"):
            assert same(r[name][k], sim[name][k], tol=1e-5), (name, k)
    assert 0 <= r["follower"]["lag_s"] < 0.5        # from MOCAP (noisy) instead of truth
    if importlib.util.find_spec("mcap"):
        path = tmp_path / "real.mcap"
        assert main(["export", str(real), "-o", str(path)]) == 0
        counts, first, _, _ = read_mcap(path)
        assert "/follower/true" not in counts and counts["/follower/mocap"] > 0
        assert first["/follower/mocap"][0] > t0 * 1e9


# -- bad input -------------------------------------------------------------------------------


NL = b"\n"


def _edit_lines(p: Path, edit) -> None:
    """Rewrite the text file ``p`` after ``edit(lines)`` changed its lines (ends kept) in place."""
    lines = p.read_text().splitlines(keepends=True)
    edit(lines)
    p.write_text("".join(lines))


def _cut_mid_line(d: Path):
    p = d / "follower.csv"
    b = p.read_bytes()
    cut = b.index(b"\n", len(b) // 2) + 12          # 12 characters into a row
    p.write_bytes(b[:cut])
    return "follower.csv", f"line {b[:cut].count(NL) + 1}"


def _cut_last_field(d: Path):
    p = d / "leader.csv"
    b = p.read_bytes().rstrip(b"\r\n")
    p.write_bytes(b[:-2])                           # same field count, no end of line
    return "leader.csv", f"line {b.count(NL) + 1}"


def _not_a_number(d: Path):
    def edit(lines):
        row = lines[99].split(",")
        row[4] = "1.2.3"
        lines[99] = ",".join(row)
    _edit_lines(d / "leader.csv", edit)
    return "leader.csv", "line 100"


def _short_row(d: Path):
    def edit(lines):
        lines[41] = ",".join(lines[41].split(",")[:10]) + "\n"
    _edit_lines(d / "follower.csv", edit)
    return "follower.csv", "line 42"


def _time_backwards(d: Path):
    def edit(lines):
        lines[300], lines[301] = lines[301], lines[300]
    _edit_lines(d / "follower.csv", edit)
    return "follower.csv", "line 302"


def _missing_manifest(d: Path):
    (d / "manifest.json").unlink()
    return "manifest.json", "missing manifest"


def _bad_manifest_json(d: Path):
    def edit(lines):
        lines[3] = lines[3].rstrip().rstrip(",") + "\n"   # drop a comma
    _edit_lines(d / "manifest.json", edit)
    return "manifest.json", "line 5"


def _bad_manifest_offset(d: Path):
    p = d / "manifest.json"
    m = json.loads(p.read_text())
    m["vehicles"][1]["offset"] = [-1, 0]
    p.write_text(json.dumps(m))
    return "manifest.json", "vehicles[1].offset"


def _missing_csv(d: Path):
    (d / "leader.csv").unlink()
    return "leader.csv", "cannot read"


def _bad_event(d: Path):
    p = d / "leader-events.csv"
    p.write_text(p.read_text() + "soon,phase,oops\n")
    n = p.read_text().count("\n")
    return "leader-events.csv", f"line {n}"


def _binary_junk(d: Path):
    p = d / "follower.csv"
    b = p.read_bytes()
    i = b.index(b"\n", 5000) + 1
    p.write_bytes(b[:i] + b"\xff\xfe\x00junk\n" + b[i:])
    return "follower.csv", f"line {b[:i].count(NL) + 1}"


CORRUPTIONS = [_cut_mid_line, _cut_last_field, _not_a_number, _short_row, _time_backwards,
               _missing_manifest, _bad_manifest_json, _bad_manifest_offset, _missing_csv,
               _bad_event, _binary_junk]


@pytest.mark.parametrize("corrupt", CORRUPTIONS, ids=lambda f: f.__name__.strip("_"))
def test_corrupt_log_gives_one_clear_line(flight, tmp_path, corrupt):
    _, log = flight
    bad = tmp_path / "bad"
    shutil.copytree(log, bad)
    fname, where = corrupt(bad)
    for cmd in (["analyze", str(bad), "--no-plots"], ["export", str(bad), "-o",
                                                     str(tmp_path / "x.mcap")]):
        r = subprocess.run([sys.executable, "-m", "mavform", *cmd], capture_output=True,
                           text=True, timeout=60, check=False)
        assert r.returncode != 0, r.stdout
        assert "Traceback" not in r.stderr, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        assert fname in lines[0] and where in lines[0], lines[0]
        assert lines[0].startswith(f"mavform {cmd[0]}: error: ")
        assert r.stdout == ""
    assert not (tmp_path / "x.mcap").exists()


def test_allow_truncated_drops_the_incomplete_row(flight, capsys, tmp_path):
    _, log = flight
    bad = tmp_path / "bad"
    shutil.copytree(log, bad)
    _cut_mid_line(bad)
    rc, out, err = run_cli(capsys, bad, "--no-plots", "--json", "--allow-truncated")
    assert rc == 0 and "incomplete last row dropped" in err
    n_rows = (bad / "follower.csv").read_text().count("\n") - 1
    _, logs = read_log(bad, allow_truncated=True)
    assert len(next(v for v in logs if v.name == "follower")) == n_rows
    assert json.loads(out)["flights"][0]["vehicles"]["follower"]["samples"] > 0


def test_stations_starting_together_are_all_in_the_manifest(tmp_path):
    """Concurrent manifest updates (one per station) lose nothing (without the folder
    lock this keeps about 10 of 200 entries and raises on the shared temporary file)."""
    import threading

    from mavform.core.flightlog import write_manifest

    errors = []

    def station(k):
        for j in range(25):
            try:
                write_manifest(tmp_path, {"source": "real", "vehicles": [{"name": f"v{k}-{j}"}]})
            except OSError as exc:
                errors.append(exc)

    threads = [threading.Thread(target=station, args=(k,)) for k in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == []
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert len({v["name"] for v in m["vehicles"]}) == 200


def test_usage_errors(flight, capsys, tmp_path):
    _, log = flight
    assert run_cli(capsys)[0] == 2
    assert run_cli(capsys, log, "--compare", log, log)[0] == 2
    rc, _, err = run_cli(capsys, log, log, "--mcap", tmp_path / "x.mcap", "--no-plots")
    assert rc == 2 and "one flight" in err
    assert run_cli(capsys, log, "--dpi", "0")[0] == 2
    assert run_cli(capsys, log, "--settle", "-1")[0] == 2


# -- MCAP ------------------------------------------------------------------------------------


def expected_topics(log: Path) -> dict:
    """Messages per topic, counted straight from the CSV files."""
    from mavform.analysis.metrics import analyse, reference_error

    manifest, logs = read_log(log)
    res = analyse(manifest, logs)
    out = {"/tf": 1, "/world/scene": 1}
    for v in logs:
        d = v.data
        for prefix, topic in (("own", "mocap"), ("true", "true"), ("des", "desired"),
                              ("sp", "setpoint")):
            n = int(np.isfinite(np.stack([d[f"{prefix}_{a}"] for a in "xyz"], 1)).all(1).sum())
            if n:
                out[f"/{v.name}/{topic}"] = n
            if prefix == "own":
                out["/tf"] += n                    # the vehicle's frame at each MOCAP pose
        out[f"/{v.name}/scene"] = len(v)
        out[f"/{v.name}/status"] = len(v)
        out[f"/{v.name}/events"] = (log / f"{v.name}-events.csv").read_text().count("\n") - 1
        err = reference_error(res, v.name)[1]
        out[f"/{v.name}/error"] = int(np.isfinite(err).all(axis=1).sum())
    return out


def read_mcap(path: Path):
    """``(counts, first, schemas, summary)``: messages per topic, the first message of
    each topic as ``(log_time, decoded)``, ``(schema name, schema encoding, message
    encoding)`` per topic and the file's summary, read with the ``mcap`` library."""
    from foxdecode import decode
    from mcap.reader import make_reader

    counts, first, schemas = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
            if channel.topic not in first:
                first[channel.topic] = (msg.log_time, decode(
                    schema.name, channel.message_encoding, schema.data, msg.data))
        summary = reader.get_summary()
    return counts, first, schemas, summary


def test_mcap_export_reads_back(flight, capsys, tmp_path):
    pytest.importorskip("mcap")
    pytest.importorskip("google.protobuf")
    _, log = flight
    path = tmp_path / "flight.mcap"
    rc, out, err = run_cli(capsys, log, "--no-plots", "--json", "--mcap", path)
    assert rc == 0, err
    want = expected_topics(log)
    counts, first, schemas, summary = read_mcap(path)
    assert counts == want
    assert json.loads(out)["mcap"]["topics"] == want
    assert {c.topic for c in summary.channels.values()} == set(want)
    # The SDK's own schemas (protobuf), ours as JSON with a JSON schema.
    assert schemas["/follower/scene"] == ("foxglove.SceneUpdate", "protobuf", "protobuf")
    assert schemas["/world/scene"][0] == "foxglove.SceneUpdate"
    assert schemas["/follower/mocap"] == ("foxglove.PoseInFrame", "protobuf", "protobuf")
    assert schemas["/follower/events"][0] == "foxglove.Log"
    assert schemas["/tf"][0] == "foxglove.FrameTransforms"
    assert schemas["/follower/error"] == ("mavform.TrackingError", "jsonschema", "json")
    assert schemas["/follower/status"] == ("mavform.Status", "jsonschema", "json")
    # Times and values are the log's.
    _, logs = read_log(log)
    fol = next(v for v in logs if v.name == "follower")
    t_ns, msg = first["/follower/mocap"]
    i = int(np.flatnonzero(np.isfinite(fol["own_x"]))[0])
    assert t_ns == round(fol["t"][i] * 1e9)
    assert (msg.timestamp.seconds, msg.timestamp.nanos) == (t_ns // 10**9, t_ns % 10**9)
    assert msg.pose.position.x == pytest.approx(fol["own_x"][i])
    assert msg.frame_id == "mocap_ned"
    t_ns, scene = first["/follower/scene"]
    body = next(e for e in scene.entities if e.id == "follower")
    assert body.arrows[0].pose.position.y == pytest.approx(fol["own_y"][i])
    assert len(body.arrows) == 3 and len(body.cylinders) == 4
    t_ns, room = first["/world/scene"]
    assert {e.id for e in room.entities} == {"capture_volume", "geofence"}
    fence = next(e for e in room.entities if e.id == "geofence")
    manifest = json.loads((log / "manifest.json").read_text())
    assert json.loads(fence.metadata[0].value) == manifest["geofence"]["min"]
    t_ns, st = first["/follower/status"]
    assert st["phase"] == fol.text["phase"][0] and st["mocap_lat_s"] == pytest.approx(0.01)
    _, ev = first["/follower/events"]
    assert ev.message.startswith("phase: ") and ev.line == 2

    # `mavform export` writes the same file.
    path2 = tmp_path / "export.mcap"
    assert main(["export", str(log), "-o", str(path2)]) == 0
    assert read_mcap(path2)[0] == want


def test_mcap_without_the_sdk_is_one_clear_line(flight, capsys, tmp_path, monkeypatch):
    _, log = flight
    monkeypatch.setitem(sys.modules, "foxglove", None)
    rc, out, err = run_cli(capsys, log, "--no-plots", "--mcap", tmp_path / "x.mcap")
    assert rc == 1 and "pip install foxglove-sdk" in err and out == ""
    assert main(["export", str(log)]) == 1
    assert "pip install foxglove-sdk" in capsys.readouterr().err


def test_pooled_std_and_the_whole_flight_readings():
    from mavform.analysis.metrics import error_stats

    rng = np.random.default_rng(0)
    err = rng.standard_normal((200000, 3)) * (0.01, 0.02, 0.03) + (0.0, 0.0, 0.05)
    st = error_stats(err)
    assert st["pooled_std_m"] == pytest.approx(math.sqrt((1 + 4 + 9) / 3) * 0.01, rel=0.01)
    assert st["std_xyz_m"][2] == pytest.approx(0.03, rel=0.01)      # the mean is not in it


def test_formation_error_counts_only_while_the_leader_flies_its_mission():
    from mavform.analysis.metrics import Series, _phase_on_grid

    t = np.arange(0.0, 1.0, 0.02)
    lead = Series("lead", "leader", t, np.zeros((50, 3)), np.zeros((50, 3)), np.zeros((50, 3)),
                  np.zeros((50, 3)), np.zeros(50), ["arming"] * 20 + ["mission"] * 30,
                  np.zeros(50))
    on = _phase_on_grid(lead, t + 0.005, ("mission",))
    assert not on[:20].any() and on[20:].all()
    assert not _phase_on_grid(lead, np.array([5.0]), ("mission",)).any()     # stale


def test_spread_is_the_rms_distance_from_the_mean_position():
    """The paper's reading: a follower flying x uniformly over 1 m has a spread of
    1/sqrt(12) m, whatever its mean position; NaN rows (lost MOCAP) are left out."""
    from mavform.analysis.metrics import spread_m

    x = np.linspace(0.0, 1.0, 100001)
    pos = np.stack([x - 3.0, np.full_like(x, 2.0), np.full_like(x, -1.0)], axis=1)
    assert spread_m(pos) == pytest.approx(1 / math.sqrt(12), rel=1e-4)
    pos[::2, 1] += 0.2                            # y alternates by 0.2 m: std 0.1
    pos[5] = np.nan
    assert spread_m(pos) == pytest.approx(math.sqrt(1 / 12 + 0.01), rel=1e-3)
    assert math.isnan(spread_m(np.full((3, 3), np.nan)))
