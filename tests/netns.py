"""Run commands on a loopback of their own, for tests of recipes that use fixed ports.

The recipes users type (docs/real-time.md) use PX4's and MQTT's default ports
(1883, 14540 + i, 14550, 14580 + i, 18570 + i). A test that runs them as written
must not meet another simulator or broker on the machine, nor disturb one::

    with Loopback(ports) as net:
        proc = subprocess.Popen(net.wrap(["bash", "recipe.sh"]), ...)

:class:`Loopback` makes a fresh network namespace (``unshare --net``, needs root or
CAP_SYS_ADMIN) held by a sleeping process, brings its ``lo`` up, and
:meth:`Loopback.wrap` runs a command inside it (``nsenter``). Without that, the
machine's own loopback serves if every port the recipe uses is free; otherwise the
test is skipped (it cannot run the recipe as written).

This is a plain helper module, not a conftest.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class Loopback:
    """A loopback network for a test's processes (see the module docstring).

    Parameters
    ----------
    tcp, udp : iterable of int
        The ports the commands bind: checked free when no namespace can be made.
    """

    def __init__(self, tcp=(), udp=()):
        self.tcp, self.udp = tuple(tcp), tuple(udp)
        self.holder: subprocess.Popen | None = None
        self.isolated = False

    def __enter__(self) -> Loopback:
        import pytest

        if shutil.which("unshare") and shutil.which("nsenter") and shutil.which("ip"):
            p = subprocess.Popen(
                ["unshare", "--net", "sh", "-c", "ip link set lo up && echo up && exec sleep 3600"],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                text=True)
            if p.stdout.readline().strip() == "up":
                self.holder, self.isolated = p, True
                return self
            p.kill()
            p.wait()
        taken = [f"tcp {p}" for p in self.tcp if not _port_free(p, socket.SOCK_STREAM)]
        taken += [f"udp {p}" for p in self.udp if not _port_free(p, socket.SOCK_DGRAM)]
        if taken:
            pytest.skip("no network namespace here (unshare --net) and the recipe's ports "
                        f"are in use: {', '.join(taken)}")
        return self

    def wrap(self, argv) -> list[str]:
        """``argv`` as a command that runs on this loopback."""
        if not self.isolated:
            return list(argv)
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net", "--", *argv]

    def wait_tcp(self, port: int, timeout: float = 10.0) -> bool:
        """Wait until something accepts TCP connections on 127.0.0.1:``port`` here."""
        import sys

        probe = ("import socket, sys, time\n"
                 "end = time.monotonic() + float(sys.argv[2])\n"
                 "while time.monotonic() < end:\n"
                 "    try:\n"
                 "        socket.create_connection(('127.0.0.1', int(sys.argv[1])), 0.2).close()\n"
                 "        sys.exit(0)\n"
                 "    except OSError:\n"
                 "        time.sleep(0.02)\n"
                 "sys.exit(1)\n")
        cmd = self.wrap([sys.executable, "-c", probe, str(port), str(timeout)])
        return subprocess.run(cmd, timeout=timeout + 10).returncode == 0

    def __exit__(self, *exc: object) -> None:
        if self.holder is not None:
            self.holder.kill()
            self.holder.wait()
            self.holder.stdout.close()
            self.holder = None


def kill_group(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """End ``proc`` (started with ``start_new_session=True``, so the leader of its own
    process group) and every process it started: SIGTERM to the group, SIGKILL after
    ``timeout`` s."""
    import signal
    import time

    def alive() -> bool:
        proc.poll()                    # reap the leader: a zombie still counts in its group
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return False
        return True

    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not alive():
            return
        os.killpg(proc.pid, sig)
        end = time.monotonic() + timeout
        while alive() and time.monotonic() < end:
            time.sleep(0.05)
