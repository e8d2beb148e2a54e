"""Another commit's planning core against the work tree's, side by side in one process.

    python benchmarks/compare_core.py [--ref main] [--families forest,poles] [--json]

Exports ``gcs_guidance`` of ``--ref`` (``git archive``) under the name ``gcs_ref``, records the
closed-loop flights ``gcs-guidance bench`` replays (with the work tree's code), then runs
every frame through both cores, alternating which goes first: perception, tracking, the
multires planner, their sum (the cycle) and the whole engine step, each with its own state.
Prints medians and p99s (ms) and the ratios ref / now. On a shared machine only the ratios
mean much.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _export(ref: str, into: Path) -> None:
    """``gcs_guidance`` at ``ref`` as the package ``gcs_ref`` in ``into``."""
    blob = subprocess.run(
        ["git", "-C", str(REPO), "archive", ref, "gcs_guidance"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    (into / "gcs_guidance").rename(into / "gcs_ref")
    for path in (into / "gcs_ref").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        path.write_text(re.sub(r"\bgcs_guidance\b", "gcs_ref", text), encoding="utf-8")


def compare(ref: str, families: list[str]) -> dict[str, dict[str, float]]:
    from gcs_guidance.core import engine as new_engine
    from gcs_guidance.core import perception as new_perception
    from gcs_guidance.core import planner as new_planner
    from gcs_guidance.core import polar_map as new_map
    from gcs_guidance.core import tracking as new_tracking
    from gcs_guidance.shell.bench import record_flight

    commands = ("roll", "waypoint")
    recordings = [record_flight(f, 0, commands[i % 2]) for i, f in enumerate(families)]
    with tempfile.TemporaryDirectory() as tmp:
        _export(ref, Path(tmp))
        sys.path.insert(0, tmp)
        try:
            ref_mods = [
                importlib.import_module(f"gcs_ref.core.{m}")
                for m in ("engine", "perception", "tracking", "planner", "polar_map", "depth_map")
            ]
        finally:
            sys.path.remove(tmp)
    r_eng, r_per, r_trk, r_pl, r_map, r_depth = ref_mods
    mods: dict[str, Any] = {
        "ref": (r_eng, r_per, r_trk, r_pl.Planner(r_map.PolarGeometry())),
        "now": (
            new_engine,
            new_perception,
            new_tracking,
            new_planner.Planner(new_map.PolarGeometry()),
        ),
    }
    for _, _, _, planner in mods.values():
        planner.geometry._pair_table()
    keys = ("perception", "tracking", "planner", "cycle", "engine")
    times: dict[str, dict[str, list[float]]] = {s: {k: [] for k in keys} for s in mods}
    for rec in recordings:
        assert rec.fov is not None
        fov = {
            "ref": r_trk.FieldOfView(rec.fov.half_azimuth_rad, rec.fov.max_range_m),
            "now": rec.fov,
        }
        engines = {
            "ref": r_eng.AvoidanceEngine(
                (), r_eng.EngineConfig(command=rec.engine.command), fov["ref"]
            ),
            "now": new_engine.AvoidanceEngine((), rec.engine, rec.fov),
        }
        for e in engines.values():
            e.geometry._pair_table()
        memory = {"ref": r_trk.ObstacleMemory(), "now": new_tracking.ObstacleMemory()}
        mission = None
        for k, fr in enumerate(rec.frames):
            t = fr.telemetry
            if fr.mission is not mission:
                engines["now"].set_mission(fr.mission, fr.mission_items)
                wps = [r_eng.Waypoint(w.seq, w.pos_ned) for w in fr.mission]
                engines["ref"].set_mission(wps, fr.mission_items)
                mission = fr.mission
            d = fr.depth
            inputs = {
                "ref": (
                    r_eng.Telemetry(
                        t.time_s,
                        t.pos_ned,
                        t.roll_rad,
                        t.pitch_rad,
                        t.yaw_rad,
                        t.course_rad,
                        t.airspeed_mps,
                        t.mode,
                        t.mission_seq,
                    ),
                    r_depth.DepthMap(
                        d.ttc_s,
                        d.focal_px,
                        d.roll_rad,
                        d.pitch_rad,
                        d.yaw_rad,
                        d.airspeed_mps,
                        d.time_s,
                    ),
                ),
                "now": (t, d),
            }
            for side in ("ref", "now") if k % 2 else ("now", "ref"):
                _, per, trk, planner = mods[side]
                tel, depth = inputs[side]
                s = times[side]
                t0 = time.perf_counter()
                dets = per.detect_obstacles(depth)
                t1 = time.perf_counter()
                pose = trk.Pose2D(tel.pos_ned[0], tel.pos_ned[1], tel.yaw_rad, tel.time_s)
                memory[side] = trk.update_memory(memory[side], pose, dets, None, fov[side])
                t2 = time.perf_counter()
                s["perception"].append(t1 - t0)
                s["tracking"].append(t2 - t1)
                if fr.goal_xy is not None:
                    t3 = time.perf_counter()
                    planner.plan(memory[side].obstacles, fr.goal_xy, fr.turn_radius_m)
                    t4 = time.perf_counter()
                    s["planner"].append(t4 - t3)
                    s["cycle"].append(t4 - t3 + t2 - t0)
                t5 = time.perf_counter()
                engines[side].on_frame(tel, depth)
                s["engine"].append(time.perf_counter() - t5)
    out: dict[str, dict[str, float]] = {}
    for key in keys:
        r, n = np.array(times["ref"][key]) * 1e3, np.array(times["now"][key]) * 1e3
        row = {
            "ref_median_ms": float(np.median(r)),
            "now_median_ms": float(np.median(n)),
            "ref_p99_ms": float(np.percentile(r, 99)),
            "now_p99_ms": float(np.percentile(n, 99)),
        }
        row["median_ratio"] = row["ref_median_ms"] / row["now_median_ms"]
        row["p99_ratio"] = row["ref_p99_ms"] / row["now_p99_ms"]
        out[key] = {k: round(v, 3) for k, v in row.items()}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default="main", help="commit to compare with (default main)")
    ap.add_argument(
        "--families", default="forest,poles", help="families flown (default forest,poles)"
    )
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    figures = compare(args.ref, [f for f in args.families.split(",") if f])
    if args.json:
        print(json.dumps(figures))
        return 0
    print(f"{args.ref} against the work tree, multires map, ms")
    print(
        f"{'':12}{'ref med':>9}{'now med':>9}{'ratio':>7}{'ref p99':>9}{'now p99':>9}{'ratio':>7}"
    )
    for key, f in figures.items():
        print(
            f"{key:12}{f['ref_median_ms']:9.3f}{f['now_median_ms']:9.3f}{f['median_ratio']:7.2f}"
            f"{f['ref_p99_ms']:9.3f}{f['now_p99_ms']:9.3f}{f['p99_ratio']:7.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
