"""The eval judge against hand-made tracks, hand calculations and shapely as an oracle."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.evaluation.judge import (
    FlightVerdict,
    VehicleTrack,
    WaypointSequencer,
    _sequence_waypoints,
    count_loops,
    footprint_distance_m,
    judge_flight,
    obstacle_groups,
    point_footprint_distance_m,
    read_tlog_track,
    segment_footprint_distance_m,
    summarize,
)
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.solids import Box, Cylinder, Obstacle
from virtual_obstacles.world import World

FAR_GOAL = (10_000.0, 10_000.0)
ORIGIN = Origin(40.1447, -111.6660, 1387.0)


def track_of(
    points_ne: ArrayLike,
    dt_s: float = 1.0,
    *,
    vel_ne_mps: ArrayLike | None = None,
    modes: tuple[tuple[float, str], ...] = (),
) -> VehicleTrack:
    """A track through the points at ``dt_s`` spacing, 50 m up; velocity by differences."""
    pts = np.asarray(points_ne, dtype=float).reshape(-1, 2)
    t = np.arange(pts.shape[0], dtype=np.float64) * dt_s
    if vel_ne_mps is None:
        vel = np.gradient(pts, dt_s, axis=0) if pts.shape[0] > 1 else np.zeros_like(pts)
    else:
        vel = np.asarray(vel_ne_mps, dtype=float).reshape(-1, 2)
    pos = np.column_stack([pts, np.full(pts.shape[0], -50.0)])
    return VehicleTrack(t, pos, vel, modes=modes)


def line(a: tuple[float, float], b: tuple[float, float], n: int) -> np.ndarray:
    return np.linspace(a, b, n)


def judge(track: VehicleTrack, world: World, goal: tuple[float, float] = FAR_GOAL) -> FlightVerdict:
    """Judge a one-waypoint mission from the track's first point."""
    start = track.pos_ne[0] if len(track) else np.zeros(2)
    return judge_flight(track, world, [goal], start)


def shapely_footprint(o: Obstacle) -> shapely.Geometry:
    if isinstance(o, Cylinder):
        return shapely.Point(o.center_ne).buffer(o.radius_m, quad_segs=256)
    return shapely.Polygon(o.corners_ne())


# -- collisions and clearance ----------------------------------------------------------------


