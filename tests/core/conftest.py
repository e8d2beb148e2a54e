"""Helpers for the core tests: a tiny analytic renderer of infinitely tall poles."""

from __future__ import annotations

import math

import numpy as np

from gcs_guidance.core.depth_map import DepthMap, focal_px_from_fov, ray_dirs_body
from gcs_guidance.core.geometry import body_to_unrolled


def render_poles(
    poles: list[tuple[float, float, float]],
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
    airspeed_mps: float = 13.0,
    pixels: tuple[int, int] = (20, 20),
    fov_rad: float = math.radians(60),
) -> DepthMap:
    """Depth map of vertical poles (x, y, radius) in the unrolled body frame, by solving
    |t d_xy - c|^2 = R^2 for each pixel ray (t = range along the unit 3-D ray)."""
    rx, ry = pixels
    f = focal_px_from_fov(rx, fov_rad)
    rays = ray_dirs_body(rx, ry, f) @ body_to_unrolled(roll_rad, pitch_rad).T
    dxy = rays[..., :2]
    best = np.full((ry, rx), np.inf)
    for cx, cy, rad in poles:
        c = np.array([cx, cy])
        a = np.einsum("ijk,ijk->ij", dxy, dxy)
        b = -2.0 * (dxy @ c)
        cc = c @ c - rad * rad
        disc = b * b - 4 * a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc >= 0) & (t > 0)
        best = np.where(hit & (t < best), t, best)
    return DepthMap(best / airspeed_mps, f, roll_rad, pitch_rad, 0.0, airspeed_mps)
