"""The avoidance state machine on hand-made telemetry (no sockets)."""

import itertools
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.engine import (
    AvoidanceEngine,
    EngineConfig,
    PlanFrame,
    Reposition,
    Request,
    SetMissionCurrent,
    SetMode,
    Telemetry,
    Waypoint,
)
from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.core.uncertainty import sigma_max_m
from gcs_guidance.errors import InvalidInputError

from .conftest import render_poles

MISSION = [Waypoint(1, (0.0, 600.0, -40.0)), Waypoint(2, (0.0, 1200.0, -40.0))]


def tel(t: float, east: float, mode: str, seq: int = 1) -> Telemetry:
    # Heading east (yaw 90 deg) along the mission line.
    return Telemetry(t, (0.0, east, -40.0), 0.0, 0.0, math.pi / 2, math.pi / 2, 13.0, mode, seq)


def blocked_view() -> DepthMap:
    return render_poles([(80.0, 0.0, 8.0)])  # a pole 80 m dead ahead


def clear_view() -> DepthMap:
    return DepthMap(np.full((20, 20), np.inf), 17.3, 0.0, 0.0, math.pi / 2, 13.0)


def test_blocked_leg_takes_guided_and_clear_leg_hands_back_at_the_item() -> None:
    eng = AvoidanceEngine(MISSION, EngineConfig(clear_frames_to_rejoin=3))
    res = eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    assert eng.state == "avoiding"
    assert any(isinstance(c, SetMode) and c.mode == "GUIDED" for c in res.requests)
    eng.memory = type(eng.memory)()  # the obstacle is gone (behind, forgotten)
    out: list[Request] = []
    for k in range(1, 6):
        out += eng.on_frame(tel(0.1 * k, 10.0, "GUIDED"), clear_view()).requests
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "rejoining"
    assert SetMissionCurrent(1) in out
    eng.on_frame(tel(2.0, 20.0, "AUTO", seq=1), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "monitor"


def test_pilot_or_failsafe_mode_is_never_overridden() -> None:
    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    assert eng.state == "avoiding"
    res = eng.on_frame(tel(0.1, 1.0, "RTL"), blocked_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "monitor"
    assert res.requests == ()
    # And it does not take the vehicle again while it stays in RTL.
    assert eng.on_frame(tel(0.2, 2.0, "RTL"), blocked_view()).requests == ()


def test_avoidance_off_hands_back_once() -> None:
    from dataclasses import replace

    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    eng.config = replace(eng.config, avoidance_enabled=False)
    first = eng.on_frame(tel(0.1, 1.0, "GUIDED"), blocked_view()).requests
    assert SetMissionCurrent(1) in first
    again = eng.on_frame(tel(0.2, 2.0, "GUIDED"), blocked_view()).requests
    assert not any(isinstance(c, SetMissionCurrent) for c in again)


def test_past_the_last_waypoint_there_is_no_leg_to_guard() -> None:
    eng = AvoidanceEngine(MISSION)
    eng.set_mission(MISSION, items=4)  # home, two waypoints, an RTL item
    res = eng.on_frame(tel(0.0, 1300.0, "AUTO", seq=3), blocked_view())
    assert eng.target() is None
    assert eng.state == "monitor" and res.requests == ()


def test_mission_complete_latches_no_avoidance_at_the_last_waypoint() -> None:
    """At the last waypoint (the stub keeps it current) a pole ahead is no reason to take
    the vehicle: the mission is over. Restarting the mission unlatches it."""
    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 1190.0, "AUTO", seq=2), clear_view())
    assert eng.mission_complete
    for k in range(1, 20):
        res = eng.on_frame(tel(0.1 * k, 1190.0 + 13.0 * 0.1 * k, "AUTO", seq=2), blocked_view())
        assert res.requests == () and eng.state == "monitor"
    eng.on_frame(tel(3.0, 0.0, "AUTO", seq=1), blocked_view())
    assert not eng.mission_complete and eng.state == "avoiding"


