"""Virtual obstacles: scenario files, obstacle solids and the synthetic TTC camera.

The world the paper's flight test simulated on the ground station (Yu, Beard, Byrne,
Section IV-B): obstacle solids (``solids``), the true world with containment, clearance and
ray casting (``world``), TOML scenario files and the shipped scenarios (``scenario``), the
geodetic origin (``geodesy``), the strap-down camera rendering the ``DepthMap`` the planning
core consumes (``camera``), and the JSON messages that change obstacles at run time
(``injection``). Command line: ``gcs-obstacles`` (``cli``).

This package imports only core value types of ``gcs_guidance`` (``DepthMap``,
``SweetSpotModel``, rotation helpers), never its protocol or shell, and those only in
``camera``: ``VirtualCamera`` is imported on first use, so the SITL, which loads scenarios
and the true world, never imports ``gcs_guidance``.
"""

from typing import TYPE_CHECKING, Any

from virtual_obstacles.errors import CameraError, InjectionError, ObstaclesError, ScenarioError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.injection import (
    AddObstacle,
    Injection,
    MoveObstacle,
    RemoveObstacle,
    SetObstacles,
    apply_injection,
    injection_to_json,
    parse_injection,
)
from virtual_obstacles.scenario import (
    CameraConfig,
    Scenario,
    VehicleStart,
    list_scenarios,
    load_scenario,
    parse_scenario,
)
from virtual_obstacles.solids import Box, Cylinder, Obstacle
from virtual_obstacles.world import World

if TYPE_CHECKING:
    from virtual_obstacles.camera import VirtualCamera


def __getattr__(name: str) -> Any:
    if name == "VirtualCamera":
        from virtual_obstacles.camera import VirtualCamera

        return VirtualCamera
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AddObstacle",
    "Box",
    "CameraConfig",
    "CameraError",
    "Cylinder",
    "Injection",
    "InjectionError",
    "MoveObstacle",
    "Obstacle",
    "ObstaclesError",
    "Origin",
    "RemoveObstacle",
    "Scenario",
    "ScenarioError",
    "SetObstacles",
    "VehicleStart",
    "VirtualCamera",
    "World",
    "apply_injection",
    "injection_to_json",
    "list_scenarios",
    "load_scenario",
    "parse_injection",
    "parse_scenario",
]
