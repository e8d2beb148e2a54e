"""Risk-weighted Dijkstra on a body-frame map and path smoothing (Sec. III, Algorithm 2).

Graph (built once per map geometry, only weights change per cycle): nodes are the cells,
plus the MAV's position (start, linked to the innermost cells in the forward sector) and a
goal node. Edge u -> v costs J(u, v) = rm(v) + w * dist(u, v) with the paper's risk measure

    rm(x) = (d_max - min_y ||x - y||) / d_max   for free cells x, 1 for occupied ones,

y ranging over occupied cell centres and d_max the largest such distance over the map
(no obstacles: rm = 0 everywhere, so the plan is the shortest one).

Departure from the paper (1): d_max is capped at ``risk_cap_m`` (default 50 m; inf gives the
paper's measure exactly). Normalising by the largest obstacle distance over a map reaching
320 m makes every cell within ~150 m of an obstacle costly, and with w = 0.005 the plan then
buys distance from obstacles with hundreds of metres of detour, often through the cells
behind the wing, which a fixed wing cannot fly. The cap keeps the paper's linear ramp near
obstacles and leaves w * dist to decide elsewhere.

Smoothing (Algorithm 2) keeps its first jump inside the forward sector: from the MAV it may
not skip straight to a waypoint behind the wing, so a goal behind is reached by a turn.

Departure from the paper (2): occupied cells are not entered at all (their edges weigh inf), and
neither is any edge whose straight centre-to-centre segment crosses an occupied cell. The
paper's finite cost of 1 for occupied cells can route a path through an obstacle when the
detour is long; we promise collision-free paths, so a blocked goal gives "no path" instead.

Departure from the paper (3), which softens (2) far away: an occupied coarse cell (bounding
radius above ``coarse_bound_m``: the 45 deg cells beyond 96 m of the default map) may be
entered, at its risk of 1 plus ``coarse_occupied_cost``. One obstacle point grown by the margin
fills a coarse cell 80 m wide at 100 m, so in a forest every far cell ahead is occupied, and
with (2) there the only "free" way is back round the MAV: the plan turned the vehicle in
circles. Like the paper's finite cost, the price buys a way through the cells ahead when no
free one is near; the cells refine to exact ones (which (2) keeps impassable) as the MAV
closes in, several seconds before it gets there. ``inf`` restores (2) everywhere.

Goal rule: the goal (next mission waypoint in the body frame) inside the map links from its
own cell at no extra cost. Outside the map, the plan ends on the outer ring: every free outer
cell facing the goal (centre within ``goal_exit_half_angle_rad``, default 90 deg, of the
goal's bearing) links to the goal node with the cost-to-go w * ||goal - centre||, the
straight-line length still to fly, weighted like every other length. Leaving the map on the
far side would let the risk term, which the paper charges per cell, buy a path that flies
away from the goal through a few large, low-risk cells. If the goal's own cell is occupied, every
free cell links to the goal node at ``goal_pull`` * w * ||goal - centre|| + 1 (the plan gets
as close as it safely can, paying one full unit of risk). With the plain w the risk term,
which is charged per cell, outweighs the distance still to go and the cheapest way is to
stay put: a plan ending in the MAV's own cell, which a fixed wing can only circle. The goal
point itself closes the raw path when the straight segment to it crosses no occupied cell.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import dijkstra

from gcs_guidance.core.geometry import wrap_angle_rad
from gcs_guidance.core.polar_map import MapGeometry
from gcs_guidance.core.uncertainty import sigma_max_m
from gcs_guidance.errors import InvalidInputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

PlanStatus = Literal["ok", "no_path", "at_goal"]


class Footprint(Protocol):
    """Anything with body-frame points (P, 2) and a 2x2 position covariance (m^2)."""

    @property
    def points_xy(self) -> FloatArray: ...

    @property
    def cov_xy(self) -> FloatArray: ...


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """``w``: length weight of J (paper: 0.005). A cell is occupied when an obstacle point's
    disk of radius ``safety_margin_m`` + ``k_sigma`` x (largest standard deviation of the
    obstacle's sweet-spot ellipse) overlaps it; the disk bounds the k-sigma ellipse."""

    w: float = 0.005
    k_sigma: float = 2.0
    safety_margin_m: float = 8.0
    at_goal_m: float = 1.0
    goal_exit_half_angle_rad: float = math.radians(90.0)
    risk_cap_m: float = 50.0
    # Coarse cells (bounding radius above ``coarse_bound_m``: the 45 deg outer level of the
    # default map) are occupied only when at least ``coarse_block_fraction`` of their area
    # lies within an obstacle's disk, measured on a ``coarse_spacing_m`` lattice. One pole
    # grown by margin and k-sigma would otherwise fill a cell 80 m wide at 100 m and close
    # every gap; the cells near the MAV stay exact ("any overlap"), and a far cell is
    # replaced by finer ones as the MAV approaches. ``coarse_block_fraction = 0`` restores
    # the plain overlap rule everywhere.
    # Share of the turn radius kept out of the path on each side (``Planner.plan``).
    turn_keepout: float = 0.85
    # Weight on the distance left to an occupied goal cell, over w (module docstring).
    goal_pull: float = 10.0
    coarse_bound_m: float = 30.0
    coarse_block_fraction: float = 0.3
    coarse_spacing_m: float = 4.0
    # An occupied coarse cell may be entered at this cost on top of its risk of 1 (inf: never,
    # departure (2) everywhere). See the module docstring, departure (3).
    coarse_occupied_cost: float = 1.0
    # No path: the least-risk heading keeps to the bearing it is asked to prefer (the last
    # frame's, ``Planner.plan``'s ``prefer_heading_rad``) among the start cells whose
    # clearance is within this many metres of the best (0: the best cell, as the paper).
    # Chosen afresh each frame, the heading swung between +-75 deg, one side of a pole then
    # the other, and the MAV flew on between them into the pole (crosswind-s12, roll mode,
    # with the camera on the track; docs/evaluation.md, Session 20).
    least_risk_hold_m: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "w",
            "k_sigma",
            "coarse_bound_m",
            "coarse_block_fraction",
            "turn_keepout",
            "goal_pull",
            "coarse_spacing_m",
            "safety_margin_m",
            "at_goal_m",
            "goal_exit_half_angle_rad",
            "risk_cap_m",
            "least_risk_hold_m",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0) and name != "risk_cap_m":
                raise InvalidInputError(f"PlannerConfig.{name} must be finite and >= 0, got {v}")
        if not self.coarse_occupied_cost >= 0.0:
            raise InvalidInputError(
                f"PlannerConfig.coarse_occupied_cost must be >= 0 (inf: never entered), got"
                f" {self.coarse_occupied_cost}"
            )


