"""The sim's run.png: legends naming what the panels draw, placed where they cover no
obstacle (checked in display coordinates), obstacles labelled with their ids, and the mode
changes marked along the flown path."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from gcs_guidance.shell.sim import SimOptions, SimResult, build_figure, run_sim, write_plot


@pytest.fixture(scope="module", params=["paper-sim", "flight-test"])
def flight(request: pytest.FixtureRequest) -> SimResult:
    return asyncio.run(run_sim(SimOptions(scenario=request.param)))


def _overview_and_panels(fig: Any) -> tuple[Any, list[Any], Any]:
    left, right = fig.subfigs
    (overview,) = left.axes
    panels = [a for a in right.axes if a.get_visible()]
    return overview, panels, right


def test_legends_cover_no_obstacle(flight: SimResult) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig = build_figure(flight)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        overview, panels, right = _overview_and_panels(fig)
        legend = overview.get_legend()
        assert legend is not None
        box = legend.get_window_extent(renderer)
        obstacles = [p for p in overview.patches if isinstance(p, Polygon)]
        assert len(obstacles) == len(flight.scenario.world.obstacles)
        for patch in obstacles:
            # What is visible of the patch: its extent clipped to the map's axes.
            pb = patch.get_window_extent(renderer)
            vis = pb.intersection(pb, overview.bbox)
            if vis is None:
                continue
            assert not box.overlaps(vis), (box, vis)
        # The panels' shared legend lies beside the panels, never over a map cell.
        assert len(right.legends) == 1
        pbox = right.legends[0].get_window_extent(renderer)
        for ax in panels:
            assert not pbox.overlaps(ax.get_window_extent(renderer))
    finally:
        plt.close(fig)


def test_panels_legend_names_what_they_draw(flight: SimResult) -> None:
    import matplotlib.pyplot as plt

    fig = build_figure(flight)
    try:
        _, panels, right = _overview_and_panels(fig)
        assert panels, "no avoidance snapshots"
        labels = [t.get_text() for t in right.legends[0].get_texts()]
        for want in ("occupied cell", "detections", "uncertainty ellipse", "raw path", "smoothed"):
            assert any(want in label for label in labels), (want, labels)
        # The panels are numbered, and so are their moments on the overview.
        assert [a.get_title()[:3] for a in panels] == [f"({k + 1})" for k in range(len(panels))]
    finally:
        plt.close(fig)


def test_obstacle_ids_and_mode_changes_are_drawn(flight: SimResult) -> None:
    import matplotlib.pyplot as plt

    fig = build_figure(flight)
    try:
        overview, panels, _ = _overview_and_panels(fig)
        texts = [t.get_text() for t in overview.texts]
        for ob in flight.scenario.world.obstacles:
            assert ob.id in texts
        assert [str(k + 1) for k in range(len(panels))] == [t for t in texts if t.isdigit()]
        changes = flight.report["mode_changes"][1:]  # the first is the mode it started in
        assert changes
        markers = [ln for ln in overview.lines if ln.get_marker() in ("D", "o", "X")]
        assert len(markers) == len(changes)
        labels = [t.get_text() for t in overview.get_legend().get_texts()]
        for _t, mode in changes:
            assert any(label.endswith(mode) and "mode" in label for label in labels), labels
    finally:
        plt.close(fig)


def test_write_plot_writes_a_png(flight: SimResult, tmp_path: Path) -> None:
    path = tmp_path / "run.png"
    write_plot(flight, path)
    assert path.read_bytes()[:4] == b"\x89PNG" and path.stat().st_size > 20_000
