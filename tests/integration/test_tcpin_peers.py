"""``--connect tcpin:``: every TCP client of the service has its own MAVLink parser.

Two real TCP clients send pymavlink-packed packets, each split in two writes, interleaved
so that the service reads client A's first half, then B's first half, then A's rest, then
B's rest. One parser shared by both streams would see A1 B1 A2 B2 and lose packets to CRC
failures; one per client decodes every packet and counts no error.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any, cast

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_guidance.shell.links import TcpServerLink
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from gcs_guidance.shell.signing import SigningOptions
from mavsign import passphrase_to_key, timestamp_10us
from virtual_obstacles.scenario import load_scenario

PACKETS = 40
TIMEOUT_S = 60.0  # generous: a loaded 2-core machine


async def _until(cond: Callable[[], bool], what: str) -> None:
    """Wait (yielding to the loop) until ``cond()``; fail with ``what`` after TIMEOUT_S."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + TIMEOUT_S
    while not cond():
        assert loop.time() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.005)


@contextlib.asynccontextmanager
async def tcpin_service(tlog_dir: Path) -> AsyncIterator[GuidanceService]:
    svc = GuidanceService(
        ServiceConfig("tcpin:127.0.0.1:0", load_scenario("empty"), tlog_dir=tlog_dir)
    )
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    try:
        await _until(lambda: svc.link is not None and svc.link.local_address is not None, "bind")
        yield svc
    finally:
        stop.set()
        await asyncio.wait_for(task, TIMEOUT_S)


def _packets(sysid: int) -> list[bytes]:
    """What a vehicle of system ``sysid`` sends: heartbeats and SYSTEM_TIME, packed by
    pymavlink, MAVLink 2."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    out = []
    for k in range(PACKETS):
        if k % 2 == 0:
            msg = mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 10, 4, 3
            )
        else:
            msg = mavlink.MAVLink_system_time_message(0, 1000 * k)
        out.append(bytes(msg.pack(mav)))
    return out


async def test_each_tcp_client_has_its_own_parser(tmp_path: Path) -> None:
    async with tcpin_service(tmp_path) as svc:
        link = svc.link
        assert link is not None and link.local_address is not None
        host, port = link.local_address
        (ra, wa), (rb, wb) = [await asyncio.open_connection(host, port) for _ in range(2)]
        # A tcpin: connection string opens a TcpServerLink (svc.link is typed as any Link).
        await _until(
            lambda: len(cast(TcpServerLink, svc.link).clients) == 2 if svc.link else False,
            "two clients",
        )
        sent = 0

        async def write(w: asyncio.StreamWriter, chunk: bytes) -> None:
            # Each chunk reaches the service before the next is written, so the service's
            # reads interleave exactly as written, whatever the scheduler does.
            nonlocal sent
            w.write(chunk)
            await w.drain()
            sent += len(chunk)
            await _until(lambda: link.stats.bytes_in >= sent, f"{sent} bytes read")

        for a, b in zip(_packets(1), _packets(2), strict=True):
            await write(wa, a[:7])
            await write(wb, b[:9])
            await write(wa, a[7:])
            await write(wb, b[9:])
        by_peer = svc.rx_stats_by_peer
        assert len(by_peer) == 2
        for peer, st in by_peer.items():
            assert st.messages_in == PACKETS, (peer, st)
            assert st.dropped == 0 and st.bad_prefix_bytes == 0, (peer, st)
        # The service's own parser (of a datagram link) was never fed.
        assert svc.codec.stats.bytes_in == 0
        # A client that leaves takes its parser with it; its counts are kept.
        wa.close()
        await wa.wait_closed()
        await _until(lambda: len(svc.rx_stats_by_peer) == 1, "the parser of A dropped")
        assert svc.closed_peers_rx.messages_in == PACKETS
        wb.close()
        await wb.wait_closed()
        del ra, rb
    # What the service heard, as pymavlink reads its tlog: every packet of both clients.
    (tlog,) = tmp_path.glob("*.tlog")
    conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    heard: dict[int, int] = {1: 0, 2: 0}
    while (msg := conn.recv_match(type=["HEARTBEAT", "SYSTEM_TIME"])) is not None:
        if msg.get_srcSystem() in heard:
            heard[msg.get_srcSystem()] += 1
    conn.close()
    assert heard == {1: PACKETS, 2: PACKETS}


@pytest.mark.parametrize("garbage", [b"\xfd\xff" + bytes(range(60)), b"\xfe" * 300])
async def test_one_clients_garbage_costs_another_client_nothing(
    tmp_path: Path, garbage: bytes
) -> None:
    """A false frame start from one client (a bogus length that would swallow what follows)
    is counted against that client only."""
    async with tcpin_service(tmp_path) as svc:
        link = svc.link
        assert link is not None and link.local_address is not None
        (_, wa), (_, wb) = [await asyncio.open_connection(*link.local_address) for _ in range(2)]
        sent = 0
        for a, b in zip(_packets(1), _packets(2), strict=True):
            for w, chunk in ((wa, garbage), (wb, b), (wa, a)):
                w.write(chunk)
                await w.drain()
                sent += len(chunk)

                def read_all(n: int = sent) -> bool:
                    return link.stats.bytes_in >= n

                await _until(read_all, f"{sent} bytes read")
        stats = sorted(svc.rx_stats_by_peer.values(), key=lambda st: st.bytes_in)
        clean, noisy = stats
        assert clean.messages_in == PACKETS and clean.dropped == 0
        assert noisy.dropped > 0
        for w in (wa, wb):
            w.close()
            await w.wait_closed()


async def test_signed_tcpin_a_packet_replayed_by_another_client_is_refused(
    tmp_path: Path,
) -> None:
    """Per-client parsers share one signing session (one stream table, as ArduPilot keeps
    one): a signed packet captured from client A and sent again by client B is a replay."""
    key = passphrase_to_key("tcpin-peers")
    svc = GuidanceService(
        ServiceConfig(
            "tcpin:127.0.0.1:0",
            load_scenario("empty"),
            signing=SigningOptions(key=key, require_signed=True),
        )
    )
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(stop))
    try:
        await _until(lambda: svc.link is not None and svc.link.local_address is not None, "bind")
        link = svc.link
        assert link is not None and link.local_address is not None
        (_, wa), (_, wb) = [await asyncio.open_connection(*link.local_address) for _ in range(2)]
        vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        vehicle.signing.secret_key = key
        vehicle.signing.sign_outgoing = True
        vehicle.signing.link_id = 1
        vehicle.signing.timestamp = timestamp_10us(time.time())
        packets = [bytes(m.pack(vehicle)) for m in _messages(10)]
        sent = 0
        for w, data in ((wa, b"".join(packets)), (wb, b"".join(packets))):
            w.write(data)
            await w.drain()
            sent += len(data)

            def read_all(n: int = sent) -> bool:
                return link.stats.bytes_in >= n

            await _until(read_all, f"{sent} bytes read")
        assert svc.signing is not None
        counts = svc.signing.counts
        assert counts.signed_ok == 10 and counts.replayed == 10, counts
        for w in (wa, wb):
            w.close()
            await w.wait_closed()
        await _until(lambda: not svc.rx_stats_by_peer, "both parsers dropped")
        assert len(svc.signing.links) == 1  # the sending codec's own
    finally:
        stop.set()
        await asyncio.wait_for(task, TIMEOUT_S)


def _messages(n: int) -> list[Any]:
    return [mavlink.MAVLink_system_time_message(0, 1000 * k) for k in range(n)]
