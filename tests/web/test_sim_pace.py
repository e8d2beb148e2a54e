"""Serving the page and pacing a lockstep sim change nothing in the flight."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import aiohttp

from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.sim import WALL_CLOCK_KEYS, SimOptions, max_speed_pace, run_sim
from gcs_guidance.shell.web import WebSettings


def _flight(report: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k not in WALL_CLOCK_KEYS}


async def test_a_watched_and_paced_lockstep_flight_is_the_same_flight() -> None:
    plain = await run_sim(SimOptions(scenario="single-on-path"))
    topics: set[str] = set()

    async def watch(_sitl: object, service: GuidanceService) -> None:
        # A page that reads everything the server sends while the flight goes on.
        while service.web is None or service.web.port is None:
            await asyncio.sleep(0.01)
        async with (
            aiohttp.ClientSession() as http,
            http.ws_connect(f"ws://127.0.0.1:{service.web.port}/ws") as ws,
        ):
            async for msg in ws:
                topics.add(json.loads(msg.data)["topic"])

    sleep_now = max_speed_pace(2000.0)
    steps = [0]

    async def pace(t_s: float) -> None:
        steps[0] += 1
        if steps[0] % 50 == 0:
            await asyncio.sleep(0.001)  # the wall clock goes by between steps
        await sleep_now(t_s)

    watched = await run_sim(
        SimOptions(
            scenario="single-on-path",
            http=WebSettings(host="127.0.0.1", port=0),
            pace=pace,
            on_started=watch,
        )
    )
    assert _flight(watched.report) == _flight(plain.report)
    assert plain.report["reached_goal"] and "GUIDED" in [m for _, m in plain.report["mode_changes"]]
    assert {"hello", "state", "polar", "plan", "events"} <= topics
