"""The simulated drive's physics: the current loop, the stop ramps, the holding brake, the plant.

- **CST** (mode 10): torque = target 0x6071 + offset 0x60B2 (per-mille of 0x6076), converted to
  motor current with the drive's own torque constant and clamped at the output current limit;
  the plant (:class:`hil.core.plant.ElbowPlant`) gets the actual k_t x current. Halt (controlword
  bit 8) commands zero torque.
- **Stop ramps** (quick stop 0x605A, fault reaction 0x605E): coast, slow-down ramp 0x6084,
  quick-stop ramp 0x6085 or at the current limit, tracked by a velocity PI loop tuned to the
  true plant inertia (25 Hz), bumpless from the torque being applied.
- **Holding brake**: engaged whenever the power stage is off, or while the master sets it
  (0x60FE:01 bit 0, CiA 402 "set brake": the start-up brake test), it grips after the fall time
  0x3158:02, then acts as a friction torque of up to its holding torque at the joint:
  ``holding_brake_torque_nm``, or less when it is weak or failed (0x5F00:0A,
  ``sim.faults.brake_holding_torque_nm``).
- **Patient**: the simulated patient's torque (:mod:`.patient`: voluntary, spasticity, spasm,
  tremor, the wall and the torque injected by 0x5F00:07) is applied to the joint every step
  beside the motor's; the brake holds against both. A passive patient adds exactly 0.0.
- **Time**: in real time the physics advances on absolute deadlines of the monotonic clock,
  catching up by up to :data:`MAX_CATCH_UP_STEPS` steps (the rest counted as late).

:class:`DrivePhysics` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of; it
owns ``plant``, the applied current, the internal-limit flag, the stop-ramp state and the brake
timer, and reads the drive parameters cached by :mod:`.od`.
"""

from __future__ import annotations

import math
from typing import Final

from drivers.cia402.codec import NmtState
from drivers.cia402.statemachine import Cia402State
from drivers.sim import faults as F

MAX_CATCH_UP_STEPS: Final = 20
STOP_PI_BANDWIDTH_HZ: Final = 25.0
STOP_PI_INTEGRAL_HZ: Final = 2.0
STANDSTILL_RAD_S: Final = 0.01
STANDSTILL_HOLD_S: Final = 0.02


