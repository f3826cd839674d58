"""The ground station of one drone: MOCAP in, vision and setpoints out, over MAVLink.

One :class:`GroundStation` per drone, as in the paper. It knows its own vehicle
(by MAVLink system id) and what the bus tells it: the MOCAP frames of every
rigid body, the other stations' vehicle states and fleet commands.

This module is the functional core: no sockets, no files, no clocks. The shell
(:mod:`mavform.cli.station` in real time, :mod:`mavform.sim.cosim` in the fast
co-simulation) calls

* :meth:`GroundStation.on_frame` for each MOCAP frame (forwards the own body to
  the vehicle as VISION_POSITION_ESTIMATE at once, feeds the planner),
* :meth:`GroundStation.on_mavlink` for each message from the vehicle,
* :meth:`GroundStation.on_bus_state` / :meth:`on_bus_command` for bus traffic,
* :meth:`GroundStation.step` at 50 Hz (planner, safety filters, setpoint stream,
  flight sequence, failsafes),

and sends what the station wrote to its MAVLink object (``link.mav``).

Flight sequence: ``connect`` (heartbeat) -> ``preflight`` (vehicle armable, own
body tracked) -> ``arming`` (setpoint stream, OFFBOARD, ARM) -> ``takeoff`` ->
``mission`` (leader: the plan; follower: leader + offset) -> ``landing`` ->
``done``.

Failsafes are tiered: **hold** (the shaped setpoint stops where the drone is),
then **land** (MAV_CMD_NAV_LAND, where it is), and **kill** (motors off) only
when commanded (:meth:`GroundStation.kill`). Each is an event of kind
``failsafe`` with its cause and time (the events CSV, the terminal):

=================================== ===========================================
own body not seen for mocap_timeout hold; still unseen after mocap_land_after: land
own body jumped / frozen            vision to the vehicle stops at once; land
                                    (the vehicle holds on its IMU, then descends)
leader lost / jumped / frozen       follower holds its place, then lands
other body lost (leader's view)     hold, then land (``on_other_lost``)
vehicle telemetry silent            hold, then land; landed = MOCAP on the floor
MAVLink round trip > max_link_rtt   land (the vehicle's vision would be too late)
vehicle left OFFBOARD, failsafe     land (the vehicle's own failsafe acted and said so);
                                    above another vehicle: taken back into OFFBOARD and
                                    landed at a clear spot (it needs its position)
vehicle left OFFBOARD, no failsafe  stop commanding: a pilot (RC) or another station took
                                    over (phase ``pilot``; MOCAP still forwarded)
fleet heartbeat silent (dead-man)   hold, then land (``bus_timeout``)
fleet land_all / hold_all           land / hold until resume
=================================== ===========================================

A hold lasts ``hold_time`` and then lands; nothing resumes the plan except a fleet
``resume`` after a fleet ``hold_all``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

from mavform import link as ml
from mavform.core import rotations
from mavform.core.frames import MocapFrame, RigidBody
from mavform.core.px4modes import mode_name as px4_mode_name
from mavform.flight.shaping import STATION_SHAPING, ReferenceShaper, ShapingLimits

PHASES = ("connect", "preflight", "arming", "takeoff", "mission", "hold", "landing", "pilot",
          "done", "aborted")
FLYING = ("takeoff", "mission", "hold")
_ARMING_FLYING = ("arming",) + FLYING
_ZERO3 = (0.0, 0.0, 0.0)
FOLLOWER_MODES = ("filtered", "paper")
_ACTION_TEXT = {"hold": "holding", "land": "landing", "log": "logged", "kill": "motors off"}
#: The streams the station silences (SET_MESSAGE_INTERVAL -1), by name: ATTITUDE,
#: ATTITUDE_QUATERNION, GLOBAL_POSITION_INT, HIGHRES_IMU, ODOMETRY,
#: POSITION_TARGET_LOCAL_NED, BATTERY_STATUS, GPS_RAW_INT, SERVO_OUTPUT_RAW, VFR_HUD.
#: Not TIMESYNC: PX4's requests are how it learns this station's clock.
_SILENCED = {"ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "GLOBAL_POSITION_INT": 33,
             "HIGHRES_IMU": 105, "ODOMETRY": 331, "POSITION_TARGET_LOCAL_NED": 85,
             "BATTERY_STATUS": 147, "GPS_RAW_INT": 24, "SERVO_OUTPUT_RAW": 36, "VFR_HUD": 74}


@dataclass
class StationConfig:
    """How one ground station flies its drone.

    Attributes
    ----------
    name : str
        Station / vehicle name (log file names, bus topics).
    role : str
        "leader" (flies ``plan``) or "follower" (flies the leader's body + ``offset``).
    sysid : int
        MAVLink system id of the vehicle.
    own_body : int
        Rigid body of this drone ("the UAV" in the paper).
    other_bodies : tuple of int
        The other drones' bodies ("the obstacle"); the follower's leader is
        ``leader_body`` (default the first other body).
    plan : object or None
        Leader: a waypoint plan (:mod:`mavform.station.plans`).
    offset : (3,) m, NED
        Follower: desired = leader + offset (the paper: (-1, 0, 0)).
    offset_frame : str
        "world" or "heading" (rotate the offset with the leader's yaw).
    slots : mavform.station.plans.Slots or None
        Follower: keyframed offsets at the leader's plan time (s since its mission
        start, paused while it holds: the ``plan_t`` of its bus state, see
        :meth:`GroundStation.on_bus_state`), instead of ``offset``.
    takeoff_height : float
        Height of the takeoff point above the floor (m).
    min_separation : float
        No setpoint closer than this to another body (m).
    barrier : tuple or None
        ``(radius m, alpha 1/s)`` of the control-barrier filter
        (:class:`mavform.station.planning.BarrierFilter`) after the separation filter;
        None (the default): off. Experimental: see docs in its class.
    geofence : mavform.station.plans.Box or None
        Setpoints are clamped into it; default the plan's (or the paper's volume
        less 0.25 m).
    mocap_timeout : float
        Own body unseen for this long (s) -> failsafe (land).
    other_timeout : float
        Follower: leader unseen for this long (s) -> hold its place.
    hold_time : float
        Failsafe hold before landing (s).
    bus_timeout : float or None
        Fleet heartbeat silent for this long (s) -> hold, then land. None = not used.
    telemetry_timeout : float
        No message from the vehicle for this long (s) -> vehicle link lost: hold, then
        land (the vehicle's own offboard-loss failsafe acts on its side).
    mocap_land_after : float
        Own body unseen for this long (s) -> land (after the hold at ``mocap_timeout``).
    jump_threshold, max_speed : float
        A body that moves more than ``jump_threshold + max_speed * dt`` (m, m/s)
        between two MOCAP frames ``dt`` apart has jumped (a MOCAP fault: a swap, a
        re-zeroed origin); it is not trusted again in this flight.
    freeze_frames : int
        A body in the air reported with a bit-identical pose this many frames in a
        row is frozen (a stuck solver); not trusted again in this flight.
    on_other_lost : str
        "hold" (hold, then land, when another body it has seen is lost or faulty: its
        separation filter would be blind; a follower's own leader is handled by its
        planner) or "ignore".
    landing_timeout : float
        Landing with no HEARTBEAT from the vehicle for this long (s, counted from the
        landing's start at the earliest) and MOCAP not showing the body still on the
        floor -> aborted (a dead or vanished vehicle; the CLI exits with 1).
    streams : str
        "station": ask the vehicle for what the station uses and silence the rest
        (default); "default": leave every stream at the vehicle's own rate.
    pos_sigma, att_sigma : float
        MOCAP accuracy stated in the vision covariance (m, rad).
    follower_mode : str
        "filtered" (default: the leader through a Kalman filter, its velocity and
        acceleration fed forward, shaped); "paper": the paper's follower, the leader's
        last sample + offset with no filter, feed-forward or shaping.
    max_link_rtt : float
        MAVLink round trip (s, the least of the last three TIMESYNC exchanges, one
        every 0.5 s) above which the station lands: PX4 dates vision by its arrival, so half of it goes uncorrected
        into the vehicle's estimate (default 0.15 s).
    vision_rate : float
        Most VISION_POSITION_ESTIMATE messages per second (Hz, default 50): a faster
        MOCAP is decimated (PX4 recommends 30-50 Hz; every message costs link budget).
    origin : (lat deg, lon deg, alt m AMSL)
        The geodetic position of the MOCAP origin, sent to the vehicle before arming
        (SET_GPS_GLOBAL_ORIGIN): a MOCAP-only PX4 has no global position without it
        and refuses Hold, Return and arming in Hold.
    """

    name: str = "leader"
    role: str = "leader"
    sysid: int = 1
    own_body: int = 1
    other_bodies: tuple = (2,)
    leader_body: int | None = None
    leader_name: str | None = None
    plan: object = None
    offset: tuple = (-1.0, 0.0, 0.0)
    offset_frame: str = "world"
    slots: object = None
    takeoff_height: float = 1.0
    min_separation: float = 0.6
    barrier: tuple | None = None
    geofence: object = None
    mocap_timeout: float = 0.25
    other_timeout: float = 0.5
    hold_time: float = 3.0
    bus_timeout: float | None = None
    telemetry_timeout: float = 1.5
    mocap_land_after: float = 1.0
    jump_threshold: float = 0.15
    max_speed: float = 3.0
    freeze_frames: int = 5
    on_other_lost: str = "hold"
    landing_timeout: float = 30.0
    streams: str = "station"
    pos_sigma: float = 0.001
    att_sigma: float = 0.005
    integral: bool | None = None
    follower_mode: str = "filtered"
    max_link_rtt: float = 0.15
    vision_rate: float = 50.0
    origin: tuple = ml.DEFAULT_ORIGIN
    shaping: ShapingLimits = field(default_factory=lambda: dataclasses.replace(STATION_SHAPING))

    def __post_init__(self) -> None:
        if self.role not in ("leader", "follower"):
            raise ValueError(f"role must be 'leader' or 'follower', got {self.role!r}")
        if not 1 <= int(self.sysid) <= 250:
            raise ValueError(f"sysid must be in 1..250, got {self.sysid!r}")
        if self.own_body in self.other_bodies:
            raise ValueError(f"own body {self.own_body} is also listed among the other bodies")
        if self.role == "follower" and self.leader_body is None:
            if not self.other_bodies:
                raise ValueError("a follower needs a leader body (other_bodies is empty)")
            self.leader_body = self.other_bodies[0]
        if self.role == "leader" and self.plan is None:
            raise ValueError("a leader needs a plan")
        if len(self.offset) != 3 or not all(math.isfinite(v) for v in self.offset):
            raise ValueError(f"offset must be 3 finite numbers (m), got {self.offset!r}")
        if not self.takeoff_height > 0.2:
            raise ValueError(f"takeoff_height must be > 0.2 m, got {self.takeoff_height!r}")
        if self.streams not in ("station", "default"):
            raise ValueError(f"streams must be 'station' or 'default', got {self.streams!r}")
        if self.barrier is not None:
            try:
                r, a = (float(v) for v in self.barrier)
            except (TypeError, ValueError):
                r = a = math.nan
            if not (math.isfinite(r) and math.isfinite(a) and r > 0 and a > 0):
                raise ValueError("barrier must be (radius m > 0, alpha 1/s > 0) or None, "
                                 f"got {self.barrier!r}")
            self.barrier = (r, a)
        if self.follower_mode not in FOLLOWER_MODES:
            raise ValueError(f"follower_mode must be one of {', '.join(FOLLOWER_MODES)}, "
                             f"got {self.follower_mode!r}")
        if self.on_other_lost not in ("hold", "ignore"):
            raise ValueError(f"on_other_lost must be 'hold' or 'ignore', got {self.on_other_lost!r}")
        for name in ("max_link_rtt", "vision_rate", "mocap_timeout", "mocap_land_after",
                     "other_timeout", "hold_time",
                     "telemetry_timeout", "jump_threshold", "max_speed", "landing_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a number > 0 (s or m), got {v!r}")
        if self.bus_timeout is not None and not self.bus_timeout > 0:
            raise ValueError(f"bus_timeout must be > 0 s or None, got {self.bus_timeout!r}")
        self.origin = ml.check_origin(self.origin)
        if self.mocap_land_after < self.mocap_timeout:
            raise ValueError(f"mocap_land_after ({self.mocap_land_after}) must be >= "
                             f"mocap_timeout ({self.mocap_timeout})")


@dataclass
class Track:
    """Latest pose of one body as seen in MOCAP."""

    pos: tuple = (math.nan, math.nan, math.nan)
    yaw: float = math.nan
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    t_capture: float = -math.inf
    t_received: float = -math.inf

    def fresh(self, t: float, timeout: float) -> bool:
        return t - self.t_received <= timeout


class _WindowMin:
    """Minimum of the values pushed during the last ``span`` seconds (monotonic deque)."""

    __slots__ = ("q", "span")

    def __init__(self, span: float):
        self.span = span
        self.q: deque = deque()

    def push(self, t: float, v: float) -> float:
        q = self.q
        if not math.isfinite(v):
            return q[0][1] if q else v
        while q and q[-1][1] >= v:
            q.pop()
        q.append((t, v))
        while t - q[0][0] > self.span:
            q.popleft()
        return q[0][1]


class GroundStation:
    """Functional core of one ground station (see the module docstring)."""

    def __init__(self, cfg: StationConfig, mav, log=None):
        from mavform.station import planning

        self.cfg = cfg
        self.mav = mav
        self.log = log
        self.phase = "connect"
        self.phase_t = 0.0
        self.t = 0.0
        self.own = Track()
        self.others: dict[int, Track] = {b: Track() for b in cfg.other_bodies}
        self.frames_seen = 0
        self.vision_sent = 0
        #: Frames of the own body taken (the MOCAP rate at this station: a log row
        #: shows only the last of the frames that came within one cycle).
        self.mocap_frames = 0
        self.setpoints_sent = 0
        self.last_latency = math.nan
        # Vehicle telemetry.
        self.hb_t = -math.inf
        self.rx_t = -math.inf          # any message from the vehicle (link liveness)
        self.armed = False
        self.mode = "?"
        self.armable = False
        self.landed_state = 0
        self.tel_pos = (math.nan,) * 3
        self.tel_vel = (math.nan,) * 3
        self.statustext: list[tuple[float, str]] = []
        self._pending = None      # (command id, args builder, t_sent, tries)
        self._acks: dict[int, int] = {}
        self._hb_out_t = -math.inf
        self._streams_set = False
        self._streams_t = -math.inf
        self._silenced_t: dict[str, float] = {}      # stream name -> last renewed request
        self.link_rtt = math.nan        # s, MAVLink round trip (our TIMESYNC requests)
        #: This station's clock minus the vehicle's boot clock (s): the time stamps it
        #: puts on the wire (vision, setpoints, TIMESYNC) are on its own clock, which
        #: PX4 maps through timesync. The station reads no vehicle time stamp (it dates
        #: telemetry by arrival), so nothing else depends on it. Set by the simulator.
        self.clock_offset = 0.0
        self._rtt_sent: set[int] = set()   # our TIMESYNC requests not answered yet
        self._rtts: deque = deque(maxlen=3)
        self._rtt_t = -math.inf
        self._vision_tc = -math.inf
        self._vision_period = 1.0 / cfg.vision_rate - 0.002   # 2 ms of capture jitter
        self.origin_sent = 0            # SET_GPS_GLOBAL_ORIGIN messages sent
        self._origin_t = -math.inf
        # Planning.
        from mavform.station.plans import DEFAULT_GEOFENCE

        self.shaper = ReferenceShaper(cfg.shaping)
        # A safety net, not a planner: formation slots are checked before flight to be
        # apart, so the filter only acts near the keep-out sphere (a thin shell, and
        # closing speeds above the slot-keeping jitter of neighbours in a tight V).
        self.sep = planning.SeparationFilter(min_distance=cfg.min_separation, influence=0.05,
                                             deadband=0.25)
        # The authority: a barrier on the measured pair that moves the setpoint far
        # enough for the position loop to push back; the leader gives way less, bounded.
        lead = cfg.role == "leader"
        self.barrier = None if cfg.barrier is None else planning.BarrierFilter(
            cfg.barrier[0], alpha=cfg.barrier[1], share=0.5 if lead else 1.0,
            max_shift=0.3 if lead else 1.0)
        fence = cfg.geofence or (cfg.plan.fence if cfg.plan is not None else DEFAULT_GEOFENCE)
        self.fence = planning.Geofence(fence)
        self.planner = None
        if cfg.role == "follower":
            self.planner = planning.FollowerPlanner(offset=cfg.offset,
                                                    offset_frame=cfg.offset_frame,
                                                    slots=cfg.slots,
                                                    timeout=cfg.other_timeout,
                                                    raw=cfg.follower_mode == "paper")
        self._planning = planning
        self._mission_t0 = None
        self._start = None
        self.desired = None
        self.setpoint = None
        self.failsafe: str | None = None
        self._hold_until = math.inf
        self._leader_was_up = False
        self._leader_down_t = None
        # Bus.
        self.bus_hb_t = None
        self.fleet_cmd_seq = -1
        self.bus_states: dict = {}
        self._plan_t_refused = False
        self.events: list[tuple[float, str, str]] = []
        self._avoid_t = -math.inf
        # MOCAP consistency and failsafe bookkeeping.
        self.own_fault: str | None = None
        self.other_faults: dict[int, str] = {}
        self._prev_pose: dict[int, tuple] = {}
        self.failsafes: list[tuple[float, str, str]] = []    # (t, cause, action)
        self._fs_active: dict[str, float] = {}
        self._fs_seen: set[str] = set()
        self._tel_lost = False
        self._floor_t: float | None = None
        self._land_spot = None
        self._land_spot_t = 0.0
        self._takeback_t: float | None = None     # taking the vehicle back since (s)
        self.killed = False
        self._lat_window = _WindowMin(5.0)
        self.stale_frames = 0
        self._stale_said = False
        self._text_chunks: dict[int, list] = {}
        self._vehicle_fs_text: str | None = None

    # ------------------------------------------------------------- helpers
    def event(self, kind: str, text: str) -> None:
        self.events.append((self.t, kind, text))
        if self.log is not None:
            self.log.event(self.t, kind, text)

    def _goto(self, phase: str, why: str = "") -> None:
        if phase == self.phase:
            return
        self.event("phase", f"{self.phase} -> {phase}" + (f": {why}" if why else ""))
        self.phase = phase
        self.phase_t = self.t

    def _command(self, cmd_id: int, send) -> None:
        """Send a command now and resend it every 0.5 s until ACKed (5 tries)."""
        self._acks.pop(cmd_id, None)
        send()
        self._pending = (cmd_id, send, self.t, 1)

    def _retry(self) -> None:
        if self._pending is None:
            return
        cmd_id, send, t0, tries = self._pending
        if cmd_id in self._acks:
            self._pending = None
        elif self.t - t0 > 0.5:
            if tries >= 5:
                self.event("error", f"command {cmd_id} not acknowledged after 5 tries")
                self._pending = None
            else:
                send()
                self._pending = (cmd_id, send, self.t, tries + 1)

    # ------------------------------------------------------------- inputs
    def on_frame(self, t: float, frame: MocapFrame) -> None:
        """A MOCAP frame: forward the own body as vision at once, update the tracks."""
        self.t = t
        self.frames_seen += 1
        # A frame far later than usual (a station that hung, a backed-up bus) says where
        # the bodies *were*: never sent as vision (the vehicle would fuse the past).
        lat = t - frame.t_capture
        late = lat - self._lat_window.push(t, lat)
        if late > self.cfg.mocap_timeout:
            self.stale_frames += 1
            if not self._stale_said:
                self._stale_said = True
                self.event("warning", f"stale MOCAP frames dropped ({late:.2f} s later than "
                                      "usual): not sent as vision")
            return
        self._stale_said = False
        cfg = self.cfg
        tc = frame.t_capture
        b = frame.body(cfg.own_body)
        if b is not None:
            if self.own_fault is not None:
                b = None          # untrusted for the rest of the flight
            else:
                why = self._check_body(cfg.own_body, tc, b)
                if why:
                    self.own_fault = why
                    self.event("failsafe", f"own body {why}: vision to the vehicle stopped")
                    b = None
        follower = cfg.role == "follower"
        if b is not None:
            tr = self.own
            quat = b.quat
            yaw, pitch, roll = rotations.euler_from_quat(tuple(map(float, quat)))
            # RigidBody.yaw is _rpy's yaw (the same expression)
            byaw = yaw if type(b) is RigidBody else b.yaw
            tr.pos, tr.quat, tr.yaw = b.pos, quat, byaw
            tr.t_capture = tc
            tr.t_received = t
            self.mocap_frames += 1
            self.last_latency = t - tc
            # At most vision_rate Hz (a faster MOCAP is decimated). The time stamp is
            # the send time on this station's clock: PX4 maps it through timesync (or
            # takes the arrival time before that converges), then subtracts
            # EKF2_EV_DELAY, which is the MOCAP's own latency (capture -> station):
            # both ways the vehicle dates the pose to its capture.
            if tc - self._vision_tc >= self._vision_period:
                self._vision_tc = tc
                ml.vision_position_estimate(self.mav, int((t + self.clock_offset) * 1e6), b.pos,
                                            (roll, pitch, yaw),
                                            cfg.pos_sigma, cfg.att_sigma)
                self.vision_sent += 1
        faults = self.other_faults
        for bid, tr in self.others.items():
            ob = frame.body(bid)
            if ob is None or bid in faults:
                continue
            why = self._check_body(bid, tc, ob)
            if why:
                faults[bid] = why
                self.event("failsafe", f"body {bid} {why}: ignored from now on")
                continue
            oyaw = ob.yaw
            tr.pos, tr.quat, tr.yaw = ob.pos, ob.quat, oyaw
            tr.t_capture = tc
            tr.t_received = t
            if follower and bid == cfg.leader_body:
                self.planner.update_leader(tc, ob.pos, oyaw)
        if b is not None and follower:
            self.planner.update_own(tc, b.pos, byaw)

    def _check_body(self, bid: int, t_capture: float, b) -> str | None:
        """Why body ``bid``'s new pose cannot be trusted (a jump, a freeze), or None."""
        prev = self._prev_pose.get(bid)
        pos, quat = b.pos, b.quat
        same = 0
        why = None
        if prev is not None:
            ptc, ppos, pquat, psame = prev
            dt = t_capture - ptc
            if dt <= 0.0:
                return None       # a repeated or reordered frame: nothing to compare
            cfg = self.cfg
            if self.phase not in ("connect",):
                d = math.dist(pos, ppos)
                lim = cfg.jump_threshold + cfg.max_speed * dt
                if d > lim:
                    why = f"jumped {d:.2f} m in {dt * 1e3:.0f} ms (MOCAP fault)"
            if pos == ppos and tuple(quat) == tuple(pquat):
                same = psame + 1
                if why is None and same + 1 >= cfg.freeze_frames and pos[2] < -0.1 and \
                        self.phase in FLYING + ("landing",):
                    why = f"frozen ({same + 1} identical MOCAP frames)"
        self._prev_pose[bid] = (t_capture, pos, quat, same)
        return why

    def on_mavlink(self, t: float, msg) -> None:
        """A message from the vehicle (only its own system id is used)."""
        self.t = t
        if msg.get_srcSystem() != self.cfg.sysid:
            return
        if msg.get_srcComponent() == 1:
            if t - self.rx_t > self.cfg.telemetry_timeout and self._tel_lost:
                self.event("link", "vehicle telemetry back")
            self.rx_t = t
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != 1:
                return
            self.hb_t = t
            self.armed = bool(msg.base_mode & 128)
            self.mode = px4_mode_name(msg.custom_mode)
        elif kind == "SYS_STATUS":
            self.armable = bool(msg.onboard_control_sensors_health & (1 << 28))
        elif kind == "LOCAL_POSITION_NED":
            self.tel_pos = (msg.x, msg.y, msg.z)
            self.tel_vel = (msg.vx, msg.vy, msg.vz)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:        # PX4 asks for our time (its lib/timesync, 10 Hz)
                self.mav.timesync_send(int((t + self.clock_offset) * 1e9), msg.ts1)
            elif msg.ts1 in self._rtt_sent:   # PX4's answer to our request: the round trip
                self._rtt_sent.discard(msg.ts1)
                self._rtts.append(t + self.clock_offset - msg.ts1 * 1e-9)
                # The least of the last three: a sustained delay, not one late answer
                # (a loaded machine, a Wi-Fi retry).
                self.link_rtt = min(self._rtts)
        elif kind == "COMMAND_ACK":
            self._acks[msg.command] = msg.result
            if msg.result != 0:
                self.event("refused", f"command {msg.command} refused (result {msg.result})")
        elif kind in _SILENCED:
            self._silence_again(t, kind)
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            tid = getattr(msg, "id", 0)
            if tid:       # MAVLink 2 multi-chunk text: join the chunks (the last is < 50)
                parts = self._text_chunks.setdefault(tid, [])
                parts.append(text)
                if len(text) >= 50 and len(parts) < 8:
                    return
                text = "".join(self._text_chunks.pop(tid))
            self.statustext.append((t, text))
            if len(self.statustext) > 200:
                del self.statustext[:100]
            self.event("vehicle", text)
            if self.phase in FLYING and ml.vehicle_failsafe(text) == "acted":
                self._vehicle_fs_text = text     # acted on in the next step: land

    def on_bus_state(self, state) -> None:
        """Another station's vehicle state: a follower lands with its leader by it, and
        its keyframed slots' clock is the leader's plan time in it (``plan_t``, run on
        from the state's time stamp while the leader's phase is ``mission``; a leader
        that publishes none: from its first ``mission`` state on, on this clock)."""
        self.bus_states[getattr(state, "name", "?")] = state
        if self.cfg.role != "follower" or getattr(state, "name", None) != self.cfg.leader_name:
            return
        pt = getattr(state, "plan_t", None)
        if pt is None:
            if getattr(state, "phase", "") == "mission":
                self.planner.start_slots(self.t)
            return
        try:
            self.planner.sync_slots(getattr(state, "t", math.nan), pt,
                                    running=getattr(state, "phase", "") == "mission")
            self._plan_t_refused = False
        except (TypeError, ValueError) as exc:
            if not self._plan_t_refused:      # once, until a good one comes
                self.event("warning", f"refused the plan time in {state.name}'s state: {exc}")
            self._plan_t_refused = True

    def plan_time(self) -> float | None:
        """The fleet's plan time (s) this station flies at, for its bus state: a
        leader's mission time (paused while it holds), a follower's the time it flies
        its keyframed slots at (its leader's: passed on down a chain); None before."""
        if self.cfg.role == "leader":
            return getattr(self.planner, "plan_t", None)
        return self.planner.slot_time(self.t)

    def on_bus_command(self, t: float, command: str, seq: int = 0) -> None:
        """Fleet command: "land_all", "hold_all" or "resume"."""
        self.t = max(self.t, t)
        if seq <= self.fleet_cmd_seq:
            return
        self.fleet_cmd_seq = seq
        self.event("fleet", f"fleet command {command}")
        if command == "land_all":
            self._failsafe("fleet_land", "fleet command land_all", "land")
        elif command == "kill_all":
            self.kill("fleet command kill_all")
        elif command == "hold_all" and self.phase in ("takeoff", "mission"):
            self._failsafe("fleet_hold", "fleet command hold_all", "hold", hold_for=math.inf)
        elif command == "resume" and self.phase == "hold" and self.failsafe == "fleet command hold_all":
            self.failsafe = None
            if self.cfg.role == "leader" and getattr(self.planner, "t0", None) is not None:
                self.planner.t0 += self.t - self.phase_t      # the plan paused during the hold
            self._goto("mission", "fleet resume")

    def on_bus_heartbeat(self, t: float) -> None:
        self.bus_hb_t = t

    # ------------------------------------------------------------ actions
    def kill(self, why: str = "operator", t: float | None = None) -> None:
        """Motors off at once, in the air too: only ever on command, never a failsafe's
        own choice (a falling drone is the last resort, not a tier of its own)."""
        if t is not None:
            self.t = max(self.t, t)
        if self.phase in ("done", "aborted") and not self.armed:
            return
        self.killed = True
        self.failsafes.append((self.t, f"kill commanded ({why})", "kill"))
        self.event("failsafe", f"kill commanded ({why}): motors off")
        self._command(400, lambda: ml.kill(self.mav, self.cfg.sysid))
        if self.phase not in ("landing", "done", "aborted"):
            self._goto("landing", f"kill: {why}")

    def _failsafe(self, key: str, cause: str, action: str, hold_for: float | None = None) -> None:
        """Raise failsafe ``key`` (logged once while it lasts) and act: "hold", "land"
        or "log". A hold in the arming phase lands (nothing to hold yet)."""
        self._fs_seen.add(key)
        if key not in self._fs_active:
            self._fs_active[key] = self.t
            if action == "hold" and self.phase in ("landing", "done", "aborted"):
                action = "log"
            elif action == "hold" and self.phase == "arming":
                action = "land"
            self.failsafes.append((self.t, cause, action))
            text = _ACTION_TEXT[action]
            if action == "hold" and self.phase != "hold":
                hf = self.cfg.hold_time if hold_for is None else hold_for
                text += f", then landing in {hf:g} s" if math.isfinite(hf) else " until resumed"
            self.event("failsafe", f"{cause}: {text}")
        if action == "land" or (action == "hold" and self.phase == "arming"):
            self._land(cause)
        elif action == "hold":
            self._hold(cause, hold_for=hold_for, quiet=True)

    def _land(self, why: str) -> None:
        if self.phase in ("landing", "done", "aborted"):
            return
        if self.phase in ("connect", "preflight"):
            self._goto("aborted", why)
            return
        spot = None
        if self.phase in FLYING and self.own_fault is None and not self.killed and \
                self.own.fresh(self.t, self.cfg.mocap_timeout) and \
                (self.mode == "OFFBOARD" or self._failsafe_said(self.t) is not None):
            spot = self._clear_spot()
        if spot is None:
            self._goto("landing", why)
            self._send_land()
            return
        # Another vehicle sits below: slide to a clear spot first, then land (out of the
        # vehicle's own failsafe, once _landing has taken it back into OFFBOARD).
        self._land_spot = spot
        self._land_spot_t = self.t
        if self.mode == "OFFBOARD":
            self.shaper.set_target(self.t, spot, None, None, self.shaper.yaw)
        self._goto("landing", f"{why}; moving to a clear landing spot "
                              f"({spot[0]:+.2f}, {spot[1]:+.2f}) first")

    def _failsafe_said(self, t: float) -> str | None:
        """The vehicle's last STATUSTEXT of the last 3 s saying one of its failsafes
        acted (:func:`mavform.link.vehicle_failsafe`), or None."""
        said = [x for tt, x in self.statustext[-5:]
                if t - tt < 3.0 and ml.vehicle_failsafe(x) == "acted"]
        return said[-1] if said else None

    def _take_back(self, t: float) -> bool:
        """Landing at a clear spot while the vehicle's own failsafe flies it (Hold, or
        Land where it is, above another vehicle): take it back into OFFBOARD, as a
        ground station may. PX4 (``src/modules/commander/failsafe/framework.cpp``,
        ``FailsafeBase::getSelectedAction``; the stored copy read is of the 1.14-1.15
        era, not dated to release/1.15 exactly) lets a change of the
        user's mode take over from a failsafe's Hold, Return, Land or Descend
        (``actionAllowsUserTakeover``; offboard loss is ``failsafe.cpp``'s mode fallback,
        ``UserTakeoverAllowed::Always``, and clears by itself once setpoints stream
        again); the switch is accepted only if OFFBOARD can run (``modeCanRun``): the
        setpoints stream (COM_OF_LOSS_T) and, for position setpoints, the vehicle has a
        local position. So: stream a hold at the MOCAP position and ask for
        OFFBOARD (retried); once in, slide from here. True while taking it back;
        False when there is nothing to take back, or it was refused (a vehicle with
        no position, in Descend, cannot be flown anywhere) or took more than 5 s."""
        if self._takeback_t is not None and (self.mode == "OFFBOARD" or self._acks.get(176) == 0):
            # In (PX4 acknowledges DO_SET_MODE once switched; its HEARTBEAT follows).
            self._takeback_t, self.mode = None, "OFFBOARD"
            p = self.own.pos
            self._land_spot = (self._land_spot[0], self._land_spot[1], p[2])
            self._land_spot_t = t
            self.shaper.reset(p, yaw=self.own.yaw)
            self.shaper.set_target(t, self._land_spot, None, None, self.own.yaw)
            self.event("failsafe", "vehicle back in OFFBOARD: to the clear spot, then land")
            return False
        if self.mode == "OFFBOARD":
            return False
        if self._takeback_t is None:
            if not (self.armed and self._watch_link(t) and self._failsafe_said(t)):
                return False
            self._takeback_t = t
            self._acks.pop(176, None)
            self.event("failsafe", f"vehicle in {self.mode} (its own failsafe) above another "
                                   "vehicle: taking it back into OFFBOARD to land clear")
        refused = self._acks.get(176, 0) != 0
        if refused or t - self._takeback_t > 5.0:
            self._takeback_t = None
            self.event("warning", "could not take the vehicle back into OFFBOARD ("
                       + ("refused: no local position?" if refused else "no answer in 5 s")
                       + f"): its {self.mode} goes on")
            return False
        self._stream_hold()
        if t - self._takeback_t >= 0.1 and (self._pending is None or self._pending[0] != 176):
            self._command(176, lambda: ml.set_mode(self.mav, self.cfg.sysid, "OFFBOARD"))
        return True

    def _send_land(self) -> None:
        self._land_spot = self._takeback_t = None
        self._command(21, lambda: ml.land(self.mav, self.cfg.sysid))

    def _clear_spot(self):
        """Where to land: here, unless another body is below within ``min_separation +
        0.25`` m horizontally; then the nearest clear point inside the fence (at the
        current height). None = land here."""
        clear = self.cfg.min_separation + 0.25
        x, y, z = self.own.pos
        below = [tr.pos for bid, tr in self.others.items()
                 if bid not in self.other_faults and tr.fresh(self.t, self.cfg.other_timeout)
                 and tr.pos[2] > z + 0.1]
        if not below:
            return None
        px, py = x, y
        for _ in range(6):
            near = [(math.hypot(px - q[0], py - q[1]), q) for q in below
                    if math.hypot(px - q[0], py - q[1]) < clear - 1e-6]
            if not near:
                break
            d, q = min(near, key=lambda e: e[0])
            ux, uy = ((px - q[0]) / d, (py - q[1]) / d) if d > 1e-3 else (0.0, 1.0)
            px, py = q[0] + ux * (clear + 0.01), q[1] + uy * (clear + 0.01)
            c = self.fence.box.clamp((px, py, z)) if hasattr(self.fence, "box") else (px, py, z)
            px, py = c[0], c[1]
        if math.hypot(px - x, py - y) < 0.02:
            return None
        return (px, py, z)

    def _hold(self, why: str, hold_for: float | None = None, quiet: bool = False) -> None:
        if self.phase in ("hold", "landing", "done", "aborted"):
            return
        self.failsafe = why
        if not quiet:
            self.event("failsafe", f"{why}: holding")
        self._hold_until = self.t + (self.cfg.hold_time if hold_for is None else hold_for)
        p = self.own.pos if self.own.fresh(self.t, self.cfg.mocap_timeout) else self.shaper.p
        self.shaper.hold(self.t, p, self.shaper.yaw)
        self._goto("hold", why)

    # --------------------------------------------------------------- step
    def step(self, t: float) -> None:
        """One 50 Hz cycle."""
        self.t = t
        cfg = self.cfg
        if t - self._hb_out_t >= 1.0:
            ml.heartbeat(self.mav)
            self._hb_out_t = t
        if t - self._rtt_t >= 0.5:
            ts1 = int((t + self.clock_offset) * 1e9)
            if len(self._rtt_sent) >= 8:       # a silent link: forget the oldest
                self._rtt_sent.discard(min(self._rtt_sent))
            self._rtt_sent.add(ts1)
            self.mav.timesync_send(0, ts1)
            self._rtt_t = t
        self._retry()
        own_ok = self.own.fresh(t, cfg.mocap_timeout)
        link_ok = t - self.hb_t <= max(cfg.telemetry_timeout, 3.0)
        ph = self.phase

        # Failsafes common to the flying phases.
        self._fs_seen = set()
        if ph in _ARMING_FLYING:
            self._failsafes(t)
        elif ph == "landing":
            self._watch_link(t)
            self._check_bus(t)
        for k in [k for k in self._fs_active if k not in self._fs_seen]:
            del self._fs_active[k]
        ph = self.phase

        if ph == "connect":
            if link_ok:
                if not self._streams_set and cfg.streams == "station":
                    self._configure_streams()
                self._goto("preflight", f"vehicle {cfg.sysid} connected")
        elif ph == "preflight":
            self._send_origin(t)
            if own_ok and self.armable and link_ok:
                self._start = self.own.pos
                self.shaper.reset(self.own.pos, yaw=self.own.yaw)
                self._goto("arming")
        elif ph == "arming":
            self._stream_hold()
            age = t - self.phase_t
            if self.mode != "OFFBOARD":
                if age > 1.0 and (self._pending is None or self._pending[0] != 176):
                    self._command(176, lambda: ml.set_mode(self.mav, cfg.sysid, "OFFBOARD"))
            elif not self.armed:
                if self._pending is None or self._pending[0] != 400:
                    self._command(400, lambda: ml.arm(self.mav, cfg.sysid))
            else:
                x, y, _ = self._start
                self._takeoff_target = (x, y, -cfg.takeoff_height)
                self.shaper.set_target(t, self._takeoff_target, None, None, self.own.yaw)
                self._goto("takeoff")
            if age > 15.0:
                self._goto("aborted", "could not enter OFFBOARD and arm within 15 s")
        elif ph == "takeoff":
            self._fly_shaped(t)
            dz = self.own.pos[2] - self._takeoff_target[2]
            reached = abs(dz) < 0.05
            # A vehicle that settles short of the target (a mass error the plain LQR cannot
            # remove) still flies its mission, as the paper's follower did; say so.
            if not reached and abs(dz) < 0.4 and self._settled(t):
                self.event("warning", f"takeoff settled {dz * 100:+.0f} cm from the target height")
                reached = True
            if reached:
                self._mission_t0 = t
                if cfg.role == "leader":
                    self.planner = self._planning.WaypointPlanner(
                        cfg.plan, start=self.shaper.p, start_yaw=self.own.yaw, t0=t)
                self._goto("mission")
        elif ph == "mission":
            self._mission(t)
            self._watch_tracking(t)
        elif ph == "hold":
            self._fly_shaped(t)
            if t >= self._hold_until:
                self._land(f"{self.failsafe}: hold timed out")
        elif ph == "landing":
            self._landing(t)
        elif ph == "pilot":
            if link_ok and not self.armed:
                self._goto("done", "disarmed (flown by the pilot)")
        self._log_row(t)

    # ---------------------------------------------------------- failsafes
    def _watch_link(self, t: float) -> bool:
        """Vehicle telemetry fresh? Logs the loss once (and its return in on_mavlink)."""
        age = t - self.rx_t
        if age > self.cfg.telemetry_timeout:
            if not self._tel_lost:
                self._tel_lost = True
                if self.phase not in FLYING + ("arming",):
                    self.event("failsafe", f"vehicle telemetry lost ({age:.1f} s)")
            return False
        self._tel_lost = False
        return True

    def _failsafes(self, t: float) -> None:
        cfg = self.cfg
        ph = self.phase
        # Own body: untrusted -> land at once; unseen -> hold, then land.
        if self.own_fault is not None:
            self._failsafe("own_fault", f"own body {self.own_fault}", "land")
            return
        age = t - self.own.t_received
        if age > cfg.mocap_timeout:
            if age > cfg.mocap_land_after or ph == "arming":
                self._failsafe("own_lost", f"own body lost in MOCAP ({age:.2f} s)", "land")
                return
            self._failsafe("own_stale", f"own body not seen in MOCAP for {age:.2f} s", "hold")
        # A slow link: PX4 dates vision by its arrival (its timesync cannot converge
        # above 10 ms of round trip), so EKF2_EV_DELAY no longer covers the latency and
        # the vehicle's estimate lags: land before the flight depends on it.
        if self.link_rtt > cfg.max_link_rtt:
            self._failsafe("link_rtt", f"MAVLink round trip {self.link_rtt * 1e3:.0f} ms > "
                                       f"{cfg.max_link_rtt * 1e3:.0f} ms: vision reaches the "
                                       "vehicle later than EKF2_EV_DELAY covers", "land")
            return
        # The link to the vehicle.
        if not self._watch_link(t):
            self._failsafe("telemetry", f"vehicle telemetry lost ({t - self.rx_t:.1f} s)", "hold")
        # The vehicle's own failsafe said so (STATUSTEXT, faster than the 1 Hz HEARTBEAT).
        elif self._vehicle_fs_text is not None and ph in FLYING and not self.killed:
            self._failsafe("vehicle_fs", f"vehicle failsafe ({self._vehicle_fs_text})", "land")
            return
        # The vehicle left OFFBOARD: its own failsafe acted (it said so) -> land; else a
        # pilot or another ground station switched its mode: theirs now, no LAND over them.
        elif ph in FLYING and self.mode != "OFFBOARD" and not self.killed:
            said = self._failsafe_said(t)
            if said is None:
                self.event("pilot", f"vehicle switched to {self.mode} by a pilot or another "
                                    "ground station: this station stops commanding (MOCAP is "
                                    "still forwarded)")
                self._goto("pilot", f"vehicle in {self.mode}")
                return
            self._failsafe("vehicle_mode", f"vehicle left OFFBOARD ({self.mode}: {said})",
                           "land")
            return
        self._check_bus(t)
        # Other bodies seen before and lost now: the separation filter would be blind to
        # them (a follower's own leader is the planner's business: it holds its place).
        if cfg.on_other_lost == "hold" and ph in FLYING:
            for bid, tr in self.others.items():
                if cfg.role == "follower" and bid == cfg.leader_body:
                    continue
                if bid in self.other_faults:
                    self._failsafe(f"other_fault{bid}", f"body {bid} {self.other_faults[bid]}",
                                   "hold")
                elif math.isfinite(tr.t_received) and not tr.fresh(t, cfg.other_timeout):
                    self._failsafe(f"other_lost{bid}",
                                   f"body {bid} lost in MOCAP ({t - tr.t_received:.2f} s)", "hold")
        if cfg.role == "follower" and cfg.leader_body in self.other_faults and ph in FLYING:
            self._failsafe("leader_fault", f"leader body {self.other_faults[cfg.leader_body]}",
                           "hold")

    def _watch_tracking(self, t: float) -> None:
        """Say so (kind ``safety``) when the drone stays > 0.3 m off its setpoint for
        0.5 s: a push (a gust), a weak motor, a wrong mass -- the filters' margin shrinks."""
        sp = self.setpoint
        if sp is None or not self.own.fresh(t, self.cfg.mocap_timeout):
            return
        err = math.dist(sp[0], self.own.pos)
        if err <= 0.3:
            self._track_bad_t = None
            return
        if getattr(self, "_track_bad_t", None) is None:
            self._track_bad_t = t
        elif t - self._track_bad_t > 0.5 and t - getattr(self, "_track_said_t", -math.inf) > 5.0:
            self._track_said_t = t
            self.event("safety", f"tracking error {err:.2f} m for 0.5 s (external force? "
                                 "weak motor? wrong mass?)")

    def _check_bus(self, t: float) -> None:
        """The fleet heartbeat (dead-man timer): hold, then land (logged only when landing)."""
        cfg = self.cfg
        if cfg.bus_timeout is not None and self.bus_hb_t is not None and \
                t - self.bus_hb_t > cfg.bus_timeout:
            self._failsafe("bus", f"fleet heartbeat silent for {t - self.bus_hb_t:.1f} s "
                                  "(dead-man)", "hold")

    def _landing(self, t: float) -> None:
        """First to a clear spot, if one was chosen (the vehicle taken back from its own
        failsafe if need be); then done once the vehicle says it is disarmed; with its
        telemetry lost, once MOCAP shows the body on the floor and still for 3 s."""
        if self._land_spot is not None:
            own_ok = self.own.fresh(t, self.cfg.mocap_timeout) and self.own_fault is None
            if own_ok and self._take_back(t):
                return
            if not own_ok or self.mode != "OFFBOARD" or t - self._land_spot_t > 15.0:
                self.event("warning", "landing where it is (could not reach a clear spot)")
                if self.mode != "LAND":     # (the vehicle's own Land or Descend goes on)
                    self._send_land()
                self._land_spot = None
            else:
                self._fly_shaped(t)
                sp = self._land_spot
                if math.hypot(self.own.pos[0] - sp[0], self.own.pos[1] - sp[1]) < 0.08:
                    self._send_land()
            return
        # The vehicle is alive while its HEARTBEAT comes (any other message is no proof:
        # its last HEARTBEAT's "armed" would stand for ever).
        if self._watch_link(t) and t - self.hb_t <= max(self.cfg.telemetry_timeout, 3.0):
            self._floor_t = None
            if not self.armed and t - self.phase_t > 0.5:
                self._goto("done", "landed and disarmed")
            return
        tr = self.own
        if tr.fresh(t, 0.5) and self.own_fault is None and tr.pos[2] > -0.08:
            prev = getattr(self, "_floor_pos", None)
            if self._floor_t is None or prev is None or math.dist(prev, tr.pos) > 0.02:
                self._floor_t, self._floor_pos = t, tr.pos
            elif t - self._floor_t > 3.0:
                self._goto("done", "on the floor and still in MOCAP (vehicle telemetry lost)")
                return
        # Dead or gone (no HEARTBEAT) and not seen to rest on the floor: the landing ends.
        silent = t - max(self.hb_t, self.phase_t)
        if silent > self.cfg.landing_timeout:
            self._goto("aborted", f"landing: no HEARTBEAT from vehicle {self.cfg.sysid} for "
                                  f"{silent:.1f} s and MOCAP does not show it still on the "
                                  "floor (vehicle state unknown)")

    def _settled(self, t: float) -> bool:
        """Own height steady (within 1 cm) for the last 2 s."""
        z = self.own.pos[2]
        hist = getattr(self, "_z_hist", None)
        if hist is None or not hist or t - hist[-1][0] > 0.5:
            hist = self._z_hist = []
        hist.append((t, z))
        while hist and t - hist[0][0] > 2.0:
            hist.pop(0)
        zs = [h[1] for h in hist]
        return t - self.phase_t > 3.0 and len(zs) > 50 and max(zs) - min(zs) < 0.01

    def _send_origin(self, t: float) -> None:
        """Before arming: give the vehicle the room's geodetic origin (a MOCAP-only PX4
        has no global position without it, so Hold is not armable), and again every
        2 s while the vehicle is not armable (a lost datagram; PX4 sends no ACK). Never
        in flight: EKF2 would move its global frame under a flying vehicle."""
        if self.origin_sent and (self.armable or t - self._origin_t < 2.0
                                 or self.origin_sent >= 5):
            return
        ml.set_gps_global_origin(self.mav, self.cfg.sysid, self.cfg.origin)
        if not self.origin_sent:
            lat, lon, alt = self.cfg.origin
            self.event("link", f"global origin sent: {lat:.6f} {lon:.6f} {alt:.1f} m")
        self.origin_sent += 1
        self._origin_t = t

    def _configure_streams(self) -> None:
        """Ask for what the station uses, at the rates it uses; silence the rest."""
        mav, s = self.mav, self.cfg.sysid
        for msg_id, hz in ((32, 50.0), (1, 5.0), (245, 5.0)):
            ml.set_message_interval(mav, s, msg_id, 1e6 / hz)
        for msg_id in _SILENCED.values():
            ml.set_message_interval(mav, s, msg_id, -1)
        self._streams_set = True
        self._streams_t = self.t

    def _silence_again(self, t: float, kind: str) -> None:
        """A stream asked off still arrives more than 1 s after the request: that command
        was lost (SET_MESSAGE_INTERVAL is not retried; on a lossy radio one of the ten
        often is, and a forgotten 30 Hz ODOMETRY alone is 7 kB/s). Ask again, at most
        once a second per stream."""
        if not self._streams_set or t - self._streams_t < 1.0 or \
                t - self._silenced_t.get(kind, -math.inf) < 1.0:
            return
        self._silenced_t[kind] = t
        ml.set_message_interval(self.mav, self.cfg.sysid, _SILENCED[kind], -1)

    def _stream_hold(self) -> None:
        p = self.own.pos
        self._send_setpoint(p, None, None, self.own.yaw)

    def _fly_shaped(self, t: float) -> None:
        ref = self.shaper.step(t, 0.02)
        self._send_setpoint(ref.pos, ref.vel, ref.acc, ref.yaw, filtered=True)

    def _mission(self, t: float) -> None:
        cfg = self.cfg
        lead = self.link_lead()
        if cfg.role == "leader":
            now = self.planner.step(t)
            self.desired = now.pos
            # What the vehicle should fly when this setpoint reaches it: PX4 takes an
            # offboard setpoint when it arrives (src/modules/mavlink/mavlink_receiver.cpp
            # stamps setpoints with hrt_absolute_time(); only vision and odometry go
            # through timesync; read in an older copy, not release/1.15's position
            # handler: docs/px4-compat.md).
            sp = self.planner.at(t + lead) if lead > 0.0 else now
            self.shaper.set_target(t, sp.pos, sp.vel, sp.acc, sp.yaw, sp.yaw_rate)
            self._fly_shaped(t)
            if now.done:
                self._land("plan complete")
            return
        # Follower: the leader predicted to when the setpoint is flown.
        self.planner.latency = lead
        sp = self.planner.step(t)
        if sp.leader_lost:
            if self.failsafe is None:
                self._failsafe("leader_lost", "leader lost in MOCAP", "hold")
            return
        self.desired = sp.pos
        if cfg.follower_mode == "paper":
            # The paper's planner: the leader's last sample + offset, as it comes.
            self._send_setpoint(sp.pos, None, None, sp.yaw, filtered=True)
        else:
            self.shaper.set_target(t, sp.pos, sp.vel, sp.acc, sp.yaw, sp.yaw_rate)
            self._fly_shaped(t)
        self._watch_leader(t)

    def link_lead(self) -> float:
        """How far ahead (s) the setpoints are aimed: the link's one-way delay, half
        the measured MAVLink round trip (:attr:`link_rtt`; 0 until one is measured),
        at most half of ``max_link_rtt`` (beyond it the station lands anyway). A
        radio's latency would otherwise be a lag of the whole formation."""
        r = self.link_rtt
        if not math.isfinite(r) or r <= 0.0:
            return 0.0
        return 0.5 * min(r, self.cfg.max_link_rtt)

    def _watch_leader(self, t: float) -> None:
        """Land with the leader: by its bus state, or when MOCAP shows it back on the floor."""
        st = self.bus_states.get(self.cfg.leader_name)
        if st is not None and getattr(st, "phase", "") in ("landing", "done"):
            self._land(f"leader {st.name} is landing")
            return
        tr = self.others.get(self.cfg.leader_body)
        if tr is None or not tr.fresh(t, self.cfg.other_timeout):
            return
        if tr.pos[2] < -0.5:
            self._leader_was_up = True
        if self._leader_was_up and tr.pos[2] > -0.15:
            if self._leader_down_t is None:
                self._leader_down_t = t
            elif t - self._leader_down_t > 0.5:
                self._land("leader landed")
        else:
            self._leader_down_t = None

    def _send_setpoint(self, pos, vel, acc, yaw, filtered: bool = False) -> None:
        """Every flying setpoint passes the separation filter and the geofence."""
        cfg = self.cfg
        t = self.t
        if type(pos) is not tuple:
            pos = tuple(pos)
        if not math.isfinite(yaw):
            yaw = 0.0
        if filtered:
            sp = self._planning.Setpoint(
                pos, (vel if type(vel) is tuple else tuple(vel)) if vel is not None else _ZERO3,
                (acc if type(acc) is tuple else tuple(acc)) if acc is not None else _ZERO3, yaw)
            faults = self.other_faults
            tmo = cfg.other_timeout
            # tr.fresh(t, tmo), inlined
            others = {bid: tr.pos for bid, tr in self.others.items()
                      if t - tr.t_received <= tmo and bid not in faults}
            own = self.own
            if t - own.t_received <= cfg.mocap_timeout:
                sp = self.sep.apply(t, sp, own.pos, others)
                if self.barrier is not None:
                    sp = self.barrier.apply(t, sp, own.pos, others)
            sp = self.fence.apply(sp)
            if sp.avoiding:
                if t - self._avoid_t > 2.0:
                    self.event("safety", "separation filter active (another body near)")
                self._avoid_t = t
            pos, vel, acc = sp.pos, sp.vel, sp.acc
        self.setpoint = (pos, vel, acc, yaw)
        ml.position_target(self.mav, cfg.sysid, int((t + self.clock_offset) * 1000), pos, vel,
                           acc, yaw)
        self.setpoints_sent += 1

    def _log_row(self, t: float) -> None:
        if self.log is None:
            return
        row = {"t": t, "phase": self.phase, "mode": self.mode, "armed": self.armed,
               "mocap_t": self.own.t_capture if math.isfinite(self.own.t_capture) else None,
               "mocap_lat": self.last_latency, "mocap_n": self.mocap_frames,
               "own_ok": self.own.fresh(t, self.cfg.mocap_timeout)}
        row.update(zip(("own_x", "own_y", "own_z"), self.own.pos))
        row["own_yaw"] = self.own.yaw
        row["plan_t"] = self.plan_time()
        other = self.others.get(self.cfg.leader_body) if self.cfg.role == "follower" else None
        if other is None and self.others:
            other = next(iter(self.others.values()))
        if other is not None:
            row.update(zip(("other_x", "other_y", "other_z"), other.pos))
            row["other_ok"] = other.fresh(t, self.cfg.other_timeout)
        if self.desired is not None:
            row.update(zip(("des_x", "des_y", "des_z"), self.desired))
        if self.setpoint is not None:
            pos, vel, acc, yaw = self.setpoint
            row.update(zip(("sp_x", "sp_y", "sp_z"), pos))
            if vel is not None:
                row.update(zip(("sp_vx", "sp_vy", "sp_vz"), vel))
            if acc is not None:
                row.update(zip(("sp_ax", "sp_ay", "sp_az"), acc))
            row["sp_yaw"] = yaw
        row.update(zip(("tel_x", "tel_y", "tel_z"), self.tel_pos))
        row.update(zip(("tel_vx", "tel_vy", "tel_vz"), self.tel_vel))
        if hasattr(self, "truth"):
            row.update(zip(("true_x", "true_y", "true_z"), self.truth()))
        self.log.row(row)

    def bus_state(self, t: float):
        """This station's :class:`~mavform.bus.VehicleState` at ``t`` (its clock), for the
        fleet's bus: what every runner (the real-time station, the co-simulation)
        publishes. Its position is NaN until MOCAP has seen the vehicle (the bus refuses
        such a state)."""
        from mavform.bus import VehicleState

        yaw = self.own.yaw
        return VehicleState(
            name=self.cfg.name, sysid=self.cfg.sysid, t=t, pos=tuple(self.own.pos),
            yaw=yaw if math.isfinite(yaw) else 0.0, armed=self.armed, mode=self.mode,
            phase=self.phase, failsafe=self.failsafe, plan_t=self.plan_time())

    def state_summary(self) -> dict:
        """For the terminal and the logs."""
        return {"name": self.cfg.name, "sysid": self.cfg.sysid, "role": self.cfg.role,
                "phase": self.phase, "mode": self.mode, "armed": self.armed,
                "pos": self.own.pos, "yaw": self.own.yaw, "failsafe": self.failsafe,
                "vision_sent": self.vision_sent, "setpoints_sent": self.setpoints_sent,
                "latency_ms": self.last_latency * 1e3, "plan_t": self.plan_time(),
                "failsafes": [f"{t:.2f} {cause}: {action}" for t, cause, action in self.failsafes]}
