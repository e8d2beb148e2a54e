"""``gcs-guidance`` command line: ``bench`` now; ``run`` and ``sim`` land with the service issue."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gcs-guidance",
        description="Ground-station vision-based obstacle avoidance for fixed-wing MAVs.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmark one full planning cycle on three map kinds")
    bench.add_argument("--json", action="store_true", help="print the figures as JSON only")
    bench.add_argument("--views", type=int, default=200, help="number of replayed views")
    bench.add_argument("--repeats", type=int, default=5, help="timed passes over the views")
    bench.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench":
        from gcs_guidance.shell.bench import run_cli

        return run_cli(views=args.views, repeats=args.repeats, seed=args.seed, as_json=args.json)
    return 2


if __name__ == "__main__":
    sys.exit(main())
