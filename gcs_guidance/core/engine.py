"""The avoidance engine: one planning step from telemetry + a depth map + the time.

It is the flight test's logic as a state machine, pure apart from its own state (no I/O,
no clock; ``time_s`` is always vehicle time handed in):

- ``monitor``: the vehicle flies its own AUTO mission untouched while the straight line to
  the current mission waypoint (what ArduPlane's AUTO flies) passes no tracked obstacle point
  closer than its keep-out radius (margin + k sigma). Once
  the vehicle has reached the mission's last waypoint the engine stays here (and commands
  nothing) until the mission restarts at an earlier item or a new mission is downloaded.
- ``avoiding``: that line is blocked, so the engine asks for GUIDED and commands the
  smoothed plan (roll commands, or DO_REPOSITION waypoints), replanning every frame and
  advancing its own copy of the mission index as waypoints are reached.
- ``rejoining``: what AUTO would fly from the current pose (a turn of the vehicle's radius
  toward the waypoint, then the line to it, ``auto_rejoin_path_xy``) has been clear, with
  ``rejoin_extra_margin_m`` more than planning uses, for ``clear_frames_to_rejoin`` frames while
  the vehicle heads toward the waypoint: the engine sets the mission's current item and asks
  for AUTO, then waits for it. Checking the turn, not only the line, is what keeps AUTO from
  turning back across the obstacles and re-blocking its own line.

Outputs are requests (``Request``: ``SetMode``, ``RollCommand``, ``Reposition``,
``SetMissionCurrent``) for the shell to turn into MAVLink commands and messages, and
``Transition`` events with reasons. "Request" is the engine's word; "command" is kept for
the command mode (``EngineConfig.command``: roll or waypoint, and its roll commands) and
for MAVLink's COMMAND_LONG / COMMAND_INT (``protocol.commands``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.geometry import ned_to_unrolled_xy, unrolled_xy_to_ned, wrap_angle_rad
from gcs_guidance.core.guidance import (
    FollowerConfig,
    TurnEstimate,
    auto_rejoin_path_xy,
    follow_line_roll,
    roll_for_course,
    turn_radius_m,
)
from gcs_guidance.core.perception import PerceptionConfig, detect_obstacles
from gcs_guidance.core.planner import Planner, PlannerConfig, PlanResult
from gcs_guidance.core.polar_map import PolarGeometry, PolarMapConfig
from gcs_guidance.core.tracking import (
    FieldOfView,
    MemoryConfig,
    ObstacleMemory,
    Pose2D,
    TrackedObstacle,
    rotated,
    update_memory,
)
from gcs_guidance.errors import InvalidInputError

FloatArray = NDArray[np.float64]
EngineState = Literal["monitor", "avoiding", "rejoining"]
CommandMode = Literal["roll", "waypoint"]
PlanFrame = Literal["course", "heading"]


@dataclass(frozen=True, slots=True)
class EngineConfig:
    command: CommandMode = "roll"
    map: PolarMapConfig = field(default_factory=PolarMapConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    acceptance_radius_m: float = 30.0
    clear_frames_to_rejoin: int = 10
    # Handing back needs the line to the waypoint clear with this much more margin than
    # planning uses, so AUTO's own turn onto it does not brush the obstacle and re-block it.
    rejoin_extra_margin_m: float = 10.0
    rejoin_timeout_s: float = 5.0
    # AUTO's turns onto a new leg, for the rejoin check: the bank it turns with (ArduPlane's
    # default ROLL_LIMIT_DEG is 45, the stub's 30; the vector field rarely saturates) and a
    # factor on the resulting radius for the wind and the controller's overshoot.
    auto_bank_rad: float = math.radians(30.0)
    auto_turn_slack: float = 1.3
    # Rejoin only while the waypoint's bearing is within this of the heading.
    rejoin_max_bearing_rad: float = math.radians(100.0)
    # Waypoint mode: handing back also needs AUTO's way clear from where the vehicle will be
    # this many seconds on at its present bank (0: off): a vehicle turning at 25 deg/s in
    # GUIDED when AUTO is asked for takes over half a second later, and AUTO's line from
    # there pivots by 12 deg, 40 m at 200 m; wall-gap-s25 (waypoint) handed back with 10 m
    # to spare and was blocked again by the wall 0.5 s later.
    rejoin_lead_s: float = 1.0
    # A bounce: the leg blocks again within ``bounce_window_s`` of a hand-back to the same
    # waypoint. AUTO's turn onto the line took the camera over ground it had not seen (or had
    # forgotten: memory drops what falls behind while the MAV turns), so after a bounce the
    # next hand-back also needs the waypoint within this bearing of the heading, where the
    # camera has the line in view, not merely a line clear of what memory still holds.
    # Not within ``bounce_exempt_m`` of the waypoint: AUTO's way there is short and in
    # memory, and a MAV loitering round a DO_REPOSITION target on the waypoint has it
    # abeam, never ahead, so it would circle there for good.
    # The rule holds for ``bounce_hold_s`` after the bounce, then the plain one again: in a
    # crosswind a MAV on DO_REPOSITION targets may never point that well at the waypoint.
    bounce_window_s: float = 30.0
    rejoin_bounce_bearing_rad: float = math.radians(30.0)
    bounce_exempt_m: float = 120.0
    bounce_hold_s: float = 60.0
    # True: every hand-back needs the waypoint in view as the bounce rule does (within
    # ``rejoin_bounce_bearing_rad`` of the view's centre, the nose turned by the camera's
    # pan; away from ``bounce_exempt_m``), not only after a bounce. A hand-back with the
    # waypoint 49 deg off the nose judged a line the camera had never looked at; AUTO's turn
    # onto it showed the wall beside the gap, and the leg blocked again 0.1 s later
    # (wall-gap-s35: two episodes for one group). Session 19 flew it with a strap-down
    # camera and left it off (two passes under 5 m in a crosswind, where the nose never
    # pointed at the waypoint); with the camera panned onto the track and ``rejoin_lead_s``
    # it took the runs over one GUIDED episode per group in waypoint seeds 0-39 from 7 to 2
    # (docs/evaluation.md, Session 21). Waypoint mode only, as ``rejoin_lead_s``: roll mode
    # has no run over its groups, and with both its loops over seeds 0-39 went from 2 to 4
    # and its longest run from 1.90 to 2.61 times the optimal.
    rejoin_in_view: bool = True
    # Waypoint mode: a new DO_REPOSITION when the target moved this much, and a target
    # closer than ``reposition_min_m`` is replaced by the next one (ArduPlane loiters on
    # arrival, so the target must stay ahead of the vehicle).
    reposition_shift_m: float = 15.0
    reposition_min_m: float = 45.0
    reposition_period_s: float = 1.0
    reposition_max_m: float = 200.0
    # The point sent lies on the ray from the vehicle through the target, at least this far
    # out (0: the target itself). An autopilot flies straight at a guided point only while
    # far from it: ArduPlane's L1 loiter leaves its capture mode (straight at the centre)
    # within WP_LOITER_RAD + 3.6 s of ground speed (NAVL1_PERIOD 15: 134 m with the
    # SITL's 80 m radius) and swings left to join its clockwise circle, and the stub's
    # orbit field turns 18 deg left of a point 100 m away, 45 deg at 60 m. The turn-then-
    # line checked clear was not what the vehicle flew, and in the eval 11 waypoint-mode
    # runs passed closer than 5 m to an obstacle (none with the point moved out).
    reposition_aim_m: float = 200.0
    # Roll mode: steer for the farthest point along the plan, at least this far away and at
    # most ``reposition_max_m``, that a turn then a straight line from here reaches clear of
    # every keep-out radius, as waypoint mode's DO_REPOSITION does (0: follow the plan's own
    # segments). Dijkstra's path bends round risk, cell by cell; flying its segments one
    # after another took roll mode on detours that waypoint mode, cutting across, did not.
    roll_pursuit_min_m: float = 45.0
    # ... while the MAV crabs (course against heading) by at most this much: in a strong
    # crosswind the camera, pointing along the nose, barely sees the track, and straight
    # runs across a forest at 7 m/s of wind drifted into trees beside it.
    roll_pursuit_max_crab_rad: float = math.radians(15.0)
    # Plan commitment (``AvoidanceEngine._commit``): the path in force is kept while clear
    # and at most this much longer (ratio, plus metres) than the new plan.
    commit_ratio: float = 1.15
    commit_slack_m: float = 20.0
    # An experiment, off by default: the rest of the path in force (for commitment and the
    # corridor price) drops the corners the vehicle has passed (``_remaining_path``). As it
    # is, the path's first point (where the vehicle was when the path was chosen or kept)
    # counts as a vertex, the segment from it, a frame's flight behind the vehicle, is
    # always the nearest, and no corner is ever passed: a kept path still leads back to a
    # corner the vehicle flew by, its length grows as the vehicle flies on, and commitment
    # lets go of it sooner than ``commit_ratio`` says. Dropping passed corners, with the
    # commitment as tuned, made waypoint seeds 0-19 worse (a collision, 9 runs over 1.5
    # times the optimal length against 2) and roll seeds 0-19 too (a collision):
    # docs/evaluation.md, Session 19. Commitment would have to be tuned again with it.
    commit_drop_passed: bool = False
    # ... and a new plan stays near it where it can: while avoiding, entering a cell whose
    # centre lies farther than ``corridor_m`` from the path in force (the rest of it, then
    # the waypoint) costs ``corridor_cost`` more (0: off). Commitment alone keeps the old
    # path only while it stays clear; once a late-seen obstacle blocks it, the best plan of
    # that one frame took over, whichever way round the field it went, and the next frame's
    # could go the other way: in forest fields the MAV looped (forest-s42, -s43). With the
    # price the new plan keeps the old way except round what blocked it.
    corridor_cost: float = 0.2
    corridor_m: float = 30.0
    # Roll mode: how far from the MAV an obstacle point near AUTO's way blocks the leg, and how
    # far that way must be clear to hand back (farther: hysteresis); inf: the whole map.
    # Beyond ~10 s of flight a far cell is 45 deg wide and refines on approach; taking over
    # for it costs a detour AUTO would often not need, and GUIDED episodes that hand back
    # and take over again. Roll commands turn the MAV at once, so roll mode can wait;
    # waypoint mode steers through ArduPlane's own navigation, a second or more behind, and
    # always uses the whole map, to start a detour round a wall in time (``horizons``).
    roll_block_horizon_m: float = 150.0
    roll_rejoin_horizon_m: float = 200.0
    waypoint_block_horizon_m: float = math.inf
    waypoint_rejoin_horizon_m: float = math.inf
    # A leg blocked only by obstacle points farther than ``far_block_m`` takes over (or
    # cuts a rejoin short) once it has stayed blocked for ``far_block_frames`` frames in a
    # row; nearer points at once (1: at once). 200-300 m out the camera's bearing noise
    # (1.6-2.4 deg) throws single pixels onto the line: in dogleg-s28 (waypoint) one pixel
    # 273 m out, 25 m off the true box, started a GUIDED episode of 20 s at 0.5 s. Only
    # waypoint mode sees such points: roll mode's 150 m block horizon ends short of 200 m.
    # Session 12 left 5 frames off for close passes in a crosswind (crosswind-s4 0.83 m);
    # with the last-ditch turn and the camera on the track, over waypoint seeds 0-39 of
    # every family and crosswind seeds 40-79 (365 runs), runs over one GUIDED episode per
    # group 2 -> 1, GUIDED episodes 476 -> 460, no collision and no pass under 5 m, as
    # before. At 150 m as well it hit a box (dogleg-s6), so 200 m it stays
    # (docs/evaluation.md, Session 22).
    far_block_m: float = 200.0
    far_block_frames: int = 5
    # Waypoint mode (inf: off): an obstacle point farther than this (m) blocks the leg only
    # within the planner's safety margin of AUTO's way, without the k-sigma term. Out there
    # sigma is 5-12 m, and a new obstacle's first estimates, or one beside the line with its
    # sigma grown, graze the line's keep-out for a frame or a second and start a GUIDED
    # episode the mission did not need (dogleg-s4, -s11, goal-guard-s5, -s13, paper-like-s6).
    # A point on the line still blocks at any range. With the last-ditch turn and the camera
    # on the track, over waypoint seeds 0-19: runs over one GUIDED episode per group 6 -> 1,
    # one loop more (crosswind-s8); docs/evaluation.md, Session 20.
    far_keepout_range_m: float = 150.0
    # Confirmation: a remembered obstacle counts (for planning, the leg test, shortcuts and
    # rejoining) once it has been detected in ``confirm_hits`` frames, or at once when a
    # point of it lies within ``confirm_near_m`` of the MAV. The camera's bearing noise has
    # tails: a pixel of a row that sees nothing draws its shift at the 300 m maximum range
    # (sigma 2.4 deg), and a 3.7-sigma draw, about one a second over 400 pixels at 10 Hz,
    # re-casts it onto an obstacle three pixels away. The detection, one point at the
    # obstacle's range and the pixel's own bearing, starts an obstacle of its own that no
    # later frame sees again, and that the miss rule (within half the camera's range only)
    # never drops. One such point 183 m out, 30 m off the true box (dogleg-s6: 33 m off
    # the mission line), blocked the leg and started a GUIDED episode of 10 s. Left off (1:
    # every obstacle counts at once): at 2, over seeds 20-39, one GUIDED episode fewer but
    # three more runs under 5 m in each mode: memory re-creates an obstacle (a new id, one
    # hit) when a cluster's detections split or merge, and for that frame the obstacle was
    # out of the plan (poles-s35: 104 m out, then passed 0.3 m off; docs/evaluation.md,
    # Session 18).
    confirm_hits: int = 1
    confirm_near_m: float = 60.0
    # No collision-free path at the full margin: the paper's least-risk heading (the start
    # cell farthest from any obstacle point), flown ``escape_reach_m`` out. With
    # ``escape_bearings`` > 0 (an experiment, off by default), instead the escape target: a
    # point ``escape_reach_m`` away on one of that many bearings round the MAV, whose
    # turn-then-line from here keeps the most margin (an obstacle point's distance less its
    # keep-out radius), counted up to ``escape_margin_cap_m`` over the whole way and again
    # over the way beyond its first ``escape_skip_m`` (``_escape_target``). Of the targets
    # within ``escape_tolerance_m`` of the best: the one nearest the last escape's bearing,
    # if there was one within ``escape_hold_s`` (a frame with a path may come between two
    # without), else the one nearest the waypoint. The paper's heading swings between +-79
    # deg frame by frame in a forest; the escape targets ended that (no loop run left in
    # the eval, either mode) but collided where the paper's heading did not (2 runs in
    # each mode). docs/evaluation.md, Session 9.
    escape_reach_m: float = 100.0
    escape_bearings: int = 0
    escape_margin_cap_m: float = 4.0
    escape_tolerance_m: float = 1.0
    escape_hold_s: float = 2.0
    escape_skip_m: float = 25.0
    # ... and only while the MAV crabs by at most this much, else the paper's heading. The
    # ways are judged from the nose; in 5-8 m/s of crosswind the MAV tracks 20-30 deg off
    # it, and escapes so judged took it into trees the chosen way had passed (judging from
    # the course instead did no better, session 9: the camera looks along the nose; the
    # escape is judged in the planning frame, so with ``plan_frame = "course"`` from the
    # course, within this limit).
    escape_max_crab_rad: float = math.radians(15.0)
    # No collision-free path at the full margin: plan again with the planner's safety margin
    # cut to this (metres; the k-sigma term stays) and fly that plan, before falling back on
    # the heading or escape above. Inside a cluster the full margins close every gap, and
    # the least-risk heading, chosen afresh each frame, swung the MAV about between the
    # trees it was already among (forest-s16: 10 s without a path, then into a tree).
    # At or above ``PlannerConfig.safety_margin_m``: off.
    no_path_margin_m: float = 4.0
    # The frame the map is planned in: "course" (x along the track over the ground) or
    # "heading" (x along the nose, the paper's body frame). Memory stays in the body frame,
    # where the camera sees; only planning turns. In a crosswind the MAV crabs: at 6.8 m/s
    # across 13 m/s of airspeed it tracks 30 deg right of its nose, and a plan from the nose
    # starts in a forward sector and beside turn circles that are not where the MAV goes
    # (the right-hand circle sits on its track, the left-hand one well off it), so it
    # turned upwind, away from a waypoint on the downwind side, for 30 s at a time.
    plan_frame: PlanFrame = "course"
    # A shortcut past the plan (``AvoidanceEngine._shortcut``): a point ``shortcut_ranges_m``
    # out, within ``shortcut_half_angle_rad`` of the track, that a turn then a line from here
    # reaches and whose own line to the waypoint is clear of every keep-out radius (plus
    # ``shortcut_extra_margin_m``), by exact geometry. Flown instead of the plan when the way
    # through it is at least ``shortcut_gain`` shorter. The map's cells 40-60 m out are 15 m
    # wide, so a 50 m gap in a wall, less a keep-out each side, shows as occupied until the
    # MAV is beside it, and the plan went round the wall's end (wall-gap: 1.3-1.7 times the
    # optimal length). Empty ranges, or a gain of 1: off.
    shortcut_ranges_m: tuple[float, ...] = (60.0, 90.0, 120.0, 150.0)
    shortcut_half_angle_rad: float = math.radians(90.0)
    shortcut_step_rad: float = math.radians(5.0)
    shortcut_extra_margin_m: float = 8.0
    shortcut_gain: float = 0.15
    # The waypoint itself is the target (before any shortcut point) when it lies inside the
    # map, AUTO's own way to it from here (the turn, then the line: what the leg test and a
    # hand-back judge) is ``shortcut_gain`` shorter than the plan's, and that way is clear
    # with the shortcut's extra margin, or, where the plan's way is ``shortcut_goal_ratio``
    # times as long or more, at the planning margin. Near the goal the plan can be far longer
    # than the way that is there: a 50 m gap 100 m out lies inside one 45 deg cell, which is
    # occupied, so the plan went round the field (forest-s21: 2.9 and 2.4 times the optimal
    # length; 1.45 and 1.27 with this), while the shortcut points, at 8 m more margin,
    # missed the gap. At the planning margin for every saving, the straight way threaded
    # clutter: dogleg-s15 and paper-like-s5 passed 4.2 and 4.0 m from boxes. False: off.
    shortcut_goal: bool = True
    shortcut_goal_ratio: float = 1.5
    # Waypoint mode's price for ground the camera has never looked at: the planner pays
    # ``seen_plan_cost`` on top of an edge's cost for entering a cell never looked at whose
    # centre lies ``seen_skip_m`` to ``seen_plan_m`` from the MAV, so it prefers ways the
    # camera has covered (0: off). Every frame marks, in a world (NED) grid of
    # ``seen_cell_m`` cells, 6 km square about the first frame's position, the ground inside
    # the camera's view wedge out to ``seen_range_m``, at least ``seen_edge_m`` inside the
    # wedge's edges. In a 5-8 m/s crosswind the MAV crabs 31-32 deg and its track lies just
    # outside the +-30 deg view: crosswind-s37 (waypoint) and -s38 (roll) flew into
    # obstacles memory held 0-2 far points of, planned as free. At 0.3 the eval's 495
    # waypoint runs of seeds 0-59 had 1 collision against 4, and 5 runs under 5 m
    # (collisions included) against 11; on seeds 40-59, which it was never tried on before
    # it was switched on, 1 and 1 against 3 and 4 (docs/evaluation.md, sessions 15 and 16).
    # Roll mode keeps it off (``seen_plan_roll``): over every family of seeds 0-39 it gave
    # 3 runs under 5 m against 2, and 11 over 1.5x the optimal length against 8.
    # Judging a way clear only over looked-at ground, strictly, was tried too and collided
    # more on seeds 0-19: in the crab, the side the MAV must turn toward is the side the
    # camera never sees.
    seen_plan_cost: float = 0.3
    seen_plan_m: float = 120.0
    seen_range_m: float = 150.0
    seen_edge_m: float = 6.0
    seen_skip_m: float = 25.0
    seen_cell_m: float = 4.0
    seen_plan_roll: bool = False  # True: the price in roll mode too
    # An experiment, off by default (inf). Where the grid is kept (the price above): while the MAV
    # crabs by at least ``seen_way_crab_rad``, a way flown straight at a target (the DO_REPOSITION
    # target, a shortcut point, the waypoint itself) must lie, ``seen_skip_m`` to ``seen_plan_m``
    # along it, on ground the camera has looked at, as well as clear of memory. In a 30-37 deg crab
    # the track lies on or outside the edge of the 60 deg view: the plan paid for unseen cells and
    # went round by seen ones, but the straight line to the farthest clear point along it cut across
    # unseen ground, through a box memory held only a sliver of (crosswind-s16, 2.5 m). Where no
    # such way is left, the farthest clear one is flown (the plan's first corner, which AUTO's turn
    # need not reach clear, was worse). At 15 deg it removed crosswind-s12's, -s16's and -s22's
    # close passes but collided in -s37 and -s41: in a 34-37 deg crab the track lies outside the
    # view, no way is on seen ground, and the fallback is the old rule (docs/evaluation.md, Session
    # 19).
    seen_way_crab_rad: float = math.inf
    # The camera on a pan gimbal held on the track (a departure from the paper's strap-down
    # camera; 0: strap-down). In a crosswind the MAV crabs 30-38 deg, so the track, where the
    # MAV actually goes and where the focus of expansion of a time-to-collision image lies,
    # sits at or outside the edge of a 60 deg view fixed to the nose: neither the plan nor a
    # straight way knew what lay on it (docs/evaluation.md, Session 19). The camera is panned
    # to the crab angle (course over ground minus heading), up to ``camera_pan_max_rad`` either
    # way, once the crab reaches ``camera_pan_deadband_rad``: below that it stays on the nose,
    # so a flight in still air is the strap-down camera's bit for bit. With the last-ditch
    # turn below, over crosswind seeds 0-79 in both modes (160 runs): no pass under 5 m,
    # against 3 collisions and 5 passes under 5 m with the strap-down camera, and 2 passes
    # under 5 m with the turn alone on seeds 40-79 (docs/evaluation.md, Session 20).
    camera_pan_max_rad: float = math.radians(45.0)
    camera_pan_deadband_rad: float = math.radians(5.0)
    # The last-ditch turn (a reflex under the planner; 0: off). While avoiding, the ground
    # track the vehicle flies at its present bank (a trochoid in the wind measured from its
    # own motion) is predicted ``reflex_s`` seconds ahead; when it passes within
    # ``reflex_hit_m`` + k-sigma of a remembered obstacle point, the vehicle is turned at the
    # full bank limit to the side whose turn keeps the more room over ``reflex_escape_s``
    # (roll mode: the roll limit itself; waypoint mode: a DO_REPOSITION point abeam on that
    # side), the side held until the track the plan flies (``reflex_follow_plan``; else the
    # straight track along its course) is clear by 3 m more or ``reflex_max_s`` has passed.
    # Dijkstra's plan can swing from one side of a pole to the other frame by frame, each
    # plan sound, and the vehicle flew on between them into the pole (crosswind-s12, roll
    # mode, with the camera panned); in a crosswind the turn toward a DO_REPOSITION target
    # drifts downwind of the still-air model's (crosswind-s15).
    # Over seeds 0-19 of every family it removed every pass under 5 m (2 in waypoint mode)
    # for one more loop in roll mode (poles-s12); docs/evaluation.md, Session 20.
    reflex_s: float = 3.0
    reflex_hit_m: float = 3.0
    reflex_escape_s: float = 6.0
    reflex_max_s: float = 4.0
    # The turn follows the plan (``reflex_follow_plan``). It starts only when the track at
    # the bank the plan commands next (roll mode: the follower's command; waypoint mode: the
    # coordinated turn toward the plan's DO_REPOSITION target) runs into a point as well as
    # the track at the present bank: the bank lags the command, and most starts were false
    # alarms (turns started in 32 of 165 waypoint runs of seeds 0-19, now 4). It ends once
    # that plan track, not the straight one the plan may not fly, is clear by 3 m. And its
    # side is given up, once, when its own track runs into a point and the other side's turn
    # keeps more room. Over seeds 0-39 of every family it removed the one pass under 5 m
    # (poles-s25, waypoint: 2.4 m, now 9.4 m) and three loops (docs/evaluation.md, Session
    # 21). ``reflex_min_s``: a turn, once started, is held at least this long; 1 s lengthened
    # crosswind-s3 (roll) from 1.19 to 1.79 times the optimal, so it is off (0).
    reflex_follow_plan: bool = True
    reflex_min_s: float = 0.0
    avoidance_enabled: bool = True

    def horizons(self) -> tuple[float, float]:
        """(block, rejoin) horizons in metres for this command mode; inf: the whole map."""
        if self.command == "roll":
            return self.roll_block_horizon_m, self.roll_rejoin_horizon_m
        return self.waypoint_block_horizon_m, self.waypoint_rejoin_horizon_m

    def __post_init__(self) -> None:
        if self.plan_frame not in ("course", "heading"):
            raise InvalidInputError(
                f"plan_frame must be 'course' or 'heading', got {self.plan_frame!r}"
            )
        if self.command not in ("roll", "waypoint"):
            raise InvalidInputError(
                f"EngineConfig.command must be roll or waypoint, not {self.command!r}"
            )
        if self.acceptance_radius_m <= 0 or self.clear_frames_to_rejoin < 1:
            raise InvalidInputError("EngineConfig: acceptance radius > 0, clear frames >= 1")
        if self.far_block_frames < 1 or not self.far_block_m > 0.0:
            raise InvalidInputError("EngineConfig: far block frames >= 1, far block m > 0")
        if self.confirm_hits < 1 or not self.confirm_near_m >= 0.0:
            raise InvalidInputError("EngineConfig: confirm hits >= 1, confirm near m >= 0")
        if self.escape_bearings < 0 or not self.escape_reach_m > 0.0:
            raise InvalidInputError("EngineConfig: escape bearings >= 0, escape reach > 0")
        pan_max, deadband = self.camera_pan_max_rad, self.camera_pan_deadband_rad
        if not (0.0 <= pan_max <= math.pi / 2 and deadband >= 0.0):
            raise InvalidInputError("EngineConfig: 0 <= camera pan max <= 90 deg, deadband >= 0")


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


# What the engine asks of the vehicle in one step, for the shell to encode.
Request = SetMode | RollCommand | Reposition | SetMissionCurrent


@dataclass(frozen=True, slots=True)
class Transition:
    time_s: float
    old: EngineState
    new: EngineState
    reason: str


@dataclass(frozen=True, slots=True)
class FrameResult:
    """One camera frame's outcome. ``plan`` is in the unrolled body frame of ``pose``;
    ``path_ned`` its smoothed path in NED (m). The core reads no clock: the shell times
    ``on_frame`` itself."""

    requests: tuple[Request, ...]
    events: tuple[Transition, ...]
    plan: PlanResult | None
    pose: Pose2D
    path_ned: FloatArray
    leg_clear: bool
    obstacles: int


@dataclass(frozen=True, slots=True)
class _Leg:
    """One frame's plan to the target waypoint, the path to fly (NED, (K, 3)), the goal in
    the planning frame, and AUTO's own way to it: how many obstacle points lie within their
    keep-out of it, whether it is clear, and whether its block may take over
    (``EngineConfig.far_block_m``)."""

    plan: PlanResult | None
    path_ned: FloatArray
    goal_xy: FloatArray
    line_points: int
    clear: bool
    blocking: bool
    narrowed: bool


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
        # The planner for frames with no path at the full margin (``no_path_margin_m``).
        self._narrow: Planner | None = None
        if self.config.no_path_margin_m < self.config.planner.safety_margin_m:
            narrow = replace(self.config.planner, safety_margin_m=self.config.no_path_margin_m)
            self._narrow = Planner(self.geometry, narrow)
        self.fov = fov
        self.memory = ObstacleMemory()
        self.state: EngineState = "monitor"
        self.target_index: int | None = None  # index into self.mission
        self._clear_frames = 0
        self._rejoin_sent_s = -math.inf
        # Bounces (see ``EngineConfig.bounce_window_s``) since the target waypoint changed,
        # and the waypoint (seq) of the last hand-back.
        self._bounces = 0
        self._bounce_s = -math.inf
        self._handback_wp_seq: int | None = None
        self._path_ned: FloatArray = np.zeros((0, 3))
        # Roll mode: the point (NED north/east) the roll commands steer for, from the latest
        # frame (``roll_pursuit_min_m``); None: follow the plan's segments.
        self._pursuit: FloatArray | None = None
        self._last_reposition: tuple[float, float] | None = None
        self._last_reposition_s = -math.inf
        self._mission_done = False
        self._mission_items = 0
        self._handback_seq: int | None = None
        # Mission sequence number at which the last waypoint was reached (None: not done).
        self._completed_at_seq: int | None = None
        self.hold_seqs: frozenset[int] = frozenset()  # see ``set_mission``
        self._occupied: NDArray[np.bool_] | None = None
        # The path being flown (NED north/east, (K, 2)) and the waypoint it leads to.
        self._committed: tuple[int, FloatArray] | None = None
        # The vehicle's own turns, measured every frame (``_turn_radius_m``).
        self.turns = TurnEstimate()
        # NED bearing (rad) of the last escape target and its vehicle time; see
        # ``EngineConfig.escape_reach_m``.
        self._escape_bearing: float | None = None
        self._escape_s = -math.inf
        # The last-ditch turn (``EngineConfig.reflex_s``): its side (+1 right, -1 left) and
        # start time, its DO_REPOSITION point (NED north, east, down); the last frame's
        # position and time, for the speed over the ground.
        self._reflex_side = 0
        self._reflex_s = -math.inf
        self._reflex_swapped = False  # its side given up once (``reflex_follow_plan``)
        self._reflex_target: FloatArray | None = None
        #: Every last-ditch turn started, and each side given up for the other:
        #: (vehicle time s, side: +1 right, -1 left).
        self.reflex_turns: list[tuple[float, int]] = []
        self._motion: tuple[float, float, float] | None = None
        self._groundspeed_mps: float | None = None
        # NED bearing (rad) of the last least-risk heading flown and its vehicle time; see
        # ``PlannerConfig.least_risk_hold_m``.
        self._least_risk_bearing: float | None = None
        self._least_risk_s = -math.inf
        # The latest frame's memory in the planning frame (``EngineConfig.plan_frame``), and
        # that frame's heading less the nose's (rad).
        self._obstacles: tuple[TrackedObstacle, ...] = ()
        self._crab_rad = 0.0
        self._pan_rad = 0.0  # the last frame's camera pan off the nose (``camera_pan_rad``)
        # Ways flown straight must lie on seen ground this frame (``seen_way_crab_rad``).
        self._blind = False
        # Frames in a row the leg has been blocked by far points only (``far_block_m``).
        self._far_block_frames = 0
        # The shortcut point in force (NED north, east, down), see ``_shortcut``, and the
        # points tried, fixed by the config and the map (planning frame (K, 2)).
        self._shortcut_ne: FloatArray | None = None
        self._shortcut_cands = self._shortcut_candidates()
        # Where the camera has looked (``EngineConfig.seen_plan_cost``): a world grid,
        # centred on the first frame's position, allocated then.
        self._seen: NDArray[np.bool_] | None = None
        self._seen_origin = np.zeros(2)

    # -- helpers -----------------------------------------------------------------------------
    def set_mission(
        self,
        mission: Sequence[Waypoint],
        items: int | None = None,
        hold_seqs: Sequence[int] = (),
    ) -> None:
        """The mission's NAV_WAYPOINTs, its total item count (home included) and the items
        during which the engine never takes over (``hold_seqs``: NAV_TAKEOFF: ArduPlane in
        GUIDED on the runway never takes off, so a blocked first leg must wait until the
        climb-out is done and AUTO flies the leg itself)."""
        self.mission = tuple(mission)
        self.hold_seqs = frozenset(hold_seqs)
        self._mission_items = (
            items if items is not None else (self.mission[-1].seq + 1 if self.mission else 0)
        )
        self.target_index = None
        self._mission_done = False
        self._completed_at_seq = None

    @property
    def handback_seq(self) -> int | None:
        """The mission item the last hand-back set current (None: AUTO as it was)."""
        return self._handback_seq

    @property
    def mission_complete(self) -> bool:
        """The vehicle has reached the mission's last waypoint: nothing is guarded any more."""
        return self._completed_at_seq is not None

    def reset_timers(self) -> None:
        """Vehicle time restarted (a reboot): forget every time-stamped decision."""
        self._rejoin_sent_s = -math.inf
        self._bounce_s = -math.inf
        self._bounces = 0
        self._last_reposition_s = -math.inf
        self._last_reposition = None
        self._escape_s = -math.inf
        self._least_risk_s = -math.inf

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
                    self._completed_at_seq = (
                        tel.mission_seq if tel.mission_seq is not None else wp.seq
                    )
            else:
                break

    def camera_pan_rad(self, tel: Telemetry) -> float:
        """Where to aim the camera for the next frame: its pan about body +z (rad, positive to
        the right wing), the crab angle when the camera is held on the track
        (``EngineConfig.camera_pan_max_rad``), else 0 (along the nose)."""
        cfg = self.config
        if cfg.camera_pan_max_rad <= 0.0:
            return 0.0
        crab = float(wrap_angle_rad(tel.course_rad - tel.yaw_rad))
        if abs(crab) < cfg.camera_pan_deadband_rad:
            return 0.0
        return min(max(crab, -cfg.camera_pan_max_rad), cfg.camera_pan_max_rad)

    # -- the two entry points ----------------------------------------------------------------
    def on_frame(self, tel: Telemetry, depth: DepthMap) -> FrameResult:
        """Perception, memory, map, plan and the avoidance decision for one camera frame."""
        cfg = self.config
        body = Pose2D(tel.pos_ned[0], tel.pos_ned[1], tel.yaw_rad, tel.time_s)
        self.turns.update(tel.time_s, tel.yaw_rad, tel.roll_rad, tel.airspeed_mps)
        detections = detect_obstacles(depth, config=cfg.perception)
        fov = self.fov.aimed(depth.pan_rad) if self.fov is not None else None
        self.memory = update_memory(self.memory, body, detections, cfg.memory, fov)
        if self._prices_unseen():
            self._mark_seen(body, depth.pan_rad)
        # Everything below plans in the planning frame: ``ptel`` is the telemetry with that
        # frame's heading as its yaw (the crab tests read the true yaw, from ``tel``).
        frame_rad = tel.course_rad if cfg.plan_frame == "course" else tel.yaw_rad
        ptel = tel if frame_rad == tel.yaw_rad else replace(tel, yaw_rad=frame_rad)
        self._obstacles = rotated(self._confirmed(self.memory.obstacles), tel.yaw_rad - frame_rad)
        self._crab_rad = float(wrap_angle_rad(frame_rad - tel.yaw_rad))
        self._pan_rad = depth.pan_rad
        self._blind = (
            self._seen is not None
            and abs(float(wrap_angle_rad(tel.course_rad - tel.yaw_rad))) >= cfg.seen_way_crab_rad
        )
        pose = Pose2D(tel.pos_ned[0], tel.pos_ned[1], frame_rad, tel.time_s)
        events: list[Transition] = []
        requests: list[Request] = []

        if self.state == "monitor" and tel.mission_seq is not None:
            # Past the last NAV_WAYPOINT (an RTL or loiter item, say) there is no leg to guard.
            idx = self._index_of_seq(tel.mission_seq)
            self.target_index = idx if idx is not None else len(self.mission)
            self._update_completion(tel)
        if self.state != "monitor":
            self._advance_if_reached(tel)
        wp = None if self.mission_complete and self.state == "monitor" else self.target()
        leg = self._plan_leg(tel, ptel, frame_rad, wp)
        plan = leg.plan
        self._path_ned = leg.path_ned
        self._occupied = plan.occupied if plan is not None else None
        if plan is None or plan.status != "ok" or self.state == "monitor":
            self._committed = None
        self._update_reflex(tel, ptel, wp)
        self._decide(tel, ptel, wp, leg, events, requests)
        self._pursuit = None
        if (
            self.state == "avoiding"
            and cfg.command == "roll"
            and cfg.roll_pursuit_min_m > 0
            and plan is not None
            and plan.status == "ok"
            and abs(float(wrap_angle_rad(tel.course_rad - tel.yaw_rad)))
            <= cfg.roll_pursuit_max_crab_rad
        ):
            point = self._farthest_clear_point(ptel, cfg.roll_pursuit_min_m)
            if wp is not None:
                point = self._shortcut_or(ptel, wp, point)
            if point is not None:
                self._pursuit = point[:2]
        return FrameResult(
            tuple(requests),
            tuple(events),
            plan,
            pose,
            leg.path_ned,
            leg.clear,
            len(self.memory.obstacles),
        )

    # -- the last-ditch turn (``EngineConfig.reflex_s``) --------------------------------------
    def _update_reflex(self, tel: Telemetry, ptel: Telemetry, wp: Waypoint | None) -> None:
        """Start, hold or end the last-ditch turn for this frame (planning frame ``ptel``)."""
        cfg = self.config
        self._measure_groundspeed(tel)
        if cfg.reflex_s <= 0.0:
            return
        if self.state != "avoiding" or wp is None or not self._obstacles:
            self._end_reflex()
            return
        points, radii = self.planner.inflated_points(
            self._obstacles, cfg.reflex_hit_m - cfg.planner.safety_margin_m
        )
        if self._reflex_side:
            self._hold_or_end_reflex(tel, ptel, points, radii)
            return
        ahead = self._predicted_track_xy(ptel, tel.roll_rad, cfg.reflex_s)
        if _track_room_m(ahead, points, radii) > 0.0:
            return
        if cfg.reflex_follow_plan:
            planned = self._predicted_track_xy(ptel, self._plan_bank_rad(tel, ptel), cfg.reflex_s)
            if _track_room_m(planned, points, radii) > 0.0:
                return
        # Each side's room on the turn widened by the slack. Judged as the least of that and
        # the turn as tight as the vehicle flies it, poles-s25 (waypoint) passed a pole inside
        # the turn at 7.9 m, not 2.4 m, but crosswind-s45 (waypoint) collided: the side then
        # flipped from frame to frame and the turn held at last ran into a box
        # (docs/evaluation.md, Session 20).
        room = self._reflex_rooms(ptel, points, radii)
        self._reflex_side = 1 if room[0] >= room[1] else -1
        self._reflex_s = tel.time_s
        self._reflex_swapped = False
        self.reflex_turns.append((tel.time_s, self._reflex_side))
        self._set_reflex_target(tel, ptel)

    def _reflex_rooms(
        self, ptel: Telemetry, points: FloatArray, radii: FloatArray
    ) -> tuple[float, float]:
        """The room (m) the full-bank turn right and left keeps over ``reflex_escape_s``."""
        limit = self.config.follower.roll_limit_rad
        right, left = (
            _track_room_m(
                self._predicted_track_xy(ptel, side * limit, self.config.reflex_escape_s),
                points,
                radii,
            )
            for side in (1.0, -1.0)
        )
        return right, left

    def _hold_or_end_reflex(
        self, tel: Telemetry, ptel: Telemetry, points: FloatArray, radii: FloatArray
    ) -> None:
        """A turn under way: end it, give its side up, or hold it (and its target)."""
        cfg = self.config
        held_s = tel.time_s - self._reflex_s
        if held_s >= cfg.reflex_max_s:
            self._end_reflex()
            return
        if held_s >= cfg.reflex_min_s:
            bank = self._plan_bank_rad(tel, ptel) if cfg.reflex_follow_plan else 0.0
            track = self._predicted_track_xy(ptel, bank, cfg.reflex_s)
            if _track_room_m(track, points, radii) > 3.0:
                self._end_reflex()
                return
        if cfg.reflex_follow_plan and not self._reflex_swapped:
            limit = cfg.follower.roll_limit_rad
            own = self._predicted_track_xy(ptel, self._reflex_side * limit, cfg.reflex_s)
            if _track_room_m(own, points, radii) <= 0.0:
                right, left = self._reflex_rooms(ptel, points, radii)
                held, other = (right, left) if self._reflex_side > 0 else (left, right)
                if other > held:
                    self._reflex_side = -self._reflex_side
                    self._reflex_swapped = True
                    self.reflex_turns.append((tel.time_s, self._reflex_side))
        self._set_reflex_target(tel, ptel)

    def _plan_bank_rad(self, tel: Telemetry, ptel: Telemetry) -> float:
        """The bank (rad, + right) the plan commands next, the turn aside: roll mode, the
        follower's command; waypoint mode, the coordinated turn toward the plan's
        DO_REPOSITION target, as a course-following autopilot flies it (judged in the
        planning frame ``ptel``, as ``_reposition`` judges it)."""
        cfg = self.config
        if cfg.command == "roll":
            roll = self._plan_roll(tel)
            return roll if roll is not None else tel.roll_rad
        # Only a look: the shortcut in force is ``_reposition``'s to keep or drop later in
        # this frame, from the state the frame began with.
        target = self._plan_target(ptel, hold=False)
        if target is None:
            return tel.roll_rad
        course_cmd = math.atan2(target[1] - tel.pos_ned[1], target[0] - tel.pos_ned[0])
        return roll_for_course(course_cmd, tel.course_rad, tel.airspeed_mps, cfg.follower)

    def _end_reflex(self) -> None:
        if self._reflex_side:
            self._last_reposition_s = -math.inf  # the plan's target goes out at once
        self._reflex_side = 0
        self._reflex_target = None

    def _set_reflex_target(self, tel: Telemetry, ptel: Telemetry) -> None:
        """Waypoint mode: the DO_REPOSITION point of the turn, 200 m abeam on its side."""
        head = ptel.yaw_rad + self._reflex_side * math.pi / 2
        pos = np.array(tel.pos_ned)
        self._reflex_target = pos + np.array([200.0 * math.cos(head), 200.0 * math.sin(head), 0.0])

    def _measure_groundspeed(self, tel: Telemetry) -> None:
        """Speed over the ground (m/s) from the last frame's position to this one's."""
        last = self._motion
        self._motion = (tel.time_s, tel.pos_ned[0], tel.pos_ned[1])
        if last is None:
            return
        dt = tel.time_s - last[0]
        if 0.05 <= dt <= 1.0:
            self._groundspeed_mps = (
                math.hypot(tel.pos_ned[0] - last[1], tel.pos_ned[1] - last[2]) / dt
            )
        elif dt < 0.0 or dt > 1.0:
            self._groundspeed_mps = None  # a reboot or a gap: measure afresh

    def _predicted_track_xy(self, ptel: Telemetry, roll_rad: float, horizon_s: float) -> FloatArray:
        """The ground track (K, 2), planning frame, over ``horizon_s`` seconds at a steady bank
        ``roll_rad``: the air-relative turn of the coordinated-turn model (widened as
        ``_turn_radius_m`` widens it) plus the wind, the speed over the ground less the air
        velocity, as measured now."""
        va = max(ptel.airspeed_mps, 5.0)
        vg = self._groundspeed_mps if self._groundspeed_mps is not None else va
        psi0 = -self._crab_rad  # the nose from the course
        wind = np.array([vg - va * math.cos(psi0), -va * math.sin(psi0)])
        widen = max(self.config.auto_turn_slack, self.turns.ratio)
        omega = 9.80665 * math.tan(roll_rad) / (va * widen)
        t = np.arange(0.0, horizon_s + 1e-9, 0.1)
        if abs(omega) < 1e-6:
            air = np.outer(t, [va * math.cos(psi0), va * math.sin(psi0)])
        else:
            psi = psi0 + omega * t
            air = (va / omega) * np.column_stack(
                [np.sin(psi) - math.sin(psi0), math.cos(psi0) - np.cos(psi)]
            )
        return np.asarray(air + np.outer(t, wind), dtype=np.float64)

    def _confirmed(self, obstacles: tuple[TrackedObstacle, ...]) -> tuple[TrackedObstacle, ...]:
        """The obstacles that count (``confirm_hits``, ``confirm_near_m``), in their order."""
        cfg = self.config
        if cfg.confirm_hits <= 1:
            return obstacles
        near_sq = cfg.confirm_near_m**2
        return tuple(
            ob
            for ob in obstacles
            if ob.hits >= cfg.confirm_hits
            or (
                ob.points_xy.shape[0] > 0
                and float(np.min(np.einsum("ij,ij->i", ob.points_xy, ob.points_xy))) <= near_sq
            )
        )

    def _plan_leg(
        self, tel: Telemetry, ptel: Telemetry, frame_rad: float, wp: Waypoint | None
    ) -> _Leg:
        """The plan to ``wp`` (planning frame ``frame_rad``), the path to fly (NED), and
        whether AUTO's own way to it is clear: nothing to plan without a waypoint."""
        cfg = self.config
        if wp is None:
            self._far_block_frames = 0
            return _Leg(None, np.zeros((0, 3)), np.zeros(2), 0, True, False, False)
        goal_xy = ned_to_unrolled_xy(
            np.array(wp.pos_ned[:2]) - np.array(tel.pos_ned[:2]), frame_rad
        )
        cell_cost = _sum_costs(
            self._unseen_cell_cost(ptel), self._corridor_cost(tel, frame_rad, wp)
        )
        prefer = None  # the least-risk heading held (``PlannerConfig.least_risk_hold_m``)
        if self._least_risk_bearing is not None and (
            tel.time_s - self._least_risk_s <= cfg.escape_hold_s
        ):
            prefer = float(wrap_angle_rad(self._least_risk_bearing - frame_rad))
        plan = self.planner.plan(
            self._obstacles,
            goal_xy,
            turn_radius_m=self._turn_radius_m(tel),
            cell_cost=cell_cost,
            prefer_heading_rad=prefer,
        )
        narrowed = False
        if plan.status == "no_path" and self._narrow is not None:
            narrow = self._narrow.plan(
                self._obstacles,
                goal_xy,
                turn_radius_m=self._turn_radius_m(tel),
                cell_cost=cell_cost,
                prefer_heading_rad=prefer,
            )
            if narrow.status == "ok":
                plan, narrowed = narrow, True
        # Blocked means an obstacle point within its inflation radius of what AUTO flies
        # from here (the turn toward the waypoint, then the line), nothing else: a plan
        # that curves for its own reasons is no obstacle on the leg.
        line_points, nearest_m = self._points_near_auto_path(ptel, goal_xy)
        clear = plan.status == "at_goal" or line_points == 0
        path_ned = np.zeros((0, 3))
        if plan.status == "ok":
            ne = unrolled_xy_to_ned(plan.smoothed_xy, frame_rad) + np.array(tel.pos_ned[:2])
            if self.state != "monitor":
                ne = self._commit(ptel, wp, ne, plan)
            path_ned = np.column_stack([ne, np.full(ne.shape[0], wp.pos_ned[2])])
        elif plan.status == "no_path":
            # Fly away for a stretch (the escape target, or the paper's least-risk
            # heading); the next frame replans.
            p0 = np.array(tel.pos_ned[:2])
            crab = abs(float(wrap_angle_rad(tel.course_rad - tel.yaw_rad)))
            if cfg.escape_bearings > 0 and crab <= cfg.escape_max_crab_rad:
                p1 = self._escape_target(ptel, goal_xy)
            else:
                head = frame_rad + plan.heading_rad
                p1 = p0 + cfg.escape_reach_m * np.array([math.cos(head), math.sin(head)])
                self._least_risk_bearing, self._least_risk_s = head, tel.time_s
            path_ned = np.column_stack([np.stack([p0, p1]), np.full(2, wp.pos_ned[2])])
        # What may take over: a blocked leg, at once if an intruding point is near, else
        # once it has stayed blocked (``far_block_m``).
        if clear or nearest_m <= cfg.far_block_m:
            self._far_block_frames = 0
        else:
            self._far_block_frames += 1
        blocking = not clear and (
            nearest_m <= cfg.far_block_m or self._far_block_frames >= cfg.far_block_frames
        )
        return _Leg(plan, path_ned, goal_xy, line_points, clear, blocking, narrowed)

    def _decide(
        self,
        tel: Telemetry,
        ptel: Telemetry,
        wp: Waypoint | None,
        leg: _Leg,
        events: list[Transition],
        requests: list[Request],
    ) -> None:
        """The avoidance state machine for one frame: appends its transitions and requests."""
        cfg = self.config
        plan = leg.plan
        taken_over = tel.mode not in ("AUTO", "GUIDED")
        if self.state != "monitor" and taken_over:
            # The pilot or a failsafe (RTL, say) chose a mode: never fight it.
            why = f"{tel.mode} selected by the pilot or a failsafe: not overriding it"
            self._transition(tel.time_s, "monitor", why, events)
        elif self.state == "avoiding" and not cfg.avoidance_enabled:
            requests += self._hand_back(tel, "avoidance switched off", events)
        elif self.state == "monitor":
            holding = tel.mission_seq is not None and tel.mission_seq in self.hold_seqs
            if (
                cfg.avoidance_enabled
                and wp is not None
                and leg.blocking
                and tel.mode == "AUTO"
                and not holding
            ):
                why = (
                    f"line to waypoint {wp.seq} blocked ({leg.line_points} obstacle points"
                    " within the margin of it)"
                )
                if plan is not None and plan.status == "no_path":
                    why += ", no collision-free path"
                elif leg.narrowed:
                    why += f", a path only at the {cfg.no_path_margin_m:g} m margin"
                self._count_bounce(tel, wp)
                self._transition(tel.time_s, "avoiding", why, events)
                self._clear_frames = 0
                self._last_reposition = None
                self._shortcut_ne = None
                self._mission_done = False
                requests.append(SetMode("GUIDED", why))
        elif self.state == "avoiding":
            if tel.mode == "AUTO":
                # Not switched yet (or the request was lost): ask again; the shell rate-limits.
                requests.append(SetMode("GUIDED", "still avoiding"))
            if self._mission_done or wp is None:
                requests += self._hand_back(tel, "mission complete while avoiding", events)
            elif leg.clear and self._rejoin_clear(ptel, leg.goal_xy):
                self._clear_frames += 1
                if self._clear_frames >= cfg.clear_frames_to_rejoin:
                    requests += self._hand_back(
                        tel,
                        f"past the obstacles: line to waypoint {wp.seq} clear for "
                        f"{self._clear_frames} frames",
                        events,
                    )
            else:
                self._clear_frames = 0
            if self.state == "avoiding" and cfg.command == "waypoint":
                requests += self._reposition(ptel)
        elif self.state == "rejoining":
            at_item = self._handback_seq is None or tel.mission_seq == self._handback_seq
            if tel.mode == "AUTO" and at_item and tel.time_s - self._rejoin_sent_s > 0.5:
                self._transition(tel.time_s, "monitor", "vehicle back in AUTO", events)
            elif leg.blocking and cfg.avoidance_enabled:
                why = "line blocked again while rejoining"
                if wp is not None:
                    self._count_bounce(tel, wp)
                self._transition(tel.time_s, "avoiding", why, events)
                self._clear_frames = 0
                self._shortcut_ne = None
                requests.append(SetMode("GUIDED", why))
            elif tel.time_s - self._rejoin_sent_s > cfg.rejoin_timeout_s:
                requests += self._hand_back(tel, "AUTO not confirmed: asking again", events)

    def _update_completion(self, tel: Telemetry) -> None:
        """Monitor: latch the mission as complete once the vehicle is at its last waypoint;
        unlatch when the mission restarts at an earlier item (a DO_JUMP, an operator)."""
        if not self.mission or tel.mission_seq is None:
            return
        if self._completed_at_seq is not None:
            if tel.mission_seq < min(self._completed_at_seq, self.mission[-1].seq):
                self._completed_at_seq = None
            return
        last = self.mission[-1]
        if tel.mission_seq > last.seq:
            return  # an item after the last waypoint: target() is None already
        if tel.mission_seq == last.seq:
            d = math.hypot(last.pos_ned[0] - tel.pos_ned[0], last.pos_ned[1] - tel.pos_ned[1])
            if d <= self.config.acceptance_radius_m:
                self._completed_at_seq = tel.mission_seq

    def _reach_limit_m(self, reach_m: float | None) -> float:
        """How far from the MAV a path is followed: the map's edge (less 1 m), or nearer."""
        limit = self.geometry.radius_m - 1.0
        return limit if reach_m is None else min(limit, reach_m)

    def _clip_to_map(self, xy: FloatArray, reach_m: float | None = None) -> FloatArray:
        """Points (..., 2) beyond the map's edge (or ``reach_m``, if nearer) pulled in
        radially onto it (less 1 m)."""
        r = np.hypot(xy[..., 0], xy[..., 1])
        limit = self._reach_limit_m(reach_m)
        scale = np.where(r > limit, limit / np.maximum(r, 1e-12), 1.0)
        return np.asarray(xy * scale[..., None], dtype=np.float64)

    def _auto_path_xy(
        self, tel: Telemetry, goal_xy: FloatArray, reach_m: float | None = None
    ) -> FloatArray | None:
        """AUTO's way to the goal from the current pose (``auto_rejoin_path_xy``, chords of
        0.2 rad: within R (1 - cos 0.1) = 0.2 m of the arc at R = 40 m), cut at the map's
        edge (or ``reach_m`` from the MAV); None when the goal is inside a turn circle (AUTO
        would circle it)."""
        path = auto_rejoin_path_xy(goal_xy, self._turn_radius_m(tel), step_rad=0.2)
        if path.shape[0] < 2:
            return None
        return self._cut_at_map(path, reach_m)

    def _cut_at_map(self, path: FloatArray, reach_m: float | None) -> FloatArray:
        """The polyline ``path`` (K, 2), planning frame, up to its first point beyond the
        map's edge (or ``reach_m`` from the MAV), that point pulled in onto it."""
        limit = self._reach_limit_m(reach_m)
        inside = np.hypot(path[:, 0], path[:, 1]) < limit
        last = int(np.argmin(inside)) if not np.all(inside) else path.shape[0] - 1
        pts = path[: last + 1].copy()
        pts[-1] = self._clip_to_map(path[last], reach_m)
        return pts

    def _points_near_path(
        self,
        pts: FloatArray,
        extra_margin_m: float,
        inflated: tuple[FloatArray, FloatArray] | None = None,
    ) -> int:
        """How many obstacle points lie within their keep-out radius (``Planner.inflated_points``)
        of the polyline ``pts`` (K, 2), body frame. 0: the way is clear.

        Exact geometry, not cells: a body-frame cell turns with the heading, so a coarse
        far cell that holds an obstacle may cover the leg after a turn and not before. The
        leg test and the rejoin test (the same with extra margin) then disagree about the
        same obstacle, and the engine takes over again a second after handing back."""
        return int(np.count_nonzero(self._near_path(pts, extra_margin_m, inflated)[1]))

    def _near_path(
        self,
        pts: FloatArray,
        extra_margin_m: float,
        inflated: tuple[FloatArray, FloatArray] | None = None,
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Every obstacle point (M, 2) and whether it lies within its keep-out radius of the
        polyline ``pts`` (``_points_near_path``)."""
        p, rho = inflated or self.planner.inflated_points(self._obstacles, extra_margin_m)
        if p.shape[0] == 0 or pts.shape[0] < 2:
            return p, np.zeros(p.shape[0], dtype=bool)
        sq = _segment_sq_distances(pts[:-1], pts[1:] - pts[:-1], p)
        return p, np.any(sq < (rho * rho)[None, :], axis=0)

    def _points_near_auto_path(self, tel: Telemetry, goal_xy: FloatArray) -> tuple[int, float]:
        """Obstacle points too near AUTO's way to the goal (inside the block horizon): how
        many, and the range (m) of the nearest of them from the MAV (inf: none). In waypoint
        mode a point beyond ``far_keepout_range_m`` keeps out by the safety margin alone."""
        cfg = self.config
        if not self._obstacles:
            return 0, math.inf
        reach = cfg.horizons()[0]
        pts = self._auto_path_xy(tel, goal_xy, reach)
        if pts is None:  # the straight line, as far as the map reaches
            pts = np.stack([np.zeros(2), self._clip_to_map(goal_xy, reach)])
        inflated = None
        if cfg.command == "waypoint" and math.isfinite(cfg.far_keepout_range_m):
            p, rho = self.planner.inflated_points(self._obstacles)
            far = np.hypot(p[:, 0], p[:, 1]) > cfg.far_keepout_range_m
            inflated = (p, np.where(far, np.minimum(rho, cfg.planner.safety_margin_m), rho))
        p, near = self._near_path(pts, 0.0, inflated)
        count = int(np.count_nonzero(near))
        if count == 0:
            return 0, math.inf
        return count, float(np.min(np.hypot(p[near, 0], p[near, 1])))

    def _rejoin_clear(self, tel: Telemetry, goal_xy: FloatArray) -> bool:
        """AUTO's own way to the waypoint from here (turn, then line) is clear with the
        extra rejoin margin, and the vehicle is not heading away from the waypoint."""
        cfg = self.config
        bearing = math.atan2(goal_xy[1], goal_xy[0])  # from the planning frame's x
        if abs(bearing) > cfg.rejoin_max_bearing_rad:
            return False
        # The bounce rule wants the line in the camera's view: its bearing from the view's
        # centre, the nose turned by the camera's pan.
        waypoint_mode = cfg.command == "waypoint"
        if (
            (
                (cfg.rejoin_in_view and waypoint_mode)
                or (self._bounces and tel.time_s - self._bounce_s <= cfg.bounce_hold_s)
            )
            and math.hypot(goal_xy[0], goal_xy[1]) > cfg.bounce_exempt_m
            and abs(float(wrap_angle_rad(bearing + self._crab_rad - self._pan_rad)))
            > cfg.rejoin_bounce_bearing_rad
        ):
            return False
        # Inside the map only: beyond it nothing is known, as for the leg test.
        pts = self._auto_path_xy(tel, goal_xy, cfg.horizons()[1])
        if pts is None:
            return False
        if self._points_near_path(pts, cfg.rejoin_extra_margin_m) != 0:
            return False
        if cfg.rejoin_lead_s <= 0.0 or not waypoint_mode:
            return True
        lead = self._auto_path_from_lead_xy(tel, goal_xy, cfg.rejoin_lead_s)
        return lead is not None and self._points_near_path(lead, cfg.rejoin_extra_margin_m) == 0

    def _auto_path_from_lead_xy(
        self, tel: Telemetry, goal_xy: FloatArray, lead_s: float
    ) -> FloatArray | None:
        """AUTO's way to the goal (as ``_auto_path_xy``, planning frame of ``tel``) from the
        pose the vehicle reaches ``lead_s`` seconds on at its present bank: there, on the
        predicted track's course. None when the goal is inside a turn circle from there."""
        # At least one 0.1 s step of the predicted track, whose last chord gives the course.
        track = self._predicted_track_xy(tel, tel.roll_rad, max(lead_s, 0.1))
        end, step = track[-1], track[-1] - track[-2]
        course = math.atan2(step[1], step[0])
        c, s_ = math.cos(course), math.sin(course)
        rot = np.array([[c, s_], [-s_, c]])  # row vectors: planning frame -> lead frame
        path = auto_rejoin_path_xy((goal_xy - end) @ rot.T, self._turn_radius_m(tel), 0.2)
        if path.shape[0] < 2:
            return None
        pts = np.asarray(path @ rot + end, dtype=np.float64)
        return self._cut_at_map(pts, self.config.horizons()[1])

    def _path_margins_m(
        self,
        paths: Sequence[FloatArray],
        inflated: tuple[FloatArray, FloatArray],
        skip_m: float = 0.0,
    ) -> FloatArray:
        """For each polyline (K_i, 2), body frame: the least distance from it of any obstacle
        point less that point's keep-out radius (m; negative: inside it), over the part of
        it beyond ``skip_m`` from its start (along it). inf: no points, or nothing beyond."""
        p, rho = inflated
        out = np.full(len(paths), np.inf)
        if p.shape[0] == 0 or not paths:
            return out
        a = np.concatenate([q[:-1] for q in paths])
        b = np.concatenate([q[1:] for q in paths])
        owner = np.repeat(np.arange(len(paths)), [max(q.shape[0] - 1, 0) for q in paths])
        d = b - a
        ends = np.concatenate(
            [np.cumsum(np.hypot(*np.diff(q, axis=0).T)) for q in paths if q.shape[0] > 1]
        )
        keep = ends > skip_m
        a, d, owner = a[keep], d[keep], owner[keep]
        if not a.shape[0]:
            return out
        per_segment = np.min(np.sqrt(_segment_sq_distances(a, d, p)) - rho[None, :], axis=1)
        np.minimum.at(out, owner, per_segment)
        return out

    def _escape_target(self, tel: Telemetry, goal_xy: FloatArray) -> FloatArray:
        """No path at the full margin: the escape target (NED north, east), see
        ``EngineConfig.escape_reach_m``. Remembers its bearing for the next frame."""
        cfg = self.config
        n = cfg.escape_bearings
        bearings_body = wrap_angle_rad(np.arange(n) * (2.0 * math.pi / n))
        reach = min(cfg.escape_reach_m, self._reach_limit_m(None))
        targets = reach * np.column_stack([np.cos(bearings_body), np.sin(bearings_body)])
        radius = self._turn_radius_m(tel)
        paths: list[FloatArray] = []
        for target in targets:
            path = auto_rejoin_path_xy(target, radius, step_rad=0.2)
            # Inside a turn circle AUTO would circle it: judge the straight line, which the
            # margin then rules out wherever an obstacle is near.
            paths.append(path if path.shape[0] >= 2 else np.stack([np.zeros(2), target]))
        inflated = self.planner.inflated_points(self._obstacles)
        cap = cfg.escape_margin_cap_m
        # The whole way, and the way beyond its first stretch: near the MAV every way starts
        # equally close to what it is already near, and only the second tells turning away
        # from sliding along it.
        score = np.minimum(self._path_margins_m(paths, inflated), cap) + np.minimum(
            self._path_margins_m(paths, inflated, cfg.escape_skip_m), cap
        )
        near_best = np.flatnonzero(score >= float(np.max(score)) - cfg.escape_tolerance_m)
        recent = tel.time_s - self._escape_s <= cfg.escape_hold_s
        if self._escape_bearing is not None and recent:
            prefer = self._escape_bearing - tel.yaw_rad
        else:
            prefer = math.atan2(goal_xy[1], goal_xy[0])
        off = np.abs(wrap_angle_rad(bearings_body[near_best] - prefer))
        best = int(near_best[int(np.argmin(off))])
        self._escape_bearing = float(wrap_angle_rad(tel.yaw_rad + bearings_body[best]))
        self._escape_s = tel.time_s
        return np.asarray(
            unrolled_xy_to_ned(targets[best], tel.yaw_rad) + np.array(tel.pos_ned[:2]),
            dtype=np.float64,
        )

    def _count_bounce(self, tel: Telemetry, wp: Waypoint) -> None:
        """Taking over again: a bounce if soon after a hand-back to this same waypoint."""
        same = self._handback_wp_seq == wp.seq
        if same and tel.time_s - self._rejoin_sent_s <= self.config.bounce_window_s:
            self._bounces += 1
            self._bounce_s = tel.time_s
        elif not same:
            self._bounces = 0

    def _hand_back(self, tel: Telemetry, reason: str, events: list[Transition]) -> list[Request]:
        """Set the mission's current item, then AUTO (the shell sends AUTO once the first is
        acknowledged). Past the last waypoint the item after it, if the mission has one,
        else the last waypoint itself: AUTO, which did not fly the items we flew in GUIDED,
        resumes at the item it was on, and ArduPlane went back from the goal to the start
        and flew the whole field again, unguarded, the mission being complete for us
        (poles-s2 on ArduPlane, docs/evaluation.md, Session 22). At the last waypoint it
        counts the item reached and ends the mission as it would have."""
        wp = self.target()
        if wp is not None:
            seq: int | None = wp.seq
        elif self.mission and self.mission[-1].seq + 1 < self._mission_items:
            seq = self.mission[-1].seq + 1
        elif self.mission:
            seq = self.mission[-1].seq
        else:
            seq = None  # no mission: AUTO as it was
        self._rejoin_sent_s = tel.time_s
        self._handback_seq = seq
        self._handback_wp_seq = wp.seq if wp is not None else None
        self._transition(tel.time_s, "rejoining", reason, events)
        if seq is None:
            return [SetMode("AUTO", reason)]
        return [SetMissionCurrent(seq), SetMode("AUTO", reason)]

    def _commit(
        self, tel: Telemetry, wp: Waypoint, new_ne: FloatArray, plan: PlanResult
    ) -> FloatArray:
        """Plan commitment: keep flying the previous path while it is still clear and not
        much longer than the new one (``commit_ratio``, ``commit_slack_m``).

        Dijkstra's best route can flip between two near-equal ways round an obstacle from one
        frame to the next; a multicopter can follow that, a fixed wing ends up circling
        between them. Returns the path to fly (NED north/east, the vehicle first)."""
        pos = np.array(tel.pos_ned[:2])
        goal = np.array(wp.pos_ned[:2])
        cfg = self.config
        old = self._committed
        chosen = new_ne
        if old is not None and old[0] == wp.seq:
            rest = _remaining_path(old[1], pos, cfg.commit_drop_passed)
            # A path ending short of the goal, within a turn's reach, is one the MAV would
            # circle the end of: never keep it over a fresh plan.
            ends_short = np.hypot(*(rest[-1] - goal)) > 1.0 and _length_m(rest) < (
                2.0 * self._turn_radius_m(tel)
            )
            if rest.shape[0] >= 2 and not ends_short:
                xy = ned_to_unrolled_xy(np.vstack([rest, goal]) - pos, tel.yaw_rad)
                pts = self._clip_to_map(xy)
                clear = bool(
                    np.all(self.geometry.segments_clear(pts[:-1], pts[1:], plan.impassable))
                )
                if clear and _length_m(np.vstack([rest, goal])) <= (
                    cfg.commit_ratio * _length_m(np.vstack([new_ne, goal])) + cfg.commit_slack_m
                ):
                    chosen = rest
        self._committed = (wp.seq, chosen)
        return chosen

    def _turn_radius_m(self, tel: Telemetry) -> float:
        """The radius of the vehicle's turns over the ground, where the obstacles are: the
        coordinated turn at its airspeed and ``auto_bank_rad``, widened by
        ``auto_turn_slack`` or by what its own turns showed (``turns``), whichever is more.
        ArduPlane's SITL turns about 1.6 times as wide as the model (50 m, where the model
        with slack says 40); escapes planned for 40 m ran it into the box they were meant
        to miss (paper-sim, roll mode)."""
        cfg = self.config
        model_m = turn_radius_m(max(tel.airspeed_mps, 5.0), cfg.auto_bank_rad)
        return max(cfg.auto_turn_slack, self.turns.ratio) * model_m

    def _flights_clear(self, tel: Telemetry, targets_ne: FloatArray) -> NDArray[np.bool_]:
        """For each target (K, 2) NED north/east: whether the autopilot's own way to it from
        the current pose, a turn then the straight line, passes no obstacle point closer than
        its keep-out radius (exact geometry, as the leg test: a coarse far cell, judged by
        its covered fraction, may be free with an obstacle in it, and ArduPlane flies
        straight at the target whatever the cells say)."""
        targets = np.atleast_2d(targets_ne)
        if not self._obstacles and not self._blind:
            return np.ones(targets.shape[0], dtype=bool)
        goals = ned_to_unrolled_xy(targets - np.array(tel.pos_ned[:2]), tel.yaw_rad)
        # The points and their radii once for every target, not once per target.
        inflated = self.planner.inflated_points(self._obstacles)
        return np.array([self._flight_clear(tel, goal, inflated) for goal in goals], dtype=bool)

    def _flight_clear(
        self,
        tel: Telemetry,
        goal_xy: FloatArray,
        inflated: tuple[FloatArray, FloatArray],
        seen: bool = True,
    ) -> bool:
        """One target of ``_flights_clear``, planning frame, against ``inflated``; in a
        blind crab, and with ``seen``, on looked-at ground too (``seen_way_crab_rad``)."""
        path = self._auto_path_xy(tel, goal_xy)
        return (
            path is not None
            and self._points_near_path(path, 0.0, inflated) == 0
            and (not (seen and self._blind) or self._on_seen_ground(tel, path))
        )

    def _farthest_clear_point(self, tel: Telemetry, min_m: float) -> FloatArray | None:
        """The farthest point along the smoothed plan (every 10 m and at its corners, up to
        ``reposition_max_m`` along it, at least ``min_m`` from the vehicle) whose turn then
        line from here is clear (``_flights_clear``): NED (north, east, down), or None. In a
        blind crab (``seen_way_crab_rad``) the farthest one on looked-at ground, else (none
        is) the farthest clear one as in still air: flying at a corner of the plan that AUTO's
        turn does not reach clear is worse than a line over unseen ground."""
        path = self._path_ned
        if path.shape[0] < 2:
            return None
        pos = np.array(tel.pos_ned[:2])
        cum = _cumulative_m(path[:, :2])
        max_m = self.config.reposition_max_m
        stations = np.arange(min_m, min(cum[-1], max_m) + 1e-9, 10.0)
        stations = np.unique(np.concatenate([stations, cum[1:][cum[1:] <= max_m]]))
        cands, k = _points_along(path[:, :2], cum, stations)
        far = np.hypot(cands[:, 0] - pos[0], cands[:, 1] - pos[1]) >= min_m
        cands, k = cands[far], k[far]
        if cands.shape[0] == 0:
            return None
        best = cands.shape[0] - 1  # with no obstacles (and no blind crab), every way is clear
        if self._obstacles or self._blind:
            # From the farthest along the plan back, stopping at the first clear: the nearer
            # ones need no test (most frames, one of the first few is clear).
            goals = ned_to_unrolled_xy(cands - pos, tel.yaw_rad)
            inflated = self.planner.inflated_points(self._obstacles)
            while best >= 0 and not self._flight_clear(tel, goals[best], inflated):
                best -= 1
            if best < 0 and self._blind:
                best = cands.shape[0] - 1
                while best >= 0 and not self._flight_clear(tel, goals[best], inflated, False):
                    best -= 1
            if best < 0:
                return None
        return np.array([cands[best, 0], cands[best, 1], path[k[best] + 1, 2]])

    def _shortcut_candidates(self) -> FloatArray:
        """The shortcut points (``EngineConfig.shortcut_ranges_m``) inside the map, planning
        frame (K, 2)."""
        cfg = self.config
        limit = self._reach_limit_m(None)
        ranges = np.array([r for r in cfg.shortcut_ranges_m if r < limit])
        half = cfg.shortcut_half_angle_rad
        bearings = np.arange(-half, half + 1e-9, cfg.shortcut_step_rad)
        r, b = np.meshgrid(ranges, bearings, indexing="ij")
        return np.column_stack([(r * np.cos(b)).ravel(), (r * np.sin(b)).ravel()])

    def _first_clear_shortcut(
        self,
        tel: Telemetry,
        goal_xy: FloatArray,
        cands: FloatArray,
        inflated: tuple[FloatArray, FloatArray],
    ) -> int | None:
        """The first of ``cands`` (planning frame (K, 2), in the order to try them) that a
        turn then a line reach clear and whose line on to the goal is clear, against the
        points and keep-out radii ``inflated`` (grown by ``shortcut_extra_margin_m``); None:
        none of them."""
        p, rho = inflated
        rho_sq = (rho * rho)[None, :]
        # The line on to the waypoint, as far as the map reaches: beyond it nothing is known.
        end = self._clip_to_map(goal_xy)
        turns_left = 8  # AUTO's turn onto the line rarely matters where the line is clear
        for chunk in np.array_split(np.arange(cands.shape[0]), -(-cands.shape[0] // 16)):
            c = cands[chunk]
            out_clear = ~np.any(_segment_sq_distances(np.zeros_like(c), c, p) < rho_sq, axis=1)
            on_clear = ~np.any(_segment_sq_distances(c, end - c, p) < rho_sq, axis=1)
            for k in chunk[out_clear & on_clear]:
                path = self._auto_path_xy(tel, cands[k])
                if (
                    path is not None
                    and self._points_near_path(path, 0.0, inflated) == 0
                    and (not self._blind or self._on_seen_ground(tel, path))
                ):
                    return int(k)
                turns_left -= 1
                if turns_left == 0:
                    return None
        return None

    def _shortcut(
        self, tel: Telemetry, wp: Waypoint, max_cost_m: float, keep_cost_m: float | None = None
    ) -> tuple[FloatArray, float] | None:
        """The shortcut point whose way to ``wp`` (out to it, then on) is at most
        ``max_cost_m`` long: NED (north, east, down) and that length (m); None: no such
        point is clear. The one in force is kept while it stays clear, at least the nearest
        shortcut range away, and at most ``keep_cost_m`` long (default ``max_cost_m``);
        else the cheapest. Two ways round a tree can cost within metres of each other, and
        a choice made afresh each frame swung the MAV from one to the other."""
        cfg = self.config
        if not cfg.shortcut_ranges_m or not self._obstacles:
            return None
        pos = np.array(tel.pos_ned[:2])
        goal = ned_to_unrolled_xy(np.array(wp.pos_ned[:2]) - pos, tel.yaw_rad)
        inflated = self.planner.inflated_points(self._obstacles, cfg.shortcut_extra_margin_m)
        held = self._shortcut_ne
        if held is not None:
            c = ned_to_unrolled_xy(held[:2] - pos, tel.yaw_rad)
            r = float(np.hypot(c[0], c[1]))
            cost = r + float(np.hypot(*(goal - c)))
            keep = max_cost_m if keep_cost_m is None else keep_cost_m
            if (
                r >= min(cfg.shortcut_ranges_m)
                and r < self._reach_limit_m(None)
                and cost <= keep
                and self._first_clear_shortcut(tel, goal, c[None, :], inflated) is not None
            ):
                return held, cost
        cands = self._shortcut_cands
        cost = np.hypot(cands[:, 0], cands[:, 1]) + np.hypot(*(goal - cands).T)
        # Cheapest first, and only those short enough to be flown: where the plan is near the
        # best way (most frames) nothing is left to check.
        order = np.argsort(cost, kind="stable")
        order = order[cost[order] <= max_cost_m]
        k = self._first_clear_shortcut(tel, goal, cands[order], inflated) if order.size else None
        if k is None:
            return None
        best = int(order[k])
        ne = unrolled_xy_to_ned(cands[best], tel.yaw_rad) + pos
        return np.array([ne[0], ne[1], wp.pos_ned[2]]), float(cost[best])

    def _shortcut_or(
        self, tel: Telemetry, wp: Waypoint, point: FloatArray | None, hold: bool = True
    ) -> FloatArray | None:
        """``point`` (the plan's farthest clear point), or the waypoint itself
        (``shortcut_goal``), or the shortcut (``_shortcut``), when the way through it is
        ``shortcut_gain`` shorter than the plan's way to ``wp`` (half that to keep the
        shortcut in force). ``hold``: the choice becomes the shortcut in force; else this
        is only a look, and the one in force stays."""
        gain = self.config.shortcut_gain
        path = self._path_ned
        found: tuple[FloatArray, float] | None = None
        chosen = point
        if gain < 1.0 and path.shape[0] >= 2:
            goal_ne = np.array(wp.pos_ned[:2], dtype=np.float64)
            plan_m = _length_m(path[:, :2]) + float(np.hypot(*(goal_ne - path[-1, :2])))
            if self.config.shortcut_goal and self._goal_direct(tel, goal_ne, plan_m):
                chosen = np.array([goal_ne[0], goal_ne[1], wp.pos_ned[2]])
            else:
                found = self._shortcut(tel, wp, (1.0 - gain) * plan_m, (1.0 - 0.5 * gain) * plan_m)
                chosen = point if found is None else found[0]
        if hold:
            self._shortcut_ne = None if found is None else found[0]
        return chosen

    def _goal_direct(self, tel: Telemetry, goal_ne: FloatArray, plan_m: float) -> bool:
        """Whether the waypoint at ``goal_ne`` (NED north, east) is itself the target, the
        plan's way to it being ``plan_m`` long (``EngineConfig.shortcut_goal``)."""
        cfg = self.config
        pos = np.array(tel.pos_ned[:2])
        direct_m = float(np.hypot(*(goal_ne - pos)))
        if direct_m >= self._reach_limit_m(None) or direct_m > (1.0 - cfg.shortcut_gain) * plan_m:
            return False
        goal_xy = ned_to_unrolled_xy(goal_ne - pos, tel.yaw_rad)
        wide = self.planner.inflated_points(self._obstacles, cfg.shortcut_extra_margin_m)
        if self._flight_clear(tel, goal_xy, wide):
            return True
        return cfg.shortcut_goal_ratio * direct_m <= plan_m and self._flight_clear(
            tel, goal_xy, self.planner.inflated_points(self._obstacles)
        )

    # -- where the camera has looked (``EngineConfig.seen_plan_cost``) ------------------------
    def _mark_seen(self, body: Pose2D, pan_rad: float = 0.0) -> None:
        """Mark the grid cells inside this frame's view wedge (``seen_edge_m`` in from its
        edges, out to ``seen_range_m``), about the camera's pan ``pan_rad`` off the nose."""
        cfg = self.config
        if self.fov is None:
            return
        cell = cfg.seen_cell_m
        pos = np.array([body.north_m, body.east_m])
        if self._seen is None:
            n = math.ceil(6000.0 / cell)
            self._seen = np.zeros((n, n), dtype=bool)
            self._seen_origin = pos - 0.5 * n * cell
        grid = self._seen
        rng = min(cfg.seen_range_m, self.fov.max_range_m)
        half = self.fov.half_azimuth_rad
        lo = np.floor((pos - rng - self._seen_origin) / cell).astype(int)
        hi = np.ceil((pos + rng - self._seen_origin) / cell).astype(int)
        lo = np.clip(lo, 0, grid.shape[0] - 1)
        hi = np.clip(hi, 0, grid.shape[0] - 1)
        if np.any(hi <= lo):
            return
        i = np.arange(lo[0], hi[0] + 1)
        j = np.arange(lo[1], hi[1] + 1)
        cn = self._seen_origin[0] + (i + 0.5) * cell - pos[0]
        ce = self._seen_origin[1] + (j + 0.5) * cell - pos[1]
        dn, de = np.meshgrid(cn, ce, indexing="ij")
        aim_rad = body.yaw_rad + pan_rad
        c, s_ = math.cos(aim_rad), math.sin(aim_rad)
        x = c * dn + s_ * de  # along the camera's axis
        y = -s_ * dn + c * de  # to the right
        inside = (
            (x > 0.0)
            & (dn * dn + de * de <= rng * rng)
            & (x * math.sin(half) - np.abs(y) * math.cos(half) >= cfg.seen_edge_m)
        )
        grid[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1] |= inside

    def _on_seen_ground(self, tel: Telemetry, path_xy: FloatArray) -> bool:
        """Whether the polyline ``path_xy`` (planning frame; ``tel`` its telemetry) lies on
        looked-at ground from ``seen_skip_m`` to ``seen_plan_m`` along it, every
        ``seen_cell_m`` (``seen_way_crab_rad``)."""
        cfg = self.config
        grid = self._seen
        if grid is None:
            return True
        cum = _cumulative_m(path_xy)
        stations = np.arange(cfg.seen_skip_m, min(float(cum[-1]), cfg.seen_plan_m), cfg.seen_cell_m)
        if stations.size == 0:
            return True
        pts, _ = _points_along(path_xy, cum, stations)
        ne = unrolled_xy_to_ned(pts, tel.yaw_rad) + np.array(tel.pos_ned[:2])
        idx = np.floor((ne - self._seen_origin) / cfg.seen_cell_m).astype(int)
        if np.any((idx < 0) | (idx >= grid.shape[0])):
            return False
        return bool(np.all(grid[idx[:, 0], idx[:, 1]]))

    def _prices_unseen(self) -> bool:
        """Whether the planner prices ground never looked at (``seen_plan_cost`` > 0, in
        waypoint mode, or roll mode with ``seen_plan_roll``): the grid is kept only then."""
        cfg = self.config
        return cfg.seen_plan_cost > 0.0 and (cfg.command != "roll" or cfg.seen_plan_roll)

    def _unseen_cell_cost(self, tel: Telemetry) -> FloatArray | None:
        """The planner's price per cell for ground never looked at (``seen_plan_cost``), or
        None: off. ``tel``: the planning frame's telemetry."""
        cfg = self.config
        grid = self._seen
        if not self._prices_unseen() or grid is None or self.fov is None:
            return None
        c = self.geometry.centres_xy
        r = np.hypot(c[:, 0], c[:, 1])
        near = (r >= cfg.seen_skip_m) & (r <= cfg.seen_plan_m)
        ne = unrolled_xy_to_ned(c[near], tel.yaw_rad) + np.array(tel.pos_ned[:2])
        idx = np.floor((ne - self._seen_origin) / cfg.seen_cell_m).astype(int)
        n = grid.shape[0]
        inside = np.all((idx >= 0) & (idx < n), axis=1)
        seen = np.zeros(idx.shape[0], dtype=bool)
        seen[inside] = grid[idx[inside, 0], idx[inside, 1]]
        cost = np.zeros(c.shape[0])
        cost[np.flatnonzero(near)[~seen]] = cfg.seen_plan_cost
        return cost

    def _corridor_cost(self, tel: Telemetry, frame_rad: float, wp: Waypoint) -> FloatArray | None:
        """The planner's price per cell (``corridor_cost``) for cells whose centre lies
        farther than ``corridor_m`` from the path in force to ``wp`` (its rest from the
        vehicle, then the waypoint), in the planning frame ``frame_rad``; None when off, in
        monitor, or with no path in force to ``wp``."""
        cfg = self.config
        held = self._committed
        if cfg.corridor_cost <= 0.0 or held is None or held[0] != wp.seq or self.state == "monitor":
            return None
        pos = np.array(tel.pos_ned[:2])
        way = np.vstack(
            [
                _remaining_path(held[1], pos, self.config.commit_drop_passed),
                np.array(wp.pos_ned[:2]),
            ]
        )
        xy = ned_to_unrolled_xy(way - pos, frame_rad)
        d2 = _segment_sq_distances(xy[:-1], xy[1:] - xy[:-1], self.geometry.centres_xy)
        return np.where(d2.min(axis=0) > cfg.corridor_m**2, cfg.corridor_cost, 0.0)

    def _reposition_target(self, tel: Telemetry) -> FloatArray | None:
        """Waypoint mode: the point to send with DO_REPOSITION. ArduPlane turns and flies
        straight at it from wherever it is, not along our plan, so the target is the farthest
        clear point along the plan (``_farthest_clear_point``, at least ``reposition_min_m``
        away), or the shortcut past the plan where that is much shorter (``_shortcut_or``);
        else the plan's first corner, which the plan's own first segment reaches clear."""
        if self._reflex_target is not None:
            return self._reflex_target
        return self._plan_target(tel)

    def _plan_target(self, tel: Telemetry, hold: bool = True) -> FloatArray | None:
        """The DO_REPOSITION target the plan gives (``_reposition_target``, the turn aside);
        ``hold`` as ``_shortcut_or``'s."""
        path = self._path_ned
        if path.shape[0] < 2:
            return None
        point = self._farthest_clear_point(tel, self.config.reposition_min_m)
        wp = self.target()
        if wp is not None:
            point = self._shortcut_or(tel, wp, point, hold)
        return point if point is not None else np.asarray(path[1], dtype=np.float64)

    def _reposition(self, tel: Telemetry) -> list[Request]:
        target = self._reposition_target(tel)
        if target is None:
            return []
        last = self._last_reposition
        moved = last is None or np.hypot(target[0] - last[0], target[1] - last[1]) > (
            self.config.reposition_shift_m
        )
        due = tel.time_s - self._last_reposition_s >= self.config.reposition_period_s
        # The target in force no longer flies clear (an obstacle seen late): replace it now.
        stale = self._reflex_target is not None or (
            last is not None and not bool(self._flights_clear(tel, np.array(last))[0])
        )
        if stale and tel.time_s - self._last_reposition_s >= 0.3:
            due = moved = True
        if moved and due:
            self._last_reposition = (float(target[0]), float(target[1]))
            self._last_reposition_s = tel.time_s
            aim = self._aim_point(tel, target)
            return [Reposition((float(aim[0]), float(aim[1]), float(target[2])))]
        return []

    def _aim_point(self, tel: Telemetry, target: FloatArray) -> FloatArray:
        """The point sent with DO_REPOSITION for ``target`` (NED north, east): on the ray
        from the vehicle through it, at least ``reposition_aim_m`` away (see there)."""
        pos = np.array(tel.pos_ned[:2])
        v = np.asarray(target[:2], dtype=np.float64) - pos
        d = float(np.hypot(v[0], v[1]))
        aim_m = self.config.reposition_aim_m
        if d >= aim_m or d < 1e-6:
            return np.asarray(target[:2], dtype=np.float64)
        return np.asarray(pos + v * (aim_m / d), dtype=np.float64)

    def on_telemetry(self, tel: Telemetry) -> RollCommand | None:
        """Roll command while avoiding in roll mode (None otherwise): towards the pursuit
        point (``pursuit_ne``) when the last frame found one, else from the vector-field
        follower on the plan's current segment."""
        if self.state != "avoiding" or self.config.command != "roll" or tel.mode != "GUIDED":
            return None
        if self._reflex_side:
            return RollCommand(self._reflex_side * self.config.follower.roll_limit_rad)
        roll = self._plan_roll(tel)
        return RollCommand(roll) if roll is not None else None

    def _plan_roll(self, tel: Telemetry) -> float | None:
        """The roll (rad) the plan commands: see ``on_telemetry``; None with no path."""
        if self._pursuit is not None:
            # Pure pursuit: the course straight at the point from wherever the MAV is now,
            # which makes the turn-then-line that ``_flights_clear`` found clear; a line
            # from where it was would be rejoined from outside the turn instead.
            target = self._pursuit
            return follow_line_roll(
                tel.pos_ned[:2],
                target,
                tel.pos_ned[:2],
                tel.course_rad,
                tel.airspeed_mps,
                self.config.follower,
            )
        path = self._path_ned
        if path.shape[0] < 2:
            return None
        # A first leg of a few metres (the MAV to an inner cell's centre) points anywhere;
        # follow the next one then, which starts there.
        k = 1 if path.shape[0] > 2 and _length_m(path[:2, :2]) < 15.0 else 0
        k = _fillet_segment(path[:, :2], k, np.asarray(tel.pos_ned[:2]), self._turn_radius_m(tel))
        return follow_line_roll(
            path[k, :2],
            path[k + 1, :2],
            tel.pos_ned[:2],
            tel.course_rad,
            tel.airspeed_mps,
            self.config.follower,
        )

    @property
    def path_ned(self) -> FloatArray:
        return self._path_ned

    @property
    def plan_obstacles(self) -> tuple[TrackedObstacle, ...]:
        """The latest frame's obstacle memory in the planning frame: the frame of
        ``FrameResult.pose`` (its yaw is the course with ``plan_frame = "course"``), in which
        ``FrameResult.plan`` is drawn. ``memory`` itself stays in the camera's body frame."""
        return self._obstacles

    @property
    def pursuit_ne(self) -> FloatArray | None:
        """Roll mode: the point (NED north, east; m) the roll commands steer for, or None
        while they follow the plan's segments (``EngineConfig.roll_pursuit_min_m``)."""
        return self._pursuit


def _track_room_m(track_xy: FloatArray, points: FloatArray, radii: FloatArray) -> float:
    """The least room (m) any sample of ``track_xy`` (K, 2) leaves to an obstacle point (M, 2)
    beyond its radius (M,); inf with no points. Negative: inside a radius."""
    if points.shape[0] == 0:
        return math.inf
    d2 = _segment_sq_distances(track_xy[:-1], np.diff(track_xy, axis=0), points)
    return float(np.min(np.sqrt(d2.min(axis=0)) - radii))


def _segment_sq_distances(a: FloatArray, d: FloatArray, p: FloatArray) -> FloatArray:
    """Squared distances (S, M) from each segment ``a + t d``, t in [0, 1] ((S, 2) each), to
    each point ``p`` (M, 2).

    The way checks call this about ten times a frame on a few hundred points: two (S, M)
    buffers worked in place, on contiguous columns, rather than a dozen temporaries. The
    arithmetic is the plain formula's, operation for operation (tests compare bit for bit)."""
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)[:, None]
    ax, ay = a[:, 0:1].copy(), a[:, 1:2].copy()
    dx, dy = d[:, 0:1].copy(), d[:, 1:2].copy()
    px, py = p[:, 0].copy(), p[:, 1].copy()
    t = np.subtract(px[None, :], ax)
    t *= dx
    g = np.subtract(py[None, :], ay)
    g *= dy
    t += g
    t /= dd
    np.clip(t, 0.0, 1.0, out=t)
    np.multiply(t, dx, out=g)  # gx = a_x + t d_x - p_x
    g += ax
    g -= px
    t *= dy  # gy = a_y + t d_y - p_y
    t += ay
    t -= py
    g *= g
    t *= t
    g += t
    return g


def _length_m(path_ne: FloatArray) -> float:
    d = np.diff(path_ne, axis=0)
    return float(np.hypot(d[:, 0], d[:, 1]).sum())


def _fillet_segment(path_ne: FloatArray, k: int, pos_ne: FloatArray, radius_m: float) -> int:
    """The segment of ``path_ne`` (K, 2) to follow from ``pos_ne``, starting at segment ``k``:
    the next one once the vehicle is within the fillet distance R tan(turn / 2) of the corner
    between them, where a turn of radius R onto the next segment must begin (the fillet path
    manager of Beard and McLain, *Small Unmanned Aircraft*, ch. 11).

    Following a segment up to its corner turns too late: the plan's corners are cell centres
    that stay about one inner ring ahead of the vehicle as it replans, so a fixed wing that
    waits for the corner flies straight on into what the corner was going round."""
    while k + 2 < path_ne.shape[0]:
        d1 = path_ne[k + 1] - path_ne[k]
        d2 = path_ne[k + 2] - path_ne[k + 1]
        n1, n2 = float(np.hypot(*d1)), float(np.hypot(*d2))
        if n1 < 1e-9 or n2 < 1e-9:
            k += 1
            continue
        cos_turn = float(np.clip(np.dot(d1, d2) / (n1 * n2), -1.0, 1.0))
        # Beyond ~170 deg tan blows up: a reversal is begun at once.
        fillet_m = min(radius_m * math.tan(0.5 * min(math.acos(cos_turn), math.radians(170))), n1)
        if float(np.hypot(*(path_ne[k + 1] - pos_ne))) > fillet_m:
            break
        k += 1
    return k


def _sum_costs(*costs: FloatArray | None) -> FloatArray | None:
    """The sum of per-cell prices, those that are None left out (None: none at all)."""
    held = [c for c in costs if c is not None]
    return sum(held[1:], start=held[0]) if held else None


def _cumulative_m(path: FloatArray) -> FloatArray:
    """Distance (m) along a polyline (K, 2) to each of its vertices, 0 first."""
    seg = np.diff(path, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])


def _points_along(
    path: FloatArray, cum_m: FloatArray, stations_m: FloatArray
) -> tuple[FloatArray, NDArray[np.intp]]:
    """The points (S, 2) of a polyline (K, 2) at ``stations_m`` along it (``cum_m`` from
    ``_cumulative_m``), and the segment each lies on."""
    seg = np.diff(path, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])  # the same floats ``cum_m`` was summed from
    k = np.minimum(np.searchsorted(cum_m, stations_m, side="right") - 1, seg.shape[0] - 1)
    frac = np.where(seg_len[k] > 0, (stations_m - cum_m[k]) / np.maximum(seg_len[k], 1e-9), 0.0)
    return path[k] + frac[:, None] * seg[k], k


