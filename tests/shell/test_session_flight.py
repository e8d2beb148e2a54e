"""The whole service flown against the SITL's protocol object, bytes passed by hand.

No sockets, no event loop and no clock but a ``VirtualClock`` the test moves: each 20 ms
physics step of the ``Autopilot``, the SITL's ``VehicleProtocol`` packs what is due, the
service parses those bytes and answers, and its answers reach the vehicle one step later
(the uplink delay). The service's timers run the way its asyncio adapter runs them: a
timer pass at each of the service's deadlines (``next_deadline_s``) and a GCS heartbeat
every second.
"""

from __future__ import annotations

import asyncio
import logging
import math
from typing import Any

import pytest

from gcs_guidance.protocol import commands as cmds
from gcs_guidance.protocol.codec import mavlink
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.service import GuidanceService, ServiceConfig
from mavcommon.modes import ARDUPLANE_MODE_NUMBERS
from sitl.core.autopilot import Autopilot, Mode
from sitl.core.setup import load_setup
from sitl.protocol.codec import LinkCodec
from sitl.protocol.telemetry import heartbeat
from sitl.protocol.vehicle import VehicleProtocol
from virtual_obstacles.scenario import load_scenario

SCENARIO = "single-on-path"  # one tower of radius 15 m at north 300 m, on the 600 m leg
PHYSICS_DT_S = 0.02
HEARTBEAT_PERIOD_S = 1.0  # GuidanceService._heartbeat_loop's period
ACCEPTANCE_RADIUS_M = 30.0


class _Wire:
    """Stands in for the service's link: what it sends waits for the next physics step."""

    def __init__(self) -> None:
        self.pending: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.pending.append(data)


