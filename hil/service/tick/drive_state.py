"""Stage 1, drive state: the tick's time on the deadline grid, then this tick's sample from the drive.

Lockstep: SYNC first, then a bounded wait for the TPDOs that answer it. Real time: whatever
arrived since the last tick (``poll(0.0)``); the SYNC goes out in the command stage.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.errors import HilTimeoutError
from hil.service.safety import Reason
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["clock", "drive_state"]


@realtime
def clock(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.t_s`` and ``fr.elapsed_s``; ``svc.t_s`` advances to this tick."""
    loop = svc.loop
    dt = svc.dt_s
    if svc.lockstep:
        t = (loop.tick_index + 1 + svc._stall_ticks) * dt
    else:
        # the tick's deadline on the grid: advances by exactly (skipped + 1) periods
        if loop.tick_index == 0:
            svc._t0_ns = loop.deadline_ns - loop.period_ns
        t = (loop.deadline_ns - svc._t0_ns) * 1e-9
    if svc.stalls is not None:  # test/benchmark seam: injected stalls (hil/service/stalls.py)
        t = svc.stalls.inject(svc, t)
    # Exercise time follows the deadline grid (skipped grid points included) so the
    # reference runs at wall-clock speed; after a stall it jumps (up to _max_step_s) with it.
    elapsed = t - svc.t_s if t > svc.t_s else dt
    if elapsed > svc._max_step_s:
        elapsed = svc._max_step_s
    svc.t_s = t
    fr.t_s = t
    fr.elapsed_s = elapsed


@realtime
def drive_state(svc: ServiceView, fr: TickFrame) -> None:
    """``fr.st`` and ``fr.fresh``: poll the drive; a lost or late sample is counted, never raised."""
    t = fr.t_s
    drive = svc.drive
    if TYPE_CHECKING:  # opened: the tick runs only after HilService.open built the drive
        assert drive is not None
    try:
        if svc.lockstep:
            drive.send_sync()
            st = drive.poll(svc._lockstep_timeout_s)
        else:
            st = drive.poll(0.0)
    except HilTimeoutError:
        svc.poll_timeouts += 1
        st = drive.state
        if svc.lockstep:
            _lockstep_miss(svc, t)
    except Exception:  # noqa: BLE001 - a transport error the driver did not absorb: no sample this tick
        svc.poll_errors += 1
        svc.tick_errors += 1
        st = drive.state
    else:
        svc._lockstep_misses = 0
    si = st.sample_index
    fresh = si != svc._last_sample
    if fresh and si - svc._last_sample != 1:
        # Irregular sample (one lost, or several at once): the RTOB's one-period model is
        # wrong for it; the estimators pause until it is forgotten. (An irregular SYNC
        # interval starts the same pause when that SYNC is sent, stage 6.)
        svc.irregular_samples += 1
        svc.holdoff.hold(t)
    svc._last_sample = si
    fr.st = st
    fr.fresh = fresh


@realtime
def _lockstep_miss(svc: ServiceView, t: float) -> None:
    # In lockstep no sample means no drive: tick time would crawl (one period per
    # timeout), so the watchdog decides at once, and a run without it ends.
    svc._lockstep_misses += 1
    svc.sup.fault(t, Reason.TPDO_TIMEOUT, svc._lockstep_timeout_s, svc._lockstep_timeout_s)
    if svc._lockstep_misses >= 3:
        svc.last_error = "lockstep: the drive stopped answering SYNC"
        svc._done = True
