import math
from types import SimpleNamespace
from typing import cast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.core.polar_map import (
    FloatArray,
    GridGeometry,
    LevelSpec,
    MapGeometry,
    PolarGeometry,
    PolarMapConfig,
)
from gcs_guidance.errors import InvalidInputError

MULTI = PolarGeometry()
GRID = GridGeometry(cell_m=16.0, radius_m=160.0)


def test_default_layout_is_the_papers() -> None:
    cfg = PolarMapConfig()
    assert [math.degrees(lv.sector_rad) for lv in cfg.levels] == [11.25, 22.5, 45.0]
    assert [lv.ring_m for lv in cfg.levels] == [8.0, 16.0, 32.0]
    assert cfg.radius_m >= 300.0
    assert MULTI.n_cells == 32 * 4 + 16 * 4 + 8 * 7


def test_locate_hand_cases() -> None:
    # Sector borders start at half a finest sector (5.625 deg) so straight ahead is inside
    # a cell: 5 m dead ahead is in level 0, ring 0, the last sector (-5.625..5.625 deg).
    assert MULTI.locate([5.0, 0.0]) == MULTI.cell_index(0, 0, 31)
    # 5 m at bearing +10 deg: sector 0 (5.625..16.875 deg).
    p10 = 5.0 * np.array([math.cos(math.radians(10)), math.sin(math.radians(10))])
    assert MULTI.locate(p10) == MULTI.cell_index(0, 0, 0)
    # 40 m at bearing 30 deg: level 1 (32-96 m), ring 0, sector 1 (28.125-50.625 deg).
    p = 40.0 * np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    assert MULTI.locate(p) == MULTI.cell_index(1, 0, 1)
    # 100 m behind: level 2 (96-320 m), ring 0, bearing 180 deg -> sector 3 (140.6-185.6).
    assert MULTI.locate([-100.0, 0.0]) == MULTI.cell_index(2, 0, 3)
    assert MULTI.locate([0.0, 400.0]) == -1


def test_centres_locate_to_their_cells() -> None:
    for geo in (MULTI, GRID):
        assert np.array_equal(geo.locate(geo.centres_xy), np.arange(geo.n_cells))


def _edges(geo: PolarGeometry | GridGeometry) -> set[tuple[int, int]]:
    return set(zip(geo.edge_u.tolist(), geo.edge_v.tolist(), strict=True))


