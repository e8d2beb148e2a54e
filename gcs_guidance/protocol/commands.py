"""Ground-station command encoders and the pending commands awaiting COMMAND_ACK (sans-I/O).

Encoders return pymavlink message objects; the shell packs them with
:meth:`gcs_guidance.protocol.codec.MavCodec.encode`. Nothing here reads a clock.

ArduPlane behaviour these encoders rely on (ArduPlane/GCS_Mavlink.cpp, mode_guided.cpp):

- ``SET_ATTITUDE_TARGET`` is only acted on in GUIDED (silently dropped in every other mode,
  and never acknowledged). ArduPlane reads its ``type_mask`` in a non-standard way: with the
  ATTITUDE_IGNORE bit *set*, a cleared BODY_ROLL_RATE_IGNORE bit means "take the roll *angle*
  from the quaternion" (likewise pitch, yaw); with ATTITUDE_IGNORE clear it forces roll,
  pitch *and* yaw from the quaternion. A cleared THROTTLE_IGNORE bit forces throttle to
  ``thrust * 100`` %. Each forced axis is held for 3 s after the last message (parameter
  ``GUIDED_TIMEOUT`` in newer firmware), then GUIDED's own navigation takes over again:
  a loiter around the point where GUIDED was entered (or the last DO_REPOSITION target).
  :func:`roll_target` therefore sends mask 0b1100_0110 (roll only): pitch and throttle stay
  with TECS, which keeps height and airspeed while we bank.
- ``MAV_CMD_DO_REPOSITION`` must be a COMMAND_INT (newer ArduPilot refuses it as
  COMMAND_LONG). It is accepted only if the CHANGE_MODE flag is set or the vehicle is
  already in GUIDED (else MAV_RESULT_FAILED). ``param3 > 0`` sets the loiter radius; a
  non-zero, non-NaN ``param4`` makes the loiter counter-clockwise. The plane then loiters at
  the point: send the next point before arrival to fly a path.
- ``MAV_CMD_DO_SET_MISSION_CURRENT`` (ACKed) is the modern form of the deprecated, un-ACKed
  ``MISSION_SET_CURRENT``. Outside AUTO it only moves the mission's current nav command, so
  the next entry to AUTO resumes there (with MIS_RESTART=0, the default); in AUTO the plane
  turns to that item at once. Either way ArduPlane clears ``next_wp_crosstrack``, i.e. it
  flies straight from where it is to the item rather than back onto the old leg.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from gcs_guidance.protocol.codec import MavMessage, mavlink
from gcs_guidance.protocol.errors import InvalidCommandError
from gcs_guidance.protocol.vehicle import mode_number
from mavcommon.quaternion import quaternion_from_euler as quaternion_from_euler

#: Magic ``param2`` of MAV_CMD_COMPONENT_ARM_DISARM that bypasses ArduPilot's arming checks.
FORCE_ARM_MAGIC = 21196.0

#: SET_ATTITUDE_TARGET type_mask for "roll angle only" in ArduPlane (see module docstring).
ROLL_ONLY_TYPE_MASK = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise InvalidCommandError(f"{name} must be finite, got {value!r}")
    return v


def _check_id(name: str, value: int) -> int:
    if not 0 <= int(value) <= 255:
        raise InvalidCommandError(f"{name} must be 0..255, got {value!r}")
    return int(value)


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def command_long(
    target_system: int,
    target_component: int,
    command: int,
    params: tuple[float, ...] = (),
    confirmation: int = 0,
) -> MavMessage:
    """A COMMAND_LONG with up to seven float params (missing ones are 0)."""
    if len(params) > 7:
        raise InvalidCommandError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(
        _check_id("target_system", target_system),
        _check_id("target_component", target_component),
        command,
        confirmation,
        *p,
    )


# -- encoders ----------------------------------------------------------------------------------


def gcs_heartbeat() -> MavMessage:
    """The 1 Hz HEARTBEAT a ground station sends (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID).

    ArduPilot uses GCS heartbeats for its GCS failsafe (FS_GCS_ENABL) and for routing, so it
    must keep flowing even while the link to the vehicle looks dead.
    """
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_AUTOPILOT_INVALID,
        0,
        0,
        mavlink.MAV_STATE_ACTIVE,
        3,
    )


#: Every STATUSTEXT the service sends starts with this, so a ground station's message pane
#: (MAVProxy, QGroundControl, Mission Planner) says who decided.
STATUSTEXT_PREFIX = "gcs-guidance: "
#: STATUSTEXT's text field (bytes); longer texts are cut, never chunked: one message per
#: decision, which every ground station shows whole.
STATUSTEXT_MAX_BYTES = 50


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> MavMessage:
    """STATUSTEXT ``gcs-guidance: <text>`` (ASCII, cut to 50 bytes with "...")."""
    data = (STATUSTEXT_PREFIX + text).encode("ascii", "replace")
    if len(data) > STATUSTEXT_MAX_BYTES:
        data = data[: STATUSTEXT_MAX_BYTES - 3] + b"..."
    return mavlink.MAVLink_statustext_message(severity, data, 0, 0)


def set_message_interval(
    target_system: int, target_component: int, message_id: int, interval_us: int
) -> MavMessage:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): ``interval_us`` > 0, 0 = default rate, -1 = stop."""
    if interval_us < -1:
        raise InvalidCommandError(f"interval_us must be >= -1, got {interval_us}")
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        (float(message_id), float(interval_us)),
    )


