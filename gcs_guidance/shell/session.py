"""The guidance session's decisions, sans I/O: commanding the vehicle, reading its
telemetry for the engine, and reading control and injection messages from the bus.

Pure: the engine's requests, command results, vehicle state, bus payloads and ``now_s`` (the
service's clock) in; typed actions and parsed values out. Nothing here reads a clock, opens
a socket or sends a byte. The service
(``shell/service.py``) carries each action out on its link, in the order given:

- ``Submit``: a COMMAND_LONG / COMMAND_INT for the ``PendingCommands`` (ACKed, retried);
- ``Send``: a message with no ACK (roll targets, the MISSION_SET_CURRENT fallback);
- ``CancelRepositions``: no DO_REPOSITION retry may follow a hand-back.

What it decides:

- The hand-back to AUTO (``HandBack``): the steps of ``protocol.commands.rejoin_mission``,
  the current mission item first, AUTO only once that item's request has its result, so the
  vehicle never resumes at a stale item behind it. A typed state (``HandBackIdle``,
  ``AwaitingItem``) replaces matching command tags.
- The mode-request rate limit (``protocol.limits.ModeRequestLimiter``) applied to what the
  engine asks for: a hand-back's AUTO is counted when its item is requested, so no item
  goes out without room for its AUTO.
- The downloaded mission as the engine's waypoints, altitudes by frame
  (``mission_waypoints``, ``mission_item_down_m``).
- The engine's ``Telemetry`` from the tracked ``VehicleState`` (``telemetry_from_state``).
- Control (``parse_control``) and injection (``parse_topic_injection``) messages: a bad one
  is a typed rejection or an ``InjectionError`` with the reason, never a crash.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from gcs_guidance.core.engine import (
    Reposition,
    Request,
    RollCommand,
    SetMissionCurrent,
    SetMode,
    Telemetry,
    Waypoint,
)
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavMessage, mavlink
from gcs_guidance.protocol.limits import ModeRequestLimiter
from gcs_guidance.protocol.mission import MissionItem
from gcs_guidance.protocol.vehicle import VehicleState
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.injection import MAX_PAYLOAD_BYTES, Injection, parse_injection

log = logging.getLogger("gcs_guidance.service")

#: Mission-item frames whose altitude is AMSL (MAV_FRAME_GLOBAL = 0, MAV_FRAME_GLOBAL_INT =
#: 5); every other position frame the service reads is relative to home.
ABSOLUTE_ALTITUDE_FRAMES = frozenset({mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT})


def mission_item_down_m(
    frame: int, alt_m: float, origin_alt_amsl_m: float, home_alt_amsl_m: float
) -> float:
    """NED down (m, from the scenario origin) of a mission item's altitude ``alt_m``, by its
    ``frame``: AMSL for MAV_FRAME_GLOBAL(_INT), above home for the relative frames."""
    if frame in ABSOLUTE_ALTITUDE_FRAMES:
        return -(float(alt_m) - origin_alt_amsl_m)
    return -(float(alt_m) + home_alt_amsl_m - origin_alt_amsl_m)


def mission_waypoints(
    items: Sequence[MissionItem], origin: Origin, home_alt_amsl_m: float
) -> list[Waypoint]:
    """The waypoints the engine guards, NED from ``origin``: the downloaded mission's
    NAV_WAYPOINTs with a position, home (item 0) left out."""
    wps = []
    for item in items:
        if item.seq == 0 or not item.is_nav_waypoint:
            continue
        if item.lat_deg is None or item.lon_deg is None:
            continue
        n, e, _ = origin.geodetic_to_ned(item.lat_deg, item.lon_deg, origin.alt_m)
        down_m = mission_item_down_m(item.frame, item.alt_m, origin.alt_m, home_alt_amsl_m)
        wps.append(Waypoint(item.seq, (n, e, down_m)))
    return wps


def takeoff_seqs(items: Sequence[MissionItem]) -> list[int]:
    """The NAV_TAKEOFF items (the engine does not take the vehicle during a takeoff)."""
    return [i.seq for i in items if i.command == mavlink.MAV_CMD_NAV_TAKEOFF]


# -- actions -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Submit:
    """Submit ``msg`` to the pending commands (``supersede``: only the newest matters)."""

    msg: MavMessage
    tag: str
    supersede: bool = True


@dataclass(frozen=True)
class Send:
    """Send ``msg`` as is (no ACK expected)."""

    msg: MavMessage


@dataclass(frozen=True)
class CancelRepositions:
    """Forget the in-flight DO_REPOSITION to ``target`` (no retry after a hand-back)."""

    target: tuple[int, int]


Action = Submit | Send | CancelRepositions


# -- the hand-back -------------------------------------------------------------------------


@dataclass(frozen=True)
class HandBackIdle:
    """No hand-back under way."""


@dataclass(frozen=True)
class AwaitingItem:
    """DO_SET_MISSION_CURRENT(``seq``) is out; AUTO follows its result."""

    seq: int
    reason: str


HandBackState = HandBackIdle | AwaitingItem

#: Modes a hand-back's AUTO may follow: the one the service set (GUIDED) and AUTO itself.
HAND_BACK_FROM_MODES = frozenset({"GUIDED", "AUTO"})


class HandBack:
    """The two steps of ``commands.rejoin_mission`` with the wait between them.

    ``begin`` sends step one (the current item) and waits; ``on_item_result`` takes the
    DO_SET_MISSION_CURRENT's final result and sends step two (AUTO). A refused or unanswered
    DO_SET_MISSION_CURRENT (older firmware) is followed by the MISSION_SET_CURRENT message,
    which has no ACK, before AUTO. A superseded one means a newer item request is already on
    its way: AUTO follows at once, without the fallback.
    """

    def __init__(self) -> None:
        self.state: HandBackState = HandBackIdle()

    def begin(self, target: tuple[int, int], seq: int, reason: str) -> list[Action]:
        """Step one towards item ``seq`` (>= 1) of the vehicle ``target``."""
        item_request = cmds.rejoin_mission(*target, seq)[0]
        # The state is set before the request is submitted: submitting supersedes an older
        # request, whose result (``on_item_result``) then completes this hand-back.
        self.state = AwaitingItem(seq, reason)
        return [Submit(item_request, f"mission current {seq}")]

    def on_item_result(
        self,
        result: cmds.CommandResult,
        target: tuple[int, int] | None,
        link_ok: bool,
        vehicle_mode: str | None = None,
    ) -> list[Action]:
        """Step two, after the final result of a DO_SET_MISSION_CURRENT; ``target`` None
        (no vehicle) or a lost link abandons the hand-back, and so does a ``vehicle_mode``
        the service did not set (anything but GUIDED or AUTO; None: not known)."""
        state, self.state = self.state, HandBackIdle()
        if not isinstance(state, AwaitingItem) or target is None or not link_ok:
            return []
        if vehicle_mode is not None and vehicle_mode not in HAND_BACK_FROM_MODES:
            # The pilot (or a failsafe) chose this mode between the item request and its
            # ACK: AUTO now would override them.
            log.info("not requesting AUTO at item %d: %s is active", state.seq, vehicle_mode)
            return []
        out: list[Action] = []
        if not result.accepted and result.outcome is not cmds.CommandOutcome.SUPERSEDED:
            out.append(Send(cmds.mission_set_current(*target, state.seq)))
        log.info("requesting AUTO at item %d: %s", state.seq, state.reason)
        auto = cmds.rejoin_mission(*target, state.seq)[1]
        out.append(Submit(auto, "mode AUTO"))
        return out


def is_item_result(result: cmds.CommandResult) -> bool:
    """Whether ``result`` is the final result of a hand-back's item request."""
    return bool(result.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT)


