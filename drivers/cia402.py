"""CiA 402 (IEC 61800-7-201) drive state machine: the drive side and the master-side helper.

Both halves are pure (no I/O, no clock): the HIL emulator runs :class:`Cia402Drive` per joint,
the real driver runs :class:`Cia402Master` per joint against the statusword of the TPDO.

Statusword 0x6041 bits: 0 ready to switch on, 1 switched on, 2 operation enabled, 3 fault,
4 voltage enabled, 5 quick stop (active low), 6 switch on disabled, 7 warning, 9 remote,
10 target reached, 11 internal limit active (8, 12..15 mode/manufacturer specific).
The state is encoded by bits 0,1,2,3,5,6 (table ``STATE_PATTERNS``, "x" = don't care)::

    Not ready to switch on   xxxx xxxx x0xx 0000
    Switch on disabled       xxxx xxxx x1xx 0000
    Ready to switch on       xxxx xxxx x01x 0001
    Switched on              xxxx xxxx x01x 0011
    Operation enabled        xxxx xxxx x01x 0111
    Quick stop active        xxxx xxxx x00x 0111
    Fault reaction active    xxxx xxxx x0xx 1111
    Fault                    xxxx xxxx x0xx 1000

Controlword 0x6040 bits: 0 switch on, 1 enable voltage, 2 quick stop (active low),
3 enable operation, 7 fault reset (rising edge), 8 halt. Commands (bit 7 = 0)::

    Shutdown                 0xxx x110   transitions 2, 6, 8
    Switch on                0xxx 0111   transition 3
    Switch on + enable op.   0xxx 1111   transitions 3 + 4
    Disable voltage          0xxx xx0x   transitions 7, 9, 10, 12
    Quick stop               0xxx x01x   transitions 7, 10, 11
    Disable operation        0xxx 0111   transition 5
    Enable operation         0xxx 1111   transitions 4, 16
    Fault reset              0 -> 1 on bit 7   transition 15

A command that has no transition in the current state is ignored (the state is kept). While
bit 7 is set no other command is evaluated; the master clears it again after the reset.
"""
from __future__ import annotations

import enum

from firmware_py.errors import ConfigError

# --------------------------------------------------------------------------------------------
# States and statusword


class State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
#: bit 14 (manufacturer specific): the motor encoder's index signal, high on
#: [2 pi k / N, 2 pi k / N + pi / N) of the joint angle (rising edge at q = 0): homing
STATUSWORD_INDEX_BIT = 1 << 14

#: (mask, value) per state; decoding is ``statusword & mask == value``
STATE_PATTERNS: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}


class UnknownStatusword(ValueError):
    """A statusword whose state bits match no CiA 402 state (e.g. 0x0001)."""


def decode_statusword(statusword: int) -> State:
    """State encoded in a statusword; raises :class:`UnknownStatusword` for invalid patterns."""
    for state, (mask, value) in STATE_PATTERNS.items():
        if statusword & mask == value:
            return state
    raise UnknownStatusword(f"statusword 0x{statusword:04X} encodes no CiA 402 state")


def state_bits(state: State) -> int:
    """The state bits (0,1,2,3,5,6) a drive reports in ``state``; don't-care bits are 0."""
    return STATE_PATTERNS[state][1]


# --------------------------------------------------------------------------------------------
# Controlword


CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2        # active low: 0 requests a quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

#: canonical controlwords for each command
CONTROLWORD_SHUTDOWN = 0x0006
CONTROLWORD_SWITCH_ON = 0x0007
CONTROLWORD_ENABLE_OPERATION = 0x000F   # also "switch on + enable operation"
CONTROLWORD_DISABLE_OPERATION = 0x0007
CONTROLWORD_DISABLE_VOLTAGE = 0x0000
CONTROLWORD_QUICK_STOP = 0x0002
CONTROLWORD_FAULT_RESET = 0x0080


