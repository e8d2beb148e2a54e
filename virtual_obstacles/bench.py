"""Camera benchmark: render times for the paper's 20 x 20 map and a 160 x 120 image, each
with one centre ray per pixel (s=1) and the default 3 x 3 footprint supersampling (s=3).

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
    base = [  # label, pixels, noise, max_range_m
        ("20x20, 16 paper boxes, range 300 m", (20, 20), False, 300.0),
        ("20x20, 16 paper boxes, range 300 m, noise", (20, 20), True, 300.0),
        ("20x20, 16 paper boxes, range 2000 m (all in range)", (20, 20), False, 2000.0),
        ("160x120, 16 paper boxes, range 300 m", (160, 120), False, 300.0),
        ("160x120, 16 paper boxes, range 300 m, noise", (160, 120), True, 300.0),
    ]
    # s = 1: one centre ray per pixel (the paper); s = 3: the default footprint supersampling.
    cases = [
        (f"{label}, s={s}",
         CameraConfig.square(pixels, hfov, max_range_m=rng, noise=noise, supersample=s))
        for label, pixels, noise, rng in base
        for s in (1, 3)
    ]  # fmt: skip
    yield f"camera render time, {repeat} renders per case (numpy {np.__version__})"
    for label, config in cases:
        cam = VirtualCamera(config)
        big = config.pixels[0] > 20
        n = repeat if not big else max(1, repeat // (10 * config.supersample**2))
        for pose_name, (pos, roll, pitch) in poses.items():
            render = partial(cam.render, world, pos, roll, pitch, heading, 13.0)
            median, p99 = _time_ms(render, n)
            yield f"  {label:<58} {pose_name:<24} median {median:7.3f} ms  p99 {p99:7.3f} ms"
