"""Winter's tables and the patient model (hil/core/anthropometry.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.anthropometry import (
    ADULT_POPULATION,
    SEGMENT_LENGTH_FRACTION_OF_HEIGHT,
    WINTER_TABLE_4_1,
    ForearmAnthropometry,
    PopulationModel,
    forearm_anthropometry,
    forearm_params,
    generate_patients,
    paper_pair_comparison,
)
from hil.core.params import PAPER_PATIENT, PatientParams
from hil.errors import ConfigError


def _sig4(x: float) -> float:
    return float(f"{x:.4g}")


def test_golden_70kg_170m_forearm_and_hand() -> None:
    a = forearm_anthropometry(70.0, 1.70)
    # m_H = 0.022 * 70; L = 0.146 * 1.70; r_H = 0.682 L; rho = 0.827 L; J = m rho^2; g_h = m g r_H
    assert _sig4(a.m_h_kg) == 1.540
    assert _sig4(a.length_m) == 0.2482
    assert _sig4(a.r_h_m) == 0.1693
    assert _sig4(a.rho_prox_m) == 0.2053
    assert _sig4(a.j_h_kgm2) == 0.06488  # docs/design.md: "about 0.065"
    assert _sig4(a.g_h_nm) == 2.557
    assert a.j_h_kgm2 == pytest.approx(1.54 * (0.827 * 0.146 * 1.70) ** 2, rel=1e-12)
    p = a.to_patient()
    assert isinstance(p, PatientParams)
    assert (p.j_h_kgm2, p.g_h_nm) == (a.j_h_kgm2, a.g_h_nm)
    assert "70.0 kg" in p.label and "Winter" in p.label
    assert forearm_params(70.0, 1.70) == p


def test_forearm_without_hand() -> None:
    a = forearm_anthropometry(70.0, 1.70, include_hand=False, label="x")
    assert a.m_h_kg == pytest.approx(0.016 * 70)
    assert a.j_h_kgm2 == pytest.approx(0.016 * 70 * (0.526 * 0.146 * 1.70) ** 2, rel=1e-12)
    assert _sig4(a.j_h_kgm2) == 0.01909  # 1.12 kg * (0.526 * 0.2482 m)^2
    assert a.label == "x"


def test_paper_pair_is_not_a_winter_forearm() -> None:
    c = paper_pair_comparison(PAPER_PATIENT.j_h_kgm2, PAPER_PATIENT.g_h_nm)
    # Its gravity is that of a 70 kg adult of 1.78 m, whose Winter J_H is 0.0709: the paper's J_H
    # is 46 % of it; its J g / g_H lever (0.119 m) would need a 0.81 m tall adult.
    assert c["height_70kg_same_gravity_m"] == pytest.approx(1.777, abs=1e-3)
    assert c["winter_j_h_70kg_same_gravity_kgm2"] == pytest.approx(0.07092, rel=1e-3)
    assert c["j_h_fraction_of_winter"] == pytest.approx(0.458, abs=1e-3)
    assert c["lever_m"] == pytest.approx(0.1192, abs=1e-4)
    assert c["implied_height_m"] == pytest.approx(0.814, abs=1e-3)
    # No generated adult whose gravity term is within 10 % of the paper's has a J_H that small.
    pats = [p for p in generate_patients(3000, 11) if abs(p.g_h_nm / PAPER_PATIENT.g_h_nm - 1) < 0.1]
    assert len(pats) > 100
    assert min(p.j_h_kgm2 for p in pats) > 1.5 * PAPER_PATIENT.j_h_kgm2


def test_table_rows_are_internally_consistent() -> None:
    for row in WINTER_TABLE_4_1.values():
        assert row.com_prox + row.com_dist == pytest.approx(1.0, abs=1e-9)
        # Parallel-axis theorem on 3-digit table values (Winter's own rounding: <= 0.005).
        assert math.hypot(row.rog_cg, row.com_prox) == pytest.approx(row.rog_prox, abs=0.005)
        assert math.hypot(row.rog_cg, row.com_dist) == pytest.approx(row.rog_dist, abs=0.005)
    t = WINTER_TABLE_4_1
    assert t["forearm"].mass_fraction + t["hand"].mass_fraction == pytest.approx(
        t["forearm_hand"].mass_fraction
    )


def test_forearm_hand_row_agrees_with_composing_forearm_and_hand() -> None:
    t, lf = WINTER_TABLE_4_1, SEGMENT_LENGTH_FRACTION_OF_HEIGHT
    h = 1.0
    f, hd = t["forearm"], t["hand"]
    m_f, m_h = f.mass_fraction, hd.mass_fraction
    lf_m, lh_m = lf["forearm"] * h, lf["hand"] * h
    com = (m_f * f.com_prox * lf_m + m_h * (lf_m + hd.com_prox * lh_m)) / (m_f + m_h)
    j = m_f * (f.rog_prox * lf_m) ** 2 + m_h * ((hd.rog_cg * lh_m) ** 2 + (lf_m + hd.com_prox * lh_m) ** 2)
    row = t["forearm_hand"]
    # Different cadaver sets and rounding: the composite agrees to 1 % (COM) and 7 % (inertia).
    assert com / lf_m == pytest.approx(row.com_prox, rel=0.01)
    assert j == pytest.approx(row.mass_fraction * (row.rog_prox * lf_m) ** 2, rel=0.07)


def test_scaling_laws() -> None:
    a = forearm_anthropometry(60.0, 1.60)
    b = forearm_anthropometry(90.0, 1.90)
    assert b.j_h_kgm2 / a.j_h_kgm2 == pytest.approx((90 / 60) * (1.9 / 1.6) ** 2, rel=1e-12)
    assert b.g_h_nm / a.g_h_nm == pytest.approx((90 / 60) * (1.9 / 1.6), rel=1e-12)


@pytest.mark.parametrize(
    ("mass", "height", "key"),
    [
        (19.9, 1.7, "patient.mass_kg"),
        (250.1, 1.7, "patient.mass_kg"),
        (math.nan, 1.7, "patient.mass_kg"),
        ("heavy", 1.7, "patient.mass_kg"),
        (70.0, 0.99, "patient.height_m"),
        (70.0, 2.31, "patient.height_m"),
        (70.0, math.inf, "patient.height_m"),
        (70.0, 170.0, "patient.height_m"),  # centimetres by mistake
    ],
)
def test_invalid_inputs_raise_config_error(mass: object, height: object, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        forearm_params(mass, height)  # type: ignore[arg-type]
    assert info.value.key == key
    assert key in str(info.value)


def test_range_ends_accepted_and_include_hand_checked() -> None:
    assert forearm_anthropometry(20.0, 1.0).j_h_kgm2 > 0
    assert forearm_anthropometry(250.0, 2.3).j_h_kgm2 < 2.0  # within PatientParams' range
    with pytest.raises(ConfigError):
        forearm_anthropometry(70.0, 1.7, include_hand="yes")  # type: ignore[arg-type]


def test_generator_is_deterministic_and_realistic() -> None:
    a = generate_patients(50, 7)
    b = generate_patients(50, 7)
    c = generate_patients(50, 8)
    assert [p.to_dict() for p in a] == [p.to_dict() for p in b]
    assert [p.j_h_kgm2 for p in a] != [p.j_h_kgm2 for p in c]
    assert all(isinstance(p, ForearmAnthropometry) for p in a)
    assert a[0].label.startswith("seed 7 #0: ")

    pats = generate_patients(4000, 3)
    pop = ADULT_POPULATION
    h = np.array([p.height_m for p in pats])
    m = np.array([p.mass_kg for p in pats])
    female = np.array([": F," in p.label for p in pats])
    assert np.all((h >= pop.height_min_m) & (h <= pop.height_max_m))
    assert np.all((m >= pop.mass_min_kg) & (m <= pop.mass_max_kg))
    # 4000 draws: binomial sd of the fraction 0.008, of a mean height ~0.0012 m.
    assert female.mean() == pytest.approx(0.5, abs=0.03)
    assert h[~female].mean() == pytest.approx(1.76, abs=0.006)
    assert h[female].mean() == pytest.approx(1.63, abs=0.006)
    bmi = m / h**2
    assert np.median(bmi[~female]) == pytest.approx(27.0, rel=0.03)
    j = np.array([p.j_h_kgm2 for p in pats])
    # Median adult near the 70 kg/1.70 m golden value; all inside PatientParams' range.
    assert 0.055 < np.median(j) < 0.085
    assert j.max() < 2.0 and j.min() > 0.0


def test_generator_validation() -> None:
    with pytest.raises(ConfigError):
        generate_patients(0, 1)
    with pytest.raises(ConfigError):
        generate_patients(5, -1)
    with pytest.raises(ConfigError):
        PopulationModel(female_fraction=1.5)
    with pytest.raises(ConfigError):
        PopulationModel(height_min_m=1.9, height_max_m=1.8)
    only_women = generate_patients(20, 1, population=PopulationModel(female_fraction=1.0))
    assert all(": F," in p.label for p in only_women)
