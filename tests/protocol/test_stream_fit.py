"""Telemetry rates fitted to a link's bandwidth (``fit_rates_to_link``)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.protocol.codec import mavlink
from gcs_guidance.protocol.commands import DEFAULT_TELEMETRY_RATES_HZ
from gcs_guidance.protocol.streams import (
    LINK_BACKGROUND_BPS,
    LINK_BUDGET_FRACTION,
    LINK_QUIET_STREAMS_HZ,
    RATE_LADDER_HZ,
    fit_rates_to_link,
    packet_bytes,
    telemetry_bytes_per_s,
)

GPI = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ATT = mavlink.MAVLINK_MSG_ID_ATTITUDE


def test_sik_rates_fit_half_the_link_and_keep_the_camera_rate() -> None:
    rates = fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, 5700.0)
    total = telemetry_bytes_per_s(rates) + LINK_BACKGROUND_BPS
    assert total <= LINK_BUDGET_FRACTION * 5700.0
    # Position and attitude stay together, and at least at the camera's 10 Hz.
    assert rates[GPI] == rates[ATT] == 25.0
    assert set(LINK_QUIET_STREAMS_HZ) <= set(rates)


def test_signing_costs_bandwidth() -> None:
    assert packet_bytes(GPI, signed=True) == packet_bytes(GPI) + 13
    plain = fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, 5700.0)
    signed = fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, 5700.0, signed=True)
    assert telemetry_bytes_per_s(signed, signed=True) <= LINK_BUDGET_FRACTION * 5700.0
    assert signed[GPI] <= plain[GPI]


def test_a_fast_link_keeps_the_wanted_rates() -> None:
    rates = fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, 1e6)
    assert {k: rates[k] for k in DEFAULT_TELEMETRY_RATES_HZ} == dict(DEFAULT_TELEMETRY_RATES_HZ)


@settings(max_examples=200, deadline=None)
@given(bw=st.floats(100.0, 200_000.0), signed=st.booleans())
def test_fitted_rates_fit_or_bottom_out(bw: float, signed: bool) -> None:
    rates = fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, bw, signed=signed)
    fits = telemetry_bytes_per_s(rates, signed) <= LINK_BUDGET_FRACTION * bw - LINK_BACKGROUND_BPS
    assert fits or all(hz == 1.0 for hz in rates.values())
    for mid, hz in rates.items():
        wanted = DEFAULT_TELEMETRY_RATES_HZ.get(mid, 0.0)
        assert hz <= max(wanted, LINK_QUIET_STREAMS_HZ.get(mid, 0.0))
        assert hz in RATE_LADDER_HZ or hz == DEFAULT_TELEMETRY_RATES_HZ.get(mid)


def test_bad_bandwidth_is_refused() -> None:
    with pytest.raises(ValueError, match="bandwidth_Bps"):
        fit_rates_to_link(DEFAULT_TELEMETRY_RATES_HZ, 0.0)
