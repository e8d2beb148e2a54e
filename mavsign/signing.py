"""pymavlink's MAVLink 2 signing on one ``MAVLink`` object, with ArduPilot's rules.

What the receiving side does follows ArduPilot (``libraries/GCS_MAVLink/GCS_Signing.cpp``
and the C library's ``mavlink_signature_check``):

- a signed packet is accepted when its signature matches and its timestamp is newer than the
  last one of its stream ``(link_id, sysid, compid)``; a stream not seen before is accepted
  when its timestamp is at most one minute behind our own timestamp, so a replay is rejected
  both on a link that saw the original and after a restart (the timestamp is persisted, see
  :mod:`mavsign.session`);
- unsigned (and wrongly signed) packets are accepted only for the ids of an accept list:
  ArduPilot's is RADIO_STATUS and RADIO, the packets a telemetry radio injects itself.

One repair of pymavlink (no cryptography of our own): ``MAVLink.check_signature`` records a
packet's timestamp as the stream's newest *before* it checks the hash, so one forged packet
with a timestamp far in the future would make every later genuine packet of that stream a
"replay" and every forged stream id would stay in the table. The C library checks the hash
first. :class:`LinkSigning` runs pymavlink's check for its hash alone, then applies the
timestamp rules, and records the timestamp only for a packet that passes both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

#: Seconds between the UNIX epoch and 2015-01-01T00:00:00Z, the MAVLink 2 signing epoch.
SIGNING_EPOCH_UNIX_S = 1_420_070_400
#: One minute in signing timestamp units (10 us): how far behind a new stream may start.
ONE_MINUTE_10US = 60 * 100_000

#: Message ids accepted unsigned, as ArduPilot's ``accept_unsigned_callback``: the telemetry
#: radio's own packets (a SiK radio injects RADIO_STATUS and knows no key).
ACCEPT_UNSIGNED_IDS = frozenset(
    {mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, mavlink2.MAVLINK_MSG_ID_RADIO}
)

#: A stream of signed packets: (link id, source system, source component).
StreamKey = tuple[int, int, int]


def timestamp_10us(unix_time_s: float) -> int:
    """The signing timestamp (10 us units since 2015-01-01 UTC) of a UNIX time in seconds."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def message_name(msg_id: int) -> str:
    """The dialect's name for a message id (``#N`` when it has none)."""
    cls = mavlink2.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else f"#{msg_id}"


@dataclass(frozen=True)
class Rejection:
    """One packet refused: ``kind`` is ``unsigned``, ``bad signature`` or ``replayed`` (a
    timestamp not newer than its stream's, or a new stream over a minute old)."""

    kind: str
    msg_id: int
    src_system: int | None = None

    @property
    def msg_name(self) -> str:
        return message_name(self.msg_id)


@dataclass
class SigningCounts:
    """What the receive side has seen on signed links (totals since start)."""

    signed_ok: int = 0
    bad_signature: int = 0
    replayed: int = 0
    unsigned_rejected: int = 0
    unsigned_accepted: int = 0

    @property
    def rejected(self) -> int:
        return self.bad_signature + self.replayed + self.unsigned_rejected

    def add(self, other: SigningCounts) -> None:
        self.signed_ok += other.signed_ok
        self.bad_signature += other.bad_signature
        self.replayed += other.replayed
        self.unsigned_rejected += other.unsigned_rejected
        self.unsigned_accepted += other.unsigned_accepted


