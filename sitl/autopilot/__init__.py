"""The PX4-like MAVLink face of one simulated vehicle.

:class:`Autopilot` turns MAVLink datagrams into :class:`~sitl.api.VehicleAPI` calls
and a vehicle's :class:`~sitl.api.VehicleStatus` into PX4-style telemetry, exactly
as ``/work/shared/PROTOCOL.md`` describes (PX4 v1.14-v1.16 ``mavlink`` module;
clients: MAVSDK incl. the native ``mavsdk`` 4.x Python package, pymavlink, QGC).
It is a functional core: no sockets, threads or clocks. The caller passes the
vehicle time ``t`` (s since boot) to :meth:`Autopilot.receive` and
:meth:`Autopilot.poll`; ``poll`` returns the encoded datagrams due on each link.

Links
-----
Each link (default ``"api"`` and ``"gcs"``) has its own pymavlink encoder/parser
(MAVLink 2, srcSystem = ``vehicle.sysid``, srcComponent = 1), its own stream rates
and its own last sender (:attr:`Autopilot.peers`). The ``"api"`` link uses PX4's
ONBOARD profile, every other link the NORMAL profile plus the SITL extras that
``px4-rc.mavlink`` configures (50 Hz attitude/position on the GCS link).

Every bytes object returned is one complete MAVLink 2 frame; the transport may send
each as its own datagram or concatenate the frames of one ``poll``.

Signing
-------
:meth:`Autopilot.enable_signing` turns on MAVLink 2 message signing (pymavlink's
``MAVLink.signing``) on every link, as PX4 does with a key set through
SETUP_SIGNING: every frame sent is signed, and every frame received must carry a
valid signature from the same key (RADIO_STATUS excepted, as in PX4). Unsigned and
wrongly signed frames are dropped before they reach the vehicle, counted in
``stats()["signing_refused"]`` and reported by a STATUSTEXT (at most once per second
for each of the two causes).
"""

from __future__ import annotations

import math
import struct
import weakref
import zlib
from collections import Counter
from collections.abc import Iterable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from mavform.core import rotations
from mavform.core.px4modes import custom_mode, split_custom_mode
from mavform.link import undo_stream_timestamp
from sitl import mission as _mission
from sitl.api import (
    NAN,
    ActuatorSetpoint,
    AutoSub,
    MainMode,
    PositionSetpoint,
    RateSetpoint,
    Result,
    Severity,
    VehicleAPI,
    VehicleStatus,
    VisionMeasurement,
)
from sitl.geo import EARTH_RADIUS, ned_to_geodetic
from sitl.geo import geodetic_to_ne as _geodetic_to_ne
from sitl.params import MAV_PARAM_TYPE, decode_value, encode_value
from sitl.timesync import Timesync

__all__ = [
    "FLIGHT_SW_VERSION",
    "MINIMAL_RATES",
    "NORMAL_RATES",
    "ONBOARD_RATES",
    "PX4_CAPABILITIES",
    "Autopilot",
    "custom_mode",
    "ned_to_geodetic",
]

_M = mavlink2
_isfinite = math.isfinite

# -- identities ----------------------------------------------------------------------

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
COMPID = 1  # MAV_COMP_ID_AUTOPILOT1

# MAV_MODE_FLAG bits used by PX4's HEARTBEAT stream.
_F_CUSTOM = 1
_F_AUTO = 4
_F_GUIDED = 8
_F_STABILIZE = 16
_F_HIL = 32
_F_MANUAL = 64
_F_ARMED = 128

#: PX4's AUTOPILOT_VERSION capabilities (58607) without MAVLink FTP (32).
PX4_CAPABILITIES = 58607 & ~_M.MAV_PROTOCOL_CAPABILITY_FTP
#: 1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL (255).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255

_INT32_MAX = 2147483647
_F32_BEFORE_INT32_MAX = 2147483520.0  # nextafterf((float)INT32_MAX, 0)
_F32_AFTER_INT32_MAX = 2147483904.0  # nextafterf((float)INT32_MAX, inf)

# Limits beyond which an input is refused as absurd (not a PX4 rule; a SITL guard).
MAX_POSITION = 1000.0  # m, any local NED component
MAX_SPEED = 50.0  # m/s, norm
MAX_ACCEL = 100.0  # m/s^2, norm
MAX_RATE = 35.0  # rad/s (~2000 deg/s), body rate or yaw rate
MAX_YAW = 1000.0  # rad; finite yaws are wrapped, beyond this they are refused
MAX_EVENTS_PER_POLL = 32  # vehicle events turned into STATUSTEXT per poll (rest dropped)
#: Messages a vehicle with signing on accepts unsigned (PX4 ``accept_unsigned``: RADIO_STATUS).
SIGNING_UNSIGNED_OK = frozenset({109})
_SIGNING_EPOCH = 1420070400  # MAVLink signing timestamps count 10 us units from 2015-01-01

# -- stream tables -------------------------------------------------------------------

HEARTBEAT = 0
SYS_STATUS = 1
GPS_RAW_INT = 24
ATTITUDE = 30
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
GLOBAL_POSITION_INT = 33
SERVO_OUTPUT_RAW = 36
VFR_HUD = 74
POSITION_TARGET_LOCAL_NED = 85
HIGHRES_IMU = 105
TIMESYNC = 111
BATTERY_STATUS = 147
AUTOPILOT_VERSION = 148
HOME_POSITION = 242
EXTENDED_SYS_STATE = 245
ODOMETRY = 331
GPS_GLOBAL_ORIGIN = 49

#: Streams start (and re-start after SET_MESSAGE_INTERVAL) on this time grid (s), so
#: that the 100/50/10/5/1 Hz ones are due together, on the vehicle's 10 ms commander
#: ticks (PX4's mavlink module quantises them to its own loop in the same way).
STREAM_GRID = 0.010


def _on_grid(t: float) -> float:
    """``t`` (s) rounded up to the next multiple of :data:`STREAM_GRID`."""
    return math.ceil(t / STREAM_GRID - 1e-6) * STREAM_GRID


#: PX4 ``configure_streams_to_default`` MAVLINK_MODE_ONBOARD (v1.16), Hz.
#: GPS_RAW_INT is "unlimited" in PX4 (sent on every GPS update); 10 Hz here.
ONBOARD_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 5.0,
    EXTENDED_SYS_STATE: 5.0,
    ATTITUDE: 100.0,
    ATTITUDE_QUATERNION: 50.0,
    LOCAL_POSITION_NED: 30.0,
    GLOBAL_POSITION_INT: 50.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 0.5,
    ODOMETRY: 30.0,
    POSITION_TARGET_LOCAL_NED: 10.0,
    HIGHRES_IMU: 50.0,
    GPS_RAW_INT: 10.0,
    TIMESYNC: 10.0,
    VFR_HUD: 10.0,
    SERVO_OUTPUT_RAW: 10.0,
    GPS_GLOBAL_ORIGIN: 1.0,
}

#: MAVLINK_MODE_NORMAL (v1.16) with the SITL ``px4-rc.mavlink`` overrides on the
#: GCS link (50 Hz POSITION_TARGET_LOCAL_NED, LOCAL_POSITION_NED,
#: GLOBAL_POSITION_INT, ATTITUDE, ATTITUDE_QUATERNION, SERVO_OUTPUT_RAW), Hz.
NORMAL_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 1.0,
    EXTENDED_SYS_STATE: 1.0,
    ATTITUDE: 50.0,
    ATTITUDE_QUATERNION: 50.0,
    LOCAL_POSITION_NED: 50.0,
    GLOBAL_POSITION_INT: 50.0,
    HOME_POSITION: 0.5,
    BATTERY_STATUS: 0.5,
    POSITION_TARGET_LOCAL_NED: 50.0,
    GPS_RAW_INT: 5.0,
    VFR_HUD: 4.0,
    SERVO_OUTPUT_RAW: 50.0,
    GPS_GLOBAL_ORIGIN: 1.0,
}

#: PX4's MAVLINK_MODE_MINIMAL (the streams of it this SITL has), Hz: enough for
#: MAVSDK/QGC to connect and show health, for large co-simulations.
MINIMAL_RATES: dict[int, float] = {
    HEARTBEAT: 1.0,
    SYS_STATUS: 0.1,
    EXTENDED_SYS_STATE: 0.1,
    ATTITUDE: 10.0,
    GLOBAL_POSITION_INT: 5.0,
    GPS_RAW_INT: 0.5,
    HOME_POSITION: 0.1,
    VFR_HUD: 1.0,
}

PROFILES = {"onboard": ONBOARD_RATES, "normal": NORMAL_RATES, "minimal": MINIMAL_RATES}

# Commands.
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_MISSION_START = 300
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_NAV_LOITER_UNLIM = 17
CMD_DO_SET_MODE = 176
CMD_DO_REPOSITION = 192
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_PROTOCOL_VERSION = 519
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_MAGIC = 21196

#: Commands that change the vehicle: duplicates within the window are re-ACKed, not re-run.
_VEHICLE_COMMANDS = frozenset(
    {
        CMD_COMPONENT_ARM_DISARM,
        CMD_NAV_TAKEOFF,
        CMD_NAV_LAND,
        CMD_DO_SET_MODE,
        CMD_NAV_RETURN_TO_LAUNCH,
        CMD_NAV_LOITER_UNLIM,
        CMD_DO_REPOSITION,
        CMD_MISSION_START,
    }
)
#: Messages PX4 would offer that a SITL without them answers UNSUPPORTED for:
#: AVAILABLE_MODES (435), CURRENT_MODE (436), COMPONENT_INFORMATION (395),
#: COMPONENT_METADATA (397), COMPONENT_INFORMATION_BASIC (396), PROTOCOL_VERSION (300).
_UNSUPPORTED_REQUESTS = frozenset({300, 395, 396, 397, 435, 436, 437})

# MAVLink FTP opcodes and NAK codes (mavlink/mavlink_ftp.h).
_FTP_TERMINATE_SESSION, _FTP_RESET_SESSIONS = 1, 2
_FTP_FILE_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14, 16})  # list, open, remove, ...
_FTP_SESSION_OPS = frozenset({5, 7, 15})                           # read, write, burst
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_ERR_INVALID_SESSION, _FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 4, 7, 10

_NAN3 = (NAN, NAN, NAN)
_NAN21 = (NAN,) * 21
_MAG_NED = (0.21, 0.015, 0.43)  # gauss, a plausible Zurich field for HIGHRES_IMU


#: SET_POSITION_TARGET_* fields and their type_mask bits (a set bit: field ignored).
_SP_FIELDS = ((1, "x"), (2, "y"), (4, "z"), (8, "vx"), (16, "vy"), (32, "vz"), (64, "afx"),
              (128, "afy"), (256, "afz"), (1024, "yaw"), (2048, "yaw_rate"))


def _used_fields(m, tm: int, fields) -> tuple:
    """The values of ``fields`` (bit, name) that ``type_mask`` ``tm`` does not mask."""
    return tuple(getattr(m, name) for bit, name in fields if not tm & bit)