@dataclass(frozen=True, slots=True)
class PlanResult:
    """One plan in the unrolled body frame (metres, radians).

    ``path_xy``: Dijkstra's waypoints, the MAV's position (0, 0) first, then cell centres,
    then the goal when it can be reached in a straight line. ``smoothed_xy``: Algorithm 2's
    output. ``heading_rad``: bearing of the first smoothed segment or, for ``no_path``, the
    least-risk heading (toward the forward cell farthest from every obstacle point).
    """

    status: PlanStatus
    path_xy: FloatArray = field(repr=False)
    smoothed_xy: FloatArray
    cells: IntArray = field(repr=False)
    cost: float
    heading_rad: float
    goal_xy: FloatArray
    goal_in_map: bool
    occupied: BoolArray = field(repr=False)
    risk: FloatArray = field(repr=False)
    # The occupied coarse cells the path may cross (departure (3)); None: none.
    soft: BoolArray | None = field(default=None, repr=False)

    @property
    def impassable(self) -> BoolArray:
        """Occupied cells no path may cross: ``occupied`` less the passable coarse ones."""
        return self.occupied if self.soft is None else self.occupied & ~self.soft

    @property
    def occupied_count(self) -> int:
        return int(self.occupied.sum())

    @property
    def length_m(self) -> float:
        d = np.diff(self.smoothed_xy, axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())


