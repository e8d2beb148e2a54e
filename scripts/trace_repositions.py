"""Fly one lockstep ``gcs-guidance sim`` in waypoint mode and print, every frame of a time
window while avoiding, the plan and the DO_REPOSITION target: the figures behind
docs/evaluation.md, "Session 21" (a developer's diagnostic).

    python scripts/trace_repositions.py FIELD.toml --seed 8 --from 40 --to 56

FIELD.toml is a scenario file (``gcs-guidance eval`` writes each field to DIR/fields/). Each
line: vehicle time (s), position (NED north, east; m), course (deg), the smoothed plan's
next three corners (NED, m; one corner only: no path, the escape or least-risk heading),
the farthest clear point along the plan, the DO_REPOSITION points sent this frame (the
aim point, on the ray through the target) and the target in force.

It wraps ``AvoidanceEngine._reposition`` to look at the engine; the flight itself is the
ordinary ``sim``.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np
from trace_obstacle import fly  # this folder is on the path of a script run from it

from gcs_guidance.core import engine as engine_module


def _ne(point: Any) -> str:
    return "-" if point is None else f"({point[0]:.0f}, {point[1]:.0f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("field", help="scenario TOML file")
    ap.add_argument("--seed", type=int, default=0, help="sim seed (default 0)")
    ap.add_argument("--from", dest="t0", type=float, default=0.0, help="window start (s)")
    ap.add_argument("--to", dest="t1", type=float, default=math.inf, help="window end (s)")
    ap.add_argument("--config", help="a --config file for the sim")
    ap.add_argument("--report", default="repositions-report.json", help="sim report path")
    args = ap.parse_args()
    args.command = "waypoint"

    original = engine_module.AvoidanceEngine._reposition

    def traced(self: engine_module.AvoidanceEngine, tel: engine_module.Telemetry) -> Any:
        sent = original(self, tel)
        if args.t0 <= tel.time_s <= args.t1:
            far = self._farthest_clear_point(tel, self.config.reposition_min_m)
            corners = " ".join(_ne(p) for p in self._path_ned[1:4, :2])
            aims = " ".join(_ne(r.pos_ned) for r in sent) or "-"
            print(
                f"{tel.time_s:7.2f} s  pos {_ne(tel.pos_ned)}  course "
                f"{math.degrees(tel.course_rad):6.1f}  plan {corners}  farthest clear "
                f"{_ne(far)}  sent {aims}  in force {_ne(self._last_reposition)}"
            )
        return sent

    engine_module.AvoidanceEngine._reposition = traced  # type: ignore[method-assign]
    np.set_printoptions(precision=1, suppress=True)
    fly(args)


if __name__ == "__main__":
    main()
