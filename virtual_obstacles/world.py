"""The true obstacle world: point containment, clearances and vectorised ray casting.

Frames: NED metres. Every solid stands on the ground (down = 0) and occupies
down in [-height_m, 0]. There is no ground plane: rays that reach the ground see nothing,
because the camera is meant to report obstacles, not terrain.

Ray casting is vectorised over rays x solids: a slab test in each box's own (yawed) frame, and
for cylinders the quadratic of the infinite cylinder intersected with the height slab (which
is what hits the top cap). With a single ray origin (the camera case) the exact tests only run
on (ray, solid) pairs that pass a cheap footprint-circle test, see ``_pairs_single_origin``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from virtual_obstacles.solids import Box, Cylinder, Obstacle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
# Elementwise helpers take arrays that broadcast together, or scalars.
_Num = FloatArray | float


class World:
    """An immutable set of obstacles with uniquely named ids.

    Geometry is packed into arrays once at construction; every query is vectorised.
    """

    __slots__ = (
        "_by_id",
        "_center",
        "_cos",
        "_half",
        "_height",
        "_n_boxes",
        "_obstacles",
        "_order",
        "_radius_h",
        "_sin",
    )

    def __init__(self, obstacles: Iterable[Obstacle] = ()) -> None:
        self._obstacles: tuple[Obstacle, ...] = tuple(obstacles)
        by_id: dict[str, Obstacle] = {}
        for obstacle in self.obstacles:
            if not isinstance(obstacle, Box | Cylinder):
                raise TypeError(f"not an obstacle: {obstacle!r}")
            if obstacle.id in by_id:
                raise ValueError(f"duplicate obstacle id {obstacle.id!r}")
            by_id[obstacle.id] = obstacle
        self._by_id = by_id
        boxes = [(i, o) for i, o in enumerate(self.obstacles) if isinstance(o, Box)]
        cyls = [(i, o) for i, o in enumerate(self.obstacles) if isinstance(o, Cylinder)]
        # Internal order is boxes then cylinders; _order maps it back to self.obstacles.
        self._order: IntArray = np.array(
            [i for i, _ in boxes] + [i for i, _ in cyls], dtype=np.intp
        )
        self._n_boxes = len(boxes)
        # Unified per-solid arrays in internal order (cylinders: cos 1, sin 0, half = radius).
        self._center = np.array(
            [o.center_ne for _, o in boxes] + [o.center_ne for _, o in cyls], dtype=np.float64
        ).reshape(-1, 2)
        self._half = np.array(
            [(o.size_m[0] / 2.0, o.size_m[1] / 2.0) for _, o in boxes]
            + [(o.radius_m, o.radius_m) for _, o in cyls],
            dtype=np.float64,
        ).reshape(-1, 2)
        yaw = np.array([o.yaw_rad for _, o in boxes] + [0.0] * len(cyls), dtype=np.float64)
        self._cos, self._sin = np.cos(yaw), np.sin(yaw)
        self._height = np.array([o.height_m for _, o in boxes] + [o.height_m for _, o in cyls])
        # Radius of the footprint's circumscribed circle (box half diagonal, cylinder radius).
        self._radius_h = np.concatenate(
            [np.hypot(self._half[: self._n_boxes, 0], self._half[: self._n_boxes, 1]),
             self._half[self._n_boxes :, 0]]
        )  # fmt: skip
        for arr in (
            self._order,
            self._center,
            self._half,
            self._cos,
            self._sin,
            self._height,
            self._radius_h,
        ):
            arr.flags.writeable = False

    # -- container protocol ------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.obstacles)

    def __iter__(self) -> Iterator[Obstacle]:
        return iter(self.obstacles)

    def __repr__(self) -> str:
        return f"World({len(self.obstacles)} obstacles: {', '.join(self.ids)})"

    @property
    def obstacles(self) -> tuple[Obstacle, ...]:
        """The obstacles, in the order given."""
        return self._obstacles

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(o.id for o in self.obstacles)

    def get(self, obstacle_id: str) -> Obstacle | None:
        """The obstacle with this id, or None."""
        return self._by_id.get(obstacle_id)

    # -- point queries -----------------------------------------------------------------------

    def _excess(self, points_ned: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Per point and solid (internal order): horizontal and vertical distance outside.

        Both (N, M), 0 where the point is within the footprint / within the height range.
        """
        dn = points_ned[:, 0:1] - self._center[:, 0]
        de = points_ned[:, 1:2] - self._center[:, 1]
        nb = self._n_boxes
        c, s = self._cos[:nb], self._sin[:nb]
        # Box: distance outside the rectangle in the box's own frame.
        qx = np.maximum(np.abs(c * dn[:, :nb] + s * de[:, :nb]) - self._half[:nb, 0], 0.0)
        qy = np.maximum(np.abs(-s * dn[:, :nb] + c * de[:, :nb]) - self._half[:nb, 1], 0.0)
        cyl = np.maximum(np.hypot(dn[:, nb:], de[:, nb:]) - self._radius_h[nb:], 0.0)
        horiz = np.concatenate([np.hypot(qx, qy), cyl], axis=1)
        down = points_ned[:, 2:3]
        # Outside the slab -height <= down <= 0 by how much.
        vert = np.maximum(np.maximum(down, -self._height - down), 0.0)
        return horiz, vert

    def contains_index(self, points_ned: ArrayLike) -> IntArray:
        """For points (N, 3) NED: index into ``obstacles`` of the first solid containing each
        point (surface included), -1 where none does. Shape (N,)."""
        pts = _as_points(points_ned, 3)
        out = np.full(pts.shape[0], -1, dtype=np.intp)
        if not self.obstacles or pts.shape[0] == 0:
            return out
        horiz, vert = self._excess(pts)
        inside = (horiz <= 0.0) & (vert <= 0.0)
        # Report the first obstacle in file order, so results do not depend on internal order.
        ranked = np.where(inside, self._order, len(self.obstacles))
        first = ranked.min(axis=1)
        return np.where(first < len(self.obstacles), first, -1).astype(np.intp)

    def contains(self, pos_ned: ArrayLike) -> str | None:
        """Id of the obstacle the NED point (3,) is inside (surface included), else None."""
        idx = int(self.contains_index(np.asarray(pos_ned, dtype=np.float64).reshape(1, 3))[0])
        return None if idx < 0 else self.obstacles[idx].id

    def horizontal_clearances_m(self, points_ne: ArrayLike) -> FloatArray:
        """Horizontal distance (m) from each point (N, 2) north/east to the nearest footprint,
        0 inside a footprint, inf with no obstacles. Shape (N,). Heights are ignored: the
        solids are taller than the flight."""
        pts = _as_points(points_ne, 2)
        if not self.obstacles:
            return np.full(pts.shape[0], np.inf)
        padded = np.column_stack([pts, np.zeros(pts.shape[0])])
        horiz, _ = self._excess(padded)
        return np.asarray(horiz.min(axis=1), dtype=np.float64)

    def horizontal_clearance_m(self, north_m: float, east_m: float) -> tuple[float, str | None]:
        """(distance m, id) of the nearest obstacle footprint; (0.0, id) inside one,
        (inf, None) with no obstacles."""
        if not self.obstacles:
            return math.inf, None
        horiz, _ = self._excess(np.array([[north_m, east_m, 0.0]]))
        k = int(np.argmin(horiz[0]))
        return float(horiz[0, k]), self.obstacles[int(self._order[k])].id

    def distances_m(self, points_ned: ArrayLike) -> FloatArray:
        """3-D Euclidean distance (m) from each NED point (N, 3) to the nearest solid, 0 inside,
        inf with no obstacles. Shape (N,)."""
        pts = _as_points(points_ned, 3)
        if not self.obstacles:
            return np.full(pts.shape[0], np.inf)
        horiz, vert = self._excess(pts)
        return np.asarray(np.hypot(horiz, vert).min(axis=1), dtype=np.float64)

    def distance_m(self, pos_ned: ArrayLike) -> float:
        """3-D distance (m) from one NED point to the nearest solid (0 inside, inf if empty)."""
        return float(self.distances_m(np.asarray(pos_ned, dtype=np.float64).reshape(1, 3))[0])

    # -- ray casting -------------------------------------------------------------------------

    def raycast(
        self, origins_ned: ArrayLike, dirs_ned: ArrayLike, max_range_m: float
    ) -> FloatArray:
        """Distance (m) along each ray to the first solid it enters, inf for no hit.

        ``origins_ned``: (3,) shared by all rays, or (N, 3). ``dirs_ned``: (N, 3) or (3,) unit
        vectors. Hits beyond ``max_range_m`` and solids behind the origin are not hits; an
        origin inside a solid gives 0. A ray grazing exactly along a face plane is a miss.
        """
        return self.raycast_hits(origins_ned, dirs_ned, max_range_m)[0]

    def raycast_hits(
        self, origins_ned: ArrayLike, dirs_ned: ArrayLike, max_range_m: float
    ) -> tuple[FloatArray, IntArray]:
        """Like ``raycast``, also returning the index into ``obstacles`` of the solid hit
        (-1 for no hit). Both shape (N,)."""
        dirs = _as_points(dirs_ned, 3)
        n_rays = dirs.shape[0]
        origins = np.asarray(origins_ned, dtype=np.float64)
        single = origins.shape == (3,)
        if not single and origins.shape != (n_rays, 3):
            raise ValueError(f"origins must be (3,) or ({n_rays}, 3), got {origins.shape}")
        if not self.obstacles or n_rays == 0 or not max_range_m > 0.0:
            return np.full(n_rays, np.inf), np.full(n_rays, -1, dtype=np.intp)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if single:
                ray, solid, t = self._pairs_single_origin(origins, dirs, max_range_m)
            else:
                ray, solid, t = self._pairs_dense(origins, dirs)
        hit = t <= max_range_m
        ray, solid, t = ray[hit], solid[hit], t[hit]
        # Nearest hit per ray (an unbuffered minimum; ties between touching solids go to
        # either one).
        dist = np.full(n_rays, np.inf)
        np.minimum.at(dist, ray, t)
        winner = t == dist[ray]
        index = np.full(n_rays, -1, dtype=np.intp)
        index[ray[winner]] = self._order[solid[winner]]
        return dist, index

    def _pairs_single_origin(
        self, origin: FloatArray, dirs: FloatArray, max_range_m: float
    ) -> tuple[IntArray, IntArray, FloatArray]:
        """Candidate (ray, solid) pairs for one origin and their entry distances.

        Solids whose footprint circle is beyond range are dropped; then a ray is a candidate
        for a solid only if its horizontal line passes within the footprint's circumscribed
        circle, heading towards it (two matrix products for all rays x solids, in float32
        with a generous margin: it is only a filter). The exact float64 tests run on the
        surviving pairs only, which is what keeps big images cheap.
        """
        rel = self._center - origin[:2]  # (M, 2) footprint centre minus origin
        dist_h = np.hypot(rel[:, 0], rel[:, 1])
        # (A cull by the cone of all rays was tried: it costs more than it saves.)
        kept = np.flatnonzero(dist_h - self._radius_h <= max_range_m)
        k = kept.shape[0]
        if k == 0:
            return _NO_PAIRS
        rk = rel[kept]
        # Margin covers float32 rounding (~1e-7 relative) many times over.
        radius = self._radius_h[kept] + 0.05 + 1e-5 * dist_h[kept]
        # Within 1 m of the circle the heading test is skipped (all rays are candidates), so
        # elsewhere |dot| is far from zero and its sign is safe in float32.
        near = dist_h[kept] <= radius + 1.0
        cross_cols = np.zeros((3, k), dtype=np.float32)
        cross_cols[0], cross_cols[1] = rk[:, 1], -rk[:, 0]
        dot_cols = np.zeros((3, k), dtype=np.float32)
        dot_cols[0], dot_cols[1] = rk[:, 0], rk[:, 1]
        dirs32 = dirs.astype(np.float32)
        cross = dirs32 @ cross_cols  # (N, k): |u_h| x perpendicular distance of the centre
        np.abs(cross, out=cross)
        speed_h = np.hypot(dirs32[:, 0], dirs32[:, 1])[:, None]
        cand = cross <= speed_h * radius.astype(np.float32)
        cand &= ((dirs32 @ dot_cols) >= 0.0) | near
        flat = np.flatnonzero(cand)
        ray = flat // k  # (np.divmod is several times slower on integers)
        kk = flat - ray * k
        if ray.shape[0] == 0:
            return _NO_PAIRS
        solid = kept[kk]
        # Per kept solid, as rows (so one gather serves every pair): the origin in the solid's
        # own (yawed) frame, its yaw, footprint half sizes and height.
        cos_k, sin_k = self._cos[kept], self._sin[kept]
        table = np.stack(
            [
                cos_k * -rk[:, 0] + sin_k * -rk[:, 1],
                -sin_k * -rk[:, 0] + cos_k * -rk[:, 1],
                cos_k,
                sin_k,
                self._half[kept, 0],
                self._half[kept, 1],
                self._height[kept],
            ]
        )
        ox, oy, c, s, hx, hy, h = np.take(table, kk, axis=1)
        dn, de, dd = np.take(dirs.T, ray, axis=1)
        oz = origin[2]
        if kept[-1] < self._n_boxes:  # only boxes (the usual case): no split needed
            return (
                ray,
                solid,
                _box_entry(ox, oy, oz, c * dn + s * de, c * de - s * dn, dd, hx, hy, h),
            )
        is_box = solid < self._n_boxes
        t = np.empty(ray.shape[0])
        b = np.flatnonzero(is_box)
        if b.shape[0]:
            cb, sb, dnb, deb = c[b], s[b], dn[b], de[b]
            t[b] = _box_entry(
                ox[b], oy[b], oz, cb * dnb + sb * deb, cb * deb - sb * dnb, dd[b],
                hx[b], hy[b], h[b],
            )  # fmt: skip
        cyl = np.flatnonzero(~is_box)
        if cyl.shape[0]:
            # Cylinders have yaw 0, so (ox, oy) is the origin minus the axis, north/east.
            t[cyl] = _cylinder_entry(
                ox[cyl], oy[cyl], oz, dn[cyl], de[cyl], dd[cyl], hx[cyl], h[cyl]
            )
        return ray, solid, t

    def _pairs_dense(
        self, origins: FloatArray, dirs: FloatArray
    ) -> tuple[IntArray, IntArray, FloatArray]:
        """Every (ray, solid) pair for per-ray origins (N, 3): entry distances (N, M) flat."""
        n, m = dirs.shape[0], self._center.shape[0]
        rel_n = origins[:, 0:1] - self._center[:, 0]  # (N, M): origin minus centre
        rel_e = origins[:, 1:2] - self._center[:, 1]
        dn, de, dd = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
        t = np.full((n, m), np.inf)
        nb = self._n_boxes
        if nb:
            c, s = self._cos[:nb], self._sin[:nb]
            t[:, :nb] = _box_entry(
                c * rel_n[:, :nb] + s * rel_e[:, :nb],
                -s * rel_n[:, :nb] + c * rel_e[:, :nb],
                origins[:, 2:3],
                c * dn + s * de,
                -s * dn + c * de,
                dd,
                self._half[:nb, 0], self._half[:nb, 1], self._height[:nb],
            )  # fmt: skip
        if m > nb:
            t[:, nb:] = _cylinder_entry(
                rel_n[:, nb:], rel_e[:, nb:], origins[:, 2:3], dn, de, dd,
                self._radius_h[nb:], self._height[nb:],
            )  # fmt: skip
        ray = np.repeat(np.arange(n, dtype=np.intp), m)
        solid = np.tile(np.arange(m, dtype=np.intp), n)
        return ray, solid, t.reshape(-1)


