"""The CiA 402 power-drive-system state machine (CiA 402-2 §8.1 / IEC 61800-7-201 §6.3.2).

Both sides use it: the drive emulator steps ``next_state`` on each received controlword and
publishes ``statusword_for``; the controller reads ``state_from_statusword`` and picks the next
controlword from ``ENABLE_SEQUENCE`` until the drive is OPERATION_ENABLED.

The transitions are data (``TRANSITIONS``, numbered as in the standard's figure), keyed in
``TABLE`` by (state, trigger); a trigger is either a controlword ``Command`` or an internal
``Event`` of the drive (power-on self-test done, a fault, the fault reaction finished, the
quick-stop ramp finished). Anything not in the table leaves the state unchanged, as the
standard requires for commands that are not allowed in a state.
"""

from __future__ import annotations

from enum import Enum, IntEnum
from typing import NamedTuple

from rtcore.drivers.can.protocol import Command, command_from_controlword


class DriveState(IntEnum):
    """PDS states (CiA 402-2 Figure 6); values are arbitrary, compare by name."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


class Event(Enum):
    """Drive-internal triggers: transitions that no controlword causes."""

    POWER_ON = "power on"  # 0: start -> NOT_READY_TO_SWITCH_ON
    INITIALISED = "initialised"  # 1: self-test and initialisation done
    FAULT = "fault"  # 13: a fault is detected, in any state
    FAULT_REACTION_DONE = "fault reaction done"  # 14
    QUICK_STOP_DONE = "quick stop done"  # 12: quick-stop ramp finished (option codes 1-3)


class Transition(NamedTuple):
    number: int  # as numbered in CiA 402-2 Figure 6
    source: DriveState | None  # None: "start" (power on)
    trigger: Command | Event
    target: DriveState


_S = DriveState
_POWER_DISABLED_OR_ENABLED = (
    _S.NOT_READY_TO_SWITCH_ON,
    _S.SWITCH_ON_DISABLED,
    _S.READY_TO_SWITCH_ON,
    _S.SWITCHED_ON,
    _S.OPERATION_ENABLED,
    _S.QUICK_STOP_ACTIVE,
)

TRANSITIONS: tuple[Transition, ...] = (
    Transition(0, None, Event.POWER_ON, _S.NOT_READY_TO_SWITCH_ON),
    Transition(1, _S.NOT_READY_TO_SWITCH_ON, Event.INITIALISED, _S.SWITCH_ON_DISABLED),
    Transition(2, _S.SWITCH_ON_DISABLED, Command.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition(3, _S.READY_TO_SWITCH_ON, Command.SWITCH_ON, _S.SWITCHED_ON),
    # "switch on + enable operation" (0x0F) from READY: transition 3 then, automatically, 4.
    Transition(3, _S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION, _S.OPERATION_ENABLED),
    Transition(4, _S.SWITCHED_ON, Command.ENABLE_OPERATION, _S.OPERATION_ENABLED),
    Transition(5, _S.OPERATION_ENABLED, Command.DISABLE_OPERATION, _S.SWITCHED_ON),
    Transition(6, _S.SWITCHED_ON, Command.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition(7, _S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition(7, _S.READY_TO_SWITCH_ON, Command.QUICK_STOP, _S.SWITCH_ON_DISABLED),
    Transition(8, _S.OPERATION_ENABLED, Command.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition(9, _S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition(10, _S.SWITCHED_ON, Command.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition(10, _S.SWITCHED_ON, Command.QUICK_STOP, _S.SWITCH_ON_DISABLED),
    Transition(11, _S.OPERATION_ENABLED, Command.QUICK_STOP, _S.QUICK_STOP_ACTIVE),
    Transition(12, _S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition(12, _S.QUICK_STOP_ACTIVE, Event.QUICK_STOP_DONE, _S.SWITCH_ON_DISABLED),
    *(Transition(13, s, Event.FAULT, _S.FAULT_REACTION_ACTIVE) for s in _POWER_DISABLED_OR_ENABLED),
    Transition(14, _S.FAULT_REACTION_ACTIVE, Event.FAULT_REACTION_DONE, _S.FAULT),
    # 15 needs "no fault present": a drive that still has one re-enters 13 right after.
    Transition(15, _S.FAULT, Command.FAULT_RESET, _S.SWITCH_ON_DISABLED),
    # 16 exists only for quick-stop option codes 5-8 (stay in QUICK_STOP_ACTIVE after the ramp).
    Transition(16, _S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION, _S.OPERATION_ENABLED),
)

TABLE: dict[tuple[DriveState, Command | Event], tuple[DriveState, int]] = {
    (t.source, t.trigger): (t.target, t.number) for t in TRANSITIONS if t.source is not None
}

INITIAL_STATE = _S.NOT_READY_TO_SWITCH_ON  # transition 0


def apply(state: DriveState, trigger: Command | Event | None) -> DriveState:
    """The state after ``trigger``; unchanged if the standard has no such transition."""
    entry = TABLE.get((state, trigger))
    return state if entry is None else entry[0]


def next_state(state: DriveState, controlword: int, previous_controlword: int = 0) -> DriveState:
    """The drive's state after receiving ``controlword`` (CiA 402 Table 40 command coding).

    ``previous_controlword`` is the last word received: fault reset acts on the 0 -> 1 edge of
    bit 7 only. The default 0 counts a first word with bit 7 set as an edge.
    """
    return apply(state, command_from_controlword(controlword, previous_controlword))


# Statusword patterns (CiA 402-2 Table 30): (mask, value) per state, over bits 0-3, 5 and 6.
_MASK_6 = 0x4F  # states whose quick-stop bit 5 is "x"
_MASK_7 = 0x6F
STATUSWORD_PATTERNS: dict[DriveState, tuple[int, int]] = {
    _S.NOT_READY_TO_SWITCH_ON: (_MASK_6, 0x00),
    _S.SWITCH_ON_DISABLED: (_MASK_6, 0x40),
    _S.READY_TO_SWITCH_ON: (_MASK_7, 0x21),
    _S.SWITCHED_ON: (_MASK_7, 0x23),
    _S.OPERATION_ENABLED: (_MASK_7, 0x27),
    _S.QUICK_STOP_ACTIVE: (_MASK_7, 0x07),
    _S.FAULT_REACTION_ACTIVE: (_MASK_6, 0x0F),
    _S.FAULT: (_MASK_6, 0x08),
}
STATE_BITS = _MASK_7  # the statusword bits that encode the state


def statusword_for(state: DriveState, other_bits: int = 0) -> int:
    """The statusword a drive in ``state`` reports; ``other_bits`` adds the non-state bits
    (voltage enabled, warning, remote, target reached, internal limit, bit 12, ...).

    Bit 5 (quick stop, active low) is left 0 where the standard has it as "x".
    """
    return STATUSWORD_PATTERNS[state][1] | (other_bits & 0xFFFF & ~STATE_BITS)


def state_from_statusword(statusword: int) -> DriveState | None:
    """Decode the state bits of a statusword; None if they match no CiA 402 state
    (a malformed statusword: treat as a fault, never as a state)."""
    for state, (mask, value) in STATUSWORD_PATTERNS.items():
        if statusword & mask == value:
            return state
    return None


# Controller side: which controlword to send, given the state observed, to reach
# OPERATION_ENABLED. None: the drive moves on by itself (transitions 1 and 14); keep sending
# DISABLE_VOLTAGE meanwhile, which is harmless there and prepares the 0 -> 1 edge of fault reset.
ENABLE_SEQUENCE: dict[DriveState, Command] = {
    _S.NOT_READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,  # wait for 1
    _S.SWITCH_ON_DISABLED: Command.SHUTDOWN,  # 2
    _S.READY_TO_SWITCH_ON: Command.SWITCH_ON,  # 3
    _S.SWITCHED_ON: Command.ENABLE_OPERATION,  # 4
    _S.OPERATION_ENABLED: Command.ENABLE_OPERATION,  # hold
    # 12 then start again: 16 works only for some quick-stop option codes, 12 for all.
    _S.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    _S.FAULT_REACTION_ACTIVE: Command.DISABLE_VOLTAGE,  # wait for 14
    _S.FAULT: Command.FAULT_RESET,  # 15
}


def enabling_controlword(observed: DriveState | None, previous_controlword: int) -> int:
    """The next controlword of the enabling sequence.

    Adds the edge fault reset needs: if the last word already had bit 7 set (a reset that did
    not take, because the fault was still present), send it cleared once before setting it
    again. An undecodable state (None) gets DISABLE_VOLTAGE: the safe word.
    """
    if observed is None:
        return int(Command.DISABLE_VOLTAGE)
    word = ENABLE_SEQUENCE[observed]
    if word & 0x80 and previous_controlword & 0x80:
        return word & ~0x80
    return int(word)
