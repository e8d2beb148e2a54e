"""Helpers for the SITL tests that use real sockets."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from typing import Any

from pymavlink import mavutil


def free_udp_port() -> int:
    """A UDP port nobody listens on right now (bind port 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Gcs:
    """A pymavlink ground station (mavutil is the client here, not part of the stub).

    Blocking: run its methods in a thread (``asyncio.to_thread``) while the SITL runs in
    the event loop.
    """

    def __init__(self, conn: str, sysid: int = 255) -> None:
        self.m = mavutil.mavlink_connection(
            conn, source_system=sysid, source_component=190, dialect="ardupilotmega"
        )

    def close(self) -> None:
        self.m.close()

    def wait(self, mtype: str | list[str], timeout: float = 10.0, cond: Any = None) -> Any:
        """The next message of ``mtype`` (matching ``cond(msg)``); AssertionError on timeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            assert left > 0, f"no {mtype} within {timeout} s"
            msg = self.m.recv_match(type=mtype, blocking=True, timeout=min(left, 0.5))
            if msg is not None and msg.get_srcSystem() == 1 and (cond is None or cond(msg)):
                return msg

    def heartbeat(self) -> None:
        self.m.mav.heartbeat_send(
            mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
        )

    def command(self, cmd: int, *params: float, timeout: float = 5.0) -> int:
        """COMMAND_LONG ``cmd``; returns the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.wait("COMMAND_ACK", timeout, cond=lambda a: a.command == cmd)
        return int(ack.result)

    def set_mode(self, mode: int) -> int:
        return self.command(
            mavutil.mavlink.MAV_CMD_DO_SET_MODE,
            mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            mode,
        )

    def set_interval(self, msg_id: int, hz: float) -> int:
        return self.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)


def sitl_process(*args: str) -> subprocess.Popen[str]:
    """``gcs-sitl`` (``python -m sitl``) as a child process, its output piped as text."""
    return subprocess.Popen(
        [sys.executable, "-m", "sitl", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
