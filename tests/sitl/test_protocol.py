"""Sans-I/O vehicle protocol: messages and simulated time in, messages out (no sockets)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sitl.core.autopilot import Autopilot, Mode
from sitl.core.params import Parameters
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.vehicle import UPLOAD_MAX_TRIES, UPLOAD_RETRY_S, VehicleProtocol

LINK = 7


class Harness:
    """A vehicle protocol and a ground station codec that talk through real wire bytes."""

    def __init__(
        self, scenario: str | None = "flight-test", loop_rate_hz: float | None = None
    ) -> None:
        params = None if loop_rate_hz is None else Parameters({"SCHED_LOOP_RATE": loop_rate_hz})
        self.ap = Autopilot(load_setup(scenario), params)
        self.proto = VehicleProtocol(self.ap)
        self.proto.add_link(LINK, 0.0)
        self.gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.vehicle_codec = LinkCodec(1, 1)
        self.gcs_parser = LinkCodec(255, 190)

    def send(self, msg: Any) -> list[Any]:
        """Deliver ``msg`` from the GCS; returns what the vehicle answers (decoded)."""
        (parsed,) = self.vehicle_codec.parse(msg.pack(self.gcs))
        out = self.proto.handle(LINK, parsed, self.ap.time_s)
        return [self.decode(m) for _, m in out]

    def decode(self, msg: Any) -> Any:
        (back,) = self.gcs_parser.parse(self.vehicle_codec.pack(msg))
        return back

    def step(self, seconds: float) -> list[Any]:
        got = []
        for _ in range(round(seconds / self.ap.dt_s)):
            self.ap.step()
            got += [self.decode(m) for _, m in self.proto.poll(self.ap.time_s)]
        return got


def command_long(cmd: int, *p: float, target: int = 1) -> Any:
    params = list(p) + [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(target, 1, cmd, 0, *params)


def types(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


def test_default_streams_and_heartbeat_identity() -> None:
    h = Harness()
    got = h.step(2.0)
    hbs = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert len(hbs) == 3  # at 0, 1 and 2 s
    hb = hbs[0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mav.MAV_TYPE_FIXED_WING
    assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == 10
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    att = [m for m in got if m.get_type() == "ATTITUDE"]
    assert len(att) == 21  # 10 Hz, both ends included
    assert att[-1].time_boot_ms == 2000  # simulated time


def test_set_message_interval_is_per_link_and_capped_by_physics() -> None:
    h = Harness(loop_rate_hz=400)  # 50 Hz needs more than ArduPlane's default loop rate
    h.proto.add_link(LINK + 1, 0.0)
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20000))
    assert (ack.command, ack.result) == (mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0)
    out = []
    for _ in range(50):
        h.ap.step()
        out += h.proto.poll(h.ap.time_s)
    per_link = {
        link: sum(1 for lk, m in out if lk == link and m.get_type() == "ATTITUDE")
        for link in (LINK, LINK + 1)
    }
    assert per_link == {LINK: 50, LINK + 1: 11}  # 50 Hz vs the default 10 Hz (0 to 1 s)
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1))
    assert ack.result == 0
    out = []
    for _ in range(50):
        h.ap.step()
        out += h.proto.poll(h.ap.time_s)
    assert not [m for lk, m in out if lk == LINK and m.get_type() == "ATTITUDE"]
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000))
    assert ack.result == mav.MAV_RESULT_DENIED


def _rate_reply(h: Harness, msg_id: int, interval_us: float) -> tuple[int, list[str]]:
    """The ACK result of SET_MESSAGE_INTERVAL and the STATUSTEXT that follows it (joined)."""
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us))
    assert ack.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL
    chunks = [m for m in h.step(0.02) if m.get_type() == "STATUSTEXT"]
    return int(ack.result), ["".join(c.text for c in chunks)] if chunks else []


@pytest.mark.parametrize(
    ("loop_rate_hz", "interval_us", "denied"),
    [
        # ArduPlane's default 50 Hz loop: period 20000 us, shortest interval 25 ms (40 Hz).
        (None, 20_000, True),  # 50 Hz, the rate the service used to ask for
        (None, 24_999, True),  # truncated to 24 ms
        (None, 25_000, False),  # 40 Hz
        (None, 25_999.9, False),  # param2 is cast to int, then to whole ms: 25
        (None, 100_000, False),
        (400, 2_999, True),  # 400 Hz: period 2500 us, shortest interval 3 ms
        (400, 3_000, False),
        (300, 3_999, True),  # 300 Hz: period 3333 us, floor(3333 / 800) = 4 ms
        (300, 4_000, False),
        (2000, 500, False),  # < 1 ms is 1 ms; 2000 Hz allows 1 ms (period 500 us)
    ],
)
def test_set_message_interval_refused_above_point_eight_loop_rate(
    loop_rate_hz: float | None, interval_us: float, denied: bool
) -> None:
    """The rule of ArduPilot's GCS_MAVLINK::set_message_interval / cap_message_interval."""
    h = Harness(loop_rate_hz=loop_rate_hz)
    result, texts = _rate_reply(h, 33, interval_us)
    if denied:
        assert result == mav.MAV_RESULT_DENIED
        assert texts == ["Requested rate for message ID 33 too fast. Increase SCHED_LOOP_RATE"]
    else:
        assert result == mav.MAV_RESULT_ACCEPTED
        assert texts == []


