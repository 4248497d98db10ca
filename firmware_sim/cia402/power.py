"""The CiA 402 power state machine of one drive: the controlword (0x6040) in, the state and
its statusword (0x6041) out. Pure: no bus, no clock.

States and transitions are CiA 402's (the numbers in the comments are its transitions):

    NOT READY TO SWITCH ON --1--> SWITCH ON DISABLED --2--> READY TO SWITCH ON --3--> SWITCHED ON
    SWITCHED ON --4--> OPERATION ENABLED --11--> QUICK STOP ACTIVE --12--> SWITCH ON DISABLED
    any --13--> FAULT REACTION ACTIVE --14--> FAULT --15 (rising bit 7)--> SWITCH ON DISABLED

The quick stop's ramp and the fault reaction's take time; the caller says when they are
over (`ramp_done`), since only it knows the wheel's speed.
"""

from __future__ import annotations

from enum import Enum


class Power(Enum):
    """A CiA 402 power state, named as python-canopen's BaseNode402 names it."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# the statusword's low bits for each state (CiA 402: bits 0-3 and 5-6)
STATE_BITS = {
    Power.NOT_READY_TO_SWITCH_ON: 0x00,
    Power.SWITCH_ON_DISABLED: 0x40,
    Power.READY_TO_SWITCH_ON: 0x21,
    Power.SWITCHED_ON: 0x23,
    Power.OPERATION_ENABLED: 0x27,
    Power.QUICK_STOP_ACTIVE: 0x07,
    Power.FAULT_REACTION_ACTIVE: 0x0F,
    Power.FAULT: 0x08,
}
VOLTAGE_ENABLED = 0x0010   # bit 4: the power stage has its supply
REMOTE = 0x0200            # bit 9: the drive takes its controlword from the bus
TARGET_REACHED = 0x0400    # bit 10
FAULT_RESET = 0x0080       # controlword bit 7: a rising edge resets a fault

# quick stop option codes (0x605A) this drive implements: 0 coasts; 1 and 2 ramp (profile,
# quick stop deceleration) then disable; 5 and 6 ramp and stay in QUICK STOP ACTIVE
QUICK_STOP_CODES = (0, 1, 2, 5, 6)
# abort connection option codes (0x6007): 0 nothing, 1 fault, 2 disable voltage, 3 quick stop
ABORT_CODES = (0, 1, 2, 3)


def command_of(controlword: int) -> str | None:
    """The device control command a controlword carries (CiA 402's table), or None for a
    bit pattern that is no command. Fault reset (bit 7) is read apart, on its edge."""
    if not controlword & 0x0002:
        return "disable voltage"           # xxxx xx0x
    if not controlword & 0x0004:
        return "quick stop"                # xxxx x01x
    if not controlword & 0x0001:
        return "shutdown"                  # xxxx x110
    return "enable operation" if controlword & 0x0008 else "switch on"  # xxxx 1111 / xxxx 0111


def next_state(state: Power, controlword: int, previous_controlword: int, quick_stop_code: int,
               ramp_done: bool, torque_off: bool = False) -> Power:
    """The state after the drive reads `controlword` in `state` (the word before it was
    `previous_controlword`, for the fault reset's edge). `ramp_done`: the quick stop's or
    the fault reaction's deceleration has brought the wheel to rest. `torque_off`: the
    drive's safe torque off input is open, so its power stage cannot be switched on and it
    does not leave SWITCH ON DISABLED (transition 2 is not taken)."""
    if state is Power.NOT_READY_TO_SWITCH_ON:
        return Power.SWITCH_ON_DISABLED                                          # 1
    if state is Power.FAULT_REACTION_ACTIVE:
        return Power.FAULT if ramp_done else state                               # 14
    if state is Power.FAULT:
        rising = controlword & FAULT_RESET and not previous_controlword & FAULT_RESET
        return Power.SWITCH_ON_DISABLED if rising else state                     # 15
    if torque_off and state is Power.SWITCH_ON_DISABLED:
        return state
    command = command_of(controlword)
    if state is Power.QUICK_STOP_ACTIVE:
        if command == "disable voltage":
            return Power.SWITCH_ON_DISABLED                                      # 12
        if quick_stop_code in (1, 2) and ramp_done:
            return Power.SWITCH_ON_DISABLED                                      # 12, by itself
        if command == "enable operation" and quick_stop_code in (5, 6) and ramp_done:
            return Power.OPERATION_ENABLED                                       # 16
        return state
    if command == "disable voltage":
        return Power.SWITCH_ON_DISABLED if state is not Power.SWITCH_ON_DISABLED else state  # 7, 9, 10
    if command == "quick stop":
        if state is Power.OPERATION_ENABLED:
            return Power.SWITCH_ON_DISABLED if quick_stop_code == 0 else Power.QUICK_STOP_ACTIVE  # 11
        return Power.SWITCH_ON_DISABLED                                          # 7, 10
    if command == "shutdown":
        return Power.READY_TO_SWITCH_ON                                          # 2, 6, 8
    if command == "switch on":
        if state in (Power.READY_TO_SWITCH_ON, Power.OPERATION_ENABLED):
            return Power.SWITCHED_ON                                             # 3, 5
        return state
    # enable operation
    if state is Power.READY_TO_SWITCH_ON:
        return Power.SWITCHED_ON                                                 # 3 (4 on the next read)
    if state is Power.SWITCHED_ON:
        return Power.OPERATION_ENABLED                                           # 4
    return state


def statusword(state: Power, target_reached: bool = False) -> int:
    """The statusword (0x6041) of `state`: its bits, voltage enabled once the drive is past
    SWITCH ON DISABLED, remote always, and target reached when asked."""
    word = STATE_BITS[state] | REMOTE
    if state not in (Power.NOT_READY_TO_SWITCH_ON, Power.SWITCH_ON_DISABLED, Power.FAULT):
        word |= VOLTAGE_ENABLED
    return word | (TARGET_REACHED if target_reached else 0)


def drives_torque(state: Power) -> bool:
    """Whether the power stage drives the motor in `state` (else the wheel coasts)."""
    return state in (Power.OPERATION_ENABLED, Power.QUICK_STOP_ACTIVE, Power.FAULT_REACTION_ACTIVE)
