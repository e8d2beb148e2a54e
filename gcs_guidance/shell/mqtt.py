"""MQTT bus adapter (aiomqtt 2.x): telemetry, plan, obstacles and events out; obstacle
injections and the avoidance switch in.

Topics, under the prefix ``gcs/<vehicle_id>/`` (``vehicle_id`` defaults to ``sys<sysid>``):

=================  =========  ===  ========  ===========================================
topic              direction  QoS  retained  payload (JSON unless noted)
=================  =========  ===  ========  ===========================================
``state``          out        0    no        ``GuidanceService.state_snapshot()`` at 2 Hz
``plan``           out        0    no        the service's plan (on each changed replan)
``obstacles``      out        1    yes       ``{"obstacles": [...]}`` on connect + change
``events``         out        1    no        ``{"type": ..., "time_boot_s", "wall_s", ...}``
``status``         out        1    yes       text ``online`` / ``offline`` (also the will)
``obstacles/set``  in         1    -         injection ``op: set`` (op may be omitted)
``obstacles/add``  in         1    -         injection ``op: add`` or ``op: move``
``obstacles/remove`` in       1    -         injection ``op: remove`` (op may be omitted)
``control``        in         1    -         ``{"avoidance": "on" | "off"}``
=================  =========  ===  ========  ===========================================

The payloads' fields are listed once, in docs/live-view.md (the live page carries the same
payloads); tests/package/test_docs.py holds ``state`` and ``plan`` there to what the service
builds.

Guidance never waits on the broker: the service's listener callback only appends to a
bounded queue (the oldest message is dropped when it is full, and counted); one publisher
task drains it while connected. When the broker is down, refuses us or restarts, the bridge
reconnects with a doubling backoff (0.5 s to 5 s), subscribes again and republishes the
retained ``status`` and ``obstacles``.

Hostile or broken input never ends a session: every incoming message is handled inside one
boundary that answers any error, even an internal one, with a ``command_rejected`` event
(``topic``, ``reason``). That name is public (docs/live-view.md): its "command" is a message
sent to the service on the bus (a control or an injection), not a MAVLink command (those are
``protocol.commands``) nor an engine ``Request``. A publisher that stops publishing while
messages wait (a task stuck, a connection that accepts nothing) is detected after
``publisher_stall_s`` (10 s) and the session is restarted like a lost connection. The retained
obstacle list goes out on connect and then at most once per ``obstacles_min_interval_s``
(1 s), the newest list only: a burst of injections costs one publication a second, whatever
its size (at most 200 obstacles, about 30 KB).

The vehicle id in the default prefix is fixed when the bridge starts (subscribers must not
see topics move): ``--vehicle-id`` if given, else ``sys<--target-system>``, else ``sys1``
(the ArduPilot and SITL default). If the tracked vehicle turns out to have another sysid, a
warning says so; pass ``--vehicle-id`` or ``--target-system`` for such a vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import aiomqtt

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.bus import BusHost
from mavcommon.mqtt_url import MqttUrlError, display_url, parse_broker_url, redact, tls_context

log = logging.getLogger("gcs_guidance.mqtt")

#: Topic suffix -> the injection op hint handed to ``apply_injection_payload``.
INJECTION_TOPICS = {"obstacles/set": "set", "obstacles/add": "add", "obstacles/remove": "remove"}
CONTROL_TOPIC = "control"
# Outgoing topic suffix -> (QoS, retained). Telemetry is QoS 0: a lost state message is
# replaced half a second later, and QoS 1 would make the publisher wait for each PUBACK.
OUT_TOPICS: dict[str, tuple[int, bool]] = {
    "state": (0, False),
    "plan": (0, False),
    "events": (1, False),
    "obstacles": (1, True),
    "status": (1, True),
}


def _check_topic_part(value: str, name: str, url: str) -> str:
    if not value or any(c in value for c in "+#\0"):
        raise ConfigError(
            f"MQTT URL {url}: {name}: must be non-empty without '+', '#' or NUL, got {value!r}"
        )
    return value


@dataclass(frozen=True)
class MqttSettings:
    """Where and how to connect, and the topic names. Build with ``from_url``.

    ``password`` never appears in ``repr`` or in log lines (``display_url`` hides it).
    ``tls``: ``mqtts://``; ``ca_file``: PEM bundle to verify the broker (default: the
    system's); ``tls_insecure``: accept any certificate and host name (test brokers only).
    ``keepalive_s``: MQTT keepalive; the broker publishes our last will (``offline``) after
    1.5 keepalives of silence, at once if our TCP connection drops.
    """

    host: str
    port: int = 1883
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None
    tls_insecure: bool = False
    prefix: str | None = None
    vehicle_id: str | None = None
    keepalive_s: int = 15
    client_id: str | None = None
    queue_size: int = 1000
    state_rate_hz: float = 2.0
    reconnect_min_s: float = 0.5
    reconnect_max_s: float = 5.0
    #: No publication for this long while messages wait: the session is restarted.
    publisher_stall_s: float = 10.0
    #: The retained obstacle list is republished at most this often (the newest wins).
    obstacles_min_interval_s: float = 1.0

    @property
    def display_url(self) -> str:
        """The broker URL with the password replaced by ``***`` (safe to log)."""
        return display_url(self.host, self.port, self.username, self.password, tls=self.tls)

    def topic_prefix(self, default_sysid: int = 1) -> str:
        """``prefix`` if set, else ``gcs/<vehicle_id>/`` (``vehicle_id`` else ``sys<id>``)."""
        if self.prefix is not None:
            return self.prefix
        vid = self.vehicle_id if self.vehicle_id is not None else f"sys{default_sysid}"
        return f"gcs/{vid}/"

    @classmethod
    def from_url(
        cls,
        url: str,
        prefix: str | None = None,
        vehicle_id: str | None = None,
        env: Mapping[str, str] | None = None,
        *,
        ca_file: str | None = None,
        tls_insecure: bool | None = None,
        keepalive_s: int | None = None,
        client_id: str | None = None,
    ) -> MqttSettings:
        """Parse ``mqtt://[user[:pass]@]host[:port][/?opt=value...]`` (``mqtts://`` is TLS).

        Options in the query: ``ca_file``, ``insecure`` (true/false), ``keepalive`` (s),
        ``client_id``. From ``env`` (default ``os.environ``): ``MQTT_USERNAME`` and
        ``MQTT_PASSWORD`` when the URL has no user (keeps the password off command lines),
        ``MQTT_CA_FILE``, ``MQTT_TLS_INSECURE`` (TLS only). Keyword arguments win over the
        query, the query over the environment. Raises ``ConfigError`` naming the field.
        """
        try:
            broker = parse_broker_url(
                url,
                env,
                ca_file=ca_file,
                tls_insecure=tls_insecure,
                keepalive_s=keepalive_s,
                client_id=client_id,
            )
        except MqttUrlError as err:
            raise ConfigError(str(err)) from None
        shown = redact(url)
        if prefix is not None:
            _check_topic_part(prefix, "prefix", shown)
            if not prefix.endswith("/"):
                prefix += "/"
        if vehicle_id is not None:
            _check_topic_part(vehicle_id, "vehicle_id", shown)
            if "/" in vehicle_id:
                raise ConfigError(f"MQTT URL {shown}: vehicle_id: must not contain '/'")
        return cls(
            host=broker.host,
            port=broker.port,
            username=broker.username,
            password=broker.password,
            tls=broker.tls,
            ca_file=broker.ca_file,
            tls_insecure=broker.tls_insecure,
            prefix=prefix,
            vehicle_id=vehicle_id,
            keepalive_s=broker.keepalive_s if broker.keepalive_s is not None else cls.keepalive_s,
            client_id=broker.client_id,
        )


def _finite(value: Any) -> Any:
    """JSON has no NaN/Infinity: they become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def encode_json(payload: Any) -> bytes:
    try:
        text = json.dumps(payload, allow_nan=False, separators=(",", ":"))
    except ValueError:
        text = json.dumps(_finite(payload), allow_nan=False, separators=(",", ":"))
    return text.encode("utf-8")