@dataclass
class LinkSigning:
    """Signing switched on for one pymavlink ``MAVLink`` object (one link).

    Everything packed with ``mav`` is signed from then on (``link_id`` and a timestamp that
    only grows: pymavlink adds one per packet and raises it to the newest valid timestamp
    received). ``accept_unsigned``: the message ids accepted without a valid signature, or
    None to accept every unsigned packet (signing our own packets only). ``streams``: the
    table of newest timestamps per stream, shared between the links of one program so that
    a packet captured on one link is a replay on every other (ArduPilot shares it too).
    ``first_rejection`` is the first packet refused, for a one-time warning.
    """

    mav: Any
    key: bytes
    link_id: int
    timestamp_10us: int
    accept_unsigned: frozenset[int] | None = ACCEPT_UNSIGNED_IDS
    streams: dict[StreamKey, int] | None = None
    counts: SigningCounts = field(default_factory=SigningCounts)
    first_rejection: Rejection | None = None
    on_reject: Callable[[Rejection], None] | None = None
    _signed_failed: Rejection | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError(f"a MAVLink 2 signing key is 32 bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link_id must be 0..255, got {self.link_id}")
        sig = self.mav.signing
        sig.secret_key = bytes(self.key)
        sig.sign_outgoing = True
        sig.link_id = self.link_id
        sig.timestamp = max(int(sig.timestamp), int(self.timestamp_10us))
        if self.streams is not None:
            sig.stream_timestamps = self.streams
        sig.allow_unsigned_callback = self._allow_unsigned
        original = self.mav.check_signature

        def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
            return self._check(original, msgbuf, src_system, src_component)

        # pymavlink calls self.check_signature(...): an instance attribute takes precedence.
        self.mav.check_signature = check_signature

    @property
    def timestamp(self) -> int:
        """The timestamp the next packet we send will carry (10 us units since 2015)."""
        return int(self.mav.signing.timestamp)

    def advance_to(self, timestamp_10us: int) -> None:
        """Never send with a timestamp behind ``timestamp_10us`` (the wall clock, typically):
        an idle link would otherwise fall more than a minute behind, and a peer that meets
        it as a new stream (after the peer restarts) would refuse it."""
        sig = self.mav.signing
        sig.timestamp = max(int(sig.timestamp), int(timestamp_10us))

    def _check(
        self, original: Callable[..., bool], msgbuf: bytearray, src_system: int, src_component: int
    ) -> bool:
        """The C library's order: the hash first (pymavlink's), then the timestamp rules."""
        sig = self.mav.signing
        table: dict[StreamKey, int] = sig.stream_timestamps
        key = (msgbuf[-13], src_system, src_component)
        tlow, thigh = self.mav.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        stamp = tlow + (thigh << 32)
        own = int(sig.timestamp)
        before = table.pop(key, None)
        # With no entry for the stream and our timestamp at 0, pymavlink's check is its hash
        # alone (its timestamp tests cannot fail); the rules are applied here, after it.
        sig.timestamp = 0
        try:
            hash_ok = bool(original(msgbuf, src_system, src_component))
        finally:
            sig.timestamp = own
        # A new stream over a minute old, or a packet not newer than its stream's last.
        stale = stamp + ONE_MINUTE_10US < own if before is None else stamp <= before
        if hash_ok and not stale:
            table[key] = stamp
            sig.timestamp = max(own, stamp)
            self.counts.signed_ok += 1
            self._signed_failed = None
            return True
        if before is None:
            table.pop(key, None)
        else:
            table[key] = before
        msg_id = int.from_bytes(bytes(msgbuf[7:10]), "little") if msgbuf[0] == 0xFD else -1
        kind = "bad signature" if not hash_ok else "replayed"
        self._signed_failed = Rejection(kind, msg_id, src_system)
        return False

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's callback for every packet without a valid signature."""
        failed, self._signed_failed = self._signed_failed, None
        if self.accept_unsigned is None or msg_id in self.accept_unsigned:
            self.counts.unsigned_accepted += 1
            return True
        if failed is not None:
            rejection = failed
            if failed.kind == "replayed":
                self.counts.replayed += 1
            else:
                self.counts.bad_signature += 1
        else:
            rejection = Rejection("unsigned", msg_id)
            self.counts.unsigned_rejected += 1
        if self.first_rejection is None:
            self.first_rejection = rejection
        if self.on_reject is not None:
            self.on_reject(rejection)
        return False
