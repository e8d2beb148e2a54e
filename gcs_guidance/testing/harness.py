"""SITL vehicles and guided flights for asyncio tests: the machinery of the pytest plugin
(``gcs_guidance.testing``), usable without it::

    async with guided_flight("flight-test") as flight:   # SITL + service, lockstep
        t_s = await flight.wait_mode("GUIDED")            # simulated s when it switched
        report = await flight.finish()                    # report.json's dict

    async with sitl_vehicle("flight-test", speedup=5.0) as vehicle:   # the SITL alone
        ...  # point your own ground station at vehicle.connection ("tcp:127.0.0.1:PORT")
        await vehicle.wait_mode("RTL")

A flight is ``gcs_guidance.shell.sim.run_sim`` (the ``sim`` command: the service on a free
loopback UDP port, the SITL sending to it), run as a task the test acts on while it flies.
Every wait is checked after each physics step, so it returns at a definite simulated time.
In lockstep (the default) the flight also *holds* there: the SITL takes no further step
until the test waits again (or calls ``resume``/``finish``), so whatever the test does in
between (inject an obstacle, switch avoidance off, read the service) happens at the same
simulated time on any machine, however loaded. Waits time out on the wall clock
(``DEFAULT_TIMEOUT_S``, generous for a loaded 2-core machine) and fail at once, with the
vehicle's state, when the flight ends first.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import replace
from typing import Any

from gcs_guidance.core.engine import CommandMode, EngineConfig
from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.sim import Pacing, SimOptions, SimResult, run_sim
from sitl.core.autopilot import Mode
from sitl.shell.endpoint import SitlConfig, SitlEndpoint
from virtual_obstacles.scenario import load_scenario

#: Wall seconds a wait (or ``finish``) allows by default: a lockstep flight-test takes well
#: under a minute on an idle machine, several on a loaded one.
DEFAULT_TIMEOUT_S = 300.0
#: The goal counts as reached within this horizontal distance (m) of the last waypoint, as
#: in ``gcs-guidance sim`` (``SimOptions.acceptance_radius_m``).
GOAL_RADIUS_M = 30.0

MODES: tuple[str, ...] = tuple(Mode.__members__)


class WaitFailed(AssertionError):
    """A wait's condition did not come: the wall-clock timeout passed, or the flight ended.
    An AssertionError, so pytest reports it as the test's failure, with the message."""


