#!/usr/bin/env python3
"""Replay a session file's recorded regressors through the estimators, offline and deterministically.

For every record with ``est_update == 1`` the exact values the service passed to
``Estimator.update`` (fields ``ddtheta_rad_s2``, ``cos_theta``, ``y_nm``, and for ``kalman_iv``
``dtheta_rad_s`` and ``ddtheta_ref_used_rad_s2``) are fed to a fresh
estimator built with the session header's settings (``metadata["estimators"]``: name, params,
initial weights; ``metadata["dt_s"]``, ``metadata["g_rec_rad_s"]``). ``estimator_reset`` events
are applied before the record whose index they carry. Where the session recorded that
estimator's columns (``<name>.j_h_kgm2`` ...), the replayed trajectory is compared with them
record by record; with the same estimator code and settings it is bit-identical.

Usage::

    python tools/replay_session.py SESSION [--estimators rls,adaline,...] [--json]

Estimators named with ``--estimators`` that the session did not run are replayed with their
defaults (and the first recorded estimator's initial weights) and have nothing to compare with.

JSON output is strict: non-finite numbers (an initial infinite variance) are written as null.

Exit status: 0 replay matches (or nothing to compare), 1 a recorded estimator does not match,
2 the file cannot be read or the session lacks what replay needs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil.errors import ConfigError, HilError
from hil.service.session import jsonable
from hil.service.telemetry.reader import Session, SessionFormatError, read_session

REQUIRED_FIELDS = ("ddtheta_rad_s2", "cos_theta", "y_nm", "est_update")
QUANTITIES = ("j_h_kgm2", "g_h_nm", "var_j_h", "var_g_h")


class ReplayError(HilError):
    """The session lacks what replay needs."""


def _specs(session: Session, names: list[str] | None) -> list[dict[str, Any]]:
    meta = session.header.metadata
    recorded = meta.get("estimators") or []
    if not isinstance(recorded, list):
        raise ReplayError("metadata.estimators must be a list of {name, params, j_h0_kgm2, g_h0_nm}")
    by_name = {}
    for spec in recorded:
        if not isinstance(spec, dict) or "name" not in spec:
            raise ReplayError(f"bad estimator spec in the session header: {spec!r}")
        by_name[spec["name"]] = spec
    if names is None:
        if not recorded:
            raise ReplayError("the session header names no estimators; pass --estimators")
        return [dict(s, recorded=True) for s in recorded]
    out = []
    default = recorded[0] if recorded else {"j_h0_kgm2": 0.0, "g_h0_nm": 0.0}
    for n in names:
        if n in by_name:
            out.append(dict(by_name[n], recorded=True))
        else:
            out.append(
                {
                    "name": n,
                    "params": {},
                    "j_h0_kgm2": default.get("j_h0_kgm2", 0.0),
                    "g_h0_nm": default.get("g_h0_nm", 0.0),
                    "recorded": False,
                }
            )
    return out


def replay(session: Session, names: list[str] | None = None) -> dict[str, Any]:
    """Replay ``session`` through the estimators.

    Args:
        session: From :func:`hil.service.telemetry.read_session`.
        names: Estimator names (default: those the session ran).

    Returns:
        A JSON-ready report (see the module docstring).

    Raises:
        ReplayError: Missing fields/metadata.
        ConfigError: Unknown estimator or bad parameters.
    """
    from hil.core.estimators import make_estimator

    meta = session.header.metadata
    rec = session.records
    missing = [f for f in REQUIRED_FIELDS if f not in session.header.names]
    if missing:
        raise ReplayError(f"the session has no field(s) {missing}; it cannot be replayed")
    try:
        dt_s = float(meta["dt_s"])
        g_rec = float(meta["g_rec_rad_s"])
    except (KeyError, TypeError, ValueError):
        raise ReplayError("the session header needs metadata.dt_s and metadata.g_rec_rad_s") from None
    specs = _specs(session, names)
    n = len(rec)
    dd = rec["ddtheta_rad_s2"].tolist()
    cs = rec["cos_theta"].tolist()
    ys = rec["y_nm"].tolist()
    upd = rec["est_update"].tolist()
    # kalman_iv's velocity (reversal gate) and instrument; NaN where a session predates them
    names_ = session.header.names
    vs = rec["dtheta_rad_s"].tolist() if "dtheta_rad_s" in names_ else [math.nan] * n
    rs = rec["ddtheta_ref_used_rad_s2"].tolist() if "ddtheta_ref_used_rad_s2" in names_ else [math.nan] * n
    gaps = 0
    if "tick" in session.header.names and n > 1:
        import numpy as np

        gaps = int(np.count_nonzero(np.diff(rec["tick"]) != 1.0))
    resets: dict[int, list[dict[str, Any]]] = {}
    for ev in session.events:
        if ev.get("kind") == "estimator_reset":
            resets.setdefault(int(ev.get("record_index", 0)), []).append(ev)

    report: dict[str, Any] = {
        "session": str(session.path),
        "records": n,
        "updates": int(sum(1 for u in upd if u == 1.0)),
        "torn_tail": session.torn_tail,
        "tail_reason": session.tail_reason,
        "closed_cleanly": session.closed_cleanly,
        "record_gaps": gaps,
        "dt_s": dt_s,
        "g_rec_rad_s": g_rec,
        "estimators": {},
    }
    all_match = True
    for spec in specs:
        name = spec["name"]
        est = make_estimator(name, dt_s=dt_s, g_rec_rad_s=g_rec, **dict(spec.get("params") or {}))
        est.reset(float(spec.get("j_h0_kgm2", 0.0)), float(spec.get("g_h0_nm", 0.0)))
        cols = [f"{name}.{q}" for q in QUANTITIES]
        have = spec.get("recorded") and all(c in session.header.names for c in cols)
        recorded = [rec[c].tolist() for c in cols] if have else None
        max_diff = [0.0, 0.0, 0.0, 0.0]
        first_mismatch = None
        for i in range(n):
            for ev in resets.get(i, ()):
                if ev.get("name") == name:
                    est.reset(float(ev["j_h0_kgm2"]), float(ev["g_h0_nm"]))
            if upd[i] == 1.0:
                est.update(dd[i], cs[i], ys[i], vs[i], rs[i])
            if recorded is not None:
                vals = (est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h)
                for q in range(4):
                    a, b = vals[q], recorded[q][i]
                    if a == b or (math.isnan(a) and math.isnan(b)):
                        continue
                    d = abs(a - b) if math.isfinite(a) and math.isfinite(b) else math.inf
                    if d > max_diff[q]:
                        max_diff[q] = d
                    if first_mismatch is None:
                        first_mismatch = {
                            "record": i,
                            "quantity": QUANTITIES[q],
                            "replayed": a,
                            "recorded": b,
                        }
        entry: dict[str, Any] = {
            "params": dict(spec.get("params") or {}),
            "j_h_kgm2": est.j_h_kgm2,
            "g_h_nm": est.g_h_nm,
            "var_j_h": est.var_j_h,
            "var_g_h": est.var_g_h,
            "n_updates": est.n_updates,
            "n_rejected": est.n_rejected,
            "diverged": est.diverged,
            "compared": bool(recorded is not None),
        }
        if recorded is not None:
            identical = first_mismatch is None
            entry.update(
                identical=identical,
                max_abs_diff={q: max_diff[k] for k, q in enumerate(QUANTITIES)},
                first_mismatch=first_mismatch,
                recorded_final={q: (recorded[k][-1] if n else None) for k, q in enumerate(QUANTITIES)},
            )
            all_match = all_match and identical
        report["estimators"][name] = entry
    report["match"] = all_match
    if gaps:
        report["note"] = (
            f"{gaps} gap(s) in the tick sequence (ring overflow): the replay cannot see the updates "
            "that were not recorded and will diverge from the recording after the first gap"
        )
    return report


def _print_table(rep: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console(width=None if sys.stdout.isatty() else 160)
    con.print(
        f"[bold]{rep['session']}[/]: {rep['records']} records, {rep['updates']} estimator updates, "
        f"torn tail: {rep['torn_tail']}{' (' + rep['tail_reason'] + ')' if rep['torn_tail'] else ''}, "
        f"closed cleanly: {rep['closed_cleanly']}"
    )
    t = Table(
        "estimator", "J_H kg m^2", "m_H g r_H Nm", "var J_H", "var g_H", "updates", "diverged", "vs recorded"
    )
    for name, e in rep["estimators"].items():
        if e["compared"]:
            cmp_ = (
                "[green]identical[/]"
                if e["identical"]
                else (
                    f"[red]differs[/] from record {e['first_mismatch']['record']} "
                    f"(max |dJ| {e['max_abs_diff']['j_h_kgm2']:.3g})"
                )
            )
        else:
            cmp_ = "not recorded"
        t.add_row(
            name,
            f"{e['j_h_kgm2']:.6g}",
            f"{e['g_h_nm']:.6g}",
            f"{e['var_j_h']:.3g}",
            f"{e['var_g_h']:.3g}",
            str(e["n_updates"]),
            str(e["diverged"]),
            cmp_,
        )
    con.print(t)
    if "note" in rep:
        con.print(f"[yellow]{rep['note']}[/]")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Replay a rehab-hil session through the estimators offline.")
    ap.add_argument("session", type=Path)
    ap.add_argument("--estimators", help="comma-separated estimator names (default: those the session ran)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    a = ap.parse_args(argv)
    names = [s.strip() for s in a.estimators.split(",") if s.strip()] if a.estimators else None
    try:
        session = read_session(a.session)
        rep = replay(session, names)
    except FileNotFoundError:
        print(f"error: {a.session}: no such file", file=sys.stderr)
        return 2
    except (SessionFormatError, ReplayError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(jsonable(rep), indent=2, allow_nan=False))
    else:
        _print_table(rep)
    return 0 if rep["match"] else 1


if __name__ == "__main__":
    sys.exit(main())
