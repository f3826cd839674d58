"""PX4's navigation states as the simulated commander flies them: one table.

Each state has its PX4 main/sub mode (the HEARTBEAT ``custom_mode``, from the one
table of PX4's mode numbers, :mod:`mavform.core.px4modes`; DESCEND shows as AUTO.LAND and
TERMINATION as MANUAL, as PX4 reports them), the name PX4 prints
in a refusal (``commander/Commander.cpp`` ``nav_state_names``), and what it needs
to run, read from PX4 release/1.15 ``commander/ModeUtil/mode_requirements.cpp``
(multicopter rows). The simulator has one position estimate, so PX4's
``local_position``, ``local_position_relaxed`` and ``local_alt`` are one flag here.

The rules built on the table (``sitl.commander.vehicle``):

* arming is checked against the *current* state (``HealthAndArmingChecks::canArm``):
  every requirement, manual control included, and no ``prevent_arming``;
* a mode change is always accepted while disarmed (``UserModeIntention::change``:
  "Always allow mode change while disarmed"), except out of TERMINATION; armed,
  the new state must be able to run (manual control is not checked for that,
  ``failsafe/framework.cpp`` ``modeCanRun``);
* armed in a state that can no longer run, the commander falls back at once
  (``failsafe/failsafe.cpp`` ``checkModeFallback``: to RTL, then down
  ``getSelectedAction``'s chain Hold -> RTL -> Land -> Descend).
"""

from __future__ import annotations

from dataclasses import dataclass

from mavform.core.px4modes import MODES, AutoSub, MainMode  # noqa: F401  (AutoSub, MainMode: re-exported)


@dataclass(frozen=True)
class NavState:
    """One navigation state and its requirements (True = needed)."""

    name: str
    main: int
    sub: int
    label: str                       # PX4's nav_state_names entry
    position: bool = False           # a valid local position (and altitude)
    global_position: bool = False    # a global position: needs the origin
    home: bool = False               # a home position with a global position
    offboard: bool = False           # the offboard signal (COM_OF_LOSS_T)
    mission: bool = False            # a valid mission uploaded
    manual: bool = False             # a pilot's sticks (RC); for arming only
    prevent_arming: bool = False
    #: What the 1 kHz step flies in this state (``sitl.fw.step.CONTROL``): "position"
    #: (the shaper and the LQR), "offboard" (a companion's motors or rates while fresh,
    #: else position setpoints), "land" (descend at MPC_LAND_SPEED where landing began),
    #: "descend" (no position: level, sink on the IMU).
    control: str = "position"


def _state(name: str, mode: str, label: str, **needs) -> NavState:
    """State ``name`` shown on MAVLink as PX4 mode ``mode`` (a key of ``MODES``)."""
    main, sub = MODES[mode]
    return NavState(name, main, sub, label, **needs)


_STATES = (
    _state("POSCTL", "POSCTL", "Position", position=True, manual=True),
    _state("OFFBOARD", "OFFBOARD", "Offboard", offboard=True, control="offboard"),
    _state("LOITER", "HOLD", "Hold", position=True, global_position=True),
    _state("MISSION", "MISSION", "Mission", position=True, global_position=True, mission=True),
    _state("TAKEOFF", "TAKEOFF", "Takeoff", position=True),
    _state("LAND", "LAND", "Land", position=True, prevent_arming=True, control="land"),
    _state("RTL", "RTL", "Return", position=True, global_position=True, home=True,
           prevent_arming=True),
    _state("DESCEND", "LAND", "Descend", prevent_arming=True, control="descend"),
    _state("TERMINATION", "MANUAL", "Termination", prevent_arming=True),
)

#: Navigation state name -> :class:`NavState`.
NAV: dict[str, NavState] = {s.name: s for s in _STATES}

#: (main, sub) a client may ask for -> state name (DESCEND and TERMINATION are the
#: commander's own: a client asking for AUTO.LAND gets LAND).
BY_PX4_MODE: dict[tuple[int, int], str] = {
    (int(s.main), int(s.sub)): s.name for s in _STATES if s.name not in ("DESCEND", "TERMINATION")
}

#: PX4 boots in Hold (``commander/UserModeIntention.hpp``: NAVIGATION_STATE_AUTO_LOITER).
BOOT_STATE = "LOITER"

#: The failsafe chain when a state cannot run (``failsafe/framework.cpp``
#: ``getSelectedAction``: each falls through to the next while it cannot run).
FALLBACK_CHAIN = ("LOITER", "RTL", "LAND", "DESCEND")
