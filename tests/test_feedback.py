"""The controller's reading of the firmware's heartbeats: when it forgets the moves in flight."""

from __future__ import annotations

import pytest
from rhc_hil.controller.feedback import firmware_dropped_commands


@pytest.mark.parametrize("previous,state,dropped", [
    (None, "RUNNING", False),       # the first heartbeat seen
    ("RUNNING", "RUNNING", False),  # steady, even if heartbeats were lost in between
    ("RUNNING", "READY", True),     # a restarted drive, back to READY
    ("RUNNING", "BOOT", True),
    ("RUNNING", "FAULT", True),     # the watchdog cleared the plan
    ("RUNNING", "ESTOP", True),
    ("FAULT", "FAULT", False),
    ("READY", "RUNNING", False),
])
def test_only_a_state_that_clears_the_plan_drops_the_moves_in_flight(previous, state, dropped):
    assert firmware_dropped_commands(previous, state) is dropped