def test_denied_rate_leaves_the_stream_and_statustext_is_chunked_as_ardupilot() -> None:
    h = Harness()
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 20_000))
    assert ack.result == mav.MAV_RESULT_DENIED
    got = h.step(1.0)
    # ArduPilot's two chunks of a 67-byte text: one id, chunk_seq 0 and 1, 50 bytes + rest.
    chunks = [m for m in got if m.get_type() == "STATUSTEXT"]
    assert [(c.id, c.chunk_seq, len(c.text)) for c in chunks] == [(1, 0, 50), (1, 1, 17)]
    assert chunks[0].severity == mav.MAV_SEVERITY_INFO
    # The refused request changed nothing: the default 10 Hz, both ends included.
    assert sum(1 for m in got if m.get_type() == "GLOBAL_POSITION_INT") == 11
    # The next long text gets the next id; a short one has id 0 and is not chunked.
    h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 1_000))
    assert {c.id for c in h.step(0.02) if c.get_type() == "STATUSTEXT"} == {2}
    (ack,) = h.send(command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 33, 25_000))
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    h.step(0.1)  # the first one goes at once; then a 5-step pattern
    rate = sum(1 for m in h.step(1.0) if m.get_type() == "GLOBAL_POSITION_INT")
    assert rate == 40  # 25 ms on 20 ms physics steps: 4 steps in 5, 40 a second


def test_loop_rate_is_read_at_boot_like_ardupilot() -> None:
    """SCHED_LOOP_RATE changes the limit only at the next boot (here: a new protocol)."""
    h = Harness()
    (pv,) = h.send(mav.MAVLink_param_request_read_message(1, 1, b"SCHED_LOOP_RATE", -1))
    assert (pv.param_value, pv.param_type) == (50.0, mav.MAV_PARAM_TYPE_INT16)
    h.send(mav.MAVLink_param_set_message(1, 1, b"SCHED_LOOP_RATE", 400.0, 4))
    assert _rate_reply(h, 33, 20_000)[0] == mav.MAV_RESULT_DENIED
    rebooted = VehicleProtocol(h.ap)
    assert rebooted.loop_period_us == 2500


