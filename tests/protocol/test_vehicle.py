from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol.errors import UnknownModeError
from gcs_guidance.protocol.vehicle import (
    ArmedChanged,
    MissionCurrentChanged,
    ModeChanged,
    StatusTextReceived,
    VehicleFound,
    VehicleRebooted,
    VehicleTracker,
    mode_name,
    mode_number,
)
from tests.protocol.helpers import heartbeat, through_wire


def hb(sysid: int = 1, compid: int = 1, **kw: object) -> object:
    return through_wire(heartbeat(**kw), sysid, compid)  # type: ignore[arg-type]


def test_mode_table() -> None:
    assert [mode_name(n) for n in (0, 1, 5, 10, 11, 12, 15)] == [
        "MANUAL",
        "CIRCLE",
        "FBWA",
        "AUTO",
        "RTL",
        "LOITER",
        "GUIDED",
    ]
    assert mode_number("guided") == 15 and mode_number("AUTO") == 10
    assert mode_name(99) == "MODE(99)"
    with pytest.raises(UnknownModeError, match="'HOVER'"):
        mode_number("HOVER")


def test_locks_on_first_autopilot_heartbeat_skipping_gcs_and_peripherals() -> None:
    tr = VehicleTracker()
    gcs = through_wire(
        heartbeat(mav_type=mavlink2.MAV_TYPE_GCS, autopilot=mavlink2.MAV_AUTOPILOT_INVALID),
        255,
        190,
    )
    gimbal = through_wire(
        heartbeat(mav_type=mavlink2.MAV_TYPE_GIMBAL, autopilot=mavlink2.MAV_AUTOPILOT_INVALID),
        1,
        154,
    )
    assert tr.on_message(gcs, 0.0) == []
    assert tr.on_message(gimbal, 0.1) == []
    assert tr.state is None
    events = tr.on_message(hb(custom_mode=10, armed=True), 0.2)
    assert events == [
        VehicleFound(1, 1, mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA),
        ModeChanged(None, "AUTO", 10),
        ArmedChanged(True),
    ]
    st = tr.state
    assert st is not None
    assert (st.sysid, st.compid, st.mode_name, st.armed) == (1, 1, "AUTO", True)
    assert st.last_heartbeat_wall_s == 0.2
    # a second vehicle is ignored
    assert tr.on_message(hb(sysid=2, custom_mode=15), 0.3) == []
    assert tr.state is not None and tr.state.mode_name == "AUTO"
    assert tr.stats.ignored_other_vehicle == 1
    assert tr.stats.ignored_before_lock == 2


def test_target_system_selects_vehicle() -> None:
    tr = VehicleTracker(target_system=7)
    assert tr.on_message(hb(sysid=1), 0.0) == []
    assert tr.on_message(hb(sysid=7), 0.1)[0] == VehicleFound(
        7, 1, mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    )
    assert tr.sysid == 7


def test_telemetry_updates_with_units() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(custom_mode=10), 0.0)
    gpi = mavlink2.MAVLink_global_position_int_message(
        12_345, -353_632_621, 1_491_652_374, 584_070, 100_000, 1_500, -250, 30, 9_000
    )
    att = mavlink2.MAVLink_attitude_message(12_400, 0.3, -0.05, 1.2, 0.01, 0.02, 0.03)
    hud = mavlink2.MAVLink_vfr_hud_message(21.5, 22.0, 90, 55, 584.0, -0.3)
    cur = mavlink2.MAVLink_mission_current_message(3, 7)
    lpn = mavlink2.MAVLink_local_position_ned_message(12_500, 10.0, -20.0, -100.0, 15.0, -2.5, 0.3)
    sys_status = mavlink2.MAVLink_sys_status_message(
        0, 0, 0x2F, 500, 12_600, 1000, 87, 0, 0, 0, 0, 0, 0
    )
    events = []
    for i, m in enumerate((gpi, att, hud, cur, lpn, sys_status)):
        events += tr.on_message(through_wire(m), 1.0 + i)
    st = tr.state
    assert st is not None
    assert st.lat_deg == pytest.approx(-35.3632621)
    assert st.lon_deg == pytest.approx(149.1652374)
    assert st.alt_amsl_m == pytest.approx(584.07)
    assert st.relative_alt_m == pytest.approx(100.0)
    assert st.vel_ned_mps == pytest.approx((15.0, -2.5, 0.3))
    assert st.heading_rad == pytest.approx(math.radians(90.0))
    assert st.position_time_boot_s == pytest.approx(12.345)
    assert (st.roll_rad, st.pitch_rad, st.yaw_rad) == pytest.approx((0.3, -0.05, 1.2))
    assert st.attitude_time_boot_s == pytest.approx(12.4)
    assert (st.airspeed_mps, st.groundspeed_mps, st.throttle_pct) == pytest.approx((21.5, 22.0, 55))
    assert st.climb_rate_mps == pytest.approx(-0.3)
    assert (st.mission_seq, st.mission_total) == (3, 7)
    assert st.pos_ned_m == pytest.approx((10.0, -20.0, -100.0))
    assert st.local_vel_ned_mps == pytest.approx((15.0, -2.5, 0.3))
    assert st.battery_voltage_v == pytest.approx(12.6)
    assert st.battery_remaining_pct == 87
    assert st.time_boot_s == pytest.approx(12.5)
    assert st.last_message_wall_s == 6.0
    assert events == [MissionCurrentChanged(None, 3)]
    assert st.has_position and st.has_attitude


