"""The simulated drive's hardware e-stop: safe torque off (STO) and a digital input.

The lab's e-stop button is wired to the EPOS4's STO inputs (the drive's own safety function:
the power stage cannot produce torque while they are de-energised) and, as a second contact,
to a digital input the master can read. Modelled:

- **Category 0** (:meth:`EstopDevice.press_estop` with ``category=0``): STO at once: the power
  stage is off immediately (an unsupported arm falls; a fitted holding brake engages after its
  fall time), EMCY 0x8A88 "STO error", CiA 402 FAULT.
- **Category 1** (``category=1``): the drive's quick stop first (0x605A, its ramp 0x6085), then
  STO after ``delay_s`` of simulated time, as a safety relay with a delayed output does it.
- While pressed, the STO inputs read de-energised (0x3202:01 "STO input states" = 0; 0x03 both
  channels energised) and the e-stop contact on digital input 1 reads 1 (0x60FD bit 16, the
  manufacturer-specific range; 0x3141:01 bit 0). A fault reset is refused (the drive stays in
  FAULT) until the button is released: nothing can enable the drive while it is pressed.

:class:`EstopDevice` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of.
"""

from __future__ import annotations

import math
from typing import Final

from drivers.sim import faults as F

STO_INPUTS_ENERGISED: Final = 0x03
"""0x3202:01 with both STO channels energised (STO not active)."""
ESTOP_INPUT_BIT: Final = 1 << 16
"""0x60FD bit of the e-stop contact (digital input 1, manufacturer-specific range)."""


class EstopDevice:
    """STO and the e-stop contact (a part of ``SimDrive``)."""

    def _reset_estop(self) -> None:
        """Power-up: the button's state survives a reboot (it is hardware); the latch does not."""
        if not hasattr(self, "_estop_pressed"):
            self._estop_pressed = False

    @property
    def estop_pressed(self) -> bool:
        """The hardware e-stop is pressed (STO inputs de-energised, or about to be)."""
        return self._estop_pressed

    def press_estop(self, category: int = 0, delay_s: float = 0.5) -> None:
        """Press the e-stop: category 0 (STO now) or 1 (quick stop, STO after ``delay_s``)."""
        if category not in (0, 1):
            raise ValueError(f"stop category {category} (0 or 1)")
        self._estop_pressed = True
        if category == 0:
            self.faults.inject(F.FAULT_STO)
            if self._lockstep:  # no physics step may come before the next SYNC: at once, as STO is
                self.faults.pending_fault = 0
                self._raise_fault(F.FAULT_STO, immediate=True)
        else:
            if self._sm.power_stage_on:
                self._on_controlword(0x0002)  # the drive's own quick stop
            self.faults.sto_at_sim_s = self.plant.t_s + delay_s

    def release_estop(self) -> None:
        """Release the button: the STO inputs are energised again; the FAULT stays until reset."""
        self._estop_pressed = False
        self.faults.sto_at_sim_s = math.inf

    def _estop_blocks_reset(self) -> bool:
        """A fault reset is refused while the button is pressed."""
        return self._estop_pressed

    def _sto_input_states(self) -> int:
        return 0 if self._estop_pressed else STO_INPUTS_ENERGISED

    def _digital_inputs(self) -> int:
        return ESTOP_INPUT_BIT if self._estop_pressed else 0


__all__ = ["ESTOP_INPUT_BIT", "STO_INPUTS_ENERGISED", "EstopDevice"]
