"""Telemetry stream rates: ask the vehicle for what it can give (sans-I/O).

The service wants GLOBAL_POSITION_INT and ATTITUDE fast (50 Hz): every camera frame and
roll command runs on them. ArduPilot refuses a SET_MESSAGE_INTERVAL faster than its main
loop allows (``GCS_MAVLINK::set_message_interval`` in libraries/GCS_MAVLink/GCS_Common.cpp):

- ``interval_us`` is cast to an integer and truncated to whole milliseconds (< 1000 us is
  1 ms, > 60 s is 60 s; -1 stops the stream, 0 restores the default, other negatives are
  DENIED);
- ``cap_message_interval`` allows at most 0.8 x SCHED_LOOP_RATE: with ``period_us =
  1000000 / SCHED_LOOP_RATE`` (integer division; the scheduler clamps the rate to 50..2000
  Hz at boot) a request is refused when ``interval_ms < floor(period_us / 800)``, with
  COMMAND_ACK ``MAV_RESULT_DENIED`` and STATUSTEXT (INFO) "Requested rate for message ID
  <id> too fast. Increase SCHED_LOOP_RATE".

ArduPlane's default SCHED_LOOP_RATE is 50 Hz (AP_Scheduler's default outside Copter and
Sub; 300 Hz with Q_ENABLE), so the shortest interval is 25 ms, 40 Hz, and a 50 Hz request
is DENIED. Until this module the service never asked again and the vehicle kept its 1 Hz
default.

:class:`StreamRateNegotiator` first reads SCHED_LOOP_RATE (PARAM_REQUEST_READ). Streams at
or below :data:`ALWAYS_GRANTED_HZ` (40 Hz: what ArduPilot grants at its slowest loop rate)
are asked at once; faster ones wait for the answer and are then capped at exactly what
ArduPilot permits (:func:`ardupilot_max_rate_hz`), so an ArduPilot vehicle refuses
nothing. A vehicle without the parameter (PX4, an old stub) never answers: after
``loop_rate_wait_s`` the fast streams are asked at their wanted rate, and each DENIED
asks again one step lower (:data:`RATE_LADDER_HZ`: 50 -> 40 -> 25 -> 20 -> 10 -> 5 -> 2
-> 1 Hz), as does a refusal whatever its cause.

It is fed :class:`~gcs_guidance.protocol.commands.CommandResult`s of its own
SET_MESSAGE_INTERVALs (the shell submits them through the PendingCommands, which matches
the ACKs and retries) and PARAM_VALUE messages, and returns what to submit and send. No
clock is read; ``now_s`` only stamps the events.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from gcs_guidance.protocol.codec import MavMessage, mavlink
from gcs_guidance.protocol.commands import (
    DEFAULT_TELEMETRY_RATES_HZ,
    CommandOutcome,
    CommandResult,
    set_message_interval,
)

#: Rates tried after a refusal, fastest first: each DENIED moves to the next lower one.
#: 40 Hz is on it because it is exactly ArduPlane's default limit (SCHED_LOOP_RATE 50).
RATE_LADDER_HZ: tuple[float, ...] = (
    400.0,
    200.0,
    100.0,
    50.0,
    40.0,
    25.0,
    20.0,
    10.0,
    5.0,
    2.0,
    1.0,
)

#: No ArduPilot refuses this rate (Hz): SCHED_LOOP_RATE is at least 50 Hz, 0.8 x 50 = 40.
ALWAYS_GRANTED_HZ = 40.0

#: How long (s) fast streams wait for SCHED_LOOP_RATE before being asked regardless.
LOOP_RATE_WAIT_S = 1.0

#: The ArduPilot parameter that bounds stream rates.
LOOP_RATE_PARAM = "SCHED_LOOP_RATE"

#: AP_Scheduler clamps SCHED_LOOP_RATE to this range (Hz) when it starts.
ARDUPILOT_LOOP_RATE_MIN_HZ = 50
ARDUPILOT_LOOP_RATE_MAX_HZ = 2000


def ardupilot_min_interval_ms(loop_rate_hz: float) -> int:
    """The shortest stream interval (whole ms) ArduPilot accepts at ``loop_rate_hz``.

    ``cap_message_interval`` refuses ``interval_ms`` when ``interval_ms * 800 <
    period_us`` and ``uint16(period_us / 800.0f) > interval_ms``; both hold exactly when
    ``interval_ms < period_us // 800``.
    """
    rate = min(max(int(loop_rate_hz), ARDUPILOT_LOOP_RATE_MIN_HZ), ARDUPILOT_LOOP_RATE_MAX_HZ)
    period_us = 1_000_000 // rate
    return max(1, period_us // 800)


def ardupilot_max_rate_hz(loop_rate_hz: float) -> float:
    """The fastest stream rate (Hz) ArduPilot grants at SCHED_LOOP_RATE ``loop_rate_hz``."""
    return 1000.0 / ardupilot_min_interval_ms(loop_rate_hz)


def interval_us_for(rate_hz: float) -> int:
    """SET_MESSAGE_INTERVAL's ``interval_us`` for ``rate_hz`` (> 0)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    return max(1, round(1e6 / rate_hz))


