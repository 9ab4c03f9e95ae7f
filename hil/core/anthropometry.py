"""Patient forearm model from Winter's anthropometric tables.

Source: D. A. Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed. (Wiley, 2009),
Table 4.1 (segment mass / total body mass, centre of mass and radii of gyration as fractions of
segment length, after Dempster 1955 via Miller & Nelson and Plagenhoef) and Fig. 4.1 (segment
lengths as fractions of body height H, after Drillis & Contini 1966). The cadaver data are from
adult males; using them for women and children is an approximation every lab makes.

The exoskeleton rotates the forearm (+ hand) about the elbow axis, so the quantities the
estimators learn (eq 10) are::

    J_H = m_H * (rho_prox * L)^2       inertia about the elbow (proximal radius of gyration)
    g_H = m_H * g * r_H                gravity coefficient m_H g r_H, r_H = com_prox * L

with m_H = mass_fraction * M and L = 0.146 H (elbow axis to ulnar styloid; the "forearm and hand"
row uses the same length, its centre of mass lying beyond the wrist at 0.682 L).

Golden numbers (tests/test_core_anthropometry.py): a 70 kg, 1.70 m adult, forearm + hand:
m_H = 1.540 kg, L = 0.2482 m, r_H = 0.1693 m, J_H = 0.06488 kg m^2, g_H = 2.557 Nm. The paper's pair
(J_H = 0.0325, g_H = 2.6736) has the gravity of a Winter forearm (a 70 kg person of 1.78 m) but
half its inertia: J_H g / g_H = 0.119 m, whereas Winter's proportions give
J_H g / g_H = rho_prox^2 L / com_prox = 1.003 L (0.249 m at 1.70 m), which would need a 0.81 m
tall adult.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from hil.core import validate as v
from hil.core.params import GRAVITY_M_S2, PatientParams
from hil.errors import ConfigError


@dataclass(frozen=True, slots=True)
class SegmentRow:
    """One row of Winter's Table 4.1 (all fractions, dimensionless).

    Attributes:
        name: Segment name as in the table.
        definition: Landmarks that define the segment length.
        mass_fraction: Segment mass / total body mass.
        com_prox: Centre of mass from the proximal end / segment length.
        com_dist: Centre of mass from the distal end / segment length.
        rog_cg: Radius of gyration about the centre of mass / segment length.
        rog_prox: Radius of gyration about the proximal end / segment length.
        rog_dist: Radius of gyration about the distal end / segment length.
    """

    name: str
    definition: str
    mass_fraction: float
    com_prox: float
    com_dist: float
    rog_cg: float
    rog_prox: float
    rog_dist: float


WINTER_TABLE_4_1: dict[str, SegmentRow] = {
    "hand": SegmentRow(
        "hand", "wrist axis / knuckle II middle finger", 0.006, 0.506, 0.494, 0.297, 0.587, 0.577
    ),
    "forearm": SegmentRow("forearm", "elbow axis / ulnar styloid", 0.016, 0.430, 0.570, 0.303, 0.526, 0.647),
    "upper_arm": SegmentRow(
        "upper arm", "glenohumeral axis / elbow axis", 0.028, 0.436, 0.564, 0.322, 0.542, 0.645
    ),
    "forearm_hand": SegmentRow(
        "forearm and hand", "elbow axis / ulnar styloid", 0.022, 0.682, 0.318, 0.468, 0.827, 0.565
    ),
    "total_arm": SegmentRow(
        "total arm", "glenohumeral joint / ulnar styloid", 0.050, 0.530, 0.470, 0.368, 0.645, 0.596
    ),
}
"""Winter (2009) Table 4.1, upper-limb rows."""

SEGMENT_LENGTH_FRACTION_OF_HEIGHT: dict[str, float] = {
    "upper_arm": 0.186,
    "forearm": 0.146,
    "hand": 0.108,
    "forearm_hand": 0.146,
}
"""Winter (2009) Fig. 4.1: segment length / body height. The "forearm and hand" row of Table 4.1 is
referred to the forearm length (elbow axis to ulnar styloid)."""

MASS_RANGE_KG = (20.0, 250.0)
HEIGHT_RANGE_M = (1.0, 2.3)


@dataclass(frozen=True, slots=True)
class ForearmAnthropometry:
    """A forearm (+ hand) about the elbow computed from Winter's tables.

    Attributes:
        mass_kg: Body mass M (kg).
        height_m: Body height H (m).
        include_hand: Whether the hand is included (Table 4.1 "forearm and hand" row).
        m_h_kg: Segment mass m_H (kg).
        length_m: Forearm length L (m).
        r_h_m: Elbow-to-centre-of-mass distance r_H (m).
        rho_prox_m: Radius of gyration about the elbow (m).
        j_h_kgm2: Inertia about the elbow J_H = m_H rho_prox^2 (kg m^2).
        g_h_nm: Gravity coefficient m_H g r_H (Nm).
        label: Description.
    """

    mass_kg: float
    height_m: float
    include_hand: bool
    m_h_kg: float
    length_m: float
    r_h_m: float
    rho_prox_m: float
    j_h_kgm2: float
    g_h_nm: float
    label: str

    def to_patient(self) -> PatientParams:
        """The :class:`~hil.core.params.PatientParams` (J_H, m_H g r_H, label) the plant and estimators use."""
        return PatientParams(j_h_kgm2=self.j_h_kgm2, g_h_nm=self.g_h_nm, label=self.label)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (for JSON)."""
        return asdict(self)


