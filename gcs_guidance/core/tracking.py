"""Obstacle memory and data association in the body frame (Sec. II-D, eq. 5, Algorithm 1).

The memory holds obstacles in the unrolled body frame of the last pose it was updated at.
Each cycle it is (1) propagated into the current body frame with eq. (5), so obstacles that
left the camera's field of view are still avoided, (2) merged with the new detections by
Algorithm 1, and (3) pruned.

Association (Algorithm 1's "distance ... less than a threshold"): the distance between a
detection and a remembered obstacle is the smallest distance between their point sets,
and the threshold is ``gate_m`` plus three standard deviations of their combined position
uncertainty. Algorithm 1 takes the first remembered obstacle under the threshold; we take
the closest one, which is the same when obstacles are further apart than the gate and
better when they are not.

Fusion: the centroid estimate is updated with a Kalman (covariance-weighted) step, so the
uncertainty ellipse shrinks as the MAV closes in and the sweet-spot variance falls. The
shape is refreshed from the new detection, keeping remembered points the camera cannot see
now (outside its horizontal field of view), so the part of an obstacle that slid out of view
during a turn is not forgotten.

Forgetting rule (documented, configurable): an obstacle is dropped when every one of its
points is more than ``forget_behind_m`` behind the MAV, when its nearest point is beyond
``forget_range_m``, when it has not been seen for ``max_age_s``, or when the camera looked
straight at it, unoccluded and within half its range, ``max_misses`` frames in a row
without seeing it (it was removed or was a false detection).

``forget_behind_m`` is 150 m, not the few tens of metres a multicopter's map would keep: a
fixed wing that turns round in clutter flies back over what it passed, and the camera
sees an obstacle behind it again only once the nose points there, by when the plan may
already run through it. With 40 m, memory dropped the trees behind while the MAV turned,
the plan turned back into them, they were seen again, and the MAV circled in front of the
cluster (forest-s9 in waypoint mode: five loops, 2.9 times the optimal length; the eval
went from 7 loop runs to 3 over 330 fields; docs/evaluation.md, session 12).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.core.geometry import (
    cart_to_polar,
    polar_to_cart,
    propagate_polar,
    wrap_angle_rad,
)
from gcs_guidance.core.perception import Detection, thin_points
from gcs_guidance.core.uncertainty import sigma_max_m

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Horizontal pose of the MAV: NED position (m), heading (rad), vehicle time (s)."""

    north_m: float
    east_m: float
    yaw_rad: float
    time_s: float


@dataclass(frozen=True, slots=True)
class FieldOfView:
    """What the camera covers in the plane: half horizontal FOV (rad) and max range (m),
    about the bearing ``centre_rad`` (body frame, rad; 0: along the nose; a panned camera's
    pan, ``DepthMap.pan_rad``)."""

    half_azimuth_rad: float
    max_range_m: float
    centre_rad: float = 0.0

    def aimed(self, pan_rad: float) -> FieldOfView:
        """This field of view about the bearing ``pan_rad`` (rad)."""
        return self if pan_rad == self.centre_rad else replace(self, centre_rad=pan_rad)

    def off_centre_rad(self, bearing_rad: ArrayLike) -> FloatArray:
        """Body-frame bearings (rad) as angles from the view's centre, in [-pi, pi)."""
        b = np.asarray(bearing_rad, dtype=np.float64)
        if self.centre_rad == 0.0:
            return b  # the strap-down camera: bearings as they are, bit for bit
        return wrap_angle_rad(b - self.centre_rad)


@dataclass(frozen=True, slots=True)
class MemoryConfig:
    gate_m: float = 10.0
    forget_behind_m: float = 150.0
    forget_range_m: float = 450.0
    max_age_s: float = 120.0
    max_misses: int = 10
    max_points: int = 600
    voxel_m: float = 1.0
    # Position uncertainty added per metre travelled, for dead-reckoning error between the
    # telemetry poses used by eq. (5) (m^2 per m).
    process_var_m2_per_m: float = 0.002


