"""Issue 13, section 0: the real service against a hostile vehicle (the SITL stub over real
loopback UDP, its messages rewritten with pymavlink, ``tests/integration/hostile.py``), in
lockstep, so every count is per 10 s of the vehicle's own (simulated) time."""

from __future__ import annotations

from typing import Any

import pytest

from gcs_guidance.protocol.limits import ModeRequestLimiter
from tests.integration.hostile import fly_hostile, max_in_window

pytestmark = pytest.mark.timeout(300)

MAX_MODE_REQUESTS = ModeRequestLimiter().max_requests
#: The genuine flight-test flight makes 3 mode requests in its worst 10 s (both command
#: modes); before issue 13 the hostile vehicle drove up to 63.
GENUINE = 3


def test_max_in_window() -> None:
    assert max_in_window([]) == 0
    assert max_in_window([0.0, 9.9, 10.0, 19.9, 20.0]) == 2
    assert max_in_window([1.0] * 5 + [30.0]) == 5


@pytest.mark.parametrize("command", ["roll", "waypoint"])
async def test_impossible_positions_are_dropped_never_acted_on(command: str) -> None:
    """lat = 100 deg in every 10th GLOBAL_POSITION_INT and 10 km altitude jumps for 1.5 s of
    every 3 s: dropped and counted; the flight is the one the vehicle really flies."""
    res, layer = await fly_hostile(["bad_lat", "alt_jumps"], command)
    stats = res.service.vehicle_view.stats
    assert layer.counter["bad_lat"] > 50 and layer.counter["alt_jumps"] > 500
    # Every hostile sample was dropped, and nothing else (the last few in flight when the
    # service closed its socket never arrived).
    assert layer.sent_bad - 5 <= stats.implausible <= layer.sent_bad
    assert stats.implausible == stats.implausible_range + stats.implausible_jump
    assert stats.reanchored == 0
    assert res.report["reached_goal"] and res.report["collisions"] == 0
    assert layer.worst("mode") <= GENUINE + 1
    # What the service flew on stayed on the true track: never 10 km up, never at 100 deg.
    downs = [d for _, _, _, d in res.service.stats.trajectory]
    assert downs and max(abs(d) for d in downs) < 500.0


async def test_backwards_timestamps_are_no_reboot_and_cause_no_storm() -> None:
    """Issue 13 found 1,000 'vehicle rebooted' in 30 s and 1,700-3,500 COMMAND_LONG/s."""
    res, layer = await fly_hostile(["backwards_time"])
    stats = res.service.vehicle_view.stats
    assert stats.reboots == 0
    # Every rewritten sample is dropped: as implausible, or (one that comes first, before the
    # vehicle view has locked onto the vehicle, which depends on start-up order) as not yet ours.
    sent = layer.counter["backwards_time"]
    assert stats.implausible_time <= sent <= stats.implausible_time + stats.ignored_before_lock
    assert layer.figures()["mission_downloads"] == 1
    assert layer.worst("COMMAND_LONG") <= 10
    assert layer.worst("HEARTBEAT") <= 25  # 1 Hz wall + 1 Hz vehicle time, and no more
    assert layer.worst("mode") <= GENUINE + 1
    assert res.report["reached_goal"] and res.report["collisions"] == 0


async def test_one_unknown_mode_does_not_strand_the_vehicle_in_guided() -> None:
    """One HEARTBEAT with custom_mode 99 mid-avoidance: before, the engine went to monitor
    ('selected by the pilot') and the vehicle stayed in GUIDED to the end."""
    res, layer = await fly_hostile(["mode99"])
    assert layer.counter["mode99"] == 1
    assert res.service.vehicle_view.stats.implausible_mode == 1
    modes = [m for _, m in res.report["mode_changes"]]
    assert "MODE(99)" not in modes and modes[-1] == "AUTO"
    assert res.report["reached_goal"] and res.report["collisions"] == 0


async def test_empty_mission_on_redownload_is_not_mission_complete() -> None:
    """The vehicle 'reboots' mid-avoidance and answers the re-download with MISSION_COUNT 0:
    before, 'mission complete while avoiding' handed back to AUTO, into the obstacles."""
    res, layer = await fly_hostile(["empty_redownload"])
    assert res.service.vehicle_view.stats.reboots == 1
    assert layer.counter["empty_redownload"] >= 1
    reasons = [t[2] for t in res.report["transitions"]]
    assert "mission complete while avoiding" not in reasons
    assert res.report["reached_goal"] and res.report["collisions"] == 0
    assert layer.worst("mode") <= GENUINE + 1
    assert layer.worst("MISSION_REQUEST_LIST") <= 2


@pytest.mark.parametrize("command", ["roll", "waypoint"])
async def test_everything_at_once(command: str) -> None:
    res, layer = await fly_hostile(
        ["bad_lat", "alt_jumps", "backwards_time", "mode99", "empty_redownload"], command
    )
    assert layer.worst("mode") <= GENUINE + 1
    assert layer.worst("COMMAND_LONG") <= 12
    stats = res.service.vehicle_view.stats
    assert layer.sent_bad - 10 <= stats.implausible <= layer.sent_bad + 2  # + 2 reboot msgs
    assert res.report["collisions"] == 0


async def test_mode_requests_stay_limited_even_if_the_engine_flaps() -> None:
    """The backstop: an engine asking for GUIDED and AUTO on every frame (what believed
    garbage did before) still yields at most 10 mode requests in any 10 s of vehicle time."""
    from dataclasses import replace

    from gcs_guidance.core.engine import SetMode

    layer_box: list[Any] = []

    def flap(sitl: Any, service: Any) -> None:
        layer_box[0].install(sitl, service)
        on_frame = service.engine.on_frame
        frames = [0]

        def flapping(tel: Any, depth: Any) -> Any:
            res = on_frame(tel, depth)
            frames[0] += 1
            mode = "GUIDED" if frames[0] % 2 else "AUTO"
            return replace(res, requests=(*res.requests, SetMode(mode, "flapping")))

        service.engine.on_frame = flapping

    from gcs_guidance.shell.sim import SimOptions, run_sim
    from tests.integration.hostile import HostileLayer

    layer_box.append(HostileLayer(frozenset()))
    res = await run_sim(SimOptions(scenario="flight-test", on_started=flap, time_limit_s=40.0))
    assert layer_box[0].worst("mode") == MAX_MODE_REQUESTS
    assert res.service.mode_limiter.refused > 100