def back_in_auto(mode: str | None, mission_seq: int | None, seq: int) -> bool:
    """The hand-back to item ``seq`` is done: the vehicle is in AUTO at the item or past it
    (AUTO has taken the leg back)."""
    return mode == "AUTO" and (mission_seq or 0) >= seq


# -- the engine's requests -----------------------------------------------------------------


@dataclass
class RequestDispatcher:
    """Turns the engine's requests into MAVLink actions for the vehicle ``target``, within
    the mode-request limit, and runs the hand-back. ``took_vehicle``: the service asked for
    GUIDED at least once (so it owes the vehicle a hand-back on exit)."""

    origin: Origin
    mode_limiter: ModeRequestLimiter = field(default_factory=ModeRequestLimiter)
    hand_back: HandBack = field(default_factory=HandBack)
    took_vehicle: bool = False

    def execute(
        self,
        requests: Sequence[Request],
        target: tuple[int, int],
        time_boot_s: float,
        now_s: float,
    ) -> list[Action]:
        """The actions for ``requests`` of one engine step, in order; ``time_boot_s`` is the
        telemetry's vehicle time (roll targets carry it)."""
        out: list[Action] = []
        sets_current = any(isinstance(c, SetMissionCurrent) for c in requests)
        if any(
            isinstance(c, SetMissionCurrent) or (isinstance(c, SetMode) and c.mode == "AUTO")
            for c in requests
        ):
            out.append(CancelRepositions(target))
        ts, tc = target
        for c in requests:
            if isinstance(c, SetMode) and c.mode == "AUTO" and sets_current:
                continue  # the hand-back sends it once the item is set
            if isinstance(c, SetMode):
                if not self.mode_limiter.allow(c.mode, now_s):
                    continue  # the engine asks again while it still wants the mode
                if c.mode == "GUIDED":
                    self.took_vehicle = True
                log.info("requesting %s: %s", c.mode, c.reason)
                out.append(Submit(cmds.set_mode(ts, tc, c.mode), f"mode {c.mode}"))
            elif isinstance(c, SetMissionCurrent):
                # The AUTO that follows the item is counted now: no item without its AUTO.
                if not self.mode_limiter.allow("AUTO", now_s):
                    continue  # the engine hands back again after its rejoin timeout
                reason = next((m.reason for m in requests if isinstance(m, SetMode)), "")
                out += self.hand_back.begin(target, c.seq, reason)
            elif isinstance(c, Reposition):
                lat, lon, alt = self.origin.ned_to_geodetic(*c.pos_ned)
                rel_alt_m = alt - self.origin.alt_m  # DO_REPOSITION's frame: above home
                out.append(Submit(cmds.reposition(ts, tc, lat, lon, rel_alt_m), "reposition"))
            elif isinstance(c, RollCommand):
                boot_ms = int(time_boot_s * 1000) & 0xFFFFFFFF  # time_boot_ms wraps at 2**32
                out.append(Send(cmds.roll_target(ts, tc, c.roll_rad, time_boot_ms=boot_ms)))
        return out

    def hand_back_on_exit(self, target: tuple[int, int], seq: int) -> list[Action]:
        """Shutting down: item ``seq`` first, AUTO once it is acknowledged (as in flight;
        not rate-limited: it is the last thing the service asks for). As in flight, no
        DO_REPOSITION retry may follow: in AUTO it would put ArduPlane back in GUIDED."""
        return [
            CancelRepositions(target),
            *self.hand_back.begin(target, seq, "service shutting down"),
        ]


