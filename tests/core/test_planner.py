import itertools
import math
from dataclasses import replace
from types import SimpleNamespace

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.core.planner import Planner, PlannerConfig, risk_measure
from gcs_guidance.core.polar_map import GridGeometry, PolarGeometry
from gcs_guidance.errors import InvalidInputError

GEO = PolarGeometry()
PLANNER = Planner(GEO)
# Departure (2) everywhere: every occupied cell, coarse or not, is impassable and judged by
# any overlap (the default judges the coarse ones by their covered fraction, and may cross
# them at a price, departure (3)).
STRICT_CONFIG = PlannerConfig(coarse_block_fraction=0.0, coarse_occupied_cost=math.inf)
STRICT = Planner(GEO, STRICT_CONFIG)
SMALL_GRID = Planner(GridGeometry(cell_m=16.0, radius_m=160.0))


def blob(x: float, y: float, half_m: float = 5.0, sigma_m: float = 1.0) -> SimpleNamespace:
    """A square obstacle outline (points every metre) with isotropic sigma."""
    s = np.linspace(-half_m, half_m, int(2 * half_m) + 1)
    pts = np.concatenate(
        [
            np.stack([x + s, np.full_like(s, y - half_m)], 1),
            np.stack([x + s, np.full_like(s, y + half_m)], 1),
            np.stack([np.full_like(s, x - half_m), y + s], 1),
            np.stack([np.full_like(s, x + half_m), y + s], 1),
        ]
    )
    return SimpleNamespace(points_xy=pts, cov_xy=np.eye(2) * sigma_m**2)


def inflation(ob: SimpleNamespace, cfg: PlannerConfig | None = None) -> float:
    cfg = cfg or PlannerConfig()
    return cfg.safety_margin_m + cfg.k_sigma * math.sqrt(np.linalg.eigvalsh(ob.cov_xy)[-1])


def min_clearance(
    path: np.ndarray,
    obstacles: list[SimpleNamespace],
    radius_m: float,
    exact_only: Planner | None = None,
) -> float:
    """Smallest distance from the polyline (inside the map) to any obstacle point; with
    ``exact_only``, only where the polyline lies in that planner's exact (not coarse) cells."""
    pts = np.concatenate([ob.points_xy for ob in obstacles])
    best = math.inf
    for a, b in itertools.pairwise(path):
        t = np.linspace(0, 1, 2001)[:, None]
        samples = a + t * (b - a)
        samples = samples[np.hypot(samples[:, 0], samples[:, 1]) < radius_m]
        if exact_only is not None and samples.size:
            geo, cfg = exact_only.geometry, exact_only.config
            cells = geo.locate(samples)
            keep = cells >= 0
            keep[keep] = geo.cell_bound_m[cells[keep]] <= cfg.coarse_bound_m
            samples = samples[keep]
        if samples.size:
            d = np.hypot(
                samples[:, None, 0] - pts[None, :, 0], samples[:, None, 1] - pts[None, :, 1]
            )
            best = min(best, float(d.min()))
    return best


def test_risk_measure_hand_case() -> None:
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [30.0, 0.0]])
    rm = risk_measure(centres, np.array([True, False, False]))
    # d_max = 30: rm = (30 - 10) / 30 for the middle cell, 0 for the farthest, 1 occupied.
    assert np.allclose(rm, [1.0, 2.0 / 3.0, 0.0])
    assert np.allclose(risk_measure(centres, np.zeros(3, bool)), 0.0)


def test_no_obstacles_heads_straight_at_the_goal() -> None:
    for goal in ([500.0, 0.0], [100.0, 40.0], [250.0, -200.0]):
        res = PLANNER.plan([], goal)
        assert res.status == "ok"
        assert np.allclose(res.smoothed_xy, [[0.0, 0.0], goal])
        assert math.isclose(res.heading_rad, math.atan2(goal[1], goal[0]), abs_tol=1e-12)


