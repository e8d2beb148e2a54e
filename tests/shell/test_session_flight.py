"""The sans-I/O guidance session flown against the SITL's protocol object, bytes passed by
hand.

No sockets, no event loop and no clock: the time is the vehicle's, passed in. Each 20 ms
physics step of the ``Autopilot``, the SITL's ``VehicleProtocol`` packs what is due, the
session's codec parses those bytes, the session answers (``take_outputs``), and its
answers reach the vehicle one step later (the uplink delay). Its timers run the way its
asyncio adapter (``GuidanceService``) runs them: ``poll`` at each of the session's
deadlines (``next_deadline_s``), a GCS heartbeat every second, and, shutting down,
``poll_exit`` until the exit hand-back is over.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest

from gcs_guidance.core.tracking import FieldOfView
from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import MavCodec, mavlink
from gcs_guidance.shell.guidance_session import (
    BusEvent,
    FrameDue,
    GuidanceSession,
    ToOperator,
    ToVehicle,
)
from gcs_guidance.shell.service import ServiceConfig
from mavcommon.modes import ARDUPLANE_MODE_NUMBERS
from sitl.core.autopilot import Autopilot, Mode
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.telemetry import heartbeat
from sitl.protocol.vehicle import VehicleProtocol
from virtual_obstacles.camera import VirtualCamera
from virtual_obstacles.scenario import load_scenario

SCENARIO = "single-on-path"  # one tower of radius 15 m at north 300 m, on the 600 m leg
PHYSICS_DT_S = 0.02
HEARTBEAT_PERIOD_S = 1.0  # as GuidanceService._heartbeat_loop
ACCEPTANCE_RADIUS_M = 30.0


class Flight:
    """The session and the vehicle, a physics step at a time; what the session sends
    reaches the vehicle one step later."""

    def __init__(self) -> None:
        scenario = load_scenario(SCENARIO)
        config = ServiceConfig(connect="udpin:127.0.0.1:14550", scenario=scenario)
        cam = scenario.camera
        self.session = GuidanceSession(
            config.session_config(),
            scenario.origin,
            scenario.world,
            FieldOfView(cam.fov_rad[0] / 2, cam.max_range_m),
        )
        self.camera = VirtualCamera(cam)
        # The ground station's end of the wire: packs what the session sends, parses what
        # the vehicle sends (``GuidanceService`` holds the same codec).
        self.codec = MavCodec(config.sysid, config.compid)
        self.pending: list[bytes] = []  # sent by the session, for the next physics step
        self.events: list[BusEvent] = []
        self.autopilot = Autopilot(load_setup(SCENARIO), dt_s=PHYSICS_DT_S)
        self.vehicle = VehicleProtocol(self.autopilot)
        self.vehicle_codec = LinkCodec(1, 1)
        self.vehicle.add_link(0, 0.0)
        self.next_heartbeat_s = 0.0
        self.service_running = True  # False once the service has exited: it sends nothing
        # Every message each way, in order: ("up" | "down", vehicle time s, message).
        self.log: list[tuple[str, float, Any]] = []
        self.min_clearance_m = math.inf
        self.reached = False

    def _carry_out(self) -> None:
        """What the asyncio adapter does with the session's outputs (no socket here)."""
        now = self.autopilot.time_s
        for out in self.session.take_outputs():
            if isinstance(out, ToVehicle | ToOperator):
                self.pending.append(self.codec.encode(out.msg))
            elif isinstance(out, BusEvent):
                self.events.append(out)
            elif isinstance(out, FrameDue):
                tel = out.tel
                depth = self.camera.render(
                    self.session.world,
                    tel.pos_ned,
                    tel.roll_rad,
                    tel.pitch_rad,
                    tel.yaw_rad,
                    tel.airspeed_mps,
                    tel.time_s,
                )
                self.session.frame_done(self.session.plan(tel, depth), tel, 0.0, now)
                self._carry_out()

    def _to_service(self, out: list[tuple[int | None, Any]]) -> None:
        if not self.service_running:
            return  # the service has exited: nobody reads the vehicle's packets
        for _link, msg in out:
            for parsed in self.codec.feed(self.vehicle_codec.pack(msg)):
                self.log.append(("down", self.autopilot.time_s, parsed))
                self.session.receive(parsed, self.autopilot.time_s)  # a defect raises here
                self._carry_out()

    def _to_vehicle(self) -> None:
        data, self.pending = b"".join(self.pending), []
        now = self.autopilot.time_s
        for msg in self.vehicle_codec.parse(data):
            self.log.append(("up", now, msg))
            self._to_service(self.vehicle.handle(0, msg, now))

    def step(self) -> None:
        self._to_vehicle()  # what the session sent during the last step
        self.autopilot.step()
        now = self.autopilot.time_s
        self._to_service(self.vehicle.poll(now))
        session = self.session
        if not self.service_running:
            self.pending.clear()
        elif session.exit_pending:
            # Each step is at or after any of its deadlines and after any new message:
            # as the adapter, which wakes on both.
            session.poll_exit(now)
            self._carry_out()
        elif not session.stopping:
            if now >= self.next_heartbeat_s - 1e-9:  # the adapter's wall-clock heartbeat
                self.next_heartbeat_s += HEARTBEAT_PERIOD_S
                self.pending.append(self.codec.encode(cmds.gcs_heartbeat()))
            if now >= session.next_deadline_s():
                session.poll(now)
                self._carry_out()
        self.min_clearance_m = min(
            self.min_clearance_m, session.world.distance_m(self.autopilot.model.pos_ned)
        )

    def fly_to_goal(self, limit_s: float) -> bool:
        goal = load_setup(SCENARIO).waypoints_ned[-1]
        while self.autopilot.time_s < limit_s:
            self.step()
            n, e, _ = self.autopilot.model.pos_ned
            if math.hypot(n - goal[0], e - goal[1]) <= ACCEPTANCE_RADIUS_M:
                return True
        return False


