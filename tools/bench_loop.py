#!/usr/bin/env python3
"""Loop jitter benchmark: rehab-hil's RtLoop vs opensourceleg's SoftRealtimeLoop, side by side.

Prints one JSON document. Every loop is measured by the *same* harness code in a worker
process of its own (ours with this interpreter, opensourceleg's in ``.venv-osl/``, because
opensourceleg pins numpy<2), in interleaved segments (round-robin, the order alternating each
round), with the same period, duration, per-tick workload and OS settings.

Measured per tick, by the harness, right after the loop hands control to the tick body:

* wake-up latency = now - the deadline *that loop itself* was waiting for
  (RtLoop: ``loop.deadline_ns``; SoftRealtimeLoop(maintain_original_phase=True):
  ``loop_deadline - dt`` after it advanced; SoftRealtimeLoop default (relative dt): previous
  iteration start + dt, which is what its own error statistic uses).
* missed deadline = the tick starts more than ``--late-threshold-us`` after that deadline, or it
  ends after the next deadline (overrun), plus every slot of the fixed grid t0 + k*period in
  which no tick started at all (RtLoop skips such slots after a stall; relative-dt loops lose
  them to drift). Each counts once; see DEFINITIONS in the JSON.
* tick cost = the workload (a spin of ``--work-us`` on the clock) plus the harness bookkeeping.
* cpu_fraction = process CPU time / wall time (the cost of spinning).
* drift_ms = wall time of the run - ticks x period (relative-dt loops drift; absolute ones not).

Usage::

    python tools/bench_loop.py [--duration-s 10] [--period-s 0.001] [--rounds 4] [--fifo]

The numbers on a shared machine are noisy; the lead reruns this when the machine is quiet.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
VENV = REPO / ".venv-osl"
OSL_SPEC = "opensourceleg"

IMPLS = {
    "rehab-hil RtLoop": "ours",
    "opensourceleg SoftRealtimeLoop(maintain_original_phase=True)": "osl-phase",
    "opensourceleg SoftRealtimeLoop() default relative dt": "osl-dt",
}

DEFINITIONS = {
    "wake_latency": "tick start (first clock read in the tick body) minus the deadline the loop itself was waiting "
    "for; RtLoop and SoftRealtimeLoop(maintain_original_phase=True) wait for absolute grid points t0+k*dt, "
    "SoftRealtimeLoop() default waits for previous start + dt",
    "missed": "late ticks (start more than late_threshold_us after the loop's own deadline) + overrun ticks "
    "(end after the next deadline) + lost_slots (periods of the fixed grid t0 + k*period, t0 = first tick start, "
    "centred on the loop's mean phase on that grid, in "
    "which no tick started: what a 1 kHz SYNC producer must not lose; for RtLoop these are the grid points it "
    "skips after a stall, for a relative-dt loop the periods lost to drift). A tick counts at most once, each "
    "lost slot once",
    "missed_own_deadline_only": "late + overrun ticks against the loop's own deadline, without lost slots",
    "longest_miss_streak": "longest run of consecutive missed deadlines",
    "cost": "tick body time: the spin workload of work_us plus harness bookkeeping",
    "cpu_fraction": "process CPU time / wall time during the run (spinning costs CPU)",
    "drift_ms": "wall time - ticks x period at the end of the run",
}


# ============================================================================ worker side


def _apply_os(os_config: str) -> dict:
    """Apply the same process settings for any loop under test."""
    got: dict = {"os_config": os_config}
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if os_config in ("slack1", "fifo"):
        got["timer_slack_rc"] = libc.prctl(29, ctypes.c_ulong(1), 0, 0, 0)
    if os_config == "fifo":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            got["fifo"] = True
        except OSError as err:
            got["fifo"] = f"refused: {err.strerror}"
    got["timer_slack_ns"] = libc.prctl(30, 0, 0, 0, 0)
    return got


def _worker(
    impl: str,
    period_s: float,
    duration_s: float,
    work_us: float,
    late_us: float,
    os_config: str,
    out: str,
    spin_us: float | None = None,
) -> None:
    n_max = int(duration_s / period_s) + 10
    wake = array("q", bytes(8 * n_max))
    cost = array("q", bytes(8 * n_max))
    flags = array("b", bytes(n_max))  # 1 = late, 2 = overrun, 4 = after skipped points
    starts = array("q", bytes(8 * n_max))  # absolute tick start (ns, CLOCK_MONOTONIC)
    skipped_total = [0]
    info = _apply_os(os_config)
    period_ns = int(round(period_s * 1e9))
    work_ns = int(work_us * 1000)
    late_ns = int(late_us * 1000)
    clock = time.perf_counter_ns  # CLOCK_MONOTONIC, like time.monotonic
    n = 0
    cpu0 = time.process_time()

    if impl == "ours":
        sys.path.insert(0, str(REPO))
        from hil.service.rtloop import RtLoop, gc_frozen

        kw = {} if spin_us is None else {"spin_s": spin_us * 1e-6}
        loop = RtLoop(period_s, late_threshold_s=late_us * 1e-6, **kw)
        prev_deadline = [0]

        def tick(k: int) -> bool:
            start = clock()
            d = loop.deadline_ns
            w = start - d
            f = 1 if w > late_ns else 0
            if prev_deadline[0] and d - prev_deadline[0] > period_ns:
                skipped_total[0] += (d - prev_deadline[0]) // period_ns - 1
                f |= 4
            prev_deadline[0] = d
            end_work = start + work_ns
            while clock() < end_work:
                pass
            end = clock()
            if end > d + period_ns:
                f |= 2
            wake[k] = w
            cost[k] = end - start
            flags[k] = f
            starts[k] = start
            return k + 1 < n_max - 5

        t_wall0 = clock()
        with gc_frozen():
            loop.run(tick, duration_s=duration_s)
        t_wall1 = clock()
        n = loop.stats.ticks
        info["rtloop_spin_us"] = loop.spin_ns / 1000
        info["rtloop_own_summary"] = loop.summary().to_dict()
    else:
        from opensourceleg.utilities.softrealtimeloop import SoftRealtimeLoop

        phase = impl == "osl-phase"
        loop = SoftRealtimeLoop(dt=period_s, report=False, maintain_original_phase=phase)
        t_wall0 = clock()
        t_end = t_wall0 + int(duration_s * 1e9)
        prev_start = None
        k = 0
        for _t in loop:
            start = clock()
            if phase:
                d = int(round((loop.loop_deadline - loop.dt) * 1e9))
                first = loop.n <= 1
            else:
                first = prev_start is None
                d = int(round((prev_start + loop.dt) * 1e9)) if not first else start
            if first:  # the first iteration returns at once in both modes: it has no deadline
                d = start
            w = start - d
            f = 1 if w > late_ns else 0
            end_work = start + work_ns
            while clock() < end_work:
                pass
            end = clock()
            next_deadline = (
                d + period_ns if phase else int(round((loop.iteration_start_time + loop.dt) * 1e9))
            )
            if end > next_deadline:
                f |= 2
            wake[k] = w
            cost[k] = end - start
            flags[k] = f
            starts[k] = start
            prev_start = loop.iteration_start_time
            k += 1
            if k >= n_max - 5 or end >= t_end:
                loop.stop()
                break
        t_wall1 = clock()
        n = k
        import opensourceleg

        info["opensourceleg_version"] = getattr(opensourceleg, "__version__", "?")
    cpu1 = time.process_time()
    wall = (t_wall1 - t_wall0) * 1e-9
    info.update(
        ticks=n, wall_s=wall, cpu_s=cpu1 - cpu0, skipped=skipped_total[0], python=platform.python_version()
    )
    with open(out, "wb") as fh:
        header = json.dumps(info).encode()
        fh.write(len(header).to_bytes(4, "little") + header)
        wake[:n].tofile(fh)
        cost[:n].tofile(fh)
        flags[:n].tofile(fh)
        starts[:n].tofile(fh)


# ============================================================================ parent side


def _ensure_venv(log: list[str]) -> tuple[Path | None, str]:
    py = VENV / "bin" / "python"
    probe = [
        str(py),
        "-c",
        "import opensourceleg.utilities.softrealtimeloop as m, opensourceleg; print(opensourceleg.__version__)",
    ]
    if py.exists():
        r = subprocess.run(probe, capture_output=True, text=True, timeout=120)
        if r.returncode == 0:
            return py, r.stdout.strip()
    try:
        log.append(f"creating {VENV} and installing {OSL_SPEC} with pip")
        subprocess.run(
            [sys.executable, "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=300
        )
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "--quiet", OSL_SPEC],
            capture_output=True,
            text=True,
            timeout=900,
        )
        if r.returncode != 0:
            return None, f"pip install {OSL_SPEC} failed: {r.stderr.strip()[-400:]}"
        r = subprocess.run(probe, capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            return None, f"opensourceleg installed but not importable: {r.stderr.strip()[-400:]}"
        return py, r.stdout.strip()
    except (subprocess.SubprocessError, OSError) as err:
        return None, f"cannot create the opensourceleg venv: {err}"


def _read_segment(path: str):
    import numpy as np

    with open(path, "rb") as fh:
        hl = int.from_bytes(fh.read(4), "little")
        info = json.loads(fh.read(hl))
        n = info["ticks"]
        wake = np.fromfile(fh, dtype=np.int64, count=n)
        cost = np.fromfile(fh, dtype=np.int64, count=n)
        flags = np.fromfile(fh, dtype=np.int8, count=n)
        starts = np.fromfile(fh, dtype=np.int64, count=n)
    return info, wake, cost, flags, starts


def _streak(missed_mask, skipped_before) -> int:
    best = cur = 0
    for m, s in zip(missed_mask.tolist(), skipped_before.tolist(), strict=True):
        if s:
            cur += s
        if m:
            cur += 1
        best = max(best, cur)
        if not m:
            cur = 0
    return best


def _lost_slots(starts, period_ns: int):
    """Grid slots in which no tick started, attributed to the tick that follows them. The same
    computation for every loop.

    The grid is t0 + k*period with t0 = the first tick start; slot k is the period *centred* on
    the loop's typical phase on that grid (the circular mean of every start's offset), so each
    tick goes to the grid point it was aiming at. A fixed slot edge would be unfair to any loop
    whose wake-ups cluster at the edge: with edges at t0 + k*period, an absolute-deadline loop
    whose starts all sit ~1 us after their deadlines leaves a spurious hole whenever a start is
    10 ns earlier than the first one; with edges at t0 + (k +- 1/2)*period the same happens to a
    loop that typically wakes half a period late. Stalls and drift still lose slots: a
    relative-dt loop's phase keeps moving round the grid, and each full turn is one slot lost."""
    import numpy as np

    if len(starts) == 0:
        return np.zeros(0, dtype=np.int64)
    rel = starts - starts[0]
    ang = (rel % period_ns).astype(np.float64) * (2.0 * np.pi / period_ns)
    phase_ns = int(round(float(np.angle(np.mean(np.exp(1j * ang)))) * period_ns / (2.0 * np.pi)))
    g = (rel - phase_ns + period_ns // 2) // period_ns
    lost = np.zeros(len(starts), dtype=np.int64)
    lost[1:] = np.maximum(np.diff(g) - 1, 0)
    return lost


def _stats(segments, period_s: float) -> dict:
    import numpy as np

    period_ns = int(round(period_s * 1e9))
    wake = np.concatenate([s[1] for s in segments]) / 1000.0
    cost = np.concatenate([s[2] for s in segments]) / 1000.0
    ticks = int(sum(s[0]["ticks"] for s in segments))
    skipped = int(sum(s[0].get("skipped", 0) for s in segments))
    late = overruns = own_missed = lost_total = 0
    streak = 0
    for _info, _w, _c, f, st in segments:
        lm = (f & 1) != 0
        om = (f & 2) != 0
        mm = lm | om
        lost = _lost_slots(st, period_ns)
        late += int(lm.sum())
        overruns += int(om.sum())
        own_missed += int(mm.sum())
        lost_total += int(lost.sum())
        streak = max(streak, _streak(mm, lost))
    missed = own_missed + lost_total
    wall = sum(s[0]["wall_s"] for s in segments)
    cpu = sum(s[0]["cpu_s"] for s in segments)

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else 0.0

    return {
        "ticks": ticks,
        "missed": missed,
        "missed_fraction": round(missed / max(ticks + lost_total, 1), 5),
        "late": late,
        "overruns": overruns,
        "lost_slots": lost_total,
        "missed_own_deadline_only": own_missed,
        "rtloop_skipped": skipped,
        "longest_miss_streak": streak,
        "wake_p50_us": round(pct(wake, 50), 2),
        "wake_p99_us": round(pct(wake, 99), 2),
        "wake_p999_us": round(pct(wake, 99.9), 2),
        "wake_max_us": round(float(wake.max()) if len(wake) else 0.0, 2),
        "cost_p50_us": round(pct(cost, 50), 2),
        "cost_p99_us": round(pct(cost, 99), 2),
        "rate_hz": round(ticks / wall, 2) if wall > 0 else 0.0,
        "cpu_fraction": round(cpu / wall, 3) if wall > 0 else 0.0,
        "drift_ms": round((wall - ticks * period_s) * 1e3, 2),
        "wall_s": round(wall, 3),
    }


def _can_trace_cost(n: int = 20000) -> dict:
    """Per-frame cost of hil.service.telemetry.CanTraceRecorder: the tick's enqueue, and the writer
    thread's Message build + python-can logger write (measured as wall time to drain)."""
    sys.path.insert(0, str(REPO))
    from hil.service.telemetry.cantrace import CanTraceRecorder

    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_trace_") as d:
        for suf in (".asc", ".blf", ".log", ".csv"):
            rec = CanTraceRecorder(os.path.join(d, "t" + suf), max_queue=n + 1)
            t0 = time.time()
            data = b"\x01\x02\x03\x04\x05\x06\x07\x08"
            c0 = time.perf_counter()
            for k in range(n):
                rec.on_frame(t0 + k * 1e-3, 0x181, data)
            c1 = time.perf_counter()
            rec.close()
            c2 = time.perf_counter()
            out[suf] = {
                "enqueue_us_per_frame": round((c1 - c0) / n * 1e6, 2),
                "write_us_per_frame_upper_bound": round((c2 - c0) / n * 1e6, 2),
                "frames": rec.written,
            }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--duration-s", type=float, default=10.0, help="seconds per loop per OS config (split in rounds)"
    )
    ap.add_argument("--period-s", type=float, default=0.001)
    ap.add_argument("--rounds", type=int, default=4, help="interleaved segments per loop")
    ap.add_argument("--work-us", type=float, default=50.0, help="per-tick workload (spin on the clock)")
    ap.add_argument("--late-threshold-us", type=float, default=None, help="default: half a period")
    ap.add_argument("--os-configs", default="default,slack1", help="comma list of default, slack1, fifo")
    ap.add_argument("--fifo", action="store_true", help="also run with SCHED_FIFO 10 + timer slack 1 ns")
    ap.add_argument("--no-osl", action="store_true", help="skip opensourceleg (e.g. offline)")
    ap.add_argument("--no-trace-cost", action="store_true", help="skip the CAN trace cost measurement")
    ap.add_argument(
        "--spin-us",
        default=None,
        help="RtLoop spin before each deadline in us (default: RtLoop's own); a comma list "
        "runs one RtLoop variant per value, e.g. 200,100,50",
    )
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    ap.add_argument("--os-config", default="default", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    late_us = a.late_threshold_us if a.late_threshold_us is not None else a.period_s * 1e6 / 2
    if a.worker:
        _worker(
            a.worker,
            a.period_s,
            a.duration_s,
            a.work_us,
            late_us,
            a.os_config,
            a.out,
            None if a.spin_us is None else float(a.spin_us),
        )
        return 0

    notes: list[str] = []
    osl_py, osl_info = (None, "skipped (--no-osl)") if a.no_osl else _ensure_venv(notes)
    if osl_py is None:
        notes.append(f"opensourceleg not measured: {osl_info}")
    configs = [c for c in a.os_configs.split(",") if c]
    if a.fifo and "fifo" not in configs:
        configs.append("fifo")
    spins = [None] if a.spin_us is None else [float(x) for x in str(a.spin_us).split(",") if x]
    impls: list[tuple[str, str, float | None]] = []
    for label, key in IMPLS.items():
        if key == "ours":
            for sp in spins:
                impls.append(
                    (
                        label if sp is None else f"{label} spin_s={sp:g}us",
                        "ours" if sp is None or len(spins) == 1 else f"ours-spin{sp:g}",
                        sp,
                    )
                )
        elif osl_py is not None:
            impls.append((label, key, None))
    seg_s = a.duration_s / a.rounds
    load0 = os.getloadavg()
    segments: dict[tuple[str, str], list] = {(c, k): [] for c in configs for _, k, _ in impls}
    infos: dict[tuple[str, str], dict] = {}
    with tempfile.TemporaryDirectory(prefix="bench_loop_") as tmp:
        for r in range(a.rounds):
            for cfg in configs:
                order = impls if r % 2 == 0 else list(reversed(impls))
                for _label, key, sp in order:
                    out = os.path.join(tmp, f"{cfg}-{key}-{r}.bin")
                    mine = key.startswith("ours")
                    py = sys.executable if mine else str(osl_py)
                    cmd = [
                        py,
                        str(Path(__file__).resolve()),
                        "--worker",
                        "ours" if mine else key,
                        "--period-s",
                        str(a.period_s),
                        "--duration-s",
                        str(seg_s),
                        "--work-us",
                        str(a.work_us),
                        "--late-threshold-us",
                        str(late_us),
                        "--os-config",
                        cfg,
                        "--out",
                        out,
                    ]
                    if mine and sp is not None:
                        cmd += ["--spin-us", str(sp)]
                    res = subprocess.run(cmd, capture_output=True, text=True, timeout=seg_s * 5 + 120)
                    if res.returncode != 0:
                        notes.append(f"{cfg}/{key} round {r} failed: {res.stderr.strip()[-300:]}")
                        continue
                    seg = _read_segment(out)
                    segments[(cfg, key)].append(seg)
                    infos[(cfg, key)] = seg[0]
    load1 = os.getloadavg()

    runs = []
    comparison = {}
    for cfg in configs:
        by_key = {}
        for label, key, _sp in impls:
            segs = segments[(cfg, key)]
            if not segs:
                continue
            st = _stats(segs, a.period_s)
            info = infos[(cfg, key)]
            entry = {
                "os_config": cfg,
                "loop": label,
                "impl": key,
                **st,
                "timer_slack_ns": info.get("timer_slack_ns"),
                "python": info.get("python"),
            }
            if key.startswith("ours"):
                entry["rtloop_spin_us"] = info.get("rtloop_spin_us")
            else:
                entry["opensourceleg_version"] = info.get("opensourceleg_version")
            if "fifo" in info:
                entry["fifo"] = info["fifo"]
            runs.append(entry)
            by_key[key] = st
        theirs = {k: v for k, v in by_key.items() if not k.startswith("ours")}
        for ok, ov in by_key.items():
            if not ok.startswith("ours") or not theirs:
                continue
            comparison.setdefault(cfg, {})[ok] = {
                "missed": ov["missed"],
                "wake_p99_us": ov["wake_p99_us"],
                **{f"{k}_missed": v["missed"] for k, v in theirs.items()},
                **{f"{k}_wake_p99_us": v["wake_p99_us"] for k, v in theirs.items()},
                "ahead_on_missed": all(ov["missed"] < v["missed"] for v in theirs.values()),
                "ahead_on_wake_p99": all(ov["wake_p99_us"] < v["wake_p99_us"] for v in theirs.values()),
            }
    doc = {
        "tool": "tools/bench_loop.py",
        "period_s": a.period_s,
        "duration_s_per_loop_per_config": a.duration_s,
        "rounds": a.rounds,
        "work_us": a.work_us,
        "late_threshold_us": late_us,
        "opensourceleg": osl_info,
        "host": {
            "cpus": os.cpu_count(),
            "kernel": platform.release(),
            "python": platform.python_version(),
            "loadavg_before": [round(x, 2) for x in load0],
            "loadavg_after": [round(x, 2) for x in load1],
        },
        "definitions": DEFINITIONS,
        "runs": runs,
        "can_trace_cost": None if a.no_trace_cost else _can_trace_cost(),
        "comparison": comparison,
        "notes": notes + ["shared 2-core machine: numbers are noisy; compare within one run only"],
    }
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
