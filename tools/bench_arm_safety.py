#!/usr/bin/env python3
"""The arm-safety failure cases, measured on the simulated arm's TRUE state (the SimDrive plant).

Run from a checkout's root (its ``hil`` is imported, so the same script measures an older
checkout too). Prints JSON: per case the peak |velocity|, the drop and excursion of the arm, the
peak true current, the time to FAULT (real-time cases) and the final state and reason.

    python tools/bench_arm_safety.py [estop_high estop_low drop late reversed heartbeat]
"""

import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.getcwd())
from pathlib import Path

from drivers.base import BusConfig
from drivers.sim.config import SimDriveConfig
from drivers.sim.drive import SimDrive
from hil.config.loader import compose_service_config
from hil.config.safety_limits import SafetyLimits
from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S


def make_cfg(channel, tmp_path, **sections):
    """The service config of tests/test_service.py: lockstep, exercise 0.3 +- 0.4 rad, 2 s."""
    doc = {
        "bus": {"interface": "virtual", "channel": channel},
        "drive": {"driver": "cia402", "drive_heartbeat_timeout_s": 1.0},
        "loop": {"mode": "lockstep"},
        "exercise": {"autostart": True, "amplitude_rad": 0.4, "period_s": 2.0, "centre_rad": 0.3},
        "telemetry": {"data_dir": str(tmp_path / "data")},
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},
    }
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v}
    return compose_service_config(doc, source="bench_arm_safety")


NEW = "stale_feedback_s" in SafetyLimits.__dataclass_fields__


class Truth:
    def __init__(s, d):
        s.d = d
        s.reset()

    def reset(s):
        p = s.d.plant
        s.t0 = time.monotonic()
        s.th0 = p.theta_rad
        s.vmax = 0
        s.imax = 0
        s.lo = s.hi = p.theta_rad

    def sample(s):
        p = s.d.plant
        s.vmax = max(s.vmax, abs(p.dtheta_rad_s))
        s.imax = max(s.imax, abs(s.d.current_a))
        s.lo = min(s.lo, p.theta_rad)
        s.hi = max(s.hi, p.theta_rad)

    def out(s):
        return {
            "peak_v_rad_s": round(s.vmax, 3),
            "drop_rad": round(s.th0 - s.lo, 4),
            "excursion_rad": round(max(s.hi - s.th0, s.th0 - s.lo), 4),
            "peak_current_a": round(s.imax, 2),
        }


def setup(lockstep, cfg_extra=None, sim_extra=None):
    ch = f"ba-{os.getpid()}-{time.monotonic_ns()}"
    m = {"lockstep": lockstep, "theta0_rad": -0.7, "theta_min_rad": -0.7, "node_id": 1, **(sim_extra or {})}
    d = SimDrive(BusConfig("virtual", ch), SimDriveConfig.from_mapping(m))
    d.start()
    ce = dict(cfg_extra or {})
    if not lockstep:
        ce.setdefault("loop", {"mode": "realtime"})
        ce.setdefault("telemetry", {"record": False})
        ce.setdefault("controller", {"kp": 2500.0, "kd": 250.0})
        saf = {"tpdo_timeout_s": 0.15, "max_overrun_streak": 1000}
        if NEW:
            saf.update(stale_feedback_s=0.03, max_feedback_lag_s=0.03, plausibility_max_error_rad=0.2)
        ce["safety"] = {**saf, **ce.get("safety", {})}
    svc = HilService(make_cfg(ch, Path(tempfile.mkdtemp()), **ce), install_signal_handlers=False)
    svc.open()
    svc.sup.reset(0.0)
    svc.loop.start()
    return d, svc, Truth(d)


def step(svc):
    """One tick through ``HilService.step``; an older checkout's service, without it, by its three calls."""
    if hasattr(svc, "step"):
        svc.step()
    else:
        svc.loop.wait_next()
        svc._tick()
        svc.loop.tick_done()


def run(svc, tr, n, until=None):
    for _ in range(n):
        step(svc)
        tr.sample()
        if until and until():
            return True
    return False


def fin(svc, d, res):
    res["final_state"] = svc.sup.state.value
    res["final_reason"] = svc.sup.reason_text()
    svc.close()
    d.stop()
    return res


