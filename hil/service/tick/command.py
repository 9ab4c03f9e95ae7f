"""Stage 6, command out: the RPDO with the limited torque and offset; in real time the SYNC too
(lockstep sent it in stage 1), with the check of the SYNC interval.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.errors import HilError
from hil.service.safety import Reason
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.tick.view import ServiceView

__all__ = ["command_out"]


@realtime
def command_out(svc: ServiceView, fr: TickFrame) -> None:
    """Write the command; a bus error faults the supervisor (a zero command from the next tick)."""
    drive = svc.drive
    if TYPE_CHECKING:  # opened: the tick runs only after HilService.open built the drive
        assert drive is not None
    try:
        drive.write(svc.torque_nm, fr.offset_nm)
        if not svc.lockstep:
            drive.send_sync()
            _sync_sent(svc, fr.t_s)
    except HilError:
        svc.tick_errors += 1
        svc.sup.fault(fr.t_s, Reason.BUS_ERROR)


@realtime
def _sync_sent(svc: ServiceView, t: float) -> None:
    sn = svc._sync_ns
    sn[1] = sn[0]
    sn[0] = time.perf_counter_ns()
    if not svc._wait_ns:
        svc._wait_ns = sn[0]
    # A SYNC interval far from the period (this process stalled, or skipped grid
    # points) makes the sample answering this SYNC, and the motion behind it, span
    # the wrong time. Its answer arrives a tick or more later, possibly after a tick
    # with no sample at all, so the pause starts now, when the interval is known:
    # checked on arrival, the newest two SYNCs no longer bracket that sample.
    gap = sn[0] - sn[1]
    if sn[1] and abs(gap - svc._period_ns) > svc._jitter_ns:
        svc.irregular_syncs += 1
        # counted from now, not from the tick's deadline: a stall inside this tick
        # must not use the pause up before the next tick starts
        svc.holdoff.hold(t + (sn[0] - svc.loop.deadline_ns) * 1e-9)
