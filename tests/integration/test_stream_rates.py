"""The service and the SITL stub over real UDP: telemetry rates as ArduPlane grants them."""

from __future__ import annotations

from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from gcs_guidance.shell.sim import SimOptions, run_sim


def _rate_traffic(tlog: Path) -> tuple[list[tuple[int, float, int]], list[str], list[int]]:
    """(msg id, interval us, MAV_RESULT) per SET_MESSAGE_INTERVAL answered, the vehicle's
    STATUSTEXTs (chunks joined by id) and its GLOBAL_POSITION_INT times (ms)."""
    conn = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    asked: tuple[int, float] | None = None
    answers: list[tuple[int, float, int]] = []
    texts: dict[int, str] = {}
    order: list[int] = []
    gpi_ms: list[int] = []
    try:
        while (msg := conn.recv_match()) is not None:
            kind = msg.get_type()
            if kind == "COMMAND_LONG" and msg.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                asked = (int(msg.param1), float(msg.param2))
            elif kind == "COMMAND_ACK" and msg.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                assert asked is not None
                answers.append((*asked, int(msg.result)))
            elif kind == "STATUSTEXT" and msg.get_srcSystem() == 1:
                key = msg.id if msg.id else -len(order) - 1
                if key not in texts:
                    order.append(key)
                    texts[key] = ""
                texts[key] += msg.text
            elif kind == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == 1:
                gpi_ms.append(int(msg.time_boot_ms))
    finally:
        conn.close()
    return answers, [texts[k] for k in order], gpi_ms


async def test_service_asks_what_the_stub_permits_and_gets_40_hz(tmp_path: Path) -> None:
    """The stub refuses 50 Hz as ArduPlane does (SCHED_LOOP_RATE 50); the service reads the
    parameter first and asks 40 Hz, so nothing is refused."""
    res = await run_sim(SimOptions(scenario="flight-test", tlog_dir=tmp_path))
    assert res.report["reached_goal"] and res.report["collisions"] == 0
    assert res.service.stats.stream_rates_hz == {
        "GLOBAL_POSITION_INT": 40.0,
        "ATTITUDE": 40.0,
        "VFR_HUD": 10.0,
        "MISSION_CURRENT": 2.0,
        "SYS_STATUS": 1.0,
    }
    assert res.service.stats.commands_refused == 0
    (tlog,) = tmp_path.glob("*.tlog")
    answers, texts, gpi_ms = _rate_traffic(tlog)
    gpi, att = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_ATTITUDE
    assert (gpi, 25_000.0, 0) in answers and (att, 25_000.0, 0) in answers
    assert len(answers) == 5 and all(result == 0 for _, _, result in answers)
    assert not [t for t in texts if "too fast" in t]
    # And it arrives at 40 Hz of vehicle time once granted (from 5 s on).
    late = [t for t in gpi_ms if t >= 5000]
    rate_hz = (len(late) - 1) / ((late[-1] - late[0]) / 1000.0)
    assert 39.5 <= rate_hz <= 40.5, rate_hz


async def test_faster_loop_rate_grants_50_hz_at_once(tmp_path: Path) -> None:
    res = await run_sim(
        SimOptions(
            scenario="flight-test",
            tlog_dir=tmp_path,
            sitl_params={"SCHED_LOOP_RATE": 400},
            time_limit_s=5.0,
        )
    )
    assert res.service.stats.stream_rates_hz["GLOBAL_POSITION_INT"] == 50.0
    (tlog,) = tmp_path.glob("*.tlog")
    answers, texts, _ = _rate_traffic(tlog)
    assert all(result == 0 for _, _, result in answers) and len(answers) == 5
    assert not [t for t in texts if "too fast" in t]