def test_request_data_stream_groups() -> None:
    h = Harness()
    h.send(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_ALL, 0, 0))
    got = types(h.step(2.0))
    # MISSION_CURRENT: the start of the mission, an event rather than the stream.
    assert set(got) <= {"HEARTBEAT", "HOME_POSITION", "MISSION_CURRENT"}
    h.send(mav.MAVLink_request_data_stream_message(1, 1, mav.MAV_DATA_STREAM_POSITION, 5, 1))
    got = types(h.step(2.0))
    assert got.count("GLOBAL_POSITION_INT") == 11  # 5 Hz, both ends of the 2 s included
    assert got.count("LOCAL_POSITION_NED") == 11
    assert "ATTITUDE" not in got


def test_request_message_autopilot_version_and_home() -> None:
    h = Harness()
    out = h.send(command_long(mav.MAV_CMD_REQUEST_MESSAGE, 148))
    assert types(out) == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    caps = out[0].capabilities
    for flag in (
        mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
        mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT,
    ):
        assert caps & flag
    out = h.send(command_long(mav.MAV_CMD_REQUEST_MESSAGE, 242))
    home = out[0]
    assert home.get_type() == "HOME_POSITION"
    lat, lon, alt = h.ap.origin.ned_to_geodetic(0, 0, 0)
    assert (home.latitude, home.longitude) == (round(lat * 1e7), round(lon * 1e7))
    assert home.altitude == round(alt * 1000)
    out = h.send(command_long(mav.MAV_CMD_REQUEST_MESSAGE, 12345))
    assert out[-1].result == mav.MAV_RESULT_UNSUPPORTED


def test_every_command_is_acked() -> None:
    h = Harness()
    for cmd in (mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_NAV_TAKEOFF, 31337, mav.MAV_CMD_DO_SET_HOME):
        out = h.send(command_long(cmd, 0.0))
        assert types(out)[-1] == "COMMAND_ACK"
        assert out[-1].command == cmd
        assert out[-1].target_system == 255


def test_mode_change_arm_and_set_mode_message() -> None:
    h = Harness()
    flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_SET_MODE, flag, 15))
    assert ack.result == 0 and h.ap.mode == Mode.GUIDED
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_SET_MODE, flag, 99))
    assert ack.result == mav.MAV_RESULT_FAILED and h.ap.mode == Mode.GUIDED
    (ack,) = h.send(mav.MAVLink_set_mode_message(1, flag, 12))
    assert (ack.command, ack.result) == (mav.MAVLINK_MSG_ID_SET_MODE, 0)
    h = h  # mypy: drop the narrowing of h.ap.mode (mypy#17537)
    assert h.ap.mode == Mode.LOITER
    (ack,) = h.send(command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert ack.result == 0
    (ack,) = h.send(command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    assert ack.result == mav.MAV_RESULT_FAILED and h.ap.armed  # no disarm in flight...
    (ack,) = h.send(command_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196))
    assert ack.result == 0 and not h.ap.armed  # ...unless forced
    hb = next(m for m in h.step(1.0) if m.get_type() == "HEARTBEAT")
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("as_int", [True, False])
def test_do_reposition_switches_to_guided_and_flies_there(as_int: bool) -> None:
    h = Harness()
    lat, lon, alt = h.ap.origin.ned_to_geodetic(200.0, -300.0, -60.0)
    flags = mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    if as_int:
        msg = mav.MAVLink_command_int_message(
            1,
            1,
            mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            mav.MAV_CMD_DO_REPOSITION,
            0,
            0,
            -1,
            flags,
            0,
            0,
            round(lat * 1e7),
            round(lon * 1e7),
            60.0,
        )
    else:
        msg = command_long(mav.MAV_CMD_DO_REPOSITION, -1, flags, 0, 0, lat, lon, alt)
    (ack,) = h.send(msg)
    assert ack.result == 0
    assert h.ap.mode == Mode.GUIDED
    h.step(90.0)
    n, e, d = h.ap.model.pos_ned
    assert math.hypot(n - 200.0, e + 300.0) == pytest.approx(40.0, abs=8.0)
    assert d == pytest.approx(-60.0, abs=1.0)


def test_do_reposition_without_change_mode_needs_guided() -> None:
    h = Harness()
    lat, lon, alt = h.ap.origin.ned_to_geodetic(200.0, -300.0, -60.0)
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, lat, lon, alt))
    assert ack.result == mav.MAV_RESULT_FAILED
    assert h.ap.mode == Mode.AUTO


