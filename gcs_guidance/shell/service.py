"""The guidance service: a MAVLink ground station that flies the avoidance engine.

Wiring (all I/O here; the decisions are in ``core.engine`` and ``protocol``):

    link bytes -> MavCodec -> VehicleTracker / LinkHealth / MissionDownloader / CommandTracker
    GLOBAL_POSITION_INT (vehicle time) -> virtual camera at the camera rate -> engine.on_frame
                                       -> engine.on_telemetry (roll commands, >= 10 Hz)
    engine commands -> protocol encoders -> CommandTracker (ACKed ones) / link

Guidance intervals follow vehicle time (``time_boot_ms``), so an accelerated SITL is flown
correctly; link health, command retries and every other timer read the service's ``Clock``
(``shell.clock``): the system clock in ``run``, a virtual clock that the SITL steps in the
lockstep ``sim``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs_guidance.core.engine import (
    AvoidanceEngine,
    Command,
    EngineConfig,
    FrameResult,
    Reposition,
    RollCommand,
    SetMissionCurrent,
    SetMode,
    Telemetry,
    Transition,
    Waypoint,
)
from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.errors import ConfigError, InvalidInputError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.link_health import LinkHealth, LinkState
from gcs_guidance.protocol.mission import MissionDownloader
from gcs_guidance.protocol.oa_db import OaDbItem, OaDbPublisher, obstacle_distance
from gcs_guidance.protocol.streams import (
    StreamEvent,
    StreamGranted,
    StreamNotGranted,
    StreamRateNegotiator,
    StreamStep,
)
from gcs_guidance.protocol.vehicle import (
    ModeChanged,
    StatusTextReceived,
    VehicleFound,
    VehicleRebooted,
    VehicleTracker,
)
from gcs_guidance.shell.clock import Clock, SystemClock
from gcs_guidance.shell.links import Link, open_link
from gcs_guidance.shell.tlog import TlogWriter, tlog_path
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.injection import MAX_PAYLOAD_BYTES, apply_injection, parse_injection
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
    mqtt: Any = None  # gcs_guidance.shell.mqtt.MqttSettings; None: no bus
    # JSON snapshot of ``state_snapshot()`` rewritten every second (for health checks).
    status_file: Path | None = None


@dataclass
class ServiceStats:
    frames: int = 0
    engine_ms: list[float] = field(default_factory=list)  # perception to decision
    cycle_ms: list[float] = field(default_factory=list)  # camera render included
    latency_ms: list[float] = field(default_factory=list)
    roll_commands: int = 0
    commands_refused: int = 0
    #: Telemetry rates the vehicle granted, by message name (Hz).
    stream_rates_hz: dict[str, float] = field(default_factory=dict)
    transitions: list[Transition] = field(default_factory=list)
    mode_changes: list[tuple[float, str]] = field(default_factory=list)
    link_events: list[tuple[float, str]] = field(default_factory=list)
    trajectory: list[tuple[float, float, float, float]] = field(default_factory=list)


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
        self.codec = MavCodec(config.sysid, config.compid)
        self.tracker = VehicleTracker(target_system=config.target_system)
        self.health = LinkHealth(timeout_s=config.link_timeout_s)
        self.commands = cmds.CommandTracker(src_system=config.sysid)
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
        self._next_frame_s = -math.inf
        self._next_roll_s = -math.inf
        self._last_traj_s = -math.inf
        self._last_hb_vehicle_s = -math.inf
        self._pending_auto: tuple[int, str] | None = None
        self.bad_telemetry = 0
        self._last_mode_req: tuple[str, float] = ("", -math.inf)
        self._took_vehicle = False
        # Set when shutdown begins: from then on only the hand-back commands the vehicle.
        self._stopping = False
        # The virtual obstacles on the ground station's map (ADSB_VEHICLE "OA_DB").
        self.oa_db = OaDbPublisher()
        self._oa_db_items: tuple[World, dict[str, OaDbItem]] | None = None
        self._next_obstacle_distance_s = -math.inf
        self._mission_retry_s = math.inf
        self._rx_wall_s = 0.0
        self.listeners: list[Callable[[str, dict[str, Any]], None]] = []
        self._last_plan_key: tuple[object, ...] | None = None
        self.last_frame: FrameResult | None = None

    # -- the bus (MQTT or anything else) -----------------------------------------------------
    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        """Tell every listener; a failing listener never disturbs guidance."""
        for listener in list(self.listeners):
            try:
                listener(kind, payload)
            except Exception:
                log.exception("listener failed on %s", kind)

    def _event(self, event_type: str, **fields: Any) -> None:
        st = self.tracker.state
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
        allowed = _TOPIC_OPS.get(op_hint, (op_hint,)) if op_hint is not None else None
        try:
            if op_hint is not None:
                payload = _with_default_op(payload, op_hint)
            injection = parse_injection(payload)
            if allowed is not None and injection.op not in allowed:
                raise InjectionError(
                    getattr(injection, "obstacle_id", None),
                    f"topic expects op {' or '.join(map(repr, allowed))},"
                    f" message has {injection.op!r}",
                )
            obstacle_id = getattr(injection, "obstacle_id", None) or getattr(
                getattr(injection, "obstacle", None), "id", None
            )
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
        try:
            text = payload.decode("utf-8") if isinstance(payload, bytes) else payload
            doc = json.loads(text)
        except RecursionError:  # nesting deeper than the parser's stack: hostile input
            return self._reject_control("invalid JSON: nested too deeply")
        except (UnicodeDecodeError, ValueError) as exc:
            return self._reject_control(f"invalid JSON: {exc}")
        if not isinstance(doc, dict):
            return self._reject_control("message must be a JSON object")
        unknown = sorted(set(doc) - {"avoidance"})
        if unknown:
            return self._reject_control(f"unknown field(s) {', '.join(unknown)} (known: avoidance)")
        value = doc.get("avoidance")
        if value not in ("on", "off"):
            return self._reject_control(f'avoidance: must be "on" or "off", got {value!r}')
        self.set_avoidance(value == "on")
        self._event("control_applied", avoidance=value)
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
        st = self.tracker.state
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

    def _submit(self, msg: Any, tag: str, supersede: bool = False) -> None:
        step = self.commands.submit(msg, self.clock.now(), tag=tag, supersede=supersede)
        self._handle_command_step(step)

    def _handle_command_step(self, step: cmds.CommandStep) -> None:
        for m in step.send:
            self._send(m)
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                if ev.command == cmds.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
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
                if ev.tag is not None and ev.tag.startswith("mission current"):
                    self._after_mission_current(ev)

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

    def _after_mission_current(self, result: cmds.CommandResult) -> None:
        """Hand-back step two: AUTO only once the current item is set, so the vehicle never
        resumes at a stale item behind it. A refused DO_SET_MISSION_CURRENT (older firmware)
        falls back to the MISSION_SET_CURRENT message, which has no ACK."""
        pending, self._pending_auto = self._pending_auto, None
        if pending is None:
            return
        seq, reason = pending
        ts, tc = self.tracker.sysid, self.tracker.compid
        if ts is None or tc is None or not self.link_ok:
            return
        if not result.accepted and result.outcome is not cmds.CommandOutcome.SUPERSEDED:
            self._send(cmds.mission_set_current(ts, tc, seq))
        log.info("requesting AUTO at item %d: %s", seq, reason)
        self._submit(cmds.set_mode(ts, tc, "AUTO"), "mode AUTO", supersede=True)

    def _execute(self, commands: tuple[Command, ...] | list[Command], tel: Telemetry) -> None:
        ts, tc = self.tracker.sysid, self.tracker.compid
        if ts is None or tc is None or not self.link_ok or self._stopping:
            return  # nothing is commanded while the link is down, nor once shutdown began
        sets_current = any(isinstance(c, SetMissionCurrent) for c in commands)
        for c in commands:
            if isinstance(c, SetMode) and c.mode == "AUTO" and sets_current:
                continue  # sent by _after_mission_current once the item is set
            if isinstance(c, SetMode):
                last_mode, last_t = self._last_mode_req
                if c.mode == last_mode and tel.time_s - last_t < 1.0:
                    continue
                self._last_mode_req = (c.mode, tel.time_s)
                if c.mode == "GUIDED":
                    self._took_vehicle = True
                log.info("requesting %s: %s", c.mode, c.reason)
                self._submit(cmds.set_mode(ts, tc, c.mode), f"mode {c.mode}", supersede=True)
            elif isinstance(c, SetMissionCurrent):
                reason = next((m.reason for m in commands if isinstance(m, SetMode)), "")
                self._pending_auto = (c.seq, reason)
                self._last_mode_req = ("AUTO", tel.time_s)
                self._submit(
                    cmds.set_mission_current(ts, tc, c.seq),
                    f"mission current {c.seq}",
                    supersede=True,
                )
            elif isinstance(c, Reposition):
                lat, lon, alt = self.origin.ned_to_geodetic(*c.pos_ned)
                rel_alt = alt - self.origin.alt_m
                self._submit(
                    cmds.reposition(ts, tc, lat, lon, rel_alt), "reposition", supersede=True
                )
            elif isinstance(c, RollCommand):
                self._send(
                    cmds.roll_target(
                        ts, tc, c.roll_rad, time_boot_ms=int(tel.time_s * 1000) & 0xFFFFFFFF
                    )
                )
                self.stats.roll_commands += 1

    # -- receiving ---------------------------------------------------------------------------
    def _on_data(self, data: bytes, peer: Any) -> None:
        self._rx_wall_s = time.perf_counter()
        for msg in self.codec.feed(data):
            try:
                self._on_message(msg)
            except Exception:  # the loop must survive anything a vehicle sends
                log.exception("error handling %s", msg.get_type())

    def _on_message(self, msg: Any) -> None:
        if self.tlog is not None:
            self.tlog.write(bytes(msg.get_msgbuf()), self._tlog_us())
        now = self.clock.now()
        for ev in self.tracker.on_message(msg, now):
            if isinstance(ev, VehicleFound):
                log.info("vehicle found: sysid %d compid %d", ev.sysid, ev.compid)
                self._on_vehicle_found()
            elif isinstance(ev, ModeChanged):
                t = self.tracker.state.time_boot_s if self.tracker.state else 0.0
                self.stats.mode_changes.append((float(t or 0.0), ev.new_mode))
                log.info("vehicle mode %s -> %s", ev.old_mode, ev.new_mode)
                self._event("mode", old=ev.old_mode, new=ev.new_mode)
            elif isinstance(ev, StatusTextReceived):
                log.info("vehicle says: %s", ev.status.text)
            elif isinstance(ev, VehicleRebooted):
                self._on_reboot(ev)
        if self.tracker.is_vehicle_heartbeat(msg):
            for change in self.health.on_heartbeat(now):
                self._on_link_change(change)
        self._handle_command_step(self.commands.on_message(msg, now))
        if self.streams is not None and msg.get_type() == "PARAM_VALUE":
            self._handle_stream_step(self.streams.on_message(msg, now))
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.on_message(msg, now):
                self._send(m)
            self._check_mission()
        if msg.get_type() == "GLOBAL_POSITION_INT" and self.tracker.found:
            self._on_position()

    def _on_reboot(self, ev: VehicleRebooted) -> None:
        """Vehicle time went back: restart every vehicle-time timer, the streams (ArduPilot
        forgets requested rates) and the mission."""
        log.warning(
            "vehicle rebooted (time %.1f s -> %.1f s): re-requesting streams and mission",
            ev.old_time_boot_s,
            ev.new_time_boot_s,
        )
        self._next_frame_s = self._next_roll_s = self._last_traj_s = -math.inf
        self._last_hb_vehicle_s = -math.inf
        self._last_mode_req = ("", -math.inf)
        self.engine.reset_timers()
        self._event(
            "vehicle_rebooted",
            old_time_boot_s=ev.old_time_boot_s,
            new_time_boot_s=ev.new_time_boot_s,
        )
        self._on_vehicle_found()

    def _on_vehicle_found(self) -> None:
        ts, tc = self.tracker.sysid, self.tracker.compid
        assert ts is not None and tc is not None
        self.streams = StreamRateNegotiator(ts, tc)
        self._handle_stream_step(self.streams.start(self.clock.now()))
        self._start_mission_download()

    def _start_mission_download(self) -> None:
        ts, tc = self.tracker.sysid, self.tracker.compid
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
        wps = []
        home_alt = dl.home.alt_m if dl.home is not None else self.origin.alt_m
        for item in dl.items:
            if item.seq == 0 or not item.is_nav_waypoint:
                continue
            if item.lat_deg is None or item.lon_deg is None:
                continue
            n, e, _ = self.origin.geodetic_to_ned(item.lat_deg, item.lon_deg, self.origin.alt_m)
            wps.append(Waypoint(item.seq, (n, e, self._item_down_m(item, home_alt))))
        self.engine.set_mission(wps, items=len(dl.items))
        self.mission_ready = True
        log.info("mission downloaded: %d waypoints", len(wps))

    def _item_down_m(self, item: Any, home_alt_amsl_m: float) -> float:
        """NED down (m, from the scenario origin) of a mission item's altitude, by frame:
        AMSL for MAV_FRAME_GLOBAL(_INT), above home for the relative frames."""
        if item.frame in (0, 5):  # MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_INT
            return -(float(item.alt_m) - self.origin.alt_m)
        return -(float(item.alt_m) + home_alt_amsl_m - self.origin.alt_m)

    def _on_link_change(self, change: Any) -> None:
        t = self.tracker.state.time_boot_s if self.tracker.state else 0.0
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
        elif change.new is LinkState.OK:
            log.info("link ok: %s", change.reason)

    def telemetry(self) -> Telemetry | None:
        st = self.tracker.state
        if (
            st is None
            or st.lat_deg is None
            or st.lon_deg is None
            or st.alt_amsl_m is None
            or st.roll_rad is None
            or st.time_boot_s is None
        ):
            return None
        n, e, d = self.origin.geodetic_to_ned(st.lat_deg, st.lon_deg, st.alt_amsl_m)
        vn, ve, _ = st.vel_ned_mps or (0.0, 0.0, 0.0)
        course = math.atan2(ve, vn) if math.hypot(vn, ve) > 1.0 else float(st.yaw_rad or 0.0)
        airspeed = (
            st.airspeed_mps
            if st.airspeed_mps and st.airspeed_mps > 1.0
            else max(math.hypot(vn, ve), 1.0)
        )
        try:
            return self._make_telemetry(st, n, e, d, course, airspeed)
        except InvalidInputError as err:
            # A NaN or inf from the vehicle: this sample is dropped, guidance goes on.
            self.bad_telemetry += 1
            if self.bad_telemetry in (1, 10, 100) or self.bad_telemetry % 1000 == 0:
                log.warning("dropping telemetry sample (%d so far): %s", self.bad_telemetry, err)
            return None

    @staticmethod
    def _make_telemetry(
        st: Any, n: float, e: float, d: float, course: float, airspeed: float
    ) -> Telemetry:
        return Telemetry(
            time_s=float(st.position_time_boot_s or st.time_boot_s),
            pos_ned=(n, e, d),
            roll_rad=float(st.roll_rad),
            pitch_rad=float(st.pitch_rad or 0.0),
            yaw_rad=float(st.yaw_rad or 0.0),
            course_rad=course,
            airspeed_mps=float(airspeed),
            mode=st.mode_name,
            mission_seq=st.mission_seq,
        )

    def _on_position(self) -> None:
        tel = self.telemetry()
        if tel is None:
            return
        # A heartbeat every second of *vehicle* time too: against an accelerated SITL the
        # wall-clock heartbeat alone would look like a silent GCS and trip its failsafe.
        if tel.time_s - self._last_hb_vehicle_s >= 1.0 or tel.time_s < self._last_hb_vehicle_s:
            self._last_hb_vehicle_s = tel.time_s
            self._send(cmds.gcs_heartbeat())
        if tel.time_s - self._last_traj_s >= 0.1:
            self._last_traj_s = tel.time_s
            self.stats.trajectory.append((tel.time_s, *tel.pos_ned))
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
        self._execute(result.commands, tel)
        self._publish_oa_db()
        self._publish_obstacle_distance(tel)
        self.stats.frames += 1
        self.stats.engine_ms.append(engine_ms)
        self.stats.cycle_ms.append((time.perf_counter() - t0) * 1e3)
        if self.on_frame is not None:
            self.on_frame(result)

    def _announce(self, ev: Transition) -> None:
        """STATUSTEXT for the operator's own ground station when the service takes or hands
        back control, or stops commanding (ArduPilot forwards it to its other links)."""
        text = transition_text(ev, self.engine.target(), self.engine.handback_seq, self._mode())
        if text is not None and self.link_ok and not self._stopping:
            mav = cmds.mavlink
            severity = mav.MAV_SEVERITY_WARNING if ev.new == "avoiding" else mav.MAV_SEVERITY_NOTICE
            self._send(cmds.statustext(text, severity))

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
            self._send(msg)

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
        self._send(obstacle_distance(pts, int(tel.time_s * 1e6), max_distance_m=radius_m))

    def _mode(self) -> str:
        st = self.tracker.state
        return st.mode_name if st is not None else "?"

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
                "planning_ms": round(engine_ms, 3),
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

    async def _poll_loop(self) -> None:
        next_status = 0.0
        while True:
            try:
                next_status = self._poll_once(next_status)
            except Exception:  # timers must outlive any bad state a message left behind
                log.exception("error in the timer loop")
            await self.clock.sleep(0.05)

    def _poll_once(self, next_status: float) -> float:
        """One pass of the wall-clock timers; returns when the status file is next due."""
        now = self.clock.now()
        if now >= next_status:
            next_status = now + 1.0
            self._write_status()
        for change in self.health.poll(now):
            self._on_link_change(change)
        self._handle_command_step(self.commands.poll(now))
        if self.streams is not None:
            self._handle_stream_step(self.streams.poll(now))
        if self.mission_dl is not None and not self.mission_dl.done:
            for m in self.mission_dl.poll(now):
                self._send(m)
            self._check_mission()
        if now >= self._mission_retry_s and self.tracker.found:
            self._mission_retry_s = math.inf
            self._start_mission_download()
        return next_status

    # -- lifecycle ---------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set; then hand the vehicle back and close the log."""
        if self.config.tlog_dir is not None:
            try:
                self.config.tlog_dir.mkdir(parents=True, exist_ok=True)
                self.tlog_file = tlog_path(self.config.tlog_dir, time.time())
                self.tlog = TlogWriter(self.tlog_file)
            except OSError as err:
                raise ConfigError(f"--tlog {self.config.tlog_dir}: cannot write: {err}") from err
        try:
            async with open_link(self.config.connect, on_data=self._on_data) as link:
                self._link = link
                tasks = [
                    asyncio.create_task(self._heartbeat_loop()),
                    asyncio.create_task(self._poll_loop()),
                ]
                bridge_stop = asyncio.Event()
                bridge_task = None
                if self.config.mqtt is not None:
                    from gcs_guidance.shell.mqtt import MqttBridge

                    bridge = MqttBridge(self.config.mqtt, self)
                    bridge_task = asyncio.create_task(bridge.run(bridge_stop))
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
                    if bridge_task is not None:
                        # After the hand-back, so its events still reach the bus; the
                        # bridge then publishes "offline" and disconnects cleanly.
                        bridge_stop.set()
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(bridge_task, timeout=5.0)
                self._link = None
        finally:
            if self.tlog is not None:
                self.tlog.close()

    async def _hand_back_on_exit(self) -> None:
        """If we took the vehicle, give it back to AUTO at the right item (best effort)."""
        if not self._took_vehicle or self.engine.state == "monitor" or not self.link_ok:
            return
        ts, tc = self.tracker.sysid, self.tracker.compid
        if ts is None or tc is None:
            return
        wp = self.engine.target()
        seq = (
            wp.seq
            if wp is not None
            else (self.engine.mission[-1].seq if self.engine.mission else 1)
        )
        log.info("shutting down: handing the vehicle back to AUTO at item %d", seq)
        self._send(cmds.statustext(f"stopping -> AUTO at item {seq}"))
        # Same order as in flight: the current item first, AUTO once it is acknowledged.
        self._pending_auto = (seq, "service shutting down")
        self._submit(
            cmds.set_mission_current(ts, tc, seq), f"mission current {seq}", supersede=True
        )
        deadline = self.clock.now() + 5.0
        next_hb = self.clock.now() + 1.0
        while self.clock.now() < deadline:
            self._handle_command_step(self.commands.poll(self.clock.now()))
            st = self.tracker.state
            # At the item, or already past it: AUTO has taken the leg back.
            if st is not None and st.mode_name == "AUTO" and (st.mission_seq or 0) >= seq:
                log.info("vehicle back in AUTO at item %d", seq)
                break
            if self.clock.now() >= next_hb:  # the heartbeat task has stopped: keep the GCS
                next_hb += 1.0  # visible while the vehicle is still in GUIDED
                self._send(cmds.gcs_heartbeat())
            await self.clock.sleep(0.05)
        else:
            log.warning("vehicle not confirmed in AUTO at item %d before exiting", seq)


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
    if ev.new == "monitor" and ev.old == "avoiding":
        return f"{mode} active: not commanding"  # the pilot or a failsafe chose a mode
    if ev.new == "monitor":
        return "AUTO confirmed: monitoring"
    return None


# The injection ops each bus topic accepts (``apply_injection_payload``'s ``op_hint``).
_TOPIC_OPS = {"set": ("set",), "add": ("add", "move"), "remove": ("remove",)}


def payload_digest(payload: bytes | str) -> str:
    """First 16 hex digits of the SHA-256 of a bus message (UTF-8 for text)."""
    data = payload.encode("utf-8") if isinstance(payload, str) else bytes(payload)
    return hashlib.sha256(data).hexdigest()[:16]


def _with_default_op(payload: bytes | str, op: str) -> bytes | str:
    """The message with ``"op": op`` added when it is a JSON object without one; anything
    else unchanged (``parse_injection`` then rejects it with the precise reason)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return payload
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes) else payload
        doc = json.loads(text)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return payload
    if not isinstance(doc, dict) or "op" in doc:
        return payload
    return json.dumps({"op": op, **doc})


def summarize_ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {"count": 0, "median": math.nan, "p99": math.nan}
    arr = np.asarray(values)
    return {
        "count": int(arr.size),
        "median": round(float(np.median(arr)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
    }
