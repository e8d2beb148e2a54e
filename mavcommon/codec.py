"""MAVLink wire codec: pymavlink's generated ``MAVLink`` parser/packer without any I/O.

Both ends use it (the service through ``gcs_guidance.protocol.codec``, the SITL through
``sitl.protocol.codec``): one parser with resync after a false frame start, one packer.

The dialect module is imported directly (not through ``mavutil``): ``mavutil`` sets the
process-wide ``MAVLINK20`` environment variable on the first MAVLink 2 packet, which would
change the behaviour of every other pymavlink user in the process.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

#: The generated dialect module, re-exported so callers use one consistent dialect.
mavlink = mavlink2

#: Any decoded pymavlink message (the generated classes are untyped for mypy).
MavMessage = Any

#: Seconds between the UNIX epoch and 2015-01-01T00:00:00Z, the MAVLink 2 signing epoch.
SIGNING_EPOCH_UNIX_S = 1_420_070_400


@dataclass(frozen=True)
class CodecStats:
    """Counters of one codec, as a snapshot.

    ``bad_prefix_bytes`` counts bytes skipped while hunting for a start-of-frame marker
    (line noise, another protocol); ``bad_packets`` counts framed packets that failed to
    decode (bad CRC, bad length, bad incompat flags); ``bad_signature`` counts signed-link
    rejections; ``unknown_messages`` counts well-framed packets whose id the dialect lacks
    (their CRC cannot be checked, so they are dropped too).
    """

    bytes_in: int = 0
    messages_in: int = 0
    bad_prefix_events: int = 0
    bad_prefix_bytes: int = 0
    bad_packets: int = 0
    bad_signature: int = 0
    unknown_messages: int = 0
    parser_resets: int = 0
    messages_out: int = 0
    bytes_out: int = 0

    @property
    def dropped(self) -> int:
        """Everything received and not delivered (events, not bytes)."""
        return (
            self.bad_prefix_events
            + self.bad_packets
            + self.bad_signature
            + self.unknown_messages
            + self.parser_resets
        )


def signing_timestamp_10us(unix_time_s: float) -> int:
    """MAVLink 2 signing timestamp (10 µs units since 2015-01-01) for a UNIX time in seconds."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class MavCodec:
    """Bytes <-> pymavlink messages for one link, sans-I/O.

    ``feed`` never raises on wire data: undecodable input is counted in :attr:`stats` and
    dropped. ``encode`` packs with this codec's source ids and an 8-bit sequence counter,
    signing the packet if :meth:`enable_signing` was called.
    """

    def __init__(self, src_system: int = 255, src_component: int = 190) -> None:
        if not (0 <= src_system <= 255 and 0 <= src_component <= 255):
            raise ValueError(
                f"MAVLink ids must be 0..255, got src_system={src_system} "
                f"src_component={src_component}"
            )
        self._mav = mavlink2.MAVLink(None, src_system, src_component)
        # robust_parsing turns bad prefixes and bad CRCs into MAVLink_bad_data messages
        # instead of exceptions, so one noisy byte never aborts a whole datagram.
        self._mav.robust_parsing = True
        self._counts: dict[str, int] = dict.fromkeys(CodecStats.__dataclass_fields__, 0)

    @property
    def src_system(self) -> int:
        return int(self._mav.srcSystem)

    @property
    def src_component(self) -> int:
        return int(self._mav.srcComponent)

    @property
    def mav(self) -> Any:
        """The underlying ``pymavlink`` ``MAVLink`` object (for its ``*_encode`` helpers)."""
        return self._mav

    @property
    def stats(self) -> CodecStats:
        """A frozen snapshot of the counters."""
        return CodecStats(**self._counts)

    # -- signing ---------------------------------------------------------------------------

    def enable_signing(
        self,
        secret_key: bytes,
        initial_timestamp_10us: int,
        *,
        link_id: int = 0,
        sign_outgoing: bool = True,
        accept_unsigned: bool = False,
    ) -> None:
        """Enable MAVLink 2 signing with pymavlink's implementation.

        ``initial_timestamp_10us`` is passed in (see :func:`signing_timestamp_10us`) because
        this layer reads no clock. With ``accept_unsigned`` false, unsigned packets are
        rejected and counted in ``bad_signature``.
        """
        if len(secret_key) != 32:
            raise ValueError(f"MAVLink 2 signing key must be 32 bytes, got {len(secret_key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"signing link_id must be 0..255, got {link_id}")
        signing = self._mav.signing
        signing.secret_key = bytes(secret_key)
        signing.sign_outgoing = sign_outgoing
        signing.link_id = link_id
        signing.timestamp = int(initial_timestamp_10us)
        signing.allow_unsigned_callback = (lambda _mav, _msgid: True) if accept_unsigned else None

    def disable_signing(self) -> None:
        signing = self._mav.signing
        signing.secret_key = None
        signing.sign_outgoing = False
        signing.allow_unsigned_callback = None
        signing.link_id = 0

    # -- receive ---------------------------------------------------------------------------

    def feed(self, data: bytes, *, datagram: bool = False) -> list[MavMessage]:
        """Parse received bytes (any chunking); return the complete, valid messages in order.

        With ``datagram`` (UDP, where a datagram carries whole packets) a frame left
        incomplete at the end is discarded and counted in ``parser_resets``, so a garbage
        datagram cannot swallow the start of the next one.
        """
        c = self._counts
        c["bytes_in"] += len(data)
        out: list[MavMessage] = []
        mav = self._mav
        try:
            msg = mav.parse_char(data)
            while msg is not None:
                self._classify(msg, out)
                msg = mav.parse_char(b"")
        except Exception:
            # robust_parsing should make this unreachable; if pymavlink still throws,
            # drop its buffer rather than let one bad packet wedge the link.
            c["parser_resets"] += 1
            self._reset_parser()
        if datagram and mav.buf_len():
            c["parser_resets"] += 1
            self._reset_parser()
        return out

    def _classify(self, msg: MavMessage, out: list[MavMessage]) -> None:
        c = self._counts
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if reason == "Bad prefix":
                c["bad_prefix_events"] += 1
                c["bad_prefix_bytes"] += len(msg.data)
            elif "signature" in reason.lower():
                c["bad_signature"] += 1  # well framed, just not ours: no resync
            else:
                c["bad_packets"] += 1
                self._resync(bytes(msg.data))
        elif kind.startswith("UNKNOWN"):
            # Its CRC cannot be checked (no CRC_EXTRA for the id), so it is as likely a
            # false frame start in noise as a real message from a newer dialect: resync.
            # For a real packet this only costs some bad-prefix counts.
            c["unknown_messages"] += 1
            self._resync(bytes(msg.get_msgbuf()))
        else:
            c["messages_in"] += 1
            out.append(msg)

    def _resync(self, bad_frame: bytes) -> None:
        """Re-parse a rejected frame from its second byte.

        A stray 0xFD/0xFE in line noise looks like a frame start whose bogus length can
        swallow up to 280 following bytes; pymavlink would then drop every real packet
        inside it with the CRC failure. Pushing the bytes back (minus the false start)
        recovers them. Each resync consumes at least one byte, so this terminates.
        """
        mav = self._mav
        rest = bytes(mav.buf[mav.buf_index :])
        mav.buf = bytearray(bad_frame[1:]) + rest
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._mav.have_prefix_error = False

    # -- send ------------------------------------------------------------------------------

    def encode(self, msg: MavMessage) -> bytes:
        """Pack a message with this codec's ids and the next sequence number."""
        buf = bytes(msg.pack(self._mav))
        # MAVLink.send() would also write to a file; we only need its bookkeeping.
        self._mav.seq = (self._mav.seq + 1) % 256
        self._counts["messages_out"] += 1
        self._counts["bytes_out"] += len(buf)
        return buf
