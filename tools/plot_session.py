#!/usr/bin/env python3
"""Plot a rehab-hil session file to PNGs.

Usage::

    python tools/plot_session.py SESSION --out DIR [--truth-j-h KGM2 --truth-g-h NM] [--json]

Writes (each only if the session has the fields it needs):

* ``angle.png``       theta and theta_ref vs time, with the tracking error
* ``estimates.png``   every estimator's J_H and m_H g r_H vs time; the truth as dashed lines
                      when known: ``--truth-*``, else the header's (``metadata["truth"]``, or the
                      simulated patient of the config's ``sim.patient``: :func:`hil.service.export.session_truth`)
* ``feedforward.png`` gravity feed-forward torque applied, split into the robot's own gravity
                      (g_r cos theta, always on while the drive is powered) and the supported human
                      part; "human part on" is shaded where ``ff_active`` says it is applied
* ``state.png``       supervisor state timeline (names from ``metadata["state_codes"]``)
* ``loop.png``        wake-up latency and tick cost: median and max per 100 ms on a linear axis up
                      to twice the larger p99 (the ticks above it counted), and their histogram

Titles name the session by its start time and patient, not by its file name.

Prints the list of files written (JSON with ``--json``). Exit status 2 if the file cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hil.service.export import UNASSIGNED, patient_segments, session_truth
from hil.service.telemetry.reader import Session, SessionFormatError, read_session

QUANT = (("j_h_kgm2", "$J_H$ (kg m$^2$)"), ("g_h_nm", "$m_H g r_H$ (Nm)"))
LABELS = {
    "wake_us": "wake-up latency (µs)",
    "cost_us": "tick cost (µs)",
    "theta_rad": "angle θ",
    "theta_ref_rad": "reference θ_ref",
    "ff_nm": "feed-forward applied",
    "support_level": "support level",
}
ESTIMATOR_LABELS = {
    "rls": "RLS",
    "adaline": "ADALINE",
    "rls_pc": "RLS, phase-consistent",
    "kalman_pc": "Kalman, phase-consistent",
}


def session_title(s: Session) -> str:
    """'session 2026-12-18 05:40 UTC, patient P0042' (and '(torn tail)')."""
    import datetime as dt

    try:
        t = dt.datetime.fromisoformat(s.header.created_at).astimezone(dt.UTC)
        when = t.strftime("%Y-%m-%d %H:%M UTC")
    except (TypeError, ValueError):
        when = "unknown start"
    pats = sorted({g.patient for g in patient_segments(s) if g.patient != UNASSIGNED})
    who = f"patient {', '.join(pats)}" if pats else "no patient session"
    return f"session {when}, {who}" + (" (torn tail)" if s.torn_tail else "")


def _time(s: Session) -> np.ndarray:
    if "t_s" in s.header.names:
        return s.records["t_s"]
    return np.arange(len(s.records), dtype=float)


def _estimator_names(s: Session) -> list[str]:
    names = []
    for n in s.header.names:
        if n.endswith(".j_h_kgm2"):
            names.append(n[: -len(".j_h_kgm2")])
    return names


def feedforward_parts(s: Session) -> tuple[np.ndarray, np.ndarray] | None:
    """``(robot_nm, human_nm)``: the applied offset ``ff_nm`` split into the robot's own gravity
    and the supported human part, or None without ``metadata.robot_nominal.g_r_nm``.

    The human part is zero where ``ff_active`` is 0 (its gain is 0); elsewhere it is what the
    offset holds beyond g_r cos(theta) (``cos_theta`` is the value the service used).
    """
    names = set(s.header.names)
    robot = s.header.metadata.get("robot_nominal") or {}
    g_r = robot.get("g_r_nm") if isinstance(robot, dict) else None
    if g_r is None or not {"ff_nm", "cos_theta", "ff_active"} <= names:
        return None
    r = s.records
    ff = r["ff_nm"].astype(float)
    human = np.where(r["ff_active"] > 0.5, ff - float(g_r) * r["cos_theta"], 0.0)
    return ff - human, human


def _truth(s: Session, j: float | None, g: float | None) -> tuple[float | None, float | None, str]:
    t = session_truth(s) or {}
    src = (
        "truth"
        if (j is not None or g is not None)
        else ("simulated truth" if t.get("source") == "config sim.patient" else "truth")
    )
    j = j if j is not None else t.get("j_h_kgm2")
    g = g if g is not None else t.get("g_h_nm")
    return j, g, src


def plot_session(
    s: Session, out: Path, *, truth_j_h: float | None = None, truth_g_h: float | None = None, dpi: int = 110
) -> list[Path]:
    """Write the PNGs for ``s`` into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    names = set(s.header.names)
    r = s.records
    t = _time(s)
    written: list[Path] = []
    title = session_title(s)

    def save(fig: Any, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        written.append(p)

    if {"theta_rad", "theta_ref_rad"} <= names:
        fig, (a1, a2) = plt.subplots(
            2, 1, sharex=True, figsize=(9, 5.5), gridspec_kw={"height_ratios": [3, 1]}
        )
        a1.plot(t, r["theta_ref_rad"], label=LABELS["theta_ref_rad"], lw=1.0, color="tab:gray", ls="--")
        a1.plot(t, r["theta_rad"], label=LABELS["theta_rad"], lw=1.0, color="tab:blue")
        a1.set_ylabel("joint angle (rad)")
        a1.legend(loc="upper right")
        a1.set_title(f"{title}: joint angle")
        a2.plot(t, (r["theta_rad"] - r["theta_ref_rad"]) * 1e3, lw=0.8, color="tab:red")
        a2.set_ylabel("θ − θ_ref (mrad)")
        a2.set_xlabel("time (s)")
        save(fig, "angle.png")

    est = _estimator_names(s)
    if est:
        tj, tg, truth_label = _truth(s, truth_j_h, truth_g_h)
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 6))
        for ax, (q, label), truth in zip(axes, QUANT, (tj, tg), strict=True):
            shown = []
            for n in est:
                col = f"{n}.{q}"
                if col in names:
                    ax.plot(t, r[col], lw=1.0, label=ESTIMATOR_LABELS.get(n, n))
                    v = r[col][len(r) // 20 :]  # skip the start-up transient when scaling
                    shown.append(v[np.isfinite(v)])
            if truth is not None:
                ax.axhline(
                    float(truth), color="k", ls="--", lw=0.9, label=f"{truth_label} {float(truth):.4g}"
                )
                shown.append(np.array([float(truth)]))
            vals = np.concatenate(shown) if shown else np.zeros(0)
            if len(vals):
                lo, hi = np.percentile(vals, [1, 99])
                lo, hi = (
                    min(lo, vals.min() if len(vals) < 3 else lo),
                    max(hi, vals.max() if len(vals) < 3 else hi),
                )
                if truth is not None:
                    lo, hi = min(lo, float(truth)), max(hi, float(truth))
                pad = 0.1 * (hi - lo) if hi > lo else max(abs(hi) * 0.1, 1e-3)
                ax.set_ylim(lo - pad, hi + pad)
            ax.set_ylabel(label)
            ax.legend(loc="best", fontsize=8)
        axes[0].set_title(f"{title}: estimates")
        axes[-1].set_xlabel("time (s)")
        save(fig, "estimates.png")

    if "ff_nm" in names:
        fig, a1 = plt.subplots(figsize=(9, 4))
        ff = r["ff_nm"].astype(float)
        a1.plot(t, ff, lw=1.0, color="tab:green", label="feed-forward applied (robot + human)")
        parts = feedforward_parts(s)
        if parts is not None:
            robot_nm, human = parts
            a1.plot(
                t,
                robot_nm,
                lw=0.9,
                ls="--",
                color="tab:gray",
                label="robot's own gravity (g_r cos θ, ramped)",
            )
            a1.plot(t, human, lw=1.0, color="tab:red", label="human part (support x estimate)")
        a1.set_ylabel("torque offset (Nm)")
        a1.set_xlabel("time (s)")
        if "ff_active" in names:
            lo, hi = a1.get_ylim()
            a1.fill_between(
                t,
                lo,
                hi,
                where=r["ff_active"] > 0.5,
                step="post",
                alpha=0.12,
                color="tab:orange",
                label="human part on (ff_active)",
                lw=0,
            )
            a1.set_ylim(lo, hi)
        h1, l1 = a1.get_legend_handles_labels()
        if "support_level" in names:
            a2 = a1.twinx()
            a2.plot(t, r["support_level"] * 100.0, lw=1.0, color="tab:purple", label="support level (%)")
            a2.set_ylim(-5, 110)
            a2.set_ylabel("support level (%)")
            h2, l2 = a2.get_legend_handles_labels()
            h1, l1 = h1 + h2, l1 + l2
        a1.legend(h1, l1, loc="lower right", fontsize=8)
        a1.set_title(f"{title}: gravity feed-forward")
        save(fig, "feedforward.png")

    if "state_code" in names:
        codes = s.header.metadata.get("state_codes") or {}
        inv = {int(v): str(k) for k, v in codes.items()} if isinstance(codes, dict) else {}
        fig, ax = plt.subplots(figsize=(9, 3))
        ax.step(t, r["state_code"], where="post", lw=1.2)
        present = sorted({int(c) for c in np.unique(r["state_code"]) if np.isfinite(c)} | set(inv))
        ax.set_yticks(present)
        ax.set_yticklabels([inv.get(c, str(c)) for c in present])
        ax.set_xlabel("time (s)")
        ax.set_title(f"{title}: supervisor state")
        for ev in s.events:
            if ev.get("kind") == "transition" and "t_s" in ev:
                ax.axvline(float(ev["t_s"]), color="tab:red", lw=0.5, alpha=0.5)
        save(fig, "state.png")

    if {"wake_us", "cost_us"} & names:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [2.2, 1]})
        cols = [(c, color) for c, color in (("wake_us", "tab:blue"), ("cost_us", "tab:orange")) if c in names]
        finite = [r[c][np.isfinite(r[c])].astype(float) for c, _ in cols]
        allv = np.concatenate(finite) if finite else np.zeros(0)
        # the axis shows the bulk: up to twice the largest p99; the ticks above are counted
        top = 2.0 * max(float(np.percentile(v, 99)) for v in finite if len(v)) if len(allv) else 1.0
        top = max(top, 1.0)
        notes = []
        win = max(1, int(round(0.1 / float(s.header.metadata.get("dt_s", 0.001)))))  # 100 ms windows
        nw = len(r) // win
        for (col, color), v in zip(cols, finite, strict=True):
            if nw:
                w = r[col][: nw * win].astype(float).reshape(nw, win)
                tw = t[: nw * win].reshape(nw, win)[:, 0]
                with np.errstate(all="ignore"):
                    a1.plot(
                        tw,
                        np.nanmax(w, axis=1),
                        lw=0.6,
                        color=color,
                        alpha=0.45,
                        label=f"{LABELS[col]}, max per 100 ms",
                    )
                    a1.plot(
                        tw,
                        np.nanmedian(w, axis=1),
                        lw=1.2,
                        color=color,
                        label=f"{LABELS[col]}, median per 100 ms",
                    )
            if len(v):
                above = int(np.count_nonzero(v > top))
                p50, p99 = np.percentile(v, [50, 99])
                a1.axhline(p99, color=color, lw=0.8, ls=":")
                notes.append(
                    f"{LABELS[col]}: p50 {p50:.0f}, p99 {p99:.0f}, max {v.max():.0f} µs"
                    + (f", {above} ticks above the axis" if above else "")
                )
                a2.hist(
                    np.minimum(v, top),
                    bins=np.linspace(0.0, top, 80),
                    color=color,
                    alpha=0.6,
                    label=LABELS[col],
                    log=True,
                )
        a1.set_ylim(0.0, top)
        a1.set_xlabel("time (s)")
        a1.set_ylabel("µs (dotted: p99)")
        a1.legend(fontsize=7, loc="upper right", framealpha=0.9)
        a1.set_title(f"{title}: loop timing", fontsize=10)
        if notes:
            a1.text(0.0, -0.17, "\n".join(notes), transform=a1.transAxes, va="top", fontsize=8)
        a2.set_xlabel("µs (the last bin holds everything above)")
        a2.set_ylabel("ticks")
        a2.legend(fontsize=8)
        save(fig, "loop.png")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Plot a rehab-hil session file to PNGs.")
    ap.add_argument("session", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--truth-j-h", type=float, default=None, help="true J_H (kg m^2) to draw")
    ap.add_argument("--truth-g-h", type=float, default=None, help="true m_H g r_H (Nm) to draw")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        s = read_session(a.session)
    except FileNotFoundError:
        print(f"error: {a.session}: no such file", file=sys.stderr)
        return 2
    except SessionFormatError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    files = plot_session(s, a.out, truth_j_h=a.truth_j_h, truth_g_h=a.truth_g_h)
    if a.json:
        print(
            json.dumps(
                {
                    "session": str(a.session),
                    "records": len(s.records),
                    "torn_tail": s.torn_tail,
                    "files": [str(f) for f in files],
                },
                indent=2,
            )
        )
    else:
        for f in files:
            print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