def test_home_position() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(), 0.0)
    home = mavlink2.MAVLink_home_position_message(
        -353_632_621, 1_491_652_374, 584_000, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
    )
    tr.on_message(through_wire(home), 0.1)
    st = tr.state
    assert st is not None
    assert (st.home_lat_deg, st.home_lon_deg, st.home_alt_amsl_m) == pytest.approx(
        (-35.3632621, 149.1652374, 584.0)
    )


def test_mode_armed_and_mission_events() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(custom_mode=10, armed=False), 0.0)
    assert tr.on_message(hb(custom_mode=15, armed=True), 1.0) == [
        ModeChanged("AUTO", "GUIDED", 15),
        ArmedChanged(True),
    ]
    assert tr.on_message(hb(custom_mode=15, armed=True), 2.0) == []
    assert tr.on_message(through_wire(mavlink2.MAVLink_mission_current_message(2)), 2.1) == [
        MissionCurrentChanged(None, 2)
    ]
    assert tr.on_message(through_wire(mavlink2.MAVLink_mission_current_message(2)), 2.2) == []
    st = tr.state
    assert st is not None and st.last_heartbeat_wall_s == 2.0


def test_unknown_heading_and_battery() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(), 0.0)
    tr.on_message(
        through_wire(mavlink2.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 65535)),
        0.1,
    )
    tr.on_message(
        through_wire(
            mavlink2.MAVLink_sys_status_message(0, 0, 0, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0)
        ),
        0.2,
    )
    st = tr.state
    assert st is not None
    assert st.heading_rad is None and st.battery_voltage_v is None
    assert st.battery_remaining_pct is None


def test_statustext_bounded_and_from_any_component() -> None:
    tr = VehicleTracker(statustext_limit=3)
    tr.on_message(hb(), 0.0)
    for i in range(5):
        msg = mavlink2.MAVLink_statustext_message(
            mavlink2.MAV_SEVERITY_WARNING, f"msg {i}".encode()
        )
        ev = tr.on_message(through_wire(msg, 1, 1 if i % 2 else 100), float(i))
        assert isinstance(ev[0], StatusTextReceived) and ev[0].status.text == f"msg {i}"
    texts = tr.statustexts
    assert [t.text for t in texts] == ["msg 2", "msg 3", "msg 4"]
    assert texts[0].severity_name == "MAV_SEVERITY_WARNING"
    # but not from another system
    other = mavlink2.MAVLink_statustext_message(0, b"not ours")
    assert tr.on_message(through_wire(other, 9, 1), 9.0) == []


def test_telemetry_from_other_component_ignored() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(), 0.0)
    att = mavlink2.MAVLink_attitude_message(1, 0.5, 0, 0, 0, 0, 0)
    tr.on_message(through_wire(att, 1, 191), 0.1)
    st = tr.state
    assert st is not None and st.roll_rad is None


def test_reboot_detected_from_vehicle_time() -> None:
    tr = VehicleTracker()
    tr.on_message(hb(), 0.0)
    tr.on_message(through_wire(mavlink2.MAVLink_attitude_message(100_000, 0, 0, 0, 0, 0, 0)), 1)
    # a slightly older sample (reordering) is not a reboot and does not rewind time
    assert (
        tr.on_message(through_wire(mavlink2.MAVLink_attitude_message(99_500, 0, 0, 0, 0, 0, 0)), 2)
        == []
    )
    st = tr.state
    assert st is not None and st.time_boot_s == pytest.approx(100.0)
    ev = tr.on_message(through_wire(mavlink2.MAVLink_attitude_message(2_000, 0, 0, 0, 0, 0, 0)), 3)
    assert ev == [VehicleRebooted(100.0, 2.0)]
    st = tr.state
    assert st is not None and st.time_boot_s == pytest.approx(2.0)


def test_is_vehicle_heartbeat() -> None:
    tr = VehicleTracker()
    first = hb()
    assert not tr.is_vehicle_heartbeat(first)
    tr.on_message(first, 0.0)
    assert tr.is_vehicle_heartbeat(hb())
    assert not tr.is_vehicle_heartbeat(hb(sysid=2))