class TestCollisions:
    def test_straight_track_through_a_box_counts_it_and_only_it(self) -> None:
        world = World(
            [
                Box("A", (100.0, 0.0), (20.0, 20.0), 0.0, 100.0),
                Box("B", (100.0, 60.0), (20.0, 20.0), 0.0, 100.0),
                Cylinder("C", (250.0, -40.0), 5.0, 100.0),
            ]
        )
        # 15 m between samples; the box's south face (north = 90) is between two of them.
        v = judge(track_of(line((0.0, 0.0), (300.0, 0.0), 21)), world)
        assert v.collisions == ("A",)
        assert v.collided
        assert v.min_clearance_m == 0.0
        assert v.nearest_obstacle == "A"

    def test_a_thin_pole_between_two_samples_is_counted(self) -> None:
        world = World([Cylinder("pole", (50.0, 0.3), 1.0, 100.0)])
        v = judge(track_of([(0.0, 0.0), (100.0, 0.0)]), world)
        assert v.collisions == ("pole",)

    def test_a_graze_shorter_than_the_dense_step_is_counted(self) -> None:
        # The line east = 0.995 cuts a 0.2 m chord (north 50.15..50.35) out of the pole; the
        # dense points at north 50.0 and 50.5 are both outside it.
        world = World([Cylinder("pole", (50.25, 0.995), 1.0, 100.0)])
        v = judge(track_of([(0.0, 0.0), (100.0, 0.0)]), world)
        assert v.collisions == ("pole",)

    def test_a_near_miss_is_not_a_collision(self) -> None:
        world = World([Cylinder("pole", (50.25, 1.01), 1.0, 100.0)])
        v = judge(track_of([(0.0, 0.0), (100.0, 0.0)]), world)
        assert v.collisions == ()
        assert not v.collided
        assert v.min_clearance_m == pytest.approx(0.01, abs=1e-4)

    def test_collisions_in_order_of_first_contact(self) -> None:
        world = World(
            [
                Box("late", (200.0, 0.0), (10.0, 10.0), 0.0, 50.0),
                Cylinder("early", (100.0, 0.0), 3.0, 50.0),
            ]
        )
        v = judge(track_of(line((0.0, 0.0), (300.0, 0.0), 4)), world)
        assert v.collisions == ("early", "late")
        assert v.nearest_obstacle == "early"

    def test_line_beside_a_cylinder(self) -> None:
        world = World([Cylinder("C", (0.0, 0.0), 5.0, 100.0)])
        v = judge(track_of(line((-100.0, 20.0), (100.0, 20.0), 9)), world)
        assert v.min_clearance_m == pytest.approx(15.0, abs=1e-6)
        assert v.nearest_obstacle == "C"
        assert not v.collided

    def test_line_beside_a_yawed_box(self) -> None:
        # 20 x 10 m box yawed 45 deg: its easternmost corner is the box-frame corner (10, 5) at
        # north (10 - 5) / sqrt 2, east (10 + 5) / sqrt 2; the line east = 30 clears it by
        # 30 - 15 / sqrt 2 = 19.393 m.
        world = World([Box("Y", (0.0, 0.0), (20.0, 10.0), math.radians(45.0), 100.0)])
        v = judge(track_of(line((-100.0, 30.0), (100.0, 30.0), 7)), world)
        assert v.min_clearance_m == pytest.approx(30.0 - 15.0 / math.sqrt(2.0), abs=1e-6)

    def test_no_obstacles(self) -> None:
        v = judge(track_of(line((0.0, 0.0), (100.0, 0.0), 5)), World())
        assert v.min_clearance_m == math.inf
        assert v.nearest_obstacle is None
        assert v.to_json()["min_clearance_m"] is None

    @settings(max_examples=60, deadline=None)
    @given(
        offset_m=st.floats(6.0, 300.0),
        side=st.sampled_from([-1.0, 1.0]),
        shift_n=st.floats(-40.0, 40.0),
        center=st.tuples(st.floats(-500.0, 500.0), st.floats(-500.0, 500.0)),
        radius_m=st.floats(0.5, 5.0),
        samples=st.integers(2, 40),
    )
    def test_clearance_of_a_track_parallel_to_a_cylinder_side(
        self,
        offset_m: float,
        side: float,
        shift_n: float,
        center: tuple[float, float],
        radius_m: float,
        samples: int,
    ) -> None:
        # However the line is sampled, it passes the side at |offset| - r.
        cn, ce = center
        e = ce + side * offset_m
        track = track_of(line((cn - 100.0 + shift_n, e), (cn + 100.0 + shift_n, e), samples))
        v = judge(track, World([Cylinder("C", center, radius_m, 80.0)]))
        assert v.min_clearance_m == pytest.approx(offset_m - radius_m, abs=1e-3)

    @settings(max_examples=80, deadline=None)
    @given(
        size=st.tuples(st.floats(1.0, 40.0), st.floats(1.0, 40.0)),
        yaw_deg=st.floats(-180.0, 180.0),
        a=st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)),
        b=st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)),
    )
    def test_box_against_shapely(
        self,
        size: tuple[float, float],
        yaw_deg: float,
        a: tuple[float, float],
        b: tuple[float, float],
    ) -> None:
        box = Box("B", (0.0, 0.0), size, math.radians(yaw_deg), 50.0)
        seg = shapely.LineString([a, b])
        assume(seg.length > 1.0)
        poly = shapely_footprint(box)
        truth = seg.distance(poly)
        # Stay off the boundary, where "just touching" is a matter of rounding.
        assume(truth > 1e-3 or seg.intersection(poly).length > 1e-3)
        v = judge(track_of([a, b]), World([box]))
        assert v.collided == (truth == 0.0)
        assert v.min_clearance_m == pytest.approx(truth, abs=1e-6)
        assert segment_footprint_distance_m(a, b, box) == pytest.approx(truth, abs=1e-9)


# -- loops -----------------------------------------------------------------------------------


