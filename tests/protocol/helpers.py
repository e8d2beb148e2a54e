"""Test helpers: messages as real bytes, encoded by an independent pymavlink MAVLink object."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.commands import CommandResult, CommandStep


class Peer:
    """A MAVLink endpoint (vehicle by default) that packs with pymavlink directly."""

    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True

    def pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def parse(self, data: bytes) -> list[Any]:
        return [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]


def through_wire(msg: Any, sysid: int = 1, compid: int = 1) -> Any:
    """Pack ``msg`` as if sent by (sysid, compid) and decode it with a fresh GCS codec."""
    out = MavCodec().feed(Peer(sysid, compid).pack(msg))
    assert len(out) == 1, out
    return out[0]


def wire_roundtrip(msg: Any, codec: MavCodec | None = None) -> Any:
    """Encode a GCS-side message with our codec and decode it as the vehicle sees it."""
    data = (codec or MavCodec()).encode(msg)
    out = Peer().parse(data)
    assert len(out) == 1, out
    return out[0]


def results_of(step: CommandStep) -> list[CommandResult]:
    """The events of ``step``, every one a final result (none a MAV_RESULT_IN_PROGRESS)."""
    assert all(isinstance(e, CommandResult) for e in step.events), step.events
    return [e for e in step.events if isinstance(e, CommandResult)]


def heartbeat(
    custom_mode: int = 10,
    armed: bool = True,
    mav_type: int = mavlink2.MAV_TYPE_FIXED_WING,
    autopilot: int = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
) -> Any:
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink2.MAVLink_heartbeat_message(
        mav_type, autopilot, base, custom_mode, mavlink2.MAV_STATE_ACTIVE, 3
    )