_NO_PAIRS: tuple[IntArray, IntArray, FloatArray] = (
    np.zeros(0, dtype=np.intp),
    np.zeros(0, dtype=np.intp),
    np.zeros(0),
)


def _box_entry(
    ox: _Num,
    oy: _Num,
    oz: _Num,
    dx: _Num,
    dy: _Num,
    dz: _Num,
    half_x: _Num,
    half_y: _Num,
    height: _Num,
) -> FloatArray:
    """Slab test in the box frame (elementwise, broadcasting): entry distance or inf.

    Origin (ox, oy, oz) and direction (dx, dy, dz) in the box frame (x along the yawed north
    extent, z down); the box is |x| <= half_x, |y| <= half_y, -height <= z <= 0. Division by
    a zero direction component gives +-inf, which is the right slab interval; 0/0 (an origin
    exactly on a face plane, ray parallel to it) gives NaN and so a miss. Call under
    ``np.errstate(divide="ignore", invalid="ignore")``.
    """
    hx, hy, h = half_x, half_y, height
    tx1 = (-hx - ox) / dx
    tx2 = (hx - ox) / dx
    ty1 = (-hy - oy) / dy
    ty2 = (hy - oy) / dy
    tz1 = (-h - oz) / dz
    tz2 = (0.0 - oz) / dz
    t_near = np.maximum(
        np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2)), np.minimum(tz1, tz2)
    )
    t_far = np.minimum(np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)), np.maximum(tz1, tz2))
    hit = (t_near <= t_far) & (t_far >= 0.0)
    return np.where(hit, np.maximum(t_near, 0.0), np.inf)


