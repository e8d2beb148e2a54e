"""Visibility-graph shortest paths: hand-computed cases and a shapely + networkx oracle.

The oracle brackets our answer instead of matching it to a fixed tolerance. Our polygons
circumscribe the grown footprints; shapely's buffers are inscribed. So, for grow g:

- *inner* oracle: shapely ``buffer(g)``, inside the true grown shape, which is inside ours;
- *outer* oracle: shapely buffers widened (circumradius, then 1 / cos(pi / (4 quad_segs))) so
  they contain our polygons.

Obstacles nested like that give nested free spaces, and the shortest path in a smaller free
space is never shorter: inner <= ours <= outer, exactly (up to float rounding, 1e-6 m). The
band is the polygon approximation, at most (r + g) (1 / cos(pi / 16) - 1) ~ 2 % per obstacle,
and "no path" must agree at both ends: no inner path -> none of ours; an outer path -> ours.
"""

from __future__ import annotations

import math
import time

import networkx as nx
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from virtual_obstacles.scenario import load_scenario
from virtual_obstacles.solids import Box, Cylinder, Obstacle
from virtual_obstacles.visibility import footprint_polygons, is_solvable, shortest_path
from virtual_obstacles.world import World

SIDES = 16
QUAD_SEGS = 4  # shapely: 16-gon circles, few nodes for the O(n^2) oracle


# -- oracle ----------------------------------------------------------------------------------


def shapely_footprint(o: Obstacle, grow_m: float, outer: bool) -> Polygon:
    """The footprint grown by grow_m with shapely (inner), or widened to contain ours (outer)."""
    widen = 1.0 / math.cos(math.pi / (4 * QUAD_SEGS))
    if isinstance(o, Cylinder):
        r = o.radius_m + grow_m
        if outer:
            r = r / math.cos(math.pi / SIDES) * widen + 1e-6
        return Point(o.center_ne).buffer(r, quad_segs=QUAD_SEGS)
    g = grow_m
    if outer:
        per_corner = -(-SIDES // 4)
        g = g / math.cos(math.pi / (4 * per_corner)) * widen + 1e-6
    rect = Polygon(o.corners_ne())
    return rect if g == 0.0 else rect.buffer(g, quad_segs=QUAD_SEGS)


def oracle_length(
    obstacles: list[Obstacle], points: np.ndarray, grow_m: float, outer: bool
) -> float:
    """Visibility graph over the vertices of the union of shapely polygons (networkx)."""
    if not obstacles:
        return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))
    union = unary_union([shapely_footprint(o, grow_m, outer) for o in obstacles])
    shapely.prepare(union)
    rings = [union] if union.geom_type == "Polygon" else list(union.geoms)
    corners = []
    for poly in rings:
        for ring in [poly.exterior, *poly.interiors]:
            corners.extend(list(ring.coords)[:-1])
    nodes = np.unique(np.array(corners), axis=0)
    total = 0.0
    for k in range(len(points) - 1):
        pts = np.vstack([nodes, points[k : k + 2]])
        i, j = np.triu_indices(len(pts), 1)
        lines = shapely.linestrings(np.stack([pts[i], pts[j]], axis=1))
        # Blocked when the segment's interior meets the union's interior.
        blocked = shapely.relate_pattern(lines, union, "T********")
        graph = nx.Graph()
        for a, b in zip(i[~blocked], j[~blocked], strict=True):
            graph.add_edge(int(a), int(b), weight=float(np.hypot(*(pts[a] - pts[b]))))
        src, dst = len(pts) - 2, len(pts) - 1
        try:
            total += nx.dijkstra_path_length(graph, src, dst)
        except (nx.NetworkXNoPath, nx.NodeNotFound):
            return math.inf
    return total


# -- helpers ---------------------------------------------------------------------------------


