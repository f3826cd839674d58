"""MAVProxy (the real ground station, ``mavproxy.py``) against ``mavform sitl``.

MAVProxy tries MAVLink FTP for the parameter list first (``@PARAM/param.pck``) and
falls back to PARAM_REQUEST_LIST only after an FTP failure: against a simulator
that did not answer FTP it waited out its retries (~3 s, then ~10 s in QGC) on every
connect. The simulator answers with PX4's NAK, so the download is done at once.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import subprocess
import threading
import time

import pytest

from mavform.testing.sitl import sitl
from sitl.params import DEFINITIONS

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)

MAVPROXY = shutil.which("mavproxy.py")


@pytest.mark.timeout(90)
def test_mavproxy_parameter_download_under_3_s(tmp_path):
    assert MAVPROXY, "mavproxy.py not installed (pip install -e '.[test]')"
    with sitl(1, speed=1.0) as s:
        p = subprocess.Popen([MAVPROXY, f"--master=udpin:127.0.0.1:{s['gcs']}",
                              "--non-interactive", f"--state-basedir={tmp_path}"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, text=True, cwd=tmp_path,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put((time.monotonic(), ln))
                                         for ln in p.stdout], daemon=True).start()
        t_detect = n = t_done = None
        out = []
        try:
            end = time.monotonic() + 40
            while time.monotonic() < end and t_done is None:
                try:
                    t, ln = lines.get(timeout=0.5)
                except queue.Empty:
                    continue
                out.append(ln.rstrip())
                if t_detect is None and "Detected vehicle 1:1" in ln:
                    t_detect = t
                m = re.search(r"Received (\d+) parameters", ln)
                if m:
                    n, t_done = int(m.group(1)), t
        finally:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    assert t_detect is not None and t_done is not None, out
    assert t_done - t_detect < 3.0, (t_done - t_detect, out)
    assert n == len(DEFINITIONS), out
    print(f"\nMAVProxy: {n} parameters {t_done - t_detect:.2f} s after detecting the vehicle")