def _cylinder_entry(
    pn: _Num,
    pe: _Num,
    oz: _Num,
    dn: _Num,
    de: _Num,
    dz: _Num,
    radius: _Num,
    height: _Num,
) -> FloatArray:
    """Vertical cylinder, elementwise: entry distance or inf.

    (pn, pe): origin minus axis (north, east); the side is the quadratic
    |p + t d_h|^2 = r^2, the caps the slab -height <= z <= 0, and the solid their overlap
    (so a ray through the top cap enters at the cap). Same errstate as ``_box_entry``.
    """
    pn_, pe_, dn_, de_ = pn, pe, dn, de
    a = dn_ * dn_ + de_ * de_
    half_b = dn_ * pn_ + de_ * pe_
    c = pn_ * pn_ + pe_ * pe_ - radius * radius
    disc = half_b * half_b - a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    vertical = a <= 0.0
    # A vertical ray is inside the side for all t if it starts within the circle, else never.
    a_safe = np.where(vertical, 1.0, a)
    t1 = np.where(vertical, np.where(c <= 0.0, -np.inf, np.inf), (-half_b - root) / a_safe)
    t2 = np.where(vertical, np.where(c <= 0.0, np.inf, -np.inf), (-half_b + root) / a_safe)
    tz1 = (-height - oz) / dz
    tz2 = (0.0 - oz) / dz
    t_near = np.maximum(t1, np.minimum(tz1, tz2))
    t_far = np.minimum(t2, np.maximum(tz1, tz2))
    hit = (disc >= 0.0) & (t_near <= t_far) & (t_far >= 0.0)
    return np.where(hit, np.maximum(t_near, 0.0), np.inf)


def _as_points(values: ArrayLike, dim: int) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr.reshape(1, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"expected points of shape (N, {dim}), got {arr.shape}")
    return arr