configs = st.builds(
    lambda fine, levels, ring, rings: PolarMapConfig(
        levels=tuple(
            LevelSpec(2 * math.pi / (fine // 2**k), ring * 2**k, rings) for k in range(levels)
        )
    ),
    st.sampled_from([16, 32]),
    st.integers(1, 3),
    st.floats(2.0, 20.0),
    st.integers(1, 4),
)


@settings(max_examples=25, deadline=None)
@given(configs)
def test_links_are_symmetric(cfg: PolarMapConfig) -> None:
    geo = PolarGeometry(cfg)
    edges = _edges(geo)
    assert all((v, u) in edges for u, v in edges)
    assert all(u != v for u, v in edges)


def test_cross_level_links() -> None:
    lv0_outer = MULTI.cell_index(0, 3, np.arange(32))
    edges = _edges(MULTI)
    for s in range(32):
        coarse = {v for u, v in edges if u == lv0_outer[s] and MULTI.cell_level[v] == 1}
        # The coarse cell it lies against, and the one whose corner it touches.
        own = int(MULTI.cell_index(1, 0, s // 2))
        corner = int(MULTI.cell_index(1, 0, (s - 1) // 2 if s % 2 == 0 else (s + 1) // 2))
        assert coarse == {own, corner}
    for k in range(16):
        c = int(MULTI.cell_index(1, 0, k))
        fine = {v for u, v in edges if u == c and MULTI.cell_level[v] == 0}
        overlapping = {
            v
            for v in fine
            if MULTI.cell_b0[v] >= MULTI.cell_b0[c] - 1e-9
            and MULTI.cell_b1[v] <= MULTI.cell_b1[c] + 1e-9
        }
        assert len(overlapping) == 2  # each coarse cell borders two finer ones
        assert len(fine) == 4  # plus the two touching its corners


def test_eight_way_inside_a_level_wraps_in_azimuth() -> None:
    edges = _edges(MULTI)
    c = int(MULTI.cell_index(0, 1, 0))
    nbrs = {v for u, v in edges if u == c}
    expected = {int(MULTI.cell_index(0, r, s)) for r in (0, 1, 2) for s in (31, 0, 1)} - {c}
    assert nbrs == expected
    # A cell of the outer level, wrapping the other way.
    c = int(MULTI.cell_index(2, 3, 7))
    nbrs = {v for u, v in edges if u == c}
    expected = {int(MULTI.cell_index(2, r, s)) for r in (2, 3, 4) for s in (6, 7, 0)} - {c}
    assert nbrs == expected


def test_start_links_only_forward() -> None:
    b0, b1 = MULTI.cell_b0[MULTI.start_cells], MULTI.cell_b1[MULTI.start_cells]
    wrapped = np.mod(np.stack([b0, b1]) + math.pi, 2 * math.pi) - math.pi
    assert np.all(np.abs(wrapped) <= math.pi / 2 + 1e-9)
    # Cells centred on 0, +-11.25, ..., +-78.75 deg: 15 of the 32 innermost cells.
    assert MULTI.start_cells.size == 15


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-330, 330), st.floats(-330, 330), st.floats(0.0, 25.0)),
        min_size=1,
        max_size=8,
    )
)
def test_occupancy_equals_brute_force(points: list[tuple[float, float, float]]) -> None:
    pts = np.array([p[:2] for p in points])
    rho = np.array([p[2] for p in points])
    for geo in (MULTI, GRID):
        brute = np.any(geo._distance(np.arange(geo.n_cells), pts) <= rho[None, :], axis=1)
        assert np.array_equal(geo.occupancy(pts, rho), brute)


def _dense_cells(geo: PolarGeometry | GridGeometry, a: np.ndarray, b: np.ndarray) -> set[int]:
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    cells = geo.locate(a + t * (b - a))
    return set(cells[cells >= 0].tolist())


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-340, 340)] * 4))
def test_segment_cells_match_dense_sampling(coords: tuple[float, float, float, float]) -> None:
    # An irrational offset keeps hypothesis' favourite values (0, integers) off the cell
    # borders, where a point belongs to two cells and sampling and crossing disagree.
    a = np.array(coords[:2]) + [math.pi / 10, math.e / 10]
    b = np.array(coords[2:]) + [math.sqrt(2) / 10, math.sqrt(3) / 10]
    for geo in (MULTI, GRID):
        exact = set(geo.segments_cells(a, b).indices.tolist())
        sampled = _dense_cells(geo, a, b)
        # Every sampled cell is found; the exact set may add cells clipped between samples.
        assert sampled <= exact
        if exact - sampled:
            # Anything extra must really be touched: within a sample step of the segment.
            step = float(np.hypot(*(b - a))) / 4000
            extra = np.array(sorted(exact - sampled))
            seg_pts = a + np.linspace(0, 1, 4001)[:, None] * (b - a)
            d = geo._distance(extra, seg_pts).min(axis=1)
            assert np.all(d <= step + 1e-6)


def test_bad_configs_rejected() -> None:
    with pytest.raises(InvalidInputError, match="whole number"):
        PolarMapConfig(levels=(LevelSpec(math.radians(50), 8, 2),))
    with pytest.raises(InvalidInputError, match="align"):
        PolarMapConfig(
            levels=(LevelSpec(math.radians(45), 8, 2), LevelSpec(math.radians(30), 8, 2))
        )
    with pytest.raises(InvalidInputError, match="rings"):
        PolarMapConfig(levels=(LevelSpec(math.radians(45), 8, 0),))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, MULTI.n_cells - 1), st.floats(-340, 340), st.floats(-340, 340))
