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

#: ArduPlane custom_mode numbers (ArduPlane/mode.h ``Mode::Number``).
ARDUPLANE_MODES: dict[int, str] = {
    0: "MANUAL",
    1: "CIRCLE",
    2: "STABILIZE",
    3: "TRAINING",
    4: "ACRO",
    5: "FBWA",
    6: "FBWB",
    7: "CRUISE",
    8: "AUTOTUNE",
    10: "AUTO",
    11: "RTL",
    12: "LOITER",
    13: "TAKEOFF",
    14: "AVOID_ADSB",
    15: "GUIDED",
    16: "INITIALISING",
    17: "QSTABILIZE",
    18: "QHOVER",
    19: "QLOITER",
    20: "QLAND",
    21: "QRTL",
    22: "QAUTOTUNE",
    23: "QACRO",
    24: "THERMAL",
    25: "LOITER_ALT_QLAND",
    26: "AUTOLAND",
}
ARDUPLANE_MODE_NUMBERS: dict[str, int] = {name: num for num, name in ARDUPLANE_MODES.items()}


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
    """The tracker locked onto a vehicle (first matching autopilot HEARTBEAT)."""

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
    """Vehicle time went backwards by more than a few seconds: the autopilot restarted."""

    old_time_boot_s: float
    new_time_boot_s: float


VehicleEvent = (
    VehicleFound
    | ModeChanged
    | ArmedChanged
    | MissionCurrentChanged
    | StatusTextReceived
    | VehicleRebooted
)


@dataclass(frozen=True)
class TrackerStats:
    accepted: int = 0
    ignored_other_vehicle: int = 0
    ignored_before_lock: int = 0
    ignored_type: int = 0


def is_autopilot_heartbeat(msg: MavMessage) -> bool:
    """True for a HEARTBEAT from a flight controller (not a GCS, not a gimbal/camera)."""
    return (
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        and msg.type != mavlink.MAV_TYPE_GCS
    )


class VehicleTracker:
    """Pick one vehicle and keep its :class:`VehicleState` up to date.

    The vehicle is the first autopilot HEARTBEAT (``autopilot != MAV_AUTOPILOT_INVALID`` and
    ``type != MAV_TYPE_GCS``), restricted to ``target_system`` when given. Afterwards only
    messages from that (sysid, compid) update the state; STATUSTEXT is taken from any
    component of the vehicle's system (ArduPilot peripherals speak through it).
    """

    #: A backwards jump of vehicle time larger than this is a reboot, not reordering.
    REBOOT_BACKSTEP_S = 5.0

    def __init__(
        self,
        target_system: int | None = None,
        target_component: int | None = None,
        statustext_limit: int = 50,
    ) -> None:
        if statustext_limit < 1:
            raise ValueError(f"statustext_limit must be >= 1, got {statustext_limit}")
        self._target_system = target_system
        self._target_component = target_component
        self._state: VehicleState | None = None
        self._statustexts: deque[StatusText] = deque(maxlen=statustext_limit)
        self._stats: dict[str, int] = dict.fromkeys(TrackerStats.__dataclass_fields__, 0)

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
    def stats(self) -> TrackerStats:
        return TrackerStats(**self._stats)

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

    def _vehicle_time(
        self, time_boot_ms: int, changes: dict[str, Any], events: list[VehicleEvent]
    ) -> float:
        t_s = time_boot_ms / 1000.0
        assert self._state is not None
        old = self._state.time_boot_s
        if old is not None and t_s < old - self.REBOOT_BACKSTEP_S:
            events.append(VehicleRebooted(old, t_s))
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
        if custom_mode != st.custom_mode:
            events.append(ModeChanged(st.mode_name, mode_name(custom_mode), custom_mode))
        if armed != st.armed:
            events.append(ArmedChanged(armed))
        return {
            "custom_mode": custom_mode,
            "mode_name": mode_name(custom_mode),
            "armed": armed,
            "system_status": int(msg.system_status),
            "last_heartbeat_wall_s": now_s,
        }

    def _on_global_position_int(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        changes: dict[str, Any] = {
            "lat_deg": msg.lat * 1e-7,
            "lon_deg": msg.lon * 1e-7,
            "alt_amsl_m": msg.alt * 1e-3,
            "relative_alt_m": msg.relative_alt * 1e-3,
            "vel_ned_mps": (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
            "heading_rad": (None if msg.hdg == _UINT16_UNKNOWN else math.radians(msg.hdg * 0.01)),
        }
        changes["position_time_boot_s"] = self._vehicle_time(msg.time_boot_ms, changes, events)
        return changes

    def _on_attitude(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        changes: dict[str, Any] = {
            "roll_rad": float(msg.roll),
            "pitch_rad": float(msg.pitch),
            "yaw_rad": float(msg.yaw),
            "body_rates_radps": (
                float(msg.rollspeed),
                float(msg.pitchspeed),
                float(msg.yawspeed),
            ),
        }
        changes["attitude_time_boot_s"] = self._vehicle_time(msg.time_boot_ms, changes, events)
        return changes

    def _on_vfr_hud(
        self, msg: MavMessage, now_s: float, events: list[VehicleEvent]
    ) -> dict[str, Any]:
        return {
            "airspeed_mps": float(msg.airspeed),
            "groundspeed_mps": float(msg.groundspeed),
            "climb_rate_mps": float(msg.climb),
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
    ) -> dict[str, Any]:
        changes: dict[str, Any] = {
            "pos_ned_m": (float(msg.x), float(msg.y), float(msg.z)),
            "local_vel_ned_mps": (float(msg.vx), float(msg.vy), float(msg.vz)),
        }
        changes["local_position_time_boot_s"] = self._vehicle_time(
            msg.time_boot_ms, changes, events
        )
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
