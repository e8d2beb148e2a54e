"""Lockstep: the barrier that a lockstep ``sim`` puts between the SITL's physics steps.

The SITL awaits ``LockstepBarrier.settle`` after every step; the barrier advances the
service's ``VirtualClock`` and waits until both sides have read everything the other sent
(docs/design.md, "Time and lockstep simulation"). It lives on its own so that ``sim``,
``fleet_sim`` and ``radio`` (whose ``RadioBarrier`` balances the relay's legs too) import it
without importing each other.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Protocol

from gcs_guidance.errors import GuidanceError

if TYPE_CHECKING:
    from gcs_guidance.shell.clock import VirtualClock
    from gcs_guidance.shell.links import Link
    from sitl.shell.endpoint import SitlEndpoint


class SimError(GuidanceError):
    """The simulation itself failed (not the flight): e.g. the lockstep barrier stalled."""


class LinkOwner(Protocol):
    """What the lockstep barrier reads of the ground side: the vehicle link it has open."""

    @property
    def link(self) -> Link | None: ...


class LockstepBarrier:
    """Makes the SITL wait, after each physics step, until the service is done with it.

    ``settle(t)`` advances the service's virtual clock to the SITL's time ``t`` (waking its
    due timers), then yields to the event loop until every byte each side sent has been read
    by the other (loopback UDP delivers in order and, short of a full buffer, never loses a
    datagram) and the counts have stayed put for a few loop turns, so that tasks woken by the
    last packet (a timer, the shutdown) have run too. What the service sends in answer is read
    by the SITL before its next step; no wall-clock timing enters the flight.
    """

    #: Loop turns with no new bytes, after the counts balance, before the step is settled:
    #: covers a wake-up chain (event -> future -> task) that sends only a few hops later.
    QUIET_TURNS = 3
    #: Wall seconds without progress after which a stalled barrier is an error, not a wait.
    STALL_S = 30.0

    def __init__(self, clock: VirtualClock, sitl: SitlEndpoint, service: LinkOwner) -> None:
        self.clock = clock
        self.sitl = sitl
        self.service = service  # the one-vehicle service, or the fleet (``sim --vehicles``)
        self.turns = 0

    def _counts(self) -> tuple[int, int, int, int] | None:
        link = self.service.link
        if link is None:
            return None  # the service is not (or no longer) listening: nothing to wait for
        st = link.stats
        return (self.sitl.bytes_sent, st.bytes_in, st.bytes_out, self.sitl.bytes_received)

    async def settle(self, time_s: float) -> None:
        self.clock.advance_to(time_s)
        quiet = 0
        last: tuple[int, int, int, int] | None = None
        stall_since: float | None = None
        while True:
            await asyncio.sleep(0)
            self.turns += 1
            counts = self._counts()
            if counts is None:
                return
            balanced = counts[0] == counts[1] and counts[2] == counts[3]
            quiet = quiet + 1 if balanced and counts == last else 0
            last = counts
            if quiet >= self.QUIET_TURNS:
                return
            if not balanced:
                now = time.perf_counter()
                if stall_since is None:
                    stall_since = now
                elif now - stall_since > self.STALL_S:
                    sent, read, sent_back, read_back = counts
                    raise SimError(
                        f"lockstep stalled: SITL sent {sent} bytes, service read {read};"
                        f" service sent {sent_back}, SITL read {read_back}"
                    )
            else:
                stall_since = None
