"""The service against ArduPilot's own ArduPlane SITL, both real processes on real sockets.

ArduPlane is prepared as an operator would (mission, arm, AUTO: ``harness.ArduPlane``),
then ``gcs-guidance run --connect tcp:127.0.0.1:<SERIAL1>`` attaches as a subprocess. The
flight is judged from ArduPlane's own GLOBAL_POSITION_INT (on the harness's link) against
the scenario's true solids, and what the service sent from its own tlog. Every wait is on
ArduPlane's telemetry (mode, mission item, boot time); the wall-clock timeouts only turn a
hang into a failure, so a loaded machine makes these tests slower, not flaky.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from tests.arduplane.harness import (
    MODE_AUTO,
    MODE_FBWA,
    MODE_GUIDED,
    MODE_RTL,
    ArduPlane,
    Pacer,
    scenario_params,
)
from tests.arduplane.relay import TcpRelay
from tests.arduplane.service_log import ServiceLog, read_service_log
from virtual_obstacles.scenario import load_scenario

BIN = Path(sys.executable).parent
#: ArduPlane's --speedup while nothing is to be avoided (boot, take-off, lead-in) ...
SPEEDUP = 6.0
#: ... and the most it gets from the lead-in on, where the service plans in earnest; the
#: Pacer lowers it further whenever the service lags (harness.Pacer).
AVOID_SPEEDUP = 2.0
#: Wall-clock bound of one flight (a hang detector, not a timing window).
FLIGHT_TIMEOUT_S = 400.0


#: ArduPlane flies the scenario at the scenario's airspeed; WP_RADIUS as the stub's, so the
#: goal is passed close enough for the judge's 30 m acceptance circle.
def _params(scenario_name: str) -> dict[str, float]:
    return scenario_params(load_scenario(scenario_name))


@pytest.fixture
def flight_dir(tmp_path: Path) -> Path:
    return tmp_path


def start_service(
    ap: ArduPlane, workdir: Path, command: str, port: int | None = None
) -> subprocess.Popen[bytes]:
    """``gcs-guidance run`` attached to ArduPlane's SERIAL1 (or to ``port``, a relay)."""
    tlog_dir = workdir / "service-tlog"
    return subprocess.Popen(
        [
            str(BIN / "gcs-guidance"), "run",
            "--connect", f"tcp:127.0.0.1:{port or ap.service_port}",
            "--scenario", ap.scenario.name,
            "--command", command,
            "--tlog", str(tlog_dir),
            "--status-file", str(workdir / "status.json"),
        ],
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=(workdir / "service.log").open("wb"),
        stderr=subprocess.STDOUT,
    )  # fmt: skip


def stop_service(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10.0)
            return -9
    return int(proc.returncode)


def service_log(workdir: Path) -> ServiceLog:
    (tlog,) = (workdir / "service-tlog").glob("*.tlog")
    return read_service_log(tlog)


@pytest.fixture
def arduplane(arduplane_binary: Path, flight_dir: Path, request: pytest.FixtureRequest
              ) -> Iterator[ArduPlane]:  # fmt: skip
    name = request.param
    ap = ArduPlane(
        arduplane_binary, flight_dir, load_scenario(name), speedup=SPEEDUP, params=_params(name)
    )
    try:
        ap.start()
        yield ap
    finally:
        ap.close()


@dataclass
class Flight:
    service: subprocess.Popen[bytes]
    pacer: Pacer


@contextlib.contextmanager
def guided_flight(
    ap: ArduPlane, workdir: Path, command: str, port: int | None = None
) -> Iterator[Flight]:
    """ArduPlane in AUTO with the service attached (to ``port``, a relay, if given) and
    paced; the service is stopped (SIGTERM) on leaving unless the body did. Slows ArduPlane
    once it flies the lead-in."""
    ap.fly_mission()
    svc = start_service(ap, workdir, command, port)
    try:
        with Pacer(ap, workdir / "status.json", SPEEDUP) as pacer:
            ap.wait_for(
                lambda v: (v.mission_seq or 0) >= ap.start_seq,
                FLIGHT_TIMEOUT_S,
                "the lead-in point passed",
            )
            pacer.cap(AVOID_SPEEDUP)
            yield Flight(svc, pacer)
    finally:
        rc = stop_service(svc)
        log_text = (workdir / "service.log").read_text(errors="replace")
        assert rc == 0, log_text[-3000:]


def _mission_over(ap: ArduPlane) -> None:
    """Until ArduPlane has reached the goal item (it then goes to RTL by itself)."""
    last = ap.last_seq
    ap.wait_for(
        lambda v: last in v.reached or (v.mode == MODE_RTL and (v.mission_seq or 0) >= last),
        FLIGHT_TIMEOUT_S,
        f"end of the mission (item {last})",
    )


