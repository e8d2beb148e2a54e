"""The synthetic camera: eq. (1) geometry, TTC, strap-down roll, noise, and a property test."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs_guidance.core.depth_map import DepthMap, focal_px_from_fov, pixel_angles
from gcs_guidance.core.uncertainty import SweetSpotModel
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.errors import CameraError
from virtual_obstacles.scenario import CameraConfig, load_scenario
from virtual_obstacles.solids import Box, Cylinder
from virtual_obstacles.world import World

FOV = math.radians(60.0)
CLEAN_21 = CameraConfig((21, 21), (FOV, FOV), max_range_m=300.0, noise=False)


def test_wall_ahead_matches_eq1_by_hand() -> None:
    # A 40 m wide (east) box whose south face is the plane north = 90. Pixel (j, i) looks
    # along (1, tan eta, tan theta): it meets the plane at east = 90 tan eta and
    # down = -50 + 90 tan theta, at range 90 * |(1, tan eta, tan theta)|.
    world = World([Box("W", (100.0, 0.0), (20.0, 40.0), 0.0, 100.0)])
    cam = VirtualCamera(CLEAN_21)
    dm = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, airspeed_mps=13.0)
    f = focal_px_from_fov(21, FOV)
    eta, theta = pixel_angles(21, 21, f)
    east = 90.0 * np.tan(eta)
    down = -50.0 + 90.0 * np.tan(theta)
    expect_hit = (np.abs(east) <= 20.0) & (down >= -100.0) & (down <= 0.0)
    expect_range = 90.0 * np.sqrt(1.0 + np.tan(eta) ** 2 + np.tan(theta) ** 2)
    assert isinstance(dm, DepthMap)
    assert dm.ttc_s.shape == (21, 21)
    np.testing.assert_array_equal(np.isfinite(dm.ttc_s), expect_hit)
    np.testing.assert_allclose(dm.range_m[expect_hit], expect_range[expect_hit])
    np.testing.assert_allclose(dm.ttc_s[expect_hit], expect_range[expect_hit] / 13.0)
    assert dm.ttc_s[10, 10] == pytest.approx(90.0 / 13.0)
    assert dm.focal_px == pytest.approx(f)
    assert 0 < expect_hit.sum() < expect_hit.size  # both hits and misses are checked


def test_frame_metadata() -> None:
    cam = VirtualCamera(CLEAN_21)
    dm = cam.render(World([]), (0.0, 0.0, -50.0), 0.1, -0.05, 2.0, 15.0, time_s=12.5)
    assert (dm.roll_rad, dm.pitch_rad, dm.yaw_rad) == (0.1, -0.05, 2.0)
    assert (dm.airspeed_mps, dm.time_s) == (15.0, 12.5)
    assert np.all(np.isinf(dm.ttc_s))


def test_yaw_points_the_camera() -> None:
    world = World([Box("E", (0.0, 100.0), (20.0, 20.0), 0.0, 100.0)])
    cam = VirtualCamera(CLEAN_21)
    east = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, math.pi / 2, 13.0)
    north = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 13.0)
    assert east.range_m[10, 10] == pytest.approx(90.0)
    assert np.all(np.isinf(north.ttc_s))


def test_obstacle_behind_or_out_of_range_is_invisible() -> None:
    cam = VirtualCamera(CLEAN_21)
    behind = World([Box("B", (-100.0, 0.0), (20.0, 20.0), 0.0, 100.0)])
    far = World([Box("F", (400.0, 0.0), (20.0, 20.0), 0.0, 100.0)])
    for world in (behind, far):
        dm = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 13.0)
        assert np.all(np.isinf(dm.ttc_s))


def _pole_image(roll_rad: float) -> np.ndarray:
    # A thin pole 100 m ahead, taller than anything the camera sees.
    world = World([Cylinder("pole", (100.0, 0.0), 2.0, 500.0)])
    cam = VirtualCamera(CLEAN_21)
    return np.isfinite(cam.render(world, (0.0, 0.0, -200.0), roll_rad, 0.0, 0.0, 13.0).ttc_s)


def test_unrolled_pole_is_a_vertical_line() -> None:
    hits = _pole_image(0.0)
    cols = np.flatnonzero(hits.any(axis=0))
    assert list(cols) == [10]
    assert hits[:, 10].all()


@pytest.mark.parametrize("roll_deg", [90.0, -90.0])
def test_pole_at_90_deg_roll_is_a_horizontal_line(roll_deg: float) -> None:
    hits = _pole_image(math.radians(roll_deg))
    rows = np.flatnonzero(hits.any(axis=1))
    assert list(rows) == [10]
    assert hits[10, :].all()


def test_pole_at_45_deg_roll_is_a_diagonal() -> None:
    # Rolling right (right wing down) rotates the scene counter-clockwise in the image by the
    # roll angle (the paper: "by the negative of the roll angle"): the pole's top leans left,
    # so it lies on the main diagonal, top-left to bottom-right.
    hits = _pole_image(math.radians(45.0))
    rows, cols = np.nonzero(hits)
    assert len(rows) >= 15
    np.testing.assert_array_equal(rows, cols)


def test_roll_90_rotates_the_whole_image() -> None:
    # A strap-down camera rolled by +90 deg sees the unrolled image turned 90 deg
    # counter-clockwise (np.rot90), pixel for pixel, for any scene.
    scene = load_scenario("paper-sim")
    cam = VirtualCamera(CameraConfig((20, 20), (FOV, FOV), 300.0, noise=False))
    pos, yaw = (60.0, 130.0, -40.0), scene.vehicle.heading_rad
    flat = cam.render(scene.world, pos, 0.0, 0.0, yaw, 13.0).range_m
    rolled = cam.render(scene.world, pos, math.pi / 2, 0.0, yaw, 13.0).range_m
    expected = np.rot90(flat)
    np.testing.assert_array_equal(np.isfinite(rolled), np.isfinite(expected))
    np.testing.assert_allclose(rolled[np.isfinite(rolled)], expected[np.isfinite(expected)])
    assert np.isfinite(flat).sum() > 5


def test_pitch_up_moves_obstacles_down_the_image() -> None:
    world = World([Box("W", (100.0, 0.0), (20.0, 200.0), 0.0, 60.0)])  # top 10 m above camera
    cam = VirtualCamera(CLEAN_21)
    level = np.isfinite(cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 13.0).ttc_s)
    up = np.isfinite(cam.render(world, (0.0, 0.0, -50.0), 0.0, math.radians(10), 0.0, 13.0).ttc_s)
    top_row = lambda hits: int(np.flatnonzero(hits.any(axis=1))[0])  # noqa: E731
    assert top_row(up) > top_row(level)


def test_bad_requests_raise() -> None:
    cam = VirtualCamera(CLEAN_21)
    with pytest.raises(CameraError, match="airspeed"):
        cam.render(World([]), (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(CameraError, match="pos_ned"):
        cam.render(World([]), (0.0, math.nan, -50.0), 0.0, 0.0, 0.0, 13.0)
    with pytest.raises(CameraError, match="roll"):
        cam.render(World([]), (0.0, 0.0, -50.0), math.inf, 0.0, 0.0, 13.0)


class TestNoise:
    WALL = World([Box("W", (110.0, 0.0), (20.0, 400.0), 0.0, 200.0)])  # face at north 100

    def _cam(self, seed: int = 0) -> VirtualCamera:
        return VirtualCamera(CameraConfig((21, 21), (FOV, FOV), 300.0, noise=True, seed=seed))

    def _ranges(self, cam: VirtualCamera, **kw: object) -> np.ndarray:
        return cam.render(self.WALL, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0, **kw).range_m  # type: ignore[arg-type]

    def test_same_seed_same_frames(self) -> None:
        a, b = self._cam(5), self._cam(5)
        for _ in range(3):
            np.testing.assert_array_equal(self._ranges(a), self._ranges(b))
        assert not np.array_equal(self._ranges(self._cam(5)), self._ranges(self._cam(6)))

    def test_reseed_and_explicit_rng(self) -> None:
        cam = self._cam(1)
        first = self._ranges(cam)
        cam.reseed()
        np.testing.assert_array_equal(self._ranges(cam), first)
        r1 = self._ranges(cam, rng=np.random.default_rng(9))
        r2 = self._ranges(self._cam(2), rng=np.random.default_rng(9))
        np.testing.assert_array_equal(r1, r2)

    def test_range_noise_follows_the_sweet_spot_model(self) -> None:
        clean = VirtualCamera(CameraConfig((21, 21), (FOV, FOV), 300.0, noise=False))
        truth = clean.render(self.WALL, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0).range_m
        cam = self._cam(3)
        sigma = np.sqrt(SweetSpotModel().range_var_m2(truth))
        z = np.stack([(self._ranges(cam) - truth) / sigma for _ in range(40)])
        # A wall filling the view: the bearing shift barely changes the range, so the
        # normalised error is ~N(0, 1) over 40 x 441 samples.
        assert abs(float(np.mean(z))) < 0.05
        assert float(np.std(z)) == pytest.approx(1.0, abs=0.1)

    def test_bearing_noise_moves_edges(self) -> None:
        # A post's edge pixels come and go from frame to frame; the clean image never changes.
        world = World([Box("P", (60.0, 0.0), (2.0, 3.0), 0.0, 200.0)])
        cam = self._cam(4)
        masks = {
            np.isfinite(cam.render(world, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0).ttc_s).tobytes()
            for _ in range(30)
        }
        assert len(masks) > 1


def test_bearing_noise_does_not_fatten_obstacles() -> None:
    # Edges must grow as often as they shrink: over many frames the mean number of pixels
    # that see a 30 m wide post at 100 m matches the clean count (160 columns: the bearing
    # spread is ~2 pixels, so edges really move).
    world = World([Box("P", (105.0, 0.0), (10.0, 30.0), 0.0, 300.0)])
    pose = ((0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0)
    clean_cam = VirtualCamera(CameraConfig.square((160, 4), FOV, noise=False))
    clean = np.isfinite(clean_cam.render(world, *pose).ttc_s).sum()
    cam = VirtualCamera(CameraConfig.square((160, 4), FOV, noise=True, seed=1))
    counts = [np.isfinite(cam.render(world, *pose).ttc_s).sum() for _ in range(300)]
    assert float(np.mean(counts)) == pytest.approx(clean, rel=0.03)
    assert float(np.std(counts)) > 0.5


# -- property: no-noise ranges are consistent with the true geometry -----------------------

_box = st.builds(
    lambda i, n, e, sn, se, yaw, h: Box(f"b{i}", (n, e), (sn, se), yaw, h),
    st.integers(0, 10**6),
    st.floats(-150, 150), st.floats(-150, 150),
    st.floats(1, 40), st.floats(1, 40),
    st.floats(-math.pi, math.pi), st.floats(5, 120),
)  # fmt: skip
_cyl = st.builds(
    lambda i, n, e, r, h: Cylinder(f"c{i}", (n, e), r, h),
    st.integers(0, 10**6), st.floats(-150, 150), st.floats(-150, 150),
    st.floats(0.5, 25), st.floats(5, 120),
)  # fmt: skip


@st.composite
def _worlds(draw: st.DrawFn) -> World:
    solids = draw(st.lists(st.one_of(_box, _cyl), min_size=1, max_size=6))
    unique = {o.id: o for o in solids}
    return World(unique.values())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    world=_worlds(),
    pos=st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-130, -1)),
    roll=st.floats(-1.2, 1.2),
    pitch=st.floats(-0.6, 0.6),
    yaw=st.floats(-math.pi, math.pi),
)
def test_rendered_range_is_never_shorter_than_the_truth(
    world: World,
    pos: tuple[float, float, float],
    roll: float,
    pitch: float,
    yaw: float,
) -> None:
    if world.contains(pos) is not None:
        return
    cam = VirtualCamera(CameraConfig((8, 6), (math.radians(90), 2 * math.atan(3 / 4)), 250.0,
                                     noise=False))  # fmt: skip
    range_m = cam.render(world, pos, roll, pitch, yaw, 13.0).range_m.reshape(-1)
    dirs = cam.ray_dirs_ned(roll, pitch, yaw).reshape(-1, 3)
    origin = np.array(pos)
    nearest = world.distance_m(origin)
    samples = np.linspace(0.0, 250.0, 2001)
    for r, d in zip(range_m, dirs, strict=True):
        if math.isfinite(r):
            # Never closer than the nearest surface, and the hit point is on a surface...
            assert r >= nearest - 1e-6
            assert world.distance_m(origin + r * d) <= 1e-6
            # ...with nothing in front of it along the ray.
            before = samples[samples < r - 1e-3]
        else:
            before = samples
        inside = world.contains_index(origin + before[:, None] * d)
        assert np.all(inside < 0)


def test_explicit_rng_leaves_the_cameras_own_generator_alone() -> None:
    world = TestNoise.WALL
    a = VirtualCamera(CameraConfig((21, 21), (FOV, FOV), 300.0, noise=True, seed=8))
    b = VirtualCamera(CameraConfig((21, 21), (FOV, FOV), 300.0, noise=True, seed=8))
    a.render(world, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(
        a.render(world, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0).ttc_s,
        b.render(world, (0.0, 0.0, -100.0), 0.0, 0.0, 0.0, 13.0).ttc_s,
    )


def test_config_validation_and_defaults() -> None:
    cam = VirtualCamera()
    assert cam.config == CameraConfig() and cam.shape == (20, 20)
    with pytest.raises(ValueError, match="pixels"):
        CameraConfig((0, 20))
    with pytest.raises(ValueError, match="fov"):
        CameraConfig((20, 20), (math.pi, 1.0))
    with pytest.raises(ValueError, match="max_range_m"):
        CameraConfig(max_range_m=-1.0)
    square = CameraConfig.square((160, 120), FOV)
    assert square.implied_vfov_rad == pytest.approx(square.fov_rad[1])
    assert square.focal_px == pytest.approx(80.0 / math.tan(FOV / 2))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    world=_worlds(),
    pos=st.tuples(st.floats(-300, 300), st.floats(-300, 300), st.floats(-150, 0)),
    attitude=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-4, 4)),
    max_range=st.floats(1.0, 600.0),
)
def test_shared_origin_filter_never_changes_the_answer(
    world: World,
    pos: tuple[float, float, float],
    attitude: tuple[float, float, float],
    max_range: float,
) -> None:
    # The camera path (one origin: float32 candidate filter, then exact tests on pairs) must
    # give exactly what testing every ray against every solid gives.
    config = CameraConfig.square((24, 18), math.radians(70), max_range_m=max_range, noise=False)
    cam = VirtualCamera(config)
    dirs = cam.ray_dirs_ned(*attitude).reshape(-1, 3)
    origin = np.array(pos)
    shared, idx_shared = world.raycast_hits(origin, dirs, max_range)
    each, _ = world.raycast_hits(np.tile(origin, (dirs.shape[0], 1)), dirs, max_range)
    np.testing.assert_array_equal(np.isfinite(shared), np.isfinite(each))
    np.testing.assert_allclose(shared[np.isfinite(shared)], each[np.isfinite(each)], rtol=1e-12)
    # (Which solid is reported can differ only where two solids are entered at the same t.)
    assert np.all((idx_shared >= 0) == np.isfinite(shared))
