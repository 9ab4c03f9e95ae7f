#!/usr/bin/env python3
"""Where an estimate's bias comes from: the regression data of a session, checked against truth.

For the records the estimators used (``est_update == 1``) it fits y = J_H ddtheta + g_H cos(theta)
by batch least squares: if the batch fit is as biased as the online estimators, the bias is in
the data, not in the estimators. It then refits without the samples that follow the loop's
bad ticks (a grid jump, a late start or an overrun), for several window lengths, and counts the
estimator updates that fell within 25 ticks after a grid jump (0 when the stall pause works).

Usage::

    python tools/session_bias.py DEMO_JSON [DEMO_JSON ...]      # hil demo -o FILE output (truth + session)
    python tools/session_bias.py --session FILE --truth-j J --truth-g G

Prints JSON, one entry per session. Exit status 2 when a file cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil.errors import HilError
from hil.service.telemetry.reader import read_session

WINDOWS_TICKS = (5, 10, 20, 50)
LATE_US = 500.0  # half a period at 1 kHz
OVERRUN_US = 900.0


def _fit(dd: np.ndarray, c: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    w = np.linalg.lstsq(np.c_[dd, c], y, rcond=None)[0]
    return float(w[0]), float(w[1])


def analyse(session_path: str | Path, truth_j: float, truth_g: float) -> dict[str, Any]:
    """The batch fit, the fits without the samples after bad ticks, and the leak count."""
    r = read_session(session_path).records
    t = r["t_s"]
    dt = np.diff(t, prepend=t[0])
    period = float(np.median(dt[1:])) if len(dt) > 1 else 0.001
    used = r["est_update"] > 0.5
    dd, c, y = r["ddtheta_rad_s2"], r["cos_theta"], r["y_nm"]
    ok = used & np.isfinite(dd) & np.isfinite(c) & np.isfinite(y)
    jumps = np.where(dt > 1.5 * period)[0]
    bad = np.where((dt > 1.5 * period) | (r["wake_us"] > LATE_US) | (r["cost_us"] > OVERRUN_US))[0]

    def rel(j: float, g: float) -> dict[str, float]:
        return {
            "j_h": j,
            "g_h": g,
            "j_h_err_pct": 100.0 * (j / truth_j - 1.0),
            "g_h_err_pct": 100.0 * (g / truth_g - 1.0),
        }

    out: dict[str, Any] = {
        "session_file": str(session_path),
        "records": int(len(r)),
        "estimator_samples": int(ok.sum()),
        "grid_jumps": int(len(jumps)),
        "bad_ticks": int(len(bad)),
        "updates_within_25_ticks_after_a_grid_jump": int(sum(used[i : i + 25].sum() for i in jumps)),
    }
    if ok.sum() < 3:
        out["batch_fit"] = None
        return out
    out["batch_fit"] = rel(*_fit(dd[ok], c[ok], y[ok]))
    without = {}
    for k in WINDOWS_TICKS:
        near = np.zeros(len(r), bool)
        for i in bad:
            near[i : i + k + 1] = True
        m = ok & ~near
        without[str(k)] = dict(rel(*_fit(dd[m], c[m], y[m])), samples=int(m.sum())) if m.sum() >= 3 else None
    out["batch_fit_without_ticks_after_bad_ones"] = without
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo_json", nargs="*", help="hil demo -o FILE outputs (truth and session file)")
    ap.add_argument("--session", help="a session file, with --truth-j and --truth-g")
    ap.add_argument("--truth-j", type=float, help="true J_H (kg m^2)")
    ap.add_argument("--truth-g", type=float, help="true m_H g r_H (Nm)")
    a = ap.parse_args(argv)
    jobs: list[tuple[str, float, float]] = []
    try:
        if a.session:
            if a.truth_j is None or a.truth_g is None:
                ap.error("--session needs --truth-j and --truth-g")
            jobs.append((a.session, a.truth_j, a.truth_g))
        for f in a.demo_json:
            d = json.loads(Path(f).read_text(encoding="utf-8"))
            jobs.append((d["session_file"], float(d["truth"]["j_h"]), float(d["truth"]["g_h"])))
        if not jobs:
            ap.error("give a demo JSON or --session")
        print(json.dumps([analyse(*job) for job in jobs], indent=2))
    except (OSError, ValueError, KeyError, HilError) as err:
        print(f"session_bias: {type(err).__name__}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
