"""The simulated drive's position reference: an incremental encoder, and CiA 402 homing (mode 6).

**The encoder.** The lab's EPOS4 counts an incremental encoder (MILE, 0x3000:05): the counter
starts wherever the arm is when the drive powers up, so the position it reports (0x6064) is
only meaningful after homing. Modelled: at power-up the count origin sits at the true angle
``sim.encoder_offset_rad`` (the drive reports ``true - offset``; 0 is a power-up that happens to
coincide with the joint's zero), and the reference is *not* attained. An NMT reset node reboots
the drive: the counter restarts at 0 at the present true angle and the reference is lost again.
A reset communication keeps both (the application is not reset). With ``sim.absolute_encoder:
true`` the drive reports the true angle at all times and is referenced from power-up.

**Homing** (CiA 402 mode 6, as the shipped EPOS4 DCF offers it; there is no 0x607C home offset
in that dictionary, the EPOS4's objects are 0x30B0 "Home position" and 0x30B1 "Home offset move
distance"):

- 0x6098 homing method: the DCF's 0x60E3 lists 37, 34, 33, 27, 23, 18, 17, 11, 7, 2, 1, -1..-4.
  Modelled (anything else is refused with abort 0x06090030, a simulator limit):

  * -4 "current threshold, negative speed": move at 0x6099:01 (speed for switch search) in
    the negative direction, accelerating at 0x609A, until the motor current pushes against the
    motion by at least 0x30B2 (current threshold, mA): the arm is at its lower end stop;
  * -3 the same in the positive direction (the upper end stop);
  * 37 "actual position": the present position becomes the home position at once (the arm was
    placed at a known angle by hand).

  After the end stop is found, the drive moves 0x30B1 (home offset move distance, increments)
  away from it at 0x6099:02 (speed for zero search), then sets the position counter so that it
  reads 0x30B0 (home position, increments) and holds the arm at standstill.
- Controlword bit 4 (homing operation start): a rising edge in OPERATION ENABLED with 0x6061 = 6
  starts homing; bit 4 falling, halt (bit 8), leaving OPERATION ENABLED or another mode interrupt it.
- Statusword in mode 6 (CiA 402 table): bit 13 homing error, bit 12 homing attained, bit 10
  target reached: in progress 0/0/0, interrupted or not started 0/0/1, attained and holding
  0/1/1. The reference (bit 12) is kept while the drive stays powered, whatever the master does.
- Motion is a velocity PI loop on the true plant (the stop ramps' gains, :mod:`.physics`),
  limited at the output current limit 0x3001:02.

:class:`HomingDevice` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of; it
owns the count origin ``_pos_offset_rad``, ``_homed`` and the homing run's state.
"""

from __future__ import annotations

from typing import Final

MODE_HOMING: Final = 6
HOMING_METHODS_MODELLED: Final = frozenset((-4, -3, 37))
"""0x6098 methods the simulator implements (a subset of the DCF's 0x60E3 list)."""

CW_HOMING_START: Final = 0x0010
CW_HALT: Final = 0x0100
SW_TARGET_REACHED: Final = 0x0400
SW_HOMING_ATTAINED: Final = 0x1000
SW_HOMING_ERROR: Final = 0x2000

_IDLE, _SEARCH, _MOVE_AWAY, _HOLD = 0, 1, 2, 3


