"""Scenario families: random obstacle fields, deterministic per (family, seed, parameters).

``generate("forest", 3)`` draws one field of the "forest" family; ``FAMILIES`` lists the
families and their parameters (``gcs-obstacles generate --list``). Every draw comes from a
``numpy`` Generator seeded from (family, seed, stream): no global RNG, so the same arguments
give the same scenario on every machine and run.

Frames and units: NED metres, as in the scenario files. Families are drawn in a mission frame
(``x`` along the mission line from the start, ``y`` to its right, metres) and rotated to NED
by the mission bearing (degrees from north).

Conventions shared by every family (those of the shipped scenarios): the same geodetic origin,
airspeed 13 m/s, altitude 40 m (down = -40), the default camera, obstacles 100 m tall,
missions of roughly 600-1000 m, start heading toward the first waypoint, ids unique
(a family letter and an index: ``F00``). Positions, sizes and drawn parameters are rounded to
0.1 m / 0.1 deg so the files read well and the values in the description reproduce the field.

Rules every field satisfies:

- the start and every waypoint are at least ``POINT_CLEAR_M`` from every footprint, and
  nothing is within ``POINT_CLEAR_M`` of the first ``START_AHEAD_M`` of the start heading (so
  the aircraft is not born in front of a pole); obstacles breaking this are dropped;
- a path through the start and every waypoint keeps at least ``CLEARANCE_M`` from every
  footprint. It is checked with ``is_solvable`` at ``CLEARANCE_M + SOLVE_MARGIN_M``: the
  margin absorbs the polygon approximation, so an independent check at ``CLEARANCE_M`` (a
  finer polygon, another library) agrees. A failed draw is redrawn from the next derived
  stream; after ``_ATTEMPTS`` failures the last draw keeps its longest solvable prefix of
  obstacles (structure is drawn first, scatter last). An unsolvable field is never returned.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import NDArray

from virtual_obstacles.errors import ObstaclesError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.scenario import CameraConfig, Scenario, VehicleStart
from virtual_obstacles.solids import Box, Cylinder, Obstacle
from virtual_obstacles.visibility import is_solvable

FloatArray = NDArray[np.float64]

#: The shipped scenarios' origin (flight-test site), NED frame on the ground.
ORIGIN = Origin(40.1447, -111.6660, 1387.0)
AIRSPEED_MPS = 13.0
#: Flight altitude as NED down (m): 40 m above the ground.
ALTITUDE_DOWN_M = -40.0
HEIGHT_M = 100.0
#: Promised clearance (m) of some path through start and waypoints (in the description).
CLEARANCE_M = 15.0
#: Checked with this much more (m), see the module docstring.
SOLVE_MARGIN_M = 1.0
#: Minimum distance (m) from start and waypoints to every footprint.
POINT_CLEAR_M = 40.0
#: Length (m) of the start heading kept POINT_CLEAR_M clear.
START_AHEAD_M = 100.0
#: Scattered obstacles keep at least this gap (m) between their bounding circles.
_SCATTER_GAP_M = 8.0
_ATTEMPTS = 6


class FamilyError(ObstaclesError, ValueError):
    """An unknown family, an unknown parameter or a value out of range (one-line message)."""


@dataclass(frozen=True, slots=True)
class Param:
    """One family parameter: accepted values [``low``, ``high``]; ``default`` None means
    drawn per seed, uniformly in ``draw`` (default [low, high]) and rounded to 0.1."""

    name: str
    default: float | None
    low: float
    high: float
    help: str
    integer: bool = False
    draw: tuple[float, float] | None = None

    def describe_default(self) -> str:
        if self.default is not None:
            return _fmt(self.default)
        lo, hi = self.draw or (self.low, self.high)
        return f"random in [{_fmt(lo)}, {_fmt(hi)}]"


@dataclass(frozen=True, slots=True)
class Family:
    """A family: its name, a one-line description, its parameters and the letter that starts
    its obstacle ids."""

    name: str
    description: str
    params: tuple[Param, ...]
    id_prefix: str

    def param(self, name: str) -> Param | None:
        return next((p for p in self.params if p.name == name), None)


def _fmt(value: float) -> str:
    """Shortest exact text: ``400`` for 400.0, ``1.2`` for 1.2."""
    v = float(value)
    return str(int(v)) if v.is_integer() else repr(v)


# -- parameters ------------------------------------------------------------------------------

_BEARING = Param("bearing_deg", None, 0.0, 360.0, "mission bearing, deg from north")
_LENGTH = Param("length_m", None, 600.0, 1000.0, "mission length, m (start to final waypoint)")
_WIDTH = Param("width_m", 400.0, 150.0, 1000.0, "width of the obstacle corridor, m")
_ON_LINE = Param("on_line", 3, 0, 10, "obstacles placed on the mission line", integer=True)
_EXTRAS = Param("extras", 4, 0, 30, "extra obstacles scattered around", integer=True)

FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "forest",
            "mixed boxes (8-30 m, any yaw) and cylinders (3-12 m radius) in a corridor",
            (
                Param("density_per_ha", 1.2, 0.1, 4.0, "obstacles per hectare of corridor"),
                Param("box_fraction", 0.5, 0.0, 1.0, "share of boxes among the obstacles"),
                _WIDTH,
                _ON_LINE,
                _BEARING,
                _LENGTH,
            ),
            "F",
        ),
        Family(
            "poles",
            "dense thin cylinders (radius 2-6 m) in a corridor",
            (
                Param("density_per_ha", 2.5, 0.1, 6.0, "poles per hectare of corridor"),
                Param("width_m", 250.0, 150.0, 1000.0, "width of the pole corridor, m"),
                _ON_LINE,
                _BEARING,
                _LENGTH,
            ),
            "P",
        ),
        Family(
            "wall-gap",
            "a wall of boxes across the line, one gap off the line (the only short way)",
            (
                Param("gap_width_m", None, 40.0, 90.0, "gap width, m"),
                Param(
                    "gap_offset_m",
                    None,
                    40.0,
                    150.0,
                    "gap centre to the line along the wall, m (at least half the gap "
                    "+ 15 m, so the wall covers the line)",
                ),
                Param("wall_length_m", 500.0, 300.0, 1200.0, "wall length, m"),
                Param("extras", 0, 0, 30, "extra obstacles scattered around", integer=True),
                _BEARING,
                _LENGTH,
            ),
            "W",
        ),
        Family(
            "slalom",
            "obstacles alternating left/right, each reaching across the line",
            (
                Param(
                    "spacing_m",
                    None,
                    90.0,
                    250.0,
                    "along-track distance between gates, m",
                    draw=(110.0, 160.0),
                ),
                Param("overlap_m", 15.0, 0.0, 40.0, "how far each obstacle reaches past the line"),
                _EXTRAS,
                _BEARING,
                _LENGTH,
            ),
            "S",
        ),
        Family(
            "dogleg",
            "3+ waypoints, obstacles inside each turn and where an overshoot would go",
            (
                Param("n_waypoints", 3, 3, 6, "waypoints (legs)", integer=True),
                Param("extras", 8, 0, 30, "extra obstacles scattered around", integer=True),
                _BEARING,
                Param("length_m", None, 700.0, 1000.0, "total mission length, m"),
            ),
            "D",
        ),
        Family(
            "goal-guard",
            "an obstacle shortly before the final waypoint, on or near the line",
            (
                Param(
                    "guard_distance_m", None, 60.0, 150.0, "final waypoint to the guard's centre, m"
                ),
                Param("guard_offset_m", None, 0.0, 15.0, "guard centre off the line, m"),
                Param("density_per_ha", 0.4, 0.0, 3.0, "scattered obstacles per hectare"),
                Param("width_m", 300.0, 150.0, 1000.0, "width of the scatter corridor, m"),
                _BEARING,
                _LENGTH,
            ),
            "G",
        ),
        Family(
            "crosswind",
            "a forest-like field with a steady wind across the line",
            (
                Param("wind_mps", None, 0.0, 12.0, "wind speed, m/s", draw=(5.0, 8.0)),
                Param("density_per_ha", 0.9, 0.1, 4.0, "obstacles per hectare of corridor"),
                _WIDTH,
                _ON_LINE,
                _BEARING,
                _LENGTH,
            ),
            "C",
        ),
        Family(
            "paper-like",
            "the paper's 16 x 10 x 100 m rectangles at random between S and E of paper-sim",
            (
                Param("count", 16, 1, 40, "rectangles", integer=True),
                Param("spread_m", 150.0, 40.0, 400.0, "half width of the placement band, m"),
                Param("on_line", 2, 0, 10, "rectangles placed on the line S-E", integer=True),
            ),
            "R",
        ),
    )
}


def _resolve(
    family: Family, given: Mapping[str, object], rng: np.random.Generator
) -> dict[str, float]:
    """Parameter values: given ones checked, the others defaulted or drawn (every drawable
    parameter is drawn, given or not, so giving one does not shift the others' draws)."""
    for name in given:
        if family.param(name) is None:
            known = ", ".join(p.name for p in family.params)
            raise FamilyError(f"{family.name}: unknown parameter {name!r} (parameters: {known})")
    values: dict[str, float] = {}
    for p in family.params:
        if p.default is None:
            lo, hi = p.draw or (p.low, p.high)
            values[p.name] = round(float(rng.uniform(lo, hi)), 1)
        else:
            values[p.name] = float(p.default)
        if p.name in given:
            values[p.name] = _check_value(family, p, given[p.name])
    return values


def _check_value(family: Family, p: Param, raw: object) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise FamilyError(f"{family.name}: {p.name} must be a number, got {raw!r}")
    value = float(raw)
    if not math.isfinite(value) or not p.low <= value <= p.high:
        raise FamilyError(
            f"{family.name}: {p.name} must be in [{_fmt(p.low)}, {_fmt(p.high)}], got {raw!r}"
        )
    if p.integer and value != int(value):
        raise FamilyError(f"{family.name}: {p.name} must be an integer, got {raw!r}")
    return value


def parse_params(family: str, pairs: Sequence[str]) -> dict[str, float]:
    """``["density_per_ha=1.5", ...]`` -> ``{"density_per_ha": 1.5}`` for ``generate``.
    Raises ``FamilyError`` for a malformed pair, an unknown family or parameter, or a value
    that is not a number (ranges are checked by ``generate``)."""
    spec = _family(family)
    out: dict[str, float] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise FamilyError(f"--param expects KEY=VALUE, got {pair!r}")
        if spec.param(key) is None:
            known = ", ".join(p.name for p in spec.params)
            raise FamilyError(f"{family}: unknown parameter {key!r} (parameters: {known})")
        try:
            out[key] = float(text)
        except ValueError:
            raise FamilyError(f"{family}: {key} must be a number, got {text!r}") from None
    return out


def _family(name: str) -> Family:
    spec = FAMILIES.get(name)
    if spec is None:
        raise FamilyError(f"unknown family {name!r} (families: {', '.join(FAMILIES)})")
    return spec


# -- geometry helpers ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Track:
    """A mission-frame: origin ``start_ne`` (north, east m), x along ``bearing_rad``, y right."""

    start_ne: tuple[float, float]
    bearing_rad: float

    def ne(self, x_m: float, y_m: float) -> tuple[float, float]:
        c, s = math.cos(self.bearing_rad), math.sin(self.bearing_rad)
        return (self.start_ne[0] + x_m * c - y_m * s, self.start_ne[1] + x_m * s + y_m * c)


def _r1(value: float) -> float:
    return round(float(value), 1) + 0.0  # + 0.0: no "-0.0" in files


def _box(
    track: _Track, x_m: float, y_m: float, along_m: float, cross_m: float, yaw_rel_rad: float = 0.0
) -> Box:
    """A box centred at mission-frame (x, y), ``along_m`` x ``cross_m`` before its yaw
    relative to the track."""
    n, e = track.ne(x_m, y_m)
    yaw_deg = math.degrees(track.bearing_rad + yaw_rel_rad)
    yaw_deg = _r1((yaw_deg + 180.0) % 360.0 - 180.0)
    size = (max(_r1(along_m), 0.1), max(_r1(cross_m), 0.1))
    return Box("tmp", (_r1(n), _r1(e)), size, math.radians(yaw_deg), HEIGHT_M)


def _cylinder(track: _Track, x_m: float, y_m: float, radius_m: float) -> Cylinder:
    n, e = track.ne(x_m, y_m)
    return Cylinder("tmp", (_r1(n), _r1(e)), max(_r1(radius_m), 0.1), HEIGHT_M)


def _bounding_radius_m(o: Obstacle) -> float:
    return math.hypot(*o.size_m) / 2.0 if isinstance(o, Box) else o.radius_m


def footprint_distances_m(obstacles: Sequence[Obstacle], points_ne: FloatArray) -> FloatArray:
    """(Q, M): horizontal distance (m) from each (north, east) point to each footprint, 0
    inside (the per-obstacle form of ``World.horizontal_clearances_m``)."""
    pts = np.asarray(points_ne, dtype=np.float64).reshape(-1, 2)
    out = np.zeros((pts.shape[0], len(obstacles)))
    for j, o in enumerate(obstacles):
        dn = pts[:, 0] - o.center_ne[0]
        de = pts[:, 1] - o.center_ne[1]
        if isinstance(o, Box):
            c, s = math.cos(o.yaw_rad), math.sin(o.yaw_rad)
            qx = np.maximum(np.abs(c * dn + s * de) - o.size_m[0] / 2.0, 0.0)
            qy = np.maximum(np.abs(-s * dn + c * de) - o.size_m[1] / 2.0, 0.0)
            out[:, j] = np.hypot(qx, qy)
        else:
            out[:, j] = np.maximum(np.hypot(dn, de) - o.radius_m, 0.0)
    return out


def _segment_distance_m(p: FloatArray, a: FloatArray, b: FloatArray) -> float:
    d = b - a
    t = float(np.clip(np.dot(p - a, d) / max(float(np.dot(d, d)), 1e-300), 0.0, 1.0))
    return float(np.hypot(*(p - a - t * d)))


def _segments_distance_m(a0: FloatArray, a1: FloatArray, b0: FloatArray, b1: FloatArray) -> float:
    """Distance (m) between segments a0-a1 and b0-b1 in the plane (0 when they cross)."""

    def side(p: FloatArray, q: FloatArray, r: FloatArray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    if side(a0, a1, b0) * side(a0, a1, b1) < 0 and side(b0, b1, a0) * side(b0, b1, a1) < 0:
        return 0.0
    return min(
        _segment_distance_m(a0, b0, b1),
        _segment_distance_m(a1, b0, b1),
        _segment_distance_m(b0, a0, a1),
        _segment_distance_m(b1, a0, a1),
    )


# -- missions --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Mission:
    """Start then waypoints (K, 2) (north, east m), and the wind (north, east m/s)."""

    points_ne: FloatArray
    wind_ne_mps: tuple[float, float] = (0.0, 0.0)

    @property
    def track(self) -> _Track:
        """The first leg's frame."""
        d = self.points_ne[1] - self.points_ne[0]
        return _Track(
            (float(self.points_ne[0, 0]), float(self.points_ne[0, 1])), math.atan2(d[1], d[0])
        )

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.points_ne, axis=0).T)))


