"""One ``gcs-guidance run --target-system all`` guiding two of ArduPilot's own ArduPlane SITLs
behind MAVProxy (issue 14: the fleet against the real autopilot).

Two ArduPlane processes, ``-I0`` and ``-I1`` (or free instances, when a developer's own
SITL holds those ports), each from its own empty directory, sysids 1 and 2 (``--sysid``).
The harness (``gcs_guidance.shell.arduplane.ArduPlane``) takes each one's SERIAL0, as in
the one-vehicle tests: it arms them and puts them in AUTO, and records each one's own
telemetry for the judge. MAVProxy joins their SERIAL1 ports (5762, 5772) onto one UDP
link, as in front of several autopilots in the field, and one fleet service listens there.

Both vehicles share the home (the scenario's origin, so the harness's runway heading is
the one checked clear of obstacles) and take off alike, but vehicle 2 flies its mission
50 m to the right of vehicle 1's (south: flight-test flies east), straight at obstacle B
while vehicle 1 meets C: one world, one scenario for the service, two different
avoidances. The SITLs do not see each other, so the shared runway is no collision.

Every wait is on the vehicles' own telemetry (mission item, mode) or on a process's
output, bounded by generous wall-clock timeouts that only turn a hang into a failure; each
ArduPlane is paced by its own vehicle's lag in the service (``Pacer``), so a loaded
machine makes the flights slower, not wrong.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.shell.fleet_sim import shifted_scenario
from gcs_guidance.shell.sim import free_udp_port
from sitl.core.setup import load_setup, spread_direction_ne
from tests.arduplane.harness import (
    MODE_AUTO,
    MODE_GUIDED,
    MODE_RTL,
    ArduPlane,
    Pacer,
    PlaneView,
    scenario_params,
)
from virtual_obstacles.scenario import Scenario, load_scenario

BIN = Path(sys.executable).parent
SCENARIO = "flight-test"
#: Vehicle k's mission is k x this (m) to the right of the scenario's first leg.
SPACING_M = 50.0
#: Sysid -> the ``-I N`` asked for (ports 5760 + 10 N ...).
INSTANCES = {1: 0, 2: 1}
#: ArduPlane's --speedup while nothing is to be avoided (boot, take-off, lead-in) ...
SPEEDUP = 4.0
#: ... and the most it gets from the lead-in on; each vehicle's Pacer lowers it further
#: whenever the service lags behind that vehicle.
AVOID_SPEEDUP = 1.5
#: Wall-clock bounds (hang detectors, not timing windows).
START_TIMEOUT_S = 120.0
FLIGHT_TIMEOUT_S = 1500.0
#: The service's MAVLink ids (``run``'s defaults, --sysid and the component).
SERVICE_ID = (255, 190)


@pytest.fixture(scope="session")
def mavproxy_script() -> Path:
    found = shutil.which("mavproxy.py", path=str(BIN))
    if found is None:
        pytest.skip(f"no mavproxy.py in {BIN}: install the test extra (its MAVProxy package)")
    return Path(found)


def fleet_scenarios() -> dict[int, Scenario]:
    base = load_scenario(SCENARIO)
    u_n, u_e = spread_direction_ne(load_setup(SCENARIO))
    return {
        sysid: shifted_scenario(base, (k * SPACING_M * u_n, k * SPACING_M * u_e))
        for k, sysid in enumerate(sorted(INSTANCES))
    }


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> int:
    """SIGTERM, then SIGKILL if it is still running after ``timeout_s``; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10.0)
            return -9
    return int(proc.returncode)


