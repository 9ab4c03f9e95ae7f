"""The telemetry record: named float64 fields with units, and how a session file stores each.

:class:`RecordLayout` is the one schema the ring (:mod:`.ring`) and the session file
(:mod:`.codec`) share: in the ring every field is a float64; in a version-2 file each field has
its own storage dtype, ``"<f8"`` or ``"<f4"`` (:data:`FLOAT32_FIELDS`). :func:`default_fields`
gives the service's record, with one column group per estimator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hil.errors import ConfigError

#: The storage dtypes a field may have in a version-2 file, in the order of a record payload's
#: column groups (first the float64 columns, then the float32 ones).
STORAGE_DTYPES = ("<f8", "<f4")


@dataclass(frozen=True)
class Field:
    """One column of the telemetry record (float64 in the ring, ``dtype`` in the file).

    Attributes:
        name: Column name (unique; ``"<estimator>.<quantity>"`` for estimator columns).
        unit: SI unit or ``"1"`` for dimensionless/codes.
        description: What it holds.
        dtype: Storage dtype in a version-2 session file, ``"<f8"`` or ``"<f4"``.
    """

    name: str
    unit: str
    description: str = ""
    dtype: str = "<f8"


ESTIMATOR_QUANTITIES: tuple[tuple[str, str, str], ...] = (
    ("j_h_kgm2", "kg m^2", "estimated J_H (w1)"),
    ("g_h_nm", "Nm", "estimated m_H g r_H (w2)"),
    ("var_j_h", "(kg m^2)^2", "covariance diagonal P11 (or the estimator's documented proxy)"),
    ("var_g_h", "Nm^2", "covariance diagonal P22 (or the estimator's documented proxy)"),
)

_BASE_FIELDS: tuple[Field, ...] = (
    Field("t_s", "s", "loop time since start of the session"),
    Field("tick", "1", "tick index"),
    Field("theta_rad", "rad", "joint angle (filtered)"),
    Field("dtheta_rad_s", "rad/s", "joint velocity"),
    Field("ddtheta_rad_s2", "rad/s^2", "acceleration regressor passed to the estimators"),
    Field("cos_theta", "1", "cos(theta) regressor passed to the estimators"),
    Field("theta_ref_rad", "rad", "trajectory reference"),
    Field("current_ref_a", "A", "motor current reference"),
    Field("current_a", "A", "motor current actual"),
    Field("torque_nm", "Nm", "joint torque actual reported by the drive"),
    Field("tau_rec_nm", "Nm", "RTOB reaction torque (eq 8)"),
    Field("y_nm", "Nm", "modified RTOB output y_k (eq 9), the estimators' target"),
    Field("est_update", "1", "1 if the estimators were updated this tick, else 0"),
    Field(
        "ddtheta_ref_used_rad_s2",
        "rad/s^2",
        "reference acceleration of the command that acted during the step, given to the estimators "
        "(kalman_iv's instrument)",
    ),
)

_TAIL_FIELDS: tuple[Field, ...] = (
    Field("ff_nm", "Nm", "gravity feed-forward applied (torque offset)"),
    Field("ff_active", "1", "1 while the feed-forward is applied or ramping"),
    Field("support_level", "1", "clinician support level 0..1"),
    Field("state_code", "1", "supervisor state code (see hil.service.safety)"),
    Field("wake_us", "us", "loop wake-up latency of this tick"),
    Field("cost_us", "us", "compute cost of the previous tick"),
    Field("statusword", "1", "drive statusword 0x6041"),
)


# Stored as float32 (version 2): not read by replay (dtheta_rad_s is: kalman_iv's reversal gate), and float32's resolution is far below the
# quantity's own quantum or noise; flags and codes are small integers (exact in float32).
FLOAT32_FIELDS = frozenset(
    {
        "theta_rad",
        "theta_ref_rad",
        "current_ref_a",
        "current_a",
        "torque_nm",
        "tau_rec_nm",
        "est_update",
        "ff_nm",
        "ff_active",
        "support_level",
        "state_code",
        "wake_us",
        "cost_us",
        "statusword",
    }
)


#: The patient in the loop (hil/service/tick/interaction.py), appended by the service after the
#: report's fields: float32 (estimates and codes far coarser than its resolution).
INTERACTION_FIELDS: tuple[Field, ...] = (
    Field("patient_torque_nm", "Nm", "estimated patient torque (+ = flexion), NaN when unknown", "<f4"),
    Field("patient_torque_sigma_nm", "Nm", "1-sigma uncertainty of patient_torque_nm", "<f4"),
    Field("interaction_kind", "1", "exercise kind code (index in hil.core.interaction.KINDS)", "<f4"),
    Field("assist_level", "1", "assisted: the adapted assistance 0..1; NaN in other kinds", "<f4"),
    Field("estimate_held", "1", "1 while the estimators are held (the patient active), else 0", "<f4"),
    Field("yielded", "1", "1 while the robot holds compliantly after a spasm/obstacle", "<f4"),
)


def default_fields(estimator_names: Sequence[str], extra: Sequence[Field] = ()) -> tuple[Field, ...]:
    """The per-tick record (docs/design.md), with four columns per estimator.

    Args:
        estimator_names: Estimator names; each adds ``<name>.j_h_kgm2``, ``<name>.g_h_nm``,
            ``<name>.var_j_h``, ``<name>.var_g_h``.
        extra: More fields appended at the end.

    Returns:
        The field tuple for :class:`RecordLayout`.

    Raises:
        ConfigError: Duplicate or malformed names.
    """
    est: list[Field] = []
    for name in estimator_names:
        if not isinstance(name, str) or not name or "." in name:
            raise ConfigError(
                f"bad estimator name {name!r}", key="telemetry.estimators", allowed="non-empty, no '.'"
            )
        for q, unit, desc in ESTIMATOR_QUANTITIES:
            est.append(Field(f"{name}.{q}", unit, f"{name}: {desc}"))
    stored = tuple(
        Field(f.name, f.unit, f.description, "<f4") if f.name in FLOAT32_FIELDS else f
        for f in (*_BASE_FIELDS, *_TAIL_FIELDS)
    )
    base, tail = stored[: len(_BASE_FIELDS)], stored[len(_BASE_FIELDS) :]
    fields = (*base, *est, *tail, *extra)
    RecordLayout(fields)  # validates
    return fields


class RecordLayout:
    """Fixed float64 layout of named fields (the ring's), and the file's storage layout.

    Attributes:
        dtype, record_size: The ring's all-float64 record (numpy structured dtype, bytes).
        storage_dtype, storage_size: One record as a version-2 file stores it (each field's
            ``dtype``).
        storage_groups: Indices of the float64 fields, then of the float32 fields.

    Args:
        fields: Columns, in order.

    Raises:
        ConfigError: No fields, duplicate names, a non-string name/unit, or a storage dtype
            other than ``"<f8"``/``"<f4"``.
    """

    __slots__ = (
        "fields",
        "names",
        "units",
        "n",
        "record_size",
        "dtype",
        "storage_dtype",
        "storage_size",
        "storage_groups",
        "_index",
    )

    def __init__(self, fields: Sequence[Field]) -> None:
        if not fields:
            raise ConfigError("at least one field is required", key="telemetry.fields")
        names = []
        for f in fields:
            if (
                not isinstance(f, Field)
                or not isinstance(f.name, str)
                or not f.name
                or not isinstance(f.unit, str)
            ):
                raise ConfigError(
                    f"bad field {f!r}", key="telemetry.fields", allowed="Field(name: str, unit: str)"
                )
            if f.dtype not in STORAGE_DTYPES:
                raise ConfigError(
                    f"field {f.name!r}: storage dtype {f.dtype!r}",
                    key="telemetry.fields",
                    allowed=" or ".join(STORAGE_DTYPES),
                )
            names.append(f.name)
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"duplicate field names {sorted(dup)}", key="telemetry.fields")
        self.fields = tuple(fields)
        self.names = tuple(names)
        self.units = tuple(f.unit for f in fields)
        self.n = len(fields)
        self.record_size = 8 * self.n
        self.dtype = np.dtype([(n, "<f8") for n in names])
        self.storage_dtype = np.dtype([(f.name, f.dtype) for f in fields])
        self.storage_size = self.storage_dtype.itemsize
        # (float64 field indices, float32 field indices): the order of a version-2 payload
        self.storage_groups = tuple(
            np.array([i for i, f in enumerate(fields) if f.dtype == dt], dtype=np.intp)
            for dt in STORAGE_DTYPES
        )
        self._index = {n: i for i, n in enumerate(names)}

    def index(self, name: str) -> int:
        """Column index of ``name`` (compute once, outside the tick).

        Raises:
            KeyError: No such field (the message lists the fields).
        """
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no telemetry field {name!r}; fields: {', '.join(self.names)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def to_json(self, version: int = 2) -> list[dict[str, str]]:
        """Field list as written in the session header (version 1: without ``dtype``)."""
        if version == 1:
            return [{"name": f.name, "unit": f.unit, "description": f.description} for f in self.fields]
        return [
            {"name": f.name, "unit": f.unit, "description": f.description, "dtype": f.dtype}
            for f in self.fields
        ]
