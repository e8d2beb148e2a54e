"""The compose stack under a real Docker engine: build the image with the legacy builder, bring
the three services up, wait for their health checks, read the service's state on the broker
through the published port, inject an obstacle from inside the guidance container, and take
the stack down again. Then compose.fleet.yaml beside it, on the same image: both guidance
services healthy (each guiding both its vehicles), every vehicle's state on the broker, and
each service's log naming the other's vehicles as left to another service.

Skipped, with the reason, where no Docker engine answers (or its base images can neither be
found nor pulled). .ci/run provides an engine on the CI machines before the tests run and sets
GCS_REQUIRE_DOCKER=1, which turns the skip into a failure.
Everything here waits for a condition with a generous deadline: nothing depends on how fast
the machine is.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import pytest

from gcs_guidance._version import __version__
from tests.docker.files import COMPOSE, COMPOSE_FLEET, DEMO_LOGINS, REPO, compose

pytestmark = [pytest.mark.docker, pytest.mark.timeout(1800)]

IMAGE = f"gcs-guidance:{__version__}"  # compose.yaml's tag
BASES = ("python:3.11-slim", "eclipse-mosquitto:2")
# Our layers on top of the base, a guard against the image growing back: matplotlib alone
# added about 100 MB, numpy and scipy need about 150.
MAX_ADDED_MB = 250
BUILD_TIMEOUT_S = 1200.0
HEALTHY_TIMEOUT_S = 300.0
STATE_TIMEOUT_S = 180.0


def _run(
    argv: list[str], timeout: float, env: dict[str, str] | None = None, check: bool = False
) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO, check=False
    )
    if check and proc.returncode != 0:
        output = proc.stdout[-6000:] + proc.stderr[-6000:]
        raise AssertionError(f"{' '.join(argv)}: exit {proc.returncode}\n{output}")
    return proc


def _skip(reason: str) -> NoReturn:
    if os.environ.get("GCS_REQUIRE_DOCKER") == "1":
        pytest.fail(f"GCS_REQUIRE_DOCKER=1, but {reason}")
    pytest.skip(reason)


def _engine_or_skip() -> list[str]:
    """The compose command (Compose v1's ``docker-compose``, else v2's ``docker compose``),
    or a skip naming what is missing."""
    if shutil.which("docker") is None:
        _skip("no docker command on this machine")
    try:
        info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout=60)
    except subprocess.TimeoutExpired:
        _skip("no Docker engine answers ('docker info' timed out)")
    if info.returncode != 0 or not info.stdout.strip():
        reason = (info.stderr.strip().splitlines() or ["no answer"])[-1]
        _skip(f"no Docker engine answers ('docker info': {reason})")
    if shutil.which("docker-compose") is not None:
        compose_cmd = ["docker-compose"]
    elif _run(["docker", "compose", "version"], timeout=60).returncode == 0:
        compose_cmd = ["docker", "compose"]
    else:
        _skip("a Docker engine answers, but neither docker-compose nor 'docker compose'")
    for image in BASES:
        if _run(["docker", "image", "inspect", image], timeout=60).returncode == 0:
            continue
        pulled = _run(["docker", "pull", image], timeout=600)
        if pulled.returncode != 0:
            _skip(f"base image {image} is not on this engine and cannot be pulled")
    return compose_cmd


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(what: str, timeout: float, probe: Callable[[], Any], describe: Callable[[], str]) -> Any:
    """Poll ``probe`` until it returns something truthy; fail after ``timeout`` seconds with
    ``describe()`` (logs, states) in the message."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout:.0f} s\n{describe()}")
        time.sleep(1.0)


