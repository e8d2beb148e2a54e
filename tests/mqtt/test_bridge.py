"""The MQTT bridge in `sim` against a private Mosquitto: mid-flight injection, invalid
messages, a wrong password, a broker restart (real sockets everywhere)."""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import Awaitable, Callable
from typing import Any

import aiomqtt
import numpy as np
import pytest

from gcs_guidance.shell.mqtt import MqttSettings
from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.session import payload_digest
from gcs_guidance.shell.sim import SimOptions, max_speed_pace, run_sim
from sitl.shell.endpoint import SitlEndpoint
from tests.mqtt.broker import Broker
from tests.mqtt.helpers import Gate, Recorder, publish
from virtual_obstacles.solids import obstacle_from_fields
from virtual_obstacles.world import World

PREFIX = "gcs/sys1/"
pytestmark = pytest.mark.timeout(90)

Side = Callable[[SitlEndpoint, GuidanceService], Awaitable[None]]


class Script:
    """Wraps a mid-flight test script for ``SimOptions.on_started``: ``run_sim`` cancels it and
    swallows its errors when the flight ends, so keep them and whether it finished."""

    def __init__(self, body: Side) -> None:
        self.body = body
        self.errors: list[BaseException] = []
        self.finished = False

    async def __call__(self, sitl: SitlEndpoint, service: GuidanceService) -> None:
        try:
            await self.body(sitl, service)
            self.finished = True
        except Exception as exc:
            self.errors.append(exc)
            raise

    def check(self) -> None:
        if self.errors:
            raise self.errors[0]
        assert self.finished, "the flight ended before the test script did"


def settings(broker: Broker, **kw: Any) -> MqttSettings:
    return MqttSettings.from_url(broker.url(), env={}, **kw)


def online(rec: Recorder, session: int = 1) -> bool:
    st = rec.on("status", session)
    return bool(st) and st[-1].text == "online"


async def test_mid_flight_box_injection_is_avoided(broker: Broker) -> None:
    sent: dict[str, Any] = {}

    gate = Gate(speedup=10.0)

    async def inject_ahead(sitl: SitlEndpoint, service: GuidanceService) -> None:
        await rec.wait_for(lambda: online(rec), what="status online")
        # The flight holds while the box goes over the bus (lockstep): it is then 200 m
        # ahead when the service gets it, however slow the machine.
        gate.when = lambda t: service.mission_ready and t > 4.0
        await asyncio.wait_for(gate.held.wait(), 60.0)
        tel = service.telemetry()
        assert tel is not None
        n, e, _ = tel.pos_ned
        ahead = 200.0
        center = [n + ahead * math.cos(tel.course_rad), e + ahead * math.sin(tel.course_rad)]
        # No "op": the obstacles/add topic supplies it.
        msg = {
            "id": "INJ",
            "kind": "box",
            "center_ne": [round(v, 1) for v in center],
            "size_m": [30.0, 30.0],
            "yaw_deg": 0.0,
            "height_m": 100.0,
        }
        sent.update(msg=msg, vehicle_ne=(n, e))
        await publish(broker, PREFIX + "obstacles/add", json.dumps(msg))
        await rec.wait_for(lambda: rec.events("injection_applied"), 30.0, "injection_applied")
        gate.release()

    script = Script(inject_ahead)
    async with Recorder(broker) as rec:
        res = await run_sim(
            SimOptions(
                scenario="empty",
                mqtt=settings(broker),
                on_started=script,
                pacing="lockstep",
                pace=gate,
            )
        )
        await rec.wait_for(lambda: rec.on("status") and rec.on("status")[-1].text == "offline")
    script.check()
    report = res.report
    (applied,) = [e for e in rec.events("injection_applied") if e["id"] == "INJ"]
    assert applied["op"] == "add" and applied["obstacles"] == 1
    assert report["reached_goal"], report["transitions"]
    assert report["collisions"] == 0
    # The SITL only knows its scenario's obstacles: check the injected box against the true
    # track here. It was really on the path: the service took the vehicle round it.
    box = obstacle_from_fields(sent["msg"], "INJ", "")
    clearance = World([box]).horizontal_clearances_m(res.true_track_ned[:, 1:3])
    assert float(np.min(clearance)) > 5.0
    assert "GUIDED" in [m for _, m in report["mode_changes"]]
    assert report["transitions"], "the injected box never made the service avoid"
    retained = rec.on("obstacles")[-1].json()
    assert [o["id"] for o in retained["obstacles"]] == ["INJ"]
    assert rec.on("plan") and rec.on("state")
    state = rec.on("state")[-1].json()
    assert {"pos_ned_m", "lat_deg", "lon_deg", "mode", "avoidance", "link"} <= set(state)


