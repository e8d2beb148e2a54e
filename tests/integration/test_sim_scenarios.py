"""Closed-loop acceptance: the service flies the real SITL stub over loopback UDP, in lockstep
(the default) unless a test says otherwise."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_guidance.core.engine import CommandMode, EngineConfig
from gcs_guidance.protocol.oa_db import OaDbPublisher
from gcs_guidance.shell.cli import main
from gcs_guidance.shell.sim import RUN_OUT_S, WALL_CLOCK_KEYS, SimOptions, run_sim
from gcs_guidance.testing import FlightFactory
from mavcommon.modes import ARDUPLANE_MODE_NUMBERS
from sitl.core.autopilot import Mode
from tests.integration.link_cut import link_cut_options

#: The service's own system id (its packets in the tlog; the vehicle is 1).
SERVICE_SYSID = 255


def tlog_messages(path: str | Path, kinds: list[str]) -> list[Any]:
    """The tlog's messages of these types, in the order the service logged them, decoded by
    pymavlink from the file's bytes."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := log.recv_match(type=kinds)) is not None:
        out.append(msg)
    return out


def service_texts(path: str | Path) -> list[tuple[int, str]]:
    """(severity, text) of every STATUSTEXT the service sent, in order."""
    return [
        (int(m.severity), m.text)
        for m in tlog_messages(path, ["STATUSTEXT"])
        if m.get_srcSystem() == SERVICE_SYSID
    ]


def assert_safe_arrival(report: dict[str, Any]) -> None:
    assert report["reached_goal"], report["transitions"]
    assert report["collisions"] == 0, report["collided_with"]
    assert report["min_clearance_m"] >= 5.0


@pytest.mark.parametrize("command", ["roll", "waypoint"])
@pytest.mark.parametrize("scenario", ["paper-sim", "flight-test"])
async def test_scenario_reaches_goal_without_collision(scenario: str, command: CommandMode) -> None:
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
    res = await run_sim(link_cut_options(tlog_dir=tmp_path))
    pause = res.link_pause
    assert pause is not None and pause["saw_link_lost"]
    assert pause["roll_commands_while_lost"] == 0
    states = [s for _, s in res.report["link_events"]]
    assert "link_lost" in states and states[-1] == "ok"
    assert_safe_arrival(res.report)
    # The operator is told, on the vehicle link too (a one-way loss may still carry it),
    # once, between the takeover and the hand-back that follows the outage.
    texts = [t for _, t in service_texts(res.report["tlog"])]
    lost = texts.index("gcs-guidance: link lost: not commanding")
    assert texts.count(texts[lost]) == states.count("link_lost") == 1
    assert texts[lost - 1].endswith("blocked -> GUIDED")
    assert texts[lost + 1].startswith("gcs-guidance: handing back -> AUTO at item")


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


def _flight(report: dict[str, Any]) -> dict[str, Any]:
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
    assert len(texts) == len(res.report["transitions"]) >= 3
    assert all(t.startswith("gcs-guidance: ") and len(t.encode()) <= 50 for t in texts)
    assert texts[0].endswith("blocked -> GUIDED")
    assert any(t.startswith("gcs-guidance: handing back -> AUTO at item") for t in texts[1:])
    # One text per transition, saying what it was, at its severity; the flight ends with the
    # vehicle back on its mission and the service watching.
    sent = service_texts(res.report["tlog"])
    for (_t, new, _reason), (severity, text) in zip(res.report["transitions"], sent, strict=True):
        if new == "avoiding":
            assert text.endswith(("blocked -> GUIDED", "blocked again -> GUIDED")), text
            assert severity == mavlink.MAV_SEVERITY_WARNING
        elif new == "rejoining":
            assert text.startswith("gcs-guidance: handing back -> AUTO at item"), text
            assert severity == mavlink.MAV_SEVERITY_NOTICE
        else:
            assert (severity, text) == (
                mavlink.MAV_SEVERITY_NOTICE,
                "gcs-guidance: AUTO confirmed: monitoring",
            )
    assert sent[-1][1] == "gcs-guidance: AUTO confirmed: monitoring"


