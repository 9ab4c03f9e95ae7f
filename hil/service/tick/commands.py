"""Stage 8, control: a dead control server noticed, at most a few queued commands answered (rare
and bounded: a command may allocate), the autostart, and the end of the run.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from hil.core.hotpath import realtime
from hil.service.safety import Reason, format_reason
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["MAX_COMMANDS_PER_TICK", "autostart", "control", "control_commands", "end_of_run", "presence"]

MAX_COMMANDS_PER_TICK = 4


@realtime
def control(svc: ServiceView, fr: TickFrame) -> None:
    """Commands from the control socket, the autostart while pending, and the end of the run."""
    ctl = svc.control
    if ctl is not None:
        control_commands(svc, ctl, fr.t_s)
        if svc.sup.state is S.EXERCISING:
            presence(svc, ctl, fr.t_s)
    if svc._autostart_pending:
        autostart(svc, fr)
    end_of_run(svc, fr.t_s)


@realtime
def control_commands(svc: ServiceView, ctl: Any, t: float) -> None:
    """A dead server noticed; at most :data:`MAX_COMMANDS_PER_TICK` commands answered."""
    if not svc._control_dead and not ctl.running:
        svc._on_control_dead(t)
    for _ in range(MAX_COMMANDS_PER_TICK):
        cmd = ctl.poll_command()
        if cmd is None:
            break
        svc._handle_command(cmd, t)


@realtime
def presence(svc: ServiceView, ctl: Any, t: float) -> None:
    """The clinician-presence keepalive (``control.presence``): an exercise a dashboard watches
    is held once no dashboard has been heard for ``control.presence_timeout_s`` (wall clock:
    the dashboard's keepalive is)."""
    now = time.monotonic()
    if svc.presence_armed():
        silent = now - ctl.presence_s
        if silent > svc._presence_timeout_s:
            svc._on_presence_lost(t, silent)


@realtime
def autostart(svc: ServiceView, fr: TickFrame) -> None:
    """``exercise.autostart``: ask for the start once a fresh sample is in, from IDLE."""
    t = fr.t_s
    sup = svc.sup
    if fr.fresh and sup.state is S.IDLE and t > 0.05:
        if svc._presence_rule == "required" and svc.presence_missing(time.monotonic()):
            return  # waits for a clinician's dashboard
        svc._autostart_pending = False
        r = sup.request_start(t)
        if r is Reason.REFUSED_MOVING:
            svc._autostart_pending = True  # wait until the arm has come to rest
        elif r is Reason.REFUSED_BRAKE_TEST or r is Reason.REFUSED_BRAKE_UNTESTED:
            svc.last_error = "autostart refused: " + svc.brake_refusal_text(r)  # hot: ok once
        elif r is not None:
            svc.last_error = "autostart refused: " + format_reason(
                r, fr.theta_rad, 0.0, sup.state
            )  # hot: ok once


@realtime
def end_of_run(svc: ServiceView, t: float) -> None:
    """``duration_s`` over: an orderly stop; the run is done once the stop has come to rest (or timed out)."""
    if svc.duration_s is not None and t >= svc.duration_s and not svc._stop_requested:
        svc.request_stop(Reason.SHUTDOWN)
        svc._signals -= 1
    if svc._stop_requested:
        st_now = svc.sup.state
        if st_now is S.IDLE or st_now is S.FAULT or st_now is S.ESTOP or t >= svc._stop_t_s:
            svc._done = True
