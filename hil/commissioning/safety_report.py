"""The safety report: hazard -> detection -> reaction -> rows -> runs, worst case, margin.

One artefact from two sources: the hazard analysis (docs/hazards.md: each hazard's detection and
reaction, as written there) and the fault matrix's results (``tools/fault_matrix.py --runs N
--json stats.json``, or the one-run JSON of ``tools/fault_matrix.py``). For every hazard it lists
the rows that cover it and, per row, the runs that passed and each criterion's worst case with its
margin to the limit (hil/commissioning/faultmatrix.py ``CRITERIA``).

    python -m hil.commissioning.safety_report stats.json            # Markdown on stdout
    python -m hil.commissioning.safety_report stats.json -o report.md

As a ``hil`` subcommand (``hil safety-report``) the entry point registers :func:`add_arguments`
and :func:`run`.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from hil.commissioning import faultmatrix as fm

HAZARDS_MD = fm.ROOT / "docs" / "hazards.md"

_CRITERIA_WORDS = {
    "velocity": ("peak true speed", "rad/s"),
    "displacement": ("unplanned displacement", "rad"),
    "descent": ("uncommanded descent", "rad"),
    "torque": ("unexplained torque on the patient", "Nm"),
    "safe_time": ("time to a still arm", "s"),
}


def parse_hazards(text: str) -> list[dict[str, str]]:
    """The hazards of docs/hazards.md: id, title, and the text of each ``**Field.**`` bullet."""
    out: list[dict[str, str]] = []
    current: dict[str, str] | None = None
    field: str | None = None
    for line in text.splitlines():
        m = re.match(r"^### (H\d+) (.*)$", line)
        if m:
            current = {"id": m.group(1), "title": m.group(2).strip()}
            out.append(current)
            field = None
            continue
        if line.startswith("## "):
            current, field = None, None
            continue
        if current is None:
            continue
        b = re.match(r"^- \*\*([^*]+?)\.?\*\*\s*(.*)$", line)
        if b:
            field = b.group(1).strip().rstrip(".").lower()
            current[field] = b.group(2).strip()
        elif field is not None and line.startswith("  ") and not line.strip().startswith("- "):
            current[field] = f"{current[field]} {line.strip()}".strip()
        elif not line.strip():
            field = None
    return out


def _as_stats(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Statistics from either form: ``--runs`` statistics as they are, one-run results reduced."""
    out: list[dict[str, Any]] = []
    for r in results:
        if "criteria" in r:
            out.append(dict(r))
            continue
        crit = {}
        for name, attr, text in fm.CRITERIA:
            margin = (r.get("margins") or {}).get(name)
            value = r.get(attr)
            if margin is None or value is None:
                continue
            crit[name] = {"criterion": text, "limit": value + margin, "worst": value, "margin": margin}
        out.append(
            {
                "key": r["key"],
                "fault": r["fault"],
                "mode": r["mode"],
                "hazards": r["hazards"],
                "runs": 1,
                "ran": 1,
                "passed": int(bool(r.get("passed"))),
                "criteria": crit,
                "detection_s_worst": r.get("detection_s"),
                "failures": r.get("failures", []),
            }
        )
    return out


def _scenario_label(s: Mapping[str, Any]) -> str:
    """The row's mode and, for statistics, its profile, patient, exercise and worst tick."""
    parts = [str(s["mode"])]
    parts += [str(s[k]) for k in ("profile", "patient", "exercise") if s.get(k)]
    if s.get("worst_tick"):
        parts.append(f"worst tick: {s['worst_tick']}")
    return ", ".join(parts)


