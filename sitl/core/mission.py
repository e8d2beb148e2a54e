"""Mission items as MAVLink MISSION_ITEM_INT carries them, and their conversion to local NED.

Constants are the MAVLink enum values, taken from the pymavlink dialect (``mavcommon``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

from mavcommon.codec import mavlink

# MAV_FRAME
FRAME_GLOBAL: int = mavlink.MAV_FRAME_GLOBAL
FRAME_MISSION: int = mavlink.MAV_FRAME_MISSION
FRAME_GLOBAL_RELATIVE_ALT: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
FRAME_GLOBAL_INT: int = mavlink.MAV_FRAME_GLOBAL_INT
FRAME_GLOBAL_RELATIVE_ALT_INT: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
FRAME_GLOBAL_TERRAIN_ALT: int = mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT
FRAME_GLOBAL_TERRAIN_ALT_INT: int = mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT

ABSOLUTE_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})
RELATIVE_FRAMES = frozenset(
    {
        FRAME_GLOBAL_RELATIVE_ALT,
        FRAME_GLOBAL_RELATIVE_ALT_INT,
        # Terrain is flat at the home altitude in this world, so terrain = relative.
        FRAME_GLOBAL_TERRAIN_ALT,
        FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
POSITION_FRAMES = ABSOLUTE_FRAMES | RELATIVE_FRAMES

# MAV_CMD
CMD_NAV_WAYPOINT: int = mavlink.MAV_CMD_NAV_WAYPOINT
CMD_NAV_LOITER_UNLIM: int = mavlink.MAV_CMD_NAV_LOITER_UNLIM
CMD_NAV_LOITER_TURNS: int = mavlink.MAV_CMD_NAV_LOITER_TURNS
CMD_NAV_LOITER_TIME: int = mavlink.MAV_CMD_NAV_LOITER_TIME
CMD_NAV_RETURN_TO_LAUNCH: int = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
CMD_NAV_LAND: int = mavlink.MAV_CMD_NAV_LAND
CMD_NAV_TAKEOFF: int = mavlink.MAV_CMD_NAV_TAKEOFF
CMD_NAV_SPLINE_WAYPOINT: int = mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT
CMD_DO_JUMP: int = mavlink.MAV_CMD_DO_JUMP

#: NAV commands flown as "go to the point".
WAYPOINT_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_TAKEOFF, CMD_NAV_SPLINE_WAYPOINT})
#: NAV commands that go to the point and then orbit it.
LOITER_COMMANDS = frozenset(
    {CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS, CMD_NAV_LOITER_TIME, CMD_NAV_LAND}
)
NAV_COMMANDS = WAYPOINT_COMMANDS | LOITER_COMMANDS | {CMD_NAV_RETURN_TO_LAUNCH}

# MAV_MISSION_TYPE
MISSION_TYPE_MISSION: int = mavlink.MAV_MISSION_TYPE_MISSION


class Geodesy(Protocol):
    """What the mission needs of a geodetic origin (``virtual_obstacles.geodesy.Origin``)."""

    @property
    def alt_m(self) -> float: ...

    def ned_to_geodetic(
        self, north_m: float, east_m: float, down_m: float
    ) -> tuple[float, float, float]: ...

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float
    ) -> tuple[float, float, float]: ...


@dataclass(frozen=True, slots=True)
class StoredItem:
    """One MISSION_ITEM_INT: x/y are latitude/longitude in degE7, z the altitude in metres."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    def with_seq(self, seq: int) -> StoredItem:
        """The same item renumbered."""
        return replace(self, seq=seq)

    @property
    def has_position(self) -> bool:
        """True when x/y/z are a location (a global frame)."""
        return self.frame in POSITION_FRAMES

    def to_ned(self, origin: Geodesy) -> tuple[float, float, float]:
        """Location as NED metres from the origin (home at ground level)."""
        lat, lon = self.x * 1e-7, self.y * 1e-7
        if self.frame in ABSOLUTE_FRAMES:
            return origin.geodetic_to_ned(lat, lon, self.z)
        n, e, _ = origin.geodetic_to_ned(lat, lon, origin.alt_m)
        return (n, e, -self.z)


def home_item(origin: Geodesy) -> StoredItem:
    """Mission item 0: home, at the origin, altitude AMSL (ArduPilot convention)."""
    lat, lon, alt = origin.ned_to_geodetic(0.0, 0.0, 0.0)
    return StoredItem(
        seq=0,
        frame=FRAME_GLOBAL,
        command=CMD_NAV_WAYPOINT,
        x=round(lat * 1e7),
        y=round(lon * 1e7),
        z=alt,
    )


def waypoint_item(seq: int, pos_ned: tuple[float, float, float], origin: Geodesy) -> StoredItem:
    """A NAV_WAYPOINT at ``pos_ned``, altitude relative to home (frame GLOBAL_RELATIVE_ALT)."""
    lat, lon, _ = origin.ned_to_geodetic(pos_ned[0], pos_ned[1], pos_ned[2])
    return StoredItem(
        seq=seq,
        frame=FRAME_GLOBAL_RELATIVE_ALT,
        command=CMD_NAV_WAYPOINT,
        x=round(lat * 1e7),
        y=round(lon * 1e7),
        z=-pos_ned[2],
    )
