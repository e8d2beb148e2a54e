"""The session's commanding (``shell/session.py``) against the SITL's own protocol object.

No sockets and no clock: the ground-station side (``RequestDispatcher`` + ``PendingCommands``)
and the vehicle side (``sitl.protocol.vehicle.VehicleProtocol`` over an ``Autopilot``)
exchange real MAVLink bytes through a ``Wire`` that holds each direction until the test
delivers it, so a test can look at what is in flight between the two steps of a hand-back.
Times are passed in by the test.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import pytest

from gcs_guidance.core.engine import Reposition, Request, RollCommand, SetMissionCurrent, SetMode
from gcs_guidance.errors import InvalidInputError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavCodec, mavlink
from gcs_guidance.protocol.limits import ModeRequestLimiter
from gcs_guidance.protocol.mission import MissionDownloader
from gcs_guidance.protocol.vehicle import VehicleView
from gcs_guidance.shell.session import (
    ABSOLUTE_ALTITUDE_FRAMES,
    Action,
    AwaitingItem,
    CancelRepositions,
    ControlRejected,
    ControlRequest,
    HandBackIdle,
    RequestDispatcher,
    Send,
    Submit,
    back_in_auto,
    injection_obstacle_id,
    is_item_result,
    mission_item_down_m,
    mission_waypoints,
    parse_control,
    parse_topic_injection,
    payload_digest,
    takeoff_seqs,
    telemetry_from_state,
)
from mavcommon.modes import ARDUPLANE_MODE_NUMBERS
from sitl.core.autopilot import Autopilot, Mode
from sitl.core.setup import SimSetup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.vehicle import VehicleProtocol
from virtual_obstacles.errors import InjectionError
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.injection import MAX_PAYLOAD_BYTES

ORIGIN = Origin(-35.363262, 149.165237, 584.0)
VEHICLE = (1, 1)
WAYPOINTS_NED = ((400.0, 0.0, -50.0), (800.0, 0.0, -50.0), (1200.0, 0.0, -50.0))
GUIDED = SetMode("GUIDED", "obstacle ahead")
AUTO = SetMode("AUTO", "past the obstacles")


class Wire:
    """The ground station's commanding and the SITL vehicle, joined by bytes."""

    def __init__(self, limiter: ModeRequestLimiter | None = None) -> None:
        setup = SimSetup(
            name="session-test",
            origin=ORIGIN,
            start_ned=(0.0, 0.0, -50.0),
            heading_rad=0.0,
            airspeed_mps=15.0,
            wind_ned_mps=(0.0, 0.0),
            waypoints_ned=WAYPOINTS_NED,
            world=None,
        )
        self.autopilot = Autopilot(setup, dt_s=0.02)
        self.vehicle = VehicleProtocol(self.autopilot, *VEHICLE)
        self.vehicle.add_link(0, 0.0)
        self.vehicle_codec = LinkCodec(*VEHICLE)
        self.gcs_codec = MavCodec(255, 190)
        self.pending = cmds.PendingCommands(src_system=255)
        self.dispatcher = (
            RequestDispatcher(ORIGIN)
            if limiter is None
            else RequestDispatcher(ORIGIN, mode_limiter=limiter)
        )
        self.uplink: list[bytes] = []  # sent by the ground station, not yet delivered
        self.downlink: list[bytes] = []  # sent by the vehicle, not yet delivered
        self.sent: list[Any] = []  # every message the ground station sent, in order
        self.results: list[cmds.CommandResult] = []
        # The vehicle's mode as the ground station last heard it (its HEARTBEAT), or None.
        self.heard_mode: str | None = None

    # -- the ground station (what GuidanceService does with the session's actions) ----------
    def execute(self, requests: Sequence[Request], now_s: float) -> None:
        self.apply(
            self.dispatcher.execute(requests, VEHICLE, time_boot_s=now_s, now_s=now_s), now_s
        )

    def apply(self, actions: list[Action], now_s: float) -> None:
        for action in actions:
            if isinstance(action, Submit):
                step = self.pending.submit(
                    action.msg, now_s, tag=action.tag, supersede=action.supersede
                )
                self.handle(step, now_s)
            elif isinstance(action, Send):
                self.send(action.msg)
            elif isinstance(action, CancelRepositions):
                self.handle(
                    self.pending.cancel(mavlink.MAV_CMD_DO_REPOSITION, *action.target, now_s),
                    now_s,
                )

    def handle(self, step: cmds.CommandStep, now_s: float) -> None:
        for msg in step.send:
            self.send(msg)
        for ev in step.events:
            if isinstance(ev, cmds.CommandResult):
                self.results.append(ev)
                if is_item_result(ev):
                    actions = self.dispatcher.hand_back.on_item_result(
                        ev, VEHICLE, True, self.heard_mode
                    )
                    self.apply(actions, now_s)

    def send(self, msg: Any) -> None:
        self.sent.append(msg)
        self.uplink.append(self.gcs_codec.encode(msg))

    def poll(self, now_s: float) -> None:
        self.handle(self.pending.poll(now_s), now_s)

    # -- the wire ----------------------------------------------------------------------------
    def in_flight(self) -> list[tuple[str, int | None, float | None]]:
        """What the uplink holds: (message type, MAV_CMD or None, param1/seq or None)."""
        out: list[tuple[str, int | None, float | None]] = []
        for data in self.uplink:
            for m in MavCodec(0, 0).feed(data):
                kind = m.get_type()
                if kind == "COMMAND_LONG":
                    param = m.param2 if m.command == mavlink.MAV_CMD_DO_SET_MODE else m.param1
                    out.append((kind, int(m.command), float(param)))
                else:
                    out.append((kind, None, float(getattr(m, "seq", 0))))
        return out

    def deliver(self, now_s: float) -> None:
        """The vehicle handles everything in flight to it; its answers go on the downlink."""
        data, self.uplink = b"".join(self.uplink), []
        for msg in self.vehicle_codec.parse(data):
            for _link, reply in self.vehicle.handle(0, msg, now_s):
                self.downlink.append(self.vehicle_codec.pack(reply))

    def receive(self, now_s: float) -> None:
        """The ground station reads everything the vehicle sent."""
        data, self.downlink = b"".join(self.downlink), []
        for msg in self.gcs_codec.feed(data):
            self.handle(self.pending.on_message(msg, now_s), now_s)

    def round_trip(self, now_s: float) -> None:
        self.deliver(now_s)
        self.receive(now_s)


DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
DO_SET_MISSION_CURRENT = mavlink.MAV_CMD_DO_SET_MISSION_CURRENT
AUTO_NUMBER = float(ARDUPLANE_MODE_NUMBERS["AUTO"])
GUIDED_NUMBER = float(ARDUPLANE_MODE_NUMBERS["GUIDED"])


def guided(wire: Wire) -> None:
    """Take the vehicle (flying its mission in AUTO) into GUIDED, as avoidance does."""
    assert wire.autopilot.mode == Mode.AUTO
    wire.execute([GUIDED], now_s=0.0)
    wire.round_trip(0.0)
    wire = wire  # mypy: drop the narrowing of wire.autopilot.mode (mypy#17537)
    assert wire.autopilot.mode == Mode.GUIDED
    assert wire.dispatcher.took_vehicle


def test_hand_back_sends_auto_only_after_the_item_is_acknowledged() -> None:
    # No same-mode repeat limit, so only the hand-back's sequencing can hold AUTO back.
    wire = Wire(ModeRequestLimiter(repeat_s=0.0))
    guided(wire)
    wire.execute([SetMissionCurrent(3), AUTO], now_s=5.0)
    # Step one only: the engine's AUTO waits for the item's ACK.
    assert wire.in_flight() == [("COMMAND_LONG", DO_SET_MISSION_CURRENT, 3.0)]
    assert wire.dispatcher.hand_back.state == AwaitingItem(3, "past the obstacles")
    wire.deliver(5.1)
    # The vehicle has moved its resume point but, still in GUIDED, keeps flying its target.
    assert wire.autopilot.mission_current == 3
    assert wire.autopilot.mode == Mode.GUIDED
    wire.receive(5.2)  # the ACK
    assert wire.in_flight() == [("COMMAND_LONG", DO_SET_MODE, AUTO_NUMBER)]
    wire = wire  # mypy: drop the narrowing of wire.dispatcher.hand_back.state (mypy#17537)
    assert wire.dispatcher.hand_back.state == HandBackIdle()
    wire.round_trip(5.3)
    wire = wire  # mypy: drop the narrowing of wire.autopilot.mode (mypy#17537)
    assert wire.autopilot.mode == Mode.AUTO
    assert wire.autopilot.mission_current == 3
    assert back_in_auto("AUTO", wire.autopilot.mission_current, 3)
    assert [(r.command, r.outcome) for r in wire.results[-2:]] == [
        (DO_SET_MISSION_CURRENT, cmds.CommandOutcome.ACCEPTED),
        (DO_SET_MODE, cmds.CommandOutcome.ACCEPTED),
    ]


