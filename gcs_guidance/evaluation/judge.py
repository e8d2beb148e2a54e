"""The judge of ``gcs-guidance eval``: how one flight went, from the vehicle's own telemetry.

The vehicle's telemetry (a ``.tlog``, read by :func:`read_tlog_track`) is judged against the
*true* solids of the scenario (a :class:`~virtual_obstacles.world.World`), never against what
the service believed. Everything is horizontal: positions are local NED north/east metres of
the scenario's origin, and footprints are the solids' ground outlines (the solids are taller
than the flight, as :meth:`World.horizontal_clearances_m` assumes). Times are vehicle time
(``time_boot_ms`` in seconds, which follows an accelerated SITL), angles radians.

Definitions (the acceptance rules of the eval rest on them):

* **Judged interval.** From the first track sample to the moment the goal is reached, or the
  whole track when it never is. Clearance, collisions, length, loops, modes and time are all
  measured over this interval only: what the vehicle does after the mission (loiter, RTL
  straight through the obstacles) is not the planner's doing.
* **Reached.** Waypoints are taken in order, starting from ``start_ne``. An intermediate
  waypoint is passed at the first point (after the previous one was passed) that is within
  ``acceptance_radius_m`` of it *or* beyond its finish line, the line through the waypoint
  perpendicular to the leg that ends there; this is ArduPlane's own sequencing rule
  (``past_interval_finish_line``), so a waypoint the vehicle had to swing wide of because of an
  obstacle does not void the run. The goal (final waypoint) must really be reached: the run
  reached it when the track comes within ``acceptance_radius_m`` of it after all earlier
  waypoints were passed. The reach instant is where the track first enters that circle
  (exactly, on the segment between two samples).
* **Collisions and clearance.** The track is the samples joined by straight segments. A
  collision is a segment touching a footprint (boundary included); the clearance is the least
  horizontal distance from a segment to a footprint. Both are exact (a disc equation, box
  clipping in the box's own yawed frame, the same geometry as ``World``), so a thin pole
  passed between two telemetry samples is not missed. To keep that cheap, the segments are
  first densified every <= 0.5 m (``DENSIFY_STEP_M``) and the dense points' clearances taken
  from ``World.horizontal_clearances_m``: only segments with a dense point within half a step
  of a footprint (or of the least dense clearance) get the exact tests. Collisions are listed
  in order of first contact.
* **Loops.** See :func:`count_loops`.
* **Groups.** See :func:`obstacle_groups`; the acceptance rule is at most one GUIDED episode
  per group, so ``guided_episodes > groups`` is a violation.
"""

from __future__ import annotations

import math
import os
import statistics
import struct
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_guidance.protocol.codec import mavlink
from gcs_guidance.protocol.vehicle import is_autopilot_heartbeat, mode_name
from virtual_obstacles.geodesy import Origin
from virtual_obstacles.solids import Cylinder, Obstacle
from virtual_obstacles.world import World

FloatArray = NDArray[np.float64]

#: Longest step (m) between points of the densified track.
DENSIFY_STEP_M = 0.5
#: Above this ground speed (m/s) the course comes from the reported velocity; below it (on the
#: ground, in a strong headwind) the velocity's direction is noise, so from the track.
COURSE_MIN_SPEED_MPS = 3.0
#: Window (s) within which a full turn of the course counts as a loop.
LOOP_WINDOW_S = 60.0
#: Slack (rad) on the full turn of a loop, so a turn of exactly 2 pi computed in floating point
#: still counts.
_LOOP_SLACK_RAD = 1e-6
#: Points per chunk in clearance queries: World builds (points x solids) temporaries.
_CHUNK_POINTS = 8192

_TIMESTAMP = struct.Struct(">Q")
_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
#: A candidate record found while resynchronising after a bad one must carry a timestamp
#: within this many microseconds of the last good record (a day): with the CRC check this makes
#: a false frame start in the middle of a packet practically impossible to accept.
_RESYNC_TIMESTAMP_WINDOW_US = 86_400 * 1_000_000


# -- the vehicle's track ---------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class VehicleTrack:
    """The vehicle's own telemetry, in the scenario's local NED frame.

    ``time_s`` (N,): vehicle time (GLOBAL_POSITION_INT ``time_boot_ms`` / 1000), strictly
    increasing. ``pos_ned`` (N, 3): NED metres from the scenario origin (down negative above the
    origin's ground). ``vel_ne_mps`` (N, 2): ground velocity north/east, m/s. ``modes``:
    ``(time_s, mode_name)`` for the first HEARTBEAT and each change of its ``custom_mode``,
    in log order. ``bad_records``: records skipped as undecodable (bad framing, CRC, length,
    a truncated final record). ``out_of_order_samples``: position samples dropped because
    their time did not increase. ``vehicle_sysid``: the system judged (None if none found).
    """

    time_s: FloatArray
    pos_ned: FloatArray
    vel_ne_mps: FloatArray
    modes: tuple[tuple[float, str], ...] = ()
    bad_records: int = 0
    out_of_order_samples: int = 0
    vehicle_sysid: int | None = None

    def __post_init__(self) -> None:
        time_s = np.array(self.time_s, dtype=np.float64).reshape(-1)
        n = time_s.shape[0]
        pos = np.array(self.pos_ned, dtype=np.float64).reshape(n, 3)
        vel = np.array(self.vel_ne_mps, dtype=np.float64).reshape(n, 2)
        if n > 1 and not bool(np.all(np.diff(time_s) > 0.0)):
            raise ValueError("VehicleTrack.time_s must be strictly increasing")
        for name, arr in (("time_s", time_s), ("pos_ned", pos), ("vel_ne_mps", vel)):
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "modes", tuple((float(t), str(m)) for t, m in self.modes))

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def pos_ne(self) -> FloatArray:
        """(N, 2) north/east metres."""
        return self.pos_ned[:, :2]


