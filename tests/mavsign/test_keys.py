"""The key file: what a MAVProxy user has (the passphrase of ``signing setup``) works."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from MAVProxy.modules.mavproxy_signing import SigningModule

from mavsign import SigningKeyError, load_key_file, parse_key, passphrase_to_key


def test_passphrase_gives_mavproxys_key() -> None:
    # MAVProxy's own derivation (the method never touches its module state).
    theirs = SigningModule.passphrase_to_key(None, "my-Secret_42")
    assert passphrase_to_key("my-Secret_42") == theirs
    assert parse_key("my-Secret_42\n") == theirs


def test_comments_blank_lines_and_line_ends_are_ignored(tmp_path: Path) -> None:
    f = tmp_path / "key"
    f.write_bytes(b"# fleet key, see the runbook\n\n  my-Secret_42 \r\n")
    assert load_key_file(f) == hashlib.sha256(b"my-Secret_42").digest()


def test_hex_key_is_taken_as_the_bytes() -> None:
    raw = bytes(range(32))
    assert parse_key("hex:" + raw.hex()) == raw
    assert parse_key("HEX: " + raw.hex().upper()) == raw


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "no key"),
        ("# only a comment\n", "no key"),
        ("two words\n", "whitespace"),
        ("clé\n", "ASCII"),
        ("hex:0011\n", "64 hex digits"),
        ("hex:" + "zz" * 32 + "\n", "not hexadecimal"),
    ],
)
def test_unusable_key_text_is_refused_with_a_reason(text: str, reason: str) -> None:
    with pytest.raises(SigningKeyError, match=reason):
        parse_key(text, "k.txt")


def test_missing_or_binary_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match="nokey: cannot read"):
        load_key_file(tmp_path / "nokey")
    binary = tmp_path / "bin"
    binary.write_bytes(bytes(range(200, 232)))
    with pytest.raises(SigningKeyError, match="not a text file"):
        load_key_file(binary)


def test_a_key_file_others_may_read_is_noticed(tmp_path: Path) -> None:
    from mavsign import readable_by_others

    f = tmp_path / "key"
    f.write_text("pass\n")
    f.chmod(0o600)
    assert not readable_by_others(f)
    f.chmod(0o644)
    assert readable_by_others(f)
