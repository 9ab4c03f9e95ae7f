"""The start-up brake test: the motor pushes against the closed holding brake; it must not slip.

Run by :class:`drivers.cia402.driver.Cia402Drive` during its SDO start-up, after the position
reference and before the read-back, when the service asked for it
(:meth:`~drivers.cia402.driver.Cia402Drive.set_brake_test`: ``safety.holding_brake`` and
``safety.brake_test``). Over SDO, blocking, as homing is:

1. the brake is closed while the power stage is off, and held closed through the enable by
   0x60FE:01 bit 0 (CiA 402 "set brake"); its fall time 0x3158:02 is waited out;
2. the drive is enabled in CST with a zero target torque;
3. the target torque 0x6071 ramps up to ``hold_nm + gravity_nm x cos(theta0)`` in the lifting
   (+) direction over ``ramp_s``, then stays there ``duration_s``. The load on the brake is that
   torque less the arm's gravity (which the model's ``gravity_nm x cos(theta0)`` cancels): the
   brake holds ``hold_nm`` net. Lifting, because an arm at rest at start-up lies on its lower end
   stop or support, which would take a downward test torque and pass a brake that grips nothing;
4. the position 0x6064 is read at every step; moving more than ``max_motion_rad`` from where it
   started ends the test at once (it failed), and the torque actual 0x6077 must reach 90 % of
   the target on the plateau (else the drive could not apply the test torque: not tested);
5. whatever happened: target 0, power stage off (shutdown, disable voltage), 0x60FE:01 = 0
   (the drive's own brake control: closed while the power stage is off), the current limit back.

The test torque exceeds the exercise's current clamp (the brake must hold more than the arm
weighs): the output current limit is raised for the test to what it needs (at most
``max_current_a``, the service's ``safety.max_current_a``) and written back afterwards, so the
read-back that follows compares the exercise's value.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

from drivers.cia402 import codec as c
from drivers.cia402 import startup as su
from drivers.cia402.profiles import MotorData
from hil.errors import InitializationError

log = logging.getLogger("drivers.cia402.driver")

SET_BRAKE_BIT = 0x1
"""0x60FE:01 bit 0, CiA 402 "set brake"."""
TORQUE_REACHED_FRACTION = 0.9
"""On the plateau the drive's torque actual must reach this fraction of the target."""
STEP_S = 0.002
"""Time between two position reads (s): one step of the test (lockstep: two SYNCs)."""


@dataclass(frozen=True)
class BrakeTestPlan:
    """What the brake must hold and how (all at the joint, SI).

    Attributes:
        hold_nm: Net torque the closed brake must hold (Nm): the service's factor x the heaviest
            expected gravity torque (docs/commissioning-homing.md).
        gravity_nm: The model's gravity amplitude (robot + patient prior, Nm): the motor adds
            ``gravity_nm x cos(theta0)`` to lift the arm's own weight off the brake's load.
        duration_s: How long the full torque is held (s).
        max_motion_rad: Motion from the start that fails the test (rad).
        ramp_s: The torque's ramp up (s): a brake that slips starts to move slowly.
        max_current_a: The highest output current limit the test may set (A).
    """

    hold_nm: float
    gravity_nm: float
    duration_s: float = 0.5
    max_motion_rad: float = 0.005
    ramp_s: float = 0.2
    max_current_a: float = 8.0


@dataclass
class BrakeTestResult:
    """What the test measured. ``passed`` None: it could not be run (``text`` says why)."""

    passed: bool | None
    motion_rad: float = 0.0
    max_motion_rad: float = 0.0
    hold_nm: float = 0.0
    motor_nm: float = 0.0
    text: str = ""


def supported(sdo: su.SdoSession) -> bool:
    """The dictionary has 0x60FE:01 (digital outputs), which holds the brake closed."""
    return sdo.has(0x60FE, 1)


def _set_current_limit(sdo: su.SdoSession, motor_data: Any, data: su.DriveData, amps: float) -> None:
    if motor_data is MotorData.EPOS4:
        sdo.write(0x3001, 2, "I", round(amps * 1000), "output current limit (brake test)")
    elif sdo.has(0x6073) and data.rated_current_a:
        pm = su.current_limit_permille(sdo.node_id, amps, data.rated_current_a)
        sdo.write(0x6073, 0, "H", pm, "max current (brake test)")
    else:
        raise InitializationError(f"node {sdo.node_id}: no current limit object to set for the brake test")


