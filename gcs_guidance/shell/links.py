"""asyncio MAVLink links: UDP in/out, TCP client/server and serial, behind one ``Link`` API.

Connection strings follow pymavlink/MAVProxy (``mavutil.mavlink_connection``)::

    udpin:0.0.0.0:14550     listen for UDP; replies go to the last peer heard from
    udp:0.0.0.0:14550       same as udpin (as in mavutil, whose ``input`` defaults to True)
    0.0.0.0:14550           same as udpin (mavutil's bare ``host:port``)
    udpout:127.0.0.1:14550  send UDP to that address; accept replies from anyone
    tcp:127.0.0.1:5760      TCP client, reconnecting with exponential backoff
    tcpin:0.0.0.0:5760      TCP server; several clients; send() goes to every client
    /dev/ttyUSB0,57600      serial device and baud rate (baud defaults to 115200)

Usage::

    async with open_link("udpin:0.0.0.0:14550") as link:
        link.send(codec.encode(msg))            # never blocks, never raises
        async for rx in link:                   # rx.data: bytes, rx.peer: str
            for msg in codecs[rx.peer].feed(rx.data): ...

Received data is delivered either to an ``on_data(data, peer)`` callback, called in the
event loop as soon as the bytes arrive (lowest latency; it must not block), or, when no
callback is given, to a bounded queue read with ``async for rx in link`` / ``await
link.recv()`` (the oldest chunk is dropped and counted if the consumer falls behind). Keep
one ``MavCodec`` per ``peer`` for stream links with several peers (tcpin): interleaved TCP
streams cannot share a parser. UDP datagrams carry whole packets, so one codec suffices.

Connection problems (refused, reset, device unplugged, ICMP unreachable) are reported as
:class:`LinkEvent` to ``on_event`` (default: logged) and counted; they never raise out of
``send`` or the receive path, and the client kinds reconnect on their own. Only a bad
connection string, or a listening socket that cannot be bound, raises :class:`ConfigError`.

Serial I/O uses ``loop.add_reader``/``add_writer`` on the pyserial file descriptor rather
than a thread: pyserial opens POSIX ports non-blocking, so readiness callbacks give the
same single-threaded, lock-free data path as the sockets (POSIX only; Windows would need a
reader thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import os
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

from gcs_guidance.errors import ConfigError
from mavcommon.connection import ConnectionSpec, ConnectionStringError, LinkKind

log = logging.getLogger(__name__)


def parse_connection_spec(text: str, *, bare_udp: LinkKind = LinkKind.UDPIN) -> ConnectionSpec:
    """Parse a pymavlink/MAVProxy connection string into the ``ConnectionSpec`` of
    ``mavcommon.connection`` (shared with the SITL); raise :class:`ConfigError` if bad."""
    try:
        return ConnectionSpec.parse(text, bare_udp=bare_udp)
    except ConnectionStringError as err:
        raise ConfigError(str(err)) from None


# -- events, stats, received data ------------------------------------------------------------


class LinkEventKind(enum.Enum):
    LISTENING = "listening"  #: server socket bound (detail has the address)
    CONNECTED = "connected"  #: client connected / device opened / new UDP or TCP peer
    DISCONNECTED = "disconnected"
    ERROR = "error"  #: non-fatal error (refused, unreachable, read/write failure)


@dataclass(frozen=True)
class LinkEvent:
    kind: LinkEventKind
    link: str  #: canonical connection string
    peer: str | None
    detail: str


@dataclass(frozen=True)
class Received:
    """A chunk of received bytes (a datagram, or whatever a stream read returned)."""

    data: bytes
    peer: str  #: "host:port" for sockets, the device path for serial


@dataclass(frozen=True)
class LinkStats:
    bytes_in: int = 0
    chunks_in: int = 0
    bytes_out: int = 0
    chunks_out: int = 0
    dropped_out_no_peer: int = 0  #: send() while nobody to send to
    dropped_out_backlog: int = 0  #: send() while the kernel/transport buffer was full
    dropped_in_queue_full: int = 0  #: consumer too slow (iterator mode)
    errors: int = 0
    connects: int = 0
    disconnects: int = 0


DataCallback = Callable[[bytes, str], None]
EventCallback = Callable[[LinkEvent], None]


def log_link_event(event: LinkEvent) -> None:
    """What a link does with its events when no ``on_event`` is given: log them (errors as
    warnings). An ``on_event`` that only adds to this calls it first."""
    level = logging.WARNING if event.kind is LinkEventKind.ERROR else logging.INFO
    peer = f" {event.peer}" if event.peer else ""
    log.log(level, "link %s: %s%s: %s", event.link, event.kind.value, peer, event.detail)


_CLOSED = object()


def _peer_name(addr: Any) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        host = str(addr[0])
        return f"[{host}]:{addr[1]}" if ":" in host else f"{host}:{addr[1]}"
    return str(addr)


class Link:
    """One open MAVLink transport. Create with :func:`open_link`; use as an async context."""

    #: Backlog above which send() drops instead of buffering: stale guidance is worse than none.
    MAX_WRITE_BACKLOG_BYTES = 256 * 1024
    #: Identical consecutive errors are reported at most this often (seconds).
    ERROR_REPEAT_S = 5.0
    #: TCP connect attempts give up after this long (a black-holed SYN can take minutes).
    CONNECT_TIMEOUT_S = 5.0

    def __init__(
        self,
        spec: ConnectionSpec,
        *,
        on_data: DataCallback | None = None,
        on_event: EventCallback | None = None,
        queue_size: int = 4096,
        reconnect_min_s: float = 0.25,
        reconnect_max_s: float = 5.0,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError(
                f"need 0 < reconnect_min_s <= reconnect_max_s, got {reconnect_min_s}, "
                f"{reconnect_max_s}"
            )
        self.spec = spec
        self._on_data = on_data
        self._on_event = on_event
        self._queue: deque[Received] = deque()
        self._queue_size = queue_size
        self._queue_wakeup: asyncio.Event | None = None
        self._reconnect_min_s = reconnect_min_s
        self._reconnect_max_s = reconnect_max_s
        self._counts: dict[str, int] = dict.fromkeys(LinkStats.__dataclass_fields__, 0)
        self._closed = False
        self._started = False
        self._last_error_key: tuple[str | None, str] | None = None
        self._last_error_s = 0.0
        self._suppressed_errors = 0

    # -- public API --------------------------------------------------------------------------

    @property
    def stats(self) -> LinkStats:
        return LinkStats(**self._counts)

    @property
    def connected(self) -> bool:
        """True when send() currently has somewhere to send to."""
        raise NotImplementedError

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Bound (host, port) for socket links (useful with port 0), else None."""
        return None

    def send(self, data: bytes) -> bool:
        """Queue ``data`` for sending without blocking. False if it was dropped (counted)."""
        raise NotImplementedError

    async def start(self) -> None:
        if self._started:
            return
        self._started = True
        self._queue_wakeup = asyncio.Event()
        await self._start()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        await self._close()
        if self._queue_wakeup is not None:
            self._queue_wakeup.set()

    async def wait_connected(self, timeout_s: float | None = None) -> bool:
        """Wait until :attr:`connected` (polling; for start-up and tests). False on timeout."""
        loop = asyncio.get_running_loop()
        end = None if timeout_s is None else loop.time() + timeout_s
        while not self.connected:
            if self._closed or (end is not None and loop.time() >= end):
                return False
            await asyncio.sleep(0.01)
        return True

    async def recv(self) -> Received:
        """Next received chunk (iterator mode). Raises ``EOFError`` once the link is closed."""
        if self._on_data is not None:
            raise RuntimeError("this link delivers data to its on_data callback, not recv()")
        assert self._queue_wakeup is not None, "link not started"
        while not self._queue:
            if self._closed:
                raise EOFError(f"link {self.spec} closed")
            self._queue_wakeup.clear()
            await self._queue_wakeup.wait()
        return self._queue.popleft()

    def __aiter__(self) -> Link:
        return self

    async def __anext__(self) -> Received:
        try:
            return await self.recv()
        except EOFError:
            raise StopAsyncIteration from None

    async def __aenter__(self) -> Link:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # -- for subclasses ----------------------------------------------------------------------

    async def _start(self) -> None:
        raise NotImplementedError

    async def _close(self) -> None:
        raise NotImplementedError

    def _deliver(self, data: bytes, peer: str) -> None:
        if not data:
            return
        self._counts["bytes_in"] += len(data)
        self._counts["chunks_in"] += 1
        if self._on_data is not None:
            try:
                self._on_data(data, peer)
            except Exception:
                # A consumer bug must not kill the transport's read path.
                self._counts["errors"] += 1
                log.exception("link %s: on_data callback failed", self.spec)
            return
        if len(self._queue) >= self._queue_size:
            self._queue.popleft()
            self._counts["dropped_in_queue_full"] += 1
        self._queue.append(Received(data, peer))
        if self._queue_wakeup is not None:
            self._queue_wakeup.set()

    def _sent(self, n: int) -> None:
        self._counts["bytes_out"] += n
        self._counts["chunks_out"] += 1

    def _count(self, name: str) -> None:
        self._counts[name] += 1

    def _event(self, kind: LinkEventKind, detail: str, peer: str | None = None) -> None:
        if kind is LinkEventKind.CONNECTED:
            self._counts["connects"] += 1
            self._last_error_key = None  # a fresh failure after a success is news again
        elif kind is LinkEventKind.DISCONNECTED:
            self._counts["disconnects"] += 1
        elif kind is LinkEventKind.ERROR:
            self._counts["errors"] += 1
            # A dead UDP peer answers every send with ICMP unreachable and a missing TCP
            # server fails every retry: report a repeating error once per ERROR_REPEAT_S,
            # with the count of the ones held back (all are in stats.errors).
            key = (peer, detail.split(";", 1)[0])
            now = time.monotonic()
            if key == self._last_error_key and now - self._last_error_s < self.ERROR_REPEAT_S:
                self._suppressed_errors += 1
                return
            if self._suppressed_errors:
                detail = f"{detail} ({self._suppressed_errors} similar suppressed)"
            self._last_error_key, self._last_error_s = key, now
            self._suppressed_errors = 0
        event = LinkEvent(kind, self.spec.canonical, peer, detail)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:
                log.exception("link %s: on_event callback failed", self.spec)
        else:
            log_link_event(event)

    async def _backoff_sleep(self, delay_s: float) -> float:
        """Sleep ``delay_s`` and return the next, doubled, delay (close() cancels the sleep)."""
        await asyncio.sleep(delay_s)
        return min(delay_s * 2.0, self._reconnect_max_s)


