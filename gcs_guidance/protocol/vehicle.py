"""Vehicle state from telemetry: which vehicle we talk to, and its latest snapshot.

Units: SI and radians inside (degrees only for latitude/longitude, the MAVLink convention).
Frames: ``vel_ned_mps`` and ``pos_ned_m`` are NED (x north, y east, z down); the local NED
origin is the autopilot's EKF origin (LOCAL_POSITION_NED), not home.
Times: ``*_time_boot_s`` are vehicle time (the autopilot's ``time_boot_ms``), which follows an
accelerated SITL; ``*_wall_s`` are the wall-clock values the shell passed in as ``now_s``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from gcs_guidance.protocol.codec import MavMessage, mavlink
from gcs_guidance.protocol.errors import UnknownModeError
from gcs_guidance.protocol.plausibility import (
    PlausibilityLimits,
    PositionFilter,
    TimeFilter,
    attitude_in_range,
    local_position_in_range,
    vfr_hud_in_range,
)

# ArduPlane's custom modes, from the dialect's PLANE_MODE enum (shared with the SITL).
from mavcommon.modes import ARDUPLANE_MODE_NUMBERS as ARDUPLANE_MODE_NUMBERS
from mavcommon.modes import ARDUPLANE_MODES as ARDUPLANE_MODES


def mode_name(custom_mode: int) -> str:
    """ArduPlane mode name for a custom_mode number (``"MODE(n)"`` when unknown)."""
    return ARDUPLANE_MODES.get(custom_mode, f"MODE({custom_mode})")


def mode_number(name: str) -> int:
    """ArduPlane custom_mode number for a mode name (case-insensitive)."""
    try:
        return ARDUPLANE_MODE_NUMBERS[name.strip().upper()]
    except KeyError:
        known = ", ".join(sorted(ARDUPLANE_MODE_NUMBERS))
        raise UnknownModeError(f"unknown ArduPlane mode {name!r}; known modes: {known}") from None


_UINT16_UNKNOWN = 65535


@dataclass(frozen=True)
class StatusText:
    """One STATUSTEXT from the vehicle; ``wall_s`` is when it arrived (shell clock)."""

    severity: int
    text: str
    wall_s: float

    @property
    def severity_name(self) -> str:
        entry = mavlink.enums["MAV_SEVERITY"].get(self.severity)
        return entry.name if entry is not None else str(self.severity)


@dataclass(frozen=True)
class VehicleState:
    """Snapshot of the tracked vehicle. ``None`` means "not received yet"."""

    sysid: int
    compid: int
    vehicle_type: int
    autopilot: int
    custom_mode: int
    mode_name: str
    armed: bool
    system_status: int
    last_heartbeat_wall_s: float
    # GLOBAL_POSITION_INT
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_amsl_m: float | None = None
    relative_alt_m: float | None = None
    vel_ned_mps: tuple[float, float, float] | None = None
    heading_rad: float | None = None
    position_time_boot_s: float | None = None
    # ATTITUDE
    roll_rad: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None
    body_rates_radps: tuple[float, float, float] | None = None
    attitude_time_boot_s: float | None = None
    # VFR_HUD
    airspeed_mps: float | None = None
    groundspeed_mps: float | None = None
    climb_rate_mps: float | None = None
    throttle_pct: int | None = None
    # MISSION_CURRENT
    mission_seq: int | None = None
    mission_total: int | None = None
    # LOCAL_POSITION_NED
    pos_ned_m: tuple[float, float, float] | None = None
    local_vel_ned_mps: tuple[float, float, float] | None = None
    local_position_time_boot_s: float | None = None
    # SYS_STATUS
    battery_voltage_v: float | None = None
    battery_remaining_pct: int | None = None
    sensors_health: int | None = None
    # HOME_POSITION (ArduPilot sends it when home is set/changed and on MAV_CMD_REQUEST_MESSAGE)
    home_lat_deg: float | None = None
    home_lon_deg: float | None = None
    home_alt_amsl_m: float | None = None
    # newest vehicle time seen in any time-stamped message
    time_boot_s: float | None = None
    last_message_wall_s: float | None = None

    @property
    def has_position(self) -> bool:
        return self.lat_deg is not None

    @property
    def has_attitude(self) -> bool:
        return self.roll_rad is not None


# -- events ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleFound:
    """The vehicle view locked onto a vehicle (first matching autopilot HEARTBEAT)."""

    sysid: int
    compid: int
    vehicle_type: int
    autopilot: int


@dataclass(frozen=True)
class ModeChanged:
    """The vehicle's custom_mode changed (also emitted for the first heartbeat, old=None)."""

    old_mode: str | None
    new_mode: str
    custom_mode: int


