"""MAVLink 2 signing shared by both ends: the ground station and the SITL vehicle.

A neutral package, as the design asks of plumbing that both sides need (it imports neither
``gcs_guidance`` nor ``sitl``, only pymavlink and the standard library):

- :mod:`.keys`: the key file (a MAVProxy ``signing setup`` passphrase, or ``hex:`` 32 bytes).
- :mod:`.signing`: pymavlink's signing switched on for one ``MAVLink`` object, with
  ArduPilot's accept list for unsigned packets and counters of what was rejected and why.
- :mod:`.session`: one program's signing over all its links, its timestamp persisted in a
  small file so that a restart never re-uses a timestamp (a replay is then rejected).

The cryptography is pymavlink's (``MAVLink_message.sign_packet``/``MAVLink.check_signature``).
"""

from mavsign.keys import (
    SigningKeyError,
    load_key_file,
    parse_key,
    passphrase_to_key,
    readable_by_others,
)
from mavsign.session import SigningSession, default_timestamp_file
from mavsign.signing import (
    ACCEPT_UNSIGNED_IDS,
    SIGNING_EPOCH_UNIX_S,
    LinkSigning,
    Rejection,
    SigningCounts,
    timestamp_10us,
)

__all__ = [
    "ACCEPT_UNSIGNED_IDS",
    "SIGNING_EPOCH_UNIX_S",
    "LinkSigning",
    "Rejection",
    "SigningCounts",
    "SigningKeyError",
    "SigningSession",
    "default_timestamp_file",
    "load_key_file",
    "parse_key",
    "passphrase_to_key",
    "readable_by_others",
    "timestamp_10us",
]
