"""MAVSDK (the native ``mavsdk`` 4.x binding and its own MAVLink stack) accepts the SITL."""

from __future__ import annotations

import gc
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.mission_raw import MissionItem
from mavsdk.plugins.telemetry import FlightMode

from sitl import Mode, SitlConfig, SitlEndpoint

from .conftest import free_udp_port

pytestmark = pytest.mark.timeout(90)

FIELDS = (
    "seq", "frame", "command", "current", "autocontinue", "param1", "param2", "param3",
    "param4", "x", "y", "z", "mission_type",
)  # fmt: skip


@dataclass
class Session:
    sitl: SitlEndpoint
    system: Any
    plugins: list[Any] = field(default_factory=list)

    def plugin(self, cls: Any) -> Any:
        """A MAVSDK plugin on the system, destroyed with the session."""
        made = cls(self.system)
        self.plugins.append(made)
        return made


@pytest.fixture
async def session() -> AsyncIterator[Session]:
    port = free_udp_port()
    config = SitlConfig(scenario="flight-test", outs=(f"udp:127.0.0.1:{port}",), speedup=1.0)
    async with SitlEndpoint(config) as sitl:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
            system = await mavsdk.first_autopilot(timeout_s=15.0)
            assert system is not None, "MAVSDK found no autopilot"
            sess = Session(sitl, system)
            try:
                yield sess
            finally:
                # Plugins go before MAVSDK itself, here on this thread: left to the garbage
                # collector, one can be destroyed in an executor thread while MAVSDK is torn
                # down, and the native library aborts the whole test process (seen on a
                # loaded 2-core machine).
                for made in sess.plugins:
                    made.destroy()
                sess.plugins.clear()
                gc.collect()


async def first(gen: Any) -> Any:
    async for value in gen:
        return value
    raise AssertionError("subscription ended")


async def test_discovered_as_an_ardupilot_fixed_wing(session: Session) -> None:
    system = session.system
    assert await system.has_autopilot()
    assert await system.get_system_id() == 1
    assert await system.autopilot_type() == Autopilot.ARDUPILOT
    assert await system.vehicle_type() == Vehicle.FIXED_WING
    assert 1 in await system.component_ids()


async def test_telemetry_matches_the_model(session: Session) -> None:
    tel = session.plugin(TelemetryAsync)
    pos = await first(tel.subscribe_position())
    state = session.sitl.vehicle_state
    # 10 Hz position at 13 m/s: the model has moved on by at most a couple of metres.
    dn = (pos.latitude_deg - state.lat_deg) * 111_320.0
    de = (pos.longitude_deg - state.lon_deg) * 111_320.0 * math.cos(math.radians(state.lat_deg))
    assert math.hypot(dn, de) < 5.0
    assert pos.relative_altitude_m == pytest.approx(25.0, abs=0.05)
    assert pos.absolute_altitude_m == pytest.approx(state.alt_amsl_m, abs=0.05)
    att = await first(tel.subscribe_attitude_euler())
    assert att.yaw_deg == pytest.approx(90.0, abs=0.5)  # flying east
    assert att.roll_deg == pytest.approx(0.0, abs=0.5)
    assert await first(tel.subscribe_armed())
    assert await first(tel.subscribe_flight_mode()) == FlightMode.MISSION
    home = await first(tel.subscribe_home())
    assert home.relative_altitude_m == pytest.approx(0.0, abs=0.01)


async def test_mission_raw_upload_downloads_back_identical(session: Session) -> None:
    sitl = session.sitl
    origin = sitl.autopilot.origin
    home = sitl.autopilot.mission[0]
    items = [
        MissionItem(
            0, home.frame, home.command, 0, 1, 0.0, 0.0, 0.0, 0.0, home.x, home.y, home.z, 0
        )
    ]
    for seq, (n, e) in enumerate([(-100.0, -100.0), (0.0, 0.0), (100.0, 300.0)], start=1):
        lat, lon, _ = origin.ned_to_geodetic(n, e, 0.0)
        items.append(
            MissionItem(seq, 3, 16, 1 if seq == 1 else 0, 1, 0.0, 0.0, 0.0, 0.0,
                        round(lat * 1e7), round(lon * 1e7), 30.0 + seq, 0)
        )  # fmt: skip
    mission = session.plugin(MissionRawAsync)
    await mission.upload_mission(items)
    assert len(sitl.autopilot.mission) == 4
    back = await mission.download_mission()
    assert len(back) == len(items)
    for sent, got in zip(items, back, strict=True):
        assert {f: getattr(got, f) for f in FIELDS} == {f: getattr(sent, f) for f in FIELDS}
    await mission.set_current_mission_item(2)
    assert sitl.autopilot.mission_current == 2
    await mission.start_mission()
    assert sitl.vehicle_state.mode == Mode.AUTO
    await mission.clear_mission()
    assert len(sitl.autopilot.mission) == 1


async def test_mode_changes_and_arming_are_acknowledged(session: Session) -> None:
    sitl = session.sitl
    action = session.plugin(ActionAsync)
    tel = session.plugin(TelemetryAsync)
    await action.arm()  # already armed in flight: accepted
    await action.hold()
    assert sitl.vehicle_state.mode == Mode.LOITER
    await action.return_to_launch()
    sitl = sitl  # mypy: drop the narrowing of sitl.vehicle_state.mode (mypy#17537)
    assert sitl.vehicle_state.mode == Mode.RTL
    async for mode in tel.subscribe_flight_mode():
        if mode == FlightMode.RETURN_TO_LAUNCH:
            break
    with pytest.raises(ActionError):
        await action.disarm()  # ArduPlane refuses to disarm in flight
    assert sitl.vehicle_state.armed