@dataclass(frozen=True)
class ArmedChanged:
    armed: bool


@dataclass(frozen=True)
class MissionCurrentChanged:
    old_seq: int | None
    new_seq: int


@dataclass(frozen=True)
class StatusTextReceived:
    status: StatusText


@dataclass(frozen=True)
class VehicleRebooted:
    """Vehicle time went back by more than a few seconds, and stayed back for
    ``PlausibilityLimits.reboot_confirm_samples`` messages in a row: the autopilot restarted."""

    old_time_boot_s: float
    new_time_boot_s: float


@dataclass(frozen=True)
class SampleDropped:
    """A message the vehicle sent was implausible and changed nothing. ``reason``: ``range``
    (a value no airframe has), ``jump`` (a move it cannot fly), ``time`` (a time step no
    clock takes), ``mode`` (an unknown custom_mode not yet seen consistently). ``count`` is
    the running total of dropped samples."""

    message: str
    reason: str
    count: int


VehicleEvent = (
    VehicleFound
    | ModeChanged
    | ArmedChanged
    | MissionCurrentChanged
    | StatusTextReceived
    | VehicleRebooted
    | SampleDropped
)


@dataclass(frozen=True)
class VehicleViewStats:
    """The message counts of a :class:`VehicleView` (its ``stats``). ``implausible`` is every
    dropped sample, ``implausible_<reason>`` by reason (see ``SampleDropped``); ``reanchored``:
    times a consistent new track was believed (a GPS glitch that stayed, a forward clock
    jump); ``reboots``: confirmed reboots."""

    accepted: int = 0
    ignored_other_vehicle: int = 0
    ignored_before_lock: int = 0
    ignored_type: int = 0
    implausible: int = 0
    implausible_range: int = 0
    implausible_jump: int = 0
    implausible_time: int = 0
    implausible_mode: int = 0
    reanchored: int = 0
    reboots: int = 0


def is_autopilot_heartbeat(msg: MavMessage) -> bool:
    """True for a HEARTBEAT from a flight controller (not a GCS, not a gimbal/camera)."""
    return bool(
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        and msg.type != mavlink.MAV_TYPE_GCS
    )