def read_tlog_track(
    path: str | os.PathLike[str], origin: Origin, vehicle_sysid: int | None = None
) -> VehicleTrack:
    """Read a ``.tlog`` (8-byte big-endian microsecond timestamp + one raw MAVLink packet per
    record, both directions) into the vehicle's :class:`VehicleTrack`.

    The vehicle is the (sysid, compid) of the first autopilot HEARTBEAT (not ``MAV_TYPE_GCS``,
    not ``MAV_AUTOPILOT_INVALID``: the rule of :class:`~gcs_guidance.protocol.vehicle.
    VehicleView`, so a camera component's heartbeat does not count), restricted to
    ``vehicle_sysid`` when given. Only that component's packets are used, so the service's own
    (sysid 255) are ignored. Positions: GLOBAL_POSITION_INT lat/lon/alt (AMSL) through
    ``origin.geodetic_to_ned``; samples at exactly lat = lon = 0 (no position yet) are skipped.
    A mode change is stamped with the latest ``time_boot_ms`` the vehicle sent before it (any
    message carrying one), or the first one after it if none came before (0.0 if none ever).

    Undecodable records are skipped and counted; after one, reading resynchronises on the next
    record that decodes with a good CRC. A truncated final record is counted and dropped.
    """
    with open(path, "rb") as f:
        data = f.read()
    entries, bad_records = _decode_records(data)
    return _track_from_entries(entries, origin, vehicle_sysid, bad_records)


# Compact decoded records: (sysid, compid, kind, fields). Only what the track needs is kept,
# so a long log costs little memory. Fields: HEARTBEAT (is an autopilot, custom_mode);
# GLOBAL_POSITION_INT (time_boot_ms, lat, lon, alt, vx, vy); others (time_boot_ms,).
_HEARTBEAT, _POSITION, _TIME = 0, 1, 2
_Entry = tuple[int, int, int, tuple[int, ...]]


def _packet_size(data: bytes, magic_at: int) -> int | None:
    """Length of the packet whose first byte is at ``magic_at``: None for no MAVLink magic
    there, -1 when the header itself is cut off by the end of the data."""
    magic = data[magic_at]
    if magic == _MAGIC_V1:
        if magic_at + 1 >= len(data):
            return -1
        return 6 + data[magic_at + 1] + 2
    if magic == _MAGIC_V2:
        if magic_at + 2 >= len(data):
            return -1
        signed = data[magic_at + 2] & mavlink.MAVLINK_IFLAG_SIGNED
        return 10 + data[magic_at + 1] + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0)
    return None


def _decode_at(mav: Any, data: bytes, pos: int) -> tuple[Any, int] | None:
    """(message, record length) of a record starting at ``pos``, or None if it does not
    decode. Unknown message ids decode (as ``UNKNOWN_<id>``): their CRC cannot be checked."""
    if pos + 9 > len(data):
        return None
    size = _packet_size(data, pos + 8)
    if size is None or size < 0 or pos + 8 + size > len(data):
        return None
    try:
        msg = mav.decode(bytearray(data[pos + 8 : pos + 8 + size]))
    except Exception:
        # pymavlink raises MAVError for bad CRC/length, but struct and value errors escape
        # from odd payloads too; any of them means this is not a record.
        return None
    return msg, 8 + size


def _resync(mav: Any, data: bytes, pos: int, last_ts_us: int | None) -> int:
    """Offset of the next record at or after ``pos`` that decodes (a known message, good CRC,
    a plausible timestamp), or ``len(data)``."""
    n = len(data)
    q = pos
    while q + 9 <= n:
        cands = [i for i in (data.find(b"\xfd", q + 8), data.find(b"\xfe", q + 8)) if i >= 0]
        if not cands:
            return n
        start = min(cands) - 8
        got = _decode_at(mav, data, start)
        if got is not None and not got[0].get_type().startswith("UNKNOWN"):
            ts_us = _TIMESTAMP.unpack_from(data, start)[0]
            if last_ts_us is None or abs(ts_us - last_ts_us) <= _RESYNC_TIMESTAMP_WINDOW_US:
                return start
        q = start + 1
    return n


def _decode_records(data: bytes) -> tuple[list[_Entry], int]:
    """Walk the records; return the entries the track needs and the count of bad records."""
    # A bare decoder: srcSystem only matters for packing, which this object never does.
    mav = mavlink.MAVLink(None, srcSystem=0, srcComponent=0)
    entries: list[_Entry] = []
    bad = 0
    pos = 0
    last_ts_us: int | None = None
    n = len(data)
    while pos < n:
        got = _decode_at(mav, data, pos)
        if got is None:
            bad += 1
            pos = _resync(mav, data, pos + 1, last_ts_us)
            continue
        msg, length = got
        last_ts_us = _TIMESTAMP.unpack_from(data, pos)[0]
        pos += length
        entry = _entry(msg)
        if entry is not None:
            entries.append(entry)
    return entries, bad


