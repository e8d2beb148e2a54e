"""The synthetic camera: eq. (1) geometry, TTC, strap-down roll, noise, footprint
supersampling, and property tests."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from gcs_guidance.core.depth_map import DepthMap, focal_px_from_fov, pixel_angles
from gcs_guidance.core.uncertainty import SweetSpotModel
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.errors import CameraError, ScenarioError
from virtual_obstacles.scenario import (
    CameraConfig,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
)
from virtual_obstacles.solids import Box, Cylinder
from virtual_obstacles.world import World

FOV = math.radians(60.0)
# Footprint-supersampled (the default, s = 3) and single centre-ray (s = 1) clean cameras.
CLEAN_21 = CameraConfig((21, 21), (FOV, FOV), max_range_m=300.0, noise=False)
CENTRE_21 = CameraConfig((21, 21), (FOV, FOV), max_range_m=300.0, noise=False, supersample=1)


def test_wall_ahead_matches_eq1_by_hand() -> None:
    # A 40 m wide (east) box whose south face is the plane north = 90. Pixel (j, i) looks
    # along (1, tan eta, tan theta): it meets the plane at east = 90 tan eta and
    # down = -50 + 90 tan theta, at range 90 * |(1, tan eta, tan theta)|. (The single
    # centre ray per pixel: eq. (1) exactly; supersampling is tested below.)
    world = World([Box("W", (100.0, 0.0), (20.0, 40.0), 0.0, 100.0)])
    cam = VirtualCamera(CENTRE_21)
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


def _pole_image(roll_rad: float, config: CameraConfig = CLEAN_21) -> np.ndarray:
    # A thin pole 100 m ahead, taller than anything the camera sees.
    world = World([Cylinder("pole", (100.0, 0.0), 2.0, 500.0)])
    cam = VirtualCamera(config)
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
    hits = _pole_image(math.radians(45.0), CENTRE_21)
    rows, cols = np.nonzero(hits)
    assert len(rows) >= 15
    np.testing.assert_array_equal(rows, cols)
    # Supersampled, the pixels whose footprint the diagonal line grazes see it too: the
    # same diagonal, widened by at most one pixel to either side.
    wide = _pole_image(math.radians(45.0))
    assert np.all(wide[hits])
    rows, cols = np.nonzero(wide)
    assert np.all(np.abs(rows - cols) <= 1) and wide.sum() > hits.sum()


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
    top_row: Callable[[NDArray[np.bool_]], int] = lambda hits: int(  # noqa: E731
        np.flatnonzero(hits.any(axis=1))[0]
    )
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
    # One centre ray per pixel, so each pixel's range is along its ``ray_dirs_ned``.
    cam = VirtualCamera(CameraConfig((8, 6), (math.radians(90), 2 * math.atan(3 / 4)), 250.0,
                                     noise=False, supersample=1))  # fmt: skip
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


_poses = st.tuples(
    st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-130, -1)),
    st.tuples(st.floats(-1.6, 1.6), st.floats(-1.5, 1.5), st.floats(-4, 4)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(world=_worlds(), pose=_poses, s=st.integers(2, 5))
def test_supersampling_never_makes_a_pixel_farther_than_its_centre_ray(
    world: World,
    pose: tuple[tuple[float, float, float], tuple[float, float, float]],
    s: int,
) -> None:
    pos, attitude = pose
    config = CameraConfig.square((12, 9), math.radians(70), max_range_m=250.0, noise=False)
    centre = VirtualCamera(replace(config, supersample=1)).render_range_m(world, pos, *attitude)
    footprint = VirtualCamera(replace(config, supersample=s)).render_range_m(world, pos, *attitude)
    seen = np.isfinite(centre)
    assert np.all(np.isfinite(footprint[seen]))
    assert np.all(footprint[seen] <= centre[seen])
    assert np.all(footprint >= 0.0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(world=_worlds(), pose=_poses, s=st.integers(2, 4), max_range=st.floats(20.0, 400.0))
def test_pixel_range_is_the_nearest_hit_of_all_its_sub_rays(
    world: World,
    pose: tuple[tuple[float, float, float], tuple[float, float, float]],
    s: int,
    max_range: float,
) -> None:
    # Casting every sub-ray and taking the minimum gives exactly the rendered frame (the
    # camera skips pixels whose footprint cannot reach a solid: that must never matter),
    # and the nearest sub-ray hit is a point on a surface with nothing in front of it.
    pos, attitude = pose
    config = CameraConfig.square((10, 8), math.radians(80), max_range_m=max_range, noise=False)
    cam = VirtualCamera(replace(config, supersample=s))
    rendered = cam.render_range_m(world, pos, *attitude).reshape(-1)
    sub = cam.sub_ray_dirs_ned(*attitude).reshape(-1, 3)
    assert cam.rays_per_pixel == s * s + (s % 2 == 0)
    every = world.raycast(np.array(pos), sub, max_range).reshape(rendered.shape[0], -1)
    np.testing.assert_array_equal(rendered, every.min(axis=1))
    if world.contains(pos) is not None:
        return
    origin = np.array(pos)
    dirs = sub.reshape(rendered.shape[0], -1, 3)
    for p in np.flatnonzero(np.isfinite(rendered)):
        r, d = rendered[p], dirs[p, int(np.argmin(every[p]))]
        assert world.distance_m(origin + r * d) <= 1e-6
        before = np.linspace(0.0, r - 1e-3, 200) if r > 1e-3 else np.zeros(0)
        assert np.all(world.contains_index(origin + before[:, None] * d) < 0)


def test_supersample_1_is_the_centre_ray_camera() -> None:
    # s = 1 casts exactly the pixel-centre rays of ``ray_dirs_ned``: bit-identical frames.
    scene = load_scenario("paper-sim")
    cam = VirtualCamera(CameraConfig.square((20, 20), FOV, noise=False, supersample=1))
    assert cam.rays_per_pixel == 1
    poses = [
        ((0.0, 100.0, -40.0), 0.0, 0.0, scene.vehicle.heading_rad),
        ((250.0, 250.0, -40.0), math.radians(20.0), 0.05, scene.vehicle.heading_rad),
        ((400.0, 300.0, -60.0), -0.7, -0.3, 1.2),
        ((150.0, 180.0, -20.0), 1.5, 0.4, 0.3),
    ]
    for pos, roll, pitch, yaw in poses:
        dirs = cam.ray_dirs_ned(roll, pitch, yaw).reshape(-1, 3)
        plain = scene.world.raycast(np.array(pos), dirs, 300.0).reshape(cam.shape)
        np.testing.assert_array_equal(cam.render_range_m(scene.world, pos, roll, pitch, yaw), plain)
        np.testing.assert_array_equal(
            cam.sub_ray_dirs_ned(roll, pitch, yaw)[:, :, 0], cam.ray_dirs_ned(roll, pitch, yaw)
        )
    assert np.isfinite(plain).sum() > 5


def test_pole_between_centre_rays_is_seen_only_with_supersampling() -> None:
    # The paper's 20 x 20 map over 60 deg: f = 10 / tan(30 deg) px, and the pinhole rays of
    # columns i = 1..20 cross the plane north = D at east = D (i - 10.5) / f, 5.8 m apart
    # at 100 m (so a 6 m pole is always hit there: it goes between rays from ~104 m on).
    # A 3 m radius pole at D = 120 m, axis at east = D / f (u = 1: the boundary between
    # 0-based columns 10 and 11, whose centre rays have u = 0.5 and 1.5), spanning the view.
    f = 10.0 / math.tan(FOV / 2)
    d_m, r_m = 120.0, 3.0
    axis = np.array([d_m, d_m / f])
    world = World([Cylinder("pole", (axis[0], axis[1]), r_m, 400.0)])
    pos = (0.0, 0.0, -150.0)

    def horizontal_hit_m(u: float) -> float:
        """Distance along the horizontal unit direction of image column u to the circle."""
        h = np.array([1.0, u / f]) / math.hypot(1.0, u / f)
        along = float(h @ axis)
        miss2 = float(axis @ axis) - along * along  # squared distance of the axis from the line
        return along - math.sqrt(r_m * r_m - miss2) if miss2 < r_m * r_m else math.inf

    # The centre rays next to the pole pass 3.46 m from its axis: both miss.
    for u in (0.5, 1.5):
        h = np.array([1.0, u / f]) / math.hypot(1.0, u / f)
        assert float(np.linalg.norm(axis - (h @ axis) * h)) == pytest.approx(3.46, abs=0.01)
        assert horizontal_hit_m(u) == math.inf

    base = CameraConfig.square((20, 20), FOV, max_range_m=300.0, noise=False)
    centre = VirtualCamera(replace(base, supersample=1)).render_range_m(world, pos, 0.0, 0.0, 0.0)
    assert np.all(np.isinf(centre))

    # s = 3: sub-rays at u = i - 10.5 + (-1/3, 0, 1/3), v likewise. The pixel's range is the
    # nearest sub-ray hit: horizontal distance t(u) stretched by |(1, u/f, v/f)| / |(1, u/f)|.
    seen = VirtualCamera(replace(base, supersample=3)).render_range_m(world, pos, 0.0, 0.0, 0.0)
    offsets = (-1.0 / 3.0, 0.0, 1.0 / 3.0)
    expected = np.full((20, 20), np.inf)
    for row in range(20):
        for col in range(20):
            for du in offsets:
                for dv in offsets:
                    u, v = col - 9.5 + du, row - 9.5 + dv
                    t_h = horizontal_hit_m(u)
                    down = pos[2] + t_h * v / f / math.hypot(1.0, u / f)
                    if t_h < math.inf and -400.0 <= down <= 0.0:
                        rng = (
                            t_h
                            * math.sqrt(1.0 + (u * u + v * v) / (f * f))
                            / math.hypot(1.0, u / f)
                        )
                        expected[row, col] = min(expected[row, col], rng)
    assert set(np.flatnonzero(np.isfinite(expected).any(axis=0))) == {10, 11}
    np.testing.assert_array_equal(np.isfinite(seen), np.isfinite(expected))
    np.testing.assert_allclose(seen[np.isfinite(seen)], expected[np.isfinite(expected)], rtol=1e-9)
    # Seen at about the pole's distance, in every row of both columns (the pole spans them).
    assert np.isfinite(seen[:, 10:12]).all()
    assert seen[10, 10] == pytest.approx(d_m - r_m, abs=2.0)


def test_noise_draws_per_frame_are_fixed_whatever_the_scene_and_supersample() -> None:
    # Two standard-normal draws per pixel and frame: the generator ends in the same state
    # for any scene and any s, so a seed gives the same sequence of frames.
    states = set()
    for s in (1, 2, 3):
        cam = VirtualCamera(CameraConfig.square((20, 20), FOV, noise=True, supersample=s))
        for world in (World([]), TestNoise.WALL, load_scenario("paper-sim").world):
            rng = np.random.default_rng(7)
            for _ in range(3):
                cam.render(world, (0.0, 0.0, -100.0), 0.1, 0.0, 0.3, 13.0, rng=rng)
            states.add(str(rng.bit_generator.state))
    assert len(states) == 1


def test_supersample_in_config_and_toml() -> None:
    assert CameraConfig().supersample == 3
    # np.int64 on purpose: accepted at run time, but not an int to mypy.
    assert CameraConfig(supersample=np.int64(2)).supersample == 2  # type: ignore[arg-type]
    for bad in (0, 9, 2.0, True, "3"):
        with pytest.raises(ValueError, match="supersample"):
            CameraConfig(supersample=bad)  # type: ignore[arg-type]
    scene = load_scenario("paper-sim")
    assert scene.camera.supersample == 3  # not in the file: the default
    for s in (1, 5, 8):
        again = parse_scenario(
            scenario_to_toml(replace(scene, camera=replace(scene.camera, supersample=s))), "a.toml"
        )
        assert again.camera.supersample == s
        assert f"supersample = {s}\n" in scenario_to_toml(again)
    text = scenario_to_toml(scene)
    for value, reason in (("0", ">= 1"), ("9", "<= 8"), ('"x"', "must be an integer")):
        bad = text.replace("supersample = 3", f"supersample = {value}")
        with pytest.raises(ScenarioError, match="supersample") as err:
            parse_scenario(bad, "bad.toml")
        assert err.value.key == "camera.supersample" and reason in str(err.value)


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


def test_a_panned_camera_looks_off_the_nose_and_perception_puts_it_back() -> None:
    # A box 100 m out on a bearing of 35 deg right of the nose (north, heading 0): outside a
    # strap-down 60 deg view, in the centre pixel of a camera panned 35 deg. Perception, told
    # the pan by the frame, finds it on the body-frame bearing of 35 deg again.
    from gcs_guidance.core.perception import detect_obstacles

    bearing = math.radians(35.0)
    centre = (100.0 * math.cos(bearing), 100.0 * math.sin(bearing))
    world = World([Box("B", centre, (10.0, 10.0), bearing, 100.0)])
    cam = VirtualCamera(CLEAN_21)
    strap_down = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 13.0)
    panned = cam.render(world, (0.0, 0.0, -50.0), 0.0, 0.0, 0.0, 13.0, pan_rad=bearing)
    assert np.all(np.isinf(strap_down.ttc_s))
    assert panned.pan_rad == bearing
    assert panned.range_m[10, 10] == pytest.approx(95.0)  # the box's near face, 5 m short
    (det,) = detect_obstacles(panned)
    assert det.bearing_rad == pytest.approx(bearing, abs=math.radians(1.0))
    assert det.range_m == pytest.approx(95.0, abs=1.5)


@given(
    pan_deg=st.floats(-40.0, 40.0),
    off_deg=st.floats(-15.0, 15.0),
    roll_deg=st.floats(-30.0, 30.0),
)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_a_pole_perceived_through_a_panned_camera_stays_where_it_is(
    pan_deg: float, off_deg: float, roll_deg: float
) -> None:
    # The pole lies within 15 deg of the camera's axis whatever the pan and the bank: its
    # body-frame position from the panned frame is the truth, to the pixel's spread.
    from gcs_guidance.core.perception import detect_obstacles

    b = math.radians(pan_deg + off_deg)
    centre = (90.0 * math.cos(b), 90.0 * math.sin(b))
    world = World([Cylinder("P", centre, 4.0, 150.0)])
    dm = VirtualCamera(CLEAN_21).render(
        world, (0.0, 0.0, -50.0), math.radians(roll_deg), 0.0, 0.0, 13.0,
        pan_rad=math.radians(pan_deg),
    )  # fmt: skip
    (det,) = detect_obstacles(dm)
    assert det.bearing_rad == pytest.approx(b, abs=math.radians(2.0))
    assert 84.0 < det.range_m < 90.5