class VehicleView:
    """Pick one vehicle and keep its :class:`VehicleState` up to date.

    The vehicle is the first autopilot HEARTBEAT (``autopilot != MAV_AUTOPILOT_INVALID`` and
    ``type != MAV_TYPE_GCS``), restricted to ``target_system`` when given. Afterwards only
    messages from that (sysid, compid) update the state; STATUSTEXT is taken from any
    component of the vehicle's system (ArduPilot peripherals speak through it).

    Telemetry is checked for plausibility first (``protocol.plausibility``): a sample with
    values no airframe has, a move it cannot fly or a time step no clock takes is dropped,
    counted (``stats``) and reported as ``SampleDropped``; it never reaches the state. A
    reboot is declared only once vehicle time has gone back and stayed back for several
    messages, never on one packet. A HEARTBEAT with a custom_mode that ArduPlane does not
    have changes the mode only once ``mode_confirm`` heartbeats in a row carry it (a firmware
    with a new mode is believed within seconds, a single corrupt packet never is); a known
    mode (the pilot's FBWA, a failsafe's RTL) takes effect at once.
    """

    #: A backwards jump of vehicle time larger than this is a reboot, not reordering.
    REBOOT_BACKSTEP_S = 5.0

    def __init__(
        self,
        target_system: int | None = None,
        target_component: int | None = None,
        statustext_limit: int = 50,
        limits: PlausibilityLimits | None = None,
        mode_confirm: int = 3,
    ) -> None:
        if statustext_limit < 1:
            raise ValueError(f"statustext_limit must be >= 1, got {statustext_limit}")
        if mode_confirm < 1:
            raise ValueError(f"mode_confirm must be >= 1, got {mode_confirm}")
        self.limits = (
            limits if limits is not None else PlausibilityLimits(reorder_s=self.REBOOT_BACKSTEP_S)
        )
        self._time = TimeFilter(self.limits)
        self._position = PositionFilter(self.limits)
        self._mode_confirm = mode_confirm
        self._pending_mode: tuple[int, int] | None = None  # (custom_mode, heartbeats seen)
        self._target_system = target_system
        self._target_component = target_component
        self._state: VehicleState | None = None
        self._statustexts: deque[StatusText] = deque(maxlen=statustext_limit)
        self._stats: dict[str, int] = dict.fromkeys(VehicleViewStats.__dataclass_fields__, 0)

    # -- accessors -----------------------------------------------------------------------------

    @property
    def state(self) -> VehicleState | None:
        """Latest snapshot, or ``None`` before the vehicle is found."""
        return self._state

    @property
    def found(self) -> bool:
        return self._state is not None

    @property
    def sysid(self) -> int | None:
        return None if self._state is None else self._state.sysid

    @property
    def compid(self) -> int | None:
        return None if self._state is None else self._state.compid

    @property
    def statustexts(self) -> tuple[StatusText, ...]:
        """The most recent STATUSTEXTs (bounded), oldest first."""
        return tuple(self._statustexts)

    @property
    def stats(self) -> VehicleViewStats:
        return VehicleViewStats(**self._stats)

    def is_vehicle_heartbeat(self, msg: MavMessage) -> bool:
        """True if ``msg`` is a HEARTBEAT from the tracked vehicle (feed link health with it)."""
        return (
            self._state is not None
            and msg.get_type() == "HEARTBEAT"
            and msg.get_srcSystem() == self._state.sysid
            and msg.get_srcComponent() == self._state.compid
        )

    # -- input -----------------------------------------------------------------------------------

    def on_message(self, msg: MavMessage, now_s: float) -> list[VehicleEvent]:
        """Update from one received message; ``now_s`` is the shell's wall clock in seconds."""
        events: list[VehicleEvent] = []
        kind = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self._state is None:
            if kind == "HEARTBEAT" and self._matches_target(msg):
                self._lock(msg, now_s, events)
            else:
                self._stats["ignored_before_lock"] += 1
            return events
        st = self._state
        if src_sys != st.sysid:
            self._stats["ignored_other_vehicle"] += 1
            return events
        if kind == "STATUSTEXT":
            text = _text(msg.text)
            status = StatusText(int(msg.severity), text, now_s)
            self._statustexts.append(status)
            events.append(StatusTextReceived(status))
            self._stats["accepted"] += 1
            return events
        if src_comp != st.compid:
            self._stats["ignored_other_vehicle"] += 1
            return events
        handler = self._HANDLERS.get(kind)
        if handler is None:
            self._stats["ignored_type"] += 1
            return events
        changes = handler(self, msg, now_s, events)
        if changes is None:
            return events  # implausible: counted and dropped by the handler
        changes["last_message_wall_s"] = now_s
        self._state = _evolve(st, changes)
        self._stats["accepted"] += 1
        return events

    # -- internals -------------------------------------------------------------------------------

    def _matches_target(self, msg: MavMessage) -> bool:
        if not is_autopilot_heartbeat(msg):
            return False
        if self._target_system is not None and msg.get_srcSystem() != self._target_system:
            return False
        return not (
            self._target_component is not None and msg.get_srcComponent() != self._target_component
        )

    def _lock(self, msg: MavMessage, now_s: float, events: list[VehicleEvent]) -> None:
        custom_mode = int(msg.custom_mode)
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self._state = VehicleState(
            sysid=msg.get_srcSystem(),
            compid=msg.get_srcComponent(),
            vehicle_type=int(msg.type),
            autopilot=int(msg.autopilot),
            custom_mode=custom_mode,
            mode_name=mode_name(custom_mode),
            armed=armed,
            system_status=int(msg.system_status),
            last_heartbeat_wall_s=now_s,
            last_message_wall_s=now_s,
        )
        self._stats["accepted"] += 1
        events.append(
            VehicleFound(self._state.sysid, self._state.compid, int(msg.type), int(msg.autopilot))
        )
        events.append(ModeChanged(None, self._state.mode_name, custom_mode))
        events.append(ArmedChanged(armed))

    def _drop(self, kind: str, reason: str, events: list[VehicleEvent]) -> None:
        self._stats["implausible"] += 1
        self._stats[f"implausible_{reason}"] += 1
        events.append(SampleDropped(kind, reason, self._stats["implausible"]))

    def _vehicle_time(
        self, msg: MavMessage, now_s: float, changes: dict[str, Any], events: list[VehicleEvent]
    ) -> float | None:
        """The message's vehicle time (s), or None when its time is implausible (dropped)."""
        t_s = int(msg.time_boot_ms) / 1000.0
        assert self._state is not None
        old = self._state.time_boot_s
        verdict = self._time.check(t_s, now_s)
        if verdict == "time":
            self._drop(msg.get_type(), "time", events)
            return None
        if verdict == "rebooted":
            self._stats["reboots"] += 1
            self._position.reset()
            events.append(VehicleRebooted(old if old is not None else t_s, t_s))
            changes["time_boot_s"] = t_s
        elif verdict == "reanchored":
            self._stats["reanchored"] += 1
            changes["time_boot_s"] = t_s
        elif old is None or t_s > old:
            changes["time_boot_s"] = t_s
        return t_s

    def _on_heartbeat(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        st = self._state
        assert st is not None
        custom_mode = int(msg.custom_mode)
        armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        changes: dict[str, Any] = {
            "armed": armed,
            "system_status": int(msg.system_status),
            "last_heartbeat_wall_s": now_s,
        }
        if custom_mode == st.custom_mode:
            self._pending_mode = None
        elif custom_mode not in ARDUPLANE_MODES:
            # One corrupt or hostile heartbeat must not end avoidance (the engine treats an
            # unknown mode as the pilot's): believe it once it is seen consistently.
            seen = (
                self._pending_mode[1] + 1
                if self._pending_mode and (self._pending_mode[0] == custom_mode)
                else 1
            )
            self._pending_mode = (custom_mode, seen)
            if seen < self._mode_confirm:
                self._drop("HEARTBEAT", "mode", events)
                custom_mode = st.custom_mode
        else:
            self._pending_mode = None
        if custom_mode != st.custom_mode:
            self._pending_mode = None
            events.append(ModeChanged(st.mode_name, mode_name(custom_mode), custom_mode))
            changes["custom_mode"] = custom_mode
            changes["mode_name"] = mode_name(custom_mode)
        if armed != st.armed:
            events.append(ArmedChanged(armed))
        return changes

    def _on_global_position_int(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any] | None:
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        vel = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        if not self._position.in_range(lat, lon, alt, vel):
            self._drop("GLOBAL_POSITION_INT", "range", events)
            return None
        changes: dict[str, Any] = {}
        t_s = self._vehicle_time(msg, now_s, changes, events)
        if t_s is None:
            return None
        verdict = self._position.check(t_s, now_s, lat, lon, alt, vel)
        if verdict == "jump":
            self._drop("GLOBAL_POSITION_INT", "jump", events)
            return None
        if verdict == "reanchored":
            self._stats["reanchored"] += 1
        changes.update(
            {
                "lat_deg": lat,
                "lon_deg": lon,
                "alt_amsl_m": alt,
                "relative_alt_m": msg.relative_alt * 1e-3,
                "vel_ned_mps": vel,
                "heading_rad": (
                    None if msg.hdg == _UINT16_UNKNOWN else math.radians(msg.hdg * 0.01)
                ),
                "position_time_boot_s": t_s,
            }
        )
        return changes

    def _on_attitude(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any] | None:
        rates = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        roll, pitch, yaw = float(msg.roll), float(msg.pitch), float(msg.yaw)
        if not attitude_in_range(roll, pitch, yaw, rates, self.limits):
            self._drop("ATTITUDE", "range", events)
            return None
        changes: dict[str, Any] = {}
        t_s = self._vehicle_time(msg, now_s, changes, events)
        if t_s is None:
            return None
        changes.update(
            {
                "roll_rad": roll,
                "pitch_rad": pitch,
                "yaw_rad": yaw,
                "body_rates_radps": rates,
                "attitude_time_boot_s": t_s,
            }
        )
        return changes

    def _on_vfr_hud(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any] | None:
        airspeed, ground, climb = float(msg.airspeed), float(msg.groundspeed), float(msg.climb)
        if not vfr_hud_in_range(airspeed, ground, climb, self.limits):
            self._drop("VFR_HUD", "range", events)
            return None
        return {
            "airspeed_mps": airspeed,
            "groundspeed_mps": ground,
            "climb_rate_mps": climb,
            "throttle_pct": int(msg.throttle),
        }

    def _on_mission_current(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        st = self._state
        assert st is not None
        seq = int(msg.seq)
        if seq != st.mission_seq:
            events.append(MissionCurrentChanged(st.mission_seq, seq))
        # `total` is a MAVLink 2 extension: 0 from senders that do not fill it in.
        total = int(getattr(msg, "total", 0) or 0)
        return {"mission_seq": seq, "mission_total": total if total else st.mission_total}

    def _on_local_position_ned(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any] | None:
        pos = (float(msg.x), float(msg.y), float(msg.z))
        vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not local_position_in_range(pos, vel, self.limits):
            self._drop("LOCAL_POSITION_NED", "range", events)
            return None
        changes: dict[str, Any] = {}
        t_s = self._vehicle_time(msg, now_s, changes, events)
        if t_s is None:
            return None
        changes.update({"pos_ned_m": pos, "local_vel_ned_mps": vel})
        changes["local_position_time_boot_s"] = t_s
        return changes

    def _on_sys_status(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        return {
            "battery_voltage_v": (
                None if msg.voltage_battery == _UINT16_UNKNOWN else msg.voltage_battery * 1e-3
            ),
            "battery_remaining_pct": (
                None if msg.battery_remaining < 0 else int(msg.battery_remaining)
            ),
            "sensors_health": int(msg.onboard_control_sensors_health),
        }

    def _on_home_position(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        return {
            "home_lat_deg": msg.latitude * 1e-7,
            "home_lon_deg": msg.longitude * 1e-7,
            "home_alt_amsl_m": msg.altitude * 1e-3,
        }

    _HANDLERS: ClassVar[Mapping[str, Any]] = {
        "HEARTBEAT": _on_heartbeat,
        "GLOBAL_POSITION_INT": _on_global_position_int,
        "ATTITUDE": _on_attitude,
        "VFR_HUD": _on_vfr_hud,
        "MISSION_CURRENT": _on_mission_current,
        "LOCAL_POSITION_NED": _on_local_position_ned,
        "SYS_STATUS": _on_sys_status,
        "HOME_POSITION": _on_home_position,
    }


_STATE_FIELDS = frozenset(VehicleState.__dataclass_fields__)


def _evolve(state: VehicleState, changes: dict[str, Any]) -> VehicleState:
    """``dataclasses.replace`` without its per-call field introspection (it ran for every
    telemetry message and cost more than decoding it); the snapshot stays frozen."""
    assert _STATE_FIELDS.issuperset(changes), set(changes) - _STATE_FIELDS
    new = object.__new__(VehicleState)
    new.__dict__.update(state.__dict__)
    new.__dict__.update(changes)
    return new


def _text(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        return bytes(raw).split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    return str(raw).split("\x00", 1)[0]