class Command(enum.Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"              # == disable operation (same bit pattern 0xxx 0111)
    ENABLE_OPERATION = "enable operation"  # == switch on + enable operation (0xxx 1111)
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"          # bit 7 set (the edge is detected by the drive)


def decode_controlword(controlword: int) -> Command:
    """Device-control command of a controlword (bits 0..3 and 7; halt etc. are ignored)."""
    if controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET
    if not controlword & CW_ENABLE_VOLTAGE:
        return Command.DISABLE_VOLTAGE
    if not controlword & CW_QUICK_STOP:
        return Command.QUICK_STOP
    if not controlword & CW_SWITCH_ON:
        return Command.SHUTDOWN
    if controlword & CW_ENABLE_OPERATION:
        return Command.ENABLE_OPERATION
    return Command.SWITCH_ON


# --------------------------------------------------------------------------------------------
# Drive side

_S = State
_C = Command

#: command-driven transitions: (state, command) -> (next state, transition number). Anything
#: not listed is ignored. READY + ENABLE_OPERATION is transition 3 followed directly by 4.
TRANSITIONS: dict[tuple[State, Command], tuple[State, str]] = {
    (_S.SWITCH_ON_DISABLED, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "2"),
    (_S.READY_TO_SWITCH_ON, _C.SWITCH_ON): (_S.SWITCHED_ON, "3"),
    (_S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION): (_S.OPERATION_ENABLED, "3+4"),
    (_S.SWITCHED_ON, _C.ENABLE_OPERATION): (_S.OPERATION_ENABLED, "4"),
    (_S.OPERATION_ENABLED, _C.SWITCH_ON): (_S.SWITCHED_ON, "5"),
    (_S.SWITCHED_ON, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "6"),
    (_S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "7"),
    (_S.READY_TO_SWITCH_ON, _C.QUICK_STOP): (_S.SWITCH_ON_DISABLED, "7"),
    (_S.OPERATION_ENABLED, _C.SHUTDOWN): (_S.READY_TO_SWITCH_ON, "8"),
    (_S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "9"),
    (_S.SWITCHED_ON, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "10"),
    (_S.SWITCHED_ON, _C.QUICK_STOP): (_S.SWITCH_ON_DISABLED, "10"),
    (_S.OPERATION_ENABLED, _C.QUICK_STOP): (_S.QUICK_STOP_ACTIVE, "11"),
    (_S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE): (_S.SWITCH_ON_DISABLED, "12"),
    # (QUICK_STOP_ACTIVE, ENABLE_OPERATION) -> OPERATION_ENABLED is transition 16, only allowed
    # for quick stop option codes 5..8; handled in Cia402Drive.apply_controlword.
}

#: quick stop option code 0x605A: 0 disable drive function (coast), 1..4 stop then go to
#: switch on disabled, 5..8 stop and stay in quick stop active (transition 16 allowed)
QUICK_STOP_OPTIONS = range(0, 9)


class Cia402Drive:
    """The drive's device-control state machine.

    Inputs: :meth:`apply_controlword` (each received RxPDO) and events from the drive model:
    :meth:`init_complete` (transition 1), :meth:`fault` (13), :meth:`fault_reaction_complete`
    (14), :meth:`quick_stop_complete` (12 for option codes 0..4), :meth:`clear_fault_cause`.
    Output: :meth:`statusword`, :attr:`state` and the power-stage flags :attr:`torque_enabled`
    (set-point torque is applied) / :attr:`braking` (drive-controlled stop in progress).

    A fault reset (rising edge of controlword bit 7 in FAULT) succeeds only when the fault cause
    has gone: faults raised with ``persistent=True`` need :meth:`clear_fault_cause` first.
    """

    def __init__(self, *, quick_stop_option: int = 2, initialised: bool = True,
                 mains_present: bool = True):
        if isinstance(quick_stop_option, bool) or quick_stop_option not in QUICK_STOP_OPTIONS:
            raise ConfigError("quick_stop_option", quick_stop_option, "an integer 0..8 (object 0x605A)")
        self.quick_stop_option = quick_stop_option
        self.mains_present = mains_present
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.error_code = 0
        self.fault_cause_present = False
        self.warning = False
        self.target_reached = False
        self.internal_limit = False
        self.last_transition: str | None = None
        self._prev_cw = 0
        if initialised:
            self.init_complete()

    # -- events from the drive model -----------------------------------------------------------

    def init_complete(self) -> State:
        """Transition 1: NOT_READY_TO_SWITCH_ON -> SWITCH_ON_DISABLED (self-test done)."""
        if self.state == State.NOT_READY_TO_SWITCH_ON:
            self._go(State.SWITCH_ON_DISABLED, "1")
        return self.state

    def fault(self, error_code: int = 0x1000, *, persistent: bool = False) -> State:
        """Transition 13: a fault occurred (from any state). Repeated faults update the code."""
        self.error_code = error_code
        self.fault_cause_present = self.fault_cause_present or persistent
        if self.state not in (State.FAULT_REACTION_ACTIVE, State.FAULT):
            self._go(State.FAULT_REACTION_ACTIVE, "13")
        return self.state

    def fault_reaction_complete(self) -> State:
        """Transition 14: FAULT_REACTION_ACTIVE -> FAULT (power stage off)."""
        if self.state == State.FAULT_REACTION_ACTIVE:
            self._go(State.FAULT, "14")
        return self.state

    def clear_fault_cause(self) -> None:
        """The condition behind a persistent fault has gone; a fault reset may now succeed."""
        self.fault_cause_present = False

    def quick_stop_complete(self) -> State:
        """The quick-stop ramp reached standstill: transition 12 for option codes 0..4."""
        if self.state == State.QUICK_STOP_ACTIVE and self.quick_stop_option <= 4:
            self._go(State.SWITCH_ON_DISABLED, "12")
        return self.state

    # -- controlword ---------------------------------------------------------------------------

    def apply_controlword(self, controlword: int) -> State:
        """Process one received controlword; returns the new state."""
        if isinstance(controlword, bool) or not isinstance(controlword, int) or not 0 <= controlword <= 0xFFFF:
            raise ConfigError("controlword", controlword, "an integer in 0..0xFFFF")
        rising_reset = bool(controlword & CW_FAULT_RESET) and not self._prev_cw & CW_FAULT_RESET
        self._prev_cw = controlword
        cmd = decode_controlword(controlword)
        st = self.state
        if cmd == Command.FAULT_RESET:
            if rising_reset and st == State.FAULT and not self.fault_cause_present:
                self.error_code = 0
                self._go(State.SWITCH_ON_DISABLED, "15")
            return self.state
        if st in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE, State.FAULT):
            return st
        if st == State.QUICK_STOP_ACTIVE and cmd == Command.ENABLE_OPERATION:
            if self.quick_stop_option >= 5:
                self._go(State.OPERATION_ENABLED, "16")
            return self.state
        nxt = TRANSITIONS.get((st, cmd))
        if nxt is not None:
            self._go(*nxt)
            if nxt[0] == State.QUICK_STOP_ACTIVE and self.quick_stop_option == 0:
                self._go(State.SWITCH_ON_DISABLED, "11+12")  # option 0: coast, no ramp
        return self.state

    def _go(self, state: State, transition: str) -> None:
        self.state = state
        self.last_transition = transition

    # -- outputs -------------------------------------------------------------------------------

    def statusword(self) -> int:
        st = self.state
        sw = state_bits(st) | SW_REMOTE
        if st in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED):
            sw |= SW_QUICK_STOP  # bit 5 = 1: no quick stop
        if self.mains_present and st in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                         State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                                         State.FAULT_REACTION_ACTIVE):
            sw |= SW_VOLTAGE_ENABLED
        if self.warning:
            sw |= SW_WARNING
        if self.target_reached:
            sw |= SW_TARGET_REACHED
        if self.internal_limit:
            sw |= SW_INTERNAL_LIMIT
        return sw

    @property
    def torque_enabled(self) -> bool:
        """The drive follows the target torque set-point (only in OPERATION_ENABLED)."""
        return self.state == State.OPERATION_ENABLED

    @property
    def braking(self) -> bool:
        """The drive performs its own stop (quick stop ramp or fault reaction)."""
        return self.state in (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)

    @property
    def halt(self) -> bool:
        """Controlword bit 8 (halt) of the last controlword."""
        return bool(self._prev_cw & CW_HALT)


