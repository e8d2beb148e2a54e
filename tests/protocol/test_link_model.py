"""The radio link model's statistics: bandwidth cap, latency quantiles, loss rate and bursts,
determinism per seed, and the profile file's validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.protocol.link_model import (
    LOSSY,
    PROFILES,
    SIK,
    LinkDirection,
    LinkProfile,
    LinkProfileError,
    RadioLink,
    profile_from_mapping,
)

# Arrivals: (gap since the previous packet in s, size in bytes) -- from idle to flooded.
arrivals = st.lists(
    st.tuples(st.floats(0.0, 0.05, allow_nan=False), st.integers(12, 280)),
    min_size=1,
    max_size=400,
)


Outcome = list[tuple[float, float | None, int]]


def _run(direction: LinkDirection, rows: list[tuple[float, int]]) -> Outcome:
    now, out = 0.0, []
    for gap, size in rows:
        now += gap
        out.append((now, direction.submit(size, now), size))
    return out


@settings(max_examples=150, deadline=None)
@given(rows=arrivals, seed=st.integers(0, 2**32 - 1))
def test_deliveries_never_exceed_the_token_bucket(rows: list[tuple[float, int]], seed: int) -> None:
    link = RadioLink(SIK, seed)
    out = _run(link.down, rows)
    delivered = [(t, n) for _, t, n in out if t is not None]
    times = [t for t, _ in delivered]
    assert times == sorted(times), "a radio delivers in order"
    assert all(t >= now for now, t, _ in out if t is not None)
    rate, burst = SIK.bandwidth_Bps, SIK.burst_bytes
    assert rate is not None
    # Any window [t_i, t_j] carries at most burst + rate * (t_j - t_i) bytes.
    arr = np.array(delivered, dtype=float).reshape(-1, 2)
    cum = np.concatenate([[0.0], np.cumsum(arr[:, 1])])
    for i in range(len(arr)):
        span = arr[i:, 0] - arr[i, 0]
        sent = cum[i + 1 :] - cum[i]
        assert np.all(sent <= burst + rate * span + 1e-6)
    # Nothing accepted waits in the queue beyond its capacity: the backlog stays bounded.
    assert SIK.queue_bytes is not None
    for now, t, _ in out:
        if t is not None:
            assert t - now <= 20.0 * SIK.latency_p95_s + SIK.queue_bytes / rate


@settings(max_examples=30, deadline=None)
@given(rows=arrivals, seed=st.integers(0, 2**32 - 1))
def test_same_seed_same_outcome(rows: list[tuple[float, int]], seed: int) -> None:
    a = _run(RadioLink(SIK, seed).down, rows)
    b = _run(RadioLink(SIK, seed).down, rows)
    assert a == b


def test_other_seed_other_outcome_and_directions_differ() -> None:
    rows = [(0.02, 40)] * 2000
    a, b = RadioLink(SIK, 1), RadioLink(SIK, 2)
    assert _run(a.down, rows) != _run(b.down, rows)
    c = RadioLink(SIK, 1)
    assert _run(c.down, rows) != _run(c.up, rows)


def test_latency_quantiles_of_sik_at_light_load() -> None:
    # 40-byte packets every 100 ms: far below the bandwidth, so the delay is the latency.
    d = RadioLink(SIK, 7).down
    delays = [t - now for now, t, _ in _run(d, [(0.1, 40)] * 20000) if t is not None]
    med, p95 = np.quantile(delays, [0.5, 0.95])
    assert med == pytest.approx(0.080, abs=0.004)
    assert p95 == pytest.approx(0.140, abs=0.008)


def test_bandwidth_is_reached_under_load() -> None:
    # Offered 2x the bandwidth (with the queue dropping the excess): ~5.7 KB/s come out.
    d = RadioLink(SIK, 3).down
    out = _run(d, [(40 / 11400.0, 40)] * 30000)
    times = np.array([t for _, t, _ in out if t is not None])
    n = np.array([s for _, t, s in out if t is not None])
    window = (times > 10.0) & (times <= 90.0)
    assert n[window].sum() / 80.0 == pytest.approx(5700.0, rel=0.02)
    assert d.stats.overflowed > 0


@pytest.mark.parametrize(("profile", "low", "high"), [(SIK, 0.02, 0.05), (LOSSY, 0.18, 0.22)])
def test_loss_rate_within_bounds_and_bursty(profile: LinkProfile, low: float, high: float) -> None:
    d = RadioLink(profile, 11).down
    lost = np.array([t is None for _, t, _ in _run(d, [(0.1, 40)] * 100000)])
    assert low <= lost.mean() <= high
    assert d.stats.lost == lost.sum() and d.stats.overflowed == 0
    # Mean length of a run of consecutive losses: the profile's burst length.
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert runs.mean() == pytest.approx(profile.loss_burst_packets, rel=0.1)


def test_ideal_is_a_wire() -> None:
    d = RadioLink(PROFILES["ideal"], 0).down
    assert all(t == now for now, t, _ in _run(d, [(0.001, 280)] * 1000))


def test_profile_file_errors_name_file_field_and_reason() -> None:
    p = profile_from_mapping({"link": {"bandwidth_Bps": 1200.0, "loss": 0.1}}, "slow.toml")
    assert p.name == "slow.toml" and p.bandwidth_Bps == 1200.0
    bad: list[tuple[dict[str, object], str]] = [
        ({"link": {"loss": 1.5}}, "slow.toml: link.loss: must be 0..0.9"),
        ({"link": {"latency_p95_s": 0.01, "latency_median_s": 0.08}}, "link.latency_p95_s"),
        ({"link": {"bandwith_Bps": 10}}, "link.bandwith_Bps: unknown key"),
        ({"link": {"burst_bytes": 600.5}}, "link.burst_bytes: expected an integer"),
        ({"link": {"loss": "high"}}, "link.loss: expected a number"),
        ({"link": 3}, "link: expected a table"),
    ]
    for doc, message in bad:
        with pytest.raises(LinkProfileError, match=message.replace(".", r"\.")):
            profile_from_mapping(doc, "slow.toml")
