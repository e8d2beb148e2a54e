"""ArduPilot's own ArduPlane SITL, driven as an operator would before the service attaches.

Used by ``gcs-guidance sim --autopilot arduplane`` (and ``eval``) and by the tests against
ArduPlane (``tests/arduplane``): one implementation of starting the binary, preparing the
flight and watching it.

:class:`ArduPlane` starts the binary in an empty directory on a free instance ``-I N`` (TCP
5760 + 10 N is SERIAL0, which this module takes; 5762 + 10 N is SERIAL1, for the service;
5763 + 10 N is SERIAL2), with ``--home`` at a scenario's origin (for one vehicle of several
on one router: on the instance asked for, when free, and with its own ``--sysid``).
:meth:`ArduPlane.fly_mission` waits for the pre-arm checks, uploads the mission
:func:`scenario_mission` builds, arms and switches to AUTO. From then on a reader thread
records everything ArduPlane sends on SERIAL0 to ``harness.tlog`` (judged with
``gcs_guidance.evaluation.judge``) and keeps the latest state for callers to wait on.

Every wait is on a condition of the vehicle's own telemetry (its mode, mission item, boot
time), bounded by a generous wall-clock timeout that only turns a hang into a failure: a
slow or loaded machine makes a flight slower, never wrong.

ArduPlane behaviour this relies on (seen on the SITL binary built from ArduPilot upstream
commit 90700977c5):

- a mission uploaded before the pre-arm checks pass is refused (MISSION_ACK
  MAV_MISSION_NO_SPACE) and AUTO then falls back to RTL: upload only once SYS_STATUS
  reports MAV_SYS_STATUS_PREARM_CHECK healthy (about 20-25 s of simulated time);
- at the end of the mission it switches to RTL by itself.

This is shell code: it runs a process, owns sockets (through pymavlink's ``mavutil``, which
does its own I/O) and a reader thread.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import socket
import struct
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.errors import GuidanceError
from virtual_obstacles.scenario import Scenario

if TYPE_CHECKING:
    from gcs_guidance.evaluation.judge import FlightVerdict, VehicleTrack

#: The environment variable naming the ArduPlane SITL binary (``--arduplane`` wins).
ENV_ARDUPLANE = "GCS_ARDUPLANE"

#: ArduPlane custom modes (ArduPlane/mode.h).
MODE_AUTO, MODE_RTL, MODE_GUIDED, MODE_FBWA = 10, 11, 15, 5

#: Instances tried for ``-I N`` (ports 5760 + 10 N ...): away from 0, which a developer's
#: own ``sim_vehicle.py`` uses, and from the SITL stub's test ports.
INSTANCES = range(20, 120)

HARNESS_SYSID = 250  # not 255: the service is the vehicle's GCS (SYSID_MYGCS)
_TIMESTAMP = struct.Struct(">Q")

#: Messages the waits look at (the rest only go to the tlog).
_INBOX_TYPES = frozenset(
    {"COMMAND_ACK", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK", "PARAM_VALUE"}
)

#: WP_RADIUS (m) given to ArduPlane, as the stub's: the goal is passed close enough for
#: the judge's 30 m acceptance circle.
WP_RADIUS_M = 15.0


class ArduPlaneError(GuidanceError):
    """ArduPlane SITL could not be found, started or prepared for the flight."""


def find_arduplane(given: str | os.PathLike[str] | None) -> Path:
    """The ArduPlane SITL binary: ``given`` (``--arduplane PATH``), else ``$GCS_ARDUPLANE``;
    ArduPlaneError naming what was tried and how to get one when neither is a usable
    binary with ``plane.parm`` beside it."""
    how = (
        "build one with `./waf configure --board sitl && ./waf plane` in an ArduPilot"
        " checkout (it is build/sitl/bin/arduplane; plane.parm is"
        " Tools/autotest/models/plane.parm, copy it beside the binary) and pass"
        f" --arduplane PATH or set {ENV_ARDUPLANE}"
    )
    if given is not None and str(given):
        path, source = Path(given), "--arduplane"
    elif os.environ.get(ENV_ARDUPLANE):
        path, source = Path(os.environ[ENV_ARDUPLANE]), ENV_ARDUPLANE
    else:
        raise ArduPlaneError(f"no ArduPlane SITL binary given: {how}")
    path = path.expanduser().resolve()
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise ArduPlaneError(f"{source}: no executable ArduPlane SITL binary at {path}: {how}")
    if not (path.parent / "plane.parm").is_file():
        raise ArduPlaneError(
            f"{source}: no plane.parm (ArduPilot's Tools/autotest/models/plane.parm) beside {path}"
        )
    return path


def scenario_params(scenario: Scenario) -> dict[str, float]:
    """ArduPlane parameters for flying ``scenario``: its airspeed, the stub's WP_RADIUS."""
    return {"AIRSPEED_CRUISE": scenario.vehicle.airspeed_mps, "WP_RADIUS": WP_RADIUS_M}


