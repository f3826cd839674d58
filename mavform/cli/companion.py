"""``mavform companion``: the paper's LQR at 1 kHz on a companion computer, over MAVLink.

The real-time shell around :mod:`mavform.companion.controller`. One thread, one
:class:`mavform.core.rt.RealTimeLoop` at 1 kHz; each tick reads every datagram
waiting (non-blocking), predicts the state to the tick, runs the LQR and sends
the command. Sequence:

1. connect: wait for an autopilot HEARTBEAT (``--connect-timeout``);
2. streams: SET_MESSAGE_INTERVAL for ODOMETRY and HIGHRES_IMU at ``--state-rate``
   (500 Hz by default: what the simulator gives), POSITION_TARGET_LOCAL_NED at
   50 Hz; without ODOMETRY within ``--stream-timeout``, ATTITUDE +
   LOCAL_POSITION_NED instead; nothing -> error;
3. output check: ``motors`` needs an autopilot that takes SET_ACTUATOR_CONTROL_TARGET
   (the simulator's MFM_EXT_CTRL = 1); ``rates`` reads MPC_THR_HOVER if it exists;
4. ``--takeoff``: position setpoints, OFFBOARD, arm, climb on PX4's controller to
   the hold height (the order a MOCAP-only PX4 allows), wait until there;
5. the 1 kHz loop, under SCHED_FIFO 50 pinned to the last CPU when the OS permits
   it (root or CAP_SYS_NICE), else normal scheduling: one line says which
   (``--fifo``, ``--cpu`` choose, ``--no-rt`` or ``--fifo 0`` turn it off). It
   streams "hold here" until the vehicle is in OFFBOARD (it
   switches itself with ``--offboard``/``--takeoff``, else it waits for the
   ground station or pilot), then flies the reference;
6. exit (``--duration`` over, Ctrl-C, SIGTERM, or a fault): the vehicle is told
   to LAND (``--on-exit``, default; or HOLD, which a MOCAP-only PX4 without a
   global origin refuses) while the command stream is still fresh, then the
   stream stops. On a fault of the state stream the commands stop at once
   (never stale commands) and the exit mode is requested.

Exit status: 0 done; 1 error (bad flags or files, no autopilot, no state
stream, the stream stopped in flight, OFFBOARD refused); 3 the vehicle left
OFFBOARD on its own (pilot, ground station or autopilot failsafe); 130
interrupted (the vehicle was put in its --on-exit mode first).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import struct
import sys
import time
from array import array
from dataclasses import dataclass, field, fields

from mavform import cli
from mavform.cli import CliError, floats, ints

#: MAVLink ids used here.
_HEARTBEAT, _ATTITUDE, _LOCAL_POSITION_NED, _PARAM_VALUE = 0, 30, 32, 22
_COMMAND_ACK, _POSITION_TARGET_LOCAL_NED, _HIGHRES_IMU = 77, 85, 105
_STATUSTEXT, _ODOMETRY, _EXTENDED_SYS_STATE = 253, 331, 245
_CMD_LAND, _CMD_DO_SET_MODE, _CMD_ARM = 21, 176, 400
_CMD_SET_MESSAGE_INTERVAL = 511
_MAV_COMP_ID_ONBOARD_COMPUTER = 191
_MAV_TYPE_ONBOARD_CONTROLLER = 18
_MAV_AUTOPILOT_INVALID = 8
_RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
            4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


#: Stream commands this long before asking for OFFBOARD (PX4 wants > 1 s of signal).
ENGAGE_AFTER_S = 1.0


class CompanionError(Exception):
    """A fault that ends the session; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


@dataclass
class CompanionConfig:
    """Everything ``mavform companion`` needs (the CLI flags, validated)."""

    connect: str = "udpin://0.0.0.0:14540"
    output: str = "motors"
    gains: str | None = None
    integral: bool = False
    duration: float | None = None
    hold: tuple | None = None            # x, y, z (m NED) [, yaw (deg)]
    step: tuple | None = None            # dx, dy, dz (m)
    step_at: float | None = None         # s after engagement
    takeoff: bool = False
    offboard: bool = False
    takeoff_alt: float = 1.0             # m above home, when no --hold
    on_exit: str = "land"
    wait_landed: bool = False            # on_exit land: wait for the touchdown and disarm
    target_system: int | None = None
    connect_timeout: float = 5.0
    stream_timeout: float = 2.0
    state_timeout: float = 0.1
    state_rate: float = 500.0
    rate_hz: float = 1000.0
    send_rate: float | None = None       # default: every tick
    predict: str = "imu"
    hover_thrust: float | None = None    # None: MPC_THR_HOVER if the autopilot has it, else model
    force_motors: bool = False
    shaping: bool = True
    trim_streams: bool = True            # stop the streams we do not use on our link
    busy_wait_us: float = 300.0
    cpus: list | None = None             # None: the last CPU, when SCHED_FIFO took
    fifo: int | None = None              # None: 50 when permitted; 0: no SCHED_FIFO
    rt: bool = True                      # False (--no-rt): neither, unless given
    settle_tol: float = 0.05
    bus: str | None = None               # mqtt://... : reference and fleet commands
    fleet: str = "default"
    follow: str | None = None            # follow this vehicle's state on the bus
    offset: tuple = (0.0, 0.0, 0.0)      # m NED, added to the followed position
    publish: str | None = None           # publish our state on the bus under this name
    leader_timeout: float = 1.0
    quiet: bool = False
    signing_key: str | None = None       # MAVLink 2 signing key file (32 bytes)
    extra: dict = field(default_factory=dict)

    def check(self) -> None:
        """Raise CliError (exit 2) naming the first bad flag."""
        from mavform.companion.controller import OUTPUTS, StatePredictor

        if self.output not in OUTPUTS:
            raise CliError(f"--output must be one of {', '.join(OUTPUTS)}, got {self.output!r}", 2)
        if self.duration is not None and not (0 < self.duration < math.inf):
            raise CliError(f"--duration must be > 0 s, got {self.duration}", 2)
        if self.hold is not None:
            if len(self.hold) not in (3, 4) or not all(math.isfinite(v) for v in self.hold):
                raise CliError(f"--hold expects X,Y,Z[,YAW_DEG] (finite), got {self.hold}", 2)
            if self.hold[2] >= 0.0:
                raise CliError(f"--hold z must be negative (NED: up is -z), got {self.hold[2]}", 2)
        if self.step is not None and (len(self.step) != 3
                                      or not all(math.isfinite(v) for v in self.step)):
            raise CliError(f"--step expects DX,DY,DZ (m), got {self.step}", 2)
        if self.follow is not None and self.hold is not None:
            raise CliError("--follow and --hold are two references: give one", 2)
        if (self.follow is not None or self.publish is not None) and self.bus is None:
            raise CliError("--follow and --publish need --bus mqtt://HOST:PORT", 2)
        if len(self.offset) != 3 or not all(math.isfinite(v) for v in self.offset):
            raise CliError(f"--offset expects DX,DY,DZ (m), got {self.offset}", 2)
        if self.step is not None and self.hold is None:
            raise CliError("--step needs --hold (the step is added to the hold point)", 2)
        if self.step_at is not None and not self.step_at >= 0:
            raise CliError(f"--step-at must be >= 0 s, got {self.step_at}", 2)
        if self.on_exit not in ("hold", "land", "none"):
            raise CliError(f"--on-exit must be hold, land or none, got {self.on_exit!r}", 2)
        if self.predict not in StatePredictor.MODES:
            raise CliError(f"--predict must be one of {', '.join(StatePredictor.MODES)}", 2)
        for name, v, lo, hi in (("--connect-timeout", self.connect_timeout, 0.05, 600),
                                ("--stream-timeout", self.stream_timeout, 0.05, 60),
                                ("--state-timeout", self.state_timeout, 0.005, 5),
                                ("--state-rate", self.state_rate, 1, 2000),
                                ("--rate", self.rate_hz, 10, 5000),
                                ("--takeoff-alt", self.takeoff_alt, 0.2, 50),
                                ("--busy-wait", self.busy_wait_us, 0, 5000),
                                ("--settle-tol", self.settle_tol, 1e-4, 10)):
            if not (lo <= v <= hi):
                raise CliError(f"{name} must be in [{lo:g}, {hi:g}], got {v}", 2)
        if self.send_rate is not None and not (0 < self.send_rate <= self.rate_hz):
            raise CliError(f"--send-rate must be in (0, --rate], got {self.send_rate}", 2)
        if self.hover_thrust is not None and not (0.05 <= self.hover_thrust <= 0.95):
            raise CliError(f"--hover-thrust must be in [0.05, 0.95], got {self.hover_thrust}", 2)
        if self.target_system is not None and not (1 <= self.target_system <= 255):
            raise CliError(f"--target-system must be in 1..255, got {self.target_system}", 2)
        if self.fifo is not None and not (0 <= self.fifo <= 99):
            raise CliError(f"--fifo must be in 0..99 (0: no SCHED_FIFO), got {self.fifo}", 2)
        if self.cpus is not None and not self.cpus:
            raise CliError("--cpu needs at least one CPU number", 2)
        from mavform.link import normalise_url

        try:
            normalise_url(self.connect)
        except ValueError as exc:
            raise CliError(str(exc), 2) from None