class Flight:
    def __init__(self) -> None:
        self.clock = VirtualClock(start_s=0.0)
        self.service = GuidanceService(
            ServiceConfig(connect="udpin:127.0.0.1:14550", scenario=load_scenario(SCENARIO)),
            clock=self.clock,
        )
        self.wire = _Wire()
        self.service._link = self.wire  # type: ignore[assignment]
        self.autopilot = Autopilot(load_setup(SCENARIO), dt_s=PHYSICS_DT_S)
        self.vehicle = VehicleProtocol(self.autopilot)
        self.vehicle_codec = LinkCodec(1, 1)
        self.vehicle.add_link(0, 0.0)
        self.next_heartbeat_s = 0.0
        self.next_status_s = 0.0
        self.service_running = True  # False once the service has exited: it sends nothing
        # Every message each way, in order: ("up" | "down", vehicle time s, message).
        self.log: list[tuple[str, float, Any]] = []
        self.min_clearance_m = math.inf
        self.reached = False

    def _to_service(self, out: list[tuple[int | None, Any]]) -> None:
        svc = self.service
        if not self.service_running:
            return  # the service has exited: nobody reads the vehicle's packets
        for _link, msg in out:
            for parsed in svc.codec.feed(self.vehicle_codec.pack(msg)):
                self.log.append(("down", self.autopilot.time_s, parsed))
                svc._on_message(parsed)  # not _on_data: its catch-all would hide a crash

    def _to_vehicle(self) -> None:
        data, self.wire.pending = b"".join(self.wire.pending), []
        now = self.autopilot.time_s
        for msg in self.vehicle_codec.parse(data):
            self.log.append(("up", now, msg))
            self._to_service(self.vehicle.handle(0, msg, now))

    def step(self) -> None:
        self._to_vehicle()  # what the service sent during the last step
        self.autopilot.step()
        now = self.autopilot.time_s
        self.clock.advance_to(now)
        self._to_service(self.vehicle.poll(now))
        if self.service._data_seen is not None:
            self.service._data_seen.set()  # as ``take_messages`` does: wakes the exit hand-back
        if not self.service_running:
            self.wire.pending.clear()
        elif now >= self.next_heartbeat_s - 1e-9:
            self.next_heartbeat_s += HEARTBEAT_PERIOD_S
            self.service._send(cmds.gcs_heartbeat())
        if self.service_running and now >= self.service.next_deadline_s():
            self.next_status_s = self.service._poll_once(self.next_status_s)
        world = self.service.world
        self.min_clearance_m = min(
            self.min_clearance_m, world.distance_m(self.autopilot.model.pos_ned)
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
    got = [wp.pos_ned for wp in flight.service.engine.mission]
    assert len(got) == len(expected)
    for (n, e, d), (xn, xe, xd) in zip(got, expected, strict=True):
        # MISSION_ITEM_INT carries lat/lon in 1e-7 degrees (about 1 cm) and alt in float32.
        assert (n, e, d) == pytest.approx((xn, xe, xd), abs=0.05)


def test_it_avoids_the_tower_and_reaches_the_goal(flight: Flight) -> None:
    assert flight.reached
    assert flight.autopilot.collisions == []
    # The tower is 15 m in radius; the engine keeps a margin around it.
    assert flight.min_clearance_m > 5.0
    new_states = [t.new for t in flight.service.stats.transitions]
    assert "avoiding" in new_states and "rejoining" in new_states
    modes = [m for _, m in flight.service.stats.mode_changes]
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
    while not (f.service.engine.state == "rejoining" and f.autopilot.mode is Mode.AUTO):
        assert f.autopilot.time_s < 120.0, "the service never handed back"
        f.step()
    assert f.autopilot.set_mode(Mode.FBWA, "pilot's mode switch")
    f = f  # mypy: drop the narrowing of f.service.engine.state (mypy#17537)
    while f.service.engine.state != "monitor":
        assert f.autopilot.time_s < 130.0, "the service never let go"
        f.step()
    f.step()  # what the service sent reaches the vehicle one step later
    texts = _texts_sent(f)
    assert texts[-1] == "gcs-guidance: FBWA active: not commanding"
    assert "gcs-guidance: AUTO confirmed: monitoring" not in texts
    assert f.autopilot.mode is Mode.FBWA


def _item_request_pending(f: Flight) -> bool:
    """The service's next bytes to the vehicle hold a DO_SET_MISSION_CURRENT."""
    data = b"".join(f.wire.pending)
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


async def test_shutdown_with_a_guided_request_on_its_way_still_ends_in_auto(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """SIGTERM just after the service asked for GUIDED, before the vehicle's heartbeat says
    so: the vehicle view still shows AUTO, but the request reaches the vehicle anyway. The
    exit hand-back must not take that stale AUTO for its own; the vehicle must end in AUTO
    at the item, and stay there once the service has gone (its GCS failsafe would put a
    vehicle left in GUIDED into RTL after 5 s)."""
    f = Flight()
    while not f.service.dispatcher.took_vehicle:
        assert f.autopilot.time_s < 60.0, "the service never took the vehicle"
        f.step()
    st = f.service.vehicle_view.state
    assert st is not None and st.mode_name == "AUTO"  # the GUIDED request is still on the wire
    f.service._stopping = True
    target = f.service.engine.target()
    assert target is not None
    caplog.set_level(logging.INFO, logger="gcs_guidance.service")
    hand_back = asyncio.ensure_future(f.service._hand_back_on_exit())
    while True:
        for _ in range(5):
            await asyncio.sleep(0)  # the hand-back (first: before GUIDED reaches the vehicle)
        if hand_back.done():
            break
        assert f.autopilot.time_s < 80.0, "the hand-back never ended"
        f.step()
    hand_back.result()
    # Confirmed by the vehicle, not given up at the deadline.
    assert f"vehicle back in AUTO at item {target.seq}" in caplog.text
    f.service_running = False
    end_s = f.autopilot.time_s + 15.0
    while f.autopilot.time_s < end_s:
        f.step()
    assert f.autopilot.mode is Mode.AUTO
    assert f.autopilot.mission_current >= target.seq
