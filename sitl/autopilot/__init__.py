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

Modules
-------
:class:`Autopilot` is composed of one part per protocol, each a mixin class over the
state that ``Autopilot.__init__`` sets up:

* :mod:`~sitl.autopilot.receiver`: the links (:class:`~sitl.autopilot.receiver._Link`),
  ``receive`` and ``poll``, dispatch by message id, target checks, errors, emitting;
* :mod:`~sitl.autopilot.signing`: MAVLink 2 signing and its refusals;
* :mod:`~sitl.autopilot.streams`: the stream tables and profiles, the schedule,
  SET/GET_MESSAGE_INTERVAL, and every telemetry message's builder;
* :mod:`~sitl.autopilot.commands`: COMMAND_LONG/INT, SET_MODE, arming, reposition,
  REQUEST_MESSAGE, duplicate suppression and ACKs;
* :mod:`~sitl.autopilot.parameters`: the parameter protocol;
* :mod:`~sitl.autopilot.missions`: the mission protocol and MAVLink FTP's refusals;
* :mod:`~sitl.autopilot.offboard`: offboard setpoints (position, rates, actuators);
* :mod:`~sitl.autopilot.vision`: external vision and the global origin;
* :mod:`~sitl.autopilot.identity` and :mod:`~sitl.autopilot.fields`: what the vehicle
  says it is, and numbers at the MAVLink boundary (rounding, clamping, input bounds).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from typing import Any

from mavform.core.px4modes import custom_mode
from sitl.api import VehicleAPI, VehicleStatus
from sitl.autopilot.commands import Commands
from sitl.autopilot.identity import FLIGHT_SW_VERSION, PX4_CAPABILITIES
from sitl.autopilot.missions import Missions
from sitl.autopilot.offboard import Offboard
from sitl.autopilot.parameters import Parameters
from sitl.autopilot.receiver import _HANDLER_NAMES, Receiver, _Link, _method_table
from sitl.autopilot.signing import Signing
from sitl.autopilot.streams import (
    _BUILDER_NAMES,
    MINIMAL_RATES,
    NORMAL_RATES,
    ONBOARD_RATES,
    PROFILES,
    Streams,
)
from sitl.autopilot.streams import ATTITUDE as ATTITUDE
from sitl.autopilot.streams import STREAM_GRID as STREAM_GRID
from sitl.autopilot.vision import Vision
from sitl.geo import ned_to_geodetic

# What importers take from ``sitl.autopilot``: these, and ATTITUDE and STREAM_GRID
# (imported above as ``X as X``: re-exported, as before the split, without being in ``*``).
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


class Autopilot(Receiver, Signing, Streams, Commands, Parameters, Missions, Offboard, Vision):
    """PX4-like MAVLink endpoint of one vehicle (functional core, no I/O).

    Its methods come from one part per protocol (see :mod:`sitl.autopilot`). The public
    ones: :meth:`receive`, :meth:`poll`, :meth:`poll_due` (:mod:`~sitl.autopilot.receiver`),
    :meth:`rate`, :meth:`set_rate` (:mod:`~sitl.autopilot.streams`), :meth:`enable_signing`
    (:mod:`~sitl.autopilot.signing`); :attr:`links`, :meth:`peer`, :meth:`stats` (here).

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
