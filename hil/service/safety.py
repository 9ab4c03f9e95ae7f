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

Safe-state choice for an arm (docs/design.md, docs/hazards.md): on FAULT and ESTOP the supervisor commands zero torque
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
from typing import Any

from drivers.base import DrivePhase
from hil.config.safety_limits import MAX_OSC_REVERSALS, SafetyLimits
from hil.core.hotpath import realtime
from hil.core.safety_reasons import Reason
from hil.errors import ConfigError

RESUME_BIAS_S = 1.0
"""A hold resumed from the drive's quick stop (transition 16) starts at the drive's own holding
torque: the part of it the service's command does not give (the patient's gravity while the
feed-forward ramps in, friction) is carried on and ramped out over this time (s), as the
feed-forward ramps in over its ``feedforward.ramp_s`` (1 s); the PID holds the rest."""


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


_EVENT_RING = 256
_OSC_RING = MAX_OSC_REVERSALS  # the reversal times the oscillation watchdog keeps

LOWERING_PEAK_FACTOR = 1.875
"""Peak speed of the minimum-jerk lowering over its mean speed (``stop_speed_rad_s``)."""


def exercise_current_need_a(
    robot: Any,
    j_h_kgm2: float,
    g_h_nm: float,
    amplitude_rad: float,
    period_s: float,
    centre_rad: float,
    limits: SafetyLimits,
    samples: int = 720,
) -> float:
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
        tau = (
            abs(-j * a * w * w * s + robot.b_nms_per_rad * a * w * c + g * math.cos(centre_rad + a * s))
            + robot.f_s_nm
        )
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
        "limits",
        "dt_s",
        "state",
        "reason",
        "reason_value",
        "reason_limit",
        "t_state_s",
        "drive_request",
        "torque_nm",
        "offset_nm",
        "hold_rad",
        "reseed",
        "offset_gain",
        "torque_gain",
        "saturations",
        "exercise_pending",
        "warnings",
        "_torque_max_nm",
        "_torque_cap_nm",
        "_yield_extra_nm",
        "yielding",
        "_ff_step_nm",
        "_last_fresh_t_s",
        "_seen_sample",
        "_over_current_s",
        "_emcy_count",
        "_stop_ramp_done",
        "_stop_done_t_s",
        "_ff_diverged_seen",
        "_theta_rad",
        "_ev_t",
        "_ev_from",
        "_ev_to",
        "_ev_reason",
        "_ev_value",
        "_ev_limit",
        "_ev_written",
        "_ev_read",
        "events_dropped",
        "_ack_t_s",
        "_ramping",
        "_dtheta_rad_s",
        # resume/recovery, feedback health, command slew/oscillation, plausibility
        "resuming",
        "_resume_first",
        "_resume_bias_nm",
        "_resume_bias_step_nm",
        "_recover_t_s",
        "_current_a",
        "_k_t",
        "_prev_cmd_nm",
        "_slew_nm",
        "_osc_sign",
        "_osc_t",
        "_osc_n",
        "_sat_s",
        "plausible",
        "implausible",
        "reversed",
        "feedback_age_s",
        "_late_n",
        "reference_source",
    )

    def __init__(self, limits: SafetyLimits, *, k_t_nm_per_a: float, dt_s: float) -> None:
        if not (k_t_nm_per_a > 0.0 and math.isfinite(k_t_nm_per_a)):
            raise ConfigError(f"k_t must be > 0, got {k_t_nm_per_a!r}", key="robot.k_t_nm_per_a")
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt must be > 0, got {dt_s!r}", key="loop.period_s")
        self.limits = limits
        self.dt_s = float(dt_s)
        # the drive (its position_referenced / setup_verified flags), read at every enable request
        self.reference_source: Any = None
        self._torque_cap_nm = min(limits.max_torque_nm, limits.max_current_a * k_t_nm_per_a)
        self._torque_max_nm = self._torque_cap_nm
        self._yield_extra_nm = 0.0
        self.yielding = False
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
        self.yielding = False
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
        self._resume_bias_nm = 0.0
        self._resume_bias_step_nm = 0.0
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

    def _go(
        self, t_s: float, to: SupervisorState, reason: Reason, value: float = 0.0, limit: float = 0.0
    ) -> None:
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
            refusal = self.reference_refusal()
            if refusal is not None:
                return refusal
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

    def reference_refusal(self) -> Reason | None:
        """Why the drive must not be enabled now: its safe torque off is active (the hardware
        e-stop), its set-up was not read back since it (re)booted, its position is not
        referenced, or its holding brake failed (or missed) its start-up test
        (``reference_source``: the drive; None: no check)."""
        src = self.reference_source
        if src is None:
            return None
        if getattr(src, "sto_active", False):
            return Reason.REFUSED_STO
        if getattr(src, "estop_category", None) == 0 and not self.limits.holding_brake:
            return Reason.REFUSED_STO_NO_BRAKE
        if not getattr(src, "setup_verified", True):
            return Reason.REFUSED_NOT_VERIFIED
        if not getattr(src, "position_referenced", True):
            return Reason.REFUSED_NOT_REFERENCED
        if getattr(src, "brake_test_failed", False):
            return Reason.REFUSED_BRAKE_TEST
        if getattr(src, "brake_untested", False):
            return Reason.REFUSED_BRAKE_UNTESTED
        return None

    def request_pause(
        self, t_s: float, reason: Reason = Reason.PAUSED, value: float = 0.0, limit: float = 0.0
    ) -> Reason | None:
        """EXERCISING -> HOLDING (the service slows its reference to a stop and holds it);
        ``value``/``limit``: the reason's numbers."""
        if self.state is S.EXERCISING:
            self._go(t_s, S.HOLDING, reason, value, limit)
            return None
        if self.state is S.ENABLING and self.exercise_pending:
            self.exercise_pending = False
            return None
        if self.state is S.FAULT or self.state is S.ESTOP:
            return Reason.REFUSED_LATCHED
        return Reason.REFUSED_STATE

    def exercise_yielded(self, t_s: float, torque_nm: float, limit_nm: float) -> None:
        """The robot yields to the patient (a spasm or an obstacle): EXERCISING -> HOLDING."""
        if self.state is S.EXERCISING:
            self._go(t_s, S.HOLDING, Reason.INTERACTION_YIELD, abs(torque_nm), limit_nm)

    def begin_yield(self, extra_nm: float) -> None:
        """The robot yields compliantly (hil.core.interaction): while HOLDING so, the clamp on
        |target + offset| is the exercise's envelope plus ``extra_nm``, at most ``max_torque_nm``
        and ``max_current_a``.

        The envelope covers what the planned exercise needs; a yield must also brake the arm
        against the patient's torque up to the interaction limit + its margin (an extensor spasm
        pulls the arm down with gravity: the robot's weight support plus that braking is more
        than the exercise ever needs). A non-finite or negative ``extra_nm`` counts as 0.
        """
        self._yield_extra_nm = extra_nm if extra_nm > 0.0 and math.isfinite(extra_nm) else 0.0
        self.yielding = True

    def end_yield(self) -> None:
        """The compliant hold ended: the exercise's envelope again."""
        self.yielding = False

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
        self._go(
            t_s,
            S.IDLE,
            Reason.FAULT_ACK_BRAKE if self.limits.holding_brake else Reason.FAULT_ACK_NO_HOLD,
            0.0,
            float(_PHASES.index(drive_phase)),
        )
        self._seen_sample = False
        self._last_fresh_t_s = t_s

    def plausibility_passed(self, t_s: float, ratio: float, motion_ratio: float) -> None:
        """The check at enable passed: an exercise may start (a pending start does now)."""
        self.plausible = True
        self._event(t_s, Reason.PLAUSIBLE, ratio, motion_ratio)
        if self.exercise_pending and self.state is S.HOLDING:
            self.exercise_pending = False
            self._go(t_s, S.EXERCISING, Reason.EXERCISE_STARTED)

    def plausibility_failed(
        self, t_s: float, reason: Reason, value: float, limit: float, *, reversed_direction: bool
    ) -> None:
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
        if fresh:
            self._last_fresh_t_s = t_s
            self._seen_sample = True
        self.feedback_age_s = feedback_age_s if feedback_age_s >= 0.0 else t_s - self._last_fresh_t_s
        self._current_a = current_a
        if st is S.ESTOP or st is S.FAULT:
            self._observe_latched(t_s, fresh, theta_rad, dtheta_rad_s, phase)
            return
        # --- watchdogs, in order of severity; the first that trips ends the tick -------------------
        if self._check_feedback(t_s, st, fresh, feedback_lag_s):
            return
        if self._check_drive(t_s, st, phase, fault_code, emcy_count, bus_ok):
            return
        if self._check_loop(t_s, overrun_streak, theta_rad, dtheta_rad_s, current_a):
            return
        self._theta_rad = theta_rad
        self._dtheta_rad_s = dtheta_rad_s
        if (st is S.HOLDING or st is S.EXERCISING or st is S.STOPPING) and self._check_powered(
            t_s, st, theta_rad, dtheta_rad_s, current_a, phase, ff_estimator_diverged
        ):
            return
        # --- progress -------------------------------------------------------------------------------
        if st is S.ENABLING:
            self._progress_enabling(t_s, phase, theta_rad)
        elif st is S.STOPPING:
            self._progress_stopping(t_s, phase)

    @realtime
    def _observe_latched(
        self, t_s: float, fresh: bool, theta_rad: float, dtheta_rad_s: float, phase: DrivePhase
    ) -> None:
        """FAULT / ESTOP: keep the hold angle current, and finish (or time out) an acknowledgement."""
        lim = self.limits
        if fresh and math.isfinite(theta_rad) and math.isfinite(dtheta_rad_s):
            self._theta_rad = theta_rad  # ack_fault resumes the hold HERE: keep it current
            self._dtheta_rad_s = dtheta_rad_s
        if self._recover_t_s < math.inf:  # an acknowledgement waits for the drive to come back
            if fresh and t_s > self._recover_t_s and phase is not DrivePhase.OFFLINE:
                self._finish_ack(t_s, phase)
            elif t_s - self._recover_t_s > lim.enable_timeout_s:
                self._event(t_s, Reason.RECOVERY_FAILED, t_s - self._recover_t_s, lim.enable_timeout_s)
                self._recover_t_s = math.inf

    @realtime
    def _check_feedback(self, t_s: float, st: SupervisorState, fresh: bool, feedback_lag_s: float) -> bool:
        """Stale feedback, TPDO timeout, late feedback, sustained late feedback -> FAULT (True if tripped)."""
        lim = self.limits
        age = t_s - self._last_fresh_t_s
        hot = (st is S.HOLDING or st is S.EXERCISING or (st is S.STOPPING and not self._stop_ramp_done)) or (
            st is S.ENABLING and self.resuming
        )
        if hot and self.feedback_age_s > lim.stale_feedback_s:
            self._go(t_s, S.FAULT, Reason.STALE_FEEDBACK, self.feedback_age_s, lim.stale_feedback_s)
            return True
        if age > lim.tpdo_timeout_s:
            self._go(t_s, S.FAULT, Reason.TPDO_TIMEOUT, age, lim.tpdo_timeout_s)
            return True
        if hot and feedback_lag_s > lim.max_feedback_lag_s:
            self._go(t_s, S.FAULT, Reason.FEEDBACK_LATE, feedback_lag_s, lim.max_feedback_lag_s)
            return True
        if hot and fresh:  # sustained late feedback: every sample late, samples still arriving
            if not feedback_lag_s >= lim.latency_lag_s:  # not "<": a NaN lag resets the count
                self._late_n = 0
                return False
            self._late_n += 1
            if self._late_n >= lim.latency_samples:
                self._go(t_s, S.FAULT, Reason.FEEDBACK_LATE_SUSTAINED, feedback_lag_s, lim.latency_lag_s)
                return True
        return False

    @realtime
    def _check_drive(
        self,
        t_s: float,
        st: SupervisorState,
        phase: DrivePhase,
        fault_code: int,
        emcy_count: int,
        bus_ok: bool,
    ) -> bool:
        """Bus error, drive FAULT (except just after an acknowledgement), new EMCY -> FAULT (True if tripped)."""
        lim = self.limits
        if not bus_ok:
            self._go(t_s, S.FAULT, Reason.BUS_ERROR)
            return True
        if phase is DrivePhase.FAULT and not (st is S.IDLE and t_s - self._ack_t_s <= lim.enable_timeout_s):
            self._go(t_s, S.FAULT, Reason.DRIVE_FAULT, float(fault_code), 1.0 if lim.holding_brake else 0.0)
            return True
        if self._emcy_count >= 0 and emcy_count > self._emcy_count and fault_code != 0:
            self._emcy_count = emcy_count
            self._go(t_s, S.FAULT, Reason.DRIVE_EMCY, float(fault_code))
            return True
        self._emcy_count = emcy_count
        return False

    @realtime
    def _check_loop(
        self, t_s: float, overrun_streak: int, theta_rad: float, dtheta_rad_s: float, current_a: float
    ) -> bool:
        """Missed deadlines in a row, a non-finite measured state -> FAULT (True if tripped)."""
        lim = self.limits
        if overrun_streak >= lim.max_overrun_streak:
            self._go(
                t_s, S.FAULT, Reason.OVERRUN_STREAK, float(overrun_streak), float(lim.max_overrun_streak)
            )
            return True
        if not (math.isfinite(theta_rad) and math.isfinite(dtheta_rad_s) and math.isfinite(current_a)):
            self._go(t_s, S.FAULT, Reason.NON_FINITE_STATE)
            return True
        return False

    @realtime
    def _check_powered(
        self,
        t_s: float,
        st: SupervisorState,
        theta_rad: float,
        dtheta_rad_s: float,
        current_a: float,
        phase: DrivePhase,
        ff_estimator_diverged: bool,
    ) -> bool:
        """While the drive is powered (HOLDING, EXERCISING, STOPPING): the enable, the range of
        motion, the velocity, the current and the feed-forward's estimator (True if tripped)."""
        if phase is not DrivePhase.ENABLED and not (st is S.STOPPING and self._stop_ramp_done):
            self._go(t_s, S.FAULT, Reason.DRIVE_LOST_ENABLE)
            return True
        return (
            self._check_motion(t_s, theta_rad, dtheta_rad_s)
            or self._check_current(t_s, current_a)
            or self._check_estimator(t_s, st, ff_estimator_diverged)
        )

    @realtime
    def _check_motion(self, t_s: float, theta_rad: float, dtheta_rad_s: float) -> bool:
        """Measured angle outside the ROM + margin (not while ramping out), |velocity| too high -> FAULT."""
        lim = self.limits
        lo = lim.rom_min_rad - lim.rom_margin_rad
        hi = lim.rom_max_rad + lim.rom_margin_rad
        if not self._ramping:  # released arms settle on their rest: not a ROM fault
            if theta_rad < lo:
                self._go(t_s, S.FAULT, Reason.ROM_EXCEEDED, theta_rad, lo)
                return True
            if theta_rad > hi:
                self._go(t_s, S.FAULT, Reason.ROM_EXCEEDED, theta_rad, hi)
                return True
        if abs(dtheta_rad_s) > lim.max_velocity_rad_s:
            self._go(t_s, S.FAULT, Reason.VELOCITY_EXCEEDED, abs(dtheta_rad_s), lim.max_velocity_rad_s)
            return True
        return False

    @realtime
    def _check_current(self, t_s: float, current_a: float) -> bool:
        """|measured current| above ``fault_current_a`` for ``fault_current_s`` -> FAULT."""
        lim = self.limits
        if not abs(current_a) > lim.fault_current_a:
            self._over_current_s = 0.0
            return False
        self._over_current_s += self.dt_s
        if self._over_current_s >= lim.fault_current_s:
            self._go(t_s, S.FAULT, Reason.CURRENT_EXCEEDED, abs(current_a), lim.fault_current_a)
            return True
        return False

    @realtime
    def _check_estimator(self, t_s: float, st: SupervisorState, ff_estimator_diverged: bool) -> bool:
        """The feed-forward's estimator diverged (first time): warn, and FAULT or STOPPING per config."""
        if not ff_estimator_diverged or self._ff_diverged_seen:
            return False
        self._ff_diverged_seen = True
        self.warnings += 1
        act = self.limits.on_estimator_divergence
        if act == "fault":
            self._go(t_s, S.FAULT, Reason.ESTIMATOR_DIVERGED)
            return True
        if act == "stop" and st is not S.STOPPING:
            self._go(t_s, S.STOPPING, Reason.ESTIMATOR_DIVERGED)
            return True
        return False

    @realtime
    def _progress_enabling(self, t_s: float, phase: DrivePhase, theta_rad: float) -> None:
        """ENABLING: to HOLDING (and on to EXERCISING if pending) once the drive is enabled, or time out."""
        lim = self.limits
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

    @realtime
    def _progress_stopping(self, t_s: float, phase: DrivePhase) -> None:
        """STOPPING: ramp out where the arm is after ``stop_timeout_s``; once the ramp-out is done,
        ask to disable, then to IDLE when the drive is off (or FAULT after ``disable_timeout_s``)."""
        lim = self.limits
        if not self._ramping and t_s - self.t_state_s > lim.stop_timeout_s:
            self._ramping = True
            self.warnings += 1
        if not self._stop_ramp_done:
            if self.torque_gain <= 0.0:
                self._stop_ramp_done = True
                self._stop_done_t_s = t_s
                self.drive_request = DriveRequest.DISABLE
        elif phase is not DrivePhase.ENABLED and phase is not DrivePhase.ENABLING:
            self._go(t_s, S.IDLE, Reason.STOPPED)
        elif t_s - self._stop_done_t_s > lim.disable_timeout_s:
            self._go(t_s, S.FAULT, Reason.DISABLE_TIMEOUT, t_s - self._stop_done_t_s, lim.disable_timeout_s)

    @realtime
    def limit(
        self, t_s: float, torque_nm: float, offset_nm: float, theta_ref_rad: float, theta_rad: float
    ) -> None:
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
        if not (
            st is S.HOLDING or st is S.EXERCISING or st is S.STOPPING or (st is S.ENABLING and self.resuming)
        ) or (st is S.STOPPING and self._stop_ramp_done):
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
            # bumpless from the drive's own hold: what its quick stop holds the arm with beyond
            # the model's offset and the PID (the patient's gravity the feed-forward does not
            # carry yet, friction) is carried on, then ramped out over RESUME_BIAS_S
            bias = self._prev_cmd_nm - (off + torque_nm * self.torque_gain)
            cap = self._torque_max_nm
            bias = cap if bias > cap else (-cap if bias < -cap else bias)
            self._resume_bias_nm = bias
            self._resume_bias_step_nm = abs(bias) * self.dt_s / RESUME_BIAS_S
            prev = off + bias
        rb = self._resume_bias_nm
        if rb != 0.0:
            if st is not S.HOLDING and not (st is S.ENABLING and self.resuming):
                rb = 0.0
            elif rb > 0.0:
                rb = rb - self._resume_bias_step_nm if rb > self._resume_bias_step_nm else 0.0
            else:
                rb = rb + self._resume_bias_step_nm if rb < -self._resume_bias_step_nm else 0.0
            self._resume_bias_nm = rb
            off += rb
        d = self._ff_step_nm
        if off > prev + d:
            off = prev + d
            sat = True
        elif off < prev - d:
            off = prev - d
            sat = True
        tq = torque_nm * self.torque_gain
        # slew limit on the total command (what the exercise can need; measured: docs/lab/safety.md)
        pc = self._prev_cmd_nm
        ds = self._slew_nm
        if tq + off > pc + ds:
            tq = pc + ds - off
            sat = True
        elif tq + off < pc - ds:
            tq = pc - ds - off
            sat = True
        tmax = self._torque_max_nm
        if self.yielding and st is S.HOLDING:
            tmax += self._yield_extra_nm
            if tmax > self._torque_cap_nm:
                tmax = self._torque_cap_nm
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
                self.plausibility_failed(
                    t_s,
                    Reason.IMPLAUSIBLE_SATURATED,
                    self._sat_s,
                    lim.saturation_fault_s,
                    reversed_direction=False,
                )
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
    def reason_text(
        self, reason: Reason | None = None, value: float | None = None, limit: float | None = None
    ) -> str:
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
        return reason.value.format(
            value=value if reason.name not in ("DRIVE_FAULT", "DRIVE_EMCY") else int(value),
            limit=limit,
            state=state.name,
            value_ms=value * 1e3,
            limit_ms=limit * 1e3,
            phase=phase,
            brake=(
                "the holding brake holds the arm"
                if limit >= 1.0
                else "no holding brake fitted, the arm is NOT held: support it"
            ),
        )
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
