"""The link cut the integration tests fly: flight-test with the vehicle silent for 5 s
mid-avoidance, against the service's 3 s heartbeat timeout."""

from __future__ import annotations

from typing import Any

from gcs_guidance.shell.sim import SimOptions


def link_cut_options(**options: Any) -> SimOptions:
    """``SimOptions`` for the cut, plus ``options``. In lockstep the link-health clock is
    the simulated one, so the 5 s of silence trip the 3 s timeout on any machine. The
    vehicle's own GCS failsafe (FS_LONG_TIMEOUT, 5 s by default) is set longer than the
    outage: at 5 s it would switch to RTL, which the service rightly never overrides."""
    return SimOptions(
        scenario="flight-test",
        link_pause_s=5.0,
        link_timeout_s=3.0,
        sitl_params={"FS_LONG_TIMEOUT": 10.0},
        **options,
    )
