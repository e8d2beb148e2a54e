"""The ``gcs-sitl`` command line as a process; MAVProxy accepting it as a vehicle."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from .conftest import Gcs, free_udp_port, sitl_process

pytestmark = pytest.mark.timeout(90)


def free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_runs_until_signalled_and_stops_cleanly(sig: signal.Signals) -> None:
    port = free_udp_port()
    gcs = Gcs(f"udpin:127.0.0.1:{port}")
    proc = sitl_process("--scenario", "flight-test", "--out", f"udp:127.0.0.1:{port}")
    try:
        hb = gcs.wait("HEARTBEAT", timeout=20.0)
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=10)
    finally:
        gcs.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "collisions: none" in err
    assert "Traceback" not in err


def test_duration_and_speedup_end_the_run() -> None:
    proc = sitl_process("--scenario", "flight-test", "--speedup", "max", "--duration", "60")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "collisions: C@" in err  # the straight line of the flight test crosses obstacle C


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "no-such-scenario"], "no-such-scenario"),
        (["--out", "udp:nowhere"], "--out"),
        (["--param", "ROLL_LIMIT_DEG=500"], "ROLL_LIMIT_DEG"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(args: list[str], message: str) -> None:
    proc = sitl_process(*args)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 2
    assert message in err
    assert "Traceback" not in err


@pytest.mark.skipif(
    shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) is None,
    reason="MAVProxy not installed",
)
def test_mavproxy_accepts_it_as_a_vehicle(tmp_path: Path) -> None:
    port = free_tcp_port()
    proc = sitl_process("--scenario", "flight-test", "--master", f"tcpin:127.0.0.1:{port}")
    mavproxy = None
    reader: threading.Thread | None = None
    try:
        time.sleep(1.0)  # let the SITL listen
        mavproxy = subprocess.Popen(
            [
                os.path.join(os.path.dirname(sys.executable), "mavproxy.py"),
                f"--master=tcp:127.0.0.1:{port}",
                "--non-interactive",
                f"--state-basedir={tmp_path}",
                "--cmd=mode GUIDED",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            cwd=tmp_path,
        )
        assert mavproxy.stdout is not None
        lines: queue.Queue[str] = queue.Queue()
        stdout = mavproxy.stdout

        def read() -> None:
            for line in stdout:
                lines.put(line)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        seen: list[str] = []
        want = ("Detected vehicle 1:1", "Mode AUTO", "DO_SET_MODE: ACCEPTED")
        deadline = time.monotonic() + 40.0
        while not all(any(w in s for s in seen) for w in want):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                seen.append(lines.get(timeout=left))
            except queue.Empty:
                break
        if not seen:
            pytest.skip("MAVProxy printed nothing within 40 s (too slow on this machine)")
        for w in want:
            assert any(w in s for s in seen), f"{w!r} not in MAVProxy output:\n{''.join(seen)}"
    finally:
        if mavproxy is not None:
            mavproxy.kill()
            # The reader owns the pipe: it ends at EOF once MAVProxy is gone; closing the
            # pipe under it (communicate()) raised "I/O operation on closed file" in it.
            if reader is not None:
                reader.join(timeout=30.0)
            else:
                mavproxy.communicate()
            mavproxy.wait()
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
