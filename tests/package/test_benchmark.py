"""``python benchmarks/service.py``, as the README writes it, with a Python other than the
venv's: it re-runs itself with the checkout's venv, or says how to get one."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "benchmarks" / "service.py"


def _bare_python() -> str:
    """The interpreter this venv was made from, if it does not have the package itself."""
    base = getattr(sys, "_base_executable", None)
    if not base or sys.prefix == sys.base_prefix:
        pytest.skip("not running in a virtual environment")
    probe = subprocess.run(
        [base, "-c", "import gcs_guidance"], capture_output=True, timeout=60, cwd="/"
    )
    if probe.returncode == 0:
        pytest.skip(f"{base} has gcs_guidance installed itself")
    return base


def test_runs_with_another_python_through_the_checkouts_venv() -> None:
    if Path(sys.prefix).resolve() != (REPO / ".venv").resolve():
        pytest.skip("the tests do not run in the checkout's .venv")
    proc = subprocess.run(
        [_bare_python(), str(SCRIPT), "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: service.py")
    assert "--seconds" in proc.stdout


def test_without_a_venv_it_says_what_to_do(tmp_path: Path) -> None:
    copy = tmp_path / "benchmarks" / "service.py"
    copy.parent.mkdir()
    shutil.copy(SCRIPT, copy)
    proc = subprocess.run(
        [_bare_python(), str(copy), "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 1
    assert "gcs-guidance is not installed" in proc.stderr and "pip install ." in proc.stderr
    assert "Traceback" not in proc.stderr
