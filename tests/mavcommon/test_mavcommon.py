"""The neutral plumbing both ends share (``mavcommon``): one codec, one connection-string
parser, one mode table, one quaternion helper, one MQTT URL parser."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.core.depth_map import focal_px_from_fov
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.vehicle import ARDUPLANE_MODES
from gcs_guidance.shell.links import parse_connection_spec
from gcs_guidance.shell.mqtt import MqttSettings
from mavcommon import modes
from mavcommon.mqtt_url import parse_broker_url, redact
from mavcommon.quaternion import quaternion_from_euler, quaternion_roll
from sitl.core.autopilot import Mode
from sitl.errors import SitlConfigError
from sitl.protocol.codec import LinkCodec
from sitl.shell.links import parse_connection
from virtual_obstacles.mqtt_inject import InjectArgumentError
from virtual_obstacles.mqtt_inject import parse_broker_url as inject_broker_url
from virtual_obstacles.scenario import pinhole_focal_px


def _heartbeat(codec: MavCodec) -> bytes:
    msg = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 10, 4, 3
    )
    return codec.encode(msg)


def test_sitl_codec_resyncs_after_a_false_frame_start() -> None:
    """A stray 0xFD in noise claims a long frame; the real packet inside it survives."""
    sender = LinkCodec(1, 1)
    packet = _heartbeat(sender)
    vehicle = LinkCodec(1, 1)
    got = vehicle.parse(b"\xfd\xff" + packet + bytes(300))
    assert [m.get_type() for m in got] == ["HEARTBEAT"]
    assert vehicle.counters.messages_in == 1 and vehicle.counters.bad_data >= 1


def test_sitl_codec_drops_an_incomplete_datagram_tail() -> None:
    codec = LinkCodec(1, 1)
    packet = _heartbeat(LinkCodec(255, 190))
    assert codec.parse(packet[:10], datagram=True) == []
    assert codec.counters.bad_data == 1
    assert [m.get_type() for m in codec.parse(packet, datagram=True)] == ["HEARTBEAT"]


def test_both_ends_share_one_codec() -> None:
    assert issubclass(LinkCodec, MavCodec)


def test_sitl_connection_strings_take_ipv6() -> None:
    spec = parse_connection("udpout:[::1]:14550")
    assert (spec.kind, spec.host, spec.port) == ("udpout", "::1", 14550)
    assert parse_connection("udp:127.0.0.1:14550").kind == "udpout"
    assert parse_connection("udp:127.0.0.1:14550", option="--master").kind == "udpin"
    gcs = parse_connection_spec("udpout:[::1]:14550")
    assert (gcs.host, gcs.port) == (spec.host, spec.port)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("/dev/ttyUSB0,57600", "expected udp:HOST:PORT"),
        ("udpout:127.0.0.1:0", "outside 1..65535"),
        ("tcp:h:x", "is not a number"),
        ("udpin:::1:5", "too many ':'"),
    ],
)
def test_sitl_connection_errors_name_the_option(text: str, reason: str) -> None:
    with pytest.raises(SitlConfigError, match=reason) as info:
        parse_connection(text, option="--master")
    assert str(info.value).startswith(f"--master {text!r}: ")


def test_mode_table_is_the_dialects() -> None:
    enum = mavlink2.enums["PLANE_MODE"]
    assert modes.ARDUPLANE_MODES[mavlink2.PLANE_MODE_FLY_BY_WIRE_A] == "FBWA"
    assert modes.ARDUPLANE_MODES[mavlink2.PLANE_MODE_GUIDED] == "GUIDED"
    assert set(modes.ARDUPLANE_MODES) == set(enum) - {mavlink2.PLANE_MODE_ENUM_END}
    assert ARDUPLANE_MODES is modes.ARDUPLANE_MODES
    # The SITL's modes are the same numbers (docs/design.md: MANUAL 0 ... GUIDED 15).
    assert {m.name: int(m) for m in Mode} == {
        "MANUAL": 0, "CIRCLE": 1, "FBWA": 5, "AUTO": 10, "RTL": 11, "LOITER": 12, "GUIDED": 15,
    }  # fmt: skip
    assert all(modes.ARDUPLANE_MODES[int(m)] == m.name for m in Mode)


def test_quaternion_roll_inverts_quaternion_from_euler() -> None:
    for roll in (-1.2, -0.3, 0.0, 0.4, 1.0):
        q = quaternion_from_euler(roll, 0.1, 2.0)
        assert math.isclose(sum(c * c for c in q), 1.0)
        assert math.isclose(quaternion_roll(q), roll, abs_tol=1e-12)


def test_one_mqtt_url_parser_for_service_and_inject(tmp_path: object) -> None:
    url = "mqtts://user:s3cr%40t@broker.example:8884/?insecure=1&keepalive=30"
    shared = parse_broker_url(url, env={})
    service = MqttSettings.from_url(url, env={})
    inject = inject_broker_url(url, env={})
    assert (service.host, service.port, service.username, service.password) == (
        shared.host, shared.port, shared.username, shared.password,
    )  # fmt: skip
    assert service.tls_insecure and inject.tls_insecure and service.keepalive_s == 30
    assert inject.display == service.display_url == "mqtts://user:***@broker.example:8884"
    assert "s3cr" not in redact(url) and "s3cr" not in repr(shared)
    with pytest.raises(InjectArgumentError, match=r"^--mqtt mqtt://h:1/x: path: must be empty"):
        inject_broker_url("mqtt://h:1/x", env={})


def test_scenario_focal_length_is_the_cores() -> None:
    for pixels, fov in ((21, 0.9), (640, math.radians(60)), (1, 3.0)):
        assert pinhole_focal_px(pixels, fov) == focal_px_from_fov(pixels, fov)