def forearm_anthropometry(
    mass_kg: float, height_m: float, *, include_hand: bool = True, label: str | None = None
) -> ForearmAnthropometry:
    """Forearm (+ hand) inertial parameters about the elbow from body mass and height.

    Args:
        mass_kg: Body mass (kg), [20, 250].
        height_m: Body height (m), [1.0, 2.3].
        include_hand: Use the "forearm and hand" row (default) or the forearm alone.
        label: Description; default names the table, the row, mass and height.

    Raises:
        ConfigError: Mass or height not finite or out of range (naming ``patient.mass_kg`` /
            ``patient.height_m`` and the allowed range).
    """
    m = v.in_range("patient.mass_kg", mass_kg, *MASS_RANGE_KG, unit="kg")
    h = v.in_range("patient.height_m", height_m, *HEIGHT_RANGE_M, unit="m")
    if not isinstance(include_hand, bool):
        raise ConfigError(f"expected true/false, got {include_hand!r}", key="patient.include_hand")
    key = "forearm_hand" if include_hand else "forearm"
    row = WINTER_TABLE_4_1[key]
    length = SEGMENT_LENGTH_FRACTION_OF_HEIGHT[key] * h
    m_h = row.mass_fraction * m
    r_h = row.com_prox * length
    rho = row.rog_prox * length
    j_h = m_h * rho * rho
    g_h = m_h * GRAVITY_M_S2 * r_h
    if label is None:
        label = f"Winter 2009 T4.1 {row.name}, {m:.1f} kg, {h:.3f} m"
    return ForearmAnthropometry(
        mass_kg=m,
        height_m=h,
        include_hand=include_hand,
        m_h_kg=m_h,
        length_m=length,
        r_h_m=r_h,
        rho_prox_m=rho,
        j_h_kgm2=j_h,
        g_h_nm=g_h,
        label=label,
    )


def forearm_params(
    mass_kg: float, height_m: float, *, include_hand: bool = True, label: str | None = None
) -> PatientParams:
    """:func:`forearm_anthropometry` as :class:`~hil.core.params.PatientParams` (J_H, m_H g r_H).

    Raises:
        ConfigError: Mass or height out of range.
    """
    return forearm_anthropometry(mass_kg, height_m, include_hand=include_hand, label=label).to_patient()


@dataclass(frozen=True, slots=True)
class PopulationModel:
    """Adult population from which :func:`generate_patients` draws (assumptions, stated).

    Sex is drawn with probability ``female_fraction``; height is normal per sex; body-mass index
    is log-normal per sex (median, log-sd); mass = BMI * height^2. Draws outside
    [height_min_m, height_max_m] or [mass_min_kg, mass_max_kg] are redrawn (truncation). Defaults
    are round adult figures of the order of NHANES / NCD-RisC summaries for Europe and North
    America (men 1.76 +/- 0.07 m, women 1.63 +/- 0.065 m; median BMI 27 / 26.5 kg/m^2 with a
    log-sd of 0.17); they are a modelling choice, not a citation.
    """

    female_fraction: float = 0.5
    height_male_mean_m: float = 1.76
    height_male_sd_m: float = 0.07
    height_female_mean_m: float = 1.63
    height_female_sd_m: float = 0.065
    bmi_male_median: float = 27.0
    bmi_female_median: float = 26.5
    bmi_log_sd: float = 0.17
    height_min_m: float = 1.45
    height_max_m: float = 2.05
    mass_min_kg: float = 40.0
    mass_max_kg: float = 160.0

    def __post_init__(self) -> None:
        v.in_range("population.female_fraction", self.female_fraction, 0.0, 1.0)
        for k in ("height_male_mean_m", "height_female_mean_m", "height_min_m", "height_max_m"):
            v.in_range(f"population.{k}", getattr(self, k), *HEIGHT_RANGE_M, unit="m")
        for k in ("mass_min_kg", "mass_max_kg"):
            v.in_range(f"population.{k}", getattr(self, k), *MASS_RANGE_KG, unit="kg")
        for k in ("height_male_sd_m", "height_female_sd_m", "bmi_log_sd"):
            v.in_range(f"population.{k}", getattr(self, k), 0.0, 1.0)
        for k in ("bmi_male_median", "bmi_female_median"):
            v.in_range(f"population.{k}", getattr(self, k), 10.0, 60.0, unit="kg/m^2")
        if self.height_min_m >= self.height_max_m or self.mass_min_kg >= self.mass_max_kg:
            raise ConfigError(
                "min must be below max",
                key="population",
                allowed="height_min < height_max, mass_min < mass_max",
            )


