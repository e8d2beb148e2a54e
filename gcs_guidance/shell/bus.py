"""The service's bus port: what it publishes to, and what a bus adapter may ask of it.

The service knows nothing of MQTT (or any other bus): it calls each of its ``listeners``
with ``(kind, payload)`` and answers the few requests below. An adapter such as
``gcs_guidance.shell.mqtt.MqttBridge`` is written against :class:`BusHost`, so neither
module imports the other; the command line composes the two (``mqtt.run_with_bridge``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

BusListener = Callable[[str, dict[str, Any]], None]
"""Called by the service, synchronously, with each bus message ``(kind, payload)``: must
never block (an adapter queues the message and returns)."""


class BusHost(Protocol):
    """What a bus adapter uses of the guidance service."""

    @property
    def listeners(self) -> list[BusListener]:
        """The port: every listener here gets every bus message."""
        ...

    @property
    def target_system(self) -> int | None:
        """The configured vehicle system id (``--target-system``), None: not configured."""
        ...

    @property
    def vehicle_sysid(self) -> int | None:
        """The system id of the vehicle being tracked, None before its first heartbeat."""
        ...

    def state_snapshot(self) -> dict[str, Any]:
        """The vehicle as the service sees it (JSON-ready)."""
        ...

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        """The virtual obstacles now in the world (JSON-ready)."""
        ...

    def bus_event(self, event_type: str, **fields: Any) -> None:
        """Publish an event on the bus (e.g. a refused command)."""
        ...

    def apply_injection_payload(self, payload: bytes | str, op_hint: str | None = None) -> bool:
        """Apply an obstacle injection message; the outcome is published as an event."""
        ...

    def apply_control_payload(self, payload: bytes | str) -> bool:
        """Apply a control message; the outcome is published as an event."""
        ...
