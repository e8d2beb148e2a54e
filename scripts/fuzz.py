#!/usr/bin/env python3
"""Budgeted fuzzing of every outside input (not in CI): ``tests/fuzz/targets.py`` under atheris.

    .venv/bin/python scripts/fuzz.py [--targets all|a,b] [--runs 1000000] [--timeout-s 1]
                                     [--rss-limit-mb 2048] [--out DIR] [--engine atheris|random]
                                     [--seed N]

Each target runs in its own process under atheris (libFuzzer, coverage-guided over the
instrumented ``gcs_guidance``, ``sitl``, ``virtual_obstacles`` and ``mavsign``)
for ``--runs`` inputs. An input taking over ``--timeout-s`` is a failure (libFuzzer's
``-timeout``), and so is the process passing ``--rss-limit-mb`` (``-rss_limit_mb``), so
"no input over 1 s" and "bounded memory" are enforced, not only measured. Crashing inputs
are written to ``DIR/TARGET/`` (replay one: ``scripts/fuzz.py --replay TARGET FILE``), the
corpus is kept in ``DIR/TARGET/corpus`` so a later run continues the search.

``--engine random`` (no atheris) feeds seeded random and mutated byte strings instead
(``--seed N``: another seed, other inputs), timing every input in CPU seconds (a busy
neighbour must not make an input look slow) and sampling VmRSS itself.

Prints, per target: inputs run, crashes, slowest input (s), peak RSS (MiB), wall time.
Exit 0 only when every target ran its budget with no crash, timeout or memory overrun.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TARGET_NAMES = (
    "vehicle_state",
    "service_mavlink",
    "sitl_mavlink",
    "mqtt_payloads",
    "scenario_toml",
    "config_toml",
)
# pymavlink's generated dialect is left out: instrumenting it takes minutes and slows every
# input, and its parser is driven through our codecs anyway.
_INSTRUMENTED = ["gcs_guidance", "sitl", "virtual_obstacles", "mavsign", "tests"]


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def _load_target(name: str, instrument: bool) -> Any:
    if instrument:
        import atheris

        with atheris.instrument_imports(include=_INSTRUMENTED):
            from tests.fuzz import targets
    else:
        from tests.fuzz import targets
    return targets.TARGETS[name]


def _timed(target: Any, stats_path: Path) -> Any:
    """``target`` timing each input (libFuzzer reports whole seconds only); the slowest
    time, the count and VmRSS go to ``stats_path`` (libFuzzer ends the process with exit())."""
    state = {"n": 0, "slowest": 0.0, "rss": 0.0}

    def write() -> None:
        state["rss"] = max(state["rss"], _rss_mib())
        stats_path.write_text(json.dumps(state))

    def run(data: bytes) -> None:
        t0 = time.process_time()
        try:
            target(data)
        finally:
            dt = time.process_time() - t0
            state["n"] += 1
            if dt > state["slowest"]:
                state["slowest"] = dt
                write()
            elif state["n"] % 1000 == 0:
                write()

    return run


def worker_atheris(
    name: str, runs: int, timeout_s: int, rss_mb: int, out: Path, max_time_s: int
) -> None:
    import atheris

    target = _load_target(name, instrument=True)
    corpus = out / name / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    args = [
        sys.argv[0],
        f"-runs={runs}",
        f"-timeout={timeout_s}",
        f"-rss_limit_mb={rss_mb}",
        f"-max_total_time={max_time_s}",
        "-max_len=2048",
        "-len_control=0",
        "-print_final_stats=1",
        "-report_slow_units=1",
        f"-artifact_prefix={out / name}/",
        str(corpus),
    ]
    atheris.Setup(args, _timed(target, out / f"{name}.stats.json"))
    atheris.Fuzz()


def worker_random(
    name: str, runs: int, timeout_s: float, rss_mb: int, out: Path, max_time_s: int, seed: int = 0
) -> None:
    """Seeded random and mutated inputs; prints libFuzzer-style final stats. An input's time
    is the process's CPU time, not the wall clock: on a shared machine a descheduled worker
    would otherwise report timeouts that are only the neighbours' load."""
    target = _load_target(name, instrument=False)
    rng = random.Random(seed)
    pool: list[bytes] = [b""]
    slowest = 0.0
    peak = _rss_mib()
    crashes = 0
    start = time.perf_counter()
    for i in range(runs):
        if max_time_s and time.perf_counter() - start > max_time_s:
            break
        if pool and rng.random() < 0.5:
            base = bytearray(rng.choice(pool))
            for _ in range(rng.randint(1, 8)):
                if base and rng.random() < 0.6:
                    base[rng.randrange(len(base))] = rng.randrange(256)
                else:
                    base[rng.randrange(len(base) + 1) :] = rng.randbytes(rng.randint(0, 64))
            data = bytes(base[:2048])
        else:
            data = rng.randbytes(rng.randint(0, 1024))
        t0 = time.process_time()
        try:
            target(data)
        except Exception as err:
            crashes += 1
            path = out / name / f"crash-s{seed}-{i}"  # another seed must not overwrite it
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            print(f"==CRASH== {path}: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        dt = time.process_time() - t0
        slowest = max(slowest, dt)
        if dt > timeout_s:
            print(f"==TIMEOUT== input {i} took {dt:.2f} s", file=sys.stderr, flush=True)
        if len(pool) < 500 and rng.random() < 0.01:
            pool.append(data)
        if i % 1000 == 0:
            peak = max(peak, _rss_mib())
            if peak > rss_mb:
                print(f"==OOM== {peak:.0f} MiB", file=sys.stderr, flush=True)
                break
    print(f"stat::number_of_executed_units: {i + 1}", file=sys.stderr)
    print(f"stat::slowest_unit_time_sec: {slowest:.4f}", file=sys.stderr)
    print(f"stat::peak_rss_mb: {peak:.0f}", file=sys.stderr)
    print(f"stat::crashes: {crashes}", file=sys.stderr)
    sys.exit(1 if crashes else 0)


def run_target(name: str, args: argparse.Namespace) -> dict[str, Any]:
    log_path = args.out / f"{name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, __file__, "--worker", name, "--runs", str(args.runs),
           "--timeout-s", str(args.timeout_s), "--rss-limit-mb", str(args.rss_limit_mb),
           "--out", str(args.out), "--engine", args.engine,
           "--max-time-s", str(args.max_time_s), "--seed", str(args.seed)]  # fmt: skip
    t0 = time.perf_counter()
    with log_path.open("w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    wall = time.perf_counter() - t0
    text = log_path.read_text(errors="replace")

    def stat(key: str) -> float | None:
        m = re.findall(rf"stat::{key}:\s*([0-9.]+)", text)
        return float(m[-1]) if m else None

    runs = stat("number_of_executed_units")
    slow = stat("slowest_unit_time_sec")
    peak = stat("peak_rss_mb")
    timed = args.out / f"{name}.stats.json"
    if args.engine == "atheris" and timed.is_file():
        own = json.loads(timed.read_text())
        slow = round(own["slowest"], 4)
        peak = max(peak or 0.0, round(own["rss"], 1))
    crashes = len(re.findall(r"==CRASH==|ERROR: libFuzzer|Uncaught Python exception", text))
    timeouts = len(re.findall(r"==TIMEOUT==|ALARM: working on the last Unit", text))
    ooms = len(re.findall(r"==OOM==|out-of-memory", text))
    return {
        "target": name,
        "inputs": int(runs) if runs is not None else None,
        "crashes": crashes,
        "timeouts": timeouts,
        "out_of_memory": ooms,
        "slowest_input_s": slow,
        "peak_rss_mb": peak,
        "wall_s": round(wall, 1),
        "exit_code": rc,
        "log": str(log_path),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default="all", help="comma-separated names, or all")
    ap.add_argument("--runs", type=int, default=1_000_000, help="inputs per target")
    ap.add_argument("--timeout-s", type=int, default=1, help="longest an input may take")
    ap.add_argument("--rss-limit-mb", type=int, default=2048, help="memory bound per target")
    ap.add_argument(
        "--max-time-s", type=int, default=0, help="stop a target after this long (0: no limit)"
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path(tempfile.gettempdir()) / "gcs-fuzz",
        help="crashes, corpus, logs (default: $TMPDIR/gcs-fuzz)",
    )
    ap.add_argument("--engine", choices=("atheris", "random"), default="atheris")
    ap.add_argument(
        "--seed",
        type=int,
        default=0,
        help="--engine random: the generator's seed (another seed, other inputs; default 0)",
    )
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--replay", nargs=2, metavar=("TARGET", "FILE"), help="run one input")
    args = ap.parse_args(argv)
    args.out = args.out.resolve()
    if args.replay:
        name, path = args.replay
        _load_target(name, instrument=False)(Path(path).read_bytes())
        print("no failure")
        return 0
    if args.worker:
        if args.engine == "atheris":
            worker_atheris(
                args.worker, args.runs, args.timeout_s, args.rss_limit_mb, args.out, args.max_time_s
            )
        else:
            worker_random(
                args.worker,
                args.runs,
                args.timeout_s,
                args.rss_limit_mb,
                args.out,
                args.max_time_s,
                args.seed,
            )
        return 0
    names = TARGET_NAMES if args.targets == "all" else tuple(args.targets.split(","))
    unknown = set(names) - set(TARGET_NAMES)
    if unknown:
        ap.error(f"unknown target(s) {', '.join(sorted(unknown))}; known: {TARGET_NAMES}")
    results = []
    for name in names:
        res = run_target(name, args)
        results.append(res)
        if not args.json:
            print(f"{name:<16} inputs {res['inputs']}  crashes {res['crashes']}  timeouts"
                  f" {res['timeouts']}  oom {res['out_of_memory']}  slowest"
                  f" {res['slowest_input_s']} s  peak RSS {res['peak_rss_mb']} MiB"
                  f"  wall {res['wall_s']} s  (log {res['log']})", flush=True)  # fmt: skip
    if args.json:
        print(json.dumps(results, indent=1))
    ok = all(
        r["exit_code"] == 0 and not (r["crashes"] or r["timeouts"] or r["out_of_memory"])
        and r["inputs"] is not None and r["inputs"] >= args.runs
        for r in results
    )  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