def test_point_to_cell_distance_matches_sampled_cell(cell: int, x: float, y: float) -> None:
    # Independent of the closed form: sample the annular sector finely.
    r = np.linspace(MULTI.cell_r0[cell], MULTI.cell_r1[cell], 120)
    b = np.linspace(MULTI.cell_b0[cell], MULTI.cell_b1[cell], 120)
    rr, bb = np.meshgrid(r, b)
    sampled = float(np.min(np.hypot(rr * np.cos(bb) - x, rr * np.sin(bb) - y)))
    exact = float(MULTI._distance(np.array([cell]), np.array([[x, y]]))[0, 0])
    step = max(float(r[1] - r[0]), float(MULTI.cell_r1[cell] * (b[1] - b[0])))
    assert exact <= sampled + 1e-9
    assert sampled <= exact + step


def test_covered_fraction_of_a_coarse_cell_by_hand() -> None:
    """A 15 m disk at the centre of an outer-level cell (45 deg, rings 96-128 m) covers
    pi 15^2 / (pi/8 (128^2 - 96^2)) = 0.251 of it; the lattice estimate is within 0.05."""
    geo = PolarGeometry()
    cell = int(geo.locate(np.array([[112.0, 0.0]]))[0])
    assert geo.cell_bound_m[cell] > 30.0
    span_rad = geo.cell_b1[cell] - geo.cell_b0[cell]
    area = span_rad / 2 * (geo.cell_r1[cell] ** 2 - geo.cell_r0[cell] ** 2)
    centre = geo.centres_xy[cell][None, :]
    frac = geo.covered_fraction(centre, np.array([15.0]), 30.0, 2.0, np.array([cell]))
    assert frac[0] == pytest.approx(math.pi * 15.0**2 / area, abs=0.05)
    far = geo.covered_fraction(centre + 500.0, np.array([15.0]), 30.0, 2.0, np.array([cell]))
    assert far[0] == 0.0


def test_coarse_rule_frees_a_far_cell_a_pole_only_grazes() -> None:
    from gcs_guidance.core.planner import Planner, PlannerConfig

    geo = PolarGeometry()
    cell = int(geo.locate(np.array([[112.0, 0.0]]))[0])
    # A pole point near the cell's outer corner: its disk overlaps the cell a little.
    corner = 127.0 * np.array([math.cos(geo.cell_b1[cell]), math.sin(geo.cell_b1[cell])])
    ob = SimpleNamespace(points_xy=corner[None, :], cov_xy=np.eye(2) * 1e-6)
    exact = Planner(geo, PlannerConfig(coarse_block_fraction=0.0)).occupancy([ob])
    lenient = Planner(geo, PlannerConfig(coarse_block_fraction=0.5)).occupancy([ob])
    assert exact[cell] and not lenient[cell]
    # Cells near the MAV keep the exact rule whatever the setting.
    near = np.flatnonzero(exact & (geo.cell_bound_m <= 30.0))
    assert np.all(lenient[near])


def test_grouped_occupancy_finds_the_same_cells() -> None:
    """``group_sizes`` (one group per obstacle) is a faster way to the same cells."""
    rng = np.random.default_rng(7)
    for geometry in (PolarGeometry(), GridGeometry(cell_m=8.0, radius_m=320.0)):
        for n_groups in (1, 3, 20):
            centres = rng.uniform(-330.0, 330.0, (n_groups, 2))
            sizes = rng.integers(1, 120, n_groups)
            pts = np.concatenate(
                [c + rng.normal(0.0, 6.0, (s, 2)) for c, s in zip(centres, sizes, strict=True)]
            )
            rho = np.repeat(rng.uniform(2.0, 25.0, n_groups), sizes)
            plain = geometry.occupancy(pts, rho)
            assert np.array_equal(geometry.occupancy(pts, rho, sizes), plain)


def test_geometries_of_one_layout_share_their_pair_table() -> None:
    assert PolarGeometry()._pair_table() is PolarGeometry()._pair_table()