def test_the_mission_completed_in_guided_hands_back_at_the_last_waypoint() -> None:
    """Taken over on the first leg (the vehicle's current item stays 1 in GUIDED) and flown
    past the last waypoint: the hand-back sets the last waypoint current, not AUTO alone,
    which would resume at item 1 and fly the mission again; once the vehicle is there in
    AUTO nothing is guarded."""
    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    assert eng.state == "avoiding"
    eng.on_frame(tel(0.1, 610.0, "GUIDED"), clear_view())  # past waypoint 1
    res = eng.on_frame(tel(0.2, 1195.0, "GUIDED"), clear_view())  # at waypoint 2, the last
    assert res.requests[:2] == (
        SetMissionCurrent(2),
        SetMode("AUTO", "mission complete while avoiding"),
    )
    assert eng.handback_seq == 2
    eng.on_frame(tel(1.0, 1205.0, "AUTO", seq=2), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "monitor" and eng.mission_complete
    assert eng.on_frame(tel(1.1, 1206.0, "AUTO", seq=2), blocked_view()).requests == ()


def test_waypoint_behind_with_nothing_in_the_way_is_not_blocked() -> None:
    """A plan that must turn (the waypoint is behind) is no obstacle on the leg."""
    eng = AvoidanceEngine(MISSION)
    heading_west = Telemetry(0.0, (0.0, 300.0, -40.0), 0.0, 0.0, -math.pi / 2, -math.pi / 2,
                             13.0, "AUTO", 1)  # fmt: skip
    res = eng.on_frame(heading_west, clear_view())
    assert eng.state == "monitor" and res.requests == ()


def test_blocked_reason_counts_the_obstacle_points_near_the_line() -> None:
    """The reason counts the tracked points within their keep-out radius (margin + k-sigma)
    of AUTO's way, here the straight line ahead along body x: counted by hand."""
    eng = AvoidanceEngine(MISSION)
    res = eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    (event,) = res.events
    count = int(event.reason.split("(")[1].split()[0])
    assert "obstacle points within the margin of it" in event.reason
    pc = eng.config.planner
    expected = 0
    for ob in eng.memory.obstacles:
        rho = pc.safety_margin_m + pc.k_sigma * sigma_max_m(ob.cov_xy)
        x, y = ob.points_xy[:, 0], ob.points_xy[:, 1]
        # Distance to the segment from the MAV to the 150 m horizon along x.
        d = np.where(x < 0.0, np.hypot(x, y), np.where(x > 150.0, np.hypot(x - 150.0, y), abs(y)))
        expected += int(np.count_nonzero(d < rho))
    assert count == expected >= 1


def test_roll_mode_takes_over_only_within_its_horizon() -> None:
    """A pole 250 m down the line is beyond roll mode's 150 m horizon: AUTO flies on until
    it is nearer. Waypoint mode, which steers through the autopilot's navigation, takes
    over for it (once the block has lasted ``far_block_frames``, the pole being beyond
    ``far_block_m``)."""
    far = render_poles([(250.0, 0.0, 8.0)])
    roll = AvoidanceEngine(MISSION)
    assert roll.on_frame(tel(0.0, 0.0, "AUTO"), far).requests == ()
    assert roll.state == "monitor"
    near = render_poles([(130.0, 0.0, 8.0)])
    roll.on_frame(tel(9.2, 120.0, "AUTO"), near)
    roll = roll  # mypy: drop the narrowing of roll.state (mypy#17537)
    assert roll.state == "avoiding"
    waypoint = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", far_block_frames=1))
    waypoint.on_frame(tel(0.0, 0.0, "AUTO"), far)
    assert waypoint.state == "avoiding"


def test_a_far_block_takes_over_only_once_it_persists() -> None:
    """Waypoint mode with the far block (``far_block_frames`` 5, the default): a pole 250 m
    down the line (beyond ``far_block_m``) takes over once the leg has been blocked
    ``far_block_frames`` frames in a row; a block that lasts fewer frames (far detections
    scatter) starts nothing; a pole within ``far_block_m`` takes over at the first frame."""
    cfg = EngineConfig(command="waypoint")
    assert cfg.far_block_frames == 5
    assert 130.0 < cfg.far_block_m < 250.0
    far = render_poles([(250.0, 0.0, 8.0)])
    eng = AvoidanceEngine(MISSION, cfg)
    t, east = 0.0, 0.0
    for _ in range(cfg.far_block_frames - 1):
        assert eng.on_frame(tel(t, east, "AUTO"), far).requests == ()
        t, east = t + 0.1, east + 1.3
    assert eng.state == "monitor"
    eng.memory = type(eng.memory)()  # the far points moved off the line
    eng.on_frame(tel(t, east, "AUTO"), clear_view())
    t, east = t + 0.1, east + 1.3
    for _ in range(cfg.far_block_frames - 1):  # the count starts again
        eng.on_frame(tel(t, east, "AUTO"), far)
        t, east = t + 0.1, east + 1.3
    assert eng.state == "monitor"
    res = eng.on_frame(tel(t, east, "AUTO"), far)
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "avoiding"
    assert any(isinstance(c, SetMode) and c.mode == "GUIDED" for c in res.requests)
    near = AvoidanceEngine(MISSION, cfg)
    near.on_frame(tel(0.0, 0.0, "AUTO"), render_poles([(130.0, 0.0, 8.0)]))
    assert near.state == "avoiding"


def test_no_take_over_during_the_take_off() -> None:
    """The leg is blocked while the current item is the NAV_TAKEOFF (seq 1): the engine waits
    (ArduPlane in GUIDED on the runway never takes off) and takes over once AUTO flies the
    waypoint's leg itself."""
    mission = [Waypoint(2, (0.0, 600.0, -40.0)), Waypoint(3, (0.0, 1200.0, -40.0))]
    eng = AvoidanceEngine(mission)
    eng.set_mission(mission, items=4, hold_seqs=[1])
    res = eng.on_frame(tel(0.0, 0.0, "AUTO", seq=1), blocked_view())
    assert eng.state == "monitor" and not res.requests and not res.leg_clear
    res = eng.on_frame(tel(0.1, 1.0, "AUTO", seq=2), blocked_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "avoiding"
    assert any(isinstance(c, SetMode) and c.mode == "GUIDED" for c in res.requests)


def _heading(t: float, east: float, mode: str, yaw_deg: float) -> Telemetry:
    yaw = math.radians(yaw_deg)
    return Telemetry(t, (0.0, east, -40.0), 0.0, 0.0, yaw, yaw, 13.0, mode, 1)


def _take_over_hand_back_and_block_again(eng: AvoidanceEngine, reblock_s: float) -> None:
    """Blocked, then handed back heading 60 deg off the waypoint's bearing (allowed: the
    first hand-back only needs it within 100 deg), then blocked again at ``reblock_s``."""
    eng.on_frame(_heading(0.0, 0.0, "AUTO", 90.0), blocked_view())
    assert eng.state == "avoiding"
    eng.memory = type(eng.memory)()
    for k in range(1, 4):
        eng.on_frame(_heading(0.1 * k, 5.0, "GUIDED", 30.0), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "rejoining"
    eng.on_frame(_heading(1.0, 10.0, "AUTO", 30.0), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "monitor"
    eng.on_frame(_heading(reblock_s, 20.0, "AUTO", 90.0), blocked_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "avoiding"
    eng.memory = type(eng.memory)()


def test_after_a_bounce_the_hand_back_waits_for_the_waypoint_ahead() -> None:
    """Issue 10 (forest-s19, waypoint mode): handed back, AUTO's turn showed an obstacle
    memory had not held, GUIDED again, and so on every 15 s. After such a bounce the next
    hand-back needs the waypoint within 30 deg of the heading, where the camera sees the line.
    (The rule as it stands without ``rejoin_in_view``, which asks that of every hand-back.)"""
    eng = AvoidanceEngine(MISSION, EngineConfig(clear_frames_to_rejoin=3, rejoin_in_view=False))
    _take_over_hand_back_and_block_again(eng, reblock_s=5.0)  # 4 s after the hand-back
    for k in range(1, 6):
        eng.on_frame(_heading(5.0 + 0.1 * k, 25.0, "GUIDED", 30.0), clear_view())
    assert eng.state == "avoiding"  # 60 deg off: not yet
    for k in range(1, 4):
        eng.on_frame(_heading(6.0 + 0.1 * k, 30.0, "GUIDED", 70.0), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "rejoining"  # 20 deg off: the line is in view


def test_a_block_long_after_the_hand_back_is_no_bounce() -> None:
    eng = AvoidanceEngine(MISSION, EngineConfig(clear_frames_to_rejoin=3, rejoin_in_view=False))
    _take_over_hand_back_and_block_again(eng, reblock_s=60.0)  # 59 s later: a new obstacle
    for k in range(1, 4):
        eng.on_frame(_heading(60.0 + 0.1 * k, 25.0, "GUIDED", 30.0), clear_view())
    assert eng.state == "rejoining"


def test_the_bounce_rule_lapses_near_the_waypoint_and_after_its_hold() -> None:
    """Within ``bounce_exempt_m`` of the waypoint (a MAV loitering round it has it abeam)
    and ``bounce_hold_s`` after the bounce, the plain 100 deg rule applies again (without
    ``rejoin_in_view``)."""
    near = [Waypoint(1, (0.0, 130.0, -40.0)), Waypoint(2, (0.0, 1200.0, -40.0))]
    eng = AvoidanceEngine(near, EngineConfig(clear_frames_to_rejoin=3, rejoin_in_view=False))
    _take_over_hand_back_and_block_again(eng, reblock_s=5.0)
    for k in range(1, 4):  # 105 m from the waypoint, 60 deg off
        eng.on_frame(_heading(5.0 + 0.1 * k, 25.0, "GUIDED", 30.0), clear_view())
    assert eng.state == "rejoining"

    eng = AvoidanceEngine(
        MISSION, EngineConfig(clear_frames_to_rejoin=3, bounce_hold_s=20.0, rejoin_in_view=False)
    )
    _take_over_hand_back_and_block_again(eng, reblock_s=5.0)
    for k in range(1, 4):  # 15 s after the bounce: still held
        eng.on_frame(_heading(20.0 + 0.1 * k, 25.0, "GUIDED", 30.0), clear_view())
    assert eng.state == "avoiding"
    for k in range(1, 4):  # 26 s after: lapsed
        eng.on_frame(_heading(31.0 + 0.1 * k, 25.0, "GUIDED", 30.0), clear_view())
    eng = eng  # mypy: drop the narrowing of eng.state (mypy#17537)
    assert eng.state == "rejoining"


def _segment_point_distance_m(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    d = b - a
    t = float(np.clip(np.dot(p - a, d) / np.dot(d, d), 0.0, 1.0))
    return float(np.hypot(*(a + t * d - p)))


def test_roll_mode_steers_for_a_far_clear_point_on_the_plan() -> None:
    eng = AvoidanceEngine(MISSION, EngineConfig(command="roll"))
    now = tel(0.0, 0.0, "AUTO")
    eng.on_frame(now, blocked_view())
    eng.on_frame(tel(0.1, 1.3, "GUIDED"), blocked_view())
    now = tel(0.1, 1.3, "GUIDED")
    assert eng.state == "avoiding"
    target = eng.pursuit_ne
    assert target is not None
    pos = np.array(now.pos_ned[:2])
    # On the plan, at least roll_pursuit_min_m ahead, and the straight way there passes the
    # pole (80 m ahead, radius 8) outside the 8 m margin: it cuts the plan's corners only
    # where that is clear.
    path = eng.path_ned[:, :2]
    on_plan = min(_segment_point_distance_m(a, b, target) for a, b in itertools.pairwise(path))
    assert on_plan < 1e-6
    assert float(np.hypot(*(target - pos))) >= eng.config.roll_pursuit_min_m
    assert _segment_point_distance_m(pos, target, np.array([0.0, 80.0])) > 16.0
    # The roll command turns towards it (positive roll: to the right, east-bound: south).
    cmd = eng.on_telemetry(now)
    assert cmd is not None
    bearing = math.atan2(target[1] - pos[1], target[0] - pos[0]) - now.yaw_rad
    bearing = math.atan2(math.sin(bearing), math.cos(bearing))
    assert abs(bearing) > math.radians(5)
    assert math.copysign(1.0, cmd.roll_rad) == math.copysign(1.0, bearing)


def test_roll_pursuit_off_follows_the_plans_segments() -> None:
    eng = AvoidanceEngine(MISSION, EngineConfig(command="roll", roll_pursuit_min_m=0.0))
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    eng.on_frame(tel(0.1, 1.3, "GUIDED"), blocked_view())
    assert eng.state == "avoiding"
    assert eng.pursuit_ne is None
    assert eng.on_telemetry(tel(0.1, 1.3, "GUIDED")) is not None


def test_roll_pursuit_waits_while_the_mav_crabs_in_a_crosswind() -> None:
    eng = AvoidanceEngine(MISSION, EngineConfig(command="roll"))
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())

    def crabbing(t: float, east: float, crab_deg: float) -> Telemetry:
        course = math.pi / 2 + math.radians(crab_deg)
        return Telemetry(t, (0.0, east, -40.0), 0.0, 0.0, math.pi / 2, course, 13.0, "GUIDED", 1)

    eng.on_frame(crabbing(0.1, 1.3, 20.0), blocked_view())
    assert eng.state == "avoiding"
    assert eng.pursuit_ne is None  # 20 deg of crab: the plan's segments
    eng.on_frame(crabbing(0.2, 2.6, 10.0), blocked_view())
    assert eng.pursuit_ne is not None
    # Crab measured across +-180 deg: flying south, the heading just one side of 180 deg and
    # the course just the other, 5.7 deg apart (not 354).
    south = AvoidanceEngine([Waypoint(1, (-600.0, 0.0, -40.0))], EngineConfig(command="roll"))

    def southward(t: float, north: float, mode: str) -> Telemetry:
        yaw, course = math.pi - 0.05, -math.pi + 0.05
        return Telemetry(t, (north, 0.0, -40.0), 0.0, 0.0, yaw, course, 13.0, mode, 1)

    south.on_frame(southward(0.0, 0.0, "AUTO"), blocked_view())
    south.on_frame(southward(0.1, -1.3, "GUIDED"), blocked_view())
    assert south.state == "avoiding"
    assert south.pursuit_ne is not None


def _walled_engine(wall_x_m: float) -> AvoidanceEngine:
    """Waypoint mode with the escape targets on (``escape_bearings``, off by default), heading
    east at the origin, memory holding one wall of points across
    the whole way ahead at ``wall_x_m`` (body frame), y from -150 to 150 m, 1 m apart."""
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", escape_bearings=36))
    ys = np.arange(-150.0, 150.1, 1.0)
    pts = np.column_stack([np.full(ys.shape, wall_x_m), ys])
    wall = TrackedObstacle(0, pts, pts.mean(axis=0), np.eye(2) * 0.25, 0.0, 0.0)
    eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, math.pi / 2, 0.0), (wall,), 1)
    # What the planning helpers read: memory in the planning frame, which on_frame sets
    # (the course is the heading here, so the two frames agree).
    eng._obstacles = eng.memory.obstacles
    return eng


def _margin_m(eng: AvoidanceEngine, target_ne: np.ndarray, t: Telemetry) -> float:
    """Hand check: AUTO's way to the target (turn, then line), sampled every 0.5 m, against
    every wall point: least distance less the keep-out radius (margin + k sigma)."""
    from gcs_guidance.core.geometry import ned_to_unrolled_xy
    from gcs_guidance.core.guidance import auto_rejoin_path_xy

    goal = ned_to_unrolled_xy(np.asarray(target_ne) - np.array(t.pos_ned[:2]), t.yaw_rad)
    path = auto_rejoin_path_xy(goal, eng._turn_radius_m(t), step_rad=0.01)
    seg = np.diff(path, axis=0)
    n = np.maximum((np.hypot(seg[:, 0], seg[:, 1]) / 0.5).astype(int), 1)
    samples = np.concatenate(
        [
            path[k] + np.linspace(0.0, 1.0, n[k], endpoint=False)[:, None] * seg[k]
            for k in range(len(seg))
        ]
    )
    pts = eng.memory.obstacles[0].points_xy
    d = np.min(
        np.hypot(samples[:, None, 0] - pts[None, :, 0], samples[:, None, 1] - pts[None, :, 1])
    )
    pc = eng.config.planner
    return float(d - (pc.safety_margin_m + pc.k_sigma * 0.5))


def test_with_no_path_the_escape_turns_away_clear_of_a_wall_across_the_way() -> None:
    # A wall 60 m ahead from one side of the map to the other: no way through. The escape
    # target (100 m away) is the one nearest the waypoint whose way, turn then line, keeps
    # the keep-out radius and (nearly) the whole capped margin beyond it; the next bearing
    # towards the waypoint (10 deg) does not.
    eng = _walled_engine(60.0)
    cfg = eng.config
    t = tel(0.0, 0.0, "GUIDED")
    target = eng._escape_target(t, np.array([600.0, 0.0]))
    bearing = math.atan2(target[1], target[0]) - t.yaw_rad
    assert abs(math.degrees(bearing)) > 60.0
    enough = cfg.escape_margin_cap_m - cfg.escape_tolerance_m
    assert _margin_m(eng, target, t) >= enough
    nearer = t.yaw_rad + bearing - math.copysign(math.radians(10.0), bearing)
    assert _margin_m(eng, 100.0 * np.array([math.cos(nearer), math.sin(nearer)]), t) < enough


def test_the_escape_keeps_its_side_while_the_waypoint_swaps_sides() -> None:
    # The same wall, the waypoint just left then just right of the nose, frame by frame:
    # the escape stays on the side it took (no swing), until it has not escaped for
    # escape_hold_s, when the waypoint's side decides afresh.
    eng = _walled_engine(90.0)
    left, right = np.array([600.0, -5.0]), np.array([600.0, 5.0])
    first = eng._escape_target(tel(0.0, 0.0, "GUIDED"), left)
    side = math.copysign(1.0, first[0])  # north (left of an eastbound MAV) or south
    assert side > 0
    for k in range(1, 6):
        goal = right if k % 2 else left
        again = eng._escape_target(tel(0.1 * k, 0.0, "GUIDED"), goal)
        assert math.copysign(1.0, again[0]) == side
    later = eng._escape_target(tel(0.5 + eng.config.escape_hold_s + 0.1, 0.0, "GUIDED"), right)
    assert later[0] < 0  # south: the waypoint's side


def test_the_reposition_point_sent_lies_beyond_the_target_on_its_bearing() -> None:
    # A pole 80 m ahead: the DO_REPOSITION target (the farthest clear point of the plan,
    # 45-200 m away) is sent moved out along the ray from the vehicle to 200 m
    # (reposition_aim_m), where an autopilot still flies straight at it; a target already
    # beyond goes unchanged.
    eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint"))
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    assert eng.state == "avoiding"
    sent = [
        c
        for c in eng.on_frame(tel(0.1, 1.3, "GUIDED"), blocked_view()).requests
        if isinstance(c, Reposition)
    ]
    assert len(sent) == 1
    target = np.array(eng._last_reposition)
    pos = np.array([0.0, 1.3])
    d_target = float(np.hypot(*(target - pos)))
    assert d_target < eng.config.reposition_aim_m  # so the point is moved out
    aim = np.array(sent[0].pos_ned[:2])
    d_aim = float(np.hypot(*(aim - pos)))
    assert d_aim == pytest.approx(max(d_target, eng.config.reposition_aim_m))
    # Same bearing: the cross product of the two rays is zero.
    (tx, ty), (ax, ay) = target - pos, aim - pos
    assert abs(tx * ay - ty * ax) / (d_target * d_aim) < 1e-9
    off = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", reposition_aim_m=0.0))
    off.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    plain = [
        c
        for c in off.on_frame(tel(0.1, 1.3, "GUIDED"), blocked_view()).requests
        if isinstance(c, Reposition)
    ]
    assert off._last_reposition is not None
    assert np.allclose(plain[0].pos_ned[:2], off._last_reposition)


@pytest.mark.parametrize("plan_frame", ["course", "heading"])
def test_in_a_crosswind_the_plan_follows_the_track_not_the_nose(plan_frame: PlanFrame) -> None:
    # The same place and the same track over the ground (course east), the nose on the
    # track or crabbed 25 deg upwind; memory holds a pole 10 m right of the track, 70 m
    # on. Planned in the course frame the path over the ground is the same whatever the
    # crab; planned from the nose it turns with the nose.
    from gcs_guidance.core.geometry import ned_to_unrolled_xy
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    angles = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    pole_ne = np.array([-10.0, 70.0]) + 5.0 * np.column_stack([np.cos(angles), np.sin(angles)])
    paths = []
    for yaw in (math.pi / 2, math.pi / 2 - math.radians(25.0)):
        eng = AvoidanceEngine(MISSION, EngineConfig(plan_frame=plan_frame))
        pts = ned_to_unrolled_xy(pole_ne, yaw)
        pole = TrackedObstacle(0, pts, pts.mean(axis=0), np.eye(2) * 0.25, 0.0, 0.0)
        eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, yaw, 0.0), (pole,), 1)
        t = Telemetry(0.0, (0.0, 0.0, -40.0), 0.0, 0.0, yaw, math.pi / 2, 13.0, "AUTO", 1)
        res = eng.on_frame(t, clear_view())
        assert res.plan is not None and res.plan.status == "ok"
        # The plan goes round the pole, on either frame.
        assert eng.state == "avoiding"
        paths.append(res.path_ned[:, :2])
    same = paths[0].shape == paths[1].shape and np.allclose(paths[0], paths[1], atol=1e-6)
    assert same == (plan_frame == "course")


def test_plan_frame_is_checked() -> None:
    with pytest.raises(InvalidInputError, match="plan_frame"):
        EngineConfig(plan_frame="nose")  # type: ignore[arg-type]


@pytest.mark.parametrize("no_path_margin_m", [4.0, 8.0])
def test_with_no_path_at_the_full_margin_a_narrower_one_flies_the_gap(
    no_path_margin_m: float,
) -> None:
    # A wall across the whole way 40 m ahead with a 40 m gap dead ahead: the map's cells
    # there are about 15 m wide, so at the full 8 m margin (plus 2 sigma = 1 m) the gap's
    # cells touch the wall's keep-out and there is no path; at 4 m there is one, through the
    # gap. At 8 m (the planner's own margin) the narrower plan is off.
    from gcs_guidance.core.geometry import ned_to_unrolled_xy
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    ys = np.concatenate([np.arange(-200.0, -19.99, 1.0), np.arange(20.0, 200.01, 1.0)])
    pts = np.column_stack([np.full(ys.shape, 40.0), ys])
    eng = AvoidanceEngine(MISSION, EngineConfig(no_path_margin_m=no_path_margin_m))
    wall = TrackedObstacle(0, pts, pts.mean(axis=0), np.eye(2) * 0.25, 0.0, 0.0)
    eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, math.pi / 2, 0.0), (wall,), 1)
    res = eng.on_frame(tel(0.0, 0.0, "AUTO"), clear_view())
    assert res.plan is not None
    if no_path_margin_m >= eng.config.planner.safety_margin_m:
        assert res.plan.status == "no_path"
        return
    assert res.plan.status == "ok"
    # Hand check on the flown path (body frame): it crosses the wall's line inside the gap,
    # and no wall point is nearer to it than the narrow margin plus 2 sigma (1 m).
    path = ned_to_unrolled_xy(res.path_ned[:, :2], math.pi / 2)
    k = int(np.flatnonzero(path[:, 0] >= 40.0)[0])
    a, b = path[k - 1], path[k]
    y_cross = a[1] + (b[1] - a[1]) * (40.0 - a[0]) / (b[0] - a[0])
    assert abs(y_cross) < 20.0
    samples = np.concatenate(
        [np.linspace(path[i], path[i + 1], 200) for i in range(path.shape[0] - 1)]
    )
    nearest = np.min(np.hypot(*(samples[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)))
    assert nearest >= no_path_margin_m + 1.0


@pytest.mark.parametrize(("crab_deg", "clear"), [(0.0, True), (25.0, False), (-15.0, True)])
def test_after_a_bounce_the_rejoin_wants_the_waypoint_in_view_of_the_nose(
    crab_deg: float, clear: bool
) -> None:
    # A bounce a second ago; the waypoint 300 m out, 20 deg right of the track, nothing in
    # memory. The bounce rule (30 deg) is about what the camera sees: with the track 25 deg
    # right of the nose the waypoint is 45 deg off it, out of the rule; 15 deg left, 5 deg.
    eng = AvoidanceEngine(MISSION, EngineConfig())
    eng._bounces, eng._bounce_s = 1, 0.0
    eng._crab_rad = math.radians(crab_deg)
    goal = 300.0 * np.array([math.cos(math.radians(20.0)), math.sin(math.radians(20.0))])
    assert eng._rejoin_clear(tel(1.0, 0.0, "GUIDED"), goal) is clear


@pytest.mark.parametrize(("off_deg", "in_view"), [(45.0, False), (20.0, True)])
def test_rejoin_in_view_wants_the_waypoint_in_view_without_a_bounce(
    off_deg: float, in_view: bool
) -> None:
    # No bounce, nothing in memory; the waypoint 300 m out, ``off_deg`` right of the nose.
    # The plain rule hands back up to 100 deg off; ``rejoin_in_view`` (the default, in
    # waypoint mode only) only within 30 deg.
    goal = 300.0 * np.array([math.cos(math.radians(off_deg)), math.sin(math.radians(off_deg))])
    here = tel(1.0, 0.0, "GUIDED")
    for plain_cfg in (
        EngineConfig(command="waypoint", rejoin_in_view=False),
        EngineConfig(command="roll"),
    ):
        assert AvoidanceEngine(MISSION, plain_cfg)._rejoin_clear(here, goal)
    viewed = AvoidanceEngine(MISSION, EngineConfig(command="waypoint"))
    assert viewed.config.rejoin_in_view
    assert viewed._rejoin_clear(here, goal) is in_view
    # Within bounce_exempt_m (120 m) of the waypoint it is not asked for.
    assert viewed._rejoin_clear(here, goal * (100.0 / 300.0))


def _gapped_wall_engine(gap_m: float, **config: Any) -> AvoidanceEngine:
    """Waypoint mode heading east at the origin, memory holding a wall 80 m ahead across the
    whole way (body y from -200 to 200 m, points 1 m apart) but for a gap ``gap_m`` wide
    whose near edge is 5 m right of the nose. ``config``: more ``EngineConfig`` fields."""
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", **config))
    ys = np.concatenate([np.arange(-200.0, 5.01, 1.0), np.arange(5.0 + gap_m, 200.01, 1.0)])
    pts = np.column_stack([np.full(ys.shape, 80.0), ys])
    wall = TrackedObstacle(0, pts, pts.mean(axis=0), np.eye(2) * 0.25, 0.0, 0.0)
    eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, math.pi / 2, 0.0), (wall,), 1)
    eng._obstacles = eng.memory.obstacles  # the planning frame: the course is the heading
    return eng