@dataclass(frozen=True, slots=True)
class TrackedObstacle:
    """A remembered obstacle in the current unrolled body frame (metres)."""

    id: int
    points_xy: FloatArray = field(repr=False)
    centroid_xy: FloatArray
    cov_xy: FloatArray = field(repr=False)
    first_seen_s: float
    last_seen_s: float
    hits: int = 1
    misses: int = 0

    @property
    def range_m(self) -> float:
        return float(np.hypot(*self.centroid_xy))

    @property
    def sigma_max_m(self) -> float:
        return sigma_max_m(self.cov_xy)


@dataclass(frozen=True, slots=True)
class ObstacleMemory:
    """The memory value; ``pose`` is the frame its obstacles are expressed in."""

    pose: Pose2D | None = None
    obstacles: tuple[TrackedObstacle, ...] = ()
    next_id: int = 0


def _rot2(angle_rad: float) -> FloatArray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def _frozen(a: FloatArray) -> FloatArray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.flags.writeable = False
    return a


def _moved(
    ob: TrackedObstacle, points_xy: FloatArray, centroid_xy: FloatArray, cov_xy: FloatArray
) -> TrackedObstacle:
    """``ob`` expressed in another frame: the constructor, not ``dataclasses.replace``, whose
    field-by-field copy cost more than the small products (every obstacle, every frame)."""
    return TrackedObstacle(
        ob.id, points_xy, centroid_xy, cov_xy, ob.first_seen_s, ob.last_seen_s, ob.hits, ob.misses
    )


def propagate(memory: ObstacleMemory, pose: Pose2D, config: MemoryConfig) -> ObstacleMemory:
    """Eq. (5): express every remembered obstacle in the body frame of ``pose``."""
    if memory.pose is None:
        return replace(memory, pose=pose)
    old = memory.pose
    dn, de = pose.north_m - old.north_m, pose.east_m - old.east_m
    rot = _rot2(old.yaw_rad - pose.yaw_rad)
    grow = config.process_var_m2_per_m * math.hypot(dn, de) * np.eye(2)
    if not memory.obstacles:
        return replace(memory, pose=pose)
    # All points and centroids in one eq. (5) call, then split back per obstacle.
    obs = memory.obstacles
    sizes = [ob.points_xy.shape[0] for ob in obs]
    stacked = np.concatenate(
        [*(ob.points_xy for ob in obs), np.stack([ob.centroid_xy for ob in obs])]
    )
    r1, b1 = cart_to_polar(stacked)
    r2, b2 = propagate_polar(r1, b1, dn, de, old.yaw_rad, pose.yaw_rad)
    moved_xy = polar_to_cart(r2, b2)
    # Frozen once: the per-obstacle slices below are read-only views of it.
    moved_xy.flags.writeable = False
    centroids = moved_xy[-len(obs) :]
    ends = list(itertools.accumulate(sizes))
    parts = [moved_xy[e - n : e] for e, n in zip(ends, sizes, strict=True)]
    # R P R^T + Q for every covariance in one stacked matmul (the same floats as one by one).
    covs = rot @ np.stack([ob.cov_xy for ob in obs]) @ rot.T + grow
    covs.flags.writeable = False
    moved = tuple(
        _moved(ob, pts, c, cov) for ob, pts, c, cov in zip(obs, parts, centroids, covs, strict=True)
    )
    return ObstacleMemory(pose, moved, memory.next_id)


def rotated(obstacles: Sequence[TrackedObstacle], angle_rad: float) -> tuple[TrackedObstacle, ...]:
    """The obstacles expressed in a frame turned ``-angle_rad`` from theirs (points, centroid
    and covariance rotated by ``angle_rad``): from the body frame of heading psi into the
    frame of heading chi, ``angle_rad`` = psi - chi. Ids, times and counts are kept."""
    if not obstacles or angle_rad == 0.0:
        return tuple(obstacles)
    rot = _rot2(angle_rad)
    rot_t = rot.T
    return tuple(
        _moved(
            ob,
            _frozen(ob.points_xy @ rot_t),
            _frozen(rot @ ob.centroid_xy),
            _frozen(rot @ ob.cov_xy @ rot_t),
        )
        for ob in obstacles
    )


