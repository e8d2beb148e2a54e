"""Command line of the virtual_obstacles package (placeholder until its issue lands)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gcs-obstacles")
    parser.parse_args(argv)
    parser.print_help()
    return 0
