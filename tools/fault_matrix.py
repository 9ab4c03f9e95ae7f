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

With ``--runs N`` a mid-swing row's first run injects at the worst tick (the command at its
largest, nearest its clamp), the others at random moments; JSON goes to ``--json`` (or stdout), the
Markdown table to stdout with ``--markdown``. CI runs each row once (tests/test_fault_matrix.py).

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
    args = ap.parse_args(argv)
    if args.list:
        for r in fm.ROWS:
            print(f"{r.key:22s} {r.mode:12s} {','.join(r.hazards):12s} {r.fault}")
        return 0
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.ERROR,
        stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )
    keys = [k.strip() for k in args.only.split(",") if k.strip()] if args.only else None
    if args.runs:
        try:
            stats = fm.run_statistics(
                keys, args.runs, seed=args.seed, progress=lambda m: print(m, file=sys.stderr, flush=True)
            )
        except ValueError as err:
            print(f"fault_matrix: {err}", file=sys.stderr)
            return 2
        text = json.dumps(stats, indent=1)
        if args.json is not None:
            args.json.write_text(text + "\n", encoding="utf-8")
        if args.markdown:
            print(fm.markdown_statistics(stats))
        elif args.json is None:
            print(text)
        return 0
    try:
        results = fm.run_matrix(keys, progress=lambda m: print(m, file=sys.stderr, flush=True))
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