def test_a_shortcut_flies_through_a_gap_the_cells_close() -> None:
    # A 50 m gap: less a keep-out each side (8 m + 2 sigma = 9 m, plus the shortcut's 8 m)
    # 16 m of it is free. The way (out to the shortcut point, then on to the waypoint)
    # crosses the wall inside the gap, and both lines pass every wall point outside its
    # keep-out plus the extra margin (hand check, sampled every 0.25 m).
    eng = _gapped_wall_engine(50.0)
    t = tel(0.0, 0.0, "GUIDED")
    found = eng._shortcut(t, MISSION[0], math.inf)
    assert found is not None
    target_ne, cost_m = found
    pos, goal = np.array([0.0, 0.0]), np.array(MISSION[0].pos_ned[:2])
    target = np.asarray(target_ne[:2])
    assert cost_m == pytest.approx(float(np.hypot(*target) + np.hypot(*(goal - target))))
    edge_m = eng._reach_limit_m(None)  # the line on is judged as far as the map reaches
    on_end = goal * min(1.0, edge_m / float(np.hypot(*goal)))
    # Where the way crosses the wall (east 80 m, x ahead is east): its body y (right: south).
    a, b = (pos, target) if target[1] >= 80.0 else (target, on_end)
    south_m = -(a[0] + (b[0] - a[0]) * (80.0 - a[1]) / (b[1] - a[1]))
    assert 5.0 < south_m < 55.0
    pts = eng.memory.obstacles[0].points_xy
    pc, cfg = eng.config.planner, eng.config
    keep_out = pc.safety_margin_m + pc.k_sigma * 0.5 + cfg.shortcut_extra_margin_m
    edge_m = eng._reach_limit_m(None)  # the line on is judged as far as the map reaches
    on_end = target + (goal - target) * min(1.0, edge_m / float(np.hypot(*(goal - target))))
    for a, b in ((pos, target), (target, on_end)):
        a_body = np.array([a[1], -a[0]])  # NED (north, east) -> body (x east, y south)
        b_body = np.array([b[1], -b[0]])
        n = int(np.hypot(*(b - a)) / 0.25) + 2
        samples = np.linspace(a_body, b_body, n)
        nearest = np.min(np.hypot(*(samples[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)))
        assert nearest >= keep_out - 0.3  # 0.25 m sampling, 1 m point spacing
    # Bounded below the cheapest clear way: none.
    assert eng._shortcut(t, MISSION[0], cost_m - 1.0) is None
    # A 15 m gap is closed at every margin: no shortcut.
    assert _gapped_wall_engine(15.0)._shortcut(t, MISSION[0], math.inf) is None


def _chosen(eng: AvoidanceEngine, t: Telemetry, plan_point: np.ndarray) -> np.ndarray:
    chosen = eng._shortcut_or(t, MISSION[0], plan_point)
    assert chosen is not None
    return chosen


def _plan_of_length(length_m: float) -> np.ndarray:
    """A plan (NED, (3, 3)) from the origin to the waypoint 600 m east, over an apex north of
    the line, ``length_m`` long (at least 600 m)."""
    apex_north = math.sqrt(max((length_m / 2.0) ** 2 - 300.0**2, 0.0))
    return np.array([[0.0, 0.0, -40.0], [apex_north, 300.0, -40.0], [0.0, 600.0, -40.0]])


def test_the_shortcut_replaces_the_plan_only_when_it_is_much_shorter() -> None:
    t = tel(0.0, 0.0, "GUIDED")
    eng = _gapped_wall_engine(50.0)
    found = eng._shortcut(t, MISSION[0], math.inf)
    assert found is not None
    shortcut, cost_m = found
    plan_point = np.array([-100.0, 100.0, -40.0])
    gain = eng.config.shortcut_gain
    # A plan round the wall's end (250 m north, then to the waypoint): far longer.
    eng._path_ned = np.array([[0.0, 0.0, -40.0], [250.0, 80.0, -40.0], [0.0, 600.0, -40.0]])
    assert np.allclose(_chosen(eng, t, plan_point), shortcut)
    # A plan that the shortcut beats by less than the gain, more than half of it: a fresh
    # engine flies the plan, the one already on the shortcut stays on it...
    between = cost_m / (1.0 - 0.75 * gain)
    fresh = _gapped_wall_engine(50.0)
    fresh._path_ned = _plan_of_length(between)
    assert np.allclose(_chosen(fresh, t, plan_point), plan_point)
    eng._path_ned = _plan_of_length(between)
    assert np.allclose(_chosen(eng, t, plan_point), shortcut)
    # ... until it beats the plan by less than half the gain.
    eng._path_ned = _plan_of_length(cost_m / (1.0 - 0.25 * gain))
    assert np.allclose(_chosen(eng, t, plan_point), plan_point)
    eng._path_ned = _plan_of_length(between)
    assert np.allclose(_chosen(eng, t, plan_point), plan_point)
    # Off: the plan's point, whatever the plan.
    off = _gapped_wall_engine(50.0, shortcut_ranges_m=())
    assert off._shortcut(t, MISSION[0], math.inf) is None
    off._path_ned = eng._path_ned
    assert np.allclose(_chosen(off, t, plan_point), plan_point)


def _flown_to(eng: AvoidanceEngine, t: float, north_m: float, east_m: float) -> Telemetry:
    """The vehicle of ``_gapped_wall_engine`` moved to (north, east), still heading east:
    the wall's points shifted into its new body frame (x east, y south); its telemetry."""
    from dataclasses import replace

    (wall,) = eng.memory.obstacles
    shift = np.array([east_m, -north_m])
    eng._obstacles = (replace(wall, points_xy=wall.points_xy - shift),)
    return Telemetry(
        t, (north_m, east_m, -40.0), 0.0, 0.0, math.pi / 2, math.pi / 2, 13.0, "GUIDED", 1
    )


def test_the_shortcut_in_force_is_kept_while_clear_then_replaced() -> None:
    # A shortcut point 150 m out in force (the cheapest of those 150 m out), where a fresh
    # choice takes one 60 m out. The vehicle flies on towards it: it stays the target while
    # the way to it and on stays clear; once the vehicle is nearer to it than the nearest
    # shortcut range (60 m), a fresh one is chosen.
    plan = np.array([[0.0, 0.0, -40.0], [250.0, 80.0, -40.0], [0.0, 600.0, -40.0]])
    far = _gapped_wall_engine(50.0, shortcut_ranges_m=(150.0,))
    far._path_ned = plan
    first = _chosen(far, _flown_to(far, 0.0, 0.0, 0.0), np.zeros(3))
    away_m = float(np.hypot(*first[:2]))
    assert away_m == pytest.approx(150.0)
    eng = _gapped_wall_engine(50.0)
    eng._path_ned = plan
    eng._shortcut_ne = first
    for k, f in enumerate((0.0, 0.1, 0.2, 0.35)):
        fresh = _gapped_wall_engine(50.0)
        fresh._path_ned = plan
        here = _flown_to(fresh, 1.0 + k, f * first[0], f * first[1])
        assert not np.allclose(_chosen(fresh, here, np.zeros(3)), first)
        at = _flown_to(eng, 1.0 + k, f * first[0], f * first[1])
        assert np.allclose(_chosen(eng, at, np.zeros(3)), first)
    near = 1.0 - 59.0 / away_m
    close = _flown_to(eng, 9.0, near * first[0], near * first[1])
    again = eng._shortcut_or(close, MISSION[0], np.zeros(3))
    assert again is None or not np.allclose(again, first)


@pytest.mark.parametrize(
    ("hits", "ahead_m", "takes_over"),
    [(1, 180.0, False), (2, 180.0, True), (1, 50.0, True)],
)
def test_an_obstacle_counts_once_seen_in_two_frames_or_near(
    hits: int, ahead_m: float, takes_over: bool
) -> None:
    # A pole of radius 3 m on the mission line, remembered from ``hits`` frames; the view
    # now is clear (waypoint mode: the whole map is the block horizon). With
    # ``confirm_hits`` 2 it blocks the leg once seen twice, or at once within
    # ``confirm_near_m`` (60 m); with confirmation off it always does.
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    ang = np.linspace(0.0, 2.0 * math.pi, 24, endpoint=False)
    centre = np.array([ahead_m, 0.0])
    pts = centre + 3.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    pole = TrackedObstacle(0, pts, centre, np.eye(2) * 0.25, 0.0, 0.0, hits)
    for cfg, expected in (
        (EngineConfig(command="waypoint", confirm_hits=2), takes_over),
        (EngineConfig(command="waypoint", confirm_hits=1), True),
    ):
        eng = AvoidanceEngine(MISSION, cfg)
        eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, math.pi / 2, 0.0), (pole,), 1)
        eng.on_frame(tel(0.0, 0.0, "AUTO"), clear_view())
        assert (eng.state == "avoiding") is expected, (cfg.confirm_hits, hits, ahead_m)
        assert len(eng.memory.obstacles) == 1  # remembered either way


