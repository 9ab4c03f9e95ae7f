"""Reproduction of the paper's simulation study (Table III, Figs 7-10) from :mod:`hil.paper.simulate`.

:func:`run_reproduction` simulates n seeded runs of one :class:`~hil.paper.simulate.SimConfig` (every
method sees the same samples and the same initial weights), computes the metrics of
:mod:`hil.core.metrics` and returns a :class:`Reproduction` that writes

* ``table3.json``: exactly the schema of issue 2 (``scenario``, ``runs``, ``truth``, ``methods``);
  the best estimator appears under its own name and as ``best`` (its name in
  ``scenario["best_estimator"]``);
* ``details.json``: per-run values, every settling definition, batch least-squares floor;
* beside the estimators, the **information limit** (:func:`hil.paper.simulate.oracle_estimates`):
  ``oracle``, Bayesian least squares on the simulator's true states with every sample, and
  ``oracle_kalman_iv``, the same on exactly the samples ``kalman_iv`` used (its mask). They are
  in ``table3.json``'s ``methods`` and in the tables, marked as oracles, never as ``best``;
* PNG figures like the paper's Figs 7-10.

Aggregation (stated, also in docs/research/paper.md):

* ``*_median``, ``*_iqr``: over runs, of the estimate at the end of the run;
* ``*_err_pct``: ``100 |median - truth| / truth``;
* ``t_2pct_s_mean``: mean over runs of the time after which both parameters stay within 2 % of
  truth; a run that never settles counts as the run's duration (censored, so the mean is a lower
  bound that favours the method that fails more often); null only if no run settles. The number
  of unsettled runs is in ``details.json`` and the terminal table;
* ``t_stepinfo_s_mean``: mean over runs of the stepinfo-like time (2 % band of the final value,
  both parameters);
* ``max_err_pct_after[t]``: mean over runs of the largest |error| of either parameter after t.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.core import metrics as m
from hil.paper.simulate import (
    RunResult,
    SimConfig,
    batch_least_squares,
    lowpass_array,
    oracle_estimates,
    simulate_run,
)

log = logging.getLogger(__name__)

DEFAULT_T_AFTER_S = (1.222, 3.003)
"""The paper's "maximum error after t" instants (RLS 1.222 s, ADALINE 3.003 s)."""

PAPER_TABLE_III: dict[str, dict[str, float]] = {
    "adaline": {
        "j_h_median": 0.03625,
        "j_h_err_pct": 1.08,
        "j_h_iqr": 0.0004,
        "g_h_median": 2.6791,
        "g_h_err_pct": 0.20,
        "g_h_iqr": 0.0015,
        "t_settle_s": 3.186,
        "max_err_pct_after_3.003": 8.31,
    },
    "rls": {
        "j_h_median": 0.03250,
        "j_h_err_pct": 0.01,
        "j_h_iqr": 0.0000125,
        "g_h_median": 2.6731,
        "g_h_err_pct": 0.02,
        "g_h_iqr": 0.0000675,
        "t_settle_s": 1.827,
        "max_err_pct_after_1.222": 6.96,
    },
}
"""Table III and the text of Section III (IQRs, maximum errors), as printed in the paper."""


def _t_key(t: float) -> str:
    return f"{t:g}"


@dataclass
class MethodRuns:
    """Per-run metrics of one method (lists indexed by run)."""

    j_final: list[float] = field(default_factory=list)
    g_final: list[float] = field(default_factory=list)
    t_2pct: list[float | None] = field(default_factory=list)
    t_def: dict[str, list[float | None]] = field(default_factory=dict)
    t_param: dict[str, list[float | None]] = field(default_factory=dict)
    max_after: dict[str, list[float]] = field(default_factory=dict)
    diverged: list[bool] = field(default_factory=list)
    rejected: list[int] = field(default_factory=list)


