"""Body-frame maps: the multi-resolution polar map of Section II-C (Fig. 2) and two baselines.

All maps live in the horizontal plane of the unrolled body frame (x along the heading, y to
the right, metres), centred on the MAV. A map is a fixed *geometry* (cells, neighbour graph,
which cells a straight segment crosses) built once; per planning cycle only the occupancy
and the edge weights change (see ``planner``).

Cells are numbered 0..N-1. Polar maps number level by level from the centre outwards, ring
by ring, sector by sector; sector k of a level spans bearings offset + [k, k+1) x its sector
angle (bearing 0 = straight ahead, positive to the right; the offset defaults to half a
finest sector so that straight ahead is never on a border).

Default multi-resolution layout (``PolarMapConfig()``), reaching 320 m >= 300 m:

==========  ============  ==========  =====  =============
level       sector angle  ring width  rings  radial span
==========  ============  ==========  =====  =============
0 (finest)  11.25 deg      8 m         4      0 - 32 m
1           22.5 deg      16 m         4      32 - 96 m
2           45 deg        32 m         7      96 - 320 m
==========  ============  ==========  =====  =============

Why these ring counts: the finest level covers one turn radius of the paper's MAV
(13 m/s at 30 deg bank: V^2 / (g tan 30 deg) = 30 m), where the next manoeuvre happens and
the sweet-spot model is most accurate (sigma_r < 1 m). The middle level reaches 96 m, about
7 s of flight, the horizon within which an avoidance turn must start. The coarse level then
takes the map past the camera's 300 m maximum range (the scenario default), so every
detection lands in a cell and the goal direction is planned beyond what is seen. This is
248 cells against 1280 for the finest polar resolution over the same radius.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.errors import InvalidInputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_TWO_PI = 2.0 * math.pi
# Sub-intervals of a segment shorter than this (parameter units) are crossing points, not
# stretches inside a cell; ignoring them makes a diagonal move through a shared corner
# touch only its two end cells.
_T_EPS = 1e-9
# Up to this many (cell, point) pairs occupancy tests pairs directly; larger maps paint
# bounding rectangles first (cost O(points + cells) instead of O(points x cells)).
_PAIRWISE_MAX = 60_000
# Above this many points, ``occupancy`` with ``group_sizes`` looks at each group's nearby
# cells only; below it the plain pairwise test is as fast.
_GROUPED_MIN_POINTS = 48
# Pair tables (``MapGeometry._pair_table``) by cell layout: every engine on the default map
# (one per vehicle) shares one, built once per process (0.3 s, 2 MB), read-only.
_PAIR_TABLES: dict[object, NDArray[np.uint8]] = {}
# Up to this many segments ``segments_clear`` runs its exact test on every one, without the
# bounding-circle filter first.
_EXACT_ONLY_MAX_SEGMENTS = 24
# Perpendicular step used to find the cells on both sides of a segment lying on a border.
_NUDGE_M = 1e-6
# Maps with at most this many cells precompute the cells crossed by every centre-to-centre
# segment (31k segments and 2 MB for the default 248-cell map; 1280 cells would need 260 MB).
_PAIR_TABLE_MAX_CELLS = 400


@dataclass(frozen=True, slots=True)
class LevelSpec:
    """One resolution level: sector angle (rad), ring width (m) and number of rings."""

    sector_rad: float
    ring_m: float
    rings: int

    @property
    def sectors(self) -> int:
        return round(_TWO_PI / self.sector_rad)


@dataclass(frozen=True, slots=True)
class PolarMapConfig:
    """Levels from the centre outwards. Defaults: the paper's Section IV values (see module)."""

    levels: tuple[LevelSpec, ...] = (
        LevelSpec(math.radians(11.25), 8.0, 4),
        LevelSpec(math.radians(22.5), 16.0, 4),
        LevelSpec(math.radians(45.0), 32.0, 7),
    )
    forward_sector_rad: float = math.radians(90.0)
    # Bearing of the first sector border; None = half a finest sector, so that straight
    # ahead lies inside a cell at every level rather than on a border (sector borders of
    # all levels are finest-level borders, so no offset can centre every level on 0).
    bearing_offset_rad: float | None = None

    def __post_init__(self) -> None:
        if not self.levels:
            raise InvalidInputError("PolarMapConfig.levels: at least one level is needed")
        finest = self.levels[0].sectors
        for idx, lvl in enumerate(self.levels):
            n = _TWO_PI / lvl.sector_rad
            if not (lvl.sector_rad > 0 and abs(n - round(n)) < 1e-6 and round(n) >= 4):
                raise InvalidInputError(
                    f"PolarMapConfig.levels[{idx}].sector_rad: 360 deg must hold a whole number"
                    f" (>= 4) of sectors, got {math.degrees(lvl.sector_rad):.4g} deg"
                )
            if finest % lvl.sectors != 0:
                raise InvalidInputError(
                    f"PolarMapConfig.levels[{idx}].sector_rad: sector borders must align with"
                    " the finest level (its sector count must divide the finest one's)"
                )
            if not (lvl.ring_m > 0 and math.isfinite(lvl.ring_m)) or lvl.rings < 1:
                raise InvalidInputError(
                    f"PolarMapConfig.levels[{idx}]: need ring_m > 0 and rings >= 1, got"
                    f" {lvl.ring_m}, {lvl.rings}"
                )
        if finest % 2:
            raise InvalidInputError("PolarMapConfig: the finest level needs an even sector count")
        if not 0.0 < self.forward_sector_rad <= math.pi:
            raise InvalidInputError("PolarMapConfig.forward_sector_rad must be in (0, 180] deg")

    @property
    def radius_m(self) -> float:
        return float(sum(lvl.ring_m * lvl.rings for lvl in self.levels))

    @staticmethod
    def uniform(sector_rad: float, ring_m: float, radius_m: float) -> PolarMapConfig:
        """A single-level polar map of the given resolution reaching at least ``radius_m``."""
        return PolarMapConfig(levels=(LevelSpec(sector_rad, ring_m, math.ceil(radius_m / ring_m)),))


