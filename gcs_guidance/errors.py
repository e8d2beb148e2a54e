"""Exceptions of the gcs_guidance package: one base class, specific subclasses."""


class GuidanceError(Exception):
    """Base class of every error raised by gcs_guidance."""


class InvalidInputError(GuidanceError, ValueError):
    """A value handed to the planning core is malformed (NaN attitude, zero airspeed, ...)."""


class ConfigError(GuidanceError):
    """A configuration file or option is invalid; the message names the file, field and reason."""
