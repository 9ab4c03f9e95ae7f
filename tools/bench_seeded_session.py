#!/usr/bin/env python3
"""Does a known patient converge faster? Two sessions of the same simulated patient, in lockstep.

Session 1 starts the estimators from the anthropometric default of the config (Winter, 70 kg,
1.70 m: J_H0 = 0.065 kg m^2, g_h0 = 2.557 Nm) and records the patient's final estimate in the
patient store at its end. Session 2 starts a new service for the same pseudonymous patient: the
service seeds the estimators from that record (``kalman_pc`` also gets the recorded variance,
floored at ``service.seed_prior_rel_std``). Both run the real code path in one process: the
service tick, ``Cia402Drive``, a python-can ``virtual`` bus and the simulated EPOS4 (lockstep, so
the two sessions see identical physics and the comparison is not timing noise).

Prints JSON: per session and estimator, the time after which both parameters stay within 2 %
(and 5 %) of the simulated truth, counted from the first estimator update, and the final errors.

Usage: python tools/bench_seeded_session.py [--duration S] [--patient-file config/patients/X.yaml]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.base import BusConfig  # noqa: E402
from drivers.sim.config import SimDriveConfig  # noqa: E402
from drivers.sim.drive import SimDrive  # noqa: E402
from hil.config.loader import compose_service_config, read_yaml  # noqa: E402
from hil.core.metrics import joint_settling_time  # noqa: E402
from hil.service.hilservice import HilService  # noqa: E402
from hil.service.telemetry.reader import read_session  # noqa: E402

PATIENT_ID = "P-0001"


def run_session(data_dir: Path, patient: dict[str, Any], duration_s: float) -> dict[str, Any]:
    """One lockstep session of PATIENT_ID; returns the summary and the settling figures."""
    channel = f"seeded-{uuid.uuid4().hex[:8]}"
    sim_cfg = SimDriveConfig.from_mapping(
        {"lockstep": True, "theta0_rad": -0.7, "theta_min_rad": -0.7, "patient": patient}, source="bench"
    )
    drive = SimDrive(BusConfig("virtual", channel), sim_cfg)
    drive.start()
    cfg = compose_service_config(
        {
            "bus": {"interface": "virtual", "channel": channel},
            "drive": {"driver": "cia402", "drive_heartbeat_timeout_s": 1.0},
            "loop": {"mode": "lockstep"},
            "exercise": {"autostart": True, "amplitude_rad": 0.4, "period_s": 2.0, "centre_rad": 0.3},
            "telemetry": {"data_dir": str(data_dir)},
            "control": {"enabled": False},
            "safety": {"rom_min_rad": -0.7},
            "service": {"patient_id": PATIENT_ID},
        },
        source="bench",
    )
    svc = HilService(cfg, duration_s=duration_s, install_signal_handlers=False)
    try:
        svc.open()
        summary = svc.run()
    finally:
        svc.close()
        drive.stop()
    sess = read_session(summary["session_file"])
    rec = sess.records
    upd = rec["est_update"] > 0.5
    t = rec["t_s"][upd] - rec["t_s"][upd][0]
    truth_j, truth_g = float(patient["j_h_kgm2"]), float(patient["g_h_nm"])
    seeded = any(e.get("kind") == "session_start" and e.get("seeded") for e in sess.events)
    out: dict[str, Any] = {"seeded": seeded, "estimators": {}}
    for name in summary["estimates"]:
        j = rec[f"{name}.j_h_kgm2"][upd]
        g = rec[f"{name}.g_h_nm"][upd]
        res: dict[str, Any] = {
            "j_h0": float(j[0]),
            "g_h0": float(g[0]),
            "j_h_final": float(j[-1]),
            "g_h_final": float(g[-1]),
            "j_h_err_pct": 100.0 * abs(j[-1] - truth_j) / truth_j,
            "g_h_err_pct": 100.0 * abs(g[-1] - truth_g) / truth_g,
        }
        for tol in (0.02, 0.05):
            ts = joint_settling_time(t, [j, g], truths=(truth_j, truth_g), tol=tol)
            res[f"t_{int(tol * 100)}pct_s"] = (
                None if ts is None or not math.isfinite(ts) else round(float(ts), 4)
            )
        out["estimators"][name] = res
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="each session's exercise duration (s)")
    ap.add_argument(
        "--patient-file",
        default=str(ROOT / "config/patients/paper.yaml"),
        help="the simulated patient (a config/patients/*.yaml file)",
    )
    args = ap.parse_args()
    patient = read_yaml(args.patient_file)["sim"]["patient"]
    with tempfile.TemporaryDirectory(prefix="hil-seeded-") as tmp:
        data_dir = Path(tmp)
        first = run_session(data_dir, patient, args.duration)
        second = run_session(data_dir, patient, args.duration)
    print(
        json.dumps(
            {
                "patient": patient,
                "duration_s": args.duration,
                "session1_default_start": first,
                "session2_seeded_start": second,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