def message_name(msg_id: int) -> str:
    entry = mavlink.mavlink_map.get(msg_id)
    return entry.msgname if entry is not None else f"MSG({msg_id})"


# -- events ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamGranted:
    """The vehicle accepted ``rate_hz`` for ``msg_id`` (``wanted_hz`` was asked first)."""

    msg_id: int
    name: str
    rate_hz: float
    wanted_hz: float
    requests: int  #: SET_MESSAGE_INTERVALs it took (1: the wanted rate at once)
    time_s: float

    def describe(self) -> str:
        if self.rate_hz == self.wanted_hz:
            return f"{self.name} at {self.rate_hz:g} Hz"
        n = "request" if self.requests == 1 else "requests"
        return (
            f"{self.name} at {self.rate_hz:g} Hz (wanted {self.wanted_hz:g} Hz,"
            f" {self.requests} {n})"
        )


@dataclass(frozen=True)
class StreamRateRefused:
    """``asked_hz`` was refused; ``next_hz`` is asked next (None: no lower rate left)."""

    msg_id: int
    name: str
    asked_hz: float
    result_name: str
    next_hz: float | None
    time_s: float

    def describe(self) -> str:
        then = f"asking {self.next_hz:g} Hz" if self.next_hz is not None else "giving up"
        return f"{self.name} at {self.asked_hz:g} Hz refused ({self.result_name}); {then}"


@dataclass(frozen=True)
class StreamNotGranted:
    """No rate was granted for ``msg_id``: the vehicle keeps streaming it at its default."""

    msg_id: int
    name: str
    wanted_hz: float
    last_asked_hz: float
    reason: str
    time_s: float

    def describe(self) -> str:
        return (
            f"{self.name}: no rate granted (wanted {self.wanted_hz:g} Hz, last asked"
            f" {self.last_asked_hz:g} Hz: {self.reason}); the vehicle's default rate stays"
        )


@dataclass(frozen=True)
class LoopRateLearned:
    """The vehicle's SCHED_LOOP_RATE, and the fastest stream rate it implies."""

    loop_rate_hz: float
    max_rate_hz: float
    time_s: float

    def describe(self) -> str:
        return (
            f"{LOOP_RATE_PARAM} {self.loop_rate_hz:g} Hz: streams at most {self.max_rate_hz:g} Hz"
        )


StreamEvent = StreamGranted | StreamRateRefused | StreamNotGranted | LoopRateLearned


@dataclass(frozen=True)
class StreamStep:
    """What a negotiator call produced.

    ``submit``: SET_MESSAGE_INTERVAL commands for the PendingCommands (ACKed, retried);
    ``send``: plain messages (PARAM_REQUEST_READ); ``events``: what happened, for the log.
    """

    submit: tuple[MavMessage, ...] = ()
    send: tuple[MavMessage, ...] = ()
    events: tuple[StreamEvent, ...] = ()


@dataclass
class _Stream:
    wanted_hz: float
    asked_hz: float
    asked_interval_us: int
    requests: int = 0
    granted_hz: float | None = None
    finished: bool = False


