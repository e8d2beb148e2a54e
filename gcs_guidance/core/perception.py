"""Perception: a TTC depth map -> obstacles localised in the unrolled body frame (Sec. II-A).

Each seen pixel gives a point at range TTC x airspeed along its eq. (1) ray. Because the
camera is strap-down, the image turns by -roll when the MAV banks; rotating the points by
the attitude the frame was taken at (``body_to_unrolled``) undoes that, so the map is built
in the unrolled body frame. Points are grouped into obstacles by connected components over
the 8-neighbourhood of the image, two neighbouring pixels joining when their ranges are
close (so an obstacle behind another one stays separate even where they overlap in the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from gcs_guidance.core.depth_map import DepthMap, ray_dirs_body
from gcs_guidance.core.geometry import body_to_unrolled, rot_z
from gcs_guidance.core.uncertainty import SweetSpotModel

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PerceptionConfig:
    """Grouping parameters.

    ``join_abs_m`` + ``join_rel`` x range: about the largest range step between neighbouring
    pixels of one obstacle (a box face seen at a grazing angle spreads its pixels in depth).
    ``voxel_m``: the horizontal points of an obstacle are thinned to one per voxel, since
    many pixels of a vertical face project onto the same spot of the plane.
    ``max_range_m``: points beyond it are ignored.
    ``min_pixels``: a group of fewer pixels is no detection. The paper keeps every one (1).
    Every solid here is a column many rows tall even at the camera's 300 m range, but the
    camera's bearing noise (eqs. 2-4; 1.6-2.4 deg at 200-300 m) re-casts single pixels,
    each in its own row, onto a solid beside them: a lone pixel 183-273 m out, 25-30 m off
    the true box, blocked the mission line and started a GUIDED episode (dogleg-s6, -s28),
    and fused into a remembered obstacle it replaced that obstacle's points in view by its
    one. With 2, over seeds 0-39 of every family (650 runs): the worst flown length over
    the optimal 1.90 -> 1.79, the median 1.072 -> 1.060 (roll, seeds 0-19) and 1.083 ->
    1.074 (waypoint), loops 4 -> 3, no collision (docs/evaluation.md, Session 22).
    """

    join_abs_m: float = 5.0
    join_rel: float = 0.15
    voxel_m: float = 1.0
    min_pixels: int = 2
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
    """Seen-pixel mask (ry, rx) and 3-D points (ry, rx, 3) in the unrolled body frame
    (a panned camera's rays turned by ``depth.pan_rad`` about body +z first)."""
    rx, ry = depth.pixels
    rng = depth.range_m
    seen = np.isfinite(rng) & (rng > 0.0) & (rng <= max_range_m)
    dirs = ray_dirs_body(rx, ry, depth.focal_px)
    rot = body_to_unrolled(depth.roll_rad, depth.pitch_rad)
    if depth.pan_rad != 0.0:
        rot = rot @ rot_z(depth.pan_rad)
    pts = np.where(seen[..., None], rng[..., None], 0.0) * dirs @ rot.T
    return seen, pts


def _unique_inverse(keys: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """``np.unique(keys, return_inverse=True)`` of a 1-D integer array: the same sorted
    values and indices (integers sort alike whatever the algorithm), without its wrappers,
    which cost more than the sort on the few hundred keys of a frame."""
    perm = keys.argsort()
    aux = keys[perm]
    new = np.empty(aux.shape, dtype=bool)
    new[:1] = True
    np.not_equal(aux[1:], aux[:-1], out=new[1:])
    inverse = np.empty(keys.shape, dtype=np.intp)
    inverse[perm] = np.cumsum(new) - 1
    return aux[new], inverse


def thin_points(points_xy: FloatArray, voxel_m: float) -> FloatArray:
    """One point (the mean) per ``voxel_m`` square of the plane."""
    if points_xy.shape[0] <= 1 or voxel_m <= 0.0:
        return points_xy
    keys = np.floor(points_xy / voxel_m).astype(np.int64)
    if np.abs(keys).max() < _KEY_HALF:
        # One int64 key per voxel, ordered as the (x, y) rows would sort: a 1-D unique and
        # two bincounts, which sum in the input order exactly as np.add.at does.
        flat = ((keys[:, 0] + _KEY_HALF) << 21) | (keys[:, 1] + _KEY_HALF)
        uniq, inverse = _unique_inverse(flat)
        counts = np.bincount(inverse, minlength=uniq.size)
        sx = np.bincount(inverse, weights=points_xy[:, 0], minlength=uniq.size)
        sy = np.bincount(inverse, weights=points_xy[:, 1], minlength=uniq.size)
        return np.column_stack([sx / counts, sy / counts])
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((counts.size, 2))
    np.add.at(sums, inverse, points_xy)
    return np.asarray(sums / counts[:, None], dtype=np.float64)


# Voxel indices within +-2^20 pack into 21 bits each of one int64 key.
_KEY_HALF = 1 << 20


def detect_obstacles(
    depth: DepthMap,
    model: SweetSpotModel | None = None,
    config: PerceptionConfig | None = None,
) -> tuple[Detection, ...]:
    """Group the seen pixels of ``depth`` into obstacles; empty tuple when nothing is seen.

    Connected components run on a 3-D volume (image row, image column, range bin) with
    26-connectivity, so two pixels join when they are image neighbours and their ranges fall
    in the same or adjacent bins. Bins are logarithmic, of width about ``join_abs_m`` +
    ``join_rel`` x range, which makes the rule "neighbouring pixels whose ranges differ by
    less than the join gap" (scipy.ndimage.label does the labelling in C)."""
    # The shared defaults: building (and validating) them anew every frame costs more than
    # grouping a small depth map.
    model = model or _DEFAULT_MODEL
    cfg = config or _DEFAULT_CONFIG
    seen, pts = depth_points_unrolled(depth, cfg.max_range_m)
    if not np.any(seen):
        return ()
    rows, cols = np.nonzero(seen)
    p = pts[rows, cols]
    rng = np.sqrt(np.einsum("ij,ij->i", p, p))
    r0 = cfg.join_abs_m / cfg.join_rel
    bins = np.floor(np.log1p(rng / r0) / math.log1p(cfg.join_rel)).astype(np.int64)
    bins -= bins.min()  # only the occupied span of ranges goes into the volume
    vol = np.zeros((seen.shape[0], seen.shape[1], int(bins.max()) + 1), dtype=bool)
    vol[rows, cols, bins] = True
    lab3, n_comp = ndimage.label(vol, structure=_STRUCTURE_26)
    labels = lab3[rows, cols, bins].astype(np.int64) - 1
    pixels = np.bincount(labels, minlength=n_comp)

    # Thin every component's horizontal points to one per voxel, all components at once.
    xy = p[:, :2]
    half = 1 << 20
    kx = np.floor(xy[:, 0] / cfg.voxel_m).astype(np.int64) + half
    ky = np.floor(xy[:, 1] / cfg.voxel_m).astype(np.int64) + half
    keys = (labels << 42) | (kx << 21) | ky
    uniq, inverse = _unique_inverse(keys)
    counts = np.bincount(inverse, minlength=uniq.size).astype(np.float64)
    tx = np.bincount(inverse, weights=xy[:, 0], minlength=uniq.size) / counts
    ty = np.bincount(inverse, weights=xy[:, 1], minlength=uniq.size) / counts
    tlab = uniq >> 42  # sorted, as the keys are
    thin_xy = np.stack([tx, ty], axis=1)

    n_pts = np.bincount(tlab, minlength=n_comp).astype(np.float64)
    cx = np.bincount(tlab, weights=tx, minlength=n_comp) / np.maximum(n_pts, 1.0)
    cy = np.bincount(tlab, weights=ty, minlength=n_comp) / np.maximum(n_pts, 1.0)
    rc = np.hypot(cx, cy)
    bc = np.arctan2(cy, cx)
    r = np.hypot(tx, ty)
    # Bearings relative to the centroid's, unwrapped, so an obstacle straddling +-180 deg
    # (only possible behind the MAV) still gets a small extent.
    db = np.mod(np.arctan2(ty, tx) - bc[tlab] + np.pi, 2 * np.pi) - np.pi
    starts = np.searchsorted(tlab, np.arange(n_comp))
    r_lo, r_hi = np.minimum.reduceat(r, starts), np.maximum.reduceat(r, starts)
    b_lo, b_hi = np.minimum.reduceat(db, starts), np.maximum.reduceat(db, starts)
    var_r = model.range_var_m2(rc)
    var_b = model.bearing_var_rad2(rc)
    c, s_ = np.cos(bc), np.sin(bc)
    # J R J^T of eq. (3) with J the Jacobian of (r, b) -> (x, y), for all components.
    cxx = c * c * var_r + rc * rc * s_ * s_ * var_b
    cxy = c * s_ * (var_r - rc * rc * var_b)
    cyy = s_ * s_ * var_r + rc * rc * c * c * var_b
    ends = np.append(starts[1:], tlab.size)
    detections = []
    for k in range(n_comp):
        if pixels[k] < cfg.min_pixels:
            continue
        pts_k = thin_xy[starts[k] : ends[k]]
        pts_k.flags.writeable = False
        centroid = np.array([cx[k], cy[k]])
        cov = np.array([[cxx[k], cxy[k]], [cxy[k], cyy[k]]])
        centroid.flags.writeable = False
        cov.flags.writeable = False
        detections.append(
            Detection(
                points_xy=pts_k,
                centroid_xy=centroid,
                range_m=float(rc[k]),
                bearing_rad=float(bc[k]),
                range_extent_m=(float(r_lo[k]), float(r_hi[k])),
                bearing_extent_rad=(float(bc[k] + b_lo[k]), float(bc[k] + b_hi[k])),
                cov_xy=cov,
                pixels=int(pixels[k]),
            )
        )
    detections.sort(key=lambda d: d.range_m)
    return tuple(detections)


_STRUCTURE_26 = np.ones((3, 3, 3), dtype=bool)
_DEFAULT_MODEL = SweetSpotModel()
_DEFAULT_CONFIG = PerceptionConfig()
