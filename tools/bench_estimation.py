#!/usr/bin/env python3
"""Estimation on real sensors: a sweep of the realistic simulation and of the real service.

For each point and each estimator (and the oracle: least squares on the simulator's true states
with the same prior, on every sample and on the samples kalman_iv used), over N seeds:
t to 2 %, t to 5 % (both parameters stay inside the band from then on; a run that never settles
counts as the run's length), and the signed final error (%) of J_H and g_h: mean and std.

Sweeps (``--sweep``, comma list):

* ``encoder``: encoder step {1e-5, 3.78e-5, 7.5e-5, 1.18e-4, 1.51e-4, 2e-4, 3e-4} rad at
  ``--noise-pct`` (default 1.5 % of the patient's peak current) and ``--delay`` (default 1); at
  that noise the bias target is checked over ``--bias-seeds`` (default 100: a 10-seed mean has a
  standard error of 0.3 %), with its standard error and the paired difference to the oracle
  (the ``delay`` and ``patient`` sweeps too);
* ``noise``: current noise {0, 0.5, 1, 1.5, 2} % of the peak current at ``--step`` (default the
  EPOS4 DCF's 1.51e-4 rad);
* ``delay``: {0, 1, 2} samples;
* ``patient``: paper and Winter 55/70/90 kg (config/patients);
* ``trajectory``: the default exercise against the identification exercise;
* ``service``: the real service (in-process, simulated EPOS4 on a virtual bus), lockstep and real
  time, stalls {0, 5, 10} % of the time (30 ms each, hil/service/stalls.py), ``--service-seeds`` runs
  of ``--service-s`` each; times from the estimates sampled every 10 ms.

``--quick`` runs a representative subset (fewer points). A progress bar goes to stderr; the JSON
to stdout (or ``--json PATH``); ``--plot PATH`` draws t_2% and the final J_H error against the
encoder step. Usage::

    python tools/bench_estimation.py --sweep encoder,noise --seeds 10 --json out.json --plot docs/figures/x.png
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from hil.core import metrics as m
from hil.paper.paper_cli import load_patient
from hil.paper.simulate import EPOS4_ENCODER_STEP_RAD, SimConfig, oracle_estimates, simulate_run

ROOT = Path(__file__).resolve().parents[1]
PATIENTS = {
    "paper": "paper",
    "winter-55kg": str(ROOT / "config/patients/winter-55kg-160cm.yaml"),
    "winter-70kg": str(ROOT / "config/patients/winter-70kg-170cm.yaml"),
    "winter-90kg": str(ROOT / "config/patients/winter-90kg-185cm.yaml"),
}
METHODS = ("kalman_pc", "kalman_iv")
_PEAK: dict[str, float] = {}


class Bar:
    """A minimal progress bar on stderr."""

    def __init__(self, total: int) -> None:
        self.total = max(1, total)
        self.done = 0
        self.t0 = time.perf_counter()

    def step(self, label: str) -> None:
        self.done += 1
        f = self.done / self.total
        el = time.perf_counter() - self.t0
        eta = el / f - el if f > 0 else 0.0
        sys.stderr.write(
            f"\r[{'#' * int(30 * f):<30}] {self.done}/{self.total} {el:6.0f} s, eta {eta:5.0f} s  {label[:40]:<40}"
        )
        sys.stderr.flush()
        if self.done >= self.total:
            sys.stderr.write("\n")


def peak_current_a(patient: str) -> float:
    """Largest |current| of a noise-free default run for this patient (A): the noise reference."""
    if patient not in _PEAK:
        cfg = SimConfig(
            scenario="realistic",
            methods=("kalman_iv",),
            current_noise_std_a=0.0,
            encoder_step_rad=0.0,
            patient=load_patient(PATIENTS[patient]),
            delay_samples=0,
        )
        _PEAK[patient] = float(np.max(np.abs(simulate_run(cfg, 0).current_a)))
    return _PEAK[patient]


def _times(
    t: np.ndarray, j: np.ndarray, g: np.ndarray, truth: tuple[float, float], dur: float
) -> dict[str, float]:
    out = {}
    for tol, key in ((0.02, "t2_s"), (0.05, "t5_s")):
        ts = m.joint_settling_time(t, [j, g], truths=list(truth), tol=tol)
        out[key] = dur if ts is None else ts
    out["err_j_pct"] = 100.0 * (float(j[-1]) / truth[0] - 1.0)
    out["err_g_pct"] = 100.0 * (float(g[-1]) / truth[1] - 1.0)
    return out


def _aggregate(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = rows[0].keys()
    out = {f"{k}_mean": float(np.mean([r[k] for r in rows])) for k in keys}
    out.update({f"{k}_std": float(np.std([r[k] for r in rows])) for k in ("err_j_pct", "err_g_pct")})
    return out


def sim_point(
    seeds: int,
    *,
    step: float,
    noise_pct: float,
    delay: int,
    patient: str = "paper",
    trajectory: str = "cosine",
    duration_s: float = 6.0,
    bias_seeds: int = 0,
) -> dict[str, Any]:
    pat = load_patient(PATIENTS[patient])
    sig = noise_pct / 100.0 * peak_current_a(patient)
    cfg = SimConfig(
        scenario="realistic",
        methods=METHODS,
        encoder_step_rad=step,
        current_noise_std_a=sig,
        delay_samples=delay,
        patient=pat,
        trajectory=trajectory,
        duration_s=duration_s,
    )
    truth = (pat.j_h_kgm2, pat.g_h_nm)
    per: dict[str, list[dict[str, float]]] = {}
    for s in range(seeds):
        r = simulate_run(cfg, s)
        est = dict(r.estimates)
        est["oracle"] = oracle_estimates(r)
        est["oracle_kalman_iv"] = oracle_estimates(r, r.used["kalman_iv"])
        for name, (j, g) in est.items():
            per.setdefault(name, []).append(_times(r.t_s, j, g, truth, duration_s))
    res = {name: _aggregate(rows) for name, rows in per.items()}
    bias = _bias(cfg, truth, seeds, bias_seeds, per) if bias_seeds > seeds else None
    best, orc = res["kalman_iv"], res["oracle_kalman_iv"]
    res["targets"] = {
        "t2_within_1.25x_oracle": best["t2_s_mean"] <= 1.25 * orc["t2_s_mean"],
        "err6s_within_oracle_spread": all(
            abs(best[f"err_{p}_pct_mean"]) <= abs(orc[f"err_{p}_pct_mean"]) + orc[f"err_{p}_pct_std"]
            and best[f"err_{p}_pct_std"] <= 1.5 * orc[f"err_{p}_pct_std"] + 0.05
            for p in ("j", "g")
        ),
        "bias_10_seeds_within_0.3pct": abs(best["err_j_pct_mean"]) <= 0.3
        and abs(best["err_g_pct_mean"]) <= 0.3,
        "within_2pct_by_2s": best["t2_s_mean"] <= 2.0,
    }
    if bias is not None:
        res["bias"] = bias
        res["targets"]["bias_within_0.3pct"] = (
            abs(bias["err_j_pct_mean"]) <= 0.3 and abs(bias["err_g_pct_mean"]) <= 0.3
        )
    return {
        "point": {
            "encoder_step_rad": step,
            "current_noise_pct_of_peak": noise_pct,
            "current_noise_a": sig,
            "delay_samples": delay,
            "patient": patient,
            "trajectory": trajectory,
            "seeds": seeds,
            "bias_seeds": max(seeds, bias_seeds),
        },
        "results": res,
    }


def _bias(
    cfg: SimConfig,
    truth: tuple[float, float],
    seeds: int,
    bias_seeds: int,
    per: dict[str, list[dict[str, float]]],
) -> dict[str, float]:
    """kalman_iv's bias at 6 s over ``bias_seeds`` seeds (the first ``seeds`` are reused).

    The mean over 10 seeds has a standard error of sd/sqrt(10), 0.3 % at 1.5 % current noise:
    the same size as the +-0.3 % it is checked against, and the same seeds' current noise is
    shared by every point of a sweep. So the bias is the mean over more seeds, with its standard
    error, and beside it the mean paired difference to the oracle on the same samples (the same
    noise realisation), which takes the seeds' shared luck out.
    """
    ej = [r["err_j_pct"] for r in per["kalman_iv"]]
    eg = [r["err_g_pct"] for r in per["kalman_iv"]]
    dj = [
        a["err_j_pct"] - b["err_j_pct"]
        for a, b in zip(per["kalman_iv"], per["oracle_kalman_iv"], strict=True)
    ]
    for s in range(seeds, bias_seeds):
        r = simulate_run(cfg, s)
        j, g = r.estimates["kalman_iv"]
        jo, _ = oracle_estimates(r, r.used["kalman_iv"])
        ej.append(100.0 * (float(j[-1]) / truth[0] - 1.0))
        eg.append(100.0 * (float(g[-1]) / truth[1] - 1.0))
        dj.append(ej[-1] - 100.0 * (float(jo[-1]) / truth[0] - 1.0))
    n = len(ej)
    return {
        "seeds": n,
        "err_j_pct_mean": float(np.mean(ej)),
        "err_j_pct_se": float(np.std(ej) / math.sqrt(n)),
        "err_g_pct_mean": float(np.mean(eg)),
        "err_g_pct_se": float(np.std(eg) / math.sqrt(n)),
        "paired_err_j_minus_oracle_pct_mean": float(np.mean(dj)),
        "paired_err_j_minus_oracle_pct_se": float(np.std(dj) / math.sqrt(n)),
    }


def service_point(seeds: int, *, mode: str, stall_pct: float, duration_s: float) -> dict[str, Any]:
    """The real service (in-process, simulated EPOS4 on a virtual bus); estimates every 10 ms."""
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.config.loader import compose_service_config
    from hil.service.hilservice import HilService
    from hil.service.stalls import StallInjector, StallPlan

    truth = (0.0325, 2.6736)
    per: dict[str, list[dict[str, float]]] = {}
    info: list[dict[str, Any]] = []
    for s in range(seeds):
        ch = f"bench-{os.getpid()}-{mode}-{stall_pct}-{s}"
        drive = SimDrive(
            BusConfig("virtual", ch),
            SimDriveConfig.from_mapping(
                {"node_id": 1, "lockstep": mode == "lockstep", "theta0_rad": -0.7, "theta_min_rad": -0.7}
            ),
        )
        drive.start()
        doc: dict[str, Any] = {
            "bus": {"interface": "virtual", "channel": ch},
            "drive": {"driver": "cia402", "drive_heartbeat_timeout_s": 1.0},
            "loop": {"mode": mode},
            "exercise": {
                "autostart": True,
                "amplitude_rad": 0.4,
                "period_s": 2.0,
                "centre_rad": 0.3,
                "repetitions": int(duration_s / 2.0) + 2,
            },
            "telemetry": {"data_dir": tempfile.mkdtemp(prefix="bench-est-"), "record": False},
            "control": {"enabled": False},
            "safety": {"rom_min_rad": -0.7, "tpdo_timeout_s": 0.5, "max_overrun_streak": 1000},
        }
        cfg = compose_service_config(doc, source="bench")
        svc = HilService(cfg, install_signal_handlers=False)
        if stall_pct > 0:
            svc.stalls = StallInjector(
                StallPlan(seed=s, fraction=stall_pct / 100.0, stall_s=0.03), dt_s=cfg.dt_s
            )
        ts: list[float] = []
        tr: dict[str, list[tuple[float, float]]] = {e.name: [] for e in svc.estimators}
        t_ex = None
        try:
            svc.open()
            svc.sup.reset(0.0)
            svc.loop.start()
            while svc.t_s < duration_s + 2.0:
                svc.step(10)
                if t_ex is None and svc.est_updates > 0:
                    t_ex = svc.t_s
                if t_ex is not None:
                    ts.append(svc.t_s - t_ex)
                    for e in svc.estimators:
                        tr[e.name].append((e.j_h_kgm2, e.g_h_nm))
                if t_ex is not None and svc.t_s - t_ex >= duration_s:
                    break
            info.append(
                {
                    "stalls": svc.stalls.summary() if svc.stalls else None,
                    "irregular_samples": svc.irregular_samples,
                    "state": svc.sup.state.value,
                    "ff_trusted": svc.ff.trusted,
                }
            )
        finally:
            svc.close()
            drive.stop()
        t = np.asarray(ts)
        for name, vals in tr.items():
            if len(vals) < 2:
                continue
            a = np.asarray(vals)
            per.setdefault(name, []).append(_times(t, a[:, 0], a[:, 1], truth, duration_s))
    return {
        "point": {"service": mode, "stall_pct": stall_pct, "seeds": seeds, "duration_s": duration_s},
        "results": {name: _aggregate(rows) for name, rows in per.items()},
        "runs": info,
    }


def plan(args: argparse.Namespace) -> list[tuple[str, dict[str, Any]]]:
    sweeps = [s.strip() for s in args.sweep.split(",") if s.strip()]
    q = args.quick
    steps = (
        (1e-5, 7.5e-5, 1.51e-4, 2e-4, 3e-4)
        if q
        else (1e-5, 3.78e-5, 7.5e-5, 1.18e-4, EPOS4_ENCODER_STEP_RAD, 2e-4, 3e-4)
    )
    noises = (0.0, 0.5, 1.5, 2.0) if q else (0.0, 0.5, 1.0, 1.5, 2.0)
    pts: list[tuple[str, dict[str, Any]]] = []
    for sw in sweeps:
        if sw == "encoder":
            pts += [
                ("sim", dict(step=s, noise_pct=args.noise_pct, delay=args.delay, bias_seeds=args.bias_seeds))
                for s in steps
            ]
            pts += [
                ("sim", dict(step=s, noise_pct=0.5, delay=args.delay)) for s in steps
            ]  # a good current sensor
        elif sw == "noise":
            pts += [("sim", dict(step=args.step, noise_pct=n, delay=args.delay)) for n in noises]
        elif sw == "delay":
            pts += [
                ("sim", dict(step=args.step, noise_pct=args.noise_pct, delay=d, bias_seeds=args.bias_seeds))
                for d in (0, 1, 2)
            ]
        elif sw == "patient":
            pts += [
                (
                    "sim",
                    dict(
                        step=args.step,
                        noise_pct=args.noise_pct,
                        delay=args.delay,
                        patient=p,
                        bias_seeds=args.bias_seeds,
                    ),
                )
                for p in PATIENTS
            ]
        elif sw == "trajectory":
            pts += [
                ("sim", dict(step=args.step, noise_pct=args.noise_pct, delay=args.delay, trajectory=t))
                for t in ("cosine", "identification")
            ]
        elif sw == "service":
            modes = ("lockstep",) if args.no_realtime else ("lockstep", "realtime")
            pts += [
                ("service", dict(mode=mo, stall_pct=sp, duration_s=args.service_s))
                for mo in modes
                for sp in (0.0, 5.0, 10.0)
            ]
        else:
            raise SystemExit(f"unknown sweep {sw!r} (encoder, noise, delay, patient, trajectory, service)")
    return pts


def plot(doc: dict[str, Any], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [
        p
        for p in doc["points"]
        if "encoder_step_rad" in p["point"]
        and p["point"]["trajectory"] == "cosine"
        and p["point"]["delay_samples"] == doc["args"]["delay"]
        and p["point"]["patient"] == "paper"
    ]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for noise, ls in ((doc["args"]["noise_pct"], "-"), (0.5, "--")):
        sel = sorted(
            (p for p in pts if p["point"]["current_noise_pct_of_peak"] == noise),
            key=lambda p: p["point"]["encoder_step_rad"],
        )
        if not sel:
            continue
        x = [p["point"]["encoder_step_rad"] for p in sel]
        for name, col in (("kalman_pc", "C1"), ("kalman_iv", "C0"), ("oracle_kalman_iv", "k")):
            ax[0].plot(
                x,
                [p["results"][name]["t2_s_mean"] for p in sel],
                ls,
                color=col,
                marker="o",
                label=f"{name}, {noise:g} % noise",
            )
            ax[1].plot(
                x,
                [p["results"][name]["err_j_pct_mean"] for p in sel],
                ls,
                color=col,
                marker="o",
                label=f"{name}, {noise:g} % noise",
            )
    ax[0].set_ylabel("mean time to 2 % (s; 6 s = never)")
    ax[1].set_ylabel("J_H error at 6 s, mean over seeds (%)")
    ax[1].axhspan(-0.3, 0.3, color="g", alpha=0.15)
    ax[1].set_ylim(-15, 5)
    for a in ax:
        a.set_xscale("log")
        a.set_xlabel("encoder step at the joint (rad)")
        a.legend(fontsize=7)
    fig.suptitle(f"Realistic scenario, {doc['args']['seeds']} seeds, delay {doc['args']['delay']} sample(s)")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweep", default="encoder,noise,delay,patient,trajectory,service")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument(
        "--bias-seeds",
        type=int,
        default=100,
        help="seeds of the bias check at the encoder sweep's noise (default 100; <= --seeds: off)",
    )
    ap.add_argument("--quick", action="store_true", help="a representative subset of the points")
    ap.add_argument(
        "--noise-pct", type=float, default=1.5, help="current noise, %% of the peak current (default 1.5)"
    )
    ap.add_argument(
        "--step", type=float, default=EPOS4_ENCODER_STEP_RAD, help="encoder step (rad) of the other sweeps"
    )
    ap.add_argument("--delay", type=int, default=1)
    ap.add_argument("--service-seeds", type=int, default=3)
    ap.add_argument(
        "--service-s", type=float, default=12.0, help="service run length after estimation starts (s)"
    )
    ap.add_argument("--no-realtime", action="store_true", help="service sweep in lockstep only")
    ap.add_argument("--json", help="write the JSON here instead of stdout")
    ap.add_argument("--plot", help="PNG of t_2%% and the J_H error against the encoder step")
    args = ap.parse_args()
    pts = plan(args)
    bar = Bar(len(pts))
    out = []
    t0 = time.perf_counter()
    for kind, kw in pts:
        if kind == "sim":
            out.append(sim_point(args.seeds, **kw))
        else:
            out.append(service_point(args.service_seeds, **kw))
        bar.step(json.dumps(kw))
    doc = {"args": vars(args), "wall_s": time.perf_counter() - t0, "peak_current_a": _PEAK, "points": out}
    text = json.dumps(
        doc,
        indent=1,
        allow_nan=False,
        default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else str(o),
    )
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)
    if args.plot:
        plot(doc, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
