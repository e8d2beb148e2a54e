"""The depth map value shared by the virtual camera and the perception stage.

Pixel geometry follows eq. (1) of the paper for a strap-down pinhole camera looking along
body +x. Pixel (row j, column i), 1-based as in the paper, has

    eta   = atan((i - (rx + 1) / 2) / f)   azimuth, positive to the right wing (body +y)
    theta = atan((j - (ry + 1) / 2) / f)   elevation angle of the pixel, positive *down*
                                            (row 1 is the top of the image, body -z)

and its ray in the body frame is the pinhole direction (1, tan eta, tan theta), normalised.
So eta is the true azimuth of the ray and theta its angle in the camera's x-z plane, which
is what eq. (1) computes. Arrays are indexed ``[row, column]`` = ``[j - 1, i - 1]``, shape
(ry, rx). Range along the ray is TTC x airspeed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.errors import InvalidInputError

FloatArray = NDArray[np.float64]


def focal_px_from_fov(pixels: int, fov_rad: float) -> float:
    """Focal length in pixels so that ``pixels`` pixels span ``fov_rad`` edge to edge."""
    if pixels <= 0 or not (0.0 < fov_rad < math.pi):
        raise InvalidInputError(f"need pixels > 0 and 0 < fov < 180 deg, got {pixels}, {fov_rad}")
    return (pixels / 2.0) / math.tan(fov_rad / 2.0)


@lru_cache(maxsize=32)
def _pixel_angles_cached(rx: int, ry: int, focal_px: float) -> tuple[FloatArray, FloatArray]:
    i = np.arange(1, rx + 1, dtype=np.float64)
    j = np.arange(1, ry + 1, dtype=np.float64)
    eta = np.arctan((i - (rx + 1) / 2.0) / focal_px)
    theta = np.arctan((j - (ry + 1) / 2.0) / focal_px)
    eta2d, theta2d = np.meshgrid(eta, theta)  # shape (ry, rx)
    eta2d.flags.writeable = False
    theta2d.flags.writeable = False
    return eta2d, theta2d


def pixel_angles(rx: int, ry: int, focal_px: float) -> tuple[FloatArray, FloatArray]:
    """Eq. (1): (eta, theta) in radians per pixel, each of shape (ry, rx). Read-only arrays."""
    return _pixel_angles_cached(int(rx), int(ry), float(focal_px))


@lru_cache(maxsize=32)
def _ray_dirs_cached(rx: int, ry: int, focal_px: float) -> FloatArray:
    eta, theta = _pixel_angles_cached(rx, ry, focal_px)
    d = np.stack([np.ones_like(eta), np.tan(eta), np.tan(theta)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d.flags.writeable = False
    return d


def ray_dirs_body(rx: int, ry: int, focal_px: float) -> FloatArray:
    """Unit ray direction of each pixel in the body frame, shape (ry, rx, 3). Read-only."""
    return _ray_dirs_cached(int(rx), int(ry), float(focal_px))


def _frozen_array(values: ArrayLike) -> FloatArray:
    arr = np.array(values, dtype=np.float64, copy=True)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, slots=True)
class DepthMap:
    """A time-to-collision image from the forward camera (Fig. 1 of the paper).

    ``ttc_s``: shape (ry, rx), seconds to collision along each pixel's ray at the current
    airspeed; ``nan`` or ``inf`` where nothing is seen. ``focal_px``: focal length in pixels.
    ``roll_rad``/``pitch_rad``/``yaw_rad``: the vehicle attitude when the frame was taken
    (yaw is the heading of the unrolled body frame). ``airspeed_mps``: the speed TTC refers to.
    ``time_s``: the time the frame was taken (vehicle time, seconds). ``pan_rad``: the
    camera's pan about body +z (positive to the right wing) when the frame was taken: 0 for
    the paper's strap-down camera; a pixel's ray in the body frame is its eq. (1) ray turned
    by ``pan_rad`` (``EngineConfig.camera_pan_max_rad``: the camera held on the track).
    """

    ttc_s: FloatArray = field(repr=False)
    focal_px: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    airspeed_mps: float
    time_s: float = 0.0
    pan_rad: float = 0.0

    def __post_init__(self) -> None:
        ttc = _frozen_array(self.ttc_s)
        if ttc.ndim != 2 or ttc.size == 0:
            raise InvalidInputError(f"depth map must be a non-empty 2-D array, got {ttc.shape}")
        if np.any(ttc[np.isfinite(ttc)] < 0.0):
            raise InvalidInputError("depth map holds negative time-to-collision values")
        object.__setattr__(self, "ttc_s", ttc)
        for name in (
            "focal_px",
            "roll_rad",
            "pitch_rad",
            "yaw_rad",
            "airspeed_mps",
            "time_s",
            "pan_rad",
        ):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise InvalidInputError(f"DepthMap.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.focal_px <= 0.0:
            raise InvalidInputError(f"DepthMap.focal_px must be > 0, got {self.focal_px}")
        if self.airspeed_mps <= 0.0:
            raise InvalidInputError(
                "DepthMap.airspeed_mps must be > 0 (range = TTC x airspeed), got"
                f" {self.airspeed_mps}"
            )

    @property
    def pixels(self) -> tuple[int, int]:
        """(rx, ry): pixels along the horizontal and vertical image directions."""
        ry, rx = self.ttc_s.shape
        return int(rx), int(ry)

    @property
    def range_m(self) -> FloatArray:
        """Range along each pixel's ray (TTC x airspeed), ``inf`` where nothing is seen."""
        r = self.ttc_s * self.airspeed_mps
        return np.where(np.isfinite(r), r, np.inf)
