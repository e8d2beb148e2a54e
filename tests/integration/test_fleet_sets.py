"""Several guidance services on one link, each owning a set of vehicles
(``run --target-system 1-2``), as compose.fleet.yaml runs them: every service hears every
vehicle, guides only its own, and leaves the others to their owners. Real sockets, real
processes, a private Mosquitto; every wait is for a condition, with a generous timeout."""

from __future__ import annotations

import asyncio
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from tests.integration.test_fleet import WAIT_S, fleet_on_udp
from tests.integration.test_run_process import free_port, stop_processes
from tests.mqtt.broker import Broker, free_tcp_port
from tests.mqtt.conftest import broker  # noqa: F401  (the private-Mosquitto fixture)

BIN = Path(sys.executable).parent
GUIDED, AUTO = 15, 10
NOT_OWNED = re.compile(r"sys (\d+) is not in --target-system (\S+): left to another service")
ADOPTED = re.compile(r"guiding vehicle sysid (\d+)")
PROBE = "gcs/probe/status"


async def _until(what: str, condition: Callable[[], bool]) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, what
        await asyncio.sleep(0.01)


async def test_a_fleet_with_a_set_guides_only_its_own_autopilots(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="gcs_guidance.fleet")
    async with fleet_on_udp(target_systems={1, 3}) as (fleet, port):
        planes = {
            sysid: mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid)
            for sysid in (1, 2, 3)
        }
        try:
            for plane in planes.values():
                plane.mav.heartbeat_send(1, 3, 0, 10, 4)  # fixed wing, ArduPilot, AUTO
            await _until(f"{fleet.vehicles} {fleet.not_owned}", lambda: fleet.not_owned == 1)
            await _until(f"guided {sorted(fleet.vehicles)}", lambda: len(fleet.vehicles) == 2)
            # Vehicle 2 again, and its telemetry: counted and dropped, logged only once.
            unrouted = fleet.unrouted
            planes[2].mav.heartbeat_send(1, 3, 0, 10, 4)
            planes[2].mav.global_position_int_send(1000, 0, 0, 0, 0, 0, 0, 0, 0)
            await _until("second heartbeat of 2", lambda: fleet.not_owned == 2)
            await _until("position of 2", lambda: fleet.unrouted >= unrouted + 2)
            assert set(fleet.vehicles) == {1, 3}
            assert fleet.not_owned_sysids == {2}
            assert fleet.target_text == "1,3"
        finally:
            for plane in planes.values():
                plane.close()
    lines = [r.getMessage() for r in caplog.records if NOT_OWNED.search(r.getMessage())]
    assert lines == ["sys 2 is not in --target-system 1,3: left to another service"]


@dataclass
class Service:
    """One ``gcs-guidance run`` process of the test and where it writes."""

    name: str
    target_system: str
    sysid: int
    home: Path
    proc: subprocess.Popen[bytes] | None = None

    @property
    def log(self) -> Path:
        return self.home / "guidance.log"

    @property
    def tlog(self) -> Path:
        return self.home / "tlog"

    def start(self, connect: str, mqtt_url: str, env: dict[str, str]) -> None:
        self.home.mkdir()
        argv = [str(BIN / "gcs-guidance"), "run", "--connect", connect, "--scenario"]
        argv += ["flight-test", "--target-system", self.target_system, "--sysid", str(self.sysid)]
        argv += ["--tlog", str(self.tlog), "--status-file", str(self.home / "status.json")]
        argv += ["--mqtt", mqtt_url]
        with self.log.open("wb") as err:
            self.proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=err)

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


