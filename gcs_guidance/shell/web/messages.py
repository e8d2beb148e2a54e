"""The live page's own messages (JSON, degrees at this edge), beside the MQTT payloads that
``GuidanceService`` builds (``state``, ``plan``, ``obstacles``, ``events``). The schema of
all of them is in docs/live-view.md.

Pure functions of the service's values: no I/O here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs_guidance.core.engine import FrameResult, Waypoint
from gcs_guidance.core.planner import Footprint
from gcs_guidance.core.uncertainty import ellipse_axes

#: Obstacle points per tracked obstacle in a ``polar`` message (the page draws dots).
MAX_POINTS_PER_OBSTACLE = 24
#: Flown-track points in a ``track`` message (the newest ones, evenly thinned).
MAX_TRACK_POINTS = 2000
#: The uncertainty ellipses are drawn at this many standard deviations (as the planner's
#: ``k_sigma`` and run.png's polar panels).
ELLIPSE_K_SIGMA = 2.0


def _r(value: float, digits: int = 2) -> float | None:
    v = float(value)
    return round(v, digits) if math.isfinite(v) else None


def _xy_list(points: Any, digits: int = 2) -> list[list[float | None]]:
    arr = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return [[_r(x, digits), _r(y, digits)] for x, y in arr.tolist()]


def geometry_message(geometry: Any) -> dict[str, Any]:
    """``geometry``: the body-frame polar map's cells, once per connection. Cell ``i`` of
    ``cells`` is cell ``i`` of ``polar.occupied``: ``[level, r0_m, r1_m, b0_deg, b1_deg]``
    (bearing 0 = straight ahead, positive to the right wing)."""
    levels = []
    cfg = getattr(geometry, "config", None)
    r0 = 0.0
    for lvl in getattr(cfg, "levels", ()):
        levels.append(
            {
                "sector_deg": round(math.degrees(lvl.sector_rad), 4),
                "ring_m": lvl.ring_m,
                "rings": lvl.rings,
                "r0_m": r0,
            }
        )
        r0 += lvl.ring_m * lvl.rings
    cells = []
    if hasattr(geometry, "cell_r0"):
        for lv, ra, rb, ba, bb in zip(
            geometry.cell_level.tolist(),
            geometry.cell_r0.tolist(),
            geometry.cell_r1.tolist(),
            np.degrees(geometry.cell_b0).tolist(),
            np.degrees(geometry.cell_b1).tolist(),
            strict=True,
        ):
            cells.append([int(lv), round(ra, 3), round(rb, 3), round(ba, 4), round(bb, 4)])
    return {
        "kind": getattr(geometry, "kind", "?"),
        "radius_m": float(geometry.radius_m),
        "levels": levels,
        "cells": cells,
    }


def mission_message(mission: Sequence[Waypoint], target_seq: int | None) -> dict[str, Any]:
    """``mission``: the downloaded mission's waypoints (NED from the scenario origin, m)."""
    return {
        "waypoints": [{"seq": int(w.seq), "ned_m": [_r(v) for v in w.pos_ned]} for w in mission],
        "target_seq": target_seq,
    }


def track_message(trajectory: Sequence[tuple[float, float, float, float]]) -> dict[str, Any]:
    """``track``: the flown track so far, ``[t_s, north_m, east_m, down_m]`` rows (at most
    ``MAX_TRACK_POINTS``, thinned evenly), sent to a page when it connects."""
    rows = list(trajectory)
    if len(rows) > MAX_TRACK_POINTS:
        idx = np.linspace(0, len(rows) - 1, MAX_TRACK_POINTS).round().astype(int)
        rows = [rows[i] for i in idx]
    return {"track_ned_m": [[_r(v) for v in row] for row in rows]}


def _obstacle(ob: Footprint) -> dict[str, Any]:
    pts = np.asarray(ob.points_xy, dtype=np.float64).reshape(-1, 2)
    centroid = getattr(ob, "centroid_xy", None)
    c = np.asarray(centroid if centroid is not None else pts.mean(axis=0), dtype=np.float64)
    major, minor, angle = ellipse_axes(ob.cov_xy, ELLIPSE_K_SIGMA)
    if len(pts) > MAX_POINTS_PER_OBSTACLE:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_POINTS_PER_OBSTACLE).round().astype(int)]
    return {
        "id": getattr(ob, "id", None),
        "centroid_xy_m": _xy_list(c)[0],
        "ellipse": {
            "k_sigma": ELLIPSE_K_SIGMA,
            "major_m": _r(major),
            "minor_m": _r(minor),
            "angle_deg": _r(math.degrees(angle)),
        },
        "points_xy_m": _xy_list(pts, 1),
    }


def polar_message(
    result: FrameResult,
    obstacles: Sequence[Footprint],
    avoidance: str,
    engine_ms: float | None,
) -> dict[str, Any]:
    """``polar``: one camera frame in the planning frame of ``result.pose`` (x ahead along
    its yaw, the course by default; y right, m): the occupied cells, the tracked obstacles
    with their ellipses, Dijkstra's path (``raw_path_xy_m``) and Algorithm 2's
    (``smoothed_path_xy_m``), the goal."""
    pose = result.pose
    plan = result.plan
    out: dict[str, Any] = {
        "time_boot_s": _r(pose.time_s, 3),
        "pose": {
            "north_m": _r(pose.north_m),
            "east_m": _r(pose.east_m),
            "yaw_deg": _r(math.degrees(pose.yaw_rad)),
        },
        "avoidance": avoidance,
        "leg_clear": bool(result.leg_clear),
        "engine_ms": _r(engine_ms, 3) if engine_ms is not None else None,
        "obstacles": [_obstacle(ob) for ob in obstacles],
        "status": None,
        "occupied": [],
        "raw_path_xy_m": [],
        "smoothed_path_xy_m": [],
        "goal_xy_m": None,
    }
    if plan is not None:
        out.update(
            {
                "status": plan.status,
                "occupied": np.flatnonzero(plan.occupied).tolist(),
                "raw_path_xy_m": _xy_list(plan.path_xy) if plan.status == "ok" else [],
                "smoothed_path_xy_m": _xy_list(plan.smoothed_xy) if plan.status == "ok" else [],
                "goal_xy_m": _xy_list(plan.goal_xy)[0],
            }
        )
    return out
