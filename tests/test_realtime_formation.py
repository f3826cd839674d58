"""The paper's setup as separate OS processes in real time: `mavform sitl --vision external`,
`mavform leader` and `mavform follower`, over UDP and a real MQTT broker process."""

import json
import os
import subprocess
import sys

import pytest

from mavform.analysis.metrics import analyse_folder
from mavform.testing.broker import Broker
from mavform.testing.sitl import sitl

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)


def station(role, port, broker, log, *extra):
    cmd = [sys.executable, "-m", "mavform", role, "--connect", f"udpin://127.0.0.1:{port}",
           "--bus", broker.url, "--plan", "hover", "--log", str(log), "--quiet", "--json", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


@pytest.mark.timeout(180)
def test_formation_hover_as_separate_processes(tmp_path):
    log = tmp_path / "log"
    with Broker() as broker:
        extra = ["--bus", broker.url, "--no-gcs", "--start=0.5,0.5", "--start=-0.5,0.5"]
        with sitl(2, speed=1.0, vision="external", extra=extra) as s:
            lead = station("leader", s["api"], broker, log, "--duration", "25")
            follow = station("follower", s["api"] + 1, broker, log)
            try:
                out_l, err_l = lead.communicate(timeout=120)
                out_f, err_f = follow.communicate(timeout=60)
            finally:
                for p in (lead, follow):
                    if p.poll() is None:
                        p.kill()
    assert lead.returncode == 0, err_l
    assert follow.returncode == 0, err_f
    sl, sf = json.loads(out_l), json.loads(out_f)
    assert sl["phase"] == sf["phase"] == "done"
    # Every MOCAP frame of the own body went out as VISION_POSITION_ESTIMATE (50 Hz).
    assert sf["vision_sent"] > 50 * 20
    assert any("leader leader is landing" in e for e in sf["events"])
    res = analyse_folder(log)
    assert res.summary["follower_rms_m"] < 0.05        # the paper: 0.17 m in hover
    assert res.summary["min_separation_m"] >= 0.6
    lat = res.per_vehicle["follower"]["mocap"]["latency_p50_ms"]
    assert 9.0 <= lat < 50.0                            # 10 ms MOCAP latency + the bus