def set_message_rate(
    target_system: int, target_component: int, message_id: int, rate_hz: float
) -> MavMessage:
    """SET_MESSAGE_INTERVAL from a rate in Hz (``rate_hz <= 0`` stops the stream)."""
    rate = _finite("rate_hz", rate_hz)
    interval_us = -1 if rate <= 0.0 else max(1, round(1e6 / rate))
    return set_message_interval(target_system, target_component, message_id, interval_us)


def request_message(target_system: int, target_component: int, message_id: int) -> MavMessage:
    """MAV_CMD_REQUEST_MESSAGE (512): ask for one message now (e.g. HOME_POSITION, 242)."""
    return command_long(
        target_system, target_component, mavlink.MAV_CMD_REQUEST_MESSAGE, (float(message_id),)
    )


def set_mode(target_system: int, target_component: int, mode: int | str) -> MavMessage:
    """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and an ArduPlane mode.

    ``mode`` is a custom_mode number or a name such as ``"GUIDED"`` / ``"AUTO"``.
    """
    custom_mode = mode_number(mode) if isinstance(mode, str) else int(mode)
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_DO_SET_MODE,
        (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom_mode)),
    )


class AttitudeMaskStyle(enum.Enum):
    """How :func:`roll_target` fills SET_ATTITUDE_TARGET's type_mask."""

    #: ArduPlane's reading: ATTITUDE_IGNORE set, BODY_ROLL_RATE_IGNORE clear = "roll angle
    #: from q only" (mask 198). Pitch and throttle stay with TECS. Use on a real ArduPlane.
    ARDUPLANE_ROLL_ONLY = "arduplane_roll_only"
    #: The MAVLink-standard reading: the whole quaternion is the target, body rates ignored
    #: (mask 7, plus 64 unless throttle is given). On ArduPlane this also pins pitch (to
    #: ``pitch_rad``, default 0) and yaw, overriding TECS: only for autopilots that need it.
    FULL_ATTITUDE = "full_attitude"


