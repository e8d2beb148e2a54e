"""Fly one lockstep ``gcs-guidance sim`` and print, every half second of a time window, where
one of the scenario's true obstacles lies from the vehicle and what obstacle memory holds of
it: the figures behind docs/evaluation.md, "Session 14" (a developer's diagnostic).

    python scripts/trace_obstacle.py FIELD.toml --obstacle C01 --seed 37 \\
        --command waypoint --from 55 --to 73

FIELD.toml is a scenario file (``gcs-guidance eval`` writes each field to DIR/fields/).
Each line: vehicle time (s), position (NED north, east; m), heading and course (deg), the
obstacle's centre range (m) and bearing from the nose (deg; the camera looks along the
nose, 60 deg wide), then of memory's obstacles the one with a point nearest that centre:
that distance (m), its number of points and its largest standard deviation (m); then the
engine's state and the DO_REPOSITION target in force (NED, waypoint mode).

It wraps ``AvoidanceEngine.on_frame`` to look at the engine after each frame; the flight
itself is the ordinary ``sim``.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from typing import Any

import numpy as np

from gcs_guidance.core import engine as engine_module
from gcs_guidance.core.geometry import unrolled_xy_to_ned
from gcs_guidance.shell import cli


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("field", help="scenario TOML file")
    ap.add_argument("--obstacle", required=True, help="the obstacle's id in the file")
    ap.add_argument("--seed", type=int, default=0, help="sim seed (default 0)")
    ap.add_argument("--command", choices=("roll", "waypoint"), default="waypoint")
    ap.add_argument("--from", dest="t0", type=float, default=0.0, help="window start (s)")
    ap.add_argument("--to", dest="t1", type=float, default=math.inf, help="window end (s)")
    ap.add_argument("--report", default="trace-report.json", help="the sim's report file")
    ap.add_argument("--config", help="a service configuration file (TOML) for the sim")
    args = ap.parse_args()

    with open(args.field, "rb") as f:
        field = tomllib.load(f)
    ids = {o["id"]: o for o in field["obstacles"]}
    if args.obstacle not in ids:
        ap.error(f"{args.field}: no obstacle {args.obstacle!r} (ids: {', '.join(ids)})")
    centre = np.array(ids[args.obstacle]["center_ne"], dtype=np.float64)
    on_frame = engine_module.AvoidanceEngine.on_frame

    def traced(self: engine_module.AvoidanceEngine, tel: Any, depth: Any) -> Any:
        result = on_frame(self, tel, depth)
        if args.t0 <= tel.time_s <= args.t1 and round(tel.time_s * 10) % 5 == 0:
            pos = np.array(tel.pos_ned[:2])
            rel = centre - pos
            bearing = math.degrees(math.atan2(rel[1], rel[0]) - tel.yaw_rad)
            nearest = None
            for ob in self.memory.obstacles:
                ne = unrolled_xy_to_ned(ob.points_xy, tel.yaw_rad) + pos
                d = float(np.min(np.hypot(ne[:, 0] - centre[0], ne[:, 1] - centre[1])))
                if nearest is None or d < nearest[0]:
                    sigma = math.sqrt(max(float(np.max(np.linalg.eigvalsh(ob.cov_xy))), 0.0))
                    nearest = (d, ob.points_xy.shape[0], sigma)
            memory = "none"
            if nearest is not None:
                memory = f"{nearest[0]:.1f} m, {nearest[1]} points, sigma {nearest[2]:.1f} m"
            target = self._last_reposition
            heading, course = math.degrees(tel.yaw_rad), math.degrees(tel.course_rad)
            off_nose = (bearing + 180.0) % 360.0 - 180.0
            print(
                f"{tel.time_s:6.1f} s  pos ({pos[0]:.0f}, {pos[1]:.0f})"
                f"  heading {heading:6.1f}  course {course:6.1f}"
                f"  {args.obstacle} {math.hypot(*rel):5.1f} m at {off_nose:6.1f} deg"
                f"  memory: {memory}  {self.state}"
                + ("" if target is None else f"  target ({target[0]:.0f}, {target[1]:.0f})"),
                flush=True,
            )
        return result

    engine_module.AvoidanceEngine.on_frame = traced  # type: ignore[method-assign]
    fly(args)


def fly(args: argparse.Namespace) -> None:
    """The ordinary lockstep ``sim`` of ``args.field`` (with the engine as patched), quiet;
    also ``scripts/trace_takeovers.py``'s."""
    sim = ["sim", "--scenario", args.field, "--command", args.command, "--seed", str(args.seed)]
    if getattr(args, "config", None):
        sim += ["--config", args.config]
    cli.main([*sim, "--report", args.report, "-q"])


if __name__ == "__main__":
    main()
