"""``gcs-guidance export``: a flight's ``report.json`` as files that map tools open.

GeoJSON (RFC 7946; QGIS, geojson.io) and KML (Google Earth, QGIS) of the same features:

- each obstacle as a polygon (a box's footprint; a cylinder's as a 32-gon drawn round the
  circle, so the polygon contains the obstacle), named by its id;
- the mission (start, then each waypoint) as a line, and its points;
- the flown track (the service's telemetry at 10 Hz) as a line, and a point wherever the
  vehicle's mode changed;
- the smoothed plan in force at each avoidance transition, as a line.

GeoJSON positions are ``[longitude, latitude]`` in degrees (WGS 84) with 7 decimals (1 cm);
polygon rings are closed and the exteriors counter-clockwise, as RFC 7946 section 3.1.6
asks. Altitudes (metres AMSL) go in the properties, since RFC 7946 altitudes are heights
above the ellipsoid. Lines are not cut at the antimeridian (RFC 7946 3.1.9): a flight's local
frame is a few kilometres across, and the service's own frame does not cross it either. The
KML carries them as ``absolute`` altitudes (above sea level), and
the obstacles as extruded prisms of their height.

Reports written before the map keys existed (``origin``, ``obstacles``, ``start_ned``,
``waypoints_ned``, ``transition_plans``) are read too: the origin, obstacles and mission
then come from the scenario (``--scenario``, or the report's ``scenario`` name if shipped),
and the plans are left out.
"""

from __future__ import annotations

import bisect
import itertools
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs_guidance.errors import ConfigError

#: Vertices of a cylinder's polygon.
CIRCLE_VERTICES = 32
#: Decimals of a coordinate in degrees: 1e-7 deg is about 1 cm.
COORD_DECIMALS = 7

#: simplestyle-spec colours (geojson.io draws them; QGIS ignores them), also used in the KML.
COLOURS = {
    "obstacle": "#808080",
    "mission": "#000000",
    "waypoint": "#000000",
    "track": "#d62728",
    "mode_change": "#1f77b4",
    "plan": "#ff7f0e",
}


@dataclass(frozen=True)
class Feature:
    """One map feature: ``kind`` ``Polygon`` (``coords``: the closed exterior ring),
    ``LineString`` or ``Point`` (one position); positions are (lon_deg, lat_deg, alt_amsl_m)."""

    kind: str
    coords: tuple[tuple[float, float, float], ...]
    properties: dict[str, Any] = field(default_factory=dict)


