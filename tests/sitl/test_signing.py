"""A keyed SITL on real sockets: it obeys only signed packets, as ArduPilot does.

The legitimate ground station is pymavlink's own signing (``mavutil``'s ``setup_signing``, what
MAVProxy's ``signing key`` calls); the rogue is a bare UDP socket with an unkeyed pymavlink.
"""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from mavsign import passphrase_to_key, timestamp_10us
from mavsign.session import read_timestamp
from sitl import Mode, SitlConfig, SitlEndpoint

from .conftest import Gcs, free_udp_port

pytestmark = pytest.mark.timeout(120)

KEY = passphrase_to_key("fleet-passphrase")
GUIDED, AUTO = 15, 10


class RawStation:
    """A ground station that is only a UDP socket and a pymavlink packer (keyed or not)."""

    def __init__(self, vehicle_port: int, key: bytes | None = None, link_id: int = 7) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", vehicle_port)
        self.mav = mav.MAVLink(None, 255, 190)
        if key is not None:  # pymavlink's signing, set up as mavutil.setup_signing does
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = timestamp_10us(time.time())

    def pack(self, msg: Any) -> bytes:
        data: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def set_mode_message(self, mode: int) -> bytes:
        return self.pack(
            mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        )

    def do_set_mode(self, mode: int) -> bytes:
        return self.pack(
            mav.MAVLink_command_long_message(
                1,
                1,
                mav.MAV_CMD_DO_SET_MODE,
                0,
                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                mode,
                0,
                0,
                0,
                0,
                0,
            )
        )

    def close(self) -> None:
        self.sock.close()


def keyed_config(gcs_port: int, ts_file: Path | None = None, **kw: Any) -> SitlConfig:
    return SitlConfig(
        scenario="empty",
        outs=(f"udp:127.0.0.1:{gcs_port}",),
        master="udpin:127.0.0.1:0",
        speedup=2.0,
        signing_key=KEY,
        signing_timestamp_file=ts_file,
        **kw,
    )


async def test_rogue_station_without_the_key_is_ignored(tmp_path: Path) -> None:
    gcs_port = free_udp_port()
    async with SitlEndpoint(keyed_config(gcs_port, tmp_path / "ts")) as sitl:
        master = sitl.local_addresses["udpin:127.0.0.1:0"][1]
        gcs = Gcs(f"udpin:127.0.0.1:{gcs_port}")
        rogue = RawStation(master)
        try:
            await asyncio.to_thread(gcs.wait, "HEARTBEAT")
            # After the first MAVLink 2 packet: mavutil then replaces its MAVLink object
            # (and would drop the key); MAVProxy's 'signing key' also needs MAVLink 2 first.
            gcs.m.setup_signing(KEY, sign_outgoing=True)
            assert sitl.vehicle_state.mode is Mode.AUTO
            rogue.send(rogue.set_mode_message(GUIDED))
            rogue.send(rogue.do_set_mode(GUIDED))
            rogue.send(
                rogue.pack(
                    mav.MAVLink_command_long_message(
                        1, 1, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0, 0, 0
                    )
                )
            )
            # What a telemetry radio injects is taken unsigned (ArduPilot's accept list).
            rogue.send(rogue.pack(mav.MAVLink_radio_status_message(200, 190, 90, 40, 30, 0, 0)))
            assert sitl.signing is not None
            signing = sitl.signing
            await sitl.wait_for(
                lambda: sitl.stats.signing_rejected >= 3 and signing.counts.unsigned_accepted >= 1
            )
            assert sitl.vehicle_state.mode is Mode.AUTO
            assert signing.counts.unsigned_rejected == 3
            # The ground station with the key hears about it, once.
            text = await asyncio.to_thread(
                gcs.wait, "STATUSTEXT", 10.0, lambda m: m.text.startswith("Signing:")
            )
            assert text.text == "Signing: rejected unsigned SET_MODE"
            assert text.severity == mav.MAV_SEVERITY_WARNING
            # ... and, signed, it is obeyed.
            assert await asyncio.to_thread(gcs.set_mode, GUIDED) == mav.MAV_RESULT_ACCEPTED
            sitl = sitl  # mypy: drop the narrowing of sitl.vehicle_state.mode (mypy#17537)
            assert sitl.vehicle_state.mode is Mode.GUIDED
            rogue.send(rogue.do_set_mode(AUTO))
            await sitl.wait_for(lambda: sitl.stats.signing_rejected >= 4)
            assert sitl.vehicle_state.mode is Mode.GUIDED
        finally:
            gcs.close()
            rogue.close()


