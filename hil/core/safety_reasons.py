"""The supervisor's reasons: why a transition happened or a request was refused.

A pure vocabulary (an enum of text templates) shared by the supervisor
(:mod:`hil.service.safety`, which re-exports it), its configuration
(:class:`hil.config.safety_limits.SafetyLimits.rom_refusal`) and whoever reports events.
"""

from __future__ import annotations

import enum


class Reason(enum.Enum):
    """Why a transition happened or a request was refused.

    The value is a text template formatted off the tick with ``value`` and ``limit``.
    """

    START = "supervisor started"
    START_REQUESTED = "exercise start requested"
    ENABLED = "drive enabled; holding {value:.4f} rad"
    EXERCISE_STARTED = "exercise started"
    PAUSED = "exercise paused"
    PRESENCE_LOST = (
        "the clinician's dashboard was not heard for {value:.2f} s (limit {limit:.2f} s, "
        "control.presence_timeout_s): the exercise stopped along its path; holding the arm"
    )
    INTERACTION_YIELD = (
        "the robot yielded: patient torque {value:.1f} Nm above the interaction limit {limit:.1f} Nm; "
        "holding the arm compliantly"
    )
    EXERCISE_DONE = "exercise finished ({value:.0f} repetitions)"
    EXERCISE_STOPPED = "exercise stopped"
    STOP_REQUESTED = "stop requested"
    STOP_TIMEOUT = "lowering did not finish within {limit:.1f} s; ramping out where the arm is"
    SHUTDOWN = "service shutting down"
    STOPPED = "stopped: command ramped out and drive disabled"
    FAULT_ACK = "fault acknowledged"
    ESTOP_SOCKET = "e-stop from the control socket"
    ESTOP_SIGNAL = "e-stop"
    # watchdogs / limits
    TPDO_TIMEOUT = "no TPDO from the drive for {value:.3f} s (limit {limit:.3f} s)"
    OVERRUN_STREAK = "{value:.0f} consecutive missed deadlines (limit {limit:.0f})"
    NON_FINITE_STATE = "non-finite measured state"
    NON_FINITE_COMMAND = "non-finite command"
    ESTIMATOR_DIVERGED = "the feed-forward estimator diverged"
    DRIVE_FAULT = "drive fault 0x{value:04X}; power stage off: {brake}"
    DRIVE_EMCY = "drive EMCY 0x{value:04X}"
    DRIVE_LOST_ENABLE = "drive left OPERATION ENABLED unexpectedly"
    BUS_ERROR = "CAN bus error"
    TICK_EXCEPTION = "internal error in the tick; zero command and the drive's quick stop hold the arm"
    DRIVE_REQUEST_FAILED = "a request to the drive failed; zero command and its quick stop hold the arm"
    ROM_EXCEEDED = "angle {value:.4f} rad outside the range of motion + margin (limit {limit:.4f} rad)"
    VELOCITY_EXCEEDED = "|velocity| {value:.3f} rad/s above the limit {limit:.3f} rad/s"
    CURRENT_EXCEEDED = "|current| {value:.3f} A above the fault limit {limit:.3f} A"
    TRACKING_ERROR = "|tracking error| {value:.4f} rad above the limit {limit:.4f} rad"
    ENABLE_TIMEOUT = "drive did not enable within {limit:.2f} s"
    DISABLE_TIMEOUT = "drive did not disable within {limit:.2f} s"
    # acknowledgement and recovery (hil/service/safety.py: ack_fault)
    FAULT_ACK_HOLD = "fault acknowledged; the drive holds the arm: resuming the hold at {value:.4f} rad"
    RESUMED = "drive back in OPERATION ENABLED; holding {value:.4f} rad"
    FAULT_ACK_NO_HOLD = (
        "fault acknowledged; the drive could not hold the arm (drive phase {phase}): "
        "fault reset, power stage off; NO holding brake is fitted (safety.holding_brake): "
        "nothing holds the arm"
    )
    FAULT_ACK_BRAKE = (
        "fault acknowledged; the drive's power stage is off (drive phase {phase}): fault reset; "
        "the holding brake holds the arm"
    )
    RECOVERING = "fault acknowledged; bringing the drive back (NMT start, fault reset)"
    RECOVERY_FAILED = (
        "recovery failed: no sample from the drive {value:.2f} s after the NMT start (limit {limit:.2f} s)"
    )
    RESUME_TIMEOUT = "the drive did not leave its quick stop within {limit:.2f} s (it still holds the arm)"
    # feedback and command health
    STALE_FEEDBACK = "no fresh sample for {value_ms:.1f} ms while powered (limit {limit_ms:.1f} ms)"
    FEEDBACK_LATE = "feedback {value_ms:.1f} ms behind the SYNCs (limit {limit_ms:.1f} ms)"
    FEEDBACK_LATE_SUSTAINED = (
        "feedback {value_ms:.1f} ms behind the SYNCs on every sample of a row "
        "(limit {limit_ms:.1f} ms, safety.latency_lag_s / latency_samples): late feedback"
    )
    OSCILLATION = "current command reversed {value:.0f} times within {limit:.2f} s (oscillation)"
    SATURATED = "current command at its limit for {value:.3f} s (limit {limit:.3f} s)"
    # plausibility at enable (hil/service/plausibility.py)
    IMPLAUSIBLE_SIGN = (
        "drive direction reversed against the robot model: hold-torque ratio {value:+.2f} "
        "(expected +{limit:.2f}..); quick stop, the drive holds the arm; fix drive.gear_ratio"
    )
    IMPLAUSIBLE_SCALE = (
        "drive scale does not match the robot model: hold-torque ratio {value:.2f} "
        "(bound {limit:.2f}); lowering to rest; check robot.k_t_nm_per_a and drive.gear_ratio"
    )
    IMPLAUSIBLE_MOTION = (
        "position and drive velocity disagree: ratio {value:.2f} (bound {limit:.2f}); "
        "lowering to rest; check drive.counts_per_motor_rev"
    )
    IMPLAUSIBLE_FOLLOW = (
        "the arm did not follow the plausibility test move: |error| {value:.4f} rad "
        "(limit {limit:.4f} rad); quick stop"
    )
    IMPLAUSIBLE_GRAVITY = (
        "gravity is uninformative at {value:.3f} rad (|cos| below {limit:.2f}); lower the arm before starting"
    )
    IMPLAUSIBLE_SATURATED = (
        "the hold before the plausibility check's verdict needs more than the exercise's "
        "current envelope for {value:.3f} s (limit {limit:.3f} s): drive scale does not match "
        "the robot model; lowering to rest; check robot.k_t_nm_per_a and drive.gear_ratio"
    )
    IMPLAUSIBLE_HISTORY = (
        "the patient's stored estimate gives the arm a gravity torque of {value:.3f} Nm (robot + "
        "m_H g r_H), more than 10 % from the {limit:.3f} Nm measured at enable: is it this "
        "patient's history? lowering to rest; end the session and start it with the right patient"
    )
    PLAUSIBLE = "plausibility at enable passed: hold-torque ratio {value:.2f}, motion ratio {limit:.2f}"
    # refusals
    REFUSED_IMPLAUSIBLE = "refused: the drive failed the plausibility check ({state}); fix the configuration"
    REFUSED_REVERSED = (
        "refused: the drive direction is reversed against the robot model; the drive's "
        "quick stop holds the arm: support it, then shut down and fix drive.gear_ratio"
    )
    REFUSED_LATCHED = "refused: {state} is latched until the fault is acknowledged"
    REFUSED_STATE = "refused in state {state}"
    REFUSED_NOT_LATCHED = "refused: nothing to acknowledge"
    REFUSED_OUT_OF_ROM = "refused: arm at {value:.4f} rad is outside the range of motion"
    REFUSED_ROM = "refused: exercise range [{value:.4f}, {limit:.4f}] rad leaves the range of motion"
    REFUSED_DRIVE_FAULT = "refused: the drive still reports a fault"
    REFUSED_NO_DRIVE = "refused: no state received from the drive yet"
    REFUSED_NOT_REFERENCED = (
        "refused: the drive's position is not referenced (home it, docs/commissioning-homing.md)"
    )
    REFUSED_STO = (
        "refused: the hardware e-stop is pressed (the drive's safe torque off is active): "
        "release it, then start again"
    )
    REFUSED_STO_NO_BRAKE = (
        "refused: the hardware e-stop cuts the torque at once (drive.estop_category 0) and no holding "
        "brake is fitted (safety.holding_brake false): pressing it would drop the arm"
    )
    REFUSED_BRAKE_TEST = (
        "refused: the holding brake failed its start-up test: the arm moved {value:.4f} rad against "
        "the closed brake (limit {limit:.4f} rad); the brake is weak or failed: have it serviced"
    )
    REFUSED_BRAKE_UNTESTED = (
        "refused: a holding brake is declared (safety.holding_brake) but its start-up test did not run"
    )
    REFUSED_NO_PRESENCE = (
        "refused: no clinician's dashboard is present (control.presence: required): open the dashboard"
    )
    REFUSED_NOT_VERIFIED = "refused: the drive's set-up is not read back and verified since it (re)booted"
    REFUSED_MOVING = "refused: the arm is moving at {value:.3f} rad/s (limit {limit:.3f} rad/s for enabling)"


__all__ = ["Reason"]
