"""``--gcs-out``: the operator's own ground station gets the vehicle's packets and the
service's operator messages (STATUSTEXT, ADSB_VEHICLE "OA_DB", OBSTACLE_DISTANCE) from the
vehicle's system id, as MAVProxy, QGroundControl and Mission Planner attach them to the
vehicle. Checked with pymavlink decoding and with MAVProxy itself (its adsb and proximity
modules, headless)."""

from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_guidance.shell.service import gcs_out_connection
from gcs_guidance.shell.sim import SimOptions, run_sim
from tests.integration.link_cut import link_cut_options

BIN = Path(sys.executable).parent
HERE = Path(__file__).parent


class UdpGcs:
    """A ground station listening on UDP: every packet, decoded by pymavlink, in a thread."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.messages: list[Any] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            for m in self.mav.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.messages.append(m)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()


def test_udp_means_send_to_as_in_mavproxy_out() -> None:
    assert gcs_out_connection("udp:127.0.0.1:14551") == "udpout:127.0.0.1:14551"
    assert gcs_out_connection("udpin:0.0.0.0:14551") == "udpin:0.0.0.0:14551"
    assert gcs_out_connection("tcpin:0.0.0.0:5770") == "tcpin:0.0.0.0:5770"


async def test_the_operators_ground_station_sees_the_vehicle_and_the_service(
    tmp_path: Path,
) -> None:
    gcs = UdpGcs()
    try:
        res = await run_sim(
            SimOptions(
                scenario="flight-test", gcs_out=f"udp:127.0.0.1:{gcs.port}", tlog_dir=tmp_path
            )
        )
        deadline = time.monotonic() + 30.0
        want = len(res.report["transitions"])
        while time.monotonic() < deadline:  # the last datagrams may still be in flight
            if sum(m.get_type() == "STATUSTEXT" for m in gcs.messages) >= want:
                break
            time.sleep(0.1)
    finally:
        gcs.close()
    msgs = gcs.messages
    by_src: dict[tuple[int, int], set[str]] = {}
    for m in msgs:
        by_src.setdefault((m.get_srcSystem(), m.get_srcComponent()), set()).add(m.get_type())
    # The vehicle itself, unchanged: its heartbeat, position and the answers to commands.
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_ACK"} <= by_src[(1, 1)]
    # The service's operator messages as a component of the vehicle (196, obstacle avoidance);
    # its commands to the vehicle are not mirrored.
    assert by_src[(1, 196)] == {"STATUSTEXT", "ADSB_VEHICLE", "OBSTACLE_DISTANCE"}
    assert (255, 190) not in by_src
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert len(texts) == len(res.report["transitions"])
    assert texts[0].startswith("gcs-guidance: avoiding: ")
    oa = {m.ICAO_address for m in msgs if m.get_type() == "ADSB_VEHICLE" and m.callsign == "OA_DB"}
    assert len(oa) == len(res.scenario.world.obstacles)
    # The flight is the same as without --gcs-out.
    plain = await run_sim(SimOptions(scenario="flight-test"))
    assert res.report["trajectory"] == plain.report["trajectory"]
    assert res.report["transitions"] == plain.report["transitions"]


async def test_the_operators_ground_station_hears_that_the_link_is_lost() -> None:
    """The vehicle falls silent mid-avoidance (5 s, against the service's 3 s heartbeat
    timeout): the service stops commanding and says so on --gcs-out, which does not go
    through the vehicle link, as a WARNING from the vehicle's system id, while the vehicle
    is still silent."""
    gcs = UdpGcs()
    try:
        res = await run_sim(link_cut_options(gcs_out=f"udp:127.0.0.1:{gcs.port}"))
        # One text per transition and the link loss; the last datagrams may be in flight.
        want = len(res.report["transitions"]) + 1
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if sum(m.get_type() == "STATUSTEXT" for m in gcs.messages) >= want:
                break
            time.sleep(0.1)
    finally:
        gcs.close()
    assert res.link_pause is not None and res.link_pause["saw_link_lost"]
    msgs = gcs.messages
    texts = [
        (i, m)
        for i, m in enumerate(msgs)
        if m.get_type() == "STATUSTEXT" and (m.get_srcSystem(), m.get_srcComponent()) == (1, 196)
    ]
    assert len(texts) == want
    lost = [(i, m) for i, m in texts if m.text == "gcs-guidance: link lost: not commanding"]
    assert len(lost) == 1
    at, text = lost[0]
    assert text.severity == mavlink.MAV_SEVERITY_WARNING
    # Between the takeover and the hand-back after the outage.
    order = [m.text for _, m in texts]
    k = order.index(text.text)
    assert order[k - 1].endswith("blocked -> GUIDED")
    assert order[k + 1].startswith("gcs-guidance: handing back -> AUTO at item")
    # Sent while the vehicle was silent: its positions just before and after the text are
    # (vehicle time) more than the heartbeat timeout apart.
    positions = [
        (i, m.time_boot_ms) for i, m in enumerate(msgs) if m.get_type() == "GLOBAL_POSITION_INT"
    ]
    before_ms = max(t for i, t in positions if i < at)
    after_ms = min(t for i, t in positions if i > at)
    assert after_ms - before_ms >= 3000


def _mavproxy() -> str | None:
    return shutil.which("mavproxy.py", path=os.path.dirname(sys.executable))


def _wait_json(path: Path, ok: Any, timeout_s: float) -> dict[str, Any]:
    """The probe's latest JSON once ``ok(doc)`` holds (or the last one at the timeout)."""
    deadline = time.monotonic() + timeout_s
    doc: dict[str, Any] = {}
    while time.monotonic() < deadline:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            doc = {}
        if doc and ok(doc):
            break
        time.sleep(0.2)
    return doc


