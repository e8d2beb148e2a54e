"""TLS against a private Mosquitto, and guidance with a broker that is absent or silent."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.shell.mqtt import MqttBridge, MqttSettings
from gcs_guidance.shell.sim import SimOptions, max_speed_pace, run_sim
from tests.mqtt.broker import Broker, free_tcp_port, make_broker
from tests.mqtt.helpers import Recorder

pytestmark = pytest.mark.timeout(60)


class FakeService:
    """What the bridge uses of ``GuidanceService``, without a vehicle."""

    def __init__(self) -> None:
        self.listeners: list[Any] = []
        self.target_system: int | None = None
        self.vehicle_sysid: int | None = None
        self.received: list[tuple[str, Any]] = []

    def state_snapshot(self) -> dict[str, Any]:
        return {"wall_s": time.time(), "mode": None, "link": "waiting"}

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        return []

    def apply_injection_payload(self, payload: Any, op_hint: str | None = None) -> bool:
        self.received.append((op_hint or "", payload))
        return True

    def apply_control_payload(self, payload: Any) -> bool:
        self.received.append(("control", payload))
        return True

    def bus_event(self, event_type: str, **fields: Any) -> None:
        pass


@pytest.fixture
def tls_broker(tmp_path: Path) -> Any:
    b = make_broker(tmp_path / "tls-broker", tls=True)
    b.start()
    try:
        yield b
    finally:
        b.stop()


async def run_bridge(settings: MqttSettings, until: Any, timeout_s: float = 10.0) -> MqttBridge:
    """Run a bridge on a fake service until ``until(bridge)`` holds, then stop it cleanly."""
    bridge = MqttBridge(settings, FakeService())
    stop = asyncio.Event()
    task = asyncio.create_task(bridge.run(stop))
    try:
        deadline = time.monotonic() + timeout_s
        while not await until(bridge) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
    finally:
        stop.set()
        await asyncio.wait_for(task, timeout=10.0)
    return bridge


@pytest.mark.parametrize("how", ["ca_file", "insecure"])
async def test_tls(tls_broker: Broker, how: str) -> None:
    assert tls_broker.ca_file is not None
    query = f"ca_file={tls_broker.ca_file}" if how == "ca_file" else "insecure=1"
    settings = MqttSettings.from_url(tls_broker.url(query=query), env={})
    async with Recorder(tls_broker) as rec:

        async def streaming(bridge: MqttBridge) -> bool:
            return len(rec.on("state")) >= 2

        bridge = await run_bridge(settings, streaming)
        await rec.wait_for(lambda: rec.on("status") and rec.on("status")[-1].text == "offline")
    assert bridge.connects == 1
    assert [m.text for m in rec.on("status")] == ["online", "offline"]


async def test_tls_refuses_an_unknown_certificate(
    tls_broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="gcs_guidance.mqtt")
    settings = MqttSettings.from_url(tls_broker.url(), env={})  # no CA for the self-signed cert
    t0 = time.monotonic()

    async def a_while(bridge: MqttBridge) -> bool:
        return time.monotonic() - t0 > 1.5

    bridge = await run_bridge(settings, a_while)
    assert bridge.connects == 0
    assert "certificate verify failed" in caplog.text


@contextlib.asynccontextmanager
async def silent_listener() -> Any:
    """Accepts TCP connections and never answers (a hung broker)."""
    conns: list[asyncio.StreamWriter] = []

    async def hold(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conns.append(writer)
        with contextlib.suppress(Exception):
            await reader.read(-1)

    server = await asyncio.start_server(hold, "127.0.0.1", 0)
    try:
        yield server.sockets[0].getsockname()[1]
    finally:
        for w in conns:
            w.close()
        await asyncio.sleep(0.1)  # let the handlers see EOF and end
        server.close()
        await server.wait_closed()


@pytest.mark.parametrize("broker_kind", ["nothing listening", "silent listener"])
async def test_guidance_never_waits_on_the_broker(
    broker_kind: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="gcs_guidance.mqtt")
    async with contextlib.AsyncExitStack() as stack:
        if broker_kind == "silent listener":
            port = await stack.enter_async_context(silent_listener())
        else:
            port = free_tcp_port()
        settings = MqttSettings.from_url(f"mqtt://u:p@127.0.0.1:{port}", env={})
        # Lockstep: the flight is then the same however loaded the machine, and a guidance
        # loop that waited on the broker would stall the barrier. The silent broker's
        # CONNACK timeout is 5 s of wall time, longer than an unpaced lockstep flight: that
        # case is paced to at most 2x, so the timeout falls mid-flight (realtime at 2x
        # collided on a loaded machine).
        if broker_kind == "silent listener":
            options = SimOptions(
                scenario="flight-test",
                mqtt=settings,
                pacing="lockstep",
                pace=max_speed_pace(2.0),
            )
        else:
            options = SimOptions(scenario="flight-test", mqtt=settings, pacing="lockstep")
        res = await run_sim(options)
    report = res.report
    assert report["reached_goal"] and report["collisions"] == 0, report
    assert "reconnecting" in caplog.text
    if broker_kind == "silent listener":
        assert "timed out" in caplog.text
