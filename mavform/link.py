"""MAVLink for ground stations and scripts: URLs, message builders, transports.

Every byte goes through pymavlink (MAVLink 2, the ``common`` dialect). A
:class:`MemoryLink` collects encoded datagrams in memory (the fast
co-simulation hands them to the simulator), :func:`open_link` opens a real
connection from a PX4-style URL through ``pymavlink.mavutil``. Both expose a
pymavlink ``MAVLink`` object as ``.mav``, so the builders below serve both.

MAVLink 2 signing: :func:`load_signing_key` reads a 32-byte key file and
:func:`setup_signing` turns pymavlink's signing on for a connection, a
:class:`MemoryLink` or a bare ``MAVLink`` object (see ``docs/safety.md``). Make a
key with ``python -m mavform.link --new-key KEY`` or ``head -c 32 /dev/urandom > KEY``.
"""

from __future__ import annotations

import math
import os
from typing import Iterable

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mavform.core.px4modes import MODES  # noqa: E402

GCS_SYSID = 245        # as MAVSDK; QGroundControl uses 255
GCS_COMPID = 190       # MAV_COMP_ID_MISSIONPLANNER

#: The UDP port PX4 SITL instance 0 sends its API / offboard link to.
API_PORT = 14540


def api_port(sysid: int, base: int = API_PORT) -> int:
    """The UDP port the vehicle of system id ``sysid`` sends its API link to: where its
    ground station (or MAVSDK) listens, ``udpin://127.0.0.1:PORT``.

    PX4 SITL, ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink`` (release/1.15):
    ``udp_offboard_port_remote=$((14540+px4_instance))``, and ``rcS`` sets
    ``MAV_SYS_ID $((px4_instance+1))``: port 14540 + system id - 1. ``mavform sitl``
    (``sitl/server.py``) sends vehicle ``i`` (system id ``i + 1``) there, and
    ``mavform leader/follower`` listen there by default. (That PX4 file also sends
    every instance above 9 to 14549; ``mavform sitl`` keeps one port per vehicle.)
    """
    return int(base) + int(sysid) - 1

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (ignore flags).
IGNORE_POS = 1 | 2 | 4
IGNORE_VEL = 8 | 16 | 32
IGNORE_ACC = 64 | 128 | 256
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

#: How a vehicle's STATUSTEXT begins when one of its failsafes acts (it leaves the
#: station's control: holds, returns, lands or terminates) ...
_FAILSAFE_ACTED = ("failsafe", "battery critical")
#: ... and when it only warns (PX4's GF_ACTION = 1 "warn", a low battery).
_FAILSAFE_WARNED = ("geofence", "battery low")


def vehicle_failsafe(text: str) -> str | None:
    """What a vehicle's STATUSTEXT says about its failsafes, the one place that reads it.

    Parameters
    ----------
    text : str
        The STATUSTEXT's text (chunks joined, NULs stripped).

    Returns
    -------
    ``"acted"`` when a failsafe of the vehicle acted: PX4's ``"Failsafe activated: ..."``,
    the simulator's ``"Failsafe: geofence breach, landing"`` and ``"Failsafe: vision
    lost, landing"``, ``"Battery critical (6 %)"``; a ground station in flight then
    stops and lands. ``"warning"`` for a failsafe condition the vehicle only reports
    (``"Geofence: z 1.62 > 1.50"`` before or without an action, ``"Battery low
    (14 %)"``). None for any other text (a crash, ``"Crash: ..."``, is not a failsafe).
    Case and leading white space are ignored.
    """
    t = text.lstrip().lower()
    if t.startswith(_FAILSAFE_ACTED):
        return "acted"
    if t.startswith(_FAILSAFE_WARNED):
        return "warning"
    return None