class HomingDevice:
    """Incremental-encoder origin and CiA 402 homing (a part of ``SimDrive``)."""

    def _reset_position_reference(self, power_up: bool) -> None:
        """Power-up: origin at ``encoder_offset_rad``; reboot: at the present angle. Not referenced."""
        cfg = self.config
        if cfg.absolute_encoder:
            self._pos_offset_rad = 0.0
            self._homed = True
        else:
            self._pos_offset_rad = cfg.encoder_offset_rad if power_up else self.plant.theta_rad
            self._homed = False
        self._reset_homing_run()

    def _reset_homing_run(self) -> None:
        self._homing_phase = _IDLE
        self._homing_error = False
        self._homing_v_ref = 0.0
        self._homing_integral = 0.0
        self._homing_hit_rad = 0.0

    @property
    def position_referenced(self) -> bool:
        """The drive's position counter is referenced (homing attained, or an absolute encoder)."""
        return self._homed

    @property
    def reported_angle_rad(self) -> float:
        """The joint angle the drive reports (true angle minus the count origin), rad."""
        return self.plant.theta_rad - self._pos_offset_rad

    def _homing_on_controlword(self, before: int, after: int) -> None:
        """Bit 4 edges and halt start or interrupt homing (mode 6, OPERATION ENABLED)."""
        from drivers.cia402.statemachine import Cia402State

        enabled = self._sm.state is Cia402State.OPERATION_ENABLED
        if self._mode != MODE_HOMING or not enabled:
            self._interrupt_homing()
            return
        rising = after & CW_HOMING_START and not before & CW_HOMING_START
        if rising and not after & CW_HALT:
            self._start_homing()
        elif not after & CW_HOMING_START or after & CW_HALT:
            self._interrupt_homing()

    def _interrupt_homing(self) -> None:
        if self._homing_phase in (_SEARCH, _MOVE_AWAY):
            self._homing_phase = _IDLE

    def _start_homing(self) -> None:
        method = self._od_int(0x6098, 0)
        self._homing_error = False
        self._homing_v_ref = self.plant.dtheta_rad_s
        kt_joint = self._kt_motor * self.config.gear_ratio
        self._homing_integral = self._current_a * kt_joint  # bumpless: from the present torque
        if method == 37:
            self._finish_homing()
        elif method in (-4, -3):
            self._homing_phase = _SEARCH
        else:  # refused at the write; a DCF value the simulator does not model
            self._homing_error = True
            self._homing_phase = _IDLE

    def _finish_homing(self) -> None:
        home_counts = self._od_int(0x30B0, 0)
        self._pos_offset_rad = self.plant.theta_rad - home_counts * self._scale.rad_per_count
        self._homed = True
        self._homing_phase = _HOLD
        self._homing_v_ref = 0.0

    def _homing_current(self, dt: float, limit_a: float) -> float:
        """The current demand (A) of mode 6 this step: search, move away, hold or nothing."""
        phase = self._homing_phase
        if phase == _IDLE:
            return 0.0
        scale = self._scale
        direction = -1.0 if self._od_int(0x6098, 0) == -4 else 1.0
        if phase == _SEARCH:
            target = direction * scale.velocity_to_rad_s(self._od_int(0x6099, 1))
        elif phase == _MOVE_AWAY:
            target = -direction * scale.velocity_to_rad_s(self._od_int(0x6099, 2))
        else:
            target = 0.0
        acc = max(scale.velocity_to_rad_s(self._od_int(0x609A, 0)), 1e-6)
        step = acc * dt
        dv = target - self._homing_v_ref
        self._homing_v_ref += step if dv > step else (-step if dv < -step else dv)
        kt_joint = self._kt_motor * self.config.gear_ratio
        torque_limit = limit_a * kt_joint
        err = self._homing_v_ref - self.plant.dtheta_rad_s
        self._homing_integral = min(
            max(self._homing_integral + self._stop_ki * err * dt, -torque_limit), torque_limit
        )
        current = (self._stop_kp * err + self._homing_integral) / kt_joint
        if phase == _SEARCH:
            threshold_a = self._od_int(0x30B2, 0) * 1e-3
            demand = min(max(current, -limit_a), limit_a)
            if demand * direction >= threshold_a:  # pushing against the motion: the end stop
                self._homing_hit_rad = self.plant.theta_rad
                self._homing_v_ref = 0.0
                self._homing_integral = 0.0
                if self._od_int(0x30B1, 0) == 0:
                    self._finish_homing()
                else:
                    self._homing_phase = _MOVE_AWAY
        elif phase == _MOVE_AWAY:
            away_rad = abs(self._od_int(0x30B1, 0)) * scale.rad_per_count
            if abs(self.plant.theta_rad - self._homing_hit_rad) >= away_rad:
                self._finish_homing()
        return current

    def _homing_statusword_bits(self) -> int:
        """Bits 10, 12, 13 of the statusword in mode 6."""
        if self._homing_error:
            return SW_HOMING_ERROR
        phase = self._homing_phase
        if phase in (_SEARCH, _MOVE_AWAY):
            return 0
        return SW_TARGET_REACHED | (SW_HOMING_ATTAINED if self._homed else 0)


__all__ = [
    "HOMING_METHODS_MODELLED",
    "MODE_HOMING",
    "SW_HOMING_ATTAINED",
    "SW_HOMING_ERROR",
    "SW_TARGET_REACHED",
    "HomingDevice",
]