def inside_convex(poly: np.ndarray, pts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Points inside (or on) a convex polygon whose vertices run counter-clockwise in (n, e)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (pts[:, None, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
        pts[:, None, 0] - a[:, 0]
    )
    inside: np.ndarray = np.all(cross >= -tol, axis=1)
    return inside


def path_clearance_m(obstacles: list[Obstacle], path: np.ndarray) -> float:
    """Smallest horizontal distance from the path (sampled every ~0.5 m) to a footprint."""
    samples = [
        np.linspace(path[i], path[i + 1], max(2, int(np.hypot(*(path[i + 1] - path[i])) * 2)))
        for i in range(len(path) - 1)
    ]
    return float(World(obstacles).horizontal_clearances_m(np.concatenate(samples)).min())


def polyline_m(path: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(path, axis=0).T)))


def box(name: str, n: float, e: float, size_n: float, size_e: float, yaw_deg: float = 0.0) -> Box:
    return Box(name, (n, e), (size_n, size_e), math.radians(yaw_deg), 100.0)


# -- polygons --------------------------------------------------------------------------------


class TestFootprintPolygons:
    def test_cylinder_is_circumscribed_regular_polygon(self) -> None:
        (poly,) = footprint_polygons([Cylinder("C", (10.0, -5.0), 4.0, 100.0)], 6.0)
        assert poly.shape == (16, 2)
        radii = np.hypot(poly[:, 0] - 10.0, poly[:, 1] + 5.0)
        assert radii == pytest.approx(np.full(16, 10.0 / math.cos(math.pi / 16)))
        theta = np.linspace(0.0, 2.0 * math.pi, 721)
        circle = np.column_stack([10.0 + 10.0 * np.cos(theta), -5.0 + 10.0 * np.sin(theta)])
        assert inside_convex(poly, circle).all()

    def test_box_with_four_sides_is_the_offset_rectangle(self) -> None:
        (poly,) = footprint_polygons([box("B", 0.0, 0.0, 20.0, 40.0)], 5.0, circle_sides=4)
        assert sorted(map(tuple, poly.round(9))) == [(-15, -25), (-15, 25), (15, -25), (15, 25)]

    def test_box_grow_zero_is_the_footprint(self) -> None:
        b = box("B", 3.0, 4.0, 20.0, 10.0, yaw_deg=30.0)
        (poly,) = footprint_polygons([b], 0.0)
        assert sorted(map(tuple, poly.round(9))) == sorted(
            map(tuple, np.array(b.corners_ne()).round(9))
        )

    @pytest.mark.parametrize("yaw_deg", [0.0, 17.0, 45.0, 120.0])
    def test_box_contains_the_minkowski_sum_and_not_much_more(self, yaw_deg: float) -> None:
        b = box("B", 50.0, -20.0, 30.0, 12.0, yaw_deg)
        grow = 15.0
        (poly,) = footprint_polygons([b], grow)
        # The true grown boundary: a disc of radius grow around every footprint corner and
        # the edges pushed out; sample it densely.
        theta = np.linspace(0.0, 2.0 * math.pi, 361)
        ring = np.column_stack([np.cos(theta), np.sin(theta)]) * grow
        corners = np.array(b.corners_ne())
        boundary = (corners[:, None, :] + ring[None, :, :]).reshape(-1, 2)
        assert inside_convex(poly, boundary).all()
        excess = World([b]).horizontal_clearances_m(poly) - grow
        assert excess.min() >= -1e-9
        assert excess.max() <= grow * (1.0 / math.cos(math.pi / 16) - 1.0) + 1e-9

    def test_bad_arguments(self) -> None:
        with pytest.raises(ValueError, match="grow_m"):
            footprint_polygons([], -1.0)
        with pytest.raises(ValueError, match="circle_sides"):
            footprint_polygons([], 1.0, circle_sides=2)


# -- hand-computed paths ---------------------------------------------------------------------


