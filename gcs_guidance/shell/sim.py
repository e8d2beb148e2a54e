"""``gcs-guidance sim``: the SITL stub and the service together over real loopback UDP.

This is (with ``eval``) the only place that wires ``sitl`` and ``gcs_guidance`` together. The
SITL runs in the same event loop through its asyncio endpoint (its own sockets, its own
simulated clock), the service talks to it over a UDP port on 127.0.0.1 exactly as it
would to a real autopilot.

Lockstep (the default): the service runs on a ``VirtualClock`` and the SITL awaits a
``LockstepBarrier`` after every physics step, so the same scenario and seed fly the same
flight on any machine; a fixed uplink delay in vehicle time stands in for the radio link.
``pacing="realtime"`` keeps the wall-clock pacing (``speedup``) for demos and latency figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import socket
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from gcs_guidance.core.engine import EngineConfig, FrameResult
from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.lockstep import LockstepBarrier
from gcs_guidance.shell.lockstep import SimError as SimError  # re-exported: run_sim raises it
from gcs_guidance.shell.mqtt import MqttSettings, run_with_bridge
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from gcs_guidance.shell.signing import SigningOptions
from gcs_guidance.shell.stats import Track, summarize_ms
from sitl.shell.endpoint import SitlConfig, SitlEndpoint
from virtual_obstacles.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from gcs_guidance.evaluation.judge import WaypointSequencer
    from gcs_guidance.protocol.link_model import LinkProfile
    from gcs_guidance.shell.arduplane import ArduPlane
    from gcs_guidance.shell.radio import RadioRelay
    from gcs_guidance.shell.web import WebSettings

log = logging.getLogger("gcs_guidance.sim")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


Pacing = Literal["lockstep", "realtime"]
PACINGS: tuple[Pacing, ...] = ("lockstep", "realtime")
Autopilot = Literal["stub", "arduplane"]
AUTOPILOTS: tuple[Autopilot, ...] = ("stub", "arduplane")

#: Telemetry-to-command delay (s of vehicle time) in lockstep: a ground station behind a
#: telemetry radio sees roughly 40-80 ms each way on a SiK link at 57600 baud plus its own
#: processing, so a command acts on telemetry about 100 ms old.
DEFAULT_COMMAND_DELAY_S = 0.1

#: The lockstep command delay under a (non-ideal) ``--link`` model: the radio's own delays
#: come from the model, this stands for the ground station's processing (a planning cycle).
LINK_PROCESSING_DELAY_S = 0.02

#: Simulated seconds after which the downlink throughput is measured (``report["link"]``):
#: from the start, the vehicle's default streams before the fitted rates included.
LINK_MEASURE_AFTER_S = 0.0

#: Simulated seconds flown past the goal (or the time limit) before the service is stopped.
RUN_OUT_S = 1.0

#: Report keys that measure the machine rather than the flight: everything else in a
#: lockstep report is the same for the same scenario and seed.
WALL_CLOCK_KEYS = (
    "wall_time_s",
    "realtime_factor",
    "frame_ms",
    "engine_ms",
    "command_latency_ms",
    "tlog",
)


@dataclass(frozen=True)
class SimOptions:
    """One ``sim`` run. ``pacing``: ``lockstep`` (default; the SITL steps only once the
    service has handled everything, deterministic, as fast as the CPU allows) or ``realtime``
    (the SITL follows the wall clock times ``speedup``). ``command_delay_s``: simulated delay
    between telemetry and the commands that answer it (None: 0.1 s in lockstep, 0 in real
    time, where the machine adds its own)."""

    scenario: str = "paper-sim"
    speedup: float = 10.0
    engine: EngineConfig = field(default_factory=EngineConfig)
    seed: int = 0
    tlog_dir: Path | None = None
    time_limit_s: float | None = None
    acceptance_radius_m: float = 30.0
    link_timeout_s: float = 3.0
    # (duration in simulated s) of a link outage started once the service is avoiding.
    link_pause_s: float | None = None
    progress: bool = False
    snapshot_period_s: float = 4.0
    mqtt: MqttSettings | None = None
    # Initial SITL parameters, e.g. {"FS_LONG_TIMEOUT": 10.0}.
    sitl_params: dict[str, float] = field(default_factory=dict)
    # Called once the vehicle and the service run (tests use it to act mid-flight), with
    # the SitlEndpoint (stub) or the gcs_guidance.shell.arduplane.ArduPlane.
    on_started: Callable[[Any, GuidanceService], Any] | None = None
    pacing: Pacing = "lockstep"
    command_delay_s: float | None = None
    # MAVLink 2 signing of both ends with one key (None: unsigned).
    signing: SigningOptions | None = None
    http: WebSettings | None = None  # serve the live page
    # Lockstep only: awaited with the simulated time after every settled step, so a caller
    # can hold or slow the flight (``max_speed_pace``; the browser test holds it) without
    # changing it: nothing in the flight reads the wall clock.
    pace: Callable[[float], Awaitable[None]] | None = None
    gcs_out: str | None = None  # ServiceConfig.gcs_out: the operator's ground station
    # A radio link model between the SITL and the service (``--link``; None: a plain
    # loopback wire). Its bandwidth is also the service's link-capacity hint.
    link: LinkProfile | None = None
    # The vehicle: the in-repo stub, or ArduPilot's ArduPlane SITL (real-time pacing only:
    # ArduPlane runs on its own clock, ``speedup`` times the wall clock at most).
    autopilot: Autopilot = "stub"
    # The ArduPlane SITL binary (None: $GCS_ARDUPLANE); plane.parm must be beside it.
    arduplane: Path | None = None

    def __post_init__(self) -> None:
        if self.pacing not in PACINGS:
            raise ConfigError(f"pacing: must be one of {', '.join(PACINGS)}, got {self.pacing!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(
                f"autopilot: must be one of {', '.join(AUTOPILOTS)}, got {self.autopilot!r}"
            )
        if self.autopilot == "arduplane" and self.pacing != "realtime":
            raise ConfigError(
                "autopilot arduplane: pacing must be realtime (lockstep is the stub's)"
            )

    @property
    def effective_command_delay_s(self) -> float:
        if self.command_delay_s is not None:
            return self.command_delay_s
        if self.link is not None and not self.link.ideal:
            # The link model supplies the radio's delay; what is left is the ground
            # station's own processing, which takes no simulated time in lockstep.
            return LINK_PROCESSING_DELAY_S if self.pacing == "lockstep" else 0.0
        return DEFAULT_COMMAND_DELAY_S if self.pacing == "lockstep" else 0.0


@dataclass
class SimResult:
    report: dict[str, Any]
    scenario: Scenario
    snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]]
    service: GuidanceService
    true_track_ned: np.ndarray
    link_pause: dict[str, Any] | None = None


def max_speed_pace(speedup: float) -> Callable[[float], Awaitable[None]]:
    """A ``SimOptions.pace`` that keeps a lockstep flight at most ``speedup`` simulated
    seconds per wall second (so a person can watch it on the live page); the flight itself
    is the same as unpaced."""
    start: list[float] = []

    async def pace(time_s: float) -> None:
        now = time.perf_counter()
        if not start:
            start.append(now - time_s / speedup)
        ahead_s = start[0] + time_s / speedup - now
        if ahead_s > 0.0:
            await asyncio.sleep(ahead_s)

    return pace


def _route_limit_s(scenario: Scenario) -> float:
    start = np.array(scenario.vehicle.start_ned)
    legs = [start, *[np.array(w) for w in scenario.waypoints_ned]]
    route_m = sum(float(np.hypot(*(b - a)[:2])) for a, b in itertools.pairwise(legs))
    return 2.5 * route_m / scenario.vehicle.airspeed_mps + 60.0


async def _wait_listening(service: GuidanceService, task: asyncio.Task[None]) -> None:
    """Return once the service's link is open (lockstep: the SITL must not send to a port
    nobody reads, or its bytes would never balance)."""
    while service.link is None:
        if task.done():
            task.result()  # raises the service's own error
            raise SimError("the service stopped before opening its link")
        await asyncio.sleep(0)


def _sitl_signing(signing: SigningOptions | None) -> dict[str, Any]:
    """The SITL's side of ``sim --signing-key-file``: the same key, its own timestamp file."""
    if signing is None:
        return {}
    from mavsign import default_timestamp_file

    ts_file = None
    gcs_file = signing.timestamp_file
    if signing.key_file is not None and gcs_file == default_timestamp_file(signing.key_file, "gcs"):
        ts_file = default_timestamp_file(signing.key_file, "vehicle")
    elif gcs_file is not None:  # --signing-timestamp-file T: the vehicle's is T.vehicle
        ts_file = gcs_file.with_name(gcs_file.name + ".vehicle")
    return {"signing_key": signing.key, "signing_timestamp_file": ts_file}


