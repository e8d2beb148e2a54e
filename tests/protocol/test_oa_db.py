"""ADSB_VEHICLE "OA_DB" items as ArduPilot's AP_OADatabase sends them, decoded by pymavlink."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.oa_db import OaDbItem, OaDbPublisher, adsb_oa_db

POLE = OaDbItem(40.1447, -111.666, 1487.0, 6.0)


def wire(msg: Any) -> Any:
    (back,) = MavCodec().feed(MavCodec().encode(msg))
    return back


def test_fields_are_used_as_arduplane_uses_them() -> None:
    m = wire(adsb_oa_db(3, POLE))
    assert m.get_type() == "ADSB_VEHICLE" and m.callsign == "OA_DB"
    assert m.ICAO_address == 3
    assert (m.lat, m.lon) == (401447000, -1116660000)
    assert m.altitude == 148700  # centimetres, as ArduPilot's Location.alt
    assert m.squawk == 600  # the radius in centimetres
    assert (m.emitter_type, m.heading, m.hor_velocity, m.flags, m.tslc) == (255, 0, 0, 0, 0)
    cleared = wire(adsb_oa_db(3, None))
    assert (cleared.ICAO_address, cleared.lat, cleared.lon, cleared.squawk) == (3, 0, 0, 0)


def test_new_changed_removed_and_periodic() -> None:
    pub = OaDbPublisher(period_s=5.0, max_per_update=5)
    first = [wire(m) for m in pub.update({"A": POLE, "B": POLE}, 0.0)]
    assert [m.ICAO_address for m in first] == [0, 1]
    assert pub.update({"A": POLE, "B": POLE}, 1.0) == []  # nothing new: nothing sent
    moved = OaDbItem(40.145, -111.666, 1487.0, 6.0)
    again = [wire(m) for m in pub.update({"A": POLE, "B": moved}, 2.0)]
    assert [(m.ICAO_address, m.lat) for m in again] == [(1, 401450000)]
    gone = [wire(m) for m in pub.update({"A": POLE, "C": POLE}, 3.0)]
    assert [(m.ICAO_address, m.squawk) for m in gone] == [(1, 0), (2, 600)]  # B cleared, C new
    periodic = [wire(m) for m in pub.update({"A": POLE, "C": POLE}, 5.0)]
    assert sorted(m.ICAO_address for m in periodic) == [0, 2]


def test_a_large_field_is_spread_over_calls() -> None:
    pub = OaDbPublisher(max_per_update=4)
    items = {f"P{k}": POLE for k in range(10)}
    counts = [len(pub.update(items, 0.1 * k)) for k in range(4)]
    assert counts == [4, 4, 2, 0]
    with pytest.raises(ValueError):
        OaDbPublisher(period_s=0.0)


def test_obstacle_distance_bins_the_nearest_point_per_5_degrees() -> None:
    from gcs_guidance.protocol.oa_db import obstacle_distance

    pts = np.array([[100.0, 0.0], [60.0, 1.0], [0.0, 50.0], [-10.0, -0.1], [0.0, -400.0]])
    m = wire(obstacle_distance(pts, 1_000_000, max_distance_m=320.0))
    assert m.get_type() == "OBSTACLE_DISTANCE" and m.frame == 12  # MAV_FRAME_BODY_FRD
    assert (m.increment, m.min_distance, m.max_distance) == (5, 100, 32000)
    d = list(m.distances)
    assert d[0] == 6001  # the nearer of the two ahead: hypot(60, 1) = 60.008 m
    assert d[18] == 5000  # 90 deg to the right
    assert d[36] == 1000  # behind
    assert d[54] == 32001  # 400 m to the left is beyond the map: "no obstacle"
    assert sum(v != 32001 for v in d) == 3
