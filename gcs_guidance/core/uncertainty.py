"""Sweet-spot measurement model, eqs. (2)-(4) of the paper.

z = x + v with v ~ N(0, R), R = diag(sigma_r^2, sigma_b^2),
sigma_r^2 = a1 (r - a2)^2 + a0 (m^2), sigma_b^2 = alpha * sigma_r^2 (rad^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class SweetSpotModel:
    """Range/bearing noise that grows with range; defaults are the paper's Section IV values."""

    a0: float = 0.1528
    a1: float = 0.001
    a2: float = 0.0
    alpha: float = 0.00002

    def __post_init__(self) -> None:
        for name in ("a0", "a1", "alpha"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0.0:
                raise ValueError(f"SweetSpotModel.{name} must be finite and >= 0, got {value!r}")
        if not np.isfinite(self.a2):
            raise ValueError(f"SweetSpotModel.a2 must be finite, got {self.a2!r}")

    def range_var_m2(self, range_m: ArrayLike) -> FloatArray:
        """sigma_r^2(r) in m^2, eq. (4)."""
        r = np.asarray(range_m, dtype=np.float64)
        return np.asarray(self.a1 * (r - self.a2) ** 2 + self.a0, dtype=np.float64)

    def bearing_var_rad2(self, range_m: ArrayLike) -> FloatArray:
        """sigma_b^2(r) in rad^2, eq. (4)."""
        return np.asarray(self.alpha * self.range_var_m2(range_m), dtype=np.float64)

    def polar_cov(self, range_m: float) -> FloatArray:
        """R of eq. (3): 2x2 covariance of (range_m, bearing_rad)."""
        return np.diag([float(self.range_var_m2(range_m)), float(self.bearing_var_rad2(range_m))])

    def sample(self, range_m: ArrayLike, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """Draw (range noise m, bearing noise rad) for each range, same shape as ``range_m``."""
        r = np.asarray(range_m, dtype=np.float64)
        sr = np.sqrt(self.range_var_m2(r))
        sb = np.sqrt(self.bearing_var_rad2(r))
        return rng.standard_normal(r.shape) * sr, rng.standard_normal(r.shape) * sb


def polar_cov_to_cart(range_m: float, bearing_rad: float, cov_polar: ArrayLike) -> FloatArray:
    """Linearised Cartesian covariance J R J^T of a (range, bearing) estimate."""
    c, s = np.cos(bearing_rad), np.sin(bearing_rad)
    jac = np.array([[c, -range_m * s], [s, range_m * c]])
    return np.asarray(jac @ np.asarray(cov_polar, dtype=np.float64) @ jac.T, dtype=np.float64)


def sigma_max_m(cov_xy: ArrayLike) -> float:
    """Largest standard deviation of a 2x2 covariance (closed-form eigenvalue, no LAPACK)."""
    c = np.asarray(cov_xy, dtype=np.float64)
    a, b, d = float(c[0, 0]), float(c[0, 1]), float(c[1, 1])
    lam = 0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b)
    return math.sqrt(max(lam, 0.0))


def ellipse_axes(cov_xy: ArrayLike, k_sigma: float = 1.0) -> tuple[float, float, float]:
    """Semi-axes (major_m, minor_m) and orientation (rad, from +x) of the k-sigma ellipse."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_xy, dtype=np.float64))
    vals = np.clip(vals, 0.0, None)
    major = k_sigma * float(np.sqrt(vals[1]))
    minor = k_sigma * float(np.sqrt(vals[0]))
    angle = float(np.arctan2(vecs[1, 1], vecs[0, 1]))
    return major, minor, angle
