"""``gcs-guidance bench``: one full planning cycle on three maps, side by side.

The same recorded obstacle views (depth maps of the ``paper-sim`` field rendered from many
poses along the S -> E leg) are replayed through detections -> occupancy -> risk ->
Dijkstra -> smoothing on each map. Rendering is done once, before timing: the benchmark
measures the planner, not the virtual camera. Maps are timed interleaved (view by view) so
that machine noise hits them alike, and the figures are read as ratios.

Success: a plan to the goal whose smoothed path (inside the map) keeps out of every true
obstacle footprint. A single view cannot know the obstacles outside the camera's field of
view, so ``success_rate_in_view`` also gives the rate over the part of the path the camera
covered (its horizontal FOV and range): that part depends on the planner alone.
``mean_path_cost_ratio``: smoothed path length over the uniform grid's,
averaged over the views where both succeed.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import dataclass

import numpy as np

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.geometry import ned_to_unrolled_xy, unrolled_xy_to_ned
from gcs_guidance.core.perception import detect_obstacles
from gcs_guidance.core.planner import Planner, PlanResult
from gcs_guidance.core.polar_map import GridGeometry, MapGeometry, PolarGeometry, PolarMapConfig
from virtual_obstacles.world import World


@dataclass(frozen=True, slots=True)
class View:
    pos_ned: tuple[float, float, float]
    yaw_rad: float
    goal_xy: tuple[float, float]
    depth: DepthMap


def make_views(count: int, seed: int) -> tuple[list[View], World]:
    """Depth maps of the paper-sim field from ``count`` random poses along the leg."""
    from virtual_obstacles.camera import VirtualCamera
    from virtual_obstacles.scenario import load_scenario

    scenario = load_scenario("paper-sim")
    world = scenario.world
    camera = VirtualCamera(scenario.camera)
    rng = np.random.default_rng(seed)
    start = np.array(scenario.vehicle.start_ned)
    goal = np.array(scenario.waypoints_ned[-1])
    leg = goal - start
    leg_yaw = math.atan2(leg[1], leg[0])
    views: list[View] = []
    while len(views) < count:
        s = rng.uniform(0.0, 0.8)
        lateral = rng.normal(0.0, 25.0)
        pos = start + s * leg + lateral * np.array([-math.sin(leg_yaw), math.cos(leg_yaw), 0.0])
        if world.horizontal_clearance_m(pos[0], pos[1])[0] < 15.0:
            continue
        yaw = leg_yaw + rng.normal(0.0, math.radians(15))
        roll = rng.normal(0.0, math.radians(10))
        depth = camera.render(world, pos, roll, 0.0, yaw, scenario.vehicle.airspeed_mps, rng=rng)
        goal_xy = ned_to_unrolled_xy(goal[:2] - pos[:2], yaw)
        views.append(View(tuple(pos), yaw, (float(goal_xy[0]), float(goal_xy[1])), depth))
    return views, world


def plan_cycle(planner: Planner, depth: DepthMap, goal_xy: tuple[float, float]) -> PlanResult:
    """One full cycle: perception, occupancy, risk, Dijkstra, smoothing."""
    return planner.plan(detect_obstacles(depth), goal_xy)


def _collision_free(
    res: PlanResult, view: View, world: World, radius_m: float, fov: tuple[float, float] | None
) -> bool:
    """The smoothed path inside the map (or, with ``fov`` = (half azimuth rad, range m), only
    the part the camera could see) enters no true obstacle footprint."""
    path = res.smoothed_xy
    pts = []
    for a, b in itertools.pairwise(path):
        t = np.linspace(0.0, 1.0, max(2, int(np.hypot(*(b - a)) / 0.5)))[:, None]
        seg = a + t * (b - a)
        r = np.hypot(seg[:, 0], seg[:, 1])
        keep = r < radius_m
        if fov is not None:
            keep &= (np.abs(np.arctan2(seg[:, 1], seg[:, 0])) <= fov[0]) & (r <= fov[1])
        pts.append(seg[keep])
    xy = np.concatenate(pts)
    if xy.shape[0] == 0:
        return True
    ne = unrolled_xy_to_ned(xy, view.yaw_rad) + np.array(view.pos_ned[:2])
    clear = world.horizontal_clearances_m(ne)
    return bool(np.all(clear > 0.0))


def run(views: int = 200, repeats: int = 5, seed: int = 0) -> dict[str, dict[str, float]]:
    """Measure every map on the same views; returns the JSON-able figures."""
    recorded, world = make_views(views, seed)
    finest = PolarMapConfig().levels[0]
    radius = PolarMapConfig().radius_m
    geometries: dict[str, MapGeometry] = {
        "multires": PolarGeometry(),
        "uniform_polar": PolarGeometry(
            PolarMapConfig.uniform(finest.sector_rad, finest.ring_m, radius)
        ),
        "uniform_grid": GridGeometry(cell_m=8.0, radius_m=radius),
    }
    planners = {name: Planner(geo) for name, geo in geometries.items()}
    times: dict[str, list[float]] = {name: [] for name in planners}
    results: dict[str, list[PlanResult]] = {name: [] for name in planners}
    for view in recorded:  # warm-up and results, untimed
        for name, planner in planners.items():
            results[name].append(plan_cycle(planner, view.depth, view.goal_xy))
    for _ in range(repeats):
        for view in recorded:
            for name, planner in planners.items():
                t0 = time.perf_counter()
                plan_cycle(planner, view.depth, view.goal_xy)
                times[name].append(time.perf_counter() - t0)
    from virtual_obstacles.scenario import load_scenario

    cam = load_scenario("paper-sim").camera
    fov = (cam.fov_rad[0] / 2, cam.max_range_m)
    success = {
        name: [
            r.status == "ok"
            and _collision_free(r, v, world, planners[name].geometry.radius_m, None)
            for r, v in zip(results[name], recorded, strict=True)
        ]
        for name in planners
    }
    success_fov = {
        name: [
            r.status == "ok" and _collision_free(r, v, world, planners[name].geometry.radius_m, fov)
            for r, v in zip(results[name], recorded, strict=True)
        ]
        for name in planners
    }
    out: dict[str, dict[str, float]] = {}
    for name, planner in planners.items():
        ms = np.array(times[name]) * 1e3
        ratios = [
            r.length_m / g.length_m
            for r, g, ok, okg in zip(
                results[name],
                results["uniform_grid"],
                success[name],
                success["uniform_grid"],
                strict=True,
            )
            if ok and okg and g.length_m > 0
        ]
        out[name] = {
            "cells": planner.geometry.n_cells,
            "edges": planner.geometry.n_edges,
            "median_ms": round(float(np.median(ms)), 4),
            "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "success_rate": round(float(np.mean(success[name])), 4),
            "success_rate_in_view": round(float(np.mean(success_fov[name])), 4),
            "mean_path_cost_ratio": round(float(np.mean(ratios)), 4) if ratios else math.nan,
        }
    base = out["uniform_polar"]["median_ms"]
    out["multires"]["speedup_vs_uniform_polar"] = round(base / out["multires"]["median_ms"], 2)
    return out


def run_cli(views: int, repeats: int, seed: int, as_json: bool) -> int:
    figures = run(views=views, repeats=repeats, seed=seed)
    if as_json:
        print(json.dumps(figures))
        return 0
    print(f"full planning cycle, {views} paper-sim views x {repeats} passes, one core")
    print(
        f"{'map':<14}{'cells':>7}{'edges':>8}{'median ms':>11}{'p99 ms':>9}"
        f"{'success':>9}{'in view':>9}{'len/grid':>10}"
    )
    for name, f in figures.items():
        print(
            f"{name:<14}{f['cells']:>7.0f}{f['edges']:>8.0f}{f['median_ms']:>11.3f}"
            f"{f['p99_ms']:>9.3f}{f['success_rate']:>9.3f}{f['success_rate_in_view']:>9.3f}"
            f"{f['mean_path_cost_ratio']:>10.3f}"
        )
    print(
        f"multires is {figures['multires']['speedup_vs_uniform_polar']:.1f}x faster than"
        " uniform_polar"
    )
    return 0
