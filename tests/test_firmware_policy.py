"""The controller's safety policy about the firmware's state, with time passed in."""

from __future__ import annotations

from rhc_hil.controller.firmware_policy import CLEAR_AGAIN_S, FirmwarePolicy


def test_an_estop_is_held_and_explained_once_and_never_cleared():
    policy = FirmwarePolicy(node=3, fault_recovery="clear")
    first = policy.decide("ESTOP", 0.0)
    assert first.hold and not first.clear_errors and "rhc-hil estop --clear --node 3" in first.say
    for t in (0.1, 5.0, 60.0):  # however long it lasts
        later = policy.decide("ESTOP", t)
        assert later.hold and not later.clear_errors and later.say is None
        assert policy.waiting_for_operator
    back = policy.decide("READY", 61.0)
    assert not back.hold and "again" in back.say and not policy.holding


def test_a_fault_is_cleared_once_per_episode_and_counted():
    policy = FirmwarePolicy(node=1, fault_recovery="clear")
    actions = [policy.decide("FAULT", t) for t in (0.0, 0.1, 0.5, CLEAR_AGAIN_S + 0.01)]
    assert all(a.hold for a in actions)
    assert [a.clear_errors for a in actions] == [True, False, False, True]  # again only if it was lost
    assert policy.fault_clears == 1
    assert policy.holding and not policy.waiting_for_operator  # it clears it: no reason to wait on
    assert not policy.decide("READY", 2.0).hold
    policy.decide("FAULT", 3.0)
    assert policy.fault_clears == 2


def test_with_recovery_on_hold_a_fault_waits_like_an_estop():
    policy = FirmwarePolicy(node=1, fault_recovery="hold")
    action = policy.decide("FAULT", 0.0)
    assert action.hold and not action.clear_errors and "--fault-recovery is hold" in action.say
    assert policy.fault_clears == 0 and policy.waiting_for_operator