def test_a_pilots_mode_before_the_items_ack_ends_the_hand_back_without_auto() -> None:
    wire = Wire(ModeRequestLimiter(repeat_s=0.0))
    guided(wire)
    wire.execute([SetMissionCurrent(3), AUTO], now_s=5.0)
    wire.deliver(5.1)
    # The pilot takes over between the item request and its ACK.
    assert wire.autopilot.set_mode(int(ARDUPLANE_MODE_NUMBERS["FBWA"]), "RC")
    wire.heard_mode = "FBWA"
    wire.receive(5.2)  # the ACK
    assert wire.in_flight() == []
    assert wire.dispatcher.hand_back.state == HandBackIdle()
    wire.round_trip(5.3)
    assert wire.autopilot.mode == Mode.FBWA
    # In GUIDED (the mode the service set), the same ACK is followed by AUTO.
    wire.autopilot.set_mode(int(ARDUPLANE_MODE_NUMBERS["GUIDED"]), "GCS command")
    wire.heard_mode = "GUIDED"
    wire.execute([SetMissionCurrent(3), AUTO], now_s=6.0)
    wire.round_trip(6.1)
    assert wire.in_flight() == [("COMMAND_LONG", DO_SET_MODE, AUTO_NUMBER)]


def test_a_refused_item_falls_back_to_mission_set_current_then_auto() -> None:
    wire = Wire()
    guided(wire)
    # Item 7 does not exist (home + 3 waypoints): the vehicle answers DENIED.
    wire.execute([SetMissionCurrent(7), AUTO], now_s=5.0)
    wire.round_trip(5.1)
    assert wire.results[-1].outcome is cmds.CommandOutcome.REFUSED
    assert wire.in_flight() == [
        ("MISSION_SET_CURRENT", None, 7.0),
        ("COMMAND_LONG", DO_SET_MODE, AUTO_NUMBER),
    ]
    wire.round_trip(5.2)
    assert wire.autopilot.mode == Mode.AUTO
    assert wire.autopilot.mission_current == 1  # out of range: the vehicle kept its item


def test_an_unanswered_item_is_retried_then_handed_back_without_its_ack() -> None:
    wire = Wire()
    guided(wire)
    wire.execute([SetMissionCurrent(2), AUTO], now_s=10.0)
    # Radio silence: PendingCommands resends after each 1 s timeout, 3 retries, then gives up at
    # 10 + 4 * 1 s. Nothing is delivered meanwhile.
    for t in (10.5, 11.0, 12.0, 13.0):
        wire.poll(t)
    assert wire.in_flight() == [("COMMAND_LONG", DO_SET_MISSION_CURRENT, 2.0)] * 4
    assert wire.dispatcher.hand_back.state == AwaitingItem(2, "past the obstacles")
    wire.uplink.clear()  # all four lost
    wire.poll(14.0)
    assert wire.results[-1].outcome is cmds.CommandOutcome.TIMED_OUT
    assert wire.results[-1].attempts == 4
    assert wire.in_flight() == [
        ("MISSION_SET_CURRENT", None, 2.0),
        ("COMMAND_LONG", DO_SET_MODE, AUTO_NUMBER),
    ]
    wire.round_trip(14.1)
    assert (wire.autopilot.mode, wire.autopilot.mission_current) == (Mode.AUTO, 2)


