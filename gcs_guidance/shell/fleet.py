"""Guidance for every vehicle on one link (``gcs-guidance run --target-system all``), or
for a set of them (``--target-system 1-4,7``).

A ground station behind MAVProxy or mavlink-router sees several autopilots on one link.
The fleet reads that link once and gives each autopilot that sends a heartbeat its own
``GuidanceService`` (engine, mission, state, tlog, status file and MQTT topics
``gcs/sys<N>/``), handing it only the packets its vehicle sent. Every service sends through
the fleet's one codec, so the link carries one stream of sequence numbers (and one signing
stream) from the ground station's system id, as a single ground station's would. The fleet
sends the wall-clock GCS heartbeat, once a second; each vehicle's service adds its own once
a second of that vehicle's time (so that an accelerated SITL does not see a silent ground
station), and during its exit hand-back.

With a set of system ids the fleet guides only the autopilots in it: several services, each
owning its own set, can then share one router and one broker (every ground station behind a
router sees every vehicle's packets; each command names its ``target_system``, so a vehicle
obeys only its owner). The others' heartbeats are counted in ``not_owned`` and their packets
dropped, as another ground station's are.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, Collection, Coroutine
from contextvars import ContextVar
from dataclasses import replace
from pathlib import Path
from typing import Any

from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.vehicle import is_autopilot_heartbeat
from gcs_guidance.shell.clock import Clock, SystemClock
from gcs_guidance.shell.links import (
    Link,
    LinkEvent,
    LinkEventKind,
    log_link_event,
    open_link,
    parse_connection_spec,
)
from gcs_guidance.shell.mqtt import MqttSettings, run_with_bridge
from gcs_guidance.shell.parsers import PeerParsers
from gcs_guidance.shell.service import (
    GuidanceService,
    ServiceConfig,
    log_signing_counts,
    signing_session,
)
from mavcommon.connection import LinkKind

log = logging.getLogger("gcs_guidance.fleet")

#: The vehicle whose guidance is running (its packets being handled, or one of its tasks):
#: each log line then names it (``VehicleLogFilter``).
current_vehicle: ContextVar[int | None] = ContextVar("current_vehicle", default=None)


class VehicleLogFilter(logging.Filter):
    """Starts each log line that guidance of one vehicle writes with ``sys<N>:``."""

    def filter(self, record: logging.LogRecord) -> bool:
        sysid = current_vehicle.get()
        if sysid is not None and not getattr(record, "vehicle_named", False):
            record.msg = f"sys{sysid}: {record.msg}"
            record.vehicle_named = True
        return True


#: Runs one vehicle's service until the event is set: ``service.run_on`` wrapped by what
#: the command line adds beside it (an MQTT bridge).
ServiceRun = Callable[[asyncio.Event], Awaitable[None]]
VehicleRunner = Callable[[GuidanceService, ServiceRun, asyncio.Event], Coroutine[Any, Any, None]]


async def _run_alone(service: GuidanceService, run: ServiceRun, stop: asyncio.Event) -> None:
    await run(stop)


def bridged(settings: MqttSettings | None) -> VehicleRunner:
    """A runner that puts each vehicle's MQTT bridge beside its service (``run`` and
    ``sim --vehicles``); None: no bus. A client id in the settings becomes
    ``<id>-sys<N>``: a broker disconnects a session whose client id another one takes."""

    async def run_bridged(service: GuidanceService, run: ServiceRun, stop: asyncio.Event) -> None:
        own = settings
        if own is not None and own.client_id is not None:
            own = replace(own, client_id=f"{own.client_id}-sys{service.target_system}")
        await run_with_bridge(run, service, own, stop)

    return run_bridged


#: How a set of system ids is written, for error messages.
SYSID_SET_FORMS = "a comma list of system ids 1-255 and ranges, e.g. 1,3 or 1-4,7"


def parse_sysid_set(
    text: str, *, option: str | None = "--target-system", expected: str = SYSID_SET_FORMS
) -> frozenset[int]:
    """The system ids of ``text``, a comma list of ids and ``LOW-HIGH`` ranges (``1,3``,
    ``1-4,7``; spaces round the parts allowed, duplicates and overlaps folded).

    Raises ConfigError naming ``option`` (None: no name, argparse adds its own), the bad part
    and why: an empty part, a word, an id outside 1-255, a range that ends below its start.
    """
    sysids: set[int] = set()
    prefix = f"{option} " if option else ""

    def bad(part: str, why: str) -> ConfigError:
        where = repr(text) if part in ("", text.strip()) else f"{part!r} of {text!r}"
        return ConfigError(f"{prefix}{where}: {why}; expected {expected}")

    def sysid(part: str, word: str) -> int:
        word = word.strip()
        if not word:
            raise bad(part, "a range needs both ends")
        if not (word.isascii() and word.isdecimal()):
            raise bad(part, f"{word!r} is not a system id")
        value = int(word)
        if not 1 <= value <= 255:
            raise bad(part, f"a MAVLink system id is 1-255, got {value}")
        return value

    for raw in text.split(","):
        part = raw.strip()
        if not part:
            raise bad(part, "empty part (a comma with nothing on one side)")
        low, dash, high = part.partition("-")
        if not dash:
            sysids.add(sysid(part, part))
            continue
        first, last = sysid(part, low), sysid(part, high)
        if last < first:
            raise bad(part, f"the range ends below its start (write {last}-{first})")
        sysids.update(range(first, last + 1))
    return frozenset(sysids)


def format_sysid_set(sysids: Collection[int]) -> str:
    """A set of ids as ``parse_sysid_set`` reads it, each run of consecutive ids as a range:
    ``1-4,7``, ``1-2``, ``1,3``."""
    out: list[str] = []
    ordered = sorted(set(sysids))
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        out.append(f"{ordered[i]}-{ordered[j]}" if j > i else str(ordered[i]))
        i = j + 1
    return ",".join(out)


def vehicle_path(path: Path | None, sysid: int) -> Path | None:
    """Vehicle ``sysid``'s own file beside ``path``: ``status.json`` -> ``status-sys2.json``."""
    if path is None:
        return None
    return path.with_name(f"{path.stem}-sys{sysid}{path.suffix}")


