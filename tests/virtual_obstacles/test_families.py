"""Scenario families: every field loads, round-trips, has clear points, is solvable (checked by
an independent shapely oracle too) and is deterministic; the ``generate`` CLI."""

from __future__ import annotations

import itertools
import math
import re
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon
from shapely.geometry import box as shapely_box
from shapely.ops import unary_union

from virtual_obstacles import families
from virtual_obstacles.cli import main
from virtual_obstacles.families import (
    FAMILIES,
    POINT_CLEAR_M,
    START_AHEAD_M,
    FamilyError,
    footprint_distances_m,
    generate,
    parse_params,
)
from virtual_obstacles.scenario import (
    CameraConfig,
    Scenario,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
)
from virtual_obstacles.solids import Box, Cylinder, Obstacle
from virtual_obstacles.visibility import is_solvable
from virtual_obstacles.world import World

#: A few parameter sets per family besides the defaults ({}), corners of the ranges included.
VARIANTS: dict[str, list[dict[str, float]]] = {
    "forest": [{}, {"density_per_ha": 2.0, "box_fraction": 0.2}, {"width_m": 200, "on_line": 0}],
    "poles": [{}, {"density_per_ha": 4.0, "width_m": 200}],
    "wall-gap": [{}, {"gap_width_m": 40, "gap_offset_m": 150}, {"gap_width_m": 90, "extras": 8}],
    "slalom": [{}, {"spacing_m": 90, "overlap_m": 40}, {"extras": 0}],
    "dogleg": [{}, {"n_waypoints": 5}, {"n_waypoints": 6, "length_m": 1000}],
    "goal-guard": [{}, {"guard_distance_m": 60, "guard_offset_m": 0}, {"density_per_ha": 0}],
    "crosswind": [{}, {"wind_mps": 8}, {"wind_mps": 5, "density_per_ha": 1.5}],
    "paper-like": [{}, {"count": 30, "spread_m": 80}],
}

CLEARANCE_M = 15.0


def test_every_family_has_variants() -> None:
    assert set(VARIANTS) == set(FAMILIES)


# -- oracle ----------------------------------------------------------------------------------


def oracle_solvable(s: Scenario, clearance_m: float = CLEARANCE_M, quad_segs: int = 8) -> bool:
    """A path with at least ``clearance_m`` through start and waypoints exists iff they lie in
    one connected component of the free plane (shapely, nothing of ours). The buffers are
    widened by 1 / cos(pi / (4 quad_segs)) so that they contain the true grown footprints:
    connected here proves the true clearance."""
    widen = 1.0 / math.cos(math.pi / (4 * quad_segs))
    shapes = []
    for o in s.obstacles:
        if isinstance(o, Cylinder):
            shapes.append(Point(o.center_ne).buffer((o.radius_m + clearance_m) * widen, quad_segs))
        else:
            shapes.append(Polygon(o.corners_ne()).buffer(clearance_m * widen, quad_segs))
    pts = mission_points(s)
    if not shapes:
        return True
    union = unary_union(shapes)
    lo = np.minimum(pts.min(axis=0), union.bounds[:2]) - 500.0
    hi = np.maximum(pts.max(axis=0), union.bounds[2:]) + 500.0
    free = shapely_box(lo[0], lo[1], hi[0], hi[1]).difference(union)
    parts = [free] if free.geom_type == "Polygon" else list(free.geoms)
    owners = set()
    for p in pts:
        owner = [i for i, part in enumerate(parts) if part.contains(Point(p))]
        if not owner:
            return False
        owners.add(owner[0])
    return len(owners) == 1


# -- helpers ---------------------------------------------------------------------------------


def mission_points(s: Scenario) -> np.ndarray:
    return np.array([s.vehicle.start_ned[:2], *[w[:2] for w in s.waypoints_ned]])


