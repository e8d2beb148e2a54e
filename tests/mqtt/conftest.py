"""Fixtures of the MQTT tests: a private Mosquitto per test (see ``broker.py``), never the
system broker on 1883."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.mqtt.broker import Broker, make_broker


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = make_broker(tmp_path / "broker")
    b.start()
    try:
        yield b
    finally:
        with contextlib.suppress(Exception):
            b.stop()
