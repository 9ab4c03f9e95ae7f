#!/usr/bin/env python3
"""How well the plausibility check at enable separates correct from faulty drive configurations.

For each patient (config/patients/*.yaml) and each configuration (correct; gear sign reversed;
true k_t x0.5 and x2 against the nominal the drive and the service believe), it runs the
service in lockstep against the simulated drive on a virtual bus, from the arm at rest on its
lower end stop, until the check's verdict, and prints JSON: the hold-torque ratio, the motion
ratio, the verdict, and the margins of the nearest correct and faulty ratios to the thresholds.

    python tools/bench_plausibility.py [--patients config/patients/*.yaml] [--theta0 -0.7 0.3]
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CASES = {
    "correct": ({}, {}),
    "gear_reversed": ({"gear_ratio": -13.0}, {}),
    "kt_x0.5": ({}, {"kt_factor": 0.5}),
    "kt_x2": ({}, {"kt_factor": 2.0}),
}


def run_case(
    patient: dict[str, Any], drive_cfg: dict[str, Any], sim_opt: dict[str, Any], theta0: float
) -> dict[str, Any]:
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.config.loader import compose_service_config
    from hil.service.hilservice import HilService

    ch = f"bench-plaus-{os.getpid()}-{time.monotonic_ns()}"
    sim_map: dict[str, Any] = {
        "lockstep": True,
        "theta0_rad": theta0,
        "theta_min_rad": -0.7,
        "node_id": 1,
        "patient": patient,
    }
    kf = sim_opt.get("kt_factor")
    if kf is not None:
        sim_map["robot"] = {
            "j_kgm2": 0.1,
            "k_t_nm_per_a": 1.4 * kf,
            "b_nms_per_rad": 0.3925,
            "f_s_nm": 0.2966,
            "g_r_nm": 0.981,
        }
        sim_map["drive_k_t_nm_per_a"] = 1.4 / 13.0
    sim = SimDrive(BusConfig("virtual", ch), SimDriveConfig.from_mapping(sim_map))
    sim.start()
    tmp = Path(tempfile.mkdtemp())
    doc = {
        "bus": {"interface": "virtual", "channel": ch},
        "drive": {"driver": "cia402", "drive_heartbeat_timeout_s": 1.0, **drive_cfg},
        "loop": {"mode": "lockstep"},
        "exercise": {"autostart": True},
        "telemetry": {"data_dir": str(tmp), "record": False},
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},
    }
    svc = HilService(compose_service_config(doc, source="bench"), install_signal_handlers=False)
    try:
        svc.open()
        svc.sup.reset(0.0)
        svc.loop.start()
        pl = svc.plaus
        for _ in range(5000):
            svc.step()
            if pl.verdict is not None:
                break
        return {
            "verdict": pl.verdict.name if pl.verdict else None,
            "ratio": pl.ratio,
            "motion_ratio": pl.motion_ratio,
            "state": svc.sup.state.value,
            "reason": svc.sup.reason_text(),
            "t_verdict_s": svc.t_s,
        }
    finally:
        svc.close()
        sim.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--patients", nargs="*", default=sorted(str(p) for p in (ROOT / "config" / "patients").glob("*.yaml"))
    )
    ap.add_argument("--theta0", nargs="*", type=float, default=[-0.7, 0.3])
    a = ap.parse_args()
    import yaml

    from hil.config.safety_limits import SafetyLimits

    lim = SafetyLimits()
    rows = []
    for pf in a.patients:
        patient = yaml.safe_load(Path(pf).read_text(encoding="utf-8"))["sim"]["patient"]
        for th0 in a.theta0:
            for name, (dcfg, sopt) in CASES.items():
                r = run_case(patient, dcfg, sopt, th0)
                rows.append(
                    {
                        "patient": Path(pf).stem,
                        "g_h_nm": patient["g_h_nm"],
                        "theta0_rad": th0,
                        "case": name,
                        **r,
                    }
                )
    ok = [r["ratio"] for r in rows if r["case"] == "correct" and math.isfinite(r["ratio"])]
    summary = {
        "thresholds": {"ratio_min": lim.plausibility_ratio_min, "ratio_max": lim.plausibility_ratio_max},
        "correct_ratio_range": [min(ok), max(ok)] if ok else None,
        "all_correct_pass": all(r["verdict"] == "PLAUSIBLE" for r in rows if r["case"] == "correct"),
        "all_faulty_refused": all(
            r["verdict"] not in (None, "PLAUSIBLE") for r in rows if r["case"] != "correct"
        ),
    }
    for c in CASES:
        if c == "correct":
            continue
        rs = [r["ratio"] for r in rows if r["case"] == c and math.isfinite(r["ratio"])]
        summary[f"{c}_ratio_range"] = [min(rs), max(rs)] if rs else None
    print(json.dumps({"summary": summary, "rows": rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