class _Watched:
    """Waits on one SITL, checked after each of its physics steps."""

    #: Set by subclasses before the first wait.
    sitl: SitlEndpoint

    def __init__(self, scenario: str, goal_radius_m: float) -> None:
        self.scenario = load_scenario(scenario)
        self.goal_ne = self.scenario.waypoints_ned[-1][:2]
        self.goal_radius_m = goal_radius_m
        self._pending: list[tuple[Callable[[], bool], asyncio.Future[float]]] = []
        self._reported: BaseException | None = None  # an error a wait has already raised

    # -- what the vehicle is doing (its true state) -----------------------------------------
    @property
    def sim_time_s(self) -> float:
        return self.sitl.sim_time_s

    @property
    def mode(self) -> str:
        """The vehicle's flight mode (ArduPlane's name: ``AUTO``, ``GUIDED``, ...)."""
        return self.sitl.autopilot.mode.name

    @property
    def mission_item(self) -> int:
        """The mission item the vehicle flies to (MISSION_CURRENT's ``seq``)."""
        return int(self.sitl.autopilot.mission_current)

    @property
    def goal_distance_m(self) -> float:
        """Horizontal distance (m) from the vehicle's true position to the last waypoint."""
        n, e, _ = self.sitl.autopilot.model.pos_ned
        return math.hypot(n - self.goal_ne[0], e - self.goal_ne[1])

    def describe(self) -> str:
        return (
            f"t={self.sim_time_s:.1f} s sim, mode {self.mode}, mission item {self.mission_item},"
            f" {self.goal_distance_m:.0f} m from the goal"
        )

    # -- waits -------------------------------------------------------------------------------
    async def wait_for(
        self, condition: Callable[[], bool], what: str, timeout_s: float = DEFAULT_TIMEOUT_S
    ) -> float:
        """Wait until ``condition()`` holds (checked now and after every physics step);
        return the simulated time (s) at which it did. Raises :class:`WaitFailed` after
        ``timeout_s`` wall seconds, or when the flight ends first; ``what`` names the
        condition in that message."""
        if condition():
            return self.sim_time_s
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        entry = (condition, fut)
        self._pending.append(entry)
        self._release()
        ended = self._ended()
        try:
            waits: set[asyncio.Future[Any]] = {fut} if ended is None else {fut, ended}
            await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
            if fut.done():
                return fut.result()
            if ended is not None and ended.done():
                err = None if ended.cancelled() else ended.exception()
                if err is not None:  # the simulation's own error, not the vehicle's doing
                    self._reported = err
                    raise WaitFailed(f"the flight failed before {what}: {err!r}") from err
                raise WaitFailed(f"the flight ended before {what} ({self.describe()})")
            raise WaitFailed(f"no {what} within {timeout_s:g} s wall ({self.describe()})")
        finally:
            with contextlib.suppress(ValueError):
                self._pending.remove(entry)
            if not fut.done():
                fut.cancel()

    async def wait_mode(self, mode: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> float:
        """Until the vehicle is in ``mode`` (``AUTO``, ``GUIDED``, ``RTL``, ...); returns the
        simulated time (s)."""
        if mode not in MODES:
            raise ValueError(f"mode: one of {', '.join(MODES)}, got {mode!r}")
        return await self.wait_for(lambda: self.mode == mode, f"mode {mode}", timeout_s)

    async def wait_mission_item(self, seq: int, timeout_s: float = DEFAULT_TIMEOUT_S) -> float:
        """Until the vehicle's current mission item is ``seq`` or later (it has passed the
        items before; one skipped by a hand-back counts as passed); returns the simulated
        time (s)."""
        return await self.wait_for(
            lambda: self.mission_item >= seq, f"mission item {seq}", timeout_s
        )

    async def wait_goal(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> float:
        """Until the vehicle is within ``goal_radius_m`` of the last waypoint; returns the
        simulated time (s)."""
        return await self.wait_for(
            lambda: self.goal_distance_m <= self.goal_radius_m, "the goal", timeout_s
        )

    async def fly_for(self, seconds: float, timeout_s: float = DEFAULT_TIMEOUT_S) -> float:
        """Let ``seconds`` of simulated time pass; returns the simulated time (s)."""
        until = self.sim_time_s + seconds
        return await self.wait_for(lambda: self.sim_time_s >= until - 1e-9, f"t={until:g} s")

    # -- for subclasses ----------------------------------------------------------------------
    def _on_step(self) -> None:
        for condition, fut in list(self._pending):
            if fut.done():
                continue
            try:
                ok = condition()
            except Exception as err:  # the waiter sees its own condition's error
                fut.set_exception(err)
                self._hold()
                continue
            if ok:
                fut.set_result(self.sim_time_s)
                self._hold()

    def _hold(self) -> None:
        """A wait was met at this step (lockstep flights stop here until the next wait)."""

    def _release(self) -> None:
        """A wait begins: a held flight flies on."""

    def _ended(self) -> asyncio.Future[Any] | None:
        """Done when the flight is over (None: never, as for the SITL alone)."""
        return None


class SitlVehicle(_Watched):
    """The SITL stub alone on loopback, for a ground station of your own: connect it to
    ``connection`` (``tcp:127.0.0.1:PORT``, pymavlink's and MAVProxy's form; MAVSDK takes
    ``tcpout://127.0.0.1:PORT``). It runs on the wall clock, ``speedup`` times real time."""

    def __init__(self, sitl: SitlEndpoint, scenario: str, goal_radius_m: float) -> None:
        super().__init__(scenario, goal_radius_m)
        self.sitl = sitl
        sitl.on_step(self._on_step)

    @property
    def tcp_port(self) -> int:
        """The SITL's listening TCP port on 127.0.0.1 (any number of ground stations)."""
        master = self.sitl.config.master
        assert master is not None
        return int(self.sitl.local_addresses[master][1])

    @property
    def connection(self) -> str:
        return f"tcp:127.0.0.1:{self.tcp_port}"


@contextlib.asynccontextmanager
async def sitl_vehicle(
    scenario: str = "flight-test",
    *,
    speedup: float = 1.0,
    seed: int = 0,
    params: dict[str, float] | None = None,
    outs: tuple[str, ...] = (),
    goal_radius_m: float = GOAL_RADIUS_M,
) -> AsyncIterator[SitlVehicle]:
    """The SITL flying ``scenario``'s mission in AUTO, listening on a free TCP port of
    127.0.0.1 (and sending to ``outs`` too, e.g. ``("udp:127.0.0.1:14550",)``); closed, with
    every socket, on exit."""
    config = SitlConfig(
        scenario=scenario,
        outs=outs,
        master="tcpin:127.0.0.1:0",  # port 0: the kernel's free port, no race with others
        speedup=speedup,
        seed=seed,
        params=dict(params or {}),
    )
    async with SitlEndpoint(config) as sitl:
        yield SitlVehicle(sitl, scenario, goal_radius_m)


class Flight(_Watched):
    """The SITL and the guidance service flying together (``gcs-guidance sim``), while the
    test watches: ``sitl`` (the vehicle, ``sitl.autopilot`` its truth), ``service`` (the
    ``GuidanceService``: ``engine.state``, ``apply_injection_payload``, ``stats``)."""

    service: GuidanceService

    def __init__(self, options: SimOptions) -> None:
        super().__init__(options.scenario, options.acceptance_radius_m)
        self.lockstep = options.pacing == "lockstep"
        self.result: SimResult | None = None
        self._go = asyncio.Event()  # cleared: a lockstep flight holds after its step
        self._started = asyncio.Event()
        user_pace = options.pace

        async def pace(time_s: float) -> None:
            await self._go.wait()
            if user_pace is not None:
                await user_pace(time_s)

        def on_started(sitl: SitlEndpoint, service: GuidanceService) -> None:
            self.sitl, self.service = sitl, service
            sitl.on_step(self._on_step)
            self._started.set()

        self.options = replace(options, pace=pace, on_started=on_started)
        self.task: asyncio.Task[SimResult] | None = None

    async def start(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        """Start the flight; return once the SITL and the service run (held at t=0 in
        lockstep, until the first wait)."""
        self.task = asyncio.create_task(run_sim(self.options), name="gcs-flight")
        started = asyncio.ensure_future(self._started.wait())
        try:
            await asyncio.wait(
                {started, self.task}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED
            )
        finally:
            started.cancel()
        if self.task.done():
            self.task.result()  # the simulation's own error
            raise WaitFailed("the flight ended before it started")
        if not self._started.is_set():
            raise WaitFailed(f"the SITL and the service did not start within {timeout_s:g} s")

    def resume(self) -> None:
        """Let a held lockstep flight fly on without waiting for anything."""
        self._release()

    async def finish(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
        """Fly to the end (the goal plus a second, or the scenario's time limit), and return
        the report (``report.json``'s keys; the whole result is in ``result``)."""
        assert self.task is not None, "start() first"
        self._release()
        try:
            self.result = await asyncio.wait_for(asyncio.shield(self.task), timeout_s)
        except TimeoutError:
            raise WaitFailed(
                f"the flight did not end within {timeout_s:g} s wall ({self.describe()})"
            ) from None
        except Exception as err:  # the simulation's own error: raised here, not again on close
            self._reported = err
            raise
        return self.result.report

    async def close(self) -> None:
        """Stop the flight if it still flies (the service hands back, sockets close)."""
        self._release()
        task = self.task
        if task is None:
            return
        if not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        elif self.result is None and not task.cancelled():
            err = task.exception()
            if err is not None and err is not self._reported:
                raise err  # the simulation failed and nothing has said so yet

    def _hold(self) -> None:
        if self.lockstep:
            self._go.clear()

    def _release(self) -> None:
        self._go.set()

    def _ended(self) -> asyncio.Future[Any] | None:
        return self.task


def flight_options(
    scenario: str = "flight-test",
    *,
    command: CommandMode = "roll",
    pacing: Pacing = "lockstep",
    speedup: float = 10.0,
    seed: int = 0,
    **options: Any,
) -> SimOptions:
    """The ``SimOptions`` of a flight: ``command`` (``roll`` or ``waypoint``), ``pacing``
    (``lockstep``, or ``realtime`` at ``speedup`` times the wall clock), and any other
    ``SimOptions`` field (``engine``, ``tlog_dir``, ``sitl_params``, ``link``, ...)."""
    if "on_started" in options:
        raise TypeError("on_started is the harness's own: act on the Flight instead")
    engine = options.pop("engine", None) or EngineConfig()
    if engine.command != command:
        engine = replace(engine, command=command)
    return SimOptions(
        scenario=scenario, engine=engine, pacing=pacing, speedup=speedup, seed=seed, **options
    )


@contextlib.asynccontextmanager
async def guided_flight(scenario: str = "flight-test", **options: Any) -> AsyncIterator[Flight]:
    """A started :class:`Flight` (options as :func:`flight_options`), stopped on exit."""
    flight = Flight(flight_options(scenario, **options))
    try:
        await flight.start()
        yield flight
    finally:
        await flight.close()


#: ``await factory(scenario, **options)`` as the plugin's fixtures give it.
Starter = Callable[..., Awaitable[Any]]
