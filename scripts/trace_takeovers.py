"""Fly one lockstep ``gcs-guidance sim`` and print every avoidance transition; at each take-over
(into "avoiding"), every obstacle point that blocks AUTO's way: the figures behind
docs/evaluation.md, "Session 19: the far keep-out back as an experiment" (a developer's
diagnostic).

    python scripts/trace_takeovers.py FIELD.toml --seed 6 --command waypoint

FIELD.toml is a scenario file (``gcs-guidance eval`` writes each field to DIR/fields/). Each
blocking point: its range (m) and bearing (deg) in the planning frame, the remembered
obstacle it belongs to (id, hits, age in s, number of points, largest standard deviation in
m), and the true obstacle nearest it with the distance from its footprint (m).

It wraps ``AvoidanceEngine.on_frame`` and ``_transition`` to look at the engine; the flight
itself is the ordinary ``sim``.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from typing import Any

import numpy as np
from trace_obstacle import fly  # this folder is on the path of a script run from it

from gcs_guidance.core import engine as engine_module
from gcs_guidance.core.geometry import ned_to_unrolled_xy, unrolled_xy_to_ned
from gcs_guidance.evaluation.judge import point_footprint_distance_m
from virtual_obstacles.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("field", help="scenario TOML file")
    ap.add_argument("--seed", type=int, default=0, help="sim seed (default 0)")
    ap.add_argument("--command", choices=("roll", "waypoint"), default="waypoint")
    ap.add_argument("--report", default="takeover-report.json", help="the sim's report file")
    ap.add_argument("--config", help="a service configuration file (TOML) for the sim")
    args = ap.parse_args()
    solids = load_scenario(args.field).obstacles
    latest: dict[str, Any] = {}
    on_frame = engine_module.AvoidanceEngine.on_frame
    transition = engine_module.AvoidanceEngine._transition

    def framed(self: engine_module.AvoidanceEngine, tel: Any, depth: Any) -> Any:
        latest["tel"] = tel
        return on_frame(self, tel, depth)

    def traced(
        self: engine_module.AvoidanceEngine, t: float, state: str, why: str, events: Any
    ) -> Any:
        print(f"{t:7.1f} s  {self.state} -> {state}: {why}", flush=True)
        tel = latest.get("tel")
        wp = self.target()
        if state == "avoiding" and tel is not None and wp is not None and self._obstacles:
            cfg = self.config
            frame = tel.course_rad if cfg.plan_frame == "course" else tel.yaw_rad
            pos = np.array(tel.pos_ned[:2])
            goal = ned_to_unrolled_xy(np.array(wp.pos_ned[:2]) - pos, frame)
            ptel = replace(tel, yaw_rad=frame)
            reach = cfg.horizons()[0]
            way = self._auto_path_xy(ptel, goal, reach)
            if way is None:
                way = np.stack([np.zeros(2), self._clip_to_map(goal, reach)])
            points, near = self._near_path(way, 0.0)
            owners = [ob for ob in self._obstacles for _ in range(ob.points_xy.shape[0])]
            for i in np.flatnonzero(near):
                ob = owners[i]
                ne = unrolled_xy_to_ned(points[i][None, :], frame)[0] + pos
                gaps = [point_footprint_distance_m(o, ne[0], ne[1]) for o in solids]
                k = int(np.argmin(gaps))
                print(
                    f"          point {math.hypot(*points[i]):5.0f} m at"
                    f" {math.degrees(math.atan2(points[i][1], points[i][0])):5.0f} deg"
                    f"  memory {ob.id}: {ob.hits} hits, {t - ob.first_seen_s:.1f} s old,"
                    f" {ob.points_xy.shape[0]} points, sigma {ob.sigma_max_m:.1f} m"
                    f"  true {solids[k].id} {gaps[k]:.1f} m",
                    flush=True,
                )
        return transition(self, t, state, why, events)

    engine_module.AvoidanceEngine.on_frame = framed  # type: ignore[method-assign]
    engine_module.AvoidanceEngine._transition = traced  # type: ignore[method-assign]
    fly(args)


if __name__ == "__main__":
    main()