@pytest.mark.parametrize(
    ("planner", "ahead_m"), [(PLANNER, 40.0), (PLANNER, 70.0), (STRICT, 150.0)]
)
def test_obstacle_dead_ahead_is_avoided(planner: Planner, ahead_m: float) -> None:
    ob = blob(ahead_m, 0.0)
    res = planner.plan([ob], [500.0, 0.0])
    assert res.status == "ok"
    assert abs(res.heading_rad) > math.radians(3)  # it leaves the straight line
    assert min_clearance(res.smoothed_xy, [ob], GEO.radius_m) > inflation(ob)
    assert min_clearance(res.path_xy, [ob], GEO.radius_m) > inflation(ob)


def test_a_small_far_obstacle_waits_for_the_finer_cells() -> None:
    """A 10 m box 150 m ahead covers a few percent of its 45 deg cell (80 m wide there):
    the default plan still heads straight on, where the strict one turns at once; 60 m on
    (90 m from the box, in the 22.5 deg cells, judged exactly) the default turns too."""
    far = PLANNER.plan([blob(150.0, 0.0)], [500.0, 0.0])
    assert far.status == "ok" and abs(far.heading_rad) < math.radians(1)
    assert not far.occupied[GEO.locate(np.array([150.0, 0.0]))]
    assert abs(STRICT.plan([blob(150.0, 0.0)], [500.0, 0.0]).heading_rad) > math.radians(3)
    near = PLANNER.plan([blob(90.0, 0.0)], [440.0, 0.0])
    assert near.status == "ok" and abs(near.heading_rad) > math.radians(3)
    assert min_clearance(near.smoothed_xy, [blob(90.0, 0.0)], GEO.radius_m, PLANNER) > inflation(
        blob(90.0, 0.0)
    )


def test_a_ring_of_far_coarse_cells_is_crossed() -> None:
    """Obstacles every 15 deg all round, 140 m out, hold every 45 deg cell between 128 and
    160 m: with departure (2) alone there is no path at all (the vehicle would circle), with
    (3) the plan goes ahead toward the goal through the cheapest of them."""
    ring = [
        blob(140.0 * math.cos(b), 140.0 * math.sin(b), 8.0)
        for b in np.radians(np.arange(-180, 180, 15))
    ]
    cfg = PlannerConfig(coarse_block_fraction=0.0)
    through = Planner(GEO, cfg).plan(ring, [600.0, 0.0], turn_radius_m=39.0)
    assert through.status == "ok"
    assert through.soft is not None and through.soft.any()
    assert abs(through.heading_rad) < math.radians(30)
    assert not through.impassable[through.cells].any()
    assert STRICT.plan(ring, [600.0, 0.0], turn_radius_m=39.0).status == "no_path"


def test_obstacle_off_to_the_side_leaves_the_straight_path() -> None:
    res = PLANNER.plan([blob(100.0, 60.0)], [500.0, 0.0])
    assert np.allclose(res.smoothed_xy, [[0.0, 0.0], [500.0, 0.0]])


def test_goal_at_the_mav_and_bad_goals() -> None:
    assert PLANNER.plan([], [0.0, 0.0]).status == "at_goal"
    with pytest.raises(InvalidInputError, match="goal"):
        PLANNER.plan([], [float("nan"), 0.0])
    with pytest.raises(InvalidInputError, match="goal"):
        PLANNER.plan([], [1.0, 2.0, 3.0])


def test_surrounded_gives_no_path_with_a_heading() -> None:
    ring = [blob(14 * math.cos(a), 14 * math.sin(a), 2.0) for a in np.linspace(0, 2 * math.pi, 12)]
    ring.append(blob(5.0, 30.0, 1.0))
    res = PLANNER.plan(ring, [500.0, 0.0])
    assert res.status == "no_path"
    assert math.isfinite(res.heading_rad)
    assert abs(res.heading_rad) <= math.pi / 2


obstacle_sets = st.lists(
    st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(1.0, 15.0), st.floats(0.2, 6)),
    min_size=1,
    max_size=6,
)
goals = st.tuples(st.floats(-700, 700), st.floats(-700, 700)).filter(lambda g: math.hypot(*g) > 5.0)


