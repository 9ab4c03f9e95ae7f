"""Exhaustive tests of the CiA 402 tables (master and slave side).

Independent references: the canopen library's own State402 masks and transition table, and
the bit patterns of CiA 402-2's command table written out as strings here.
"""

from __future__ import annotations

import itertools

import pytest
from canopen.profiles.p402 import State402

from drivers.base import DrivePhase
from drivers.cia402 import statemachine as sm
from drivers.cia402.statemachine import Cia402State as S
from drivers.cia402.statemachine import Command as C

CANOPEN_NAME = {st: st.value.replace("_", " ").upper() for st in S}


def _canopen_state(sw: int) -> str | None:
    for name, (mask, value) in State402.SW_MASK.items():
        if sw & mask == value:
            return name
    return None


def test_decode_statusword_all_65536_against_canopen() -> None:
    for sw in range(0x10000):
        ours = sm.decode_statusword(sw)
        theirs = _canopen_state(sw)
        assert (CANOPEN_NAME[ours] if ours else None) == theirs, hex(sw)


def test_decode_statusword_examples() -> None:
    assert sm.decode_statusword(0x0040) is S.SWITCH_ON_DISABLED
    assert sm.decode_statusword(0x0237) is S.OPERATION_ENABLED  # remote + voltage + OE
    assert sm.decode_statusword(0x0217) is S.QUICK_STOP_ACTIVE
    assert sm.decode_statusword(0x0218) is S.FAULT
    assert sm.decode_statusword(0x021F) is S.FAULT_REACTION_ACTIVE
    assert sm.decode_statusword(0x0001) is None  # ready bit without quick stop bit: invalid
    assert sm.decode_statusword(0x0003) is None


@pytest.mark.parametrize("state", list(S))
def test_encode_statusword_roundtrip_all_flags(state: S) -> None:
    for flags in itertools.product((False, True), repeat=5):
        kw = dict(
            zip(
                ("voltage_enabled", "warning", "remote", "target_reached", "internal_limit"),
                flags,
                strict=True,
            )
        )
        sw = sm.encode_statusword(state, **kw)
        assert sm.decode_statusword(sw) is state
        assert bool(sw & sm.SW_VOLTAGE_ENABLED) == kw["voltage_enabled"]
        assert bool(sw & sm.SW_WARNING) == kw["warning"]
        assert bool(sw & sm.SW_REMOTE) == kw["remote"]
        assert bool(sw & sm.SW_TARGET_REACHED) == kw["target_reached"]
        assert bool(sw & sm.SW_INTERNAL_LIMIT) == kw["internal_limit"]
        assert bool(sw & sm.SW_FAULT) == (state in (S.FAULT, S.FAULT_REACTION_ACTIVE))
        # quick stop bit is active low: clear exactly in QUICK STOP ACTIVE among the states that define it
        if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED):
            assert sw & sm.SW_QUICK_STOP
        if state is S.QUICK_STOP_ACTIVE:
            assert not sw & sm.SW_QUICK_STOP


def test_statusword_golden() -> None:
    assert sm.encode_statusword(S.OPERATION_ENABLED) == 0x0237
    assert sm.encode_statusword(S.SWITCH_ON_DISABLED, voltage_enabled=False, remote=False) == 0x0040
    assert sm.encode_statusword(S.FAULT, warning=True) == 0x0298
    assert sm.encode_statusword(S.QUICK_STOP_ACTIVE, target_reached=True) == 0x0617


# CiA 402-2 command coding: bits 7 3 2 1 0 ('x' = don't care, '^' = rising edge)
COMMAND_PATTERNS = [
    (C.SHUTDOWN, "0x110"),
    (C.SWITCH_ON, "00111"),
    (C.ENABLE_OPERATION, "01111"),
    (C.DISABLE_VOLTAGE, "0xx0x"),
    (C.QUICK_STOP, "0x01x"),
]