async def _stop_tasks(
    side_task: asyncio.Task[Any] | None, stop: asyncio.Event, svc_task: asyncio.Task[None]
) -> None:
    """End a flight: cancel the test's side task, then stop the service and wait for it.

    A failed side task (a test script) must not keep the service running, so its error is
    swallowed here; the service's own error propagates.
    """
    if side_task is not None:
        side_task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await side_task
    stop.set()
    if not svc_task.done():
        svc_task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await svc_task


async def run_sim(options: SimOptions) -> SimResult:
    if options.autopilot == "arduplane":
        return await run_arduplane_sim(options)
    scenario = load_scenario(options.scenario)
    port = free_udp_port()
    sequencer = _sequencer(scenario, options)
    limit = options.time_limit_s or _route_limit_s(scenario)
    lockstep = options.pacing == "lockstep"
    clock = VirtualClock() if lockstep else None
    frames = _FrameRecorder(options.snapshot_period_s)
    service = GuidanceService(
        _service_config(
            options,
            scenario,
            f"udpin:127.0.0.1:{port}",
            link_bandwidth_Bps=_link_bandwidth(options.link),
        ),
        on_frame=frames.on_frame,
        clock=clock,
    )
    frames.service = service
    _attach_page(service, options.http)
    relay: RadioRelay | None = None
    # 10 Hz of the 50 Hz physics, bounded by decimation as the service's own track is (a
    # list of tuples grew by 87,000 rows, 20 MiB, in a two-hour soak). The period is a hair
    # under 0.1 s so that every fifth step, offered below, is taken despite rounding.
    true_track = Track(period_s=0.1 - 1e-6)
    stop = asyncio.Event()
    wall0 = time.perf_counter()
    pause_info: dict[str, Any] | None = None
    # The service publishes to its bus port; the MQTT bridge (if any) runs beside it.
    svc_task = asyncio.create_task(
        run_with_bridge(service.run, service, options.mqtt, stop), name="guidance-service"
    )
    barrier: LockstepBarrier | None = None
    side_task = None
    outcome: dict[str, Any] = {"reached": False, "end_s": None}
    try:
        await _wait_listening(service, svc_task)
        # The relay's and the SITL's sockets take ports of their own: opened only once the
        # service has bound ``port``, or one of them could take that port first.
        relay = await _open_relay(options, port, clock)
        sitl_cfg = SitlConfig(
            scenario=options.scenario,
            outs=(f"udp:127.0.0.1:{_sitl_port(relay, port)}",),
            speedup=options.speedup,
            seed=options.seed,
            params=options.sitl_params,
            uplink_delay_s=options.effective_command_delay_s,
            **_sitl_signing(options.signing),
        )

        async def settle(t: float) -> None:
            assert barrier is not None
            await barrier.settle(t)
            if options.pace is not None:
                await options.pace(t)

        sitl = SitlEndpoint(sitl_cfg, settle=settle if lockstep else None)
        if clock is not None:
            barrier = _lockstep_barrier(clock, sitl, service, relay)
        step = [0]
        next_progress = [0.0]

        def watch() -> None:
            """After every physics step: the true track, the goal, the time limit."""
            step[0] += 1
            t = sitl.autopilot.time_s
            pos = sitl.autopilot.model.pos_ned
            if step[0] % 5 == 0:
                true_track.offer(t, (float(pos[0]), float(pos[1]), float(pos[2])))
            if outcome["end_s"] is not None:
                # A second's run-out past the goal, so the telemetry in the tlog (what the
                # eval judges) crosses the acceptance circle too, not only the true track.
                if t >= outcome["end_s"] + RUN_OUT_S and not stop.is_set():
                    stop.set()  # the service hands back and closes while the SITL flies on
                return
            reached = sequencer.update(float(pos[0]), float(pos[1]))
            if reached or t >= limit:
                outcome["reached"] = reached
                outcome["end_s"] = t
            elif options.progress and t >= next_progress[0]:
                next_progress[0] += 10.0
                assert service is not None
                st = service.vehicle_view.state
                mode = st.mode_name if st is not None else "?"
                dist_m = sequencer.distance_to_go_m(float(pos[0]), float(pos[1]))
                print(
                    f"t={t:6.1f} s  {service.avoidance_state:<10} mode {mode:<7}"
                    f" {dist_m:6.0f} m to go",
                    file=sys.stderr,
                )

        sitl.on_step(watch)
        _relay_on_sim_time(relay, sitl, lockstep)
        pause = _LinkPause(sitl, service, options.link_pause_s) if options.link_pause_s else None
        if pause is not None:
            sitl.on_step(pause.on_step)
        async with sitl:
            if options.on_started is not None:
                started = options.on_started(sitl, service)
                if asyncio.iscoroutine(started):
                    side_task = asyncio.create_task(started)
            # The service ends once the goal or the time limit sets ``stop`` (or on its own
            # error); the SITL keeps stepping meanwhile so that the hand-back is flown.
            await asyncio.wait({svc_task}, return_when=asyncio.FIRST_COMPLETED)
            sim_time = float(outcome["end_s"] if outcome["end_s"] is not None else sitl.sim_time_s)
            collisions = sitl.stats.collisions
        if pause is not None:
            pause_info = pause.info
    finally:
        await _stop_tasks(side_task, stop, svc_task)
        _close_relay(relay)
    wall = time.perf_counter() - wall0
    reached = bool(outcome["reached"])
    track = np.array(true_track) if len(true_track) else np.zeros((0, 4))
    clear = scenario.world.horizontal_clearances_m(track[:, 1:3]) if track.size else np.array([])
    min_clear = float(clear.min()) if clear.size else math.inf
    report = _report(
        options,
        scenario,
        service,
        frames,
        reached=reached,
        collided_with=sorted({c.obstacle_id for c in collisions}),
        collisions=len(collisions),
        min_clearance_m=min_clear,
        sim_time_s=sim_time,
        wall_time_s=wall,
    )
    report.update(_link_report(relay))
    return SimResult(report, scenario, frames.snapshots, service, track, pause_info)