def test_set_attitude_target_roll_only_in_guided() -> None:
    h = Harness()
    q = [math.cos(0.1), math.sin(0.1), 0.0, 0.0]  # roll 0.2 rad
    sat = mav.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.5)
    assert h.send(sat) == []
    assert not h.ap.roll_target_active
    h.ap.set_mode(Mode.GUIDED)
    h.send(sat)
    assert h.ap.roll_target_active
    h.step(1.0)
    assert h.ap.model.roll_rad == pytest.approx(0.2, abs=0.01)


def test_other_sysid_and_own_sysid_are_dropped() -> None:
    h = Harness()
    assert h.send(command_long(mav.MAV_CMD_DO_SET_MODE, 1, 15, target=42)) == []
    assert h.proto.counters.other_target == 1
    assert h.ap.mode == Mode.AUTO
    own = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    (parsed,) = h.vehicle_codec.parse(command_long(mav.MAV_CMD_DO_SET_MODE, 1, 15).pack(own))
    assert h.proto.handle(LINK, parsed, 0.0) == []
    assert h.proto.counters.from_self == 1


def _item(seq: int, n: float, e: float, h: Harness) -> Any:
    lat, lon, _ = h.ap.origin.ned_to_geodetic(n, e, 0.0)
    return mav.MAVLink_mission_item_int_message(
        1,
        1,
        seq,
        mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        16,
        0,
        1,
        0,
        0,
        0,
        0,
        round(lat * 1e7),
        round(lon * 1e7),
        40.0,
    )


def test_mission_upload_download_clear_and_set_current() -> None:
    h = Harness()
    home = h.ap.mission[0]
    items = [
        mav.MAVLink_mission_item_int_message(
            1, 1, 0, home.frame, home.command, 0, 1, 0, 0, 0, 0, home.x, home.y, home.z
        ),
        _item(1, 100.0, 0.0, h),
        _item(2, 100.0, 200.0, h),
    ]
    (req,) = h.send(mav.MAVLink_mission_count_message(1, 1, 3))
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 0)
    (req,) = h.send(items[0])
    assert req.seq == 1
    (req,) = h.send(items[0])  # duplicate: asked again for 1
    assert req.seq == 1
    h.send(items[1])
    out = h.send(items[2])
    assert types(out) == ["MISSION_ACK", "STATUSTEXT"]
    assert out[0].type == mav.MAV_MISSION_ACCEPTED
    assert len(h.ap.mission) == 3

    (count,) = h.send(mav.MAVLink_mission_request_list_message(1, 1))
    assert count.count == 3
    for i, sent in enumerate(items):
        (got,) = h.send(mav.MAVLink_mission_request_int_message(1, 1, i))
        for f in ("seq", "frame", "command", "x", "y", "z", "param1"):
            assert getattr(got, f) == pytest.approx(getattr(sent, f)), f
    (got,) = h.send(mav.MAVLink_mission_request_message(1, 1, 1))  # float variant
    assert got.get_type() == "MISSION_ITEM"
    assert got.x == pytest.approx(items[1].x * 1e-7)
    (nack,) = h.send(mav.MAVLink_mission_request_int_message(1, 1, 9))
    assert nack.type == mav.MAV_MISSION_INVALID_SEQUENCE

    (cur,) = h.send(mav.MAVLink_mission_set_current_message(1, 1, 2))
    assert (cur.get_type(), cur.seq) == ("MISSION_CURRENT", 2)
    out = h.send(command_long(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 1))
    assert types(out) == ["MISSION_CURRENT", "COMMAND_ACK"] and out[1].result == 0
    assert h.ap.mission_current == 1
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 7))
    assert ack.result == mav.MAV_RESULT_DENIED

    (ack,) = h.send(mav.MAVLink_mission_clear_all_message(1, 1))
    assert ack.type == mav.MAV_MISSION_ACCEPTED
    assert len(h.ap.mission) == 1


