"""CiA 402 power state machine, as tables, for both sides of the bus.

- Master side (the driver): :data:`MASTER_TABLE` maps (present state, wanted state) to the
  next controlword to send, so an enable request is walked one controlword per cycle from the
  statusword last seen, never waiting in the tick.
- Slave side (the simulated drive): :func:`decode_command` turns a controlword (and the
  previous one, for the bit-7 fault-reset rising edge) into a :class:`Command`;
  :data:`SLAVE_TABLE` maps (state, command) to the next state (the transition numbers of CiA
  402-2 figure "state machine" are in the comments); :func:`encode_statusword` gives the
  statusword for a state plus its flag bits. :class:`SlaveStateMachine` bundles them.

Statusword (0x6041) bits: 0 ready to switch on, 1 switched on, 2 operation enabled, 3 fault,
4 voltage enabled, 5 quick stop (active LOW: 1 = not quick-stopping), 6 switch on disabled,
7 warning, 8 manufacturer, 9 remote, 10 target reached, 11 internal limit active,
12-13 operation mode specific, 14-15 manufacturer.

Controlword (0x6040) bits: 0 switch on, 1 enable voltage, 2 quick stop (active LOW),
3 enable operation, 7 fault reset (rising edge), 8 halt.
"""

from __future__ import annotations

import enum
from typing import Final

from drivers.base import DrivePhase


class Cia402State(enum.Enum):
    """CiA 402 power states."""

    NOT_READY_TO_SWITCH_ON = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"


S = Cia402State

# --------------------------------------------------------------------------------------------
# Statusword
# --------------------------------------------------------------------------------------------
SW_READY_TO_SWITCH_ON: Final = 0x0001
SW_SWITCHED_ON: Final = 0x0002
SW_OPERATION_ENABLED: Final = 0x0004
SW_FAULT: Final = 0x0008
SW_VOLTAGE_ENABLED: Final = 0x0010
SW_QUICK_STOP: Final = 0x0020
SW_SWITCH_ON_DISABLED: Final = 0x0040
SW_WARNING: Final = 0x0080
SW_REMOTE: Final = 0x0200
SW_TARGET_REACHED: Final = 0x0400
SW_INTERNAL_LIMIT: Final = 0x0800

STATUSWORD_MASKS: Final[dict[Cia402State, tuple[int, int]]] = {
    S.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),  # x0xx 0000
    S.SWITCH_ON_DISABLED: (0x4F, 0x40),  # x1xx 0000
    S.READY_TO_SWITCH_ON: (0x6F, 0x21),  # x01x 0001
    S.SWITCHED_ON: (0x6F, 0x23),  # x01x 0011
    S.OPERATION_ENABLED: (0x6F, 0x27),  # x01x 0111
    S.QUICK_STOP_ACTIVE: (0x6F, 0x07),  # x00x 0111
    S.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),  # x0xx 1111
    S.FAULT: (0x4F, 0x08),  # x0xx 1000
}
"""State -> (mask, value) of the statusword, CiA 402-2 table "state coding"."""

_SW_KEY_MASK = 0x6F


def _build_state_lookup() -> tuple[Cia402State | None, ...]:
    table: list[Cia402State | None] = []
    for bits in range(_SW_KEY_MASK + 1):
        hits = [st for st, (mask, value) in STATUSWORD_MASKS.items() if bits & mask == value]
        if len(hits) > 1:  # pragma: no cover - the CiA table is unambiguous
            raise AssertionError(f"ambiguous statusword bits 0x{bits:02X}: {hits}")
        table.append(hits[0] if hits else None)
    return tuple(table)


_STATE_BY_BITS = _build_state_lookup()


def decode_statusword(statusword: int) -> Cia402State | None:
    """Return the CiA 402 state coded in ``statusword``, or None for an invalid pattern."""
    return _STATE_BY_BITS[statusword & _SW_KEY_MASK]


