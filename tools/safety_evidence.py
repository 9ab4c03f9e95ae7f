#!/usr/bin/env python3
"""Write docs/safety-evidence.md: the fault matrix's statistics (row, profile, patient, exercise,
N, worst case and margin per criterion) from the JSON that ``tools/fault_matrix.py --runs N
--json F`` writes, with the machine's load and its stall baseline beside them.

    python tools/safety_evidence.py --run DIR          # run every recipe below into DIR (long)
    python tools/safety_evidence.py --from DIR         # write docs/safety-evidence.md from DIR
    python tools/safety_evidence.py --from DIR --readme  # the short table for the README, on stdout

``--run`` runs each recipe of :data:`RECIPES` (``tools/fault_matrix.py`` with its arguments) and
records the load (``uptime``) and ``tools/bench_stalls.py`` before and after it, as
``DIR/<name>.json``, ``DIR/<name>_before.txt`` and ``DIR/<name>_after.txt``; ``--from`` reads
those files (a recipe whose JSON is missing is left out, and said so). The real-time rows' N >= 20
runs happen here, outside CI (CI runs each row once, tests/test_fault_matrix.py, and a small sweep,
tests/test_fault_matrix_sweep.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.commissioning import faultmatrix as fm  # noqa: E402

WINTER = "winter-55,winter-70,winter-90"
EXERCISES_SWEPT = "standard,wide_slow,high_fast"
RECIPES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    (
        "lab_rt_tpdo",
        "the real-time rows that blind the service, lab profile, N = 20 (worst tick and random, alternating)",
        ("--runs", "20", "--seed", "1", "--profile", "lab", "--only", "tpdo_drop_all,tpdo_drop_half,tpdo_latency_20ms"),
    ),
    (
        "lab_rt_rpdo",
        "the real-time rows that silence the command or the drive, lab profile, N = 20",
        ("--runs", "20", "--seed", "1", "--profile", "lab", "--only", "rpdo_drop,rpdo_drop_half,drive_silent"),
    ),
    (
        "demo_rt_tpdo",
        "the real-time rows that blind the service, demo profile, N = 20",
        ("--runs", "20", "--seed", "1", "--profile", "demo", "--only", "tpdo_drop_all,tpdo_drop_half,tpdo_latency_20ms"),
    ),
    (
        "demo_rt_rpdo",
        "the real-time rows that silence the command or the drive, demo profile, N = 20",
        ("--runs", "20", "--seed", "1", "--profile", "demo", "--only", "rpdo_drop,rpdo_drop_half,drive_silent"),
    ),
    (
        "sweep_lab",
        "three patients x three exercises, lab profile: a latched fault at the worst tick and at a random one",
        (
            "--runs", "2", "--seed", "1", "--profile", "lab", "--patient", WINTER,
            "--exercise", EXERCISES_SWEPT, "--only", "fault_ack",
        ),
    ),
    (
        "sweep_demo_brake",
        "three patients x three exercises, demo profile: a power-off (encoder fault) caught by its brake",
        (
            "--runs", "2", "--seed", "1", "--profile", "demo", "--patient", WINTER,
            "--exercise", EXERCISES_SWEPT, "--only", "encoder_fault",
        ),
    ),
)  # fmt: skip
"""(name, what, tools/fault_matrix.py arguments) of every figure in docs/safety-evidence.md."""
OUT = ROOT / "docs" / "safety-evidence.md"
DATA = "docs/safety-evidence"
"""Where the figures of docs/safety-evidence.md are kept (the recipes' JSON and baselines)."""


def command(args: Sequence[str]) -> str:
    return "python tools/fault_matrix.py " + " ".join(args)


def _baseline(path: Path) -> str:
    """One line: the date, the load averages and the stall baseline (tools/bench_stalls.py)."""
    if not path.exists():
        return "not recorded"
    lines = path.read_text(encoding="utf-8").splitlines()
    date = lines[0].strip() if lines else "?"
    load = lines[1].split("load average:")[-1].strip() if len(lines) > 1 else "?"
    try:
        b = json.loads("\n".join(lines[2:]))
        busy, rt = b["busy_loop"], b["empty_rtloop_1khz"]
        stalls = (
            f"busy loop loses {100 * busy['lost_fraction']:.1f} % (longest stall {busy['stall_max_ms']:.1f} ms); "
            f"an empty 1 kHz loop misses {100 * rt['missed_fraction']:.1f} % of its deadlines "
            f"(wake-up p99 {rt['wake_p99_us'] / 1000:.1f} ms, max {rt['wake_max_us'] / 1000:.1f} ms)"
        )
    except (ValueError, KeyError):
        stalls = "bench_stalls output unreadable"
    return f"{date}; load average {load}; {stalls}"


def run(out_dir: Path, names: Sequence[str] | None = None) -> int:
    out_dir.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    for name, _what, args in RECIPES:
        if names and name not in names:
            continue
        for when in ("before", "after"):
            if when == "after":
                with open(out_dir / f"{name}.log", "w", encoding="utf-8") as log:
                    subprocess.run(
                        [
                            py,
                            str(ROOT / "tools" / "fault_matrix.py"),
                            *args,
                            "--json",
                            str(out_dir / f"{name}.json"),
                        ],
                        cwd=ROOT,
                        stderr=log,
                        stdout=subprocess.DEVNULL,
                        check=False,
                    )
            with open(out_dir / f"{name}_{when}.txt", "w", encoding="utf-8") as fh:
                fh.write(subprocess.run(["date", "-u"], capture_output=True, text=True).stdout)
                fh.write(subprocess.run(["uptime"], capture_output=True, text=True).stdout)
                fh.flush()
                subprocess.run(
                    [py, str(ROOT / "tools" / "bench_stalls.py"), "--duration-s", "5"],
                    cwd=ROOT,
                    stdout=fh,
                    check=False,
                )
    return 0


def _load(out_dir: Path) -> list[tuple[str, str, tuple[str, ...], list[dict[str, Any]] | None]]:
    got = []
    for name, what, args in RECIPES:
        p = out_dir / f"{name}.json"
        got.append((name, what, args, json.loads(p.read_text(encoding="utf-8")) if p.exists() else None))
    return got


def _per_run_s(stats: Sequence[Mapping[str, Any]]) -> str:
    times = [float(s["wall_s"]) / max(1, int(s["ran"])) for s in stats if s.get("wall_s") and s.get("ran")]
    return f"{min(times):.1f}-{max(times):.1f} s a run" if times else "?"


def evidence_markdown(out_dir: Path) -> str:
    lines = [
        "# Safety evidence: the fault matrix's statistics",
        "",
        f"Generated by `python tools/safety_evidence.py --from {DATA}` from the JSON and baselines "
        f"in `{DATA}/`, which `python tools/safety_evidence.py --run {DATA}` writes (each recipe "
        "below, one after the other: about an hour on this machine; recipes may run in parallel "
        "with `--only NAME`). Do not edit by hand. Every figure is the simulated arm's true motion "
        "and the simulated patient's true torque, judged by the criteria of docs/hazards.md "
        '("Criteria and their rationale"); the configs are the shipped profiles\' (docs/hazards.md, '
        '"The shipped configs in the matrix"). The same JSON gives the safety report: '
        f"`hil safety-report {DATA}/*.json`.",
        "",
        "Worst ticks: " + "; ".join(f"*{k}*: {v}" for k, v in fm.WORST_TICK_WHY.items()) + ".",
        "",
        "**The machine.** These runs share a 2-core machine with other work: the real-time rows are "
        "noisier than on a quiet one, and much noisier than on the lab PC (an isolated core, a CAN "
        "bus). The stall baseline of `tools/bench_stalls.py` beside each recipe is what no loop on "
        "this host can avoid; a run that faulted on the host before its injection measures nothing "
        "about its row and was run again (the *host faults* column).",
        "",
    ]
    for name, what, args, stats in _load(out_dir):
        lines += [f"## {name}: {what}", "", f"`{command(args)}`", ""]
        if stats is None:
            lines += ["Not run for this version of the file.", ""]
            continue
        lines += [
            f"- before: {_baseline(out_dir / f'{name}_before.txt')}",
            f"- after: {_baseline(out_dir / f'{name}_after.txt')}",
            f"- time: {_per_run_s(stats)} on this machine",
            "",
            fm.markdown_statistics(stats),
            "",
        ]
        by = fm.markdown_margin_by_injection(stats)
        if by.count("\n") > 1:
            lines += ["Is the worst tick the worst? The smallest margin per injection:", "", by, ""]
        fails = [
            (s["key"], s.get("patient"), s.get("exercise"), s["failures"]) for s in stats if s["failures"]
        ]
        if fails:
            lines += ["Failures and runs lost, as measured:", ""]
            for key, pt, ex, f in fails:
                lines.append(f"- {key} ({pt}, {ex}): {'; '.join(f)[:600]}")
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def readme_table(out_dir: Path) -> str:
    """Per real-time row and profile: N, runs passed, the criterion with the smallest margin."""
    lines = ["| row | profile | N | passed | tightest criterion: worst (margin) |", "|---|---|---|---|---|"]
    for _name, _what, _args, stats in _load(out_dir):
        for s in stats or []:
            crit = [  # the tightest relative to its limit: margins of different units compared so
                (c["margin"] / c["limit"], c["margin"], n, c["worst"])
                for n, c in s["criteria"].items()
                if c.get("margin") is not None and c.get("limit")
            ]
            tight = min(crit) if crit else None
            cell = "–" if tight is None else f"{tight[2]}: {tight[3]:.3f} ({tight[1]:+.3f})"
            scen = s.get("profile", "")
            if s.get("patient") != fm.DEFAULT_PATIENT or s.get("exercise") != fm.DEFAULT_EXERCISE:
                scen += f", {s.get('patient')}, {s.get('exercise')}"
            lines.append(f"| {s['key']} | {scen} | {s['ran']} | {s['passed']} | {cell} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", type=Path, help="run the recipes, their JSON and baselines into this directory")
    g.add_argument("--from", dest="src", type=Path, help="write the evidence from this directory")
    ap.add_argument("--only", help="with --run: comma-separated recipe names")
    ap.add_argument("--readme", action="store_true", help="with --from: the README's short table on stdout")
    ap.add_argument(
        "-o", "--output", type=Path, default=OUT, help="with --from: where (docs/safety-evidence.md)"
    )
    args = ap.parse_args(argv)
    if args.run is not None:
        return run(args.run, args.only.split(",") if args.only else None)
    if not args.src.is_dir():
        print(f"safety_evidence: {args.src} is not a directory", file=sys.stderr)
        return 2
    if args.readme:
        print(readme_table(args.src))
        return 0
    args.output.write_text(evidence_markdown(args.src), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
