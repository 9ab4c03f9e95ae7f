#!/usr/bin/env python3
"""The service tick's cost in lockstep, one checkout or several side by side; prints JSON.

Each checkout runs in a worker process of its own (``PYTHONPATH`` = that checkout, so its ``hil``
and ``drivers`` are imported, with this interpreter): a :class:`HilService` in lockstep against the
simulated drive on python-can's in-process virtual bus, every estimator on (the default: all
five), the telemetry ring filled but no session file (its writer is a thread that would compete
for the GIL), no control socket. The worker warms up into EXERCISING (an exercise of many
repetitions, so that it never ends), freezes the gc's heap, then waits for its turn.

The parent runs the workers in alternation, one segment of ``--ticks`` ticks at a time, the order
swapped every round, so that both see the same machine load. Per tick, measured in the worker:

* ``tick_us``: ``HilService._tick()`` as a whole, perf_counter_ns around the call. In lockstep this
  includes the wait for the simulated drive's answer to the SYNC (the sim thread's CAN handling
  and plant physics run in that wait);
* ``drive_io_us``: the time inside the drive's ``send_sync``, ``poll`` and ``write`` (timed by
  wrapping them on the driver's class, the same wrapper in every checkout);
* ``compute_us`` = tick_us - drive_io_us: the service's own work (filter, RTOB, estimators,
  feed-forward, supervisor, reference, PID, telemetry record): what a refactor of the tick changes.

Reported per checkout: median, p90 and p99 over all ticks, and the medians of each segment; per
pair, the ratios of the medians (second checkout / first) and the median of the per-round ratios.

Usage::

    python tools/bench_tick.py [--tree NAME=PATH ...] [--rounds 10] [--ticks 2000] [--warm-ticks 3000]

Without ``--tree``, this checkout alone. The numbers on a shared machine are noisy: quote the
medians and the per-round ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent


def _spawn() -> Any:
    """This tree's :func:`hil.service.launch.spawn` (the parent only: a worker imports its own tree)."""
    sys.path.insert(0, str(REPO))
    from hil.service.launch import spawn

    return spawn


# ---- the worker -------------------------------------------------------------------------------------
def _worker(warm_ticks: int) -> None:  # noqa: C901 - set-up, then a command loop
    import gc
    import tempfile
    import time

    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.config.loader import compose_service_config
    from hil.service.hilservice import HilService
    from hil.service.safety import SupervisorState

    ch = f"bench-tick-{os.getpid()}"
    sim = SimDrive(
        BusConfig("virtual", ch),
        SimDriveConfig.from_mapping(
            {"lockstep": True, "theta0_rad": -0.7, "theta_min_rad": -0.7, "node_id": 1}
        ),
    )
    sim.start()
    tmp = tempfile.mkdtemp(prefix="bench-tick-")
    doc: dict[str, Any] = {
        "bus": {"interface": "virtual", "channel": ch},
        # the drive's heartbeat watchdog must outlast the other checkouts' segments (the worker idles)
        # homed onto the lower end stop at start-up, as the rig is: an unreferenced drive is never
        # enabled, and the warm-up would end in IDLE instead of EXERCISING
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
            "repetitions": 100000,
        },
        "telemetry": {"data_dir": str(Path(tmp) / "data"), "record": False},
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},
    }
    svc = HilService(compose_service_config(doc, source="bench_tick"), install_signal_handlers=False)
    pc = time.perf_counter_ns
    io_ns = [0]
    drive_cls: Any = None
    try:
        svc.open()
        drive_cls = type(svc.drive)

        def timed(fn: Any) -> Any:
            def wrapped(*a: Any) -> Any:
                t0 = pc()
                try:
                    return fn(*a)
                finally:
                    io_ns[0] += pc() - t0

            return wrapped

        for name in ("send_sync", "poll", "write"):
            setattr(drive_cls, name, timed(getattr(drive_cls, name)))
        svc.sup.reset(0.0)
        loop = svc.loop
        loop.start()
        tick = svc._tick
        for _ in range(warm_ticks):
            loop.wait_next()
            tick()
            loop.tick_done()
        gc.collect()
        gc.freeze()
        import hil

        print(
            json.dumps({"ready": True, "state": svc.sup.state.value, "hil": str(Path(hil.__file__).parent)}),
            flush=True,
        )
        for line in sys.stdin:
            cmd = line.split()
            if not cmd or cmd[0] == "quit":
                break
            n = int(cmd[1])
            whole = [0] * n
            io = [0] * n
            for i in range(n):
                loop.wait_next()
                io_ns[0] = 0
                t0 = pc()
                tick()
                whole[i] = pc() - t0
                io[i] = io_ns[0]
                loop.tick_done()
            print(
                json.dumps(
                    {
                        "tick_ns": whole,
                        "io_ns": io,
                        "exercising": svc.sup.state is SupervisorState.EXERCISING,
                        "tick_errors": svc.tick_errors,
                    }
                ),
                flush=True,
            )
    finally:
        svc.close()
        sim.stop()


