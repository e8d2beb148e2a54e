"""Fuzz targets: every place outside input enters, each as ``target(data: bytes) -> None``.

A target returns normally when the input was accepted or rejected the way the package
promises (its own error type, a counted drop, a rejection event); anything else raises
(``Finding`` for a broken invariant, or the unexpected exception itself). The targets drive
the sans-I/O objects directly (no sockets), so they run thousands of inputs a second; the
same functions serve the CI tests (``tests/fuzz/test_fuzz.py``, hypothesis) and the budgeted
coverage-guided run (``scripts/fuzz.py``, atheris).

Targets (``TARGETS``):

- ``vehicle_state``: bytes -> ``MavCodec`` -> ``VehicleView`` and its plausibility
  filter, fresh per input. Checked: nothing raises; the state only ever holds finite values
  within the filter's ranges (an implausible sample is dropped, never believed).
- ``service_mavlink``: bytes -> ``MavCodec`` -> ``GuidanceService._on_message`` (vehicle
  view with its plausibility filter, link health, mission download, pending commands,
  stream negotiation, engine frames) plus the service's timer pass. Well-framed messages
  built from the input, corrupted ones and raw noise. Checked: nothing raises; every
  attitude command is finite; at most ``ModeRequestLimiter``'s 10 mode requests in any 10 s
  of service time. The service is rebuilt every ``SERVICE_RECYCLE`` inputs (building one
  takes ~15 ms), so a finding may depend on the inputs before it: the report says which.
- ``sitl_mavlink``: bytes -> ``LinkCodec`` -> ``VehicleProtocol.handle`` -> the autopilot
  stepped. Checked: nothing raises, every answer packs (it would be sent), the flight
  model's state stays finite.
- ``mqtt_payloads``: injection and control payloads through ``MqttBridge._handle_safely``
  (the bridge's boundary) on each topic. Checked: every message is answered with an
  applied/rejected event, never an internal error; the world stays within the documented
  bounds (``MAX_OBSTACLES``, finite centres within ``MAX_CENTER_M``, sizes in range).
- ``scenario_toml``: ``parse_scenario`` on mutated shipped scenarios and on noise: a
  ``Scenario`` or ``ScenarioError``; an accepted one writes back (``scenario_to_toml``) to
  text that parses again, and builds its camera.
- ``config_toml``: ``load_config`` on mutated service TOML: a ``FileConfig`` or
  ``ConfigError``; an accepted one builds an engine.
"""

from __future__ import annotations

import logging
import math
import tempfile
from collections import deque
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

from gcs_guidance.core.engine import AvoidanceEngine, EngineConfig
from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.errors import ConfigError
from gcs_guidance.protocol.codec import MavCodec
from gcs_guidance.protocol.codec import mavlink as mav
from gcs_guidance.protocol.vehicle import VehicleView
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.config import load_config
from gcs_guidance.shell.mqtt import MqttBridge, MqttSettings
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from sitl.core.autopilot import Autopilot
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.vehicle import VehicleProtocol
from tests.fuzz import inputs
from tests.fuzz.inputs import Reader
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.errors import ScenarioError
from virtual_obstacles.scenario import Scenario, load_scenario, parse_scenario, scenario_to_toml
from virtual_obstacles.solids import MAX_CENTER_M, MAX_OBSTACLES, MAX_SIZE_M, MIN_SIZE_M, Box

Target = Callable[[bytes], None]

#: Inputs one ``GuidanceService`` serves before a fresh one is built.
SERVICE_RECYCLE = 200
#: Mode requests the service may send in any 10 s of its clock (``ModeRequestLimiter``).
MAX_MODE_REQUESTS_PER_10S = 10

# Quiet: a hostile input logs warnings by design; a logged *exception* is a finding (below).
for _name in ("gcs_guidance", "sitl", "virtual_obstacles"):
    logging.getLogger(_name).setLevel(logging.ERROR)


class Finding(AssertionError):
    """A target's invariant broke for this input."""