#: The NAV_TAKEOFF item of the mission ``gcs_guidance.shell.arduplane.scenario_mission`` builds.
TAKEOFF_SEQ = 1
#: Wall seconds without any new vehicle time from ArduPlane after which it counts as hung.
ARDUPLANE_STALL_S = 60.0
#: Vehicle seconds, from the service's attaching, allowed for the take-off and the lead-in
#: before the scenario's own time limit starts counting at the start point.
ARDUPLANE_TAKEOFF_S = 180.0


async def run_arduplane_sim(options: SimOptions) -> SimResult:
    """The closed loop of :func:`run_sim` with ArduPilot's ArduPlane SITL as the vehicle.

    ArduPlane is prepared as an operator would (``gcs_guidance.shell.arduplane``: the
    scenario's mission after a take-off and a lead-in, armed, AUTO), then the service
    attaches to its SERIAL1 over TCP as to any autopilot. ArduPlane runs on its own clock:
    a :class:`~gcs_guidance.shell.arduplane.Pacer` keeps its speedup at most
    ``options.speedup`` and low enough that the service keeps up. The flight counts from
    the moment ArduPlane passed the scenario's start (where the stub's flights begin) and
    is judged from ArduPlane's own GLOBAL_POSITION_INT against the true solids.
    ArduPlane's files (its output, eeprom, the harness tlog) go to ``TLOG_DIR/arduplane``
    with ``tlog_dir``, else to a temporary directory removed afterwards.
    """
    from gcs_guidance.shell.arduplane import ArduPlane, find_arduplane, scenario_params

    scenario = load_scenario(options.scenario)
    binary = find_arduplane(options.arduplane)
    with contextlib.ExitStack() as stack:
        if options.tlog_dir is not None:
            workdir = options.tlog_dir / "arduplane"
        else:
            tmp = stack.enter_context(tempfile.TemporaryDirectory(prefix="gcs-arduplane-"))
            workdir = Path(tmp)
        ap = ArduPlane(
            binary,
            workdir,
            scenario,
            speedup=options.speedup,
            params={**scenario_params(scenario), **options.sitl_params},
        )
        wall0 = time.perf_counter()
        try:
            await asyncio.to_thread(ap.start)
            if options.progress:
                print(f"ArduPlane {binary} up (instance {ap.instance})", file=sys.stderr)
            await asyncio.to_thread(ap.fly_mission)
            # The service attaches once the take-off is done (ArduPlane flies to the lead-in):
            # it would take GUIDED on the runway when the line to the next item is blocked,
            # and ArduPlane in GUIDED on the ground stays there.
            await asyncio.to_thread(
                ap.wait_for,
                lambda v: (v.mission_seq or 0) > TAKEOFF_SEQ,
                ARDUPLANE_TAKEOFF_S * 4,
                "take-off complete",
            )
            return await _fly_arduplane(options, scenario, ap, wall0)
        finally:
            await asyncio.to_thread(ap.close)


