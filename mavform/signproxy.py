"""A MAVLink 2 signing relay for clients that cannot sign (MAVSDK, QGroundControl).

The MAVSDK Python package has no signing API, so a MAVSDK script cannot talk to a
vehicle that requires signing (``mavform sitl --signing-key``, a PX4 with a key
set through SETUP_SIGNING). :class:`SigningRelay` sits between the two:

    vehicle  <-- signed -->  SigningRelay  <-- unsigned, 127.0.0.1 only -->  client

* Frames from the vehicle must carry a valid signature of the key (RADIO_STATUS
  excepted, as PX4 does for radios that inject it); they are passed on unsigned,
  with their system/component ids and sequence number. Unsigned and wrongly signed
  frames, replays (an old time stamp) and frames of message ids the relay cannot
  check are refused, counted, and reported on the log at most once a second per cause.
* Frames from the client are signed with the key and sent to the vehicle with the
  client's own system/component ids, sequence number and message content. MAVLink 1
  frames are sent on as MAVLink 2 (only MAVLink 2 can carry a signature).

Every frame is decoded and encoded by pymavlink (the ``all`` dialect, a superset
of ``common``); one thread waits in ``select`` on both sockets, so a frame is
passed on as soon as it arrives (no polling).

In a script: ``relay = SigningRelay(url, key); sdk.add_any_connection(relay.client_url);
relay.start()``; ``offboard/common.py`` does this for ``--signing-key``. For any
other client: ``python -m mavform.signproxy --signing-key lab.key --vehicle
udpin://0.0.0.0:14540 --client udpout://127.0.0.1:14550``. The client side is the
trust boundary: anything that reaches it gets signed, so it stays on 127.0.0.1.
"""

from __future__ import annotations

import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Self

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import all as mavall

from mavform.link import (
    _SIGNING_EPOCH,
    load_signing_key,
    normalise_url,
    open_link,
    setup_signing,
    undo_stream_timestamp,
)

__all__ = ["SigningRelay", "free_udp_port", "main"]

#: Message ids accepted unsigned from the vehicle side (RADIO_STATUS, as PX4).
UNSIGNED_OK = frozenset({mavall.MAVLINK_MSG_ID_RADIO_STATUS})
_LOG_EVERY = 1.0        # s between two log lines of one cause
_IDLE = 0.2             # s: the select timeout, only to notice stop() (not the hot path)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _now_stamp() -> int:
    """The MAVLink signing time stamp of now (10 us units since 2015-01-01)."""
    return int(max(time.time() - _SIGNING_EPOCH, 0.0) * 100_000)


def _is_loopback(host: str) -> bool:
    try:
        return socket.gethostbyname(host).startswith("127.")
    except OSError:
        return False


