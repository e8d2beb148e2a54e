"""Draw a body-frame map like the paper's Fig. 2 / Fig. 4 (matplotlib; imported lazily).

x (ahead) is drawn up and y (right wing) to the right, so the picture is what the MAV sees
from above with its nose up the page.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from gcs_guidance.core.planner import Footprint, PlanResult
from gcs_guidance.core.polar_map import MapGeometry
from gcs_guidance.core.uncertainty import ellipse_axes

_LEVEL_EDGE = ("0.55", "0.7", "0.82", "0.9")


def draw_map(
    ax: Any,
    geometry: MapGeometry,
    plan: PlanResult | None = None,
    obstacles: Sequence[Footprint] = (),
    k_sigma: float = 2.0,
    view_radius_m: float | None = None,
    title: str | None = None,
) -> None:
    """Cells by level (finer = darker outline), occupied cells shaded, obstacle points and
    their k-sigma ellipses, Dijkstra's path (dashed), the smoothed path and the goal."""
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Ellipse

    polys = geometry.cell_polygons()  # type: ignore[attr-defined]
    # Plot coordinates: (y, x) so that ahead is up.
    verts = [p[:, ::-1] for p in polys]
    levels = getattr(geometry, "cell_level", np.zeros(len(polys), dtype=int))
    edge = [_LEVEL_EDGE[min(int(lv), len(_LEVEL_EDGE) - 1)] for lv in levels]
    occ = plan.occupied if plan is not None else np.zeros(len(polys), dtype=bool)
    face = ["#f4a582" if o else "none" for o in occ]
    ax.add_collection(PolyCollection(verts, facecolors=face, edgecolors=edge, linewidths=0.5))
    for ob in obstacles:
        pts = ob.points_xy
        ax.plot(pts[:, 1], pts[:, 0], ".", color="k", ms=2)
        major, minor, ang = ellipse_axes(ob.cov_xy, k_sigma)
        c = pts.mean(axis=0)
        ax.add_patch(
            Ellipse(
                (c[1], c[0]),
                2 * major,
                2 * minor,
                angle=90.0 - np.degrees(ang),
                fill=False,
                color="tab:blue",
                lw=1.0,
            )
        )
    if plan is not None and plan.status == "ok":
        ax.plot(plan.path_xy[:, 1], plan.path_xy[:, 0], "--", color="0.4", lw=1, label="Dijkstra")
        ax.plot(
            plan.smoothed_xy[:, 1],
            plan.smoothed_xy[:, 0],
            "-",
            color="tab:red",
            lw=2,
            label="smoothed",
        )
    if plan is not None:
        g = plan.goal_xy
        r = float(np.hypot(*g))
        shown = g if r < geometry.radius_m else g / r * geometry.radius_m
        ax.plot(shown[1], shown[0], "+", color="tab:green", ms=12, mew=2, label="goal")
    ax.plot(0, 0, marker=(3, 0, 0), color="k", ms=10)
    lim = view_radius_m or geometry.radius_m
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("y body (m, right)")
    ax.set_ylabel("x body (m, ahead)")
    if title:
        ax.set_title(title)
