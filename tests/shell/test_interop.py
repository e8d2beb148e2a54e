"""Our links against real pymavlink peers: mavutil as the far end, and a mission download."""

from __future__ import annotations

import asyncio
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol import commands
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.mission import MissionDownloader
from gcs_guidance.shell.links import open_link
from tests.protocol.mission_vehicle import MissionResponder, UdpVehicle

pytestmark = pytest.mark.timeout(20)


async def test_udpin_link_with_mavutil_udpout_peer(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MAVLINK20", raising=False)  # mavutil sets it process-wide
    from pymavlink import mavutil

    async with open_link("udpin:127.0.0.1:0") as link:
        addr = link.local_address
        assert addr is not None
        vehicle = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{addr[1]}", source_system=1, source_component=1
        )
        try:
            vehicle.mav.heartbeat_send(
                mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 10, 4
            )
            rx = await asyncio.wait_for(link.recv(), 5.0)
            (hb,) = MavCodec().feed(rx.data)
            assert (hb.get_srcSystem(), hb.custom_mode) == (1, 10)
            # reply goes back to mavutil's socket (the last peer heard from)
            assert link.send(MavCodec().encode(commands.set_mode(1, 1, "GUIDED")))
            loop = asyncio.get_running_loop()
            end = loop.time() + 5.0
            got = None
            while got is None and loop.time() < end:
                got = vehicle.recv_match(type="COMMAND_LONG", blocking=False)
                if got is None:
                    await asyncio.sleep(0.01)
            assert got is not None
            assert (got.command, got.param2, got.get_srcSystem()) == (176, 15.0, 255)
        finally:
            vehicle.close()


async def test_mission_download_through_udpout_link() -> None:
    loop = asyncio.get_running_loop()
    responder = MissionResponder(drop={("MISSION_REQUEST_INT", 2)})
    vtrans, _ = await loop.create_datagram_endpoint(
        lambda: UdpVehicle(responder), local_addr=("127.0.0.1", 0), family=socket.AF_INET
    )
    port = vtrans.get_extra_info("sockname")[1]
    codec = MavCodec()
    dl = MissionDownloader(1, 1, timeout_s=0.2)
    try:
        async with open_link(f"udpout:127.0.0.1:{port}") as link:
            for m in dl.start(loop.time()):
                link.send(codec.encode(m))
            while not dl.done:
                deadline = dl.next_deadline_s
                assert deadline is not None
                try:
                    rx = await asyncio.wait_for(link.recv(), max(0.0, deadline - loop.time()))
                except TimeoutError:
                    out = dl.poll(loop.time())
                else:
                    out = [r for m in codec.feed(rx.data) for r in dl.on_message(m, loop.time())]
                for m in out:
                    link.send(codec.encode(m))
            for _ in range(100):
                if responder.acks:
                    break
                await asyncio.sleep(0.01)
    finally:
        vtrans.close()
    assert dl.succeeded, dl.error
    assert len(dl.items) == 4 and dl.stats.retries == 1
    assert responder.acks == [mavlink2.MAV_MISSION_ACCEPTED]