ADULT_POPULATION = PopulationModel()


def generate_patients(
    n: int, seed: int, *, population: PopulationModel = ADULT_POPULATION, include_hand: bool = True
) -> list[ForearmAnthropometry]:
    """Draw ``n`` realistic patients (deterministic for a given ``seed``).

    Args:
        n: Number of patients, [1, 100000].
        seed: Seed of ``numpy.random.default_rng`` (PCG64).
        population: The :class:`PopulationModel` (see its docstring for the distributions).
        include_hand: Passed to :func:`forearm_anthropometry`.

    Returns:
        Patients labelled ``"seed S #i: F|M, <mass> kg, <height> m (Winter 2009 T4.1 <row>)"``.

    Raises:
        ConfigError: ``n`` or ``seed`` invalid.
    """
    import numpy as np

    n = v.integer("patients.n", n, 1, 100000)
    seed = v.integer("patients.seed", seed, 0, 2**63 - 1)
    p = population
    rng = np.random.default_rng(seed)
    out: list[ForearmAnthropometry] = []
    i = 0
    while len(out) < n:
        female = bool(rng.random() < p.female_fraction)
        if female:
            h = rng.normal(p.height_female_mean_m, p.height_female_sd_m)
            bmi = p.bmi_female_median * math.exp(rng.normal(0.0, p.bmi_log_sd))
        else:
            h = rng.normal(p.height_male_mean_m, p.height_male_sd_m)
            bmi = p.bmi_male_median * math.exp(rng.normal(0.0, p.bmi_log_sd))
        mass = bmi * h * h
        if not (p.height_min_m <= h <= p.height_max_m and p.mass_min_kg <= mass <= p.mass_max_kg):
            continue
        sex = "F" if female else "M"
        row = WINTER_TABLE_4_1["forearm_hand" if include_hand else "forearm"].name
        out.append(
            forearm_anthropometry(
                float(mass),
                float(h),
                include_hand=include_hand,
                label=f"seed {seed} #{i}: {sex}, {mass:.1f} kg, {h:.3f} m (Winter 2009 T4.1 {row})",
            )
        )
        i += 1
    return out


def paper_pair_comparison(j_h_kgm2: float = 0.0325, g_h_nm: float = 2.6736) -> dict[str, float]:
    """Where a (J_H, m_H g r_H) pair sits relative to Winter's forearm + hand proportions.

    Returns:
        ``lever_m`` = J_H g / g_H (m), Winter's value of that ratio per metre of forearm length
        (``winter_lever_per_length``), the forearm length and body height that ratio implies,
        and, for a 70 kg adult whose Winter gravity coefficient equals ``g_h_nm``, that adult's
        height and Winter J_H and the pair's J_H as a fraction of it.
    """
    row = WINTER_TABLE_4_1["forearm_hand"]
    lfrac = SEGMENT_LENGTH_FRACTION_OF_HEIGHT["forearm_hand"]
    lever = j_h_kgm2 * GRAVITY_M_S2 / g_h_nm
    per_len = row.rog_prox**2 / row.com_prox
    implied_length = lever / per_len
    # 70 kg adult with the same gravity coefficient: g_h = 0.022*70*g*0.682*0.146*H
    h70 = g_h_nm / (row.mass_fraction * 70.0 * GRAVITY_M_S2 * row.com_prox * lfrac)
    j70 = row.mass_fraction * 70.0 * (row.rog_prox * lfrac * h70) ** 2
    return {
        "lever_m": lever,
        "winter_lever_per_length": per_len,
        "implied_forearm_length_m": implied_length,
        "implied_height_m": implied_length / lfrac,
        "height_70kg_same_gravity_m": h70,
        "winter_j_h_70kg_same_gravity_kgm2": j70,
        "j_h_fraction_of_winter": j_h_kgm2 / j70,
    }


__all__ = [
    "SegmentRow",
    "WINTER_TABLE_4_1",
    "SEGMENT_LENGTH_FRACTION_OF_HEIGHT",
    "MASS_RANGE_KG",
    "HEIGHT_RANGE_M",
    "ForearmAnthropometry",
    "forearm_anthropometry",
    "forearm_params",
    "PopulationModel",
    "ADULT_POPULATION",
    "generate_patients",
    "paper_pair_comparison",
]
