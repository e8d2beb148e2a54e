"""The documents a user meets: links that resolve in every clone, and a quick start that
installs what it runs."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# Only CI and test scripts may use what the machines provide beside the checkout.
MAY_POINT_OUTSIDE = (".ci/", "scripts/", "tests/")


def _tracked() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO, capture_output=True, text=True, check=True, timeout=60,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"needs a git checkout: {err}")
    return [line for line in out.splitlines() if line]


def _documents() -> list[Path]:
    return [REPO / f for f in _tracked() if f.endswith(".md") and (REPO / f).is_file()]


def test_relative_links_resolve() -> None:
    broken = []
    for doc in _documents():
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue  # https:, mailto:
            if not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(REPO)}: {target}")
    assert broken == []


def test_nothing_outside_ci_and_tests_points_beside_the_checkout() -> None:
    offenders = []
    for name in _tracked():
        path = REPO / name
        if name.startswith(MAY_POINT_OUTSIDE) or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        if "../shared" in text:
            offenders.append(name)
    assert offenders == []


def test_quick_start_installs_the_plot_extra_it_uses() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    block = section.split("```sh", 1)[1].split("```", 1)[0]
    assert "pip install '.[plot]'" in block
    assert "gcs-guidance sim --plot" in block