def _mavutil() -> Any:
    """pymavlink's ``mavutil``, imported only when a harness connects: importing it loads the
    dialect named by $MAVLINK_DIALECT, which it sets process-wide to ``all`` when unset (a
    dialect the Docker image leaves out, and one this module never speaks)."""
    os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")
    from pymavlink import mavutil

    return mavutil


@contextlib.contextmanager
def _mavlink2() -> Iterator[None]:
    """mavutil picks MAVLink 1 or 2 from $MAVLINK20 when a connection is made; this link
    speaks 2 (chunked STATUSTEXT, mission_type), without changing the choice for others."""
    old = os.environ.get("MAVLINK20")
    os.environ["MAVLINK20"] = "1"
    try:
        yield
    finally:
        if old is None:
            del os.environ["MAVLINK20"]
        else:
            os.environ["MAVLINK20"] = old
        _mavutil().set_dialect("ardupilotmega")


def _port_free(port: int) -> bool:
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    # ArduPilot's SITL binds all interfaces: the port must be free there too.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


#: Instances handed out by this process and not yet released: two flights started at
#: once (``eval --jobs``) in one process must not both find the same ports free.
_taken: set[int] = set()
_taken_lock = threading.Lock()


def _instance_free(n: int) -> bool:
    return n not in _taken and all(_port_free(5760 + 10 * n + d) for d in (0, 2, 3))


def free_instance(preferred: int | None = None) -> int:
    """An instance number whose three MAVLink ports are free now: ``preferred`` if it is,
    else one of :data:`INSTANCES` (first from a pid offset, so two processes on one machine
    rarely try the same one)."""
    span = len(INSTANCES)
    first = os.getpid() % span
    with _taken_lock:
        if preferred is not None and _instance_free(preferred):
            _taken.add(preferred)
            return preferred
        for k in range(span):
            n = INSTANCES[(first + k) % span]
            if _instance_free(n):
                _taken.add(n)
                return n
    raise ArduPlaneError("no free ArduPilot SITL instance (ports 5760 + 10 N)")


def bearing_deg(north_m: float, east_m: float) -> float:
    return math.degrees(math.atan2(east_m, north_m)) % 360.0


#: Length (m) of the lead-in: the first leg extended backwards from the scenario's start.
LEAD_IN_M = 250.0

#: Mission items before the scenario's own: 0 home, 1 NAV_TAKEOFF, 2 the lead-in point.
START_SEQ = 3


