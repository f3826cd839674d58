"""What the vehicle says it is: MAVLink type, autopilot, component id, mode flags, version."""

from pymavlink.dialects.v20 import common as _M

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
COMPID = 1  # MAV_COMP_ID_AUTOPILOT1

# MAV_MODE_FLAG bits used by PX4's HEARTBEAT stream.
_F_CUSTOM = 1
_F_AUTO = 4
_F_GUIDED = 8
_F_STABILIZE = 16
_F_HIL = 32
_F_MANUAL = 64
_F_ARMED = 128

#: PX4's AUTOPILOT_VERSION capabilities (58607) without MAVLink FTP (32).
PX4_CAPABILITIES = 58607 & ~_M.MAV_PROTOCOL_CAPABILITY_FTP
#: 1.15.0, FIRMWARE_VERSION_TYPE_OFFICIAL (255).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
