"""Service configuration files (TOML), validated once at the edge.

```toml
[service]
sysid = 255              # our MAVLink system id (the GCS)
link_timeout_s = 3.0     # vehicle heartbeat silence that means link lost
roll_rate_hz = 20.0      # roll commands per second of vehicle time while avoiding
[planner]
w = 0.005                # length weight of the edge cost J
k_sigma = 2.0            # sweet-spot ellipse size that counts as occupied
safety_margin_m = 8.0
risk_cap_m = 50.0        # "inf" for the paper's exact risk measure
[guidance]
acceptance_radius_m = 30.0
roll_limit_deg = 30.0
clear_frames_to_rejoin = 10
```
Errors name the file, the key and the reason.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from gcs_guidance.core.engine import EngineConfig
from gcs_guidance.errors import ConfigError

# key -> (type, lowest, highest, lowest allowed itself); "inf" only where it means "no cap".
_Bound = tuple[type, float, float, bool]
_SCHEMA: dict[str, dict[str, _Bound]] = {
    "service": {
        "sysid": (int, 1, 255, True),
        "link_timeout_s": (float, 0.0, 3600.0, False),
        "roll_rate_hz": (float, 0.0, 200.0, False),
    },
    "planner": {
        "w": (float, 0.0, 1e6, True),
        "k_sigma": (float, 0.0, 10.0, True),
        "safety_margin_m": (float, 0.0, 1000.0, True),
        "risk_cap_m": (float, 0.0, math.inf, False),
        "goal_pull": (float, 0.0, 1e6, True),
        "coarse_block_fraction": (float, 0.0, 1.0, True),
        "coarse_occupied_cost": (float, 0.0, math.inf, True),
        "least_risk_hold_m": (float, 0.0, 1000.0, True),
    },
    "perception": {
        "min_pixels": (int, 1, 10000, True),
    },
    "guidance": {
        "acceptance_radius_m": (float, 0.0, 10000.0, False),
        "roll_limit_deg": (float, 0.0, 89.0, False),
        "clear_frames_to_rejoin": (int, 1, 10000, True),
        "roll_block_horizon_m": (float, 0.0, math.inf, False),
        "roll_rejoin_horizon_m": (float, 0.0, math.inf, False),
        "rejoin_max_bearing_deg": (float, 0.0, 180.0, False),
        "bounce_window_s": (float, 0.0, 3600.0, True),
        "rejoin_bounce_bearing_deg": (float, 0.0, 180.0, False),
        "bounce_exempt_m": (float, 0.0, math.inf, True),
        "bounce_hold_s": (float, 0.0, math.inf, True),
        "rejoin_in_view": (int, 0, 1, True),
        "roll_pursuit_min_m": (float, 0.0, 10000.0, True),
        "roll_pursuit_max_crab_deg": (float, 0.0, 180.0, True),
        "reposition_aim_m": (float, 0.0, 10000.0, True),
        "escape_bearings": (int, 0, 720, True),
        "escape_reach_m": (float, 0.0, 10000.0, False),
        "escape_margin_cap_m": (float, 0.0, 1000.0, True),
        "escape_tolerance_m": (float, 0.0, 1000.0, True),
        "escape_max_crab_deg": (float, 0.0, 180.0, True),
        "no_path_margin_m": (float, 0.0, 1000.0, True),
        "far_block_m": (float, 0.0, math.inf, False),
        "far_block_frames": (int, 1, 10000, True),
        "far_keepout_range_m": (float, 0.0, math.inf, False),
        "confirm_hits": (int, 1, 10000, True),
        "confirm_near_m": (float, 0.0, 10000.0, True),
        "shortcut_gain": (float, 0.0, 1.0, True),
        "shortcut_extra_margin_m": (float, 0.0, 1000.0, True),
        "shortcut_goal": (int, 0, 1, True),
        "shortcut_goal_ratio": (float, 1.0, math.inf, True),
        "seen_plan_cost": (float, 0.0, 1e6, True),
        "seen_plan_m": (float, 0.0, 10000.0, True),
        "seen_range_m": (float, 0.0, 10000.0, False),
        "seen_edge_m": (float, 0.0, 1000.0, True),
        "seen_skip_m": (float, 0.0, 10000.0, True),
        "seen_cell_m": (float, 0.5, 100.0, True),
        "seen_plan_roll": (int, 0, 1, True),
        "seen_way_crab_deg": (float, 0.0, math.inf, True),
        "corridor_cost": (float, 0.0, 1e6, True),
        "corridor_m": (float, 0.0, 10000.0, False),
        "commit_drop_passed": (int, 0, 1, True),
        "camera_pan_max_deg": (float, 0.0, 90.0, True),
        "camera_pan_deadband_deg": (float, 0.0, 90.0, True),
        "reflex_s": (float, 0.0, 60.0, True),
        "reflex_hit_m": (float, 0.0, 1000.0, True),
        "reflex_escape_s": (float, 0.0, 60.0, False),
        "reflex_max_s": (float, 0.0, 600.0, False),
        "reflex_follow_plan": (int, 0, 1, True),
        "reflex_min_s": (float, 0.0, 60.0, True),
        "rejoin_lead_s": (float, 0.0, 60.0, True),
    },
}
# key -> the words it may be.
_CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    "guidance": {"plan_frame": ("course", "heading")},
}


@dataclass(frozen=True)
class FileConfig:
    engine: EngineConfig
    sysid: int = 255
    link_timeout_s: float = 3.0
    roll_rate_hz: float = 20.0


def _value(source: str, key: str, raw: Any, bound: _Bound) -> Any:
    kind, lo, hi, lo_ok = bound
    if kind is float and raw == "inf" and math.isinf(hi):
        return math.inf
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ConfigError(f"{source}: {key}: expected a number, got {raw!r}")
    if kind is int and not isinstance(raw, int):
        raise ConfigError(f"{source}: {key}: expected an integer, got {raw!r}")
    value = kind(raw)
    if math.isnan(value) or (math.isinf(value) and not math.isinf(hi)):
        raise ConfigError(f"{source}: {key}: must be finite, got {raw!r}")
    if value < lo or (value == lo and not lo_ok) or value > hi:
        low = f">= {lo:g}" if lo_ok else f"> {lo:g}"
        raise ConfigError(f"{source}: {key}: must be {low} and <= {hi:g}, got {raw!r}")
    return value


def load_config(path: Path | None, engine: EngineConfig) -> FileConfig:
    """Merge a TOML file (or nothing) over ``engine`` and the service defaults."""
    if path is None:
        return FileConfig(engine)
    source = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{source}: cannot read: {err.strerror}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{source}: not UTF-8 text: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from err
    values: dict[str, dict[str, Any]] = {}
    for section, body in doc.items():
        if section not in _SCHEMA:
            raise ConfigError(f"{source}: {section}: unknown section")
        if not isinstance(body, dict):
            raise ConfigError(f"{source}: {section}: expected a table")
        for key, raw in body.items():
            choices = _CHOICES.get(section, {}).get(key)
            if choices is not None:
                if raw not in choices:
                    words = " or ".join(repr(c) for c in choices)
                    raise ConfigError(f"{source}: {section}.{key}: must be {words}, got {raw!r}")
                values.setdefault(section, {})[key] = raw
                continue
            if key not in _SCHEMA[section]:
                raise ConfigError(f"{source}: {section}.{key}: unknown key")
            values.setdefault(section, {})[key] = _value(
                source, f"{section}.{key}", raw, _SCHEMA[section][key]
            )
    g = dict(values.get("guidance", {}))
    try:
        planner = replace(engine.planner, **values.get("planner", {}))
        perception = replace(engine.perception, **values.get("perception", {}))
        follower = engine.follower
        if "roll_limit_deg" in g:
            follower = replace(follower, roll_limit_rad=math.radians(g.pop("roll_limit_deg")))
        for deg in (
            "rejoin_max_bearing_deg",
            "rejoin_bounce_bearing_deg",
            "roll_pursuit_max_crab_deg",
            "escape_max_crab_deg",
            "seen_way_crab_deg",
            "camera_pan_max_deg",
            "camera_pan_deadband_deg",
        ):
            if deg in g:
                g[deg.removesuffix("_deg") + "_rad"] = math.radians(g.pop(deg))
        new_engine = replace(engine, planner=planner, perception=perception, follower=follower, **g)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{source}: {err}") from err
    svc = values.get("service", {})
    return FileConfig(new_engine, **svc)