def _entry(msg: Any) -> _Entry | None:
    kind = msg.get_type()
    sysid, compid = int(msg.get_srcSystem()), int(msg.get_srcComponent())
    if kind == "HEARTBEAT":
        return sysid, compid, _HEARTBEAT, (int(is_autopilot_heartbeat(msg)), int(msg.custom_mode))
    if kind == "GLOBAL_POSITION_INT":
        fields = (msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.vx, msg.vy)
        return sysid, compid, _POSITION, tuple(int(v) for v in fields)
    time_boot_ms = getattr(msg, "time_boot_ms", None)
    if isinstance(time_boot_ms, int):
        return sysid, compid, _TIME, (time_boot_ms,)
    return None


def _track_from_entries(
    entries: list[_Entry], origin: Origin, vehicle_sysid: int | None, bad_records: int
) -> VehicleTrack:
    vehicle: tuple[int, int | None] | None = None
    for sysid, compid, kind, fields in entries:
        wanted = vehicle_sysid is None or sysid == vehicle_sysid
        if kind == _HEARTBEAT and wanted and fields[0]:
            vehicle = (sysid, compid)
            break
    if vehicle is None and vehicle_sysid is not None:
        # Positions without an autopilot heartbeat: take the whole system, but no modes.
        vehicle = (vehicle_sysid, None)
    times: list[float] = []
    rows: list[tuple[float, float, float, float, float]] = []
    modes: list[tuple[float | None, str]] = []
    out_of_order = 0
    latest_s: float | None = None
    first_s: float | None = None
    custom_mode: int | None = None
    if vehicle is not None:
        v_sys, v_comp = vehicle
        for sysid, compid, kind, fields in entries:
            if sysid != v_sys or (v_comp is not None and compid != v_comp):
                continue
            if kind == _HEARTBEAT:
                if fields[1] != custom_mode:
                    custom_mode = fields[1]
                    modes.append((latest_s, mode_name(custom_mode)))
                continue
            t_s = fields[0] / 1000.0
            latest_s = t_s
            if first_s is None:
                first_s = t_s
            if kind != _POSITION:
                continue
            _, lat_e7, lon_e7, alt_mm, vx_cms, vy_cms = fields
            if lat_e7 == 0 and lon_e7 == 0:
                continue
            if times and t_s <= times[-1]:
                out_of_order += 1
                continue
            north_m, east_m, down_m = origin.geodetic_to_ned(
                lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm / 1000.0
            )
            times.append(t_s)
            rows.append((north_m, east_m, down_m, vx_cms / 100.0, vy_cms / 100.0))
    # Mode changes before any vehicle time: stamp with the first time seen after them.
    early_s = 0.0 if first_s is None else first_s
    stamped = tuple((early_s if t is None else t, m) for t, m in modes)
    table = np.array(rows, dtype=np.float64).reshape(-1, 5)
    return VehicleTrack(
        time_s=np.array(times, dtype=np.float64),
        pos_ned=table[:, 0:3],
        vel_ne_mps=table[:, 3:5],
        modes=stamped,
        bad_records=bad_records,
        out_of_order_samples=out_of_order,
        vehicle_sysid=None if vehicle is None else vehicle[0],
    )


# -- footprint geometry (plain floats: exact for boxes and circles) ----------------------------


def _point_segment_distance_m(
    pn: float, pe: float, an: float, ae: float, bn: float, be: float
) -> float:
    dn, de = bn - an, be - ae
    len2 = dn * dn + de * de
    u = 0.0 if len2 <= 0.0 else min(1.0, max(0.0, ((pn - an) * dn + (pe - ae) * de) / len2))
    return math.hypot(pn - (an + u * dn), pe - (ae + u * de))


def _circle_entry_fraction(
    a_ne: tuple[float, float],
    b_ne: tuple[float, float],
    center_ne: tuple[float, float],
    radius_m: float,
) -> float | None:
    """Least u in [0, 1] with a + u (b - a) in the closed disc, None if the segment misses."""
    pn, pe = a_ne[0] - center_ne[0], a_ne[1] - center_ne[1]
    c = pn * pn + pe * pe - radius_m * radius_m
    if c <= 0.0:
        return 0.0
    dn, de = b_ne[0] - a_ne[0], b_ne[1] - a_ne[1]
    aa = dn * dn + de * de
    half_b = dn * pn + de * pe
    disc = half_b * half_b - aa * c
    if aa <= 0.0 or disc < 0.0:
        return None
    # Starting outside (c > 0), both roots have one sign: the entry is the smaller.
    u = (-half_b - math.sqrt(disc)) / aa
    return u if 0.0 <= u <= 1.0 else None


def entry_fraction(
    a_ne: tuple[float, float], b_ne: tuple[float, float], obstacle: Obstacle
) -> float | None:
    """Where the segment a-b (north/east) first touches the footprint (boundary included),
    as the fraction u in [0, 1] of the way from a to b; None if it never does. Exact: the disc
    equation for cylinders, Liang-Barsky clipping in the box's own (yawed) frame for boxes."""
    if isinstance(obstacle, Cylinder):
        return _circle_entry_fraction(a_ne, b_ne, obstacle.center_ne, obstacle.radius_m)
    c, s = math.cos(obstacle.yaw_rad), math.sin(obstacle.yaw_rad)
    pn, pe = a_ne[0] - obstacle.center_ne[0], a_ne[1] - obstacle.center_ne[1]
    dn, de = b_ne[0] - a_ne[0], b_ne[1] - a_ne[1]
    lo, hi = 0.0, 1.0
    for p, d, half in (
        (c * pn + s * pe, c * dn + s * de, obstacle.size_m[0] / 2.0),
        (-s * pn + c * pe, -s * dn + c * de, obstacle.size_m[1] / 2.0),
    ):
        if d == 0.0:
            if abs(p) > half:
                return None
            continue
        t1, t2 = (-half - p) / d, (half - p) / d
        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
        if lo > hi:
            return None
    return lo


