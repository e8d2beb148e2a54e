"""``gcs-sitl --vehicles N``: N vehicles with their own sysids on one link, as behind a router.

The ground station is pymavlink's ``mavutil`` (a client nobody here wrote), on real UDP
sockets. Nothing waits on a wall-clock window: every wait is for a condition, with a
generous timeout (the test machine is loaded).
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from mavsign import passphrase_to_key
from sitl import Mode, SitlConfig, SitlConfigError, SitlEndpoint
from sitl.cli import main as sitl_main
from sitl.core.setup import default_setup, fleet_setups, load_setup

from .conftest import free_udp_port, sitl_process

pytestmark = pytest.mark.timeout(180)

WAIT_S = 60.0
SPACING_M = 60.0
EARTH_RADIUS_M = 6_378_137.0
FBWA, CIRCLE, LOITER = int(Mode.FBWA), int(Mode.CIRCLE), int(Mode.LOITER)


class FleetGcs:
    """A pymavlink ground station that hears every sysid (blocking: run it in a thread
    while an in-process SITL runs in the event loop)."""

    def __init__(self, conn: str) -> None:
        self.m = mavutil.mavlink_connection(
            conn, source_system=255, source_component=190, dialect="ardupilotmega"
        )

    def close(self) -> None:
        self.m.close()

    def wait(
        self,
        mtype: str | list[str],
        cond: Callable[[Any], bool] | None = None,
        timeout: float = WAIT_S,
        seen: list[Any] | None = None,
    ) -> Any:
        """The next ``mtype`` message (of any sysid) with ``cond(msg)``; every ``mtype``
        message read on the way is appended to ``seen``."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            assert left > 0, f"no {mtype} within {timeout} s"
            msg = self.m.recv_match(type=mtype, blocking=True, timeout=min(left, 0.5))
            if msg is None:
                continue
            if seen is not None:
                seen.append(msg)
            if cond is None or cond(msg):
                return msg

    def heartbeats_from(self, sysids: set[int], timeout: float = WAIT_S) -> dict[int, Any]:
        """The next HEARTBEAT of each sysid in ``sysids``."""
        got: dict[int, Any] = {}
        deadline = time.monotonic() + timeout
        while set(got) != sysids:
            left = deadline - time.monotonic()
            assert left > 0, f"heartbeats from {sorted(got)} only, wanted {sorted(sysids)}"
            hb = self.wait("HEARTBEAT", timeout=left)
            if hb.get_srcSystem() in sysids:
                got.setdefault(hb.get_srcSystem(), hb)
        return got

    def positions_at_one_time(self, sysids: set[int]) -> dict[int, Any]:
        """GLOBAL_POSITION_INT of every sysid with the same ``time_boot_ms`` (the vehicles
        step on one clock, so their streams are due at the same simulated instants)."""
        by_time: dict[int, dict[int, Any]] = {}
        while True:
            msg = self.wait("GLOBAL_POSITION_INT")
            same = by_time.setdefault(msg.time_boot_ms, {})
            same[msg.get_srcSystem()] = msg
            if sysids <= set(same):
                return same

    def do_set_mode(self, sysid: int, mode: int) -> None:
        self.m.mav.command_long_send(
            sysid,
            1,
            mav.MAV_CMD_DO_SET_MODE,
            0,
            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            mode,
            0,
            0,
            0,
            0,
            0,
        )

    def set_mode_message(self, sysid: int, mode: int) -> None:
        self.m.mav.set_mode_send(sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)


def east_north_m(a: Any, b: Any) -> tuple[float, float]:
    """Metres east and north of GLOBAL_POSITION_INT ``b`` from ``a`` (flat earth: tens of
    metres apart, well under a centimetre of error)."""
    lat_rad = math.radians(a.lat * 1e-7)
    d_east = math.radians((b.lon - a.lon) * 1e-7) * math.cos(lat_rad) * EARTH_RADIUS_M
    d_north = math.radians((b.lat - a.lat) * 1e-7) * EARTH_RADIUS_M
    return d_east, d_north


def stop(proc: subprocess.Popen[str]) -> str:
    """SIGTERM, then the stderr of a clean exit."""
    proc.terminate()
    _, err = proc.communicate(timeout=WAIT_S)
    assert proc.returncode == 0, err
    return err


# -- the command line as a process -------------------------------------------------------------


