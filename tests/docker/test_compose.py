"""compose.yaml: valid against the Compose Specification schema (vendored in data/), and its
three services wired to each other consistently; compose.fleet.yaml too, as far as the two
files share their rules (its own wiring: test_fleet_compose.py)."""

from __future__ import annotations

import copy
import hashlib
import json
import re
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import jsonschema
import pytest

from tests.docker.files import (
    COMPOSE,
    COMPOSE_FILES,
    DOCKERFILE,
    MOSQUITTO_ACL,
    MOSQUITTO_CONF,
    REPO,
    SCHEMA,
    compose,
    compose_text,
    interpolate,
    option,
    service_command,
    service_environment,
)

SCHEMA_SHA256 = "46b7d35f19dd93a05f8fea530291bf84d881c1791ec167ecf0e6fb94e639d496"


def _validator() -> jsonschema.protocols.Validator:
    schema = json.loads(SCHEMA.read_text(encoding="utf-8"))
    # The schema declares draft-07 as "https://json-schema.org/draft-07/schema" (no "#", https),
    # a spelling jsonschema does not map to a draft, so name the draft explicitly.
    assert "draft-07" in schema["$schema"]
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


def _errors(data: dict[str, Any]) -> list[str]:
    return [
        f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}"
        for e in _validator().iter_errors(data)
    ]


def test_vendored_schema_is_the_recorded_one() -> None:
    digest = hashlib.sha256(SCHEMA.read_bytes()).hexdigest()
    assert digest == SCHEMA_SHA256, "compose-spec.json changed: update data/README.md too"
    assert SCHEMA_SHA256 in (SCHEMA.parent / "README.md").read_text(encoding="utf-8")


FILES = pytest.mark.parametrize("path", COMPOSE_FILES, ids=[p.name for p in COMPOSE_FILES])


@FILES
def test_compose_file_validates_against_the_compose_specification(path: Path) -> None:
    errors = _errors(compose(path))
    assert errors == [], "\n".join(errors)


def _mutate(path: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(compose())
    *parents, last = path.split("/")
    node = data
    for key in parents:
        node = node[key]
    node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value"),
    [
        ("services/guidance/comand", ["gcs-guidance", "--help"]),  # misspelt key
        ("services/guidance/depends_on", {"mosquitto": {"condition": "service_ready"}}),
        ("services/mosquitto/ports", "1883:1883"),  # must be a list
        ("services/mosquitto/healthcheck", {"test": ["CMD", "true"], "intervall": "5s"}),
        ("volumes", {"data": {"driver": "local", "drvier_opts": {}}}),
        ("service", {}),  # unknown top-level key
    ],
)
def test_schema_rejects_broken_variants(path: str, value: Any) -> None:
    """The validator is strict enough to catch a typo (so the test above means something)."""
    assert _errors(_mutate(path, value)), f"{path} = {value!r} passed the schema"


def _services(path: Path = COMPOSE) -> dict[str, dict[str, Any]]:
    services: dict[str, dict[str, Any]] = compose(path)["services"]
    return services


def test_the_three_services() -> None:
    assert set(_services()) == {"mosquitto", "sitl", "guidance"}


@FILES
def test_services_restart_on_their_own(path: Path) -> None:
    for name, service in _services(path).items():
        assert service.get("restart") in ("always", "unless-stopped", "on-failure"), name


def test_sitl_and_guidance_run_the_image_built_from_the_repository() -> None:
    """Every service of either file that runs the project's image builds it from the
    Dockerfile (paths relative to the repository root, where both files are) and tags it
    alike, so the two stacks share one image."""
    images = set()
    for path in COMPOSE_FILES:
        for name, service in _services(path).items():
            if "image" in service and "build" not in service:
                assert not str(service["image"]).startswith("gcs-guidance"), (path.name, name)
                continue
            build = service["build"]
            if isinstance(build, str):
                build = {"context": build}
            context, dockerfile = build.get("context", "."), build.get("dockerfile", "Dockerfile")
            assert (path.parent / context / dockerfile).resolve() == DOCKERFILE, name
            images.add(service.get("image"))
    assert len(images) == 1, f"the services tag different images: {images}"


def _mounts(service: dict[str, Any]) -> dict[str, Path]:
    """Bind mounts of a service: container path -> repository path (must be read-only)."""
    out = {}
    for volume in service.get("volumes", []):
        assert isinstance(volume, str), "use the short volume syntax"
        source, target, *mode = volume.split(":")
        assert mode == ["ro"], f"{volume}: mount repository files read-only"
        out[target] = (REPO / source).resolve()
    return out