def point_footprint_distance_m(obstacle: Obstacle, north_m: float, east_m: float) -> float:
    """Horizontal distance (m) from a north/east point to the obstacle's footprint, 0 inside.

    The same formula as :meth:`World.horizontal_clearances_m` (box: in its yawed frame)."""
    dn, de = north_m - obstacle.center_ne[0], east_m - obstacle.center_ne[1]
    if isinstance(obstacle, Cylinder):
        return max(math.hypot(dn, de) - obstacle.radius_m, 0.0)
    c, s = math.cos(obstacle.yaw_rad), math.sin(obstacle.yaw_rad)
    qx = max(abs(c * dn + s * de) - obstacle.size_m[0] / 2.0, 0.0)
    qy = max(abs(-s * dn + c * de) - obstacle.size_m[1] / 2.0, 0.0)
    return math.hypot(qx, qy)


def segment_footprint_distance_m(
    a_ne: tuple[float, float], b_ne: tuple[float, float], obstacle: Obstacle
) -> float:
    """Exact horizontal distance (m) between the segment a-b (north/east) and a footprint,
    0 when the segment touches or crosses it."""
    if isinstance(obstacle, Cylinder):
        d = _point_segment_distance_m(*obstacle.center_ne, *a_ne, *b_ne)
        return max(d - obstacle.radius_m, 0.0)
    if entry_fraction(a_ne, b_ne, obstacle) is not None:
        return 0.0
    corners = obstacle.corners_ne()
    # Disjoint convex sets: the distance is attained at a vertex of one of them.
    return min(
        point_footprint_distance_m(obstacle, *a_ne),
        point_footprint_distance_m(obstacle, *b_ne),
        *(_point_segment_distance_m(*corner, *a_ne, *b_ne) for corner in corners),
    )


def footprint_distance_m(first: Obstacle, second: Obstacle) -> float:
    """Exact horizontal distance (m) between two footprints, 0 when they touch or overlap.

    Circle-circle and box-circle in closed form; box-box as the least distance from an edge
    of either box to the other box (which also catches one box inside the other)."""
    if isinstance(first, Cylinder) and isinstance(second, Cylinder):
        gap = math.dist(first.center_ne, second.center_ne) - first.radius_m - second.radius_m
        return max(gap, 0.0)
    if isinstance(first, Cylinder) or isinstance(second, Cylinder):
        box, circle = (second, first) if isinstance(first, Cylinder) else (first, second)
        return max(
            point_footprint_distance_m(box, *circle.center_ne) - _circumradius_m(circle), 0.0
        )
    best = math.inf
    for box, other in ((first, second), (second, first)):
        corners = box.corners_ne()
        for i in range(4):
            best = min(best, segment_footprint_distance_m(corners[i], corners[(i + 1) % 4], other))
            if best == 0.0:
                return 0.0
    return best


def _circumradius_m(obstacle: Obstacle) -> float:
    if isinstance(obstacle, Cylinder):
        return obstacle.radius_m
    return math.hypot(obstacle.size_m[0], obstacle.size_m[1]) / 2.0