def normalise_url(url: str) -> str:
    """PX4/MAVSDK-style URL -> pymavlink connection string.

    ``udpin://0.0.0.0:14540`` -> ``udpin:0.0.0.0:14540``; ``udpout://h:p`` -> ``udpout:h:p``;
    ``udp://:14540`` (MAVSDK's older form) -> ``udpin:0.0.0.0:14540``;
    ``serial:///dev/ttyUSB0:921600`` -> ``/dev/ttyUSB0,921600``. pymavlink forms
    (``udpin:...``) pass through.
    """
    if not isinstance(url, str) or not url:
        raise ValueError(f"MAVLink URL must be a non-empty string, got {url!r}")
    if "://" not in url:
        if url.split(":", 1)[0] in ("udpin", "udpout", "udp", "tcp", "tcpin"):
            return url
        raise ValueError(f"unsupported MAVLink URL {url!r} (use udpin://HOST:PORT, "
                         "udpout://HOST:PORT or serial:///dev/DEVICE:BAUD)")
    scheme, rest = url.split("://", 1)
    if scheme in ("udpin", "udpout", "tcp", "tcpin"):
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"MAVLink URL {url!r} needs HOST:PORT")
        return f"{scheme}:{host or '0.0.0.0'}:{port}"
    if scheme == "udp":
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit():
            raise ValueError(f"MAVLink URL {url!r} needs HOST:PORT")
        return f"udpin:{host or '0.0.0.0'}:{port}"
    if scheme == "serial":
        dev, sep, baud = rest.rpartition(":")
        if not sep or not baud.isdigit():
            dev, baud = rest, "57600"
        return f"{dev},{baud}"
    raise ValueError(f"unsupported MAVLink URL scheme {scheme!r} in {url!r}")


def parse_datagram(mav, data) -> list | None:
    """``mav.parse_buffer(data)`` (pymavlink's parser, message by message), without the
    last ``parse_char(b"")`` when the datagram has been used up: on an empty buffer that
    call finds nothing and only clears ``have_prefix_error``, so the messages and the
    parser's state are those of ``parse_buffer``."""
    m = mav.parse_char(data)
    if m is None:
        return None
    ret = [m]
    while len(mav.buf) - mav.buf_index > 0:
        m = mav.parse_char(b"")
        if m is None:
            return ret
        ret.append(m)
    mav.have_prefix_error = False      # all the skipped call would have done
    return ret


class _Sink:
    """File-like object collecting each written datagram."""

    def __init__(self):
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))


class MemoryLink:
    """An in-memory MAVLink endpoint: ``mav`` encodes into :meth:`take`, :meth:`feed` decodes."""

    def __init__(self, sysid: int = GCS_SYSID, compid: int = GCS_COMPID):
        self._sink = _Sink()
        self.mav = mavlink2.MAVLink(self._sink, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.bad = 0

    @property
    def pending(self) -> bool:
        """True when encoded datagrams wait in :meth:`take`."""
        return bool(self._sink.out)

    def take(self) -> list[bytes]:
        out, self._sink.out = self._sink.out, []
        return out

    def feed(self, data: bytes) -> list:
        try:
            msgs = parse_datagram(self.mav, data)
        except Exception:  # a corrupt datagram never stops the station
            self.bad += 1
            return []
        if not msgs:
            return []
        if len(msgs) == 1:
            return msgs if msgs[0]._type != "BAD_DATA" else []
        return [m for m in msgs if m._type != "BAD_DATA"]


class PortTaken(ValueError):
    """A ``udpin`` port some other socket is already bound to."""


def check_udpin_free(url: str) -> None:
    """Raise :class:`PortTaken` when ``url`` is ``udpin`` and its UDP port is bound already.

    pymavlink binds ``udpin`` with SO_REUSEADDR, and on Linux two sockets that both set
    it share a UDP port without a word (each datagram then reaches one of them): two
    ground stations on one port each end with "no HEARTBEAT". A bind without
    SO_REUSEADDR fails while any socket holds the port, which is the test made here.
    """
    import errno
    import socket

    conn = normalise_url(url)
    scheme, _, rest = conn.partition(":")
    if scheme != "udpin":
        return
    host, _, port = rest.rpartition(":")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, int(port)))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PortTaken(f"{url}: UDP port {port} is already taken by another "
                                "process") from None


