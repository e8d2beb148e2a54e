"""Attitude quaternions as MAVLink carries them: (w, x, y, z), aerospace Z-Y-X Euler angles
(yaw, then pitch, then roll), radians."""

from __future__ import annotations

import math
from collections.abc import Sequence


def quaternion_from_euler(
    roll_rad: float, pitch_rad: float, yaw_rad: float
) -> tuple[float, float, float, float]:
    """(w, x, y, z) for the aerospace Z-Y-X Euler sequence (yaw, then pitch, then roll)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quaternion_roll(q: Sequence[float]) -> float:
    """Roll (rad) of quaternion (w, x, y, z), Z-Y-X convention."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