def _i(x: float, default: int, lo: int, hi: int) -> int:
    """Round a float into an integer field, NaN -> default, clamped to [lo, hi]."""
    if x != x or x in (math.inf, -math.inf):
        return default
    v = round(x)
    return lo if v < lo else min(v, hi)


def _pct(frac: float) -> int:
    """Fraction -> MAVLink battery percent (PX4 rounds up), -1 = unknown."""
    if not _isfinite(frac):
        return -1
    return _i(math.ceil(frac * 100.0), -1, 0, 100)


_F32_MAX = 3.4028234663852886e38
_INT_LIMITS = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _clamp_fields(msg) -> None:
    """Bring every field of ``msg`` into its wire type's range (float32 or intN)."""
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        v = getattr(msg, name)
        if ftype == "float":

            def f(x):
                return x if not _isfinite(x) else max(-_F32_MAX, min(_F32_MAX, x))
        elif ftype in _INT_LIMITS:
            lo, hi = _INT_LIMITS[ftype]

            def f(x, lo=lo, hi=hi):
                return min(hi, max(lo, int(x))) if _isfinite(float(x)) else 0
        else:
            continue
        setattr(msg, name, [f(x) for x in v] if isinstance(v, (list, tuple)) else f(v))


def _var_ok(v: float) -> float:
    """A variance as given if finite and >= 0, else NaN (unknown)."""
    return v if _isfinite(v) and v >= 0.0 else NAN


