"""``gcs-guidance sim``: the SITL stub and the service together over real loopback UDP.

This is (with ``eval``) the only place that wires ``sitl`` and ``gcs_guidance`` together. The
SITL runs in the same event loop through its asyncio endpoint (its own sockets, its own
simulated clock), the service talks to it over a UDP port on 127.0.0.1 exactly as it
would to a real autopilot.

Lockstep (the default): the service runs on a ``VirtualClock`` and the SITL awaits a
``LockstepBarrier`` after every physics step, so the same scenario and seed fly the same
flight on any machine; a fixed uplink delay in vehicle time stands in for the radio link.
``pacing="realtime"`` keeps the wall-clock pacing (``speedup``) for demos and latency figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from gcs_guidance.core.engine import EngineConfig, FrameResult
from gcs_guidance.errors import ConfigError, GuidanceError
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.service import GuidanceService, ServiceConfig, summarize_ms
from sitl.shell.endpoint import SitlConfig, SitlEndpoint
from virtual_obstacles.scenario import Scenario, load_scenario

log = logging.getLogger("gcs_guidance.sim")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


Pacing = Literal["lockstep", "realtime"]
PACINGS: tuple[Pacing, ...] = ("lockstep", "realtime")

#: Telemetry-to-command delay (s of vehicle time) in lockstep: a ground station behind a
#: telemetry radio sees roughly 40-80 ms each way on a SiK link at 57600 baud plus its own
#: processing, so a command acts on telemetry about 100 ms old.
DEFAULT_COMMAND_DELAY_S = 0.1

#: Simulated seconds flown past the goal (or the time limit) before the service is stopped.
RUN_OUT_S = 1.0

#: Report keys that measure the machine rather than the flight: everything else in a
#: lockstep report is the same for the same scenario and seed.
WALL_CLOCK_KEYS = (
    "wall_time_s",
    "realtime_factor",
    "planning_ms",
    "engine_ms",
    "command_latency_ms",
    "tlog",
)


class SimError(GuidanceError):
    """The simulation itself failed (not the flight): e.g. the lockstep barrier stalled."""


@dataclass(frozen=True)
class SimOptions:
    """One ``sim`` run. ``pacing``: ``lockstep`` (default; the SITL steps only once the
    service has handled everything, deterministic, as fast as the CPU allows) or ``realtime``
    (the SITL follows the wall clock times ``speedup``). ``command_delay_s``: simulated delay
    between telemetry and the commands that answer it (None: 0.1 s in lockstep, 0 in real
    time, where the machine adds its own)."""

    scenario: str = "paper-sim"
    speedup: float = 10.0
    engine: EngineConfig = field(default_factory=EngineConfig)
    seed: int = 0
    tlog_dir: Path | None = None
    time_limit_s: float | None = None
    acceptance_radius_m: float = 30.0
    link_timeout_s: float = 3.0
    # (duration in simulated s) of a link outage started once the service is avoiding.
    link_pause_s: float | None = None
    progress: bool = False
    snapshot_period_s: float = 4.0
    mqtt: Any = None  # gcs_guidance.shell.mqtt.MqttSettings
    # Initial SITL parameters, e.g. {"FS_LONG_TIMEOUT": 10.0}.
    sitl_params: dict[str, float] = field(default_factory=dict)
    # Called once the SITL and the service run (tests use it to act mid-flight).
    on_started: Callable[[SitlEndpoint, GuidanceService], Any] | None = None
    pacing: Pacing = "lockstep"
    command_delay_s: float | None = None

    def __post_init__(self) -> None:
        if self.pacing not in PACINGS:
            raise ConfigError(f"pacing: must be one of {', '.join(PACINGS)}, got {self.pacing!r}")

    @property
    def effective_command_delay_s(self) -> float:
        if self.command_delay_s is not None:
            return self.command_delay_s
        return DEFAULT_COMMAND_DELAY_S if self.pacing == "lockstep" else 0.0


@dataclass
class SimResult:
    report: dict[str, Any]
    scenario: Scenario
    snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]]
    service: GuidanceService
    true_track_ned: np.ndarray
    link_pause: dict[str, Any] | None = None


class LockstepBarrier:
    """Makes the SITL wait, after each physics step, until the service is done with it.

    ``settle(t)`` advances the service's virtual clock to the SITL's time ``t`` (waking its
    due timers), then yields to the event loop until every byte each side sent has been read
    by the other (loopback UDP delivers in order and, short of a full buffer, never loses a
    datagram) and the counts have stayed put for a few loop turns, so that tasks woken by the
    last packet (a timer, the shutdown) have run too. What the service sends in answer is read
    by the SITL before its next step; no wall-clock timing enters the flight.
    """

    #: Loop turns with no new bytes, after the counts balance, before the step is settled:
    #: covers a wake-up chain (event -> future -> task) that sends only a few hops later.
    QUIET_TURNS = 3
    #: Wall seconds without progress after which a stalled barrier is an error, not a wait.
    STALL_S = 30.0

    def __init__(self, clock: VirtualClock, sitl: SitlEndpoint, service: GuidanceService) -> None:
        self.clock = clock
        self.sitl = sitl
        self.service = service
        self.turns = 0

    def _counts(self) -> tuple[int, int, int, int] | None:
        link = self.service.link
        if link is None:
            return None  # the service is not (or no longer) listening: nothing to wait for
        st = link.stats
        return (self.sitl.bytes_sent, st.bytes_in, st.bytes_out, self.sitl.bytes_received)

    async def settle(self, time_s: float) -> None:
        self.clock.advance_to(time_s)
        quiet = 0
        last: tuple[int, int, int, int] | None = None
        stall_since: float | None = None
        while True:
            await asyncio.sleep(0)
            self.turns += 1
            counts = self._counts()
            if counts is None:
                return
            balanced = counts[0] == counts[1] and counts[2] == counts[3]
            quiet = quiet + 1 if balanced and counts == last else 0
            last = counts
            if quiet >= self.QUIET_TURNS:
                return
            if not balanced:
                now = time.perf_counter()
                if stall_since is None:
                    stall_since = now
                elif now - stall_since > self.STALL_S:
                    sent, read, sent_back, read_back = counts
                    raise SimError(
                        f"lockstep stalled: SITL sent {sent} bytes, service read {read};"
                        f" service sent {sent_back}, SITL read {read_back}"
                    )
            else:
                stall_since = None


def _route_limit_s(scenario: Scenario) -> float:
    start = np.array(scenario.vehicle.start_ned)
    legs = [start, *[np.array(w) for w in scenario.waypoints_ned]]
    route_m = sum(float(np.hypot(*(b - a)[:2])) for a, b in itertools.pairwise(legs))
    return 2.5 * route_m / scenario.vehicle.airspeed_mps + 60.0


async def _wait_listening(service: GuidanceService, task: asyncio.Task[None]) -> None:
    """Return once the service's link is open (lockstep: the SITL must not send to a port
    nobody reads, or its bytes would never balance)."""
    while service.link is None:
        if task.done():
            task.result()  # raises the service's own error
            raise SimError("the service stopped before opening its link")
        await asyncio.sleep(0)


async def run_sim(options: SimOptions) -> SimResult:
    scenario = load_scenario(options.scenario)
    port = free_udp_port()
    goal = np.array(scenario.waypoints_ned[-1])
    limit = options.time_limit_s or _route_limit_s(scenario)
    snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]] = []
    last_snap = [-math.inf]
    lockstep = options.pacing == "lockstep"
    clock = VirtualClock() if lockstep else None

    service: GuidanceService | None = None

    def on_frame(res: FrameResult) -> None:
        assert service is not None
        if service.engine.state != "monitor" and (
            res.pose.time_s - last_snap[0] >= options.snapshot_period_s
        ):
            last_snap[0] = res.pose.time_s
            pos = (res.pose.north_m, res.pose.east_m, res.pose.yaw_rad)
            snapshots.append((res, service.engine.memory.obstacles, pos))

    service = GuidanceService(
        ServiceConfig(
            connect=f"udpin:127.0.0.1:{port}",
            scenario=scenario,
            engine=options.engine,
            tlog_dir=options.tlog_dir,
            link_timeout_s=options.link_timeout_s,
            camera_seed=options.seed,
            mqtt=options.mqtt,
        ),
        on_frame=on_frame,
        clock=clock,
    )
    sitl_cfg = SitlConfig(
        scenario=options.scenario,
        outs=(f"udp:127.0.0.1:{port}",),
        speedup=options.speedup,
        seed=options.seed,
        params=options.sitl_params,
        uplink_delay_s=options.effective_command_delay_s,
    )
    true_track: list[tuple[float, float, float, float]] = []
    stop = asyncio.Event()
    wall0 = time.perf_counter()
    pause_info: dict[str, Any] | None = None
    svc_task = asyncio.create_task(service.run(stop), name="guidance-service")
    barrier: LockstepBarrier | None = None
    side_task = None
    outcome: dict[str, Any] = {"reached": False, "end_s": None}
    try:
        if lockstep:
            await _wait_listening(service, svc_task)

        async def settle(t: float) -> None:
            assert barrier is not None
            await barrier.settle(t)

        sitl = SitlEndpoint(sitl_cfg, settle=settle if lockstep else None)
        if clock is not None:
            barrier = LockstepBarrier(clock, sitl, service)
        step = [0]
        next_progress = [0.0]

        def watch() -> None:
            """After every physics step: the true track, the goal, the time limit."""
            step[0] += 1
            t = sitl.autopilot.time_s
            pos = sitl.autopilot.model.pos_ned
            if step[0] % 5 == 0:  # 10 Hz of the 50 Hz physics
                true_track.append((t, *pos))
            if outcome["end_s"] is not None:
                # A second's run-out past the goal, so the telemetry in the tlog (what the
                # eval judges) crosses the acceptance circle too, not only the true track.
                if t >= outcome["end_s"] + RUN_OUT_S and not stop.is_set():
                    stop.set()  # the service hands back and closes while the SITL flies on
                return
            dist_m = float(np.hypot(pos[0] - goal[0], pos[1] - goal[1]))
            if dist_m <= options.acceptance_radius_m or t >= limit:
                outcome["reached"] = dist_m <= options.acceptance_radius_m
                outcome["end_s"] = t
            elif options.progress and t >= next_progress[0]:
                next_progress[0] += 10.0
                assert service is not None
                st = service.tracker.state
                mode = st.mode_name if st is not None else "?"
                print(
                    f"t={t:6.1f} s  {service.avoidance_state:<10} mode {mode:<7}"
                    f" {dist_m:6.0f} m to go",
                    file=sys.stderr,
                )

        sitl.on_step(watch)
        pause = _LinkPause(sitl, service, options.link_pause_s) if options.link_pause_s else None
        if pause is not None:
            sitl.on_step(pause.on_step)
        async with sitl:
            if options.on_started is not None:
                started = options.on_started(sitl, service)
                if asyncio.iscoroutine(started):
                    side_task = asyncio.create_task(started)
            # The service ends once the goal or the time limit sets ``stop`` (or on its own
            # error); the SITL keeps stepping meanwhile so that the hand-back is flown.
            await asyncio.wait({svc_task}, return_when=asyncio.FIRST_COMPLETED)
            sim_time = float(outcome["end_s"] if outcome["end_s"] is not None else sitl.sim_time_s)
            collisions = sitl.stats.collisions
        if pause is not None:
            pause_info = pause.info
    finally:
        if side_task is not None:
            side_task.cancel()
            # A failed test script must not keep the service running: swallow it here.
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await side_task
        stop.set()
        if not svc_task.done():
            svc_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await svc_task
    wall = time.perf_counter() - wall0
    reached = bool(outcome["reached"])
    track = np.array(true_track) if true_track else np.zeros((0, 4))
    clear = scenario.world.horizontal_clearances_m(track[:, 1:3]) if track.size else np.array([])
    min_clear = float(clear.min()) if clear.size else math.inf
    traj = np.array(service.stats.trajectory) if service.stats.trajectory else np.zeros((0, 4))
    path_len = float(np.hypot(*np.diff(traj[:, 1:3], axis=0).T).sum()) if len(traj) > 1 else 0.0
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "command": options.engine.command,
        "pacing": options.pacing,
        "command_delay_s": options.effective_command_delay_s,
        "seed": options.seed,
        "reached_goal": reached,
        "collisions": len(collisions),
        "min_clearance_m": round(min_clear, 2) if math.isfinite(min_clear) else None,
        "path_length_m": round(path_len, 1),
        "sim_time_s": round(sim_time, 2),
        "wall_time_s": round(wall, 2),
        "realtime_factor": round(sim_time / wall, 1) if wall > 0 else None,
        # One planning cycle as the issue counts it: render + perception + map + plan +
        # guidance decision. "engine_ms" is the same without the virtual camera.
        "planning_ms": summarize_ms(service.stats.cycle_ms),
        "engine_ms": summarize_ms(service.stats.engine_ms),
        "command_latency_ms": summarize_ms(service.stats.latency_ms),
        "replans": service.stats.frames,
        "mode_changes": [[round(t, 2), m] for t, m in service.stats.mode_changes],
        "transitions": [[round(e.time_s, 2), e.new, e.reason] for e in service.stats.transitions],
        "link_events": [[round(t, 2), s] for t, s in service.stats.link_events],
        "roll_commands": service.stats.roll_commands,
        "collided_with": sorted({c.obstacle_id for c in collisions}),
        "trajectory": [[round(v, 2) for v in row] for row in traj.tolist()],
        "tlog": str(service.tlog_file) if service.tlog_file else None,
    }
    return SimResult(report, scenario, snapshots, service, track, pause_info)


class _LinkPause:
    """Once the service flies the vehicle, cut the link for ``seconds`` of simulated time and
    count the roll commands the service sent meanwhile once it had declared the link lost
    (checked after every physics step, so the result does not depend on the wall clock)."""

    def __init__(self, sitl: SitlEndpoint, service: GuidanceService, seconds: float) -> None:
        self.sitl, self.service, self.seconds = sitl, service, seconds
        self.t0: float | None = None
        self.saw_lost = False
        self.sent_before = 0
        self.sent_while_lost = 0

    def on_step(self) -> None:
        svc, now = self.service, self.sitl.sim_time_s
        if self.t0 is None:
            if svc.engine.state == "avoiding":
                self.t0 = now
                self.sent_before = svc.stats.roll_commands
                self.sitl.pause_link(self.seconds)
            return
        if now < self.t0 + self.seconds and svc.avoidance_state == "link_lost":
            if not self.saw_lost:
                self.saw_lost = True
                self.sent_before = svc.stats.roll_commands
            self.sent_while_lost = svc.stats.roll_commands - self.sent_before

    @property
    def info(self) -> dict[str, Any] | None:
        if self.t0 is None:
            return None
        return {
            "paused_at_s": self.t0,
            "seconds": self.seconds,
            "saw_link_lost": self.saw_lost,
            "roll_commands_while_lost": self.sent_while_lost,
        }


def write_plot(result: SimResult, path: Path) -> None:
    """Fig. 5-like overview (obstacles, mission path, flown path, start, goal) and Fig. 4-like
    body-frame panels at a few moments of the avoidance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon

    from gcs_guidance.core.plot import draw_map
    from virtual_obstacles.solids import Box

    snaps = result.snapshots
    picks = (
        [snaps[int(i)] for i in np.linspace(0, len(snaps) - 1, min(4, len(snaps)))] if snaps else []
    )
    fig = plt.figure(figsize=(6 + 4.5 * max(1, len(picks)) / 2 * 1.0, 7))
    ncols = 1 + (len(picks) + 1) // 2
    ax = fig.add_subplot(2, ncols, (1, ncols + 1))
    scen = result.scenario
    for ob in scen.obstacles:
        if isinstance(ob, Box):
            ne = ob.corners_ne()
            ax.add_patch(Polygon(np.asarray(ne)[:, ::-1], closed=True, color="0.5"))
        else:
            ax.add_patch(Circle((ob.center_ne[1], ob.center_ne[0]), ob.radius_m, color="0.5"))
    route = np.array([scen.vehicle.start_ned, *scen.waypoints_ned])
    ax.plot(route[:, 1], route[:, 0], "k--", lw=1, label="waypoint path")
    traj = np.array(result.report["trajectory"]) if result.report["trajectory"] else None
    if traj is not None and len(traj):
        ax.plot(traj[:, 2], traj[:, 1], "-", color="tab:red", lw=1.5, label="flown path")
    ax.plot(route[0, 1], route[0, 0], "s", color="tab:blue", ms=8, label="start")
    ax.plot(route[-1, 1], route[-1, 0], "+", color="tab:green", ms=14, mew=3, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    r = result.report
    outcome = "reached" if r["reached_goal"] else "NOT reached"
    ax.set_title(
        f"{r['scenario']} ({r['command']}): goal {outcome},"
        f" {r['collisions']} collisions, min clearance {r['min_clearance_m']} m",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="best")
    geo = result.service.engine.geometry
    for k, (res, obstacles, _pos) in enumerate(picks):
        sub = fig.add_subplot(2, ncols, 2 + (k % (ncols - 1)) + (k // (ncols - 1)) * ncols)
        draw_map(
            sub, geo, res.plan, obstacles, view_radius_m=200.0, title=f"t = {res.pose.time_s:.0f} s"
        )
        sub.tick_params(labelsize=6)
        sub.xaxis.label.set_fontsize(7)
        sub.yaxis.label.set_fontsize(7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def print_summary(report: dict[str, Any], out: Callable[[str], None] = print) -> None:
    p = report["planning_ms"]
    out(
        f"{report['scenario']} [{report['command']}]: reached_goal={report['reached_goal']} "
        f"collisions={report['collisions']} min_clearance={report['min_clearance_m']} m "
        f"path={report['path_length_m']} m sim={report['sim_time_s']} s "
        f"wall={report['wall_time_s']} s ({report.get('realtime_factor')}x real time,"
        f" {report.get('pacing', 'realtime')}) planning median {p['median']} ms p99 {p['p99']} ms"
    )