def open_link(url: str, sysid: int = GCS_SYSID, compid: int = GCS_COMPID,
              exclusive: bool = False):
    """Open a real MAVLink connection (pymavlink mavutil) from a PX4-style URL.

    With ``exclusive``, a ``udpin`` port that another socket holds is refused
    (:class:`PortTaken`, see :func:`check_udpin_free`) instead of shared."""
    from pymavlink import mavutil

    conn = normalise_url(url)
    if exclusive:
        check_udpin_free(url)
    try:
        m = mavutil.mavlink_connection(conn, source_system=sysid, source_component=compid,
                                       dialect="common", autoreconnect=True)
    except OSError as exc:
        raise ValueError(f"cannot open MAVLink {url}: {exc.strerror or exc}") from None
    return m


# ------------------------------------------------------------------ signing
SIGNING_KEY_BYTES = 32
_SIGNING_EPOCH = 1420070400  # 2015-01-01, origin of MAVLink signing time stamps
_signing_link_id = 0


def load_signing_key(path) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``.

    The file holds the 32 raw bytes (``head -c 32 /dev/urandom > key``), or the key as
    64 hexadecimal digits (whitespace ignored). Raises ValueError with one line.
    """
    import re
    from pathlib import Path

    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"signing key {path}: cannot read ({exc.strerror})") from None
    if len(raw) == SIGNING_KEY_BYTES:
        return raw
    text = re.sub(rb"\s+", b"", raw)
    if len(text) == 2 * SIGNING_KEY_BYTES and re.fullmatch(rb"[0-9A-Fa-f]+", text):
        return bytes.fromhex(text.decode())
    raise ValueError(f"signing key {path}: expected 32 raw bytes or 64 hex digits, got "
                     f"{len(raw)} bytes (make one with: head -c 32 /dev/urandom > {path})")


def write_signing_key(path) -> bytes:
    """Write a new random key to ``path`` (32 raw bytes, mode 0600); returns it."""
    key = os.urandom(SIGNING_KEY_BYTES)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return key


def setup_signing(target, key: bytes, sign_outgoing: bool = True,
                  allow_unsigned=None, link_id: int | None = None,
                  initial_timestamp: int | None = None):
    """Turn on MAVLink 2 signing (pymavlink's) for ``target``; returns ``target``.

    Parameters
    ----------
    target : pymavlink mavfile, MemoryLink, or pymavlink ``MAVLink``
        A connection from :func:`open_link` uses its ``setup_signing``; a
        :class:`MemoryLink` or a bare ``MAVLink`` object gets the same settings on
        its ``.signing``.
    key : bytes
        The 32-byte secret (:func:`load_signing_key`).
    sign_outgoing : bool
        Sign every frame sent.
    allow_unsigned : callable ``(mav, msg_id) -> bool``, iterable of message ids, or None
        Which unsigned (or badly signed) incoming frames to accept anyway; None
        refuses them all (they come out of the parser as BAD_DATA, "Invalid signature").
    link_id : int or None
        Signing link id (0..255); default a new one per call, as mavutil does.
    initial_timestamp : int or None
        10 us units since 2015-01-01; default now.
    """
    global _signing_link_id
    key = bytes(key)
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"a MAVLink signing key has {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    cb = allow_unsigned
    if cb is not None and not callable(cb):
        ok = frozenset(int(i) for i in cb)

        def cb(mav, msg_id, ok=ok):
            return msg_id in ok
    if link_id is None:
        link_id = _signing_link_id
        _signing_link_id = min(_signing_link_id + 1, 255)
    if initial_timestamp is None:
        import time

        initial_timestamp = int(max(time.time() - _SIGNING_EPOCH, 0.0) * 100_000)
    if hasattr(target, "setup_signing"):     # a mavutil connection
        target.setup_signing(key, sign_outgoing=sign_outgoing, allow_unsigned_callback=cb,
                             initial_timestamp=initial_timestamp, link_id=link_id)
        return target
    mav = getattr(target, "mav", target)
    sg = mav.signing
    sg.secret_key = key
    sg.sign_outgoing = sign_outgoing
    sg.allow_unsigned_callback = cb
    sg.link_id = int(link_id)
    sg.timestamp = int(initial_timestamp)
    return target


def undo_stream_timestamp(signing, buf: bytes, saved: dict) -> None:
    """Put back the stream time stamp that pymavlink recorded for a frame it then
    refused for its signature (it records the stamp before it checks the hash, so a
    forged frame with a future stamp would lock out the real sender). ``signing`` is
    the parser's ``MAVLinkSigning``, ``buf`` the signed MAVLink 2 frame, ``saved`` a
    copy of ``signing.stream_timestamps`` from before the frame was parsed."""
    if len(buf) <= 13:
        return
    k = (buf[-13], buf[5], buf[6])          # (link id, system id, component id)
    ts = signing.stream_timestamps
    if k in saved:
        ts[k] = saved[k]
    else:
        ts.pop(k, None)


def signing_counts(target) -> dict:
    """pymavlink's signing counters of ``target`` (good, bad, unsigned accepted, refused)."""
    sg = getattr(target, "mav", target).signing
    return {"good": sg.goodsig_count, "bad": sg.badsig_count, "unsigned": sg.unsigned_count,
            "refused": sg.reject_count}


# ----------------------------------------------------------------- builders
def kill(mav, target: int) -> None:
    """Motors off now, in the air too (MAVSDK ``kill()``: ARM_DISARM p1 = 0, p2 = 21196)."""
    arm(mav, target, arm=False, force=True)


def heartbeat(mav) -> None:
    mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                       mavlink2.MAV_STATE_ACTIVE)


