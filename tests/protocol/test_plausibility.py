"""The pure plausibility filter and the request limits (issue 13, section 0)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.protocol.limits import HoldOff, ModeRequestLimiter, accept_mission
from gcs_guidance.protocol.plausibility import (
    PlausibilityLimits,
    PositionFilter,
    TimeFilter,
    attitude_in_range,
    vfr_hud_in_range,
)

LIM = PlausibilityLimits()
M_PER_DEG = 111_320.0


def _flight(
    speed_mps: float, climb_mps: float, turn_radps: float, seconds: float, rate_hz: float = 40.0
) -> list[tuple[float, float, float, float, tuple[float, float, float]]]:
    """A genuine track: (t, lat, lon, alt, vel) at ``rate_hz``, turning and climbing."""
    lat, lon, alt, heading = 40.1447, -111.666, 1487.0, 0.3
    out = []
    dt = 1.0 / rate_hz
    for i in range(int(seconds * rate_hz)):
        vn, ve = speed_mps * math.cos(heading), speed_mps * math.sin(heading)
        out.append((i * dt, lat, lon, alt, (vn, ve, -climb_mps)))
        lat += vn * dt / M_PER_DEG
        lon += ve * dt / (M_PER_DEG * math.cos(math.radians(lat)))
        alt += climb_mps * dt
        heading += turn_radps * dt
    return out


@settings(max_examples=60, deadline=None)
@given(
    speed=st.floats(0.0, 60.0),
    climb=st.floats(-20.0, 20.0),
    turn=st.floats(-1.5, 1.5),  # 85 deg/s: more than a 60 deg bank at 12 m/s
    rate=st.sampled_from([1.0, 4.0, 10.0, 40.0, 50.0]),
)
def test_a_genuine_flight_is_never_dropped(
    speed: float, climb: float, turn: float, rate: float
) -> None:
    """Fast turns and climbs of any fixed-wing MAV, at any telemetry rate: all accepted."""
    times, pos = TimeFilter(LIM), PositionFilter(LIM)
    for t, lat, lon, alt, vel in _flight(speed, climb, turn, 20.0, rate):
        assert times.check(t, t) == "ok"
        assert pos.check(t, t, lat, lon, alt, vel) == "ok", (t, lat, lon, alt)


@settings(max_examples=60, deadline=None)
@given(
    bad_every=st.integers(2, 30),
    jump_m=st.floats(2_000.0, 1e7),
    axis=st.sampled_from(["north", "east", "up"]),
)
def test_jumps_are_dropped_whatever_their_pattern(bad_every: int, jump_m: float, axis: str) -> None:
    """One sample in every ``bad_every`` teleported by ``jump_m``: every one dropped, every
    genuine one kept, the anchor never moves to the lie."""
    times, pos = TimeFilter(LIM), PositionFilter(LIM)
    for i, (t, lat, lon, alt, vel) in enumerate(_flight(25.0, 3.0, 0.2, 15.0)):
        bad = i % bad_every == bad_every - 1
        if bad:
            if axis == "north":
                lat = max(min(lat + jump_m / M_PER_DEG, 90.0), -90.0)
            elif axis == "east":
                lon = (lon + jump_m / M_PER_DEG + 180.0) % 360.0 - 180.0
            else:
                alt += jump_m
        assert times.check(t, t) == "ok"
        verdict = pos.check(t, t, lat, lon, alt, vel)
        assert verdict in (("jump", "range") if bad else ("ok",)), (i, verdict)


def test_altitude_jumps_for_half_of_every_three_seconds_never_believed() -> None:
    times, pos = TimeFilter(LIM), PositionFilter(LIM)
    verdicts = []
    for t, lat, lon, alt, vel in _flight(20.0, 0.0, 0.0, 30.0):
        lie = t > 5.0 and (t % 3.0) < 1.5
        assert times.check(t, t) == "ok"
        verdicts.append((lie, pos.check(t, t, lat, lon, alt + (10_000.0 if lie else 0.0), vel)))
    assert all(v == "jump" for lie, v in verdicts if lie)
    assert all(v == "ok" for lie, v in verdicts if not lie)


@pytest.mark.parametrize(
    ("lat", "lon", "alt", "vel"),
    [
        (100.0, 0.0, 100.0, (0.0, 0.0, 0.0)),
        (40.0, 181.0, 100.0, (0.0, 0.0, 0.0)),
        (40.0, 10.0, 30_000.0, (0.0, 0.0, 0.0)),
        (40.0, 10.0, math.nan, (0.0, 0.0, 0.0)),
        (40.0, 10.0, 100.0, (300.0, 0.0, 0.0)),
        (40.0, 10.0, 100.0, (0.0, 0.0, 100.0)),
        (0.0, 0.0, 100.0, (0.0, 0.0, 0.0)),  # ArduPilot before its first GPS fix
    ],
)
def test_out_of_range_positions(
    lat: float, lon: float, alt: float, vel: tuple[float, float, float]
) -> None:
    assert PositionFilter(LIM).check(1.0, 1.0, lat, lon, alt, vel) == "range"


def test_attitude_and_hud_ranges() -> None:
    assert attitude_in_range(0.9, -0.3, 3.1, (2.0, 0.5, 1.0), LIM)
    assert not attitude_in_range(4.0, 0.0, 0.0, (0.0, 0.0, 0.0), LIM)
    assert not attitude_in_range(0.0, 0.0, 0.0, (50.0, 0.0, 0.0), LIM)
    assert not attitude_in_range(math.inf, 0.0, 0.0, (0.0, 0.0, 0.0), LIM)
    assert vfr_hud_in_range(22.0, 25.0, -3.0, LIM)
    assert not vfr_hud_in_range(-1.0, 25.0, 0.0, LIM)
    assert not vfr_hud_in_range(500.0, 25.0, 0.0, LIM)


@settings(max_examples=100, deadline=None)
@given(
    bad=st.lists(st.sampled_from([0, 1, 0xFFFFFFFF, 2_000_000, 50]), min_size=1, max_size=40),
    gap=st.integers(2, 10),
)
def test_isolated_bad_times_never_a_reboot(bad: list[int], gap: int) -> None:
    """Bad time_boot_ms values, never two in a row: dropped, never a reboot or re-anchor."""
    tf = TimeFilter(LIM)
    t_ms, wall = 100_000, 0.0
    bad_iter = iter(bad)
    for i in range(len(bad) * gap + 5):
        wall += 0.025
        t_ms += 25
        value = next(bad_iter, None) if i % gap == gap - 1 else None
        verdict = tf.check((t_ms if value is None else value) / 1000.0, wall)
        assert verdict in ("ok", "time"), verdict
        if value is None:
            assert verdict == "ok"


def test_a_reboot_needs_consistent_evidence_and_a_link_outage_is_no_jump() -> None:
    tf = TimeFilter(LIM)
    assert tf.check(500.0, 10.0) == "ok"
    assert [tf.check(1.0 + 0.1 * k, 10.1 + 0.1 * k) for k in range(3)] == [
        "time",
        "time",
        "rebooted",
    ]
    assert tf.newest_s == pytest.approx(1.2)
    # 60 s of silence (wall), then vehicle time 60 s later: a plausible step, not a jump
    assert tf.check(61.2, 70.4) == "ok"
    # an accelerated SITL (10x): 1 s of wall, 10 s of vehicle time
    assert tf.check(71.2, 71.4) == "ok"


def test_mode_request_limiter() -> None:
    lim = ModeRequestLimiter(max_requests=4, window_s=10.0, repeat_s=1.0)
    sent = [t for t in (0.1 * k for k in range(300)) if lim.allow("GUIDED" if t % 2 else "AUTO", t)]
    # a request every frame for 30 s: never more than 4 in any 10 s
    assert all(sum(1 for u in sent if t <= u < t + 10.0) <= 4 for t in sent)
    assert len(sent) >= 8 and lim.refused == 300 - len(sent)
    # the same mode at most once a second
    lim2 = ModeRequestLimiter(max_requests=10)
    assert lim2.allow("GUIDED", 0.0) and not lim2.allow("GUIDED", 0.5)
    assert lim2.allow("AUTO", 0.5) and lim2.allow("GUIDED", 1.0)
    assert lim2.room(1.0, 7) and not lim2.room(1.0, 8)


def test_hold_off_defers_and_never_loses() -> None:
    h = HoldOff(10.0)
    assert h.request(0.0)
    assert not h.request(1.0) and not h.request(2.0)  # a storm: one deferred request
    assert h.deferred == 1 and h.due_s == 10.0
    assert not h.poll(9.9) and h.poll(10.0) and not h.poll(10.1)
    assert not h.request(15.0) and h.poll(20.0)


def test_accept_mission() -> None:
    assert not accept_mission(0, 5, "avoiding") and not accept_mission(0, 5, "rejoining")
    assert accept_mission(0, 5, "monitor") and accept_mission(0, 0, "avoiding")
    assert accept_mission(3, 5, "avoiding")


def test_a_fast_forwarded_clock_is_held_to_the_maximum_speedup() -> None:
    """Vehicle time stepping 1 s per packet, 1,000 packets per wall second: accepted only as
    fast as 20x the wall clock (plus 5 s), so guidance never runs faster than that."""
    tf = TimeFilter(LIM)
    accepted = [k for k in range(1000) if tf.check(100.0 + k, 0.001 * k) == "ok"]
    assert tf.newest_s is not None
    assert tf.newest_s - 100.0 <= LIM.max_time_step_s + LIM.max_speedup * 1.0
    assert len(accepted) < 30


def test_after_a_reboot_the_first_fix_is_not_believed_blindly() -> None:
    """The vehicle reboots (its clock restarts at 1 s) while a liar holds its altitude 10 km
    up: the lie is still dropped, and the true fixes after the reboot, reachable from where
    the vehicle was in the wall time since, are kept."""
    pos = PositionFilter(LIM)
    track = _flight(20.0, 0.0, 0.1, 6.0, rate_hz=10.0)
    for t, lat, lon, alt, vel in track[:30]:
        assert pos.check(t, t, lat, lon, alt, vel) == "ok"
    pos.reset()
    wall0 = track[29][0]
    for i, (_, lat, lon, alt, vel) in enumerate(track[30:40]):
        wall = wall0 + 0.1 * (i + 1)
        t_new = 1.0 + 0.1 * i  # the restarted clock
        assert pos.check(t_new, wall, lat, lon, alt + 10_000.0, vel) == "jump"
        assert pos.check(t_new + 0.01, wall + 0.01, lat, lon, alt, vel) == "ok"