class _ErrorLog(logging.Handler):
    """Collects records logged with a traceback (``log.exception``): the service's own
    catch-alls log that way, so a swallowed crash still surfaces as a finding."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            self.records.append(record)


_ERRORS = _ErrorLog()
logging.getLogger().addHandler(_ERRORS)


def _check_logged_errors() -> None:
    if _ERRORS.records:
        rec = _ERRORS.records[0]
        _ERRORS.records.clear()
        exc = rec.exc_info[1] if rec.exc_info else None
        raise Finding(f"swallowed exception logged: {rec.getMessage()}: {exc!r}") from exc


@cache
def _scenario(name: str) -> Scenario:
    return load_scenario(name)


# -- the service's MAVLink receive path -------------------------------------------------------


class _Wire:
    """Stands in for the service's link: records what it sends (decoded) and when."""

    def __init__(self, clock: VirtualClock) -> None:
        self.clock = clock
        self.parser = MavCodec(1, 1)
        self.mode_requests: deque[float] = deque()
        self.sent = 0
        self._recent: list[Any] = []

    def send(self, data: bytes) -> None:
        for msg in self.parser.feed(data):
            self.sent += 1
            self._check(msg)
            if len(self._recent) < 100:
                self._recent.append(msg)

    def take(self) -> list[Any]:
        out, self._recent = self._recent, []
        return out

    def _check(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            values = [*msg.q, msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate]
            if not all(math.isfinite(v) for v in values):
                raise Finding(f"non-finite attitude command sent: {msg}")
        is_mode = kind == "SET_MODE" or (
            kind in ("COMMAND_LONG", "COMMAND_INT") and msg.command == mav.MAV_CMD_DO_SET_MODE
        )
        if is_mode:
            now = self.clock.now()
            q = self.mode_requests
            q.append(now)
            while q and now - q[0] >= 10.0:
                q.popleft()
            # A request's retries (by PendingCommands) are not new requests: allow 3 each.
            if len(q) > 3 * MAX_MODE_REQUESTS_PER_10S:
                raise Finding(f"{len(q)} mode packets within 10 s of service time")


class _ServiceHarness:
    def __init__(self) -> None:
        self.clock = VirtualClock()
        self.service = GuidanceService(
            ServiceConfig(connect="udpin:127.0.0.1:14550", scenario=_scenario("flight-test")),
            clock=self.clock,
        )
        self.wire = _Wire(self.clock)
        self.service._link = self.wire  # type: ignore[assignment]
        self.vehicle = mav.MAVLink(None, 1, 1)
        self.other = mav.MAVLink(None, 2, 1)
        self.boot_ms = 1000
        self.inputs = 0
        self.next_status = 0.0
        self.nominal: dict[str, dict[str, Any]] = {}
        self._fly_in()

    def _at(self, north_m: float, east_m: float) -> None:
        """Nominal telemetry: flying east at 13 m/s at ``(north_m, east_m)``, 25 m up."""
        origin = self.service.origin
        lat, lon, alt = origin.ned_to_geodetic(north_m, east_m, -25.0)
        self.nominal = {
            "GLOBAL_POSITION_INT": {"lat": round(lat * 1e7), "lon": round(lon * 1e7),
                                    "alt": round(alt * 1e3)},
            "LOCAL_POSITION_NED": {"x": north_m, "y": east_m},
        }  # fmt: skip

    def _send_nominal(self, name: str, **fields: Any) -> None:
        msg = inputs.mavlink_message(Reader(b""), (name,), self.nominal)
        for key, value in fields.items():
            setattr(msg, key, value)
        if hasattr(msg, "time_boot_ms"):
            msg.time_boot_ms = self.boot_ms
        self.feed(bytes(msg.pack(self.vehicle)))

    def _fly_in(self) -> None:
        """Before any fuzzed input: a vehicle in AUTO with its mission downloaded, 150 m
        short of the flight-test boxes, so fuzzed telemetry reaches an engine that plans."""
        east = -160.0
        for _ in range(25):
            self._at(-100.0, east)
            self._send_nominal("HEARTBEAT")
            for name in ("GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD"):
                self._send_nominal(name)
            self._answer_mission()
            self.clock.advance_to(self.clock.now() + 0.1)
            self.boot_ms += 100
            east += 1.3
            self.poll()

    def _answer_mission(self) -> None:
        wps = [(-100.0, -300.0), (-100.0, 300.0), (-100.0, 600.0)]
        origin = self.service.origin
        for req in self.wire.take():
            kind = req.get_type()
            if kind == "MISSION_REQUEST_LIST":
                self._send_nominal("MISSION_COUNT", count=len(wps))
            elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and req.seq < len(wps):
                wp: tuple[float, float] = wps[req.seq]
                lat, lon, _ = origin.ned_to_geodetic(*wp, 0.0)
                self._send_nominal(
                    "MISSION_ITEM_INT", seq=req.seq, x=round(lat * 1e7), y=round(lon * 1e7)
                )

    def feed(self, data: bytes) -> None:
        svc = self.service
        for msg in svc.codec.feed(data):
            svc._on_message(msg)  # not _on_data: its catch-all would hide a crash

    def poll(self) -> None:
        self.next_status = self.service._poll_once(self.next_status)


_harness: list[_ServiceHarness] = []


def _service_harness() -> _ServiceHarness:
    if not _harness or _harness[0].inputs >= SERVICE_RECYCLE:
        _harness[:] = [_ServiceHarness()]
    h = _harness[0]
    h.inputs += 1
    return h


def service_mavlink(data: bytes) -> None:
    h = _service_harness()
    r = Reader(data)
    steps = 0
    while r.remaining and steps < 64:
        steps += 1
        kind = r.byte() % 16
        if kind == 0:
            h.feed(r.take(r.int_in(0, 300)))  # noise
        elif kind == 1:
            dt = r.choice((0.0, 0.02, 0.05, 0.1, 0.5, 1.0, 3.5, 11.0, 100.0))
            h.clock.advance_to(h.clock.now() + dt)
            h.boot_ms += int(dt * 1000)
            h.poll()
        else:
            msg = inputs.mavlink_message(r, inputs.VEHICLE_MESSAGES, h.nominal)
            if hasattr(msg, "time_boot_ms") and r.chance(85):
                msg.time_boot_ms = h.boot_ms & 0xFFFFFFFF  # a sane clock, mostly
            sender = h.vehicle if not r.chance(5) else h.other
            wire = inputs.pack(msg, sender)
            if wire is None:
                continue
            h.feed(inputs.corrupt(r, wire))
            h.boot_ms += 20
            h.clock.advance_to(h.clock.now() + 0.02)
    h.poll()
    _check_logged_errors()


def _check_state(st: Any) -> None:
    """What the vehicle view believes is something an airframe can report (finite, in range)."""
    if st is None:
        return
    checks = (
        # Angles arrive as float32: float32(pi) is a little over math.pi.
        (st.lat_deg, 90.0), (st.lon_deg, 180.0), (st.roll_rad, math.pi + 1e-6),
        (st.pitch_rad, math.pi / 2 + 1e-6), (st.yaw_rad, 2 * math.pi + 1e-6),
        (st.airspeed_mps, 150.0), (st.groundspeed_mps, 150.0),
    )  # fmt: skip
    for value, bound in checks:
        if value is not None and not (math.isfinite(value) and abs(value) <= bound):
            raise Finding(f"implausible value believed: {value} (bound {bound}) in {st}")
    for vec in (st.vel_ned_mps, st.pos_ned_m, st.body_rates_radps, st.local_vel_ned_mps):
        if vec is not None and not all(math.isfinite(v) for v in vec):
            raise Finding(f"non-finite vector believed: {vec}")
    if st.alt_amsl_m is not None and not -1000.0 <= st.alt_amsl_m <= 20000.0:
        raise Finding(f"implausible altitude believed: {st.alt_amsl_m}")


def vehicle_state(data: bytes) -> None:
    """bytes -> ``MavCodec`` -> ``VehicleView`` (fresh per input; no engine): fast, so
    the receive path up to the vehicle state gets the full budget."""
    codec = MavCodec(255, 190)
    view = VehicleView()
    vehicle = mav.MAVLink(None, 1, 1)
    r = Reader(data)
    now = 0.0
    boot_ms = 1000
    steps = 0
    while r.remaining and steps < 64:
        steps += 1
        kind = r.byte() % 16
        if kind == 0:
            chunk = r.take(r.int_in(0, 300))
        elif kind == 1:
            dt = r.choice((0.0, 0.02, 0.5, 3.5, 11.0, 1e6))
            now += dt
            boot_ms += int(dt * 1000)
            continue
        else:
            msg = inputs.mavlink_message(r, inputs.VEHICLE_MESSAGES)
            if hasattr(msg, "time_boot_ms") and r.chance(85):
                msg.time_boot_ms = boot_ms & 0xFFFFFFFF
            wire = inputs.pack(msg, vehicle)
            if wire is None:
                continue
            chunk = inputs.corrupt(r, wire)
            now += 0.02
            boot_ms += 20
        for msg in codec.feed(chunk):
            view.on_message(msg, now)
            _check_state(view.state)


# -- the SITL's receive path ----------------------------------------------------------------------


@cache
def _setup() -> Any:
    return load_setup("flight-test")


def _finite_model(ap: Autopilot) -> None:
    m = ap.model
    values = (m.north_m, m.east_m, m.up_m, m.heading_rad, m.roll_rad, m.airspeed_mps,
              m.vel_n_mps, m.vel_e_mps)  # fmt: skip
    if not all(math.isfinite(v) for v in values):
        raise Finding(f"flight model state not finite: {values}")


def sitl_mavlink(data: bytes) -> None:
    ap = Autopilot(_setup())
    proto = VehicleProtocol(ap)
    proto.add_link(0, 0.0)
    codec = LinkCodec(1, 1)
    out_codec = LinkCodec(1, 1)
    gcs = mav.MAVLink(None, 255, 190)
    r = Reader(data)
    steps = 0

    def answer(out: list[Any]) -> None:
        for _link, msg in out:
            out_codec.pack(msg)  # raises if the vehicle built a message it cannot send

    while r.remaining and steps < 64:
        steps += 1
        kind = r.byte() % 12
        if kind == 0:
            codec.parse(r.take(r.int_in(0, 300)), datagram=r.chance(50))
            continue
        if kind == 1:
            for _ in range(r.int_in(1, 100)):
                ap.step()
            answer(proto.poll(ap.time_s))
            _finite_model(ap)
            continue
        msg = inputs.mavlink_message(r, inputs.GCS_MESSAGES)
        wire = inputs.pack(msg, gcs)
        if wire is None:
            continue
        for parsed in codec.parse(inputs.corrupt(r, wire), datagram=r.chance(50)):
            answer(proto.handle(0, parsed, ap.time_s))
    for _ in range(5):
        ap.step()
    answer(proto.poll(ap.time_s))
    _finite_model(ap)


# -- MQTT payloads ------------------------------------------------------------------------------


class _BusHarness:
    def __init__(self) -> None:
        self.clock = VirtualClock()
        self.service = GuidanceService(
            ServiceConfig(connect="udpin:127.0.0.1:14550", scenario=_scenario("flight-test")),
            clock=self.clock,
        )
        self.events: list[dict[str, Any]] = []
        self.service.listeners.append(self._on_bus)
        self.bridge = MqttBridge(MqttSettings.from_url("mqtt://127.0.0.1", env={}), self.service)
        self.inputs = 0
        # A vehicle, so obstacles are checked against its position too.
        codec = mav.MAVLink(None, 1, 1)
        r = Reader(b"")
        for name in ("HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD"):
            msg = inputs.mavlink_message(Reader(b""), (name,))
            if hasattr(msg, "time_boot_ms"):
                msg.time_boot_ms = 1000
            for m in self.service.codec.feed(bytes(msg.pack(codec))):
                self.service._on_message(m)
        del r

    def _on_bus(self, kind: str, payload: dict[str, Any]) -> None:
        if kind == "events":
            self.events.append(payload)


_bus: list[_BusHarness] = []

_TOPICS = ("obstacles/set", "obstacles/add", "obstacles/remove", "control", "unknown")
_ANSWERS = {
    "injection_applied",
    "injection_rejected",
    "control_applied",
    "control_rejected",
    "command_rejected",
    "avoidance",
}


def _check_world(service: GuidanceService) -> None:
    obs = service.world.obstacles
    if len(obs) > MAX_OBSTACLES:
        raise Finding(f"{len(obs)} obstacles accepted (at most {MAX_OBSTACLES})")
    for ob in obs:
        n, e = ob.center_ne
        sizes = (*ob.size_m, ob.height_m) if isinstance(ob, Box) else (ob.radius_m, ob.height_m)
        if not (abs(n) <= MAX_CENTER_M and abs(e) <= MAX_CENTER_M):
            raise Finding(f"obstacle {ob.id!r} centred out of bounds: {ob.center_ne}")
        if not all(MIN_SIZE_M <= s <= MAX_SIZE_M for s in sizes):
            raise Finding(f"obstacle {ob.id!r} sized out of bounds: {sizes}")
        if isinstance(ob, Box) and not math.isfinite(ob.yaw_rad):
            raise Finding(f"obstacle {ob.id!r} yaw not finite")


def mqtt_payloads(data: bytes) -> None:
    if not _bus or _bus[0].inputs >= 256:
        _bus[:] = [_BusHarness()]
    h = _bus[0]
    h.inputs += 1
    r = Reader(data)
    steps = 0
    while r.remaining and steps < 8:
        steps += 1
        topic = r.choice(_TOPICS)
        payload = inputs.control_payload(r) if topic == "control" else inputs.injection_payload(r)
        as_text = r.chance(10)
        retained = r.chance(3)
        h.events.clear()
        before = h.bridge.handler_errors
        sent: Any = payload.decode("utf-8", errors="replace") if as_text else payload
        h.bridge._handle_safely(h.bridge.prefix + topic, sent, retained)
        if h.bridge.handler_errors != before:
            raise Finding(f"bridge handler error on {topic}: {h.events[-1:]}")
        for ev in h.events:
            reason = str(ev.get("reason", ""))
            if "internal error" in reason:
                raise Finding(f"{topic}: {ev['type']}: {reason}")
        if topic != "unknown" and not any(ev["type"] in _ANSWERS for ev in h.events):
            raise Finding(f"{topic}: no answer event for {payload[:80]!r}: {h.events}")
        _check_world(h.service)
    _check_logged_errors()


# -- scenario and config TOML --------------------------------------------------------------------


@cache
def _shipped_texts() -> tuple[str, ...]:
    from virtual_obstacles.scenario import _shipped_dir, list_scenarios

    return tuple(
        (_shipped_dir() / f"{name}.toml").read_text(encoding="utf-8") for name in list_scenarios()
    )


def scenario_toml(data: bytes) -> None:
    r = Reader(data)
    if r.chance(10):
        text = r.take(r.remaining).decode("utf-8", errors="replace")
    else:
        text = inputs.mutate_toml(r, r.choice(_shipped_texts()))
    try:
        scenario = parse_scenario(text, "fuzz.toml")
    except ScenarioError:
        return
    again = scenario_to_toml(scenario)
    try:
        parse_scenario(again, "fuzz-again.toml")
    except ScenarioError as err:
        raise Finding(f"an accepted scenario does not read back: {err}") from err
    VirtualCamera(scenario.camera)
    scenario.world  # noqa: B018 (builds the world)


CONFIG_SAMPLE = """\
[service]
sysid = 255
link_timeout_s = 3.0
roll_rate_hz = 20.0
[planner]
w = 0.005
k_sigma = 2.0
safety_margin_m = 8.0
risk_cap_m = 50.0
goal_pull = 1.0
[guidance]
acceptance_radius_m = 30.0
roll_limit_deg = 30.0
clear_frames_to_rejoin = 10
roll_block_horizon_m = 150.0
roll_rejoin_horizon_m = 150.0
"""

_tmp: list[Path] = []


def _config_path() -> Path:
    if not _tmp:
        shm = Path("/dev/shm")
        base = Path(tempfile.mkdtemp(prefix="gcs-fuzz-", dir=shm if shm.is_dir() else None))
        _tmp.append(base / "config.toml")
    return _tmp[0]


def config_toml(data: bytes) -> None:
    r = Reader(data)
    if r.chance(10):
        raw = r.take(r.remaining)
    else:
        raw = inputs.mutate_toml(r, CONFIG_SAMPLE).encode("utf-8", errors="surrogatepass")
    path = _config_path()
    path.write_bytes(raw)
    try:
        cfg = load_config(path, EngineConfig())
    except ConfigError:
        return
    AvoidanceEngine((), cfg.engine, FieldOfView(math.radians(30.0), 300.0))


TARGETS: dict[str, Target] = {
    "vehicle_state": vehicle_state,
    "service_mavlink": service_mavlink,
    "sitl_mavlink": sitl_mavlink,
    "mqtt_payloads": mqtt_payloads,
    "scenario_toml": scenario_toml,
    "config_toml": config_toml,
}
