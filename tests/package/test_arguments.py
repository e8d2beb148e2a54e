"""Bad arguments are refused before any work starts, with a message that says what to do;
plotting without the optional matplotlib says which extra to install."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from gcs_guidance.shell.cli import main as guidance_main
from sitl.cli import main as sitl_main
from virtual_obstacles.cli import main as obstacles_main


def _refused(
    main: object, argv: list[str], capsys: pytest.CaptureFixture[str], code: int = 2
) -> str:
    """Run ``main(argv)``; it must end with ``code`` (as a SystemExit from argparse or a
    return value); return its stderr."""
    assert callable(main)
    try:
        result = main(argv)
    except SystemExit as exc:
        result = exc.code
    assert result == code, capsys.readouterr()
    err: str = capsys.readouterr().err
    assert "Traceback" not in err
    return err


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("option", ["--plot", "--report"])
def test_sim_refuses_a_file_in_a_missing_directory(
    option: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    suffix = ".png" if option == "--plot" else ".json"
    err = _refused(guidance_main, ["sim", option, f"/nonexistent/x{suffix}"], capsys)
    assert f"argument {option}" in err and "'/nonexistent' does not exist" in err
    assert not (tmp_path / "report.json").exists(), "the flight ran"


def test_sim_refuses_a_directory_as_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(guidance_main, ["sim", "--report", str(tmp_path)], capsys)
    assert "is a directory" in err


def test_sim_refuses_an_unknown_image_type(capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(guidance_main, ["sim", "--plot", "run.pgn"], capsys)
    assert "unknown image type '.pgn'" in err


def test_run_explains_the_mavproxy_connection_form(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "--connect", "udp://127.0.0.1:14550", "--scenario", "empty"]
    err = _refused(guidance_main, argv, capsys)
    assert "MAVProxy-style" in err
    assert "udp:127.0.0.1:14550 is the form meant" in err
    assert "udpin:0.0.0.0:14550" in err


@pytest.mark.parametrize("value", ["nonsense", "udpin:0.0.0.0:port", "tcp:host"])
def test_run_refuses_a_bad_connection_string_at_once(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(guidance_main, ["run", "--connect", value, "--scenario", "empty"], capsys)
    assert "argument --connect" in err and "udpin:0.0.0.0:14550" in err


def test_run_refuses_a_missing_config_file(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty"]
    err = _refused(guidance_main, [*argv, "--config", "no-such.toml"], capsys)
    assert "no-such.toml: no such file" in err


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_eval_refuses_bad_jobs(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(guidance_main, ["eval", "--jobs", value], capsys)
    assert "argument --jobs" in err


@pytest.fixture
def no_matplotlib(monkeypatch: pytest.MonkeyPatch) -> None:
    """As if the [plot] extra were not installed: ``import matplotlib`` fails and
    ``importlib.util.find_spec`` finds nothing."""
    for name in list(sys.modules):
        if name == "matplotlib" or name.startswith("matplotlib."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)


@pytest.mark.usefixtures("no_matplotlib")
def test_sim_plot_without_matplotlib_names_the_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(guidance_main, ["sim", "--scenario", "empty", "--plot", "run.png"], capsys)
    assert "needs matplotlib" in err and "pip install 'gcs-guidance[plot]'" in err
    assert not (tmp_path / "report.json").exists(), "refused only after the flight"


@pytest.mark.usefixtures("no_matplotlib")
def test_eval_without_matplotlib_names_the_extra(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(guidance_main, ["eval", "--families", "shipped", "--out", "ev"], capsys)
    assert "worst.png" in err and "gcs-guidance[plot]" in err
    assert not (tmp_path / "ev").exists()


@pytest.mark.usefixtures("no_matplotlib")
@pytest.mark.parametrize(
    "argv",
    [
        ["plot", "--scenario", "flight-test", "--png", "x.png"],
        ["render", "--scenario", "flight-test", "--png", "x.png"],
    ],
)
def test_obstacle_plots_without_matplotlib_name_the_extra(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(obstacles_main, argv, capsys)
    assert "needs matplotlib" in err and "gcs-guidance[plot]" in err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.usefixtures("no_matplotlib")
def test_what_needs_no_plot_works_without_matplotlib(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert obstacles_main(["render", "--scenario", "flight-test"]) == 0
    assert obstacles_main(["check", "flight-test"]) == 0
    capsys.readouterr()


def test_obstacles_plot_refuses_a_missing_directory(capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(
        obstacles_main, ["plot", "--scenario", "flight-test", "--png", "/nonexistent/x.png"], capsys
    )
    assert "'/nonexistent' does not exist" in err


def test_sitl_refuses_a_url_for_a_connection(capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(sitl_main, ["--out", "udp://127.0.0.1:14550"], capsys)
    assert "argument --out" in err and "MAVProxy-style" in err and "udp:127.0.0.1:14550" in err
    err = _refused(sitl_main, ["--master", "tcpin:0.0.0.0"], capsys)
    assert "argument --master" in err


def test_sitl_banner_names_scenario_endpoints_and_speedup(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from tests.sitl.conftest import free_udp_port

    port = free_udp_port()
    argv = ["--scenario", "flight-test", "--speedup", "max", "--duration", "1"]
    assert sitl_main([*argv, "--out", f"udp:127.0.0.1:{port}"]) == 0
    first, *rest = capsys.readouterr().err.splitlines()
    assert first.startswith("gcs-sitl ")
    for part in ("scenario flight-test", f"sending to udp:127.0.0.1:{port}", "as fast as possible"):
        assert part in first
    assert not any("warning" in line for line in rest)


def test_sitl_warns_when_it_has_nowhere_to_send(capsys: pytest.CaptureFixture[str]) -> None:
    assert sitl_main(["--speedup", "4", "--duration", "1", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "gcs-sitl: warning: nowhere to send telemetry" in err
    assert "--out udp:127.0.0.1:14550" in err
    assert "speedup" not in err, "--quiet prints the banner"
