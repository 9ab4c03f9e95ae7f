"""Robot identification core against the plant (hil.core.plant.ElbowPlant) with robot parameters
different from the defaults: recovery within stated tolerances, and every refusal/abort path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.commissioning.identification import (
    CalibrationAborted,
    CalibrationRefused,
    ExcitationConfig,
    ExperimentRunner,
    KtSource,
    MotionLimits,
    PlantIO,
    build_excitation,
    check_plausible,
    fit_per_ampere,
    run_procedure,
    scale_known_kt,
    scale_test_mass,
    with_added_load,
)
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams, RobotParams
from hil.core.plant import ElbowPlant
from hil.errors import ConfigError

NOMINAL = PAPER_ROBOT
ACTUAL = RobotParams(j_kgm2=0.13, k_t_nm_per_a=1.6, b_nms_per_rad=0.5, f_s_nm=0.22, g_r_nm=1.3)
NO_ARM = PatientParams(j_h_kgm2=0.0, g_h_nm=0.0, label="nothing attached")
LIMITS = MotionLimits(
    rom_min_rad=-0.6,
    rom_max_rad=1.3,
    rom_margin_rad=0.15,
    max_velocity_rad_s=4.0,
    max_current_a=8.0,
    max_tracking_error_rad=0.25,
)
CFG = ExcitationConfig()
# Stated tolerances (relative), simulation with a 41600-count/turn encoder and 10 mA current noise.
# Measured systematic errors of the filter/fit: J +0.3 %, B +0.9 %, F_S -0.2 %, g_r 0.0 %.
TOL = {"j_kgm2": 0.02, "k_t_nm_per_a": 0.02, "b_nms_per_rad": 0.03, "f_s_nm": 0.03, "g_r_nm": 0.02}
MASS_KG, RADIUS_M = 1.0, 0.2


def _run(
    patient: PatientParams,
    nominal: RobotParams = NOMINAL,
    *,
    seed: int = 1,
    theta0: float = 0.2,
    limits: MotionLimits = LIMITS,
    cfg: ExcitationConfig = CFG,
    estop=None,
):
    plant = ElbowPlant(ACTUAL, patient, theta0_rad=theta0)
    io = PlantIO(plant, seed=seed)
    rec, exc, resid = run_procedure(io, theta0, nominal, limits, cfg, label="test", estop=estop)
    return rec, exc, resid, io, plant


@pytest.fixture(scope="module")
def robot_fit():
    rec, *_ = _run(NO_ARM)
    return fit_per_ampere([rec], CFG)


def _assert_close(params: RobotParams, truth: RobotParams, names=TOL) -> None:
    for name in names:
        got, want = getattr(params, name), getattr(truth, name)
        assert abs(got - want) <= TOL[name] * want, f"{name}: {got:.5g} vs {want:.5g}"


def test_known_kt_recovers_the_robot(robot_fit) -> None:
    ident = scale_known_kt(robot_fit, ACTUAL.k_t_nm_per_a, 0.05)
    _assert_close(ident.params, ACTUAL)
    assert ident.kt_source is KtSource.KNOWN
    # 5 % k_t uncertainty dominates the intervals: each CI must cover the truth.
    for name in ("j_kgm2", "b_nms_per_rad", "f_s_nm", "g_r_nm"):
        assert abs(getattr(ident.params, name) - getattr(ACTUAL, name)) <= ident.ci95[name]
    assert check_plausible(ident, NOMINAL, CFG.plausible_factor) == []


def test_wrong_known_kt_scales_everything(robot_fit) -> None:
    ident = scale_known_kt(robot_fit, NOMINAL.k_t_nm_per_a)  # the nominal 1.4 instead of the true 1.6
    ratio = NOMINAL.k_t_nm_per_a / ACTUAL.k_t_nm_per_a
    assert ident.params.j_kgm2 == pytest.approx(ACTUAL.j_kgm2 * ratio, rel=0.02)
    assert ident.params.g_r_nm == pytest.approx(ACTUAL.g_r_nm * ratio, rel=0.02)


def test_test_mass_recovers_kt_in_absolute_terms(robot_fit) -> None:
    rec_m, *_ = _run(
        PatientParams(j_h_kgm2=MASS_KG * RADIUS_M**2, g_h_nm=MASS_KG * 9.81 * RADIUS_M),
        with_added_load(NOMINAL, mass_kg=MASS_KG, radius_m=RADIUS_M),
        seed=2,
    )
    fit_m = fit_per_ampere([rec_m], CFG)
    ident = scale_test_mass(robot_fit, fit_m, mass_kg=MASS_KG, radius_m=RADIUS_M)
    _assert_close(ident.params, ACTUAL)
    assert ident.kt_source is KtSource.TEST_MASS
    assert "cross-check" in ident.notes[1]
    dj = (fit_m.values[0] - robot_fit.values[0]) * ident.params.k_t_nm_per_a
    assert dj == pytest.approx(MASS_KG * RADIUS_M**2, rel=0.05)


def test_test_mass_not_attached_is_refused(robot_fit) -> None:
    rec2, *_ = _run(NO_ARM, seed=3)
    with pytest.raises(ConfigError, match="was it attached"):
        scale_test_mass(robot_fit, fit_per_ampere([rec2], CFG), mass_kg=MASS_KG, radius_m=RADIUS_M)


def test_arm_attached_is_refused_before_large_motion() -> None:
    plant = ElbowPlant(ACTUAL, PAPER_PATIENT, theta0_rad=0.2)
    io = PlantIO(plant)
    with pytest.raises(CalibrationRefused, match="arm") as ei:
        run_procedure(io, 0.2, NOMINAL, LIMITS, CFG, label="arm")
    assert "Nm" in str(ei.value)
    assert io.stopped
    probe = build_excitation(0.2, LIMITS, CFG, probe_only=True)
    assert plant.t_s == pytest.approx(probe.duration_s, abs=0.01)  # stopped after the probe
    assert abs(plant.theta_rad - 0.2) < CFG.probe_amplitude_rad + 0.05


def test_robot_only_with_30_percent_model_error_passes_the_arm_check() -> None:
    plant = ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.0)
    runner = ExperimentRunner(PlantIO(plant), NOMINAL, LIMITS, CFG)
    probe = build_excitation(0.0, LIMITS, CFG, probe_only=True)
    rec = runner.run(probe, 0.0)
    resid = runner.check_no_arm(rec, probe)
    assert 0.0 <= resid < CFG.arm_check_tolerance_nm + CFG.arm_check_rel * NOMINAL.g_r_nm


def test_missing_limits_refused() -> None:
    with pytest.raises(CalibrationRefused, match="safety.rom_min_rad"):
        MotionLimits.from_safety_section(
            {"rom_max_rad": 1.0, "max_velocity_rad_s": 3, "max_current_a": 5}, source="x.yaml"
        )
    with pytest.raises(CalibrationRefused, match="safety limits missing"):
        MotionLimits.from_safety_section(None)
    lim = MotionLimits.from_safety_section(
        {"rom_min_rad": -0.5, "rom_max_rad": 1.2, "max_velocity_rad_s": 3.0, "max_current_a": 6.0}
    )
    assert lim.max_current_a == 6.0 and lim.rom_margin_rad > 0
    with pytest.raises(ConfigError, match="at least 0.3 rad"):
        MotionLimits(0.0, 0.2, 0.1, 3.0, 5.0)


def test_excitation_respects_rom_and_velocity() -> None:
    exc = build_excitation(0.2, LIMITS, CFG)
    assert exc.theta_rad.min() >= LIMITS.rom_min_rad and exc.theta_rad.max() <= LIMITS.rom_max_rad
    assert np.abs(exc.dtheta_rad_s).max() <= 0.8 * LIMITS.max_velocity_rad_s
    assert np.all(np.isfinite(exc.ddtheta_rad_s2)) and np.abs(np.diff(exc.dtheta_rad_s)).max() < 0.05
    with pytest.raises(CalibrationRefused, match="outside the ROM"):
        build_excitation(1.5, LIMITS, CFG)
    with pytest.raises(CalibrationRefused, match="max_velocity"):
        build_excitation(0.2, MotionLimits(-0.6, 1.3, 0.15, 1.0, 8.0), CFG)


def test_current_limit_refused_before_moving() -> None:
    plant = ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.2)
    with pytest.raises(CalibrationRefused, match="max_current_a"):
        run_procedure(PlantIO(plant), 0.2, NOMINAL, MotionLimits(-0.6, 1.3, 0.15, 4.0, 0.8), CFG, label="x")
    assert plant.t_s == 0.0


def test_estop_aborts_and_stops() -> None:
    calls = {"n": 0}

    def estop() -> bool:
        calls["n"] += 1
        return calls["n"] > 3000

    plant = ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.2)
    io = PlantIO(plant)
    with pytest.raises(CalibrationAborted, match="e-stop"):
        run_procedure(io, 0.2, NOMINAL, LIMITS, CFG, label="x", estop=estop)
    assert io.stopped and plant.t_s == pytest.approx(2.999, abs=0.002)


def test_too_heavy_for_the_current_limit_aborts() -> None:
    heavy = RobotParams(j_kgm2=0.13, k_t_nm_per_a=1.6, b_nms_per_rad=0.5, f_s_nm=0.22, g_r_nm=11.0)
    plant = ElbowPlant(heavy, NO_ARM, theta0_rad=0.2)
    io = PlantIO(plant)
    runner = ExperimentRunner(io, NOMINAL, MotionLimits(-0.6, 1.3, 0.15, 4.0, 2.0), CFG)
    with pytest.raises(CalibrationAborted, match="clamp|tracking|ROM|velocity"):
        runner.run(build_excitation(0.2, LIMITS, CFG, probe_only=True), 0.2)
    assert io.stopped


def test_non_finite_measurement_aborts() -> None:
    class NanIO(PlantIO):
        def exchange(self, current_a: float):
            th, w, i = super().exchange(current_a)
            return (math.nan if self.plant.t_s > 0.5 else th), w, i

    io = NanIO(ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.2))
    with pytest.raises(CalibrationAborted, match="non-finite"):
        ExperimentRunner(io, NOMINAL, LIMITS, CFG).run(
            build_excitation(0.2, LIMITS, CFG, probe_only=True), 0.2
        )
    assert io.stopped


def test_poor_excitation_shows_in_the_intervals_or_is_refused() -> None:
    plant = ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.2)
    cfg = ExcitationConfig()
    runner = ExperimentRunner(PlantIO(plant), NOMINAL, LIMITS, cfg)
    rec = runner.run(build_excitation(0.2, LIMITS, cfg, probe_only=True), 0.2)
    fit = fit_per_ampere([rec], cfg)  # one slow speed, no chirp: J and B barely excited
    rel = fit.std() / np.abs(fit.values)
    assert rel[0] > 0.03 and rel[1] > 0.1  # ... and the intervals say so
    full, *_ = _run(NO_ARM)
    rel_full = fit_per_ampere([full], CFG).std() / np.abs(fit_per_ampere([full], CFG).values)
    assert np.all(rel_full < 0.01)
    hold = build_excitation(0.2, LIMITS, cfg, probe_only=True)
    hold.theta_rad[:] = 0.2
    hold.dtheta_rad_s[:] = 0.0
    hold.ddtheta_rad_s2[:] = 0.0
    rec = ExperimentRunner(PlantIO(ElbowPlant(ACTUAL, NO_ARM, theta0_rad=0.2)), NOMINAL, LIMITS, cfg).run(
        hold, 0.2
    )
    with pytest.raises(ConfigError, match="usable samples"):
        fit_per_ampere([rec], cfg)


def test_config_section_validation() -> None:
    cfg = ExcitationConfig.from_mapping({"sweep_velocities_rad_s": [0.3, 0.6], "chirp_duration_s": 8})
    assert cfg.sweep_velocities_rad_s == (0.3, 0.6)
    with pytest.raises(ConfigError, match="calibration.chirp_f1_hz"):
        ExcitationConfig.from_mapping({"chirp_f1_hz": 0.1})
    with pytest.raises(ConfigError, match="unknown"):
        ExcitationConfig.from_mapping({"chirp_hz": 1})
