"""Exceptions of the sitl package: one base class, specific subclasses."""

from __future__ import annotations


class SitlError(Exception):
    """Base class of every error raised by sitl."""


class SitlConfigError(SitlError, ValueError):
    """A configuration value (CLI option, connection string, parameter) is invalid.

    The message names the option or field and the reason, e.g.
    ``--out 'udp:nohost': expected udp:HOST:PORT``.
    """


class ParameterError(SitlError, ValueError):
    """A parameter name is unknown or a value is outside its range."""
