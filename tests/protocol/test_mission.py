from __future__ import annotations

import asyncio
import random
import socket
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.mission import DownloadState, MissionDownloader
from tests.protocol.helpers import Peer
from tests.protocol.mission_vehicle import (
    HOME,
    WAYPOINTS,
    MissionResponder,
    UdpVehicle,
    arduplane_items,
)


class Harness:
    """Downloader <-> responder over real bytes (our codec one way, pymavlink the other)."""

    def __init__(self, responder: MissionResponder, **kw: Any) -> None:
        self.gcs = MavCodec()
        self.vehicle = Peer(1, 1)
        self.responder = responder
        self.dl = MissionDownloader(1, 1, **kw)
        self.sent: list[Any] = []

    def deliver(self, out: list[Any], now_s: float) -> None:
        while out:
            nxt: list[Any] = []
            for m in out:
                self.sent.append(m)
                for vm in self.vehicle.parse(self.gcs.encode(m)):
                    for reply in self.responder.handle(vm):
                        for gm in self.gcs.feed(self.vehicle.pack(reply)):
                            nxt += self.dl.on_message(gm, now_s)
            out = nxt

    def run(self, max_time_s: float = 60.0) -> None:
        t = 0.0
        self.deliver(self.dl.start(t), t)
        while not self.dl.done and t < max_time_s:
            deadline = self.dl.next_deadline_s
            assert deadline is not None
            t = deadline
            self.deliver(self.dl.poll(t), t)


def check_items(dl: MissionDownloader) -> None:
    items = dl.items
    assert len(items) == 1 + len(WAYPOINTS)
    assert dl.home is not None
    assert dl.home.frame == mavlink2.MAV_FRAME_GLOBAL
    assert (dl.home.lat_deg, dl.home.lon_deg, dl.home.alt_m) == pytest.approx(HOME)
    for item, (lat, lon, alt) in zip(items[1:], WAYPOINTS, strict=True):
        assert item.is_nav_waypoint and item.command_name == "MAV_CMD_NAV_WAYPOINT"
        assert (item.lat_deg, item.lon_deg, item.alt_m) == pytest.approx((lat, lon, alt))
        assert item.param2 == 30.0
    assert [i.seq for i in items] == list(range(len(items)))


def test_download_exact_messages() -> None:
    h = Harness(MissionResponder())
    h.run()
    assert h.dl.succeeded and h.dl.error is None
    check_items(h.dl)
    kinds = [(m.get_type(), getattr(m, "seq", None)) for m in h.sent]
    assert kinds == [
        ("MISSION_REQUEST_LIST", None),
        ("MISSION_REQUEST_INT", 0),
        ("MISSION_REQUEST_INT", 1),
        ("MISSION_REQUEST_INT", 2),
        ("MISSION_REQUEST_INT", 3),
        ("MISSION_ACK", None),
    ]
    assert all((m.target_system, m.target_component) == (1, 1) for m in h.sent)
    assert h.responder.acks == [mavlink2.MAV_MISSION_ACCEPTED]
    assert h.dl.next_deadline_s is None


def test_dropped_requests_are_retried() -> None:
    h = Harness(MissionResponder(drop={("MISSION_REQUEST_LIST", -1), ("MISSION_REQUEST_INT", 2)}))
    h.run()
    assert h.dl.succeeded
    check_items(h.dl)
    assert h.dl.stats.retries == 2
    assert h.responder.requests.count(("MISSION_REQUEST_INT", 2)) == 2


def test_empty_mission() -> None:
    h = Harness(MissionResponder(items=[]))
    h.run()
    assert h.dl.succeeded and h.dl.items == ()
    assert h.responder.acks == [0]


def test_float_mission_item_accepted() -> None:
    h = Harness(MissionResponder(answer_float=True))
    h.run()
    assert h.dl.succeeded
    check_items(h.dl)


def test_falls_back_to_mission_request_when_int_never_answered() -> None:
    h = Harness(MissionResponder(answer_int_requests=False), float_fallback_after=2)
    h.run()
    assert h.dl.succeeded and h.dl.stats.fell_back_to_float
    check_items(h.dl)
    assert h.sent[-2].get_type() == "MISSION_REQUEST"


def test_timeout_fails_with_cancel_ack() -> None:
    class Mute(MissionResponder):
        def handle(self, msg: Any) -> list[Any]:
            super().handle(msg)
            return []

    h = Harness(Mute(), retries=2, timeout_s=1.5)
    h.run()
    assert h.dl.done and not h.dl.succeeded and h.dl.state is DownloadState.FAILED
    assert h.dl.error == "timed out waiting for MISSION_COUNT after 3 requests"
    assert [m.get_type() for m in h.sent] == ["MISSION_REQUEST_LIST"] * 3 + ["MISSION_ACK"]
    assert h.sent[-1].type == mavlink2.MAV_MISSION_OPERATION_CANCELLED


