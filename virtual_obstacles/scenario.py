"""Scenario files (TOML): schema, validation and the shipped scenarios.

A scenario is a public interface (other tools write these files), so validation is strict:
unknown keys, wrong types, non-positive sizes, duplicate ids, and a start or waypoint inside an
obstacle are all rejected with one line naming the file, the key and the reason. Loading never
half-succeeds: every problem found is collected, and the load raises ``ScenarioError`` with the
first as its message and all of them in ``problems``. Degrees in files, radians inside.

Schema (every key shown; ``camera`` and ``wind`` tables and ``obstacles`` are optional)::

    name = "flight-test"
    description = "free text"            # optional
    [origin]                             # geodetic origin of the local NED frame (ground)
    lat_deg = 40.1447
    lon_deg = -111.6660
    alt_m = 1387.0                       # AMSL
    [vehicle]
    airspeed_mps = 13.0
    start_ned = [-100.0, -300.0, -25.0]
    heading_deg = 90.0
    [[waypoints]]                        # at least one, flown in order
    ned = [-100.0, 300.0, -25.0]
    [[obstacles]]
    id = "A"                             # optional, unique; default obs-<index> (0-based)
    kind = "box"                         # "box" or "cylinder"
    center_ne = [-80.0, 10.0]
    size_m = [20.0, 20.0]                # box only: north, east extent before yaw
    yaw_deg = 0.0                        # box only, default 0
    radius_m = 10.0                      # cylinder only
    height_m = 100.0
    [camera]
    pixels = [20, 20]                    # rx, ry
    fov_deg = [60.0, 60.0]               # horizontal, vertical (square pixels, see below)
    max_range_m = 300.0
    rate_hz = 10.0
    noise = true
    seed = 0
    supersample = 3                      # s x s rays per pixel, nearest hit wins; 1..8
    [wind]
    ned_mps = [0.0, 0.0]
"""

from __future__ import annotations

import json
import math
import operator
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import TypeVar

from virtual_obstacles._fields import (
    FieldError,
    as_bool,
    as_float,
    as_floats,
    as_int,
    as_positive,
    as_str,
    as_table,
    check_keys,
    join,
    require,
    type_name,
)
from virtual_obstacles.errors import ScenarioError, format_problem
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.solids import (
    MAX_SCENARIO_OBSTACLES,
    Obstacle,
    obstacle_from_fields,
    obstacle_to_fields,
)
from virtual_obstacles.world import World

#: The vertical field of view given in a file must match the one implied by square pixels
#: (focal length from the horizontal FOV) to within this many degrees.
FOV_TOLERANCE_DEG = 0.5

#: Largest ``CameraConfig.supersample`` (rays per pixel side): 64 rays per pixel.
MAX_SUPERSAMPLE = 8

_T = TypeVar("_T")


@dataclass(frozen=True, slots=True)
class VehicleStart:
    """Initial vehicle state: airspeed (m/s), NED position (m), heading (rad from north)."""

    airspeed_mps: float
    start_ned: tuple[float, float, float]
    heading_rad: float


