"""Real processes and MAVLink listeners for end-to-end tests (mavform's and its users').

* :func:`spawn` starts a command (unbuffered Python, pipes, text), :func:`finish`
  waits for it (killing it and failing the test after a timeout), :func:`stop` ends
  what is still running (SIGTERM, then SIGKILL).
* :func:`free_udp_port` / :func:`free_udp_block`: free loopback UDP ports.
* :func:`wait_for` polls a predicate.
* :class:`MavListener` runs a pymavlink ``udpin`` connection in a daemon thread and
  hands every message to :meth:`MavListener.on_message`; :class:`Gcs` is the one most
  tests use on the simulator's GCS link (positions, modes, landed state, texts).
"""

from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import sys
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

#: The folder holding the ``mavform`` and ``sitl`` packages this process imported; child
#: processes get it first on PYTHONPATH, so they run the same code from any folder.
PACKAGES = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


# ----------------------------------------------------------------- processes
def child_env(**extra: str) -> dict:
    """This process's environment for a child: Python unbuffered, :data:`PACKAGES` first
    on PYTHONPATH, plus ``extra``."""
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONUNBUFFERED": "1",
            "PYTHONPATH": PACKAGES + (os.pathsep + path if path else ""), **extra}


def spawn(cmd, cwd: str | None = None, **kw) -> subprocess.Popen:
    """``cmd`` as a child process with stdout/stderr pipes (text), Python unbuffered."""
    return subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd, env=child_env(), **kw)


def python(*args: str, **kw) -> subprocess.Popen:
    """``python ARGS...`` (this interpreter) as :func:`spawn` starts it."""
    return spawn([sys.executable, *args], **kw)


def finish(proc: subprocess.Popen, timeout: float = 60.0,
           what: str | None = None) -> tuple[int, str, str]:
    """``(returncode, stdout, stderr)`` of ``proc``; kill it and fail after ``timeout`` s."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        name = what or (proc.args[1] if len(proc.args) > 1 else proc.args[0])
        raise AssertionError(f"{name} did not finish; stderr:\n{err[-3000:]}") from None
    return proc.returncode, out, err


def stop(*procs: subprocess.Popen, timeout: float = 10.0, kill: bool = False) -> list:
    """End each process still running (SIGTERM, SIGKILL after ``timeout``; at once with
    ``kill``); returns their ``(stdout, stderr)``, so no pipe or zombie is left behind."""
    for p in procs:
        if p.poll() is None:
            if kill:
                p.kill()
            else:
                p.terminate()
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            outs.append(p.communicate())
        except ValueError:                  # its pipes were already read and closed
            outs.append(("", ""))
    return outs


# ------------------------------------------------------------------- polling
def wait_for(pred, timeout: float, step: float = 0.05):
    """The first true value of ``pred()`` within ``timeout`` s, else None."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return None


# --------------------------------------------------------------------- ports
def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def free_udp_port() -> int:
    """A UDP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def free_udp_block(n: int) -> int:
    """A base port such that base..base+n-1 are free for UDP on 127.0.0.1."""
    for _ in range(200):
        base = random.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP port block")


# ------------------------------------------------------------------ listeners
class MavListener:
    """A pymavlink ``udpin:127.0.0.1:port`` connection read by a daemon thread.

    Subclasses implement :meth:`on_message` (called in the thread for every message
    but BAD_DATA). :meth:`close` (alias :meth:`stop`) ends the thread and the socket.
    """

    def __init__(self, port: int, sysid: int = 250, compid: int = 190, **kw):
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                            source_component=compid, **kw)
        self._halt = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        while not self._halt.is_set():
            try:
                msg = self.m.recv_match(blocking=True, timeout=0.1)
            except OSError:
                return
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            self.on_message(msg)

    def on_message(self, msg) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self._halt.set()
        self.th.join(2)
        self.m.close()

    stop = close


class Gcs(MavListener):
    """Every vehicle on the simulator's GCS link, independently of the client under test.

    Per sysid: ``pos`` [(t, (x, y, z))], ``modes`` [(t, mode name, armed)], ``custom``
    (the last custom_mode), ``landed`` (the last EXTENDED_SYS_STATE landed_state);
    ``texts`` [(t, sysid, text)] for all. ``t`` is ``clock()`` at arrival
    (``time.monotonic`` unless given).
    """

    def __init__(self, port: int, clock=time.monotonic):
        self.clock = clock
        self.lock = threading.Lock()
        self.pos: dict[int, list] = {}
        self.modes: dict[int, list] = {}
        self.custom: dict[int, int] = {}
        self.landed: dict[int, int] = {}
        self.texts: list[tuple[float, int, str]] = []
        super().__init__(port, dialect="common")

    def on_message(self, msg) -> None:
        sid, ty, t = msg.get_srcSystem(), msg.get_type(), self.clock()
        with self.lock:
            if ty == "LOCAL_POSITION_NED":
                self.pos.setdefault(sid, []).append((t, (msg.x, msg.y, msg.z)))
            elif ty == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.modes.setdefault(sid, []).append(
                    (t, mavutil.mode_string_v10(msg), bool(msg.base_mode & 128)))
                self.custom[sid] = msg.custom_mode
            elif ty == "EXTENDED_SYS_STATE":
                self.landed[sid] = msg.landed_state
            elif ty == "STATUSTEXT":
                self.texts.append((t, sid, msg.text))

    # -- queries (sysid 1 unless given)
    def last(self, sid: int = 1):
        return self.pos[sid][-1][1] if self.pos.get(sid) else None

    def armed(self, sid: int = 1) -> bool | None:
        return self.modes[sid][-1][2] if self.modes.get(sid) else None

    def mode(self, sid: int = 1) -> str | None:
        return self.modes[sid][-1][1] if self.modes.get(sid) else None

    def was_armed(self, sid: int = 1) -> bool:
        return any(a for _, _, a in self.modes.get(sid, []))

    def visited(self, sid: int, point, tol: float) -> bool:
        return any(math.dist(p, point) < tol for _, p in self.pos.get(sid, []))

    def t_mode(self, name: str, after: float = 0.0, sid: int = 1) -> float | None:
        return next((t for t, m, _ in self.modes.get(sid, []) if m == name and t >= after), None)

    def window(self, t0: float, t1: float, sid: int = 1) -> list[tuple]:
        return [p for t, p in self.pos.get(sid, []) if t0 <= t <= t1]

    def text_seen(self, part: str, sid: int | None = None) -> bool:
        return any(part in x for _, s, x in self.texts if sid is None or s == sid)

    def first_text(self, sid: int, needle: str, after: float) -> float | None:
        with self.lock:
            return next((t for t, s, x in self.texts if s == sid and t >= after and needle in x),
                        None)

    def wait(self, pred, timeout: float, what: str, sid: int = 1):
        """``pred()``'s first true value within ``timeout`` s, else fail saying what."""
        v = wait_for(pred, timeout)
        if v:
            return v
        raise AssertionError(f"timed out waiting for {what}; modes {self.modes.get(sid, [])[-3:]}"
                             f", texts {[x for _, _, x in self.texts[-5:]]}")
