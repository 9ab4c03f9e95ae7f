"""Stage 4, supervisor: a stop request, the watchdogs and the state machine; the drive requests the
supervisor makes are performed here, and a state change sets up what the new state needs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.service.safety import DriveRequest
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["supervise"]


@realtime
def supervise(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.state``: the supervisor's state after this tick's observation."""
    t = fr.t_s
    sup = svc.sup
    drive = svc.drive
    if TYPE_CHECKING:  # opened: the tick runs only after HilService.open built the drive
        assert drive is not None
    st = fr.st
    theta = fr.theta_rad
    if svc._stop_requested:
        svc._handle_stop_request(t)
    sup.observe(
        t,
        fr.fresh,
        theta,
        fr.dtheta_rad_s,
        fr.current_a,
        st.phase,
        st.fault_code,
        st.emcy_count,
        svc.loop.stats.streak,
        fr.diverged,
        drive.bus_ok,
        drive.feedback_lag_periods * svc.dt_s,
        -1.0 if svc.lockstep else fr.fb_age_s,
    )
    # No answer from the drive for a few ticks, in any state: it may not hear our hold or quick
    # stop either (lost RPDOs). Withhold the master heartbeat while that lasts, so that the
    # drive's own heartbeat reaction takes over once it has lasted the consumer time (withheld
    # only once latched, it would be 30 ms later, the drive's last command acting all that time).
    drive.heartbeat_paused = t - svc._fresh_t_s > svc._hb_pause_s
    req = sup.drive_request
    if req is not DriveRequest.NONE or sup.reseed:
        svc._perform_request(req, theta)
    state = sup.state
    if state is not svc._prev_state:
        svc._on_state_change(svc._prev_state, state, t, theta)
        svc._prev_state = state
    fr.state = state
