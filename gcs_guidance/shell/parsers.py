"""The parsers of one vehicle link's received bytes, shared by the one-vehicle service and
the fleet (``shell.fleet``), which both read a link this way.

A datagram link (udp) or a single byte stream (tcp client, serial) has one parser. A TCP
server (``tcpin``) has one byte stream per client: each gets its own parser (interleaved
partial packets from two clients would corrupt a shared one, and a resync on one client's
garbage would throw away another's packets), keyed by the link's peer name and dropped when
the client disconnects.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable

from gcs_guidance.protocol.codec import CodecStats, MavCodec
from mavsign import SigningSession

log = logging.getLogger("gcs_guidance.service")


class PeerParsers:
    """``for_peer(peer)`` is the parser for bytes from ``peer``: ``main`` unless
    ``per_peer``, else a new one per client (``make()``), attached to ``signing`` under its
    own signing link id (0 is ``main``'s)."""

    def __init__(
        self,
        main: MavCodec,
        make: Callable[[], MavCodec],
        *,
        per_peer: bool = False,
        signing: SigningSession | None = None,
    ) -> None:
        self.main = main
        self.per_peer = per_peer
        self._make = make
        self._signing = signing
        self._codecs: dict[str, MavCodec] = {}
        self._link_ids: dict[str, int] = {}
        self._next_link_id = itertools.count(1)
        #: Receive counters of the clients that have disconnected, summed.
        self.closed = CodecStats()

    @property
    def by_peer(self) -> dict[str, CodecStats]:
        """Receive counters of each connected ``tcpin`` client, by peer (``host:port``)."""
        return {peer: codec.stats for peer, codec in self._codecs.items()}

    def for_peer(self, peer: str) -> MavCodec:
        if not self.per_peer:
            return self.main
        codec = self._codecs.get(peer)
        if codec is None:
            codec = self._codecs[peer] = self._make()
            if self._signing is not None:
                # One signing session: the stream table is shared, so a packet captured from
                # one client is a replay when another client sends it.
                link_id = next(self._next_link_id)
                self._link_ids[peer] = link_id
                self._signing.attach(codec.mav, link_id)
        return codec

    def forget(self, peer: str) -> None:
        """A ``tcpin`` client went away: drop its parser (a server that clients reconnect to
        for days must not keep one per connection it ever had), keep its counts."""
        codec = self._codecs.pop(peer, None)
        if codec is None:
            return
        link_id = self._link_ids.pop(peer, None)
        if link_id is not None and self._signing is not None:
            self._signing.detach(link_id)
        st = codec.stats
        if st.dropped:
            log.warning(
                "client %s: %d bad packets, %d stray bytes, %d unknown messages in %d bytes",
                peer,
                st.bad_packets,
                st.bad_prefix_bytes,
                st.unknown_messages,
                st.bytes_in,
            )
        self.closed = CodecStats(
            **{
                name: getattr(self.closed, name) + getattr(st, name)
                for name in CodecStats.__dataclass_fields__
            }
        )
