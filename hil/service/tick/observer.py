"""Stage 2, filter and observer: theta, dtheta, ddtheta from the encoder angle, then the RTOB's y_k.

No feedback on extrapolated state: on a tick without a fresh sample the filter coasts, but the
tick works with the last MEASURED angle (``safety.stale_feedback_s`` bounds how long).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.errors import NonFiniteError
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["observer", "state_filter"]


@realtime
def state_filter(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.theta_rad`` and ``fr.fb_age_s`` (the feedback's age): the filter on a fresh sample
    (seeded on the first one), coasting otherwise."""
    filt = svc.filter
    st = fr.st
    fresh = fr.fresh
    try:
        if fresh and svc._first_sample:
            svc._first_sample = False
            filt.reset(st.position_rad)
        elif fresh:
            filt.update(st.position_rad)
        else:
            svc.tpdo_missing += 1
            filt.coast()
    except NonFiniteError:
        svc.tick_errors += 1
    theta = filt.theta_rad
    if fresh:
        svc._fresh_t_s = fr.t_s
        svc._theta_meas = theta
        svc._have_meas = True
        svc._sample_dt_s = st.t_s - svc._sample_t_s if svc._sample_t_s > 0.0 else svc.dt_s
        svc._sample_t_s = st.t_s
    elif svc._have_meas:
        theta = svc._theta_meas  # no feedback on extrapolated state (safety.stale_feedback_s)
    svc.fresh = fresh
    fr.have_meas = svc._have_meas
    fr.sample_dt_s = svc._sample_dt_s
    # Feedback age counted from the SYNC that asked for the missing sample, not from the
    # last sample: a stall of THIS process sends no SYNC, so it does not make feedback stale.
    if fresh or svc.lockstep:
        svc._wait_ns = 0
        fb_age = 0.0
    elif svc._wait_ns:
        fb_age = (time.perf_counter_ns() - svc._wait_ns) * 1e-9
    else:
        fb_age = 0.0
    svc.feedback_age_s = fb_age
    fr.theta_rad = theta
    fr.fb_age_s = fb_age


@realtime
def observer(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.dtheta_rad_s``, ``fr.ddtheta_rad_s2`` (the measured regressor), ``fr.current_a``,
    ``fr.y_nm`` (RTOB, on a fresh sample only) and ``fr.cos_theta``; the range of motion achieved."""
    st = fr.st
    fresh = fr.fresh
    theta = fr.theta_rad
    filt = svc.filter
    dtheta = st.velocity_rad_s if svc._vel_drive else filt.dtheta_rad_s
    if svc._reg_vdiff:
        ddtheta = (dtheta - svc._dtheta_prev) * svc._inv_dt if fresh else svc.ddtheta_rad_s2
        if fresh:
            svc._dtheta_prev = dtheta
    else:
        ddtheta = filt.ddtheta_rad_s2
    svc.theta_rad = theta
    svc.dtheta_rad_s = dtheta
    svc._rom_sample = fr.rom_sample = rom = (
        fresh and svc.sup.state is S.EXERCISING and svc.runner.on_trajectory
    )
    if rom:  # the range of motion achieved: every sample on the exercise's own trajectory
        if theta < svc.rom_achieved_min_rad:
            svc.rom_achieved_min_rad = theta
        if theta > svc.rom_achieved_max_rad:
            svc.rom_achieved_max_rad = theta
    svc.ddtheta_rad_s2 = ddtheta
    cur = st.current_a
    svc.current_a = cur
    y = svc.y_nm
    if fresh:
        y = svc.rtob.update(cur, theta, dtheta)
        svc.y_nm = y
    fr.dtheta_rad_s = dtheta
    fr.ddtheta_rad_s2 = ddtheta
    fr.current_a = cur
    fr.y_nm = y
    fr.cos_theta = math.cos(theta) if math.isfinite(theta) else 0.0
