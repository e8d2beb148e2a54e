"""StreamRateNegotiator: telemetry rates asked of the vehicle, stepping down when refused."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol import commands as cmd
from gcs_guidance.protocol.commands import CommandOutcome, CommandResult, PendingCommands
from gcs_guidance.protocol.streams import (
    LoopRateLearned,
    StreamGranted,
    StreamNotGranted,
    StreamRateNegotiator,
    StreamRateRefused,
    StreamStep,
    ardupilot_max_rate_hz,
    ardupilot_min_interval_ms,
)
from tests.protocol.helpers import through_wire, wire_roundtrip

GPI = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ATT = mavlink2.MAVLINK_MSG_ID_ATTITUDE


def ardupilot_answer(interval_us: float, loop_rate_hz: int) -> int:
    """Oracle: GCS_MAVLINK::set_message_interval + cap_message_interval, as written in C.

    (int32_t) cast, whole ms, then ``interval_ms*800 < period_us`` and the float cap
    ``(uint16_t)(period_us/800.0f) > interval_ms`` refuse the request.
    """
    accepted: int = mavlink2.MAV_RESULT_ACCEPTED
    denied: int = mavlink2.MAV_RESULT_DENIED
    us = int(interval_us)
    if us == -1:
        return accepted
    if us < 0:
        return denied
    ms = 1 if us < 1000 else (60000 if us > 60_000_000 else us // 1000)
    period_us = 1_000_000 // min(max(loop_rate_hz, 50), 2000)
    if ms * 800 < period_us and int(period_us / 800.0) > ms:
        return denied
    return accepted


def result(
    msg: Any, outcome: CommandOutcome, mav_result: int | None = None, *, target: int = 1
) -> CommandResult:
    """A CommandResult for the SET_MESSAGE_INTERVAL ``msg`` (as the pending reports it)."""
    params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    return CommandResult(
        command=int(msg.command),
        command_name=cmd.command_name(int(msg.command)),
        target_system=target,
        target_component=1,
        outcome=outcome,
        result=mav_result,
        result_name=None if mav_result is None else cmd.result_name(mav_result),
        attempts=1,
        submitted_s=0.0,
        finished_s=0.0,
        params=tuple(float(p) for p in params),
    )


def denied(msg: Any) -> CommandResult:
    return result(msg, CommandOutcome.REFUSED, mavlink2.MAV_RESULT_DENIED)


def accepted(msg: Any) -> CommandResult:
    return result(msg, CommandOutcome.ACCEPTED, mavlink2.MAV_RESULT_ACCEPTED)


def param_value(name: bytes, value: float, sysid: int = 1) -> Any:
    return through_wire(
        mavlink2.MAVLink_param_value_message(name, value, mavlink2.MAV_PARAM_TYPE_INT16, 900, 7),
        sysid=sysid,
    )


def only(step: StreamStep) -> Any:
    (msg,) = step.submit
    return wire_roundtrip(msg)


@pytest.mark.parametrize(
    ("loop_rate_hz", "interval_ms", "rate_hz"),
    [
        (50, 25, 40.0),  # ArduPlane's default: 50 Hz streams are refused
        (10, 25, 40.0),  # clamped to 50 Hz by the scheduler
        (70, 17, 1000.0 / 17),
        (300, 4, 250.0),  # ArduPlane with Q_ENABLE
        (400, 3, 1000.0 / 3),  # Copter's default
        (1250, 1, 1000.0),
        (5000, 1, 1000.0),
    ],
)
def test_ardupilot_limit(loop_rate_hz: int, interval_ms: int, rate_hz: float) -> None:
    assert ardupilot_min_interval_ms(loop_rate_hz) == interval_ms
    assert ardupilot_max_rate_hz(loop_rate_hz) == pytest.approx(rate_hz)
    # The oracle agrees: the limit itself is accepted, a microsecond less is not.
    assert ardupilot_answer(interval_ms * 1000, loop_rate_hz) == mavlink2.MAV_RESULT_ACCEPTED
    if interval_ms > 1:
        assert ardupilot_answer(interval_ms * 1000 - 1, loop_rate_hz) == mavlink2.MAV_RESULT_DENIED


def test_start_reads_the_loop_rate_and_holds_only_the_fast_streams() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0, ATT: 50.0, 74: 10.0, 42: 40.0})
    step = neg.start(3.0)
    (read,) = (wire_roundtrip(m) for m in step.send)
    assert (read.get_type(), read.param_id, read.param_index) == (
        "PARAM_REQUEST_READ",
        "SCHED_LOOP_RATE",
        -1,
    )
    # 40 Hz and slower: granted by any ArduPilot, asked at once.
    reqs = [wire_roundtrip(m) for m in step.submit]
    assert [(m.command, m.param1, m.param2) for m in reqs] == [
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 74.0, 100_000.0),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 42.0, 25_000.0),
    ]
    assert neg.next_deadline_s == 4.0 and neg.poll(3.99) == StreamStep()
    assert not neg.done and neg.granted_hz == {GPI: None, ATT: None, 74: None, 42: None}
    with pytest.raises(RuntimeError):
        neg.start(0.0)


def test_the_loop_rate_releases_the_fast_streams_capped() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0, ATT: 50.0})
    assert neg.start(0.0).submit == ()
    step = neg.on_message(param_value(b"SCHED_LOOP_RATE", 50.0), 0.2)
    assert isinstance(step.events[0], LoopRateLearned)
    reqs = [wire_roundtrip(m) for m in step.submit]
    assert [(m.param1, m.param2) for m in reqs] == [(float(GPI), 25_000.0), (float(ATT), 25_000.0)]
    assert neg.next_deadline_s is None and neg.poll(5.0) == StreamStep()
    (ev,) = neg.on_command_result(accepted(reqs[0]), 0.3).events
    assert isinstance(ev, StreamGranted) and (ev.rate_hz, ev.requests) == (40.0, 1)


def test_no_loop_rate_in_time_asks_the_wanted_rate() -> None:
    """A vehicle without SCHED_LOOP_RATE (PX4): after the wait, the ladder does the work."""
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0}, loop_rate_wait_s=0.5)
    neg.start(0.0)
    req = only(neg.poll(0.5))
    assert req.param2 == 20_000.0
    assert neg.poll(10.0) == StreamStep()
    assert only(neg.on_command_result(denied(req), 0.6)).param2 == 25_000.0


def test_denied_steps_down_the_ladder_until_granted() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0}, read_loop_rate=False)
    first = neg.start(0.0)
    assert first.send == ()
    req = only(first)
    step = neg.on_command_result(denied(req), 1.0)
    (ev,) = step.events
    assert isinstance(ev, StreamRateRefused)
    assert (ev.asked_hz, ev.next_hz, ev.result_name) == (50.0, 40.0, "MAV_RESULT_DENIED")
    assert "GLOBAL_POSITION_INT at 50 Hz refused (MAV_RESULT_DENIED); asking 40 Hz" in (
        ev.describe()
    )
    req = only(step)
    assert req.param2 == 25_000.0
    step = neg.on_command_result(accepted(req), 2.0)
    (ev,) = step.events
    assert isinstance(ev, StreamGranted)
    assert (ev.rate_hz, ev.wanted_hz, ev.requests, ev.time_s) == (40.0, 50.0, 2, 2.0)
    assert ev.describe() == "GLOBAL_POSITION_INT at 40 Hz (wanted 50 Hz, 2 requests)"
    assert step.submit == ()
    assert neg.done and neg.granted_hz == {GPI: 40.0}


def test_known_loop_rate_caps_the_first_request_exactly() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0, 74: 10.0}, loop_rate_hz=50)
    reqs = [wire_roundtrip(m) for m in neg.start(0.0).submit]
    assert [(m.param1, m.param2) for m in reqs] == [(float(GPI), 25_000.0), (74.0, 100_000.0)]


def test_loop_rate_learned_after_a_refusal_gives_the_exact_limit() -> None:
    """SCHED_LOOP_RATE 70: the limit is 17 ms (58.8 Hz), which the ladder alone would miss."""
    neg = StreamRateNegotiator(1, 1, {GPI: 100.0})
    neg.start(0.0)
    req = only(neg.poll(1.0))  # SCHED_LOOP_RATE late: asked before it came
    assert neg.on_message(param_value(b"SCHED_LOOP_RATE", 70.0, sysid=2), 0.1) == StreamStep()
    assert neg.on_message(param_value(b"SCHED_LOOP_OTHER", 70.0), 0.1) == StreamStep()
    late = neg.on_message(param_value(b"SCHED_LOOP_RATE", 70.0), 1.1)
    assert late.submit == ()
    (learned,) = late.events
    assert isinstance(learned, LoopRateLearned)
    assert learned.max_rate_hz == pytest.approx(1000 / 17)
    assert learned.describe() == "SCHED_LOOP_RATE 70 Hz: streams at most 58.8235 Hz"
    step = neg.on_command_result(denied(req), 0.2)
    req = only(step)
    assert req.param2 == 17_000.0
    assert ardupilot_answer(req.param2, 70) == mavlink2.MAV_RESULT_ACCEPTED
    (ev,) = neg.on_command_result(accepted(req), 0.3).events
    assert isinstance(ev, StreamGranted) and ev.rate_hz == pytest.approx(1000 / 17)


def test_refused_to_the_bottom_gives_up() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0}, read_loop_rate=False)
    req = only(neg.start(0.0))
    asked = [req.param2]
    while True:
        step = neg.on_command_result(denied(req), 0.0)
        if not step.submit:
            break
        req = only(step)
        asked.append(req.param2)
    assert [round(1e6 / us, 3) for us in asked] == [50, 40, 25, 20, 10, 5, 2, 1]
    refused, gave_up = step.events
    assert isinstance(refused, StreamRateRefused) and refused.next_hz is None
    assert isinstance(gave_up, StreamNotGranted)
    assert (gave_up.wanted_hz, gave_up.last_asked_hz) == (50.0, 1.0)
    assert "no rate granted" in gave_up.describe()
    assert neg.done and neg.granted_hz == {GPI: None}


@pytest.mark.parametrize(
    ("outcome", "mav_result", "reason"),
    [
        (CommandOutcome.REFUSED, mavlink2.MAV_RESULT_UNSUPPORTED, "MAV_RESULT_UNSUPPORTED"),
        (CommandOutcome.REFUSED, mavlink2.MAV_RESULT_FAILED, "MAV_RESULT_FAILED"),
        (CommandOutcome.TIMED_OUT, None, "timed_out"),
        (CommandOutcome.CANCELLED, None, "cancelled"),
    ],
)
def test_other_answers_end_the_negotiation(
    outcome: CommandOutcome, mav_result: int | None, reason: str
) -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0}, read_loop_rate=False)
    req = only(neg.start(0.0))
    step = neg.on_command_result(result(req, outcome, mav_result), 1.0)
    assert step.submit == ()
    (ev,) = step.events
    assert isinstance(ev, StreamNotGranted) and ev.reason == reason
    assert neg.done


def test_foreign_and_stale_results_are_ignored() -> None:
    neg = StreamRateNegotiator(1, 1, {GPI: 50.0}, read_loop_rate=False)
    req = only(neg.start(0.0))
    assert neg.on_command_result(denied(req), 0.0).submit  # now asking 40 Hz
    # The 50 Hz answer again (a duplicate ACK matched late), another vehicle, another command.
    assert neg.on_command_result(accepted(req), 0.0) == StreamStep()
    assert neg.on_command_result(result(req, CommandOutcome.ACCEPTED, 0, target=2), 0) == (
        StreamStep()
    )
    mode = wire_roundtrip(cmd.set_mode(1, 1, "AUTO"))
    assert neg.on_command_result(accepted(mode), 0.0) == StreamStep()
    assert neg.granted_hz == {GPI: None}


@pytest.mark.parametrize(("answers_param", "expected_requests"), [(True, 5), (False, 7)])
def test_with_the_pending_commands_against_an_ardupilot_oracle(
    answers_param: bool, expected_requests: int
) -> None:
    """Every request through the real pending, answered over the wire by the C rule; with
    SCHED_LOOP_RATE answered nothing is refused, without it one refusal per fast stream."""
    neg = StreamRateNegotiator(1, 1)  # the service's default streams
    pending = PendingCommands()
    granted: dict[int, float] = {}
    requests = 0

    def feed(step: StreamStep, now_s: float) -> list[Any]:
        sent: list[Any] = []
        for m in step.submit:
            sent += pending.submit(m, now_s, tag="stream rate").send
        for ev in step.events:
            if isinstance(ev, StreamGranted):
                granted[ev.msg_id] = ev.rate_hz
        return sent

    wire = feed(neg.start(0.0), 0.0)
    if answers_param:
        wire += feed(neg.on_message(param_value(b"SCHED_LOOP_RATE", 50.0), 0.05), 0.05)
    else:
        wire += feed(neg.poll(1.0), 1.0)
    now = 1.0
    while wire:
        now += 0.1
        req = wire_roundtrip(wire.pop(0))
        requests += 1
        answer = ardupilot_answer(req.param2, 50)
        ack = through_wire(
            mavlink2.MAVLink_command_ack_message(req.command, answer, 0, 0, 255, 190)
        )
        step = pending.on_message(ack, now)
        wire += step.send
        for ev in step.events:
            assert isinstance(ev, CommandResult)
            wire += feed(neg.on_command_result(ev, now), now)
    assert granted == {GPI: 40.0, ATT: 40.0, 74: 10.0, 42: 2.0, 1: 1.0}
    assert requests == expected_requests
    assert neg.done and pending.pending_count == 0


def test_command_result_carries_the_params_sent() -> None:
    pending = PendingCommands()
    pending.submit(cmd.set_message_interval(1, 1, 33, 25_000), 0.0)
    ack = through_wire(mavlink2.MAVLink_command_ack_message(511, 0, 0, 0, 255, 190))
    (res,) = pending.on_message(ack, 0.1).events
    assert isinstance(res, CommandResult)
    assert res.params == (33.0, 25_000.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    pending.submit(cmd.reposition(1, 1, -35.0, 149.0, 100.0), 0.0)
    ack = through_wire(mavlink2.MAVLink_command_ack_message(192, 0, 0, 0, 255, 190))
    (res,) = pending.on_message(ack, 0.1).events
    assert isinstance(res, CommandResult)
    assert res.params[4:] == (-350_000_000.0, 1_490_000_000.0, 100.0)


def test_invalid_wanted_rates() -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        StreamRateNegotiator(1, 1, {GPI: 0.0})
    with pytest.raises(ValueError, match="min_rate_hz"):
        StreamRateNegotiator(1, 1, {GPI: 5.0}, min_rate_hz=0.0)
