"""One vehicle's guidance session, sans I/O: what the ground station decides, given the
messages the vehicle sends and the time.

Like aioquic's connection objects: inputs are method calls that carry ``now_s`` (the
service's clock, s: the system clock in ``run``, a virtual one in the lockstep ``sim``);
what the session wants done collects in its outbox, and the caller takes it with
``take_outputs()`` after each call, in order, and carries it out:

- ``ToVehicle``: a message for the vehicle link;
- ``ToOperator``: an operator message (STATUSTEXT, ADSB_VEHICLE, OBSTACLE_DISTANCE), for
  the vehicle link and the operator's own ground station;
- ``BusEvent`` and ``BusPublish``: for the bus (MQTT, the live page);
- ``StatusChanged``: the status file is due now (the link changed);
- ``FrameDue``: a camera frame is due for this telemetry. The caller renders (or grabs)
  the depth map, gives it to ``plan`` and the result to ``frame_done``, timing both;
- ``RollIssued``: a roll command has just gone out (the caller measures its latency).

``next_deadline_s()`` says when ``poll`` next has work (inf: only a message brings work).
Nothing here reads a clock, opens a socket or sends a byte; the asyncio adapter
(``shell/service.py``) does, and ``tests/shell/test_session_flight.py`` flies this session
against the SITL's own protocol object with bytes passed by hand.

The parts it wires: ``protocol.vehicle.VehicleView`` (the vehicle's state from its
messages), ``protocol.link_health.LinkHealth``, ``protocol.commands.PendingCommands``
(ACKs and retries), ``protocol.streams.StreamRateNegotiator`` (telemetry rates),
``protocol.mission.MissionDownloader``, the engine (``core.engine``), the request
dispatcher and hand-back (``shell.session``), and the virtual obstacles' world, which
bus injections change.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from gcs_guidance.core.depth_map import DepthMap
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
from gcs_guidance.errors import InvalidInputError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavMessage, mavlink
from gcs_guidance.protocol.limits import HoldOff, accept_mission
from gcs_guidance.protocol.link_health import LinkHealth, LinkState, LinkStateChanged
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
from gcs_guidance.shell.stats import ServiceStats
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.injection import apply_injection
from virtual_obstacles.solids import Box, obstacle_to_fields
from virtual_obstacles.world import World

# The service's logger: what the session decides is what the service logs.
log = logging.getLogger("gcs_guidance.service")

# -- outputs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ToVehicle:
    """Send ``msg`` on the vehicle link."""

    msg: MavMessage


@dataclass(frozen=True)
class ToOperator:
    """An operator message: on the vehicle link, and on ``--gcs-out`` as the vehicle's."""

    msg: MavMessage


@dataclass(frozen=True)
class BusEvent:
    """An event for the bus (``events``); the adapter stamps its wall-clock time."""

    type: str
    time_boot_s: float | None
    fields: dict[str, Any]


@dataclass(frozen=True)
class BusPublish:
    """A message for the bus on ``kind`` (``obstacles``, ``plan``)."""

    kind: str
    payload: dict[str, Any]


@dataclass(frozen=True)
class StatusChanged:
    """The status file should be rewritten now."""


@dataclass(frozen=True)
class FrameDue:
    """A camera frame is due at this telemetry: ``plan`` it, then ``frame_done``."""

    tel: Telemetry


@dataclass(frozen=True)
class RollIssued:
    """A roll command has just gone out (the outputs before this one carry it)."""


Output = ToVehicle | ToOperator | BusEvent | BusPublish | StatusChanged | FrameDue | RollIssued

#: The operator's line (after ``gcs-guidance: ``) when the vehicle's heartbeat stops.
LINK_LOST_TEXT = "link lost: not commanding"

#: OBSTACLE_DISTANCE period (s of vehicle time): 2 Hz of 158 bytes suits a radio link.
OBSTACLE_DISTANCE_PERIOD_S = 0.5


@dataclass(frozen=True)
class SessionConfig:
    """What the session needs of the service's configuration (``ServiceConfig``).
    ``frame_period_s``: camera frames, s of vehicle time. ``signed``: the link signs (the
    telemetry rates are fitted with the signature's bytes)."""

    engine: EngineConfig = field(default_factory=EngineConfig)
    target_system: int | None = None
    sysid: int = 255
    compid: int = 190
    link_timeout_s: float = 3.0
    roll_rate_hz: float = 20.0
    frame_period_s: float = 0.1
    link_bandwidth_Bps: float | None = None
    signed: bool = False


