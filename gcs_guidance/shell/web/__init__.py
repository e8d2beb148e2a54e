"""The live page: ``--http HOST:PORT`` on ``run`` and ``sim`` serves it from the service's own
event loop (aiohttp): static HTML/JS/CSS shipped in this package and one WebSocket, ``/ws``,
carrying JSON. Schema: docs/live-view.md.

Every WebSocket message is ``{"topic": T, "payload": P}``. For ``state``, ``plan``,
``obstacles`` and ``events`` P is exactly the MQTT payload of that topic (the service's own
builders); ``hello``, ``geometry``, ``mission``, ``track`` and ``polar`` are the page's own
(``messages``). The page sends ``control``, ``obstacles/add`` and ``obstacles/remove`` with the
MQTT payloads; they go to the same ``GuidanceService`` methods the MQTT bridge calls, so they
are validated alike and answered with the same events. The server is written against the
service's live-page port (``shell/ports.py``: ``WebHost``), and never imports the service;
whoever composes them (``run``, ``sim``) attaches it as the service's ``web``.

Guidance never waits for a browser: the service's listeners only append to each client's
bounded queue (the oldest message is dropped when it is full, and counted); one sender task
per client drains it. The newest ``obstacles``, ``mission`` and ``geometry`` are never dropped,
so a slow page never loses the current obstacle set (one of each is queued at most).

Who may control: on a loopback address anyone who reaches the page, unless a token is set
(``--http-token`` or ``GCS_HTTP_TOKEN``); on any other address only with the token, and
without one the page is read-only. A WebSocket opened by a page of another origin (a
browser on some other site) is refused.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import math
import os
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from gcs_guidance._version import __version__
from gcs_guidance.core.engine import FrameResult
from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.mqtt import CONTROL_TOPIC, INJECTION_TOPICS, encode_json
from gcs_guidance.shell.ports import WebHost
from gcs_guidance.shell.web.messages import (
    geometry_message,
    mission_message,
    polar_message,
    track_message,
)
from virtual_obstacles.injection import MAX_PAYLOAD_BYTES

log = logging.getLogger("gcs_guidance.web")

TOKEN_ENV = "GCS_HTTP_TOKEN"
#: Topics the page may send (the MQTT command topics, same payloads).
COMMAND_TOPICS = (CONTROL_TOPIC, *INJECTION_TOPICS)
#: Topics of which only the newest matters: one queued at most, never dropped.
LATEST_TOPICS = ("geometry", "mission", "obstacles")
#: Events replayed to a page that connects (the transition log it has missed).
EVENT_HISTORY = 200
STATIC_FILES = {
    "index.html": "text/html",
    "app.js": "text/javascript",
    "style.css": "text/css",
}


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and addresses in 127.0.0.0/8 or ``::1``; False for the rest,
    including ``0.0.0.0``, ``::`` and host names (which may resolve anywhere)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class WebSettings:
    """Where the page is served and who may use its controls. Build with ``parse``.

    ``token`` never appears in ``repr`` or logs. ``queue_size``: messages queued per page
    before the oldest are dropped. ``state_rate_hz`` / ``polar_rate_hz``: wall-clock rates of
    ``state`` and ``polar`` messages (the vehicle moves smoothly; frames beyond the rate are
    skipped, not queued)."""

    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = field(default=None, repr=False)
    queue_size: int = 256
    state_rate_hz: float = 10.0
    polar_rate_hz: float = 5.0

    @classmethod
    def parse(
        cls, address: str, token: str | None = None, env: Mapping[str, str] | None = None
    ) -> WebSettings:
        """``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0 picks a free one); a bare ``PORT``
        or ``:PORT`` is on 127.0.0.1 (loopback by default). ``token`` defaults to
        ``GCS_HTTP_TOKEN`` from ``env``. Raises ``ConfigError`` naming the part."""
        env = os.environ if env is None else env
        text = address.strip()
        if text.isdigit():
            text = "127.0.0.1:" + text
        elif text.startswith(":") and text[1:].isdigit():
            text = "127.0.0.1" + text
        if "://" in text:
            raise ConfigError(f"--http {address!r}: give HOST:PORT (127.0.0.1:8080), not a URL")
        host, sep, port_text = text.rpartition(":")
        if not sep or not host:
            raise ConfigError(f"--http {address!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
        if host.startswith("["):
            if not host.endswith("]"):
                raise ConfigError(f"--http {address!r}: unclosed '[' in the IPv6 address")
            host = host[1:-1]
        elif ":" in host:
            raise ConfigError(f"--http {address!r}: write an IPv6 address in brackets, [::1]:8080")
        try:
            port = int(port_text)
        except ValueError:
            raise ConfigError(f"--http {address!r}: port: not a number: {port_text!r}") from None
        if not 0 <= port < 65536:
            raise ConfigError(f"--http {address!r}: port: must be 0..65535, got {port}")
        if token is None:
            token = env.get(TOKEN_ENV) or None
        if token is not None and not token.strip():
            raise ConfigError("--http-token: empty")
        return cls(host=host, port=port, token=token)

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    @property
    def read_only_reason(self) -> str | None:
        """Why nobody may control the vehicle from the page (None: the token decides)."""
        if self.token is None and not self.loopback:
            return (
                f"read-only: the page is served on {self.host}, which is not a loopback"
                f" address, and no --http-token (or {TOKEN_ENV}) was given"
            )
        return None

    def may_control(self, token: str | None) -> tuple[bool, str | None]:
        """(allowed, reason refused) for a page that presented ``token``."""
        reason = self.read_only_reason
        if reason is not None:
            return False, reason
        if self.token is None:
            return True, None
        if token is None or not hmac.compare_digest(token.encode(), self.token.encode()):
            return False, "the controls need the page's token (open the page with ?token=...)"
        return True, None


class WebClient:
    """One connected page: a bounded queue of (topic, JSON text), drained in order by its
    sender task. When it is full the oldest message goes, except that the one queued
    ``LATEST_TOPICS`` message of each topic is never dropped, only replaced by a newer one
    (which then takes its turn at the back)."""

    def __init__(self, ws: web.WebSocketResponse, queue_size: int, may_control: bool) -> None:
        self.ws = ws
        self.queue_size = max(len(LATEST_TOPICS) + 1, queue_size)
        self.queue: deque[tuple[str, str]] = deque()
        self.wake = asyncio.Event()
        self.may_control = may_control
        self.refusal: str | None = None
        self.dropped = 0
        self.sent = 0
        self.closed = False

    def put(self, text: str, topic: str) -> None:
        if topic in LATEST_TOPICS:
            for i, (queued, _) in enumerate(self.queue):
                if queued == topic:
                    del self.queue[i]
                    break
        if len(self.queue) >= self.queue_size:
            oldest = next(i for i, (t, _) in enumerate(self.queue) if t not in LATEST_TOPICS)
            del self.queue[oldest]
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 500 == 0:
                log.warning("web page too slow: %d messages dropped so far", self.dropped)
        self.queue.append((topic, text))
        self.wake.set()

    async def drain(self) -> None:
        """Send until the page goes away (each send waits for that page's socket only)."""
        while not self.closed:
            await self.wake.wait()
            self.wake.clear()
            while self.queue:
                _, text = self.queue.popleft()
                await self.ws.send_str(text)
                self.sent += 1


def _envelope(topic: str, payload: Any) -> str:
    return encode_json({"topic": topic, "payload": payload}).decode("utf-8")


class WebServer:
    """Serves the page for one ``GuidanceService`` (any :class:`WebHost`): ``await
    start()``, ``await stop()``; a ``LivePage`` (``shell/ports.py``) for the service.

    ``url`` is where it listens once started (with the real port when 0 was asked)."""

    def __init__(self, settings: WebSettings, service: WebHost) -> None:
        self.settings = settings
        self.service = service
        self.clients: set[WebClient] = set()
        self.events: deque[str] = deque(maxlen=EVENT_HISTORY)
        self.port: int | None = None
        self.page_messages_refused = 0  # refused messages from the page (not MAVLink)
        self._runner: web.AppRunner | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._next_polar_s = -math.inf
        self._mission_key: object = None
        self._geometry_text: str | None = None

    @property
    def url(self) -> str:
        host = f"[{self.settings.host}]" if ":" in self.settings.host else self.settings.host
        return f"http://{host}:{self.port if self.port is not None else self.settings.port}/"

    # -- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/static/{name}", self._static)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, self.settings.host, self.settings.port)
        try:
            await site.start()
        except OSError as err:
            await runner.cleanup()
            raise ConfigError(
                f"--http {self.settings.host}:{self.settings.port}: cannot listen: {err}"
            ) from err
        self._runner = runner
        server = getattr(site, "_server", None)
        sockets = getattr(server, "sockets", None) or []
        if sockets:
            self.port = int(sockets[0].getsockname()[1])
        self.service.listeners.append(self._on_bus)
        self.service.frame_listeners.append(self._on_frame)
        self._tasks.append(asyncio.create_task(self._state_loop(), name="web-state"))
        reason = self.settings.read_only_reason
        token = " (controls need the token)" if self.settings.token else ""
        log.warning("live page on %s%s", self.url, f" ({reason})" if reason else token)

    async def stop(self) -> None:
        """Close every page and the listening socket (what was queued is sent first, for
        up to a second: the hand-back events)."""
        for listeners, fn in (
            (self.service.listeners, self._on_bus),
            (self.service.frame_listeners, self._on_frame),
        ):
            with contextlib.suppress(ValueError):
                listeners.remove(fn)  # type: ignore[arg-type]
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()
        deadline = time.monotonic() + 1.0
        while any(c.queue for c in self.clients) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        for client in list(self.clients):
            # Bounded: a page whose socket is stuck must not hold the shutdown.
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.ws.close(message=b"service stopping"), 2.5)
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    # -- from the service (synchronous, never blocks) -------------------------------------------
    def _broadcast(self, topic: str, payload: Any) -> None:
        if not self.clients and topic != "events":
            return
        text = _envelope(topic, payload)
        if topic == "events":
            self.events.append(text)
        for client in list(self.clients):
            client.put(text, topic)

    def _on_bus(self, kind: str, payload: dict[str, Any]) -> None:
        if kind in ("state", "plan", "obstacles", "events"):
            self._broadcast(kind, payload)

    def _on_frame(self, result: FrameResult) -> None:
        if not self.clients:
            return
        now = time.monotonic()
        if now < self._next_polar_s:
            return  # frames beyond the page's rate are skipped, never queued
        self._next_polar_s = now + 1.0 / self.settings.polar_rate_hz
        svc = self.service
        ms = svc.stats.engine_ms[-1] if svc.stats.engine_ms else None
        msg = polar_message(result, svc.engine.plan_obstacles, svc.avoidance_state, ms)
        self._broadcast("polar", msg)
        self._check_mission()

    def _check_mission(self) -> None:
        eng = self.service.engine
        target = eng.target()
        key = (eng.mission, target.seq if target is not None else None)
        if key != self._mission_key:
            self._mission_key = key
            self._broadcast("mission", mission_message(eng.mission, key[1]))

    async def _state_loop(self) -> None:
        period = 1.0 / self.settings.state_rate_hz
        while True:
            try:
                if self.clients:
                    self._broadcast("state", self.service.state_snapshot())
                    self._check_mission()
            except Exception:  # the page must never end guidance
                log.exception("web state update failed")
            await asyncio.sleep(period)

    # -- HTTP ------------------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return self._file("index.html", request)

    async def _static(self, request: web.Request) -> web.StreamResponse:
        return self._file(request.match_info["name"], request)

    @staticmethod
    def _file(name: str, request: web.Request) -> web.StreamResponse:
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        data = resources.files(__package__).joinpath("static", name).read_bytes()
        # Only our own files and our own socket; never inside another site's frame (a page
        # that frames the controls could trick an operator into clicking them).
        policy = (
            f"default-src 'self'; connect-src 'self' ws://{request.host} wss://{request.host};"
            " img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
        )
        return web.Response(
            body=data,
            content_type=STATIC_FILES[name],
            charset="utf-8",
            headers={
                "Cache-Control": "no-cache",
                "X-Content-Type-Options": "nosniff",
                "X-Frame-Options": "DENY",
                "Content-Security-Policy": policy,
            },
        )

    def _hello(self, client: WebClient) -> dict[str, Any]:
        svc = self.service
        return {
            "version": __version__,
            "scenario": svc.config.scenario.name,
            "command": svc.engine.config.command,
            "avoidance_enabled": svc.engine.config.avoidance_enabled,
            "controls": {
                "allowed": client.may_control,
                "reason": client.refusal,
                "token_required": self.settings.token is not None,
            },
            "queue_size": self.settings.queue_size,
            "state_rate_hz": self.settings.state_rate_hz,
            "polar_rate_hz": self.settings.polar_rate_hz,
        }

    @staticmethod
    def _cross_origin(request: web.Request) -> bool:
        """A browser page of another site opening our socket (its Origin is not us)."""
        origin = request.headers.get("Origin")
        if origin is None:
            return False  # not a browser page: a script, which could send anything anyway
        parts = urlsplit(origin)
        return parts.netloc.lower() != (request.host or "").lower()

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        if self._cross_origin(request):
            log.warning("refused a WebSocket from origin %s", request.headers.get("Origin"))
            raise web.HTTPForbidden(text="cross-origin WebSocket refused")
        ws = web.WebSocketResponse(
            compress=False, heartbeat=None, timeout=2.0, max_msg_size=MAX_PAYLOAD_BYTES + 4096
        )
        await ws.prepare(request)
        allowed, reason = self.settings.may_control(request.query.get("token"))
        client = WebClient(ws, self.settings.queue_size, allowed)
        client.refusal = reason
        # What the page needs to draw at once, then the live stream.
        svc = self.service
        client.put(_envelope("hello", self._hello(client)), "hello")
        if self._geometry_text is None:
            self._geometry_text = _envelope("geometry", geometry_message(svc.engine.geometry))
        client.put(self._geometry_text, "geometry")
        target = svc.engine.target()
        mission = mission_message(svc.engine.mission, target.seq if target else None)
        client.put(_envelope("mission", mission), "mission")
        client.put(_envelope("obstacles", {"obstacles": svc.obstacles_snapshot()}), "obstacles")
        client.put(_envelope("track", track_message(svc.stats.trajectory)), "track")
        for text in self.events:
            client.put(text, "events")
        client.put(_envelope("state", svc.state_snapshot()), "state")
        self.clients.add(client)
        sender = asyncio.create_task(self._send(client), name="web-sender")
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._command(client, msg.data)
                elif msg.type == WSMsgType.ERROR:
                    break
        finally:
            client.closed = True
            client.wake.set()
            self.clients.discard(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        return ws

    async def _send(self, client: WebClient) -> None:
        with contextlib.suppress(ConnectionError, RuntimeError):  # the page went away
            await client.drain()

    # -- from the page -----------------------------------------------------------------------------
    def _refuse(self, client: WebClient, topic: str | None, reason: str) -> None:
        """Answer only the page that sent it, in the ``events`` shape (``command_rejected``,
        the bus's public name: the "command" is the page's message, not a MAVLink command)."""
        self.page_messages_refused += 1
        log.warning("web command refused (%s): %s", topic, reason)
        st = self.service.vehicle_view.state
        event = {
            "type": "command_rejected",
            "time_boot_s": st.time_boot_s if st is not None else None,
            "wall_s": self.service.clock.wall(),
            "topic": topic,
            "reason": reason,
        }
        client.put(_envelope("events", event), "events")

    def _command(self, client: WebClient, text: str) -> None:
        try:
            doc = json.loads(text)
        except RecursionError:
            return self._refuse(client, None, "invalid JSON: nested too deeply")
        except ValueError as err:
            return self._refuse(client, None, f"invalid JSON: {err}")
        if not isinstance(doc, dict) or set(doc) != {"topic", "payload"}:
            return self._refuse(
                client, None, 'a command is {"topic": ..., "payload": {...}} and nothing else'
            )
        topic = doc["topic"]
        if topic not in COMMAND_TOPICS:
            return self._refuse(
                client, str(topic), f"unknown topic (known: {', '.join(COMMAND_TOPICS)})"
            )
        if not client.may_control:
            return self._refuse(client, topic, client.refusal or "controls are off")
        payload = json.dumps(doc["payload"])
        try:
            if topic == CONTROL_TOPIC:
                self.service.apply_control_payload(payload)
            else:
                self.service.apply_injection_payload(payload, op_hint=INJECTION_TOPICS[topic])
        except Exception:  # the service answers bad input with events; anything else is a bug
            log.exception("web command %s failed", topic)
