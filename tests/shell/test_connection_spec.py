from __future__ import annotations

import pytest

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.links import open_link, parse_connection_spec
from mavcommon.connection import ConnectionSpec, LinkKind


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14550", LinkKind.UDPIN, "0.0.0.0", 14550),
        ("udp:127.0.0.1:14551", LinkKind.UDPIN, "127.0.0.1", 14551),
        ("UDP:127.0.0.1:14551", LinkKind.UDPIN, "127.0.0.1", 14551),
        ("127.0.0.1:14550", LinkKind.UDPIN, "127.0.0.1", 14550),
        ("udpout:127.0.0.1:14550", LinkKind.UDPOUT, "127.0.0.1", 14550),
        ("udpout:localhost:14550", LinkKind.UDPOUT, "localhost", 14550),
        ("tcp:127.0.0.1:5760", LinkKind.TCP, "127.0.0.1", 5760),
        ("tcpin:0.0.0.0:5760", LinkKind.TCPIN, "0.0.0.0", 5760),
        ("tcpin:0.0.0.0:0", LinkKind.TCPIN, "0.0.0.0", 0),
        ("udpout:[::1]:14550", LinkKind.UDPOUT, "::1", 14550),
        ("  tcp:10.0.0.2:5762 ", LinkKind.TCP, "10.0.0.2", 5762),
    ],
)
def test_socket_specs(text: str, kind: LinkKind, host: str, port: int) -> None:
    spec = parse_connection_spec(text)
    assert (spec.kind, spec.host, spec.port, spec.text) == (kind, host, port, text)


def test_the_service_parses_into_the_shared_spec() -> None:
    """One ``ConnectionSpec`` (mavcommon's); the shell only turns its errors into ConfigError."""
    spec = parse_connection_spec("udp:127.0.0.1:14550", bare_udp=LinkKind.UDPOUT)
    assert type(spec) is ConnectionSpec
    assert spec == ConnectionSpec.parse("udp:127.0.0.1:14550", bare_udp=LinkKind.UDPOUT)


def test_canonical() -> None:
    assert str(parse_connection_spec("udp:0.0.0.0:14550")) == "udpin:0.0.0.0:14550"
    assert str(parse_connection_spec("udpout:[::1]:1")) == "udpout:[::1]:1"
    assert str(parse_connection_spec("/dev/ttyUSB0")) == "/dev/ttyUSB0,115200"


@pytest.mark.parametrize(
    ("text", "device", "baud"),
    [
        ("/dev/ttyUSB0,57600", "/dev/ttyUSB0", 57600),
        ("/dev/ttyACM0", "/dev/ttyACM0", 115200),
        (
            "/dev/serial/by-id/usb-ArduPilot_fmuv3-if00,921600",
            "/dev/serial/by-id/usb-ArduPilot_fmuv3-if00",
            921600,
        ),
        ("COM3,57600", "COM3", 57600),
    ],
)
def test_serial_specs(text: str, device: str, baud: int) -> None:
    spec = parse_connection_spec(text)
    assert (spec.kind, spec.device, spec.baud) == (LinkKind.SERIAL, device, baud)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "empty"),
        ("udpin:14550", "expected HOST:PORT"),
        ("udpin::14550", "host is empty"),
        ("tcp:127.0.0.1:http", "port 'http' is not a number"),
        ("tcp:127.0.0.1:0", "port 0 is outside 1..65535"),
        ("udpout:127.0.0.1:70000", "outside 1..65535"),
        ("udpin:::1:14550", "too many ':'"),
        ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a number"),
        ("/dev/ttyUSB0,-9600", "baud rate must be > 0"),
        ("udpbcast:255.255.255.255:14550", "scheme 'udpbcast' is not supported"),
        ("ttyUSB0", "not a known form"),
    ],
)
def test_bad_specs_name_string_and_reason(text: str, reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_connection_spec(text)
    msg = str(info.value)
    assert reason in msg
    if text:
        assert repr(text) in msg


def test_open_link_parses() -> None:
    with pytest.raises(ConfigError, match="'tcp:nowhere'"):
        open_link("tcp:nowhere")
