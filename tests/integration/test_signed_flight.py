"""MAVLink 2 signing end to end: the closed loop flies signed; ``--require-signed`` ignores a
vehicle without the key."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.shell.cli import main
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from gcs_guidance.shell.signing import SigningOptions
from mavsign import passphrase_to_key, timestamp_10us
from virtual_obstacles.scenario import load_scenario

pytestmark = pytest.mark.timeout(240)

PASSPHRASE = "fleet-passphrase"
KEY = passphrase_to_key(PASSPHRASE)


def tlog_packets(path: Path) -> list[bytes]:
    """The raw packets of a tlog (8-byte timestamp, then one MAVLink 2 packet, repeated)."""
    data, out, i = path.read_bytes(), [], 0
    while i < len(data):
        pkt = data[i + 8 :]
        assert pkt[0] == 0xFD, "only MAVLink 2 is sent on a signed link"
        n = 12 + pkt[1] + (mav.MAVLINK_SIGNATURE_BLOCK_LEN if pkt[2] & 1 else 0)
        out.append(bytes(pkt[:n]))
        i += 8 + n
    return out


def test_closed_loop_flies_signed_in_lockstep(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n")
    report = tmp_path / "report.json"
    code = main(
        [
            "sim",
            "--scenario",
            "flight-test",
            "--signing-key-file",
            str(key_file),
            "--require-signed",
            "--tlog",
            str(tmp_path / "tlog"),
            "--report",
            str(report),
            "--quiet",
        ]
    )
    result = json.loads(report.read_text())
    assert code == 0, result
    assert result["reached_goal"] and result["collisions"] == 0
    # Avoidance happened, so signed commands were obeyed: GUIDED, then AUTO again.
    modes = [m for _, m in result["mode_changes"]]
    assert "GUIDED" in modes and modes[-1] == "AUTO"
    # Every packet either side sent is signed.
    (tlog,) = (tmp_path / "tlog").glob("*.tlog")
    packets = tlog_packets(tlog)
    assert len(packets) > 1000
    assert all(p[0] == 0xFD and p[2] & mav.MAVLINK_IFLAG_SIGNED for p in packets)
    sources = {p[5] for p in packets}
    assert sources == {1, 255}
    # Each end persisted its timestamp beside the key.
    for role in ("gcs", "vehicle"):
        stored = int((tmp_path / f"signing.key.{role}-timestamp").read_text())
        assert stored >= timestamp_10us(time.time()) - 600 * 100_000


class FakeVehicle:
    """A vehicle that is a UDP socket: heartbeats and positions, signed with ``key`` or not."""

    def __init__(self, service_port: int, key: bytes | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.addr = ("127.0.0.1", service_port)
        self.mav = mav.MAVLink(None, 1, 1)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = timestamp_10us(time.time())
        self.boot_ms = 0

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def beat(self) -> None:
        self.boot_ms += 100
        self.send(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_FIXED_WING,
                mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
                10,
                mav.MAV_STATE_ACTIVE,
                3,
            )
        )
        self.send(
            mav.MAVLink_global_position_int_message(
                self.boot_ms, 401447000, -1116660000, 1487000, 100000, 1500, 0, 0, 0
            )
        )

    def received(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(4096))
            except (TimeoutError, BlockingIOError):
                return out

    def close(self) -> None:
        self.sock.close()


async def _start(signing: SigningOptions) -> tuple[GuidanceService, asyncio.Event, Any, int]:
    port_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port_sock.bind(("127.0.0.1", 0))
    port = port_sock.getsockname()[1]
    port_sock.close()
    service = GuidanceService(
        ServiceConfig(
            connect=f"udpin:127.0.0.1:{port}",
            scenario=load_scenario("empty"),
            signing=signing,
        )
    )
    stop = asyncio.Event()
    task = asyncio.create_task(service.run(stop))
    while service.link is None:
        assert not task.done(), task
        await asyncio.sleep(0.01)
    return service, stop, task, port


async def _until(cond: Any, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


async def test_require_signed_ignores_a_vehicle_without_the_key(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="gcs_guidance.service")
    signing = SigningOptions(KEY, require_signed=True, timestamp_file=tmp_path / "ts")
    service, stop, task, port = await _start(signing)
    assert service.signing is not None
    session = service.signing
    rogue = FakeVehicle(port, key=None)
    genuine = FakeVehicle(port, key=KEY)
    try:
        for _ in range(10):
            rogue.beat()
        await _until(lambda: session.counts.unsigned_rejected >= 20, "20 rejections")
        assert not service.vehicle_view.found
        assert service.vehicle_view.state is None
        warnings = [r.getMessage() for r in caplog.records if "--require-signed" in r.getMessage()]
        assert warnings == [
            "ignoring unsigned MAVLink HEARTBEAT (--require-signed); further ones are only counted"
        ]
        # The same vehicle with the key is heard, and what the service says back is signed.
        genuine.beat()
        await _until(lambda: service.vehicle_view.found, "the signed vehicle")
        got: list[bytes] = []

        def replied() -> bool:
            got.extend(genuine.received())
            return bool(got)

        await _until(replied, "a reply")
        assert all(p[2] & mav.MAVLINK_IFLAG_SIGNED for p in got)
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
        rogue.close()
        genuine.close()
    assert (tmp_path / "ts").read_text().strip().isdigit()


async def test_without_require_signed_unsigned_telemetry_is_used_and_replies_are_signed(
    tmp_path: Path,
) -> None:
    signing = SigningOptions(KEY, timestamp_file=tmp_path / "ts")
    service, stop, task, port = await _start(signing)
    vehicle = FakeVehicle(port, key=None)
    try:
        vehicle.beat()
        await _until(lambda: service.vehicle_view.found, "the unsigned vehicle")
        got: list[bytes] = []

        def replied() -> bool:
            got.extend(vehicle.received())
            return bool(got)

        await _until(replied, "a reply")
        assert all(p[2] & mav.MAVLINK_IFLAG_SIGNED for p in got)
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
        vehicle.close()


def test_bad_key_file_and_lone_require_signed_exit_2(tmp_path: Path, capsys: Any) -> None:
    empty = tmp_path / "empty.key"
    empty.write_text("# nothing\n")
    base = ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty"]
    assert main([*base, "--signing-key-file", str(empty)]) == 2
    assert "empty.key: no key" in capsys.readouterr().err
    assert main([*base, "--require-signed"]) == 2
    assert "--require-signed needs --signing-key-file" in capsys.readouterr().err
