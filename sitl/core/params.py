"""The small, real parameter set of the SITL vehicle (names follow ArduPlane where it has one).

Every parameter here is used by the model or the autopilot, so setting one over the MAVLink
parameter protocol changes the flight. Values are held as floats (MAVLink sends every
parameter as a float; integer types use ArduPilot's "C cast" encoding).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from sitl.errors import ParameterError

# MAV_PARAM_TYPE values (kept here so the core does not import pymavlink).
PARAM_TYPE_INT8 = 2
PARAM_TYPE_INT16 = 4
PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9

_INT_TYPES = frozenset({PARAM_TYPE_INT8, PARAM_TYPE_INT16, PARAM_TYPE_INT32})


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), default, inclusive range, MAV_PARAM_TYPE, units."""

    name: str
    default: float
    minimum: float
    maximum: float
    param_type: int = PARAM_TYPE_REAL32
    units: str = ""
    description: str = ""
    read_only: bool = False

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r}: must be 1..16 characters")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"parameter {self.name}: default {self.default} outside range")


#: The parameter set, in PARAM_REQUEST_LIST order.
PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("SYSID_THISMAV", 1, 1, 255, PARAM_TYPE_INT16, "", "MAVLink system id", True),
    ParamSpec("SYSID_MYGCS", 255, 1, 255, PARAM_TYPE_INT16, "", "GCS system id (failsafe)"),
    ParamSpec("ROLL_LIMIT_DEG", 30.0, 5.0, 80.0, units="deg", description="roll limit"),
    ParamSpec("AIRSPEED_CRUISE", 15.0, 5.0, 50.0, units="m/s", description="cruise airspeed"),
    ParamSpec("WP_RADIUS", 15.0, 1.0, 500.0, units="m", description="waypoint acceptance"),
    ParamSpec("WP_LOITER_RAD", 40.0, 5.0, 1000.0, units="m", description="loiter radius"),
    ParamSpec(
        "RTL_RADIUS", 0.0, 0.0, 1000.0, units="m", description="RTL loiter (0: WP_LOITER_RAD)"
    ),
    ParamSpec("ALT_HOLD_RTL", -1, -1, 500000, PARAM_TYPE_INT32, "cm", "RTL altitude (-1: current)"),
    ParamSpec(
        "SCHED_LOOP_RATE",
        50,
        50,
        2000,
        PARAM_TYPE_INT16,
        "Hz",
        "main loop rate: streams at most 0.8x (read at boot, as ArduPilot)",
    ),
    ParamSpec("GUIDED_TIMEOUT", 3.0, 0.1, 60.0, units="s", description="attitude target hold"),
    ParamSpec("FS_GCS_ENABL", 1, 0, 1, PARAM_TYPE_INT8, "", "GCS heartbeat failsafe on"),
    ParamSpec("FS_LONG_TIMEOUT", 5.0, 1.0, 300.0, units="s", description="GCS loss timeout"),
    ParamSpec("FS_LONG_ACTN", 1, 0, 1, PARAM_TYPE_INT8, "", "0: continue AUTO, 1: RTL"),
    ParamSpec("NAVF_CHI_INF", 60.0, 5.0, 90.0, units="deg", description="path approach angle"),
    ParamSpec("NAVF_K_PATH", 0.05, 0.001, 1.0, units="1/m", description="path field gain"),
    ParamSpec("NAVF_K_ORBIT", 2.0, 0.1, 20.0, description="orbit field gain"),
    ParamSpec("NAVF_COURSE_T", 2.0, 0.2, 20.0, units="s", description="course loop time const"),
    ParamSpec("SIM_ROLL_TC", 0.3, 0.05, 5.0, units="s", description="roll time constant"),
    ParamSpec("SIM_ALT_TC", 4.0, 0.5, 60.0, units="s", description="altitude time constant"),
    ParamSpec("SIM_CLIMB_MAX", 5.0, 0.5, 30.0, units="m/s", description="climb/sink limit"),
    ParamSpec("SIM_ARSPD_TC", 2.0, 0.1, 60.0, units="s", description="airspeed time constant"),
    ParamSpec("SIM_WIND_SPD", 0.0, 0.0, 40.0, units="m/s", description="wind speed"),
    ParamSpec("SIM_WIND_DIR", 0.0, 0.0, 360.0, units="deg", description="wind from direction"),
    ParamSpec("SIM_WIND_TURB", 0.0, 0.0, 10.0, units="m/s", description="gust std (seeded)"),
)

_BY_NAME: dict[str, ParamSpec] = {spec.name: spec for spec in PARAM_SPECS}


def wind_params_from_ned(wind_ned_mps: tuple[float, float]) -> tuple[float, float]:
    """Wind velocity (north, east, m/s, the way the air moves) -> (SIM_WIND_SPD, SIM_WIND_DIR deg).

    SIM_WIND_DIR is where the wind comes *from* (meteorological convention, as ArduPilot's SITL).
    """
    wn, we = wind_ned_mps
    speed = math.hypot(wn, we)
    if speed == 0.0:
        return 0.0, 0.0
    return speed, math.degrees(math.atan2(-we, -wn)) % 360.0


def wind_ned_from_params(speed_mps: float, from_deg: float) -> tuple[float, float]:
    """(SIM_WIND_SPD, SIM_WIND_DIR deg) -> wind velocity (north, east) in m/s."""
    rad = math.radians(from_deg)
    return -speed_mps * math.cos(rad), -speed_mps * math.sin(rad)


class Parameters:
    """Current parameter values, validated against ``PARAM_SPECS``.

    ``version`` increases on every change so readers can cache derived values.
    """

    def __init__(self, overrides: Mapping[str, float] | None = None) -> None:
        self._values: dict[str, float] = {spec.name: float(spec.default) for spec in PARAM_SPECS}
        self.version = 0
        #: Names given explicitly at construction (they win over scenario values).
        self.overridden: frozenset[str] = frozenset(overrides or ())
        for name, value in (overrides or {}).items():
            self.set(name, value, force=True)

    def __iter__(self) -> Iterator[ParamSpec]:
        return iter(PARAM_SPECS)

    def __len__(self) -> int:
        return len(PARAM_SPECS)

    def __contains__(self, name: object) -> bool:
        return name in _BY_NAME

    def __getitem__(self, name: str) -> float:
        try:
            return self._values[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    @staticmethod
    def spec(name: str) -> ParamSpec:
        """The spec of ``name``; raises ParameterError if unknown."""
        try:
            return _BY_NAME[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    @staticmethod
    def index_of(name: str) -> int:
        """Position of ``name`` in PARAM_REQUEST_LIST order."""
        return PARAM_SPECS.index(Parameters.spec(name))

    def set(self, name: str, value: float, *, force: bool = False) -> float:
        """Set ``name`` to ``value`` (rounded for integer types); returns the stored value.

        Raises ParameterError for an unknown name, a non-finite or out-of-range value, or a
        read-only parameter (``force`` lets the vehicle itself set read-only ones at start).
        """
        spec = self.spec(name)
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"parameter {name}: value must be finite, got {value}")
        if spec.param_type in _INT_TYPES:
            value = float(round(value))
        if not spec.minimum <= value <= spec.maximum:
            raise ParameterError(
                f"parameter {name}: {value:g} outside [{spec.minimum:g}, {spec.maximum:g}]"
            )
        if spec.read_only and not force:
            raise ParameterError(f"parameter {name} is read-only")
        if self._values[name] != value:
            self._values[name] = value
            self.version += 1
        return value