def realtime_policy(cfg: CompanionConfig) -> tuple:
    """``(fifo_priority, cpus)`` of the 1 kHz loop (:class:`mavform.core.rt.RealTimeLoop`):
    by default SCHED_FIFO 50 and the last CPU when permitted, normal scheduling when
    not (``AUTO``); ``--fifo N`` / ``--cpu N`` choose, ``--fifo 0`` and ``--no-rt`` turn
    SCHED_FIFO off (and with it the automatic pinning)."""
    from mavform.core.rt import AUTO

    auto = AUTO if cfg.rt else None
    fifo = auto if cfg.fifo is None else (None if cfg.fifo == 0 else cfg.fifo)
    cpus = auto if cfg.cpus is None else list(cfg.cpus)
    return fifo, cpus


def load_gains(path: str | None, integral: bool):
    """The gain set of ``--gains`` (or the paper's design); ValueError in one line."""
    from mavform.flight.control import GainSet, design_gains

    if path is None:
        return design_gains(integral=integral)
    gs = GainSet.load(path)
    if integral and not gs.integral:
        raise ValueError(f"{path}: --integral needs a 4x15 gain set (integral: true), "
                         f"this one is 4x12")
    return gs


class CompanionSession:
    """One companion flight against one autopilot (see the module docstring).

    Parameters
    ----------
    cfg : CompanionConfig
    log : callable, optional
        Progress lines (default: stderr, unless ``cfg.quiet``).
    """

    def __init__(self, cfg: CompanionConfig, log=None):
        from mavform.companion.controller import (
            CompanionController,
            FlightMetrics,
            ReferenceManager,
            StatePredictor,
        )
        from mavform.core.clock import RealClock
        from mavform.core.rt import RealTimeLoop
        from mavform.flight.control import IntegralConfig

        cfg.check()
        self.cfg = cfg
        self._log = log or (None if cfg.quiet else self._stderr)
        self.gains = load_gains(cfg.gains, cfg.integral)
        self.params = self.gains.params
        self._integral_cfg = IntegralConfig() if self.gains.integral else None
        # Built now to validate (rate gains, hover thrust); rebuilt once the
        # autopilot's hover thrust is known.
        self.core = CompanionController(self.gains, cfg.output, self.params, dt=1.0 / cfg.rate_hz,
                                        integral=self._integral_cfg, hover_thrust=cfg.hover_thrust)
        self.pred = StatePredictor(cfg.predict, g=self.params.g)
        self.refm = ReferenceManager(shaping=cfg.shaping)
        self.metrics = FlightMetrics(capacity_s=(cfg.duration or 3600.0) + 60.0,
                                     control_hz=cfg.rate_hz, settle_tol=cfg.settle_tol)
        self.clock = RealClock()
        fifo, cpus = realtime_policy(cfg)
        self.loop = RealTimeLoop(cfg.rate_hz, busy_wait_s=cfg.busy_wait_us * 1e-6,
                                 clock=self.clock, cpus=cpus, fifo_priority=fifo)
        self.conn = None
        self.mav = None
        self.target = cfg.target_system
        # Telemetry state.
        self.mode = None
        self.armed = False
        self.landed_state = 0          # MAV_LANDED_STATE: 0 unknown, 1 on ground, 2 in air
        self.t_heartbeat = -math.inf
        self.heartbeats = 0
        self.acks: dict[int, tuple[int, float]] = {}
        self.params_seen: dict[str, float] = {}
        self.texts: list[tuple[int, str]] = []
        self.rx = {}
        self.bad = 0
        self.source = "odometry"
        # Loop state.
        self.x = [0.0] * 12
        self.engaged = False
        self.t_engaged = math.nan
        self.t_loop0 = math.nan
        self.sent = 0
        self.send_every = 1 if cfg.send_rate is None else max(1, round(cfg.rate_hz / cfg.send_rate))
        self._age = array("d", bytes(8 * 65536))
        self._age_n = 0
        self._age_max = 0.0
        self._engage_tries = 0
        self._t_engage_req = -math.inf
        self._waiting_said = False
        self._step_done = cfg.step is None
        self._hb_grace_until = -math.inf
        self._next_hb = -math.inf
        self._next_status = math.inf
        self.stop_reason: str | None = None
        self.stop_code = 0
        self.streaming_ok = True       # commands may still be sent while exiting
        self._stop_req = False
        self._finishing = False
        self.hover_thrust_source = "model"
        self.bus = None
        self._sub = None
        self._orders = None
        self._t_leader = -math.inf
        self._leader_lost = False
        self._fleet_hold = False
        self._force_land = False
        self._next_publish = -math.inf
        self.exit_mode: str | None = None
        self.events: list[str] = []

    # ----------------------------------------------------------------- output
    @staticmethod
    def _stderr(text: str) -> None:
        sys.stderr.write(f"mavform companion: {text}\n")
        sys.stderr.flush()

    def say(self, text: str) -> None:
        self.events.append(text)
        if self._log is not None:
            self._log(text)

    # ------------------------------------------------------------------ link
    def open(self) -> None:
        from mavform.link import GCS_SYSID, open_link

        self.conn = open_link(self.cfg.connect, sysid=self.target or GCS_SYSID,
                              compid=_MAV_COMP_ID_ONBOARD_COMPUTER)
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        if self.cfg.signing_key:
            from mavform.link import load_signing_key, setup_signing

            setup_signing(self.conn, load_signing_key(self.cfg.signing_key))

    def open_bus(self) -> None:
        """The bus for ``--follow`` / ``--publish`` and fleet commands (land_all, hold_all)."""
        cfg = self.cfg
        if cfg.bus is None:
            return
        from mavform.bus import CommandTracker, Kind, make_bus

        try:
            self.bus = make_bus(cfg.bus, fleet=cfg.fleet, connect_timeout=cfg.connect_timeout)
        except Exception as exc:
            raise CompanionError(f"bus {cfg.bus}: {exc}") from None
        kinds = {Kind.COMMAND, Kind.HEARTBEAT}
        if cfg.follow is not None:
            kinds.add(Kind.STATE)
        self._sub = self.bus.subscribe(kinds, vehicle=cfg.follow, maxlen=256)
        self._orders = CommandTracker()
        self.say(f"bus {cfg.bus} (fleet {cfg.fleet})"
                 + (f": following {cfg.follow} + {tuple(cfg.offset)}" if cfg.follow else ""))

    def _bus_step(self, t: float) -> None:
        """Housekeeping rate (100 Hz): the followed state, fleet commands, our state."""
        from mavform.bus import FleetCommand, FleetHeartbeat, VehicleState
        from mavform.station.planning import follower_slot

        cfg = self.cfg
        latest = None
        for msg in self._sub.poll():
            if isinstance(msg, VehicleState):
                if msg.name == cfg.follow:
                    latest = msg
            elif isinstance(msg, (FleetCommand, FleetHeartbeat)):
                cmd = self._orders.feed(msg)
                if cmd is not None:
                    self._fleet_command(t, str(cmd.command), cmd.reason)
        if latest is not None:
            self._t_leader = t
            if self._leader_lost:
                self._leader_lost = False
                self.say(f"{cfg.follow} seen again: following")
            if not self._fleet_hold:
                self.refm.set_target(t, follower_slot(latest.pos, cfg.offset, "world"),
                                     latest.vel, None, None, None)
        elif cfg.follow is not None and not self._leader_lost and \
                t - self._t_leader > cfg.leader_timeout and self.engaged:
            self._leader_lost = True
            self._hold_here(t)
            self.say(f"no state of {cfg.follow} for {cfg.leader_timeout:g} s: holding here")
        if cfg.publish is not None and t >= self._next_publish and self.pred.ready:
            self._next_publish = t + 0.05
            x = self.x
            self.bus.publish_state(VehicleState(
                cfg.publish, self.target or 0, time.time(), (x[0], x[1], x[2]),
                (x[6], x[7], x[8]), x[3], self.armed, self.mode or "",
                "companion" if self.engaged else "standby"))

    def _hold_here(self, t: float) -> None:
        x = self.x
        self.refm.set_target(t, (x[0], x[1], x[2]), (0.0, 0.0, 0.0), None, None, None)

    def _fleet_command(self, t: float, cmd: str, reason: str) -> None:
        self.say(f"fleet command {cmd} ({reason or 'no reason given'})")
        if cmd == "land_all":
            self.cfg.on_exit = "land"
            self._force_land = True
            self._stop(f"fleet command land_all ({reason})", 0)
        elif cmd == "hold_all":
            self._fleet_hold = True
            self._hold_here(t)
        elif cmd == "resume":
            self._fleet_hold = False

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        for name in ("bus", "conn"):
            obj = getattr(self, name)
            if obj is not None:
                with contextlib.suppress(Exception):   # closing: nothing left to report to
                    obj.close()
                setattr(self, name, None)

    def drain(self, t: float) -> None:
        """Read and dispatch every message waiting (non-blocking)."""
        conn = self.conn
        parse = self.mav.parse_buffer
        for _ in range(64):
            try:
                data = conn.recv(65535)
            except OSError:
                return
            if not data:
                return
            try:
                msgs = parse(data)
            except Exception:
                self.bad += 1
                continue
            if msgs:
                for m in msgs:
                    self._dispatch(t, m)

    def _dispatch(self, t: float, m) -> None:
        mid = m.get_msgId()
        if mid < 0:
            self.bad += 1
            return
        hdr = m._header
        src = hdr.srcSystem
        if self.target is None:
            if mid != _HEARTBEAT or hdr.srcComponent != 1 or m.autopilot == _MAV_AUTOPILOT_INVALID:
                return
            self.target = src
            self.mav.srcSystem = src
        elif src != self.target:
            return
        self.rx[mid] = self.rx.get(mid, 0) + 1
        pred = self.pred
        if mid == _ODOMETRY:
            if self.source == "odometry":
                pred.on_odometry(t, m.time_usec * 1e-6, m.frame_id, m.child_frame_id,
                                 (m.x, m.y, m.z), m.q, (m.vx, m.vy, m.vz),
                                 (m.rollspeed, m.pitchspeed, m.yawspeed))
        elif mid == _HIGHRES_IMU:
            pred.on_imu(t, m.time_usec * 1e-6, (m.xacc, m.yacc, m.zacc))
        elif mid == _ATTITUDE:
            if self.source != "odometry":
                pred.on_attitude(t, m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw,
                                 m.rollspeed, m.pitchspeed, m.yawspeed)
        elif mid == _LOCAL_POSITION_NED:
            if self.source != "odometry":
                pred.on_local_position(t, m.time_boot_ms * 1e-3, (m.x, m.y, m.z),
                                       (m.vx, m.vy, m.vz))
        elif mid == _HEARTBEAT:
            if hdr.srcComponent != 1:
                return
            from mavform.core.px4modes import mode_name

            self.mode = mode_name(m.custom_mode)
            self.armed = bool(m.base_mode & 128)
            self.t_heartbeat = t
            self.heartbeats += 1
        elif mid == _POSITION_TARGET_LOCAL_NED:
            if (self.cfg.hold is None and self.cfg.follow is None and m.coordinate_frame == 1
                    and not self._finishing):
                from mavform.companion.controller import parse_position_target

                pos, vel, acc, yaw, yaw_rate = parse_position_target(
                    m.type_mask, (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz,
                                  m.yaw, m.yaw_rate))
                try:
                    self.refm.set_target(t, pos, vel, acc, yaw, yaw_rate)
                except ValueError:
                    self.bad += 1
        elif mid == _COMMAND_ACK:
            self.acks[m.command] = (m.result, t)
        elif mid == _EXTENDED_SYS_STATE:
            self.landed_state = m.landed_state
        elif mid == _STATUSTEXT:
            text = m.text
            if isinstance(text, bytes):
                text = text.decode("ascii", "replace")
            self.texts.append((m.severity, text.rstrip("\x00")))
        elif mid == _PARAM_VALUE:
            name = m.param_id
            if isinstance(name, bytes):
                name = name.decode("ascii", "replace")
            name = name.rstrip("\x00")
            v = m.param_value
            if m.param_type in (1, 2, 3, 4, 5, 6):  # integer types travel bytewise (PX4)
                v = float(struct.unpack("<i", struct.pack("<f", v))[0])
            self.params_seen[name] = v

    def _flush_texts(self) -> None:
        if self.texts:
            texts, self.texts = self.texts, []
            for sev, text in texts:
                self.say(f"autopilot: {text}")

    # --------------------------------------------------------------- helpers
    def _heartbeat(self, t: float) -> None:
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            self.mav.heartbeat_send(_MAV_TYPE_ONBOARD_CONTROLLER, _MAV_AUTOPILOT_INVALID, 0, 0, 4)

    def _check_stop(self) -> None:
        if self._stop_req and not self._finishing:
            raise KeyboardInterrupt

    def pump(self, seconds: float, until=None, control: bool = False) -> bool:
        """Read telemetry for up to ``seconds`` (or until ``until()`` is true): the
        slow loop outside the 1 kHz one. With ``control``, keep the command stream
        fresh (1 kHz on a best-effort sleep) while waiting. Returns ``until()``."""
        t_end = self.clock.now() + seconds
        while True:
            t = self.clock.now()
            self.drain(t)
            self._heartbeat(t)
            self._flush_texts()
            if control and self.streaming_ok:
                self._control(t)
            if until is not None and until():
                return True
            if t >= t_end:
                return until() if until is not None else True
            self._check_stop()
            time.sleep(0.001 if control else 0.002)

    def command(self, cmd: int, params=(), timeout: float = 0.6, retries: int = 3,
                control: bool = False) -> int | None:
        """COMMAND_LONG to the autopilot; the MAV_RESULT of its ACK, or None."""
        from mavform.link import command_long

        for attempt in range(retries):
            self.acks.pop(cmd, None)
            command_long(self.mav, self.target, cmd, params, confirmation=attempt)
            if self.pump(timeout, until=lambda: cmd in self.acks and self.acks[cmd][0] != 5,
                         control=control):
                return self.acks[cmd][0]
        return None

    def read_param(self, name: str, timeout: float = 0.5) -> float | None:
        self.params_seen.pop(name, None)
        for _ in range(2):
            self.mav.param_request_read_send(self.target, 1, name.encode("ascii"), -1)
            if self.pump(timeout / 2, until=lambda: name in self.params_seen):
                return self.params_seen[name]
        return None

    def set_param(self, name: str, value: float) -> bool:
        for _ in range(3):
            self.params_seen.pop(name, None)
            self.mav.param_set_send(self.target, 1, name.encode("ascii"), float(value), 9)
            if self.pump(0.4, until=lambda: name in self.params_seen):
                return abs(self.params_seen[name] - value) < 1e-4
        return False

    def _set_mode(self, name: str, control: bool = False) -> int | None:
        from mavform.core.px4modes import MODES

        main, sub = MODES[name]
        base = 1 | (128 if self.armed else 0)
        return self.command(_CMD_DO_SET_MODE, [base, main, sub], control=control)

    # --------------------------------------------------------------- phases
    def connect(self) -> None:
        cfg = self.cfg
        self.pump(cfg.connect_timeout, until=lambda: self.heartbeats > 0)
        if self.heartbeats == 0:
            who = "" if cfg.target_system is None else f" with system id {cfg.target_system}"
            raise CompanionError(f"no autopilot heartbeat{who} on {cfg.connect} within "
                                 f"{cfg.connect_timeout:g} s (is it running, and sending to "
                                 f"this address and port?)")
        self.mav.srcSystem = self.target
        self.say(f"autopilot system {self.target} on {cfg.connect}: {self.mode}, "
                 f"{'armed' if self.armed else 'disarmed'}")

    def setup_streams(self) -> None:
        cfg = self.cfg
        iv = 1e6 / cfg.state_rate
        z5 = (0, 0, 0, 0, 0)   # param3..7: no response target (PX4 rejects others)
        res = self.command(_CMD_SET_MESSAGE_INTERVAL, [_ODOMETRY, iv, *z5])
        self.command(_CMD_SET_MESSAGE_INTERVAL, [_HIGHRES_IMU, iv, *z5])
        if cfg.hold is None and cfg.follow is None:
            self.command(_CMD_SET_MESSAGE_INTERVAL, [_POSITION_TARGET_LOCAL_NED, 20000, *z5])
        got = res == 0 and self.pump(cfg.stream_timeout, until=lambda: self.pred.ready)
        if not got:
            self.source = "attitude+local_position"
            self.pred.reset()
            self.command(_CMD_SET_MESSAGE_INTERVAL, [_ATTITUDE, iv, *z5])
            self.command(_CMD_SET_MESSAGE_INTERVAL, [_LOCAL_POSITION_NED, iv, *z5])
            if not self.pump(cfg.stream_timeout, until=lambda: self.pred.ready):
                have = (("ODOMETRY", False),
                        ("ATTITUDE", not math.isnan(self.pred.t_att)),
                        ("LOCAL_POSITION_NED", not math.isnan(self.pred.t_pos)))
                missing = [n for n, ok in have if not ok]
                how = ("refused" if res not in (0, None) else
                       "unanswered" if res is None else "accepted")
                raise CompanionError(
                    f"no state stream from the autopilot within {cfg.stream_timeout:g} s "
                    f"(missing {', '.join(missing)}; SET_MESSAGE_INTERVAL "
                    f"{how}"
                    "; is the estimator running and the link in ONBOARD mode?)")
            self.say("no ODOMETRY: using ATTITUDE + LOCAL_POSITION_NED")
        if cfg.trim_streams:
            self._trim_streams()
        # Measure the rate the link really gives.
        n0 = dict(self.rx)
        t0 = self.clock.now()
        self.pump(0.5)
        dt = self.clock.now() - t0
        main = _ODOMETRY if self.source == "odometry" else _ATTITUDE
        self.state_rate_hz = (self.rx.get(main, 0) - n0.get(main, 0)) / dt
        self.imu_rate_hz = (self.rx.get(_HIGHRES_IMU, 0) - n0.get(_HIGHRES_IMU, 0)) / dt
        self.say(f"state from {self.source} at {self.state_rate_hz:.0f} Hz, HIGHRES_IMU at "
                 f"{self.imu_rate_hz:.0f} Hz (asked {cfg.state_rate:g} Hz)")
        if self.pred.age(self.clock.now()) > cfg.state_timeout:
            raise CompanionError(f"state stream too slow: {self.state_rate_hz:.0f} Hz "
                                 f"(samples older than --state-timeout {cfg.state_timeout:g} s)")

    def _unneeded_streams(self) -> list[int]:
        # GPS_RAW_INT, ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, SERVO_OUTPUT_RAW, VFR_HUD,
        # and ATTITUDE + LOCAL_POSITION_NED when ODOMETRY carries the state.
        ids = [24, 31, 33, 36, 74]
        if self.source == "odometry":
            ids += [_ATTITUDE, _LOCAL_POSITION_NED]
        return ids

    def _trim_streams(self) -> None:
        """Stop the streams the companion does not use on its link: each costs a parse
        in the 1 kHz loop (and bandwidth on a serial link). Restored at exit."""
        self._trimmed = []
        for mid in self._unneeded_streams():
            if self.command(_CMD_SET_MESSAGE_INTERVAL, [mid, -1, 0, 0, 0, 0, 0], timeout=0.3,
                            retries=2) == 0:
                self._trimmed.append(mid)

    def _restore_streams(self) -> None:
        for mid in getattr(self, "_trimmed", ()):
            self.command(_CMD_SET_MESSAGE_INTERVAL, [mid, 0, 0, 0, 0, 0, 0], timeout=0.3,
                         retries=2)
        self._trimmed = []

    def check_output(self) -> None:
        from mavform.companion.controller import CompanionController

        cfg = self.cfg
        hover = cfg.hover_thrust
        if cfg.output == "motors":
            if not cfg.force_motors:
                v = self.read_param("MFM_EXT_CTRL")
                if v is None:
                    raise CompanionError(
                        "the autopilot has no MFM_EXT_CTRL parameter: it does not take "
                        "SET_ACTUATOR_CONTROL_TARGET motor commands (stock PX4 >= 1.14 ignores "
                        "them); use --output rates (or --force-motors for PX4 <= 1.13)")
                if round(v) != 1:
                    raise CompanionError("the autopilot has MFM_EXT_CTRL = 0: it ignores motor "
                                         "commands; set MFM_EXT_CTRL = 1 or use --output rates")
        elif hover is None:
            v = self.read_param("MPC_THR_HOVER")
            if v is not None and 0.05 <= v <= 0.95:
                hover = v
                self.hover_thrust_source = "MPC_THR_HOVER"
        if hover is not None:
            self.core = CompanionController(self.gains, cfg.output, self.params,
                                            dt=1.0 / cfg.rate_hz, integral=self._integral_cfg,
                                            hover_thrust=hover)
            if self.hover_thrust_source == "model":
                self.hover_thrust_source = "--hover-thrust"

    def takeoff(self) -> None:
        cfg = self.cfg
        x = self.x
        self.pred.predict(self.clock.now(), x)
        if self.armed and x[2] < -0.3:
            self.say("already in the air: no takeoff")
            return
        # Height above where the vehicle stands (home): to the --hold height, or --takeoff-alt.
        alt = x[2] - cfg.hold[2] if cfg.hold is not None else cfg.takeoff_alt
        if alt < 0.2:
            raise CompanionError(f"--hold z {cfg.hold[2]:g} m is less than 0.2 m above the "
                                 f"vehicle (z = {x[2]:.2f} m)")
        # The PX4 way for a MOCAP-only vehicle (Hold needs a global position it may not
        # have; AUTO.TAKEOFF is not used): position setpoints first, OFFBOARD (accepted
        # while disarmed), arm, then a ramp of setpoints up to the height flown by PX4's
        # own controller; the 1 kHz loop takes over in OFFBOARD from there.
        from mavform.link import position_target

        n, e, d, yaw = x[0], x[1], x[2], x[3]
        z_target = d - alt
        box = [d]

        def setpoint() -> None:
            position_target(self.mav, self.target, int(self.clock.now() * 1e3),
                            (n, e, box[0]), None, None, yaw)

        for _ in range(6):                        # > 2 Hz for a while before OFFBOARD
            setpoint()
            self.pump(0.05)
        for what, cmd, params in (("OFFBOARD", _CMD_DO_SET_MODE, [1, 6, 0]),
                                  ("arming", _CMD_ARM, [1.0])):
            setpoint()
            res = self.command(cmd, params)
            if res != 0:
                self._flush_texts()
                raise CompanionError(f"{what} refused ({_RESULTS.get(res, 'no answer')})")
        self.say(f"armed in OFFBOARD; climbing to {alt:.2f} m")
        t0 = self.clock.now()

        def there() -> bool:
            self.pred.predict(self.clock.now(), x)
            return abs(x[2] - z_target) < 0.1 and abs(x[8]) < 0.15

        t_end = t0 + 30.0
        while not there():
            if self.clock.now() > t_end:
                raise CompanionError("takeoff did not reach its height within 30 s")
            box[0] = max(z_target, d - 0.5 * (self.clock.now() - t0))
            setpoint()
            self.pump(0.05)
        for _ in range(6):
            setpoint()
            self.pump(0.05)

    # ---------------------------------------------------------- the 1 kHz loop
    def _control(self, t: float) -> None:
        """Predict, reference, LQR, send: one command (used in and out of the loop)."""
        x = self.x
        self.pred.predict(t, x)
        ref = self.refm.step(t, self.loop.period, x)
        core = self.core
        core.step(x, ref)
        ts = self.target
        if core.output == "motors":
            self.mav.set_actuator_control_target_send(int(t * 1e6), 0, ts, 1, core.controls)
        else:
            r = core.rates
            self.mav.set_attitude_target_send(int(t * 1e3) & 0xFFFFFFFF, ts, 1, 128,
                                              (1.0, 0.0, 0.0, 0.0), r[0], r[1], r[2],
                                              core.thrust)
        self.sent += 1

    def _tick(self, k: int, td: float, t: float) -> None:
        self.drain(t)
        age = self.pred.age(t)
        i = self._age_n
        self._age[i & 0xFFFF] = age
        self._age_n = i + 1
        if age > self._age_max:
            self._age_max = age
        if age > self.cfg.state_timeout:
            self.streaming_ok = False
            self._stop(f"state stream stopped: no {self.source.upper()} for {age * 1e3:.0f} ms "
                       f"(> --state-timeout {self.cfg.state_timeout * 1e3:.0f} ms); commands "
                       "stopped", 1)
            return
        if k % self.send_every == 0:
            self._control(t)
        if self.engaged and not self._finishing:
            # The flight's figures end where the companion hands the vehicle back (on
            # the way out the autopilot echoes its own Hold, not a target of ours).
            self.metrics.record(t - self.t_engaged, self.x, self.refm.target_pos)
        if k % 10 == 0:
            self._housekeeping(t)

    def _engage(self, t: float, why: str) -> None:
        self.engaged = True
        self.t_engaged = t
        self._hb_grace_until = t + 1.5
        self.core.reset()
        self.pred.predict(t, self.x)
        self.refm.engage(t, self.x)
        tp = self.refm.target_pos
        tgt = "" if tp is None else f", target ({tp[0]:.2f}, {tp[1]:.2f}, {tp[2]:.2f})"
        hz = self.cfg.rate_hz / self.send_every
        self.say(f"engaged ({why}): {self.cfg.output} at {hz:.0f} Hz{tgt}")

    def _housekeeping(self, t: float) -> None:
        cfg = self.cfg
        self._heartbeat(t)
        self._flush_texts()
        if self._stop_req:
            self._stop("interrupted", 130)
            return
        if self._sub is not None:
            self._bus_step(t)
            if self.stop_reason is not None:
                return
        if not self.engaged:
            ack = self.acks.get(_CMD_DO_SET_MODE)
            if ack is not None and ack[1] >= self._t_engage_req and self._engage_tries:
                if ack[0] == 0:
                    self._engage(t, "OFFBOARD accepted")
                    return
                if ack[0] != 5:
                    self._stop(f"OFFBOARD refused ({_RESULTS.get(ack[0], ack[0])})", 1)
                    return
            if self.mode == "OFFBOARD" and self.armed and t - self.t_heartbeat < 1.5:
                self._engage(t, "vehicle in OFFBOARD")
                return
            if (cfg.offboard or cfg.takeoff) and t - self.t_loop0 > ENGAGE_AFTER_S and \
                    t - self._t_engage_req > 1.0:
                if not self.armed or self.landed_state == 1:
                    self._stop("the vehicle is " + ("not armed" if not self.armed else
                               "on the ground") + ": take off first (or use --takeoff); "
                               "not switching to OFFBOARD", 1)
                    return
                if self._engage_tries >= 3:
                    self._stop("OFFBOARD not acknowledged after 3 requests", 1)
                    return
                from mavform.core.px4modes import MODES
                from mavform.link import command_long

                main, sub = MODES["OFFBOARD"]
                self.acks.pop(_CMD_DO_SET_MODE, None)
                command_long(self.mav, self.target, _CMD_DO_SET_MODE,
                             [1 | (128 if self.armed else 0), main, sub],
                             confirmation=self._engage_tries)
                self._engage_tries += 1
                self._t_engage_req = t
            elif not (cfg.offboard or cfg.takeoff) and not self._waiting_said:
                self._waiting_said = True
                self.say("streaming; waiting for the vehicle to be switched to OFFBOARD")
            return
        # Engaged.
        if t > self._hb_grace_until and self.t_heartbeat > self._hb_grace_until - 1.0:
            if self.mode != "OFFBOARD" or not self.armed:
                self.streaming_ok = False
                self._stop(f"vehicle left OFFBOARD (now {self.mode}, "
                           f"{'armed' if self.armed else 'disarmed'}): stopped", 3)
                return
        if not self._step_done and t - self.t_engaged >= (cfg.step_at if cfg.step_at is not None
                                                         else (cfg.duration or 20.0) / 2):
            self._step_done = True
            h = cfg.hold
            p = (h[0] + cfg.step[0], h[1] + cfg.step[1], h[2] + cfg.step[2])
            self.refm.set_target(t, p, None, None, self._hold_yaw(), None)
            self.say(f"step to ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})")
        if t >= self._next_status:
            self._next_status = t + 5.0
            st = self.loop.stats()
            x, tp = self.x, self.refm.target_pos
            err = math.dist((x[0], x[1], x[2]), tp) if tp else math.nan
            self.say(f"t {t - self.t_engaged:5.1f} s  error {err * 100:5.1f} cm  loop "
                     f"{st.mean_rate_hz:7.1f} Hz  p99 {st.lateness_p99_us:4.0f} us  "
                     f"missed {st.missed}")

    def _say_realtime(self, env: dict) -> None:
        """Once, as the 1 kHz loop starts: the scheduling it got."""
        from mavform.core.rt import describe_realtime

        cfg = self.cfg
        off = None
        if cfg.fifo == 0:
            off = "--fifo 0"
        elif not cfg.rt and cfg.fifo is None:
            off = "--no-rt"
        self.say(describe_realtime(env, off))

    def _hold_yaw(self) -> float | None:
        h = self.cfg.hold
        return math.radians(h[3]) if h is not None and len(h) == 4 else None

    def _stop(self, reason: str, code: int) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
            self.stop_code = code
        self.loop.stop()

    def fly(self) -> None:
        cfg = self.cfg
        if cfg.hold is not None:
            h = cfg.hold
            self.refm.set_target(self.clock.now(), (h[0], h[1], h[2]), None, None,
                                 self._hold_yaw(), None)
        self.t_loop0 = self.clock.now()
        self._next_status = self.t_loop0 + 5.0
        if self.mode == "OFFBOARD" and self.armed:
            self.say("vehicle already in OFFBOARD: taking over")
        self.loop.run(self._tick, duration=cfg.duration, on_start=self._say_realtime)
        if self.stop_reason is None:
            self.stop_reason = "duration reached" if cfg.duration else "stopped"

    # ----------------------------------------------------------------- exit
    def finish(self) -> None:
        """Leave the vehicle in a safe mode: HOLD (or LAND) while commands are fresh."""
        cfg = self.cfg
        self._finishing = True      # a stop request no longer cuts the waits short
        if self.conn is None or self.target is None:
            return
        in_offboard = self.engaged or (self.mode == "OFFBOARD") or (
            self._force_land and self.landed_state != 1)
        if cfg.on_exit == "none" or not in_offboard or not self.armed:
            if in_offboard and cfg.on_exit == "none":
                self.say("commands stopped; the autopilot's own failsafe takes over")
            if getattr(self, "_trimmed", None) and self.stop_code != 1:
                self._restore_streams()
            return
        ctl = self.streaming_ok and self.pred.age(self.clock.now()) <= cfg.state_timeout
        if cfg.on_exit == "land":
            res = self.command(_CMD_LAND, [], control=ctl)
            self.exit_mode = "LAND" if res == 0 else None
        else:
            res = self._set_mode("HOLD", control=ctl)
            self.exit_mode = "HOLD" if res == 0 else None
        if self.exit_mode:
            self.say(f"vehicle switched to {self.exit_mode}; command stream stopped")
            if self.exit_mode == "LAND" and cfg.wait_landed:
                if self.pump(60.0, until=lambda: not self.armed):
                    self.say("landed and disarmed")
                else:
                    self.say("still armed 60 s after LAND")
        else:
            self.say(f"could not switch the vehicle to {cfg.on_exit.upper()} "
                     f"({_RESULTS.get(res, 'no answer')}): the autopilot's failsafe takes over "
                     "when the commands stop")
        if getattr(self, "_trimmed", None):
            self._restore_streams()
        self._flush_texts()

    def summary(self) -> dict:
        st = self.loop.stats()
        n = min(self._age_n, 65536)
        import numpy as np

        ages = np.frombuffer(self._age, dtype=np.float64)[:n]
        ages = ages[np.isfinite(ages)]

        def pct(q: float) -> float | None:
            return round(float(np.percentile(ages, q)) * 1e3, 3) if len(ages) else None

        dur = st.duration_s if st.duration_s == st.duration_s else 0.0
        names = {_ODOMETRY: "ODOMETRY", _HIGHRES_IMU: "HIGHRES_IMU", _ATTITUDE: "ATTITUDE",
                 _LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
                 _POSITION_TARGET_LOCAL_NED: "POSITION_TARGET_LOCAL_NED", _HEARTBEAT: "HEARTBEAT"}
        return {
            "output": self.cfg.output,
            "connect": self.cfg.connect,
            "target_system": self.target,
            "gains": self.gains.name if self.cfg.gains is None else self.cfg.gains,
            "integral": self.gains.integral,
            "hover_thrust": self.core.hover_thrust if self.cfg.output == "rates" else None,
            "hover_thrust_source": self.hover_thrust_source if self.cfg.output == "rates" else None,
            "loop": st.as_dict(),
            "link": {
                "state_source": self.source,
                "state_rate_hz": round(getattr(self, "state_rate_hz", math.nan), 1),
                "imu_rate_hz": round(getattr(self, "imu_rate_hz", math.nan), 1),
                "sent": self.sent,
                "send_rate_hz": round(self.sent / dur, 1) if dur > 0 else None,
                "state_age_p50_ms": pct(50),
                "state_age_p99_ms": pct(99),
                "state_age_max_ms": round(self._age_max * 1e3, 3),
                "received": {names.get(k, str(k)): v for k, v in sorted(self.rx.items())
                             if k in names},
                "bad_frames": self.bad,
            },
            "engaged": self.engaged,
            "engaged_s": round(self.clock.now() - self.t_engaged, 3) if self.engaged else 0.0,
            "flight": self.metrics.summary(),
            "exit": {"reason": self.stop_reason, "code": self.stop_code,
                     "vehicle_mode": self.exit_mode or self.mode},
        }

    # ------------------------------------------------------------------ run
    def request_stop(self) -> None:
        """Ask the session to end (thread- and signal-safe): it exits through HOLD."""
        self._stop_req = True
        self.loop.stop()

    def run(self) -> tuple[int, dict]:
        """The whole session; returns (exit status, summary). Never leaves the
        vehicle in OFFBOARD with stale commands, whatever goes wrong."""
        code = 0
        try:
            self.open_bus()
            self.open()
            self.connect()
            self.setup_streams()
            self.check_output()
            if self._sub is not None:
                self._bus_step(self.clock.now())     # a standing land_all: no takeoff
                if self.stop_reason is not None:
                    raise CompanionError(f"not starting: {self.stop_reason}", 1)
            if self.cfg.takeoff:
                self.takeoff()
            self.fly()
            code = self.stop_code
            if self._stop_req and code == 0:
                code, self.stop_reason = 130, "interrupted"
        except CompanionError as exc:
            self.stop_reason, code = str(exc), exc.code
            self.streaming_ok = False
        except KeyboardInterrupt:
            self.stop_reason, code = "interrupted", 130
        except Exception as exc:
            self.stop_reason, code = f"internal error: {type(exc).__name__}: {exc}", 1
            self.streaming_ok = False
        finally:
            self.stop_code = code
            try:
                self.finish()
            except KeyboardInterrupt:
                pass
            except Exception as exc:
                self.say(f"exit: {type(exc).__name__}: {exc}")
        summary = self.summary()
        self.close()
        return code, summary


