import itertools
import math

import numpy as np
import pytest

from gcs_guidance.core.geometry import ned_to_unrolled_xy
from gcs_guidance.core.perception import Detection, detect_obstacles
from gcs_guidance.core.tracking import (
    FieldOfView,
    MemoryConfig,
    ObstacleMemory,
    Pose2D,
    update_memory,
)

from .conftest import render_poles

FOV = FieldOfView(math.radians(30), 300.0)


def seen_from(
    pole_ned: tuple[float, float], pose: Pose2D, radius: float = 8.0
) -> tuple[Detection, ...]:
    """Detections of a pole at NED (n, e) from ``pose`` (the renderer works in body axes)."""
    xy = ned_to_unrolled_xy(np.array(pole_ned) - [pose.north_m, pose.east_m], pose.yaw_rad)
    return detect_obstacles(render_poles([(float(xy[0]), float(xy[1]), radius)]))


def test_memory_follows_a_static_obstacle_through_eq5() -> None:
    pole = (200.0, 30.0)
    pose1 = Pose2D(0.0, 0.0, 0.0, 0.0)
    mem = update_memory(ObstacleMemory(), pose1, seen_from(pole, pose1), fov=FOV)
    assert len(mem.obstacles) == 1
    # Fly 80 m north-east-ish and turn 40 deg left, without looking: propagation only.
    pose2 = Pose2D(60.0, -20.0, math.radians(-40), 5.0)
    mem2 = update_memory(mem, pose2, (), fov=None)
    (ob,) = mem2.obstacles
    # Independent of eq. (5): body -> NED at pose 1, minus the motion, NED -> body at pose 2.
    centroid_ned = body_xy_to_ned(mem.obstacles[0].centroid_xy, pose1)
    expected = ned_to_unrolled_xy(centroid_ned - [60.0, -20.0], pose2.yaw_rad)
    assert np.allclose(ob.centroid_xy, expected, atol=1e-6)
    # The pole's face is still where the pole is: within its radius of the true centre.
    true_xy = ned_to_unrolled_xy(np.array(pole) - [60.0, -20.0], pose2.yaw_rad)
    assert np.min(np.hypot(*(ob.points_xy - true_xy).T)) < 8.5


def body_xy_to_ned(xy: np.ndarray, pose: Pose2D) -> np.ndarray:
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    return np.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]]) + [pose.north_m, pose.east_m]


def test_same_obstacle_is_associated_and_uncertainty_shrinks() -> None:
    pole = (250.0, 10.0)
    mem = ObstacleMemory()
    sizes = []
    for k, north in enumerate((0.0, 40.0, 80.0, 120.0, 160.0)):
        pose = Pose2D(north, 0.0, 0.0, float(k))
        mem = update_memory(mem, pose, seen_from(pole, pose), fov=FOV)
        assert len(mem.obstacles) == 1
        sizes.append(float(np.linalg.det(mem.obstacles[0].cov_xy)))
    assert all(b < a for a, b in itertools.pairwise(sizes))
    assert mem.obstacles[0].hits == 5


def test_two_obstacles_stay_two() -> None:
    poles = [(120.0, -30.0), (150.0, 40.0)]
    pose1 = Pose2D(0.0, 0.0, 0.0, 0.0)
    pose2 = Pose2D(10.0, 0.0, 0.0, 1.0)

    def look(pose: Pose2D) -> tuple[Detection, ...]:
        xy = [ned_to_unrolled_xy(np.array(p) - [pose.north_m, pose.east_m], 0.0) for p in poles]
        return detect_obstacles(render_poles([(float(x), float(y), 6.0) for x, y in xy]))

    mem = update_memory(ObstacleMemory(), pose1, look(pose1), fov=FOV)
    assert len(mem.obstacles) == 2
    mem = update_memory(mem, pose2, look(pose2), fov=FOV)
    # Re-seen 10 m closer, each matches its remembered self: no new entries.
    assert len(mem.obstacles) == 2
    assert all(ob.hits == 2 for ob in mem.obstacles)