def _set_distance(a: FloatArray, b: FloatArray) -> float:
    d = a[:, None, :] - b[None, :, :]
    return float(np.sqrt(np.min(np.einsum("ijk,ijk->ij", d, d))))


#: Point pairs up to which ``_set_distance_under`` compares all of them, without filtering:
#: below this the filter's own dozen numpy calls cost more than the pairs it saves.
_ALL_PAIRS_MAX = 4096


def _set_distance_under(
    ob: TrackedObstacle, det: Detection, ob_reach: float, det_reach: float, gate: float
) -> float:
    """``_set_distance`` of the two point sets where it is below ``gate``; some value of at
    least ``gate`` (inf) otherwise. A pair of points closer than the gate lies within the
    gate plus the other set's reach of the other set's centroid, so only those points are
    compared: the same minimum, from far fewer pairs when obstacles are large."""
    a, b = ob.points_xy, det.points_xy
    if a.shape[0] * b.shape[0] <= _ALL_PAIRS_MAX:
        # Few pairs: the minimum over all of them, in four numpy calls. Below the gate it is
        # the minimum the filtered sets give (their closest pair survives the filter), and
        # at or above it, it is still a value of at least the gate.
        return _set_distance(a, b)
    ra, rb = gate + det_reach + 1e-6, gate + ob_reach + 1e-6
    da = a - det.centroid_xy
    db = b - ob.centroid_xy
    a = a[da[:, 0] * da[:, 0] + da[:, 1] * da[:, 1] <= ra * ra]
    b = b[db[:, 0] * db[:, 0] + db[:, 1] * db[:, 1] <= rb * rb]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return math.inf
    return _set_distance(a, b)


def _in_view(ob: TrackedObstacle, fov: FieldOfView, detections: tuple[Detection, ...]) -> bool:
    """The camera should have seen ``ob`` this frame: centred in view, in range, unoccluded."""
    rc, bc = (
        float(np.hypot(*ob.centroid_xy)),
        float(np.arctan2(ob.centroid_xy[1], ob.centroid_xy[0])),
    )
    # Half the camera range: farther away a small obstacle can fall between pixel rays.
    if not (
        abs(float(fov.off_centre_rad(bc))) < 0.7 * fov.half_azimuth_rad
        and rc < 0.5 * fov.max_range_m
    ):
        return False
    for det in detections:
        lo, hi = det.bearing_extent_rad
        if lo - 0.05 <= bc <= hi + 0.05 and det.range_extent_m[0] < rc:
            return False  # something nearer on that bearing may hide it
    return True


