#!/usr/bin/env python3
"""Per-update cost of each estimator and of the whole tick computation, printed as JSON.

The tick is what the service computes per sample: state filter + RTOB + every estimator + trajectory
+ PID + Fig. 6 current reference (no I/O, no plant). Inputs are a recorded closed-loop run of
:mod:`hil.paper.simulate` (realistic scenario) so branches are representative. Each figure is the
median and p99 over ``--repeat`` x ``--samples`` single-call timings with ``perf_counter_ns``
(the timer's own overhead, measured the same way around an empty call, is subtracted and reported).

Usage::

    python tools/bench_core.py [--samples 6000] [--repeat 5]

The machine is shared: numbers are noisy; compare medians, rerun on a quiet machine.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import platform
import sys
import time

from hil.core.controller import PassiveRomTrajectory, Pid, current_reference_a
from hil.core.estimators import ESTIMATORS, make_estimator
from hil.core.params import PAPER_ROBOT
from hil.core.rtob import Rtob
from hil.core.statefilter import make_state_filter
from hil.paper.simulate import SimConfig, simulate_run


def _stats(ns: list[int], overhead_ns: float) -> dict[str, float]:
    ns.sort()
    n = len(ns)
    med = ns[n // 2] - overhead_ns
    p99 = ns[min(n - 1, int(math.ceil(0.99 * n)) - 1)] - overhead_ns
    return {"median_us": round(max(med, 0.0) / 1000.0, 3), "p99_us": round(max(p99, 0.0) / 1000.0, 3), "n": n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument(
        "--state-filter", default="kalman_ca", help="state filter kind in the tick (default kalman_ca)"
    )
    args = ap.parse_args(argv)
    cfg = SimConfig(scenario="realistic", duration_s=args.samples * 0.001)
    run = simulate_run(cfg, 0)
    n = len(run.t_s)
    a_used = run.ddtheta_used.tolist()
    cos_m = [math.cos(x) for x in run.theta_meas_rad.tolist()]
    y = run.y_nm.tolist()
    th_m = run.theta_meas_rad.tolist()
    i_m = run.current_meas_a.tolist()
    pc = time.perf_counter_ns

    gc.collect()
    gc.disable()
    try:
        # timer overhead
        samples: list[int] = []
        for _ in range(args.repeat):
            for _k in range(n):
                t0 = pc()
                t1 = pc()
                samples.append(t1 - t0)
        samples.sort()
        overhead = float(samples[len(samples) // 2])

        out: dict[str, object] = {
            "python": sys.version.split()[0],
            "machine": platform.machine(),
            "timer_overhead_ns": overhead,
            "samples_per_repeat": n,
            "repeat": args.repeat,
            "estimators": {},
        }
        for name in sorted(ESTIMATORS):
            ts: list[int] = []
            for _ in range(args.repeat):
                est = make_estimator(name, dt_s=0.001, g_rec_rad_s=200.0)
                est.reset(0.065, 2.5)
                upd = est.update
                for k in range(n):
                    t0 = pc()
                    upd(a_used[k], cos_m[k], y[k])
                    ts.append(pc() - t0)
            out["estimators"][name] = _stats(ts, overhead)  # type: ignore[index]

        rt: list[int] = []
        for _ in range(args.repeat):
            rtob = Rtob(PAPER_ROBOT, 200.0, 0.001)
            upd = rtob.update
            for k in range(n):
                t0 = pc()
                upd(i_m[k], th_m[k], 0.1)
                rt.append(pc() - t0)
        out["rtob"] = _stats(rt, overhead)

        tick: list[int] = []
        for _ in range(args.repeat):
            filt = make_state_filter(args.state_filter, 0.001)
            filt.reset(th_m[0])
            rtob = Rtob(PAPER_ROBOT, 200.0, 0.001)
            ests = [make_estimator(nm, dt_s=0.001, g_rec_rad_s=200.0) for nm in sorted(ESTIMATORS)]
            for e in ests:
                e.reset(0.065, 2.5)
            traj = PassiveRomTrajectory(0.5, 2.0, 0.0, 0.5, 100)
            pid = Pid()
            j_n, k_t, g_r = PAPER_ROBOT.j_kgm2, PAPER_ROBOT.k_t_nm_per_a, PAPER_ROBOT.g_r_nm
            cos = math.cos
            for k in range(n):
                t0 = pc()
                filt.update(th_m[k])
                yk = rtob.update(i_m[k], filt.theta_rad, filt.dtheta_rad_s)
                c = cos(filt.theta_rad)
                for e in ests:
                    e.update(filt.ddtheta_rad_s2, c, yk)
                traj.evaluate(k * 0.001)
                a_ref = pid.update(
                    traj.theta_ref_rad,
                    traj.dtheta_ref_rad_s,
                    filt.theta_rad,
                    filt.dtheta_rad_s,
                    traj.ddtheta_ref_rad_s2,
                )
                current_reference_a(a_ref, j_n, k_t, g_r * c)
                tick.append(pc() - t0)
        out["tick"] = {
            "state_filter": args.state_filter,
            "estimators": sorted(ESTIMATORS),
            **_stats(tick, overhead),
        }
    finally:
        gc.enable()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
