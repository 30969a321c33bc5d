"""CiA 402 state machine: statusword/controlword coding, every transition, master arming/reset."""
from __future__ import annotations

import pytest
from hypothesis import given, strategies as st

from drivers import cia402 as c
from drivers.cia402 import State as S
from firmware_py.errors import ConfigError

# ----------------------------------------------------------------------------- reference tables
# Written independently of the implementation, from the CiA 402 / IEC 61800-7-201 tables.

#: statusword (mask, value) per state, as printed in the standard ("x" bits masked out)
SW_TABLE = {
    S.NOT_READY_TO_SWITCH_ON: (0b0100_1111, 0b0000_0000),
    S.SWITCH_ON_DISABLED: (0b0100_1111, 0b0100_0000),
    S.READY_TO_SWITCH_ON: (0b0110_1111, 0b0010_0001),
    S.SWITCHED_ON: (0b0110_1111, 0b0010_0011),
    S.OPERATION_ENABLED: (0b0110_1111, 0b0010_0111),
    S.QUICK_STOP_ACTIVE: (0b0110_1111, 0b0000_0111),
    S.FAULT_REACTION_ACTIVE: (0b0100_1111, 0b0000_1111),
    S.FAULT: (0b0100_1111, 0b0000_1000),
}

#: controlword (mask, value) per command (bit 7 = 0)
CW_TABLE = {
    "shutdown": (0b1000_0111, 0b0000_0110),
    "switch_on": (0b1000_1111, 0b0000_0111),       # == disable operation
    "enable_operation": (0b1000_1111, 0b0000_1111),
    "disable_voltage": (0b1000_0010, 0b0000_0000),
    "quick_stop": (0b1000_0110, 0b0000_0010),
}

#: (state, command) -> next state for quick stop option code 2 (the default); anything
#: else must leave the state unchanged
LEGAL = {
    (S.SWITCH_ON_DISABLED, "shutdown"): S.READY_TO_SWITCH_ON,          # 2
    (S.READY_TO_SWITCH_ON, "switch_on"): S.SWITCHED_ON,                # 3
    (S.READY_TO_SWITCH_ON, "enable_operation"): S.OPERATION_ENABLED,   # 3 + 4
    (S.SWITCHED_ON, "enable_operation"): S.OPERATION_ENABLED,          # 4
    (S.OPERATION_ENABLED, "switch_on"): S.SWITCHED_ON,                 # 5 (disable operation)
    (S.SWITCHED_ON, "shutdown"): S.READY_TO_SWITCH_ON,                 # 6
    (S.READY_TO_SWITCH_ON, "disable_voltage"): S.SWITCH_ON_DISABLED,   # 7
    (S.READY_TO_SWITCH_ON, "quick_stop"): S.SWITCH_ON_DISABLED,        # 7
    (S.OPERATION_ENABLED, "shutdown"): S.READY_TO_SWITCH_ON,           # 8
    (S.OPERATION_ENABLED, "disable_voltage"): S.SWITCH_ON_DISABLED,    # 9
    (S.SWITCHED_ON, "disable_voltage"): S.SWITCH_ON_DISABLED,          # 10
    (S.SWITCHED_ON, "quick_stop"): S.SWITCH_ON_DISABLED,               # 10
    (S.OPERATION_ENABLED, "quick_stop"): S.QUICK_STOP_ACTIVE,          # 11
    (S.QUICK_STOP_ACTIVE, "disable_voltage"): S.SWITCH_ON_DISABLED,    # 12
}


def command_of(cw: int) -> str:
    hits = [name for name, (m, v) in CW_TABLE.items() if cw & m == v]
    assert len(hits) == 1, (hex(cw), hits)
    return hits[0]


def drive_in(state: State, quick_stop_option: int = 2) -> c.Cia402Drive:
    """A drive brought into ``state`` through legal steps only."""
    d = c.Cia402Drive(quick_stop_option=quick_stop_option, initialised=state != S.NOT_READY_TO_SWITCH_ON)
    path = {
        S.READY_TO_SWITCH_ON: [0x06],
        S.SWITCHED_ON: [0x06, 0x07],
        S.OPERATION_ENABLED: [0x06, 0x07, 0x0F],
        S.QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
    }.get(state, [])
    for cw in path:
        d.apply_controlword(cw)
    if state in (S.FAULT_REACTION_ACTIVE, S.FAULT):
        d.fault(0x2310)
    if state == S.FAULT:
        d.fault_reaction_complete()
    assert d.state == state
    return d


# ----------------------------------------------------------------------------- coding

def test_state_patterns_match_standard():
    assert c.STATE_PATTERNS == SW_TABLE


