"""Fixed-wing guidance model of Beard & McLain, *Small Unmanned Aircraft*, ch. 9 (eq. 9.19-9.20).

State in the local NED frame of the home/origin (metres, radians, m/s):

    pn_dot = Va_h cos(psi) + wn          pe_dot = Va_h sin(psi) + we
    psi_dot = g / Va tan(phi)            (coordinated turn, eq. 9.18)
    phi_dot = (phi_c - phi) / tau_phi    (first-order roll response, roll limited)
    h_ddot  = (hdot_c - hdot) / tau_hd,  hdot_c = sat((h_c - h) / tau_h, +-climb_max)
    Va_dot  = (Va_c - Va) / tau_Va

with ``Va_h = sqrt(Va^2 - hdot^2)`` the horizontal part of the airspeed. The step is a fixed
``dt`` so a run does not depend on wall-clock jitter; the only randomness (optional gusts) comes
from a ``random.Random`` seeded by the caller, so runs are reproducible.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

GRAVITY_MPS2 = 9.80665

#: Time constant of the climb-rate (inner altitude) loop, seconds.
_CLIMB_RATE_TC_S = 0.5
#: Correlation time of the Gauss-Markov gust model, seconds.
_GUST_TC_S = 3.0


@dataclass(frozen=True, slots=True)
class ModelLimits:
    """Model constants (taken from the parameter set): seconds, radians, m/s."""

    roll_limit_rad: float = math.radians(30.0)
    roll_tc_s: float = 0.3
    alt_tc_s: float = 4.0
    climb_max_mps: float = 5.0
    airspeed_tc_s: float = 2.0
    gust_std_mps: float = 0.0


@dataclass(frozen=True, slots=True)
class ModelCommand:
    """What the autopilot asks the airframe for: roll (rad, right wing down +), altitude
    above the origin (m, up +) and airspeed (m/s)."""

    roll_rad: float
    altitude_m: float
    airspeed_mps: float


class FlightModel:
    """Mutable model state with a fixed-step ``step(dt, command)``; plain floats for speed."""

    __slots__ = (
        "_gust_e",
        "_gust_n",
        "_rng",
        "airspeed_mps",
        "climb_mps",
        "east_m",
        "heading_rad",
        "limits",
        "north_m",
        "roll_rad",
        "roll_rate_rps",
        "turn_rate_rps",
        "up_m",
        "vel_e_mps",
        "vel_n_mps",
        "wind_e_mps",
        "wind_n_mps",
    )

    def __init__(
        self,
        pos_ned: tuple[float, float, float],
        heading_rad: float,
        airspeed_mps: float,
        wind_ne_mps: tuple[float, float] = (0.0, 0.0),
        limits: ModelLimits | None = None,
        seed: int = 0,
    ) -> None:
        self.north_m, self.east_m = float(pos_ned[0]), float(pos_ned[1])
        self.up_m = -float(pos_ned[2])
        self.heading_rad = wrap_pi(heading_rad)
        self.airspeed_mps = float(airspeed_mps)
        self.roll_rad = 0.0
        self.roll_rate_rps = 0.0
        self.turn_rate_rps = 0.0
        self.climb_mps = 0.0
        self.wind_n_mps, self.wind_e_mps = float(wind_ne_mps[0]), float(wind_ne_mps[1])
        self.limits = limits or ModelLimits()
        self._rng = random.Random(seed)
        self._gust_n = 0.0
        self._gust_e = 0.0
        self.vel_n_mps = self.airspeed_mps * math.cos(self.heading_rad) + self.wind_n_mps
        self.vel_e_mps = self.airspeed_mps * math.sin(self.heading_rad) + self.wind_e_mps

    # -- derived values ----------------------------------------------------------------------

    @property
    def pos_ned(self) -> tuple[float, float, float]:
        """Position (north, east, down) in metres from the origin."""
        return (self.north_m, self.east_m, -self.up_m)

    @property
    def groundspeed_mps(self) -> float:
        """Horizontal ground speed, m/s."""
        return math.hypot(self.vel_n_mps, self.vel_e_mps)

    @property
    def course_rad(self) -> float:
        """Course over ground chi in (-pi, pi] (heading when the ground speed is ~0)."""
        if self.groundspeed_mps < 0.1:
            return self.heading_rad
        return math.atan2(self.vel_e_mps, self.vel_n_mps)

    @property
    def pitch_rad(self) -> float:
        """Pitch taken equal to the flight-path angle (trim angle of attack neglected)."""
        if self.airspeed_mps <= 0.0:
            return 0.0
        return math.asin(max(-1.0, min(1.0, self.climb_mps / self.airspeed_mps)))

    # -- dynamics ----------------------------------------------------------------------------

    def step(self, dt_s: float, command: ModelCommand) -> None:
        """Advance the state by ``dt_s`` seconds under ``command``."""
        lim = self.limits
        roll_c = max(-lim.roll_limit_rad, min(lim.roll_limit_rad, command.roll_rad))
        # Exact discretisation of the first-order lags: stable for any dt / tau.
        a_roll = 1.0 - math.exp(-dt_s / lim.roll_tc_s)
        new_roll = self.roll_rad + (roll_c - self.roll_rad) * a_roll
        self.roll_rate_rps = (new_roll - self.roll_rad) / dt_s
        self.roll_rad = new_roll

        a_va = 1.0 - math.exp(-dt_s / lim.airspeed_tc_s)
        self.airspeed_mps += (max(1.0, command.airspeed_mps) - self.airspeed_mps) * a_va
        va = self.airspeed_mps

        climb_c = (command.altitude_m - self.up_m) / lim.alt_tc_s
        climb_c = max(-lim.climb_max_mps, min(lim.climb_max_mps, climb_c))
        self.climb_mps += (climb_c - self.climb_mps) * (1.0 - math.exp(-dt_s / _CLIMB_RATE_TC_S))
        self.climb_mps = max(-0.9 * va, min(0.9 * va, self.climb_mps))

        # Coordinated turn (eq. 9.18 with Vg ~ Va for the heading rate).
        self.turn_rate_rps = GRAVITY_MPS2 / va * math.tan(self.roll_rad)
        self.heading_rad = wrap_pi(self.heading_rad + self.turn_rate_rps * dt_s)

        if lim.gust_std_mps > 0.0:
            # First-order Gauss-Markov gust with stationary std gust_std_mps.
            phi = math.exp(-dt_s / _GUST_TC_S)
            sigma = lim.gust_std_mps * math.sqrt(1.0 - phi * phi)
            self._gust_n = phi * self._gust_n + sigma * self._rng.gauss(0.0, 1.0)
            self._gust_e = phi * self._gust_e + sigma * self._rng.gauss(0.0, 1.0)
        else:
            self._gust_n = self._gust_e = 0.0

        va_h = math.sqrt(max(0.0, va * va - self.climb_mps * self.climb_mps))
        self.vel_n_mps = va_h * math.cos(self.heading_rad) + self.wind_n_mps + self._gust_n
        self.vel_e_mps = va_h * math.sin(self.heading_rad) + self.wind_e_mps + self._gust_e
        self.north_m += self.vel_n_mps * dt_s
        self.east_m += self.vel_e_mps * dt_s
        self.up_m += self.climb_mps * dt_s


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi
