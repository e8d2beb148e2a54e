"""Obstacle injection messages (JSON): add, move, remove and replace virtual obstacles.

The MQTT adapter carries these payloads; the service applies them to its true world between
frames. They use the same fields as the TOML ``[[obstacles]]`` tables (degrees at the edge,
radians inside), plus an ``op``::

    {"op": "add", "id": "X", "kind": "box", "center_ne": [100, 20], "size_m": [20, 20],
     "yaw_deg": 0, "height_m": 100}
    {"op": "add", "id": "T", "kind": "cylinder", "center_ne": [50, 0], "radius_m": 5,
     "height_m": 60}
    {"op": "move", "id": "X", "center_ne": [120, 20], "yaw_deg": 15}   # yaw_deg optional
    {"op": "remove", "id": "X"}
    {"op": "set", "obstacles": [{"id": "A", "kind": "box", ...}, ...]}  # replace all

Validation is as strict as for scenario files: bad JSON, unknown fields, wrong types,
non-finite numbers, non-positive sizes, values outside the physical bounds of
``virtual_obstacles.solids`` (centre within 100 km, sizes 0.1 m to 10 km), more than
``MAX_OBSTACLES`` (200) in a ``set`` or after an ``add``, duplicate ids in a ``set`` ->
``InjectionError`` naming the id and the reason. ``apply_injection`` is a pure function over
a tuple of obstacles; it rejects an obstacle that would enclose the vehicle, an unknown id on
move/remove and a duplicate id on add. A rejected message changes nothing (the caller counts
and drops it).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from virtual_obstacles._fields import (
    FieldError,
    as_float,
    as_floats,
    as_str,
    as_table,
    check_keys,
    require,
    type_name,
)
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.solids import (
    MAX_CENTER_M,
    MAX_OBSTACLES,
    MAX_YAW_DEG,
    Box,
    Obstacle,
    _within,
    obstacle_from_fields,
    obstacle_to_fields,
)
from virtual_obstacles.world import World

#: Larger payloads are rejected unparsed (a full set of 200 obstacles takes about 30 KB).
MAX_PAYLOAD_BYTES = 256 * 1024

OPS = ("add", "move", "remove", "set")


@dataclass(frozen=True, slots=True)
class AddObstacle:
    """Add one obstacle (its id must be new)."""

    obstacle: Obstacle
    op: Literal["add"] = "add"

    @property
    def obstacle_id(self) -> str:
        return self.obstacle.id


@dataclass(frozen=True, slots=True)
class MoveObstacle:
    """Move an existing obstacle to ``center_ne`` (m); re-yaw a box if ``yaw_rad`` is set."""

    obstacle_id: str
    center_ne: tuple[float, float]
    yaw_rad: float | None = None
    op: Literal["move"] = "move"


@dataclass(frozen=True, slots=True)
class RemoveObstacle:
    """Remove an existing obstacle."""

    obstacle_id: str
    op: Literal["remove"] = "remove"


@dataclass(frozen=True, slots=True)
class SetObstacles:
    """Replace every obstacle with ``obstacles`` (ids unique; may be empty)."""

    obstacles: tuple[Obstacle, ...]
    op: Literal["set"] = "set"

    @property
    def obstacle_id(self) -> None:
        return None


Injection = AddObstacle | MoveObstacle | RemoveObstacle | SetObstacles


def _reject_constant(name: str) -> float:
    # json accepts NaN and Infinity by default; they are not JSON and never a valid size.
    raise ValueError(f"non-finite number {name} is not allowed")


def _decode(payload: bytes | bytearray | str) -> Mapping[str, object]:
    size = len(payload.encode() if isinstance(payload, str) else payload)
    if size > MAX_PAYLOAD_BYTES:
        raise InjectionError(None, f"payload of {size} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes | bytearray) else payload
        doc = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:  # nesting deeper than the parser's stack: hostile input
        raise InjectionError(None, "invalid JSON: nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise InjectionError(None, f"invalid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise InjectionError(None, f"message must be a JSON object, got {type_name(doc)}")
    return doc


def parse_injection(payload: bytes | bytearray | str) -> Injection:
    """Parse and validate one injection message. Raises ``InjectionError``."""
    doc = _decode(payload)
    raw_id = doc.get("id")
    obstacle_id = raw_id if isinstance(raw_id, str) and raw_id else None
    try:
        op = as_str(require(doc, "op", ""), "op")
        if op not in OPS:
            raise FieldError("op", f"must be one of {', '.join(OPS)}, got {op!r}")
        if op == "set":
            return _parse_set(doc)
        obstacle_id = as_str(require(doc, "id", ""), "id")
        if op == "add":
            return AddObstacle(obstacle_from_fields(doc, obstacle_id, "", extra_keys=("op",)))
        if op == "move":
            check_keys(doc, ("op", "id", "center_ne", "yaw_deg"), "")
            cn = as_floats(require(doc, "center_ne", ""), "center_ne", 2)
            # The bounds an added obstacle gets (``obstacle_from_fields``), for a moved one too.
            for i, v in enumerate(cn):
                _within(v, -MAX_CENTER_M, MAX_CENTER_M, f"center_ne[{i}]")
            yaw = None
            if "yaw_deg" in doc:
                yaw_deg = as_float(doc["yaw_deg"], "yaw_deg")
                yaw = math.radians(_within(yaw_deg, -MAX_YAW_DEG, MAX_YAW_DEG, "yaw_deg", " deg"))
            return MoveObstacle(obstacle_id, (cn[0], cn[1]), yaw)
        check_keys(doc, ("op", "id"), "")
        return RemoveObstacle(obstacle_id)
    except FieldError as err:
        raise InjectionError(obstacle_id, f"{err.key}: {err.reason}") from None


def _parse_set(doc: Mapping[str, object]) -> SetObstacles:
    check_keys(doc, ("op", "obstacles"), "")
    raw = require(doc, "obstacles", "")
    if not isinstance(raw, list):
        raise FieldError("obstacles", f"must be an array of objects, got {type_name(raw)}")
    if len(raw) > MAX_OBSTACLES:
        raise FieldError("obstacles", f"{len(raw)} obstacles, at most {MAX_OBSTACLES} allowed")
    obstacles: list[Obstacle] = []
    seen: set[str] = set()
    for i, item in enumerate(raw):
        table = as_table(item, f"obstacles[{i}]")
        try:
            obstacle = obstacle_from_fields(table, f"obs-{i}", f"obstacles[{i}]")
        except FieldError as err:
            item_id = table.get("id")
            raise InjectionError(
                item_id if isinstance(item_id, str) else None, f"{err.key}: {err.reason}"
            ) from None
        if obstacle.id in seen:
            raise InjectionError(obstacle.id, f"obstacles[{i}].id: duplicate id {obstacle.id!r}")
        seen.add(obstacle.id)
        obstacles.append(obstacle)
    return SetObstacles(tuple(obstacles))


def injection_to_json(injection: Injection) -> str:
    """The JSON text of a message (the inverse of ``parse_injection``)."""
    doc: dict[str, object]
    if isinstance(injection, AddObstacle):
        doc = {"op": "add", **obstacle_to_fields(injection.obstacle)}
    elif isinstance(injection, MoveObstacle):
        doc = {"op": "move", "id": injection.obstacle_id, "center_ne": list(injection.center_ne)}
        if injection.yaw_rad is not None:
            doc["yaw_deg"] = math.degrees(injection.yaw_rad)
    elif isinstance(injection, RemoveObstacle):
        doc = {"op": "remove", "id": injection.obstacle_id}
    else:
        doc = {"op": "set", "obstacles": [obstacle_to_fields(o) for o in injection.obstacles]}
    return json.dumps(doc, allow_nan=False)


def _check_clear_of_vehicle(
    obstacles: Sequence[Obstacle], vehicle_pos_ned: ArrayLike | None, min_clearance_m: float
) -> None:
    if vehicle_pos_ned is None or not obstacles:
        return
    pos = np.asarray(vehicle_pos_ned, dtype=np.float64).reshape(3)
    for obstacle in obstacles:
        clearance = World([obstacle]).distance_m(pos)
        if clearance <= min_clearance_m:
            where = ", ".join(f"{v:.1f}" for v in pos)
            detail = "encloses" if clearance == 0.0 else f"is {clearance:.1f} m from"
            raise InjectionError(obstacle.id, f"obstacle {detail} the vehicle at [{where}] NED")


def apply_injection(
    obstacles: Sequence[Obstacle],
    injection: Injection,
    vehicle_pos_ned: ArrayLike | None = None,
    min_clearance_m: float = 0.0,
) -> tuple[Obstacle, ...]:
    """The obstacles after ``injection``; the input is not modified.

    With ``vehicle_pos_ned`` (NED m), an added, moved or set obstacle that would contain the
    vehicle (or come within ``min_clearance_m`` of it) is rejected. Raises ``InjectionError``
    for that, for an unknown id on move/remove and for a duplicate id on add.
    """
    current = tuple(obstacles)
    ids = [o.id for o in current]
    if isinstance(injection, AddObstacle):
        new = injection.obstacle
        if new.id in ids:
            raise InjectionError(new.id, "add: an obstacle with this id already exists")
        if len(current) >= MAX_OBSTACLES:
            raise InjectionError(
                new.id,
                f"add: the world already has {len(current)} obstacles (at most {MAX_OBSTACLES})",
            )
        _check_clear_of_vehicle([new], vehicle_pos_ned, min_clearance_m)
        return (*current, new)
    if isinstance(injection, SetObstacles):
        _check_clear_of_vehicle(injection.obstacles, vehicle_pos_ned, min_clearance_m)
        return injection.obstacles
    if injection.obstacle_id not in ids:
        known = ", ".join(ids) if ids else "none"
        raise InjectionError(
            injection.obstacle_id, f"{injection.op}: no such obstacle (known: {known})"
        )
    k = ids.index(injection.obstacle_id)
    if isinstance(injection, RemoveObstacle):
        return current[:k] + current[k + 1 :]
    old = current[k]
    moved: Obstacle
    if injection.yaw_rad is not None:
        if not isinstance(old, Box):
            raise InjectionError(old.id, "move: yaw_deg applies to boxes only, this is a cylinder")
        moved = replace(old, center_ne=injection.center_ne, yaw_rad=injection.yaw_rad)
    else:
        moved = replace(old, center_ne=injection.center_ne)
    _check_clear_of_vehicle([moved], vehicle_pos_ned, min_clearance_m)
    return (*current[:k], moved, *current[k + 1 :])