def test_confirmation_is_checked() -> None:
    with pytest.raises(InvalidInputError):
        EngineConfig(confirm_hits=0)
    with pytest.raises(InvalidInputError):
        EngineConfig(confirm_near_m=-1.0)


def _pole_engine(north_m: float, **config: Any) -> tuple[AvoidanceEngine, Waypoint]:
    """An engine heading east with a waypoint 200 m east (inside the map) and a pole of
    radius 5 m 100 m east, ``north_m`` north of the line, in memory and in the planning
    frame; a plan in force round a box far north (560 m long)."""
    from gcs_guidance.core.tracking import ObstacleMemory, Pose2D, TrackedObstacle

    wp = Waypoint(1, (0.0, 200.0, -40.0))
    eng = AvoidanceEngine([wp], EngineConfig(command="waypoint", **config))
    ang = np.linspace(0.0, 2.0 * math.pi, 36, endpoint=False)
    centre = np.array([100.0, -north_m])  # body: x east, y south
    pts = centre + 5.0 * np.column_stack([np.cos(ang), np.sin(ang)])
    pole = TrackedObstacle(0, pts, centre, np.eye(2) * 0.25, 0.0, 0.0)
    eng.memory = ObstacleMemory(Pose2D(0.0, 0.0, math.pi / 2, 0.0), (pole,), 1)
    eng._obstacles = eng.memory.obstacles
    eng._path_ned = np.array(
        [[0.0, 0.0, -40.0], [0.0, 20.0, -40.0], [260.0, 100.0, -40.0], [0.0, 200.0, -40.0]]
    )
    return eng, wp