class FleetService:
    """``await fleet.run(stop)`` until ``stop`` is set; every vehicle is then handed back.

    ``config`` is every vehicle's, but for ``target_system`` (each its own); its
    ``tlog_dir`` gets a ``sys<N>`` folder per vehicle and its ``status_file`` a
    ``-sys<N>`` file. ``runner`` wraps each vehicle's run (the CLI adds its MQTT bridge);
    ``on_vehicle`` is told of each new service before it starts. At most ``max_vehicles``
    are guided; heartbeats from more are counted in ``refused``. ``target_systems`` (None:
    every autopilot) is the set of system ids this service owns: heartbeats of autopilots
    outside it are counted in ``not_owned`` (each such system logged once) and their
    packets dropped, left to the ground station that owns them.
    """

    def __init__(
        self,
        config: ServiceConfig,
        *,
        runner: VehicleRunner = _run_alone,
        clock: Clock | None = None,
        on_vehicle: Callable[[GuidanceService], None] | None = None,
        max_vehicles: int = 255,
        target_systems: Collection[int] | None = None,
    ) -> None:
        self.target_systems = None if target_systems is None else frozenset(target_systems)
        if self.target_systems is not None:
            bad = sorted(s for s in self.target_systems if not 1 <= s <= 255)
            if not self.target_systems or bad:
                raise ConfigError(f"--target-system: a set of system ids 1-255, got {bad}")
        for name, given in (("--http", config.http), ("--gcs-out", config.gcs_out)):
            if given is not None:
                raise ConfigError(
                    f"{name} serves one vehicle: it cannot be used with --target-system"
                    f" {self.target_text}"
                )
        self.config = config
        self.clock: Clock = clock if clock is not None else SystemClock()
        self.codec = MavCodec(config.sysid, config.compid)
        self.signing = signing_session(config.signing)
        if self.signing is not None:
            self.signing.attach(self.codec.mav, 0)
        self.parsers = PeerParsers(
            self.codec, lambda: MavCodec(config.sysid, config.compid), signing=self.signing
        )
        self.vehicles: dict[int, GuidanceService] = {}
        self.refused = 0
        #: Heartbeats of autopilots outside ``target_systems`` (another service's vehicles).
        self.not_owned = 0
        #: The system ids of those autopilots, as heard.
        self.not_owned_sysids: set[int] = set()
        # Packets from systems that are not guided vehicles: other GCSs, vehicles not owned
        # (their heartbeats counted in not_owned too) or refused.
        self.unrouted = 0
        self._runner = runner
        self._on_vehicle = on_vehicle
        self._max_vehicles = max_vehicles
        self._link: Link | None = None
        self._stop: asyncio.Event | None = None
        self._tasks: dict[int, asyncio.Task[None]] = {}

    @property
    def target_text(self) -> str:
        """The vehicles this service owns, as ``--target-system`` spells them."""
        return "all" if self.target_systems is None else format_sysid_set(self.target_systems)

    @property
    def link(self) -> Link | None:
        """The shared vehicle link while the fleet runs."""
        return self._link

    # -- receiving ---------------------------------------------------------------------------
    def _on_data(self, data: bytes, peer: str) -> None:
        rx_s = time.perf_counter()
        by_sysid: dict[int, list[Any]] = {}
        for msg in self.parsers.for_peer(peer).feed(data):
            src = msg.get_srcSystem()
            if src not in self.vehicles and not self._adopt(msg):
                self.unrouted += 1
                continue
            by_sysid.setdefault(src, []).append(msg)
        for src, msgs in by_sysid.items():
            token = current_vehicle.set(src)
            try:
                self.vehicles[src].take_messages(msgs, rx_s)
            finally:
                current_vehicle.reset(token)

    def _on_link_event(self, event: LinkEvent) -> None:
        log_link_event(event)
        if event.kind is LinkEventKind.DISCONNECTED and event.peer is not None:
            self.parsers.forget(event.peer)

    def _adopt(self, msg: Any) -> bool:
        """A new autopilot's heartbeat: start guiding it, if the fleet is running."""
        if (
            not is_autopilot_heartbeat(msg)
            or self._link is None
            or self._stop is None
            or self._stop.is_set()  # shutting down: no new vehicle to hand back
        ):
            return False
        sysid = msg.get_srcSystem()
        if self.target_systems is not None and sysid not in self.target_systems:
            self.not_owned += 1
            if sysid not in self.not_owned_sysids:
                self.not_owned_sysids.add(sysid)
                log.info(
                    "sys %d is not in --target-system %s: left to another service",
                    sysid,
                    self.target_text,
                )
            return False
        if len(self.vehicles) >= self._max_vehicles:
            self.refused += 1
            if self.refused == 1:
                log.warning(
                    "vehicle sysid %d not guided: already %d vehicles", sysid, len(self.vehicles)
                )
            return False
        cfg = self.config
        service = GuidanceService(
            replace(
                cfg,
                target_system=sysid,
                signing=None,  # the fleet's codec signs and checks for every vehicle
                tlog_dir=cfg.tlog_dir / f"sys{sysid}" if cfg.tlog_dir is not None else None,
                status_file=vehicle_path(cfg.status_file, sysid),
            ),
            clock=self.clock,
        )
        service.attach(self._link, self.codec, signed=self.signing is not None)
        # Before its first packet is handed over, so that the tlog holds it and the answers.
        try:
            service.open_tlog()
        except ConfigError as err:
            log.error("vehicle sysid %d: %s; guiding it without a tlog", sysid, err)
        self.vehicles[sysid] = service
        log.info("guiding vehicle sysid %d (%d in all)", sysid, len(self.vehicles))
        if self._on_vehicle is not None:
            self._on_vehicle(service)
        link, stop = self._link, self._stop

        async def run(s: asyncio.Event) -> None:
            await service.run_on(link, s)

        # The task copies the context as it is now: its log lines, and those of every task
        # it starts, name the vehicle.
        token = current_vehicle.set(sysid)
        try:
            self._tasks[sysid] = asyncio.get_running_loop().create_task(
                self._guarded(sysid, self._runner(service, run, stop)), name=f"vehicle-sys{sysid}"
            )
        finally:
            current_vehicle.reset(token)
        return True

    async def _guarded(self, sysid: int, run: Coroutine[Any, Any, None]) -> None:
        """One vehicle's failure never ends the others'. Its service is detached: its
        packets still reach it (so it is not adopted again) but it commands nothing, having
        no timers and no hand-back any more."""
        try:
            await run
        except Exception:
            log.exception("guidance of vehicle sysid %d failed; no longer commanding it", sysid)
            self.vehicles[sysid].detach()

    # -- running -----------------------------------------------------------------------------
    async def _heartbeat_loop(self) -> None:
        """The GCS heartbeat, once a second; with signing, the timestamps are raised to the
        wall clock (and saved when due) at the same pace, as the one-vehicle timer does."""
        while True:
            if self.signing is not None:
                self.signing.tick(time.time())
            self._send(cmds.gcs_heartbeat())
            await self.clock.sleep(1.0)

    def _send(self, msg: Any) -> None:
        if self._link is not None:
            self._link.send(self.codec.encode(msg))

    async def run(self, stop: asyncio.Event) -> None:
        spec = parse_connection_spec(self.config.connect)
        named = VehicleLogFilter()
        handlers = list(logging.getLogger().handlers)
        for handler in handlers:
            handler.addFilter(named)
        self.parsers.per_peer = spec.kind is LinkKind.TCPIN
        try:
            async with open_link(spec, on_data=self._on_data, on_event=self._on_link_event) as link:
                self._link, self._stop = link, stop
                if self.target_systems is not None:
                    log.info("guiding the autopilots of --target-system %s only", self.target_text)
                heartbeat = asyncio.create_task(self._heartbeat_loop())
                try:
                    await stop.wait()
                    # Each vehicle's hand-back runs on its own task, on the link still open.
                    await asyncio.gather(*self._tasks.values(), return_exceptions=True)
                finally:
                    heartbeat.cancel()
                    for task in self._tasks.values():
                        task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await asyncio.gather(
                            heartbeat, *self._tasks.values(), return_exceptions=True
                        )
                    self._link = None
        finally:
            if self.signing is not None:
                self.signing.close()
                log_signing_counts(self.signing)
            for handler in handlers:
                handler.removeFilter(named)
