"""The signing key file: what ``--signing-key-file F`` holds.

MAVProxy's ``signing setup PASSPHRASE`` (and ``signing key PASSPHRASE``) turn the passphrase
into the 32-byte MAVLink 2 secret key as ``sha256(passphrase.encode("ascii"))``
(``MAVProxy/modules/mavproxy_signing.py``, ``passphrase_to_key``); QGroundControl and Mission
Planner hash the text the user types the same way. So the file holds, on its first line
that is neither blank nor a ``#`` comment, either

- the passphrase exactly as typed after ``signing setup`` (printable ASCII, no whitespace:
  MAVProxy splits its command line on whitespace, so it could not type one), or
- ``hex:`` and 64 hexadecimal digits: the 32 key bytes themselves, for keys made elsewhere.

Surrounding whitespace and the line end are ignored.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

#: The length of a MAVLink 2 secret key (bytes).
KEY_LEN = 32
_HEX_PREFIX = "hex:"


class SigningKeyError(ValueError):
    """A key file that cannot be read or holds no usable key; the message names the file."""


def passphrase_to_key(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup PASSPHRASE`` derives (sha256 of the ASCII)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def parse_key(text: str, where: str = "key file") -> bytes:
    """The secret key that ``text`` (a key file's contents) describes; see the module doc."""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.lower().startswith(_HEX_PREFIX):
            digits = line[len(_HEX_PREFIX) :].strip()
            if len(digits) != 2 * KEY_LEN:
                raise SigningKeyError(
                    f"{where}: 'hex:' needs {2 * KEY_LEN} hex digits (32 bytes), got {len(digits)}"
                )
            try:
                return bytes.fromhex(digits)
            except ValueError:
                raise SigningKeyError(f"{where}: 'hex:' key is not hexadecimal") from None
        if not line.isascii() or not line.isprintable():
            raise SigningKeyError(
                f"{where}: the passphrase must be printable ASCII (MAVProxy hashes its ASCII)"
            )
        if any(c.isspace() for c in line):
            raise SigningKeyError(
                f"{where}: the passphrase contains whitespace; MAVProxy's 'signing setup"
                " PASSPHRASE' takes one word, so no MAVProxy user could share this key"
            )
        return passphrase_to_key(line)
    raise SigningKeyError(f"{where}: no key (the file is empty or only comments)")


def load_key_file(path: Path) -> bytes:
    """Read and parse a key file; :class:`SigningKeyError` names the file and the reason."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot read the signing key: {err.strerror}") from None
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise SigningKeyError(
            f"{path}: not a text file; write the passphrase, or hex: and 64 hex digits"
        ) from None
    return parse_key(text, str(path))


def readable_by_others(path: Path) -> bool:
    """Whether the group or others may read or write the key file (its POSIX mode bits):
    worth a warning, as ssh gives for a private key."""
    try:
        return bool(path.stat().st_mode & 0o077)
    except OSError:
        return False
