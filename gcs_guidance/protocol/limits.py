"""How often the service may ask the vehicle for something, whatever the vehicle sends.

Pure (``now_s`` is handed in: the service's clock, which a vehicle cannot forge the way it
can forge ``time_boot_ms``):

- ``ModeRequestLimiter``: at most ``max_requests`` mode requests (``MAV_CMD_DO_SET_MODE``)
  in any ``window_s`` (default 4 in 10 s: GUIDED, AUTO, GUIDED, AUTO), and the same mode at
  most once per ``repeat_s``. A request over the limit is refused, not queued: the engine
  asks again on a later frame while it still wants the mode.
- ``HoldOff``: a re-request (streams and mission after a reboot, a mission re-download) at
  most once per ``period_s``; one that falls due inside the hold-off is deferred to its end,
  never dropped, so a second genuine reboot is still served.
- ``accept_mission``: whether a downloaded mission replaces the one the engine guards.
"""

from __future__ import annotations

import math
from collections import deque


class ModeRequestLimiter:
    """Sliding-window limit on mode requests (see the module docstring)."""

    def __init__(self, max_requests: int = 10, window_s: float = 10.0, repeat_s: float = 1.0):
        if max_requests < 1 or not (window_s > 0.0 and repeat_s >= 0.0):
            raise ValueError("max_requests >= 1, window_s > 0 and repeat_s >= 0 are required")
        self.max_requests = max_requests
        self.window_s = window_s
        self.repeat_s = repeat_s
        self._sent: deque[tuple[float, str]] = deque()
        self.refused = 0

    def _expire(self, now_s: float) -> None:
        while self._sent and now_s - self._sent[0][0] >= self.window_s:
            self._sent.popleft()

    def room(self, now_s: float, count: int = 1) -> bool:
        """True when ``count`` more requests fit in the window now (nothing recorded)."""
        self._expire(now_s)
        return len(self._sent) + count <= self.max_requests

    def allow(self, mode: str, now_s: float) -> bool:
        """Record and allow a request for ``mode`` now, or refuse it (counted in ``refused``)."""
        self._expire(now_s)
        last = next((t for t, m in reversed(self._sent) if m == mode), -math.inf)
        if now_s - last < self.repeat_s or len(self._sent) >= self.max_requests:
            self.refused += 1
            return False
        self._sent.append((now_s, mode))
        return True

    def reset_repeat(self) -> None:
        """Forget which modes were asked for recently (a reboot), not the window's count."""
        self._sent = deque((t, "") for t, _ in self._sent)


class HoldOff:
    """At most one action per ``period_s``; one asked for sooner is deferred, not lost."""

    def __init__(self, period_s: float = 10.0) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self._last_s = -math.inf
        self.pending = False
        self.deferred = 0

    def request(self, now_s: float) -> bool:
        """True: act now. False: deferred until ``due_s`` (``poll`` then says True)."""
        if now_s - self._last_s >= self.period_s:
            self._last_s = now_s
            self.pending = False
            return True
        if not self.pending:
            self.deferred += 1
        self.pending = True
        return False

    @property
    def due_s(self) -> float:
        return self._last_s + self.period_s if self.pending else math.inf

    def poll(self, now_s: float) -> bool:
        """True once a deferred request falls due (and records it as acted on)."""
        if self.pending and now_s >= self.due_s:
            self._last_s = now_s
            self.pending = False
            return True
        return False


def accept_mission(new_waypoints: int, known_waypoints: int, engine_state: str) -> bool:
    """Whether a downloaded mission with ``new_waypoints`` NAV_WAYPOINTs replaces the known
    one. An empty mission (MISSION_COUNT 0, say) never replaces a non-empty one while the
    engine flies the vehicle: handing back to AUTO with nothing to guard would fly AUTO's own
    line into the obstacles being avoided. In ``monitor`` it is taken (the vehicle flies
    whatever it has, and nothing is commanded)."""
    return new_waypoints > 0 or known_waypoints == 0 or engine_state == "monitor"