def _target(eng: AvoidanceEngine, t: Telemetry, wp: Waypoint, plan_point: np.ndarray) -> np.ndarray:
    chosen = eng._shortcut_or(t, wp, plan_point)
    assert chosen is not None
    return chosen


def test_the_waypoint_itself_is_the_target_when_the_autopilots_way_to_it_is_clear() -> None:
    # The plan in force is 20 + 272 + 272 = 564 m long, the waypoint 200 m dead ahead. With
    # the pole 40 m off the line (35 m from its edge, keep-out 8 m + 2 sigma = 9 m) AUTO's
    # own way, straight on, is clear: the waypoint is the target.
    t = tel(0.0, 0.0, "GUIDED")
    plan_point = np.array([100.0, 60.0, -40.0])
    eng, wp = _pole_engine(40.0)
    assert eng.config.shortcut_goal
    assert np.allclose(_target(eng, t, wp, plan_point), [0.0, 200.0, -40.0])
    # The pole 10 m off the line (5 m from its edge): the line is blocked, never the target.
    near, wp = _pole_engine(10.0)
    chosen = near._shortcut_or(t, wp, plan_point)
    assert chosen is not None and not np.allclose(chosen[:2], [0.0, 200.0])
    # A plan less than shortcut_gain longer than the straight way (225 m): the plan.
    short, wp = _pole_engine(40.0)
    short._path_ned = np.array([[0.0, 0.0, -40.0], [50.0, 100.0, -40.0], [0.0, 200.0, -40.0]])
    assert np.allclose(_target(short, t, wp, plan_point), plan_point)
    # The pole 20 m off the line (15 m from its edge): clear at the planning margin (9 m),
    # not with the shortcut's 8 m more. The waypoint is the target while the plan's way is
    # 1.5 times the straight way or more (564 m), not for a plan of 260 m.
    tight, wp = _pole_engine(20.0)
    assert tight.config.shortcut_goal_ratio == 1.5
    assert np.allclose(_target(tight, t, wp, plan_point), [0.0, 200.0, -40.0])
    tight._path_ned = np.array([[0.0, 0.0, -40.0], [82.5, 100.0, -40.0], [0.0, 200.0, -40.0]])
    assert 255.0 < float(np.sum(np.hypot(*np.diff(tight._path_ned[:, :2], axis=0).T))) < 265.0
    chosen = tight._shortcut_or(t, wp, plan_point)
    assert chosen is not None and not np.allclose(chosen[:2], [0.0, 200.0])
    # Off: the plan's point or a shortcut point, not the waypoint.
    off, wp = _pole_engine(40.0, shortcut_goal=False)
    chosen = off._shortcut_or(t, wp, plan_point)
    assert chosen is not None and not np.allclose(chosen[:2], [0.0, 200.0])


