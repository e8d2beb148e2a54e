"""Issue 13, section 0, on the bus: every handler answers any error with a rejection and the
session goes on; a publisher that stops is detected and the session restarted; the retained
obstacle list is republished at a bounded rate. A real Mosquitto, a stand-in service (the
bridge needs only its bus surface), no timing windows: conditions with generous timeouts."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from gcs_guidance.shell.mqtt import MqttBridge, MqttSettings
from gcs_guidance.shell.service import GuidanceService
from tests.mqtt.broker import Broker
from tests.mqtt.helpers import Recorder, publish
from virtual_obstacles.scenario import load_scenario

PREFIX = "gcs/sys1/"
pytestmark = pytest.mark.timeout(120)


@dataclass
class _VehicleView:
    sysid: int | None = 1


@dataclass
class _Config:
    target_system: int | None = None


@dataclass
class BusService:
    """The part of ``GuidanceService`` the bridge talks to; ``fail`` makes handlers raise."""

    fail: BaseException | None = None
    listeners: list[Any] = field(default_factory=list)
    vehicle_view: _VehicleView = field(default_factory=_VehicleView)
    config: _Config = field(default_factory=_Config)
    obstacles: list[dict[str, Any]] = field(default_factory=list)
    handled: int = 0

    @property
    def target_system(self) -> int | None:
        return self.config.target_system

    @property
    def vehicle_sysid(self) -> int | None:
        return self.vehicle_view.sysid

    def emit(self, kind: str, payload: dict[str, Any]) -> None:
        for listener in list(self.listeners):
            listener(kind, payload)

    def bus_event(self, event_type: str, **fields: Any) -> None:
        self.emit("events", {"type": event_type, **fields})

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        return self.obstacles

    def state_snapshot(self) -> dict[str, Any]:
        return {"wall_s": time.time()}

    def apply_control_payload(self, payload: bytes | str) -> bool:
        self.handled += 1
        if self.fail is not None:
            raise self.fail
        self.bus_event("control_applied")
        return True

    def apply_injection_payload(self, payload: bytes | str, op_hint: str | None = None) -> bool:
        return self.apply_control_payload(payload)


@contextlib.asynccontextmanager
async def bridged(
    broker: Broker, service: BusService, **kw: Any
) -> AsyncIterator[tuple[MqttBridge, Recorder]]:
    settings = MqttSettings.from_url(broker.url(), env={})
    settings = MqttSettings(**{**settings.__dict__, **kw})
    bridge = MqttBridge(settings, service)
    stop = asyncio.Event()
    async with Recorder(broker) as rec:
        task = asyncio.create_task(bridge.run(stop))
        try:
            await rec.wait_for(lambda: rec.on("state"), 30.0, "first state")
            yield bridge, rec
        finally:
            stop.set()
            await asyncio.wait_for(task, 20.0)


@pytest.mark.parametrize(
    "error", [RecursionError("maximum recursion depth"), KeyError("x"), MemoryError()]
)
async def test_a_failing_handler_is_answered_and_the_session_goes_on(
    broker: Broker, error: BaseException
) -> None:
    service = BusService(fail=error)
    async with bridged(broker, service) as (bridge, rec):
        for topic in ("control", "obstacles/add", "obstacles/set"):
            n0 = len(rec.events("command_rejected"))
            await publish(broker, PREFIX + topic, b'{"avoidance": "off"}')

            def answered(n0: int = n0) -> bool:
                return len(rec.events("command_rejected")) > n0

            await rec.wait_for(answered, 30.0, f"command_rejected for {topic}")
            event = rec.events("command_rejected")[-1]
            assert event["topic"] == topic
            assert event["reason"].startswith(f"internal error: {type(error).__name__}")
        assert bridge.handler_errors == 3 and bridge.connects == 1
        # the same session still serves: a good message is applied
        service.fail = None
        await publish(broker, PREFIX + "control", b'{"avoidance": "on"}')
        await rec.wait_for(lambda: rec.events("control_applied"), 30.0, "control_applied")
        assert bridge.connects == 1


async def test_a_publisher_that_stops_is_detected_and_restarted(
    broker: Broker, monkeypatch: pytest.MonkeyPatch
) -> None:
    service = BusService()
    real = MqttBridge._publisher
    hung = asyncio.Event()
    release = asyncio.Event()

    async def stuck_once(self: MqttBridge, client: Any) -> None:
        if not hung.is_set():
            hung.set()
            # Stuck as issue 13 found it: never publishes, and swallows its cancellation
            # (until the test releases it, so that the loop's own shutdown can finish).
            while not release.is_set():
                with contextlib.suppress(asyncio.CancelledError):
                    await release.wait()
            return
        await real(self, client)

    monkeypatch.setattr(MqttBridge, "_publisher", stuck_once)
    async with Recorder(broker) as rec:
        settings = MqttSettings(
            **{**MqttSettings.from_url(broker.url(), env={}).__dict__, "publisher_stall_s": 2.0}
        )
        bridge = MqttBridge(settings, service)
        stop = asyncio.Event()
        task = asyncio.create_task(bridge.run(stop))
        try:
            # The first session never publishes state; the second one does.
            await rec.wait_for(lambda: rec.on("state"), 60.0, "state after the restart")
            assert bridge.stalls == 1 and bridge.connects == 2
            n = len(rec.on("state"))
            await rec.wait_for(lambda: len(rec.on("state")) >= n + 3, 30.0, "state flowing")
            # The stuck publisher is held by the bridge, not dropped unseen.
            assert len(bridge.abandoned) == 1
        finally:
            stop.set()
            await asyncio.wait_for(task, 20.0)
            release.set()
        await rec.wait_for(lambda: not bridge.abandoned, 10.0, "the stuck task to end")


@dataclass
class FailingSnapshotService(BusService):
    """A session breaks right after it said ``online``: the obstacle snapshot raises."""

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        raise RuntimeError("snapshot failed")


async def test_a_session_that_breaks_reads_offline_until_the_next_one(broker: Broker) -> None:
    """A broken session is dropped, not disconnected: the broker then publishes the last will,
    so the retained status reads ``offline`` while the bridge waits to reconnect, and stays
    so if the service stops meanwhile. (A clean DISCONNECT discards the will: under load, a
    publish that timed out left two vehicles' status ``online`` after their service exited.)"""
    settings = MqttSettings.from_url(broker.url(), env={})
    # A long backoff: the service stops while the bridge waits, before any reconnection.
    settings = MqttSettings(**{**settings.__dict__, "reconnect_min_s": 60.0})
    bridge = MqttBridge(settings, FailingSnapshotService())
    stop = asyncio.Event()
    async with Recorder(broker) as rec:
        task = asyncio.create_task(bridge.run(stop))
        try:
            await rec.wait_for(
                lambda: [m.text for m in rec.on("status")] == ["online", "offline"],
                30.0,
                "online, then the will's offline",
            )
            assert bridge.connects == 1 and not bridge.connected
        finally:
            stop.set()
            await asyncio.wait_for(task, 20.0)
    async with Recorder(broker, PREFIX + "status") as late:  # a subscriber that comes later
        await late.wait_for(lambda: late.on("status"), 10.0, "the retained status")
        assert [(m.text, m.retain) for m in late.on("status")] == [("offline", True)]


async def test_retained_obstacles_republished_at_a_bounded_rate(broker: Broker) -> None:
    """Issue 13: after a 2,500-obstacle set every change republished the whole list. Now a
    burst of changes costs one publication per interval, and the newest list wins."""
    obstacles = [
        {"id": f"o{i}", "kind": "cylinder", "center_ne": [i, 0], "radius_m": 1, "height_m": 9}
        for i in range(200)
    ]
    service = BusService(obstacles=obstacles)
    async with bridged(broker, service, obstacles_min_interval_s=1.0) as (_, rec):
        await rec.wait_for(lambda: rec.on("obstacles"), 30.0, "retained obstacles on connect")
        n0 = len(rec.on("obstacles"))
        t0 = time.monotonic()
        for k in range(150):  # 150 changes in one burst
            service.emit("obstacles", {"obstacles": obstacles[: 200 - k]})
            await asyncio.sleep(0)
        newest = json.loads(json.dumps({"obstacles": obstacles[:51]}))

        def newest_seen() -> bool:
            got = rec.on("obstacles")
            return len(got) > n0 and got[-1].json() == newest

        await rec.wait_for(newest_seen, 30.0, "the newest obstacle list")
        elapsed = time.monotonic() - t0
        published = len(rec.on("obstacles")) - n0
        # one right away (the interval since connect may be over), then one per second
        assert 1 <= published <= 2 + elapsed / 1.0, (published, elapsed)
        assert published < 20


def test_real_service_obstacle_snapshot_is_what_the_stand_in_serves() -> None:
    """The stand-in's surface matches the real service's (names the bridge calls)."""
    names = (
        "listeners",
        "target_system",
        "vehicle_sysid",
        "bus_event",
        "obstacles_snapshot",
        "state_snapshot",
        "apply_control_payload",
        "apply_injection_payload",
    )
    from gcs_guidance.shell.service import ServiceConfig

    svc = GuidanceService(ServiceConfig("udpin:127.0.0.1:0", load_scenario("flight-test")))
    for name in names:
        assert hasattr(svc, name) and hasattr(BusService(), name), name
