"""The live page in a real browser during a lockstep ``sim``: the vehicle symbol moves, an
obstacle added by a click ahead of the vehicle is avoided, the plan and the polar map show
it. The test holds the lockstep flight at each step it checks (``SimOptions.pace``), so
nothing depends on how fast the machine is: every wait is for a condition."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.sim import SimOptions, run_sim
from gcs_guidance.shell.web import WebSettings
from tests.web.page import click_map, until
from virtual_obstacles.solids import Box
from virtual_obstacles.world import World

WAIT_S = 240.0  # generous: a loaded machine is slow, a working page never waits this long
WAIT_MS = WAIT_S * 1000


class Gate:
    """``SimOptions.pace``: holds the lockstep flight once ``when(t)`` holds, until the test
    releases it (then the next condition may be set)."""

    def __init__(self) -> None:
        self.when: Callable[[float], bool] | None = None
        self.held = asyncio.Event()
        self._release = asyncio.Event()
        self.t_s = 0.0

    async def pace(self, t_s: float) -> None:
        self.t_s = t_s
        if self.when is not None and self.when(t_s):
            self.when = None
            self.held.set()
            await self._release.wait()
            self._release.clear()

    async def hold(self, when: Callable[[float], bool]) -> None:
        """Let the flight go on until ``when`` holds, and return with it held there."""
        self.held.clear()
        self.when = when
        self._release.set()
        await asyncio.wait_for(self.held.wait(), WAIT_S)

    def release(self) -> None:
        self.when = None
        self._release.set()


async def page_state(page: Any) -> dict[str, Any]:
    state: dict[str, Any] = await page.evaluate("window.gcs.data.state")
    return state


async def wait_page(page: Any, condition: str) -> None:
    await until(page, condition)


@pytest.mark.timeout(900)
async def test_live_page_during_a_lockstep_sim(browser: Any, artifacts: Path) -> None:
    gate = Gate()
    gate.when = lambda t: t >= 4.0  # first stop: the page has something to show
    started: asyncio.Future[GuidanceService] = asyncio.get_running_loop().create_future()

    def on_started(_sitl: object, service: GuidanceService) -> None:
        started.set_result(service)

    sim = asyncio.create_task(
        run_sim(
            SimOptions(
                scenario="empty",
                http=WebSettings(host="127.0.0.1", port=0),
                pace=gate.pace,
                on_started=on_started,
            )
        )
    )
    try:
        service = await asyncio.wait_for(asyncio.shield(started), WAIT_S)
        await asyncio.wait_for(gate.held.wait(), WAIT_S)
        page = await browser.new_page(viewport={"width": 1400, "height": 860})
        page.set_default_timeout(WAIT_MS)
        errors: list[str] = []
        page.on("pageerror", lambda err: errors.append(str(err)))
        # Console errors too: a resource the CSP blocks, a failed request.
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        assert service.web is not None  # sim attached the page (``SimOptions.http``)
        await page.goto(service.web.url)
        # --- the vehicle symbol moves -------------------------------------------------------
        await wait_page(page, "window.gcs.drawnTime >= 4")
        await wait_page(page, "window.gcs.data.geometry && window.gcs.data.mission")
        await wait_page(page, "document.body.dataset.connected === 'yes'")
        first = await page.locator("#vehicle").bounding_box()
        await page.screenshot(path=str(artifacts / "1-start.png"))
        await gate.hold(lambda t: t >= 14.0)
        await wait_page(page, "window.gcs.drawnTime >= 14")
        second = await page.locator("#vehicle").bounding_box()
        assert first is not None and second is not None
        moved_px = math.hypot(second["x"] - first["x"], second["y"] - first["y"])
        assert moved_px > 15, (first, second)
        # North is up: flying north, the symbol goes up the screen.
        assert second["y"] < first["y"]
        track_points = await page.locator("#track").get_attribute("points")
        assert track_points and len(track_points.split()) > 5

        # --- click to add an obstacle 170 m ahead ---------------------------------------------
        st = await page_state(page)
        n0, e0, _ = st["pos_ned_m"]
        yaw = math.radians(st["yaw_deg"])
        target_n, target_e = n0 + 170 * math.cos(yaw), e0 + 170 * math.sin(yaw)
        await page.check("input[name=tool][value=box]")
        await page.fill("#size", "40")
        await click_map(page, target_n, target_e)
        await wait_page(page, "window.gcs.data.obstacles.some(o => o.id === 'W1')")
        await wait_page(page, "document.getElementById('label-W1') !== null")
        await wait_page(
            page,
            "window.gcs.data.events.some(e => e.type === 'injection_applied' && e.id === 'W1')",
        )
        added = service.world.get("W1")
        assert added is not None and added.kind == "box"
        assert isinstance(added, Box) and added.size_m == (40.0, 40.0)
        assert math.hypot(added.center_ne[0] - target_n, added.center_ne[1] - target_e) < 10.0
        await page.screenshot(path=str(artifacts / "2-obstacle-added.png"))

        # --- the service avoids it: the plan and the polar map show it ------------------------
        await gate.hold(lambda t: service.avoidance_state == "avoiding")
        await wait_page(page, "document.body.dataset.avoidance === 'avoiding'")
        await wait_page(
            page,
            "window.gcs.data.polar && window.gcs.data.polar.occupied.length > 0"
            " && window.gcs.data.polar.smoothed_path_xy_m.length >= 2"
            " && window.gcs.data.polar.obstacles.length > 0",
        )
        await wait_page(page, "window.gcs.data.plan && window.gcs.data.plan.path_ned_m.length >= 2")
        await wait_page(page, "document.querySelectorAll('#polar .cell.occ').length > 0")
        await wait_page(
            page, "(document.getElementById('plan').getAttribute('points') || '') !== ''"
        )
        await wait_page(page, "document.querySelectorAll('#polar-tracked ellipse').length > 0")
        await wait_page(page, "document.querySelector('#log li[data-type=avoidance_state]')")
        log_text = await page.locator("#log").inner_text()
        assert "avoiding" in log_text and "blocked" in log_text
        await page.screenshot(path=str(artifacts / "3-avoiding.png"))

        # --- past it ----------------------------------------------------------------------------
        def past(_t: float) -> bool:
            tel = service.telemetry()
            return tel is not None and tel.pos_ned[0] > added.center_ne[0] + 60.0

        await gate.hold(past)
        # The page shows the position to the centimetre: held just past the line, it may show
        # the line itself.
        await wait_page(
            page, f"window.gcs.data.state.pos_ned_m[0] >= {added.center_ne[0] + 60.0 - 0.01}"
        )
        held = service.telemetry()
        assert held is not None
        t_past = held.time_s
        await wait_page(page, f"window.gcs.drawnTime >= {t_past - 0.5}")
        await page.screenshot(path=str(artifacts / "4-past.png"))
        assert errors == []
        gate.release()
        result = await asyncio.wait_for(sim, WAIT_S)
    finally:
        gate.release()
        if not sim.done():
            sim.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sim

    report = result.report
    assert report["reached_goal"], report["transitions"]
    # The SITL's own world has no W1 (it was added on the ground station only): judge the
    # vehicle's true track against it here.
    clearance = World([added]).horizontal_clearances_m(result.true_track_ned[:, 1:3])
    assert float(np.min(clearance)) > 5.0
    # And from telemetry, as the operator sees it: the service's own track (the positions
    # it flew on, ``trajectory`` [t_s, north_m, east_m, down_m]) clears the box too, and
    # went past it.
    telemetry_track_ned = np.array(report["trajectory"], dtype=np.float64).reshape(-1, 4)
    assert float(np.max(telemetry_track_ned[:, 1])) > added.center_ne[0] + 60.0
    telemetry_clearance_m = World([added]).horizontal_clearances_m(telemetry_track_ned[:, 1:3])
    assert float(np.min(telemetry_clearance_m)) > 5.0
    # Avoidance came from it: the only obstacle, and the service took the vehicle.
    assert [m for _, m in report["mode_changes"]].count("GUIDED") >= 1
    assert any(new == "avoiding" for _, new, _ in report["transitions"])
