#!/usr/bin/env python3
"""Soak: a lockstep ``sim`` of a long looping mission through a forest field.

    .venv/bin/python scripts/soak.py [--minutes 120] [--seed 0] [--sample-s 60] [--json]
                                     [--quiet] [--tracemalloc [--trace-frames N]]

The field is the ``forest`` family's (seed ``--seed``, west to east, 1 km); the mission loops
round it (east through the trees, back north of them) for about ``--minutes`` of flight, then
ends at a goal west of the start. While it flies, every camera frame checks the obstacle
memory against the forgetting rule of ``gcs_guidance.core.tracking`` (no obstacle kept
whose points are all more than ``forget_behind_m`` behind, whose nearest point is beyond
``forget_range_m``, unseen for more than ``max_age_s`` or missed ``max_misses`` times), and
every ``--sample-s`` of simulated time records the resident memory (VmRSS), printed as it
goes (stderr; ``--quiet`` does not). Afterwards: asyncio tasks still alive and file
descriptors (sockets included) against the count before, and the size of the flight's
records (the service's and the sim's) at the end.

Prints the figures; exit 0 when RSS stays within 10 % of its value after the warm-up (the
first sample past 10 % of the flight), the forgetting rule held at every frame, and no task
or descriptor leaked.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: RSS may grow at most this much (fraction) from the warm-up sample to the end.
RSS_TOLERANCE = 0.10
#: Lap: east through the field, north round it, back west, south to the start line.
LAP_NE = ((0.0, 1100.0), (350.0, 1100.0), (350.0, -100.0), (0.0, -100.0))
LAP_M = 1200.0 + 350.0 + 1200.0 + 350.0
GOAL_NE = (0.0, -400.0)


def rss_kib() -> int:
    """Resident set size of this process (KiB), from /proc/self/status."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_fds() -> list[str]:
    """What this process's descriptors point at (``socket:[...]``, files, pipes)."""
    out = []
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            out.append(os.readlink(f"/proc/self/fd/{fd}"))
    return sorted(out)


def build_scenario(minutes: float, seed: int, directory: Path) -> tuple[Path, int]:
    """A forest field with a looping mission of about ``minutes`` of flight (TOML path, laps)."""
    from virtual_obstacles.families import generate
    from virtual_obstacles.scenario import parse_scenario, scenario_to_toml

    base = generate("forest", seed, bearing_deg=90.0, length_m=1000.0)
    down = base.vehicle.start_ned[2]
    lap_s = LAP_M / base.vehicle.airspeed_mps * 1.1  # turns and avoidance detours
    laps = max(1, math.ceil(minutes * 60.0 / lap_s))
    wps = [(n, e, down) for _ in range(laps) for n, e in LAP_NE]
    wps.append((GOAL_NE[0], GOAL_NE[1], down))
    scenario = replace(
        base,
        name=f"soak-forest-{seed}",
        description=f"soak: {laps} laps round forest seed {seed}",
        waypoints_ned=tuple(wps),
    )
    path = directory / f"soak-forest-{seed}.toml"
    path.write_text(scenario_to_toml(scenario), encoding="utf-8")
    parse_scenario(path.read_text(encoding="utf-8"), str(path))  # valid, or fail here
    return path, laps