def command_long(mav, target: int, command: int, params: Iterable[float] = (),
                 confirmation: int = 0, target_comp: int = 1) -> None:
    p = list(params) + [math.nan] * (7 - len(list(params)))
    mav.command_long_send(target, target_comp, command, confirmation, *p[:7])


def arm(mav, target: int, arm: bool = True, force: bool = False) -> None:
    command_long(mav, target, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                 [1.0 if arm else 0.0, 21196.0 if force else 0.0])


def set_mode(mav, target: int, name: str, armed: bool = False) -> None:
    """DO_SET_MODE with PX4 main/sub modes (as MAVSDK sends it); ``name`` a key of
    :data:`mavform.core.px4modes.MODES`."""
    main, sub = MODES[name.upper()]
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if armed else 0)
    command_long(mav, target, mavlink2.MAV_CMD_DO_SET_MODE, [base, main, sub])


def land(mav, target: int) -> None:
    command_long(mav, target, mavlink2.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan,
                                                          math.nan])


#: The geodetic origin a station gives a MOCAP-only vehicle when its fleet file names
#: none: PX4 SITL's default home (lat, lon in deg, alt in m AMSL), so logs, QGC's map
#: and a real PX4 all agree. A lab sets its own in the fleet file (``[fleet] origin``).
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)


def set_gps_global_origin(mav, target: int, origin=DEFAULT_ORIGIN, time_usec: int = 0) -> None:
    """SET_GPS_GLOBAL_ORIGIN (48): the geodetic position of the local frame's (0, 0, 0).

    A PX4 whose position comes only from external vision has no global position
    until it gets one (``mavlink/mavlink_receiver.cpp`` hands it to EKF2, which then
    reports GPS_GLOBAL_ORIGIN and HOME_POSITION): without it Hold, Return and
    Mission are unavailable and arming in Hold is refused.
    """
    lat, lon, alt = (float(v) for v in origin)
    mav.set_gps_global_origin_send(target, round(lat * 1e7), round(lon * 1e7),
                                   round(alt * 1000.0), int(time_usec))