def _sequencer(scenario: Scenario, options: SimOptions) -> WaypointSequencer:
    """The eval judge's waypoint rule, so a flight ends where the judge says the goal is
    reached (every waypoint passed in order, then the goal's circle), not merely near it."""
    from gcs_guidance.evaluation.judge import WaypointSequencer

    wps = np.array([w[:2] for w in scenario.waypoints_ned], dtype=float)
    return WaypointSequencer(wps, scenario.vehicle.start_ned[:2], options.acceptance_radius_m)


async def _fly_arduplane(
    options: SimOptions, scenario: Scenario, ap: ArduPlane, wall0: float
) -> SimResult:
    """ArduPlane flies its AUTO mission; the service attaches and avoids; until the goal."""
    from gcs_guidance.evaluation.judge import judge_flight
    from gcs_guidance.shell.arduplane import Pacer

    sequencer = _sequencer(scenario, options)
    limit_s = options.time_limit_s or _route_limit_s(scenario)
    frames = _FrameRecorder(options.snapshot_period_s)
    service = GuidanceService(
        _service_config(options, scenario, f"tcp:127.0.0.1:{ap.service_port}"),
        on_frame=frames.on_frame,
    )
    frames.service = service
    _attach_page(service, options.http)
    stop = asyncio.Event()
    svc_task = asyncio.create_task(
        run_with_bridge(service.run, service, options.mqtt, stop), name="guidance-service"
    )
    pacer = Pacer(ap, None, options.speedup)
    attach_s = ap.snapshot()[0]
    start_s: float | None = None
    end_s: float | None = None
    reached = False
    side_task = None
    last_s, last_wall = attach_s, time.monotonic()
    next_progress = 0.0
    try:
        if options.on_started is not None:
            started = options.on_started(ap, service)
            if asyncio.iscoroutine(started):
                side_task = asyncio.create_task(started)
        while not svc_task.done():
            # Polls ArduPlane's view; the flight runs on ArduPlane's clock, not on this one.
            await asyncio.sleep(0.1)
            now_s, mode, seq, pos = ap.snapshot()
            if ap.proc is not None and ap.proc.poll() is not None:
                raise SimError(f"ArduPlane exited ({ap.proc.returncode})")
            if now_s > last_s:
                last_s, last_wall = now_s, time.monotonic()
            elif time.monotonic() - last_wall > ARDUPLANE_STALL_S:
                raise SimError(f"ArduPlane's clock stopped at {now_s:.1f} s")
            tel = service.telemetry()
            if tel is not None:
                pacer.observe(time.time(), tel.time_s)
            if start_s is None:
                start_s = ap.past_start_s
            if end_s is None and pos is not None:
                # The time limit counts from the start (or from a late lead-in, if never).
                limit_from_s = start_s if start_s is not None else attach_s + ARDUPLANE_TAKEOFF_S
                # Sequenced only once past the start: the take-off circuit passes no waypoint.
                if start_s is not None and sequencer.update(float(pos[0]), float(pos[1])):
                    end_s, reached = now_s, True
                elif now_s - limit_from_s >= limit_s:
                    end_s = now_s
                elif options.progress and now_s >= next_progress:
                    next_progress = now_s + 10.0
                    dist_m = sequencer.distance_to_go_m(float(pos[0]), float(pos[1]))
                    print(
                        f"t={now_s:6.1f} s  {service.avoidance_state:<10} mode {mode} item {seq}"
                        f" {dist_m:6.0f} m to go  speedup {pacer.speedup:g}",
                        file=sys.stderr,
                    )
            if end_s is not None and now_s >= end_s + RUN_OUT_S:
                stop.set()  # the service hands back and closes while ArduPlane flies on
        svc_task.result()
    finally:
        await _stop_tasks(side_task, stop, svc_task)
    wall = time.perf_counter() - wall0
    since_s = start_s if start_s is not None else attach_s
    track = ap.track(since_s)
    verdict = judge_flight(
        track,
        scenario.world,
        [(n, e) for n, e, _ in scenario.waypoints_ned],
        scenario.vehicle.start_ned[:2],
        acceptance_radius_m=options.acceptance_radius_m,
    )
    clear = scenario.world.horizontal_clearances_m(track.pos_ne) if len(track) else np.array([])
    min_clear = float(clear.min()) if clear.size else math.inf
    flown_until = end_s if end_s is not None else ap.snapshot()[0]
    report = _report(
        options,
        scenario,
        service,
        frames,
        reached=reached,
        collided_with=sorted(verdict.collisions),
        collisions=len(verdict.collisions),
        min_clearance_m=min(min_clear, verdict.min_clearance_m),
        sim_time_s=flown_until - since_s,
        wall_time_s=wall,
        since_s=since_s,
    )
    low, high = pacer.speedup_range
    report["autopilot"] = "arduplane"
    report["arduplane"] = {
        "binary": str(ap.binary),
        # The service's report and tlog count from here (vehicle time, s): ArduPlane passed
        # the scenario's start; before it came its take-off and lead-in.
        "judged_from_s": round(since_s, 2),
        "speedup_min": round(low, 3),
        "speedup_max": round(high, 3),
        "service_lag_max_s": round(pacer.max_lag_seen_s, 2),
        "modes": [[round(t, 2), m] for t, m in ap.view.modes],
    }
    true_track = np.column_stack([track.time_s, track.pos_ned]) if len(track) else np.zeros((0, 4))
    return SimResult(report, scenario, frames.snapshots, service, true_track)


