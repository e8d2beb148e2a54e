"""``gcs-sitl bench``: how fast the SITL simulates, and what a real-time run costs.

1. *Fast run*: a ``--minutes`` (default 10) flight of ``--scenario`` at ``speedup=inf`` with
   every telemetry stream at ``--rate-hz`` (default 50 Hz, heartbeat 1 Hz) sent over real UDP
   to a local sink; reports the wall time (target < 10 s for 10 minutes).
2. *Real-time run*: ``--realtime-s`` (default 20) wall seconds at ``speedup=1`` with the
   service's rates (ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, VFR_HUD at 50 Hz, the
   rest at their defaults); reports process CPU time / wall time (target < 5 % of a core).

Both run in this process; the UDP sink (a thread) is included in the CPU time, so the
figures are upper bounds.
Rates are set on the link directly, as a SET_MESSAGE_INTERVAL from the ground station would.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav

from sitl.protocol.telemetry import STREAMS
from sitl.shell.endpoint import SitlConfig, SitlEndpoint

SERVICE_STREAMS = (
    mav.MAVLINK_MSG_ID_ATTITUDE,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mav.MAVLINK_MSG_ID_VFR_HUD,
)


@dataclass(frozen=True)
class BenchResult:
    """Figures of one benchmark run."""

    name: str
    sim_s: float
    wall_s: float
    cpu_s: float
    datagrams: int

    @property
    def cpu_percent(self) -> float:
        return 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else math.nan


class _Sink:
    """Counts datagrams on a local UDP port, in a thread of its own (as a separate GCS would)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port: int = self.sock.getsockname()[1]
        self.count = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.count += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


async def _bench(
    name: str,
    scenario: str,
    sim_s: float,
    speedup: float,
    rates: dict[int, float],
) -> BenchResult:
    sink = _Sink()
    port = sink.port
    config = SitlConfig(
        scenario=scenario, outs=(f"udp:127.0.0.1:{port}",), speedup=speedup, duration_s=sim_s
    )
    sitl = SitlEndpoint(config)
    try:
        await sitl.start()
        # The physics task has not run yet: set the rates before the first step.
        for link in sitl.protocol.links:
            for mid, interval in rates.items():
                sitl.protocol.set_interval(link, mid, interval, 0.0)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        await sitl.wait_done()
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        await asyncio.sleep(0.05)  # let the last datagrams arrive
    finally:
        await sitl.stop()
        sink.close()
    return BenchResult(name, sitl.sim_time_s, wall, cpu, sink.count)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gcs-sitl bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper-sim", help="scenario flown (default paper-sim)")
    p.add_argument(
        "--minutes", type=float, default=10.0, help="simulated flight of the fast run (default 10)"
    )
    p.add_argument(
        "--rate-hz", type=float, default=50.0, help="stream rate of the fast run (default 50)"
    )
    p.add_argument(
        "--realtime-s", type=float, default=20.0, help="wall seconds of the 1x run (default 20)"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="also print the figures as JSON, after the text (default: the text only)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    fast_rates = {
        mid: (1.0 if mid == mav.MAVLINK_MSG_ID_HEARTBEAT else 1.0 / args.rate_hz) for mid in STREAMS
    }
    service_rates = {mid: 0.02 for mid in SERVICE_STREAMS}
    results = []
    fast = asyncio.run(_bench("fast", args.scenario, args.minutes * 60.0, math.inf, fast_rates))
    results.append(fast)
    print(
        f"fast run: {fast.sim_s / 60:.1f} min simulated in {fast.wall_s:.2f} s wall "
        f"({fast.sim_s / fast.wall_s:.0f}x real time), {fast.datagrams} datagrams "
        f"({fast.datagrams / fast.sim_s:.0f} per simulated s)"
    )
    if args.realtime_s > 0:
        rt = asyncio.run(_bench("realtime", args.scenario, args.realtime_s, 1.0, service_rates))
        results.append(rt)
        print(
            f"real-time run: {rt.wall_s:.1f} s wall, CPU {rt.cpu_s:.3f} s = "
            f"{rt.cpu_percent:.1f} % of a core, {rt.datagrams / rt.wall_s:.0f} datagrams/s"
        )
    if args.json:
        print(json.dumps([asdict(r) | {"cpu_percent": r.cpu_percent} for r in results]))
    return 0
