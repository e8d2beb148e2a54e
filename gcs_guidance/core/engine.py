"""The avoidance engine: one planning step from telemetry + a depth map + the time.

It is the flight test's logic as a state machine, pure apart from its own state (no I/O,
no clock; ``time_s`` is always vehicle time handed in):

- ``monitor``: the vehicle flies its own AUTO mission untouched while the straight line to
  the current mission waypoint (what ArduPlane's AUTO flies) crosses no occupied cell.
- ``avoiding``: that line is blocked, so the engine asks for GUIDED and commands the
  smoothed plan (roll commands, or DO_REPOSITION waypoints), replanning every frame and
  advancing its own copy of the mission index as waypoints are reached.
- ``rejoining``: the line to the current waypoint has been clear for ``clear_frames_to_rejoin``
  frames: the engine sets the mission's current item and asks for AUTO, then waits for it.

Outputs are command values (``SetMode``, ``RollCommand``, ``Reposition``,
``SetMissionCurrent``) for the shell to encode, and ``Transition`` events with reasons.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.geometry import ned_to_unrolled_xy, unrolled_xy_to_ned
from gcs_guidance.core.guidance import FollowerConfig, follow_line_roll
from gcs_guidance.core.perception import PerceptionConfig, detect_obstacles
from gcs_guidance.core.planner import Planner, PlannerConfig, PlanResult
from gcs_guidance.core.polar_map import PolarGeometry, PolarMapConfig
from gcs_guidance.core.tracking import (
    FieldOfView,
    ObstacleMemory,
    Pose2D,
    TrackerConfig,
    update_memory,
)
from gcs_guidance.errors import InvalidInputError

FloatArray = NDArray[np.float64]
EngineState = Literal["monitor", "avoiding", "rejoining"]
CommandMode = Literal["roll", "waypoint"]


@dataclass(frozen=True, slots=True)
class EngineConfig:
    command: CommandMode = "roll"
    map: PolarMapConfig = field(default_factory=PolarMapConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    acceptance_radius_m: float = 30.0
    clear_frames_to_rejoin: int = 10
    # Handing back needs the line to the waypoint clear with this much more margin than
    # planning uses, so AUTO's own turn onto it does not brush the obstacle and re-block it.
    rejoin_extra_margin_m: float = 10.0
    rejoin_timeout_s: float = 5.0
    # Waypoint mode: a new DO_REPOSITION when the target moved this much, and a target
    # closer than ``reposition_min_m`` is replaced by the next one (ArduPlane loiters on
    # arrival, so the target must stay ahead of the vehicle).
    reposition_shift_m: float = 15.0
    reposition_min_m: float = 45.0
    reposition_period_s: float = 1.0
    avoidance_enabled: bool = True

    def __post_init__(self) -> None:
        if self.command not in ("roll", "waypoint"):
            raise InvalidInputError(
                f"EngineConfig.command must be roll or waypoint, not {self.command!r}"
            )
        if self.acceptance_radius_m <= 0 or self.clear_frames_to_rejoin < 1:
            raise InvalidInputError("EngineConfig: acceptance radius > 0, clear frames >= 1")


@dataclass(frozen=True, slots=True)
class Telemetry:
    """What the engine needs of the vehicle: vehicle time (s), NED position (m), attitude
    (rad), course over ground (rad), airspeed (m/s), ArduPlane mode name, mission index."""

    time_s: float
    pos_ned: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    course_rad: float
    airspeed_mps: float
    mode: str
    mission_seq: int | None

    def __post_init__(self) -> None:
        values = (
            self.time_s,
            *self.pos_ned,
            self.roll_rad,
            self.pitch_rad,
            self.yaw_rad,
            self.course_rad,
            self.airspeed_mps,
        )
        if not all(math.isfinite(v) for v in values):
            raise InvalidInputError(f"telemetry holds a non-finite value: {self!r}")


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A mission NAV_WAYPOINT: its mission sequence number and NED position (m)."""

    seq: int
    pos_ned: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class SetMode:
    mode: str
    reason: str