def test_a_newer_item_request_supersedes_and_auto_follows_it() -> None:
    wire = Wire()
    guided(wire)
    wire.execute([SetMissionCurrent(3), AUTO], now_s=5.0)
    # Before the ACK, the engine hands back again (2 s later, past the repeat limit) to 2.
    wire.execute([SetMissionCurrent(2), AUTO], now_s=7.0)
    assert wire.results[-1].outcome is cmds.CommandOutcome.SUPERSEDED
    # The newer item request is on its way ahead of AUTO on the same link: AUTO goes now.
    assert wire.in_flight() == [
        ("COMMAND_LONG", DO_SET_MISSION_CURRENT, 3.0),
        ("COMMAND_LONG", DO_SET_MISSION_CURRENT, 2.0),
        ("COMMAND_LONG", DO_SET_MODE, AUTO_NUMBER),
    ]
    wire.round_trip(7.1)
    assert (wire.autopilot.mode, wire.autopilot.mission_current) == (Mode.AUTO, 2)
    # The late ACK of item 2 finds no hand-back waiting: no second AUTO.
    assert wire.dispatcher.hand_back.state == HandBackIdle()
    assert wire.in_flight() == []


def test_the_hand_back_on_exit_uses_the_same_two_steps() -> None:
    wire = Wire()
    guided(wire)
    wire.apply(wire.dispatcher.hand_back_on_exit(VEHICLE, 2), now_s=30.0)
    assert wire.in_flight() == [("COMMAND_LONG", DO_SET_MISSION_CURRENT, 2.0)]
    wire.round_trip(30.1)
    wire.round_trip(30.2)
    assert (wire.autopilot.mode, wire.autopilot.mission_current) == (Mode.AUTO, 2)


def test_a_lost_link_abandons_the_hand_back() -> None:
    dispatcher = RequestDispatcher(ORIGIN)
    dispatcher.execute([SetMissionCurrent(2)], VEHICLE, 0.0, 0.0)
    assert dispatcher.hand_back.state == AwaitingItem(2, "")
    result = cmds.CommandResult(
        DO_SET_MISSION_CURRENT, "", 1, 1, cmds.CommandOutcome.CANCELLED, None, None, 1, 0.0, 1.0
    )
    assert dispatcher.hand_back.on_item_result(result, VEHICLE, link_ok=False) == []
    dispatcher = dispatcher  # mypy: drop the narrowing of dispatcher.hand_back.state (mypy#17537)
    assert dispatcher.hand_back.state == HandBackIdle()
    # And with no hand-back waiting, a result asks for nothing.
    assert dispatcher.hand_back.on_item_result(result, VEHICLE, link_ok=True) == []


def test_every_hand_back_and_auto_cancels_reposition_retries_first() -> None:
    dispatcher = RequestDispatcher(ORIGIN)
    actions = dispatcher.execute([SetMissionCurrent(2), AUTO], VEHICLE, 0.0, 0.0)
    assert actions[0] == CancelRepositions(VEHICLE)
    assert isinstance(actions[1], Submit) and actions[1].tag == "mission current 2"
    assert len(actions) == 2  # AUTO follows the item's result
    assert dispatcher.execute([AUTO], VEHICLE, 0.0, 5.0)[0] == CancelRepositions(VEHICLE)
    assert not any(
        isinstance(a, CancelRepositions) for a in dispatcher.execute([GUIDED], VEHICLE, 0.0, 9.0)
    )


