"""The argparse parsers of the three commands, walked option by option."""

from __future__ import annotations

import argparse
from collections.abc import Iterator


def parsers() -> dict[str, argparse.ArgumentParser]:
    """Command name -> its top-level parser (gcs-sitl's ``bench`` has its own)."""
    from gcs_guidance.shell.cli import build_parser
    from sitl.bench import parser as sitl_bench_parser
    from sitl.cli import run_parser
    from virtual_obstacles.cli import _build_parser

    return {
        "gcs-guidance": build_parser(),
        "gcs-sitl": run_parser(),
        "gcs-sitl bench": sitl_bench_parser(),
        "gcs-obstacles": _build_parser(),
    }


def walk(name: str, parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.Action]]:
    """(``command [subcommand]``, action) for every argument of ``parser`` and its
    subcommands; the subparsers action itself and ``-h`` are left out."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from walk(f"{name} {sub_name}", sub)
        elif not isinstance(action, argparse._HelpAction):
            yield name, action


def undocumented(
    chosen: dict[str, argparse.ArgumentParser] | None = None,
) -> list[str]:
    """Options whose help is missing, or which have a default their help does not give
    (of ``chosen``, default: the three commands)."""
    problems = []
    for name, parser in (parsers() if chosen is None else chosen).items():
        for where, action in walk(name, parser):
            label = f"{where} {'/'.join(action.option_strings) or action.dest}"
            text = action.help or ""
            if not text or text == argparse.SUPPRESS:
                problems.append(f"{label}: no help")
                continue
            default = action.default
            shown = default not in (None, False, [], argparse.SUPPRESS) and not isinstance(
                action, argparse._VersionAction
            )
            if shown and "default" not in text and "%(default)" not in text:
                problems.append(f"{label}: default {default!r} not in its help")
    return problems