@dataclass
class StreamRateNegotiator:
    """Negotiate one vehicle's telemetry rates (see the module docstring).

    ``wanted_hz``: msg id -> rate; ``ladder_hz``: rates tried after a refusal;
    ``min_rate_hz``: nothing slower is asked (the vehicle's default is left instead);
    ``read_loop_rate``: ask for SCHED_LOOP_RATE at start, holding streams faster than
    :data:`ALWAYS_GRANTED_HZ` until it is known or ``loop_rate_wait_s`` has passed
    (:meth:`poll`).
    """

    target_system: int
    target_component: int
    wanted_hz: Mapping[int, float] = field(default_factory=lambda: dict(DEFAULT_TELEMETRY_RATES_HZ))
    ladder_hz: tuple[float, ...] = RATE_LADDER_HZ
    min_rate_hz: float = 1.0
    read_loop_rate: bool = True
    loop_rate_hz: float | None = None
    loop_rate_wait_s: float = LOOP_RATE_WAIT_S
    _streams: dict[int, _Stream] = field(default_factory=dict, init=False)
    _started: bool = field(default=False, init=False)
    #: Streams waiting for SCHED_LOOP_RATE, in request order, and until when (s).
    _held: list[int] = field(default_factory=list, init=False)
    _hold_until_s: float = field(default=math.inf, init=False)

    def __post_init__(self) -> None:
        for msg_id, rate in self.wanted_hz.items():
            if not (math.isfinite(rate) and rate > 0.0):
                raise ValueError(f"wanted rate of message {msg_id} must be > 0, got {rate!r}")
        if not self.min_rate_hz > 0.0:
            raise ValueError(f"min_rate_hz must be > 0, got {self.min_rate_hz!r}")

    # -- queries -------------------------------------------------------------------------------
    @property
    def max_rate_hz(self) -> float | None:
        """The fastest rate the vehicle permits, once SCHED_LOOP_RATE is known."""
        return None if self.loop_rate_hz is None else ardupilot_max_rate_hz(self.loop_rate_hz)

    @property
    def granted_hz(self) -> dict[int, float | None]:
        """msg id -> granted rate (None: not granted, or not answered yet)."""
        return {mid: s.granted_hz for mid, s in self._streams.items()}

    @property
    def done(self) -> bool:
        """Every stream has its final answer (granted or given up)."""
        return self._started and all(s.finished for s in self._streams.values())

    # -- inputs --------------------------------------------------------------------------------
    def start(self, now_s: float) -> StreamStep:
        """The first requests: SCHED_LOOP_RATE, then one SET_MESSAGE_INTERVAL per stream."""
        if self._started:
            raise RuntimeError("StreamRateNegotiator.start called twice")
        self._started = True
        send: tuple[MavMessage, ...] = ()
        if self.read_loop_rate:
            send = (
                mavlink.MAVLink_param_request_read_message(
                    self.target_system, self.target_component, LOOP_RATE_PARAM.encode(), -1
                ),
            )
        hold = self.read_loop_rate and self.loop_rate_hz is None
        submit = []
        for msg_id, wanted in self.wanted_hz.items():
            rate_hz, interval_us = self._capped(wanted)
            stream = _Stream(wanted, rate_hz, interval_us)
            self._streams[msg_id] = stream
            if hold and rate_hz > ALWAYS_GRANTED_HZ:
                self._held.append(msg_id)
            else:
                submit.append(self._request(msg_id, stream))
        if self._held:
            self._hold_until_s = now_s + self.loop_rate_wait_s
        return StreamStep(submit=tuple(submit), send=send)

    def poll(self, now_s: float) -> StreamStep:
        """Ask for the held streams once SCHED_LOOP_RATE has not come in time."""
        if not self._held or now_s < self._hold_until_s:
            return StreamStep()
        return StreamStep(submit=self._release())

    @property
    def next_deadline_s(self) -> float | None:
        """When :meth:`poll` next has something to do (None: nothing held)."""
        return self._hold_until_s if self._held else None

    def _release(self) -> tuple[MavMessage, ...]:
        held, self._held, self._hold_until_s = self._held, [], math.inf
        out = []
        for msg_id in held:
            stream = self._streams[msg_id]
            stream.asked_hz, stream.asked_interval_us = self._capped(stream.wanted_hz)
            out.append(self._request(msg_id, stream))
        return tuple(out)

    def on_message(self, msg: MavMessage, now_s: float) -> StreamStep:
        """Feed any received message; only the target's PARAM_VALUE SCHED_LOOP_RATE counts."""
        if msg.get_type() != "PARAM_VALUE" or self.loop_rate_hz is not None:
            return StreamStep()
        if msg.get_srcSystem() != self.target_system:
            return StreamStep()
        name = msg.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        if name.rstrip("\x00") != LOOP_RATE_PARAM:
            return StreamStep()
        value = float(msg.param_value)
        if not (math.isfinite(value) and value > 0.0):
            return StreamStep()
        self.loop_rate_hz = value
        return StreamStep(
            submit=self._release(),
            events=(LoopRateLearned(value, ardupilot_max_rate_hz(value), now_s),),
        )

    def on_command_result(self, result: CommandResult, now_s: float) -> StreamStep:
        """Feed every CommandResult; only this negotiator's SET_MESSAGE_INTERVALs count."""
        if result.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL or len(result.params) < 2:
            return StreamStep()
        if (result.target_system, result.target_component) != (
            self.target_system,
            self.target_component,
        ):
            return StreamStep()
        msg_id, interval_us = int(result.params[0]), int(result.params[1])
        stream = self._streams.get(msg_id)
        # A result for an interval we no longer ask for (superseded by someone else) is stale.
        if stream is None or stream.finished or interval_us != stream.asked_interval_us:
            return StreamStep()
        name = message_name(msg_id)
        if result.accepted:
            stream.finished = True
            stream.granted_hz = stream.asked_hz
            return StreamStep(
                events=(
                    StreamGranted(
                        msg_id, name, stream.asked_hz, stream.wanted_hz, stream.requests, now_s
                    ),
                )
            )
        if result.outcome is CommandOutcome.SUPERSEDED:
            return StreamStep()
        if result.outcome is CommandOutcome.REFUSED and result.result == mavlink.MAV_RESULT_DENIED:
            # ArduPilot's answer to "too fast" (and to an unknown message id, where every
            # lower rate is refused as well, ending the ladder after a few requests).
            lower = self._next_lower(stream.asked_hz)
            refused = StreamRateRefused(
                msg_id, name, stream.asked_hz, result.result_name or "DENIED", lower, now_s
            )
            if lower is None:
                stream.finished = True
                gave_up = StreamNotGranted(
                    msg_id, name, stream.wanted_hz, stream.asked_hz, "no lower rate left", now_s
                )
                return StreamStep(events=(refused, gave_up))
            stream.asked_hz, stream.asked_interval_us = self._capped(lower)
            return StreamStep(submit=(self._request(msg_id, stream),), events=(refused,))
        # UNSUPPORTED, FAILED, TEMPORARILY_REJECTED, no answer, link lost: a slower rate
        # would not change the answer, so the vehicle keeps its default.
        stream.finished = True
        reason = result.result_name if result.result_name else result.outcome.value
        return StreamStep(
            events=(
                StreamNotGranted(
                    msg_id, name, stream.wanted_hz, stream.asked_hz, reason or "refused", now_s
                ),
            )
        )

    # -- internals -----------------------------------------------------------------------------
    def _capped(self, rate_hz: float) -> tuple[float, int]:
        """``rate_hz`` or, if faster, the vehicle's limit, with its exact interval in us."""
        limit = self.max_rate_hz
        if self.loop_rate_hz is not None and limit is not None and rate_hz > limit:
            return limit, ardupilot_min_interval_ms(self.loop_rate_hz) * 1000
        return rate_hz, interval_us_for(rate_hz)

    def _next_lower(self, asked_hz: float) -> float | None:
        """The next rate to try below ``asked_hz`` (capped by the known limit), or None."""
        candidates = [r for r in self.ladder_hz if r < asked_hz and r >= self.min_rate_hz]
        limit = self.max_rate_hz
        if limit is not None and limit < asked_hz and limit >= self.min_rate_hz:
            candidates.append(limit)
        return max(candidates) if candidates else None

    def _request(self, msg_id: int, stream: _Stream) -> MavMessage:
        stream.requests += 1
        return set_message_interval(
            self.target_system, self.target_component, msg_id, stream.asked_interval_us
        )


