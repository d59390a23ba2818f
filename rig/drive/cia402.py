"""The CiA 402 power drive state machine: controlword in, statusword out.

Transitions are numbered as in CiA 402 (IEC 61800-7-201). Quick stop in this
drive removes torque at once and stays in quick stop active until disable
voltage or enable operation (quick stop option code 6 without the ramp); a
fault reaction removes torque at once and ends in fault.
"""

from __future__ import annotations

from enum import Enum, IntEnum


class PowerState(Enum):
    # members are equal only to themselves, so identity's hash is a valid one; Enum's own
    # hashes the name in Python, and the drives' and the controller's per-SYNC paths look
    # states up in dicts
    __hash__ = object.__hash__

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# Statusword bits
READY_TO_SWITCH_ON = 1 << 0
SWITCHED_ON = 1 << 1
OPERATION_ENABLED = 1 << 2
FAULT = 1 << 3
VOLTAGE_ENABLED = 1 << 4
QUICK_STOP = 1 << 5  # 0 = quick stop active
SWITCH_ON_DISABLED = 1 << 6
WARNING = 1 << 7
REMOTE = 1 << 9
INTERNAL_LIMIT = 1 << 11
FOLLOWS_COMMAND = 1 << 12  # cyclic modes: the drive follows the target value

_STATE_BITS = {
    PowerState.NOT_READY_TO_SWITCH_ON: 0x00,
    PowerState.SWITCH_ON_DISABLED: 0x40,
    PowerState.READY_TO_SWITCH_ON: 0x21,
    PowerState.SWITCHED_ON: 0x23,
    PowerState.OPERATION_ENABLED: 0x27,
    PowerState.QUICK_STOP_ACTIVE: 0x07,
    PowerState.FAULT_REACTION_ACTIVE: 0x0F,
    PowerState.FAULT: 0x08,
}


class Command(IntEnum):
    """The controlword's device control commands (CiA 402). Disable operation is switch on's
    bit pattern (an alias): what it does depends on the state it is sent in. Fault reset is
    bit 7's rising edge; the other bits are then ignored."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    DISABLE_OPERATION = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


#: the controlword bits that make each command, in the order they are told apart (CiA 402 table)
_COMMAND_MASKS = (
    (Command.DISABLE_VOLTAGE, 0x82),
    (Command.QUICK_STOP, 0x86),
    (Command.SHUTDOWN, 0x87),
    (Command.SWITCH_ON, 0x8F),
    (Command.ENABLE_OPERATION, 0x8F),
)


_MASK_4F = {
    PowerState.NOT_READY_TO_SWITCH_ON,
    PowerState.SWITCH_ON_DISABLED,
    PowerState.FAULT_REACTION_ACTIVE,
    PowerState.FAULT,
}


def _decode(bits: int) -> PowerState | None:
    """The state bits (sw & 0x6F) with the masks 0x4F / 0x6F of CiA 402, in the table's order."""
    for state, state_bits in _STATE_BITS.items():
        mask = 0x4F if state in _MASK_4F else 0x6F
        if bits & mask == state_bits:
            return state
    return None


#: both masks lie within 0x6F, so a statusword's state is that of its bits under 0x6F: decoded
#: once for each, and looked up per statusword (a master decodes one per drive and cycle)
_STATE_OF_BITS = tuple(_decode(bits) for bits in range(0x70))


def state_from_statusword(sw: int) -> PowerState:
    """Decode a statusword with the masks 0x4F / 0x6F of CiA 402 (what a master does)."""
    state = _STATE_OF_BITS[sw & 0x6F]
    if state is None:
        raise ValueError(f"statusword 0x{sw:04X} encodes no CiA 402 state")
    return state


def _command(cw: int) -> Command | None:
    for command, mask in _COMMAND_MASKS:
        if cw & mask == command:
            return command
    return None


