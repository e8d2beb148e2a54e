"""``sim --link PROFILE``: a UDP relay that puts a radio link model between SITL and service.

The SITL streams to the relay's vehicle-side port (it learns the SITL's address from the
first datagram); the relay's ground-side socket sends to the service's ``udpin`` port, and
the service answers to it. Every datagram goes through
:class:`gcs_guidance.protocol.link_model.RadioLink`, which says when (or whether) it comes
out the other end.

Time: in lockstep the model runs on the service's ``VirtualClock`` and packets due by a
step's time are sent when the barrier settles that step (:class:`RadioBarrier`), so a
delay is a delay of simulated time, quantised to the physics step. In real time the
``sim`` driver makes it follow the SITL's simulated time (:meth:`RadioRelay.follow_sim_time`)
and release the due packets after every physics step; without that it runs on the wall
clock times ``speedup`` with ``loop.call_at``.

The lockstep barrier balances the four legs (SITL -> relay, relay -> service, service ->
relay, relay -> SITL) separately: what the model drops is read by the relay and simply
never forwarded, and what it holds is forwarded when due, so the barrier never waits for
either.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol.link_model import (
    PROFILES,
    LinkProfile,
    LinkProfileError,
    RadioLink,
    profile_from_mapping,
)
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.lockstep import LockstepBarrier

if TYPE_CHECKING:  # only ``sim`` wires the SITL and the service together
    from gcs_guidance.shell.service import GuidanceService
    from sitl.shell.endpoint import SitlEndpoint

#: Width (s of simulated time) of the windows over which downlink throughput is reported.
THROUGHPUT_WINDOW_S = 5.0


def load_link_profile(spec: str) -> LinkProfile:
    """A built-in profile name (``ideal``, ``sik``, ``lossy``) or a TOML file's path."""
    if spec in PROFILES:
        return PROFILES[spec]
    path = Path(spec)
    if not path.suffix == ".toml" and not path.exists():
        raise ConfigError(
            f"--link: {spec!r} is neither a profile ({', '.join(PROFILES)}) nor a TOML file"
        )
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    try:
        return profile_from_mapping(doc, str(path))
    except LinkProfileError as err:
        raise ConfigError(str(err)) from None


@dataclass
class LegCounters:
    bytes_in: int = 0  # read from the sender
    bytes_out: int = 0  # forwarded to the receiver


@dataclass
class _Leg:
    counters: LegCounters = field(default_factory=LegCounters)
    #: (due time, order, data) held by the model.
    pending: list[tuple[float, int, bytes]] = field(default_factory=list)
    #: (simulated time, bytes offered) of every datagram, for the throughput figures.
    offered: list[tuple[float, int]] = field(default_factory=list)


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Any], None]) -> None:
        self.on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.on_datagram(data, addr)


