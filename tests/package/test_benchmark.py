"""``python benchmarks/service.py``, as the README writes it, with a Python other than the
venv's: it re-runs itself with the checkout's venv, or says how to get one."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    from gcs_guidance.shell.bench import Recording

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "service.py"


def _bare_python() -> str:
    """The interpreter this venv was made from, if it does not have the package itself."""
    base: str | None = getattr(sys, "_base_executable", None)
    if not base or sys.prefix == sys.base_prefix:
        pytest.skip("not running in a virtual environment")
    probe = subprocess.run(
        [base, "-c", "import gcs_guidance"], capture_output=True, timeout=60, cwd="/"
    )
    if probe.returncode == 0:
        pytest.skip(f"{base} has gcs_guidance installed itself")
    return base


def test_runs_with_another_python_through_the_checkouts_venv() -> None:
    if Path(sys.prefix).resolve() != (REPO / ".venv").resolve():
        pytest.skip("the tests do not run in the checkout's .venv")
    proc = subprocess.run(
        [_bare_python(), str(SCRIPT), "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: service.py")
    assert "--seconds" in proc.stdout


def test_without_a_venv_it_says_what_to_do(tmp_path: Path) -> None:
    copy = tmp_path / "benchmarks" / "service.py"
    copy.parent.mkdir()
    shutil.copy(SCRIPT, copy)
    proc = subprocess.run(
        [_bare_python(), str(copy), "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 1
    assert "gcs-guidance is not installed" in proc.stderr and "pip install ." in proc.stderr
    assert "Traceback" not in proc.stderr


def _fixture_recording(frames: int = 40) -> Recording:
    """The first frames of the golden fixture's forest flight as a bench recording."""
    from gcs_guidance.core.depth_map import DepthMap
    from gcs_guidance.core.engine import EngineConfig, Telemetry
    from gcs_guidance.core.tracking import FieldOfView
    from gcs_guidance.shell.bench import RecordedFrame, Recording
    from tests.core.closed_loop import load_frames
    from virtual_obstacles.families import generate

    f = load_frames()["forest-roll"]
    scenario = generate("forest", 0)
    out = []
    for k in range(frames):
        t = f["tel"][k]
        north, east, down = map(float, t[1:4])
        roll, pitch, yaw, course, airspeed = map(float, t[4:9])
        tel = Telemetry(
            float(t[0]), (north, east, down), roll, pitch, yaw, course, airspeed, "AUTO", 1
        )
        depth = DepthMap(f["ttc"][k], *(float(v) for v in f["depth"][k]))
        g = f["goal"][k]
        goal = (float(g[0]), float(g[1])) if np.all(np.isfinite(g)) else None
        out.append(RecordedFrame(tel, depth, goal, float(f["turn_radius"][k]), (), 0))
    fov = FieldOfView(float(f["fov"][0]), float(f["fov"][1]))
    return Recording(
        "forest-s0-roll", tuple(out), fov, EngineConfig(), scenario.world, scenario.camera
    )


def test_bench_json_keys_per_map_and_stage() -> None:
    import json

    from gcs_guidance.shell.bench import MAPS, STAGES, print_table, run

    figures = run(recordings=[_fixture_recording()], repeats=2, curve=(10, 50))
    json.dumps(figures)  # JSON-able
    for name in MAPS:
        f = figures[name]
        for key in (
            "cells",
            "edges",
            "median_ms",
            "p99_ms",
            "cycle_median_ms",
            "cycle_p99_ms",
            "planner_median_ms",
            "planner_p99_ms",
            "success_rate",
            "success_rate_in_view",
            "mean_path_cost_ratio",
        ):
            assert key in f, (name, key)
        assert set(f["stages"]) == set(STAGES)
        for stage in STAGES:
            assert set(f["stages"][stage]) == {"median_ms", "p99_ms"}
        assert f["cycle_median_ms"] >= f["planner_median_ms"] > 0
        assert f["frames"] > 0
        for key in ("cycle_best_of_repeats", "planner_best_of_repeats"):
            assert f[key]["median_ms"] <= f[key.split("_")[0] + "_median_ms"]
    assert figures["multires"]["planner_speedup_vs_uniform_polar"] > 0
    assert figures["multires"]["engine_median_ms"] > 0
    assert [row["obstacles"] for row in figures["tracked_obstacles"]] == [10, 50]
    lines: list[str] = []
    print_table(figures, lines.append)
    assert any("cost against tracked obstacles" in line for line in lines)