# -- fitting the rates to the link's bandwidth --------------------------------------------------

#: Share of the link's bandwidth the fitted telemetry may use: 10 points below the 60 %
#: ceiling, for what is not fitted (retries, mission transfers, STATUSTEXT, the vehicle's
#: own one-off messages) and a radio's framing overhead.
LINK_BUDGET_FRACTION = 0.5

#: Streams ArduPlane (and the stub) send by default that the service does not use: on a
#: limited link they are asked down to this rate (Hz) instead of left at the default.
LINK_QUIET_STREAMS_HZ: Mapping[int, float] = {
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
}

#: What the vehicle sends that is not negotiated (bytes/s): HEARTBEAT at 1 Hz,
#: EXTENDED_SYS_STATE at 1 Hz, HOME_POSITION every 5 s, a STATUSTEXT now and then.
LINK_BACKGROUND_BPS = 150.0

#: MAVLink 2 framing around a payload: 10 header bytes and a 2-byte checksum; a signature
#: adds 13.
MAVLINK2_OVERHEAD_BYTES = 12
MAVLINK2_SIGNATURE_BYTES = 13


def packet_bytes(msg_id: int, signed: bool = False) -> int:
    """The largest MAVLink 2 packet of ``msg_id`` (extensions included, no zero-trimming)."""
    cls = mavlink.mavlink_map[msg_id]
    size = int(cls.unpacker.size) + MAVLINK2_OVERHEAD_BYTES
    return size + (MAVLINK2_SIGNATURE_BYTES if signed else 0)


