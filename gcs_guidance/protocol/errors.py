"""Exceptions of the sans-I/O protocol layer (all derive from :class:`GuidanceError`)."""

from __future__ import annotations

from gcs_guidance.errors import GuidanceError


class ProtocolError(GuidanceError):
    """Base class of errors raised by :mod:`gcs_guidance.protocol` for bad *caller* input.

    Bad *wire* input (garbage bytes, bad CRC, unexpected messages) is never raised: it is
    counted and dropped (docs/design.md).
    """


class UnknownModeError(ProtocolError, ValueError):
    """A flight-mode name is not in the ArduPlane mode table."""


class InvalidCommandError(ProtocolError, ValueError):
    """A command argument is out of range or not finite (the message names it)."""