@pytest.fixture(scope="module")
def flight() -> Flight:
    f = Flight()
    # 600 m at 13 m/s is 46 s; a detour round the tower adds a few seconds.
    f.reached = f.fly_to_goal(limit_s=120.0)
    return f


def _kind(msg: Any) -> tuple[str, int | None]:
    kind = msg.get_type()
    return (
        kind,
        int(msg.command) if kind in ("COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK") else None,
    )


def test_the_mission_arrives_in_the_scenarios_frame(flight: Flight) -> None:
    """The SITL sends its waypoints above home; the service's engine has them in NED from
    the scenario origin (home is the origin here: the same numbers)."""
    expected = load_setup(SCENARIO).waypoints_ned
    got = [wp.pos_ned for wp in flight.session.engine.mission]
    assert len(got) == len(expected)
    for (n, e, d), (xn, xe, xd) in zip(got, expected, strict=True):
        # MISSION_ITEM_INT carries lat/lon in 1e-7 degrees (about 1 cm) and alt in float32.
        assert (n, e, d) == pytest.approx((xn, xe, xd), abs=0.05)


def test_it_avoids_the_tower_and_reaches_the_goal(flight: Flight) -> None:
    assert flight.reached
    assert flight.autopilot.collisions == []
    # The tower is 15 m in radius; the engine keeps a margin around it.
    assert flight.min_clearance_m > 5.0
    new_states = [t.new for t in flight.session.stats.transitions]
    assert "avoiding" in new_states and "rejoining" in new_states
    modes = [m for _, m in flight.session.stats.mode_changes]
    assert "GUIDED" in modes and modes[-1] == "AUTO"


