import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from gcs_guidance.core.uncertainty import SweetSpotModel, ellipse_axes, polar_cov_to_cart


def test_sweet_spot_paper_values() -> None:
    m = SweetSpotModel()
    # eq. (4) with a0 = 0.1528, a1 = 0.001, a2 = 0: at 100 m sigma_r^2 = 10 + 0.1528.
    assert math.isclose(float(m.range_var_m2(100.0)), 10.1528)
    assert math.isclose(float(m.bearing_var_rad2(100.0)), 0.00002 * 10.1528)
    assert math.isclose(float(m.range_var_m2(0.0)), 0.1528)  # minimum at the origin (a2 = 0)


def test_bad_parameters_rejected() -> None:
    import pytest

    with pytest.raises(ValueError, match="a0"):
        SweetSpotModel(a0=-1.0)
    with pytest.raises(ValueError, match="alpha"):
        SweetSpotModel(alpha=float("nan"))


@given(st.floats(1, 300), st.floats(-math.pi, math.pi))
def test_cartesian_ellipse_axes_are_range_and_cross_range(r: float, b: float) -> None:
    m = SweetSpotModel()
    cov = polar_cov_to_cart(r, b, m.polar_cov(r))
    major, minor, _ = ellipse_axes(cov)
    sr = math.sqrt(float(m.range_var_m2(r)))
    cross = r * math.sqrt(float(m.bearing_var_rad2(r)))
    assert math.isclose(major, max(sr, cross), rel_tol=1e-6)
    assert math.isclose(minor, min(sr, cross), rel_tol=1e-6)


def test_samples_have_model_spread() -> None:
    m = SweetSpotModel()
    dr, db = m.sample(np.full(20000, 200.0), np.random.default_rng(1))
    assert math.isclose(float(dr.std()), math.sqrt(float(m.range_var_m2(200.0))), rel_tol=0.03)
    assert math.isclose(float(db.std()), math.sqrt(float(m.bearing_var_rad2(200.0))), rel_tol=0.03)
