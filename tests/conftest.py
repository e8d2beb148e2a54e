"""Options for the whole test suite."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    # Here, not in tests/arduplane/: pytest only takes options from conftests it loads
    # at start, and a run of the whole suite loads this one first.
    parser.addoption(
        "--arduplane",
        metavar="PATH",
        default=None,
        help="ArduPilot's ArduPlane SITL binary for tests/arduplane (default: $GCS_ARDUPLANE,"
        " else ../shared/ardupilot/arduplane next to the repository)",
    )
