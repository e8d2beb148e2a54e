"""Signing rules on pymavlink objects (no sockets): what is accepted, what is refused."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from mavsign import SigningSession, passphrase_to_key, timestamp_10us
from mavsign.session import read_timestamp

KEY = passphrase_to_key("test-key")
NOW = 1.75e9  # a UNIX time in 2025


def endpoint(sysid: int) -> Any:
    m = mav.MAVLink(None, sysid, 1 if sysid == 1 else 190)
    m.robust_parsing = True
    return m


def heartbeat() -> Any:
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def kinds(m: Any, data: bytes) -> list[str]:
    return [x.get_type() for x in m.parse_buffer(data) or []]


def test_signed_accepted_unsigned_refused_radio_status_let_through() -> None:
    gcs, vehicle = endpoint(255), endpoint(1)
    SigningSession(KEY, now_unix_s=NOW).attach(gcs, 0)
    session = SigningSession(KEY, now_unix_s=NOW)
    session.attach(vehicle, 0)
    signed = heartbeat().pack(gcs)
    assert signed[2] & mav.MAVLINK_IFLAG_SIGNED
    assert kinds(vehicle, signed) == ["HEARTBEAT"]
    rogue = endpoint(255)
    assert kinds(vehicle, mav.MAVLink_set_mode_message(1, 1, 15).pack(rogue)) == ["BAD_DATA"]
    radio = mav.MAVLink_radio_status_message(200, 190, 90, 40, 30, 0, 0).pack(rogue)
    assert kinds(vehicle, radio) == ["RADIO_STATUS"]
    counts = session.counts
    assert (counts.signed_ok, counts.unsigned_rejected, counts.unsigned_accepted) == (1, 1, 1)
    assert session.first_rejection is not None
    assert (session.first_rejection.kind, session.first_rejection.msg_name) == (
        "unsigned",
        "SET_MODE",
    )


def test_replay_and_wrong_key_are_refused() -> None:
    gcs, vehicle = endpoint(255), endpoint(1)
    SigningSession(KEY, now_unix_s=NOW).attach(gcs, 0)
    session = SigningSession(KEY, now_unix_s=NOW)
    session.attach(vehicle, 0)
    packet = heartbeat().pack(gcs)
    assert kinds(vehicle, packet) == ["HEARTBEAT"]
    assert kinds(vehicle, packet) == ["BAD_DATA"]
    wrong = endpoint(255)
    SigningSession(passphrase_to_key("other"), now_unix_s=NOW).attach(wrong, 0)
    assert kinds(vehicle, heartbeat().pack(wrong)) == ["BAD_DATA"]
    assert (session.counts.replayed, session.counts.bad_signature) == (1, 1)


def test_a_forged_future_timestamp_does_not_lock_out_the_real_sender() -> None:
    # pymavlink records a stream's timestamp before it checks the hash; the C library (and
    # so ArduPilot) checks the hash first. A forged packet must not poison the stream.
    gcs, vehicle, forger = endpoint(255), endpoint(1), endpoint(255)
    SigningSession(KEY, now_unix_s=NOW).attach(gcs, 0)
    SigningSession(KEY, now_unix_s=NOW).attach(vehicle, 0)
    SigningSession(bytes(32), now_unix_s=NOW + 86400).attach(forger, 0)
    assert kinds(vehicle, heartbeat().pack(forger)) == ["BAD_DATA"]
    assert kinds(vehicle, heartbeat().pack(gcs)) == ["HEARTBEAT"]
    assert vehicle.signing.stream_timestamps.keys() == {(0, 255, 190)}


def test_links_share_the_stream_table_so_a_replay_on_another_link_fails() -> None:
    gcs = endpoint(255)
    SigningSession(KEY, now_unix_s=NOW).attach(gcs, 0)
    session = SigningSession(KEY, now_unix_s=NOW)
    link_a, link_b = endpoint(1), endpoint(1)
    session.attach(link_a, 0)
    session.attach(link_b, 1)
    packet = heartbeat().pack(gcs)
    assert kinds(link_a, packet) == ["HEARTBEAT"]
    assert kinds(link_b, packet) == ["BAD_DATA"]
    assert session.counts.replayed == 1


def test_accept_all_unsigned_still_signs_what_it_sends() -> None:
    service = endpoint(255)
    session = SigningSession(KEY, now_unix_s=NOW, accept_unsigned=None)
    session.attach(service, 0)
    assert kinds(service, heartbeat().pack(endpoint(1))) == ["HEARTBEAT"]
    assert heartbeat().pack(service)[2] & mav.MAVLINK_IFLAG_SIGNED
    assert session.counts.rejected == 0


def test_timestamp_persists_and_a_restart_starts_a_minute_past_it(tmp_path: Path) -> None:
    ts_file = tmp_path / "key.vehicle-timestamp"
    first = SigningSession(KEY, now_unix_s=NOW, timestamp_file=ts_file)
    link = endpoint(1)
    first.attach(link, 0)
    for _ in range(5):
        heartbeat().pack(link)
    first.close()
    stored = read_timestamp(ts_file)
    assert stored == timestamp_10us(NOW) + 5
    # Restarted with the clock set back an hour: still past every timestamp used.
    again = SigningSession(KEY, now_unix_s=NOW - 3600, timestamp_file=ts_file)
    assert again.start_timestamp == stored + 60 * 100_000
    link2 = endpoint(1)
    again.attach(link2, 0)
    assert link2.signing.timestamp > stored
    # Ticks follow the wall clock and save when due.
    again.tick(NOW + 3600)
    assert link2.signing.timestamp >= timestamp_10us(NOW + 3600)
    assert read_timestamp(ts_file) >= timestamp_10us(NOW + 3600)


def test_a_replay_captured_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    ts_file = tmp_path / "ts"
    gcs = endpoint(255)
    SigningSession(KEY, now_unix_s=NOW).attach(gcs, 0)
    captured = heartbeat().pack(gcs)
    before = SigningSession(KEY, now_unix_s=NOW, timestamp_file=ts_file)
    vehicle = endpoint(1)
    before.attach(vehicle, 0)
    assert kinds(vehicle, captured) == ["HEARTBEAT"]
    heartbeat().pack(vehicle)  # the vehicle answers (its timestamp moves past the packet's)
    before.close()
    after = SigningSession(KEY, now_unix_s=NOW, timestamp_file=ts_file)
    rebooted = endpoint(1)
    after.attach(rebooted, 0)
    assert kinds(rebooted, captured) == ["BAD_DATA"]
    assert after.counts.replayed == 1
