"""``gcs-guidance``: ``run`` (alongside an autopilot link), ``sim`` (with the SITL stub) and
``bench`` (the planning-cycle benchmark)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.errors import ConfigError, GuidanceError


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _mqtt_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mqtt",
        metavar="URL",
        help="MQTT broker, mqtt://user:pass@host:1883 (mqtts:// for TLS); off if unset."
        " Options: ?keepalive=S&ca_file=PEM&insecure=1&client_id=ID. From the environment:"
        " MQTT_USERNAME / MQTT_PASSWORD (when the URL has no user), MQTT_CA_FILE,"
        " MQTT_TLS_INSECURE",
    )
    p.add_argument("--mqtt-prefix", help="topic prefix (default gcs/<vehicle-id>/)")
    p.add_argument(
        "--vehicle-id", help="vehicle id in topics (default sys<--target-system>, else sys1)"
    )


def _mqtt_settings(args: argparse.Namespace) -> object:
    if not args.mqtt:
        return None
    from gcs_guidance.shell.mqtt import MqttSettings

    return MqttSettings.from_url(args.mqtt, prefix=args.mqtt_prefix, vehicle_id=args.vehicle_id)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gcs-guidance",
        description="Ground-station vision-based obstacle avoidance for fixed-wing MAVs.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="guide a vehicle on a MAVLink link")
    run.add_argument(
        "--connect",
        required=True,
        help="udpin:0.0.0.0:14550, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:..., /dev/ttyUSB0,57600",
    )
    run.add_argument("--scenario", required=True, help="virtual obstacles: name or TOML file")
    run.add_argument("--command", choices=("roll", "waypoint"), default="roll", dest="mode")
    run.add_argument("--config", type=Path, help="service TOML (see gcs_guidance.shell.config)")
    run.add_argument("--tlog", type=Path, help="directory for the .tlog of all packets")
    run.add_argument("--target-system", type=int, help="vehicle sysid (default: first seen)")
    run.add_argument("--sysid", type=int, help="our GCS sysid (default 255)")
    _mqtt_args(run)
    run.add_argument(
        "--status-file", type=Path, help="rewrite this JSON status every second (see 'health')"
    )
    run.add_argument("-v", "--verbose", action="store_true")

    health = sub.add_parser("health", help="exit 0 if a running service's status is fresh")
    health.add_argument("--status-file", type=Path, required=True)
    health.add_argument("--max-age", type=_positive, default=10.0, help="seconds (default 10)")
    health.add_argument(
        "--require-link", action="store_true", help="also fail unless the vehicle link is ok"
    )

    sim = sub.add_parser("sim", help="fly a scenario against the in-repo SITL stub")
    sim.add_argument("--scenario", default="paper-sim")
    sim.add_argument(
        "--pacing",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep (default): the SITL steps only once the service has handled each step,"
        " as fast as the CPU allows, the same flight for the same seed; realtime: the SITL"
        " follows the wall clock times --speedup (demos, latency figures)",
    )
    sim.add_argument(
        "--speedup",
        type=_positive,
        default=10.0,
        help="simulated seconds per wall second with --pacing realtime (default 10)",
    )
    sim.add_argument(
        "--command-delay",
        type=float,
        metavar="S",
        help="telemetry-to-command delay in vehicle seconds (default 0.1 in lockstep, the"
        " delay of a ground station on a telemetry radio; 0 in real time)",
    )
    sim.add_argument("--command", choices=("roll", "waypoint"), default="roll", dest="mode")
    sim.add_argument("--report", type=Path, default=Path("report.json"))
    sim.add_argument("--plot", type=Path, help="PNG like the paper's Fig. 4/5")
    sim.add_argument("--tlog", type=Path, help="directory for the .tlog")
    sim.add_argument("--seed", type=int, default=0, help="camera noise seed")
    sim.add_argument("--time-limit", type=_positive, help="simulated seconds (default: auto)")
    sim.add_argument("--config", type=Path, help="service TOML")
    _mqtt_args(sim)
    sim.add_argument("-q", "--quiet", action="store_true")

    ev = sub.add_parser(
        "eval",
        help="fly generated fields in lockstep and judge each flight from the vehicle's telemetry",
        description="Fly every (family, seed, command mode) in lockstep, judge it from the"
        " vehicle's own GLOBAL_POSITION_INT against the true solids, print a table per family"
        " and write DIR/summary.json, DIR/worst.png, DIR/fields/*.toml and DIR/runs/*/"
        " (report.json and tlog). Exit 0 only when every run reached the goal with no"
        " collision.",
    )
    ev.add_argument(
        "--families",
        metavar="LIST",
        help="comma-separated families (see 'gcs-obstacles generate --list'), plus 'shipped'"
        " for the shipped scenarios (default: every family and shipped)",
    )
    ev.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 or 0,3,5 (default 0-19)")
    ev.add_argument(
        "--command",
        choices=("roll", "waypoint", "both"),
        default="both",
        dest="mode",
        help="command mode(s) to fly (default both)",
    )
    ev.add_argument("--jobs", type=int, default=2, help="parallel flights (default 2)")
    ev.add_argument("--out", type=Path, default=Path("eval-out"), help="output directory")
    ev.add_argument("--config", type=Path, help="service TOML every run flies with")
    ev.add_argument("--json", action="store_true", help="print the summary as JSON")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")

    bench = sub.add_parser("bench", help="benchmark one full planning cycle on three map kinds")
    bench.add_argument("--json", action="store_true", help="print the figures as JSON only")
    bench.add_argument("--views", type=int, default=200, help="number of replayed views")
    bench.add_argument("--repeats", type=int, default=5, help="timed passes over the views")
    bench.add_argument("--seed", type=int, default=0)
    return parser


def _engine(mode: str, config: Path | None) -> tuple[EngineConfig, object]:
    from gcs_guidance.shell.config import load_config

    file_cfg = load_config(config, EngineConfig(command=mode))  # type: ignore[arg-type]
    return file_cfg.engine, file_cfg


async def _run_service(args: argparse.Namespace) -> int:
    from gcs_guidance.shell.config import FileConfig
    from gcs_guidance.shell.service import GuidanceService, ServiceConfig
    from virtual_obstacles.scenario import load_scenario

    engine, file_cfg = _engine(args.mode, args.config)
    assert isinstance(file_cfg, FileConfig)
    scenario = load_scenario(args.scenario)
    service = GuidanceService(
        ServiceConfig(
            connect=args.connect,
            scenario=scenario,
            engine=engine,
            target_system=args.target_system,
            sysid=args.sysid if args.sysid is not None else file_cfg.sysid,
            tlog_dir=args.tlog,
            link_timeout_s=file_cfg.link_timeout_s,
            roll_rate_hz=file_cfg.roll_rate_hz,
            mqtt=_mqtt_settings(args),
            status_file=args.status_file,
        )
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await service.run(stop)
    return 0


async def _run_sim(args: argparse.Namespace) -> int:
    from gcs_guidance.shell.sim import SimOptions, print_summary, run_sim, write_plot

    engine, file_cfg = _engine(args.mode, args.config)
    link_timeout_s = getattr(file_cfg, "link_timeout_s", 3.0)
    result = await run_sim(
        SimOptions(
            scenario=args.scenario,
            speedup=args.speedup,
            pacing=args.pacing,
            command_delay_s=args.command_delay,
            engine=engine,
            seed=args.seed,
            tlog_dir=args.tlog,
            time_limit_s=args.time_limit,
            progress=not args.quiet,
            mqtt=_mqtt_settings(args),
            link_timeout_s=link_timeout_s,
        )
    )
    args.report.write_text(json.dumps(result.report, indent=1) + "\n", encoding="utf-8")
    if args.plot is not None:
        write_plot(result, args.plot)
    print_summary(result.report)
    print(f"report: {args.report}" + (f", plot: {args.plot}" if args.plot else ""))
    return 0 if result.report["reached_goal"] and result.report["collisions"] == 0 else 1


def _eval(args: argparse.Namespace) -> int:
    from gcs_guidance.evaluation.runner import (
        COMMANDS,
        SHIPPED,
        evaluate,
        parse_seeds,
        split_list,
    )
    from virtual_obstacles.families import FAMILIES

    if args.jobs < 1:
        raise ConfigError(f"--jobs: must be >= 1, got {args.jobs}")
    families = split_list(args.families, [*FAMILIES, SHIPPED])
    commands = list(COMMANDS) if args.mode == "both" else [args.mode]
    engine, _ = _engine("roll", args.config)
    return evaluate(
        families,
        parse_seeds(args.seeds),
        commands,
        args.out,
        jobs=args.jobs,
        as_json=args.json,
        progress=not args.no_progress,
        engine=engine,
    )


def _health(path: Path, max_age_s: float, require_link: bool) -> int:
    import time

    try:
        age = time.time() - path.stat().st_mtime
        status = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        print(f"unhealthy: {path}: {err}")
        return 1
    if age > max_age_s:
        print(f"unhealthy: status is {age:.0f} s old")
        return 1
    if require_link and status.get("link") != "ok":
        print(f"unhealthy: link {status.get('link')}")
        return 1
    print(f"healthy: link {status.get('link')}, avoidance {status.get('avoidance')}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    if args.command in ("sim", "bench"):
        logging.getLogger().setLevel(logging.WARNING)
    try:
        if args.command == "bench":
            from gcs_guidance.shell.bench import run_cli

            return run_cli(
                views=args.views, repeats=args.repeats, seed=args.seed, as_json=args.json
            )
        if args.command == "run":
            return asyncio.run(_run_service(args))
        if args.command == "health":
            return _health(args.status_file, args.max_age, args.require_link)
        if args.command == "sim":
            return asyncio.run(_run_sim(args))
        if args.command == "eval":
            return _eval(args)
    except (ConfigError, GuidanceError) as err:
        print(f"gcs-guidance: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ValueError as err:  # ScenarioError and friends from virtual_obstacles
        print(f"gcs-guidance: {err}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    sys.exit(main())