# --------------------------------------------------------------------------------------------
# Master side

#: next controlword on the way to OPERATION_ENABLED, per observed state
ARMING_CONTROLWORD: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: CONTROLWORD_SHUTDOWN,   # level command, acts once initialised
    State.SWITCH_ON_DISABLED: CONTROLWORD_SHUTDOWN,       # -> ready to switch on (2)
    State.READY_TO_SWITCH_ON: CONTROLWORD_SWITCH_ON,      # -> switched on (3)
    State.SWITCHED_ON: CONTROLWORD_ENABLE_OPERATION,      # -> operation enabled (4)
    State.OPERATION_ENABLED: CONTROLWORD_ENABLE_OPERATION,  # hold
    State.QUICK_STOP_ACTIVE: CONTROLWORD_DISABLE_VOLTAGE,   # -> switch on disabled (12), re-arm
    State.FAULT_REACTION_ACTIVE: CONTROLWORD_DISABLE_VOLTAGE,  # wait, keep bit 7 low
    State.FAULT: CONTROLWORD_DISABLE_VOLTAGE,             # needs an explicit fault reset
}


def arming_controlword(state: State) -> int:
    """Next controlword of the arming sequence shutdown -> switch on -> enable operation."""
    return ARMING_CONTROLWORD[state]