@dataclass
class Reproduction:
    """Result of :func:`run_reproduction`.

    Attributes:
        cfg: The configuration.
        seeds: Seed of each run.
        truth: (J_H, g_h).
        per_method: Per-run metrics.
        batch: Batch least-squares fits per run: {"raw": [(j, g)], "phase_consistent": [(j, g)]}.
        example: The first run's recorded signals (for the figures).
        runs_for_plots: Every run's estimate trajectories (decimated) for the figures.
        wall_s: Simulation wall time (s).
    """

    cfg: SimConfig
    seeds: list[int]
    truth: tuple[float, float]
    t_after_s: tuple[float, ...]
    per_method: dict[str, MethodRuns]
    batch: dict[str, list[tuple[float, float]]]
    example: RunResult
    runs_for_plots: list[RunResult]
    wall_s: float
    oracle: dict[str, MethodRuns] = field(default_factory=dict)
    oracle_runs: list[dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=list)

    @property
    def best_name(self) -> str:
        """The estimator measured best here: the lowest t_2pct mean, then the lowest final error.

        Chosen per scenario by measurement (oracles excluded): ``kalman_pc`` on the paper's
        simulator-clean regressors, ``kalman_iv`` on measured ones (docs/research/estimation.md).
        """
        table = self.method_table(oracles=False)
        j_true, g_true = self.truth

        def key(name: str) -> tuple[float, float]:
            t = table[name]["t_2pct_s_mean"]
            return (math.inf if t is None else t, table[name]["j_h_err_pct"] + table[name]["g_h_err_pct"])

        return min(table, key=key)

    # -- aggregation -----------------------------------------------------------------------
    def _t_mean(self, ts: Sequence[float | None]) -> float | None:
        if all(t is None for t in ts):
            return None
        return float(np.mean([self.cfg.duration_s if t is None else t for t in ts]))

    def method_table(self, *, oracles: bool = True) -> dict[str, dict[str, Any]]:
        """The ``methods`` mapping of table3.json (without ``best``; with the oracles if asked)."""
        j_true, g_true = self.truth
        out: dict[str, dict[str, Any]] = {}
        items = list(self.per_method.items()) + (list(self.oracle.items()) if oracles else [])
        for name, r in items:
            jm = float(np.median(r.j_final))
            gm = float(np.median(r.g_final))
            out[name] = {
                "j_h_median": jm,
                "j_h_err_pct": abs(jm - j_true) / j_true * 100.0,
                "j_h_iqr": m.iqr(r.j_final),
                "g_h_median": gm,
                "g_h_err_pct": abs(gm - g_true) / g_true * 100.0,
                "g_h_iqr": m.iqr(r.g_final),
                "t_2pct_s_mean": self._t_mean(r.t_2pct),
                "t_stepinfo_s_mean": self._t_mean(r.t_def["final"]),
                "max_err_pct_after": {k: _finite_mean(v) for k, v in r.max_after.items()},
            }
        return out

    def table3(self) -> dict[str, Any]:
        """The table3.json document (issue 2 schema)."""
        methods = self.method_table()
        best = self.best_name
        methods["best"] = dict(methods[best])
        scenario = self.cfg.to_dict()
        scenario.update(
            {
                "best_estimator": best,
                "seeds": self.seeds,
                "t_after_s": list(self.t_after_s),
                "noise_interpretation": (
                    "paper: theta_m = theta (1 + p u1), I_m = I (1 + p u2), u ~ U(-1, 1) i.i.d., p = noise_pct/100, "
                    "on the signals the estimation sees; controller on the true state; velocity and acceleration "
                    "regressor from the simulator"
                    if self.cfg.scenario == "paper"
                    else "realistic: encoder quantization (encoder_step_rad), Gaussian current noise "
                    "(current_noise_std_a) + current quantum; state filter gives theta/dtheta (controller, RTOB) "
                    "and ddtheta (regressor)"
                ),
                "initial_weights": "same for every method in a run: "
                + (
                    "hil.core.anthropometry.generate_patients(1, seed)[0] (Winter Table 4.1 forearm + hand of a random "
                    "adult)"
                    if self.cfg.init == "anthropometric"
                    else self.cfg.init
                ),
                "aggregation": {
                    "median_iqr": "over runs, of the estimate at the end of the run; IQR = numpy linear q75 - q25",
                    "err_pct": "100 |median - truth| / truth",
                    "t_2pct_s_mean": "mean over runs of the time after which both parameters stay within 2 % of "
                    "truth; unsettled runs counted as duration_s (censored); null if no run settles",
                    "t_stepinfo_s_mean": "mean over runs; per run the later of the two parameters' times after "
                    "which |w - w_final| <= 0.02 |w_final|",
                    "max_err_pct_after": "mean over runs of max over t >= key and both parameters of |error| %",
                },
            }
        )
        return {
            "scenario": scenario,
            "runs": len(self.seeds),
            "truth": {"j_h": self.truth[0], "g_h": self.truth[1]},
            "methods": methods,
        }

    def details(self) -> dict[str, Any]:
        """Per-run values, all settling definitions and the batch least-squares floor."""
        j_true, g_true = self.truth
        per: dict[str, Any] = {}
        for name, r in list(self.per_method.items()) + list(self.oracle.items()):
            per[name] = {
                "j_final": r.j_final,
                "g_final": r.g_final,
                "t_2pct_s": r.t_2pct,
                "never_settled_2pct": sum(t is None for t in r.t_2pct),
                "t_settle_by_definition_s": r.t_def,
                "t_settle_per_parameter_s": r.t_param,
                "t_settle_mean_by_definition_s": {k: self._t_mean(v) for k, v in r.t_def.items()},
                "iqr_matlab_rule": {
                    "j_h": m.iqr(r.j_final, method="matlab"),
                    "g_h": m.iqr(r.g_final, method="matlab"),
                },
                "max_err_pct_after": r.max_after,
                "diverged": r.diverged,
                "rejected_samples": r.rejected,
            }
        floor = {}
        for kind, fits in self.batch.items():
            js = [f[0] for f in fits]
            gs = [f[1] for f in fits]
            floor[kind] = {
                "j_h": js,
                "g_h": gs,
                "j_h_median": float(np.median(js)),
                "g_h_median": float(np.median(gs)),
                "j_h_iqr": m.iqr(js),
                "g_h_iqr": m.iqr(gs),
                "j_h_err_pct": abs(float(np.median(js)) - j_true) / j_true * 100.0,
                "g_h_err_pct": abs(float(np.median(gs)) - g_true) / g_true * 100.0,
            }
        return {
            "seeds": self.seeds,
            "initial_weights": [list(r.initial) for r in self.runs_for_plots],
            "per_method": per,
            "batch_least_squares_floor": floor,
            "paper_table_iii": PAPER_TABLE_III,
            "wall_s": self.wall_s,
        }

    # -- output ----------------------------------------------------------------------------
    def write(self, out_dir: str | os.PathLike[str], *, figures: bool = True) -> list[Path]:
        """Write table3.json, details.json and (optionally) the figures; returns the paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = []
        for name, doc in (("table3.json", self.table3()), ("details.json", self.details())):
            p = out / name
            tmp = p.with_suffix(".json.tmp")
            tmp.write_text(
                json.dumps(_nan_to_null(doc), indent=2, allow_nan=False, default=_json_default) + "\n",
                encoding="utf-8",
            )
            tmp.replace(p)
            paths.append(p)
        if figures:
            paths.extend(write_figures(self, out))
        return paths

    def markdown_rows(self) -> list[list[str]]:
        """Rows of the comparison table: ours beside the paper's Table III."""
        table = self.method_table()
        rows = []
        best = self.best_name
        for name in list(self.per_method) + list(self.oracle):
            t = table[name]
            r = self.per_method[name] if name in self.per_method else self.oracle[name]
            never = sum(x is None for x in r.t_2pct)
            t2 = (
                "never"
                if t["t_2pct_s_mean"] is None
                else f"{t['t_2pct_s_mean']:.3f}" + (f" ({never} unsettled)" if never else "")
            )
            label = (
                name
                + (" (best)" if name == best else "")
                + (" (limit: true states)" if name in self.oracle else "")
            )
            rows.append(
                [
                    label,
                    f"{t['j_h_median']:.5f}",
                    f"{t['j_h_err_pct']:.2f}",
                    f"{t['j_h_iqr']:.2e}",
                    f"{t['g_h_median']:.4f}",
                    f"{t['g_h_err_pct']:.2f}",
                    f"{t['g_h_iqr']:.2e}",
                    t2,
                    f"{t['t_stepinfo_s_mean']:.3f}" if t["t_stepinfo_s_mean"] is not None else "-",
                    " / ".join("-" if v is None else f"{v:.2f}" for v in t["max_err_pct_after"].values()),
                ]
            )
            if name in PAPER_TABLE_III:
                p = PAPER_TABLE_III[name]
                rows.append(
                    [
                        f"  paper {name}",
                        f"{p['j_h_median']:.5f}",
                        f"{p['j_h_err_pct']:.2f}",
                        f"{p['j_h_iqr']:.2e}",
                        f"{p['g_h_median']:.4f}",
                        f"{p['g_h_err_pct']:.2f}",
                        f"{p['g_h_iqr']:.2e}",
                        "-",
                        f"{p['t_settle_s']:.3f}",
                        "after "
                        + ", ".join(f"{k.split('_')[-1]} s: {p[k]}" for k in p if k.startswith("max_err")),
                    ]
                )
        for kind, fits in self.batch.items():
            js = [f[0] for f in fits]
            gs = [f[1] for f in fits]
            jm, gm = float(np.median(js)), float(np.median(gs))
            rows.append(
                [
                    f"batch LS ({kind})",
                    f"{jm:.5f}",
                    f"{abs(jm / self.truth[0] - 1) * 100:.2f}",
                    f"{m.iqr(js):.2e}",
                    f"{gm:.4f}",
                    f"{abs(gm / self.truth[1] - 1) * 100:.2f}",
                    f"{m.iqr(gs):.2e}",
                    "-",
                    "-",
                    "-",
                ]
            )
        return rows

    MARKDOWN_HEADER = (
        "method",
        "J_H median",
        "J_H %err",
        "J_H IQR",
        "g_h median",
        "g_h %err",
        "g_h IQR",
        "t_2% mean (s)",
        "t_stepinfo mean (s)",
        "max %err after t",
    )

    def markdown(self) -> str:
        """The comparison as a Markdown table."""
        head = self.MARKDOWN_HEADER
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in self.markdown_rows()]
        return "\n".join(lines)


