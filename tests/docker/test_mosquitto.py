"""docker/mosquitto works with a real Mosquitto 2 (Debian's): the repository's config, moved
to a free loopback port, with the repository's password file, lets the demo user in, keeps
everybody else out, and compose's health check command passes against it."""

from __future__ import annotations

import asyncio
import getpass
import os
import shutil
import socket
import subprocess
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import aiomqtt
import pytest

from tests.docker.files import (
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


def rewrite_config(text: str, port: int, passwd: Path) -> str:
    """The repository's config on ``127.0.0.1:port`` with ``passwd``; everything else as is.

    Fails if the config no longer has exactly one listener and one password file, so the test
    never runs a config other than the one compose mounts.
    """
    out, listeners, password_files = [], 0, 0
    for line in text.splitlines():
        words = line.split()
        if words[:1] == ["listener"]:
            listeners += 1
            line = f"listener {port} 127.0.0.1"
        elif words[:1] == ["password_file"]:
            password_files += 1
            line = f"password_file {passwd}"
        out.append(line)
    assert (listeners, password_files) == (1, 1), "expected one listener and one password_file"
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
    conf.write_text(rewrite_config(text, port, MOSQUITTO_PASSWD.resolve()), encoding="utf-8")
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


def test_password_file_holds_only_the_demo_user() -> None:
    users = [line.split(":", 1)[0] for line in MOSQUITTO_PASSWD.read_text().splitlines() if line]
    assert users == [_demo_login()[0]]
    # A mosquitto_passwd hash (PBKDF2-SHA512, "$7$"), never a clear-text password.
    assert ":$7$" in MOSQUITTO_PASSWD.read_text()
    assert _demo_login()[1] not in MOSQUITTO_PASSWD.read_text()


async def test_demo_user_can_publish_and_subscribe(broker: Broker) -> None:
    user, password = _demo_login()
    topic = f"gcs/test/{uuid.uuid4().hex}"
    async with aiomqtt.Client("127.0.0.1", broker.port, username=user, password=password) as c:
        await c.publish(topic, b"hello", qos=1, retain=True)
    async with aiomqtt.Client("127.0.0.1", broker.port, username=user, password=password) as c:
        await c.subscribe(topic, qos=1)
        async with asyncio.timeout(5):
            message = await anext(aiter(c.messages))
        assert message.payload == b"hello"
        assert message.retain
        await c.publish(topic, b"", qos=1, retain=True)  # clear the retained message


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
