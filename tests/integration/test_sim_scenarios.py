"""Closed-loop acceptance: the service flies the real SITL stub over loopback UDP, in lockstep
(the default) unless a test says otherwise."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.shell.cli import main
from gcs_guidance.shell.sim import WALL_CLOCK_KEYS, SimOptions, run_sim
from gcs_guidance.testing import FlightFactory


def assert_safe_arrival(report: dict) -> None:
    assert report["reached_goal"], report["transitions"]
    assert report["collisions"] == 0, report["collided_with"]
    assert report["min_clearance_m"] >= 5.0


@pytest.mark.parametrize("command", ["roll", "waypoint"])
@pytest.mark.parametrize("scenario", ["paper-sim", "flight-test"])
async def test_scenario_reaches_goal_without_collision(scenario: str, command: str) -> None:
    res = await run_sim(SimOptions(scenario=scenario, engine=EngineConfig(command=command)))
    report = res.report
    assert_safe_arrival(report)
    # The obstacles are on the way: the service must have taken the vehicle and given it back.
    modes = [m for _, m in report["mode_changes"]]
    assert "GUIDED" in modes and modes[-1] == "AUTO"
    # The GCS heartbeat keeps pace with the accelerated vehicle: its failsafe never fires.
    assert "RTL" not in modes
    if command == "roll":
        assert report["roll_commands"] > 0


@pytest.mark.parametrize("seed", range(10))
async def test_flight_test_for_noise_seeds(seed: int) -> None:
    res = await run_sim(SimOptions(scenario="flight-test", seed=seed))
    assert_safe_arrival(res.report)


async def test_empty_scenario_never_leaves_auto(gcs_flight: FlightFactory) -> None:
    flight = await gcs_flight("empty")
    await flight.wait_goal()
    assert flight.mode == "AUTO"
    report = await flight.finish()
    assert report["reached_goal"]
    assert {m for _, m in report["mode_changes"]} == {"AUTO"}
    assert report["transitions"] == []
    assert report["roll_commands"] == 0


async def test_link_loss_mid_avoidance(tmp_path: Path) -> None:
    # In lockstep the link-health clock is the simulated one: 5 s of silence trips the
    # service's 3 s heartbeat timeout.
    res = await run_sim(
        SimOptions(
            scenario="flight-test",
            link_pause_s=5.0,
            link_timeout_s=3.0,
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
    res = await run_sim(SimOptions(scenario="flight-test", tlog_dir=tmp_path))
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
        "frame_ms",
        "replans",
        "mode_changes",
        "trajectory",
        "tlog",
    ):
        assert key in data
    assert data["frame_ms"]["count"] == data["replans"] > 0
    times = [row[0] for row in data["trajectory"]]
    assert len(times) / (times[-1] - times[0]) >= 5.0  # sampled at >= 5 Hz
    assert plot.stat().st_size > 10_000 and plot.read_bytes()[:4] == b"\x89PNG"


def _flight(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in WALL_CLOCK_KEYS}


async def test_lockstep_is_deterministic_and_seed_matters() -> None:
    first = await run_sim(SimOptions(scenario="paper-sim", seed=3))
    again = await run_sim(SimOptions(scenario="paper-sim", seed=3))
    other = await run_sim(SimOptions(scenario="paper-sim", seed=4))
    assert _flight(first.report) == _flight(again.report)
    assert _flight(other.report)["trajectory"] != _flight(first.report)["trajectory"]


def test_lockstep_is_deterministic_across_processes(tmp_path: Path) -> None:
    """Two processes (each with its own hash seed and event loop) write equal reports."""
    import os
    import subprocess
    import sys

    reports = []
    for k in range(2):
        out = tmp_path / f"r{k}.json"
        env = {**os.environ, "PYTHONHASHSEED": str(k + 1)}
        cmd = [sys.executable, "-m", "gcs_guidance.shell.cli", "sim", "--scenario", "flight-test",
               "--command", "waypoint", "-q", "--report", str(out)]  # fmt: skip
        subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=240)
        reports.append(_flight(json.loads(out.read_text())))
    assert reports[0] == reports[1]


async def test_realtime_pacing_still_flies() -> None:
    # 3x, not more: the SITL and the service share this process's one event loop, and a
    # loaded 2-core machine must keep up with both at the pace the wall clock sets.
    res = await run_sim(SimOptions(scenario="flight-test", pacing="realtime", speedup=3.0))
    assert res.report["pacing"] == "realtime" and res.report["command_delay_s"] == 0.0
    assert_safe_arrival(res.report)


async def test_command_delay_is_vehicle_time(gcs_flight: FlightFactory) -> None:
    """The uplink delay is simulated: the vehicle enters GUIDED that long after the service
    decided to avoid (both in vehicle time)."""

    async def lag_s(delay_s: float) -> float:
        flight = await gcs_flight("flight-test", command_delay_s=delay_s)
        entered = await flight.wait_mode("GUIDED")  # at the physics step it switched
        report = await flight.finish()
        decided = next(t for t, new, _ in report["transitions"] if new == "avoiding")
        return entered - float(decided)

    fast, slow = await lag_s(0.0), await lag_s(0.5)
    # One 20 ms physics step (the roll command goes out with the frame's telemetry) plus
    # the position report's own age, both the same in the two runs.
    assert 0.0 <= fast <= 0.1, fast
    assert abs((slow - fast) - 0.5) <= 0.021, (fast, slow)


async def test_decisions_and_obstacles_reach_the_operators_ground_station(tmp_path: Path) -> None:
    """Taking the vehicle and handing it back go out as STATUSTEXT from the service's own
    system id (what MAVProxy, QGroundControl and Mission Planner print), one per transition,
    in order, within 50 bytes; the obstacles as ADSB_VEHICLE "OA_DB" items. Decoded here by
    pymavlink from the tlog's real bytes."""
    res = await run_sim(SimOptions(scenario="flight-test", tlog_dir=tmp_path))
    log = mavutil.mavlink_connection(res.report["tlog"])
    texts, oa_db, nearest_cm = [], {}, []
    kinds = ["STATUSTEXT", "ADSB_VEHICLE", "OBSTACLE_DISTANCE"]
    while (msg := log.recv_match(type=kinds)) is not None:
        if msg.get_srcSystem() != 255:
            continue
        if msg.get_type() == "STATUSTEXT":
            texts.append(msg.text)
        elif msg.get_type() == "OBSTACLE_DISTANCE":
            nearest_cm.append(min(msg.distances))
        elif msg.callsign == "OA_DB":
            oa_db[msg.ICAO_address] = msg
    # The tracked obstacles around the vehicle, twice a second of vehicle time.
    assert len(nearest_cm) >= 2 * res.report["sim_time_s"] * 0.9
    assert min(nearest_cm) < 10000
    # Every virtual obstacle is on the map as ArduPilot's object database draws its own.
    assert len(oa_db) == len(res.scenario.world.obstacles)
    assert all(m.squawk > 0 and m.lat != 0 for m in oa_db.values())
    assert len(texts) == len(res.report["transitions"]) >= 2
    assert all(t.startswith("gcs-guidance: ") and len(t.encode()) <= 50 for t in texts)
    assert texts[0].endswith("blocked -> GUIDED")
    assert any(t.startswith("gcs-guidance: handing back -> AUTO at item") for t in texts[1:])