def report_markdown(results: Sequence[Mapping[str, Any]], hazards_text: str) -> str:
    """The report as Markdown (see the module docstring)."""
    stats = _as_stats(results)
    hazards = parse_hazards(hazards_text)
    lines = [
        "# Safety report",
        "",
        "Generated from docs/hazards.md and the fault matrix's results "
        "(hil/commissioning/safety_report.py). Every figure is the simulated arm's true motion.",
        "",
        'Criteria (absolute; docs/hazards.md, "Criteria and their rationale"): '
        f"peak |velocity| <= {fm.VELOCITY_CEILING_RAD_S:g} rad/s; unplanned displacement <= "
        f"{fm.MAX_UNPLANNED_DISPLACEMENT_RAD:g} rad; uncommanded descent <= {fm.MAX_UNCOMMANDED_DESCENT_RAD:g} rad; "
        f"unexplained torque on the patient <= {fm.MAX_UNEXPLAINED_TORQUE_NM:g} Nm; a still arm within the "
        "hazard's time; a row's first hazard selects the criteria and may set its own limits. A margin is "
        "the limit minus the worst case (negative: the criterion failed).",
        "",
    ]
    total_runs = sum(int(s["ran"]) for s in stats)
    total_pass = sum(int(s["passed"]) for s in stats)
    lines += [f"Rows: {len(stats)}; runs: {total_runs}, passed: {total_pass}.", ""]
    for h in hazards:
        rows = [s for s in stats if h["id"] in s["hazards"]]
        lines += [f"## {h['id']} {h['title']}", ""]
        lines.append(f"- **Detection.** {h.get('detection', '(see docs/hazards.md)')}")
        lines.append(f"- **Reaction.** {h.get('reaction', '(see docs/hazards.md)')}")
        limit = fm.SAFE_TIME_S.get(h["id"])
        if limit is not None:
            lines.append(f"- **Time to a safe state.** <= {limit:g} s")
        torque = fm.TORQUE_LIMIT_NM.get(h["id"])
        if torque is not None:
            lines.append(f"- **Torque on the patient.** <= {torque:g} Nm (its rows' limit)")
        waived = fm.NOT_APPLICABLE.get(h["id"], {})
        if waived:
            why = "; ".join(f"{_CRITERIA_WORDS.get(k, (k, ''))[0]}: {v}" for k, v in waived.items())
            lines.append(f"- **Not judged (its intended reaction).** {why}")
        if not rows:
            lines += [
                "- **Rows.** none in these results"
                + (" (no row by design)" if "(no row)" in h["title"] else ""),
                "",
            ]
            continue
        lines += [
            "",
            "| row | runs passed | criterion | worst case | limit | margin |",
            "|---|---|---|---|---|---|",
        ]
        for s in rows:
            first = True
            for name, c in s["criteria"].items():
                words, unit = _CRITERIA_WORDS.get(name, (name, ""))
                worst = "none" if c.get("worst") is None else f"{c['worst']:.3f} {unit}"
                margin = "–" if c.get("margin") is None else f"{c['margin']:+.3f}"
                head = f"{s['key']} ({_scenario_label(s)})" if first else ""
                runs = f"{s['passed']}/{s['runs']}" if first else ""
                lines.append(f"| {head} | {runs} | {words} | {worst} | {c['limit']:g} {unit} | {margin} |")
                first = False
            if s.get("failures"):
                lines.append(f"| | | failures | {'; '.join(s['failures'])[:300]} | | |")
        lines.append("")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the report."""
    parser.add_argument(
        "results",
        type=Path,
        nargs="+",
        help="fault-matrix JSON (tools/fault_matrix.py, with or without --runs); several are joined",
    )
    parser.add_argument(
        "--hazards", type=Path, default=HAZARDS_MD, help="the hazard analysis (docs/hazards.md)"
    )
    parser.add_argument(
        "-o", "--output", type=Path, default=None, help="write the report here (default stdout)"
    )


def run(args: argparse.Namespace) -> int:
    """Print (or write) the report; 0, or 2 on an unreadable input."""
    try:
        results = [r for p in args.results for r in json.loads(p.read_text(encoding="utf-8"))]
        hazards = args.hazards.read_text(encoding="utf-8")
    except (OSError, ValueError) as err:
        print(f"safety-report: {err}", file=sys.stderr)
        return 2
    text = report_markdown(results, hazards) + "\n"
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="utf-8")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.commissioning.safety_report``."""
    parser = argparse.ArgumentParser(prog="safety-report", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