def _service_config(
    options: SimOptions, scenario: Scenario, connect: str, **extra: Any
) -> ServiceConfig:
    """The service of a ``sim`` run, on the stub or on ArduPlane: what ``options`` say."""
    return ServiceConfig(
        connect=connect,
        scenario=scenario,
        engine=options.engine,
        tlog_dir=options.tlog_dir,
        link_timeout_s=options.link_timeout_s,
        camera_seed=options.seed,
        signing=options.signing,
        http=options.http,
        gcs_out=options.gcs_out,
        **extra,
    )


def _attach_page(service: GuidanceService, http: WebSettings | None) -> None:
    """``--http``: the live page for ``service``, on its page port (``shell/ports.py``):
    the service starts it once its link is open and stops it after the hand-back."""
    if http is not None:
        from gcs_guidance.shell.web import WebServer

        service.web = WebServer(http, service)


#: Snapshots kept for the plot (it draws 4): when full, every other one goes and the period
#: doubles, so a long flight keeps evenly spread ones in bounded memory (~11 KiB each).
MAX_SNAPSHOTS = 32
#: Avoidance transitions whose plan the report keeps (the first ones).
MAX_TRANSITION_PLANS = 1000


class _FrameRecorder:
    """The service's ``on_frame``: the plan at each avoidance transition (for the report)
    and a snapshot of the map every ``period_s`` of vehicle time while avoiding (the plot),
    both bounded (``MAX_SNAPSHOTS``, ``MAX_TRANSITION_PLANS``)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.service: GuidanceService | None = None
        self.snapshots: list[tuple[FrameResult, tuple[Any, ...], tuple[float, float, float]]] = []
        # The smoothed plan (NED) in force at each avoidance transition.
        self.transition_plans: list[list[Any]] = []
        self._last_snap_s = -math.inf

    def on_frame(self, res: FrameResult) -> None:
        service = self.service
        assert service is not None
        for ev in res.events:
            if len(self.transition_plans) >= MAX_TRANSITION_PLANS:
                break
            path = [[round(v, 2) for v in p] for p in np.asarray(res.path_ned).tolist()]
            self.transition_plans.append([round(ev.time_s, 2), ev.new, path])
        if service.engine.state != "monitor" and (
            res.pose.time_s - self._last_snap_s >= self.period_s
        ):
            self._last_snap_s = res.pose.time_s
            pos = (res.pose.north_m, res.pose.east_m, res.pose.yaw_rad)
            self.snapshots.append((res, service.engine.plan_obstacles, pos))
            if len(self.snapshots) >= MAX_SNAPSHOTS:
                del self.snapshots[1::2]
                self.period_s *= 2.0


def _report(
    options: SimOptions,
    scenario: Scenario,
    service: GuidanceService,
    frames: _FrameRecorder,
    *,
    reached: bool,
    collided_with: list[str],
    collisions: int,
    min_clearance_m: float,
    sim_time_s: float,
    wall_time_s: float,
    since_s: float = -math.inf,
    until_s: float = math.inf,
) -> dict[str, Any]:
    """The ``sim`` report (schema in the README); ``since_s`` and ``until_s``: vehicle
    times between which the service's trajectory counts (ArduPlane: from the scenario's
    start, not its take-off; a fleet's vehicle: up to its own goal, not the fleet's end)."""
    rows = [row for row in service.stats.trajectory if since_s <= row[0] <= until_s]
    traj = np.array(rows) if rows else np.zeros((0, 4))
    path_len = float(np.hypot(*np.diff(traj[:, 1:3], axis=0).T).sum()) if len(traj) > 1 else 0.0
    wall = wall_time_s
    return {
        "scenario": scenario.name,
        "command": options.engine.command,
        "pacing": options.pacing,
        "command_delay_s": options.effective_command_delay_s,
        "seed": options.seed,
        "reached_goal": reached,
        "collisions": collisions,
        "min_clearance_m": round(min_clearance_m, 2) if math.isfinite(min_clearance_m) else None,
        "path_length_m": round(path_len, 1),
        "sim_time_s": round(sim_time_s, 2),
        "wall_time_s": round(wall, 2),
        "realtime_factor": round(sim_time_s / wall, 1) if wall > 0 else None,
        # "frame_ms": one camera frame's handling, the virtual camera's render included;
        # "engine_ms": the engine alone (perception through the decision), the figure the
        # MQTT plan and the live view's polar message carry under the same name.
        "frame_ms": summarize_ms(service.stats.frame_ms),
        "engine_ms": summarize_ms(service.stats.engine_ms),
        "command_latency_ms": summarize_ms(service.stats.latency_ms),
        "replans": service.stats.frames,
        "frames_skipped": service.stats.frames_skipped,
        "mode_changes": [[round(t, 2), m] for t, m in service.stats.mode_changes],
        "transitions": [[round(e.time_s, 2), e.new, e.reason] for e in service.stats.transitions],
        "link_events": [[round(t, 2), s] for t, s in service.stats.link_events],
        "roll_commands": service.stats.roll_commands,
        "last_ditch_turns": [
            [round(t, 2), side] for t, side in service.session.engine.reflex_turns
        ],
        "collided_with": collided_with,
        "trajectory": [[round(v, 2) for v in row] for row in traj.tolist()],
        "tlog": str(service.tlog_file) if service.tlog_file else None,
        # What ``gcs-guidance export`` draws on a map: the NED frame's geodetic origin, the
        # obstacles as the service last had them (scenario fields), the mission, and the
        # plan at each transition (the same order as ``transitions``).
        "origin": {
            "lat_deg": scenario.origin.lat_deg,
            "lon_deg": scenario.origin.lon_deg,
            "alt_m": scenario.origin.alt_m,
        },
        "obstacles": service.obstacles_snapshot(),
        "start_ned": [round(float(v), 2) for v in scenario.vehicle.start_ned],
        "waypoints_ned": [[round(float(v), 2) for v in w] for w in scenario.waypoints_ned],
        "transition_plans": frames.transition_plans,
    }


# -- ``--link``: the radio relay's hooks (gcs_guidance.shell.radio) -----------------------------


def _link_bandwidth(link: LinkProfile | None) -> float | None:
    return None if link is None else link.bandwidth_Bps


async def _open_relay(
    options: SimOptions, port: int, clock: VirtualClock | None
) -> RadioRelay | None:
    """The started relay in front of the service's ``port`` (None without ``--link``)."""
    if options.link is None:
        return None
    from gcs_guidance.shell.radio import RadioRelay

    relay = RadioRelay(options.link, options.seed, port, clock=clock, speedup=options.speedup)
    await relay.start()
    return relay


