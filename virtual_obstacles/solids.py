"""Obstacle solids: boxes (optionally yawed) and vertical cylinders standing on the ground.

Horizontal coordinates are NED north/east metres. Every solid stands on the ground (down = 0)
and rises to ``height_m``, i.e. it occupies down in [-height_m, 0].

Physical bounds, checked where obstacles enter (scenario TOML, injection JSON) by
``obstacle_from_fields``: a centre within ``MAX_CENTER_M`` (100 km) of the origin on each
axis (the flat-earth local frame and the 320 m polar map mean nothing further out); box
sides, cylinder radii and heights within [``MIN_SIZE_M``, ``MAX_SIZE_M``] (0.1 m to
10 km: the smallest pole to the largest ridge a MAV meets); ``yaw_deg`` within +-360.
``MAX_OBSTACLES`` (200) bounds what the bus may inject (a set, or adds to a world): the
virtual camera's render time grows with the obstacles in view (about 1 ms each), and 200
is four times the largest generated field at its default parameters. Scenario files, which
an operator writes, may hold up to ``MAX_SCENARIO_OBSTACLES`` (1,000; ``gcs-obstacles
generate`` reaches about 600 at its densest parameters). Larger values are rejected with the
field and the bound in the reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from virtual_obstacles._fields import (
    FieldError,
    as_float,
    as_floats,
    as_positive,
    as_positives,
    as_str,
    check_keys,
    join,
    require,
)

#: Largest |north| or |east| of an obstacle centre (m).
MAX_CENTER_M = 100_000.0
#: Smallest and largest box side, cylinder radius and height (m).
MIN_SIZE_M = 0.1
MAX_SIZE_M = 10_000.0
#: Largest |yaw_deg| of a box.
MAX_YAW_DEG = 360.0
#: Most obstacles the bus may inject (a set, or a world after an add).
MAX_OBSTACLES = 200
#: Most obstacles in a scenario file.
MAX_SCENARIO_OBSTACLES = 1000


def _within(value: float, lo: float, hi: float, key: str, unit: str = " m") -> float:
    if not lo <= value <= hi:
        raise FieldError(key, f"must be within [{lo:g}, {hi:g}]{unit}, got {value:g}")
    return value


def _finite_pair(value: tuple[float, float], name: str) -> tuple[float, float]:
    pair = tuple(float(v) for v in value)
    if len(pair) != 2 or not all(math.isfinite(v) for v in pair):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    return pair[0], pair[1]


def _positive(value: float, name: str) -> float:
    result = float(value)
    if not (math.isfinite(result) and result > 0.0):
        raise ValueError(f"{name} must be finite and positive, got {value!r}")
    return result


@dataclass(frozen=True, slots=True)
class Box:
    """A rectangular block.

    ``center_ne``: footprint centre (north, east) in metres. ``size_m``: (north extent, east
    extent) in metres before yaw. ``yaw_rad``: rotation of the footprint about the down axis,
    positive from north towards east (clockwise seen from above, like a heading).
    ``height_m``: top of the block above the ground.
    """

    id: str
    center_ne: tuple[float, float]
    size_m: tuple[float, float]
    yaw_rad: float
    height_m: float

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"obstacle id must be a non-empty string, got {self.id!r}")
        object.__setattr__(self, "center_ne", _finite_pair(self.center_ne, "Box.center_ne"))
        size = _finite_pair(self.size_m, "Box.size_m")
        object.__setattr__(
            self, "size_m", (_positive(size[0], "Box.size_m"), _positive(size[1], "Box.size_m"))
        )
        yaw = float(self.yaw_rad)
        if not math.isfinite(yaw):
            raise ValueError(f"Box.yaw_rad must be finite, got {self.yaw_rad!r}")
        object.__setattr__(self, "yaw_rad", yaw)
        object.__setattr__(self, "height_m", _positive(self.height_m, "Box.height_m"))

    @property
    def kind(self) -> str:
        return "box"

    def corners_ne(self) -> tuple[tuple[float, float], ...]:
        """The four footprint corners (north, east), counter-clockwise in the box frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hx, hy = self.size_m[0] / 2.0, self.size_m[1] / 2.0
        out = []
        for x, y in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)):
            out.append((self.center_ne[0] + c * x - s * y, self.center_ne[1] + s * x + c * y))
        return tuple(out)


