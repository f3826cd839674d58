"""The boundary between a simulated vehicle's firmware and its MAVLink face.

:mod:`sitl.commander.vehicle` implements :class:`VehicleAPI` (physics, sensors, estimator,
commander, controllers); :mod:`sitl.autopilot` translates MAVLink to these calls
and the :class:`VehicleStatus` snapshot back to telemetry. Neither side does I/O:
time ``t`` is the vehicle's clock in seconds since boot.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from sitl.params import ParamStore

from mavform.core.px4modes import AutoSub, MainMode  # noqa: F401  (PX4's mode numbers, one table)
from mavform.link import DEFAULT_ORIGIN as PX4_SITL_ORIGIN

NAN = float("nan")


class Result(IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(IntEnum):
    """MAV_SEVERITY for STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(slots=True)
class PositionSetpoint:
    """An offboard trajectory setpoint, NED. NaN in a field = not controlled.

    Attributes
    ----------
    pos : (3,) m;  vel : (3,) m/s;  acc : (3,) m/s^2
    yaw : rad;  yaw_rate : rad/s
    """

    pos: tuple = (NAN, NAN, NAN)
    vel: tuple = (NAN, NAN, NAN)
    acc: tuple = (NAN, NAN, NAN)
    yaw: float = NAN
    yaw_rate: float = NAN


@dataclass(slots=True)
class RateSetpoint:
    """Body rates (rad/s, FRD) and normalised collective thrust in [0, 1]."""

    rates: tuple = (0.0, 0.0, 0.0)
    thrust: float = 0.0


@dataclass(slots=True)
class ActuatorSetpoint:
    """Direct motor commands, normalised to [0, 1] (mu / mu_max), motors 1..4."""

    motors: tuple = (0.0, 0.0, 0.0, 0.0)


@dataclass(slots=True)
class VisionMeasurement:
    """External-vision pose (VISION_POSITION_ESTIMATE / ODOMETRY), NED.

    Attributes
    ----------
    t_sample : float
        When the pose was captured, on the vehicle's clock (s).
    pos : (3,) m
    quat : (4,) body-to-NED (w, x, y, z), or None when the message had no usable attitude
    pos_var : (3,) m^2, NaN = unknown;  att_var : (3,) rad^2, NaN = unknown
    reset_counter : int
    """

    t_sample: float
    pos: tuple
    quat: tuple | None = None
    pos_var: tuple = (NAN, NAN, NAN)
    att_var: tuple = (NAN, NAN, NAN)
    reset_counter: int = 0


@dataclass(slots=True)
class VehicleStatus:
    """Everything telemetry reports, as one snapshot at time ``t``."""

    t: float = 0.0
    armed: bool = False
    main_mode: int = MainMode.POSCTL
    sub_mode: int = 0
    system_status: int = 3            # MAV_STATE: 3 standby, 4 active, 5 critical
    landed_state: int = LandedState.ON_GROUND
    failsafe: bool = False
    # Estimate (what the vehicle believes), NED.
    pos: tuple = (0.0, 0.0, 0.0)
    vel: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    euler: tuple = (0.0, 0.0, 0.0)     # yaw, pitch, roll (rad)
    rates: tuple = (0.0, 0.0, 0.0)     # body rates (rad/s)
    pos_valid: bool = False
    att_valid: bool = True
    # Last IMU sample (body FRD): gyro rad/s, accel m/s^2.
    gyro: tuple = (0.0, 0.0, 0.0)
    accel: tuple = (0.0, 0.0, -9.81)
    # Battery.
    battery_voltage: float = 16.8     # V
    battery_current: float = 0.0      # A
    battery_remaining: float = 1.0    # fraction
    battery_consumed_mah: float = 0.0
    # What the position controller is tracking (POSITION_TARGET_LOCAL_NED).
    target: PositionSetpoint = field(default_factory=PositionSetpoint)
    # Home, local NED (m), and the geodetic origin of the local frame: lat, lon (deg),
    # alt (m AMSL), or None while the estimator has none (a MOCAP-only PX4 before
    # SET_GPS_GLOBAL_ORIGIN): then there is no global position and no home position.
    home: tuple = (0.0, 0.0, 0.0)
    origin: tuple | None = PX4_SITL_ORIGIN
    # A GPS receiver on board (PX4 SITL's simulated GPS); False for a MOCAP-only vehicle,
    # which then sends no GPS_RAW_INT and no GPS health bit.
    gps: bool = True
    # Last motor commands (0..200) for ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW.
    motors: tuple = (0, 0, 0, 0)
    # Capabilities the commander knows: sensors present and healthy.
    sensors_healthy: bool = True
    crashed: bool = False


class VehicleAPI(Protocol):
    """What the MAVLink face may ask of a vehicle.

    Commands return (result, reason); a refusal's reason is sent as STATUSTEXT.
    ``pop_events`` hands over what the vehicle wants said (failsafes, crashes)
    since the last call, as (MAV_SEVERITY, text).
    """

    sysid: int
    params: "ParamStore"

    def status(self) -> VehicleStatus: ...

    def arm(self, t: float, force: bool = False) -> tuple[Result, str]: ...

    def disarm(self, t: float, force: bool = False) -> tuple[Result, str]: ...

    def takeoff(self, t: float, altitude: float | None = None) -> tuple[Result, str]: ...

    def land(self, t: float) -> tuple[Result, str]: ...

    def set_mode(self, t: float, main: int, sub: int) -> tuple[Result, str]: ...

    def offboard_position(self, t: float, sp: PositionSetpoint) -> None: ...

    def offboard_rates(self, t: float, sp: RateSetpoint) -> None: ...

    def offboard_actuators(self, t: float, sp: ActuatorSetpoint) -> None: ...

    def vision(self, t: float, meas: VisionMeasurement) -> None: ...

    def pop_events(self) -> list[tuple[int, str]]: ...
