"""A seeded, deterministic model of a telemetry radio link (sans-I/O).

Bytes and ``now`` go in, a delivery time (or a drop) comes out; nothing here reads a clock
or touches a socket. ``gcs_guidance.shell.radio`` puts one :class:`RadioLink` (two
directions) between the SITL and the service, on the lockstep virtual clock or on
simulated time in real time.

Each direction (:class:`LinkDirection`) models, per datagram (one MAVLink packet):

1. **Bursty loss** (Gilbert-Elliott, with ``k = 0`` and ``h = 1``: every packet in the bad
   state is lost, none in the good one): the chain moves once per packet, the bad state
   lasts ``loss_burst_packets`` packets on average and the long-run loss rate is ``loss``.
   With ``loss_burst_packets = 1`` the losses are (nearly) independent.
2. **Queue overflow**: bytes accepted but not yet delivered may not exceed ``queue_bytes``
   (a SiK radio's serial buffer); a packet that would overflow it is dropped (tail drop).
3. **Latency**: one-way latency drawn from a log-normal distribution fitted to a median and
   a 95th percentile (SiK's bench figures: 80 ms and 140 ms at 57600 baud).
4. **Bandwidth**: a token bucket (``bandwidth_Bps``, depth ``burst_bytes``) on the delivery
   side; deliveries stay in order (a radio is a serial pipe), so a packet is delivered at
   ``max(now + latency, previous delivery, when the bucket holds its bytes)``. Whatever
   arrives, the bytes delivered in any window of ``w`` seconds never exceed
   ``burst_bytes + bandwidth_Bps * w``.

The same seed and the same sequence of ``(size, now)`` calls give the same outcome. Each
direction draws from its own stream of the seed (``numpy.random.SeedSequence``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

#: z-score of the 95th percentile of a standard normal distribution.
_Z95 = 1.6448536269514722


class LinkProfileError(ValueError):
    """A link profile is invalid; the message names the field and the reason."""


@dataclass(frozen=True)
class LinkProfile:
    """One direction's parameters, used for both directions (a symmetric radio pair).

    ``bandwidth_Bps``: bytes per second each way (None: unlimited); ``burst_bytes``: token
    bucket depth; ``queue_bytes``: bytes in flight before tail drop (None: unbounded);
    ``latency_median_s``/``latency_p95_s``: one-way latency (equal: a fixed latency);
    ``loss``: long-run fraction of packets lost (0..0.9); ``loss_burst_packets``: mean
    length of a loss burst in packets (>= 1).
    """

    name: str = "ideal"
    bandwidth_Bps: float | None = None
    burst_bytes: int = 512
    queue_bytes: int | None = None
    latency_median_s: float = 0.0
    latency_p95_s: float = 0.0
    loss: float = 0.0
    loss_burst_packets: float = 1.0

    def __post_init__(self) -> None:
        def bad(name: str, reason: str) -> LinkProfileError:
            return LinkProfileError(f"{name}: {reason}")

        b = self.bandwidth_Bps
        if b is not None and not (math.isfinite(b) and b >= 100.0):
            raise bad("bandwidth_Bps", f"must be >= 100 bytes/s (or absent), got {b!r}")
        if not 280 <= self.burst_bytes <= 1_000_000:
            raise bad(
                "burst_bytes",
                f"must be 280..1000000 (a MAVLink packet fits), got {self.burst_bytes!r}",
            )
        q = self.queue_bytes
        if q is not None and not 280 <= q <= 100_000_000:
            raise bad("queue_bytes", f"must be 280..100000000 (or absent), got {q!r}")
        med, p95 = self.latency_median_s, self.latency_p95_s
        if not (math.isfinite(med) and 0.0 <= med <= 10.0):
            raise bad("latency_median_s", f"must be 0..10 s, got {med!r}")
        if not (math.isfinite(p95) and med <= p95 <= 20.0):
            raise bad("latency_p95_s", f"must be latency_median_s..20 s, got {p95!r}")
        if p95 > med and med <= 0.0:
            raise bad("latency_median_s", "must be > 0 when latency_p95_s exceeds it")
        if not (math.isfinite(self.loss) and 0.0 <= self.loss <= 0.9):
            raise bad("loss", f"must be 0..0.9, got {self.loss!r}")
        lb = self.loss_burst_packets
        if not (math.isfinite(lb) and 1.0 <= lb <= 1000.0):
            raise bad("loss_burst_packets", f"must be 1..1000, got {lb!r}")

    @property
    def ideal(self) -> bool:
        """No loss, no latency, no bandwidth limit: a plain wire."""
        return (
            self.bandwidth_Bps is None
            and self.latency_p95_s == 0.0
            and self.loss == 0.0
            and self.queue_bytes is None
        )

    def summary(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: SiK radio at 57600 baud (air rate 64 kbit/s): about 5.7 KB/s each way; SiK's own bench
#: figures for one-way latency (80 ms median, 140 ms p95); 2-5 % loss in bursts (3.5 %,
#: bursts of 4 packets); a 4 KB buffer (SiK's 2 KB serial buffer plus what is on the air).
SIK = LinkProfile(
    name="sik",
    bandwidth_Bps=5700.0,
    burst_bytes=512,
    queue_bytes=4096,
    latency_median_s=0.080,
    latency_p95_s=0.140,
    loss=0.035,
    loss_burst_packets=4.0,
)

#: A bad link: 20 % of packets lost (short bursts), otherwise like ``sik``.
LOSSY = LinkProfile(
    name="lossy",
    bandwidth_Bps=5700.0,
    burst_bytes=512,
    queue_bytes=4096,
    latency_median_s=0.080,
    latency_p95_s=0.140,
    loss=0.20,
    loss_burst_packets=2.0,
)

IDEAL = LinkProfile(name="ideal")

PROFILES: Mapping[str, LinkProfile] = {p.name: p for p in (IDEAL, SIK, LOSSY)}


def profile_from_mapping(doc: Mapping[str, Any], source: str) -> LinkProfile:
    """A profile from a TOML document's ``[link]`` table (or its top level); errors name
    ``source``, the field and the reason."""
    table: Any = doc.get("link", doc)
    if not isinstance(table, Mapping):
        raise LinkProfileError(f"{source}: link: expected a table")
    known = {f.name: f for f in fields(LinkProfile)}
    kwargs: dict[str, Any] = {}
    for key, raw in table.items():
        if key not in known:
            raise LinkProfileError(f"{source}: link.{key}: unknown key (known: {', '.join(known)})")
        if key == "name":
            if not isinstance(raw, str) or not raw:
                raise LinkProfileError(f"{source}: link.name: expected a non-empty string")
            kwargs[key] = raw
            continue
        if isinstance(raw, bool) or not isinstance(raw, int | float):
            raise LinkProfileError(f"{source}: link.{key}: expected a number, got {raw!r}")
        if key in ("burst_bytes", "queue_bytes") and not isinstance(raw, int):
            raise LinkProfileError(f"{source}: link.{key}: expected an integer, got {raw!r}")
        kwargs[key] = raw
    kwargs.setdefault("name", source)
    try:
        return LinkProfile(**kwargs)
    except LinkProfileError as err:
        raise LinkProfileError(f"{source}: link.{err}") from None


@dataclass
class DirectionStats:
    packets_in: int = 0
    bytes_in: int = 0
    packets_delivered: int = 0
    bytes_delivered: int = 0
    lost: int = 0  #: dropped by the loss model
    overflowed: int = 0  #: dropped because the queue was full

    def summary(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class LinkDirection:
    """One direction of the link: ``submit(size_bytes, now_s)`` -> delivery time or None."""

    profile: LinkProfile
    rng: np.random.Generator
    stats: DirectionStats = field(default_factory=DirectionStats)
    _bad: bool = False
    _last_delivery_s: float = -math.inf
    _tokens: float = 0.0
    _tokens_at_s: float = -math.inf
    #: (delivery time, size) of accepted packets not yet delivered, in delivery order.
    _in_flight: deque[tuple[float, int]] = field(default_factory=deque)
    _in_flight_bytes: int = 0

    def __post_init__(self) -> None:
        p = self.profile
        self._tokens = float(p.burst_bytes)
        # Gilbert-Elliott transition probabilities (per packet) for the wanted loss rate
        # and burst length: P(bad -> good) = 1/L, stationary P(bad) = loss.
        self._p_bg = 1.0 / p.loss_burst_packets
        self._p_gb = p.loss * self._p_bg / (1.0 - p.loss) if p.loss > 0.0 else 0.0
        # Log-normal latency: median exp(mu), p95 exp(mu + 1.645 sigma).
        self._mu: float | None = None
        self._sigma = 0.0
        if p.latency_p95_s > p.latency_median_s:
            self._mu = math.log(p.latency_median_s)
            self._sigma = math.log(p.latency_p95_s / p.latency_median_s) / _Z95

    def latency_s(self) -> float:
        """One draw of the one-way latency (s)."""
        if self._mu is None:
            return self.profile.latency_median_s
        return math.exp(self._mu + self._sigma * float(self.rng.standard_normal()))

    def _lost(self) -> bool:
        if self.profile.loss == 0.0:
            return False
        u = float(self.rng.random())
        self._bad = (u >= self._p_bg) if self._bad else (u < self._p_gb)
        return self._bad

    def submit(self, size_bytes: int, now_s: float) -> float | None:
        """A packet of ``size_bytes`` enters at ``now_s``: its delivery time (>= now_s), or
        None when it is lost or the queue is full."""
        st = self.stats
        st.packets_in += 1
        st.bytes_in += size_bytes
        p = self.profile
        if p.ideal:
            st.packets_delivered += 1
            st.bytes_delivered += size_bytes
            return now_s
        if self._lost():
            st.lost += 1
            return None
        q = self._in_flight
        while q and q[0][0] <= now_s:
            self._in_flight_bytes -= q.popleft()[1]
        if p.queue_bytes is not None and self._in_flight_bytes + size_bytes > p.queue_bytes:
            st.overflowed += 1
            return None
        t = max(now_s + self.latency_s(), self._last_delivery_s)
        rate = p.bandwidth_Bps
        if rate is not None:
            tokens = min(float(p.burst_bytes), self._tokens + (t - self._tokens_at_s) * rate)
            if tokens < size_bytes:
                t += (size_bytes - tokens) / rate
                tokens = float(size_bytes)
            self._tokens, self._tokens_at_s = tokens - size_bytes, t
        self._last_delivery_s = t
        q.append((t, size_bytes))
        self._in_flight_bytes += size_bytes
        st.packets_delivered += 1
        st.bytes_delivered += size_bytes
        return t


class RadioLink:
    """Both directions of a link: ``down`` (vehicle -> ground) and ``up`` (ground ->
    vehicle), each with its own random stream derived from ``seed``."""

    def __init__(self, profile: LinkProfile, seed: int = 0) -> None:
        self.profile = profile
        self.seed = seed
        down_ss, up_ss = np.random.SeedSequence([seed, 0x5111]).spawn(2)
        self.down = LinkDirection(profile, np.random.default_rng(down_ss))
        self.up = LinkDirection(profile, np.random.default_rng(up_ss))