def test_mode_requests_are_limited_per_mode_and_per_window() -> None:
    """Default limit: the same mode at most once a second, at most 10 in any 10 s."""
    wire = Wire()
    wire.execute([GUIDED], now_s=0.0)
    wire.execute([GUIDED], now_s=0.5)  # same mode 0.5 s later: refused
    wire.execute([AUTO], now_s=0.5)  # another mode: allowed
    assert [p for _, _, p in wire.in_flight()] == [GUIDED_NUMBER, AUTO_NUMBER]
    # t = 1.0 .. 8.0, one a second, alternating: 8 more, 10 in the window [0, 10).
    for i in range(8):
        wire.execute([GUIDED if i % 2 == 0 else AUTO], now_s=1.0 + i)
    assert len(wire.in_flight()) == 10
    wire.execute([GUIDED], now_s=9.99)  # an 11th within 10 s of the first: refused
    # A hand-back counts its AUTO when the item is asked for: refused too, nothing sent.
    wire.execute([SetMissionCurrent(2), AUTO], now_s=9.99)
    assert len(wire.in_flight()) == 10
    assert wire.dispatcher.mode_limiter.refused == 3
    assert wire.dispatcher.hand_back.state == HandBackIdle()
    # At t = 10.0 the request of t = 0 has left the window.
    wire.execute([SetMissionCurrent(2), AUTO], now_s=10.0)
    assert wire.in_flight()[-1] == ("COMMAND_LONG", DO_SET_MISSION_CURRENT, 2.0)


def test_roll_and_reposition_reach_the_vehicle_in_its_frames() -> None:
    wire = Wire()
    guided(wire)
    wire.execute([RollCommand(0.3)], now_s=12.345)
    wire.execute([Reposition((400.0, 100.0, -60.0))], now_s=12.4)
    msgs = [m for data in wire.uplink for m in MavCodec(0, 0).feed(data)]
    roll, repo = msgs
    assert roll.get_type() == "SET_ATTITUDE_TARGET"
    assert roll.time_boot_ms == 12345
    assert repo.get_type() == "COMMAND_INT" and repo.command == mavlink.MAV_CMD_DO_REPOSITION
    lat, lon, _ = ORIGIN.ned_to_geodetic(400.0, 100.0, -60.0)
    assert (repo.x, repo.y) == (round(lat * 1e7), round(lon * 1e7))
    assert repo.z == pytest.approx(60.0, abs=1e-3)  # 60 m above home (the origin here)
    wire.round_trip(12.5)
    assert wire.results[-1].outcome is cmds.CommandOutcome.ACCEPTED


def test_roll_time_boot_ms_wraps_at_32_bits() -> None:
    dispatcher = RequestDispatcher(ORIGIN)
    # 2**32 ms + 5 ms of vehicle time (a vehicle up for 49.7 days).
    (send,) = dispatcher.execute([RollCommand(0.0)], VEHICLE, (2**32 + 5) / 1000.0, 0.0)
    assert isinstance(send, Send)
    assert send.msg.time_boot_ms == 5


def test_mission_item_altitudes_by_frame() -> None:
    assert {0, 5} == {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT}
    assert {0, 5} == ABSOLUTE_ALTITUDE_FRAMES
    origin_m, home_m = 584.0, 590.0
    # AMSL 620 m is 36 m above the origin: down -36.
    for frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
        assert mission_item_down_m(frame, 620.0, origin_m, home_m) == -36.0
    # 36 m above a home 6 m above the origin: 42 m up.
    for frame in (
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    ):
        assert mission_item_down_m(frame, 36.0, origin_m, home_m) == -42.0


def test_back_in_auto_needs_auto_at_or_past_the_item() -> None:
    assert back_in_auto("AUTO", 3, 3)
    assert back_in_auto("AUTO", 4, 3)
    assert not back_in_auto("AUTO", 2, 3)
    assert not back_in_auto("GUIDED", 3, 3)
    assert not back_in_auto("AUTO", None, 3)


