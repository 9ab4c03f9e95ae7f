"""Stage 5, reference and PID: the reference for the state (hold, exercise on its warped clock,
the plausibility check's move, the lowering to rest), the PID on it, and the supervisor's limits,
the one place they apply -> target torque and offset.

On a tick with no fresh sample while torque is commanded: a bounded hold, no feedback on
extrapolated state; gravity at the last measured angle and the last PID torque decaying to zero
over at most ``STALE_PID_DECAY_S``, until the supervisor quick-stops.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.errors import NonFiniteError
from hil.service.safety import TORQUE_STATES
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame
from hil.service.tick.interaction import exercise_torque

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["pid_torque", "reference"]

#: TORQUE_STATES by the state's value (a str hashes from its cache; an Enum member's ``__hash__``
#: is a Python call, about 0.2 us, every tick).
_TORQUE_VALUES = frozenset(st._value_ for st in TORQUE_STATES)


@realtime
def reference(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.ref_rad``, ``fr.dref_rad_s``, ``fr.ddref_rad_s2`` and ``fr.hold_like``."""
    state = fr.state
    run = svc.runner
    pl = svc.plaus
    fr.hold_like = hold_like = (
        state is S.ENABLING and svc.sup.resuming
    )  # resuming a hold from the drive's quick stop
    if pl.active and (state is not S.HOLDING or run.active):
        pl.cancel()
    if state is S.HOLDING and pl.active:
        _plausibility_step(svc, fr)
    if state is S.STOPPING and not run.active:
        _lowering(svc, fr)
    elif state is S.EXERCISING or ((state is S.HOLDING or state is S.STOPPING) and run.active):
        _exercise(svc, fr)
    elif state is S.HOLDING and pl.active:
        fr.ref_rad = pl.theta_ref_rad
        fr.dref_rad_s = pl.dtheta_ref_rad_s
        fr.ddref_rad_s2 = pl.ddtheta_ref_rad_s2
    else:
        fr.ref_rad = (
            svc.hold_rad if (state is S.HOLDING or state is S.STOPPING or hold_like) else fr.theta_rad
        )
        fr.dref_rad_s = 0.0
        fr.ddref_rad_s2 = 0.0
    if svc.interaction.yielded:
        svc.hold_rad = fr.theta_rad  # the compliant hold follows the arm; a stiff hold starts there
    svc.theta_ref_rad = fr.ref_rad
    svc.dtheta_ref_rad_s = fr.dref_rad_s
    svc._ddref_applied = svc.ddtheta_ref_rad_s2  # computed last tick: acts during this step
    svc.ddtheta_ref_rad_s2 = fr.ddref_rad_s2


@realtime
def _plausibility_step(svc: ServiceView, fr: TickFrame) -> None:
    """The plausibility check at enable moves the hold angle; its verdict goes to the supervisor."""
    pl = svc.plaus
    fresh = fr.fresh
    st = fr.st
    pl.step(
        fr.elapsed_s,
        fr.theta_rad,
        st.velocity_rad_s,
        svc.torque_nm + svc.offset_nm,
        (svc.dt_s if svc.lockstep else svc._sample_dt_s) if fresh else 0.0,
        fr.current_a,
    )
    svc.hold_rad = pl.theta_ref_rad
    if pl.verdict is not None:
        svc._plausibility_verdict(fr.t_s)


@realtime
def _lowering(svc: ServiceView, fr: TickFrame) -> None:
    """STOPPING with no exercise: the minimum-jerk move to the rest angle, then the ramp-out."""
    low = svc.lowering
    if not low.active and not low.done:
        low.begin(svc.hold_rad, svc._rest_rad, svc._stop_speed)
    low.step(fr.elapsed_s)
    fr.ref_rad = low.theta_ref_rad
    fr.dref_rad_s = low.dtheta_ref_rad_s
    fr.ddref_rad_s2 = low.ddtheta_ref_rad_s2
    sup = svc.sup
    if low.done and not sup.ramping_out:
        sup.begin_ramp_out(fr.t_s)


@realtime
def _exercise(svc: ServiceView, fr: TickFrame) -> None:
    """The exercise on its warped clock (slowing to a stop when STOPPING)."""
    state = fr.state
    run = svc.runner
    if state is S.STOPPING and not run.stopping:
        run.stop()
    run.step(fr.elapsed_s)
    ref = run.theta_ref_rad
    fr.ref_rad = ref
    fr.dref_rad_s = run.dtheta_ref_rad_s
    fr.ddref_rad_s2 = run.ddtheta_ref_rad_s2
    if run.done:
        # where the robot tracked, the end of the trajectory; where the patient moved the arm, the arm
        svc.hold_rad = ref if svc.interaction.tracks else fr.theta_rad
        if state is S.EXERCISING:
            svc.sup.exercise_finished(fr.t_s, float(run.traj.repetitions_done))


@realtime
def pid_torque(svc: ServiceView, fr: TickFrame) -> None:
    """The PID's torque and the gravity offset, limited by the supervisor -> ``fr.offset_nm``,
    ``svc.torque_nm``, ``svc.offset_nm``, ``svc.current_ref_a``."""
    state = fr.state
    theta = fr.theta_rad
    ref = fr.ref_rad
    torque = 0.0
    offset = 0.0
    fr.limit_ref_rad = ref
    if state._value_ in _TORQUE_VALUES or fr.hold_like:
        if not fr.fresh and svc._have_meas:
            # stale: a bounded hold, no feedback on extrapolated state; gravity at the last
            # measured angle, the last PID torque decaying to zero over stale_feedback_s, then
            # the supervisor quick-stops
            k = 1.0 - fr.fb_age_s / svc._stale_s
            torque = svc._pid_tq_nm * k if k > 0.0 else 0.0
        else:
            law = exercise_torque(svc, fr)  # the exercise's own control law, or NaN: the PID's
            if law == law:
                torque = law
            else:
                try:
                    a_ref = svc.pid.update(ref, fr.dref_rad_s, theta, fr.dtheta_rad_s, fr.ddref_rad_s2)
                    torque = svc._j_model * a_ref
                except NonFiniteError:
                    torque = math.nan  # the supervisor turns it into FAULT and a zero command
            svc._pid_tq_nm = torque
        if svc.interaction.yielded:  # holding compliantly: the arm's whole gravity supported
            ff = svc.ff
            offset = (svc._g_r + ff.gain * ff.g_h_used_nm) * fr.cos_theta
        else:
            offset = svc._g_r * fr.cos_theta + fr.ff_h_nm
    sup = svc.sup
    sup.limit(fr.t_s, torque, offset, fr.limit_ref_rad, theta)
    tq = sup.torque_nm
    off = sup.offset_nm
    svc.torque_nm = tq
    svc.offset_nm = off
    svc.current_ref_a = fr.current_ref_a = (tq + off) / svc._k_t
    fr.offset_nm = off