BAD_BOX = {"kind": "box", "center_ne": [300.0, 300.0], "size_m": [20.0, 20.0], "height_m": 50.0}


async def test_invalid_messages_rejected_with_reasons(broker: Broker) -> None:
    answers: list[tuple[str, dict[str, Any]]] = []
    retained: dict[str, Any] = {}

    async def send(topic: str, payload: str | bytes, event_type: str) -> dict[str, Any]:
        digest = payload_digest(payload)
        n0 = len(rec.events(event_type))
        await publish(broker, PREFIX + topic, payload)

        def answer() -> dict[str, Any] | None:
            new = rec.events(event_type)[n0:]
            if event_type == "control_rejected":
                return new[0] if new else None
            return next((e for e in new if e.get("digest") == digest), None)

        event: dict[str, Any] = await rec.wait_for(answer, 10.0, f"{event_type} for {payload!r}")
        return event

    async def script_body(sitl: SitlEndpoint, service: GuidanceService) -> None:
        await rec.wait_for(lambda: online(rec) and rec.on("obstacles"), what="online + obstacles")
        retained["before"] = rec.on("obstacles")[-1].json()
        await sitl.wait_for(lambda: service.telemetry() is not None, 20.0)
        tel = service.telemetry()
        assert tel is not None
        n, e, _ = tel.pos_ned
        cases: list[tuple[str, str, str | bytes]] = [
            ("bad json", "obstacles/add", b'{"op": "add", "id": "J1", '),
            ("unknown field", "obstacles/add", json.dumps({"id": "U1", **BAD_BOX, "colour": 1})),
            (
                "negative size",
                "obstacles/add",
                json.dumps({"id": "N1", **BAD_BOX, "size_m": [-20.0, 20.0]}),
            ),
            (
                "on the vehicle",
                "obstacles/add",
                json.dumps({"id": "V1", **BAD_BOX, "center_ne": [n, e], "size_m": [300.0, 300.0]}),
            ),
            ("duplicate id", "obstacles/add", json.dumps({"id": "A", **BAD_BOX})),
            ("wrong topic", "obstacles/add", json.dumps({"op": "remove", "id": "A"})),
            ("unknown id", "obstacles/remove", json.dumps({"id": "nope"})),
            ("bad set", "obstacles/set", json.dumps({"obstacles": [{"id": "S", "kind": "x"}]})),
        ]
        for name, topic, payload in cases:
            answers.append((name, await send(topic, payload, "injection_rejected")))
        controls: list[tuple[str, str | bytes]] = [
            ("control value", json.dumps({"avoidance": "maybe"})),
            ("control field", json.dumps({"avoidance": "on", "speed": 3})),
            ("control json", b"avoid!"),
        ]
        for name, payload in controls:
            answers.append((name, await send("control", payload, "control_rejected")))
        # A valid control message is answered and switches avoidance off and on again.
        for value in ("off", "on"):
            n0 = len(rec.events("control_applied"))
            await publish(broker, PREFIX + "control", json.dumps({"avoidance": value}))

            def applied(n0: int = n0) -> bool:
                return len(rec.events("control_applied")) > n0

            await rec.wait_for(applied, 10.0, value)
            retained[f"avoidance_{value}"] = service.engine.config.avoidance_enabled
        await asyncio.sleep(0.3)
        async with Recorder(broker, PREFIX + "obstacles") as fresh:
            await fresh.wait_for(lambda: fresh.messages, 5.0, "retained obstacles")
            retained["after"] = fresh.messages[-1]
        retained["world"] = [o.id for o in service.world.obstacles]

    script = Script(script_body)
    async with Recorder(broker) as rec:
        await run_sim(
            SimOptions(
                scenario="flight-test",
                mqtt=settings(broker),
                on_started=script,
                pacing="lockstep",
                pace=max_speed_pace(5.0),  # the flight spans the bus exchanges
                time_limit_s=90.0,
            )
        )
    script.check()
    got = dict(answers)
    expect_id = {
        "bad json": None,
        "unknown field": "U1",
        "negative size": "N1",
        "on the vehicle": "V1",
        "duplicate id": "A",
        "wrong topic": "A",
        "unknown id": "nope",
        "bad set": "S",
    }
    expect_reason = {
        "bad json": "invalid JSON",
        "unknown field": "colour",
        "negative size": "size_m",
        "on the vehicle": "encloses the vehicle",
        "duplicate id": "already exists",
        "wrong topic": "topic expects",
        "unknown id": "no such obstacle",
        "bad set": "kind",
        "control value": "maybe",
        "control field": "speed",
        "control json": "invalid JSON",
    }
    for name, reason in expect_reason.items():
        assert reason in got[name]["reason"], (name, got[name])
        if name in expect_id:
            assert got[name]["id"] == expect_id[name], (name, got[name])
    assert not rec.events("injection_applied")
    assert (retained["avoidance_off"], retained["avoidance_on"]) == (False, True)
    assert [e["enabled"] for e in rec.events("avoidance")] == [False, True]
    # Nothing changed: the retained set (as a new subscriber gets it) and the service's world.
    after = retained["after"]
    assert after.retain and after.json() == retained["before"]
    assert [o["id"] for o in after.json()["obstacles"]] == ["A", "B", "C"]
    assert retained["world"] == ["A", "B", "C"]


