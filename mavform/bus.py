"""The bus: MOCAP frames, vehicle states and fleet commands between processes.

Three kinds of traffic travel on a bus, plus a heartbeat:

- **frames** (:class:`~mavform.core.frames.MocapFrame`): every rigid body of one
  capture instant, published by the MOCAP process (``mavform mocap``) or the
  simulator, 50 Hz typically;
- **states** (:class:`VehicleState`): what each ground station knows of its own
  vehicle (position, velocity, yaw, armed, mode, flight phase, failsafe), so that
  a follower can track its leader;
- **commands** (:class:`FleetCommand`): ``land_all``, ``hold_all``, ``resume``
  for every vehicle of the fleet, with the issuing time and a sequence number;
- **heartbeats** (:class:`FleetHeartbeat`): issued periodically by whoever
  commands the fleet (:class:`FleetCommander`); a ground station that stops
  hearing them lands (the dead-man timer, :class:`HeartbeatMonitor`).

Two implementations share one interface, :class:`Bus`:

- :class:`InProcessBus`, the default, for the single-threaded fast
  co-simulation: delivery is synchronous, deterministic and zero-copy;
- :class:`MqttBus`, between processes and machines, over an MQTT broker with
  ``aiomqtt``. The MQTT client runs in a background thread with its own asyncio
  event loop; publishing only encodes the message and hands it over (a few tens
  of microseconds of the caller's time), and received messages are validated,
  decoded and handed back through thread-safe inboxes. The same object thus
  serves a synchronous ground-station loop (``sub.poll()``, ``sub.wait()``) and
  asyncio code (``await sub.get()``, ``async for msg in sub``).

Consumers subscribe with :meth:`Bus.subscribe`, either with a callback or, the
usual way for a loop, by polling the returned :class:`Subscription`::

    bus = make_bus("mqtt://127.0.0.1:1883", fleet="lab")
    sub = bus.subscribe({Kind.FRAME, Kind.STATE, Kind.COMMAND, Kind.HEARTBEAT})
    while flying:
        for msg in sub.poll(t):
            ...

Every received payload is validated: malformed JSON, missing or mistyped
fields, NaN or infinite numbers, a wrong schema version, an unknown kind or a
retained message is dropped and counted in :meth:`Bus.stats` (and logged once
per reason), never raised into the consumer. The wire format (topics, payloads,
QoS) is documented in ``docs/bus.md``.

Times are seconds. Message times (``t_capture``, ``t``) are on the clock of the
process that produced them; ``t_received`` is stamped by the receiving
:class:`MqttBus` with its ``clock`` (default ``time.time``, so that machines
synchronised with NTP/chrony compare). Positions and velocities are NED (m, m/s),
yaw in rad.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import numbers
import os
import random
import re
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any
from urllib.parse import unquote, urlsplit

from mavform.core.frames import MocapFrame, RigidBody

log = logging.getLogger(__name__)

#: Version of the payload schema; a payload with another ``"v"`` is dropped.
SCHEMA_VERSION = 1
#: Broker the MQTT bus connects to by default (mosquitto's default port).
DEFAULT_URL = "mqtt://127.0.0.1:1883"
#: Fleet name when none is given: the second level of every topic.
DEFAULT_FLEET = "default"
#: Largest payload accepted (bytes); bigger ones are dropped as ``too_large``.
MAX_PAYLOAD = 65536
#: Most rigid bodies in one frame.
MAX_BODIES = 256

_NAN = float("nan")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class Kind(StrEnum):
    """The kinds of bus traffic."""

    FRAME = "frame"
    STATE = "state"
    COMMAND = "command"
    HEARTBEAT = "heartbeat"


#: Every kind, the default of :meth:`Bus.subscribe`.
ALL_KINDS: frozenset[Kind] = frozenset(Kind)

#: MQTT QoS per kind. Frames, states and heartbeats are periodic: a lost one is
#: replaced by the next within 20-200 ms, and QoS 1 would only deliver stale data
#: late (a late heartbeat would even hide a dead link). Commands are rare and must
#: arrive: QoS 1 (at least once; receivers drop the duplicates).
QOS: dict[Kind, int] = {Kind.FRAME: 0, Kind.STATE: 0, Kind.COMMAND: 1, Kind.HEARTBEAT: 0}


class CommandKind(StrEnum):
    """Fleet commands."""

    LAND_ALL = "land_all"
    HOLD_ALL = "hold_all"
    RESUME = "resume"
    KILL_ALL = "kill_all"      # motors off at once: the last resort, only when commanded


# ----------------------------------------------------------------------------------------
# Messages
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleState:
    """What a ground station knows of its own vehicle, for the rest of the fleet.

    Attributes
    ----------
    name : str
        Vehicle name, unique in the fleet (letters, digits, ``_.-``; at most 64).
        It is also a level of the MQTT topic.
    sysid : int
        MAVLink system id (0..255).
    t : float
        Time of the estimate (s, publisher's clock).
    pos : (3,) floats
        Position, NED (m).
    vel : (3,) floats
        Velocity, NED (m/s).
    yaw : float
        Heading (rad).
    armed : bool
        Motors armed.
    mode : str
        Autopilot mode as PX4 names it (``"OFFBOARD"``, ``"AUTO.LAND"``, ...).
    phase : str
        Flight phase of the ground station (``"takeoff"``, ``"formation"``, ...).
    failsafe : str or None
        Active failsafe and why (``"mocap lost 0.6 s"``), or None.
    t_received : float
        When the state reached the consumer (s, consumer's clock); NaN unknown.
    plan_t : float or None
        The fleet's plan time at ``t`` (s, >= 0): a leader's mission time (s since its
        mission started, paused while it holds), a follower's the time it flies its
        keyframed slots at (its leader's, passed on down a chain); the clock of
        keyframed slots (:meth:`~mavform.station.planning.FollowerPlanner.sync_slots`).
        None: not known (before the mission; a station that publishes none).
    """

    name: str
    sysid: int
    t: float
    pos: tuple[float, float, float]
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    armed: bool = False
    mode: str = ""
    phase: str = ""
    failsafe: str | None = None
    t_received: float = _NAN
    plan_t: float | None = None


@dataclass(frozen=True, slots=True)
class FleetCommand:
    """A command for every vehicle of the fleet.

    Attributes
    ----------
    command : CommandKind
        ``land_all``, ``hold_all`` or ``resume`` (a string is converted).
    t : float
        Issuing time (s, issuer's clock).
    seq : int
        Sequence number of the issuer (>= 0, increasing).
    issuer : str
        Who issued it (``host-pid`` by default in :class:`FleetCommander`).
    reason : str
        Why, for the logs (``"operator"``, ``"geofence"``).
    t_received : float
        When it reached the consumer (s, consumer's clock); NaN unknown.
    """

    command: CommandKind
    t: float
    seq: int
    issuer: str = ""
    reason: str = ""
    t_received: float = _NAN

    def __post_init__(self) -> None:
        if not isinstance(self.command, CommandKind):
            try:
                object.__setattr__(self, "command", CommandKind(self.command))
            except ValueError:
                valid = ", ".join(c.value for c in CommandKind)
                raise ValueError(
                    f"unknown fleet command {self.command!r}; expected one of {valid}"
                ) from None


@dataclass(frozen=True, slots=True)
class FleetHeartbeat:
    """The fleet commander's periodic sign of life (the dead-man timer's input).

    Attributes
    ----------
    t : float
        Issuing time (s, issuer's clock).
    seq : int
        Sequence number (>= 0).
    issuer : str
        Who issues it.
    period : float
        Nominal period (s); 0 when unknown.
    last_command : CommandKind or None
        The issuer's last command (its "standing order"), repeated in every
        heartbeat so that a station that missed the command (it was offline when
        the command went out) learns it within one period; see
        :class:`CommandTracker`.
    last_seq : int
        Its sequence number (-1 with no command).
    last_t : float
        Its issuing time (s, issuer's clock; NaN with no command).
    t_received : float
        When it reached the consumer (s, consumer's clock); NaN unknown.
    """

    t: float
    seq: int
    issuer: str = ""
    period: float = 0.0
    last_command: CommandKind | None = None
    last_seq: int = -1
    last_t: float = _NAN
    t_received: float = _NAN

    def __post_init__(self) -> None:
        lc = self.last_command
        if lc is not None and not isinstance(lc, CommandKind):
            try:
                object.__setattr__(self, "last_command", CommandKind(lc))
            except ValueError:
                raise ValueError(f"unknown fleet command {lc!r}") from None

    def standing_order(self) -> FleetCommand | None:
        """The last command this heartbeat repeats, as a :class:`FleetCommand` (or None)."""
        if self.last_command is None:
            return None
        return FleetCommand(self.last_command, self.last_t, self.last_seq, self.issuer,
                            "standing order (heartbeat)", self.t_received)


#: Anything that travels on the bus.
Message = MocapFrame | VehicleState | FleetCommand | FleetHeartbeat

_KIND_OF_TYPE: dict[type, Kind] = {
    MocapFrame: Kind.FRAME,
    VehicleState: Kind.STATE,
    FleetCommand: Kind.COMMAND,
    FleetHeartbeat: Kind.HEARTBEAT,
}


def kind_of(msg: Message) -> Kind:
    """The :class:`Kind` of a message object (``TypeError`` for anything else)."""
    try:
        return _KIND_OF_TYPE[type(msg)]
    except KeyError:
        raise TypeError(f"not a bus message: {type(msg).__name__}") from None


def message_time(msg: Message) -> float:
    """When a message is due at its consumer: ``t_received`` if known, else its time (s)."""
    tr = msg.t_received
    if not math.isnan(tr):
        return tr
    return msg.t_capture if type(msg) is MocapFrame else msg.t


# ----------------------------------------------------------------------------------------
# Dead-man timer and the fleet commander
# ----------------------------------------------------------------------------------------


class HeartbeatMonitor:
    """Staleness check of the fleet heartbeat (the ground station's dead-man timer).

    The monitor only measures; the ground station acts (lands) when
    :meth:`stale` is True. It is not armed until the first heartbeat arrives or
    :meth:`arm` is called: a ground station flying without a fleet commander is
    not landed by it, but one that has heard a commander once (or armed the
    monitor at takeoff) lands when the commander goes silent.

    Parameters
    ----------
    timeout : float
        Silence (s) after which the heartbeat is stale. Choose a few periods of the
        commander (default 1.0 s for a 0.2 s period).

    Notes
    -----
    Staleness is measured on the consumer's clock, with the time each heartbeat
    was *received*, never with the issuer's ``t`` (another machine's clock).
    """

    def __init__(self, timeout: float = 1.0):
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"heartbeat timeout must be a positive number of seconds, got {timeout!r}")
        self.timeout = float(timeout)
        self.last: FleetHeartbeat | None = None
        self._t_last: float | None = None
        self._t_armed: float | None = None

    def arm(self, t: float) -> None:
        """Start the dead-man window at ``t`` (s) even if no heartbeat came yet."""
        self._t_armed = float(t)

    def feed(self, hb: FleetHeartbeat, t: float | None = None) -> None:
        """Record a heartbeat received at ``t`` (s; default its ``t_received``, else its ``t``)."""
        if not isinstance(hb, FleetHeartbeat):
            return
        if t is None:
            t = hb.t_received if math.isfinite(hb.t_received) else hb.t
        if not math.isfinite(t):
            return
        if self._t_last is None or t >= self._t_last:
            self._t_last = float(t)
            self.last = hb

    @property
    def armed(self) -> bool:
        """True once a heartbeat was heard or :meth:`arm` was called."""
        return self._t_last is not None or self._t_armed is not None

    def age(self, t: float) -> float:
        """Seconds since the last heartbeat (or since :meth:`arm`); inf if neither."""
        ref = self._t_last if self._t_last is not None else self._t_armed
        return math.inf if ref is None else t - ref

    def stale(self, t: float) -> bool:
        """True when armed and silent for longer than ``timeout`` at time ``t`` (s)."""
        return self.armed and self.age(t) > self.timeout

    def reason(self, t: float) -> str | None:
        """A one-line reason when stale (for the failsafe string), else None."""
        if not self.stale(t):
            return None
        if self._t_last is None:
            return f"no fleet heartbeat for {self.age(t):.1f} s since armed (timeout {self.timeout:g} s)"
        who = f" from {self.last.issuer}" if self.last is not None and self.last.issuer else ""
        return f"fleet heartbeat{who} silent for {self.age(t):.1f} s (timeout {self.timeout:g} s)"


def default_issuer() -> str:
    """``host-pid``: a readable, per-process issuer name."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "_", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


#: A heartbeat deadline is met this early (s): float rounding, not time.
DEADLINE_EPS = 1e-9


class FleetCommander:
    """Issues fleet commands and the periodic heartbeat on a bus.

    Parameters
    ----------
    bus : Bus
        Where to publish.
    issuer : str, optional
        Name in every command and heartbeat; default ``host-pid``.
    period : float
        Heartbeat period (s).
    clock : callable
        Time source (s) when no ``t`` is passed; default ``time.time``.

    Examples
    --------
    >>> cmdr = FleetCommander(bus, period=0.2)   # doctest: +SKIP
    >>> while running: cmdr.step(); time.sleep(0.05)   # doctest: +SKIP
    >>> cmdr.land_all("operator")   # doctest: +SKIP
    """

    def __init__(self, bus: Bus, issuer: str | None = None, *, period: float = 0.2,
                 clock: Callable[[], float] = time.time):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"heartbeat period must be positive, got {period!r}")
        self.bus = bus
        self.issuer = issuer or default_issuer()
        self.period = float(period)
        self.clock = clock
        self._cmd_seq = 0
        self._hb_seq = 0
        self._next_hb: float | None = None
        self._hb_t0 = 0.0
        self._hb_k = 0
        self.last: FleetCommand | None = None

    def command(self, command: CommandKind | str, reason: str = "", t: float | None = None) -> FleetCommand:
        """Publish one fleet command (QoS 1 on MQTT) and return it."""
        cmd = FleetCommand(command, self.clock() if t is None else t, self._cmd_seq, self.issuer, reason)
        self._cmd_seq += 1
        self.last = cmd
        self.bus.publish_command(cmd)
        return cmd

    def land_all(self, reason: str = "", t: float | None = None) -> FleetCommand:
        """Every vehicle lands where it is."""
        return self.command(CommandKind.LAND_ALL, reason, t)

    def kill_all(self, reason: str = "", t: float | None = None) -> FleetCommand:
        """Every vehicle stops its motors at once (falls): the operator's last resort."""
        return self.command(CommandKind.KILL_ALL, reason, t)

    def hold_all(self, reason: str = "", t: float | None = None) -> FleetCommand:
        """Every vehicle holds its position."""
        return self.command(CommandKind.HOLD_ALL, reason, t)

    def resume(self, reason: str = "", t: float | None = None) -> FleetCommand:
        """Vehicles resume their plans after a hold."""
        return self.command(CommandKind.RESUME, reason, t)

    def due(self, t: float) -> bool:
        """True when :meth:`step` at ``t`` (s) would publish a heartbeat."""
        return self._next_hb is None or t >= self._next_hb - DEADLINE_EPS

    def step(self, t: float | None = None) -> FleetHeartbeat | None:
        """Publish a heartbeat when one is due at ``t`` (absolute deadlines); return it or None.

        The deadlines are ``t0 + k * period`` from the first beat ``t0`` (re-phased
        when the caller fell more than a period behind), due from
        :data:`DEADLINE_EPS` before: a clock on a millisecond grid beats on its
        grid (0.6 s is not missed by the float 3 * 0.2 = 0.6000000000000001)."""
        t = self.clock() if t is None else t
        if self._next_hb is not None and t < self._next_hb - DEADLINE_EPS:
            return None
        last = self.last
        hb = FleetHeartbeat(t, self._hb_seq, self.issuer, self.period,
                            last.command if last else None, last.seq if last else -1,
                            last.t if last else _NAN)
        self._hb_seq += 1
        if self._next_hb is None or t - self._next_hb > self.period:
            self._hb_t0, self._hb_k = t, 1     # first beat, or we fell behind: re-phase
        else:
            self._hb_k += 1
        self._next_hb = self._hb_t0 + self._hb_k * self.period
        self.bus.publish_heartbeat(hb)
        return hb


class CommandTracker:
    """Yields each new fleet command once, from commands and heartbeats' standing orders.

    Feed it every :class:`FleetCommand` and :class:`FleetHeartbeat` a ground
    station receives; :meth:`feed` returns the command to act on, or None for a
    duplicate, an older command, or a heartbeat repeating a known one. Per
    issuer, a command is new if its ``seq`` is higher than the last one acted on,
    or if its issuing time ``t`` is later (an issuer restarted with the same name
    counts from 0 again).

    Notes
    -----
    A station that starts while the commander's standing order is ``land_all``
    learns it from the first heartbeat, and should not take off until a
    ``resume``.
    """

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, float]] = {}
        self.current: FleetCommand | None = None

    def feed(self, msg: Message) -> FleetCommand | None:
        if isinstance(msg, FleetHeartbeat):
            cmd = msg.standing_order()
        elif isinstance(msg, FleetCommand):
            cmd = msg
        else:
            return None
        if cmd is None or not math.isfinite(cmd.t):
            return None
        prev = self._last.get(cmd.issuer)
        if prev is not None and not (cmd.seq > prev[0] or cmd.t > prev[1]):
            return None
        self._last[cmd.issuer] = (cmd.seq, cmd.t)
        self.current = cmd
        return cmd


# ----------------------------------------------------------------------------------------
# Topics and URLs
# ----------------------------------------------------------------------------------------


def check_name(name: object, what: str = "name") -> str:
    """A fleet or vehicle name usable as one MQTT topic level, else ``ValueError``."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"bad {what} {name!r}: use 1-64 letters, digits, '_', '.', '-'")
    return name


class Topics:
    """The MQTT topic layout of one fleet.

    ============================================  =====  ==============================
    topic                                         QoS    payload
    ============================================  =====  ==============================
    ``mavform/<fleet>/mocap/frame``               0      :class:`MocapFrame`
    ``mavform/<fleet>/vehicle/<name>/state``      0      :class:`VehicleState`
    ``mavform/<fleet>/fleet/command``             1      :class:`FleetCommand`
    ``mavform/<fleet>/fleet/heartbeat``           0      :class:`FleetHeartbeat`
    ============================================  =====  ==============================
    """

    def __init__(self, fleet: str = DEFAULT_FLEET):
        self.fleet = check_name(fleet, "fleet name")
        self.base = f"mavform/{fleet}"
        self.frame = f"{self.base}/mocap/frame"
        self.command = f"{self.base}/fleet/command"
        self.heartbeat = f"{self.base}/fleet/heartbeat"
        self._state_prefix = f"{self.base}/vehicle/"

    def state(self, name: str) -> str:
        """Topic of one vehicle's state."""
        return f"{self._state_prefix}{name}/state"

    def filter(self, kind: Kind) -> str:
        """Subscription filter of a kind (states use the ``+`` wildcard)."""
        if kind is Kind.STATE:
            return f"{self._state_prefix}+/state"
        return {Kind.FRAME: self.frame, Kind.COMMAND: self.command, Kind.HEARTBEAT: self.heartbeat}[kind]

    def topic_of(self, kind: Kind, msg: Message) -> str:
        """Topic a message is published on."""
        return self.state(msg.name) if kind is Kind.STATE else self.filter(kind)

    def classify(self, topic: str) -> tuple[Kind, str | None] | None:
        """``(kind, vehicle name or None)`` of a received topic, or None if not ours."""
        if topic == self.frame:
            return Kind.FRAME, None
        if topic == self.command:
            return Kind.COMMAND, None
        if topic == self.heartbeat:
            return Kind.HEARTBEAT, None
        if topic.startswith(self._state_prefix) and topic.endswith("/state"):
            name = topic[len(self._state_prefix):-len("/state")]
            if name and "/" not in name:
                return Kind.STATE, name
        return None


@dataclass(frozen=True, slots=True)
class MqttUrl:
    """A parsed ``mqtt://[user[:password]@]host[:port]`` URL."""

    host: str
    port: int = 1883
    username: str | None = None
    password: str | None = None

    def __str__(self) -> str:
        return f"mqtt://{self.host}:{self.port}"


def parse_mqtt_url(url: str) -> MqttUrl:
    """Parse ``mqtt://host[:port]`` (default port 1883); ``ValueError`` in one line if bad."""
    hint = "expected mqtt://HOST[:PORT], e.g. mqtt://127.0.0.1:1883"
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"bad bus URL {url!r}: {hint}")
    text = url.strip()
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError:
        raise ValueError(f"bad bus URL {url!r}: the port must be a number 1..65535") from None
    if parts.scheme.lower() != "mqtt":
        raise ValueError(f"bad bus URL {url!r}: {hint} (or 'inproc')")
    if not parts.hostname:
        raise ValueError(f"bad bus URL {url!r}: no host; {hint}")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"bad bus URL {url!r}: no path or query expected (the fleet is set apart)")
    if port is not None and not 1 <= port <= 65535:
        raise ValueError(f"bad bus URL {url!r}: the port must be a number 1..65535")
    return MqttUrl(parts.hostname, port or 1883,
                   unquote(parts.username) if parts.username else None,
                   unquote(parts.password) if parts.password else None)


# ----------------------------------------------------------------------------------------
# Payload codec (shared with the replay log format)
# ----------------------------------------------------------------------------------------


class PayloadError(ValueError):
    """A received payload that is refused; ``reason`` is the counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def _reject_constant(name: str) -> float:
    raise PayloadError("nan", f"JSON constant {name}")


_json_decoder = json.JSONDecoder(parse_constant=_reject_constant)


def _finite(v: object) -> bool:
    return (type(v) is float and v - v == 0.0) or type(v) is int


def _vec3(d: dict, key: str) -> tuple[float, float, float]:
    if key not in d:
        raise PayloadError("missing_field", key)
    v = d[key]
    if type(v) is not list or len(v) != 3 or not all(type(x) in (int, float) for x in v):
        raise PayloadError("bad_field", f"{key} must be a list of 3 numbers")
    if not all(_finite(x) for x in v):
        raise PayloadError("nan", key)
    return (float(v[0]), float(v[1]), float(v[2]))


def _get(d: dict, key: str, types: tuple, default: Any = ...) -> Any:
    if key not in d:
        if default is ...:
            raise PayloadError("missing_field", key)
        return default
    v = d[key]
    if type(v) not in types:
        raise PayloadError("bad_field", f"{key} has type {type(v).__name__}")
    return v


def _num(d: dict, key: str, default: Any = ...) -> float:
    if key not in d:
        if default is ...:
            raise PayloadError("missing_field", key)
        return default
    v = d[key]
    if type(v) not in (int, float):
        raise PayloadError("bad_field", f"{key} has type {type(v).__name__}")
    if not _finite(v):
        raise PayloadError("nan", key)
    return float(v)


def _text(d: dict, key: str, maxlen: int, default: Any = ..., *, nullable: bool = False) -> Any:
    v = _get(d, key, (str, type(None)) if nullable else (str,), default)
    if isinstance(v, str) and len(v) > maxlen:
        raise PayloadError("bad_field", f"{key} longer than {maxlen}")
    return v


def _plan_time(d: dict) -> float | None:
    """A state's optional plan time ``pt`` (s, >= 0; absent or null: None)."""
    if d.get("pt") is None:
        return None
    pt = _num(d, "pt")
    if pt < 0.0:
        raise PayloadError("bad_field", "pt < 0")
    return pt


def _seq(d: dict) -> int:
    v = _get(d, "seq", (int,))
    if v < 0 or v >= 2**63:
        raise PayloadError("bad_field", "seq out of range")
    return v


def encode_frame(frame: MocapFrame, t_published: float) -> str:
    """The JSON text of a frame (one line, no spaces); see ``docs/bus.md``.

    A body with a non-finite pose is written ``[id, 0]`` (seen, no pose), which
    decodes to an untracked body. Positions are rounded to 0.1 mm, quaternions to
    1e-6.
    """
    parts = []
    for b in frame.bodies.values():
        p = b.pos
        q = b.quat
        s = p[0] + p[1] + p[2] + q[0] + q[1] + q[2] + q[3]
        if s - s == 0.0:
            parts.append("[%d,%.4f,%.4f,%.4f,%.6f,%.6f,%.6f,%.6f,%d]" % (  # noqa: UP031 - fastest
                b.id, p[0], p[1], p[2], q[0], q[1], q[2], q[3], 1 if b.tracked else 0))
        else:
            parts.append("[%d,0]" % b.id)  # noqa: UP031
    return '{"v":1,"k":"frame","seq":%d,"tc":%.6f,"tp":%.6f,"b":[%s]}' % (  # noqa: UP031
        frame.seq, frame.t_capture, t_published, ",".join(parts))


def encode(msg: Message, t_published: float) -> bytes:
    """The payload (UTF-8 JSON) of a message published at ``t_published`` (s)."""
    if type(msg) is MocapFrame:
        return encode_frame(msg, t_published).encode()
    if type(msg) is VehicleState:
        d = {"v": SCHEMA_VERSION, "k": "state", "name": msg.name, "sysid": int(msg.sysid),
             "t": float(msg.t), "tp": t_published, "pos": [float(x) for x in msg.pos],
             "vel": [float(x) for x in msg.vel], "yaw": float(msg.yaw), "armed": bool(msg.armed),
             "mode": msg.mode, "phase": msg.phase, "failsafe": msg.failsafe}
        if msg.plan_t is not None:
            d["pt"] = float(msg.plan_t)
    elif type(msg) is FleetCommand:
        d = {"v": SCHEMA_VERSION, "k": "command", "cmd": msg.command.value, "seq": int(msg.seq),
             "t": float(msg.t), "tp": t_published, "src": msg.issuer, "reason": msg.reason}
    elif type(msg) is FleetHeartbeat:
        d = {"v": SCHEMA_VERSION, "k": "heartbeat", "seq": int(msg.seq), "t": float(msg.t),
             "tp": t_published, "src": msg.issuer, "period": float(msg.period)}
        if msg.last_command is not None:
            d["lc"] = msg.last_command.value
            d["ls"] = int(msg.last_seq)
            d["lt"] = float(msg.last_t)
    else:
        raise TypeError(f"not a bus message: {type(msg).__name__}")
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def parse_payload(payload: bytes | str) -> dict:
    """JSON object of a payload, or :class:`PayloadError` (malformed, NaN, too large)."""
    if isinstance(payload, (bytes, bytearray, memoryview)):
        if len(payload) > MAX_PAYLOAD:
            raise PayloadError("too_large", f"{len(payload)} bytes")
        try:
            text = bytes(payload).decode("utf-8")
        except UnicodeDecodeError:
            raise PayloadError("malformed_json", "not UTF-8") from None
    elif isinstance(payload, str):
        if len(payload) > MAX_PAYLOAD:
            raise PayloadError("too_large", f"{len(payload)} characters")
        text = payload
    else:
        raise PayloadError("malformed_json", f"payload of type {type(payload).__name__}")
    try:
        d = _json_decoder.decode(text)
    except PayloadError:
        raise
    except (ValueError, RecursionError) as exc:
        raise PayloadError("malformed_json", str(exc)[:80]) from None
    if type(d) is not dict:
        raise PayloadError("not_object", type(d).__name__)
    return d


def _decode_frame(d: dict, t_received: float, on_body_drop: Callable[[str, str], None] | None) -> MocapFrame:
    seq = _seq(d)
    tc = _num(d, "tc")
    b = _get(d, "b", (list,))
    if len(b) > MAX_BODIES:
        raise PayloadError("bad_field", f"more than {MAX_BODIES} bodies")
    bodies: dict[int, RigidBody] = {}
    for e in b:
        if type(e) is not list or not e or type(e[0]) is not int:
            raise PayloadError("bad_field", "body entry must be [id, n, e, d, qw, qx, qy, qz, tracked]")
        bid = e[0]
        if bid in bodies:
            raise PayloadError("bad_field", f"body {bid} twice")
        if len(e) == 2 and e[1] == 0 and type(e[1]) is int:
            bodies[bid] = RigidBody(bid, (_NAN, _NAN, _NAN), (_NAN, _NAN, _NAN, _NAN), False)
            continue
        if len(e) != 9:
            raise PayloadError("bad_field", f"body {bid} has {len(e)} entries, expected 9")
        tr = e[8]
        if type(tr) is not int or tr not in (0, 1):
            raise PayloadError("bad_field", f"body {bid} tracked flag must be 0 or 1")
        vals = e[1:8]
        ok = True
        for v in vals:
            tv = type(v)
            if tv is float:
                if v - v != 0.0:
                    ok = False
            elif tv is not int:
                raise PayloadError("bad_field", f"body {bid} pose must be numbers")
        if not ok:
            if on_body_drop is not None:
                on_body_drop("nan", f"body {bid}")
            continue
        bodies[bid] = RigidBody(bid, (float(vals[0]), float(vals[1]), float(vals[2])),
                                (float(vals[3]), float(vals[4]), float(vals[5]), float(vals[6])),
                                tr == 1)
    return MocapFrame(seq, tc, bodies, t_received)


def decode(kind: Kind, payload: bytes | str | dict, *, t_received: float = _NAN,
           vehicle: str | None = None,
           on_body_drop: Callable[[str, str], None] | None = None) -> Message:
    """Validate and decode a payload of the given kind.

    Parameters
    ----------
    kind : Kind
        The kind the topic says; the payload's ``"k"`` must agree.
    payload : bytes, str or dict
        UTF-8 JSON (or its already parsed object).
    t_received : float
        Receive time to stamp (s, consumer's clock).
    vehicle : str, optional
        Vehicle name from the state topic; the payload's ``name`` must agree.
    on_body_drop : callable, optional
        ``f(reason, detail)`` for a body dropped from an otherwise good frame
        (a tracked body with a NaN pose).

    Returns
    -------
    Message

    Raises
    ------
    PayloadError
        With ``reason`` one of ``malformed_json``, ``not_object``, ``too_large``,
        ``bad_version``, ``unknown_kind``, ``kind_mismatch``, ``missing_field``,
        ``bad_field``, ``nan``, ``unknown_command``, ``name_mismatch``.
    """
    d = payload if type(payload) is dict else parse_payload(payload)
    v = d.get("v")
    if v != SCHEMA_VERSION or type(v) is not int:
        raise PayloadError("bad_version", f"v={v!r}, expected {SCHEMA_VERSION}")
    k = d.get("k")
    if k != kind.value:
        if not isinstance(k, str) or k not in ALL_KINDS:
            raise PayloadError("unknown_kind", f"k={k!r}"[:80])
        raise PayloadError("kind_mismatch", f"k={k!r} on a {kind.value} topic")
    if kind is Kind.FRAME:
        return _decode_frame(d, t_received, on_body_drop)
    if kind is Kind.STATE:
        name = _text(d, "name", 64)
        if not _NAME_RE.match(name):
            raise PayloadError("bad_field", "name")
        if vehicle is not None and name != vehicle:
            raise PayloadError("name_mismatch", f"{name!r} on the topic of {vehicle!r}")
        sysid = _get(d, "sysid", (int,))
        if not 0 <= sysid <= 255:
            raise PayloadError("bad_field", "sysid out of 0..255")
        return VehicleState(name, sysid, _num(d, "t"), _vec3(d, "pos"), _vec3(d, "vel"),
                            _num(d, "yaw"), _get(d, "armed", (bool,)), _text(d, "mode", 64),
                            _text(d, "phase", 64), _text(d, "failsafe", 200, None, nullable=True),
                            t_received, _plan_time(d))
    if kind is Kind.COMMAND:
        c = _text(d, "cmd", 32)
        try:
            cmd = CommandKind(c)
        except ValueError:
            raise PayloadError("unknown_command", repr(c)[:40]) from None
        return FleetCommand(cmd, _num(d, "t"), _seq(d), _text(d, "src", 64, ""),
                            _text(d, "reason", 200, ""), t_received)
    # heartbeat
    period = _num(d, "period", 0.0)
    if period < 0:
        raise PayloadError("bad_field", "period < 0")
    lc = _text(d, "lc", 32, None, nullable=True)
    last_cmd, last_seq, last_t = None, -1, _NAN
    if lc is not None:
        try:
            last_cmd = CommandKind(lc)
        except ValueError:
            raise PayloadError("unknown_command", repr(lc)[:40]) from None
        last_seq = _get(d, "ls", (int,))
        if not 0 <= last_seq < 2**63:
            raise PayloadError("bad_field", "ls out of range")
        last_t = _num(d, "lt")
    return FleetHeartbeat(_num(d, "t"), _seq(d), _text(d, "src", 64, ""), period,
                          last_cmd, last_seq, last_t, t_received)


# ----------------------------------------------------------------------------------------
# Publish-side checks (cheap; run in the caller's thread)
# ----------------------------------------------------------------------------------------


def _real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _integral(x: object) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _numbers_reason(*xs: object) -> str | None:
    """None if all are finite real numbers, else ``bad_field`` or ``nan``."""
    for x in xs:
        if not _real(x):
            return "bad_field"
    for x in xs:
        if not math.isfinite(x):
            return "nan"
    return None


def check_message(kind: Kind, msg: object) -> str | None:
    """Why a message may not be published (a reason key), or None if it is fine.

    Numbers may be Python or numpy scalars; they are converted on encoding.
    """
    if kind is Kind.FRAME:
        if type(msg) is not MocapFrame:
            return "wrong_type"
        if not _integral(msg.seq) or msg.seq < 0:
            return "bad_field"
        r = _numbers_reason(msg.t_capture)
        if r is not None:
            return r
        if not isinstance(msg.bodies, dict) or len(msg.bodies) > MAX_BODIES:
            return "bad_field"
        for b in msg.bodies.values():
            if type(b) is not RigidBody or not _integral(b.id):
                return "bad_field"
            try:
                if len(b.pos) != 3 or len(b.quat) != 4:
                    return "bad_field"
            except TypeError:
                return "bad_field"
        return None
    if kind is Kind.STATE:
        if type(msg) is not VehicleState:
            return "wrong_type"
        if not isinstance(msg.name, str) or not _NAME_RE.match(msg.name):
            return "bad_field"
        if not _integral(msg.sysid) or not 0 <= msg.sysid <= 255:
            return "bad_field"
        try:
            if len(msg.pos) != 3 or len(msg.vel) != 3:
                return "bad_field"
            r = _numbers_reason(msg.t, msg.yaw, *msg.pos, *msg.vel)
        except TypeError:
            return "bad_field"
        if r is None and msg.plan_t is not None:
            r = _numbers_reason(msg.plan_t) or ("bad_field" if msg.plan_t < 0 else None)
        if r is not None:
            return r
        if not isinstance(msg.mode, str) or not isinstance(msg.phase, str):
            return "bad_field"
        if len(msg.mode) > 64 or len(msg.phase) > 64:
            return "bad_field"
        if msg.failsafe is not None and (not isinstance(msg.failsafe, str) or len(msg.failsafe) > 200):
            return "bad_field"
        return None
    if kind is Kind.COMMAND:
        if type(msg) is not FleetCommand:
            return "wrong_type"
        r = _numbers_reason(msg.t)
        if r is not None:
            return r
        if not _integral(msg.seq) or msg.seq < 0:
            return "bad_field"
        if not isinstance(msg.issuer, str) or len(msg.issuer) > 64:
            return "bad_field"
        if not isinstance(msg.reason, str) or len(msg.reason) > 200:
            return "bad_field"
        return None
    if type(msg) is not FleetHeartbeat:
        return "wrong_type"
    r = _numbers_reason(msg.t, msg.period)
    if r is not None:
        return r
    if msg.period < 0 or not _integral(msg.seq) or msg.seq < 0:
        return "bad_field"
    if not isinstance(msg.issuer, str) or len(msg.issuer) > 64:
        return "bad_field"
    if msg.last_command is not None:
        if not _integral(msg.last_seq) or msg.last_seq < 0:
            return "bad_field"
        r = _numbers_reason(msg.last_t)
        if r is not None:
            return r
    return None


# ----------------------------------------------------------------------------------------
# Subscriptions
# ----------------------------------------------------------------------------------------


def _as_kinds(kinds: Kind | str | Iterable[Kind | str] | None) -> frozenset[Kind]:
    if kinds is None:
        return ALL_KINDS
    if isinstance(kinds, str):
        kinds = (kinds,)
    out = set()
    for k in kinds:
        try:
            out.add(Kind(k))
        except ValueError:
            valid = ", ".join(x.value for x in Kind)
            raise ValueError(f"unknown message kind {k!r}; expected one of {valid}") from None
    if not out:
        raise ValueError("subscribe to at least one kind")
    return frozenset(out)


def _wake(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


def _wake_all(waiters) -> None:
    """Wake each ``(loop, future)`` of ``waiters`` in its own event loop."""
    for loop, fut in waiters:
        try:
            loop.call_soon_threadsafe(_wake, fut)
        except RuntimeError:  # that loop is closed
            pass


class Subscription:
    """One consumer's view of a bus: a callback, or an inbox to poll.

    Created by :meth:`Bus.subscribe`. A polling subscription keeps what arrived
    in a bounded FIFO inbox (oldest dropped and counted in ``overflow`` when a
    consumer stops polling). Thread-safe: the MQTT bus fills it from its network
    thread while the consumer drains it from its own.

    Attributes
    ----------
    kinds : frozenset of Kind
        What it receives.
    vehicle : str or None
        Receive only this vehicle's states (other kinds unaffected).
    overflow : int
        Messages dropped because the inbox was full.
    """

    def __init__(self, bus: Bus, kinds: frozenset[Kind], callback: Callable[[Message], None] | None,
                 vehicle: str | None, maxlen: int, time_gated: bool):
        self.bus = bus
        self.kinds = kinds
        self.vehicle = vehicle
        self.callback = callback
        self.overflow = 0
        self.callback_errors = 0
        self._maxlen = maxlen
        self._gated = time_gated
        self._q: collections.deque = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []
        self._closed = False

    # -- delivery (bus side) --------------------------------------------------------------
    def _deliver(self, msg: Message) -> None:
        cb = self.callback
        if cb is not None:
            try:
                cb(msg)
            except Exception as exc:  # noqa: BLE001 - a consumer bug must not break the bus
                self.callback_errors += 1
                if self.callback_errors == 1:
                    log.error("bus callback %r raised %s: %s (further errors counted, not logged)",
                              cb, type(exc).__name__, exc)
            return
        with self._cond:
            if self._closed:
                return
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.overflow += 1
                if self.overflow == 1:
                    log.warning("bus inbox full (%d messages): dropping the oldest; poll more often",
                                self._maxlen)
            self._q.append(msg)
            waiters = self._notify()
        _wake_all(waiters)

    # -- consumer side ----------------------------------------------------------------------
    def poll(self, t: float | None = None) -> list[Message]:
        """Everything that arrived since the last poll, in arrival order.

        Parameters
        ----------
        t : float, optional
            Consumer's time (s). On an :class:`InProcessBus` only messages due by
            ``t`` are returned (due = ``t_received`` if set, else the message's own
            time), the rest stay for a later poll; this lets a simulated MOCAP
            publish a frame ahead with its delivery time. On an :class:`MqttBus`
            everything that arrived is returned and ``t`` is ignored (messages
            are stamped on arrival).
        """
        with self._cond:
            if not self._q:
                return []
            if t is None or not self._gated:
                out = list(self._q)
                self._q.clear()
                return out
            out = []
            keep: collections.deque = collections.deque()
            for m in self._q:
                (out if message_time(m) <= t else keep).append(m)
            self._q = keep
            return out

    def wait(self, timeout: float | None = None) -> list[Message]:
        """Block until something arrives (or ``timeout`` s pass), then :meth:`poll`."""
        with self._cond:
            if not self._q and not self._closed:
                self._cond.wait(timeout)
        return self.poll()

    def pending(self) -> int:
        """How many messages wait in the inbox."""
        return len(self._q)

    async def get(self) -> Message:
        """The next message (asyncio). Raises :class:`BusClosed` once closed."""
        if self.callback is not None:
            raise BusError("this subscription delivers to a callback; it has no inbox")
        while True:
            with self._cond:
                if self._q:
                    return self._q.popleft()
                if self._closed:
                    raise BusClosed("subscription closed")
                loop = asyncio.get_running_loop()
                fut = loop.create_future()
                self._waiters.append((loop, fut))
            await fut

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Message:
        try:
            return await self.get()
        except BusClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Stop receiving; waiting :meth:`get` calls end."""
        self.bus._remove_subscription(self)
        with self._cond:
            self._closed = True
            waiters = self._notify()
        _wake_all(waiters)

    def _notify(self) -> list:
        """Wake the threads waiting on the inbox and hand over the asyncio waiters to
        wake (with :func:`_wake_all`, outside the lock). Call holding ``_cond``."""
        self._cond.notify_all()
        waiters = self._waiters
        self._waiters = []
        return waiters

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------
# The bus interface
# ----------------------------------------------------------------------------------------


class BusError(Exception):
    """Base of the bus's errors."""


class BusConnectionError(BusError):
    """The broker cannot be reached (at start)."""


class BusClosed(BusError):
    """The bus or subscription was closed."""


@dataclass
class BusStats:
    """Counters of a bus (a snapshot from :meth:`Bus.stats`).

    Attributes
    ----------
    published : dict
        Messages handed to the transport, by kind.
    received : dict
        Valid messages received, by kind.
    dropped : dict
        Received payloads (or bodies) refused, by reason (``malformed_json``,
        ``nan``, ``bad_version``, ``unknown_kind``, ``duplicate``, ``retained``, ...).
    dropped_kind : dict
        The same, by the kind of the topic.
    refused : dict
        Messages refused at publish (by reason: ``wrong_type``, ``bad_field``,
        ``nan``, ``closed``).
    offline : dict
        Messages not sent because the broker was unreachable, by kind (frames,
        states and heartbeats are dropped; commands wait ``command_ttl``).
    """

    published: dict = field(default_factory=dict)
    received: dict = field(default_factory=dict)
    dropped: dict = field(default_factory=dict)
    dropped_kind: dict = field(default_factory=dict)
    refused: dict = field(default_factory=dict)
    offline: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class BusStatus:
    """Connection state a ground station checks (from :meth:`Bus.status`).

    Attributes
    ----------
    connected : bool
        Connected to the broker (always True for the in-process bus until closed).
    since : float
        When ``connected`` last changed (s, bus clock); NaN before any change.
    last_rx : float
        When the last valid message was received (s, bus clock); NaN if none.
    reconnects : int
        Successful connections after the first.
    error : str or None
        The last connection error.
    """

    connected: bool
    since: float
    last_rx: float
    reconnects: int
    error: str | None


class Bus(ABC):
    """Publish/subscribe of frames, states, commands and heartbeats for one fleet.

    Publishing never blocks and never raises for bad input: a message that fails
    the checks is refused, counted (``stats().refused``), logged once per reason,
    and ``False`` is returned.
    """

    _time_gated = False

    def __init__(self, fleet: str = DEFAULT_FLEET):
        self.topics = Topics(fleet)
        self.fleet = self.topics.fleet
        self._subs: tuple[Subscription, ...] = ()
        self._subs_lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self._stats = BusStats()
        self._logged: set = set()
        self._closed = False

    # -- publishing ---------------------------------------------------------------------------
    def publish_frame(self, frame: MocapFrame) -> bool:
        """Publish a MOCAP frame (QoS 0). True if accepted."""
        return self._publish(Kind.FRAME, frame)

    def publish_state(self, state: VehicleState) -> bool:
        """Publish a vehicle's state (QoS 0). True if accepted."""
        return self._publish(Kind.STATE, state)

    def publish_command(self, cmd: FleetCommand) -> bool:
        """Publish a fleet command (QoS 1; kept ``command_ttl`` s while offline). True if accepted."""
        return self._publish(Kind.COMMAND, cmd)

    def publish_heartbeat(self, hb: FleetHeartbeat) -> bool:
        """Publish a fleet heartbeat (QoS 0). True if accepted."""
        return self._publish(Kind.HEARTBEAT, hb)

    def publish(self, msg: Message) -> bool:
        """Publish any message by its type."""
        try:
            kind = kind_of(msg)
        except TypeError:
            self._refuse(Kind.FRAME, "wrong_type", type(msg).__name__)
            return False
        return self._publish(kind, msg)

    def _publish(self, kind: Kind, msg: Message) -> bool:
        if self._closed:
            self._refuse(kind, "closed", "bus closed")
            return False
        reason = check_message(kind, msg)
        if reason is not None:
            self._refuse(kind, reason, type(msg).__name__)
            return False
        ok = self._send(kind, msg)
        if ok:
            self._count("published", kind.value)
        return ok

    @abstractmethod
    def _send(self, kind: Kind, msg: Message) -> bool:
        """Transport a checked message."""

    # -- subscribing --------------------------------------------------------------------------
    def subscribe(self, kinds: Kind | str | Iterable[Kind | str] | None = None,
                  callback: Callable[[Message], None] | None = None, *,
                  vehicle: str | None = None, maxlen: int = 4096) -> Subscription:
        """Receive messages of some kinds.

        Parameters
        ----------
        kinds : Kind, str or iterable of them, optional
            What to receive; default every kind.
        callback : callable, optional
            ``f(msg)`` called on delivery: inside the publish call on an
            :class:`InProcessBus`, on the network thread on an :class:`MqttBus`
            (keep it short and thread-safe). Without a callback, messages wait in
            the subscription's inbox for :meth:`Subscription.poll`.
        vehicle : str, optional
            Only this vehicle's states.
        maxlen : int
            Inbox size (messages).

        Returns
        -------
        Subscription
        """
        if self._closed:
            raise BusClosed("bus closed")
        ks = _as_kinds(kinds)
        if vehicle is not None:
            check_name(vehicle, "vehicle name")
        if callback is not None and not callable(callback):
            raise TypeError("callback must be callable")
        if not (isinstance(maxlen, int) and maxlen > 0):
            raise ValueError(f"maxlen must be a positive integer, got {maxlen!r}")
        sub = Subscription(self, ks, callback, vehicle, maxlen, self._time_gated)
        with self._subs_lock:
            self._subs = (*self._subs, sub)
        self._on_subscribe(sub)
        return sub

    def _on_subscribe(self, sub: Subscription) -> None:
        """Hook: transport-level subscription."""

    def _remove_subscription(self, sub: Subscription) -> None:
        with self._subs_lock:
            self._subs = tuple(s for s in self._subs if s is not sub)

    def _dispatch(self, kind: Kind, msg: Message) -> None:
        for s in self._subs:
            if kind in s.kinds and (s.vehicle is None or kind is not Kind.STATE or msg.name == s.vehicle):
                s._deliver(msg)

    # -- state --------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """True while messages can flow."""
        return not self._closed

    @property
    def last_rx(self) -> float:
        """When the last valid message was received (s); NaN if none."""
        return _NAN

    def status(self) -> BusStatus:
        """Connection state, for the ground station's checks."""
        return BusStatus(self.connected, _NAN, self.last_rx, 0, None)

    def stats(self) -> BusStats:
        """A snapshot of the counters."""
        with self._stats_lock:
            s = self._stats
            return BusStats(dict(s.published), dict(s.received), dict(s.dropped),
                            dict(s.dropped_kind), dict(s.refused), dict(s.offline))

    def close(self) -> None:
        """Stop the bus; later publishes are refused."""
        self._closed = True
        for s in self._subs:
            s.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- bookkeeping ----------------------------------------------------------------------------
    def _count(self, group: str, key: str, n: int = 1) -> None:
        with self._stats_lock:
            d = getattr(self._stats, group)
            d[key] = d.get(key, 0) + n

    def _log_once(self, key: object, level: int, msg: str, *args: object) -> None:
        if key in self._logged:
            return
        self._logged.add(key)
        log.log(level, msg + " (logged once; see Bus.stats())", *args)

    def _refuse(self, kind: Kind, reason: str, detail: str) -> None:
        self._count("refused", reason)
        self._log_once(("refused", kind, reason), logging.WARNING,
                       "bus %s: refused to publish a %s: %s (%s)", self.fleet, kind.value, reason, detail)

    def _drop(self, kind: Kind | None, reason: str, detail: str) -> None:
        with self._stats_lock:
            d = self._stats.dropped
            d[reason] = d.get(reason, 0) + 1
            kk = kind.value if kind is not None else "unknown"
            dk = self._stats.dropped_kind
            dk[kk] = dk.get(kk, 0) + 1
        self._log_once(("dropped", kind, reason), logging.WARNING,
                       "bus %s: dropped a received %s: %s %s", self.fleet,
                       kind.value if kind is not None else "message", reason, detail)


# ----------------------------------------------------------------------------------------
# In-process bus
# ----------------------------------------------------------------------------------------


class InProcessBus(Bus):
    """The bus inside one process: synchronous, deterministic, zero-copy.

    A published message is delivered before ``publish_*`` returns, to every
    matching subscription in the order they subscribed; the very object is
    handed over (messages are frozen). A callback that publishes is served after
    the current message has reached everyone, so every subscriber sees one global
    order. :meth:`Subscription.poll` with a time ``t`` returns only messages due
    by ``t`` (see there). Thread-safe, but meant for one thread.

    Parameters
    ----------
    fleet : str
        Fleet name (only for symmetry with :class:`MqttBus`).
    """

    _time_gated = True

    def __init__(self, fleet: str = DEFAULT_FLEET):
        super().__init__(fleet)
        self._pending: collections.deque = collections.deque()
        self._delivering = False
        self._lock = threading.RLock()
        self._last_rx = _NAN

    def _send(self, kind: Kind, msg: Message) -> bool:
        with self._lock:
            self._pending.append((kind, msg))
            if self._delivering:
                return True  # a callback published: served after the current message
            self._delivering = True
            try:
                pending = self._pending
                while pending:
                    k, m = pending.popleft()
                    self._count("received", k.value)
                    self._last_rx = message_time(m)
                    self._dispatch(k, m)
            finally:
                self._delivering = False
        return True

    @property
    def last_rx(self) -> float:
        """Time of the last message delivered (its own time stamp, s); NaN if none."""
        return self._last_rx


# ----------------------------------------------------------------------------------------
# MQTT bus
# ----------------------------------------------------------------------------------------


def default_client_id() -> str:
    """``mavform-host-pid-xxxx``: unique per process (MQTT requires unique ids)."""
    return f"mavform-{default_issuer()}-{random.getrandbits(16):04x}"


class MqttBus(Bus):
    """The bus over an MQTT broker (aiomqtt in a background thread).

    Parameters
    ----------
    url : str
        ``mqtt://[user[:password]@]host[:port]``.
    client_id : str, optional
        MQTT client id, unique on the broker (a second client with the same id
        disconnects the first); default ``mavform-host-pid-xxxx``.
    fleet : str
        Second topic level: fleets sharing a broker do not see each other.
    connect_timeout : float or None
        Wait up to this long (s) for the first connection and raise
        :class:`BusConnectionError` if the broker cannot be reached. None: return
        at once and keep trying in the background (``connected`` tells).
    keepalive : int
        MQTT keepalive (s); a silently dead broker is noticed after 1.5x this.
    backoff : (float, float)
        First and largest delay (s) between reconnection attempts; the delay
        doubles each failure, with +-20 % jitter, and resets on success.
    clock : callable
        Time source (s) for ``t_received``, publish stamps and status; default
        ``time.time`` (wall clock, comparable between NTP-synced machines).
    command_ttl : float
        How long (s) a command published while disconnected is kept and sent on
        reconnection; older ones are dropped with a warning.

    Notes
    -----
    Threads: the constructor starts one daemon thread running an asyncio loop
    with the aiomqtt client. ``publish_*`` encode in the caller's thread and hand
    the payload over (no network I/O, no waiting); frames, states and heartbeats
    published while disconnected are dropped (stale data has no value). Received
    payloads are decoded and validated on the network thread and put in the
    subscriptions' inboxes (or passed to their callbacks, on that thread).
    Retained messages are dropped: a retained command would land every station
    that starts later. Commands are de-duplicated by ``(issuer, seq, t)`` (QoS 1
    delivers at least once).
    """

    def __init__(self, url: str = DEFAULT_URL, client_id: str | None = None, *,
                 fleet: str = DEFAULT_FLEET, connect_timeout: float | None = 5.0,
                 keepalive: int = 5, backoff: tuple[float, float] = (0.2, 5.0),
                 clock: Callable[[], float] = time.time, command_ttl: float = 5.0):
        import aiomqtt  # noqa: F401  (fail here, not in the thread, if missing)

        self.addr = parse_mqtt_url(url)
        super().__init__(fleet)
        self.url = str(self.addr)
        self.client_id = client_id or default_client_id()
        if not isinstance(self.client_id, str) or not self.client_id or len(self.client_id) > 128:
            raise ValueError(f"bad MQTT client id {client_id!r}")
        b0, b1 = backoff
        if not (0 < b0 <= b1):
            raise ValueError(f"backoff must be (first, largest) with 0 < first <= largest, got {backoff!r}")
        self._backoff = (float(b0), float(b1))
        self._keepalive = int(keepalive)
        self._clock = clock
        self._command_ttl = float(command_ttl)

        self._out_lock = threading.Lock()
        self._outq: list = []
        self._wake_pending = False
        self._offline_cmds: list = []
        self._inflight: set = set()
        self._filters: dict[str, int] = {}
        self._filters_lock = threading.Lock()
        self._client = None  # aiomqtt.Client while connected (loop thread only)
        self._connected_evt = threading.Event()
        self._is_connected = False
        self._since = _NAN
        self._last_rx = _NAN
        self._reconnects = 0
        self._n_connects = 0
        self._error: str | None = None
        self._seen_cmds: collections.OrderedDict = collections.OrderedDict()
        self._mqtt_log = logging.getLogger(__name__ + ".mqtt")

        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._thread_main, daemon=True,
                                        name=f"mavform-bus-{self.client_id}")
        self._started = threading.Event()
        self._thread.start()
        self._started.wait(5.0)
        if connect_timeout is not None:
            if not self._connected_evt.wait(connect_timeout):
                err = self._error or "no answer"
                self.close(timeout=1.0)
                raise BusConnectionError(
                    f"cannot reach the MQTT broker at {self.addr.host}:{self.addr.port} within "
                    f"{connect_timeout:g} s ({err}); is one running? (e.g. mosquitto -p {self.addr.port})")

    # -- public state -----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """True while connected to the broker (and subscribed)."""
        return self._is_connected and not self._closed

    @property
    def last_rx(self) -> float:
        """When the last valid message was received (s, bus clock); NaN if none."""
        return self._last_rx

    def status(self) -> BusStatus:
        return BusStatus(self.connected, self._since, self._last_rx, self._reconnects, self._error)

    def wait_connected(self, timeout: float | None = None) -> bool:
        """Block until connected (True) or ``timeout`` s pass (False)."""
        return self._connected_evt.wait(timeout) and not self._closed

    # -- publishing (caller's thread) ---------------------------------------------------------------
    def _send(self, kind: Kind, msg: Message) -> bool:
        tp = self._clock()
        try:
            payload = encode(msg, tp)
        except Exception as exc:  # noqa: BLE001 - check_message let something odd through
            self._refuse(kind, "bad_field", str(exc))
            return False
        item = (kind, self.topics.topic_of(kind, msg), payload, tp, msg)
        with self._out_lock:
            self._outq.append(item)
            if self._wake_pending:
                return True
            self._wake_pending = True
        try:
            self._loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # loop closed under us
            self._refuse(kind, "closed", "bus closed")
            return False
        return True

    # -- loop thread ------------------------------------------------------------------------------
    def _thread_main(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = asyncio.Event()
        self._started.set()
        try:
            self._loop.run_until_complete(self._supervise())
        except Exception:  # pragma: no cover - a bug, keep the process alive
            log.exception("MQTT bus thread failed")
        finally:
            self._set_connected(False, None)
            if self._offline_cmds:
                log.warning("bus %s: %d fleet command(s) were never sent (broker unreachable)",
                            self.fleet, len(self._offline_cmds))
            try:
                tasks = [t for t in asyncio.all_tasks(self._loop) if not t.done()]
                for t in tasks:
                    t.cancel()
                if tasks:
                    self._loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
                self._loop.run_until_complete(self._loop.shutdown_default_executor())
            finally:
                self._loop.close()

    def _set_connected(self, up: bool, error: str | None) -> None:
        if up != self._is_connected:
            self._since = self._clock()
        self._is_connected = up
        if error is not None:
            self._error = error
        if up:
            self._connected_evt.set()
        else:
            self._connected_evt.clear()

    async def _supervise(self) -> None:
        import aiomqtt

        delay = self._backoff[0]
        t_lost = None
        while not self._stop.is_set():
            client = aiomqtt.Client(
                self.addr.host, self.addr.port, username=self.addr.username,
                password=self.addr.password, identifier=self.client_id, logger=self._mqtt_log,
                keepalive=self._keepalive, timeout=max(2.0, float(self._keepalive)),
                clean_session=True,
                # small messages at 50 Hz: no Nagle (it adds ~40 ms with delayed ACKs)
                socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),))
            client.pending_calls_threshold = 10000
            try:
                async with client:
                    self._n_connects += 1
                    if self._n_connects > 1:
                        self._reconnects += 1
                        lost_for = f" after {time.monotonic() - t_lost:.1f} s" if t_lost else ""
                        log.info("bus %s: reconnected to %s%s", self.fleet, self.url, lost_for)
                    else:
                        log.info("bus %s: connected to %s as %s", self.fleet, self.url, self.client_id)
                    delay = self._backoff[0]
                    await self._session(client)
            except aiomqtt.MqttError as exc:
                err = str(exc) or type(exc).__name__
                if self._is_connected:
                    t_lost = time.monotonic()
                    log.warning("bus %s: lost the MQTT broker %s (%s); reconnecting", self.fleet,
                                self.url, err)
                else:
                    log.debug("bus %s: cannot connect to %s: %s", self.fleet, self.url, err)
                self._client = None
                self._set_connected(False, err)
            except Exception as exc:  # never let the thread die (logged below)
                self._client = None
                self._set_connected(False, f"{type(exc).__name__}: {exc}")
                log.exception("bus %s: unexpected MQTT error", self.fleet)
            if self._stop.is_set():
                break
            try:
                await asyncio.wait_for(self._stop.wait(), delay * random.uniform(0.8, 1.2))
            except TimeoutError:
                pass
            delay = min(delay * 2.0, self._backoff[1])

    async def _session(self, client) -> None:
        done_filters: set[str] = set()
        while True:  # subscribe everything, including filters added meanwhile
            with self._filters_lock:
                todo = {f: q for f, q in self._filters.items() if f not in done_filters}
                if not todo:
                    self._client = client
                    self._set_connected(True, None)
                    break
            for f, qos in todo.items():
                await client.subscribe(f, qos=qos)
                done_filters.add(f)
        self._resend_offline_commands(client)
        self._drain()
        reader = asyncio.ensure_future(self._reader(client))
        stopper = asyncio.ensure_future(self._stop.wait())
        try:
            done, _ = await asyncio.wait({reader, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            if not stopper.done():
                stopper.cancel()
        if reader in done:
            self._client = None
            reader.result()  # raises the MqttError of the disconnection
            return
        # closing: send what is queued, wait (briefly) for QoS 1 acknowledgements
        self._drain()
        if self._inflight:
            await asyncio.wait(set(self._inflight), timeout=1.0)
        reader.cancel()
        self._client = None

    async def _reader(self, client) -> None:
        async for m in client.messages:
            self._on_message(m.topic.value, m.payload, m.retain)

    def _drain(self) -> None:
        with self._out_lock:
            items = self._outq
            self._outq = []
            self._wake_pending = False
        if not items:
            return
        client = self._client if self._is_connected else None
        for item in items:
            kind = item[0]
            if client is None:
                if kind is Kind.COMMAND:
                    self._offline_cmds.append((item, time.monotonic()))
                self._count("offline", kind.value)
                continue
            self._start_publish(client, item, time.monotonic())

    def _start_publish(self, client, item, t_queued: float) -> None:
        kind, topic, payload = item[0], item[1], item[2]
        task = self._loop.create_task(client.publish(topic, payload, qos=QOS[kind]))
        self._inflight.add(task)
        task.add_done_callback(
            lambda t, item=item, tq=t_queued, c=client: self._publish_done(t, item, tq, c))

    def _publish_done(self, task: asyncio.Task, item, t_queued: float, client) -> None:
        self._inflight.discard(task)
        if task.cancelled():
            exc: BaseException | None = asyncio.CancelledError()
        else:
            exc = task.exception()
        if exc is None:
            return
        kind = item[0]
        if kind is Kind.COMMAND and not (self._stop is not None and self._stop.is_set()):
            current = self._client if self._is_connected else None
            if current is not None and current is not client:
                if time.monotonic() - t_queued <= self._command_ttl:
                    self._start_publish(current, item, t_queued)  # already reconnected
                return
            self._offline_cmds.append((item, t_queued))  # resend after reconnection
            return
        self._count("offline", kind.value)
        self._log_once(("publish_failed", kind), logging.WARNING,
                       "bus %s: a %s could not be sent: %s", self.fleet, kind.value,
                       str(exc) or type(exc).__name__)

    def _resend_offline_commands(self, client) -> None:
        items, self._offline_cmds = self._offline_cmds, []
        now = time.monotonic()
        for item, tq in items:
            if now - tq > self._command_ttl:
                cmd = item[4]
                log.warning("bus %s: fleet command %s (seq %d) expired unsent after %.1f s offline",
                            self.fleet, cmd.command.value, cmd.seq, now - tq)
                continue
            self._start_publish(client, item, tq)

    def _on_message(self, topic: str, payload: Any, retain: bool) -> None:
        t_rx = self._clock()
        cls = self.topics.classify(topic)
        if cls is None:
            self._drop(None, "unknown_topic", topic[:80])
            return
        kind, vehicle = cls
        if retain:
            self._drop(kind, "retained", topic)
            return
        try:
            msg = decode(kind, payload, t_received=t_rx, vehicle=vehicle,
                         on_body_drop=lambda r, d: self._drop(Kind.FRAME, r, d))
        except PayloadError as exc:
            self._drop(kind, exc.reason, exc.detail)
            return
        except Exception as exc:  # noqa: BLE001 - a decoder bug must not stop the bus
            self._drop(kind, "malformed_json", f"{type(exc).__name__}: {exc}")
            return
        if kind is Kind.COMMAND:
            key = (msg.issuer, msg.seq, msg.t)
            if key in self._seen_cmds:
                self._drop(kind, "duplicate", f"seq {msg.seq} from {msg.issuer!r}")
                return
            self._seen_cmds[key] = None
            if len(self._seen_cmds) > 1024:
                self._seen_cmds.popitem(last=False)
        self._last_rx = t_rx
        self._count("received", kind.value)
        self._dispatch(kind, msg)

    # -- subscriptions ------------------------------------------------------------------------------
    def _on_subscribe(self, sub: Subscription) -> None:
        new = []
        with self._filters_lock:
            for k in sub.kinds:
                f = self.topics.filter(k)
                if f not in self._filters:
                    self._filters[f] = QOS[k]
                    new.append((f, QOS[k]))
            up = self._is_connected
        if not new or not up:
            return  # subscribed on (re)connection

        async def _sub() -> None:
            client = self._client
            if client is not None:
                for f, qos in new:
                    await client.subscribe(f, qos=qos)

        fut = asyncio.run_coroutine_threadsafe(_sub(), self._loop)
        if threading.current_thread() is self._thread:
            return  # called from a callback: cannot wait for ourselves
        try:
            fut.result(timeout=5.0)
        except Exception as exc:  # noqa: BLE001 - retried on reconnection
            log.warning("bus %s: subscription not confirmed yet (%s); retried on reconnection",
                        self.fleet, str(exc) or type(exc).__name__)

    # -- closing ------------------------------------------------------------------------------------
    def close(self, timeout: float = 2.0) -> None:
        """Send what is queued, disconnect, stop the thread (at most ``timeout`` s)."""
        if self._closed:
            return
        super().close()
        if self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass
        if threading.current_thread() is not self._thread:  # not from one of our callbacks
            self._thread.join(timeout)
        self._is_connected = False
        self._connected_evt.clear()


def make_bus(url: str | None = None, *, fleet: str = DEFAULT_FLEET, client_id: str | None = None,
             **kwargs: Any) -> Bus:
    """A bus from a URL: None or ``"inproc"`` -> :class:`InProcessBus`, ``mqtt://...`` -> :class:`MqttBus`.

    Extra keyword arguments go to :class:`MqttBus` (and are ignored for the
    in-process bus, so callers can pass MQTT options unconditionally).
    ``ValueError`` (one line) for a bad URL; :class:`BusConnectionError` if the
    broker cannot be reached.
    """
    if url is None or (isinstance(url, str) and url.strip().lower() in ("inproc", "inproc://", "")):
        return InProcessBus(fleet)
    if isinstance(url, str) and url.strip().lower().startswith("mqtt://"):
        return MqttBus(url, client_id, fleet=fleet, **kwargs)
    raise ValueError(f"bad bus URL {url!r}: expected 'inproc' or mqtt://HOST[:PORT]")


__all__ = [
    "ALL_KINDS", "DEFAULT_FLEET", "DEFAULT_URL", "QOS", "SCHEMA_VERSION",
    "Bus", "BusClosed", "BusConnectionError", "BusError", "BusStats", "BusStatus",
    "CommandKind", "CommandTracker", "FleetCommand", "FleetCommander", "FleetHeartbeat", "HeartbeatMonitor",
    "InProcessBus", "Kind", "Message", "MqttBus", "MqttUrl", "PayloadError", "Subscription",
    "Topics", "VehicleState", "check_message", "check_name", "decode", "encode", "encode_frame",
    "kind_of", "make_bus", "message_time", "parse_mqtt_url", "parse_payload",
]
