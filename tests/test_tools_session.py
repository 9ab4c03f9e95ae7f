"""tools/replay_session.py and tools/plot_session.py on real session files (incl. after kill -9)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.service.telemetry import read_session

REPO = Path(__file__).resolve().parent.parent
REPLAY = REPO / "tools" / "replay_session.py"
PLOT = REPO / "tools" / "plot_session.py"
BIAS = REPO / "tools" / "session_bias.py"

# The same recording code runs in-process and in the child that gets kill -9'ed. It writes records
# exactly as the service does (the record of docs/design.md, est_update, estimator columns, reset events).
RECORDER = r"""
import math, random, sys, time
from hil.core.estimators import make_estimator
from hil.service.telemetry import RecordLayout, SessionWriter, TelemetryRing, default_fields

def record(path, n_ticks, lam=0.9998, forever=False, seed=1, chunk_records=250):
    dt, g_rec = 0.001, 200.0
    names = ["rls", "rls_pc", "adaline"]
    params = {"rls": {"lam": lam, "delta": 1e5}, "rls_pc": {}, "adaline": {}}
    j0, g0 = 0.01, 1.0
    ests = [make_estimator(n, dt_s=dt, g_rec_rad_s=g_rec, **params[n]) for n in names]
    for e in ests:
        e.reset(j0, g0)
    lay = RecordLayout(default_fields(names))
    ring = TelemetryRing(lay, capacity=1 << 15)
    meta = {"dt_s": dt, "g_rec_rad_s": g_rec,
            "estimators": [{"name": n, "params": {"lam": 0.9998, "delta": 1e5} if n == "rls" else {},
                            "j_h0_kgm2": j0, "g_h0_nm": g0} for n in names],
            "truth": {"j_h_kgm2": 0.0325, "g_h_nm": 2.6736},
            "state_codes": {"IDLE": 0, "HOLDING": 2, "EXERCISING": 3}}
    w = SessionWriter(path, ring, metadata=meta, chunk_records=chunk_records, chunk_period_s=0.05).start()
    ix = {n: lay.index(n) for n in lay.names}
    cols = [(lay.index(f"{n}.j_h_kgm2"), lay.index(f"{n}.g_h_nm"), lay.index(f"{n}.var_j_h"),
             lay.index(f"{n}.var_g_h")) for n in names]
    rnd = random.Random(seed)
    k = 0
    print("ready", flush=True)
    while forever or k < n_ticks:
        t = k * dt
        w_ = 2 * math.pi / 4.0
        theta = 0.6 * math.sin(w_ * t)
        dd = -0.6 * w_ * w_ * math.sin(w_ * t)
        c = math.cos(theta)
        y = 0.0325 * dd + 2.6736 * c + rnd.gauss(0.0, 0.01)
        upd = k >= 100
        if k == 1500:
            for e in ests:
                e.reset(0.02, 2.0)
                w.log_event({"kind": "estimator_reset", "name": e.name, "j_h0_kgm2": 0.02, "g_h0_nm": 2.0})
        if k == 1700:
            dd = float("nan")  # a rejected sample is replayed as rejected too
        if upd:
            for e in ests:
                e.update(dd, c, y)
        row = ring.claim()
        row[ix["t_s"]] = t; row[ix["tick"]] = k; row[ix["theta_rad"]] = theta
        row[ix["theta_ref_rad"]] = theta + 0.001; row[ix["ddtheta_rad_s2"]] = dd; row[ix["cos_theta"]] = c
        row[ix["y_nm"]] = y; row[ix["est_update"]] = 1.0 if upd else 0.0
        row[ix["ff_nm"]] = 0.5 * c; row[ix["ff_active"]] = 1.0 if k > 2000 else 0.0
        row[ix["support_level"]] = 0.5; row[ix["state_code"]] = 3.0 if k > 500 else 2.0
        row[ix["wake_us"]] = 5.0 + (k % 7); row[ix["cost_us"]] = 40.0
        for e, (a, b, p, q) in zip(ests, cols):
            row[a] = e.j_h_kgm2; row[b] = e.g_h_nm; row[p] = e.var_j_h; row[q] = e.var_g_h
        ring.commit()
        k += 1
        if forever and k % 50 == 0:
            time.sleep(0.002)
    w.close()

if __name__ == "__main__":
    record(sys.argv[1], 0, forever=True)