class StatusTopics:
    """``mosquitto_sub`` on the broker from before the services start (so it misses nothing):
    every message on ``gcs/+/status``, and anything at all under ``gcs/sys<N>/`` for the
    sysids in ``silent``."""

    def __init__(self, mosquitto: Broker, out: Path, silent: set[int]) -> None:
        self.out = out
        m = mosquitto
        login = ["-h", m.host, "-p", str(m.port), "-u", m.user, "-P", m.password]
        argv = ["mosquitto_sub", *login, "-v", "-t", "gcs/+/status"]
        for sysid in sorted(silent):
            argv += ["-t", f"gcs/sys{sysid}/#"]
        with out.open("wb") as sink:
            self.proc = subprocess.Popen(argv, stdout=sink, stderr=subprocess.STDOUT)
        # Subscribed once a probe comes back (mosquitto_sub writes each message at once).
        deadline = time.monotonic() + WAIT_S
        try:
            while (PROBE, "probe") not in self.messages():
                assert self.proc.poll() is None and time.monotonic() < deadline, self.text()
                subprocess.run(["mosquitto_pub", *login, "-t", PROBE, "-m", "probe"], timeout=30)
                time.sleep(0.2)
        except BaseException:
            self.close()
            raise

    def text(self) -> str:
        return self.out.read_text(errors="replace")

    def messages(self) -> list[tuple[str, str]]:
        """(topic, payload) of every message so far, in order (-v prints "topic payload")."""
        lines = [line.split(" ", 1) for line in self.text().splitlines()]
        return [(p[0], p[1] if len(p) > 1 else "") for p in lines if p[0].startswith("gcs/")]

    def said(self, text: str, sysids: set[int]) -> bool:
        """Each of ``sysids`` has published ``text`` on its status topic."""
        return {f"gcs/sys{n}/status" for n in sysids} <= {
            topic for topic, payload in self.messages() if payload == text
        }

    def wait(self, text: str, sysids: set[int]) -> bool:
        deadline = time.monotonic() + WAIT_S
        while not self.said(text, sysids) and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.said(text, sysids)

    def close(self) -> None:
        stop_processes(self.proc)


def _watch_modes(
    watch: mavutil.mavfile, done: Callable[[dict[int, set[int]]], bool], timeout_s: float
) -> dict[int, set[int]]:
    """Every vehicle's modes in its heartbeats, by sysid, until ``done`` of them holds (or
    ``timeout_s`` has passed)."""
    modes: dict[int, set[int]] = {}
    deadline = time.monotonic() + timeout_s
    while not done(modes) and time.monotonic() < deadline:
        msg = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None:
            modes.setdefault(msg.get_srcSystem(), set()).add(int(msg.custom_mode))
    return modes


def _all_in(mode: int, sysids: set[int]) -> Callable[[dict[int, set[int]]], bool]:
    return lambda modes: all(mode in modes.get(s, set()) for s in sysids)


def _tlog_messages(path: Path) -> list[Any]:
    """Every message of a tlog (pymavlink's, untyped)."""
    log = mavutil.mavlink_connection(str(path))
    out: list[Any] = []
    while (msg := log.recv_match()) is not None:
        out.append(msg)
    log.close()
    return out