def _sitl_port(relay: RadioRelay | None, service_port: int) -> int:
    """Where the SITL streams to: the relay, or straight to the service."""
    return service_port if relay is None else int(relay.vehicle_port)


def _lockstep_barrier(
    clock: VirtualClock, sitl: SitlEndpoint, service: GuidanceService, relay: RadioRelay | None
) -> LockstepBarrier:
    if relay is None:
        return LockstepBarrier(clock, sitl, service)
    from gcs_guidance.shell.radio import RadioBarrier

    return RadioBarrier(clock, sitl, service, relay)


def _relay_on_sim_time(relay: RadioRelay | None, sitl: SitlEndpoint, lockstep: bool) -> None:
    """Real time: the relay follows the SITL's simulated time, released after each step."""
    if relay is None or lockstep:
        return
    relay.follow_sim_time(lambda: sitl.sim_time_s)
    sitl.on_step(lambda: relay.release_due(sitl.sim_time_s))


def _close_relay(relay: RadioRelay | None) -> None:
    if relay is not None:
        relay.close()


def _link_report(relay: RadioRelay | None) -> dict[str, Any]:
    """The report's ``link`` section (nothing without ``--link``)."""
    return {} if relay is None else {"link": relay.report(after_s=LINK_MEASURE_AFTER_S)}


