"""A live page served for a real (not running) ``GuidanceService``, and a client that reads it."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator, Callable
from contextlib import AsyncExitStack, asynccontextmanager
from typing import Any

import aiohttp

from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from gcs_guidance.shell.web import WebServer, WebSettings
from virtual_obstacles.scenario import load_scenario

#: Generous: the machine may be loaded; nothing waits this long when things work.
WAIT_S = 60.0


def make_service(scenario: str = "single-on-path") -> GuidanceService:
    return GuidanceService(
        ServiceConfig(connect="udpin:127.0.0.1:0", scenario=load_scenario(scenario))
    )


@asynccontextmanager
async def serving(
    settings: WebSettings, service: GuidanceService | None = None
) -> AsyncIterator[tuple[WebServer, GuidanceService]]:
    service = service or make_service()
    server = WebServer(settings, service)
    await server.start()
    try:
        yield server, service
    finally:
        await server.stop()


def ws_url(server: WebServer, query: str = "") -> str:
    return f"ws://127.0.0.1:{server.port}/ws{query}"


async def next_message(
    ws: aiohttp.ClientWebSocketResponse,
    match: Callable[[dict[str, Any]], bool] = lambda m: True,
    timeout_s: float = WAIT_S,
) -> dict[str, Any]:
    """The next message for which ``match`` holds (others are skipped)."""

    async def find() -> dict[str, Any]:
        while True:
            msg = await ws.receive()
            if msg.type != aiohttp.WSMsgType.TEXT:
                raise AssertionError(f"socket ended: {msg.type} {msg.data!r}")
            doc: dict[str, Any] = json.loads(msg.data)
            if match(doc):
                return doc

    return await asyncio.wait_for(find(), timeout_s)


def event(kind: str) -> Callable[[dict[str, Any]], bool]:
    return lambda m: m["topic"] == "events" and m["payload"]["type"] == kind


async def command(ws: aiohttp.ClientWebSocketResponse, topic: str, payload: Any) -> None:
    await ws.send_str(json.dumps({"topic": topic, "payload": payload}))


@asynccontextmanager
async def connected(
    settings: WebSettings, query: str = "", **ws_options: Any
) -> AsyncIterator[tuple[WebServer, GuidanceService, aiohttp.ClientWebSocketResponse]]:
    """A served page and one WebSocket client on it."""
    async with AsyncExitStack() as stack:
        server, service = await stack.enter_async_context(serving(settings))
        http = await stack.enter_async_context(aiohttp.ClientSession())
        ws = await stack.enter_async_context(http.ws_connect(ws_url(server, query), **ws_options))
        yield server, service, ws
