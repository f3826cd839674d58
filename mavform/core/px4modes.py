"""PX4's flight modes on MAVLink: the one table of custom main/sub mode numbers and names.

PX4 puts its mode in the HEARTBEAT's ``custom_mode`` (``union px4_custom_mode`` of
PX4 release/1.15 ``src/modules/commander/px4_custom_mode.h``): the main mode in
bits 16-23, the sub mode in bits 24-31. AUTO has sub modes (Takeoff, Hold = Loiter,
Mission, Return, Land); POSCTL has Orbit; the other main modes have sub mode 0.

The ground station (``mavform.link``) and the simulator (``sitl.commander.modes``,
``sitl.api``, ``sitl.autopilot``) both read this module; it does no I/O and imports
nothing from mavform.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "MODES",
    "NAMES",
    "AutoSub",
    "MainMode",
    "PosctlSub",
    "custom_mode",
    "mode_name",
    "split_custom_mode",
]


class MainMode(IntEnum):
    """PX4 main modes (``PX4_CUSTOM_MAIN_MODE_*``)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSub(IntEnum):
    """PX4 AUTO sub modes (``PX4_CUSTOM_SUB_MODE_AUTO_*``)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class PosctlSub(IntEnum):
    """PX4 POSCTL sub modes (``PX4_CUSTOM_SUB_MODE_POSCTL_*``)."""

    POSCTL = 0
    ORBIT = 1


_M, _A, _P = MainMode, AutoSub, PosctlSub

#: The modes by the names mavform uses (QGroundControl's, upper case): name ->
#: (main, sub), plain ints. "HOLD" and "LOITER" are one mode (AUTO.LOITER, PX4's "Hold").
MODES: dict[str, tuple[int, int]] = {name: (int(m), int(s)) for name, (m, s) in (
    ("MANUAL", (_M.MANUAL, 0)),
    ("ALTCTL", (_M.ALTCTL, 0)),
    ("POSCTL", (_M.POSCTL, _P.POSCTL)),
    ("ORBIT", (_M.POSCTL, _P.ORBIT)),
    ("OFFBOARD", (_M.OFFBOARD, 0)),
    ("STABILIZED", (_M.STABILIZED, 0)),
    ("ACRO", (_M.ACRO, 0)),
    ("READY", (_M.AUTO, _A.READY)),
    ("TAKEOFF", (_M.AUTO, _A.TAKEOFF)),
    ("HOLD", (_M.AUTO, _A.LOITER)),
    ("LOITER", (_M.AUTO, _A.LOITER)),
    ("MISSION", (_M.AUTO, _A.MISSION)),
    ("RTL", (_M.AUTO, _A.RTL)),
    ("LAND", (_M.AUTO, _A.LAND)),
)}

#: (main, sub) -> name; AUTO.LOITER reads "HOLD".
NAMES: dict[tuple[int, int], str] = {ms: n for n, ms in MODES.items() if n != "LOITER"}


def custom_mode(main: int, sub: int = 0) -> int:
    """The HEARTBEAT / SET_MODE ``custom_mode`` of PX4 mode (``main``, ``sub``)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def split_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 ``custom_mode``, as sent (no normalisation)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(custom_mode: int) -> str:
    """The name of a PX4 HEARTBEAT ``custom_mode``, e.g. "OFFBOARD" or "HOLD".

    A sub mode means something only under AUTO and POSCTL (PX4 leaves it 0 in the
    others); an unknown mode reads ``"MODE(main,sub)"``.
    """
    main, sub = split_custom_mode(custom_mode)
    if main not in (MainMode.AUTO, MainMode.POSCTL):
        sub = 0
    return NAMES.get((main, sub), f"MODE({main},{sub})")
