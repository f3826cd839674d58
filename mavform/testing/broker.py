"""A real MQTT broker for tests: mosquitto if installed, else amqtt's broker.

The broker runs as a subprocess listening on 127.0.0.1 only, on a free port::

    with Broker() as broker:
        bus = MqttBus(broker.url)
        ...
        broker.kill()      # simulate a crash
        broker.start()     # back on the same port

or as a pytest fixture::

    from mavform.testing.broker import broker_fixture
    broker = broker_fixture()                 # function-scoped fixture "broker"
    mqtt_server = broker_fixture("module")    # one broker for a module

A plain helper module (the pytest plugin, :mod:`mavform.testing.plugin`, uses it).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mavform.testing.procs import free_tcp_port as free_port  # noqa: F401 (re-exported)

HOST = "127.0.0.1"


def mosquitto_path() -> str | None:
    """The mosquitto executable, or None."""
    found = shutil.which("mosquitto")
    if found:
        return found
    for p in ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto", "/opt/homebrew/sbin/mosquitto"):
        if os.access(p, os.X_OK):
            return p
    return None


#: The broker configuration users run (``mosquitto -c examples/mosquitto.conf``: a link
#: to this package's copy, so an installed wheel has it too).
SHIPPED_CONF = Path(__file__).resolve().parent / "mosquitto.conf"


def mosquitto_conf(port: int) -> str:
    """The shipped ``examples/mosquitto.conf`` on ``port`` instead of 1883, with the
    broker's errors and warnings on stderr: the tests run the users' settings
    (``set_tcp_nodelay`` among them), not a copy of them."""
    lines = []
    for line in SHIPPED_CONF.read_text().splitlines():
        words = line.split()
        if words[:1] == ["listener"]:
            if words[2:] != [HOST]:
                raise RuntimeError(f"{SHIPPED_CONF}: the listener must be on {HOST}: {line!r}")
            line = f"listener {port} {HOST}"
        lines.append(line)
    return "\n".join(lines + ["log_dest stderr", "log_type error", "log_type warning", ""])


def amqtt_available() -> bool:
    try:
        import amqtt  # noqa: F401
    except ImportError:
        return False
    return True


def available_impls() -> list[str]:
    """Broker implementations that can run here (``"mosquitto"``, ``"amqtt"``)."""
    out = []
    if mosquitto_path():
        out.append("mosquitto")
    if amqtt_available():
        out.append("amqtt")
    return out


def port_open(port: int, host: str = HOST, timeout: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


class Broker:
    """An MQTT broker subprocess on 127.0.0.1.

    Parameters
    ----------
    port : int, optional
        Port to listen on; default a free one (kept across restarts).
    impl : {"auto", "mosquitto", "amqtt"}
        Which broker; "auto" prefers mosquitto.
    start_timeout : float
        Seconds to wait for the port to accept connections.
    """

    def __init__(self, port: int | None = None, impl: str = "auto", start_timeout: float = 10.0):
        if impl == "auto":
            impls = available_impls()
            if not impls:
                raise RuntimeError("no MQTT broker available: install mosquitto or amqtt")
            impl = impls[0]
        if impl not in ("mosquitto", "amqtt"):
            raise ValueError(f"unknown broker {impl!r}")
        self.impl = impl
        self.port = port or free_port()
        self.start_timeout = start_timeout
        self.proc: subprocess.Popen | None = None
        self._dir = tempfile.TemporaryDirectory(prefix="mavform-broker-")
        self._log_path = Path(self._dir.name) / "broker.log"

    @property
    def url(self) -> str:
        return f"mqtt://{HOST}:{self.port}"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _command(self) -> list[str]:
        d = Path(self._dir.name)
        if self.impl == "mosquitto":
            conf = d / "mosquitto.conf"
            conf.write_text(mosquitto_conf(self.port))
            return [mosquitto_path(), "-c", str(conf)]
        conf = d / "amqtt.yaml"
        conf.write_text(
            "listeners:\n"
            "  default:\n"
            "    type: tcp\n"
            f"    bind: {HOST}:{self.port}\n"
            "plugins:\n"
            "  amqtt.plugins.authentication.AnonymousAuthPlugin:\n"
            "    allow_anonymous: true\n"
        )
        return [sys.executable, "-m", "amqtt.scripts.broker_script", "-c", str(conf)]

    def start(self) -> Broker:
        """Start (or restart) the broker and wait until the port accepts connections."""
        if self.running:
            return self
        log = open(self._log_path, "ab")
        try:
            self.proc = subprocess.Popen(self._command(), stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL)
        finally:
            log.close()
        deadline = time.monotonic() + self.start_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.impl} exited with {self.proc.returncode}: {self.log()[-500:]}")
            if port_open(self.port):
                return self
            time.sleep(0.02)
        self.stop()
        raise RuntimeError(f"{self.impl} did not listen on {HOST}:{self.port} within "
                           f"{self.start_timeout:g} s: {self.log()[-500:]}")

    def kill(self) -> None:
        """Kill the broker abruptly (SIGKILL), as a crash would."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.proc = None

    def stop(self) -> None:
        """Stop the broker (SIGTERM, then SIGKILL after 3 s)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None

    def log(self) -> str:
        try:
            return self._log_path.read_text(errors="replace")
        except OSError:
            return ""

    def close(self) -> None:
        self.stop()
        self._dir.cleanup()

    def __enter__(self) -> Broker:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def broker_fixture(scope: str = "function", impl: str = "auto"):
    """A pytest fixture factory: ``broker = broker_fixture()`` in a test module.

    The fixture yields a started :class:`Broker` and stops it afterwards.
    """
    import pytest

    @pytest.fixture(scope=scope)
    def _broker():
        b = Broker(impl=impl)
        b.start()
        try:
            yield b
        finally:
            b.close()

    return _broker