def roll_target(
    target_system: int,
    target_component: int,
    roll_rad: float,
    *,
    pitch_rad: float | None = None,
    throttle: float | None = None,
    time_boot_ms: int = 0,
    style: AttitudeMaskStyle = AttitudeMaskStyle.ARDUPLANE_ROLL_ONLY,
) -> MavMessage:
    """SET_ATTITUDE_TARGET commanding a bank angle (right wing down positive, radians).

    By default only roll is forced (:data:`ROLL_ONLY_TYPE_MASK`): ArduPlane's TECS keeps
    pitch and throttle, so height and airspeed hold through the turn. ``pitch_rad`` also
    forces pitch; ``throttle`` (0..1) forces throttle to ``throttle * 100`` % (ArduPlane
    ignores it unless TRIM_THROTTLE > 1). Send at >= 1 Hz, well inside ArduPlane's 3 s hold.
    ``time_boot_ms`` is the sender's boot time; ArduPlane ignores it. Yaw is always 0 in
    the quaternion (ignored by ArduPlane in the default style).
    """
    roll = _finite("roll_rad", roll_rad)
    if abs(roll) >= math.pi / 2:
        raise InvalidCommandError(f"roll_rad must be within +-pi/2, got {roll_rad!r}")
    if style is AttitudeMaskStyle.ARDUPLANE_ROLL_ONLY:
        mask = ROLL_ONLY_TYPE_MASK
    else:
        mask = (
            mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
            | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        )
    pitch = 0.0
    if pitch_rad is not None:
        pitch = _finite("pitch_rad", pitch_rad)
        if abs(pitch) >= math.pi / 2:
            raise InvalidCommandError(f"pitch_rad must be within +-pi/2, got {pitch_rad!r}")
        if style is AttitudeMaskStyle.ARDUPLANE_ROLL_ONLY:
            mask &= ~mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    thrust = 0.0
    if throttle is not None:
        thrust = _finite("throttle", throttle)
        if not 0.0 <= thrust <= 1.0:
            raise InvalidCommandError(f"throttle must be within 0..1, got {throttle!r}")
        mask &= ~mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    q = quaternion_from_euler(roll, pitch, 0.0)
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF,
        _check_id("target_system", target_system),
        _check_id("target_component", target_component),
        mask,
        list(q),
        0.0,
        0.0,
        0.0,
        thrust,
    )


def reposition(
    target_system: int,
    target_component: int,
    lat_deg: float,
    lon_deg: float,
    relative_alt_m: float,
    *,
    change_mode: bool = True,
    loiter_radius_m: float | None = None,
    counter_clockwise: bool = False,
    groundspeed_mps: float | None = None,
) -> MavMessage:
    """MAV_CMD_DO_REPOSITION as COMMAND_INT in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT.

    ``relative_alt_m`` is above home. ``change_mode`` sets MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    so ArduPlane switches to GUIDED if it is not there yet. ``groundspeed_mps`` None sends -1
    (vehicle default; ArduPlane ignores param1 anyway).
    """
    lat = _finite("lat_deg", lat_deg)
    lon = _finite("lon_deg", lon_deg)
    alt = _finite("relative_alt_m", relative_alt_m)
    if not -90.0 <= lat <= 90.0:
        raise InvalidCommandError(f"lat_deg must be within -90..90, got {lat_deg!r}")
    if not -180.0 <= lon <= 180.0:
        raise InvalidCommandError(f"lon_deg must be within -180..180, got {lon_deg!r}")
    radius = 0.0 if loiter_radius_m is None else _finite("loiter_radius_m", loiter_radius_m)
    if radius < 0.0:
        raise InvalidCommandError(f"loiter_radius_m must be >= 0, got {loiter_radius_m!r}")
    speed = -1.0 if groundspeed_mps is None else _finite("groundspeed_mps", groundspeed_mps)
    flags = mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE if change_mode else 0
    return mavlink.MAVLink_command_int_message(
        _check_id("target_system", target_system),
        _check_id("target_component", target_component),
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_CMD_DO_REPOSITION,
        0,
        0,
        speed,
        float(flags),
        radius,
        1.0 if counter_clockwise else 0.0,
        round(lat * 1e7),
        round(lon * 1e7),
        alt,
    )


def set_mission_current(
    target_system: int, target_component: int, seq: int, *, reset_mission: bool = False
) -> MavMessage:
    """MAV_CMD_DO_SET_MISSION_CURRENT (COMMAND_LONG, ACKed). ``seq`` >= 1 (0 is home).

    ``reset_mission`` (param2 = 1) also resets jump counters and restarts the mission plan;
    leave it off to rejoin mid-mission.
    """
    if seq < 0 or seq > 65535:
        raise InvalidCommandError(f"mission seq must be 0..65535, got {seq}")
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
        (float(seq), 1.0 if reset_mission else 0.0),
    )


