"""The service's live-page port: what the page server asks of the service, and what the
service asks of the page.

As with the bus (``shell/bus.py``), neither side imports the other:
``gcs_guidance.shell.web.WebServer`` is written against :class:`WebHost`, and the service
holds its page as a :class:`LivePage` (``GuidanceService.web``). Whoever composes the two
(``run`` in ``shell/cli.py``, ``shell/sim.py``) builds the server for the service and
attaches it; the service starts it once its link is open and stops it after the hand-back.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

from gcs_guidance.shell.bus import BusHost

if TYPE_CHECKING:
    from gcs_guidance.core.engine import AvoidanceEngine, FrameResult
    from gcs_guidance.protocol.vehicle import VehicleView
    from gcs_guidance.shell.clock import Clock
    from virtual_obstacles.scenario import Scenario

FrameListener = Callable[["FrameResult"], None]
"""Called by the service after each camera frame (synchronously: must never block)."""


class PageStats(Protocol):
    """What the page reads of the service's measurements (``ServiceStats``)."""

    @property
    def engine_ms(self) -> Sequence[float]:
        """The planning times of the latest frames, ms (perception to decision)."""
        ...

    @property
    def trajectory(self) -> Sequence[tuple[float, float, float, float]]:
        """The flown track: ``(t_s, north_m, east_m, down_m)`` rows (vehicle time)."""
        ...


class PageConfig(Protocol):
    """What the page reads of the service's configuration (``ServiceConfig``)."""

    @property
    def scenario(self) -> Scenario: ...


class WebHost(BusHost, Protocol):
    """What the live page's server uses of the guidance service: the bus port (it is a bus
    adapter like the MQTT bridge: the same messages out, the same commands in), the frames,
    and the views it draws from."""

    @property
    def frame_listeners(self) -> list[FrameListener]:
        """Every listener here gets every camera frame's result."""
        ...

    @property
    def engine(self) -> AvoidanceEngine:
        """The avoidance engine (read only: mission, target, polar geometry, plan)."""
        ...

    @property
    def avoidance_state(self) -> str:
        """The engine's state, or ``link_lost``."""
        ...

    @property
    def stats(self) -> PageStats: ...

    @property
    def config(self) -> PageConfig: ...

    @property
    def vehicle_view(self) -> VehicleView:
        """The vehicle as the protocol layer sees it (its latest state)."""
        ...

    @property
    def clock(self) -> Clock:
        """The service's clock (``wall()`` stamps the events)."""
        ...


class LivePage(Protocol):
    """What the service uses of its live page: started once the vehicle link is open (so a
    port in use fails at once), stopped after the hand-back (so the page sees it)."""

    @property
    def url(self) -> str:
        """Where the page is served (with the real port once started)."""
        ...

    @property
    def port(self) -> int | None:
        """The port it listens on, None before it is started."""
        ...

    async def start(self) -> None: ...

    async def stop(self) -> None: ...
