"""``hil demo``: real processes (simulated drive + service) on udp_multicast, the JSON contract,
accuracy in lockstep, the patient option, the labelled virtual fallback and config errors."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil.config.loader import CONFIG_DIR, read_yaml
from hil.core.estimators import BEST_ESTIMATOR
from hil.service.proclife import die_with_parent

ROOT = Path(__file__).resolve().parent.parent
KEYS = {"loop", "truth", "estimates", "feedforward", "final_state", "session_file"}
LOOP_KEYS = {"rate_hz", "ticks", "missed", "wake_p50_us", "wake_p99_us", "wake_max_us"}


def demo_config(tmp_path: Path, group: str, **over: Any) -> Path:
    doc = read_yaml(CONFIG_DIR / "demo.yaml")
    doc["bus"]["channel"] = group
    doc["telemetry"] = {"data_dir": str(tmp_path / "data")}
    doc["loop"]["realtime"] = {"timer_slack_ns": 1}
    doc["drive"]["drive_heartbeat_timeout_s"] = 0.3  # loaded shared test machine
    doc["safety"]["tpdo_timeout_s"] = 0.15
    for k, v in over.items():
        doc[k] = v
    p = tmp_path / "demo.yaml"
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def run_demo(
    tmp_path: Path, *args: str, timeout_s: float = 180.0
) -> tuple[subprocess.CompletedProcess[str], Any]:
    out = tmp_path / "out.json"
    env = dict(
        __import__("os").environ,
        CAN_CONFIG=json.dumps({"port": random.randrange(20000, 60000)}),
        COLUMNS="160",
    )  # the summary table must not fold its headers (a diverged ADALINE is wide)
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "demo", "-o", str(out), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=str(ROOT),
        env=env,
    )
    data = json.loads(out.read_text()) if out.exists() else None
    return proc, data


@pytest.mark.multiprocess
@pytest.mark.slow
def test_demo_lockstep_json_contract_and_accuracy(tmp_path: Path, mcast_group: str) -> None:
    cfg = demo_config(tmp_path, mcast_group)
    proc, data = run_demo(tmp_path, "--config", str(cfg), "--lockstep", "--duration", "10")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert set(data) == KEYS
    assert set(data["loop"]) == LOOP_KEYS
    assert data["truth"] == {"j_h": 0.0325, "g_h": 2.6736}
    assert set(data["estimates"]) == {"rls", "adaline", "rls_pc", "kalman_pc", "kalman_iv"}
    for e in data["estimates"].values():
        assert set(e) == {"j_h", "g_h"}
    # the demo's regressor is measured (the state filter's ddtheta): the feed-forward's estimator
    # is consistent on it; the paper's are biased by its noise by design (docs/research/estimation.md)
    e = data["estimates"][BEST_ESTIMATOR]
    assert abs(e["j_h"] - 0.0325) / 0.0325 < 0.01, e
    assert abs(e["g_h"] - 2.6736) / 2.6736 < 0.01, e
    assert data["feedforward"]["active_s"] > 5.0 and data["feedforward"]["max_nm"] > 2.0
    assert data["final_state"] == "idle"
    assert Path(data["session_file"]).is_file()
    assert data["loop"]["ticks"] > 10000
    assert "J_H error" in proc.stdout  # the rich summary table


@pytest.mark.multiprocess
@pytest.mark.slow
def test_demo_real_time_short_run_and_patient_option(tmp_path: Path, mcast_group: str) -> None:
    cfg = demo_config(tmp_path, mcast_group)
    patient = CONFIG_DIR / "patients" / "winter-70kg-170cm.yaml"
    proc, data = run_demo(tmp_path, "--config", str(cfg), "--duration", "3", "--patient", str(patient))
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    assert set(data) == KEYS
    want = read_yaml(patient)["sim"]["patient"]
    assert data["truth"] == {"j_h": want["j_h_kgm2"], "g_h": want["g_h_nm"]}
    assert data["loop"]["ticks"] > 1000 and data["loop"]["rate_hz"] > 500
    assert "real time" in proc.stdout


def test_demo_virtual_bus_runs_in_process_and_says_so(tmp_path: Path, virtual_channel: str) -> None:
    cfg = demo_config(tmp_path, "x", bus={"interface": "virtual", "channel": virtual_channel})
    doc = read_yaml(cfg)
    doc["loop"]["mode"] = "lockstep"
    cfg.write_text(yaml.safe_dump(doc), encoding="utf-8")
    proc, data = run_demo(tmp_path, "--config", str(cfg), "--duration", "3")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "FALLBACK" in proc.stdout
    assert set(data) == KEYS | {"fallback"} and "virtual" in data["fallback"]


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--duration", "-1"], "--duration"),
        (["--config", "/nonexistent/demo.yaml"], "not found"),
        (["--patient", str(CONFIG_DIR / "demo.yaml")], "patient file"),
    ],
)
def test_demo_bad_input_fails_before_starting(tmp_path: Path, args: list[str], fragment: str) -> None:
    proc, data = run_demo(tmp_path, *args, timeout_s=60)
    assert proc.returncode == 1 and data is None
    assert fragment in proc.stderr, proc.stderr


def test_demo_needs_a_sim_section(tmp_path: Path) -> None:
    p = tmp_path / "nosim.yaml"
    p.write_text(yaml.safe_dump({"drive": {"driver": "cia402"}}), encoding="utf-8")
    proc, _ = run_demo(tmp_path, "--config", str(p), timeout_s=60)
    assert proc.returncode == 1 and "sim" in proc.stderr


@pytest.mark.socketcan
@pytest.mark.multiprocess
@pytest.mark.slow
def test_demo_over_socketcan_vcan_in_lockstep(tmp_path: Path, require_socketcan: str) -> None:
    """What CI runs inside tools/uml-vcan.sh: the vcan profile, lockstep, the same accuracy."""
    doc = read_yaml(CONFIG_DIR / "demo-vcan.yaml")
    doc["bus"]["channel"] = require_socketcan
    doc["telemetry"] = {"data_dir": str(tmp_path / "data")}
    cfg = tmp_path / "vcan.yaml"
    cfg.write_text(yaml.safe_dump(doc), encoding="utf-8")
    proc, data = run_demo(tmp_path, "--config", str(cfg), "--lockstep", "--duration", "10", timeout_s=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert set(data) == KEYS and data["final_state"] == "idle"
    e = data["estimates"][
        BEST_ESTIMATOR
    ]  # measured regressor: see test_demo_lockstep_json_contract_and_accuracy
    assert abs(e["j_h"] - 0.0325) / 0.0325 < 0.01, e
    assert abs(e["g_h"] - 2.6736) / 2.6736 < 0.01, e
    assert data["feedforward"]["active_s"] > 5.0


# -- issue 10: no orphans -------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _alive(pids: list[int]) -> list[int]:
    out = subprocess.run(
        ["ps", "-o", "pid=,stat=", "-p", ",".join(map(str, pids))], capture_output=True, text=True
    ).stdout
    return [int(line.split()[0]) for line in out.splitlines() if line.split() and "Z" not in line.split()[1]]


def _start_demo_and_wait_for_children(tmp_path: Path, group: str) -> tuple[subprocess.Popen[str], list[int]]:
    import os
    import time

    cfg = demo_config(tmp_path, group)
    env = dict(os.environ, CAN_CONFIG=json.dumps({"port": random.randrange(20000, 60000)}))
    demo = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "demo", "--config", str(cfg), "--duration", "120"],
        cwd=str(ROOT),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=die_with_parent(),
    )
    deadline = time.monotonic() + 60
    kids: list[int] = []
    while time.monotonic() < deadline and demo.poll() is None:
        kids = _children(demo.pid)
        if len(kids) >= 2:  # the simulated drive, then the service
            break
        time.sleep(0.2)
    assert len(kids) >= 2, (
        f"demo did not start its processes: {demo.stderr.read() if demo.poll() is not None else ''}"
    )
    time.sleep(1.5)  # the service is up and holding the bus
    return demo, kids


def _wait_gone(pids: list[int], timeout_s: float = 30.0) -> list[int]:
    import time

    deadline = time.monotonic() + timeout_s
    left = _alive(pids)
    while left and time.monotonic() < deadline:
        time.sleep(0.2)
        left = _alive(pids)
    return left


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP", "SIGKILL"])
def test_demo_leaves_no_orphans(tmp_path: Path, mcast_group: str, sig: str) -> None:
    """SIGTERM to ``hil demo`` left the simulated drive and the service running with PPID 1."""
    import os
    import signal

    demo, kids = _start_demo_and_wait_for_children(tmp_path, mcast_group)
    try:
        os.kill(demo.pid, getattr(signal, sig))
        demo.wait(40)
        left = _wait_gone(kids)
        assert not left, (
            f"orphans after {sig}: "
            + subprocess.run(
                ["ps", "-o", "pid,ppid,args", "-p", ",".join(map(str, left))], capture_output=True, text=True
            ).stdout
        )
        if sig != "SIGKILL":
            assert demo.returncode == 128 + getattr(signal, sig), demo.stderr.read()[-2000:]
    finally:
        for p in _alive(kids):
            os.kill(p, signal.SIGKILL)
        if demo.poll() is None:
            demo.kill()
            demo.wait(5)
        demo.stderr.close()
