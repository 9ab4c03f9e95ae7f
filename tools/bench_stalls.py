#!/usr/bin/env python3
"""The machine's own baseline for loop figures: how much wall time a busy loop loses to stalls,
and how many deadlines an *empty* RtLoop misses at 1 kHz. Run it beside ``hil demo --json`` or
``tools/bench_loop.py``: whatever misses the empty loop has, no loop on this host can avoid.

Prints JSON. Usage: python tools/bench_stalls.py [--duration-s 5] [--fifo PRIORITY] [--per-cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.service.rtloop import RealtimeConfig, RtLoop, configure_realtime, gc_frozen


def _steal_ticks() -> int | None:
    """Steal time of the whole machine so far (USER_HZ ticks), from /proc/stat; None if absent."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            fields = fh.readline().split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return None


def busy_loop_stalls(duration_s: float, threshold_s: float = 0.001) -> dict[str, float | int | None]:
    """Spin on the clock; every gap between two readings longer than ``threshold_s`` is a stall.

    Each stall is checked against this process's own rusage: a stall with no context switch
    and no page fault in it was not caused by the guest's scheduler or memory (it is the
    hypervisor's). The guest's steal time over the run is reported beside it.
    """
    import resource

    gaps: list[float] = []
    silent: list[float] = []  # stalls with no context switch and no page fault of ours
    t_end = time.perf_counter() + duration_s
    steal0 = _steal_ticks()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    last = time.perf_counter()
    while last < t_end:
        now = time.perf_counter()
        if now - last > threshold_s:
            gaps.append(now - last)
            r2 = resource.getrusage(resource.RUSAGE_SELF)
            if (
                r2.ru_nivcsw == ru.ru_nivcsw
                and r2.ru_nvcsw == ru.ru_nvcsw
                and r2.ru_majflt == ru.ru_majflt
                and r2.ru_minflt == ru.ru_minflt
            ):
                silent.append(now - last)
            ru = r2
            now = time.perf_counter()  # the rusage call is not part of the stall
        last = now
    steal1 = _steal_ticks()
    gaps.sort()
    n = len(gaps)
    return {
        "duration_s": duration_s,
        "stalls_over_1ms": n,
        "lost_fraction": sum(gaps) / duration_s,
        "stall_max_ms": 1e3 * gaps[-1] if gaps else 0.0,
        "stall_median_ms": 1e3 * gaps[n // 2] if gaps else 0.0,
        "stalls_without_csw_or_fault": len(silent),
        "lost_fraction_without_csw_or_fault": sum(silent) / duration_s,
        "guest_steal_ticks": None if steal0 is None or steal1 is None else steal1 - steal0,
    }


def empty_rtloop(duration_s: float) -> dict[str, float | int]:
    """An RtLoop at 1 kHz whose tick does nothing."""
    with gc_frozen():
        d = RtLoop(0.001).run(lambda k: None, duration_s=duration_s).to_dict()
    keys = ("rate_hz", "ticks", "missed", "wake_p50_us", "wake_p99_us", "wake_max_us")
    out = {k: d[k] for k in keys}
    out["missed_fraction"] = d["missed"] / max(1, d["ticks"] + d["missed"])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=5.0)
    ap.add_argument(
        "--fifo", type=int, default=None, metavar="PRIORITY", help="SCHED_FIFO priority, if permitted"
    )
    ap.add_argument(
        "--per-cpu", action="store_true", help="also run the busy loop pinned to each CPU in turn"
    )
    args = ap.parse_args()
    rep = configure_realtime(RealtimeConfig(priority=args.fifo))
    out = {
        "realtime": str(rep),
        "busy_loop": busy_loop_stalls(args.duration_s),
        "empty_rtloop_1khz": empty_rtloop(args.duration_s),
    }
    if args.per_cpu and hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        per = {}
        for cpu in cpus:
            os.sched_setaffinity(0, {cpu})
            per[str(cpu)] = busy_loop_stalls(args.duration_s)
        os.sched_setaffinity(0, set(cpus))
        out["busy_loop_per_cpu"] = per
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