def pinhole_focal_px(pixels: int, fov_rad: float) -> float:
    """Focal length in pixels so that ``pixels`` pixels span ``fov_rad`` edge to edge.

    The pinhole model of ``gcs_guidance.core.depth_map.focal_px_from_fov`` (a test holds
    the two equal), here so that a scenario, which the SITL loads, needs nothing of
    ``gcs_guidance``.
    """
    if pixels <= 0 or not (0.0 < fov_rad < math.pi):
        raise ValueError(f"need pixels > 0 and 0 < fov < 180 deg, got {pixels}, {fov_rad}")
    return (pixels / 2.0) / math.tan(fov_rad / 2.0)


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """The synthetic camera: ``pixels`` = (rx, ry), ``fov_rad`` = (horizontal, vertical).

    The focal length comes from the horizontal FOV (``focal_px``); pixels are square, so the
    vertical FOV is implied by it and only checked for consistency. ``max_range_m``: farthest
    hit reported. ``rate_hz``: frame rate. ``noise``: apply sweet-spot noise. ``seed``: seed
    of the camera's own noise generator. ``supersample``: s, in 1..``MAX_SUPERSAMPLE``; each
    pixel reports the nearest hit of an s x s grid of rays spread over its footprint (1: the
    single pixel-centre ray), see ``virtual_obstacles.camera``.
    """

    pixels: tuple[int, int] = (20, 20)
    fov_rad: tuple[float, float] = (math.radians(60.0), math.radians(60.0))
    max_range_m: float = 300.0
    rate_hz: float = 10.0
    noise: bool = True
    seed: int = 0
    supersample: int = 3

    def __post_init__(self) -> None:
        rx, ry = (int(v) for v in self.pixels)
        if rx <= 0 or ry <= 0:
            raise ValueError(f"CameraConfig.pixels must be positive, got {self.pixels}")
        object.__setattr__(self, "pixels", (rx, ry))
        h, v = (float(x) for x in self.fov_rad)
        if not (0.0 < h < math.pi and 0.0 < v < math.pi):
            raise ValueError(f"CameraConfig.fov_rad must be in (0, pi), got {self.fov_rad}")
        object.__setattr__(self, "fov_rad", (h, v))
        for name in ("max_range_m", "rate_hz"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"CameraConfig.{name} must be finite and positive, got {value}")
            object.__setattr__(self, name, value)
        try:  # an integer (numpy ones too), never a bool or a float
            s = -1 if isinstance(self.supersample, bool) else operator.index(self.supersample)
        except TypeError:
            s = -1
        if not 1 <= s <= MAX_SUPERSAMPLE:
            raise ValueError(
                f"CameraConfig.supersample must be an integer in 1..{MAX_SUPERSAMPLE}, "
                f"got {self.supersample!r}"
            )
        object.__setattr__(self, "supersample", s)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, from the horizontal FOV."""
        return pinhole_focal_px(self.pixels[0], self.fov_rad[0])

    @property
    def implied_vfov_rad(self) -> float:
        """The vertical FOV that square pixels give with ``focal_px``."""
        return 2.0 * math.atan((self.pixels[1] / 2.0) / self.focal_px)

    @classmethod
    def square(
        cls,
        pixels: tuple[int, int],
        hfov_rad: float,
        max_range_m: float = 300.0,
        rate_hz: float = 10.0,
        noise: bool = True,
        seed: int = 0,
        supersample: int = 3,
    ) -> CameraConfig:
        """A config whose vertical FOV is the one implied by ``hfov_rad`` and square pixels."""
        vfov = 2.0 * math.atan((pixels[1] / 2.0) / pinhole_focal_px(pixels[0], hfov_rad))
        return cls(pixels, (hfov_rad, vfov), max_range_m, rate_hz, noise, seed, supersample)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. NED metres, radians; ``source`` names where it was loaded from."""

    name: str
    description: str
    origin: Origin
    vehicle: VehicleStart
    waypoints_ned: tuple[tuple[float, float, float], ...]
    obstacles: tuple[Obstacle, ...]
    camera: CameraConfig = field(default_factory=CameraConfig)
    wind_ned_mps: tuple[float, float] = (0.0, 0.0)
    source: str = "<memory>"

    @cached_property
    def world(self) -> World:
        """The obstacles as a ``World`` (built once per scenario)."""
        return World(self.obstacles)


# -- parsing ---------------------------------------------------------------------------------

_TOP_KEYS = ("name", "description", "origin", "vehicle", "waypoints", "obstacles", "camera", "wind")
_ORIGIN_KEYS = ("lat_deg", "lon_deg", "alt_m")
_VEHICLE_KEYS = ("airspeed_mps", "start_ned", "heading_deg")
_WAYPOINT_KEYS = ("ned",)
_CAMERA_KEYS = ("pixels", "fov_deg", "max_range_m", "rate_hz", "noise", "seed", "supersample")
_WIND_KEYS = ("ned_mps",)


