"""``run --target-system``: one system id, ``all``, or a set of them (``1,3``, ``1-4,7``)
that one service of several owns (compose.fleet.yaml)."""

from __future__ import annotations

import argparse
import contextlib
import io

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.cli import _is_fleet, _target_system, build_parser
from gcs_guidance.shell.cli import main as gcs_main
from gcs_guidance.shell.fleet import FleetService, format_sysid_set, parse_sysid_set
from gcs_guidance.shell.service import ServiceConfig
from virtual_obstacles.scenario import load_scenario

RUN = ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty"]


def _parse(value: str) -> argparse.Namespace:
    return build_parser().parse_args([*RUN, "--target-system", value])


def _refused(value: str) -> str:
    """argparse's message for ``--target-system value`` (which must be refused)."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exc:
        _parse(value)
    assert exc.value.code == 2
    return err.getvalue()


@pytest.mark.parametrize(
    ("text", "sysids"),
    [
        ("1,3", {1, 3}),
        ("1-4,7", {1, 2, 3, 4, 7}),
        ("1-2", {1, 2}),
        ("3,1", {1, 3}),
        (" 1 - 2 , 5 ", {1, 2, 5}),
        ("1-3,2-4", {1, 2, 3, 4}),  # overlaps fold
        ("1,1,2", {1, 2}),  # duplicates fold
        ("254,255", {254, 255}),
        ("1-255", set(range(1, 256))),
    ],
)
def test_a_set_of_sysids(text: str, sysids: set[int]) -> None:
    assert parse_sysid_set(text) == sysids
    value = _parse(text).target_system
    assert value == frozenset(sysids) and _is_fleet(value)


@pytest.mark.parametrize(("text", "sysid"), [("7", 7), ("255", 255), ("3-3", 3), ("3,3", 3)])
def test_one_sysid_however_written_is_the_one_vehicle_service(text: str, sysid: int) -> None:
    value = _parse(text).target_system
    assert value == sysid and isinstance(value, int) and not _is_fleet(value)


def test_all_is_every_autopilot() -> None:
    assert _parse("all").target_system == "all" and _is_fleet("all")
    assert _parse("ALL").target_system == "all"
    assert not _is_fleet(None)


@pytest.mark.parametrize(
    ("text", "part", "why"),
    [
        ("1,,3", "'1,,3'", "empty part"),
        ("1,", "'1,'", "empty part"),
        (",", "','", "empty part"),
        ("1,0", "'0' of '1,0'", "1-255, got 0"),
        ("0-3", "'0-3'", "1-255, got 0"),
        ("1,256", "'256' of '1,256'", "1-255, got 256"),
        ("250-256", "'250-256'", "1-255, got 256"),
        ("4-1", "'4-1'", "ends below its start (write 1-4)"),
        ("1,4-1", "'4-1' of '1,4-1'", "ends below its start"),
        ("1-", "'1-'", "a range needs both ends"),
        ("1,-3", "'-3' of '1,-3'", "a range needs both ends"),
        ("1,x", "'x' of '1,x'", "'x' is not a system id"),
        ("1-2-3", "'1-2-3'", "'2-3' is not a system id"),
        ("1;2", "'1;2'", "is not a system id"),
        ("1,2.5", "'2.5' of '1,2.5'", "is not a system id"),
        ("1,\u0663", "'\u0663' of '1,\u0663'", "is not a system id"),  # an Arabic-Indic digit
        ("every", "'every'", "is not a system id"),
    ],
)
def test_a_bad_set_is_refused_naming_the_option_and_the_part(
    text: str, part: str, why: str
) -> None:
    message = _refused(text)
    assert "argument --target-system: " + part in message, message
    assert why in message and "1-4,7" in message, message
    with pytest.raises(ConfigError) as err:
        parse_sysid_set(text)
    assert str(err.value).startswith("--target-system " + part), err.value


@pytest.mark.parametrize(("text", "why"), [("0", ">= 1, got 0"), ("256", "1-255"), ("-1", ">= 1")])
def test_one_bad_sysid_is_refused_as_before(text: str, why: str) -> None:
    message = _refused(text)
    assert "argument --target-system: " in message and why in message, message


def test_the_option_name_is_the_callers() -> None:
    with pytest.raises(ConfigError, match=r"^target_system '1,,2': empty part"):
        parse_sysid_set("1,,2", option="target_system")
    with pytest.raises(ConfigError, match=r"^'1,,2': empty part"):
        parse_sysid_set("1,,2", option=None)


def test_format_writes_runs_as_ranges() -> None:
    assert format_sysid_set({1, 2, 3, 4, 7}) == "1-4,7"
    assert format_sysid_set({1, 3}) == "1,3"
    assert format_sysid_set({2, 1}) == "1-2"
    assert format_sysid_set({5, 6, 7, 9, 10, 255}) == "5-7,9-10,255"


SYSIDS = st.integers(min_value=1, max_value=255)


@given(st.sets(SYSIDS, min_size=1))
def test_format_then_parse_is_the_same_set(sysids: set[int]) -> None:
    text = format_sysid_set(sysids)
    assert parse_sysid_set(text) == sysids
    assert format_sysid_set(parse_sysid_set(text)) == text


@st.composite
def _spellings(draw: st.DrawFn) -> tuple[str, set[int]]:
    """Any spelling of a set: ids and ranges in any order, overlapping, spaced."""
    parts: list[str] = []
    sysids: set[int] = set()
    for _ in range(draw(st.integers(min_value=1, max_value=6))):
        low = draw(SYSIDS)
        if draw(st.booleans()):
            high = draw(st.integers(min_value=low, max_value=255))
            pad = draw(st.sampled_from(["", " "]))
            parts.append(f"{low}{pad}-{pad}{high}")
            sysids.update(range(low, high + 1))
        else:
            parts.append(str(low))
            sysids.add(low)
    gap = draw(st.sampled_from([",", ", ", " ,"]))
    return gap.join(parts), sysids


@given(_spellings())
def test_any_spelling_of_a_set_parses_to_its_ids(spelt: tuple[str, set[int]]) -> None:
    text, sysids = spelt
    assert parse_sysid_set(text) == sysids
    # On the command line: a set of two or more is a fleet's, of one the one-vehicle service.
    value = _target_system(text)
    if len(sysids) == 1:
        assert value == next(iter(sysids))
    else:
        assert value == frozenset(sysids)


@given(st.lists(SYSIDS, max_size=4), st.integers().filter(lambda n: not 1 <= n <= 255))
def test_an_id_outside_1_to_255_anywhere_is_refused(good: list[int], bad: int) -> None:
    text = ",".join([*map(str, good), str(bad)])
    with pytest.raises(ConfigError, match=r"--target-system .*(1-255|is not a system id|both)"):
        parse_sysid_set(text)


@given(SYSIDS, SYSIDS)
def test_a_range_is_refused_only_when_reversed(low: int, high: int) -> None:
    text = f"{low}-{high}"
    if high < low:
        with pytest.raises(ConfigError, match="ends below its start"):
            parse_sysid_set(text)
    else:
        assert parse_sysid_set(text) == set(range(low, high + 1))


# -- what a set refuses, as 'all' does -----------------------------------------------------------
def test_a_fleet_with_a_set_refuses_what_serves_one_vehicle() -> None:
    config = ServiceConfig(connect="udpin:127.0.0.1:0", scenario=load_scenario("empty"))
    with pytest.raises(ConfigError, match=r"--gcs-out serves one vehicle.*--target-system 1,3"):
        FleetService(
            ServiceConfig(connect=config.connect, scenario=config.scenario, gcs_out="x"),
            target_systems={1, 3},
        )
    with pytest.raises(ConfigError, match=r"--target-system: a set of system ids 1-255"):
        FleetService(config, target_systems={0, 1})
    with pytest.raises(ConfigError, match=r"--target-system: a set of system ids 1-255"):
        FleetService(config, target_systems=set())
    assert FleetService(config, target_systems=[3, 1, 2]).target_text == "1-3"
    assert FleetService(config).target_text == "all"


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--mqtt", "mqtt://127.0.0.1:1", "--vehicle-id", "a"], "--vehicle-id"),
        (["--mqtt", "mqtt://127.0.0.1:1", "--mqtt-prefix", "x/"], "--mqtt-prefix"),
        (["--http", "127.0.0.1:0"], "--http"),
        (["--gcs-out", "udp:127.0.0.1:9"], "--gcs-out"),
    ],
)
def test_run_with_a_set_refuses_what_names_one_vehicle(
    extra: list[str], named: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert gcs_main([*RUN, "--target-system", "1,3", *extra]) == 2
    err = capsys.readouterr().err
    assert named in err and "--target-system 1,3" in err, err


def test_run_help_shows_the_set_form() -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--help"])
    text = " ".join(out.getvalue().split())
    assert "--target-system N|all|SET" in text and "1-4,7" in text