# -- telemetry from the SITL's own packets ---------------------------------------------------


def tracked_after(wire: Wire, seconds: float) -> VehicleView:
    """A ``VehicleView`` fed every packet the SITL streams (its default rates) while the
    vehicle flies ``seconds`` of its AUTO mission."""
    view = VehicleView()
    ap = wire.autopilot
    while ap.time_s < seconds - 1e-9:
        ap.step()
        for _link, msg in wire.vehicle.poll(ap.time_s):
            for parsed in wire.gcs_codec.feed(wire.vehicle_codec.pack(msg)):
                view.on_message(parsed, ap.time_s)
    return view


def test_telemetry_is_none_until_position_and_attitude_arrived() -> None:
    assert telemetry_from_state(None, ORIGIN) is None
    wire = Wire()
    view = VehicleView()
    (heartbeat,) = [m for _, m in wire.vehicle.poll(0.0) if m.get_type() == "HEARTBEAT"]
    for parsed in wire.gcs_codec.feed(wire.vehicle_codec.pack(heartbeat)):
        view.on_message(parsed, 0.0)
    assert view.state is not None
    assert telemetry_from_state(view.state, ORIGIN) is None


def test_telemetry_from_the_sitls_packets_matches_its_true_state() -> None:
    wire = Wire()
    view = tracked_after(wire, 10.0)
    tel = telemetry_from_state(view.state, ORIGIN)
    assert tel is not None
    model = wire.autopilot.model
    # The last GLOBAL_POSITION_INT is at most one stream period (the SITL's default 10 Hz
    # here: 0.1 s, 1.5 m at 15 m/s) old; lat/lon are 1e-7 degrees (1 cm), alt mm.
    assert 9.9 - 1e-6 <= tel.time_s <= 10.0 + 1e-6
    lag_s = wire.autopilot.time_s - tel.time_s
    north_then = model.pos_ned[0] - lag_s * model.vel_n_mps
    assert tel.pos_ned[0] == pytest.approx(north_then, abs=0.3)
    assert tel.pos_ned[1] == pytest.approx(model.pos_ned[1], abs=0.3)
    assert tel.pos_ned[2] == pytest.approx(-50.0, abs=1.0)  # the mission's 50 m
    # Flying north (the mission leg) at the cruise airspeed, no wind: course 0, 15 m/s.
    assert tel.course_rad == pytest.approx(0.0, abs=0.02)
    assert tel.airspeed_mps == pytest.approx(15.0, abs=0.5)
    assert (tel.mode, tel.mission_seq) == ("AUTO", 1)


def test_slow_telemetry_takes_the_heading_and_a_floor_airspeed() -> None:
    """Below 1 m/s over the ground the velocity has no direction worth believing: the yaw
    is the course; with no airspeed either, the ground speed floored at 1 m/s stands in."""
    wire = Wire()
    st = tracked_after(wire, 2.0).state
    assert st is not None
    slow = replace(st, vel_ned_mps=(0.6, 0.0, 0.0), yaw_rad=0.4, airspeed_mps=0.0)
    tel = telemetry_from_state(slow, ORIGIN)
    assert tel is not None
    assert tel.course_rad == 0.4
    assert tel.airspeed_mps == 1.0
    fast = replace(st, vel_ned_mps=(3.0, 3.0, 0.0), yaw_rad=0.4, airspeed_mps=0.5)
    tel = telemetry_from_state(fast, ORIGIN)
    assert tel is not None
    assert tel.course_rad == pytest.approx(math.pi / 4)
    assert tel.airspeed_mps == pytest.approx(math.hypot(3.0, 3.0))
    with pytest.raises(InvalidInputError):
        telemetry_from_state(replace(st, roll_rad=math.nan), ORIGIN)


