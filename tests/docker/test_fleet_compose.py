"""compose.fleet.yaml: two guidance services, each owning a set of the SITL's vehicles, on one
vehicle link and one broker, wired consistently, every value as the programs themselves read
it (their real parsers), and its health checks run for real. The schema, Compose v1 and the
shared rules are in test_compose.py, the commands' parsers and help in test_commands.py;
tests/integration/test_fleet_sets.py flies the same wiring with real processes, and
tests/docker/test_engine.py runs the file under a real engine where one answers."""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from gcs_guidance.shell.fleet import vehicle_path
from tests.docker.files import (
    COMPOSE,
    COMPOSE_FLEET,
    REPO,
    compose,
    compose_text,
    executable,
    option,
    parse_command,
    project_commands,
    service_environment,
)

GUIDANCE = ("guidance-a", "guidance-b")


def _services() -> dict[str, dict[str, Any]]:
    services: dict[str, dict[str, Any]] = compose(COMPOSE_FLEET)["services"]
    return services


def _args(name: str) -> argparse.Namespace:
    return parse_command(project_commands(COMPOSE_FLEET)[name])


def _vehicles() -> set[int]:
    """The sysids the SITL flies: --sysid .. --sysid + --vehicles - 1."""
    sitl = _args("sitl")
    return set(range(sitl.sysid, sitl.sysid + sitl.vehicles))


def _health_commands(name: str) -> list[list[str]]:
    """The ``gcs-guidance health`` commands of a guidance service's CMD-SHELL check, which
    must all pass (``A && B``)."""
    test = _services()[name]["healthcheck"]["test"]
    assert test[0] == "CMD-SHELL" and len(test) == 2, test
    return [shlex.split(part) for part in test[1].split("&&")]


def test_the_four_services() -> None:
    assert set(_services()) == {"mosquitto", "sitl", *GUIDANCE}


def test_the_broker_is_the_demo_stacks_own() -> None:
    """The same Mosquitto service as compose.yaml (config, password file, ACL, port, health
    check), so everything tests/docker checks of that broker holds for this one too."""
    assert _services()["mosquitto"] == compose(COMPOSE)["services"]["mosquitto"]


def test_the_project_services_run_the_demo_stacks_image() -> None:
    demo = compose(COMPOSE)["services"]["guidance"]
    for name in ("sitl", *GUIDANCE):
        service = _services()[name]
        assert (service["build"], service["image"]) == (demo["build"], demo["image"]), name


def test_the_sitl_flies_four_vehicles_and_listens_for_ground_stations() -> None:
    from sitl.shell.links import parse_connection
    from virtual_obstacles.scenario import load_scenario

    sitl = _args("sitl")
    assert _vehicles() == {1, 2, 3, 4}
    assert sitl.out == [], "the services connect to the SITL; it sends nowhere of its own"
    spec = parse_connection(sitl.master, option="--master")
    assert spec.kind == "tcpin" and spec.host == "0.0.0.0"
    assert sitl.speedup == 1.0
    load_scenario(sitl.scenario)
    assert _services()["sitl"]["healthcheck"] == {"disable": True}


def test_each_guidance_service_connects_to_the_sitls_port() -> None:
    from gcs_guidance.shell.links import parse_connection_spec
    from mavcommon.connection import LinkKind

    master = option(project_commands(COMPOSE_FLEET)["sitl"], "--master")
    port = int(master.rsplit(":", 1)[1])
    for name in GUIDANCE:
        args = _args(name)
        assert args.command == "run"
        spec = parse_connection_spec(args.connect)
        assert (spec.kind, spec.host, spec.port) == (LinkKind.TCP, "sitl", port), name
        assert args.scenario == _args("sitl").scenario, name


def test_the_services_own_disjoint_sets_that_cover_every_vehicle() -> None:
    sets = {name: _args(name).target_system for name in GUIDANCE}
    for name, owned in sets.items():
        assert isinstance(owned, frozenset) and len(owned) >= 2, (name, owned)
    a, b = (sets[n] for n in GUIDANCE)
    assert not a & b, f"both services own {sorted(a & b)}"
    assert a | b == _vehicles(), "a vehicle nobody guides, or a set naming no vehicle"
    assert (sorted(a), sorted(b)) == ([1, 2], [3, 4])


