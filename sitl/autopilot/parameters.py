"""The parameter protocol: PARAM_REQUEST_LIST/READ, PARAM_SET, _HASH_CHECK, the list stream."""

from __future__ import annotations

import math
import struct
import weakref
import zlib

from pymavlink.dialects.v20 import common as _M

from sitl.api import Severity
from sitl.autopilot.receiver import _Link
from sitl.params import MAV_PARAM_TYPE, decode_value, encode_value


class Parameters:
    """The vehicle's parameters over MAVLink (a part of :class:`sitl.autopilot.Autopilot`)."""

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

    def _param(self, name: str, default: float) -> float:
        try:
            return float(self.params[name])
        except Exception:
            return default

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