# -- UDP ----------------------------------------------------------------------------------------


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ICMP port unreachable after sending to a peer that went away.
        self.link._event(LinkEventKind.ERROR, f"{type(exc).__name__}: {exc}")


class UdpLink(Link):
    """udpin: bound socket, replies to the last sender. udpout: sends to a fixed address."""

    def __init__(self, spec: ConnectionSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self._transport: asyncio.DatagramTransport | None = None
        self._dest: tuple[Any, ...] | None = None
        self._last_peer: tuple[Any, ...] | None = None

    @property
    def connected(self) -> bool:
        return self._transport is not None and self._dest is not None

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        addr = self._transport.get_extra_info("sockname")
        return (str(addr[0]), int(addr[1]))

    async def _start(self) -> None:
        loop = asyncio.get_running_loop()
        assert self.spec.host is not None and self.spec.port is not None
        if self.spec.kind is LinkKind.UDPIN:
            try:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpProtocol(self), local_addr=(self.spec.host, self.spec.port)
                )
            except OSError as exc:
                raise ConfigError(
                    f"connection {self.spec.text!r}: cannot bind UDP {self.spec.host}:"
                    f"{self.spec.port}: {exc.strerror or exc}"
                ) from exc
            self._transport = transport
            self._event(LinkEventKind.LISTENING, f"bound {_peer_name(self.local_address)}")
            return
        # udpout: an unconnected socket (as mavutil's), so replies from any port are heard.
        try:
            infos = await loop.getaddrinfo(self.spec.host, self.spec.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise ConfigError(
                f"connection {self.spec.text!r}: cannot resolve {self.spec.host!r}: {exc}"
            ) from exc
        family, _, _, _, addr = infos[0]
        bind_host = "::" if family == socket.AF_INET6 else "0.0.0.0"
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _UdpProtocol(self), local_addr=(bind_host, 0), family=family
        )
        self._transport = transport
        self._dest = tuple(addr)

    async def _close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _on_datagram(self, data: bytes, addr: tuple[Any, ...]) -> None:
        if self.spec.kind is LinkKind.UDPIN and addr != self._last_peer:
            old = self._last_peer
            self._last_peer = addr
            self._dest = addr
            detail = "first peer" if old is None else f"peer changed from {_peer_name(old)}"
            self._event(LinkEventKind.CONNECTED, detail, _peer_name(addr))
        self._deliver(data, _peer_name(addr))

    def send(self, data: bytes) -> bool:
        if self._closed or self._transport is None or self._dest is None:
            self._count("dropped_out_no_peer")
            return False
        # DatagramTransport buffers when the socket would block; its size getter is untyped.
        backlog = getattr(self._transport, "get_write_buffer_size", lambda: 0)()
        if backlog > self.MAX_WRITE_BACKLOG_BYTES:
            self._count("dropped_out_backlog")
            return False
        try:
            self._transport.sendto(data, self._dest)
        except OSError as exc:
            self._event(LinkEventKind.ERROR, f"sendto failed: {exc}")
            return False
        self._sent(len(data))
        return True


