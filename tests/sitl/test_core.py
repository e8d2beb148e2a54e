"""Pure core: guidance model, vector fields, autopilot modes, mission, failsafe, collisions."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sitl.core.autopilot import (
    Autopilot,
    Collision,
    Mode,
    StatusTextSent,
    WaypointReached,
    line_course,
    orbit_course,
)
from sitl.core.mission import CMD_NAV_LOITER_TIME, CMD_NAV_WAYPOINT, StoredItem, home_item
from sitl.core.model import GRAVITY_MPS2, FlightModel, ModelCommand, wrap_pi
from sitl.core.params import (
    Parameters,
    wind_ned_from_params,
    wind_params_from_ned,
)
from sitl.core.setup import default_setup, load_setup
from sitl.errors import ParameterError, SitlConfigError


def run(ap: Autopilot, seconds: float) -> None:
    for _ in range(round(seconds / ap.dt_s)):
        ap.step()


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_pi_range_and_equivalence(angle: float) -> None:
    w = wrap_pi(angle)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(angle), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(angle), abs_tol=1e-9)


@given(st.floats(0.1, 30.0), st.floats(-math.pi, math.pi))
def test_wind_parameter_round_trip(speed: float, toward: float) -> None:
    wind = (speed * math.cos(toward), speed * math.sin(toward))
    back = wind_ned_from_params(*wind_params_from_ned(wind))
    assert back == pytest.approx(wind, abs=1e-9)


def test_coordinated_turn_rate_and_first_order_roll() -> None:
    m = FlightModel((0.0, 0.0, -100.0), 0.0, 15.0)
    cmd = ModelCommand(math.radians(20.0), 100.0, 15.0)
    dt = 0.02
    m.step(dt, cmd)
    # First-order response: after one step the roll is (1 - e^{-dt/tau}) of the command.
    assert m.roll_rad == pytest.approx(math.radians(20) * (1 - math.exp(-dt / 0.3)))
    for _ in range(200):
        m.step(dt, cmd)
    assert m.roll_rad == pytest.approx(math.radians(20.0), abs=1e-6)
    psi0 = m.heading_rad
    for _ in range(100):
        m.step(dt, cmd)
    rate = wrap_pi(m.heading_rad - psi0) / 2.0
    assert rate == pytest.approx(GRAVITY_MPS2 / 15.0 * math.tan(math.radians(20.0)), rel=1e-6)
    assert rate > 0.0  # right wing down turns clockwise seen from above


def test_roll_limit_and_altitude_hold() -> None:
    m = FlightModel((0.0, 0.0, -50.0), 0.0, 15.0)
    for _ in range(1500):
        m.step(0.02, ModelCommand(math.radians(80.0), 80.0, 15.0))
    assert m.roll_rad == pytest.approx(math.radians(30.0), abs=1e-6)
    assert m.up_m == pytest.approx(80.0, abs=0.5)
    assert abs(m.climb_mps) < 0.2


def test_model_is_deterministic_with_gusts() -> None:
    def final(seed: int) -> tuple[float, float, float]:
        params = Parameters({"SIM_WIND_TURB": 2.0})
        ap = Autopilot(load_setup("flight-test"), params, seed=seed)
        run(ap, 20.0)
        return ap.model.pos_ned

    assert final(3) == final(3)
    assert final(3) != final(4)


def test_line_vector_field_points_back_to_the_line() -> None:
    # Path due east along north = 0; vehicle 50 m north of it heading east.
    chi_c, e_py = line_course(50.0, 0.0, (0.0, -100.0), (0.0, 100.0), math.pi / 2, 1.0, 0.05)
    assert e_py == pytest.approx(-50.0)
    assert math.pi / 2 < chi_c < math.pi  # turn right, toward the south-east
    on, _ = line_course(0.0, 0.0, (0.0, -100.0), (0.0, 100.0), math.pi / 2, 1.0, 0.05)
    assert on == pytest.approx(math.pi / 2)


def test_orbit_vector_field_tangent_on_the_circle() -> None:
    chi_c, d = orbit_course(100.0, 0.0, (0.0, 0.0), 100.0, 1, math.pi / 2, 2.0)
    assert d == pytest.approx(100.0)
    assert wrap_pi(chi_c) == pytest.approx(math.pi / 2)  # clockwise at the north point: east


def test_parameters_validate_and_version() -> None:
    p = Parameters()
    v = p.version
    assert p.set("ROLL_LIMIT_DEG", 45) == 45.0
    assert p.version == v + 1
    with pytest.raises(ParameterError):
        p.set("ROLL_LIMIT_DEG", 100.0)
    with pytest.raises(ParameterError):
        p.set("NOPE", 1.0)
    with pytest.raises(ParameterError):
        p.set("SYSID_THISMAV", 3)
    assert p.set("FS_LONG_ACTN", 0.6) == 1.0  # integer parameters are rounded


def test_auto_flies_the_flight_test_mission_and_hits_c() -> None:
    ap = Autopilot(load_setup("flight-test"))
    assert ap.mode == Mode.AUTO
    assert [it.seq for it in ap.mission] == [0, 1]
    target = ap.mission[1].to_ned(ap.origin)
    assert target == pytest.approx((-100.0, 300.0, -25.0), abs=0.01)
    reached_at = None
    events = []
    for _ in range(round(80 / ap.dt_s)):
        ap.step()
        for ev in ap.drain_events():
            events.append(ev)
            if isinstance(ev, WaypointReached):
                reached_at = ap.model.pos_ned
    assert reached_at is not None
    dist = math.hypot(reached_at[0] - target[0], reached_at[1] - target[1])
    assert dist <= ap.params["WP_RADIUS"]
    assert ap.mission_complete
    # The straight line runs through obstacle C of the flight test (that is what avoidance is for).
    hits = [ev for ev in events if isinstance(ev, Collision)]
    assert [h.obstacle_id for h in hits] == ["C"]
    assert ap.collisions == hits
    assert 70.0 <= hits[0].pos_ned[1] <= 71.0
    assert any(isinstance(ev, StatusTextSent) and "Mission complete" in ev.text for ev in events)
    # After the last item it loiters around it.
    run(ap, 60.0)
    n, e, _ = ap.model.pos_ned
    assert math.hypot(n - target[0], e - target[1]) == pytest.approx(40.0, abs=8.0)


def test_guided_roll_held_for_guided_timeout_then_level() -> None:
    ap = Autopilot(default_setup())
    assert ap.mode == Mode.LOITER  # no mission: loiter
    assert not ap.set_roll_target(0.3)  # ignored outside GUIDED
    assert ap.set_mode(Mode.GUIDED)
    ap.set_roll_target(math.radians(20.0))
    t_cmd = ap.time_s
    run(ap, 2.9)
    assert ap.roll_target_active
    assert math.degrees(ap.model.roll_rad) == pytest.approx(20.0, abs=0.1)
    run(ap, 0.2)
    assert not ap.roll_target_active
    assert ap.time_s - t_cmd >= 3.0
    run(ap, 2.0)
    assert abs(math.degrees(ap.model.roll_rad)) < 0.1
    heading = ap.model.heading_rad
    run(ap, 5.0)
    assert ap.model.heading_rad == pytest.approx(heading, abs=1e-3)  # straight and level


def test_roll_command_clamped_to_roll_limit_parameter() -> None:
    ap = Autopilot(default_setup(), Parameters({"ROLL_LIMIT_DEG": 15.0}))
    ap.set_mode(Mode.GUIDED)
    for _ in range(100):
        ap.set_roll_target(math.radians(40.0))
        ap.step()
    assert math.degrees(ap.model.roll_rad) == pytest.approx(15.0, abs=0.2)


def test_reposition_flies_there_and_loiters() -> None:
    ap = Autopilot(default_setup())
    ap.set_mode(Mode.GUIDED)
    ap.reposition((600.0, 300.0, -120.0), 50.0)
    run(ap, 120.0)
    n, e, d = ap.model.pos_ned
    assert math.hypot(n - 600.0, e - 300.0) == pytest.approx(50.0, abs=8.0)
    assert d == pytest.approx(-120.0, abs=1.0)


@pytest.mark.parametrize(("action", "expected"), [(1, Mode.RTL), (0, Mode.AUTO)])
def test_gcs_failsafe_in_guided(action: int, expected: Mode) -> None:
    ap = Autopilot(load_setup("flight-test"), Parameters({"FS_LONG_ACTN": action}))
    ap.set_mode(Mode.GUIDED)
    run(ap, 10.0)
    assert ap.mode == Mode.GUIDED  # no ground station seen yet: nothing to lose
    ap.gcs_heartbeat()
    run(ap, 4.9)
    assert ap.mode == Mode.GUIDED
    run(ap, 0.2)
    assert ap.mode == expected
    assert ap.failsafe_active
    texts = [ev for ev in ap.drain_events() if isinstance(ev, StatusTextSent)]
    assert any(t.severity == 2 and "failsafe" in t.text for t in texts)
    ap.gcs_heartbeat()
    assert not ap.failsafe_active


def test_failsafe_counts_from_entering_guided_not_from_a_stale_heartbeat() -> None:
    ap = Autopilot(load_setup("flight-test"))
    ap.gcs_heartbeat()
    run(ap, 30.0)  # the ground station went quiet long ago, in AUTO: no failsafe
    assert ap.mode == Mode.AUTO
    ap.set_mode(Mode.GUIDED)
    run(ap, 4.9)
    ap = ap  # mypy: drop the narrowing of ap.mode (mypy#17537)
    assert ap.mode == Mode.GUIDED
    run(ap, 0.2)
    ap = ap  # mypy: drop the narrowing of ap.mode (mypy#17537)
    assert ap.mode == Mode.RTL


def test_set_mission_current_and_loiter_time_item() -> None:
    ap = Autopilot(default_setup())
    lat, lon, _ = ap.origin.ned_to_geodetic(300.0, 0.0, 0.0)
    lat2, lon2, _ = ap.origin.ned_to_geodetic(300.0, 300.0, 0.0)
    items = [
        home_item(ap.origin),
        StoredItem(
            1, 3, CMD_NAV_LOITER_TIME, param1=20.0, x=round(lat * 1e7), y=round(lon * 1e7), z=100.0
        ),
        StoredItem(2, 3, CMD_NAV_WAYPOINT, x=round(lat2 * 1e7), y=round(lon2 * 1e7), z=100.0),
    ]
    ap.set_mission(items)
    assert not ap.set_mission_current(5)
    assert ap.set_mission_current(2)
    assert ap.mission_current == 2
    assert ap.set_mission_current(1)
    ap.set_mode(Mode.AUTO)
    reached: list[tuple[int, float]] = []
    for _ in range(round(120 / ap.dt_s)):
        ap.step()
        reached += [
            (ev.seq, ap.time_s) for ev in ap.drain_events() if isinstance(ev, WaypointReached)
        ]
    assert [seq for seq, _ in reached] == [1, 2]
    assert reached[1][1] - reached[0][1] > 20.0  # loitered 20 s before going on


def test_unknown_scenario_is_a_config_error() -> None:
    with pytest.raises(SitlConfigError, match="no-such-scenario"):
        load_setup("no-such-scenario")


def test_asking_for_the_current_mode_keeps_its_targets() -> None:
    ap = Autopilot(default_setup())
    ap.set_mode(Mode.GUIDED)
    ap.set_roll_target(0.3)
    run(ap, 1.0)
    assert ap.set_mode(Mode.GUIDED)
    assert ap.roll_target_active
    ap.reposition((500.0, 0.0, -100.0))
    assert ap.set_mode(Mode.GUIDED)
    run(ap, 60.0)
    assert math.hypot(ap.model.north_m - 500.0, ap.model.east_m) < 60.0


def test_explicit_parameters_win_over_the_scenario() -> None:
    ap = Autopilot(load_setup("flight-test"), Parameters({"AIRSPEED_CRUISE": 20.0}))
    assert ap.params["AIRSPEED_CRUISE"] == 20.0
    run(ap, 15.0)
    assert ap.model.airspeed_mps == pytest.approx(20.0, abs=0.1)
    assert Autopilot(load_setup("flight-test")).params["AIRSPEED_CRUISE"] == 13.0


def test_auto_holds_the_line_in_a_crosswind() -> None:
    # 6 m/s from the north across the flight test's west-to-east leg.
    ap = Autopilot(load_setup("flight-test"), Parameters({"SIM_WIND_SPD": 6.0}))
    worst = 0.0
    for _ in range(round(40 / ap.dt_s)):
        ap.step()
        if ap.time_s > 15.0:
            worst = max(worst, abs(ap.model.north_m + 100.0))
    assert ap.model.wind_n_mps == pytest.approx(-6.0)
    assert worst < 2.0  # the vector field commands course, so the wind is crabbed out
    assert abs(wrap_pi(ap.model.heading_rad - ap.model.course_rad)) > math.radians(15.0)
