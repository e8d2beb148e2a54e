"""pytest plugin: the SITL stub and the guidance service as async fixtures (pytest-asyncio).

Opt-in: load it with ``pytest -p gcs_guidance.testing``, with ``pytest_plugins =
["gcs_guidance.testing"]`` in your root ``conftest.py``, or with ``gcs_guidance_fixtures =
true`` in your pytest ini. Installing gcs-guidance registers only the ``pytest11`` entry point
``gcs_guidance`` (``gcs_guidance.testing.autoload``), which adds that ini key and nothing
else: other projects' test runs in the same environment get no fixtures, no fixture names
they might already use, and no numpy/scipy import.

Fixtures (each a factory, so a test picks the scenario and pacing, and may start several;
everything started is stopped, with its sockets, when the test ends):

- ``gcs_flight``: ``await gcs_flight(scenario, command=, pacing=, speedup=, seed=, ...)`` ->
  :class:`~gcs_guidance.testing.harness.Flight`, the SITL and the service flying together
  over loopback UDP (``gcs-guidance sim``), lockstep by default;
- ``gcs_vehicle``: ``await gcs_vehicle(scenario, speedup=, seed=, params=, outs=)`` ->
  :class:`~gcs_guidance.testing.harness.SitlVehicle`, the SITL alone on a free TCP port for
  your own ground station (``vehicle.connection``).

Both wait with ``wait_mode``, ``wait_mission_item``, ``wait_goal``, ``fly_for`` and
``wait_for``, each returning the simulated time it was met at.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from typing import Any

import pytest_asyncio

from gcs_guidance.testing.harness import (
    DEFAULT_TIMEOUT_S,
    Flight,
    SitlVehicle,
    WaitFailed,
    guided_flight,
    sitl_vehicle,
)

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "Flight",
    "FlightFactory",
    "SitlVehicle",
    "VehicleFactory",
    "WaitFailed",
    "gcs_flight",
    "gcs_vehicle",
]


class FlightFactory:
    """``await gcs_flight(scenario="flight-test", **options)``: a started Flight."""

    def __init__(self, stack: contextlib.AsyncExitStack) -> None:
        self._stack = stack

    async def __call__(self, scenario: str = "flight-test", **options: Any) -> Flight:
        return await self._stack.enter_async_context(guided_flight(scenario, **options))


class VehicleFactory:
    """``await gcs_vehicle(scenario="flight-test", **options)``: a running SitlVehicle."""

    def __init__(self, stack: contextlib.AsyncExitStack) -> None:
        self._stack = stack

    async def __call__(self, scenario: str = "flight-test", **options: Any) -> SitlVehicle:
        return await self._stack.enter_async_context(sitl_vehicle(scenario, **options))


@pytest_asyncio.fixture
async def gcs_flight() -> AsyncIterator[FlightFactory]:
    """Start SITL + guidance-service flights; all are stopped when the test ends."""
    async with contextlib.AsyncExitStack() as stack:
        yield FlightFactory(stack)


@pytest_asyncio.fixture
async def gcs_vehicle() -> AsyncIterator[VehicleFactory]:
    """Start SITL vehicles on free loopback ports; all are closed when the test ends."""
    async with contextlib.AsyncExitStack() as stack:
        yield VehicleFactory(stack)