@dataclass
class ExitHandBack:
    """The hand-back on shutdown, while it runs: to item ``seq`` of ``target`` until
    ``deadline_s``; ``settled_at``: the vehicle heartbeat count when its last command was
    settled (``_note_exit_answer``)."""

    target: tuple[int, int]
    seq: int
    deadline_s: float
    next_heartbeat_s: float
    settled_at: int | None = None
    finished: bool = False


class GuidanceSession:
    """One vehicle's guidance, sans I/O (the module docstring lists inputs and outputs)."""

    def __init__(
        self,
        config: SessionConfig,
        origin: Origin,
        world: World,
        fov: FieldOfView | None = None,
    ) -> None:
        self.config = config
        self.origin = origin
        self.world = world
        self.signed = config.signed
        self.engine = AvoidanceEngine((), config.engine, fov)
        self.vehicle_view = VehicleView(target_system=config.target_system)
        self.health = LinkHealth(timeout_s=config.link_timeout_s)
        self.commands = cmds.PendingCommands(src_system=config.sysid, src_component=config.compid)
        self.mission_dl: MissionDownloader | None = None
        # Telemetry rates: one negotiation per vehicle boot (SCHED_LOOP_RATE may change
        # across a reboot, and ArduPilot forgets requested rates).
        self.streams: StreamRateNegotiator | None = None
        self.mission_ready = False
        self.stats = ServiceStats()
        # What the engine's requests become on the wire, within a few mode requests per
        # 10 s whatever the vehicle sends, and the hand-back to AUTO (``shell.session``).
        self.dispatcher = RequestDispatcher(origin)
        # One round of stream and mission re-requests per 10 s after reboots
        # (``protocol.limits``).
        self.rerequest = HoldOff(10.0)
        # The virtual obstacles on the ground station's map (ADSB_VEHICLE "OA_DB").
        self.oa_db = OaDbPublisher()
        self._oa_db_items: tuple[World, dict[str, OaDbItem]] | None = None
        self.bad_telemetry = 0
        self.last_frame: FrameResult | None = None
        self.exit: ExitHandBack | None = None
        self._out: list[Output] = []
        self._stopping = False  # shutdown has begun: from then on only the hand-back commands
        self._next_frame_s = -math.inf
        self._next_roll_s = -math.inf
        self._last_hb_vehicle_s = -math.inf
        self._next_obstacle_distance_s = -math.inf
        self._mission_retry_s = math.inf
        self._vehicle_heartbeats = 0  # from the tracked vehicle, since the start
        self._last_plan_key: tuple[object, ...] | None = None

    # -- the outbox --------------------------------------------------------------------------
    def take_outputs(self) -> list[Output]:
        """What the calls so far want done, in order; the outbox is empty afterwards."""
        out, self._out = self._out, []
        return out

    def _send(self, msg: MavMessage) -> None:
        self._out.append(ToVehicle(msg))

    def _send_operator(self, msg: MavMessage) -> None:
        self._out.append(ToOperator(msg))

    def _event(self, event_type: str, **fields: Any) -> None:
        st = self.vehicle_view.state
        self._out.append(BusEvent(event_type, st.time_boot_s if st is not None else None, fields))

    def bus_event(self, event_type: str, **fields: Any) -> None:
        """An event for the bus from an adapter (a refused MQTT command, say)."""
        self._event(event_type, **fields)

    # -- what the session knows --------------------------------------------------------------
    @property
    def link_ok(self) -> bool:
        return self.health.state is LinkState.OK

    @property
    def stopping(self) -> bool:
        """Shutdown has begun (``stop``): nothing but the exit hand-back commands now."""
        return self._stopping

    @property
    def avoidance_state(self) -> str:
        return "link_lost" if self.health.state is LinkState.LINK_LOST else self.engine.state

    @property
    def vehicle_heartbeats(self) -> int:
        """Heartbeats of the tracked vehicle since the start."""
        return self._vehicle_heartbeats

    def target(self) -> tuple[int, int] | None:
        """The tracked vehicle's (system, component), None before its first heartbeat."""
        ts, tc = self.vehicle_view.sysid, self.vehicle_view.compid
        return None if ts is None or tc is None else (ts, tc)

    def vehicle_mode(self) -> str | None:
        """The vehicle's mode as last heard (None before any heartbeat)."""
        st = self.vehicle_view.state
        return st.mode_name if st is not None else None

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

    def obstacles_snapshot(self) -> list[dict[str, Any]]:
        return [obstacle_to_fields(o) for o in self.world.obstacles]

    def state_snapshot(self, wall_s: float) -> dict[str, Any]:
        """The vehicle as the session sees it (degrees at this edge), at ``wall_s``."""
        st = self.vehicle_view.state
        tel = self.telemetry()
        out: dict[str, Any] = {
            "wall_s": wall_s,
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

    # -- the bus's inputs --------------------------------------------------------------------
    def inject(self, payload: bytes | str, op_hint: str | None = None) -> bool:
        """Apply an injection message (JSON); the result is a bus event. A bad message
        changes nothing. ``op_hint`` is the operation the topic implies: a message without
        ``op`` takes it, and one with another op is rejected, except that ``move`` is
        accepted where ``add`` is expected (the add topic adds or moves). Both events carry
        ``digest`` (``payload_digest(payload)``) so a sender can match its answer."""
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
        self._out.append(BusPublish("obstacles", {"obstacles": self.obstacles_snapshot()}))
        return True

    def control(self, payload: bytes | str) -> bool:
        """Apply a control message ``{"avoidance": "on" | "off"}``; answered with a
        ``control_applied`` or ``control_rejected`` event (with the reason)."""
        request = parse_control(payload)
        if isinstance(request, ControlRejected):
            log.warning("control message rejected: %s", request.reason)
            self._event("control_rejected", reason=request.reason)
            return False
        self.set_avoidance(request.avoidance_enabled)
        self._event("control_applied", avoidance=request.avoidance)
        return True

    def set_avoidance(self, enabled: bool) -> None:
        cfg = self.engine.config
        if cfg.avoidance_enabled != enabled:
            self.engine.config = replace(cfg, avoidance_enabled=enabled)
            self._event("avoidance", enabled=enabled)

    # -- commands ----------------------------------------------------------------------------
    def _submit(self, msg: MavMessage, tag: str, now_s: float, supersede: bool = False) -> None:
        self._handle_command_step(
            self.commands.submit(msg, now_s, tag=tag, supersede=supersede), now_s
        )

    def _handle_command_step(self, step: cmds.CommandStep, now_s: float) -> None:
        for m in step.send:
            self._send(m)
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                if ev.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    # A refused rate is part of the negotiation, which logs its outcome.
                    log.debug("%s", ev.describe())
                    if self.streams is not None:
                        self._handle_stream_step(self.streams.on_command_result(ev, now_s), now_s)
                    continue
                if ev.accepted:
                    log.debug("%s", ev.describe())
                else:
                    self.stats.commands_refused += 1
                    log.warning("command %s", ev.describe())
                if is_item_result(ev):
                    self._apply(
                        self.dispatcher.hand_back.on_item_result(
                            ev, self.target(), self.link_ok, self.vehicle_mode()
                        ),
                        now_s,
                    )
        if step.events:
            self._note_exit_answer()

    def _handle_stream_step(self, step: StreamStep, now_s: float) -> None:
        for m in step.send:
            self._send(m)
        for m in step.submit:
            self._submit(m, "stream rate", now_s)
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

    def _apply(self, actions: list[Action], now_s: float) -> None:
        """Carry out the dispatcher's actions, in order."""
        for action in actions:
            if isinstance(action, Submit):
                self._submit(action.msg, action.tag, now_s, supersede=action.supersede)
            elif isinstance(action, Send):
                self._send(action.msg)
            elif isinstance(action, CancelRepositions):
                self._stop_repositioning(*action.target, now_s)

    def _stop_repositioning(self, ts: int, tc: int, now_s: float) -> None:
        """Handing back: no DO_REPOSITION retry may follow the AUTO request. ArduPlane
        switches to GUIDED on a DO_REPOSITION in AUTO, so a retry whose first ACK was lost
        on the radio would take the vehicle back from its mission."""
        step = self.commands.cancel(mavlink.MAV_CMD_DO_REPOSITION, ts, tc, now_s)
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                log.debug("handing back: %s", ev.describe())

    def _execute(
        self, requests: tuple[Request, ...] | list[Request], tel: Telemetry, now_s: float
    ) -> None:
        target = self.target()
        if target is None or not self.link_ok or self._stopping:
            return  # nothing is commanded while the link is down, nor once shutdown began
        self._apply(self.dispatcher.execute(requests, target, tel.time_s, now_s), now_s)
        self.stats.roll_commands += sum(isinstance(c, RollCommand) for c in requests)

    # -- the vehicle's messages --------------------------------------------------------------
    def receive(self, msg: MavMessage, now_s: float) -> None:
        """Handle one message from the vehicle link. Raises on a defect only (the adapter
        logs it and goes on); what the outbox held up to then is still to be carried out."""
        for ev in self.vehicle_view.on_message(msg, now_s):
            if isinstance(ev, VehicleFound):
                log.info("vehicle found: sysid %d compid %d", ev.sysid, ev.compid)
                self._on_vehicle_found(now_s)
            elif isinstance(ev, ModeChanged):
                t = self.vehicle_view.state.time_boot_s if self.vehicle_view.state else 0.0
                self.stats.mode_changes.append((float(t or 0.0), ev.new_mode))
                log.info("vehicle mode %s -> %s", ev.old_mode, ev.new_mode)
                self._event("mode", old=ev.old_mode, new=ev.new_mode)
            elif isinstance(ev, StatusTextReceived):
                log.info("vehicle says: %s", ev.status.text)
            elif isinstance(ev, VehicleRebooted):
                self._on_reboot(ev, now_s)
            elif isinstance(ev, SampleDropped):
                self._on_dropped(ev)
        if self.vehicle_view.is_vehicle_heartbeat(msg):
            self._vehicle_heartbeats += 1
            for change in self.health.on_heartbeat(now_s):
                self._on_link_change(change, now_s)
        self._handle_command_step(self.commands.on_message(msg, now_s), now_s)
        if self.streams is not None and msg.get_type() == "PARAM_VALUE":
            self._handle_stream_step(self.streams.on_message(msg, now_s), now_s)
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.on_message(msg, now_s):
                self._send(m)
            self._check_mission(now_s)
        if msg.get_type() == "GLOBAL_POSITION_INT" and self.vehicle_view.found:
            self._on_position(now_s)

    def _on_reboot(self, ev: VehicleRebooted, now_s: float) -> None:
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
        if self.rerequest.request(now_s):
            self._on_vehicle_found(now_s)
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

    def _on_vehicle_found(self, now_s: float) -> None:
        target = self.target()
        assert target is not None
        ts, tc = target
        bw = self.config.link_bandwidth_Bps
        if bw is None:
            self.streams = StreamRateNegotiator(ts, tc)
        else:
            wanted = fit_rates_to_link(cmds.DEFAULT_TELEMETRY_RATES_HZ, bw, signed=self.signed)
            log.info(
                "telemetry fitted to a %.0f B/s link: %s",
                bw,
                ", ".join(f"{message_name(k)} {v:g} Hz" for k, v in wanted.items()),
            )
            self.streams = StreamRateNegotiator(ts, tc, wanted_hz=wanted)
        self._handle_stream_step(self.streams.start(now_s), now_s)
        self._start_mission_download(now_s)

    def _start_mission_download(self, now_s: float) -> None:
        target = self.target()
        assert target is not None
        self.mission_dl = MissionDownloader(*target)
        for m in self.mission_dl.start(now_s):
            self._send(m)

    def _check_mission(self, now_s: float) -> None:
        dl = self.mission_dl
        if dl is None or not dl.done:
            return
        if not dl.succeeded:
            log.warning("mission download failed: %s; retrying in 2 s", dl.error)
            self._mission_retry_s = now_s + 2.0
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
            self._mission_retry_s = now_s + 10.0
            return
        self.engine.set_mission(wps, items=len(dl.items), hold_seqs=takeoff_seqs(dl.items))
        self.mission_ready = True
        log.info("mission downloaded: %d waypoints", len(wps))

    def _on_link_change(self, change: LinkStateChanged, now_s: float) -> None:
        t = self.vehicle_view.state.time_boot_s if self.vehicle_view.state else 0.0
        self.stats.link_events.append((float(t or 0.0), change.new.value))
        self._event(
            "link_lost" if change.new is LinkState.LINK_LOST else "link",
            state=change.new.value,
            reason=change.reason,
        )
        self._out.append(StatusChanged())
        if change.new is LinkState.LINK_LOST:
            log.warning("link lost: %s; commanding stopped", change.reason)
            self._handle_command_step(self.commands.cancel_all(now_s), now_s)
            # The operator must learn that nobody commands the vehicle now, and --gcs-out
            # does not depend on the vehicle link. On the vehicle link it costs one packet
            # and may get through: a loss may be one-way, and ArduPilot forwards it to its
            # other links.
            self._send_operator(cmds.statustext(LINK_LOST_TEXT, mavlink.MAV_SEVERITY_WARNING))
        elif change.new is LinkState.OK:
            log.info("link ok: %s", change.reason)

    def _on_position(self, now_s: float) -> None:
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
                self._execute([roll], tel, now_s)
                self._out.append(RollIssued())
        if tel.time_s >= self._next_frame_s:
            self._next_frame_s = max(self._next_frame_s + self.config.frame_period_s, tel.time_s)
            self._out.append(FrameDue(tel))

    # -- camera frames -----------------------------------------------------------------------
    def plan(self, tel: Telemetry, depth: DepthMap) -> FrameResult:
        """The engine's step on a camera frame (perception through smoothing): the part the
        adapter times as ``engine_ms``."""
        return self.engine.on_frame(tel, depth)

    def frame_done(
        self,
        result: FrameResult,
        tel: Telemetry,
        engine_ms: float,
        now_s: float,
        *,
        publish_plan: bool = True,
    ) -> None:
        """What follows a planned frame: transitions announced, the plan published (when
        ``publish_plan``: someone listens), the requests sent, the operator's obstacles."""
        for ev in result.events:
            self.stats.transitions.append(ev)
            log.info("avoidance %s -> %s at t=%.1f s: %s", ev.old, ev.new, ev.time_s, ev.reason)
            self._event("avoidance_state", old=ev.old, new=ev.new, reason=ev.reason)
            self._announce(ev)
        self.last_frame = result
        if publish_plan:
            self._publish_plan(result, engine_ms)
        self._execute(result.requests, tel, now_s)
        self._publish_oa_db(now_s)
        self._publish_obstacle_distance(tel)
        self.stats.frames += 1

    def _announce(self, ev: Transition) -> None:
        """STATUSTEXT for the operator's own ground station when the service takes or hands
        back control, or stops commanding (ArduPilot forwards it to its other links)."""
        mode = self.vehicle_mode() or "?"
        text = transition_text(ev, self.engine.target(), self.engine.handback_seq, mode)
        if text is not None and self.link_ok and not self._stopping:
            mav = mavlink
            severity = mav.MAV_SEVERITY_WARNING if ev.new == "avoiding" else mav.MAV_SEVERITY_NOTICE
            self._send_operator(cmds.statustext(text, severity))

    def _publish_oa_db(self, now_s: float) -> None:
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
        for msg in self.oa_db.update(self._oa_db_items[1], now_s):
            self._send_operator(msg)

    def _publish_obstacle_distance(self, tel: Telemetry) -> None:
        """The tracked obstacles (what the polar map is built from) around the vehicle, the
        nearest per 5 degrees, as OBSTACLE_DISTANCE."""
        if not self.link_ok or tel.time_s < self._next_obstacle_distance_s:
            return
        self._next_obstacle_distance_s = tel.time_s + OBSTACLE_DISTANCE_PERIOD_S
        obs = self.engine.memory.obstacles
        pts = np.concatenate([ob.points_xy for ob in obs]) if obs else np.zeros((0, 2))
        radius_m = self.engine.geometry.radius_m
        self._send_operator(obstacle_distance(pts, int(tel.time_s * 1e6), max_distance_m=radius_m))

    def _publish_plan(self, result: FrameResult, engine_ms: float) -> None:
        if result.plan is None:
            return
        path = result.path_ned
        # "Changed" at decimetre resolution, so a replan that moves nothing is not sent. The
        # first point is the vehicle itself, which moves every frame: it is left out.
        key = (result.plan.status, *np.round(path[1:, :2], 1).ravel().tolist())
        if key == self._last_plan_key:
            return
        self._last_plan_key = key
        geo = [self.origin.ned_to_geodetic(*p) for p in path]
        self._out.append(
            BusPublish(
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
        )

    # -- timers ------------------------------------------------------------------------------
    def next_deadline_s(self) -> float:
        """When ``poll`` next has work: the earliest of the link timeout, command retries,
        the stream and mission-download timeouts, the mission retry and a deferred
        re-request; inf when only a message can bring work."""
        due = [self._mission_retry_s, self.rerequest.due_s]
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

    def poll(self, now_s: float) -> None:
        """The timers due by ``now_s``: link health, command retries, stream and mission
        timeouts, the mission retry, a deferred re-request."""
        for change in self.health.poll(now_s):
            self._on_link_change(change, now_s)
        self._handle_command_step(self.commands.poll(now_s), now_s)
        if self.streams is not None:
            self._handle_stream_step(self.streams.poll(now_s), now_s)
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.poll(now_s):
                self._send(m)
            self._check_mission(now_s)
        if now_s >= self._mission_retry_s and self.vehicle_view.found:
            self._mission_retry_s = math.inf
            self._start_mission_download(now_s)
        if self.rerequest.poll(now_s) and self.vehicle_view.found:
            self._on_vehicle_found(now_s)  # the re-request a reboot storm deferred

    # -- shutdown ----------------------------------------------------------------------------
    def stop(self) -> None:
        """Shutdown begins: the engine's requests are no longer sent (it would otherwise
        take the vehicle back, GUIDED, right after the hand-back's AUTO)."""
        self._stopping = True

    def begin_exit(self, now_s: float) -> None:
        """Shutting down (after ``stop``): if the service took the vehicle, give it back to
        AUTO at the right item, the current item first and AUTO once it is acknowledged, as
        in flight. ``exit_pending`` then holds until the vehicle is seen in AUTO at the item
        or the commands' retry budgets have run out (``poll_exit``)."""
        self._stopping = True
        if not self.dispatcher.took_vehicle or self.engine.state == "monitor" or not self.link_ok:
            return
        target = self.target()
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
        self._apply(self.dispatcher.hand_back_on_exit(target, seq), now_s)
        # Room for both commands' full retry budgets (the item, then AUTO) and a heartbeat.
        c = self.commands
        deadline_s = now_s + 2 * c.timeout_s * (c.retries + 1) + 2.0
        # The vehicle's heartbeats count only from when the hand-back's last command is
        # settled (``_note_exit_answer``, where its ACK is handled): one sent before may show
        # AUTO while a GUIDED request is still on its way (the vehicle would then switch to
        # GUIDED after the service has gone).
        self.exit = ExitHandBack(target, seq, deadline_s, now_s + 1.0)
        self._note_exit_answer()

    @property
    def exit_pending(self) -> bool:
        """The exit hand-back is under way (``begin_exit``, ``poll_exit``)."""
        return self.exit is not None and not self.exit.finished

    def exit_deadline_s(self) -> float:
        """When ``poll_exit`` next has work (inf: none pending)."""
        ex = self.exit
        if ex is None or ex.finished:
            return math.inf
        retry_s = self.commands.next_deadline_s
        return min(ex.deadline_s, ex.next_heartbeat_s, math.inf if retry_s is None else retry_s)

    def poll_exit(self, now_s: float) -> None:
        """The exit hand-back's step: its command retries, the check that the vehicle is
        back in AUTO at the item, and a GCS heartbeat each second (the heartbeat task has
        stopped: the GCS must stay visible while the vehicle is still in GUIDED)."""
        ex = self.exit
        if ex is None or ex.finished:
            return
        if now_s >= ex.deadline_s:
            ex.finished = True
            log.warning("vehicle not confirmed in AUTO at item %d before exiting", ex.seq)
            return
        self._handle_command_step(self.commands.poll(now_s), now_s)
        st = self.vehicle_view.state
        if (
            ex.settled_at is not None
            and self._vehicle_heartbeats > ex.settled_at
            and st is not None
            and back_in_auto(st.mode_name, st.mission_seq, ex.seq)
        ):
            ex.finished = True
            log.info("vehicle back in AUTO at item %d", ex.seq)
            return
        if now_s >= ex.next_heartbeat_s:
            ex.next_heartbeat_s += 1.0
            self._send(cmds.gcs_heartbeat())

    def _note_exit_answer(self) -> None:
        """During the exit hand-back: once its last command is settled (answered, refused,
        timed out or not sent, and nothing else asks for a mode or an item), remember how
        many vehicle heartbeats had arrived by then."""
        ex = self.exit
        if ex is None or ex.finished or ex.settled_at is not None:
            return
        if isinstance(self.dispatcher.hand_back.state, HandBackIdle) and not any(
            self.commands.is_pending(command, *ex.target)
            for command in (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_DO_SET_MODE)
        ):
            ex.settled_at = self._vehicle_heartbeats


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