class TestHandComputed:
    def test_no_obstacles_is_the_polyline(self) -> None:
        pts = np.array([[0.0, 0.0], [300.0, 400.0], [300.0, 0.0]])
        length, path = shortest_path([], pts, 15.0)
        assert length == pytest.approx(900.0)
        assert path == pytest.approx(pts)

    def test_one_point(self) -> None:
        length, path = shortest_path([box("B", 0.0, 0.0, 10.0, 10.0)], [[50.0, 0.0]], 5.0)
        assert length == 0.0
        assert path.tolist() == [[50.0, 0.0]]

    def test_one_box_between_two_points(self) -> None:
        # 20 m north x 40 m east at the origin, A and B 100 m south and north: round the
        # east or west face, A -> (-10, +-20) -> (10, +-20) -> B.
        length, path = shortest_path([box("B", 0.0, 0.0, 20.0, 40.0)], [[-100, 0], [100, 0]], 0.0)
        assert length == pytest.approx(2.0 * math.hypot(90.0, 20.0) + 20.0)
        assert np.abs(path[1:3]) == pytest.approx(np.array([[10.0, 20.0], [10.0, 20.0]]))

    def test_one_box_grown(self) -> None:
        # Four sides: the rectangle pushed out 5 m, corners (+-15, +-25).
        length, _ = shortest_path(
            [box("B", 0.0, 0.0, 20.0, 40.0)], [[-100, 0], [100, 0]], 5.0, circle_sides=4
        )
        assert length == pytest.approx(2.0 * math.hypot(85.0, 25.0) + 30.0)

    def test_cylinder_square(self) -> None:
        # Four sides: the square of half side r + grow = 10 m.
        length, _ = shortest_path(
            [Cylinder("C", (0.0, 0.0), 5.0, 100.0)], [[-100, 0], [100, 0]], 5.0, circle_sides=4
        )
        assert length == pytest.approx(2.0 * math.hypot(90.0, 10.0) + 20.0)

    def test_cylinder_between_the_true_circle_and_its_circumcircle(self) -> None:
        # Around a disc of radius R from distance d each side: 2 sqrt(d^2 - R^2) + the arc
        # R (pi - 2 acos(R / d)). Our 16-gon lies between the circle of R and of R / cos.
        def around(radius: float, d: float = 100.0) -> float:
            return 2.0 * math.sqrt(d * d - radius**2) + radius * (
                math.pi - 2.0 * math.acos(radius / d)
            )

        length, _ = shortest_path(
            [Cylinder("C", (0.0, 0.0), 10.0, 100.0)], [[-100, 0], [100, 0]], 10.0
        )
        assert around(20.0) < length <= around(20.0 / math.cos(math.pi / 16)) + 1e-9

    def test_wall_with_gap(self) -> None:
        # The shipped wall at north 295..305 with the gap at east 60..120. Grown 5 m (four
        # sides: rectangles), the gap's near edge is at east 65, north 290..310.
        s = load_scenario("wall-with-gap")
        pts = [[0.0, 0.0], [600.0, 0.0]]
        length, path = shortest_path(s.obstacles, pts, 5.0, circle_sides=4)
        assert length == pytest.approx(2.0 * math.hypot(290.0, 65.0) + 20.0)
        assert path[1:3] == pytest.approx(np.array([[290.0, 65.0], [310.0, 65.0]]))
        # Grown 31 m the 60 m gap is shut: round an end of the wall (east +-200 + 31).
        length, path = shortest_path(s.obstacles, pts, 31.0, circle_sides=4)
        assert length == pytest.approx(2.0 * math.hypot(264.0, 231.0) + 72.0)
        assert np.abs(path[1:3]) == pytest.approx(np.array([[264.0, 231.0], [336.0, 231.0]]))

    def test_fully_blocked(self) -> None:
        # A closed ring of four walls around the goal.
        ring = [
            box("N", 60.0, 0.0, 10.0, 130.0),
            box("S", -60.0, 0.0, 10.0, 130.0),
            box("E", 0.0, 60.0, 130.0, 10.0),
            box("W", 0.0, -60.0, 130.0, 10.0),
        ]
        length, path = shortest_path(ring, [[0.0, -200.0], [0.0, 0.0]], 1.0)
        assert length == math.inf and path.shape == (0, 2)
        assert not is_solvable(ring, [[0.0, -200.0], [0.0, 0.0]], 1.0)

    def test_ring_with_a_gap_closes_when_grown(self) -> None:
        # The west wall split, a 20 m gap at the middle: open grown 5 m, shut grown 15 m.
        ring = [
            box("N", 60.0, 0.0, 10.0, 130.0),
            box("S", -60.0, 0.0, 10.0, 130.0),
            box("E", 0.0, 60.0, 130.0, 10.0),
            box("W1", 37.5, -60.0, 55.0, 10.0),
            box("W2", -37.5, -60.0, 55.0, 10.0),
        ]
        pts = [[0.0, -200.0], [0.0, 0.0]]
        assert is_solvable(ring, pts, 5.0)
        assert shortest_path(ring, pts, 5.0)[0] == pytest.approx(200.0)
        assert not is_solvable(ring, pts, 15.0)

    def test_overlapping_boxes_form_one_obstacle(self) -> None:
        # A plus sign: 10 x 100 and 100 x 10 at the origin. From (0, -100) the corner
        # (50, -5) of the north-south bar is in sight past the east-west bar's end.
        plus = [box("H", 0.0, 0.0, 10.0, 100.0), box("V", 0.0, 0.0, 100.0, 10.0)]
        length, path = shortest_path(plus, [[0.0, -100.0], [0.0, 100.0]], 0.0)
        assert length == pytest.approx(2.0 * math.hypot(50.0, 95.0) + 10.0)
        assert np.abs(path[1:3]) == pytest.approx(np.array([[50.0, 5.0], [50.0, 5.0]]))

    def test_box_with_corners_inside_another(self) -> None:
        # B sticks out of A to the east; its west corners lie inside A (no turn there).
        a = box("A", 0.0, 0.0, 40.0, 40.0)
        b = box("B", 0.0, 25.0, 10.0, 30.0)  # east 10..40, north -5..5: corners inside A
        length, path = shortest_path([a, b], [[-100.0, 0.0], [100.0, 0.0]], 0.0)
        assert length == pytest.approx(2.0 * math.hypot(80.0, 20.0) + 40.0)
        assert path_clearance_m([a, b], path) >= -1e-9

    def test_waypoint_within_the_grow_is_allowed(self) -> None:
        # W is 5 m south of the box, inside its 15 m grown polygon: the leg ends there
        # straight; for that segment the polygon shrinks to put W on its boundary.
        b = box("B", 0.0, 0.0, 20.0, 20.0)
        length, path = shortest_path([b], [[-100.0, 0.0], [-15.0, 0.0]], 15.0)
        assert length == pytest.approx(85.0)
        assert path.tolist() == [[-100.0, 0.0], [-15.0, 0.0]]
        # Onwards to the far side: never straight through the box; W's segments keep W's
        # own 5 m, the rest the full 15 m.
        length, path = shortest_path([b], [[-100.0, 0.0], [-15.0, 0.0], [100.0, 0.0]], 15.0)
        assert math.isfinite(length) and length > 85.0 + 115.0
        assert path_clearance_m([b], path) >= 5.0 - 1e-6
        assert path_clearance_m([b], path[2:]) >= 15.0 - 1e-6
        # With four sides: W -> (-25, -25) -> (25, -25) -> (100, 0), the exit restricted to a
        # polygon vertex (a valid path, not the shortest of all exits).
        length, path = shortest_path([b], [[-15.0, 0.0], [100.0, 0.0]], 15.0, circle_sides=4)
        assert np.abs(path[1:3]) == pytest.approx(np.array([[25.0, 25.0], [25.0, 25.0]]))
        assert length == pytest.approx(math.hypot(10.0, 25.0) + 50.0 + math.hypot(75.0, 25.0))

    def test_waypoint_inside_the_footprint_ignores_that_obstacle(self) -> None:
        b = box("B", 0.0, 0.0, 20.0, 20.0)
        length, _ = shortest_path([b], [[-5.0, 0.0], [100.0, 0.0]], 15.0)
        assert length == pytest.approx(105.0)

    def test_path_passes_through_every_point_in_order(self) -> None:
        obstacles: list[Obstacle] = [
            box("B", 100.0, 0.0, 20.0, 20.0),
            Cylinder("C", (100.0, 200.0), 10.0, 100.0),
        ]
        pts = np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 200.0], [0.0, 200.0]])
        length, path = shortest_path(obstacles, pts, 15.0)
        assert length == pytest.approx(polyline_m(path))
        hits = [int(np.flatnonzero((path == p).all(axis=1))[0]) for p in pts]
        assert hits == sorted(hits) and hits[0] == 0 and hits[-1] == len(path) - 1
        assert path_clearance_m(obstacles, path) >= 15.0 - 1e-6

    def test_bad_points(self) -> None:
        with pytest.raises(ValueError, match="points_ne"):
            shortest_path([], np.zeros((0, 2)), 1.0)
        with pytest.raises(ValueError, match="points_ne"):
            shortest_path([], [[0.0, 0.0, 0.0]], 1.0)
        with pytest.raises(ValueError, match="finite"):
            shortest_path([], [[0.0, math.nan]], 1.0)

    def test_sixty_obstacles_four_points_is_fast(self) -> None:
        rng = np.random.default_rng(7)
        obstacles: list[Obstacle] = [
            Cylinder(f"C{i}", tuple(rng.uniform(0, 900, 2)), rng.uniform(3, 12), 100.0)
            for i in range(30)
        ]
        obstacles += [
            Box(
                f"B{i}",
                tuple(rng.uniform(0, 900, 2)),
                tuple(rng.uniform(8, 30, 2)),
                rng.uniform(0, math.pi),
                100.0,
            )
            for i in range(30)
        ]
        pts = np.array([[-60.0, -60.0], [450.0, 960.0], [960.0, 960.0], [960.0, -60.0]])
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            length, path = shortest_path(obstacles, pts, 15.0)
            best = min(best, time.perf_counter() - t0)
        assert math.isfinite(length)
        assert path_clearance_m(obstacles, path) >= 15.0 - 1e-6
        assert best < 0.5


