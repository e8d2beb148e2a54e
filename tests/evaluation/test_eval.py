"""``gcs-guidance eval``: the CI subset (one seed per family, one command mode) end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs_guidance.errors import ConfigError
from gcs_guidance.evaluation.runner import (
    RunSpec,
    evaluate,
    fly_and_judge,
    format_table,
    parse_seeds,
    plan_runs,
)
from gcs_guidance.shell.cli import main
from virtual_obstacles.families import FAMILIES


def test_parse_seeds() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5,1-2,5") == [1, 2, 5]
    for bad in ("", "x", "3-1", "-2"):
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_plan_runs_orders_and_rejects_unknown(tmp_path: Path) -> None:
    runs = plan_runs(["forest", "shipped"], [0, 1], ["roll", "waypoint"], tmp_path)
    names = [r.name for r in runs]
    assert names[:4] == ["forest-s0-roll", "forest-s0-waypoint", "forest-s1-roll",
                         "forest-s1-waypoint"]  # fmt: skip
    assert "paper-sim-waypoint" in names and len(set(names)) == len(names)
    with pytest.raises(ConfigError, match="unknown nope"):
        plan_runs(["nope"], [0], ["roll"], tmp_path)


def test_one_run_is_judged_from_its_tlog(tmp_path: Path) -> None:
    rec = fly_and_judge(RunSpec("shipped", 0, "roll", str(tmp_path), scenario="flight-test"))
    v = rec["verdict"]
    assert v["reached_goal"] and not v["collisions"]
    assert Path(rec["tlog"]).stat().st_size > 0 and Path(rec["report"]).is_file()
    report = json.loads(Path(rec["report"]).read_text())
    # flight-test's line runs into its obstacles (a group); the judge counts the GUIDED
    # episodes the vehicle itself reported, as the service saw them in its heartbeats.
    guided = [m for _, m in report["mode_changes"]].count("GUIDED")
    assert v["groups"] >= 1 and v["guided_episodes"] == guided >= 1
    assert 1.0 <= v["length_ratio"] < 1.3
    # The judge's own clearance agrees with the SITL's true track to a sample's spacing.
    assert abs(v["min_clearance_m"] - report["min_clearance_m"]) < 1.0


def test_ci_subset_every_family_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    families = list(FAMILIES)
    code = evaluate(families, [0], ["roll"], tmp_path, jobs=2, progress=False)
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert len(doc["runs"]) == len(families)
    assert all("verdict" in r for r in doc["runs"]), [r.get("error") for r in doc["runs"]]
    assert set(doc["table"]) == {f"{f}/roll" for f in families} | {"ALL/roll"}
    assert code == (0 if doc["all_ok"] else 1)
    assert (tmp_path / "worst.png").read_bytes()[:4] == b"\x89PNG"
    for rec in doc["runs"]:
        assert Path(rec["field"]).is_file() and Path(rec["tlog"]).is_file()
    out = capsys.readouterr().out
    assert format_table(doc["table"]).splitlines()[0] in out


def test_eval_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["eval", "--families", "shipped", "--command", "waypoint", "--jobs", "1",
                 "--no-progress", "--json", "--out", str(tmp_path)])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert doc["table"]["ALL/waypoint"]["runs"] == 5
    assert code == (0 if doc["all_ok"] else 1)
    assert main(["eval", "--families", "nope", "--out", str(tmp_path)]) == 2