def test_a_second_obstacle_in_the_same_gate_keeps_both_in_memory() -> None:
    # Frame 1 sees a pole 100 m ahead. Frame 2 also sees a thinner pole 3 m beyond it and
    # 14 m to the side: two detections, both in the remembered pole's gate, so both fuse
    # into it. Each one's points must stay; the second fusion
    # once replaced the first's points in view, and the pole fused first vanished.
    near, beside = (100.0, 0.0, 4.0), (103.0, 14.0, 3.0)
    pose1 = Pose2D(0.0, 0.0, 0.0, 0.0)
    pose2 = Pose2D(0.0, 0.0, 0.0, 0.1)
    mem = update_memory(ObstacleMemory(), pose1, detect_obstacles(render_poles([near])), fov=FOV)
    assert len(mem.obstacles) == 1
    dets = detect_obstacles(render_poles([near, beside]))
    assert len(dets) == 2
    mem = update_memory(mem, pose2, dets, fov=FOV)
    held = np.concatenate([ob.points_xy for ob in mem.obstacles])
    for det in dets:
        gaps = np.hypot(*(det.points_xy[:, None, :] - held[None, :, :]).T).min(axis=0)
        # Thinned to a 1 m voxel grid: every detected point has a kept one within a voxel.
        assert float(np.max(gaps)) <= MemoryConfig().voxel_m * math.sqrt(2.0)


def test_obstacle_out_of_view_is_remembered_then_forgotten_behind() -> None:
    pole = (100.0, 0.0)
    pose = Pose2D(0.0, 0.0, 0.0, 0.0)
    mem = update_memory(ObstacleMemory(), pose, seen_from(pole, pose), fov=FOV)
    # Turn 90 deg right: the pole leaves the field of view but stays in memory.
    pose = Pose2D(20.0, 0.0, math.radians(90), 2.0)
    mem = update_memory(mem, pose, (), fov=FOV)
    assert len(mem.obstacles) == 1
    assert mem.obstacles[0].centroid_xy[1] < -50  # now on the left wing side
    # Fly on past it: 100 m behind it is still held (a MAV turning round in clutter flies
    # back towards what it passed), and once all of it is more than ``forget_behind_m``
    # (150 m) behind, it is dropped.
    pose = Pose2D(200.0, 60.0, 0.0, 20.0)
    mem = update_memory(mem, pose, (), fov=FOV)
    assert len(mem.obstacles) == 1
    pose = Pose2D(100.0 + MemoryConfig().forget_behind_m + 15.0, 60.0, 0.0, 30.0)
    mem = update_memory(mem, pose, (), fov=FOV)
    assert mem.obstacles == ()


def test_obstacle_missing_in_plain_view_is_dropped() -> None:
    pole = (120.0, 0.0)
    pose = Pose2D(0.0, 0.0, 0.0, 0.0)
    cfg = MemoryConfig(max_misses=3)
    mem = update_memory(ObstacleMemory(), pose, seen_from(pole, pose), cfg, FOV)
    for k in range(1, 3):
        mem = update_memory(mem, Pose2D(float(k), 0.0, 0.0, 0.1 * k), (), cfg, FOV)
        assert len(mem.obstacles) == 1
    mem = update_memory(mem, Pose2D(3.0, 0.0, 0.0, 0.3), (), cfg, FOV)
    assert mem.obstacles == ()


def test_a_panned_view_counts_misses_where_it_looks_not_along_the_nose() -> None:
    # The miss rule counts a miss only for what lies within 0.7 of the half-width of the
    # view's axis. A pole 100 m ahead and one 25 deg right, each seen once. Then the camera,
    # panned 25 deg right, sees nothing for five frames: the pole on its axis is missed and
    # dropped; the one ahead, 25 deg off the axis, is not counted and stays. Strap-down, the
    # other way round.
    cfg = MemoryConfig(max_misses=3)
    pose = Pose2D(0.0, 0.0, 0.0, 0.0)
    b = math.radians(25.0)
    aimed = FOV.aimed(b)
    assert aimed.centre_rad == b and FOV.aimed(0.0) is FOV
    right_ned = (100.0 * math.cos(b), 100.0 * math.sin(b))
    for fov, kept_ahead in ((aimed, True), (FOV, False)):
        ahead = update_memory(ObstacleMemory(), pose, seen_from((100.0, 0.0), pose), cfg, FOV)
        right = update_memory(ObstacleMemory(), pose, seen_from(right_ned, pose), cfg, FOV)
        assert len(ahead.obstacles) == len(right.obstacles) == 1
        for k in range(1, 6):
            later = Pose2D(0.01 * k, 0.0, 0.0, 0.1 * k)
            ahead = update_memory(ahead, later, (), cfg, fov)
            right = update_memory(right, later, (), cfg, fov)
        assert (len(ahead.obstacles) == 1) is kept_ahead
        assert (len(right.obstacles) == 1) is not kept_ahead
    assert FOV.off_centre_rad(0.3) == 0.3
    assert float(aimed.off_centre_rad(-math.pi + 0.1)) == pytest.approx(math.pi + 0.1 - b)
