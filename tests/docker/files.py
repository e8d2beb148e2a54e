"""Readers of the repository's Docker files, shared by the tests in ``tests/docker``.

Nothing here needs a Docker engine: the Dockerfile, ``.dockerignore``, ``compose.yaml`` and
``compose.fleet.yaml`` are parsed the way the Docker tools read them (as far as these tests
need), and commands are checked against the real argument parsers of the project's entry
points.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import shlex
import shutil
import sys
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

try:
    import jsonschema  # noqa: F401  (imported here to fail early with the hint below)
    import yaml
except ImportError as err:  # pragma: no cover - environment problem
    raise ImportError(
        f"tests/docker need PyYAML and jsonschema ({err}): pip install PyYAML jsonschema"
        " (they belong in the test extras of pyproject.toml)"
    ) from err

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
COMPOSE = REPO / "compose.yaml"
#: The example of several guidance services, each owning a set of vehicles, on one link.
COMPOSE_FLEET = REPO / "compose.fleet.yaml"
COMPOSE_FILES = (COMPOSE, COMPOSE_FLEET)
MOSQUITTO_CONF = REPO / "docker" / "mosquitto" / "mosquitto.conf"
MOSQUITTO_PASSWD = REPO / "docker" / "mosquitto" / "passwd"
MOSQUITTO_ACL = REPO / "docker" / "mosquitto" / "acl"
#: The demo logins of docker/mosquitto/passwd besides the guidance service's (which compose
#: gives it in MQTT_USERNAME / MQTT_PASSWORD), as docs/docker.md documents them.
DEMO_LOGINS = {"operator": "operator-demo", "viewer": "viewer-demo"}
SCHEMA = Path(__file__).resolve().parent / "data" / "compose-spec.json"


# -- entry points -----------------------------------------------------------------------------
def _guidance_parser() -> argparse.ArgumentParser:
    from gcs_guidance.shell.cli import build_parser

    return build_parser()


def _sitl_parser() -> argparse.ArgumentParser:
    from sitl.cli import run_parser

    return run_parser()


def _sitl_args(args: list[str]) -> list[str]:
    # sitl.cli.main takes an optional leading "run" (and "bench", never used in compose).
    return args[1:] if args[:1] == ["run"] else args


# Entry point -> (its real argparse parser, how its main() pre-processes argv).
PARSERS: dict[str, tuple[Callable[[], argparse.ArgumentParser], Callable[[list[str]], list[str]]]]
PARSERS = {
    "gcs-guidance": (_guidance_parser, list),
    "gcs-sitl": (_sitl_parser, _sitl_args),
}


@cache
def entry_points() -> dict[str, str]:
    """``[project.scripts]`` of pyproject.toml: command name -> ``module:function``."""
    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    scripts: dict[str, str] = data["project"]["scripts"]
    return scripts


def executable(name: str) -> str:
    """The installed console script ``name``: next to this interpreter (the venv), else PATH."""
    beside = Path(sys.executable).parent / name
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise AssertionError(f"{name}: not installed (pip install -e '.[test]')")
    return found


class CommandError(AssertionError):
    """A command line that the entry point's own parser rejects."""


def parse_command(argv: list[str]) -> argparse.Namespace:
    """Parse ``argv`` (``[entry point, arg, ...]``) with that entry point's real parser.

    Raises :class:`CommandError` naming the command and argparse's message for an unknown
    entry point, an unknown option, a missing required option or a bad value.
    """
    if not argv:
        raise CommandError("empty command")
    prog, *args = argv
    if prog not in entry_points():
        raise CommandError(f"{prog!r} is not an entry point of pyproject.toml {entry_points()}")
    if prog not in PARSERS:
        raise CommandError(f"{prog!r}: no parser known to tests/docker/files.py")
    make_parser, preprocess = PARSERS[prog]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return make_parser().parse_args(preprocess(list(args)))
    except SystemExit as exc:
        raise CommandError(f"{shlex.join(argv)}: {err.getvalue().strip()}") from exc


# -- Dockerfile -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case, e.g. "RUN"
    args: str  # the rest of the logical line, continuations joined
    line: int  # first physical line, 1-based


def dockerfile_instructions(text: str) -> list[Instruction]:
    """Logical instructions of a Dockerfile: comment lines dropped (also inside a continued
    instruction, as Docker does), lines ending in the escape character ``\\`` joined."""
    out: list[Instruction] = []
    parts: list[str] = []
    start = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if not parts:
            start = number
        if stripped.endswith("\\"):
            parts.append(stripped[:-1].strip())
            continue
        parts.append(stripped)
        logical = " ".join(p for p in parts if p)
        parts = []
        keyword, _, args = logical.partition(" ")
        out.append(Instruction(keyword.upper(), args.strip(), start))
    if parts:
        raise AssertionError(f"Dockerfile ends inside a continued instruction (line {start})")
    return out


