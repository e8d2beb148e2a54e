"""``gcs-guidance export``: a sim report as GeoJSON (RFC 7946) and KML, checked against the
RFC's rules by hand, by the ``geojson`` package and by shapely, with one obstacle's corners
worked out by hand."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.shell.cli import main
from gcs_guidance.shell.export import report_features, signed_area, to_geojson
from gcs_guidance.shell.sim import SimOptions, run_sim

KML = "{http://www.opengis.net/kml/2.2}"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real flight-test flight's report.json (avoids twice, hands back twice)."""
    import asyncio

    res = asyncio.run(run_sim(SimOptions(scenario="flight-test")))
    path = tmp_path_factory.mktemp("export") / "report.json"
    path.write_text(json.dumps(res.report), encoding="utf-8")
    return path


def _export(tmp_path: Path, report: Path, *extra: str) -> dict[str, Any]:
    out = tmp_path / "out.geojson"
    code = main(["export", "--report", str(report), "--geojson", str(out), *extra])
    assert code == 0
    doc: dict[str, Any] = json.loads(out.read_text(encoding="utf-8"))
    return doc


def _positions(geometry: dict[str, Any]) -> list[list[float]]:
    c = geometry["coordinates"]
    if geometry["type"] == "Point":
        return [c]
    if geometry["type"] == "LineString":
        return list(c)
    return [p for ring in c for p in ring]


def check_rfc7946(doc: dict[str, Any]) -> None:
    """The RFC 7946 rules a consumer depends on, checked by hand."""
    assert doc["type"] == "FeatureCollection"
    assert "crs" not in doc  # removed by RFC 7946: WGS 84 lon/lat only
    for f in doc["features"]:
        assert f["type"] == "Feature" and isinstance(f["properties"], dict)
        g = f["geometry"]
        for p in _positions(g):
            assert len(p) == 2 and all(isinstance(v, float) and math.isfinite(v) for v in p)
            assert -180.0 <= p[0] <= 180.0 and -90.0 <= p[1] <= 90.0
        if g["type"] == "Polygon":
            assert len(g["coordinates"]) == 1  # exterior only
            ring = g["coordinates"][0]
            assert len(ring) >= 4 and ring[0] == ring[-1]  # a closed linear ring (3.1.6)
            assert signed_area(ring) > 0  # counter-clockwise exterior (3.1.6)
        elif g["type"] == "LineString":
            assert len(g["coordinates"]) >= 2  # 3.1.4


def test_geojson_of_a_flight_follows_rfc_7946(tmp_path: Path, flight: Path) -> None:
    doc = _export(tmp_path, flight)
    check_rfc7946(doc)
    kinds = [f["properties"]["feature"] for f in doc["features"]]
    report = json.loads(flight.read_text())
    assert kinds.count("obstacle") == 3
    assert kinds.count("mission") == 1 and kinds.count("waypoint") == 2  # start and goal
    assert kinds.count("track") == 1
    # One plan per transition (a takeover, its hand-back and AUTO confirmed, at least).
    assert kinds.count("plan") == len(report["transitions"]) >= 3
    assert kinds.count("mode_change") == len(report["mode_changes"])
    track = next(f for f in doc["features"] if f["properties"]["feature"] == "track")
    assert len(track["geometry"]["coordinates"]) == len(report["trajectory"])
    plans = [f["properties"] for f in doc["features"] if f["properties"]["feature"] == "plan"]
    assert [p["state"] for p in plans] == [t[1] for t in report["transitions"]]
    assert plans[0]["reason"].startswith("line to waypoint 1 blocked")
    modes = [f["properties"]["mode"] for f in doc["features"] if "mode" in f["properties"]]
    assert "GUIDED" in modes and "AUTO" in modes


def test_one_obstacle_by_hand(tmp_path: Path, flight: Path) -> None:
    """flight-test's obstacle A: a 20 m x 20 m box centred 80 m south, 10 m east of the
    origin (40.1447 N, 111.6660 W); north -90..-70 m, east 0..20 m. With ArduPilot's
    111318.845 m per degree of latitude (times cos 40.1447 deg for longitude):
    lat 40.1447 - 90/111318.845 = 40.1438915, 40.1447 - 70/111318.845 = 40.1440712;
    lon -111.666 + 20/(111318.845 cos 40.1447 deg) = -111.6657650."""
    doc = _export(tmp_path, flight)
    a = next(f for f in doc["features"] if f["properties"].get("id") == "A")
    assert a["properties"]["name"] == "A" and a["properties"]["height_m"] == 100.0
    ring = a["geometry"]["coordinates"][0]
    s, n, w, e = 40.1438915, 40.1440712, -111.6660000, -111.6657650
    # Counter-clockwise from the north-east corner, longitude first.
    expected = [[e, n], [w, n], [w, s], [e, s], [e, n]]
    assert len(ring) == 5
    for got, want in zip(ring, expected, strict=True):
        assert got == pytest.approx(want, abs=1.5e-7)


