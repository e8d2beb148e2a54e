"""Perception: a TTC depth map -> obstacles localised in the unrolled body frame (Sec. II-A).

Each seen pixel gives a point at range TTC x airspeed along its eq. (1) ray. Because the
camera is strap-down, the image turns by -roll when the MAV banks; rotating the points by
the attitude the frame was taken at (``body_to_unrolled``) undoes that, so the map is built
in the unrolled body frame. Points are grouped into obstacles by connected components over
the 8-neighbourhood of the image, two neighbouring pixels joining when their 3-D points are
close (so an obstacle behind another one stays separate even where they overlap in the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from gcs_guidance.core.depth_map import DepthMap, ray_dirs_body
from gcs_guidance.core.geometry import body_to_unrolled
from gcs_guidance.core.uncertainty import SweetSpotModel, polar_cov_to_cart

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PerceptionConfig:
    """Grouping parameters.

    ``join_abs_m`` + ``join_rel`` x range: largest 3-D gap between neighbouring pixels' points
    of one obstacle (a box face seen at a grazing angle spreads its pixels far in depth).
    ``voxel_m``: the horizontal points of an obstacle are thinned to one per voxel, since
    many pixels of a vertical face project onto the same spot of the plane.
    ``max_range_m``: points beyond it are ignored.
    """

    join_abs_m: float = 5.0
    join_rel: float = 0.15
    voxel_m: float = 1.0
    min_pixels: int = 1
    max_range_m: float = math.inf


@dataclass(frozen=True, slots=True)
class Detection:
    """One obstacle seen in one frame, in the unrolled body frame (x ahead, y right, metres).

    ``points_xy`` (P, 2) horizontal points; ``centroid_xy`` their mean; ``range_m`` /
    ``bearing_rad`` of the centroid; extents are (min, max) over the points; ``cov_xy`` the
    sweet-spot covariance (eq. 3-4) at the centroid, linearised into x-y (m^2).
    """

    points_xy: FloatArray = field(repr=False)
    centroid_xy: FloatArray
    range_m: float
    bearing_rad: float
    range_extent_m: tuple[float, float]
    bearing_extent_rad: tuple[float, float]
    cov_xy: FloatArray = field(repr=False)
    pixels: int


def depth_points_unrolled(
    depth: DepthMap, max_range_m: float = math.inf
) -> tuple[NDArray[np.bool_], FloatArray]:
    """Seen-pixel mask (ry, rx) and 3-D points (ry, rx, 3) in the unrolled body frame."""
    rx, ry = depth.pixels
    rng = depth.range_m
    seen = np.isfinite(rng) & (rng > 0.0) & (rng <= max_range_m)
    dirs = ray_dirs_body(rx, ry, depth.focal_px)
    rot = body_to_unrolled(depth.roll_rad, depth.pitch_rad)
    pts = np.where(seen[..., None], rng[..., None], 0.0) * dirs @ rot.T
    return seen, pts


def thin_points(points_xy: FloatArray, voxel_m: float) -> FloatArray:
    """One point (the mean) per ``voxel_m`` square of the plane."""
    if points_xy.shape[0] <= 1 or voxel_m <= 0.0:
        return points_xy
    keys = np.floor(points_xy / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((counts.size, 2))
    np.add.at(sums, inverse, points_xy)
    return np.asarray(sums / counts[:, None], dtype=np.float64)


# Pixel offsets (row, column) that, with their mirror images, make the 8-neighbourhood.
_NEIGHBOUR_OFFSETS = ((0, 1), (1, -1), (1, 0), (1, 1))


def detect_obstacles(
    depth: DepthMap,
    model: SweetSpotModel | None = None,
    config: PerceptionConfig | None = None,
) -> tuple[Detection, ...]:
    """Group the seen pixels of ``depth`` into obstacles; empty tuple when nothing is seen."""
    model = model or SweetSpotModel()
    cfg = config or PerceptionConfig()
    seen, pts = depth_points_unrolled(depth, cfg.max_range_m)
    if not np.any(seen):
        return ()
    ry, rx = seen.shape
    idx = np.full((ry, rx), -1, dtype=np.int64)
    n = int(seen.sum())
    idx[seen] = np.arange(n)
    rng = np.linalg.norm(pts, axis=-1)
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    for dr, dc in _NEIGHBOUR_OFFSETS:
        r0, r1 = 0, ry - dr
        c0, c1 = max(0, -dc), rx - max(0, dc)
        a = (slice(r0, r1), slice(c0, c1))
        b = (slice(r0 + dr, r1 + dr), slice(c0 + dc, c1 + dc))
        both = seen[a] & seen[b]
        gap = np.linalg.norm(pts[a] - pts[b], axis=-1)
        near = np.minimum(rng[a], rng[b])
        join = both & (gap <= cfg.join_abs_m + cfg.join_rel * near)
        rows.append(idx[a][join])
        cols.append(idx[b][join])
    r_all = np.concatenate(rows)
    c_all = np.concatenate(cols)
    adj = sp.coo_matrix((np.ones(r_all.size), (r_all, c_all)), shape=(n, n))
    n_comp, labels = connected_components(adj, directed=False)
    xy_all = pts[seen][:, :2]
    detections = []
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(n_comp + 1))
    for k in range(n_comp):
        members = order[bounds[k] : bounds[k + 1]]
        if members.size < cfg.min_pixels:
            continue
        detections.append(
            _make_detection(thin_points(xy_all[members], cfg.voxel_m), int(members.size), model)
        )
    detections.sort(key=lambda d: d.range_m)
    return tuple(detections)


def _make_detection(points_xy: FloatArray, pixels: int, model: SweetSpotModel) -> Detection:
    centroid = points_xy.mean(axis=0)
    r = np.hypot(points_xy[:, 0], points_xy[:, 1])
    b = np.arctan2(points_xy[:, 1], points_xy[:, 0])
    rc = float(np.hypot(centroid[0], centroid[1]))
    bc = float(np.arctan2(centroid[1], centroid[0]))
    # Bearings are unwrapped about the centroid so an obstacle straddling +-180 deg
    # (only possible in memory, behind the MAV) still gets a small extent.
    db = np.mod(b - bc + np.pi, 2 * np.pi) - np.pi
    cov = polar_cov_to_cart(rc, bc, model.polar_cov(rc))
    points_xy.flags.writeable = False
    centroid.flags.writeable = False
    cov.flags.writeable = False
    return Detection(
        points_xy=points_xy,
        centroid_xy=centroid,
        range_m=rc,
        bearing_rad=bc,
        range_extent_m=(float(r.min()), float(r.max())),
        bearing_extent_rad=(bc + float(db.min()), bc + float(db.max())),
        cov_xy=cov,
        pixels=pixels,
    )