def test_occupied_cells_crossed_counts_what_the_incidence_counts() -> None:
    rng = np.random.default_rng(4)
    for geometry in (PolarGeometry(), GridGeometry(cell_m=8.0, radius_m=320.0)):
        occ = np.zeros(geometry.n_cells, dtype=bool)
        occ[rng.choice(geometry.n_cells, geometry.n_cells // 5, replace=False)] = True
        for n in (0, 1, 7):
            a, b = rng.uniform(-330.0, 330.0, (n, 2)), rng.uniform(-330.0, 330.0, (n, 2))
            crossed = np.asarray(geometry.segments_cells(a, b).sum(axis=0)).ravel()
            want = int(np.count_nonzero((crossed > 0) & occ))
            assert geometry.occupied_cells_crossed(a, b, occ) == want


def test_covered_fraction_matches_the_ball_query_exactly() -> None:
    """The lattice runs of ``covered_fraction`` cover exactly the samples a k-d tree's ball
    query returns (the test the planner made before), including samples at distance r
    exactly, points far outside the lattice and radii of zero."""
    from scipy.spatial import cKDTree

    geo = PolarGeometry()
    rng = np.random.default_rng(7)
    for trial in range(300):
        p = int(rng.integers(1, 50))
        if trial % 2:
            # Lattice-aligned points and radii: many samples at distance r exactly.
            # numpy types an integer array times a float as floating[Any], not float64.
            pts = cast(FloatArray, rng.integers(-100, 100, (p, 2)) * 4.0 - 2.0)
            rho = cast(FloatArray, rng.integers(0, 10, p) * 4.0)
        else:
            pts = rng.uniform(-450.0, 450.0, (p, 2))
            rho = rng.uniform(0.0, 40.0, p)
        cells = rng.choice(geo.n_cells, int(rng.integers(1, 40)), replace=False)
        samples, owner = geo.coarse_samples(30.0, 4.0)
        sel = np.isin(owner, cells)
        expected = np.ones(cells.size)
        if np.any(sel):
            covered = np.zeros(int(sel.sum()), dtype=bool)
            for hit in cKDTree(samples[sel]).query_ball_point(pts, r=rho):
                covered[np.asarray(hit, dtype=np.int64)] = True
            total = np.bincount(owner[sel], minlength=geo.n_cells)[cells]
            cov = np.bincount(owner[sel][covered], minlength=geo.n_cells)[cells]
            has = total > 0
            expected[has] = cov[has] / total[has]
        got = geo.covered_fraction(pts, rho, 30.0, 4.0, cells)
        assert np.array_equal(got, expected), trial


@pytest.mark.parametrize(
    "geo",
    [PolarGeometry(), GridGeometry(cell_m=16.0, radius_m=160.0)],
    ids=["multires", "grid"],
)
def test_segments_clear_without_the_filter_is_the_same(geo: MapGeometry) -> None:
    """Few segments skip the bounding-circle filter of ``segments_clear``: the filter only
    clears segments the exact test clears, so both give the same answers, including for
    segments between cell centres, cell corners and the MAV."""
    rng = np.random.default_rng(11)
    pool = [np.zeros((1, 2)), geo.centres_xy, rng.uniform(-400.0, 400.0, (200, 2))]
    if isinstance(geo, PolarGeometry):
        pool.append(
            np.stack([geo.cell_r0 * np.cos(geo.cell_b0), geo.cell_r0 * np.sin(geo.cell_b0)], 1)
        )
    pts = np.concatenate(pool)
    for _ in range(60):
        occupied = rng.random(geo.n_cells) < rng.choice([0.02, 0.1, 0.3])
        a = pts[rng.integers(0, pts.shape[0], 100)]
        b = pts[rng.integers(0, pts.shape[0], 100)]
        filtered = geo.segments_clear(a, b, occupied)
        few = np.concatenate(
            [geo.segments_clear(a[k : k + 10], b[k : k + 10], occupied) for k in range(0, 100, 10)]
        )
        assert np.array_equal(filtered, few)


def test_covered_fraction_of_infinite_and_nan_radii() -> None:
    """As with the ball query: an infinite radius covers every sample, a NaN one none."""
    geo = PolarGeometry()
    cells = np.flatnonzero(geo.cell_bound_m > 30.0)
    at = np.array([[150.0, 0.0]])
    assert np.all(geo.covered_fraction(at, np.array([np.inf]), 30.0, 4.0, cells) == 1.0)
    with np.errstate(over="ignore"):  # 1e200 squared is inf, as in the ball query
        assert np.all(geo.covered_fraction(at, np.array([1e200]), 30.0, 4.0, cells) == 1.0)
    assert np.all(geo.covered_fraction(at, np.array([np.nan]), 30.0, 4.0, cells) == 0.0)
