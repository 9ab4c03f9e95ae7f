#!/usr/bin/env python3
"""What a command flood on the control socket costs the real-time loop.

Starts the simulated drive and ``hil run`` (real time, SCHED_FIFO where permitted) as
``tools/soak.py`` does, then measures the loop's missed deadlines and wake-up latency in two
phases of ``--phase-s`` each, from the service's own counters (``get_status`` snapshots at the
phase boundaries):

1. quiet: no client but the one reading the counters;
2. flood: one client sending ``--rate`` (9000) valid ``set_support`` commands per second, the
   issue's flood (each one a command the loop would have to handle).

``--no-limits`` sets the control limits out of the way (max_commands_per_s 10000, 16 MiB/s read
budget), which is how the server behaved before they existed; run it both ways. Before the
phases, ``tools/bench_stalls.py`` gives the machine's own baseline in the same run.

Prints JSON: {quiet, flood: {ticks, missed, missed_fraction, wake_p99_us}, sent, sent_rate,
control (the server's counters), limits, baseline}.

Usage: python tools/bench_control_flood.py [--phase-s 20] [--rate 9000] [--no-limits]
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from soak import Service, stall_baseline

from hil.service.control import ControlClient


def counters(sock: Path) -> dict[str, Any]:
    with ControlClient(sock, timeout_s=5.0) as c:
        r = c.request("get_status", timeout_s=5.0)
    loop = r["data"]["loop"]
    return {"ticks": loop["ticks"], "missed": loop["missed"], "wake_p99_us": loop.get("wake_p99_us")}


def phase(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    ticks = b["ticks"] - a["ticks"]
    missed = b["missed"] - a["missed"]
    return {
        "ticks": ticks,
        "missed": missed,
        "missed_fraction": missed / ticks if ticks else None,
        "wake_p99_us_whole_run_at_end": b["wake_p99_us"],
    }


def flooder(sock: Path, rate: float, stop: threading.Event, sent: list[int]) -> None:
    line = b'{"id": 1, "cmd": "set_support", "args": {"level": 0.5}}\n'
    batch = max(1, int(rate / 1000))  # lines per millisecond
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(sock))
    s.setblocking(False)
    chunk = line * batch
    nxt = time.monotonic()
    try:
        while not stop.is_set():
            try:
                s.send(chunk)
                sent[0] += batch
            except BlockingIOError:
                sent[1] += batch  # the server stopped reading us: the kernel holds the flood back
            try:
                while s.recv(65536):
                    pass
            except (BlockingIOError, InterruptedError):
                pass
            nxt += batch / rate
            time.sleep(max(0.0, nxt - time.monotonic()))
    finally:
        s.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase-s", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=9000.0, help="commands/s in the flood")
    ap.add_argument("--baseline-s", type=float, default=10.0)
    ap.add_argument("--fifo", type=int, default=50)
    ap.add_argument("--no-limits", action="store_true")
    args = ap.parse_args()
    baseline = stall_baseline(args.baseline_s, args.fifo) if args.baseline_s > 0 else None
    work = Path(tempfile.mkdtemp(prefix="hil-flood-"))
    svc = Service(2 * args.phase_s + 20.0, work, no_limits=args.no_limits)
    try:
        svc.start()
        time.sleep(3.0)  # past the start-up transient
        c0 = counters(svc.sock)
        time.sleep(args.phase_s)
        c1 = counters(svc.sock)
        stop = threading.Event()
        sent = [0, 0]
        t = threading.Thread(target=flooder, args=(svc.sock, args.rate, stop, sent), daemon=True)
        t0 = time.monotonic()
        t.start()
        time.sleep(args.phase_s)
        c2 = counters(svc.sock)
        stop.set()
        t.join(5)
        dt = time.monotonic() - t0
        with ControlClient(svc.sock, timeout_s=5.0) as c:
            c.request("get_status")
        svc.svc.terminate()
        svc.wait(30)
        summary = svc.summary() or {}
        out = {
            "limits": not args.no_limits,
            "quiet": phase(c0, c1),
            "flood": phase(c1, c2),
            "sent": sent[0],
            "held_back_by_kernel": sent[1],
            "sent_rate_per_s": sent[0] / dt,
            "control": summary.get("control"),
            "realtime": summary.get("realtime"),
            "final_state": summary.get("final_state"),
            "baseline": baseline,
        }
    finally:
        svc.stop()
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