def circle_track(
    radius_m: float, speed_mps: float, turns: float, dt_s: float = 0.5, *, report_vel: bool = True
) -> VehicleTrack:
    """A straight 200 m lead-in north, then ``turns`` turns of a right-hand circle, then 200 m
    straight out, flown at ``speed_mps``."""
    omega = speed_mps / radius_m
    lead = np.arange(0.0, 200.0, speed_mps * dt_s)
    pts = [np.column_stack([lead - 200.0, np.zeros_like(lead)])]
    vel = [np.tile([speed_mps, 0.0], (lead.shape[0], 1))]
    phi = np.arange(0.0, turns * 2.0 * math.pi, omega * dt_s)
    # Right turn from heading north: centre to the east; heading psi = phi.
    pts.append(np.column_stack([radius_m * np.sin(phi), radius_m * (1.0 - np.cos(phi))]))
    vel.append(speed_mps * np.column_stack([np.cos(phi), np.sin(phi)]))
    end = turns * 2.0 * math.pi
    p_end = np.array([radius_m * math.sin(end), radius_m * (1.0 - math.cos(end))])
    heading = np.array([math.cos(end), math.sin(end)])
    out = np.arange(0.0, 200.0, speed_mps * dt_s)
    pts.append(p_end + out[:, None] * heading)
    vel.append(np.tile(speed_mps * heading, (out.shape[0], 1)))
    points, vels = np.vstack(pts), np.vstack(vel)
    return track_of(points, dt_s, vel_ne_mps=vels if report_vel else np.zeros_like(vels))


class TestLoops:
    def test_circle_once_within_60_s_is_one_loop(self) -> None:
        # r 100 m at 15 m/s: 41.9 s a turn.
        assert judge(circle_track(100.0, 15.0, 1.1), World()).loops == 1

    def test_circle_twice_is_two_loops(self) -> None:
        assert judge(circle_track(100.0, 15.0, 2.1), World()).loops == 2

    def test_course_from_the_track_when_velocity_is_not_reported(self) -> None:
        track = circle_track(100.0, 15.0, 2.1, report_vel=False)
        assert judge(track, World()).loops == 2

    def test_s_turn_is_no_loop(self) -> None:
        # Heading swings +-90 degrees for 200 s.
        t = np.arange(0.0, 200.0, 0.5)
        psi = (math.pi / 2.0) * np.sin(2.0 * math.pi * t / 40.0)
        vel = 15.0 * np.column_stack([np.cos(psi), np.sin(psi)])
        pts = np.vstack([[0.0, 0.0], np.cumsum(vel[1:] * 0.5, axis=0)])
        assert judge(track_of(pts, 0.5, vel_ne_mps=vel), World()).loops == 0

    def test_slow_circle_of_120_s_is_no_loop(self) -> None:
        # r 20 m at 1.05 m/s (below the velocity threshold: course from the track): 120 s a
        # turn, only 180 degrees in any 60 s.
        radius = 1.05 * 120.0 / (2.0 * math.pi)
        assert judge(circle_track(radius, 1.05, 1.5), World()).loops == 0

    def test_count_loops_definition(self) -> None:
        def wrapped(deg: np.ndarray) -> np.ndarray:
            # Courses come as atan2 does them, in (-pi, pi]: count_loops unwraps.
            courses: np.ndarray = np.angle(np.exp(1j * np.radians(deg)))
            return courses

        t = np.arange(0.0, 100.01, 0.1)
        # 720 degrees in 100 s (50 s a turn) counts 2, however the turn is directed.
        assert count_loops(t, wrapped(7.2 * t)) == 2
        assert count_loops(t, wrapped(-7.2 * t)) == 2
        # 359 degrees in 60 s is not a loop.
        assert count_loops(t[:601], wrapped(359.0 / 60.0 * t[:601])) == 0
        # 350 degrees one way and back: the window never sees a full turn.
        assert count_loops(t, wrapped(np.where(t < 50.0, 7.0 * t, 700.0 - 7.0 * t))) == 0
        # 300 degrees in 40 s, then 60 more 30 s later: 360 within 60 s is not there.
        steps = np.where(t < 40.0, 7.5 * t, np.where(t < 70.0, 300.0, 300.0 + 2.0 * (t - 70.0)))
        assert count_loops(t, wrapped(steps)) == 0
        # Unknown courses (NaN) are skipped, not treated as turns.
        gappy = wrapped(7.2 * t)
        gappy[1:-1:3] = np.nan
        assert count_loops(t, gappy) == 2
        assert count_loops([], []) == 0

    def test_loops_after_the_goal_do_not_count(self) -> None:
        track = circle_track(100.0, 15.0, 2.1)
        # The goal is on the lead-in: the circles come after it.
        assert judge(track, World(), goal=(-100.0, 0.0)).loops == 0


# -- reaching, length, time ----------------------------------------------------------------


