"""Mission download (vehicle -> GCS) state machine, sans-I/O.

The MAVLink mission protocol (https://mavlink.io/en/services/mission.html), as ArduPilot
speaks it::

    GCS  MISSION_REQUEST_LIST  ->
         <-  MISSION_COUNT(count)                    (count includes item 0 = home)
    GCS  MISSION_REQUEST_INT(seq=0)  ->
         <-  MISSION_ITEM_INT(seq=0)
         ... one request per item, in order ...
    GCS  MISSION_ACK(MAV_MISSION_ACCEPTED)  ->

Each request is retried on timeout (the protocol's default is 1.5 s, a few retries). If the
vehicle answers with the float MISSION_ITEM instead, the item is taken as is; if it never
answers MISSION_REQUEST_INT at all, the downloader falls back to MISSION_REQUEST (old
firmware). A MISSION_ACK from the vehicle mid-download is an abort (e.g. MAV_MISSION_DENIED).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from gcs_guidance.protocol.codec import MavMessage, mavlink

#: Frames whose x/y are latitude/longitude (MISSION_ITEM_INT: degrees * 1e7).
GLOBAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink.MAV_FRAME_GLOBAL_INT,
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)


@dataclass(frozen=True)
class MissionItem:
    """One mission item as downloaded.

    For global frames ``lat_deg``/``lon_deg`` are degrees and ``alt_m`` metres (above MSL,
    home or terrain depending on ``frame``); for other frames they are ``None`` and the raw
    ``x``/``y`` hold what the vehicle sent. ArduPilot sends item 0 (home) in
    MAV_FRAME_GLOBAL (altitude AMSL) and other items mostly in GLOBAL_RELATIVE_ALT.
    """

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: float
    y: float
    alt_m: float
    mission_type: int
    lat_deg: float | None
    lon_deg: float | None

    @property
    def is_nav_waypoint(self) -> bool:
        return bool(self.command == mavlink.MAV_CMD_NAV_WAYPOINT)

    @property
    def command_name(self) -> str:
        entry = mavlink.enums["MAV_CMD"].get(self.command)
        return entry.name if entry is not None else f"MAV_CMD({self.command})"

    @classmethod
    def from_message(cls, msg: MavMessage) -> MissionItem:
        """From a MISSION_ITEM_INT (x, y = deg * 1e7) or a float MISSION_ITEM (x, y = deg)."""
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        frame = int(msg.frame)
        global_frame = frame in GLOBAL_FRAMES
        scale = 1e-7 if is_int else 1.0
        return cls(
            seq=int(msg.seq),
            frame=frame,
            command=int(msg.command),
            current=int(msg.current),
            autocontinue=int(msg.autocontinue),
            param1=float(msg.param1),
            param2=float(msg.param2),
            param3=float(msg.param3),
            param4=float(msg.param4),
            x=float(msg.x),
            y=float(msg.y),
            alt_m=float(msg.z),
            mission_type=int(getattr(msg, "mission_type", 0) or 0),
            lat_deg=msg.x * scale if global_frame else None,
            lon_deg=msg.y * scale if global_frame else None,
        )


class DownloadState(enum.Enum):
    IDLE = "idle"
    AWAIT_COUNT = "await_count"
    AWAIT_ITEM = "await_item"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class MissionDownloadStats:
    requests_sent: int = 0
    retries: int = 0
    duplicate_items: int = 0
    out_of_order_items: int = 0
    ignored_messages: int = 0
    fell_back_to_float: bool = False


class MissionDownloader:
    """Download the mission of one vehicle.

    ``start(now_s)`` returns the first message to send; feed every received message to
    ``on_message(msg, now_s)`` and call ``poll(now_s)`` at or after :attr:`next_deadline_s`;
    both return the messages to send. When :attr:`done` is true, :attr:`items` holds the
    mission (item 0 is home) or :attr:`error` says why it failed.

    ``now_s`` is any monotonic clock in seconds (wall clock in the service; the protocol's
    timeouts are about the radio link, not the vehicle's simulated time).
    """

    def __init__(
        self,
        target_system: int,
        target_component: int,
        *,
        mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
        timeout_s: float = 1.5,
        retries: int = 5,
        use_int: bool = True,
        float_fallback_after: int = 3,
    ) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"mission timeout_s must be > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"mission retries must be >= 0, got {retries}")
        self.target_system = target_system
        self.target_component = target_component
        self.mission_type = mission_type
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self._use_int = use_int
        self._prefer_int = use_int
        self._float_fallback_after = float_fallback_after
        self._state = DownloadState.IDLE
        self._count: int | None = None
        self._items: list[MissionItem] = []
        self._deadline_s: float | None = None
        self._attempts = 0  # transmissions of the current request
        self._last_request: MavMessage | None = None
        self._error: str | None = None
        self._got_any_item = False
        self._stats: dict[str, int | bool] = {
            k: (False if k == "fell_back_to_float" else 0)
            for k in MissionDownloadStats.__dataclass_fields__
        }

    # -- accessors ---------------------------------------------------------------------------

    @property
    def state(self) -> DownloadState:
        return self._state

    @property
    def done(self) -> bool:
        """True once finished, successfully or not (check :attr:`error`)."""
        return self._state in (DownloadState.DONE, DownloadState.FAILED)

    @property
    def succeeded(self) -> bool:
        return self._state is DownloadState.DONE

    @property
    def error(self) -> str | None:
        return self._error

    @property
    def items(self) -> tuple[MissionItem, ...]:
        """Items received so far, in seq order (all of them once :attr:`succeeded`)."""
        return tuple(self._items)

    @property
    def count(self) -> int | None:
        return self._count

    @property
    def home(self) -> MissionItem | None:
        """Item 0, which ArduPilot fills with the home position."""
        return self._items[0] if self._items else None

    @property
    def next_deadline_s(self) -> float | None:
        return None if self.done else self._deadline_s

    @property
    def stats(self) -> MissionDownloadStats:
        return MissionDownloadStats(**self._stats)  # type: ignore[arg-type]

    # -- protocol ----------------------------------------------------------------------------

    def start(self, now_s: float) -> list[MavMessage]:
        """Begin (or restart) the download; returns [MISSION_REQUEST_LIST]."""
        self._state = DownloadState.AWAIT_COUNT
        self._count = None
        self._items = []
        self._error = None
        req = mavlink.MAVLink_mission_request_list_message(
            self.target_system, self.target_component, self.mission_type
        )
        return self._send_new(req, now_s)

    def on_message(self, msg: MavMessage, now_s: float) -> list[MavMessage]:
        kind = msg.get_type()
        if kind not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"):
            return []
        if self.done or self._state is DownloadState.IDLE or not self._from_target(msg):
            self._stats["ignored_messages"] += 1
            return []
        if int(getattr(msg, "mission_type", 0) or 0) != self.mission_type:
            self._stats["ignored_messages"] += 1
            return []
        if kind == "MISSION_ACK":
            # The vehicle only ACKs during a download to abort it.
            result = int(msg.type)
            entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
            name = entry.name if entry is not None else str(result)
            return self._fail(f"vehicle aborted the mission download: {name}", now_s, ack=False)
        if kind == "MISSION_COUNT":
            return self._on_count(msg, now_s)
        return self._on_item(msg, now_s)

    def poll(self, now_s: float) -> list[MavMessage]:
        if self.done or self._deadline_s is None or now_s < self._deadline_s:
            return []
        assert self._last_request is not None
        if self._attempts > self.retries:
            what = (
                "MISSION_COUNT"
                if self._state is DownloadState.AWAIT_COUNT
                else f"mission item {len(self._items)}"
            )
            return self._fail(
                f"timed out waiting for {what} after {self._attempts} requests", now_s, ack=True
            )
        req = self._last_request
        if (
            self._state is DownloadState.AWAIT_ITEM
            and self._prefer_int
            and not self._got_any_item
            and self._attempts >= self._float_fallback_after
        ):
            # MISSION_REQUEST_INT unanswered so far: old firmware, or just a lossy link.
            # Alternate the two request forms; the first item that comes back decides.
            self._use_int = not self._use_int
            req = self._item_request(len(self._items))
        self._stats["retries"] += 1
        self._attempts += 1
        self._deadline_s = now_s + self.timeout_s
        self._last_request = req
        self._stats["requests_sent"] += 1
        return [req]

    # -- internals ---------------------------------------------------------------------------

    def _from_target(self, msg: MavMessage) -> bool:
        if msg.get_srcSystem() != self.target_system:
            return False
        return self.target_component == 0 or msg.get_srcComponent() == self.target_component

    def _send_new(self, req: MavMessage, now_s: float) -> list[MavMessage]:
        self._last_request = req
        self._attempts = 1
        self._deadline_s = now_s + self.timeout_s
        self._stats["requests_sent"] += 1
        return [req]

    def _item_request(self, seq: int) -> MavMessage:
        cls = (
            mavlink.MAVLink_mission_request_int_message
            if self._use_int
            else mavlink.MAVLink_mission_request_message
        )
        return cls(self.target_system, self.target_component, seq, self.mission_type)

    def _ack(self, result: int) -> MavMessage:
        return mavlink.MAVLink_mission_ack_message(
            self.target_system, self.target_component, result, self.mission_type
        )

    def _on_count(self, msg: MavMessage, now_s: float) -> list[MavMessage]:
        count = int(msg.count)
        if self._state is DownloadState.AWAIT_ITEM:
            # Our REQUEST_LIST was resent and answered twice; keep going if consistent.
            if count == self._count:
                self._stats["duplicate_items"] += 1
                return []
            return self.start(now_s)  # the mission changed under us: start over
        self._count = count
        if count == 0:
            return self._finish(now_s)
        self._state = DownloadState.AWAIT_ITEM
        return self._send_new(self._item_request(0), now_s)

    def _on_item(self, msg: MavMessage, now_s: float) -> list[MavMessage]:
        if self._state is not DownloadState.AWAIT_ITEM:
            self._stats["ignored_messages"] += 1
            return []
        seq = int(msg.seq)
        expected = len(self._items)
        if seq < expected:
            self._stats["duplicate_items"] += 1  # answer to a retried request
            return []
        if seq > expected:
            self._stats["out_of_order_items"] += 1
            return []
        if not self._got_any_item:
            # The vehicle's answer fixes the form for the rest of the download.
            self._use_int = msg.get_type() == "MISSION_ITEM_INT"
            self._stats["fell_back_to_float"] = not self._use_int
        self._got_any_item = True
        self._items.append(MissionItem.from_message(msg))
        assert self._count is not None
        if len(self._items) >= self._count:
            return self._finish(now_s)
        return self._send_new(self._item_request(len(self._items)), now_s)

    def _finish(self, now_s: float) -> list[MavMessage]:
        self._state = DownloadState.DONE
        self._deadline_s = None
        return [self._ack(mavlink.MAV_MISSION_ACCEPTED)]

    def _fail(self, reason: str, now_s: float, *, ack: bool) -> list[MavMessage]:
        self._state = DownloadState.FAILED
        self._error = reason
        self._deadline_s = None
        # Tell the vehicle we gave up so it closes its side of the transaction now.
        return [self._ack(mavlink.MAV_MISSION_OPERATION_CANCELLED)] if ack else []
