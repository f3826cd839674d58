"""SIGKILL the follower's ground station mid-flight, with real processes.

``mavform sitl`` (two vehicles, MOCAP-only, MAVLink signing on), a real MQTT broker,
``mavform leader`` and ``mavform follower`` as separate OS processes, as in
tests/test_realtime_formation.py; a pymavlink listener on the simulator's GCS link
watches both vehicles. Mid-mission the follower's station gets SIGKILL. Its vehicle
must enter the offboard-loss failsafe within COM_OF_LOSS_T + 0.5 s and land
(disarmed, on the floor); the leader must fly on and land normally; the killed
station's log must be readable up to the last second before the kill.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from mavform.core.flightlog import read_events_csv, read_log, read_vehicle_csv
from mavform.testing.broker import Broker
from mavform.testing.procs import Gcs, python, stop, wait_for
from mavform.testing.sitl import sitl

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

COM_OF_LOSS_T = 1.0        # the simulator's default (PX4's)
KEY = bytes(range(100, 132))


def station(role, port, broker, log, key, *extra):
    return python("-m", "mavform", role, "--connect", f"udpin://127.0.0.1:{port}", "--bus",
                  broker.url, "--plan", "hover", "--log", str(log), "--quiet", "--json",
                  "--signing-key", str(key), *extra)


def in_mission(events_csv: Path) -> bool:
    try:
        return any("-> mission" in e[2] for e in read_events_csv(events_csv, allow_truncated=True))
    except (OSError, ValueError):
        return False


@pytest.mark.timeout(240)
def test_sigkill_follower_station_mid_flight(tmp_path):
    log = tmp_path / "log"
    key = tmp_path / "key"
    key.write_bytes(KEY)
    with Broker() as broker:
        extra = ["--bus", broker.url, "--start=0.5,0.5", "--start=-0.5,0.5",
                 "--signing-key", str(key)]
        with sitl(2, speed=1.0, vision="external", extra=extra) as s:
            gcs = Gcs(s["gcs"], clock=time.time)     # wall time, as the logs
            lead = station("leader", s["api"], broker, log, key, "--duration", "26")
            follow = station("follower", s["api"] + 1, broker, log, key)
            try:
                assert wait_for(lambda: in_mission(log / "follower-events.csv"), 60), \
                    "the follower never reached its mission"
                time.sleep(2.0)
                assert follow.poll() is None
                t_kill = time.time()
                follow.send_signal(signal.SIGKILL)
                follow.wait(10)
                # The follower's vehicle: offboard-loss failsafe (Hold COM_FAIL_ACT_T), Land, disarmed.
                t_fs = wait_for(lambda: gcs.first_text(2, "no offboard signal", t_kill), 10)
                assert t_fs is not None, gcs.texts
                landed = wait_for(lambda: gcs.armed(2) is False and gcs.landed.get(2) == 1, 30)
                t_down = time.time()
                out_l, err_l = lead.communicate(timeout=90)
            finally:
                stop(lead, follow, kill=True)
                gcs.close()
    assert t_fs - t_kill <= COM_OF_LOSS_T + 0.5, (t_fs - t_kill, gcs.texts)
    assert landed, (gcs.modes.get(2, [])[-3:], gcs.landed)
    texts2 = [x for t, sid, x in gcs.texts if sid == 2 and t >= t_kill]
    assert any("Landing detected" in x for x in texts2), texts2
    assert not any("Crash" in x for _, _, x in gcs.texts), gcs.texts
    # The leader flew on and landed normally, with no failsafe of its own.
    assert follow.returncode == -signal.SIGKILL
    assert lead.returncode == 0, err_l
    sl = json.loads(out_l)
    assert sl["phase"] == "done" and sl["failsafes"] == [], sl
    assert gcs.armed(1) is False and gcs.landed.get(1) == 1
    assert sl["signing"]["good"] > 100 and sl["signing"]["bad"] == 0
    # The killed station's log: readable (an unfinished last line is dropped), with its
    # rows up to the last second before the kill.
    data, _ = read_vehicle_csv(log / "follower.csv", allow_truncated=True)
    assert data["t"][-1] >= t_kill - 1.0 - 0.1, (t_kill - data["t"][-1])
    assert data["t"][-1] <= t_kill + 0.1
    events = read_events_csv(log / "follower-events.csv", allow_truncated=True)
    assert any("-> mission" in e[2] for e in events)
    _, logs = read_log(log, allow_truncated=True)
    assert {v.name for v in logs} == {"leader", "follower"}
    print(f"\nSIGKILL -> offboard-loss failsafe {t_fs - t_kill:.2f} s; follower down and "
          f"disarmed {t_down - t_kill:.1f} s after the kill")