STATUSWORD_BASE: Final[dict[Cia402State, int]] = {st: value for st, (_m, value) in STATUSWORD_MASKS.items()}
"""Canonical state bits a drive reports per state (don't-care bits 0)."""


def encode_statusword(
    state: Cia402State,
    *,
    voltage_enabled: bool = True,
    warning: bool = False,
    remote: bool = True,
    target_reached: bool = False,
    internal_limit: bool = False,
) -> int:
    """Statusword a drive reports in ``state`` (the slave side).

    Args:
        state: Present state.
        voltage_enabled: Bit 4, high voltage present at the power stage.
        warning: Bit 7.
        remote: Bit 9, the controlword is processed (CAN in control).
        target_reached: Bit 10.
        internal_limit: Bit 11 (e.g. torque command clamped at the limit).

    Returns:
        The 16-bit statusword; :func:`decode_statusword` gives back ``state``.
    """
    sw = STATUSWORD_BASE[state]
    if voltage_enabled:
        sw |= SW_VOLTAGE_ENABLED
    if warning:
        sw |= SW_WARNING
    if remote:
        sw |= SW_REMOTE
    if target_reached:
        sw |= SW_TARGET_REACHED
    if internal_limit:
        sw |= SW_INTERNAL_LIMIT
    return sw


# --------------------------------------------------------------------------------------------
# Controlword commands
# --------------------------------------------------------------------------------------------
CW_SWITCH_ON: Final = 0x0001
CW_ENABLE_VOLTAGE: Final = 0x0002
CW_QUICK_STOP: Final = 0x0004  # active low
CW_ENABLE_OPERATION: Final = 0x0008
CW_FAULT_RESET: Final = 0x0080
CW_HALT: Final = 0x0100


class Command(enum.Enum):
    """Device control commands (CiA 402-2 table "command coding").

    SWITCH_ON (0x07) doubles as "disable operation" in OPERATION ENABLED, and
    ENABLE_OPERATION (0x0F) as "switch on + enable operation" in READY TO SWITCH ON.
    """

    NONE = "none"  # no command (bit 7 held high without an edge)
    SHUTDOWN = "shutdown"  # 0 x 1 1 0
    SWITCH_ON = "switch_on"  # 0 0 1 1 1
    ENABLE_OPERATION = "enable_operation"  # 0 1 1 1 1
    DISABLE_VOLTAGE = "disable_voltage"  # 0 x x 0 x
    QUICK_STOP = "quick_stop"  # 0 x 0 1 x
    FAULT_RESET = "fault_reset"  # rising edge of bit 7


CONTROLWORD: Final[dict[Command, int]] = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}
"""Canonical controlword per command (what a master sends)."""


