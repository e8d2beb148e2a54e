"""Telemetry plausibility: is a sample something a fixed-wing MAV and its autopilot can send?

Pure (no clock, no I/O): every check takes the sample's vehicle time (``time_boot_ms``) and
``now_s``, the shell's monotonic clock, handed in. What is checked, and why:

- **ranges** (``check_position``, ``check_attitude``, ``check_vfr_hud``): finite numbers,
  latitude within +-90 deg, longitude within +-180 deg, altitude AMSL within
  [-1,000 m, 20,000 m], speeds up to 150 m/s (a fast MAV plus a strong wind), climb
  rates up to 60 m/s, roll within +-pi, pitch within +-pi/2, yaw within +-2 pi, body
  rates up to 20 rad/s. Outside them a sample is dropped, always.
- **jumps** (``check_position``): against the last accepted position, a sample may have
  moved no more than ``max_ground_speed_mps`` (horizontally) and ``max_climb_rate_mps``
  (vertically) times the vehicle time between them, plus ``position_slack_m`` for GPS and
  EKF steps. A 10 km altitude jump in 25 ms fails by three orders of magnitude; the
  fastest genuine turn or climb of the SITL stub or ArduPlane is well inside.
- **time** (``TimeFilter``): vehicle time may step forward by at most ``max_time_step_s``
  plus ``max_speedup`` times the wall time since the last accepted sample (an accelerated
  SITL runs faster than the wall clock; after a link outage the step is that long), nor
  run ahead of ``max_speedup`` times the wall clock since the timeline began by more than
  ``max_time_step_s`` (so a vehicle cannot fast-forward its clock to draw guidance faster
  than ``max_speedup`` times real time), and back by at most ``reorder_s`` (streams
  interleave). A larger step back is a reboot only
  once ``confirm_samples`` samples in a row agree on the new timeline; one bad packet
  (a ``time_boot_ms`` of 0xFFFFFFFF, or of 0) is dropped and changes nothing.

A sample that fails a jump or time check starts (or extends) a candidate track: the
rejected samples that agree with each other. When ``confirm_samples`` of them in a row
span ``confirm_s`` of their own time, with no accepted sample in between, the candidate
is believed (a GPS glitch that stayed, a first sample that was the bad one, a reboot):
the filter re-anchors on it (a clock that ran ahead must also have kept to its new
timeline for ``confirm_s`` of wall time). A vehicle that alternates between a true and a false track
never gets there, because every accepted sample resets the candidate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

#: Metres per degree of latitude (WGS-84 mean; plenty for a plausibility bound).
_M_PER_DEG = 111_320.0

Verdict = Literal["ok", "range", "jump", "time", "stale", "reanchored", "rebooted"]


@dataclass(frozen=True, slots=True)
class PlausibilityLimits:
    """What a fixed-wing MAV and its autopilot can do (SI units; see the module docstring)."""

    max_ground_speed_mps: float = 150.0
    max_climb_rate_mps: float = 60.0
    position_slack_m: float = 30.0
    alt_amsl_range_m: tuple[float, float] = (-1_000.0, 20_000.0)
    max_airspeed_mps: float = 150.0
    max_body_rate_radps: float = 20.0
    max_time_step_s: float = 5.0
    max_speedup: float = 20.0
    reorder_s: float = 5.0
    confirm_samples: int = 10
    confirm_s: float = 3.0
    reboot_confirm_samples: int = 3

    def __post_init__(self) -> None:
        for name in (
            "max_ground_speed_mps",
            "max_climb_rate_mps",
            "max_airspeed_mps",
            "max_body_rate_radps",
            "max_time_step_s",
            "max_speedup",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PlausibilityLimits.{name} must be finite and > 0, got {value}")
        if self.confirm_samples < 2 or self.reboot_confirm_samples < 2:
            raise ValueError("confirm_samples and reboot_confirm_samples must be >= 2")


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass(frozen=True, slots=True)
class _Fix:
    """One position sample: vehicle time (s), wall time (s), lat/lon (deg), alt AMSL (m)."""

    t_s: float
    wall_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float


class TimeFilter:
    """Vehicle time as a sequence of plausible steps; reboots need consistent evidence."""

    def __init__(self, limits: PlausibilityLimits) -> None:
        self.limits = limits
        self.newest_s: float | None = None
        self._newest_wall_s = 0.0
        self._base: tuple[float, float] = (0.0, 0.0)  # (vehicle s, wall s) the timeline began
        # The rejected samples that agree with each other: first, last (vehicle s, wall s)
        # and how many (bounded memory, whatever the vehicle sends).
        self._cand: tuple[tuple[float, float], tuple[float, float], int] | None = None

    def _step_ok(self, t0: float, wall0: float, t1: float, wall1: float) -> bool:
        lim = self.limits
        forward = lim.max_time_step_s + lim.max_speedup * max(wall1 - wall0, 0.0)
        return -lim.reorder_s <= t1 - t0 <= forward

    def _within_pace(self, t_s: float, now_s: float) -> bool:
        t0, wall0 = self._base
        lim = self.limits
        return t_s - t0 <= lim.max_time_step_s + lim.max_speedup * max(now_s - wall0, 0.0)

    def check(self, t_s: float, now_s: float) -> Verdict:
        """``ok`` (accepted; ``newest_s`` advanced if later), ``time`` (dropped),
        ``rebooted`` (time went back and enough samples agree: accepted on the new
        timeline) or ``reanchored`` (a forward jump that enough samples agree with)."""
        if not math.isfinite(t_s) or t_s < 0.0:
            return "time"
        if self.newest_s is None:
            self._base = (t_s, now_s)
        if self.newest_s is None or (
            self._step_ok(self.newest_s, self._newest_wall_s, t_s, now_s)
            and self._within_pace(t_s, now_s)
        ):
            if self.newest_s is None or t_s > self.newest_s:
                self.newest_s, self._newest_wall_s = t_s, now_s
            self._cand = None
            return "ok"
        cand = self._cand
        if cand is None or not self._step_ok(*cand[1], t_s, now_s):
            cand = ((t_s, now_s), (t_s, now_s), 1)
        else:
            cand = (cand[0], (t_s, now_s), cand[2] + 1)
        self._cand = cand
        if cand[2] < self.limits.reboot_confirm_samples:
            return "time"
        went_back = t_s < self.newest_s
        # Time that went back is a reboot after a few samples; time that ran ahead of the
        # pace must also have kept to its new timeline for ``confirm_s`` of wall time, so a
        # fast-forwarded clock is believed at most once per ``confirm_s``.
        if not went_back and cand[1][1] - cand[0][1] < self.limits.confirm_s:
            return "time"
        self.newest_s, self._newest_wall_s = t_s, now_s
        self._base = (t_s, now_s)  # a new timeline: its pace is measured from here
        self._cand = None
        return "rebooted" if went_back else "reanchored"


class PositionFilter:
    """GLOBAL_POSITION_INT samples checked for range and for jumps the airframe cannot fly."""

    def __init__(self, limits: PlausibilityLimits) -> None:
        self.limits = limits
        self._anchor: _Fix | None = None
        # first and last agreeing rejected fixes, and how many (bounded memory)
        self._cand: tuple[_Fix, _Fix, int] | None = None

    def reset(self) -> None:
        """The vehicle rebooted: its times start again, but it is still where it was. The
        anchor's position stays and its time is forgotten: the next fix must be reachable
        from it in the wall time since, at up to ``max_speedup`` (forgetting the anchor
        outright believed whatever came first, and a lie there, 10 km up, say, then cost
        every true fix after it until the candidate track confirmed)."""
        if self._anchor is not None:
            self._anchor = replace(self._anchor, t_s=math.nan)
        self._cand = None

    def in_range(
        self, lat_deg: float, lon_deg: float, alt_m: float, vel_mps: tuple[float, float, float]
    ) -> bool:
        lim = self.limits
        lo, hi = lim.alt_amsl_range_m
        return (
            _finite(lat_deg, lon_deg, alt_m, *vel_mps)
            and (lat_deg, lon_deg) != (0.0, 0.0)  # ArduPilot's "no GPS fix yet"
            and -90.0 <= lat_deg <= 90.0
            and -180.0 <= lon_deg <= 180.0
            and lo <= alt_m <= hi
            and math.hypot(vel_mps[0], vel_mps[1]) <= lim.max_ground_speed_mps
            and abs(vel_mps[2]) <= lim.max_climb_rate_mps
        )

    def _reachable(self, a: _Fix, b: _Fix) -> bool:
        lim = self.limits
        dt = abs(b.t_s - a.t_s)
        if math.isnan(a.t_s):  # an anchor from before a reboot: its own clock is gone
            dt = lim.max_time_step_s + lim.max_speedup * abs(b.wall_s - a.wall_s)
        dn = (b.lat_deg - a.lat_deg) * _M_PER_DEG
        dlon = (b.lon_deg - a.lon_deg + 180.0) % 360.0 - 180.0
        de = dlon * _M_PER_DEG * math.cos(math.radians(0.5 * (a.lat_deg + b.lat_deg)))
        horizontal_ok = math.hypot(dn, de) <= lim.max_ground_speed_mps * dt + lim.position_slack_m
        vertical_ok = abs(b.alt_m - a.alt_m) <= lim.max_climb_rate_mps * dt + lim.position_slack_m
        return horizontal_ok and vertical_ok

    def check(
        self,
        t_s: float,
        now_s: float,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        vel_mps: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Verdict:
        """``ok``, ``range``, ``jump`` (dropped) or ``reanchored`` (accepted: enough
        rejected samples agreed with each other). ``t_s`` must already be plausible."""
        if not self.in_range(lat_deg, lon_deg, alt_m, vel_mps):
            return "range"
        fix = _Fix(t_s, now_s, lat_deg, lon_deg, alt_m)
        anchor = self._anchor
        if anchor is None or self._reachable(anchor, fix):
            self._anchor = fix
            self._cand = None
            return "ok"
        cand = self._cand
        if cand is None or not (fix.t_s >= cand[1].t_s and self._reachable(cand[1], fix)):
            cand = (fix, fix, 1)
        else:
            cand = (cand[0], fix, cand[2] + 1)
        self._cand = cand
        lim = self.limits
        if cand[2] >= lim.confirm_samples and fix.t_s - cand[0].t_s >= lim.confirm_s:
            self._anchor = fix
            self._cand = None
            return "reanchored"
        return "jump"


def attitude_in_range(
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    rates_radps: tuple[float, float, float],
    limits: PlausibilityLimits,
) -> bool:
    """ATTITUDE: finite, roll within +-pi, pitch within +-pi/2, yaw within +-2 pi, body
    rates within ``max_body_rate_radps`` (a little float slack at the bounds)."""
    eps = 1e-3
    return (
        _finite(roll_rad, pitch_rad, yaw_rad, *rates_radps)
        and abs(roll_rad) <= math.pi + eps
        and abs(pitch_rad) <= math.pi / 2 + eps
        and abs(yaw_rad) <= 2 * math.pi + eps
        and all(abs(r) <= limits.max_body_rate_radps for r in rates_radps)
    )


def vfr_hud_in_range(
    airspeed_mps: float, groundspeed_mps: float, climb_mps: float, limits: PlausibilityLimits
) -> bool:
    """VFR_HUD: finite, speeds within [0, max], climb within +-``max_climb_rate_mps``."""
    return (
        _finite(airspeed_mps, groundspeed_mps, climb_mps)
        and 0.0 <= airspeed_mps <= limits.max_airspeed_mps
        and 0.0 <= groundspeed_mps <= limits.max_ground_speed_mps
        and abs(climb_mps) <= limits.max_climb_rate_mps
    )


def local_position_in_range(
    pos_m: tuple[float, float, float],
    vel_mps: tuple[float, float, float],
    limits: PlausibilityLimits,
) -> bool:
    """LOCAL_POSITION_NED: finite, within 1,000 km of the EKF origin, plausible speeds."""
    return (
        _finite(*pos_m, *vel_mps)
        and all(abs(p) <= 1e6 for p in pos_m)
        and math.hypot(vel_mps[0], vel_mps[1]) <= limits.max_ground_speed_mps
        and abs(vel_mps[2]) <= limits.max_climb_rate_mps
    )
