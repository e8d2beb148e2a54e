"""Local NED frame <-> geodetic coordinates, with ArduPilot's flat-earth approximation.

ArduPilot (``Location::get_distance_NE`` / ``offset``) converts with a constant scale of
``LOCATION_SCALING_FACTOR`` metres per 1e-7 degree of latitude and the same scaled by
cos(latitude) for longitude. We take the cosine at the *origin's* latitude, so the two
directions are exact inverses of each other (round trips to well below a mm) and every user of
an ``Origin`` agrees exactly. ArduPilot takes it at the mid latitude of the two points; the
east coordinates then differ by a relative tan(lat) * dlat / 2, about 7 cm for a point 1 km
north and 1 km east of an origin at 40 deg latitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Metres per 1e-7 degree of latitude (ArduPilot ``LOCATION_SCALING_FACTOR``).
LOCATION_SCALING_FACTOR = 0.011131884502145034
#: Metres per degree of latitude.
_M_PER_DEG_LAT = LOCATION_SCALING_FACTOR * 1e7


@dataclass(frozen=True, slots=True)
class Origin:
    """Geodetic origin of a local NED frame: degrees, and ``alt_m`` metres AMSL of ground level.

    NED down = 0 is this altitude; a point at ``down_m`` is at ``alt_m - down_m`` AMSL.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"Origin.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if not -90.0 < self.lat_deg < 90.0:
            raise ValueError(f"Origin.lat_deg must be in (-90, 90), got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"Origin.lon_deg must be in [-180, 180], got {self.lon_deg}")

    @property
    def _m_per_deg_lon(self) -> float:
        return _M_PER_DEG_LAT * math.cos(math.radians(self.lat_deg))

    def ned_to_geodetic(
        self, north_m: float, east_m: float, down_m: float
    ) -> tuple[float, float, float]:
        """NED metres from the origin -> (lat_deg, lon_deg, alt_amsl_m)."""
        lat_deg = self.lat_deg + north_m / _M_PER_DEG_LAT
        lon_deg = self.lon_deg + east_m / self._m_per_deg_lon
        # Keep longitude in [-180, 180) if a scenario straddles the antimeridian.
        lon_deg = (lon_deg + 180.0) % 360.0 - 180.0
        return lat_deg, lon_deg, self.alt_m - down_m

    def geodetic_to_ned(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float
    ) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_amsl_m) -> NED metres (north, east, down) from the origin."""
        dlon_deg = (lon_deg - self.lon_deg + 180.0) % 360.0 - 180.0
        north_m = (lat_deg - self.lat_deg) * _M_PER_DEG_LAT
        east_m = dlon_deg * self._m_per_deg_lon
        return north_m, east_m, self.alt_m - alt_amsl_m
