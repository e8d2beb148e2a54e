"""The asyncio endpoint: real sockets around the sans-I/O vehicle, paced by a simulated clock.

Usage from asyncio code (tests, the ``sim`` command)::

    async with SitlEndpoint(SitlConfig(scenario="flight-test", outs=("udp:127.0.0.1:14550",),
                                       speedup=10)) as sitl:
        await sitl.wait_sim_time(60.0)
        print(sitl.vehicle_state.pos_ned, sitl.stats.collisions)

Simulated time advances in fixed physics steps; step ``k`` is due at wall time
``start + k * dt / speedup`` (``speedup=math.inf``: as fast as possible). Messages that arrive
are handled at once, at the current simulated time, or ``uplink_delay_s`` of simulated time
later.

Lockstep: given a ``settle`` coroutine function, the endpoint ignores the wall clock and
awaits ``settle(sim_time_s)`` after every physics step; the next step comes only once it
returns. Whoever drives the simulation (``gcs-guidance sim``) makes ``settle`` return when its
side has handled everything the step sent, so the flight no longer depends on how fast the
machine is. The vehicle knows nothing of what ``settle`` waits for.

A fleet (``SitlConfig(vehicles=N)``, ``gcs-sitl --vehicles N``): N vehicles in one process,
sysids ``sysid`` .. ``sysid + N - 1``, each with its own autopilot, mission and
``VehicleProtocol``, on the same links, as behind a router (MAVProxy, mavlink-router) in front
of N autopilots: every vehicle's telemetry goes out on every link, with its own system id and
sequence numbers, and each message received goes to the vehicle its ``target_system`` names
(0 or no target: every vehicle). All step together on one simulated clock, so lockstep
(``settle``) and pacing work as for one; ``gcs-guidance sim`` wires one vehicle only.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import logging
import math
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from mavsign import Rejection, SigningKeyError, SigningSession
from sitl.core.autopilot import Autopilot, Collision, Mode
from sitl.core.params import Parameters
from sitl.core.setup import DEFAULT_VEHICLE_SPACING_M, SimSetup, fleet_setups, load_setup
from sitl.errors import SitlConfigError
from sitl.protocol.codec import CodecCounters, LinkCodec, Message
from sitl.protocol.vehicle import Outbound, VehicleProtocol
from sitl.shell.links import LinkSpec, Sender, Transports, parse_connection

log = logging.getLogger(__name__)

#: Physics steps run back to back before the loop is given a chance to do I/O.
_MAX_BATCH = 50
#: When the wall clock runs this far (s) ahead of what the simulation could keep up with,
#: the clock is re-anchored instead of trying to catch up.
_MAX_LAG_S = 0.5


@dataclass(frozen=True)
class SitlConfig:
    """How to run the SITL. Validated at construction (SitlConfigError names the field).

    - ``scenario``: virtual_obstacles scenario name or TOML path (None: default setup);
      ``setup`` overrides it with a ready SimSetup (for tests).
    - ``outs``: connection strings to send to (``udp:HOST:PORT`` = udpout), ``master``: one
      more to listen on (``tcpin:0.0.0.0:5760``, ``udpin:...``); port 0 picks a free port
      (see ``SitlEndpoint.local_addresses``).
    - ``speedup``: simulated seconds per wall second (``math.inf``: as fast as possible).
    - ``params``: initial parameter values by name; ``duration_s``: stop after this much
      simulated time (``run_sitl`` returns); ``physics_hz``: fixed step rate.
    - ``signing_key``: the 32-byte MAVLink 2 key (``mavsign.load_key_file``); with one, every
      packet sent is signed and only validly signed ones are obeyed, RADIO_STATUS and RADIO
      excepted, as ArduPilot does; ``signing_timestamp_file`` persists the timestamp (None:
      the wall clock alone). With a fleet, every vehicle's packets are signed.
    - ``vehicles``: how many vehicles fly (sysids ``sysid`` upwards, all <= 255); vehicle k
      starts, and flies its mission, ``k * vehicle_spacing_m`` metres to the right of the
      scenario's first leg (``sitl.core.setup.fleet_setups``); its gust seed is ``seed + k``.
    """

    scenario: str | None = None
    outs: tuple[str, ...] = ()
    master: str | None = None
    speedup: float = 1.0
    sysid: int = 1
    compid: int = 1
    physics_hz: float = 50.0
    seed: int = 0
    params: Mapping[str, float] = field(default_factory=dict)
    duration_s: float | None = None
    setup: SimSetup | None = None
    #: Simulated seconds between a packet's arrival and its handling: the command delay of a
    #: ground station on a radio link, in vehicle time (0: handled on arrival).
    uplink_delay_s: float = 0.0
    signing_key: bytes | None = field(default=None, repr=False)
    signing_timestamp_file: Path | None = None
    vehicles: int = 1
    vehicle_spacing_m: float = DEFAULT_VEHICLE_SPACING_M

    def __post_init__(self) -> None:
        if isinstance(self.outs, str):
            raise SitlConfigError("outs: a tuple of connection strings, not one string")
        if not self.speedup > 0.0:
            raise SitlConfigError(f"speedup: must be > 0, got {self.speedup}")
        if not 1 <= self.sysid <= 255:
            raise SitlConfigError(f"sysid: must be 1..255, got {self.sysid}")
        if self.vehicles < 1:
            raise SitlConfigError(f"vehicles: must be at least 1, got {self.vehicles}")
        if self.sysid + self.vehicles - 1 > 255:
            raise SitlConfigError(
                f"vehicles: {self.vehicles} vehicles from sysid {self.sysid} need sysids up to"
                f" {self.sysid + self.vehicles - 1}; MAVLink system ids end at 255"
            )
        if not (math.isfinite(self.vehicle_spacing_m) and self.vehicle_spacing_m >= 0.0):
            raise SitlConfigError(
                f"vehicle_spacing_m: must be a finite number >= 0, got {self.vehicle_spacing_m}"
            )
        if not 1 <= self.compid <= 255:
            raise SitlConfigError(f"compid: must be 1..255, got {self.compid}")
        if not 1.0 <= self.physics_hz <= 1000.0:
            raise SitlConfigError(f"physics_hz: must be 1..1000, got {self.physics_hz}")
        if self.duration_s is not None and not self.duration_s >= 0.0:
            raise SitlConfigError(f"duration_s: must be >= 0, got {self.duration_s}")
        if not 0.0 <= self.uplink_delay_s <= 10.0:
            raise SitlConfigError(f"uplink_delay_s: must be 0..10 s, got {self.uplink_delay_s}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise SitlConfigError(f"signing_key: must be 32 bytes, got {len(self.signing_key)}")
        self.connection_specs()  # raises on a bad connection string
        try:
            Parameters(self.params)
        except ValueError as err:
            raise SitlConfigError(f"params: {err}") from err

    @property
    def sysids(self) -> tuple[int, ...]:
        """The system id of each vehicle, in order."""
        return tuple(range(self.sysid, self.sysid + self.vehicles))

    def connection_specs(self) -> list[LinkSpec]:
        """The parsed ``outs`` then ``master``."""
        specs = [parse_connection(text, option="--out") for text in self.outs]
        if self.master is not None:
            specs.append(parse_connection(self.master, option="--master"))
        return specs


@dataclass(frozen=True)
class SitlStats:
    """Traffic and collision counters (a snapshot)."""

    packets_in: int
    packets_out: int
    bytes_in: int
    bytes_out: int
    bad_data: int
    unknown_messages: int
    other_target: int
    from_self: int
    ignored: int
    paused_dropped: int
    collisions: tuple[Collision, ...]
    links: int
    #: Packets refused by signing (also in ``bad_data``): unsigned, wrongly signed, replayed.
    signing_rejected: int = 0
    #: ``collisions`` with the sysid of the vehicle that hit (a fleet's summary names it).
    fleet_collisions: tuple[tuple[int, Collision], ...] = ()

    @property
    def dropped(self) -> int:
        """Everything received and thrown away: bad data, unknown ids, other targets, paused."""
        return (
            self.bad_data
            + self.unknown_messages
            + self.other_target
            + self.from_self
            + self.paused_dropped
        )


@dataclass(frozen=True)
class TrueState:
    """True state of the simulated vehicle (a snapshot). NED metres from home, radians, m/s."""

    time_s: float
    pos_ned: tuple[float, float, float]
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    airspeed_mps: float
    groundspeed_mps: float
    heading_rad: float
    course_rad: float
    roll_rad: float
    pitch_rad: float
    climb_mps: float
    mode: Mode
    armed: bool
    mission_current: int
    mission_count: int
    mission_complete: bool
    roll_target_active: bool
    failsafe_active: bool


@dataclass(frozen=True)
class FleetVehicle:
    """One vehicle of the endpoint: its system id, its core and its protocol state."""

    sysid: int
    autopilot: Autopilot
    protocol: VehicleProtocol


@dataclass(slots=True)
class _Link:
    link_id: int
    spec: LinkSpec
    sender: Sender
    codec: LinkCodec
    datagram: bool
    active: bool


def _true_state(ap: Autopilot) -> TrueState:
    """A snapshot of one vehicle's truth."""
    m = ap.model
    lat, lon, alt = ap.origin.ned_to_geodetic(*m.pos_ned)
    return TrueState(
        time_s=ap.time_s,
        pos_ned=m.pos_ned,
        lat_deg=lat,
        lon_deg=lon,
        alt_amsl_m=alt,
        airspeed_mps=m.airspeed_mps,
        groundspeed_mps=m.groundspeed_mps,
        heading_rad=m.heading_rad,
        course_rad=m.course_rad,
        roll_rad=m.roll_rad,
        pitch_rad=m.pitch_rad,
        climb_mps=m.climb_mps,
        mode=ap.mode,
        armed=ap.armed,
        mission_current=ap.mission_current,
        mission_count=len(ap.mission),
        mission_complete=ap.mission_complete,
        roll_target_active=ap.roll_target_active,
        failsafe_active=ap.failsafe_active,
    )