class _Problems:
    """Collects problems so one load reports all of them (and still fails as a whole)."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.items: list[tuple[str, str]] = []

    def add(self, err: FieldError) -> None:
        self.items.append((err.key, err.reason))

    def raise_if_any(self) -> None:
        if self.items:
            lines = tuple(format_problem(self.source, k, r) for k, r in self.items)
            key, reason = self.items[0]
            raise ScenarioError(self.source, key, reason, lines)


def _array_of_tables(value: object, key: str) -> list[Mapping[str, object]]:
    if not isinstance(value, list):
        raise FieldError(key, f"must be an array of tables ([[{key}]]), got {type_name(value)}")
    for i, item in enumerate(value):
        as_table(item, f"{key}[{i}]")
    return value


def _parse_origin(doc: Mapping[str, object]) -> Origin:
    table = as_table(require(doc, "origin", ""), "origin")
    check_keys(table, _ORIGIN_KEYS, "origin")
    lat = as_float(require(table, "lat_deg", "origin"), "origin.lat_deg")
    lon = as_float(require(table, "lon_deg", "origin"), "origin.lon_deg")
    alt = as_float(require(table, "alt_m", "origin"), "origin.alt_m")
    if not -90.0 < lat < 90.0:
        raise FieldError("origin.lat_deg", f"must be in (-90, 90), got {lat}")
    if not -180.0 <= lon <= 180.0:
        raise FieldError("origin.lon_deg", f"must be in [-180, 180], got {lon}")
    return Origin(lat, lon, alt)


def _parse_vehicle(doc: Mapping[str, object]) -> VehicleStart:
    table = as_table(require(doc, "vehicle", ""), "vehicle")
    check_keys(table, _VEHICLE_KEYS, "vehicle")
    airspeed = as_positive(require(table, "airspeed_mps", "vehicle"), "vehicle.airspeed_mps")
    s = as_floats(require(table, "start_ned", "vehicle"), "vehicle.start_ned", 3)
    heading_deg = as_float(require(table, "heading_deg", "vehicle"), "vehicle.heading_deg")
    return VehicleStart(airspeed, (s[0], s[1], s[2]), math.radians(heading_deg))


def _parse_camera(doc: Mapping[str, object]) -> CameraConfig:
    if "camera" not in doc:
        return CameraConfig()
    table = as_table(doc["camera"], "camera")
    check_keys(table, _CAMERA_KEYS, "camera")
    default = CameraConfig()
    pixels = default.pixels
    if "pixels" in table:
        raw = table["pixels"]
        if not isinstance(raw, list) or len(raw) != 2:
            raise FieldError("camera.pixels", f"must be an array of 2 integers, got {raw!r}")
        rx, ry = (as_int(v, f"camera.pixels[{i}]", minimum=1) for i, v in enumerate(raw))
        pixels = (rx, ry)
    fov_rad = default.fov_rad
    explicit_fov = "fov_deg" in table
    if explicit_fov:
        fov_deg = as_floats(table["fov_deg"], "camera.fov_deg", 2)
        for i, v in enumerate(fov_deg):
            if not 0.0 < v < 180.0:
                raise FieldError("camera.fov_deg", f"must be in (0, 180) deg, got {v} at index {i}")
        fov_rad = (math.radians(fov_deg[0]), math.radians(fov_deg[1]))
    max_range = as_positive(table.get("max_range_m", default.max_range_m), "camera.max_range_m")
    rate = as_positive(table.get("rate_hz", default.rate_hz), "camera.rate_hz")
    noise = as_bool(table.get("noise", default.noise), "camera.noise")
    seed = as_int(table.get("seed", default.seed), "camera.seed", minimum=0)
    supersample = as_int(
        table.get("supersample", default.supersample), "camera.supersample", minimum=1
    )
    if supersample > MAX_SUPERSAMPLE:
        raise FieldError("camera.supersample", f"must be <= {MAX_SUPERSAMPLE}, got {supersample}")
    config = CameraConfig(pixels, fov_rad, max_range, rate, noise, seed, supersample)
    implied = config.implied_vfov_rad
    if abs(implied - fov_rad[1]) > math.radians(FOV_TOLERANCE_DEG):
        if not explicit_fov:
            # Non-square default FOV for a non-square image: derive the vertical one.
            return CameraConfig.square(
                pixels,
                fov_rad[0],
                max_range_m=max_range,
                rate_hz=rate,
                noise=noise,
                seed=seed,
                supersample=supersample,
            )
        raise FieldError(
            "camera.fov_deg",
            f"vertical FOV {math.degrees(fov_rad[1]):.2f} deg does not match square pixels: "
            f"{pixels[0]}x{pixels[1]} with horizontal {math.degrees(fov_rad[0]):.2f} deg "
            f"implies {math.degrees(implied):.2f} deg",
        )
    return config


def _parse_wind(doc: Mapping[str, object]) -> tuple[float, float]:
    if "wind" not in doc:
        return (0.0, 0.0)
    table = as_table(doc["wind"], "wind")
    check_keys(table, _WIND_KEYS, "wind")
    if "ned_mps" not in table:
        return (0.0, 0.0)
    w = as_floats(table["ned_mps"], "wind.ned_mps", 2)
    return (w[0], w[1])


def parse_scenario(text: str, source: str) -> Scenario:
    """Parse and validate scenario TOML text; ``source`` (a file name) appears in errors."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, "", f"invalid TOML: {exc}") from None
    problems = _Problems(source)

    def attempt(fn: Callable[[], _T]) -> _T | None:
        try:
            return fn()
        except FieldError as err:
            problems.add(err)
            return None

    try:
        check_keys(doc, _TOP_KEYS, "")
    except FieldError as err:
        problems.add(err)
    name = attempt(lambda: as_str(require(doc, "name", ""), "name"))
    description = attempt(
        lambda: as_str(doc.get("description", ""), "description", non_empty=False)
    )
    origin = attempt(lambda: _parse_origin(doc))
    vehicle = attempt(lambda: _parse_vehicle(doc))
    camera = attempt(lambda: _parse_camera(doc))
    wind = attempt(lambda: _parse_wind(doc))

    waypoints: list[tuple[float, float, float]] = []
    raw_wps = attempt(lambda: _array_of_tables(require(doc, "waypoints", ""), "waypoints"))
    if raw_wps is not None:
        if not raw_wps:
            problems.add(FieldError("waypoints", "at least one waypoint is required"))
        for i, wp in enumerate(raw_wps):
            prefix = f"waypoints[{i}]"
            try:
                check_keys(wp, _WAYPOINT_KEYS, prefix)
                p = as_floats(require(wp, "ned", prefix), f"{prefix}.ned", 3)
                waypoints.append((p[0], p[1], p[2]))
            except FieldError as err:
                problems.add(err)

    obstacles: list[Obstacle] = []
    raw_obs = attempt(lambda: _array_of_tables(doc.get("obstacles", []), "obstacles"))
    if raw_obs is not None and len(raw_obs) > MAX_SCENARIO_OBSTACLES:
        n = len(raw_obs)
        problems.add(
            FieldError("obstacles", f"{n} obstacles, at most {MAX_SCENARIO_OBSTACLES} allowed")
        )
        raw_obs = None
    seen: dict[str, int] = {}
    for i, item in enumerate(raw_obs or []):
        prefix = f"obstacles[{i}]"
        try:
            obstacle = obstacle_from_fields(item, f"obs-{i}", prefix)
        except FieldError as err:
            problems.add(err)
            continue
        if obstacle.id in seen:
            first = seen[obstacle.id]
            reason = f"duplicate id {obstacle.id!r} (also obstacles[{first}])"
            problems.add(FieldError(join(prefix, "id"), reason))
            continue
        seen[obstacle.id] = i
        obstacles.append(obstacle)

    # Geometry checks need every obstacle, so only run them on an otherwise valid file.
    problems.raise_if_any()
    assert name is not None and description is not None and origin is not None
    assert vehicle is not None and camera is not None and wind is not None
    world = World(obstacles)
    inside = world.contains(vehicle.start_ned)
    if inside is not None:
        reason = f"start {list(vehicle.start_ned)} is inside obstacle {inside!r}"
        problems.add(FieldError("vehicle.start_ned", reason))
    for i, wp_ned in enumerate(waypoints):
        inside = world.contains(wp_ned)
        if inside is not None:
            reason = f"waypoint {list(wp_ned)} is inside obstacle {inside!r}"
            problems.add(FieldError(f"waypoints[{i}].ned", reason))
    problems.raise_if_any()
    scenario = Scenario(
        name, description, origin, vehicle, tuple(waypoints), tuple(obstacles), camera, wind, source
    )
    scenario.__dict__["world"] = world  # already built: seed the cached property
    return scenario


