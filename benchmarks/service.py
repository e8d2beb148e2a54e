"""Service figures: CPU use of ``gcs-guidance run`` at real time against the SITL, and
per-cycle planning time and telemetry-to-command latency from a simulation.

    python benchmarks/service.py [--seconds 30] [--json]

Any Python with the package installed runs it; started with another one (such as the system's
``python``), it re-runs itself with the checkout's ``.venv/bin/python`` when there is one.

CPU is read from /proc (user + system time of the process) over a window that starts once the
service reports the vehicle linked, so it covers 10 Hz planning, 50 Hz telemetry and 20 Hz
roll commands. The SITL's own CPU is printed beside it for scale.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV = REPO / ".venv"
START_TIMEOUT_S = 120.0  # imports, vehicle found, mission downloaded; generous under load


def _ensure_package() -> None:
    """Re-run under the checkout's venv when this Python lacks the package; else explain."""
    try:
        import gcs_guidance  # noqa: F401
        import sitl  # noqa: F401
    except ImportError:
        python = VENV / "bin" / "python"
        if python.exists() and Path(sys.prefix).resolve() != VENV.resolve():
            os.execv(python, [str(python), str(Path(__file__).resolve()), *sys.argv[1:]])
        sys.exit(
            f"benchmarks/service.py: gcs-guidance is not installed for {sys.executable};"
            " install it (python3 -m venv .venv && .venv/bin/pip install .) or run this"
            " script with the Python that has it"
        )


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _linked(status: Path) -> bool:
    try:
        return bool(json.loads(status.read_text(encoding="utf-8")).get("link") == "ok")
    except (OSError, ValueError):
        return False


def _wait_linked(statuses: list[Path], procs: list[subprocess.Popen[bytes]]) -> None:
    """Until the service's status files (one per vehicle) say every vehicle link is up."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        if all(_linked(status) for status in statuses):
            return
        if any(p.poll() is not None for p in procs):
            raise SystemExit("benchmarks/service.py: the service or the SITL exited early")
        if time.monotonic() > deadline:
            raise SystemExit(f"benchmarks/service.py: no vehicle link in {START_TIMEOUT_S:.0f} s")
        time.sleep(0.2)


def cpu_at_real_time(
    seconds: float, scenario: str = "flight-test", vehicles: int | None = None
) -> dict[str, float]:
    """CPU of one service at real time. ``vehicles``: N vehicles in one SITL
    (``gcs-sitl --vehicles N``) and one service guiding them all (``--target-system all``);
    None: the one-vehicle service."""
    port = _free_port()
    status = Path(tempfile.mkdtemp(prefix="gcs-bench-")) / "status.json"
    fleet = vehicles is not None
    # `python -m`: the same interpreter (and installation) as this script.
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--scenario", scenario, "--speedup", "1", "--quiet",
         "--out", f"udp:127.0.0.1:{port}"]
        + (["--vehicles", str(vehicles)] if fleet else []),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    svc = subprocess.Popen(
        [sys.executable, "-m", "gcs_guidance", "run", "--connect", f"udpin:127.0.0.1:{port}",
         "--scenario", scenario, "--status-file", str(status)]
        + (["--target-system", "all"] if fleet else []),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    statuses = (
        [status.with_name(f"status-sys{k}.json") for k in range(1, vehicles + 1)]
        if vehicles is not None
        else [status]
    )
    try:
        _wait_linked(statuses, [svc, sitl])
        c0, s0, t0 = _cpu_s(svc.pid), _cpu_s(sitl.pid), time.monotonic()
        time.sleep(seconds)
        c1, s1, t1 = _cpu_s(svc.pid), _cpu_s(sitl.pid), time.monotonic()
    finally:
        for p in (svc, sitl):
            p.terminate()
            p.wait(timeout=10)
    wall = t1 - t0
    n = vehicles or 1
    return {
        "vehicles": n,
        "service_cpu_pct": round(100 * (c1 - c0) / wall, 2),
        "service_cpu_pct_per_vehicle": round(100 * (c1 - c0) / wall / n, 2),
        "sitl_cpu_pct": round(100 * (s1 - s0) / wall, 2),
        "window_s": round(wall, 1),
    }


def sim_figures(scenario: str) -> dict[str, object]:
    from gcs_guidance.shell.sim import SimOptions, run_sim

    res = asyncio.run(run_sim(SimOptions(scenario=scenario, speedup=10.0)))
    r = res.report
    return {
        "scenario": scenario,
        "frame_ms": r["frame_ms"],
        "engine_ms": r["engine_ms"],
        "command_latency_ms": r["command_latency_ms"],
        "wall_time_s": r["wall_time_s"],
        "sim_time_s": r["sim_time_s"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--seconds", type=float, default=30.0, help="CPU window at real time (default 30)"
    )
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument(
        "--fleet",
        metavar="N,N,...",
        help="also measure one service guiding N vehicles at once (gcs-sitl --vehicles N,"
        " run --target-system all) for each N, e.g. 1,5,20 (default: none)",
    )
    _ensure_package()
    args = ap.parse_args()
    out: dict[str, object] = {
        "cpu_real_time": cpu_at_real_time(args.seconds),
        "sim": [sim_figures("paper-sim"), sim_figures("flight-test")],
    }
    if args.fleet:
        counts = [int(part) for part in args.fleet.split(",") if part.strip()]
        out["fleet"] = [cpu_at_real_time(args.seconds, vehicles=n) for n in counts]
    if args.json:
        print(json.dumps(out))
    else:
        cpu = out["cpu_real_time"]
        assert isinstance(cpu, dict)
        print(
            f"run at real time (flight-test, {cpu['window_s']} s): service "
            f"{cpu['service_cpu_pct']} % of a core, SITL {cpu['sitl_cpu_pct']} %"
        )
        for f in out.get("fleet", []):  # type: ignore[attr-defined]
            print(
                f"fleet of {f['vehicles']} at real time (flight-test, {f['window_s']} s): service"
                f" {f['service_cpu_pct']} % of a core, {f['service_cpu_pct_per_vehicle']} % per"
                f" vehicle; SITL {f['sitl_cpu_pct']} %"
            )
        for s in out["sim"]:  # type: ignore[attr-defined]
            assert isinstance(s, dict)
            print(
                f"{s['scenario']}: planning cycle (render+perception+map+plan) "
                f"{s['frame_ms']}, without render {s['engine_ms']}, telemetry->command "
                f"{s['command_latency_ms']} (ms)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
