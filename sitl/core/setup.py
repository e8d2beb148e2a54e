"""What a run starts from: origin/home, start pose, wind, mission and the true world.

Built from a ``virtual_obstacles`` scenario (name or TOML file), or a default: ArduPilot's usual
SITL home (CMAC, Canberra), empty world, airborne at 100 m heading north, no mission, loitering.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from sitl.errors import SitlConfigError
from virtual_obstacles.errors import ScenarioError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.scenario import load_scenario


class TrueWorld(Protocol):
    """The obstacles the vehicle can really hit (``virtual_obstacles.world.World``)."""

    def contains(self, pos_ned: tuple[float, float, float]) -> str | None: ...

    def distance_m(self, pos_ned: tuple[float, float, float]) -> float: ...


@dataclass(frozen=True)
class SimSetup:
    """Initial conditions of a run. NED metres from the origin (home, ground level), radians."""

    name: str
    origin: Origin
    start_ned: tuple[float, float, float]
    heading_rad: float
    airspeed_mps: float
    wind_ned_mps: tuple[float, float]
    waypoints_ned: tuple[tuple[float, float, float], ...]
    world: TrueWorld | None


#: ArduPilot SITL's default home (Canberra Model Aircraft Club), ground level AMSL.
DEFAULT_ORIGIN = Origin(-35.363262, 149.165237, 584.0)


def default_setup() -> SimSetup:
    """No scenario: empty world, airborne 100 m above home heading north, no mission."""
    return SimSetup(
        name="default",
        origin=DEFAULT_ORIGIN,
        start_ned=(0.0, 0.0, -100.0),
        heading_rad=0.0,
        airspeed_mps=15.0,
        wind_ned_mps=(0.0, 0.0),
        waypoints_ned=(),
        world=None,
    )


def load_setup(scenario: str | None) -> SimSetup:
    """The setup of scenario ``scenario`` (shipped name or TOML path), or the default for None.

    Raises SitlConfigError (from the scenario's ScenarioError) when it cannot be loaded.
    """
    if scenario is None:
        return default_setup()
    try:
        sc = load_scenario(scenario)
    except ScenarioError as err:
        raise SitlConfigError(f"--scenario {scenario!r}: {err}") from err
    world = sc.world
    start = tuple(float(v) for v in sc.vehicle.start_ned)
    return SimSetup(
        name=sc.name,
        origin=sc.origin,
        start_ned=(start[0], start[1], start[2]),
        heading_rad=float(sc.vehicle.heading_rad),
        airspeed_mps=float(sc.vehicle.airspeed_mps),
        wind_ned_mps=(float(sc.wind_ned_mps[0]), float(sc.wind_ned_mps[1])),
        waypoints_ned=tuple(sc.waypoints_ned),
        world=world if len(world) else None,
    )
