"""MAVLink wire codec: re-exported from the neutral ``mavcommon.codec``, which both the
service and the SITL use (one codec with resync for both ends)."""

from mavcommon.codec import (
    SIGNING_EPOCH_UNIX_S,
    CodecStats,
    MavCodec,
    MavMessage,
    mavlink,
    signing_timestamp_10us,
)

__all__ = [
    "SIGNING_EPOCH_UNIX_S",
    "CodecStats",
    "MavCodec",
    "MavMessage",
    "mavlink",
    "signing_timestamp_10us",
]