@given(st.integers(0, 0xFFFF))
def test_decode_statusword_any(sw):
    matches = [s for s, (m, v) in SW_TABLE.items() if sw & m == v]
    assert len(matches) <= 1
    if matches:
        assert c.decode_statusword(sw) is matches[0]
    else:
        with pytest.raises(c.UnknownStatusword):
            c.decode_statusword(sw)


@given(st.sampled_from(list(S)), st.integers(0, 0xFFFF))
def test_statusword_dont_care_bits(state, noise):
    mask, value = SW_TABLE[state]
    assert c.decode_statusword((noise & ~mask) | value) is state


@pytest.mark.parametrize("cw", range(0x80))
def test_controlword_commands_partition(cw):
    name = command_of(cw)
    expected = {"shutdown": c.Command.SHUTDOWN, "switch_on": c.Command.SWITCH_ON,
                "enable_operation": c.Command.ENABLE_OPERATION,
                "disable_voltage": c.Command.DISABLE_VOLTAGE, "quick_stop": c.Command.QUICK_STOP}[name]
    assert c.decode_controlword(cw) is expected
    assert c.decode_controlword(cw | 0xFF00 & ~c.CW_FAULT_RESET) is expected  # high byte ignored
    assert c.decode_controlword(cw | c.CW_FAULT_RESET) is c.Command.FAULT_RESET


def test_canonical_controlwords():
    assert command_of(c.CONTROLWORD_SHUTDOWN) == "shutdown"
    assert command_of(c.CONTROLWORD_SWITCH_ON) == "switch_on"
    assert command_of(c.CONTROLWORD_DISABLE_OPERATION) == "switch_on"
    assert command_of(c.CONTROLWORD_ENABLE_OPERATION) == "enable_operation"
    assert command_of(c.CONTROLWORD_DISABLE_VOLTAGE) == "disable_voltage"
    assert command_of(c.CONTROLWORD_QUICK_STOP) == "quick_stop"
    assert c.CONTROLWORD_FAULT_RESET == 0x80


@pytest.mark.parametrize("state", list(S))
def test_drive_statusword_reports_state(state):
    d = drive_in(state)
    sw = d.statusword()
    assert c.decode_statusword(sw) is state
    assert sw & c.SW_REMOTE
    assert bool(sw & c.SW_VOLTAGE_ENABLED) == (state in (
        S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE,
        S.FAULT_REACTION_ACTIVE))
    d.warning = d.target_reached = d.internal_limit = True
    sw2 = d.statusword()
    assert c.decode_statusword(sw2) is state
    assert sw2 & (c.SW_WARNING | c.SW_TARGET_REACHED | c.SW_INTERNAL_LIMIT) == 0x0C80
    assert d.torque_enabled == (state == S.OPERATION_ENABLED)
    assert d.braking == (state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE))


# ----------------------------------------------------------------------------- transitions

@pytest.mark.parametrize("state", list(S))
def test_every_command_in_every_state(state):
    """All 128 controlwords with bit 7 low, from every state: legal ones move, the rest are ignored."""
    for cw in range(0x80):
        d = drive_in(state)
        got = d.apply_controlword(cw | (cw << 9 & 0xFE00))  # high bits are noise for the FSM
        expect = LEGAL.get((state, command_of(cw)), state)
        assert got is expect and d.state is expect, (state, hex(cw))


def test_transition_numbers():
    d = c.Cia402Drive(initialised=False)
    assert d.state is S.NOT_READY_TO_SWITCH_ON
    d.apply_controlword(0x06)  # ignored while initialising
    assert d.state is S.NOT_READY_TO_SWITCH_ON
    seq = [(d.init_complete, "1"), (lambda: d.apply_controlword(0x06), "2"),
           (lambda: d.apply_controlword(0x07), "3"), (lambda: d.apply_controlword(0x0F), "4"),
           (lambda: d.apply_controlword(0x07), "5"), (lambda: d.apply_controlword(0x06), "6"),
           (lambda: d.apply_controlword(0x00), "7"), (lambda: d.apply_controlword(0x06), "2"),
           (lambda: d.apply_controlword(0x0F), "3+4"), (lambda: d.apply_controlword(0x06), "8"),
           (lambda: d.apply_controlword(0x0F), "3+4"), (lambda: d.apply_controlword(0x00), "9"),
           (lambda: d.apply_controlword(0x06), "2"), (lambda: d.apply_controlword(0x07), "3"),
           (lambda: d.apply_controlword(0x02), "10"), (lambda: d.apply_controlword(0x06), "2"),
           (lambda: d.apply_controlword(0x0F), "3+4"), (lambda: d.apply_controlword(0x02), "11"),
           (d.quick_stop_complete, "12"), (lambda: d.fault(0x3210), "13"),
           (d.fault_reaction_complete, "14"), (lambda: d.apply_controlword(0x80), "15")]
    for action, number in seq:
        action()
        assert d.last_transition == number


