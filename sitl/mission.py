"""Missions: the items a vehicle flies in AUTO.MISSION, and the MAVLink mission protocol.

PX4 (``mavlink/mavlink_mission.cpp``) takes a mission upload as MISSION_COUNT, then
asks for every item in turn with MISSION_REQUEST_INT (MISSION_REQUEST to a client
that sent MISSION_ITEM), and ends with MISSION_ACK ACCEPTED; a download is the same
in reverse (MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST(_INT) ->
MISSION_ITEM_INT, the client ends it with its MISSION_ACK); MISSION_COUNT 0 and
MISSION_CLEAR_ALL clear the mission. Only plain missions (type 0) are stored; fence
and rally uploads are acknowledged and dropped.

:class:`Upload` is the receiving side's state (no I/O): the autopilot feeds it
messages and sends what it returns. The vehicle flies the stored
:class:`MissionItem` list (``sitl.commander.vehicle``: NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND,
NAV_RETURN_TO_LAUNCH, NAV_LOITER_TIME; other commands are passed over at once, as
PX4 does with DO_ items it has nothing to do for).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

NAV_WAYPOINT, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF = 16, 19, 20, 21, 22
NAV_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND,
                          NAV_TAKEOFF})
#: Frames whose x/y are latitude/longitude (1e7 deg in MISSION_ITEM_INT) and whose z is
#: AMSL (0, 5) or relative to home (3, 6).
GLOBAL_FRAMES = frozenset({0, 3, 5, 6})
RELATIVE_FRAMES = frozenset({3, 6})
MAX_ITEMS = 500
TIMEOUT = 5.0          # s: an upload that stalls this long is dropped (PX4's protocol timeout)


@dataclass(frozen=True)
class MissionItem:
    """One item as uploaded (MISSION_ITEM_INT fields; lat/lon in degrees)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    z: float
    autocontinue: int = 1


def item_from_message(m, is_int: bool) -> MissionItem:
    """A :class:`MissionItem` from MISSION_ITEM_INT (``is_int``) or MISSION_ITEM."""
    x, y = float(m.x), float(m.y)
    if is_int and m.frame in GLOBAL_FRAMES:
        x, y = x / 1e7, y / 1e7
    return MissionItem(int(m.seq), int(m.frame), int(m.command), float(m.param1),
                       float(m.param2), float(m.param3), float(m.param4), x, y, float(m.z),
                       int(m.autocontinue))


def check_item(item: MissionItem) -> str:
    """Why ``item`` cannot be flown ('' if it can): PX4's MAV_MISSION_* reasons."""
    if item.command in NAV_COMMANDS and item.command not in (NAV_RETURN_TO_LAUNCH,):
        if item.frame not in GLOBAL_FRAMES and item.frame != 1:
            return "unsupported frame"
        vals = (item.x, item.y, item.z)
        if not all(math.isfinite(v) for v in vals):
            return "invalid position"
        if item.frame in GLOBAL_FRAMES and not (-90.0 <= item.x <= 90.0
                                                and -180.0 <= item.y <= 180.0):
            return "invalid latitude/longitude"
    return ""


class Upload:
    """One mission upload in progress, from MISSION_COUNT to the MISSION_ACK."""

    def __init__(self, t: float, peer: tuple[int, int], count: int, use_int: bool = True):
        self.peer = peer
        self.count = int(count)
        self.items: list[MissionItem] = []
        self.t = t
        self.use_int = use_int

    @property
    def next_seq(self) -> int:
        return len(self.items)

    def expired(self, t: float) -> bool:
        return t - self.t > TIMEOUT

    def take(self, t: float, item: MissionItem) -> bool:
        """Store ``item`` if it is the one asked for (others are ignored, as PX4 does);
        True when it was taken."""
        if item.seq != self.next_seq:
            return False
        self.items.append(item)
        self.t = t
        return True

    @property
    def done(self) -> bool:
        return len(self.items) >= self.count