# -- telemetry -----------------------------------------------------------------------------

#: Ground speed (m/s) above which the velocity's direction is the course; slower, the heading
#: stands in (a vehicle hovering in wind has no meaningful course over ground).
COURSE_FROM_VELOCITY_MIN_MPS = 1.0
#: Airspeed (m/s) below which the airspeed sensor is not believed (on the ground, or no
#: sensor): the ground speed, at least this much, stands in.
AIRSPEED_MIN_BELIEVED_MPS = 1.0


def telemetry_from_state(st: VehicleState | None, origin: Origin) -> Telemetry | None:
    """The engine's telemetry from the tracked vehicle: NED from ``origin``, vehicle time;
    None until position, attitude and time have arrived. Raises InvalidInputError for a
    non-finite value (the caller drops that sample)."""
    if (
        st is None
        or st.lat_deg is None
        or st.lon_deg is None
        or st.alt_amsl_m is None
        or st.roll_rad is None
        or st.time_boot_s is None
    ):
        return None
    n, e, d = origin.geodetic_to_ned(st.lat_deg, st.lon_deg, st.alt_amsl_m)
    vn, ve, _ = st.vel_ned_mps or (0.0, 0.0, 0.0)
    ground_mps = math.hypot(vn, ve)
    course = (
        math.atan2(ve, vn)
        if ground_mps > COURSE_FROM_VELOCITY_MIN_MPS
        else float(st.yaw_rad or 0.0)
    )
    airspeed = (
        st.airspeed_mps
        if st.airspeed_mps and st.airspeed_mps > AIRSPEED_MIN_BELIEVED_MPS
        else max(ground_mps, AIRSPEED_MIN_BELIEVED_MPS)
    )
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