def test_every_hand_back_sends_auto_only_after_the_items_ack(flight: Flight) -> None:
    """On the wire: each DO_SET_MODE(AUTO) is preceded by a DO_SET_MISSION_CURRENT and, in
    between, the vehicle's ACK of that item (and AUTO resumes at the item)."""
    auto = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    hand_backs = 0
    item_sent = item_acked = False
    for direction, _t, msg in flight.log:
        kind = _kind(msg)
        if direction == "up" and kind == ("COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MISSION_CURRENT):
            item_sent, item_acked = True, False
        elif direction == "down" and kind == (
            "COMMAND_ACK",
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT,
        ):
            item_acked = item_sent
        elif direction == "up" and kind == ("COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MODE):
            assert msg.param1 == auto
            if int(msg.param2) == ARDUPLANE_MODE_NUMBERS["AUTO"]:
                assert item_sent and item_acked, "AUTO requested before its item's ACK"
                hand_backs += 1
                item_sent = item_acked = False
    assert hand_backs >= 1
    assert flight.autopilot.mode.name == "AUTO"


def _texts_sent(flight: Flight) -> list[str]:
    """The STATUSTEXTs the service sent, as the vehicle decoded them from the wire."""
    return [m.text for d, _t, m in flight.log if d == "up" and m.get_type() == "STATUSTEXT"]


def test_the_operator_reads_every_decision_of_the_flight(flight: Flight) -> None:
    texts = _texts_sent(flight)
    assert texts[0] == "gcs-guidance: avoiding: item 1 blocked -> GUIDED"
    assert "gcs-guidance: handing back -> AUTO at item 1" in texts
    assert texts[-1] == "gcs-guidance: AUTO confirmed: monitoring"


def test_a_pilots_mode_while_rejoining_is_reported_as_such() -> None:
    """FBWA selected once the vehicle is back in AUTO but before the service has confirmed
    it: the service lets go and says so, and does not report "AUTO confirmed"."""
    f = Flight()
    while not (f.session.engine.state == "rejoining" and f.autopilot.mode is Mode.AUTO):
        assert f.autopilot.time_s < 120.0, "the service never handed back"
        f.step()
    assert f.autopilot.set_mode(Mode.FBWA, "pilot's mode switch")
    f = f  # mypy: drop the narrowing of f.session.engine.state (mypy#17537)
    while f.session.engine.state != "monitor":
        assert f.autopilot.time_s < 130.0, "the service never let go"
        f.step()
    f.step()  # what the service sent reaches the vehicle one step later
    texts = _texts_sent(f)
    assert texts[-1] == "gcs-guidance: FBWA active: not commanding"
    assert "gcs-guidance: AUTO confirmed: monitoring" not in texts
    assert f.autopilot.mode is Mode.FBWA


def _item_request_pending(f: Flight) -> bool:
    """The service's next bytes to the vehicle hold a DO_SET_MISSION_CURRENT."""
    data = b"".join(f.pending)
    return any(
        _kind(m) == ("COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MISSION_CURRENT)
        for m in LinkCodec(1, 1).parse(data)
    )


def test_a_pilots_mode_before_the_items_ack_gets_no_auto() -> None:
    """FBWA selected while the hand-back's item request is on its way: the vehicle's
    heartbeat says so before the item's ACK arrives, and the service sends no AUTO."""
    f = Flight()
    while not _item_request_pending(f):
        assert f.autopilot.time_s < 120.0, "the service never handed back"
        f.step()
    assert f.autopilot.set_mode(Mode.FBWA, "pilot's mode switch")
    f._to_service([(0, heartbeat(f.autopilot, f.autopilot.time_s))])
    sent_before = len(f.log)
    for _ in range(int(10.0 / PHYSICS_DT_S)):  # 10 s on
        f.step()
    ups = [_kind(m) for d, _t, m in f.log[sent_before:] if d == "up"]
    assert ("COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MISSION_CURRENT) in ups  # it did arrive
    assert ("COMMAND_LONG", mavlink.MAV_CMD_DO_SET_MODE) not in ups
    assert f.autopilot.mode is Mode.FBWA


def test_shutdown_with_a_guided_request_on_its_way_still_ends_in_auto(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """SIGTERM just after the service asked for GUIDED, before the vehicle's heartbeat says
    so: the vehicle view still shows AUTO, but the request reaches the vehicle anyway. The
    exit hand-back must not take that stale AUTO for its own; the vehicle must end in AUTO
    at the item, and stay there once the service has gone (its GCS failsafe would put a
    vehicle left in GUIDED into RTL after 5 s)."""
    f = Flight()
    while not f.session.dispatcher.took_vehicle:
        assert f.autopilot.time_s < 60.0, "the service never took the vehicle"
        f.step()
    st = f.session.vehicle_view.state
    assert st is not None and st.mode_name == "AUTO"  # the GUIDED request is still on the wire
    target = f.session.engine.target()
    assert target is not None
    caplog.set_level(logging.INFO, logger="gcs_guidance.service")
    f.session.stop()
    f.session.begin_exit(f.autopilot.time_s)  # before GUIDED reaches the vehicle
    f._carry_out()
    assert f.session.exit_pending
    while f.session.exit_pending:
        assert f.autopilot.time_s < 80.0, "the hand-back never ended"
        f.step()
    # Confirmed by the vehicle, not given up at the deadline.
    assert f"vehicle back in AUTO at item {target.seq}" in caplog.text
    f.service_running = False
    end_s = f.autopilot.time_s + 15.0
    while f.autopilot.time_s < end_s:
        f.step()
    assert f.autopilot.mode is Mode.AUTO
    assert f.autopilot.mission_current >= target.seq
