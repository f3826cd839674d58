"""Datagrams in, frames out: the per-link parser, receive/poll, dispatch, target checks, errors."""

from __future__ import annotations

import math
import struct
from math import isfinite as _isfinite
from typing import Any

from pymavlink.dialects.v20 import common as _M

from sitl.api import Severity
from sitl.autopilot.fields import _clamp_fields, _i
from sitl.autopilot.identity import COMPID
from sitl.timesync import Timesync

MAX_EVENTS_PER_POLL = 32  # vehicle events turned into STATUSTEXT per poll (rest dropped)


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


class Receiver:
    """Datagrams in, frames out, on every link (a part of :class:`sitl.autopilot.Autopilot`)."""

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

    # ------------------------------------------------------------------ input

    def _target_ok(self, ts: int, tc: int) -> bool:
        return ts == self.sysid and (tc == COMPID or tc == 0)

    def _for_us(self, m) -> bool:
        """A setpoint addressed to this vehicle (or to everyone); else counted ignored."""
        ts, tc = m.target_system, m.target_component
        if (ts == self.sysid or ts == 0) and (tc == COMPID or tc == 0):
            return True
        self.ignored += 1
        return False

    def _to_vehicle(self, give, t: float, value) -> None:
        """Hand the vehicle a setpoint or a vision pose, ``give(t, value)``, counted as an
        input; an error it raises is counted and kept (:meth:`_error`)."""
        try:
            self._inputs += 1
            give(t, value)
        except Exception as exc:
            self._error(exc)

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
