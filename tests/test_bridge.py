"""hil bridge foxglove: a WebSocket client speaking the Foxglove WebSocket protocol receives live snapshots
of a real ``hil demo`` (simulated drive + service, separate processes); the server listens on
127.0.0.1 only; the bridge says "link lost" when the service ends and keeps serving."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from hil.config.loader import CONFIG_DIR, read_yaml
from hil.service.bridge import TOPICS, split_snapshot
from hil.service.proclife import die_with_parent

ROOT = Path(__file__).resolve().parent.parent
STATES = {"idle", "enabling", "holding", "exercising", "stopping", "fault", "estop"}


def test_split_snapshot_gives_one_strict_json_message_per_topic():
    snap = {
        "type": "snapshot",
        "t_s": 1.5,
        "state": "holding",
        "theta_rad": 0.25,
        "theta_ref_rad": float("nan"),
        "ff_nm": 1.0,
        "estimates": {"rls": {"j_h_kgm2": 0.03, "var_j_h": float("inf"), "diverged": False}},
        "loop": {"rate_hz": 1000.0, "missed": 3},
        "bus": {"statusword": 0x1237},
        "exercise": None,
    }
    out = split_snapshot(snap)
    assert set(out) == set(TOPICS) - {"/exercise", "/session"}  # no sub-dict, no topic
    assert out["/state"]["theta_ref_rad"] is None and out["/state"]["theta_rad"] == 0.25
    assert out["/estimates"]["estimates"]["rls"]["var_j_h"] is None
    assert out["/loop"] == {"t_s": 1.5, "rate_hz": 1000.0, "missed": 3}
    for msg in out.values():
        json.dumps(msg, allow_nan=False)  # strict JSON: Foxglove parses nothing else


def _listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on ``port`` (from /proc/net/tcp{,6})."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, p = parts[1].split(":")
            if int(p, 16) == port and parts[3] == "0A":  # LISTEN
                out.add(addr)
    return out


def _demo_config(tmp_path: Path, group: str) -> Path:
    doc = read_yaml(CONFIG_DIR / "demo.yaml")
    doc["bus"]["channel"] = group
    doc["telemetry"] = {"data_dir": str(tmp_path / "data")}
    doc["drive"]["drive_heartbeat_timeout_s"] = 0.3  # a loaded shared test machine
    p = tmp_path / "demo.yaml"
    p.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return p


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


@pytest.mark.multiprocess
@pytest.mark.slow
def test_a_foxglove_client_receives_live_snapshots_from_hil_demo(tmp_path: Path, mcast_group: str):
    from websockets.sync.client import connect

    sock = tmp_path / "control.sock"
    env = dict(os.environ, CAN_CONFIG=json.dumps({"port": random.randrange(20000, 60000)}))
    demo = bridge = None
    try:
        demo = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "demo",
                "--config",
                str(_demo_config(tmp_path, mcast_group)),
                "--duration",
                "10",
                "--socket",
                str(sock),
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=die_with_parent(),
        )
        deadline = time.monotonic() + 90
        while not sock.exists():
            assert demo.poll() is None, demo.stderr.read()[-3000:]
            assert time.monotonic() < deadline, "the demo's service never opened its socket"
            time.sleep(0.1)
        bridge = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil.cli",
                "bridge",
                "foxglove",
                "--socket",
                str(sock),
                "--port",
                "0",
                "--rate",
                "20",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=die_with_parent(),
        )
        line = bridge.stdout.readline()
        assert line.startswith("hil bridge: foxglove ws://127.0.0.1:"), line + bridge.stderr.read()[-2000:]
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1 only, no other interface
        # the protocol was foxglove.websocket.v1; foxglove-sdk 0.30 serves it as foxglove.sdk.v1 only
        with connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
            open_timeout=20,
            max_size=None,
        ) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict[str, Any]] = {}
            deadline = time.monotonic() + 20
            while not {"/state", "/estimates", "/events"} <= set(channels):
                assert time.monotonic() < deadline, channels
                m = ws.recv(timeout=20)
                if isinstance(m, str):
                    op = json.loads(m)
                    if op["op"] == "advertise":
                        channels.update({c["topic"]: c for c in op["channels"]})
            for topic in ("/state", "/estimates"):
                c = channels[topic]
                assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
                assert json.loads(c["schema"])["type"] == "object"
            subs = {1: "/state", 2: "/estimates"}
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": i, "channelId": channels[t]["id"]} for i, t in subs.items()],
                    }
                )
            )
            got: dict[str, list[tuple[int, dict[str, Any]]]] = {"/state": [], "/estimates": []}
            deadline = time.monotonic() + 30
            while len(got["/state"]) < 20 or len(got["/estimates"]) < 5:
                assert time.monotonic() < deadline, {k: len(v) for k, v in got.items()}
                m = ws.recv(timeout=30)
                if isinstance(m, bytes):
                    op, sub_id, log_time = struct.unpack_from("<BIQ", m)
                    assert op == 1
                    got[subs[sub_id]].append((log_time, json.loads(m[13:])))
            states = [body for _, body in got["/state"]]
            t = [s["t_s"] for s in states]
            assert all(b > a for a, b in zip(t, t[1:], strict=False)), t  # live: the service's time moves on
            assert all(s["state"] in STATES and isinstance(s["theta_rad"], float) for s in states)
            assert any(s["state"] == "exercising" for s in states)
            assert all(math.isfinite(s["theta_rad"]) and -0.8 < s["theta_rad"] < 1.4 for s in states)
            now_ns = time.time_ns()
            assert all(abs(lt - now_ns) < 60e9 for lt, _ in got["/state"])  # wall-clock log times
            est = got["/estimates"][-1][1]["estimates"]
            assert set(est) == {
                "rls",
                "adaline",
                "rls_pc",
                "kalman_pc",
                "kalman_iv",
            }  # the demo's estimators.run
            # the numbers as the service made them, not their convergence: seconds into the
            # exercise the paper's ADALINE is still far off (hundreds of kg m^2) and a J_H may be
            # slightly negative; the feed-forward's estimator is of a forearm's order
            assert all(math.isfinite(e["j_h_kgm2"]) and math.isfinite(e["g_h_nm"]) for e in est.values()), est
            assert abs(est["kalman_iv"]["j_h_kgm2"]) < 1.0, est["kalman_iv"]
            # the service ends: the bridge stays up and says so
            assert demo.wait(120) == 0, demo.stderr.read()[-3000:]
            deadline = time.monotonic() + 30
            while True:
                assert time.monotonic() < deadline, "no link-lost status from the bridge"
                m = ws.recv(timeout=30)
                if (
                    isinstance(m, str)
                    and json.loads(m).get("op") == "status"
                    and "link lost" in json.loads(m)["message"]
                ):
                    break
            assert bridge.poll() is None
        bridge.send_signal(signal.SIGTERM)
        out, _err = bridge.communicate(timeout=30)
        assert bridge.returncode == 0 and "stopped (" in out
        assert int(out.split("stopped (")[1].split()[0]) >= 20
    finally:
        _stop(bridge)
        _stop(demo)