@pytest.mark.timeout(240)
@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy not installed")
def test_mavproxy_adsb_and_proximity_modules_receive_them(tmp_path: Path) -> None:
    """MAVProxy listens as the operator's ground station; ``gcs-guidance sim --gcs-out``
    flies flight-test. MAVProxy's adsb module holds one OA_DB item per obstacle (radius in
    squawk), its proximity module draws the obstacle sectors around the vehicle, and its
    console prints the service's decisions (with --target-component 0, so that components
    other than the autopilot's count as the vehicle's)."""
    mavproxy = _mavproxy()
    assert mavproxy is not None
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    probe = tmp_path / "probe.json"
    env = {
        **os.environ,
        "GCS_MAVPROXY_PROBE": str(probe),
        "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
        "PYTHONUNBUFFERED": "1",
    }
    proc = subprocess.Popen(
        [
            mavproxy,
            f"--master=udpin:127.0.0.1:{port}",
            "--non-interactive",
            f"--state-basedir={tmp_path}",
            "--target-system=1",
            "--target-component=0",
            "--cmd=module load mavproxy_probe; module load proximity; adsb set timeout 600",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        cwd=tmp_path,
        env=env,
    )
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    stdout = proc.stdout

    def pump() -> None:
        for x in stdout:
            lines.put(x)

    threading.Thread(target=pump, daemon=True).start()
    try:
        ready = _wait_json(probe, lambda d: "proximity" in d["modules"], 90.0)
        assert "proximity" in ready.get("modules", []), _drain(lines)
        sim = subprocess.run(
            [
                str(BIN / "gcs-guidance"),
                "sim",
                "--scenario",
                "flight-test",
                "--gcs-out",
                f"udp:127.0.0.1:{port}",
                "--report",
                str(tmp_path / "report.json"),
                "-q",
            ],
            capture_output=True,
            text=True,
            timeout=180,
            cwd=tmp_path,
        )
        assert sim.returncode == 0, sim.stderr
        report = json.loads((tmp_path / "report.json").read_text())
        n_texts = len(report["transitions"])

        def done(d: dict[str, Any]) -> bool:
            return len(d["adsb"]) >= 3 and len(d["statustext"]) >= n_texts

        doc = _wait_json(probe, done, 60.0)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    out = _drain(lines)
    # adsb: flight-test's three 20 m boxes, radius = half the diagonal, 14.14 m -> 1414 cm.
    assert sorted(doc["adsb"]) == ["ADSB-0", "ADSB-1", "ADSB-2"], doc["adsb"]
    assert all(v["callsign"] == "OA_DB" and v["squawk"] == 1414 for v in doc["adsb"].values())
    # proximity: sectors drawn around system 1 (the vehicle), nearer than the 320 m range.
    sectors = {
        k: r for k, r in doc["circles_min_radius_m"].items() if k.startswith("Obstacle Distance")
    }
    assert any(k.startswith("Obstacle Distance for 1.196") and "-POS" in k for k in sectors)
    assert min(sectors.values()) < 150.0, sectors
    # The console: every decision as "AP: gcs-guidance: ...".
    printed = [x.strip() for x in out.splitlines() if "AP: gcs-guidance: " in x]
    assert len(printed) >= 1, out
    assert any("blocked -> GUIDED" in x for x in printed), printed
    assert doc["statustext"][0].startswith("gcs-guidance: avoiding: ")


def _drain(lines: queue.Queue[str]) -> str:
    out = []
    while True:
        try:
            out.append(lines.get_nowait())
        except queue.Empty:
            return "".join(out)


@pytest.mark.parametrize("command", ["sim", "run"])
def test_a_bad_gcs_out_is_refused_before_any_work(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from gcs_guidance.shell.cli import main

    extra = (
        ["--connect", "udpin:127.0.0.1:14550", "--scenario", "empty"] if command == "run" else []
    )
    for bad, says in (("udp://127.0.0.1:14551", "written as a URL"), ("udp:nohost", "--gcs-out")):
        with pytest.raises(SystemExit) as exit_:
            main([command, *extra, "--gcs-out", bad])
        assert exit_.value.code == 2
        assert says in capsys.readouterr().err


@pytest.mark.timeout(180)
def test_run_feeds_the_operators_ground_station(tmp_path: Path) -> None:
    """``gcs-guidance run --gcs-out`` as a process beside ``gcs-sitl``: the ground station
    sees the vehicle and the obstacles within a generous wait."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        svc_port = int(s.getsockname()[1])
    gcs = UdpGcs()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sitl = subprocess.Popen(
        [str(BIN / "gcs-sitl"), "--scenario", "flight-test", "--out", f"udp:127.0.0.1:{svc_port}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    guidance = subprocess.Popen(
        [
            str(BIN / "gcs-guidance"),
            "run",
            "--connect",
            f"udpin:127.0.0.1:{svc_port}",
            "--scenario",
            "flight-test",
            "--gcs-out",
            f"udp:127.0.0.1:{gcs.port}",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:

        def seen() -> set[tuple[int, int, str]]:
            return {(m.get_srcSystem(), m.get_srcComponent(), m.get_type()) for m in gcs.messages}

        want = {(1, 1, "HEARTBEAT"), (1, 196, "ADSB_VEHICLE"), (1, 196, "OBSTACLE_DISTANCE")}
        deadline = time.monotonic() + 120.0
        while not want <= seen() and time.monotonic() < deadline:
            assert guidance.poll() is None, guidance.communicate()[1]
            time.sleep(0.2)
        assert want <= seen(), sorted(seen())
        guidance.terminate()
        _, err = guidance.communicate(timeout=30)
        assert guidance.returncode == 0, err
        assert "Traceback" not in err
    finally:
        gcs.close()
        for proc in (guidance, sitl):
            if proc.poll() is None:
                proc.kill()
            proc.communicate()
