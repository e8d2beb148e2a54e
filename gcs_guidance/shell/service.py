"""The guidance service: the asyncio adapter that runs one vehicle's ``GuidanceSession``.

The decisions are the session's (``shell.guidance_session``, sans I/O); this module does
the I/O around it:

    link bytes -> parsers (one per tcpin peer) -> tlog -> session.receive(msg, now)
    session outputs -> the vehicle link (and --gcs-out), the bus listeners, the status file
    FrameDue -> the virtual camera renders -> session.plan (timed: engine_ms)
             -> session.frame_done -> outputs
    timers -> session.poll(now) at the session's next deadline, not on a fixed tick

Guidance intervals follow vehicle time (``time_boot_ms``), so an accelerated SITL is flown
correctly; link health, command retries and every other timer read the service's ``Clock``
(``shell.clock``): the system clock in ``run``, a virtual clock that the SITL steps in the
lockstep ``sim``. ``time.perf_counter`` is read only to measure (engine_ms, frame_ms,
latency_ms), never to decide.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gcs_guidance.core.engine import AvoidanceEngine, EngineConfig, FrameResult, Telemetry
from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import CodecStats, MavCodec, MavMessage, mavlink
from gcs_guidance.protocol.limits import ModeRequestLimiter
from gcs_guidance.protocol.link_health import LinkHealth
from gcs_guidance.protocol.vehicle import VehicleView
from gcs_guidance.shell.bus import BusListener
from gcs_guidance.shell.clock import Clock, SystemClock
from gcs_guidance.shell.guidance_session import (
    BusEvent,
    BusPublish,
    FrameDue,
    GuidanceSession,
    RollIssued,
    SessionConfig,
    StatusChanged,
    ToOperator,
    ToVehicle,
)
from gcs_guidance.shell.links import (
    Link,
    LinkEvent,
    LinkEventKind,
    log_link_event,
    open_link,
    parse_connection_spec,
)
from gcs_guidance.shell.parsers import PeerParsers
from gcs_guidance.shell.ports import LivePage
from gcs_guidance.shell.session import RequestDispatcher
from gcs_guidance.shell.signing import SigningOptions
from gcs_guidance.shell.stats import ServiceStats
from gcs_guidance.shell.tlog import TlogWriter, tlog_path
from mavcommon.connection import LinkKind
from mavsign import ACCEPT_UNSIGNED_IDS, Rejection, SigningKeyError, SigningSession
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.scenario import Scenario
from virtual_obstacles.world import World

if TYPE_CHECKING:
    from gcs_guidance.shell.web import WebSettings

log = logging.getLogger("gcs_guidance.service")


@dataclass(frozen=True)
class ServiceConfig:
    """How to run the service. ``connect``: pymavlink/MAVProxy connection string.
    ``link_timeout_s``: vehicle heartbeat silence (wall s) that means the link is lost.
    ``roll_rate_hz``: roll commands per second of vehicle time while avoiding."""

    connect: str
    scenario: Scenario
    engine: EngineConfig = field(default_factory=EngineConfig)
    target_system: int | None = None
    sysid: int = 255
    compid: int = 190
    tlog_dir: Path | None = None
    link_timeout_s: float = 3.0
    roll_rate_hz: float = 20.0
    camera_seed: int | None = None
    # None: no live page. Whoever composes the service (``run``, ``sim``) builds the page
    # from it and attaches it (``GuidanceService.web``).
    http: WebSettings | None = None
    # JSON snapshot of ``state_snapshot()`` rewritten every second (for health checks).
    status_file: Path | None = None
    #: MAVLink 2 signing (None: packets go out unsigned and anything is accepted).
    signing: SigningOptions | None = None
    # The operator's own ground station (``--gcs-out``): a read-only mirror of the vehicle
    # link plus the service's operator messages (see ``GuidanceService._send_operator``).
    gcs_out: str | None = None
    #: Capacity of the vehicle link, bytes/s each way (a SiK radio at 57600 baud: about
    #: 5700); the telemetry rates asked for are fitted to it
    #: (``gcs_guidance.protocol.streams.fit_rates_to_link``). None: no limit assumed.
    link_bandwidth_Bps: float | None = None

    def session_config(self, *, signed: bool = False) -> SessionConfig:
        """What the sans-I/O session takes of this configuration; ``signed``: the link signs."""
        cam = self.scenario.camera
        return SessionConfig(
            engine=self.engine,
            target_system=self.target_system,
            sysid=self.sysid,
            compid=self.compid,
            link_timeout_s=self.link_timeout_s,
            roll_rate_hz=self.roll_rate_hz,
            frame_period_s=1.0 / cam.rate_hz,
            link_bandwidth_Bps=self.link_bandwidth_Bps,
            signed=signed or self.signing is not None,
        )


class GuidanceService:
    """One vehicle's guidance; ``await service.run(stop)`` until ``stop`` is set. The
    decisions are ``self.session``'s; its parts (``engine``, ``vehicle_view``, ``stats``,
    ``world`` ...) are reachable here too."""

    def __init__(
        self,
        config: ServiceConfig,
        on_frame: Callable[[FrameResult], None] | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.config = config
        self.clock: Clock = clock if clock is not None else SystemClock()
        scen = config.scenario
        cam_cfg = scen.camera
        if config.camera_seed is not None:
            cam_cfg = replace(cam_cfg, seed=config.camera_seed)
        self.camera = VirtualCamera(cam_cfg)
        fov = FieldOfView(cam_cfg.fov_rad[0] / 2, cam_cfg.max_range_m)
        self.session = GuidanceSession(config.session_config(), scen.origin, scen.world, fov)
        # Packs everything sent, and parses what a datagram or single-stream link receives.
        self.codec = MavCodec(config.sysid, config.compid)
        self.signing = signing_session(config.signing)
        if self.signing is not None:
            self.signing.attach(self.codec.mav, 0)
        self.parsers = PeerParsers(
            self.codec, lambda: MavCodec(config.sysid, config.compid), signing=self.signing
        )
        self.on_frame = on_frame
        self.tlog: TlogWriter | None = None
        self.tlog_file: Path | None = None
        self._link: Link | None = None
        self._gcs_link: Link | None = None
        self._gcs_codec: MavCodec | None = None
        self._gcs_heard = False
        self._rx_wall_s = 0.0
        # The telemetry of the latest camera frame due in the read ``take_messages`` is
        # handling, planned once the whole read is handled (``_carry_out``).
        self._due_frame: Telemetry | None = None
        # The timer loop (``_timer_loop``): when its status file is next due, when it last
        # ran and when it next wakes (service clock), and the event that wakes it early.
        self._next_status_s = 0.0
        self._timer_pass_s = -math.inf
        self._timer_due_s = math.inf
        self._timer_wake: asyncio.Event | None = None
        # Set by every datagram or stream chunk while the exit hand-back waits for AUTO.
        self._data_seen: asyncio.Event | None = None
        # The bus port (``shell/bus.py``): adapters such as the MQTT bridge add themselves.
        self.listeners: list[BusListener] = []
        # Called after each camera frame (the live page draws the polar map from it).
        self.frame_listeners: list[Callable[[FrameResult], None]] = []
        # The live page's port (``shell/ports.py``): a ``gcs_guidance.shell.web.WebServer``
        # that the composer attached, started and stopped in ``_serve``; None: no page.
        self.web: LivePage | None = None

    # -- the session's parts, as the service's ------------------------------------------------
    @property
    def engine(self) -> AvoidanceEngine:
        """The avoidance engine (``core.engine.AvoidanceEngine``)."""
        return self.session.engine

    @property
    def stats(self) -> ServiceStats:
        return self.session.stats

    @property
    def world(self) -> World:
        """The virtual obstacles as the service has them now (injections change them)."""
        return self.session.world

    @world.setter
    def world(self, world: World) -> None:
        self.session.world = world

    @property
    def origin(self) -> Origin:
        return self.session.origin

    @property
    def vehicle_view(self) -> VehicleView:
        return self.session.vehicle_view

    @property
    def health(self) -> LinkHealth:
        return self.session.health

    @property
    def commands(self) -> cmds.PendingCommands:
        return self.session.commands

    @property
    def dispatcher(self) -> RequestDispatcher:
        return self.session.dispatcher

    @property
    def mission_ready(self) -> bool:
        return self.session.mission_ready

    @property
    def last_frame(self) -> FrameResult | None:
        return self.session.last_frame

    @property
    def bad_telemetry(self) -> int:
        return self.session.bad_telemetry

    @property
    def target_system(self) -> int | None:
        """The configured vehicle system id, None: the first vehicle heard."""
        return self.config.target_system

    @property
    def mode_limiter(self) -> ModeRequestLimiter:
        """The limit on mode requests (``dispatcher.mode_limiter``)."""
        return self.session.dispatcher.mode_limiter

    @property
    def vehicle_sysid(self) -> int | None:
        """The system id of the tracked vehicle, None before its first heartbeat."""
        return self.session.vehicle_view.sysid

    def telemetry(self) -> Telemetry | None:
        """The engine's view of the vehicle now (``GuidanceSession.telemetry``)."""
        return self.session.telemetry()

    @property
    def link(self) -> Link | None:
        """The open MAVLink transport (None before ``run`` opens it and after it closes)."""
        return self._link

    @property
    def link_ok(self) -> bool:
        return self.session.link_ok

    @property
    def avoidance_state(self) -> str:
        return self.session.avoidance_state

    # -- the bus (MQTT or anything else) -----------------------------------------------------
    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        """Tell every listener; a failing listener never disturbs guidance."""
        for listener in list(self.listeners):
            try:
                listener(kind, payload)
            except Exception:
                log.exception("listener failed on %s", kind)

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        return self.session.obstacles_snapshot()

    def bus_event(self, event_type: str, **fields: Any) -> None:
        """Publish an event on the bus (for adapters, e.g. a refused command)."""
        self.session.bus_event(event_type, **fields)
        self._carry_out()

    def apply_injection_payload(self, payload: bytes | str, op_hint: str | None = None) -> bool:
        """Apply an injection message (``GuidanceSession.inject``); answered on the bus."""
        try:
            return self.session.inject(payload, op_hint)
        finally:
            self._carry_out()

    def apply_control_payload(self, payload: bytes | str) -> bool:
        """Apply a control message ``{"avoidance": "on" | "off"}`` (``GuidanceSession.control``)."""
        try:
            return self.session.control(payload)
        finally:
            self._carry_out()

    def set_avoidance(self, enabled: bool) -> None:
        self.session.set_avoidance(enabled)
        self._carry_out()

    def state_snapshot(self) -> dict[str, Any]:
        """The vehicle as the service sees it (degrees at this edge)."""
        return self.session.state_snapshot(self.clock.wall())

    # -- carrying out what the session decided ------------------------------------------------
    def _carry_out(self) -> None:
        """Carry out the session's outputs, in order."""
        for out in self.session.take_outputs():
            if isinstance(out, ToVehicle):
                self._send(out.msg)
            elif isinstance(out, ToOperator):
                self._send_operator(out.msg)
            elif isinstance(out, BusEvent):
                self._emit(
                    "events",
                    {
                        "type": out.type,
                        "time_boot_s": out.time_boot_s,
                        "wall_s": self.clock.wall(),
                        **out.fields,
                    },
                )
            elif isinstance(out, BusPublish):
                self._emit(out.kind, out.payload)
            elif isinstance(out, StatusChanged):
                self._write_status()
            elif isinstance(out, RollIssued):
                self.stats.latency_ms.append((time.perf_counter() - self._rx_wall_s) * 1e3)
            elif isinstance(out, FrameDue):
                # Only ``session.receive`` says a frame is due, so only inside
                # ``take_messages``, which plans the one held here after the read. A service
                # that fell behind finds several frames' telemetry in one read (a TCP stream,
                # most of all). Planning each of them, inside this one callback, would hold
                # the event loop for as long as the backlog, and the bus's keepalive, the
                # timers and the next read would starve while the backlog grew. Only the
                # latest frame of a read is planned: a camera that cannot keep up drops
                # frames too. A datagram holds one message, so a service that keeps up (a
                # lockstep sim) plans every frame.
                if self._due_frame is not None:
                    self.stats.frames_skipped += 1
                self._due_frame = out.tel

    def _tlog_us(self) -> int:
        """Timestamp of a tlog record (us) on the service's clock (simulated in lockstep)."""
        return int(self.clock.wall() * 1e6)

    def _send(self, msg: MavMessage) -> None:
        data = self.codec.encode(msg)
        if self.tlog is not None:
            self.tlog.write(data, self._tlog_us())
        if self._link is not None:
            self._link.send(data)

    #: Component id of the service's operator messages on ``--gcs-out``: they carry the
    #: vehicle's system id, as a companion computer's would.
    GCS_OUT_COMPID = mavlink.MAV_COMP_ID_OBSTACLE_AVOIDANCE

    def _send_operator(self, msg: MavMessage) -> None:
        """An operator message (STATUSTEXT, ADSB_VEHICLE, OBSTACLE_DISTANCE): on the vehicle
        link from the service's own ids, and on ``--gcs-out`` from the vehicle's system id
        and component 196 (MAV_COMP_ID_OBSTACLE_AVOIDANCE). Ground stations attach messages
        to a vehicle by system id: MAVProxy passes only its target system's messages to its
        console and modules (adsb, proximity), and draws OBSTACLE_DISTANCE around the
        position of the system that sent it."""
        self._send(msg)
        sysid = self.vehicle_sysid
        if self._gcs_link is None or sysid is None:
            return
        if self._gcs_codec is None or self._gcs_codec.src_system != sysid:
            self._gcs_codec = MavCodec(sysid, self.GCS_OUT_COMPID)
        self._gcs_link.send(self._gcs_codec.encode(msg))

    def _frame(self, tel: Telemetry) -> None:
        """A camera frame: render what the camera sees, plan, carry out, tell listeners."""
        t0 = time.perf_counter()
        depth = self.camera.render(
            self.world,
            tel.pos_ned,
            tel.roll_rad,
            tel.pitch_rad,
            tel.yaw_rad,
            tel.airspeed_mps,
            tel.time_s,
            pan_rad=self.session.engine.camera_pan_rad(tel),
        )
        t_engine = time.perf_counter()
        result = self.session.plan(tel, depth)
        engine_ms = (time.perf_counter() - t_engine) * 1e3  # perception through smoothing
        try:
            self.session.frame_done(
                result, tel, engine_ms, self.clock.now(), publish_plan=bool(self.listeners)
            )
        finally:
            self._carry_out()
        self.stats.engine_ms.append(engine_ms)
        self.stats.frame_ms.append((time.perf_counter() - t0) * 1e3)
        for frame_listener in list(self.frame_listeners):
            try:
                frame_listener(result)
            except Exception:
                log.exception("frame listener failed")
        if self.on_frame is not None:
            self.on_frame(result)

    # -- receiving ---------------------------------------------------------------------------
    def _on_gcs_data(self, data: bytes, peer: str) -> None:
        """Bytes from the ground station on ``--gcs-out``: dropped. Passing them on would
        mix two ground stations under one system id (255 is QGroundControl's and MAVProxy's
        default too), and the vehicle's answers to either would reach both."""
        if not self._gcs_heard:
            self._gcs_heard = True
            log.info(
                "--gcs-out: %s is sending; the link is read-only, nothing from it reaches the"
                " vehicle (share the vehicle link through a router to command it)",
                peer,
            )

    @property
    def rx_stats_by_peer(self) -> dict[str, CodecStats]:
        """Receive counters (messages, bad packets, skipped bytes) of each connected client
        of a ``tcpin`` link, by peer (``host:port``); empty for other links, whose one
        parser's counters are ``codec.stats``."""
        return self.parsers.by_peer

    @property
    def closed_peers_rx(self) -> CodecStats:
        """Receive counters of the ``tcpin`` clients that have disconnected, summed."""
        return self.parsers.closed

    def _on_link_event(self, event: LinkEvent) -> None:
        log_link_event(event)
        if event.kind is LinkEventKind.DISCONNECTED and event.peer is not None:
            self.parsers.forget(event.peer)

    def _on_data(self, data: bytes, peer: str) -> None:
        rx_s = time.perf_counter()
        if self._gcs_link is not None:
            self._gcs_link.send(data)  # the vehicle's own packets, unchanged, for --gcs-out
        self.take_messages(self.parsers.for_peer(peer).feed(data), rx_s)

    def take_messages(self, msgs: Iterable[MavMessage], rx_s: float) -> None:
        """Handle messages parsed from the vehicle link: ``_on_data``'s, or the fleet's
        (``shell.fleet``), which parses the shared link and hands each vehicle its own.
        ``rx_s``: ``time.perf_counter()`` when their bytes arrived, where the
        telemetry-to-command latency starts."""
        self._rx_wall_s = rx_s
        for msg in msgs:
            try:
                self._on_message(msg)
            except Exception:  # the loop must survive anything a vehicle sends
                log.exception("error handling %s", msg.get_type())
        tel, self._due_frame = self._due_frame, None
        if tel is not None:
            try:
                self._frame(tel)
            except Exception:
                log.exception("error planning the frame at t=%.2f s", tel.time_s)
        self._rearm_timers()
        if self._data_seen is not None:
            self._data_seen.set()

    def _on_message(self, msg: MavMessage) -> None:
        """One message: logged, handed to the session, its outputs carried out (also those
        before a defect in the session, which then propagates)."""
        if self.tlog is not None:
            self.tlog.write(bytes(msg.get_msgbuf()), self._tlog_us())
        try:
            self.session.receive(msg, self.clock.now())
        finally:
            self._carry_out()

    # -- timers ------------------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        while True:
            self._send(cmds.gcs_heartbeat())
            await self.clock.sleep(1.0)

    def _write_status(self) -> None:
        path = self.config.status_file
        if path is None:
            return
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.state_snapshot()), encoding="utf-8")
            tmp.replace(path)  # atomic: a reader never sees half a file
        except OSError as err:
            log.warning("cannot write status file %s: %s", path, err)

    #: Longest sleep of the timer pass while signing: the signing timestamps are raised to
    #: the wall clock on each pass (``SigningSession.tick``).
    SIGNING_TICK_S = 1.0
    #: Shortest sleep of the timer pass (s): a deadline that a pass could not clear (none
    #: should) must not spin the event loop.
    MIN_TIMER_SLEEP_S = 0.001

    def next_deadline_s(self) -> float:
        """When the timer pass (``_poll_once``) next has work, on the service's clock: the
        session's next deadline (``GuidanceSession.next_deadline_s``), the status file and
        the signing tick; inf when only a message can bring work."""
        due = [self.session.next_deadline_s()]
        if self.config.status_file is not None:
            due.append(self._next_status_s)
        if self.signing is not None:
            due.append(self._timer_pass_s + self.SIGNING_TICK_S)
        return min(due)

    async def _timer_loop(self) -> None:
        """One timer pass at each next deadline (``next_deadline_s``), not on a fixed tick;
        a message that brings a deadline forward wakes the loop early (``_on_data``)."""
        wake = self._timer_wake = asyncio.Event()
        while True:
            try:
                self._timer_pass_s = self.clock.now()
                self._next_status_s = self._poll_once(self._next_status_s)
            except Exception:  # timers must outlive any bad state a message left behind
                log.exception("error in the timer loop")
            self._timer_due_s = self.next_deadline_s()
            wake.clear()
            await self._sleep_or_wake(wake, self._timer_due_s)

    async def _sleep_or_wake(self, wake: asyncio.Event, due_s: float) -> None:
        """Until ``due_s`` on the service's clock (inf: no deadline) or ``wake`` is set,
        whichever comes first."""
        delay_s = max(due_s - self.clock.now(), self.MIN_TIMER_SLEEP_S)
        waiter = asyncio.ensure_future(wake.wait())
        sleeper = None if math.isinf(delay_s) else asyncio.ensure_future(self.clock.sleep(delay_s))
        try:
            await asyncio.wait(
                [f for f in (waiter, sleeper) if f is not None],
                return_when=asyncio.FIRST_COMPLETED,
            )
        finally:
            waiter.cancel()
            if sleeper is not None:
                sleeper.cancel()

    def _rearm_timers(self) -> None:
        """Wake the timer loop when what was just handled brought a deadline forward."""
        if self._timer_wake is not None and self.next_deadline_s() < self._timer_due_s:
            self._timer_wake.set()

    def _poll_once(self, next_status: float) -> float:
        """One pass of the wall-clock timers; returns when the status file is next due."""
        now = self.clock.now()
        if now >= next_status:
            next_status = now + 1.0
            self._write_status()
        if self.signing is not None:
            self.signing.tick(time.time())
        try:
            self.session.poll(now)
        finally:
            self._carry_out()
        return next_status

    # -- lifecycle ---------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set; then hand the vehicle back and close the log."""
        self.open_tlog()
        try:
            if self.config.gcs_out is not None:
                self._gcs_link = open_link(
                    gcs_out_connection(self.config.gcs_out), on_data=self._on_gcs_data
                )
                await self._gcs_link.start()
                log.info("operator ground station: %s", self.config.gcs_out)
            spec = parse_connection_spec(self.config.connect)
            self.parsers.per_peer = spec.kind is LinkKind.TCPIN
            async with open_link(spec, on_data=self._on_data, on_event=self._on_link_event) as link:
                await self._serve(link, stop, heartbeat=True)
        finally:
            await self._close()

    def attach(self, link: Link, codec: MavCodec, *, signed: bool = False) -> None:
        """Send through ``link`` with ``codec`` from now on: the fleet's shared link and
        codec (one stream of sequence numbers and signatures from our system id), attached
        before its first message is handed over, so that what answers it is not lost.
        ``signed``: the codec signs (telemetry rates are fitted with the signature's bytes)."""
        self.codec = codec
        self._link = link
        self.session.signed = signed or self.signing is not None

    def detach(self) -> None:
        """Stop commanding and sending for good (the fleet, when this vehicle's guidance
        failed: its packets may still arrive, and must not start anything)."""
        self.session.stop()
        self._link = None

    async def run_on(self, link: Link, stop: asyncio.Event) -> None:
        """As ``run``, on a link that someone else opened and reads (the fleet,
        ``shell.fleet``): its messages come in through ``take_messages``, and its owner sends
        the wall-clock GCS heartbeat. A tlog already opened (``open_tlog``) is kept."""
        if self.tlog is None:
            self.open_tlog()
        try:
            await self._serve(link, stop, heartbeat=False)
        finally:
            await self._close()

    def open_tlog(self) -> None:
        if self.config.tlog_dir is None:
            return
        try:
            self.config.tlog_dir.mkdir(parents=True, exist_ok=True)
            self.tlog_file = tlog_path(self.config.tlog_dir, time.time())
            self.tlog = TlogWriter(self.tlog_file)
        except OSError as err:
            raise ConfigError(f"--tlog {self.config.tlog_dir}: cannot write: {err}") from err

    async def _serve(self, link: Link, stop: asyncio.Event, *, heartbeat: bool) -> None:
        self._link = link
        if self.web is not None:  # first: a port in use fails at once
            await self.web.start()
        # The heartbeat's task first, as before the fleet: at one instant of a lockstep
        # flight, the order in which tasks wake decides the order of the bytes sent.
        tasks = [asyncio.create_task(self._heartbeat_loop())] if heartbeat else []
        tasks.append(asyncio.create_task(self._timer_loop()))
        try:
            await stop.wait()
        finally:
            # The engine is no longer fed: it would otherwise take the vehicle back
            # (GUIDED) right after the hand-back's AUTO.
            self.session.stop()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self._hand_back_on_exit()
            if self.web is not None:
                await self.web.stop()  # after the hand-back, so the page sees it
        self._link = None

    async def _close(self) -> None:
        if self._gcs_link is not None:
            await self._gcs_link.close()
            self._gcs_link = None
        if self.tlog is not None:
            self.tlog.close()
        if self.signing is not None:
            self.signing.close()
            log_signing_counts(self.signing)

    async def _hand_back_on_exit(self) -> None:
        """If we took the vehicle, give it back to AUTO at the right item (best effort):
        ``GuidanceSession.begin_exit``, then its steps at each of its deadlines or when the
        vehicle sends something (its HEARTBEAT in AUTO, an ACK), not on a fixed tick."""
        session = self.session
        try:
            session.begin_exit(self.clock.now())
        finally:
            self._carry_out()
        if not session.exit_pending:
            return
        seen = self._data_seen = asyncio.Event()
        try:
            while True:
                try:
                    session.poll_exit(self.clock.now())
                finally:
                    self._carry_out()
                if not session.exit_pending:
                    break
                seen.clear()
                await self._sleep_or_wake(seen, session.exit_deadline_s())
        finally:
            self._data_seen = None