class _Link:
    """Per-link state: encoder/parser, stream schedule, outgoing param list, peer."""

    __slots__ = (
        "defaults",
        "mav",
        "name",
        "next_due",
        "param_due",
        "param_next",
        "peer",
        "profile",
        "sched",
        "stream",
        "timesync",
    )

    def __init__(
        self, name: str, sysid: int, profile: str, defaults: dict[int, float], stream: bool
    ):
        self.name = name
        self.mav = _M.MAVLink(None, srcSystem=sysid, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.profile = profile
        self.defaults = dict(defaults)
        # msgid -> [next_due_t or None (not started), interval_s]; missing = off
        self.sched: dict[int, list] = {}
        for mid, hz in self.defaults.items():
            if hz > 0:
                self.sched[mid] = [None, 1.0 / hz]
        self.peer: Any = None
        self.stream = stream
        self.param_next: int | None = None  # -1 = _HASH_CHECK pending, None = idle
        self.param_due = 0.0
        self.next_due = -math.inf  # earliest entry of sched / param stream
        self.timesync = Timesync()  # with this link's peer (lib/timesync)

    def reset_parser(self) -> bool:
        """Drop a partial frame left at the end of a datagram; True if there was one."""
        p = self.mav
        left = len(p.buf) - p.buf_index
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = _M.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        return left > 0


#: MAVLink message id -> the Autopilot method that handles it.
_HANDLER_NAMES = {
    0: "_h_heartbeat",
    4: "_h_ping",
    11: "_h_set_mode",
    20: "_h_param_request_read",
    21: "_h_param_request_list",
    23: "_h_param_set",
    39: "_h_mission_item",
    40: "_h_mission_request",
    41: "_h_mission_set_current",
    43: "_h_mission_request_list",
    44: "_h_mission_count",
    45: "_h_mission_clear_all",
    47: "_h_mission_ack",
    51: "_h_mission_request",
    73: "_h_mission_item",
    48: "_h_set_gps_global_origin",
    110: "_h_file_transfer_protocol",
    75: "_h_command_int",
    76: "_h_command_long",
    82: "_h_set_attitude_target",
    84: "_h_set_position_target_local_ned",
    86: "_h_set_position_target_global_int",
    102: "_h_vision_position_estimate",
    111: "_h_timesync",
    138: "_h_att_pos_mocap",
    139: "_h_set_actuator_control_target",
    331: "_h_odometry",
}
#: Stream message id -> the Autopilot method that builds it.
_BUILDER_NAMES = {
    HEARTBEAT: "_b_heartbeat",
    SYS_STATUS: "_b_sys_status",
    EXTENDED_SYS_STATE: "_b_extended_sys_state",
    ATTITUDE: "_b_attitude",
    ATTITUDE_QUATERNION: "_b_attitude_quaternion",
    LOCAL_POSITION_NED: "_b_local_position_ned",
    GLOBAL_POSITION_INT: "_b_global_position_int",
    HOME_POSITION: "_b_home_position",
    BATTERY_STATUS: "_b_battery_status",
    ODOMETRY: "_b_odometry",
    POSITION_TARGET_LOCAL_NED: "_b_position_target_local_ned",
    HIGHRES_IMU: "_b_highres_imu",
    GPS_RAW_INT: "_b_gps_raw_int",
    TIMESYNC: "_b_timesync",
    VFR_HUD: "_b_vfr_hud",
    SERVO_OUTPUT_RAW: "_b_servo_output_raw",
    AUTOPILOT_VERSION: "_b_autopilot_version",
    GPS_GLOBAL_ORIGIN: "_b_gps_global_origin",
}
_TABLES: dict = {}


def _method_table(cls, names: dict) -> dict:
    """Message id -> function of ``cls`` (its own overrides included) for ``names``
    (message id -> method name), made once per class and table: shared by every
    vehicle's autopilot, not a dict of bound methods per instance (100 autopilots,
    ~100 messages per second each)."""
    key = (cls, id(names))
    table = _TABLES.get(key)
    if table is None:
        table = _TABLES[key] = {mid: getattr(cls, name) for mid, name in names.items()}
    return table


class Autopilot:
    """PX4-like MAVLink endpoint of one vehicle (functional core, no I/O).

    Parameters
    ----------
    vehicle : VehicleAPI
        The simulated vehicle (physics, estimator, commander).
    links : iterable of str
        Link names. ``"api"`` gets PX4's ONBOARD stream profile, others NORMAL
        (+ SITL GCS extras), unless ``profiles`` says otherwise.
    profiles : dict, optional
        ``{link: "onboard" | "normal" | "minimal"}`` (PX4 MAVLINK_MODE_* tables).
    rates : dict, optional
        ``{link: {msgid: Hz}}`` overriding default rates (0 = off); this becomes the
        link's "default" that SET_MESSAGE_INTERVAL interval 0 restores.
    stream_links : iterable of str
        Links that carry a byte stream (serial) rather than datagrams: a partial
        frame at the end of ``data`` is kept for the next call instead of dropped.
    param_rate : float
        PARAM_VALUE messages per second when streaming the full list (<= 5 per poll).
    dedupe_window : float
        Seconds during which an identical vehicle command from the same sender is
        re-ACKed with the stored result instead of being executed again.

    Attributes
    ----------
    peers : dict
        Per link, the ``sender`` of the last datagram that held a valid message.
    rx, tx : collections.Counter
        Messages received / sent per MAVLink message id.
    bad_frames, refusals, ignored, handler_errors, unknown_ids : int
        Counters for the simulator's summary (see :meth:`stats`).
    """

    def __init__(
        self,
        vehicle: VehicleAPI,
        links: Iterable[str] = ("api", "gcs"),
        *,
        profiles: dict[str, str] | None = None,
        rates: dict[str, dict[int, float]] | None = None,
        stream_links: Iterable[str] = (),
        param_rate: float = 400.0,
        dedupe_window: float = 2.0,
    ):
        self.vehicle = vehicle
        self.sysid = int(vehicle.sysid)
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"vehicle.sysid must be 1..255, got {vehicle.sysid!r}")
        self.params = vehicle.params
        profiles = profiles or {}
        rates = rates or {}
        stream_links = set(stream_links)
        self._links: dict[str, _Link] = {}
        for name in links:
            prof = profiles.get(name, "onboard" if name == "api" else "normal")
            if prof not in PROFILES:
                raise ValueError(
                    f"link {name!r}: unknown profile {prof!r} (onboard|normal|minimal)"
                )
            defaults = dict(PROFILES[prof])
            for mid, hz in rates.get(name, {}).items():
                defaults[int(mid)] = float(hz)
            self._links[name] = _Link(name, self.sysid, prof, defaults, name in stream_links)
        if not self._links:
            raise ValueError("at least one link is needed")
        self._linklist = list(self._links.values())
        self.param_rate = float(param_rate)
        self.dedupe_window = float(dedupe_window)

        self._out: list[tuple[str, bytes]] = []
        self._next_due = -math.inf
        self._last_t = 0.0
        self._st: VehicleStatus | None = None
        # LOCAL_POSITION_NED (50 Hz) needs three fields of the status: a vehicle that
        # offers them alone (``local_position()``) spares building the whole status.
        self._local = getattr(vehicle, "local_position", None)
        self._geo_cache: tuple | None = None
        self._upload = None            # a mission upload in progress (sitl.mission.Upload)
        self._mission_seen = None      # (current, reached, total) last reported

        self._init_parameters()

        # commands: (src, comp, cmd) -> (key bytes, result, t, epoch, refusal state)
        self._dedupe: dict[tuple, tuple] = {}
        self._cmd_epoch = 0
        self._inputs = 0  # setpoints and vision handed to the vehicle (see _refusal_state)
        # warnings
        self._warn_last: dict[str, float] = {}
        self._warned_once: set[str] = set()
        self._text_id = 0

        # counters
        self.peers: dict[str, Any] = {n: None for n in self._links}
        self.rx: Counter = Counter()
        self.tx: Counter = Counter()
        self.bad_frames = 0
        self.refusals = 0
        self.ignored = 0
        self.handler_errors = 0
        self.unknown_ids = 0
        self.unknown_links = 0
        self.signing_refused = 0
        self.signing = False
        self.last_error: str | None = None

        # Message id -> handler function of this class (one table per class, shared).
        self._handlers = _method_table(type(self), _HANDLER_NAMES)
        self._builders = _method_table(type(self), _BUILDER_NAMES)   # id -> builder

    # ------------------------------------------------------------------ public API

    @property
    def links(self) -> list[str]:
        return list(self._links)

    def peer(self, link: str) -> Any:
        """The last sender seen on ``link`` (where replies and streams should go)."""
        return self.peers.get(link)

    def rate(self, link: str, msgid: int) -> float:
        """Current rate (Hz) of stream ``msgid`` on ``link``; 0 = off."""
        e = self._links[link].sched.get(msgid)
        return 0.0 if e is None else 1.0 / e[1]

    def set_rate(self, link: str, msgid: int, hz: float | None) -> None:
        """Set a stream rate (Hz); ``None`` restores the link default, 0 stops it."""
        L = self._links[link]
        if hz is None:
            hz = L.defaults.get(msgid, 0.0)
        self._set_interval(L, msgid, 0.0 if hz <= 0 else 1.0 / hz)

    def enable_signing(
        self,
        key: bytes,
        *,
        allow_unsigned: Iterable[int] = SIGNING_UNSIGNED_OK,
        timestamp: int | None = None,
    ) -> None:
        """Require MAVLink 2 signing with the 32-byte ``key`` on every link.

        Outgoing frames are signed (link ids 0, 1, ... in link order); incoming frames
        need a valid signature, except the message ids in ``allow_unsigned``.
        ``timestamp`` is the initial signing time stamp in 10 us units since
        2015-01-01 (default: now, as ``mavutil.setup_signing``).
        """
        key = bytes(key)
        if len(key) != 32:
            raise ValueError(f"a MAVLink signing key has 32 bytes, got {len(key)}")
        ok = frozenset(int(i) for i in allow_unsigned)
        if timestamp is None:
            import time

            timestamp = int(max(time.time() - _SIGNING_EPOCH, 0.0) * 100_000)

        def accept_unsigned(mav, msg_id, ok=ok):
            return msg_id in ok

        for link_id, L in enumerate(self._linklist):
            sg = L.mav.signing
            sg.secret_key = key
            sg.sign_outgoing = True
            sg.allow_unsigned_callback = accept_unsigned
            sg.link_id = link_id
            sg.timestamp = int(timestamp)
        self.signing = True

    def _signing_refusal(self, t: float, L: _Link, m, saved: dict | None) -> None:
        """A frame pymavlink refused for its signature: undo the stream time stamp it
        may have planted (pymavlink records it before checking the hash, so a forged
        frame with a future time stamp would lock out the real sender), say why."""
        self.signing_refused += 1
        buf = m.data
        signed = len(buf) > 13 and buf[0] == 0xFD and bool(buf[2] & 1)
        msg_id = (buf[7] | (buf[8] << 8) | (buf[9] << 16)) if len(buf) >= 10 else -1
        src = buf[5] if len(buf) >= 10 else 0
        if signed and saved is not None:
            undo_stream_timestamp(L.mav.signing, buf, saved)
        # Short texts (<= 50 characters: one STATUSTEXT, as QGC shows it).
        if signed:
            self._refuse(t, "signing_bad", f"Signing: bad signature, msg {msg_id} from "
                         f"{src} refused", Severity.WARNING)
        else:
            self._refuse(t, "signing_unsigned", f"Signing: unsigned msg {msg_id} from {src} "
                         "refused", Severity.WARNING)

    def stats(self) -> dict:
        """Counters for the simulation summary."""
        return {
            "rx": dict(self.rx),
            "tx": dict(self.tx),
            "rx_total": sum(self.rx.values()),
            "tx_total": sum(self.tx.values()),
            "bad_frames": self.bad_frames,
            "refusals": self.refusals,
            "ignored": self.ignored,
            "unknown_ids": self.unknown_ids,
            "unknown_links": self.unknown_links,
            "handler_errors": self.handler_errors,
            "signing_refused": self.signing_refused,
            "last_error": self.last_error,
        }

    def receive(self, t: float, link: str, data: bytes, sender: Any = None) -> None:
        """Parse one datagram received on ``link`` at vehicle time ``t`` and act on it.

        Never raises: bad frames are counted, bad content is ignored or refused
        with a STATUSTEXT. Replies are queued for the next :meth:`poll`.
        """
        L = self._links.get(link)
        if L is None:
            self.unknown_links += 1
            return
        if type(t) is not float:
            try:
                t = float(t)
            except (TypeError, ValueError):
                self.bad_frames += 1
                return
        if not _isfinite(t):
            self.bad_frames += 1
            return
        self._st = None
        if t > self._last_t:
            self._last_t = t      # "now" for a stream re-phased by SET_MESSAGE_INTERVAL
        p = L.mav
        saved = dict(p.signing.stream_timestamps) if self.signing else None
        try:
            # p.parse_buffer(data), less its final parse_char(b"") on an empty buffer
            # (which finds nothing and only clears have_prefix_error)
            m = p.parse_char(data)
            if m is None:
                msgs = None
            else:
                msgs = [m]
                while True:
                    if len(p.buf) - p.buf_index <= 0:
                        p.have_prefix_error = False
                        break
                    m = p.parse_char(b"")
                    if m is None:
                        break
                    msgs.append(m)
        except Exception:
            msgs = None
            self.bad_frames += 1
            L.reset_parser()
        else:
            if not L.stream and len(p.buf) - p.buf_index > 0:
                L.reset_parser()
                self.bad_frames += 1  # truncated frame at the end of the datagram
        if not msgs:
            return
        valid = False
        own = self.sysid
        for m in msgs:
            mid = m.get_msgId()
            if mid < 0:
                if mid == _M.MAVLINK_MSG_ID_BAD_DATA:
                    if self.signing and getattr(m, "reason", "") == "Invalid signature":
                        self._signing_refusal(t, L, m, saved)
                    else:
                        self.bad_frames += 1
                else:
                    self.unknown_ids += 1
                continue
            hdr = m._header
            if hdr.srcSystem == own and hdr.srcComponent == COMPID:
                self.ignored += 1  # our own echo
                continue
            valid = True
            self.rx[mid] += 1
            h = self._handlers.get(mid)
            if h is not None:
                try:
                    h(self, t, L, m)
                except Exception as exc:
                    self._error(exc)
        if valid and sender is not None:
            L.peer = sender
            self.peers[L.name] = sender

    def poll(self, t: float) -> list[tuple[str, bytes]]:
        """Everything due to be sent by time ``t``: ``[(link, frame bytes), ...]``.

        Call it often (e.g. every physics step); streams are sent at most once per
        call, on PX4's schedule, and telemetry is only built when a stream is due.
        """
        try:
            if type(t) is not float:
                t = float(t)
            if not _isfinite(t):
                out, self._out = self._out, []
                return out
            self._last_t = t
            self._st = None
            try:
                events = self.vehicle.pop_events()
            except Exception as exc:
                events = None
                self._error(exc)
            if events:
                for ev in events[:MAX_EVENTS_PER_POLL]:
                    try:
                        sev, text = ev
                    except (TypeError, ValueError):
                        continue
                    self._statustext_all(sev, text)
            if t + 1e-9 >= self._next_due:
                self._run_streams(t)
                self._mission_progress()
        except Exception as exc:
            self._error(exc)
        out, self._out = self._out, []
        return out

    def poll_due(self) -> float:
        """The earliest time (s) at which :meth:`poll` has something to send: -inf while
        output or vehicle events wait, else the next stream's due time. A poll before
        it sends nothing and changes nothing (the time of the last poll is only read
        after a :meth:`receive`, which sets it to its own)."""
        if self._out or self.vehicle._events:
            return -math.inf
        return self._next_due - 1e-9

    def _error(self, exc: BaseException) -> None:
        self.handler_errors += 1
        tb = exc.__traceback__
        while tb is not None and tb.tb_next is not None:
            tb = tb.tb_next
        where = f" (line {tb.tb_lineno})" if tb is not None else ""
        self.last_error = f"{type(exc).__name__}: {exc}{where}"

    # ------------------------------------------------------------------ output

    def _emit(self, L: _Link, msg) -> None:
        mav = L.mav
        try:
            buf = msg.pack(mav)
        except (OverflowError, struct.error):
            # An absurd status value (beyond float32 / the int field): clamp and retry.
            try:
                _clamp_fields(msg)
                buf = msg.pack(mav)
            except Exception as exc:
                self._error(exc)
                return
        except Exception as exc:
            self._error(exc)
            return
        mav.seq = (mav.seq + 1) & 0xFF
        self._out.append((L.name, buf))
        self.tx[type(msg).id] += 1  # not msg.id: some messages have a field called id

    def _emit_all(self, msg, skip: _Link | None = None) -> None:
        for L in self._linklist:
            if L is not skip:
                self._emit(L, msg)

    def _statustext_all(self, severity: int, text: str) -> None:
        try:
            sev = _i(float(severity), Severity.INFO, 0, 7)
            raw = str(text).encode("ascii", "replace")
        except Exception:
            return
        if len(raw) <= 50:
            self._emit_all(_M.MAVLink_statustext_message(sev, raw, 0, 0))
            return
        # MAVLink 2 multi-chunk STATUSTEXT (id != 0), capped at 4 chunks.
        self._text_id = self._text_id % 65535 + 1
        raw = raw[:200]
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(raw) % 50 == 0:
            chunks.append(b"")  # a full last chunk needs an empty one to end the text
        for seq, chunk in enumerate(chunks):
            self._emit_all(_M.MAVLink_statustext_message(sev, chunk, self._text_id, seq))

    def _refuse(
        self, t: float, key: str, text: str, severity: int = Severity.CRITICAL, once: bool = False
    ) -> None:
        """Count a refusal and say why, at most once per second per ``key`` (or once)."""
        self.refusals += 1
        if once:
            if key in self._warned_once:
                return
            self._warned_once.add(key)
        else:
            last = self._warn_last.get(key)
            if last is not None and 0.0 <= t - last < 1.0:
                return
            self._warn_last[key] = t
        self._statustext_all(severity, text)

    def _ack(self, L: _Link, cmd: int, result: int, src: int, comp: int) -> None:
        self._emit(L, _M.MAVLink_command_ack_message(cmd, int(result), 0, 0, src, comp))

    # ------------------------------------------------------------------ streams

    def _status(self) -> VehicleStatus:
        st = self._st
        if st is None:
            st = self._st = self.vehicle.status()
        return st

    def _run_streams(self, t: float) -> None:
        cache: dict[int, Any] = {}
        builders = self._builders
        nxt_min = math.inf
        teps = t + 1e-9
        for L in self._linklist:
            if L.next_due > teps:
                nxt_min = min(nxt_min, L.next_due)
                continue
            link_min = math.inf
            for mid, e in L.sched.items():
                due = e[0]
                if due is None:
                    due = e[0] = _on_grid(t)
                if due <= teps:
                    msg = cache.get(mid, cache)
                    if msg is cache:
                        b = builders.get(mid)
                        msg = None
                        if b is not None:
                            try:
                                msg = b(self, t)
                            except Exception as exc:
                                self._error(exc)
                        cache[mid] = msg
                    if msg is not None:
                        self._emit(L, msg)
                    due += e[1]
                    if due <= teps:
                        due = t + e[1]
                    e[0] = due
                link_min = min(link_min, due)
            if L.param_next is not None:
                if L.param_due <= teps:
                    self._param_stream(L, t)
                if L.param_next is not None and L.param_due < link_min:
                    link_min = L.param_due
            L.next_due = link_min
            nxt_min = min(nxt_min, link_min)
        self._next_due = nxt_min

    def _set_interval(self, L: _Link, msgid: int, interval: float) -> None:
        if interval <= 0:
            L.sched.pop(msgid, None)
        else:
            e = L.sched.get(msgid)
            if e is None:
                L.sched[msgid] = [None, interval]
            else:
                e[1] = interval
                if e[0] is not None and e[0] > self._last_t + interval:
                    e[0] = _on_grid(self._last_t + interval)
        L.next_due = -math.inf
        self._next_due = -math.inf

    # ------------------------------------------------------------------ builders
    # Each returns a pymavlink message or None (nothing to report now).

    def _armable(self, st: VehicleStatus) -> bool:
        """PREARM_CHECK health: ``status.armable`` if the vehicle reports it, else
        ``vehicle.arming_check()`` ('' = armable) if it has one, else a heuristic."""
        a = getattr(st, "armable", None)
        if a is not None:
            return bool(a)
        check = getattr(self.vehicle, "arming_check", None)
        if check is not None:
            try:
                return not check()
            except Exception as exc:
                self._error(exc)
                return False
        if not (st.sensors_healthy and st.att_valid) or st.crashed:
            return False
        return bool(st.pos_valid) or st.main_mode in (
            MainMode.MANUAL,
            MainMode.STABILIZED,
            MainMode.ACRO,
            MainMode.ALTCTL,
        )

    def _b_heartbeat(self, t: float):
        st = self._status()
        main, sub = int(st.main_mode), int(st.sub_mode)
        base = _F_CUSTOM
        if st.armed:
            base |= _F_ARMED
        if main == MainMode.AUTO:
            base |= _F_AUTO | _F_GUIDED | _F_STABILIZE
        elif main in (MainMode.MANUAL, MainMode.ALTCTL, MainMode.POSCTL, MainMode.STABILIZED):
            base |= _F_MANUAL | _F_STABILIZE
        elif main == MainMode.ACRO:
            base |= _F_MANUAL
        elif main == MainMode.OFFBOARD:
            base |= _F_STABILIZE
        return _M.MAVLink_heartbeat_message(
            MAV_TYPE_QUADROTOR,
            MAV_AUTOPILOT_PX4,
            base,
            custom_mode(main, sub),
            _i(float(st.system_status), 0, 0, 8),
            3,
        )

    def _b_sys_status(self, t: float):
        st = self._status()
        S = _M
        sensors = (
            S.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | S.MAV_SYS_STATUS_SENSOR_3D_MAG
            | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        )
        # The position source PX4 reports: its GPS (MAVSDK's is_global_position_ok), or
        # external vision (is_local_position_ok only: no global-position bit exists).
        pos = S.MAV_SYS_STATUS_SENSOR_GPS if st.gps else S.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        control = (
            S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        )
        other = (
            S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_SENSOR_BATTERY | S.MAV_SYS_STATUS_PREARM_CHECK
        )
        ext = S.MAV_SYS_STATUS_EXTENSION_USED
        present = sensors | pos | control | other | ext
        enabled = sensors | pos | other | ext | (control if st.armed else 0)
        health = ext | control
        if st.sensors_healthy:
            health |= sensors
        if st.att_valid:
            health |= S.MAV_SYS_STATUS_AHRS
        if st.pos_valid:
            health |= pos
        rem = float(st.battery_remaining)
        if rem != rem or rem > self._param("BAT_CRIT_THR", 0.07):
            health |= S.MAV_SYS_STATUS_SENSOR_BATTERY
        if self._armable(st):
            health |= S.MAV_SYS_STATUS_PREARM_CHECK
        return _M.MAVLink_sys_status_message(
            present,
            enabled,
            health,
            0,
            _i(float(st.battery_voltage) * 1000.0, 65535, 0, 65534),
            _i(float(st.battery_current) * 100.0, -1, -1, 32767),
            _pct(rem),
            0,
            min(self.bad_frames, 65535),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def _b_extended_sys_state(self, t: float):
        st = self._status()
        return _M.MAVLink_extended_sys_state_message(0, _i(float(st.landed_state), 0, 0, 4))

    def _b_attitude(self, t: float):
        st = self._status()
        if not st.att_valid:
            return None
        yaw, pitch, roll = st.euler
        p, q, r = st.rates
        return _M.MAVLink_attitude_message(int(t * 1000.0) & 0xFFFFFFFF, roll, pitch, yaw, p, q, r)

    def _b_attitude_quaternion(self, t: float):
        st = self._status()
        if not st.att_valid:
            return None
        w, x, y, z = st.quat
        p, q, r = st.rates
        return _M.MAVLink_attitude_quaternion_message(
            int(t * 1000.0) & 0xFFFFFFFF, w, x, y, z, p, q, r, (0.0, 0.0, 0.0, 0.0)
        )

    def _b_local_position_ned(self, t: float):
        st = self._st
        if st is None and self._local is not None:
            valid, (x, y, z), (vx, vy, vz) = self._local()
            if not valid:
                return None
        else:
            st = self._status()
            if not st.pos_valid:
                return None
            x, y, z = st.pos
            vx, vy, vz = st.vel
        return _M.MAVLink_local_position_ned_message(
            int(t * 1000.0) & 0xFFFFFFFF, x, y, z, vx, vy, vz
        )

    def _geo(self, st: VehicleStatus, n: float, e: float, d: float) -> tuple[int, int, int]:
        """Local NED -> (lat 1e7 deg, lon 1e7 deg, alt mm AMSL), flat earth, clamped."""
        g = self._geo_cache
        if g is None or g[0] != st.origin:
            lat0, lon0, alt0 = st.origin
            klat = math.degrees(1.0 / EARTH_RADIUS) * 1e7
            klon = math.degrees(1.0 / (EARTH_RADIUS * math.cos(math.radians(lat0)))) * 1e7
            g = self._geo_cache = (st.origin, lat0 * 1e7, lon0 * 1e7, alt0 * 1000.0, klat, klon)
        _, lat0, lon0, alt0, klat, klon = g
        try:
            lat = round(lat0 + n * klat)
            lon = round(lon0 + e * klon)
            alt = round(alt0 - d * 1000.0)
        except (ValueError, OverflowError):  # NaN/inf in the status
            return (
                _i(lat0 + n * klat, 0, -900000000, 900000000),
                _i(lon0 + e * klon, 0, -1800000000, 1800000000),
                _i(alt0 - d * 1000.0, 0, -_INT32_MAX, _INT32_MAX),
            )
        if not (
            -900000000 <= lat <= 900000000
            and -1800000000 <= lon <= 1800000000
            and -_INT32_MAX <= alt <= _INT32_MAX
        ):
            return (
                min(max(lat, -900000000), 900000000),
                min(max(lon, -1800000000), 1800000000),
                min(max(alt, -_INT32_MAX), _INT32_MAX),
            )
        return lat, lon, alt

    def _b_global_position_int(self, t: float):
        # PX4 sends it only with a valid global position: an origin (GPS, or
        # SET_GPS_GLOBAL_ORIGIN for external vision) and a valid local one.
        st = self._status()
        if not st.pos_valid or st.origin is None:
            return None
        n, e, d = st.pos
        lat, lon, alt = self._geo(st, n, e, d)
        vx, vy, vz = st.vel
        try:
            rel = round((st.home[2] - d) * 1000.0)
            ivx, ivy, ivz = round(vx * 100.0), round(vy * 100.0), round(vz * 100.0)
        except (ValueError, OverflowError):
            rel, ivx, ivy, ivz = 0, 0, 0, 0
        if not (-32768 <= ivx <= 32767 and -32768 <= ivy <= 32767 and -32768 <= ivz <= 32767):
            ivx, ivy, ivz = (min(max(v, -32768), 32767) for v in (ivx, ivy, ivz))
        rel = min(max(rel, -_INT32_MAX), _INT32_MAX)
        hdg = 65535
        if st.att_valid:
            hdg = _i(math.degrees(st.euler[0]) % 360.0 * 100.0, 65535, 0, 35999)
        return _M.MAVLink_global_position_int_message(
            int(t * 1000.0) & 0xFFFFFFFF, lat, lon, alt, rel, ivx, ivy, ivz, hdg
        )

    def _b_home_position(self, t: float):
        # streams/HOME_POSITION.hpp: only while home_position.valid_hpos, i.e. once home
        # has a global position (needs the origin).
        st = self._status()
        if not st.pos_valid or st.origin is None:
            return None
        hn, he, hd = st.home
        lat, lon, alt = self._geo(st, hn, he, hd)
        return _M.MAVLink_home_position_message(
            lat, lon, alt, hn, he, hd, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(t * 1e6)
        )

    def _b_battery_status(self, t: float):
        st = self._status()
        rem = float(st.battery_remaining)
        if rem != rem:
            charge = 0
        elif rem <= self._param("BAT_CRIT_THR", 0.07):
            charge = _M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif rem <= self._param("BAT_LOW_THR", 0.15):
            charge = _M.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = _M.MAV_BATTERY_CHARGE_STATE_OK
        volts = [_i(float(st.battery_voltage) * 1000.0, 65535, 0, 65534)] + [65535] * 9
        return _M.MAVLink_battery_status_message(
            0,
            _M.MAV_BATTERY_FUNCTION_ALL,
            _M.MAV_BATTERY_TYPE_LIPO,
            32767,
            volts,
            _i(float(st.battery_current) * 100.0, -1, -1, 32767),
            _i(float(st.battery_consumed_mah), -1, -1, _INT32_MAX),
            -1,
            _pct(rem),
            0,
            charge,
            (0, 0, 0, 0),
            0,
            0,
        )

    def _b_odometry(self, t: float):
        st = self._status()
        if not st.pos_valid or not st.att_valid:
            return None
        x, y, z = st.pos
        vx, vy, vz = st.vel
        p, q, r = st.rates
        # PX4: EKF2 odometry, velocity in LOCAL_NED, unknown covariances NaN.
        return _M.MAVLink_odometry_message(
            int(t * 1e6),
            _M.MAV_FRAME_LOCAL_NED,
            _M.MAV_FRAME_LOCAL_NED,
            x,
            y,
            z,
            st.quat,
            vx,
            vy,
            vz,
            p,
            q,
            r,
            _NAN21,
            _NAN21,
            0,
            _M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            0,
        )

    def _b_gps_global_origin(self, t: float):
        st = self._status()
        if st.origin is None:
            return None
        lat, lon, alt = self._geo(st, 0.0, 0.0, 0.0)
        return _M.MAVLink_gps_global_origin_message(lat, lon, alt, int(t * 1e6))

    def _b_position_target_local_ned(self, t: float):
        st = self._status()
        sp = st.target
        vals = (*sp.pos, *sp.vel, *sp.acc, sp.yaw, sp.yaw_rate)
        mask = 0
        for bit, v in zip((1, 2, 4, 8, 16, 32, 64, 128, 256, 1024, 2048), vals):
            if v != v:
                mask |= bit
        if mask & 0x1FF == 0x1FF:
            return None  # nothing tracked
        return _M.MAVLink_position_target_local_ned_message(
            int(t * 1000.0) & 0xFFFFFFFF, _M.MAV_FRAME_LOCAL_NED, mask, *vals
        )

    def _b_highres_imu(self, t: float):
        st = self._status()
        ax, ay, az = st.accel
        gx, gy, gz = st.gyro
        mx, my, mz = rotations.rotate_inv(st.quat, _MAG_NED) if st.att_valid else _MAG_NED
        alt0 = st.origin[2] if st.origin is not None else 0.0
        alt = alt0 - st.pos[2] if st.pos_valid else alt0
        h = alt if -1000.0 < alt < 40000.0 else 0.0
        press = 1013.25 * (1.0 - 2.25577e-5 * h) ** 5.25588
        return _M.MAVLink_highres_imu_message(
            int(t * 1e6), ax, ay, az, gx, gy, gz, mx, my, mz, press, 0.0, alt, 25.0, 0x1FFF, 0
        )

    def _b_gps_raw_int(self, t: float):
        st = self._status()
        if not st.gps:
            return None       # no GPS receiver: PX4 publishes no GPS_RAW_INT
        if not st.pos_valid or st.origin is None:
            return _M.MAVLink_gps_raw_int_message(
                int(t * 1e6),
                _M.GPS_FIX_TYPE_NO_FIX,
                0,
                0,
                0,
                65535,
                65535,
                65535,
                65535,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        n, e, d = st.pos
        lat, lon, ialt = self._geo(st, n, e, d)
        vn, ve, _ = st.vel
        gs = math.hypot(vn, ve)
        cog = (
            _i(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 65535, 0, 35999)
            if gs > 0.1
            else 65535
        )
        return _M.MAVLink_gps_raw_int_message(
            int(t * 1e6),
            _M.GPS_FIX_TYPE_3D_FIX,
            lat,
            lon,
            ialt,
            80,
            120,
            _i(gs * 100.0, 65535, 0, 65534),
            cog,
            12,
            ialt,
            300,
            500,
            100,
            0,
            0,
        )

    def _b_timesync(self, t: float):
        return _M.MAVLink_timesync_message(0, int(t * 1e9))

    def _b_vfr_hud(self, t: float):
        st = self._status()
        vn, ve, vd = st.vel
        gs = math.hypot(vn, ve)
        hdg = _i(math.degrees(st.euler[0]) % 360.0, 0, 0, 359)
        m = st.motors
        thr = _i(sum(m) / (2.0 * len(m)) if m else 0.0, 0, 0, 100)
        alt = (st.origin[2] if st.origin is not None else 0.0) - st.pos[2]
        return _M.MAVLink_vfr_hud_message(gs, gs, hdg, thr, alt, -vd)

    def _b_servo_output_raw(self, t: float):
        st = self._status()
        pwm = [_i(1000.0 + 5.0 * float(v), 0, 0, 65535) if st.armed else 900 for v in st.motors[:8]]
        pwm += [0] * (8 - len(pwm))
        return _M.MAVLink_servo_output_raw_message(int(t * 1e6) & 0xFFFFFFFF, 0, *pwm)

    def _b_autopilot_version(self, t: float):
        uid = (0x4D46 << 48) | (0x5349 << 32) | self.sysid  # "MFSI" + sysid: non-zero
        return _M.MAVLink_autopilot_version_message(
            PX4_CAPABILITIES,
            FLIGHT_SW_VERSION,
            FLIGHT_SW_VERSION,
            0,
            0,
            list(b"mavform\0"),
            [0] * 8,
            [0] * 8,
            0,
            0,
            uid,
            [0] * 18,
        )

    def _param(self, name: str, default: float) -> float:
        try:
            return float(self.params[name])
        except Exception:
            return default

    # ------------------------------------------------------------------ handlers

    def _h_heartbeat(self, t, L, m):
        pass

    def _h_ping(self, t, L, m):
        if m.target_system == 0 and m.target_component == 0:
            self._emit(
                L,
                _M.MAVLink_ping_message(
                    m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()
                ),
            )

    def _h_timesync(self, t, L, m):
        """``mavlink/mavlink_timesync.cpp``: answer a request (tc1 = 0); an answer to
        ours feeds the link's time synchroniser."""
        if m.tc1 == 0:
            self._emit(L, _M.MAVLink_timesync_message(int(t * 1e9), m.ts1))
        elif m.tc1 > 0:
            L.timesync.update(t, m.tc1, m.ts1)

    def _target_ok(self, ts: int, tc: int) -> bool:
        return ts == self.sysid and (tc == COMPID or tc == 0)

    # -- missions (mavlink/mavlink_mission.cpp; the transfer state in sitl.mission)

    def _mission_ack(self, L, m, result: int) -> None:
        self._emit(L, _M.MAVLink_mission_ack_message(
            m.get_srcSystem(), m.get_srcComponent(), result, m.mission_type))

    def _mission_items(self) -> list:
        return list(getattr(self.vehicle, "mission", ()) or ())

    def _h_mission_count(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        if m.mission_type != 0 or m.count == 0:
            # A fence or rally upload, or an empty mission: stored as nothing.
            if m.mission_type == 0:
                self._call(getattr(self.vehicle, "set_mission", lambda t, items: None), t, [])
            self._mission_ack(L, m, _M.MAV_MISSION_ACCEPTED)
            return
        if m.count > _mission.MAX_ITEMS:
            self._mission_ack(L, m, _M.MAV_MISSION_NO_SPACE)
            return
        up = self._upload = _mission.Upload(t, (m.get_srcSystem(), m.get_srcComponent()),
                                            m.count)
        self._request_item(L, up, 0)

    def _request_item(self, L, up, seq: int) -> None:
        cls = _M.MAVLink_mission_request_int_message if up.use_int else \
            _M.MAVLink_mission_request_message
        self._emit(L, cls(up.peer[0], up.peer[1], seq, 0))

    def _h_mission_item(self, t, L, m):
        """MISSION_ITEM_INT (73) or MISSION_ITEM (39): an item of an upload."""
        if not self._target_ok(m.target_system, m.target_component) or m.mission_type != 0:
            self.ignored += 1
            return
        up = getattr(self, "_upload", None)
        peer = (m.get_srcSystem(), m.get_srcComponent())
        if up is None or up.peer != peer or up.expired(t):
            self._upload = None
            self.ignored += 1
            return
        is_int = type(m).id == 73
        up.use_int = is_int
        item = _mission.item_from_message(m, is_int)
        if not up.take(t, item):
            self._request_item(L, up, up.next_seq)      # not the one asked for: again
            return
        why = _mission.check_item(item)
        if why:
            self._upload = None
            self._refuse(t, "mission", f"Mission rejected: item {item.seq}: {why}",
                         Severity.CRITICAL)
            self._mission_ack(L, m, _M.MAV_MISSION_ERROR)
            return
        if not up.done:
            self._request_item(L, up, up.next_seq)
            return
        self._upload = None
        r, reason = self._call(getattr(self.vehicle, "set_mission", None) or
                               (lambda t, items: (Result.UNSUPPORTED, "")), t, up.items)
        self._mission_ack(L, m, _M.MAV_MISSION_ACCEPTED if r == Result.ACCEPTED
                          else _M.MAV_MISSION_DENIED)
        if r != Result.ACCEPTED and reason:
            self._statustext_all(Severity.CRITICAL, reason)

    def _h_mission_request_list(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        n = len(self._mission_items()) if m.mission_type == 0 else 0
        self._emit(L, _M.MAVLink_mission_count_message(
            m.get_srcSystem(), m.get_srcComponent(), n, m.mission_type))

    def _h_mission_request(self, t, L, m):
        """MISSION_REQUEST_INT (51) / MISSION_REQUEST (40) during a download."""
        if not self._target_ok(m.target_system, m.target_component) or m.mission_type != 0:
            self.ignored += 1
            return
        items = self._mission_items()
        if not 0 <= m.seq < len(items):
            self._mission_ack(L, m, _M.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[m.seq]
        x, y = it.x, it.y
        is_int = type(m).id == 51
        if is_int and it.frame in _mission.GLOBAL_FRAMES:
            x, y = round(x * 1e7), round(y * 1e7)
        cls = _M.MAVLink_mission_item_int_message if is_int else _M.MAVLink_mission_item_message
        if is_int and it.frame not in _mission.GLOBAL_FRAMES:
            x, y = round(x * 1e4), round(y * 1e4)        # local frames: m * 1e4
        self._emit(L, cls(m.get_srcSystem(), m.get_srcComponent(), it.seq, it.frame, it.command,
                          int(it.seq == getattr(self.vehicle, "mission_current", 0)),
                          it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                          x, y, it.z, 0))

    def _h_mission_ack(self, t, L, m):
        pass                     # the end of a download: nothing to do

    def _h_mission_set_current(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        fn = getattr(self.vehicle, "set_mission_current", None)
        if fn is not None:
            self._call(fn, t, int(m.seq))

    def _h_mission_clear_all(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        if m.mission_type in (0, 255):
            self._call(getattr(self.vehicle, "set_mission", lambda t, items: None), t, [])
        self._mission_ack(L, m, _M.MAV_MISSION_ACCEPTED)

    def _mission_progress(self) -> None:
        """MISSION_CURRENT when the current item changes, MISSION_ITEM_REACHED when one
        is reached (PX4 sends them on change)."""
        prog = getattr(self.vehicle, "mission_progress", None)
        if prog is None or prog == self._mission_seen:
            return
        old, self._mission_seen = self._mission_seen, prog
        cur, reached, total = prog
        if old is None or reached != old[1]:
            if reached >= 0:
                self._emit_all(_M.MAVLink_mission_item_reached_message(reached))
        state = 1 if not total else (5 if reached >= total - 1 else (3 if cur >= 0 else 2))
        self._emit_all(_M.MAVLink_mission_current_message(max(cur, 0), total, state, 0))

    def _h_set_gps_global_origin(self, t, L, m):
        """SET_GPS_GLOBAL_ORIGIN (48): ``mavlink_receiver.cpp`` passes it to EKF2 as a
        VEHICLE_CMD_SET_GPS_GLOBAL_ORIGIN; EKF2 takes it unless it fuses a GPS (its own
        origin then stands). No ACK exists: the reply is GPS_GLOBAL_ORIGIN, once."""
        if m.target_system != self.sysid:
            self.ignored += 1
            return
        fn = getattr(self.vehicle, "set_origin", None)
        if fn is None:
            self.ignored += 1
            return
        lat, lon, alt = m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0
        result, reason = self._call(fn, t, lat, lon, alt)
        if result != Result.ACCEPTED:
            self._refuse(t, "origin", reason or "Global origin ignored", Severity.WARNING)
            return
        self._st = None
        msg = self._b_gps_global_origin(t)
        if msg is not None:
            self._emit_all(msg)

    def _h_file_transfer_protocol(self, t, L, m):
        """MAVLink FTP (``mavlink/mavlink_ftp.cpp``) over an empty file system: session
        resets are ACKed, every other request gets a NAK (FileNotFound for opens and
        listings, as PX4 answers MAVProxy's ``@PARAM/param.pck``; UnknownCommand
        otherwise), so a client falls back to the parameter protocol at once instead
        of waiting out its FTP timeouts."""
        if m.target_system not in (0, self.sysid) or m.target_component not in (0, COMPID):
            self.ignored += 1
            return
        req = bytes(m.payload)
        if len(req) < 12:
            return
        seq = int.from_bytes(req[0:2], "little")
        session, opcode = req[2], req[3]
        if opcode in (_FTP_TERMINATE_SESSION, _FTP_RESET_SESSIONS):
            reply, size, data = _FTP_ACK, 0, b""
        else:
            err = (_FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_FILE_OPS else
                   _FTP_ERR_INVALID_SESSION if opcode in _FTP_SESSION_OPS else
                   _FTP_ERR_UNKNOWN_COMMAND)
            reply, size, data = _FTP_NAK, 1, bytes((err,))
        head = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes(
            (session, reply, size, opcode, 0, 0)) + req[8:12]
        payload = list((head + data).ljust(251, b"\0"))
        self._emit(L, _M.MAVLink_file_transfer_protocol_message(
            0, m.get_srcSystem(), m.get_srcComponent(), payload))

    # -- commands

    def _h_command_long(self, t, L, m):
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(t, L, m, m.command, p, None, False)

    def _h_command_int(self, t, L, m):
        x, y = m.x, m.y
        if x == 0x7FF80000 and y == 0x7FF80000:  # NaN sent as int by accident (PX4)
            if self._target_ok(m.target_system, m.target_component):
                self._ack(L, m.command, Result.DENIED, m.get_srcSystem(), m.get_srcComponent())
            return
        if x == _INT32_MAX and y == _INT32_MAX:
            p5 = p6 = NAN
        else:
            p5, p6 = x / 1e7, y / 1e7
        p = (m.param1, m.param2, m.param3, m.param4, p5, p6, m.z)
        self._command(t, L, m, m.command, p, m.frame, True)

    def _command(self, t, L, m, cmd, p, frame, is_int):
        ts, tc = m.target_system, m.target_component
        if cmd in (CMD_REQUEST_AUTOPILOT_CAPABILITIES, CMD_REQUEST_PROTOCOL_VERSION):
            ok = ts == 0 or ts == self.sysid
        else:
            ok = ts == self.sysid and (tc == COMPID or tc == 0)
        if not ok:
            self.ignored += 1  # PX4 >= 1.14: no ACK for commands to others
            return
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if not is_int and (
            _F32_BEFORE_INT32_MAX <= p[4] <= _F32_AFTER_INT32_MAX
            and _F32_BEFORE_INT32_MAX <= p[5] <= _F32_AFTER_INT32_MAX
        ):
            self._ack(L, cmd, Result.DENIED, src, comp)  # INT32_MAX sent in a COMMAND_LONG
            return

        # Handled by the MAVLink module itself (always re-executed: idempotent).
        if cmd == CMD_REQUEST_MESSAGE:
            self._ack_request(t, L, _i(p[0], -1, -1, 0xFFFFFF), src, comp, cmd)
            return
        if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack_request(t, L, AUTOPILOT_VERSION, src, comp, cmd)
            return
        if cmd == CMD_GET_HOME_POSITION:
            self._ack_request(t, L, HOME_POSITION, src, comp, cmd)
            return
        if cmd == CMD_REQUEST_PROTOCOL_VERSION:
            self._ack(L, cmd, Result.UNSUPPORTED, src, comp)
            return
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            self._ack(L, cmd, self._cmd_set_message_interval(L, p), src, comp)
            return
        if cmd == CMD_GET_MESSAGE_INTERVAL:
            self._cmd_get_message_interval(L, p, src, comp, cmd)
            return

        if cmd not in _VEHICLE_COMMANDS:
            self._ack(L, cmd, Result.UNSUPPORTED, src, comp)
            return

        # Vehicle commands: duplicates (MAVSDK resends after 0.5 s) are re-ACKed.
        key = struct.pack("<7dh", *p, -1 if frame is None else int(frame) & 0xFF)
        dk = (src, comp, cmd)
        prev = self._dedupe.get(dk)
        if (
            prev is not None
            and prev[0] == key
            and 0.0 <= t - prev[2] <= self.dedupe_window
            and prev[3] == self._cmd_epoch
            and (prev[1] == Result.ACCEPTED or prev[4] == self._refusal_state())
        ):
            self._ack(L, cmd, prev[1], src, comp)
            return
        result, reason = self._vehicle_command(t, cmd, p, frame)
        result = _i(float(result), int(Result.FAILED), 0, 255)
        self._cmd_epoch += 1
        state = None if result == Result.ACCEPTED else self._refusal_state()
        self._dedupe[dk] = (key, result, t, self._cmd_epoch, state)
        if len(self._dedupe) > 64:
            for k in [k for k, v in self._dedupe.items() if t - v[2] > self.dedupe_window]:
                del self._dedupe[k]
        self._ack(L, cmd, result, src, comp)
        if result != Result.ACCEPTED:
            self.refusals += 1
            if reason:
                for line in reason.split("\n"):   # PX4's line, then its event's text
                    self._statustext_all(Severity.CRITICAL, line)

    def _refusal_state(self) -> tuple:
        """What a refusal depended on. A repeat of a refused command is re-ACKed with
        the stored result only while this is unchanged; once setpoints or vision have
        arrived, or the vehicle's mode, arming, landed or position state has changed,
        the repeat is executed again (a retry after TEMPORARILY_REJECTED may succeed)."""
        self._st = None
        st = self._status()
        return (self._inputs, st.armed, st.main_mode, st.sub_mode, st.landed_state,
                st.pos_valid, st.att_valid, st.failsafe, st.crashed, self._armable(st))

    def _call(self, fn, *args) -> tuple[int, str]:
        try:
            r = fn(*args)
        except Exception as exc:  # the vehicle's bug must not kill the link
            self._error(exc)
            return Result.FAILED, f"Command failed: {type(exc).__name__}"
        if isinstance(r, tuple) and len(r) == 2:
            return r[0], str(r[1] or "")
        return r, ""

    def _vehicle_command(self, t, cmd, p, frame) -> tuple[int, str]:
        v = self.vehicle
        if cmd == CMD_COMPONENT_ARM_DISARM:
            if not _isfinite(p[0]) or round(p[0]) not in (0, 1):
                return Result.DENIED, f"Arm/disarm: param1 must be 0 or 1, got {p[0]}"
            force = _isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
            if round(p[0]) == 1:
                return self._call(v.arm, t, force)
            return self._call(v.disarm, t, force)
        if cmd == CMD_NAV_TAKEOFF:
            alt = p[6]
            if not _isfinite(alt):
                rel = self._param("MIS_TAKEOFF_ALT", 2.5)
            else:
                st = self._status()
                home_amsl = st.origin[2] - st.home[2]
                rel = alt - home_amsl
                if not _isfinite(rel):
                    return Result.TEMPORARILY_REJECTED, "Takeoff: no home position yet"
                if rel <= 0.0:
                    return Result.DENIED, (
                        f"Takeoff: param7 is AMSL (PX4); {alt:.1f} m is not above "
                        f"home {home_amsl:.1f} m"
                    )
                if rel > MAX_POSITION:
                    return Result.DENIED, f"Takeoff: altitude {rel:.0f} m above home is absurd"
            return self._call(v.takeoff, t, float(rel))
        if cmd == CMD_NAV_LAND:
            return self._call(v.land, t)
        if cmd == CMD_NAV_RETURN_TO_LAUNCH:
            return self._call(v.set_mode, t, int(MainMode.AUTO), int(AutoSub.RTL))
        if cmd == CMD_NAV_LOITER_UNLIM:
            return self._call(v.set_mode, t, int(MainMode.AUTO), int(AutoSub.LOITER))
        if cmd == CMD_DO_SET_MODE:
            return self._do_set_mode(t, p[0], p[1], p[2])
        if cmd == CMD_DO_REPOSITION:
            return self._do_reposition(t, p, frame)
        if cmd == CMD_MISSION_START:
            # Commander.cpp: "Mission start denied! No valid mission" without one.
            if not getattr(v, "mission", None):
                return Result.DENIED, "Mission start denied! No valid mission"
            first = _i(p[0], 0, 0, 65535) if _isfinite(p[0]) else 0
            fn = getattr(v, "set_mission_current", None)
            if fn is not None and first > 0:
                self._call(fn, t, first)
            return self._call(v.set_mode, t, int(MainMode.AUTO), int(AutoSub.MISSION))
        return Result.UNSUPPORTED, ""

    def _do_set_mode(self, t, base, main, sub) -> tuple[int, str]:
        if not _isfinite(base):
            return Result.DENIED, "DO_SET_MODE: base mode missing"
        b = int(base) & 0xFF
        if b & _F_CUSTOM:
            if not _isfinite(main) or not 1 <= round(main) <= 10:
                return Result.DENIED, f"DO_SET_MODE: invalid main mode {main}"
            m_ = round(main)
            s_ = round(sub) if _isfinite(sub) and 0 <= round(sub) <= 255 else 0
            if m_ == MainMode.AUTO and s_ == 0:
                s_ = int(AutoSub.MISSION)  # PX4: AUTO without a sub mode is MISSION
        elif b & _F_AUTO:
            m_, s_ = int(MainMode.AUTO), int(AutoSub.MISSION)
        elif b & _F_MANUAL:
            if b & _F_GUIDED:
                m_, s_ = int(MainMode.POSCTL), 0
            elif b & _F_STABILIZE:
                m_, s_ = int(MainMode.STABILIZED), 0
            else:
                m_, s_ = int(MainMode.MANUAL), 0
        else:
            return Result.ACCEPTED, ""  # nothing requested: PX4 reports no change
        return self._call(self.vehicle.set_mode, t, m_, s_)

    def _do_reposition(self, t, p, frame) -> tuple[int, str]:
        """MAV_CMD_DO_REPOSITION (MAVSDK ``goto_location``): ``commander/Commander.cpp``
        wants param2 = 1 (MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) and switches to Hold
        (refused when Hold cannot run: a global position is needed); the navigator
        then flies to the point if armed."""
        fn = getattr(self.vehicle, "reposition", None)
        if fn is None:
            return Result.UNSUPPORTED, ""
        if not _isfinite(p[1]) or int(p[1]) != 1:
            return Result.UNSUPPORTED, ""
        st = self._status()
        if not st.pos_valid or st.origin is None:
            return self._call(fn, t, None, NAN)     # the mode change alone (refused if armed)
        n, e, d = st.pos
        lat, lon, alt, yaw = p[4], p[5], p[6], p[3]
        if _isfinite(lat) and _isfinite(lon):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return Result.DENIED, "Reposition: invalid latitude/longitude"
            n, e = _geodetic_to_ne(st.origin, lat, lon)
        if _isfinite(alt):
            if frame in (_M.MAV_FRAME_GLOBAL_RELATIVE_ALT, _M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                d = st.home[2] - alt
            else:
                d = st.origin[2] - alt
        if max(abs(n), abs(e), abs(d)) > MAX_POSITION:
            return Result.DENIED, "Reposition: target more than 1 km away"
        yaw = rotations.wrap_pi(yaw) if _isfinite(yaw) and abs(yaw) < MAX_YAW else float(st.euler[0])
        return self._call(fn, t, (float(n), float(e), float(d)), float(yaw))

    def _h_set_mode(self, t, L, m):
        """SET_MODE (11): PX4 turns it into DO_SET_MODE; the commander ACKs command 176."""
        if m.target_system != self.sysid:
            self.ignored += 1
            return
        main, sub = split_custom_mode(m.custom_mode)
        result, reason = self._do_set_mode(t, float(m.base_mode), float(main), float(sub))
        result = _i(float(result), int(Result.FAILED), 0, 255)
        self._cmd_epoch += 1
        self._ack(L, CMD_DO_SET_MODE, result, m.get_srcSystem(), m.get_srcComponent())
        if result != Result.ACCEPTED:
            self.refusals += 1
            if reason:
                for line in reason.split("\n"):   # PX4's line, then its event's text
                    self._statustext_all(Severity.CRITICAL, line)

    def _ack_request(self, t, L, mid, src, comp, cmd) -> None:
        """REQUEST_MESSAGE-style command: ACK then the message, or DENIED/UNSUPPORTED."""
        if mid in _UNSUPPORTED_REQUESTS:
            self._ack(L, cmd, Result.UNSUPPORTED, src, comp)
            return
        b = self._builders.get(mid)
        msg = None
        if b is not None:
            self._st = None
            try:
                msg = b(self, t)
            except Exception as exc:
                self._error(exc)
        if msg is None:
            self._ack(L, cmd, Result.DENIED, src, comp)
            return
        self._ack(L, cmd, Result.ACCEPTED, src, comp)
        self._emit(L, msg)

    def _cmd_set_message_interval(self, L, p) -> int:
        mid = _i(p[0], -1, -1, 0xFFFFFF)
        for extra in (p[2], p[3], p[6]):
            if _isfinite(extra) and int(extra + 0.5) != 0:
                return Result.FAILED  # PX4: param3/4 and response target unsupported
        if mid == HEARTBEAT or mid <= 0 or mid not in _M.mavlink_map:
            return Result.FAILED
        iv = p[1]
        if iv in (math.inf, -math.inf):
            return Result.DENIED  # an infinite interval is not a rate (NaN = default, below)
        if iv < -0.00001:
            self._set_interval(L, mid, 0.0)
        elif iv > 0.00001:
            self._set_interval(L, mid, max(iv, 1.0) * 1e-6)
        else:  # 0 or NaN: default rate
            hz = L.defaults.get(mid, 0.0)
            self._set_interval(L, mid, 0.0 if hz <= 0 else 1.0 / hz)
        return Result.ACCEPTED

    def _cmd_get_message_interval(self, L, p, src, comp, cmd) -> None:
        """ACK, then MESSAGE_INTERVAL: the stream's interval (us), -1 if off, 0 if unknown."""
        mid = _i(p[0], -1, -1, 0xFFFFFF)
        e = L.sched.get(mid)
        if mid in self._builders or mid in L.defaults:
            interval = -1 if e is None else round(e[1] * 1e6)
        else:
            interval = 0
        self._ack(L, cmd, Result.ACCEPTED, src, comp)
        if 0 <= mid <= 0xFFFF:
            self._emit(L, _M.MAVLink_message_interval_message(mid, interval))

    # -- parameters

    def _init_parameters(self) -> None:
        """The parameter list's order and index, and the broadcast of changes."""
        self._pnames: list[str] = list(self.params.names)
        self._pindex = {n: i for i, n in enumerate(self._pnames)}
        self._pset_origin: tuple[_Link, str] | None = None
        wm = weakref.WeakMethod(self._on_param_change)

        def _param_changed(name, value, wm=wm):
            ap = wm()
            if ap is not None:
                ap(name, value)

        try:
            self.params.on_change(_param_changed)
        except Exception:  # a vehicle without change callbacks still works
            pass

    def _param_value_msg(self, name: str):
        d = self.params.definition(name)
        return _M.MAVLink_param_value_message(
            name.encode("ascii"),
            encode_value(self.params.raw(name), d.type),
            MAV_PARAM_TYPE[d.type],
            len(self._pnames),
            self._pindex[name],
        )

    def _hash_msg(self):
        h = 0
        for n in self._pnames:
            d = self.params.definition(n)
            h = zlib.crc32(n.encode() + struct.pack("<f", encode_value(self.params.raw(n), d.type)),
                           h)
        if (h & 0x7F800000) == 0x7F800000:
            h ^= 0x00800000  # keep it from being a NaN bit pattern (NaNs may not survive)
        val = struct.unpack("<f", struct.pack("<I", h))[0]
        return _M.MAVLink_param_value_message(
            b"_HASH_CHECK", val, _M.MAV_PARAM_TYPE_UINT32, len(self._pnames), 65535
        )

    def _h_param_request_list(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        # PX4: start with _HASH_CHECK; a repeated request restarts without it.
        L.param_next = -1 if L.param_next is None else 0
        L.param_due = t
        L.next_due = -math.inf
        self._next_due = -math.inf

    def _param_stream(self, L: _Link, t: float) -> None:
        n = len(self._pnames)
        for _ in range(5):
            i = L.param_next
            if i is None:
                break
            if i < 0:
                self._emit(L, self._hash_msg())
            else:
                self._emit(L, self._param_value_msg(self._pnames[i]))
            i += 1
            L.param_next = i if i < n else None
        L.param_due = t + 5.0 / self.param_rate

    def _h_param_request_read(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        idx = m.param_index
        if idx < 0:
            name = m.param_id
            if name == "_HASH_CHECK":
                self._emit(L, self._hash_msg())
            elif name in self._pindex:
                self._emit(L, self._param_value_msg(name))
            # unknown name: no reply (PX4)
        elif idx < len(self._pnames):
            self._emit(L, self._param_value_msg(self._pnames[idx]))
        else:
            self._refuse(t, "param_idx", f"[pm] unknown param ID: {idx}", Severity.INFO)

    def _h_param_set(self, t, L, m):
        if not self._target_ok(m.target_system, m.target_component):
            self.ignored += 1
            return
        name = m.param_id
        if name == "_HASH_CHECK":
            L.param_next = None  # "stop sending"
            return
        d = self.params.definition(name) if name in self._pindex else None
        if d is None:
            self._refuse(t, "param_unknown", f"[pm] unknown param: {name[:30]}", Severity.INFO)
            return
        if m.param_type != MAV_PARAM_TYPE[d.type]:
            self._refuse(t, "param_type", f"[pm] param types mismatch param: {name}", Severity.INFO)
            return
        value = decode_value(m.param_value, d.type)
        self._pset_origin = (L, name)
        try:
            self.params.set(name, value)
        except ValueError as exc:
            self._refuse(t, "param_value", f"[pm] {name}: {exc}"[:200], Severity.WARNING)
        finally:
            self._pset_origin = None
        self._emit(L, self._param_value_msg(name))  # the value actually kept

    def _on_param_change(self, name: str, value: float) -> None:
        """Broadcast a changed parameter on the other links (PX4 send_untransmitted)."""
        if name not in self._pindex:
            return
        skip = None
        if self._pset_origin is not None and self._pset_origin[1] == name:
            skip = self._pset_origin[0]
        try:
            self._emit_all(self._param_value_msg(name), skip=skip)
        except Exception as exc:
            self._error(exc)

    # -- offboard setpoints

    def _h_set_position_target_local_ned(self, t, L, m):
        if self._param("MAV_FWDEXTSP", 1) != 1:
            return
        if not self._for_us(m):
            return
        tm = m.type_mask
        frame = m.coordinate_frame
        name = "SET_POSITION_TARGET_LOCAL_NED"
        if frame == _M.MAV_FRAME_LOCAL_NED:
            pos = (NAN if tm & 1 else m.x, NAN if tm & 2 else m.y, NAN if tm & 4 else m.z)
            vel = (NAN if tm & 8 else m.vx, NAN if tm & 16 else m.vy, NAN if tm & 32 else m.vz)
            acc = (
                NAN if tm & 64 else m.afx,
                NAN if tm & 128 else m.afy,
                NAN if tm & 256 else m.afz,
            )
            raw = (pos, vel, acc)
            rotate = None
        elif frame == _M.MAV_FRAME_BODY_NED:
            vel = _NAN3 if tm & 0x38 else (m.vx, m.vy, m.vz)
            acc = _NAN3 if tm & 0x1C0 else (m.afx, m.afy, m.afz)
            raw = (_NAN3, vel, acc)
            rotate = True
        else:
            self._refuse(t, "sp_frame", f"{name} coordinate frame {frame} unsupported")
            return
        yaw = NAN if tm & 1024 else m.yaw
        yaw_rate = NAN if tm & 2048 else m.yaw_rate
        checked = self._check_sp(
            t, name, tm, raw, yaw, yaw_rate, unmasked=self._unmasked_local(tm, frame, m)
        )
        if checked is None:
            return
        pos, vel, acc, yaw, yaw_rate = checked
        if rotate:
            st = self._status()
            q = st.quat
            if not st.att_valid or not all(_isfinite(v) for v in q):
                self._refuse(t, "sp_noatt", f"{name}: BODY_NED needs a valid attitude")
                return
            if vel[0] == vel[0]:
                yw = rotations.yaw_from_quat(q)
                c, s = math.cos(yw), math.sin(yw)
                vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2])
            if acc[0] == acc[0]:
                acc = rotations.rotate(q, acc)
        self._offboard_position(
            t, PositionSetpoint(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate)
        )

    @staticmethod
    def _unmasked_local(tm, frame, m) -> tuple:
        """The raw fields the type_mask says are used (to check they are finite)."""
        if frame == _M.MAV_FRAME_LOCAL_NED and not tm & 0xDFF:
            # nothing masked (the usual full setpoint): all eleven fields, in order
            return (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)
        if frame == _M.MAV_FRAME_LOCAL_NED:
            return _used_fields(m, tm, _SP_FIELDS)
        # Body frames: a vector is used unless all three of its bits are set.
        vals = []
        if not tm & 0x38:
            vals += (m.vx, m.vy, m.vz)
        if not tm & 0x1C0:
            vals += (m.afx, m.afy, m.afz)
        return tuple(vals) + _used_fields(m, tm, _SP_FIELDS[9:])

    def _check_sp(self, t, name, tm, raw, yaw, yaw_rate, unmasked) -> tuple | None:
        """PX4's validity rules plus absurd-value guards; None = refused."""
        for v in unmasked:
            if not _isfinite(v):
                self._refuse(t, "sp_nonfinite", f"{name}: non-finite value in a used field")
                return None
        pos, vel, acc = raw
        has_pos = pos[0] == pos[0] or pos[1] == pos[1] or pos[2] == pos[2]
        has_vel = vel[0] == vel[0] or vel[1] == vel[1] or vel[2] == vel[2]
        has_acc = acc[0] == acc[0] or acc[1] == acc[1] or acc[2] == acc[2]
        if has_acc and tm & 512:
            self._refuse(t, "sp_force", f"{name} force not supported")
            return None
        if not (has_pos or has_vel or has_acc):
            self._refuse(t, "sp_invalid", f"{name} invalid: no position, velocity or acceleration")
            return None
        if has_pos:
            p0, p1, p2 = pos      # (a NaN, an unused axis, compares False)
            if abs(p0) > MAX_POSITION or abs(p1) > MAX_POSITION or abs(p2) > MAX_POSITION:
                self._refuse(t, "sp_pos", f"{name}: position more than 1 km from origin refused")
                return None
        if has_vel and math.fsum([v * v for v in vel if v == v]) > MAX_SPEED * MAX_SPEED:
            self._refuse(t, "sp_speed", f"{name}: speed above {MAX_SPEED:.0f} m/s refused")
            return None
        if has_acc and math.fsum([v * v for v in acc if v == v]) > MAX_ACCEL * MAX_ACCEL:
            self._refuse(t, "sp_acc", f"{name}: acceleration above {MAX_ACCEL:.0f} m/s^2 refused")
            return None
        if yaw == yaw:
            if abs(yaw) > MAX_YAW:
                self._refuse(t, "sp_yaw", f"{name}: yaw {yaw:.3g} rad refused")
                return None
            yaw = rotations.wrap_pi(yaw)
        if yaw_rate == yaw_rate and abs(yaw_rate) > MAX_RATE:
            self._refuse(t, "sp_yawrate", f"{name}: yaw rate above {MAX_RATE:.0f} rad/s refused")
            return None
        return pos, vel, acc, yaw, yaw_rate

    def _for_us(self, m) -> bool:
        """A setpoint addressed to this vehicle (or to everyone); else counted ignored."""
        ts, tc = m.target_system, m.target_component
        if (ts == self.sysid or ts == 0) and (tc == COMPID or tc == 0):
            return True
        self.ignored += 1
        return False

    def _offboard_position(self, t, sp: PositionSetpoint) -> None:
        try:
            self._inputs += 1
            self.vehicle.offboard_position(t, sp)
        except Exception as exc:
            self._error(exc)

    def _h_set_position_target_global_int(self, t, L, m):
        if self._param("MAV_FWDEXTSP", 1) != 1:
            return
        if not self._for_us(m):
            return
        name = "SET_POSITION_TARGET_GLOBAL_INT"
        tm = m.type_mask
        pos = _NAN3
        if not tm & 7:
            frame = m.coordinate_frame
            if frame not in (_M.MAV_FRAME_GLOBAL_INT, _M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                self._refuse(t, "sp_frame", f"{name} invalid coordinate frame {frame}")
                return
            st = self._status()
            if not st.pos_valid:
                return  # PX4: needs a global reference
            if not _isfinite(m.alt):
                self._refuse(t, "sp_nonfinite", f"{name}: non-finite value in a used field")
                return
            n, e = _geodetic_to_ne(st.origin, m.lat_int / 1e7, m.lon_int / 1e7)
            d = (st.origin[2] - m.alt) if frame == _M.MAV_FRAME_GLOBAL_INT else (st.home[2] - m.alt)
            pos = (n, e, d)
        vel = (NAN if tm & 8 else m.vx, NAN if tm & 16 else m.vy, NAN if tm & 32 else m.vz)
        acc = (NAN if tm & 64 else m.afx, NAN if tm & 128 else m.afy, NAN if tm & 256 else m.afz)
        unmasked = _used_fields(m, tm, _SP_FIELDS[3:]) + (() if tm & 7 else (m.alt,))
        yaw = NAN if tm & 1024 else m.yaw
        yaw_rate = NAN if tm & 2048 else m.yaw_rate
        checked = self._check_sp(t, name, tm, (pos, vel, acc), yaw, yaw_rate, unmasked)
        if checked is None:
            return
        pos, vel, acc, yaw, yaw_rate = checked
        self._offboard_position(
            t, PositionSetpoint(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate)
        )

    def _h_set_attitude_target(self, t, L, m):
        if self._param("MAV_FWDEXTSP", 1) != 1:
            return
        if not self._for_us(m):
            return
        tm = m.type_mask
        attitude = not tm & 128
        body_rates = not tm & 1 and not tm & 2
        if attitude:
            self._refuse(
                t,
                "att_mode",
                "SET_ATTITUDE_TARGET: attitude setpoints unsupported in this "
                "SITL; send body rates + thrust (type_mask 128)",
            )
            return
        if not body_rates:
            return  # PX4 publishes nothing
        r = m.body_roll_rate
        p = m.body_pitch_rate
        y = 0.0 if tm & 4 else m.body_yaw_rate
        thr = 0.0 if tm & 64 else m.thrust
        if not (_isfinite(r) and _isfinite(p) and _isfinite(y) and _isfinite(thr)):
            self._refuse(t, "att_nonfinite", "SET_ATTITUDE_TARGET: non-finite rate or thrust")
            return
        if max(abs(r), abs(p), abs(y)) > MAX_RATE:
            self._refuse(
                t,
                "att_absurd",
                f"SET_ATTITUDE_TARGET: body rate above {MAX_RATE:.0f} rad/s refused",
            )
            return
        if not -0.01 <= thr <= 1.01:
            self._refuse(t, "att_absurd", "SET_ATTITUDE_TARGET: thrust must be in [0, 1]")
            return
        thr = 0.0 if thr < 0.0 else min(thr, 1.0)
        try:
            self._inputs += 1
            self.vehicle.offboard_rates(t, RateSetpoint(rates=(r, p, y), thrust=thr))
        except Exception as exc:
            self._error(exc)

    def _h_set_actuator_control_target(self, t, L, m):
        if self._param("MFM_EXT_CTRL", 0) != 1:
            return  # PX4 >= 1.14 has no handler for message 139
        if not self._for_us(m):
            return
        if m.group_mlx != 0:
            self._refuse(
                t,
                "act_group",
                f"SET_ACTUATOR_CONTROL_TARGET: group {m.group_mlx} unsupported "
                "(group 0 = motors 1-4)",
            )
            return
        c = m.controls[:4]
        out = []
        for v in c:
            if not _isfinite(v) or not -1e-6 <= v <= 1.0 + 1e-6:
                self._refuse(
                    t,
                    "act_range",
                    "SET_ACTUATOR_CONTROL_TARGET: motor commands must be finite and in [0, 1]",
                )
                return
            out.append(0.0 if v < 0.0 else 1.0 if v > 1.0 else float(v))
        try:
            self._inputs += 1
            self.vehicle.offboard_actuators(t, ActuatorSetpoint(motors=tuple(out)))
        except Exception as exc:
            self._error(exc)

    # -- external vision

    def _t_sample(self, t: float, L: _Link, usec: int) -> float:
        """When a vision sample was taken, on the vehicle's clock: ``mavlink_receiver.cpp``
        stamps it ``timesync.sync_stamp(usec)`` (the arrival time until timesync with
        this link's peer has converged), and EKF2 puts it EKF2_EV_DELAY earlier
        (``estimator_interface.cpp`` ``setExtVisionData``)."""
        ts = min(L.timesync.stamp(usec, t), t)
        return ts - self._param("EKF2_EV_DELAY", 0.0) / 1000.0

    @staticmethod
    def _variances(cov, naive: bool = False) -> tuple[tuple, tuple]:
        if naive or len(cov) < 21 or cov[0] != cov[0]:
            return _NAN3, _NAN3
        ok = _var_ok
        return (ok(cov[0]), ok(cov[6]), ok(cov[11])), (ok(cov[15]), ok(cov[18]), ok(cov[20]))

    def _vision(self, t, meas: VisionMeasurement) -> None:
        try:
            self._inputs += 1
            self.vehicle.vision(t, meas)
        except Exception as exc:
            self._error(exc)

    def _check_vision_pos(self, t, name, x, y, z) -> bool:
        if not (_isfinite(x) and _isfinite(y) and _isfinite(z)):
            self._refuse(t, "ev_nonfinite", f"{name}: non-finite position ignored")
            return False
        if max(abs(x), abs(y), abs(z)) > MAX_POSITION:
            self._refuse(t, "ev_absurd", f"{name}: position more than 1 km from origin ignored")
            return False
        return True

    def _h_vision_position_estimate(self, t, L, m):
        x, y, z = m.x, m.y, m.z
        if not (
            _isfinite(x) and _isfinite(y) and _isfinite(z)
            and abs(x) <= MAX_POSITION and abs(y) <= MAX_POSITION and abs(z) <= MAX_POSITION
        ):
            # refused (and said why) there
            self._check_vision_pos(t, "VISION_POSITION_ESTIMATE", x, y, z)
            return
        r, p, yw = m.roll, m.pitch, m.yaw
        quat = None
        if (
            _isfinite(r)
            and _isfinite(p)
            and _isfinite(yw)
            and abs(r) < MAX_YAW
            and abs(p) < MAX_YAW
            and abs(yw) < MAX_YAW
        ):
            quat = rotations.quat_from_euler(yw, p, r)
        pv, av = self._variances(m.covariance)
        self._vision(
            t,
            VisionMeasurement(
                self._t_sample(t, L, m.usec), (x, y, z), quat, pv, av, int(m.reset_counter)
            ),
        )

    def _h_odometry(self, t, L, m):
        est = m.estimator_type
        if est == _M.MAV_ESTIMATOR_TYPE_MOCAP:
            self._refuse(
                t,
                "odom_mocap",
                "ODOMETRY estimator_type MOCAP(6): PX4 would not fuse it; "
                "send VISION(2)/VIO(3) in frame 20 or 1",
                Severity.WARNING,
                once=True,
            )
            return
        if est not in (0, 1, 2, 3):
            self._refuse(t, "odom_est", f"ODOMETRY: estimator_type {est} unsupported")
            return
        frame = m.frame_id
        if frame not in (_M.MAV_FRAME_LOCAL_NED, _M.MAV_FRAME_LOCAL_FRD):
            self._refuse(
                t,
                f"odom_frame_{frame}",
                f"ODOMETRY frame_id {frame}: PX4 would not fuse the "
                "position; use LOCAL_FRD(20) or LOCAL_NED(1)",
                Severity.WARNING,
                once=True,
            )
            return
        x, y, z = m.x, m.y, m.z
        if not self._check_vision_pos(t, "ODOMETRY", x, y, z):
            return
        q = m.q
        quat = None
        if all(_isfinite(v) for v in q):
            nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
            if 0.5 < nq < 2.0:
                quat = (q[0] / nq, q[1] / nq, q[2] / nq, q[3] / nq)
        pv, av = self._variances(m.pose_covariance, naive=est == _M.MAV_ESTIMATOR_TYPE_NAIVE)
        if quat is None:
            av = _NAN3
        self._vision(
            t,
            VisionMeasurement(
                t_sample=self._t_sample(t, L, m.time_usec),
                pos=(x, y, z),
                quat=quat,
                pos_var=pv,
                att_var=av,
                reset_counter=int(m.reset_counter),
            ),
        )

    def _h_att_pos_mocap(self, t, L, m):
        self._refuse(
            t,
            "att_pos_mocap",
            "ATT_POS_MOCAP: PX4 would not fuse it (mocap odometry); send VISION_POSITION_ESTIMATE",
            Severity.WARNING,
            once=True,
        )