def tail(path: Path, chars: int = 3000) -> str:
    with contextlib.suppress(OSError):
        return path.read_text(errors="replace")[-chars:]
    return ""


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a running process (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Fleet:
    """The running processes of the test, for waits that fail as soon as one has died."""

    workdir: Path
    aps: dict[int, ArduPlane]
    procs: dict[str, tuple[subprocess.Popen[bytes], Path]] = field(default_factory=dict)

    def check_alive(self) -> None:
        for name, (proc, log) in self.procs.items():
            if proc.poll() is not None:
                raise AssertionError(f"{name} exited ({proc.returncode}):\n{tail(log)}")
        for sysid, ap in self.aps.items():
            if ap.proc is not None and ap.proc.poll() is not None:
                raise AssertionError(f"ArduPlane sys{sysid} exited ({ap.proc.returncode})")

    def wait_each(
        self,
        predicate: Callable[[ArduPlane, PlaneView], bool],
        what: str,
        timeout_s: float,
        on_true: Callable[[int], None] | None = None,
    ) -> None:
        """Until ``predicate`` has held for every vehicle (``on_true(sysid)`` as each first
        does); AssertionError after ``timeout_s`` or as soon as a process has died."""
        pending = set(self.aps)
        deadline = time.monotonic() + timeout_s
        while pending:
            for sysid in sorted(pending):
                ap = self.aps[sysid]
                with ap._lock:
                    done = predicate(ap, ap.view)
                if done:
                    pending.discard(sysid)
                    if on_true is not None:
                        on_true(sysid)
            if not pending:
                return
            self.check_alive()
            if time.monotonic() > deadline:
                views = {s: (self.aps[s].view.mode, self.aps[s].view.mission_seq) for s in pending}
                raise AssertionError(
                    f"no {what} within {timeout_s:.0f} s for sys{sorted(pending)} (mode, item:"
                    f" {views}); service log:\n{tail(self.workdir / 'service.log')}"
                )
            time.sleep(0.2)


def wait_for_text(
    log: Path, texts: list[str], proc: subprocess.Popen[bytes], timeout_s: float
) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(t in tail(log, 10**6) for t in texts):
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before {texts}:\n{tail(log)}")
        if time.monotonic() > deadline:
            raise AssertionError(f"not all of {texts} within {timeout_s:.0f} s:\n{tail(log)}")
        time.sleep(0.2)


def mavproxy_command(
    script: Path, master_ports: list[int], out_port: int, workdir: Path
) -> list[str]:
    """MAVProxy as the router in front of the autopilots (the README's command).

    ``--streamrate=-1``: MAVProxy otherwise sends every vehicle REQUEST_DATA_STREAM (all
    streams, 4 Hz) every 15 s, and ArduPilot then resets that link's message intervals,
    the service's 40 Hz SET_MESSAGE_INTERVAL included."""
    return [
        str(script),
        *(f"--master=tcp:127.0.0.1:{port}" for port in master_ports),
        f"--out=udp:127.0.0.1:{out_port}",
        "--streamrate=-1",
        "--daemon",
        "--non-interactive",
        f"--state-basedir={workdir}",
    ]


def service_command(port: int, workdir: Path) -> list[str]:
    return [
        str(BIN / "gcs-guidance"), "run",
        "--connect", f"udpin:127.0.0.1:{port}",
        "--scenario", SCENARIO,
        "--target-system", "all",
        "--tlog", str(workdir / "tlog"),
        "--status-file", str(workdir / "status.json"),
    ]  # fmt: skip


@dataclass
class VehicleTlog:
    """One vehicle's tlog of the fleet service (``DIR/sys<N>/``), decoded."""

    #: (srcSystem, srcComponent) of every packet.
    sources: set[tuple[int, int]] = field(default_factory=set)
    #: (type, target_system) of every packet that names a target, by its sender.
    targeted: dict[tuple[int, int], list[tuple[str, int]]] = field(default_factory=dict)
    #: (MAV_CMD, param1, param2) of every COMMAND_LONG/INT the service sent.
    commands: list[tuple[int, float, float]] = field(default_factory=list)
    #: MAV_CMD -> the results of the vehicle's COMMAND_ACKs to the service.
    acks: dict[int, list[int]] = field(default_factory=dict)
    roll_targets: int = 0
    #: The vehicle's mode (custom_mode) at each change, from its HEARTBEAT.
    modes: list[int] = field(default_factory=list)
    #: time_boot_ms of each of the vehicle's GLOBAL_POSITION_INT.
    position_ms: list[int] = field(default_factory=list)

    def position_rate_hz(self, skip_s: float) -> float:
        """GLOBAL_POSITION_INT per second of vehicle time, after the first ``skip_s``."""
        first = self.position_ms[0] + skip_s * 1000.0
        kept = [ms for ms in self.position_ms if ms >= first]
        return 1000.0 * (len(kept) - 1) / (kept[-1] - kept[0]) if len(kept) > 1 else 0.0


def read_vehicle_tlog(path: Path, sysid: int) -> VehicleTlog:
    out = VehicleTlog()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (msg := conn.recv_match()) is not None:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            out.sources.add(src)
            target = getattr(msg, "target_system", None)
            if target is not None:
                out.targeted.setdefault(src, []).append((kind, int(target)))
            if src == SERVICE_ID:
                if kind in ("COMMAND_LONG", "COMMAND_INT"):
                    out.commands.append((int(msg.command), msg.param1, msg.param2))
                elif kind == "SET_ATTITUDE_TARGET":
                    out.roll_targets += 1
            elif src[0] == sysid:
                if kind == "COMMAND_ACK" and msg.target_component == SERVICE_ID[1]:
                    out.acks.setdefault(int(msg.command), []).append(int(msg.result))
                elif kind == "HEARTBEAT" and src[1] == 1 and out.modes[-1:] != [msg.custom_mode]:
                    out.modes.append(int(msg.custom_mode))
                elif kind == "GLOBAL_POSITION_INT":
                    out.position_ms.append(int(msg.time_boot_ms))
    finally:
        conn.close()
    return out


def status_file(workdir: Path, sysid: int) -> Path:
    """Vehicle ``sysid``'s status file beside ``--status-file DIR/status.json``."""
    return workdir / f"status-sys{sysid}.json"


def wait_for_status(fleet: Fleet, sysid: int) -> dict[str, Any]:
    """Vehicle ``sysid``'s status file once it holds that vehicle's telemetry."""
    path = status_file(fleet.workdir, sysid)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        with contextlib.suppress(OSError, ValueError):
            status: dict[str, Any] = json.loads(path.read_text())
            if status.get("time_boot_s") is not None:
                return status
        fleet.check_alive()
        if time.monotonic() > deadline:
            raise AssertionError(f"no telemetry in {path} within {START_TIMEOUT_S:.0f} s")
        time.sleep(0.2)


def miss_m(ap: ArduPlane, status: dict[str, Any]) -> float:
    """Horizontal distance (m) between the position in a status file and where ``ap`` was
    (by its own GLOBAL_POSITION_INT) at the status's vehicle time."""
    track = ap.track(since_s=0.0)
    i = int(np.argmin(np.abs(track.time_s - float(status["time_boot_s"]))))
    d_n, d_e = np.asarray(status["pos_ned_m"][:2]) - track.pos_ned[i, :2]
    return math.hypot(float(d_n), float(d_e))


def handed_back(modes: list[tuple[float, int]]) -> bool:
    """At least one GUIDED episode, and AUTO right after each one that ended."""
    seq = [m for _, m in modes]
    ends = [seq[i + 1] for i, m in enumerate(seq[:-1]) if m == MODE_GUIDED]
    return MODE_GUIDED in seq and bool(ends) and all(m == MODE_AUTO for m in ends)


def mission_over(ap: ArduPlane, v: PlaneView) -> bool:
    """ArduPlane has reached the goal's item (it then goes to RTL by itself)."""
    last = ap.last_seq
    return last in v.reached or (v.mode == MODE_RTL and (v.mission_seq or 0) >= last)


@contextlib.contextmanager
def running(
    proc: subprocess.Popen[bytes], log: Path, fleet: Fleet, name: str
) -> Iterator[subprocess.Popen[bytes]]:
    fleet.procs[name] = (proc, log)
    try:
        yield proc
    finally:
        stop_process(proc)


@pytest.mark.timeout(2 * FLIGHT_TIMEOUT_S)
def test_one_service_guides_two_arduplanes_behind_mavproxy(
    arduplane_binary: Path, mavproxy_script: Path, tmp_path: Path
) -> None:
    scenarios = fleet_scenarios()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    started_s = time.monotonic()
    with contextlib.ExitStack() as stack:
        aps: dict[int, ArduPlane] = {}
        for sysid, instance in sorted(INSTANCES.items()):
            sc = scenarios[sysid]
            ap = ArduPlane(
                arduplane_binary,
                tmp_path / f"arduplane-sys{sysid}",
                sc,
                speedup=SPEEDUP,
                params=scenario_params(sc),
                instance=instance,
                sysid=sysid,
            )
            stack.callback(ap.close)
            ap.start()
            aps[sysid] = ap
        fleet = Fleet(tmp_path, aps)
        port = free_udp_port()
        mp_log = tmp_path / "mavproxy.log"
        masters = [aps[s].service_port for s in sorted(aps)]
        mavproxy = stack.enter_context(
            running(
                subprocess.Popen(
                    mavproxy_command(mavproxy_script, masters, port, tmp_path),
                    cwd=tmp_path,
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=mp_log.open("wb"),
                    stderr=subprocess.STDOUT,
                ),
                mp_log,
                fleet,
                "MAVProxy",
            )
        )
        # Each autopilot on its own MAVProxy link (link k is the k-th --master).
        detected = [f"Detected vehicle {s}:1 on link {k}" for k, s in enumerate(sorted(aps))]
        wait_for_text(mp_log, detected, mavproxy, START_TIMEOUT_S)

        for ap in aps.values():
            ap.fly_mission()
        svc_log = tmp_path / "service.log"
        service = stack.enter_context(
            running(
                subprocess.Popen(
                    service_command(port, tmp_path),
                    env=env,
                    stdout=svc_log.open("wb"),
                    stderr=subprocess.STDOUT,
                ),
                svc_log,
                fleet,
                "gcs-guidance run",
            )
        )
        flying_from = time.monotonic()
        cpu_from = {name: cpu_s(pid) for name, pid in _pids(aps, mavproxy, service).items()}
        with contextlib.ExitStack() as pacing:
            pacers = {
                s: pacing.enter_context(Pacer(ap, status_file(tmp_path, s), SPEEDUP))
                for s, ap in aps.items()
            }
            fleet.wait_each(
                lambda ap, v: (v.mission_seq or 0) >= ap.start_seq,
                "lead-in point passed",
                FLIGHT_TIMEOUT_S,
                on_true=lambda s: pacers[s].cap(AVOID_SPEEDUP),
            )
            status = {s: wait_for_status(fleet, s) for s in aps}
            fleet.wait_each(mission_over, "end of the mission", FLIGHT_TIMEOUT_S)
            wall_s = time.monotonic() - flying_from
            cpu = {
                name: (after - before) / wall_s
                for name, pid in _pids(aps, mavproxy, service).items()
                if (before := cpu_from.get(name)) is not None and (after := cpu_s(pid)) is not None
            }
            del fleet.procs["gcs-guidance run"]
            assert stop_process(service) == 0, tail(svc_log)
        verdicts = {s: ap.verdict() for s, ap in aps.items()}
        modes = {s: list(ap.view.modes) for s, ap in aps.items()}
        instances = {s: ap.instance for s, ap in aps.items()}
        status_miss_m = {s: miss_m(ap, status[s]) for s, ap in aps.items()}

    log_text = svc_log.read_text(errors="replace")
    # The fleet adopted both autopilots, and nothing else (MAVProxy, the harness).
    for sysid in aps:
        assert f"guiding vehicle sysid {sysid} " in log_text, log_text[-3000:]
    assert sorted(p.name for p in (tmp_path / "tlog").iterdir()) == ["sys1", "sys2"]

    rates: dict[int, float] = {}
    for sysid in aps:
        v = verdicts[sysid]
        # ArduPlane's own telemetry (the harness's SERIAL0): taken to GUIDED, back to AUTO.
        assert handed_back(modes[sysid]), (sysid, modes[sysid])
        assert v.guided_episodes >= 1, (sysid, v)
        assert v.reached_goal, (sysid, v)
        assert not v.collided, (sysid, v)

        # The service's own record of this vehicle: only its packets and the service's,
        # every command from the service's ids to this vehicle alone.
        (tlog_file,) = (tmp_path / "tlog" / f"sys{sysid}").glob("*.tlog")
        tlog = read_vehicle_tlog(tlog_file, sysid)
        assert {s for s, _ in tlog.sources} == {sysid, SERVICE_ID[0]}, tlog.sources
        assert SERVICE_ID in tlog.sources
        sent = tlog.targeted.get(SERVICE_ID, [])
        assert sent, "the service sent this vehicle nothing"
        assert {t for _, t in sent} == {sysid}, sorted(set(sent))
        assert tlog.roll_targets > 0, "no SET_ATTITUDE_TARGET"
        set_modes = [int(p2) for c, _, p2 in tlog.commands if c == mav.MAV_CMD_DO_SET_MODE]
        assert MODE_GUIDED in set_modes and MODE_AUTO in set_modes, set_modes
        for command in (mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_DO_SET_MISSION_CURRENT):
            results = tlog.acks.get(command, [])
            assert results and set(results) == {mav.MAV_RESULT_ACCEPTED}, (command, results)
        assert MODE_GUIDED in tlog.modes and MODE_AUTO in tlog.modes, tlog.modes
        # The 40 Hz the service asked for held all flight: MAVProxy (--streamrate=-1) left
        # the rates alone (it would have reset them to 4 Hz within 15 s).
        rates[sysid] = tlog.position_rate_hz(skip_s=5.0)
        assert rates[sysid] >= 20.0, rates

        # Its status file, beside --status-file, fed by its own vehicle's telemetry: the
        # position it showed after the lead-in is where this ArduPlane was at that time of
        # its own (by its SERIAL0 telemetry), 50 m or more from the other vehicle's line.
        assert status_miss_m[sysid] < 10.0, (sysid, status_miss_m, status[sysid])
        assert status_file(tmp_path, sysid).is_file()

    lines = [
        f"sys{s} (-I{instances[s]}): {verdicts[s].to_json()}; modes {[m for _, m in modes[s]]};"
        f" positions at the service {rates[s]:.1f} Hz;"
        f" service lag max {p.max_lag_seen_s:.2f} s, speedup"
        f" {p.speedup_range[0]:.2f}..{p.speedup_range[1]:.2f}"
        for s, p in pacers.items()
    ]
    cpu_text = ", ".join(f"{name} {100 * c:.0f}%" for name, c in cpu.items())
    print(
        "\n" + "\n".join(lines) + f"\nCPU over the flights ({wall_s:.0f} s): {cpu_text};"
        f" test {time.monotonic() - started_s:.0f} s; load {os.getloadavg()}"
    )


def _pids(
    aps: dict[int, ArduPlane], mavproxy: subprocess.Popen[bytes], service: subprocess.Popen[bytes]
) -> dict[str, int]:
    pids = {f"arduplane sys{s}": ap.proc.pid for s, ap in aps.items() if ap.proc is not None}
    return {**pids, "MAVProxy": mavproxy.pid, "service": service.pid, "test": os.getpid()}
