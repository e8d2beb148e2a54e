"""The avoidance state machine on hand-made telemetry (no sockets)."""

import math

import numpy as np

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.engine import (
    AvoidanceEngine,
    EngineConfig,
    SetMissionCurrent,
    SetMode,
    Telemetry,
    Waypoint,
)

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
    assert any(isinstance(c, SetMode) and c.mode == "GUIDED" for c in res.commands)
    eng.memory = type(eng.memory)()  # the obstacle is gone (behind, forgotten)
    out = []
    for k in range(1, 6):
        out += eng.on_frame(tel(0.1 * k, 10.0, "GUIDED"), clear_view()).commands
    assert eng.state == "rejoining"
    assert SetMissionCurrent(1) in out
    eng.on_frame(tel(2.0, 20.0, "AUTO", seq=1), clear_view())
    assert eng.state == "monitor"


def test_pilot_or_failsafe_mode_is_never_overridden() -> None:
    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    assert eng.state == "avoiding"
    res = eng.on_frame(tel(0.1, 1.0, "RTL"), blocked_view())
    assert eng.state == "monitor"
    assert res.commands == ()
    # And it does not take the vehicle again while it stays in RTL.
    assert eng.on_frame(tel(0.2, 2.0, "RTL"), blocked_view()).commands == ()


def test_avoidance_off_hands_back_once() -> None:
    from dataclasses import replace

    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    eng.config = replace(eng.config, avoidance_enabled=False)
    first = eng.on_frame(tel(0.1, 1.0, "GUIDED"), blocked_view()).commands
    assert SetMissionCurrent(1) in first
    again = eng.on_frame(tel(0.2, 2.0, "GUIDED"), blocked_view()).commands
    assert not any(isinstance(c, SetMissionCurrent) for c in again)


def test_past_the_last_waypoint_there_is_no_leg_to_guard() -> None:
    eng = AvoidanceEngine(MISSION)
    eng.set_mission(MISSION, items=4)  # home, two waypoints, an RTL item
    res = eng.on_frame(tel(0.0, 1300.0, "AUTO", seq=3), blocked_view())
    assert eng.target() is None
    assert eng.state == "monitor" and res.commands == ()


def test_mission_complete_latches_no_avoidance_at_the_last_waypoint() -> None:
    """At the last waypoint (the stub keeps it current) a pole ahead is no reason to take
    the vehicle: the mission is over. Restarting the mission unlatches it."""
    eng = AvoidanceEngine(MISSION)
    eng.on_frame(tel(0.0, 1190.0, "AUTO", seq=2), clear_view())
    assert eng.mission_complete
    for k in range(1, 20):
        res = eng.on_frame(tel(0.1 * k, 1190.0 + 13.0 * 0.1 * k, "AUTO", seq=2), blocked_view())
        assert res.commands == () and eng.state == "monitor"
    eng.on_frame(tel(3.0, 0.0, "AUTO", seq=1), blocked_view())
    assert not eng.mission_complete and eng.state == "avoiding"


def test_waypoint_behind_with_nothing_in_the_way_is_not_blocked() -> None:
    """A plan that must turn (the waypoint is behind) is no obstacle on the leg."""
    eng = AvoidanceEngine(MISSION)
    heading_west = Telemetry(0.0, (0.0, 300.0, -40.0), 0.0, 0.0, -math.pi / 2, -math.pi / 2,
                             13.0, "AUTO", 1)  # fmt: skip
    res = eng.on_frame(heading_west, clear_view())
    assert eng.state == "monitor" and res.commands == ()


def test_blocked_reason_counts_the_cells_on_the_line() -> None:
    eng = AvoidanceEngine(MISSION)
    res = eng.on_frame(tel(0.0, 0.0, "AUTO"), blocked_view())
    (event,) = res.events
    cells = int(event.reason.split("(")[1].split()[0])
    assert cells >= 1 and "on it" in event.reason


def test_roll_mode_takes_over_only_within_its_horizon() -> None:
    """A pole 250 m down the line is beyond roll mode's 150 m horizon: AUTO flies on until
    it is nearer. Waypoint mode, which steers through the autopilot's navigation, takes
    over at once."""
    far = render_poles([(250.0, 0.0, 8.0)])
    roll = AvoidanceEngine(MISSION)
    assert roll.on_frame(tel(0.0, 0.0, "AUTO"), far).commands == ()
    assert roll.state == "monitor"
    near = render_poles([(130.0, 0.0, 8.0)])
    roll.on_frame(tel(9.2, 120.0, "AUTO"), near)
    assert roll.state == "avoiding"
    waypoint = AvoidanceEngine(MISSION, EngineConfig(command="waypoint"))
    waypoint.on_frame(tel(0.0, 0.0, "AUTO"), far)
    assert waypoint.state == "avoiding"
