"""Path following: straight-line vector field (Beard & McLain, Small Unmanned Aircraft,
ch. 10, Algorithm 3) and the coordinated-turn roll command (ch. 9).

All positions are NED metres, angles radians, course measured from north towards east.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from gcs_guidance.core.geometry import wrap_angle_rad

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class FollowerConfig:
    """``chi_inf_rad``: approach angle far from the line (< 90 deg); ``k_path`` (1/m): how
    sharply the field turns onto the line; ``k_course`` (1/s): commanded course rate per
    radian of course error; ``roll_limit_rad``: saturation of the roll command."""

    chi_inf_rad: float = math.radians(60.0)
    k_path: float = 0.03
    k_course: float = 0.8
    roll_limit_rad: float = math.radians(30.0)

    def __post_init__(self) -> None:
        if not 0.0 < self.chi_inf_rad < math.pi / 2:
            raise ValueError("FollowerConfig.chi_inf_rad must be in (0, 90) deg")
        if not (self.k_path > 0 and self.k_course > 0 and 0 < self.roll_limit_rad < math.pi / 2):
            raise ValueError("FollowerConfig: k_path, k_course > 0 and 0 < roll limit < 90 deg")


def line_course_command(
    origin_ne: ArrayLike,
    direction_ne: ArrayLike,
    pos_ne: ArrayLike,
    course_rad: float,
    config: FollowerConfig,
) -> float:
    """Commanded course (rad) to converge onto the line through ``origin_ne`` along
    ``direction_ne``: chi_c = chi_q - chi_inf * (2 / pi) * atan(k_path * e_py)."""
    q = np.asarray(direction_ne, dtype=np.float64)
    norm = float(np.hypot(q[0], q[1]))
    if norm == 0.0:
        return course_rad
    q = q / norm
    chi_q = math.atan2(q[1], q[0])
    # Unwrap chi_q to the side of the current course so the vehicle turns the short way.
    chi_q = course_rad + float(wrap_angle_rad(chi_q - course_rad))
    d = np.asarray(pos_ne, dtype=np.float64) - np.asarray(origin_ne, dtype=np.float64)
    e_py = -math.sin(chi_q) * d[0] + math.cos(chi_q) * d[1]  # cross-track, + right of line
    return chi_q - config.chi_inf_rad * (2.0 / math.pi) * math.atan(config.k_path * e_py)


def roll_for_course(
    course_cmd_rad: float, course_rad: float, airspeed_mps: float, config: FollowerConfig
) -> float:
    """Coordinated turn: the course rate k_course * (chi_c - chi) needs
    phi = atan(V * chi_dot / g); saturated at the roll limit."""
    chi_dot = config.k_course * float(wrap_angle_rad(course_cmd_rad - course_rad))
    phi = math.atan(max(airspeed_mps, 0.0) * chi_dot / GRAVITY_MPS2)
    return max(-config.roll_limit_rad, min(config.roll_limit_rad, phi))


def follow_line_roll(
    origin_ne: ArrayLike,
    target_ne: ArrayLike,
    pos_ne: ArrayLike,
    course_rad: float,
    airspeed_mps: float,
    config: FollowerConfig,
) -> float:
    """Roll command (rad) to follow the straight line from ``origin_ne`` to ``target_ne``."""
    o = np.asarray(origin_ne, dtype=np.float64)
    t = np.asarray(target_ne, dtype=np.float64)
    chi_c = line_course_command(o, t - o, pos_ne, course_rad, config)
    return roll_for_course(chi_c, course_rad, airspeed_mps, config)


def turn_radius_m(airspeed_mps: float, bank_rad: float) -> float:
    """Radius (m) of a coordinated level turn: R = V^2 / (g tan(phi))."""
    return airspeed_mps**2 / (GRAVITY_MPS2 * math.tan(bank_rad))


def auto_rejoin_path_xy(goal_xy: ArrayLike, radius_m: float, step_rad: float = 0.05) -> np.ndarray:
    """What an autopilot's AUTO flies to a waypoint from the current pose, in the unrolled
    body frame (x forward, y right, metres): a turn of ``radius_m`` from the current heading
    toward the waypoint until it points at it, then the straight line to it.

    Returns the polyline (K, 2), the vehicle (0, 0) first and the goal last. When the goal is
    inside the turn circle no such path exists (the autopilot would circle it): returns an
    empty (0, 2) array. ArduPlane's AUTO, handed a new current item, starts the leg at the
    vehicle's position, so the turn and then that line is what it flies.
    """
    g = np.asarray(goal_xy, dtype=np.float64).reshape(2)
    side = 1.0 if g[1] >= 0.0 else -1.0  # right turn for a goal on the right
    gy = g[1] * side  # mirror a left turn onto a right one
    centre_to_goal = math.hypot(g[0], gy - radius_m)
    if centre_to_goal < radius_m:
        return np.zeros((0, 2))
    sin_psi, cos_psi, one_minus_cos = _arc_table(step_rad)
    px, py = radius_m * sin_psi, radius_m * one_minus_cos
    dx, dy = g[0] - px, gy - py
    # Pointing at the goal: the goal's bearing from the arc point has caught up with the
    # heading psi (cross product of heading and line of sight crosses zero).
    pointing = cos_psi * dy - sin_psi * dx <= 0.0
    k = int(np.argmax(pointing))
    if not pointing[k]:  # never: the whole circle
        k = sin_psi.shape[0] - 1
    out = np.empty((k + 2, 2))
    out[: k + 1, 0] = px[: k + 1]
    out[: k + 1, 1] = py[: k + 1] * side
    out[k + 1] = g
    return out


@functools.lru_cache(maxsize=8)
def _arc_table(step_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin psi, cos psi and 1 - cos psi over psi = 0, step, ... < 2 pi: the same floats for
    every call of ``auto_rejoin_path_xy`` (the engine asks for several per frame), so they
    are computed once per step (read-only)."""
    psi = np.arange(0.0, 2.0 * math.pi, step_rad)
    table = (np.sin(psi), np.cos(psi), 1.0 - np.cos(psi))
    for a in table:
        a.flags.writeable = False
    return table