def test_vehicle_ack_aborts() -> None:
    dl = MissionDownloader(1, 1)
    dl.start(0.0)
    peer = Peer()
    (count,) = MavCodec().feed(peer.pack(mavlink2.MAVLink_mission_count_message(255, 190, 3, 0)))
    assert dl.on_message(count, 0.1)[0].get_type() == "MISSION_REQUEST_INT"
    (nack,) = MavCodec().feed(
        peer.pack(mavlink2.MAVLink_mission_ack_message(255, 190, mavlink2.MAV_MISSION_DENIED, 0))
    )
    assert dl.on_message(nack, 0.2) == []
    assert dl.error == "vehicle aborted the mission download: MAV_MISSION_DENIED"


def test_messages_from_other_systems_and_duplicates_ignored() -> None:
    dl = MissionDownloader(1, 1)
    dl.start(0.0)
    other = MavCodec().feed(Peer(2, 1).pack(mavlink2.MAVLink_mission_count_message(255, 190, 3, 0)))
    assert dl.on_message(other[0], 0.1) == []
    assert dl.stats.ignored_messages == 1
    (count,) = MavCodec().feed(Peer().pack(mavlink2.MAVLink_mission_count_message(255, 190, 2, 0)))
    dl.on_message(count, 0.1)
    assert dl.on_message(count, 0.2) == []  # duplicate answer to a resent REQUEST_LIST
    assert dl.state is DownloadState.AWAIT_ITEM


# -- real loopback UDP against a pymavlink vehicle ----------------------------------------------


class UdpGcs(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.queue.put_nowait(data)


@pytest.mark.timeout(20)
async def test_download_over_loopback_udp_with_dropped_request() -> None:
    loop = asyncio.get_running_loop()
    responder = MissionResponder(drop={("MISSION_REQUEST_INT", 1)})
    vtrans, _ = await loop.create_datagram_endpoint(
        lambda: UdpVehicle(responder), local_addr=("127.0.0.1", 0), family=socket.AF_INET
    )
    vaddr = vtrans.get_extra_info("sockname")
    gtrans, gproto = await loop.create_datagram_endpoint(
        UdpGcs, remote_addr=vaddr, family=socket.AF_INET
    )
    codec = MavCodec()
    # Short timeout so the dropped request is retried quickly (the clock is the loop's).
    dl = MissionDownloader(1, 1, timeout_s=0.2)
    try:
        for m in dl.start(loop.time()):
            gtrans.sendto(codec.encode(m))
        while not dl.done:
            deadline = dl.next_deadline_s
            assert deadline is not None
            try:
                data = await asyncio.wait_for(
                    gproto.queue.get(), timeout=max(0.0, deadline - loop.time())
                )
            except TimeoutError:
                out = dl.poll(loop.time())
            else:
                out = []
                for msg in codec.feed(data):
                    out += dl.on_message(msg, loop.time())
            for m in out:
                gtrans.sendto(codec.encode(m))
        # let the final ACK arrive at the vehicle
        for _ in range(50):
            if responder.acks:
                break
            await asyncio.sleep(0.01)
    finally:
        gtrans.close()
        vtrans.close()
    assert dl.succeeded, dl.error
    check_items(dl)
    assert dl.stats.retries == 1
    assert responder.requests.count(("MISSION_REQUEST_INT", 1)) == 2
    assert responder.acks == [0]


# -- lossy channel property -------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    loss=st.floats(0.0, 0.5),
    dup=st.floats(0.0, 0.3),
    n_items=st.integers(0, 12),
)
def test_lossy_duplicating_channel(seed: int, loss: float, dup: float, n_items: int) -> None:
    """Random loss and duplication both ways: the download ends, and if it succeeds the
    items are exactly the vehicle's, in order."""
    rng = random.Random(seed)
    items = (
        arduplane_items()[:1]
        + [
            mavlink2.MAVLink_mission_item_int_message(
                255, 190, i, 6, 16, 0, 1, 0, 0, 0, 0, 100 * i, -100 * i, float(i), 0
            )
            for i in range(1, n_items + 1)
        ]
        if n_items
        else []
    )
    responder = MissionResponder(items=items)
    gcs, vehicle = MavCodec(), Peer(1, 1)
    dl = MissionDownloader(1, 1, timeout_s=1.0, retries=8)

    def channel(msgs: list[Any]) -> list[Any]:
        out: list[Any] = []
        for m in msgs:
            if rng.random() < loss:
                continue
            out.append(m)
            if rng.random() < dup:
                out.append(m)
        return out

    t = 0.0
    outbox = dl.start(t)
    for _ in range(10_000):
        if dl.done:
            break
        replies: list[Any] = []
        for m in channel(outbox):
            for vm in vehicle.parse(gcs.encode(m)):
                replies += responder.handle(vm)
        outbox = []
        for r in channel(replies):
            for gm in gcs.feed(vehicle.pack(r)):
                outbox += dl.on_message(gm, t)
        if not outbox and not dl.done:
            deadline = dl.next_deadline_s
            assert deadline is not None
            t = deadline
            outbox = dl.poll(t)
    assert dl.done
    if dl.succeeded:
        assert [i.seq for i in dl.items] == list(range(len(items)))
        assert [i.lat_deg for i in dl.items] == pytest.approx([i.x * 1e-7 for i in items])
        assert [i.alt_m for i in dl.items] == [i.z for i in items]
    else:
        assert dl.error is not None and "timed out" in dl.error