# --------------------------------------------------------------------- CLI
def _vec(n_min: int, n_max: int):
    def parse(text: str) -> tuple:
        v = floats(text)
        if not n_min <= len(v) <= n_max:
            raise argparse.ArgumentTypeError(f"expected {n_min}..{n_max} comma-separated numbers, "
                                             f"got {text!r}")
        return tuple(v)
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = CompanionConfig()                # the defaults, declared once: in the config
    p.add_argument("--connect", default=d.connect, metavar="URL",
                   help="MAVLink URL of the autopilot: udpin://HOST:PORT, udpout://HOST:PORT, "
                        "serial:///dev/ttyS1:921600")
    cli.add_signing_key(p, ": every message sent is signed, unsigned or wrongly signed autopilot "
                           "messages are refused")
    p.add_argument("--output", choices=("motors", "rates"), default=d.output,
                   help="motors: SET_ACTUATOR_CONTROL_TARGET (mu/200; the simulator, PX4 <= 1.13); "
                        "rates: SET_ATTITUDE_TARGET body rates + thrust (stock PX4 >= 1.14)")
    p.add_argument("--gains", metavar="FILE", help="gain file (mavform gains --out); default the "
                                                    "paper's design")
    p.add_argument("--integral", action="store_true", help="LQR with integral action (15 states)")
    cli.add_duration(p, "stop after S seconds of control")
    p.add_argument("--hold", type=_vec(3, 4), metavar="X,Y,Z[,YAW]",
                   help="fly to and hold this point (NED m, yaw deg) instead of following the "
                        "POSITION_TARGET_LOCAL_NED the autopilot echoes")
    p.add_argument("--step", type=_vec(3, 3), metavar="DX,DY,DZ",
                   help="move the hold point by this much (m) at --step-at")
    p.add_argument("--step-at", type=float, metavar="S",
                   help="seconds after engagement for --step (default: half of --duration)")
    p.add_argument("--bus", metavar="URL",
                   help="mavform bus (mqtt://HOST:PORT): fleet commands (land_all, hold_all, "
                        "resume) and --follow/--publish")
    p.add_argument("--fleet", default=d.fleet, help="bus fleet name (topic prefix)")
    p.add_argument("--follow", metavar="NAME",
                   help="reference: this vehicle's state on the bus plus --offset (the "
                        "formation follower; works on stock PX4 with --output rates)")
    p.add_argument("--offset", type=_vec(3, 3), default=d.offset, metavar="DX,DY,DZ",
                   help="--follow: offset from the followed vehicle (NED m)")
    p.add_argument("--publish", metavar="NAME",
                   help="publish this vehicle's state on the bus under NAME (20 Hz)")
    p.add_argument("--takeoff", action="store_true",
                   help="arm, take off to the --hold height (or --takeoff-alt), then OFFBOARD")
    p.add_argument("--takeoff-alt", type=float, default=d.takeoff_alt, metavar="M",
                   help="takeoff height above home without --hold (m)")
    p.add_argument("--offboard", action="store_true",
                   help="switch the vehicle to OFFBOARD (default: wait for the pilot/GCS to)")
    p.add_argument("--on-exit", choices=("hold", "land", "none"), default=d.on_exit,
                   help="what the vehicle is told when the companion stops (land: and wait "
                        "for the disarm; hold needs a global position on a MOCAP-only PX4)")
    p.add_argument("--target-system", type=int, metavar="ID",
                   help="the autopilot's system id (default: the first one heard)")
    p.add_argument("--connect-timeout", type=float, default=d.connect_timeout, metavar="S")
    p.add_argument("--stream-timeout", type=float, default=d.stream_timeout, metavar="S",
                   help="wait this long for the state streams")
    p.add_argument("--state-timeout", type=float, default=d.state_timeout, metavar="S",
                   help="stop (and hold) when the state is older than this in flight")
    p.add_argument("--state-rate", type=float, default=d.state_rate, metavar="HZ",
                   help="rate asked for ODOMETRY and HIGHRES_IMU (SET_MESSAGE_INTERVAL)")
    p.add_argument("--rate", dest="rate_hz", type=float, default=d.rate_hz, metavar="HZ",
                   help="control loop rate")
    p.add_argument("--send-rate", type=float, metavar="HZ",
                   help="send commands at this rate (default: every control tick)")
    p.add_argument("--predict", choices=("imu", "constant", "hold"), default=d.predict,
                   help="state prediction between samples")
    p.add_argument("--hover-thrust", type=float, metavar="F",
                   help="rates: normalised hover thrust (default MPC_THR_HOVER if the "
                        "autopilot has it, else the model's m g / max thrust)")
    p.add_argument("--force-motors", action="store_true",
                   help="motors: skip the check that the autopilot takes motor commands")
    p.add_argument("--keep-streams", action="store_true",
                   help="leave the link's other streams on (default: stop the ones the "
                        "companion does not read, restore them at exit)")
    p.add_argument("--no-shaping", action="store_true",
                   help="track the raw target (no velocity/acceleration-limited reference)")
    p.add_argument("--busy-wait", dest="busy_wait_us", type=float, default=d.busy_wait_us,
                   metavar="US",
                   help="busy-wait tail before each deadline (us)")
    p.add_argument("--cpu", dest="cpus", type=ints, metavar="N[,N]",
                   help="pin the control loop to these CPUs (default: the last CPU when the "
                        "loop got SCHED_FIFO, else not pinned)")
    p.add_argument("--fifo", type=int, metavar="PRIO",
                   help="SCHED_FIFO priority of the loop (default: 50 when permitted, i.e. "
                        "root or CAP_SYS_NICE, else normal scheduling; 0: no SCHED_FIFO)")
    p.add_argument("--no-rt", dest="rt", action="store_false",
                   help="no SCHED_FIFO and no pinning unless --fifo / --cpu ask for them")
    p.add_argument("--settle-tol", type=float, default=d.settle_tol, metavar="M",
                   help="error band for the settling time in the summary")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true",
                   help="print the summary (loop stats, link, hover/step errors) as JSON on stdout")