def test_ground_the_camera_has_not_looked_at_is_priced_only_where_asked() -> None:
    """``seen_plan_cost``: after one frame heading east with a +-30 deg view, a cell 60 m
    ahead is looked at (no price), one 60 m off to the side is not (priced), and nothing
    nearer than ``seen_skip_m`` or farther than ``seen_plan_m`` is priced. By default in
    waypoint mode only."""
    fov = FieldOfView(math.radians(30.0), 400.0)
    assert (
        AvoidanceEngine(MISSION, EngineConfig(), fov)._unseen_cell_cost(tel(0, 0, "AUTO")) is None
    )
    cfg = EngineConfig(command="waypoint")
    assert cfg.seen_plan_cost == 0.3
    eng = AvoidanceEngine(MISSION, cfg, fov)
    here = tel(0.0, 0.0, "AUTO")
    eng.on_frame(here, clear_view())
    cost = eng._unseen_cell_cost(here)
    assert cost is not None
    c = eng.geometry.centres_xy  # x along the yaw (east), y to its right (south)
    r, b = np.hypot(c[:, 0], c[:, 1]), np.arctan2(c[:, 1], c[:, 0])

    def cell(range_m: float, bearing_deg: float) -> int:
        return int(np.argmin(np.hypot(r - range_m, np.degrees(b) - bearing_deg)))

    assert cost[cell(60.0, 0.0)] == 0.0  # ahead, in view
    assert cost[cell(60.0, 90.0)] == pytest.approx(0.3)  # abeam: never in view
    assert cost[cell(60.0, -150.0)] == pytest.approx(0.3)  # behind
    assert np.all(cost[r < cfg.seen_skip_m] == 0.0)
    assert np.all(cost[r > cfg.seen_plan_m] == 0.0)
    # Turned 90 deg right (now heading south) at the same place: what was abeam is ahead.
    south = Telemetry(0.1, (0.0, 0.0, -40.0), 0.0, 0.0, math.pi, math.pi, 13.0, "AUTO", 1)
    eng.on_frame(south, DepthMap(np.full((20, 20), np.inf), 17.3, 0.0, 0.0, math.pi, 13.0))
    cost = eng._unseen_cell_cost(here)
    assert cost is not None
    assert cost[cell(60.0, 90.0)] == 0.0
    assert cost[cell(60.0, 0.0)] == 0.0  # still looked at from the first frame
    # Roll mode, by default: no price, and no grid kept.
    roll = AvoidanceEngine(MISSION, EngineConfig(), fov)
    roll.on_frame(here, clear_view())
    assert roll._unseen_cell_cost(here) is None and roll._seen is None
    # Roll mode when asked (``seen_plan_roll``), and waypoint mode at a price of 0: as asked.
    asked = AvoidanceEngine(MISSION, EngineConfig(seen_plan_roll=True), fov)
    asked.on_frame(here, clear_view())
    priced = asked._unseen_cell_cost(here)
    assert priced is not None and priced[cell(60.0, 90.0)] == pytest.approx(0.3)
    free = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", seen_plan_cost=0.0), fov)
    free.on_frame(here, clear_view())
    assert free._unseen_cell_cost(here) is None and free._seen is None


def test_cells_away_from_the_path_in_force_are_priced_while_avoiding() -> None:
    """``corridor_cost``: with a path in force that swings 80 m north of the mission line,
    a cell is priced exactly when its centre lies over ``corridor_m`` from that path (the
    rest of it, then the waypoint), judged by shapely as the oracle; never in monitor, for
    another waypoint, or at a price of 0."""
    from shapely.geometry import LineString, Point

    cfg = EngineConfig()
    assert (cfg.corridor_cost, cfg.corridor_m) == (0.2, 30.0)
    eng = AvoidanceEngine(MISSION, cfg, FieldOfView(math.radians(30.0), 400.0))
    here = tel(0.0, 0.0, "GUIDED")
    wp = MISSION[0]
    path_ne = np.array([[0.0, 0.0], [80.0, 150.0], [0.0, 400.0]])  # north, east (m)
    eng._committed = (wp.seq, path_ne)
    assert eng._corridor_cost(here, here.yaw_rad, wp) is None  # monitor: no path in force
    eng.state = "avoiding"
    cost = eng._corridor_cost(here, here.yaw_rad, wp)
    assert cost is not None
    # The path and the waypoint in the planning frame (heading east: x east, y south).
    way = LineString([(e, -n) for n, e in [*path_ne.tolist(), list(wp.pos_ned[:2])]])
    c = eng.geometry.centres_xy
    far = np.array([way.distance(Point(x, y)) > cfg.corridor_m for x, y in c.tolist()])
    assert far.any() and (~far).any()
    assert np.array_equal(cost, np.where(far, cfg.corridor_cost, 0.0))

    # By hand: the path's first segment runs from the vehicle to (x 150, y -80), 170 m.
    # The cell centred near (87.6, -8.6) lies |87.6 * -80 + 8.6 * 150| / 170 = 33.6 m from
    # it (priced); the one near (107.2, -32.5), |107.2 * -80 + 32.5 * 150| / 170 = 21.8 m.
    def cell(x: float, y: float) -> int:
        return int(np.argmin(np.hypot(c[:, 0] - x, c[:, 1] - y)))

    assert cost[cell(87.6, -8.6)] == pytest.approx(0.2)
    assert cost[cell(107.2, -32.5)] == 0.0
    # Another waypoint's path, or no price: nothing.
    assert eng._corridor_cost(here, here.yaw_rad, MISSION[1]) is None
    eng.config = EngineConfig(corridor_cost=0.0)
    assert eng._corridor_cost(here, here.yaw_rad, wp) is None


def test_in_a_blind_crab_a_way_flown_straight_keeps_to_looked_at_ground() -> None:
    """``seen_way_crab_rad`` (at 15 deg): flying east (course 90 deg) with the nose at 60 deg, a 30
    deg crab puts the track on the right edge of the +-30 deg view. After one frame, a target
    100 m out at 45 deg (the way turns left, toward the nose) lies on looked-at ground; one at
    120 deg (the way turns right, into the crab side) and one dead along the track (on the
    view's edge, inside its 6 m inset) do not. Neither counts in a 10 deg crab, nor with the
    rule off (its default). The DO_REPOSITION target is then the farthest plan point with such a
    way, and with none, the farthest clear one as before."""
    fov = FieldOfView(math.radians(30.0), 400.0)

    def crabbing(crab_deg: float) -> Telemetry:
        yaw = math.pi / 2 - math.radians(crab_deg)
        return Telemetry(0.0, (0.0, 0.0, -40.0), 0.0, 0.0, yaw, math.pi / 2, 13.0, "GUIDED", 1)

    def at(bearing_deg: float, range_m: float = 100.0) -> np.ndarray:
        b = math.radians(bearing_deg)
        return np.array([range_m * math.cos(b), range_m * math.sin(b)])

    targets = np.stack([at(45.0), at(120.0), at(90.0)])

    on = math.radians(15.0)

    def judged(crab_deg: float, **config: Any) -> list[bool]:
        config.setdefault("seen_way_crab_rad", on)
        eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", **config), fov)
        t = crabbing(crab_deg)
        eng.on_frame(t, DepthMap(np.full((20, 20), np.inf), 17.3, 0.0, 0.0, t.yaw_rad, 13.0))
        ptel = Telemetry(0.0, t.pos_ned, 0.0, 0.0, math.pi / 2, math.pi / 2, 13.0, "GUIDED", 1)
        return [bool(v) for v in eng._flights_clear(ptel, targets)]

    assert EngineConfig().seen_way_crab_rad == math.inf  # off by default
    assert judged(30.0) == [True, False, False]
    assert judged(10.0) == [True, True, True]
    assert judged(30.0, seen_way_crab_rad=math.inf) == [True, True, True]

    # The target: along a plan that bends left to 45 deg for 100 m, then right to 135 deg, the
    # farthest candidate within ``reposition_max_m`` (200 m) along it (every 10 m from
    # ``reposition_min_m``, 45 m: 195 m) is (3.5, 137.9) m, 1.5 deg off the track: in still air the
    # target, in the blind crab not (its way lies on the view's edge); there it is the farthest one
    # whose way keeps to the view (on the second leg, at most 80 deg). Along a plan straight down
    # the track no point has such a way, and the farthest clear point is flown, as in still air.
    corner = at(45.0, 100.0)
    bent = np.array([[0.0, 0.0, -40.0], [*corner, -40.0], [*(corner + at(135.0, 150.0)), -40.0]])
    straight = np.array([[0.0, 0.0, -40.0], [0.0, 300.0, -40.0]])

    def target(crab_deg: float, path_ned: np.ndarray) -> np.ndarray:
        eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", seen_way_crab_rad=on), fov)
        t = crabbing(crab_deg)
        eng.on_frame(t, DepthMap(np.full((20, 20), np.inf), 17.3, 0.0, 0.0, t.yaw_rad, 13.0))
        ptel = Telemetry(0.0, t.pos_ned, 0.0, 0.0, math.pi / 2, math.pi / 2, 13.0, "GUIDED", 1)
        eng._path_ned = path_ned
        point = eng._farthest_clear_point(ptel, eng.config.reposition_min_m)
        assert point is not None
        return point

    assert np.allclose(target(10.0, bent)[:2], corner + at(135.0, 95.0))
    assert np.allclose(corner + at(135.0, 95.0), [3.54, 137.89], atol=0.01)
    blind = target(30.0, bent)
    assert 60.0 < math.degrees(math.atan2(blind[1], blind[0])) <= 80.0
    assert np.hypot(*(blind[:2] - corner)) > 10.0  # on the second leg
    assert np.allclose(target(30.0, straight)[:2], [0.0, 195.0])
    assert np.allclose(target(10.0, straight)[:2], [0.0, 195.0])