# -- property against the oracle -------------------------------------------------------------


@st.composite
def obstacle_fields(draw: st.DrawFn) -> list[Obstacle]:
    out: list[Obstacle] = []
    coord = st.floats(0.0, 200.0)
    for i in range(draw(st.integers(1, 4))):
        centre = (draw(coord), draw(coord))
        if draw(st.booleans()):
            size = (draw(st.floats(4.0, 60.0)), draw(st.floats(4.0, 60.0)))
            out.append(Box(f"B{i}", centre, size, draw(st.floats(0.0, math.pi)), 100.0))
        else:
            out.append(Cylinder(f"C{i}", centre, draw(st.floats(2.0, 25.0)), 100.0))
    return out


def check_against_oracle(obstacles: list[Obstacle], pts: np.ndarray, grow_m: float) -> float:
    """inner <= ours <= outer and the no-path cases agree; our path is valid. Returns ours."""
    outer = unary_union([shapely_footprint(o, grow_m, outer=True) for o in obstacles])
    # Points inside a polygon follow our own rule (shrink it), which the oracle lacks.
    assume(all(outer.distance(Point(p)) > 1e-3 for p in pts))
    assume(all(np.hypot(*(pts[i + 1] - pts[i])) > 1e-3 for i in range(len(pts) - 1)))
    lower = oracle_length(obstacles, pts, grow_m, outer=False)
    upper = oracle_length(obstacles, pts, grow_m, outer=True)
    length, path = shortest_path(obstacles, pts, grow_m)
    # Float rounding only: the bracket itself is exact.
    tol = 1e-6 * (1.0 + length if math.isfinite(length) else 1.0)
    if math.isinf(lower):
        assert math.isinf(length)
    if math.isfinite(upper):
        assert math.isfinite(length)
        assert length <= upper + tol
    if math.isfinite(length):
        assert length >= lower - tol
        assert length == pytest.approx(polyline_m(path))
        assert path[0] == pytest.approx(pts[0]) and path[-1] == pytest.approx(pts[-1])
        assert path_clearance_m(obstacles, path) >= grow_m - 1e-6
        assert is_solvable(obstacles, pts, grow_m)
    else:
        assert path.shape == (0, 2)
        assert not is_solvable(obstacles, pts, grow_m)
    return length


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    obstacles=obstacle_fields(),
    start=st.tuples(st.floats(-60.0, 0.0), st.floats(-60.0, 260.0)),
    middle=st.lists(st.tuples(st.floats(-60.0, 260.0), st.floats(-60.0, 260.0)), max_size=1),
    final=st.tuples(st.floats(200.0, 260.0), st.floats(-60.0, 260.0)),
    grow_m=st.floats(0.5, 15.0),
)
def test_brackets_the_shapely_networkx_oracle(
    obstacles: list[Obstacle],
    start: tuple[float, float],
    middle: list[tuple[float, float]],
    final: tuple[float, float],
    grow_m: float,
) -> None:
    # The start south of the field, the final waypoint north of it: the line crosses it.
    check_against_oracle(obstacles, np.array([start, *middle, final]), grow_m)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    half_m=st.floats(30.0, 60.0),
    gap_m=st.floats(0.0, 40.0),
    gap_at=st.floats(-0.5, 0.5),
    wall=st.sampled_from(["N", "S", "E", "W"]),
    others=obstacle_fields(),
    inside=st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0)),
    grow_m=st.floats(0.5, 15.0),
)
def test_brackets_the_oracle_around_enclosures(
    half_m: float,
    gap_m: float,
    gap_at: float,
    wall: str,
    others: list[Obstacle],
    inside: tuple[float, float],
    grow_m: float,
) -> None:
    # A ring of four 6 m thick walls round (100, 100), one with a gap: open or shut depending
    # on the gap, the grow and the polygon approximation. The goal is inside the ring.
    # A gap of exactly twice the grow leaves the two grown wall ends touching: the
    # zero-width seam of the module's documented limitation, which our graph passes and the
    # oracle's union closes (found by hypothesis at gap 28 m, grow 14 m).
    assume(gap_m == 0.0 or abs(gap_m - 2.0 * grow_m) > 1e-9 * (1.0 + gap_m))
    t = 6.0
    walls: list[Obstacle] = []
    for name in "NSEW":
        along = 2.0 * half_m + t  # overlapping at the corners
        n_c, e_c = {"N": (half_m, 0.0), "S": (-half_m, 0.0), "E": (0.0, half_m),
                    "W": (0.0, -half_m)}[name]  # fmt: skip
        size = (t, along) if name in "NS" else (along, t)
        if name != wall or gap_m == 0.0:
            walls.append(box(name, 100.0 + n_c, 100.0 + e_c, *size))
            continue
        # Split this wall at gap_at (fraction of its length) with a gap_m opening.
        centre = gap_at * (along - gap_m - 2.0)
        lo, hi = -along / 2.0, along / 2.0
        for k, (a, b) in enumerate(((lo, centre - gap_m / 2.0), (centre + gap_m / 2.0, hi))):
            mid, length = (a + b) / 2.0, b - a
            if name in "NS":
                walls.append(box(f"{name}{k}", 100.0 + n_c, 100.0 + mid, t, length))
            else:
                walls.append(box(f"{name}{k}", 100.0 + mid, 100.0 + e_c, length, t))
    # The other obstacles stay outside the ring so the goal is not buried.
    far = [o for o in others if max(abs(o.center_ne[0] - 100), abs(o.center_ne[1] - 100)) > 100]
    pts = np.array([[-100.0, 100.0], [100.0 + inside[0], 100.0 + inside[1]]])
    check_against_oracle(walls + far, pts, grow_m)


def test_oracle_band_is_narrow_on_a_typical_field() -> None:
    # Not a vacuous bracket: on an open field inner and outer oracles differ by the polygon
    # approximation only (~2 % of the detour), and ours is inside.
    obstacles: list[Obstacle] = [
        Cylinder("C", (100.0, 0.0), 15.0, 100.0),
        box("B", 250.0, 10.0, 20.0, 40.0, 30.0),
    ]
    pts = np.array([[0.0, 0.0], [350.0, 0.0]])
    lower = oracle_length(obstacles, pts, 15.0, outer=False)
    upper = oracle_length(obstacles, pts, 15.0, outer=True)
    length, _ = shortest_path(obstacles, pts, 15.0)
    assert lower <= length <= upper
    assert upper - lower < 0.01 * lower
