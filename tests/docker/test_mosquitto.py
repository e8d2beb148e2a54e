"""docker/mosquitto works with a real Mosquitto 2 (Debian's): the repository's config, moved
to a free loopback port, with the repository's password file and ACL, lets the demo users
in, keeps everybody else out, gives each user its topics only (the guidance service cannot
inject, a viewer cannot inject nor switch avoidance off, the operator can), and compose's
health check command passes against it."""

from __future__ import annotations

import asyncio
import getpass
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import aiomqtt
import pytest

from tests.docker.files import (
    DEMO_LOGINS,
    MOSQUITTO_ACL,
    MOSQUITTO_CONF,
    MOSQUITTO_PASSWD,
    compose,
    service_environment,
)

INSTALL_HINT = "needs Debian's mosquitto (apt-get install mosquitto; scripts/test.sh does)"


def _find(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    for d in ("/usr/sbin", "/usr/local/sbin"):
        if os.access(f"{d}/{name}", os.X_OK):
            return f"{d}/{name}"
    return None


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rewrite_config(text: str, port: int, passwd: Path, acl: Path) -> str:
    """The repository's config on ``127.0.0.1:port`` with ``passwd`` and ``acl``; everything
    else as is.

    Fails if the config no longer has exactly one listener, one password file and one ACL
    file, so the test never runs a config other than the one compose mounts.
    """
    out, listeners, password_files, acl_files = [], 0, 0, 0
    for line in text.splitlines():
        words = line.split()
        if words[:1] == ["listener"]:
            listeners += 1
            line = f"listener {port} 127.0.0.1"
        elif words[:1] == ["password_file"]:
            password_files += 1
            line = f"password_file {passwd}"
        elif words[:1] == ["acl_file"]:
            acl_files += 1
            line = f"acl_file {acl}"
        out.append(line)
    assert (listeners, password_files, acl_files) == (1, 1, 1), (
        "expected one listener, one password_file and one acl_file"
    )
    if os.geteuid() == 0:
        # As root Mosquitto drops to the 'mosquitto' user, which may not read the checkout.
        out.append(f"user {getpass.getuser()}")
    return "\n".join(out) + "\n"


@dataclass
class Broker:
    port: int
    log: Path

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


@pytest.fixture(scope="module")
def broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    exe = _find("mosquitto")
    if exe is None:
        pytest.fail(INSTALL_HINT, pytrace=False)
    work = tmp_path_factory.mktemp("mosquitto")
    port = _free_tcp_port()
    conf = work / "mosquitto.conf"
    text = MOSQUITTO_CONF.read_text(encoding="utf-8")
    conf.write_text(
        rewrite_config(text, port, MOSQUITTO_PASSWD.resolve(), MOSQUITTO_ACL.resolve()),
        encoding="utf-8",
    )
    log = work / "mosquitto.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [exe, "-c", str(conf)], stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )
    b = Broker(port, log)
    try:
        deadline = time.monotonic() + 10.0
        while True:
            assert proc.poll() is None, f"mosquitto exited: {b.log_text()}"
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    break
            except OSError:
                assert time.monotonic() < deadline, f"mosquitto not listening: {b.log_text()}"
                time.sleep(0.05)
        yield b
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _demo_login() -> tuple[str, str]:
    env = service_environment(compose()["services"]["guidance"])
    return env["MQTT_USERNAME"], env["MQTT_PASSWORD"]


def test_password_file_holds_only_the_demo_users() -> None:
    users = [line.split(":", 1)[0] for line in MOSQUITTO_PASSWD.read_text().splitlines() if line]
    assert users == [_demo_login()[0], *DEMO_LOGINS]
    # A mosquitto_passwd hash (PBKDF2-SHA512, "$7$"), never a clear-text password.
    assert MOSQUITTO_PASSWD.read_text().count(":$7$") == len(users)
    for password in (_demo_login()[1], *DEMO_LOGINS.values()):
        assert password not in MOSQUITTO_PASSWD.read_text()


def _login(role: str) -> tuple[str, str]:
    return _demo_login() if role == "guidance" else (role, DEMO_LOGINS[role])


def _client(broker: Broker, role: str) -> aiomqtt.Client:
    user, password = _login(role)
    return aiomqtt.Client("127.0.0.1", broker.port, username=user, password=password, timeout=5)


async def _delivered(broker: Broker, publisher: str, topic: str) -> bool:
    """Whether the operator, subscribed to ``gcs/#``, receives what ``publisher`` sends on
    ``topic``. A publish the ACL refuses is dropped silently (MQTT 3.1.1), so a marker the
    operator may publish follows it: Mosquitto forwards in order, so the refused message,
    had it passed, would have arrived first."""
    body, marker = uuid.uuid4().hex.encode(), uuid.uuid4().hex.encode()
    vid = uuid.uuid4().hex[:8]
    async with _client(broker, "operator") as watcher:
        await watcher.subscribe("gcs/#", qos=1)
        async with _client(broker, publisher) as pub:
            await pub.publish(topic.format(vid=vid), body, qos=1)
        await watcher.publish(f"gcs/{vid}/control", marker, qos=1)
        seen = []
        async with asyncio.timeout(10):
            async for message in watcher.messages:
                seen.append(message.payload)
                if message.payload == marker:
                    break
    return body in seen


@pytest.mark.parametrize(
    ("publisher", "topic", "allowed"),
    [
        ("guidance", "gcs/{vid}/state", True),
        ("guidance", "gcs/{vid}/events", True),
        ("guidance", "gcs/{vid}/obstacles/add", False),
        ("guidance", "gcs/{vid}/control", False),
        ("viewer", "gcs/{vid}/obstacles/add", False),
        ("viewer", "gcs/{vid}/control", False),
        ("viewer", "gcs/{vid}/state", False),
        ("operator", "gcs/{vid}/obstacles/set", True),
        ("operator", "gcs/{vid}/state", False),
        ("operator", "elsewhere/{vid}", False),
    ],
)
async def test_acl_gives_each_user_its_topics(
    broker: Broker, publisher: str, topic: str, allowed: bool
) -> None:
    assert await _delivered(broker, publisher, topic) is allowed


async def test_guidance_user_reads_only_injections_and_control(broker: Broker) -> None:
    vid = uuid.uuid4().hex[:8]
    async with _client(broker, "guidance") as service:
        await service.subscribe(f"gcs/{vid}/#", qos=1)
        async with _client(broker, "operator") as op:
            await op.publish(f"gcs/{vid}/obstacles/remove", b"1", qos=1)
            await op.publish(f"gcs/{vid}/control", b"2", qos=1)
        async with _client(broker, "guidance") as other:  # its own state: not for it to read
            await other.publish(f"gcs/{vid}/state", b"3", qos=1)
        async with _client(broker, "operator") as op:
            await op.publish(f"gcs/{vid}/control", b"end", qos=1)
        got = []
        async with asyncio.timeout(10):
            async for message in service.messages:
                got.append((str(message.topic).rsplit("/", 1)[-1], message.payload))
                if message.payload == b"end":
                    break
    assert got == [("remove", b"1"), ("control", b"2"), ("control", b"end")]


@pytest.mark.parametrize(
    ("user", "password"),
    [("gcs", "wrong-password"), ("nobody", "gcs-demo"), (None, None)],
    ids=["wrong-password", "unknown-user", "anonymous"],
)
async def test_others_are_refused(broker: Broker, user: str | None, password: str | None) -> None:
    with pytest.raises(aiomqtt.MqttError, match=r"(?i)not authori[sz]ed"):
        async with asyncio.timeout(10):
            async with aiomqtt.Client(
                "127.0.0.1", broker.port, username=user, password=password
            ) as c:
                await c.publish("gcs/test/refused", b"x")


def _healthcheck_shell(port: int) -> str:
    test = compose()["services"]["mosquitto"]["healthcheck"]["test"]
    assert test[0] == "CMD-SHELL" and len(test) == 2, test
    cmd: str = test[1].replace("$$", "$")  # compose's escape of a literal "$"
    assert " -p 1883 " in cmd, "the health check should name the port it checks"
    return cmd.replace(" -p 1883 ", f" -p {port} ")


def _run_healthcheck(port: int, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    if _find("mosquitto_sub") is None:
        pytest.skip("mosquitto_sub missing: apt-get install mosquitto-clients")
    return subprocess.run(
        ["sh", "-c", _healthcheck_shell(port)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=20,
    )


def test_compose_healthcheck_passes_against_the_broker(broker: Broker) -> None:
    env = service_environment(compose()["services"]["mosquitto"])
    proc = _run_healthcheck(broker.port, env)
    assert proc.returncode == 0, proc.stdout + proc.stderr + broker.log_text()


def test_compose_healthcheck_fails_with_a_wrong_login(broker: Broker) -> None:
    env = {**service_environment(compose()["services"]["mosquitto"]), "MQTT_PASSWORD": "nope"}
    assert _run_healthcheck(broker.port, env).returncode != 0


async def _inject(broker: Broker, role: str, vid: str, *args: str) -> tuple[int, str, str]:
    """``gcs-obstacles inject`` as a process, the login from the environment."""
    user, password = _login(role)
    proc = await asyncio.create_subprocess_exec(
        os.path.join(os.path.dirname(sys.executable), "gcs-obstacles"),
        "inject",
        "--mqtt",
        f"mqtt://127.0.0.1:{broker.port}",
        "--vehicle",
        vid,
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "MQTT_USERNAME": user, "MQTT_PASSWORD": password},
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout=60)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_only_the_operator_injects_obstacles_or_switches_avoidance_off(
    broker: Broker,
) -> None:
    """The guidance service on the shipped broker config: a viewer's injection and its
    'avoidance off' never reach it; the operator's do (also through gcs-obstacles inject)."""
    from gcs_guidance.shell.mqtt import MqttSettings, run_with_bridge
    from gcs_guidance.shell.service import GuidanceService, ServiceConfig
    from virtual_obstacles.scenario import load_scenario

    vid = "acl" + uuid.uuid4().hex[:8]
    prefix = f"gcs/{vid}/"
    user, password = _demo_login()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        mavlink_port = s.getsockname()[1]
    service = GuidanceService(
        ServiceConfig(
            connect=f"udpin:127.0.0.1:{mavlink_port}",
            scenario=load_scenario("empty"),
        )
    )
    mqtt = MqttSettings.from_url(
        f"mqtt://{user}:{password}@127.0.0.1:{broker.port}", vehicle_id=vid
    )
    stop = asyncio.Event()
    task = asyncio.create_task(run_with_bridge(service.run, service, mqtt, stop))
    far = {"kind": "cylinder", "center_ne": [400, 400], "radius_m": 5, "height_m": 30}
    try:
        async with _client(broker, "viewer") as viewer:
            await viewer.subscribe(prefix + "#", qos=1)
            events: list[dict[str, object]] = []

            async def until(pred: Callable[[], bool], what: str) -> None:
                async with asyncio.timeout(30):
                    async for message in viewer.messages:
                        if str(message.topic) == prefix + "events":
                            events.append(json.loads(message.payload))
                        elif str(message.topic) == prefix + "status":
                            events.append({"type": "status", "text": message.payload})
                        if pred():
                            return
                raise AssertionError(what)

            await until(lambda: {"type": "status", "text": b"online"} in events, "online")
            # The viewer may read everything, and may not inject nor switch avoidance off.
            await viewer.publish(prefix + "obstacles/add", json.dumps({"id": "V", **far}), qos=1)
            await viewer.publish(prefix + "control", b'{"avoidance": "off"}', qos=1)
            # Nor may the guidance service's own login.
            async with _client(broker, "guidance") as svc_login:
                await svc_login.publish(
                    prefix + "obstacles/add", json.dumps({"id": "G", **far}), qos=1
                )
            # The operator's injection comes after them; had theirs passed, they would have
            # been applied first (Mosquitto forwards in order).
            async with _client(broker, "operator") as op:
                await op.publish(prefix + "obstacles/add", json.dumps({"id": "OP", **far}), qos=1)
            await until(
                lambda: any(e.get("type") == "injection_applied" for e in events), "OP applied"
            )
            applied = [
                e for e in events if str(e.get("type", "")).startswith(("injection", "control"))
            ]
            assert [(e["type"], e.get("id")) for e in applied] == [("injection_applied", "OP")]
            assert [o.id for o in service.world.obstacles] == ["OP"]
            assert service.engine.config.avoidance_enabled
            async with _client(broker, "operator") as op:
                await op.publish(prefix + "control", b'{"avoidance": "off"}', qos=1)
            await until(lambda: any(e.get("type") == "control_applied" for e in events), "control")
            assert not service.engine.config.avoidance_enabled
        # gcs-obstacles inject with each login (from MQTT_USERNAME / MQTT_PASSWORD).
        code, out, err = await _inject(broker, "operator", vid, "--remove", "OP")
        assert code == 0 and json.loads(out)["type"] == "injection_applied", (out, err)
        code, out, err = await _inject(
            broker, "viewer", vid, "--add", json.dumps({"id": "V2", **far}), "--timeout", "2"
        )
        assert code == 1 and "no answer" in err, (out, err)
        assert "may viewer publish on" in err, err
        assert service.world.obstacles == ()
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
