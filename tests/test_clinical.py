"""The clinician's language (hil.clinical) and the dashboard's clinician panels, from hand-made
snapshots: elbow flexion in the anatomical convention, every service reason as a plain sentence
in degrees, the therapist's figures from the snapshot's ``interaction`` mapping (and nothing,
gracefully, when an older service sends none), and the exercise dialog's refusals."""

from __future__ import annotations

import datetime as dt
import math
import time
from pathlib import Path

import pytest

from hil.clinical import (
    PLAIN_REASONS,
    TECHNICAL,
    anatomical_zero_rad,
    event_sentence,
    fmt_flexion,
    has_engineering_words,
    plain_reason,
    theta_rad_of,
)
from hil.core.safety_reasons import Reason
from hil.service.safety import SupervisorState, format_reason

ZERO = -math.pi / 2


def test_flexion_is_the_anatomical_angle_from_the_robots_offset() -> None:
    assert anatomical_zero_rad({}) == pytest.approx(ZERO)  # an older service: the default
    snap = {"clinical": {"anatomical_zero_rad": -1.2}}
    assert anatomical_zero_rad(snap) == -1.2
    # the robot's 0 (forearm horizontal) is 90 deg of flexion with the upper arm vertical
    assert fmt_flexion(0.0, ZERO) == "90°"
    assert fmt_flexion(-math.pi / 2, ZERO) == "0°"  # full extension
    assert fmt_flexion(-math.pi / 2 - math.radians(6), ZERO) == "-6°"  # hyperextension keeps its sign
    assert theta_rad_of(90.0, ZERO) == pytest.approx(0.0)
    assert fmt_flexion(None, ZERO) == "--"


@pytest.mark.parametrize("reason", list(Reason), ids=lambda r: r.name)
def test_every_supervisor_reason_has_a_plain_sentence_without_engineering_words(reason: Reason) -> None:
    assert reason.name in PLAIN_REASONS
    raw = format_reason(reason, -0.7001, 0.25, SupervisorState.FAULT)
    plain = plain_reason(raw, ZERO)
    assert plain and plain != raw and plain != TECHNICAL, (raw, plain)
    assert not has_engineering_words(plain), (raw, plain)


def test_reasons_carry_their_angles_in_degrees_of_flexion() -> None:
    held = format_reason(Reason.ENABLED, -0.7001, 0.0, SupervisorState.HOLDING)
    assert "rad" in held
    assert plain_reason(held, ZERO) == "The robot is on and holds the arm at 50° flexion."
    rom = format_reason(Reason.ROM_EXCEEDED, 1.5, 1.45, SupervisorState.EXERCISING)
    assert "176° flexion" in plain_reason(rom, ZERO) and "limit 173°" in plain_reason(rom, ZERO)
    # the service's own refusal of an exercise range (not a Reason): both ranges in flexion
    refusal = "refused: exercise range [-0.1047, 0.9000] rad leaves the range of motion [-0.6000, 1.3000] rad"
    assert plain_reason(refusal, ZERO) == (
        "Refused: the exercise range 84° to 142° flexion leaves the allowed range 56° to 164°."
    )
    # a text nobody mapped: shown as it is if plain, replaced if it carries engineering words
    assert plain_reason("exercise paused by the therapist", ZERO) == "exercise paused by the therapist"
    assert plain_reason("NMT start sent; TPDO 0x181 silent", ZERO) == TECHNICAL


def test_engineering_words_are_found() -> None:
    for text in (
        "0.7 rad",
        "2.80 Nm",
        "0.03 kg m²",
        "TPDO",
        "SYNC",
        "NMT",
        "statusword",
        "OPERATION ENABLED",
    ):
        assert has_engineering_words(text), text
    assert not has_engineering_words("range 84° to 142° flexion, radial side, Nmax")


def interaction(**kw: object) -> dict:
    base = {
        "kind": "assisted",
        "patient_torque_nm": 1.2,
        "patient_torque_sigma_nm": 0.1,
        "interaction_limit_nm": 4.0,
        "assist_level": 0.42,
        "robot_work_share": 0.64,
        "active_rom_rad": [-0.2, 0.6],
        "yielded": False,
        "events": 2,
        "last_event": {"kind": "spasm", "angle_rad": 0.3, "t_s": 12.0, "torque_nm": 4.4, "text": "Spasm"},
        "estimate_phase": "held (patient active)",
    }
    base.update(kw)
    return base


def test_the_therapists_figures_from_the_interaction_mapping() -> None:
    from hil.dashboard.widgets import format_interaction_clinical, format_interaction_engineer

    snap = {"clinical": {"anatomical_zero_rad": ZERO}, "interaction": interaction()}
    text = format_interaction_clinical(snap)
    assert text is not None
    plain = text.plain
    assert "moved 79° - 124° (46°)" in plain  # -0.2..0.6 rad of the joint
    assert "robot did 64 % of the work" in plain and "assistance 42 %" in plain
    assert "spasms/obstacles 2  last at 107°" in plain
    assert "Spasm at 107° flexion: the robot yielded" in plain
    assert "arm weight kept while the patient works" in plain
    assert not has_engineering_words(plain), plain
    # yielded: said in capitals; no assist level outside assisted: not shown
    yielded = format_interaction_clinical(
        {"interaction": interaction(yielded=True, assist_level=float("nan"), kind="active")}
    )
    assert yielded is not None and "YIELDED" in yielded.plain and "assistance" not in yielded.plain
    # no event yet, no range yet: dashes, never a crash
    empty = format_interaction_clinical(
        {"interaction": interaction(active_rom_rad=None, last_event=None, events=0)}
    )
    assert empty is not None and "moved --" in empty.plain and "spasms/obstacles 0" in empty.plain
    # the engineer reads the SI numbers
    eng = format_interaction_engineer(snap)
    assert eng is not None and "Nm" in eng.plain and "+1.20" in eng.plain


