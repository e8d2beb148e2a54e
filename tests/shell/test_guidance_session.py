"""The guidance session's inputs and outbox, one step at a time (no sockets, no clock):
what a vehicle's first heartbeat and its silence make the session do."""

from __future__ import annotations

from typing import Any

from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.protocol.codec import MavCodec, mavlink
from gcs_guidance.shell.guidance_session import (
    LINK_LOST_TEXT,
    BusEvent,
    GuidanceSession,
    Output,
    StatusChanged,
    ToOperator,
    ToVehicle,
)
from gcs_guidance.shell.service import ServiceConfig
from sitl.core.autopilot import Autopilot
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.telemetry import heartbeat
from virtual_obstacles.scenario import load_scenario

SCENARIO = "single-on-path"


def _session() -> tuple[GuidanceSession, MavCodec]:
    scenario = load_scenario(SCENARIO)
    config = ServiceConfig(connect="udpin:127.0.0.1:14550", scenario=scenario)
    session = GuidanceSession(
        config.session_config(), scenario.origin, scenario.world, FieldOfView(0.5, 400.0)
    )
    return session, MavCodec(config.sysid, config.compid)


def _vehicle_heartbeat(codec: MavCodec, now_s: float) -> Any:
    """The SITL's own HEARTBEAT, through the wire format."""
    ap = Autopilot(load_setup(SCENARIO))
    (msg,) = codec.feed(LinkCodec(1, 1).pack(heartbeat(ap, now_s)))
    return msg


def _sent(outputs: list[Output]) -> list[tuple[str, int | None]]:
    out = []
    for o in outputs:
        if isinstance(o, ToVehicle | ToOperator):
            kind = o.msg.get_type()
            out.append((kind, int(o.msg.command) if kind == "COMMAND_LONG" else None))
    return out


def test_the_first_heartbeat_asks_for_telemetry_and_the_mission() -> None:
    session, codec = _session()
    assert session.next_deadline_s() == float("inf")  # nothing to wait for yet
    session.receive(_vehicle_heartbeat(codec, 0.0), now_s=100.0)
    sent = _sent(session.take_outputs())
    assert ("MISSION_REQUEST_LIST", None) in sent
    assert ("COMMAND_LONG", mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) in sent
    assert session.take_outputs() == []  # the outbox was emptied
    assert session.target() == (1, 1)
    # Retries and the link timeout are due on the clock it was given, not before.
    assert 100.0 < session.next_deadline_s() < 110.0


def test_silence_loses_the_link_and_tells_the_operator() -> None:
    session, codec = _session()
    session.receive(_vehicle_heartbeat(codec, 0.0), now_s=0.0)
    session.take_outputs()
    session.poll(2.9)  # within the 3 s link timeout
    assert not any(isinstance(o, BusEvent) for o in session.take_outputs())
    session.poll(3.1)
    outputs = session.take_outputs()
    events = [o for o in outputs if isinstance(o, BusEvent)]
    assert [e.type for e in events] == ["link_lost"]
    assert any(isinstance(o, StatusChanged) for o in outputs)
    texts = [o.msg.text for o in outputs if isinstance(o, ToOperator)]
    assert texts == [f"gcs-guidance: {LINK_LOST_TEXT}"]
    assert session.avoidance_state == "link_lost"
    # Heard again: the link is back.
    session.receive(_vehicle_heartbeat(codec, 4.0), now_s=4.0)
    assert "link" in [o.type for o in session.take_outputs() if isinstance(o, BusEvent)]
    assert session.link_ok
