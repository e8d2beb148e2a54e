"""Scenario files: shipped scenarios validate, every invalid case names file, key and reason."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from virtual_obstacles.errors import ObstaclesError, ScenarioError
from virtual_obstacles.scenario import (
    CameraConfig,
    Scenario,
    list_scenarios,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
)
from virtual_obstacles.solids import Box, Cylinder

SHIPPED = ["empty", "flight-test", "paper-sim", "single-on-path", "wall-with-gap"]

PAPER_CENTRES = [
    (185, 120), (160, 165), (135, 205), (110, 250), (335, 175), (310, 220), (285, 265),
    (260, 305), (465, 280), (440, 320), (415, 365), (390, 410), (580, 375), (555, 420),
    (530, 460), (505, 505),
]  # fmt: skip

VALID = """
name = "t"
description = "test"
[origin]
lat_deg = 40.0
lon_deg = -111.0
alt_m = 1400.0
[vehicle]
airspeed_mps = 13.0
start_ned = [0.0, 0.0, -40.0]
heading_deg = 90.0
[[waypoints]]
ned = [0.0, 500.0, -40.0]
[[obstacles]]
id = "A"
kind = "box"
center_ne = [100.0, 250.0]
size_m = [20.0, 10.0]
yaw_deg = 30.0
height_m = 100.0
[[obstacles]]
kind = "cylinder"
center_ne = [-100.0, 250.0]
radius_m = 5.0
height_m = 50.0
"""


def test_list_has_the_shipped_scenarios() -> None:
    assert list_scenarios() == SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_validates(name: str) -> None:
    scenario = load_scenario(name)
    assert isinstance(scenario, Scenario)
    assert scenario.name == name
    assert scenario.source == f"{name}.toml"
    assert scenario.waypoints_ned
    assert scenario.world.contains(scenario.vehicle.start_ned) is None
    assert len(scenario.world) == len(scenario.obstacles)


def test_valid_text_parses_to_radians_and_defaults() -> None:
    s = parse_scenario(VALID, "t.toml")
    assert s.vehicle.heading_rad == pytest.approx(math.pi / 2)
    assert s.vehicle.start_ned == (0.0, 0.0, -40.0)
    assert s.waypoints_ned == ((0.0, 500.0, -40.0),)
    box, cyl = s.obstacles
    assert isinstance(box, Box) and box.yaw_rad == pytest.approx(math.radians(30.0))
    assert isinstance(cyl, Cylinder) and cyl.id == "obs-1"  # default id: obs-<index>
    assert s.camera == CameraConfig()
    assert s.camera.noise is True and s.camera.pixels == (20, 20)
    assert s.wind_ned_mps == (0.0, 0.0)
    assert s.origin.alt_m == 1400.0


def test_paper_sim_matches_the_issue() -> None:
    s = load_scenario("paper-sim")
    assert len(s.obstacles) == 16
    assert [o.center_ne for o in s.obstacles] == [(float(n), float(e)) for n, e in PAPER_CENTRES]
    for o in s.obstacles:
        assert isinstance(o, Box)
        assert (o.size_m, o.height_m, o.yaw_rad) == ((16.0, 10.0), 100.0, 0.0)
    assert s.vehicle.start_ned == (0.0, 100.0, -40.0)
    assert s.waypoints_ned == ((700.0, 500.0, -40.0),)
    assert s.vehicle.airspeed_mps == 13.0
    assert s.vehicle.heading_rad == pytest.approx(math.atan2(400.0, 700.0))
    assert s.camera.pixels == (20, 20)
    # Two boxes sit on the straight line S-E.
    start, end = np.array(s.vehicle.start_ned), np.array(s.waypoints_ned[0])
    line = start + np.linspace(0, 1, 4001)[:, None] * (end - start)
    hit = {s.obstacles[i].id for i in s.world.contains_index(line) if i >= 0}
    assert len(hit) == 2


def test_flight_test_matches_the_issue() -> None:
    s = load_scenario("flight-test")
    assert [o.center_ne for o in s.obstacles] == [(-80.0, 10.0), (-150.0, 10.0), (-100.0, 80.0)]
    assert all(isinstance(o, Box) and o.size_m == (20.0, 20.0) for o in s.obstacles)
    assert s.vehicle.start_ned == (-100.0, -300.0, -25.0)
    assert s.vehicle.heading_rad == pytest.approx(math.pi / 2)
    assert s.waypoints_ned == ((-100.0, 300.0, -25.0),)
    assert (s.origin.lat_deg, s.origin.lon_deg, s.origin.alt_m) == (40.1447, -111.6660, 1387.0)


def test_wall_with_gap_blocks_the_line_and_leaves_a_60m_gap() -> None:
    s = load_scenario("wall-with-gap")
    east = np.linspace(-200, 200, 4001)
    north = np.full_like(east, 300.0)
    blocked = s.world.horizontal_clearances_m(np.column_stack([north, east])) == 0.0
    assert blocked[np.argmin(np.abs(east))]  # the straight line east = 0 is blocked
    free = east[~blocked]
    assert free.max() - free.min() == pytest.approx(60.0, abs=0.2)
    assert free.min() > 30.0  # the gap is away from the straight line


def test_single_on_path_and_empty() -> None:
    s = load_scenario("single-on-path")
    assert len(s.obstacles) == 1
    assert s.world.horizontal_clearance_m(300.0, 0.0) == (0.0, s.obstacles[0].id)
    assert load_scenario("empty").obstacles == ()


def test_load_by_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(VALID)
    assert load_scenario(path).source == str(path)
    assert load_scenario(str(path)).name == "t"


def test_unknown_name_and_missing_file() -> None:
    with pytest.raises(ScenarioError, match="no such shipped scenario"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario("/nonexistent/x.toml")


def _edit(old: str, new: str) -> str:
    assert old in VALID
    return VALID.replace(old, new, 1)


INVALID = [
    ("unknown top-level key", 'colour = "red"\n' + VALID, "colour", "unknown key"),
    ("unknown obstacle key", _edit('yaw_deg = 30.0', 'yaw_deg = 30.0\nmass_kg = 3.0'),
     "obstacles[0].mass_kg", "unknown key"),
    ("radius on a box", _edit('yaw_deg = 30.0', 'yaw_deg = 30.0\nradius_m = 3.0'),
     "obstacles[0].radius_m", "unknown key"),
    ("yaw on a cylinder", _edit('radius_m = 5.0', 'radius_m = 5.0\nyaw_deg = 3.0'),
     "obstacles[1].yaw_deg", "unknown key"),
    ("wrong type", _edit('height_m = 100.0', 'height_m = "tall"'),
     "obstacles[0].height_m", "must be a number"),
    ("bool is not a number", _edit('airspeed_mps = 13.0', 'airspeed_mps = true'),
     "vehicle.airspeed_mps", "must be a number"),
    ("negative size", _edit('size_m = [20.0, 10.0]', 'size_m = [20.0, -2.0]'),
     "obstacles[0].size_m", "must be positive, got -2.0"),
    ("zero radius", _edit('radius_m = 5.0', 'radius_m = 0.0'),
     "obstacles[1].radius_m", "must be positive"),
    ("negative height", _edit('height_m = 50.0', 'height_m = -1.0'),
     "obstacles[1].height_m", "must be positive"),
    ("short vector", _edit('center_ne = [100.0, 250.0]', 'center_ne = [100.0]'),
     "obstacles[0].center_ne", "must have 2 elements"),
    ("duplicate id", _edit('kind = "cylinder"', 'id = "A"\nkind = "cylinder"'),
     "obstacles[1].id", "duplicate id 'A'"),
    ("default id clash", _edit('id = "A"', 'id = "obs-1"'), "obstacles[1].id", "duplicate id"),
    ("bad kind", _edit('kind = "box"', 'kind = "sphere"'), "obstacles[0].kind", "'sphere'"),
    ("missing kind", _edit('kind = "box"\n', ''), "obstacles[0].kind", "missing"),
    ("missing vehicle key", _edit('heading_deg = 90.0\n', ''), "vehicle.heading_deg", "missing"),
    ("missing origin", _edit('[origin]\nlat_deg = 40.0\nlon_deg = -111.0\nalt_m = 1400.0\n', ''),
     "origin", "missing"),
    ("latitude out of range", _edit('lat_deg = 40.0', 'lat_deg = 95.0'), "origin.lat_deg",
     "(-90, 90)"),
    ("waypoint inside", _edit('ned = [0.0, 500.0, -40.0]', 'ned = [100.0, 250.0, -40.0]'),
     "waypoints[0].ned", "inside obstacle 'A'"),
    ("start inside", _edit('start_ned = [0.0, 0.0, -40.0]', 'start_ned = [-100.0, 252.0, -10.0]'),
     "vehicle.start_ned", "inside obstacle 'obs-1'"),
    ("no waypoints", _edit('[[waypoints]]\nned = [0.0, 500.0, -40.0]\n', ''), "waypoints",
     "missing"),
    ("waypoints not tables",
     "waypoints = [1, 2]\n" + _edit("[[waypoints]]\nned = [0.0, 500.0, -40.0]\n", ""),
     "waypoints[0]", "must be a table"),
    ("camera pixels float", VALID + "[camera]\npixels = [20.5, 20]\n", "camera.pixels[0]",
     "must be an integer"),
    ("camera fov inconsistent", VALID + "[camera]\npixels = [160, 120]\nfov_deg = [60.0, 60.0]\n",
     "camera.fov_deg", "square pixels"),
    ("camera fov out of range", VALID + "[camera]\nfov_deg = [190.0, 60.0]\n", "camera.fov_deg",
     "(0, 180)"),
    ("camera noise not bool", VALID + '[camera]\nnoise = "yes"\n', "camera.noise",
     "true or false"),
    ("camera negative seed", VALID + "[camera]\nseed = -1\n", "camera.seed", ">= 0"),
    ("camera zero range", VALID + "[camera]\nmax_range_m = 0\n", "camera.max_range_m",
     "positive"),
    ("wind wrong length", VALID + "[wind]\nned_mps = [1.0, 2.0, 3.0]\n", "wind.ned_mps",
     "2 elements"),
    ("wind unknown key", VALID + "[wind]\nspeed = 3.0\n", "wind.speed", "unknown key"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "text", "key", "reason"), INVALID, ids=[c[0] for c in INVALID])
def test_invalid_file_names_file_key_and_reason(
    case: str, text: str, key: str, reason: str
) -> None:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "bad.toml")
    err = info.value
    message = str(err)
    assert "\n" not in message
    assert message.startswith(f"bad.toml: {key}: "), message
    assert reason in message
    assert err.key == key
    assert isinstance(err, ObstaclesError) and isinstance(err, ValueError)


def test_invalid_toml_syntax() -> None:
    with pytest.raises(ScenarioError, match=r"^bad.toml: invalid TOML"):
        parse_scenario("name = ", "bad.toml")


def test_all_problems_are_reported() -> None:
    text = 'colour = "red"\n' + _edit("height_m = 100.0", "height_m = -1.0")
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "bad.toml")
    assert len(info.value.problems) == 2
    assert any("obstacles[0].height_m" in p for p in info.value.problems)
    assert any(p.startswith("bad.toml: colour: unknown key") for p in info.value.problems)


def test_non_square_defaults_derive_vertical_fov() -> None:
    s = parse_scenario(VALID + "[camera]\npixels = [160, 120]\n", "t.toml")
    assert s.camera.fov_rad[0] == pytest.approx(math.radians(60.0))
    assert s.camera.implied_vfov_rad == pytest.approx(s.camera.fov_rad[1])


@pytest.mark.parametrize("name", SHIPPED)
def test_written_toml_reads_back_equal(name: str) -> None:
    a = load_scenario(name)
    b = parse_scenario(scenario_to_toml(a), "again.toml")
    assert b.source == "again.toml"
    assert (b.name, b.description, b.origin) == (a.name, a.description, a.origin)
    assert (b.waypoints_ned, b.wind_ned_mps) == (a.waypoints_ned, a.wind_ned_mps)
    assert (b.vehicle.start_ned, b.vehicle.airspeed_mps) == (
        a.vehicle.start_ned,
        a.vehicle.airspeed_mps,
    )
    # Angles go through degrees in the file: equal to the last bits.
    assert b.vehicle.heading_rad == pytest.approx(a.vehicle.heading_rad, abs=1e-12)
    assert b.camera.fov_rad == pytest.approx(a.camera.fov_rad, abs=1e-12)
    assert (b.camera.pixels, b.camera.noise, b.camera.seed) == (
        a.camera.pixels,
        a.camera.noise,
        a.camera.seed,
    )
    for ob, oa in zip(b.obstacles, a.obstacles, strict=True):
        if isinstance(oa, Box):
            assert isinstance(ob, Box)
            assert replace(ob, yaw_rad=0.0) == replace(oa, yaw_rad=0.0)
            assert ob.yaw_rad == pytest.approx(oa.yaw_rad, abs=1e-12)
        else:
            assert ob == oa


def test_obstacle_bounds_and_count_apply_to_scenario_files() -> None:
    from virtual_obstacles.solids import MAX_SCENARIO_OBSTACLES

    base = load_scenario("flight-test")
    text = scenario_to_toml(base)
    bad = text + (
        '\n[[obstacles]]\nid = "far"\nkind = "cylinder"\ncenter_ne = [1e308, 0.0]\n'
        "radius_m = 5.0\nheight_m = 50.0\n"
    )
    with pytest.raises(ScenarioError, match=r"center_ne\[0\]: must be within"):
        parse_scenario(bad, "bad.toml")
    many = text + "".join(
        f'\n[[obstacles]]\nid = "p{i}"\nkind = "cylinder"\ncenter_ne = [{-3000 - 20 * i}, 900.0]\n'
        "radius_m = 1.0\nheight_m = 50.0\n"
        for i in range(MAX_SCENARIO_OBSTACLES)
    )
    with pytest.raises(ScenarioError, match="1003 obstacles, at most 1000 allowed"):
        parse_scenario(many, "many.toml")
