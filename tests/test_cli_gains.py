import json
import subprocess
import sys

import numpy as np

from mavform.flight.control import GainSet


def mavform(*args):
    return subprocess.run([sys.executable, "-m", "mavform", *args], capture_output=True, text=True,
                          timeout=60)


def test_gains_json_is_the_paper_k():
    r = mavform("gains", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) == {"K", "Q", "R", "integral"} and d["integral"] is False
    K = np.array(d["K"])
    assert K.shape == (4, 12)
    assert K[3, 2] == np.float64(K[3, 2]) and abs(K[3, 2] + 2.7689) < 0.001
    assert d["Q"][2] == 1150 and d["R"] == [150.0] * 4


def test_gains_table_names_states_and_inputs():
    r = mavform("gains")
    assert r.returncode == 0
    for name in ("o1", "pitch", "w3", "tau1", "thrust", "0.7071", "-2.7689"):
        assert name in r.stdout


def test_gains_integral_and_out_file(tmp_path):
    out = tmp_path / "g.json"
    r = mavform("gains", "--integral", "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert np.array(json.loads(r.stdout)["K"]).shape == (4, 15)
    assert GainSet.load(out).K.shape == (4, 15)


def test_custom_weights():
    r = mavform("gains", "--json", "--q", ",".join(["1"] * 12), "--r", "1,1,1,1")
    K = np.array(json.loads(r.stdout)["K"])
    assert abs(K[0, 1] - 1.0) < 1e-6  # sqrt(q/r) for the position state


def test_bad_flags_give_one_line_and_nonzero_exit():
    for args in (["--q", "1,2,3"], ["--r", "1,1,1,0"], ["--q", "a,b"], ["--mass", "-1"]):
        r = mavform("gains", *args)
        assert r.returncode != 0
        assert "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) <= 3  # argparse prints usage + one line
