"""MqttSettings parsing, the bridge's queue policy and the `gcs-obstacles inject` arguments
(no broker needed)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TypedDict, cast

import pytest

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.cli import main as guidance_main
from gcs_guidance.shell.mqtt import MqttBridge, MqttSettings, encode_json
from virtual_obstacles.cli import main as obstacles_main
from virtual_obstacles.mqtt_inject import parse_broker_url, scenario_message

NO_ENV: dict[str, str] = {}


class TopicParts(TypedDict, total=False):
    """The keyword arguments of ``MqttSettings.from_url`` that name topic parts."""

    prefix: str
    vehicle_id: str


def test_full_url() -> None:
    s = MqttSettings.from_url("mqtt://op:p%40ss@broker.local:1884", env=NO_ENV)
    assert (s.host, s.port, s.username, s.password, s.tls) == (
        "broker.local",
        1884,
        "op",
        "p@ss",
        False,
    )
    assert s.topic_prefix() == "gcs/sys1/"
    assert s.topic_prefix(7) == "gcs/sys7/"


def test_defaults_and_tls_port() -> None:
    assert MqttSettings.from_url("mqtt://h", env=NO_ENV).port == 1883
    s = MqttSettings.from_url("mqtts://h", env=NO_ENV)
    assert (s.port, s.tls, s.tls_insecure, s.ca_file) == (8883, True, False, None)
    assert s.username is None and s.password is None


def test_password_never_shown() -> None:
    s = MqttSettings.from_url("mqtt://op:hunter2@h:1883", env=NO_ENV)
    assert "hunter2" not in repr(s)
    assert "hunter2" not in str(s)
    assert s.display_url == "mqtt://op:***@h:1883"
    with pytest.raises(ConfigError) as err:
        MqttSettings.from_url("mqtt://op:hunter2@h:99999", env=NO_ENV)
    assert "hunter2" not in str(err.value) and "port" in str(err.value)


@pytest.mark.parametrize("secret", ["pa/ss", "pa?ss", "p@ss", "pa#ss", "p:a:ss"])
def test_unescaped_password_never_in_errors(
    secret: str, capsys: pytest.CaptureFixture[str]
) -> None:
    url = f"mqtt://op:{secret}@h:1883x"
    with pytest.raises(ConfigError) as err:
        MqttSettings.from_url(url, env=NO_ENV)
    assert secret not in str(err.value)
    assert obstacles_main(["inject", "--mqtt", url, "--remove", "X"]) == 2
    assert secret not in capsys.readouterr().err


def test_environment_credentials_and_tls(tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    env = {
        "MQTT_USERNAME": "envuser",
        "MQTT_PASSWORD": "envpass",
        "MQTT_CA_FILE": str(ca),
        "MQTT_TLS_INSECURE": "true",
    }
    s = MqttSettings.from_url("mqtts://h", env=env)
    assert (s.username, s.password, s.ca_file, s.tls_insecure) == (
        "envuser",
        "envpass",
        str(ca),
        True,
    )
    # The URL's user wins; plain mqtt:// ignores the TLS variables.
    s = MqttSettings.from_url("mqtt://u:p@h", env=env)
    assert (s.username, s.password, s.ca_file, s.tls_insecure) == ("u", "p", None, False)


def test_query_options(tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    s = MqttSettings.from_url(
        f"mqtts://h/?ca_file={ca}&insecure=1&keepalive=3&client_id=g1", env=NO_ENV
    )
    assert (s.ca_file, s.tls_insecure, s.keepalive_s, s.client_id) == (str(ca), True, 3, "g1")
    # Keyword arguments win over the query.
    s = MqttSettings.from_url("mqtt://h/?keepalive=3", env=NO_ENV, keepalive_s=9)
    assert s.keepalive_s == 9


def test_prefix_and_vehicle_id() -> None:
    assert MqttSettings.from_url("mqtt://h", vehicle_id="uav7", env=NO_ENV).topic_prefix() == (
        "gcs/uav7/"
    )
    assert MqttSettings.from_url("mqtt://h", prefix="fleet/a", env=NO_ENV).topic_prefix() == (
        "fleet/a/"
    )


@pytest.mark.parametrize(
    ("url", "field"),
    [
        ("http://h", "scheme"),
        ("h:1883", "scheme"),
        ("mqtt://", "host"),
        ("mqtt://h:notaport", "port"),
        ("mqtt://h:0", "port"),
        ("mqtt://h/topic", "path"),
        ("mqtt://h/?colour=red", "query"),
        ("mqtt://h/?keepalive=soon", "keepalive"),
        ("mqtt://h/?keepalive=0", "keepalive"),
        ("mqtt://h/?insecure=1", "insecure"),
        ("mqtts://h/?insecure=maybe", "insecure"),
        ("mqtt://h/?ca_file=/x.pem", "ca_file"),
        ("mqtts://h/?ca_file=/nonexistent/ca.pem", "ca_file"),
        ("mqtt://:pw@h", "username"),
    ],
)
def test_bad_urls_name_the_field(url: str, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        MqttSettings.from_url(url, env=NO_ENV)
    assert f": {field}:" in str(err.value), str(err.value)
    assert "MQTT URL" in str(err.value)


@pytest.mark.parametrize(("kw", "value"), [("prefix", "gcs/+/"), ("vehicle_id", "a/b")])
def test_bad_topic_parts(kw: str, value: str) -> None:
    with pytest.raises(ConfigError, match=kw):
        MqttSettings.from_url("mqtt://h", env=NO_ENV, **cast(TopicParts, {kw: value}))


def test_gcs_guidance_rejects_bad_mqtt_url(capsys: pytest.CaptureFixture[str]) -> None:
    code = guidance_main(
        ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty", "--mqtt", "ftp://h"]
    )
    assert code == 2
    assert "scheme" in capsys.readouterr().err


class _FakeService:
    def __init__(self, target_system: int | None = None) -> None:
        self.listeners: list[Any] = []
        self.target_system = target_system
        self.vehicle_sysid: int | None = None


@pytest.mark.parametrize(
    ("target", "vehicle_id", "expected"),
    [(None, None, "gcs/sys1/"), (3, None, "gcs/sys3/"), (3, "uav-a", "gcs/uav-a/")],
)
def test_default_vehicle_id(target: int | None, vehicle_id: str | None, expected: str) -> None:
    settings = MqttSettings.from_url("mqtt://h", vehicle_id=vehicle_id, env=NO_ENV)
    bridge = MqttBridge(settings, _FakeService(target))  # type: ignore[arg-type]
    assert bridge.prefix == expected


def test_queue_drops_oldest_and_keeps_newest_obstacles() -> None:
    settings = MqttSettings.from_url("mqtt://h", env=NO_ENV)
    settings = type(settings)(**{**settings.__dict__, "queue_size": 3})
    bridge = MqttBridge(settings, _FakeService())  # type: ignore[arg-type]
    for k in range(10):
        bridge._on_bus("events", {"n": k})
    bridge._on_bus("obstacles", {"obstacles": [1]})
    bridge._on_bus("obstacles", {"obstacles": [2]})
    assert bridge.dropped == 9
    items = [bridge._queue.get_nowait() for _ in range(bridge._queue.qsize())]
    assert [p["n"] for k, p in items if k == "events"] == [9]
    # The retained set is kept aside: the newest one is never lost to the queue.
    assert bridge._obstacles == {"obstacles": [2]} and bridge._obstacles_dirty


def test_json_without_nan() -> None:
    assert json.loads(encode_json({"a": float("nan"), "b": [1.0, float("inf")]})) == {
        "a": None,
        "b": [1.0, None],
    }


# -- gcs-obstacles inject: argument errors exit 2 without touching a broker -------------------
@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["inject", "--vehicle", "sys1", "--remove", "X"], "--mqtt"),  # missing --mqtt
        (["inject", "--mqtt", "mqtt://127.0.0.1:1"], "one of the arguments"),
        (["inject", "--mqtt", "mqtt://h", "--remove", "X", "--add", "{}"], "not allowed"),
        (["inject", "--mqtt", "mqtt://h", "--remove", "X", "--timeout", "-1"], "positive"),
    ],
)
def test_inject_usage_errors(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        obstacles_main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--mqtt", "http://h", "--remove", "X"], "scheme"),
        (["--mqtt", "mqtt://u:pw@h:x", "--remove", "X"], "port"),
        (["--mqtt", "mqtt://h", "--add", "{not json"], "invalid JSON"),
        (["--mqtt", "mqtt://h", "--add", '{"id": "X", "kind": "box"}'], "'X'"),
        (
            [
                "--mqtt",
                "mqtt://h",
                "--add",
                '{"id": "N", "kind": "box", "center_ne": [1, 2], "size_m": [-5, 5],'
                ' "height_m": 10}',
            ],
            "size_m",
        ),
        (["--mqtt", "mqtt://h", "--add", '{"op": "remove", "id": "X"}'], "add or move"),
        (["--mqtt", "mqtt://h", "--scenario", "no-such-scenario"], "no-such-scenario"),
        (["--mqtt", "mqtt://h", "--vehicle", "a/b", "--remove", "X"], "--vehicle"),
        (["--mqtt", "mqtt://h", "--remove", ""], "--remove"),
    ],
)
def test_inject_bad_values(
    extra: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert obstacles_main(["inject", *extra]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert "pw" not in err


def test_inject_url_parser_env() -> None:
    a = parse_broker_url("mqtt://h", env={"MQTT_USERNAME": "u", "MQTT_PASSWORD": "zz9pw"})
    assert (a.host, a.port, a.username, a.password) == ("h", 1883, "u", "zz9pw")
    assert "zz9pw" not in repr(a) and "zz9pw" not in a.display
    assert parse_broker_url("mqtts://h:1", env={}).tls


def test_scenario_message_is_a_set() -> None:
    suffix, payload = scenario_message("flight-test")
    doc = json.loads(payload)
    assert suffix == "obstacles/set" and doc["op"] == "set"
    assert [o["id"] for o in doc["obstacles"]] == ["A", "B", "C"]
