"""A hostile vehicle: the SITL stub flying the closed loop over real UDP, with a layer that
rewrites what it sends (pymavlink messages, packed by the stub's own codec) and counts what
the service sends back, per 10 s of the vehicle's (simulated, injected) time.

Behaviours (any combination), as issue 13 section 0 found them:

- ``bad_lat``: every 10th GLOBAL_POSITION_INT claims lat = 100 degrees;
- ``alt_jumps``: GLOBAL_POSITION_INT 10 km higher for 1.5 s of every 3 s;
- ``backwards_time``: every 20th time-stamped message carries time_boot_ms 0xFFFFFFFF
  (4294967.3 s), so that the next true one looks like time going back;
- ``mode99``: one HEARTBEAT with custom_mode 99 two seconds into the first avoidance;
- ``empty_redownload``: two seconds into the first avoidance the vehicle "reboots"
  (its clock restarts, consistently, from 1 s) and answers every later mission download
  with MISSION_COUNT 0.

Run ``python -m tests.integration.hostile [behaviour ...] [--command waypoint]`` for the
figures: mode requests, COMMAND_LONG and GCS heartbeats in the worst 10 s of vehicle time.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.sim import SimOptions, SimResult, run_sim
from sitl.shell.endpoint import SitlEndpoint

BEHAVIOURS = ("bad_lat", "alt_jumps", "backwards_time", "mode99", "empty_redownload")
_TIMED = ("GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED")
WINDOW_S = 10.0


def max_in_window(times_s: Iterable[float], window_s: float = WINDOW_S) -> int:
    """The most events in any window of ``window_s`` (sliding, closed on the left)."""
    ts = sorted(times_s)
    return max((bisect.bisect_left(ts, t + window_s) - i for i, t in enumerate(ts)), default=0)


@dataclass
class HostileLayer:
    """Installed on a running ``SitlEndpoint`` by ``install`` (``SimOptions.on_started``)."""

    behaviours: frozenset[str]
    sitl: SitlEndpoint | None = None
    service: GuidanceService | None = None
    # what the layer did
    sent_bad: int = 0  # messages rewritten (one message may carry several lies)
    counter: dict[str, int] = field(default_factory=dict)
    # what the vehicle received from the ground station: (vehicle time, kind)
    received: list[tuple[float, str]] = field(default_factory=list)
    _avoid_since_s: float | None = None
    _mode99_sent: bool = False
    _reboot_offset_ms: int | None = None
    _downloads: int = 0
    _lied: bool = False

    def install(self, sitl: SitlEndpoint, service: GuidanceService) -> None:
        unknown = self.behaviours - set(BEHAVIOURS)
        if unknown:
            raise ValueError(f"unknown behaviours {sorted(unknown)}")
        self.sitl, self.service = sitl, service
        send, handle = sitl._send, sitl.protocol.handle

        def hostile_send(link: Any, msg: Any) -> None:
            send(link, self._rewrite(msg))

        def counting_handle(link_id: int, msg: Any, now: float) -> Any:
            self._count(msg, now)
            if msg.get_type() == "MISSION_REQUEST_LIST":
                self._downloads += 1
            return handle(link_id, msg, now)

        # hostile_send takes the first vehicle's two-argument call only (no sysid).
        sitl._send = hostile_send  # type: ignore[method-assign,assignment]
        sitl.protocol.handle = counting_handle  # type: ignore[method-assign,assignment]

    # -- counting --------------------------------------------------------------------------
    def _count(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() == 1:
            return
        if kind == "COMMAND_LONG":
            self.received.append((now, "COMMAND_LONG"))
            if msg.command == mav.MAV_CMD_DO_SET_MODE:
                self.received.append((now, "mode"))
        elif kind == "SET_MODE":
            self.received.append((now, "mode"))
        elif kind == "HEARTBEAT":
            self.received.append((now, "HEARTBEAT"))
        elif kind in ("COMMAND_INT", "MISSION_REQUEST_LIST"):
            self.received.append((now, kind))

    def worst(self, kind: str, window_s: float = WINDOW_S) -> int:
        """The most ``kind`` messages the vehicle received in any ``window_s`` of its time."""
        return max_in_window((t for t, k in self.received if k == kind), window_s)

    def figures(self) -> dict[str, int]:
        return {
            "mode_requests_per_10s": self.worst("mode"),
            "command_long_per_10s": self.worst("COMMAND_LONG"),
            "gcs_heartbeats_per_10s": self.worst("HEARTBEAT"),
            "mission_downloads": self._downloads,
            "hostile_messages_sent": self.sent_bad,
        }

    # -- rewriting -------------------------------------------------------------------------
    def _bad(self, what: str) -> None:
        self._lied = True
        self.counter[what] = self.counter.get(what, 0) + 1

    def _rewrite(self, msg: Any) -> Any:
        self._lied = False
        out = self._lie(msg)
        if self._lied and self.service is not None and self.service.link is not None:
            self.sent_bad += 1
        return out

    def _lie(self, msg: Any) -> Any:
        assert self.sitl is not None and self.service is not None
        kind = msg.get_type()
        t = self.sitl.autopilot.time_s
        b = self.behaviours
        n = self.counter.setdefault("seen:" + kind, 0) + 1
        self.counter["seen:" + kind] = n
        if self._avoid_since_s is None and self.service.engine.state == "avoiding":
            self._avoid_since_s = t
        avoiding_for = -math.inf if self._avoid_since_s is None else t - self._avoid_since_s
        if (
            "empty_redownload" in b
            and self._reboot_offset_ms is None
            and avoiding_for >= 2.0
            and t >= 8.0  # far enough back to be a reboot, not reordering
        ):
            self._reboot_offset_ms = int(t * 1000) - 1000
        if kind in _TIMED:
            if self._reboot_offset_ms is not None:
                msg.time_boot_ms = max(int(msg.time_boot_ms) - self._reboot_offset_ms, 0)
            if "backwards_time" in b and n % 20 == 0:
                msg.time_boot_ms = 0xFFFFFFFF
                self._bad("backwards_time")
        if kind == "GLOBAL_POSITION_INT":
            if "bad_lat" in b and n % 10 == 0:
                msg.lat = 1_000_000_000
                self._bad("bad_lat")
            if "alt_jumps" in b and t > 5.0 and (t % 3.0) < 1.5:
                msg.alt += 10_000_000
                msg.relative_alt += 10_000_000
                self._bad("alt_jumps")
        elif kind == "HEARTBEAT":
            if "mode99" in b and not self._mode99_sent and avoiding_for >= 2.0:
                self._mode99_sent = True
                msg.custom_mode = 99
                self._bad("mode99")
        elif kind == "MISSION_COUNT" and self._reboot_offset_ms is not None:
            msg.count = 0
            self._bad("empty_redownload")
        return msg


async def fly_hostile(
    behaviours: Iterable[str], command: str = "roll", scenario: str = "flight-test", **kw: Any
) -> tuple[SimResult, HostileLayer]:
    """One lockstep closed-loop flight against the hostile vehicle."""
    layer = HostileLayer(frozenset(behaviours))
    options = SimOptions(
        scenario=scenario,
        engine=EngineConfig(command=command),  # type: ignore[arg-type]
        on_started=layer.install,
        **kw,
    )
    return await run_sim(options), layer


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "behaviours", nargs="*", metavar="BEHAVIOUR", help=f"any of {', '.join(BEHAVIOURS)}"
    )
    parser.add_argument("--command", default="roll", choices=("roll", "waypoint"))
    parser.add_argument("--scenario", default="flight-test")
    args = parser.parse_args()
    unknown = sorted(set(args.behaviours) - set(BEHAVIOURS))
    if unknown:
        parser.error(f"unknown behaviour(s) {', '.join(unknown)}; known: {', '.join(BEHAVIOURS)}")
    chosen = list(args.behaviours) or list(BEHAVIOURS)
    rows = []
    # "none" is the genuine flight, for comparison; "all" every chosen behaviour at once.
    for name, behaviours in [("none", []), *[(b, [b]) for b in chosen], ("all", chosen)]:
        res, layer = asyncio.run(fly_hostile(behaviours, args.command, args.scenario))
        svc = res.service
        rows.append(
            {
                "behaviour": name,
                **layer.figures(),
                # getattr: the harness also measures a checkout from before these counters
                "dropped_samples": getattr(svc.vehicle_view.stats, "implausible", None),
                "reboots": getattr(svc.vehicle_view.stats, "reboots", None),
                "reached_goal": res.report["reached_goal"],
                "collisions": res.report["collisions"],
                "final_mode": svc.vehicle_view.state.mode_name if svc.vehicle_view.state else None,
            }
        )
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    _main()
