"""``--autopilot arduplane`` refuses, before any work, to run without a usable binary or
with options that only the stub has; these need no ArduPlane."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_guidance.shell.arduplane import ENV_ARDUPLANE, ArduPlaneError, find_arduplane
from gcs_guidance.shell.cli import main


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(ENV_ARDUPLANE, raising=False)


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert not Path("report.json").exists(), "the flight ran"
    return err


@pytest.mark.parametrize("command", ["sim", "eval"])
def test_no_binary_says_where_to_get_one(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused([command, "--autopilot", "arduplane"], capsys)
    assert "no ArduPlane SITL binary given" in err
    assert "--arduplane PATH" in err and ENV_ARDUPLANE in err and "./waf plane" in err


def test_a_missing_binary_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere" / "arduplane"
    err = _refused(["sim", "--autopilot", "arduplane", "--arduplane", str(missing)], capsys)
    assert f"--arduplane: no executable ArduPlane SITL binary at {missing}" in err


def test_the_environment_names_the_binary(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    binary = tmp_path / "arduplane"
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    monkeypatch.setenv(ENV_ARDUPLANE, str(binary))
    with pytest.raises(ArduPlaneError, match=r"no plane\.parm"):
        find_arduplane(None)
    (tmp_path / "plane.parm").write_text("")
    assert find_arduplane(None) == binary.resolve()


@pytest.mark.parametrize(
    "extra", [["--pacing", "lockstep"], ["--link", "sik"], ["--command-delay", "0.1"]]
)
def test_stub_only_options_are_refused(
    extra: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    binary = tmp_path / "arduplane"
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    (tmp_path / "plane.parm").write_text("")
    err = _refused(["sim", "--autopilot", "arduplane", "--arduplane", str(binary), *extra], capsys)
    assert "apply to the stub only" in err and extra[0] in err