@dataclass(frozen=True, slots=True)
class RollCommand:
    roll_rad: float


@dataclass(frozen=True, slots=True)
class Reposition:
    pos_ned: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class SetMissionCurrent:
    seq: int


Command = SetMode | RollCommand | Reposition | SetMissionCurrent


@dataclass(frozen=True, slots=True)
class Transition:
    time_s: float
    old: EngineState
    new: EngineState
    reason: str


@dataclass(frozen=True, slots=True)
class FrameResult:
    """One camera frame's outcome. ``plan`` is in the unrolled body frame of ``pose``;
    ``path_ned`` its smoothed path in NED (m); ``planning_ms`` perception to smoothing."""

    commands: tuple[Command, ...]
    events: tuple[Transition, ...]
    plan: PlanResult | None
    pose: Pose2D
    path_ned: FloatArray
    leg_clear: bool
    planning_ms: float
    obstacles: int


class AvoidanceEngine:
    """See the module docstring. Feed ``on_frame`` at the camera rate and ``on_telemetry``
    at the telemetry rate (it yields roll commands while avoiding in roll mode)."""

    def __init__(
        self,
        mission: Sequence[Waypoint],
        config: EngineConfig | None = None,
        fov: FieldOfView | None = None,
    ) -> None:
        self.config = config or EngineConfig()
        self.mission = tuple(mission)
        self.geometry = PolarGeometry(self.config.map)
        self.planner = Planner(self.geometry, self.config.planner)
        self.fov = fov
        self.memory = ObstacleMemory()
        self.state: EngineState = "monitor"
        self.target_index: int | None = None  # index into self.mission
        self._clear_frames = 0
        self._rejoin_sent_s = -math.inf
        self._path_ned: FloatArray = np.zeros((0, 3))
        self._last_reposition: tuple[float, float] | None = None
        self._last_reposition_s = -math.inf
        self._mission_done = False
        self._mission_items = 0
        self._handback_seq: int | None = None

    # -- helpers -----------------------------------------------------------------------------
    def set_mission(self, mission: Sequence[Waypoint], items: int | None = None) -> None:
        """The mission's NAV_WAYPOINTs and its total item count (home included)."""
        self.mission = tuple(mission)
        self._mission_items = (
            items if items is not None else (self.mission[-1].seq + 1 if self.mission else 0)
        )
        self.target_index = None
        self._mission_done = False

    def reset_timers(self) -> None:
        """Vehicle time restarted (a reboot): forget every time-stamped decision."""
        self._rejoin_sent_s = -math.inf
        self._last_reposition_s = -math.inf
        self._last_reposition = None

    def _index_of_seq(self, seq: int | None) -> int | None:
        if seq is None:
            return None
        for i, wp in enumerate(self.mission):
            if wp.seq >= seq:
                return i
        return None

    def target(self) -> Waypoint | None:
        if self.target_index is None or self.target_index >= len(self.mission):
            return None
        return self.mission[self.target_index]

    def _transition(
        self, t: float, new: EngineState, reason: str, events: list[Transition]
    ) -> None:
        if new != self.state:
            events.append(Transition(t, self.state, new, reason))
            self.state = new

    def _advance_if_reached(self, tel: Telemetry) -> None:
        """While we fly the vehicle, keep our own copy of the mission index moving."""
        while (wp := self.target()) is not None:
            d = np.hypot(wp.pos_ned[0] - tel.pos_ned[0], wp.pos_ned[1] - tel.pos_ned[1])
            prev = self.mission[self.target_index - 1].pos_ned if self.target_index else None
            passed = False
            if prev is not None:
                leg = np.array(wp.pos_ned[:2]) - np.array(prev[:2])
                passed = float(np.dot(np.array(tel.pos_ned[:2]) - wp.pos_ned[:2], leg)) > 0.0
            if d <= self.config.acceptance_radius_m or passed:
                assert self.target_index is not None
                self.target_index += 1
                if self.target_index >= len(self.mission):
                    self._mission_done = True
            else:
                break

    # -- the two entry points ----------------------------------------------------------------
    def on_frame(self, tel: Telemetry, depth: DepthMap) -> FrameResult:
        """Perception, memory, map, plan and the avoidance decision for one camera frame."""
        t0 = time.perf_counter()
        cfg = self.config
        pose = Pose2D(tel.pos_ned[0], tel.pos_ned[1], tel.yaw_rad, tel.time_s)
        detections = detect_obstacles(depth, config=cfg.perception)
        self.memory = update_memory(self.memory, pose, detections, cfg.tracker, self.fov)
        events: list[Transition] = []
        commands: list[Command] = []

        if self.state == "monitor" and tel.mission_seq is not None:
            # Past the last NAV_WAYPOINT (an RTL or loiter item, say) there is no leg to guard.
            idx = self._index_of_seq(tel.mission_seq)
            self.target_index = idx if idx is not None else len(self.mission)
        if self.state != "monitor":
            self._advance_if_reached(tel)
        wp = self.target()
        plan: PlanResult | None = None
        path_ned = np.zeros((0, 3))
        leg_clear = True
        goal_xy = np.zeros(2)
        if wp is not None:
            goal_xy = ned_to_unrolled_xy(
                np.array(wp.pos_ned[:2]) - np.array(tel.pos_ned[:2]), tel.yaw_rad
            )
            plan = self.planner.plan(self.memory.obstacles, goal_xy)
            # The straight line to the waypoint is the smoothed path itself when it is clear.
            leg_clear = plan.status == "at_goal" or (
                plan.status == "ok"
                and plan.smoothed_xy.shape[0] == 2
                and bool(np.allclose(plan.smoothed_xy[-1], goal_xy))
            )
            if plan.status == "ok":
                ne = unrolled_xy_to_ned(plan.smoothed_xy, tel.yaw_rad) + np.array(tel.pos_ned[:2])
                path_ned = np.column_stack([ne, np.full(ne.shape[0], wp.pos_ned[2])])
            elif plan.status == "no_path":
                # Fly the least-risk heading for a stretch; the next frame replans.
                head = tel.yaw_rad + plan.heading_rad
                p0 = np.array(tel.pos_ned[:2])
                p1 = p0 + 100.0 * np.array([math.cos(head), math.sin(head)])
                path_ned = np.column_stack([np.stack([p0, p1]), np.full(2, wp.pos_ned[2])])
        self._path_ned = path_ned

        taken_over = tel.mode not in ("AUTO", "GUIDED")
        if self.state != "monitor" and taken_over:
            # The pilot or a failsafe (RTL, say) chose a mode: never fight it.
            why = f"{tel.mode} selected by the pilot or a failsafe: not overriding it"
            self._transition(tel.time_s, "monitor", why, events)
        elif self.state == "avoiding" and not cfg.avoidance_enabled:
            commands += self._hand_back(tel, "avoidance switched off", events)
        elif self.state == "monitor":
            if cfg.avoidance_enabled and wp is not None and not leg_clear and tel.mode == "AUTO":
                why = (
                    "no collision-free path"
                    if plan and plan.status == "no_path"
                    else (
                        f"line to waypoint {wp.seq} blocked ({plan.occupied_count if plan else 0}"
                        " occupied cells)"
                    )
                )
                self._transition(tel.time_s, "avoiding", why, events)
                self._clear_frames = 0
                self._last_reposition = None
                self._mission_done = False
                commands.append(SetMode("GUIDED", why))
        elif self.state == "avoiding":
            if tel.mode == "AUTO":
                # Not switched yet (or the request was lost): ask again; the shell rate-limits.
                commands.append(SetMode("GUIDED", "still avoiding"))
            if self._mission_done or wp is None:
                commands += self._hand_back(tel, "mission complete while avoiding", events)
            elif leg_clear and self._line_clear_with_margin(goal_xy):
                self._clear_frames += 1
                if self._clear_frames >= cfg.clear_frames_to_rejoin:
                    commands += self._hand_back(
                        tel,
                        f"past the obstacles: line to waypoint {wp.seq} clear for "
                        f"{self._clear_frames} frames",
                        events,
                    )
            else:
                self._clear_frames = 0
            if self.state == "avoiding" and cfg.command == "waypoint":
                commands += self._reposition(tel)
        elif self.state == "rejoining":
            at_item = self._handback_seq is None or tel.mission_seq == self._handback_seq
            if tel.mode == "AUTO" and at_item and tel.time_s - self._rejoin_sent_s > 0.5:
                self._transition(tel.time_s, "monitor", "vehicle back in AUTO", events)
            elif not leg_clear and cfg.avoidance_enabled:
                why = "line blocked again while rejoining"
                self._transition(tel.time_s, "avoiding", why, events)
                self._clear_frames = 0
                commands.append(SetMode("GUIDED", why))
            elif tel.time_s - self._rejoin_sent_s > cfg.rejoin_timeout_s:
                commands += self._hand_back(tel, "AUTO not confirmed: asking again", events)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        return FrameResult(
            tuple(commands),
            tuple(events),
            plan,
            pose,
            path_ned,
            leg_clear,
            elapsed_ms,
            len(self.memory.obstacles),
        )

    def _line_clear_with_margin(self, goal_xy: FloatArray) -> bool:
        occ = self.planner.occupancy(self.memory.obstacles, self.config.rejoin_extra_margin_m)
        return bool(self.geometry.segments_clear(np.zeros(2), goal_xy, occ)[0])

    def _hand_back(self, tel: Telemetry, reason: str, events: list[Transition]) -> list[Command]:
        """Set the mission's current item, then AUTO (the shell sends AUTO once the first is
        acknowledged). Past the last waypoint the item after it, if the mission has one."""
        wp = self.target()
        if wp is not None:
            seq: int | None = wp.seq
        elif self.mission and self.mission[-1].seq + 1 < self._mission_items:
            seq = self.mission[-1].seq + 1
        else:
            seq = None  # nothing after the last waypoint: let AUTO finish as it would
        self._rejoin_sent_s = tel.time_s
        self._handback_seq = seq
        self._transition(tel.time_s, "rejoining", reason, events)
        if seq is None:
            return [SetMode("AUTO", reason)]
        return [SetMissionCurrent(seq), SetMode("AUTO", reason)]

    def _reposition(self, tel: Telemetry) -> list[Command]:
        path = self._path_ned
        if path.shape[0] < 2:
            return []
        pos = np.array(tel.pos_ned[:2])
        target = path[1]
        for cand in path[1:]:
            target = cand
            if np.hypot(*(cand[:2] - pos)) >= self.config.reposition_min_m:
                break
        last = self._last_reposition
        moved = last is None or np.hypot(target[0] - last[0], target[1] - last[1]) > (
            self.config.reposition_shift_m
        )
        due = tel.time_s - self._last_reposition_s >= self.config.reposition_period_s
        if moved and due:
            self._last_reposition = (float(target[0]), float(target[1]))
            self._last_reposition_s = tel.time_s
            return [Reposition((float(target[0]), float(target[1]), float(target[2])))]
        return []

    def on_telemetry(self, tel: Telemetry) -> RollCommand | None:
        """Roll command from the vector-field follower on the current plan's first segment,
        while avoiding in roll mode; None otherwise."""
        if self.state != "avoiding" or self.config.command != "roll" or tel.mode != "GUIDED":
            return None
        path = self._path_ned
        if path.shape[0] < 2:
            return None
        roll = follow_line_roll(
            path[0, :2],
            path[1, :2],
            tel.pos_ned[:2],
            tel.course_rad,
            tel.airspeed_mps,
            self.config.follower,
        )
        return RollCommand(roll)

    @property
    def path_ned(self) -> FloatArray:
        return self._path_ned