class _LinkPause:
    """Once the service flies the vehicle, cut the link for ``seconds`` of simulated time and
    count the roll commands the service sent meanwhile once it had declared the link lost
    (checked after every physics step, so the result does not depend on the wall clock)."""

    def __init__(self, sitl: SitlEndpoint, service: GuidanceService, seconds: float) -> None:
        self.sitl, self.service, self.seconds = sitl, service, seconds
        self.t0: float | None = None
        self.saw_lost = False
        self.sent_before = 0
        self.sent_while_lost = 0

    def on_step(self) -> None:
        svc, now = self.service, self.sitl.sim_time_s
        if self.t0 is None:
            if svc.engine.state == "avoiding":
                self.t0 = now
                self.sent_before = svc.stats.roll_commands
                self.sitl.pause_link(self.seconds)
            return
        if now < self.t0 + self.seconds and svc.avoidance_state == "link_lost":
            if not self.saw_lost:
                self.saw_lost = True
                self.sent_before = svc.stats.roll_commands
            self.sent_while_lost = svc.stats.roll_commands - self.sent_before

    @property
    def info(self) -> dict[str, Any] | None:
        if self.t0 is None:
            return None
        return {
            "paused_at_s": self.t0,
            "seconds": self.seconds,
            "saw_link_lost": self.saw_lost,
            "roll_commands_while_lost": self.sent_while_lost,
        }