def _remaining_path(
    path_ne: FloatArray, pos_ne: FloatArray, drop_passed: bool = False
) -> FloatArray:
    """The part of a path in force (K, 2) still ahead of ``pos_ne``: the vehicle, then the
    vertices after the segment nearest to it.

    The path's first point is where the vehicle was when the path was chosen (a plan starts
    at the vehicle, a kept path at the position it was kept from). As the engine has been
    tuned, it counts as a vertex, so the segment from it, a frame's flight behind the
    vehicle, is nearly always the nearest and the first corner is kept after the vehicle
    has flown by it (``EngineConfig.commit_drop_passed``). With ``drop_passed`` only the
    vertices after the first point are the path's own: the rest starts at the vertex the
    vehicle is nearest the segment of, or after it once the vehicle is beyond its start."""
    own = path_ne[1:] if drop_passed else path_ne
    if own.shape[0] < 2:
        return np.vstack([pos_ne, own])
    a, b = own[:-1], own[1:]
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    along = np.einsum("ij,ij->i", pos_ne - a, d) / dd
    t = np.clip(along, 0.0, 1.0)
    gap = np.hypot(*(a + t[:, None] * d - pos_ne).T)
    k = int(np.argmin(gap))
    passed = along[k] > 0.0 or not drop_passed
    return np.vstack([pos_ne, own[k + 1 :] if passed else own[k:]])
