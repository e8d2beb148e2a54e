"""The ``pytest11`` entry point ``gcs_guidance``: pytest loads it in every run wherever
gcs-guidance is installed, so it imports nothing of the package and adds only the ini key
``gcs_guidance_fixtures``; with it true (or with ``-p gcs_guidance.testing``) the fixtures
of :mod:`gcs_guidance.testing` are loaded."""

from __future__ import annotations

import pytest

PLUGIN = "gcs_guidance.testing"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addini(
        "gcs_guidance_fixtures",
        type="bool",
        default=False,
        help=f"load the gcs-guidance SITL/service fixtures ({PLUGIN}; as -p {PLUGIN})",
    )


def pytest_configure(config: pytest.Config) -> None:
    if config.getini("gcs_guidance_fixtures"):
        config.pluginmanager.import_plugin(PLUGIN)