@dataclass(frozen=True, slots=True)
class Cylinder:
    """A vertical cylinder: footprint circle at ``center_ne`` (north, east) of ``radius_m``."""

    id: str
    center_ne: tuple[float, float]
    radius_m: float
    height_m: float

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"obstacle id must be a non-empty string, got {self.id!r}")
        object.__setattr__(self, "center_ne", _finite_pair(self.center_ne, "Cylinder.center_ne"))
        object.__setattr__(self, "radius_m", _positive(self.radius_m, "Cylinder.radius_m"))
        object.__setattr__(self, "height_m", _positive(self.height_m, "Cylinder.height_m"))

    @property
    def kind(self) -> str:
        return "cylinder"


Obstacle = Box | Cylinder

#: Keys an obstacle table (TOML) or object (injection JSON) may carry, per kind.
BOX_KEYS = ("id", "kind", "center_ne", "size_m", "yaw_deg", "height_m")
CYLINDER_KEYS = ("id", "kind", "center_ne", "radius_m", "height_m")
OBSTACLE_KINDS = ("box", "cylinder")


def obstacle_from_fields(
    table: Mapping[str, object], default_id: str, prefix: str = "", extra_keys: tuple[str, ...] = ()
) -> Obstacle:
    """Build an obstacle from a parsed TOML table / JSON object (degrees in, radians inside).

    ``prefix`` is the key path of the table, used in error keys; ``extra_keys`` are keys the
    caller handles itself (the injection ``op``). Raises ``FieldError``.
    """
    obstacle_id = default_id
    if "id" in table:
        obstacle_id = as_str(table["id"], join(prefix, "id"))
    kind = as_str(require(table, "kind", prefix), join(prefix, "kind"))
    if kind not in OBSTACLE_KINDS:
        raise FieldError(join(prefix, "kind"), f"must be 'box' or 'cylinder', got {kind!r}")
    allowed = (BOX_KEYS if kind == "box" else CYLINDER_KEYS) + extra_keys
    check_keys(table, allowed, prefix)
    key = join(prefix, "center_ne")
    cn = as_floats(require(table, "center_ne", prefix), key, 2)
    for i, v in enumerate(cn):
        _within(v, -MAX_CENTER_M, MAX_CENTER_M, f"{key}[{i}]")
    key = join(prefix, "height_m")
    height_m = _within(
        as_positive(require(table, "height_m", prefix), key), MIN_SIZE_M, MAX_SIZE_M, key
    )
    if kind == "box":
        key = join(prefix, "size_m")
        size = as_positives(require(table, "size_m", prefix), key, 2)
        for i, v in enumerate(size):
            _within(v, MIN_SIZE_M, MAX_SIZE_M, f"{key}[{i}]")
        key = join(prefix, "yaw_deg")
        yaw_deg = _within(
            as_float(table.get("yaw_deg", 0.0), key), -MAX_YAW_DEG, MAX_YAW_DEG, key, " deg"
        )
        return Box(obstacle_id, (cn[0], cn[1]), (size[0], size[1]), math.radians(yaw_deg), height_m)
    key = join(prefix, "radius_m")
    radius_m = _within(
        as_positive(require(table, "radius_m", prefix), key), MIN_SIZE_M, MAX_SIZE_M, key
    )
    return Cylinder(obstacle_id, (cn[0], cn[1]), radius_m, height_m)


def obstacle_to_fields(obstacle: Obstacle) -> dict[str, object]:
    """The inverse of ``obstacle_from_fields``: a TOML/JSON-ready dict (degrees)."""
    fields: dict[str, object] = {
        "id": obstacle.id,
        "kind": obstacle.kind,
        "center_ne": list(obstacle.center_ne),
    }
    if isinstance(obstacle, Box):
        fields["size_m"] = list(obstacle.size_m)
        fields["yaw_deg"] = math.degrees(obstacle.yaw_rad)
    else:
        fields["radius_m"] = obstacle.radius_m
    fields["height_m"] = obstacle.height_m
    return fields
