"""How a scenario becomes an ArduPlane flight (no binary needed): the mission, the runway
heading, and the part of a track that is judged."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.evaluation.judge import VehicleTrack
from gcs_guidance.shell.arduplane import (
    LEAD_IN_M,
    START_SEQ,
    TAKEOFF_CLEARANCE_M,
    TAKEOFF_RUN_M,
    bearing_deg,
    passed_start,
    scenario_mission,
    takeoff_heading_deg,
    trim_track,
)
from virtual_obstacles.families import generate
from virtual_obstacles.scenario import load_scenario


def _ned(scenario_name: str, item: object) -> tuple[float, float]:
    sc = load_scenario(scenario_name)
    n, e, _ = sc.origin.geodetic_to_ned(item.x * 1e-7, item.y * 1e-7, 0.0)  # type: ignore[attr-defined]
    return n, e


def test_mission_is_home_takeoff_lead_in_start_and_the_legs() -> None:
    sc = load_scenario("flight-test")
    items = scenario_mission(sc)
    assert [it.seq for it in items] == list(range(len(items)))
    assert items[0].command == mav.MAV_CMD_NAV_WAYPOINT and items[0].frame == mav.MAV_FRAME_GLOBAL
    assert items[1].command == mav.MAV_CMD_NAV_TAKEOFF
    assert items[1].z == -sc.vehicle.start_ned[2]
    assert len(items) == START_SEQ + 1 + len(sc.waypoints_ned)
    start_n, start_e, _ = sc.vehicle.start_ned
    n, e = _ned("flight-test", items[START_SEQ])
    assert math.hypot(n - start_n, e - start_e) < 0.05
    # The lead-in lies LEAD_IN_M before the start, on the first leg's line.
    lead_n, lead_e = _ned("flight-test", items[START_SEQ - 1])
    assert math.hypot(lead_n - start_n, lead_e - start_e) == pytest.approx(LEAD_IN_M, abs=0.1)
    wp_n, wp_e, _ = sc.waypoints_ned[0]
    leg = bearing_deg(wp_n - start_n, wp_e - start_e)
    assert abs(bearing_deg(start_n - lead_n, start_e - lead_e) - leg) < 0.1
    for it in items[1:]:
        assert it.frame == mav.MAV_FRAME_GLOBAL_RELATIVE_ALT


def test_past_the_start_is_across_its_square_line_near_the_first_leg() -> None:
    # The judged flight begins where the vehicle passes the start, in whatever mode (in
    # GUIDED ArduPlane reports no item reached): 1 m on along the first leg is past, 1 m
    # short is not, and so is a point across the square line but farther than LEAD_IN_M
    # to the side (where a take-off circuit may cross it).
    sc = load_scenario("flight-test")
    start_n, start_e, _ = sc.vehicle.start_ned
    wp_n, wp_e, _ = sc.waypoints_ned[0]
    leg = math.hypot(wp_n - start_n, wp_e - start_e)
    un, ue = (wp_n - start_n) / leg, (wp_e - start_e) / leg
    assert passed_start(sc, start_n + un, start_e + ue)
    assert not passed_start(sc, start_n - un, start_e - ue)
    side = LEAD_IN_M - 1.0
    assert passed_start(sc, start_n + un - side * ue, start_e + ue + side * un)
    far = LEAD_IN_M + 1.0
    assert not passed_start(sc, start_n + un - far * ue, start_e + ue + far * un)


def test_the_runway_avoids_an_obstacle_behind_the_start() -> None:
    # dogleg-s1 has a box 114 m north of the origin, on the line to the lead-in (which is
    # where its take-off used to go, and where ArduPlane would have flown into it).
    sc = generate("dogleg", 1)
    heading = takeoff_heading_deg(sc)
    h = math.radians(heading)
    d = np.linspace(0.0, TAKEOFF_RUN_M, 81)
    run = np.column_stack([d * math.cos(h), d * math.sin(h)])
    assert sc.world.horizontal_clearances_m(run).min() >= TAKEOFF_CLEARANCE_M
    # With nothing in the way, the runway points at the lead-in.
    ft = load_scenario("flight-test")
    lead_n, lead_e = _ned("flight-test", scenario_mission(ft)[START_SEQ - 1])
    assert takeoff_heading_deg(ft) == pytest.approx(bearing_deg(lead_n, lead_e), abs=0.1)


def test_trim_keeps_the_mode_in_force() -> None:
    t = np.arange(0.0, 10.0, 1.0)
    track = VehicleTrack(
        t,
        np.zeros((10, 3)),
        np.zeros((10, 2)),
        modes=((0.0, "AUTO"), (3.0, "GUIDED"), (7.0, "AUTO")),
        vehicle_sysid=1,
    )
    cut = trim_track(track, 4.0)
    assert list(cut.time_s) == [4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
    assert cut.modes == ((4.0, "GUIDED"), (7.0, "AUTO"))