def write_plot(result: SimResult, path: Path) -> None:
    """Fig. 5-like overview (obstacles with their ids, mission path, flown path with its mode
    changes, start, goal) and Fig. 4-like body-frame panels at a few moments of the
    avoidance, numbered on the overview; the legends sit outside the maps."""
    import matplotlib.pyplot as plt

    fig = build_figure(result)
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: Polygon vertices of a cylinder on the overview.
_CIRCLE_VERTICES = 48


def build_figure(result: SimResult) -> Any:
    """The matplotlib Figure of ``write_plot`` (Agg backend), for saving or inspecting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gcs_guidance.core.plot import draw_map, draw_overview, polar_legend_handles
    from virtual_obstacles.solids import Box

    snaps = result.snapshots
    picks = (
        [snaps[int(i)] for i in np.linspace(0, len(snaps) - 1, min(4, len(snaps)))] if snaps else []
    )
    pcols = max(1, (len(picks) + 1) // 2)
    fig = plt.figure(figsize=(6.5 + 3.6 * pcols, 8.2), layout="constrained")
    subfigs: Any = fig.subfigures(1, 2, width_ratios=[6.5, 3.6 * pcols], wspace=0.02)
    left, right = subfigs[0], subfigs[1]
    ax = left.subplots()
    scen = result.scenario
    world = result.service.world  # the obstacles as the service last had them
    footprints = []
    for ob in world.obstacles:
        if isinstance(ob, Box):
            ring = np.asarray(ob.corners_ne(), dtype=float)
        else:
            a = np.linspace(0.0, 2.0 * np.pi, _CIRCLE_VERTICES, endpoint=False)
            ring = np.column_stack(
                [
                    ob.center_ne[0] + ob.radius_m * np.cos(a),
                    ob.center_ne[1] + ob.radius_m * np.sin(a),
                ]
            )
        footprints.append((ob.id, ring))
    route = np.array([scen.vehicle.start_ned, *scen.waypoints_ned], dtype=float)[:, :2]
    traj = np.array(result.report["trajectory"], dtype=float).reshape(-1, 4)
    moments = [(pos[0], pos[1], str(k + 1)) for k, (_r, _o, pos) in enumerate(picks)]
    draw_overview(
        ax,
        footprints,
        route,
        traj,
        [(float(t), str(m)) for t, m in result.report["mode_changes"]],
        moments,
    )
    r = result.report
    outcome = "reached" if r["reached_goal"] else "NOT reached"
    ax.set_title(
        f"{r['scenario']} ({r['command']}): goal {outcome},"
        f" {r['collisions']} collisions, min clearance {r['min_clearance_m']} m",
        fontsize=9,
    )
    geo = result.service.engine.geometry
    if picks:
        axes = np.atleast_1d(right.subplots(2, pcols, squeeze=False)).ravel()
        for k, (res, obstacles, _pos) in enumerate(picks):
            sub = axes[k]
            draw_map(
                sub,
                geo,
                res.plan,
                obstacles,
                view_radius_m=200.0,
                title=f"({k + 1}) t = {res.pose.time_s:.0f} s",
            )
            sub.title.set_fontsize(9)
            sub.tick_params(labelsize=6)
            sub.xaxis.label.set_fontsize(7)
            sub.yaxis.label.set_fontsize(7)
        for sub in axes[len(picks) :]:
            sub.set_visible(False)
        right.legend(
            handles=polar_legend_handles(),
            loc="outside lower center",
            ncol=4,
            fontsize=7,
            frameon=False,
        )
    return fig


def print_summary(report: dict[str, Any], out: Callable[[str], None] = print) -> None:
    out(summary_line(report))


def summary_line(report: dict[str, Any]) -> str:
    """A one-vehicle ``sim`` report in one line."""
    p = report["frame_ms"]
    return (
        f"{report['scenario']} [{report['command']}]: reached_goal={report['reached_goal']} "
        f"collisions={report['collisions']} min_clearance={report['min_clearance_m']} m "
        f"path={report['path_length_m']} m sim={report['sim_time_s']} s "
        f"wall={report['wall_time_s']} s ({report.get('realtime_factor')}x real time,"
        f" {report.get('pacing', 'realtime')}) frame median {p['median']} ms p99 {p['p99']} ms"
    )
