"""The safety report (hil/commissioning/safety_report.py): hazard -> detection -> reaction -> rows
-> runs, worst case, margin, from docs/hazards.md and the fault matrix's JSON."""

from __future__ import annotations

import json
from pathlib import Path

from hil.commissioning import faultmatrix as fm
from hil.commissioning import safety_report as sr

HAZARDS = (Path(__file__).resolve().parent.parent / "docs" / "hazards.md").read_text(encoding="utf-8")


def _stats() -> list[dict]:
    row = fm.ROW_BY_KEY["encoder_fault"]
    crit = {
        "velocity": {"criterion": "v", "limit": 3.0, "worst": 1.1, "margin": 1.9, "injection": "worst"},
        "torque": {"criterion": "t", "limit": 3.0, "worst": 3.4, "margin": -0.4, "injection": "random"},
    }
    return [
        {
            "key": row.key,
            "fault": row.fault,
            "mode": row.mode,
            "hazards": list(row.hazards),
            "runs": 3,
            "ran": 3,
            "passed": 2,
            "criteria": crit,
            "failures": ["3.40 Nm on the patient that the planned motion does not explain (limit 3 Nm)"],
        }
    ]


def test_every_hazard_of_the_analysis_has_its_detection_and_reaction() -> None:
    hz = sr.parse_hazards(HAZARDS)
    ids = [h["id"] for h in hz]
    assert ids[:3] == ["H1", "H2", "H3"] and "H13" in ids
    for h in hz:
        assert h.get("detection") and h.get("reaction"), h["id"]
    h9 = next(h for h in hz if h["id"] == "H9")
    assert "statusword fault bit" in h9["detection"] and "brake" in h9["reaction"]


def test_the_report_chains_hazard_detection_reaction_rows_runs_worst_and_margin() -> None:
    text = sr.report_markdown(_stats(), HAZARDS)
    h9 = text[text.index("## H9 ") :]
    h9 = h9[: h9.index("\n## ", 1)]
    assert "- **Detection.** The statusword fault bit" in h9 and "- **Reaction.** FAULT" in h9
    assert "| encoder_fault (lockstep) | 2/3 | peak true speed | 1.100 rad/s | 3 rad/s | +1.900 |" in h9
    assert "| 3.400 Nm | 3 Nm | -0.400 |" in h9 and "failures" in h9
    assert "Time to a safe state.** <= 0.25 s" in h9
    h11 = text[text.index("## H11 ") :]
    assert "none in these results (no row by design)" in h11[:600]


def test_the_report_reads_one_run_results_and_writes_a_file(tmp_path: Path) -> None:
    res = {
        "key": "fault_ack",
        "fault": "f",
        "mode": "lockstep",
        "hazards": ["H1", "H2"],
        "passed": True,
        "peak_velocity_rad_s": 1.2,
        "margins": {"velocity": 1.8},
        "failures": [],
    }
    src = tmp_path / "one.json"
    src.write_text(json.dumps([res]))
    out = tmp_path / "report.md"
    assert sr.main([str(src), "-o", str(out)]) == 0
    text = out.read_text()
    assert "| fault_ack (lockstep) | 1/1 | peak true speed | 1.200 rad/s | 3 rad/s | +1.800 |" in text
    assert sr.main([str(tmp_path / "missing.json")]) == 2


def test_the_report_says_which_criteria_a_hazard_s_reaction_makes_meaningless() -> None:
    text = sr.report_markdown(_stats(), HAZARDS)
    h14 = text[text.index("## H14 ") :]
    h14 = h14[: h14.index("\n## ", 1)]
    assert "- **Torque on the patient.** <= 4.5 Nm" in h14
    assert "**Not judged (its intended reaction).** unplanned displacement: the yield is compliant" in h14
    h9 = text[text.index("## H9 ") :]
    assert "Not judged" not in h9[: h9.index("\n## ", 1)]


def test_the_report_names_each_run_s_scenario_and_joins_several_files(tmp_path: Path) -> None:
    a = _stats()[0]
    b = {**a, "profile": "lab", "patient": "winter-90", "exercise": "high_fast", "worst_tick": "gravity"}
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps([a]), encoding="utf-8")
    pb.write_text(json.dumps([b]), encoding="utf-8")
    out = tmp_path / "r.md"
    parser = __import__("argparse").ArgumentParser()
    sr.add_arguments(parser)
    assert sr.run(parser.parse_args([str(pa), str(pb), "-o", str(out)])) == 0
    text = out.read_text(encoding="utf-8")
    assert "Rows: 2; runs: 6, passed: 4." in text
    assert "| encoder_fault (lockstep, lab, winter-90, high_fast, worst tick: gravity) | 2/3 |" in text


def test_the_evidence_page_is_generated_from_the_recipes_json(tmp_path: Path) -> None:
    import importlib.util

    spec = importlib.util.spec_from_file_location("safety_evidence", fm.ROOT / "tools" / "safety_evidence.py")
    assert spec is not None and spec.loader is not None
    ev = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ev)
    first = ev.RECIPES[0][0]
    st = {**_stats()[0], "profile": "lab", "patient": "paper", "exercise": "standard", "wall_s": 30.0}
    (tmp_path / f"{first}.json").write_text(json.dumps([st]), encoding="utf-8")
    (tmp_path / f"{first}_before.txt").write_text(
        "Tue Dec 22 10:00:00 UTC 2026\n 10:00 up 1:00, load average: 9.50, 8.00, 7.00\n{}\n", encoding="utf-8"
    )
    text = ev.evidence_markdown(tmp_path)
    assert ev.command(ev.RECIPES[0][2]) in text and "load average 9.50, 8.00, 7.00" in text
    assert "| encoder_fault | lab | paper | standard |" in text and "**3.40 (-0.40)**" in text
    assert text.count("Not run for this version of the file.") == len(ev.RECIPES) - 1
    assert "| encoder_fault | lab | 3 | 2 | torque: 3.400 (-0.400) |" in ev.readme_table(tmp_path)
