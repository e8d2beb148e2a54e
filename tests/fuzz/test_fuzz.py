"""CI-sized fuzzing of every outside input (``tests/fuzz/targets.py``), with hypothesis.

About 10,000 inputs per target; 5,000 for ``service_mavlink`` (the engine runs on most
inputs) and the two TOML targets (each accepted file builds an engine or a camera), which
took a minute for 10,000 on a loaded machine. Derandomized: the same inputs on every run,
so a failure here is reproducible; the coverage-guided search with the large budget is
``scripts/fuzz.py``.
"""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz.targets import TARGETS

#: Inputs per target in CI.
EXAMPLES = {
    "vehicle_state": 10_000,
    "service_mavlink": 5_000,
    "sitl_mavlink": 10_000,
    "mqtt_payloads": 10_000,
    "scenario_toml": 5_000,
    "config_toml": 5_000,
}


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_target_survives_fuzzed_inputs(name: str) -> None:
    target = TARGETS[name]

    @settings(
        max_examples=EXAMPLES[name],
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(st.binary(max_size=2048))
    def run(data: bytes) -> None:
        target(data)

    run()


def test_every_target_has_a_ci_budget() -> None:
    assert set(EXAMPLES) == set(TARGETS)
