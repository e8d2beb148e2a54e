from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol.errors import UnknownModeError
from gcs_guidance.protocol.vehicle import (
    ArmedChanged,
    MissionCurrentChanged,
    ModeChanged,
    SampleDropped,
    StatusTextReceived,
    VehicleFound,
    VehicleRebooted,
    VehicleView,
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
    tr = VehicleView()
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
    tr = VehicleView(target_system=7)
    assert tr.on_message(hb(sysid=1), 0.0) == []
    assert tr.on_message(hb(sysid=7), 0.1)[0] == VehicleFound(
        7, 1, mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
    )
    assert tr.sysid == 7


def test_telemetry_updates_with_units() -> None:
    tr = VehicleView()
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
    tr = VehicleView()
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
    tr = VehicleView()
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
    tr = VehicleView()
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
    tr = VehicleView(statustext_limit=3)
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
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    att = mavlink2.MAVLink_attitude_message(1, 0.5, 0, 0, 0, 0, 0)
    tr.on_message(through_wire(att, 1, 191), 0.1)
    st = tr.state
    assert st is not None and st.roll_rad is None


def _att(ms: int) -> object:
    return through_wire(mavlink2.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0))


def test_reboot_detected_from_vehicle_time() -> None:
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    tr.on_message(_att(100_000), 1)
    # a slightly older sample (reordering) is not a reboot and does not rewind time
    assert tr.on_message(_att(99_500), 2) == []
    st = tr.state
    assert st is not None and st.time_boot_s == pytest.approx(100.0)
    # The new timeline is believed on the third message in a row that agrees with it.
    assert tr.on_message(_att(2_000), 3) == [SampleDropped("ATTITUDE", "time", 1)]
    assert tr.on_message(_att(2_100), 3.1) == [SampleDropped("ATTITUDE", "time", 2)]
    assert tr.on_message(_att(2_200), 3.2) == [VehicleRebooted(100.0, 2.2)]
    st = tr.state
    assert st is not None and st.time_boot_s == pytest.approx(2.2)
    assert tr.stats.reboots == 1 and tr.stats.implausible_time == 2


@pytest.mark.parametrize("bad_ms", [0, 0xFFFFFFFF, 1_000])
def test_one_bad_timestamp_is_dropped_not_a_reboot(bad_ms: int) -> None:
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    wall = 0.0
    for i in range(200):  # 40 Hz with one bad time in every 20
        wall += 0.025
        ms = bad_ms if i % 20 == 19 else 136_000 + 25 * i
        for ev in tr.on_message(_att(ms), wall):
            assert not isinstance(ev, VehicleRebooted)
    assert tr.stats.reboots == 0 and tr.stats.implausible_time == 10
    st = tr.state
    assert st is not None and st.time_boot_s == pytest.approx(136.0 + 0.025 * 198)


def test_unknown_mode_believed_only_when_seen_consistently() -> None:
    tr = VehicleView()
    tr.on_message(hb(custom_mode=15), 0.0)
    # one heartbeat with custom_mode 99: dropped, the vehicle is still in GUIDED
    assert tr.on_message(hb(custom_mode=99), 1.0) == [SampleDropped("HEARTBEAT", "mode", 1)]
    assert tr.on_message(hb(custom_mode=15), 2.0) == []
    st = tr.state
    assert st is not None and st.mode_name == "GUIDED" and tr.stats.implausible_mode == 1
    # three in a row: a mode this table does not know, believed
    tr.on_message(hb(custom_mode=99), 3.0)
    tr.on_message(hb(custom_mode=99), 4.0)
    assert tr.on_message(hb(custom_mode=99), 5.0) == [ModeChanged("GUIDED", "MODE(99)", 99)]
    # a known mode (the pilot's RTL) takes effect at once
    assert tr.on_message(hb(custom_mode=11), 6.0) == [ModeChanged("MODE(99)", "RTL", 11)]


def _gpi(ms: int, lat: float, lon: float, alt_m: float, vn: float = 20.0) -> object:
    return through_wire(
        mavlink2.MAVLink_global_position_int_message(
            ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt_m * 1e3),
            100_000,
            round(vn * 100),
            0,
            0,
            0,
        )
    )


def test_impossible_positions_are_dropped_and_counted() -> None:
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    lat0, lon0 = 40.1447, -111.666
    dropped = []
    for i in range(120):  # 3 s at 40 Hz, flying north at 20 m/s
        t = 0.025 * i
        lat = lat0 + 20.0 * t / 111_320.0
        alt = 1487.0
        if i % 10 == 9:
            lat = 100.0  # out of range
        elif 40 <= i < 100:
            alt += 10_000.0  # 10 km higher for 1.5 s: no airframe climbs that fast
        for ev in tr.on_message(_gpi(10_000 + 25 * i, lat, lon0, alt), t):
            if isinstance(ev, SampleDropped):
                dropped.append(ev.reason)
        st = tr.state
        assert st is not None and st.lat_deg is not None
        assert -90 <= st.lat_deg <= 90 and st.alt_amsl_m == pytest.approx(1487.0)
    assert dropped.count("range") == 12 and dropped.count("jump") == 54
    assert tr.stats.implausible == 66 and tr.stats.reanchored == 0


def test_a_position_step_that_stays_is_believed() -> None:
    """A GPS glitch that stays (or a first sample that was the bad one): re-anchored once
    enough samples agree with each other for long enough."""
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    tr.on_message(_gpi(1_000, 40.0, -111.0, 1500.0, vn=0.0), 0.0)
    for i in range(1, 200):
        tr.on_message(_gpi(1_000 + 25 * i, 40.5, -111.0, 1500.0, vn=0.0), 0.025 * i)
    st = tr.state
    assert st is not None and st.lat_deg == pytest.approx(40.5)
    assert tr.stats.reanchored == 1 and tr.stats.implausible_jump == 120


def test_is_vehicle_heartbeat() -> None:
    tr = VehicleView()
    first = hb()
    assert not tr.is_vehicle_heartbeat(first)
    tr.on_message(first, 0.0)
    assert tr.is_vehicle_heartbeat(hb())
    assert not tr.is_vehicle_heartbeat(hb(sysid=2))


def test_no_fix_positions_are_not_an_anchor() -> None:
    """ArduPilot sends lat = lon = 0 before its first GPS fix: dropped, so the first real fix
    (thousands of km away) is taken at once instead of looking like a jump."""
    tr = VehicleView()
    tr.on_message(hb(), 0.0)
    for i in range(5):
        tr.on_message(_gpi(1_000 + 250 * i, 0.0, 0.0, 0.0, vn=0.0), 0.25 * i)
    st = tr.state
    assert st is not None and st.lat_deg is None and tr.stats.implausible_range == 5
    tr.on_message(_gpi(3_000, 40.1447, -111.666, 1387.0, vn=0.0), 2.0)
    st = tr.state
    assert st is not None and st.lat_deg == pytest.approx(40.1447)
    assert tr.stats.implausible_jump == 0