class TestReached:
    def test_reached_within_the_acceptance_radius(self) -> None:
        v = judge(track_of(line((0.0, 0.0), (480.0, 0.0), 49)), World(), goal=(500.0, 0.0))
        assert v.reached_goal
        assert v.waypoints_passed == 1
        # Enters the 30 m circle at north 470: 470 m at 10 m/s.
        assert v.flown_length_m == pytest.approx(470.0, abs=1e-6)
        assert v.time_s == pytest.approx(47.0, abs=1e-6)
        assert v.goal_distance_m == pytest.approx(30.0, abs=1e-6)

    def test_not_reached(self) -> None:
        v = judge(track_of(line((0.0, 0.0), (400.0, 0.0), 41)), World(), goal=(500.0, 0.0))
        assert not v.reached_goal
        assert v.waypoints_passed == 0
        assert v.goal_distance_m == pytest.approx(100.0)
        assert v.flown_length_m == pytest.approx(400.0)
        assert v.time_s == pytest.approx(40.0)

    def test_flown_length_of_an_l_shaped_track_and_ratio(self) -> None:
        pts = np.vstack(
            [line((0.0, 0.0), (300.0, 0.0), 31), line((300.0, 0.0), (300.0, 400.0), 41)[1:]]
        )
        v = judge_flight(
            track_of(pts), World(), [(300.0, 400.0)], (0.0, 0.0), optimal_length_m=500.0
        )
        # Enters the goal circle at (300, 370): 300 + 370 m.
        assert v.flown_length_m == pytest.approx(670.0)
        assert v.length_ratio == pytest.approx(670.0 / 500.0)
        assert v.time_s == pytest.approx(67.0)
        whole = judge(track_of(pts), World())
        assert whole.flown_length_m == pytest.approx(700.0)
        assert whole.length_ratio is None

    def test_goal_at_the_start_needs_the_earlier_waypoint_first(self) -> None:
        # Out east to (0, 500) and back home; the track starts inside the goal circle.
        wps = [(0.0, 500.0), (0.0, 0.0)]
        short = np.vstack(
            [line((0.0, 0.0), (0.0, 400.0), 41), line((0.0, 400.0), (0.0, 0.0), 41)[1:]]
        )
        v = judge_flight(track_of(short), World(), wps, (0.0, 0.0))
        assert not v.reached_goal
        assert v.waypoints_passed == 0
        full = np.vstack(
            [line((0.0, 0.0), (0.0, 480.0), 49), line((0.0, 480.0), (0.0, 0.0), 49)[1:]]
        )
        v = judge_flight(track_of(full), World(), wps, (0.0, 0.0))
        assert v.reached_goal
        assert v.waypoints_passed == 2
        assert v.flown_length_m == pytest.approx(480.0 + 450.0)

    def test_a_waypoint_passed_wide_counts_past_its_finish_line(self) -> None:
        # Swings 60 m wide of (0, 500) (outside the radius) but crosses east = 500.
        wps = [(0.0, 500.0), (0.0, 1000.0)]
        pts = [(0.0, 0.0), (60.0, 250.0), (60.0, 750.0), (0.0, 990.0)]
        v = judge_flight(track_of(pts), World(), wps, (0.0, 0.0))
        assert v.reached_goal
        assert v.waypoints_passed == 2

    def test_empty_track(self) -> None:
        v = judge(track_of(np.zeros((0, 2))), World([Cylinder("C", (0.0, 0.0), 1.0, 9.0)]))
        assert not v.reached_goal
        assert v.flown_length_m == 0.0
        assert v.loops == 0
        json.dumps(v.to_json())


# -- modes -----------------------------------------------------------------------------------


class TestModes:
    def test_mode_changes_and_guided_episodes_until_the_goal(self) -> None:
        modes = (
            (0.0, "AUTO"),
            (10.0, "GUIDED"),
            (13.0, "AUTO"),
            (20.0, "GUIDED"),
            (21.0, "GUIDED"),  # a repeat (a hand-made track may have one): not a change
            (25.0, "AUTO"),
            (60.0, "GUIDED"),  # after the goal (reached at 47 s)
        )
        track = track_of(line((0.0, 0.0), (600.0, 0.0), 61), modes=modes)
        v = judge(track, World(), goal=(500.0, 0.0))
        assert v.reached_goal
        assert v.mode_changes == 4
        assert v.guided_episodes == 2

    def test_starting_in_guided_is_an_episode(self) -> None:
        track = track_of(line((0.0, 0.0), (100.0, 0.0), 11), modes=((0.0, "GUIDED"),))
        v = judge(track, World())
        assert v.guided_episodes == 1
        assert v.mode_changes == 0