@dataclass
class Stack:
    """One compose project of the repository's compose.yaml (or ``file``), on its own broker
    port and its own image tag (an override file points the project's services at it), so
    runs of this test from other checkouts on the same engine never swap images under each
    other."""

    compose_cmd: list[str]
    project: str
    mqtt_port: int
    override: Path
    build_s: float = 0.0
    figures: dict[str, Any] = field(default_factory=dict)
    file: Path = COMPOSE
    services: tuple[str, ...] = ("mosquitto", "guidance", "sitl")
    #: Another stack's image tag to run (default: this project's own, which it builds).
    image_tag: str | None = None

    @property
    def image(self) -> str:
        return self.image_tag or f"gcs-guidance:{self.project}"

    @property
    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            {
                "MQTT_HOST_PORT": str(self.mqtt_port),
                "DOCKER_BUILDKIT": "0",
                "COMPOSE_DOCKER_CLI_BUILD": "0",
                "COMPOSE_PROJECT_NAME": self.project,
            }
        )
        for key in ("MQTT_USERNAME", "MQTT_PASSWORD"):  # the file's demo login, not the host's
            env.pop(key, None)
        return env

    def compose(
        self, *args: str, timeout: float = 300.0, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        files = ["-f", str(self.file), "-f", str(self.override)]
        argv = [*self.compose_cmd, "-p", self.project, *files, *args]
        return _run(argv, timeout=timeout, env=self.env, check=check)

    def container(self, service: str) -> str:
        return self.compose("ps", "-q", service).stdout.strip()

    def health(self, service: str) -> str:
        cid = self.container(service)
        if not cid:
            return "no container"
        fmt = "{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}"
        return _run(["docker", "inspect", "-f", fmt, cid], timeout=60).stdout.strip()

    def logs(self) -> str:
        proc = self.compose("logs", "--no-color", "--tail", "40", timeout=120, check=False)
        states = {s: self.health(s) for s in self.services}
        return f"states: {states}\n{proc.stdout[-6000:]}{proc.stderr[-2000:]}"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    compose_cmd = _engine_or_skip()
    project = f"gcsguidancetest{uuid.uuid4().hex[:8]}"
    override = tmp_path_factory.mktemp("compose") / "override.yaml"
    st = Stack(compose_cmd, project, _free_tcp_port(), override)
    services = {name: {"image": st.image} for name in ("guidance", "sitl")}
    override.write_text(json.dumps({"services": services}), encoding="utf-8")  # JSON is YAML
    assert {compose()["services"][n]["image"] for n in services} == {IMAGE}
    t0 = time.monotonic()
    _run(
        ["docker", "build", "-t", st.image, "."],
        timeout=BUILD_TIMEOUT_S,
        env={**os.environ, "DOCKER_BUILDKIT": "0"},
        check=True,
    )
    st.build_s = time.monotonic() - t0
    try:
        st.compose("up", "-d", "--no-build", timeout=600)
        yield st
    finally:
        st.compose("down", "--volumes", "--remove-orphans", "--timeout", "30", check=False)
        _run(["docker", "image", "rm", st.image], timeout=120)  # the untag; layers stay cached
        print(f"\ndocker engine test figures: build {st.build_s:.0f} s, {st.figures}")


def _size_mb(image: str) -> float:
    out = _run(["docker", "image", "inspect", "-f", "{{.Size}}", image], timeout=60, check=True)
    return int(out.stdout.strip()) / 1e6


def test_image_is_slim(stack: Stack) -> None:
    total = _size_mb(stack.image)
    added = total - _size_mb(BASES[0])
    stack.figures.update(image_mb=round(total), added_mb=round(added))
    assert added <= MAX_ADDED_MB, f"the image adds {added:.0f} MB to its base"
    probe = (
        "import importlib.util, os, sys; "
        "assert importlib.util.find_spec('matplotlib') is None, 'matplotlib in the image'; "
        "assert not os.path.exists('/opt/venv/bin/pip'), 'pip left in the venv'; "
        "assert os.getuid() != 0, 'runs as root'; print('ok')"
    )
    proc = _run(["docker", "run", "--rm", stack.image, "python", "-c", probe], timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    proc = _run(["docker", "run", "--rm", stack.image, "gcs-sitl", "--version"], timeout=300)
    assert proc.stdout.strip() == f"gcs-sitl {__version__}", proc.stderr


def test_services_become_healthy(stack: Stack) -> None:
    t0 = time.monotonic()
    for service in ("mosquitto", "guidance"):
        _wait(
            f"{service} healthy",
            HEALTHY_TIMEOUT_S,
            lambda s=service: stack.health(s) == "healthy",  # type: ignore[misc]
            stack.logs,
        )
    # sitl has no health check (it writes no status file): it starts once guidance is healthy.
    _wait("sitl running", HEALTHY_TIMEOUT_S, lambda: stack.health("sitl") == "running", stack.logs)
    stack.figures["healthy_s"] = round(time.monotonic() - t0)
    sitl_log = stack.compose("logs", "--no-color", "sitl").stdout
    assert "scenario flight-test" in sitl_log and "sending to udp:guidance:14550" in sitl_log


class _Subscriber:
    """paho-mqtt on the broker's published host port, with the demo viewer's login (the ACL
    lets the guidance service's own login publish its state, not read it)."""

    def __init__(self, port: int, topic: str) -> None:
        import paho.mqtt.client as mqtt
        from paho.mqtt.enums import CallbackAPIVersion

        self.messages: list[dict[str, Any]] = []
        #: The topic of each message, in the same order.
        self.topics: list[str] = []
        self._lock = threading.Lock()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2)
        self.client.username_pw_set("viewer", DEMO_LOGINS["viewer"])
        self.client.on_connect = lambda c, *_: c.subscribe(topic, qos=0)
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port, keepalive=30)
        self.client.loop_start()

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        try:
            payload = json.loads(msg.payload)
        except ValueError:
            return
        with self._lock:
            self.messages.append(payload)
            self.topics.append(str(msg.topic))

    def seen(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self.messages)

    def seen_on(self) -> list[tuple[str, dict[str, Any]]]:
        """(topic, payload) of every message so far."""
        with self._lock:
            return list(zip(self.topics, self.messages, strict=True))

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def _linked_state(stack: Stack) -> dict[str, Any]:
    """A state message with the vehicle linked, read on the broker's published host port
    (so the service is on the broker, subscribed, and hears the SITL)."""
    _wait("guidance healthy", HEALTHY_TIMEOUT_S, lambda: stack.health("guidance") == "healthy",
          stack.logs)  # fmt: skip
    sub = _Subscriber(stack.mqtt_port, "gcs/sys1/state")
    try:
        linked = _wait(
            "a state message with the vehicle linked, on the published broker port",
            STATE_TIMEOUT_S,
            lambda: [m for m in sub.seen() if m.get("link") == "ok"],
            lambda: f"state messages: {sub.seen()[-3:]}\n{stack.logs()}",
        )
    finally:
        sub.close()
    state: dict[str, Any] = linked[-1]
    return state


