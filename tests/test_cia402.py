"""The pure CiA 402 state machine: every controlword transition from every state, and the statusword."""

from __future__ import annotations

import pytest

from lowlevel.drivers.cia402 import State402, decode_statusword, next_state, statusword

S = State402
DISABLE_VOLTAGE, QUICK_STOP, SHUTDOWN, SWITCH_ON, ENABLE, FAULT_RESET = 0x00, 0x02, 0x06, 0x07, 0x0F, 0x80

# (state, controlword, the state after it); previous controlword 0 (a fault reset is a rising edge),
# quick-stop option 2 (the default: quick stop ends in SWITCH ON DISABLED, 0x0F does not re-enable).
TRANSITIONS = [
    (S.NOT_READY_TO_SWITCH_ON, SHUTDOWN, S.NOT_READY_TO_SWITCH_ON),
    (S.NOT_READY_TO_SWITCH_ON, ENABLE, S.NOT_READY_TO_SWITCH_ON),
    (S.SWITCH_ON_DISABLED, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 2
    (S.SWITCH_ON_DISABLED, SWITCH_ON, S.SWITCH_ON_DISABLED),
    (S.SWITCH_ON_DISABLED, ENABLE, S.SWITCH_ON_DISABLED),
    (S.SWITCH_ON_DISABLED, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),
    (S.SWITCH_ON_DISABLED, FAULT_RESET, S.SWITCH_ON_DISABLED),
    (S.READY_TO_SWITCH_ON, SWITCH_ON, S.SWITCHED_ON),  # 3
    (S.READY_TO_SWITCH_ON, ENABLE, S.SWITCHED_ON),  # stepwise: 3, not 3 + 4
    (S.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 7
    (S.READY_TO_SWITCH_ON, QUICK_STOP, S.SWITCH_ON_DISABLED),  # 7
    (S.READY_TO_SWITCH_ON, SHUTDOWN, S.READY_TO_SWITCH_ON),
    (S.READY_TO_SWITCH_ON, SWITCH_ON | FAULT_RESET, S.READY_TO_SWITCH_ON),  # bit 7 masks the command
    (S.SWITCHED_ON, ENABLE, S.OPERATION_ENABLED),  # 4
    (S.SWITCHED_ON, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 6
    (S.SWITCHED_ON, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 10
    (S.SWITCHED_ON, QUICK_STOP, S.SWITCH_ON_DISABLED),  # 10
    (S.SWITCHED_ON, SWITCH_ON, S.SWITCHED_ON),
    (S.OPERATION_ENABLED, SWITCH_ON, S.SWITCHED_ON),  # 5
    (S.OPERATION_ENABLED, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 8
    (S.OPERATION_ENABLED, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 9
    (S.OPERATION_ENABLED, QUICK_STOP, S.QUICK_STOP_ACTIVE),  # 11
    (S.OPERATION_ENABLED, ENABLE, S.OPERATION_ENABLED),
    (S.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 12
    (S.QUICK_STOP_ACTIVE, ENABLE, S.QUICK_STOP_ACTIVE),  # 16 needs option 5..8
    (S.QUICK_STOP_ACTIVE, SHUTDOWN, S.QUICK_STOP_ACTIVE),
    (S.FAULT, FAULT_RESET, S.SWITCH_ON_DISABLED),  # 15
    (S.FAULT, ENABLE, S.FAULT),
    (S.FAULT, SHUTDOWN, S.FAULT),
    (S.FAULT_REACTION_ACTIVE, FAULT_RESET, S.FAULT_REACTION_ACTIVE),  # the reaction must complete first
    (S.FAULT_REACTION_ACTIVE, DISABLE_VOLTAGE, S.FAULT_REACTION_ACTIVE),
]


@pytest.mark.parametrize(("state", "controlword", "after"), TRANSITIONS)
def test_controlword_transitions(state: State402, controlword: int, after: State402) -> None:
    assert next_state(state, controlword, 0) is after


def test_fault_reset_needs_a_rising_edge_of_bit_7() -> None:
    assert next_state(S.FAULT, FAULT_RESET, FAULT_RESET) is S.FAULT
    assert next_state(S.FAULT, FAULT_RESET | ENABLE, ENABLE) is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize(
    ("option", "after"), [(2, S.QUICK_STOP_ACTIVE), (5, S.OPERATION_ENABLED), (8, S.OPERATION_ENABLED)]
)
def test_quick_stop_re_enables_only_for_options_5_to_8(option: int, after: State402) -> None:
    assert next_state(S.QUICK_STOP_ACTIVE, ENABLE, QUICK_STOP, quick_stop_option=option) is after


STATUSWORDS = [
    (S.NOT_READY_TO_SWITCH_ON, 0x0210),
    (S.SWITCH_ON_DISABLED, 0x0250),
    (S.READY_TO_SWITCH_ON, 0x0231),
    (S.SWITCHED_ON, 0x0233),
    (S.OPERATION_ENABLED, 0x0237),
    (S.QUICK_STOP_ACTIVE, 0x0217),
    (S.FAULT_REACTION_ACTIVE, 0x021F),
    (S.FAULT, 0x0218),
]


@pytest.mark.parametrize(("state", "word"), STATUSWORDS)
def test_statusword_encodes_and_decodes_each_state(state: State402, word: int) -> None:
    assert statusword(state) == word  # remote (bit 9) and voltage enabled (bit 4) set
    assert decode_statusword(word) is state
    assert decode_statusword(word | 0x0800 | 0x0080 | 0x0400) is state  # limit / warning / target bits ignored


def test_statusword_voltage_and_internal_limit_bits() -> None:
    assert statusword(S.OPERATION_ENABLED, voltage_enabled=False) == 0x0227
    assert statusword(S.OPERATION_ENABLED, internal_limit=True) == 0x0A37