def scenario_mission(
    scenario: Scenario,
    takeoff_pitch_deg: float = 15.0,
    lead_in_m: float = LEAD_IN_M,
    *,
    target_system: int = 1,
) -> list[Any]:
    """The mission of a scenario for ArduPlane: item 0 home (the origin), NAV_TAKEOFF to the
    scenario's altitude, then NAV_WAYPOINTs along the scenario's legs (altitudes above home,
    MAV_FRAME_GLOBAL_RELATIVE_ALT): a lead-in point ``lead_in_m`` before the start on the
    first leg's line, the start (item :data:`START_SEQ`), then the scenario's waypoints.

    The lead-in is there because the stub starts the vehicle at the start point, airborne,
    on the first leg's heading: ArduPlane, coming from its take-off, must turn round
    somewhere, and it turns at the lead-in, settling on the leg before the start.

    The items are addressed to ``target_system`` (ArduPilot ignores a mission item
    addressed to another system id).
    """
    origin = scenario.origin

    def item(
        seq: int,
        command: int,
        frame: int,
        ned: tuple[float, float, float] | None,
        alt_m: float,
        p1: float = 0.0,
    ) -> Any:
        lat = lon = 0
        if ned is not None:
            la, lo, _ = origin.ned_to_geodetic(*ned)
            lat, lon = round(la * 1e7), round(lo * 1e7)
        return mav.MAVLink_mission_item_int_message(
            target_system, 1, seq, frame, command, 0, 1, p1, 0.0, 0.0, 0.0, lat, lon, alt_m,
            mav.MAV_MISSION_TYPE_MISSION,
        )  # fmt: skip

    rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
    start = tuple(float(v) for v in scenario.vehicle.start_ned)
    items = [
        item(0, mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL, (0.0, 0.0, 0.0), origin.alt_m),
        item(1, mav.MAV_CMD_NAV_TAKEOFF, rel, None, -start[2], takeoff_pitch_deg),
    ]
    first = tuple(float(v) for v in scenario.waypoints_ned[0])
    leg_n, leg_e = first[0] - start[0], first[1] - start[1]
    leg_m = math.hypot(leg_n, leg_e)
    lead_in = (
        start[0] - lead_in_m * leg_n / leg_m,
        start[1] - lead_in_m * leg_e / leg_m,
        start[2],
    )
    for ned in [lead_in, start, *scenario.waypoints_ned]:
        n, e, d = (float(v) for v in ned)
        items.append(item(len(items), mav.MAV_CMD_NAV_WAYPOINT, rel, (n, e, d), -d))
    return items


def passed_start(scenario: Scenario, north_m: float, east_m: float) -> bool:
    """Whether a point (NED north, east) lies past the scenario's start on its first leg:
    across the line through the start square to the leg, within :data:`LEAD_IN_M` of the
    leg's own line (the take-off circuit can cross that line far out to the side)."""
    start = scenario.vehicle.start_ned
    first = scenario.waypoints_ned[0]
    leg_n, leg_e = first[0] - start[0], first[1] - start[1]
    leg_m = math.hypot(leg_n, leg_e)
    if leg_m < 1e-9:
        return False
    dn, de = north_m - start[0], east_m - start[1]
    along = (dn * leg_n + de * leg_e) / leg_m
    across = abs(dn * leg_e - de * leg_n) / leg_m
    return along >= 0.0 and across <= LEAD_IN_M


#: Ground distance (m) of the take-off run and climb-out, checked clear of obstacles ...
TAKEOFF_RUN_M = 400.0
#: ... by this much (m), or the clearest heading is taken.
TAKEOFF_CLEARANCE_M = 30.0


def takeoff_heading_deg(scenario: Scenario, step_deg: float = 10.0) -> float:
    """The runway heading (deg): toward the lead-in point if the first ``TAKEOFF_RUN_M`` of
    that line keep ``TAKEOFF_CLEARANCE_M`` from every obstacle, else the nearest heading
    that does (else the clearest one). ArduPlane takes off straight along its initial
    heading, with nobody avoiding yet, and a generated field may have obstacles behind its
    start, where the lead-in goes."""
    import numpy as np

    origin = scenario.origin
    lead_in = scenario_mission(scenario)[2]
    lead_n, lead_e, _ = origin.geodetic_to_ned(lead_in.x * 1e-7, lead_in.y * 1e-7, 0.0)
    toward = bearing_deg(lead_n, lead_e)
    dist_m = np.linspace(0.0, TAKEOFF_RUN_M, 41)

    def clearance_m(heading_deg: float) -> float:
        h = math.radians(heading_deg)
        pts = np.column_stack([dist_m * math.cos(h), dist_m * math.sin(h)])
        return float(scenario.world.horizontal_clearances_m(pts).min())

    offsets = [0.0]
    k = step_deg
    while k <= 180.0:
        offsets += [k, -k]
        k += step_deg
    candidates = [(toward + d) % 360.0 for d in offsets]
    for heading in candidates:
        if clearance_m(heading) >= TAKEOFF_CLEARANCE_M:
            return heading
    return max(candidates, key=clearance_m)


