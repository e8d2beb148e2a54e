"""One service guiding several vehicles on one link (``run --target-system all``), as behind
MAVProxy or mavlink-router: ``gcs-sitl --vehicles N`` flies them, pymavlink watches, a
private Mosquitto carries each vehicle's topics. Every wait is for a condition, with a
generous timeout; nothing depends on how fast the machine is."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.cli import main as gcs_main
from gcs_guidance.shell.fleet import FleetService, vehicle_path
from gcs_guidance.shell.fleet_sim import run_fleet_sim
from gcs_guidance.shell.service import ServiceConfig
from gcs_guidance.shell.sim import SimOptions, run_sim
from tests.integration.test_run_process import free_port, stop_processes
from tests.integration.test_signed_flight import tlog_packets
from tests.mqtt.broker import Broker
from tests.mqtt.conftest import broker  # noqa: F401  (the private-Mosquitto fixture)
from virtual_obstacles.scenario import load_scenario

BIN = Path(sys.executable).parent
GUIDED, AUTO = 15, 10
WAIT_S = 120.0

#: What a vehicle's flight is judged on: the same in two runs means the same flight.
SAME = ("reached_goal", "collisions", "min_clearance_m", "path_length_m", "transitions")


def _flight(report: dict[str, Any]) -> dict[str, Any]:
    return {key: report[key] for key in SAME}


async def test_a_fleet_of_one_flies_exactly_as_the_one_vehicle_service() -> None:
    # The fleet hands its service every packet of the vehicle, and sends what the service
    # answers at once (the first mission and stream requests included): the same flight.
    options = SimOptions(scenario="single-on-path")
    alone = (await run_sim(options)).report
    fleet = (await run_fleet_sim(options, 1)).report
    assert fleet["vehicle_count"] == 1
    assert _flight(fleet["vehicles"][0]) == _flight(alone)
    assert alone["transitions"], "the scenario must make the service avoid"


async def test_three_vehicles_fly_their_own_missions_and_do_not_disturb_each_other() -> None:
    options = SimOptions(scenario="single-on-path")
    alone = (await run_sim(options)).report
    result = await run_fleet_sim(options, 3, spacing_m=60.0)
    report = result.report
    assert [v["sysid"] for v in report["vehicles"]] == [1, 2, 3]
    assert report["reached_goal"] and report["collisions"] == 0
    # Each service guides its own vehicle: its telemetry is that vehicle's, 60 m apart at
    # the start (single-on-path flies north, so "to the right" is east).
    for k, vehicle in enumerate(report["vehicles"]):
        service = result.services[vehicle["sysid"]]
        assert service.vehicle_sysid == vehicle["sysid"]
        _, north_m, east_m, _ = vehicle["trajectory"][0]
        start_n, start_e, _ = result.scenarios[k].vehicle.start_ned
        assert abs(north_m - start_n) < 5.0 and abs(east_m - start_e) < 5.0
        assert abs(start_e - (alone["start_ned"][1] + 60.0 * k)) < 1e-6
    # Vehicle 1 flies the scenario itself: the other two change nothing of its flight.
    assert _flight(report["vehicles"][0]) == _flight(alone)


@contextlib.asynccontextmanager
async def fleet_on_udp(**kwargs: Any) -> AsyncIterator[tuple[FleetService, int]]:
    """A running fleet listening on a free loopback UDP port, stopped on the way out."""
    port = free_port()
    fleet = FleetService(
        ServiceConfig(connect=f"udpin:127.0.0.1:{port}", scenario=load_scenario("empty")),
        **kwargs,
    )
    stop = asyncio.Event()
    task = asyncio.create_task(fleet.run(stop))
    try:
        while fleet.link is None:
            assert not task.done(), task
            await asyncio.sleep(0.01)
        yield fleet, port
    finally:
        stop.set()
        await asyncio.wait_for(task, WAIT_S)


async def test_only_autopilots_are_guided() -> None:
    async with fleet_on_udp() as (fleet, port):
        other_gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=200)
        plane = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7)
        try:
            other_gcs.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            plane.mav.heartbeat_send(1, 3, 0, 10, 4)  # fixed wing, ArduPilot, AUTO
            deadline = time.monotonic() + WAIT_S
            while fleet.unrouted < 1 or not fleet.vehicles:
                assert time.monotonic() < deadline, (fleet.unrouted, fleet.vehicles)
                await asyncio.sleep(0.01)
            assert set(fleet.vehicles) == {7}
            assert fleet.vehicles[7].vehicle_sysid == 7
        finally:
            other_gcs.close()
            plane.close()


async def test_a_vehicle_whose_guidance_fails_is_detached_and_not_adopted_again() -> None:
    async def failing(service: Any, run: Any, stop: asyncio.Event) -> None:
        raise RuntimeError("this vehicle's guidance failed")

    async with fleet_on_udp(runner=failing) as (fleet, port):
        plane = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=7)
        try:
            plane.mav.heartbeat_send(1, 3, 0, 10, 4)
            deadline = time.monotonic() + WAIT_S
            while 7 not in fleet.vehicles or fleet.vehicles[7].link is not None:
                assert time.monotonic() < deadline, "the failed vehicle was never detached"
                await asyncio.sleep(0.01)
            failed = fleet.vehicles[7]
            plane.mav.heartbeat_send(1, 3, 0, 10, 4)
            while fleet.vehicles[7].session.vehicle_heartbeats < 2:
                assert time.monotonic() < deadline, "the second heartbeat never arrived"
                await asyncio.sleep(0.01)
            # Still the same (detached) service: its packets reach it, nothing is started.
            assert fleet.vehicles[7] is failed and failed.link is None
        finally:
            plane.close()


def test_the_fleet_refuses_what_serves_one_vehicle() -> None:
    scenario = load_scenario("empty")
    with pytest.raises(ConfigError, match="--gcs-out"):
        FleetService(ServiceConfig(connect="udpin:127.0.0.1:0", scenario=scenario, gcs_out="x"))
    assert vehicle_path(Path("/run/status.json"), 2) == Path("/run/status-sys2.json")


def test_target_system_all_rejects_a_single_vehicle_id(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty"]
    argv += ["--target-system", "all", "--mqtt", "mqtt://127.0.0.1:1", "--vehicle-id", "a"]
    assert gcs_main(argv) == 2
    assert "--target-system all" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        gcs_main(
            ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty"]
            + ["--target-system", "256"]
        )


def _sysids_in(watch: mavutil.mavfile, mode: int, sysids: set[int], timeout_s: float) -> set[int]:
    """The sysids of ``sysids`` whose heartbeat showed ``mode`` within ``timeout_s``."""
    seen: set[int] = set()
    deadline = time.monotonic() + timeout_s
    while seen != sysids and time.monotonic() < deadline:
        msg = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() in sysids and msg.custom_mode == mode:
            seen.add(msg.get_srcSystem())
    return seen


def _retained(mosquitto: Broker, topic: str) -> str | None:
    m = mosquitto
    out = subprocess.run(
        ["mosquitto_sub", "-h", m.host, "-p", str(m.port), "-t", topic, "-C", "1"]
        + ["-u", m.user, "-P", m.password, "-W", "10", "--retained-only"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    return out.stdout.strip() or None


def wait_retained(mosquitto: Broker, topic: str, expected: str) -> str | None:
    """The retained message on ``topic`` once it is ``expected``, else the last one seen
    after ``WAIT_S``: on a loaded machine a vehicle's MQTT bridge may connect well after
    the vehicle is guided."""
    deadline = time.monotonic() + WAIT_S
    while (got := _retained(mosquitto, topic)) != expected and time.monotonic() < deadline:
        time.sleep(0.5)
    return got


@pytest.mark.timeout(600)
def test_run_target_system_all_guides_every_vehicle_and_hands_each_back(
    tmp_path: Path,
    broker: Broker,  # noqa: F811
) -> None:
    svc_port, watch_port = free_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    log_file = tmp_path / "guidance.log"
    sitl = subprocess.Popen(
        [str(BIN / "gcs-sitl"), "--scenario", "flight-test", "--speedup", "4"]
        # 10 m apart: both meet the field's obstacles, so both are taken.
        + ["--vehicles", "2", "--vehicle-spacing", "10"]
        # One GCS heartbeat a wall second is 4 s of the vehicle's: on a loaded machine a late
        # one would trip the 5 s failsafe (RTL) before the test ends the service.
        + ["--param", "FS_LONG_TIMEOUT=30"]
        + ["--out", f"udp:127.0.0.1:{svc_port}", "--out", f"udp:127.0.0.1:{watch_port}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    guidance = subprocess.Popen(
        [str(BIN / "gcs-guidance"), "run", "--connect", f"udpin:127.0.0.1:{svc_port}"]
        + ["--scenario", "flight-test", "--target-system", "all", "--tlog", str(tmp_path)]
        + ["--status-file", str(tmp_path / "status.json"), "--mqtt", broker.url()],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=log_file.open("wb"),
    )

    def log_tail() -> str:
        return log_file.read_text(errors="replace")[-4000:]

    watch = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch_port}", source_system=250)
    try:
        assert _sysids_in(watch, GUIDED, {1, 2}, WAIT_S) == {1, 2}, log_tail()
        for sysid in (1, 2):
            assert wait_retained(broker, f"gcs/sys{sysid}/status", "online") == "online"
            status = json.loads((tmp_path / f"status-sys{sysid}.json").read_text())
            assert status["link"] == "ok"
        guidance.send_signal(signal.SIGTERM)
        assert guidance.wait(timeout=60) == 0
        # Each vehicle back in AUTO, and staying there once the service has gone.
        assert _sysids_in(watch, AUTO, {1, 2}, WAIT_S) == {1, 2}, log_tail()
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            msg = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcSystem() in (1, 2):
                assert msg.custom_mode == AUTO, (msg.get_srcSystem(), msg.custom_mode)
        for sysid in (1, 2):
            assert wait_retained(broker, f"gcs/sys{sysid}/status", "offline") == "offline"
    finally:
        stop_processes(guidance, sitl)
        watch.close()
    log_text = log_file.read_text(errors="replace")
    for sysid in (1, 2):
        # Each vehicle's log lines name it, and each has its own tlog of its own packets.
        assert f"sys{sysid}: shutting down: handing the vehicle back to AUTO" in log_text
        (tlog,) = (tmp_path / f"sys{sysid}").glob("*.tlog")
        log = mavutil.mavlink_connection(str(tlog))
        sources = set()
        while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            sources.add(msg.get_srcSystem())
        assert sources == {sysid}


def test_sim_vehicles_flies_a_signed_fleet(tmp_path: Path) -> None:
    """``sim --vehicles 2`` with a key and ``--require-signed``: both vehicles obey the one
    signed stream (each was taken and handed back), and each tlog holds only signed packets
    of its vehicle and of the ground station."""
    key_file = tmp_path / "signing.key"
    key_file.write_text("fleet-passphrase\n")
    report_file = tmp_path / "report.json"
    argv = ["sim", "--scenario", "single-on-path", "--vehicles", "2", "--vehicle-spacing", "10"]
    argv += ["--signing-key-file", str(key_file), "--require-signed", "--quiet"]
    argv += ["--tlog", str(tmp_path / "tlog"), "--report", str(report_file)]
    code = gcs_main(argv)
    report = json.loads(report_file.read_text())
    assert code == 0, report
    assert report["vehicle_count"] == 2 and report["reached_goal"]
    for vehicle in report["vehicles"]:
        modes = [m for _, m in vehicle["mode_changes"]]
        assert "GUIDED" in modes and modes[-1] == "AUTO", vehicle["sysid"]
        (tlog,) = (tmp_path / "tlog" / f"sys{vehicle['sysid']}").glob("*.tlog")
        packets = tlog_packets(tlog)
        assert packets and all(p[0] == 0xFD and p[2] & 1 for p in packets)
        assert {p[5] for p in packets} == {vehicle["sysid"], 255}
