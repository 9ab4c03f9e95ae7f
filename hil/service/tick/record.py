"""Stage 7, telemetry: one record of this tick into the ring (no I/O: the session writer, a
thread of its own, drains the ring off the tick).

The record's columns are named: :class:`RecordColumns` resolves every field of the layout to its
index once, at set-up, so the stage writes ``row[c.theta_rad]``; a field of the layout no column
fills, or a column the layout lacks, fails there, not as a silently shifted record.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hil.core.hotpath import realtime
from hil.errors import ConfigError
from hil.service.safety import SupervisorState
from hil.service.telemetry.layout import ESTIMATOR_QUANTITIES, RecordLayout
from hil.service.tick.frame import TickFrame

__all__ = ["STATE_CODES", "Record", "RecordColumns"]

STATE_CODES: dict[SupervisorState, float] = {st: float(i) for i, st in enumerate(SupervisorState)}
"""Telemetry ``state_code``: index of the state in :class:`~hil.service.safety.SupervisorState`."""

#: The same codes keyed by the state's value: a str hashes from its cache, where an Enum member's
#: ``__hash__`` is a Python call (about 0.2 us a lookup, every tick).
_CODE_BY_VALUE: dict[str, float] = {st._value_: c for st, c in STATE_CODES.items()}


class RecordColumns:
    """The column index of every field the record stage writes, by the field's name.

    Args:
        layout: The ring's layout.
        estimator_names: The estimators, in the order the record stage writes them.

    Attributes:
        est: Per estimator, the columns of its ``j_h_kgm2``, ``g_h_nm``, ``var_j_h``, ``var_g_h``.
        (every other slot): The column of the field of that name.

    Raises:
        ConfigError: A slot's field is not in the layout, or a field of the layout has no slot
            (neither would be recorded right).
    """

    __slots__ = (
        "t_s",
        "tick",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "cos_theta",
        "theta_ref_rad",
        "current_ref_a",
        "current_a",
        "torque_nm",
        "tau_rec_nm",
        "y_nm",
        "est_update",
        "ddtheta_ref_used_rad_s2",
        "ff_nm",
        "ff_active",
        "support_level",
        "state_code",
        "wake_us",
        "cost_us",
        "statusword",
        "rom_sample",
        "rep_done",
        "patient_torque_nm",
        "patient_torque_sigma_nm",
        "interaction_kind",
        "assist_level",
        "estimate_held",
        "yielded",
        "est",
    )

    t_s: int
    tick: int
    theta_rad: int
    dtheta_rad_s: int
    ddtheta_rad_s2: int
    cos_theta: int
    theta_ref_rad: int
    current_ref_a: int
    current_a: int
    torque_nm: int
    tau_rec_nm: int
    y_nm: int
    est_update: int
    ddtheta_ref_used_rad_s2: int
    ff_nm: int
    ff_active: int
    support_level: int
    state_code: int
    wake_us: int
    cost_us: int
    statusword: int
    rom_sample: int
    rep_done: int
    patient_torque_nm: int
    patient_torque_sigma_nm: int
    interaction_kind: int
    assist_level: int
    estimate_held: int
    yielded: int
    est: tuple[tuple[int, int, int, int], ...]

    def __init__(self, layout: RecordLayout, estimator_names: Sequence[str]) -> None:
        named = [n for n in self.__slots__ if n != "est"]
        missing = [n for n in named if n not in layout]
        est_names = [f"{e}.{q}" for e in estimator_names for q, _u, _d in ESTIMATOR_QUANTITIES]
        missing += [n for n in est_names if n not in layout]
        if missing:
            raise ConfigError(
                f"the record stage writes {', '.join(missing)}, which the telemetry layout lacks",
                key="telemetry.fields",
                allowed=", ".join(layout.names),
            )
        unfilled = [n for n in layout.names if n not in named and n not in est_names]
        if unfilled:
            raise ConfigError(
                f"no column of the record stage fills {', '.join(unfilled)}",
                key="telemetry.fields",
                allowed=", ".join((*named, *est_names)),
            )
        for n in named:
            setattr(self, n, layout.index(n))
        q = [q for q, _u, _d in ESTIMATOR_QUANTITIES]
        self.est = tuple(
            (
                layout.index(f"{e}.{q[0]}"),
                layout.index(f"{e}.{q[1]}"),
                layout.index(f"{e}.{q[2]}"),
                layout.index(f"{e}.{q[3]}"),
            )
            for e in estimator_names
        )


class Record:
    """The telemetry stage: one ring record per tick, in the layout's named columns.

    Args:
        ring: The telemetry ring (:class:`hil.service.telemetry.ring.TelemetryRing`).
        cols: Its columns (:class:`RecordColumns` of the ring's layout and ``estimators``).
        loop: The real-time loop (tick index, wake-up and cost of the tick).
        rtob, estimators, ff, sup, runner, interaction: What the record reads its values from
            (the RTOB, the estimators in ``cols.est`` order, the feed-forward, the supervisor,
            the exercise runner, the patient in the loop).
    """

    __slots__ = ("ring", "cols", "loop", "rtob", "estimators", "ff", "sup", "runner", "interaction")

    name = "record"

    def __init__(
        self,
        ring: Any,
        cols: RecordColumns,
        *,
        loop: Any,
        rtob: Any,
        estimators: Sequence[Any],
        ff: Any,
        sup: Any,
        runner: Any,
        interaction: Any,
    ) -> None:
        if len(cols.est) != len(estimators):
            raise ConfigError(
                f"{len(estimators)} estimators, but the record's columns are for {len(cols.est)}",
                key="telemetry.fields",
            )
        self.ring = ring
        self.cols = cols
        self.loop = loop
        self.rtob = rtob
        self.estimators = estimators
        self.ff = ff
        self.sup = sup
        self.runner = runner
        self.interaction = interaction

    @realtime
    def update(self, fr: TickFrame) -> None:
        """Claim a ring slot and fill it, column by column."""
        c = self.cols
        st = fr.st
        row = self.ring.claim()
        row[c.t_s] = fr.t_s
        row[c.tick] = self.loop.tick_index
        row[c.theta_rad] = fr.theta_rad
        row[c.dtheta_rad_s] = fr.dtheta_rad_s
        row[c.ddtheta_rad_s2] = fr.ddtheta_rad_s2
        row[c.cos_theta] = fr.cos_theta
        row[c.theta_ref_rad] = fr.ref_rad
        row[c.current_ref_a] = fr.current_ref_a
        row[c.current_a] = fr.current_a
        row[c.torque_nm] = st.torque_nm
        row[c.tau_rec_nm] = self.rtob.tau_rec_nm
        row[c.y_nm] = fr.y_nm
        row[c.est_update] = 1.0 if fr.est_update else 0.0
        k = 0
        est_idx = c.est
        for e in self.estimators:
            a, b, cv, d = est_idx[k]
            row[a] = e.j_h_kgm2
            row[b] = e.g_h_nm
            row[cv] = e.var_j_h
            row[d] = e.var_g_h
            k += 1  # noqa: SIM113 - enumerate() would allocate an iterator and a tuple per tick
        row[c.ff_nm] = fr.offset_nm
        ff = self.ff
        row[c.ff_active] = 1.0 if ff.gain > 0.0 else 0.0
        row[c.support_level] = ff.support_eff
        row[c.state_code] = _CODE_BY_VALUE[self.sup.state._value_]
        stats = self.loop.stats
        row[c.wake_us] = stats.last_wake_ns * 1e-3
        row[c.cost_us] = stats.last_cost_ns * 1e-3
        row[c.statusword] = st.statusword
        row[c.rom_sample] = 1.0 if fr.rom_sample else 0.0
        row[c.rep_done] = self.runner.traj.repetitions_done
        row[c.ddtheta_ref_used_rad_s2] = fr.ddref_used_rad_s2
        ia = self.interaction
        row[c.patient_torque_nm] = ia.observer.tau_nm
        row[c.patient_torque_sigma_nm] = ia.observer.sigma_nm
        row[c.interaction_kind] = ia.kind
        row[c.assist_level] = ia.assist_level
        row[c.estimate_held] = 0.0 if ia.learning else 1.0
        row[c.yielded] = 1.0 if ia.yielded else 0.0
        self.ring.commit()
