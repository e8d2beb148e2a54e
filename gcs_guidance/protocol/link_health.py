"""Heartbeat-timeout link health state machine (sans-I/O).

The shell passes the *wall* clock as ``now_s``: link health is the one timer that must
not follow an accelerated vehicle clock (a frozen SITL would otherwise never time out).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class LinkState(enum.Enum):
    WAITING = "waiting"  #: no vehicle heartbeat seen yet
    OK = "ok"
    LINK_LOST = "link_lost"


@dataclass(frozen=True)
class LinkStateChanged:
    """A transition; ``silent_s`` is the time since the previous vehicle heartbeat."""

    old: LinkState
    new: LinkState
    now_s: float
    silent_s: float | None
    reason: str


class LinkHealth:
    """``WAITING -> OK`` on the first heartbeat, ``OK -> LINK_LOST`` after ``timeout_s`` of
    silence, ``LINK_LOST -> OK`` on the next heartbeat.

    Call :meth:`on_heartbeat` for each HEARTBEAT from the tracked vehicle and :meth:`poll`
    at (or after) :attr:`next_deadline_s`.
    """

    def __init__(self, timeout_s: float = 3.0) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"heartbeat timeout_s must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self._state = LinkState.WAITING
        self._last_heartbeat_s: float | None = None
        self.heartbeats = 0
        self.losses = 0

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def ok(self) -> bool:
        return self._state is LinkState.OK

    @property
    def last_heartbeat_s(self) -> float | None:
        return self._last_heartbeat_s

    @property
    def next_deadline_s(self) -> float | None:
        """When :meth:`poll` may next change state (``None``: only a heartbeat can)."""
        if self._state is LinkState.OK and self._last_heartbeat_s is not None:
            return self._last_heartbeat_s + self.timeout_s
        return None

    def on_heartbeat(self, now_s: float) -> list[LinkStateChanged]:
        silent = None if self._last_heartbeat_s is None else now_s - self._last_heartbeat_s
        self._last_heartbeat_s = now_s
        self.heartbeats += 1
        if self._state is LinkState.OK:
            return []
        old = self._state
        self._state = LinkState.OK
        reason = "first vehicle heartbeat" if old is LinkState.WAITING else "heartbeat resumed"
        return [LinkStateChanged(old, LinkState.OK, now_s, silent, reason)]

    def poll(self, now_s: float) -> list[LinkStateChanged]:
        deadline = self.next_deadline_s
        if deadline is None or now_s < deadline:
            return []
        assert self._last_heartbeat_s is not None
        silent = now_s - self._last_heartbeat_s
        self._state = LinkState.LINK_LOST
        self.losses += 1
        return [
            LinkStateChanged(
                LinkState.OK,
                LinkState.LINK_LOST,
                now_s,
                silent,
                f"no vehicle heartbeat for {silent:.1f} s (timeout {self.timeout_s:.1f} s)",
            )
        ]
