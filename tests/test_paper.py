"""``hil paper`` end to end (hil.cli.main) and the acceptance bar: best beats the paper's RLS."""

from __future__ import annotations

import json
import math

import pytest

from hil.cli import main
from hil.core.estimators import BEST_ESTIMATOR
from hil.paper.reproduction import run_reproduction
from hil.paper.simulate import SimConfig

METHOD_KEYS = {
    "j_h_median",
    "j_h_err_pct",
    "j_h_iqr",
    "g_h_median",
    "g_h_err_pct",
    "g_h_iqr",
    "t_2pct_s_mean",
    "t_stepinfo_s_mean",
    "max_err_pct_after",
}
FIGURES = (
    "fig07_simulation_data.png",
    "fig08_adaline.png",
    "fig09_rls.png",
    "fig10_boxplots.png",
    "convergence_all_methods.png",
    f"fig09x_{BEST_ESTIMATOR}.png",
)


def _check_schema(doc, runs):
    assert set(doc) == {"scenario", "runs", "truth", "methods"}
    assert doc["runs"] == runs
    assert set(doc["truth"]) == {"j_h", "g_h"}
    assert {"rls", "adaline", BEST_ESTIMATOR, "best"} <= set(doc["methods"])
    for name, entry in doc["methods"].items():
        assert set(entry) == METHOD_KEYS, name
        assert set(entry["max_err_pct_after"]) == {"1.222", "3.003"}
        for k in METHOD_KEYS - {"max_err_pct_after", "t_2pct_s_mean", "t_stepinfo_s_mean"}:
            assert isinstance(entry[k], float) and math.isfinite(entry[k]), (name, k)
        assert entry["t_2pct_s_mean"] is None or entry["t_2pct_s_mean"] >= 0.0
    assert doc["methods"]["best"] == doc["methods"][doc["scenario"]["best_estimator"]]
    sc = doc["scenario"]
    for key in (
        "dt_s",
        "duration_s",
        "amplitude_rad",
        "period_s",
        "noise_pct",
        "init",
        "noise_interpretation",
        "seeds",
    ):
        assert key in sc


@pytest.mark.parametrize("scenario", ["paper", "realistic"])
def test_hil_paper_end_to_end(tmp_path, scenario, capsys):
    out = tmp_path / scenario
    rc = main(["paper", "--runs", "2", "--out", str(out), "--scenario", scenario, "--seed", "3"])
    assert rc == 0
    doc = json.loads((out / "table3.json").read_text())
    _check_schema(doc, 2)
    assert doc["scenario"]["scenario"] == scenario
    assert doc["scenario"]["seeds"] == [3, 4]
    details = json.loads((out / "details.json").read_text())
    assert set(details["batch_least_squares_floor"]) == {"raw", "phase_consistent"}
    for f in FIGURES:
        assert (out / f).stat().st_size > 10_000, f
    text = capsys.readouterr().out
    assert "paper rls" in text and "| method |" in text


def test_hil_paper_rejects_bad_options(tmp_path, capsys):
    assert main(["paper", "--runs", "0", "--out", str(tmp_path / "a")]) == 1
    assert "runs" in capsys.readouterr().err
    assert main(["paper", "--runs", "1", "--out", str(tmp_path / "b"), "--methods", "rls,oracle"]) == 1
    assert "oracle" in capsys.readouterr().err
    assert main(["paper", "--runs", "1", "--out", str(tmp_path / "c"), "--lam", "1.5"]) == 1
    assert "lam" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


def _t(entry):
    t = entry["t_2pct_s_mean"]
    return math.inf if t is None else t


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper", "realistic"])
def test_best_beats_paper_rls_on_full_deterministic_data(scenario):
    """The acceptance bar of issue 2 on exactly what ``hil paper --runs 10`` computes (seeds 0-9)."""
    rep = run_reproduction(SimConfig(scenario=scenario), 10, 0)
    methods = rep.table3()["methods"]
    assert methods["best"]["t_2pct_s_mean"] is not None
    assert _t(methods["best"]) < _t(methods["rls"])
    # same data, same initial weights for every method
    assert len({tuple(r.initial) for r in rep.runs_for_plots}) == 10