def associate(
    memory: ObstacleMemory,
    detections: tuple[Detection, ...],
    time_s: float,
    config: MemoryConfig,
    fov: FieldOfView | None = None,
) -> ObstacleMemory:
    """Algorithm 1: fuse each detection into the closest remembered obstacle under the
    threshold, or store it as new. ``memory`` must already be in the current body frame."""
    obstacles = list(memory.obstacles)
    matched = [False] * len(obstacles)
    # Fused with a detection this frame already: its points in view are this frame's.
    fused = [False] * len(obstacles)
    next_id = memory.next_id
    # Per obstacle once: centroid, covariance and the reach of its points from the centroid,
    # for a cheap rejection on centroids before any point-set distance.
    reach = _reaches(obstacles) if detections else []
    # Centroid and covariance terms as Python floats, for the gate of every (detection,
    # obstacle) pair: the same double arithmetic as numpy's on the 2-vectors and 2x2
    # matrices (and ``sigma_max_m``), without a numpy call per pair.
    terms = [_gate_terms(ob) for ob in obstacles] if detections else []
    for det in detections:
        det_reach = _reach(det.points_xy, det.centroid_xy)
        best, best_d = -1, math.inf
        det_terms = _gate_terms(det)
        for j, ob in enumerate(obstacles):
            gate, gap_m = _gate_and_gap(terms[j], det_terms, ob, det, config.gate_m)
            if gap_m > gate + reach[j] + det_reach:
                continue
            d = _set_distance_under(ob, det, reach[j], det_reach, gate)
            if d < gate and d < best_d:
                best, best_d = j, d
        if best < 0:
            obstacles.append(
                TrackedObstacle(
                    id=next_id,
                    points_xy=det.points_xy,
                    centroid_xy=det.centroid_xy,
                    cov_xy=det.cov_xy,
                    first_seen_s=time_s,
                    last_seen_s=time_s,
                )
            )
            matched.append(True)
            fused.append(True)
            reach.append(det_reach)
            terms.append(det_terms)
            next_id += 1
            continue
        obstacles[best] = _fuse(obstacles[best], det, time_s, config, fov, fused[best])
        fused[best] = True
        ob_new = obstacles[best]
        reach[best] = _reach(ob_new.points_xy, ob_new.centroid_xy)
        terms[best] = _gate_terms(ob_new)
        matched[best] = True
    if fov is not None:
        for j, ob in enumerate(obstacles):
            if not matched[j] and _in_view(ob, fov, detections):
                obstacles[j] = replace(ob, misses=ob.misses + 1)
    return replace(memory, obstacles=tuple(obstacles), next_id=next_id)


def _reach(points_xy: FloatArray, centroid_xy: FloatArray) -> float:
    """The largest distance of the points from the centroid (m): ``np.linalg.norm(...,
    axis=1)``'s floats (the root of x^2 + y^2) without its wrapper."""
    d = points_xy - centroid_xy
    return float(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]).max())


_Terms = tuple[float, float, float, float, float] | None


def _gate_terms(ob: TrackedObstacle | Detection) -> _Terms:
    """(x, y, cov xx, cov xy, cov yy) as Python floats; None unless both arrays are float64
    2-vectors and 2x2 matrices (then the pair's gate is computed with numpy, as before)."""
    c, m = ob.centroid_xy, ob.cov_xy
    if c.dtype != np.float64 or m.dtype != np.float64 or c.shape != (2,) or m.shape != (2, 2):
        return None
    x, y = c.tolist()
    (a, b), (_, d) = m.tolist()
    return x, y, a, b, d


def _gate_and_gap(
    ob_terms: _Terms,
    det_terms: _Terms,
    ob: TrackedObstacle,
    det: Detection,
    gate_m: float,
) -> tuple[float, float]:
    """The association gate of one pair, gate_m + 3 sigma_max(P_ob + P_det), and the
    distance between their centroids (m)."""
    if ob_terms is None or det_terms is None:
        gap = ob.centroid_xy - det.centroid_xy
        gate = gate_m + 3.0 * sigma_max_m(ob.cov_xy + det.cov_xy)
        return gate, math.hypot(gap[0], gap[1])
    x, y, a, b, d = ob_terms
    dx, dy, da, db, dd = det_terms
    # ``sigma_max_m`` of the summed covariance, written out on the same floats.
    a, b, d = a + da, b + db, d + dd
    lam = 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)
    return gate_m + 3.0 * math.sqrt(max(lam, 0.0)), math.hypot(x - dx, y - dy)


def _reaches(obstacles: list[TrackedObstacle]) -> list[float]:
    """Per obstacle, the largest distance of its points from its centroid (m), for all of
    them in one pass (the same floats as a norm per obstacle)."""
    if not obstacles:
        return []
    sizes = [ob.points_xy.shape[0] for ob in obstacles]
    if min(sizes) == 0:
        return [
            float(np.max(np.linalg.norm(ob.points_xy - ob.centroid_xy, axis=1))) for ob in obstacles
        ]
    pts = np.concatenate([ob.points_xy for ob in obstacles])
    cen = np.repeat(np.stack([ob.centroid_xy for ob in obstacles]), sizes, axis=0)
    d = pts - cen
    norm = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return [float(v) for v in np.maximum.reduceat(norm, starts)]


