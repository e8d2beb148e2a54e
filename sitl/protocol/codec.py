"""Per-link MAVLink 2 codec: pymavlink's generated parser/packer, no I/O of its own.

Each link has its own instance, so sequence numbers and parser state are per link (as an
autopilot keeps them per channel). Bad CRCs, garbage and unknown message ids are counted and
dropped here; nothing raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

Message = Any
"""A pymavlink ``MAVLink_message`` (pymavlink ships no type information)."""


@dataclass(slots=True)
class CodecCounters:
    """What a codec has seen: valid messages and rejected input."""

    messages_in: int = 0
    bad_data: int = 0
    unknown: int = 0
    messages_out: int = 0
    bytes_out: int = 0


class LinkCodec:
    """Parse bytes of one link into messages and pack messages for it."""

    def __init__(self, sysid: int, compid: int, counters: CodecCounters | None = None) -> None:
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._mav.robust_parsing = True
        self.counters = counters if counters is not None else CodecCounters()

    def parse(self, data: bytes, *, datagram: bool = False) -> list[Message]:
        """Messages decoded from ``data``; bad data and unknown ids are counted, not returned.

        With ``datagram`` (UDP) a frame left incomplete at the end is discarded, so a garbage
        datagram cannot swallow the start of the next one.
        """
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # robust_parsing should prevent it; never let a packet kill a link
            msgs = []
            self.counters.bad_data += 1
            self._reset()
        out: list[Message] = []
        c = self.counters
        for msg in msgs:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                c.bad_data += 1
            elif isinstance(msg, mavlink2.MAVLink_unknown):
                c.unknown += 1
            else:
                c.messages_in += 1
                out.append(msg)
        if datagram and self._mav.buf_len():
            c.bad_data += 1
            self._reset()
        return out

    def _reset(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def pack(self, msg: Message) -> bytes:
        """The wire bytes of ``msg`` with this link's next sequence number."""
        mav = self._mav
        data: bytes = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.counters.messages_out += 1
        self.counters.bytes_out += len(data)
        return data
