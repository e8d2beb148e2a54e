from __future__ import annotations

import pytest

from gcs_guidance.protocol.link_health import LinkHealth, LinkState


def test_transitions() -> None:
    lh = LinkHealth(timeout_s=3.0)
    assert lh.state is LinkState.WAITING and lh.next_deadline_s is None
    assert lh.poll(100.0) == []
    (ev,) = lh.on_heartbeat(10.0)
    assert (ev.old, ev.new, ev.silent_s) == (LinkState.WAITING, LinkState.OK, None)
    assert lh.ok and lh.next_deadline_s == 13.0
    assert lh.on_heartbeat(11.0) == []
    assert lh.poll(13.9) == []
    (lost,) = lh.poll(14.0)
    assert (lost.old, lost.new) == (LinkState.OK, LinkState.LINK_LOST)
    assert lost.silent_s == pytest.approx(3.0)
    assert "no vehicle heartbeat for 3.0 s" in lost.reason
    assert lh.poll(20.0) == [] and lh.next_deadline_s is None
    (back,) = lh.on_heartbeat(21.0)
    assert (back.old, back.new, back.reason) == (
        LinkState.LINK_LOST,
        LinkState.OK,
        "heartbeat resumed",
    )
    assert back.silent_s == pytest.approx(10.0)
    assert lh.losses == 1 and lh.heartbeats == 3


def test_bad_timeout() -> None:
    with pytest.raises(ValueError, match="timeout_s"):
        LinkHealth(0.0)
