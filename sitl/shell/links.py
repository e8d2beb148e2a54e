"""Connection strings (pymavlink/MAVProxy style) and the asyncio transports behind them.

``udp:HOST:PORT`` / ``udpout:HOST:PORT`` send to a ground station's port and follow the address
it answers from; ``udpin:HOST:PORT`` listens, one link per peer that speaks MAVLink;
``tcpin:HOST:PORT`` accepts any number of clients, one link each; ``tcp:HOST:PORT`` connects
out (and reconnects). A bare ``udp:`` is ``udpout`` in ``--out`` and ``udpin`` in ``--master``,
as MAVProxy reads them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, cast

from mavcommon.connection import ConnectionSpec, ConnectionStringError, LinkKind
from sitl.errors import SitlConfigError

Kind = Literal["udpout", "udpin", "tcpin", "tcp"]
_KINDS: tuple[str, ...] = ("udpout", "udpin", "tcpin", "tcp", "udp")

log = logging.getLogger(__name__)

Address = tuple[str, int]


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """One of the SITL's socket links, parsed from its connection string (``text``, as the
    user wrote it); ``mavcommon.connection.ConnectionSpec`` is the full parse, serial
    included, that both sides share."""

    kind: Kind
    host: str
    port: int
    text: str


def parse_connection(text: str, *, option: str = "--out") -> LinkSpec:
    """Parse ``KIND:HOST:PORT`` (``mavcommon.connection``, IPv6 as ``[ADDR]:PORT``); ``udp``
    means udpout for ``--out`` and udpin otherwise. The SITL has no serial links.

    Raises SitlConfigError naming ``option`` and the reason.
    """
    expected = "expected udp:HOST:PORT, udpout:, udpin:, tcp: or tcpin:"
    if text.split(":", 1)[0].strip().lower() not in _KINDS:
        raise SitlConfigError(f"{option} {text!r}: {expected}")
    bare_udp = LinkKind.UDPOUT if option == "--out" else LinkKind.UDPIN
    try:
        spec = ConnectionSpec.parse(text, bare_udp=bare_udp)
    except ConnectionStringError as err:
        raise SitlConfigError(f"{option} {text!r}: {err.reason}") from None
    assert spec.host is not None and spec.port is not None  # a socket kind, by its prefix
    kind: Kind = spec.kind.value  # type: ignore[assignment]
    return LinkSpec(kind, spec.host, spec.port, text)


# Callbacks into the endpoint: a new link appeared (returns its id), bytes arrived, link gone.
OpenLink = Callable[["Sender", LinkSpec], int]
Receive = Callable[[int, bytes], None]
CloseLink = Callable[[int], None]


class Sender:
    """Sends bytes to one peer of one transport."""

    def __init__(self, send: Callable[[bytes], None], describe: str) -> None:
        self._send = send
        self.describe = describe
        self.closed = False

    def send(self, data: bytes) -> bool:
        """Send ``data``; False when the sender is closed or the socket refused it."""
        if self.closed:
            return False
        try:
            self._send(data)
        except OSError as err:  # e.g. ICMP port unreachable reported on the next send
            log.debug("send to %s failed: %s", self.describe, err)
            return False
        return True


class _UdpOut(asyncio.DatagramProtocol):
    def __init__(self, spec: LinkSpec, open_link: OpenLink, receive: Receive) -> None:
        self.spec = spec
        self.peer: Address = (spec.host, spec.port)
        self._open_link = open_link
        self._receive = receive
        self.transport: asyncio.DatagramTransport | None = None
        self.link = -1

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)
        self.link = self._open_link(Sender(self._send, self.spec.text), self.spec)

    def _send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, self.peer)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        # Answer from where the ground station speaks (its port may differ from the one given).
        self.peer = (addr[0], addr[1])
        self._receive(self.link, data)

    def error_received(self, exc: Exception) -> None:
        log.debug("udp %s: %s", self.spec.text, exc)


class _UdpIn(asyncio.DatagramProtocol):
    """Listening UDP socket: one link per peer address, created on its first valid packet."""

    def __init__(self, spec: LinkSpec, open_link: OpenLink, receive: Receive) -> None:
        self.spec = spec
        self._open_link = open_link
        self._receive = receive
        self.transport: asyncio.DatagramTransport | None = None
        self.links: dict[Address, int] = {}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        peer = (addr[0], addr[1])
        link = self.links.get(peer)
        if link is None:
            transport = self.transport

            def send(data: bytes, peer: Address = peer) -> None:
                if transport is not None and not transport.is_closing():
                    transport.sendto(data, peer)

            link = self._open_link(Sender(send, f"{self.spec.text} <- {peer}"), self.spec)
            self.links[peer] = link
        self._receive(link, data)

    def error_received(self, exc: Exception) -> None:
        log.debug("udp %s: %s", self.spec.text, exc)


class _TcpLink(asyncio.Protocol):
    def __init__(
        self, spec: LinkSpec, open_link: OpenLink, receive: Receive, close: CloseLink
    ) -> None:
        self.spec = spec
        self._open_link = open_link
        self._receive = receive
        self._close = close
        self.transport: asyncio.Transport | None = None
        self.sender: Sender | None = None
        self.link = -1
        self.lost = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)
        peer = transport.get_extra_info("peername")
        self.sender = Sender(self._send, f"{self.spec.text} <- {peer}")
        self.link = self._open_link(self.sender, self.spec)

    def _send(self, data: bytes) -> None:
        t = self.transport
        # Drop telemetry rather than queue without bound when a TCP client stops reading.
        if t is not None and not t.is_closing() and t.get_write_buffer_size() < 1 << 20:
            t.write(data)

    def data_received(self, data: bytes) -> None:
        self._receive(self.link, data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.sender is not None:
            self.sender.closed = True
        if self.link >= 0:
            self._close(self.link)
        if not self.lost.done():
            self.lost.set_result(None)


class Transports:
    """Opens and closes the transports of all connection specs."""

    def __init__(self, open_link: OpenLink, receive: Receive, close: CloseLink) -> None:
        self._open_link = open_link
        self._receive = receive
        self._close = close
        self._closers: list[Callable[[], None]] = []
        self._servers: list[asyncio.AbstractServer] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._tcp: list[_TcpLink] = []
        #: Local (host, port) each spec is bound to, by connection string.
        self.local_addresses: dict[str, Address] = {}

    async def open(self, spec: LinkSpec) -> None:
        loop = asyncio.get_running_loop()
        try:
            if spec.kind == "udpout":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpOut(spec, self._open_link, self._receive),
                    local_addr=("0.0.0.0", 0),
                )
                self._register(spec, transport.get_extra_info("sockname"), transport.close)
            elif spec.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _UdpIn(spec, self._open_link, self._receive),
                    local_addr=(spec.host, spec.port),
                )
                self._register(spec, transport.get_extra_info("sockname"), transport.close)
            elif spec.kind == "tcpin":
                server = await loop.create_server(self._tcp_factory(spec), spec.host, spec.port)
                self._servers.append(server)
                self.local_addresses[spec.text] = server.sockets[0].getsockname()[:2]
            else:
                self._tasks.append(asyncio.create_task(self._tcp_client(spec)))
        except OSError as err:
            raise SitlConfigError(f"{spec.text!r}: cannot open: {err}") from err

    def _register(self, spec: LinkSpec, sockname: Address, close: Callable[[], None]) -> None:
        self.local_addresses[spec.text] = (sockname[0], sockname[1])
        self._closers.append(close)

    def _tcp_factory(self, spec: LinkSpec) -> Callable[[], _TcpLink]:
        def make() -> _TcpLink:
            proto = _TcpLink(spec, self._open_link, self._receive, self._close)
            self._tcp.append(proto)
            # Forget it once closed: a server that clients reconnect to for days must not
            # keep every connection it ever had.
            proto.lost.add_done_callback(lambda _: self._forget(proto))
            return proto

        return make

    def _forget(self, proto: _TcpLink) -> None:
        with contextlib.suppress(ValueError):
            self._tcp.remove(proto)

    @property
    def tcp_connections(self) -> int:
        """TCP connections open now (servers' clients and our own client links)."""
        return len(self._tcp)

    async def _tcp_client(self, spec: LinkSpec) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                _, proto = await loop.create_connection(
                    self._tcp_factory(spec), spec.host, spec.port
                )
            except OSError as err:
                log.debug("tcp %s: %s; retrying", spec.text, err)
                await asyncio.sleep(1.0)
                continue
            await proto.lost
            await asyncio.sleep(1.0)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for server in self._servers:
            server.close()
        for proto in list(self._tcp):
            if proto.transport is not None:
                proto.transport.close()
        for server in self._servers:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 1.0)
        for close in self._closers:
            close()
