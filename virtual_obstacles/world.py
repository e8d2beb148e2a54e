"""The true obstacle world: point containment, clearances and vectorised ray casting.

Frames: NED metres. Every solid stands on the ground (down = 0) and occupies
down in [-height_m, 0]. There is no ground plane: rays that reach the ground see nothing,
because the camera is meant to report obstacles, not terrain.

Ray casting is vectorised over rays x solids: a slab test in each box's own (yawed) frame, and
for cylinders the quadratic of the infinite cylinder intersected with the height slab (which
is what hits the top cap). With a single ray origin (the camera case) solids whose bounding
sphere is beyond range or outside the cone of the rays are culled first.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from virtual_obstacles.solids import Box, Cylinder, Obstacle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

# Direction components smaller than this are treated as this (sign kept), so the slab test
# never computes 0/0; at scenario scales (km) the resulting t values are effectively infinite.
_TINY = 1e-12


class World:
    """An immutable set of obstacles with uniquely named ids.

    Geometry is packed into arrays once at construction; every query is vectorised.
    """

    __slots__ = (
        "_b_center",
        "_b_cos",
        "_b_half",
        "_b_height",
        "_b_sin",
        "_bound_center",
        "_bound_radius",
        "_by_id",
        "_c_center",
        "_c_height",
        "_c_radius",
        "_order",
        "obstacles",
    )

    def __init__(self, obstacles: Iterable[Obstacle] = ()) -> None:
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)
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
        self._b_center = np.array([o.center_ne for _, o in boxes], dtype=np.float64).reshape(-1, 2)
        self._b_half = np.array([o.size_m for _, o in boxes], dtype=np.float64).reshape(-1, 2) / 2
        yaw = np.array([o.yaw_rad for _, o in boxes], dtype=np.float64)
        self._b_cos, self._b_sin = np.cos(yaw), np.sin(yaw)
        self._b_height = np.array([o.height_m for _, o in boxes], dtype=np.float64)
        self._c_center = np.array([o.center_ne for _, o in cyls], dtype=np.float64).reshape(-1, 2)
        self._c_radius = np.array([o.radius_m for _, o in cyls], dtype=np.float64)
        self._c_height = np.array([o.height_m for _, o in cyls], dtype=np.float64)
        # Bounding spheres (internal order) for culling: centre at half height.
        centers = np.concatenate([self._b_center, self._c_center])
        heights = np.concatenate([self._b_height, self._c_height])
        horiz = np.concatenate([np.hypot(self._b_half[:, 0], self._b_half[:, 1]), self._c_radius])
        self._bound_center = np.column_stack([centers, -heights / 2.0]).reshape(-1, 3)
        self._bound_radius = np.hypot(horiz, heights / 2.0)
        for arr in (
            self._order,
            self._b_center,
            self._b_half,
            self._b_cos,
            self._b_sin,
            self._b_height,
            self._c_center,
            self._c_radius,
            self._c_height,
            self._bound_center,
            self._bound_radius,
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
    def ids(self) -> tuple[str, ...]:
        return tuple(o.id for o in self.obstacles)

    def get(self, obstacle_id: str) -> Obstacle | None:
        """The obstacle with this id, or None."""
        return self._by_id.get(obstacle_id)

    # -- point queries -----------------------------------------------------------------------

    def _box_local(self, points_ne: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Points (N, 2) in each box's frame: (x, y) arrays of shape (N, B)."""
        dn = points_ne[:, 0:1] - self._b_center[:, 0]
        de = points_ne[:, 1:2] - self._b_center[:, 1]
        return self._b_cos * dn + self._b_sin * de, -self._b_sin * dn + self._b_cos * de

    def _excess(self, points_ned: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Per point and solid (internal order): horizontal and vertical distance outside.

        Both (N, M), 0 where the point is within the footprint / within the height range.
        """
        pts = points_ned
        bx, by = self._box_local(pts[:, :2])
        qx = np.maximum(np.abs(bx) - self._b_half[:, 0], 0.0)
        qy = np.maximum(np.abs(by) - self._b_half[:, 1], 0.0)
        box_h = np.hypot(qx, qy)
        cyl_h = np.maximum(
            np.hypot(pts[:, 0:1] - self._c_center[:, 0], pts[:, 1:2] - self._c_center[:, 1])
            - self._c_radius,
            0.0,
        )
        heights = np.concatenate([self._b_height, self._c_height])
        down = pts[:, 2:3]
        # Outside the slab -height <= down <= 0 by how much.
        vert = np.maximum(np.maximum(down, -heights - down), 0.0)
        return np.concatenate([box_h, cyl_h], axis=1), vert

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

        ``origins_ned``: (3,) shared by all rays, or (N, 3). ``dirs_ned``: (N, 3) unit vectors
        (not re-normalised: distances are in units of |dir|). Hits beyond ``max_range_m`` and
        solids behind the origin are not hits; an origin inside a solid gives 0.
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
        no_hit = (np.full(n_rays, np.inf), np.full(n_rays, -1, dtype=np.intp))
        if not self.obstacles or n_rays == 0 or not max_range_m > 0.0:
            return no_hit
        if single:
            keep = self._cull(origins, dirs, max_range_m)
            if not keep.any():
                return no_hit
            o = origins.reshape(1, 3)
        else:
            keep = np.ones(len(self.obstacles), dtype=bool)
            o = origins
        n_boxes = self._b_height.shape[0]
        kb = keep[:n_boxes]
        kc = keep[n_boxes:]
        parts: list[FloatArray] = []
        if kb.any():
            parts.append(self._ray_boxes(o, dirs, kb))
        if kc.any():
            parts.append(self._ray_cylinders(o, dirs, kc))
        t = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        k = np.argmin(t, axis=1)
        dist = t[np.arange(n_rays), k]
        hit = dist <= max_range_m
        internal = np.flatnonzero(keep)[k]
        idx = np.where(hit, self._order[internal], -1).astype(np.intp)
        return np.where(hit, dist, np.inf), idx

    def _cull(self, origin: FloatArray, dirs: FloatArray, max_range_m: float) -> NDArray[np.bool_]:
        """Solids (internal order) whose bounding sphere some ray within range might reach.

        A sphere is dropped when it lies wholly beyond range, or wholly outside the cone around
        the mean ray direction that contains every ray (angle test with a small margin).
        """
        rel = self._bound_center - origin
        dist = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        radius = self._bound_radius
        keep = dist - radius <= max_range_m
        mean = dirs.sum(axis=0)
        norm = float(np.linalg.norm(mean))
        if norm > 1e-9:
            mean /= norm
            lengths = np.linalg.norm(dirs, axis=1)
            cone = float(np.arccos(np.clip((dirs @ mean / lengths).min(), -1.0, 1.0)))
            outside = dist > radius
            cos_c = np.clip((rel @ mean) / np.where(dist > 0, dist, 1.0), -1.0, 1.0)
            half = np.arcsin(np.clip(radius / np.where(outside, dist, 1.0), 0.0, 1.0))
            seen = np.arccos(cos_c) <= cone + half + 1e-6
            keep &= ~outside | seen
        return np.asarray(keep)

    def _ray_boxes(self, o: FloatArray, dirs: FloatArray, keep: NDArray[np.bool_]) -> FloatArray:
        """Slab test: entry distance (N, B_kept), inf for no hit (behind or missing)."""
        c, s = self._b_cos[keep], self._b_sin[keep]
        half = self._b_half[keep]
        height = self._b_height[keep]
        center = self._b_center[keep]
        rn = o[:, 0:1] - center[:, 0]  # (N|1, B)
        re = o[:, 1:2] - center[:, 1]
        ox = c * rn + s * re
        oy = -s * rn + c * re
        dn, de, dd = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
        dx = _nonzero(c * dn + s * de)  # (N, B)
        dy = _nonzero(-s * dn + c * de)
        inv_x, inv_y, inv_z = 1.0 / dx, 1.0 / dy, 1.0 / _nonzero(dd)
        tx1 = (-half[:, 0] - ox) * inv_x
        tx2 = (half[:, 0] - ox) * inv_x
        ty1 = (-half[:, 1] - oy) * inv_y
        ty2 = (half[:, 1] - oy) * inv_y
        oz = o[:, 2:3]
        tz1 = (-height - oz) * inv_z
        tz2 = -oz * inv_z
        t_near = np.maximum(
            np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2)), np.minimum(tz1, tz2)
        )
        t_far = np.minimum(
            np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)), np.maximum(tz1, tz2)
        )
        hit = (t_near <= t_far) & (t_far >= 0.0)
        return np.where(hit, np.maximum(t_near, 0.0), np.inf)

    def _ray_cylinders(
        self, o: FloatArray, dirs: FloatArray, keep: NDArray[np.bool_]
    ) -> FloatArray:
        """Quadratic for the side, slab for the caps: entry distance (N, C_kept), inf no hit."""
        center = self._c_center[keep]
        radius = self._c_radius[keep]
        height = self._c_height[keep]
        pn = o[:, 0:1] - center[:, 0]
        pe = o[:, 1:2] - center[:, 1]
        dn, de, dd = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
        # |p + t d|^2 = r^2 in the horizontal plane: a t^2 + 2 h t + k = 0 (h = b/2).
        a = np.maximum(dn * dn + de * de, 1e-30)  # a vertical ray gives +-huge t: the limit
        h = dn * pn + de * pe
        k = pn * pn + pe * pe - radius * radius
        disc = h * h - a * k
        root = np.sqrt(np.maximum(disc, 0.0))
        t1 = (-h - root) / a
        t2 = (-h + root) / a
        inv_z = 1.0 / _nonzero(dd)
        oz = o[:, 2:3]
        tz1 = (-height - oz) * inv_z
        tz2 = -oz * inv_z
        t_near = np.maximum(t1, np.minimum(tz1, tz2))
        t_far = np.minimum(t2, np.maximum(tz1, tz2))
        hit = (disc >= 0.0) & (t_near <= t_far) & (t_far >= 0.0)
        return np.where(hit, np.maximum(t_near, 0.0), np.inf)


def _nonzero(x: FloatArray) -> FloatArray:
    """x with components of magnitude below _TINY replaced by +-_TINY (sign kept)."""
    return np.where(np.abs(x) < _TINY, np.where(x < 0.0, -_TINY, _TINY), x)


def _as_points(values: ArrayLike, dim: int) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == dim:
        arr = arr.reshape(1, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"expected points of shape (N, {dim}), got {arr.shape}")
    return arr
