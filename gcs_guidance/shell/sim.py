"""``gcs-guidance sim``: the SITL stub and the service together over real loopback UDP.

This is the only place that wires ``sitl`` and ``gcs_guidance`` together (DESIGN.md). The
SITL runs in the same event loop through its asyncio endpoint (its own sockets, its own
simulated clock), the service talks to it over a UDP port on 127.0.0.1 exactly as it
would to a real autopilot.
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
from typing import Any

import numpy as np

from gcs_guidance.core.engine import EngineConfig, FrameResult
from gcs_guidance.shell.service import GuidanceService, ServiceConfig, summarize_ms
from sitl.shell.endpoint import SitlConfig, SitlEndpoint
from virtual_obstacles.scenario import Scenario, load_scenario

log = logging.getLogger("gcs_guidance.sim")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class SimOptions:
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


@dataclass
class SimResult:
    report: dict[str, Any]
    scenario: Scenario
    snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]]
    service: GuidanceService
    true_track_ned: np.ndarray
    link_pause: dict[str, Any] | None = None


async def run_sim(options: SimOptions) -> SimResult:
    scenario = load_scenario(options.scenario)
    port = free_udp_port()
    goal = np.array(scenario.waypoints_ned[-1])
    start = np.array(scenario.vehicle.start_ned)
    legs = [start, *[np.array(w) for w in scenario.waypoints_ned]]
    route_m = sum(float(np.hypot(*(b - a)[:2])) for a, b in itertools.pairwise(legs))
    limit = options.time_limit_s or 2.5 * route_m / scenario.vehicle.airspeed_mps + 60.0
    snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]] = []
    last_snap = [-math.inf]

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
    )
    sitl_cfg = SitlConfig(
        scenario=options.scenario,
        outs=(f"udp:127.0.0.1:{port}",),
        speedup=options.speedup,
        seed=options.seed,
        params=options.sitl_params,
    )
    true_track: list[tuple[float, float, float, float]] = []
    stop = asyncio.Event()
    wall0 = time.perf_counter()
    pause_info: dict[str, Any] | None = None
    async with SitlEndpoint(sitl_cfg) as sitl:
        step = [0]

        def record() -> None:
            step[0] += 1
            if step[0] % 5 == 0:  # 10 Hz of the 50 Hz physics
                vs = sitl.autopilot.model.pos_ned
                true_track.append((sitl.autopilot.time_s, *vs))

        sitl.on_step(record)
        svc_task = asyncio.create_task(service.run(stop))
        side_task = None
        if options.on_started is not None:
            started = options.on_started(sitl, service)
            if asyncio.iscoroutine(started):
                side_task = asyncio.create_task(started)
        pause_task = None
        if options.link_pause_s is not None:
            pause_task = asyncio.create_task(
                _pause_when_avoiding(sitl, service, options.link_pause_s)
            )
        reached = False
        next_progress = 0.0
        try:
            while sitl.sim_time_s < limit:
                await asyncio.sleep(0.02)
                if svc_task.done():
                    svc_task.result()
                    break
                pos = sitl.autopilot.model.pos_ned
                if float(np.hypot(pos[0] - goal[0], pos[1] - goal[1])) <= (
                    options.acceptance_radius_m
                ):
                    reached = True
                    break
                if options.progress and sitl.sim_time_s >= next_progress:
                    next_progress += 10.0
                    d = float(np.hypot(pos[0] - goal[0], pos[1] - goal[1]))
                    st = service.tracker.state
                    mode = st.mode_name if st is not None else "?"
                    print(
                        f"t={sitl.sim_time_s:6.1f} s  {service.avoidance_state:<10} "
                        f"mode {mode:<7}"
                        f" {d:6.0f} m to go",
                        file=sys.stderr,
                    )
        finally:
            if pause_task is not None:
                pause_task.cancel()
                # A failed outage helper must not keep the service running: swallow it here.
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await pause_task
                if pause_task.done() and not pause_task.cancelled():
                    if pause_task.exception() is None:
                        pause_info = pause_task.result()
                    else:
                        log.warning("link-pause helper failed: %s", pause_task.exception())
            if side_task is not None:
                side_task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await side_task
            stop.set()
            with contextlib.suppress(asyncio.CancelledError):
                await svc_task
        sim_time = sitl.sim_time_s
        collisions = sitl.stats.collisions
    wall = time.perf_counter() - wall0
    track = np.array(true_track) if true_track else np.zeros((0, 4))
    clear = scenario.world.horizontal_clearances_m(track[:, 1:3]) if track.size else np.array([])
    min_clear = float(clear.min()) if clear.size else math.inf
    traj = np.array(service.stats.trajectory) if service.stats.trajectory else np.zeros((0, 4))
    path_len = float(np.hypot(*np.diff(traj[:, 1:3], axis=0).T).sum()) if len(traj) > 1 else 0.0
    report: dict[str, Any] = {
        "scenario": scenario.name,
        "command": options.engine.command,
        "reached_goal": reached,
        "collisions": len(collisions),
        "min_clearance_m": round(min_clear, 2) if math.isfinite(min_clear) else None,
        "path_length_m": round(path_len, 1),
        "sim_time_s": round(sim_time, 2),
        "wall_time_s": round(wall, 2),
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


async def _pause_when_avoiding(
    sitl: SitlEndpoint, service: GuidanceService, seconds: float
) -> dict[str, Any]:
    """Once the service flies the vehicle, cut the link for ``seconds`` of simulated time and
    count what the service sent meanwhile (besides its heartbeat)."""
    await sitl.wait_for(lambda: service.engine.state == "avoiding", timeout_s=120.0)
    sent_before = service.stats.roll_commands
    t0 = sitl.sim_time_s
    sitl.pause_link(seconds)
    saw_lost = False
    sent_while_lost = 0
    while sitl.sim_time_s < t0 + seconds:
        await asyncio.sleep(0.01)
        if service.avoidance_state == "link_lost":
            if not saw_lost:
                saw_lost = True
                sent_before = service.stats.roll_commands
            sent_while_lost = service.stats.roll_commands - sent_before
    return {
        "paused_at_s": t0,
        "seconds": seconds,
        "saw_link_lost": saw_lost,
        "roll_commands_while_lost": sent_while_lost,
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
        f"wall={report['wall_time_s']} s planning median {p['median']} ms p99 {p['p99']} ms"
    )
