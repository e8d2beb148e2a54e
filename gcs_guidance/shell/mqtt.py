"""MQTT bus adapter (aiomqtt 2.x): placeholder interface, implemented by the MQTT issue."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class MqttSettings:
    """Broker URL ``mqtt://user:pass@host:1883`` (``mqtts://`` for TLS), topic prefix
    (default ``gcs/<vehicle_id>/``), vehicle id (default ``sys<sysid>``)."""

    url: str
    prefix: str | None = None
    vehicle_id: str | None = None

    @classmethod
    def from_url(
        cls, url: str, prefix: str | None = None, vehicle_id: str | None = None
    ) -> MqttSettings:
        return cls(url, prefix, vehicle_id)


class MqttBridge:
    def __init__(self, settings: MqttSettings, service: Any) -> None:
        self.settings = settings
        self.service = service

    async def run(self, stop: asyncio.Event) -> None:
        raise NotImplementedError("MQTT bridge not implemented yet")
