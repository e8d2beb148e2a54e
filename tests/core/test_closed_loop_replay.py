"""Performance work leaves the core's results unchanged: recorded closed-loop frames (see
``tests/core/closed_loop.py``) give, bitwise, the outputs the fixture's commit gave."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.closed_loop import FLIGHTS, GOLDEN, compute, load_frames


@pytest.fixture(scope="module")
def outputs() -> dict[str, np.ndarray]:
    return compute(load_frames())


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    with np.load(GOLDEN) as z:
        return {k: z[k] for k in z.files}


def test_the_fixture_covers_every_flight_and_plans(golden: dict[str, np.ndarray]) -> None:
    for family, command, keep in FLIGHTS:
        plans = golden[f"{family}-{command}/plan"]
        assert plans.shape == (keep,)
        assert np.count_nonzero(plans != "") > keep // 2


@pytest.mark.parametrize(
    "field",
    [
        "detections",
        "memory",
        "plan",
        "occupied",
        "risk",
        "rejoin_occupied",
        "segments",
        "cost_heading",
    ],
)
def test_outputs_are_unchanged(
    field: str, outputs: dict[str, np.ndarray], golden: dict[str, np.ndarray]
) -> None:
    for family, command, _ in FLIGHTS:
        key = f"{family}-{command}/{field}"
        got, want = outputs[key], golden[key]
        if field == "cost_heading":
            np.testing.assert_array_equal(got, want)
            continue
        bad = np.flatnonzero(got != want)
        assert bad.size == 0, f"{key}: {bad.size} frames differ, first {bad[:5].tolist()}"
