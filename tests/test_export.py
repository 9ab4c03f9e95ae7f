"""hil export: Parquet, CSV and MCAP read back with pyarrow, duckdb and the mcap reader equal
read_session's values; a clinic's hive-partitioned dataset queried with duckdb; torn and bad
files."""

from __future__ import annotations

import datetime as dt
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.errors import NotAvailableError
from hil.service.export import (
    UNASSIGNED,
    patient_segments,
    session_start_ns,
    session_truth,
    strict_json,
    to_pandas,
)
from hil.service.telemetry import RecordLayout, SessionWriter, TelemetryRing, default_fields, read_session

REPO = Path(__file__).resolve().parent.parent
DATA_PAGE = REPO / "docs" / "research" / "data.md"  # the research engineer's Session data page
STATE_CODES = {"idle": 0, "enabling": 1, "holding": 2, "exercising": 3, "stopping": 4, "fault": 5, "estop": 6}


def record(
    path: Path,
    n: int,
    *,
    created_at: str | None = None,
    patients: list[tuple[int, int, str]] = (),
    amplitude_rad: float = 0.5,
    seed: int = 0,
    close: bool = True,
) -> Path:
    """A session as the service writes one: every field, transitions, patient segments
    (start record, end record, patient id), NaN and inf where the service has them."""
    names = ["rls", "kalman_pc"]
    lay = RecordLayout(default_fields(names))
    ring = TelemetryRing(lay, capacity=n + 10)
    meta = {
        "dt_s": 0.001,
        "g_rec_rad_s": 200.0,
        "patient_id": None,
        "state_codes": STATE_CODES,
        "estimators": [{"name": e, "params": {}, "j_h0_kgm2": 0.065, "g_h0_nm": 2.557} for e in names],
        "config": {"sim": {"patient": {"j_h_kgm2": 0.0325, "g_h_nm": 2.6736, "label": "paper"}}},
    }
    w = SessionWriter(
        path, ring, metadata=meta, chunk_records=250, chunk_period_s=100.0, fsync=False, created_at=created_at
    )
    rnd = np.random.default_rng(seed)
    starts = {a: pid for a, _b, pid in patients}
    ends = {b for _a, b, _pid in patients}
    for k in range(n):
        t = (k + 1) * 0.001
        if k in starts:
            w.log_event({"kind": "session_start", "patient_id": starts[k], "seeded": False})
        if k in ends:
            w.log_event({"kind": "session_end", "patient_id": "x", "recorded": True})
        if k == 100:
            w.log_event(
                {
                    "type": "event",
                    "kind": "transition",
                    "from": "holding",
                    "to": "exercising",
                    "reason": "exercise started",
                    "t_s": t,
                }
            )
        row = ring.claim()
        for i in range(lay.n):
            row[i] = float(rnd.normal())
        exercising = k >= 100
        row[lay.index("t_s")] = t
        row[lay.index("tick")] = float(k)
        row[lay.index("theta_rad")] = amplitude_rad * math.sin(2 * math.pi * t / 0.5) if exercising else -0.7
        row[lay.index("state_code")] = 3.0 if exercising else 2.0
        row[lay.index("est_update")] = 1.0 if exercising else 0.0
        row[lay.index("ff_active")] = 1.0 if k > 200 else 0.0
        if k % 97 == 0:
            row[lay.index("rls.var_j_h")] = math.inf
            row[lay.index("y_nm")] = math.nan
        ring.commit()
    if close:
        w.close()
    else:  # as after a crash: what was written stays, no end chunk
        w._flush_all()
        import os

        os.close(w._fd)
        w._fd = None
        w._closed = True
    return path