def _line_mission(rng: np.random.Generator, p: Mapping[str, float]) -> _Mission:
    track = _Track((0.0, 0.0), math.radians(p["bearing_deg"]))
    n, e = track.ne(p["length_m"], 0.0)
    return _Mission(np.array([[0.0, 0.0], [_r1(n), _r1(e)]]))


def _crosswind_mission(rng: np.random.Generator, p: Mapping[str, float]) -> _Mission:
    base = _line_mission(rng, p)
    side = 1.0 if rng.random() < 0.5 else -1.0
    # Across the line, up to 15 deg off the perpendicular.
    direction = base.track.bearing_rad + side * math.pi / 2.0 + math.radians(rng.uniform(-15, 15))
    w = p["wind_mps"]
    wind = (round(w * math.cos(direction), 2) + 0.0, round(w * math.sin(direction), 2) + 0.0)
    return _Mission(base.points_ne, wind)


def _dogleg_mission(rng: np.random.Generator, p: Mapping[str, float]) -> _Mission:
    n_legs = int(p["n_waypoints"])
    for _ in range(100):
        weights = rng.uniform(0.8, 1.2, n_legs)
        legs = p["length_m"] * weights / weights.sum()
        turns = np.radians(rng.uniform(45.0, 100.0, n_legs - 1)) * rng.choice(
            [-1.0, 1.0], n_legs - 1
        )
        heading = math.radians(p["bearing_deg"]) + np.concatenate([[0.0], np.cumsum(turns)])
        steps = legs[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        pts = np.round(np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)]), 1) + 0.0
        # Legs that are not neighbours stay far apart, so one turn's obstacles do not sit on
        # another leg and the path does not cross itself.
        if all(
            _segments_distance_m(pts[i], pts[i + 1], pts[j], pts[j + 1]) >= 150.0
            for i in range(n_legs)
            for j in range(i + 2, n_legs)
        ):
            return _Mission(pts)
    # A zig-zag of 60 deg turns always qualifies (rarely reached).
    heading = math.radians(p["bearing_deg"]) + np.radians(60.0) * (np.arange(n_legs) % 2)
    steps = (p["length_m"] / n_legs) * np.column_stack([np.cos(heading), np.sin(heading)])
    return _Mission(np.round(np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)]), 1) + 0.0)