def decode_command(controlword: int, previous_controlword: int) -> Command:
    """Decode a controlword as the drive does (bits 0-3 and 7; bit 8 halt is not a command).

    Args:
        controlword: Controlword just received.
        previous_controlword: The one received before (for the bit-7 rising edge).

    Returns:
        The command; :attr:`Command.NONE` when bit 7 is held high (no edge).
    """
    if controlword & CW_FAULT_RESET:
        return Command.NONE if previous_controlword & CW_FAULT_RESET else Command.FAULT_RESET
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
# Slave side
# --------------------------------------------------------------------------------------------
SLAVE_TABLE: Final[dict[tuple[Cia402State, Command], Cia402State]] = {
    # SWITCH ON DISABLED
    (S.SWITCH_ON_DISABLED, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    # READY TO SWITCH ON
    (S.READY_TO_SWITCH_ON, Command.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 3 + 4
    (S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, Command.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    # SWITCHED ON
    (S.SWITCHED_ON, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.SWITCHED_ON, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.SWITCHED_ON, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, Command.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    # OPERATION ENABLED
    (S.OPERATION_ENABLED, Command.SWITCH_ON): S.SWITCHED_ON,  # 5 (disable operation)
    (S.OPERATION_ENABLED, Command.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.OPERATION_ENABLED, Command.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    # QUICK STOP ACTIVE
    (S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 16 (options 5..8 only)
    # FAULT
    (S.FAULT, Command.FAULT_RESET): S.SWITCH_ON_DISABLED,  # 15
}
"""(state, command) -> next state. Pairs not listed leave the state unchanged."""

SLAVE_AUTOMATIC: Final[dict[Cia402State, Cia402State]] = {
    S.NOT_READY_TO_SWITCH_ON: S.SWITCH_ON_DISABLED,  # 1, after self-test
    S.FAULT_REACTION_ACTIVE: S.FAULT,  # 14, when the fault reaction is complete
    S.QUICK_STOP_ACTIVE: S.SWITCH_ON_DISABLED,  # 12, when the stop is complete (options 0..4)
}
"""Transitions a drive takes by itself once the condition in the comment holds."""

QUICK_STOP_STAYS: Final = frozenset((5, 6, 7, 8))
"""0x605A option codes after which the drive stays in QUICK STOP ACTIVE (power on)."""
QUICK_STOP_OPTIONS: Final[dict[int, str]] = {
    0: "disable drive function (coast)",
    1: "slow down on slow down ramp, then switch on disabled",
    2: "slow down on quick stop ramp, then switch on disabled",
    3: "slow down on current limit, then switch on disabled",
    4: "slow down on voltage limit, then switch on disabled",
    5: "slow down on slow down ramp and stay in quick stop active",
    6: "slow down on quick stop ramp and stay in quick stop active",
    7: "slow down on current limit and stay in quick stop active",
    8: "slow down on voltage limit and stay in quick stop active",
}
"""0x605A quick stop option codes (CiA 402-2)."""

ABORT_CONNECTION_OPTIONS: Final[dict[int, str]] = {
    0: "no action",
    1: "fault signal (fault reaction per 0x605E)",
    2: "disable voltage command",
    3: "quick stop command (reaction per 0x605A)",
}
"""0x6007 abort connection option codes (CiA 402-2)."""


def slave_next_state(state: Cia402State, command: Command, quick_stop_option: int = 6) -> Cia402State:
    """The state a drive goes to on ``command`` (table lookup; unknown pairs: no change).

    Args:
        state: Present state.
        command: Decoded command (:func:`decode_command`).
        quick_stop_option: 0x605A; transition 16 (QUICK STOP ACTIVE -> OPERATION ENABLED) is
            allowed only for options 5..8.
    """
    if (
        state is S.QUICK_STOP_ACTIVE
        and command is Command.ENABLE_OPERATION
        and quick_stop_option not in QUICK_STOP_STAYS
    ):
        return state
    return SLAVE_TABLE.get((state, command), state)


class SlaveStateMachine:
    """The drive's CiA 402 state machine: controlword in, state and statusword out.

    The owner (the simulated drive) calls :meth:`on_controlword` for every RPDO or SDO write
    of 0x6040, :meth:`raise_fault` on an internal fault, and :meth:`complete` when a timed
    reaction (fault reaction, quick-stop ramp for options 0..4, self-test) has finished.

    Args:
        quick_stop_option: 0x605A option code 0..8.
        state: Initial state (default: NOT READY TO SWITCH ON, as after power-on).

    Raises:
        ValueError: ``quick_stop_option`` outside 0..8.
    """

    __slots__ = ("state", "controlword", "quick_stop_option")

    def __init__(self, quick_stop_option: int = 6, state: Cia402State = S.NOT_READY_TO_SWITCH_ON) -> None:
        if quick_stop_option not in QUICK_STOP_OPTIONS:
            raise ValueError(f"0x605A quick stop option must be 0..8, got {quick_stop_option}")
        self.quick_stop_option = quick_stop_option
        self.state = state
        self.controlword = 0

    def on_controlword(self, controlword: int) -> Cia402State:
        """Apply a received controlword; return the new state."""
        command = decode_command(controlword, self.controlword)
        self.controlword = controlword & 0xFFFF
        self.state = slave_next_state(self.state, command, self.quick_stop_option)
        return self.state

    def raise_fault(self) -> Cia402State:
        """An internal fault: any state -> FAULT REACTION ACTIVE (transition 13).

        A drive already in FAULT stays there.
        """
        if self.state is not S.FAULT:
            self.state = S.FAULT_REACTION_ACTIVE
        return self.state

    def complete(self) -> Cia402State:
        """The present timed activity is over: take the automatic transition, if any.

        QUICK STOP ACTIVE moves on only for options 0..4 (options 5..8 stay, power on).
        """
        if self.state is S.QUICK_STOP_ACTIVE and self.quick_stop_option in QUICK_STOP_STAYS:
            return self.state
        self.state = SLAVE_AUTOMATIC.get(self.state, self.state)
        return self.state

    @property
    def power_stage_on(self) -> bool:
        """True when the drive applies torque (OPERATION ENABLED, QUICK STOP / FAULT REACTION)."""
        return self.state in _POWER_ON

    def statusword(self, **flags: bool) -> int:
        """Statusword for the present state (flags as :func:`encode_statusword`)."""
        return encode_statusword(self.state, **flags)


_POWER_ON = frozenset((S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE))

# --------------------------------------------------------------------------------------------
# Master side
# --------------------------------------------------------------------------------------------
_DV = CONTROLWORD[Command.DISABLE_VOLTAGE]
_SD = CONTROLWORD[Command.SHUTDOWN]
_SO = CONTROLWORD[Command.SWITCH_ON]
_EO = CONTROLWORD[Command.ENABLE_OPERATION]
_QS = CONTROLWORD[Command.QUICK_STOP]

MASTER_TARGETS: Final = (
    S.SWITCH_ON_DISABLED,
    S.READY_TO_SWITCH_ON,
    S.SWITCHED_ON,
    S.OPERATION_ENABLED,
    S.QUICK_STOP_ACTIVE,
)
"""States a master can ask for (FAULT is left by :data:`CONTROLWORD` [FAULT_RESET] only)."""

MASTER_TABLE: Final[dict[tuple[Cia402State, Cia402State], int]] = {
    # --- toward OPERATION ENABLED: one step per cycle, never skipping a state -------------
    (S.NOT_READY_TO_SWITCH_ON, S.OPERATION_ENABLED): _DV,  # wait for 1 (automatic)
    (S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED): _SD,  # 2
    (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED): _SO,  # 3
    (S.SWITCHED_ON, S.OPERATION_ENABLED): _EO,  # 4
    (S.OPERATION_ENABLED, S.OPERATION_ENABLED): _EO,  # hold
    (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED): _EO,  # 16 (power stays on: the arm is held)
    (S.FAULT_REACTION_ACTIVE, S.OPERATION_ENABLED): _DV,  # wait for 14; reset is explicit
    (S.FAULT, S.OPERATION_ENABLED): _DV,  # needs an explicit fault reset first
    # --- toward SWITCHED ON ---------------------------------------------------------------
    (S.NOT_READY_TO_SWITCH_ON, S.SWITCHED_ON): _DV,
    (S.SWITCH_ON_DISABLED, S.SWITCHED_ON): _SD,  # 2
    (S.READY_TO_SWITCH_ON, S.SWITCHED_ON): _SO,  # 3
    (S.SWITCHED_ON, S.SWITCHED_ON): _SO,  # hold
    (S.OPERATION_ENABLED, S.SWITCHED_ON): _SO,  # 5
    (S.QUICK_STOP_ACTIVE, S.SWITCHED_ON): _DV,  # 12, then up again
    (S.FAULT_REACTION_ACTIVE, S.SWITCHED_ON): _DV,
    (S.FAULT, S.SWITCHED_ON): _DV,
    # --- toward READY TO SWITCH ON --------------------------------------------------------
    (S.NOT_READY_TO_SWITCH_ON, S.READY_TO_SWITCH_ON): _DV,
    (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON): _SD,  # 2
    (S.READY_TO_SWITCH_ON, S.READY_TO_SWITCH_ON): _SD,  # hold
    (S.SWITCHED_ON, S.READY_TO_SWITCH_ON): _SD,  # 6
    (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON): _SD,  # 8
    (S.QUICK_STOP_ACTIVE, S.READY_TO_SWITCH_ON): _DV,  # 12, then up again
    (S.FAULT_REACTION_ACTIVE, S.READY_TO_SWITCH_ON): _DV,
    (S.FAULT, S.READY_TO_SWITCH_ON): _DV,
    # --- toward SWITCH ON DISABLED (power stage off) --------------------------------------
    (S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED): _DV,
    (S.SWITCH_ON_DISABLED, S.SWITCH_ON_DISABLED): _DV,  # hold
    (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED): _DV,  # 7
    (S.SWITCHED_ON, S.SWITCH_ON_DISABLED): _DV,  # 10
    (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED): _DV,  # 9
    (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED): _DV,  # 12
    (S.FAULT_REACTION_ACTIVE, S.SWITCH_ON_DISABLED): _DV,
    (S.FAULT, S.SWITCH_ON_DISABLED): _DV,
    # --- toward QUICK STOP ACTIVE ---------------------------------------------------------
    (S.NOT_READY_TO_SWITCH_ON, S.QUICK_STOP_ACTIVE): _DV,
    (S.SWITCH_ON_DISABLED, S.QUICK_STOP_ACTIVE): _QS,  # no effect (stays)
    (S.READY_TO_SWITCH_ON, S.QUICK_STOP_ACTIVE): _QS,  # 7
    (S.SWITCHED_ON, S.QUICK_STOP_ACTIVE): _QS,  # 10
    (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE): _QS,  # 11
    (S.QUICK_STOP_ACTIVE, S.QUICK_STOP_ACTIVE): _QS,  # hold
    (S.FAULT_REACTION_ACTIVE, S.QUICK_STOP_ACTIVE): _DV,
    (S.FAULT, S.QUICK_STOP_ACTIVE): _DV,
}
"""(present state, wanted state) -> controlword to send this cycle.

Design choices: the walk to OPERATION ENABLED takes every step (2, 3, 4) rather than the
merged "switch on + enable operation" so that any CiA 402 drive follows it; leaving FAULT
needs an explicit fault reset (the supervisor decides, :func:`master_controlword` never
resets by itself); from QUICK STOP ACTIVE an enable request uses transition 16, which keeps
the power stage on, so an arm held by the quick stop is never dropped on the way back.
"""


def master_controlword(state: Cia402State | None, target: Cia402State) -> int:
    """Next controlword from ``state`` toward ``target``.

    Args:
        state: State decoded from the last statusword; None (invalid or none yet) gives
            "disable voltage", the safe default.
        target: One of :data:`MASTER_TARGETS`.

    Raises:
        ValueError: ``target`` is not a master target.
    """
    if target not in _TARGET_SET:
        raise ValueError(f"{target} is not a state a master can ask for")
    if state is None:
        return _DV
    return MASTER_TABLE[(state, target)]


_TARGET_SET = frozenset(MASTER_TARGETS)

PHASE_BY_STATE: Final[dict[Cia402State, DrivePhase]] = {
    S.NOT_READY_TO_SWITCH_ON: DrivePhase.DISABLED,
    S.SWITCH_ON_DISABLED: DrivePhase.DISABLED,
    S.READY_TO_SWITCH_ON: DrivePhase.DISABLED,
    S.SWITCHED_ON: DrivePhase.DISABLED,
    S.OPERATION_ENABLED: DrivePhase.ENABLED,
    S.QUICK_STOP_ACTIVE: DrivePhase.QUICK_STOP,
    S.FAULT_REACTION_ACTIVE: DrivePhase.FAULT,
    S.FAULT: DrivePhase.FAULT,
}
"""Vendor-neutral phase per state (the driver reports ENABLING while walking up)."""
