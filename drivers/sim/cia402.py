"""The simulated drive's CiA 402 device: power state machine, quick stop, faults, statusword.

The whole power state machine (:class:`drivers.cia402.statemachine.SlaveStateMachine`), the
controlword from RPDO or SDO, and the statusword bits (incl. 11 internal limit and 12 "drive
follows the command" in CST). Quick stop per 0x605A and fault reaction per 0x605E start a stop
ramp (:mod:`.physics`); overcurrent and encoder faults switch the power stage off at once, as
the EPOS4 does for device errors. Faults are pushed into the error history 0x1003 and sent as
EMCY. The 0x6007 reaction to a communication loss (1 fault, 2 disable voltage, 3 quick stop)
runs while the power stage is on.

:class:`Cia402Device` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of; it
owns the state machine ``_sm``, ``_controlword``, ``_mode``, the command values, the error
code/register and the encoder-fault latch.
"""

from __future__ import annotations

import logging
from typing import Final

from drivers.cia402.statemachine import Cia402State, SlaveStateMachine
from drivers.sim import faults as F
from drivers.sim.homing import MODE_HOMING

log = logging.getLogger(__name__)

MODE_CST: Final = 10
SUPPORTED_MODES: Final = frozenset((MODE_CST, MODE_HOMING))

SW_CST_FOLLOWS: Final = 0x1000  # statusword bit 12 in CST: drive follows the command value
FAULT_SOFTWARE_POSITION_LIMIT: Final = 0x8A82  # EPOS4 "software position limit error"


class Cia402Device:
    """The CiA 402 power state machine and its fault handling (a part of ``SimDrive``)."""

    def _reset_drive_state(self) -> None:
        self._sm = SlaveStateMachine(quick_stop_option=self._od_int(0x605A, 0))
        self._sm.complete()  # transition 1: self-test passed -> SWITCH ON DISABLED
        self._controlword = 0
        self._target_pm = 0
        self._offset_pm = 0
        self._mode = self._od_int(0x6060, 0)
        self._error_code = 0
        self._error_register = 0
        self._encoder_fault = False
        self._frozen_counts = 0
        self._current_a = 0.0
        self._current_demand_a = 0.0
        self._internal_limit = False
        self._stop_ramp_active = False
        self._stop_v_ref = 0.0
        self._stop_integral = 0.0
        self._stop_decel = 0.0
        self._standstill_s = 0.0
        self._brake_off_s = 0.0  # how long the brake has been closed (its fall time runs)
        self._brake_set = False  # 0x60FE:01 bit 0 "set brake": closed whatever the power stage
        self._reload_drive_params()

    def _on_controlword(self, controlword: int) -> None:
        before = self._sm.state
        if before is Cia402State.FAULT and self._estop_blocks_reset():
            self._controlword = controlword  # STO: no fault reset while the e-stop is pressed
            return
        cw_before, self._controlword = self._controlword, controlword
        after = self._sm.on_controlword(controlword)
        if after is not before:
            self._on_state_change(before, after)
        self._homing_on_controlword(cw_before, controlword)

    def _on_state_change(self, before: Cia402State, after: Cia402State) -> None:
        log.info("node %d CiA 402 %s -> %s", self.node_id, before.name, after.name)
        if before is Cia402State.FAULT and after is Cia402State.SWITCH_ON_DISABLED:
            self._error_code = 0
            self._error_register = 0
            self._encoder_fault = False
            self._emcy(0x0000, 0)
        if after is Cia402State.OPERATION_ENABLED:
            self._stop_ramp_active = False
        elif after is Cia402State.QUICK_STOP_ACTIVE:
            self._begin_stop(self._quick_stop_option, quick_stop=True)

    def _operation_current(self, dt: float, limit_a: float) -> float:
        """The current demand (A) in OPERATION ENABLED: CST (mode 10) target + offset, homing
        (mode 6, :mod:`.homing`); halt (controlword bit 8) or another mode: zero."""
        if self._mode == MODE_CST and self._beyond_position_limit():
            self._raise_fault(FAULT_SOFTWARE_POSITION_LIMIT, immediate=False)  # the fault reaction ramps
            return 0.0
        if self._mode == MODE_CST and not self._controlword & 0x0100:
            return (self._target_pm + self._offset_pm) * 1e-3 * self._rated_nm / self._kt_motor
        if self._mode == MODE_HOMING:
            return self._homing_current(dt, limit_a)
        return 0.0

    def _beyond_position_limit(self) -> bool:
        """0x607D software position limit (min < max: active) left, by the reported position.

        Modelled in CST once the position is referenced (homing attained or an absolute encoder):
        an EPOS4 "software position limit error" (0x8A82), then the fault reaction 0x605E.
        """
        lo, hi = self._position_limit_counts
        if lo >= hi or not self._homed:
            return False
        counts = self._scale.rad_to_counts(self.reported_angle_rad)
        return counts < lo or counts > hi

    def _raise_fault(self, code: int, *, immediate: bool) -> None:
        if self._sm.state is Cia402State.FAULT and self._error_code:
            return
        immediate = immediate or code == F.FAULT_STO  # safe torque off: the power stage at once
        register = F.ERROR_REGISTER_FOR.get(code, F.ERR_REG_GENERIC)
        self._error_code = code
        self._error_register |= register
        self._push_error_history(code)
        self._emcy(code, self._error_register)
        before = self._sm.state
        power_on = self._sm.power_stage_on
        self._sm.raise_fault()
        if code == F.FAULT_ENCODER:
            self._encoder_fault = True
            self._frozen_counts = self._scale.rad_to_counts(self.reported_angle_rad)
        log.warning("node %d fault 0x%04X (%s -> fault)", self.node_id, code, before.name)
        if immediate or not power_on:
            self._stop_ramp_active = False
            self._sm.complete()  # FAULT REACTION ACTIVE -> FAULT
        else:
            self._begin_stop(self._fault_reaction_option, quick_stop=False)

    def _push_error_history(self, code: int) -> None:
        count = self._od_int(0x1003, 0)
        depth = len(self.od[0x1003]) - 1
        for sub in range(min(count + 1, depth), 1, -1):
            self._store(0x1003, sub, self._od_int(0x1003, sub - 1))
        self._store(0x1003, 1, code)
        self._store(0x1003, 0, min(count + 1, depth))

    def _abort_connection_reaction(self, code: int) -> None:
        """0x6007 reaction to a communication loss, while the power stage is on."""
        if not self._sm.power_stage_on or self._sm.state is Cia402State.FAULT_REACTION_ACTIVE:
            return
        option = self._abort_option
        if option == 1:
            self._raise_fault(code, immediate=False)
        elif option == 2:
            self._on_controlword(0x0000)  # disable voltage
        elif option == 3:
            self._on_controlword(0x0002)  # quick stop

    def _statusword(self) -> int:
        sm = self._sm
        sw = sm.statusword(
            internal_limit=self._internal_limit and sm.state is Cia402State.OPERATION_ENABLED,
            warning=bool(self._error_register) and sm.state is not Cia402State.FAULT,
        )
        if sm.state is Cia402State.OPERATION_ENABLED and self._mode == MODE_CST:
            sw |= SW_CST_FOLLOWS
        elif self._mode == MODE_HOMING:
            sw |= self._homing_statusword_bits()
        return sw
