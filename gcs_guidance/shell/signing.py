"""MAVLink 2 signing options of ``run`` and ``sim``: the key file, ``--require-signed``.

The key file format, the timestamp rules and their persistence are :mod:`mavsign`'s (shared
with the SITL). Here: the options as a value, read once at the edge with errors that name
the file, and the command-line flags.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, field
from pathlib import Path

from gcs_guidance.errors import ConfigError

log = logging.getLogger("gcs_guidance.signing")

# mavsign (and through it pymavlink's dialect) is imported where a key is read: the parser
# that `gcs-guidance health`, the container check, builds stays light.


@dataclass(frozen=True)
class SigningOptions:
    """Sign everything sent with ``key``; with ``require_signed`` obey only telemetry that
    is validly signed (RADIO_STATUS and RADIO excepted: a telemetry radio injects them
    unsigned). ``timestamp_file``: where the signing timestamp is persisted (None: not)."""

    key: bytes = field(repr=False)
    require_signed: bool = False
    timestamp_file: Path | None = None
    key_file: Path | None = None

    @classmethod
    def from_files(
        cls,
        key_file: Path,
        *,
        require_signed: bool = False,
        timestamp_file: Path | None = None,
        role: str = "gcs",
    ) -> SigningOptions:
        """Read ``key_file`` (ConfigError naming it when unusable); the timestamp file
        defaults to ``KEYFILE.<role>-timestamp`` beside it."""
        from mavsign import (
            SigningKeyError,
            default_timestamp_file,
            load_key_file,
            readable_by_others,
        )

        try:
            key = load_key_file(key_file)
        except SigningKeyError as err:
            raise ConfigError(f"--signing-key-file {err}") from None
        if readable_by_others(key_file):
            log.warning("%s: others may read the signing key; chmod 600 it", key_file)
        return cls(
            key=key,
            require_signed=require_signed,
            timestamp_file=timestamp_file or default_timestamp_file(key_file, role),
            key_file=key_file,
        )


def add_signing_args(p: argparse.ArgumentParser) -> None:
    """``--signing-key-file``, ``--require-signed``, ``--signing-timestamp-file``."""
    p.add_argument(
        "--signing-key-file",
        type=Path,
        metavar="F",
        help="MAVLink 2 signing: sign everything sent with this key; F holds the passphrase"
        " of MAVProxy's 'signing setup PASSPHRASE' (or hex: and 64 hex digits); default: no"
        " signing",
    )
    p.add_argument(
        "--require-signed",
        action="store_true",
        help="with --signing-key-file: ignore telemetry that is unsigned or wrongly signed"
        " (counted, logged once); default: accept it",
    )
    p.add_argument(
        "--signing-timestamp-file",
        type=Path,
        metavar="T",
        help="where the signing timestamp is persisted across restarts (default:"
        " F.gcs-timestamp beside the key file)",
    )


def signing_from_args(args: argparse.Namespace) -> SigningOptions | None:
    """The options the flags ask for (None: no signing); ConfigError on a bad combination."""
    key_file = getattr(args, "signing_key_file", None)
    if key_file is None:
        if getattr(args, "require_signed", False):
            raise ConfigError("--require-signed needs --signing-key-file")
        if getattr(args, "signing_timestamp_file", None) is not None:
            raise ConfigError("--signing-timestamp-file needs --signing-key-file")
        return None
    return SigningOptions.from_files(
        key_file,
        require_signed=bool(args.require_signed),
        timestamp_file=args.signing_timestamp_file,
    )