async def test_replayed_signed_packet_is_rejected(tmp_path: Path) -> None:
    gcs_port = free_udp_port()
    async with SitlEndpoint(keyed_config(gcs_port, tmp_path / "ts")) as sitl:
        master = sitl.local_addresses["udpin:127.0.0.1:0"][1]
        gcs = Gcs(f"udpin:127.0.0.1:{gcs_port}")
        keyed = RawStation(master, KEY)
        try:
            await asyncio.to_thread(gcs.wait, "HEARTBEAT")
            # After the first MAVLink 2 packet: mavutil then replaces its MAVLink object
            # (and would drop the key); MAVProxy's 'signing key' also needs MAVLink 2 first.
            gcs.m.setup_signing(KEY, sign_outgoing=True)
            captured = keyed.do_set_mode(GUIDED)  # what an eavesdropper records
            keyed.send(captured)
            await sitl.wait_for(lambda: sitl.vehicle_state.mode is Mode.GUIDED)
            assert await asyncio.to_thread(gcs.set_mode, AUTO) == mav.MAV_RESULT_ACCEPTED
            assert sitl.vehicle_state.mode is Mode.AUTO
            keyed.send(captured)  # replayed on the same link ...
            assert sitl.signing is not None
            signing = sitl.signing
            await sitl.wait_for(lambda: signing.counts.replayed >= 1)
            assert sitl.vehicle_state.mode is Mode.AUTO
            # ... and on the other link (the stream table is shared, as ArduPilot's).
            other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                vehicle_out = sitl.local_addresses[f"udp:127.0.0.1:{gcs_port}"]
                other.sendto(captured, vehicle_out)
                await sitl.wait_for(lambda: signing.counts.replayed >= 2)
            finally:
                other.close()
            assert sitl.vehicle_state.mode is Mode.AUTO
        finally:
            gcs.close()
            keyed.close()


async def test_replay_across_a_restart_is_rejected_thanks_to_the_stored_timestamp(
    tmp_path: Path,
) -> None:
    ts_file = tmp_path / "key.vehicle-timestamp"
    gcs_port = free_udp_port()
    async with SitlEndpoint(keyed_config(gcs_port, ts_file)) as sitl:
        master = sitl.local_addresses["udpin:127.0.0.1:0"][1]
        keyed = RawStation(master, KEY)
        try:
            captured = keyed.do_set_mode(GUIDED)
            keyed.send(captured)
            await sitl.wait_for(lambda: sitl.vehicle_state.mode is Mode.GUIDED)
            # The vehicle answers (ACK, telemetry): its timestamp passes the packet's.
            await sitl.wait_for(lambda: sitl.stats.packets_out > 10)
        finally:
            keyed.close()
    stored = read_timestamp(ts_file)
    assert stored > int.from_bytes(captured[-12:-6], "little")
    async with SitlEndpoint(keyed_config(gcs_port, ts_file)) as sitl:
        master = sitl.local_addresses["udpin:127.0.0.1:0"][1]
        replayer = RawStation(master)
        fresh = RawStation(master, KEY, link_id=8)
        try:
            replayer.send(captured)
            assert sitl.signing is not None
            signing = sitl.signing
            await sitl.wait_for(lambda: signing.counts.replayed >= 1)
            assert sitl.vehicle_state.mode is Mode.AUTO
            fresh.send(fresh.do_set_mode(GUIDED))  # a key holder, now: obeyed
            await sitl.wait_for(lambda: sitl.vehicle_state.mode is Mode.GUIDED)
        finally:
            replayer.close()
            fresh.close()
    assert read_timestamp(ts_file) > stored


async def test_unkeyed_sitl_accepts_signed_and_unsigned() -> None:
    config = SitlConfig(scenario="empty", master="udpin:127.0.0.1:0", speedup=2.0)
    async with SitlEndpoint(config) as sitl:
        master = sitl.local_addresses["udpin:127.0.0.1:0"][1]
        plain, keyed = RawStation(master), RawStation(master, KEY)
        try:
            keyed.send(keyed.do_set_mode(GUIDED))
            await sitl.wait_for(lambda: sitl.vehicle_state.mode is Mode.GUIDED)
            plain.send(plain.do_set_mode(AUTO))
            await sitl.wait_for(lambda: sitl.vehicle_state.mode is Mode.AUTO)
        finally:
            plain.close()
            keyed.close()


def test_config_refuses_a_short_key() -> None:
    from sitl import SitlConfigError

    with pytest.raises(SitlConfigError, match="signing_key: must be 32 bytes"):
        SitlConfig(signing_key=b"short")