def centre_sq_distances(centres_xy: FloatArray) -> FloatArray:
    """Squared distances (N, N) between cell centres, exactly as ``risk_measure`` computes
    them (symmetric: (a - b)^2 and (b - a)^2 are the same float)."""
    d = centres_xy[:, None, :] - centres_xy[None, :, :]
    table = np.einsum("ijk,ijk->ij", d, d)
    table.flags.writeable = False
    return np.asarray(table, dtype=np.float64)


#: Maps with at most this many cells keep ``centre_sq_distances`` (1280 cells: 13 MB).
_SQ_TABLE_MAX_CELLS = 1500


def risk_measure(
    centres_xy: FloatArray,
    occupied: BoolArray,
    d_cap_m: float = math.inf,
    sq_dist: FloatArray | None = None,
) -> FloatArray:
    """rm of every cell (paper Sec. III); 0 everywhere when nothing is occupied.

    ``d_cap_m`` caps d_max (free cells farther than it from every occupied cell get rm = 0);
    with the default inf this is exactly the paper's measure. ``sq_dist``: the map's
    ``centre_sq_distances``, built once, which makes this a row gather and a minimum."""
    n = centres_xy.shape[0]
    occ_idx = np.flatnonzero(occupied)
    if occ_idx.size == 0:
        return np.zeros(n)
    if n * occ_idx.size <= 400_000:
        if sq_dist is not None:
            dmin = np.sqrt(sq_dist[occ_idx].min(axis=0))
        else:
            occ_xy = centres_xy[occ_idx]
            d = centres_xy[:, None, :] - occ_xy[None, :, :]
            dmin = np.sqrt(np.min(np.einsum("ijk,ijk->ij", d, d), axis=1))
    else:
        occ_xy = centres_xy[occ_idx]
        from scipy.spatial import cKDTree

        dmin = cKDTree(occ_xy).query(centres_xy)[0]
    d_max = min(float(dmin.max()), d_cap_m)
    if d_max <= 0.0:
        return np.ones(n)
    rm = np.clip((d_max - dmin) / d_max, 0.0, 1.0)
    rm[occupied] = 1.0
    return np.asarray(rm, dtype=np.float64)