def test_a_path_in_force_drops_passed_corners_only_when_asked() -> None:
    """``_remaining_path``: a path kept from (119, 29), a frame's flight behind the vehicle
    at (120, 30), with corners (100, 0), (100, 100) and the goal (200, 100). The vehicle
    cut the first corner 20 m wide. As tuned (``commit_drop_passed`` off), the segment from
    the kept-from point, 1.4 m from the vehicle, is the nearest and the corner stays. With
    ``drop_passed`` the vehicle is 0.3 of the way along the segment from the corner, so the
    rest is the vehicle, (100, 100), the goal; before the corner (at (50, -5)) it stays; on
    the last segment only the goal is left."""
    from gcs_guidance.core.engine import _remaining_path

    assert EngineConfig().commit_drop_passed is False
    kept = np.array([[119.0, 29.0], [100.0, 0.0], [100.0, 100.0], [200.0, 100.0]])
    here = np.array([120.0, 30.0])
    as_tuned = _remaining_path(kept, here)
    assert as_tuned.tolist() == [[120.0, 30.0], [100.0, 0.0], [100.0, 100.0], [200.0, 100.0]]
    rest = _remaining_path(kept, here, drop_passed=True)
    assert rest.tolist() == [[120.0, 30.0], [100.0, 100.0], [200.0, 100.0]]
    plan = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [200.0, 100.0]])
    before = _remaining_path(plan, np.array([50.0, -5.0]), drop_passed=True)
    assert before.tolist() == [[50.0, -5.0], [100.0, 0.0], [100.0, 100.0], [200.0, 100.0]]
    last = _remaining_path(kept, np.array([150.0, 95.0]), drop_passed=True)
    assert last.tolist() == [[150.0, 95.0], [200.0, 100.0]]
    one = _remaining_path(np.array([[0.0, 0.0], [9.0, 9.0]]), np.array([1.0, 1.0]), True)
    assert one.tolist() == [[1.0, 1.0], [9.0, 9.0]]


def test_far_keepout_blocks_by_the_bare_margin_beyond_its_range() -> None:
    """``far_keepout_range_m`` (waypoint mode, 150 m by default): a pole 250 m down the line
    and 12 m beside it, its sigma 6 m, keeps out 8 + 2 x 6 = 20 m and blocks the line with
    the far keep-out off; at 150 m it keeps out by the 8 m safety margin alone beyond that
    range and does not. A pole on the line blocks either way; at 120 m the whole keep-out
    counts."""
    from gcs_guidance.core.tracking import TrackedObstacle

    def blocked(along_m: float, beside_m: float, **config: Any) -> int:
        wp = Waypoint(1, (0.0, 400.0, -40.0))
        eng = AvoidanceEngine([wp], EngineConfig(command="waypoint", **config))
        ang = np.linspace(0.0, 2.0 * math.pi, 12, endpoint=False)
        centre = np.array([along_m, beside_m + 1.0])  # body: x east, y south; radius 1 m
        pts = centre + np.column_stack([np.cos(ang), np.sin(ang)])
        pole = TrackedObstacle(0, pts, centre, np.eye(2) * 36.0, 0.0, 0.0)
        eng._obstacles = (pole,)
        t = tel(0.0, 0.0, "AUTO")
        return eng._points_near_auto_path(t, np.array([400.0, 0.0]))[0]

    assert EngineConfig().far_keepout_range_m == 150.0
    assert blocked(250.0, 12.0, far_keepout_range_m=math.inf) > 0
    assert blocked(250.0, 12.0) == 0
    assert blocked(250.0, 0.0, far_keepout_range_m=150.0) > 0
    assert blocked(120.0, 12.0, far_keepout_range_m=150.0) > 0


def test_the_camera_is_panned_onto_the_track_only_in_a_crab() -> None:
    # Heading north; the course over ground 30 deg right of it (a crab in a wind from the
    # left), 3 deg (still air, rounding), 70 deg left (beyond the pan's reach).
    def crabbing(course_deg: float) -> Telemetry:
        return Telemetry(
            0.0, (0.0, 0.0, -40.0), 0.0, 0.0, 0.0, math.radians(course_deg), 13.0, "AUTO", 1
        )

    on = AvoidanceEngine(())  # the default: up to 45 deg
    assert on.camera_pan_rad(crabbing(30.0)) == pytest.approx(math.radians(30.0))
    assert on.camera_pan_rad(crabbing(3.0)) == 0.0
    assert on.camera_pan_rad(crabbing(-70.0)) == pytest.approx(math.radians(-45.0))
    # Across north: a heading of 350 deg and a course of 20 deg are a crab of 30 deg right.
    across = replace(crabbing(20.0), yaw_rad=math.radians(350.0))
    assert on.camera_pan_rad(across) == pytest.approx(math.radians(30.0))
    # Strap-down (pan 0): always along the nose.
    strap_down = AvoidanceEngine((), EngineConfig(camera_pan_max_rad=0.0))
    assert strap_down.camera_pan_rad(crabbing(30.0)) == 0.0
    with pytest.raises(InvalidInputError, match="camera pan"):
        EngineConfig(camera_pan_max_rad=math.radians(100.0))


@pytest.mark.parametrize(("pole_y_m", "side"), [(-3.0, 1.0), (3.0, -1.0)])
def test_the_last_ditch_turn_banks_away_from_a_pole_the_track_runs_into(
    pole_y_m: float, side: float
) -> None:
    # Heading east, wings level, a pole of radius 6 m 45 m ahead and 3 m to one side: flown
    # on, the track reaches its face (39 m) within 3 s at 13 m/s. The turn goes to the side
    # away from the pole at the full roll limit, and in waypoint mode DO_REPOSITION goes to
    # the point 200 m abeam on that side (south is right of east). Session 20's rules: the
    # fresh plan already banks clear, which would keep the turn from starting (see below).
    limit = EngineConfig().follower.roll_limit_rad
    for command in ("roll", "waypoint"):
        cfg = EngineConfig(command=command, reflex_s=3.0, reflex_follow_plan=False)
        eng = AvoidanceEngine(MISSION, cfg)
        view = render_poles([(45.0, pole_y_m, 6.0)])
        eng.on_frame(tel(0.0, 0.0, "AUTO"), view)
        assert eng.state == "avoiding"
        res = eng.on_frame(tel(0.1, 1.3, "GUIDED"), view)
        assert eng._reflex_side == side
        assert eng.reflex_turns == [(0.1, side)]
        if command == "roll":
            cmd = eng.on_telemetry(tel(0.15, 2.0, "GUIDED"))
            assert cmd is not None and cmd.roll_rad == side * limit
        else:
            (rep,) = [r for r in res.requests if isinstance(r, Reposition)]
            assert rep.pos_ned[:2] == pytest.approx((-side * 200.0, 1.3))
        # The pole gone from memory (passed): the straight track is clear, the turn ends.
        eng.memory = type(eng.memory)()
        eng.on_frame(tel(0.2, 2.6, "GUIDED"), clear_view())
        assert eng._reflex_side == 0
    # Off: no such turn.
    eng = AvoidanceEngine(
        MISSION, EngineConfig(command="roll", reflex_s=0.0, reflex_follow_plan=False)
    )
    view = render_poles([(45.0, -3.0, 6.0)])
    eng.on_frame(tel(0.0, 0.0, "AUTO"), view)
    eng.on_frame(tel(0.1, 1.3, "GUIDED"), view)
    assert eng._reflex_side == 0


def test_the_last_ditch_turn_leaves_a_track_that_turns_clear_alone() -> None:
    # The same pole, but the vehicle already banks 30 deg right: its track curves clear of
    # the pole (a turn of 39 m radius about (0, 39) passes 17 m off its face), so nothing
    # is overridden.
    eng = AvoidanceEngine(MISSION, EngineConfig(command="roll", reflex_follow_plan=False))
    view = render_poles([(45.0, -3.0, 6.0)])
    eng.on_frame(tel(0.0, 0.0, "AUTO"), view)
    banked = replace(tel(0.1, 1.3, "GUIDED"), roll_rad=math.radians(30.0))
    eng.on_frame(banked, render_poles([(45.0, -3.0, 6.0)], roll_rad=math.radians(30.0)))
    assert eng.state == "avoiding" and eng._reflex_side == 0


def test_the_predicted_track_turns_as_the_model_says_and_drifts_with_the_wind() -> None:
    # 13 m/s at 30 deg of bank: R = 13^2 / (9.80665 tan 30 deg) = 29.85 m, widened 1.3 times
    # by the turn slack. Half a turn later (pi R / V seconds) the track is 2R to the right of
    # where it began, level with it. In a 5 m/s wind from the left (the course 22.6 deg
    # right of the nose: 12 m/s over the ground along the course), a straight second goes
    # 12 m along the course; the wind adds 5 m/s x t to every point of a turn.
    eng = AvoidanceEngine(MISSION, EngineConfig())
    r = 13.0**2 / (9.80665 * math.tan(math.radians(30.0)))
    still = tel(0.0, 0.0, "GUIDED")
    eng._crab_rad, eng._groundspeed_mps = 0.0, 13.0
    radius = 1.3 * r
    half = math.pi * radius / 13.0
    track = eng._predicted_track_xy(still, math.radians(30.0), half)
    t_end = (track.shape[0] - 1) * 0.1
    expect = (
        radius * math.sin(13.0 * t_end / radius),
        radius * (1 - math.cos(13.0 * t_end / radius)),
    )
    assert track[-1] == pytest.approx(expect, abs=1e-6)
    assert abs(track[-1][1] - 2 * radius) < 0.02 * radius
    # The wind: heading 22.6 deg left of the course at 13 m/s air, 12 m/s over the ground.
    crab = math.atan2(5.0, 12.0)
    eng._crab_rad, eng._groundspeed_mps = crab, 12.0
    straight = eng._predicted_track_xy(still, 0.0, 1.0)
    assert straight[-1] == pytest.approx((12.0, 0.0), abs=1e-9)
    banked = eng._predicted_track_xy(still, math.radians(30.0), 2.0)
    eng._crab_rad, eng._groundspeed_mps = 0.0, 13.0
    calm = eng._predicted_track_xy(still, math.radians(30.0), 2.0)
    # Same air-relative turn, started 22.6 deg further left, plus 2 s of wind across the course.
    c, s_ = math.cos(-crab), math.sin(-crab)
    air = calm[-1] @ np.array([[c, s_], [-s_, c]])
    wind = np.array([12.0 - 13.0 * math.cos(crab), 13.0 * math.sin(crab)])
    assert banked[-1] == pytest.approx(air + 2.0 * wind, abs=1e-6)


