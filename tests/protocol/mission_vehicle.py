"""A small vehicle-side mission responder, written against pymavlink directly."""

from __future__ import annotations

import asyncio
from typing import Any, cast

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from tests.protocol.helpers import Peer

HOME = (-35.3632621, 149.1652374, 584.0)
WAYPOINTS = [(-35.3600, 149.1650, 100.0), (-35.3590, 149.1680, 100.0), (-35.3610, 149.1700, 120.0)]


def arduplane_items(gcs_sys: int = 255, gcs_comp: int = 190) -> list[Any]:
    """Home (seq 0, MAV_FRAME_GLOBAL) then waypoints in GLOBAL_RELATIVE_ALT_INT."""
    items = [
        mavlink2.MAVLink_mission_item_int_message(
            gcs_sys,
            gcs_comp,
            0,
            mavlink2.MAV_FRAME_GLOBAL,
            16,
            0,
            1,
            0,
            0,
            0,
            0,
            round(HOME[0] * 1e7),
            round(HOME[1] * 1e7),
            HOME[2],
            0,
        )
    ]
    for i, (lat, lon, alt) in enumerate(WAYPOINTS, start=1):
        items.append(
            mavlink2.MAVLink_mission_item_int_message(
                gcs_sys,
                gcs_comp,
                i,
                mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                16,
                0,
                1,
                0,
                30.0,
                0,
                0,
                round(lat * 1e7),
                round(lon * 1e7),
                alt,
                0,
            )
        )
    return items


class MissionResponder:
    """Answers the mission download protocol; ``drop`` lists requests to ignore once."""

    def __init__(
        self,
        items: list[Any] | None = None,
        drop: set[tuple[str, int]] | None = None,
        answer_float: bool = False,
        answer_int_requests: bool = True,
    ) -> None:
        self.items = arduplane_items() if items is None else items
        self.drop = set(drop or ())
        self.answer_float = answer_float
        self.answer_int_requests = answer_int_requests
        self.requests: list[tuple[str, int]] = []
        self.acks: list[int] = []

    def handle(self, msg: Any) -> list[Any]:
        kind = msg.get_type()
        seq = int(getattr(msg, "seq", -1))
        self.requests.append((kind, seq))
        if (kind, seq) in self.drop:
            self.drop.discard((kind, seq))
            return []
        if kind == "MISSION_REQUEST_LIST":
            return [mavlink2.MAVLink_mission_count_message(255, 190, len(self.items), 0)]
        if kind == "MISSION_REQUEST_INT" and not self.answer_int_requests:
            return []
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            it = self.items[seq]
            if self.answer_float or kind == "MISSION_REQUEST":
                return [
                    mavlink2.MAVLink_mission_item_message(
                        255,
                        190,
                        it.seq,
                        it.frame,
                        it.command,
                        it.current,
                        it.autocontinue,
                        it.param1,
                        it.param2,
                        it.param3,
                        it.param4,
                        it.x * 1e-7,
                        it.y * 1e-7,
                        it.z,
                        0,
                    )
                ]
            return [it]
        if kind == "MISSION_ACK":
            self.acks.append(int(msg.type))
        return []


class UdpVehicle(asyncio.DatagramProtocol):
    """The responder behind a real UDP socket; replies go to whoever asked."""

    def __init__(self, responder: MissionResponder) -> None:
        self.peer = Peer(1, 1)
        self.responder = responder
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        for msg in self.peer.parse(data):
            for reply in self.responder.handle(msg):
                self.transport.sendto(self.peer.pack(reply), addr)
