#!/usr/bin/env python3
"""A fingerprint of the service's ticks in lockstep, to show that a refactor changed no behaviour.

Runs the service (lockstep, virtual bus, the simulated drive in this process, every estimator on,
an autostarted 3-repetition exercise, then the orderly stop at ``0.8 x --ticks`` ms) and hashes,
after every tick, the values the tick produces: time, angle, velocity, acceleration, the reference
and its derivatives, torque, offset, current reference, y_k, the feed-forward, the estimator
update count, the supervisor state, the hold angle, the ROM achieved, every estimator's
estimates and variances, the error counters; and, as ``ring_sha256``, every telemetry record the
tick wrote into the ring (all its columns but the loop's ``wake_us`` and ``cost_us``). Timing
(wake-up, cost) is left out: only it may differ between runs. Lockstep makes the run deterministic, so two checkouts that tick alike
print the same ``sha256``. Prints JSON.

Run it for each checkout with that checkout first on the path::

    PYTHONPATH=/path/to/old .venv/bin/python tools/tick_trace.py --regressor reference
    PYTHONPATH=. .venv/bin/python tools/tick_trace.py --regressor reference
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any


def _by_hand(svc: Any) -> Any:
    """The three calls ``HilService.step`` makes, for a checkout whose service has no ``step``.

    The trace compares two checkouts with this one tool, so it must tick an older tree too."""
    loop = svc.loop

    def step() -> None:
        loop.wait_next()
        svc._tick()
        loop.tick_done()

    return step


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=16000)
    ap.add_argument(
        "--regressor",
        default="velocity_difference",
        help="estimators.regressor (velocity_difference, state_filter, reference)",
    )
    args = ap.parse_args()

    import numpy as np

    import hil
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.config.loader import compose_service_config
    from hil.service.hilservice import HilService

    ch = f"tick-trace-{os.getpid()}"
    doc: dict[str, Any] = {
        "bus": {"interface": "virtual", "channel": ch},
        # homed onto the lower end stop at start-up, as the rig is: an unreferenced drive is never
        # enabled, and a trace that stays idle fingerprints nothing of the tick
        "drive": {
            "driver": "cia402",
            "drive_heartbeat_timeout_s": 60.0,
            "homing_at_startup": True,
            "home_position_rad": -0.7,
        },
        "loop": {"mode": "lockstep"},
        "exercise": {
            "autostart": True,
            "amplitude_rad": 0.4,
            "period_s": 2.0,
            "centre_rad": 0.3,
            "repetitions": 3,
        },
        "telemetry": {
            "data_dir": str(Path(tempfile.mkdtemp(prefix="tick-trace-")) / "data"),
            "record": False,
        },
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},
        "estimators": {"regressor": args.regressor},
    }
    svc = HilService(
        compose_service_config(doc, source="tick_trace"),
        install_signal_handlers=False,
        duration_s=args.ticks * 0.001 * 0.8,
    )
    sim = SimDrive(
        BusConfig("virtual", ch),
        SimDriveConfig.from_mapping(
            {"lockstep": True, "theta0_rad": -0.7, "theta_min_rad": -0.7, "node_id": 1}
        ),
    )
    sim.start()
    h = hashlib.sha256()
    hr = hashlib.sha256()
    ticks = 0
    states: list[str] = []
    try:
        svc.open()
        svc.sup.reset(0.0)
        svc.loop.start()
        step = getattr(svc, "step", None) or _by_hand(svc)
        ring = svc.ring
        timing = [n for n in ("wake_us", "cost_us") if n in ring.layout.names]

        def drain_ring() -> None:
            _first, payload = ring.drain()
            rows = np.frombuffer(payload, dtype=ring.layout.dtype).copy()
            for n in timing:
                rows[n] = 0.0
            hr.update(rows.tobytes())

        for _ in range(args.ticks):
            step()
            if ring.pending() >= ring.capacity // 2:
                drain_ring()
            v = (
                svc.t_s,
                svc.theta_rad,
                svc.dtheta_rad_s,
                svc.ddtheta_rad_s2,
                svc.theta_ref_rad,
                svc.dtheta_ref_rad_s,
                svc.ddtheta_ref_rad_s2,
                svc.torque_nm,
                svc.offset_nm,
                svc.current_ref_a,
                svc.y_nm,
                svc.ff_h_nm,
                svc.est_updates,
                svc.sup.state.value,
                svc.hold_rad,
                svc.rom_achieved_min_rad,
                svc.rom_achieved_max_rad,
                # a public property of the service, or (an older tree) its private attribute
                getattr(svc, "ddtheta_ref_used_rad_s2", None)
                if hasattr(type(svc), "ddtheta_ref_used_rad_s2")
                else getattr(svc, "_ddref_used"),  # noqa: B009 - an older tree only
                svc.tick_errors,
                svc.tpdo_missing,
                tuple((e.j_h_kgm2, e.g_h_nm, e.var_j_h, e.var_g_h) for e in svc.estimators),
                svc._done,
            )
            h.update(repr(v).encode())
            ticks += 1
            if not states or states[-1] != svc.sup.state.value:
                states.append(svc.sup.state.value)
            if svc._done:
                break
        drain_ring()
    finally:
        svc.close()
        sim.stop()
    print(
        json.dumps(
            {
                "hil": str(Path(hil.__file__).parent),
                "regressor": args.regressor,
                "ticks": ticks,
                "states": states,
                "sha256": h.hexdigest(),
                "ring_sha256": hr.hexdigest(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
