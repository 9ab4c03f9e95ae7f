"""Estimation through the real service (lockstep, simulated EPOS4 on a virtual bus): a measured
regressor, holds without excitation, and deterministic stall injection (issue 11)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from rigs import RESTING_SIM, open_and_start, run_ticks, service_config

from hil.errors import ConfigError
from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S
from hil.service.stalls import StallInjector, StallPlan

TRUTH_J = 0.0325
TRUTH_G = 2.6736


@pytest.mark.slow
def test_held_still_60_s_after_an_exercise_the_feedforward_estimate_does_not_drift(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """Issue 11: after a short exercise the arm is held still for 60 s. The landed kalman_pc kept
    updating on the hold's biased target (stiction) and walked g_h from +0.07 % to +8 %; the
    feed-forward estimator must move by at most 0.2 % (g_h) and 0.5 % (J_H), and the accepted
    feed-forward value not at all."""
    cfg = service_config(virtual_channel, tmp_path, record=False, exercise={"repetitions": 3})
    assert cfg.estimators.regressor == "velocity_difference"  # the default: a measured regressor
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        for _ in range(400):
            run_ticks(svc, 50)
            if svc.sup.state is S.HOLDING and svc.runner.done:
                break
        assert svc.sup.state is S.HOLDING and svc.runner.done, svc.sup.reason_text()
        fe = svc.ff_estimator
        j0, g0 = fe.j_h_kgm2, fe.g_h_nm
        assert abs(j0 / TRUTH_J - 1) < 0.03 and abs(g0 / TRUTH_G - 1) < 0.01  # it did learn
        assert svc.ff.trusted
        used = svc.ff.g_h_used_nm
        run_ticks(svc, 60_000)
        assert svc.sup.state is S.HOLDING
        assert abs(fe.g_h_nm / g0 - 1.0) <= 0.002, (g0, fe.g_h_nm)
        assert abs(fe.j_h_kgm2 / j0 - 1.0) <= 0.005, (j0, fe.j_h_kgm2)
        assert svc.ff.g_h_used_nm == used
    finally:
        svc.close()


def test_stall_plan_is_deterministic_and_has_the_asked_fraction() -> None:
    a = StallPlan(seed=5, fraction=0.1, stall_s=0.03, horizon_s=600.0).starts_s()
    b = StallPlan(seed=5, fraction=0.1, stall_s=0.03, horizon_s=600.0).starts_s()
    assert (a == b).all() and len(a) > 1000
    assert StallPlan(seed=6, fraction=0.1, horizon_s=600.0).starts_s()[0] != a[0]
    assert (a[1:] - a[:-1] >= 0.03).all()  # stalls never overlap
    assert 0.09 < len(a) * 0.03 / (600.0 - 1.0) < 0.11
    assert StallPlan(fraction=0.0).starts_s().size == 0
    for bad in ({"fraction": 0.7}, {"stall_s": 0.0}, {"seed": -1}, {"horizon_s": 0.0}):
        with pytest.raises(ConfigError):
            StallPlan(**bad)


@pytest.mark.slow
def test_injected_stalls_in_lockstep_and_the_measured_regressor_keeps_j_h(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """10 % of the time stalled (30 ms stalls, seeded) in lockstep: the drive runs on with the
    last command, the service sees each stall as an irregular sample and pauses the estimators.
    The feed-forward estimator on the measured regressor ends within 2 % of the patient."""
    cfg = service_config(virtual_channel, tmp_path, record=False, exercise={"repetitions": 20})
    svc = HilService(cfg, duration_s=20.0, install_signal_handlers=False)
    svc.stalls = StallInjector(StallPlan(seed=1, fraction=0.10, stall_s=0.03), dt_s=cfg.dt_s)
    try:
        svc.open()
        summary = svc.run()
    finally:
        svc.close()
    st = svc.stalls.summary()
    assert st["n_stalls"] > 40 and 0.07 < st["stalled_s"] / 20.0 < 0.13, st
    assert svc.irregular_samples >= st["n_stalls"]  # every stall reached the gap logic
    assert summary["final_state"] == "idle", summary.get("final_reason")
    e = summary["estimates"][svc.ff_estimator.name]
    assert not e["diverged"]
    assert abs(e["j_h"] / TRUTH_J - 1.0) < 0.02, e
    assert abs(e["g_h"] / TRUTH_G - 1.0) < 0.01, e
    assert summary["feedforward"]["ever_trusted"]


def _t2_from_start(svc: HilService, n_ticks: int) -> tuple[float, float, float]:
    """Tick the service ``n_ticks`` from now; (time to 2 % of both parameters of the feed-forward
    estimator, counted from now and staying inside from then on (inf: never), final J_H error,
    final g_h error)."""
    fe = svc.ff_estimator
    t0 = svc.t_s
    last_out = 0.0
    for _ in range(n_ticks // 10):
        run_ticks(svc, 10)
        if abs(fe.j_h_kgm2 / TRUTH_J - 1.0) > 0.02 or abs(fe.g_h_nm / TRUTH_G - 1.0) > 0.02:
            last_out = svc.t_s - t0
    return last_out, fe.j_h_kgm2 / TRUTH_J - 1.0, fe.g_h_nm / TRUTH_G - 1.0


@pytest.mark.slow
@pytest.mark.parametrize("via", ["config", "set_exercise"])
def test_the_identification_exercise_through_the_service_converges_faster_than_the_default(
    sim_factory: Any, virtual_channel: str, tmp_path: Path, via: str
) -> None:
    """Issue 11: the identification exercise is offered by the service (``exercise.kind`` and
    ``set_exercise``'s ``kind``). In lockstep, from the configured prior at the end of the blend
    from the hold angle, the feed-forward estimator (kalman_iv on the measured regressor)
    reaches 2 % of the patient in at most 0.6x the time of the default exercise over the same
    ROM (measured 0.32x: 0.29 s against 0.90 s), and the arm stays in that ROM."""
    results = {}
    for i, kind in enumerate(("passive_rom", "identification")):
        ch = f"{virtual_channel}-{i}"
        sim_factory("virtual", ch, **RESTING_SIM)
        ex: dict[str, Any] = {"autostart": False, "repetitions": 6}
        if via == "config":
            ex["kind"] = kind
        cfg = service_config(ch, tmp_path / kind, record=False, exercise=ex)
        svc = HilService(cfg, install_signal_handlers=False)
        try:
            open_and_start(svc)
            run_ticks(svc, 300)
            if via == "set_exercise":
                ok, why, data = svc.execute("set_exercise", {"kind": kind})
                assert ok and data["exercise"]["kind"] == kind, why
            assert svc._next_traj.kind == kind
            ok, why, _ = svc.execute("start_exercise")
            assert ok, why
            for _ in range(300):  # enabling, the plausibility check, then the exercise
                run_ticks(svc, 10)
                if svc.sup.state is S.EXERCISING:
                    break
            assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
            while not svc.runner.on_trajectory:  # the blend from the hold angle is informative too:
                run_ticks(svc, 10)  # count from the exercise's own start, from the prior
            svc.ff_estimator.reset(cfg.estimators.j_h0_kgm2, cfg.estimators.g_h0_nm)
            results[kind] = _t2_from_start(svc, 8000)
            assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
            snap = svc.snapshot()["exercise"]
            assert snap["kind"] == kind
            assert (
                svc.rom_achieved_min_rad >= -0.1 - 0.02 and svc.rom_achieved_max_rad <= 0.7 + 0.02
            )  # tracking
        finally:
            svc.close()
    t_def, t_id = results["passive_rom"][0], results["identification"][0]
    assert t_id < 8.0 and abs(results["identification"][1]) < 0.02, results
    print(results)
    assert t_id <= 0.6 * t_def, results


def test_set_exercise_refuses_an_unknown_kind_and_keeps_the_planned_exercise(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    cfg = service_config(virtual_channel, tmp_path, record=False, exercise={"autostart": False})
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        svc.open()
        before = svc._next_traj
        ok, why, _ = svc.execute("set_exercise", {"kind": "multisine"})
        assert not ok and "unknown exercise kind 'multisine'" in why and "identification" in why
        assert svc._next_traj is before
        ok, why, data = svc.execute("set_exercise", {"kind": "identification", "amplitude_rad": 0.3})
        assert ok, why
        assert svc._next_traj.kind == "identification" and svc._next_traj.rom_max_rad == pytest.approx(0.6)
        # the range check applies to the identification exercise's range too
        ok, why, _ = svc.execute("set_exercise", {"centre_rad": -0.6})
        assert not ok and "range of motion" in why
        assert svc._next_traj.kind == "identification"
    finally:
        svc.close()
    with pytest.raises(ConfigError, match="exercise.kind"):
        service_config(virtual_channel, tmp_path, record=False, exercise={"kind": "chirp"})