def mission_set_current(target_system: int, target_component: int, seq: int) -> MavMessage:
    """Deprecated MISSION_SET_CURRENT (no ACK; the vehicle answers with MISSION_CURRENT).

    Prefer :func:`set_mission_current`; this is for old firmware (and newer ArduPilot may be
    built without it: AP_MAVLINK_MISSION_SET_CURRENT_ENABLED).
    """
    if seq < 0 or seq > 65535:
        raise InvalidCommandError(f"mission seq must be 0..65535, got {seq}")
    return mavlink.MAVLink_mission_set_current_message(
        _check_id("target_system", target_system),
        _check_id("target_component", target_component),
        seq,
    )


def arm_disarm(
    target_system: int, target_component: int, arm: bool, *, force: bool = False
) -> MavMessage:
    """MAV_CMD_COMPONENT_ARM_DISARM; ``force`` sends ArduPilot's 21196 bypass magic."""
    return command_long(
        target_system,
        target_component,
        mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
        (1.0 if arm else 0.0, FORCE_ARM_MAGIC if force else 0.0),
    )


#: Streams the guidance service needs, with suggested rates in Hz (MAVLink message ids:
#: GLOBAL_POSITION_INT, ATTITUDE, VFR_HUD, MISSION_CURRENT, SYS_STATUS). HEARTBEAT is always
#: 1 Hz. ArduPilot keeps intervals set this way until reboot, per link.
DEFAULT_TELEMETRY_RATES_HZ: Mapping[int, float] = MappingProxyType(
    {
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 50.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 2.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    }
)


def telemetry_requests(
    target_system: int,
    target_component: int,
    rates_hz: Mapping[int, float] = DEFAULT_TELEMETRY_RATES_HZ,
) -> list[MavMessage]:
    """One SET_MESSAGE_INTERVAL per stream (submit them all: PendingCommands queues them)."""
    return [
        set_message_rate(target_system, target_component, msg_id, rate)
        for msg_id, rate in rates_hz.items()
    ]


def rejoin_mission(target_system: int, target_component: int, seq: int) -> list[MavMessage]:
    """Hand the vehicle back to AUTO heading for mission item ``seq``: send in this order.

    1. MAV_CMD_DO_SET_MISSION_CURRENT(seq) while still in GUIDED: ArduPilot's mission is
       not running, so it only moves the current nav command to ``seq`` ("so that if the
       user resumes the mission it will begin at the specified index", AP_Mission).
    2. MAV_CMD_DO_SET_MODE AUTO: AUTO resumes at that item, flying straight to it.

    Wait for the first ACK before sending the second. Then check MISSION_CURRENT == seq: with
    MIS_RESTART=1 entering AUTO restarts the mission, and DO_SET_MISSION_CURRENT must be sent
    again (in AUTO it takes effect at once).
    """
    if seq < 1:
        raise InvalidCommandError(f"rejoin seq must be >= 1 (0 is home), got {seq}")
    return [
        set_mission_current(target_system, target_component, seq),
        set_mode(target_system, target_component, "AUTO"),
    ]


# -- COMMAND_ACK tracking ----------------------------------------------------------------------


class CommandOutcome(enum.Enum):
    ACCEPTED = "accepted"
    REFUSED = "refused"  #: any final MAV_RESULT other than ACCEPTED; see result_name
    TIMED_OUT = "timed_out"  #: no final ACK after all retries
    SUPERSEDED = "superseded"  #: replaced by a newer submit(..., supersede=True)
    CANCELLED = "cancelled"  #: dropped by cancel_all() (e.g. link lost)