def _segment_arrays(a_xy: ArrayLike, b_xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Segment ends as two (S, 2) float arrays (one end may be a single point)."""
    a = np.atleast_2d(np.asarray(a_xy, dtype=np.float64))
    b = np.atleast_2d(np.asarray(b_xy, dtype=np.float64))
    if a.shape != b.shape:
        # np.broadcast_to on the single point: np.broadcast_arrays costs several times more.
        if b.shape[0] == 1:
            b = np.broadcast_to(b, a.shape)
        elif a.shape[0] == 1:
            a = np.broadcast_to(a, b.shape)
        else:
            a, b = np.broadcast_arrays(a, b)
    return a, b


def _segment_params(a: FloatArray, d: FloatArray, roots: FloatArray) -> FloatArray:
    """Sorted crossing parameters in [0, 1] with 0 and 1 added; invalid roots are NaN."""
    s, width = roots.shape
    out = np.empty((s, width + 2))
    out[:, 0] = 0.0
    out[:, 1] = 1.0
    inside = (roots > 0.0) & (roots < 1.0)
    np.copyto(out[:, 2:], roots, where=inside)
    out[:, 2:][~inside] = np.nan
    out.sort(axis=1)
    return out


@dataclass(frozen=True, slots=True)
class _CoarseLattice:
    """The sample lattice of ``MapGeometry.coarse_samples``: ``axis`` (L,) gives both
    coordinates (lattice point (i, j) sits at (axis[i], axis[j])). ``samples_xy`` and
    ``samples_cell`` are the samples in lattice order; ``key`` (S,) is each sample's
    i * (L + 1) + j, grouped by cell (cell c's keys are ``key[ptr[c]:ptr[c + 1]]``), and
    ``total`` (n_cells,) the samples per cell."""

    axis: FloatArray
    spacing_m: float
    samples_xy: FloatArray
    samples_cell: IntArray
    key: IntArray
    ptr: IntArray
    total: IntArray
    # ``axis`` with two guard columns on each side (padded[k + 2] is column k), so the end
    # tests of ``runs`` never index out of the lattice.
    padded: FloatArray

    @property
    def width(self) -> int:
        """Stride of a lattice row in ``key``: one more than the columns, so a run's end
        + 1 never reaches the next row."""
        return int(self.axis.shape[0]) + 1

    def runs(self, pts: FloatArray, rho: FloatArray) -> tuple[IntArray, IntArray]:
        """The lattice points within ``rho`` (P,) of each point (P, 2) by the float test
        (x - px)^2 + (y - py)^2 <= rho^2, the one a k-d tree's ball query makes, as runs of
        keys [start, end] (each within one row).

        Per point and lattice row the covered columns are one run: |y - py| falls then rises
        along a row, and rounding keeps that order. The run's ends come from the circle's
        chord and are then settled by the float test itself on the columns next to them
        (the chord is off by far less than one column), so the runs hold exactly the points
        the ball query returns."""
        ax, s, pad = self.axis, self.spacing_m, self.padded
        n = ax.shape[0]
        x0 = float(ax[0])
        px, py = pts[:, 0], pts[:, 1]
        i0 = np.fmax(np.floor((px - rho - x0) / s) - 1.0, 0.0).astype(np.int64)
        i1 = np.fmin(np.ceil((px + rho - x0) / s) + 1.0, n - 1.0).astype(np.int64)
        rows = np.maximum(i1 - i0 + 1, 0)
        total = int(rows.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        owner = np.repeat(np.arange(pts.shape[0]), rows)
        first = np.cumsum(rows) - rows
        i = np.repeat(i0 - first, rows) + np.arange(total)
        qy, rr = py[owner], (rho * rho)[owner]
        dx = ax[i] - px[owner]
        dd = dx * dx
        half = np.sqrt(np.maximum(rr - dd, 0.0)) / s
        c = (qy - x0) / s
        # Clipped as floats before the cast: fmin / fmax also send an infinite radius to the
        # lattice's edges and a NaN one to column -1 (where its float tests all fail).
        lo = np.fmin(np.fmax(np.ceil(c - half), -1.0), n).astype(np.int64)
        hi = np.fmin(np.fmax(np.floor(c + half), -1.0), n).astype(np.int64)
        # The float test on the columns on either side of both estimated ends at once.
        dy = pad[np.stack([lo + 1, lo + 2, hi + 3, hi + 2])] - qy
        hit = dd + dy * dy <= rr
        lo = np.where(hit[0], lo - 1, np.where(hit[1], lo, lo + 1))
        hi = np.where(hit[2], hi + 1, np.where(hit[3], hi, hi - 1))
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, n - 1)
        run = lo <= hi
        base = i[run] * self.width
        return base + lo[run], base + hi[run]

    def covered_counts(self, pts: FloatArray, rho: FloatArray, cells: IntArray) -> IntArray:
        """How many samples of each of ``cells`` lie within ``rho`` of some point (see
        ``runs``): each sample key is looked up among the runs sorted by start, and is
        covered when the farthest end of the runs starting at or before it reaches it."""
        count = self.total[cells]
        first = np.cumsum(count) - count
        n_keys = int(count.sum())
        out = np.zeros(cells.shape[0], dtype=np.int64)
        start, end = self.runs(pts, rho)
        if n_keys == 0 or start.size == 0:
            return out
        keys = self.key[np.repeat(self.ptr[cells] - first, count) + np.arange(n_keys)]
        order = np.argsort(start)
        reach = np.maximum.accumulate(end[order])
        at = np.searchsorted(start[order], keys, side="right") - 1
        covered = (at >= 0) & (reach[np.maximum(at, 0)] >= keys)
        csum = np.concatenate([[0], np.cumsum(covered)])
        return np.asarray(csum[first + count] - csum[first], dtype=np.int64)


class MapGeometry:
    """A fixed cell decomposition of the body-frame disk with its neighbour graph.

    Attributes (all read-only after construction):
    - ``centres_xy`` (N, 2): cell centres, metres, unrolled body frame.
    - ``edge_u``, ``edge_v``, ``edge_len_m`` (E,): directed cell-to-cell edges (both directions
      stored), sorted by ``edge_u``.
    - ``edge_cells``: CSR (E x N) incidence of the cells each edge's straight segment crosses
      (end cells included), so an edge is blocked when any of them is occupied.
    - ``start_cells``: cells linked to the MAV's position; ``outer_cells``: the outermost ring.
    """

    kind: str = "abstract"
    # Grid neighbours share a side or a corner, so their centre-to-centre segment never
    # enters a third cell; polar cells are curved and need the general computation.
    _edges_cross_only_end_cells: bool = False
    centres_xy: FloatArray
    radius_m: float
    start_cells: IntArray
    outer_cells: IntArray
    edge_u: IntArray
    edge_v: IntArray
    edge_len_m: FloatArray
    edge_cells: sp.csr_matrix
    cell_bound_m: FloatArray

    @functools.cached_property
    def _bound_sq(self) -> FloatArray:
        """``cell_bound_m ** 2``, computed once."""
        return self.cell_bound_m**2

    @property
    def n_cells(self) -> int:
        return int(self.centres_xy.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edge_u.shape[0])

    # -- per-geometry primitives ----------------------------------------------------------
    def locate(self, xy: ArrayLike) -> IntArray:
        """Cell index of each point (..., 2); -1 outside the map."""
        raise NotImplementedError

    def _crossing_roots(self, a: FloatArray, d: FloatArray) -> FloatArray:
        """Parameters t of segment a + t d where it crosses a cell border, shape (S, T)."""
        raise NotImplementedError

    def _candidates(self, points_xy: FloatArray, inflate_m: FloatArray) -> BoolArray:
        """Superset of the cells within ``inflate_m`` of some point (bounding rectangles)."""
        raise NotImplementedError

    def _pair_distance(
        self,
        cells: IntArray,
        px: FloatArray,
        py: FloatArray,
        polar: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """Exact distance from point (px, py) to the area of ``cells``, elementwise with
        broadcasting. ``polar``: (hypot(px, py), arctan2(py, px)) when the caller has them
        (maps that need them use them; the same floats as computing them here)."""
        raise NotImplementedError

    def _distance(self, cells: IntArray, points_xy: FloatArray) -> FloatArray:
        """Exact distance (len(cells), P) from each point to each cell's area."""
        return self._pair_distance(
            np.asarray(cells)[:, None], points_xy[None, :, 0], points_xy[None, :, 1]
        )

    # -- shared algorithms ----------------------------------------------------------------
    def occupancy(
        self,
        points_xy: ArrayLike,
        inflate_m: ArrayLike,
        group_sizes: ArrayLike | None = None,
    ) -> BoolArray:
        """Cells that some point's disk of radius ``inflate_m`` (scalar or (P,)) overlaps.

        ``group_sizes``: the points come in consecutive groups of these sizes (one per
        obstacle), each compact; the cells near each group's bounding circle are found
        first, and only their pairs with that group's points are tested (the same cells,
        found with far fewer pair tests when there are many points)."""
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        occ = np.zeros(self.n_cells, dtype=bool)
        if pts.shape[0] == 0:
            return occ
        rho = np.broadcast_to(np.asarray(inflate_m, dtype=np.float64), (pts.shape[0],))
        if group_sizes is not None and pts.shape[0] > _GROUPED_MIN_POINTS:
            sizes = np.asarray(group_sizes, dtype=np.int64)
            if sizes.sum() == pts.shape[0] and np.all(sizes > 0):
                return self._occupancy_grouped(pts, rho, sizes)
        if self.n_cells * pts.shape[0] <= _PAIRWISE_MAX:
            # Small maps: a cell can only overlap a disk whose centre is within the cell's
            # bounding circle plus the disk radius; the exact test runs on those pairs.
            dx = self.centres_xy[:, None, 0] - pts[None, :, 0]
            dy = self.centres_xy[:, None, 1] - pts[None, :, 1]
            reach = self.cell_bound_m[:, None] + rho[None, :]
            ci, pi = np.nonzero(dx * dx + dy * dy <= reach * reach)
            if ci.size:
                hit = self._pair_distance(ci, pts[pi, 0], pts[pi, 1]) <= rho[pi]
                occ[ci[hit]] = True
            return occ
        cand = np.flatnonzero(self._candidates(pts, rho))
        if cand.size == 0:
            return occ
        # The bounding-circle test of the small maps on the candidates, in blocks of points
        # (memory stays bounded), then the exact test on the pairs left.
        block = max(1, _PAIRWISE_MAX // cand.size)
        cx, cy, cb = self.centres_xy[cand, 0], self.centres_xy[cand, 1], self.cell_bound_m[cand]
        for lo in range(0, pts.shape[0], block):
            p, r = pts[lo : lo + block], rho[lo : lo + block]
            dx = cx[:, None] - p[None, :, 0]
            dy = cy[:, None] - p[None, :, 1]
            reach = cb[:, None] + r[None, :]
            ci, pi = np.nonzero(dx * dx + dy * dy <= reach * reach)
            if ci.size:
                hit = self._pair_distance(cand[ci], p[pi, 0], p[pi, 1]) <= r[pi]
                occ[cand[ci[hit]]] = True
        return occ

    def _occupancy_grouped(self, pts: FloatArray, rho: FloatArray, sizes: IntArray) -> BoolArray:
        """``occupancy`` for points in compact groups (see there)."""
        occ = np.zeros(self.n_cells, dtype=bool)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        owner = np.repeat(np.arange(sizes.size), sizes)
        centre = np.add.reduceat(pts, starts, axis=0) / sizes[:, None]
        off = pts - centre[owner]
        spread = np.maximum.reduceat(np.hypot(off[:, 0], off[:, 1]), starts)
        rho_g = np.maximum.reduceat(rho, starts)
        # A point p of group g within rho_p of a cell is within bound + rho_p of the cell's
        # centre, so the group's centre is within bound + rho_g + spread_g of it (the slack
        # covers rounding): the (cell, group) pairs to look into.
        gx = self.centres_xy[:, None, 0] - centre[None, :, 0]
        gy = self.centres_xy[:, None, 1] - centre[None, :, 1]
        lim = self.cell_bound_m[:, None] + (rho_g + spread)[None, :] + 1e-6
        cg, gg = np.nonzero(gx * gx + gy * gy <= lim * lim)
        if cg.size == 0:
            return occ
        # Every (cell, point) pair of those (cell, group) pairs, then the bounding-circle
        # test of ``occupancy`` and the exact distance on what is left.
        count = sizes[gg]
        total = int(count.sum())
        first = np.cumsum(count) - count
        ci = np.repeat(cg, count)
        pi = np.repeat(starts[gg] - first, count) + np.arange(total)
        # Per point once (contiguous, as the gathered copies were): coordinates, and the
        # range and bearing the exact distance needs, gathered per pair below.
        px, py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
        pr, pb = np.hypot(px, py), np.arctan2(py, px)
        cx, cy = self._centres_x, self._centres_y
        for lo in range(0, total, _PAIRWISE_MAX):
            c, p = ci[lo : lo + _PAIRWISE_MAX], pi[lo : lo + _PAIRWISE_MAX]
            dx = cx[c] - px[p]
            dy = cy[c] - py[p]
            reach = self.cell_bound_m[c] + rho[p]
            near = dx * dx + dy * dy <= reach * reach
            c, p = c[near], p[near]
            if c.size:
                hit = self._pair_distance(c, px[p], py[p], (pr[p], pb[p])) <= rho[p]
                occ[c[hit]] = True
        return occ

    @functools.cached_property
    def _centres_x(self) -> FloatArray:
        """``centres_xy[:, 0]`` as its own contiguous array, built once."""
        return np.ascontiguousarray(self.centres_xy[:, 0])

    @functools.cached_property
    def _centres_y(self) -> FloatArray:
        """``centres_xy[:, 1]`` as its own contiguous array, built once."""
        return np.ascontiguousarray(self.centres_xy[:, 1])

    def _coarse_lattice(self, min_bound_m: float, spacing_m: float) -> _CoarseLattice:
        """The square lattice of ``coarse_samples`` with what ``covered_fraction`` needs
        per cycle, built once per (geometry, arguments)."""
        key = (float(min_bound_m), float(spacing_m))
        cache: dict[tuple[float, float], _CoarseLattice] = self.__dict__.setdefault(
            "_coarse_cache", {}
        )
        lat = cache.get(key)
        if lat is None:
            r = self.radius_m
            axis = np.arange(-r + spacing_m / 2, r, spacing_m)
            gx, gy = np.meshgrid(axis, axis, indexing="ij")
            pts = np.column_stack([gx.ravel(), gy.ravel()])
            cells = self.locate(pts)
            big = np.flatnonzero(self.cell_bound_m > min_bound_m)
            keep = np.isin(cells, big)
            cell_of = cells[keep].astype(np.int64)
            ij = np.flatnonzero(keep)
            lkey = (ij // axis.shape[0]) * (axis.shape[0] + 1) + ij % axis.shape[0]
            by_cell = np.argsort(cell_of, kind="stable")
            total = np.bincount(cell_of, minlength=self.n_cells)
            ptr = np.concatenate([[0], np.cumsum(total)])
            guard = spacing_m * np.array([2.0, 1.0])
            padded = np.concatenate([axis[0] - guard, axis, axis[-1] + guard[::-1]])
            lat = _CoarseLattice(
                axis, float(spacing_m), pts[keep], cell_of, lkey[by_cell], ptr, total, padded
            )
            cache[key] = lat
        return lat

    def coarse_samples(self, min_bound_m: float, spacing_m: float) -> tuple[FloatArray, IntArray]:
        """Sample points (S, 2) on a square lattice of ``spacing_m`` over every cell whose
        bounding radius exceeds ``min_bound_m``, with the cell of each (S,). Built once per
        (geometry, arguments): the free fraction of a coarse cell is measured on them."""
        lat = self._coarse_lattice(min_bound_m, spacing_m)
        return lat.samples_xy, lat.samples_cell

    def covered_fraction(
        self,
        points_xy: FloatArray,
        inflate_m: FloatArray,
        min_bound_m: float,
        spacing_m: float,
        cells: IntArray,
    ) -> FloatArray:
        """Fraction of each of ``cells`` (coarse ones, see ``coarse_samples``) lying within
        ``inflate_m`` (P,) of some point (P, 2). A cell without samples counts as covered.

        A sample s is covered by point p when (s_x - p_x)^2 + (s_y - p_y)^2 <= r_p^2, the
        float test a k-d tree's ball query makes; the covered samples are found as runs along
        the lattice rows instead (``_CoarseLattice.runs``), with no tree to build per cycle."""
        lat = self._coarse_lattice(min_bound_m, spacing_m)
        cells = np.asarray(cells, dtype=np.int64)
        out = np.ones(cells.shape[0])
        total = lat.total[cells]
        has = total > 0
        pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        if pts.shape[0] == 0:  # nothing to cover the cells with
            out[has] = 0.0
            return out
        if not np.any(has):
            return out
        rho = np.broadcast_to(np.asarray(inflate_m, dtype=np.float64), (pts.shape[0],))
        cov = lat.covered_counts(pts, rho, cells)
        out[has] = cov[has] / total[has]
        return out

    def _segment_cells_dense(self, a_xy: ArrayLike, b_xy: ArrayLike) -> tuple[IntArray, BoolArray]:
        """Cells crossed by segments a -> b as (S, T) cell indices and a (S, T) validity mask.

        Every border crossing splits a segment; the midpoint of each piece lies in exactly one
        cell, so locating the midpoints lists the cells the segment passes through."""
        a, b = _segment_arrays(a_xy, b_xy)
        return self._segment_cells_of(a, b)

    def _segment_pieces(
        self, a: FloatArray, b: FloatArray
    ) -> tuple[FloatArray, BoolArray, IntArray, IntArray, FloatArray, IntArray]:
        """The pieces of segments a -> b ((S, 2) each) between border crossings: d = b - a,
        the (S, T) mask of real pieces, each piece's segment and slot, its midpoint
        parameter and the cell of its midpoint."""
        d = b - a
        t = _segment_params(a, d, self._crossing_roots(a, d))
        lo, hi = t[:, :-1], t[:, 1:]
        # NaN (no crossing) sorts last, so comparisons with it are False and drop out here.
        valid = hi - lo > _T_EPS
        # Segments of zero length still sit in the cell of their point.
        valid[:, 0] |= ~np.any(valid, axis=1)
        rows, cols = np.nonzero(valid)
        mid = 0.5 * (lo[rows, cols] + hi[rows, cols])
        return d, valid, rows, cols, mid, self.locate(a[rows] + mid[:, None] * d[rows])

    def _border_sides(
        self, a: FloatArray, d: FloatArray, rows: IntArray, mid: FloatArray, sel: BoolArray
    ) -> tuple[IntArray, IntArray]:
        """For the pieces ``sel`` of segments lying on a border: the cells on both sides."""
        norm = np.hypot(d[:, 0], d[:, 1])
        normal = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(norm, 1e-300)[:, None]
        r_s = rows[sel]
        base = a[r_s] + mid[sel][:, None] * d[r_s]
        return (
            self.locate(base + _NUDGE_M * normal[r_s]),
            self.locate(base - _NUDGE_M * normal[r_s]),
        )

    def _segment_cells_of(self, a: FloatArray, b: FloatArray) -> tuple[IntArray, BoolArray]:
        """``_segment_cells_dense`` for (S, 2) float arrays of the same shape."""
        d, valid, rows, cols, mid, located = self._segment_pieces(a, b)
        cells = np.full(valid.shape, -1, dtype=np.int64)
        cells[rows, cols] = located
        along = self._runs_along_border(a, d)
        if np.any(along):
            # A segment lying on a border touches the cells on both sides; which side its
            # points round to is an accident of floating point, so take both.
            sel = along[rows]
            r_s, c_s = rows[sel], cols[sel]
            side_a, side_b = self._border_sides(a, d, rows, mid, sel)
            n_seg, width = int(valid.shape[0]), int(valid.shape[1])
            extra = np.full((n_seg, 2 * width), -1, dtype=np.int64)
            extra[r_s, c_s] = side_a
            extra[r_s, width + c_s] = side_b
            cells = np.concatenate([cells, extra], axis=1)
        return cells, cells >= 0

    def _runs_along_border(self, a: FloatArray, d: FloatArray) -> BoolArray:
        """Segments a + t d whose supporting line is a cell border (S,)."""
        raise NotImplementedError

    def segments_cells(self, a_xy: ArrayLike, b_xy: ArrayLike) -> sp.csr_matrix:
        """CSR incidence (S x N) of the cells crossed by the straight segments a -> b."""
        cells, keep = self._segment_cells_dense(a_xy, b_xy)
        n_seg = cells.shape[0]
        rows = np.broadcast_to(np.arange(n_seg)[:, None], keep.shape)[keep]
        # Canonical CSR straight from the sorted unique (row, cell) keys: what building from
        # COO and summing duplicates gives, without scipy's conversions.
        key = np.unique(rows * self.n_cells + cells[keep])
        indptr = np.zeros(n_seg + 1, dtype=np.int64)
        np.cumsum(np.bincount(key // self.n_cells, minlength=n_seg), out=indptr[1:])
        indices = (key % self.n_cells).astype(np.int32)
        mat = sp.csr_matrix(
            (np.ones(key.size), indices, indptr.astype(np.int32)),
            shape=(n_seg, self.n_cells),
        )
        mat.has_sorted_indices = True
        mat.has_canonical_format = True
        return mat

    def occupied_cells_crossed(self, a_xy: ArrayLike, b_xy: ArrayLike, occupied: BoolArray) -> int:
        """How many distinct occupied cells the segments a -> b cross together: the count
        ``segments_cells(a, b).sum(axis=0)`` gives where ``occupied``, without the matrix."""
        cells, keep = self._segment_cells_dense(a_xy, b_xy)
        hit = cells[keep]
        hit = hit[occupied[hit]]
        return int(np.unique(hit).size)

    def segments_clear(self, a_xy: ArrayLike, b_xy: ArrayLike, occupied: BoolArray) -> BoolArray:
        """For each segment a -> b: True when it crosses no occupied cell."""
        a, b = _segment_arrays(a_xy, b_xy)
        clear = np.ones(a.shape[0], dtype=bool)
        occ = np.flatnonzero(occupied)
        if occ.size == 0:
            return clear
        if a.shape[0] <= _EXACT_ONLY_MAX_SEGMENTS:
            # A few segments: the exact test on all of them. The bounding-circle filter
            # below costs some 30 numpy calls, more than it saves the exact test here, and it
            # only ever clears segments the exact test clears too.
            return ~self._segments_hit(a, b, occupied)
        # Only segments passing within an occupied cell's bounding circle can cross it; the
        # exact (trigonometric) test runs on those alone.
        c = self.centres_xy[occ]
        d = b - a
        dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)[:, None]
        # np.minimum / np.maximum give np.clip's values without its overhead.
        t = np.minimum(
            np.maximum(
                ((c[None, :, 0] - a[:, 0:1]) * d[:, 0:1] + (c[None, :, 1] - a[:, 1:2]) * d[:, 1:2])
                / dd,
                0.0,
            ),
            1.0,
        )
        gx = a[:, 0:1] + t * d[:, 0:1] - c[None, :, 0]
        gy = a[:, 1:2] + t * d[:, 1:2] - c[None, :, 1]
        near = np.any(gx * gx + gy * gy <= self._bound_sq[occ][None, :], axis=1)
        if np.any(near):
            clear[near] = ~self._segments_hit(a[near], b[near], occupied)
        return clear

    def _segments_hit(self, a: FloatArray, b: FloatArray, occupied: BoolArray) -> BoolArray:
        """The exact test of ``segments_clear``: True for each segment a -> b ((S, 2) each)
        crossing an occupied cell (the pieces' cells straight to hits, as
        ``_segment_cells_of`` finds them, without its matrix)."""
        _, _, rows, _, mid, cells = self._segment_pieces(a, b)
        hit = (cells >= 0) & occupied[cells]
        along = self._runs_along_border(a, b - a)
        if np.any(along):
            sel = along[rows]
            side_a, side_b = self._border_sides(a, b - a, rows, mid, sel)
            hit[sel] |= ((side_a >= 0) & occupied[side_a]) | ((side_b >= 0) & occupied[side_b])
        blocked = np.zeros(a.shape[0], dtype=bool)
        blocked[rows[hit]] = True
        return blocked

    @property
    def has_pair_table(self) -> bool:
        """Whether ``nodes_clear`` can use a precomputed table (small maps only)."""
        return self.n_cells <= _PAIR_TABLE_MAX_CELLS

    def _pair_table(self) -> NDArray[np.uint8]:
        """Packed bit table (N+1, N+1, ceil(N/8)): cells crossed by the segment between two
        nodes, node 0 being the MAV (origin) and node i + 1 the centre of cell i. Built once:
        on a small map every segment a plan can try between its waypoints is known up front,
        so a cycle tests them with a few bitwise ANDs instead of trigonometry."""
        table: NDArray[np.uint8] | None = getattr(self, "_pair_table_cache", None)
        if table is not None:
            return table
        key = self._layout_key()
        shared = _PAIR_TABLES.get(key) if key is not None else None
        if shared is not None:
            self._pair_table_cache = shared
            return shared
        n = self.n_cells
        nodes = np.concatenate([np.zeros((1, 2)), self.centres_xy])
        ii, jj = np.triu_indices(n + 1, k=1)
        width = (n + 7) // 8
        table = np.zeros((n + 1, n + 1, width), dtype=np.uint8)
        for lo in range(0, ii.size, 4096):
            sl = slice(lo, lo + 4096)
            cells, keep = self._segment_cells_dense(nodes[ii[sl]], nodes[jj[sl]])
            hit = np.zeros((cells.shape[0], n + 1), dtype=bool)
            rows = np.broadcast_to(np.arange(cells.shape[0])[:, None], keep.shape)[keep]
            hit[rows, cells[keep]] = True
            packed = np.packbits(hit[:, :n], axis=1)
            table[ii[sl], jj[sl]] = packed
            table[jj[sl], ii[sl]] = packed
        table.flags.writeable = False
        self._pair_table_cache = table
        if key is not None:
            _PAIR_TABLES[key] = table
        return table

    def _layout_key(self) -> object | None:
        """A hashable value equal for geometries with the same cells (None: never shared)."""
        return None

    def nodes_clear(
        self,
        node: int,
        others: IntArray,
        occupied: BoolArray,
        packed: NDArray[np.uint8] | None = None,
    ) -> BoolArray:
        """Segments from node ``node`` to each of ``others`` (0 = MAV, i + 1 = cell i): True
        when they cross no occupied cell. Needs ``has_pair_table``. ``packed``:
        ``np.packbits(occupied)``, when the caller asks many times on one occupancy."""
        if packed is None:
            packed = np.packbits(occupied)
        return np.asarray(~np.any(self._pair_table()[node, others] & packed, axis=-1))

    def _finish(self, pairs: list[tuple[IntArray, IntArray]]) -> None:
        """Symmetrise, deduplicate and sort the cell edges; build the crossing incidence."""
        u = np.concatenate([p[0] for p in pairs])
        v = np.concatenate([p[1] for p in pairs])
        u, v = np.concatenate([u, v]), np.concatenate([v, u])
        keep = u != v
        uv = np.unique(np.stack([u[keep], v[keep]], axis=1), axis=0)
        self.edge_u = uv[:, 0].astype(np.int64)
        self.edge_v = uv[:, 1].astype(np.int64)
        diff = self.centres_xy[self.edge_v] - self.centres_xy[self.edge_u]
        self.edge_len_m = np.hypot(diff[:, 0], diff[:, 1])
        if self._edges_cross_only_end_cells:
            e = np.arange(self.edge_u.shape[0])
            self.edge_cells = sp.csr_matrix(
                (
                    np.ones(2 * e.size),
                    (np.concatenate([e, e]), np.concatenate([uv[:, 0], uv[:, 1]])),
                ),
                shape=(e.size, self.n_cells),
            )
        else:
            self.edge_cells = self.segments_cells(
                self.centres_xy[self.edge_u], self.centres_xy[self.edge_v]
            )
        for arr in (self.centres_xy, self.edge_u, self.edge_v, self.edge_len_m):
            arr.flags.writeable = False


class PolarGeometry(MapGeometry):
    """Multi-resolution (or single-level) polar map, Fig. 2 of the paper."""

    def __init__(self, config: PolarMapConfig | None = None) -> None:
        self.config = config or PolarMapConfig()
        self.kind = "multires" if len(self.config.levels) > 1 else "uniform_polar"
        levels = self.config.levels
        self._n_sec = np.array([lvl.sectors for lvl in levels], dtype=np.int64)
        self._dtheta = _TWO_PI / self._n_sec
        self._ring_m = np.array([lvl.ring_m for lvl in levels])
        self._rings = np.array([lvl.rings for lvl in levels], dtype=np.int64)
        spans = self._ring_m * self._rings
        self._r_outer = np.cumsum(spans)
        self._r_inner = self._r_outer - spans
        self._base = np.concatenate([[0], np.cumsum(self._rings * self._n_sec)])
        self.radius_m = float(self._r_outer[-1])
        off = self.config.bearing_offset_rad
        self._offset = float(self._dtheta[0] / 2 if off is None else off)

        lv, ring, sec = [], [], []
        for li, lvl in enumerate(levels):
            rr, ss = np.meshgrid(np.arange(lvl.rings), np.arange(lvl.sectors), indexing="ij")
            lv.append(np.full(rr.size, li))
            ring.append(rr.ravel())
            sec.append(ss.ravel())
        self.cell_level = np.concatenate(lv).astype(np.int64)
        self.cell_ring = np.concatenate(ring).astype(np.int64)
        self.cell_sector = np.concatenate(sec).astype(np.int64)
        lvl_idx = self.cell_level
        self.cell_r0 = self._r_inner[lvl_idx] + self.cell_ring * self._ring_m[lvl_idx]
        self.cell_r1 = self.cell_r0 + self._ring_m[lvl_idx]
        self.cell_b0 = self._offset + self.cell_sector * self._dtheta[lvl_idx]
        self.cell_b1 = self.cell_b0 + self._dtheta[lvl_idx]
        r_mid = 0.5 * (self.cell_r0 + self.cell_r1)
        b_mid = 0.5 * (self.cell_b0 + self.cell_b1)
        self._cell_bc = b_mid
        self._cell_hw = 0.5 * (self.cell_b1 - self.cell_b0)
        self._cell_u0 = np.stack([np.cos(self.cell_b0), np.sin(self.cell_b0)], axis=1)
        self._cell_u1 = np.stack([np.cos(self.cell_b1), np.sin(self.cell_b1)], axis=1)
        # Per cell, what ``_pair_distance`` reads: r0, r1, mid bearing, half width, then
        # the unit vectors of the two straight borders.
        self._cell_table = np.column_stack(
            [self.cell_r0, self.cell_r1, self._cell_bc, self._cell_hw, self._cell_u0, self._cell_u1]
        )
        self.cell_b_mid = np.arctan2(np.sin(b_mid), np.cos(b_mid))
        self.centres_xy = np.stack([r_mid * np.cos(b_mid), r_mid * np.sin(b_mid)], axis=1)
        # Radius of a circle about the centre holding the whole cell: the farthest point is
        # a corner or the middle of the outer arc.
        far = [(self.cell_r1, b_mid)] + [
            (r, ang) for r in (self.cell_r0, self.cell_r1) for ang in (self.cell_b0, self.cell_b1)
        ]
        self.cell_bound_m = (
            np.max(
                [
                    np.hypot(
                        r * np.cos(ang) - self.centres_xy[:, 0],
                        r * np.sin(ang) - self.centres_xy[:, 1],
                    )
                    for r, ang in far
                ],
                axis=0,
            )
            + 1e-9
        )

        inner = np.flatnonzero((self.cell_level == 0) & (self.cell_ring == 0))
        # Whole cells inside the forward sector, so no first step starts behind the wing.
        half_w = 0.5 * self._dtheta[0]
        fwd = np.abs(self.cell_b_mid[inner]) + half_w <= self.config.forward_sector_rad + 1e-9
        self.start_cells = inner[fwd]
        last = len(levels) - 1
        self.outer_cells = np.flatnonzero(
            (self.cell_level == last) & (self.cell_ring == self._rings[last] - 1)
        )
        # Crossing borders: every ring circle and every finest-level sector line (coarser
        # sector borders are a subset of the finest ones, so extra splits are harmless).
        self._circles = np.unique(np.concatenate([self._r_inner[1:], self.cell_r1]))
        self._circles_sq = (self._circles**2)[None, :]
        # Per level (``locate``): inner radius, ring width, sector angle; last ring, sector
        # count, first cell index.
        self._level_f = np.stack([self._r_inner, self._ring_m, self._dtheta], axis=1)
        self._level_i = np.stack([self._rings - 1, self._n_sec, self._base[:-1]], axis=1)
        n_fine = int(self._n_sec[0])
        phis = self._offset + np.arange(n_fine // 2) * self._dtheta[0]
        self._line_normals = np.stack([-np.sin(phis), np.cos(phis)], axis=1)
        self._finish(self._neighbour_pairs())

    def _layout_key(self) -> object | None:
        return ("polar", self.config)

    def cell_index(self, level: int, ring: int | IntArray, sector: int | IntArray) -> IntArray:
        n = self._n_sec[level]
        return np.asarray(self._base[level] + np.asarray(ring) * n + np.asarray(sector) % n)

    def _neighbour_pairs(self) -> list[tuple[IntArray, IntArray]]:
        pairs: list[tuple[IntArray, IntArray]] = []
        for li, lvl in enumerate(self.config.levels):
            n = lvl.sectors
            r2d, s2d = np.meshgrid(np.arange(lvl.rings), np.arange(n), indexing="ij")
            rr, ss = r2d.ravel(), s2d.ravel()
            me = self.cell_index(li, rr, ss)
            # 8-way inside the level, wrapping in azimuth.
            for dr, ds in ((0, 1), (1, -1), (1, 0), (1, 1)):
                ok = rr + dr < lvl.rings
                pairs.append((me[ok], self.cell_index(li, rr[ok] + dr, ss[ok] + ds)))
            if li + 1 < len(self.config.levels):
                # Across the level border: the outer ring of this level meets the inner ring
                # of the next wherever their closed angular spans touch (overlap or corner).
                nxt = self.config.levels[li + 1]
                m = nxt.sectors
                ratio = n // m
                s_fine = np.arange(n)
                outer = self.cell_index(li, lvl.rings - 1, s_fine)
                own = s_fine // ratio
                for coarse in (own, (s_fine - 1) // ratio, (s_fine + 1) // ratio):
                    pairs.append((outer, self.cell_index(li + 1, 0, coarse % m)))
        return pairs

    def locate(self, xy: ArrayLike) -> IntArray:
        p = np.asarray(xy, dtype=np.float64)
        r = np.hypot(p[..., 0], p[..., 1])
        b = np.mod(np.arctan2(p[..., 1], p[..., 0]) - self._offset, _TWO_PI)
        lvl = np.searchsorted(self._r_outer, r, side="right")
        inside = lvl < len(self._r_outer)
        lvl_c = np.minimum(lvl, len(self._r_outer) - 1)
        # Each level's numbers in two gathers (floats, ints) rather than six.
        lf, li = self._level_f[lvl_c], self._level_i[lvl_c]
        ring = np.floor((r - lf[..., 0]) / lf[..., 1]).astype(np.int64)
        # np.minimum / np.maximum: np.clip's own overhead dominates on small arrays.
        ring = np.maximum(np.minimum(ring, li[..., 0]), 0)
        n = li[..., 1]
        sec = np.floor(b / lf[..., 2]).astype(np.int64) % n
        idx = li[..., 2] + ring * n + sec
        return np.where(inside, idx, -1)

    def _runs_along_border(self, a: FloatArray, d: FloatArray) -> BoolArray:
        # Straight borders are the sector lines through the origin: the segment's line must
        # pass through the origin with the bearing of a finest-level border.
        norm = np.hypot(d[:, 0], d[:, 1])
        through_origin: BoolArray = np.abs(
            a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]
        ) <= 1e-9 * np.maximum(norm * np.hypot(a[:, 0], a[:, 1]), 1e-12)
        if not through_origin.any():  # the usual case: no bearing to compare
            return through_origin
        step = self._dtheta[0]
        frac = np.mod(np.arctan2(d[:, 1], d[:, 0]) - self._offset, step)
        on_line = np.minimum(frac, step - frac) <= 1e-9
        return np.asarray(through_origin & on_line & (norm > 0))

    def _crossing_roots(self, a: FloatArray, d: FloatArray) -> FloatArray:
        dd = np.einsum("ij,ij->i", d, d)[:, None]
        ad = np.einsum("ij,ij->i", a, d)[:, None]
        aa = np.einsum("ij,ij->i", a, a)[:, None]
        n_c, n_l = self._circles.shape[0], self._line_normals.shape[0]
        out = np.empty((a.shape[0], 2 * n_c + n_l))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            disc = ad**2 - dd * (aa - self._circles_sq)
            sq = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
            nad = -ad
            np.divide(nad - sq, dd, out=out[:, :n_c])
            np.divide(nad + sq, dd, out=out[:, n_c : 2 * n_c])
            np.divide(-(a @ self._line_normals.T), d @ self._line_normals.T, out=out[:, 2 * n_c :])
        return out

    def _candidates(self, points_xy: FloatArray, inflate_m: FloatArray) -> BoolArray:
        r = np.hypot(points_xy[:, 0], points_xy[:, 1])
        b = np.mod(np.arctan2(points_xy[:, 1], points_xy[:, 0]) - self._offset, _TWO_PI)
        with np.errstate(invalid="ignore", divide="ignore"):
            half = np.where(r > inflate_m, np.arcsin(np.minimum(inflate_m / r, 1.0)), np.pi)
        # Slack so that a disk touching a border also lists the cell beyond it (see grid).
        half = half + 1e-9
        mask = np.zeros(self.n_cells, dtype=bool)
        for li in range(len(self._r_outer)):
            rings, n = int(self._rings[li]), int(self._n_sec[li])
            lo = r - inflate_m - self._r_inner[li]
            hi = r + inflate_m - self._r_inner[li]
            sel = (hi >= 0.0) & (lo <= rings * self._ring_m[li])
            if not np.any(sel):
                continue
            ring_m = self._ring_m[li]
            i0 = np.clip(np.floor(lo[sel] / ring_m - 1e-9), 0, rings - 1).astype(np.int64)
            i1 = np.clip(np.floor(hi[sel] / ring_m + 1e-9), 0, rings - 1).astype(np.int64)
            dth = self._dtheta[li]
            j0 = np.floor((b[sel] - half[sel]) / dth).astype(np.int64)
            j1 = np.floor((b[sel] + half[sel]) / dth).astype(np.int64)
            length = j1 - j0 + 1
            full = (length >= n) | (half[sel] >= np.pi)
            start = np.where(full, 0, j0 % n)
            grid = _paint_wrapped(rings, n, i0, i1, start, np.where(full, n, length))
            mask[self._base[li] : self._base[li + 1]] = grid.ravel()
        return mask

    def _pair_distance(
        self,
        cells: IntArray,
        px: FloatArray,
        py: FloatArray,
        polar: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        r, b = (np.hypot(px, py), np.arctan2(py, px)) if polar is None else polar
        # One gather of the cells' numbers (see ``_cell_table``) rather than eight.
        tab = self._cell_table[cells]
        r0, r1, bc, hw = tab[..., 0], tab[..., 1], tab[..., 2], tab[..., 3]
        off = b - bc
        delta = np.abs(np.mod(off + np.pi, _TWO_PI) - np.pi)
        radial = np.maximum(np.maximum(r0 - r, r - r1), 0.0)
        # Outside the wedge the nearest point lies on one of the two straight borders; the
        # nearer border is the one on the point's side of the cell's mid bearing.
        side = np.mod(off, _TWO_PI) < np.pi
        ux = np.where(side, tab[..., 6], tab[..., 4])
        uy = np.where(side, tab[..., 7], tab[..., 5])
        # np.minimum / np.maximum: np.clip's values (r0 < r1) without its overhead.
        t = np.minimum(np.maximum(px * ux + py * uy, r0), r1)
        edge = np.hypot(px - t * ux, py - t * uy)
        return np.asarray(np.where(delta <= hw, radial, edge), dtype=np.float64)

    def cell_polygons(self, points_per_arc: int = 8) -> list[FloatArray]:
        """Outline of each cell as an (M, 2) polygon, for plotting."""
        polys = []
        for c in range(self.n_cells):
            ang = np.linspace(self.cell_b0[c], self.cell_b1[c], points_per_arc)
            outer = np.stack([self.cell_r1[c] * np.cos(ang), self.cell_r1[c] * np.sin(ang)], 1)
            inner = np.stack([self.cell_r0[c] * np.cos(ang), self.cell_r0[c] * np.sin(ang)], 1)
            polys.append(np.concatenate([outer, inner[::-1]]))
        return polys


def _paint_wrapped(
    rows: int, cols: int, i0: IntArray, i1: IntArray, j0: IntArray, length: IntArray
) -> BoolArray:
    """OR of rectangles rows i0..i1 x columns j0..j0+length-1 (columns wrap). A wrapping
    rectangle is split in two at the last column."""
    end = j0 + length - 1
    wrap = end >= cols
    ii0 = np.concatenate([i0, i0[wrap]])
    ii1 = np.concatenate([i1, i1[wrap]])
    jj0 = np.concatenate([j0, np.zeros(int(wrap.sum()), dtype=np.int64)])
    jj1 = np.concatenate([np.minimum(end, cols - 1), end[wrap] - cols])
    return _paint(rows, cols, ii0, ii1, jj0, jj1)


def _paint(
    rows: int, cols: int, i0: IntArray, i1: IntArray, j0: IntArray, j1: IntArray
) -> BoolArray:
    """OR of the rectangles rows i0..i1 x columns j0..j1 (inclusive) on a rows x cols grid,
    via a 2-D difference array: O(rectangles + cells), not O(rectangles x cells)."""
    width = cols + 1
    flat = np.concatenate(
        [i0 * width + j0, i0 * width + j1 + 1, (i1 + 1) * width + j0, (i1 + 1) * width + j1 + 1]
    )
    sign = np.repeat(np.array([1.0, -1.0, -1.0, 1.0]), i0.size)
    diff = np.bincount(flat, weights=sign, minlength=(rows + 1) * width).reshape(rows + 1, width)
    return np.asarray(diff.cumsum(axis=0).cumsum(axis=1)[:rows, :cols] > 0.5)


class GridGeometry(MapGeometry):
    """Uniform Cartesian grid of square cells over the same disk (the benchmark baseline)."""

    kind = "uniform_grid"
    _edges_cross_only_end_cells = True

    def __init__(
        self, cell_m: float = 8.0, radius_m: float = 320.0, forward_sector_rad: float = math.pi / 2
    ) -> None:
        if not (cell_m > 0 and radius_m > cell_m):
            raise InvalidInputError("GridGeometry needs 0 < cell_m < radius_m")
        self.cell_m = float(cell_m)
        self.radius_m = float(radius_m)
        self._half = math.ceil(radius_m / cell_m)
        k = np.arange(-self._half, self._half)
        ix, iy = np.meshgrid(k, k, indexing="ij")
        cx, cy = (ix + 0.5) * cell_m, (iy + 0.5) * cell_m
        inside = np.hypot(cx, cy) <= radius_m
        self._lookup = np.full(ix.shape, -1, dtype=np.int64)
        self._lookup[inside] = np.arange(int(inside.sum()))
        self.cell_ix = ix[inside].astype(np.int64)
        self.cell_iy = iy[inside].astype(np.int64)
        self.centres_xy = np.stack([cx[inside], cy[inside]], axis=1)
        self.cell_bound_m = np.full(self.centres_xy.shape[0], cell_m * math.sqrt(0.5) + 1e-9)
        rc = np.hypot(self.centres_xy[:, 0], self.centres_xy[:, 1])
        bc = np.arctan2(self.centres_xy[:, 1], self.centres_xy[:, 0])
        self.start_cells = np.flatnonzero(
            (rc <= 1.5 * cell_m) & (np.abs(bc) <= forward_sector_rad + 1e-9)
        )
        # Outer cells: those with a missing 4-neighbour (the rim of the disk).
        rim = np.zeros(self.centres_xy.shape[0], dtype=bool)
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            rim |= self._cell_at(self.cell_ix + dx, self.cell_iy + dy) < 0
        self.outer_cells = np.flatnonzero(rim)
        lines = np.arange(-self._half, self._half + 1) * cell_m
        self._lines = lines
        pairs = []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            nb = self._cell_at(self.cell_ix + dx, self.cell_iy + dy)
            ok = nb >= 0
            pairs.append((np.flatnonzero(ok).astype(np.int64), nb[ok]))
        self._finish(pairs)

    def _cell_at(self, ix: IntArray, iy: IntArray) -> IntArray:
        n = self._lookup.shape[0]
        jx, jy = ix + self._half, iy + self._half
        ok = (jx >= 0) & (jx < n) & (jy >= 0) & (jy < n)
        out = np.full(np.shape(ix), -1, dtype=np.int64)
        out[ok] = self._lookup[jx[ok], jy[ok]]
        return out

    def locate(self, xy: ArrayLike) -> IntArray:
        p = np.asarray(xy, dtype=np.float64)
        ix = np.floor(p[..., 0] / self.cell_m).astype(np.int64)
        iy = np.floor(p[..., 1] / self.cell_m).astype(np.int64)
        return self._cell_at(ix, iy)

    def _runs_along_border(self, a: FloatArray, d: FloatArray) -> BoolArray:
        def on_line(v: FloatArray) -> BoolArray:
            q = v / self.cell_m
            return np.asarray(np.abs(q - np.round(q)) <= 1e-9)

        vertical = (np.abs(d[:, 0]) <= 1e-12) & on_line(a[:, 0])
        horizontal = (np.abs(d[:, 1]) <= 1e-12) & on_line(a[:, 1])
        return np.asarray(vertical | horizontal)

    def _crossing_roots(self, a: FloatArray, d: FloatArray) -> FloatArray:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tx = (self._lines[None, :] - a[:, 0:1]) / d[:, 0:1]
            ty = (self._lines[None, :] - a[:, 1:2]) / d[:, 1:2]
        return np.concatenate([tx, ty], axis=1)

    def _candidates(self, points_xy: FloatArray, inflate_m: FloatArray) -> BoolArray:
        n = self._lookup.shape[0]
        # The small slack makes a disk that only touches a border count the cell beyond it
        # as a candidate (the exact distance test then decides, with closed cells).
        lo = np.floor((points_xy - inflate_m[:, None]) / self.cell_m - 1e-9).astype(np.int64)
        hi = np.floor((points_xy + inflate_m[:, None]) / self.cell_m + 1e-9).astype(np.int64)
        lo, hi = lo + self._half, hi + self._half
        lo = np.clip(lo, 0, n - 1)
        hi = np.clip(hi, 0, n - 1)
        painted = _paint(n, n, lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1])
        mask = np.zeros(self.n_cells, dtype=bool)
        inside = self._lookup >= 0
        mask[self._lookup[inside]] = painted[inside]
        return mask

    def _pair_distance(
        self,
        cells: IntArray,
        px: FloatArray,
        py: FloatArray,
        polar: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        cx, cy = self.centres_xy[cells, 0], self.centres_xy[cells, 1]
        dx = np.maximum(np.abs(px - cx) - self.cell_m / 2, 0.0)
        dy = np.maximum(np.abs(py - cy) - self.cell_m / 2, 0.0)
        return np.asarray(np.hypot(dx, dy))

    def cell_polygons(self, points_per_arc: int = 2) -> list[FloatArray]:
        h = self.cell_m / 2
        sq = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        return [c + sq for c in self.centres_xy]
