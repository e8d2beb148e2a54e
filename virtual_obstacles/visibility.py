"""Shortest horizontal paths around grown obstacle footprints, by a visibility graph.

Frame and units: the horizontal plane of the local NED frame, points as (north, east) metres.
Heights are ignored: the solids are taller than the flight (as in
``World.horizontal_clearances_m``), so a path must go around a footprint, never over it.

Each footprint is grown by a clearance ``grow_m`` and replaced by a convex polygon that
*contains* the grown shape (circumscribed, see ``footprint_polygons``): a path found here keeps
at least ``grow_m`` from every footprint, and is at most slightly longer than the true one.

The shortest path around convex polygons bends only at polygon vertices, and only where it is
tangent to that polygon. So the graph has the polygon vertices (those not inside another
polygon: overlapping polygons form one obstacle, and a vertex inside a neighbour is no place to
turn) plus the mission points, and keeps a segment when it is tangent to the polygon at each
vertex end and does not cross any polygon interior. The tangency filter (the "reduced"
visibility graph) removes about 98 % of the vertex pairs before the costlier crossing tests
(a bounding-circle pre-filter, then clipping against the polygon's half-planes), which keeps
~60 obstacles (~1000 vertices) under 0.1 s. Dijkstra (``scipy.sparse.csgraph``) then runs
once per leg.

Mission points inside a grown polygon (a waypoint closer than ``grow_m`` to an obstacle, say)
are allowed. Without a rule such a point would make every path impossible, although the
aircraft can still fly there; ignoring the polygon would let a segment from the point run
straight through the obstacle. So for the segments that end at such a point, each polygon
holding it is shrunk until the point lies on its boundary (grown only by the point's own
clearance): the path leaves the point without getting closer to that obstacle than the point
already is, and keeps the full clearance everywhere else. Only a point inside a footprint
itself (its polygon at grow 0) makes those segments ignore that obstacle.

Limitation: polygons that merely touch (grow 0 on abutting boxes) leave a zero-width seam a path
may pass through; with any positive grow abutting footprints overlap and the seam closes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from virtual_obstacles.solids import Box, Cylinder, Obstacle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

#: A segment "crosses the interior" of a polygon when it passes deeper than this (m) inside.
#: Segments along an edge or through a vertex do not; a point this close to the boundary is
#: not inside. Far above float64 rounding at kilometre coordinates (~1e-13 m), far below any
#: distance that matters to a flight.
INTERIOR_EPS_M = 1e-6

#: Consecutive polygon vertices closer than this (m) are merged (a box grown by 0 would
#: otherwise repeat each corner once per corner tangent).
_MERGE_M = 1e-7

#: Vertex pairs handled per block of the crossing test (bounds temporary memory).
_BLOCK = 4096


# -- polygons --------------------------------------------------------------------------------


def _halfplanes(
    obstacle: Obstacle, grow_m: float, circle_sides: int
) -> tuple[FloatArray, FloatArray]:
    """Unit outward normals (K, 2) and offsets (K,) (m) of the tangent lines ``u . p = b``
    bounding the grown footprint: ``b`` is the support function of the grown shape along
    ``u``, so every line touches it and their intersection contains it."""
    if isinstance(obstacle, Cylinder):
        theta = 2.0 * math.pi * np.arange(circle_sides) / circle_sides
        normals = np.column_stack([np.cos(theta), np.sin(theta)])
        support = np.full(circle_sides, obstacle.radius_m + grow_m)
    elif isinstance(obstacle, Box):
        # The four edge normals plus per corner m - 1 normals between them (the rounded
        # corner of the Minkowski sum with the disc), 4 m >= circle_sides in all.
        per_corner = -(-circle_sides // 4)
        theta = obstacle.yaw_rad + (math.pi / 2.0) * np.arange(4 * per_corner) / per_corner
        normals = np.column_stack([np.cos(theta), np.sin(theta)])
        c, s = math.cos(obstacle.yaw_rad), math.sin(obstacle.yaw_rad)
        hx, hy = obstacle.size_m[0] / 2.0, obstacle.size_m[1] / 2.0
        # Support of the rectangle along u: hx |u . x_axis| + hy |u . y_axis| (box frame axes
        # as in Box.corners_ne), plus grow_m for the disc.
        along_x = np.abs(normals[:, 0] * c + normals[:, 1] * s)
        along_y = np.abs(-normals[:, 0] * s + normals[:, 1] * c)
        support = hx * along_x + hy * along_y + grow_m
    else:
        raise TypeError(f"not an obstacle: {obstacle!r}")
    offsets = normals @ np.asarray(obstacle.center_ne, dtype=np.float64) + support
    return normals, offsets


def _vertices(normals: FloatArray, offsets: FloatArray) -> FloatArray:
    """Vertices (K', 2) where consecutive tangent lines meet (Cramer's rule), coincident
    neighbours merged."""
    u0, b0 = normals, offsets
    u1, b1 = np.roll(normals, -1, axis=0), np.roll(offsets, -1)
    det = u0[:, 0] * u1[:, 1] - u0[:, 1] * u1[:, 0]  # sin of the step angle, > 0
    verts = np.column_stack(
        [(b0 * u1[:, 1] - u0[:, 1] * b1) / det, (u0[:, 0] * b1 - b0 * u1[:, 0]) / det]
    )
    step = np.hypot(*(verts - np.roll(verts, 1, axis=0)).T)
    keep = step > _MERGE_M
    return verts[keep] if keep.any() else verts[:1]


def _check_grow(grow_m: float, circle_sides: int) -> tuple[float, int]:
    grow = float(grow_m)
    if not (math.isfinite(grow) and grow >= 0.0):
        raise ValueError(f"grow_m must be finite and >= 0, got {grow_m!r}")
    if isinstance(circle_sides, bool) or int(circle_sides) != circle_sides or circle_sides < 3:
        raise ValueError(f"circle_sides must be an integer >= 3, got {circle_sides!r}")
    return grow, int(circle_sides)


def footprint_polygons(
    obstacles: Iterable[Obstacle], grow_m: float, circle_sides: int = 16
) -> list[FloatArray]:
    """Each obstacle footprint grown by ``grow_m`` (m), as a convex polygon (K, 2) of
    (north, east) vertices in metres, in the order of ``obstacles``.

    The polygon contains the true grown shape (it is circumscribed, never inscribed), so a
    path that avoids it keeps at least ``grow_m`` from the footprint:

    - cylinder: the regular ``circle_sides``-gon circumscribing the circle of radius
      ``radius_m + grow_m`` (circumradius ``(radius_m + grow_m) / cos(pi / circle_sides)``),
      one edge facing north;
    - box: the rectangle's edges pushed out by ``grow_m``, each corner rounded by the lines
      tangent to the corner's quarter circle every 90 / m degrees, ``m = ceil(circle_sides /
      4)`` (the arc vertices lie ``grow_m / cos(pi / (4 m))`` from the corner). With
      ``grow_m = 0`` this is the footprint rectangle itself.

    Excess over the true shape is at most ``(radius_m + grow_m) (1 / cos(pi / n) - 1)`` for a
    cylinder, ``grow_m (1 / cos(pi / (4 m)) - 1)`` for a box (2 % with the default 16).
    Vertices run counter-clockwise in the (north, east) coordinate plane, i.e. clockwise
    seen from above on a north-up map.
    """
    grow, sides = _check_grow(grow_m, circle_sides)
    return [_vertices(*_halfplanes(o, grow, sides)) for o in obstacles]


@dataclass(frozen=True, slots=True)
class _Field:
    """Grown polygons packed for vectorised tests.

    ``normals`` (P, K, 2), ``offsets`` (P, K) m: tangent lines, offsets already moved in by
    ``INTERIOR_EPS_M`` (polygons padded to K lines by repeating one: harmless for an
    intersection of half-planes). ``centre`` (P, 2), ``radius`` (P,) m: a circle around each
    polygon, for a cheap pre-filter. ``verts`` (N, 2) every polygon's vertices (north, east),
    ``owner`` (N,) their polygon, ``to_prev``/``to_next`` (N, 2) unit vectors along the two
    polygon edges leaving each vertex.
    """

    normals: FloatArray
    offsets: FloatArray
    centre: FloatArray
    radius: FloatArray
    verts: FloatArray
    owner: IntArray
    to_prev: FloatArray
    to_next: FloatArray

    @property
    def n_polygons(self) -> int:
        return int(self.offsets.shape[0])


def _unit(v: FloatArray) -> FloatArray:
    return v / np.hypot(v[:, 0], v[:, 1])[:, None]


def _pack(obstacles: tuple[Obstacle, ...], grow_m: float, circle_sides: int) -> _Field:
    planes = [_halfplanes(o, grow_m, circle_sides) for o in obstacles]
    n_poly = len(planes)
    if n_poly == 0:
        empty, none = np.zeros((0, 2)), np.zeros(0, dtype=np.intp)
        return _Field(
            np.zeros((0, 1, 2)), np.zeros((0, 1)), empty, np.zeros(0), empty, none, empty, empty
        )
    k_max = max(len(b) for _, b in planes)
    normals = np.zeros((n_poly, k_max, 2))
    offsets = np.zeros((n_poly, k_max))
    centre = np.zeros((n_poly, 2))
    radius = np.zeros(n_poly)
    polygons: list[FloatArray] = []
    for p, (u, b) in enumerate(planes):
        k = len(b)
        normals[p, :k], offsets[p, :k] = u, b - INTERIOR_EPS_M
        normals[p, k:], offsets[p, k:] = u[-1], b[-1] - INTERIOR_EPS_M
        v = _vertices(u, b)
        centre[p] = v.mean(axis=0)
        radius[p] = float(np.max(np.hypot(*(v - centre[p]).T)))
        polygons.append(v)
    verts = np.concatenate(polygons)
    owner = np.concatenate([np.full(len(v), p, dtype=np.intp) for p, v in enumerate(polygons)])
    to_prev = np.concatenate([_unit(np.roll(v, 1, axis=0) - v) for v in polygons])
    to_next = np.concatenate([_unit(np.roll(v, -1, axis=0) - v) for v in polygons])
    return _Field(normals, offsets, centre, radius, verts, owner, to_prev, to_next)


def _margin(field: _Field, points_ne: FloatArray) -> FloatArray:
    """(Q, P): how far (m) point q is outside polygon p shrunk by ``INTERIOR_EPS_M``, along
    the worst tangent line (<= 0: inside it, i.e. deeper than the eps in the polygon)."""
    if field.n_polygons == 0 or points_ne.shape[0] == 0:
        return np.full((points_ne.shape[0], field.n_polygons), np.inf)
    depth = np.einsum("qd,pkd->qpk", points_ne, field.normals) - field.offsets
    return np.asarray(depth.max(axis=2))


def _inside(field: _Field, points_ne: FloatArray) -> BoolArray:
    """(Q, P): point q lies in polygon p deeper than ``INTERIOR_EPS_M``."""
    return np.asarray(_margin(field, points_ne) <= 0.0)


def _relief(field: _Field, points_ne: FloatArray, grow_m: float) -> tuple[BoolArray, FloatArray]:
    """For segments ending at each point (Q, 2): which polygons count (Q, P) and the shift
    (Q, P) (m, <= 0) of their offsets. A polygon holding the point is shrunk until the point
    is on its boundary (grown by the point's own clearance only); one whose footprint
    polygon (grow 0) holds the point cannot shrink enough and is ignored."""
    margin = _margin(field, points_ne)
    holding = margin <= 0.0
    # Offsets move by (margin - eps): the point lands on the unshrunk boundary.
    shift = np.where(holding, margin - INTERIOR_EPS_M, 0.0)
    active = ~(holding & (grow_m + shift <= 0.0))
    return np.asarray(active), np.asarray(shift)


def _blocked(
    field: _Field,
    a_ne: FloatArray,
    b_ne: FloatArray,
    active: BoolArray | None = None,
    shift: FloatArray | None = None,
) -> BoolArray:
    """(E,): segment a_e -> b_e crosses the interior of an (active) polygon, its offsets
    moved by ``shift`` (P,) m when given (see ``_relief``).

    Pre-filter: the segment passes within a polygon's bounding circle. Exact test on the pairs
    left (Cyrus-Beck clipping): the segment meets the polygon shrunk by ``INTERIOR_EPS_M``
    iff the parameter interval allowed by every half-plane is non-empty.
    """
    n_edges = a_ne.shape[0]
    out = np.zeros(n_edges, dtype=bool)
    if field.n_polygons == 0 or n_edges == 0:
        return out
    polys = np.arange(field.n_polygons) if active is None else np.flatnonzero(active)
    if polys.size == 0:
        return out
    centre, radius = field.centre[polys], field.radius[polys]
    for lo in range(0, n_edges, _BLOCK):
        a, b = a_ne[lo : lo + _BLOCK], b_ne[lo : lo + _BLOCK]
        d = b - a
        length2 = np.maximum(np.einsum("ed,ed->e", d, d), 1e-300)
        # Closest point of each segment to each circle centre, (E, P).
        rel_n = centre[None, :, 0] - a[:, None, 0]
        rel_e = centre[None, :, 1] - a[:, None, 1]
        t = np.clip((rel_n * d[:, None, 0] + rel_e * d[:, None, 1]) / length2[:, None], 0, 1)
        gap2 = (rel_n - t * d[:, None, 0]) ** 2 + (rel_e - t * d[:, None, 1]) ** 2
        e_idx, p_idx = np.nonzero(gap2 <= (radius + 1e-3) ** 2)
        if e_idx.size == 0:
            continue
        u = field.normals[polys[p_idx]]  # (C, K, 2)
        offsets = field.offsets[polys[p_idx]]
        if shift is not None:
            offsets = offsets + shift[polys[p_idx], None]
        num = offsets - np.einsum("ckd,cd->ck", u, a[e_idx])
        den = np.einsum("ckd,cd->ck", u, d[e_idx])
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            ratio = num / den  # +-inf for (near-)parallel lines: handled by the signs of den
        t_hi = np.min(np.where(den > 0.0, ratio, np.inf), axis=1, initial=1.0)
        t_lo = np.max(np.where(den < 0.0, ratio, -np.inf), axis=1, initial=0.0)
        parallel_out = np.any((den == 0.0) & (num < 0.0), axis=1)
        hit = (t_lo <= t_hi) & ~parallel_out
        out[lo + e_idx[hit]] = True
    return out


def _tangent(field: _Field, vertex: IntArray, d_ne: FloatArray) -> BoolArray:
    """(E,): the line through ``verts[vertex]`` along ``d_ne`` leaves both polygon neighbours
    of that vertex on one side (touching allowed): a shortest path can only bend there.

    Only a filter: the crossing test decides what is free. So the tolerance errs towards
    "tangent" (an extra candidate costs a crossing test; a lost one could lose the path).
    """
    e_prev, e_next = field.to_prev[vertex], field.to_next[vertex]
    dn, de = d_ne[:, 0], d_ne[:, 1]
    c_prev = dn * e_prev[:, 1] - de * e_prev[:, 0]  # |d| sin(angle to the edge)
    c_next = dn * e_next[:, 1] - de * e_next[:, 0]
    # Opposite signs, beyond sin(a) sin(b) = -1e-9 (so nearly collinear edges pass).
    return np.asarray(c_prev * c_next >= -1e-9 * (dn * dn + de * de))


def _tangent_pairs(field: _Field, usable: IntArray) -> tuple[IntArray, IntArray]:
    """Pairs (i < j) of ``usable`` positions whose segment is tangent at both vertices.

    The same test as ``_tangent``, on row blocks of the (U, U) pair matrix by broadcasting:
    several times faster than gathering per pair, for ~1000 vertices.
    """
    verts = field.verts[usable]
    e_prev, e_next = field.to_prev[usable], field.to_next[usable]
    n_use = usable.size
    out_i: list[IntArray] = []
    out_j: list[IntArray] = []
    cols = np.arange(n_use)
    for lo in range(0, n_use, 256):
        hi = min(lo + 256, n_use)
        dn = verts[None, :, 0] - verts[lo:hi, None, 0]
        de = verts[None, :, 1] - verts[lo:hi, None, 1]
        tol = -1e-9 * (dn * dn + de * de)
        ok = cols[None, :] > np.arange(lo, hi)[:, None]
        for prev, nxt in ((e_prev[lo:hi, None], e_next[lo:hi, None]), (e_prev[None], e_next[None])):
            c_prev = dn * prev[..., 1] - de * prev[..., 0]
            c_next = dn * nxt[..., 1] - de * nxt[..., 0]
            ok &= c_prev * c_next >= tol
        i, j = np.nonzero(ok)
        out_i.append(i + lo)
        out_j.append(j)
    if not out_i:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    return np.concatenate(out_i).astype(np.intp), np.concatenate(out_j).astype(np.intp)


def _as_points(points_ne: ArrayLike) -> FloatArray:
    pts = np.asarray(points_ne, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"points_ne must be (K, 2) with K >= 1, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points_ne must be finite")
    return pts


def _lengths(a_ne: FloatArray, b_ne: FloatArray) -> FloatArray:
    # Dijkstra on sparse input would drop explicit zeros; coincident nodes get a tiny weight.
    lengths: FloatArray = np.maximum(np.hypot(*(b_ne - a_ne).T), 1e-12)
    return lengths


def shortest_path(
    obstacles: Iterable[Obstacle],
    points_ne: ArrayLike,
    grow_m: float,
    *,
    circle_sides: int = 16,
) -> tuple[float, FloatArray]:
    """Shortest path (m) through ``points_ne`` (K, 2) (north, east, metres) in order (start,
    waypoint 1, ..., final) that keeps out of every footprint grown by ``grow_m`` (m).

    Returns ``(length_m, path_ne)``: path vertices (M, 2) from the first point to the last,
    every given point included; ``(inf, empty (0, 2))`` when some leg has no path. Footprints
    are the circumscribed polygons of ``footprint_polygons(obstacles, grow_m,
    circle_sides)``, so the length is an upper bound of the true one (within the 2 %
    polygon excess of the default 16 sides). Polygons may overlap. A point inside a grown
    polygon is allowed: for the segments ending at it that polygon shrinks to put the point on
    its boundary (see the module docstring). One point gives ``(0.0, the point)``.
    """
    grow, sides = _check_grow(grow_m, circle_sides)
    pts = _as_points(points_ne)
    if pts.shape[0] == 1:
        return 0.0, pts.copy()
    field = _pack(tuple(obstacles), grow, sides)
    n_poly = field.n_polygons

    # Usable vertices: not inside another polygon (inside its own they never are).
    inside_v = _inside(field, field.verts)
    if n_poly:
        inside_v[np.arange(len(field.owner)), field.owner] = False
    usable = np.flatnonzero(~inside_v.any(axis=1))
    n_use = usable.size

    # Vertex-vertex edges: tangent at both ends, then not crossing any interior.
    ii, jj = _tangent_pairs(field, usable)
    vi, vj = usable[ii], usable[jj]
    free = ~_blocked(field, field.verts[vi], field.verts[vj])
    vv_i, vv_j = ii[free], jj[free]
    vv_w = _lengths(field.verts[vi[free]], field.verts[vj[free]])

    # Point-vertex edges, per point: tangent at the vertex; polygons holding the point shrunk.
    active, shift = _relief(field, pts, grow)  # (K, P) each
    point_edges: list[tuple[IntArray, FloatArray]] = []
    for k in range(pts.shape[0]):
        a = np.repeat(pts[k : k + 1], n_use, axis=0)
        b = field.verts[usable]
        # From inside a polygon no segment to its own vertices is tangent; keep them all.
        ok = _tangent(field, usable, a - b) | (shift[k] < 0.0)[field.owner[usable]]
        ok[ok] = ~_blocked(field, a[ok], b[ok], active[k], shift[k])
        local = np.flatnonzero(ok)
        point_edges.append((local, _lengths(a[local], b[local])))

    total = 0.0
    path: list[FloatArray] = [pts[:1]]
    for k in range(pts.shape[0] - 1):
        relief = (active[k] & active[k + 1], np.minimum(shift[k], shift[k + 1]))
        leg = _leg(field, usable, pts, k, (vv_i, vv_j, vv_w), point_edges, relief)
        if leg is None:
            return math.inf, np.zeros((0, 2))
        length_m, leg_ne = leg
        total += length_m
        path.append(leg_ne[1:])
    return total, np.concatenate(path)


def _leg(
    field: _Field,
    usable: IntArray,
    pts: FloatArray,
    k: int,
    vv: tuple[IntArray, IntArray, FloatArray],
    point_edges: list[tuple[IntArray, FloatArray]],
    relief: tuple[BoolArray, FloatArray],
) -> tuple[float, FloatArray] | None:
    """Shortest path of leg k (pts[k] -> pts[k + 1]): (length m, vertices) or None.
    ``relief``: (active, shift) for the direct segment, the smaller of both ends'."""
    a_ne, b_ne = pts[k], pts[k + 1]
    if np.array_equal(a_ne, b_ne):
        return 0.0, np.stack([a_ne, b_ne])
    n_use = usable.size
    src, dst = n_use, n_use + 1  # the leg's two points follow the usable vertices
    rows, cols, weights = [vv[0]], [vv[1]], [vv[2]]
    for node, (local, w) in ((src, point_edges[k]), (dst, point_edges[k + 1])):
        rows.append(np.full(local.size, node, dtype=np.intp))
        cols.append(local)
        weights.append(w)
    if not _blocked(field, a_ne[None], b_ne[None], *relief)[0]:
        rows.append(np.array([src], dtype=np.intp))
        cols.append(np.array([dst], dtype=np.intp))
        weights.append(_lengths(a_ne[None], b_ne[None]))
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
        shape=(n_use + 2, n_use + 2),
    ).tocsr()
    dist, pred = dijkstra(graph, directed=False, indices=src, return_predecessors=True)
    if not math.isfinite(float(dist[dst])):
        return None
    order = [dst]
    while order[-1] != src:
        order.append(int(pred[order[-1]]))
    nodes = np.concatenate([field.verts[usable], pts[k : k + 2]])
    return float(dist[dst]), nodes[order[::-1]]


def is_solvable(obstacles: Iterable[Obstacle], points_ne: ArrayLike, clearance_m: float) -> bool:
    """A path through ``points_ne`` (K, 2) (north, east, m) in order exists that keeps at
    least ``clearance_m`` (m) from every footprint: ``shortest_path`` with that grow is
    finite. Conservative (circumscribed polygons): True is a guarantee; a gap within the 2 %
    polygon excess of ``clearance_m`` may be reported closed."""
    return math.isfinite(shortest_path(obstacles, points_ne, clearance_m)[0])
