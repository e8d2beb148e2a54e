"""docs/config.toml, the documented sample --config file: every key, each at its default."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.shell.config import _CHOICES, _SCHEMA, FileConfig, load_config

SAMPLE = Path(__file__).resolve().parents[2] / "docs" / "config.toml"


def test_sample_has_every_key_of_the_loader() -> None:
    doc = tomllib.loads(SAMPLE.read_text(encoding="utf-8"))
    keys = {s: set(k) | set(_CHOICES.get(s, {})) for s, k in _SCHEMA.items()}
    assert {s: set(body) for s, body in doc.items()} == keys


def test_sample_values_are_the_defaults() -> None:
    loaded = load_config(SAMPLE, EngineConfig())
    default = FileConfig(EngineConfig())
    assert loaded.engine.planner == default.engine.planner
    assert loaded.engine.acceptance_radius_m == default.engine.acceptance_radius_m
    assert loaded.engine.clear_frames_to_rejoin == default.engine.clear_frames_to_rejoin
    assert loaded.engine.follower.roll_limit_rad == pytest.approx(
        default.engine.follower.roll_limit_rad
    )
    assert (loaded.sysid, loaded.link_timeout_s, loaded.roll_rate_hz) == (
        default.sysid,
        default.link_timeout_s,
        default.roll_rate_hz,
    )


def test_every_key_is_explained() -> None:
    lines = SAMPLE.read_text(encoding="utf-8").splitlines()
    for n, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert lines[n - 1].lstrip().startswith("#"), f"config.toml:{n + 1}: {line}"
