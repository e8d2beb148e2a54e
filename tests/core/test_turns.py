"""The turn estimate (``guidance.TurnEstimate``) against hand calculations, and the turn
radius the engine plans with."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_guidance.core.engine import AvoidanceEngine, Telemetry
from gcs_guidance.core.guidance import GRAVITY_MPS2, TurnEstimate, turn_radius_m


def fly_turn(
    est: TurnEstimate,
    seconds: float,
    rate_radps: float,
    roll_rad: float,
    airspeed_mps: float,
    t0: float = 0.0,
    yaw0: float = 0.0,
) -> tuple[float, float]:
    """Feed ``est`` a steady turn sampled at 10 Hz; returns the last (time, yaw)."""
    t, yaw = t0, yaw0
    for k in range(round(seconds * 10) + 1):
        t = t0 + 0.1 * k
        yaw = math.remainder(yaw0 + rate_radps * 0.1 * k, 2 * math.pi)
        est.update(t, yaw, roll_rad, airspeed_mps)
    return t, yaw


@settings(max_examples=200, deadline=None)
@given(
    airspeed=st.floats(8.0, 30.0),
    bank_deg=st.floats(15.5, 45.0),
    left=st.booleans(),
    yaw0=st.floats(-math.pi, math.pi),
)
def test_a_coordinated_turn_is_as_the_model_says(
    airspeed: float, bank_deg: float, left: bool, yaw0: float
) -> None:
    side = -1.0 if left else 1.0
    bank = side * math.radians(bank_deg)
    rate = GRAVITY_MPS2 * math.tan(bank) / airspeed  # psi-dot of a coordinated turn
    est = TurnEstimate()
    fly_turn(est, 6.0, rate, bank, airspeed, yaw0=yaw0)
    assert est.ratio == pytest.approx(1.0, abs=1e-6)


def test_a_slow_turn_is_learnt_as_a_wider_one() -> None:
    # ArduPlane's SITL: 16 deg/s at 30 deg of bank and 13 m/s. Airspeed over heading rate
    # is 13 / 0.27925 = 46.55 m; the model's 13^2 / (g tan 30) = 29.85 m: a ratio of 1.5597.
    want = (13.0 / math.radians(16.0)) / (13.0**2 / (GRAVITY_MPS2 * math.tan(math.radians(30))))
    assert want == pytest.approx(1.5597, abs=1e-4)
    est = TurnEstimate()
    fly_turn(est, 20.0, -math.radians(16.0), -math.radians(30.0), 13.0)
    # 196 windows folded in with weight 0.05: within 1e-4 of the ratio.
    assert est.ratio == pytest.approx(want, abs=1e-3)


def test_level_flight_and_a_turn_against_the_bank_teach_nothing() -> None:
    est = TurnEstimate()
    fly_turn(est, 5.0, 0.0, math.radians(2.0), 13.0)  # wings level
    fly_turn(est, 5.0, math.radians(10.0), math.radians(10.0), 13.0, t0=6.0)  # bank < 15 deg
    # Banked right while the heading swings left (a gust, a reversal): no sample.
    fly_turn(est, 5.0, -math.radians(20.0), math.radians(30.0), 13.0, t0=12.0)
    assert est.ratio == 1.0


def test_time_going_back_starts_afresh() -> None:
    est = TurnEstimate()
    _t, yaw = fly_turn(est, 10.0, math.radians(12.0), math.radians(30.0), 13.0, t0=100.0)
    assert est.ratio > 1.5
    est.update(3.0, yaw, math.radians(30.0), 13.0)  # a reboot
    assert est.ratio == 1.0


def test_the_engine_plans_with_the_wider_of_the_slack_and_the_learnt_turn() -> None:
    eng = AvoidanceEngine(())
    tel = Telemetry(0.0, (0.0, 0.0, -40.0), 0.0, 0.0, 0.0, 0.0, 13.0, "AUTO", None)
    model = turn_radius_m(13.0, eng.config.auto_bank_rad)
    assert eng._turn_radius_m(tel) == pytest.approx(eng.config.auto_turn_slack * model)
    fly_turn(eng.turns, 20.0, -math.radians(16.0), -math.radians(30.0), 13.0)
    assert eng._turn_radius_m(tel) == pytest.approx(eng.turns.ratio * model)
    assert eng._turn_radius_m(tel) == pytest.approx(1.5597 * model, rel=1e-3)
