"""Stage 3, estimators and feed-forward: W = [J_H, m_H g r_H] from x = [ddtheta, cos theta] and y_k,
then the trust gate and ramp on the feeding estimator's estimate -> tau_ff_h.

The estimators run on a fresh sample while the arm is powered (HOLDING, EXERCISING), after the
warm-up and outside a hold-off (an irregular sample or SYNC interval, a tracking error beyond
``estimators.max_tracking_error_rad`` on the reference regressor).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from hil.core.hotpath import realtime
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame
from hil.service.tick.holdoff import Holdoff
from hil.service.tick.reference import Reference

__all__ = ["Estimate", "FeedForward"]


class Estimate:
    """The estimation stage: every estimator updated on a sample that may teach it.

    Args:
        sup, ia, filt: The supervisor, the patient in the loop (``learning``), the state filter.
        estimators: Every estimator, updated alike.
        holdoff: The estimators' pause (this stage starts one on a tracking error, and asks it).
        reference: The reference stage: the reference the arm should track, and the reference
            acceleration that acted during this step (the regressor on ``reference``).
        warmup_s: No update for this long after the drive is enabled (s).
        track_gate_rad: On the reference regressor, a tracking error beyond this pauses (rad).
        reg_ref: The regressor is the reference acceleration (``estimators.regressor``).

    Attributes:
        est_updates: Ticks the estimators were updated on.
        untracked_samples: Samples paused for a tracking error.
        ddref_used_rad_s2: The reference acceleration given to the estimators this tick (rad/s^2).
        enabled_t_s: When the drive last left ENABLING (:meth:`on_state_change`) (s).
    """

    __slots__ = (
        "sup",
        "ia",
        "filt",
        "estimators",
        "holdoff",
        "reference",
        "warmup_s",
        "track_gate",
        "reg_ref",
        "est_updates",
        "untracked_samples",
        "ddref_used_rad_s2",
        "enabled_t_s",
    )

    name = "estimate"

    def __init__(
        self,
        *,
        sup: Any,
        ia: Any,
        filt: Any,
        estimators: Sequence[Any],
        holdoff: Holdoff,
        reference: Reference,
        warmup_s: float,
        track_gate_rad: float,
        reg_ref: bool,
    ) -> None:
        self.sup = sup
        self.ia = ia
        self.filt = filt
        self.estimators = estimators
        self.holdoff = holdoff
        self.reference = reference
        self.warmup_s = warmup_s
        self.track_gate = track_gate_rad
        self.reg_ref = reg_ref
        self.est_updates = 0
        self.untracked_samples = 0
        self.ddref_used_rad_s2 = 0.0
        self.enabled_t_s = -math.inf

    def on_state_change(self, frm: S, to: S, t_s: float) -> None:
        """A transition (off the tick's hot path): leaving ENABLING starts the warm-up."""
        if frm is S.ENABLING:
            self.enabled_t_s = t_s

    @realtime
    def update(self, fr: TickFrame) -> None:
        """``fr.est_update``; on the reference regressor ``fr.ddtheta_rad_s2`` becomes the reference
        acceleration that acted during the last step."""
        t = fr.t_s
        state = self.sup.state
        powered = state is S.HOLDING or state is S.EXERCISING
        est_update = (
            fr.fresh
            and powered
            and (t - self.enabled_t_s) >= self.warmup_s
            and not self.holdoff.active(t)
            and self.ia.learning  # held while the patient is active (hil/service/tick/interaction.py)
        )
        ddtheta = fr.ddtheta_rad_s2
        ref = self.reference
        if self.reg_ref:
            # the reference acceleration of the command that acted during the last step; valid
            # only while the PID tracks the reference
            ddtheta = ref.ddref_applied_rad_s2
            # the filter's (coasted) angle: the held measurement would pause on every stale tick
            e = ref.theta_ref_rad - self.filt.theta_rad
            if (e > self.track_gate or e < -self.track_gate) and powered:
                self.untracked_samples += 1
                self.holdoff.hold(t)
                est_update = False
        # recorded: replay feeds kalman_iv the same instrument
        self.ddref_used_rad_s2 = fr.ddref_used_rad_s2 = ref.ddref_applied_rad_s2
        if est_update:
            cos_th = fr.cos_theta
            y = fr.y_nm
            dtheta = fr.dtheta_rad_s
            ddref = ref.ddref_applied_rad_s2
            for est in self.estimators:  # velocity and reference: kalman_iv's reversal gate and instrument
                est.update(ddtheta, cos_th, y, dtheta, ddref)
            self.est_updates += 1
        fr.ddtheta_rad_s2 = ddtheta
        fr.est_update = est_update


class FeedForward:
    """The feed-forward stage: the trust gate and ramp on the feeding estimator's estimate.

    Args:
        sup, ff: The supervisor, the gravity feed-forward.
        ff_estimator: The estimator feeding it; None: no feed-forward of the patient.

    Attributes:
        ff_h_nm: The last tick's feed-forward of the human's gravity torque (N m).
    """

    __slots__ = ("sup", "ff", "ff_estimator", "ff_h_nm")

    name = "feedforward"

    def __init__(self, *, sup: Any, ff: Any, ff_estimator: Any) -> None:
        self.sup = sup
        self.ff = ff
        self.ff_estimator = ff_estimator
        self.ff_h_nm = 0.0

    @realtime
    def update(self, fr: TickFrame) -> None:
        """``fr.ff_h_nm`` and ``fr.diverged``: the feed-forward from the feeding estimator, if any."""
        fe = self.ff_estimator
        if fe is not None:
            state = self.sup.state
            ff = self.ff
            ffh = ff.update(
                fr.theta_rad,
                fr.ddtheta_rad_s2,
                fe.j_h_kgm2,
                fe.g_h_nm,
                fe.var_j_h,
                fe.var_g_h,
                fe.diverged,
                state is S.HOLDING
                or state is S.EXERCISING
                or state is S.STOPPING
                or (state is S.ENABLING and self.sup.resuming),
                # latched: the drive's quick stop (0x605A 5..8) may be holding the arm; an
                # acknowledgement resumes that hold with the patient's gravity in full, no ramp
                state is S.FAULT or state is S.ESTOP,
            )
            diverged = fe.diverged or ff.diverged_latched
        else:
            ffh = 0.0
            diverged = False
        self.ff_h_nm = ffh
        fr.ff_h_nm = ffh
        fr.diverged = diverged
