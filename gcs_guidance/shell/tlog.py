"""Telemetry log (``.tlog``) writer in pymavlink's format.

A tlog is a plain concatenation of records, each an 8-byte big-endian unsigned count of
microseconds since the UNIX epoch followed by one raw MAVLink packet, exactly as
``mavutil``'s logfile writes them; ``mavutil.mavlink_connection(path)``, ``mavlogdump.py``
and MAVExplorer read it back.

Write *whole packets*: for received data log each decoded message's ``get_msgbuf()``
(a stream chunk may hold half a packet), for sent data the bytes ``MavCodec.encode``
returned. Both directions go to the same file, in the order they happen.

Writes are buffered and flushed at least every ``flush_interval_s`` (checked on each write;
call :meth:`TlogWriter.flush` from a periodic task to bound the loss window when traffic
stops) and on close, which also fsyncs. The writes are small appends to a local file, cheap
enough to do on the event loop.
"""

from __future__ import annotations

import os
import struct
import time
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from gcs_guidance.errors import ConfigError

_TIMESTAMP = struct.Struct(">Q")


def tlog_path(directory: str | os.PathLike[str], unix_time_s: float, prefix: str = "gcs") -> Path:
    """A fresh file name like ``DIR/gcs-20261212T081500Z.tlog`` (``-N`` added if taken)."""
    stamp = datetime.fromtimestamp(unix_time_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    base = Path(directory)
    path = base / f"{prefix}-{stamp}.tlog"
    n = 1
    while path.exists():
        path = base / f"{prefix}-{stamp}-{n}.tlog"
        n += 1
    return path


class TlogWriter:
    """Append MAVLink packets with timestamps to a ``.tlog`` file; use as a context manager."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        append: bool = False,
        flush_interval_s: float = 1.0,
        make_dirs: bool = True,
    ) -> None:
        if not flush_interval_s >= 0.0:
            raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        try:
            if make_dirs:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[bytes] | None = open(self.path, "ab" if append else "wb")  # noqa: SIM115
        except OSError as exc:
            raise ConfigError(f"tlog {str(self.path)!r}: cannot open for writing: {exc}") from exc
        self._last_flush_mono_s = time.monotonic()
        self.packets_written = 0
        self.bytes_written = 0
        self.dropped_after_close = 0
        self.write_errors = 0

    @property
    def closed(self) -> bool:
        return self._f is None

    def write(self, packet: bytes, timestamp_us: int | None = None) -> bool:
        """Log one raw packet; ``timestamp_us`` defaults to the wall clock now.

        Returns False (and counts) if the log is closed or the write failed: losing a log
        record must never take the guidance loop down.
        """
        f = self._f
        if f is None:
            self.dropped_after_close += 1
            return False
        if timestamp_us is None:
            timestamp_us = time.time_ns() // 1000
        try:
            f.write(_TIMESTAMP.pack(timestamp_us) + packet)
        except (OSError, ValueError):
            self.write_errors += 1
            return False
        self.packets_written += 1
        self.bytes_written += 8 + len(packet)
        now = time.monotonic()
        if now - self._last_flush_mono_s >= self.flush_interval_s:
            self._flush(now)
        return True

    def write_message(self, msg: Any, timestamp_us: int | None = None) -> bool:
        """Log a decoded pymavlink message by its original bytes (``get_msgbuf()``)."""
        return self.write(bytes(msg.get_msgbuf()), timestamp_us)

    def flush(self) -> None:
        self._flush(time.monotonic())

    def _flush(self, now_mono_s: float) -> None:
        self._last_flush_mono_s = now_mono_s
        if self._f is None:
            return
        try:
            self._f.flush()
        except OSError:
            self.write_errors += 1

    def close(self) -> None:
        """Flush, fsync and close (idempotent)."""
        f = self._f
        if f is None:
            return
        self._f = None
        try:
            f.flush()
            os.fsync(f.fileno())
        except OSError:
            self.write_errors += 1
        finally:
            f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        # Last resort if an owner forgot close(): flush what is buffered.
        f = getattr(self, "_f", None)
        if f is not None:
            try:
                f.flush()
                f.close()
            except Exception:
                pass