class SitlEndpoint:
    """A running SITL vehicle on real sockets; an async context manager.

    Test hooks: ``pause_link(seconds)`` simulates link loss (no bytes in or out for that much
    *simulated* time), ``wait_sim_time``/``wait_for`` wait on the simulation, ``autopilot`` and
    ``protocol`` expose the core (of the first vehicle; ``vehicles`` holds every one).
    """

    def __init__(
        self,
        config: SitlConfig,
        settle: Callable[[float], Awaitable[None]] | None = None,
    ) -> None:
        self.config = config
        self._settle = settle
        setup = config.setup if config.setup is not None else load_setup(config.scenario)
        setups = fleet_setups(setup, config.vehicles, config.vehicle_spacing_m)
        members = []
        for k, (sysid, own_setup) in enumerate(zip(config.sysids, setups, strict=True)):
            ap = Autopilot(
                own_setup,
                Parameters(config.params),
                dt_s=1.0 / config.physics_hz,
                seed=config.seed + k,
            )
            members.append(FleetVehicle(sysid, ap, VehicleProtocol(ap, sysid, config.compid)))
        self.vehicles: tuple[FleetVehicle, ...] = tuple(members)
        self._by_sysid = {v.sysid: v for v in self.vehicles}
        self.autopilot = self.vehicles[0].autopilot
        self.protocol = self.vehicles[0].protocol
        self._counters = CodecCounters()
        self._links: dict[int, _Link] = {}
        self._next_link = 0
        self._bytes_in = 0
        self._paused_dropped = 0
        self._pauses: dict[str | None, float] = {}
        self._transports = Transports(self._open_link, self._receive, self._close_link)
        self._task: asyncio.Task[None] | None = None
        self._done: asyncio.Event | None = None
        self._step_hooks: list[Callable[[], None]] = []
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []
        self._bytes_sent = 0
        # Packets received but not yet due (uplink delay): (due time, order, link, message).
        self._delayed: list[tuple[float, int, int, Message]] = []
        self._delayed_seq = 0
        self.signing: SigningSession | None = None
        self._signing_task: asyncio.Task[None] | None = None
        self._rejections: list[Rejection] = []
        if config.signing_key is not None:
            try:
                self.signing = SigningSession(
                    config.signing_key,
                    now_unix_s=time.time(),
                    timestamp_file=config.signing_timestamp_file,
                    on_reject=self._rejections.append,
                )
            except SigningKeyError as err:
                raise SitlConfigError(str(err)) from None

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Open every connection and start the simulation."""
        self._done = asyncio.Event()
        try:
            for spec in self.config.connection_specs():
                await self._transports.open(spec)
        except BaseException:
            await self._transports.close()
            raise
        for v in self.vehicles:
            self._dispatch(v.protocol.poll(v.autopilot.time_s), v.sysid)
        self._task = asyncio.create_task(self._run(), name="sitl-physics")
        if self.signing is not None:
            self._signing_task = asyncio.create_task(self._signing_loop(), name="sitl-signing")

    async def stop(self) -> None:
        """Stop the simulation and close every socket."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._signing_task is not None:
            self._signing_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._signing_task
            self._signing_task = None
        await self._transports.close()
        if self.signing is not None:
            self.signing.close()

    async def _signing_loop(self) -> None:
        """Keep the signing timestamps at the wall clock and persist them (ArduPilot does it
        on GPS time); wall time, whatever the speedup."""
        assert self.signing is not None
        while True:
            await asyncio.sleep(1.0)
            self.signing.tick(time.time())

    async def __aenter__(self) -> SitlEndpoint:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    async def wait_done(self) -> None:
        """Return when ``duration_s`` of simulated time has run (never without one)."""
        assert self._done is not None, "start() first"
        await self._done.wait()

    # -- test hooks and views ----------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        return self.autopilot.time_s

    @property
    def bytes_received(self) -> int:
        """Bytes read from every socket so far (dropped ones included)."""
        return self._bytes_in

    @property
    def bytes_sent(self) -> int:
        """Bytes handed to the sockets so far (the lockstep driver compares both counts)."""
        return self._bytes_sent

    @property
    def tcp_connections(self) -> int:
        """TCP connections open now (closed ones are forgotten)."""
        return self._transports.tcp_connections

    @property
    def local_addresses(self) -> dict[str, tuple[str, int]]:
        """Bound local (host, port) of each connection string (udpout: its source port)."""
        return dict(self._transports.local_addresses)

    def pause_link(self, seconds: float, link: str | None = None) -> None:
        """Simulate link loss: drop all bytes in and out for ``seconds`` of simulated time.

        ``link`` is one of the configured connection strings (None: every link).
        """
        self._pauses[link] = self.autopilot.time_s + seconds

    def resume_link(self, link: str | None = None) -> None:
        """End a ``pause_link`` early."""
        self._pauses.pop(link, None)

    def _paused(self, link: _Link) -> bool:
        if not self._pauses:
            return False
        now = self.autopilot.time_s
        return now < self._pauses.get(None, -1.0) or now < self._pauses.get(link.spec.text, -1.0)

    @property
    def stats(self) -> SitlStats:
        """Totals of every vehicle; a refusal by signing, which every vehicle of a fleet
        hears, is counted once."""
        c = self._counters
        counters = [v.protocol.counters for v in self.vehicles]
        hits = sorted(
            ((v.sysid, hit) for v in self.vehicles for hit in v.autopilot.collisions),
            key=lambda pair: pair[1].time_s,
        )
        return SitlStats(
            packets_in=c.messages_in,
            packets_out=c.messages_out,
            bytes_in=self._bytes_in,
            bytes_out=c.bytes_out,
            bad_data=c.bad_data,
            unknown_messages=c.unknown,
            other_target=sum(p.other_target for p in counters),
            from_self=sum(p.from_self for p in counters),
            ignored=sum(p.ignored for p in counters),
            paused_dropped=self._paused_dropped,
            collisions=tuple(hit for _, hit in hits),
            links=sum(1 for link in self._links.values() if link.active),
            signing_rejected=self.protocol.counters.signing_rejected,
            fleet_collisions=tuple(hits),
        )

    @property
    def vehicle_state(self) -> TrueState:
        """True state of the first vehicle (``vehicle_states``: of each)."""
        return _true_state(self.autopilot)

    @property
    def vehicle_states(self) -> dict[int, TrueState]:
        """True state of every vehicle, by sysid."""
        return {v.sysid: _true_state(v.autopilot) for v in self.vehicles}

    def on_step(self, hook: Callable[[], None]) -> None:
        """Call ``hook()`` after every physics step (e.g. to record the true trajectory)."""
        self._step_hooks.append(hook)

    async def wait_sim_time(self, time_s: float, timeout_s: float = 60.0) -> None:
        """Wait until simulated time reaches ``time_s`` (TimeoutError after ``timeout_s`` wall)."""
        await self.wait_for(lambda: self.autopilot.time_s >= time_s, timeout_s)

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float = 60.0) -> None:
        """Wait until ``predicate()`` holds, checked now and after every physics step, so the
        waiter resumes at a definite simulated time (TimeoutError after ``timeout_s`` wall)."""
        if predicate():
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        entry = (predicate, fut)
        self._waiters.append(entry)
        try:
            async with asyncio.timeout(timeout_s):
                await fut
        finally:
            with contextlib.suppress(ValueError):
                self._waiters.remove(entry)

    def _check_waiters(self) -> None:
        for predicate, fut in list(self._waiters):
            if fut.done():
                continue
            try:
                ok = predicate()
            except Exception as err:  # the waiter sees its own predicate's error
                fut.set_exception(err)
                continue
            if ok:
                fut.set_result(None)

    # -- links -------------------------------------------------------------------------------

    def _open_link(self, sender: Sender, spec: LinkSpec) -> int:
        link_id = self._next_link
        self._next_link += 1
        codec = LinkCodec(self.config.sysid, self.config.compid, self._counters)
        if self.signing is not None:
            self.signing.attach(codec.mav, link_id)
        datagram = spec.kind in ("udpout", "udpin")
        # A listening UDP socket learns a peer from its first packet: stream to it only once
        # that packet turns out to be MAVLink.
        active = spec.kind != "udpin"
        self._links[link_id] = _Link(link_id, spec, sender, codec, datagram, active)
        if active:
            for v in self.vehicles:
                v.protocol.add_link(link_id, self.autopilot.time_s)
        log.info("link %d open: %s", link_id, sender.describe)
        return link_id

    def _close_link(self, link_id: int) -> None:
        link = self._links.pop(link_id, None)
        if link is not None:
            if self.signing is not None:
                self.signing.detach(link_id)
            for v in self.vehicles:
                v.protocol.remove_link(link_id)
            log.info("link %d closed: %s", link_id, link.sender.describe)

    def _receive(self, link_id: int, data: bytes) -> None:
        link = self._links.get(link_id)
        if link is None:
            return
        self._bytes_in += len(data)
        if self._paused(link):
            self._paused_dropped += 1
            return
        msgs = link.codec.parse(data, datagram=link.datagram)
        if self._rejections:
            first, n = self._rejections[0], len(self._rejections)
            self._rejections.clear()
            # Whom a refused packet was for is not known (its bytes are not trusted): every
            # vehicle on the link announces it, as each autopilot behind a router would.
            for v in self.vehicles:
                self._dispatch(v.protocol.signing_rejected(first.kind, first.msg_name, n), v.sysid)
        if not msgs:
            return
        now = self.autopilot.time_s
        if not link.active:
            link.active = True
            for v in self.vehicles:
                v.protocol.add_link(link_id, now)
        delay = self.config.uplink_delay_s
        if delay > 0.0:
            for msg in msgs:
                self._delayed_seq += 1
                heapq.heappush(self._delayed, (now + delay, self._delayed_seq, link_id, msg))
            return
        for msg in msgs:
            self._deliver(link_id, msg, now)

    def _deliver(self, link_id: int, msg: Message, now: float) -> None:
        """Hand ``msg`` to the vehicle its ``target_system`` names (0 or none: every one), as a
        router does; a message for a system not here goes to the first vehicle, which counts
        it as for another target."""
        if len(self.vehicles) == 1:
            recipients: tuple[FleetVehicle, ...] = self.vehicles
        else:
            target = getattr(msg, "target_system", 0)
            if target == 0:
                recipients = self.vehicles
            else:
                one = self._by_sysid.get(target)
                recipients = (one if one is not None else self.vehicles[0],)
        for v in recipients:
            out = v.protocol.handle(link_id, msg, now)
            if out:
                self._dispatch(out, v.sysid)

    def _handle_due(self) -> None:
        """Handle the delayed packets whose time has come, in arrival order."""
        now = self.autopilot.time_s
        while self._delayed and self._delayed[0][0] <= now + 1e-9:
            _, _, link_id, msg = heapq.heappop(self._delayed)
            if link_id not in self._links:
                continue
            self._deliver(link_id, msg, now)

    def _dispatch(self, out: list[Outbound], sysid: int) -> None:
        """Send what vehicle ``sysid`` emitted."""
        links = self._links
        # The first vehicle sends with ``_send(link, msg)``, the call that tests hook
        # (tests/integration/hostile.py rewrites what the vehicle sends through it).
        other: tuple[int, ...] = () if sysid == self.config.sysid else (sysid,)
        for link_id, msg in out:
            if link_id is None:
                for link in links.values():
                    if link.active:
                        self._send(link, msg, *other)
            else:
                one = links.get(link_id)
                if one is not None:
                    self._send(one, msg, *other)

    def _send(self, link: _Link, msg: Message, sysid: int | None = None) -> None:
        """Pack ``msg`` from vehicle ``sysid`` (None: the first) and send it on ``link``."""
        if self._pauses and self._paused(link):
            self._paused_dropped += 1
            return
        codec = link.codec
        data = codec.pack(msg) if sysid is None else codec.pack_as(msg, sysid)
        if link.sender.send(data):
            self._bytes_sent += len(data)

    # -- simulation loop ---------------------------------------------------------------------

    def _step(self) -> None:
        for v in self.vehicles:
            v.autopilot.step()
        if self._delayed:
            self._handle_due()
        for v in self.vehicles:
            out = v.protocol.poll(v.autopilot.time_s)
            if out:
                self._dispatch(out, v.sysid)
        for hook in self._step_hooks:
            hook()
        if self._waiters:
            self._check_waiters()

    async def _run_lockstep(self, settle: Callable[[float], Awaitable[None]]) -> None:
        ap = self.autopilot
        end = self.config.duration_s
        await settle(ap.time_s)  # what start() sent is handled before the first step
        while end is None or ap.time_s < end - 1e-9:
            self._step()
            await settle(ap.time_s)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        ap = self.autopilot
        dt = ap.dt_s
        speed = self.config.speedup
        end = self.config.duration_s
        anchor_wall, anchor_sim = loop.time(), ap.time_s
        try:
            if self._settle is not None:
                await self._run_lockstep(self._settle)
                return
            while end is None or ap.time_s < end - 1e-9:
                if math.isinf(speed):
                    n = _MAX_BATCH
                else:
                    lag_s = anchor_sim + (loop.time() - anchor_wall) * speed - ap.time_s
                    n = int(lag_s / dt + 1e-9)
                    if n <= 0:
                        wait = (ap.time_s + dt - anchor_sim) / speed - (loop.time() - anchor_wall)
                        await asyncio.sleep(max(wait, 0.0))
                        continue
                    if lag_s / speed > _MAX_LAG_S:
                        log.warning("simulation %.2f s behind the wall clock: skipping", lag_s)
                        anchor_wall, anchor_sim = loop.time(), ap.time_s
                        n = 1
                if end is not None:
                    n = min(n, max(1, round((end - ap.time_s) / dt)))
                for _ in range(min(n, _MAX_BATCH)):
                    self._step()
                if n >= _MAX_BATCH:
                    await asyncio.sleep(0)
        finally:
            if self._done is not None:
                self._done.set()


async def run_sitl(config: SitlConfig, stop: asyncio.Event | None = None) -> SitlStats:
    """Run a SITL until ``stop`` is set or ``config.duration_s`` has run; returns its stats."""
    async with SitlEndpoint(config) as sitl:
        waits: list[asyncio.Future[object]] = [asyncio.ensure_future(sitl.wait_done())]
        if stop is not None:
            waits.append(asyncio.ensure_future(stop.wait()))
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        return sitl.stats
