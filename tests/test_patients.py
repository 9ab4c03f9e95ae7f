"""Patient parameter history: validation, append-only crash safety, CLI (table, JSON, plot)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from hil.cli import main
from hil.errors import ConfigError
from hil.patients.store import PatientStore, default_patient_root, validate_patient_id


def _rec(store: PatientStore, pid: str, j: float, g: float, t0: float = 1.8e9, **kw) -> None:
    args = dict(
        j_h_kgm2=j,
        g_h_nm=g,
        var_j_h=1e-6,
        var_g_h=4e-4,
        started_at=t0,
        ended_at=t0 + 600.0,
        session_file=f"runs/{pid}-{int(t0)}.session",
        estimator="rls",
    )
    args.update(kw)
    store.record_session(pid, **args)


@pytest.mark.parametrize("good", ["P0042", "site2-017", "abc1", "0001", "X_9" + "a" * 29])
def test_valid_ids(good: str) -> None:
    assert validate_patient_id(good) == good


@pytest.mark.parametrize(
    "bad",
    [
        "MariaMeier",  # a name: no digit
        "maria.meier@example.org",
        "Maria Meier 1",
        "../etc/passwd1",
        "P1",  # too short
        "P" + "1" * 32,  # too long
        "-P0042",
        "",
        "P0042\n",
        "Müller1",
    ],
)
def test_invalid_ids_refused(bad: str) -> None:
    with pytest.raises(ConfigError) as ei:
        validate_patient_id(bad)
    assert ei.value.key == "patient_id" and ei.value.allowed


def test_non_string_id_refused() -> None:
    with pytest.raises(ConfigError):
        validate_patient_id(42)  # type: ignore[arg-type]


def test_roundtrip_history_and_last(tmp_path: Path) -> None:
    store = PatientStore(tmp_path / "p")
    assert store.patients() == [] and store.last_estimate("P0001") is None
    _rec(store, "P0001", 0.030, 2.5, t0=1.8e9)
    _rec(store, "P0001", 0.032, 2.6, t0=1.8e9 + 86400)
    _rec(store, "P0002", 0.050, 3.1)
    assert store.patients() == ["P0001", "P0002"]
    h = store.history("P0001")
    assert [r.j_h_kgm2 for r in h] == [0.030, 0.032]
    last = store.last_estimate("P0001")
    assert last is not None and last.g_h_nm == 2.6 and last.estimator == "rls"
    assert last.started_at.startswith("2027-01-1") and last.started_at.endswith("+00:00")
    assert math.isclose(last.std_g_h_nm, 0.02)
    mode = (tmp_path / "p" / "P0001.jsonl").stat().st_mode & 0o777
    assert mode & 0o027 == 0 and mode & 0o600 == 0o600  # owner rw, group at most r, others nothing


@pytest.mark.parametrize(
    "field,value",
    [
        ("j_h_kgm2", float("nan")),
        ("j_h_kgm2", -0.01),
        ("g_h_nm", float("inf")),
        ("g_h_nm", 99.0),
        ("var_j_h", -1.0),
        ("var_g_h", float("nan")),
        ("started_at", "yesterday"),
        ("estimator", ""),
        ("j_h_kgm2", True),
    ],
)
def test_bad_values_refused_nothing_written(tmp_path: Path, field: str, value: object) -> None:
    store = PatientStore(tmp_path)
    with pytest.raises(ConfigError) as ei:
        _rec(store, "P0003", 0.03, 2.6, **{field: value})
    assert ei.value.key == field
    assert not (tmp_path / "P0003.jsonl").exists()


def test_end_before_start_refused(tmp_path: Path) -> None:
    store = PatientStore(tmp_path)
    with pytest.raises(ConfigError, match="ends before"):
        _rec(store, "P0003", 0.03, 2.6, ended_at=1.0)


def test_torn_last_line_tolerated_and_not_corrupting_next(tmp_path: Path) -> None:
    store = PatientStore(tmp_path)
    _rec(store, "P0004", 0.030, 2.5)
    path = tmp_path / "P0004.jsonl"
    good = path.read_bytes()
    # A crash mid-write: half of a second record, no newline.
    path.write_bytes(good + good[: len(good) // 2])
    h = store.history("P0004")
    assert len(h) == 1 and store.skipped_lines == 1
    _rec(store, "P0004", 0.031, 2.55, t0=1.9e9)
    h = store.history("P0004")
    assert [r.j_h_kgm2 for r in h] == [0.030, 0.031]
    assert store.skipped_lines == 1  # the torn fragment stays one skipped line
    assert store.last_estimate("P0004").j_h_kgm2 == 0.031  # type: ignore[union-attr]


def test_corrupt_and_foreign_lines_skipped(tmp_path: Path) -> None:
    store = PatientStore(tmp_path)
    _rec(store, "P0005", 0.030, 2.5)
    path = tmp_path / "P0005.jsonl"
    other = json.loads(path.read_text())
    other["patient_id"] = "P0006"
    bad_version = dict(other, v=99, patient_id="P0005")
    nan_value = path.read_text().replace('"j_h_kgm2":0.03', '"j_h_kgm2":NaN')
    with path.open("a") as fh:
        fh.write("not json\n" + json.dumps(other) + "\n" + json.dumps(bad_version) + "\n" + nan_value)
    h = store.history("P0005")
    assert len(h) == 1 and store.skipped_lines == 4


def test_append_only_survives_kill_during_writes(tmp_path: Path) -> None:
    """A writer killed mid-stream leaves a file whose complete lines all parse."""
    code = (
        "import sys; from hil.patients.store import PatientStore\n"
        "s = PatientStore(sys.argv[1])\n"
        "for i in range(100000):\n"
        "    s.record_session('P0007', j_h_kgm2=0.03, g_h_nm=2.6, var_j_h=0, var_g_h=0,\n"
        "        started_at=1.8e9, ended_at=1.8e9 + i, session_file=None, estimator='rls')\n"
        "    if i == 20: print('go', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"go"
    finally:
        proc.kill()
        proc.wait(timeout=10)
    store = PatientStore(tmp_path)
    h = store.history("P0007")
    assert len(h) >= 21 and store.skipped_lines <= 1


def test_default_root(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert default_patient_root() == tmp_path / "rehab-hil" / "patients"
    assert default_patient_root(tmp_path / "d") == tmp_path / "d" / "patients"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert default_patient_root() == Path.home() / ".local" / "share" / "rehab-hil" / "patients"


def test_cli_list_show_json_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = PatientStore(tmp_path)
    for k in range(4):
        _rec(store, "P0008", 0.030 + 0.001 * k, 2.5 + 0.05 * k, t0=1.8e9 + 86400 * k)
    assert main(["patients", "--root", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["patients"] == ["P0008"]
    assert main(["patients", "--root", str(tmp_path)]) == 0
    assert "P0008" in capsys.readouterr().out
    png = tmp_path / "p.png"
    assert main(["patients", "P0008", "--root", str(tmp_path), "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["j_h_kgm2"] for s in out["sessions"]] == pytest.approx([0.030, 0.031, 0.032, 0.033])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert main(["patients", "P0008", "--root", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "0.0330" in text and "4 session" in text


def test_cli_unknown_and_invalid_patient(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["patients", "P0009", "--root", str(tmp_path)]) == 1
    assert "no sessions" in capsys.readouterr().out
    assert main(["patients", "John Smith", "--root", str(tmp_path)]) == 1
    assert "pseudonymous" in capsys.readouterr().err


def test_cli_root_from_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _rec(PatientStore(tmp_path / "data" / "patients"), "P0010", 0.03, 2.6)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"telemetry:\n  data_dir: {tmp_path / 'data'}\n")
    assert main(["patients", "--config", str(cfg), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["patients"] == ["P0010"]
    cfg.write_text("telemetry:\n  data_dir: 5\n")
    assert main(["patients", "--config", str(cfg)]) == 1
    assert "telemetry.data_dir" in capsys.readouterr().err


def test_progress_records_one_per_session_and_corrupt_lines_skipped(tmp_path: Path) -> None:
    from hil.patients.store import SessionProgress

    store = PatientStore(tmp_path / "p")

    def rec(started: str, reps: int, f: str = "s1.rhs") -> SessionProgress:
        return SessionProgress(
            "P0042", started, "", f, -5.0, 45.0, reps, 10, 60.0, 2.6, 0.033, "rls", 3, "AW"
        )

    store.record_progress(rec("2027-01-02T10:00:00+00:00", 4))
    store.record_progress(rec("2027-01-01T10:00:00+00:00", 8, "s0.rhs"))
    store.record_progress(rec("2027-01-02T10:00:00+00:00", 5))  # the same session's report made again
    with open(tmp_path / "p" / "progress" / "P0042.jsonl", "ab") as fh:
        fh.write(b'{"v": 1, "patient_id": "P0042", "started_at": "not a time"\n')
    prog = store.progress("P0042")
    assert [p.repetitions_done for p in prog] == [8, 5]  # oldest first, the remade one replaced
    assert prog[0].rom_range_deg == 50.0
    assert store.patients() == []  # progress records are not estimate histories
    with pytest.raises(ConfigError):
        store.record_progress(
            SessionProgress(
                "P0042",
                "2027-01-03T10:00:00+00:00",
                "",
                "x",
                None,
                None,
                0,
                0,
                150.0,
                None,
                None,
                "",
                None,
                "",
            )
        )  # 150 % support


def test_tools_read_the_deployed_services_data_dir_when_it_exists(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hil.patients.store as patients

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "home"))
    monkeypatch.setattr(patients, "DEPLOYED_DATA_DIR", tmp_path / "var-lib")
    assert patients.reader_data_dir() == tmp_path / "home" / "rehab-hil"
    (tmp_path / "var-lib" / "patients").mkdir(parents=True)
    assert patients.reader_data_dir() == tmp_path / "var-lib"
