"""Every option that has a default says so in its --help (issue 11 §7).

The parsers of ``gcs-guidance`` (run, sim, eval, bench, export, health), ``gcs-sitl``,
``gcs-sitl bench`` and ``gcs-obstacles`` (every subcommand) are walked argument by argument
(``tests.package.parsers``), and each help is read as ``--help`` prints it (argparse's
``%(default)s`` expansion included). The rule:

- An argument whose default is not None and not ``argparse.SUPPRESS`` must have a help
  that contains the word "default" (any case). ``--version`` and ``-h`` are left out.
- Boolean flags (``store_true``, ``store_false``, ``BooleanOptionalAction``) are *not*
  exempt: "what happens without the flag" is the one thing a flag's help can leave unsaid,
  and whether a help "makes the off state clear" cannot be checked by a program except by
  this word. So a flag states its off state as ``(default: ...)``, like every other option
  (``--quiet``: "no progress line (default: print progress)").
- An empty-list default (``append`` options) counts too: the help says what applies when
  the option is not given (``--param``: "default: the family's own values").
- An argument whose default is None needs no "default" (``required`` ones, and those whose
  absence the help already describes); ``test_help.py`` checks that each has a help.

A second test holds the stated value to the real one for scalar defaults (numbers compared
as numbers, so ``10.0`` matches "default 10"; strings and paths as whole words), so a help
cannot keep an old default after the code changes it.
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Iterator
from pathlib import PurePath

import pytest

from tests.package.parsers import parsers, walk

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _parser_at(root: argparse.ArgumentParser, words: list[str]) -> argparse.ArgumentParser:
    """The (sub)parser reached from ``root`` by the subcommand names ``words``."""
    parser = root
    for word in words:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    return parser


def _rendered_help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The help of ``action`` as ``--help`` prints it (``%(default)s`` and so on expanded)."""
    return parser._get_formatter()._expand_help(action)


def _with_defaults(
    chosen: dict[str, argparse.ArgumentParser] | None = None,
) -> Iterator[tuple[str, argparse.Action, str]]:
    """(label, action, rendered help) of every argument the rule applies to."""
    for name, root in (parsers() if chosen is None else chosen).items():
        for where, action in walk(name, root):
            if isinstance(action, argparse._VersionAction):
                continue
            if action.default is None or action.default is argparse.SUPPRESS:
                continue
            if not action.help or action.help == argparse.SUPPRESS:
                continue  # no help at all: test_help.py reports it
            parser = _parser_at(root, where.split()[len(name.split()) :])
            label = f"{where} {'/'.join(action.option_strings) or action.dest}"
            yield label, action, _rendered_help(parser, action)


def missing_default(chosen: dict[str, argparse.ArgumentParser] | None = None) -> list[str]:
    """Arguments with a default whose help does not say "default"."""
    return [
        f"{label}: default {action.default!r}, help {text!r}"
        for label, action, text in _with_defaults(chosen)
        if "default" not in text.lower()
    ]


def _states(text: str, default: object) -> bool:
    if isinstance(default, bool):
        return True  # a flag's off state is words, not a value
    if isinstance(default, int | float):
        return any(math.isclose(float(n), float(default)) for n in _NUMBER.findall(text))
    if isinstance(default, str | PurePath):  # as a word: "a" is not in "default: b"
        return re.search(rf"(?<![\w-]){re.escape(str(default))}(?![\w-])", text) is not None
    return True  # lists and other values: the words of the help, not one value


def wrong_value(chosen: dict[str, argparse.ArgumentParser] | None = None) -> list[str]:
    """Scalar defaults whose help does not give the value the parser really uses."""
    return [
        f"{label}: default {action.default!r}, help {text!r}"
        for label, action, text in _with_defaults(chosen)
        if not _states(text, action.default)
    ]


def test_every_option_with_a_default_says_default() -> None:
    problems = missing_default()
    assert problems == [], "\n".join(problems)


def test_every_stated_default_is_the_parsers_own() -> None:
    problems = wrong_value()
    assert problems == [], "\n".join(problems)


def test_the_three_commands_have_options_with_defaults() -> None:
    """The walk reaches every command (a parser renamed away would pass vacuously)."""
    labels = [label for label, _, _ in _with_defaults()]
    for prefix in ("gcs-guidance run", "gcs-guidance sim", "gcs-sitl ", "gcs-sitl bench"):
        assert any(label.startswith(prefix) for label in labels), prefix
    assert any(label.startswith("gcs-obstacles ") for label in labels)


@pytest.fixture
def toy() -> dict[str, argparse.ArgumentParser]:
    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--version", action="version", version="x 1")
    p.add_argument("--rate", type=float, default=5.0, help="the rate")
    p.add_argument("--gain", type=float, default=2.0, help="the gain (default %(default)s)")
    p.add_argument("--old", type=float, default=3.0, help="the old one (default 4)")
    p.add_argument("--name", default=None, help="no default to state")
    p.add_argument("--hidden", default=1, help=argparse.SUPPRESS)
    sub = p.add_subparsers(dest="command")
    go = sub.add_parser("go")
    go.add_argument("--fast", action="store_true", help="go fast")
    go.add_argument("--slow", action="store_true", help="go slowly (default: walk)")
    go.add_argument("--tag", action="append", default=[], help="a tag, repeatable")
    go.add_argument("--mode", default="a", help="the mode (default: b)")
    return {"x": p}


def test_the_checker_catches_a_missing_default(toy: dict[str, argparse.ArgumentParser]) -> None:
    assert missing_default(toy) == [
        "x --rate: default 5.0, help 'the rate'",
        "x go --fast: default False, help 'go fast'",
        "x go --tag: default [], help 'a tag, repeatable'",
    ]


def test_the_checker_catches_a_stale_value(toy: dict[str, argparse.ArgumentParser]) -> None:
    assert wrong_value(toy) == [
        "x --rate: default 5.0, help 'the rate'",
        "x --old: default 3.0, help 'the old one (default 4)'",
        "x go --mode: default 'a', help 'the mode (default: b)'",
    ]
