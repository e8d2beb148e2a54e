"""``gcs-guidance bench``: the closed-loop planning cycle, stage by stage, on three maps.

Frames come from closed-loop flights, not single views: at start the bench flies the
densest evaluation families (``forest`` and ``poles`` by default, seed 0) in lockstep
``sim``, so the flights are the same on every machine, and records every camera frame with
the telemetry it was taken at and the goal the engine planned to. The replay then runs each
frame through the stages the service runs:

- ``render``: the virtual camera (timed once per frame, the same for every map);
- ``perception`` (depth map -> detections) and ``tracking`` (eq. 5, Algorithm 1, pruning),
  on the recorded depth map, so the obstacle memory grows and is forgotten as in the flight;
- on each map: ``occupancy`` (cells of the memory's obstacles, turn keep-out), ``risk``,
  ``dijkstra`` (edge weights, the search, the path) and ``smoothing`` (Algorithm 2).

``cycle`` is everything but the render (perception through smoothing); ``planner`` is
occupancy through smoothing. The maps are timed interleaved, frame by frame, so that machine
noise hits them alike; read the figures as ratios. ``engine_*`` (multires only) is the
whole ``AvoidanceEngine.on_frame`` replayed on the same frames: the cycle plus the avoidance
decision (AUTO's way checked against the map, plan commitment, the rejoin test).

Success (per map, over the frames with a goal): a plan to the goal whose smoothed path
(inside the map) keeps out of every true obstacle footprint; ``success_rate_in_view`` counts
only the part of the path the camera covered (its horizontal FOV and range).
``mean_path_cost_ratio``: smoothed path length over the uniform grid's, averaged over the
frames where both succeed.

``tracked_obstacles``: the cost of tracking and planning against the number of remembered
obstacles (synthetic poles spread over the map), to show it grows at most linearly.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.engine import AvoidanceEngine, EngineConfig, Telemetry, Waypoint
from gcs_guidance.core.geometry import ned_to_unrolled_xy, unrolled_xy_to_ned
from gcs_guidance.core.perception import detect_obstacles
from gcs_guidance.core.planner import Planner, PlanResult
from gcs_guidance.core.polar_map import GridGeometry, MapGeometry, PolarGeometry, PolarMapConfig
from gcs_guidance.core.tracking import (
    FieldOfView,
    ObstacleMemory,
    Pose2D,
    TrackedObstacle,
    update_memory,
)
from virtual_obstacles.world import World

#: The families the bench flies by default: the most obstacles tracked at once.
DEFAULT_FAMILIES = ("forest", "poles")
MAPS = ("multires", "uniform_polar", "uniform_grid")
PLANNER_STAGES = ("occupancy", "risk", "dijkstra", "smoothing")
STAGES = ("render", "perception", "tracking", *PLANNER_STAGES)
OBSTACLE_COUNTS = (10, 50, 200, 1000)


@dataclass(frozen=True, slots=True)
class RecordedFrame:
    """One camera frame of a closed-loop flight: the telemetry it was taken at, the depth
    map, the goal the engine planned to (unrolled body frame, m; None: no plan), the turn
    radius it planned with (m), and the mission the engine held then."""

    telemetry: Telemetry
    depth: DepthMap
    goal_xy: tuple[float, float] | None
    turn_radius_m: float
    mission: tuple[Waypoint, ...]
    mission_items: int


@dataclass(frozen=True)
class Recording:
    """A recorded flight: its frames, the field of view and engine configuration it flew
    with, and the true world (for the success test)."""

    name: str
    frames: tuple[RecordedFrame, ...]
    fov: FieldOfView | None
    engine: EngineConfig
    world: World
    camera: Any  # virtual_obstacles.scenario.CameraConfig


def record_flight(family: str, seed: int = 0, command: str = "roll") -> Recording:
    """Fly one generated field in lockstep ``sim`` and record every camera frame."""
    from gcs_guidance.shell.sim import SimOptions, run_sim
    from virtual_obstacles.families import generate
    from virtual_obstacles.scenario import load_scenario, scenario_to_toml

    frames: list[RecordedFrame] = []
    held: dict[str, Any] = {}

    def on_started(_sitl: Any, service: Any) -> None:
        engine: AvoidanceEngine = service.engine
        held["fov"], held["config"] = engine.fov, engine.config
        inner = engine.on_frame

        def recording_on_frame(tel: Telemetry, depth: DepthMap) -> Any:
            mission, items = engine.mission, engine._mission_items
            res = inner(tel, depth)
            goal = None
            if res.plan is not None:
                # The replay plans on the memory, in the camera's body frame: the goal too
                # (the engine's own plan is in the planning frame of ``res.pose``).
                ne = unrolled_xy_to_ned(res.plan.goal_xy, res.pose.yaw_rad)
                body = ned_to_unrolled_xy(ne, tel.yaw_rad)
                goal = (float(body[0]), float(body[1]))
            radius = engine._turn_radius_m(tel)
            frames.append(RecordedFrame(tel, depth, goal, radius, mission, items))
            return res

        engine.on_frame = recording_on_frame  # type: ignore[method-assign]

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{family}-s{seed}.toml"
        path.write_text(scenario_to_toml(generate(family, seed)), encoding="utf-8")
        scenario = load_scenario(path)
        engine_cfg = replace(EngineConfig(), command=command)  # type: ignore[arg-type]
        options = SimOptions(scenario=str(path), seed=seed, engine=engine_cfg)
        asyncio.run(run_sim(replace(options, on_started=on_started)))
    return Recording(
        f"{family}-s{seed}-{command}",
        tuple(frames),
        held.get("fov"),
        held.get("config", engine_cfg),
        scenario.world,
        scenario.camera,
    )


def geometries() -> dict[str, MapGeometry]:
    """The three maps the bench compares, over the same radius."""
    finest = PolarMapConfig().levels[0]
    radius = PolarMapConfig().radius_m
    return {
        "multires": PolarGeometry(),
        "uniform_polar": PolarGeometry(
            PolarMapConfig.uniform(finest.sector_rad, finest.ring_m, radius)
        ),
        "uniform_grid": GridGeometry(cell_m=8.0, radius_m=radius),
    }


class _StageClock:
    """Stage durations (s) from the ``mark`` calls of ``Planner.plan``."""

    def __init__(self) -> None:
        self.t = 0.0
        self.spent: dict[str, float] = {}

    def start(self) -> None:
        self.spent = {}
        self.t = time.perf_counter()

    def mark(self, stage: str) -> None:
        now = time.perf_counter()
        self.spent[stage] = self.spent.get(stage, 0.0) + now - self.t
        self.t = now


def _pose(tel: Telemetry) -> Pose2D:
    return Pose2D(tel.pos_ned[0], tel.pos_ned[1], tel.yaw_rad, tel.time_s)


@dataclass
class _Samples:
    """Per-frame milliseconds of each stage (and of the derived sums), one list each."""

    ms: dict[str, list[float]]

    @classmethod
    def empty(cls) -> _Samples:
        return cls({k: [] for k in (*STAGES, "cycle", "planner", "engine")})

    def add(self, name: str, seconds: float) -> None:
        self.ms[name].append(seconds * 1e3)


def _stats(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"median_ms": math.nan, "p99_ms": math.nan}
    a = np.asarray(values)
    return {
        "median_ms": round(float(np.median(a)), 4),
        "p99_ms": round(float(np.percentile(a, 99)), 4),
    }


def _collision_free(
    res: PlanResult,
    tel: Telemetry,
    world: World,
    radius_m: float,
    fov: tuple[float, float] | None,
) -> bool:
    """The smoothed path inside the map (or, with ``fov`` = (half azimuth rad, range m), only
    the part the camera could see) enters no true obstacle footprint."""
    pts = []
    for a, b in itertools.pairwise(res.smoothed_xy):
        t = np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 0.5)))[:, None]
        seg = a + t * (b - a)
        r = np.hypot(seg[:, 0], seg[:, 1])
        keep = r < radius_m
        if fov is not None:
            keep &= (np.abs(np.arctan2(seg[:, 1], seg[:, 0])) <= fov[0]) & (r <= fov[1])
        pts.append(seg[keep])
    xy = np.concatenate(pts) if pts else np.zeros((0, 2))
    if xy.shape[0] == 0:
        return True
    ne = unrolled_xy_to_ned(xy, tel.yaw_rad) + np.array(tel.pos_ned[:2])
    return bool(np.all(world.horizontal_clearances_m(ne) > 0.0))


def _replay_engine(rec: Recording, times: _Samples) -> None:
    """The whole engine step on every frame (multires), for ``engine_*``."""
    engine = AvoidanceEngine((), rec.engine, rec.fov)
    mission: tuple[Waypoint, ...] | None = None
    for fr in rec.frames:
        if fr.mission is not mission:
            engine.set_mission(fr.mission, fr.mission_items)
            mission = fr.mission
        t0 = time.perf_counter()
        engine.on_frame(fr.telemetry, fr.depth)
        times.add("engine", time.perf_counter() - t0)


def replay(
    recordings: Sequence[Recording],
    repeats: int = 1,
    render: bool = True,
    baseline_every: int = 2,
) -> tuple[dict[str, _Samples], dict[str, dict[tuple[int, int], tuple[PlanResult, Telemetry]]]]:
    """Replay the recorded frames through every stage on every map, ``repeats`` times.
    Plans of the first pass are kept, keyed by (recording, frame), for the success figures.
    ``baseline_every``: the two baselines plan on every n-th frame only (they are slow;
    tracking still sees every frame, and multires plans on all of them)."""
    from virtual_obstacles.camera import VirtualCamera

    geos = geometries()
    engine_cfg = recordings[0].engine if recordings else EngineConfig()
    planners = {name: Planner(geo, engine_cfg.planner) for name, geo in geos.items()}
    samples = {name: _Samples.empty() for name in planners}
    plans: dict[str, dict[tuple[int, int], tuple[PlanResult, Telemetry]]] = {
        n: {} for n in planners
    }
    clock = _StageClock()
    for rep in range(repeats):
        for ri, rec in enumerate(recordings):
            camera = VirtualCamera(replace(rec.camera, seed=0)) if render else None
            memory = ObstacleMemory()
            cfg = rec.engine
            for k, fr in enumerate(rec.frames):
                tel = fr.telemetry
                if camera is not None:
                    t0 = time.perf_counter()
                    camera.render(
                        rec.world,
                        tel.pos_ned,
                        tel.roll_rad,
                        tel.pitch_rad,
                        tel.yaw_rad,
                        tel.airspeed_mps,
                        tel.time_s,
                        pan_rad=fr.depth.pan_rad,
                    )
                    render_s = time.perf_counter() - t0
                t0 = time.perf_counter()
                detections = detect_obstacles(fr.depth, config=cfg.perception)
                t1 = time.perf_counter()
                fov = rec.fov.aimed(fr.depth.pan_rad) if rec.fov is not None else None
                memory = update_memory(memory, _pose(tel), detections, cfg.memory, fov)
                t2 = time.perf_counter()
                if fr.goal_xy is None:
                    continue
                names = [n for n in planners if n == "multires" or k % baseline_every == 0]
                shift = k % len(names)  # rotate the order, so no map always runs first
                for name in names[shift:] + names[:shift]:
                    s = samples[name]
                    clock.start()
                    res = planners[name].plan(
                        memory.obstacles, fr.goal_xy, fr.turn_radius_m, mark=clock.mark
                    )
                    planner_s = sum(clock.spent.values())
                    if camera is not None:
                        s.add("render", render_s)
                    s.add("perception", t1 - t0)
                    s.add("tracking", t2 - t1)
                    for stage in PLANNER_STAGES:
                        s.add(stage, clock.spent.get(stage, 0.0))
                    s.add("planner", planner_s)
                    s.add("cycle", (t2 - t0) + planner_s)
                    if rep == 0:
                        plans[name][(ri, k)] = (res, tel)
        if rep == 0:
            for rec in recordings:
                _replay_engine(rec, samples["multires"])
    return samples, plans


def _synthetic_obstacles(count: int, rng: np.random.Generator) -> tuple[TrackedObstacle, ...]:
    """``count`` poles (12 points on a 3 m circle each) spread over the map ahead."""
    out = []
    ring = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
    circle = 3.0 * np.column_stack([np.cos(ring), np.sin(ring)])
    for i in range(count):
        r = rng.uniform(40.0, 300.0)
        b = rng.uniform(-math.pi / 2, math.pi / 2)
        c = np.array([r * math.cos(b), r * math.sin(b)])
        cov = np.diag([0.5 + 0.001 * r * r, 0.3])
        out.append(TrackedObstacle(i, c + circle, c, cov, 0.0, 0.0))
    return tuple(out)


def obstacle_curve(
    counts: Sequence[int] = OBSTACLE_COUNTS, repeats: int = 20, seed: int = 0
) -> list[dict[str, float]]:
    """Milliseconds of one tracking update (with an empty frame) and of one multires plan
    against ``counts`` remembered obstacles."""
    rng = np.random.default_rng(seed)
    planner = Planner(PolarGeometry())
    out = []
    for n in counts:
        obstacles = _synthetic_obstacles(n, rng)
        memory = ObstacleMemory(Pose2D(0.0, 0.0, 0.0, 0.0), obstacles, n)
        track, plan = [], []
        for k in range(repeats):
            pose = Pose2D(0.1 * (k + 1), 0.0, 0.0, 0.1 * (k + 1))
            t0 = time.perf_counter()
            update_memory(memory, pose, ())
            t1 = time.perf_counter()
            planner.plan(obstacles, (600.0, 0.0), 30.0)
            t2 = time.perf_counter()
            track.append(t1 - t0)
            plan.append(t2 - t1)
        tr, pl = float(np.median(track)) * 1e3, float(np.median(plan)) * 1e3
        out.append(
            {
                "obstacles": n,
                "tracking_ms": round(tr, 4),
                "planner_ms": round(pl, 4),
                "total_ms": round(tr + pl, 4),
                "us_per_obstacle": round(1e3 * (tr + pl) / n, 3),
            }
        )
    return out


def run(
    families: Sequence[str] = DEFAULT_FAMILIES,
    seed: int = 0,
    repeats: int = 1,
    recordings: Sequence[Recording] | None = None,
    curve: Sequence[int] = OBSTACLE_COUNTS,
) -> dict[str, Any]:
    """Record (unless given), replay and summarise; returns the JSON-able figures.
    ``curve``: the obstacle counts of ``tracked_obstacles`` (empty: no curve)."""
    if recordings is None:
        commands = itertools.cycle(("roll", "waypoint"))
        recordings = [record_flight(f, seed, c) for f, c in zip(families, commands, strict=False)]
    samples, plans = replay(recordings, repeats=repeats)
    radius = {name: geo.radius_m for name, geo in geometries().items()}
    cam = recordings[0].camera if recordings else None
    fov = (cam.fov_rad[0] / 2, cam.max_range_m) if cam is not None else None
    # Success on the frames every map planned, so the rates compare like with like.
    common = sorted(set.intersection(*(set(p) for p in plans.values())))
    success: dict[str, list[bool]] = {}
    success_fov: dict[str, list[bool]] = {}
    for name, by_frame in plans.items():
        items = [(by_frame[key], recordings[key[0]].world) for key in common]
        success[name] = [
            r.status == "ok" and _collision_free(r, tel, world, radius[name], None)
            for (r, tel), world in items
        ]
        success_fov[name] = [
            r.status == "ok" and _collision_free(r, tel, world, radius[name], fov)
            for (r, tel), world in items
        ]
    out: dict[str, Any] = {}
    cells = geometries()
    for name in plans:
        s = samples[name].ms
        ratios = [
            plans[name][key][0].length_m / plans["uniform_grid"][key][0].length_m
            for key, ok, okg in zip(common, success[name], success["uniform_grid"], strict=True)
            if ok and okg and plans["uniform_grid"][key][0].length_m > 0
        ]
        cyc, pl = _stats(s["cycle"]), _stats(s["planner"])
        fig: dict[str, Any] = {
            "cells": cells[name].n_cells,
            "edges": cells[name].n_edges,
            # The pre-closed-loop keys, kept: now the closed-loop cycle.
            "median_ms": cyc["median_ms"],
            "p99_ms": cyc["p99_ms"],
            "cycle_median_ms": cyc["median_ms"],
            "cycle_p99_ms": cyc["p99_ms"],
            "planner_median_ms": pl["median_ms"],
            "planner_p99_ms": pl["p99_ms"],
            "stages": {stage: _stats(s[stage]) for stage in STAGES},
            "frames": len(plans[name]),
            "success_frames": len(common),
            "success_rate": round(float(np.mean(success[name])), 4) if common else math.nan,
            "success_rate_in_view": (
                round(float(np.mean(success_fov[name])), 4) if common else math.nan
            ),
            "mean_path_cost_ratio": round(float(np.mean(ratios)), 4) if ratios else math.nan,
        }
        if repeats > 1 and s["cycle"]:
            # Each frame's fastest pass: what the code costs once a shared machine's
            # preemptions are taken out (a floor, not what a flight sees).
            for key in ("cycle", "planner"):
                best = np.asarray(s[key]).reshape(repeats, -1).min(axis=0)
                fig[f"{key}_best_of_repeats"] = _stats(best.tolist())
        if s["engine"]:
            e = _stats(s["engine"])
            fig["engine_median_ms"], fig["engine_p99_ms"] = e["median_ms"], e["p99_ms"]
        out[name] = fig
    mr, up = out["multires"], out["uniform_polar"]
    mr["speedup_vs_uniform_polar"] = round(up["cycle_median_ms"] / mr["cycle_median_ms"], 2)
    mr["planner_speedup_vs_uniform_polar"] = round(
        up["planner_median_ms"] / mr["planner_median_ms"], 2
    )
    out["flights"] = [
        {
            "name": r.name,
            "frames": len(r.frames),
            "planned": sum(f.goal_xy is not None for f in r.frames),
        }
        for r in recordings
    ]
    if curve:
        out["tracked_obstacles"] = obstacle_curve(curve)
    return out


def print_table(figures: dict[str, Any], out: Callable[[str], None] = print) -> None:
    flights = ", ".join(f"{f['name']} ({f['frames']} frames)" for f in figures["flights"])
    out(f"closed-loop planning cycle, replayed from {flights}; one core, ms")
    out(
        f"{'map':<14}{'cells':>7}{'edges':>8}{'cycle med':>10}{'p99':>8}{'planner med':>12}"
        f"{'p99':>8}{'success':>9}{'in view':>9}{'len/grid':>10}"
    )
    for name in MAPS:
        f = figures[name]
        out(
            f"{name:<14}{f['cells']:>7.0f}{f['edges']:>8.0f}{f['cycle_median_ms']:>10.3f}"
            f"{f['cycle_p99_ms']:>8.3f}{f['planner_median_ms']:>12.3f}{f['planner_p99_ms']:>8.3f}"
            f"{f['success_rate']:>9.3f}{f['success_rate_in_view']:>9.3f}"
            f"{f['mean_path_cost_ratio']:>10.3f}"
        )
    out("")
    out("stage median / p99 (ms)")
    out(f"{'map':<14}" + "".join(f"{s:>17}" for s in STAGES))
    for name in MAPS:
        st = figures[name]["stages"]
        out(
            f"{name:<14}"
            + "".join(f"{st[s]['median_ms']:>8.3f} /{st[s]['p99_ms']:>7.3f}" for s in STAGES)
        )
    mr = figures["multires"]
    if "cycle_best_of_repeats" in mr:
        out("")
        out("each frame's fastest pass (preemptions taken out), median / p99 (ms)")
        for name in MAPS:
            c, p = figures[name]["cycle_best_of_repeats"], figures[name]["planner_best_of_repeats"]
            out(
                f"{name:<14} cycle {c['median_ms']:.3f} / {c['p99_ms']:.3f}"
                f"   planner {p['median_ms']:.3f} / {p['p99_ms']:.3f}"
            )
    out("")
    out(
        f"multires: planner {mr['planner_speedup_vs_uniform_polar']:.1f}x and cycle"
        f" {mr['speedup_vs_uniform_polar']:.1f}x faster than uniform_polar; the whole engine"
        f" step (with the avoidance decision) {mr.get('engine_median_ms', math.nan):.3f} ms"
        f" median, {mr.get('engine_p99_ms', math.nan):.3f} ms p99"
    )
    if "tracked_obstacles" in figures:
        out("")
        out("cost against tracked obstacles (multires, median ms)")
        out(f"{'obstacles':>10}{'tracking':>10}{'planner':>10}{'total':>10}{'us/obstacle':>13}")
        for row in figures["tracked_obstacles"]:
            out(
                f"{row['obstacles']:>10}{row['tracking_ms']:>10.3f}{row['planner_ms']:>10.3f}"
                f"{row['total_ms']:>10.3f}{row['us_per_obstacle']:>13.2f}"
            )


def run_cli(families: Sequence[str], seed: int, repeats: int, as_json: bool) -> int:
    figures = run(families=families, seed=seed, repeats=repeats)
    if as_json:
        print(json.dumps(figures))
        return 0
    print_table(figures)
    return 0