def line_samples(pts: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    out = []
    for a, b in itertools.pairwise(pts):
        n = max(2, int(np.hypot(*(b - a)) / step_m) + 1)
        out.append(np.linspace(a, b, n))
    return np.concatenate(out)


def assert_same(a: Scenario, b: Scenario) -> None:
    """Equal scenarios, angles within float tolerance (degrees in the file)."""
    assert (a.name, a.description, a.origin) == (b.name, b.description, b.origin)
    assert (a.vehicle.airspeed_mps, a.vehicle.start_ned) == (
        b.vehicle.airspeed_mps,
        b.vehicle.start_ned,
    )
    assert math.isclose(a.vehicle.heading_rad, b.vehicle.heading_rad, abs_tol=1e-12)
    assert a.waypoints_ned == b.waypoints_ned
    assert a.wind_ned_mps == b.wind_ned_mps
    assert len(a.obstacles) == len(b.obstacles)
    for oa, ob in zip(a.obstacles, b.obstacles, strict=True):
        assert type(oa) is type(ob)
        assert (oa.id, oa.center_ne, oa.height_m) == (ob.id, ob.center_ne, ob.height_m)
        if isinstance(oa, Box) and isinstance(ob, Box):
            assert oa.size_m == ob.size_m
            assert math.isclose(oa.yaw_rad, ob.yaw_rad, abs_tol=1e-12)
        elif isinstance(oa, Cylinder) and isinstance(ob, Cylinder):
            assert oa.radius_m == ob.radius_m
    ca, cb = a.camera, b.camera
    assert (ca.pixels, ca.max_range_m, ca.rate_hz, ca.noise, ca.seed) == (
        cb.pixels,
        cb.max_range_m,
        cb.rate_hz,
        cb.noise,
        cb.seed,
    )
    assert ca.fov_rad == pytest.approx(cb.fov_rad, abs=1e-12)


def cross_track_m(s: Scenario, ne: tuple[float, float]) -> tuple[float, float]:
    """(along, right) of a point in the first leg's frame."""
    pts = mission_points(s)
    u = (pts[1] - pts[0]) / np.hypot(*(pts[1] - pts[0]))
    rel = np.asarray(ne) - pts[0]
    return float(rel @ u), float(u[0] * rel[1] - u[1] * rel[0])


# -- every family ----------------------------------------------------------------------------


def check_field(s: Scenario, family: str, seed: int, params: dict[str, float]) -> None:
    # Loads and round-trips.
    text = scenario_to_toml(s)
    parsed = parse_scenario(text, "generated.toml")
    assert_same(s, parsed)

    # Conventions.
    pts = mission_points(s)
    assert s.name == f"{family}-s{seed}"
    assert f"{family} family, seed {seed}" in s.description
    assert "solvable with >= 15 m clearance (visibility graph)" in s.description
    assert s.origin == load_scenario("paper-sim").origin
    assert s.vehicle.airspeed_mps == 13.0
    assert s.vehicle.start_ned[2] == -40.0 and all(w[2] == -40.0 for w in s.waypoints_ned)
    assert s.camera == CameraConfig()
    d = pts[1] - pts[0]
    heading_error = math.remainder(s.vehicle.heading_rad - math.atan2(d[1], d[0]), 2 * math.pi)
    assert abs(heading_error) < 1e-9
    length_m = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
    assert 600.0 - 1.0 <= length_m <= 1000.0 + 1.0
    assert 1 <= len(s.obstacles) <= 150
    assert all(o.height_m == 100.0 for o in s.obstacles)
    prefix = s.obstacles[0].id[0]
    assert all(re.fullmatch(rf"{prefix}\d{{2,}}", o.id) for o in s.obstacles)

    # Clear start and waypoints, and the first START_AHEAD_M of the start heading.
    world = World(s.obstacles)
    assert world.horizontal_clearances_m(pts).min() >= POINT_CLEAR_M - 1e-9
    u = np.array([math.cos(s.vehicle.heading_rad), math.sin(s.vehicle.heading_rad)])
    ahead = pts[0] + np.arange(0.0, START_AHEAD_M + 0.5, 0.5)[:, None] * u
    assert world.horizontal_clearances_m(ahead).min() >= POINT_CLEAR_M - 0.01

    # Solvable with 15 m: our visibility graph and the independent shapely oracle.
    assert is_solvable(s.obstacles, pts, CLEARANCE_M)
    assert oracle_solvable(s)

    # Avoidance is exercised: with default parameters the straight mission hits the 15 m.
    if not params:
        assert world.horizontal_clearances_m(line_samples(pts)).min() < CLEARANCE_M

    check_family_specifics(s, family, params)


FAR_GUARD_M = math.hypot(150.0, 15.0) + 0.1


def check_family_specifics(s: Scenario, family: str, params: dict[str, float]) -> None:
    pts = mission_points(s)
    if family != "crosswind":
        assert s.wind_ned_mps == (0.0, 0.0)
    if family == "poles":
        assert all(isinstance(o, Cylinder) and 2.0 <= o.radius_m <= 6.0 for o in s.obstacles)
    elif family in ("forest", "crosswind"):
        for o in s.obstacles:
            if isinstance(o, Cylinder):
                assert 3.0 <= o.radius_m <= 12.0
            else:
                assert all(8.0 <= v <= 30.0 for v in o.size_m)
    elif family == "wall-gap":
        world = World(s.obstacles)
        assert world.horizontal_clearances_m(line_samples(pts)).min() == 0.0  # wall on line
    elif family == "slalom" and params.get("extras") == 0:
        # Every obstacle crosses the line, from alternating sides.
        gates = sorted(cross_track_m(s, o.center_ne) for o in s.obstacles)
        signs = [math.copysign(1.0, y) for _, y in gates]
        assert all(a != b for a, b in itertools.pairwise(signs))
        assert World(s.obstacles).horizontal_clearances_m(line_samples(pts)).min() == 0.0
    elif family == "dogleg":
        assert len(s.waypoints_ned) == int(params.get("n_waypoints", 3))
        dist = footprint_distances_m(s.obstacles, pts[1:-1]).min(axis=1)
        assert (dist <= 100.0).all()  # an obstacle next to every turn
    elif family == "goal-guard":
        final = pts[-1]
        guards = [
            o
            for o in s.obstacles
            # guard_distance_m (60-150 m) is along the line and guard_offset_m (0-15 m)
            # across it, so the centre lies up to hypot(150, 15) m from the waypoint: seed
            # 423 put it 149.9 m along and 8 m across, 150.11 m away.
            if 60.0 - 0.1 <= np.hypot(*(np.asarray(o.center_ne) - final)) <= FAR_GUARD_M
            and abs(cross_track_m(s, o.center_ne)[1]) <= 15.0 + 0.1
        ]
        assert guards
    elif family == "paper-like":
        assert all(
            isinstance(o, Box) and o.size_m == (16.0, 10.0) and o.yaw_rad == 0.0
            for o in s.obstacles
        )
        assert pts.tolist() == [[0.0, 100.0], [700.0, 500.0]]
        if not params:
            assert len(s.obstacles) == 16
    if family == "crosswind":
        wind = np.array(s.wind_ned_mps)
        speed = float(np.hypot(*wind))
        assert 5.0 - 0.01 <= speed <= 8.0 + 0.01
        line = (pts[1] - pts[0]) / np.hypot(*(pts[1] - pts[0]))
        assert abs(float(wind @ line)) / speed <= math.sin(math.radians(15.0)) + 1e-3


@pytest.mark.parametrize("family", list(FAMILIES))
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_family_fields(family: str, seed: int, data: st.DataObject) -> None:
    params = data.draw(st.sampled_from(VARIANTS[family]), label="params")
    t0 = time.perf_counter()
    s = generate(family, seed, **params)
    assert time.perf_counter() - t0 < 1.0
    check_field(s, family, seed, params)


# -- determinism -----------------------------------------------------------------------------


@pytest.mark.parametrize("family", list(FAMILIES))
def test_deterministic_per_seed(family: str) -> None:
    a = scenario_to_toml(generate(family, 11))
    assert scenario_to_toml(generate(family, 11)) == a
    assert scenario_to_toml(generate(family, 12)) != a


@pytest.mark.parametrize("family", list(FAMILIES))
def test_description_parameters_reproduce_the_field(family: str) -> None:
    # Drawn parameters are printed rounded as they were used: passing them back changes
    # nothing.
    s = generate(family, 5)
    shown = re.search(r"seed 5, (.*?): \d+ obstacles", s.description)
    assert shown is not None
    params = {k: float(v) for k, v in (kv.split("=") for kv in shown.group(1).split(", "))}
    assert set(params) == {p.name for p in FAMILIES[family].params}
    assert scenario_to_toml(generate(family, 5, **params)) == scenario_to_toml(s)


def test_a_given_parameter_keeps_the_rest_of_the_draw() -> None:
    # Giving gap_width_m does not shift the other draws (bearing, length, ...).
    a, b = generate("wall-gap", 3), generate("wall-gap", 3, gap_width_m=40.0)
    assert a.waypoints_ned == b.waypoints_ned
    assert "gap_width_m=40," in b.description


def test_footprint_distances_match_the_world() -> None:
    s = generate("forest", 2)
    pts = np.random.default_rng(0).uniform(-200.0, 1000.0, (500, 2))
    per_obstacle = footprint_distances_m(s.obstacles, pts)
    assert per_obstacle.shape == (500, len(s.obstacles))
    assert per_obstacle.min(axis=1) == pytest.approx(
        World(s.obstacles).horizontal_clearances_m(pts)
    )


# -- unsolvable draws ------------------------------------------------------------------------


def ring_around(centre: np.ndarray) -> list[Obstacle]:
    """Four walls closing a 120 m square round ``centre`` (55 m from it: clear)."""
    n, e = float(centre[0]), float(centre[1])
    return [
        Box("tmp", (n + 60.0, e), (10.0, 130.0), 0.0, 100.0),
        Box("tmp", (n - 60.0, e), (10.0, 130.0), 0.0, 100.0),
        Box("tmp", (n, e + 60.0), (130.0, 10.0), 0.0, 100.0),
        Box("tmp", (n, e - 60.0), (130.0, 10.0), 0.0, 100.0),
    ]


def test_an_unsolvable_draw_is_redrawn(monkeypatch: pytest.MonkeyPatch) -> None:
    mission, forest = families._BUILDERS["forest"]
    calls: list[int] = []

    def first_encloses_the_goal(
        rng: np.random.Generator, m: families._Mission, p: Mapping[str, float]
    ) -> list[Obstacle]:
        calls.append(1)
        obstacles = forest(rng, m, p)
        return obstacles + ring_around(m.points_ne[-1]) if len(calls) == 1 else obstacles

    monkeypatch.setitem(families._BUILDERS, "forest", (mission, first_encloses_the_goal))
    s = generate("forest", 1)
    assert len(calls) == 2
    assert is_solvable(s.obstacles, mission_points(s), CLEARANCE_M) and oracle_solvable(s)


def test_always_unsolvable_keeps_the_longest_solvable_prefix(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    mission, forest = families._BUILDERS["forest"]

    def ring_last(
        rng: np.random.Generator, m: families._Mission, p: Mapping[str, float]
    ) -> list[Obstacle]:
        return forest(rng, m, p) + ring_around(m.points_ne[-1])

    monkeypatch.setitem(families._BUILDERS, "forest", (mission, ring_last))
    s = generate("forest", 1)
    # The last wall goes (the ring opens), everything drawn before it stays.
    last = s.obstacles[-3:]
    assert [o.center_ne for o in last] == [
        w.center_ne for w in ring_around(mission_points(s)[-1])[:3]
    ]
    assert is_solvable(s.obstacles, mission_points(s), CLEARANCE_M) and oracle_solvable(s)


# -- the catalogue and errors ----------------------------------------------------------------


def test_families_catalogue() -> None:
    assert {
        "forest",
        "poles",
        "wall-gap",
        "slalom",
        "dogleg",
        "goal-guard",
        "crosswind",
        "paper-like",
    } <= set(FAMILIES)
    prefixes = [f.id_prefix for f in FAMILIES.values()]
    assert len(set(prefixes)) == len(prefixes)
    for name, family in FAMILIES.items():
        assert family.name == name and family.description
        for p in family.params:
            assert p.low <= p.high and p.help
            if p.default is not None:
                assert p.low <= p.default <= p.high
            if p.draw is not None:
                assert p.low <= p.draw[0] <= p.draw[1] <= p.high


def test_default_counts_are_moderate() -> None:
    forest = [len(generate("forest", s).obstacles) for s in range(6)]
    poles = [len(generate("poles", s).obstacles) for s in range(6)]
    assert 25 <= np.mean(forest) <= 55
    assert 35 <= np.mean(poles) <= 65


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: generate("nope", 1), "unknown family 'nope'"),
        (lambda: generate("forest", 1, foo=1.0), "forest: unknown parameter 'foo'"),
        (lambda: generate("forest", 1, width_m=10.0), r"forest: width_m must be in \[150, 1000\]"),
        (lambda: generate("forest", 1, on_line=1.5), "on_line must be an integer"),
        (lambda: generate("forest", 1, width_m=math.nan), "width_m must be in"),
        (lambda: generate("forest", 1, width_m=True), "width_m must be a number"),
        (lambda: generate("forest", -1), "seed must be an integer >= 0"),
        (lambda: generate("forest", True), "seed must be an integer >= 0"),
        (lambda: parse_params("forest", ["width_m"]), "--param expects KEY=VALUE"),
        (lambda: parse_params("forest", ["width_m=wide"]), "width_m must be a number"),
        (lambda: parse_params("forest", ["bad=1"]), "unknown parameter 'bad'"),
    ],
)
def test_errors(call: object, message: str) -> None:
    with pytest.raises(FamilyError, match=message):
        call()  # type: ignore[operator]