class _Frame:
    """The report's local NED frame and its geodetic origin (flat-earth, as the service)."""

    def __init__(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        from virtual_obstacles.geodesy import Origin

        self.origin = Origin(lat_deg, lon_deg, alt_m)

    def pos(self, north_m: float, east_m: float, down_m: float = 0.0) -> tuple[float, float, float]:
        lat, lon, alt = self.origin.ned_to_geodetic(north_m, east_m, down_m)
        return (round(lon, COORD_DECIMALS), round(lat, COORD_DECIMALS), round(alt, 2))


def load_report(path: Path) -> dict[str, Any]:
    """The parsed report; ConfigError naming the file and the reason when it is not one."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"--report {path}: cannot read: {err.strerror or err}") from err
    except ValueError as err:
        raise ConfigError(f"--report {path}: not JSON: {err}") from err
    if not isinstance(doc, dict) or "trajectory" not in doc:
        raise ConfigError(f"--report {path}: not a 'gcs-guidance sim' report (no 'trajectory')")
    return doc


def _scenario_parts(report: dict[str, Any], scenario: str | None) -> dict[str, Any]:
    """origin, obstacles, start_ned, waypoints_ned: from the report, else from the scenario."""
    keys = ("origin", "obstacles", "start_ned", "waypoints_ned")
    if scenario is None and all(k in report for k in keys):
        return {k: report[k] for k in keys}
    from virtual_obstacles.scenario import load_scenario
    from virtual_obstacles.solids import obstacle_to_fields

    name = scenario or report.get("scenario")
    if not isinstance(name, str):
        raise ConfigError("the report has no map keys (origin, obstacles): give --scenario")
    try:
        scen = load_scenario(name)
    except (ValueError, OSError) as err:
        raise ConfigError(
            f"the report has no map keys (origin, obstacles) and its scenario {name!r}"
            f" cannot be loaded ({err}): give --scenario NAME_OR_FILE"
        ) from err
    o = scen.origin
    return {
        "origin": {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m},
        "obstacles": [obstacle_to_fields(ob) for ob in scen.obstacles],
        "start_ned": list(scen.vehicle.start_ned),
        "waypoints_ned": [list(w) for w in scen.waypoints_ned],
    }


def _ring_ne(ob: dict[str, Any]) -> list[tuple[float, float]]:
    """An obstacle's footprint as (north, east) vertices, not closed."""
    n0, e0 = (float(v) for v in ob["center_ne"])
    if ob["kind"] == "box":
        hx, hy = (float(v) / 2.0 for v in ob["size_m"])
        yaw = math.radians(float(ob.get("yaw_deg", 0.0)))
        c, s = math.cos(yaw), math.sin(yaw)
        corners = ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))
        return [(n0 + c * x - s * y, e0 + s * x + c * y) for x, y in corners]
    # Circumscribed: the polygon's edges touch the circle, so it contains the whole cylinder.
    r = float(ob["radius_m"]) / math.cos(math.pi / CIRCLE_VERTICES)
    step = 2.0 * math.pi / CIRCLE_VERTICES
    return [
        (n0 + r * math.cos(k * step), e0 + r * math.sin(k * step)) for k in range(CIRCLE_VERTICES)
    ]


def signed_area(ring: Sequence[Sequence[float]]) -> float:
    """Shoelace area of a closed ring in its own (x, y) = (lon, lat) units: > 0 when the
    ring runs counter-clockwise."""
    return 0.5 * sum(a[0] * b[1] - b[0] * a[1] for a, b in itertools.pairwise(ring))


def _polygon(frame: _Frame, ring_ne: list[tuple[float, float]], down_m: float) -> tuple[Any, ...]:
    ring = [frame.pos(n, e, down_m) for n, e in ring_ne]
    ring.append(ring[0])  # closed: the last position is the first (RFC 7946 3.1.6)
    if signed_area(ring) < 0:  # counter-clockwise exterior in lon/lat
        ring.reverse()
    return tuple(ring)