def obstacle_groups(
    world_or_obstacles: World | Iterable[Obstacle],
    legs_ne: ArrayLike,
    link_m: float = 30.0,
    corridor_m: float = 30.0,
) -> list[list[str]]:
    """The groups of obstacles the mission line runs into, as lists of ids.

    Two obstacles are *linked* when their footprints are within ``link_m`` of each other
    (exact horizontal distance between the footprints, :func:`footprint_distance_m`: closed
    form for circles, edge-to-box for boxes); a *group* is a connected component of that
    relation (union-find), so a chain of obstacles each within ``link_m`` of the next is one
    group however long. A group *counts* when any member's footprint comes within
    ``corridor_m`` of the mission line: the segments between consecutive points of ``legs_ne``
    (K, 2), the start followed by the waypoints, north/east metres (a single point is a
    degenerate leg). The eval's acceptance rule is at most one GUIDED episode per counted
    group: one avoidance manoeuvre per cluster the straight mission would meet.

    Groups are listed in the order of their first member in the input, members in input order.
    """
    obstacles = list(world_or_obstacles)
    legs = np.asarray(legs_ne, dtype=np.float64).reshape(-1, 2)
    if not obstacles or legs.shape[0] == 0:
        return []
    parent = list(range(len(obstacles)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    radii = [_circumradius_m(o) for o in obstacles]
    for i, a in enumerate(obstacles):
        for j in range(i + 1, len(obstacles)):
            b = obstacles[j]
            # Circumscribed circles farther apart than link_m: the footprints are too.
            if math.dist(a.center_ne, b.center_ne) - radii[i] - radii[j] > link_m:
                continue
            if footprint_distance_m(a, b) <= link_m:
                parent[root(j)] = root(i)
    segments = [(tuple(legs[k]), tuple(legs[k + 1])) for k in range(legs.shape[0] - 1)]
    if not segments:
        segments = [(tuple(legs[0]), tuple(legs[0]))]
    near_line = [
        any(
            segment_footprint_distance_m((a[0], a[1]), (b[0], b[1]), o) <= corridor_m
            for a, b in segments
        )
        for o in obstacles
    ]
    members: dict[int, list[int]] = {}
    for i in range(len(obstacles)):
        members.setdefault(root(i), []).append(i)
    groups = [idx for idx in members.values() if any(near_line[i] for i in idx)]
    groups.sort(key=lambda idx: idx[0])
    return [[obstacles[i].id for i in idx] for idx in groups]


# -- loops -------------------------------------------------------------------------------------


def course_rad(track: VehicleTrack) -> FloatArray:
    """Course over ground (rad from north towards east) per sample, NaN where unknown.

    From the reported velocity when the ground speed exceeds ``COURSE_MIN_SPEED_MPS``,
    else from the track (central difference of the neighbouring samples, if they are at
    least 5 cm apart)."""
    n = len(track)
    out = np.full(n, np.nan)
    if n == 0:
        return out
    vel = track.vel_ne_mps
    fast = np.hypot(vel[:, 0], vel[:, 1]) > COURSE_MIN_SPEED_MPS
    out[fast] = np.arctan2(vel[fast, 1], vel[fast, 0])
    if n > 1:
        pos = track.pos_ne
        idx = np.arange(n)
        diff = pos[np.minimum(idx + 1, n - 1)] - pos[np.maximum(idx - 1, 0)]
        moved = ~fast & (np.hypot(diff[:, 0], diff[:, 1]) >= 0.05)
        out[moved] = np.arctan2(diff[moved, 1], diff[moved, 0])
    return out


def count_loops(time_s: ArrayLike, course: ArrayLike, window_s: float = LOOP_WINDOW_S) -> int:
    """Number of loops: full turns of the course within ``window_s`` seconds.

    Samples whose course is NaN are dropped and the rest unwrapped into a continuous heading
    psi (so consecutive samples must turn less than pi apart). Scanning j forward, a loop ends
    at the first sample j for which some sample i of the current window (i >= the window's
    start, t_j - t_i <= ``window_s``) has |psi_j - psi_i| >= 2 pi, turning either way; the
    window then restarts at j, so the next loop must be turned after this one ended. Hence a
    steady circle of 720 degrees in 100 s counts 2 (two 360-degree turns of 50 s each), an
    S-turn 0 (the turns cancel) and a slow circle of 360 degrees in 120 s 0 (only 180 degrees
    fit in a window). Sliding minimum/maximum deques: O(N).
    """
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    c = np.asarray(course, dtype=np.float64).reshape(-1)
    keep = np.isfinite(c)
    t, psi = t[keep], np.unwrap(c[keep])
    full_turn = 2.0 * math.pi - _LOOP_SLACK_RAD
    loops = 0
    lows: deque[int] = deque()  # indices of increasing psi: front is the window minimum
    highs: deque[int] = deque()  # indices of decreasing psi: front is the window maximum
    start = 0
    for j in range(t.shape[0]):
        while lows and psi[lows[-1]] >= psi[j]:
            lows.pop()
        while highs and psi[highs[-1]] <= psi[j]:
            highs.pop()
        lows.append(j)
        highs.append(j)
        lo_t = t[j] - window_s
        while lows[0] < start or t[lows[0]] < lo_t:
            lows.popleft()
        while highs[0] < start or t[highs[0]] < lo_t:
            highs.popleft()
        if psi[j] - psi[lows[0]] >= full_turn or psi[highs[0]] - psi[j] >= full_turn:
            loops += 1
            start = j
            lows.clear()
            highs.clear()
            lows.append(j)
            highs.append(j)
    return loops


# -- the verdict -------------------------------------------------------------------------------


@dataclass(frozen=True)
class FlightVerdict:
    """How one flight went. Metres, seconds; horizontal (north/east) throughout.

    ``reached_goal``: the goal was reached (module docstring). ``waypoints_passed``: waypoints
    passed in order, the goal included. ``goal_distance_m``: closest approach to the goal over
    the judged interval. ``collisions``: ids of the obstacles whose footprint the densified
    track entered, in order of first contact; ``collided``: any. ``min_clearance_m``: least
    horizontal distance from the densified track to any footprint (0 on a collision, inf with
    no obstacles) and ``nearest_obstacle`` the obstacle it was measured to.
    ``flown_length_m``: horizontal length of the track over the judged interval;
    ``optimal_length_m`` as given and ``length_ratio`` = flown / optimal (None without one).
    ``mode_changes``: changes of the vehicle's mode (the first mode is not a change);
    ``guided_episodes``: entries into GUIDED (a flight starting in GUIDED counts one);
    ``groups``: obstacle groups on the mission line (:func:`obstacle_groups`, or as given);
    ``loops``: :func:`count_loops`. ``time_s``: duration of the judged interval.
    """

    reached_goal: bool
    waypoints_passed: int
    goal_distance_m: float
    collisions: tuple[str, ...]
    collided: bool
    min_clearance_m: float
    nearest_obstacle: str | None
    flown_length_m: float
    optimal_length_m: float | None
    length_ratio: float | None
    mode_changes: int
    guided_episodes: int
    groups: int
    loops: int
    time_s: float

    @property
    def guided_violation(self) -> bool:
        """More GUIDED episodes than obstacle groups on the mission line."""
        return self.guided_episodes > self.groups

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict: floats rounded to mm / ms / 1e-3, non-finite ones as None."""
        return {
            "reached_goal": self.reached_goal,
            "waypoints_passed": self.waypoints_passed,
            "goal_distance_m": _round(self.goal_distance_m),
            "collisions": list(self.collisions),
            "collided": self.collided,
            "min_clearance_m": _round(self.min_clearance_m),
            "nearest_obstacle": self.nearest_obstacle,
            "flown_length_m": _round(self.flown_length_m),
            "optimal_length_m": _round(self.optimal_length_m),
            "length_ratio": _round(self.length_ratio, 4),
            "mode_changes": self.mode_changes,
            "guided_episodes": self.guided_episodes,
            "groups": self.groups,
            "guided_violation": self.guided_violation,
            "loops": self.loops,
            "time_s": _round(self.time_s),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FlightVerdict:
        """The inverse of :meth:`to_json` (up to its rounding; None clearances are inf)."""

        def dist(key: str) -> float:
            value = data[key]
            return math.inf if value is None else float(value)

        def maybe(key: str) -> float | None:
            value = data.get(key)
            return None if value is None else float(value)

        return cls(
            reached_goal=bool(data["reached_goal"]),
            waypoints_passed=int(data["waypoints_passed"]),
            goal_distance_m=dist("goal_distance_m"),
            collisions=tuple(str(i) for i in data["collisions"]),
            collided=bool(data["collided"]),
            min_clearance_m=dist("min_clearance_m"),
            nearest_obstacle=data.get("nearest_obstacle"),
            flown_length_m=float(data["flown_length_m"]),
            optimal_length_m=maybe("optimal_length_m"),
            length_ratio=maybe("length_ratio"),
            mode_changes=int(data["mode_changes"]),
            guided_episodes=int(data["guided_episodes"]),
            groups=int(data["groups"]),
            loops=int(data["loops"]),
            time_s=float(data["time_s"]),
        )


def _round(value: float | None, digits: int = 3) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def _densify(points_ne: FloatArray, max_step_m: float) -> tuple[FloatArray, FloatArray]:
    """Points every <= ``max_step_m`` along the polyline, and each one's fractional sample
    index (so times and lengths interpolate with ``np.interp``). Shapes (M, 2), (M,)."""
    n = points_ne.shape[0]
    if n < 2:
        return points_ne.copy(), np.zeros(n)
    seg = np.diff(points_ne, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    n_sub = np.maximum(np.ceil(seg_len / max_step_m).astype(np.intp), 1)
    seg_index = np.repeat(np.arange(n - 1), n_sub)
    first = np.cumsum(n_sub) - n_sub
    frac = (np.arange(int(n_sub.sum())) - first[seg_index]) / n_sub[seg_index]
    pts = points_ne[seg_index] + frac[:, None] * seg[seg_index]
    u = seg_index + frac
    return np.vstack([pts, points_ne[-1:]]), np.append(u, n - 1.0)


def _clearances_m(world: World, points_ne: FloatArray) -> FloatArray:
    if points_ne.shape[0] == 0:
        return np.zeros(0)
    return np.concatenate(
        [
            world.horizontal_clearances_m(points_ne[k : k + _CHUNK_POINTS])
            for k in range(0, points_ne.shape[0], _CHUNK_POINTS)
        ]
    )


def _first_true(mask: NDArray[np.bool_], start: int) -> int | None:
    hits = np.flatnonzero(mask[start:])
    return None if hits.shape[0] == 0 else start + int(hits[0])


def _sequence_waypoints(
    dense_ne: FloatArray, waypoints_ne: FloatArray, start_ne: FloatArray, radius_m: float
) -> tuple[int, int | None]:
    """(waypoints passed, index of the first dense point in the goal circle, or None)."""
    cur = 0
    prev = start_ne
    k = waypoints_ne.shape[0]
    for i in range(k):
        wp = waypoints_ne[i]
        rel = dense_ne - wp
        hit = np.hypot(rel[:, 0], rel[:, 1]) <= radius_m
        leg = wp - prev
        if i < k - 1 and float(np.hypot(leg[0], leg[1])) > 0.0:
            hit |= rel @ leg >= 0.0  # past the finish line through wp, across the leg
        found = _first_true(hit, cur)
        if found is None:
            return i, None
        cur, prev = found, wp
    return k, cur


class WaypointSequencer:
    """The "Reached" rule of this module, fed one position at a time: what ``sim`` stops on,
    so a flight is not ended at the goal while a waypoint before it is still to be passed
    (the judge would then fail a run the vehicle could still have finished)."""

    def __init__(self, waypoints_ne: ArrayLike, start_ne: ArrayLike, radius_m: float) -> None:
        self.waypoints_ne = np.asarray(waypoints_ne, dtype=float).reshape(-1, 2)
        if self.waypoints_ne.shape[0] == 0:
            raise ValueError("a mission needs at least one waypoint")
        if not radius_m > 0.0:
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        self.radius_m = float(radius_m)
        self.passed = 0  # waypoints passed so far, in order
        self._prev_ne = np.asarray(start_ne, dtype=float).reshape(2)

    @property
    def goal_reached(self) -> bool:
        return self.passed == self.waypoints_ne.shape[0]

    def distance_to_go_m(self, north_m: float, east_m: float) -> float:
        """Along the mission: to the next waypoint, then leg by leg to the goal."""
        rest = self.waypoints_ne[self.passed :]
        if rest.shape[0] == 0:
            return 0.0
        here = np.array([north_m, east_m])
        legs = np.diff(np.vstack([here, rest]), axis=0)
        return float(np.sum(np.hypot(legs[:, 0], legs[:, 1])))

    def update(self, north_m: float, east_m: float) -> bool:
        """Take the vehicle's position; True once the goal (the last waypoint) is reached."""
        k = self.waypoints_ne.shape[0]
        while self.passed < k:
            wp = self.waypoints_ne[self.passed]
            rel = np.array([north_m, east_m]) - wp
            hit = math.hypot(rel[0], rel[1]) <= self.radius_m
            leg = wp - self._prev_ne
            if not hit and self.passed < k - 1 and math.hypot(leg[0], leg[1]) > 0.0:
                hit = float(rel @ leg) >= 0.0  # past the finish line, as _sequence_waypoints
            if not hit:
                break
            self._prev_ne = wp
            self.passed += 1
        return self.goal_reached


def _polyline_until(points_ne: FloatArray, u_end: float) -> FloatArray:
    """The polyline's points up to fractional index ``u_end`` (the last one interpolated)."""
    i = math.floor(u_end)
    frac = u_end - i
    head = points_ne[: i + 1]
    if frac <= 0.0 or i + 1 >= points_ne.shape[0]:
        return head.copy()
    tip = points_ne[i] + frac * (points_ne[i + 1] - points_ne[i])
    return np.vstack([head, tip])


def _point_polyline_distance_m(points_ne: FloatArray, p_ne: FloatArray) -> float:
    """Exact horizontal distance from a point to a polyline (inf when it has no points)."""
    if points_ne.shape[0] == 0:
        return math.inf
    if points_ne.shape[0] == 1:
        return float(np.hypot(*(points_ne[0] - p_ne)))
    a, d = points_ne[:-1], np.diff(points_ne, axis=0)
    len2 = np.einsum("ij,ij->i", d, d)
    rel = p_ne - a
    u = np.clip(np.einsum("ij,ij->i", rel, d) / np.where(len2 > 0.0, len2, 1.0), 0.0, 1.0)
    gap = rel - u[:, None] * d
    return float(np.min(np.hypot(gap[:, 0], gap[:, 1])))


def judge_flight(
    track: VehicleTrack,
    world: World,
    waypoints_ne: ArrayLike,
    start_ne: ArrayLike,
    *,
    acceptance_radius_m: float = 30.0,
    optimal_length_m: float | None = None,
    groups: int | None = None,
) -> FlightVerdict:
    """Judge one flight against the true ``world`` (definitions in the module docstring).

    ``waypoints_ne`` (K, 2) and ``start_ne`` (2,): the mission, north/east metres in the
    track's frame (a scenario's ``waypoints_ned`` / ``vehicle.start_ned`` first two columns).
    ``optimal_length_m``: the shortest feasible horizontal path from the start to the goal,
    for ``length_ratio``; the flown length stops where the track enters the goal's acceptance
    circle, so measure the optimum the same way (else the ratio is biased low by up to
    ``acceptance_radius_m`` / optimal). ``groups``: obstacle groups on the mission line;
    computed with :func:`obstacle_groups` (default link and corridor) when None.
    """
    wps = np.asarray(waypoints_ne, dtype=np.float64).reshape(-1, 2)
    start = np.asarray(start_ne, dtype=np.float64).reshape(2)
    if wps.shape[0] == 0:
        raise ValueError("judge_flight needs at least one waypoint")
    if not acceptance_radius_m > 0.0:
        raise ValueError(f"acceptance_radius_m must be > 0, got {acceptance_radius_m}")
    if groups is None:
        groups = len(obstacle_groups(world, np.vstack([start, wps])))
    n = len(track)
    pos_ne = np.ascontiguousarray(track.pos_ne)
    goal = wps[-1]
    dense, u = _densify(pos_ne, DENSIFY_STEP_M)
    passed, goal_index = _sequence_waypoints(dense, wps, start, acceptance_radius_m)
    reached = goal_index is not None
    u_end = float(n - 1)
    if goal_index is not None:
        u_end = float(u[goal_index])
        if goal_index > 0:
            # The exact entry into the goal circle, between the last dense point outside it
            # and the first inside.
            a, b = dense[goal_index - 1], dense[goal_index]
            frac = _circle_entry_fraction(
                (a[0], a[1]), (b[0], b[1]), (goal[0], goal[1]), acceptance_radius_m
            )
            if frac is not None:
                u_end = float(u[goal_index - 1] + frac * (u[goal_index] - u[goal_index - 1]))
    samples = np.arange(n, dtype=np.float64)
    judged_ne = _polyline_until(pos_ne, u_end) if n else pos_ne
    if n:
        t_end = float(np.interp(u_end, samples, track.time_s))
        seg = np.diff(pos_ne, axis=0)
        cum_m = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        flown_m = float(np.interp(u_end, samples, cum_m))
        duration_s = t_end - float(track.time_s[0])
    else:
        t_end, flown_m, duration_s = -math.inf, 0.0, 0.0

    collisions, min_clearance_m, nearest = _clearance_and_collisions(world, judged_ne)

    # Modes and loops over the judged interval (mode times are vehicle times too).
    modes = [m for t, m in track.modes if t <= t_end] if n else list(track.modes)
    guided = sum(
        1 for i, m in enumerate(modes) if m == "GUIDED" and (i == 0 or modes[i - 1] != "GUIDED")
    )
    in_interval = track.time_s <= t_end
    loops = count_loops(track.time_s[in_interval], course_rad(track)[in_interval])
    ratio = None
    if optimal_length_m is not None and optimal_length_m > 0.0:
        ratio = flown_m / optimal_length_m
    return FlightVerdict(
        reached_goal=reached,
        waypoints_passed=passed,
        goal_distance_m=_point_polyline_distance_m(judged_ne, goal),
        collisions=collisions,
        collided=bool(collisions),
        min_clearance_m=min_clearance_m,
        nearest_obstacle=nearest,
        flown_length_m=flown_m,
        optimal_length_m=optimal_length_m,
        length_ratio=ratio,
        mode_changes=sum(1 for i in range(1, len(modes)) if modes[i] != modes[i - 1]),
        guided_episodes=guided,
        groups=groups,
        loops=loops,
        time_s=duration_s,
    )


def _clearance_and_collisions(
    world: World, path_ne: FloatArray
) -> tuple[tuple[str, ...], float, str | None]:
    """(collided ids in order of first contact, min clearance m, nearest id) of the polyline
    ``path_ne`` (north/east), exact (module docstring: the dense points only filter)."""
    if len(world) == 0 or path_ne.shape[0] == 0:
        return (), math.inf, None
    pts = path_ne if path_ne.shape[0] > 1 else np.vstack([path_ne, path_ne])
    n_seg = pts.shape[0] - 1
    dense, u = _densify(pts, DENSIFY_STEP_M)
    clear = _clearances_m(world, dense)
    half_step_m = DENSIFY_STEP_M / 2.0 + 1e-9
    # Every point of a segment is within half a step of one of its dense points, and
    # clearance is 1-Lipschitz: a segment that touches a footprint has a dense point with
    # clearance <= half a step, and the segment holding the closest point of the path has one
    # within half a step of the least dense clearance.
    reach_m = float(clear.min()) + half_step_m
    close = clear <= reach_m
    # A dense point at a segment joint belongs to both segments.
    segs = np.unique(
        np.concatenate([np.floor(u[close]), np.ceil(u[close]) - 1.0]).clip(0, n_seg - 1)
    ).astype(np.intp)
    centers = np.array([o.center_ne for o in world.obstacles], dtype=np.float64)
    radii = np.array([_circumradius_m(o) for o in world.obstacles])
    best_m, nearest = math.inf, None
    first_contact: dict[int, float] = {}
    for k in segs:
        a, b = pts[k], pts[k + 1]
        a_ne, b_ne = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        # Only obstacles whose circumscribed circle comes within reach of this segment.
        d_center = np.array([_point_segment_distance_m(cn, ce, *a_ne, *b_ne) for cn, ce in centers])
        for j in np.flatnonzero(d_center - radii <= reach_m):
            obstacle = world.obstacles[j]
            entry = entry_fraction(a_ne, b_ne, obstacle)
            if entry is not None:
                first_contact[int(j)] = min(first_contact.get(int(j), math.inf), k + entry)
                dist_m = 0.0
            else:
                dist_m = segment_footprint_distance_m(a_ne, b_ne, obstacle)
            if dist_m < best_m:
                best_m, nearest = dist_m, obstacle.id
    if first_contact:
        order = sorted(first_contact, key=lambda j: (first_contact[j], j))
        collided = tuple(world.obstacles[j].id for j in order)
        # Several footprints are at distance 0: name the one entered first.
        return collided, 0.0, collided[0]
    return (), best_m, nearest


# -- a family of runs ------------------------------------------------------------------------


def summarize(runs: Iterable[FlightVerdict | Mapping[str, Any]]) -> dict[str, Any]:
    """One row of a family table: counts, and spreads of the per-run figures.

    ``runs``: verdicts, or their :meth:`FlightVerdict.to_json` dicts (as worker processes
    return them).

    ``runs``, ``reached``, ``collided`` (runs with any collision), ``min_clearance_min_m`` and
    ``..._median_m`` (finite clearances only), ``length_ratio_median`` / ``_max`` (runs with a
    ratio), ``mode_changes_median`` / ``_max`` per run, ``loops_total``,
    ``guided_episodes_total`` and ``guided_violations`` (runs with more GUIDED episodes than
    groups). Figures with no data are None.
    """
    verdicts = [v if isinstance(v, FlightVerdict) else FlightVerdict.from_json(v) for v in runs]
    clearances = [v.min_clearance_m for v in verdicts if math.isfinite(v.min_clearance_m)]
    ratios = [v.length_ratio for v in verdicts if v.length_ratio is not None]
    modes = [v.mode_changes for v in verdicts]
    return {
        "runs": len(verdicts),
        "reached": sum(v.reached_goal for v in verdicts),
        "collided": sum(v.collided for v in verdicts),
        "min_clearance_min_m": _round(min(clearances)) if clearances else None,
        "min_clearance_median_m": _round(statistics.median(clearances)) if clearances else None,
        "length_ratio_median": _round(statistics.median(ratios), 4) if ratios else None,
        "length_ratio_max": _round(max(ratios), 4) if ratios else None,
        "mode_changes_median": _round(statistics.median(modes), 1) if modes else None,
        "mode_changes_max": max(modes) if modes else None,
        "loops_total": sum(v.loops for v in verdicts),
        "guided_episodes_total": sum(v.guided_episodes for v in verdicts),
        "guided_violations": sum(v.guided_violation for v in verdicts),
    }