@dataclass(frozen=True)
class CommandResult:
    """Final result of one submitted command."""

    command: int
    command_name: str
    target_system: int
    target_component: int
    outcome: CommandOutcome
    result: int | None  #: MAV_RESULT; None when no final ACK came
    result_name: str | None
    attempts: int  #: transmissions made (1 = no retry, 0 = never sent)
    submitted_s: float  #: when submit() was called (queued commands wait before sending)
    finished_s: float
    tag: str | None = None
    result_param2: int = 0  #: command-specific extra error info from the ACK
    #: param1..param7 of the command as sent (COMMAND_INT: x, y, z as sent), so a caller
    #: can tell apart several commands of one MAV_CMD (e.g. SET_MESSAGE_INTERVAL per stream).
    params: tuple[float, ...] = ()

    @property
    def accepted(self) -> bool:
        return self.outcome is CommandOutcome.ACCEPTED

    def describe(self) -> str:
        """One log line, e.g. ``MAV_CMD_DO_SET_MODE refused: MAV_RESULT_DENIED (1 attempt)``."""
        what = self.outcome.value
        if self.outcome is CommandOutcome.REFUSED:
            what = f"refused: {self.result_name}"
        tag = f" [{self.tag}]" if self.tag else ""
        n = "attempt" if self.attempts == 1 else "attempts"
        return f"{self.command_name}{tag} {what} ({self.attempts} {n})"


@dataclass(frozen=True)
class CommandProgress:
    """A MAV_RESULT_IN_PROGRESS ACK: retries stop, the final ACK is awaited."""

    command: int
    command_name: str
    progress_pct: int | None  #: None when the vehicle reports 255 (unknown)
    now_s: float
    tag: str | None = None


CommandEvent = CommandResult | CommandProgress


@dataclass(frozen=True)
class CommandStep:
    """What a :class:`PendingCommands` call produced: messages to send and events."""

    send: tuple[MavMessage, ...] = ()
    events: tuple[CommandEvent, ...] = ()


@dataclass(frozen=True)
class PendingCommandStats:
    """The counts of a :class:`PendingCommands` (its ``stats``)."""

    submitted: int = 0
    retransmissions: int = 0
    unmatched_acks: int = 0


@dataclass
class _Pending:
    msg: MavMessage
    submitted_s: float
    deadline_s: float
    attempts: int
    tag: str | None
    in_progress: bool = False


_Key = tuple[int, int, int]


