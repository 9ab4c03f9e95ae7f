#!/usr/bin/env python3
"""Run the fault matrix (hil/commissioning/faultmatrix.py) and print it: JSON (one object per row) or the
the Markdown table of docs/lab/safety.md.

    python tools/fault_matrix.py                    # every row, JSON on stdout
    python tools/fault_matrix.py --only estop_ack_top,tpdo_drop_all
    python tools/fault_matrix.py --markdown         # the table in docs/lab/safety.md
    python tools/fault_matrix.py --list             # the rows, their modes and hazards
    python tools/fault_matrix.py --runs 20 --only rpdo_drop --json stats.json --markdown
                                                    # statistics: each row N times, its worst case
                                                    # and margin per criterion (JSON + Markdown)

    python tools/fault_matrix.py --profile lab --only rpdo_drop        # the lab profile's values
    python tools/fault_matrix.py --runs 1 --patient winter-55,winter-70,winter-90 \
        --exercise standard,wide_slow,high_fast --only fault_ack --json sweep.json
                                                    # a sweep: every combination, same criteria

With ``--runs N`` a mid-swing row alternates its worst tick (faultmatrix.WORST_TICK: the command
nearest its clamp, the peak downward speed or the largest gravity torque, per row) and random
moments, the worst first; JSON goes to ``--json`` (or stdout), the Markdown table to stdout with
``--markdown``. ``--profile``, ``--patient`` and ``--exercise`` take one name or a comma list (a
sweep over every combination, with ``--runs``); the names: ``--list``. CI runs each row once
(tests/test_fault_matrix.py) and a small sweep (tests/test_fault_matrix_sweep.py).

Progress goes to stderr. The exit code is 0 whether rows pass or not (it measures; the tests in
tests/test_fault_matrix.py judge), 2 on a bad --only.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil.commissioning import faultmatrix as fm


def scenarios_of(profiles: str, patients: str, exercises: str) -> list[fm.Scenario]:
    """Every combination of the comma-separated names (ValueError names an unknown one)."""

    def names(text: str) -> list[str]:
        return [x.strip() for x in text.split(",") if x.strip()]

    return [
        fm.Scenario(p, pt, ex) for p in names(profiles) for pt in names(patients) for ex in names(exercises)
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated row keys (see --list)")
    ap.add_argument("--markdown", action="store_true", help="print the Markdown table instead of JSON")
    ap.add_argument("--list", action="store_true", help="list the rows and exit")
    ap.add_argument("-v", "--verbose", action="store_true", help="the service's log on stderr")
    ap.add_argument(
        "--runs", type=int, default=0, help="statistics: run each row N times (worst case, margin)"
    )
    ap.add_argument("--seed", type=int, default=1, help="first seed of the random injection times (--runs)")
    ap.add_argument("--json", type=Path, default=None, help="with --runs: write the statistics JSON here")
    ap.add_argument(
        "--profile",
        default=fm.DEFAULT_PROFILE,
        help=f"shipped profile(s), comma-separated: {', '.join(fm.PROFILES)} (default {fm.DEFAULT_PROFILE})",
    )
    ap.add_argument(
        "--patient",
        default=fm.DEFAULT_PATIENT,
        help=f"simulated patient(s), comma-separated: {', '.join(fm.PATIENTS)} (default {fm.DEFAULT_PATIENT})",
    )
    ap.add_argument(
        "--exercise",
        default=fm.DEFAULT_EXERCISE,
        help=f"exercise(s), comma-separated: {', '.join(fm.EXERCISES)} (default {fm.DEFAULT_EXERCISE})",
    )
    args = ap.parse_args(argv)
    if args.list:
        for r in fm.ROWS:
            print(f"{r.key:22s} {r.mode:12s} {','.join(r.hazards):12s} {r.fault}")
        print(f"profiles:  {', '.join(f'{k} ({v})' for k, v in fm.PROFILES.items())}")
        print(f"patients:  {', '.join(fm.PATIENTS)}")
        print(f"exercises: {', '.join(f'{k} {v}' for k, v in fm.EXERCISES.items())}")
        return 0
    try:
        scenarios = scenarios_of(args.profile, args.patient, args.exercise)
    except ValueError as err:
        print(f"fault_matrix: {err}", file=sys.stderr)
        return 2
    if len(scenarios) > 1 and not args.runs:
        print(
            "fault_matrix: a sweep (several profiles, patients or exercises) needs --runs N", file=sys.stderr
        )
        return 2
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.ERROR,
        stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )
    keys = [k.strip() for k in args.only.split(",") if k.strip()] if args.only else None
    if args.runs:
        try:
            fm.run_statistics(keys, 1, scenarios=())  # the keys checked before any run
        except ValueError as err:
            print(f"fault_matrix: {err}", file=sys.stderr)
            return 2
        stats = []
        for scn in scenarios:  # written after each row: a long run's figures survive its end
            for row in fm.ROWS:
                if keys is not None and row.key not in keys:
                    continue
                stats += fm.run_statistics(
                    [row.key],
                    args.runs,
                    seed=args.seed,
                    progress=lambda m: print(m, file=sys.stderr, flush=True),
                    scenarios=(scn,),
                )
                if args.json is not None:
                    args.json.write_text(json.dumps(stats, indent=1) + "\n", encoding="utf-8")
        text = json.dumps(stats, indent=1)
        if args.markdown:
            print(fm.markdown_statistics(stats))
        elif args.json is None:
            print(text)
        return 0
    try:
        results = fm.run_matrix(
            keys, progress=lambda m: print(m, file=sys.stderr, flush=True), scenario=scenarios[0]
        )
    except ValueError as err:
        print(f"fault_matrix: {err}", file=sys.stderr)
        return 2
    if args.markdown:
        print(fm.markdown(results))
    else:
        print(json.dumps([r.to_dict() for r in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