def _reflex_started_on_a_stale_plan(cfg: EngineConfig) -> AvoidanceEngine:
    """Roll mode, heading east, the pole of the tests above 45 m ahead and 3 m left; the
    pursuit point in force (the last frame's) lies straight on through the pole, so the
    bank the plan commands next (0) runs into it as the present bank does."""
    eng = AvoidanceEngine(MISSION, cfg)
    view = render_poles([(45.0, -3.0, 6.0)])
    eng.on_frame(tel(0.0, 0.0, "AUTO"), view)
    eng._pursuit = np.array([0.0, 300.0])
    eng.on_frame(tel(0.1, 1.3, "GUIDED"), view)
    return eng


def test_following_the_plan_the_turn_starts_only_when_the_plans_bank_runs_in_too() -> None:
    # The fresh plan (first frame's) banks 30 deg right round the pole: its track clears,
    # so with the rule nothing starts, where session 20's rule (the present bank alone,
    # wings level) starts a turn. With the plan's command straight on, it starts.
    view = render_poles([(45.0, -3.0, 6.0)])
    for follow, started in ((False, True), (True, False)):
        eng = AvoidanceEngine(MISSION, EngineConfig(command="roll", reflex_follow_plan=follow))
        eng.on_frame(tel(0.0, 0.0, "AUTO"), view)
        now = tel(0.1, 1.3, "GUIDED")
        assert eng._plan_bank_rad(now, now) > math.radians(25.0)
        eng.on_frame(tel(0.1, 1.3, "GUIDED"), view)
        assert bool(eng.reflex_turns) == started
    eng = _reflex_started_on_a_stale_plan(EngineConfig(command="roll", reflex_follow_plan=True))
    assert eng.reflex_turns == [(0.1, 1)]


def test_the_plans_bank_in_waypoint_mode_is_judged_in_the_planning_frame_and_only_looks(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Crabbing 20 deg (heading 70 deg, course east): the memory is in the course frame, so
    # the plan's DO_REPOSITION target must be judged with the course as its yaw, as
    # ``_reposition`` judges it; and the look must leave the shortcut in force as it was,
    # for ``_reposition`` to keep or drop later in the same frame.
    eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint"))
    crabbed = replace(tel(0.0, 0.0, "AUTO"), yaw_rad=math.radians(70.0))
    eng.on_frame(crabbed, render_poles([(75.0, 27.0, 6.0)]))
    assert eng.state == "avoiding" and eng._path_ned.shape[0] >= 2
    now = replace(crabbed, time_s=0.1, mode="GUIDED")
    ptel = replace(now, yaw_rad=now.course_rad)
    held = np.array([50.0, 50.0, -40.0])
    eng._shortcut_ne = held
    seen: list[float] = []
    look = eng._plan_target

    def spy(t: Telemetry, hold: bool = True) -> Any:
        seen.append(t.yaw_rad)
        return look(t, hold)

    monkeypatch.setattr(eng, "_plan_target", spy)
    eng._plan_bank_rad(now, ptel)
    assert seen == [pytest.approx(math.pi / 2)]
    assert eng._shortcut_ne is held


def test_the_turn_is_held_its_least_time_then_ends_on_the_plans_track() -> None:
    # Started at 0.1 s; at 0.5 s the plan banks 30 deg right again, its track clear of the
    # pole by over 3 m: with no least time the turn ends there, with 1 s it is held until
    # 1.1 s has passed, then ends on that clear track.
    near = render_poles([(40.0, -3.0, 6.0)])
    for min_s, held in ((0.0, False), (1.0, True)):
        cfg = EngineConfig(command="roll", reflex_follow_plan=True, reflex_min_s=min_s)
        eng = _reflex_started_on_a_stale_plan(cfg)
        eng.on_frame(tel(0.5, 6.5, "GUIDED"), near)
        assert (eng._reflex_side == 1) == held
        if held:
            cmd = eng.on_telemetry(tel(0.55, 7.0, "GUIDED"))
            assert cmd is not None and cmd.roll_rad == cfg.follower.roll_limit_rad
    eng.on_frame(tel(1.2, 13.0, "GUIDED"), render_poles([(32.0, -3.0, 6.0)]))
    assert eng._reflex_side == 0


def test_the_turn_gives_its_side_up_once_when_its_own_track_runs_in() -> None:
    # Turning right (away from the pole 3 m left), a second pole of radius 3 m comes into
    # view 22 m ahead and 9 m right, on the right turn's track (R = 38.8 m: 17 m aside
    # after 33 m): the turn swaps to the left, whose track keeps clear of both, and keeps
    # that side on the next frames.
    cfg = EngineConfig(command="roll", reflex_follow_plan=True, reflex_min_s=1.0)
    eng = _reflex_started_on_a_stale_plan(cfg)
    both = render_poles([(40.0, -3.0, 6.0), (22.0, 9.0, 3.0)])
    for t in (0.5, 0.6, 0.7):
        eng.on_frame(tel(t, 1.3 + 13.0 * (t - 0.1), "GUIDED"), both)
        assert eng._reflex_side == -1
    assert eng.reflex_turns == [(0.1, 1), (0.5, -1)]


def test_the_hand_back_wants_autos_way_clear_from_where_a_turn_leads() -> None:
    # Heading east, banked 30 deg right, the waypoint 400 m straight ahead. AUTO's way from
    # here is the straight line. Held on for 1 s, the (widened) turn of R = 1.3 x 29.85 m
    # reaches (R sin th, R (1 - cos th)) = (12.76, 2.16) m with th = 13 / R = 19.2 deg; AUTO
    # then turns back left onto the line, out to 4 m right of it. A point 21 m right of the
    # line at 30 m, with no sigma, keeps out 8 + 10 m (the safety and the rejoin margin):
    # clear of the line from here, 17 m from the way from the lead pose.
    from gcs_guidance.core.tracking import TrackedObstacle

    goal = np.array([400.0, 0.0])
    banked = replace(tel(0.0, 0.0, "GUIDED"), roll_rad=math.radians(30.0))
    point = np.array([[30.0, 21.0]])
    for cfg, clear in (
        (EngineConfig(command="waypoint", rejoin_lead_s=0.0), True),
        (EngineConfig(command="roll", rejoin_lead_s=1.0), True),  # waypoint mode only
        (EngineConfig(command="waypoint", rejoin_lead_s=1.0), False),
    ):
        eng = AvoidanceEngine(MISSION, cfg)
        eng._crab_rad, eng._groundspeed_mps = 0.0, 13.0
        eng._obstacles = (TrackedObstacle(0, point, point[0], np.zeros((2, 2)), 0.0, 0.0),)
        assert eng._rejoin_clear(banked, goal) == clear
    lead = eng._auto_path_from_lead_xy(banked, goal, 1.0)
    assert lead is not None
    assert lead[0] == pytest.approx((12.76, 2.16), abs=0.01)
    assert 3.5 < float(lead[:, 1].max()) < 4.5
    assert lead[-1] == pytest.approx((eng.geometry.radius_m - 1.0, 0.0), abs=0.5)
    # A lead shorter than the prediction's 0.1 s step still gives a way (from 0.1 s on).
    short = eng._auto_path_from_lead_xy(banked, goal, 0.05)
    assert short is not None and short[0] == pytest.approx((1.3, 0.02), abs=0.01)


def test_the_in_view_hand_back_takes_the_bearing_from_the_panned_view() -> None:
    # Crabbing 35 deg (the course 35 deg right of the nose) with the waypoint 400 m straight
    # along the course: 35 deg off the nose, outside the 30 deg the in-view rule allows, but
    # on the centre of a camera panned 35 deg onto the track.
    eng = AvoidanceEngine(MISSION, EngineConfig(command="waypoint", rejoin_in_view=True))
    ptel = tel(0.0, 0.0, "GUIDED")  # the planning frame's telemetry: its yaw is the course
    goal = np.array([400.0, 0.0])
    eng._crab_rad = math.radians(35.0)
    for pan_deg, clear in ((0.0, False), (35.0, True)):
        eng._pan_rad = math.radians(pan_deg)
        assert eng._rejoin_clear(ptel, goal) == clear
