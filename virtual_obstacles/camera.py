"""The synthetic strap-down TTC camera: ray-cast depth maps of the virtual obstacles.

The camera looks along body +x. Pixel (row j, column i) has the azimuth/elevation of eq. (1)
and the ray ``ray_dirs_body`` gives for it (``gcs_guidance.core.depth_map``); the focal length
comes from the horizontal field of view. Rays are rotated to NED with
``body_to_ned(roll, pitch, yaw)``, so the image rotates with roll exactly like a real
strap-down camera (a vertical pole seen at 90 deg roll is a horizontal line), and the
planner's de-rotation is exercised for real. Each pixel holds TTC = range / airspeed where it
sees a solid within ``max_range_m``, ``inf`` elsewhere (the ground is not an obstacle).

Footprint supersampling (an addition to the paper, which renders one pinhole ray through each
pixel centre). A real TTC pixel summarises its whole image region; a single centre ray does
not: with the paper's 20 x 20 map over 60 deg a pixel is 3 deg wide, so neighbouring centre
rays are 5.8 m apart at 100 m and 7 m at 120 m, and a pole narrower than that (4 m at 100 m,
6 m at 120 m) can fall between them in every row, unseen until the aircraft flies into it.
So each pixel casts an
s x s grid of sub-rays (s = ``config.supersample``, default 3) through the centres of the
s x s equal sub-squares of its square in the image plane, i.e. image-plane offsets
``(k + 1/2) / s - 1/2`` pixel (k = 0..s-1) on each axis, and reports the NEAREST hit among
them (``inf`` where none hits). An obstacle is thus seen by every pixel whose footprint it
covers at a sub-ray: it is dilated by up to half a pixel, never thinned, and only obstacles
thinner than 1/s pixel can slip between the rays. Odd grids contain the pixel-centre ray; for
even s it is cast as well, so a pixel never sees less than its centre ray (s = 1 is exactly
the single centre-ray camera of the paper).

Cost: the sub-rays of every pixel that may see something are cast in one ``World.raycast``
call and min-reduced per pixel; the other pixels are ``inf`` without casting. "May see
something" is a conservative angular test per (pixel, solid) on the pixel-centre rays
(``_footprint_candidates``): every sub-ray is within ``beta`` (the largest angle between a
pixel's centre ray and one of its sub-rays) of its centre ray, so a pixel whose centre ray
passes farther than ``beta`` from every solid within range, as seen from the camera, cannot
see any. The test only skips rays that cannot hit, so frames equal casting every sub-ray.

Noise (sweet-spot model of eqs. (2)-(4), ``SweetSpotModel``), applied when
``config.noise`` is true:

1. bearing: every pixel's footprint (all its sub-rays) is re-cast with its azimuth shifted by
   one ``db ~ N(0, sigma_b^2(r))`` per pixel, where ``r`` is the clean (supersampled) range
   of that pixel, or for a pixel that sees nothing the clean range of the nearest hit in its
   row (``max_range_m`` if the row has none), so an obstacle's edges grow as often, and by
   as much, as they shrink. The shift is a rotation in the pinhole's azimuth: each sub-ray
   ``(1, tan(eta), tan(theta))`` becomes ``(1, tan(eta + db), tan(theta))``, so it stays in
   its image row, and the pixel's range is again the nearest hit of its shifted sub-rays.
   Only pixels whose shifted centre ray lands within one pixel of a pixel that saw something
   in that row, or whose shifted footprint reaches outside the image, are re-cast: elsewhere
   a shift could only expose an obstacle thinner than the sub-ray spacing, which escapes
   clean frames as well;
2. range: the re-cast range gets ``dr ~ N(0, sigma_r^2(r'))`` at that range ``r'``, clipped at
   0 (a depth map has no negative TTC).

The draws are two standard-normal arrays of the image's size per frame, whatever the scene
and ``supersample``, so a given seed gives the same sequence of frames. Random numbers come
from the ``rng`` passed to ``render`` if any, else from the camera's own generator, seeded
with ``config.seed`` at construction (and by ``reseed``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.core.depth_map import DepthMap, pixel_angles, ray_dirs_body
from gcs_guidance.core.geometry import body_to_ned, rot_z
from gcs_guidance.core.uncertainty import SweetSpotModel
from virtual_obstacles.errors import CameraError
from virtual_obstacles.scenario import CameraConfig
from virtual_obstacles.solids import Box
from virtual_obstacles.world import World

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.intp]

_DEFAULT_MODEL = SweetSpotModel()
#: Slack (rad) added to the footprint test's angles: far above float64 rounding.
_ANGLE_SLACK_RAD = 1e-6
#: Elevation limit (rad) beyond which the footprint test drops its vertical bound.
_NEAR_VERTICAL_RAD = math.pi / 2 - 1e-3
#: Beyond this angle (rad) off a solid's plane the footprint test keeps every pixel.
_MAX_THRESHOLD_RAD = 1.4


class VirtualCamera:
    """A strap-down pinhole TTC camera rendering ``DepthMap`` values from a ``World``."""

    def __init__(
        self, config: CameraConfig | None = None, model: SweetSpotModel = _DEFAULT_MODEL
    ) -> None:
        self.config = config if config is not None else CameraConfig()
        self.model = model
        rx, ry = self.config.pixels
        self.focal_px = self.config.focal_px
        # (ry * rx, 3) rows in image order; shared read-only cache from the core.
        self._dirs_body = ray_dirs_body(rx, ry, self.focal_px).reshape(-1, 3)
        eta, theta = pixel_angles(rx, ry, self.focal_px)
        self._eta = eta.reshape(-1)
        self._tan_theta = np.tan(theta).reshape(-1)
        self._row_index = np.arange(ry)[:, None]  # for gathers along image rows
        self._init_sub_rays()
        # Bounding cylinders of the last world rendered (worlds are immutable).
        self._table_for: World | None = None
        self._table = np.zeros((8, 0))
        self._rng = np.random.default_rng(self.config.seed)

    def _init_sub_rays(self) -> None:
        """Each pixel's sub-rays (image order, ``rays_per_pixel`` each): body directions,
        azimuth ``eta`` and ``tan(theta)``, plus the footprint's angular radius ``beta``.

        The centre ray is the core's exact one (``ray_dirs_body``, ``pixel_angles``), so
        s = 1 is the single centre-ray camera bit for bit; odd grids use it as their middle.
        """
        s = self.config.supersample
        rx, ry = self.config.pixels
        n = rx * ry
        offsets = (np.arange(s) + 0.5) / s - 0.5
        u = np.arange(1, rx + 1) - (rx + 1) / 2.0  # pixel-centre image coordinates (px)
        v = np.arange(1, ry + 1) - (ry + 1) / 2.0
        # Sub-ray image coordinates, (ry, rx, sub-row, sub-column) flattened to (n, s * s).
        uu = u[None, :, None, None] + offsets[None, None, None, :] + np.zeros((ry, 1, s, 1))
        vv = v[:, None, None, None] + offsets[None, None, :, None] + np.zeros((1, rx, 1, s))
        tan_eta = uu.reshape(n, s * s) / self.focal_px
        tan_theta = vv.reshape(n, s * s) / self.focal_px
        eta = np.arctan(tan_eta)
        centre = (s * s) // 2 if s % 2 == 1 else s * s  # the centre ray's column
        if s % 2 == 0:  # the centre ray is not on the grid: add it
            pad = np.zeros((n, 1))
            tan_eta, eta, tan_theta = (np.hstack([a, pad]) for a in (tan_eta, eta, tan_theta))
        eta[:, centre] = self._eta
        tan_eta[:, centre] = np.tan(self._eta)
        tan_theta[:, centre] = self._tan_theta
        dirs = np.stack([np.ones_like(tan_eta), tan_eta, tan_theta], axis=-1)
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        dirs[:, centre] = self._dirs_body
        self._sub_eta: FloatArray = eta
        self._sub_tan_theta: FloatArray = tan_theta
        self._sub_dirs_body: FloatArray = dirs  # (n, rays_per_pixel, 3)
        cos_beta = np.einsum("pkc,pc->pk", dirs, self._dirs_body).min()
        self._beta_rad = float(np.arccos(min(float(cos_beta), 1.0)))
        # Sub-ray offset (px) of the footprint's outer columns from its centre (0 for s = 1).
        self._half_span_px = float(offsets[-1])

    def reseed(self, seed: int | None = None) -> None:
        """Restart the camera's own noise generator (from ``config.seed`` by default)."""
        self._rng = np.random.default_rng(self.config.seed if seed is None else seed)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (ry, rx), as the ``DepthMap.ttc_s`` array."""
        rx, ry = self.config.pixels
        return ry, rx

    @property
    def rays_per_pixel(self) -> int:
        """Sub-rays per pixel: s * s, plus the centre ray for even s (1 for s = 1)."""
        return int(self._sub_dirs_body.shape[1])

    def ray_dirs_ned(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
        """Unit pixel-centre ray of each pixel in NED for this attitude, shape (ry, rx, 3)."""
        rot = body_to_ned(roll_rad, pitch_rad, yaw_rad)
        return np.asarray(self._dirs_body @ rot.T).reshape(*self.shape, 3)

    def sub_ray_dirs_ned(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
        """Unit sub-rays of each pixel in NED, shape (ry, rx, ``rays_per_pixel``, 3); a
        clean pixel's range is the nearest hit among its sub-rays."""
        rot = body_to_ned(roll_rad, pitch_rad, yaw_rad)
        sub = self._sub_dirs_body.reshape(-1, 3) @ rot.T
        return np.asarray(sub).reshape(*self.shape, self.rays_per_pixel, 3)

    def render_range_m(
        self,
        world: World,
        pos_ned: ArrayLike,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
        rng: np.random.Generator | None = None,
        pan_rad: float = 0.0,
    ) -> FloatArray:
        """Range (m) seen by each pixel, shape (ry, rx), ``inf`` for no hit within range.

        The nearest hit among the pixel's sub-rays; noise as in the module docstring when
        ``config.noise`` is true. ``pan_rad``: the camera turned about body +z (positive to
        the right wing) on a pan gimbal; 0 is the strap-down camera.
        """
        pos = np.asarray(pos_ned, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise CameraError(f"pos_ned must be 3 finite numbers, got {pos_ned!r}")
        for name, value in (
            ("roll_rad", roll_rad), ("pitch_rad", pitch_rad), ("yaw_rad", yaw_rad),
            ("pan_rad", pan_rad),
        ):  # fmt: skip
            if not math.isfinite(value):
                raise CameraError(f"{name} must be finite, got {value!r}")
        rot = body_to_ned(roll_rad, pitch_rad, yaw_rad)
        rot_t = (rot @ rot_z(pan_rad) if pan_rad != 0.0 else rot).T
        range_m = self._clean_m(world, pos, rot_t)
        if self.config.noise:
            range_m = self._noisy(world, pos, rot_t, range_m, rng if rng is not None else self._rng)
        return range_m.reshape(self.shape)

    def _clean_m(self, world: World, pos: FloatArray, rot_t: FloatArray) -> FloatArray:
        """Noise-free range per pixel (flattened image order): nearest sub-ray hit."""
        max_range = self.config.max_range_m
        centre_ned = self._dirs_body @ rot_t
        k = self.rays_per_pixel
        if k == 1:
            return world.raycast(pos, centre_ned, max_range)
        cand = self._footprint_candidates(world, pos, centre_ned)
        range_m = np.full(centre_ned.shape[0], np.inf)
        if cand.shape[0]:
            sub = self._sub_dirs_body[cand].reshape(-1, 3) @ rot_t
            range_m[cand] = world.raycast(pos, sub, max_range).reshape(-1, k).min(axis=1)
        return range_m

    def _solid_table(self, world: World) -> FloatArray:
        """Per solid of ``world`` (rows in ``world.obstacles`` order): centre north, east,
        half sizes along its own axes, cos and sin of its yaw, height and bounding radius
        (a cylinder: radius, radius, 1, 0). Cached for the last world rendered."""
        if self._table_for is not world:
            rows = [
                (*o.center_ne, o.size_m[0] / 2.0, o.size_m[1] / 2.0, math.cos(o.yaw_rad),
                 math.sin(o.yaw_rad), o.height_m, math.hypot(o.size_m[0], o.size_m[1]) / 2.0)
                if isinstance(o, Box)
                else (*o.center_ne, o.radius_m, o.radius_m, 1.0, 0.0, o.height_m, o.radius_m)
                for o in world.obstacles
            ]  # fmt: skip
            self._table = np.array(rows, dtype=np.float64).reshape(-1, 8).T.copy()
            self._table_for = world
        return self._table

    def _footprint_candidates(
        self, world: World, pos: FloatArray, centre_ned: FloatArray
    ) -> IntArray:
        """Pixels (flattened image order) whose footprint may reach a solid within range.

        A conservative test. Take the vertical plane through the camera and a solid's axis
        (horizontal unit normal ``n``). A point X of the solid is the axis point at its
        height plus an offset w in the footprint, so X's direction is at most
        ``asin(w_n / |X|)`` off the plane (``w_n``: the footprint's half width along ``n``),
        and its projection on the plane has an elevation between those of the solid's top
        and foot edges, near or far. A sub-ray hitting X is within ``beta`` of its pixel's
        centre ray c, so c is at most ``thr = asin(w_n / min |X|) + beta`` off the plane and
        its elevation on the plane at most ``beta / cos(thr)`` outside the solid's (the
        elevation changes by at most 1 / cos(thr) per radian that far off the plane). A pixel
        failing this for every solid within range sees nothing; very close to a solid (or
        over it) every pixel is kept.
        """
        cn, ce, hx, hy, cos_y, sin_y, height, radius = self._solid_table(world)
        rel_n, rel_e = cn - pos[0], ce - pos[1]
        dist_h = np.hypot(rel_n, rel_e)
        kept = dist_h - radius <= self.config.max_range_m
        if not kept.all():
            rel_n, rel_e, dist_h, hx, hy, cos_y, sin_y, height, radius = (
                a[kept] for a in (rel_n, rel_e, dist_h, hx, hy, cos_y, sin_y, height, radius)
            )
        k = dist_h.shape[0]
        if k == 0:
            return np.zeros(0, dtype=np.intp)
        safe_h = np.maximum(dist_h, 1e-9)
        fwd_n, fwd_e = rel_n / safe_h, rel_e / safe_h  # towards the axis; n = (fwd_e, -fwd_n)
        # Footprint half extents across the plane (w_n) and along the line of sight (w_f).
        a = np.abs(cos_y * fwd_e - sin_y * fwd_n)
        b = np.abs(cos_y * fwd_n + sin_y * fwd_e)
        # (At most the bounding radius for a box; exactly it for a cylinder, hx = hy = r.)
        w_n = np.minimum(hx * a + hy * b, radius)
        w_f = np.minimum(hx * b + hy * a, radius)
        near_h = dist_h - w_f
        top, foot = -height - pos[2], -pos[2]  # down offsets of the solid's top and foot
        vert = np.maximum(np.maximum(-foot, top), 0.0)  # camera above the top / below ground
        close = near_h <= 1e-6
        thr = np.arcsin(np.minimum(w_n / np.hypot(np.maximum(near_h, 1e-6), vert), 1.0))
        thr += self._beta_rad + _ANGLE_SLACK_RAD
        every = close | (thr >= _MAX_THRESHOLD_RAD)
        thr = np.minimum(thr, _MAX_THRESHOLD_RAD)
        slack = self._beta_rad / np.cos(thr) + _ANGLE_SLACK_RAD
        safe_near = np.maximum(near_h, 1e-6)
        lo = np.arctan2(top, np.where(top < 0.0, safe_near, dist_h + w_f)) - slack
        hi = np.arctan2(foot, np.where(foot > 0.0, safe_near, dist_h + w_f)) + slack
        free = every | (lo <= -_NEAR_VERTICAL_RAD) | (hi >= _NEAR_VERTICAL_RAD)
        bounded = np.where(free, 0.0, 1.0)
        tan_lo = np.tan(np.maximum(lo, -_NEAR_VERTICAL_RAD)) * bounded
        tan_hi = np.tan(np.minimum(hi, _NEAR_VERTICAL_RAD)) * bounded
        scale = np.where(every, 0.0, 1.0 / np.sin(thr))
        # Three linear forms of c per solid; the pixel may see the solid if
        # |c . n| / sin(thr) <= 1, c_d - tan(lo) c_along >= 0 and tan(hi) c_along - c_d >= 0
        # (c_along > 0 follows from the last two as lo < hi; a zero form always passes).
        forms = np.empty((3, 3 * k))
        forms[0, :k], forms[1, :k], forms[2, :k] = fwd_e * scale, -fwd_n * scale, 0.0
        forms[0, k : 2 * k], forms[1, k : 2 * k] = -tan_lo * fwd_n, -tan_lo * fwd_e
        forms[0, 2 * k :], forms[1, 2 * k :] = tan_hi * fwd_n, tan_hi * fwd_e
        forms[2, k : 2 * k], forms[2, 2 * k :] = bounded, -bounded
        val = centre_ned @ forms
        ok = np.abs(val[:, :k]) <= 1.0
        ok &= val[:, k : 2 * k] >= 0.0
        ok &= val[:, 2 * k :] >= 0.0
        return np.flatnonzero(ok.any(axis=1))

    def _noisy(
        self,
        world: World,
        pos: FloatArray,
        rot_t: FloatArray,
        clean_m: FloatArray,
        rng: np.random.Generator,
    ) -> FloatArray:
        z_bearing, z_range = rng.standard_normal((2, clean_m.shape[0]))
        ref_m = self._reference_range_m(clean_m)
        d_bearing = z_bearing * np.sqrt(self.model.bearing_var_rad2(ref_m))
        # Column coordinate (0-based) the shifted centre ray passes through: eq. (1) inverted.
        col = self.focal_px * np.tan(self._eta + d_bearing) + (self.shape[1] - 1) / 2.0
        recast = np.flatnonzero(self._may_see_something(clean_m, col))
        shifted_m = np.full(clean_m.shape[0], np.inf)
        if recast.shape[0]:
            tan_eta = np.tan(self._sub_eta[recast] + d_bearing[recast, None])
            dirs = np.stack(
                [np.ones_like(tan_eta), tan_eta, self._sub_tan_theta[recast]], axis=-1
            ).reshape(-1, 3)
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            hits = world.raycast(pos, dirs @ rot_t, self.config.max_range_m)
            shifted_m[recast] = hits.reshape(-1, self.rays_per_pixel).min(axis=1)
        hit = np.isfinite(shifted_m)
        sigma_r = np.sqrt(self.model.range_var_m2(np.where(hit, shifted_m, 0.0)))
        return np.where(hit, np.maximum(shifted_m + z_range * sigma_r, 0.0), np.inf)

    def _reference_range_m(self, clean_m: FloatArray) -> FloatArray:
        """Range whose sigma_b sets each pixel's bearing shift (flattened image order).

        A hit uses its own range. A miss uses the nearest hit in its image row (the bearing
        shift moves a ray along its row), so an edge grows by the same spread it shrinks by;
        a row without hits uses ``max_range_m``.
        """
        ry, rx = self.shape
        rows = clean_m.reshape(ry, rx)
        hit = np.isfinite(rows)
        cols = np.arange(rx)
        # Column of the nearest hit at or to the left / right of each pixel (-1 / rx: none).
        left = np.maximum.accumulate(np.where(hit, cols, -1), axis=1)
        right = np.minimum.accumulate(np.where(hit, cols, rx)[:, ::-1], axis=1)[:, ::-1]
        use_left = (left >= 0) & ((right >= rx) | (cols - left <= right - cols))
        nearest = np.where(use_left, left, right)
        found = (nearest >= 0) & (nearest < rx)
        picked = rows[self._row_index, np.minimum(np.maximum(nearest, 0), rx - 1)]
        return np.where(found, picked, self.config.max_range_m).reshape(-1)

    def _may_see_something(self, clean_m: FloatArray, col: FloatArray) -> BoolArray:
        """Pixels whose shifted centre ray (column ``col``, 0-based) lands within one pixel of
        a clean hit in its row, or whose shifted footprint reaches outside the image (where
        the clean frame knows nothing). Flattened image order."""
        ry, rx = self.shape
        hit = np.isfinite(clean_m.reshape(ry, rx))
        near_hit = hit.copy()  # hit, or a hit in the column to either side
        near_hit[:, 1:] |= hit[:, :-1]
        near_hit[:, :-1] |= hit[:, 1:]
        col = col.reshape(ry, rx)
        half = self._half_span_px
        outside = (col - half < -0.5) | (col + half > rx - 0.5)
        landing = np.minimum(np.maximum(np.rint(col), 0.0), rx - 1.0).astype(np.intp)
        return (outside | near_hit[self._row_index, landing]).reshape(-1)

    def render(
        self,
        world: World,
        pos_ned: ArrayLike,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
        airspeed_mps: float,
        time_s: float = 0.0,
        rng: np.random.Generator | None = None,
        pan_rad: float = 0.0,
    ) -> DepthMap:
        """The depth map seen from NED position ``pos_ned`` (m) at this attitude (rad).

        TTC = range / ``airspeed_mps`` (m/s, must be > 0) where a pixel sees a solid within
        ``max_range_m``, ``inf`` elsewhere. ``time_s`` and ``pan_rad`` (the camera's pan
        about body +z, rad) are stamped on the frame.
        """
        if not (math.isfinite(airspeed_mps) and airspeed_mps > 0.0):
            raise CameraError(f"airspeed_mps must be finite and > 0, got {airspeed_mps!r}")
        range_m = self.render_range_m(
            world, pos_ned, roll_rad, pitch_rad, yaw_rad, rng, pan_rad=pan_rad
        )
        return DepthMap(
            ttc_s=range_m / airspeed_mps,
            focal_px=self.focal_px,
            roll_rad=roll_rad,
            pitch_rad=pitch_rad,
            yaw_rad=yaw_rad,
            airspeed_mps=airspeed_mps,
            time_s=time_s,
            pan_rad=pan_rad,
        )