"""


def _run(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


def _record(path: Path, n: int, **kw) -> None:
    ns: dict = {}
    exec(compile(RECORDER, "recorder", "exec"), ns)
    ns["record"](str(path), n, **kw)


@pytest.fixture(scope="module")
def session_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("sess") / "run.session"
    _record(p, 4000)
    return p


def test_replay_reproduces_recorded_estimates_bit_for_bit(session_file: Path):
    res = _run(REPLAY, session_file, "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    assert rep["records"] == 4000 and rep["updates"] == 3900 and rep["closed_cleanly"]
    assert rep["match"] is True
    for name in ("rls", "rls_pc", "adaline"):
        e = rep["estimators"][name]
        assert e["compared"] and e["identical"], e
        assert e["max_abs_diff"] == {"j_h_kgm2": 0.0, "g_h_nm": 0.0, "var_j_h": 0.0, "var_g_h": 0.0}
        assert e["j_h_kgm2"] == e["recorded_final"]["j_h_kgm2"]
    assert rep["estimators"]["rls"]["n_rejected"] == 1  # the NaN sample, rejected again


def test_replay_detects_different_settings(tmp_path: Path):
    p = tmp_path / "other.session"
    _record(p, 2500, lam=0.999)  # the header claims lam=0.9998: the recording does not match it
    res = _run(REPLAY, p, "--json")
    assert res.returncode == 1, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    assert rep["match"] is False
    assert rep["estimators"]["rls"]["identical"] is False
    assert rep["estimators"]["rls"]["first_mismatch"]["record"] >= 100
    assert rep["estimators"]["rls_pc"]["identical"] is True


def test_replay_other_estimators_and_table_output(session_file: Path):
    res = _run(REPLAY, session_file, "--estimators", "rls,kalman_pc", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert set(rep["estimators"]) == {"rls", "kalman_pc"}
    assert rep["estimators"]["kalman_pc"]["compared"] is False
    assert rep["estimators"]["kalman_pc"]["n_updates"] > 0
    res = _run(REPLAY, session_file)
    assert res.returncode == 0 and "identical" in res.stdout


def test_replay_errors(tmp_path: Path, session_file: Path):
    res = _run(REPLAY, tmp_path / "missing.session")
    assert res.returncode == 2 and "no such file" in res.stderr
    bad = tmp_path / "bad.session"
    bad.write_bytes(b"garbage" * 10)
    res = _run(REPLAY, bad)
    assert res.returncode == 2 and "not a rehab-hil session" in res.stderr
    res = _run(REPLAY, session_file, "--estimators", "nope")
    assert res.returncode == 2 and "unknown estimator" in res.stderr


def test_replay_of_a_torn_file_covers_the_valid_prefix(tmp_path: Path, session_file: Path):
    data = session_file.read_bytes()
    torn = tmp_path / "torn.session"
    torn.write_bytes(data[: len(data) * 2 // 3])
    s = read_session(torn)
    assert s.torn_tail and 0 < len(s.records) < 4000
    res = _run(REPLAY, torn, "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    assert rep["torn_tail"] and rep["match"] and rep["records"] == len(s.records)


@pytest.mark.multiprocess
def test_session_survives_kill_minus_9_and_replays_to_the_same_estimates(tmp_path: Path):
    p = tmp_path / "killed.session"
    script = tmp_path / "recorder.py"
    script.write_text(RECORDER)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, str(script), str(p)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            # 2700 records: well past the reset (1500) and the NaN (1700), whatever the format's size
            if p.exists() and len(read_session(p).records) > 2700:
                break
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    s = read_session(p)
    assert s.end is None and len(s.records) > 1700
    res = _run(REPLAY, p, "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    assert rep["match"] is True and not rep["closed_cleanly"]
    assert all(e["identical"] for e in rep["estimators"].values())


def test_plot_session_writes_pngs(tmp_path: Path, session_file: Path):
    out = tmp_path / "plots"
    res = _run(PLOT, session_file, "--out", out, "--json", timeout=180)
    assert res.returncode == 0, res.stderr
    files = [Path(f) for f in json.loads(res.stdout)["files"]]
    assert {f.name for f in files} == {
        "angle.png",
        "estimates.png",
        "feedforward.png",
        "state.png",
        "loop.png",
    }
    for f in files:
        data = f.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_plot_session_errors(tmp_path: Path):
    res = _run(PLOT, tmp_path / "missing.session", "--out", tmp_path / "o")
    assert res.returncode == 2 and "no such file" in res.stderr


def test_session_bias_fits_the_recorded_regression_to_its_truth(session_file: Path, tmp_path: Path):
    res = _run(BIAS, "--session", session_file, "--truth-j", "0.0325", "--truth-g", "2.6736")
    assert res.returncode == 0, res.stderr
    (rep,) = json.loads(res.stdout)
    assert rep["estimator_samples"] == 3899  # 3900 updates, one of them the rejected NaN sample
    assert abs(rep["batch_fit"]["j_h_err_pct"]) < 0.5 and abs(rep["batch_fit"]["g_h_err_pct"]) < 0.1
    assert rep["grid_jumps"] == 0 and rep["updates_within_25_ticks_after_a_grid_jump"] == 0
    # a wrong truth shows as a bias of the size it is wrong by
    res = _run(BIAS, "--session", session_file, "--truth-j", "0.0650", "--truth-g", "2.6736")
    assert json.loads(res.stdout)[0]["batch_fit"]["j_h_err_pct"] == pytest.approx(-50.0, abs=0.5)
    bad = _run(BIAS, tmp_path / "missing.json")
    assert bad.returncode == 2 and "missing.json" in bad.stderr


def test_bench_session_size_prints_before_and_after(session_file: Path):
    res = _run(REPO / "tools" / "bench_session_size.py", session_file, "--no-fsync", "--chunk-records", "250")
    assert res.returncode == 0, res.stderr
    (rep,) = json.loads(res.stdout)["sessions"]
    assert rep["records"] == 4000 and rep["rate_hz"] == 1000.0
    v1, v2 = rep["v1"], rep["v2"]
    assert v1["format_version"] == 1 and v2["format_version"] == 2 and v1["chunks"] == v2["chunks"] == 16
    assert v1["bytes_per_record"] == pytest.approx(
        33 * 8 + 33 * 16 / 4000, abs=0.1
    )  # 33 float64, chunk framing, events
    assert v2["bytes_per_record"] < 0.75 * v1["bytes_per_record"]
    assert v1["bytes_per_hour"] > 3600 * 1000 * 256
    assert rep["float64_fields_identical"] is True and rep["float32_fields"] == 14
    for fmt in (v1, v2):
        assert (
            fmt["chunk_total_ms"]["median"] >= 0
            and fmt["chunk_total_ms"]["p99"] >= fmt["chunk_total_ms"]["median"]
        )
    bad = _run(REPO / "tools" / "bench_session_size.py", REPO / "nope.rhs")
    assert bad.returncode == 2 and "no such file" in bad.stderr


def _plot_module():
    from rigs import load_tool

    return load_tool("plot_session")


def test_plot_session_uses_the_header_truth_titles_and_the_applied_feedforward(tmp_path: Path):
    from hil.service.telemetry import Field, RecordLayout, SessionWriter, TelemetryRing

    lay = RecordLayout(
        tuple(
            Field(n, "1")
            for n in (
                "t_s",
                "theta_rad",
                "cos_theta",
                "ff_nm",
                "ff_active",
                "rls.j_h_kgm2",
                "rls.g_h_nm",
                "wake_us",
                "cost_us",
            )
        )
    )
    ring = TelemetryRing(lay, 1024)
    meta = {
        "dt_s": 0.001,
        "robot_nominal": {"g_r_nm": 0.981},
        "config": {"sim": {"patient": {"j_h_kgm2": 0.05, "g_h_nm": 3.0, "label": "test arm"}}},
    }
    p = tmp_path / "session-20261218T010203.000000Z-1.rhs"
    w = SessionWriter(
        p,
        ring,
        metadata=meta,
        chunk_records=100,
        chunk_period_s=100.0,
        fsync=False,
        created_at="2026-12-18T01:02:03.000+00:00",
    )
    w.log_event({"kind": "session_start", "patient_id": "P0042"})
    for k in range(600):
        th = 0.3 * math.sin(k * 0.01)
        active = k >= 300
        row = ring.claim()
        row[0], row[1], row[2] = k * 0.001, th, math.cos(th)
        row[3] = 0.981 * math.cos(th) + (
            2.5 * math.cos(th) if active else 0.0
        )  # the robot's part is always on
        row[4] = 1.0 if active else 0.0
        row[5], row[6], row[7], row[8] = 0.04, 2.9, float(k % 5), 200.0
        ring.commit()
    w.close()
    mod = _plot_module()
    s = read_session(p)
    # the simulated patient in the header's config is the truth (no --truth-* needed)
    assert mod._truth(s, None, None) == (0.05, 3.0, "simulated truth")
    assert mod._truth(s, 0.1, None) == (0.1, 3.0, "truth")
    title = mod.session_title(s)
    assert title == "session 2026-12-18 01:02 UTC, patient P0042" and p.name not in title
    robot, human = mod.feedforward_parts(s)
    assert np.all(human[:300] == 0.0) and np.all(human[300:] > 2.0)  # "on" where the human part is applied
    np.testing.assert_allclose(robot, 0.981 * s.records["cos_theta"], atol=1e-6)
    files = mod.plot_session(s, tmp_path / "plots")
    assert {f.name for f in files} == {
        "estimates.png",
        "feedforward.png",
        "loop.png",
    }  # no theta_ref: no angle.png
    assert mod.LABELS["wake_us"] == "wake-up latency (µs)"
