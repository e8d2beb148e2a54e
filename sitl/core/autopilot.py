"""ArduPlane-like autopilot over the ch. 9 guidance model, stepped at a fixed rate.

Modes (ArduPlane custom mode numbers): MANUAL and FBWA hold the wings level (no RC here),
CIRCLE banks at a third of the roll limit, LOITER orbits where it was entered, RTL orbits home,
AUTO flies the mission with the straight-line and orbit vector fields of Beard & McLain
ch. 10 (eq. 10.8 and 10.13), GUIDED takes roll from SET_ATTITUDE_TARGET (held GUIDED_TIMEOUT,
3 s, after the last one, as ArduPlane's ``calc_nav_roll``) or flies to a DO_REPOSITION point
and orbits it. Unlike ArduPlane, which then navigates to its guided point, GUIDED with no
reposition target flies wings level once the roll target has expired (the project's contract).

Time is only what ``step()`` advances: ``time_s = steps * dt_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from mavcommon.modes import ARDUPLANE_MODE_NUMBERS
from sitl.core.mission import (
    CMD_DO_JUMP,
    CMD_NAV_LAND,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_LOITER_TURNS,
    CMD_NAV_RETURN_TO_LAUNCH,
    LOITER_COMMANDS,
    NAV_COMMANDS,
    StoredItem,
    home_item,
    waypoint_item,
)
from sitl.core.model import GRAVITY_MPS2, FlightModel, ModelCommand, ModelLimits, wrap_pi
from sitl.core.params import Parameters, wind_ned_from_params, wind_params_from_ned
from sitl.core.setup import SimSetup

# MAV_SEVERITY
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6


class Mode(IntEnum):
    """ArduPlane custom modes supported by the stub (numbers from the dialect's enum)."""

    MANUAL = ARDUPLANE_MODE_NUMBERS["MANUAL"]
    CIRCLE = ARDUPLANE_MODE_NUMBERS["CIRCLE"]
    FBWA = ARDUPLANE_MODE_NUMBERS["FBWA"]
    AUTO = ARDUPLANE_MODE_NUMBERS["AUTO"]
    RTL = ARDUPLANE_MODE_NUMBERS["RTL"]
    LOITER = ARDUPLANE_MODE_NUMBERS["LOITER"]
    GUIDED = ARDUPLANE_MODE_NUMBERS["GUIDED"]


# -- events the protocol layer turns into messages -------------------------------------------


@dataclass(frozen=True, slots=True)
class StatusTextSent:
    """The autopilot said something: a STATUSTEXT to broadcast."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class WaypointReached:
    """MISSION_ITEM_REACHED ``seq``."""

    seq: int


@dataclass(frozen=True, slots=True)
class MissionCurrentSet:
    """The current mission item became ``seq``."""

    seq: int


@dataclass(frozen=True, slots=True)
class ModeSwitched:
    """The flight mode changed (``reason`` is free text for the log)."""

    mode: Mode
    reason: str


@dataclass(frozen=True, slots=True)
class Collision:
    """The true vehicle position entered obstacle ``obstacle_id`` at simulated ``time_s``."""

    obstacle_id: str
    time_s: float
    pos_ned: tuple[float, float, float]


Event = StatusTextSent | WaypointReached | MissionCurrentSet | ModeSwitched | Collision


@dataclass(frozen=True, slots=True)
class NavInfo:
    """What NAV_CONTROLLER_OUTPUT reports: radians, metres."""

    roll_cmd_rad: float = 0.0
    target_bearing_rad: float = 0.0
    wp_dist_m: float = 0.0
    alt_error_m: float = 0.0
    xtrack_error_m: float = 0.0


# -- vector fields (Beard & McLain ch. 10) ---------------------------------------------------


def line_course(
    pn: float,
    pe: float,
    start_ne: tuple[float, float],
    end_ne: tuple[float, float],
    chi: float,
    chi_inf_rad: float,
    k_path: float,
) -> tuple[float, float]:
    """Straight-line vector field, eq. 10.8: (commanded course chi_c, cross-track e_py)."""
    qn, qe = end_ne[0] - start_ne[0], end_ne[1] - start_ne[1]
    if qn == 0.0 and qe == 0.0:
        qn, qe = end_ne[0] - pn, end_ne[1] - pe
    chi_q = math.atan2(qe, qn)
    chi_q = chi + wrap_pi(chi_q - chi)  # unwrap next to the current course
    e_py = -math.sin(chi_q) * (pn - start_ne[0]) + math.cos(chi_q) * (pe - start_ne[1])
    return chi_q - chi_inf_rad * (2.0 / math.pi) * math.atan(k_path * e_py), e_py


def orbit_course(
    pn: float,
    pe: float,
    center_ne: tuple[float, float],
    radius_m: float,
    direction: int,
    chi: float,
    k_orbit: float,
) -> tuple[float, float]:
    """Orbit vector field, eq. 10.13 (direction +1 clockwise): (chi_c, distance to centre)."""
    d = math.hypot(pn - center_ne[0], pe - center_ne[1])
    phi = math.atan2(pe - center_ne[1], pn - center_ne[0])
    phi = chi + wrap_pi(phi - chi)
    return phi + direction * (math.pi / 2.0 + math.atan(k_orbit * (d - radius_m) / radius_m)), d


# -- navigation targets ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Line:
    start_ne: tuple[float, float]
    end_ne: tuple[float, float]
    up_m: float


@dataclass(frozen=True, slots=True)
class _Orbit:
    center_ne: tuple[float, float]
    radius_m: float
    direction: int
    up_m: float


@dataclass(frozen=True, slots=True)
class _FixedRoll:
    roll_rad: float
    up_m: float


_Nav = _Line | _Orbit | _FixedRoll


class Autopilot:
    """The vehicle: model + modes + mission execution + failsafe + collision check."""

    def __init__(
        self,
        setup: SimSetup,
        params: Parameters | None = None,
        *,
        dt_s: float = 0.02,
        seed: int = 0,
    ) -> None:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.setup = setup
        self.origin = setup.origin
        self.dt_s = float(dt_s)
        self.params = params if params is not None else Parameters()
        # The scenario's airspeed and wind become the parameters' starting values, unless the
        # caller gave those parameters explicitly.
        spd, frm = wind_params_from_ned(setup.wind_ned_mps)
        scenario_values = {
            "AIRSPEED_CRUISE": setup.airspeed_mps,
            "SIM_WIND_SPD": spd,
            "SIM_WIND_DIR": frm,
        }
        for name, value in scenario_values.items():
            if name not in self.params.overridden:
                self.params.set(name, value, force=True)
        self.model = FlightModel(
            setup.start_ned, setup.heading_rad, setup.airspeed_mps, setup.wind_ned_mps, seed=seed
        )
        self.steps = 0
        self.armed = True
        self.events: list[Event] = []
        self.collisions: list[Collision] = []
        self.nav_info = NavInfo()
        self.failsafe_active = False
        self.last_gcs_heartbeat_s: float | None = None
        self.mission: list[StoredItem] = [home_item(self.origin)] + [
            waypoint_item(i + 1, wp, self.origin) for i, wp in enumerate(setup.waypoints_ned)
        ]
        self.mission_current = 1 if len(self.mission) > 1 else 0
        self.mission_complete = False
        self._params_version = -1
        self._apply_params()
        self._inside: str | None = None
        self._collision_skip = 0
        self._airspeed_override: float | None = None
        self._hold_up_m = self.model.up_m
        self._nav: _Nav | None = None
        # GUIDED state
        self._roll_target_rad = 0.0
        #: Simulated time of the last honoured SET_ATTITUDE_TARGET (None: none pending).
        self.roll_target_time_s: float | None = None
        self._guided_target: _Orbit | None = None
        self._guided_since_s = 0.0
        # AUTO state
        self._leg_start_ne: tuple[float, float] = (self.model.north_m, self.model.east_m)
        self._loiter_until_s: float | None = None
        self._loiter_started = False
        self._jumps_left: dict[int, int] = {}
        self.mode = Mode.AUTO
        self._enter_mode(Mode.AUTO if len(self.mission) > 1 else Mode.LOITER)

    # -- time and derived state ----------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Simulated time since boot, seconds."""
        return self.steps * self.dt_s

    @property
    def roll_limit_rad(self) -> float:
        return math.radians(self.params["ROLL_LIMIT_DEG"])

    @property
    def roll_target_active(self) -> bool:
        """True while a GUIDED SET_ATTITUDE_TARGET roll is being honoured."""
        return (
            self.mode == Mode.GUIDED
            and self.roll_target_time_s is not None
            and self.time_s - self.roll_target_time_s < self.params["GUIDED_TIMEOUT"]
        )

    def _apply_params(self) -> None:
        p = self.params
        self.model.limits = ModelLimits(
            roll_limit_rad=math.radians(p["ROLL_LIMIT_DEG"]),
            roll_tc_s=p["SIM_ROLL_TC"],
            alt_tc_s=p["SIM_ALT_TC"],
            climb_max_mps=p["SIM_CLIMB_MAX"],
            airspeed_tc_s=p["SIM_ARSPD_TC"],
            gust_std_mps=p["SIM_WIND_TURB"],
        )
        self.model.wind_n_mps, self.model.wind_e_mps = wind_ned_from_params(
            p["SIM_WIND_SPD"], p["SIM_WIND_DIR"]
        )
        self._params_version = p.version

    # -- commands from the ground station -----------------------------------------------------

    def set_mode(self, mode: int, reason: str = "GCS command") -> bool:
        """Switch to ArduPlane custom mode ``mode``; False if the stub does not have it.

        Asking for the current mode changes nothing (ArduPlane's ``set_mode`` returns early), so
        a repeated GUIDED keeps its roll or reposition target and AUTO its leg.
        """
        try:
            new = Mode(mode)
        except ValueError:
            return False
        if new != self.mode:
            self._enter_mode(new, reason)
        return True

    def arm(self, arm: bool, force: bool = False) -> bool:
        """Arm or disarm. Disarming in flight needs ``force`` (as ArduPlane)."""
        if arm:
            self.armed = True
            return True
        if not force:
            return False
        self.armed = False
        return True

    def set_roll_target(self, roll_rad: float) -> bool:
        """GUIDED roll command (SET_ATTITUDE_TARGET); ignored (False) in other modes."""
        if self.mode != Mode.GUIDED:
            return False
        lim = self.roll_limit_rad
        self._roll_target_rad = max(-lim, min(lim, roll_rad))
        self.roll_target_time_s = self.time_s
        return True

    def reposition(
        self, pos_ned: tuple[float, float, float], radius_m: float = 0.0, *, ccw: bool = False
    ) -> None:
        """Fly to ``pos_ned`` and orbit it (GUIDED; the caller switches mode if asked).

        A positive ``radius_m`` orbits clockwise, negative (or ``ccw``) counter-clockwise, 0
        uses WP_LOITER_RAD. A pending roll target is dropped, as a new guided waypoint does.
        """
        radius = abs(radius_m) or self.params["WP_LOITER_RAD"]
        direction = -1 if radius_m < 0 or ccw else 1
        self._guided_target = _Orbit((pos_ned[0], pos_ned[1]), radius, direction, -pos_ned[2])
        self.roll_target_time_s = None
        self._hold_up_m = -pos_ned[2]

    def set_altitude_target(self, up_m: float) -> None:
        """Change the held altitude (m above home) of the current mode's target."""
        self._hold_up_m = up_m
        if self._guided_target is not None:
            t = self._guided_target
            self._guided_target = _Orbit(t.center_ne, t.radius_m, t.direction, up_m)

    def set_airspeed(self, airspeed_mps: float | None) -> None:
        """DO_CHANGE_SPEED: override the cruise airspeed (None: back to AIRSPEED_CRUISE)."""
        self._airspeed_override = airspeed_mps

    def gcs_heartbeat(self) -> None:
        """A heartbeat from the ground station arrived (now)."""
        self.last_gcs_heartbeat_s = self.time_s
        if self.failsafe_active:
            self.failsafe_active = False
            self.events.append(StatusTextSent(SEVERITY_INFO, "GCS failsafe cleared"))

    def set_mission(self, items: list[StoredItem]) -> None:
        """Replace the mission (item 0 is home and is kept as the vehicle's own home)."""
        home = home_item(self.origin)
        self.mission = [home] + [it.with_seq(i) for i, it in enumerate(items) if i > 0]
        self._jumps_left.clear()
        self._set_current(1 if len(self.mission) > 1 else 0)

    def set_mission_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT; False if ``seq`` is out of range.

        Seq 0 (home) means the first item, as ArduPilot. In AUTO the new leg starts from the
        current position; in other modes the item is where AUTO resumes.
        """
        if not 0 <= seq < len(self.mission):
            return False
        self._set_current(max(1, seq) if len(self.mission) > 1 else 0)
        return True

    def _set_current(self, seq: int) -> None:
        changed = seq != self.mission_current
        self.mission_current = seq
        self.mission_complete = False
        self._leg_start_ne = (self.model.north_m, self.model.east_m)
        self._loiter_until_s = None
        self._loiter_started = False
        if self.mode == Mode.AUTO:
            self._begin_item()
        if changed:
            self.events.append(MissionCurrentSet(self.mission_current))

    # -- modes ----------------------------------------------------------------------------------

    def _enter_mode(self, mode: Mode, reason: str = "startup") -> None:
        m = self.model
        pos_ne = (m.north_m, m.east_m)
        self._hold_up_m = m.up_m
        self.roll_target_time_s = None
        self._guided_target = None
        if mode == Mode.LOITER:
            self._nav = _Orbit(pos_ne, self.params["WP_LOITER_RAD"], 1, m.up_m)
        elif mode == Mode.RTL:
            radius = self.params["RTL_RADIUS"] or self.params["WP_LOITER_RAD"]
            alt_cm = self.params["ALT_HOLD_RTL"]
            up = m.up_m if alt_cm < 0 else alt_cm / 100.0
            self._nav = _Orbit((0.0, 0.0), radius, 1, up)
        elif mode == Mode.CIRCLE:
            self._nav = _FixedRoll(self.roll_limit_rad / 3.0, m.up_m)
        elif mode in (Mode.MANUAL, Mode.FBWA, Mode.GUIDED):
            self._nav = _FixedRoll(0.0, m.up_m)
        if mode != self.mode:
            self.events.append(ModeSwitched(mode, reason))
            if mode == Mode.GUIDED:
                self._guided_since_s = self.time_s
        self.mode = mode
        if mode == Mode.AUTO:
            # ArduPlane: the first leg after a mode change starts at the current location.
            self._leg_start_ne = pos_ne
            self._loiter_until_s = None
            self._loiter_started = False
            self.mission_complete = False
            self._begin_item()

    def _begin_item(self) -> None:
        """Skip to the next NAV item from ``mission_current`` and aim at it (AUTO)."""
        seen = 0
        while self.mission_current < len(self.mission) and seen <= len(self.mission) * 4:
            seen += 1
            item = self.mission[self.mission_current]
            if item.command in NAV_COMMANDS:
                break
            if item.command == CMD_DO_JUMP:
                target = int(item.param1)
                left = self._jumps_left.setdefault(item.seq, int(item.param2))
                if 0 < target < len(self.mission) and left != 0:
                    if left > 0:
                        self._jumps_left[item.seq] = left - 1
                    self.mission_current = target
                    continue
            # DO_ / CONDITION_ items are not simulated: skip them.
            self.mission_current += 1
        if self.mission_current >= len(self.mission) or self.mission_current == 0:
            self._finish_mission()
            return
        item = self.mission[self.mission_current]
        self.events.append(MissionCurrentSet(self.mission_current))
        if item.command == CMD_NAV_RETURN_TO_LAUNCH:
            self._enter_mode(Mode.RTL, "mission RTL")
            return
        n, e, d = self._item_ned(item)
        self._nav = _Line(self._leg_start_ne, (n, e), -d)

    def _item_ned(self, item: StoredItem) -> tuple[float, float, float]:
        m = self.model
        if not item.has_position or (item.x == 0 and item.y == 0):
            return (m.north_m, m.east_m, -m.up_m)
        return item.to_ned(self.origin)

    def _finish_mission(self) -> None:
        m = self.model
        last = None
        for item in reversed(self.mission[1:]):
            if item.command in NAV_COMMANDS and item.has_position:
                last = item
                break
        center = (m.north_m, m.east_m) if last is None else self._item_ned(last)[:2]
        self._nav = _Orbit(center, self.params["WP_LOITER_RAD"], 1, m.up_m)
        if not self.mission_complete:
            self.mission_complete = True
            if len(self.mission) > 1:
                self.events.append(StatusTextSent(SEVERITY_INFO, "Mission complete, loitering"))
        self.mission_current = max(0, min(self.mission_current, len(self.mission) - 1))

    # -- stepping -------------------------------------------------------------------------------

    def step(self) -> None:
        """Advance the simulation by one fixed step ``dt_s``."""
        if self.params.version != self._params_version:
            self._apply_params()
        if self.mode == Mode.AUTO and not self.mission_complete:
            self._auto_update()
        self._check_failsafe()
        roll_c, up_c = self._navigate()
        airspeed_c = self._airspeed_override or self.params["AIRSPEED_CRUISE"]
        self.model.step(self.dt_s, ModelCommand(roll_c, up_c, airspeed_c))
        self.steps += 1
        self._check_collision()

    def _auto_update(self) -> None:
        nav = self._nav
        m = self.model
        item = self.mission[self.mission_current]
        if isinstance(nav, _Line):
            dn, de = nav.end_ne[0] - m.north_m, nav.end_ne[1] - m.east_m
            dist = math.hypot(dn, de)
            qn, qe = nav.end_ne[0] - nav.start_ne[0], nav.end_ne[1] - nav.start_ne[1]
            passed = (qn or qe) and (-dn * qn - de * qe) >= 0.0
            radius = self.params["WP_RADIUS"]
            if dist > radius and not passed:
                return
            self.events.append(WaypointReached(item.seq))
            if item.command in LOITER_COMMANDS:
                self._start_item_loiter(item, nav)
                return
            self._advance_from(nav.end_ne)
        elif (
            isinstance(nav, _Orbit)
            and self._loiter_started
            and self._loiter_until_s is not None
            and self.time_s >= self._loiter_until_s
        ):
            self._advance_from(nav.center_ne)

    def _start_item_loiter(self, item: StoredItem, line: _Line) -> None:
        radius = abs(item.param3) or self.params["WP_LOITER_RAD"]
        direction = -1 if item.param3 < 0 else 1
        self._nav = _Orbit(line.end_ne, radius, direction, line.up_m)
        self._loiter_started = True
        if item.command == CMD_NAV_LOITER_TIME:
            self._loiter_until_s = self.time_s + max(0.0, item.param1)
        elif item.command == CMD_NAV_LOITER_TURNS:
            lap_s = 2.0 * math.pi * radius / max(1.0, self.model.airspeed_mps)
            self._loiter_until_s = self.time_s + max(0.0, item.param1) * lap_s
        else:  # LOITER_UNLIM, LAND (landing is not simulated): orbit for ever
            self._loiter_until_s = None
            if item.command == CMD_NAV_LAND:
                self.events.append(
                    StatusTextSent(SEVERITY_WARNING, "LAND not simulated: loitering")
                )

    def _advance_from(self, reached_ne: tuple[float, float]) -> None:
        self._leg_start_ne = reached_ne
        self._loiter_until_s = None
        self._loiter_started = False
        self.mission_current += 1
        self._begin_item()

    def _navigate(self) -> tuple[float, float]:
        """(roll command rad, altitude command m up) for this step."""
        m = self.model
        p = self.params
        nav: _Nav | None = self._nav
        if self.mode == Mode.GUIDED:
            if self.roll_target_active:
                self.nav_info = NavInfo(roll_cmd_rad=self._roll_target_rad)
                return self._roll_target_rad, self._hold_up_m
            nav = self._guided_target or _FixedRoll(0.0, self._hold_up_m)
        chi = m.course_rad
        vg = max(1.0, m.groundspeed_mps)
        ff = 0.0
        if isinstance(nav, _FixedRoll) or nav is None:
            roll = nav.roll_rad if nav is not None else 0.0
            self.nav_info = NavInfo(roll_cmd_rad=roll)
            return roll, (nav.up_m if nav is not None else self._hold_up_m)
        if isinstance(nav, _Line):
            chi_c, xtrack = line_course(
                m.north_m,
                m.east_m,
                nav.start_ne,
                nav.end_ne,
                chi,
                math.radians(p["NAVF_CHI_INF"]),
                p["NAVF_K_PATH"],
            )
            target_ne, up = nav.end_ne, nav.up_m
        else:
            chi_c, d = orbit_course(
                m.north_m,
                m.east_m,
                nav.center_ne,
                nav.radius_m,
                nav.direction,
                chi,
                p["NAVF_K_ORBIT"],
            )
            xtrack = d - nav.radius_m
            if abs(xtrack) < 0.5 * nav.radius_m:
                # Feed-forward of the orbit's course rate Vg / R (coordinated turn).
                ff = nav.direction * vg / nav.radius_m
            target_ne, up = nav.center_ne, nav.up_m
        chi_rate = wrap_pi(chi_c - chi) / p["NAVF_COURSE_T"] + ff
        lim = self.roll_limit_rad
        roll = max(-lim, min(lim, math.atan(vg * chi_rate / GRAVITY_MPS2)))
        dn, de = target_ne[0] - m.north_m, target_ne[1] - m.east_m
        self.nav_info = NavInfo(
            roll_cmd_rad=roll,
            target_bearing_rad=math.atan2(de, dn),
            wp_dist_m=math.hypot(dn, de),
            alt_error_m=up - m.up_m,
            xtrack_error_m=xtrack,
        )
        return roll, up

    def _check_failsafe(self) -> None:
        p = self.params
        if (
            self.mode != Mode.GUIDED
            or self.failsafe_active
            or not p["FS_GCS_ENABL"]
            or self.last_gcs_heartbeat_s is None
            # Counted from entering GUIDED too: a stale heartbeat from before is no loss.
            or self.time_s - max(self.last_gcs_heartbeat_s, self._guided_since_s)
            <= p["FS_LONG_TIMEOUT"]
        ):
            return
        self.failsafe_active = True
        to_rtl = p["FS_LONG_ACTN"] == 1 or len(self.mission) <= 1
        action = "RTL" if to_rtl else "AUTO"
        self.events.append(
            StatusTextSent(
                SEVERITY_CRITICAL,
                f"GCS failsafe: no heartbeat for {p['FS_LONG_TIMEOUT']:g} s, {action}",
            )
        )
        self._enter_mode(Mode.RTL if to_rtl else Mode.AUTO, "GCS failsafe")

    def _check_collision(self) -> None:
        world = self.setup.world
        if world is None:
            return
        if self._collision_skip > 0:
            self._collision_skip -= 1
            return
        m = self.model
        pos = m.pos_ned
        clearance = world.distance_m(pos)
        hit = world.contains(pos) if clearance <= 0.0 else None
        if hit is None:
            # Nothing can be hit before the vehicle has flown the clearance: skip the checks
            # until half of it is flown (the margin covers speed changes meanwhile).
            speed = math.hypot(m.groundspeed_mps, m.climb_mps) + 1.0
            steps = 0.5 * clearance / (speed * self.dt_s)
            self._collision_skip = 1 << 30 if math.isinf(steps) else max(0, int(steps) - 1)
        if hit is not None and hit != self._inside:
            event = Collision(hit, self.time_s, pos)
            self.collisions.append(event)
            self.events.append(event)
        self._inside = hit

    def drain_events(self) -> list[Event]:
        """Events since the last call (oldest first)."""
        events, self.events = self.events, []
        return events
