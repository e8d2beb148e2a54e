"""Sans-I/O MAVLink protocol logic: consumes messages and ``now``, returns messages to send.

Modules:

- :mod:`.codec`: bytes <-> pymavlink messages (:class:`MavCodec`), drop counters, signing.
- :mod:`.vehicle`: :class:`VehicleView` picks the vehicle and keeps a :class:`VehicleState`.
- :mod:`.plausibility`: what telemetry a fixed-wing MAV can send (ranges, jumps, time
  steps); the vehicle view drops and counts the rest.
- :mod:`.limits`: how often the service may ask the vehicle for anything (mode requests,
  re-requests after reboots), and when a downloaded mission replaces the known one.
- :mod:`.link_health`: heartbeat-timeout :class:`LinkHealth` (``ok`` / ``link_lost``).
- :mod:`.mission`: :class:`MissionDownloader` (MISSION_REQUEST_LIST ... MISSION_ACK).
- :mod:`.commands`: command encoders and the COMMAND_ACK :class:`PendingCommands`.
- :mod:`.streams`: :class:`StreamRateNegotiator`, telemetry rates stepped down to what the
  vehicle grants (ArduPilot: at most 0.8 x SCHED_LOOP_RATE).

Nothing here imports asyncio or sockets or reads a clock; every timer takes ``now_s``.
"""

from gcs_guidance.protocol.codec import CodecStats, MavCodec, mavlink
from gcs_guidance.protocol.commands import (
    CommandOutcome,
    CommandProgress,
    CommandResult,
    CommandStep,
    PendingCommands,
)
from gcs_guidance.protocol.errors import ProtocolError
from gcs_guidance.protocol.link_health import LinkHealth, LinkState, LinkStateChanged
from gcs_guidance.protocol.mission import MissionDownloader, MissionItem
from gcs_guidance.protocol.vehicle import VehicleState, VehicleView

__all__ = [
    "CodecStats",
    "CommandOutcome",
    "CommandProgress",
    "CommandResult",
    "CommandStep",
    "LinkHealth",
    "LinkState",
    "LinkStateChanged",
    "MavCodec",
    "MissionDownloader",
    "MissionItem",
    "PendingCommands",
    "ProtocolError",
    "VehicleState",
    "VehicleView",
    "mavlink",
]
