"""One simulated vehicle: the commander over the firmware step's rows.

The firmware side of :class:`sitl.api.VehicleAPI`: everything a PX4 quadrotor does
between its MAVLink link and its motors, never looking at a wall clock. The 1 kHz
step is :mod:`sitl.fw` (:attr:`Vehicle.quad`, ``imu``, ``est``, ``shaper``, ``ctrl``
are views of this vehicle's row); the commander here is Python, at 100 Hz after
every 10th tick: arming checks, PX4's navigation states (:mod:`sitl.commander.modes`),
the land detector, auto-disarm, the navigator's tasks (takeoff, Return, missions,
landing) and the failsafe table (:mod:`sitl.commander.failsafes`). The controllers
fly on the estimate (of the on-board position sensor, PX4 SITL's GPS at MOCAP
quality, or with ``vision="external"`` of the vision messages only), never on the
true state; a companion's direct motor commands (SET_ACTUATOR_CONTROL_TARGET, a
documented non-PX4 extension) fall back to the on-board controller when they stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mavform.core import jit
from mavform.core.model import QuadParams
from mavform.flight.control import GainSet, IntegralConfig, LQRController, Reference, design_gains
from mavform.flight.shaping import ReferenceShaper, ShapingLimits
from sitl import fw
from sitl.api import (
    PX4_SITL_ORIGIN,
    ActuatorSetpoint,
    LandedState,
    PositionSetpoint,
    RateSetpoint,
    Result,
    Severity,
    VehicleStatus,
    VisionMeasurement,
)
from sitl.commander.failsafes import FAILSAFES, VERBS
from sitl.commander.modes import BOOT_STATE, BY_PX4_MODE, FALLBACK_CHAIN, NAV
from sitl.disturbances import Effects
from sitl.dynamics import Quad
from sitl.estimator import Estimator
from sitl.fw import step as fstep
from sitl.fw.state import Fleet
from sitl.geo import geodetic_to_ne
from sitl.params import EXTERNAL_VISION_PARAMS, ParamStore
from sitl.sensors import Imu, PositionSensor, box3

COMMANDER_EVERY = fstep.COMMANDER_EVERY   # the commander runs after every 10th tick (100 Hz)
BATTERY_CELLS = 4
IDLE_CURRENT, HOVER_CURRENT = 0.4, 10.4      # A


def _pack_volts(soc: float, current: float) -> float:
    """The pack's voltage at charge ``soc`` (0..1) and ``current`` (A): a linear cell
    curve 3.5..4.2 V and 4 mOhm of internal resistance per cell."""
    return BATTERY_CELLS * max(3.5 + 0.7 * soc - 0.004 * current, 3.0)


@dataclass
class VehicleConfig:
    """How to build one simulated vehicle."""

    sysid: int = 1                   # MAVLink system id (MAV_SYS_ID), 1..250
    start: tuple = (0.0, 0.0, 0.0)   # NED (m); z = 0 is on the floor
    yaw: float = 0.0                 # start heading (rad)
    #: What the controller believes (mass for the thrust trim, mixer), and the real
    #: airframe (default the model: a heavier one shows the paper's z offset).
    model: QuadParams = field(default_factory=QuadParams)
    true_params: QuadParams | None = None
    #: "internal": the vehicle's own position sensor (no ground station needed);
    #: "external": only the VISION_POSITION_ESTIMATE / ODOMETRY it receives.
    vision: str = "internal"
    gains: GainSet | None = None     # plain and integral gains; default from ``model``
    gains_integral: GainSet | None = None
    params: dict = field(default_factory=dict)   # PX4 parameter overrides
    motor_tau: float = 0.02          # motor time constant (s)
    #: The real world's disturbances of this airframe (drag, wind and turbulence, ground
    #: effect, motor scatter and noise, battery sag, centre-of-mass offset;
    #: :class:`sitl.disturbances.Effects`, drawn by a profile); None: the ideal world.
    effects: Effects | None = None
    battery_mah: float = 2200.0      # the pack (BAT1_CAPACITY is what PX4 is told)
    sensor_rate_hz: float = 50.0     # the on-board position sensor ("internal")
    sensor_latency: float = 0.010
    imu: dict = field(default_factory=dict)      # keywords for :class:`sitl.sensors.Imu`
    #: A box fence, local NED (m), as one uploaded to PX4, checked with GF_MAX_HOR_DIST /
    #: GF_MAX_VER_DIST (around home); a breach triggers GF_ACTION.
    geofence: tuple | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.battery_mah, (int, float)) and math.isfinite(self.battery_mah)
                and self.battery_mah > 0):
            raise ValueError(f"battery_mah must be a number > 0, got {self.battery_mah!r}")
        if not (1 <= int(self.sysid) <= 250):
            raise ValueError(f"sysid must be in 1..250, got {self.sysid!r}")
        if self.vision not in ("internal", "external"):
            raise ValueError(f"vision must be 'internal' or 'external', got {self.vision!r}")
        if len(self.start) != 3 or not all(math.isfinite(v) for v in self.start):
            raise ValueError(f"start must be 3 finite numbers, got {self.start!r}")
        if self.start[2] > 0:
            raise ValueError(f"start must not be below the floor (z = {self.start[2]} > 0)")
        if self.geofence is not None:
            self.geofence = box3("geofence", self.geofence)


class Vehicle:
    """A simulated PX4-like quadrotor; implements :class:`sitl.api.VehicleAPI`."""

    def __init__(self, cfg: VehicleConfig, rng: np.random.Generator | None = None,
                 dt: float = 0.001, fleet: Fleet | None = None, row: int = 0):
        fw.load()
        self.cfg = cfg
        self.sysid = int(cfg.sysid)
        self.dt = float(dt)
        self.rng = rng if rng is not None else np.random.default_rng(self.sysid)
        #: The fleet arrays this vehicle's state lives in, and its row.
        self.fleet = fleet if fleet is not None else Fleet(1)
        self.row = i = int(row)
        self._rows = np.array([i], dtype=np.int64)
        f = self.fleet
        f.rngs[i] = self.rng
        self._c = f.cmd[i]                       # the commander <-> step record (a view)
        self._cells = {name: jit.cell(f.cmd, name, i) for name in self._CELLS}
        airframe = EXTERNAL_VISION_PARAMS if cfg.vision == "external" else {}
        self.params = ParamStore({"MAV_SYS_ID": self.sysid, **airframe, **cfg.params})
        self.model = cfg.model
        self.quad = Quad(cfg.true_params or cfg.model, motor_tau=cfg.motor_tau,
                         position=cfg.start, yaw=cfg.yaw, array=f.af, row=i)
        self.effects = cfg.effects or Effects()
        self.effects.apply(f, i, self.dt)
        self._thrust = jit.cell(f.af, "thrust", i)       # the rotors' total thrust (N)
        self.imu = Imu(self.rng, **{"hover_sigma": self.quad.params.hover_sigma, **cfg.imu},
                       array=f.imu, row=i, noise=f.noise)
        self.est = Estimator(noaid_timeout=self.params["EKF2_NOAID_TOUT"] * 1e-6,
                             array=f.est, row=i)
        self.est.reset(cfg.start, cfg.yaw)
        f.sensor[i] = np.zeros((), f.sensor.dtype)
        self.sensor = PositionSensor(self.rng, rate_hz=cfg.sensor_rate_hz,
                                     latency=cfg.sensor_latency, array=f.sensor, row=i,
                                     imu=self.imu) if cfg.vision == "internal" else None
        self._gains = cfg.gains or design_gains(self.model)
        self._gains_i = cfg.gains_integral or design_gains(self.model, integral=True)
        self.ctrl = LQRController(self._gains, params=self.model, dt=self.dt,
                                  dither=bool(self.params["MFM_DITHER"]), array=f.ctrl, row=i)
        self._configure_ctrl()
        self.shaper = ReferenceShaper(ShapingLimits.from_params(self.params), array=f.shaper,
                                      row=i)
        self.shaper.reset(cfg.start, yaw=cfg.yaw)
        c = self._c
        f.cmd[i] = np.zeros((), f.cmd.dtype)
        c["dt"] = self.dt
        c["t_act"] = c["t_rates"] = c["t_pos"] = -1e9
        c["ref_pos"] = cfg.start
        c["ref_yaw"] = cfg.yaw
        c["home_z"] = cfg.start[2]
        self._limits_to_step()
        self.params.on_change(self._param_changed)

        # Commander state.
        self.nav = BOOT_STATE
        self.failsafe: str | None = None
        self._fs_action_t: float | None = None   # a failsafe's action after COM_FAIL_ACT_T
        self._fs_action = self._fs_cause = ""
        self._fs_seen: dict[str, tuple[bool, float]] = {}   # latched rows: (active, since)
        self._x = None                           # the estimate of this commander cycle
        self._takeoff_alt: float | None = None
        self._takeoff_target = None
        # The mission (sitl.mission.MissionItem list), where the navigator is in it, when
        # the current item was reached and the point the shaper holds.
        self.mission: list = []
        self.mission_current, self._mission_reached = 0, -1
        self._mission_item_t: float | None = None
        self._mission_target = None
        self._mission_climb = False
        self.landed, self.crashed = True, False
        self._land_t0: float | None = None
        self._landed_since = self._armed_t = 0.0
        self._took_off = self._home_set = False
        self.home = self._hold_target = tuple(cfg.start)
        # The geodetic origin of the local frame (lat, lon deg, alt m AMSL). PX4 SITL's
        # GPS gives one at boot; a vehicle on external vision alone has none until a
        # client sends SET_GPS_GLOBAL_ORIGIN (ekf2: no global position before that).
        self.origin = PX4_SITL_ORIGIN if cfg.vision == "internal" else None
        self._events: list[tuple[int, str]] = []
        self._rtl_phase = 0
        self._pos_lost_t: float | None = None
        self._sp_pos: PositionSetpoint | None = None     # the offboard position setpoint
        self._sp_t = -1e9                                # the last offboard proof of life
        self._bat_used_mah = self._bat_current = 0.0
        self.battery_capacity = float(cfg.battery_mah)
        self.fence = cfg.geofence

    # ----------------------------------------------- the step's record (views)
    _CELLS = ("t", "tick", "armed", "crashed", "landed", "ext_active", "t_act", "t_pos",
              "t_rates", "flown")

    def _flag(name):                                          # noqa: N805
        def get(self):
            return self._cells[name][0] != 0

        def put(self, value):
            self._cells[name][0] = 1 if value else 0
        return property(get, put)

    armed = _flag("armed")
    crashed = _flag("crashed")
    landed = _flag("landed")
    _ext_active = _flag("ext_active")
    del _flag

    @property
    def t(self) -> float:
        """The vehicle's clock (s)."""
        return self._cells["t"][0]

    @property
    def _tick(self) -> int:
        return self._cells["tick"][0]

    @property
    def nav(self) -> str:
        """The navigation state (a :data:`sitl.commander.modes.NAV` name)."""
        return self._nav

    @nav.setter
    def nav(self, name: str) -> None:
        self._nav = name
        self._c["ctrl"] = fstep.CONTROL[NAV[name].control]

    @property
    def mu(self) -> list[int]:
        """The motor commands of the last tick (0..200)."""
        return self._c["mu"].tolist()

    @mu.setter
    def mu(self, value) -> None:
        self._c["mu"] = value

    @property
    def control_mode(self) -> str:
        """What the last tick flew: "idle", "position", "rates" or "actuators"."""
        return fstep.FLOWN[self._cells["flown"][0]]

    @property
    def ref(self) -> Reference:
        """The reference the controller flew last."""
        c = self._c
        return Reference(c["ref_pos"].tolist(), c["ref_vel"].tolist(), c["ref_acc"].tolist(),
                         float(c["ref_yaw"]), float(c["ref_yaw_rate"]), c["ref_jerk"].tolist())

    def _configure_ctrl(self) -> None:
        if self.params["MFM_CTRL_INT"]:
            self.ctrl.configure(self._gains_i, IntegralConfig(
                gate_threshold=self.params["MFM_INT_GATE"]))
        else:
            self.ctrl.configure(self._gains)

    def _limits_to_step(self) -> None:
        p, c = self.params, self._c
        c["land_speed"] = p["MPC_LAND_SPEED"]
        c["vel_dn_max"] = p["MPC_Z_VEL_MAX_DN"]
        c["ext_tout"] = p["MFM_EXT_TOUT"]
        c["of_loss_t"] = p["COM_OF_LOSS_T"]

    # ------------------------------------------------------------------ helpers
    def _say(self, severity: Severity, text: str) -> None:
        self._events.append((int(severity), text))

    def _param_changed(self, name: str, value: float) -> None:
        if name.startswith("MPC_"):
            self.shaper.limits = ShapingLimits.from_params(self.params)
        elif name in ("MFM_CTRL_INT", "MFM_INT_GATE"):
            self._configure_ctrl()
            self.ctrl.reset()
        elif name == "EKF2_NOAID_TOUT":
            self.est.noaid_timeout = float(value) * 1e-6
        self._limits_to_step()

    @property
    def est_state(self) -> list[float]:
        return self.est.state12()

    def _after_tick(self) -> None:
        """The commander's period: after every 10th tick."""
        self._commander()
        self._battery(self.dt * COMMANDER_EVERY)

    def _pos_valid(self) -> bool:
        return self.est.pos_valid(self.t)

    def _hold(self, target, yaw: float) -> None:
        """Hold ``target`` (NED m) at heading ``yaw`` (rad)."""
        self._hold_target = tuple(target)
        self.shaper.hold(self.t, self._hold_target, yaw)

    def _set_nav(self, nav: str, why: str | None = None) -> None:
        if nav == self.nav:
            return
        self.nav = nav
        x = self.est_state
        if self.control_mode in ("actuators", "rates"):
            # The shaper stood still while a companion flew rates/motors: restart the
            # reference from the vehicle, as PX4's position controller does.
            self.shaper.reset(x[0:3], x[6:9], x[3])
            self.ctrl.reset()
            self._c["flown"] = fstep.F_POSITION
        if nav in ("LOITER", "POSCTL"):
            self._hold(x[0:3], x[3])
        elif nav == "LAND":
            self._c["land_xy"] = (x[0], x[1])
        elif nav == "RTL":
            self._rtl_phase = 0
        if why:
            self._say(Severity.INFO, why)

    # ------------------------------------------------------------ VehicleAPI
    def local_position(self) -> tuple[bool, list[float], list[float]]:
        """``(pos_valid, pos, vel)`` of :meth:`status`, without building the rest."""
        e = self.est
        return e.pos_valid(self.t), list(e.pos), list(e.vel)

    def status(self) -> VehicleStatus:
        x = self.est_state
        ns = NAV[self.nav]
        ls = (LandedState.ON_GROUND if self.crashed or self.landed else
              LandedState.LANDING if self.nav in ("LAND", "DESCEND") else
              LandedState.TAKEOFF if self.nav == "TAKEOFF" else LandedState.IN_AIR)
        sp = self._sp_pos if self.nav == "OFFBOARD" and self._sp_pos is not None else None
        r = self.ref
        target = sp or PositionSetpoint(pos=r.pos, vel=r.vel, acc=r.acc, yaw=r.yaw,
                                        yaw_rate=r.yaw_rate)
        return VehicleStatus(
            t=self.t, armed=self.armed, main_mode=int(ns.main), sub_mode=int(ns.sub),
            system_status=5 if (self.failsafe or self.crashed) else (4 if self.armed else 3),
            landed_state=int(ls), failsafe=self.failsafe is not None,
            pos=(x[0], x[1], x[2]), vel=(x[6], x[7], x[8]), quat=tuple(self.est.quat),
            euler=(x[3], x[4], x[5]), rates=(x[9], x[10], x[11]),
            pos_valid=self._pos_valid(), att_valid=self.est.att_valid,
            gyro=self.imu.gyro, accel=self.imu.accel,
            battery_voltage=self.battery_voltage, battery_current=self._bat_current,
            battery_remaining=self.battery_remaining, battery_consumed_mah=self._bat_used_mah,
            target=target, home=self.home, origin=self.origin, gps=self.sensor is not None,
            motors=tuple(self.mu),
            sensors_healthy=not self.crashed, crashed=self.crashed,
        )

    def arm(self, t: float, force: bool = False) -> tuple[Result, str]:
        if self.armed:
            return Result.ACCEPTED, ""
        # commander/Commander.cpp arm(): external arm commands are checked even when
        # forced; a refusal is TEMPORARILY_REJECTED with this one line (the reason
        # itself is a PX4 event, which we add as a second line).
        reason = self.arming_check()
        if reason:
            return Result.TEMPORARILY_REJECTED, (
                "Arming denied: Resolve system health failures first\n" + reason)
        x = self.est_state
        self.armed = self.landed = self._home_set = True
        self._took_off = False
        self._armed_t = self._landed_since = self.t
        self.home = (x[0], x[1], x[2])
        self._c["home_z"] = x[2]
        self.ctrl.reset()
        self.shaper.reset(x[0:3], yaw=x[3])
        if self.nav in ("LOITER", "POSCTL"):
            self._hold(x[0:3], x[3])
        elif self.nav == "TAKEOFF":
            self._start_takeoff(self._takeoff_alt)
        self._say(Severity.INFO, "Armed by external command")
        return Result.ACCEPTED, ""

    def cannot_run(self, nav: str, arming: bool = False, pos_ok: bool | None = None) -> str:
        """Why navigation state ``nav`` cannot run now ('' when it can), in PX4's words
        (``commander/HealthAndArmingChecks/checks/modeCheck.cpp``). With ``arming``,
        also what stops arming in it: manual control and ``prevent_arming``.
        ``pos_ok`` overrides the position check (the failsafes' delayed view)."""
        req = NAV[nav]
        if arming and req.prevent_arming:
            return "Mode not suitable for arming"
        if not self.est.att_valid:
            return "No valid attitude estimate"
        if pos_ok is None:
            pos_ok = self._pos_valid()
        if req.position and not pos_ok:
            return "No valid local position estimate"
        if req.global_position and not (pos_ok and self.origin is not None):
            return "No valid global position estimate"
        if req.home and not (self._home_set and self.origin is not None):
            return "Home position not set"
        if req.offboard and not self._offboard_alive(pos_ok):
            return "No offboard signal"
        if req.mission and not self.mission:
            return "No valid mission"
        if arming and req.manual:
            return "No manual control input"
        return ""

    def arming_check(self) -> str:
        """Why arming would be refused now in the current mode ('' when armable): the
        PREARM_CHECK bit of SYS_STATUS is this being empty."""
        if self.crashed:
            return "Vehicle crashed"
        if self.battery_remaining < self.params["BAT_CRIT_THR"]:
            return "Battery critically low"
        return self.cannot_run(self.nav, arming=True)

    def disarm(self, t: float, force: bool = False) -> tuple[Result, str]:
        if not self.armed:
            return Result.ACCEPTED, ""
        if not self.landed and not force:
            return Result.TEMPORARILY_REJECTED, "Disarming denied: not landed"
        self._disarm("Disarmed by external command" if not force else "Disarmed (forced)")
        return Result.ACCEPTED, ""

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.mu = [0, 0, 0, 0]
        self.failsafe = self._fs_action_t = None
        self._say(Severity.INFO, why)

    def _switch(self, nav: str) -> tuple[Result, str] | None:
        """A client's mode change (``UserModeIntention::change``): always while disarmed
        (not out of TERMINATION); armed, only into a state that can run now. None when
        accepted, else the refusal."""
        if self.crashed:
            return Result.TEMPORARILY_REJECTED, "Mode change denied: vehicle crashed"
        if self.nav == "TERMINATION" and nav != "TERMINATION":
            return Result.TEMPORARILY_REJECTED, "Mode change denied: flight terminated"
        if self.armed and self.cannot_run(nav):
            return Result.TEMPORARILY_REJECTED, (
                f"Switching to {NAV[nav].label} is currently not available")
        self.failsafe = self._fs_action_t = None
        return None

    def takeoff(self, t: float, altitude: float | None = None) -> tuple[Result, str]:
        """MAV_CMD_NAV_TAKEOFF: into AUTO.TAKEOFF; climbs MIS_TAKEOFF_ALT (or
        ``altitude``, m above home) once armed."""
        if r := self._switch("TAKEOFF"):
            return r
        self._takeoff_alt = altitude
        self.nav = "TAKEOFF"
        if self.armed:
            self._start_takeoff(altitude)
        return Result.ACCEPTED, ""

    def _start_takeoff(self, altitude: float | None) -> None:
        alt = self.params["MIS_TAKEOFF_ALT"] if altitude is None or not math.isfinite(altitude) \
            else float(altitude)
        x = self.est_state
        base = self.home[2] if self._home_set else x[2]
        # navigator/takeoff.cpp: never descends to the takeoff altitude.
        self._takeoff_target = (x[0], x[1], min(base - alt, x[2]))
        self.shaper.hold(self.t, self._takeoff_target, x[3])

    def set_origin(self, t: float, lat: float, lon: float, alt: float) -> tuple[Result, str]:
        """SET_GPS_GLOBAL_ORIGIN: the geodetic position of the local frame's origin; from
        then on the vehicle has a global position (Hold, Return and the geofence can
        run). EKF2 takes it whatever its sources (``Ekf::setEkfGlobalOrigin``); a vehicle
        with its own GPS (``vision="internal"``) keeps the GPS's, as EKF2 resets it."""
        if self.sensor is not None:
            return Result.DENIED, "Global origin ignored: the GPS sets it"
        vals = (float(lat), float(lon), float(alt))
        if not (all(math.isfinite(v) for v in vals) and -90.0 <= vals[0] <= 90.0
                and -180.0 <= vals[1] <= 180.0 and -12000.0 <= vals[2] <= 100000.0):
            return Result.DENIED, "Global origin ignored: invalid latitude/longitude/altitude"
        first = self.origin is None
        self.origin = vals
        if first:
            self._say(Severity.INFO, f"Global origin set: {vals[0]:.6f} {vals[1]:.6f} "
                                     f"{vals[2]:.1f} m")
        return Result.ACCEPTED, ""

    def reposition(self, t: float, pos, yaw: float) -> tuple[Result, str]:
        """DO_REPOSITION: into Hold (if it can run), then, armed and in the air, fly to
        ``pos`` (NED m) and hold there (``navigator/navigator_main.cpp``); a point
        beyond the geofence is not flown ("Reposition is outside geofence")."""
        if r := self._switch("LOITER"):
            return r
        self._set_nav("LOITER")
        if pos is None or not self.armed or self.landed:
            return Result.ACCEPTED, ""
        if self.origin is not None and self.fence_violation(pos):
            self._say(Severity.CRITICAL, "Reposition is outside geofence")
            return Result.ACCEPTED, ""
        self._hold(pos, yaw if math.isfinite(yaw) else self.est_state[3])
        return Result.ACCEPTED, ""

    # -------------------------------------------------------------- mission
    def set_mission(self, t: float, items: list) -> tuple[Result, str]:
        """A new mission (MISSION_COUNT ... MISSION_ACK); refused while flying it."""
        if self.nav == "MISSION" and self.armed:
            return Result.TEMPORARILY_REJECTED, "Mission upload refused: mission running"
        self.mission = list(items)
        self.mission_current, self._mission_reached = 0, -1
        self._mission_item_t = self._mission_target = None
        return Result.ACCEPTED, ""

    def set_mission_current(self, t: float, seq: int) -> tuple[Result, str]:
        if not 0 <= seq < len(self.mission):
            return Result.DENIED, ""
        self.mission_current, self._mission_item_t = seq, None
        self._mission_target = None
        return Result.ACCEPTED, ""

    @property
    def mission_progress(self) -> tuple[int, int, int]:
        """(current item, last item reached, item count) for MISSION_CURRENT and
        MISSION_ITEM_REACHED."""
        return (self.mission_current, self._mission_reached, len(self.mission))

    def _mission_point(self, it):
        """Where a mission item is, local NED (m); None for an item without a place."""
        if it.frame in (0, 3, 5, 6):
            if self.origin is None:
                return None
            n, e = geodetic_to_ne(self.origin, it.x, it.y)
            d = self.home[2] - it.z if it.frame in (3, 6) else self.origin[2] - it.z
            return (n, e, d)
        return (it.x, it.y, it.z)

    def _fly_mission(self, t: float, x) -> None:
        """The navigator in AUTO.MISSION (``navigator/mission.cpp``): each position item
        in turn, reached within its acceptance radius (param2, else NAV_ACC_RAD) and
        held param1 s; NAV_TAKEOFF climbs, NAV_LAND and NAV_RETURN_TO_LAUNCH hand over
        to Land / Return; after the last item the vehicle holds there."""
        from sitl.mission import NAV_COMMANDS, NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_TAKEOFF

        while self.mission_current < len(self.mission):
            it = self.mission[self.mission_current]
            if it.command not in NAV_COMMANDS:             # DO_ items: nothing to do here
                self._mission_done_item(t)
                continue
            if it.command == NAV_RETURN_TO_LAUNCH:
                self._mission_done_item(t)
                self._set_nav("RTL", "Mission: returning")
                return
            p = self._mission_point(it)
            if p is None:
                self._mission_done_item(t)
                continue
            if it.command == NAV_TAKEOFF or (self.landed and it.command != NAV_LAND):
                # From the ground PX4 climbs first (navigator/mission.cpp: a takeoff to
                # the item's altitude where the vehicle stands).
                self._mission_climb = True
            if self._mission_climb:
                if abs(x[2] - p[2]) > 0.1 or self.landed:
                    if self._mission_target is None or self.landed:
                        self._mission_target = (x[0], x[1], p[2])
                        self.shaper.hold(t, self._mission_target, x[3])
                    return
                self._mission_climb = False
                if it.command == NAV_TAKEOFF:
                    self._mission_done_item(t)
                    continue
            if it.command == NAV_LAND:
                if math.hypot(x[0] - p[0], x[1] - p[1]) < 0.2:
                    self._mission_done_item(t)
                    self._set_nav("LAND", "Mission: landing")
                    return
                p = (p[0], p[1], x[2])
            if self._mission_target != p:
                self._mission_target = p
                yaw = math.radians(it.param4) if math.isfinite(it.param4) else x[3]
                self.shaper.hold(t, p, yaw)
            rad = it.param2 if it.param2 > 0 else self.params["NAV_ACC_RAD"]
            if math.dist(p, x[0:3]) > max(rad, 0.05):
                return
            if self._mission_item_t is None:
                self._mission_item_t = t
            if t - self._mission_item_t < max(it.param1, 0.0) and it.command != NAV_TAKEOFF:
                return
            self._mission_done_item(t)
            if self.mission_current >= len(self.mission):
                self._hold_target = p
                return

    def _mission_done_item(self, t: float) -> None:
        self._mission_reached = self.mission_current
        self.mission_current = min(self.mission_current + 1, len(self.mission))
        self._mission_item_t = None

    def land(self, t: float) -> tuple[Result, str]:
        """MAV_CMD_NAV_LAND: into AUTO.LAND, which needs a local position when armed."""
        if r := self._switch("LAND"):
            return r
        self._set_nav("LAND")
        return Result.ACCEPTED, ""

    def set_mode(self, t: float, main: int, sub: int) -> tuple[Result, str]:
        nav = BY_PX4_MODE.get((int(main), int(sub)))
        if nav is None:
            return Result.TEMPORARILY_REJECTED, (
                f"Mode denied: main {main} sub {sub} is not simulated (no pilot on this vehicle)")
        if nav == "LAND":
            return self.land(t)
        if nav == "TAKEOFF":
            return self.takeoff(t, None)
        if r := self._switch(nav):
            return r
        if nav == "OFFBOARD":
            if self.nav != "OFFBOARD":
                x = self.est_state
                self.shaper.reset(x[0:3], x[6:9], x[3])
                self.nav = "OFFBOARD"
            self._apply_offboard_setpoint()
            return Result.ACCEPTED, ""
        self._set_nav(nav)
        return Result.ACCEPTED, ""

    def offboard_position(self, t: float, sp: PositionSetpoint) -> None:
        self._sp_pos = sp
        self._c["t_pos"] = self._sp_t = self.t
        if self.nav == "OFFBOARD":
            self._apply_offboard_setpoint()

    def offboard_rates(self, t: float, sp: RateSetpoint) -> None:
        c = self._c
        c["rates"], c["thrust"] = sp.rates, sp.thrust
        c["has_rates"], c["t_rates"] = 1, self.t
        self._sp_t = self.t

    def offboard_actuators(self, t: float, sp: ActuatorSetpoint) -> None:
        if not self.params["MFM_EXT_CTRL"]:
            return
        c = self._c
        c["act"] = sp.motors
        c["has_act"], c["t_act"] = 1, self.t
        self._sp_t = self.t

    def vision(self, t: float, meas: VisionMeasurement) -> None:
        if self.params["EKF2_EV_CTRL"] != 0:
            self.est.fuse(self.t, meas)

    def pop_events(self) -> list[tuple[int, str]]:
        ev, self._events = self._events, []
        return ev

    # ------------------------------------------------------------- offboard
    def _offboard_alive(self, pos_ok: bool | None = None) -> bool:
        """The offboard signal (``commander/HealthAndArmingChecks/checks/offboardCheck.cpp``):
        a setpoint within COM_OF_LOSS_T, and a valid local position for position
        setpoints (rates and motors need only the attitude)."""
        if self.t - self._sp_t > self.params["COM_OF_LOSS_T"]:
            return False
        c = self._cells
        pos_sp = c["t_pos"][0] >= max(c["t_rates"][0], c["t_act"][0])
        return not pos_sp or (self._pos_valid() if pos_ok is None else pos_ok)

    def _apply_offboard_setpoint(self) -> None:
        sp = self._sp_pos
        if sp is not None:
            self.shaper.set_target(self.t, sp.pos, sp.vel, sp.acc, sp.yaw, sp.yaw_rate)

    # -------------------------------------------------------------- battery
    @property
    def battery_remaining(self) -> float:
        return max(0.0, 1.0 - self._bat_used_mah / self.battery_capacity)

    @property
    def battery_voltage(self) -> float:
        return _pack_volts(self.battery_remaining, self._bat_current)

    def set_battery(self, remaining: float) -> None:
        """Set the remaining charge (fraction 0..1) at once: a fault hook (a cell failing,
        a battery that was not charged) for the low-battery failsafes."""
        r = min(max(float(remaining), 0.0), 1.0)
        self._bat_used_mah = (1.0 - r) * self.battery_capacity

    def _battery(self, dt: float) -> None:
        # The current ~ thrust^1.5 (momentum theory): 10 A at hover, 0.4 A disarmed.
        ratio = max(self._thrust[0] / self.model.hover_thrust, 0.0)
        self._bat_current = (IDLE_CURRENT + (HOVER_CURRENT - IDLE_CURRENT) * ratio**1.5
                             if self.armed else IDLE_CURRENT)
        self._bat_used_mah += self._bat_current * dt / 3.6
        if self.effects.battery_sag:
            # A fixed command spins the motors in proportion to the pack's voltage; the
            # motor map (alpha, beta) holds at a full pack in hover.
            self.quad.volt_scale = self.battery_voltage / _pack_volts(1.0, HOVER_CURRENT)

    # ------------------------------------------------------------ commander
    def _commander(self) -> None:
        t = self.t
        p = self.params
        x = self.est_state
        pos_ok = self._pos_valid()
        # Position checks failing in the air: the failsafes act once they have failed
        # for COM_POS_FS_DELAY s (commander_params.c; integer seconds). Meanwhile the
        # vehicle flies on its last estimate (EKF2 dead-reckons until EKF2_NOAID_TOUT).
        if self.armed and not self.landed and not pos_ok:
            if self._pos_lost_t is None:
                self._pos_lost_t = t
                self._say(Severity.CRITICAL, "Local position estimate invalid")
        elif self._pos_lost_t is not None:
            self._pos_lost_t = None
            if pos_ok:
                self._say(Severity.INFO, "Local position estimate valid again")
        pos_failed = self._pos_lost_t is not None and t - self._pos_lost_t >= p["COM_POS_FS_DELAY"]
        self._failsafe_cycle(t, x, pos_ok, not pos_failed)
        # Flight tasks.
        if self.nav == "TAKEOFF" and self.armed and self._takeoff_target is not None:
            if abs(x[2] - self._takeoff_target[2]) < 0.1:
                self._set_nav("LOITER", "Takeoff complete")
                self._hold(self._takeoff_target, x[3])
        elif self.nav == "RTL" and self.armed and not self.landed:
            self._rtl(t, x)
        elif self.nav == "MISSION" and self.armed:
            self._fly_mission(t, x)
        self._land_detector(x)
        # Auto-disarm.
        if self.armed and self.landed:
            if not self._took_off:
                lim = p["COM_DISARM_PRFLT"]
                if lim > 0 and t - self._armed_t > lim:
                    self._disarm("Auto-disarmed: no takeoff")
            else:
                lim = p["COM_DISARM_LAND"]
                if lim > 0 and t - self._landed_since > lim:
                    self._disarm("Auto-disarmed after landing")
                    if self.nav in ("LAND", "DESCEND", "RTL"):
                        self.nav = "LOITER"

    # ------------------------------------------------------------ failsafes
    def _runnable(self, first: str, pos_ok: bool) -> str:
        """``first``, or the first state after it in PX4's fallback chain that can run
        (``failsafe/framework.cpp`` ``getSelectedAction``); DESCEND needs no position."""
        chain = FALLBACK_CHAIN[FALLBACK_CHAIN.index(first):] if first in FALLBACK_CHAIN \
            else (first,) + FALLBACK_CHAIN
        for nav in chain:
            if nav == "DESCEND" or not self.cannot_run(nav, pos_ok=pos_ok):
                return nav
        return "DESCEND"

    def _fall_back(self, first: str, pos_ok: bool, cause: str = "") -> None:
        nav = self._runnable(first, pos_ok)
        if nav != self.nav:
            if cause:
                self._say(Severity.CRITICAL,
                          f"Failsafe activated: {cause}, switching to {NAV[nav].label}")
            self._set_nav(nav)

    def _failsafe_cycle(self, t: float, x, pos_now: bool, pos_fs: bool) -> None:
        """Run the failsafe table (:data:`sitl.commander.failsafes.FAILSAFES`): a delayed action
        that is due, then each row in order. ``pos_now`` is the position's validity,
        ``pos_fs`` the failsafes' delayed view of it (COM_POS_FS_DELAY)."""
        holding = False
        if self._fs_action_t is not None:
            if t >= self._fs_action_t:
                act, self._fs_action_t = self._fs_action, None
                self._act(act, pos_fs, self._fs_cause)
            else:
                holding = self.nav == "DESCEND" or not self.cannot_run(self.nav, pos_ok=pos_fs)
        self._x = x
        for fs in FAILSAFES:
            if holding and fs.skip_while_holding:
                continue
            pos_ok = pos_fs if fs.delayed_position else pos_now
            cause = fs.condition(self, pos_ok)
            if fs.latch is not None:
                # Once per occurrence: re-armed when clear for ``latch`` s.
                key = fs.condition.__name__
                active, since = self._fs_seen.get(key, (False, t))
                if not cause:
                    if active and t - since > fs.latch:
                        self._fs_seen[key] = (False, t)
                    continue
                self._fs_seen[key] = (True, t)
                if active:
                    continue
            elif not cause:
                continue
            self._trigger(fs, cause, pos_ok)

    def _trigger(self, fs, cause: str, pos_ok: bool) -> None:
        """One row's condition holds: say so and act (at once, or Hold first)."""
        act = fs.action(self.params)
        text = fs.text.format(cause=cause)
        if act == "NONE":
            return
        if act == "WARN" or (fs.in_air and self.landed):
            self._say(Severity.WARNING if act == "WARN" else fs.severity, text)
            return
        if fs.name and (fs.overrides or not self.failsafe):
            self.failsafe = fs.name
        delay = self.params[fs.delay] if fs.delay else 0.0
        if delay > 0.1 and not self.landed and act not in ("LOITER", "TERMINATE", "DISARM"):
            self._say(fs.severity, f"{text}, entering Hold for {delay:.0f} seconds")
            self._fs_action, self._fs_action_t, self._fs_cause = act, self.t + delay, cause
            self._fall_back("LOITER", pos_ok)
            return
        nav = self.nav
        if fs.announce:
            self._say(fs.severity, text)
            sev = Severity.EMERGENCY if act == "TERMINATE" else fs.severity
            self._say(sev, f"Failsafe: {fs.name}, {VERBS[act]}")
            self._act(act, pos_ok, "", announced=True)
        elif fs.text == "Failsafe activated: {cause}" and act not in ("TERMINATE", "DISARM"):
            self._act(act, pos_ok, cause)            # "..., switching to X"
            if self.nav == nav:
                self._say(fs.severity, text)
        else:
            self._say(fs.severity, text)
            self._act(act, pos_ok, "")
        if fs.hold_at and self.nav == "LOITER":
            self._hold(fs.hold_at(self, self._x), self._x[3])

    def _act(self, act: str, pos_ok: bool, cause: str, announced: bool = False) -> None:
        """Carry out a failsafe action: a navigation state (down the chain while it
        cannot run; "Failsafe activated: {cause}, switching to ..." when ``cause``), or
        TERMINATE / DISARM."""
        if act == "TERMINATE":
            if not announced:
                self._say(Severity.EMERGENCY, "Failsafe activated: flight terminated")
            self._set_nav("TERMINATION")
            self._disarm("Flight terminated")
        elif act == "DISARM":
            self._disarm("Disarmed by failsafe")
        else:
            self._fall_back(act, pos_ok, cause)

    def _rtl(self, t: float, x) -> None:
        """Return (``navigator/rtl_direct.cpp``): climb at the current place to
        RTL_RETURN_ALT above home (never down), fly home at that altitude, descend
        to RTL_DESCEND_ALT above home, wait RTL_LAND_DELAY (< 0: stay), land."""
        p = self.params
        hx, hy, hz = self.home
        ph = self._rtl_phase
        if ph == 0:
            self._rtl_z = min(x[2], hz - p["RTL_RETURN_ALT"])
            self._rtl_phase = ph = 1
            self.shaper.hold(t, (x[0], x[1], self._rtl_z), x[3])
        if ph == 1 and abs(x[2] - self._rtl_z) < 0.1:
            self._rtl_phase = ph = 2
            self.shaper.hold(t, (hx, hy, self._rtl_z), x[3])
        if ph == 2 and math.hypot(x[0] - hx, x[1] - hy) < 0.1:
            self._rtl_phase = ph = 3
            self._rtl_z = max(self._rtl_z, hz - p["RTL_DESCEND_ALT"])
            self.shaper.hold(t, (hx, hy, self._rtl_z), x[3])
        if ph == 3 and abs(x[2] - self._rtl_z) < 0.1:
            self._rtl_phase, self._rtl_t = 4, t
        if ph == 4:
            delay = p["RTL_LAND_DELAY"]
            if delay >= 0 and t - self._rtl_t >= delay:
                self._set_nav("LAND", "Return: at home, landing")

    # ------------------------------------------------------------- geofence
    def fence_violation(self, pos) -> str:
        """Why ``pos`` (NED m) is outside the geofence ('' inside): GF_MAX_HOR_DIST and
        GF_MAX_VER_DIST around home (0 = off), and the box of ``cfg.geofence``."""
        p = self.params
        hx, hy, hz = self.home
        hor, ver = p["GF_MAX_HOR_DIST"], p["GF_MAX_VER_DIST"]
        if hor > 0:
            d = math.hypot(pos[0] - hx, pos[1] - hy)
            if d > hor:
                return f"{d:.2f} m from home > GF_MAX_HOR_DIST {hor:g} m"
        if ver > 0 and hz - pos[2] > ver:
            return f"{hz - pos[2]:.2f} m above home > GF_MAX_VER_DIST {ver:g} m"
        if self.fence is not None:
            for i, a in enumerate("xyz"):
                lo, hi = self.fence[i]
                if pos[i] < lo:
                    return f"{a} = {pos[i]:.2f} m < {lo:g} m"
                if pos[i] > hi:
                    return f"{a} = {pos[i]:.2f} m > {hi:g} m"
        return ""

    def _land_detector(self, x) -> None:
        t = self.t
        if not self.armed:
            self.landed = True
            self._land_t0 = None
            return
        height = self.home[2] - x[2]
        pos_ok = self._pos_valid()
        if self.landed:
            if pos_ok and height > 0.10:
                self.landed = False
                self._took_off = True
                self._say(Severity.INFO, "Takeoff detected")
            return
        low_thrust = self.ctrl.thrust < 0.85 * self.model.hover_thrust \
            or self.control_mode != "position"
        wants_down = float(self._c["ref_pos"][2]) > x[2] + 0.05 or self.nav in ("LAND", "DESCEND")
        if pos_ok:
            speed = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8])
            ground = height < 0.08 and speed < 0.2
        else:
            # No position (a drifting dead-reckoned one): PX4's land detector
            # (land_detector/MulticopterLandDetector.cpp) then goes by thrust and
            # rotation alone.
            ground = abs(x[9]) + abs(x[10]) + abs(x[11]) < 0.3
        if ground and low_thrust and wants_down:
            if self._land_t0 is None:
                self._land_t0 = t
            elif t - self._land_t0 > 0.3:
                self.landed = True
                self._landed_since = t
                self._land_t0 = None
                self._say(Severity.INFO, "Landing detected")
        else:
            self._land_t0 = None

    # ---------------------------------------------------------------- step
    def step(self) -> None:
        """Advance the vehicle by one control period (1 ms) in the firmware step
        (:mod:`sitl.fw.step`); every 10th ends with the commander (its decisions act
        from the next period on)."""
        self.fleet.advance(self._rows, 1, self._after_tick)

    def crash(self, why: str) -> None:
        """End this vehicle's flight (contact, hard impact): motors off, disarmed."""
        if self.crashed:
            return
        self.crashed = True
        self.armed = False
        self.mu = [0, 0, 0, 0]
        self._say(Severity.EMERGENCY, f"Crash: {why}")


def step_vehicles(vehicles, k: int, rows=None) -> None:
    """Advance ``vehicles`` (of one fleet, sharing their tick phase) by ``k`` ticks in
    the firmware step, each one's commander after every 10th tick."""
    if not vehicles:
        return
    fleet = vehicles[0].fleet
    if rows is None:
        rows = np.array([v.row for v in vehicles], dtype=np.int64)

    def commander():
        for v in vehicles:
            v._after_tick()

    fleet.advance(rows, k, commander)