def _finite_mean(xs: Sequence[float]) -> float | None:
    vals = [x for x in xs if x is not None and math.isfinite(x)]
    if len(vals) != len(xs) or not vals:
        return None
    return float(np.mean(vals))


def _nan_to_null(o: Any) -> Any:
    """JSON has no NaN: a figure a short run could not compute (nothing converged) is null."""
    if isinstance(o, float | np.floating) and not math.isfinite(float(o)):
        return None
    if isinstance(o, dict):
        return {k: _nan_to_null(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_nan_to_null(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def evaluate_run(
    r: RunResult,
    truth: tuple[float, float],
    t_after_s: Sequence[float],
    store: dict[str, MethodRuns],
    estimates: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> None:
    """Add one run's metrics for every method (or every trajectory of ``estimates``) to ``store``."""
    j_true, g_true = truth
    for name, (j, g) in (r.estimates if estimates is None else estimates).items():
        mr = store.setdefault(name, MethodRuns())
        mr.j_final.append(float(j[-1]))
        mr.g_final.append(float(g[-1]))
        mr.t_2pct.append(m.joint_settling_time(r.t_s, [j, g], definition="truth", truths=[j_true, g_true]))
        for d in m.SETTLING_DEFINITIONS:
            mr.t_def.setdefault(d, []).append(
                m.joint_settling_time(r.t_s, [j, g], definition=d, truths=[j_true, g_true])
            )
            for pname, est, tv in (("j_h", j, j_true), ("g_h", g, g_true)):
                mr.t_param.setdefault(f"{d}/{pname}", []).append(
                    m.settling_time(r.t_s, est, definition=d, truth=tv)
                )
        for ta in t_after_s:
            mr.max_after.setdefault(_t_key(ta), []).append(
                m.max_error_pct_after(r.t_s, [j, g], [j_true, g_true], ta)
            )
        mr.diverged.append(r.diverged.get(name, False))
        mr.rejected.append(r.rejected.get(name, 0))


def run_reproduction(
    cfg: SimConfig,
    runs: int,
    seed: int = 0,
    *,
    t_after_s: Sequence[float] = DEFAULT_T_AFTER_S,
    progress: Callable[[int, int], None] | None = None,
) -> Reproduction:
    """Simulate ``runs`` seeded runs (seeds ``seed .. seed + runs - 1``) and evaluate them.

    Args:
        cfg: Scenario and methods.
        runs: Number of runs (>= 1).
        seed: First seed.
        t_after_s: Instants of the "max error after t" metric (s).
        progress: Called as ``progress(done, total)`` after each run.

    Raises:
        ConfigError: Invalid runs/seed or configuration.
    """
    from hil.core import validate as v

    runs = v.integer("runs", runs, 1, 10000)
    seed = v.integer("seed", seed, 0, 2**31 - 1)
    t_after = tuple(v.non_negative("t_after_s", t, unit="s") for t in t_after_s)
    truth = (cfg.patient.j_h_kgm2, cfg.patient.g_h_nm)
    store: dict[str, MethodRuns] = {name: MethodRuns() for name in cfg.methods}
    batch: dict[str, list[tuple[float, float]]] = {"raw": [], "phase_consistent": []}
    kept: list[RunResult] = []
    oracle: dict[str, MethodRuns] = {}
    oracle_runs: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
    t0 = time.perf_counter()
    for i in range(runs):
        r = simulate_run(cfg, seed + i)
        evaluate_run(r, truth, t_after, store)
        orc = run_oracles(r)
        evaluate_run(r, truth, t_after, oracle, orc)
        oracle_runs.append(orc)
        c = np.cos(r.theta_meas_rad)
        batch["raw"].append(batch_least_squares(r.ddtheta_used, c, r.y_nm))
        batch["phase_consistent"].append(
            batch_least_squares(
                lowpass_array(r.ddtheta_used, cfg.g_rec_rad_s, cfg.dt_s),
                lowpass_array(c, cfg.g_rec_rad_s, cfg.dt_s),
                r.y_nm,
            )
        )
        kept.append(r if i == 0 else _thin(r))
        if progress is not None:
            progress(i + 1, runs)
    wall = time.perf_counter() - t0
    log.info("simulated %d runs in %.2f s", runs, wall)
    return Reproduction(
        cfg=cfg,
        seeds=[seed + i for i in range(runs)],
        truth=truth,
        t_after_s=t_after,
        per_method=store,
        batch=batch,
        example=kept[0],
        runs_for_plots=kept,
        wall_s=wall,
        oracle=oracle,
        oracle_runs=oracle_runs,
    )


def run_oracles(r: RunResult) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The information limit of a run: ``oracle`` (every sample) and ``oracle_<m>`` on the mask of
    each estimator ``m`` that skips samples (``kalman_iv``)."""
    out = {"oracle": oracle_estimates(r)}
    for name, used in r.used.items():
        if used.size and not used.all() and name in r.estimates and not r.diverged.get(name, False):
            out[f"oracle_{name}"] = oracle_estimates(r, used)
    return out


def _thin(r: RunResult) -> RunResult:
    """Keep only what the figures need from runs other than the first."""
    empty = np.empty(0)
    return RunResult(
        seed=r.seed,
        t_s=r.t_s,
        theta_rad=empty,
        dtheta_rad_s=empty,
        ddtheta_rad_s2=empty,
        theta_ref_rad=empty,
        current_a=empty,
        current_meas_a=empty,
        theta_meas_rad=empty,
        ddtheta_used=empty,
        y_nm=empty,
        reaction_true_nm=empty,
        estimates=r.estimates,
        errors_nm=r.errors_nm,
        initial=r.initial,
        diverged=r.diverged,
        rejected=r.rejected,
    )


# -- figures ---------------------------------------------------------------------------------
def write_figures(rep: Reproduction, out: Path) -> list[Path]:
    """Figs 7-10 analogues as PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths: list[Path] = []
    ex = rep.example
    t = ex.t_s
    scen = rep.cfg.scenario

    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, ex.theta_meas_rad, lw=0.4, color="0.6", label="measured")
    ax[0].plot(t, ex.theta_rad, lw=1.0, label="true")
    ax[0].plot(t, ex.theta_ref_rad, "--", lw=0.8, label="reference")
    ax[0].set_ylabel("(a) angle (rad)")
    ax[0].legend(loc="upper right", fontsize=7)
    ax[1].plot(t, ex.dtheta_rad_s, lw=1.0)
    ax[1].set_ylabel("(b) velocity (rad/s)")
    ax[2].plot(t, ex.y_nm, lw=0.5, label="RTOB y_k")
    ax[2].plot(t, ex.reaction_true_nm, lw=1.0, label="analytic J_H dd + g_h cos")
    ax[2].set_ylabel("(c) reaction torque (Nm)")
    ax[2].legend(loc="upper right", fontsize=7)
    ax[3].plot(t, ex.ddtheta_used, lw=0.5, color="0.6", label="regressor used")
    ax[3].plot(t, ex.ddtheta_rad_s2, lw=1.0, label="true")
    ax[3].set_ylabel("(d) acceleration (rad/s^2)")
    ax[3].set_xlabel("time (s)")
    ax[3].legend(loc="upper right", fontsize=7)
    fig.suptitle(f"Fig. 7 analogue: simulation data, run seed {ex.seed} ({scen})")
    fig.tight_layout()
    paths.append(_save(fig, out / "fig07_simulation_data.png"))

    j_true, g_true = rep.truth
    fig_no = {"adaline": "fig08", "rls": "fig09"}
    for name in rep.per_method:
        fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
        for r in rep.runs_for_plots:
            j, g = r.estimates[name]
            tt = r.t_s
            ax[0].plot(tt, r.errors_nm[name], lw=0.3)
            ax[1].plot(tt, j, lw=0.6)
            ax[2].plot(tt, g, lw=0.6)
        if rep.oracle_runs:  # the information limit of the first run, on this method's samples
            orc = rep.oracle_runs[0]
            oj, og = orc.get(f"oracle_{name}", orc["oracle"])
            ax[1].plot(rep.runs_for_plots[0].t_s, oj, "k--", lw=0.9, label="oracle (true states), run 1")
            ax[2].plot(rep.runs_for_plots[0].t_s, og, "k--", lw=0.9, label="oracle (true states), run 1")
        for a, tv in ((ax[1], j_true), (ax[2], g_true)):
            a.axhline(tv, color="k", lw=0.8)
            a.axhspan(tv * 0.98, tv * 1.02, color="g", alpha=0.12, label="truth +-2 %")
            a.set_ylim(tv * 0.5, tv * 1.5)
            a.legend(loc="upper right", fontsize=7)
        ax[0].set_ylabel("(a) error e (Nm)")
        ax[1].set_ylabel("(b) J_H (kg m^2)")
        ax[2].set_ylabel("(c) m_H g r_H (Nm)")
        ax[2].set_xlabel("time (s)")
        fig.suptitle(f"Estimation with {name} ({scen}, {len(rep.runs_for_plots)} runs)")
        fig.tight_layout()
        paths.append(_save(fig, out / f"{fig_no.get(name, 'fig09x')}_{name}.png"))

    fig, ax = plt.subplots(1, 2, figsize=(10, 4.8))
    names = list(rep.per_method)
    # boxes: IQR (numpy's linear percentiles, as in the tables); line: median; whiskers: min and max
    ax[0].boxplot([rep.per_method[n].j_final for n in names], whis=(0, 100))
    ax[0].axhline(j_true, color="k", lw=0.8, ls="--", label=f"truth {j_true:.4g}")
    ax[0].set_title("(a) final J_H (kg m^2)")
    ax[1].boxplot([rep.per_method[n].g_final for n in names], whis=(0, 100))
    ax[1].axhline(g_true, color="k", lw=0.8, ls="--", label=f"truth {g_true:.4g}")
    ax[1].set_title("(b) final m_H g r_H (Nm)")
    for a in ax:
        a.set_xticks(range(1, len(names) + 1), names, rotation=20)
        a.set_xlabel("estimator")
        a.legend(loc="best", fontsize=8)
    fig.suptitle(
        f"Fig. 10 analogue: final estimates over n = {len(rep.seeds)} runs ({scen}); "
        "box = IQR, line = median, whiskers = min/max"
    )
    fig.tight_layout()
    paths.append(_save(fig, out / "fig10_boxplots.png"))

    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name in names:
        j, g = ex.estimates[name]
        ax[0].plot(t, m.error_pct(j, j_true), lw=0.8, label=name)
        ax[1].plot(t, m.error_pct(g, g_true), lw=0.8, label=name)
    for name, (j, g) in rep.oracle_runs[0].items() if rep.oracle_runs else ():
        ax[0].plot(t, m.error_pct(j, j_true), "--", lw=0.9, label=name + " (limit)")
        ax[1].plot(t, m.error_pct(g, g_true), "--", lw=0.9, label=name + " (limit)")
    for a, lab in ((ax[0], "J_H error (%)"), (ax[1], "g_h error (%)")):
        a.axhspan(-2, 2, color="g", alpha=0.12)
        a.set_ylim(-20, 20)
        a.set_ylabel(lab)
        a.legend(fontsize=7)
    ax[1].set_xlabel("time (s)")
    fig.suptitle(f"All methods on run seed {ex.seed} ({scen})")
    fig.tight_layout()
    paths.append(_save(fig, out / "convergence_all_methods.png"))
    return paths


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = [
    "PAPER_TABLE_III",
    "DEFAULT_T_AFTER_S",
    "Reproduction",
    "MethodRuns",
    "run_reproduction",
    "evaluate_run",
    "write_figures",
]