def test_three_vehicles_on_one_link_have_their_own_sysids_places_and_modes() -> None:
    port = free_udp_port()
    gcs = FleetGcs(f"udpin:127.0.0.1:{port}")
    proc = sitl_process("--vehicles", "3", "--out", f"udp:127.0.0.1:{port}")
    try:
        hbs = gcs.heartbeats_from({1, 2, 3})
        for hb in hbs.values():
            assert hb.type == mav.MAV_TYPE_FIXED_WING
            assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.get_srcComponent() == 1
            assert hb.custom_mode == LOITER  # the default setup: no mission, loitering

        # Spread starts: the default setup heads north, so the others are east of vehicle 1.
        pos = gcs.positions_at_one_time({1, 2, 3})
        for sysid, k in ((2, 1), (3, 2)):
            d_east, d_north = east_north_m(pos[1], pos[sysid])
            assert d_east == pytest.approx(k * SPACING_M, abs=1.0)
            assert d_north == pytest.approx(0.0, abs=1.0)
            assert pos[sysid].relative_alt == pytest.approx(pos[1].relative_alt, abs=100)

        # COMMAND_LONG DO_SET_MODE for sysid 2: only vehicle 2 answers and changes mode.
        acks: list[Any] = []
        gcs.do_set_mode(2, FBWA)
        ack = gcs.wait("COMMAND_ACK", lambda a: a.command == mav.MAV_CMD_DO_SET_MODE, seen=acks)
        assert ack.get_srcSystem() == 2
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (255, 190)
        gcs.wait("HEARTBEAT", lambda h: h.get_srcSystem() == 2 and h.custom_mode == FBWA)
        after = gcs.heartbeats_from({1, 2, 3})
        assert {s: hb.custom_mode for s, hb in after.items()} == {1: LOITER, 2: FBWA, 3: LOITER}

        # The SET_MODE message for sysid 3 (acked with command 11, as ArduPilot 4.5).
        gcs.set_mode_message(3, CIRCLE)
        ack = gcs.wait("COMMAND_ACK", lambda a: a.command == mav.MAVLINK_MSG_ID_SET_MODE, seen=acks)
        assert ack.get_srcSystem() == 3
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        gcs.wait("HEARTBEAT", lambda h: h.get_srcSystem() == 3 and h.custom_mode == CIRCLE)
        after = gcs.heartbeats_from({1, 2, 3})
        assert {s: hb.custom_mode for s, hb in after.items()} == {1: LOITER, 2: FBWA, 3: CIRCLE}
        assert [a.get_srcSystem() for a in acks] == [2, 3]  # nobody else answered

        # Each vehicle numbers its own packets: mavutil counts a gap in any sysid's
        # sequence as loss, and one counter shared by three would lose two in three.
        assert gcs.m.mav_count > 100
        assert gcs.m.mav_loss < gcs.m.mav_count // 10
    finally:
        gcs.close()
        if proc.poll() is None:
            err = stop(proc)
            assert "Traceback" not in err


