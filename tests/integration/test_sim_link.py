"""``sim --link``: the closed loop through the radio link model, lockstep and real time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.core.engine import CommandMode, EngineConfig
from gcs_guidance.protocol.link_model import IDEAL, LOSSY, SIK
from gcs_guidance.shell.cli import main
from gcs_guidance.shell.sim import WALL_CLOCK_KEYS, SimOptions, run_sim


def _flight(report: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k not in WALL_CLOCK_KEYS}


async def test_sik_lockstep_reaches_goal_within_the_downlink_budget() -> None:
    res = await run_sim(SimOptions(scenario="flight-test", link=SIK))
    r = res.report
    assert r["reached_goal"], r["transitions"]
    assert r["collisions"] == 0 and r["min_clearance_m"] >= 5.0
    down = r["link"]["downlink"]
    assert SIK.bandwidth_Bps is not None
    # The whole downlink, every 1 s window from the start, under 60 % of the bandwidth.
    assert down["max_1s_Bps"] < 0.6 * SIK.bandwidth_Bps
    assert down["peak_fraction_of_bandwidth"] < 0.6
    assert down["lost"] > 0 and down["packets_delivered"] > 1000
    assert res.service.stats.stream_rates_hz["GLOBAL_POSITION_INT"] == 25.0
    assert res.service.stats.stream_rates_hz["LOCAL_POSITION_NED"] == 1.0
    # Same seed, same flight: the link's randomness is seeded too.
    again = await run_sim(SimOptions(scenario="flight-test", link=SIK))
    assert _flight(again.report) == _flight(r)


async def test_ideal_link_flies_the_plain_wire_flight() -> None:
    plain = await run_sim(SimOptions(scenario="flight-test"))
    ideal = await run_sim(SimOptions(scenario="flight-test", link=IDEAL))
    report = _flight(ideal.report)
    assert report.pop("link")["downlink"]["lost"] == 0
    assert report == _flight(plain.report)


@pytest.mark.parametrize("command", ["roll", "waypoint"])
async def test_lossy_link_never_collides(command: CommandMode) -> None:
    res = await run_sim(
        SimOptions(scenario="flight-test", link=LOSSY, engine=EngineConfig(command=command))
    )
    r = res.report
    assert r["collisions"] == 0, r["collided_with"]
    lost = r["link"]["downlink"]["lost"] / r["link"]["downlink"]["packets_in"]
    assert 0.15 < lost < 0.25


async def test_sik_in_real_time_carries_the_fitted_streams() -> None:
    # A short stretch only: the wall clock paces this one, so nothing about the avoidance
    # itself is asserted (a loaded machine may lag), just that the relay carries the link.
    res = await run_sim(
        SimOptions(
            scenario="flight-test", link=SIK, pacing="realtime", speedup=5.0, time_limit_s=15.0
        )
    )
    down = res.report["link"]["downlink"]
    assert down["packets_delivered"] > 100
    assert res.report["link"]["uplink"]["packets_delivered"] > 5
    assert res.service.stats.stream_rates_hz.get("GLOBAL_POSITION_INT") == 25.0


def test_link_profile_file_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "slow.toml"
    bad.write_text("[link]\nbandwidth_Bps = 10\n", encoding="utf-8")
    assert main(["sim", "-q", "--link", str(bad), "--report", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: link.bandwidth_Bps: must be >= 100" in err
    assert main(["sim", "-q", "--link", "bogus", "--report", str(tmp_path / "r.json")]) == 2
    assert "neither a profile" in capsys.readouterr().err


async def test_sik_hand_back_is_not_undone_by_a_reposition_retry(tmp_path: Path) -> None:
    # dogleg seed 1, waypoint mode over sik: a DO_REPOSITION whose ACK was lost used to be
    # retried after the AUTO request, and ArduPlane switches to GUIDED on a DO_REPOSITION,
    # so the vehicle stayed in GUIDED to the time limit.
    from virtual_obstacles.families import generate
    from virtual_obstacles.scenario import scenario_to_toml

    field = tmp_path / "dogleg-s1.toml"
    field.write_text(scenario_to_toml(generate("dogleg", 1)), encoding="utf-8")
    res = await run_sim(
        SimOptions(scenario=str(field), link=SIK, engine=EngineConfig(command="waypoint"))
    )
    r = res.report
    assert r["reached_goal"] and r["collisions"] == 0
    assert r["mode_changes"][-1][1] == "AUTO"