def test_an_older_service_without_interaction_leaves_the_panel_out() -> None:
    from hil.dashboard.widgets import format_interaction_clinical, format_interaction_engineer

    assert format_interaction_clinical({"state": "holding"}) is None
    assert format_interaction_clinical(None) is None
    assert format_interaction_engineer({"interaction": "garbage"}) is None


def test_event_sentences_for_spasm_and_obstacle() -> None:
    assert event_sentence({"kind": "obstacle", "angle_rad": 0.0}, ZERO).startswith("Obstacle at 90° flexion")
    assert event_sentence(None, ZERO) == ""


def test_the_top_line_has_the_session_clock_therapist_side_and_pain() -> None:
    from hil.dashboard.widgets import format_top_clinical

    started = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=12, seconds=5)).isoformat()
    snap = {
        "session": {
            "patient_id": "P0042",
            "started_at": started,
            "therapist": "AW",
            "side": "left",
            "pain_first": 4,
            "pain_last": 2,
        }
    }
    text = format_top_clinical(snap, now_s=time.time()).plain
    assert "patient P0042 (left arm)" in text and "therapist AW" in text and "pain 2/10" in text
    assert "session 12:05" in text or "session 12:06" in text, text
    # an older service: no therapist, side or pain in the snapshot: dashes
    old = format_top_clinical({"session": {"patient_id": "P0042", "started_at": started}}).plain
    assert "therapist --" in old and "pain --" in old and "arm)" not in old
    assert "none (no session)" in format_top_clinical({"session": {}}).plain


def test_the_exercise_dialog_refuses_what_the_robot_would_refuse_or_fault_on() -> None:
    from hil.dashboard.app import check_exercise_plan, exercise_limits, fastest_period_s

    snap = {
        "clinical": {"anatomical_zero_rad": ZERO},
        "limits": {"rom_min_rad": -0.6, "rom_max_rad": 1.3, "max_velocity_rad_s": 4.0},
    }
    lo, hi, vmax = exercise_limits(snap)
    assert round(lo) == 56 and round(hi) == 164 and vmax == 4.0
    assert "leaves the allowed range 56° to 164°" in check_exercise_plan(
        {"from_deg": 40.0, "to_deg": 100.0, "period_s": 3.0}, snap
    )
    assert "from less to more flexion" in check_exercise_plan({"from_deg": 100.0, "to_deg": 60.0}, snap)
    # 100 deg in 1 s peaks at pi * 1.75 rad / 1 s = 5.5 rad/s: above the 4 rad/s fault limit
    fastest = fastest_period_s(60.0, 160.0, 4.0)
    assert fastest == pytest.approx(math.pi * math.radians(100.0) / (0.6 * 4.0))
    assert "too fast" in check_exercise_plan({"from_deg": 60.0, "to_deg": 160.0, "period_s": 1.0}, snap)
    assert check_exercise_plan({"from_deg": 60.0, "to_deg": 160.0, "period_s": 2.5}, snap) == ""
    # no limits in the snapshot: only the order of the ends is checked
    assert check_exercise_plan({"from_deg": 0.0, "to_deg": 170.0, "period_s": 0.5}, {}) == ""


def test_the_state_line_is_plain_for_the_clinician_and_as_worded_for_the_engineer() -> None:
    from hil.dashboard.widgets import format_state_clinical

    snap = {"state": "holding", "state_reason": "drive enabled; holding -0.7001 rad"}
    clinician = format_state_clinical(snap).plain
    assert "holds the arm at 50° flexion" in clinician and not has_engineering_words(clinician)
    assert "holding -0.7001 rad" in format_state_clinical(snap, plain=False).plain


def test_the_yield_reason_of_the_exercise_contract_is_plain() -> None:
    # worded as the service side of the contract words it (hil.core.safety_reasons on its branch)
    raw = (
        "the robot yielded: patient torque 4.4 Nm above the interaction limit 3.5 Nm; "
        "holding the arm compliantly"
    )
    plain = plain_reason(raw, ZERO)
    assert not has_engineering_words(plain)
    if hasattr(Reason, "INTERACTION_YIELD"):
        assert plain.startswith("The patient pushed harder than the set limit")
    else:  # before that branch is merged: the unknown technical text is not shown to a clinician
        assert plain == TECHNICAL


def test_the_report_opens_with_the_desktops_viewer_only_where_there_is_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import os
    import stat

    from hil.dashboard.app import open_document

    report = tmp_path / "report.pdf"
    report.write_bytes(b"%PDF-1.7\n")
    opened = tmp_path / "opened.txt"
    opener = tmp_path / "bin" / "xdg-open"  # stands in for the desktop's: records what it was given
    opener.parent.mkdir()
    opener.write_text(f'#!/bin/sh\necho "$1" > {opened}\n')
    opener.chmod(opener.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("PATH", f"{opener.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert open_document(report) is False and not opened.exists()  # no desktop: only the path is shown
    monkeypatch.setenv("DISPLAY", ":0")
    assert open_document(report) is True
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not opened.exists():
        time.sleep(0.05)
    assert opened.read_text().strip() == str(report)