class SigningRelay:
    """Verify and strip signatures from the vehicle, sign what the client sends.

    Parameters
    ----------
    vehicle_url : str
        The vehicle side, as a MAVSDK/PX4 URL (``udpin://0.0.0.0:14540``,
        ``udpout://host:port``, ``serial:///dev/ttyUSB0:921600``) or a pymavlink
        ``udpin:``/``udpout:`` string. Opened at once (a udpin port is bound).
    key : bytes
        The 32-byte signing key (:func:`mavform.link.load_signing_key`).
    client : str or None
        The client side. ``udpout://127.0.0.1:PORT``: the relay sends to a client
        that listens there (MAVSDK ``udpin://127.0.0.1:PORT``, QGroundControl on
        14550); ``udpin://127.0.0.1:PORT``: the relay listens there and answers the
        client that sent last (MAVSDK ``udpout://``). Default: a free port, client
        listening (see :attr:`client_url`). Only loopback hosts unless
        ``allow_remote_client``.
    log : callable ``(str) -> None`` or None
        Where refusals and errors are said (one line each); default stderr.
    link_id : int or None
        Signing link id of the frames the relay signs; default a new one per relay.
    allow_unsigned : iterable of int
        Message ids accepted unsigned from the vehicle (default RADIO_STATUS).
    allow_remote_client : bool
        Allow a non-loopback client address (anything that reaches it gets signed).
    """

    def __init__(self, vehicle_url: str, key: bytes, client: str | None = None, *,
                 log: Callable[[str], None] | None = None, link_id: int | None = None,
                 allow_unsigned=UNSIGNED_OK, allow_remote_client: bool = False):
        self.vehicle_url = vehicle_url
        self._log = log if log is not None else (
            lambda text: print(f"signproxy: {text}", file=sys.stderr, flush=True))
        # -- the client side (a plain loopback UDP socket; MAVLink bytes below are pymavlink's)
        if client is None:
            client = f"udpout://127.0.0.1:{free_udp_port()}"
        conn = normalise_url(client)
        kind, _, rest = conn.partition(":")
        host, _, port = rest.rpartition(":")
        if kind not in ("udpin", "udpout") or not port.isdigit():
            raise ValueError(f"client side {client!r}: use udpout://127.0.0.1:PORT or "
                             "udpin://127.0.0.1:PORT")
        host = host or "127.0.0.1"
        if host in ("0.0.0.0", "") or (not allow_remote_client and not _is_loopback(host)):
            raise ValueError(f"client side {client!r}: only a 127.0.0.1 address (anything "
                             "that reaches the relay gets signed)")
        self._csock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if kind == "udpout":
                self._csock.bind(("127.0.0.1" if _is_loopback(host) else "0.0.0.0", 0))
                self._client_addr: tuple | None = (socket.gethostbyname(host), int(port))
                self._client_fixed = True
                self.client_url = f"udpin://{host}:{port}"
            else:
                self._csock.bind((host, int(port)))
                self._client_addr = None
                self._client_fixed = False
                self.client_url = f"udpout://{host}:{self._csock.getsockname()[1]}"
        except OSError as exc:
            self._csock.close()
            raise ValueError(f"client side {client}: {exc.strerror or exc}") from None
        self._csock.setblocking(False)
        # -- the vehicle side: a pymavlink connection, used as a transport only
        try:
            self._conn = open_link(vehicle_url)
        except ValueError:
            self._csock.close()
            raise
        # -- pymavlink codecs: verify (from the vehicle), strip, sign (to the vehicle)
        self._vrx = mavall.MAVLink(None)
        self._vrx.robust_parsing = True
        # Accept a new stream whatever the vehicle's clock says (a MOCAP-only PX4 has no
        # real-time clock): initial time stamp 0. Replays within a stream are refused.
        setup_signing(self._vrx, key, sign_outgoing=False, allow_unsigned=allow_unsigned,
                      initial_timestamp=0)
        self._plain = mavall.MAVLink(None)               # re-encodes unsigned, for the client
        self._crx = mavall.MAVLink(None)                 # parses the client's frames
        self._crx.robust_parsing = True
        self._signer = mavall.MAVLink(None)
        setup_signing(self._signer, key, link_id=link_id)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._said: dict[str, float] = {}
        self.counts = {"from_vehicle": 0, "to_vehicle": 0, "refused_unsigned": 0,
                       "refused_bad_signature": 0, "refused_unknown_id": 0,
                       "bad_frames": 0, "client_dropped": 0, "no_client_yet": 0}
        self.error: str | None = None

    # ------------------------------------------------------------------ life
    def start(self) -> Self:
        """Relay in a background (daemon) thread until :meth:`close`."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="signproxy", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close both sides (the vehicle port is free again)."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        for obj in (self._conn, self._csock, self._wake_r, self._wake_w):
            try:
                obj.close()
            except OSError:
                pass

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def summary(self) -> str:
        """One line: what was refused (for an error message), or ''."""
        c = self.counts
        parts = []
        if c["refused_unsigned"]:
            parts.append(f"{c['refused_unsigned']} refused unsigned (no key on the vehicle?)")
        if c["refused_bad_signature"]:
            parts.append(f"{c['refused_bad_signature']} refused with a bad signature "
                         "(another key?)")
        if c["refused_unknown_id"]:
            parts.append(f"{c['refused_unknown_id']} refused of unknown message ids")
        if not parts:
            return ""
        return (f"signing relay: {c['from_vehicle']} frames from the vehicle passed, "
                + ", ".join(parts))

    # ------------------------------------------------------------------ loop
    def _say(self, cause: str, text: str) -> None:
        now = time.monotonic()
        if now - self._said.get(cause, -1e9) >= _LOG_EVERY:
            self._said[cause] = now
            self._log(text)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                vfd = getattr(self._conn, "fd", None)
                fds = [self._csock, self._wake_r] + ([vfd] if vfd is not None else [])
                # No fd for the vehicle side (some serial ports): poll it every 1 ms.
                ready, _, _ = select.select(fds, [], [], _IDLE if vfd is not None else 0.001)
                if self._stop.is_set():
                    break
                if vfd is None or vfd in ready:
                    self._drain_vehicle()
                if self._csock in ready:
                    self._drain_client()
        except Exception as exc:  # noqa: BLE001 - a dead serial port, a closed socket
            if not self._stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"
                self._log(f"relay stopped: {self.error}")

    def _drain_vehicle(self) -> None:
        for _ in range(256):                 # one datagram (or a serial chunk) per recv
            data = self._conn.recv(4096)
            if not data:
                return
            self._from_vehicle(bytes(data) if not isinstance(data, bytes) else data)

    def _drain_client(self) -> None:
        for _ in range(256):
            try:
                data, addr = self._csock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:                  # ICMP port unreachable from a closed client
                return
            if self._client_fixed:
                if addr != self._client_addr:
                    self.counts["client_dropped"] += 1
                    continue
            else:
                self._client_addr = addr
            self._from_client(data)

    # ------------------------------------------------------------------ frames
    def _from_vehicle(self, data: bytes) -> None:
        """Verify each frame of ``data`` and pass it on unsigned."""
        p = self._vrx
        ts = p.signing.stream_timestamps
        before = dict(ts)
        m = p.parse_char(data)
        out = []
        while m is not None:
            if isinstance(m, mavall.MAVLink_bad_data):
                self._vehicle_refused(m, before)
            elif isinstance(m, mavall.MAVLink_unknown):
                # pymavlink returns unknown ids before it checks the CRC or signature
                self.counts["refused_unknown_id"] += 1
                self._say("unknown", f"refused {m.get_type()} from the vehicle (unknown "
                                     "message id: its signature cannot be checked)")
            else:
                q = self._plain
                q.srcSystem, q.srcComponent, q.seq = (m.get_srcSystem(), m.get_srcComponent(),
                                                      m.get_seq())
                out.append(m.pack(q))
                self.counts["from_vehicle"] += 1
            before = dict(ts)
            m = p.parse_char(b"")
        if out:
            if self._client_addr is None:
                self.counts["no_client_yet"] += len(out)
                return
            try:
                self._csock.sendto(b"".join(out), self._client_addr)
            except OSError:
                pass                          # the client is not listening (yet)

    def _vehicle_refused(self, m, before: dict) -> None:
        buf = bytes(m.data)
        v2 = len(buf) >= 10 and buf[0] == mavall.PROTOCOL_MARKER_V2
        if "signature" not in str(getattr(m, "reason", "")):
            self.counts["bad_frames"] += 1
            return
        signed = v2 and bool(buf[2] & mavall.MAVLINK_IFLAG_SIGNED)
        msg_id = (buf[7] | (buf[8] << 8) | (buf[9] << 16)) if v2 else (
            buf[5] if len(buf) > 5 else -1)
        src = buf[5] if v2 else (buf[3] if len(buf) > 3 else -1)
        if signed and len(buf) > 13:
            # A forged frame with a future time stamp must not lock out the vehicle.
            undo_stream_timestamp(self._vrx.signing, buf, before)
            self.counts["refused_bad_signature"] += 1
            n = self.counts["refused_bad_signature"]
            self._say("bad", f"refused msg {msg_id} from {src}: bad signature (another key, "
                             f"or a replay); {n} so far")
        else:
            self.counts["refused_unsigned"] += 1
            n = self.counts["refused_unsigned"]
            self._say("unsigned", f"refused msg {msg_id} from {src}: unsigned (does the "
                                  f"vehicle have the key?); {n} so far")

    def _from_client(self, data: bytes) -> None:
        """Sign each frame of ``data`` with the client's ids and send it to the vehicle."""
        s = self._signer
        m = self._crx.parse_char(data)
        out = []
        while m is not None:
            if isinstance(m, mavall.MAVLink_bad_data):
                self.counts["bad_frames"] += 1
            elif isinstance(m, mavall.MAVLink_unknown):
                self.counts["client_dropped"] += 1
                self._say("client_unknown", "dropped a client frame of an unknown message id")
            else:
                s.srcSystem, s.srcComponent, s.seq = (m.get_srcSystem(), m.get_srcComponent(),
                                                      m.get_seq())
                # Time stamps: at least now, and never behind the vehicle's (as mavutil).
                sg = s.signing
                sg.timestamp = max(sg.timestamp, self._vrx.signing.timestamp, _now_stamp())
                out.append(m.pack(s))
                self.counts["to_vehicle"] += 1
            m = self._crx.parse_char(b"")
        for buf in out:                       # one frame per datagram, as PX4 expects
            self._conn.write(buf)