@pytest.mark.timeout(600)
def test_two_services_share_one_link_each_guiding_only_its_own_vehicles(
    tmp_path: Path,
    broker: Broker,  # noqa: F811
) -> None:
    """``gcs-sitl --vehicles 4`` listening on TCP, as compose.fleet.yaml wires it; service A
    owns 1-2 (as GCS 255), service B owns 3 and an absent 5 (as GCS 254): vehicle 4 is in
    neither set, and nobody takes it through the obstacles the others are steered round."""
    master_port, watch_port = free_tcp_port(), free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    watch = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch_port}", source_system=250)
    topics = StatusTopics(broker, tmp_path / "mqtt.txt", silent={4})
    procs: list[subprocess.Popen[bytes]] = []
    a = Service("a", "1-2", 255, tmp_path / "a")
    b = Service("b", "3,5", 254, tmp_path / "b")
    owned = {a.name: {1, 2}, b.name: {3}}

    def logs() -> str:
        return "\n".join(f"== {s.name}\n{s.log_text()[-3000:]}" for s in (a, b))

    try:
        sitl = subprocess.Popen(
            [str(BIN / "gcs-sitl"), "--scenario", "flight-test", "--speedup", "4"]
            # 10 m apart: every vehicle meets the field's obstacles, so each owned one is taken.
            + ["--vehicles", "4", "--vehicle-spacing", "10"]
            # One GCS heartbeat a wall second is 4 s of the vehicle's: on a loaded machine a late
            # one would trip the 5 s failsafe (RTL) before the test ends the services.
            + ["--param", "FS_LONG_TIMEOUT=30"]
            + ["--master", f"tcpin:127.0.0.1:{master_port}"]
            + ["--out", f"udp:127.0.0.1:{watch_port}"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for service in (a, b):
            service.start(f"tcp:127.0.0.1:{master_port}", broker.url(), env)
            assert service.proc is not None
            procs.append(service.proc)
        procs.append(sitl)  # stopped last
        # Each owned vehicle taken, and on the bus (a bridge may connect late on a loaded
        # machine: the vehicle is guided all the same).
        guided = _watch_modes(
            watch,
            # Vehicle 4 heard too, so the check below has its modes to judge.
            lambda m: _all_in(GUIDED, {1, 2, 3})(m) and 4 in m and topics.said("online", {1, 2, 3}),
            WAIT_S,
        )
        assert _all_in(GUIDED, {1, 2, 3})(guided), (guided, logs())
        assert topics.said("online", {1, 2, 3}), (topics.messages(), logs())
        services = procs[:2]
        for proc in services:
            proc.terminate()
        for proc in services:
            assert proc.wait(timeout=60) == 0, logs()
        # Until every vehicle, 4 included, has been heard in AUTO: a window that closed on 1-3
        # alone could miss 4's heartbeat on a loaded machine.
        handed_back = _watch_modes(watch, _all_in(AUTO, {1, 2, 3, 4}), WAIT_S)
        assert _all_in(AUTO, {1, 2, 3, 4})(handed_back), (handed_back, logs())
        assert topics.wait("offline", {1, 2, 3}), topics.messages()
    finally:
        stop_processes(*procs)
        watch.close()
        topics.close()
    # Nothing was ever published for vehicle 4: no service bridged it.
    assert not [t for t, _ in topics.messages() if t.startswith("gcs/sys4/")]
    # Vehicle 4 flew on under its own AUTO mission: nobody took it.
    assert 4 in guided and 4 in handed_back, (guided, handed_back)
    assert GUIDED not in guided[4] | handed_back[4], (guided[4], handed_back[4])

    for service in (a, b):
        text = service.log_text()
        mine = owned[service.name]
        # Adopted only its own vehicles; each other vehicle logged once, as left to others.
        assert {int(n) for n in ADOPTED.findall(text)} == mine, text[-3000:]
        others = [(int(n), spelt) for n, spelt in NOT_OWNED.findall(text)]
        assert sorted(others) == [(n, service.target_system) for n in sorted({1, 2, 3, 4} - mine)]
        # Status files and tlogs for its own vehicles only.
        statuses = {p.name for p in service.home.glob("status*.json")}
        assert statuses == {f"status-sys{n}.json" for n in mine}
        assert {p.name for p in service.tlog.iterdir()} == {f"sys{n}" for n in mine}
        for n in mine:
            (tlog,) = (service.tlog / f"sys{n}").glob("*.tlog")
            messages = _tlog_messages(tlog)
            sent = [m for m in messages if m.get_srcSystem() == service.sysid]
            heard = [m for m in messages if m.get_srcSystem() != service.sysid]
            # Only vehicle n's packets; everything sent names vehicle n (or every system).
            assert {m.get_srcSystem() for m in heard} == {n}
            targets = {getattr(m, "target_system", 0) for m in sent}
            assert targets <= {n, 0}, (service.name, n, targets)
            assert n in targets, f"{service.name} sent vehicle {n} no command"
            # What the vehicle addressed to a ground station, it addressed to this one.
            answered = {getattr(m, "target_system", 0) for m in heard}
            assert answered <= {service.sysid, 0}, (service.name, n, answered)