T0_US = 1_765_526_400_000_000


class TlogBuilder:
    """Records as the service logs them: vehicle (1, 1), a camera (1, 100), the GCS (255)."""

    def __init__(self) -> None:
        self.vehicle = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.camera = mavlink2.MAVLink(None, srcSystem=1, srcComponent=100)
        self.gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.other = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
        self.records: list[bytes] = []
        self.ts_us = T0_US

    def add(self, mav: mavlink2.MAVLink, msg: object) -> bytes:
        packet = bytes(msg.pack(mav))  # type: ignore[attr-defined]
        mav.seq = (mav.seq + 1) % 256
        self.ts_us += 20_000
        record = struct.pack(">Q", self.ts_us) + packet
        self.records.append(record)
        return record

    def heartbeat(self, mav: mavlink2.MAVLink, custom_mode: int, kind: str = "plane") -> None:
        vehicle_type, autopilot = {
            "plane": (mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA),
            "gcs": (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID),
            "camera": (mavlink2.MAV_TYPE_CAMERA, mavlink2.MAV_AUTOPILOT_INVALID),
        }[kind]
        msg = mavlink2.MAVLink_heartbeat_message(vehicle_type, autopilot, 0x81, custom_mode, 4, 3)
        self.add(mav, msg)

    def position(
        self,
        mav: mavlink2.MAVLink,
        t_ms: int,
        ned: tuple[float, float, float],
        vel_ne: tuple[float, float],
    ) -> None:
        lat, lon, alt = ORIGIN.ned_to_geodetic(*ned)
        msg = mavlink2.MAVLink_global_position_int_message(
            t_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000),
            round(-ned[2] * 1000),
            round(vel_ne[0] * 100),
            round(vel_ne[1] * 100),
            0,
            9000,
        )
        self.add(mav, msg)

    def attitude(self, mav: mavlink2.MAVLink, t_ms: int) -> None:
        self.add(mav, mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def write(self, path: Path, tail: bytes = b"") -> None:
        path.write_bytes(b"".join(self.records) + tail)


def mission_log() -> TlogBuilder:
    """AUTO, GUIDED at 2.0 s, AUTO at 3.0 s, with GCS chatter that must not count."""
    log = TlogBuilder()
    log.heartbeat(log.gcs, 0, "gcs")
    # The camera's heartbeat comes first and has another mode number: not the autopilot.
    log.heartbeat(log.camera, 0, "camera")
    log.heartbeat(log.vehicle, 10)
    for k in range(5):
        t_ms = 1000 + 500 * k
        log.position(log.vehicle, t_ms, (10.0 * k, 5.0, -40.0), (20.0, 0.0))
        log.position(log.other, t_ms, (999.0, 999.0, -10.0), (0.0, 0.0))
        log.heartbeat(log.gcs, 0, "gcs")
        # A GCS message carrying a time_boot_ms must not move the vehicle's clock.
        log.add(
            log.gcs,
            mavlink2.MAVLink_set_attitude_target_message(
                999_000, 1, 1, 0b0000_0111, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5
            ),
        )
        mode = {2: 15, 3: 15, 4: 10}.get(k, 10)
        log.heartbeat(log.vehicle, mode)
        log.heartbeat(log.other, 11)
    log.attitude(log.vehicle, 3100)
    return log


class TestTlog:
    def test_track_and_modes_from_a_tlog(self, tmp_path: Path) -> None:
        log = mission_log()
        cut = log.records[-1]
        path = tmp_path / "run.tlog"
        log.write(path, tail=cut[: len(cut) // 2])  # a truncated final record
        track = read_tlog_track(path, ORIGIN)
        assert track.vehicle_sysid == 1
        assert track.bad_records == 1
        assert track.time_s.tolist() == [1.0, 1.5, 2.0, 2.5, 3.0]
        want = np.array([(10.0 * k, 5.0, -40.0) for k in range(5)])
        np.testing.assert_allclose(track.pos_ned, want, atol=0.02)
        np.testing.assert_allclose(track.vel_ne_mps, [(20.0, 0.0)] * 5)
        # The first heartbeat came before any vehicle time: stamped with the first one.
        assert track.modes == ((1.0, "AUTO"), (2.0, "GUIDED"), (3.0, "AUTO"))

    def test_a_corrupt_record_is_skipped(self, tmp_path: Path) -> None:
        log = mission_log()
        # Flip a payload byte of the third position sample: its CRC fails.
        positions = [i for i, r in enumerate(log.records) if r[8 + 7] == 33 and r[8 + 5] == 1]
        index = positions[2]
        bad = bytearray(log.records[index])
        bad[8 + 12] ^= 0xFF
        log.records[index] = bytes(bad)
        # And some line noise between two records.
        log.records.insert(index + 3, b"\xfd\x09\x00garbage\xfe")
        path = tmp_path / "run.tlog"
        log.write(path)
        track = read_tlog_track(path, ORIGIN)
        assert track.bad_records == 2
        assert track.time_s.tolist() == [1.0, 1.5, 2.5, 3.0]
        assert [m for _, m in track.modes] == ["AUTO", "GUIDED", "AUTO"]

    def test_the_vehicle_can_be_chosen(self, tmp_path: Path) -> None:
        path = tmp_path / "run.tlog"
        mission_log().write(path)
        track = read_tlog_track(path, ORIGIN, vehicle_sysid=2)
        assert track.vehicle_sysid == 2
        assert len(track) == 5
        np.testing.assert_allclose(track.pos_ne, [(999.0, 999.0)] * 5, atol=0.02)
        assert track.modes == ((1.0, "RTL"),)

    def test_no_vehicle(self, tmp_path: Path) -> None:
        log = TlogBuilder()
        log.heartbeat(log.gcs, 0, "gcs")
        path = tmp_path / "run.tlog"
        log.write(path)
        track = read_tlog_track(path, ORIGIN)
        assert track.vehicle_sysid is None
        assert len(track) == 0
        assert track.modes == ()

    def test_judging_a_tlog_track(self, tmp_path: Path) -> None:
        path = tmp_path / "run.tlog"
        mission_log().write(path)
        track = read_tlog_track(path, ORIGIN)
        v = judge_flight(track, World(), [FAR_GOAL], (0.0, 5.0))
        assert v.flown_length_m == pytest.approx(40.0, abs=0.05)
        assert v.time_s == pytest.approx(2.0)
        assert v.mode_changes == 2
        assert v.guided_episodes == 1


# -- obstacle groups -------------------------------------------------------------------------


def box(obstacle_id: str, north: float, east: float, size: float = 20.0) -> Box:
    return Box(obstacle_id, (north, east), (size, size), 0.0, 60.0)


class TestGroups:
    LEG: ClassVar[list[tuple[float, float]]] = [
        (0.0, 0.0),
        (0.0, 1000.0),
    ]  # due east along north = 0

    def test_two_boxes_10_m_apart_are_one_group(self) -> None:
        world = World([box("A", 0.0, 300.0), box("B", 0.0, 330.0)])  # faces 10 m apart
        assert obstacle_groups(world, self.LEG) == [["A", "B"]]

    def test_two_boxes_100_m_apart_are_two(self) -> None:
        world = World([box("A", 0.0, 300.0), box("B", 0.0, 420.0)])
        assert obstacle_groups(world, self.LEG) == [["A"], ["B"]]

    def test_a_group_far_from_the_line_does_not_count(self) -> None:
        world = World([box("A", 0.0, 300.0), box("far1", 200.0, 500.0), box("far2", 210.0, 525.0)])
        assert obstacle_groups(world, self.LEG) == [["A"]]
        # Within the corridor: 200 - 10 = 190 m from the line.
        assert obstacle_groups(world.obstacles, self.LEG, corridor_m=190.0) == [
            ["A"],
            ["far1", "far2"],
        ]

    def test_a_chain_is_one_group_and_a_far_member_pulls_it_in(self) -> None:
        # A on the line; B and C each 25 m north of the previous, off the line's corridor.
        world = World([box("A", 0.0, 300.0), box("B", 45.0, 300.0), box("C", 90.0, 300.0)])
        assert obstacle_groups(world, self.LEG, link_m=25.0) == [["A", "B", "C"]]
        assert obstacle_groups(world, self.LEG, link_m=15.0) == [["A"]]

    def test_mixed_footprints(self) -> None:
        world = World(
            [
                Cylinder("c1", (0.0, 300.0), 10.0, 60.0),
                Cylinder("c2", (0.0, 345.0), 5.0, 60.0),  # 30 m from c1: linked (<=)
                box("b", 45.0, 345.0),  # south face 35 m from the line, 30 m from c2
            ]
        )
        assert obstacle_groups(world, self.LEG) == [["c1", "c2", "b"]]
        assert obstacle_groups(world, self.LEG, link_m=20.0) == [["c1"], ["c2"]]

    def test_judge_counts_groups_from_the_mission(self) -> None:
        world = World([box("A", 0.0, 300.0), box("B", 0.0, 600.0)])
        track = track_of(line((0.0, 0.0), (0.0, 1000.0), 101))
        v = judge_flight(track, world, [(0.0, 1000.0)], (0.0, 0.0))
        assert v.groups == 2
        v = judge_flight(track, world, [(0.0, 1000.0)], (0.0, 0.0), groups=5)
        assert v.groups == 5

    @settings(max_examples=100, deadline=None)
    @given(
        kinds=st.tuples(st.booleans(), st.booleans()),
        c1=st.tuples(st.floats(-50.0, 50.0), st.floats(-50.0, 50.0)),
        c2=st.tuples(st.floats(-50.0, 50.0), st.floats(-50.0, 50.0)),
        s1=st.tuples(st.floats(1.0, 30.0), st.floats(1.0, 30.0)),
        s2=st.tuples(st.floats(1.0, 30.0), st.floats(1.0, 30.0)),
        yaws=st.tuples(st.floats(-3.2, 3.2), st.floats(-3.2, 3.2)),
    )
    def test_footprint_distance_against_shapely(
        self,
        kinds: tuple[bool, bool],
        c1: tuple[float, float],
        c2: tuple[float, float],
        s1: tuple[float, float],
        s2: tuple[float, float],
        yaws: tuple[float, float],
    ) -> None:
        def make(
            name: str, is_box: bool, c: tuple[float, float], s: tuple[float, float], yaw: float
        ) -> Obstacle:
            return Box(name, c, s, yaw, 10.0) if is_box else Cylinder(name, c, s[0] / 2.0, 10.0)

        a = make("a", kinds[0], c1, s1, yaws[0])
        b = make("b", kinds[1], c2, s2, yaws[1])
        truth = shapely_footprint(a).distance(shapely_footprint(b))
        assert footprint_distance_m(a, b) == pytest.approx(truth, abs=2e-3)
        assert footprint_distance_m(b, a) == pytest.approx(footprint_distance_m(a, b))

    def test_crossing_and_nested_boxes_touch(self) -> None:
        cross_a = Box("a", (0.0, 0.0), (40.0, 2.0), 0.0, 10.0)
        cross_b = Box("b", (0.0, 0.0), (2.0, 40.0), 0.0, 10.0)  # no corner inside the other
        assert footprint_distance_m(cross_a, cross_b) == 0.0
        inner = Box("i", (1.0, 1.0), (2.0, 2.0), 0.3, 10.0)
        outer = Box("o", (0.0, 0.0), (20.0, 20.0), 0.0, 10.0)
        assert footprint_distance_m(inner, outer) == 0.0
        assert footprint_distance_m(outer, inner) == 0.0

    @settings(max_examples=100, deadline=None)
    @given(
        size=st.tuples(st.floats(0.5, 40.0), st.floats(0.5, 40.0)),
        yaw=st.floats(-3.2, 3.2),
        points=st.lists(
            st.tuples(st.floats(-60.0, 60.0), st.floats(-60.0, 60.0)), min_size=1, max_size=20
        ),
    )
    def test_point_distance_matches_the_world(
        self, size: tuple[float, float], yaw: float, points: list[tuple[float, float]]
    ) -> None:
        b = Box("b", (3.0, -2.0), size, yaw, 10.0)
        got = [point_footprint_distance_m(b, n, e) for n, e in points]
        np.testing.assert_allclose(got, World([b]).horizontal_clearances_m(points), atol=1e-9)


# -- the verdict as data ---------------------------------------------------------------------


def verdict(**changes: object) -> FlightVerdict:
    base: dict[str, object] = dict(
        reached_goal=True,
        waypoints_passed=1,
        goal_distance_m=29.0,
        collisions=(),
        collided=False,
        min_clearance_m=12.3456789,
        nearest_obstacle="A",
        flown_length_m=1234.56789,
        optimal_length_m=1000.0,
        length_ratio=1.23456789,
        mode_changes=2,
        guided_episodes=1,
        groups=1,
        loops=0,
        time_s=95.4321,
    )
    base.update(changes)
    return FlightVerdict(**base)  # type: ignore[arg-type]


class TestVerdictData:
    def test_to_json_rounds_and_is_json(self) -> None:
        out = verdict(collisions=("A",), collided=True).to_json()
        assert out["min_clearance_m"] == 12.346
        assert out["length_ratio"] == 1.2346
        assert out["collisions"] == ["A"]
        assert out["guided_violation"] is False
        assert json.loads(json.dumps(out)) == out

    def test_summarize(self) -> None:
        runs = [
            verdict(),
            verdict(
                reached_goal=False,
                collisions=("B",),
                collided=True,
                min_clearance_m=0.0,
                length_ratio=None,
                mode_changes=6,
                guided_episodes=3,
                groups=1,
                loops=2,
            ),
            verdict(min_clearance_m=20.0, length_ratio=1.5, mode_changes=4, loops=1),
            verdict(min_clearance_m=math.inf, length_ratio=1.1),
        ]
        s = summarize(runs)
        assert s["runs"] == 4
        assert s["reached"] == 3
        assert s["collided"] == 1
        assert s["min_clearance_min_m"] == 0.0
        assert s["min_clearance_median_m"] == 12.346
        assert s["length_ratio_median"] == 1.2346
        assert s["length_ratio_max"] == 1.5
        assert s["mode_changes_median"] == 3.0
        assert s["mode_changes_max"] == 6
        assert s["loops_total"] == 3
        assert s["guided_episodes_total"] == 6
        assert s["guided_violations"] == 1
        json.dumps(s)
        # The same from the JSON records worker processes send back.
        assert summarize([v.to_json() for v in runs]) == s

    def test_from_json_round_trips(self) -> None:
        v = verdict(collisions=("A", "B"), collided=True, min_clearance_m=math.inf)
        back = FlightVerdict.from_json(json.loads(json.dumps(v.to_json())))
        assert back.to_json() == v.to_json()
        assert back.min_clearance_m == math.inf

    def test_summarize_nothing(self) -> None:
        s = summarize([])
        assert s["runs"] == 0
        assert s["min_clearance_min_m"] is None
        assert s["length_ratio_max"] is None


def test_the_sequencer_passes_a_waypoint_by_its_circle_or_its_finish_line() -> None:
    # Start (0, 0), WP1 (100, 0), goal (100, 100). The finish line of WP1 is north = 100.
    seq = WaypointSequencer([[100.0, 0.0], [100.0, 100.0]], [0.0, 0.0], 30.0)
    assert not seq.update(60.0, 0.0) and seq.passed == 0  # 40 m short of WP1
    assert not seq.update(75.0, 0.0) and seq.passed == 1  # within 30 m
    # Inside the goal's circle from here on, but the goal counts only by its circle.
    seq2 = WaypointSequencer([[100.0, 0.0], [100.0, 100.0]], [0.0, 0.0], 30.0)
    assert not seq2.update(50.0, 80.0) and seq2.passed == 0  # near the goal, WP1 not passed
    assert seq2.update(101.0, 80.0) and seq2.passed == 2  # past WP1's line, in the goal circle
    assert seq2.goal_reached


def test_the_sequencer_never_ends_at_the_goal_with_a_waypoint_unpassed() -> None:
    """Issue 10 (dogleg-s10, roll): sim stopped when the MAV came near the last waypoint, the
    judge then failed the run for the waypoint it had skipped; the flight could have gone on."""
    seq = WaypointSequencer([[0.0, 200.0], [200.0, 0.0], [200.0, 200.0]], [0.0, 0.0], 30.0)
    for east in np.linspace(0.0, 200.0, 21):
        seq.update(0.0, float(east))
    assert seq.passed == 1
    assert not seq.update(200.0, 200.0)  # at the goal, WP2 (200, 0) never passed
    assert seq.passed == 1
    with pytest.raises(ValueError):
        WaypointSequencer(np.zeros((0, 2)), [0.0, 0.0], 30.0)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=2, max_size=4),
    st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=1, max_size=60),
)
def test_the_sequencer_agrees_with_the_judge_point_by_point(
    waypoints: list[tuple[float, float]], track: list[tuple[float, float]]
) -> None:
    wps = np.array(waypoints)
    pts = np.array(track)
    start = np.zeros(2)
    passed, _ = _sequence_waypoints(pts, wps, start, 30.0)
    seq = WaypointSequencer(wps, start, 30.0)
    for n, e in pts:
        seq.update(float(n), float(e))
    assert seq.passed == passed