def telemetry_bytes_per_s(rates_hz: Mapping[int, float], signed: bool = False) -> float:
    """Bytes/s of the streams ``rates_hz`` (msg id -> Hz), at their largest packet size."""
    return sum(packet_bytes(mid, signed) * hz for mid, hz in rates_hz.items())


def fit_rates_to_link(
    wanted_hz: Mapping[int, float],
    bandwidth_Bps: float,
    *,
    budget_fraction: float = LINK_BUDGET_FRACTION,
    signed: bool = False,
    ladder_hz: tuple[float, ...] = RATE_LADDER_HZ,
    min_rate_hz: float = 1.0,
) -> dict[int, float]:
    """Telemetry rates (msg id -> Hz) that fit ``budget_fraction`` of ``bandwidth_Bps``.

    The result holds :data:`LINK_QUIET_STREAMS_HZ` (unused default streams asked down),
    first, then ``wanted_hz``. While the total (with :data:`LINK_BACKGROUND_BPS`) is over budget,
    the fastest stream (the lowest message id among equals, so GLOBAL_POSITION_INT and
    ATTITUDE fall together) moves one step down ``ladder_hz``; no stream goes below
    ``min_rate_hz``, so on a very slow link the result may still be over budget.
    """
    if not (math.isfinite(bandwidth_Bps) and bandwidth_Bps > 0.0):
        raise ValueError(f"bandwidth_Bps must be finite and > 0, got {bandwidth_Bps!r}")
    # The streams asked down come first: the negotiator asks in this order, one
    # SET_MESSAGE_INTERVAL per round trip, so the link sheds load before it takes more.
    rates = {mid: hz for mid, hz in LINK_QUIET_STREAMS_HZ.items() if mid not in wanted_hz}
    rates.update({mid: float(hz) for mid, hz in wanted_hz.items()})
    budget = budget_fraction * bandwidth_Bps - LINK_BACKGROUND_BPS
    while telemetry_bytes_per_s(rates, signed) > budget:
        lowerable = [
            (hz, -mid) for mid, hz in rates.items() if any(min_rate_hz <= r < hz for r in ladder_hz)
        ]
        if not lowerable:
            break
        hz, neg_mid = max(lowerable)
        rates[-neg_mid] = max(r for r in ladder_hz if min_rate_hz <= r < hz)
    return rates