async def test_wrong_password_refused_and_guidance_goes_on(
    broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    with pytest.raises(aiomqtt.MqttCodeError) as refused:
        async with aiomqtt.Client(
            broker.host, broker.port, username=broker.user, password="wrong-pw", timeout=5
        ):
            pass
    assert "not authori" in str(refused.value).lower()

    caplog.set_level(logging.DEBUG, logger="gcs_guidance")
    bad = MqttSettings.from_url(broker.url(password="wrong-pw"), env={})
    # Lockstep: the refusal comes at the first connect, and the flight is then the same on a
    # loaded machine as on a quiet one.
    res = await run_sim(SimOptions(scenario="flight-test", mqtt=bad, pacing="lockstep"))
    assert res.report["reached_goal"] and res.report["collisions"] == 0
    text = caplog.text
    assert "refused" in text and "check the MQTT username and password" in text, text[-2000:]
    assert "wrong-pw" not in text
    assert "gcs:***@" in text


async def test_broker_restart_mid_flight(broker: Broker) -> None:
    marks: dict[str, float] = {}

    async def restart(sitl: SitlEndpoint, service: GuidanceService) -> None:
        await rec.wait_for(lambda: len(rec.on("state")) >= 2, what="state before the restart")
        await asyncio.to_thread(broker.kill)
        marks["killed_sim_s"] = sitl.sim_time_s
        await asyncio.sleep(1.0)
        await asyncio.to_thread(broker.start)
        marks["restarted_sim_s"] = sitl.sim_time_s
        # The recorder reconnects by itself (session 2); the service must come back too.
        await rec.wait_for(lambda: online(rec, 2), 15.0, "online after the restart")
        await rec.wait_for(lambda: len(rec.on("state", 2)) >= 2, 10.0, "state after restart")
        marks["resumed_sim_s"] = sitl.sim_time_s

    script = Script(restart)
    async with Recorder(broker) as rec:
        res = await run_sim(
            SimOptions(
                scenario="flight-test",
                mqtt=settings(broker),
                on_started=script,
                # Lockstep, at most 5x: the broker is away mid-flight, and the flight is the
                # same however loaded the machine (realtime at 5x collided under load).
                pacing="lockstep",
                pace=max_speed_pace(5.0),
            )
        )
    script.check()
    assert res.report["reached_goal"] and res.report["collisions"] == 0, res.report
    assert rec.session >= 2
    # Persistence is off: the retained status and obstacles after the restart were published
    # again by the service.
    assert [o["id"] for o in rec.on("obstacles", 2)[-1].json()["obstacles"]] == ["A", "B", "C"]
    assert marks["resumed_sim_s"] < res.report["sim_time_s"]
    # Guidance went on while the broker was away: the flight went on and needed no help.
    assert marks["restarted_sim_s"] > marks["killed_sim_s"]