def _fuse(
    ob: TrackedObstacle,
    det: Detection,
    time_s: float,
    config: MemoryConfig,
    fov: FieldOfView | None,
    seen_now: bool = False,
) -> TrackedObstacle:
    """``det`` fused into ``ob``: Kalman update of the centroid, and the points in view
    replaced by the detection's (points out of view kept). ``seen_now``: ``ob`` took another
    detection this same frame, so every point it holds is kept: two obstacles side by side
    in the image (a pole beside a tree) may both fall in one gate, and the second replacing
    the first's points erased the first from memory until the MAV was within 30 m of it."""
    p, r = ob.cov_xy, det.cov_xy
    gain = p @ np.linalg.inv(p + r)
    centroid = ob.centroid_xy + gain @ (det.centroid_xy - ob.centroid_xy)
    cov = (_EYE2 - gain) @ p
    cov = 0.5 * (cov + cov.T)
    if seen_now:
        keep = ob.points_xy
    elif fov is not None:
        bearing = np.arctan2(ob.points_xy[:, 1], ob.points_xy[:, 0])
        keep = ob.points_xy[np.abs(fov.off_centre_rad(bearing)) > fov.half_azimuth_rad]
    else:
        keep = ob.points_xy[:0]
    pts = thin_points(np.concatenate([det.points_xy, keep]), config.voxel_m)
    if pts.shape[0] > config.max_points:
        # Keep the nearest points: they bound the free space the planner can use.
        pts = pts[np.argsort(np.hypot(pts[:, 0], pts[:, 1]))[: config.max_points]]
    # The constructor straight away: ``dataclasses.replace`` costs as much again.
    return TrackedObstacle(
        ob.id,
        _frozen(pts),
        _frozen(centroid),
        _frozen(cov),
        ob.first_seen_s,
        time_s,
        ob.hits + 1,
        0,
    )


_EYE2 = np.eye(2)
_EYE2.flags.writeable = False


def prune(memory: ObstacleMemory, config: MemoryConfig) -> ObstacleMemory:
    """Apply the forgetting rule of the module docstring."""
    now = memory.pose.time_s if memory.pose is not None else 0.0
    obs = memory.obstacles
    sizes = [ob.points_xy.shape[0] for ob in obs]
    if not obs or min(sizes) == 0:
        behind = [bool(np.all(ob.points_xy[:, 0] < -config.forget_behind_m)) for ob in obs]
        too_far = [
            float(np.min(np.hypot(ob.points_xy[:, 0], ob.points_xy[:, 1]))) > config.forget_range_m
            for ob in obs
        ]
    else:
        # All obstacles at once: "every point behind" is "the foremost point behind".
        pts = np.concatenate([ob.points_xy for ob in obs])
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        behind = (np.maximum.reduceat(pts[:, 0], starts) < -config.forget_behind_m).tolist()
        nearest = np.minimum.reduceat(np.hypot(pts[:, 0], pts[:, 1]), starts)
        too_far = (nearest > config.forget_range_m).tolist()
    kept = [
        ob
        for ob, b, f in zip(obs, behind, too_far, strict=True)
        if not (b or f or now - ob.last_seen_s > config.max_age_s or ob.misses >= config.max_misses)
    ]
    return replace(memory, obstacles=tuple(kept))


def update_memory(
    memory: ObstacleMemory,
    pose: Pose2D,
    detections: tuple[Detection, ...],
    config: MemoryConfig | None = None,
    fov: FieldOfView | None = None,
) -> ObstacleMemory:
    """One cycle: propagate (eq. 5), associate (Algorithm 1), prune."""
    cfg = config or MemoryConfig()
    mem = propagate(memory, pose, cfg)
    mem = associate(mem, detections, pose.time_s, cfg, fov)
    return prune(mem, cfg)
