"""Per-link MAVLink 2 codec of the vehicle: the neutral ``mavcommon.codec.MavCodec`` (the
same parser, with resync, as the ground station's), plus counters shared by all links.

Each link has its own instance, so sequence numbers and parser state are per link (as an
autopilot keeps them per channel). Bad CRCs, garbage and unknown message ids are counted and
dropped here; nothing raises. Several vehicles on one link (``gcs-sitl --vehicles``) share
its parser and signing; each packs with its own system id and sequence numbers
(``pack_as``), as through a router in front of several autopilots.
"""

from __future__ import annotations

from dataclasses import dataclass

from mavcommon.codec import MavCodec, MavMessage

Message = MavMessage
"""A pymavlink ``MAVLink_message`` (pymavlink ships no type information)."""

# MavCodec's counters that mean "received and not delivered".
_BAD_DATA = ("bad_prefix_events", "bad_packets", "bad_signature", "parser_resets")


@dataclass(slots=True)
class CodecCounters:
    """What a vehicle's codecs have seen: valid messages and rejected input."""

    messages_in: int = 0
    bad_data: int = 0
    unknown: int = 0
    messages_out: int = 0
    bytes_out: int = 0


class LinkCodec(MavCodec):
    """Parse bytes of one link into messages and pack messages for it; every link adds to
    one ``counters`` (the endpoint's totals)."""

    def __init__(self, sysid: int, compid: int, counters: CodecCounters | None = None) -> None:
        super().__init__(sysid, compid)
        self.counters = counters if counters is not None else CodecCounters()
        # Next sequence number of each other system id that sends through this link.
        self._other_seqs: dict[int, int] = {}

    def parse(self, data: bytes, *, datagram: bool = False) -> list[Message]:
        """Messages decoded from ``data``; bad data and unknown ids are counted, not returned.

        With ``datagram`` (UDP) a frame left incomplete at the end is discarded, so a garbage
        datagram cannot swallow the start of the next one.
        """
        own = self._counts
        bad0 = sum(own[k] for k in _BAD_DATA)
        unknown0 = own["unknown_messages"]
        out = self.feed(data, datagram=datagram)
        c = self.counters
        c.messages_in += len(out)
        c.bad_data += sum(own[k] for k in _BAD_DATA) - bad0
        c.unknown += own["unknown_messages"] - unknown0
        return out

    def pack(self, msg: Message) -> bytes:
        """The wire bytes of ``msg`` with this link's next sequence number."""
        data = self.encode(msg)
        self.counters.messages_out += 1
        self.counters.bytes_out += len(data)
        return data

    def pack_as(self, msg: Message, src_system: int) -> bytes:
        """The wire bytes of ``msg`` from system ``src_system`` (another vehicle behind this
        link): that system's own sequence numbers, this link's component id and signing (a
        signed link signs every vehicle's packets, its timestamp growing across all)."""
        if src_system == self.src_system:
            return self.pack(msg)
        mav = self.mav
        own_system, own_seq = mav.srcSystem, mav.seq
        mav.srcSystem, mav.seq = src_system, self._other_seqs.get(src_system, 0)
        try:
            data = self.pack(msg)
            self._other_seqs[src_system] = mav.seq
        finally:
            mav.srcSystem, mav.seq = own_system, own_seq
        return data