@dataclass
class PlaneView:
    """The harness's view of its ArduPlane (the service's is ``protocol.vehicle.VehicleView``):
    what ArduPlane last said on SERIAL0 (vehicle time in seconds, NED of the scenario)."""

    time_boot_s: float = 0.0
    mode: int | None = None
    armed: bool = False
    mission_seq: int | None = None
    prearm_ok: bool = False
    reached: set[int] = field(default_factory=set)
    #: Vehicle time (s) of the first MISSION_ITEM_REACHED of each item.
    reached_at: dict[int, float] = field(default_factory=dict)
    modes: list[tuple[float, int]] = field(default_factory=list)
    #: (vehicle s, seq) at each change of MISSION_CURRENT.
    seqs: list[tuple[float, int]] = field(default_factory=list)
    texts: deque[str] = field(default_factory=lambda: deque(maxlen=40))
    positions: int = 0
    #: The latest GLOBAL_POSITION_INT in the scenario's NED frame (m), None before one.
    pos_ned: tuple[float, float, float] | None = None
    #: (wall s, vehicle s) of recent GLOBAL_POSITION_INTs: what time ArduPlane was at when.
    clock: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=600))
    #: Vehicle time (s) of the first position past the scenario's start (``passed_start``),
    #: in whatever mode: in GUIDED ArduPlane reports no item reached.
    crossed_start_s: float | None = None

    def vehicle_time_at(self, wall_s: float) -> float | None:
        """ArduPlane's time at wall time ``wall_s`` (interpolated; None outside the record)."""
        pts = self.clock
        if not pts or wall_s < pts[0][0]:
            return None
        prev = pts[0]
        for w, t in pts:
            if w >= wall_s:
                if w == prev[0]:
                    return t
                return prev[1] + (t - prev[1]) * (wall_s - prev[0]) / (w - prev[0])
            prev = (w, t)
        return None if wall_s - prev[0] > 1.0 else prev[1]

    def seq_since_s(self, seq: int) -> float | None:
        """Vehicle time at which the current mission item first became ``seq`` or later."""
        return next((t for t, s in self.seqs if s >= seq), None)


