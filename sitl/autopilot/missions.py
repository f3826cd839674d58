"""The mission protocol (upload, download, current item, progress) and MAVLink FTP refusals."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as _M

from sitl import mission as _mission
from sitl.api import Result, Severity
from sitl.autopilot.identity import COMPID

# MAVLink FTP opcodes and NAK codes (mavlink/mavlink_ftp.h).
_FTP_TERMINATE_SESSION, _FTP_RESET_SESSIONS = 1, 2
_FTP_FILE_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14, 16})  # list, open, remove, ...
_FTP_SESSION_OPS = frozenset({5, 7, 15})                           # read, write, burst
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_ERR_INVALID_SESSION, _FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 4, 7, 10


class Missions:
    """Missions and FTP (a part of :class:`sitl.autopilot.Autopilot`)."""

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
