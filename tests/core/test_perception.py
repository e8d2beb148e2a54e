import math

import numpy as np
import pytest

from gcs_guidance.core.depth_map import DepthMap, pixel_angles
from gcs_guidance.core.perception import detect_obstacles
from gcs_guidance.errors import InvalidInputError

from .conftest import render_poles


def test_eq1_pixel_angles() -> None:
    eta, theta = pixel_angles(20, 20, 17.0)
    # Column i = 1 (index 0): eta = atan((1 - 10.5) / f); row j = 20: theta = atan(9.5 / f).
    assert math.isclose(float(eta[0, 0]), math.atan(-9.5 / 17.0))
    assert math.isclose(float(theta[19, 0]), math.atan(9.5 / 17.0))
    assert np.all(eta[:, 10] > 0) and np.all(eta[:, 9] < 0)


def test_range_is_ttc_times_airspeed() -> None:
    depth = DepthMap(np.full((4, 4), 2.0), 4.0, 0.0, 0.0, 0.0, 13.0)
    assert np.allclose(depth.range_m, 26.0)


def test_single_pole_localised() -> None:
    depth = render_poles([(80.0, 10.0, 3.0)])
    (det,) = detect_obstacles(depth)
    # The visible face is the side towards the MAV: range about 80 - 3 (the pole's front).
    assert 76.0 < det.range_m < 80.5
    assert math.isclose(det.bearing_rad, math.atan2(10.0, 80.0), abs_tol=math.radians(2.0))
    assert det.cov_xy.shape == (2, 2)


def test_two_obstacles_split_into_components() -> None:
    depth = render_poles([(60.0, -15.0, 3.0), (90.0, 25.0, 3.0)])
    dets = detect_obstacles(depth)
    assert len(dets) == 2
    assert dets[0].range_m < dets[1].range_m
    assert dets[0].centroid_xy[1] < 0 < dets[1].centroid_xy[1]


def test_obstacle_behind_another_stays_separate() -> None:
    # A wide pole at 50 m partly hides a pole at 200 m: touching in the image, far in depth.
    depth = render_poles([(50.0, 0.0, 6.0), (200.0, 30.0, 15.0)])
    dets = detect_obstacles(depth)
    assert len(dets) == 2
    assert dets[1].range_m > 150.0


@pytest.mark.parametrize("roll_deg", [-45.0, -20.0, 0.0, 30.0, 60.0])
def test_roll_is_removed(roll_deg: float) -> None:
    # The image rotates with roll; the localised pole must not move.
    depth = render_poles([(70.0, 12.0, 3.0)], roll_rad=math.radians(roll_deg))
    dets = detect_obstacles(depth)
    assert len(dets) == 1
    assert math.isclose(dets[0].bearing_rad, math.atan2(12.0, 70.0), abs_tol=math.radians(2.5))


def test_rolled_pole_occupies_other_pixels() -> None:
    upright = render_poles([(70.0, 0.0, 2.0)])
    banked = render_poles([(70.0, 0.0, 2.0)], roll_rad=math.radians(60))
    assert not np.array_equal(np.isfinite(upright.ttc_s), np.isfinite(banked.ttc_s))


def test_nothing_seen_gives_empty_result() -> None:
    assert detect_obstacles(render_poles([])) == ()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"roll_rad": float("nan")}, "roll_rad"),
        ({"airspeed_mps": 0.0}, "airspeed"),
        ({"ttc_s": np.zeros((0, 0))}, "non-empty"),
        ({"ttc_s": np.full((3, 3), -1.0)}, "negative"),
        ({"focal_px": 0.0}, "focal"),
    ],
)
def test_bad_depth_maps_rejected(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {
        "ttc_s": np.full((3, 3), np.inf),
        "focal_px": 3.0,
        "roll_rad": 0.0,
        "pitch_rad": 0.0,
        "yaw_rad": 0.0,
        "airspeed_mps": 13.0,
    }
    args.update(kwargs)
    with pytest.raises(InvalidInputError, match=match):
        DepthMap(**args)  # type: ignore[arg-type]


def test_thin_points_matches_a_voxel_mean_by_rows() -> None:
    """The packed-key fast path and the far-away fallback give the per-voxel means that
    ``np.unique(axis=0)`` with ``np.add.at`` gives, bitwise."""
    import numpy as np

    from gcs_guidance.core.perception import thin_points

    rng = np.random.default_rng(2)
    for scale in (50.0, 5e6):
        pts = rng.uniform(-scale, scale, (400, 2))
        pts = np.concatenate([pts, pts[:100] + 0.01])
        keys = np.floor(pts).astype(np.int64)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        sums = np.zeros((counts.size, 2))
        np.add.at(sums, inverse.ravel(), pts)
        assert np.array_equal(thin_points(pts, 1.0), sums / counts[:, None])