def test_the_geojson_package_and_shapely_accept_it(tmp_path: Path, flight: Path) -> None:
    geojson = pytest.importorskip("geojson")
    shapely_geometry = pytest.importorskip("shapely.geometry")
    out = tmp_path / "out.geojson"
    assert main(["export", "--report", str(flight), "--geojson", str(out)]) == 0
    obj = geojson.loads(out.read_text(encoding="utf-8"))
    assert obj.is_valid, obj.errors()
    for f in obj["features"]:
        shape = shapely_geometry.shape(f["geometry"])
        assert shape.is_valid, f["properties"]
        if shape.geom_type == "Polygon":
            assert shape.exterior.is_ccw


@pytest.mark.parametrize("scenario", ["single-on-path", "paper-sim", "wall-with-gap"])
def test_every_obstacle_kind_is_a_valid_polygon_containing_the_obstacle(scenario: str) -> None:
    """Cylinders become 32-gons drawn round the circle: the polygon contains the footprint."""
    from shapely.geometry import Point, Polygon

    from virtual_obstacles.scenario import load_scenario
    from virtual_obstacles.solids import Box

    scen = load_scenario(scenario)
    report = {"scenario": scenario, "trajectory": []}
    doc = to_geojson(report_features(report))
    check_rfc7946(doc)
    polys = {f["properties"]["id"]: f for f in doc["features"] if "id" in f["properties"]}
    assert set(polys) == {ob.id for ob in scen.obstacles}
    o = scen.origin
    for ob in scen.obstacles:
        ring = polys[ob.id]["geometry"]["coordinates"][0]
        # Back to local metres (east, north) for a metric containment check.
        local = [o.geodetic_to_ned(lat, lon, o.alt_m)[1::-1] for lon, lat in ring]
        poly = Polygon(local)
        assert poly.is_valid and poly.exterior.is_ccw
        if isinstance(ob, Box):
            assert poly.area == pytest.approx(ob.size_m[0] * ob.size_m[1], rel=1e-2)  # 1 cm
        else:
            circle = Point(ob.center_ne[1], ob.center_ne[0]).buffer(ob.radius_m, 256)
            # Up to the 7 decimals of a coordinate (1e-7 deg, about 1 cm).
            assert poly.buffer(0.02).contains(circle)
            assert poly.area < circle.area * 1.01


def test_kml_has_the_same_features_lon_lat_first(tmp_path: Path, flight: Path) -> None:
    out = tmp_path / "out.kml"
    assert main(["export", "--report", str(flight), "--kml", str(out)]) == 0
    root = ET.parse(out).getroot()
    assert root.tag == f"{KML}kml"
    marks = root.findall(f".//{KML}Placemark")
    features = report_features(json.loads(flight.read_text()))
    assert [m.findtext(f"{KML}name") for m in marks] == [f.properties["name"] for f in features]
    a = next(m for m in marks if m.findtext(f"{KML}name") == "A")
    coords = a.findtext(f".//{KML}outerBoundaryIs/{KML}LinearRing/{KML}coordinates")
    assert coords is not None
    first = [float(v) for v in coords.split()[0].split(",")]
    assert first == pytest.approx([-111.6657650, 40.1440712, 100.0], abs=1.5e-7)
    track = next(m for m in marks if m.findtext(f"{KML}name") == "flown track")
    assert track.findtext(f".//{KML}altitudeMode") == "absolute"


def test_a_report_without_the_map_keys_takes_them_from_its_scenario(
    tmp_path: Path, flight: Path
) -> None:
    """Reports written before origin/obstacles/waypoints_ned existed still export."""
    report = json.loads(flight.read_text())
    for key in ("origin", "obstacles", "start_ned", "waypoints_ned", "transition_plans"):
        del report[key]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(report))
    doc = _export(tmp_path, old)
    check_rfc7946(doc)
    new = _export(tmp_path, flight)
    strip = [f for f in new["features"] if f["properties"]["feature"] != "plan"]
    assert doc["features"] == strip


def test_export_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["export", "--report", str(bad), "--geojson", str(tmp_path / "o")]) == 2
    assert "not JSON" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text('{"scenario": "x"}')
    assert main(["export", "--report", str(other), "--geojson", str(tmp_path / "o")]) == 2
    assert "not a 'gcs-guidance sim' report" in capsys.readouterr().err
    assert main(["export", "--report", str(other)]) == 2
    assert "--geojson" in capsys.readouterr().err
    unknown = tmp_path / "unknown.json"
    unknown.write_text('{"scenario": "no-such-field", "trajectory": []}')
    assert main(["export", "--report", str(unknown), "--kml", str(tmp_path / "o.kml")]) == 2
    assert "--scenario" in capsys.readouterr().err
