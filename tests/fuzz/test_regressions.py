"""Inputs the fuzz targets found that crashed or were believed: each one now rejected."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.config import load_config
from sitl.core.autopilot import Autopilot
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.vehicle import VehicleProtocol
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.injection import apply_injection, parse_injection
from virtual_obstacles.solids import Box


def test_config_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "config.toml"
    path.write_bytes(b"[service]\nsysid = 2\n# \xfd\xe5\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path, EngineConfig())


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"center_ne": [126.0, 1e308]}, "center_ne[1]"),
        ({"center_ne": [-2e5, 0.0]}, "center_ne[0]"),
        ({"center_ne": [0.0, 0.0], "yaw_deg": 1e300}, "yaw_deg"),
    ],
)
def test_move_outside_the_physical_bounds_is_rejected(fields: dict[str, object], key: str) -> None:
    with pytest.raises(InjectionError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_injection(json.dumps({"op": "move", "id": "B", **fields}))


def test_move_inside_the_bounds_still_applies() -> None:
    box = Box("B", (0.0, 0.0), (20.0, 20.0), 0.0, 100.0)
    move = parse_injection(json.dumps({"op": "move", "id": "B", "center_ne": [1e5, -1e5]}))
    (moved,) = apply_injection((box,), move)
    assert moved.center_ne == (1e5, -1e5)


class _Vehicle:
    def __init__(self) -> None:
        self.ap = Autopilot(load_setup("flight-test"))
        self.proto = VehicleProtocol(self.ap)
        self.proto.add_link(0, 0.0)
        self.codec = LinkCodec(1, 1)
        self.gcs = mav.MAVLink(None, 255, 190)

    def command_int(self, command: int, p1: float, p2: float) -> int:
        msg = mav.MAVLink_command_int_message(1, 1, 0, command, 0, 0, p1, p2, 0, 0, 0, 0, 0)
        (parsed,) = self.codec.parse(msg.pack(self.gcs))
        out = self.proto.handle(0, parsed, self.ap.time_s)
        acks = [m for _, m in out if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1
        return int(acks[0].result)


@pytest.mark.parametrize(
    ("command", "p1", "p2"),
    [
        (mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, math.inf),  # int(inf) raised OverflowError
        (mav.MAV_CMD_DO_SET_MODE, 1.0, math.nan),  # int(nan) raised ValueError
        (mav.MAV_CMD_DO_SET_MISSION_CURRENT, math.inf, 0.0),
        (mav.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1e6),
    ],
)
def test_sitl_denies_non_whole_integer_parameters(command: int, p1: float, p2: float) -> None:
    v = _Vehicle()
    mode = v.ap.mode
    assert v.command_int(command, p1, p2) == mav.MAV_RESULT_DENIED
    assert v.ap.mode == mode


def test_sitl_refuses_an_infinite_airspeed_and_flies_on() -> None:
    v = _Vehicle()
    assert v.command_int(mav.MAV_CMD_DO_CHANGE_SPEED, 0.0, math.inf) == mav.MAV_RESULT_FAILED
    for _ in range(200):
        v.ap.step()
    m = v.ap.model
    assert all(math.isfinite(x) for x in (m.north_m, m.east_m, m.up_m, m.airspeed_mps))
    for _, msg in v.proto.poll(v.ap.time_s):
        LinkCodec(1, 1).pack(msg)  # every telemetry message still packs
    assert v.command_int(mav.MAV_CMD_DO_CHANGE_SPEED, 0.0, 20.0) == mav.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("field_name", ["x", "y"])
def test_sitl_refuses_a_mission_item_at_infinity(field_name: str) -> None:
    v = _Vehicle()
    count = mav.MAVLink_mission_count_message(1, 1, 2, 0)
    (parsed,) = v.codec.parse(count.pack(v.gcs))
    v.proto.handle(0, parsed, 0.0)
    fields = {"x": 40.1, "y": -111.6, field_name: math.inf}
    item = mav.MAVLink_mission_item_message(
        1, 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
        0, 0, 0, 0, fields["x"], fields["y"], 25.0, 0,
    )  # fmt: skip
    (parsed,) = v.codec.parse(item.pack(v.gcs))  # round(inf) raised OverflowError
    ((_, ack),) = v.proto.handle(0, parsed, 0.0)
    expected = {"x": mav.MAV_MISSION_INVALID_PARAM5_X, "y": mav.MAV_MISSION_INVALID_PARAM6_Y}
    assert ack.get_type() == "MISSION_ACK" and ack.type == expected[field_name]


def test_scenario_with_a_del_character_writes_back() -> None:
    from virtual_obstacles.scenario import load_scenario, parse_scenario, scenario_to_toml

    base = load_scenario("flight-test")
    text = scenario_to_toml(base).replace('name = "flight-test"', 'name = "a\\u007fb"')
    scenario = parse_scenario(text, "del.toml")
    assert scenario.name == "a\x7fb"
    assert parse_scenario(scenario_to_toml(scenario), "again.toml").name == "a\x7fb"


CRASHES = Path(__file__).parent / "data"


@pytest.mark.parametrize(
    "path", sorted((CRASHES / "sitl_mavlink").glob("crash-*")), ids=lambda p: p.name
)
def test_sitl_targets_near_float32s_limit_still_pack(path: Path) -> None:
    # Found by `scripts/fuzz.py --targets sitl_mavlink` (5 of 824,665 inputs): a target
    # that far away left NAV_CONTROLLER_OUTPUT an error beyond float32, and packing it
    # raised OverflowError in the SITL's telemetry.
    from tests.fuzz.targets import TARGETS

    TARGETS["sitl_mavlink"](path.read_bytes())


def test_nav_controller_output_clamps_to_float32() -> None:
    from sitl.protocol.telemetry import FLOAT32_MAX, _f32

    assert _f32(1e39) == FLOAT32_MAX and _f32(-1e39) == -FLOAT32_MAX
    assert _f32(12.5) == 12.5
    mav.MAVLink_nav_controller_output_message(0, 0, 0, 0, 0, _f32(3.5e38), 0, 0).pack(
        mav.MAVLink(None, 1, 1)
    )