_TRANSITIONS: dict[PowerState, dict[Command, PowerState]] = {
    PowerState.SWITCH_ON_DISABLED: {Command.SHUTDOWN: PowerState.READY_TO_SWITCH_ON},  # 2
    PowerState.READY_TO_SWITCH_ON: {
        Command.SWITCH_ON: PowerState.SWITCHED_ON,  # 3
        Command.ENABLE_OPERATION: PowerState.OPERATION_ENABLED,  # 3 + 4
        Command.DISABLE_VOLTAGE: PowerState.SWITCH_ON_DISABLED,  # 7
        Command.QUICK_STOP: PowerState.SWITCH_ON_DISABLED,  # 7
    },
    PowerState.SWITCHED_ON: {
        Command.ENABLE_OPERATION: PowerState.OPERATION_ENABLED,  # 4
        Command.SHUTDOWN: PowerState.READY_TO_SWITCH_ON,  # 6
        Command.DISABLE_VOLTAGE: PowerState.SWITCH_ON_DISABLED,  # 10
        Command.QUICK_STOP: PowerState.SWITCH_ON_DISABLED,  # 10
    },
    PowerState.OPERATION_ENABLED: {
        Command.DISABLE_OPERATION: PowerState.SWITCHED_ON,  # 5
        Command.SHUTDOWN: PowerState.READY_TO_SWITCH_ON,  # 8
        Command.DISABLE_VOLTAGE: PowerState.SWITCH_ON_DISABLED,  # 9
        Command.QUICK_STOP: PowerState.QUICK_STOP_ACTIVE,  # 11
    },
    PowerState.QUICK_STOP_ACTIVE: {
        Command.DISABLE_VOLTAGE: PowerState.SWITCH_ON_DISABLED,  # 12
        Command.ENABLE_OPERATION: PowerState.OPERATION_ENABLED,  # 16
    },
}


def _statusword_of(state: PowerState) -> int:
    """A state's statusword, before the warning and internal-limit bits."""
    sw = _STATE_BITS[state] | REMOTE
    if state not in (PowerState.NOT_READY_TO_SWITCH_ON, PowerState.SWITCH_ON_DISABLED):
        sw |= VOLTAGE_ENABLED
    if state == PowerState.SWITCH_ON_DISABLED:
        sw |= QUICK_STOP  # bit 5 is "1 = not in quick stop" outside the 0x4F-masked states too
    if state == PowerState.OPERATION_ENABLED:
        sw |= FOLLOWS_COMMAND
    return sw


#: each state's statusword, made once (a drive sends one at every SYNC)
_STATUSWORD_OF_STATE = {state: _statusword_of(state) for state in PowerState}


class PowerStateMachine:
    def __init__(self) -> None:
        # Transitions 0 and 1 are automatic after initialisation.
        self.state = PowerState.SWITCH_ON_DISABLED
        self._last_cw = 0
        #: the state controlword _last_cw leaves as it is, where it does (_settle); None: unknown
        self._fixed: PowerState | None = None
        self.warning = False
        self.internal_limit = False

    @property
    def torque_enabled(self) -> bool:
        return self.state == PowerState.OPERATION_ENABLED

    @property
    def statusword(self) -> int:
        sw = _STATUSWORD_OF_STATE[self.state]
        if self.warning:
            sw |= WARNING
        if self.internal_limit:
            sw |= INTERNAL_LIMIT
        return sw

    def controlword(self, cw: int) -> PowerState:
        """Apply a controlword (from RPDO or SDO) and return the new state."""
        if cw == self._last_cw and self.state is self._fixed:
            return self._fixed  # the controlword again, in the state it leaves as it is (_settle)
        self.state = state = self._apply(cw)
        self._settle(cw)
        return state

    def _settle(self, cw: int) -> None:
        """Whether cw, given again, leaves the state it led to as it is (a drive gets the same
        controlword every cycle): then controlword returns at once while nothing else moves the
        state. Found by applying it, on a copy, as controlword would."""
        again = PowerStateMachine()
        again.state, again._last_cw, again.warning = self.state, cw, self.warning
        self._fixed = self.state if again._apply(cw) is self.state and again.warning == self.warning else None

    def _apply(self, cw: int) -> PowerState:
        rising_reset = bool(cw & Command.FAULT_RESET) and not self._last_cw & Command.FAULT_RESET
        self._last_cw = cw
        s = self.state
        if s == PowerState.FAULT:
            if rising_reset:  # 15
                self.warning = False
                return PowerState.SWITCH_ON_DISABLED
            return s
        if s == PowerState.FAULT_REACTION_ACTIVE or cw & Command.FAULT_RESET:
            return s
        cmd = _command(cw)
        return s if cmd is None else _TRANSITIONS.get(s, {}).get(cmd, s)

    def fault(self) -> None:
        """A fault: transition 13, then 14 once the (immediate) reaction is done."""
        self.state = PowerState.FAULT_REACTION_ACTIVE
        self.state = PowerState.FAULT
