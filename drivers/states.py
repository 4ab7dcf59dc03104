"""The CiA 402 power drive system: controlword commands, statusword bits and states.

This module owns the words and the state machine's expectations, not any
drive: the statusword decoding (:func:`power_state`), the statusword a drive
reports in each state (:data:`REPORTED_STATUSWORD`, used by the simulated and
the ideal drives), and the controlword that takes a drive one step towards
OPERATION ENABLED (:func:`enable_step`) with the state expected after it
(:data:`EXPECTED_AFTER`).  Pure; it imports nothing from this package.
"""

from __future__ import annotations

import enum


class PowerState(enum.Enum):
    """CiA 402 power drive system states, as decoded from the statusword."""
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# --------------------------------------------------------------------------- controlword 0x6040
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80            # acts on the rising edge of bit 7

CW_BIT_SWITCH_ON = 1 << 0
CW_BIT_ENABLE_VOLTAGE = 1 << 1
CW_BIT_QUICK_STOP = 1 << 2       # 0 = quick stop
CW_BIT_ENABLE_OPERATION = 1 << 3
CW_BIT_FAULT_RESET = 1 << 7

# --------------------------------------------------------------------------- statusword 0x6041
SW_FAULT = 1 << 3
SW_QUICK_STOP = 1 << 5           # 1 = quick stop NOT active
SW_REMOTE = 1 << 9
SW_INTERNAL_LIMIT = 1 << 11      # e.g. a target limited to 0x607D
SW_FOLLOWS_COMMAND = 1 << 12     # CSP: drive follows the command value
SW_FOLLOWING_ERROR = 1 << 13     # CSP: following error

# --------------------------------------------------------------------------- homing mode (0x6060 = 6)
MODE_HOMING = 6                  # 0x6060 / 0x6061: homing mode
OD_HOME_OFFSET = 0x607C          # position units: the position actual at the home position
OD_HOMING_METHOD = 0x6098        # int8: the CiA 402 homing method
OD_HOMING_SPEEDS = 0x6099        # :01 search for the switch, :02 search for zero (velocity units)
OD_HOMING_ACCELERATION = 0x609A  # acceleration units
OD_SUPPORTED_DRIVE_MODES = 0x6502
SUPPORTED_MODE_HOMING = 1 << 5   # 0x6502 bit 5: homing mode
SUPPORTED_MODE_CSP = 1 << 7      # 0x6502 bit 7: cyclic synchronous position
CW_BIT_HOMING_START = 1 << 4     # homing mode: the rising edge starts a homing
CW_BIT_HALT = 1 << 8
SW_TARGET_REACHED = 1 << 10      # homing mode: the homing ended (attained, interrupted, error)
SW_HOMING_ATTAINED = 1 << 12     # homing mode: homing attained (homed since power-on)
SW_HOMING_ERROR = 1 << 13        # homing mode: homing error

# (mask, value) per state, CiA 402 statusword table.
_STATE_PATTERNS = (
    (0x4F, 0x00, PowerState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, PowerState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, PowerState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, PowerState.SWITCHED_ON),
    (0x6F, 0x27, PowerState.OPERATION_ENABLED),
    (0x6F, 0x07, PowerState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, PowerState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, PowerState.FAULT),
)

#: The statusword a drive here reports in each state (remote, voltage enabled where it is,
#: and "follows the command value" when enabled), before the following/limit bits.
REPORTED_STATUSWORD = {
    PowerState.SWITCH_ON_DISABLED: 0x0250,
    PowerState.READY_TO_SWITCH_ON: 0x0231,
    PowerState.SWITCHED_ON: 0x0233,
    PowerState.OPERATION_ENABLED: 0x0237 | SW_FOLLOWS_COMMAND,
    PowerState.QUICK_STOP_ACTIVE: 0x0217,
    PowerState.FAULT: 0x0218,
}


def power_state(statusword: int) -> PowerState | None:
    """The CiA 402 state a statusword reports, or None for a pattern the standard does not define."""
    for mask, value, state in _STATE_PATTERNS:
        if statusword & mask == value:
            return state
    return None


def describe_statusword(statusword: int) -> str:
    """E.g. ``OPERATION ENABLED (statusword 0x1237)``."""
    state = power_state(statusword)
    return f"{state.value if state else 'UNDEFINED STATE'} (statusword 0x{statusword:04X})"


# --------------------------------------------------------------------------- enable sequence
_ENABLE_STEP = {
    PowerState.SWITCH_ON_DISABLED: CW_SHUTDOWN,          # transition 2
    PowerState.READY_TO_SWITCH_ON: CW_SWITCH_ON,         # transition 3
    PowerState.SWITCHED_ON: CW_ENABLE_OPERATION,         # transition 4
    PowerState.OPERATION_ENABLED: CW_ENABLE_OPERATION,   # stay
    PowerState.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,    # transition 12, then start over
}

#: The state a drive should reach after each controlword of the enable sequence.
EXPECTED_AFTER = {
    CW_SHUTDOWN: "READY TO SWITCH ON",
    CW_SWITCH_ON: "SWITCHED ON",
    CW_ENABLE_OPERATION: "OPERATION ENABLED",
    CW_FAULT_RESET: "SWITCH ON DISABLED",
    CW_DISABLE_VOLTAGE: "SWITCH ON DISABLED",
}


def enable_step(state: PowerState | None, previous_controlword: int) -> int:
    """The controlword that takes a drive in ``state`` one step towards OPERATION ENABLED.

    From FAULT it is the fault reset, which acts on the rising edge of bit 7: 0x00 first,
    then 0x80 (whether a fault may be reset is the caller's decision).  An undefined or
    unknown state gets disable voltage.
    """
    if state is PowerState.FAULT:
        return CW_FAULT_RESET if previous_controlword == CW_DISABLE_VOLTAGE else CW_DISABLE_VOLTAGE
    return _ENABLE_STEP.get(state, CW_DISABLE_VOLTAGE)
