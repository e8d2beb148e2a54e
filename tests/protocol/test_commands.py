from __future__ import annotations

import math
from typing import Required, TypedDict

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol import commands as cmd
from gcs_guidance.protocol.codec import MavCodec, MavMessage
from gcs_guidance.protocol.commands import CommandOutcome, CommandProgress, PendingCommands
from gcs_guidance.protocol.errors import InvalidCommandError, UnknownModeError
from tests.protocol.helpers import results_of, through_wire, wire_roundtrip


class RollTargetArgs(TypedDict, total=False):
    """The keyword arguments of ``cmd.roll_target`` the bad-input cases pass."""

    roll_rad: Required[float]
    throttle: float


def ack(
    command: int,
    result: int,
    *,
    progress: int = 0,
    target_system: int = 255,
    target_component: int = 190,
) -> object:
    return through_wire(
        mavlink2.MAVLink_command_ack_message(
            command, result, progress, 0, target_system, target_component
        )
    )


def arduplane_forced_axes(type_mask: int, q: list[float], thrust: float) -> dict[str, float]:
    """What ArduPlane's GCS_MAVLINK_Plane::handleMessage does with SET_ATTITUDE_TARGET."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    inv = type_mask ^ 0xFF
    attitude_mask = inv & 0b10000111
    out: dict[str, float] = {}
    if attitude_mask & 0b10000001 or attitude_mask == 0b10000000:
        out["roll"] = roll
    if attitude_mask & 0b10000010 or attitude_mask == 0b10000000:
        out["pitch"] = pitch
    if attitude_mask & 0b10000100 or attitude_mask == 0b10000000:
        out["yaw"] = 0.0
    if inv & 0b01000000:
        out["throttle"] = thrust * 100.0
    return out


def test_gcs_heartbeat() -> None:
    m = wire_roundtrip(cmd.gcs_heartbeat(), MavCodec(255, 190))
    assert m.get_type() == "HEARTBEAT"
    assert (m.type, m.autopilot) == (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID)
    assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)


def test_set_message_interval() -> None:
    m = wire_roundtrip(cmd.set_message_rate(1, 1, 33, 50.0))
    assert (m.get_type(), m.command, m.param1, m.param2) == ("COMMAND_LONG", 511, 33.0, 20_000.0)
    assert (m.target_system, m.target_component, m.confirmation) == (1, 1, 0)
    assert wire_roundtrip(cmd.set_message_rate(1, 1, 33, 0)).param2 == -1.0
    assert wire_roundtrip(cmd.set_message_interval(1, 1, 30, 0)).param2 == 0.0
    with pytest.raises(InvalidCommandError, match="interval_us"):
        cmd.set_message_interval(1, 1, 30, -5)


def test_set_mode() -> None:
    m = wire_roundtrip(cmd.set_mode(1, 1, "GUIDED"))
    assert (m.command, m.param1, m.param2) == (
        mavlink2.MAV_CMD_DO_SET_MODE,
        float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
        15.0,
    )
    assert wire_roundtrip(cmd.set_mode(1, 1, 10)).param2 == 10.0
    with pytest.raises(UnknownModeError):
        cmd.set_mode(1, 1, "WARP")


def test_roll_target_is_roll_only_for_arduplane() -> None:
    m = wire_roundtrip(cmd.roll_target(1, 1, math.radians(30)))
    assert m.get_type() == "SET_ATTITUDE_TARGET"
    assert m.type_mask == 0b1100_0110 == cmd.ROLL_ONLY_TYPE_MASK
    forced = arduplane_forced_axes(m.type_mask, list(m.q), m.thrust)
    assert set(forced) == {"roll"}
    assert forced["roll"] == pytest.approx(math.radians(30), abs=1e-6)


def test_roll_target_with_pitch_and_throttle() -> None:
    m = wire_roundtrip(cmd.roll_target(1, 1, -0.4, pitch_rad=0.1, throttle=0.6))
    forced = arduplane_forced_axes(m.type_mask, list(m.q), m.thrust)
    assert set(forced) == {"roll", "pitch", "throttle"}
    assert forced["roll"] == pytest.approx(-0.4, abs=1e-6)
    assert forced["pitch"] == pytest.approx(0.1, abs=1e-6)
    assert forced["throttle"] == pytest.approx(60.0, abs=1e-4)


def test_roll_target_full_attitude_style() -> None:
    m = wire_roundtrip(cmd.roll_target(1, 1, 0.3, style=cmd.AttitudeMaskStyle.FULL_ATTITUDE))
    assert m.type_mask == 0b0100_0111  # rates and throttle ignored, quaternion used
    assert not m.type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    # what a real ArduPlane would do with it: pins pitch and yaw too (hence not the default)
    forced = arduplane_forced_axes(m.type_mask, list(m.q), m.thrust)
    assert set(forced) == {"roll", "pitch", "yaw"}
    assert forced["roll"] == pytest.approx(0.3, abs=1e-6) and forced["pitch"] == 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"roll_rad": math.nan}, "roll_rad must be finite"),
        ({"roll_rad": 2.0}, "roll_rad must be within"),
        ({"roll_rad": 0.1, "throttle": 1.5}, "throttle must be within"),
    ],
)
def test_roll_target_rejects_bad_input(kwargs: RollTargetArgs, match: str) -> None:
    with pytest.raises(InvalidCommandError, match=match):
        cmd.roll_target(1, 1, **kwargs)


def test_reposition() -> None:
    m = wire_roundtrip(cmd.reposition(1, 1, -35.3632621, 149.1652374, 120.0, loiter_radius_m=80))
    assert m.get_type() == "COMMAND_INT"
    assert (m.command, m.frame) == (
        mavlink2.MAV_CMD_DO_REPOSITION,
        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    )
    assert (m.param1, m.param2, m.param3, m.param4) == (-1.0, 1.0, 80.0, 0.0)
    assert (m.x, m.y, m.z) == (-353632621, 1491652374, 120.0)
    no_flag = wire_roundtrip(
        cmd.reposition(1, 1, 0, 0, 50, change_mode=False, counter_clockwise=True)
    )
    assert (no_flag.param2, no_flag.param4) == (0.0, 1.0)
    with pytest.raises(InvalidCommandError, match="lat_deg must be within"):
        cmd.reposition(1, 1, 91.0, 0.0, 10.0)


def test_mission_current_and_arm() -> None:
    m = wire_roundtrip(cmd.set_mission_current(1, 1, 4))
    assert (m.command, m.param1, m.param2) == (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, 4.0, 0.0)
    legacy = wire_roundtrip(cmd.mission_set_current(1, 1, 4))
    assert (legacy.get_type(), legacy.seq, legacy.target_system) == ("MISSION_SET_CURRENT", 4, 1)
    arm = wire_roundtrip(cmd.arm_disarm(1, 1, True, force=True))
    assert (arm.command, arm.param1, arm.param2) == (400, 1.0, 21196.0)
    assert wire_roundtrip(cmd.arm_disarm(1, 1, False)).param1 == 0.0
    req = wire_roundtrip(cmd.request_message(1, 1, 242))
    assert (req.command, req.param1) == (512, 242.0)


def test_telemetry_requests_and_rejoin() -> None:
    reqs = [wire_roundtrip(m) for m in cmd.telemetry_requests(1, 1)]
    assert {(m.param1, m.param2) for m in reqs} == {
        (33.0, 20_000.0),
        (30.0, 20_000.0),
        (74.0, 100_000.0),
        (42.0, 500_000.0),
        (1.0, 1_000_000.0),
    }
    first, second = (wire_roundtrip(m) for m in cmd.rejoin_mission(1, 1, 3))
    assert (first.command, first.param1) == (mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT, 3.0)
    assert (second.command, second.param2) == (mavlink2.MAV_CMD_DO_SET_MODE, 10.0)
    with pytest.raises(InvalidCommandError, match="0 is home"):
        cmd.rejoin_mission(1, 1, 0)


# -- PendingCommands -----------------------------------------------------------------------------


def test_pending_accepts() -> None:
    pending = PendingCommands()
    step = pending.submit(cmd.set_mode(1, 1, "GUIDED"), 0.0, tag="avoid")
    assert len(step.send) == 1 and step.events == ()
    assert pending.next_deadline_s == 1.0
    assert (
        pending.on_message(
            through_wire(mavlink2.MAVLink_heartbeat_message(1, 3, 0, 0, 0, 3)), 0.1
        ).events
        == ()
    )
    (res,) = results_of(pending.on_message(ack(176, mavlink2.MAV_RESULT_ACCEPTED), 0.2))
    assert res.outcome is CommandOutcome.ACCEPTED and res.accepted
    assert (res.command_name, res.result_name, res.attempts, res.tag) == (
        "MAV_CMD_DO_SET_MODE",
        "MAV_RESULT_ACCEPTED",
        1,
        "avoid",
    )
    assert pending.pending_count == 0 and pending.next_deadline_s is None
    # a late duplicate ACK is counted, not reported
    assert pending.on_message(ack(176, 0), 0.3).events == ()
    assert pending.stats.unmatched_acks == 1


def test_pending_refused_names_result() -> None:
    pending = PendingCommands()
    pending.submit(cmd.reposition(1, 1, 1.0, 2.0, 100.0, change_mode=False), 0.0)
    (res,) = results_of(pending.on_message(ack(192, mavlink2.MAV_RESULT_FAILED), 0.1))
    assert res.outcome is CommandOutcome.REFUSED and res.result_name == "MAV_RESULT_FAILED"
    assert res.describe() == "MAV_CMD_DO_REPOSITION refused: MAV_RESULT_FAILED (1 attempt)"


def test_pending_retries_with_confirmation_then_times_out() -> None:
    pending = PendingCommands(timeout_s=1.0, retries=3)
    sent = list(pending.submit(cmd.set_mission_current(1, 1, 3), 0.0).send)
    assert pending.poll(0.99).send == ()
    t = 1.0
    for _ in range(3):
        step = pending.poll(t)
        assert step.events == ()
        sent += step.send
        t += 1.0
    wire = [wire_roundtrip(m) for m in sent]
    assert [m.confirmation for m in wire] == [0, 1, 2, 3]
    assert all(m.command == 224 and m.param1 == 3.0 for m in wire)
    step = pending.poll(t)
    assert step.send == ()
    (res,) = results_of(step)
    assert res.outcome is CommandOutcome.TIMED_OUT and res.attempts == 4
    assert pending.stats.retransmissions == 3


def test_pending_retry_then_ack() -> None:
    pending = PendingCommands()
    pending.submit(cmd.set_mode(1, 1, "AUTO"), 0.0)
    assert len(pending.poll(1.0).send) == 1
    (res,) = results_of(pending.on_message(ack(176, 0), 1.5))
    assert res.accepted and res.attempts == 2


def test_pending_command_int_retry_is_identical() -> None:
    pending = PendingCommands()
    first = pending.submit(cmd.reposition(1, 1, 1.0, 2.0, 100.0), 0.0).send[0]
    (again,) = pending.poll(1.0).send
    assert MavCodec().encode(first)[10:] == MavCodec().encode(again)[10:]


def test_pending_in_progress_stops_retries_until_final_ack() -> None:
    pending = PendingCommands(timeout_s=1.0, in_progress_timeout_s=5.0)
    pending.submit(cmd.arm_disarm(1, 1, True), 0.0)
    (prog,) = pending.on_message(ack(400, mavlink2.MAV_RESULT_IN_PROGRESS, progress=40), 0.5).events
    assert isinstance(prog, CommandProgress) and prog.progress_pct == 40
    assert pending.poll(2.0).send == ()  # no retransmission while in progress
    (res,) = results_of(pending.on_message(ack(400, mavlink2.MAV_RESULT_ACCEPTED), 3.0))
    assert res.accepted


def test_pending_in_progress_then_silence_times_out() -> None:
    pending = PendingCommands(timeout_s=1.0, in_progress_timeout_s=5.0)
    pending.submit(cmd.arm_disarm(1, 1, True), 0.0)
    pending.on_message(ack(400, mavlink2.MAV_RESULT_IN_PROGRESS, progress=255), 0.5)
    assert pending.poll(5.4).events == ()
    (res,) = results_of(pending.poll(5.5))
    assert res.outcome is CommandOutcome.TIMED_OUT and res.attempts == 1


def test_pending_supersedes_same_command() -> None:
    pending = PendingCommands()
    pending.submit(cmd.set_mode(1, 1, "GUIDED"), 0.0)
    pending.submit(cmd.set_mode(1, 1, "LOITER"), 0.1)  # queued behind GUIDED
    step = pending.submit(cmd.set_mode(1, 1, "AUTO"), 0.5, supersede=True)
    assert [e.outcome for e in results_of(step)] == [CommandOutcome.SUPERSEDED] * 2
    assert wire_roundtrip(step.send[0]).param2 == 10.0
    assert (pending.pending_count, pending.queued_count) == (1, 0)


def test_pending_queues_same_command_until_previous_finishes() -> None:
    pending = PendingCommands()
    first = pending.submit(cmd.set_message_rate(1, 1, 33, 50), 0.0, tag="gpi")
    assert len(first.send) == 1
    assert pending.submit(cmd.set_message_rate(1, 1, 30, 50), 0.0, tag="att").send == ()
    assert pending.submit(cmd.set_message_rate(1, 1, 74, 10), 0.0, tag="hud").send == ()
    # a different command is independent
    assert len(pending.submit(cmd.set_mode(1, 1, "AUTO"), 0.0).send) == 1
    assert (pending.pending_count, pending.queued_count) == (2, 2)
    step = pending.on_message(ack(511, 0), 0.1)
    assert [e.tag for e in step.events] == ["gpi"]
    assert wire_roundtrip(step.send[0]).param1 == 30.0  # the next one goes out at once
    # the second one times out; the third is launched when it does
    t = 0.1
    sent: list[MavMessage] = []
    while not sent or wire_roundtrip(sent[-1]).param1 != 74.0:
        t += 1.0
        step = pending.poll(t)
        sent += step.send
    timed_out = [e for e in results_of(step) if e.command == 511]
    assert [(e.outcome, e.tag) for e in timed_out] == [(CommandOutcome.TIMED_OUT, "att")]
    (res,) = results_of(pending.on_message(ack(511, 0), t + 0.1))
    assert res.tag == "hud" and res.accepted and res.submitted_s == 0.0


def test_pending_cancel_all() -> None:
    pending = PendingCommands()
    pending.submit(cmd.set_message_rate(1, 1, 33, 50), 0.0)
    pending.submit(cmd.set_message_rate(1, 1, 30, 50), 0.0)
    step = pending.cancel_all(1.0)
    assert [e.outcome for e in results_of(step)] == [CommandOutcome.CANCELLED] * 2
    assert [e.attempts for e in results_of(step)] == [1, 0]
    assert (pending.pending_count, pending.queued_count, pending.next_deadline_s) == (0, 0, None)


def test_pending_ignores_acks_for_other_gcs_and_other_commands() -> None:
    pending = PendingCommands(src_system=255)
    pending.submit(cmd.set_mode(1, 1, "GUIDED"), 0.0)
    assert pending.on_message(ack(176, 0, target_system=254), 0.1).events == ()
    assert pending.on_message(ack(400, 0), 0.1).events == ()
    # MAVProxy is system 255 too (component 230): the ACK of its own DO_SET_MODE is not ours.
    assert pending.on_message(ack(176, 0, target_component=230), 0.1).events == ()
    assert pending.pending_count == 1 and pending.stats.unmatched_acks == 3
    # An ACK addressed to no component in particular still counts as ours.
    (res,) = results_of(pending.on_message(ack(176, 0, target_component=0), 0.2))
    assert res.accepted


def test_pending_rejects_non_commands() -> None:
    with pytest.raises(InvalidCommandError, match="SET_ATTITUDE_TARGET"):
        PendingCommands().submit(cmd.roll_target(1, 1, 0.1), 0.0)


def test_statustext_is_prefixed_and_cut_to_one_message() -> None:
    from gcs_guidance.protocol.commands import statustext

    short = statustext("avoiding: item 4 blocked -> GUIDED")
    assert short.text == "gcs-guidance: avoiding: item 4 blocked -> GUIDED"
    assert short.severity == mavlink2.MAV_SEVERITY_NOTICE and short.chunk_seq == 0
    long = statustext("x" * 80, mavlink2.MAV_SEVERITY_WARNING)
    assert len(long.text) == 50 and long.text.endswith("x...")
    wire = MavCodec().encode(long)
    (back,) = MavCodec().feed(wire)
    assert back.get_type() == "STATUSTEXT" and back.text.endswith("x...")
