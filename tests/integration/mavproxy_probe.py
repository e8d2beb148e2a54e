"""A MAVProxy module for tests (``module load mavproxy_probe``): a stand-in for MAVProxy's
map, which needs wxPython and a display, that records what MAVProxy's own ``adsb`` and
``proximity`` modules hold and draw, and writes it as JSON to ``$GCS_MAVPROXY_PROBE``
(rewritten at most four times a second, atomically).

MAVProxy's modules draw through every loaded module whose name matches ``map*``; this one
is named ``map_probe`` and offers ``.map`` with the slipmap calls they make. The slipmap
classes (``mp_slipmap``, which imports wx) are replaced by plain records only when the real
module cannot be imported. Load it before ``proximity``, which imports ``mp_slipmap``.
"""

from __future__ import annotations

import json
import os
import sys
import time
import types
from typing import Any

from MAVProxy.modules.lib import mp_module

SLIPMAP = "MAVProxy.modules.mavproxy_map.mp_slipmap"


class _Slip:
    """A slipmap object as drawn: its key, kind, position and radius (m) if any."""

    def __init__(self, key: Any, *args: Any, **kw: Any) -> None:
        self.key = key
        self.args = args
        self.kw = kw

    def record(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": type(self).__name__}
        if type(self).__name__ == "SlipCircle":  # (key, layer, latlon, radius, colour, ...)
            out["latlon"] = list(self.args[1])
            out["radius_m"] = float(self.args[2])
            out["rotation_deg"] = self.kw.get("rotation")
        elif type(self).__name__ == "SlipIcon":  # (key, latlon, img, ...)
            out["latlon"] = list(self.args[0])
        return out


def _record(obj: Any) -> dict[str, Any]:
    return obj.record() if isinstance(obj, _Slip) else {"kind": type(obj).__name__}


def _install_slipmap_stand_in() -> None:
    try:
        __import__(SLIPMAP)
        return
    except ImportError:  # wx (or cv2) missing: headless
        pass
    mod = types.ModuleType(SLIPMAP)
    for name in ("SlipCircle", "SlipIcon", "SlipTrail", "SlipPolygon", "SlipLabel"):
        setattr(mod, name, type(name, (_Slip,), {}))
    mod.SlipClearLayer = type("SlipClearLayer", (_Slip,), {})  # type: ignore[attr-defined]
    sys.modules[SLIPMAP] = mod


class _Map:
    def __init__(self) -> None:
        self.objects: dict[str, _Slip] = {}
        self.added = 0
        #: Every circle ever drawn, by key: the smallest radius (m) it was drawn with.
        self.min_radius_m: dict[str, float] = {}

    def icon(self, name: str) -> str:
        return name

    def add_object(self, obj: Any) -> None:
        if type(obj).__name__ == "SlipClearLayer":
            layer = str(obj.key)
            self.objects = {k: v for k, v in self.objects.items() if not k.startswith(layer)}
            return
        self.objects[str(obj.key)] = obj
        self.added += 1
        if type(obj).__name__ == "SlipCircle":  # the stand-in, or the real one (wx present)
            r = obj.record()["radius_m"] if isinstance(obj, _Slip) else obj.radius
            r = float(r)
            self.min_radius_m[str(obj.key)] = min(r, self.min_radius_m.get(str(obj.key), r))

    def remove_object(self, key: Any) -> None:
        self.objects.pop(str(key), None)

    def set_position(self, key: Any, latlon: Any, **kw: Any) -> None:
        pass


class MapProbe(mp_module.MPModule):  # type: ignore[misc]
    def __init__(self, mpstate: Any) -> None:
        super().__init__(mpstate, "map_probe", "test stand-in for the map", public=True)
        self.map = _Map()
        self.path = os.environ["GCS_MAVPROXY_PROBE"]
        self.statustext: list[str] = []
        self.next_write = 0.0
        self.write()

    def mavlink_packet(self, m: Any) -> None:
        if m.get_type() == "STATUSTEXT":
            self.statustext.append(str(m.text))

    def idle_task(self) -> None:
        if time.monotonic() >= self.next_write:
            self.next_write = time.monotonic() + 0.25
            self.write()

    def write(self) -> None:
        adsb = self.module("adsb")
        threats = getattr(adsb, "threat_vehicles", {}) if adsb is not None else {}
        doc = {
            "modules": [m.name for m, _ in self.mpstate.modules],
            "adsb": {
                str(k): {
                    f: v.state.get(f) for f in ("callsign", "squawk", "lat", "lon", "altitude")
                }
                for k, v in list(threats.items())
            },
            "map": {k: _record(v) for k, v in list(self.map.objects.items())},
            "map_added": self.map.added,
            "circles_min_radius_m": self.map.min_radius_m,
            "statustext": self.statustext,
        }
        tmp = self.path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f)
        os.replace(tmp, self.path)


def init(mpstate: Any) -> MapProbe:
    _install_slipmap_stand_in()
    return MapProbe(mpstate)
