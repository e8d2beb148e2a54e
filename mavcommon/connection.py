"""Connection strings as pymavlink/MAVProxy write them (``mavutil.mavlink_connection``)::

    udpin:0.0.0.0:14550     listen for UDP
    udp:0.0.0.0:14550       udpin by default (``bare_udp`` chooses: MAVProxy's ``--out``
                            reads it as udpout)
    0.0.0.0:14550           same as udpin (mavutil's bare ``host:port``)
    udpout:127.0.0.1:14550  send UDP to that address
    tcp:127.0.0.1:5760      TCP client
    tcpin:0.0.0.0:5760      TCP server
    udpout:[::1]:14550      IPv6 hosts in brackets
    /dev/ttyUSB0,57600      serial device and baud rate (baud defaults to 115200)

Pure parsing, shared by the service and the SITL; each side turns
:class:`ConnectionStringError` into its own configuration error (its ``reason`` names what
is wrong without the text, so a caller can name its option instead).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Self

log = logging.getLogger(__name__)


class ConnectionStringError(ValueError):
    """A connection string that cannot be parsed; ``text`` and ``reason`` separately."""

    def __init__(self, text: object, reason: str) -> None:
        super().__init__(f"connection string {text!r}: {reason}")
        self.text = text
        self.reason = reason


DEFAULT_SERIAL_BAUD = 115200  # mavutil.mavlink_connection's default
_STANDARD_BAUDS = frozenset(
    {
        1200, 2400, 4800, 9600, 19200, 38400, 57600, 111100, 115200, 230400, 460800,
        500000, 921600, 1000000, 1500000, 2000000, 3000000,
    }
)  # fmt: skip


class LinkKind(enum.Enum):
    UDPIN = "udpin"
    UDPOUT = "udpout"
    TCP = "tcp"
    TCPIN = "tcpin"
    SERIAL = "serial"


@dataclass(frozen=True)
class ConnectionSpec:
    """A parsed connection string. ``host``/``port`` for sockets, ``device``/``baud`` for serial."""

    kind: LinkKind
    text: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @property
    def canonical(self) -> str:
        if self.kind is LinkKind.SERIAL:
            return f"{self.device},{self.baud}"
        host = f"[{self.host}]" if self.host and ":" in self.host else self.host
        return f"{self.kind.value}:{host}:{self.port}"

    def __str__(self) -> str:
        return self.canonical

    @classmethod
    def parse(cls, text: str, *, bare_udp: LinkKind = LinkKind.UDPIN) -> Self:
        """Parse a pymavlink/MAVProxy connection string; ``udp:`` means ``bare_udp``.

        Raises :class:`ConnectionStringError` if it is bad.
        """
        if not isinstance(text, str):
            raise ConnectionStringError(text, f"must be a str, got {type(text).__name__}")
        s = text.strip()
        if not s:
            raise ConnectionStringError(text, "is empty")
        prefixes = {
            "udpin:": LinkKind.UDPIN,
            "udp:": bare_udp,
            "udpout:": LinkKind.UDPOUT,
            "tcp:": LinkKind.TCP,
            "tcpin:": LinkKind.TCPIN,
        }
        for prefix, kind in prefixes.items():
            if s.lower().startswith(prefix):
                host, port = _host_port(text, s[len(prefix) :], kind)
                return cls(kind, text, host=host, port=port)
        scheme = s.split(":", 1)[0].lower()
        if scheme in {"udpbcast", "mcast", "ws", "wss", "wsserver", "uds", "unix", "serial"}:
            raise ConnectionStringError(
                text,
                f"scheme {scheme!r} is not supported "
                "(use udpin:, udpout:, udp:, tcp:, tcpin: or DEVICE,BAUD)",
            )
        if "," in s or s.startswith("/") or s.upper().startswith("COM"):
            device, baud = _parse_serial(text, s)
            return cls(LinkKind.SERIAL, text, device=device, baud=baud)
        if ":" in s:
            host, port = _host_port(text, s, LinkKind.UDPIN)
            return cls(LinkKind.UDPIN, text, host=host, port=port)
        raise ConnectionStringError(
            text,
            "not a known form (expected udpin:HOST:PORT, "
            "udpout:HOST:PORT, udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or DEVICE,BAUD)",
        )


def _host_port(text: str, rest: str, kind: LinkKind) -> tuple[str, int]:
    if rest.startswith("["):  # [IPv6]:port
        end = rest.find("]")
        if end < 0 or rest[end + 1 : end + 2] != ":":
            raise ConnectionStringError(text, "expected [IPV6]:PORT")
        host, port_s = rest[1:end], rest[end + 2 :]
    else:
        host, sep, port_s = rest.rpartition(":")
        if not sep:
            raise ConnectionStringError(text, "expected HOST:PORT after the scheme")
        if ":" in host:
            raise ConnectionStringError(text, "too many ':' (write IPv6 hosts as [ADDR]:PORT)")
    if not host:
        raise ConnectionStringError(text, "host is empty")
    try:
        port = int(port_s)
    except ValueError:
        raise ConnectionStringError(text, f"port {port_s!r} is not a number") from None
    listening = kind in (LinkKind.UDPIN, LinkKind.TCPIN)
    low = 0 if listening else 1  # port 0 = "any free port" only makes sense for listening
    if not low <= port <= 65535:
        raise ConnectionStringError(text, f"port {port} is outside {low}..65535")
    return host, port


def _parse_serial(text: str, s: str) -> tuple[str, int]:
    device, sep, baud_s = s.partition(",")
    device = device.strip()
    if not device:
        raise ConnectionStringError(text, "serial device is empty")
    baud = DEFAULT_SERIAL_BAUD
    if sep:
        try:
            baud = int(baud_s.strip())
        except ValueError:
            raise ConnectionStringError(
                text, f"baud rate {baud_s.strip()!r} is not a number"
            ) from None
        if baud <= 0:
            raise ConnectionStringError(text, f"baud rate must be > 0, got {baud}")
    if baud not in _STANDARD_BAUDS:
        log.warning("connection %r: unusual baud rate %d", text, baud)
    return device, baud