@settings(max_examples=60, deadline=None)
@given(obstacle_sets, goals)
def test_paths_never_enter_occupied_cells(
    obs: list[tuple[float, float, float, float]], goal: tuple[float, float]
) -> None:
    """No path enters an impassable cell; within the exact cells (all of them for the strict
    planner and the grid) it keeps every obstacle's inflation radius."""
    obstacles = [blob(x, y, h, s) for x, y, h, s in obs if math.hypot(x, y) > h + 20]
    for planner in (PLANNER, STRICT, SMALL_GRID):
        res = planner.plan(obstacles, goal)
        if res.status != "ok":
            continue
        geo = planner.geometry
        occ = res.impassable
        if planner is not PLANNER:
            assert res.soft is None or not res.soft.any()
        assert not occ[res.cells].any()
        for path in (res.path_xy, res.smoothed_xy):
            # From just past the MAV's own position: on a grid it sits on a cell corner.
            t = np.linspace(1e-6, 1, 1501)[:, None]
            for a, b in itertools.pairwise(path):
                cells = geo.locate(a + t * (b - a))
                assert not occ[cells[cells >= 0]].any()
        if obstacles:
            need = min(inflation(ob) for ob in obstacles)
            exact = PLANNER if planner is PLANNER else None
            assert min_clearance(res.smoothed_xy, obstacles, geo.radius_m, exact) > need - 1e-6


@settings(max_examples=40, deadline=None)
@given(goals.filter(lambda g: g[0] > 0.0))
def test_no_obstacles_smoothed_is_one_segment(goal: tuple[float, float]) -> None:
    res = PLANNER.plan([], goal)
    assert res.status == "ok"
    assert res.smoothed_xy.shape == (2, 2)
    assert np.allclose(res.smoothed_xy[-1], goal)


@settings(max_examples=40, deadline=None)
@given(goals)
def test_first_step_never_behind_the_wing(goal: tuple[float, float]) -> None:
    # A goal behind the MAV is reached by turning, not by a first leg backwards.
    res = PLANNER.plan([blob(60.0, 0.0)], goal)
    if res.status == "ok":
        assert abs(res.heading_rad) <= math.pi / 2 + 1e-9


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), goals)
def test_dijkstra_cost_equals_networkx_oracle(seed: int, goal: tuple[float, float]) -> None:
    """Random occupancy; the oracle rebuilds J(u, v) from the paper's formulas itself."""
    rng = np.random.default_rng(seed)
    occ = rng.random(GEO.n_cells) < 0.15
    occ[GEO.start_cells[:4]] = False
    cfg = PLANNER.config
    res = PLANNER.plan_on(occ, np.array(goal))
    c = GEO.centres_xy
    # Departure (3): occupied coarse cells are passable at a price, the others are not.
    soft = occ & (GEO.cell_bound_m > cfg.coarse_bound_m)
    hard = occ & ~soft
    # Risk by brute force.
    if occ.any():
        dmin = np.min(np.hypot(c[:, None, 0] - c[None, occ, 0], c[:, None, 1] - c[None, occ, 1]), 1)
        d_max = min(dmin.max(), cfg.risk_cap_m)  # the documented cap on the paper's d_max
        rm = np.where(occ, 1.0, np.clip((d_max - dmin) / d_max, 0.0, 1.0))
    else:
        rm = np.zeros(GEO.n_cells)
    graph = nx.DiGraph()
    for u, v, length in zip(GEO.edge_u, GEO.edge_v, GEO.edge_len_m, strict=True):
        crossed = GEO.segments_cells(c[u], c[v]).indices
        if not hard[crossed].any():
            price = cfg.coarse_occupied_cost if soft[crossed].any() else 0.0
            graph.add_edge(int(u), int(v), weight=rm[v] + cfg.w * length + price)
    for v in GEO.start_cells:
        if not hard[v]:
            graph.add_edge("S", int(v), weight=rm[v] + cfg.w * math.hypot(*c[v]))
    g = np.array(goal)
    gc = int(GEO.locate(g)) if math.hypot(*g) < GEO.radius_m else -1
    if gc >= 0 and not occ[gc]:
        graph.add_edge(gc, "G", weight=0.0)
    elif gc >= 0:
        for v in np.flatnonzero(~occ):
            pull = cfg.goal_pull * cfg.w  # the documented weight on the distance left
            graph.add_edge(int(v), "G", weight=pull * math.hypot(*(g - c[v])) + 1.0)
    else:
        gb = math.atan2(g[1], g[0])
        for v in GEO.outer_cells:
            off = abs((math.atan2(c[v, 1], c[v, 0]) - gb + math.pi) % (2 * math.pi) - math.pi)
            if not hard[v] and off <= cfg.goal_exit_half_angle_rad + 1e-9:
                graph.add_edge(int(v), "G", weight=cfg.w * math.hypot(*(g - c[v])))
    try:
        expected = nx.dijkstra_path_length(graph, "S", "G")
    except (nx.NetworkXNoPath, nx.NodeNotFound):
        assert res.status == "no_path"
        return
    assert res.status == "ok"
    assert math.isclose(res.cost, expected, rel_tol=1e-9, abs_tol=1e-9)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_graph_search_equals_networkx_on_random_weights(seed: int) -> None:
    """The CSR graph (built once, weights assigned through the stored order) searched by
    scipy gives the same distances as networkx on the same random edge weights."""
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(seed)
    g, n = GEO, GEO.n_cells
    rows = np.concatenate([g.edge_u, np.full(g.start_cells.size, n), np.arange(n)])
    cols = np.concatenate([g.edge_v, g.start_cells, np.full(n, n + 1)])
    weights = rng.uniform(0.01, 2.0, rows.size)
    planner = Planner(g)
    planner._graph.data[:] = weights[planner._order]
    dist = dijkstra(planner._graph, directed=True, indices=planner.start_node)
    oracle = nx.DiGraph()
    oracle.add_weighted_edges_from(zip(rows.tolist(), cols.tolist(), weights.tolist(), strict=True))
    expected = nx.single_source_dijkstra_path_length(oracle, planner.start_node)
    for node, d in expected.items():
        assert math.isclose(dist[node], d, rel_tol=1e-9)
    assert np.isfinite(dist).sum() == len(expected)