def hil(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("export")
    return record(d / "s1.rhs", 3000, patients=[(50, 2500, "P0042")])


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values (NaN equal to NaN), in a's dtype."""
    a = np.asarray(a)
    b = np.asarray(b, dtype=a.dtype)
    return bool(np.array_equal(a, b, equal_nan=True))


# ------------------------------------------------------------------------------------ parquet


def test_parquet_round_trip_with_pyarrow(session: Path, tmp_path: Path):
    import pyarrow.parquet as pq

    res = hil("export", session, "--to", "parquet", "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    out = Path(res.stdout.strip())
    assert out == tmp_path / "s1.parquet"
    s = read_session(session)
    t = pq.read_table(out)
    assert t.num_rows == len(s.records) == 3000
    for f in s.header.fields:
        col = t.column(f.name).to_numpy()
        assert col.dtype == s.records.dtype[f.name], f.name
        assert col.tobytes() == s.records[f.name].tobytes(), f.name  # bit for bit, NaN and inf included
        meta = t.schema.field(f.name).metadata
        assert meta[b"unit"].decode() == f.unit and meta[b"stored_dtype"].decode() == f.dtype
    md = t.schema.metadata
    assert json.loads(md[b"rehab_hil.header"]) == strict_json(s.header.raw)
    assert json.loads(md[b"rehab_hil.header"])["metadata"]["state_codes"] == STATE_CODES
    assert json.loads(md[b"rehab_hil.events"]) == strict_json(s.events)
    assert json.loads(md[b"rehab_hil.end"])["records"] == 3000
    assert json.loads(md[b"rehab_hil.source"])["torn_tail"] is False
    states = t.column("state").to_pylist()
    assert states[99] == "holding" and states[100] == "exercising"
    start = session_start_ns(s)
    times = t.column("time").cast("int64").to_numpy()
    assert times[0] == start + 1_000_000 and times[-1] == start + 3_000_000_000


def test_parquet_reads_in_duckdb_with_the_same_values(session: Path, tmp_path: Path):
    duckdb = pytest.importorskip("duckdb")
    assert hil("export", session, "--to", "parquet", "--out", tmp_path).returncode == 0
    s = read_session(session)
    con = duckdb.connect()
    rows = con.execute(
        f"SELECT tick, theta_rad, \"rls.j_h_kgm2\", y_nm FROM read_parquet('{tmp_path}/s1.parquet') "
        "ORDER BY tick"
    ).fetchnumpy()
    assert _same(rows["tick"], s.records["tick"])
    assert _same(rows["theta_rad"], s.records["theta_rad"])
    assert _same(rows["rls.j_h_kgm2"], s.records["rls.j_h_kgm2"])
    assert np.isnan(rows["y_nm"][0]) and _same(rows["y_nm"], s.records["y_nm"])


# ------------------------------------------------------------------------------------ csv


def test_csv_round_trip_and_sidecar(session: Path, tmp_path: Path):
    import pyarrow as pa
    import pyarrow.csv as pcsv

    res = hil("export", session, "--to", "csv", "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    s = read_session(session)
    types = {f.name: (pa.float32() if f.dtype == "<f4" else pa.float64()) for f in s.header.fields}
    t = pcsv.read_csv(tmp_path / "s1.csv", convert_options=pcsv.ConvertOptions(column_types=types))
    assert t.num_rows == 3000
    for f in s.header.fields:
        assert _same(s.records[f.name], t.column(f.name).to_numpy(zero_copy_only=False)), f.name
    assert t.column("state").to_pylist()[100] == "exercising"
    side = json.loads((tmp_path / "s1.json").read_text())
    assert side["header"]["metadata"]["dt_s"] == 0.001
    assert side["units"]["theta_rad"] == "rad" and side["units"]["rls.j_h_kgm2"] == "kg m^2"
    assert side["events"] == strict_json(s.events) and side["events"][0]["kind"] == "session_start"
    assert side["end"]["records"] == 3000 and side["source"]["closed_cleanly"] is True


# ------------------------------------------------------------------------------------ mcap


def test_mcap_round_trip_with_the_mcap_reader(session: Path, tmp_path: Path):
    from mcap.reader import make_reader

    res = hil("export", session, "--to", "mcap", "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    s = read_session(session)
    r = s.records
    start = session_start_ns(s)
    got: dict[str, list] = {}
    with open(tmp_path / "s1.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/state", "/estimates", "/command", "/loop", "/events"}
        for c in topics.values():
            assert c.message_encoding == "json"
            sch = summary.schemas[c.schema_id]
            assert sch.encoding == "jsonschema" and json.loads(sch.data)["type"] == "object"
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((msg.log_time, json.loads(msg.data)))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["rehab-hil.header"]["json"]) == strict_json(s.header.raw)
    assert meta["rehab-hil.source"]["torn_tail"] == "False"
    for topic in ("/state", "/estimates", "/command", "/loop"):
        assert len(got[topic]) == 3000, topic
        times = np.array([lt for lt, _ in got[topic]])
        assert np.array_equal(times, start + np.round(r["t_s"] * 1e9).astype(np.int64)), topic
    state = [m for _, m in got["/state"]]
    est = [m for _, m in got["/estimates"]]

    def col(msgs: list, key: str) -> np.ndarray:
        return np.array([np.nan if m[key] is None else m[key] for m in msgs], dtype=np.float64)

    for name in ("theta_rad", "tick", "state_code", "dtheta_rad_s"):
        assert _same(r[name], col(state, name)), name  # float32 fields: the float64 of the same value
    assert _same(r["y_nm"], col(est, "y_nm")) and est[0]["y_nm"] is None  # NaN -> null
    for e in ("rls", "kalman_pc"):
        for q in ("j_h_kgm2", "g_h_nm", "var_j_h", "var_g_h"):
            v = np.array([np.inf if m["estimates"][e][q] is None else m["estimates"][e][q] for m in est])
            assert _same(r[f"{e}.{q}"], v), (e, q)  # inf -> null
    assert state[100]["state"] == "exercising" and state[0]["state"] == "holding"
    assert _same(r["ff_active"], col([m for _, m in got["/command"]], "ff_active"))
    assert _same(r["wake_us"], col([m for _, m in got["/loop"]], "wake_us"))
    evs = [m for _, m in got["/events"]]
    assert [e["kind"] for e in evs] == [e["kind"] for e in s.events]
    tr = next(lt for lt, m in got["/events"] if m["kind"] == "transition")
    assert tr == start + round(0.101 * 1e9)


# ------------------------------------------------------------------------------------ dataset


def _readme_query() -> str:
    text = DATA_PAGE.read_text(encoding="utf-8")
    m = re.search(r"<!-- rom-query -->\s*```sql\n(.*?)```", text, re.S)
    assert m, "docs/research/data.md must hold the ROM query after <!-- rom-query -->"
    return m.group(1)


def test_a_clinic_dataset_answers_the_readme_query_in_duckdb(tmp_path: Path):
    duckdb = pytest.importorskip("duckdb")
    src = tmp_path / "sessions"
    src.mkdir()
    # two patients over two weeks; a session with records before and after its patient segment
    record(
        src / "a.rhs",
        2000,
        created_at="2026-11-30T09:00:00.000+00:00",
        patients=[(0, 2000, "P0001")],
        amplitude_rad=0.40,
        seed=1,
    )
    record(
        src / "b.rhs",
        2000,
        created_at="2026-12-02T09:00:00.000+00:00",
        patients=[(0, 2000, "P0001")],
        amplitude_rad=0.50,
        seed=2,
    )
    record(
        src / "c.rhs",
        2000,
        created_at="2026-12-09T23:59:59.850+00:00",
        patients=[(300, 1800, "P0001")],
        amplitude_rad=0.60,
        seed=3,
    )
    record(
        src / "d.rhs",
        2000,
        created_at="2026-12-08T10:00:00.000+00:00",
        patients=[(0, 2000, "site2-007")],
        amplitude_rad=0.30,
        seed=4,
    )
    out = tmp_path / "dataset"
    res = hil("export", "--dataset", out, src)
    assert res.returncode == 0, res.stderr
    files = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.parquet"))
    # c.rhs starts at 23:59:59.85: its patient segment (from record 300, t_s 0.301) starts the next day
    assert files == [
        "patient=P0001/date=2026-11-30/a-0.parquet",
        "patient=P0001/date=2026-12-02/b-0.parquet",
        "patient=P0001/date=2026-12-10/c-1.parquet",
        "patient=site2-007/date=2026-12-08/d-0.parquet",
        f"patient={UNASSIGNED}/date=2026-12-09/c-0.parquet",
        f"patient={UNASSIGNED}/date=2026-12-10/c-2.parquet",
    ]
    # what the documented query should give, from read_session alone
    expected: dict[tuple[str, dt.date], list[float]] = {}
    for name in ("a", "b", "c", "d"):
        s = read_session(src / f"{name}.rhs")
        for seg in patient_segments(s):
            if seg.patient == UNASSIGNED:
                continue
            r = s.records[seg.start : seg.stop]
            th = r["theta_rad"][r["state_code"] == 3]
            day = dt.datetime.fromtimestamp((session_start_ns(s) + r["t_s"][0] * 1e9) / 1e9, dt.UTC).date()
            week = day - dt.timedelta(days=day.weekday())
            expected.setdefault((seg.patient, week), []).append(float(th.max()) - float(th.min()))
    sql = _readme_query().replace("DATASET", str(out))
    rows = duckdb.connect().execute(sql).fetchall()
    assert [(p, w) for p, w, *_ in rows] == sorted(expected)
    for patient, week, sessions, mean_rom, best_rom in rows:
        roms = expected[(patient, week)]
        assert sessions == len(roms)
        assert mean_rom == pytest.approx(np.mean(roms), abs=1e-4)
        assert best_rom == pytest.approx(max(roms), abs=1e-4)
    assert rows[0][3] == pytest.approx((0.80 + 1.00) / 2, abs=2e-3)  # P0001, week of 30 Nov: 2 x amplitude
    # re-exporting replaces a session's own files, it adds none
    assert hil("export", "--dataset", out, src / "a.rhs").returncode == 0
    assert len(list(out.rglob("*.parquet"))) == 6


def test_patient_segments_follow_the_session_events(tmp_path: Path):
    s = read_session(record(tmp_path / "seg.rhs", 1000, patients=[(100, 400, "P0007"), (600, 900, "P0008")]))
    assert [(g.patient, g.start, g.stop) for g in patient_segments(s)] == [
        (UNASSIGNED, 0, 100),
        ("P0007", 100, 400),
        (UNASSIGNED, 400, 600),
        ("P0008", 600, 900),
        (UNASSIGNED, 900, 1000),
    ]
    s = read_session(record(tmp_path / "none.rhs", 10))
    assert [(g.patient, g.start, g.stop) for g in patient_segments(s)] == [(UNASSIGNED, 0, 10)]


# ------------------------------------------------------------------------------------ damaged input


def test_a_torn_session_exports_what_is_readable_and_says_so(session: Path, tmp_path: Path):
    import pyarrow.parquet as pq

    data = session.read_bytes()
    torn = tmp_path / "torn.rhs"
    torn.write_bytes(data[: len(data) * 2 // 3])
    s = read_session(torn)
    assert s.torn_tail and 0 < len(s.records) < 3000
    res = hil("export", torn, "--to", "parquet")
    assert res.returncode == 0, res.stderr
    assert "torn tail" in res.stderr and f"{len(s.records)} records" in res.stderr
    t = pq.read_table(tmp_path / "torn.parquet")
    assert t.num_rows == len(s.records)
    assert json.loads(t.schema.metadata[b"rehab_hil.source"])["torn_tail"] is True
    crashed = record(tmp_path / "crashed.rhs", 600, close=False)
    res = hil("export", crashed, "--to", "csv")
    assert res.returncode == 0 and "no end chunk" in res.stderr and "600 records" in res.stderr


def test_missing_and_corrupt_sessions_give_clear_errors(session: Path, tmp_path: Path):
    res = hil("export", tmp_path / "absent.rhs", "--to", "parquet")
    assert res.returncode == 1 and "absent.rhs: no such file" in res.stderr
    bad = tmp_path / "bad.rhs"
    bad.write_bytes(b"RHILSESS" + b"\x00" * 40)
    res = hil("export", bad, session, "--to", "parquet", "--out", tmp_path)
    assert res.returncode == 1 and "bad.rhs" in res.stderr
    assert (tmp_path / "s1.parquet").exists()  # the good one is exported all the same
    res = hil("export", session)
    assert res.returncode == 1 and "exactly one of --to" in res.stderr
    res = hil("export", "--dataset", tmp_path / "ds", tmp_path / "empty-dir-that-is-not-there")
    assert res.returncode == 1 and "no such file or directory" in res.stderr


def test_truth_and_pandas_helpers(session: Path):
    s = read_session(session)
    assert session_truth(s) == {
        "j_h_kgm2": 0.0325,
        "g_h_nm": 2.6736,
        "source": "config sim.patient",
        "label": "paper",
    }
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(NotAvailableError, match="pip install pandas"):
            to_pandas(s)
    else:
        df = to_pandas(s)
        assert len(df) == 3000 and df.attrs["units"]["theta_rad"] == "rad"
        assert _same(df["rls.j_h_kgm2"].to_numpy(), s.records["rls.j_h_kgm2"])


def test_an_old_format_session_exports_too(tmp_path: Path):
    import pyarrow.parquet as pq

    old = REPO / "tests" / "data" / "session-v1.rhs"  # written by the format-1 writer
    res = hil("export", old, "--to", "parquet", "--out", tmp_path)
    assert res.returncode == 0, res.stderr
    s = read_session(old)
    t = pq.read_table(tmp_path / "session-v1.parquet")
    assert json.loads(t.schema.metadata[b"rehab_hil.source"])["format_version"] == 1
    for f in s.header.fields:
        assert t.column(f.name).to_numpy().tobytes() == s.records[f.name].tobytes(), f.name
    res = hil("export", "--dataset", tmp_path / "ds", old)
    assert res.returncode == 0 and "patient=P0001" in res.stdout  # metadata.patient_id, no session events
