"""Frames and planar geometry.

Frames (all right-handed, metres and radians):

- NED inertial: x north, y east, z down.
- body: x out of the nose, y out of the right wing, z down through the belly.
- unrolled body ("vehicle-1" frame of Beard & McLain): the body frame with roll and pitch
  removed but heading kept, so x points along the heading in the horizontal plane. The
  planning map lives in its horizontal (x, y) plane; polar coordinates there are
  (range_m, bearing_rad) with bearing measured from x towards y (clockwise seen from above).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle_rad(angle_rad: ArrayLike) -> FloatArray:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def polar_to_cart(range_m: ArrayLike, bearing_rad: ArrayLike) -> FloatArray:
    """Polar (range, bearing from +x towards +y) to Cartesian points, shape (..., 2)."""
    r = np.asarray(range_m, dtype=np.float64)
    b = np.asarray(bearing_rad, dtype=np.float64)
    return np.stack([r * np.cos(b), r * np.sin(b)], axis=-1)


def cart_to_polar(xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Cartesian points (..., 2) to (range_m, bearing_rad) with bearing in [-pi, pi]."""
    p = np.asarray(xy, dtype=np.float64)
    return np.hypot(p[..., 0], p[..., 1]), np.arctan2(p[..., 1], p[..., 0])


def rot_x(angle_rad: float) -> FloatArray:
    """Rotation matrix about x: maps coordinates in the rotated frame to the parent frame."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    """Rotation matrix about y (child to parent coordinates)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> FloatArray:
    """Rotation matrix about z (child to parent coordinates)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def body_to_unrolled(roll_rad: float, pitch_rad: float) -> FloatArray:
    """Matrix taking body-frame coordinates to the unrolled body frame: R_y(pitch) R_x(roll)."""
    return rot_y(pitch_rad) @ rot_x(roll_rad)


def body_to_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Matrix taking body-frame coordinates to NED (ZYX Euler angles, aerospace convention)."""
    return rot_z(yaw_rad) @ body_to_unrolled(roll_rad, pitch_rad)


def ned_to_unrolled_xy(d_ned: ArrayLike, yaw_rad: float) -> FloatArray:
    """Horizontal NED offsets (..., >=2) expressed in the unrolled body frame of heading yaw."""
    d = np.asarray(d_ned, dtype=np.float64)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    n, e = d[..., 0], d[..., 1]
    return np.stack([c * n + s * e, -s * n + c * e], axis=-1)


def unrolled_xy_to_ned(xy: ArrayLike, yaw_rad: float) -> FloatArray:
    """Unrolled body-frame horizontal points (..., 2) to NED horizontal offsets (north, east)."""
    p = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    x, y = p[..., 0], p[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def propagate_polar(
    range1_m: ArrayLike,
    bearing1_rad: ArrayLike,
    dn_m: float,
    de_m: float,
    psi1_rad: float,
    psi2_rad: float,
) -> tuple[FloatArray, FloatArray]:
    """Eq. (5): re-express an obstacle seen at (r1, eta1) at step 1 in the body frame of step 2.

    ``dn_m``/``de_m`` are the north/east distances travelled between the steps, ``psi1``/``psi2``
    the headings. Returns (r2, eta2) with eta2 wrapped to [-pi, pi).
    """
    r1 = np.asarray(range1_m, dtype=np.float64)
    a = np.asarray(bearing1_rad, dtype=np.float64) + psi1_rad
    north = r1 * np.cos(a) - dn_m
    east = r1 * np.sin(a) - de_m
    r2 = np.hypot(north, east)
    # arctan2 rather than the paper's tan^-1 so the quadrant is right behind the MAV too.
    eta2 = wrap_angle_rad(np.arctan2(east, north) - psi2_rad)
    return r2, eta2
