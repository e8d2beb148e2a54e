"""The page's controls in a real browser, against a served (not flying) service: each click
reaches the service as its MQTT message would, and a read-only page says why."""

from __future__ import annotations

from typing import Any

from gcs_guidance.shell.web import WebSettings
from tests.web.helpers import serving
from tests.web.page import WAIT_MS, click_map, until

VIEWPORT = {"width": 1300, "height": 820}


async def _open(browser: Any, url: str) -> Any:
    page = await browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(WAIT_MS)
    await page.goto(url)
    await until(page, "window.gcs.data.hello && window.gcs.data.geometry && window.gcs.frames > 0")
    return page


async def test_every_control_reaches_the_service(browser: Any, artifacts: Any) -> None:
    async with serving(WebSettings(host="127.0.0.1", port=0)) as (server, service):
        page = await _open(browser, server.url)
        # Avoidance off and on again.
        await page.click("#avoid-toggle")
        await until(page, "window.gcs.data.avoidanceEnabled === false")
        assert service.engine.config.avoidance_enabled is False
        # The button is redrawn after the state changes: wait for its text, don't race it.
        await until(page, "document.querySelector('#avoid-toggle').innerText.includes('OFF')")
        await page.click("#avoid-toggle")
        await until(page, "window.gcs.data.avoidanceEnabled === true")
        assert service.engine.config.avoidance_enabled is True
        # Both answers in (the log has stopped growing) before the map is clicked.
        applied = "window.gcs.data.events.filter(e => e.type === 'control_applied').length"
        await until(page, f"{applied} === 2")

        # A cylinder by a click: 24 m across -> radius 12 m.
        await page.check("input[name=tool][value=cylinder]")
        await page.fill("#size", "24")
        await page.fill("#height", "80")
        await click_map(page, 150.0, 60.0)
        await until(
            page, "window.gcs.data.obstacles.some(o => o.id === 'W1')", artifacts / "failed-add.png"
        )
        w1 = service.world.get("W1")
        assert w1 is not None and w1.kind == "cylinder"
        assert (w1.radius_m, w1.height_m) == (12.0, 80.0)
        assert abs(w1.center_ne[0] - 150.0) < 5 and abs(w1.center_ne[1] - 60.0) < 5

        # Move the scenario's tower: click it, then where it goes.
        await page.check("input[name=tool][value=move]")
        await click_map(page, 300.0, 0.0, sends=False)
        await until(page, "window.gcs.data.selected === 'T'")
        await click_map(page, 250.0, -60.0)
        await until(
            page, "window.gcs.data.obstacles.some(o => o.id === 'T' && o.center_ne[1] < -40)"
        )
        tower = service.world.get("T")
        assert tower is not None and abs(tower.center_ne[0] - 250.0) < 5

        # A box that would be rejected is reported with the service's reason.
        await page.check("input[name=tool][value=box]")
        await page.fill("#size", "0")
        await click_map(page, 100.0, 0.0)
        await until(page, "window.gcs.data.events.some(e => e.type === 'injection_rejected')")
        await until(page, "document.querySelector('#log').innerText.includes('rejected')")
        assert service.world.get("W2") is None

        # Remove by clicking with the remove tool, and from the list.
        await page.check("input[name=tool][value=remove]")
        await click_map(page, 150.0, 60.0)
        await until(page, "!window.gcs.data.obstacles.some(o => o.id === 'W1')")
        await page.click("#obstacle-list li[data-id=T] button")
        await until(page, "window.gcs.data.obstacles.length === 0")
        assert len(service.world) == 0
        await page.screenshot(path=str(artifacts / "controls.png"))
        types = [e["type"] for e in await page.evaluate("window.gcs.data.events")]
        assert types.count("injection_applied") == 4
        assert types.count("control_applied") == 2


async def test_a_read_only_page_says_why_and_sends_nothing(browser: Any, artifacts: Any) -> None:
    # Bound on every interface (so read-only without a token), opened through loopback.
    async with serving(WebSettings(host="0.0.0.0", port=0)) as (server, service):
        page = await _open(browser, f"http://127.0.0.1:{server.port}/")
        await until(page, "document.body.dataset.controls === 'off'")
        text = await page.inner_text("#readonly")
        assert "read-only" in text and "--http-token" in text
        assert await page.is_disabled("#avoid-toggle")
        assert await page.is_disabled("input[name=tool][value=box]")
        assert await page.is_disabled("#obstacle-list li[data-id=T] button")
        await page.screenshot(path=str(artifacts / "read-only.png"))
        assert service.engine.config.avoidance_enabled is True
        assert server.page_messages_refused == 0  # the page never even tried


async def _press_across_a_rebuild(page: Any, obstacle_id: str) -> None:
    """Press on ``obstacle_id``'s shape, make the page rebuild every shape (a window resized
    changes the map's scale), then release where the press was."""
    shape = f"document.querySelector('#obstacles [data-id=\"{obstacle_id}\"]')"
    spot = await page.evaluate(
        f"(() => {{ const o = window.gcs.data.obstacles.find(o => o.id === '{obstacle_id}');"
        f" {shape}.dataset.pressed = 'yes';"
        " return window.gcs.toClient(o.center_ne[0], o.center_ne[1]); })()"
    )
    size = page.viewport_size
    await page.mouse.move(spot["x"], spot["y"])
    await page.mouse.down()
    step = -60 if size["width"] == VIEWPORT["width"] else 60  # smaller, then back
    await page.set_viewport_size({k: v + step for k, v in size.items()})
    await until(page, f"{shape} && !{shape}.dataset.pressed")
    await page.mouse.up()


async def test_a_click_survives_the_shapes_being_rebuilt_under_it(browser: Any) -> None:
    # A DOM click is never fired when the element pressed is replaced before the release,
    # and the page rebuilds its shapes whenever the scale changes: the lost click of a busy
    # machine, made to happen every time.
    async with serving(WebSettings(host="127.0.0.1", port=0)) as (server, service):
        page = await _open(browser, server.url)
        await page.check("input[name=tool][value=cylinder]")
        await _press_across_a_rebuild(page, "T")
        await until(page, "window.gcs.data.obstacles.some(o => o.id === 'W1')")
        assert service.world.get("W1") is not None
        # The remove tool takes the obstacle pressed, though its shape is a new one by the
        # time of the release.
        await page.check("input[name=tool][value=remove]")
        await _press_across_a_rebuild(page, "W1")
        await until(page, "!window.gcs.data.obstacles.some(o => o.id === 'W1')")
        assert service.world.get("W1") is None and service.world.get("T") is not None