# -- writing ---------------------------------------------------------------------------------


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        # JSON string escapes are a subset of TOML basic-string escapes; TOML also forbids
        # a raw DEL (U+007F), which JSON leaves unescaped.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def scenario_to_toml(scenario: Scenario) -> str:
    """TOML text that ``parse_scenario`` reads back to an equal scenario (degrees in the file;
    angles may differ in the last bit after the round trip through degrees)."""
    s = scenario
    lines = [f"name = {_toml_value(s.name)}", f"description = {_toml_value(s.description)}"]
    lines += ["", "[origin]", f"lat_deg = {s.origin.lat_deg!r}", f"lon_deg = {s.origin.lon_deg!r}",
              f"alt_m = {s.origin.alt_m!r}"]  # fmt: skip
    lines += ["", "[vehicle]", f"airspeed_mps = {s.vehicle.airspeed_mps!r}",
              f"start_ned = {_toml_value(list(s.vehicle.start_ned))}",
              f"heading_deg = {math.degrees(s.vehicle.heading_rad)!r}"]  # fmt: skip
    for wp_ned in s.waypoints_ned:
        lines += ["", "[[waypoints]]", f"ned = {_toml_value(list(wp_ned))}"]
    for obstacle in s.obstacles:
        lines += ["", "[[obstacles]]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in obstacle_to_fields(obstacle).items()]
    c = s.camera
    lines += ["", "[camera]", f"pixels = {_toml_value(list(c.pixels))}",
              f"fov_deg = {_toml_value([math.degrees(a) for a in c.fov_rad])}",
              f"max_range_m = {c.max_range_m!r}", f"rate_hz = {c.rate_hz!r}",
              f"noise = {_toml_value(c.noise)}", f"seed = {c.seed}",
              f"supersample = {c.supersample}"]  # fmt: skip
    lines += ["", "[wind]", f"ned_mps = {_toml_value(list(s.wind_ned_mps))}", ""]
    return "\n".join(lines)


# -- shipped scenarios -----------------------------------------------------------------------


def _shipped_dir() -> resources.abc.Traversable:
    return resources.files("virtual_obstacles") / "scenarios"


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped as package data, sorted."""
    return sorted(
        entry.name[: -len(".toml")]
        for entry in _shipped_dir().iterdir()
        if entry.name.endswith(".toml")
    )


def load_scenario(name_or_path: str | os.PathLike[str]) -> Scenario:
    """Load a shipped scenario by name (``"paper-sim"``) or a scenario file by path.

    A plain name that is not shipped is tried as a path. Raises ``ScenarioError``.
    """
    if not isinstance(name_or_path, os.PathLike):
        text_name = str(name_or_path)
        if "/" not in text_name and os.sep not in text_name and not text_name.endswith(".toml"):
            if text_name in list_scenarios():
                entry = _shipped_dir() / f"{text_name}.toml"
                return parse_scenario(entry.read_text(encoding="utf-8"), f"{text_name}.toml")
            if not Path(text_name).is_file():
                raise ScenarioError(
                    text_name,
                    "",
                    f"no such shipped scenario or file (shipped: {', '.join(list_scenarios())})",
                )
    path = Path(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(str(path), "", f"cannot read: {exc}") from None
    return parse_scenario(text, str(path))
