"""One version, shown by all three commands and carried by the image; the licence file."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from importlib.metadata import requires, version
from pathlib import Path

import pytest

import gcs_guidance
from gcs_guidance._version import __version__
from tests.docker.files import DOCKERFILE, compose, dockerfile_instructions, executable

REPO = Path(__file__).resolve().parents[2]


def _project() -> dict[str, object]:
    project: dict[str, object] = tomllib.loads(
        (REPO / "pyproject.toml").read_text(encoding="utf-8")
    )["project"]
    return project


def test_the_version_is_written_once() -> None:
    project = _project()
    assert "version" not in project, "pyproject.toml: the version comes from _version.py"
    assert project["dynamic"] == ["version"]
    assert gcs_guidance.__version__ == __version__
    assert re.fullmatch(r"\d+\.\d+\.\d+(\.dev\d+|rc\d+)?", __version__)
    assert version("gcs-guidance") == __version__, "installed metadata is stale: pip install -e ."


@pytest.mark.parametrize("command", ["gcs-guidance", "gcs-sitl", "gcs-obstacles"])
def test_every_command_prints_the_version(command: str) -> None:
    proc = subprocess.run(
        [executable(command), "--version"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"{command} {__version__}"


def test_python_dash_m_shows_the_same_version() -> None:
    for module, prog in (("gcs_guidance", "gcs-guidance"), ("sitl", "gcs-sitl")):
        proc = subprocess.run(
            [sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.strip() == f"{prog} {__version__}"


def test_image_label_and_compose_tag_carry_the_version() -> None:
    labels = " ".join(
        i.args
        for i in dockerfile_instructions(DOCKERFILE.read_text(encoding="utf-8"))
        if i.keyword == "LABEL"
    )
    assert f'org.opencontainers.image.version="{__version__}"' in labels
    for name in ("sitl", "guidance"):
        image = compose()["services"][name]["image"]
        assert image == f"gcs-guidance:{__version__}", name


def test_mit_licence_file() -> None:
    text = (REPO / "LICENSE").read_text(encoding="utf-8")
    assert text.startswith("MIT License")
    assert "Permission is hereby granted, free of charge" in text
    assert _project()["license"] == "MIT"


def test_matplotlib_is_only_an_extra() -> None:
    reqs = requires("gcs-guidance") or []
    mpl = [r for r in reqs if r.lower().startswith("matplotlib")]
    assert mpl, reqs
    assert all('extra == "plot"' in r for r in mpl), mpl
    extras = _project()["optional-dependencies"]
    assert isinstance(extras, dict)
    assert "gcs-guidance[plot]" in extras["test"]
