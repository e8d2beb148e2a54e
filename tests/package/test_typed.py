"""Each package says it is typed (PEP 561), and the build ships the marker."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import pytest

PACKAGES = ("gcs_guidance", "sitl", "virtual_obstacles", "mavsign", "mavcommon")


@pytest.mark.parametrize("package", PACKAGES)
def test_py_typed(package: str) -> None:
    assert resources.files(package).joinpath("py.typed").is_file()
    pyproject = Path(__file__).parents[2] / "pyproject.toml"
    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    assert "py.typed" in data["tool"]["setuptools"]["package-data"][package]
