"""Stage 7, telemetry: one record of this tick into the ring (no I/O: the session writer, a
thread of its own, drains the ring off the tick)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from hil.core.hotpath import realtime
from hil.service.safety import SupervisorState
from hil.service.tick.frame import TickFrame

if TYPE_CHECKING:
    from hil.service.hilservice import HilService

__all__ = ["STATE_CODES", "record"]

STATE_CODES: dict[SupervisorState, float] = {st: float(i) for i, st in enumerate(SupervisorState)}
"""Telemetry ``state_code``: index of the state in :class:`~hil.service.safety.SupervisorState`."""

#: The same codes keyed by the state's value: a str hashes from its cache, where an Enum member's
#: ``__hash__`` is a Python call (about 0.2 us a lookup, every tick).
_CODE_BY_VALUE: dict[str, float] = {st._value_: c for st, c in STATE_CODES.items()}


@realtime
def record(svc: HilService, fr: TickFrame) -> None:
    """Claim a ring slot and fill it in the layout's order (``svc._ix``, ``svc._est_idx``)."""
    ring = svc.ring
    if ring is None:
        return
    ix = svc._ix
    st = fr.st
    row = ring.claim()
    row[ix[0]] = fr.t_s
    row[ix[1]] = svc.loop.tick_index
    row[ix[2]] = fr.theta_rad
    row[ix[3]] = fr.dtheta_rad_s
    row[ix[4]] = fr.ddtheta_rad_s2
    row[ix[5]] = fr.cos_theta
    row[ix[6]] = fr.ref_rad
    row[ix[7]] = svc.current_ref_a
    row[ix[8]] = fr.current_a
    row[ix[9]] = st.torque_nm
    row[ix[10]] = svc.rtob.tau_rec_nm
    row[ix[11]] = fr.y_nm
    row[ix[12]] = 1.0 if fr.est_update else 0.0
    k = 0
    est_idx = svc._est_idx
    for e in svc.estimators:
        a, b, c, d = est_idx[k]
        row[a] = e.j_h_kgm2
        row[b] = e.g_h_nm
        row[c] = e.var_j_h
        row[d] = e.var_g_h
        k += 1  # noqa: SIM113 - enumerate() would allocate an iterator and a tuple per tick
    row[ix[13]] = fr.offset_nm
    ff = svc.ff
    row[ix[14]] = 1.0 if ff.gain > 0.0 else 0.0
    row[ix[15]] = ff.support_eff
    row[ix[16]] = _CODE_BY_VALUE[svc.sup.state._value_]
    stats = svc.loop.stats
    row[ix[17]] = stats.last_wake_ns * 1e-3
    row[ix[18]] = stats.last_cost_ns * 1e-3
    row[ix[19]] = st.statusword
    row[ix[20]] = 1.0 if svc._rom_sample else 0.0
    row[ix[21]] = svc.runner.traj.repetitions_done
    row[ix[22]] = svc._ddref_used
    ia = svc.interaction
    row[ix[23]] = ia.observer.tau_nm
    row[ix[24]] = ia.observer.sigma_nm
    row[ix[25]] = ia.kind
    row[ix[26]] = ia.assist_level
    row[ix[27]] = 0.0 if ia.learning else 1.0
    row[ix[28]] = 1.0 if ia.yielded else 0.0
    ring.commit()
