"""Driving the live page in a real browser: waits on the page's own state, and clicks on the
local map at a point given in metres, each failing with what the page last showed."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: Generous: a loaded machine is slow; nothing waits this long when the page works.
WAIT_MS = 240_000


async def diagnosis(page: Any, shot: Path | None = None) -> str:
    """What the page knows, for an assertion message (and a screenshot, when asked)."""
    if shot is not None:
        await page.screenshot(path=str(shot))
    doc = await page.evaluate(
        "({connected: window.gcs.data.connected, sent: window.gcs.sent,"
        " hints: window.gcs.hints.slice(-8), events: window.gcs.data.events.slice(-8),"
        " obstacles: window.gcs.data.obstacles.map(o => o.id), messages: window.gcs.data.messages,"
        " frames: window.gcs.frames, state: window.gcs.data.state})"
    )
    return json.dumps(doc, default=str)[:4000]


async def until(page: Any, condition: str, shot: Path | None = None) -> None:
    """Wait until the JavaScript ``condition`` holds on the page."""
    # An arrow function, not an expression: the page's CSP forbids eval of strings.
    try:
        await page.wait_for_function(f"() => ({condition})", timeout=WAIT_MS)
    except Exception as err:
        raise AssertionError(f"{condition!r} never held: {await diagnosis(page, shot)}") from err


async def click_map(page: Any, north_m: float, east_m: float, *, sends: bool = True) -> None:
    """A real mouse click on the local map at (north, east), through Playwright's own click on
    ``#map``: it waits until the map is visible and stable and checks that the map (or one of
    its shapes) is what receives the click, so a page still laying out doesn't lose it. With
    ``sends``, waits until the click has sent its command to the service."""
    spot = await page.evaluate(
        f"(() => {{ const r = document.getElementById('map').getBoundingClientRect();"
        f" const s = window.gcs.toClient({north_m}, {east_m});"
        f" return {{x: s.x - r.left, y: s.y - r.top, sent: window.gcs.sent}}; }})()"
    )
    await page.locator("#map").click(position={"x": spot["x"], "y": spot["y"]})
    if sends:
        await until(page, f"window.gcs.sent > {spot['sent']}")
