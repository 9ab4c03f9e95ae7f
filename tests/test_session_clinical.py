"""What the service tells the clinician's screen about a session (the snapshot's ``session`` and
``clinical`` mappings): the arm's side, the therapist, the first and last pain rating, the
patient's last exercise from the progress history (which the dashboard proposes), and the
robot's anatomical zero. The real service in lockstep against the simulated drive (tests/rigs.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from rigs import open_and_start, run_ticks, service_config

from hil.patients.store import PatientStore, SessionProgress, default_patient_root
from hil.service.hilservice import HilService
from hil.service.protocol import ProtocolError, parse_command

LAST = {"kind": "passive", "amplitude_rad": 0.3, "period_s": 3.0, "centre_rad": 0.2, "repetitions": 12}


def ok(svc: HilService, cmd: str, args: dict[str, Any] | None = None) -> Any:
    good, reason, data = svc.execute(cmd, args or {})
    assert good, (cmd, reason)
    return data


def test_the_snapshot_carries_the_clinicians_session(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    cfg = service_config(
        virtual_channel,
        tmp_path,
        record=False,
        exercise={"autostart": False},
        robot={"anatomical_zero_rad": -1.4},
    )
    store = PatientStore(default_patient_root(cfg.telemetry.data_dir))
    store.record_progress(
        SessionProgress(
            patient_id="P0042",
            started_at="2026-12-01T10:00:00+00:00",
            ended_at="2026-12-01T10:30:00+00:00",
            session_file="x.rhs",
            rom_min_deg=-5.0,
            rom_max_deg=40.0,
            repetitions_done=12,
            repetitions_planned=12,
            support_pct=60.0,
            g_h_nm=2.7,
            j_h_kgm2=0.03,
            estimator="kalman_pc",
            pain=2,
            therapist="AW",
            exercise=LAST,
            side="right",
            anatomical_zero_rad=-1.4,
        )
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 10)
        snap = svc.snapshot()
        assert snap["clinical"]["anatomical_zero_rad"] == pytest.approx(-1.4)
        assert snap["session"]["therapist"] is None and snap["session"]["pain_last"] is None
        good, reason, _ = svc.execute("start_session", {"patient_id": "P0042", "side": "up"})
        assert not good and "left, right" in reason
        ok(svc, "start_session", {"patient_id": "P0042", "side": "left"})
        ok(svc, "set_therapist", {"name": "A. Weber"})
        ok(svc, "report_pain", {"level": 4})
        ok(svc, "report_pain", {"level": 2})
        s = svc.snapshot()["session"]
        assert s["patient_id"] == "P0042" and s["side"] == "left" and s["therapist"] == "A. Weber"
        assert (s["pain_first"], s["pain_last"]) == (4, 2)
        assert s["last_exercise"] == LAST  # the dashboard proposes it
        ok(svc, "end_session")
        # a new patient starts clean: no therapist, pain, side or last exercise of the one before
        ok(svc, "start_session", {"patient_id": "P0043"})
        s = svc.snapshot()["session"]
        assert s["therapist"] is None and s["pain_last"] is None and s["side"] is None
        assert s["last_exercise"] is None
        ok(svc, "end_session")
        # the patient's arm is in their record: a session that does not say gets it
        ok(svc, "start_session", {"patient_id": "P0042"})
        assert svc.snapshot()["session"]["side"] == "right"
    finally:
        svc.close()
    # the protocol checks the side on the socket too
    with pytest.raises(ProtocolError, match="left, right"):
        parse_command({"id": 1, "cmd": "start_session", "args": {"patient_id": "P0042", "side": "up"}})
    assert parse_command({"id": 2, "cmd": "start_session", "args": {"patient_id": "P0042", "side": "right"}})
    assert math.isfinite(cfg.robot.anatomical_zero_rad)


def test_the_progress_table_is_clinical_unless_the_engineer_asks(tmp_path: Path) -> None:
    import subprocess
    import sys

    from hil.clinical import has_engineering_words

    store = PatientStore(tmp_path / "patients")
    store.record_progress(
        SessionProgress(
            patient_id="P0042",
            started_at="2026-12-01T10:00:00+00:00",
            ended_at="",
            session_file="x.rhs",
            rom_min_deg=-20.0,
            rom_max_deg=30.0,
            repetitions_done=12,
            repetitions_planned=12,
            support_pct=60.0,
            g_h_nm=2.7,
            j_h_kgm2=0.03,
            estimator="kalman_pc",
            pain=2,
            therapist="AW",
            side="left",
            yield_events=1,
        )
    )

    def show(*extra: str) -> str:
        cmd = [sys.executable, "-m", "hil.cli", "patients", "P0042", "--root", str(store.root), *extra]
        r = subprocess.run(
            cmd, capture_output=True, text=True, timeout=120, env={"COLUMNS": "200", "PATH": ""}
        )
        assert r.returncode == 0, r.stderr
        return r.stdout

    clinical = show()
    assert "70°-120° (50.0°)" in clinical and "left" in clinical  # flexion: joint + 90 deg
    assert not has_engineering_words(clinical), clinical
    assert "2.70" in show("--engineer") and "Nm" in show("--engineer")