def estop(end):
    d, svc, tr = setup(True)
    p = d.plant
    run(svc, tr, 20000, lambda: svc.sup.state is S.EXERCISING and svc.runner.on_trajectory)
    run(
        svc,
        tr,
        4000,
        (lambda: p.theta_rad > 0.52 and p.dtheta_rad_s > 0)
        if end == "high"
        else (lambda: p.theta_rad < 0.0 and p.dtheta_rad_s < 0),
    )
    svc.execute("estop")
    run(svc, tr, 500)
    tr.reset()
    ok, reason, _ = svc.execute("ack_fault")
    run(svc, tr, 2000)
    return fin(svc, d, {"case": f"estop+ack at {end} end", "ack_reason": reason, **tr.out()})


def drop():
    d, svc, tr = setup(False)
    ok = run(svc, tr, 6000, lambda: svc.sup.state is S.EXERCISING and abs(d.plant.dtheta_rad_s) > 0.6)
    if not ok:
        return fin(svc, d, {"case": "drop all TPDOs", "error": "never reached the injection point"})
    tr.reset()
    d.faults.drop_tpdo_permille = 1000
    t0 = time.monotonic()
    run(svc, tr, 2000, lambda: svc.sup.state is S.FAULT)
    t_safe = time.monotonic() - t0
    run(svc, tr, 300)
    return fin(
        svc, d, {"case": "drop all TPDOs (real time)", "t_fault_ms": round(t_safe * 1e3, 1), **tr.out()}
    )


def late():
    d, svc, tr = setup(False)
    ok = run(svc, tr, 6000, lambda: svc.sup.state is S.EXERCISING and abs(d.plant.dtheta_rad_s) > 0.6)
    if not ok:
        return fin(svc, d, {"case": "TPDO latency 60 ms", "error": "never reached the injection point"})
    tr.reset()
    d.faults.delay_tpdo_s = 0.06
    t0 = time.monotonic()
    run(svc, tr, 2000, lambda: svc.sup.state is S.FAULT)
    t_safe = time.monotonic() - t0
    run(svc, tr, 300)
    return fin(
        svc, d, {"case": "TPDO latency 60 ms (real time)", "t_fault_ms": round(t_safe * 1e3, 1), **tr.out()}
    )


def reversed_gear():
    d, svc, tr = setup(True, {"drive": {"gear_ratio": -13.0}})
    tr.reset()
    run(svc, tr, 8000)
    svc.request_stop()
    run(svc, tr, 8000, lambda: svc.sup.state in (S.IDLE, S.FAULT, S.ESTOP) and svc._stop_requested)
    return fin(
        svc,
        d,
        {
            "case": "gear_ratio -13 (8 s, then stop)",
            "true_range_rad": round(tr.hi - tr.lo, 3),
            "true_max_rad": round(tr.hi, 3),
            **tr.out(),
        },
    )


def heartbeat():
    d, svc, tr = setup(
        True,
        {
            "drive": {"drive_heartbeat_timeout_s": 0.5, "master_heartbeat_period_s": 0.005},
            "service": {"lockstep_timeout_s": 0.03},
        },
    )
    run(svc, tr, 20000, lambda: svc.sup.state is S.EXERCISING)
    svc.execute("pause_exercise")
    run(svc, tr, 800)
    tr.reset()
    time.sleep(1.0)
    run(svc, tr, 40)
    snap = svc.snapshot()
    phase_during = snap["bus"]["drive_phase"]
    theta_err = abs(snap["theta_rad"] - d.plant.theta_rad)
    acks = []
    for _ in range(3):
        ok, reason, _ = svc.execute("ack_fault")
        acks.append(reason)
        run(svc, tr, 300)
        if svc.sup.state is S.HOLDING:
            break
    ok, r2, _ = svc.execute("start_exercise")
    run(svc, tr, 1500)
    return fin(
        svc,
        d,
        {
            "case": "service stalled 1 s (heartbeat reaction)",
            "drive_phase_while_preop": phase_during,
            "snapshot_theta_error_rad": round(theta_err, 3),
            "acks": acks,
            "restart_ok": ok,
            "state_after_restart": svc.sup.state.value,
            **tr.out(),
        },
    )


which = sys.argv[1:] or ["estop_high", "estop_low", "drop", "late", "reversed", "heartbeat"]
fns = {
    "estop_high": lambda: estop("high"),
    "estop_low": lambda: estop("low"),
    "drop": drop,
    "late": late,
    "reversed": reversed_gear,
    "heartbeat": heartbeat,
}
out = []
for w in which:
    try:
        out.append(fns[w]())
    except Exception as e:  # noqa: BLE001 - a failing case is reported; the others still run
        out.append({"case": w, "error": repr(e)[:300]})
print(json.dumps({"code": "new" if NEW else "main", "results": out}, indent=1))