def test_state_messages_reach_the_broker(stack: Stack) -> None:
    state = _linked_state(stack)
    assert state["mode"] in ("AUTO", "GUIDED"), state
    assert len(state["pos_ned_m"]) == 3 and state["airspeed_mps"] > 0, state


def test_injected_obstacle_is_applied(stack: Stack) -> None:
    _linked_state(stack)
    # 300 m north of the mission line (north = -100), so never on top of the vehicle.
    obstacle = {"id": "T1", "kind": "box", "center_ne": [300, 0], "size_m": [20, 20],
                "height_m": 100}  # fmt: skip
    # As the operator: the ACL refuses injections from the guidance service's own login.
    proc = stack.compose(
        "exec", "-T", "-e", "MQTT_USERNAME=operator", "-e",
        f"MQTT_PASSWORD={DEMO_LOGINS['operator']}",
        "guidance", "gcs-obstacles", "inject", "--mqtt", "mqtt://mosquitto:1883",
        "--vehicle", "sys1", "--timeout", "60", "--add", json.dumps(obstacle),
        timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, f"{proc.stdout}{proc.stderr}\n{stack.logs()}"
    event = json.loads(proc.stdout.strip().splitlines()[-1])
    assert event["type"] == "injection_applied" and event["id"] == "T1", event


# -- compose.fleet.yaml -------------------------------------------------------------------------
FLEET_SERVICES = ("mosquitto", "sitl", "guidance-a", "guidance-b")
#: Each guidance service's vehicles, as compose.fleet.yaml's --target-system gives them.
OWNED = {"guidance-a": (1, 2), "guidance-b": (3, 4)}


@pytest.fixture(scope="module")
def fleet(stack: Stack, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """compose.fleet.yaml as a project of its own, on its own broker port, running the image
    the demo stack's fixture built (so nothing is built twice)."""
    override = tmp_path_factory.mktemp("compose-fleet") / "override.yaml"
    project = f"{stack.project}fleet"
    fl = Stack(stack.compose_cmd, project, _free_tcp_port(), override, file=COMPOSE_FLEET,
               services=FLEET_SERVICES, image_tag=stack.image)  # fmt: skip
    services = {name: {"image": stack.image} for name in ("sitl", *OWNED)}
    override.write_text(json.dumps({"services": services}), encoding="utf-8")
    assert {compose(COMPOSE_FLEET)["services"][n]["image"] for n in services} == {IMAGE}
    t0 = time.monotonic()
    try:
        fl.compose("up", "-d", "--no-build", timeout=600)
        yield fl
    finally:
        fl.compose("down", "--volumes", "--remove-orphans", "--timeout", "30", check=False)
        stack.figures["fleet_s"] = round(time.monotonic() - t0)


def test_fleet_services_each_guide_their_own_vehicles(fleet: Stack) -> None:
    for service in ("mosquitto", *OWNED):
        # A guidance service is healthy once both its vehicles' status files are fresh.
        _wait(
            f"{service} healthy",
            HEALTHY_TIMEOUT_S,
            lambda s=service: fleet.health(s) == "healthy",  # type: ignore[misc]
            fleet.logs,
        )
    sub = _Subscriber(fleet.mqtt_port, "gcs/+/state")
    wanted = {f"gcs/sys{n}/state" for owned in OWNED.values() for n in owned}
    try:
        _wait(
            "a state message with the vehicle linked from each of the four vehicles",
            STATE_TIMEOUT_S,
            lambda: wanted <= {t for t, m in sub.seen_on() if m.get("link") == "ok"},
            lambda: f"topics: {sorted({t for t, _ in sub.seen_on()})}\n{fleet.logs()}",
        )
    finally:
        sub.close()
    for service, owned in OWNED.items():
        log = fleet.compose("logs", "--no-color", service).stdout
        spelt = f"{owned[0]}-{owned[-1]}"
        for n in range(1, 5):
            adopted = f"guiding vehicle sysid {n} "
            left = f"sys {n} is not in --target-system {spelt}: left to another service"
            if n in owned:
                assert adopted in log and left not in log, (service, n, log[-3000:])
            else:
                assert adopted not in log and log.count(left) == 1, (service, n, log[-3000:])
