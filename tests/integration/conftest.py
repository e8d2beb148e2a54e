"""The integration tests use the package's own pytest plugin (``gcs_guidance.testing``), so
that it stays honest. Its fixtures are imported here rather than loaded with
``pytest_plugins``, which pytest accepts only in the root conftest."""

from gcs_guidance.testing import gcs_flight, gcs_vehicle

__all__ = ["gcs_flight", "gcs_vehicle"]
