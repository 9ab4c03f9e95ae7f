"""The patient's history confirmed (issue 23): loading a stored estimate needs the patient
confirmed, and an estimate more than 10 % from what the plausibility check measures at enable is
refused with both numbers (a 90 kg patient's history on a 55 kg patient). Lockstep, in-process,
judged on the simulated arm's true motion."""

from __future__ import annotations

from pathlib import Path

import pytest
from rigs import RESTING_SIM, open_and_start, run_ticks, service_config

from hil.patients.store import PatientStore, default_patient_root
from hil.service.hilservice import HilService
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

WINTER_55 = {"j_h_kgm2": 0.04516, "g_h_nm": 1.8911, "label": "Winter 55 kg, 1.60 m"}
WINTER_90 = (0.09879, 3.5780)  # config/patients/winter-90kg-185cm.yaml


def _store_history(svc_cfg: object, pid: str, j_h: float, g_h: float) -> None:
    store = PatientStore(default_patient_root(svc_cfg.telemetry.data_dir))  # type: ignore[attr-defined]
    store.record_session(
        pid,
        j_h_kgm2=j_h,
        g_h_nm=g_h,
        var_j_h=1e-6,
        var_g_h=1e-4,
        started_at="2026-01-01T00:00:00+00:00",
        ended_at="2026-01-01T00:10:00+00:00",
        session_file="",
        estimator="kalman_pc",
    )


def test_a_stored_history_needs_the_patient_confirmed(tmp_path: Path) -> None:
    cfg = service_config("history-unused", tmp_path, exercise={"autostart": False})
    _store_history(cfg, "pat-055", *WINTER_90)
    svc = HilService(cfg, install_signal_handlers=False)
    before = svc.current_clamp_a
    ok, why, _ = svc.execute("start_session", {"patient_id": "pat-055"})
    assert not ok and "stored history" in why and "3.578 Nm" in why and "confirm_patient_id" in why
    assert svc.patient_id is None and svc.current_clamp_a == before  # nothing loaded
    ok, why, _ = svc.execute("start_session", {"patient_id": "pat-055", "confirm_patient_id": "pat-050"})
    assert not ok and "stored history" in why
    ok, why, _ = svc.execute("start_session", {"patient_id": "pat-055", "confirm_patient_id": "pat-055"})
    assert ok, why
    assert all(e.g_h_nm == pytest.approx(WINTER_90[1]) for e in svc.estimators)
    assert svc.current_clamp_a > before
    # a patient without a history needs no confirmation
    svc.execute("end_session")
    ok, why, _ = svc.execute("start_session", {"patient_id": "pat-101"})
    assert ok, why


def _run_with_history(
    sim_factory, virtual_channel, tmp_path: Path, history: tuple[float, float]
) -> HilService:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, patient=WINTER_55)
    cfg = service_config(virtual_channel, tmp_path, record=False, exercise={"autostart": False})
    _store_history(cfg, "pat-055", *history)
    svc = HilService(cfg, install_signal_handlers=False)
    svc._sim_handle = h  # type: ignore[attr-defined]
    open_and_start(svc)
    run_ticks(svc, 20)
    ok, why, _ = svc.execute("start_session", {"patient_id": "pat-055", "confirm_patient_id": "pat-055"})
    assert ok, why
    ok, why, _ = svc.execute("start_exercise")
    assert ok, why
    return svc


def test_another_patients_history_is_refused_at_enable(sim_factory, virtual_channel, tmp_path: Path) -> None:
    svc = _run_with_history(sim_factory, virtual_channel, tmp_path, WINTER_90)
    sim = svc._sim_handle.drive  # type: ignore[attr-defined]
    exercised = False
    refusal: tuple[float, float] | None = None
    try:
        for _ in range(4000):
            run_ticks(svc, 1)
            exercised |= svc.sup.state is S.EXERCISING
            if refusal is None and svc.sup.reason is Reason.IMPLAUSIBLE_HISTORY:
                refusal = (svc.sup.reason_value, svc.sup.reason_limit)
        assert not exercised
        assert svc.sup.implausible and refusal is not None, svc.sup.reason_text()
        g_r = svc.cfg.robot.g_r_nm
        stored, measured = refusal
        assert stored == pytest.approx(g_r + WINTER_90[1])  # the stored estimate's arm
        assert f"{g_r + WINTER_90[1]:.3f} Nm" in svc.last_error
        assert measured == pytest.approx(g_r + WINTER_55["g_h_nm"], rel=0.10)  # what the arm weighs
        assert f"{measured:.3f} Nm" in svc.last_error
        assert svc.sup.state in (S.STOPPING, S.IDLE)  # lowered under control
        assert sim.plant.theta_rad < -0.6  # the true arm back near its rest
    finally:
        svc.close()


def test_the_patients_own_history_passes(sim_factory, virtual_channel, tmp_path: Path) -> None:
    svc = _run_with_history(sim_factory, virtual_channel, tmp_path, (0.046, 1.95))  # 3 % off the truth
    try:
        for _ in range(3000):
            run_ticks(svc, 1)
            if svc.sup.state is S.EXERCISING:
                break
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.sup.plausible and not svc.sup.implausible
    finally:
        svc.close()