class PendingCommands:
    """Send COMMAND_LONG / COMMAND_INT, match COMMAND_ACK, retry, and report results.

    Follows the MAVLink command protocol: COMMAND_ACK names only the MAV_CMD, so at most one
    command per (target, MAV_CMD) is in flight; further submits of the same command wait in
    a FIFO and go out when the previous one finishes (e.g. several SET_MESSAGE_INTERVALs),
    unless ``supersede=True`` (e.g. mode changes: only the newest matters). On timeout a
    command is resent: COMMAND_LONG with ``confirmation`` incremented, so the vehicle can
    tell a retransmission from a new command; COMMAND_INT has no such field and is resent as
    is. MAV_RESULT_IN_PROGRESS stops retransmission and waits up to ``in_progress_timeout_s``
    after the last progress ACK for the final result.

    ``src_system`` and ``src_component`` are our own ids: ACKs addressed to another GCS
    (a non-zero ``target_system`` or ``target_component`` that is not ours) are ignored.
    ArduPilot addresses each ACK to the sender of its command, and MAVProxy in front of
    several autopilots is a GCS of the same system id 255 (component 230) whose own
    commands' ACKs reach our link too.
    """

    def __init__(
        self,
        *,
        timeout_s: float = 1.0,
        retries: int = 3,
        in_progress_timeout_s: float = 10.0,
        src_system: int = 255,
        src_component: int = 190,
    ) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"command timeout_s must be > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"command retries must be >= 0, got {retries}")
        if not in_progress_timeout_s > 0.0:
            raise ValueError(
                f"command in_progress_timeout_s must be > 0, got {in_progress_timeout_s}"
            )
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.in_progress_timeout_s = float(in_progress_timeout_s)
        self.src_system = src_system
        self.src_component = src_component
        self._pending: dict[_Key, _Pending] = {}
        self._queued: dict[_Key, deque[_Pending]] = {}
        self._stats: dict[str, int] = dict.fromkeys(PendingCommandStats.__dataclass_fields__, 0)

    @property
    def stats(self) -> PendingCommandStats:
        return PendingCommandStats(**self._stats)

    @property
    def pending_count(self) -> int:
        """Commands in flight (sent, awaiting their ACK)."""
        return len(self._pending)

    @property
    def queued_count(self) -> int:
        """Commands waiting for an earlier command of the same MAV_CMD to finish."""
        return sum(len(q) for q in self._queued.values())

    def is_pending(self, command: int, target_system: int, target_component: int) -> bool:
        return (target_system, target_component, command) in self._pending

    @property
    def next_deadline_s(self) -> float | None:
        if not self._pending:
            return None
        return min(p.deadline_s for p in self._pending.values())

    def submit(
        self,
        msg: MavMessage,
        now_s: float,
        *,
        tag: str | None = None,
        supersede: bool = False,
    ) -> CommandStep:
        """Track ``msg`` (a COMMAND_LONG or COMMAND_INT); send it now or queue it.

        With ``supersede``, any in-flight or queued command with the same MAV_CMD and target
        is dropped (reported as :attr:`CommandOutcome.SUPERSEDED`) and ``msg`` goes out now.
        """
        kind = msg.get_type()
        if kind not in ("COMMAND_LONG", "COMMAND_INT"):
            raise InvalidCommandError(f"only COMMAND_LONG or COMMAND_INT are tracked, not {kind}")
        key = (int(msg.target_system), int(msg.target_component), int(msg.command))
        if kind == "COMMAND_LONG" and msg.confirmation != 0:
            msg = _with_confirmation(msg, 0)
        self._stats["submitted"] += 1
        entry = _Pending(msg, now_s, now_s + self.timeout_s, 0, tag)
        events: list[CommandEvent] = []
        if supersede:
            old = self._pending.pop(key, None)
            if old is not None:
                events.append(self._result(key, old, CommandOutcome.SUPERSEDED, None, now_s))
            for q in self._queued.pop(key, deque()):
                events.append(self._result(key, q, CommandOutcome.SUPERSEDED, None, now_s))
        elif key in self._pending:
            self._queued.setdefault(key, deque()).append(entry)
            return CommandStep()
        return CommandStep(send=(self._launch(key, entry, now_s),), events=tuple(events))

    def cancel(
        self, command: int, target_system: int, target_component: int, now_s: float
    ) -> CommandStep:
        """Forget the in-flight and queued ``command`` to the target (no more retries),
        reporting each as :attr:`CommandOutcome.CANCELLED`."""
        key = (target_system, target_component, command)
        events = []
        old = self._pending.pop(key, None)
        if old is not None:
            events.append(self._result(key, old, CommandOutcome.CANCELLED, None, now_s))
        for q in self._queued.pop(key, deque()):
            events.append(self._result(key, q, CommandOutcome.CANCELLED, None, now_s))
        return CommandStep(events=tuple(events))

    def cancel_all(self, now_s: float) -> CommandStep:
        """Forget every in-flight and queued command (e.g. on link loss), reporting each."""
        events = [
            self._result(k, p, CommandOutcome.CANCELLED, None, now_s)
            for k, p in self._pending.items()
        ]
        for k, q in self._queued.items():
            events += [self._result(k, p, CommandOutcome.CANCELLED, None, now_s) for p in q]
        self._pending.clear()
        self._queued.clear()
        return CommandStep(events=tuple(events))

    def on_message(self, msg: MavMessage, now_s: float) -> CommandStep:
        """Feed any received message; only COMMAND_ACK is looked at."""
        if msg.get_type() != "COMMAND_ACK":
            return CommandStep()
        ack_target = int(getattr(msg, "target_system", 0) or 0)
        ack_component = int(getattr(msg, "target_component", 0) or 0)
        if ack_target not in (0, self.src_system) or ack_component not in (0, self.src_component):
            self._stats["unmatched_acks"] += 1
            return CommandStep()
        key = self._match(msg)
        if key is None:
            self._stats["unmatched_acks"] += 1
            return CommandStep()
        pending = self._pending[key]
        result = int(msg.result)
        if result == mavlink.MAV_RESULT_IN_PROGRESS:
            pending.in_progress = True
            pending.deadline_s = now_s + self.in_progress_timeout_s
            progress = int(getattr(msg, "progress", 255))
            return CommandStep(
                events=(
                    CommandProgress(
                        key[2],
                        command_name(key[2]),
                        None if progress == 255 else progress,
                        now_s,
                        pending.tag,
                    ),
                )
            )
        outcome = (
            CommandOutcome.ACCEPTED
            if result == mavlink.MAV_RESULT_ACCEPTED
            else CommandOutcome.REFUSED
        )
        event = self._result(
            key,
            pending,
            outcome,
            result,
            now_s,
            result_param2=int(getattr(msg, "result_param2", 0) or 0),
        )
        return CommandStep(send=self._finish(key, now_s), events=(event,))

    def poll(self, now_s: float) -> CommandStep:
        """Retransmit commands whose ACK is overdue; report the ones out of retries."""
        send: list[MavMessage] = []
        events: list[CommandEvent] = []
        for key, p in list(self._pending.items()):
            if now_s < p.deadline_s:
                continue
            if p.in_progress or p.attempts > self.retries:
                events.append(self._result(key, p, CommandOutcome.TIMED_OUT, None, now_s))
                send += self._finish(key, now_s)
                continue
            if p.msg.get_type() == "COMMAND_LONG":
                p.msg = _with_confirmation(p.msg, min(p.attempts, 255))
            p.attempts += 1
            p.deadline_s = now_s + self.timeout_s
            self._stats["retransmissions"] += 1
            send.append(p.msg)
        return CommandStep(send=tuple(send), events=tuple(events))

    def _launch(self, key: _Key, entry: _Pending, now_s: float) -> MavMessage:
        entry.attempts = 1
        entry.deadline_s = now_s + self.timeout_s
        self._pending[key] = entry
        return entry.msg

    def _finish(self, key: _Key, now_s: float) -> tuple[MavMessage, ...]:
        """Retire the in-flight command for ``key``; launch the next queued one, if any."""
        del self._pending[key]
        q = self._queued.get(key)
        if not q:
            self._queued.pop(key, None)
            return ()
        nxt = q.popleft()
        if not q:
            del self._queued[key]
        return (self._launch(key, nxt, now_s),)

    def _match(self, ack: MavMessage) -> _Key | None:
        command = int(ack.command)
        src_sys, src_comp = ack.get_srcSystem(), ack.get_srcComponent()
        # Exact target first, then broadcast targets (0 = any system/component).
        for key in (
            (src_sys, src_comp, command),
            (src_sys, 0, command),
            (0, 0, command),
        ):
            if key in self._pending:
                return key
        return None

    def _result(
        self,
        key: _Key,
        p: _Pending,
        outcome: CommandOutcome,
        result: int | None,
        now_s: float,
        result_param2: int = 0,
    ) -> CommandResult:
        return CommandResult(
            command=key[2],
            command_name=command_name(key[2]),
            target_system=key[0],
            target_component=key[1],
            outcome=outcome,
            result=result,
            result_name=None if result is None else result_name(result),
            attempts=p.attempts,
            submitted_s=p.submitted_s,
            finished_s=now_s,
            tag=p.tag,
            result_param2=result_param2,
            params=_command_params(p.msg),
        )


def _command_params(msg: MavMessage) -> tuple[float, ...]:
    if msg.get_type() == "COMMAND_INT":
        names = ("param1", "param2", "param3", "param4", "x", "y", "z")
    else:
        names = ("param1", "param2", "param3", "param4", "param5", "param6", "param7")
    return tuple(float(getattr(msg, n)) for n in names)


def _with_confirmation(msg: MavMessage, confirmation: int) -> MavMessage:
    """A copy of a COMMAND_LONG with another ``confirmation`` (pymavlink caches packed bytes)."""
    fields: dict[str, Any] = {name: getattr(msg, name) for name in msg.get_fieldnames()}
    fields["confirmation"] = confirmation
    return mavlink.MAVLink_command_long_message(**fields)