def test_each_service_is_its_own_ground_station() -> None:
    """Distinct GCS system ids (the vehicles, and each other, tell them apart), neither a
    vehicle's."""
    sysids = [_args(name).sysid for name in GUIDANCE]
    assert sorted(sysids) == [254, 255]
    assert not set(sysids) & _vehicles()


def test_the_services_share_the_broker_with_credentials_from_the_environment() -> None:
    broker_env = service_environment(_services()["mosquitto"])
    for name in GUIDANCE:
        args = _args(name)
        url = urlsplit(args.mqtt)
        assert (url.scheme, url.hostname, url.port) == ("mqtt", "mosquitto", 1883), name
        assert url.username is None and url.password is None, "keep the password out of argv"
        assert args.mqtt_prefix is None and args.vehicle_id is None, "a fleet names its topics"
        assert service_environment(_services()[name]) == broker_env, name


def test_start_order() -> None:
    for name in GUIDANCE:
        depends = _services()[name]["depends_on"]
        assert depends == {
            "mosquitto": {"condition": "service_healthy"},
            "sitl": {"condition": "service_started"},
        }, name
        assert _services()[name]["restart"] == "unless-stopped"
    assert "depends_on" not in _services()["sitl"], "the SITL waits for nobody"


def test_each_health_check_watches_its_own_vehicles_status_files() -> None:
    """A fleet writes NAME-sys<N>.json per vehicle (none before it hears that vehicle): the
    check is healthy while every vehicle of the set has a fresh one."""
    for name in GUIDANCE:
        args = _args(name)
        wanted = sorted(str(vehicle_path(args.status_file, n)) for n in args.target_system)
        commands = _health_commands(name)
        checked = []
        for argv in commands:
            health = parse_command(argv)
            assert health.command == "health" and not health.require_link, argv
            checked.append(str(health.status_file))
        assert sorted(checked) == wanted, name


def _fresh(path: Path, link: str = "ok") -> None:
    path.write_text(f'{{"link": "{link}", "avoidance": "monitoring"}}', encoding="utf-8")


@pytest.mark.parametrize("name", GUIDANCE)
def test_the_health_checks_run(name: str, tmp_path: Path) -> None:
    """The CMD-SHELL check under sh, with the status files moved to a temporary directory:
    unhealthy until every vehicle's file is there, healthy then, unhealthy once one is
    stale."""
    args = _args(name)
    status = Path(args.status_file)
    test: str = _services()[name]["healthcheck"]["test"][1]
    local = test.replace("gcs-guidance ", shlex.quote(executable("gcs-guidance")) + " ")
    local = local.replace(str(status.parent) + "/", str(tmp_path) + "/")
    files = [tmp_path / f"{status.stem}-sys{n}{status.suffix}" for n in sorted(args.target_system)]

    def check() -> int:
        return subprocess.run(["sh", "-c", local], capture_output=True, timeout=60).returncode

    _fresh(files[0])
    assert check() == 1, "healthy with one vehicle's status missing"
    for path in files:
        _fresh(path)
    assert check() == 0
    stale = time.time() - 60.0
    os.utime(files[-1], (stale, stale))
    assert check() == 1, "healthy with a 60 s old status"


def test_how_to_run_it_is_documented() -> None:
    """The file, docs/docker.md and the README's fleet section give the same command, with a
    project name of its own (the default, the directory's, is compose.yaml's)."""
    run = "compose -f compose.fleet.yaml -p gcs-fleet up --build"
    assert run in compose_text(COMPOSE_FLEET)
    docs = (REPO / "docs" / "docker.md").read_text(encoding="utf-8")
    assert run in docs
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Several vehicles on one link", 1)[1].split("\n## ", 1)[0]
    assert run in section and "--target-system 1-2" in section