def signing_session(options: SigningOptions | None) -> SigningSession | None:
    """The signing session of ``--signing-key-file`` (None: unsigned, anything accepted);
    with ``--require-signed``, the first packet it ignores is logged, every one counted."""
    if options is None:
        return None
    said = False

    def on_reject(rejection: Rejection) -> None:
        nonlocal said
        if said:
            return
        said = True
        src = f" from sysid {rejection.src_system}" if rejection.src_system is not None else ""
        log.warning(
            "ignoring %s MAVLink %s%s (--require-signed); further ones are only counted",
            rejection.kind,
            rejection.msg_name,
            src,
        )

    try:
        return SigningSession(
            options.key,
            # Signing timestamps are wall time on both ends, whatever the pacing.
            now_unix_s=time.time(),
            timestamp_file=options.timestamp_file,
            accept_unsigned=ACCEPT_UNSIGNED_IDS if options.require_signed else None,
            on_reject=on_reject,
        )
    except SigningKeyError as err:
        raise ConfigError(f"--signing-timestamp-file {err}") from None


def log_signing_counts(signing: SigningSession) -> None:
    """At exit: how many packets ``--require-signed`` ignored, if any."""
    counts = signing.counts
    if counts.rejected:
        log.warning(
            "signing: ignored %d packets (%d unsigned, %d bad signature, %d replay)",
            counts.rejected,
            counts.unsigned_rejected,
            counts.bad_signature,
            counts.replayed,
        )


def gcs_out_connection(text: str) -> str:
    """The connection string of ``--gcs-out``: as MAVProxy's ``--out``, ``udp:HOST:PORT``
    sends to HOST:PORT (``udpout:``); ``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:`` and serial
    ports as everywhere else. Raises ConfigError for a bad string."""
    from gcs_guidance.shell.links import parse_connection_spec

    s = text.strip()
    if s.lower().startswith("udp:"):
        s = "udpout:" + s[4:]
    return parse_connection_spec(s).canonical