class ArduPlane:
    """One ArduPlane SITL process and this module's link to it (SERIAL0).

    ``instance``: the ``-I N`` wanted, if its ports are free (else a free one, as without
    it); ``sysid``: the vehicle's MAVLink system id (``--sysid``, which sets the parameter
    MAV_SYSID, called SYSID_THISMAV before ArduPilot 4.7), for several vehicles behind one
    router.
    """

    def __init__(
        self,
        binary: Path,
        workdir: Path,
        scenario: Scenario,
        *,
        speedup: float = 5.0,
        params: dict[str, float] | None = None,
        instance: int | None = None,
        sysid: int = 1,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ArduPlaneError(f"a MAVLink system id is 1-255, got {sysid}")
        self.binary = binary
        self.workdir = workdir
        self.scenario = scenario
        self.speedup = speedup
        self.params = dict(params or {})
        self.sysid = sysid
        self._wanted_instance = instance
        self.instance = -1
        self.proc: subprocess.Popen[bytes] | None = None
        self.link: Any = None
        self.view = PlaneView()
        self.tlog_path = workdir / "harness.tlog"
        self._lock = threading.Condition()
        self._inbox: deque[Any] = deque(maxlen=500)
        self._stop = threading.Event()
        self._reader: threading.Thread | None = None
        self._tlog: Any = None
        self._send_lock = threading.Lock()

    # -- ports -------------------------------------------------------------------------------
    @property
    def service_port(self) -> int:
        """SERIAL1: where ``gcs-guidance run --connect tcp:127.0.0.1:PORT`` attaches."""
        return 5762 + 10 * self.instance

    @property
    def spare_port(self) -> int:
        """SERIAL2 (for a second ground station, e.g. MAVProxy)."""
        return 5763 + 10 * self.instance

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> None:
        """Start the binary and connect to SERIAL0 (ArduPlane waits for that connection)."""
        origin = self.scenario.origin
        heading = takeoff_heading_deg(self.scenario)
        self.workdir.mkdir(parents=True, exist_ok=True)
        extra = self.workdir / "extra.parm"
        extra.write_text("".join(f"{k} {v:g}\n" for k, v in sorted(self.params.items())))
        defaults = self.binary.parent / "plane.parm"
        self.instance = free_instance(self._wanted_instance)
        sysid_args = [] if self.sysid == 1 else ["--sysid", str(self.sysid)]
        try:
            self.proc = subprocess.Popen(
                [
                    str(self.binary),
                    "--model", "plane",
                    "--speedup", f"{self.speedup:g}",
                    "--defaults", f"{defaults},{extra}",
                    "--sim-address=127.0.0.1",
                    f"-I{self.instance}",
                    "-w",
                    "--home", f"{origin.lat_deg},{origin.lon_deg},{origin.alt_m},{heading:.1f}",
                    *sysid_args,
                ],
                cwd=self.workdir,
                stdout=(self.workdir / "arduplane.out").open("wb"),
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group: a ^C does not reach it
            )  # fmt: skip
        except OSError as err:
            raise ArduPlaneError(f"cannot start {self.binary}: {err}") from err
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise ArduPlaneError(f"arduplane exited ({self.proc.returncode}): {self._out()}")
            try:
                # mavutil prints each refused attempt ("Connection refused sleeping").
                with _mavlink2(), contextlib.redirect_stdout(io.StringIO()):
                    self.link = _mavutil().mavlink_connection(
                        f"tcp:127.0.0.1:{5760 + 10 * self.instance}",
                        source_system=HARNESS_SYSID,
                        source_component=mav.MAV_COMP_ID_MISSIONPLANNER,
                        dialect="ardupilotmega",
                        autoreconnect=False,
                    )
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self._tlog = self.tlog_path.open("wb")
        self._reader = threading.Thread(
            target=self._read_loop, name="arduplane-reader", daemon=True
        )
        self._reader.start()
        self.wait_for(lambda v: v.mode is not None, timeout_s, "a first HEARTBEAT")
        # This link's streams only (ArduPilot keeps rates per channel): position for the
        # judge, SYS_STATUS for the pre-arm flag, the mission item.
        for msg_id, hz in (
            (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
            (mav.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
            (mav.MAVLINK_MSG_ID_MISSION_CURRENT, 2.0),
        ):
            self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def close(self) -> None:
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=10.0)
        if self.link is not None:
            with contextlib.suppress(Exception):
                self.link.close()
        if self._tlog is not None:
            self._tlog.close()
        proc = self.proc
        if proc is not None and proc.poll() is None:
            # The SITL ignores SIGTERM while it runs: ask, then make sure.
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10.0)
        with _taken_lock:
            _taken.discard(self.instance)

    def __enter__(self) -> ArduPlane:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _out(self) -> str:
        with contextlib.suppress(OSError):
            return (self.workdir / "arduplane.out").read_text(errors="replace")[-2000:]
        return ""

    # -- receiving ---------------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.link.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(0.05)
                continue
            if msg is None or msg.get_type() == "BAD_DATA":
                continue
            self._tlog.write(_TIMESTAMP.pack(int(time.time() * 1e6)) + bytes(msg.get_msgbuf()))
            if msg.get_srcSystem() != self.sysid:
                continue
            with self._lock:
                self._update(msg)
                self._lock.notify_all()

    def _update(self, msg: Any) -> None:
        v = self.view
        kind = msg.get_type()
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            v.time_boot_s = max(v.time_boot_s, boot_ms / 1000.0)
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            mode = int(msg.custom_mode)
            if mode != v.mode:
                v.modes.append((v.time_boot_s, mode))
            v.mode = mode
            v.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "SYS_STATUS":
            bit = mav.MAV_SYS_STATUS_PREARM_CHECK
            v.prearm_ok = bool(msg.onboard_control_sensors_health & bit)
        elif kind == "MISSION_CURRENT":
            seq = int(msg.seq)
            if seq != v.mission_seq:
                v.seqs.append((v.time_boot_s, seq))
            v.mission_seq = seq
        elif kind == "MISSION_ITEM_REACHED":
            v.reached.add(int(msg.seq))
            v.reached_at.setdefault(int(msg.seq), v.time_boot_s)
        elif kind == "STATUSTEXT":
            v.texts.append(msg.text)
        elif kind == "GLOBAL_POSITION_INT":
            v.positions += 1
            v.clock.append((time.time(), msg.time_boot_ms / 1000.0))
            v.pos_ned = self.scenario.origin.geodetic_to_ned(
                msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
            )
            if (
                v.crossed_start_s is None
                and v.mission_seq is not None
                and v.mission_seq >= START_SEQ  # heading for the start or on
                and passed_start(self.scenario, v.pos_ned[0], v.pos_ned[1])
            ):
                v.crossed_start_s = v.time_boot_s
        if kind in _INBOX_TYPES:
            self._inbox.append(msg)

    def snapshot(self) -> tuple[float, int | None, int | None, tuple[float, float, float] | None]:
        """(vehicle s, mode, mission item, NED position) as last heard, consistently."""
        with self._lock:
            v = self.view
            return v.time_boot_s, v.mode, v.mission_seq, v.pos_ned

    def wait_for(
        self, predicate: Callable[[PlaneView], bool], timeout_s: float, what: str
    ) -> PlaneView:
        """Block until ``predicate(view)`` holds; AssertionError after ``timeout_s`` (wall),
        or as soon as the process has exited."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not predicate(self.view):
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc is not None and self.proc.poll() is not None):
                    raise AssertionError(
                        f"ArduPlane: no {what} within {timeout_s:.0f} s (vehicle time"
                        f" {self.view.time_boot_s:.1f} s, mode {self.view.mode}, item"
                        f" {self.view.mission_seq}); last texts: {list(self.view.texts)[-8:]}"
                    )
                self._lock.wait(timeout=min(left, 0.5))
            return self.view

    def wait_vehicle_s(self, seconds: float, timeout_s: float) -> None:
        """Block for ``seconds`` of ArduPlane's own time."""
        until = self.view.time_boot_s + seconds
        self.wait_for(lambda v: v.time_boot_s >= until, timeout_s, f"{seconds} s of flight")

    def expect(self, predicate: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        """The next queued message matching ``predicate`` (removed from the queue)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                for msg in list(self._inbox):
                    if predicate(msg):
                        self._inbox.remove(msg)
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"ArduPlane: no {what} within {timeout_s:.0f} s; last texts:"
                        f" {list(self.view.texts)[-8:]}"
                    )
                self._lock.wait(timeout=min(left, 0.5))

    @contextlib.contextmanager
    def _fresh_inbox(self) -> Iterator[None]:
        with self._lock:
            self._inbox.clear()
        yield

    def vehicle_time_at(self, wall_s: float) -> float | None:
        with self._lock:
            return self.view.vehicle_time_at(wall_s)

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET (no PARAM_VALUE is waited for; ArduPilot applies it at once)."""
        with self._send_lock:
            self.link.mav.param_set_send(
                self.sysid, 1, name.encode(), float(value), mav.MAV_PARAM_TYPE_REAL32
            )

    def set_speedup(self, speedup: float) -> None:
        """SIM_SPEEDUP, which ArduPilot's SITL applies at once."""
        self.set_param("SIM_SPEEDUP", speedup)

    # -- commanding (the operator's part, before the service attaches) ------------------------
    def command(self, command: int, *params: float, timeout_s: float = 30.0) -> int:
        """COMMAND_LONG to the autopilot; its COMMAND_ACK result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        with self._fresh_inbox():
            with self._send_lock:
                self.link.mav.command_long_send(self.sysid, 1, command, 0, *p)
            ack = self.expect(
                lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                timeout_s,
                f"COMMAND_ACK for {command}",
            )
        return int(ack.result)

    def set_mode(self, mode: int) -> int:
        """MAV_CMD_DO_SET_MODE to ArduPlane custom mode ``mode`` (as a pilot's switch
        would); the COMMAND_ACK result."""
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)

    def upload_mission(self, items: list[Any], timeout_s: float = 60.0) -> None:
        with self._fresh_inbox():
            with self._send_lock:
                self.link.mav.mission_count_send(
                    self.sysid, 1, len(items), mav.MAV_MISSION_TYPE_MISSION
                )
            while True:
                msg = self.expect(
                    lambda m: (
                        m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK")
                    ),
                    timeout_s,
                    "mission upload answer",
                )
                if msg.get_type() == "MISSION_ACK":
                    if msg.type != mav.MAV_MISSION_ACCEPTED:
                        raise ArduPlaneError(f"mission refused: MISSION_ACK type {msg.type}")
                    return
                with self._send_lock:
                    self.link.mav.send(items[msg.seq])

    def fly_mission(self, timeout_s: float = 180.0) -> None:
        """Pre-arm checks, the scenario's mission, armed, AUTO: ArduPlane takes off."""
        self.wait_for(lambda v: v.prearm_ok, timeout_s, "pre-arm checks passed")
        self.upload_mission(scenario_mission(self.scenario, target_system=self.sysid))
        deadline = time.monotonic() + timeout_s
        while self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) != mav.MAV_RESULT_ACCEPTED:
            if time.monotonic() > deadline:
                raise ArduPlaneError(f"ArduPlane refuses to arm: {list(self.view.texts)[-8:]}")
            self.wait_vehicle_s(1.0, timeout_s)
        result = self.set_mode(MODE_AUTO)
        if result != mav.MAV_RESULT_ACCEPTED:
            raise ArduPlaneError(f"ArduPlane refuses AUTO: MAV_RESULT {result}")
        self.wait_for(lambda v: v.mode == MODE_AUTO and v.armed, timeout_s, "AUTO, armed")

    @property
    def start_seq(self) -> int:
        """The mission item of the scenario's start point."""
        return START_SEQ

    @property
    def last_seq(self) -> int:
        """The mission's last item (the scenario's goal)."""
        return self.start_seq + len(self.scenario.waypoints_ned)

    @property
    def past_start_s(self) -> float | None:
        """Vehicle time at which ArduPlane passed the scenario's start (heading for its first
        waypoint): where the stub's flights begin, and where a flight is judged from."""
        with self._lock:
            # MISSION_ITEM_REACHED comes at once; MISSION_CURRENT only at its stream rate.
            # And where it passed the start in GUIDED (the service avoiding already), when
            # neither comes until AUTO has it fly the mission's items again.
            times = [
                self.view.reached_at.get(self.start_seq),
                self.view.seq_since_s(self.start_seq + 1),
                self.view.crossed_start_s,
            ]
            known = [t for t in times if t is not None]
            return min(known) if known else None

    def track(self, since_s: float | None = None) -> VehicleTrack:
        """ArduPlane's own GLOBAL_POSITION_INT so far, from ``since_s`` (vehicle s) on, by
        default from the switch to AUTO (before its GPS fix the position is a placeholder
        far away; the ground roll is not judged)."""
        from gcs_guidance.evaluation.judge import read_tlog_track

        self._tlog.flush()
        full = read_tlog_track(self.tlog_path, self.scenario.origin, vehicle_sysid=self.sysid)
        if since_s is None:
            since_s = next(t for t, m in full.modes if m == "AUTO")
        return trim_track(full, since_s)

    def verdict(self, since_s: float | None = None) -> FlightVerdict:
        """The judge's verdict on the flight so far, against the scenario's true solids."""
        from gcs_guidance.evaluation.judge import judge_flight

        sc = self.scenario
        return judge_flight(
            self.track(since_s),
            sc.world,
            [(n, e) for n, e, _ in sc.waypoints_ned],
            sc.vehicle.start_ned[:2],
        )


def trim_track(track: VehicleTrack, since_s: float) -> VehicleTrack:
    """``track`` from vehicle time ``since_s`` on (the mode in force then included)."""
    from gcs_guidance.evaluation.judge import VehicleTrack

    keep = track.time_s >= since_s
    before = [(t, m) for t, m in track.modes if t < since_s]
    modes = [(since_s, before[-1][1])] if before else []
    modes += [(t, m) for t, m in track.modes if t >= since_s]
    return VehicleTrack(
        track.time_s[keep],
        track.pos_ned[keep],
        track.vel_ne_mps[keep],
        modes=tuple(modes),
        vehicle_sysid=track.vehicle_sysid,
    )


class Pacer:
    """Keeps ArduPlane no faster than the service can follow, the way lockstep does for the
    stub: ArduPlane's SITL runs on its own clock (``SIM_SPEEDUP``), and a service starved
    of CPU would otherwise fly on telemetry seconds old, and the flight would show the
    machine, not the guidance.

    :meth:`observe` takes the latest vehicle time the service has handled (``handled_s``)
    and the wall time it said so (``wall_s``); ArduPlane's own record says where it was at
    that wall time, so the service's lag is measured in vehicle seconds. Above
    ``max_lag_s`` the speedup is halved; below a third of it, it grows by 20 %, up to
    ``max_speedup`` (which a caller lowers near the obstacles, where planning costs most);
    at most once per ``adjust_every_s`` wall seconds, so a change shows in the lag before
    the next. Nothing here is a timing window: a slow machine makes the flight take longer,
    the flight itself stays the same.

    Use it as a context manager with ``status_file`` (``run --status-file``, a separate
    service process) to poll that file from a thread, or call :meth:`observe` yourself.
    """

    def __init__(
        self,
        ap: ArduPlane,
        status_file: Path | None,
        max_speedup: float,
        *,
        min_speedup: float = 0.25,
        max_lag_s: float = 0.5,
        adjust_every_s: float = 0.9,
    ) -> None:
        self.ap = ap
        self.status_file = status_file
        self.max_speedup = max_speedup
        self.min_speedup = min_speedup
        self.max_lag_s = max_lag_s
        self.adjust_every_s = adjust_every_s
        self.speedup = ap.speedup
        #: (vehicle s, lag s, speedup) at each observation.
        self.history: list[tuple[float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="arduplane-pacer", daemon=True)
        self._seen_wall_s = 0.0
        self._adjusted_wall_s = -math.inf

    def __enter__(self) -> Pacer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)

    @property
    def max_lag_seen_s(self) -> float:
        return max((lag for _, lag, _ in self.history), default=0.0)

    @property
    def speedup_range(self) -> tuple[float, float]:
        speeds = [s for _, _, s in self.history] or [self.speedup]
        return min(speeds), max(speeds)

    def cap(self, max_speedup: float) -> None:
        """Lower (or raise) the ceiling; a lower one applies at once."""
        self.max_speedup = max_speedup
        if self.speedup > max_speedup:
            self._set(max_speedup)

    def _set(self, speedup: float) -> None:
        speedup = min(max(speedup, self.min_speedup), self.max_speedup)
        if speedup != self.speedup:
            self.speedup = speedup
            self.ap.set_speedup(speedup)

    def observe(self, wall_s: float, handled_s: float) -> float | None:
        """One report from the service; the lag (vehicle s) it shows, None if unknown."""
        if wall_s <= self._seen_wall_s:
            return None
        self._seen_wall_s = wall_s
        vehicle_s = self.ap.vehicle_time_at(wall_s)
        if vehicle_s is None:
            return None
        lag_s = max(0.0, vehicle_s - handled_s)
        self.history.append((vehicle_s, lag_s, self.speedup))
        if wall_s - self._adjusted_wall_s >= self.adjust_every_s:
            if lag_s > self.max_lag_s:
                self._adjusted_wall_s = wall_s
                self._set(self.speedup * 0.5)
            elif lag_s < self.max_lag_s / 3.0:
                self._adjusted_wall_s = wall_s
                self._set(self.speedup * 1.2)
        return lag_s

    def _run(self) -> None:
        if self.status_file is None:
            return
        while not self._stop.wait(0.1):
            try:
                status = json.loads(self.status_file.read_text())
            except (OSError, ValueError):
                continue
            wall_s, handled_s = status.get("wall_s"), status.get("time_boot_s")
            if handled_s is not None and wall_s is not None:
                self.observe(float(wall_s), float(handled_s))
