"""One program's signing over all its links, with its timestamp persisted.

The MAVLink 2 signing spec asks a signer never to re-use a timestamp, across restarts too.
ArduPilot stores the key with the newest timestamp (every 30 s and on a GPS time fix) and on
boot starts one minute past the stored value, so a packet sent after the last save is not
re-used either (``GCS_Signing.cpp``). This does the same, with the wall clock in the role
of GPS time:

- the start timestamp is ``max(stored + 1 min, wall clock)``;
- :meth:`SigningSession.tick` (the caller runs it every few seconds) raises every link to the
  wall clock and rewrites the file when ``save_period_s`` has passed; :meth:`close` saves.

The timestamp file holds one decimal integer (10 us units since 2015-01-01 UTC) and a line
end; it is replaced atomically (written beside it, then renamed). Its default place is
beside the key file (:func:`default_timestamp_file`); a file that cannot be written is
reported once and signing goes on (a restart then relies on the wall clock alone).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mavsign.keys import SigningKeyError
from mavsign.signing import (
    ACCEPT_UNSIGNED_IDS,
    ONE_MINUTE_10US,
    LinkSigning,
    Rejection,
    SigningCounts,
    StreamKey,
    timestamp_10us,
)

log = logging.getLogger(__name__)


def default_timestamp_file(key_file: Path, role: str) -> Path:
    """Where a program in ``role`` (``gcs``, ``vehicle``) keeps its timestamp by default:
    ``KEYFILE.ROLE-timestamp`` beside the key file (one per role, so a ``sim`` that runs
    both ends with one key keeps two)."""
    return key_file.with_name(f"{key_file.name}.{role}-timestamp")


def read_timestamp(path: Path) -> int:
    """The stored timestamp (0 when the file does not exist yet)."""
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        return 0
    except (OSError, UnicodeDecodeError) as err:
        raise SigningKeyError(f"{path}: cannot read the signing timestamp: {err}") from None
    if not text.isdigit():
        raise SigningKeyError(
            f"{path}: the signing timestamp file must hold one decimal integer; delete it to"
            " start from the wall clock"
        )
    return int(text)


def write_timestamp(path: Path, value: int) -> None:
    """Replace the file atomically with ``value`` (raises OSError)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="ascii") as f:
        f.write(f"{int(value)}\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class SigningSession:
    """Signing for every link of one program: one key, one stream table, one stored clock.

    ``accept_unsigned``: ids accepted without a valid signature (default ArduPilot's list),
    None to accept every unsigned packet. ``now_unix_s``: the wall clock at start (passed in,
    so the session is testable; the shell reads the clock). ``on_reject`` is called with
    every packet refused, on any link.
    """

    def __init__(
        self,
        key: bytes,
        *,
        now_unix_s: float,
        timestamp_file: Path | None = None,
        accept_unsigned: frozenset[int] | None = ACCEPT_UNSIGNED_IDS,
        save_period_s: float = 10.0,
        on_reject: Callable[[Rejection], None] | None = None,
    ) -> None:
        self.key = bytes(key)
        self.timestamp_file = timestamp_file
        self.accept_unsigned = accept_unsigned
        self.save_period_s = save_period_s
        stored = read_timestamp(timestamp_file) if timestamp_file is not None else 0
        self.stored_timestamp = stored
        self.start_timestamp = max(
            stored + ONE_MINUTE_10US if stored else 0, timestamp_10us(now_unix_s)
        )
        self.streams: dict[StreamKey, int] = {}
        self.links: dict[int, LinkSigning] = {}
        self._closed_counts = SigningCounts()
        self._closed_max_ts = self.start_timestamp
        self._last_save_s = now_unix_s
        self._save_failed = False
        self.first_rejection: Rejection | None = None
        self.on_reject = on_reject

    def attach(self, mav: Any, link_id: int) -> LinkSigning:
        """Sign and check everything on ``mav`` (a pymavlink ``MAVLink``) from now on."""
        link = LinkSigning(
            mav,
            self.key,
            link_id=link_id & 0xFF,
            timestamp_10us=max(self._closed_max_ts, self.newest_timestamp),
            accept_unsigned=self.accept_unsigned,
            streams=self.streams,
            on_reject=self._on_reject,
        )
        self.links[link_id] = link
        return link

    def detach(self, link_id: int) -> None:
        """Forget a closed link (its counts and timestamp still count)."""
        link = self.links.pop(link_id, None)
        if link is not None:
            self._closed_counts.add(link.counts)
            self._closed_max_ts = max(self._closed_max_ts, link.timestamp)

    def _on_reject(self, rejection: Rejection) -> None:
        if self.first_rejection is None:
            self.first_rejection = rejection
        if self.on_reject is not None:
            self.on_reject(rejection)

    @property
    def counts(self) -> SigningCounts:
        total = SigningCounts()
        total.add(self._closed_counts)
        for link in self.links.values():
            total.add(link.counts)
        return total

    @property
    def newest_timestamp(self) -> int:
        """The highest timestamp any link has used or will use next."""
        return max([self._closed_max_ts, *(link.timestamp for link in self.links.values())])

    def tick(self, now_unix_s: float) -> None:
        """Raise every link to the wall clock; save the timestamp when it is due."""
        wall = timestamp_10us(now_unix_s)
        for link in self.links.values():
            link.advance_to(wall)
        if now_unix_s - self._last_save_s >= self.save_period_s:
            self._last_save_s = now_unix_s
            self.save()

    def save(self) -> bool:
        """Write the newest timestamp now; False (logged once) when the file cannot be written."""
        if self.timestamp_file is None:
            return True
        try:
            write_timestamp(self.timestamp_file, self.newest_timestamp)
        except OSError as err:
            if not self._save_failed:
                self._save_failed = True
                log.warning(
                    "cannot persist the signing timestamp to %s (%s): after a restart, replays"
                    " are rejected only by the wall clock; pass a writable timestamp file",
                    self.timestamp_file,
                    err.strerror or err,
                )
            return False
        return True

    def close(self) -> None:
        """Save on the way out (a restart then starts past every timestamp used)."""
        self.save()
