"""The service's timer loop sleeps until its next deadline (``next_deadline_s``), and a
message that brings a deadline forward wakes it early. A ``VirtualClock`` shows where the
loop sleeps to; the vehicle's bytes come from the SITL's protocol object, no sockets."""

from __future__ import annotations

import asyncio
from typing import Any

from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from sitl.core.autopilot import Autopilot
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.vehicle import VehicleProtocol
from virtual_obstacles.scenario import load_scenario

SCENARIO = "single-on-path"


class _Wire:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sent.append(data)


async def _turns(n: int = 10) -> None:
    for _ in range(n):
        await asyncio.sleep(0)


def _heartbeat_bytes(vehicle: VehicleProtocol, codec: LinkCodec, now_s: float) -> bytes:
    out: list[Any] = vehicle.poll(now_s)
    return b"".join(codec.pack(m) for _, m in out if m.get_type() == "HEARTBEAT")


async def test_the_timer_loop_sleeps_until_the_next_deadline_and_wakes_early() -> None:
    clock = VirtualClock()
    service = GuidanceService(
        ServiceConfig(connect="udpin:127.0.0.1:0", scenario=load_scenario(SCENARIO)), clock=clock
    )
    wire = _Wire()
    service._link = wire  # type: ignore[assignment]
    vehicle = VehicleProtocol(Autopilot(load_setup(SCENARIO)))
    vehicle.add_link(0, 0.0)
    codec = LinkCodec(1, 1)
    task = asyncio.create_task(service._timer_loop())
    try:
        await _turns()
        # No vehicle yet: no timer has anything to do, and nothing wakes the loop but a
        # message (the 50 ms tick it replaced would be due at 0.05 s).
        assert service.next_deadline_s() == float("inf")
        assert clock.next_deadline_s is None

        clock.advance_to(0.5)
        service._on_data(_heartbeat_bytes(vehicle, codec, 0.5), "sitl")
        await _turns()
        # The first heartbeat finds the vehicle: the stream requests (1 s ACK timeout), the
        # mission download (1.5 s) and the link timeout (3 s) start at 0.5 s. The loop woke
        # and now sleeps until the earliest: the command retry at 1.5 s.
        assert service.vehicle_view.found
        assert service.commands.next_deadline_s == 1.5
        assert service.next_deadline_s() == 1.5
        assert clock.next_deadline_s == 1.5
        sent_before = len(wire.sent)

        clock.advance_to(1.49)  # not yet due: nothing is retried
        await _turns()
        assert len(wire.sent) == sent_before
        clock.advance_to(1.5)  # due: the unanswered requests go out again
        await _turns()
        assert len(wire.sent) > sent_before
        assert service.commands.stats.retransmissions > 0

        # No heartbeat since 0.5 s: the link is lost at 3.5 s, not on some later tick.
        for t in (2.0, 2.5, 3.0, 3.49):
            clock.advance_to(t)
            await _turns()
        assert service.link_ok
        clock.advance_to(3.5)
        await _turns()
        assert not service.link_ok
        assert [s for _, s in service.stats.link_events][-1] == "link_lost"
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
