"""The compose stack without Docker: Mosquitto, `gcs-sitl` and `gcs-guidance run` as real
processes; the last will when the service is killed; `gcs-obstacles inject` against it."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs_guidance.shell.sim import free_udp_port
from tests.mqtt.broker import Broker
from tests.mqtt.helpers import Recorder, spawn, stop_process

PREFIX = "gcs/sys1/"
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.timeout(120)


def sitl_cmd(port: int, speedup: float) -> list[str]:
    return [
        str(BIN / "gcs-sitl"),
        "--scenario",
        "flight-test",
        "--speedup",
        str(speedup),
        "--out",
        f"udp:127.0.0.1:{port}",
    ]


def guidance_cmd(port: int, mqtt_url: str) -> list[str]:
    return [
        str(BIN / "gcs-guidance"),
        "run",
        "--connect",
        f"udpin:127.0.0.1:{port}",
        "--scenario",
        "flight-test",
        "--mqtt",
        mqtt_url,
    ]


def last_status(rec: Recorder) -> str | None:
    st = rec.on("status")
    return st[-1].text if st else None


async def inject(broker: Broker, *args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        str(BIN / "gcs-obstacles"),
        "inject",
        "--mqtt",
        broker.url(),
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout=30.0)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_last_will_offline_when_the_service_is_killed(broker: Broker, tmp_path: Path) -> None:
    port = free_udp_port()
    procs: list[subprocess.Popen[bytes]] = []
    try:
        async with Recorder(broker) as rec:
            # A short keepalive, so even a silent (not closed) connection is declared dead
            # within 3 s; a killed process's socket is closed by the kernel at once.
            url = broker.url(query="keepalive=2")
            procs.append(spawn(guidance_cmd(port, url), tmp_path / "guidance.log"))
            procs.append(spawn(sitl_cmd(port, 1.0), tmp_path / "sitl.log"))
            await rec.wait_for(lambda: last_status(rec) == "online", 30.0, "online")
            await rec.wait_for(lambda: len(rec.on("state")) >= 2, 15.0, "state")
            procs[0].kill()  # SIGKILL: no clean shutdown, no "offline" from the service itself
            procs[0].wait(timeout=10)
            t0 = time.monotonic()
            await rec.wait_for(lambda: last_status(rec) == "offline", 10.0, "the last will")
            assert time.monotonic() - t0 < 5.0
        async with Recorder(broker, PREFIX + "status") as fresh:
            await fresh.wait_for(lambda: fresh.messages, 5.0, "retained status")
            assert fresh.messages[-1].retain and fresh.messages[-1].text == "offline"
    finally:
        for proc in procs:
            stop_process(proc, signal.SIGKILL)


async def test_compose_stack_without_docker(broker: Broker, tmp_path: Path) -> None:
    port = free_udp_port()
    guidance_log = tmp_path / "guidance.log"
    sitl_log = tmp_path / "sitl.log"
    guidance: subprocess.Popen[bytes] | None = None
    sitl: subprocess.Popen[bytes] | None = None
    try:
        async with Recorder(broker) as rec:
            # Credentials from the environment, as a container would get them.
            guidance = spawn(
                guidance_cmd(port, f"mqtt://127.0.0.1:{broker.port}"),
                guidance_log,
                env={"MQTT_USERNAME": broker.user, "MQTT_PASSWORD": broker.password},
            )
            await rec.wait_for(lambda: last_status(rec) == "online", 30.0, "online")
            # 2x, not more: two real-time processes must keep up on a loaded 2-core machine
            # (at 5x the service fell behind there and the flight went wrong).
            sitl = spawn(sitl_cmd(port, 2.0), sitl_log)

            def guided() -> bool:
                return any(e.get("new") == "GUIDED" for e in rec.events("mode"))

            await rec.wait_for(guided, 60.0, "the GUIDED transition")

            # gcs-obstacles inject against the live service: applied, rejected, no answer.
            far = {"id": "FAR", "kind": "cylinder", "center_ne": [300, 300], "radius_m": 5,
                   "height_m": 30}  # fmt: skip
            code, out, err = await inject(broker, "--vehicle", "sys1", "--add", json.dumps(far))
            assert code == 0, (out, err)
            assert json.loads(out)["type"] == "injection_applied"
            code, out, err = await inject(broker, "--remove", "FAR")
            assert code == 0 and json.loads(out)["id"] == "FAR", (out, err)
            dup = {"id": "A", "kind": "box", "center_ne": [300, 300], "size_m": [5, 5],
                   "height_m": 30}  # fmt: skip
            code, out, err = await inject(broker, "--add", json.dumps(dup))
            assert code == 1, (out, err)
            rejected = json.loads(out)
            assert rejected["type"] == "injection_rejected" and rejected["id"] == "A"
            assert "already exists" in rejected["reason"]
            code, out, err = await inject(broker, "--scenario", "flight-test")
            assert code == 0 and json.loads(out)["op"] == "set", (out, err)
            code, out, err = await inject(
                broker, "--vehicle", "sys9", "--remove", "A", "--timeout", "0.5"
            )
            assert code == 1 and "no answer" in err, (out, err)

            def east_m() -> float:
                east = [s.json().get("pos_ned_m", [0, -1e9])[1] for s in rec.on("state")]
                return max(east, default=-1e9)

            await rec.wait_for(lambda: east_m() > 150.0, 180.0, "the vehicle past the obstacles")
            assert rec.on("plan"), "no plan published"
            plan = rec.on("plan")[-1].json()
            assert {"path_ned_m", "path_geo", "occupied_cells", "engine_ms"} <= set(plan)
            retained = rec.on("obstacles")[-1].json()
            assert [o["id"] for o in retained["obstacles"]] == ["A", "B", "C"]

            assert stop_process(guidance, signal.SIGTERM) == 0
            await rec.wait_for(lambda: last_status(rec) == "offline", 10.0, "offline")
        text = guidance_log.read_text(errors="replace")
        assert "Collision" not in text, text[-3000:]
        assert "MQTT offline published" in text, text[-3000:]
        assert broker.password not in text
        assert stop_process(sitl, signal.SIGTERM) == 0
        assert "collisions: none" in sitl_log.read_text(errors="replace")
    finally:
        for proc in (guidance, sitl):
            if proc is not None:
                stop_process(proc, signal.SIGKILL)