def _matches(pattern: str, cw: int) -> bool:
    bits = [(cw >> b) & 1 for b in (7, 3, 2, 1, 0)]
    return all(p == "x" or int(p) == v for p, v in zip(pattern, bits, strict=True))


def test_decode_command_exhaustive_against_cia_patterns() -> None:
    for cw in range(0x200):  # bits 0..8 (bit 8 halt is not a state command)
        for prev in (0x0000, 0x0080, 0x000F, 0x008F):
            got = sm.decode_command(cw, prev)
            if cw & 0x80:
                expected = C.NONE if prev & 0x80 else C.FAULT_RESET
            else:
                hits = [cmd for cmd, pat in COMMAND_PATTERNS if _matches(pat, cw)]
                # DISABLE VOLTAGE and QUICK STOP patterns overlap nothing else once bit 1/2 decide
                assert len(hits) == 1, (hex(cw), hits)
                expected = hits[0]
            assert got is expected, (hex(cw), hex(prev))


def test_canonical_controlwords_decode_to_their_command() -> None:
    for cmd, cw in sm.CONTROLWORD.items():
        assert sm.decode_command(cw, 0) is cmd


EXPECTED_SLAVE = {
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): S.OPERATION_ENABLED,
    (S.FAULT, C.FAULT_RESET): S.SWITCH_ON_DISABLED,
}


@pytest.mark.parametrize("qs_option", range(9))
def test_slave_table_exhaustive(qs_option: int) -> None:
    for state, cmd in itertools.product(S, C):
        expected = EXPECTED_SLAVE.get((state, cmd), state)
        if (state, cmd) == (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION) and qs_option < 5:
            expected = state  # transition 16 exists only for options 5..8
        assert sm.slave_next_state(state, cmd, qs_option) is expected, (state, cmd)


def test_slave_machine_power_up_and_enable() -> None:
    m = sm.SlaveStateMachine()
    assert m.state is S.NOT_READY_TO_SWITCH_ON
    assert m.on_controlword(0x06) is S.NOT_READY_TO_SWITCH_ON  # ignored while self-testing
    assert m.complete() is S.SWITCH_ON_DISABLED  # transition 1
    assert m.statusword() == 0x0250
    for cw, st in ((0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON), (0x0F, S.OPERATION_ENABLED)):
        assert m.on_controlword(cw) is st
    assert m.power_stage_on
    assert m.statusword(target_reached=True) == 0x0637


def test_slave_fault_reset_needs_rising_edge() -> None:
    m = sm.SlaveStateMachine(state=S.OPERATION_ENABLED)
    m.on_controlword(0x8F)  # bit 7 raised while enabled: acknowledges nothing, no transition
    assert m.state is S.OPERATION_ENABLED
    assert m.raise_fault() is S.FAULT_REACTION_ACTIVE
    assert m.power_stage_on
    assert m.on_controlword(0x80) is S.FAULT_REACTION_ACTIVE  # no reset during the reaction
    assert m.complete() is S.FAULT
    assert not m.power_stage_on
    assert m.on_controlword(0x80) is S.FAULT  # bit 7 still high from before: no edge
    assert m.on_controlword(0x00) is S.FAULT
    assert m.on_controlword(0x80) is S.SWITCH_ON_DISABLED  # edge
    assert m.raise_fault() is S.FAULT_REACTION_ACTIVE
    m.complete()
    assert m.raise_fault() is S.FAULT  # already faulted: stays


@pytest.mark.parametrize(
    "option,after",
    [
        (0, S.SWITCH_ON_DISABLED),
        (2, S.SWITCH_ON_DISABLED),
        (5, S.QUICK_STOP_ACTIVE),
        (6, S.QUICK_STOP_ACTIVE),
    ],
)
def test_slave_quick_stop_options(option: int, after: S) -> None:
    m = sm.SlaveStateMachine(quick_stop_option=option, state=S.OPERATION_ENABLED)
    assert m.on_controlword(0x02) is S.QUICK_STOP_ACTIVE
    assert m.power_stage_on
    assert m.complete() is after
    if after is S.QUICK_STOP_ACTIVE:
        assert m.on_controlword(0x0F) is S.OPERATION_ENABLED  # transition 16
    m2 = sm.SlaveStateMachine(quick_stop_option=option, state=S.QUICK_STOP_ACTIVE)
    assert m2.on_controlword(0x00) is S.SWITCH_ON_DISABLED  # transition 12


