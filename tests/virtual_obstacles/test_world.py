"""World: containment, clearances and ray casting against hand-computed hits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from virtual_obstacles.solids import Box, Cylinder
from virtual_obstacles.world import World

NORTH = np.array([1.0, 0.0, 0.0])
EAST = np.array([0.0, 1.0, 0.0])
SOUTH = -NORTH
DOWN = np.array([0.0, 0.0, 1.0])


def unit(*v: float) -> np.ndarray:
    a = np.array(v, dtype=float)
    u: np.ndarray = a / np.linalg.norm(a)
    return u


def cast(
    world: World, origin: tuple[float, float, float], d: np.ndarray, max_range: float = 1000.0
) -> float:
    return float(world.raycast(np.array(origin, dtype=float), d.reshape(1, 3), max_range)[0])


BOX = Box("B", (100.0, 0.0), (20.0, 20.0), 0.0, 100.0)  # north faces at 90 and 110
POLE = Cylinder("C", (100.0, 0.0), 10.0, 100.0)


class TestBoxRays:
    def test_south_face_straight_ahead(self) -> None:
        assert cast(World([BOX]), (0.0, 0.0, -10.0), NORTH) == pytest.approx(90.0)

    def test_west_face_from_the_side(self) -> None:
        # From east = -50 looking east: west face at east = -10, 40 m away.
        assert cast(World([BOX]), (100.0, -50.0, -10.0), EAST) == pytest.approx(40.0)

    def test_oblique_ray_enters_the_face_it_meets_first(self) -> None:
        # Ray at 45 deg towards north-east from (80, -20): reaches north = 90 at east = -10,
        # the box's south-west corner edge: distance 10 * sqrt(2).
        d = unit(1.0, 1.0, 0.0)
        assert cast(World([BOX]), (80.0, -20.0, -10.0), d) == pytest.approx(10.0 * math.sqrt(2))

    def test_top_face(self) -> None:
        # Straight down from 150 m above ground: top at 100 m, so 50 m.
        assert cast(World([BOX]), (100.0, 0.0, -150.0), DOWN) == pytest.approx(50.0)

    def test_yawed_box_presents_its_corner(self) -> None:
        # 45 deg yaw turns the 20 x 20 square into a diamond whose corner points south, at
        # 10 * sqrt(2) from the centre.
        box = Box("Y", (100.0, 0.0), (20.0, 20.0), math.radians(45.0), 100.0)
        assert cast(World([box]), (0.0, 0.0, -10.0), NORTH) == pytest.approx(
            100 - 10 * math.sqrt(2)
        )

    def test_yawed_box_long_side(self) -> None:
        # 40 (north) x 10 (east) box yawed 90 deg lies east-west: 40 m along east, so a ray
        # north at east = 15 hits it (its south face at north 95) but not at east = 25.
        box = Box("Y", (100.0, 0.0), (40.0, 10.0), math.radians(90.0), 100.0)
        world = World([box])
        assert cast(world, (0.0, 15.0, -10.0), NORTH) == pytest.approx(95.0)
        assert cast(world, (0.0, 25.0, -10.0), NORTH) == math.inf

    def test_ray_that_misses(self) -> None:
        assert cast(World([BOX]), (0.0, 0.0, -10.0), EAST) == math.inf
        assert cast(World([BOX]), (0.0, 11.0, -10.0), NORTH) == math.inf

    def test_ray_over_the_top_misses(self) -> None:
        assert cast(World([BOX]), (0.0, 0.0, -100.5), NORTH) == math.inf

    def test_obstacle_behind_is_not_a_hit(self) -> None:
        assert cast(World([BOX]), (0.0, 0.0, -10.0), SOUTH) == math.inf

    def test_beyond_max_range_is_not_a_hit(self) -> None:
        world = World([BOX])
        assert cast(world, (0.0, 0.0, -10.0), NORTH, max_range=89.0) == math.inf
        assert cast(world, (0.0, 0.0, -10.0), NORTH, max_range=90.0) == pytest.approx(90.0)

    def test_origin_inside_gives_zero(self) -> None:
        assert cast(World([BOX]), (100.0, 0.0, -10.0), NORTH) == 0.0

    def test_nearest_of_two_in_line(self) -> None:
        far = Box("F", (200.0, 0.0), (20.0, 20.0), 0.0, 100.0)
        world = World([far, BOX])
        dist, idx = world.raycast_hits(np.array([0.0, 0.0, -10.0]), NORTH.reshape(1, 3), 500.0)
        assert dist[0] == pytest.approx(90.0)
        assert world.obstacles[int(idx[0])].id == "B"


class TestCylinderRays:
    def test_side_on_axis(self) -> None:
        assert cast(World([POLE]), (0.0, 0.0, -10.0), NORTH) == pytest.approx(90.0)

    def test_side_off_axis(self) -> None:
        # Offset 6 m: enters where north = 100 - sqrt(10^2 - 6^2) = 92.
        assert cast(World([POLE]), (0.0, 6.0, -10.0), NORTH) == pytest.approx(92.0)

    def test_tangent_and_miss(self) -> None:
        assert cast(World([POLE]), (0.0, 10.5, -10.0), NORTH) == math.inf

    def test_top_cap_straight_down(self) -> None:
        assert cast(World([POLE]), (100.0, 3.0, -150.0), DOWN) == pytest.approx(50.0)

    def test_top_cap_oblique(self) -> None:
        # From (50, 0, -150) at 45 deg down: reaches 100 m height at north 100 (cap centre).
        d = unit(1.0, 0.0, 1.0)
        assert cast(World([POLE]), (50.0, 0.0, -150.0), d) == pytest.approx(50.0 * math.sqrt(2))

    def test_vertical_ray_beside_the_cylinder_misses(self) -> None:
        assert cast(World([POLE]), (100.0, 11.0, -150.0), DOWN) == math.inf

    def test_behind_and_beyond_range(self) -> None:
        world = World([POLE])
        assert cast(world, (0.0, 0.0, -10.0), SOUTH) == math.inf
        assert cast(world, (0.0, 0.0, -10.0), NORTH, max_range=80.0) == math.inf


def test_per_ray_origins_match_shared_origin() -> None:
    rng = np.random.default_rng(3)
    obstacles = [
        Box(f"b{i}", tuple(rng.uniform(-80, 80, 2)), tuple(rng.uniform(3, 25, 2)),
            rng.uniform(-3, 3), rng.uniform(10, 90))
        for i in range(6)
    ] + [
        Cylinder(f"c{i}", tuple(rng.uniform(-80, 80, 2)), rng.uniform(2, 15), 60.0)
        for i in range(3)
    ]  # fmt: skip
    world = World(obstacles)
    origin = np.array([-120.0, 5.0, -30.0])
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shared, idx_shared = world.raycast_hits(origin, d, 300.0)
    each, idx_each = world.raycast_hits(np.tile(origin, (2000, 1)), d, 300.0)
    np.testing.assert_array_equal(np.isfinite(shared), np.isfinite(each))
    np.testing.assert_allclose(shared[np.isfinite(shared)], each[np.isfinite(each)])
    np.testing.assert_array_equal(idx_shared, idx_each)
    assert np.isfinite(shared).sum() > 100  # the test exercises hits, not only misses


def test_empty_world_sees_nothing() -> None:
    world = World([])
    assert world.raycast(np.zeros(3), NORTH.reshape(1, 3), 100.0)[0] == math.inf
    assert world.horizontal_clearance_m(0.0, 0.0) == (math.inf, None)
    assert world.contains((0.0, 0.0, -1.0)) is None
    assert np.all(np.isinf(world.horizontal_clearances_m(np.zeros((3, 2)))))


class TestPointQueries:
    def test_contains_respects_footprint_and_height(self) -> None:
        world = World([BOX, Cylinder("P", (0.0, 50.0), 5.0, 30.0)])
        assert world.contains((100.0, 0.0, -50.0)) == "B"
        assert world.contains((110.0, 10.0, 0.0)) == "B"  # surface counts as inside
        assert world.contains((100.0, 0.0, -101.0)) is None  # above the top
        assert world.contains((0.0, 54.0, -29.0)) == "P"
        assert world.contains((0.0, 54.0, -31.0)) is None
        assert world.contains((0.0, 0.0, -10.0)) is None

    def test_horizontal_clearance_box(self) -> None:
        world = World([Box("S", (0.0, 0.0), (20.0, 20.0), 0.0, 100.0)])
        # mypy takes pytest.approx in a tuple for a non-float, never equal (it is equal).
        assert world.horizontal_clearance_m(20.0, 0.0) == (pytest.approx(10.0), "S")  # type: ignore[comparison-overlap]
        assert world.horizontal_clearance_m(20.0, 20.0)[0] == pytest.approx(math.hypot(10, 10))
        assert world.horizontal_clearance_m(5.0, -5.0) == (0.0, "S")

    def test_horizontal_clearance_yawed_box_and_cylinder(self) -> None:
        diamond = Box("D", (0.0, 0.0), (20.0, 20.0), math.radians(45.0), 100.0)
        assert World([diamond]).horizontal_clearance_m(20.0, 0.0)[0] == pytest.approx(
            20.0 - 10.0 * math.sqrt(2)
        )
        pole = Cylinder("P", (0.0, 0.0), 4.0, 100.0)
        # mypy takes pytest.approx in a tuple for a non-float, never equal (it is equal).
        assert World([pole]).horizontal_clearance_m(3.0, 4.0) == (pytest.approx(1.0), "P")  # type: ignore[comparison-overlap]

    def test_nearest_of_several_and_vectorised_agree(self) -> None:
        world = World([BOX, POLE.__class__("Q", (0.0, 60.0), 5.0, 50.0)])
        # mypy takes pytest.approx in a tuple for a non-float, never equal (it is equal).
        assert world.horizontal_clearance_m(0.0, 40.0) == (pytest.approx(15.0), "Q")  # type: ignore[comparison-overlap]
        pts = np.array([[0.0, 40.0], [100.0, 0.0], [50.0, 0.0], [300.0, 300.0]])
        vec = world.horizontal_clearances_m(pts)
        assert vec.shape == (4,)
        for p, v in zip(pts, vec, strict=True):
            assert v == pytest.approx(world.horizontal_clearance_m(p[0], p[1])[0])

    def test_distance_3d(self) -> None:
        world = World([BOX])
        assert world.distance_m((50.0, 0.0, -10.0)) == pytest.approx(40.0)
        assert world.distance_m((100.0, 0.0, -130.0)) == pytest.approx(30.0)  # above the top
        assert world.distance_m((100.0, 0.0, -10.0)) == 0.0

    def test_duplicate_ids_rejected(self) -> None:
        with pytest.raises(ValueError, match="duplicate"):
            World([BOX, BOX])


def test_container_protocol() -> None:
    world = World([BOX, POLE.__class__("Q", (0.0, 60.0), 5.0, 50.0)])
    assert len(world) == 2 and world.ids == ("B", "Q") and list(world) == [*world.obstacles]
    assert world.get("Q") is world.obstacles[1] and world.get("nope") is None
    assert "B" in repr(world)
    with pytest.raises(AttributeError):
        world.obstacles = ()  # type: ignore[misc]


def test_solids_validate() -> None:
    with pytest.raises(ValueError):
        Box("X", (0.0, 0.0), (1.0, -1.0), 0.0, 10.0)
    with pytest.raises(ValueError):
        Cylinder("X", (0.0, math.nan), 1.0, 10.0)
    with pytest.raises(ValueError):
        Cylinder("", (0.0, 0.0), 1.0, 10.0)
    corners = Box("Y", (0.0, 0.0), (2.0, 4.0), math.pi / 2, 1.0).corners_ne()
    assert {(round(n, 9) + 0.0, round(e, 9) + 0.0) for n, e in corners} == {
        (-2.0, 1.0), (-2.0, -1.0), (2.0, 1.0), (2.0, -1.0)
    }  # fmt: skip