# ---------------------------------------------------------------------- CLI
def main(argv=None) -> int:
    """``python -m mavform.signproxy``: run a relay in the foreground until Ctrl-C."""
    import argparse
    import json
    import signal

    p = argparse.ArgumentParser(
        prog="python -m mavform.signproxy",
        description="MAVLink 2 signing relay: a client without signing (MAVSDK, QGroundControl, "
                    "a pymavlink script) talks to a vehicle that requires signing. Frames from "
                    "the vehicle are verified and passed on unsigned; frames from the client "
                    "are signed with the key (keeping the client's ids and content).",
        epilog="Example: python -m mavform.signproxy --signing-key lab.key --vehicle "
               "udpin://0.0.0.0:14540 --client udpout://127.0.0.1:14550  (QGroundControl), "
               "or --client udpout://127.0.0.1:14560 with MAVSDK on udpin://127.0.0.1:14560.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--signing-key", metavar="FILE", required=True,
                   help="the vehicle's 32-byte key (raw or 64 hex digits)")
    p.add_argument("--vehicle", metavar="URL", default="udpin://0.0.0.0:14540",
                   help="vehicle side: udpin://HOST:PORT, udpout://HOST:PORT or "
                        "serial:///dev/DEVICE:BAUD")
    p.add_argument("--client", metavar="URL", default="udpout://127.0.0.1:14550",
                   help="client side: udpout://127.0.0.1:PORT (the client listens there, e.g. "
                        "QGroundControl on 14550 or MAVSDK udpin://127.0.0.1:PORT) or "
                        "udpin://127.0.0.1:PORT (the relay listens; the client sends first)")
    p.add_argument("--allow-remote-client", action="store_true",
                   help="allow a client address other than 127.0.0.1 (anything that reaches "
                        "the relay is signed: use only on a trusted network)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--json", action="store_true", help="print the counters on stdout at the end")
    args = p.parse_args(argv)
    try:
        key = load_signing_key(args.signing_key)
        relay = SigningRelay(args.vehicle, key, args.client,
                             allow_remote_client=args.allow_remote_client)
    except ValueError as exc:
        print(f"signproxy: error: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: done.set())
    relay.start()
    print(f"signproxy: relaying {args.vehicle} (signed) <-> {args.client} (unsigned); "
          f"clients connect with {relay.client_url}", file=sys.stderr, flush=True)
    try:
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    relay.close()
    if args.json:
        print(json.dumps(relay.counts))
    print(f"signproxy: stopped; {relay.counts['from_vehicle']} frames from the vehicle, "
          f"{relay.counts['to_vehicle']} to it" + (f"; {relay.summary()}" if relay.summary()
                                                   else ""), file=sys.stderr)
    return 1 if relay.error else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
