"""The SITL on real sockets, driven by pymavlink (mavutil) as the ground station."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sitl import Mode, SitlConfig, SitlConfigError, SitlEndpoint
from sitl.core.model import GRAVITY_MPS2

from .conftest import Gcs, free_udp_port

pytestmark = pytest.mark.timeout(90)

ROLL_20 = math.radians(20.0)


def roll_quaternion(roll_rad: float) -> list[float]:
    return [math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0]


def send_roll(gcs: Gcs, roll_rad: float) -> None:
    # type_mask: ignore body rates, keep the attitude (ArduPlane takes roll from q).
    gcs.m.mav.set_attitude_target_send(0, 1, 1, 0b00000111, roll_quaternion(roll_rad), 0, 0, 0, 0.5)


def drain(gcs: Gcs, seconds: float, into: list[Any], mtype: str = "ATTITUDE") -> None:
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = gcs.m.recv_match(type=mtype, blocking=True, timeout=left)
        if msg is not None:
            into.append(msg)


async def test_guided_roll_turns_at_coordinated_rate_then_levels_after_3_s() -> None:
    port = free_udp_port()
    config = SitlConfig(outs=(f"udp:127.0.0.1:{port}",), speedup=5.0)
    async with SitlEndpoint(config) as sitl:
        gcs = Gcs(f"udpin:127.0.0.1:{port}")
        held: list[Any] = []
        after: list[Any] = []

        def fly() -> float:
            gcs.wait("HEARTBEAT")
            # 40 Hz: the most ArduPlane (and the stub) grants at SCHED_LOOP_RATE 50.
            assert gcs.set_interval(mav.MAVLINK_MSG_ID_ATTITUDE, 40) == 0
            assert gcs.set_mode(15) == 0
            # Roll commands at 10 Hz of simulated time for 14 simulated seconds.
            t_end = sitl.sim_time_s + 14.0
            while sitl.sim_time_s < t_end:
                send_roll(gcs, ROLL_20)
                drain(gcs, 0.02, held)
            t_last = sitl.autopilot.roll_target_time_s
            assert t_last is not None
            while sitl.sim_time_s < t_last + 7.0:
                drain(gcs, 0.05, after)
            return t_last

        try:
            t_last = await asyncio.to_thread(fly)
        finally:
            gcs.close()
        airspeed = sitl.autopilot.model.airspeed_mps

    t = np.array([m.time_boot_ms / 1000.0 for m in held])
    roll = np.array([m.roll for m in held])
    yaw = np.unwrap(np.array([m.yaw for m in held]))
    steady = t > t[0] + 3.0  # roll settled (time constant 0.3 s)
    assert steady.sum() > 100
    assert np.degrees(roll[steady]) == pytest.approx(20.0, abs=0.05)
    rate = np.polyfit(t[steady], yaw[steady], 1)[0]
    expected = GRAVITY_MPS2 / airspeed * math.tan(ROLL_20)
    assert rate > 0.0  # clockwise
    assert rate == pytest.approx(expected, rel=0.01)

    ta = np.array([m.time_boot_ms / 1000.0 for m in after])
    ra = np.degrees([m.roll for m in after])
    still_held = (ta > t_last + 0.2) & (ta < t_last + 2.9)
    levelled = ta > t_last + 3.0 + 1.5
    assert still_held.any() and levelled.any()
    assert ra[still_held] == pytest.approx(20.0, abs=0.1)
    assert np.abs(ra[levelled]).max() < 0.5


async def test_auto_flies_flight_test_mission_to_the_end() -> None:
    port = free_udp_port()
    config = SitlConfig(scenario="flight-test", outs=(f"udp:127.0.0.1:{port}",), speedup=25.0)
    async with SitlEndpoint(config) as sitl:
        ap = sitl.autopilot
        target = ap.mission[1].to_ned(ap.origin)
        finish: list[tuple[float, float, float]] = []

        def record() -> None:
            if ap.mission_complete and not finish:
                finish.append(ap.model.pos_ned)

        sitl.on_step(record)
        gcs = Gcs(f"udpin:127.0.0.1:{port}")

        def watch() -> tuple[Any, list[Any]]:
            texts: list[Any] = []
            current = gcs.wait("MISSION_CURRENT")
            assert current.seq == 1 and current.total == 1
            while True:
                msg = gcs.wait(["MISSION_ITEM_REACHED", "STATUSTEXT"], timeout=20.0)
                if msg.get_type() == "STATUSTEXT":
                    texts.append(msg)
                else:
                    return msg, texts

        try:
            reached, texts = await asyncio.to_thread(watch)
        finally:
            gcs.close()
        stats = sitl.stats

    assert reached.seq == 1
    assert finish
    n, e, _ = finish[0]
    assert math.hypot(n - target[0], e - target[1]) <= 15.0  # WP_RADIUS
    # The straight line crosses obstacle C: reported by name at CRITICAL severity, and counted.
    crit = [t for t in texts if t.severity == mav.MAV_SEVERITY_CRITICAL]
    assert any("obstacle C" in t.text for t in crit)
    assert [c.obstacle_id for c in stats.collisions] == ["C"]


async def test_garbage_bad_crc_and_other_sysid_are_dropped_and_it_keeps_answering() -> None:
    config = SitlConfig(scenario="flight-test", master="udpin:127.0.0.1:0", speedup=5.0)
    async with SitlEndpoint(config) as sitl:
        addr = sitl.local_addresses["udpin:127.0.0.1:0"]
        gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        parser = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        parser.robust_parsing = True

        def talk() -> int:
            answered = 0
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.settimeout(0.05)
                for i in range(20):
                    good = mav.MAVLink_param_request_read_message(1, 1, b"WP_RADIUS", -1)
                    data = good.pack(gcs)
                    bad = bytearray(data)
                    bad[-2] ^= 0x55  # wrong CRC
                    other = mav.MAVLink_command_long_message(42, 1, 176, 0, 1, 15, 0, 0, 0, 0, 0)
                    s.sendto(bytes([0xFD, 0x20]) + bytes(range(i, i + 30)), addr)  # garbage
                    s.sendto(bytes(bad), addr)
                    s.sendto(other.pack(gcs), addr)
                    s.sendto(data, addr)
                    deadline = time.monotonic() + 2.0
                    while time.monotonic() < deadline:
                        try:
                            reply = s.recv(4096)
                        except TimeoutError:
                            continue
                        msgs = parser.parse_buffer(reply) or []
                        if any(m.get_type() == "PARAM_VALUE" for m in msgs):
                            answered += 1
                            break
            return answered

        answered = await asyncio.to_thread(talk)
        stats = sitl.stats
        mode = sitl.vehicle_state.mode
    assert answered == 20
    assert stats.bad_data >= 40
    assert stats.other_target == 20
    assert stats.dropped >= 60
    assert mode == Mode.AUTO  # the command for sysid 42 was not obeyed


async def test_garbage_only_peer_gets_no_telemetry() -> None:
    config = SitlConfig(master="udpin:127.0.0.1:0", speedup=5.0)
    async with SitlEndpoint(config) as sitl:
        addr = sitl.local_addresses["udpin:127.0.0.1:0"]

        def probe() -> int:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.settimeout(0.3)
                s.sendto(b"\x00not mavlink at all", addr)
                try:
                    return len(s.recv(4096))
                except TimeoutError:
                    return 0

        assert await asyncio.to_thread(probe) == 0
        assert sitl.stats.links == 0


async def test_parameter_set_changes_the_flight_over_tcp() -> None:
    config = SitlConfig(master="tcpin:127.0.0.1:0", speedup=5.0)
    async with SitlEndpoint(config) as sitl:
        _, port = sitl.local_addresses["tcpin:127.0.0.1:0"]
        gcs = Gcs(f"tcp:127.0.0.1:{port}")

        def fly() -> tuple[float, float, float]:
            gcs.wait("HEARTBEAT")
            gcs.m.mav.param_set_send(1, 1, b"ROLL_LIMIT_DEG", 12.0, mav.MAV_PARAM_TYPE_REAL32)
            pv = gcs.wait("PARAM_VALUE", cond=lambda p: p.param_id == "ROLL_LIMIT_DEG")
            gcs.m.mav.param_set_send(1, 1, b"AIRSPEED_CRUISE", 20.0, mav.MAV_PARAM_TYPE_REAL32)
            gcs.wait("PARAM_VALUE", cond=lambda p: p.param_id == "AIRSPEED_CRUISE")
            assert gcs.set_mode(15) == 0
            rolls: list[Any] = []
            t_end = sitl.sim_time_s + 12.0
            while sitl.sim_time_s < t_end:
                send_roll(gcs, math.radians(30.0))
                drain(gcs, 0.02, rolls)
            hud = gcs.wait("VFR_HUD")
            return pv.param_value, math.degrees(rolls[-1].roll), hud.airspeed

        try:
            limit, roll_deg, airspeed = await asyncio.to_thread(fly)
        finally:
            gcs.close()
    assert limit == 12.0
    assert roll_deg == pytest.approx(12.0, abs=0.1)  # 30 deg asked, clamped to the new limit
    assert airspeed == pytest.approx(20.0, abs=0.5)


async def test_link_loss_in_guided_triggers_failsafe_rtl() -> None:
    port = free_udp_port()
    config = SitlConfig(scenario="flight-test", outs=(f"udp:127.0.0.1:{port}",), speedup=10.0)
    async with SitlEndpoint(config) as sitl:
        gcs = Gcs(f"udpin:127.0.0.1:{port}")
        stop = threading.Event()

        def heartbeats() -> None:
            while not stop.is_set():
                gcs.heartbeat()
                time.sleep(0.05)  # 0.5 s of simulated time

        def switch() -> None:
            gcs.wait("HEARTBEAT")
            assert gcs.set_mode(15) == 0

        await asyncio.to_thread(switch)
        beat = threading.Thread(target=heartbeats)
        beat.start()
        try:
            await sitl.wait_sim_time(sitl.sim_time_s + 6.0)
            assert sitl.vehicle_state.mode == Mode.GUIDED
            # The simulated time of the switch, taken inside the physics loop: reading
            # sim_time_s after wait_for would add the test's own polling delay.
            rtl_at: list[float] = []

            def note_rtl() -> None:
                if not rtl_at and sitl.autopilot.mode == Mode.RTL:
                    rtl_at.append(sitl.autopilot.time_s)

            sitl.on_step(note_rtl)
            sitl.pause_link(12.0)
            await sitl.wait_for(lambda: sitl.vehicle_state.mode == Mode.RTL, timeout_s=10.0)
            last_hb = sitl.autopilot.last_gcs_heartbeat_s
            assert last_hb is not None and rtl_at
            lost_for = rtl_at[0] - last_hb
            assert sitl.vehicle_state.failsafe_active

            def after_loss() -> tuple[Any, Any]:
                hb = cleared = None
                while hb is None or cleared is None:
                    msg = gcs.wait(["HEARTBEAT", "STATUSTEXT"])
                    if msg.get_type() == "HEARTBEAT" and msg.custom_mode == Mode.RTL:
                        hb = hb or msg
                    elif msg.get_type() == "STATUSTEXT" and "failsafe cleared" in msg.text:
                        cleared = msg
                return hb, cleared

            hb, cleared = await asyncio.to_thread(after_loss)
            assert not sitl.vehicle_state.failsafe_active
            assert sitl.vehicle_state.mode == Mode.RTL  # ArduPlane stays in RTL too
        finally:
            stop.set()
            beat.join()
            gcs.close()
        stats = sitl.stats
    assert lost_for == pytest.approx(5.0, abs=0.1)  # FS_LONG_TIMEOUT after the last heartbeat
    assert hb.system_status in (mav.MAV_STATE_CRITICAL, mav.MAV_STATE_ACTIVE)
    assert cleared.severity == mav.MAV_SEVERITY_INFO
    assert stats.paused_dropped > 0


async def test_several_ground_stations_with_their_own_rates() -> None:
    port_a, port_b = free_udp_port(), free_udp_port()
    config = SitlConfig(
        outs=(f"udp:127.0.0.1:{port_a}", f"udp:127.0.0.1:{port_b}"),
        master="tcpin:127.0.0.1:0",
        speedup=2.0,
    )
    async with SitlEndpoint(config) as sitl:
        _, tcp_port = sitl.local_addresses["tcpin:127.0.0.1:0"]
        a = Gcs(f"udpin:127.0.0.1:{port_a}")
        b = Gcs(f"udpin:127.0.0.1:{port_b}", sysid=254)
        c = Gcs(f"tcp:127.0.0.1:{tcp_port}", sysid=253)

        def run() -> tuple[int, int, int]:
            for g in (a, b, c):
                g.wait("HEARTBEAT")
            assert a.set_interval(mav.MAVLINK_MSG_ID_ATTITUDE, 40) == 0  # the stub's limit
            assert c.set_mode(12) == 0  # acknowledged to c only
            counts = []
            for g in (a, b):
                got: list[Any] = []
                drain(g, 1.0, got)
                t = [m.time_boot_ms for m in got]
                counts.append(round(len(t) / ((t[-1] - t[0]) / 1000.0)))
            stray = a.m.recv_match(type="COMMAND_ACK", blocking=False)
            return counts[0], counts[1], 0 if stray is None else 1

        try:
            rate_a, rate_b, stray = await asyncio.to_thread(run)
        finally:
            for g in (a, b, c):
                g.close()
        assert sitl.vehicle_state.mode == Mode.LOITER
        assert sitl.stats.links == 3
    assert rate_a == pytest.approx(40, abs=3)
    assert rate_b == pytest.approx(10, abs=2)
    assert stray == 0


async def test_time_boot_ms_follows_simulated_time() -> None:
    port = free_udp_port()
    config = SitlConfig(outs=(f"udp:127.0.0.1:{port}",), speedup=20.0)
    async with SitlEndpoint(config) as sitl:
        gcs = Gcs(f"udpin:127.0.0.1:{port}")
        try:
            await sitl.wait_sim_time(10.0)
            msg = await asyncio.to_thread(
                gcs.wait, "ATTITUDE", 5.0, lambda m: m.time_boot_ms > 10000
            )
            now = sitl.sim_time_s
        finally:
            gcs.close()
    assert 10.0 < msg.time_boot_ms / 1000.0 <= now


def test_bad_configuration_is_reported() -> None:
    with pytest.raises(SitlConfigError, match="--out"):
        SitlConfig(outs=("udp:localhost",))
    with pytest.raises(SitlConfigError, match="speedup"):
        SitlConfig(speedup=0.0)
    with pytest.raises(SitlConfigError, match="ROLL_LIMIT_DEG"):
        SitlConfig(params={"ROLL_LIMIT_DEG": 1000.0})
    with pytest.raises(SitlConfigError, match="tcpin"):
        SitlConfig(master="tcpin:0.0.0.0:notaport")


async def test_closed_tcp_clients_are_forgotten() -> None:
    """A tcpin SITL that clients connect to and leave, again and again, keeps no trace of
    the closed connections."""
    config = SitlConfig(master="tcpin:127.0.0.1:0", speedup=5.0)
    async with SitlEndpoint(config) as sitl:
        _, port = sitl.local_addresses["tcpin:127.0.0.1:0"]
        for _ in range(3):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            await reader.read(1)  # the vehicle talks: the connection is up on its side
            assert sitl.tcp_connections == 1
            writer.close()
            await writer.wait_closed()
            async with asyncio.timeout(30.0):  # a bound on a hang, not a timing window
                while sitl.tcp_connections:
                    await asyncio.sleep(0.01)
        assert sitl.tcp_connections == 0