def _paper_mission(rng: np.random.Generator, p: Mapping[str, float]) -> _Mission:
    # paper-sim's S = (0, 100) and E = (700, 500).
    return _Mission(np.array([[0.0, 100.0], [700.0, 500.0]]))


# -- obstacle builders -----------------------------------------------------------------------


def _mixed(
    rng: np.random.Generator,
    track: _Track,
    x: float,
    y: float,
    box_fraction: float,
    box_m: tuple[float, float] = (8.0, 30.0),
    radius_m: tuple[float, float] = (3.0, 12.0),
) -> Obstacle:
    if rng.random() < box_fraction:
        along, cross = rng.uniform(*box_m, 2)
        return _box(track, x, y, along, cross, rng.uniform(0.0, math.pi))
    return _cylinder(track, x, y, rng.uniform(*radius_m))


def _scatter(
    rng: np.random.Generator,
    count: int,
    sample: Callable[[np.random.Generator], Obstacle],
    placed: list[Obstacle],
) -> list[Obstacle]:
    """Up to ``count`` samples whose bounding circles keep ``_SCATTER_GAP_M`` from each other
    and from ``placed`` (rejection sampling, a bounded number of tries)."""
    out: list[Obstacle] = []
    centres = [o.center_ne for o in placed]
    radii = [_bounding_radius_m(o) for o in placed]
    for _ in range(20 * count):
        if len(out) >= count:
            break
        o = sample(rng)
        r = _bounding_radius_m(o)
        if centres:
            gap = np.hypot(*(np.asarray(centres) - o.center_ne).T) - np.asarray(radii) - r
            if float(gap.min()) < _SCATTER_GAP_M:
                continue
        out.append(o)
        centres.append(o.center_ne)
        radii.append(r)
    return out