def check_origin(origin) -> tuple[float, float, float]:
    """``origin`` as (lat deg, lon deg, alt m AMSL), or ValueError naming what is wrong."""
    try:
        lat, lon, alt = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise ValueError(f"origin must be [lat, lon, alt] (deg, deg, m AMSL), got {origin!r}") \
            from None
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ValueError(f"origin latitude must be in -90..90 deg, got {lat!r}")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise ValueError(f"origin longitude must be in -180..180 deg, got {lon!r}")
    if not (math.isfinite(alt) and -1000.0 <= alt <= 9000.0):
        raise ValueError(f"origin altitude must be in -1000..9000 m AMSL, got {alt!r}")
    return lat, lon, alt


def set_message_interval(mav, target: int, msg_id: int, interval_us: float) -> None:
    command_long(mav, target, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, interval_us])


def position_target(mav, target: int, time_ms: int, pos=None, vel=None, acc=None,
                    yaw: float | None = None, yaw_rate: float | None = None) -> int:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED; returns the type_mask sent.

    Groups given as None are ignored (their bits set), as MAVSDK does.
    """
    mask = 0
    if pos is None:
        mask |= IGNORE_POS
        pos = (0.0, 0.0, 0.0)
    if vel is None:
        mask |= IGNORE_VEL
        vel = (0.0, 0.0, 0.0)
    if acc is None:
        mask |= IGNORE_ACC
        acc = (0.0, 0.0, 0.0)
    if yaw is None:
        mask |= IGNORE_YAW
        yaw = 0.0
    if yaw_rate is None:
        mask |= IGNORE_YAW_RATE
        yaw_rate = 0.0
    mav.set_position_target_local_ned_send(
        int(time_ms) & 0xFFFFFFFF, target, 1, mavlink2.MAV_FRAME_LOCAL_NED, mask,
        pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], acc[0], acc[1], acc[2], yaw, yaw_rate)
    return mask


_COV_CACHE: dict = {}      # (pos_sigma, att_sigma) -> covariance (copied per message)


def vision_position_estimate(mav, usec: int, pos, rpy, pos_sigma: float, att_sigma: float,
                             reset_counter: int = 0) -> None:
    """VISION_POSITION_ESTIMATE (NED) with a diagonal covariance from the MOCAP accuracy.

    The 21 floats are the upper triangle of the 6x6 covariance of (x, y, z, roll,
    pitch, yaw), row-major: the variances sit at indices 0, 6, 11, 15, 18, 20.
    """
    key = (pos_sigma, att_sigma)
    cov = _COV_CACHE.get(key)
    if cov is None:
        cov = [0.0] * 21
        pv = pos_sigma * pos_sigma
        av = att_sigma * att_sigma
        cov[0] = cov[6] = cov[11] = pv
        cov[15] = cov[18] = cov[20] = av
        if len(_COV_CACHE) > 64:
            _COV_CACHE.clear()
        _COV_CACHE[key] = cov
    mav.vision_position_estimate_send(int(usec), pos[0], pos[1], pos[2], rpy[0], rpy[1], rpy[2],
                                      cov[:], reset_counter)


def main(argv=None) -> int:
    """``python -m mavform.link --new-key FILE``: write a new random signing key."""
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m mavform.link",
                                description="Make a MAVLink 2 signing key file (32 random bytes).")
    p.add_argument("--new-key", metavar="FILE", required=True, help="file to create (mode 0600)")
    args = p.parse_args(argv)
    try:
        write_signing_key(args.new_key)
    except OSError as exc:
        print(f"error: {args.new_key}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"wrote a 32-byte signing key to {args.new_key}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
