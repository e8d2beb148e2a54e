"""SITL stub: a MAVLink fixed-wing vehicle with ArduPlane conventions (never imports gcs_guidance).

In-process use::

    from sitl import SitlConfig, SitlEndpoint
    async with SitlEndpoint(SitlConfig(scenario="flight-test", outs=("udp:127.0.0.1:14550",))) as s:
        ...

Layers: ``sitl.core`` (model, autopilot, parameters, mission; pure), ``sitl.protocol``
(vehicle-side MAVLink, sans I/O), ``sitl.shell`` (asyncio endpoint, links, CLI).
"""

from sitl.core.autopilot import Collision, Mode
from sitl.errors import ParameterError, SitlConfigError, SitlError
from sitl.shell.endpoint import (
    FleetVehicle,
    SitlConfig,
    SitlEndpoint,
    SitlStats,
    TrueState,
    run_sitl,
)

__all__ = [
    "Collision",
    "FleetVehicle",
    "Mode",
    "ParameterError",
    "SitlConfig",
    "SitlConfigError",
    "SitlEndpoint",
    "SitlError",
    "SitlStats",
    "TrueState",
    "run_sitl",
]
