"""Draw a body-frame map like the paper's Fig. 2 / Fig. 4 (matplotlib; imported lazily).

x (ahead) is drawn up and y (right wing) to the right, so the picture is what the MAV sees
from above with its nose up the page.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_guidance.core.planner import Footprint, PlanResult
from gcs_guidance.core.polar_map import MapGeometry
from gcs_guidance.core.uncertainty import ellipse_axes

FloatArray = NDArray[np.float64]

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
                lw=1.2,
                zorder=3,  # over the detections it summarises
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


# -- legends and the overview map (sim's run.png) ------------------------------------------

OCCUPIED_FACE = "#f4a582"
ELLIPSE_COLOUR = "tab:blue"
#: Marker and colour of each vehicle mode where it was entered along the flown path.
MODE_STYLE = {"GUIDED": ("D", "tab:orange"), "AUTO": ("o", "tab:blue")}
OTHER_MODE_STYLE = ("X", "tab:purple")


def polar_legend_handles(k_sigma: float = 2.0) -> list[Any]:
    """Proxy artists naming what ``draw_map`` draws, for one legend shared by the panels."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=OCCUPIED_FACE, edgecolor="0.55", lw=0.5, label="occupied cell"),
        Patch(facecolor="none", edgecolor="0.55", lw=0.5, label="map cell (finer = darker)"),
        Line2D([], [], ls="none", marker=".", color="k", ms=4, label="detections"),
        Patch(
            facecolor="none",
            edgecolor=ELLIPSE_COLOUR,
            lw=1.0,
            label=f"{k_sigma:g}\N{GREEK SMALL LETTER SIGMA} uncertainty ellipse",
        ),
        Line2D([], [], ls="--", color="0.4", lw=1, label="raw path (Dijkstra)"),
        Line2D([], [], ls="-", color="tab:red", lw=2, label="smoothed path"),
        Line2D([], [], ls="none", marker="+", color="tab:green", ms=10, mew=2, label="goal"),
        Line2D([], [], ls="none", marker=(3, 0, 0), color="k", ms=8, label="MAV (nose up)"),
    ]


def mode_style(mode: str) -> tuple[str, str]:
    """(marker, colour) of a mode change to ``mode`` on the overview."""
    return MODE_STYLE.get(mode, OTHER_MODE_STYLE)


def position_at(track: FloatArray, t_s: float) -> tuple[float, float] | None:
    """(north, east) of a ``(N, 4)`` track ``[t_s, north, east, down]`` at ``t_s`` (linear),
    None outside it."""
    if len(track) == 0 or not track[0, 0] <= t_s <= track[-1, 0]:
        return None
    return (
        float(np.interp(t_s, track[:, 0], track[:, 1])),
        float(np.interp(t_s, track[:, 0], track[:, 2])),
    )


def draw_overview(
    ax: Any,
    obstacles: Sequence[tuple[str, FloatArray]],
    route_ne: FloatArray,
    track: FloatArray,
    mode_changes: Sequence[tuple[float, str]] = (),
    moments: Sequence[tuple[float, float, str]] = (),
) -> list[Any]:
    """A Fig. 5-like map, east right and north up: each obstacle footprint (``(id,
    (K, 2) north/east vertices)``) labelled with its id, the mission ``route_ne`` (start
    first), the flown ``track`` (``[t_s, north, east, down]`` rows), a marker wherever the
    vehicle entered a mode (``mode_changes``: ``(t_s, mode)``; the first, the mode it
    started in, is not a change), and numbered ``moments`` (``(north, east, label)``).
    Returns the obstacle patches. The legend goes below the axes, where it covers nothing."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    patches = []
    for ob_id, ring_ne in obstacles:
        ring = np.asarray(ring_ne, dtype=float)
        patch = Polygon(ring[:, ::-1], closed=True, facecolor="0.5", edgecolor="0.3", lw=0.5)
        ax.add_patch(patch)
        patches.append(patch)
        top = int(np.argmax(ring[:, 0]))
        ax.annotate(
            ob_id,
            (float(ring[:, 1].mean()), float(ring[top, 0])),
            xytext=(0, 1.5),
            textcoords="offset points",
            ha="center",
            va="bottom",
            fontsize=6,
            color="0.2",
            bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.7},
            zorder=3,
        )
    ax.plot(route_ne[:, 1], route_ne[:, 0], "k--", lw=1, label="waypoint path")
    if len(track):
        ax.plot(track[:, 2], track[:, 1], "-", color="tab:red", lw=1.5, label="flown path")
    ax.plot(route_ne[0, 1], route_ne[0, 0], "s", color="tab:blue", ms=7, label="start")
    ax.plot(route_ne[-1, 1], route_ne[-1, 0], "+", color="tab:green", ms=14, mew=3, label="goal")
    seen: dict[str, Any] = {}
    for t_s, mode in list(mode_changes)[1:]:
        at = position_at(track, t_s)
        if at is None:
            continue
        marker, colour = mode_style(mode)
        ax.plot(at[1], at[0], marker, color=colour, mec="k", mew=0.5, ms=6, zorder=4)
        seen.setdefault(
            mode,
            Line2D(
                [],
                [],
                ls="none",
                marker=marker,
                color=colour,
                mec="k",
                mew=0.5,
                ms=6,
                label=f"mode \N{RIGHTWARDS ARROW} {mode}",
            ),
        )
    for north, east, label in moments:
        ax.annotate(
            label,
            (east, north),
            xytext=(-9, 6),
            textcoords="offset points",
            fontsize=7,
            ha="center",
            va="center",
            bbox={"boxstyle": "circle,pad=0.15", "fc": "white", "ec": "0.3", "lw": 0.6},
            arrowprops={"arrowstyle": "-", "color": "0.3", "lw": 0.6},
            zorder=5,
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    handles, _ = ax.get_legend_handles_labels()
    if moments:
        handles.append(
            Line2D([], [], ls="none", marker="$1$", color="0.2", ms=7, label="panel moment")
        )
    ax.legend(
        handles=[*handles, *seen.values()],
        fontsize=7,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncol=3,
        frameon=False,
    )
    return patches