def _roll_tracking_error_deg(log: ServiceLog, guided: list[tuple[float, float]]) -> float:
    """Median |ArduPlane's roll 0.5 s after a roll command - the command| in GUIDED."""
    errors = []
    att = log.attitude
    j = 0
    for t, roll in log.roll_targets:
        if not any(a <= t <= b - 0.5 for a, b in guided):
            continue
        while j < len(att) and att[j][0] < t + 0.5:
            j += 1
        if j < len(att):
            errors.append(abs(math.degrees(att[j][1] - roll)))
    assert errors, "no roll command while in GUIDED"
    errors.sort()
    return errors[len(errors) // 2]


def _episodes(modes: list[tuple[float, int]], mode: int, end_s: float) -> list[tuple[float, float]]:
    out = []
    for i, (t, m) in enumerate(modes):
        if m == mode:
            out.append((t, modes[i + 1][0] if i + 1 < len(modes) else end_s))
    return out


@pytest.mark.parametrize("arduplane", ["flight-test"], indirect=True)
@pytest.mark.parametrize("command", ["roll", "waypoint"])
def test_flight_reaches_the_goal_with_every_command_accepted(
    arduplane: ArduPlane, flight_dir: Path, command: str
) -> None:
    ap = arduplane
    with guided_flight(ap, flight_dir, command) as flight:
        _mission_over(ap)
    pacer = flight.pacer
    verdict = ap.verdict()
    print(verdict)  # shown with -s: the clearance of a flight that passed
    assert verdict.reached_goal, verdict
    assert not verdict.collided, verdict
    assert verdict.min_clearance_m >= 5.0, verdict
    assert verdict.guided_episodes >= 1, "the service never took the vehicle"

    log = service_log(flight_dir)
    # Every command ACCEPTED, the stream rates included: the service reads SCHED_LOOP_RATE
    # before asking for fast streams, so it never asks ArduPlane for more than 40 Hz.
    assert log.rejected() == [], log.rejected()
    assert log.unanswered() == [], log.unanswered()
    sent = log.sent_counts()
    assert sent.get("MAV_CMD_DO_SET_MODE", 0) >= 2, sent
    assert sent.get("MAV_CMD_DO_SET_MISSION_CURRENT", 0) >= 1, sent
    if command == "waypoint":
        assert sent.get("MAV_CMD_DO_REPOSITION", 0) >= 1, sent
    else:
        assert log.roll_targets, "no SET_ATTITUDE_TARGET"

    # Streams: what ArduPlane granted, and what actually arrived (vehicle time).
    granted = log.granted_rates_hz()
    assert granted[mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] == pytest.approx(40.0)
    assert granted[mav.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(40.0)
    flying = [t for t, m in log.modes if m == MODE_GUIDED]
    t0, t1 = flying[0] - 5.0, flying[0] + 5.0
    assert log.position_rate_hz(t0, t1) >= 35.0

    # Modes confirmed by HEARTBEAT; each hand-back at the goal's item, in AUTO.
    end_s = log.modes[-1][0] + 1.0
    guided = _episodes(log.modes, MODE_GUIDED, end_s)
    assert guided and len(guided) == verdict.guided_episodes
    for _, back in guided[:-1] if log.modes[-1][1] == MODE_GUIDED else guided:
        after = [m for t, m in log.modes if t >= back]
        assert after and after[0] == MODE_AUTO, log.modes
        seq_then = [s for t, s in log.mission_seq if t <= back + 1.0]
        assert seq_then and seq_then[-1] == ap.last_seq, log.mission_seq
    for t, c, p in log.commands:
        if c == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            assert int(p[0]) == ap.last_seq, (t, p)
    if command == "roll":
        # GUIDED holds the roll commanded (ArduPlane's type_mask 198 reading), median error.
        assert _roll_tracking_error_deg(log, guided) <= 10.0
    print(
        f"\n{ap.scenario.name} [{command}] on ArduPlane: {verdict.to_json()}; sent {sent};"
        f" granted {granted}; service lag max {pacer.max_lag_seen_s:.2f} s, speedup"
        f" {min(s for _, _, s in pacer.history):g}..{max(s for _, _, s in pacer.history):g}"
    )


@pytest.mark.parametrize("arduplane", ["flight-test"], indirect=True)
def test_sigterm_mid_avoidance_leaves_arduplane_in_auto(
    arduplane: ArduPlane, flight_dir: Path
) -> None:
    ap = arduplane
    with guided_flight(ap, flight_dir, "roll") as flight:
        ap.wait_for(lambda v: v.mode == MODE_GUIDED, FLIGHT_TIMEOUT_S, "GUIDED (avoiding)")
        ap.wait_vehicle_s(2.0, FLIGHT_TIMEOUT_S)  # mid-avoidance, not at its first instant
        assert ap.view.mode == MODE_GUIDED
        assert stop_service(flight.service) == 0
    stopped_at = ap.view.time_boot_s
    ap.wait_for(
        lambda v: v.mode == MODE_AUTO and v.mission_seq == ap.last_seq,
        60.0,
        "AUTO at the goal's item after SIGTERM",
    )
    # Nothing takes it back: AUTO to the end of the mission (then ArduPlane's own RTL).
    _mission_over(ap)
    after = [m for t, m in ap.view.modes if t >= stopped_at]
    assert MODE_GUIDED not in after[1:], ap.view.modes
    assert set(after) <= {MODE_GUIDED, MODE_AUTO, MODE_RTL}, ap.view.modes
    log_text = (flight_dir / "service.log").read_text(errors="replace")
    assert "handing the vehicle back to AUTO" in log_text
    assert "vehicle back in AUTO at item" in log_text


#: ArduPlane modes a flight may be in while the service avoids, hands back, or is cut off:
#: with ArduPlane's default FS_GCS_ENABL 0 a silent ground station triggers no failsafe.
SERVICE_MODES = {MODE_GUIDED, MODE_AUTO, MODE_RTL}


@pytest.mark.parametrize("arduplane", ["flight-test"], indirect=True)
def test_a_5s_link_cut_mid_avoidance_is_survived(arduplane: ArduPlane, flight_dir: Path) -> None:
    """The link drops everything both ways for 5 s of ArduPlane's time while the service
    flies it in GUIDED. ArduPlane's own failsafe parameters decide what it does meanwhile
    (FS_GCS_ENABL 0, the default: nothing; GUIDED holds the last roll for its 3 s, then
    loiters); the service declares the link lost, stops commanding, and once the link is
    back takes up the avoidance again: the goal is reached with no collision."""
    ap = arduplane
    with (
        TcpRelay(ap.service_port) as relay,
        guided_flight(ap, flight_dir, "roll", port=relay.port) as flight,
    ):
        ap.wait_for(lambda v: v.mode == MODE_GUIDED, FLIGHT_TIMEOUT_S, "GUIDED (avoiding)")
        # At most real time during the cut, so that its 5 vehicle seconds outlast the
        # service's link timeout (3 wall seconds) on any machine.
        flight.pacer.cap(1.0)
        relay.cut(True)
        cut_at = ap.view.time_boot_s
        ap.wait_vehicle_s(5.0, FLIGHT_TIMEOUT_S)
        relay.cut(False)
        flight.pacer.cap(AVOID_SPEEDUP)
        assert relay.dropped_bytes > 0
        _mission_over(ap)
    verdict = ap.verdict()
    assert verdict.reached_goal, verdict
    assert not verdict.collided, verdict
    assert verdict.min_clearance_m >= 5.0, verdict
    assert {m for t, m in ap.view.modes if t >= cut_at} <= SERVICE_MODES, ap.view.modes
    log_text = (flight_dir / "service.log").read_text(errors="replace")
    assert "link lost" in log_text, log_text[-3000:]
    assert "link ok" in log_text.split("link lost", 1)[1], log_text[-3000:]
    print(f"\nlink cut at t={cut_at:.1f} s: {verdict.to_json()}; modes {ap.view.modes}")


#: What would take the vehicle from its pilot: mode changes and guidance commands.
_TAKING_COMMANDS = {mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_DO_REPOSITION,
                    mav.MAV_CMD_DO_SET_MISSION_CURRENT}  # fmt: skip


@pytest.mark.parametrize("arduplane", ["flight-test"], indirect=True)
def test_a_pilots_fbwa_is_never_overridden(arduplane: ArduPlane, flight_dir: Path) -> None:
    """Mid-avoidance the pilot (the harness, as a second ground station or an RC switch
    would) puts ArduPlane in FBWA. The service stops commanding: no mode change, no
    reposition, no roll command once it has seen FBWA; ArduPlane stays in FBWA for the
    10 s the pilot keeps it, and a SIGTERM then leaves it there (no hand-back to AUTO of a
    vehicle the pilot holds)."""
    ap = arduplane
    with guided_flight(ap, flight_dir, "roll") as flight:
        ap.wait_for(lambda v: v.mode == MODE_GUIDED, FLIGHT_TIMEOUT_S, "GUIDED (avoiding)")
        ap.wait_vehicle_s(1.0, FLIGHT_TIMEOUT_S)
        assert ap.set_mode(MODE_FBWA) == mav.MAV_RESULT_ACCEPTED
        ap.wait_for(lambda v: v.mode == MODE_FBWA, 60.0, "FBWA")
        fbwa_at = ap.view.time_boot_s
        ap.wait_vehicle_s(10.0, FLIGHT_TIMEOUT_S)
        assert stop_service(flight.service) == 0
        ap.wait_vehicle_s(2.0, FLIGHT_TIMEOUT_S)  # whatever the exit might have sent, landed
        assert ap.view.mode == MODE_FBWA
    assert [m for t, m in ap.view.modes if t >= fbwa_at] == [MODE_FBWA], ap.view.modes
    log = service_log(flight_dir)
    seen = next(t for t, m in log.modes if m == MODE_FBWA)  # the service's own view
    taking = [(t, c) for t, c, _ in log.commands if t >= seen and c in _TAKING_COMMANDS]
    assert taking == [], taking
    # Rolls already on their way when the FBWA heartbeat came in (ArduPlane ignores them
    # outside GUIDED) are let through for half a second of vehicle time.
    late_rolls = [t for t, _ in log.roll_targets if t > seen + 0.5]
    assert late_rolls == [], late_rolls
    log_text = (flight_dir / "service.log").read_text(errors="replace")
    assert "handing the vehicle back" not in log_text