class DrivePhysics:
    """Current loop, stop ramps, holding brake and plant stepping (a part of ``SimDrive``)."""

    def _catch_up_physics(self, now: float) -> None:
        """Real time: run the physics steps due by ``now`` (at most MAX_CATCH_UP_STEPS)."""
        steps = 0
        while now >= self._next_step_s:
            if steps >= MAX_CATCH_UP_STEPS:
                lag = int((now - self._next_step_s) / self._period_s) + 1
                self.counters.late_steps += lag
                self._next_step_s += lag * self._period_s
                break
            self._physics_step(now)
            self._next_step_s += self._period_s
            steps += 1
        if steps > 1:
            self.counters.late_steps += steps - 1

    def _physics_step(self, now: float) -> None:
        dt = self._period_s
        plant = self.plant
        faults = self.faults
        faults.on_sim_time(plant.t_s, now)
        if faults.pending_fault:
            code, faults.pending_fault = faults.pending_fault, 0
            self._raise_fault(code, immediate=code in (F.FAULT_OVERCURRENT, F.FAULT_ENCODER))
        state = self._sm.state
        limit = self._current_limit_a
        if state is Cia402State.OPERATION_ENABLED:
            demand = self._operation_current(dt, limit)
        elif self._stop_ramp_active and state in (
            Cia402State.QUICK_STOP_ACTIVE,
            Cia402State.FAULT_REACTION_ACTIVE,
        ):
            demand = self._stop_current(dt, limit)
        else:
            demand = 0.0
        if demand > limit:
            current, self._internal_limit = limit, True
        elif demand < -limit:
            current, self._internal_limit = -limit, True
        else:
            current, self._internal_limit = demand, False
        self._current_demand_a = demand
        self._current_a = current
        motor_nm = plant.robot.k_t_nm_per_a * current
        patient_nm = self.patient.step(plant.t_s, plant.theta_rad, plant.dtheta_rad_s)
        if self._brake_nm > 0.0 and (self._brake_set or not self._sm.power_stage_on):
            self._brake_off_s += dt
            if self._brake_off_s >= self._brake_fall_s:
                motor_nm += self._brake_torque(motor_nm + patient_nm, dt)
        else:
            self._brake_off_s = 0.0
        plant.step(motor_nm, dt, patient_nm)
        if (
            self._tpdos
            and self._nmt is NmtState.OPERATIONAL
            and any(t.trans_type >= 254 for t in self._tpdos)
        ):
            self._refresh_sample()
            self._send_event_tpdos(now)

    def _begin_stop(self, option: int, *, quick_stop: bool) -> None:
        """Start a stop ramp: quick stop (0x605A option) or fault reaction (0x605E option)."""
        if quick_stop:
            kind = {0: 0, 1: 1, 2: 2, 3: 3, 4: 3, 5: 1, 6: 2, 7: 3, 8: 3}.get(option, 2)
        else:
            kind = {0: 0, 1: 1, 2: 2, 3: 3, 4: 3}.get(option, 2)
        if kind == 0:
            self._stop_ramp_active = False
            self._sm.complete()  # coast: power off at once
            return
        self._stop_decel = {1: self._slow_down_decel, 2: self._quick_stop_decel, 3: math.inf}[kind]
        self._stop_v_ref = self.plant.dtheta_rad_s
        # bumpless: the velocity PI takes over from the torque being applied, so the load it was
        # holding (gravity) does not make the arm sag while the integral builds up (15 mrad here)
        kt_joint = self._kt_motor * self.config.gear_ratio
        torque_limit = self._current_limit_a * kt_joint
        self._stop_integral = min(max(self._current_a * kt_joint, -torque_limit), torque_limit)
        self._standstill_s = 0.0
        self._stop_ramp_active = True

    def _stop_current(self, dt: float, limit: float) -> float:
        """Velocity PI tracking the stop ramp to standstill; returns the current demand (A)."""
        plant = self.plant
        v = plant.dtheta_rad_s
        step = self._stop_decel * dt
        if abs(self._stop_v_ref) <= step:
            self._stop_v_ref = 0.0
        else:
            self._stop_v_ref -= step if self._stop_v_ref > 0 else -step
        err = self._stop_v_ref - v
        kt_joint = self._kt_motor * self.config.gear_ratio
        torque_limit = limit * kt_joint
        self._stop_integral += self._stop_ki * err * dt
        if self._stop_integral > torque_limit:
            self._stop_integral = torque_limit
        elif self._stop_integral < -torque_limit:
            self._stop_integral = -torque_limit
        torque = self._stop_kp * err + self._stop_integral
        if self._stop_v_ref == 0.0 and abs(v) < STANDSTILL_RAD_S:
            self._standstill_s += dt
            if self._standstill_s >= STANDSTILL_HOLD_S:
                state = self._sm.state
                if state is Cia402State.FAULT_REACTION_ACTIVE or (
                    state is Cia402State.QUICK_STOP_ACTIVE and self._quick_stop_option not in (5, 6, 7, 8)
                ):
                    self._stop_ramp_active = False
                    self._sm.complete()
                    return 0.0
        else:
            self._standstill_s = 0.0
        return torque / kt_joint

    def _brake_torque(self, motor_nm: float, dt: float) -> float:
        """The closed holding brake's torque at the joint (Nm): a friction of up to its rating.

        ``motor_nm`` is every torque on the joint but gravity and the brake's (motor + patient).

        If the brake can stop the joint within this step (and hold it against the load), the
        joint is locked: its velocity is zeroed and the brake cancels the load exactly, so the
        plant's own stiction keeps it still. Otherwise the brake slips at its full torque.
        """
        plant = self.plant
        v = plant.dtheta_rad_s
        load = motor_nm - plant.gravity_torque_nm(plant.theta_rad)
        need = -plant.j_total_kgm2 * v / dt - load
        cap = self.brake_grip_nm
        if -cap <= need <= cap:
            plant.dtheta_rad_s = 0.0
            return -load
        return cap if need > 0.0 else -cap

    @property
    def brake_engaged(self) -> bool:
        """A holding brake is fitted and engaged (power stage off, or set by 0x60FE:01 bit 0;
        0x3158:03), whether or not it grips."""
        return self._brake_nm > 0.0 and (self._brake_set or not self._sm.power_stage_on)

    @property
    def brake_grip_nm(self) -> float:
        """The fitted brake's true holding torque now (Nm at the joint; 0x5F00:0A): its rating,
        less when weak, 0 when failed (or none fitted)."""
        grip = self.faults.brake_grip_nm
        return self._brake_nm if grip is None else min(grip, self._brake_nm)