@pytest.mark.parametrize("state", list(S))
def test_fault_from_any_state(state):
    d = drive_in(state)
    d.fault(0x4310)
    assert d.state is S.FAULT_REACTION_ACTIVE or state is S.FAULT
    assert d.error_code == 0x4310
    for cw in range(0x80):  # nothing but the reaction completing leaves FAULT_REACTION_ACTIVE
        d.apply_controlword(cw)
        assert d.state in (S.FAULT_REACTION_ACTIVE, S.FAULT)
    d.fault_reaction_complete()
    assert d.state is S.FAULT and not d.torque_enabled


def test_fault_reset_needs_rising_edge():
    d = drive_in(S.FAULT)
    d.apply_controlword(0x80)
    assert d.state is S.SWITCH_ON_DISABLED and d.error_code == 0
    d.fault()
    d.fault_reaction_complete()
    d.apply_controlword(0x80)  # bit 7 still high from before: no edge
    assert d.state is S.FAULT
    d.apply_controlword(0x8F)
    assert d.state is S.FAULT
    d.apply_controlword(0x00)
    assert d.state is S.FAULT
    d.apply_controlword(0x86)  # edge, other bits don't matter
    assert d.state is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize("state", [s for s in S if s is not S.FAULT])
def test_fault_reset_ignored_outside_fault(state):
    d = drive_in(state)
    d.apply_controlword(0x80)
    assert d.state is state
    d.apply_controlword(0x8F)  # bit 7 set: no other command is evaluated
    assert d.state is state


def test_persistent_fault_blocks_reset():
    d = drive_in(S.OPERATION_ENABLED)
    d.fault(0x2310, persistent=True)
    d.fault_reaction_complete()
    d.apply_controlword(0x00)
    d.apply_controlword(0x80)
    assert d.state is S.FAULT and d.error_code == 0x2310
    d.clear_fault_cause()
    d.apply_controlword(0x00)
    d.apply_controlword(0x80)
    assert d.state is S.SWITCH_ON_DISABLED


@pytest.mark.parametrize("option", range(9))
def test_quick_stop_option_codes(option):
    d = drive_in(S.OPERATION_ENABLED, quick_stop_option=option)
    d.apply_controlword(0x02)
    if option == 0:
        assert d.state is S.SWITCH_ON_DISABLED  # coast: no ramp, straight through
        return
    assert d.state is S.QUICK_STOP_ACTIVE and d.braking
    d2 = drive_in(S.QUICK_STOP_ACTIVE, quick_stop_option=option)
    d2.apply_controlword(0x0F)  # transition 16 only for options 5..8
    assert d2.state is (S.OPERATION_ENABLED if option >= 5 else S.QUICK_STOP_ACTIVE)
    d.quick_stop_complete()
    assert d.state is (S.SWITCH_ON_DISABLED if option <= 4 else S.QUICK_STOP_ACTIVE)
    d.apply_controlword(0x00)  # disable voltage always ends the quick stop (12)
    assert d.state is S.SWITCH_ON_DISABLED


def test_bad_arguments():
    with pytest.raises(ConfigError):
        c.Cia402Drive(quick_stop_option=9)
    with pytest.raises(ConfigError):
        c.Cia402Drive().apply_controlword(0x10000)
    with pytest.raises(ConfigError):
        c.Cia402Drive().apply_controlword(-1)


def test_halt_bit():
    d = drive_in(S.OPERATION_ENABLED)
    d.apply_controlword(0x010F)
    assert d.halt and d.state is S.OPERATION_ENABLED


_actions = st.one_of(
    st.integers(0, 0xFFFF).map(lambda cw: ("cw", cw)),
    st.sampled_from([("cw", 0x06), ("cw", 0x07), ("cw", 0x0F), ("cw", 0x80), ("cw", 0x00),
                     ("fault", None), ("persistent", None), ("reaction", None), ("qs_done", None),
                     ("clear", None)]),
)


@given(st.integers(0, 8), st.lists(_actions, max_size=60))
def test_random_sequences_keep_invariants(option, actions):
    d = c.Cia402Drive(quick_stop_option=option)
    prev_cw = 0
    for kind, arg in actions:
        before = d.state
        if kind == "cw":
            d.apply_controlword(arg)
        elif kind == "fault":
            d.fault(0x1000)
        elif kind == "persistent":
            d.fault(0x2310, persistent=True)
        elif kind == "reaction":
            d.fault_reaction_complete()
        elif kind == "qs_done":
            d.quick_stop_complete()
        else:
            d.clear_fault_cause()
        after = d.state
        assert c.decode_statusword(d.statusword()) is after
        assert d.torque_enabled == (after is S.OPERATION_ENABLED)
        if after is S.OPERATION_ENABLED and before is not S.OPERATION_ENABLED:
            assert kind == "cw" and c.decode_controlword(arg) is c.Command.ENABLE_OPERATION
            assert before in (S.SWITCHED_ON, S.READY_TO_SWITCH_ON) or (
                before is S.QUICK_STOP_ACTIVE and option >= 5)
        if after is S.FAULT and before is not S.FAULT:
            assert before is S.FAULT_REACTION_ACTIVE and kind == "reaction"
        if before is S.FAULT and after is not S.FAULT:
            assert kind == "cw" and arg & 0x80 and not prev_cw & 0x80 and after is S.SWITCH_ON_DISABLED
        if before in (S.FAULT, S.FAULT_REACTION_ACTIVE) and kind == "cw":
            assert after in (before, S.SWITCH_ON_DISABLED)
        if kind == "cw":
            prev_cw = arg


