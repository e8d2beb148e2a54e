"""CI-sized soak (``scripts/soak.py``): a 6-minute lockstep mission looping round a forest
field leaks no asyncio task, socket or file descriptor, and the obstacle memory keeps to the
forgetting rule and stays bounded. The two-hour run with the memory figures is the script."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _soak_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gcs_soak", ROOT / "scripts" / "soak.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


@pytest.mark.timeout(1200)
async def test_six_minute_loop_leaks_nothing_and_forgets_obstacles() -> None:
    soak = _soak_module()
    out = await soak.soak(minutes=6.0, seed=0, sample_s=20.0)
    assert out["laps"] >= 2
    assert out["sim_time_s"] >= 6 * 60.0
    assert out["frames"] > 1000
    assert out["leaked_tasks"] == []
    assert out["fds"]["leaked"] == []
    assert out["fds"]["after"] <= out["fds"]["before"]
    obstacles = out["obstacles"]
    assert obstacles["forgetting_rule_violations"] == []
    # The field has 49 obstacles; the memory holds only those near the MAV.
    assert 0 < obstacles["max_tracked"] <= 49
    assert len(out["rss_samples"]) >= 10
