from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol import commands
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.shell.tlog import TlogWriter, tlog_path

T0_US = 1_765_526_400_000_000  # 2025-12-12T08:00:00Z


def write_sample(path: Path) -> list[bytes]:
    """Two received vehicle messages and two sent commands, as the service would log them."""
    vehicle, gcs, rx = MavCodec(1, 1), MavCodec(255, 190), MavCodec()
    hb = vehicle.encode(
        mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0x81, 10, 4, 3
        )
    )
    att = vehicle.encode(mavlink2.MAVLink_attitude_message(1000, 0.1, 0.0, 1.0, 0, 0, 0))
    mode = gcs.encode(commands.set_mode(1, 1, "GUIDED"))
    roll = gcs.encode(commands.roll_target(1, 1, 0.35))
    with TlogWriter(path, flush_interval_s=3600.0) as log:
        # received data goes in as decoded messages' original bytes
        for i, m in enumerate(rx.feed(hb + att)):
            assert log.write_message(m, T0_US + i * 100_000)
        assert log.write(mode, T0_US + 200_000)
        assert log.write(roll, T0_US + 300_000)
    return [hb, att, mode, roll]


def test_file_layout(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    packets = write_sample(path)
    raw = path.read_bytes()
    expected = b"".join(struct.pack(">Q", T0_US + i * 100_000) + p for i, p in enumerate(packets))
    assert raw == expected


def test_reads_back_with_mavutil(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # mavutil may set MAVLINK20 process-wide on reading MAVLink 2: undo it after the test.
    monkeypatch.delenv("MAVLINK20", raising=False)
    from pymavlink import mavutil

    path = tmp_path / "run.tlog"
    write_sample(path)
    mlog = mavutil.mavlink_connection(str(path))
    got = []
    while (m := mlog.recv_match()) is not None:
        got.append((m.get_type(), round(m._timestamp * 1e6)))
    mlog.close()
    assert got == [
        ("HEARTBEAT", T0_US),
        ("ATTITUDE", T0_US + 100_000),
        ("COMMAND_LONG", T0_US + 200_000),
        ("SET_ATTITUDE_TARGET", T0_US + 300_000),
    ]


@pytest.mark.timeout(60)
def test_mavlogdump_shows_messages(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    write_sample(path)
    script = Path(sys.executable).parent / "mavlogdump.py"
    assert script.exists(), script
    out = subprocess.run(
        [sys.executable, str(script), str(path)],
        capture_output=True,
        text=True,
        timeout=50,
        check=True,
    ).stdout
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 4, out
    assert "HEARTBEAT" in lines[0] and "custom_mode : 10" in lines[0]
    assert "ATTITUDE" in lines[1]
    assert "COMMAND_LONG" in lines[2] and "command : 176" in lines[2]
    assert "SET_ATTITUDE_TARGET" in lines[3] and "type_mask : 198" in lines[3]
    assert lines[0].startswith("2025-12-12 ")


def test_close_flushes_and_is_idempotent(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "x.tlog"
    log = TlogWriter(path, flush_interval_s=3600.0)
    assert log.write(b"\xfd" + bytes(11), 1)
    log.close()
    log.close()
    assert path.stat().st_size == 8 + 12
    assert log.write(b"late") is False and log.dropped_after_close == 1
    assert log.closed


def test_explicit_flush_makes_data_visible(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    with TlogWriter(path, flush_interval_s=3600.0) as log:
        log.write(b"abc", 5)
        log.flush()
        assert path.read_bytes() == struct.pack(">Q", 5) + b"abc"


def test_default_timestamp_is_wall_clock_us(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    with TlogWriter(path) as log:
        log.write(b"a")
    (ts,) = struct.unpack(">Q", path.read_bytes()[:8])
    assert ts > T0_US  # written after this test was authored; micro-, not milliseconds
    assert ts < 10 * T0_US


def test_append_mode(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    with TlogWriter(path) as log:
        log.write(b"a", 1)
    with TlogWriter(path, append=True) as log:
        log.write(b"b", 2)
    assert path.read_bytes() == struct.pack(">Q", 1) + b"a" + struct.pack(">Q", 2) + b"b"


def test_unwritable_path_is_config_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="cannot open for writing"):
        TlogWriter(blocker / "x.tlog")


def test_tlog_path(tmp_path: Path) -> None:
    p1 = tlog_path(tmp_path, 1_765_526_400.0)
    assert p1.name == "gcs-20251212T080000Z.tlog"
    p1.write_bytes(b"")
    assert tlog_path(tmp_path, 1_765_526_400.0).name == "gcs-20251212T080000Z-1.tlog"