def test_deterministic(tmp_path):
    a = run_reproduction(SimConfig(methods=("rls", "kalman_pc")), 2, 7).table3()
    b = run_reproduction(SimConfig(methods=("rls", "kalman_pc")), 2, 7).table3()
    assert a == b


PAPER_ROWS_BEFORE_ISSUE_11 = {
    # hil paper --runs 10 (paper scenario, seeds 0-9), as printed before the measured-regressor work
    "rls": {
        "j_h_median": 0.03240926448211652,
        "g_h_median": 2.6731887624758226,
        "j_h_iqr": 0.0005481059981023231,
        "g_h_iqr": 0.0010278321071695018,
        "t_2pct_s_mean": 4.2421,
        "t_stepinfo_s_mean": 3.235,
    },
    "adaline": {
        "j_h_median": 0.03270195855963195,
        "g_h_median": 2.673919363632949,
        "j_h_iqr": 0.0005802497255517694,
        "g_h_iqr": 0.011049580600514641,
        "t_2pct_s_mean": 5.6554,
        "t_stepinfo_s_mean": 5.1626,
    },
}


def test_paper_rls_and_adaline_rows_are_unchanged():
    """The reproduction stays honest: the paper's two estimators on the paper's scenario print the
    same figures as before the estimators for real sensors were added beside them."""
    methods = run_reproduction(SimConfig(), 10, 0).table3()["methods"]
    for name, row in PAPER_ROWS_BEFORE_ISSUE_11.items():
        for k, v in row.items():
            assert methods[name][k] == pytest.approx(v, rel=1e-9, abs=1e-12), (name, k)


def test_oracle_is_beside_every_method_and_best_is_never_an_oracle():
    rep = run_reproduction(SimConfig(scenario="realistic"), 2, 0)
    doc = rep.table3()
    assert {"oracle", "oracle_kalman_iv"} <= set(doc["methods"])
    assert not doc["scenario"]["best_estimator"].startswith("oracle")
    assert doc["scenario"]["best_estimator"] == "kalman_iv"  # measured best on measured regressors
    # the limit on true states is unbiased and at least as fast as kalman_iv on the same samples
    o = doc["methods"]["oracle_kalman_iv"]
    assert o["j_h_err_pct"] < 1.0 and o["g_h_err_pct"] < 0.2
    assert rep.oracle["oracle"].t_2pct[0] is not None
    assert "oracle (limit: true states)" in rep.markdown()


def test_realistic_options_patient_trajectory_and_bad_patient_file(tmp_path, capsys):
    patient = "config/patients/winter-55kg-160cm.yaml"
    out = tmp_path / "w55"
    rc = main(
        [
            "paper",
            "--runs",
            "1",
            "--out",
            str(out),
            "--scenario",
            "realistic",
            "--patient",
            patient,
            "--trajectory",
            "identification",
            "--delay-samples",
            "2",
            "--no-figures",
            "--methods",
            "kalman_iv",
        ]
    )
    assert rc == 0
    sc = json.loads((out / "table3.json").read_text())["scenario"]
    assert sc["trajectory"] == "identification" and sc["delay_samples"] == 2
    assert sc["patient"]["label"].startswith("Winter") and sc["encoder_step_rad"] == pytest.approx(
        2 * math.pi / (3200 * 13)
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("sim: {patient: {j_h_kgm2: -1.0, g_h_nm: 2.0}}\n", encoding="utf-8")
    assert main(["paper", "--runs", "1", "--out", str(tmp_path / "x"), "--patient", str(bad)]) == 1
    assert "j_h_kgm2" in capsys.readouterr().err
    assert (
        main(["paper", "--runs", "1", "--out", str(tmp_path / "y"), "--patient", str(tmp_path / "none.yaml")])
        == 1
    )
    assert "patient" in capsys.readouterr().err
