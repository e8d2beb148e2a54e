"""Origin: ArduPilot flat-earth scaling, exact round trips."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from virtual_obstacles.geodesy import LOCATION_SCALING_FACTOR, Origin

ORIGIN = Origin(40.1447, -111.6660, 1387.0)


def test_scaling_matches_ardupilot() -> None:
    lat, lon, alt = ORIGIN.ned_to_geodetic(LOCATION_SCALING_FACTOR, 0.0, 0.0)
    assert lat - ORIGIN.lat_deg == pytest.approx(1e-7, rel=1e-6)
    assert lon == ORIGIN.lon_deg and alt == 1387.0
    _, lon, _ = ORIGIN.ned_to_geodetic(0.0, LOCATION_SCALING_FACTOR, 0.0)
    assert lon - ORIGIN.lon_deg == pytest.approx(
        1e-7 / math.cos(math.radians(ORIGIN.lat_deg)), rel=1e-6
    )


def test_down_is_altitude_below_origin() -> None:
    assert ORIGIN.ned_to_geodetic(0.0, 0.0, -25.0)[2] == pytest.approx(1412.0)
    assert ORIGIN.geodetic_to_ned(ORIGIN.lat_deg, ORIGIN.lon_deg, 1412.0)[2] == pytest.approx(-25)


@given(
    n=st.floats(-5000, 5000), e=st.floats(-5000, 5000), d=st.floats(-500, 10),
    lat=st.floats(-80, 80), lon=st.floats(-180, 180),
)  # fmt: skip
def test_round_trip_to_the_millimetre(n: float, e: float, d: float, lat: float, lon: float) -> None:
    origin = Origin(lat, lon, 100.0)
    back = origin.geodetic_to_ned(*origin.ned_to_geodetic(n, e, d))
    assert back == pytest.approx((n, e, d), abs=1e-3)


def test_invalid_origin() -> None:
    with pytest.raises(ValueError):
        Origin(91.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Origin(0.0, math.nan, 0.0)