def config_from_args(args) -> CompanionConfig:
    """The config of the parsed flags: each field from the flag of its name, and the three
    a flag implies."""
    flags = {f.name: getattr(args, f.name) for f in fields(CompanionConfig)
             if hasattr(args, f.name)}
    return CompanionConfig(**flags, wait_landed=args.on_exit == "land",
                           shaping=not args.no_shaping, trim_streams=not args.keep_streams)


def run(args) -> int:
    cfg = config_from_args(args)
    session = CompanionSession(cfg)      # ValueError (gain file) -> one line, exit 1
    old = signal.signal(signal.SIGTERM, lambda *_: session.request_stop())
    try:
        code, summary = session.run()
    finally:
        signal.signal(signal.SIGTERM, old)
    if args.json:
        print(json.dumps(summary))
    if code not in (0, 130):
        raise CliError(summary["exit"]["reason"], code)
    if code == 130:
        print("mavform companion: interrupted (vehicle put in "
              f"{summary['exit']['vehicle_mode']})", file=sys.stderr)
    elif not cfg.quiet:
        _print_result(summary)
    return code


def _print_result(s: dict) -> None:
    L = s["loop"]
    w = sys.stderr.write
    w(f"mavform companion: {s['exit']['reason']}; loop {L['mean_rate_hz'] or 0:.1f} Hz, lateness "
      f"p50 {L['lateness_p50_us'] or 0:.0f} / p99 {L['lateness_p99_us'] or 0:.0f} / max "
      f"{L['lateness_max_us'] or 0:.0f} us, missed {L['missed']} "
      f"({100 * L['missed_fraction']:.3f} %); sent {s['link']['send_rate_hz']} Hz\n")
    for i, seg in enumerate(s["flight"]["segments"]):
        if "rms_m" in seg:
            w(f"  segment {i}: target {seg['target']}, settled in {seg['settle_s']} s, error rms "
              f"{seg['rms_m'] * 100:.2f} cm, max {seg['max_m'] * 100:.2f} cm\n")
        else:
            w(f"  segment {i}: target {seg['target']}, not settled in {seg['duration_s']} s\n")