# ---- the parent -------------------------------------------------------------------------------------
def _stats_us(ns: list[int]) -> dict[str, float]:
    s = sorted(ns)
    n = len(s)
    return {
        "median": round(s[n // 2] / 1e3, 2),
        "p90": round(s[int(n * 0.9)] / 1e3, 2),
        "p99": round(s[int(n * 0.99)] / 1e3, 2),
        "n": n,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--tree",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="a checkout to measure (repeat; the first is the reference of the ratios)",
    )
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--ticks", type=int, default=2000, help="ticks per segment")
    ap.add_argument("--warm-ticks", type=int, default=3000, help="ticks before measuring (into EXERCISING)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args.warm_ticks)
        return 0
    trees = [t.split("=", 1) for t in args.tree] or [["this", str(REPO)]]
    for t in trees:
        if len(t) != 2 or not (Path(t[1]) / "hil").is_dir():
            ap.error(f"--tree {'='.join(t)!r}: NAME=PATH to a checkout (with hil/)")
    workers: dict[str, subprocess.Popen[str]] = {}
    samples: dict[str, dict[str, list[int]]] = {}
    seg_medians: dict[str, list[float]] = {}
    notes: dict[str, Any] = {}
    spawn = _spawn()
    try:
        for name, path in trees:
            env = {**os.environ, "PYTHONPATH": str(Path(path).resolve())}
            p = spawn(
                [
                    sys.executable,
                    str(Path(__file__).resolve()),
                    "--worker",
                    "--warm-ticks",
                    str(args.warm_ticks),
                ],
                cwd=path,
                env=env,
                same_tree=False,  # the worker imports the tree it measures
                text=True,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
            )
            workers[name] = p
            assert p.stdout is not None
            ready = json.loads(p.stdout.readline())
            notes[name] = {
                "path": str(Path(path).resolve()),
                "hil_imported_from": ready["hil"],
                "state_after_warmup": ready["state"],
                "all_segments_exercising": True,
                "tick_errors": 0,
            }
            samples[name] = {"tick": [], "io": [], "compute": []}
            seg_medians[name] = []
        names = [n for n, _ in trees]
        for r in range(args.rounds):
            for name in names if r % 2 == 0 else names[::-1]:
                p = workers[name]
                assert p.stdin is not None and p.stdout is not None
                p.stdin.write(f"run {args.ticks}\n")
                p.stdin.flush()
                seg = json.loads(p.stdout.readline())
                comp = [a - b for a, b in zip(seg["tick_ns"], seg["io_ns"], strict=True)]
                samples[name]["tick"] += seg["tick_ns"]
                samples[name]["io"] += seg["io_ns"]
                samples[name]["compute"] += comp
                seg_medians[name].append(statistics.median(comp))
                notes[name]["all_segments_exercising"] &= bool(seg["exercising"])
                notes[name]["tick_errors"] = seg["tick_errors"]
    finally:
        for p in workers.values():
            if p.poll() is None:
                assert p.stdin is not None
                p.stdin.write("quit\n")
                p.stdin.flush()
                p.stdin.close()
                p.wait(timeout=30)
    out: dict[str, Any] = {
        "rounds": args.rounds,
        "ticks_per_segment": args.ticks,
        "warm_ticks": args.warm_ticks,
        "python": sys.version.split()[0],
        "cpus": os.cpu_count(),
        "trees": {},
    }
    for name in names:
        s = samples[name]
        out["trees"][name] = {
            "tick_us": _stats_us(s["tick"]),
            "drive_io_us": _stats_us(s["io"]),
            "compute_us": _stats_us(s["compute"]),
            "compute_segment_medians_us": [round(m / 1e3, 2) for m in seg_medians[name]],
            **notes[name],
        }
    ref = names[0]
    for name in names[1:]:
        a, b = out["trees"][ref], out["trees"][name]
        per_round = [y / x for x, y in zip(seg_medians[ref], seg_medians[name], strict=True)]
        out[f"ratio {name}/{ref}"] = {
            "tick_median": round(b["tick_us"]["median"] / a["tick_us"]["median"], 3),
            "tick_p99": round(b["tick_us"]["p99"] / a["tick_us"]["p99"], 3),
            "compute_median": round(b["compute_us"]["median"] / a["compute_us"]["median"], 3),
            "compute_p99": round(b["compute_us"]["p99"] / a["compute_us"]["p99"], 3),
            "compute_median_of_per_round_ratios": round(statistics.median(per_round), 3),
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