def exec_form(args: str, where: str) -> list[str]:
    """The JSON (exec) form ``["prog", "arg"]``; shell form is refused (no shell to trust)."""
    try:
        value = json.loads(args)
    except ValueError:
        raise AssertionError(f"{where}: not in exec (JSON array) form: {args}") from None
    if not (isinstance(value, list) and value and all(isinstance(v, str) for v in value)):
        raise AssertionError(f"{where}: expected a non-empty JSON array of strings: {args}")
    return value


def healthcheck_command(instr: Instruction) -> list[str]:
    """argv of ``HEALTHCHECK [--option=value ...] CMD [...]``."""
    m = re.fullmatch(r"(?P<opts>(?:--[a-z-]+=\S+\s+)*)CMD\s+(?P<cmd>.+)", instr.args, re.S)
    if m is None:
        raise AssertionError(f"HEALTHCHECK (line {instr.line}): expected '[--opt=v ...] CMD ...'")
    return exec_form(m["cmd"], f"HEALTHCHECK (line {instr.line})")


# -- .dockerignore ----------------------------------------------------------------------------
def _pattern_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern (Go filepath.Match plus ``**``) as a regex on a whole path."""
    out = []
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out.append("(?:.*/)?")
            i += 3
            continue
        if pattern.startswith("**", i):
            out.append(".*")
            i += 2
            continue
        if c == "*":
            out.append("[^/]*")
        elif c == "?":
            out.append("[^/]")
        elif c == "[":
            end = pattern.index("]", i)
            out.append("[" + pattern[i + 1 : end].replace("\\", "\\\\") + "]")
            i = end
        else:
            out.append(re.escape(c))
        i += 1
    return re.compile("".join(out))


@dataclass(frozen=True)
class DockerIgnore:
    """Docker's rule: the last pattern that matches a path or one of its parent directories
    decides; a ``!`` pattern re-includes."""

    patterns: tuple[tuple[bool, re.Pattern[str]], ...]  # (exclude?, regex)

    @classmethod
    def from_text(cls, text: str) -> DockerIgnore:
        pats = []
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            exclude = not line.startswith("!")
            line = line.lstrip("!").strip().strip("/")
            pats.append((exclude, _pattern_regex(line)))
        return cls(tuple(pats))

    def sent(self, path: str) -> bool:
        """True if ``path`` (relative, ``/``-separated) is in the build context."""
        parts = path.strip("/").split("/")
        candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        excluded = False
        for exclude, regex in self.patterns:
            if any(regex.fullmatch(c) for c in candidates):
                excluded = exclude
        return not excluded


# -- compose.yaml, compose.fleet.yaml ---------------------------------------------------------
@cache
def compose_text(path: Path = COMPOSE) -> str:
    return path.read_text(encoding="utf-8")


def compose(path: Path = COMPOSE) -> dict[str, Any]:
    """A compose file (default compose.yaml) as YAML data (anchors and ``<<`` merge keys
    resolved, as Compose does)."""
    data = yaml.safe_load(compose_text(path))
    assert isinstance(data, dict), f"{path.name}: top level is not a mapping"
    return data


def project_commands(path: Path = COMPOSE) -> dict[str, list[str]]:
    """Service name -> argv of every service of a compose file that runs the project's image."""
    return {
        name: service_command(service)
        for name, service in compose(path)["services"].items()
        if "build" in service
    }


_INTERPOLATION = re.compile(r"\$\$|\$\{(?P<name>\w+)(?::?[-?](?P<default>[^}]*))?\}")


def interpolate(value: str, env: Mapping[str, str] | None = None) -> str:
    """Compose's variable interpolation: ``${NAME:-default}`` from ``env`` (default: none set,
    so the file's defaults apply) and ``$$`` for a literal ``$``."""
    env = env or {}

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        return env.get(m["name"]) or (m["default"] or "")

    return _INTERPOLATION.sub(sub, value)


def service_command(service: Mapping[str, Any]) -> list[str]:
    command = service["command"]
    return list(command) if isinstance(command, list) else shlex.split(command)


def service_environment(service: Mapping[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.partition("=")[::2] for item in env)
    return {str(k): interpolate(str(v)) for k, v in env.items()}


def option(argv: Iterable[str], name: str) -> str:
    """The value of ``name VALUE`` or ``name=VALUE`` in ``argv``."""
    items = list(argv)
    for i, item in enumerate(items):
        if item == name and i + 1 < len(items):
            return items[i + 1]
        if item.startswith(name + "="):
            return item.split("=", 1)[1]
    raise AssertionError(f"{name} not in {shlex.join(items)}")
