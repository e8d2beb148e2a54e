"""What a run starts from: origin/home, start pose, wind, mission and the true world.

Built from a ``virtual_obstacles`` scenario (name or TOML file), or a default: ArduPilot's usual
SITL home (CMAC, Canberra), empty world, airborne at 100 m heading north, no mission, loitering.
``fleet_setups`` spreads one setup over several vehicles flying parallel copies of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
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


#: Metres between the parallel tracks of a fleet's vehicles (``gcs-sitl --vehicle-spacing``):
#: far enough apart to tell the vehicles apart in GLOBAL_POSITION_INT and on a map (about
#: 1.5 of the stub's turn radii at 15 m/s and 30 deg of bank), close enough that a few of
#: them still fly through a scenario's obstacle field. The stub has no collisions between
#: vehicles, so tracks closer than a turn are allowed.
DEFAULT_VEHICLE_SPACING_M = 60.0


def spread_direction_ne(setup: SimSetup) -> tuple[float, float]:
    """Unit vector (north, east) to the right of the scenario's first leg: perpendicular to
    the line from the start to the first waypoint (east when that line points north), or to
    the start heading when there is no waypoint or it lies on the start."""
    north, east = setup.start_ned[0], setup.start_ned[1]
    course_rad = setup.heading_rad
    if setup.waypoints_ned:
        d_n, d_e = setup.waypoints_ned[0][0] - north, setup.waypoints_ned[0][1] - east
        # Under a metre the direction is noise; the heading is what the vehicle flies.
        if math.hypot(d_n, d_e) >= 1.0:
            course_rad = math.atan2(d_e, d_n)
    return (-math.sin(course_rad), math.cos(course_rad))


def shifted_setup(setup: SimSetup, offset_ne: tuple[float, float]) -> SimSetup:
    """The same run moved sideways by ``offset_ne`` (metres north, east): the start and every
    waypoint; home, altitudes, heading, wind and the world stay where they are."""
    d_n, d_e = offset_ne
    n, e, d = setup.start_ned
    return replace(
        setup,
        start_ned=(n + d_n, e + d_e, d),
        waypoints_ned=tuple((wn + d_n, we + d_e, wd) for wn, we, wd in setup.waypoints_ned),
    )


def fleet_setups(setup: SimSetup, count: int, spacing_m: float) -> tuple[SimSetup, ...]:
    """Setups of ``count`` vehicles: vehicle k flies ``setup`` moved k * ``spacing_m`` metres
    along ``spread_direction_ne`` (vehicle 0 flies ``setup`` itself, unchanged), so each
    flies a parallel copy of the scenario. The obstacles are not copied: vehicles off the
    scenario's line may pass beside them."""
    if count < 1:
        raise SitlConfigError(f"vehicles: must be at least 1, got {count}")
    if not (math.isfinite(spacing_m) and spacing_m >= 0.0):
        raise SitlConfigError(f"vehicle_spacing_m: must be a finite number >= 0, got {spacing_m}")
    u_n, u_e = spread_direction_ne(setup)
    return (setup,) + tuple(
        shifted_setup(setup, (k * spacing_m * u_n, k * spacing_m * u_e)) for k in range(1, count)
    )