def _on_line(
    rng: np.random.Generator,
    length_m: float,
    count: int,
    make: Callable[[np.random.Generator, float, float], Obstacle],
    placed: list[Obstacle],
) -> list[Obstacle]:
    """Up to ``count`` obstacles ``make(rng, x, y)`` (mission frame, m) whose centre is within
    5 m of the line, between the start's clear stretch and the final waypoint's clear disc."""
    lo, hi = START_AHEAD_M + 60.0, length_m - 70.0
    return _scatter(rng, count, lambda g: make(g, g.uniform(lo, hi), g.uniform(-5.0, 5.0)), placed)


def _corridor(
    rng: np.random.Generator,
    length_m: float,
    width_m: float,
    density_per_ha: float,
    make: Callable[[np.random.Generator, float, float], Obstacle],
    placed: list[Obstacle],
) -> list[Obstacle]:
    """``density_per_ha`` obstacles ``make(rng, x, y)`` per hectare of the corridor along the
    line (mission frame: x in [0, length_m], |y| <= width_m / 2, m)."""
    count = round(density_per_ha * length_m * width_m / 10_000.0)
    half = width_m / 2.0
    return _scatter(
        rng, count, lambda g: make(g, g.uniform(0.0, length_m), g.uniform(-half, half)), placed
    )


