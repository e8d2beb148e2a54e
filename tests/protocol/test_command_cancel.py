"""``PendingCommands.cancel``: one MAV_CMD forgotten (no more retries), the others kept."""

from __future__ import annotations

from gcs_guidance.protocol import commands as cmd
from gcs_guidance.protocol.codec import mavlink
from gcs_guidance.protocol.commands import CommandOutcome, PendingCommands
from tests.protocol.helpers import results_of


def test_cancel_stops_the_retries_of_one_command_only() -> None:
    tr = PendingCommands(timeout_s=1.0, retries=3)
    tr.submit(cmd.reposition(1, 1, 47.0, 8.0, 100.0), 0.0, tag="reposition")
    tr.submit(cmd.set_mode(1, 1, "AUTO"), 0.0, tag="mode AUTO")
    step = tr.cancel(mavlink.MAV_CMD_DO_REPOSITION, 1, 1, 0.5)
    assert [ev.outcome for ev in results_of(step)] == [CommandOutcome.CANCELLED]
    assert not tr.is_pending(mavlink.MAV_CMD_DO_REPOSITION, 1, 1)
    # Past the timeout only the mode command is sent again.
    resent = tr.poll(1.5).send
    assert [m.command for m in resent] == [mavlink.MAV_CMD_DO_SET_MODE]
    assert tr.cancel(mavlink.MAV_CMD_DO_REPOSITION, 1, 1, 2.0).events == ()
