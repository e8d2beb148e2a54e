import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from gcs_guidance.core.geometry import (
    body_to_ned,
    body_to_unrolled,
    cart_to_polar,
    ned_to_unrolled_xy,
    polar_to_cart,
    propagate_polar,
    unrolled_xy_to_ned,
    wrap_angle_rad,
)

angles = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False)
coords = st.floats(-500, 500, allow_nan=False)


def test_wrap_angle_examples() -> None:
    assert wrap_angle_rad(3 * math.pi / 2) == -math.pi / 2
    assert wrap_angle_rad(math.pi) == -math.pi
    assert abs(float(wrap_angle_rad(-0.1)) + 0.1) < 1e-12


@given(angles)
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = float(wrap_angle_rad(a))
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


@given(st.floats(0.1, 1000), st.floats(-math.pi, math.pi))
def test_polar_cart_round_trip(r: float, b: float) -> None:
    r2, b2 = cart_to_polar(polar_to_cart(r, b))
    assert math.isclose(float(r2), r, rel_tol=1e-9)
    assert math.isclose(math.cos(float(b2) - b), 1.0, abs_tol=1e-9)


def test_eq5_straight_ahead_hand_computation() -> None:
    # Obstacle 100 m dead ahead of a MAV heading north; it flies 50 m north.
    r2, eta2 = propagate_polar(100.0, 0.0, 50.0, 0.0, 0.0, 0.0)
    assert math.isclose(float(r2), 50.0)
    assert abs(float(eta2)) < 1e-12


def test_eq5_turning_hand_computation() -> None:
    # Heading east, obstacle at 100 m, 30 deg right: NED (100 cos 120, 100 sin 120)
    # = (-50, 86.603). The MAV moves 50 m east and turns to heading south (180 deg):
    # relative NED (-50, 36.603), range 61.966 m, bearing atan2(36.603, -50) - 180 deg.
    r2, eta2 = propagate_polar(100.0, math.radians(30), 0.0, 50.0, math.radians(90), math.pi)
    assert math.isclose(
        float(r2), math.hypot(50.0, 100 * math.sin(math.radians(120)) - 50), rel_tol=1e-12
    )
    expected = math.degrees(math.atan2(36.60254037844386, -50.0)) - 180.0
    assert math.isclose(math.degrees(float(eta2)), expected, abs_tol=1e-9)
    assert math.isclose(math.degrees(float(eta2)), -36.2060, abs_tol=1e-3)


@given(st.floats(1, 400), st.floats(-math.pi, math.pi), coords, coords, angles, angles)
def test_eq5_is_the_rigid_frame_change(
    r1: float, eta1: float, dn: float, de: float, psi1: float, psi2: float
) -> None:
    # Through NED: obstacle offset in frame 1 -> NED -> minus the motion -> frame 2.
    p1 = polar_to_cart(r1, eta1)
    ned = unrolled_xy_to_ned(p1, psi1) - np.array([dn, de])
    p2 = ned_to_unrolled_xy(ned, psi2)
    r2, eta2 = propagate_polar(r1, eta1, dn, de, psi1, psi2)
    assert np.allclose(polar_to_cart(r2, eta2), p2, atol=1e-6)


def test_unrolled_frame_removes_roll() -> None:
    # Banked 90 deg right: the body y axis (right wing) points down.
    rot = body_to_unrolled(math.pi / 2, 0.0)
    assert np.allclose(rot @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-12)
    # Pitched up 90 deg: the nose points up (-z).
    assert np.allclose(body_to_unrolled(0.0, math.pi / 2) @ [1.0, 0, 0], [0, 0, -1], atol=1e-12)


def test_body_to_ned_heading() -> None:
    rot = body_to_ned(0.0, 0.0, math.pi / 2)  # heading east
    assert np.allclose(rot @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert np.allclose(rot @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-12)