def test_slave_rejects_bad_option() -> None:
    with pytest.raises(ValueError):
        sm.SlaveStateMachine(quick_stop_option=9)


# ------------------------------------------------------------------------------ master side
def test_master_table_is_complete() -> None:
    assert set(sm.MASTER_TABLE) == set(itertools.product(S, sm.MASTER_TARGETS))


def test_master_table_agrees_with_canopen_direct_transitions() -> None:
    by_name = {CANOPEN_NAME[st]: st for st in S}
    checked = 0
    for (frm, to), cw in State402.TRANSITIONTABLE.items():
        if frm not in by_name or to not in by_name or to == "FAULT" or frm == "FAULT":
            continue  # automatic transitions / fault reset handled separately
        if by_name[to] not in sm.MASTER_TARGETS or frm == "NOT READY TO SWITCH ON":
            continue
        assert sm.MASTER_TABLE[(by_name[frm], by_name[to])] == cw, (frm, to)
        checked += 1
    assert checked >= 11


def _drive(start: S, target: S, qs_option: int, steps: int = 8) -> list[S]:
    m = sm.SlaveStateMachine(quick_stop_option=qs_option, state=start)
    path = [m.state]
    for _ in range(steps):
        m.on_controlword(sm.master_controlword(m.state, target))
        m.complete()  # let timed reactions finish between cycles
        path.append(m.state)
    return path


@pytest.mark.parametrize("qs_option", [2, 6])
def test_master_walks_every_state_to_every_target(qs_option: int) -> None:
    for start, target in itertools.product(S, sm.MASTER_TARGETS):
        path = _drive(start, target, qs_option)
        if start in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            assert path[-1] is S.FAULT  # never resets a fault by itself
            continue
        expected = target
        if target is S.QUICK_STOP_ACTIVE and start not in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            expected = S.SWITCH_ON_DISABLED  # quick stop when not enabled = power off
        if target is S.QUICK_STOP_ACTIVE and qs_option < 5:
            expected = S.SWITCH_ON_DISABLED
        assert path[-1] is expected, (start, target, path)
        # one step per cycle: no state is skipped on the way up (3+4 merge is never used)
        if target is S.OPERATION_ENABLED:
            ups = [p for p in path if p in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON)]
            if start in (S.SWITCH_ON_DISABLED, S.NOT_READY_TO_SWITCH_ON):
                assert S.READY_TO_SWITCH_ON in ups and S.SWITCHED_ON in ups


def test_master_enable_takes_three_cycles_from_switch_on_disabled() -> None:
    path = _drive(S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED, 6, steps=3)
    assert path == [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED]


def test_master_quick_stop_then_reenable_keeps_power() -> None:
    path = _drive(S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, 6, steps=1)
    assert path == [S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED]


def test_master_controlword_errors_and_none() -> None:
    assert sm.master_controlword(None, S.OPERATION_ENABLED) == 0x0000
    with pytest.raises(ValueError):
        sm.master_controlword(S.SWITCH_ON_DISABLED, S.FAULT)


def test_phase_mapping() -> None:
    assert set(sm.PHASE_BY_STATE) == set(S)
    assert sm.PHASE_BY_STATE[S.OPERATION_ENABLED] is DrivePhase.ENABLED
    assert sm.PHASE_BY_STATE[S.QUICK_STOP_ACTIVE] is DrivePhase.QUICK_STOP
    assert sm.PHASE_BY_STATE[S.FAULT_REACTION_ACTIVE] is DrivePhase.FAULT
    assert sm.PHASE_BY_STATE[S.SWITCHED_ON] is DrivePhase.DISABLED
