"""The safety supervisor: the last word before every command that reaches the drive.

The supervisor is a pure state machine (no I/O, no logging, no container allocation per tick).
The service calls it twice per tick::

    sup.observe(t_s, fresh, theta, dtheta, current, phase, fault_code, emcy_count,
                overrun_streak, ff_estimator_diverged, bus_ok)   # watchdogs, state progress
    ... the service computes torque (PID) and offset (gravity feed-forward) for sup.state ...
    sup.limit(t_s, torque_nm, offset_nm, theta_ref_rad, theta)           # the ONE place limits are applied
    drive.write(sup.torque_nm, sup.offset_nm)

and performs ``sup.drive_request`` (an edge: ENABLE, DISABLE, QUICK_STOP, FAULT_RESET) on the
drive when it is not :attr:`DriveRequest.NONE`, then calls :meth:`Supervisor.clear_request`.

States (:class:`SupervisorState`) and the allowed transitions (:data:`TRANSITIONS`)::

    IDLE        drive disabled, zero command                -> ENABLING, FAULT, ESTOP
    ENABLING    enable requested, zero command until the    -> HOLDING, STOPPING, FAULT, ESTOP
                drive reports ENABLED (timeout -> FAULT)
    HOLDING     PID holds the angle captured at enable,     -> EXERCISING, STOPPING, FAULT, ESTOP
                gravity offset ramped in from zero
    EXERCISING  passive trajectory + PID + gravity support  -> HOLDING, STOPPING, FAULT, ESTOP
    STOPPING    the service slows the exercise and lowers   -> IDLE, FAULT, ESTOP
                the arm to rest_rad under control; then
                (begin_ramp_out) the whole command ramps to
                zero over stop_ramp_s and the drive is
                disabled
    FAULT       zero command + drive quick stop; latched    -> IDLE (ack_fault), ESTOP
                until acknowledged
    ESTOP       zero command + drive quick stop; latched    -> IDLE (ack_fault)
                until acknowledged

Every transition records a :class:`Reason` (a constant text template) with a measured value and
the limit it was checked against into a preallocated event ring; :meth:`Supervisor.drain_events`
(off the tick) turns them into dicts for the log and the control socket.

Safe-state choice for an arm (DESIGN.md): on FAULT and ESTOP the supervisor commands zero torque
*and* the drive's quick stop; the drive ramps its torque down with its configured quick-stop
reaction (0x605A, owned by the CiA 402 driver), so the arm is lowered onto its rest by gravity
rather than held by a controller that can no longer be trusted. An orderly stop (STOPPING)
lowers the arm to its rest angle under control, then ramps the command out over
``stop_ramp_s`` (ROM and tracking checks are relaxed only during that ramp-out, when the
released arm settles on its rest) and disables the drive.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

from drivers.base import DrivePhase
from hil.core import validate as v
from hil.errors import ConfigError
from hil.core.hotpath import realtime


class SupervisorState(enum.Enum):
    """Supervisor states (see the module docstring for what each one commands)."""

    IDLE = "idle"
    ENABLING = "enabling"
    HOLDING = "holding"
    EXERCISING = "exercising"
    STOPPING = "stopping"
    FAULT = "fault"
    ESTOP = "estop"


S = SupervisorState

TRANSITIONS: dict[SupervisorState, frozenset[SupervisorState]] = {
    S.IDLE: frozenset({S.ENABLING, S.FAULT, S.ESTOP}),
    S.ENABLING: frozenset({S.HOLDING, S.STOPPING, S.FAULT, S.ESTOP}),
    S.HOLDING: frozenset({S.EXERCISING, S.STOPPING, S.FAULT, S.ESTOP}),
    S.EXERCISING: frozenset({S.HOLDING, S.STOPPING, S.FAULT, S.ESTOP}),
    S.STOPPING: frozenset({S.IDLE, S.FAULT, S.ESTOP}),
    S.FAULT: frozenset({S.IDLE, S.ENABLING, S.ESTOP}),  # -> ENABLING: ack while the drive holds
    S.ESTOP: frozenset({S.IDLE, S.ENABLING}),
}
"""Allowed transitions; anything else is a programming error (raises in :meth:`Supervisor._go`)."""

TORQUE_STATES = frozenset({S.HOLDING, S.EXERCISING, S.STOPPING})
"""States in which the drive is powered and commanded."""


class DriveRequest(enum.Enum):
    """What the service must ask of the drive this tick (an edge, cleared once performed)."""

    NONE = "none"
    ENABLE = "enable"
    DISABLE = "disable"
    QUICK_STOP = "quick_stop"
    FAULT_RESET = "fault_reset"
    RESUME = "resume"  # back to OPERATION ENABLED from the drive's quick stop, torque never removed
    RECOVER = "recover"  # NMT start + sample counters re-synchronised (drive left OPERATIONAL)


class Reason(enum.Enum):
    """Why a transition happened or a request was refused.

    The value is a text template formatted off the tick with ``value`` and ``limit``.
    """

    START = "supervisor started"
    START_REQUESTED = "exercise start requested"
    ENABLED = "drive enabled; holding {value:.4f} rad"
    EXERCISE_STARTED = "exercise started"
    PAUSED = "exercise paused"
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
    ROM_EXCEEDED = "angle {value:.4f} rad outside the range of motion + margin (limit {limit:.4f} rad)"
    VELOCITY_EXCEEDED = "|velocity| {value:.3f} rad/s above the limit {limit:.3f} rad/s"
    CURRENT_EXCEEDED = "|current| {value:.3f} A above the fault limit {limit:.3f} A"
    TRACKING_ERROR = "|tracking error| {value:.4f} rad above the limit {limit:.4f} rad"
    ENABLE_TIMEOUT = "drive did not enable within {limit:.2f} s"
    DISABLE_TIMEOUT = "drive did not disable within {limit:.2f} s"
    # acknowledgement and recovery (hil/service/safety.py: ack_fault)
    FAULT_ACK_HOLD = "fault acknowledged; the drive holds the arm: resuming the hold at {value:.4f} rad"
    RESUMED = "drive back in OPERATION ENABLED; holding {value:.4f} rad"
    FAULT_ACK_NO_HOLD = ("fault acknowledged; the drive could not hold the arm (drive phase {phase}): "
                         "fault reset, power stage off; NO holding brake is fitted (safety.holding_brake): "
                         "nothing holds the arm")
    FAULT_ACK_BRAKE = ("fault acknowledged; the drive's power stage is off (drive phase {phase}): fault reset; "
                       "the holding brake holds the arm")
    RECOVERING = "fault acknowledged; bringing the drive back (NMT start, fault reset)"
    RECOVERY_FAILED = "recovery failed: no sample from the drive {value:.2f} s after the NMT start (limit {limit:.2f} s)"
    RESUME_TIMEOUT = "the drive did not leave its quick stop within {limit:.2f} s (it still holds the arm)"
    # feedback and command health
    STALE_FEEDBACK = "no fresh sample for {value_ms:.1f} ms while powered (limit {limit_ms:.1f} ms)"
    FEEDBACK_LATE = "feedback {value_ms:.1f} ms behind the SYNCs (limit {limit_ms:.1f} ms)"
    FEEDBACK_LATE_SUSTAINED = ("feedback {value_ms:.1f} ms behind the SYNCs on every sample of a row "
                               "(limit {limit_ms:.1f} ms, safety.latency_lag_s / latency_samples): late feedback")
    OSCILLATION = "current command reversed {value:.0f} times within {limit:.2f} s (oscillation)"
    SATURATED = "current command at its limit for {value:.3f} s (limit {limit:.3f} s)"
    # plausibility at enable (hil/service/plausibility.py)
    IMPLAUSIBLE_SIGN = ("drive direction reversed against the robot model: hold-torque ratio {value:+.2f} "
                        "(expected +{limit:.2f}..); quick stop, the drive holds the arm; fix drive.gear_ratio")
    IMPLAUSIBLE_SCALE = ("drive scale does not match the robot model: hold-torque ratio {value:.2f} "
                         "(bound {limit:.2f}); lowering to rest; check robot.k_t_nm_per_a and drive.gear_ratio")
    IMPLAUSIBLE_MOTION = ("position and drive velocity disagree: ratio {value:.2f} (bound {limit:.2f}); "
                          "lowering to rest; check drive.counts_per_motor_rev")
    IMPLAUSIBLE_FOLLOW = ("the arm did not follow the plausibility test move: |error| {value:.4f} rad "
                          "(limit {limit:.4f} rad); quick stop")
    IMPLAUSIBLE_GRAVITY = ("gravity is uninformative at {value:.3f} rad (|cos| below {limit:.2f}); "
                           "lower the arm before starting")
    IMPLAUSIBLE_SATURATED = ("the hold before the plausibility check's verdict needs more than the exercise's "
                             "current envelope for {value:.3f} s (limit {limit:.3f} s): drive scale does not match "
                             "the robot model; lowering to rest; check robot.k_t_nm_per_a and drive.gear_ratio")
    PLAUSIBLE = "plausibility at enable passed: hold-torque ratio {value:.2f}, motion ratio {limit:.2f}"
    # refusals
    REFUSED_IMPLAUSIBLE = "refused: the drive failed the plausibility check ({state}); fix the configuration"
    REFUSED_REVERSED = ("refused: the drive direction is reversed against the robot model; the drive's "
                        "quick stop holds the arm: support it, then shut down and fix drive.gear_ratio")
    REFUSED_LATCHED = "refused: {state} is latched until the fault is acknowledged"
    REFUSED_STATE = "refused in state {state}"
    REFUSED_NOT_LATCHED = "refused: nothing to acknowledge"
    REFUSED_OUT_OF_ROM = "refused: arm at {value:.4f} rad is outside the range of motion"
    REFUSED_ROM = "refused: exercise range [{value:.4f}, {limit:.4f}] rad leaves the range of motion"
    REFUSED_DRIVE_FAULT = "refused: the drive still reports a fault"
    REFUSED_NO_DRIVE = "refused: no state received from the drive yet"
    REFUSED_MOVING = "refused: the arm is moving at {value:.3f} rad/s (limit {limit:.3f} rad/s for enabling)"


DIVERGENCE_ACTIONS = ("fault", "stop", "warn")


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The ``safety:`` config section: every limit and watchdog threshold, in SI units.

    Attributes:
        rom_min_rad: Lowest angle the exercise may command (rad).
        rom_max_rad: Highest angle the exercise may command (rad).
        rom_margin_rad: Measured angle beyond the ROM by more than this -> FAULT (rad).
        max_velocity_rad_s: |measured velocity| above this while powered -> FAULT (rad/s).
        max_torque_nm: Clamp on |target + offset| at the joint (Nm).
        max_current_a: Clamp on the current reference |target + offset| / k_t (A).
        fault_current_a: |measured current| above this for ``fault_current_s`` -> FAULT (A).
        fault_current_s: Duration the over-current must last (s).
        max_ff_nm: Clamp on |offset| (robot + human gravity feed-forward) (Nm).
        max_ff_rate_nm_s: Slew limit on the offset (Nm/s).
        max_tracking_error_rad: |theta_ref - theta| above this while powered -> FAULT (rad).
        tpdo_timeout_s: No fresh TPDO sample for this long -> FAULT (s); the watchdog period.
        max_overrun_streak: This many consecutive missed deadlines -> FAULT.
        enable_timeout_s: Drive not ENABLED this long after the request -> FAULT (s).
        enable_ramp_s: Gravity offset ramp-in after enabling (s).
        stop_ramp_s: Command ramp-out in STOPPING, after the arm was lowered (s).
        rest_rad: Angle the arm is lowered to in STOPPING before the ramp-out (rad); None =
            ``rom_min_rad``. Must lie inside the ROM.
        stop_speed_rad_s: Mean speed of that lowering (rad/s).
        stop_timeout_s: Lowering longer than this -> ramp out where the arm is (s).
        start_max_velocity_rad_s: Enabling is refused while |velocity| exceeds this (rad/s): the
            hold angle is seeded from the present state, which must be at rest.
        disable_timeout_s: Drive not disabled this long after the stop ramp -> FAULT (s).
        on_estimator_divergence: ``fault``, ``stop`` (orderly STOPPING) or ``warn`` (the
            feed-forward alone drops it) when the feed-forward's estimator diverges while powered.
        stale_feedback_s: While powered, a tick without a fresh sample commands a bounded hold
            (gravity at the last measured angle, the PID torque decaying to zero, no feedback on
            extrapolated state); no fresh sample for this long -> FAULT (quick stop) (s).
        max_feedback_lag_s: SYNCs unanswered by a sample (counted by the driver since the last
            re-sync) x period above this while powered -> FAULT: late feedback (s).
        max_current_slew_a_s: Slew limit on the total current command |d(target + offset)/dt|/k_t
            (A/s).
        osc_current_a: A reversal of the PID current (target / k_t) counts for the oscillation
            watchdog when it swings from above +this to below -this or back (A).
        osc_window_s: ``osc_max_reversals`` such reversals within this window -> FAULT (s).
        osc_max_reversals: See ``osc_window_s``.
        saturation_fault_s: The total current command clamped at its limit this long without a
            break -> FAULT (s).
        plausibility_check: Check the drive's direction and scale against the robot model after
            each enable, before an exercise may start (:mod:`hil.service.plausibility`).
        plausibility_lift_rad: Size of the check's test move, toward the middle of the ROM (rad).
        plausibility_window_s: Hold window over which the hold torque is averaged (s).
        plausibility_ratio_min: Lowest accepted ratio of the commanded hold torque to the model's
            gravity (robot + human prior) at the held angle.
        plausibility_ratio_max: Highest accepted ratio (see ``plausibility_ratio_min``).
        plausibility_motion_tol: Accepted relative disagreement of the test move's position change
            and the integral of the drive's velocity (a wrong counts per revolution).
        plausibility_min_cos: Below this |cos theta| at the hold angle gravity says nothing about
            the drive's direction: the start is refused.
        plausibility_max_error_rad: |tracking error| during the test move above this -> the arm
            does not follow: FAULT (quick stop) (rad).
        holding_brake: A holding brake is fitted and wired to the drive's brake output (it
            engages whenever the power stage is off). Without one, a drive fault whose reaction
            switches the power stage off (encoder, overcurrent) lets the arm fall, and every
            message about it says that the arm is not held.
        current_envelope_margin: The current command is clamped at this times what the planned
            exercise needs (:func:`exercise_current_need_a`), and at ``max_current_a``.
        latency_lag_s: Sustained late feedback: while powered, ``latency_samples`` fresh samples
            in a row each arriving with the SYNC-to-TPDO lag (the driver's count x period) at or
            above this -> FAULT (s). A late link answers every SYNC, late, so the lag stays up
            while samples keep arriving; a stall of the host delays answers and then delivers
            them in a burst that brings the lag back down (``max_feedback_lag_s`` is the
            instantaneous limit, which a loaded host needs wide).
        latency_samples: See ``latency_lag_s``.

    Raises:
        ConfigError: A value is non-finite, out of its range, or the ROM is empty.
    """

    rom_min_rad: float = -0.6
    rom_max_rad: float = 1.3
    rom_margin_rad: float = 0.15
    max_velocity_rad_s: float = 4.0
    max_torque_nm: float = 12.0
    max_current_a: float = 8.0
    fault_current_a: float = 10.0
    fault_current_s: float = 0.05
    max_ff_nm: float = 8.0
    max_ff_rate_nm_s: float = 20.0
    max_tracking_error_rad: float = 0.25
    tpdo_timeout_s: float = 0.05
    max_overrun_streak: int = 100
    enable_timeout_s: float = 2.0
    enable_ramp_s: float = 0.5
    stop_ramp_s: float = 1.0
    rest_rad: float | None = None
    stop_speed_rad_s: float = 0.5
    stop_timeout_s: float = 10.0
    start_max_velocity_rad_s: float = 0.5
    disable_timeout_s: float = 1.0
    on_estimator_divergence: str = "stop"
    stale_feedback_s: float = 0.01
    max_feedback_lag_s: float = 0.01
    max_current_slew_a_s: float = 2000.0
    osc_current_a: float = 4.0
    osc_window_s: float = 0.5
    osc_max_reversals: int = 8
    saturation_fault_s: float = 0.1
    plausibility_check: bool = True
    plausibility_lift_rad: float = 0.1
    plausibility_window_s: float = 0.2
    plausibility_ratio_min: float = 0.62
    plausibility_ratio_max: float = 1.25
    plausibility_motion_tol: float = 0.2
    plausibility_min_cos: float = 0.3
    plausibility_max_error_rad: float = 0.06
    holding_brake: bool = False
    current_envelope_margin: float = 1.25
    latency_lag_s: float = 0.005
    latency_samples: int = 10

    def __post_init__(self) -> None:
        k = "safety."
        v.in_range(k + "rom_min_rad", self.rom_min_rad, -math.pi, math.pi, unit="rad")
        v.in_range(k + "rom_max_rad", self.rom_max_rad, -math.pi, math.pi, unit="rad")
        if not self.rom_max_rad > self.rom_min_rad:
            raise ConfigError(
                f"rom_max_rad {self.rom_max_rad:g} must be above rom_min_rad {self.rom_min_rad:g}",
                key=k + "rom_max_rad",
                allowed=f"({self.rom_min_rad:g}, pi] rad",
            )
        v.in_range(k + "rom_margin_rad", self.rom_margin_rad, 0.0, 1.0, unit="rad")
        v.in_range(k + "max_velocity_rad_s", self.max_velocity_rad_s, 0.0, 20.0, lo_open=True, unit="rad/s")
        v.in_range(k + "max_torque_nm", self.max_torque_nm, 0.0, 200.0, lo_open=True, unit="Nm")
        v.in_range(k + "max_current_a", self.max_current_a, 0.0, 100.0, lo_open=True, unit="A")
        v.in_range(k + "fault_current_a", self.fault_current_a, 0.0, 200.0, lo_open=True, unit="A")
        v.in_range(k + "fault_current_s", self.fault_current_s, 0.0, 10.0, unit="s")
        v.in_range(k + "max_ff_nm", self.max_ff_nm, 0.0, 100.0, unit="Nm")
        v.in_range(k + "max_ff_rate_nm_s", self.max_ff_rate_nm_s, 0.0, 1000.0, lo_open=True, unit="Nm/s")
        v.in_range(k + "max_tracking_error_rad", self.max_tracking_error_rad, 0.0, 2.0, lo_open=True, unit="rad")
        v.in_range(k + "tpdo_timeout_s", self.tpdo_timeout_s, 0.0, 5.0, lo_open=True, unit="s")
        v.integer(k + "max_overrun_streak", self.max_overrun_streak, 1, 1_000_000)
        v.in_range(k + "enable_timeout_s", self.enable_timeout_s, 0.0, 60.0, lo_open=True, unit="s")
        v.in_range(k + "enable_ramp_s", self.enable_ramp_s, 0.0, 60.0, unit="s")
        v.in_range(k + "stop_ramp_s", self.stop_ramp_s, 0.0, 60.0, unit="s")
        if self.rest_rad is not None:
            v.in_range(k + "rest_rad", self.rest_rad, self.rom_min_rad, self.rom_max_rad, unit="rad")
        v.in_range(k + "stop_speed_rad_s", self.stop_speed_rad_s, 0.0, 5.0, lo_open=True, unit="rad/s")
        v.in_range(k + "stop_timeout_s", self.stop_timeout_s, 0.0, 600.0, lo_open=True, unit="s")
        v.in_range(k + "start_max_velocity_rad_s", self.start_max_velocity_rad_s, 0.0, 20.0, lo_open=True, unit="rad/s")
        v.in_range(k + "disable_timeout_s", self.disable_timeout_s, 0.0, 60.0, lo_open=True, unit="s")
        v.one_of(k + "on_estimator_divergence", self.on_estimator_divergence, DIVERGENCE_ACTIONS)
        v.in_range(k + "stale_feedback_s", self.stale_feedback_s, 0.0, 1.0, lo_open=True, unit="s")
        v.in_range(k + "max_feedback_lag_s", self.max_feedback_lag_s, 0.0, 1.0, lo_open=True, unit="s")
        v.in_range(k + "max_current_slew_a_s", self.max_current_slew_a_s, 0.0, 1e6, lo_open=True, unit="A/s")
        v.in_range(k + "osc_current_a", self.osc_current_a, 0.0, 100.0, lo_open=True, unit="A")
        v.in_range(k + "osc_window_s", self.osc_window_s, 0.0, 10.0, lo_open=True, unit="s")
        v.integer(k + "osc_max_reversals", self.osc_max_reversals, 2, _OSC_RING)
        v.in_range(k + "saturation_fault_s", self.saturation_fault_s, 0.0, 10.0, lo_open=True, unit="s")
        if not isinstance(self.plausibility_check, bool):
            raise ConfigError(f"must be true or false, got {self.plausibility_check!r}",
                              key=k + "plausibility_check", allowed="true | false")
        v.in_range(k + "plausibility_lift_rad", self.plausibility_lift_rad, 0.0, 0.5, unit="rad")
        v.in_range(k + "plausibility_window_s", self.plausibility_window_s, 0.0, 5.0, lo_open=True, unit="s")
        v.in_range(k + "plausibility_ratio_min", self.plausibility_ratio_min, 0.0, 1.0, lo_open=True)
        v.in_range(k + "plausibility_ratio_max", self.plausibility_ratio_max, 1.0, 10.0)
        v.in_range(k + "plausibility_motion_tol", self.plausibility_motion_tol, 0.0, 1.0, lo_open=True)
        v.in_range(k + "plausibility_min_cos", self.plausibility_min_cos, 0.0, 1.0)
        v.in_range(k + "plausibility_max_error_rad", self.plausibility_max_error_rad, 0.0, 1.0, lo_open=True,
                   unit="rad")
        if not isinstance(self.holding_brake, bool):
            raise ConfigError(f"must be true or false, got {self.holding_brake!r}",
                              key=k + "holding_brake", allowed="true | false")
        v.in_range(k + "current_envelope_margin", self.current_envelope_margin, 1.0, 10.0)
        v.in_range(k + "latency_lag_s", self.latency_lag_s, 0.0, 1.0, lo_open=True, unit="s")
        v.integer(k + "latency_samples", self.latency_samples, 1, 100_000)
        if self.fault_current_a < self.max_current_a:
            raise ConfigError(
                f"fault_current_a {self.fault_current_a:g} is below max_current_a {self.max_current_a:g}",
                key=k + "fault_current_a",
                allowed=f">= max_current_a ({self.max_current_a:g} A)",
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> "SafetyLimits":
        """Build from the YAML ``safety:`` mapping; unknown keys are rejected.

        Raises:
            ConfigError: Unknown key or invalid value (names ``source`` and the key).
        """
        from hil.core.validate import dataclass_from_mapping

        return dataclass_from_mapping(cls, data, "safety", source)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (for snapshots and session headers)."""
        return asdict(self)

    @property
    def rest_angle_rad(self) -> float:
        """Where STOPPING lowers the arm (rad)."""
        return self.rom_min_rad if self.rest_rad is None else self.rest_rad

    def rom_refusal(self, low_rad: float, high_rad: float) -> "Reason | None":
        """Check that an exercise range [low, high] lies inside the ROM.

        Returns:
            None if acceptable, else :attr:`Reason.REFUSED_ROM`.
        """
        if not (math.isfinite(low_rad) and math.isfinite(high_rad)):
            return Reason.REFUSED_ROM
        if low_rad < self.rom_min_rad or high_rad > self.rom_max_rad:
            return Reason.REFUSED_ROM
        return None


_EVENT_RING = 256
_OSC_RING = 64

LOWERING_PEAK_FACTOR = 1.875
"""Peak speed of the minimum-jerk lowering over its mean speed (``stop_speed_rad_s``)."""


def exercise_current_need_a(robot: Any, j_h_kgm2: float, g_h_nm: float, amplitude_rad: float, period_s: float,
                            centre_rad: float, limits: SafetyLimits, samples: int = 720) -> float:
    """The motor current (A) the planned exercise can need, from the robot and patient model.

    The passive exercise is theta = c + A sin(w t), w = 2 pi / period. Its model torque (eqs 1-5)::

        tau(t) = (J_R + J_H) ddtheta + B dtheta + F_S sign(dtheta) + (g_R + g_H) cos theta

    is evaluated over one period (``samples`` points, F_S counted in full everywhere); its largest
    |tau| is compared with holding the arm anywhere in the ROM and lowering it at the lowering's
    peak speed (``LOWERING_PEAK_FACTOR`` x ``stop_speed_rad_s``): (g_R + g_H) max|cos| + F_S +
    B v_low. The larger of the two, divided by the nominal k_t, is the need. The plausibility
    test move and the blend onto the trajectory need less (docs/hazards.md, H4).

    Args:
        robot: The nominal :class:`hil.core.params.RobotParams`.
        j_h_kgm2: The patient's inertia (the estimators' prior J_H(0)) (kg m^2).
        g_h_nm: The patient's gravity torque m_H g r_H (the prior g_H(0)) (Nm).
        amplitude_rad: The exercise's amplitude A (rad).
        period_s: Its period (s), > 0.
        centre_rad: Its centre c (rad).
        limits: The ``safety:`` section (ROM, lowering speed).
        samples: Points per period.
    """
    j = robot.j_kgm2 + max(j_h_kgm2, 0.0)
    g = robot.g_r_nm + max(g_h_nm, 0.0)
    w = 2.0 * math.pi / period_s
    a = abs(amplitude_rad)
    worst = 0.0
    for k in range(samples):
        ph = 2.0 * math.pi * k / samples
        s, c = math.sin(ph), math.cos(ph)
        tau = abs(-j * a * w * w * s + robot.b_nms_per_rad * a * w * c + g * math.cos(centre_rad + a * s)) \
            + robot.f_s_nm
        worst = max(worst, tau)
    lo, hi = limits.rom_min_rad, limits.rom_max_rad
    cos_max = 1.0 if lo <= 0.0 <= hi else max(abs(math.cos(lo)), abs(math.cos(hi)))
    hold = g * cos_max + robot.f_s_nm + robot.b_nms_per_rad * LOWERING_PEAK_FACTOR * limits.stop_speed_rad_s
    return max(worst, hold) / robot.k_t_nm_per_a


class Supervisor:
    """The safety state machine; see the module docstring.

    Args:
        limits: The validated ``safety:`` section.
        k_t_nm_per_a: Nominal torque constant (Nm/A at the joint), to turn the current limit
            into a torque limit.
        dt_s: Tick period (s) (slew and ramp steps).

    Attributes:
        state: Present :class:`SupervisorState`.
        reason: :class:`Reason` of the last transition; ``reason_value``/``reason_limit`` its
            numbers (format with :meth:`reason_text`).
        drive_request: :class:`DriveRequest` the service must perform this tick.
        torque_nm: Limited target torque to write (Nm).
        offset_nm: Limited torque offset (gravity feed-forward) to write (Nm).
        hold_rad: Angle held in HOLDING/STOPPING (rad), seeded from the measured angle.
        reseed: True on the tick the service must reset its PID/trajectory to the present state
            (entering HOLDING or STOPPING); the service clears it with :meth:`clear_request`.
        offset_gain: Ramp factor 0..1 applied to the offset (enable ramp-in, stop ramp-out).
        torque_gain: Ramp factor 0..1 applied to the PID torque (stop ramp-out).
        saturations: Ticks on which a clamp was active.
        exercise_pending: A start request arrived in IDLE; EXERCISING follows HOLDING.
    """

    __slots__ = (
        "limits", "dt_s", "state", "reason", "reason_value", "reason_limit", "t_state_s",
        "drive_request", "torque_nm", "offset_nm", "hold_rad", "reseed", "offset_gain",
        "torque_gain", "saturations", "exercise_pending", "warnings",
        "_torque_max_nm", "_ff_step_nm", "_last_fresh_t_s", "_seen_sample", "_over_current_s",
        "_emcy_count", "_stop_ramp_done", "_stop_done_t_s", "_ff_diverged_seen", "_theta_rad",
        "_ev_t", "_ev_from", "_ev_to", "_ev_reason", "_ev_value", "_ev_limit", "_ev_written",
        "_ev_read", "events_dropped", "_ack_t_s", "_ramping", "_dtheta_rad_s",
        # issue 9: resume/recovery, feedback health, command slew/oscillation, plausibility
        "resuming", "_resume_first", "_recover_t_s", "_current_a", "_k_t", "_prev_cmd_nm", "_slew_nm",
        "_osc_sign", "_osc_t", "_osc_n", "_sat_s", "plausible", "implausible", "reversed",
        "feedback_age_s", "_late_n",
    )

    def __init__(self, limits: SafetyLimits, *, k_t_nm_per_a: float, dt_s: float) -> None:
        if not (k_t_nm_per_a > 0.0 and math.isfinite(k_t_nm_per_a)):
            raise ConfigError(f"k_t must be > 0, got {k_t_nm_per_a!r}", key="robot.k_t_nm_per_a")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt must be > 0, got {dt_s!r}", key="loop.period_s")
        self.limits = limits
        self.dt_s = float(dt_s)
        self._torque_max_nm = min(limits.max_torque_nm, limits.max_current_a * k_t_nm_per_a)
        self._ff_step_nm = limits.max_ff_rate_nm_s * self.dt_s
        self._k_t = float(k_t_nm_per_a)
        self._slew_nm = limits.max_current_slew_a_s * self._k_t * self.dt_s
        self._osc_t = [0.0] * _OSC_RING
        self.reversed = False  # latched for the life of the supervisor: the config is wrong
        self._ev_t = [0.0] * _EVENT_RING
        self._ev_from: list[SupervisorState] = [S.IDLE] * _EVENT_RING
        self._ev_to: list[SupervisorState] = [S.IDLE] * _EVENT_RING
        self._ev_reason: list[Reason] = [Reason.START] * _EVENT_RING
        self._ev_value = [0.0] * _EVENT_RING
        self._ev_limit = [0.0] * _EVENT_RING
        self._ev_written = 0
        self._ev_read = 0
        self.events_dropped = 0
        self.warnings = 0
        self.reset(0.0)

    # -- lifecycle ------------------------------------------------------------------------------
    def reset(self, t_s: float) -> None:
        """Back to IDLE at time ``t_s`` (start-up only; not a way to clear a latched fault)."""
        self.state = S.IDLE
        self.reason = Reason.START
        self.reason_value = 0.0
        self.reason_limit = 0.0
        self.t_state_s = t_s
        self.drive_request = DriveRequest.NONE
        self.torque_nm = 0.0
        self.offset_nm = 0.0
        self.hold_rad = 0.0
        self.reseed = False
        self.offset_gain = 0.0
        self.torque_gain = 1.0
        self.saturations = 0
        self.exercise_pending = False
        self._last_fresh_t_s = t_s
        self._seen_sample = False
        self._over_current_s = 0.0
        self._emcy_count = -1
        self._stop_ramp_done = False
        self._stop_done_t_s = 0.0
        self._ff_diverged_seen = False
        self._theta_rad = 0.0
        self._ack_t_s = -math.inf
        self._ramping = False
        self._dtheta_rad_s = 0.0
        self.resuming = False
        self._resume_first = False
        self._recover_t_s = math.inf
        self._current_a = 0.0
        self._prev_cmd_nm = 0.0
        self._osc_sign = 0
        self._osc_n = 0
        self._sat_s = 0.0
        self._late_n = 0
        self.plausible = not self.limits.plausibility_check
        self.implausible = False
        self.feedback_age_s = 0.0

    def _event(self, t_s: float, reason: Reason, value: float = 0.0, limit: float = 0.0) -> None:
        """Record an event without a transition (e.g. a failed recovery while latched)."""
        i = self._ev_written % _EVENT_RING
        if self._ev_written - self._ev_read >= _EVENT_RING:
            self.events_dropped += 1
            self._ev_read += 1
        self._ev_t[i] = t_s
        self._ev_from[i] = self.state
        self._ev_to[i] = self.state
        self._ev_reason[i] = reason
        self._ev_value[i] = value
        self._ev_limit[i] = limit
        self._ev_written += 1
        self.reason = reason
        self.reason_value = value
        self.reason_limit = limit

    def _go(self, t_s: float, to: SupervisorState, reason: Reason, value: float = 0.0, limit: float = 0.0) -> None:
        frm = self.state
        if to not in TRANSITIONS[frm]:
            raise AssertionError(f"illegal supervisor transition {frm.name} -> {to.name} ({reason.name})")
        self.state = to
        self.reason = reason
        self.reason_value = value
        self.reason_limit = limit
        self.t_state_s = t_s
        i = self._ev_written % _EVENT_RING
        if self._ev_written - self._ev_read >= _EVENT_RING:
            self.events_dropped += 1
            self._ev_read += 1
        self._ev_t[i] = t_s
        self._ev_from[i] = frm
        self._ev_to[i] = to
        self._ev_reason[i] = reason
        self._ev_value[i] = value
        self._ev_limit[i] = limit
        self._ev_written += 1
        self._osc_n = 0
        self._sat_s = 0.0
        self._late_n = 0
        if to is not S.ENABLING and not (to is S.HOLDING and frm is S.ENABLING):
            self.resuming = False
        if to is S.FAULT or to is S.ESTOP:
            self.drive_request = DriveRequest.QUICK_STOP
            self._recover_t_s = math.inf
            self.exercise_pending = False
            self.torque_nm = 0.0
            self.offset_nm = 0.0
            self.offset_gain = 0.0
        elif to is S.ENABLING:
            self.drive_request = DriveRequest.ENABLE
            self.offset_gain = 0.0
            self.torque_gain = 1.0
        elif to is S.HOLDING:
            fresh_enable = frm is S.ENABLING and not self.resuming
            self.hold_rad = self._theta_rad if fresh_enable else self.hold_rad
            self.reseed = fresh_enable
            self.torque_gain = 1.0
            if fresh_enable:
                self.plausible = not self.limits.plausibility_check
                self.implausible = False
            self.resuming = False
        elif to is S.STOPPING:
            self.hold_rad = self._theta_rad
            self.reseed = True
            self.exercise_pending = False
            self._stop_ramp_done = False
            self._ramping = False
        elif to is S.IDLE:
            self.torque_nm = 0.0
            self.offset_nm = 0.0
            self.offset_gain = 0.0
            self.torque_gain = 1.0
            if frm is S.FAULT or frm is S.ESTOP:
                self.drive_request = DriveRequest.FAULT_RESET

    def set_current_envelope(self, need_a: float) -> float:
        """Clamp the current command at ``current_envelope_margin`` x ``need_a`` (what the
        planned exercise needs, :func:`exercise_current_need_a`) and at ``max_current_a``.
        Off the tick (at start-up and when the exercise is changed). Returns the clamp (A).

        Raises:
            ConfigError: ``need_a`` is not a positive finite number.
        """
        if not (math.isfinite(need_a) and need_a > 0.0):
            raise ConfigError(f"the exercise's current need must be > 0 A, got {need_a!r}", key="exercise")
        lim = self.limits
        cur = min(lim.max_current_a, lim.current_envelope_margin * need_a)
        self._torque_max_nm = min(lim.max_torque_nm, cur * self._k_t)
        return self._torque_max_nm / self._k_t

    def clear_request(self) -> None:
        """The service performed :attr:`drive_request` and handled :attr:`reseed`."""
        self.drive_request = DriveRequest.NONE
        self.reseed = False

    # -- requests (from control commands; return None if accepted, else the refusal) ------------
    def request_start(self, t_s: float) -> Reason | None:
        """Start (or resume) the exercise: IDLE -> ENABLING (then HOLDING -> EXERCISING),
        HOLDING -> EXERCISING. Refused while latched, stopping, or with the arm outside the ROM."""
        st = self.state
        if st is S.FAULT or st is S.ESTOP:
            return Reason.REFUSED_LATCHED
        if st is S.EXERCISING:
            return None
        lim = self.limits
        if st is S.IDLE:
            th = self._theta_rad
            if not self._seen_sample:
                return Reason.REFUSED_NO_DRIVE
            if th < lim.rom_min_rad - lim.rom_margin_rad or th > lim.rom_max_rad + lim.rom_margin_rad:
                return Reason.REFUSED_OUT_OF_ROM
            if abs(self._dtheta_rad_s) > lim.start_max_velocity_rad_s:
                return Reason.REFUSED_MOVING
            self.exercise_pending = True
            self._go(t_s, S.ENABLING, Reason.START_REQUESTED)
            return None
        if st is S.ENABLING:
            self.exercise_pending = True
            return None
        if self.implausible:
            return Reason.REFUSED_IMPLAUSIBLE
        if st is S.HOLDING and not self.plausible:
            self.exercise_pending = True  # starts once the plausibility check has passed
            return None
        if st is S.HOLDING:
            self._go(t_s, S.EXERCISING, Reason.EXERCISE_STARTED)
            return None
        return Reason.REFUSED_STATE

    def request_pause(self, t_s: float, reason: Reason = Reason.PAUSED) -> Reason | None:
        """EXERCISING -> HOLDING (the service slows its reference to a stop and holds it)."""
        if self.state is S.EXERCISING:
            self._go(t_s, S.HOLDING, reason)
            return None
        if self.state is S.ENABLING and self.exercise_pending:
            self.exercise_pending = False
            return None
        if self.state is S.FAULT or self.state is S.ESTOP:
            return Reason.REFUSED_LATCHED
        return Reason.REFUSED_STATE

    def exercise_finished(self, t_s: float, repetitions: float) -> None:
        """The trajectory completed its repetitions: EXERCISING -> HOLDING."""
        if self.state is S.EXERCISING:
            self._go(t_s, S.HOLDING, Reason.EXERCISE_DONE, repetitions)

    def request_stop(self, t_s: float, reason: Reason = Reason.STOP_REQUESTED) -> Reason | None:
        """Orderly stop: ENABLING/HOLDING/EXERCISING -> STOPPING. Accepted (no-op) in IDLE and
        STOPPING; refused while latched."""
        st = self.state
        if st is S.FAULT or st is S.ESTOP:
            return Reason.REFUSED_LATCHED
        if st is S.IDLE or st is S.STOPPING:
            self.exercise_pending = False
            return None
        self._go(t_s, S.STOPPING, reason)
        if st is S.ENABLING:
            # Never powered: nothing to ramp out, disable at once.
            self.torque_gain = 0.0
            self._ramping = True
            self._stop_ramp_done = True
            self._stop_done_t_s = t_s
            self.drive_request = DriveRequest.DISABLE
        return None

    def begin_ramp_out(self, t_s: float) -> None:  # noqa: ARG002
        """STOPPING: the arm is lowered; start ramping the command out (then disable)."""
        if self.state is S.STOPPING:
            self._ramping = True

    @property
    def ramping_out(self) -> bool:
        """STOPPING and the command ramp-out has begun (ROM/tracking checks relaxed)."""
        return self.state is S.STOPPING and self._ramping

    def request_estop(self, t_s: float, reason: Reason = Reason.ESTOP_SOCKET) -> None:
        """E-stop: always accepted, from every state (ESTOP -> ESTOP is a no-op)."""
        if self.state is not S.ESTOP:
            self._go(t_s, S.ESTOP, reason)
        else:
            self.drive_request = DriveRequest.QUICK_STOP

    def ack_fault(self, t_s: float, drive_phase: DrivePhase = DrivePhase.DISABLED) -> Reason | None:
        """Acknowledge a latched FAULT/ESTOP without ever dropping an arm the drive still holds.

        - The drive is powered (QUICK STOP ACTIVE holding, or still OPERATION ENABLED) and its
          samples are fresh: -> ENABLING with :attr:`resuming` and :attr:`DriveRequest.RESUME`
          (transition 16): the hold at the present measured angle is commanded from the first
          tick (PID re-seeded, gravity offset in full), then HOLDING once the drive reports
          OPERATION ENABLED. Lowering and disabling stay explicit requests.
        - No fresh sample or the drive is OFFLINE (not NMT operational, e.g. after its heartbeat
          reaction): stays latched, :attr:`DriveRequest.RECOVER` (NMT start); the acknowledgement
          completes by itself on the first fresh sample (:meth:`observe`), or is given up after
          ``enable_timeout_s`` (an event says why).
        - The drive cannot hold (FAULT after its fault reaction, power stage off): -> IDLE with a
          fault reset, and the reason says the drive could not hold.

        Refused if nothing is latched, or after a reversed drive direction was found.
        """
        if self.state is not S.FAULT and self.state is not S.ESTOP:
            return Reason.REFUSED_NOT_LATCHED
        if self.reversed:
            return Reason.REFUSED_REVERSED
        self._emcy_count = -1
        stale = not self._seen_sample or t_s - self._last_fresh_t_s > self.limits.stale_feedback_s
        if stale or drive_phase is DrivePhase.OFFLINE:
            self._recover_t_s = t_s
            self.drive_request = DriveRequest.RECOVER
            self._event(t_s, Reason.RECOVERING)
            return None
        self._finish_ack(t_s, drive_phase)
        return None

    def _finish_ack(self, t_s: float, drive_phase: DrivePhase) -> None:
        self._recover_t_s = math.inf
        self._ack_t_s = t_s
        if drive_phase is DrivePhase.QUICK_STOP or drive_phase is DrivePhase.ENABLED:
            self._go(t_s, S.ENABLING, Reason.FAULT_ACK_HOLD, self._theta_rad)
            self.resuming = True
            self._resume_first = True
            self.exercise_pending = False
            self.drive_request = DriveRequest.RESUME
            self.hold_rad = self._theta_rad
            self.reseed = True
            self.offset_gain = 1.0  # gravity offset in full from the first tick: no sag
            self._prev_cmd_nm = self._current_a * self._k_t  # the drive's own hold torque (slew start)
            return
        self._go(t_s, S.IDLE, Reason.FAULT_ACK_BRAKE if self.limits.holding_brake else Reason.FAULT_ACK_NO_HOLD,
                 0.0, float(_PHASES.index(drive_phase)))
        self._seen_sample = False
        self._last_fresh_t_s = t_s

    def plausibility_passed(self, t_s: float, ratio: float, motion_ratio: float) -> None:
        """The check at enable passed: an exercise may start (a pending start does now)."""
        self.plausible = True
        self._event(t_s, Reason.PLAUSIBLE, ratio, motion_ratio)
        if self.exercise_pending and self.state is S.HOLDING:
            self.exercise_pending = False
            self._go(t_s, S.EXERCISING, Reason.EXERCISE_STARTED)

    def plausibility_failed(self, t_s: float, reason: Reason, value: float, limit: float, *,
                            reversed_direction: bool) -> None:
        """The check at enable failed: refuse the exercise and go to a safe state.

        A reversed direction quick-stops (the drive's own loop holds the arm; lowering "to rest"
        in a mirrored frame would LIFT it) and latches: :meth:`ack_fault` is refused. Any other
        failure lowers the arm under control (STOPPING), whose direction is right.
        """
        self.exercise_pending = False
        self.implausible = True
        if self.state is not S.HOLDING:
            return
        if reversed_direction:
            self.reversed = True
            self._go(t_s, S.FAULT, reason, value, limit)
        elif reason is Reason.IMPLAUSIBLE_FOLLOW or reason is Reason.IMPLAUSIBLE_GRAVITY:  # direction unknown
            self._go(t_s, S.FAULT, reason, value, limit)
        else:
            self._go(t_s, S.STOPPING, reason, value, limit)

    def fault(self, t_s: float, reason: Reason, value: float = 0.0, limit: float = 0.0) -> None:
        """Latch a FAULT now (used by the service for failures it detects itself)."""
        if self.state is not S.FAULT and self.state is not S.ESTOP:
            self._go(t_s, S.FAULT, reason, value, limit)

    # -- per tick -------------------------------------------------------------------------------
    @realtime
    def observe(
        self,
        t_s: float,
        fresh: bool,
        theta_rad: float,
        dtheta_rad_s: float,
        current_a: float,
        phase: DrivePhase,
        fault_code: int,
        emcy_count: int,
        overrun_streak: int,
        ff_estimator_diverged: bool,
        bus_ok: bool = True,
        feedback_lag_s: float = 0.0,
        feedback_age_s: float = -1.0,
    ) -> None:
        """Run every watchdog and advance the state machine. Allocation-free.

        Args:
            t_s: Loop time (s, monotonic).
            fresh: A new complete TPDO sample arrived this tick.
            theta_rad: Filtered joint angle (rad).
            dtheta_rad_s: Filtered joint velocity (rad/s).
            current_a: Measured motor current (A).
            phase: The drive's :class:`DrivePhase`.
            fault_code: The drive's last fault/EMCY code (0 if none).
            emcy_count: EMCY frames received so far.
            overrun_streak: Present run of consecutive missed deadlines.
            ff_estimator_diverged: The estimator feeding the feed-forward has diverged.
            bus_ok: False if the driver reports a bus error / bus-off.
            feedback_lag_s: Unanswered SYNCs x period (the driver's count, late feedback) (s).
            feedback_age_s: How long the oldest unanswered SYNC has waited for its sample (s), for
                the stale-feedback watchdog; < 0: use the time since the last fresh sample.
        """
        st = self.state
        lim = self.limits
        if fresh:
            self._last_fresh_t_s = t_s
            self._seen_sample = True
        self.feedback_age_s = feedback_age_s if feedback_age_s >= 0.0 else t_s - self._last_fresh_t_s
        self._current_a = current_a
        if st is S.ESTOP or st is S.FAULT:
            if fresh and math.isfinite(theta_rad) and math.isfinite(dtheta_rad_s):
                self._theta_rad = theta_rad  # ack_fault resumes the hold HERE: keep it current
                self._dtheta_rad_s = dtheta_rad_s
            if self._recover_t_s < math.inf:  # an acknowledgement waits for the drive to come back
                if fresh and t_s > self._recover_t_s and phase is not DrivePhase.OFFLINE:
                    self._finish_ack(t_s, phase)
                elif t_s - self._recover_t_s > lim.enable_timeout_s:
                    self._event(t_s, Reason.RECOVERY_FAILED, t_s - self._recover_t_s, lim.enable_timeout_s)
                    self._recover_t_s = math.inf
            return
        if st is not S.FAULT:
            # --- watchdogs, in order of severity --------------------------------------------------
            age = t_s - self._last_fresh_t_s
            hot = ((st is S.HOLDING or st is S.EXERCISING or (st is S.STOPPING and not self._stop_ramp_done))
                   or (st is S.ENABLING and self.resuming))
            if hot and self.feedback_age_s > lim.stale_feedback_s:
                self._go(t_s, S.FAULT, Reason.STALE_FEEDBACK, self.feedback_age_s, lim.stale_feedback_s)
                return
            if age > lim.tpdo_timeout_s:
                self._go(t_s, S.FAULT, Reason.TPDO_TIMEOUT, age, lim.tpdo_timeout_s)
                return
            if hot and feedback_lag_s > lim.max_feedback_lag_s:
                self._go(t_s, S.FAULT, Reason.FEEDBACK_LATE, feedback_lag_s, lim.max_feedback_lag_s)
                return
            if hot and fresh:  # sustained late feedback: every sample late, samples still arriving
                if feedback_lag_s >= lim.latency_lag_s:
                    self._late_n += 1
                    if self._late_n >= lim.latency_samples:
                        self._go(t_s, S.FAULT, Reason.FEEDBACK_LATE_SUSTAINED, feedback_lag_s, lim.latency_lag_s)
                        return
                else:
                    self._late_n = 0
            if not bus_ok:
                self._go(t_s, S.FAULT, Reason.BUS_ERROR)
                return
            if phase is DrivePhase.FAULT and not (st is S.IDLE and t_s - self._ack_t_s <= lim.enable_timeout_s):
                self._go(t_s, S.FAULT, Reason.DRIVE_FAULT, float(fault_code), 1.0 if lim.holding_brake else 0.0)
                return
            if self._emcy_count >= 0 and emcy_count > self._emcy_count and fault_code != 0:
                self._emcy_count = emcy_count
                self._go(t_s, S.FAULT, Reason.DRIVE_EMCY, float(fault_code))
                return
            self._emcy_count = emcy_count
            if overrun_streak >= lim.max_overrun_streak:
                self._go(t_s, S.FAULT, Reason.OVERRUN_STREAK, float(overrun_streak), float(lim.max_overrun_streak))
                return
            if not (math.isfinite(theta_rad) and math.isfinite(dtheta_rad_s) and math.isfinite(current_a)):
                self._go(t_s, S.FAULT, Reason.NON_FINITE_STATE)
                return
            self._theta_rad = theta_rad
            self._dtheta_rad_s = dtheta_rad_s
            powered = st is S.HOLDING or st is S.EXERCISING or st is S.STOPPING
            if powered:
                if phase is not DrivePhase.ENABLED and not (st is S.STOPPING and self._stop_ramp_done):
                    self._go(t_s, S.FAULT, Reason.DRIVE_LOST_ENABLE)
                    return
                lo = lim.rom_min_rad - lim.rom_margin_rad
                hi = lim.rom_max_rad + lim.rom_margin_rad
                if not self._ramping:  # released arms settle on their rest: not a ROM fault
                    if theta_rad < lo:
                        self._go(t_s, S.FAULT, Reason.ROM_EXCEEDED, theta_rad, lo)
                        return
                    if theta_rad > hi:
                        self._go(t_s, S.FAULT, Reason.ROM_EXCEEDED, theta_rad, hi)
                        return
                if abs(dtheta_rad_s) > lim.max_velocity_rad_s:
                    self._go(t_s, S.FAULT, Reason.VELOCITY_EXCEEDED, abs(dtheta_rad_s), lim.max_velocity_rad_s)
                    return
                if abs(current_a) > lim.fault_current_a:
                    self._over_current_s += self.dt_s
                    if self._over_current_s >= lim.fault_current_s:
                        self._go(t_s, S.FAULT, Reason.CURRENT_EXCEEDED, abs(current_a), lim.fault_current_a)
                        return
                else:
                    self._over_current_s = 0.0
                if ff_estimator_diverged and not self._ff_diverged_seen:
                    self._ff_diverged_seen = True
                    self.warnings += 1
                    act = lim.on_estimator_divergence
                    if act == "fault":
                        self._go(t_s, S.FAULT, Reason.ESTIMATOR_DIVERGED)
                        return
                    if act == "stop" and st is not S.STOPPING:
                        self._go(t_s, S.STOPPING, Reason.ESTIMATOR_DIVERGED)
                        return
            # --- progress -------------------------------------------------------------------------
            if st is S.ENABLING:
                if self.resuming:
                    if phase is DrivePhase.ENABLED:
                        self._go(t_s, S.HOLDING, Reason.RESUMED, self.hold_rad)
                    elif phase is not DrivePhase.QUICK_STOP:
                        self._go(t_s, S.FAULT, Reason.DRIVE_LOST_ENABLE)
                    elif t_s - self.t_state_s > lim.enable_timeout_s:
                        self._go(t_s, S.FAULT, Reason.RESUME_TIMEOUT, t_s - self.t_state_s, lim.enable_timeout_s)
                    return
                if phase is DrivePhase.ENABLED:
                    self._go(t_s, S.HOLDING, Reason.ENABLED, theta_rad)
                    if self.exercise_pending and self.plausible:
                        self.exercise_pending = False
                        self._go(t_s, S.EXERCISING, Reason.EXERCISE_STARTED)
                elif t_s - self.t_state_s > lim.enable_timeout_s:
                    self._go(t_s, S.FAULT, Reason.ENABLE_TIMEOUT, t_s - self.t_state_s, lim.enable_timeout_s)
                return
            if st is S.STOPPING:
                if not self._ramping and t_s - self.t_state_s > lim.stop_timeout_s:
                    self._ramping = True
                    self.warnings += 1
                if not self._stop_ramp_done:
                    if self.torque_gain <= 0.0:
                        self._stop_ramp_done = True
                        self._stop_done_t_s = t_s
                        self.drive_request = DriveRequest.DISABLE
                else:
                    if phase is not DrivePhase.ENABLED and phase is not DrivePhase.ENABLING:
                        self._go(t_s, S.IDLE, Reason.STOPPED)
                    elif t_s - self._stop_done_t_s > lim.disable_timeout_s:
                        self._go(t_s, S.FAULT, Reason.DISABLE_TIMEOUT, t_s - self._stop_done_t_s, lim.disable_timeout_s)
                return
        # FAULT: keep asking for the quick stop while the drive is still enabled (idempotent).

    @realtime
    def limit(self, t_s: float, torque_nm: float, offset_nm: float, theta_ref_rad: float, theta_rad: float) -> None:
        """Apply every command limit; the result is in :attr:`torque_nm` / :attr:`offset_nm`.

        The ONE place where commands are limited: state gating (zero unless powered), the
        enable/stop ramps, the offset magnitude and slew limits, the total torque/current clamp
        and the tracking-error watchdog. A non-finite command latches FAULT and writes zero.

        Args:
            t_s: Loop time (s).
            torque_nm: PID torque J_model a_ref (Nm).
            offset_nm: Gravity feed-forward, robot + supported human part (Nm).
            theta_ref_rad: Reference angle the PID tracked (rad), for the tracking watchdog.
            theta_rad: Measured (filtered) angle (rad).
        """
        st = self.state
        if not (st is S.HOLDING or st is S.EXERCISING or st is S.STOPPING or (st is S.ENABLING and self.resuming)) or (
            st is S.STOPPING and self._stop_ramp_done
        ):
            self.torque_nm = 0.0
            self.offset_nm = 0.0
            self._prev_cmd_nm = 0.0
            return
        lim = self.limits
        if not (math.isfinite(torque_nm) and math.isfinite(offset_nm) and math.isfinite(theta_ref_rad)):
            self._go(t_s, S.FAULT, Reason.NON_FINITE_COMMAND)
            self.torque_nm = 0.0
            self.offset_nm = 0.0
            return
        err = abs(theta_ref_rad - theta_rad)
        if err > lim.max_tracking_error_rad and not self._ramping:
            self._go(t_s, S.FAULT, Reason.TRACKING_ERROR, err, lim.max_tracking_error_rad)
            self.torque_nm = 0.0
            self.offset_nm = 0.0
            return
        # ramps
        if st is S.STOPPING and self._ramping:
            step = self.dt_s / lim.stop_ramp_s if lim.stop_ramp_s > 0.0 else 1.0
            g = self.torque_gain - step
            self.torque_gain = g if g > 0.0 else 0.0
            if self.offset_gain > self.torque_gain:
                self.offset_gain = self.torque_gain
        else:
            step = self.dt_s / lim.enable_ramp_s if lim.enable_ramp_s > 0.0 else 1.0
            g = self.offset_gain + step
            self.offset_gain = g if g < 1.0 else 1.0
        sat = False
        off = offset_nm * self.offset_gain
        mx = lim.max_ff_nm
        if off > mx:
            off = mx
            sat = True
        elif off < -mx:
            off = -mx
            sat = True
        prev = self.offset_nm
        if self._resume_first:  # resuming a hold: the gravity offset in full at once (the drive held it)
            self._resume_first = False
            prev = off
        d = self._ff_step_nm
        if off > prev + d:
            off = prev + d
            sat = True
        elif off < prev - d:
            off = prev - d
            sat = True
        tq = torque_nm * self.torque_gain
        # slew limit on the total command (what the exercise can need; measured, README)
        pc = self._prev_cmd_nm
        ds = self._slew_nm
        if tq + off > pc + ds:
            tq = pc + ds - off
            sat = True
        elif tq + off < pc - ds:
            tq = pc - ds - off
            sat = True
        tmax = self._torque_max_nm
        clamped = False
        if tq + off > tmax:
            tq = tmax - off
            clamped = True
        elif tq + off < -tmax:
            tq = -tmax - off
            clamped = True
        self.torque_nm = tq
        self.offset_nm = off
        self._prev_cmd_nm = tq + off
        if sat or clamped:
            self.saturations += 1
        # sustained saturation, and reversals of the PID current (oscillation)
        if clamped:
            self._sat_s += self.dt_s
            if self._sat_s >= lim.saturation_fault_s and st is S.HOLDING and not self.plausible:
                # the model the envelope rests on is not verified yet: a scale fault, lowered under
                # control (the direction is checked first by the test move's tracking)
                self.plausibility_failed(t_s, Reason.IMPLAUSIBLE_SATURATED, self._sat_s, lim.saturation_fault_s,
                                         reversed_direction=False)
                return
            if self._sat_s >= lim.saturation_fault_s:
                self._go(t_s, S.FAULT, Reason.SATURATED, self._sat_s, lim.saturation_fault_s)
                self.torque_nm = 0.0
                self.offset_nm = 0.0
                return
        else:
            self._sat_s = 0.0
        ia = tq / self._k_t
        a = lim.osc_current_a
        sgn = 1 if ia > a else (-1 if ia < -a else 0)
        if sgn != 0 and sgn != self._osc_sign:
            if self._osc_sign != 0:
                n = self._osc_n
                self._osc_t[n % _OSC_RING] = t_s
                n += 1
                self._osc_n = n
                m = lim.osc_max_reversals
                if n >= m and t_s - self._osc_t[(n - m) % _OSC_RING] <= lim.osc_window_s:
                    self._go(t_s, S.FAULT, Reason.OSCILLATION, float(m), lim.osc_window_s)
                    self.torque_nm = 0.0
                    self.offset_nm = 0.0
                    return
            self._osc_sign = sgn

    # -- off the tick ---------------------------------------------------------------------------
    def reason_text(self, reason: Reason | None = None, value: float | None = None, limit: float | None = None) -> str:
        """Human-readable text of ``reason`` (default: the last transition's)."""
        r = self.reason if reason is None else reason
        val = self.reason_value if value is None else value
        lim = self.reason_limit if limit is None else limit
        return format_reason(r, val, lim, self.state)

    def drain_events(self) -> list[dict[str, Any]]:
        """Transitions recorded since the last call, oldest first, as event dicts
        (``{"type": "event", "kind": "transition", "from", "to", "reason", "code", "t_s"}``).
        Allocates: call off the tick."""
        out: list[dict[str, Any]] = []
        end = self._ev_written
        i = max(self._ev_read, end - _EVENT_RING)
        while i < end:
            j = i % _EVENT_RING
            r = self._ev_reason[j]
            out.append(
                {
                    "type": "event",
                    # from == to: an event without a transition (plausibility verdict, recovery)
                    "kind": "transition" if self._ev_from[j] is not self._ev_to[j] else "safety",
                    "from": self._ev_from[j].value,
                    "to": self._ev_to[j].value,
                    "reason": format_reason(r, self._ev_value[j], self._ev_limit[j], self._ev_from[j]),
                    "code": r.name,
                    "t_s": self._ev_t[j],
                }
            )
            i += 1
        self._ev_read = end
        return out

    @property
    def torque_limit_nm(self) -> float:
        """Effective clamp on |target + offset| (Nm): min(max_torque_nm, max_current_a k_t)."""
        return self._torque_max_nm


_PHASES = tuple(DrivePhase)


def format_reason(reason: Reason, value: float, limit: float, state: SupervisorState) -> str:
    """Format a :class:`Reason` template (allocates; off the tick)."""
    try:
        phase = _PHASES[int(limit)].value if 0 <= limit < len(_PHASES) else "?"
        return reason.value.format(value=value if reason.name not in ("DRIVE_FAULT", "DRIVE_EMCY") else int(value),
                                   limit=limit, state=state.name, value_ms=value * 1e3, limit_ms=limit * 1e3,
                                   phase=phase, brake=("the holding brake holds the arm" if limit >= 1.0 else
                                                       "no holding brake fitted, the arm is NOT held: support it"))
    except (ValueError, KeyError):
        return reason.value


__all__ = [
    "SupervisorState",
    "TRANSITIONS",
    "TORQUE_STATES",
    "DriveRequest",
    "Reason",
    "SafetyLimits",
    "Supervisor",
    "format_reason",
]
