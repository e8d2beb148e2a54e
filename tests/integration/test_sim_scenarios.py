"""Closed-loop acceptance: the service flies the real SITL stub over loopback UDP."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.shell.cli import main
from gcs_guidance.shell.sim import SimOptions, run_sim

SPEEDUP = 10.0


def assert_safe_arrival(report: dict) -> None:
    assert report["reached_goal"], report["transitions"]
    assert report["collisions"] == 0, report["collided_with"]
    assert report["min_clearance_m"] >= 5.0


@pytest.mark.parametrize("command", ["roll", "waypoint"])
@pytest.mark.parametrize("scenario", ["paper-sim", "flight-test"])
async def test_scenario_reaches_goal_without_collision(scenario: str, command: str) -> None:
    res = await run_sim(
        SimOptions(scenario=scenario, speedup=SPEEDUP, engine=EngineConfig(command=command))
    )
    report = res.report
    assert_safe_arrival(report)
    # The obstacles are on the way: the service must have taken the vehicle and given it back.
    modes = [m for _, m in report["mode_changes"]]
    assert "GUIDED" in modes and modes[-1] == "AUTO"
    # The GCS heartbeat keeps pace with the accelerated vehicle: its failsafe never fires.
    assert "RTL" not in modes
    assert report["wall_time_s"] < 30.0
    if command == "roll":
        assert report["roll_commands"] > 0


@pytest.mark.parametrize("seed", range(10))
async def test_flight_test_for_noise_seeds(seed: int) -> None:
    res = await run_sim(SimOptions(scenario="flight-test", speedup=SPEEDUP, seed=seed))
    assert_safe_arrival(res.report)


async def test_empty_scenario_never_leaves_auto() -> None:
    res = await run_sim(SimOptions(scenario="empty", speedup=SPEEDUP))
    report = res.report
    assert report["reached_goal"]
    assert {m for _, m in report["mode_changes"]} == {"AUTO"}
    assert report["transitions"] == []
    assert report["roll_commands"] == 0


async def test_link_loss_mid_avoidance(tmp_path: Path) -> None:
    # 5 s of simulated silence is 0.5 s of wall time at 10x: a 0.25 s heartbeat timeout
    # (the link-health clock is the wall clock) sees it.
    res = await run_sim(
        SimOptions(
            scenario="flight-test",
            speedup=SPEEDUP,
            link_pause_s=5.0,
            link_timeout_s=0.25,
            # The vehicle's own GCS failsafe (FS_LONG_TIMEOUT, 5 s by default) is set longer
            # than the outage: at 5 s it would switch to RTL, which the service rightly never
            # overrides.
            sitl_params={"FS_LONG_TIMEOUT": 10.0},
            tlog_dir=tmp_path,
        )
    )
    pause = res.link_pause
    assert pause is not None and pause["saw_link_lost"]
    assert pause["roll_commands_while_lost"] == 0
    states = [s for _, s in res.report["link_events"]]
    assert "link_lost" in states and states[-1] == "ok"
    assert_safe_arrival(res.report)


async def test_tlog_reads_back_with_the_commands(tmp_path: Path) -> None:
    res = await run_sim(SimOptions(scenario="flight-test", speedup=SPEEDUP, tlog_dir=tmp_path))
    path = res.report["tlog"]
    assert path and Path(path).stat().st_size > 0
    log = mavutil.mavlink_connection(path)
    seen: dict[str, int] = {}
    modes = []
    while (msg := log.recv_match()) is not None:
        seen[msg.get_type()] = seen.get(msg.get_type(), 0) + 1
        if msg.get_type() == "COMMAND_LONG" and msg.command == 176:  # MAV_CMD_DO_SET_MODE
            modes.append(int(msg.param2))
    assert seen.get("SET_ATTITUDE_TARGET", 0) == res.report["roll_commands"]
    assert 15 in modes and 10 in modes  # GUIDED then back to AUTO
    assert seen.get("GLOBAL_POSITION_INT", 0) > 100
    assert seen.get("HEARTBEAT", 0) > 10


def test_sim_command_writes_report_and_plot(tmp_path: Path) -> None:
    report, plot = tmp_path / "report.json", tmp_path / "run.png"
    code = main(
        [
            "sim",
            "--scenario",
            "flight-test",
            "--speedup",
            str(SPEEDUP),
            "-q",
            "--report",
            str(report),
            "--plot",
            str(plot),
        ]
    )
    assert code == 0
    data = json.loads(report.read_text())
    for key in (
        "scenario",
        "command",
        "reached_goal",
        "collisions",
        "min_clearance_m",
        "path_length_m",
        "sim_time_s",
        "wall_time_s",
        "planning_ms",
        "replans",
        "mode_changes",
        "trajectory",
        "tlog",
    ):
        assert key in data
    assert data["planning_ms"]["count"] == data["replans"] > 0
    times = [row[0] for row in data["trajectory"]]
    assert len(times) / (times[-1] - times[0]) >= 5.0  # sampled at >= 5 Hz
    assert plot.stat().st_size > 10_000 and plot.read_bytes()[:4] == b"\x89PNG"
