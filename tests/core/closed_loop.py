"""Recorded closed-loop frames and the core's outputs on them (the golden fixture).

``data/closed_loop_frames.npz`` holds camera frames of two lockstep flights (``forest`` seed 0
in roll mode, ``poles`` seed 0 in waypoint mode; ``gcs_guidance.shell.bench.record_flight``),
each with the telemetry it was taken at and the goal and turn radius the engine planned with.
``data/closed_loop_golden.npz`` holds what the core made of them at the commit that wrote it:
detections, the obstacle memory, the plan (occupancy, risk, Dijkstra's path, the smoothed
path), the rejoin occupancy and segment tests. Performance work must leave every one of
them unchanged, bitwise (``test_closed_loop_replay``).

Rewrite them (only when results are meant to change, e.g. new cost terms) with
``python -m tests.core.closed_loop --frames`` (flies and records; slow) or
``python -m tests.core.closed_loop --golden`` (recomputes the outputs).
"""

from __future__ import annotations

import hashlib
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gcs_guidance.core.depth_map import DepthMap
from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.core.perception import detect_obstacles
from gcs_guidance.core.planner import Planner
from gcs_guidance.core.polar_map import PolarGeometry
from gcs_guidance.core.tracking import FieldOfView, ObstacleMemory, Pose2D, update_memory

DATA = Path(__file__).parent / "data"
FRAMES = DATA / "closed_loop_frames.npz"
GOLDEN = DATA / "closed_loop_golden.npz"
#: (family, command, frames kept from the start of the flight)
FLIGHTS = (("forest", "roll", 320), ("poles", "waypoint", 240))
_TEL = ("time_s", "n", "e", "d", "roll", "pitch", "yaw", "course", "airspeed")
_DEPTH = ("focal_px", "roll_rad", "pitch_rad", "yaw_rad", "airspeed_mps", "time_s")


def write_frames(path: Path = FRAMES) -> None:
    from gcs_guidance.shell.bench import record_flight

    arrays: dict[str, Any] = {}
    for family, command, keep in FLIGHTS:
        rec = record_flight(family, 0, command)
        frames = rec.frames[:keep]
        key = f"{family}-{command}"
        t = [f.telemetry for f in frames]
        arrays[f"{key}/tel"] = np.array(
            [
                [x.time_s, *x.pos_ned, x.roll_rad, x.pitch_rad, x.yaw_rad, x.course_rad]
                + [x.airspeed_mps]
                for x in t
            ]
        )
        arrays[f"{key}/ttc"] = np.stack([f.depth.ttc_s for f in frames])
        arrays[f"{key}/depth"] = np.array([[getattr(f.depth, k) for k in _DEPTH] for f in frames])
        arrays[f"{key}/goal"] = np.array(
            [f.goal_xy if f.goal_xy is not None else (math.nan, math.nan) for f in frames]
        )
        arrays[f"{key}/turn_radius"] = np.array([f.turn_radius_m for f in frames])
        assert rec.fov is not None
        arrays[f"{key}/fov"] = np.array([rec.fov.half_azimuth_rad, rec.fov.max_range_m])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load_frames(path: Path = FRAMES) -> dict[str, dict[str, np.ndarray]]:
    with np.load(path) as z:
        out: dict[str, dict[str, np.ndarray]] = {}
        for name in z.files:
            flight, field = name.split("/")
            out.setdefault(flight, {})[field] = z[name]
    return out


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _digest_rounded(*arrays: np.ndarray) -> str:
    """``_digest`` of the arrays rounded to float32. Detections and memory come from sums and
    means that numpy vectorises by the CPU's SIMD width (X86_V3 here, X86_V4 elsewhere), so
    their last bits differ between machines; the plans built on them do not."""
    return _digest(*(np.asarray(a, dtype=np.float64).astype(np.float32) for a in arrays))


def _fan() -> np.ndarray:
    b = np.linspace(-math.pi, math.pi, 24, endpoint=False)
    r = np.tile([45.0, 150.0, 310.0], 8)
    return np.column_stack([r * np.cos(b), r * np.sin(b)])


