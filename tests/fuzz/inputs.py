"""Structured fuzz inputs decoded from a plain byte string.

Every fuzz target takes ``data: bytes`` only, so the same target runs under atheris
(``scripts/fuzz.py``, coverage-guided), hypothesis (``st.binary()``, shrinking) and a seeded
random generator alike. ``Reader`` turns those bytes into decisions (ints, floats, choices);
when the bytes run out every decision takes its first, most ordinary value, so short inputs
are ordinary messages and long ones hostile.

``mavlink_message`` builds a well-framed (correct CRC) MAVLink 2 message of the dialect from
the bytes, which random bytes alone almost never are: fields start from a nominal value a
vehicle or ground station would send and are perturbed, replaced by extremes (NaN, inf,
subnormals, type limits) or by random values.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import Any, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mav

_T = TypeVar("_T")

_SPECIAL_FLOATS = (
    0.0,
    -0.0,
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    5e-324,
    3.4e38,
    -3.4e38,
    1e-45,
    1.0,
    -1.0,
    math.pi,
    1e6,
    -1e6,
)

_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}


class Reader:
    """Decisions drawn from ``data``; exhausted input yields the first option of each."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._pos = 0

    @property
    def remaining(self) -> int:
        return len(self._data) - self._pos

    def take(self, n: int) -> bytes:
        chunk = self._data[self._pos : self._pos + n]
        self._pos += len(chunk)
        return chunk

    def byte(self) -> int:
        chunk = self.take(1)
        return chunk[0] if chunk else 0

    def uint(self, n_bytes: int) -> int:
        return int.from_bytes(self.take(n_bytes).ljust(n_bytes, b"\0"), "little")

    def int_in(self, lo: int, hi: int) -> int:
        """An integer in [lo, hi]."""
        span = hi - lo
        if span <= 0:
            return lo
        n_bytes = max(1, (span.bit_length() + 7) // 8)
        return lo + self.uint(n_bytes) % (span + 1)

    def chance(self, percent: int) -> bool:
        """True with about ``percent`` % probability (False once the data ran out)."""
        return self.remaining > 0 and self.byte() * 100 < percent * 256

    def choice(self, options: Sequence[_T]) -> _T:
        return options[self.int_in(0, len(options) - 1)]

    def raw_double(self) -> float:
        return float(struct.unpack("<d", self.take(8).ljust(8, b"\0"))[0])

    def raw_float32(self) -> float:
        return float(struct.unpack("<f", self.take(4).ljust(4, b"\0"))[0])

    def number(self, nominal: float, scale: float = 1.0) -> float:
        """Mostly ``nominal``, else perturbed, extreme or arbitrary."""
        kind = self.byte() % 8
        if kind <= 3:
            return nominal
        if kind == 4:
            return nominal + (self.int_in(-1000, 1000) / 100.0) * scale
        if kind == 5:
            return self.choice(_SPECIAL_FLOATS)
        if kind == 6:
            return nominal * self.choice((2.0, 10.0, 1e3, -1.0, 0.5, 1e-3))
        return self.raw_double()

    def text(self, max_len: int = 40) -> str:
        raw = self.take(self.int_in(0, max_len))
        return raw.decode("utf-8", errors="replace")


# -- MAVLink -------------------------------------------------------------------------------

#: Message names a ground station or a vehicle sends in practice, chosen most of the time.
VEHICLE_MESSAGES = (
    "HEARTBEAT",
    "GLOBAL_POSITION_INT",
    "ATTITUDE",
    "VFR_HUD",
    "MISSION_CURRENT",
    "LOCAL_POSITION_NED",
    "SYS_STATUS",
    "HOME_POSITION",
    "STATUSTEXT",
    "COMMAND_ACK",
    "PARAM_VALUE",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ACK",
    "MISSION_REQUEST_INT",
    "MESSAGE_INTERVAL",
    "TIMESYNC",
    "AUTOPILOT_VERSION",
    "RADIO_STATUS",
)
GCS_MESSAGES = (
    "HEARTBEAT",
    "COMMAND_LONG",
    "COMMAND_INT",
    "SET_MODE",
    "SET_ATTITUDE_TARGET",
    "SET_POSITION_TARGET_GLOBAL_INT",
    "REQUEST_DATA_STREAM",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_ACK",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "TIMESYNC",
)
#: Commands either side acts on (COMMAND_LONG/INT ``command``, COMMAND_ACK ``command``).
COMMANDS = (
    mav.MAV_CMD_DO_SET_MODE,
    mav.MAV_CMD_COMPONENT_ARM_DISARM,
    mav.MAV_CMD_DO_REPOSITION,
    mav.MAV_CMD_SET_MESSAGE_INTERVAL,
    mav.MAV_CMD_REQUEST_MESSAGE,
    mav.MAV_CMD_DO_SET_MISSION_CURRENT,
    mav.MAV_CMD_DO_CHANGE_SPEED,
    mav.MAV_CMD_DO_CHANGE_ALTITUDE,
    mav.MAV_CMD_NAV_WAYPOINT,
    mav.MAV_CMD_NAV_TAKEOFF,
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    mav.MAV_CMD_NAV_LOITER_UNLIM,
    mav.MAV_CMD_MISSION_START,
    mav.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mav.MAV_CMD_GET_HOME_POSITION,
    mav.MAV_CMD_DO_SET_HOME,
)
_BY_NAME = {cls.msgname: cls for cls in mav.mavlink_map.values()}
_ALL = tuple(sorted(_BY_NAME))

#: Nominal fields (a vehicle at the flight-test origin in AUTO, or a plain GCS request).
_LAT_E7, _LON_E7 = 401_447_000, -1_116_660_000
NOMINAL: dict[str, dict[str, Any]] = {
    "HEARTBEAT": {
        "type": mav.MAV_TYPE_FIXED_WING,
        "autopilot": mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
        "base_mode": mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
        "custom_mode": 10,
        "system_status": mav.MAV_STATE_ACTIVE,
        "mavlink_version": 3,
    },
    "GLOBAL_POSITION_INT": {
        "lat": _LAT_E7,
        "lon": _LON_E7,
        "alt": 1_412_000,
        "relative_alt": 25_000,
        "vx": 0,
        "vy": 1300,
        "hdg": 9000,
    },
    "ATTITUDE": {"yaw": math.pi / 2},
    "VFR_HUD": {"airspeed": 13.0, "groundspeed": 13.0, "heading": 90, "throttle": 50, "alt": 25.0},
    "LOCAL_POSITION_NED": {"x": -100.0, "y": -300.0, "z": -25.0, "vy": 13.0},
    "HOME_POSITION": {"latitude": _LAT_E7, "longitude": _LON_E7, "altitude": 1_387_000},
    "MISSION_COUNT": {"count": 3, "target_system": 255, "target_component": 190},
    "MISSION_ITEM_INT": {
        "x": _LAT_E7,
        "y": _LON_E7,
        "z": 25.0,
        "command": mav.MAV_CMD_NAV_WAYPOINT,
        "frame": mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        "target_system": 255,
        "target_component": 190,
    },
    "COMMAND_LONG": {"target_system": 1, "target_component": 1},
    "COMMAND_INT": {"target_system": 1, "target_component": 1},
    "SET_MODE": {"target_system": 1, "custom_mode": 15, "base_mode": 1},
    "SET_ATTITUDE_TARGET": {"target_system": 1, "target_component": 1, "q": [1.0, 0, 0, 0]},
    "SYS_STATUS": {"voltage_battery": 12_600, "battery_remaining": 80},
}


def _nominal(ftype: str, length: int, nominal: Any) -> Any:
    if nominal is not None:
        return nominal
    if ftype == "char":
        return b""
    zero = 0.0 if ftype in ("float", "double") else 0
    return [zero] * length if length else zero


def _field_value(r: Reader, ftype: str, length: int, nominal: Any, name: str) -> Any:
    if ftype == "char":
        if isinstance(nominal, bytes | str) and not r.chance(50):
            return nominal
        return r.take(r.int_in(0, max(length, 1)))
    if length:
        items = nominal if isinstance(nominal, list) else [0] * length
        return [_field_value(r, ftype, 0, items[i], name) for i in range(length)]
    if ftype in ("float", "double"):
        value = r.number(float(nominal or 0.0))
        if ftype == "float" and math.isfinite(value) and abs(value) > 3.4e38:
            value = math.copysign(math.inf, value)  # what a float32 on the wire can hold
        return value
    lo, hi = _INT_RANGES[ftype]
    if name == "command" and r.chance(70):
        return r.choice(COMMANDS)
    kind = r.byte() % 8
    base = int(nominal or 0)
    if kind <= 3:
        value = base
    elif kind == 4:
        value = base + r.int_in(-1000, 1000)
    elif kind == 5:
        value = r.choice((lo, hi, 0, 1, hi // 2))
    else:
        value = r.int_in(lo, hi)
    return min(max(value, lo), hi)


def mavlink_message(
    r: Reader, likely: Sequence[str], nominal_of: dict[str, dict[str, Any]] | None = None
) -> Any:
    """A dialect message: usually one of ``likely`` from nominal fields (``nominal_of``
    overrides ``NOMINAL``), sometimes any. Half the messages are nominal but for one field."""
    name = r.choice(likely) if not r.chance(10) else r.choice(_ALL)
    cls = _BY_NAME[name]
    nominal = {**NOMINAL.get(name, {}), **(nominal_of or {}).get(name, {})}
    if r.chance(50):
        fuzzed = r.choice(cls.fieldnames)
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        values = [
            _field_value(r, types[f], lengths.get(f, 0), nominal.get(f), f)
            if f == fuzzed
            else _nominal(types[f], lengths.get(f, 0), nominal.get(f))
            for f in cls.fieldnames
        ]
        return cls(*values)
    # pymavlink: ``fieldtypes`` follow ``fieldnames``, ``array_lengths`` the wire order.
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [
        _field_value(r, types[f], lengths.get(f, 0), nominal.get(f), f) for f in cls.fieldnames
    ]
    return cls(*values)


def pack(msg: Any, sender: Any) -> bytes | None:
    """Wire bytes of ``msg`` from ``sender`` (a pymavlink ``MAVLink``), or None when the
    generated values do not pack (a generator limit, not a finding)."""
    try:
        return bytes(msg.pack(sender))
    except (struct.error, OverflowError, TypeError, ValueError):
        return None


def corrupt(r: Reader, data: bytes) -> bytes:
    """``data`` with a few bytes flipped, cut short or garbage around it (or unchanged)."""
    kind = r.byte() % 10
    if kind <= 5 or not data:
        return data
    buf = bytearray(data)
    if kind == 6:
        for _ in range(r.int_in(1, 3)):
            buf[r.int_in(0, len(buf) - 1)] ^= 1 << r.int_in(0, 7)
        return bytes(buf)
    if kind == 7:
        return bytes(buf[: r.int_in(0, len(buf))])
    if kind == 8:
        return r.take(r.int_in(0, 16)) + bytes(buf)
    return bytes(buf) + bytes([0xFD]) + r.take(r.int_in(0, 16))


# -- JSON and TOML -------------------------------------------------------------------------

_JSON_KEYS = (
    "op", "id", "kind", "center_ne", "size_m", "radius_m", "height_m", "yaw_deg",
    "obstacles", "avoidance", "name", "extra",
)  # fmt: skip
_JSON_STRINGS = ("add", "move", "remove", "set", "box", "cylinder", "on", "off", "A", "", "X")


def json_value(r: Reader, depth: int = 0) -> Any:
    """A JSON-able value (NaN and inf included: ``json.dumps`` writes them as NaN/Infinity)."""
    kind = r.byte() % 10 if depth < 6 else r.byte() % 4
    if kind == 0:
        return r.number(10.0, 100.0)
    if kind == 1:
        return r.choice(_JSON_STRINGS)
    if kind == 2:
        return r.int_in(-(2**70), 2**70) if r.chance(20) else r.int_in(-1000, 1000)
    if kind == 3:
        return r.choice((True, False, None, r.text(20)))
    if kind <= 6:
        return [json_value(r, depth + 1) for _ in range(r.int_in(0, 4))]
    return {
        (r.choice(_JSON_KEYS) if not r.chance(10) else r.text(8)): json_value(r, depth + 1)
        for _ in range(r.int_in(0, 5))
    }


def obstacle_doc(r: Reader, op: str | None) -> dict[str, Any]:
    """An obstacle or injection object that is nearly valid (then fuzzed)."""
    box = r.chance(60)
    doc: dict[str, Any] = {"id": r.choice(("A", "B", "X", "obs-0", "")) or r.text(6)}
    if op is not None:
        doc["op"] = op
    doc["kind"] = "box" if box else "cylinder"
    doc["center_ne"] = [r.number(100.0, 100.0), r.number(20.0, 100.0)]
    if box:
        doc["size_m"] = [r.number(20.0, 10.0), r.number(20.0, 10.0)]
        doc["yaw_deg"] = r.number(0.0, 90.0)
    else:
        doc["radius_m"] = r.number(5.0, 5.0)
    doc["height_m"] = r.number(100.0, 50.0)
    for _ in range(r.int_in(0, 2) if r.chance(30) else 0):
        key = r.choice(_JSON_KEYS)
        if r.chance(50):
            doc.pop(key, None)
        else:
            doc[key] = json_value(r, 3)
    return doc


def injection_payload(r: Reader) -> bytes:
    """An injection message: nearly valid JSON mostly, arbitrary JSON or bytes otherwise."""
    kind = r.byte() % 10
    if kind == 0:
        return r.take(r.int_in(0, 200))
    if kind == 1:
        return json.dumps(json_value(r)).encode()
    if kind == 2:  # deep nesting
        n = r.int_in(1, 200_000)
        return b"[" * n + b"]" * (n if r.chance(50) else 0)
    op = r.choice(("add", "move", "remove", "set", None))
    if op == "set":
        doc: dict[str, Any] = {
            "op": "set",
            "obstacles": [obstacle_doc(r, None) for _ in range(r.int_in(0, 6))],
        }
        if r.chance(5):
            doc["obstacles"] = doc["obstacles"] * r.int_in(30, 60)
    elif op == "move":
        doc = {"op": "move", "id": r.choice(("A", "B", "X", "")), "center_ne": [
            r.number(120.0, 100.0), r.number(20.0, 100.0)]}  # fmt: skip
        if r.chance(50):
            doc["yaw_deg"] = r.number(15.0, 90.0)
    elif op == "remove":
        doc = {"op": "remove", "id": r.choice(("A", "B", "X", ""))}
    else:
        doc = obstacle_doc(r, op)
    text = json.dumps(doc)
    return corrupt(r, text.encode()) if r.chance(10) else text.encode()


def control_payload(r: Reader) -> bytes:
    kind = r.byte() % 8
    if kind == 0:
        return r.take(r.int_in(0, 100))
    if kind == 1:
        n = r.int_in(1, 200_000)
        return b'{"avoidance":' * n + b"}" * (n if r.chance(50) else 0)
    if kind <= 3:
        return json.dumps(json_value(r)).encode()
    doc: dict[str, Any] = {"avoidance": r.choice(("on", "off", "ON", "", None, 1, True))}
    if r.chance(20):
        doc[r.choice(_JSON_KEYS)] = json_value(r, 3)
    return json.dumps(doc).encode()


def toml_scalar(r: Reader, depth: int = 0) -> str:
    """A TOML value as text (numbers, specials, strings, arrays, tables, broken text)."""
    kind = r.byte() % (12 if depth < 4 else 6)
    if kind <= 2:
        v = r.number(10.0, 100.0)
        if math.isnan(v):
            return r.choice(("nan", "-nan", "+nan"))
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if kind == 3:
        return str(r.int_in(-(2**70), 2**70))
    if kind == 4:
        return json.dumps(r.text(20))
    if kind == 5:
        return r.choice(("true", "false", "1979-05-27T07:32:00Z", "0x1F", "1_000", "[]", "{}"))
    if kind <= 8:
        n = r.int_in(0, 4)
        return "[" + ", ".join(toml_scalar(r, depth + 1) for _ in range(n)) + "]"
    if kind == 9:
        return "{ a = " + toml_scalar(r, depth + 1) + " }"
    return r.take(r.int_in(0, 12)).decode("latin-1")


def mutate_toml(r: Reader, text: str) -> str:
    """A valid TOML file with values replaced, keys added or dropped, lines cut."""
    lines = text.splitlines()
    for _ in range(r.int_in(1, 6)):
        if not lines:
            break
        i = r.int_in(0, len(lines) - 1)
        op = r.byte() % 8
        line = lines[i]
        if op <= 3 and "=" in line:
            key = line.split("=", 1)[0]
            lines[i] = f"{key}= {toml_scalar(r)}"
        elif op == 4:
            del lines[i]
        elif op == 5:
            key = r.choice(("extra", "name", "kind", "id", "seed", "w"))
            lines.insert(i, f"{key} = {toml_scalar(r)}")
        elif op == 6:
            tables = ("[[obstacles]]", "[camera]", "[[waypoints]]", "[wind]", "[planner]")
            lines.insert(i, lines[i] if not r.chance(50) else r.choice(tables))
        else:
            lines[i] = line[: r.int_in(0, len(line))]
    return "\n".join(lines) + "\n"