def _conf_lines(path: Path) -> list[list[str]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    return [line.split() for line in lines if line.strip() and not line.lstrip().startswith("#")]


def test_mosquitto_gets_its_config_and_password_file_from_the_repository() -> None:
    service = _services()["mosquitto"]
    assert service["image"] == "eclipse-mosquitto:2"
    mounts = _mounts(service)
    conf = mounts.pop("/mosquitto/config/mosquitto.conf")
    assert conf == MOSQUITTO_CONF.resolve()
    password_file = {w[1] for w in _conf_lines(conf) if w[0] == "password_file"}
    assert len(password_file) == 1, "one password_file in mosquitto.conf"
    (target,) = password_file
    assert mounts[target].is_file(), f"{target}: its repository file is missing"
    assert ["allow_anonymous", "false"] in _conf_lines(conf)
    acl_file = {w[1] for w in _conf_lines(conf) if w[0] == "acl_file"}
    assert len(acl_file) == 1, "one acl_file in mosquitto.conf"
    (acl_target,) = acl_file
    assert mounts[acl_target] == MOSQUITTO_ACL.resolve()


def test_mosquitto_is_reachable_from_the_host_and_checks_its_health() -> None:
    service = _services()["mosquitto"]
    listeners = [w for w in _conf_lines(MOSQUITTO_CONF) if w[0] == "listener"]
    assert [w[1] for w in listeners] == ["1883"], "one listener, port 1883"
    published = [interpolate(str(p)).rsplit(":", 2) for p in service["ports"]]
    assert any(p == ["127.0.0.1", "1883", "1883"] for p in published), service["ports"]
    test = service["healthcheck"]["test"]
    assert test[0] in ("CMD", "CMD-SHELL") and "mosquitto_sub" in " ".join(test[1:])
    assert not service["healthcheck"].get("disable")


def test_the_broker_host_port_is_configurable() -> None:
    """A machine that runs its own broker on 1883 moves the stack's with MQTT_HOST_PORT."""
    ports = _services()["mosquitto"]["ports"]
    moved = [interpolate(str(p), {"MQTT_HOST_PORT": "18830"}) for p in ports]
    assert moved == ["127.0.0.1:18830:1883"], ports


@FILES
def test_compose_v1_reads_the_file(path: Path) -> None:
    """Compose v1.29 (Debian's docker-compose) refuses a top-level `name:` and needs no
    `version:`; v2 takes both forms."""
    data = compose(path)
    assert "name" not in data, "Compose v1.29 rejects a top-level name:"
    assert "version" not in data


@FILES
def test_depends_on_names_real_services_and_their_health_checks(path: Path) -> None:
    services = _services(path)
    for name, service in services.items():
        for target, cond in (service.get("depends_on") or {}).items():
            assert target in services, f"{name} depends on unknown {target}"
            if cond["condition"] == "service_healthy":
                check = services[target].get("healthcheck", {})
                assert not check.get("disable"), f"{name} waits for {target}, which has no check"
                assert "build" in services[target] or check.get("test"), target


def test_depends_on_waits_for_health_where_a_health_check_exists() -> None:
    services = _services()
    assert services["guidance"]["depends_on"]["mosquitto"]["condition"] == "service_healthy"
    assert "sitl" not in (services["guidance"].get("depends_on") or {})
    assert services["sitl"]["healthcheck"] == {"disable": True}


def test_sitl_sends_to_the_port_guidance_listens_on() -> None:
    sitl = service_command(_services()["sitl"])
    guidance = service_command(_services()["guidance"])
    out = option(sitl, "--out")
    kind, host, port = out.split(":")
    assert kind in ("udp", "udpout") and host == "guidance"
    connect = option(guidance, "--connect")
    assert connect == f"udpin:0.0.0.0:{port}"
    assert option(sitl, "--scenario") == option(guidance, "--scenario") == "flight-test"
    assert option(sitl, "--speedup") == "1"


def test_guidance_uses_the_broker_with_credentials_from_the_environment() -> None:
    guidance = _services()["guidance"]
    url = urlsplit(option(service_command(guidance), "--mqtt"))
    assert url.scheme == "mqtt"
    assert url.hostname == "mosquitto" and url.port == 1883
    assert url.username is None and url.password is None, "keep the password out of argv"
    env = service_environment(guidance)
    assert env["MQTT_USERNAME"] and env["MQTT_PASSWORD"]
    assert env == service_environment(_services()["mosquitto"]), "one login for both"


@FILES
def test_no_password_in_any_command(path: Path) -> None:
    password = service_environment(_services()["guidance"])["MQTT_PASSWORD"]
    for name, service in _services(path).items():
        assert password not in " ".join(service_command(service) if "command" in service else [])
        test = " ".join(service.get("healthcheck", {}).get("test", []))
        assert password not in test, f"{name}: the health check shows the password in ps"


def test_demo_credentials_are_labelled_and_documented() -> None:
    env = service_environment(_services()["guidance"])
    for path in COMPOSE_FILES:
        assert re.search(r"demo credential", compose_text(path), re.I), path.name
    assert re.search(r"demo credential", MOSQUITTO_CONF.read_text(encoding="utf-8"), re.I)
    docs = (REPO / "docs" / "docker.md").read_text(encoding="utf-8")
    assert env["MQTT_USERNAME"] in docs and env["MQTT_PASSWORD"] in docs
