"""ArduPlane's custom modes (``custom_mode`` of HEARTBEAT, ``MAV_CMD_DO_SET_MODE``), derived
from the pymavlink dialect's ``PLANE_MODE`` enum (ArduPlane/mode.h ``Mode::Number``).

Names are ArduPilot's own, as its ground stations show them (``FBWA``, not the enum's
``FLY_BY_WIRE_A``).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

# The enum's spelling -> ArduPilot's mode name (Mode::name(), what MAVProxy prints).
_ARDUPILOT_NAMES = {
    "FLY_BY_WIRE_A": "FBWA",
    "FLY_BY_WIRE_B": "FBWB",
    "INITIALIZING": "INITIALISING",
}


def _plane_modes() -> dict[int, str]:
    prefix = "PLANE_MODE_"
    table: dict[int, str] = {}
    for number, entry in sorted(mavlink2.enums["PLANE_MODE"].items()):
        name = str(entry.name).removeprefix(prefix)
        if name == "ENUM_END":
            continue
        table[int(number)] = _ARDUPILOT_NAMES.get(name, name)
    return table


#: ArduPlane custom_mode number -> mode name.
ARDUPLANE_MODES: dict[int, str] = _plane_modes()
#: Mode name -> ArduPlane custom_mode number.
ARDUPLANE_MODE_NUMBERS: dict[str, int] = {name: num for num, name in ARDUPLANE_MODES.items()}
