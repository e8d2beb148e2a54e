"""Telemetry messages built from the autopilot state, and the stream table (ids, default rates).

Every builder takes the autopilot and ``now`` (simulated seconds since boot) and returns a
pymavlink message; ``time_boot_ms`` is simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from mavcommon.quaternion import quaternion_from_euler
from sitl.core.autopilot import Autopilot, Mode
from sitl.protocol.codec import Message

#: ArduPlane 4.5.7 (official), as AUTOPILOT_VERSION.flight_sw_version encodes it.
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL

CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
)

_AUTO_MODES = frozenset({Mode.AUTO, Mode.RTL, Mode.LOITER, Mode.GUIDED, Mode.CIRCLE})


def _ms(now: float) -> int:
    return int(now * 1000.0) & 0xFFFFFFFF


def _cdeg(rad: float) -> int:
    return round(math.degrees(rad) * 100.0) % 36000


def _geodetic(ap: Autopilot) -> tuple[float, float, float]:
    m = ap.model
    return ap.origin.ned_to_geodetic(m.north_m, m.east_m, -m.up_m)


def base_mode(ap: Autopilot) -> int:
    """HEARTBEAT.base_mode as ArduPlane computes it."""
    bits: int = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.mode == Mode.MANUAL:
        bits |= mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    else:
        bits |= mav.MAV_MODE_FLAG_STABILIZE_ENABLED
    if ap.mode in _AUTO_MODES:
        bits |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if ap.armed:
        bits |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    return bits


def heartbeat(ap: Autopilot, now: float) -> Message:
    if ap.failsafe_active:
        state = mav.MAV_STATE_CRITICAL
    else:
        state = mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY
    return mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_FIXED_WING,
        mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode(ap),
        int(ap.mode),
        state,
        3,
    )


def sys_status(ap: Autopilot, now: float) -> Message:
    # As ArduPilot: the geofence bit is "healthy" (not breached) even with no fence enabled.
    health = _SENSORS | mav.MAV_SYS_STATUS_GEOFENCE
    return mav.MAVLink_sys_status_message(
        _SENSORS, _SENSORS, health, 150, 12600, 1000, 100, 0, 0, 0, 0, 0, 0
    )


def gps_raw_int(ap: Autopilot, now: float) -> Message:
    lat, lon, alt = _geodetic(ap)
    m = ap.model
    return mav.MAVLink_gps_raw_int_message(
        int(now * 1e6),
        mav.GPS_FIX_TYPE_3D_FIX,
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1000.0),
        80,
        120,
        round(m.groundspeed_mps * 100.0),
        _cdeg(m.course_rad),
        12,
    )


def attitude(ap: Autopilot, now: float) -> Message:
    m = ap.model
    return mav.MAVLink_attitude_message(
        _ms(now), m.roll_rad, m.pitch_rad, m.heading_rad, m.roll_rate_rps, 0.0, m.turn_rate_rps
    )


def attitude_quaternion(ap: Autopilot, now: float) -> Message:
    m = ap.model
    w, x, y, z = quaternion_from_euler(m.roll_rad, m.pitch_rad, m.heading_rad)
    return mav.MAVLink_attitude_quaternion_message(
        _ms(now), w, x, y, z, m.roll_rate_rps, 0.0, m.turn_rate_rps
    )


def local_position_ned(ap: Autopilot, now: float) -> Message:
    m = ap.model
    return mav.MAVLink_local_position_ned_message(
        _ms(now), m.north_m, m.east_m, -m.up_m, m.vel_n_mps, m.vel_e_mps, -m.climb_mps
    )


def global_position_int(ap: Autopilot, now: float) -> Message:
    lat, lon, alt = _geodetic(ap)
    m = ap.model
    return mav.MAVLink_global_position_int_message(
        _ms(now),
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1000.0),
        round(m.up_m * 1000.0),
        round(m.vel_n_mps * 100.0),
        round(m.vel_e_mps * 100.0),
        round(-m.climb_mps * 100.0),
        _cdeg(m.heading_rad),
    )


def mission_current(ap: Autopilot, now: float) -> Message:
    total = max(0, len(ap.mission) - 1)
    if total == 0:
        state = mav.MISSION_STATE_NO_MISSION
    elif ap.mission_complete:
        state = mav.MISSION_STATE_COMPLETE
    elif ap.mode == Mode.AUTO:
        state = mav.MISSION_STATE_ACTIVE
    else:
        state = mav.MISSION_STATE_PAUSED
    return mav.MAVLink_mission_current_message(
        ap.mission_current, total, state, 1 if ap.mode == Mode.AUTO else 0
    )


#: The largest float32: MAVLink's float fields cannot carry more.
FLOAT32_MAX = 3.4028234663852886e38


def _f32(value: float) -> float:
    """``value`` clamped to what a MAVLink float field can carry. A target a client placed
    near float32's limit (an altitude of 3.4e38 m, which MISSION_ITEM_INT's float z can
    hold) leaves an error just beyond it, and packing it raised OverflowError (fuzzing)."""
    return min(max(value, -FLOAT32_MAX), FLOAT32_MAX)


def nav_controller_output(ap: Autopilot, now: float) -> Message:
    n = ap.nav_info
    return mav.MAVLink_nav_controller_output_message(
        math.degrees(n.roll_cmd_rad),
        math.degrees(ap.model.pitch_rad),
        round(math.degrees(ap.model.course_rad)),
        round(math.degrees(n.target_bearing_rad)),
        min(65535, round(n.wp_dist_m)),
        _f32(n.alt_error_m),
        0.0,
        _f32(n.xtrack_error_m),
    )


def vfr_hud(ap: Autopilot, now: float) -> Message:
    m = ap.model
    _, _, alt = _geodetic(ap)
    return mav.MAVLink_vfr_hud_message(
        m.airspeed_mps,
        m.groundspeed_mps,
        round(math.degrees(m.heading_rad)) % 360,
        45,
        alt,
        m.climb_mps,
    )


def home_position(ap: Autopilot, now: float) -> Message:
    lat, lon, alt = ap.origin.ned_to_geodetic(0.0, 0.0, 0.0)
    return mav.MAVLink_home_position_message(
        round(lat * 1e7),
        round(lon * 1e7),
        round(alt * 1000.0),
        0.0,
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        int(now * 1e6),
    )


def extended_sys_state(ap: Autopilot, now: float) -> Message:
    return mav.MAVLink_extended_sys_state_message(
        mav.MAV_VTOL_STATE_UNDEFINED, mav.MAV_LANDED_STATE_IN_AIR
    )


def wind(ap: Autopilot, now: float) -> Message:
    m = ap.model
    speed = math.hypot(m.wind_n_mps, m.wind_e_mps)
    from_deg = math.degrees(math.atan2(-m.wind_e_mps, -m.wind_n_mps)) % 360.0 if speed else 0.0
    return mav.MAVLink_wind_message(from_deg, speed, 0.0)


def autopilot_version(ap: Autopilot, now: float) -> Message:
    return mav.MAVLink_autopilot_version_message(
        CAPABILITIES,
        FLIGHT_SW_VERSION,
        0,
        0,
        0,
        [0] * 8,
        [0] * 8,
        [0] * 8,
        0,
        0,
        0,
    )


Builder = Callable[[Autopilot, float], Message]


@dataclass(frozen=True, slots=True)
class Stream:
    """A streamable message: id, builder, default interval (None: only on request), group."""

    msg_id: int
    build: Builder
    default_interval_s: float | None
    group: int | None


#: Streams by message id. Groups are the MAV_DATA_STREAM ids ArduPilot files them under.
STREAMS: dict[int, Stream] = {
    s.msg_id: s
    for s in (
        Stream(mav.MAVLINK_MSG_ID_HEARTBEAT, heartbeat, 1.0, None),
        Stream(mav.MAVLINK_MSG_ID_SYS_STATUS, sys_status, 1.0, mav.MAV_DATA_STREAM_EXTENDED_STATUS),
        Stream(
            mav.MAVLINK_MSG_ID_GPS_RAW_INT, gps_raw_int, 0.5, mav.MAV_DATA_STREAM_EXTENDED_STATUS
        ),
        Stream(mav.MAVLINK_MSG_ID_ATTITUDE, attitude, 0.1, mav.MAV_DATA_STREAM_EXTRA1),
        Stream(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, attitude_quaternion, None, None),
        Stream(
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            local_position_ned,
            0.1,
            mav.MAV_DATA_STREAM_POSITION,
        ),
        Stream(
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            global_position_int,
            0.1,
            mav.MAV_DATA_STREAM_POSITION,
        ),
        Stream(
            mav.MAVLINK_MSG_ID_MISSION_CURRENT,
            mission_current,
            1.0,
            mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        ),
        Stream(
            mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
            nav_controller_output,
            0.5,
            mav.MAV_DATA_STREAM_EXTENDED_STATUS,
        ),
        Stream(mav.MAVLINK_MSG_ID_VFR_HUD, vfr_hud, 0.1, mav.MAV_DATA_STREAM_EXTRA2),
        Stream(mav.MAVLINK_MSG_ID_HOME_POSITION, home_position, 5.0, None),
        Stream(
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
            extended_sys_state,
            1.0,
            mav.MAV_DATA_STREAM_EXTRA3,
        ),
        Stream(mav.MAVLINK_MSG_ID_WIND, wind, None, mav.MAV_DATA_STREAM_EXTRA3),
    )
}

#: Messages MAV_CMD_REQUEST_MESSAGE can ask for once, beyond the streams.
ONE_SHOT: dict[int, Builder] = {mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version}
