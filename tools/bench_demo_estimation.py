#!/usr/bin/env python3
"""``hil demo``'s estimation in real time, quiet and with 10 % of the time stalled.

The topology of ``hil demo``: the simulated drive (``hil sim-drive``) in a process of its own on
udp_multicast, ``config/demo.yaml`` (the measured regressor, ``estimators.regressor:
velocity_difference``), the service in real time. The service runs in *this* process, so that
the in-process stall seam (:mod:`hil.service.stalls`) can stop its loop at seeded times: 30 ms stalls,
``--stall-pct`` of the time. The machine's own baseline (``tools/bench_stalls.py``: how much a
busy loop and an empty 1 kHz loop lose on this host) is measured in the same run and printed
beside, since on a shared VM the host's stalls add to the injected ones.

Per run: the final J_H and g_h error (%) of every estimator against the simulated patient, the
feed-forward estimator's name, the final state and reason, the loop's missed deadlines and the
stalls performed. JSON to stdout (or ``--json PATH``). Usage::

    python tools/bench_demo_estimation.py [--duration 20] [--stall-pct 0,10] [--seeds 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml

ROOT = Path(__file__).resolve().parents[1]


def baseline(duration_s: float) -> dict[str, Any] | None:
    """``tools/bench_stalls.py``'s JSON for this host, now (None if it fails)."""
    r = subprocess.run(
        [sys.executable, str(ROOT / "tools/bench_stalls.py"), "--duration-s", str(duration_s)],
        capture_output=True,
        text=True,
        timeout=duration_s * 4 + 60,
    )
    try:
        return json.loads(r.stdout)
    except ValueError:
        return None


def one_run(duration_s: float, stall_pct: float, seed: int) -> dict[str, Any]:
    from hil.config.loader import compose_service_config
    from hil.service.demo import _multicast_ok, _set_fifo, build_doc
    from hil.service.hilservice import HilService
    from hil.service.sim_launcher import start_sim_drive_process, stop_process
    from hil.service.stalls import StallInjector, StallPlan

    ns = argparse.Namespace(config=None, patient=None, duration=duration_s, lockstep=False)
    doc, src = build_doc(ns)
    doc["bus"] = dict(
        doc["bus"],
        port=random.Random(seed * 7919 + int(stall_pct * 10) + time.time_ns()).randrange(20000, 60000),
    )
    work = Path(tempfile.mkdtemp(prefix="bench-demo-est-"))
    doc["control"] = {"enabled": False}
    doc["telemetry"] = {"record": False, "data_dir": str(work / "data")}
    cfg = compose_service_config(doc, source=src)
    why = _multicast_ok(cfg.bus)
    if why:
        raise SystemExit(f"udp_multicast cannot be opened here: {why}")
    cfg_path = work / "effective.yaml"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    truth = (cfg.sim.patient.j_h_kgm2, cfg.sim.patient.g_h_nm)
    sim = start_sim_drive_process(
        cfg_path, interface=cfg.bus.interface, channel=cfg.bus.channel, lockstep=False, ready_timeout_s=20.0
    )
    # as hil demo: the drive one SCHED_FIFO priority below the service where permitted (else the
    # service's FIFO loop starves it on a loaded 2-core machine)
    _set_fifo(sim.pid, ((doc.get("loop") or {}).get("realtime") or {}).get("priority"))
    svc = None
    try:
        svc = HilService(cfg, duration_s=duration_s, install_signal_handlers=False)
        if stall_pct > 0:
            svc.stalls = StallInjector(
                StallPlan(seed=seed, fraction=stall_pct / 100.0, stall_s=0.03), dt_s=cfg.dt_s
            )
        svc.open()
        summary = svc.run()
    finally:
        if svc is not None:
            svc.close()
        stop_process(sim)
    est = {
        n: {
            "j_h_err_pct": 100.0 * (e["j_h"] / truth[0] - 1.0),
            "g_h_err_pct": 100.0 * (e["g_h"] / truth[1] - 1.0),
            "diverged": e.get("diverged"),
        }
        for n, e in summary["estimates"].items()
    }
    return {
        "stall_pct": stall_pct,
        "seed": seed,
        "duration_s": duration_s,
        "ff_estimator": svc.ff_estimator.name,
        "estimates": est,
        "final_state": summary["final_state"],
        "final_reason": summary.get("final_reason"),
        "loop": {
            k: summary["loop"].get(k)
            for k in ("ticks", "missed", "wake_p50_us", "wake_p99_us", "wake_max_us")
        },
        "stalls": svc.stalls.summary() if svc.stalls else None,
        "irregular_samples": svc.irregular_samples,
        "ff_ever_trusted": summary["feedforward"].get("ever_trusted"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="service run length (s), default 20")
    ap.add_argument("--stall-pct", default="0,10", help="comma list of stalled fractions (%%), default 0,10")
    ap.add_argument("--seeds", type=int, default=1, help="runs per stall fraction (stall seeds 0..N-1)")
    ap.add_argument(
        "--baseline-s", type=float, default=5.0, help="tools/bench_stalls.py duration (s); 0 = skip"
    )
    ap.add_argument("--json", help="write the JSON here instead of stdout")
    args = ap.parse_args()
    out: dict[str, Any] = {"args": vars(args)}
    out["baseline_before"] = baseline(args.baseline_s) if args.baseline_s > 0 else None
    runs = []
    for pct in (float(x) for x in args.stall_pct.split(",") if x.strip()):
        for s in range(args.seeds):
            runs.append(one_run(args.duration, pct, s))
            sys.stderr.write(
                json.dumps({k: runs[-1][k] for k in ("stall_pct", "seed", "final_state")}) + "\n"
            )
    out["runs"] = runs
    out["baseline_after"] = baseline(args.baseline_s) if args.baseline_s > 0 else None
    text = json.dumps(out, indent=1, default=str)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
