"""The documents a user meets: links that resolve in every clone, a quick start that
installs what it runs, and the one payload schema (MQTT and the live page) that says what the
service really sends."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from gcs_guidance.shell.sim import SimOptions, run_sim
from virtual_obstacles.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
SCHEMA_DOC = REPO / "docs" / "live-view.md"
# Only CI and test scripts may use what the machines provide beside the checkout.
MAY_POINT_OUTSIDE = (".ci/", "scripts/", "tests/")


def _tracked() -> list[str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
            cwd=REPO, capture_output=True, text=True, check=True, timeout=60,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as err:
        pytest.skip(f"needs a git checkout: {err}")
    return [line for line in out.splitlines() if line]


def _documents() -> list[Path]:
    return [REPO / f for f in _tracked() if f.endswith(".md") and (REPO / f).is_file()]


def test_relative_links_resolve() -> None:
    broken = []
    for doc in _documents():
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue  # https:, mailto:
            if not (doc.parent / target).exists():
                broken.append(f"{doc.relative_to(REPO)}: {target}")
    assert broken == []


def test_nothing_outside_ci_and_tests_points_beside_the_checkout() -> None:
    offenders = []
    for name in _tracked():
        path = REPO / name
        if name.startswith(MAY_POINT_OUTSIDE) or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        # "../shared", or the path of a script there named without it.
        if re.search(r"\bshared/|provide-engine", text):
            offenders.append(name)
    assert offenders == []


def test_quick_start_installs_the_plot_extra_it_uses() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    section = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    block = section.split("```sh", 1)[1].split("```", 1)[0]
    assert "pip install '.[plot]'" in block
    assert "gcs-guidance sim --plot" in block


# -- the payload schema (docs/live-view.md) against the service's payloads -----------------------

#: Where the schema's tables are: the payloads the service sends, and the events' fields.
SENT = "### What the service sends, on MQTT and to the page alike"
EVENT_TYPES = "The `events` types and their own fields:"
#: Where the ``state`` row turns from the keys always sent to those sent with telemetry.
WITH_TELEMETRY = "once there is telemetry:"
#: Every ``events`` payload has these beside its type's own fields.
EVENT_COMMON_KEYS = {"type", "time_boot_s", "wall_s"}


def _schema_text(after: str) -> str:
    """docs/live-view.md's schema section from the line ``after`` (a ``###`` heading or a
    paragraph) on."""
    text = SCHEMA_DOC.read_text(encoding="utf-8")
    section = text.split("\n## Schema: the payloads of MQTT and the page\n", 1)[1]
    return section.split("\n## ", 1)[0].split(f"\n{after}\n", 1)[1]


def _first_table(text: str) -> dict[str, list[str]]:
    """The first Markdown table in ``text``: each row's first-cell backquoted names (a row
    may name several) -> the row's cells."""
    rows: dict[str, list[str]] = {}
    table_lines = 0
    for line in text.splitlines():
        if not line.startswith("|"):
            if table_lines:
                break
            continue
        table_lines += 1
        if table_lines <= 2:
            continue  # the header and its rule
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        for name in re.findall(r"`([^`]+)`", cells[0]):
            rows[name] = cells
    return rows


def _keys(cell: str) -> set[str]:
    """The payload keys a cell lists: its backquoted names outside parentheses (those hold
    the values and meanings, and may nest)."""
    while True:
        stripped = re.sub(r"\([^()]*\)", "", cell)
        if stripped == cell:
            break
        cell = stripped
    return set(re.findall(r"`([^`]+)`", cell))


def documented_state_keys() -> tuple[set[str], set[str]]:
    """``state``'s keys as documented: (always sent, added once there is telemetry)."""
    cell = _first_table(_schema_text(SENT))["state"][-1]
    always, with_telemetry = cell.split(WITH_TELEMETRY, 1)
    return _keys(always), _keys(with_telemetry)


def documented_plan_keys() -> set[str]:
    return _keys(_first_table(_schema_text(SENT))["plan"][-1])


def documented_event_fields() -> dict[str, set[str]]:
    """Each ``events`` type's own fields (beside ``EVENT_COMMON_KEYS``) as documented."""
    rows = _first_table(_schema_text(EVENT_TYPES))
    return {kind: _keys(cells[-1]) for kind, cells in rows.items()}


@dataclass
class Published:
    """What the real service put on its bus port (MQTT and the page read exactly this)
    during a short lockstep flight, and its ``state`` before and after telemetry."""

    state_before_telemetry: dict[str, Any]
    state_with_telemetry: dict[str, Any]
    plans: list[dict[str, Any]]
    events: list[dict[str, Any]]


@pytest.fixture(scope="module")
def published() -> Published:
    service = GuidanceService(
        ServiceConfig(connect="udpin:127.0.0.1:0", scenario=load_scenario("empty"))
    )
    plans: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []

    def listen(kind: str, payload: dict[str, Any]) -> None:
        # Through JSON, as the MQTT bridge and the page send it.
        doc = json.loads(json.dumps(payload))
        {"plan": plans, "events": events}.get(kind, []).append(doc)

    def on_started(_sitl: object, flying: GuidanceService) -> None:
        flying.listeners.append(listen)

    # 3 s of single-on-path: the mission is downloaded and the engine replans every frame.
    res = asyncio.run(
        run_sim(SimOptions(scenario="single-on-path", time_limit_s=3.0, on_started=on_started))
    )
    flown = res.service
    # The commands' answers, from the same service (its telemetry is still the last sample),
    # through the methods the MQTT bridge and the page call.
    box = {"id": "D1", "kind": "box", "center_ne": [400, 0], "size_m": [10, 10], "height_m": 50}
    assert flown.apply_injection_payload(json.dumps({"op": "add", **box}))
    assert flown.apply_injection_payload(json.dumps({"op": "remove", "id": "D1"}))
    assert not flown.apply_injection_payload(json.dumps({"op": "remove", "id": "no-such-id"}))
    assert flown.apply_control_payload(json.dumps({"avoidance": "off"}))
    assert not flown.apply_control_payload(json.dumps({"avoidance": "sideways"}))
    return Published(
        state_before_telemetry=json.loads(json.dumps(service.state_snapshot())),
        state_with_telemetry=json.loads(json.dumps(flown.state_snapshot())),
        plans=plans,
        events=events,
    )


def test_the_state_keys_are_the_documented_ones(published: Published) -> None:
    always, with_telemetry = documented_state_keys()
    assert always and with_telemetry and not always & with_telemetry
    assert set(published.state_before_telemetry) == always
    assert set(published.state_with_telemetry) == always | with_telemetry


def test_the_plan_keys_are_the_documented_ones(published: Published) -> None:
    assert published.plans, "the flight published no plan"
    for plan in published.plans:
        assert set(plan) == documented_plan_keys()


def test_every_event_has_its_documented_fields(published: Published) -> None:
    documented = documented_event_fields()
    seen = {e["type"] for e in published.events}
    assert {
        "link",
        "injection_applied",
        "injection_rejected",
        "avoidance",
        "control_applied",
        "control_rejected",
    } <= seen
    for event in published.events:
        assert event["type"] in documented, event
        assert set(event) == EVENT_COMMON_KEYS | documented[event["type"]], event


def test_the_key_reader_sees_a_key_added_or_dropped() -> None:
    """What the comparison rests on: a key inside parentheses is a value, not a key."""
    cell = "`a` (`x`, `y` (nested `z`)), `b`; then `c` (m)"
    assert _keys(cell) == {"a", "b", "c"}
    assert _keys(cell.replace(", `b`", "")) == {"a", "c"}