def test_fleet_banner_and_summary_name_the_vehicles() -> None:
    proc = sitl_process(
        "--scenario", "flight-test", "--vehicles", "2", "--speedup", "max", "--duration", "60"
    )
    _, err = proc.communicate(timeout=WAIT_S * 2)
    assert proc.returncode == 0, err
    assert "2 vehicles, sysids 1..2, 60 m apart" in err
    # Vehicle 1 flies the flight test's own straight line, which crosses obstacle C; its
    # copy 60 m to the right runs into obstacle B first. The summary says who hit what.
    assert "1:C@" in err
    assert "collisions: 2:B@" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sysid", "254", "--vehicles", "3"], "sysids 254..256; MAVLink system ids end at 255"),
        (["--vehicles", "0"], "--vehicles: must be at least 1"),
        (["--vehicles", "two"], "--vehicles: not a whole number"),
        (["--vehicles", "2", "--vehicle-spacing", "-5"], "--vehicle-spacing: must be a finite"),
    ],
)
def test_bad_fleet_arguments_exit_2_with_a_message(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        sitl_main(args)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_config_refuses_sysids_past_255() -> None:
    with pytest.raises(SitlConfigError, match="MAVLink system ids end at 255"):
        SitlConfig(sysid=250, vehicles=7)
    assert SitlConfig(sysid=250, vehicles=6).sysids == (250, 251, 252, 253, 254, 255)


# -- spread starts (pure) ----------------------------------------------------------------------


def test_spread_is_to_the_right_of_the_first_leg_and_moves_the_mission_along() -> None:
    heading_north = fleet_setups(default_setup(), 3, SPACING_M)
    assert [s.start_ned for s in heading_north] == [
        (0.0, 0.0, -100.0),
        (0.0, 60.0, -100.0),
        (0.0, 120.0, -100.0),
    ]

    flight_test = load_setup("flight-test")
    fleet = fleet_setups(flight_test, 2, 100.0)
    assert fleet[0] == flight_test  # vehicle 0 flies the scenario itself
    (n0, e0, d0), (wn, we, _) = flight_test.start_ned, flight_test.waypoints_ned[0]
    course = math.atan2(we - e0, wn - n0)
    right = (-math.sin(course), math.cos(course))
    n1, e1, d1 = fleet[1].start_ned
    assert (n1 - n0, e1 - e0, d1) == pytest.approx((100 * right[0], 100 * right[1], d0))
    assert len(fleet[1].waypoints_ned) == len(flight_test.waypoints_ned)
    for (an, ae, ad), (bn, be, bd) in zip(
        flight_test.waypoints_ned, fleet[1].waypoints_ned, strict=True
    ):
        assert (bn - an, be - ae, bd) == pytest.approx((n1 - n0, e1 - e0, ad))
    assert fleet[1].origin == flight_test.origin  # one home, one world
    assert fleet[1].world is flight_test.world


# -- in process: routing, signing, lockstep ----------------------------------------------------


async def test_broadcast_reaches_every_vehicle_and_a_stranger_target_none() -> None:
    port = free_udp_port()
    config = SitlConfig(outs=(f"udp:127.0.0.1:{port}",), speedup=2.0, vehicles=2)
    async with SitlEndpoint(config) as sitl:
        gcs = FleetGcs(f"udpin:127.0.0.1:{port}")
        try:
            await asyncio.to_thread(gcs.heartbeats_from, {1, 2})
            # REQUEST_MESSAGE HEARTBEAT to target_system 0: both vehicles answer.
            gcs.m.mav.command_long_send(0, 0, mav.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)
            answered: set[int] = set()

            def both_acked(a: Any) -> bool:
                if a.command == mav.MAV_CMD_REQUEST_MESSAGE:
                    answered.add(a.get_srcSystem())
                return answered == {1, 2}

            await asyncio.to_thread(gcs.wait, "COMMAND_ACK", both_acked)
            # A command for sysid 9 (no such vehicle here) is dropped and counted once.
            gcs.do_set_mode(9, FBWA)
            await sitl.wait_for(lambda: sitl.stats.other_target >= 1)
            gcs.do_set_mode(2, FBWA)
            await sitl.wait_for(lambda: sitl.vehicles[1].autopilot.mode is Mode.FBWA)
            assert sitl.stats.other_target == 1
            states = sitl.vehicle_states
            assert (states[1].mode, states[2].mode) == (Mode.LOITER, Mode.FBWA)
        finally:
            gcs.close()


async def test_a_keyed_fleet_signs_every_vehicles_packets_and_obeys_signed_ones(
    tmp_path: Path,
) -> None:
    key = passphrase_to_key("fleet test")
    port = free_udp_port()
    config = SitlConfig(
        outs=(f"udp:127.0.0.1:{port}",),
        speedup=2.0,
        vehicles=2,
        signing_key=key,
        signing_timestamp_file=tmp_path / "ts",
    )
    async with SitlEndpoint(config) as sitl:
        gcs = FleetGcs(f"udpin:127.0.0.1:{port}")
        try:
            await asyncio.to_thread(gcs.wait, "HEARTBEAT")
            # After the first MAVLink 2 packet (mavutil replaces its MAVLink object then);
            # from here on pymavlink drops anything not validly signed with the key.
            gcs.m.setup_signing(key, sign_outgoing=True)
            hbs = await asyncio.to_thread(gcs.heartbeats_from, {1, 2})
            assert all(hb._signed for hb in hbs.values())
            gcs.do_set_mode(2, FBWA)
            ack = await asyncio.to_thread(
                gcs.wait, "COMMAND_ACK", lambda a: a.command == mav.MAV_CMD_DO_SET_MODE
            )
            assert (ack.get_srcSystem(), ack.result, ack._signed) == (2, 0, True)
            assert sitl.vehicles[1].autopilot.mode is Mode.FBWA
            assert sitl.vehicles[0].autopilot.mode is Mode.LOITER
            assert sitl.stats.signing_rejected == 0
        finally:
            gcs.close()


async def test_lockstep_steps_every_vehicle_together() -> None:
    settled: list[float] = []

    async def settle(sim_time_s: float) -> None:
        settled.append(sim_time_s)
        await asyncio.sleep(0)

    config = SitlConfig(scenario="flight-test", vehicles=3, vehicle_spacing_m=80.0, duration_s=5)
    async with SitlEndpoint(config, settle=settle) as sitl:
        await sitl.wait_done()
        states = sitl.vehicle_states
    assert settled[0] == 0.0 and settled[-1] == pytest.approx(5.0)
    assert len(settled) == 5 * 50 + 1  # once before the first step, then after every step
    assert all(s.time_s == pytest.approx(5.0) for s in states.values())
    n1, e1, _ = states[1].pos_ned
    for sysid, k in ((2, 1), (3, 2)):
        n, e, _ = states[sysid].pos_ned
        # Parallel copies of one flight, k * 80 m to the side.
        assert math.hypot(n - n1, e - e1) == pytest.approx(k * 80.0, abs=0.5)