async def test_a_pilots_mode_mid_avoidance_is_told_and_never_fought(
    gcs_flight: FlightFactory, tmp_path: Path
) -> None:
    """The pilot (or a failsafe) picks FBWA while the service flies the vehicle in GUIDED:
    the operator reads that the service lets go, and it sends no mode or roll command for
    the rest of the flight."""
    flight = await gcs_flight("flight-test", tlog_dir=tmp_path)
    service = flight.service
    await flight.wait_for(
        lambda: service.engine.state == "avoiding" and flight.mode == "GUIDED",
        "the service flying the vehicle",
    )
    # Held at this step (lockstep): the switch happens on the vehicle itself, as an RC mode
    # switch would make it, not as a command on the link.
    assert flight.sitl.autopilot.set_mode(Mode.FBWA, "pilot's mode switch")
    await flight.wait_for(lambda: service.engine.state == "monitor", "the service letting go")
    report = await flight.finish()
    assert report["mode_changes"][-1][1] == "FBWA"
    assert [new for _, new, _ in report["transitions"]] == ["avoiding", "monitor"]
    messages = tlog_messages(report["tlog"], ["STATUSTEXT", "COMMAND_LONG", "SET_ATTITUDE_TARGET"])
    ours = [m for m in messages if m.get_srcSystem() == SERVICE_SYSID]
    texts = [
        (i, int(m.severity), m.text) for i, m in enumerate(ours) if m.get_type() == "STATUSTEXT"
    ]
    assert texts[0][2].endswith("blocked -> GUIDED")
    let_go, severity, text = texts[1]
    assert (severity, text) == (
        mavlink.MAV_SEVERITY_NOTICE,
        "gcs-guidance: FBWA active: not commanding",
    )
    assert len(texts) == 2
    commands = [m for m in ours[let_go + 1 :] if m.get_type() != "STATUSTEXT"]
    assert not [m for m in commands if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert not [m for m in commands if m.command == mavlink.MAV_CMD_DO_SET_MODE]
    # Before it, the service did fly the vehicle: the check above is not vacuous.
    assert any(m.get_type() == "SET_ATTITUDE_TARGET" for m in ours[:let_go])


async def test_stopping_mid_avoidance_hands_back_and_says_so(tmp_path: Path) -> None:
    """The service is stopped while it flies the vehicle: the operator reads at which item
    the vehicle goes back to AUTO, and it does."""
    # Lockstep flies the same flight whatever its time limit: stop it halfway through the
    # avoidance that the whole flight shows.
    whole = (await run_sim(SimOptions(scenario="flight-test"))).report["transitions"]
    t_avoid_s = next(t for t, new, _ in whole if new == "avoiding")
    t_monitor_s = next(t for t, new, _ in whole if new == "monitor" and t > t_avoid_s)
    # The service stops RUN_OUT_S after the time limit (the run-out past a goal).
    limit_s = (t_avoid_s + t_monitor_s) / 2 - RUN_OUT_S
    assert limit_s > t_avoid_s
    res = await run_sim(SimOptions(scenario="flight-test", time_limit_s=limit_s, tlog_dir=tmp_path))
    assert not res.report["reached_goal"]
    messages = tlog_messages(
        res.report["tlog"], ["STATUSTEXT", "COMMAND_LONG", "HEARTBEAT", "MISSION_CURRENT"]
    )
    ours = [m for m in messages if m.get_srcSystem() == SERVICE_SYSID]
    texts = [(i, m) for i, m in enumerate(ours) if m.get_type() == "STATUSTEXT"]
    assert texts[0][1].text.endswith("blocked -> GUIDED")
    said_at, last = texts[-1]
    assert last.text.startswith("gcs-guidance: stopping -> AUTO at item ")
    assert last.severity == mavlink.MAV_SEVERITY_NOTICE
    item = int(last.text.rsplit(" ", 1)[1])
    # After it, as in flight: the item first, then AUTO.
    after = [m for m in ours[said_at + 1 :] if m.get_type() == "COMMAND_LONG"]
    item_sent = next(
        i
        for i, m in enumerate(after)
        if m.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT and m.param1 == item
    )
    auto_sent = next(
        i
        for i, m in enumerate(after)
        if m.command == mavlink.MAV_CMD_DO_SET_MODE and m.param2 == ARDUPLANE_MODE_NUMBERS["AUTO"]
    )
    assert item_sent < auto_sent
    # The vehicle's own last word before the service closed: AUTO, at that item.
    vehicle = [m for m in messages if m.get_srcSystem() == 1]
    last_heartbeat = [m for m in vehicle if m.get_type() == "HEARTBEAT"][-1]
    last_current = [m for m in vehicle if m.get_type() == "MISSION_CURRENT"][-1]
    assert last_heartbeat.custom_mode == ARDUPLANE_MODE_NUMBERS["AUTO"]
    assert last_current.seq == item


async def test_a_removed_obstacle_is_cleared_from_the_operators_map(
    gcs_flight: FlightFactory, tmp_path: Path
) -> None:
    """An obstacle removed mid-flight goes off the ground station's map: its OA_DB item is
    sent once more with everything 0 (as ArduPilot clears one) and never again, while the
    others are still re-sent."""
    flight = await gcs_flight("flight-test", tlog_dir=tmp_path)
    service = flight.service
    await flight.wait_for(lambda: service.stats.frames >= 1, "the first camera frame")
    removed = flight.scenario.world.get("B")
    assert removed is not None
    assert service.apply_injection_payload(json.dumps({"op": "remove", "id": "B"}))
    # Two re-send periods: every remaining item goes out again meanwhile.
    await flight.fly_for(2 * OaDbPublisher().period_s)
    report = await flight.finish()
    oa_db = [
        m
        for m in tlog_messages(report["tlog"], ["ADSB_VEHICLE"])
        if m.get_srcSystem() == SERVICE_SYSID and m.callsign == "OA_DB"
    ]
    # Which item is B: the one drawn at its centre (degE7; 1e-7 deg is about 1 cm).
    lat_deg, lon_deg, _ = flight.scenario.origin.ned_to_geodetic(*removed.center_ne, 0.0)
    at_b = {
        m.ICAO_address
        for m in oa_db
        if m.lat != 0 and math.hypot(m.lat - lat_deg * 1e7, m.lon - lon_deg * 1e7) < 10
    }
    assert len(at_b) == 1
    (icao,) = at_b
    zeroed = [
        i
        for i, m in enumerate(oa_db)
        if m.ICAO_address == icao and (m.lat, m.lon, m.altitude, m.squawk) == (0, 0, 0, 0)
    ]
    assert len(zeroed) == 1
    later = oa_db[zeroed[0] + 1 :]
    assert all(m.ICAO_address != icao for m in later)
    others = {m.ICAO_address for m in oa_db} - {icao}
    assert len(others) == len(flight.scenario.world.obstacles) - 1
    assert {m.ICAO_address for m in later if m.squawk > 0} == others


async def test_in_a_crosswind_the_camera_is_held_on_the_track(tmp_path: Path) -> None:
    # crosswind-s16, waypoint mode: in a 5-8 m/s crosswind the vehicle crabs 30-38 deg. With
    # the strap-down camera the track lay at the edge of its view, and the DO_REPOSITION line
    # passed 2.5 m from a box the camera had seen only a sliver of. Every frame the service
    # renders is panned by the crab angle of the telemetry it renders from (course over
    # ground less heading; none under 5 deg, at most 45), and the flight arrives clear.
    from gcs_guidance.core.geometry import wrap_angle_rad
    from virtual_obstacles.families import generate
    from virtual_obstacles.scenario import scenario_to_toml

    field = tmp_path / "crosswind-s16.toml"
    field.write_text(scenario_to_toml(generate("crosswind", 16)), encoding="utf-8")
    frames: list[tuple[float, float]] = []  # (pan, crab) per rendered frame, rad

    def watch(_vehicle: Any, service: Any) -> None:
        render = service.camera.render

        def recorded(*args: Any, **kwargs: Any) -> Any:
            depth = render(*args, **kwargs)
            tel = service.session.telemetry()
            frames.append((depth.pan_rad, float(wrap_angle_rad(tel.course_rad - tel.yaw_rad))))
            return depth

        service.camera.render = recorded

    res = await run_sim(
        SimOptions(
            scenario=str(field), engine=EngineConfig(command="waypoint"), seed=16, on_started=watch
        )
    )
    assert_safe_arrival(res.report)
    assert all(side in (1, -1) for _, side in res.report["last_ditch_turns"])
    for pan, crab in frames:
        want = (
            0.0
            if abs(crab) < math.radians(5.0)
            else max(-0.25 * math.pi, min(crab, 0.25 * math.pi))
        )
        assert pan == pytest.approx(want, abs=1e-9)
    assert sum(abs(crab) >= math.radians(20.0) for _, crab in frames) > len(frames) // 2
