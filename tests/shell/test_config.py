"""Service configuration files: one clear line naming the file, the key and the reason."""

import math
from pathlib import Path

import pytest

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.cli import main
from gcs_guidance.shell.config import load_config


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "svc.toml"
    path.write_text(text)
    return path


def test_values_reach_the_engine(tmp_path: Path) -> None:
    cfg = load_config(
        write(
            tmp_path,
            """
[service]
sysid = 200
link_timeout_s = 1.5
[planner]
w = 0.01
risk_cap_m = "inf"
[perception]
min_pixels = 3
[guidance]
roll_limit_deg = 25
clear_frames_to_rejoin = 4
rejoin_max_bearing_deg = 60
bounce_window_s = 12
rejoin_bounce_bearing_deg = 20
plan_frame = "heading"
camera_pan_max_deg = 45
camera_pan_deadband_deg = 4
reflex_follow_plan = 0
reflex_min_s = 1.5
""",
        ),
        EngineConfig(),
    )
    assert cfg.sysid == 200 and cfg.link_timeout_s == 1.5
    assert cfg.engine.planner.w == 0.01 and math.isinf(cfg.engine.planner.risk_cap_m)
    assert math.isclose(cfg.engine.follower.roll_limit_rad, math.radians(25))
    assert cfg.engine.clear_frames_to_rejoin == 4
    assert math.isclose(cfg.engine.rejoin_max_bearing_rad, math.radians(60))
    assert cfg.engine.bounce_window_s == 12.0
    assert math.isclose(cfg.engine.rejoin_bounce_bearing_rad, math.radians(20))
    assert cfg.engine.plan_frame == "heading"
    assert math.isclose(cfg.engine.camera_pan_max_rad, math.radians(45))
    assert math.isclose(cfg.engine.camera_pan_deadband_rad, math.radians(4))
    assert not cfg.engine.reflex_follow_plan and EngineConfig().reflex_follow_plan
    assert cfg.engine.reflex_min_s == 1.5
    assert cfg.engine.perception.min_pixels == 3 and EngineConfig().perception.min_pixels == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[service]\nroll_rate_hz = 0\n", "service.roll_rate_hz: must be > 0"),
        ("[service]\nsysid = 300\n", "service.sysid: must be >= 1 and <= 255"),
        ('[service]\nlink_timeout_s = "inf"\n', "service.link_timeout_s: expected a number"),
        ("[guidance]\nacceptance_radius_m = inf\n", "guidance.acceptance_radius_m: must be finite"),
        ("[planner]\nw = true\n", "planner.w: expected a number"),
        ("[guidance]\nreflex_follow_plan = 2\n", "guidance.reflex_follow_plan: must be"),
        ("[perception]\nmin_pixels = 0\n", "perception.min_pixels: must be >= 1"),
        (
            "[guidance]\nrejoin_max_bearing_deg = 190\n",
            "guidance.rejoin_max_bearing_deg: must be > 0 and <= 180",
        ),
        ("[planner]\nspeed = 3\n", "planner.speed: unknown key"),
        (
            "[guidance]\ncamera_pan_max_deg = 120\n",
            "guidance.camera_pan_max_deg: must be >= 0 and <= 90",
        ),
        (
            '[guidance]\nplan_frame = "nose"\n',
            "guidance.plan_frame: must be 'course' or 'heading', got 'nose'",
        ),
        ("[guidance]\nplan_frame = 1\n", "guidance.plan_frame: must be 'course' or 'heading'"),
        ("[engine]\nx = 1\n", "engine: unknown section"),
        ("[service\n", "not valid TOML"),
    ],
)
def test_bad_files_are_rejected_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=r"svc\.toml") as err:
        load_config(path, EngineConfig())
    assert message in str(err.value)


def test_cli_exits_2_on_a_bad_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, "[service]\nsysid = 0\n")
    code = main(
        ["run", "--connect", "udpin:127.0.0.1:0", "--scenario", "empty", "--config", str(path)]
    )
    assert code == 2
    assert "service.sysid" in capsys.readouterr().err
