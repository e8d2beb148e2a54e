"""Camera benchmark: render times for the paper's 20 x 20 map and a 160 x 120 image.

Prints figures; asserts nothing (timings depend on the machine). Run ``gcs-obstacles bench``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from functools import partial

import numpy as np

from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.scenario import CameraConfig, load_scenario


def _time_ms(call: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(median, p99) wall time of ``call()`` in ms over ``repeat`` calls."""
    for _ in range(min(50, repeat)):  # warm caches and allocators
        call()
    samples = np.empty(repeat)
    for k in range(repeat):
        t0 = time.perf_counter()
        call()
        samples[k] = time.perf_counter() - t0
    return float(np.median(samples) * 1e3), float(np.percentile(samples, 99) * 1e3)


def run_camera_bench(repeat: int = 2000) -> Iterator[str]:
    """Yield one line per case: median and p99 render time in ms."""
    scenario = load_scenario("paper-sim")
    world = scenario.world
    heading = scenario.vehicle.heading_rad
    hfov = math.radians(60.0)
    poses = {
        "start S": ((0.0, 100.0, -40.0), 0.0, 0.0),
        "mid-course, 20 deg roll": ((250.0, 250.0, -40.0), math.radians(20.0), 0.05),
    }
    cases = [
        ("20x20, 16 paper boxes, range 300 m", CameraConfig.square((20, 20), hfov, noise=False)),
        ("20x20, 16 paper boxes, range 300 m, noise",
         CameraConfig.square((20, 20), hfov, noise=True)),
        ("20x20, 16 paper boxes, range 2000 m (all in range)",
         CameraConfig.square((20, 20), hfov, max_range_m=2000.0, noise=False)),
        ("160x120, 16 paper boxes, range 300 m",
         CameraConfig.square((160, 120), hfov, noise=False)),
        ("160x120, 16 paper boxes, range 300 m, noise",
         CameraConfig.square((160, 120), hfov, noise=True)),
    ]  # fmt: skip
    yield f"camera render time, {repeat} renders per case (numpy {np.__version__})"
    for label, config in cases:
        cam = VirtualCamera(config)
        n = repeat if config.pixels[0] <= 20 else max(1, repeat // 10)
        for pose_name, (pos, roll, pitch) in poses.items():
            render = partial(cam.render, world, pos, roll, pitch, heading, 13.0)
            median, p99 = _time_ms(render, n)
            yield f"  {label:<52} {pose_name:<24} median {median:7.3f} ms  p99 {p99:7.3f} ms"
