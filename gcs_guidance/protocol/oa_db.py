"""What the service knows of the obstacles, for the operator's ground station (sans-I/O:
obstacles and ``now`` in, messages out): the virtual obstacles on the map, as ArduPilot's
object database shows its own (ADSB_VEHICLE), and the tracked obstacles around the vehicle
(OBSTACLE_DISTANCE, which QGroundControl draws and MAVProxy's proximity module reads).

ArduPilot's ``AP_OADatabase::send_adsb_vehicle`` (libraries/AC_Avoidance) sends each item of
its obstacle database as an ADSB_VEHICLE with callsign ``OA_DB``; Mission Planner draws those
as circles, and MAVProxy's adsb module lists them. The fields are used as ArduPilot uses
them, not as the ADS-B message defines them:

- ``ICAO_address``: the item's index (ours: a number kept for each obstacle id);
- ``lat``/``lon``: the item's position (degE7); ``altitude_type`` 0;
- ``altitude``: the altitude as ArduPilot's ``Location.alt`` holds it, in **centimetres**
  (the field says millimetres; we follow ArduPilot, which is what the ground stations read);
- ``heading``, ``hor_velocity``, ``ver_velocity``, ``tslc``, ``flags``: 0;
  ``emitter_type`` 255;
- ``squawk``: the radius in centimetres. A removed item is sent once with lat, lon,
  altitude and squawk all 0 ("radius 0 tells the GCS we don't care about it any more").

An item is sent when it appears or changes, and every ``period_s`` again, so a ground station
that joins late (or drops stale ADS-B contacts) still shows it. The default 2.5 s is half of
MAVProxy's adsb timeout (5 s without an update and the contact goes), so a contact does not
flicker off between two re-sends.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gcs_guidance.protocol.codec import MavMessage, mavlink

OA_DB_CALLSIGN = "OA_DB"
_EMITTER_TYPE = 255
_SQUAWK_MAX_CM = 0xFFFF


@dataclass(frozen=True, slots=True)
class OaDbItem:
    """One obstacle for the map: WGS-84 position (deg), altitude AMSL (m), radius (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    radius_m: float


def adsb_oa_db(index: int, item: OaDbItem | None) -> MavMessage:
    """ADSB_VEHICLE for item ``index``; ``None`` clears it (all zeros, as ArduPilot does)."""
    if item is None:
        lat = lon = alt_cm = squawk = 0
    else:
        lat, lon = round(item.lat_deg * 1e7), round(item.lon_deg * 1e7)
        alt_cm = round(item.alt_m * 100.0)
        # A radius the 16-bit squawk cannot hold is shown as the largest it can.
        squawk = min(max(round(item.radius_m * 100.0), 1), _SQUAWK_MAX_CM)
    return mavlink.MAVLink_adsb_vehicle_message(
        index, lat, lon, 0, alt_cm, 0, 0, 0, OA_DB_CALLSIGN.encode(), _EMITTER_TYPE, 0, 0, squawk
    )


class OaDbPublisher:
    """Keeps the ground station's picture of the obstacles: ``update`` returns what to send,
    at most ``max_per_update`` messages a call (a 57600-baud radio carries about 5 kB/s, and a
    full field of 38 obstacles is 2 kB), the rest on the following calls, clearings first."""

    def __init__(self, period_s: float = 2.5, max_per_update: int = 5) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0) or max_per_update < 1:
            raise ValueError("OaDbPublisher: period_s > 0 and max_per_update >= 1 needed")
        self.period_s = period_s
        self.max_per_update = max_per_update
        self._index: dict[str, int] = {}
        self._sent: dict[str, OaDbItem] = {}
        self._due: dict[str, None] = {}  # ids to send, in order (a dict keeps it)
        self._clear: list[int] = []
        self._next_index = 0
        self._last_full_s = -math.inf
        self._last_items: Mapping[str, OaDbItem] | None = None

    def update(self, items: Mapping[str, OaDbItem], now_s: float) -> list[MavMessage]:
        """Messages for removed, new and changed obstacles (all of them again once the period
        has passed). ``items``: every obstacle by id, as it is now; pass a new mapping when
        anything changed (the same object again means "unchanged": it is called every
        camera frame, and a field of thousands of obstacles is then not compared again)."""
        full = now_s - self._last_full_s >= self.period_s
        if items is self._last_items and not (full or self._due or self._clear):
            return []
        self._last_items = items
        if full:
            self._last_full_s = now_s
            self._due.update(dict.fromkeys(items))
        for oid in [o for o in self._index if o not in items]:
            self._clear.append(self._index.pop(oid))
            self._sent.pop(oid, None)
            self._due.pop(oid, None)
        for oid, item in items.items():
            if oid not in self._index:
                self._index[oid] = self._next_index
                self._next_index += 1
            if self._sent.get(oid) != item:
                self._due[oid] = None
        out: list[MavMessage] = []
        while self._clear and len(out) < self.max_per_update:
            out.append(adsb_oa_db(self._clear.pop(0), None))
        while self._due and len(out) < self.max_per_update:
            oid = next(iter(self._due))
            del self._due[oid]
            self._sent[oid] = items[oid]
            out.append(adsb_oa_db(self._index[oid], items[oid]))
        return out


#: OBSTACLE_DISTANCE: 72 sectors of 5 degrees, clockwise from straight ahead (MAV_FRAME_BODY_FRD).
SECTORS = 72


def obstacle_distance(
    points_xy: NDArray[np.float64],
    time_usec: int,
    min_distance_m: float = 1.0,
    max_distance_m: float = 320.0,
) -> MavMessage:
    """OBSTACLE_DISTANCE from obstacle points in the unrolled body frame (x ahead, y right,
    metres): each 5 degree sector the distance (cm) of its nearest point, ``max_distance``
    + 1 cm where the sector holds none (MAVLink: "no obstacle"), centred on its angle."""
    max_cm = round(max_distance_m * 100.0)
    dist = np.full(SECTORS, max_cm + 1, dtype=np.int64)
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    if pts.size:
        rng = np.hypot(pts[:, 0], pts[:, 1])
        bearing_deg = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        sector = np.round(bearing_deg / (360.0 / SECTORS)).astype(np.int64) % SECTORS
        cm = np.clip(np.round(rng * 100.0), round(min_distance_m * 100.0), max_cm + 1)
        np.minimum.at(dist, sector, cm.astype(np.int64))
    return mavlink.MAVLink_obstacle_distance_message(
        time_usec,
        mavlink.MAV_DISTANCE_SENSOR_UNKNOWN,
        [int(d) for d in dist],
        360 // SECTORS,
        round(min_distance_m * 100.0),
        max_cm,
        float(360 // SECTORS),
        0.0,
        mavlink.MAV_FRAME_BODY_FRD,
    )
