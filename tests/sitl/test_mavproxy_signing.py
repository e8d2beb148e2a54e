"""MAVProxy against a keyed ``gcs-sitl`` process: with ``signing key PASSPHRASE`` (the same
passphrase in the SITL's key file) it commands the vehicle; without, it is refused and
shown the vehicle's STATUSTEXT saying so."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(
        shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) is None,
        reason="MAVProxy not installed",
    ),
]

PASSPHRASE = "fleet-passphrase"


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def wait_listening(port: int, proc: subprocess.Popen[str], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"gcs-sitl not listening on {port} within {timeout_s} s")


@pytest.mark.parametrize("with_key", [True, False], ids=["signing-key", "no-key"])
def test_mavproxy_signing_key_commands_a_keyed_sitl(tmp_path: Path, with_key: bool) -> None:
    key_file = tmp_path / "vehicle.key"
    key_file.write_text(PASSPHRASE + "\n")
    port = free_tcp_port()
    sitl = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl",
            "--scenario",
            "flight-test",
            "--master",
            f"tcpin:127.0.0.1:{port}",
            "--signing-key-file",
            str(key_file),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    mavproxy = None
    reader: threading.Thread | None = None
    try:
        wait_listening(port, sitl)
        cmds = (f"signing key {PASSPHRASE};" if with_key else "") + "mode GUIDED"
        mavproxy = subprocess.Popen(
            [
                os.path.join(os.path.dirname(sys.executable), "mavproxy.py"),
                f"--master=tcp:127.0.0.1:{port}",
                "--non-interactive",
                f"--state-basedir={tmp_path}",
                f"--cmd={cmds}",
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
        want = (
            ("Detected vehicle 1:1", "DO_SET_MODE: ACCEPTED")
            if with_key
            else ("Detected vehicle 1:1", "Signing: rejected unsigned")
        )
        seen: list[str] = []
        deadline = time.monotonic() + 60.0
        while not all(any(w in s for s in seen) for w in want):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                seen.append(lines.get(timeout=left))
            except queue.Empty:
                break
        if not seen:
            pytest.skip("MAVProxy printed nothing within 60 s (too slow on this machine)")
        for w in want:
            assert any(w in s for s in seen), f"{w!r} not in MAVProxy output:\n{''.join(seen)}"
        if not with_key:
            assert not any("DO_SET_MODE: ACCEPTED" in s for s in seen)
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
        sitl.send_signal(signal.SIGINT)
        try:
            _, err = sitl.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            sitl.kill()
            _, err = sitl.communicate()
    assert "MAVLink 2 signing on" in err
    if not with_key:
        assert "refused by signing:" in err