@dataclass
class SoakMonitor:
    """Samples memory and checks the obstacle memory while the sim flies."""

    sample_s: float
    samples: list[tuple[float, int, int]] = field(default_factory=list)  # (t, rss, tracked)
    frames: int = 0
    max_tracked: int = 0
    max_points: int = 0
    violations: list[str] = field(default_factory=list)
    trace_from_s: float | None = None  # start tracemalloc at this sim time (None: never)
    trace_frames: int = 1
    trace: Any = None
    progress: bool = False
    _next_sample_s: float = 0.0

    def attach(self, sitl: Any, service: Any) -> None:
        self.service = service
        self.sitl = sitl
        service.frame_listeners.append(self.on_frame)
        sitl.on_step(self.on_step)

    def on_step(self) -> None:
        t = self.sitl.autopilot.time_s
        if t >= self._next_sample_s:
            self._next_sample_s = t + self.sample_s
            tracked = len(self.service.engine.memory.obstacles)
            rss = rss_kib()
            self.samples.append((t, rss, tracked))
            if self.progress:
                line = f"t={t:7.0f} s  RSS {rss / 1024:6.1f} MiB  tracked {tracked}"
                print(line, file=sys.stderr, flush=True)
            if self.trace_from_s is not None and t >= self.trace_from_s and self.trace is None:
                import tracemalloc

                tracemalloc.start(self.trace_frames)
                self.trace = tracemalloc.take_snapshot()

    def growth(self, top: int = 12) -> list[str]:
        """Where the Python heap grew since tracing began (``--tracemalloc``): by line, or
        by call stack (innermost last) with ``--trace-frames`` above 1."""
        import tracemalloc

        if self.trace is None or not tracemalloc.is_tracing():
            return []
        now = tracemalloc.take_snapshot()
        tracemalloc.stop()
        if self.trace_frames <= 1:
            return [str(st) for st in now.compare_to(self.trace, "lineno")[:top]]
        out = []
        for st in now.compare_to(self.trace, "traceback")[:top]:
            where = " <- ".join(f"{f.filename.rsplit('/', 2)[-1]}:{f.lineno}" for f in st.traceback)
            out.append(f"{st.size_diff / 1024:+.0f} KiB ({st.count_diff:+d} blocks): {where}")
        return out

    def on_frame(self, _result: Any) -> None:
        self.frames += 1
        engine = self.service.engine
        cfg = engine.config.memory
        mem = engine.memory
        now = mem.pose.time_s if mem.pose is not None else 0.0
        obs = mem.obstacles
        self.max_tracked = max(self.max_tracked, len(obs))
        self.max_points = max(self.max_points, sum(ob.points_xy.shape[0] for ob in obs))
        for ob in obs:
            pts = ob.points_xy
            why = None
            if pts.shape[0] and bool((pts[:, 0] < -cfg.forget_behind_m).all()):
                why = "all points behind"
            elif pts.shape[0] and float(min(map(math.hypot, pts[:, 0], pts[:, 1]))) > (
                cfg.forget_range_m
            ):
                why = "beyond forget_range_m"
            elif now - ob.last_seen_s > cfg.max_age_s:
                why = "older than max_age_s"
            elif ob.misses >= cfg.max_misses:
                why = "missed max_misses times"
            elif pts.shape[0] > cfg.max_points:
                why = "more than max_points"
            if why is not None and len(self.violations) < 20:
                self.violations.append(f"t={now:.1f} s obstacle {ob.id}: {why}")


def records(result: Any) -> dict[str, int]:
    """How much the flight kept until its end: the service's records and the sim's."""
    stats = result.service.stats
    return {
        "service_trajectory_rows": len(stats.trajectory),
        "service_frame_ms_held": len(stats.frame_ms),
        "service_latency_ms_held": len(stats.latency_ms),
        "service_transitions": len(stats.transitions),
        "service_mode_changes": len(stats.mode_changes),
        "sim_snapshots": len(result.snapshots),
        "sim_true_track_rows": len(result.true_track_ned),
        "sim_transition_plans": len(result.report.get("transition_plans", [])),
    }


async def soak(
    minutes: float,
    seed: int,
    sample_s: float,
    tracemalloc_from_s: float | None = None,
    *,
    trace_frames: int = 1,
    progress: bool = False,
    plot_snapshots: bool = True,
) -> dict[str, Any]:
    from gcs_guidance.shell.sim import SimOptions, run_sim

    with tempfile.TemporaryDirectory(prefix="gcs-soak-") as tmp:
        path, laps = build_scenario(minutes, seed, Path(tmp))
        gc.collect()
        this = asyncio.current_task()
        tasks_before = {t for t in asyncio.all_tasks() if t is not this}
        fds_before = open_fds()
        monitor = SoakMonitor(
            sample_s, trace_from_s=tracemalloc_from_s, trace_frames=trace_frames, progress=progress
        )
        wall0 = time.perf_counter()
        result = await run_sim(
            SimOptions(
                scenario=str(path),
                seed=seed,
                on_started=monitor.attach,
                sitl_params={},
                # The sim keeps a frame every 4 s for the plot (``--plot``) as long as it flies.
                snapshot_period_s=4.0 if plot_snapshots else math.inf,
            )
        )
        wall_s = time.perf_counter() - wall0
        report = result.report
        heap_growth = monitor.growth()  # with the sim's records still alive: they count too
        kept = records(result)
        del result  # the sim's own records (track, snapshots) are not the service's memory
        for _ in range(3):
            await asyncio.sleep(0)
        gc.collect()
        tasks_after = {t for t in asyncio.all_tasks() if t is not this} - tasks_before
        fds_after = open_fds()
    rss = [s[1] for s in monitor.samples]
    flight_s = float(report["sim_time_s"])
    warm = next((s for s in monitor.samples if s[0] >= 0.1 * flight_s), monitor.samples[0])
    end = monitor.samples[-1]
    growth = (end[1] - warm[1]) / warm[1]
    leaked_fds = sorted(set(fds_after) - set(fds_before))
    return {
        "scenario": report["scenario"],
        "laps": laps,
        "sim_time_s": flight_s,
        "wall_time_s": round(wall_s, 1),
        "reached_goal": report["reached_goal"],
        "collisions": report["collisions"],
        "transitions": len(report["transitions"]),
        "frames": monitor.frames,
        "rss_kib": {
            "warm_up_at_s": round(warm[0], 1),
            "warm_up": warm[1],
            "end": end[1],
            "min": min(rss),
            "max": max(rss),
            "growth": round(growth, 4),
        },
        "rss_samples": [[round(t, 1), r, n] for t, r, n in monitor.samples],
        "obstacles": {
            "max_tracked": monitor.max_tracked,
            "max_points": monitor.max_points,
            "forgetting_rule_violations": monitor.violations,
        },
        "heap_growth": heap_growth,
        "records": kept,
        "leaked_tasks": [repr(t) for t in tasks_after],
        "fds": {"before": len(fds_before), "after": len(fds_after), "leaked": leaked_fds},
    }