# -- bus messages: control and injection ---------------------------------------------------


@dataclass(frozen=True)
class ControlRequest:
    """A valid control message: ``{"avoidance": "on" | "off"}``."""

    avoidance: str

    @property
    def avoidance_enabled(self) -> bool:
        return self.avoidance == "on"


@dataclass(frozen=True)
class ControlRejected:
    """An invalid control message and why."""

    reason: str


def parse_control(payload: bytes | str) -> ControlRequest | ControlRejected:
    """A control message (JSON, at most ``MAX_PAYLOAD_BYTES``) or the reason it is refused;
    never raises on bad input."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return ControlRejected(f"payload of {len(payload)} bytes is too large")
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes) else payload
        doc = json.loads(text)
    except RecursionError:  # nesting deeper than the parser's stack: hostile input
        return ControlRejected("invalid JSON: nested too deeply")
    except (UnicodeDecodeError, ValueError) as exc:
        return ControlRejected(f"invalid JSON: {exc}")
    if not isinstance(doc, dict):
        return ControlRejected("message must be a JSON object")
    unknown = sorted(set(doc) - {"avoidance"})
    if unknown:
        return ControlRejected(f"unknown field(s) {', '.join(unknown)} (known: avoidance)")
    value = doc.get("avoidance")
    if value not in ("on", "off"):
        return ControlRejected(f'avoidance: must be "on" or "off", got {value!r}')
    return ControlRequest(value)


#: The injection ops each bus topic accepts (``parse_topic_injection``'s ``op_hint``).
TOPIC_OPS = {"set": ("set",), "add": ("add", "move"), "remove": ("remove",)}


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


def parse_topic_injection(payload: bytes | str, op_hint: str | None = None) -> Injection:
    """An injection message (JSON) as it arrived on a topic implying ``op_hint``: a message
    without ``op`` takes it, and one with another op is rejected, except that ``move`` is
    accepted where ``add`` is expected (the add topic adds or moves). Raises InjectionError
    with the reason."""
    allowed = TOPIC_OPS.get(op_hint, (op_hint,)) if op_hint is not None else None
    if op_hint is not None:
        payload = _with_default_op(payload, op_hint)
    injection = parse_injection(payload)
    if allowed is not None and injection.op not in allowed:
        raise InjectionError(
            getattr(injection, "obstacle_id", None),
            f"topic expects op {' or '.join(map(repr, allowed))}, message has {injection.op!r}",
        )
    return injection


def injection_obstacle_id(injection: Injection) -> str | None:
    """The obstacle an injection names (None for a whole-world ``set``)."""
    return getattr(injection, "obstacle_id", None) or getattr(
        getattr(injection, "obstacle", None), "id", None
    )
