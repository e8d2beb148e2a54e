"""gcs-obstacles: check/list/render/plot/bench through main(argv), plus one real subprocess."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from virtual_obstacles.cli import main
from virtual_obstacles.scenario import list_scenarios

BAD = """
name = "bad"
[origin]
lat_deg = 40.0
lon_deg = -111.0
alt_m = 0.0
[vehicle]
airspeed_mps = 13.0
start_ned = [0.0, 0.0, -40.0]
heading_deg = 0.0
[[waypoints]]
ned = [100.0, 0.0, -40.0]
[[obstacles]]
kind = "box"
center_ne = [50.0, 0.0]
size_m = [10.0, -2.0]
height_m = 100.0
"""


def test_check_shipped(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == len(list_scenarios())
    assert all(": ok:" in line for line in out)


def test_check_bad_file_exits_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    assert main(["check", "paper-sim", str(bad)]) == 2
    captured = capsys.readouterr()
    assert "paper-sim.toml: ok" in captured.out
    assert captured.err.strip() == (
        f"{bad}: obstacles[0].size_m: must be positive, got -2.0 at index 1"
    )


def test_check_unknown_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "nope"]) == 2
    assert "nope: no such shipped scenario" in capsys.readouterr().err


def test_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in list_scenarios():
        assert name in out


def test_render_json(capsys: pytest.CaptureFixture[str]) -> None:
    # Level, heading north at 40 m from (100, 0): single-on-path's tower (r = 15 m, axis at
    # north 300) is 200 m ahead. With 20 x 20 pixels and 3 x 3 sub-rays per pixel (the
    # default supersampling) the rays nearest the axis sit a third of a pixel inside the
    # central pixels' corners: tan(eta) = tan(theta) = k = (0.5 - 1/3) / f; horizontally
    # they meet the circle where
    # x^2 (1 + k^2) - 400 x + (200^2 - 15^2) = 0, at range x sqrt(1 + 2 k^2).
    argv = ["render", "--scenario", "single-on-path", "--at", "100,0,-40",
            "--attitude", "0,0,0", "--airspeed", "10", "--json", "--no-noise"]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"ttc_s", "pixels", "focal_px"}
    assert doc["pixels"] == [20, 20]
    assert doc["focal_px"] == pytest.approx(10.0 / math.tan(math.radians(30.0)))
    values = [v for row in doc["ttc_s"] for v in row if v is not None]
    assert any(v is None for row in doc["ttc_s"] for v in row)
    k = (0.5 - 1.0 / 3.0) / doc["focal_px"]
    a = 1.0 + k * k
    x = (400.0 - math.sqrt(400.0**2 - 4.0 * a * (200.0**2 - 15.0**2))) / (2.0 * a)
    assert min(values) == pytest.approx(x * math.sqrt(1.0 + 2.0 * k * k) / 10.0)


def test_render_png_and_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "depth.png"
    assert main(["render", "--scenario", "paper-sim", "--png", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["render", "--scenario", "flight-test", "--attitude", "10,0,90"]) == 0
    rows = capsys.readouterr().out.splitlines()
    assert len(rows) == 20


def test_render_accepts_negative_vectors(capsys: pytest.CaptureFixture[str]) -> None:
    # flight-test: from (-100, 40) heading east, box C's west face (east = 70) is 30 m ahead
    # and A, B are behind; the rays nearest the axis add a factor sqrt(1 + 2 (0.5 / f)^2).
    argv = ["render", "--scenario", "flight-test", "--at", "-100,40,-25",
            "--attitude", "-0,-0,90", "--json", "--no-noise", "--airspeed", "10"]  # fmt: skip
    assert main(argv) == 0
    ttc = json.loads(capsys.readouterr().out)["ttc_s"]
    values = [v for row in ttc for v in row if v is not None]
    assert min(values) == pytest.approx(3.0, rel=1e-3)


def test_render_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["render", "--scenario", "paper-sim", "--at", "1,2"])
    assert info.value.code == 2
    assert main(["render", "--scenario", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_plot(tmp_path: Path) -> None:
    png = tmp_path / "top.png"
    assert main(["plot", "--scenario", "wall-with-gap", "--png", str(png)]) == 0
    assert png.stat().st_size > 1000


def test_bench_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--repeat", "3"]) == 0
    out = capsys.readouterr().out
    assert "20x20" in out and "160x120" in out and "median" in out and "p99" in out


def test_real_process_exit_status(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    proc = subprocess.run(
        [sys.executable, "-m", "virtual_obstacles.cli", "check", str(bad)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "obstacles[0].size_m" in proc.stderr
    assert proc.stderr.count("\n") == 1
