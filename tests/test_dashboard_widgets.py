"""The dashboard's panel formatting, pure functions of a snapshot (no service needed)."""

from __future__ import annotations

import math

from hil.clinical import has_engineering_words
from hil.dashboard.widgets import RomTracker, format_estimates, format_exercise


def _snap(theta: float, running: bool = True, **ex: float | None) -> dict:
    return {
        "theta_rad": theta,
        "exercise": {"running": running, "paused": False, "rep_done": 1, "rep_planned": 5, **ex},
    }


def test_rom_uses_the_services_own_figures_when_it_sends_them() -> None:
    rom = RomTracker()
    # the service is still blending from the rest angle: no ROM yet, whatever the angle
    rom.feed(_snap(-0.7, rom_achieved_min_rad=None, rom_achieved_max_rad=None))
    assert rom.min_rad is None and rom.max_rad is None
    rom.feed(_snap(0.1, rom_achieved_min_rad=-0.1, rom_achieved_max_rad=0.7))
    assert (rom.min_rad, rom.max_rad) == (-0.1, 0.7)
    text = format_exercise(_snap(0.1, rom_achieved_min_rad=-0.1, rom_achieved_max_rad=0.7), rom).plain
    assert f"{math.degrees(0.8):.1f}" in text  # the span, 45.8 degrees


def test_rom_falls_back_to_sampled_angles_from_an_older_service() -> None:
    rom = RomTracker()
    for theta in (0.0, 0.3, -0.2, 0.1):
        rom.feed(_snap(theta))
    assert (rom.min_rad, rom.max_rad) == (-0.2, 0.3)
    rom.feed(_snap(5.0, running=False))  # not running: not counted
    assert rom.max_rad == 0.3
    rom.feed(_snap(0.05))  # a new exercise starts from nothing
    assert (rom.min_rad, rom.max_rad) == (0.05, 0.05)


def test_the_feedforward_estimator_is_marked_and_listed_first_when_it_would_not_fit() -> None:
    est = {
        n: {"j_h_kgm2": 0.03, "g_h_nm": 2.6, "var_j_h": 1e-8, "var_g_h": 1e-6, "diverged": False}
        for n in ("rls", "adaline", "rls_pc", "other", "kalman_pc")
    }
    text = format_estimates(
        {"estimates": est, "ff_estimator": "kalman_pc", "support_level": 0.8}, max_rows=4
    ).plain
    rows = [line for line in text.splitlines() if any(line.startswith(n[:8]) for n in est)]
    assert len(rows) == 4 and rows[0].startswith("kalman_p*")
    assert sum("*" in r[:9] for r in rows) == 1
    assert "80%" in text


def test_clinician_view_in_plain_words_and_clinical_units() -> None:
    from hil.dashboard.widgets import format_exercise_clinical, format_support_clinical

    snap = {
        "state": "exercising",
        "support_level": 0.8,
        "ff_active": True,
        "trusted": True,
        "ff_estimator": "kalman_pc",
        "estimates": {
            "rls": {"j_h_kgm2": 0.5, "g_h_nm": 9.0, "var_j_h": 1.0, "var_g_h": 1.0},
            "kalman_pc": {
                "j_h_kgm2": 0.0330,
                "g_h_nm": 2.66,
                "var_j_h": (0.1 * 0.0330) ** 2,
                "var_g_h": 0.02**2,
                "diverged": False,
            },
        },
        "exercise": {
            "running": True,
            "paused": False,
            "rep_done": 3,
            "rep_planned": 10,
            "elapsed_s": 65.0,
            "rom_min_rad": math.radians(20),
            "rom_max_rad": math.radians(80),
            "period_s": 4.0,
        },
    }
    rom = RomTracker()
    rom.min_rad, rom.max_rad = math.radians(20.2), math.radians(79.6)
    # the robot's 0 is the forearm horizontal; this robot's full extension is at -80 deg
    snap["clinical"] = {"anatomical_zero_rad": math.radians(-80)}
    ex = format_exercise_clinical(snap, rom).plain
    assert "repetitions 3 of 10" in ex and "1:05" in ex
    assert "range achieved 100° - 160° (59.4°)" in ex and "planned 100° - 160° (60°)" in ex
    assert "repetitions 3 of 10, 4 s each" in ex
    sup = format_support_clinical(snap).plain
    assert "GRAVITY SUPPORT 80 % on" in sup
    # the feed-forward's estimate only (rls's spread would say "low"), named, with its confidence,
    # and no engineering unit: the numbers are the engineer view's
    assert "arm weight (gravity torque) ■■■ good (±1 %)" in sup
    assert "forearm inertia ■■□ fair (±10 %)" in sup
    assert not has_engineering_words(ex + sup) and "2.66" not in sup
    assert "sensor feedback" not in sup  # an older service without the field: nothing shown
    stale = format_support_clinical({**snap, "feedback": {"fresh": False, "age_s": 0.12}}).plain
    assert "sensor feedback STALE 0.12 s old, extrapolated" in stale
    live = format_support_clinical({**snap, "feedback": {"fresh": True, "age_s": 0.001}}).plain
    assert "sensor feedback" not in live  # live: nothing to say to the clinician
    learning = format_support_clinical({**snap, "trusted": False, "ff_active": False}).plain
    assert "80 % off (still learning)" in learning


def test_repetitions_of_the_last_exercise_survive_its_end() -> None:
    from hil.dashboard.widgets import exercise_reps, format_exercise_clinical

    after_estop = {
        "state": "estop",
        "exercise": {
            "running": False,
            "paused": False,
            "rep_done": 0,
            "rep_planned": 10,
            "last_rep_done": 4,
            "last_rep_planned": 10,
        },
    }
    assert exercise_reps(after_estop) == (4, 10, True)
    assert "repetitions 4 of 10 (last exercise)" in format_exercise_clinical(after_estop).plain


def test_both_exercise_panels_name_the_same_status() -> None:
    from hil.dashboard.widgets import MISSING, format_exercise_clinical

    cases = [
        (_snap(0.1, running=True, paused=True), "PAUSED"),  # paused wins over running
        (_snap(0.1, running=True), "RUNNING"),
        (_snap(0.1, running=False), "not running"),
        ({"theta_rad": 0.1}, "not running"),  # a snapshot without an exercise section
    ]
    for fmt in (format_exercise, format_exercise_clinical):
        for snap, status in cases:
            text = fmt(snap).plain
            assert status in text, (fmt.__name__, snap, text)
            assert all(other not in text for _, other in cases if other != status), (fmt.__name__, text)
        assert MISSING in fmt(None).plain
        assert all(s not in fmt(None).plain for s in ("PAUSED", "RUNNING", "not running"))
