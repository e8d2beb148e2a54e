"""Vehicle side of MAVLink, sans I/O: messages and ``now`` in, messages to send out.

``VehicleProtocol.handle(link, msg, now)`` answers one parsed message; ``poll(now)`` returns
what is due by ``now``: telemetry streams (per link, as ArduPilot keeps rates per channel),
events of the autopilot (STATUSTEXT, MISSION_ITEM_REACHED, MISSION_CURRENT) and mission-upload
retries. ``now`` is simulated time in seconds; nothing here reads a clock. Each output is a
``(link_id, message)`` pair, link ``None`` meaning every link.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mav

from mavcommon.quaternion import quaternion_roll
from sitl.core.autopilot import (
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    Autopilot,
    Collision,
    MissionCurrentSet,
    Mode,
    ModeSwitched,
    StatusTextSent,
    WaypointReached,
)
from sitl.core.mission import (
    FRAME_GLOBAL,
    FRAME_MISSION,
    MISSION_TYPE_MISSION,
    POSITION_FRAMES,
    StoredItem,
)
from sitl.errors import ParameterError
from sitl.protocol.codec import Message
from sitl.protocol.telemetry import ONE_SHOT, STREAMS, mission_current

Outbound = tuple[int | None, Message]

#: Seconds (simulated) the vehicle waits for the next item of an upload before asking again.
UPLOAD_RETRY_S = 1.0
#: Requests for one item before the vehicle gives the upload up.
UPLOAD_MAX_TRIES = 5
#: Mission items the vehicle stores (home included).
MAX_MISSION_ITEMS = 724
#: Forced disarm magic number (MAV_CMD_COMPONENT_ARM_DISARM param2).
FORCE_DISARM_MAGIC = 21196
#: Fastest airspeed DO_CHANGE_SPEED may ask for (m/s; the top of AIRSPEED_CRUISE's range).
MAX_AIRSPEED_MPS = 50.0
_EPS = 1e-6
_STATUSTEXT_LEN = 50
_STATUSTEXT_MAX_CHUNKS = 30
#: ArduPilot's default SCHED_LOOP_RATE for Plane (AP_Scheduler: 400 for Copter and Sub,
#: 50 for everything else; ArduPlane raises it to 300 only with Q_ENABLE) and the range the
#: scheduler clamps it to at boot.
LOOP_RATE_MIN_HZ = 50
LOOP_RATE_MAX_HZ = 2000


@dataclass(slots=True)
class ProtocolCounters:
    """Messages the protocol dropped or did not act on."""

    other_target: int = 0
    from_self: int = 0
    ignored: int = 0
    #: Packets the link's signing refused (unsigned, wrongly signed, replayed).
    signing_rejected: int = 0


@dataclass(slots=True)
class _LinkState:
    intervals: dict[int, float | None] = field(default_factory=dict)
    next_due: dict[int, float] = field(default_factory=dict)
    next_any_s: float = 0.0


@dataclass(slots=True)
class _Upload:
    link: int
    sysid: int
    compid: int
    mission_type: int
    count: int
    items: list[StoredItem]
    deadline_s: float
    tries: int = 1


class VehicleProtocol:
    """ArduPlane-like MAVLink behaviour of one vehicle (sysid/compid) over any number of links."""

    def __init__(self, autopilot: Autopilot, sysid: int = 1, compid: int = 1) -> None:
        self.ap = autopilot
        self.sysid = sysid
        self.compid = compid
        self.counters = ProtocolCounters()
        self._links: dict[int, _LinkState] = {}
        self._upload: _Upload | None = None
        self._statustext_id = 0
        self._signing_announced = False
        autopilot.params.set("SYSID_THISMAV", sysid, force=True)
        # ArduPilot reads SCHED_LOOP_RATE once, when the scheduler starts: a PARAM_SET takes
        # effect at the next reboot. The stub never reboots, so it is read here, at "boot".
        loop_rate_hz = min(
            max(int(autopilot.params["SCHED_LOOP_RATE"]), LOOP_RATE_MIN_HZ), LOOP_RATE_MAX_HZ
        )
        self.loop_period_us = 1_000_000 // loop_rate_hz
        self._dispatch = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mav.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mav.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mav.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_set_position_target,
            mav.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
            mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_mission_request,
            mav.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_mission_request,
            mav.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            mav.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_mission_item,
            mav.MAVLINK_MSG_ID_MISSION_ITEM: self._on_mission_item,
            mav.MAVLINK_MSG_ID_MISSION_ACK: self._on_mission_ack,
            mav.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            mav.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_mission_set_current,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            mav.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mav.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
        }

    # -- links -------------------------------------------------------------------------------

    def add_link(self, link: int, now: float) -> None:
        """Start streaming the default telemetry on ``link``."""
        st = _LinkState()
        for mid, stream in STREAMS.items():
            st.intervals[mid] = stream.default_interval_s
            if stream.default_interval_s is not None:
                st.next_due[mid] = now
        st.next_any_s = now
        self._links[link] = st

    def remove_link(self, link: int) -> None:
        self._links.pop(link, None)
        if self._upload is not None and self._upload.link == link:
            self._upload = None

    @property
    def links(self) -> tuple[int, ...]:
        return tuple(self._links)

    def set_interval(self, link: int, msg_id: int, interval_s: float | None, now: float) -> None:
        """Stream ``msg_id`` on ``link`` every ``interval_s`` (None stops it)."""
        st = self._links[link]
        st.intervals[msg_id] = interval_s
        if interval_s is None:
            st.next_due.pop(msg_id, None)
        else:
            st.next_due[msg_id] = now
            st.next_any_s = min(st.next_any_s, now)

    # -- polling -----------------------------------------------------------------------------

    def poll(self, now: float) -> list[Outbound]:
        """Everything due by ``now``: autopilot events, upload retries, telemetry."""
        out: list[Outbound] = []
        if self.ap.events:
            self._events(out)
        up = self._upload
        if up is not None and now >= up.deadline_s:
            self._upload_timeout(up, now, out)
        cache: dict[int, Message] = {}
        for link, st in self._links.items():
            if now + _EPS < st.next_any_s:
                continue
            nxt = math.inf
            due_map = st.next_due
            for mid, due in due_map.items():
                if due <= now + _EPS:
                    msg = cache.get(mid)
                    if msg is None:
                        msg = cache[mid] = STREAMS[mid].build(self.ap, now)
                    out.append((link, msg))
                    interval = st.intervals[mid] or 0.0
                    due += interval
                    if due <= now + _EPS:
                        due = now + interval
                    due_map[mid] = due
                nxt = min(nxt, due_map[mid])
            st.next_any_s = nxt
        return out

    def _events(self, out: list[Outbound]) -> None:
        for ev in self.ap.drain_events():
            if isinstance(ev, StatusTextSent):
                out += self._statustext(None, ev.severity, ev.text)
            elif isinstance(ev, WaypointReached):
                out.append((None, mav.MAVLink_mission_item_reached_message(ev.seq)))
            elif isinstance(ev, MissionCurrentSet):
                out.append((None, mission_current(self.ap, self.ap.time_s)))
            elif isinstance(ev, Collision):
                n, e, d = ev.pos_ned
                text = f"Collision with obstacle {ev.obstacle_id} at N{n:.0f} E{e:.0f} U{-d:.0f}"
                out += self._statustext(None, SEVERITY_CRITICAL, text)
            elif isinstance(ev, ModeSwitched):
                out.append((None, STREAMS[mav.MAVLINK_MSG_ID_HEARTBEAT].build(self.ap, 0.0)))

    # -- signing -----------------------------------------------------------------------------

    def signing_rejected(self, kind: str, msg_name: str, count: int = 1) -> list[Outbound]:
        """``count`` packets were refused by the link's MAVLink 2 signing (``kind``:
        unsigned, bad signature, replayed); the first refusal is announced once, in a
        STATUSTEXT WARNING to every link, so the ground station learns that someone without
        the key is talking to the vehicle. The rest are only counted."""
        self.counters.signing_rejected += count
        if self._signing_announced:
            return []
        self._signing_announced = True
        text = f"Signing: rejected {kind} {msg_name}"
        return self._statustext(None, mav.MAV_SEVERITY_WARNING, text)

    # -- receiving ---------------------------------------------------------------------------

    def handle(self, link: int, msg: Message, now: float) -> list[Outbound]:
        """Answer one parsed message that arrived on ``link`` at simulated time ``now``."""
        if msg.get_srcSystem() == self.sysid:
            self.counters.from_self += 1
            return []
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.sysid):
            self.counters.other_target += 1
            return []
        tcomp = getattr(msg, "target_component", 0)
        if tcomp not in (0, self.compid) and target != 0:
            self.counters.other_target += 1
            return []
        handler = self._dispatch.get(msg.get_msgId())
        if handler is None:
            self.counters.ignored += 1
            return []
        out: list[Outbound] = []
        handler(link, msg, now, out)
        return out

    def _on_heartbeat(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        # ArduPilot counts heartbeats of SYSID_MYGCS; we take any ground station's as well.
        if msg.type == mav.MAV_TYPE_GCS or msg.get_srcSystem() == self.ap.params["SYSID_MYGCS"]:
            self.ap.gcs_heartbeat()

    def _on_timesync(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        if msg.tc1 == 0:
            out.append((link, mav.MAVLink_timesync_message(int(now * 1e9), msg.ts1)))

    # -- commands ----------------------------------------------------------------------------

    def _ack(self, link: int, msg: Message, command: int, result: int, out: list[Outbound]) -> None:
        out.append(
            (
                link,
                mav.MAVLink_command_ack_message(
                    command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                ),
            )
        )

    def _on_command_long(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        loc = None
        if msg.command == mav.MAV_CMD_DO_REPOSITION:
            # COMMAND_LONG carries no frame: latitude/longitude in degrees, altitude AMSL.
            loc = (msg.param5, msg.param6, msg.param7, FRAME_GLOBAL)
        result = self._command_checked(link, msg.command, p, loc, now, out)
        self._ack(link, msg, msg.command, result, out)

    def _on_command_int(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        loc = (msg.x * 1e-7, msg.y * 1e-7, msg.z, msg.frame)
        result = self._command_checked(link, msg.command, p, loc, now, out)
        self._ack(link, msg, msg.command, result, out)

    def _command_checked(
        self,
        link: int,
        command: int,
        p: tuple[float, ...],
        loc: tuple[float, float, float, int] | None,
        now: float,
        out: list[Outbound],
    ) -> int:
        """``_command``, with a parameter that is no whole number where one is expected (NaN
        or inf as a mode, a sequence number, a message id) denied instead of raised."""
        try:
            return self._command(link, command, p, loc, now, out)
        except (OverflowError, ValueError) as err:
            if isinstance(err, ParameterError):
                raise
            return int(mav.MAV_RESULT_DENIED)

    def _command(
        self,
        link: int,
        command: int,
        p: tuple[float, ...],
        loc: tuple[float, float, float, int] | None,
        now: float,
        out: list[Outbound],
    ) -> int:
        ap = self.ap
        ok: int = mav.MAV_RESULT_ACCEPTED
        failed: int = mav.MAV_RESULT_FAILED
        if command == mav.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return int(mav.MAV_RESULT_DENIED)
            return ok if ap.set_mode(int(p[1])) else failed
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = p[0] >= 0.5
            done = ap.arm(arm, force=int(p[1]) == FORCE_DISARM_MAGIC)
            return ok if done else failed
        if command == mav.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, loc)
        if command == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not ap.set_mission_current(int(p[0])):
                return int(mav.MAV_RESULT_DENIED)
            out.append((None, mission_current(ap, now)))
            return ok
        if command == mav.MAV_CMD_MISSION_START:
            if len(ap.mission) <= 1:
                return failed
            if int(p[0]) > 0 and not ap.set_mission_current(int(p[0])):
                return int(mav.MAV_RESULT_DENIED)
            ap.set_mode(Mode.AUTO, "MISSION_START")
            return ok
        if command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ap.set_mode(Mode.RTL)
            return ok
        if command == mav.MAV_CMD_NAV_LOITER_UNLIM:
            ap.set_mode(Mode.LOITER)
            return ok
        if command == mav.MAV_CMD_DO_CHANGE_SPEED:
            speed = p[1]
            if speed == -2.0:
                ap.set_airspeed(None)
            elif speed > 0.0:
                # ArduPlane takes a new airspeed only within AIRSPEED_MIN..AIRSPEED_MAX; an
                # inf or absurd one would make the flight model's state non-finite.
                if not speed <= MAX_AIRSPEED_MPS:
                    return failed
                ap.set_airspeed(speed)
            return ok
        return self._message_command(link, command, p, now, out)

    def _message_command(
        self, link: int, command: int, p: tuple[float, ...], now: float, out: list[Outbound]
    ) -> int:
        """The commands about messages: their intervals and one-off requests."""
        ok: int = mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(link, int(p[0]), p[1], now)
        if command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            if mid not in STREAMS:
                return int(mav.MAV_RESULT_UNSUPPORTED)
            iv = self._links[link].intervals.get(mid) if link in self._links else None
            out.append(
                (
                    link,
                    mav.MAVLink_message_interval_message(
                        mid, -1 if iv is None else round(iv * 1e6)
                    ),
                )
            )
            return ok
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, int(p[0]), now, out)
        if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(link, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now, out)
        if command == mav.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(link, mav.MAVLINK_MSG_ID_HOME_POSITION, now, out)
        return int(mav.MAV_RESULT_UNSUPPORTED)

    def _reposition(self, p: tuple[float, ...], loc: tuple[float, float, float, int] | None) -> int:
        ap = self.ap
        if loc is None:
            return int(mav.MAV_RESULT_DENIED)
        lat, lon, alt, frame = loc
        change_mode = int(p[1]) & mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if ap.mode != Mode.GUIDED and not change_mode:
            return int(mav.MAV_RESULT_FAILED)  # ArduPlane: only in GUIDED unless asked to switch
        if not (math.isfinite(lat) and math.isfinite(lon)) or frame not in POSITION_FRAMES:
            return int(mav.MAV_RESULT_DENIED)
        item = StoredItem(0, frame, 0, x=round(lat * 1e7), y=round(lon * 1e7), z=alt)
        n, e, d = item.to_ned(ap.origin)
        if not math.isfinite(alt):
            d = -ap.model.up_m
        if ap.mode != Mode.GUIDED:
            ap.set_mode(Mode.GUIDED, "DO_REPOSITION")
        # param3: loiter radius (> 0, else WP_LOITER_RAD); param4 (yaw) for planes: the
        # direction, 1 (or negative) counter-clockwise.
        radius = p[2] if math.isfinite(p[2]) and p[2] > 0.0 else 0.0
        ccw = math.isfinite(p[3]) and (p[3] == 1.0 or p[3] < 0.0)
        ap.reposition((n, e, d), radius, ccw=ccw)
        return int(mav.MAV_RESULT_ACCEPTED)

    def _set_message_interval(self, link: int, mid: int, param2: float, now: float) -> int:
        """ArduPilot's ``GCS_MAVLINK::set_message_interval`` (GCS_Common.cpp), rule by rule."""
        if mid not in STREAMS or link not in self._links:
            return int(mav.MAV_RESULT_DENIED)  # ArduPilot: no ap_message for that MAVLink id
        interval_us = int(param2) if math.isfinite(param2) else -2  # C's (int32_t) cast
        interval_ms: int | None
        if interval_us == 0:
            default_s = STREAMS[mid].default_interval_s
            interval_ms = None if default_s is None else round(default_s * 1000.0)
        elif interval_us == -1:
            interval_ms = None
        elif interval_us < 0:
            return int(mav.MAV_RESULT_DENIED)
        elif interval_us < 1000:
            interval_ms = 1  # "don't squash sub-ms times to zero"
        elif interval_us > 60_000_000:
            interval_ms = 60_000
        else:
            interval_ms = interval_us // 1000
        # cap_message_interval: at most 0.8 x SCHED_LOOP_RATE, else refused outright. The
        # text goes through the autopilot's queue, so, as from ArduPilot, it follows the ACK.
        if interval_ms and interval_ms < self.loop_period_us // 800:
            self.ap.events.append(
                StatusTextSent(
                    SEVERITY_INFO,
                    f"Requested rate for message ID {mid} too fast. Increase SCHED_LOOP_RATE",
                )
            )
            return int(mav.MAV_RESULT_DENIED)
        self.set_interval(link, mid, None if not interval_ms else interval_ms / 1000.0, now)
        return int(mav.MAV_RESULT_ACCEPTED)

    def _statustext(self, link: int | None, severity: int, text: str) -> list[Outbound]:
        """``text`` as ArduPilot sends it: chunked, each long text with its own id."""
        text_id = 0
        if len(text.encode("utf-8")) > _STATUSTEXT_LEN:
            self._statustext_id = self._statustext_id % 0xFFFF + 1
            text_id = self._statustext_id
        return [(link, m) for m in statustext_chunks(severity, text, text_id)]

    def _request_message(self, link: int, mid: int, now: float, out: list[Outbound]) -> int:
        build = ONE_SHOT.get(mid) or (STREAMS[mid].build if mid in STREAMS else None)
        if build is None:
            return int(mav.MAV_RESULT_UNSUPPORTED)
        out.append((link, build(self.ap, now)))
        return int(mav.MAV_RESULT_ACCEPTED)

    def _on_set_mode(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        ok = msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and self.ap.set_mode(
            msg.custom_mode
        )
        # ArduPilot acks SET_MODE with a COMMAND_ACK whose command is the message id (11).
        result = mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_FAILED
        self._ack(link, msg, mav.MAVLINK_MSG_ID_SET_MODE, result, out)

    def _on_set_attitude_target(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        # ArduPlane's test, mask inverted: roll is taken from q unless both the attitude and
        # the body roll rate are marked "ignore".
        if not ~msg.type_mask & 0b10000001:
            self.counters.ignored += 1
            return
        roll = quaternion_roll(msg.q)
        if not math.isfinite(roll) or not self.ap.set_roll_target(roll):
            self.counters.ignored += 1

    def _on_set_position_target(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        if self.ap.mode != Mode.GUIDED or msg.coordinate_frame not in POSITION_FRAMES:
            self.counters.ignored += 1
            return
        pos_ignored = msg.type_mask & 0b111 == 0b111
        item = StoredItem(0, msg.coordinate_frame, 0, x=msg.lat_int, y=msg.lon_int, z=msg.alt)
        n, e, d = item.to_ned(self.ap.origin)
        if pos_ignored:
            self.ap.set_altitude_target(-d)
        else:
            self.ap.reposition((n, e, d))

    def _on_request_data_stream(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        if link not in self._links:
            return
        sid = msg.req_stream_id
        interval = None
        if msg.start_stop and msg.req_message_rate > 0:
            interval = 1.0 / msg.req_message_rate
        for mid, stream in STREAMS.items():
            if stream.group is None:
                continue
            if sid == mav.MAV_DATA_STREAM_ALL or sid == stream.group:
                self.set_interval(link, mid, interval, now)

    # -- mission protocol --------------------------------------------------------------------

    def _mission_ack(self, link: int, msg: Message, kind: int, mtype: int) -> Outbound:
        return (
            link,
            mav.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), kind, mtype
            ),
        )

    def _on_mission_request_list(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        mtype = msg.mission_type
        count = len(self.ap.mission) if mtype == MISSION_TYPE_MISSION else 0
        out.append(
            (
                link,
                mav.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), count, mtype
                ),
            )
        )

    def _on_mission_request(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        mission = self.ap.mission
        if msg.mission_type != MISSION_TYPE_MISSION or not 0 <= msg.seq < len(mission):
            out.append(
                self._mission_ack(link, msg, mav.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)
            )
            return
        it = mission[msg.seq]
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT:
            reply = mav.MAVLink_mission_item_int_message(
                src,
                comp,
                it.seq,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
                it.mission_type,
            )
        else:
            scale = 1e-7 if it.has_position else 1.0
            reply = mav.MAVLink_mission_item_message(
                src,
                comp,
                it.seq,
                it.frame,
                it.command,
                it.current,
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x * scale,
                it.y * scale,
                it.z,
                it.mission_type,
            )
        out.append((link, reply))

    def _on_mission_count(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        src, comp, mtype = msg.get_srcSystem(), msg.get_srcComponent(), msg.mission_type
        up = self._upload
        if up is not None and (up.link, up.sysid, up.compid) != (link, src, comp):
            out.append(self._mission_ack(link, msg, mav.MAV_MISSION_DENIED, mtype))
            return
        self._upload = None
        if mtype != MISSION_TYPE_MISSION:
            kind = mav.MAV_MISSION_ACCEPTED if msg.count == 0 else mav.MAV_MISSION_UNSUPPORTED
            out.append(self._mission_ack(link, msg, kind, mtype))
            return
        if msg.count > MAX_MISSION_ITEMS:
            out.append(self._mission_ack(link, msg, mav.MAV_MISSION_NO_SPACE, mtype))
            return
        if msg.count == 0:
            self.ap.set_mission([])
            out.append(self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, mtype))
            return
        self._upload = _Upload(link, src, comp, mtype, msg.count, [], now + UPLOAD_RETRY_S)
        out.append(self._request_item(self._upload))

    def _request_item(self, up: _Upload) -> Outbound:
        return (
            up.link,
            mav.MAVLink_mission_request_int_message(
                up.sysid, up.compid, len(up.items), up.mission_type
            ),
        )

    def _upload_timeout(self, up: _Upload, now: float, out: list[Outbound]) -> None:
        if up.tries >= UPLOAD_MAX_TRIES:
            self._upload = None
            out.append(
                (
                    up.link,
                    mav.MAVLink_mission_ack_message(
                        up.sysid, up.compid, mav.MAV_MISSION_OPERATION_CANCELLED, up.mission_type
                    ),
                )
            )
            return
        up.tries += 1
        up.deadline_s = now + UPLOAD_RETRY_S
        out.append(self._request_item(up))

    def _on_mission_item(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        up = self._upload
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if up is None or (up.link, up.sysid, up.compid) != (link, src, comp):
            self.counters.ignored += 1
            return
        if msg.seq != len(up.items) or msg.mission_type != up.mission_type:
            out.append(self._request_item(up))  # duplicate or out of order: ask again
            return
        if msg.frame not in POSITION_FRAMES and msg.frame != FRAME_MISSION:
            self._upload = None
            out.append(
                self._mission_ack(link, msg, mav.MAV_MISSION_UNSUPPORTED_FRAME, up.mission_type)
            )
            return
        for value, error in ((msg.x, mav.MAV_MISSION_INVALID_PARAM5_X),
                             (msg.y, mav.MAV_MISSION_INVALID_PARAM6_Y)):  # fmt: skip
            if not math.isfinite(value):  # MISSION_ITEM's float x/y: NaN or inf is no place
                self._upload = None
                out.append(self._mission_ack(link, msg, error, up.mission_type))
                return
        if msg.get_msgId() == mav.MAVLINK_MSG_ID_MISSION_ITEM and msg.frame in POSITION_FRAMES:
            x, y = round(msg.x * 1e7), round(msg.y * 1e7)
        else:
            x, y = int(msg.x), int(msg.y)
        up.items.append(
            StoredItem(
                msg.seq,
                msg.frame,
                msg.command,
                msg.current,
                msg.autocontinue,
                msg.param1,
                msg.param2,
                msg.param3,
                msg.param4,
                x,
                y,
                msg.z,
                msg.mission_type,
            )
        )
        up.tries = 1
        up.deadline_s = now + UPLOAD_RETRY_S
        if len(up.items) < up.count:
            out.append(self._request_item(up))
            return
        self._upload = None
        self.ap.set_mission(up.items)
        out.append(self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, up.mission_type))
        out += self._statustext(None, SEVERITY_INFO, f"Flight plan received: {up.count} items")

    def _on_mission_ack(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        up = self._upload
        if up is not None and (up.link, up.sysid) == (link, msg.get_srcSystem()):
            self._upload = None  # the ground station cancelled its upload

    def _on_mission_clear_all(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        if msg.mission_type in (MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_ALL):
            self.ap.set_mission([])
        out.append(self._mission_ack(link, msg, mav.MAV_MISSION_ACCEPTED, msg.mission_type))

    def _on_mission_set_current(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        self.ap.set_mission_current(msg.seq)
        out.append((None, mission_current(self.ap, now)))

    # -- parameter protocol ------------------------------------------------------------------

    def _param_value(self, name: str) -> Message:
        params = self.ap.params
        spec = params.spec(name)
        return mav.MAVLink_param_value_message(
            name.encode("ascii"),
            params[name],
            spec.param_type,
            len(params),
            params.index_of(name),
        )

    def _on_param_request_list(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        for spec in self.ap.params:
            out.append((link, self._param_value(spec.name)))

    def _on_param_request_read(
        self, link: int, msg: Message, now: float, out: list[Outbound]
    ) -> None:
        params = self.ap.params
        if msg.param_index >= 0:
            specs = list(params)
            if msg.param_index >= len(specs):
                return
            name = specs[msg.param_index].name
        else:
            name = msg.param_id
        if name in params:
            out.append((link, self._param_value(name)))

    def _on_param_set(self, link: int, msg: Message, now: float, out: list[Outbound]) -> None:
        name = msg.param_id
        params = self.ap.params
        if name not in params:
            return  # ArduPilot stays silent about unknown parameters
        try:
            params.set(name, msg.param_value)
        except ParameterError as err:
            out += self._statustext(link, mav.MAV_SEVERITY_WARNING, str(err))
            out.append((link, self._param_value(name)))
            return
        out.append((None, self._param_value(name)))


def statustext_chunks(severity: int, text: str, text_id: int = 0) -> list[Message]:
    """STATUSTEXT message(s) for ``text``, split as ArduPilot's ``GCS::send_textv`` does.

    A text of at most 50 bytes is one message with ``id`` 0. A longer one is sent in
    50-byte chunks sharing a non-zero ``id`` (``text_id``), ``chunk_seq`` 0, 1, ...; the
    chunk shorter than 50 bytes (possibly empty) tells the receiver the text has ended.
    ArduPilot keeps at most ``_status_capacity`` (30) chunks; longer texts are cut there.
    """
    data = text.encode("utf-8")
    if len(data) <= _STATUSTEXT_LEN:
        return [mav.MAVLink_statustext_message(severity, data, 0, 0)]
    if not 0 < text_id <= 0xFFFF:
        raise ValueError(f"a chunked STATUSTEXT needs an id in 1..65535, got {text_id}")
    chunks = []
    for seq in range(_STATUSTEXT_MAX_CHUNKS):
        piece = data[seq * _STATUSTEXT_LEN : (seq + 1) * _STATUSTEXT_LEN]
        if seq == _STATUSTEXT_MAX_CHUNKS - 1 and len(piece) == _STATUSTEXT_LEN:
            piece = piece[:-1]  # the last chunk ArduPilot can queue must end the text
        chunks.append(mav.MAVLink_statustext_message(severity, piece, text_id, seq))
        if len(piece) < _STATUSTEXT_LEN:
            break
    return chunks
