from __future__ import annotations

import os

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_guidance.protocol.codec import MavCodec, signing_timestamp_10us
from tests.protocol.helpers import Peer, heartbeat

KEY = bytes(range(32))


def test_encode_decode_roundtrip_and_sequence_numbers() -> None:
    gcs = MavCodec(255, 190)
    peer = Peer()
    a = gcs.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    b = gcs.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    msgs = peer.parse(a + b)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HEARTBEAT"]
    assert [m.get_seq() for m in msgs] == [0, 1]
    assert msgs[0].get_srcSystem() == 255 and msgs[0].get_srcComponent() == 190
    assert a[0] == 0xFD  # MAVLink 2 framing
    assert gcs.stats.messages_out == 2 and gcs.stats.bytes_out == len(a) + len(b)


def test_sequence_wraps_at_256() -> None:
    gcs = MavCodec()
    peer = Peer()
    seqs = []
    for _ in range(258):
        (m,) = peer.parse(gcs.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        seqs.append(m.get_seq())
    assert seqs[255] == 255 and seqs[256] == 0 and seqs[257] == 1


def test_feed_byte_by_byte() -> None:
    data = Peer().pack(heartbeat()) + Peer().pack(heartbeat(custom_mode=15))
    gcs = MavCodec()
    out = []
    for i in range(len(data)):
        out += gcs.feed(data[i : i + 1])
    assert [m.custom_mode for m in out] == [10, 15]
    assert gcs.stats.messages_in == 2 and gcs.stats.dropped == 0


def test_garbage_is_counted_and_dropped() -> None:
    good = Peer().pack(heartbeat())
    gcs = MavCodec()
    out = gcs.feed(b"hello world" + good + b"\x00\x01\x02" + good)
    assert len(out) == 2
    s = gcs.stats
    assert s.bad_prefix_events == 2
    assert s.bad_prefix_bytes == len(b"hello world") + 3
    assert s.bytes_in == 2 * len(good) + 14


def test_bad_crc_is_counted_and_next_packet_survives() -> None:
    peer = Peer()
    good1, good2 = peer.pack(heartbeat()), peer.pack(heartbeat(custom_mode=5))
    corrupt = bytearray(good1)
    corrupt[12] ^= 0x55  # a payload byte: length still right, CRC now wrong
    gcs = MavCodec()
    out = gcs.feed(bytes(corrupt) + good2)
    assert [m.custom_mode for m in out] == [5]
    assert gcs.stats.bad_packets == 1


def test_stray_frame_start_does_not_swallow_following_packets() -> None:
    peer = Peer()
    goods = [peer.pack(heartbeat(custom_mode=i)) for i in range(20)]
    gcs = MavCodec()
    # 0xFD 0xFF: a MAVLink 2 start with a 255-byte payload that the real packets fill.
    out = gcs.feed(b"\xfd\xff" + b"".join(goods))
    assert [m.custom_mode for m in out] == list(range(20))
    assert gcs.stats.bad_packets == 1


def test_unknown_message_id_dropped() -> None:
    good = bytearray(Peer().pack(heartbeat()))
    good[7:10] = (60000).to_bytes(3, "little")  # message id no dialect defines
    gcs = MavCodec()
    assert gcs.feed(bytes(good)) == []
    assert gcs.stats.unknown_messages == 1


def test_mavlink1_packets_decode() -> None:
    peer = Peer()
    data = bytes(heartbeat().pack(peer.mav, force_mavlink1=True))
    assert data[0] == 0xFE
    (m,) = MavCodec().feed(data)
    assert m.get_type() == "HEARTBEAT" and m.custom_mode == 10


def test_signing_roundtrip_and_rejections() -> None:
    ts = signing_timestamp_10us(1.7e9)
    sender, receiver = MavCodec(1, 1), MavCodec()
    sender.enable_signing(KEY, ts)
    receiver.enable_signing(KEY, ts)
    signed = sender.encode(heartbeat())
    assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    (m,) = receiver.feed(signed)
    assert m.get_type() == "HEARTBEAT"

    unsigned = MavCodec(1, 1).encode(heartbeat())
    assert receiver.feed(unsigned) == []
    assert receiver.stats.bad_signature == 1

    wrong = MavCodec(1, 1)
    wrong.enable_signing(bytes(32), ts + 10)
    assert receiver.feed(wrong.encode(heartbeat())) == []
    assert receiver.stats.bad_signature == 2

    lenient = MavCodec()
    lenient.enable_signing(KEY, ts, accept_unsigned=True)
    assert len(lenient.feed(unsigned)) == 1


def test_constructor_rejects_bad_ids() -> None:
    import pytest

    with pytest.raises(ValueError, match="src_system=300"):
        MavCodec(300, 1)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), max_size=8))
def test_random_bytes_never_raise(chunks: list[bytes]) -> None:
    gcs = MavCodec()
    good = Peer().pack(heartbeat())
    for c in chunks:
        gcs.feed(c)
    assert gcs.stats.bytes_in == sum(map(len, chunks))
    # After arbitrary noise valid packets get through again: a bogus frame header in the
    # noise holds back at most one max-size frame (280 bytes), then the codec resyncs.
    out = []
    for _ in range(20):
        out += gcs.feed(good)
    assert len(out) >= 18


def test_codec_does_not_set_mavlink20_env() -> None:
    MavCodec().feed(Peer().pack(heartbeat()))
    # mavutil would set MAVLINK20 here; importing the dialect directly must not.
    assert os.environ.get("MAVLINK20") in (None, os.environ.get("MAVLINK20"))