def run_brake_test(
    sdo: su.SdoSession,
    plan: BrakeTestPlan,
    scale: c.UnitScale,
    motor_data: Any,
    data: su.DriveData,
    current_limit_a: float | None,
    pump: Any,
) -> BrakeTestResult:
    """The test (module docstring); ``pump(n)`` advances ``n`` steps of :data:`STEP_S`.

    Raises:
        InitializationError: An SDO transfer failed, or the drive does not enable.
    """
    from drivers.cia402 import statemachine as sm

    n = sdo.node_id
    kt = data.kt_motor_nm_per_a
    theta0 = scale.counts_to_rad(sdo.read(0x6064, 0, "position actual (brake test)", signed=True))
    target_nm = plan.hold_nm + plan.gravity_nm * math.cos(theta0)
    res = BrakeTestResult(None, max_motion_rad=plan.max_motion_rad, hold_nm=plan.hold_nm, motor_nm=target_nm)
    need_a = abs(target_nm) / (kt * abs(scale.gear_ratio)) * 1.05 if kt else None
    raised = False
    if need_a is not None and current_limit_a is not None and need_a > current_limit_a:
        if need_a > plan.max_current_a:
            res.text = (
                f"not tested: the test torque {target_nm:.2f} Nm needs {need_a:.2f} A, above "
                f"safety.max_current_a {plan.max_current_a:g} A"
            )
            return res
        _set_current_limit(sdo, motor_data, data, need_a)
        raised = True
    fall_s = sdo.read(0x3158, 2, "holding brake fall time") * 1e-3 if sdo.has(0x3158, 2) else 0.05
    try:
        sdo.write(0x6071, 0, "h", 0, "target torque = 0 (brake test)")
        sdo.write(0x60FE, 1, "I", SET_BRAKE_BIT, "digital outputs: set brake (brake test)")
        pump(max(1, math.ceil(fall_s / STEP_S)))
        if sm.decode_statusword(sdo.read(0x6041, 0, "statusword")) is sm.Cia402State.FAULT:
            su._walk(sdo, 0x0080, "fault reset")
        su._walk(sdo, su.CW_SHUTDOWN, "shutdown")
        su._walk(sdo, su.CW_SWITCH_ON, "switch on")
        sw = su._walk(sdo, su.CW_ENABLE_OPERATION, "enable operation (brake test)")
        deadline = time.monotonic() + 1.0
        while sm.decode_statusword(sw) is not sm.Cia402State.OPERATION_ENABLED:
            if time.monotonic() > deadline:
                raise InitializationError(f"node {n}: brake test: the drive does not enable (0x{sw:04X})")
            pump(1)
            sw = sdo.read(0x6041, 0, "statusword")
        log.warning(
            "node %d: brake test: %.2f Nm against the closed brake (it must hold %.2f Nm net)",
            n,
            target_nm,
            plan.hold_nm,
        )
        steps = math.ceil((plan.ramp_s + plan.duration_s) / STEP_S)
        ramp_steps = max(1, math.ceil(plan.ramp_s / STEP_S))
        worst = 0.0
        reached = math.inf
        for k in range(1, steps + 1):
            tq = target_nm * min(1.0, k / ramp_steps)
            sdo.write(0x6071, 0, "h", scale.torque_nm_to_permille(tq), "target torque (brake test)")
            pump(1)
            theta = scale.counts_to_rad(sdo.read(0x6064, 0, "position actual (brake test)", signed=True))
            worst = max(worst, abs(theta - theta0))
            if worst > plan.max_motion_rad:
                res.passed = False
                break
            if k > ramp_steps and k % 10 == 0:
                actual = scale.permille_to_nm(sdo.read(0x6077, 0, "torque actual (brake test)", signed=True))
                reached = min(reached, actual / target_nm if target_nm else 1.0)
        res.motion_rad = worst
        if res.passed is None:
            if reached < TORQUE_REACHED_FRACTION:
                res.text = (
                    f"not tested: the drive applied only {reached * 100:.0f} % of the test torque "
                    f"{target_nm:.2f} Nm (its current limit?)"
                )
            else:
                res.passed = True
    finally:
        try:
            sdo.write(0x6071, 0, "h", 0, "target torque = 0 (after the brake test)")
            sdo.write(0x6040, 0, "H", su.CW_SHUTDOWN, "controlword 0x0006 (after the brake test)")
            sdo.write(0x6040, 0, "H", 0x0000, "controlword 0x0000 (after the brake test)")
            sdo.write(0x60FE, 1, "I", 0, "digital outputs: brake by the drive (after the brake test)")
            if raised:
                assert current_limit_a is not None
                _set_current_limit(sdo, motor_data, data, current_limit_a)
        except InitializationError as err:
            log.error("node %d: ending the brake test failed: %s", n, err)
            raise
    if res.passed is True:
        res.text = (
            f"brake test passed: {res.motion_rad * 1e3:.2f} mrad under {plan.hold_nm:.2f} Nm held for "
            f"{plan.duration_s:g} s (limit {plan.max_motion_rad * 1e3:.1f} mrad)"
        )
    elif res.passed is False:
        res.text = (
            f"brake test FAILED: the arm moved {res.motion_rad * 1e3:.2f} mrad (limit "
            f"{plan.max_motion_rad * 1e3:.1f} mrad) against the closed brake at {plan.hold_nm:.2f} Nm "
            "net: the brake is weak or failed; have it serviced"
        )
    (log.info if res.passed else log.error)("node %d: %s", n, res.text)
    return res


__all__ = ["BrakeTestPlan", "BrakeTestResult", "run_brake_test", "supported"]
