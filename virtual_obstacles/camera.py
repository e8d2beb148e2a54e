"""The synthetic strap-down TTC camera: ray-cast depth maps of the virtual obstacles.

The camera looks along body +x. Pixel (row j, column i) has the azimuth/elevation of eq. (1)
and the ray ``ray_dirs_body`` gives for it (``gcs_guidance.core.depth_map``); the focal length
comes from the horizontal field of view. Rays are rotated to NED with
``body_to_ned(roll, pitch, yaw)``, so the image rotates with roll exactly like a real
strap-down camera (a vertical pole seen at 90 deg roll is a horizontal line), and the
planner's de-rotation is exercised for real. Each pixel holds TTC = range / airspeed where its
ray hits a solid within ``max_range_m``, ``inf`` elsewhere (the ground is not an obstacle).

Noise (sweet-spot model of eqs. (2)-(4), ``SweetSpotModel``), applied when
``config.noise`` is true:

1. bearing: every pixel's ray is re-cast with its azimuth shifted by
   ``db ~ N(0, sigma_b^2(r))``, where ``r`` is the clean range of that pixel, or for a pixel
   that sees nothing the clean range of the nearest hit in its row (``max_range_m`` if the
   row has none), so an obstacle's edges grow as often, and by as much, as they shrink. The
   shift is a rotation in the pinhole's azimuth, ``(1, tan(eta + db), tan(theta))``, so a
   ray stays in its image row. Only rays that land within one pixel of a pixel that saw
   something in that row (or outside the image) are re-cast: elsewhere a shift could only
   expose an obstacle thinner than the pixel spacing, which escapes clean frames as well;
2. range: the re-cast range gets ``dr ~ N(0, sigma_r^2(r'))`` at that range ``r'``, clipped at
   0 (a depth map has no negative TTC).

The draws are two standard-normal arrays of the image's size per frame, whatever the scene,
so a given seed gives the same sequence of frames. Random numbers come from the ``rng``
passed to ``render`` if any, else from the camera's own generator, seeded with
``config.seed`` at construction (and by ``reseed``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.core.depth_map import DepthMap, pixel_angles, ray_dirs_body
from gcs_guidance.core.geometry import body_to_ned
from gcs_guidance.core.uncertainty import SweetSpotModel
from virtual_obstacles.errors import CameraError
from virtual_obstacles.scenario import CameraConfig
from virtual_obstacles.world import World

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_DEFAULT_MODEL = SweetSpotModel()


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
        self._rng = np.random.default_rng(self.config.seed)

    def reseed(self, seed: int | None = None) -> None:
        """Restart the camera's own noise generator (from ``config.seed`` by default)."""
        self._rng = np.random.default_rng(self.config.seed if seed is None else seed)

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (ry, rx), as the ``DepthMap.ttc_s`` array."""
        rx, ry = self.config.pixels
        return ry, rx

    def ray_dirs_ned(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
        """Unit ray of each pixel in NED for this attitude, shape (ry, rx, 3)."""
        rot = body_to_ned(roll_rad, pitch_rad, yaw_rad)
        return np.asarray(self._dirs_body @ rot.T).reshape(*self.shape, 3)

    def render_range_m(
        self,
        world: World,
        pos_ned: ArrayLike,
        roll_rad: float,
        pitch_rad: float,
        yaw_rad: float,
        rng: np.random.Generator | None = None,
    ) -> FloatArray:
        """Range (m) seen by each pixel, shape (ry, rx), ``inf`` for no hit within range.

        Noise as in the module docstring when ``config.noise`` is true.
        """
        pos = np.asarray(pos_ned, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise CameraError(f"pos_ned must be 3 finite numbers, got {pos_ned!r}")
        for name, value in (("roll_rad", roll_rad), ("pitch_rad", pitch_rad), ("yaw_rad", yaw_rad)):
            if not math.isfinite(value):
                raise CameraError(f"{name} must be finite, got {value!r}")
        rot_t = body_to_ned(roll_rad, pitch_rad, yaw_rad).T
        max_range = self.config.max_range_m
        range_m = world.raycast(pos, self._dirs_body @ rot_t, max_range)
        if self.config.noise:
            range_m = self._noisy(world, pos, rot_t, range_m, rng if rng is not None else self._rng)
        return range_m.reshape(self.shape)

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
        tan_shifted = np.tan(self._eta + d_bearing)
        recast = self._may_see_something(clean_m, tan_shifted)
        shifted_m = np.full(clean_m.shape[0], np.inf)
        if recast.any():
            dirs = np.column_stack(
                [np.ones(int(recast.sum())), tan_shifted[recast], self._tan_theta[recast]]
            )
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            shifted_m[recast] = world.raycast(pos, dirs @ rot_t, self.config.max_range_m)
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
        picked = np.take_along_axis(rows, np.clip(nearest, 0, rx - 1), axis=1)
        return np.where(found, picked, self.config.max_range_m).reshape(-1)

    def _may_see_something(self, clean_m: FloatArray, tan_shifted: FloatArray) -> BoolArray:
        """Pixels whose shifted ray lands within one pixel of a clean hit in its row, or
        outside the image (where the clean frame knows nothing). Flattened image order."""
        ry, rx = self.shape
        hit = np.isfinite(clean_m.reshape(ry, rx))
        near_hit = hit.copy()  # hit, or a hit in the column to either side
        near_hit[:, 1:] |= hit[:, :-1]
        near_hit[:, :-1] |= hit[:, 1:]
        # Column coordinate (0-based) the shifted ray passes through: eq. (1) inverted.
        col = (self.focal_px * tan_shifted + (rx - 1) / 2.0).reshape(ry, rx)
        outside = (col < -0.5) | (col > rx - 0.5)
        landing = np.clip(np.rint(col), 0, rx - 1).astype(np.intp)
        return (outside | np.take_along_axis(near_hit, landing, axis=1)).reshape(-1)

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
    ) -> DepthMap:
        """The depth map seen from NED position ``pos_ned`` (m) at this attitude (rad).

        TTC = range / ``airspeed_mps`` (m/s, must be > 0) where a ray hits within
        ``max_range_m``, ``inf`` elsewhere. ``time_s`` is stamped on the frame.
        """
        if not (math.isfinite(airspeed_mps) and airspeed_mps > 0.0):
            raise CameraError(f"airspeed_mps must be finite and > 0, got {airspeed_mps!r}")
        range_m = self.render_range_m(world, pos_ned, roll_rad, pitch_rad, yaw_rad, rng)
        return DepthMap(
            ttc_s=range_m / airspeed_mps,
            focal_px=self.focal_px,
            roll_rad=roll_rad,
            pitch_rad=pitch_rad,
            yaw_rad=yaw_rad,
            airspeed_mps=airspeed_mps,
            time_s=time_s,
        )
