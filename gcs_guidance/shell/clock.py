"""The clocks the service runs on: the system clock, or a virtual clock for lockstep.

Every timer of the service (heartbeat, link timeout, command retries, mission download,
status file, shutdown hand-back) reads ``Clock.now()`` and sleeps with ``Clock.sleep()``; it
never reads ``time.monotonic()`` itself. ``gcs-guidance run`` uses ``SystemClock``. The lockstep
``sim`` uses ``VirtualClock``, which the simulation driver advances to the SITL's simulated
time after each physics step, waking every sleeper that falls due, in deadline order. Nothing
then depends on how fast the machine is, so the same seed gives the same flight.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from typing import Protocol


class Clock(Protocol):
    """Monotonic seconds for timers, Unix seconds for logs, and a sleep on the same clock."""

    def now(self) -> float:
        """Monotonic time (s); only differences mean anything."""
        ...

    def wall(self) -> float:
        """Unix time (s) for log timestamps."""
        ...

    async def sleep(self, seconds: float) -> None:
        """Return once ``now()`` has advanced by at least ``seconds``."""
        ...


class SystemClock:
    """The machine's clocks: ``time.monotonic``, ``time.time`` and ``asyncio.sleep``."""

    def now(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(seconds, 0.0))


class VirtualClock:
    """A clock that moves only when ``advance_to`` is called (lockstep simulation).

    ``wall()`` is ``epoch_s + now()``: tlog timestamps then follow simulated time, so a log
    replays at the speed the vehicle flew, whatever the wall clock did meanwhile.
    """

    def __init__(self, start_s: float = 0.0, epoch_s: float = 1_700_000_000.0) -> None:
        self._now_s = float(start_s)
        self._epoch_s = float(epoch_s)
        # (deadline, sequence, future): the sequence keeps equal deadlines in call order.
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()

    def now(self) -> float:
        return self._now_s

    def wall(self) -> float:
        return self._epoch_s + self._now_s

    async def sleep(self, seconds: float) -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (self._now_s + max(seconds, 0.0), next(self._seq), fut))
        await fut

    @property
    def next_deadline_s(self) -> float | None:
        """When the earliest sleeper wakes (None: nobody sleeps)."""
        while self._sleepers and self._sleepers[0][2].done():
            heapq.heappop(self._sleepers)  # cancelled sleepers
        return self._sleepers[0][0] if self._sleepers else None

    def advance_to(self, time_s: float) -> int:
        """Move to ``time_s`` (never backwards) and wake every sleeper due by then, earliest
        first. Returns how many were woken; they run when the caller next yields."""
        self._now_s = max(self._now_s, float(time_s))
        woken = 0
        while self._sleepers and self._sleepers[0][0] <= self._now_s:
            _, _, fut = heapq.heappop(self._sleepers)
            if not fut.done():
                fut.set_result(None)
                woken += 1
        return woken