# -- TCP ----------------------------------------------------------------------------------------


class _StreamProtocol(asyncio.Protocol):
    """One TCP connection; reports to its owning link."""

    def __init__(self, owner: TcpClientLink | TcpServerLink) -> None:
        self.owner = owner
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.closed = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        self.peer = _peer_name(transport.get_extra_info("peername"))
        self.owner._on_connect(self)

    def data_received(self, data: bytes) -> None:
        self.owner._deliver(data, self.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        reason = "closed by peer" if exc is None else f"{type(exc).__name__}: {exc}"
        self.owner._on_disconnect(self, reason)
        if not self.closed.done():
            self.closed.set_result(None)

    def write(self, data: bytes, link: Link) -> bool:
        t = self.transport
        if t is None or t.is_closing():
            return False
        if t.get_write_buffer_size() > link.MAX_WRITE_BACKLOG_BYTES:
            link._count("dropped_out_backlog")
            return False
        t.write(data)
        return True


class TcpClientLink(Link):
    """tcp: connects, and reconnects with exponential backoff whenever the connection drops."""

    def __init__(self, spec: ConnectionSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self._conn: _StreamProtocol | None = None
        self._task: asyncio.Task[None] | None = None

    @property
    def connected(self) -> bool:
        return self._conn is not None

    async def _start(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"link {self.spec}")

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay = self._reconnect_min_s
        assert self.spec.host is not None and self.spec.port is not None
        while not self._closed:
            try:
                _, proto = await asyncio.wait_for(
                    loop.create_connection(
                        lambda: _StreamProtocol(self), self.spec.host, self.spec.port
                    ),
                    self.CONNECT_TIMEOUT_S,
                )
            except (OSError, TimeoutError) as exc:
                reason = "timed out" if isinstance(exc, TimeoutError) else exc.strerror or exc
                self._event(
                    LinkEventKind.ERROR, f"connect failed ({reason}); retry in {delay:.2f} s"
                )
                delay = await self._backoff_sleep(delay)
                continue
            delay = self._reconnect_min_s
            await proto.closed
            if not self._closed:
                delay = await self._backoff_sleep(delay)

    def _on_connect(self, proto: _StreamProtocol) -> None:
        self._conn = proto
        self._event(LinkEventKind.CONNECTED, "connected", proto.peer)

    def _on_disconnect(self, proto: _StreamProtocol, reason: str) -> None:
        if self._conn is proto:
            self._conn = None
        self._event(LinkEventKind.DISCONNECTED, reason, proto.peer)

    def send(self, data: bytes) -> bool:
        conn = self._conn
        if self._closed or conn is None:
            self._count("dropped_out_no_peer")
            return False
        if not conn.write(data, self):
            return False
        self._sent(len(data))
        return True

    async def _close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        conn = self._conn
        if conn is not None and conn.transport is not None:
            conn.transport.close()
            with contextlib.suppress(asyncio.CancelledError):
                await conn.closed


class TcpServerLink(Link):
    """tcpin: listens; every client's bytes are delivered; send() writes to every client."""

    def __init__(self, spec: ConnectionSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self._server: asyncio.base_events.Server | None = None
        self._clients: list[_StreamProtocol] = []

    @property
    def connected(self) -> bool:
        return bool(self._clients)

    @property
    def clients(self) -> tuple[str, ...]:
        return tuple(c.peer for c in self._clients)

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._server is None or not self._server.sockets:
            return None
        addr = self._server.sockets[0].getsockname()
        return (str(addr[0]), int(addr[1]))

    async def _start(self) -> None:
        loop = asyncio.get_running_loop()
        assert self.spec.port is not None
        try:
            self._server = await loop.create_server(
                lambda: _StreamProtocol(self), self.spec.host, self.spec.port
            )
        except OSError as exc:
            raise ConfigError(
                f"connection {self.spec.text!r}: cannot listen on TCP {self.spec.host}:"
                f"{self.spec.port}: {exc.strerror or exc}"
            ) from exc
        self._event(LinkEventKind.LISTENING, f"listening on {_peer_name(self.local_address)}")

    def _on_connect(self, proto: _StreamProtocol) -> None:
        self._clients.append(proto)
        self._event(LinkEventKind.CONNECTED, "client connected", proto.peer)

    def _on_disconnect(self, proto: _StreamProtocol, reason: str) -> None:
        if proto in self._clients:
            self._clients.remove(proto)
        self._event(LinkEventKind.DISCONNECTED, reason, proto.peer)

    def send(self, data: bytes) -> bool:
        if self._closed or not self._clients:
            self._count("dropped_out_no_peer")
            return False
        ok = False
        for c in list(self._clients):
            ok = c.write(data, self) or ok
        if ok:
            self._sent(len(data))
        return ok

    async def _close(self) -> None:
        if self._server is not None:
            self._server.close()
        clients = list(self._clients)
        for c in clients:
            if c.transport is not None:
                c.transport.close()
        for c in clients:
            with contextlib.suppress(asyncio.CancelledError):
                await c.closed
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None


# -- serial -------------------------------------------------------------------------------------


class SerialLink(Link):
    """Serial port through pyserial, read/written via the event loop's fd readiness callbacks.

    The device is (re)opened with backoff: a USB adapter that is missing at start or
    unplugged in flight is reported and retried, never fatal.
    """

    READ_CHUNK = 4096
    MAX_PENDING_WRITE = 64 * 1024

    def __init__(self, spec: ConnectionSpec, **kw: Any) -> None:
        super().__init__(spec, **kw)
        self._port: Any = None
        self._fd: int | None = None
        self._wbuf = bytearray()
        self._task: asyncio.Task[None] | None = None
        self._lost: asyncio.Event | None = None

    @property
    def connected(self) -> bool:
        return self._fd is not None

    async def _start(self) -> None:
        self._lost = asyncio.Event()
        self._task = asyncio.create_task(self._run(), name=f"link {self.spec}")

    def _open(self) -> None:
        import serial  # pyserial: imported here so socket-only users never need it

        port = serial.Serial(
            self.spec.device,
            self.spec.baud,
            timeout=0,
            write_timeout=0,
            dsrdtr=False,
            rtscts=False,
            xonxoff=False,
        )
        self._port = port
        self._fd = port.fileno()
        os.set_blocking(self._fd, False)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay = self._reconnect_min_s
        assert self._lost is not None
        while not self._closed:
            try:
                self._open()
            except Exception as exc:  # pyserial raises SerialException (an OSError) or ValueError
                self._event(
                    LinkEventKind.ERROR, f"cannot open {self.spec.device}: {exc}; retry in "
                    f"{delay:.2f} s"
                )  # fmt: skip
                delay = await self._backoff_sleep(delay)
                continue
            delay = self._reconnect_min_s
            assert self._fd is not None
            self._lost.clear()
            loop.add_reader(self._fd, self._on_readable)
            self._event(LinkEventKind.CONNECTED, f"opened at {self.spec.baud} baud",
                        self.spec.device)  # fmt: skip
            try:
                await self._lost.wait()
            finally:
                self._teardown()
            if not self._closed:
                delay = await self._backoff_sleep(delay)

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, self.READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(f"read failed: {exc}")
            return
        if not data:
            # EOF on a tty: the device went away (or the pty's other end closed).
            self._fail("device closed (EOF)")
            return
        self._deliver(data, str(self.spec.device))

    def _on_writable(self) -> None:
        self._flush()

    def _flush(self) -> None:
        fd = self._fd
        if fd is None:
            return
        loop = asyncio.get_running_loop()
        try:
            n = os.write(fd, self._wbuf) if self._wbuf else 0
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail(f"write failed: {exc}")
            return
        del self._wbuf[:n]
        if self._wbuf:
            loop.add_writer(fd, self._on_writable)
        else:
            loop.remove_writer(fd)

    def _fail(self, reason: str) -> None:
        self._event(LinkEventKind.DISCONNECTED, reason, self.spec.device)
        self._teardown()
        if self._lost is not None:
            self._lost.set()

    def _teardown(self) -> None:
        fd, port = self._fd, self._port
        self._fd = None
        self._port = None
        self._wbuf.clear()
        if fd is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(fd)
            loop.remove_writer(fd)
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def send(self, data: bytes) -> bool:
        if self._closed or self._fd is None:
            self._count("dropped_out_no_peer")
            return False
        if len(self._wbuf) + len(data) > self.MAX_PENDING_WRITE:
            self._count("dropped_out_backlog")
            return False
        self._wbuf += data
        self._sent(len(data))
        self._flush()
        return True

    async def _close(self) -> None:
        if self._lost is not None:
            self._lost.set()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self._teardown()


_LINK_CLASSES: dict[LinkKind, type[Link]] = {
    LinkKind.UDPIN: UdpLink,
    LinkKind.UDPOUT: UdpLink,
    LinkKind.TCP: TcpClientLink,
    LinkKind.TCPIN: TcpServerLink,
    LinkKind.SERIAL: SerialLink,
}


def open_link(
    spec: str | ConnectionSpec,
    *,
    on_data: DataCallback | None = None,
    on_event: EventCallback | None = None,
    queue_size: int = 4096,
    reconnect_min_s: float = 0.25,
    reconnect_max_s: float = 5.0,
) -> Link:
    """Build the link for a connection string (parsing errors raise :class:`ConfigError`).

    The link opens on ``async with`` (or ``await link.start()``) and closes on exit.
    """
    parsed = spec if isinstance(spec, ConnectionSpec) else parse_connection_spec(spec)
    cls = _LINK_CLASSES[parsed.kind]
    return cls(
        parsed,
        on_data=on_data,
        on_event=on_event,
        queue_size=queue_size,
        reconnect_min_s=reconnect_min_s,
        reconnect_max_s=reconnect_max_s,
    )
