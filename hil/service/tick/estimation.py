"""Stage 3, estimators and feed-forward: W = [J_H, m_H g r_H] from x = [ddtheta, cos theta] and y_k,
then the trust gate and ramp on the feeding estimator's estimate -> tau_ff_h.

The estimators run on a fresh sample while the arm is powered (HOLDING, EXERCISING), after the
warm-up and outside a hold-off (an irregular sample or SYNC interval, a tracking error beyond
``estimators.max_tracking_error_rad`` on the reference regressor).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["estimate", "feedforward"]


@realtime
def estimate(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.est_update``; on the reference regressor ``fr.ddtheta_rad_s2`` becomes the reference
    acceleration that acted during the last step."""
    t = fr.t_s
    state = svc.sup.state
    powered = state is S.HOLDING or state is S.EXERCISING
    est_update = (
        fr.fresh
        and powered
        and (t - svc._enabled_t_s) >= svc._warmup_s
        and not svc.holdoff.active(t)
        and svc.interaction.learning  # held while the patient is active (hil/service/tick/interaction.py)
    )
    ddtheta = fr.ddtheta_rad_s2
    if svc._reg_ref:
        # the reference acceleration of the command that acted during the last step; valid
        # only while the PID tracks the reference
        ddtheta = svc._ddref_applied
        # the filter's (coasted) angle: the held measurement would pause on every stale tick
        e = svc.theta_ref_rad - svc.filter.theta_rad
        if (e > svc._track_gate or e < -svc._track_gate) and powered:
            svc.untracked_samples += 1
            svc.holdoff.hold(t)
            est_update = False
    svc._ddref_used = fr.ddref_used_rad_s2 = (
        svc._ddref_applied
    )  # recorded: replay feeds kalman_iv the same instrument
    if est_update:
        cos_th = fr.cos_theta
        y = fr.y_nm
        dtheta = fr.dtheta_rad_s
        ddref = svc._ddref_applied
        for est in svc.estimators:  # velocity and reference: kalman_iv's reversal gate and instrument
            est.update(ddtheta, cos_th, y, dtheta, ddref)
        svc.est_updates += 1
    fr.ddtheta_rad_s2 = ddtheta
    fr.est_update = est_update


@realtime
def feedforward(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.ff_h_nm`` and ``fr.diverged``: the feed-forward from the feeding estimator, if any."""
    fe = svc.ff_estimator
    if fe is not None:
        state = svc.sup.state
        ff = svc.ff
        ffh = ff.update(
            fr.theta_rad,
            fr.ddtheta_rad_s2,
            fe.j_h_kgm2,
            fe.g_h_nm,
            fe.var_j_h,
            fe.var_g_h,
            fe.diverged,
            state is S.HOLDING or state is S.EXERCISING or state is S.STOPPING,
        )
        diverged = fe.diverged or ff.diverged_latched
    else:
        ffh = 0.0
        diverged = False
    svc.ff_h_nm = ffh
    fr.ff_h_nm = ffh
    fr.diverged = diverged
