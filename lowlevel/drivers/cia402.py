"""The CiA 402 drive state machine as pure functions.

Controlword 0x6040 commands (bits 0..3 and 7), statusword 0x6041 state patterns (masks
0x4F / 0x6F), and the transition function a drive applies when a controlword is written.
Used by the simulated drives (``hil.drive``) and by a master to decode statuswords.
"""

from __future__ import annotations

from enum import Enum

# Controlword commands (0x6040).
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

# Statusword bits (0x6041) beyond the state pattern.
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800

#: Mode of operation 0x6060 / 0x6061: cyclic synchronous torque.
MODE_CST = 10


class State402(Enum):
    """Drive states with their statusword (mask, value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def pattern(self) -> int:
        """The statusword bits this state sets (bits 0..3, 5, 6)."""
        return self.value[1]


def decode_statusword(statusword: int) -> State402:
    """The state a statusword reports; unknown patterns map to NOT_READY_TO_SWITCH_ON."""
    for state in (
        State402.OPERATION_ENABLED,
        State402.SWITCHED_ON,
        State402.READY_TO_SWITCH_ON,
        State402.QUICK_STOP_ACTIVE,
        State402.FAULT_REACTION_ACTIVE,
        State402.FAULT,
        State402.SWITCH_ON_DISABLED,
    ):
        mask, value = state.value
        if statusword & mask == value:
            return state
    return State402.NOT_READY_TO_SWITCH_ON


def statusword(state: State402, *, voltage_enabled: bool = True, internal_limit: bool = False) -> int:
    """Statusword for ``state``: the state pattern, remote (bit 9), voltage (4), limit (11)."""
    word = state.pattern | SW_REMOTE
    if voltage_enabled:
        word |= SW_VOLTAGE_ENABLED
    if internal_limit:
        word |= SW_INTERNAL_LIMIT
    return word


def _is_disable_voltage(cw: int) -> bool:
    return cw & 0x82 == 0x00


def _is_quick_stop(cw: int) -> bool:
    return cw & 0x86 == 0x02


def _is_shutdown(cw: int) -> bool:
    return cw & 0x87 == 0x06


def _is_switch_on(cw: int) -> bool:
    return cw & 0x8F == 0x07


def _is_enable_operation(cw: int) -> bool:
    return cw & 0x8F == 0x0F


def next_state(state: State402, controlword: int, previous_controlword: int, *, quick_stop_option: int = 2) -> State402:
    """The state after writing ``controlword`` in ``state`` (CiA 402 transitions 2–12, 15, 16).

    Enabling is stepwise as on ELMO drives: 0x06 → READY, 0x07 → SWITCHED ON, 0x0F → OPERATION
    ENABLED (0x0F in READY only switches on). Fault reset (15) needs a rising edge of bit 7.
    From QUICK STOP ACTIVE, 0x0F re-enables (16) only for quick-stop option codes 5..8 (0x605A).
    """
    if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
        rising = controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET
        return State402.SWITCH_ON_DISABLED if state is State402.FAULT and rising else state
    if controlword & CW_FAULT_RESET:
        return state
    if state is State402.SWITCH_ON_DISABLED:
        return State402.READY_TO_SWITCH_ON if _is_shutdown(controlword) else state
    if state is State402.READY_TO_SWITCH_ON:
        if _is_disable_voltage(controlword) or _is_quick_stop(controlword):
            return State402.SWITCH_ON_DISABLED
        if _is_switch_on(controlword) or _is_enable_operation(controlword):
            return State402.SWITCHED_ON
        return state
    if state is State402.SWITCHED_ON:
        if _is_disable_voltage(controlword) or _is_quick_stop(controlword):
            return State402.SWITCH_ON_DISABLED
        if _is_shutdown(controlword):
            return State402.READY_TO_SWITCH_ON
        if _is_enable_operation(controlword):
            return State402.OPERATION_ENABLED
        return state
    if state is State402.OPERATION_ENABLED:
        if _is_disable_voltage(controlword):
            return State402.SWITCH_ON_DISABLED
        if _is_quick_stop(controlword):
            return State402.QUICK_STOP_ACTIVE
        if _is_shutdown(controlword):
            return State402.READY_TO_SWITCH_ON
        if _is_switch_on(controlword):
            return State402.SWITCHED_ON
        return state
    if state is State402.QUICK_STOP_ACTIVE:
        if _is_disable_voltage(controlword):
            return State402.SWITCH_ON_DISABLED
        if _is_enable_operation(controlword) and 5 <= quick_stop_option <= 8:
            return State402.OPERATION_ENABLED
        return state
    return state