_WAKE = ("", None)  # a queue item that only wakes the publisher
_AUTH_CODES = {4, 5, 134, 135}  # MQTT 3.1.1 / 5 "bad user name or password", "not authorized"


def _describe(err: BaseException) -> str:
    rc = getattr(err, "rc", None)
    code = getattr(rc, "value", rc)
    text = str(err) or type(err).__name__
    if isinstance(code, int) and code in _AUTH_CODES:
        return f"refused: {text} (check the MQTT username and password)"
    return text


def _close_socket(client: aiomqtt.Client) -> None:
    """Close the socket of a connection attempt that failed or was abandoned. aiomqtt leaves
    it open when no CONNACK came (a hung broker would leak one per attempt); paho's
    ``_reset_sockets`` also closes its wake-up socket pair and unregisters the socket from
    the event loop."""
    paho = getattr(client, "_client", None)
    close = getattr(paho, "_reset_sockets", None) or getattr(paho, "_sock_close", None)
    if close is not None:
        with contextlib.suppress(Exception):
            close()


class MqttBridge:
    """Connects one guidance service (its bus port, ``BusHost``) to the broker until
    ``run``'s ``stop`` is set.

    Counters (read them in tests or logs): ``dropped`` (queue overflow), ``published``,
    ``connects``, ``received``, ``handler_errors`` (messages answered with an internal-error
    rejection), ``stalls`` (sessions restarted because the publisher stopped); ``connected``
    says whether a session is up; ``abandoned`` holds the tasks of ended sessions that ignored
    their cancellation (normally empty).
    """

    def __init__(self, settings: MqttSettings, service: BusHost) -> None:
        self.settings = settings
        self.service = service
        target = service.target_system
        self.default_sysid = int(target) if target is not None else 1
        self.prefix = settings.topic_prefix(self.default_sysid)
        self._queue: asyncio.Queue[tuple[str, Any]] = asyncio.Queue(
            maxsize=max(1, settings.queue_size)
        )
        self._obstacles: dict[str, Any] | None = None
        self._obstacles_dirty = False
        self.dropped = 0
        self.published = 0
        self.received = 0
        self.connects = 0
        self.connected = False
        self.handler_errors = 0
        self.stalls = 0
        self.abandoned: set[asyncio.Task[Any]] = set()
        self._next_obstacles_s = 0.0
        self._obstacles_timer: asyncio.TimerHandle | None = None
        self._progress_s = 0.0  # loop time of the last publication (or session start)
        self._warned_sysid = False
        self._last_error: str | None = None
        self._repeats = 0

    # -- the service side (synchronous, never blocks) ------------------------------------------
    def _on_bus(self, kind: str, payload: dict[str, Any]) -> None:
        if kind == "obstacles":
            # Retained: only the newest set matters, so it is kept aside rather than queued
            # (a full queue can never lose the current obstacle set).
            self._obstacles = payload
            self._obstacles_dirty = True
            self._put(_WAKE)
        elif kind in OUT_TOPICS:
            self._put((kind, payload))

    def _put(self, item: tuple[str, Any]) -> None:
        if self._queue.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self._queue.get_nowait()
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("MQTT queue full: %d messages dropped so far", self.dropped)
        self._queue.put_nowait(item)

    # -- lifecycle -----------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Connect, serve, reconnect with backoff until ``stop`` is set; then publish
        ``offline`` (retained) and disconnect cleanly. Never raises for broker trouble."""
        self.service.listeners.append(self._on_bus)
        s = self.settings
        log.info("MQTT bus %s, topics %s#", s.display_url, self.prefix)
        backoff = s.reconnect_min_s
        try:
            while not stop.is_set():
                was_connected = self.connects
                try:
                    await self._session(stop)
                except aiomqtt.MqttError as err:
                    self._log_failure(err)
                except OSError as err:
                    self._log_failure(err)
                except Exception:  # a bug here must never end guidance
                    log.exception("MQTT bridge error")
                if stop.is_set():
                    break
                if self.connects != was_connected:
                    backoff = s.reconnect_min_s
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), timeout=backoff)
                backoff = min(backoff * 2.0, s.reconnect_max_s)
        finally:
            with contextlib.suppress(ValueError):
                self.service.listeners.remove(self._on_bus)

    def _log_failure(self, err: BaseException) -> None:
        text = _describe(err)
        if self.connected or text != self._last_error:
            self._repeats = 0
            log.warning("MQTT %s: %s; guiding on, reconnecting", self.settings.display_url, text)
        else:
            self._repeats += 1
            level = logging.WARNING if self._repeats % 10 == 0 else logging.DEBUG
            log.log(level, "MQTT still failing (%d times): %s", self._repeats + 1, text)
        self._last_error = text

    def _client(self) -> aiomqtt.Client:
        s = self.settings
        return aiomqtt.Client(
            s.host,
            s.port,
            username=s.username,
            password=s.password,
            identifier=s.client_id,
            will=aiomqtt.Will(self.prefix + "status", b"offline", qos=1, retain=True),
            keepalive=s.keepalive_s,
            timeout=5.0,
            clean_session=True,
            # Bounded: a flood of commands is dropped by the client, not buffered forever.
            max_queued_incoming_messages=200,
            tls_context=tls_context(s.tls, s.ca_file, s.tls_insecure),
            logger=logging.getLogger("gcs_guidance.mqtt.client"),
        )

    async def _session(self, stop: asyncio.Event) -> None:
        client = self._client()
        connect = asyncio.ensure_future(client.__aenter__())
        stopped = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait((connect, stopped), return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()
        if not connect.done():
            connect.cancel()
            with contextlib.suppress(BaseException):
                await connect
            _close_socket(client)
            return
        if connect.exception() is not None:
            _close_socket(client)
        connect.result()  # raises MqttError if refused, unreachable or silent
        try:
            await self._serve(client, stop)
        except BaseException as exc:
            self.connected = False
            # Dropped, not disconnected: a clean DISCONNECT discards the last will, and the
            # retained status would read "online" while no session serves it, for good if
            # the service stops before the next one (seen under load: a publish timed out
            # and two vehicles stayed "online" after their service had exited). Dropped, the
            # broker publishes the will, "offline", until the next session says "online".
            _close_socket(client)
            with contextlib.suppress(Exception):
                await client.__aexit__(type(exc), exc, exc.__traceback__)
            raise
        self.connected = False
        await client.__aexit__(None, None, None)

    async def _serve(self, client: aiomqtt.Client, stop: asyncio.Event) -> None:
        self.connected = True
        self.connects += 1
        self._last_error = None
        log.info("MQTT connected to %s", self.settings.display_url)
        await client.publish(self.prefix + "status", b"online", qos=1, retain=True)
        topics = [self.prefix + t for t in (*INJECTION_TOPICS, CONTROL_TOPIC)]
        granted = await client.subscribe([(t, 1) for t in topics])
        for topic, code in zip(topics, granted, strict=False):
            value = getattr(code, "value", code)
            if isinstance(value, int) and value >= 0x80:  # SUBACK failure: usually an ACL
                log.warning("MQTT broker refused the subscription to %s", topic)
        self._obstacles = {"obstacles": self.service.obstacles_snapshot()}
        self._obstacles_dirty = True
        self._next_obstacles_s = 0.0  # the retained list goes out at once on connect
        self._progress_s = asyncio.get_running_loop().time()
        self._put(_WAKE)
        publisher = asyncio.create_task(self._publisher(client))
        workers = [
            asyncio.create_task(self._receiver(client)),
            asyncio.create_task(self._state_loop()),
            asyncio.create_task(self._watchdog()),
        ]
        stopped = asyncio.create_task(stop.wait())
        try:
            done, _ = await asyncio.wait(
                [publisher, *workers, stopped], return_when=asyncio.FIRST_COMPLETED
            )
            for task in done:
                if task is not stopped:
                    task.result()  # a lost connection raises MqttError here
            if not stop.is_set():
                raise aiomqtt.MqttError("session ended unexpectedly")
        finally:
            self._cancel_obstacles_timer()
            for task in [*workers, stopped]:
                task.cancel()
            # Bounded waits: a task that ignores its cancellation must not hang the bridge
            # (the next session starts with fresh tasks either way).
            await asyncio.wait(workers, timeout=2.0)
            if not stop.is_set():
                publisher.cancel()
                await asyncio.wait([publisher], timeout=2.0)
            for task in [publisher, *workers]:
                if not task.done():
                    # Held, not dropped: a task nobody references may be collected mid-await
                    # or (if not) hang the loop's shutdown, and either way it goes unseen.
                    self.abandoned.add(task)
                    task.add_done_callback(self.abandoned.discard)
        # Clean shutdown: what the service emitted (the hand-back events) goes out first.
        # 1.5 s + 1.5 s keeps us inside the 5 s the service gives the bridge to stop.
        self._put(("stop", None))
        try:
            await asyncio.wait_for(publisher, timeout=1.5)
        except TimeoutError:
            log.warning("MQTT: %d messages not sent at shutdown", self._queue.qsize())
        await client.publish(self.prefix + "status", b"offline", qos=1, retain=True, timeout=1.5)
        log.info("MQTT offline published; disconnecting")

    async def _publish(self, client: aiomqtt.Client, kind: str, payload: Any) -> None:
        qos, retain = OUT_TOPICS[kind]
        await client.publish(self.prefix + kind, encode_json(payload), qos=qos, retain=retain)
        self.published += 1
        self._progress_s = asyncio.get_running_loop().time()

    def _cancel_obstacles_timer(self) -> None:
        if self._obstacles_timer is not None:
            self._obstacles_timer.cancel()
            self._obstacles_timer = None

    def _obstacles_due(self) -> None:
        self._obstacles_timer = None
        self._put(_WAKE)

    async def _publish_obstacles_if_due(self, client: aiomqtt.Client) -> None:
        """The retained list, at most once per ``obstacles_min_interval_s``; a change that
        comes sooner is published (as the newest list) when the interval is over."""
        if not self._obstacles_dirty or self._obstacles is None:
            return
        loop = asyncio.get_running_loop()
        now = loop.time()
        if now < self._next_obstacles_s:
            if self._obstacles_timer is None:
                delay = self._next_obstacles_s - now
                self._obstacles_timer = loop.call_later(delay, self._obstacles_due)
            return
        self._obstacles_dirty = False
        self._next_obstacles_s = now + self.settings.obstacles_min_interval_s
        try:
            await self._publish(client, "obstacles", self._obstacles)
        except BaseException:
            self._obstacles_dirty = True
            raise

    async def _publisher(self, client: aiomqtt.Client) -> None:
        while True:
            await self._publish_obstacles_if_due(client)
            kind, payload = await self._queue.get()
            if kind == "stop":
                if self._obstacles_dirty and self._obstacles is not None:
                    await self._publish(client, "obstacles", self._obstacles)
                return
            if kind:
                await self._publish(client, kind, payload)

    async def _watchdog(self) -> None:
        """Raise (ending the session, which is then restarted) when nothing was published
        for ``publisher_stall_s`` while messages wait: the state loop queues one every half
        second, so a healthy publisher never goes that long."""
        stall_s = self.settings.publisher_stall_s
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(min(stall_s / 4.0, 1.0))
            waiting = not self._queue.empty()
            if waiting and loop.time() - self._progress_s > stall_s:
                self.stalls += 1
                log.warning(
                    "MQTT publisher stalled (%d messages waiting, nothing sent for %.0f s):"
                    " restarting the session",
                    self._queue.qsize(),
                    loop.time() - self._progress_s,
                )
                raise aiomqtt.MqttError("publisher stalled")

    async def _state_loop(self) -> None:
        period = 1.0 / self.settings.state_rate_hz
        while True:
            self._put(("state", self.service.state_snapshot()))
            self._check_sysid()
            await asyncio.sleep(period)

    def _check_sysid(self) -> None:
        s = self.settings
        found = self.service.vehicle_sysid
        if (
            self._warned_sysid
            or found is None
            or s.prefix is not None
            or s.vehicle_id is not None
            or found == self.default_sysid
        ):
            return
        self._warned_sysid = True
        log.warning(
            "MQTT topics use sys%d but the vehicle is sysid %d; pass --vehicle-id or"
            " --target-system",
            self.default_sysid,
            found,
        )

    async def _receiver(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            self.received += 1
            self._handle_safely(str(message.topic), message.payload, message.retain)

    def _handle_safely(self, topic: str, payload: Any, retained: bool) -> None:
        """The boundary of every handler: whatever goes wrong in one, the sender gets a
        ``command_rejected`` event and the session goes on."""
        try:
            self._handle(topic, payload, retained)
        except Exception as err:  # hostile input must never end the session
            self.handler_errors += 1
            log.exception("MQTT message on %s failed", topic)
            suffix = topic[len(self.prefix) :] if topic.startswith(self.prefix) else topic
            reason = f"internal error: {type(err).__name__}: {err}"[:200]
            with contextlib.suppress(Exception):
                self.service.bus_event("command_rejected", topic=suffix, reason=reason)

    def _handle(self, topic: str, payload: Any, retained: bool) -> None:
        suffix = topic[len(self.prefix) :] if topic.startswith(self.prefix) else topic
        data: bytes | str
        if isinstance(payload, bytes | bytearray):
            data = bytes(payload)
        elif payload is None:
            data = b""
        else:
            data = str(payload)
        if retained:
            # A retained command would be re-applied at every reconnect: refuse it.
            log.warning("ignoring a retained message on %s", topic)
            self.service.bus_event(
                "command_rejected",
                topic=suffix,
                reason="retained commands are ignored (publish without retain)",
            )
            return
        if suffix in INJECTION_TOPICS:
            self.service.apply_injection_payload(data, op_hint=INJECTION_TOPICS[suffix])
        elif suffix == CONTROL_TOPIC:
            self.service.apply_control_payload(data)


async def run_with_bridge(
    service_run: Callable[[asyncio.Event], Awaitable[None]],
    service: BusHost,
    settings: MqttSettings | None,
    stop: asyncio.Event,
) -> None:
    """Run a service (``service_run(stop)``) and, with ``settings``, its MQTT bridge beside it.

    The bridge is stopped only once the service has returned, after its hand-back, so the
    hand-back's events still reach the bus; it then publishes "offline" and disconnects. A
    failing bridge never takes the service down with it.
    """
    if settings is None:
        await service_run(stop)
        return
    bridge = MqttBridge(settings, service)
    bridge_stop = asyncio.Event()

    async def bridge_run() -> None:
        try:
            await bridge.run(bridge_stop)
        except Exception:
            log.exception("MQTT bridge failed")

    async with asyncio.TaskGroup() as tg:
        bridge_task = tg.create_task(bridge_run(), name="mqtt-bridge")
        try:
            await service_run(stop)
        finally:
            bridge_stop.set()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(bridge_task, timeout=5.0)
