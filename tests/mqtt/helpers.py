"""Test helpers: a recording MQTT subscriber that reconnects by itself, and process control."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiomqtt

from tests.mqtt.broker import Broker


@dataclass(frozen=True)
class Received:
    wall_s: float
    session: int  # 1 for the first connection of the recorder, 2 after one reconnect, ...
    topic: str
    payload: bytes
    retain: bool

    @property
    def text(self) -> str:
        return self.payload.decode("utf-8", errors="replace")

    def json(self) -> Any:
        return json.loads(self.payload)


class Recorder:
    """Subscribes to ``topic`` and keeps every message; reconnects (every 0.2 s) when the
    broker goes away. Use as ``async with Recorder(broker) as rec:``."""

    def __init__(self, broker: Broker, topic: str = "gcs/#") -> None:
        self.broker = broker
        self.topic = topic
        self.messages: list[Received] = []
        self.session = 0
        self.connected = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Recorder:
        self._task = asyncio.create_task(self._run())
        await asyncio.wait_for(self.connected.wait(), timeout=10.0)
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await self._task

    async def _run(self) -> None:
        b = self.broker
        while True:
            try:
                async with aiomqtt.Client(
                    b.host,
                    b.port,
                    username=b.user,
                    password=b.password,
                    timeout=3.0,
                    tls_context=b.tls_context(),
                ) as client:
                    await client.subscribe(self.topic, qos=1)
                    self.session += 1
                    self.connected.set()
                    async for m in client.messages:
                        payload = m.payload if isinstance(m.payload, bytes) else b""
                        self.messages.append(
                            Received(time.time(), self.session, str(m.topic), payload, m.retain)
                        )
            except aiomqtt.MqttError:
                self.connected.clear()
                await asyncio.sleep(0.2)

    def on(self, suffix: str, session: int | None = None) -> list[Received]:
        return [
            m
            for m in self.messages
            if m.topic.endswith("/" + suffix) and (session is None or m.session >= session)
        ]

    def events(self, event_type: str | None = None) -> list[dict[str, Any]]:
        out = [m.json() for m in self.on("events")]
        return [e for e in out if event_type is None or e.get("type") == event_type]

    async def wait_for(
        self, predicate: Callable[[], Any], timeout_s: float = 20.0, what: str = "condition"
    ) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            await asyncio.sleep(0.02)
        seen = sorted({m.topic for m in self.messages})
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; topics {seen}")


async def publish(broker: Broker, topic: str, payload: bytes | str, retain: bool = False) -> None:
    async with aiomqtt.Client(
        broker.host,
        broker.port,
        username=broker.user,
        password=broker.password,
        timeout=5.0,
        tls_context=broker.tls_context(),
    ) as client:
        await client.publish(topic, payload, qos=1, retain=retain)


def spawn(args: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    """Start a process with its output in ``log``; stop it with ``terminate``/``kill``."""
    with log.open("wb") as out:
        return subprocess.Popen(
            args,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )


def stop_process(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> int:
    """Send ``sig`` to this one process, wait (SIGKILL after 10 s); the exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return int(proc.returncode)


class Gate:
    """A lockstep ``SimOptions.pace``: at most ``speedup`` simulated seconds per wall second
    (``max_speed_pace``, so bus work spans the flight), and held at the first settled step
    where ``when(t)`` is true until ``release()``. A test injects at a chosen moment of the
    flight's own time this way, on a loaded machine as on a quiet one: the flight is the
    same, only slower."""

    def __init__(self, speedup: float) -> None:
        from gcs_guidance.shell.sim import max_speed_pace

        self._pace = max_speed_pace(speedup)
        self.when: Callable[[float], bool] | None = None
        self.held = asyncio.Event()
        self._open = asyncio.Event()
        self._open.set()
        self.held_at_s: float | None = None

    async def __call__(self, time_s: float) -> None:
        if self.when is not None and self.when(time_s):
            self.when = None
            self.held_at_s = time_s
            self._open.clear()
            self.held.set()
        await self._open.wait()
        await self._pace(time_s)

    def release(self) -> None:
        self._open.set()
