"""COMMAND_LONG/INT and SET_MODE: arming, modes, reposition, REQUEST_MESSAGE, dedupe, ACKs."""

from __future__ import annotations

import struct
from math import isfinite as _isfinite

from pymavlink.dialects.v20 import common as _M

from mavform.core import rotations
from mavform.core.px4modes import split_custom_mode
from sitl.api import NAN, AutoSub, MainMode, Result, Severity
from sitl.autopilot.fields import _INT32_MAX, MAX_POSITION, MAX_YAW, _i
from sitl.autopilot.identity import (
    _F_AUTO,
    _F_CUSTOM,
    _F_GUIDED,
    _F_MANUAL,
    _F_STABILIZE,
    COMPID,
)
from sitl.autopilot.receiver import _Link
from sitl.autopilot.streams import AUTOPILOT_VERSION, HOME_POSITION
from sitl.geo import geodetic_to_ne as _geodetic_to_ne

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

_F32_BEFORE_INT32_MAX = 2147483520.0  # nextafterf((float)INT32_MAX, 0)
_F32_AFTER_INT32_MAX = 2147483904.0  # nextafterf((float)INT32_MAX, inf)


class Commands:
    """Commands to the vehicle and to the MAVLink module (a part of
    :class:`sitl.autopilot.Autopilot`)."""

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

    def _ack(self, L: _Link, cmd: int, result: int, src: int, comp: int) -> None:
        self._emit(L, _M.MAVLink_command_ack_message(cmd, int(result), 0, 0, src, comp))
