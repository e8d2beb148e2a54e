"""Every command in compose.yaml and compose.fleet.yaml is a real entry point whose own parser
accepts its options, and whose values (connection strings, scenario, broker URL) the program
itself accepts."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.docker.files import (
    COMPOSE,
    COMPOSE_FLEET,
    DOCKERFILE,
    CommandError,
    compose,
    dockerfile_instructions,
    entry_points,
    exec_form,
    executable,
    healthcheck_command,
    parse_command,
    project_commands,
    service_environment,
)

#: Every service that runs the project's image, as (compose file, service name).
PROJECT_SERVICES = [
    (COMPOSE, "sitl"),
    (COMPOSE, "guidance"),
    (COMPOSE_FLEET, "sitl"),
    (COMPOSE_FLEET, "guidance-a"),
    (COMPOSE_FLEET, "guidance-b"),
]
IDS = [f"{path.name}:{name}" for path, name in PROJECT_SERVICES]


def _commands() -> dict[str, list[str]]:
    """Service name -> argv of every service of compose.yaml that runs the project's image."""
    return project_commands(COMPOSE)


def _dockerfile_commands() -> dict[str, list[str]]:
    out = {}
    for ins in dockerfile_instructions(DOCKERFILE.read_text(encoding="utf-8")):
        if ins.keyword == "CMD":
            out["CMD"] = exec_form(ins.args, "CMD")
        elif ins.keyword == "HEALTHCHECK":
            out["HEALTHCHECK"] = healthcheck_command(ins)
    return out


def test_every_project_service_has_a_command() -> None:
    assert set(_commands()) == {"sitl", "guidance"}
    assert set(project_commands(COMPOSE_FLEET)) == {"sitl", "guidance-a", "guidance-b"}
    assert {(p, n) for p in (COMPOSE, COMPOSE_FLEET) for n in project_commands(p)} == set(
        PROJECT_SERVICES
    )


@pytest.mark.parametrize(("path", "name"), PROJECT_SERVICES, ids=IDS)
def test_compose_command_parses_with_the_real_parser(path: Path, name: str) -> None:
    argv = project_commands(path)[name]
    assert argv[0] in entry_points(), f"{argv[0]} is no [project.scripts] entry"
    parse_command(argv)  # raises CommandError with argparse's message


@pytest.mark.parametrize(("path", "name"), PROJECT_SERVICES, ids=IDS)
def test_an_unknown_option_would_be_caught(path: Path, name: str) -> None:
    with pytest.raises(CommandError, match="unrecognized arguments"):
        parse_command([*project_commands(path)[name], "--no-such-option"])


def test_a_bad_target_system_set_would_be_caught() -> None:
    argv = project_commands(COMPOSE_FLEET)["guidance-a"]
    i = argv.index("--target-system")
    with pytest.raises(CommandError, match="argument --target-system: '2-1'"):
        parse_command([*argv[: i + 1], "2-1", *argv[i + 2 :]])


def test_an_unknown_program_would_be_caught() -> None:
    with pytest.raises(CommandError, match="not an entry point"):
        parse_command(["gcs-guidanse", "run"])


def test_sitl_values_are_accepted_by_the_sitl() -> None:
    from sitl.shell.links import parse_connection
    from virtual_obstacles.scenario import load_scenario

    args = parse_command(_commands()["sitl"])
    for out in args.out:
        spec = parse_connection(out, option="--out")
        assert spec.kind == "udpout" and spec.host == "guidance"
    assert args.master is None
    assert args.speedup == 1.0
    load_scenario(args.scenario)


def test_guidance_values_are_accepted_by_the_service(monkeypatch: pytest.MonkeyPatch) -> None:
    from gcs_guidance.shell.cli import _mqtt_settings
    from gcs_guidance.shell.links import parse_connection_spec
    from mavcommon.connection import LinkKind
    from virtual_obstacles.scenario import load_scenario

    args = parse_command(_commands()["guidance"])
    assert args.command == "run"
    spec = parse_connection_spec(args.connect)
    assert spec.kind is LinkKind.UDPIN and spec.host == "0.0.0.0"
    load_scenario(args.scenario)
    # The broker settings as the container builds them: URL from argv, login from the env.
    env = service_environment(compose()["services"]["guidance"])
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings: Any = _mqtt_settings(args)
    assert settings is not None
    if hasattr(settings, "username"):
        assert settings.username == env["MQTT_USERNAME"], "MQTT_USERNAME not honoured"


def _help_argv(argv: list[str]) -> list[str]:
    """``prog [subcommand] --help``: the subcommand's own help where there is one."""
    args = parse_command(argv)
    sub = getattr(args, "command", None)
    return [argv[0], sub, "--help"] if sub else [argv[0], "--help"]


def _all_commands() -> dict[str, list[str]]:
    fleet = {
        f"{COMPOSE_FLEET.name}:{n}": argv for n, argv in project_commands(COMPOSE_FLEET).items()
    }
    return {**_commands(), **fleet, **_dockerfile_commands()}


@pytest.mark.parametrize(
    "where",
    ["sitl", "guidance", "CMD", "HEALTHCHECK"]
    + [f"{COMPOSE_FLEET.name}:{n}" for n in ("sitl", "guidance-a", "guidance-b")],
)
def test_help_of_each_command_runs_and_lists_its_options(where: str) -> None:
    argv = _all_commands()[where]
    help_argv = _help_argv(argv)
    proc = subprocess.run(
        [executable(help_argv[0]), *help_argv[1:]], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: " + " ".join(help_argv[:-1]))
    for word in argv[1:]:
        if word.startswith("--"):
            assert word.split("=", 1)[0] in proc.stdout, f"{word} not in {help_argv} output"
