"""The session report's document: one HTML source rendered to PDF by WeasyPrint, read back with
``pdftotext`` (poppler-utils). Built from hand-made summaries (the numbers from a real session
file are tests/test_report.py's): nothing is truncated, the clinical part holds no engineering
word, and a patient's second session is compared with the first."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from hil.clinical import has_engineering_words
from hil.patients.store import SessionProgress
from hil.service.report import (
    ENGINEERING_APPENDIX,
    ExerciseSummary,
    SessionSummary,
    render_html,
    report_tables,
    write_pdf,
)

ZERO = -math.pi / 2  # the default anatomical zero: flexion = joint angle + 90 deg

NOTE = (" ".join(f"word{i:03d}" for i in range(125)) + ".")[
    :1000
]  # exactly 1000 characters, the last one a full stop
assert len(NOTE) == 1000


def summary(started_at: str, *, rom: tuple[float, float], reps: int, pain: tuple[int, ...]) -> SessionSummary:
    lo, hi = rom
    ex = ExerciseSummary(1, 10.0, 70.0, lo - 2, hi + 2, 2.0, reps, reps, 60.0, lo, hi, 5000, "assisted")
    return SessionSummary(
        patient_id="P0042",
        therapist="Dr. A. Weber",
        started_at=started_at,
        ended_at=started_at.replace("10:00", "10:30"),
        duration_s=1800.0,
        complete=True,
        exercises=(ex,),
        repetitions_done=reps,
        repetitions_planned=reps,
        rom_min_deg=lo,
        rom_max_deg=hi,
        support_pct=60.0,
        estimator="kalman_pc",
        g_h_nm=2.71,
        sd_g_h_nm=0.02,
        j_h_kgm2=0.034,
        sd_j_h_kgm2=0.002,
        estimators={"kalman_pc": (2.71, 0.02, 0.034, 0.002)},
        notes=(("10:05", NOTE),),
        pain=tuple(("10:0" + str(i), p) for i, p in enumerate(pain)),
        entries=(("10:05", NOTE),) + tuple(("10:0" + str(i), f"pain {p} / 10") for i, p in enumerate(pain)),
        transitions=(
            (12.0, "HOLDING", "EXERCISING", "exercise started"),
            (40.0, "EXERCISING", "FAULT", "no TPDO from the drive for 0.060 s (limit 0.050 s)"),
            (41.0, "FAULT", "HOLDING", "drive back in OPERATION ENABLED; holding -0.7001 rad"),
        ),
        samples=1_800_000,
        wake_p99_us=80.0,
        side="left",
        anatomical_zero_rad=ZERO,
        repetitions=tuple((1, k, lo + 0.1 * k, hi - 0.1 * k) for k in range(1, reps + 1)),
        interaction_events=((30.5, "spasm", 0.3), (50.0, "obstacle", -0.1)),
    )


def progress(s: SessionSummary) -> SessionProgress:
    return SessionProgress(
        patient_id=s.patient_id,
        started_at=s.started_at,
        ended_at=s.ended_at,
        session_file="x.rhs",
        rom_min_deg=s.rom_min_deg,
        rom_max_deg=s.rom_max_deg,
        repetitions_done=s.repetitions_done,
        repetitions_planned=s.repetitions_planned,
        support_pct=s.support_pct,
        g_h_nm=s.g_h_nm,
        j_h_kgm2=s.j_h_kgm2,
        estimator=s.estimator,
        pain=s.pain[-1][1] if s.pain else None,
        therapist=s.therapist,
        yield_events=len(s.interaction_events),
    )


def pdf_text(tmp_path: Path, s: SessionSummary, history: list[SessionProgress]) -> str:
    if shutil.which("pdftotext") is None:
        pytest.skip("poppler-utils (pdftotext) not installed: tools/setup.sh installs it")
    html_text = render_html(s, report_tables(s, history), [], "x.rhs")
    pdf = write_pdf(tmp_path / "report.pdf", html_text)
    out = subprocess.run(["pdftotext", str(pdf), "-"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def squash(text: str) -> str:
    return re.sub(r"\s+", "", text)


def test_the_pdf_holds_a_long_note_whole_and_no_engineering_word_before_the_appendix(tmp_path: Path) -> None:
    first = summary("2026-12-01T10:00:00+00:00", rom=(-20.0, 30.0), reps=8, pain=(3, 2))
    text = pdf_text(tmp_path, first, [progress(first)])
    assert squash(NOTE) in squash(text), "the 1000-character note is cut"
    clinical, appendix = text.split(ENGINEERING_APPENDIX + "\n", 1)[0], text.split(ENGINEERING_APPENDIX, 1)[1]
    assert "Session report: patient P0042" in clinical
    assert not has_engineering_words(clinical), has_engineering_words(clinical)
    # elbow flexion (joint -20..30 deg = 70..120 deg of flexion), pain before and after, sign-off
    for needle in (
        "70° - 120° (50.0°)",
        "left",
        "Dr. A. Weber",
        "Sign-off",
        "signature",
        "Range achieved per repetition",
    ):
        assert needle in clinical, needle
    flat = " ".join(clinical.split())
    assert "pain before (first rating, 0 = none, 10 = worst) 3" in flat, flat
    assert "pain after (last rating) 2" in flat
    # the engineer's numbers are there, in the appendix only
    assert "2.71 Nm" in appendix and "kg m²" in appendix and "TPDO" in appendix
    assert "not enough sessions for a trend" in clinical
    # the spasms and obstacles the robot yielded to, with their angles in flexion
    assert "Spasms and obstacles (2)" in clinical
    assert "Spasm at 107° flexion" in flat and "Obstacle at 84° flexion" in flat


def test_a_second_session_is_compared_with_the_first(tmp_path: Path) -> None:
    first = summary("2026-12-01T10:00:00+00:00", rom=(-20.0, 30.0), reps=8, pain=(3, 2))
    second = summary("2026-12-08T10:00:00+00:00", rom=(-25.0, 40.0), reps=10, pain=(2, 1))
    text = pdf_text(tmp_path, second, [progress(first), progress(second)])
    clinical = text.split(ENGINEERING_APPENDIX + "\n", 1)[0]
    assert "Comparison with the previous session" in clinical
    flat = " ".join(clinical.split())
    # range 65 deg now, 50 deg before: +15 deg; 10 repetitions, 8 before: +2
    assert "65.0° (before: 50.0°, +15.0°)" in flat, flat
    assert "10 (before: 8, +2)" in flat
    assert "first recorded session" not in flat
    assert "spasms/obstacles" in flat
    assert not has_engineering_words(clinical)


def test_the_first_session_says_there_is_nothing_to_compare(tmp_path: Path) -> None:
    first = summary("2026-12-01T10:00:00+00:00", rom=(-20.0, 30.0), reps=8, pain=(3,))
    tables = {t[0]: t for t in report_tables(first, [progress(first)])}
    rows = tables["Comparison with the previous session"][2]
    assert "first recorded session" in rows[0][1]


def test_summarize_counts_each_repetition_and_the_yield_events() -> None:
    """The report's numbers from a hand-made patient session: the range of every repetition
    (on the exercise's own samples), the arm, the anatomical zero from the recorded config, the
    spasm and obstacle events as the service logs them (their kind under ``event``)."""
    import numpy as np

    from hil.service.report import PatientSession, summarize

    n = 3000  # 3 s at 1 kHz: 3 repetitions of 1 s
    t = np.arange(n) / 1000.0
    rec = np.zeros(
        n,
        dtype=[
            ("t_s", "f8"),
            ("theta_rad", "f4"),
            ("theta_ref_rad", "f4"),
            ("rom_sample", "f4"),
            ("rep_done", "f4"),
            ("support_level", "f4"),
            ("assist_level", "f4"),
        ],
    )
    rec["t_s"] = t
    amp = np.array([0.2, 0.3, 0.4])[np.minimum((t // 1.0).astype(int), 2)]  # a wider swing each time
    rec["theta_rad"] = 0.1 + amp * np.sin(2 * np.pi * t)
    rec["rom_sample"] = (t > 0.05).astype("f4")  # the first 50 ms: the blend, not counted
    rec["rep_done"] = np.floor(t)
    rec["rep_done"][-1] = 3  # the third finishes on the last sample (rep_done counts finished ones)
    rec["support_level"] = 0.5
    rec["assist_level"] = np.linspace(0.8, 0.3, n)  # the assistance falls as the patient works
    events = [
        {
            "kind": "session_start",
            "record_index": 0,
            "patient_id": "P0042",
            "started_at": "2026-12-01T10:00:00+00:00",
            "side": "right",
        },
        {
            "kind": "exercise_start",
            "record_index": 0,
            "rom_min_rad": -0.3,
            "rom_max_rad": 0.5,
            "period_s": 1.0,
            "repetitions": 3,
            "support_level": 0.5,
            "exercise_kind": "assisted",
            "assist_max": 0.8,
        },
        {
            "type": "event",
            "kind": "interaction",
            "event": "spasm",
            "angle_rad": 0.3,
            "t_s": 1.5,
            "torque_nm": 4.1,
        },
        {"kind": "session_end", "record_index": n, "ended_at": "2026-12-01T10:00:03+00:00"},
    ]
    ps = PatientSession(
        Path("x.rhs"),
        "P0042",
        events[0]["started_at"],
        events[-1]["ended_at"],
        rec,
        events,
        True,
        {"config": {"robot": {"anatomical_zero_rad": -1.4}}},
    )
    s = summarize(ps)
    assert s.side == "right" and s.anatomical_zero_rad == pytest.approx(-1.4)
    assert [r[:2] for r in s.repetitions] == [(1, 1), (1, 2), (1, 3)]
    spans = [hi - lo for _ex, _k, lo, hi in s.repetitions]
    for span, a in zip(spans, (0.2, 0.3, 0.4), strict=True):
        assert span == pytest.approx(math.degrees(2 * a), abs=0.5)
    assert s.interaction_events == ((1.5, "spasm", 0.3),)
    tables = {name: rows for name, _head, rows in report_tables(s, [])}
    (row,) = tables["Spasms and obstacles (1)"]
    assert row[1] == "spasm" and row[2] == f"{math.degrees(0.3 + 1.4):.0f}°"
    assert s.last_exercise is not None and s.last_exercise["repetitions"] == 3
    # the next session proposes it as set_exercise takes it: its kind and its assistance
    assert s.last_exercise["kind"] == "assisted" and s.last_exercise["assist_max"] == 0.8
    (ex,) = s.exercises
    assert (
        ex.kind == "assisted"
        and ex.assist_start == pytest.approx(0.8)
        and ex.assist_end == pytest.approx(0.3)
    )
    (ex_row,) = tables["Exercises"]
    assert ex_row[1] == "assisted" and ex_row[-1] == "80 % → 30 %"
    from hil.service.report import make_figures

    captions = [c for c, _fig in make_figures(ps, s, [])]
    assert any("assistance over the session" in c for c in captions), captions


def test_the_exercise_start_event_records_its_kind_and_set_up() -> None:
    from types import SimpleNamespace

    from hil.service.report import exercise_event

    traj = SimpleNamespace(
        kind="passive_rom",
        amplitude_rad=0.4,
        period_s=2.0,
        centre_rad=0.3,
        repetitions=5,
        rom_min_rad=-0.1,
        rom_max_rad=0.7,
    )
    ev = exercise_event(1.0, traj, 0.6, "P0042")
    assert ev["kind"] == "exercise_start" and ev["exercise_kind"] == "passive"
    ev = exercise_event(
        1.0, traj, 0.6, "P0042", {"exercise_kind": "resistive", "resist_damping_nms_per_rad": 5.0}
    )
    assert ev["exercise_kind"] == "resistive" and ev["resist_damping_nms_per_rad"] == 5.0
    assert "assist_max" not in ev


def test_each_repetition_gets_the_patient_s_range_and_the_robot_s_share_of_the_work() -> None:
    """Per repetition (an assisted exercise, hand-made records): the range the patient moved, the
    robot's share of the positive work from the service's estimate (y dtheta against tau_p^
    dtheta), the mean assistance; in their table and their figure."""
    import numpy as np

    from hil.service.report import PatientSession, make_figures, summarize

    n = 3000
    t = np.arange(n) / 1000.0
    cols = ("theta_rad", "theta_ref_rad", "rom_sample", "rep_done", "support_level", "assist_level")
    rec = np.zeros(
        n, dtype=[("t_s", "f8"), *((c, "f4") for c in (*cols, "dtheta_rad_s", "y_nm", "patient_torque_nm"))]
    )
    rec["t_s"] = t
    rep = np.minimum((t // 1.0).astype(int), 2)
    amp = np.array([0.2, 0.3, 0.4])[rep]
    w = 2 * np.pi * t
    rec["theta_rad"] = 0.1 + amp * np.sin(w)
    rec["dtheta_rad_s"] = amp * 2 * np.pi * np.cos(w)
    robot = np.array([0.8, 0.5, 0.2])[rep]  # the robot does less each time, the patient more
    rec["y_nm"] = 2.0 * robot * np.sign(rec["dtheta_rad_s"])
    rec["patient_torque_nm"] = 2.0 * (1.0 - robot) * np.sign(rec["dtheta_rad_s"])
    rec["rom_sample"] = 1.0
    rec["rep_done"] = np.floor(t)
    rec["rep_done"][-1] = 3
    rec["support_level"] = 1.0
    rec["assist_level"] = np.array([0.9, 0.6, 0.3])[rep]
    events = [
        {
            "kind": "session_start",
            "record_index": 0,
            "patient_id": "P0042",
            "started_at": "2026-12-01T10:00:00+00:00",
        },
        {
            "kind": "exercise_start",
            "record_index": 0,
            "rom_min_rad": -0.3,
            "rom_max_rad": 0.5,
            "period_s": 1.0,
            "repetitions": 3,
            "support_level": 1.0,
            "exercise_kind": "assisted",
        },
        {"kind": "session_end", "record_index": n, "ended_at": "2026-12-01T10:00:03+00:00"},
    ]
    ps = PatientSession(
        Path("x.rhs"), "P0042", events[0]["started_at"], events[-1]["ended_at"], rec, events, True, {}
    )
    s = summarize(ps)
    assert [w[:3] for w in s.repetition_work] == [(1, 1, "assisted"), (1, 2, "assisted"), (1, 3, "assisted")]
    for (_ex, _k, _kind, share, lvl), want, a in zip(
        s.repetition_work, (0.8, 0.5, 0.2), (0.9, 0.6, 0.3), strict=True
    ):
        assert share == pytest.approx(want, abs=0.01) and lvl == pytest.approx(a, abs=1e-6)
    tables = {name: rows for name, _head, rows in report_tables(s, [])}
    rows = tables["What the patient did per repetition"]
    assert [r[4] for r in rows] == ["80 %", "50 %", "20 %"] and [r[5] for r in rows] == [
        "90 %",
        "60 %",
        "30 %",
    ]
    assert rows[0][3] == f"{math.degrees(0.4):.1f}°" and rows[2][3] == f"{math.degrees(0.8):.1f}°"
    captions = [c for c, _fig in make_figures(ps, s, [])]
    assert any("robot's share of the work in each repetition" in c for c in captions), captions
    # progress over sessions: the largest range the patient moved, the robot's median share
    from hil.patients.store import SessionProgress, progress_from_summary

    p = progress_from_summary(s, "x.rhs")
    assert p.active_rom_deg == pytest.approx(math.degrees(0.8), abs=0.5)
    assert p.robot_work_pct == pytest.approx(50.0, abs=1.0)
    assert SessionProgress.from_dict(p.to_dict()) == p
    (prow,) = {name: rows for name, _head, rows in report_tables(s, [p])}["Progress over sessions"]
    assert prow[-2:] == [f"{p.active_rom_deg:.1f}°", "50 %"], prow
    (prog_fig,) = [f for c, f in make_figures(ps, s, [p]) if c == "Progress over sessions"]
    assert len(prog_fig.axes) == 4, "the robot's share over sessions is plotted"
    # a passive exercise: the robot moved the arm, no active range, no figure
    events[1]["exercise_kind"] = "passive"
    s = summarize(ps)
    (row, *_rest) = {name: rows for name, _head, rows in report_tables(s, [])}[
        "What the patient did per repetition"
    ]
    assert row[3] == "the robot moved the arm"
    assert not any("in each repetition" in c for c, _fig in make_figures(ps, s, []))
