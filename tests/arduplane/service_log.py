"""What the service sent ArduPlane and what ArduPlane answered, read from the service's tlog."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

SERVICE_SYSID = 255
VEHICLE_SYSID = 1


@dataclass
class ServiceLog:
    """One service tlog, decoded. Times are ArduPlane's (the latest ``time_boot_ms`` seen)."""

    #: (vehicle time s, MAV_CMD, params) of every COMMAND_LONG/COMMAND_INT the service sent.
    commands: list[tuple[float, int, tuple[float, ...]]] = field(default_factory=list)
    #: (vehicle time s, MAV_CMD, MAV_RESULT, params of the command it answers).
    acks: list[tuple[float, int, int, tuple[float, ...]]] = field(default_factory=list)
    #: (vehicle time s, commanded roll rad) of every SET_ATTITUDE_TARGET.
    roll_targets: list[tuple[float, float]] = field(default_factory=list)
    #: (vehicle time s, roll rad) from ArduPlane's ATTITUDE.
    attitude: list[tuple[float, float]] = field(default_factory=list)
    #: (vehicle time s, custom_mode) at each change, from ArduPlane's HEARTBEAT.
    modes: list[tuple[float, int]] = field(default_factory=list)
    #: (vehicle time s, seq) at each change of MISSION_CURRENT.
    mission_seq: list[tuple[float, int]] = field(default_factory=list)
    #: ArduPlane's GLOBAL_POSITION_INT time_boot_ms values.
    position_ms: list[int] = field(default_factory=list)

    def rejected(self, exempt: frozenset[int] = frozenset()) -> list[str]:
        """Every ACK that was not ACCEPTED, for commands outside ``exempt``."""
        return [
            f"t={t:.1f} {_cmd_name(c)} {_result_name(r)} {p}"
            for t, c, r, p in self.acks
            if r != mav.MAV_RESULT_ACCEPTED and c not in exempt
        ]

    def unanswered(self) -> list[str]:
        """Commands (by MAV_CMD) sent at least once that never got any ACK."""
        sent = Counter(c for _, c, _ in self.commands)
        acked = {c for _, c, _, _ in self.acks}
        return [_cmd_name(c) for c in sent if c not in acked]

    def sent_counts(self) -> dict[str, int]:
        return {_cmd_name(c): n for c, n in Counter(c for _, c, _ in self.commands).items()}

    def granted_rates_hz(self) -> dict[int, float]:
        """msg id -> the rate of the last SET_MESSAGE_INTERVAL ArduPlane accepted for it."""
        out: dict[int, float] = {}
        for _, c, r, p in self.acks:
            if c == mav.MAV_CMD_SET_MESSAGE_INTERVAL and r == mav.MAV_RESULT_ACCEPTED:
                out[int(p[0])] = 1e6 / p[1]
        return out

    def position_rate_hz(self, t0_s: float, t1_s: float) -> float:
        """GLOBAL_POSITION_INT samples per second of vehicle time over [t0, t1]."""
        n = sum(1 for ms in self.position_ms if t0_s * 1000 <= ms <= t1_s * 1000)
        return n / (t1_s - t0_s)


def _cmd_name(command: int) -> str:
    entry = mav.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else str(command)


def _result_name(result: int) -> str:
    entry = mav.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


def _params(msg: Any) -> tuple[float, ...]:
    if msg.get_type() == "COMMAND_INT":
        return (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
    return (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)


def read_service_log(path: Path) -> ServiceLog:
    log = ServiceLog()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    now = 0.0
    # COMMAND_ACK names only the MAV_CMD; the service has at most one command of each in
    # flight (PendingCommands), so an ACK answers the latest one of its MAV_CMD sent before.
    in_flight: dict[int, tuple[float, ...]] = {}
    try:
        while (msg := conn.recv_match()) is not None:
            kind, src = msg.get_type(), msg.get_srcSystem()
            if src == VEHICLE_SYSID:
                boot_ms = getattr(msg, "time_boot_ms", None)
                if boot_ms is not None:
                    now = max(now, boot_ms / 1000.0)
                if kind == "COMMAND_ACK" and msg.target_system in (0, SERVICE_SYSID):
                    params = in_flight.get(int(msg.command), ())
                    log.acks.append((now, int(msg.command), int(msg.result), params))
                elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    if not log.modes or log.modes[-1][1] != msg.custom_mode:
                        log.modes.append((now, int(msg.custom_mode)))
                elif kind == "MISSION_CURRENT":
                    if not log.mission_seq or log.mission_seq[-1][1] != msg.seq:
                        log.mission_seq.append((now, int(msg.seq)))
                elif kind == "ATTITUDE":
                    log.attitude.append((now, float(msg.roll)))
                elif kind == "GLOBAL_POSITION_INT":
                    log.position_ms.append(int(msg.time_boot_ms))
            elif src == SERVICE_SYSID:
                if kind in ("COMMAND_LONG", "COMMAND_INT"):
                    params = _params(msg)
                    in_flight[int(msg.command)] = params
                    log.commands.append((now, int(msg.command), params))
                elif kind == "SET_ATTITUDE_TARGET":
                    w, x, y, z = msg.q
                    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
                    log.roll_targets.append((now, roll))
    finally:
        conn.close()
    return log