def _forest_like(
    rng: np.random.Generator, m: _Mission, p: Mapping[str, float], box_fraction: float
) -> list[Obstacle]:
    track, length = m.track, m.length_m

    def make(g: np.random.Generator, x: float, y: float) -> Obstacle:
        return _mixed(g, track, x, y, box_fraction)

    out = _on_line(rng, length, int(p["on_line"]), make, [])
    return out + _corridor(rng, length, p["width_m"], p["density_per_ha"], make, out)


def _forest(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    return _forest_like(rng, m, p, p["box_fraction"])


def _crosswind(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    return _forest_like(rng, m, p, 0.5)


def _poles(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    track, length = m.track, m.length_m

    def make(g: np.random.Generator, x: float, y: float) -> Obstacle:
        return _cylinder(track, x, y, g.uniform(2.0, 6.0))

    out = _on_line(rng, length, int(p["on_line"]), make, [])
    return out + _corridor(rng, length, p["width_m"], p["density_per_ha"], make, out)


def _extras(
    rng: np.random.Generator,
    m: _Mission,
    count: int,
    placed: list[Obstacle],
    margin_m: float = 150.0,
) -> list[Obstacle]:
    """``count`` mixed obstacles anywhere in the mission's bounding box plus a margin."""
    lo = m.points_ne.min(axis=0) - margin_m
    hi = m.points_ne.max(axis=0) + margin_m
    north = _Track((0.0, 0.0), 0.0)

    def sample(g: np.random.Generator) -> Obstacle:
        n, e = g.uniform(lo, hi)
        return _mixed(g, north, n, e, 0.5)

    return _scatter(rng, count, sample, placed)


def _wall_gap(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    track, length = m.track, m.length_m
    width = p["gap_width_m"]
    offset = max(p["gap_offset_m"], width / 2.0 + 15.0)  # the wall must cover the line
    side = 1.0 if rng.random() < 0.5 else -1.0
    wall_x = rng.uniform(0.45, 0.6) * length
    tilt = math.radians(rng.uniform(-15.0, 15.0))  # wall direction off the perpendicular
    thickness = rng.uniform(8.0, 14.0)
    half = p["wall_length_m"] / 2.0
    # Along the wall (s, positive to the gap's side): [-half, gap_lo] and [gap_hi, far end].
    gap_lo, gap_hi = offset - width / 2.0, offset + width / 2.0
    far = max(half, gap_hi + 80.0)
    out: list[Obstacle] = []
    for s0, s1 in ((-half, gap_lo), (gap_hi, far)):
        pieces = max(1, math.ceil((s1 - s0) / 30.0))
        step = (s1 - s0) / pieces
        for k in range(pieces):
            s = side * (s0 + (k + 0.5) * step)
            # The wall's own frame: across the track (y), tilted by `tilt`.
            x = wall_x - s * math.sin(tilt)
            y = s * math.cos(tilt)
            out.append(_box(track, x, y, thickness, step, tilt))
    return out + _extras(rng, m, int(p["extras"]), out)


def _slalom(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    track, length = m.track, m.length_m
    spacing, overlap = p["spacing_m"], p["overlap_m"]
    side = 1.0 if rng.random() < 0.5 else -1.0
    out: list[Obstacle] = []
    x = START_AHEAD_M + 65.0
    while x <= length - 120.0:
        # Reaching from `side` across the line to `overlap` m on the other side.
        if rng.random() < 0.7:
            reach, thickness = rng.uniform(60.0, 100.0), rng.uniform(10.0, 20.0)
            y = side * (reach - overlap) / 2.0
            out.append(
                _box(
                    track, x, y, thickness, reach + overlap, math.radians(rng.uniform(-10.0, 10.0))
                )
            )
        else:
            radius = rng.uniform(18.0, 28.0)
            out.append(_cylinder(track, x, side * (radius - overlap), radius))
        side = -side
        x += spacing
    return out + _extras(rng, m, int(p["extras"]), out)


def _near_line(g: np.random.Generator, track: _Track, x_m: float) -> Obstacle:
    """A mixed obstacle at ``x_m`` along ``track``, its centre within 5 m of the line."""
    return _mixed(g, track, x_m, g.uniform(-5.0, 5.0), 0.5)


def _dogleg(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    pts = m.points_ne
    out: list[Obstacle] = []
    north = _Track((0.0, 0.0), 0.0)

    def near(g: np.random.Generator, centre: FloatArray, dist_m: float) -> Obstacle:
        # Sized so the footprint stays POINT_CLEAR_M + 2 m from the waypoint dist_m away.
        extent = min(18.0, dist_m - POINT_CLEAR_M - 2.0)
        if g.random() < 0.5:
            return _cylinder(north, centre[0], centre[1], g.uniform(5.0, extent))
        side = g.uniform(0.6, 1.0) * extent * math.sqrt(2.0)
        return _box(north, centre[0], centre[1], side, side, g.uniform(0.0, math.pi))

    for k in range(1, len(pts) - 1):
        u_in = (pts[k] - pts[k - 1]) / np.hypot(*(pts[k] - pts[k - 1]))
        u_out = (pts[k + 1] - pts[k]) / np.hypot(*(pts[k + 1] - pts[k]))
        inside = u_out - u_in
        inside /= np.hypot(*inside)
        d_in = rng.uniform(55.0, 80.0)
        out.append(near(rng, pts[k] + d_in * inside, d_in))
        d_over = rng.uniform(55.0, 90.0)  # where a fixed wing overshooting the turn goes
        out.append(near(rng, pts[k] + d_over * u_in, d_over))
    for k in range(len(pts) - 1):
        leg = _Track((float(pts[k, 0]), float(pts[k, 1])), math.atan2(*(pts[k + 1] - pts[k])[::-1]))
        length = float(np.hypot(*(pts[k + 1] - pts[k])))
        x = rng.uniform(0.4, 0.6) * length
        out += _scatter(rng, 1, partial(_near_line, track=leg, x_m=x), out)
    return out + _extras(rng, m, int(p["extras"]), out)


def _goal_guard(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    track, length = m.track, m.length_m
    dist = p["guard_distance_m"]
    y = p["guard_offset_m"] * (1.0 if rng.random() < 0.5 else -1.0)
    # Footprint POINT_CLEAR_M + 2 m from the waypoint: extent bounded by the distance.
    extent = min(25.0, dist - POINT_CLEAR_M - 2.0)
    x = length - dist
    if rng.random() < 0.5:
        guard: Obstacle = _cylinder(track, x, y, rng.uniform(0.5, 1.0) * extent)
    else:
        # Wider across the line than along it; half diagonal <= extent.
        cross = rng.uniform(1.2, 1.8) * extent
        along = min(rng.uniform(10.0, 20.0), math.sqrt(max(4 * extent**2 - cross**2, 1.0)))
        guard = _box(track, x, y, along, cross, math.radians(rng.uniform(-20.0, 20.0)))

    def make(g: np.random.Generator, x: float, y: float) -> Obstacle:
        return _mixed(g, track, x, y, 0.5)

    return [guard] + _corridor(rng, length, p["width_m"], p["density_per_ha"], make, [guard])


def _paper_like(rng: np.random.Generator, m: _Mission, p: Mapping[str, float]) -> list[Obstacle]:
    track, length = m.track, m.length_m
    spread = p["spread_m"]

    def make(g: np.random.Generator, x: float, y: float) -> Obstacle:
        # The paper's rectangles are all aligned with north: 16 m north x 10 m east.
        n, e = track.ne(x, y)
        return Box("tmp", (_r1(n), _r1(e)), (16.0, 10.0), 0.0, HEIGHT_M)

    count = int(p["count"])
    out = _on_line(rng, length, min(int(p["on_line"]), count), make, [])
    lo, hi = START_AHEAD_M + 50.0, length - 60.0
    return out + _scatter(
        rng,
        count - len(out),
        lambda g: make(g, g.uniform(lo, hi), g.uniform(-spread, spread)),
        out,
    )


_Builder = Callable[[np.random.Generator, _Mission, Mapping[str, float]], list[Obstacle]]
_MissionBuilder = Callable[[np.random.Generator, Mapping[str, float]], _Mission]

_BUILDERS: dict[str, tuple[_MissionBuilder, _Builder]] = {
    "forest": (_line_mission, _forest),
    "poles": (_line_mission, _poles),
    "wall-gap": (_line_mission, _wall_gap),
    "slalom": (_line_mission, _slalom),
    "dogleg": (_dogleg_mission, _dogleg),
    "goal-guard": (_line_mission, _goal_guard),
    "crosswind": (_crosswind_mission, _crosswind),
    "paper-like": (_paper_mission, _paper_like),
}


# -- rules -----------------------------------------------------------------------------------


def _clear(obstacles: list[Obstacle], m: _Mission) -> list[Obstacle]:
    """Drop obstacles within POINT_CLEAR_M of the start, a waypoint, or the first
    START_AHEAD_M of the start heading (sampled every 2 m: under 2 cm from the exact
    segment distance at 40 m)."""
    if not obstacles:
        return []
    track = m.track
    ahead = np.array([track.ne(x, 0.0) for x in np.arange(0.0, START_AHEAD_M + 1.0, 2.0)])
    points = np.vstack([m.points_ne, ahead])
    dist = footprint_distances_m(obstacles, points).min(axis=0)
    return [o for o, d in zip(obstacles, dist, strict=True) if d >= POINT_CLEAR_M]


def _solvable(obstacles: Sequence[Obstacle], m: _Mission) -> bool:
    return is_solvable(obstacles, m.points_ne, CLEARANCE_M + SOLVE_MARGIN_M)


def _longest_solvable_prefix(obstacles: list[Obstacle], m: _Mission) -> list[Obstacle]:
    """Adding obstacles never opens a path, so solvability is monotone in the prefix length:
    bisect. The empty prefix is solvable (the points are clear)."""
    lo, hi = 0, len(obstacles)  # obstacles[:lo] solvable, obstacles[:hi + 1] not (if hi < n)
    if _solvable(obstacles, m):
        return obstacles
    hi -= 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _solvable(obstacles[:mid], m):
            lo = mid
        else:
            hi = mid - 1
    return obstacles[:lo]


def _with_id(o: Obstacle, obstacle_id: str) -> Obstacle:
    if isinstance(o, Box):
        return Box(obstacle_id, o.center_ne, o.size_m, o.yaw_rad, o.height_m)
    return Cylinder(obstacle_id, o.center_ne, o.radius_m, o.height_m)


def _rng(family: str, seed: int, stream: int) -> np.random.Generator:
    # crc32, not hash(): str hashes change per process.
    return np.random.default_rng([zlib.crc32(family.encode()), seed, stream])


# -- entry point -----------------------------------------------------------------------------


def generate(family: str, seed: int, **params: float) -> Scenario:
    """One scenario of ``family`` for ``seed`` (an integer >= 0) and ``params`` (see
    ``FAMILIES``; the others take their defaults or are drawn from the seed).

    Deterministic in (family, seed, params). NED metres; the start and waypoints are clear
    and a path with at least ``CLEARANCE_M`` clearance exists (module docstring). Raises
    ``FamilyError`` for an unknown family or parameter or a value out of range.
    """
    spec = _family(family)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise FamilyError(f"seed must be an integer >= 0, got {seed!r}")
    rng = _rng(family, seed, 0)
    values = _resolve(spec, params, rng)
    make_mission, make_obstacles = _BUILDERS[family]
    mission = make_mission(rng, values)
    obstacles: list[Obstacle] = []
    for attempt in range(_ATTEMPTS):
        obstacles = _clear(
            make_obstacles(_rng(family, seed, 1 + attempt), mission, values), mission
        )
        if _solvable(obstacles, mission):
            break
    else:
        obstacles = _longest_solvable_prefix(obstacles, mission)
    width = max(2, len(str(max(len(obstacles) - 1, 0))))
    obstacles = [_with_id(o, f"{spec.id_prefix}{i:0{width}d}") for i, o in enumerate(obstacles)]

    pts = mission.points_ne
    d = pts[1] - pts[0]
    start = (float(pts[0, 0]), float(pts[0, 1]), ALTITUDE_DOWN_M)
    waypoints = tuple((float(n), float(e), ALTITUDE_DOWN_M) for n, e in pts[1:])
    shown = ", ".join(
        f"{p.name}={int(values[p.name]) if p.integer else _fmt(values[p.name])}"
        for p in spec.params
    )
    description = (
        f"{family} family, seed {seed}, {shown}: {len(obstacles)} obstacles, "
        f"{len(waypoints)} waypoint{'s' * (len(waypoints) != 1)}; "
        f"solvable with >= {_fmt(CLEARANCE_M)} m clearance (visibility graph)"
    )
    return Scenario(
        name=f"{family}-s{seed}",
        description=description,
        origin=ORIGIN,
        vehicle=VehicleStart(AIRSPEED_MPS, start, math.atan2(d[1], d[0]) % (2.0 * math.pi)),
        waypoints_ned=waypoints,
        obstacles=tuple(obstacles),
        camera=CameraConfig(),
        wind_ned_mps=mission.wind_ne_mps,
        source=f"<generated {family}-s{seed}>",
    )
