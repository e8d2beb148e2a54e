"""``gcs-guidance sim --autopilot arduplane``: the paper's field flown by ArduPilot's own
ArduPlane SITL in both command modes, and the same flight on the stub compared with it.

Each ArduPlane flight is the real command line (a subprocess), judged here again from
ArduPlane's own GLOBAL_POSITION_INT (the SERIAL0 tlog the sim keeps in ``TLOG/arduplane``)
against the scenario's true solids, from the moment ArduPlane passed the scenario's start
(where the stub's flights begin; before it come ArduPlane's take-off and lead-in). The
flights are cached per module, so the comparison with the stub costs no extra ArduPlane
flight. Waits are on the subprocess finishing; ArduPlane's pacing follows the service's lag
(``gcs_guidance.shell.arduplane.Pacer``), so a loaded machine makes a flight slower only.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.evaluation.judge import (
    FlightVerdict,
    VehicleTrack,
    judge_flight,
    read_tlog_track,
)
from gcs_guidance.shell.arduplane import trim_track
from tests.arduplane.service_log import read_service_log
from virtual_obstacles.scenario import load_scenario

BIN = Path(sys.executable).parent
SCENARIO = "paper-sim"
#: ArduPlane's --speedup ceiling: the sim's pacer lowers it whenever the service lags.
SPEEDUP = 3.0
#: Wall-clock bound of one sim (a hang detector, not a timing window).
SIM_TIMEOUT_S = 900.0


@dataclass
class Flown:
    report: dict[str, Any]
    track: VehicleTrack
    verdict: FlightVerdict
    log: str


def _judge(track: VehicleTrack) -> FlightVerdict:
    sc = load_scenario(SCENARIO)
    return judge_flight(
        track, sc.world, [(n, e) for n, e, _ in sc.waypoints_ned], sc.vehicle.start_ned[:2]
    )


def _sim(workdir: Path, *extra: str) -> tuple[dict[str, Any], str]:
    workdir.mkdir(parents=True, exist_ok=True)
    report = workdir / "report.json"
    proc = subprocess.run(
        [
            str(BIN / "gcs-guidance"), "sim",
            "--scenario", SCENARIO,
            "--tlog", str(workdir / "tlog"),
            "--report", str(report),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=SIM_TIMEOUT_S,
    )  # fmt: skip
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    return json.loads(report.read_text()), log


@pytest.fixture(scope="module")
def fly_arduplane(
    arduplane_binary: Path, tmp_path_factory: pytest.TempPathFactory
) -> Callable[[str], Flown]:
    flown: dict[str, Flown] = {}

    def fly(command: str) -> Flown:
        if command not in flown:
            workdir = tmp_path_factory.mktemp(f"arduplane-{command}")
            report, log = _sim(
                workdir,
                "--autopilot", "arduplane",
                "--arduplane", str(arduplane_binary),
                "--speedup", f"{SPEEDUP:g}",
                "--command", command,
            )  # fmt: skip
            sc = load_scenario(SCENARIO)
            full = read_tlog_track(workdir / "tlog" / "arduplane" / "harness.tlog", sc.origin, 1)
            track = trim_track(full, report["arduplane"]["judged_from_s"])
            flown[command] = Flown(report, track, _judge(track), log)
        return flown[command]

    return fly


@pytest.mark.parametrize("command", ["roll", "waypoint"])
def test_paper_sim_on_arduplane(fly_arduplane: Callable[[str], Flown], command: str) -> None:
    flight = fly_arduplane(command)
    v, report = flight.verdict, flight.report
    assert v.reached_goal, v
    assert not v.collided, v
    assert v.min_clearance_m >= 5.0, v
    assert v.guided_episodes >= 1, "the service never took the vehicle"
    # The report says the same as the judge (it was made from the same ArduPlane telemetry).
    assert report["autopilot"] == "arduplane"
    assert report["reached_goal"] and report["collisions"] == 0, report["collided_with"]
    assert report["min_clearance_m"] == pytest.approx(v.min_clearance_m, abs=2.0)
    assert report["pacing"] == "realtime"
    assert report["roll_commands"] > 0 if command == "roll" else True
    # Every command the service sent ArduPlane was answered, and ACCEPTED.
    log = read_service_log(Path(report["tlog"]))
    assert log.rejected() == [], log.rejected()
    assert log.unanswered() == [], log.unanswered()
    sent = log.sent_counts()
    assert sent.get("MAV_CMD_DO_SET_MODE", 0) >= 2, sent
    if command == "waypoint":
        assert sent.get("MAV_CMD_DO_REPOSITION", 0) >= 1, sent
    print(f"\n{SCENARIO} [{command}] on ArduPlane: {v.to_json()}; {report['arduplane']}")


def _modes_until_goal(track: VehicleTrack, verdict: FlightVerdict) -> list[str]:
    t_goal = float(track.time_s[0]) + verdict.time_s
    out: list[str] = []
    for t, m in track.modes:
        if t <= t_goal and (not out or out[-1] != m):
            out.append(m)
    return out


def test_stub_and_arduplane_fly_alike(
    fly_arduplane: Callable[[str], Flown], tmp_path: Path
) -> None:
    """The same scenario and command mode on the stub (lockstep) and on ArduPlane: the
    flown lengths (start to the goal's acceptance circle) within 15 %, the same modes up to
    the goal (AUTO first and last, GUIDED between, nothing else) and as many GUIDED
    episodes within one: where a hand-back falls depends on each airframe's turns, so one
    more episode on either is the avoidance's doing, not a difference of autopilot."""
    ap = fly_arduplane("roll")
    report, _ = _sim(tmp_path / "stub", "--command", "roll", "-q")
    stub_track = read_tlog_track(report["tlog"], load_scenario(SCENARIO).origin)
    stub = _judge(stub_track)
    assert stub.reached_goal and not stub.collided, stub
    ratio = ap.verdict.flown_length_m / stub.flown_length_m
    ap_modes = _modes_until_goal(ap.track, ap.verdict)
    stub_modes = _modes_until_goal(stub_track, stub)
    print(
        f"\nflown length: ArduPlane {ap.verdict.flown_length_m:.0f} m, stub"
        f" {stub.flown_length_m:.0f} m (ratio {ratio:.3f}); modes ArduPlane {ap_modes},"
        f" stub {stub_modes}; clearance ArduPlane {ap.verdict.min_clearance_m:.1f} m, stub"
        f" {stub.min_clearance_m:.1f} m"
    )
    assert abs(ratio - 1.0) <= 0.15, ratio
    for modes in (ap_modes, stub_modes):
        assert modes[0] == modes[-1] == "AUTO" and set(modes) == {"AUTO", "GUIDED"}, modes
    assert abs(ap_modes.count("GUIDED") - stub_modes.count("GUIDED")) <= 1, (ap_modes, stub_modes)