def compute(frames: dict[str, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Every output the golden fixture holds, one row per frame (digests for big arrays)."""
    cfg = EngineConfig()
    geometry = PolarGeometry(cfg.map)
    planner = Planner(geometry, cfg.planner)
    fan = _fan()
    out: dict[str, np.ndarray] = {}
    for flight, f in frames.items():
        fov = FieldOfView(float(f["fov"][0]), float(f["fov"][1]))
        memory = ObstacleMemory()
        rows: dict[str, list[Any]] = {
            k: []
            for k in (
                "detections",
                "memory",
                "plan",
                "occupied",
                "risk",
                "cost_heading",
                "rejoin_occupied",
                "segments",
            )
        }
        for k in range(f["tel"].shape[0]):
            tel = f["tel"][k]
            d = f["depth"][k]
            depth = DepthMap(f["ttc"][k], *(float(v) for v in d))
            pose = Pose2D(float(tel[1]), float(tel[2]), float(tel[6]), float(tel[0]))
            dets = detect_obstacles(depth, config=cfg.perception)
            rows["detections"].append(
                _digest_rounded(
                    np.array([len(dets)]),
                    *(
                        np.concatenate(
                            [
                                dt.points_xy.ravel(),
                                dt.centroid_xy,
                                dt.cov_xy.ravel(),
                                [dt.range_m, dt.bearing_rad, dt.pixels],
                                dt.range_extent_m,
                                dt.bearing_extent_rad,
                            ]
                        )
                        for dt in dets
                    ),
                )
            )
            memory = update_memory(memory, pose, dets, cfg.memory, fov)
            obs = memory.obstacles
            rows["memory"].append(
                _digest_rounded(
                    np.array([memory.next_id, len(obs)]),
                    *(
                        np.concatenate(
                            [
                                ob.points_xy.ravel(),
                                ob.centroid_xy,
                                ob.cov_xy.ravel(),
                                [ob.id, ob.first_seen_s, ob.last_seen_s, ob.hits, ob.misses],
                            ]
                        )
                        for ob in obs
                    ),
                )
            )
            goal = f["goal"][k]
            if not np.all(np.isfinite(goal)):
                for key in ("plan", "occupied", "risk", "rejoin_occupied", "segments"):
                    rows[key].append("")
                rows["cost_heading"].append((math.nan, math.nan))
                continue
            res = planner.plan(obs, goal, turn_radius_m=float(f["turn_radius"][k]))
            rows["plan"].append(
                _digest(
                    np.array([("ok", "no_path", "at_goal").index(res.status)]),
                    res.path_xy,
                    res.smoothed_xy,
                    res.cells,
                    res.goal_xy,
                    np.array([res.goal_in_map]),
                )
            )
            rows["occupied"].append(_digest(res.occupied))
            rows["risk"].append(_digest(res.risk))
            rows["cost_heading"].append((res.cost, res.heading_rad))
            rejoin = planner.occupancy(obs, 10.0)
            rows["rejoin_occupied"].append(_digest(rejoin))
            a = np.concatenate([np.zeros((fan.shape[0], 2)), res.smoothed_xy[:-1], fan[:-1]])
            b = np.concatenate([fan, res.smoothed_xy[1:], fan[1:]])
            clear = geometry.segments_clear(a, b, res.occupied)
            cells = geometry.segments_cells(a, b)
            rows["segments"].append(
                _digest(clear, cells.indptr, cells.indices, cells.data.astype(np.float64))
            )
        for key, vals in rows.items():
            out[f"{flight}/{key}"] = np.array(vals)
    return out


if __name__ == "__main__":
    if "--frames" in sys.argv:
        write_frames()
    if "--golden" in sys.argv or "--frames" in sys.argv:
        DATA.mkdir(parents=True, exist_ok=True)
        # numpy's stub has allow_pickle: bool beside **kwds, which mypy matches a dict against.
        np.savez_compressed(GOLDEN, **compute(load_frames()))  # type: ignore[arg-type]
    print(f"{FRAMES}: {FRAMES.stat().st_size} bytes; {GOLDEN}: {GOLDEN.stat().st_size} bytes")
