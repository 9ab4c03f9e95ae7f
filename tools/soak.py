#!/usr/bin/env python3
"""Soak the control plane and the bus of a real-time service, and say whether anything broke.

The simulated drive and ``hil run`` start as two processes on a private udp_multicast bus (as
``hil demo`` does). For ``--seconds`` (default 600):

* ``--clients`` (8) clients each send a random mix of valid and invalid commands at
  ``--client-rate`` (20/s each): get_status, subscribe, set_support, set_exercise, pause, start,
  stop, and garbage lines (random bytes, bad arguments, the one-line killers in ``KILLERS``);
* one more client measures the e-stop every ``--estop-every-s`` (2 s): the time from sending
  ``estop`` to its reply (the loop has then latched ESTOP), and to a ``get_status`` reply that
  shows ``estop``; then it acknowledges and restarts the exercise;
* a rogue node sends ``--garbage-rate`` (100/s) garbage frames on the bus: random standard
  frames on COB-IDs nobody uses here, and ``--datagram-rate`` (5/s) of them as undecodable UDP
  datagrams (python-can's CanOperationError). Frames on the drive's and the master's COB-IDs
  (any function code), NMT, SYNC and TIME are left out on purpose: there they are commands, not
  garbage (the drive's other RPDOs, enabled by default, would move it), and the driver rightly
  faults on a second producer of its own.

Before it, ``tools/bench_stalls.py`` gives this machine's own stall baseline in the same run.

Prints one JSON object: ``crashes`` (must be 0: the service or the simulated drive died, a
control-server thread died, a client lost its connection without being told why),
``estop_latency_ms`` {n, p50, p99, max, to_state_p50, to_state_p99}, ``loop`` (the service's
missed deadlines and wake-up percentiles), ``control`` (the server's counters), ``bus``
(rx_errors, duplicate_frames), ``baseline`` (bench_stalls), and what was sent.

``--switch-interval S`` runs the service's loop with ``sys.setswitchinterval(S)``
(``service.gil_switch_interval_s`` in its config), the value ``loop.gil_switch_interval_s`` then
reports as the service read it back: run the soak with and without it on a quiet machine to
put a shorter GIL switch interval beside the default.

Usage: python tools/soak.py [--seconds 600] [--clients 8] [--no-limits] [--switch-interval S] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import yaml  # noqa: E402

from hil.config.loader import CONFIG_DIR, read_yaml  # noqa: E402
from hil.service.control import ControlClient  # noqa: E402
from hil.service.launch import hil_run_argv, spawn  # noqa: E402
from hil.service.proclife import die_with_parent  # noqa: E402

KILLERS = [
    b'{"id": 1, "cmd": "set_support", "args": {"level": ' + b"1" * 400 + b"}}",
    b"[" * 3000,
    b'{"id": ' + b"9" * 5000 + b', "cmd": "get_status"}',
    b'{"id": 2, "cmd": "set_support", "args": {"level": NaN}}',
    b'{"id": 3, "cmd": "start_session", "args": {"patient_id": "../../etc"}}',
    b"\xff\xfe\x00garbage",
    b'{"id": 4, "cmd": "nope"}',
    b'{"id": 5, "cmd": "set_exercise", "args": {"amplitude_rad": 99}}',
]
NODE_ID = 1
MASTER_NODE_ID = 127


def _reserved(cob: int) -> bool:
    """COB-IDs a garbage frame must not use: any of the drive's (its other RPDOs, enabled by the
    EPOS4's defaults, would command it), the master's, NMT, SYNC and TIME. Frames there are not
    garbage but commands, and CAN has no authentication."""
    return (cob & 0x7F) in (NODE_ID, MASTER_NODE_ID) or cob in (0x000, 0x080, 0x100)


def pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    k = min(len(s) - 1, max(0, int(round(q / 100.0 * (len(s) - 1)))))
    return s[k]


class Service:
    """The simulated drive and ``hil run`` as processes on a private bus (children die with us)."""

    def __init__(
        self,
        seconds: float,
        work: Path,
        *,
        no_limits: bool = False,
        lockstep: bool = False,
        switch_interval_s: float | None = None,
    ) -> None:
        doc = read_yaml(CONFIG_DIR / "demo.yaml")
        self.group = f"239.{random.randrange(1, 255)}.{random.randrange(1, 255)}.{random.randrange(1, 255)}"
        self.port = random.randrange(20000, 60000)
        doc["bus"] = dict(doc["bus"], channel=self.group, port=self.port)
        doc["telemetry"] = {"data_dir": str(work / "data"), "min_free_s": 1.0}
        doc["exercise"] = dict(doc.get("exercise") or {}, autostart=True)
        doc["drive"] = dict(doc.get("drive") or {}, drive_heartbeat_timeout_s=0.3)
        doc["safety"] = dict(doc.get("safety") or {}, tpdo_timeout_s=0.15)
        # the soak's clients all live in this one process; on a lab PC they are separate processes
        doc["control"] = dict(doc.get("control") or {}, max_clients_per_process=64)
        if no_limits:  # the mechanism off, to measure what it buys
            doc["control"] = dict(doc["control"], max_commands_per_s=10_000.0, max_read_bytes_per_s=16 << 20)
        if switch_interval_s is not None:  # the GIL hand-off bound while the loop runs
            doc["service"] = dict(doc.get("service") or {}, gil_switch_interval_s=switch_interval_s)
        if lockstep:
            doc["loop"] = dict(doc["loop"], mode="lockstep")
            doc["sim"]["lockstep"] = True
        self.cfg = work / "soak.yaml"
        self.cfg.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
        self.sock = work / "run" / "control.sock"
        self.summary_path = work / "summary.json"
        self.log_path = work / "service.log"
        self.seconds = seconds
        self.lockstep = lockstep
        self.sim: Any = None
        self.svc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        from hil.service.sim_launcher import start_sim_drive_process

        self.sim = start_sim_drive_process(
            self.cfg,
            interface="udp_multicast",
            channel=self.group,
            lockstep=self.lockstep,
            ready_timeout_s=30.0,
        )
        try:  # as hil demo does: the simulated drive one below the service's SCHED_FIFO priority
            os.sched_setscheduler(self.sim.pid, os.SCHED_FIFO, os.sched_param(49))
        except (PermissionError, OSError, AttributeError):
            pass
        self._log = open(self.log_path, "w", encoding="utf-8")  # noqa: SIM115 - the service's stderr, closed in stop()
        self.svc = spawn(
            hil_run_argv(
                self.cfg,
                duration_s=self.seconds,
                summary_json=self.summary_path,
                socket=self.sock,
                lockstep=self.lockstep,
            ),
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            cwd=ROOT,
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.svc.poll() is not None:
                raise RuntimeError(
                    f"service exited {self.svc.returncode}: {self.log_path.read_text()[-2000:]}"
                )
            try:
                with ControlClient(self.sock, timeout_s=1.0) as c:
                    if c.request("get_status")["ok"]:
                        return
            except Exception:  # noqa: BLE001 - not up yet
                time.sleep(0.2)
        raise RuntimeError("service did not come up")

    def wait(self, timeout_s: float) -> int:
        assert self.svc is not None
        try:
            return self.svc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.svc.terminate()
            return self.svc.wait(20)

    def stop(self) -> None:
        from hil.service.sim_launcher import stop_process

        if self.svc is not None and self.svc.poll() is None:
            self.svc.terminate()
            try:
                self.svc.wait(20)
            except subprocess.TimeoutExpired:
                self.svc.kill()
        if self.sim is not None:
            stop_process(self.sim)
        if getattr(self, "_log", None):
            self._log.close()

    def summary(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            return None


def _random_valid(rng: random.Random) -> tuple[str, dict[str, Any] | None]:
    k = rng.randrange(8)
    if k == 0:
        return "set_support", {"level": rng.random()}
    if k == 1:
        return "subscribe", {"rate_hz": rng.uniform(1, 50)}
    if k == 2:
        return "set_exercise", {"amplitude_rad": rng.uniform(0.05, 0.4)}
    if k == 3:
        return "pause_exercise", None
    if k == 4:
        return "start_exercise", None
    if k == 5:
        return "unsubscribe", None
    return "get_status", None


def client_worker(sock: Path, rate: float, stop: threading.Event, seed: int, out: dict[str, int]) -> None:
    rng = random.Random(seed)
    period = 1.0 / rate
    while not stop.is_set():
        try:
            with ControlClient(sock, timeout_s=2.0) as c:
                c._sock.setblocking(False)  # we never wait for replies: drain what is there
                nxt = time.monotonic()
                while not stop.is_set():
                    r = rng.random()
                    try:
                        if r < 0.5:
                            name, args = _random_valid(rng)
                            c._sock.sendall(
                                json.dumps(
                                    {"id": rng.randrange(1 << 30), "cmd": name, "args": args or {}}
                                ).encode()
                                + b"\n"
                            )
                            out["valid"] += 1
                        elif r < 0.8:
                            c._sock.sendall(rng.choice(KILLERS) + b"\n")
                            out["invalid"] += 1
                        else:
                            c._sock.sendall(
                                bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(
                                    b"\n", b" "
                                )
                                + b"\n"
                            )
                            out["garbage_lines"] += 1
                    except BlockingIOError:
                        out["send_blocked"] += 1  # the server paused reading us: fine
                    try:
                        while c._sock.recv(65536):
                            pass
                    except (BlockingIOError, InterruptedError):
                        pass
                    nxt += period
                    time.sleep(max(0.0, nxt - time.monotonic()))
        except (ConnectionError, OSError):
            if stop.is_set():
                return
            out["reconnects"] += 1
            time.sleep(0.2)


def estop_worker(
    sock: Path,
    every_s: float,
    stop: threading.Event,
    lat: list[float],
    to_state: list[float],
    out: dict[str, int],
) -> None:
    with ControlClient(sock, timeout_s=5.0) as c:
        while not stop.wait(every_s):
            try:
                t0 = time.perf_counter()
                i = c.send("estop")
                r = c.wait_reply(i, timeout_s=2.0)
                t1 = time.perf_counter()
                if not r["ok"]:
                    out["estop_refused"] += 1
                    continue
                lat.append((t1 - t0) * 1e3)
                st = c.request("get_status", timeout_s=2.0)
                if st["ok"] and st["data"].get("state") == "estop":
                    to_state.append((time.perf_counter() - t0) * 1e3)
                else:
                    out["estop_not_latched"] += 1
                c.request("ack_fault", timeout_s=2.0)
                for _ in range(20):  # the released arm settles on its rest first
                    if stop.wait(0.1):
                        break
                    if c.request("start_exercise", timeout_s=2.0)["ok"]:
                        break
            except Exception as err:  # noqa: BLE001 - counted: a timeout here is a failed e-stop
                out["estop_errors"] += 1
                out.setdefault("estop_last_error", str(err))  # type: ignore[arg-type]


def garbage_worker(
    group: str,
    port: int,
    rate: float,
    datagram_rate: float,
    stop: threading.Event,
    seed: int,
    out: dict[str, int],
) -> None:
    import can

    rng = random.Random(seed)
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, receive_own_messages=False)
    free_ids = [i for i in range(0x7FF) if not _reserved(i)]
    p_datagram = datagram_rate / rate if rate > 0 else 0.0
    try:
        nxt = time.monotonic()
        while not stop.is_set():
            if rng.random() < p_datagram:
                bus._multicast.send(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))))
                out["datagrams"] += 1
            else:
                bus.send(
                    can.Message(
                        arbitration_id=rng.choice(free_ids),
                        is_extended_id=False,
                        data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                    )
                )
                out["frames"] += 1
            nxt += 1.0 / rate
            time.sleep(max(0.0, nxt - time.monotonic()))
    finally:
        bus.shutdown()


def stall_baseline(seconds: float, fifo: int | None) -> dict[str, Any] | None:
    cmd = [sys.executable, str(ROOT / "tools" / "bench_stalls.py"), "--duration-s", str(seconds)]
    if fifo is not None:
        cmd += ["--fifo", str(fifo)]
    try:
        r = subprocess.run(
            cmd, capture_output=True, text=True, timeout=seconds * 3 + 60, preexec_fn=die_with_parent()
        )
        return json.loads(r.stdout)
    except (subprocess.SubprocessError, ValueError) as err:
        return {"error": str(err)}


def loop_fields(summary: dict[str, Any] | None) -> dict[str, Any] | None:
    if not summary:
        return None
    lp = summary.get("loop", {})
    keys = (
        "mode",
        "ticks",
        "missed",
        "missed_fraction",
        "wake_p50_us",
        "wake_p99_us",
        "wake_max_us",
        "cost_p50_us",
        "cost_p99_us",
        "longest_miss_streak",
    )
    out = {k: lp.get(k) for k in keys}
    out["gil_switch_interval_s"] = summary.get("gil_switch_interval_s")  # as the service measured it
    rt = summary.get("realtime") or {}
    out["realtime"] = {k: rt.get(k) for k in ("sched_fifo", "priority", "policy", "granted") if k in rt} or rt
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="soak length (s), default 600")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--client-rate", type=float, default=20.0, help="commands/s per client")
    ap.add_argument("--garbage-rate", type=float, default=100.0, help="garbage frames/s on the bus")
    ap.add_argument("--datagram-rate", type=float, default=5.0, help="of which undecodable UDP datagrams/s")
    ap.add_argument("--estop-every-s", type=float, default=2.0)
    ap.add_argument("--baseline-s", type=float, default=10.0, help="bench_stalls.py run before (0: none)")
    ap.add_argument(
        "--fifo", type=int, default=50, help="SCHED_FIFO priority for the baseline (as the service)"
    )
    ap.add_argument("--no-limits", action="store_true", help="control limits off (to compare)")
    ap.add_argument(
        "--switch-interval",
        type=float,
        default=None,
        metavar="S",
        help="the service's GIL switch interval while its loop runs (s; service.gil_switch_interval_s, "
        "1e-5..0.1); default: the config's",
    )
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args()
    baseline = stall_baseline(args.baseline_s, args.fifo) if args.baseline_s > 0 else None
    work = Path(tempfile.mkdtemp(prefix="hil-soak-"))
    svc = Service(args.seconds + 5.0, work, no_limits=args.no_limits, switch_interval_s=args.switch_interval)
    counts: dict[str, int] = {
        k: 0
        for k in (
            "valid",
            "invalid",
            "garbage_lines",
            "send_blocked",
            "reconnects",
            "frames",
            "datagrams",
            "estop_refused",
            "estop_not_latched",
            "estop_errors",
        )
    }
    lat: list[float] = []
    to_state: list[float] = []
    stop = threading.Event()
    threads: list[threading.Thread] = []
    crashes: dict[str, Any] = {}
    try:
        svc.start()
        for i in range(args.clients):
            threads.append(
                threading.Thread(
                    target=client_worker, args=(svc.sock, args.client_rate, stop, i, counts), daemon=True
                )
            )
        threads.append(
            threading.Thread(
                target=estop_worker,
                args=(svc.sock, args.estop_every_s, stop, lat, to_state, counts),
                daemon=True,
            )
        )
        threads.append(
            threading.Thread(
                target=garbage_worker,
                args=(svc.group, svc.port, args.garbage_rate, args.datagram_rate, stop, 99, counts),
                daemon=True,
            )
        )
        for t in threads:
            t.start()
        t_end = time.monotonic() + args.seconds
        while (
            time.monotonic() < t_end
            and svc.svc is not None
            and svc.svc.poll() is None
            and svc.sim.poll() is None
        ):
            time.sleep(0.5)
        sim_alive = svc.sim.poll() is None
        svc_alive_at_end = svc.svc is not None and svc.svc.poll() is None
        stop.set()
        for t in threads:
            t.join(10)
        rc = svc.wait(60)
        summary = svc.summary()
        crashes = {
            "service_died_early": int(not svc_alive_at_end),
            "service_exit_code": rc,
            "service_crashed": int(rc not in (0, 3)),
            "sim_drive_died": int(not sim_alive),
            "control_server_deaths": (summary or {}).get("control_deaths"),
            "no_summary": int(summary is None),
        }
        total = (
            crashes["service_died_early"]
            + crashes["service_crashed"]
            + crashes["sim_drive_died"]
            + (crashes["control_server_deaths"] or 0)
            + crashes["no_summary"]
        )
        out = {
            "seconds": args.seconds,
            "clients": args.clients,
            "limits": not args.no_limits,
            "switch_interval_s": args.switch_interval,
            "crashes": total,
            "crash_detail": crashes,
            "estop_latency_ms": {
                "n": len(lat),
                "p50": pct(lat, 50),
                "p99": pct(lat, 99),
                "max": max(lat) if lat else None,
                "to_state_p50": pct(to_state, 50),
                "to_state_p99": pct(to_state, 99),
                "median": statistics.median(lat) if lat else None,
            },
            "sent": counts,
            "loop": loop_fields(summary),
            "control": (summary or {}).get("control"),
            "bus": (summary or {}).get("bus_health"),
            "final_state": (summary or {}).get("final_state"),
            "recording": (summary or {}).get("recording"),
            "baseline": baseline,
            "service_log_tail": svc.log_path.read_text(errors="replace").splitlines()[-5:],
        }
    finally:
        stop.set()
        svc.stop()
    text = json.dumps(out, indent=2, default=str)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0 if out["crashes"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