@dataclass
class TurnEstimate:
    """How much wider the vehicle turns than a coordinated turn at its airspeed and bank
    (``ratio``; 1: as the model says), learnt from its own turns.

    A vehicle can turn wider than ``turn_radius_m`` says: its turns may not be coordinated,
    or the airspeed it reports may be an equivalent airspeed below its true one. ArduPlane's
    SITL turns its heading at 16 deg/s at 30 deg of bank and 13 m/s where the model says
    25 deg/s. Each ``update`` takes a pose; over a window of at least ``window_s`` in which
    the bank stayed beyond ``min_bank_rad`` on one side and the heading turned that way, it
    compares the radius the heading rate gives (airspeed over heading rate) with the
    model's and folds the ratio into ``ratio`` (a running mean with weight ``gain``),
    clipped to [``ratio_min``, ``ratio_max``]. The heading, not the course: wind bends the
    ground track of every turn, a matter for the planner's slack, not for this estimate.
    Time going back (a reboot) resets it.
    """

    window_s: float = 0.5
    min_bank_rad: float = math.radians(15.0)
    gain: float = 0.05
    ratio_min: float = 0.5
    ratio_max: float = 3.0
    ratio: float = 1.0
    _samples: list[tuple[float, float, float, float]] = field(default_factory=list, repr=False)

    def update(self, time_s: float, yaw_rad: float, roll_rad: float, airspeed_mps: float) -> None:
        samples = self._samples
        if samples and time_s <= samples[-1][0]:
            samples.clear()
            self.ratio = 1.0
        samples.append((time_s, yaw_rad, roll_rad, airspeed_mps))
        # Keep the newest sample at least ``window_s`` old and everything after it.
        while len(samples) > 2 and time_s - samples[1][0] >= self.window_s:
            samples.pop(0)
        t0, yaw0 = samples[0][0], samples[0][1]
        dt = time_s - t0
        if dt < self.window_s:
            return
        side = math.copysign(1.0, roll_rad)
        if min(side * s[2] for s in samples) < self.min_bank_rad:
            return
        turned = side * ((yaw_rad - yaw0 + math.pi) % (2.0 * math.pi) - math.pi)
        if turned <= 0.0:
            return
        n = len(samples)
        air = sum(s[3] for s in samples) / n
        bank = sum(abs(s[2]) for s in samples) / n
        if air <= 1.0:
            return
        observed_m = air * dt / turned
        sample = observed_m / turn_radius_m(air, bank)
        sample = min(max(sample, self.ratio_min), self.ratio_max)
        self.ratio += self.gain * (sample - self.ratio)