def verdict(out: dict[str, Any]) -> list[str]:
    problems = []
    if out["rss_kib"]["growth"] > RSS_TOLERANCE:
        problems.append(f"RSS grew {out['rss_kib']['growth']:.1%} after the warm-up")
    if out["obstacles"]["forgetting_rule_violations"]:
        problems.append("forgetting rule broken")
    if out["leaked_tasks"]:
        problems.append(f"{len(out['leaked_tasks'])} leaked tasks")
    if out["fds"]["leaked"] or out["fds"]["after"] > out["fds"]["before"]:
        problems.append(f"leaked descriptors: {out['fds']['leaked']}")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=120.0, help="flight length (default 120)")
    ap.add_argument("--seed", type=int, default=0, help="forest field seed (default 0)")
    ap.add_argument("--sample-s", type=float, default=60.0, help="RSS sample period, sim s")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--quiet", action="store_true", help="no RSS line per sample on stderr")
    ap.add_argument(
        "--no-plot-snapshots",
        action="store_true",
        help="keep no frames for a plot (tells the sim's own records from the service's)",
    )
    ap.add_argument(
        "--trace-frames",
        type=int,
        default=1,
        help="with --tracemalloc: call-stack depth (default 1: by line; 8: who keeps it)",
    )
    ap.add_argument(
        "--tracemalloc",
        action="store_true",
        help="trace the Python heap from the warm-up on and print where it grew (slower)",
    )
    args = ap.parse_args(argv)
    trace_from = 0.1 * args.minutes * 60.0 if args.tracemalloc else None
    out = asyncio.run(
        soak(
            args.minutes,
            args.seed,
            args.sample_s,
            trace_from,
            trace_frames=args.trace_frames,
            progress=not args.quiet,
            plot_snapshots=not args.no_plot_snapshots,
        )
    )
    problems = verdict(out)
    if args.json:
        print(json.dumps({**out, "problems": problems}, indent=1))
    else:
        r, o, f = out["rss_kib"], out["obstacles"], out["fds"]
        print(f"soak {out['scenario']}: {out['laps']} laps, {out['sim_time_s'] / 60:.1f} min"
              f" flown in {out['wall_time_s'] / 60:.1f} min wall, reached goal"
              f" {out['reached_goal']}, {out['collisions']} collisions,"
              f" {out['transitions']} avoidance transitions, {out['frames']} frames")  # fmt: skip
        print(f"RSS: {r['warm_up'] / 1024:.1f} MiB at t={r['warm_up_at_s']:.0f} s (warm-up) ->"
              f" {r['end'] / 1024:.1f} MiB at the end ({r['growth']:+.1%}); min"
              f" {r['min'] / 1024:.1f}, max {r['max'] / 1024:.1f} MiB")  # fmt: skip
        print(f"obstacles tracked: max {o['max_tracked']} ({o['max_points']} points);"
              f" forgetting-rule violations: {len(o['forgetting_rule_violations'])}")  # fmt: skip
        print(f"leaked tasks: {len(out['leaked_tasks'])}; fds before {f['before']}, after"
              f" {f['after']}, leaked {f['leaked']}")  # fmt: skip
        print("kept at the end: " + ", ".join(f"{k} {v}" for k, v in out["records"].items()))
        for line in out["heap_growth"]:
            print(f"heap growth: {line}")
        for p in problems:
            print(f"FAIL: {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