# -- bus messages ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b'{"avoidance": "on"}', ControlRequest("on")),
        ('{"avoidance": "off"}', ControlRequest("off")),
        (b'{"avoidance": true}', ControlRejected('avoidance: must be "on" or "off", got True')),
        (b"[1]", ControlRejected("message must be a JSON object")),
        (
            b'{"avoidance": "on", "speed": 3}',
            ControlRejected("unknown field(s) speed (known: avoidance)"),
        ),
        (b"\xff", ControlRejected("invalid JSON: 'utf-8' codec can't decode byte 0xff in "
                                  "position 0: invalid start byte")),
        (b" " * (MAX_PAYLOAD_BYTES + 1),
         ControlRejected(f"payload of {MAX_PAYLOAD_BYTES + 1} bytes is too large")),
    ],
)  # fmt: skip
def test_control_messages(payload: bytes | str, expected: object) -> None:
    assert parse_control(payload) == expected


def test_control_request_says_whether_avoidance_is_on() -> None:
    assert ControlRequest("on").avoidance_enabled
    assert not ControlRequest("off").avoidance_enabled


def test_injection_topics_imply_their_op() -> None:
    pole = {"id": "P", "kind": "cylinder", "center_ne": [10.0, 0.0], "radius_m": 2.0,
            "height_m": 30.0}  # fmt: skip
    added = parse_topic_injection(json.dumps(pole), "add")
    assert added.op == "add" and injection_obstacle_id(added) == "P"
    moved = parse_topic_injection(b'{"op": "move", "id": "P", "center_ne": [5, 5]}', "add")
    assert moved.op == "move" and injection_obstacle_id(moved) == "P"
    removed = parse_topic_injection(b'{"id": "P"}', "remove")
    assert removed.op == "remove" and injection_obstacle_id(removed) == "P"
    whole = parse_topic_injection(b'{"obstacles": []}', "set")
    assert whole.op == "set" and injection_obstacle_id(whole) is None
    with pytest.raises(InjectionError, match="topic expects op 'remove', message has 'move'"):
        parse_topic_injection(b'{"op": "move", "id": "P", "center_ne": [5, 5]}', "remove")
    with pytest.raises(InjectionError) as err:
        parse_topic_injection(b'{"op": "remove"}', None)
    assert err.value.obstacle_id is None


def test_payload_digest_is_the_sha256_prefix() -> None:
    assert payload_digest("abc") == "ba7816bf8f01cfea"  # SHA-256("abc") = ba7816bf8f01cfea...
    assert payload_digest(b"abc") == payload_digest("abc")


# -- the mission, downloaded from the SITL ---------------------------------------------------


def test_the_downloaded_mission_is_the_engines_waypoints_in_ned() -> None:
    """MissionDownloader against the SITL over bytes: the three waypoints come back in NED
    from the origin (home is the origin here), within the wire's resolution (1e-7 degrees,
    about 1 cm; altitudes in float32)."""
    wire = Wire()
    dl = MissionDownloader(*VEHICLE)
    to_vehicle = dl.start(0.0)
    while to_vehicle:
        replies = []
        for msg in to_vehicle:
            for parsed in wire.vehicle_codec.parse(wire.gcs_codec.encode(msg)):
                replies += [m for _, m in wire.vehicle.handle(0, parsed, 0.1)]
        to_vehicle = []
        for reply in replies:
            for parsed in wire.gcs_codec.feed(wire.vehicle_codec.pack(reply)):
                to_vehicle += dl.on_message(parsed, 0.2)
    assert dl.done and dl.succeeded
    home_alt_m = dl.home.alt_m if dl.home is not None else ORIGIN.alt_m
    wps = mission_waypoints(dl.items, ORIGIN, home_alt_m)
    assert [wp.seq for wp in wps] == [1, 2, 3]
    for wp, expected in zip(wps, WAYPOINTS_NED, strict=True):
        assert wp.pos_ned == pytest.approx(expected, abs=0.02)
    assert takeoff_seqs(dl.items) == []