class Planner:
    """Dijkstra over one map geometry; the CSR graph is built here once."""

    def __init__(self, geometry: MapGeometry, config: PlannerConfig | None = None) -> None:
        self.geometry = geometry
        self.config = config or PlannerConfig()
        self._inflated_memo: dict[
            float, tuple[Sequence[Footprint], tuple[FloatArray, FloatArray]]
        ] = {}
        g = geometry
        n = g.n_cells
        self.start_node, self.goal_node = n, n + 1
        self._n_start = g.start_cells.size
        rows = np.concatenate([g.edge_u, np.full(self._n_start, n), np.arange(n)])
        cols = np.concatenate([g.edge_v, g.start_cells, np.full(n, n + 1)])
        slot = np.arange(rows.size, dtype=np.float64) + 1.0
        graph = sp.csr_matrix((slot, (rows, cols)), shape=(n + 2, n + 2))
        # Where each of our edges sits in the CSR data array, so a cycle only assigns data.
        self._order = graph.data.astype(np.int64) - 1
        self._graph = graph
        self._start_len = np.hypot(g.centres_xy[g.start_cells, 0], g.centres_xy[g.start_cells, 1])
        # Cells each first step crosses: inside its own cell on a polar map, but on a grid the
        # step from the MAV to a neighbour's centre also crosses the MAV's own cell.
        self._start_cells_crossed = g.segments_cells(np.zeros(2), g.centres_xy[g.start_cells])
        self._inner_cells = g.start_cells
        self._outer_bearing = np.arctan2(
            g.centres_xy[g.outer_cells, 1], g.centres_xy[g.outer_cells, 0]
        )
        self._sq_dist = centre_sq_distances(g.centres_xy) if n <= _SQ_TABLE_MAX_CELLS else None
        self._forward_rad = float(
            getattr(getattr(g, "config", None), "forward_sector_rad", math.pi / 2)
        )
        self._coarse = np.asarray(g.cell_bound_m > self.config.coarse_bound_m, dtype=bool)
        # The length terms of J, the same floats every cycle.
        self._w_edge_len = self.config.w * g.edge_len_m
        self._w_start_len = self.config.w * self._start_len
        # Cells crossed by every edge, then by every first step, as one incidence: a cycle
        # flags the rows touching hard (bit 0) or soft (bit 1) occupied cells with one gather
        # and one OR per row, in place of a sparse product per flag (the same booleans: a
        # row of ones sums above 0 exactly when one of its cells is flagged).
        crossed = sp.vstack([g.edge_cells, self._start_cells_crossed], format="csr")
        self._crossed_cells = crossed.indices.astype(np.intp)
        self._crossed_starts = crossed.indptr[:-1].astype(np.intp)
        self._crossed_reduce = bool(
            np.all(np.diff(crossed.indptr) > 0) and np.all(crossed.data > 0)
        )
        self._crossed = crossed

    def inflated_points(
        self, obstacles: Sequence[Footprint], extra_margin_m: float = 0.0
    ) -> tuple[FloatArray, FloatArray]:
        """Every obstacle point (M, 2), body frame, and its keep-out radius (M,): the safety
        margin (+ ``extra_margin_m``) + k-sigma of its obstacle's ellipse."""
        if not obstacles:
            return np.zeros((0, 2)), np.zeros(0)
        # The engine asks for the same obstacles' points about five times a frame (the plan,
        # then each way check): the last answer per margin is kept, for the same tuple only
        # (immutable, and held here so its identity cannot be reused), read-only.
        memo = self._inflated_memo.get(extra_margin_m)
        if memo is not None and memo[0] is obstacles:
            return memo[1]
        grown = self.config.safety_margin_m + extra_margin_m
        k = self.config.k_sigma
        rho = [grown + k * sigma_max_m(ob.cov_xy) for ob in obstacles]
        sizes = [ob.points_xy.shape[0] for ob in obstacles]
        points = np.concatenate([ob.points_xy for ob in obstacles])
        radii = np.repeat(np.array(rho), sizes)
        if isinstance(obstacles, tuple):
            points.flags.writeable = False
            radii.flags.writeable = False
            self._inflated_memo[extra_margin_m] = (obstacles, (points, radii))
        return points, radii

    def occupancy(self, obstacles: Sequence[Footprint], extra_margin_m: float = 0.0) -> BoolArray:
        """Cells overlapped by an obstacle's points grown by margin (+ ``extra_margin_m``)
        + k-sigma."""
        if not obstacles:
            return np.zeros(self.geometry.n_cells, dtype=bool)
        sizes = [ob.points_xy.shape[0] for ob in obstacles]
        points, radii = self.inflated_points(obstacles, extra_margin_m)
        occupied = self.geometry.occupancy(points, radii, sizes)
        cfg = self.config
        if cfg.coarse_block_fraction > 0.0:
            coarse = np.flatnonzero(occupied & self._coarse)
            if coarse.size:
                frac = self.geometry.covered_fraction(
                    points, radii, cfg.coarse_bound_m, cfg.coarse_spacing_m, coarse
                )
                occupied[coarse[frac < cfg.coarse_block_fraction]] = False
        return occupied

    def plan(
        self,
        obstacles: Sequence[Footprint],
        goal_xy: ArrayLike,
        turn_radius_m: float | None = None,
        mark: Callable[[str], None] | None = None,
        cell_cost: FloatArray | None = None,
        prefer_heading_rad: float | None = None,
    ) -> PlanResult:
        """Plan from the MAV (origin) to ``goal_xy`` (unrolled body frame, metres).

        ``turn_radius_m``: the vehicle's turn radius R. A fixed wing cannot reach what lies
        inside the two circles of radius R tangent to its heading without flying round them,
        so the cells whose centre lies within ``turn_keepout`` x R of either centre (0, +-R)
        are not entered by the path (departure from the paper, which plans for a point that
        turns on the spot). They are not obstacles: ``PlanResult.occupied`` leaves them out.

        ``mark``: called with a stage's name as each stage ends ("occupancy", "risk",
        "dijkstra", "smoothing"), so a caller can time the stages; the core reads no clock.
        ``prefer_heading_rad``: with no path, the least-risk heading nearest this bearing
        (body frame, rad) within ``least_risk_hold_m`` of the best clearance.
        """
        goal = np.asarray(goal_xy, dtype=np.float64).reshape(-1)
        if goal.shape != (2,) or not np.all(np.isfinite(goal)):
            raise InvalidInputError(f"goal must be a finite (x, y) pair in metres, got {goal_xy!r}")
        occupied = self.occupancy(obstacles)
        keepout = None
        if turn_radius_m is not None and turn_radius_m > 0.0:
            keepout = self.turn_keepout(turn_radius_m, goal)
        if mark is not None:
            mark("occupancy")
        return self.plan_on(occupied, goal, obstacles, keepout, mark, cell_cost, prefer_heading_rad)

    def turn_keepout(self, turn_radius_m: float, goal: FloatArray) -> BoolArray:
        """Cells inside either turn circle (see ``plan``); a circle holding the goal is left
        out, or the goal could never be reached."""
        c = self.geometry.centres_xy
        r = turn_radius_m
        r_in = self.config.turn_keepout * r
        out = np.zeros(self.geometry.n_cells, dtype=bool)
        for side in (1.0, -1.0):
            if math.hypot(goal[0], goal[1] - side * r) <= r:
                continue
            out |= np.hypot(c[:, 0], c[:, 1] - side * r) < r_in
        # The strip behind the MAV between the two circles (x in (-2R, 0), |y| < R): the
        # circles alone leave a corridor 0.3 R wide along -x, and a path (or a smoothed
        # jump) reversing down it is a U-turn on the spot. Closed, a plan to a point behind
        # goes round one circle, so the turn's side is in the plan, not left to the follower.
        in_strip = (goal[0] < 0.0) & (goal[0] > -2.0 * r) & (abs(goal[1]) < r)
        if not in_strip:
            out |= (c[:, 0] < 0.0) & (c[:, 0] > -2.0 * r) & (np.abs(c[:, 1]) < r)
        return out

    def plan_on(
        self,
        occupied: BoolArray,
        goal: FloatArray,
        obstacles: Sequence[Footprint] = (),
        keepout: BoolArray | None = None,
        mark: Callable[[str], None] | None = None,
        cell_cost: FloatArray | None = None,
        prefer_heading_rad: float | None = None,
    ) -> PlanResult:
        """Plan on a given occupancy (N,) bool array; see ``plan``. ``keepout``: more cells
        the path may not enter, reported as free. ``mark``: see ``plan``. ``cell_cost``
        (N,): a price for entering each cell, on top of its risk (None: none).
        ``prefer_heading_rad``: see ``plan``."""
        g, cfg = self.geometry, self.config
        obstacle_occupied = occupied
        if keepout is not None:
            occupied = occupied | keepout
        n = g.n_cells
        risk = risk_measure(g.centres_xy, occupied, cfg.risk_cap_m, self._sq_dist)
        if mark is not None:
            mark("risk")
        empty_path = np.zeros((1, 2))
        goal_range = float(np.hypot(goal[0], goal[1]))
        goal_in_map = goal_range < g.radius_m
        if goal_range <= cfg.at_goal_m:
            return PlanResult(
                "at_goal",
                empty_path,
                empty_path,
                np.zeros(0, np.int64),
                0.0,
                0.0,
                goal,
                goal_in_map,
                occupied,
                risk,
            )

        # Departure (3): occupied coarse cells are passable at a price (risk 1, plus
        # ``coarse_occupied_cost`` per edge that crosses one); every other occupied cell is not.
        soft: BoolArray | None = None
        hard = occupied
        if math.isfinite(cfg.coarse_occupied_cost):
            soft = obstacle_occupied & self._coarse
            if keepout is not None:
                soft &= ~keepout
            if np.any(soft):
                hard = occupied & ~soft
            else:
                soft = None
        flags = self._row_flags(hard, soft)
        n_edges = g.n_edges
        blocked = (flags[:n_edges] & 1) > 0
        w_cell = risk[g.edge_v] + self._w_edge_len
        if cell_cost is not None:
            # ``EngineConfig.seen_plan_cost``: a price for entering a cell never looked at.
            w_cell = w_cell + cell_cost[g.edge_v]
        if soft is not None:
            crosses_soft = (flags[:n_edges] & 2) > 0
            w_cell = w_cell + cfg.coarse_occupied_cost * crosses_soft
        w_cell = np.where(blocked, np.inf, w_cell)
        sc = g.start_cells
        start_blocked = (flags[n_edges:] & 1) > 0
        w_start = np.where(start_blocked, np.inf, risk[sc] + self._w_start_len)
        if cell_cost is not None:
            w_start = w_start + cell_cost[sc]
        to_goal = np.hypot(g.centres_xy[:, 0] - goal[0], g.centres_xy[:, 1] - goal[1])
        w_goal = np.full(n, np.inf)
        goal_cell = int(g.locate(goal)) if goal_in_map else -1
        if goal_cell >= 0 and not occupied[goal_cell]:
            w_goal[goal_cell] = 0.0
        elif goal_cell >= 0:
            free = ~occupied
            w_goal[free] = cfg.goal_pull * cfg.w * to_goal[free] + 1.0
        else:
            outer = g.outer_cells
            bearing = self._outer_bearing
            off = np.abs(
                np.mod(bearing - math.atan2(goal[1], goal[0]) + math.pi, 2 * math.pi) - math.pi
            )
            outer = outer[~hard[outer] & (off <= cfg.goal_exit_half_angle_rad + 1e-9)]
            w_goal[outer] = cfg.w * to_goal[outer]
        weights = np.concatenate([w_cell, w_start, w_goal])
        self._graph.data[:] = weights[self._order]
        dist, pred = dijkstra(
            self._graph, directed=True, indices=self.start_node, return_predecessors=True
        )
        cost = float(dist[self.goal_node])
        if not math.isfinite(cost):
            if mark is not None:
                mark("dijkstra")
            heading = self._least_risk_heading(obstacles, obstacle_occupied, prefer_heading_rad)
            if mark is not None:
                mark("smoothing")
            return PlanResult(
                "no_path",
                empty_path,
                empty_path,
                np.zeros(0, np.int64),
                math.inf,
                heading,
                goal,
                goal_in_map,
                obstacle_occupied,
                risk,
                soft,
            )
        cells = []
        node = int(pred[self.goal_node])
        while node != self.start_node:
            cells.append(node)
            node = int(pred[node])
        cells_arr = np.array(cells[::-1], dtype=np.int64)
        if mark is not None:
            mark("dijkstra")
        path = np.concatenate([np.zeros((1, 2)), g.centres_xy[cells_arr], goal[None, :]])
        # Segments from every waypoint to the goal, in one call: the goal closes the raw
        # path only when the last of them is clear (and its own cell is free).
        to_goal_clear = g.segments_clear(path[:-1], goal, occupied)
        goal_blocked = goal_cell >= 0 and bool(occupied[goal_cell])
        if goal_blocked or not to_goal_clear[-1]:
            path = path[:-1]
            nodes = np.concatenate([[0], cells_arr + 1])
            to_goal = None
        else:
            nodes = np.concatenate([[0], cells_arr + 1, [-1]])
            to_goal = to_goal_clear
        # Algorithm 2 may not skip the forward first step: jumping from the MAV straight to a
        # waypoint behind the wing would undo the forward-sector start rule.
        bearing = np.abs(np.arctan2(path[:, 1], path[:, 0]))
        forward = bearing <= self._forward_rad + 1e-9
        forward[0] = True
        smoothed = smooth_path(
            g, path, occupied, nodes if g.has_pair_table else None, to_goal, forward
        )
        heading = float(np.arctan2(smoothed[1, 1], smoothed[1, 0]))
        if mark is not None:
            mark("smoothing")
        return PlanResult(
            "ok",
            path,
            smoothed,
            cells_arr,
            cost,
            heading,
            goal,
            goal_in_map,
            obstacle_occupied,
            risk,
            soft,
        )

    def _row_flags(self, hard: BoolArray, soft: BoolArray | None) -> NDArray[np.uint8]:
        """Per edge, then per first step: bit 0 when it crosses a ``hard`` cell, bit 1 when
        it crosses a ``soft`` one."""
        code = (
            hard.view(np.uint8)
            if soft is None
            else hard.view(np.uint8) | (soft.view(np.uint8) << 1)
        )
        if self._crossed_reduce:
            return np.asarray(
                np.bitwise_or.reduceat(code[self._crossed_cells], self._crossed_starts),
                dtype=np.uint8,
            )
        out: NDArray[np.uint8] = ((self._crossed @ hard.astype(np.float64)) > 0.0).astype(np.uint8)
        if soft is not None:
            out |= ((self._crossed @ soft.astype(np.float64)) > 0.0).astype(np.uint8) << 1
        return out

    def _least_risk_heading(
        self,
        obstacles: Sequence[Footprint],
        occupied: BoolArray,
        prefer_rad: float | None = None,
    ) -> float:
        """The paper's no-path heading: toward the start cell farthest from every obstacle
        point; with ``prefer_rad``, the cell nearest that bearing among those within
        ``least_risk_hold_m`` of the farthest."""
        cand = self._inner_cells
        centres = self.geometry.centres_xy[cand]
        if obstacles:
            pts = np.concatenate([ob.points_xy for ob in obstacles])
            d = centres[:, None, :] - pts[None, :, :]
            clearance = np.sqrt(np.min(np.einsum("ijk,ijk->ij", d, d), axis=1))
        else:
            clearance = np.where(occupied[cand], 0.0, 1.0)
        best = int(np.argmax(clearance))
        hold = self.config.least_risk_hold_m
        if prefer_rad is not None and hold > 0.0:
            near = np.flatnonzero(clearance >= clearance[best] - hold)
            bearing = np.arctan2(centres[near, 1], centres[near, 0])
            best = int(near[np.argmin(np.abs(wrap_angle_rad(bearing - prefer_rad)))])
        return float(np.arctan2(centres[best, 1], centres[best, 0]))


