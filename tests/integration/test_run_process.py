"""``gcs-guidance run`` as a real process beside ``gcs-sitl`` as a real process, watched by a
third ground station (pymavlink) on its own port, as an operator's MAVProxy would be."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink import mavutil

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop_processes(*procs: subprocess.Popen[bytes]) -> None:
    """SIGTERM each process still running, in order; kill one that ignores it for 10 s."""
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


def wait_mode(watch: mavutil.mavfile, mode: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == 1 and msg.custom_mode == mode:
            return True
    return False


def modes_seen(watch: mavutil.mavfile, seconds: float) -> set[int]:
    """Every custom mode the vehicle reports in its heartbeats for ``seconds``."""
    seen: set[int] = set()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcSystem() == 1:
            seen.add(int(msg.custom_mode))
    return seen


def test_sigterm_mid_avoidance_hands_the_vehicle_back(tmp_path: Path) -> None:
    svc_port, watch_port = free_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sitl = subprocess.Popen(
        [
            str(BIN / "gcs-sitl"),
            "--scenario",
            "flight-test",
            "--speedup",
            "4",
            "--out",
            f"udp:127.0.0.1:{svc_port}",
            "--out",
            f"udp:127.0.0.1:{watch_port}",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    guidance = subprocess.Popen(
        [
            str(BIN / "gcs-guidance"),
            "run",
            "--connect",
            f"udpin:127.0.0.1:{svc_port}",
            "--scenario",
            "flight-test",
            "--tlog",
            str(tmp_path),
            "--status-file",
            str(tmp_path / "status.json"),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    watch = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch_port}", source_system=250)
    try:
        assert wait_mode(watch, 15, 60.0), "the service never took the vehicle (GUIDED)"
        health = subprocess.run(
            [
                str(BIN / "gcs-guidance"),
                "health",
                "--status-file",
                str(tmp_path / "status.json"),
                "--require-link",
            ],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert health.returncode == 0, health.stdout
        guidance.send_signal(signal.SIGTERM)
        assert guidance.wait(timeout=20) == 0
        # Handed back: AUTO, with the mission's current item still the leg's waypoint.
        # A generous wait, not a window: on a loaded machine the watcher may first have to
        # read the backlog its socket gathered while the service shut down.
        assert wait_mode(watch, 10, 60.0), "vehicle not back in AUTO after SIGTERM"
        cur = watch.recv_match(type="MISSION_CURRENT", blocking=True, timeout=5)
        assert cur is not None and cur.seq >= 1
        # And it stays there: nothing takes it back to GUIDED once the service has exited
        # (15 s of wall time is 60 s of the vehicle's at speedup 4).
        modes = modes_seen(watch, 15.0)
        assert modes and modes <= {10}, modes
    finally:
        stop_processes(guidance, sitl)
        watch.close()
    log_text = guidance.stderr.read().decode() if guidance.stderr else ""
    assert "handing the vehicle back to AUTO" in log_text
    tlogs = list(tmp_path.glob("*.tlog"))
    assert len(tlogs) == 1 and tlogs[0].stat().st_size > 1000
    # The log closed cleanly: every record parses to the end.
    log = mavutil.mavlink_connection(str(tlogs[0]))
    n = 0
    while log.recv_match() is not None:
        n += 1
    assert n > 100
