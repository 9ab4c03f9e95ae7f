"""End to end: ``hil run`` and ``hil sim-drive`` as separate processes on udp_multicast.

Each test gets its own multicast group AND its own UDP port (python-can binds every
udp_multicast socket to one port and Linux delivers every joined group to every socket on it,
so a group alone does not isolate tests that run at the same time).
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil.config.loader import CONFIG_DIR, read_yaml
from hil.service.proclife import die_with_parent

pytestmark = [pytest.mark.multiprocess, pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent
TRUTH_G = 2.6736
SW_OPERATION_ENABLED = 0x0027
SW_QUICK_STOP_ACTIVE = 0x0007


@pytest.fixture
def port_env(monkeypatch: pytest.MonkeyPatch) -> int:
    port = random.randrange(20000, 60000)
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"port": port}))
    return port


def write_config(tmp_path: Path, group: str, *, lockstep: bool = False, **sections: dict[str, Any]) -> Path:
    doc = read_yaml(CONFIG_DIR / "demo.yaml")
    doc["bus"]["channel"] = group
    doc["telemetry"] = {"data_dir": str(tmp_path / "data")}
    doc["loop"]["realtime"] = {"timer_slack_ns": 1}  # no SCHED_FIFO in the test suite
    doc["loop"]["mode"] = "lockstep" if lockstep else "realtime"
    doc["sim"]["lockstep"] = lockstep
    # A shared 2-core machine under test load stalls processes for tens of ms: wider margins
    # than the demo's (0.1 s) so that only the faults a test provokes end a run.
    doc["drive"]["drive_heartbeat_timeout_s"] = 0.3
    doc["safety"]["tpdo_timeout_s"] = 0.15
    for k, v in sections.items():
        doc[k] = {**(doc.get(k) or {}), **v}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


class Service:
    """A ``hil run`` process and a control client connected to it."""

    def __init__(self, cfg: Path, tmp_path: Path, *extra: str) -> None:
        self.sock = str(tmp_path / "ctl.sock")
        self.json = tmp_path / "summary.json"
        self.err_path = tmp_path / "service.stderr"
        self._err = open(self.err_path, "w", encoding="utf-8")  # noqa: SIM115 - the service's stderr, closed in stop()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "run",
                "--config",
                str(cfg),
                "--socket",
                self.sock,
                "-o",
                str(self.json),
                *extra,
            ],
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            stdin=subprocess.DEVNULL,
            cwd=str(ROOT),
            preexec_fn=die_with_parent(),
        )
        self.client: Any = None

    def connect(self, timeout_s: float = 20.0) -> Any:
        from hil.service.control import ControlClient

        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"service exited {self.proc.returncode}: {self.stderr()}")
            try:
                self.client = ControlClient(self.sock, timeout_s=5.0).connect()
                return self.client
            except Exception:  # not up yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def status(self) -> dict[str, Any]:
        reply = self.client.request("get_status")
        assert reply["ok"], reply
        return reply["data"]

    def wait_state(self, state: str, timeout_s: float = 20.0, min_t_s: float = 0.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if st["state"] == state and st["t_s"] >= min_t_s:
                return st
            assert time.monotonic() < deadline, f"state {st['state']} ({st['state_reason']}), wanted {state}"
            time.sleep(0.1)

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text(errors="replace")[-3000:]

    def stop(self) -> int:
        if self.client is not None:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001
                pass
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._err.close()
        return self.proc.returncode


@pytest.fixture
def services() -> Iterator[list[Service]]:
    started: list[Service] = []
    yield started
    for s in started:
        s.stop()


def real32(raw: bytes) -> float:
    return struct.unpack("<f", raw[:4])[0]


def test_killing_the_service_mid_exercise_lets_the_drive_stop_the_motor(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(tmp_path, mcast_group)
    sim = sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=False)
    svc = Service(cfg, tmp_path)
    services.append(svc)
    svc.connect()
    svc.wait_state("exercising", min_t_s=2.0)
    assert sim.sdo_u(0x6041, 0) & 0x006F == SW_OPERATION_ENABLED
    os.kill(svc.proc.pid, signal.SIGKILL)
    svc.proc.wait(10)
    # the drive's consumer heartbeat (0.1 s) runs the 0x6007 reaction: quick stop, then hold
    deadline = time.monotonic() + 5.0
    while True:
        sw = sim.sdo_u(0x6041, 0)
        v = abs(real32(sim.sdo_upload(0x5F02, 2)))
        if sw & 0x006F == SW_QUICK_STOP_ACTIVE and v < 0.02:
            break
        assert time.monotonic() < deadline, f"drive still moving: statusword 0x{sw:04X}, |v| {v:.3f} rad/s"
        time.sleep(0.1)
    th1 = real32(sim.sdo_upload(0x5F02, 1))
    time.sleep(0.5)
    th2 = real32(sim.sdo_upload(0x5F02, 1))
    assert abs(th2 - th1) < 0.01, "the motor must stay stopped"
    assert sim.sdo_u(0x5F01, 9) >= 1  # the heartbeat-loss EMCY was sent


def test_killing_the_drive_faults_the_service_within_one_watchdog_period(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(tmp_path, mcast_group)
    # powered, the stale-feedback watchdog (ms) fires long before the TPDO watchdog (issue 9)
    limit = read_yaml(cfg)["safety"]["stale_feedback_s"]
    sim = sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=False)
    svc = Service(cfg, tmp_path)
    services.append(svc)
    client = svc.connect()
    svc.wait_state("exercising", min_t_s=1.0)
    client.send("subscribe", {"rate_hz": 20})
    sim.proc.kill()
    sim.proc.wait(10)
    ev = client.wait_for(lambda m: m.get("type") == "event" and m.get("to") == "fault", timeout_s=10.0)
    # a dead drive answers no SYNC: the stale watchdog ("no fresh sample for X ms") or the late
    # feedback one ("feedback X ms behind the SYNCs"), same window, whichever sees it first
    dead = ("no fresh sample", "behind the SYNCs")
    assert any(d in ev["reason"] for d in dead), ev
    st = svc.status()
    assert st["state"] == "fault" and any(d in st["state_reason"] for d in dead)
    assert st["feedback"]["fresh"] is False and st["state_extrapolated"] is True
    assert st["current_a"] is not None
    assert svc.stop() == 3  # ended in a safe state, exit code says so
    summary = json.loads(svc.json.read_text())
    last = summary["transitions"][-1]
    assert last["to"] == "fault"
    # "no fresh sample for X ms while powered (limit L ms)" or "feedback X ms behind the SYNCs
    # (limit L ms)": X is the supervisor's own measure
    age = float(re.search(r"([0-9.]+) ms", last["reason"]).group(1)) * 1e-3
    assert limit <= age < limit + 0.05, last


def test_estop_from_the_socket(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(tmp_path, mcast_group)
    sim = sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=False)
    svc = Service(cfg, tmp_path)
    services.append(svc)
    client = svc.connect()
    svc.wait_state("exercising", min_t_s=1.0)
    reply = client.request("estop")
    assert reply["ok"], reply
    st = svc.wait_state("estop", timeout_s=2.0)
    assert "e-stop" in st["state_reason"]
    time.sleep(0.5)
    assert sim.sdo_u(0x6041, 0) & 0x006F == SW_QUICK_STOP_ACTIVE
    reply = client.request("start_exercise")
    assert not reply["ok"] and "latched" in reply["reason"]
    # the quick stop holds the arm: the acknowledgement resumes the hold (issue 9), never drops it
    th = real32(sim.sdo_upload(0x5F02, 1))
    reply = client.request("ack_fault")
    assert reply["ok"] and "holds the arm" in reply["reason"], reply
    svc.wait_state("holding", timeout_s=5.0)
    time.sleep(0.3)
    st = svc.status()
    assert st["state"] == "holding", st["state_reason"]
    assert sim.sdo_u(0x6041, 0) & 0x006F == SW_OPERATION_ENABLED
    assert abs(real32(sim.sdo_upload(0x5F02, 1)) - th) < 0.05
    assert svc.stop() == 0


def test_out_of_range_commands_are_refused_with_a_reason(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(tmp_path, mcast_group)
    sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=False)
    svc = Service(cfg, tmp_path)
    services.append(svc)
    client = svc.connect()
    svc.wait_state("exercising", min_t_s=0.5)
    cases = [
        ("set_support", {"level": 1.5}, "level"),
        ("set_support", {"level": "full"}, "level"),
        ("set_exercise", {"amplitude_rad": 5.0}, "amplitude_rad"),
        ("set_exercise", {}, "at least"),
        ("start_session", {"patient_id": "Jane Doe"}, "patient_id"),
        ("set_exercise", {"amplitude_rad": 0.2}, "while it runs"),
        ("ack_fault", {}, "nothing to acknowledge"),
        ("warp_drive", {}, "warp_drive"),
    ]
    for cmd, args, fragment in cases:
        reply = client.request(cmd, args)
        assert reply["ok"] is False, (cmd, args, reply)
        assert fragment in reply["reason"], (cmd, args, reply)
    client.request("stop_exercise")
    time.sleep(1.0)
    reply = client.request("set_exercise", {"amplitude_rad": 1.2, "centre_rad": 0.3})
    assert reply["ok"] is False and "range of motion" in reply["reason"], reply
    assert svc.status()["state"] == "holding"  # nothing refused changed the state
    reply = client.request("set_support", {"level": 0.4})
    assert reply["ok"] and reply["data"]["support_level"] == 0.4
    assert svc.stop() == 0


def test_a_diverging_estimator_never_reaches_the_feedforward(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(
        tmp_path,
        mcast_group,
        lockstep=True,
        feedforward={"estimator": "adaline"},
        estimators={"params": {"adaline": {"alpha_i": 0.03, "alpha_f": 3.0, "t_max_s": 4.0}}},
    )
    sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=True)
    svc = Service(cfg, tmp_path, "--lockstep", "--duration", "8")
    services.append(svc)
    assert svc.proc.wait(120) == 0, svc.stderr()
    summary = json.loads(svc.json.read_text())
    assert summary["estimates"]["adaline"]["diverged"] is True
    assert summary["estimates"]["rls_pc"]["diverged"] is False
    assert any("diverged" in t["reason"] for t in summary["transitions"])
    assert summary["feedforward"]["status"].startswith("estimator diverged")
    assert summary["feedforward"]["max_nm"] <= 1.05 * TRUTH_G
    # in the session file, no tick's applied offset exceeds robot + true human gravity
    from hil.service.telemetry import read_session

    rec = read_session(summary["session_file"]).records
    assert float(abs(rec["ff_nm"]).max()) <= 0.981 + 1.05 * TRUTH_G


@pytest.mark.parametrize(
    "mutate, fragment",
    [
        (lambda d: d["safety"].update(max_velocity_rad_s=-1), "safety.max_velocity_rad_s"),
        (lambda d: d.update(saftey={}), "unknown section"),
        (lambda d: d["exercise"].update(amplitude_rad=1.2), "exercise.amplitude_rad"),
    ],
)
def test_a_bad_config_gives_a_clear_error_before_anything_moves(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, mutate: Any, fragment: str
) -> None:
    good = write_config(tmp_path, mcast_group)
    sim = sim_factory("udp_multicast", mcast_group, config=good, lockstep=False)
    doc = read_yaml(good)
    mutate(doc)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc), encoding="utf-8")
    syncs_before = sim.sdo_u(0x5F01, 4)
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "--config", str(bad), "--socket", str(tmp_path / "s.sock")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=str(ROOT),
    )
    assert proc.returncode == 1, proc.stderr
    assert str(bad) in proc.stderr and fragment in proc.stderr, proc.stderr
    # nothing reached the drive: no SYNC, still switched off, no socket left behind
    assert sim.sdo_u(0x5F01, 4) == syncs_before
    assert sim.sdo_u(0x6041, 0) & 0x004F == 0x0040  # switch on disabled
    assert not (tmp_path / "s.sock").exists()


def test_a_bad_yaml_file_names_the_line(tmp_path: Path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text("drive:\n  driver: cia402\n safety: [\n", encoding="utf-8")
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=str(ROOT),
    )
    assert proc.returncode == 1 and "line" in proc.stderr and str(bad) in proc.stderr, proc.stderr


def test_the_session_file_survives_kill_9_and_replays_to_the_same_estimates(
    tmp_path: Path, mcast_group: str, port_env: int, sim_factory: Any, services: list[Service]
) -> None:
    cfg = write_config(tmp_path, mcast_group, lockstep=True)
    sim_factory("udp_multicast", mcast_group, config=cfg, lockstep=True)
    svc = Service(cfg, tmp_path, "--lockstep")
    services.append(svc)
    svc.connect()
    st = svc.wait_state("exercising", min_t_s=3.0, timeout_s=60.0)
    path = st["session"]["file"]
    os.kill(svc.proc.pid, signal.SIGKILL)
    svc.proc.wait(10)
    from hil.service.telemetry import read_session

    sess = read_session(path)
    assert not sess.closed_cleanly
    rec = sess.records
    assert len(rec) > 2000 and rec["est_update"].sum() > 1000
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "replay_session.py"), path, "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(ROOT),
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    replay = json.loads(out.stdout)
    text = json.dumps(replay)
    for name in ("rls", "adaline", "rls_pc", "kalman_pc"):
        assert name in text
    # the last recorded estimate equals what the replay reaches
    for name in ("rls", "adaline", "rls_pc", "kalman_pc"):
        assert replay["estimators"][name]["identical"] is True, name
        assert rec[f"{name}.g_h_nm"][-1] == pytest.approx(_final(replay, name, "g_h_nm"), rel=1e-12)


def _final(replay: Any, name: str, q: str) -> float:
    """Find the replayed final value of ``q`` for estimator ``name`` in the tool's JSON."""
    est = replay.get("estimators", replay)
    if isinstance(est, list):
        est = {e["name"]: e for e in est}
    e = est[name]
    for key in ("final", "last", "estimate"):
        if isinstance(e.get(key), dict) and q in e[key]:
            return float(e[key][q])
    return float(e[q])