def smooth_path(
    geometry: MapGeometry,
    path_xy: FloatArray,
    occupied: BoolArray,
    nodes: IntArray | None = None,
    to_last_clear: BoolArray | None = None,
    first_allowed: BoolArray | None = None,
) -> FloatArray:
    """Algorithm 2: from the current waypoint jump to the farthest waypoint whose straight
    segment crosses no occupied cell. The next raw waypoint is taken when none is clear.

    Each step tests all the remaining waypoints from the current one at once. With ``nodes``
    (each waypoint's node id for ``geometry.nodes_clear``: 0 = MAV, i + 1 = cell i, -1 = a
    free point such as the goal, which must be last) the tests between nodes use the map's
    precomputed table; ``to_last_clear`` then gives each waypoint's test to the last point.
    ``first_allowed`` (bool per waypoint) limits the targets of the first jump.
    """
    n = path_xy.shape[0]
    if n <= 2:
        return path_xy.copy()
    out = [0]
    cur = 0
    free_last = nodes is not None and nodes[-1] < 0
    packed = np.packbits(occupied) if nodes is not None else None
    while cur < n - 1:
        if nodes is None:
            clear = geometry.segments_clear(path_xy[cur], path_xy[cur + 1 :], occupied)
        else:
            stop = n - 1 if free_last else n
            clear = geometry.nodes_clear(int(nodes[cur]), nodes[cur + 1 : stop], occupied, packed)
            if free_last:
                last = (
                    to_last_clear[cur]
                    if to_last_clear is not None
                    else geometry.segments_clear(path_xy[cur], path_xy[-1], occupied)[0]
                )
                clear = np.append(clear, bool(last))
        if cur == 0 and first_allowed is not None:
            clear = clear & first_allowed[1:]
        ok = np.flatnonzero(clear)
        cur = cur + 1 + int(ok.max()) if ok.size else cur + 1
        out.append(cur)
    return np.asarray(path_xy[out], dtype=np.float64)
