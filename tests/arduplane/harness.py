"""The tests' ArduPlane harness: the package's own (``gcs_guidance.shell.arduplane``), which
``gcs-guidance sim --autopilot arduplane`` uses too, so there is one implementation."""

from gcs_guidance.shell.arduplane import (
    MODE_AUTO,
    MODE_FBWA,
    MODE_GUIDED,
    MODE_RTL,
    ArduPlane,
    Pacer,
    PlaneView,
    scenario_mission,
    scenario_params,
)

__all__ = [
    "MODE_AUTO",
    "MODE_FBWA",
    "MODE_GUIDED",
    "MODE_RTL",
    "ArduPlane",
    "Pacer",
    "PlaneView",
    "scenario_mission",
    "scenario_params",
]