def test_mission_upload_vehicle_side_retries_then_gives_up() -> None:
    h = Harness()
    h.send(mav.MAVLink_mission_count_message(1, 1, 2))
    got = h.step(UPLOAD_RETRY_S * UPLOAD_MAX_TRIES + 0.5)
    requests = [m for m in got if m.get_type() == "MISSION_REQUEST_INT"]
    assert len(requests) == UPLOAD_MAX_TRIES - 1  # the first request was the answer above
    acks = [m for m in got if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [mav.MAV_MISSION_OPERATION_CANCELLED]
    assert len(h.ap.mission) == 2  # the old mission is kept


def test_second_uploader_is_denied() -> None:
    h = Harness()
    h.send(mav.MAVLink_mission_count_message(1, 1, 2))
    other = mav.MAVLink(None, srcSystem=254, srcComponent=190)
    (parsed,) = h.vehicle_codec.parse(mav.MAVLink_mission_count_message(1, 1, 2).pack(other))
    ((_, ack),) = h.proto.handle(LINK, parsed, 0.0)
    assert ack.get_type() == "MISSION_ACK" and ack.type == mav.MAV_MISSION_DENIED


def test_parameter_protocol() -> None:
    h = Harness()
    out = h.send(mav.MAVLink_param_request_list_message(1, 1))
    names = [m.param_id for m in out]
    assert "ROLL_LIMIT_DEG" in names and "WP_RADIUS" in names
    assert all(m.param_count == len(out) for m in out)
    assert [m.param_index for m in out] == list(range(len(out)))
    (pv,) = h.send(mav.MAVLink_param_request_read_message(1, 1, b"AIRSPEED_CRUISE", -1))
    assert pv.param_value == pytest.approx(13.0)  # from the scenario
    (pv,) = h.send(mav.MAVLink_param_request_read_message(1, 1, b"", 2))
    assert pv.param_id == names[2]
    (pv,) = h.send(mav.MAVLink_param_set_message(1, 1, b"ROLL_LIMIT_DEG", 20.0, 9))
    assert (pv.param_id, pv.param_value) == ("ROLL_LIMIT_DEG", 20.0)
    assert h.ap.roll_limit_rad == pytest.approx(math.radians(20.0))
    out = h.send(mav.MAVLink_param_set_message(1, 1, b"ROLL_LIMIT_DEG", 500.0, 9))
    assert types(out) == ["STATUSTEXT", "PARAM_VALUE"]
    assert out[1].param_value == 20.0
    assert h.send(mav.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9)) == []


def test_codec_drops_garbage_bad_crc_and_unknown_ids() -> None:
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    codec = LinkCodec(1, 1)
    good = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(gcs)
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    unknown = bytes([0xFD, 1, 0, 0, 5, 255, 0, 0x60, 0xEA, 0x00, 1, 0, 0])
    assert codec.parse(b"\xfd\x09garbage", datagram=True) == []
    assert len(codec.parse(good, datagram=True)) == 1
    assert codec.parse(bytes(bad), datagram=True) == []
    assert codec.parse(unknown, datagram=True) == []
    assert len(codec.parse(good + b"junk" + good)) == 2
    c = codec.counters
    assert c.messages_in == 3
    assert c.bad_data >= 3
    assert c.unknown == 1


