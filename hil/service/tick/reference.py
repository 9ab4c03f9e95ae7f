"""Stage 5, reference and PID: the reference for the state (hold, exercise on its warped clock,
the plausibility check's move, the lowering to rest), the PID on it, and the supervisor's limits,
the one place they apply -> target torque and offset.

On a tick with no fresh sample while torque is commanded: a bounded hold, no feedback on
extrapolated state; gravity at the last measured angle and the last PID torque decaying to zero
over at most ``STALE_PID_DECAY_S``, until the supervisor quick-stops.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from hil.core.hotpath import realtime
from hil.errors import NonFiniteError
from hil.service.safety import TORQUE_STATES
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame
from hil.service.tick.interaction import PatientTorque

__all__ = ["PidTorque", "Reference"]

#: TORQUE_STATES by the state's value (a str hashes from its cache; an Enum member's ``__hash__``
#: is a Python call, about 0.2 us, every tick).
_TORQUE_VALUES = frozenset(st._value_ for st in TORQUE_STATES)


class PidTorque:
    """The PID stage: the exercise's control law or the PID on the reference, the gravity offset,
    the supervisor's limits (the one place they apply).

    Args:
        sup, pid, ff, ia: The supervisor, the PID, the feed-forward, the patient in the loop.
        patient: The patient-in-the-loop stage (its control law, :meth:`PatientTorque.exercise_torque`).
        j_model_kgm2, g_r_nm, k_t_nm_per_a: The robot's inertia, gravity torque, torque constant.
        stale_s: The last PID torque decays to zero over this while the feedback is stale (s).

    Attributes:
        torque_nm, offset_nm: The limited torque and offset of the last tick (N m).
        current_ref_a: The motor current they command (A).
        pid_tq_nm: The last PID torque computed from a fresh sample (decays while stale) (N m).
    """

    __slots__ = (
        "sup",
        "pid",
        "ff",
        "ia",
        "patient",
        "j_model",
        "g_r",
        "k_t",
        "stale_s",
        "torque_nm",
        "offset_nm",
        "current_ref_a",
        "pid_tq_nm",
    )

    name = "pid_torque"

    def __init__(
        self,
        *,
        sup: Any,
        pid: Any,
        ff: Any,
        ia: Any,
        patient: PatientTorque,
        j_model_kgm2: float,
        g_r_nm: float,
        k_t_nm_per_a: float,
        stale_s: float,
    ) -> None:
        self.sup = sup
        self.pid = pid
        self.ff = ff
        self.ia = ia
        self.patient = patient
        self.j_model = j_model_kgm2
        self.g_r = g_r_nm
        self.k_t = k_t_nm_per_a
        self.stale_s = stale_s
        self.torque_nm = 0.0
        self.offset_nm = 0.0
        self.current_ref_a = 0.0
        self.pid_tq_nm = 0.0

    @realtime
    def update(self, fr: TickFrame) -> None:
        """The PID's torque and the gravity offset, limited by the supervisor -> ``fr.offset_nm``,
        ``torque_nm``, ``offset_nm``, ``current_ref_a``."""
        state = fr.state
        theta = fr.theta_rad
        ref = fr.ref_rad
        torque = 0.0
        offset = 0.0
        fr.limit_ref_rad = ref
        if state._value_ in _TORQUE_VALUES or fr.hold_like:
            if not fr.fresh and fr.have_meas:
                # stale: a bounded hold, no feedback on extrapolated state; gravity at the last
                # measured angle, the last PID torque decaying to zero over stale_feedback_s, then
                # the supervisor quick-stops
                k = 1.0 - fr.fb_age_s / self.stale_s
                torque = self.pid_tq_nm * k if k > 0.0 else 0.0
            else:
                law = self.patient.exercise_torque(fr)  # the exercise's own control law, or NaN: the PID's
                if law == law:
                    torque = law
                else:
                    try:
                        a_ref = self.pid.update(ref, fr.dref_rad_s, theta, fr.dtheta_rad_s, fr.ddref_rad_s2)
                        torque = self.j_model * a_ref
                    except NonFiniteError:
                        torque = math.nan  # the supervisor turns it into FAULT and a zero command
                self.pid_tq_nm = torque
            if self.ia.yielded:  # holding compliantly: the arm's whole gravity supported
                ff = self.ff
                offset = (self.g_r + ff.gain * ff.g_h_used_nm) * fr.cos_theta
            else:
                offset = self.g_r * fr.cos_theta + fr.ff_h_nm
        sup = self.sup
        sup.limit(fr.t_s, torque, offset, fr.limit_ref_rad, theta)
        tq = sup.torque_nm
        off = sup.offset_nm
        self.torque_nm = tq
        self.offset_nm = off
        self.current_ref_a = fr.current_ref_a = (tq + off) / self.k_t
        fr.offset_nm = off


class Reference:
    """The reference stage: the reference for the state (hold, exercise, plausibility move,
    lowering to rest).

    Args:
        sup, runner, plaus, lowering, ia: The supervisor, the exercise runner, the plausibility
            check, the lowering move, the patient in the loop.
        out: The PID stage (its limited torque and offset of the last tick drive the plausibility
            check).
        dt_s, lockstep: The period (s); lockstep (the sample interval is then the period).
        rest_rad, stop_speed_rad_s: Where the lowering goes, and how fast (rad, rad/s).
        on_plausibility_verdict: The service's cold path once the plausibility check has ended.

    Attributes:
        hold_rad: The angle held in HOLDING and where STOPPING lowers from (rad); the cold paths
            (a reseed, a yield, a transition) set it too.
        theta_ref_rad, dtheta_ref_rad_s, ddtheta_ref_rad_s2: The last tick's reference.
        ddref_applied_rad_s2: The reference acceleration of the command that acted during this
            step (computed the tick before): the estimators' regressor on the reference.
    """

    __slots__ = (
        "sup",
        "runner",
        "plaus",
        "lowering",
        "ia",
        "out",
        "dt_s",
        "lockstep",
        "rest_rad",
        "stop_speed",
        "on_plausibility_verdict",
        "hold_rad",
        "theta_ref_rad",
        "dtheta_ref_rad_s",
        "ddtheta_ref_rad_s2",
        "ddref_applied_rad_s2",
    )

    name = "reference"

    def __init__(
        self,
        *,
        sup: Any,
        runner: Any,
        plaus: Any,
        lowering: Any,
        ia: Any,
        out: PidTorque,
        dt_s: float,
        lockstep: bool,
        rest_rad: float,
        stop_speed_rad_s: float,
        on_plausibility_verdict: Callable[[float], None],
    ) -> None:
        self.sup = sup
        self.runner = runner
        self.plaus = plaus
        self.lowering = lowering
        self.ia = ia
        self.out = out
        self.dt_s = dt_s
        self.lockstep = lockstep
        self.rest_rad = rest_rad
        self.stop_speed = stop_speed_rad_s
        self.on_plausibility_verdict = on_plausibility_verdict
        self.hold_rad = 0.0
        self.theta_ref_rad = 0.0
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0
        self.ddref_applied_rad_s2 = 0.0

    @realtime
    def update(self, fr: TickFrame) -> None:
        """``fr.ref_rad``, ``fr.dref_rad_s``, ``fr.ddref_rad_s2`` and ``fr.hold_like``."""
        state = fr.state
        run = self.runner
        pl = self.plaus
        fr.hold_like = hold_like = (
            state is S.ENABLING and self.sup.resuming
        )  # resuming a hold from the drive's quick stop
        if pl.active and (state is not S.HOLDING or run.active):
            pl.cancel()
        if state is S.HOLDING and pl.active:
            self._plausibility_step(fr)
        if state is S.STOPPING and not run.active:
            self._lowering(fr)
        elif state is S.EXERCISING or ((state is S.HOLDING or state is S.STOPPING) and run.active):
            self._exercise(fr)
        elif state is S.HOLDING and pl.active:
            fr.ref_rad = pl.theta_ref_rad
            fr.dref_rad_s = pl.dtheta_ref_rad_s
            fr.ddref_rad_s2 = pl.ddtheta_ref_rad_s2
        else:
            fr.ref_rad = (
                self.hold_rad if (state is S.HOLDING or state is S.STOPPING or hold_like) else fr.theta_rad
            )
            fr.dref_rad_s = 0.0
            fr.ddref_rad_s2 = 0.0
        if self.ia.yielded:
            self.hold_rad = fr.theta_rad  # the compliant hold follows the arm; a stiff hold starts there
        self.theta_ref_rad = fr.ref_rad
        self.dtheta_ref_rad_s = fr.dref_rad_s
        self.ddref_applied_rad_s2 = self.ddtheta_ref_rad_s2  # computed last tick: acts during this step
        self.ddtheta_ref_rad_s2 = fr.ddref_rad_s2

    @realtime
    def _plausibility_step(self, fr: TickFrame) -> None:
        """The plausibility check at enable moves the hold angle; its verdict goes to the supervisor."""
        pl = self.plaus
        fresh = fr.fresh
        st = fr.st
        pl.step(
            fr.elapsed_s,
            fr.theta_rad,
            st.velocity_rad_s,
            self.out.torque_nm + self.out.offset_nm,
            (self.dt_s if self.lockstep else fr.sample_dt_s) if fresh else 0.0,
            fr.current_a,
        )
        self.hold_rad = pl.theta_ref_rad
        if pl.verdict is not None:
            self.on_plausibility_verdict(fr.t_s)

    @realtime
    def _lowering(self, fr: TickFrame) -> None:
        """STOPPING with no exercise: the minimum-jerk move to the rest angle, then the ramp-out."""
        low = self.lowering
        if not low.active and not low.done:
            low.begin(self.hold_rad, self.rest_rad, self.stop_speed)
        low.step(fr.elapsed_s)
        fr.ref_rad = low.theta_ref_rad
        fr.dref_rad_s = low.dtheta_ref_rad_s
        fr.ddref_rad_s2 = low.ddtheta_ref_rad_s2
        sup = self.sup
        if low.done and not sup.ramping_out:
            sup.begin_ramp_out(fr.t_s)

    @realtime
    def _exercise(self, fr: TickFrame) -> None:
        """The exercise on its warped clock (slowing to a stop when STOPPING)."""
        state = fr.state
        run = self.runner
        if state is S.STOPPING and not run.stopping:
            run.stop()
        run.step(fr.elapsed_s)
        ref = run.theta_ref_rad
        fr.ref_rad = ref
        fr.dref_rad_s = run.dtheta_ref_rad_s
        fr.ddref_rad_s2 = run.ddtheta_ref_rad_s2
        if run.done:
            # where the robot tracked, the end of the trajectory; where the patient moved the arm, the arm
            self.hold_rad = ref if self.ia.tracks else fr.theta_rad
            if state is S.EXERCISING:
                self.sup.exercise_finished(fr.t_s, float(run.traj.repetitions_done))