def test_auto_rejoin_path_by_hand() -> None:
    from gcs_guidance.core.guidance import auto_rejoin_path_xy, turn_radius_m

    # 13 m/s at 30 deg bank: R = 169 / (9.80665 tan 30 deg) = 29.85 m.
    assert turn_radius_m(13.0, math.radians(30.0)) == pytest.approx(29.85, abs=0.01)
    r = 30.0
    ahead = auto_rejoin_path_xy((100.0, 0.0), r)
    assert ahead.tolist() == [[0.0, 0.0], [100.0, 0.0]]
    # A goal on the right-turn circle (centre (0, R)) is reached by a quarter turn: the arc
    # ends at (R, R) heading 90 deg, pointing straight at a goal further along y.
    path = auto_rejoin_path_xy((r, 3 * r), r, step_rad=0.01)
    assert np.hypot(*(path[-2] - [r, r])) < 0.5
    assert np.allclose(np.hypot(path[:-1, 0], path[:-1, 1] - r), r)
    left = auto_rejoin_path_xy((r, -3 * r), r, step_rad=0.01)
    assert np.allclose(left[:, 1], -path[:, 1]) and np.allclose(left[:, 0], path[:, 0])
    assert auto_rejoin_path_xy((0.0, 40.0), r).shape == (0, 2)  # inside the turn circle


def test_turn_keepout_cells_are_never_entered() -> None:
    geo = PolarGeometry()
    planner = Planner(geo)
    r = 40.0
    goal = np.array([-200.0, 0.0])  # straight behind: the plan must turn round
    res = planner.plan([], goal, turn_radius_m=r)
    assert res.status == "ok" and not res.occupied.any()  # the keep-out is not an obstacle
    keep = planner.turn_keepout(r, goal)
    assert keep.any() and not np.isin(res.cells, np.flatnonzero(keep)).any()
    # Without a radius the planner may turn on the spot, through those cells.
    free = planner.plan([], goal)
    assert np.isin(free.cells, np.flatnonzero(keep)).any()


