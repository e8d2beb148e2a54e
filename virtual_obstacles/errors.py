"""Exceptions of the virtual_obstacles package: one base class, specific subclasses."""

from __future__ import annotations


class ObstaclesError(Exception):
    """Base class of every error raised by virtual_obstacles."""


class ScenarioError(ObstaclesError, ValueError):
    """A scenario file is invalid.

    The message is one line naming the file, the key and the reason, e.g.
    ``paper.toml: obstacles[3].size_m: must be positive, got -2.0``. When a file has several
    problems, ``problems`` holds one such line per problem (the message is the first one), so
    ``gcs-obstacles check`` can report them all while loading still fails as a whole.
    """

    def __init__(
        self,
        source: str,
        key: str,
        reason: str,
        problems: tuple[str, ...] = (),
    ) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        line = format_problem(source, key, reason)
        self.problems: tuple[str, ...] = problems or (line,)
        super().__init__(line)


class CameraError(ObstaclesError, ValueError):
    """A render request is malformed (non-finite pose, airspeed not positive, ...)."""


class InjectionError(ObstaclesError, ValueError):
    """An obstacle injection message is malformed or cannot be applied.

    ``obstacle_id`` is the id the message refers to (``None`` if it could not be read) and
    ``reason`` says what is wrong, naming the field where there is one.
    """

    def __init__(self, obstacle_id: str | None, reason: str) -> None:
        self.obstacle_id = obstacle_id
        self.reason = reason
        who = f"obstacle {obstacle_id!r}" if obstacle_id is not None else "injection"
        super().__init__(f"{who}: {reason}")


def format_problem(source: str, key: str, reason: str) -> str:
    """One problem line: ``<source>: <key>: <reason>`` (newlines folded so it stays one line)."""
    text = f"{source}: {key}: {reason}" if key else f"{source}: {reason}"
    return " ".join(text.split())
