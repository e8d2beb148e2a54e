"""The guidance service: a MAVLink ground station that flies the avoidance engine.

Wiring (all I/O here; the decisions are in ``core.engine``, ``protocol`` and
``shell.session``):

    link bytes -> MavCodec -> VehicleView / LinkHealth / MissionDownloader / PendingCommands
    GLOBAL_POSITION_INT (vehicle time) -> virtual camera at the camera rate -> engine.on_frame
                                       -> engine.on_telemetry (roll commands, >= 10 Hz)
    engine requests -> session.RequestDispatcher (mode-request limit, hand-back) -> actions
                    -> PendingCommands (ACKed ones) / link

Guidance intervals follow vehicle time (``time_boot_ms``), so an accelerated SITL is flown
correctly; link health, command retries and every other timer read the service's ``Clock``
(``shell.clock``): the system clock in ``run``, a virtual clock that the SITL steps in the
lockstep ``sim``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, overload

import numpy as np

from gcs_guidance.core.engine import (
    AvoidanceEngine,
    EngineConfig,
    FrameResult,
    Request,
    RollCommand,
    Telemetry,
    Transition,
    Waypoint,
)
from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.errors import ConfigError, InvalidInputError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import CodecStats, MavCodec, mavlink
from gcs_guidance.protocol.limits import HoldOff, ModeRequestLimiter, accept_mission
from gcs_guidance.protocol.link_health import LinkHealth, LinkState
from gcs_guidance.protocol.mission import MissionDownloader
from gcs_guidance.protocol.oa_db import OaDbItem, OaDbPublisher, obstacle_distance
from gcs_guidance.protocol.streams import (
    StreamEvent,
    StreamGranted,
    StreamNotGranted,
    StreamRateNegotiator,
    StreamStep,
    fit_rates_to_link,
    message_name,
)
from gcs_guidance.protocol.vehicle import (
    ModeChanged,
    SampleDropped,
    StatusTextReceived,
    VehicleFound,
    VehicleRebooted,
    VehicleView,
)
from gcs_guidance.shell.bus import BusListener
from gcs_guidance.shell.clock import Clock, SystemClock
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
from gcs_guidance.shell.session import (
    Action,
    CancelRepositions,
    ControlRejected,
    HandBackIdle,
    RequestDispatcher,
    Send,
    Submit,
    back_in_auto,
    injection_obstacle_id,
    is_item_result,
    mission_waypoints,
    parse_control,
    parse_topic_injection,
    payload_digest,
    takeoff_seqs,
    telemetry_from_state,
)
from gcs_guidance.shell.signing import SigningOptions
from gcs_guidance.shell.tlog import TlogWriter, tlog_path
from mavcommon.connection import LinkKind
from mavsign import ACCEPT_UNSIGNED_IDS, Rejection, SigningKeyError, SigningSession
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.injection import apply_injection
from virtual_obstacles.scenario import Scenario
from virtual_obstacles.solids import Box, obstacle_to_fields
from virtual_obstacles.world import World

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
    # gcs_guidance.shell.web.WebSettings; None: no live page. Whoever composes the service
    # (``run``, ``sim``) builds the page from it and attaches it (``GuidanceService.web``).
    http: Any = None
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


class Samples(Sequence[float]):
    """The latest ``capacity`` values of a timing series (a ring of float64, 8 bytes a
    value): a service that runs for days keeps a bounded window, not every value it ever
    measured. ``total`` counts every value appended."""

    def __init__(self, capacity: int = 1 << 17) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._buf = np.empty(capacity, dtype=np.float64)
        self.total = 0

    def append(self, value: float) -> None:
        self._buf[self.total % self._buf.size] = value
        self.total += 1

    def __len__(self) -> int:
        return min(self.total, self._buf.size)

    def values(self) -> np.ndarray:
        """The values held, oldest first (a copy)."""
        n, cap = len(self), self._buf.size
        if self.total <= cap:
            return self._buf[:n].copy()
        start = self.total % cap
        return np.concatenate([self._buf[start:], self._buf[:start]])

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        return self.values() if dtype is None else self.values().astype(dtype)

    @overload
    def __getitem__(self, index: int) -> float: ...
    @overload
    def __getitem__(self, index: slice) -> list[float]: ...
    def __getitem__(self, index: int | slice) -> float | list[float]:
        if isinstance(index, slice):
            return [float(v) for v in self.values()[index]]
        n = len(self)
        if not -n <= index < n:
            raise IndexError("Samples index out of range")
        first = self.total - n  # the oldest value held
        return float(self._buf[(first + index % n) % self._buf.size])

    def __iter__(self) -> Iterator[float]:
        return iter(self.values().tolist())


Row = tuple[float, float, float, float]


class Track(Sequence[Row]):
    """The flown track, ``(t_s, north_m, east_m, down_m)`` rows (float64, 32 bytes a row),
    sampled every ``period_s`` of vehicle time. Bounded by decimation: once ``capacity``
    rows are held, every other row is dropped and the period doubles, so the whole flight
    stays in the track, at 10 Hz for the first 3.6 hours (the default capacity), 5 Hz up to
    7.3 h, and so on, in at most 4 MiB."""

    def __init__(self, period_s: float = 0.1, capacity: int = 1 << 17) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.period_s = period_s
        self._rows = np.empty((capacity, 4), dtype=np.float64)
        self._n = 0
        self._last_s = -math.inf

    def offer(self, t_s: float, pos_ned: tuple[float, float, float]) -> bool:
        """Record the position at ``t_s`` when a period has passed since the last row (or
        time went back: a reboot); True when recorded."""
        if t_s - self._last_s < self.period_s and t_s >= self._last_s:
            return False
        if self._n == self._rows.shape[0]:
            # Keep the first row and every other one after it: whole-flight coverage.
            kept = self._rows[: self._n : 2]
            self._n = kept.shape[0]
            self._rows[: self._n] = kept.copy()
            self.period_s *= 2.0
        self._rows[self._n] = (t_s, *pos_ned)
        self._n += 1
        self._last_s = t_s
        return True

    def __len__(self) -> int:
        return self._n

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        rows = self._rows[: self._n].copy()
        return rows if dtype is None else rows.astype(dtype)

    @overload
    def __getitem__(self, index: int) -> Row: ...
    @overload
    def __getitem__(self, index: slice) -> list[Row]: ...
    def __getitem__(self, index: int | slice) -> Row | list[Row]:
        if isinstance(index, slice):
            return [self._row(i) for i in range(self._n)[index]]
        if not -self._n <= index < self._n:
            raise IndexError("Track index out of range")
        return self._row(index % self._n)

    def _row(self, i: int) -> Row:
        t, n, e, d = self._rows[i].tolist()
        return (t, n, e, d)

    def __iter__(self) -> Iterator[Row]:
        yield from ((t, n, e, d) for t, n, e, d in self._rows[: self._n].tolist())


#: Events kept in each of the service's histories (transitions, modes, link): the latest
#: ones, so a vehicle that flips modes for days cannot grow them without bound.
MAX_HISTORY = 10_000


def _history() -> deque[Any]:
    return deque(maxlen=MAX_HISTORY)


@dataclass
class ServiceStats:
    """What the service measured and decided, bounded for a service that runs for days:
    the timing series keep their latest values (``Samples``), the track decimates
    (``Track``), the event histories keep their latest ``MAX_HISTORY``."""

    frames: int = 0
    engine_ms: Samples = field(default_factory=Samples)  # perception to decision
    frame_ms: Samples = field(default_factory=Samples)  # a camera frame: render + engine
    latency_ms: Samples = field(default_factory=Samples)
    roll_commands: int = 0
    commands_refused: int = 0
    #: Telemetry rates the vehicle granted, by message name (Hz).
    stream_rates_hz: dict[str, float] = field(default_factory=dict)
    transitions: deque[Transition] = field(default_factory=_history)
    mode_changes: deque[tuple[float, str]] = field(default_factory=_history)
    link_events: deque[tuple[float, str]] = field(default_factory=_history)
    trajectory: Track = field(default_factory=Track)


class GuidanceService:
    """One vehicle's guidance; ``await service.run(stop)`` until ``stop`` is set."""

    def __init__(
        self,
        config: ServiceConfig,
        on_frame: Callable[[FrameResult], None] | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.config = config
        self.clock: Clock = clock if clock is not None else SystemClock()
        scen = config.scenario
        self.origin = scen.origin
        self.world: World = scen.world
        cam_cfg = scen.camera
        if config.camera_seed is not None:
            cam_cfg = replace(cam_cfg, seed=config.camera_seed)
        self.camera = VirtualCamera(cam_cfg)
        self.frame_period_s = 1.0 / cam_cfg.rate_hz
        fov = FieldOfView(cam_cfg.fov_rad[0] / 2, cam_cfg.max_range_m)
        self.engine = AvoidanceEngine((), config.engine, fov)
        # Packs everything sent, and parses what a datagram or single-stream link receives.
        self.codec = MavCodec(config.sysid, config.compid)
        self.signing = signing_session(config.signing)
        if self.signing is not None:
            self.signing.attach(self.codec.mav, 0)
        self.parsers = PeerParsers(
            self.codec, lambda: MavCodec(config.sysid, config.compid), signing=self.signing
        )
        self.vehicle_view = VehicleView(target_system=config.target_system)
        self.health = LinkHealth(timeout_s=config.link_timeout_s)
        self.commands = cmds.PendingCommands(src_system=config.sysid, src_component=config.compid)
        self.mission_dl: MissionDownloader | None = None
        # Telemetry rates: one negotiation per vehicle boot (SCHED_LOOP_RATE may change
        # across a reboot, and ArduPilot forgets requested rates).
        self.streams: StreamRateNegotiator | None = None
        self.mission_ready = False
        self.stats = ServiceStats()
        self.on_frame = on_frame
        self.tlog: TlogWriter | None = None
        self.tlog_file: Path | None = None
        self._link: Link | None = None
        self._gcs_link: Link | None = None
        self._gcs_codec: MavCodec | None = None
        self._gcs_heard = False
        self._next_frame_s = -math.inf
        self._next_roll_s = -math.inf
        self._last_hb_vehicle_s = -math.inf
        self.bad_telemetry = 0
        self._vehicle_heartbeats = 0  # from the tracked vehicle, since the start
        self._signed_link = False  # a fleet's shared codec signs (``attach``)
        # The exit hand-back's vehicle while it runs, and the heartbeat count when its last
        # command was settled (``_note_exit_answer``).
        self._exit_target: tuple[int, int] | None = None
        self._exit_settled_at: int | None = None
        # What the engine's requests become on the wire, within a few mode requests per
        # 10 s whatever the vehicle sends, and the hand-back to AUTO (``shell.session``).
        self.dispatcher = RequestDispatcher(self.origin)
        # One round of stream and mission re-requests per 10 s after reboots
        # (``protocol.limits``; service clock).
        self.rerequest = HoldOff(10.0)
        # Set when shutdown begins: from then on only the hand-back commands the vehicle.
        self._stopping = False
        # The virtual obstacles on the ground station's map (ADSB_VEHICLE "OA_DB").
        self.oa_db = OaDbPublisher()
        self._oa_db_items: tuple[World, dict[str, OaDbItem]] | None = None
        self._next_obstacle_distance_s = -math.inf
        self._mission_retry_s = math.inf
        self._rx_wall_s = 0.0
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
        self._last_plan_key: tuple[object, ...] | None = None
        self.last_frame: FrameResult | None = None
        # Called after each camera frame (the live page draws the polar map from it).
        self.frame_listeners: list[Callable[[FrameResult], None]] = []
        # The live page's port (``shell/ports.py``): a ``gcs_guidance.shell.web.WebServer``
        # that the composer attached, started and stopped in ``_serve``; None: no page.
        self.web: LivePage | None = None

    # -- the bus (MQTT or anything else) -----------------------------------------------------
    @property
    def target_system(self) -> int | None:
        """The configured vehicle system id, None: the first vehicle heard."""
        return self.config.target_system

    @property
    def mode_limiter(self) -> ModeRequestLimiter:
        """The limit on mode requests (``dispatcher.mode_limiter``)."""
        return self.dispatcher.mode_limiter

    @property
    def vehicle_sysid(self) -> int | None:
        """The system id of the tracked vehicle, None before its first heartbeat."""
        return self.vehicle_view.sysid

    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        """Tell every listener; a failing listener never disturbs guidance."""
        for listener in list(self.listeners):
            try:
                listener(kind, payload)
            except Exception:
                log.exception("listener failed on %s", kind)

    def _event(self, event_type: str, **fields: Any) -> None:
        st = self.vehicle_view.state
        t = st.time_boot_s if st is not None else None
        self._emit(
            "events", {"type": event_type, "time_boot_s": t, "wall_s": self.clock.wall(), **fields}
        )

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        return [obstacle_to_fields(o) for o in self.world.obstacles]

    def bus_event(self, event_type: str, **fields: Any) -> None:
        """Publish an event on the bus (for adapters, e.g. a refused command)."""
        self._event(event_type, **fields)

    def apply_injection_payload(self, payload: bytes | str, op_hint: str | None = None) -> bool:
        """Apply an injection message (JSON); the result is published as an event. A bad
        message changes nothing. ``op_hint`` is the operation the topic implies: a message
        without ``op`` takes it, and one with another op is rejected, except that ``move``
        is accepted where ``add`` is expected (the add topic adds or moves). Both events
        carry ``digest`` (``payload_digest(payload)``) so a sender can match its answer."""
        obstacle_id: str | None = None
        digest = payload_digest(payload)
        try:
            injection = parse_topic_injection(payload, op_hint)
            obstacle_id = injection_obstacle_id(injection)
            tel = self.telemetry()
            pos = tel.pos_ned if tel is not None else None
            new = apply_injection(self.world.obstacles, injection, pos)
        except InjectionError as err:
            log.warning("injection rejected (%s): %s", err.obstacle_id, err.reason)
            self._event("injection_rejected", id=err.obstacle_id, reason=err.reason, digest=digest)
            return False
        except Exception as err:  # a message must never take the service down
            log.exception("injection failed")
            self._event(
                "injection_rejected", id=obstacle_id, reason=f"internal error: {err}", digest=digest
            )
            return False
        self.world = World(new)
        log.info("injection applied: %s %s", injection.op, obstacle_id or "")
        self._event(
            "injection_applied", op=injection.op, id=obstacle_id, obstacles=len(new), digest=digest
        )
        self._emit("obstacles", {"obstacles": self.obstacles_snapshot()})
        return True

    def apply_control_payload(self, payload: bytes | str) -> bool:
        """Apply a control message ``{"avoidance": "on" | "off"}``; answered with a
        ``control_applied`` or ``control_rejected`` event (with the reason)."""
        request = parse_control(payload)
        if isinstance(request, ControlRejected):
            return self._reject_control(request.reason)
        self.set_avoidance(request.avoidance_enabled)
        self._event("control_applied", avoidance=request.avoidance)
        return True

    def _reject_control(self, reason: str) -> bool:
        log.warning("control message rejected: %s", reason)
        self._event("control_rejected", reason=reason)
        return False

    def set_avoidance(self, enabled: bool) -> None:
        cfg = self.engine.config
        if cfg.avoidance_enabled != enabled:
            self.engine.config = replace(cfg, avoidance_enabled=enabled)
            self._event("avoidance", enabled=enabled)

    def state_snapshot(self) -> dict[str, Any]:
        """The vehicle as the service sees it (degrees at this edge)."""
        st = self.vehicle_view.state
        tel = self.telemetry()
        out: dict[str, Any] = {
            "wall_s": self.clock.wall(),
            "avoidance": self.avoidance_state,
            "link": self.health.state.value,
            "mode": st.mode_name if st is not None else None,
            "armed": st.armed if st is not None else None,
            "mission_seq": st.mission_seq if st is not None else None,
        }
        if tel is not None and st is not None:
            out.update(
                {
                    "time_boot_s": tel.time_s,
                    "pos_ned_m": [round(v, 2) for v in tel.pos_ned],
                    "lat_deg": st.lat_deg,
                    "lon_deg": st.lon_deg,
                    "alt_amsl_m": st.alt_amsl_m,
                    "roll_deg": round(math.degrees(tel.roll_rad), 2),
                    "pitch_deg": round(math.degrees(tel.pitch_rad), 2),
                    "yaw_deg": round(math.degrees(tel.yaw_rad), 2),
                    "airspeed_mps": round(tel.airspeed_mps, 2),
                }
            )
        return out

    # -- status ------------------------------------------------------------------------------
    @property
    def link(self) -> Link | None:
        """The open MAVLink transport (None before ``run`` opens it and after it closes)."""
        return self._link

    @property
    def link_ok(self) -> bool:
        return self.health.state is LinkState.OK

    @property
    def avoidance_state(self) -> str:
        return "link_lost" if self.health.state is LinkState.LINK_LOST else self.engine.state

    # -- sending -----------------------------------------------------------------------------
    def _tlog_us(self) -> int:
        """Timestamp of a tlog record (us) on the service's clock (simulated in lockstep)."""
        return int(self.clock.wall() * 1e6)

    def _send(self, msg: Any) -> None:
        data = self.codec.encode(msg)
        if self.tlog is not None:
            self.tlog.write(data, self._tlog_us())
        if self._link is not None:
            self._link.send(data)

    #: Component id of the service's operator messages on ``--gcs-out``: they carry the
    #: vehicle's system id, as a companion computer's would.
    GCS_OUT_COMPID = mavlink.MAV_COMP_ID_OBSTACLE_AVOIDANCE

    def _send_operator(self, msg: Any) -> None:
        """An operator message (STATUSTEXT, ADSB_VEHICLE, OBSTACLE_DISTANCE): on the vehicle
        link from the service's own ids, and on ``--gcs-out`` from the vehicle's system id
        and component 196 (MAV_COMP_ID_OBSTACLE_AVOIDANCE). Ground stations attach messages
        to a vehicle by system id: MAVProxy passes only its target system's messages to its
        console and modules (adsb, proximity), and draws OBSTACLE_DISTANCE around the
        position of the system that sent it."""
        self._send(msg)
        sysid = self.vehicle_view.sysid
        if self._gcs_link is None or sysid is None:
            return
        if self._gcs_codec is None or self._gcs_codec.src_system != sysid:
            self._gcs_codec = MavCodec(sysid, self.GCS_OUT_COMPID)
        self._gcs_link.send(self._gcs_codec.encode(msg))

    def _submit(self, msg: Any, tag: str, supersede: bool = False) -> None:
        step = self.commands.submit(msg, self.clock.now(), tag=tag, supersede=supersede)
        self._handle_command_step(step)

    def _handle_command_step(self, step: cmds.CommandStep) -> None:
        for m in step.send:
            self._send(m)
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                if ev.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    # A refused rate is part of the negotiation, which logs its outcome.
                    log.debug("%s", ev.describe())
                    if self.streams is not None:
                        self._handle_stream_step(
                            self.streams.on_command_result(ev, self.clock.now())
                        )
                    continue
                if ev.accepted:
                    log.debug("%s", ev.describe())
                else:
                    self.stats.commands_refused += 1
                    log.warning("command %s", ev.describe())
                if is_item_result(ev):
                    self._apply(
                        self.dispatcher.hand_back.on_item_result(
                            ev, self._target(), self.link_ok, self._vehicle_mode()
                        )
                    )
        if step.events:
            self._note_exit_answer()

    def _handle_stream_step(self, step: StreamStep) -> None:
        for m in step.send:
            self._send(m)
        for m in step.submit:
            self._submit(m, "stream rate")
        for ev in step.events:
            self._log_stream_event(ev)

    def _log_stream_event(self, ev: StreamEvent) -> None:
        if isinstance(ev, StreamGranted):
            log.info("telemetry: %s", ev.describe())
            self.stats.stream_rates_hz[ev.name] = ev.rate_hz
        elif isinstance(ev, StreamNotGranted):
            log.warning("telemetry: %s", ev.describe())
        else:
            log.info("telemetry: %s", ev.describe())

    def _target(self) -> tuple[int, int] | None:
        """The tracked vehicle's (system, component), None before its first heartbeat."""
        ts, tc = self.vehicle_view.sysid, self.vehicle_view.compid
        return None if ts is None or tc is None else (ts, tc)

    def _apply(self, actions: list[Action]) -> None:
        """Carry out the session's actions, in order."""
        for action in actions:
            if isinstance(action, Submit):
                self._submit(action.msg, action.tag, supersede=action.supersede)
            elif isinstance(action, Send):
                self._send(action.msg)
            elif isinstance(action, CancelRepositions):
                self._stop_repositioning(*action.target)

    def _stop_repositioning(self, ts: int, tc: int) -> None:
        """Handing back: no DO_REPOSITION retry may follow the AUTO request. ArduPlane
        switches to GUIDED on a DO_REPOSITION in AUTO, so a retry whose first ACK was lost
        on the radio would take the vehicle back from its mission."""
        step = self.commands.cancel(mavlink.MAV_CMD_DO_REPOSITION, ts, tc, self.clock.now())
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                log.debug("handing back: %s", ev.describe())

    def _execute(self, requests: tuple[Request, ...] | list[Request], tel: Telemetry) -> None:
        target = self._target()
        if target is None or not self.link_ok or self._stopping:
            return  # nothing is commanded while the link is down, nor once shutdown began
        self._apply(self.dispatcher.execute(requests, target, tel.time_s, self.clock.now()))
        self.stats.roll_commands += sum(isinstance(c, RollCommand) for c in requests)

    # -- receiving ---------------------------------------------------------------------------
    def _on_gcs_data(self, data: bytes, peer: Any) -> None:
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

    def take_messages(self, msgs: Iterable[Any], rx_s: float) -> None:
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
        self._rearm_timers()
        if self._data_seen is not None:
            self._data_seen.set()

    def _on_message(self, msg: Any) -> None:
        if self.tlog is not None:
            self.tlog.write(bytes(msg.get_msgbuf()), self._tlog_us())
        now = self.clock.now()
        for ev in self.vehicle_view.on_message(msg, now):
            if isinstance(ev, VehicleFound):
                log.info("vehicle found: sysid %d compid %d", ev.sysid, ev.compid)
                self._on_vehicle_found()
            elif isinstance(ev, ModeChanged):
                t = self.vehicle_view.state.time_boot_s if self.vehicle_view.state else 0.0
                self.stats.mode_changes.append((float(t or 0.0), ev.new_mode))
                log.info("vehicle mode %s -> %s", ev.old_mode, ev.new_mode)
                self._event("mode", old=ev.old_mode, new=ev.new_mode)
            elif isinstance(ev, StatusTextReceived):
                log.info("vehicle says: %s", ev.status.text)
            elif isinstance(ev, VehicleRebooted):
                self._on_reboot(ev)
            elif isinstance(ev, SampleDropped):
                self._on_dropped(ev)
        if self.vehicle_view.is_vehicle_heartbeat(msg):
            self._vehicle_heartbeats += 1
            for change in self.health.on_heartbeat(now):
                self._on_link_change(change)
        self._handle_command_step(self.commands.on_message(msg, now))
        if self.streams is not None and msg.get_type() == "PARAM_VALUE":
            self._handle_stream_step(self.streams.on_message(msg, now))
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.on_message(msg, now):
                self._send(m)
            self._check_mission()
        if msg.get_type() == "GLOBAL_POSITION_INT" and self.vehicle_view.found:
            self._on_position()

    def _on_reboot(self, ev: VehicleRebooted) -> None:
        """Vehicle time went back: restart every vehicle-time timer, the streams (ArduPilot
        forgets requested rates) and the mission."""
        log.warning(
            "vehicle rebooted (time %.1f s -> %.1f s): re-requesting streams and mission",
            ev.old_time_boot_s,
            ev.new_time_boot_s,
        )
        self._next_frame_s = self._next_roll_s = -math.inf
        self._last_hb_vehicle_s = -math.inf
        self.engine.reset_timers()
        self._event(
            "vehicle_rebooted",
            old_time_boot_s=ev.old_time_boot_s,
            new_time_boot_s=ev.new_time_boot_s,
        )
        if self.rerequest.request(self.clock.now()):
            self._on_vehicle_found()
        else:
            log.warning("another reboot within 10 s: streams and mission re-requested later")

    def _on_dropped(self, ev: SampleDropped) -> None:
        """An implausible sample was dropped by the vehicle view: log the 1st, 10th, 100th, then
        every 1000th (a hostile vehicle must not flood the log either)."""
        n = ev.count
        if n in (1, 10, 100) or n % 1000 == 0:
            log.warning(
                "dropping implausible telemetry (%d so far): %s (%s)", n, ev.message, ev.reason
            )

    def _on_vehicle_found(self) -> None:
        ts, tc = self.vehicle_view.sysid, self.vehicle_view.compid
        assert ts is not None and tc is not None
        bw = self.config.link_bandwidth_Bps
        if bw is None:
            self.streams = StreamRateNegotiator(ts, tc)
        else:
            wanted = fit_rates_to_link(
                cmds.DEFAULT_TELEMETRY_RATES_HZ,
                bw,
                signed=self.signing is not None or self._signed_link,
            )
            log.info(
                "telemetry fitted to a %.0f B/s link: %s",
                bw,
                ", ".join(f"{message_name(k)} {v:g} Hz" for k, v in wanted.items()),
            )
            self.streams = StreamRateNegotiator(ts, tc, wanted_hz=wanted)
        self._handle_stream_step(self.streams.start(self.clock.now()))
        self._start_mission_download()

    def _start_mission_download(self) -> None:
        ts, tc = self.vehicle_view.sysid, self.vehicle_view.compid
        assert ts is not None and tc is not None
        self.mission_dl = MissionDownloader(ts, tc)
        for m in self.mission_dl.start(self.clock.now()):
            self._send(m)

    def _check_mission(self) -> None:
        dl = self.mission_dl
        if dl is None or not dl.done:
            return
        if not dl.succeeded:
            log.warning("mission download failed: %s; retrying in 2 s", dl.error)
            self._mission_retry_s = self.clock.now() + 2.0
            return
        home_alt_m = dl.home.alt_m if dl.home is not None else self.origin.alt_m
        wps = mission_waypoints(dl.items, self.origin, home_alt_m)
        if not accept_mission(len(wps), len(self.engine.mission), self.engine.state):
            log.warning(
                "vehicle sent a mission without waypoints while %s: keeping the %d known"
                " waypoints; downloading again in 10 s",
                self.engine.state,
                len(self.engine.mission),
            )
            self._mission_retry_s = self.clock.now() + 10.0
            return
        self.engine.set_mission(wps, items=len(dl.items), hold_seqs=takeoff_seqs(dl.items))
        self.mission_ready = True
        log.info("mission downloaded: %d waypoints", len(wps))

    def _on_link_change(self, change: Any) -> None:
        t = self.vehicle_view.state.time_boot_s if self.vehicle_view.state else 0.0
        self.stats.link_events.append((float(t or 0.0), change.new.value))
        self._event(
            "link_lost" if change.new is LinkState.LINK_LOST else "link",
            state=change.new.value,
            reason=change.reason,
        )
        self._write_status()
        if change.new is LinkState.LINK_LOST:
            log.warning("link lost: %s; commanding stopped", change.reason)
            self._handle_command_step(self.commands.cancel_all(self.clock.now()))
            # The operator must learn that nobody commands the vehicle now, and --gcs-out
            # does not depend on the vehicle link. On the vehicle link it costs one packet
            # and may get through: a loss may be one-way, and ArduPilot forwards it to its
            # other links.
            self._send_operator(cmds.statustext(LINK_LOST_TEXT, mavlink.MAV_SEVERITY_WARNING))
        elif change.new is LinkState.OK:
            log.info("link ok: %s", change.reason)

    def telemetry(self) -> Telemetry | None:
        """The engine's view of the vehicle now (``session.telemetry_from_state``); None
        until position and attitude have arrived, or for a non-finite sample (counted)."""
        try:
            return telemetry_from_state(self.vehicle_view.state, self.origin)
        except InvalidInputError as err:
            # A NaN or inf from the vehicle: this sample is dropped, guidance goes on.
            self.bad_telemetry += 1
            if self.bad_telemetry in (1, 10, 100) or self.bad_telemetry % 1000 == 0:
                log.warning("dropping telemetry sample (%d so far): %s", self.bad_telemetry, err)
            return None

    def _on_position(self) -> None:
        tel = self.telemetry()
        if tel is None:
            return
        # A heartbeat every second of *vehicle* time too: against an accelerated SITL the
        # wall-clock heartbeat alone would look like a silent GCS and trip its failsafe.
        if tel.time_s - self._last_hb_vehicle_s >= 1.0 or tel.time_s < self._last_hb_vehicle_s:
            self._last_hb_vehicle_s = tel.time_s
            self._send(cmds.gcs_heartbeat())
        self.stats.trajectory.offer(tel.time_s, tel.pos_ned)
        if not self.mission_ready or not self.link_ok or self._stopping:
            return
        # The roll command goes out first, on the current plan: it is what the autopilot
        # waits for, while a new frame (up to a few ms) only refines the plan.
        if tel.time_s >= self._next_roll_s:
            roll = self.engine.on_telemetry(tel)
            if roll is not None:
                self._next_roll_s = tel.time_s + 1.0 / self.config.roll_rate_hz
                self._execute([roll], tel)
                self.stats.latency_ms.append((time.perf_counter() - self._rx_wall_s) * 1e3)
        if tel.time_s >= self._next_frame_s:
            self._next_frame_s = max(self._next_frame_s + self.frame_period_s, tel.time_s)
            self._frame(tel, time.perf_counter())

    def _frame(self, tel: Telemetry, t0: float) -> None:
        depth = self.camera.render(
            self.world,
            tel.pos_ned,
            tel.roll_rad,
            tel.pitch_rad,
            tel.yaw_rad,
            tel.airspeed_mps,
            tel.time_s,
        )
        t_engine = time.perf_counter()
        result = self.engine.on_frame(tel, depth)
        engine_ms = (time.perf_counter() - t_engine) * 1e3  # perception through smoothing
        for ev in result.events:
            self.stats.transitions.append(ev)
            log.info("avoidance %s -> %s at t=%.1f s: %s", ev.old, ev.new, ev.time_s, ev.reason)
            self._event("avoidance_state", old=ev.old, new=ev.new, reason=ev.reason)
            self._announce(ev)
        self.last_frame = result
        self._publish_plan(result, engine_ms)
        self._execute(result.requests, tel)
        self._publish_oa_db()
        self._publish_obstacle_distance(tel)
        self.stats.frames += 1
        self.stats.engine_ms.append(engine_ms)
        self.stats.frame_ms.append((time.perf_counter() - t0) * 1e3)
        for frame_listener in list(self.frame_listeners):
            try:
                frame_listener(result)
            except Exception:
                log.exception("frame listener failed")
        if self.on_frame is not None:
            self.on_frame(result)

    def _announce(self, ev: Transition) -> None:
        """STATUSTEXT for the operator's own ground station when the service takes or hands
        back control, or stops commanding (ArduPilot forwards it to its other links)."""
        text = transition_text(ev, self.engine.target(), self.engine.handback_seq, self._mode())
        if text is not None and self.link_ok and not self._stopping:
            mav = mavlink
            severity = mav.MAV_SEVERITY_WARNING if ev.new == "avoiding" else mav.MAV_SEVERITY_NOTICE
            self._send_operator(cmds.statustext(text, severity))

    def _publish_oa_db(self) -> None:
        """The virtual obstacles as ArduPilot's object database items (``protocol.oa_db``):
        each as its bounding circle at its top, re-sent on change and every few seconds."""
        if not self.link_ok:
            return
        if self._oa_db_items is None or self._oa_db_items[0] is not self.world:
            items = {}
            for ob in self.world.obstacles:
                radius = 0.5 * math.hypot(*ob.size_m) if isinstance(ob, Box) else ob.radius_m
                lat, lon, alt = self.origin.ned_to_geodetic(*ob.center_ne, -ob.height_m)
                items[ob.id] = OaDbItem(lat, lon, alt, radius)
            self._oa_db_items = (self.world, items)
        for msg in self.oa_db.update(self._oa_db_items[1], self.clock.now()):
            self._send_operator(msg)

    #: OBSTACLE_DISTANCE period (s of vehicle time): 2 Hz of 158 bytes suits a radio link.
    OBSTACLE_DISTANCE_PERIOD_S = 0.5

    def _publish_obstacle_distance(self, tel: Telemetry) -> None:
        """The tracked obstacles (what the polar map is built from) around the vehicle, the
        nearest per 5 degrees, as OBSTACLE_DISTANCE."""
        if not self.link_ok or tel.time_s < self._next_obstacle_distance_s:
            return
        self._next_obstacle_distance_s = tel.time_s + self.OBSTACLE_DISTANCE_PERIOD_S
        obs = self.engine.memory.obstacles
        pts = np.concatenate([ob.points_xy for ob in obs]) if obs else np.zeros((0, 2))
        radius_m = self.engine.geometry.radius_m
        self._send_operator(obstacle_distance(pts, int(tel.time_s * 1e6), max_distance_m=radius_m))

    def _mode(self) -> str:
        return self._vehicle_mode() or "?"

    def _vehicle_mode(self) -> str | None:
        """The vehicle's mode as last heard (None before any heartbeat)."""
        st = self.vehicle_view.state
        return st.mode_name if st is not None else None

    def _publish_plan(self, result: FrameResult, engine_ms: float) -> None:
        if not self.listeners or result.plan is None:
            return
        path = result.path_ned
        # "Changed" at decimetre resolution, so a replan that moves nothing is not sent. The
        # first point is the vehicle itself, which moves every frame: it is left out.
        key = (result.plan.status, *np.round(path[1:, :2], 1).ravel().tolist())
        if key == self._last_plan_key:
            return
        self._last_plan_key = key
        geo = [self.origin.ned_to_geodetic(*p) for p in path]
        self._emit(
            "plan",
            {
                "time_boot_s": result.pose.time_s,
                "status": result.plan.status,
                "path_ned_m": [[round(v, 2) for v in p] for p in path.tolist()],
                "path_geo": [[round(la, 7), round(lo, 7), round(al, 2)] for la, lo, al in geo],
                "occupied_cells": result.plan.occupied_count,
                "obstacles_tracked": result.obstacles,
                "engine_ms": round(engine_ms, 3),
                "avoidance": self.engine.state,
            },
        )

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
        earliest of the status file, the link timeout, command retries, the stream and
        mission-download timeouts, the mission retry and a deferred re-request; inf when
        only a message can bring work."""
        due = [self._mission_retry_s, self.rerequest.due_s]
        if self.config.status_file is not None:
            due.append(self._next_status_s)
        if self.signing is not None:
            due.append(self._timer_pass_s + self.SIGNING_TICK_S)
        mission_dl = (
            self.mission_dl if self.mission_dl is not None and not self.mission_dl.done else None
        )
        for deadline in (
            self.health.next_deadline_s,
            self.commands.next_deadline_s,
            self.streams.next_deadline_s if self.streams is not None else None,
            mission_dl.next_deadline_s if mission_dl is not None else None,
        ):
            if deadline is not None:
                due.append(deadline)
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
        for change in self.health.poll(now):
            self._on_link_change(change)
        self._handle_command_step(self.commands.poll(now))
        if self.streams is not None:
            self._handle_stream_step(self.streams.poll(now))
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.poll(now):
                self._send(m)
            self._check_mission()
        if now >= self._mission_retry_s and self.vehicle_view.found:
            self._mission_retry_s = math.inf
            self._start_mission_download()
        if self.rerequest.poll(now) and self.vehicle_view.found:
            self._on_vehicle_found()  # the re-request a reboot storm deferred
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
        self._signed_link = signed

    def detach(self) -> None:
        """Stop commanding and sending for good (the fleet, when this vehicle's guidance
        failed: its packets may still arrive, and must not start anything)."""
        self._stopping = True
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
            self._stopping = True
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

    def _note_exit_answer(self) -> None:
        """During the exit hand-back: once its last command is settled (answered, refused,
        timed out or not sent, and nothing else asks for a mode or an item), remember how
        many vehicle heartbeats had arrived by then."""
        target = self._exit_target
        if target is None or self._exit_settled_at is not None:
            return
        if isinstance(self.dispatcher.hand_back.state, HandBackIdle) and not any(
            self.commands.is_pending(command, *target)
            for command in (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_DO_SET_MODE)
        ):
            self._exit_settled_at = self._vehicle_heartbeats

    async def _hand_back_on_exit(self) -> None:
        """If we took the vehicle, give it back to AUTO at the right item (best effort)."""
        if not self.dispatcher.took_vehicle or self.engine.state == "monitor" or not self.link_ok:
            return
        target = self._target()
        if target is None:
            return
        wp = self.engine.target()
        seq = (
            wp.seq
            if wp is not None
            else (self.engine.mission[-1].seq if self.engine.mission else 1)
        )
        log.info("shutting down: handing the vehicle back to AUTO at item %d", seq)
        self._send_operator(cmds.statustext(f"stopping -> AUTO at item {seq}"))
        # Same order as in flight: the current item first, AUTO once it is acknowledged.
        self._apply(self.dispatcher.hand_back_on_exit(target, seq))
        # Room for both commands' full retry budgets (the item, then AUTO) and a heartbeat.
        c = self.commands
        deadline = self.clock.now() + 2 * c.timeout_s * (c.retries + 1) + 2.0
        next_hb = self.clock.now() + 1.0
        # Woken by what the vehicle sends (its HEARTBEAT in AUTO, an ACK) or by the next
        # command retry or heartbeat, not on a fixed tick.
        seen = self._data_seen = asyncio.Event()
        # The vehicle's heartbeats count only from when the hand-back's last command is
        # settled (``_note_exit_answer``, where its ACK is handled): one sent before may show
        # AUTO while a GUIDED request is still on its way (the vehicle would then switch to
        # GUIDED after the service has gone).
        self._exit_target, self._exit_settled_at = target, None
        self._note_exit_answer()
        try:
            while self.clock.now() < deadline:
                self._handle_command_step(self.commands.poll(self.clock.now()))
                settled_at = self._exit_settled_at
                st = self.vehicle_view.state
                if (
                    settled_at is not None
                    and self._vehicle_heartbeats > settled_at
                    and st is not None
                    and back_in_auto(st.mode_name, st.mission_seq, seq)
                ):
                    log.info("vehicle back in AUTO at item %d", seq)
                    break
                if self.clock.now() >= next_hb:  # the heartbeat task has stopped: keep the
                    next_hb += 1.0  # GCS visible while the vehicle is still in GUIDED
                    self._send(cmds.gcs_heartbeat())
                seen.clear()
                retry_s = self.commands.next_deadline_s
                due_s = min(deadline, next_hb, math.inf if retry_s is None else retry_s)
                await self._sleep_or_wake(seen, due_s)
            else:
                log.warning("vehicle not confirmed in AUTO at item %d before exiting", seq)
        finally:
            self._data_seen = None
            self._exit_target = None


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


#: The operator's line (after ``gcs-guidance: ``) when the vehicle's heartbeat stops.
LINK_LOST_TEXT = "link lost: not commanding"


def transition_text(
    ev: Transition, target: Waypoint | None, handback_seq: int | None, mode: str
) -> str | None:
    """The operator's one line (after ``gcs-guidance: ``) for an avoidance transition, e.g.
    ``avoiding: item 4 blocked -> GUIDED``; None for transitions the vehicle does not feel."""
    item = f"item {target.seq}" if target is not None else "the leg"
    if ev.new == "avoiding":
        again = " again" if ev.old == "rejoining" else ""
        return f"avoiding: {item} blocked{again} -> GUIDED"
    if ev.new == "rejoining":
        at = f" at item {handback_seq}" if handback_seq is not None else ""
        return f"handing back -> AUTO{at}"
    if ev.new == "monitor" and mode != "AUTO":
        # The pilot or a failsafe chose a mode, while avoiding or while rejoining.
        return f"{mode} active: not commanding"
    if ev.new == "monitor":
        return "AUTO confirmed: monitoring"
    return None


def gcs_out_connection(text: str) -> str:
    """The connection string of ``--gcs-out``: as MAVProxy's ``--out``, ``udp:HOST:PORT``
    sends to HOST:PORT (``udpout:``); ``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:`` and serial
    ports as everywhere else. Raises ConfigError for a bad string."""
    from gcs_guidance.shell.links import parse_connection_spec

    s = text.strip()
    if s.lower().startswith("udp:"):
        s = "udpout:" + s[4:]
    return parse_connection_spec(s).canonical


def summarize_ms(values: Sequence[float]) -> dict[str, float]:
    """``count`` (every value measured), ``median`` and ``p99`` (of those held: a
    ``Samples`` keeps the latest ``2**17``, about 3.6 h of frames at 10 Hz)."""
    if not values:
        return {"count": 0, "median": math.nan, "p99": math.nan}
    arr = np.asarray(values, dtype=np.float64)
    return {
        "count": int(getattr(values, "total", arr.size)),
        "median": round(float(np.median(arr)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
    }