# -- CLI -------------------------------------------------------------------------------------


def test_cli_generate_to_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "forest.toml"
    argv = ["generate", "forest", "--seed", "3", "--param", "density_per_ha=0.8", "--out", str(out)]
    assert main(argv) == 0
    text = out.read_text()
    assert text.startswith(
        "# Generated by: gcs-obstacles generate forest --seed 3 --param density_per_ha=0.8\n"
    )
    assert_same(load_scenario(out), generate("forest", 3, density_per_ha=0.8))
    assert f"{out}: 'forest-s3'" in capsys.readouterr().out
    assert main(["check", str(out)]) == 0


def test_cli_generate_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["generate", "wall-gap", "--seed", "7"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("# Generated by: gcs-obstacles generate wall-gap --seed 7\n")
    assert_same(parse_scenario(text, "stdout"), generate("wall-gap", 7))


def test_cli_list(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["generate", "--list"]) == 0
    out = capsys.readouterr().out
    for family in FAMILIES.values():
        assert f"{family.name}: {family.description}" in out
        for p in family.params:
            assert re.search(rf"^    {p.name} +=", out, re.MULTILINE)
    assert "random in [0, 360]" in out  # a drawn default
    assert re.search(r"density_per_ha += 1\.2 ", out)  # a fixed one


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["generate", "nope", "--seed", "1"], "unknown family 'nope' (families: forest,"),
        (["generate", "forest", "--seed", "1", "--param", "x=1"], "unknown parameter 'x'"),
        (["generate", "forest", "--seed", "1", "--param", "width_m=1"], "must be in [150"),
        (["generate", "forest", "--seed", "1", "--param", "width_m"], "expects KEY=VALUE"),
        (["generate", "forest"], "--seed N is required"),
        (["generate", "--seed", "1"], "FAMILY is required"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("gcs-obstacles generate: ")
    assert message in captured.err
    assert captured.err.count("\n") == 1


def test_cli_negative_seed_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["generate", "forest", "--seed", "-2"])
    assert info.value.code == 2
    assert "--seed: must be >= 0" in capsys.readouterr().err


def test_cli_unwritable_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["generate", "poles", "--seed", "1", "--out", str(tmp_path / "no" / "x")]) == 2
    assert "cannot write" in capsys.readouterr().err
