"""The pytest plugin (``gcs_guidance.testing``): its fixtures as our own tests use them, and
as a user's test suite meets it (the README's example, run by a separate pytest process in
pytest-asyncio's strict mode, the default for a project that configures nothing)."""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs_guidance.testing import FlightFactory, VehicleFactory, WaitFailed

ROOT = Path(__file__).resolve().parents[2]


def readme_example() -> str:
    """The plugin's example test, verbatim from the README."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    found = re.search(r"<!-- plugin-example:[^>]*-->\n```python\n(.*?)```", text, re.DOTALL)
    assert found is not None, "README: no plugin example block"
    return found.group(1)


def run_pytest(directory: Path, *args: str, ini: str = "") -> subprocess.CompletedProcess[str]:
    """pytest in ``directory`` as a project of its own (its own ini, strict asyncio mode)."""
    (directory / "pytest.ini").write_text(f"[pytest]\nasyncio_mode = strict\n{ini}")
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args],
        cwd=directory,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_the_entry_point_is_the_opt_in_shim() -> None:
    (ep,) = [e for e in entry_points(group="pytest11") if e.name == "gcs_guidance"]
    assert ep.value == "gcs_guidance.testing.autoload"


@pytest.mark.timeout(900)
def test_the_readme_example_passes_in_a_project_of_its_own(tmp_path: Path) -> None:
    example = readme_example()
    assert len(example.strip().splitlines()) <= 12  # "a ten-line example"
    (tmp_path / "test_example.py").write_text(example)
    done = run_pytest(tmp_path, "-p", "gcs_guidance.testing")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 passed" in done.stdout


@pytest.mark.parametrize(
    ("args", "ini", "loaded"),
    [
        ((), "", False),  # installed, not asked for: nothing
        (("-p", "gcs_guidance.testing"), "", True),
        ((), "gcs_guidance_fixtures = true\n", True),
        (("-p", "gcs_guidance.testing"), "gcs_guidance_fixtures = true\n", True),
    ],
)
def test_fixtures_only_when_asked_for(
    tmp_path: Path, args: tuple[str, ...], ini: str, loaded: bool
) -> None:
    (tmp_path / "test_nothing.py").write_text("def test_nothing():\n    pass\n")
    done = run_pytest(tmp_path, "--fixtures", *args, ini=ini)
    assert done.returncode == 0, done.stdout + done.stderr
    for name in ("gcs_flight", "gcs_vehicle"):
        assert (name in done.stdout) is loaded, done.stdout


async def test_a_wait_holds_a_lockstep_flight_where_it_was_met(gcs_flight: FlightFactory) -> None:
    flight = await gcs_flight("flight-test")
    assert flight.sim_time_s == 0.0  # held at the start until the first wait
    took_s = await flight.wait_mode("GUIDED")
    assert flight.service.engine.state == "avoiding"
    await asyncio.sleep(0.5)  # wall time passes; the held flight does not
    assert flight.sim_time_s == took_s and flight.mode == "GUIDED"
    # flight-test's one waypoint is item 1: already current, so the wait returns at once.
    assert await flight.wait_mission_item(1) == took_s
    back_s = await flight.wait_mode("AUTO")  # the hand-back
    assert back_s > took_s and flight.mission_item == 1
    assert await flight.fly_for(2.0) == pytest.approx(back_s + 2.0, abs=0.021)
    goal_s = await flight.wait_goal()
    report = await flight.finish()
    assert report["reached_goal"] and report["collisions"] == 0
    avoided = [float(t) for t, new, _ in report["transitions"] if new == "avoiding"]
    assert avoided and avoided[0] <= took_s < goal_s <= report["sim_time_s"] + 1.0


async def test_a_wait_fails_with_the_vehicles_state_when_the_flight_ends(
    gcs_flight: FlightFactory,
) -> None:
    flight = await gcs_flight("empty", time_limit_s=5.0)
    with pytest.raises(WaitFailed, match=r"flight ended before mode RTL \(t=.* mode AUTO"):
        await flight.wait_mode("RTL")
    with pytest.raises(ValueError, match="mode: one of"):
        await flight.wait_mode("HOVER")


async def test_the_sitl_alone_for_a_ground_station_of_ones_own(
    gcs_vehicle: VehicleFactory,
) -> None:
    """pymavlink's mavutil, a client nobody here wrote, connects to the vehicle's TCP port
    and switches it to RTL; the wait sees the vehicle do it."""
    vehicle = await gcs_vehicle("flight-test", speedup=2.0)
    assert vehicle.connection.startswith("tcp:127.0.0.1:")
    await vehicle.wait_mission_item(1)
    assert vehicle.mode == "AUTO"

    def ask_rtl() -> int:
        conn = mavutil.mavlink_connection(
            vehicle.connection, source_system=255, source_component=190, dialect="ardupilotmega"
        )
        try:
            hb = conn.wait_heartbeat(timeout=60)
            assert hb is not None, "no heartbeat from the SITL"
            conn.mav.command_long_send(
                1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0,
                mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 11, 0, 0, 0, 0, 0,
            )  # fmt: skip
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=60)
            assert ack is not None, "no COMMAND_ACK"
            return int(ack.result)
        finally:
            conn.close()

    assert await asyncio.to_thread(ask_rtl) == mavutil.mavlink.MAV_RESULT_ACCEPTED
    t_s = await vehicle.wait_mode("RTL")
    assert t_s > 0.0 and vehicle.mode == "RTL"


async def test_holding_at_the_waits_does_not_change_the_flight(gcs_flight: FlightFactory) -> None:
    from gcs_guidance.shell.sim import WALL_CLOCK_KEYS, SimOptions, run_sim

    flight = await gcs_flight("flight-test", seed=2)
    await flight.wait_mode("GUIDED")
    await asyncio.sleep(0.2)  # the test takes its time while the flight holds
    await flight.fly_for(3.0)
    await flight.wait_mode("AUTO")
    held = await flight.finish()
    plain = (await run_sim(SimOptions(scenario="flight-test", seed=2))).report
    for report in (held, plain):
        for key in WALL_CLOCK_KEYS:
            report.pop(key)
    assert held == plain


async def test_a_bad_scenario_fails_where_the_test_starts_the_flight(
    gcs_flight: FlightFactory, gcs_vehicle: VehicleFactory
) -> None:
    with pytest.raises(ValueError, match="no such shipped scenario"):
        await gcs_flight("no-such-scenario")
    with pytest.raises(ValueError, match="no such shipped scenario"):
        await gcs_vehicle("no-such-scenario")
