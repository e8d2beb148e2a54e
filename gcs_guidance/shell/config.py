"""Service configuration files (TOML), validated once at the edge.

```toml
[service]
sysid = 255              # our MAVLink system id (the GCS)
link_timeout_s = 3.0     # vehicle heartbeat silence that means link lost
roll_rate_hz = 20.0      # roll commands per second of vehicle time while avoiding
[planner]
w = 0.005                # length weight of the edge cost J
k_sigma = 2.0            # sweet-spot ellipse size that counts as occupied
safety_margin_m = 5.0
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
from gcs_guidance.core.guidance import FollowerConfig
from gcs_guidance.core.planner import PlannerConfig
from gcs_guidance.errors import ConfigError

_SCHEMA: dict[str, dict[str, type]] = {
    "service": {"sysid": int, "link_timeout_s": float, "roll_rate_hz": float},
    "planner": {"w": float, "k_sigma": float, "safety_margin_m": float, "risk_cap_m": float},
    "guidance": {
        "acceptance_radius_m": float,
        "roll_limit_deg": float,
        "clear_frames_to_rejoin": int,
    },
}


@dataclass(frozen=True)
class FileConfig:
    engine: EngineConfig
    sysid: int = 255
    link_timeout_s: float = 3.0
    roll_rate_hz: float = 20.0


def _value(source: str, key: str, raw: Any, kind: type) -> Any:
    if kind is float and raw == "inf":
        return math.inf
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ConfigError(f"{source}: {key}: expected a number, got {raw!r}")
    if kind is int and not isinstance(raw, int):
        raise ConfigError(f"{source}: {key}: expected an integer, got {raw!r}")
    value = kind(raw)
    if not (value >= 0):
        raise ConfigError(f"{source}: {key}: must be >= 0, got {raw!r}")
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
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from err
    values: dict[str, dict[str, Any]] = {}
    for section, body in doc.items():
        if section not in _SCHEMA:
            raise ConfigError(f"{source}: {section}: unknown section")
        if not isinstance(body, dict):
            raise ConfigError(f"{source}: {section}: expected a table")
        for key, raw in body.items():
            if key not in _SCHEMA[section]:
                raise ConfigError(f"{source}: {section}.{key}: unknown key")
            values.setdefault(section, {})[key] = _value(
                source, f"{section}.{key}", raw, _SCHEMA[section][key]
            )
    planner = (
        replace(engine.planner, **values.get("planner", {}))
        if "planner" in values
        else (engine.planner)
    )
    g = values.get("guidance", {})
    follower = engine.follower
    if "roll_limit_deg" in g:
        follower = replace(follower, roll_limit_rad=math.radians(g.pop("roll_limit_deg")))
    try:
        planner = PlannerConfig(**{f: getattr(planner, f) for f in PlannerConfig.__slots__})
        follower = FollowerConfig(**{f: getattr(follower, f) for f in FollowerConfig.__slots__})
        new_engine = replace(engine, planner=planner, follower=follower, **g)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{source}: {err}") from err
    svc = values.get("service", {})
    return FileConfig(new_engine, **svc)