def fault_reset_controlword(previous_controlword: int) -> int:
    """Controlword that makes a rising edge on bit 7: 0x80 if bit 7 was low, else 0x00 first."""
    return CONTROLWORD_DISABLE_VOLTAGE if previous_controlword & CW_FAULT_RESET else CONTROLWORD_FAULT_RESET


class Cia402Master:
    """Master-side device control for one drive: feed it each statusword, send what it returns.

    It remembers the last controlword so that a fault reset is a clean 0 -> 1 edge of bit 7
    (and bit 7 is cleared again before the next command). ``state`` is the last decoded state,
    None before the first statusword or after an undecodable one.
    """

    def __init__(self):
        self.last_controlword = CONTROLWORD_DISABLE_VOLTAGE
        self.state: State | None = None

    def _decode(self, statusword: int) -> State | None:
        try:
            self.state = decode_statusword(statusword)
        except UnknownStatusword:
            self.state = None
        return self.state

    def _send(self, cw: int) -> int:
        self.last_controlword = cw
        return cw

    def arm(self, statusword: int, *, reset_faults: bool = False) -> int:
        """Next controlword towards OPERATION_ENABLED; with ``reset_faults`` also leaves FAULT."""
        st = self._decode(statusword)
        if st is None:
            return self._send(CONTROLWORD_DISABLE_VOLTAGE)
        if st == State.FAULT and reset_faults:
            return self._send(fault_reset_controlword(self.last_controlword))
        return self._send(arming_controlword(st))

    def fault_reset(self, statusword: int) -> int:
        """In FAULT: alternate 0x00 / 0x80 so the drive sees a rising edge; else disable voltage."""
        st = self._decode(statusword)
        if st == State.FAULT:
            return self._send(fault_reset_controlword(self.last_controlword))
        return self._send(CONTROLWORD_DISABLE_VOLTAGE)

    def disarm(self, statusword: int) -> int:
        """Power stage off: disable voltage (every state -> SWITCH_ON_DISABLED, no ramp)."""
        self._decode(statusword)
        return self._send(CONTROLWORD_DISABLE_VOLTAGE)

    def disable_operation(self, statusword: int) -> int:
        """OPERATION_ENABLED -> SWITCHED_ON (torque off, drive stays switched on)."""
        self._decode(statusword)
        return self._send(CONTROLWORD_DISABLE_OPERATION)

    def quick_stop(self, statusword: int) -> int:
        """Request the drive's quick stop ramp (OPERATION_ENABLED -> QUICK_STOP_ACTIVE)."""
        self._decode(statusword)
        return self._send(CONTROLWORD_QUICK_STOP)

    @property
    def operation_enabled(self) -> bool:
        return self.state == State.OPERATION_ENABLED
