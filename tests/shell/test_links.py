from __future__ import annotations

import asyncio
import os
import socket
import tty
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.shell.links import Link, LinkEvent, LinkEventKind, Received, open_link

pytestmark = pytest.mark.timeout(20)

STEP_S = 5.0  # generous per-step timeout: only failure paths ever wait this long


def hb_bytes(codec: MavCodec, custom_mode: int = 10) -> bytes:
    return codec.encode(
        mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, custom_mode, 4, 3
        )
    )


async def recv(link: Link) -> Received:
    return await asyncio.wait_for(link.recv(), STEP_S)


async def recv_messages(link: Link, codec: MavCodec, n: int) -> list[Any]:
    out: list[Any] = []
    while len(out) < n:
        out += codec.feed((await recv(link)).data)
    return out


async def until(pred: Any, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + STEP_S
    while not pred():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


class RawUdp(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[bytes, tuple[str, int]]] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.queue.put_nowait((data, addr))


async def raw_udp(local: tuple[str, int] = ("127.0.0.1", 0)) -> tuple[Any, RawUdp]:
    loop = asyncio.get_running_loop()
    t, p = await loop.create_datagram_endpoint(RawUdp, local_addr=local)
    return t, p


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- UDP ------------------------------------------------------------------------------------------


async def test_udpin_replies_to_last_peer() -> None:
    events: list[LinkEvent] = []
    async with open_link("udpin:127.0.0.1:0", on_event=events.append) as link:
        assert link.local_address is not None
        assert not link.connected
        assert link.send(b"nobody") is False
        assert link.stats.dropped_out_no_peer == 1
        vehicle = MavCodec(1, 1)
        t1, p1 = await raw_udp()
        t2, p2 = await raw_udp()
        try:
            t1.sendto(hb_bytes(vehicle), link.local_address)
            rx = await recv(link)
            assert rx.peer == f"127.0.0.1:{t1.get_extra_info('sockname')[1]}"
            (msg,) = MavCodec().feed(rx.data)
            assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1
            assert link.send(b"to-first")
            data, _ = await asyncio.wait_for(p1.queue.get(), STEP_S)
            assert data == b"to-first"
            # a new peer takes over (the last one heard from)
            t2.sendto(b"hello", link.local_address)
            await recv(link)
            assert link.send(b"to-second")
            data, _ = await asyncio.wait_for(p2.queue.get(), STEP_S)
            assert data == b"to-second"
            assert p1.queue.empty()
        finally:
            t1.close()
            t2.close()
    kinds = [e.kind for e in events]
    assert kinds[0] is LinkEventKind.LISTENING
    assert kinds.count(LinkEventKind.CONNECTED) == 2


async def test_udpout_sends_and_hears_replies() -> None:
    t, p = await raw_udp()
    port = t.get_extra_info("sockname")[1]
    try:
        async with open_link(f"udpout:127.0.0.1:{port}") as link:
            assert link.connected
            gcs = MavCodec()
            assert link.send(hb_bytes(gcs))
            data, addr = await asyncio.wait_for(p.queue.get(), STEP_S)
            assert MavCodec().feed(data)[0].get_srcSystem() == 255
            t.sendto(hb_bytes(MavCodec(1, 1), custom_mode=15), addr)
            (msg,) = await recv_messages(link, MavCodec(), 1)
            assert msg.custom_mode == 15
    finally:
        t.close()


async def test_udpin_udpout_pair_mavlink_roundtrip() -> None:
    async with open_link("udpin:127.0.0.1:0") as gcs_link:
        addr = gcs_link.local_address
        assert addr is not None
        async with open_link(f"udpout:127.0.0.1:{addr[1]}") as vehicle_link:
            vcodec, gcodec = MavCodec(1, 1), MavCodec()
            for mode in (10, 15):
                vehicle_link.send(hb_bytes(vcodec, mode))
            msgs = await recv_messages(gcs_link, MavCodec(), 2)
            assert [m.custom_mode for m in msgs] == [10, 15]
            gcs_link.send(hb_bytes(gcodec))
            (back,) = await recv_messages(vehicle_link, MavCodec(), 1)
            assert back.get_srcSystem() == 255


async def test_udpin_bind_failure_is_config_error() -> None:
    t, _ = await raw_udp()
    port = t.get_extra_info("sockname")[1]
    try:
        with pytest.raises(ConfigError, match=f"cannot bind UDP 127.0.0.1:{port}"):
            async with open_link(f"udpin:127.0.0.1:{port}"):
                pass
    finally:
        t.close()


async def test_on_data_callback_mode() -> None:
    got: list[tuple[bytes, str]] = []
    async with open_link("udpin:127.0.0.1:0", on_data=lambda d, p: got.append((d, p))) as link:
        t, _ = await raw_udp()
        try:
            assert link.local_address is not None
            t.sendto(b"abc", link.local_address)
            await until(lambda: got, "callback")
        finally:
            t.close()
        assert got[0][0] == b"abc"
        with pytest.raises(RuntimeError, match="on_data"):
            await link.recv()


async def test_iterator_ends_on_close() -> None:
    link = open_link("udpin:127.0.0.1:0")
    await link.start()

    async def consume() -> list[bytes]:
        return [rx.data async for rx in link]

    task = asyncio.create_task(consume())
    t, _ = await raw_udp()
    try:
        assert link.local_address is not None
        t.sendto(b"one", link.local_address)
        await until(lambda: link.stats.chunks_in == 1, "datagram")
        await link.close()
        assert await asyncio.wait_for(task, STEP_S) == [b"one"]
    finally:
        t.close()


# -- TCP ------------------------------------------------------------------------------------------


async def test_tcp_client_to_tcpin_roundtrip_and_two_clients() -> None:
    async with open_link("tcpin:127.0.0.1:0") as server:
        addr = server.local_address
        assert addr is not None
        async with (
            open_link(f"tcp:127.0.0.1:{addr[1]}") as c1,
            open_link(f"tcp:127.0.0.1:{addr[1]}") as c2,
        ):
            assert await c1.wait_connected(STEP_S) and await c2.wait_connected(STEP_S)
            await until(lambda: len(server.clients) == 2, "two clients")  # type: ignore[attr-defined]
            c1.send(hb_bytes(MavCodec(1, 1), 10))
            c2.send(hb_bytes(MavCodec(2, 1), 11))
            codecs: dict[str, MavCodec] = {}  # one parser per TCP stream
            seen: dict[int, int] = {}
            while len(seen) < 2:
                rx = await recv(server)
                for m in codecs.setdefault(rx.peer, MavCodec()).feed(rx.data):
                    seen[m.get_srcSystem()] = m.custom_mode
            assert seen == {1: 10, 2: 11}
            assert len(codecs) == 2
            # server send goes to every client
            assert server.send(hb_bytes(MavCodec(), 5))
            for c in (c1, c2):
                (m,) = await recv_messages(c, MavCodec(), 1)
                assert m.custom_mode == 5


async def test_tcp_client_reconnects_after_server_restart() -> None:
    port = free_tcp_port()
    events: list[LinkEvent] = []
    received: asyncio.Queue[bytes] = asyncio.Queue()
    writers: list[asyncio.StreamWriter] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.append(writer)
        while data := await reader.read(4096):
            received.put_nowait(data)

    server = await asyncio.start_server(handle, "127.0.0.1", port)
    link = open_link(
        f"tcp:127.0.0.1:{port}", on_event=events.append, reconnect_min_s=0.02, reconnect_max_s=0.1
    )
    try:
        await link.start()
        assert await link.wait_connected(STEP_S)
        assert link.send(b"first")
        assert await asyncio.wait_for(received.get(), STEP_S) == b"first"

        server.close()
        for w in writers:
            w.close()
        await server.wait_closed()
        await until(lambda: not link.connected, "disconnect")
        assert link.send(b"lost") is False  # dropped and counted, no exception
        await asyncio.sleep(0.15)  # a few failed reconnect attempts while the server is down

        server = await asyncio.start_server(handle, "127.0.0.1", port)
        assert await link.wait_connected(STEP_S)
        assert link.send(b"second")
        assert await asyncio.wait_for(received.get(), STEP_S) == b"second"
        writers[-1].write(b"reply")
        await writers[-1].drain()
        assert (await recv(link)).data == b"reply"
    finally:
        await link.close()
        server.close()
        for w in writers:
            w.close()
        await server.wait_closed()
    kinds = [e.kind for e in events]
    assert kinds.count(LinkEventKind.CONNECTED) == 2
    assert LinkEventKind.DISCONNECTED in kinds
    assert LinkEventKind.ERROR in kinds  # refused while the server was down
    assert link.stats.dropped_out_no_peer >= 1


async def test_tcp_client_without_server_keeps_retrying_quietly() -> None:
    events: list[LinkEvent] = []
    async with open_link(
        f"tcp:127.0.0.1:{free_tcp_port()}",
        on_event=events.append,
        reconnect_min_s=0.01,
        reconnect_max_s=0.02,
    ) as link:
        await until(lambda: link.stats.errors >= 5, "retries")
        assert not link.connected
    # every failure is counted, but the repeating error is reported once
    assert [e.kind for e in events] == [LinkEventKind.ERROR]
    assert "connect failed" in events[0].detail


async def test_tcpin_bind_failure_is_config_error() -> None:
    async with open_link("tcpin:127.0.0.1:0") as server:
        assert server.local_address is not None
        port = server.local_address[1]
        with pytest.raises(ConfigError, match="cannot listen on TCP"):
            async with open_link(f"tcpin:127.0.0.1:{port}"):
                pass


# -- serial ---------------------------------------------------------------------------------------


async def test_serial_over_pty() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    loop = asyncio.get_running_loop()
    from_link: asyncio.Queue[bytes] = asyncio.Queue()
    os.set_blocking(master, False)
    loop.add_reader(master, lambda: from_link.put_nowait(os.read(master, 4096)))
    try:
        async with open_link(f"{path},57600") as link:
            assert await link.wait_connected(STEP_S)
            vehicle = MavCodec(1, 1)
            data = hb_bytes(vehicle, 10) + hb_bytes(vehicle, 15)
            os.write(master, data[:7])  # arbitrary chunking of the serial stream
            os.write(master, data[7:])
            msgs = await recv_messages(link, MavCodec(), 2)
            assert [m.custom_mode for m in msgs] == [10, 15]
            out = hb_bytes(MavCodec(), 5)
            assert link.send(out)
            got = b""
            while len(got) < len(out):
                got += await asyncio.wait_for(from_link.get(), STEP_S)
            assert MavCodec().feed(got)[0].custom_mode == 5
    finally:
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


async def test_serial_missing_device_is_reported_not_fatal() -> None:
    events: list[LinkEvent] = []
    async with open_link(
        "/dev/does-not-exist-gcs,57600",
        on_event=events.append,
        reconnect_min_s=0.01,
        reconnect_max_s=0.02,
    ) as link:
        await until(lambda: link.stats.errors >= 3, "open retries")
        assert not link.connected
        assert link.send(b"x") is False
    assert [e.kind for e in events] == [LinkEventKind.ERROR]
    assert "/dev/does-not-exist-gcs" in events[0].detail


async def test_serial_device_vanishing_is_reported_and_retried() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    events: list[LinkEvent] = []
    async with open_link(
        f"{path},57600", on_event=events.append, reconnect_min_s=0.01, reconnect_max_s=0.02
    ) as link:
        assert await link.wait_connected(STEP_S)
        # hang up the "adapter": the pty pair goes away under the open port
        os.close(slave)
        os.close(master)
        await until(lambda: not link.connected, "disconnect")
        await until(lambda: link.stats.errors >= 1, "reopen attempts")
        assert link.send(b"x") is False
    kinds = [e.kind for e in events]
    assert kinds[:2] == [LinkEventKind.CONNECTED, LinkEventKind.DISCONNECTED]