def test_guided_then_set_current_then_auto_hands_back_from_where_it_is() -> None:
    """The service's hand-back: GUIDED, DO_SET_MISSION_CURRENT, then AUTO."""
    h = Harness("paper-sim")
    flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    h.send(command_long(mav.MAV_CMD_DO_SET_MODE, flag, 15))
    q = [math.cos(0.2), math.sin(0.2), 0.0, 0.0]
    for _ in range(50):  # 5 s of 10 Hz roll commands: turn away from the line
        h.send(mav.MAVLink_set_attitude_target_message(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.5))
        h.step(0.1)
    out = h.send(command_long(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 1))
    assert out[-1].result == 0
    assert h.ap.mode == Mode.GUIDED  # setting the item does not leave GUIDED
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_SET_MODE, flag, 10))
    assert ack.result == 0
    start = h.ap.model.pos_ned
    h.step(0.02)
    h = h  # mypy: drop the narrowing of h.ap.mode (mypy#17537)
    assert h.ap.mode == Mode.AUTO
    # The new leg runs from where the vehicle was handed back to item 1 (ArduPlane does the
    # same after a mode change): no cross-track error at the start of the leg.
    assert h.ap.nav_info.xtrack_error_m == pytest.approx(0.0, abs=0.5)
    h.step(20.0)
    target = h.ap.mission[1].to_ned(h.ap.origin)
    d0 = math.hypot(target[0] - start[0], target[1] - start[1])
    d1 = math.hypot(target[0] - h.ap.model.north_m, target[1] - h.ap.model.east_m)
    assert d1 < d0


def test_set_attitude_target_with_attitude_and_roll_rate_ignored_is_not_a_roll_command() -> None:
    h = Harness()
    h.ap.set_mode(Mode.GUIDED)
    q = [math.cos(0.2), math.sin(0.2), 0.0, 0.0]
    h.send(mav.MAVLink_set_attitude_target_message(0, 1, 1, 0b10000111, q, 0, 0, 0, 0.5))
    assert not h.ap.roll_target_active
    assert h.proto.counters.ignored == 1


def test_do_reposition_radius_and_direction() -> None:
    h = Harness()
    lat, lon, alt = h.ap.origin.ned_to_geodetic(0.0, 0.0, -60.0)
    flags = mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    (ack,) = h.send(command_long(mav.MAV_CMD_DO_REPOSITION, -1, flags, 80.0, 1.0, lat, lon, alt))
    assert ack.result == 0
    h.step(150.0)
    n, e, _ = h.ap.model.pos_ned
    assert math.hypot(n, e) == pytest.approx(80.0, abs=8.0)
    assert h.ap.model.roll_rad < 0.0  # counter-clockwise orbit: left bank


def test_mission_too_large_is_refused() -> None:
    h = Harness()
    (ack,) = h.send(mav.MAVLink_mission_count_message(1, 1, 5000))
    assert ack.type == mav.MAV_MISSION_NO_SPACE
    assert len(h.ap.mission) == 2


def test_another_sysid_is_honoured_throughout() -> None:
    ap = Autopilot(load_setup("flight-test"))
    proto = VehicleProtocol(ap, sysid=3)
    proto.add_link(LINK, 0.0)
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    vehicle = LinkCodec(3, 1)
    (msg,) = vehicle.parse(command_long(mav.MAV_CMD_DO_SET_MODE, 1, 12, target=3).pack(gcs))
    ((_, ack),) = proto.handle(LINK, msg, 0.0)
    assert ack.result == 0 and ap.mode == Mode.LOITER
    (msg,) = vehicle.parse(command_long(mav.MAV_CMD_DO_SET_MODE, 1, 15, target=1).pack(gcs))
    assert proto.handle(LINK, msg, 0.0) == []
    assert ap.params["SYSID_THISMAV"] == 3
    hb = next(m for _, m in proto.poll(0.0) if m.get_type() == "HEARTBEAT")
    (wire,) = LinkCodec(255, 190).parse(vehicle.pack(hb))
    assert wire.get_srcSystem() == 3
