"""``gcs-guidance sim --vehicles N``: N stub vehicles in one SITL (``gcs-sitl --vehicles``),
flown together through one shared world by one fleet service (``shell.fleet``), in lockstep.

Vehicle k starts, and flies its mission, k * ``vehicle_spacing_m`` metres to the right of
the scenario's first leg (``sitl.core.setup.fleet_setups``); the obstacles stay where they
are, so the copies meet them in different places. Each vehicle is judged on its own track,
against its own copy of the mission: the report has one entry per vehicle under
``vehicles`` (the one-vehicle report's keys) and the fleet's totals at the top.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from gcs_guidance.errors import ConfigError
from gcs_guidance.shell.clock import VirtualClock
from gcs_guidance.shell.fleet import FleetService, bridged
from gcs_guidance.shell.lockstep import LockstepBarrier, SimError
from gcs_guidance.shell.service import GuidanceService
from gcs_guidance.shell.sim import (
    RUN_OUT_S,
    SimOptions,
    _FrameRecorder,
    _report,
    _route_limit_s,
    _sequencer,
    _service_config,
    _sitl_signing,
    _stop_tasks,
    free_udp_port,
    summary_line,
)
from gcs_guidance.shell.stats import Track
from sitl import SitlConfig, SitlEndpoint
from sitl.core.setup import DEFAULT_VEHICLE_SPACING_M, load_setup, spread_direction_ne
from virtual_obstacles.scenario import Scenario, load_scenario


@dataclass
class FleetSimResult:
    report: dict[str, Any]
    scenarios: list[Scenario]  # each vehicle's copy of the scenario (start, waypoints)
    services: dict[int, GuidanceService]


def shifted_scenario(scenario: Scenario, offset_ne: tuple[float, float]) -> Scenario:
    """The scenario as vehicle k flies it: start and waypoints moved by ``offset_ne``; the
    obstacles, the wind and the origin stay."""
    d_n, d_e = offset_ne
    n, e, d = scenario.vehicle.start_ned
    return replace(
        scenario,
        vehicle=replace(scenario.vehicle, start_ned=(n + d_n, e + d_e, d)),
        waypoints_ned=tuple((wn + d_n, we + d_e, wd) for wn, we, wd in scenario.waypoints_ned),
    )


def check_fleet_options(options: SimOptions) -> None:
    """What ``sim --vehicles`` (N > 1) cannot do yet, refused before anything starts."""
    refused = [
        name
        for name, given in (
            ("--autopilot arduplane", options.autopilot != "stub"),
            ("--pacing realtime", options.pacing != "lockstep"),
            ("--link", options.link is not None),
            ("--http", options.http is not None),
            ("--gcs-out", options.gcs_out is not None),
            ("a link pause", options.link_pause_s is not None),
        )
        if given
    ]
    if refused:
        raise ConfigError(f"sim --vehicles: {', '.join(refused)} fly one vehicle only")


async def run_fleet_sim(
    options: SimOptions, vehicles: int, spacing_m: float = DEFAULT_VEHICLE_SPACING_M
) -> FleetSimResult:
    """Fly ``vehicles`` stub vehicles through ``options.scenario`` together, in lockstep."""
    check_fleet_options(options)
    base = load_scenario(options.scenario)
    u_n, u_e = spread_direction_ne(load_setup(options.scenario))
    scenarios = [
        shifted_scenario(base, (k * spacing_m * u_n, k * spacing_m * u_e)) for k in range(vehicles)
    ]
    sysids = [1 + k for k in range(vehicles)]
    sequencers = {s: _sequencer(scen, options) for s, scen in zip(sysids, scenarios, strict=True)}
    tracks = {s: Track(period_s=0.1 - 1e-6) for s in sysids}
    recorders = {s: _FrameRecorder(options.snapshot_period_s) for s in sysids}
    limit = options.time_limit_s or max(_route_limit_s(scen) for scen in scenarios)
    clock = VirtualClock()
    port = free_udp_port()

    def on_vehicle(service: GuidanceService) -> None:
        sysid = service.config.target_system
        if sysid in recorders:
            recorders[sysid].service = service
            service.on_frame = recorders[sysid].on_frame

    fleet = FleetService(
        _service_config(options, base, f"udpin:127.0.0.1:{port}"),
        clock=clock,
        runner=bridged(options.mqtt),
        on_vehicle=on_vehicle,
    )
    stop = asyncio.Event()
    wall0 = time.perf_counter()
    fleet_task = asyncio.create_task(fleet.run(stop), name="guidance-fleet")
    ends: dict[int, float] = {}  # vehicle time each vehicle reached its goal
    end_s: list[float] = []  # when every vehicle is done (or the time limit)
    try:
        while fleet.link is None:
            if fleet_task.done():
                fleet_task.result()
                raise SimError("the fleet stopped before opening its link")
            await asyncio.sleep(0)
        barrier: LockstepBarrier | None = None

        async def settle(t: float) -> None:
            assert barrier is not None
            await barrier.settle(t)
            if options.pace is not None:
                await options.pace(t)

        sitl = SitlEndpoint(
            SitlConfig(
                scenario=options.scenario,
                outs=(f"udp:127.0.0.1:{port}",),
                speedup=options.speedup,
                seed=options.seed,
                params=options.sitl_params,
                uplink_delay_s=options.effective_command_delay_s,
                vehicles=vehicles,
                vehicle_spacing_m=spacing_m,
                **_sitl_signing(options.signing),
            ),
            settle=settle,
        )
        barrier = LockstepBarrier(clock, sitl, fleet)
        step = [0]

        def watch() -> None:
            step[0] += 1
            t = sitl.autopilot.time_s
            for v in sitl.vehicles:
                pos = v.autopilot.model.pos_ned
                if step[0] % 5 == 0:
                    tracks[v.sysid].offer(t, (float(pos[0]), float(pos[1]), float(pos[2])))
                if v.sysid not in ends and sequencers[v.sysid].update(float(pos[0]), float(pos[1])):
                    ends[v.sysid] = t
            if not end_s and (len(ends) == vehicles or t >= limit):
                end_s.append(t)
            if end_s and t >= end_s[0] + RUN_OUT_S and not stop.is_set():
                stop.set()  # every service hands back while the SITL flies on

        sitl.on_step(watch)
        async with sitl:
            await asyncio.wait({fleet_task}, return_when=asyncio.FIRST_COMPLETED)
            sim_time = end_s[0] if end_s else sitl.sim_time_s
            hits = sitl.stats.fleet_collisions
    finally:
        await _stop_tasks(None, stop, fleet_task)
    wall = time.perf_counter() - wall0
    reports = []
    for sysid, scen in zip(sysids, scenarios, strict=True):
        service = fleet.vehicles.get(sysid)
        if service is None:
            raise SimError(f"vehicle sysid {sysid} was never guided")
        track = np.array(tracks[sysid]) if len(tracks[sysid]) else np.zeros((0, 4))
        clear = base.world.horizontal_clearances_m(track[:, 1:3]) if track.size else np.array([])
        mine = [hit for s, hit in hits if s == sysid]
        rep = _report(
            options,
            scen,
            service,
            recorders[sysid],
            reached=sysid in ends,
            collided_with=sorted({c.obstacle_id for c in mine}),
            collisions=len(mine),
            min_clearance_m=float(clear.min()) if clear.size else math.inf,
            sim_time_s=ends.get(sysid, sim_time),
            wall_time_s=wall,
            until_s=ends.get(sysid, math.inf) + RUN_OUT_S,
        )
        reports.append({"sysid": sysid, **rep})
    clearances = [r["min_clearance_m"] for r in reports if r["min_clearance_m"] is not None]
    report = {
        "scenario": base.name,
        "command": options.engine.command,
        "vehicles": reports,
        "vehicle_count": vehicles,
        "vehicle_spacing_m": spacing_m,
        "reached_goal": all(r["reached_goal"] for r in reports),
        "collisions": sum(r["collisions"] for r in reports),
        "min_clearance_m": min(clearances) if clearances else None,
        "sim_time_s": round(sim_time, 2),
        "wall_time_s": round(wall, 2),
        "realtime_factor": round(sim_time / wall, 1) if wall > 0 else None,
    }
    return FleetSimResult(report, scenarios, dict(fleet.vehicles))


def print_fleet_summary(report: dict[str, Any], out: Callable[[str], None] = print) -> None:
    """One line per vehicle (``sim``'s summary), then the fleet's."""
    for vehicle in report["vehicles"]:
        out(f"sys{vehicle['sysid']}: " + summary_line(vehicle))
    out(
        f"{report['scenario']} [{report['command']}] {report['vehicle_count']} vehicles:"
        f" reached_goal={report['reached_goal']} collisions={report['collisions']}"
        f" min_clearance={report['min_clearance_m']} m sim={report['sim_time_s']} s"
        f" wall={report['wall_time_s']} s ({report['realtime_factor']}x real time, lockstep)"
    )