class RadioRelay:
    """The relay. ``now()``: simulated time (the virtual clock in lockstep)."""

    def __init__(
        self,
        profile: LinkProfile,
        seed: int,
        service_port: int,
        clock: VirtualClock | None = None,
        speedup: float = 1.0,
    ) -> None:
        self.profile = profile
        self.model = RadioLink(profile, seed)
        self.service_port = service_port
        self.clock = clock
        self.speedup = speedup
        self.down = _Leg()
        self.up = _Leg()
        self._seq = itertools.count()
        self._vehicle_addr: Any = None
        self._vehicle_tr: asyncio.DatagramTransport | None = None
        self._ground_tr: asyncio.DatagramTransport | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._start_wall = 0.0
        self.vehicle_port = 0
        self._sim_time: Callable[[], float] | None = None

    def now(self) -> float:
        if self.clock is not None:
            return self.clock.now()
        if self._sim_time is not None:
            return self._sim_time()
        assert self._loop is not None
        return (self._loop.time() - self._start_wall) * self.speedup

    def follow_sim_time(self, sim_time: Callable[[], float]) -> None:
        """Real time: run the model on the vehicle's simulated time, and let the caller
        call :meth:`release_due` after every physics step (instead of timers on the wall
        clock, which would bunch the packets of a SITL that lags and catches up)."""
        self._sim_time = sim_time

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._start_wall = loop.time()
        vtr, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self._from_vehicle), local_addr=("127.0.0.1", 0)
        )
        gtr, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self._from_ground), remote_addr=("127.0.0.1", self.service_port)
        )
        self._vehicle_tr, self._ground_tr = vtr, gtr
        self.vehicle_port = int(vtr.get_extra_info("sockname")[1])

    def close(self) -> None:
        for tr in (self._vehicle_tr, self._ground_tr):
            if tr is not None:
                tr.close()
        self._vehicle_tr = self._ground_tr = None

    # -- datagrams ---------------------------------------------------------------------------

    def _from_vehicle(self, data: bytes, addr: Any) -> None:
        self._vehicle_addr = addr
        self._enter(self.down, self.model.down.submit, data)

    def _from_ground(self, data: bytes, addr: Any) -> None:
        self._enter(self.up, self.model.up.submit, data)

    def _enter(self, leg: _Leg, submit: Callable[[int, float], float | None], data: bytes) -> None:
        now = self.now()
        leg.counters.bytes_in += len(data)
        leg.offered.append((now, len(data)))
        due = submit(len(data), now)
        if due is None:
            return  # lost: read, counted, never forwarded
        if due <= now and not leg.pending:
            self._forward(leg, data)
            return
        heapq.heappush(leg.pending, (due, next(self._seq), data))
        if self.clock is None and self._sim_time is None:
            assert self._loop is not None
            wall = self._start_wall + due / self.speedup
            self._loop.call_at(wall, self.release_due, due)

    def _forward(self, leg: _Leg, data: bytes) -> None:
        if leg is self.down:
            if self._ground_tr is not None:
                self._ground_tr.sendto(data)
                leg.counters.bytes_out += len(data)
        elif self._vehicle_tr is not None and self._vehicle_addr is not None:
            self._vehicle_tr.sendto(data, self._vehicle_addr)
            leg.counters.bytes_out += len(data)

    def release_due(self, time_s: float) -> None:
        """Forward every held packet due by ``time_s``, in order."""
        for leg in (self.down, self.up):
            while leg.pending and leg.pending[0][0] <= time_s + 1e-9:
                _, _, data = heapq.heappop(leg.pending)
                self._forward(leg, data)

    # -- figures -----------------------------------------------------------------------------

    def throughput(self, leg: _Leg, after_s: float = 0.0) -> dict[str, float | None]:
        """Offered bytes/s of ``leg`` after ``after_s`` (simulated s): the mean, and the
        busiest 1 s and :data:`THROUGHPUT_WINDOW_S` windows (aligned at ``after_s``)."""
        rows = [(t, n) for t, n in leg.offered if t >= after_s]
        out: dict[str, float | None] = {
            "mean_Bps": None,
            "max_1s_Bps": None,
            "max_window_Bps": None,
        }
        if not rows:
            return out
        end = rows[-1][0]
        out["mean_Bps"] = round(sum(n for _, n in rows) / max(end - after_s, 1.0), 1)
        for key, width in (("max_1s_Bps", 1.0), ("max_window_Bps", THROUGHPUT_WINDOW_S)):
            bins: dict[int, int] = {}
            for t, n in rows:
                k = int((t - after_s) // width)
                bins[k] = bins.get(k, 0) + n
            # Only whole windows: the last, partial one would understate nothing but is noisy.
            whole = {k: v for k, v in bins.items() if after_s + (k + 1) * width <= end + 1e-9}
            k_max, v_max = max((whole or bins).items(), key=lambda kv: (kv[1], -kv[0]))
            out[key] = round(v_max / width, 1)
            out[key.replace("_Bps", "_at_s")] = round(after_s + k_max * width, 1)
        return out

    def report(self, after_s: float) -> dict[str, Any]:
        """The ``link`` section of the sim report (simulated time only: deterministic)."""
        bw = self.profile.bandwidth_Bps
        down = self.throughput(self.down, after_s)
        peak = down["max_1s_Bps"]
        return {
            "profile": self.profile.summary(),
            "seed": self.model.seed,
            "downlink": {
                **self.model.down.stats.summary(),
                **down,
                "measured_after_s": after_s,
                "budget_Bps": round(0.6 * bw, 1) if bw is not None else None,
                "peak_fraction_of_bandwidth": (
                    round(peak / bw, 3) if bw is not None and peak is not None else None
                ),
            },
            "uplink": {**self.model.up.stats.summary(), **self.throughput(self.up, after_s)},
        }


class RadioBarrier(LockstepBarrier):
    """The lockstep barrier through the relay: it balances the four legs (see the module
    docstring) and forwards the packets due before settling each step."""

    def __init__(
        self, clock: VirtualClock, sitl: SitlEndpoint, service: GuidanceService, relay: RadioRelay
    ) -> None:
        super().__init__(clock, sitl, service)
        self.relay = relay

    def _counts(self) -> tuple[int, int, int, int] | None:
        link = self.service.link
        if link is None:
            return None
        st = link.stats
        d, u = self.relay.down.counters, self.relay.up.counters
        # Each leg's receiver never reads more than its sender sent, so a sum of two legs
        # balances exactly when both do (and stays put exactly when both do).
        return (
            self.sitl.bytes_sent + d.bytes_out,
            d.bytes_in + st.bytes_in,
            st.bytes_out + u.bytes_out,
            u.bytes_in + self.sitl.bytes_received,
        )

    async def settle(self, time_s: float) -> None:
        self.relay.release_due(time_s)
        await super().settle(time_s)
