"""The simulated commander's failsafes: one table, as PX4's ``failsafe/failsafe.cpp``
(release/1.15) keeps one.

Each row is a condition the commander checks every cycle (100 Hz), the parameter
that picks its action and PX4's map from that parameter's value to the action,
the delay PX4 puts before a delayed action (Hold first, "for the user to realise":
``failsafe/framework.cpp``, COM_FAIL_ACT_T), and what the vehicle says. The engine
that runs the table is :meth:`sitl.commander.vehicle.Vehicle._failsafe_cycle`; a condition is
a function of the vehicle, below, that returns its cause ('' while it does not hold).

Actions: a navigation state (flown down PX4's fallback chain while it cannot run:
``getSelectedAction``), ``TERMINATE``, ``DISARM``, ``WARN`` (a message only) or
``NONE``. "POSCTL" with no pilot flies as a hold (centred sticks).

To add a failsafe: its condition and its row here, plus a test.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from sitl.api import Severity

#: COM_OBL_RC_ACT (``failsafe.cpp`` ``fromOffboardLossActParam``): 0 Position, 1 Altitude
#: and 2 Manual need a pilot's sticks; with no RC Position flies as a hold and
#: Altitude as Position, Manual as Descend (not matched: PX4 would enter them).
OFFBOARD_LOSS_ACTIONS = {0: "POSCTL", 1: "POSCTL", 2: "DESCEND", 3: "RTL", 4: "LAND",
                         5: "LOITER", 6: "TERMINATE", 7: "DISARM"}
#: GF_ACTION (``navigator/geofence_params.c``): 0 none, 1 warning, 2 Hold, 3 Return,
#: 4 Terminate, 5 Land.
GEOFENCE_ACTIONS = {0: "NONE", 1: "WARN", 2: "LOITER", 3: "RTL", 4: "TERMINATE", 5: "LAND"}
#: COM_LOW_BAT_ACT at the critical level (``failsafe/failsafe.cpp``
#: ``fromBatteryWarningActParam``): 0 warning, 2 Land, 3 Return; 1 (``Return``,
#: deprecated and no longer offered in the parameter's metadata) still returns.
BATTERY_ACTIONS = {0: "WARN", 1: "RTL", 2: "LAND", 3: "RTL"}
#: How a row that names its action says it (geofence).
VERBS = {"LOITER": "holding inside", "RTL": "returning", "LAND": "landing",
         "TERMINATE": "terminating", "DESCEND": "descending", "POSCTL": "holding",
         "DISARM": "disarming"}


@dataclass(frozen=True)
class Failsafe:
    """One row of the failsafe table."""

    name: str                  # the vehicle's ``failsafe`` while it acts ('': not set)
    condition: Callable        # ``(vehicle, pos_ok) -> cause`` ('' while it does not hold)
    #: The parameter that picks the action, PX4's map of its values, and the action for
    #: a value not in the map (or without a parameter).
    param: str | None = None
    actions: dict = field(default_factory=dict)
    default: str = "NONE"
    delay: str | None = None   # parameter: a delayed action holds this long first (s)
    text: str = "Failsafe activated: {cause}"    # said when it triggers
    severity: Severity = Severity.CRITICAL       # of ``text`` (WARN says it as a warning)
    #: Say the action too ("Failsafe: geofence breach, landing"); else a state change
    #: says "Failsafe activated: {cause}, switching to {state}".
    announce: bool = False
    #: None: acts whenever the condition holds (the action clears it); else once per
    #: occurrence, re-armed when clear this long (s; ``inf``: once per flight).
    latch: float | None = None
    #: Judge the position as the failsafes do (invalid only after COM_POS_FS_DELAY).
    delayed_position: bool = True
    skip_while_holding: bool = False   # not checked while a delayed action holds first
    in_air: bool = False               # acts only in the air (says it on the ground too)
    hold_at: Callable | None = None    # ``(vehicle, x) -> point`` a Hold holds (None: here)
    overrides: bool = True             # its name replaces one acting (False: only a new one)

    def action(self, params) -> str:
        """The action the parameters choose now."""
        if self.param is None:
            return self.default
        return self.actions.get(int(params[self.param]), self.default)


# ---------------------------------------------------------- the conditions
# Each: the cause ('' while it does not hold), from the vehicle ``v`` and whether its
# position counts as valid (``pos_ok``).
def offboard_lost(v, pos_ok: bool) -> str:
    if v.armed and v.nav == "OFFBOARD" and v.cannot_run("OFFBOARD", pos_ok=pos_ok):
        return "no offboard signal"
    return ""

def mode_cannot_run(v, pos_ok: bool) -> str:
    # (OFFBOARD: the offboard row decides; DESCEND needs nothing)
    if v.armed and v.nav not in ("DESCEND", "OFFBOARD"):
        return v.cannot_run(v.nav, pos_ok=pos_ok).lower()
    return ""

def position_regained(v, pos_ok: bool) -> str:
    ok = v.armed and v.nav == "DESCEND" and v.failsafe and not v.cannot_run("LAND")
    return "position regained" if ok else ""

def external_control_lost(v, pos_ok: bool) -> str:
    """The companion's motor commands stopped for MFM_EXT_TOUT (this ends its control;
    it is a failsafe in OFFBOARD, armed): the on-board controller restarts from here."""
    if not (v._ext_active and v.t - float(v._c["t_act"]) > v.params["MFM_EXT_TOUT"]):
        return ""
    v._ext_active = False
    if not (v.nav == "OFFBOARD" and v.armed):
        return ""
    x = v._x
    v.ctrl.reset()
    v.shaper.reset(x[0:3], x[6:9], x[3])
    return "External control lost"

def battery_critical(v, pos_ok: bool) -> str:
    rem = v.battery_remaining
    return f"{rem * 100:.0f} %" if v.armed and rem < v.params["BAT_CRIT_THR"] else ""

def battery_low(v, pos_ok: bool) -> str:
    rem = v.battery_remaining
    low = v.armed and v.params["BAT_CRIT_THR"] <= rem < v.params["BAT_LOW_THR"]
    return f"{rem * 100:.0f} %" if low else ""

def fence_breach(v, pos_ok: bool) -> str:
    """A geofence breach on the estimate, flying with a valid position; inactive
    without a global home (``navigator/geofence.cpp``: fences are global)."""
    if not (v.armed and not v.landed and pos_ok and v.origin is not None):
        return ""
    return v.fence_violation(v._x)


def fence_hold(v, pos) -> tuple[float, float, float]:
    """Where a geofence Hold holds: the point nearest to the estimate ``pos`` inside the
    fence (0.1 m in from a box face, and from the GF_MAX_* limits)."""
    x, y, z = float(pos[0]), float(pos[1]), float(pos[2])
    if v.fence is not None:
        c = []
        for i, u in enumerate((x, y, z)):
            lo, hi = v.fence[i]
            m = min(0.1, 0.25 * (hi - lo))
            c.append(min(max(u, lo + m), hi - m))
        x, y, z = c
    hx, hy, hz = v.home
    hor, ver = v.params["GF_MAX_HOR_DIST"], v.params["GF_MAX_VER_DIST"]
    if hor > 0:
        d = math.hypot(x - hx, y - hy)
        lim = max(hor - 0.1, 0.5 * hor)
        if d > lim:
            x, y = hx + (x - hx) * lim / d, hy + (y - hy) * lim / d
    if ver > 0:
        z = max(z, hz - max(ver - 0.1, 0.5 * ver))
    return (x, y, z)


#: The table, in the order the commander checks it.
FAILSAFES = (
    # failsafe.cpp: offboard loss (``offboard_control_signal_lost``), COM_OBL_RC_ACT after
    # COM_FAIL_ACT_T in Hold.
    Failsafe("offboard lost", offboard_lost, "COM_OBL_RC_ACT", OFFBOARD_LOSS_ACTIONS,
             "POSCTL", delay="COM_FAIL_ACT_T", skip_while_holding=True),
    # failsafe.cpp checkModeFallback: the state cannot run (a position lost) -> Return,
    # then the chain, at once.
    Failsafe("mode cannot run", mode_cannot_run, default="RTL", skip_while_holding=True,
             overrides=False),
    # Position back while descending blind: land where it is (framework.cpp: the action
    # is re-evaluated once the condition clears).
    Failsafe("", position_regained, default="LAND", text="Local position regained: landing",
             severity=Severity.INFO, skip_while_holding=True),
    # mavform's companion extension (SET_ACTUATOR_CONTROL_TARGET): no motor command for
    # MFM_EXT_TOUT -> the on-board controller holds.
    Failsafe("offboard lost", external_control_lost, default="LOITER",
             text="Failsafe activated: {cause}, on-board controller holds"),
    # commander battery checks: BAT_CRIT_THR -> COM_LOW_BAT_ACT; BAT_LOW_THR -> a warning.
    Failsafe("battery critical", battery_critical, "COM_LOW_BAT_ACT", BATTERY_ACTIONS, "WARN",
             text="Battery critical ({cause})", latch=float("inf"), delayed_position=False,
             in_air=True),
    Failsafe("", battery_low, default="WARN", text="Battery low ({cause})",
             severity=Severity.WARNING, latch=float("inf"), delayed_position=False),
    # navigator/geofence.cpp: a breach -> GF_ACTION, once per breach (re-armed 1 s inside).
    Failsafe("geofence breach", fence_breach, "GF_ACTION", GEOFENCE_ACTIONS, "NONE",
             text="Geofence: {cause}", announce=True, latch=1.0, delayed_position=False,
             hold_at=fence_hold),
)