def _interp(traj: list[list[float]], t: float) -> tuple[float, float, float] | None:
    """The track's (north, east, down) at time ``t`` (linear), None outside it."""
    if not traj or t < traj[0][0] or t > traj[-1][0]:
        return None
    times = [row[0] for row in traj]
    i = bisect.bisect_left(times, t)
    if times[i] == t or i == 0:
        row = traj[i]
        return (row[1], row[2], row[3])
    a, b = traj[i - 1], traj[i]
    f = (t - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
    n, e, d = (a[k] + f * (b[k] - a[k]) for k in (1, 2, 3))
    return (n, e, d)


def _style(feature: str, **extra: Any) -> dict[str, Any]:
    colour = COLOURS[feature]
    if feature == "obstacle":
        return {"fill": colour, "fill-opacity": 0.6, "stroke": "#404040", "stroke-width": 1}
    if feature in ("waypoint", "mode_change"):
        return {"marker-color": colour, "marker-size": "small", **extra}
    return {"stroke": colour, "stroke-width": 3 if feature == "track" else 2, **extra}


def report_features(report: dict[str, Any], scenario: str | None = None) -> list[Feature]:
    """The report's map features (see the module docstring), in drawing order."""
    parts = _scenario_parts(report, scenario)
    o = parts["origin"]
    frame = _Frame(float(o["lat_deg"]), float(o["lon_deg"]), float(o["alt_m"]))
    name = report.get("scenario", "?")
    out: list[Feature] = []
    for ob in parts["obstacles"]:
        props = {
            "name": str(ob["id"]),
            "feature": "obstacle",
            "id": ob["id"],
            "kind": ob["kind"],
            "height_m": ob["height_m"],
            "top_alt_m": round(frame.origin.alt_m + float(ob["height_m"]), 2),
        }
        props.update({k: ob[k] for k in ("size_m", "yaw_deg", "radius_m") if k in ob})
        props.update(_style("obstacle"))
        out.append(Feature("Polygon", _polygon(frame, _ring_ne(ob), 0.0), props))
    route = [parts["start_ned"], *parts["waypoints_ned"]]
    out.append(
        Feature(
            "LineString",
            tuple(frame.pos(*p) for p in route),
            {"name": f"mission ({name})", "feature": "mission", **_style("mission")},
        )
    )
    for k, p in enumerate(route):
        label = "start" if k == 0 else f"waypoint {k}"
        pos = frame.pos(*p)
        props = {"name": label, "feature": "waypoint", "alt_m": pos[2], **_style("waypoint")}
        out.append(Feature("Point", (pos,), props))
    traj: list[list[float]] = report.get("trajectory") or []
    if len(traj) >= 2:
        props = {
            "name": "flown track",
            "feature": "track",
            "t_start_s": traj[0][0],
            "t_end_s": traj[-1][0],
            "path_length_m": report.get("path_length_m"),
            "reached_goal": report.get("reached_goal"),
            "collisions": report.get("collisions"),
            **_style("track"),
        }
        out.append(Feature("LineString", tuple(frame.pos(*row[1:4]) for row in traj), props))
    for t, mode in report.get("mode_changes") or []:
        at = _interp(traj, float(t))
        if at is not None:
            props = {"name": f"{mode} at {float(t):.1f} s", "feature": "mode_change", "mode": mode}
            props.update({"t_s": t, **_style("mode_change")})
            out.append(Feature("Point", (frame.pos(*at),), props))
    reasons = report.get("transitions") or []
    for k, (t, state, path) in enumerate(report.get("transition_plans") or []):
        if len(path) < 2:
            continue
        reason = reasons[k][2] if k < len(reasons) and len(reasons[k]) > 2 else ""
        props = {
            "name": f"plan at {float(t):.1f} s ({state})",
            "feature": "plan",
            "t_s": t,
            "state": state,
            "reason": reason,
            **_style("plan"),
        }
        out.append(Feature("LineString", tuple(frame.pos(*p) for p in path), props))
    return out


def to_geojson(features: Sequence[Feature]) -> dict[str, Any]:
    """An RFC 7946 FeatureCollection (2-D positions; altitudes are in the properties)."""
    out = []
    for f in features:
        pos = [[c[0], c[1]] for c in f.coords]
        geometry: dict[str, Any]
        if f.kind == "Polygon":
            geometry = {"type": "Polygon", "coordinates": [pos]}
        elif f.kind == "LineString":
            geometry = {"type": "LineString", "coordinates": pos}
        else:
            geometry = {"type": "Point", "coordinates": pos[0]}
        out.append({"type": "Feature", "geometry": geometry, "properties": f.properties})
    return {"type": "FeatureCollection", "features": out}


def geojson_text(collection: dict[str, Any]) -> str:
    """The collection as JSON text, one feature per line (diffable, and small)."""
    lines = [json.dumps(f, allow_nan=False) for f in collection["features"]]
    return '{"type": "FeatureCollection", "features": [\n' + ",\n".join(lines) + "\n]}\n"


KML_NS = "http://www.opengis.net/kml/2.2"


def _kml_colour(hex_rgb: str, alpha: int = 255) -> str:
    """KML's aabbggrr from #rrggbb."""
    r, g, b = hex_rgb[1:3], hex_rgb[3:5], hex_rgb[5:7]
    return f"{alpha:02x}{b}{g}{r}"


def to_kml(features: Sequence[Feature], title: str) -> str:
    """KML 2.2: a folder per feature type; lines and points at their altitude AMSL
    (``absolute``), obstacles as prisms extruded from the ground to their top."""
    ET.register_namespace("", KML_NS)

    def sub(parent: ET.Element, tag: str, text: str | None = None) -> ET.Element:
        el = ET.SubElement(parent, f"{{{KML_NS}}}{tag}")
        if text is not None:
            el.text = text
        return el

    root = ET.Element(f"{{{KML_NS}}}kml")
    doc = sub(root, "Document")
    sub(doc, "name", title)
    for feature, colour in COLOURS.items():
        style = sub(doc, "Style")
        style.set("id", feature)
        # In the order of the KML 2.2 schema: IconStyle, LineStyle, PolyStyle.
        sub(sub(style, "IconStyle"), "color", _kml_colour(colour))
        line = sub(style, "LineStyle")
        sub(line, "color", _kml_colour(colour))
        sub(line, "width", "3" if feature == "track" else "2")
        sub(sub(style, "PolyStyle"), "color", _kml_colour(colour, 0x99))
    folders: dict[str, ET.Element] = {}
    titles = {
        "obstacle": "obstacles",
        "mission": "mission",
        "waypoint": "mission",
        "track": "flown track",
        "mode_change": "mode changes",
        "plan": "plans at transitions",
    }
    for f in features:
        kind = str(f.properties.get("feature", "other"))
        folder_name = titles.get(kind, kind)
        if folder_name not in folders:
            folders[folder_name] = sub(doc, "Folder")
            sub(folders[folder_name], "name", folder_name)
        pm = sub(folders[folder_name], "Placemark")
        sub(pm, "name", str(f.properties.get("name", "")))
        sub(pm, "styleUrl", f"#{kind}")
        data = sub(pm, "ExtendedData")
        for key, value in f.properties.items():
            if key in ("name", "feature") or key in _STYLE_KEYS:
                continue
            d = sub(data, "Data")
            d.set("name", key)
            sub(d, "value", json.dumps(value) if not isinstance(value, str) else value)
        if f.kind == "Polygon":
            height = float(f.properties.get("height_m", 0.0))
            geom = sub(pm, "Polygon")
            sub(geom, "extrude", "1")
            sub(geom, "altitudeMode", "relativeToGround")
            ring = sub(sub(geom, "outerBoundaryIs"), "LinearRing")
            sub(ring, "coordinates", " ".join(f"{c[0]},{c[1]},{height:g}" for c in f.coords))
        elif f.kind == "LineString":
            geom = sub(pm, "LineString")
            sub(geom, "altitudeMode", "absolute")
            sub(geom, "coordinates", " ".join(f"{c[0]},{c[1]},{c[2]:g}" for c in f.coords))
        else:
            geom = sub(pm, "Point")
            sub(geom, "altitudeMode", "absolute")
            c = f.coords[0]
            sub(geom, "coordinates", f"{c[0]},{c[1]},{c[2]:g}")
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")


_STYLE_KEYS = frozenset(
    {"fill", "fill-opacity", "stroke", "stroke-width", "marker-color", "marker-size"}
)


def export(
    report_path: Path,
    geojson_path: Path | None = None,
    kml_path: Path | None = None,
    scenario: str | None = None,
) -> list[Feature]:
    """Read the report, write the files asked for; returns the features written."""
    report = load_report(report_path)
    features = report_features(report, scenario)
    if geojson_path is not None:
        geojson_path.write_text(geojson_text(to_geojson(features)), encoding="utf-8")
    if kml_path is not None:
        title = f"gcs-guidance: {report.get('scenario', '?')} ({report.get('command', '?')})"
        kml_path.write_text(to_kml(features, title) + "\n", encoding="utf-8")
    return features