# ----------------------------------------------------------------------------- master side

def run(drive: c.Cia402Drive, master: c.Cia402Master, n: int, **kw) -> list[int]:
    sent = []
    for _ in range(n):
        cw = master.arm(drive.statusword(), **kw)
        sent.append(cw)
        drive.apply_controlword(cw)
    return sent


def test_arming_sequence():
    d, m = c.Cia402Drive(), c.Cia402Master()
    assert run(d, m, 3) == [0x06, 0x07, 0x0F]  # shutdown -> switch on -> enable operation
    assert d.state is S.OPERATION_ENABLED
    assert not m.operation_enabled  # the master has not yet seen the new statusword
    assert m.arm(d.statusword()) == 0x0F and m.operation_enabled  # holds enable operation


def test_arming_controlword_table():
    assert c.arming_controlword(S.SWITCH_ON_DISABLED) == 0x06
    assert c.arming_controlword(S.READY_TO_SWITCH_ON) == 0x07
    assert c.arming_controlword(S.SWITCHED_ON) == 0x0F
    assert c.arming_controlword(S.OPERATION_ENABLED) == 0x0F
    for s in (S.FAULT, S.FAULT_REACTION_ACTIVE):
        assert not c.arming_controlword(s) & c.CW_FAULT_RESET


@pytest.mark.parametrize("state", list(S))
def test_arming_from_every_state(state):
    d, m = drive_in(state), c.Cia402Master()
    if state is S.NOT_READY_TO_SWITCH_ON:
        run(d, m, 3)
        assert d.state is S.NOT_READY_TO_SWITCH_ON
        d.init_complete()
    if state is S.FAULT_REACTION_ACTIVE:
        run(d, m, 2, reset_faults=True)
        assert d.state is S.FAULT_REACTION_ACTIVE
        d.fault_reaction_complete()
    run(d, m, 6, reset_faults=True)
    assert d.state is S.OPERATION_ENABLED


def test_arming_without_reset_stays_in_fault():
    d, m = drive_in(S.FAULT), c.Cia402Master()
    assert set(run(d, m, 5)) == {0x00}
    assert d.state is S.FAULT


def test_fault_then_fault_reset_then_rearm():
    d, m = c.Cia402Drive(), c.Cia402Master()
    run(d, m, 3)
    assert d.state is S.OPERATION_ENABLED
    d.fault(0x2310, persistent=True)
    d.fault_reaction_complete()
    sent = [m.fault_reset(d.statusword()) for _ in range(1)]
    d.apply_controlword(sent[-1])
    assert d.state is S.FAULT  # cause still present
    for _ in range(4):  # master keeps producing edges: 0x00, 0x80, 0x00, ...
        cw = m.fault_reset(d.statusword())
        sent.append(cw)
        d.apply_controlword(cw)
    assert sent == [0x80, 0x00, 0x80, 0x00, 0x80] and d.state is S.FAULT
    d.clear_fault_cause()
    cw = m.fault_reset(d.statusword())
    assert cw == 0x00
    d.apply_controlword(cw)
    d.apply_controlword(m.fault_reset(d.statusword()))
    assert d.state is S.SWITCH_ON_DISABLED and d.error_code == 0
    assert m.fault_reset(d.statusword()) == 0x00  # outside FAULT: no reset bit
    run(d, m, 3)
    assert d.state is S.OPERATION_ENABLED


def test_master_disarm_quick_stop_and_unknown_statusword():
    d, m = c.Cia402Drive(), c.Cia402Master()
    run(d, m, 3)
    d.apply_controlword(m.disable_operation(d.statusword()))
    assert d.state is S.SWITCHED_ON
    d.apply_controlword(m.arm(d.statusword()))
    d.apply_controlword(m.quick_stop(d.statusword()))
    assert d.state is S.QUICK_STOP_ACTIVE
    d.apply_controlword(m.disarm(d.statusword()))
    assert d.state is S.SWITCH_ON_DISABLED
    assert m.arm(0x0001) == 0x00 and m.state is None  # undecodable: hold disabled