def test_goal_in_an_occupied_coarse_cell_still_draws_the_plan_toward_it() -> None:
    """The goal 150 m ahead is clear, but an obstacle 39 m to its left shares its 45 deg
    cell. With the plain length weight the plan 'as close as it safely can' ends 4 m ahead
    of the MAV (the risk charged per cell outweighs 146 m still to go), a point a fixed
    wing can only circle; ``goal_pull`` makes it end in the free cell nearest the goal."""
    bearing = math.radians(-15.0)
    obs = [blob(150.0 * math.cos(bearing), 150.0 * math.sin(bearing))]
    goal = np.array([150.0, 0.0])
    # Every cell judged by any overlap, so the goal's own cell counts as occupied.
    plain = Planner(GEO, replace(STRICT_CONFIG, goal_pull=1.0)).plan(obs, goal, turn_radius_m=39.0)
    pulled = STRICT.plan(obs, goal, turn_radius_m=39.0)
    assert plain.occupied[GEO.locate(goal)] and pulled.occupied[GEO.locate(goal)]
    assert plain.status == pulled.status == "ok"
    assert np.hypot(*(plain.smoothed_xy[-1] - goal)) > 140.0
    assert np.hypot(*(pulled.smoothed_xy[-1] - goal)) < 70.0
    assert min_clearance(pulled.smoothed_xy, obs, GEO.radius_m) >= inflation(obs[0])


def test_row_flags_match_the_sparse_products() -> None:
    """The gathered OR per edge (``Planner._row_flags``) flags exactly the edges and first
    steps whose crossed cells a sparse product over the incidence finds occupied."""
    rng = np.random.default_rng(3)
    for geo in (PolarGeometry(), GridGeometry(cell_m=16.0, radius_m=160.0)):
        planner = Planner(geo)
        assert planner._crossed_reduce
        for _ in range(20):
            hard = rng.random(geo.n_cells) < 0.1
            soft = rng.random(geo.n_cells) < 0.1
            fast = planner._row_flags(hard, soft)
            planner._crossed_reduce = False
            slow = planner._row_flags(hard, soft)
            planner._crossed_reduce = True
            assert np.array_equal(fast, slow)
            by_matrix = (planner._crossed @ hard.astype(np.float64)) > 0.0
            assert np.array_equal((fast & 1) > 0, by_matrix)


def test_no_path_holds_the_preferred_side_only_among_near_best_headings() -> None:
    # A ring of blobs round the MAV, symmetric about its nose: no path, and the least-risk
    # cells on the two sides are mirror images. The paper's heading (hold 0) ignores the
    # preference; with a hold of 2 m the side asked for is kept, either way.
    ring = [blob(14 * math.cos(a), 14 * math.sin(a), 2.0) for a in np.linspace(0, 2 * math.pi, 12)]
    paper = PLANNER.plan(ring, [500.0, 0.0])
    assert paper.status == "no_path"
    held = Planner(GEO, PlannerConfig(least_risk_hold_m=2.0))
    right = held.plan(ring, [500.0, 0.0], prefer_heading_rad=1.2)
    left = held.plan(ring, [500.0, 0.0], prefer_heading_rad=-1.2)
    assert right.status == left.status == "no_path"
    assert right.heading_rad > 0.0 > left.heading_rad
    assert right.heading_rad == pytest.approx(-left.heading_rad, abs=1e-9)
    for prefer in (1.2, -1.2):
        res = PLANNER.plan(ring, [500.0, 0.0], prefer_heading_rad=prefer)
        assert res.heading_rad == paper.heading_rad
    # A blob closing in on the right: the start cells (4 m out) on the right are now 3.3 m
    # or more nearer an obstacle than the best on the left, so the hold gives the right up.
    closed = [*ring, blob(2.0, 7.0, 1.5)]
    assert held.plan(closed, [500.0, 0.0], prefer_heading_rad=1.2).heading_rad < 0.0
