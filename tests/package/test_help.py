"""Every option of the three commands says what it does and, where it has one, its default."""

from __future__ import annotations

import pytest

from tests.package.parsers import parsers, undocumented, walk


def test_every_option_has_help_with_its_default() -> None:
    problems = undocumented()
    assert problems == [], "\n".join(problems)


def test_the_checker_catches_a_missing_help_or_default() -> None:
    import argparse

    p = argparse.ArgumentParser(prog="x")
    p.add_argument("--rate", type=float, default=5.0, help="the rate")
    sub = p.add_subparsers(dest="command")
    sub.add_parser("go").add_argument("--fast", action="store_true")
    assert undocumented({"x": p}) == [
        "x --rate: default 5.0 not in its help",
        "x go --fast: no help",
    ]


def _subcommands() -> list[list[str]]:
    out = []
    for name, parser in parsers().items():
        argv = name.split()
        out.append(argv)
        for where, _ in walk(name, parser):
            words = where.split()
            if words != argv and words not in out:
                out.append(words)
    return out


@pytest.mark.parametrize("argv", _subcommands(), ids=" ".join)
def test_help_runs(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    name = " ".join(argv[:2]) if argv[:2] == ["gcs-sitl", "bench"] else argv[0]
    parser = parsers()[name]
    rest = argv[len(name.split()) :]
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args([*rest, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ")
