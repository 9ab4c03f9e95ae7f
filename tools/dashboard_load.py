#!/usr/bin/env python3
"""Does a dashboard cost the loop anything? Missed deadlines with and without one, from ONE run.

One ``hil demo --socket PATH`` is started (real-time mode: simulated drive + service as separate
processes). Phases of ``--phase-s`` seconds alternate: without a dashboard, then with a real
``hil dashboard`` process attached (in an 80x24 pseudo-terminal, rendering, subscribed at
``--rate-hz``), repeated ``--cycles`` times, so drift of the machine's load hits both alike.
At each phase boundary one ``get_status`` (:class:`hil.service.control_client.ControlClient`) reads the loop's counters
(``loop.ticks``, ``loop.missed``, ``loop.wake_p99_us``); the differences are summed per condition.

Prints one JSON object::

    {"without_dashboard": {"ticks", "missed", "missed_per_10k_ticks", "phases"},
     "with_dashboard": {...}, "phase_s", "cycles", "rate_hz", "machine": ..., "note": ...}

Numbers measured on a shared 2-core machine are noisy: compare the two conditions of one run,
not runs with each other.

``--record OUT.jsonl`` instead records a real session for the report test fixture: subscribe,
start a session (``--patient``), run the exercise for ``--record-s`` seconds, end the session,
and write every message received (snapshots, events, replies) as JSON lines.
"""

from __future__ import annotations

import argparse
import fcntl
import importlib.util
import json
import os
import platform
import pty
import signal
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hil.errors import HilError  # noqa: E402
from hil.service.control import ControlClient  # noqa: E402
from hil.service.launch import hil_argv, hil_run_argv, sim_drive_argv, spawn  # noqa: E402 - after the path


def demo_available() -> bool:
    """True if ``hil demo`` is in this tree."""
    return importlib.util.find_spec("hil.service.demo") is not None


def service_missing_reason() -> str | None:
    """Why no real service can be started here (None if one can)."""
    if (
        importlib.util.find_spec("hil.service.hilservice") is None
        or importlib.util.find_spec("hil.service.service_cli") is None
    ):
        return "the service (hil.service.hilservice / hil.service.service_cli) is not in this tree"
    if not demo_available() and importlib.util.find_spec("hil.service.sim_launcher") is None:
        return "neither hil demo nor the simulated drive launcher is in this tree"
    return None


def stop_group(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout_s: float = 10.0) -> None:
    """End a child started with ``start_new_session`` and its process group (idempotent)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout_s)
        except (subprocess.TimeoutExpired, ProcessLookupError):
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        pass


class ServiceUnderTest:
    """The real service with the simulated drive, as separate processes, on a private socket.

    ``hil demo --socket PATH --config C --duration D`` when the tree has it; otherwise
    ``hil sim-drive`` + ``hil run --config C`` (the same pieces the demo joins). C is
    ``config/demo.yaml`` on a random multicast group, exercise autostart as asked (off by
    default) and data under ``work/data``. :attr:`kind` says which.

    Args:
        sock: Control socket path (short: AF_UNIX allows 108 bytes).
        work: Directory for logs, the config copy and data.
        demo_args: Extra ``hil demo`` arguments.
    """

    def __init__(
        self,
        sock: Path,
        work: Path,
        demo_args: Sequence[str] = (),
        *,
        lockstep: bool = False,
        autostart: bool = False,
        duration_s: float = 3600.0,
        overrides: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        self.lockstep = lockstep
        self.autostart = autostart
        self.duration_s = duration_s
        self.sock = Path(sock)
        self.work = Path(work)
        self.demo_args = list(demo_args)
        self.kind = "demo" if demo_available() else "run+sim-drive"
        self.procs: list[subprocess.Popen] = []
        self.log_path = self.work / "service.log"
        self.starts = 0
        #: Config sections merged over config/demo.yaml (e.g. wider watchdogs for UI tests on a
        #: loaded machine, where the UI is under test, not the watchdogs).
        self.overrides = overrides or {}

    def _config(self) -> Path:
        import random

        import yaml

        doc = yaml.safe_load((REPO / "config" / "demo.yaml").read_text())
        doc.setdefault("bus", {})["channel"] = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}"
        doc.setdefault("exercise", {})["autostart"] = self.autostart
        doc.setdefault("telemetry", {})["data_dir"] = str(self.work / "data")
        for section, values in self.overrides.items():
            doc.setdefault(section, {}).update(values)
        path = self.work / "service.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        return path

    def start(self, timeout_s: float = 60.0) -> ServiceUnderTest:
        """Start and return once ``get_status`` answers with a state.

        Raises:
            RuntimeError: it did not come up (the message holds the log's tail).
        """
        self.starts += 1
        log = open(self.log_path, "ab")  # noqa: SIM115 - closed in the finally below, once the children hold it
        log.write(f"\n===== start {self.starts} ({self.kind}) =====\n".encode())
        log.flush()
        try:
            if self.kind == "demo":
                cmd = hil_argv(
                    "demo",
                    "--socket",
                    str(self.sock),
                    "--config",
                    str(self._config()),
                    "--duration",
                    str(self.duration_s),
                    *self.demo_args,
                )
                if self.lockstep:
                    cmd.append("--lockstep")
                self.procs = [spawn(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, new_session=True)]
            else:
                cfg = self._config()
                import yaml

                channel = yaml.safe_load(cfg.read_text())["bus"]["channel"]
                sim = spawn(
                    sim_drive_argv(cfg, interface="udp_multicast", channel=channel, lockstep=self.lockstep),
                    cwd=REPO,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    new_session=True,
                )
                self.procs = [sim]
                time.sleep(1.5)  # the drive boots (its ready line goes to the log)
                svc = spawn(
                    hil_run_argv(cfg, socket=self.sock, lockstep=self.lockstep),
                    cwd=REPO,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    new_session=True,
                )
                self.procs.append(svc)
        finally:
            log.close()
        deadline = time.monotonic() + timeout_s
        last = ""
        while time.monotonic() < deadline and all(p.poll() is None for p in self.procs):
            try:
                with ControlClient(self.sock, timeout_s=2.0) as c:
                    r = c.request("get_status")
                if r.get("ok") and (r.get("data") or {}).get("state"):
                    return self
                last = repr(r)[:300]
            except (HilError, OSError) as err:
                last = str(err)
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(
            f"the {self.kind} service did not come up ({last})\n--- log ---\n"
            f"{self.log_path.read_text(errors='replace')[-3000:]}"
        )

    def kill(self) -> None:
        """SIGKILL every process (the service dies without any goodbye)."""
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            p.wait(10)

    def stop(self) -> None:
        """Orderly stop (SIGINT, then SIGKILL); service first, drive last. Idempotent."""
        for p in reversed(self.procs):
            stop_group(p)

    def __enter__(self) -> ServiceUnderTest:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def ensure_stopped(c: ControlClient, timeout_s: float = 30.0) -> None:
    """Stop a running exercise (the demo autostarts one) and wait until it is over.

    Raises:
        RuntimeError: still running after ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        data = c.request("get_status").get("data") or {}
        ex = data.get("exercise") or {}
        # not started yet: stopping now would race the autostart (pending, the drive enabling,
        # or the plausibility check at enable, after which the exercise starts by itself)
        if (
            ex.get("autostart_pending")
            or data.get("state") == "enabling"
            or (data.get("plausibility") or {}).get("running")
        ):
            time.sleep(0.05)
            continue
        if not ex.get("running") and not ex.get("paused"):
            return
        c.request("stop_exercise")
        time.sleep(0.3)
    raise RuntimeError("the exercise did not stop")


class PtyDashboard:
    """``hil dashboard`` in an 80x24 pseudo-terminal; its output is read and discarded."""

    def __init__(self, sock: Path, rate_hz: float, report_dir: Path) -> None:
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
        env = dict(os.environ, TERM="xterm-256color")
        self.proc = spawn(
            # report_dir is unused: the service makes the session reports (hil.service.report)
            hil_argv("dashboard", "--socket", str(sock), "--rate-hz", str(rate_hz)),
            cwd=REPO,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=env,
            new_session=True,
        )
        os.close(slave)
        self.master = master
        self.bytes_out = 0
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            self.bytes_out += len(data)

    def stop(self) -> None:
        try:
            os.write(self.master, b"q")
            self.proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            pass
        stop_group(self.proc, signal.SIGTERM)
        try:
            os.close(self.master)
        except OSError:
            pass


def loop_counters(sock: Path) -> dict[str, float]:
    with ControlClient(sock, timeout_s=5.0) as c:
        r = c.request("get_status")
    loop = (r.get("data") or {}).get("loop") or {}
    return {k: float(loop.get(k) or 0.0) for k in ("ticks", "missed", "wake_p99_us", "wake_max_us")}


def measure(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="hil-dash-load-", dir="/tmp"))
    sock = work / "control.sock"
    demo = ServiceUnderTest(sock, work, args.demo_arg).start()
    conditions: dict[str, dict[str, Any]] = {
        "without_dashboard": {"ticks": 0, "missed": 0, "phases": []},
        "with_dashboard": {"ticks": 0, "missed": 0, "phases": []},
    }
    dash_bytes = 0
    try:
        time.sleep(args.settle_s)
        with ControlClient(sock, timeout_s=5.0) as c:  # the loop under its normal exercise load
            c.request("start_exercise")
        for _cycle in range(args.cycles):
            for name in ("without_dashboard", "with_dashboard"):
                dash = (
                    PtyDashboard(sock, args.rate_hz, work / "reports") if name == "with_dashboard" else None
                )
                try:
                    if dash is not None:
                        time.sleep(2.0)  # start-up (imports, first render) is not steady state
                    before = loop_counters(sock)
                    time.sleep(args.phase_s)
                    after = loop_counters(sock)
                finally:
                    if dash is not None:
                        dash_bytes += dash.bytes_out
                        alive = dash.proc.poll() is None
                        dash.stop()
                        if not alive:
                            raise SystemExit("dashboard_load: the dashboard died during its phase")
                d_ticks = after["ticks"] - before["ticks"]
                d_missed = after["missed"] - before["missed"]
                cond = conditions[name]
                cond["ticks"] += int(d_ticks)
                cond["missed"] += int(d_missed)
                cond["phases"].append(
                    {
                        "ticks": int(d_ticks),
                        "missed": int(d_missed),
                        "wake_p99_us_at_end": after["wake_p99_us"],
                    }
                )
                if dash is None:
                    time.sleep(1.0)
    finally:
        demo.stop()
    for cond in conditions.values():
        cond["missed_per_10k_ticks"] = (
            round(1e4 * cond["missed"] / cond["ticks"], 3) if cond["ticks"] else None
        )
    return {
        **conditions,
        "service": demo.kind,
        "phase_s": args.phase_s,
        "cycles": args.cycles,
        "rate_hz": args.rate_hz,
        "dashboard_terminal_bytes": dash_bytes,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
        "note": "one demo run, alternating phases; shared machine: noisy, compare the two conditions only",
    }


def record(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="hil-dash-rec-", dir="/tmp"))
    sock = work / "control.sock"
    demo = ServiceUnderTest(sock, work, args.demo_arg, lockstep=args.lockstep).start()
    out = Path(args.record)
    n = 0
    try:
        with ControlClient(sock, timeout_s=5.0) as c, open(out, "w") as f:

            def note(m: dict[str, Any]) -> None:
                nonlocal n
                f.write(json.dumps(m, separators=(",", ":")) + "\n")
                n += 1

            ensure_stopped(c)  # the demo autostarts; a session starts with the exercise stopped
            for m in (c.request("subscribe", {"rate_hz": args.rate_hz}),):
                note(m)
            for cmd, a in (("start_session", {"patient_id": args.patient}), ("start_exercise", {})):
                note(c.request(cmd, a))
            end = time.monotonic() + args.record_s
            while time.monotonic() < end:
                m = c.recv(1.0)
                if m is not None:
                    note(m)
            note(c.request("end_session"))
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                m = c.recv(0.5)
                if m is not None:
                    note(m)
    finally:
        demo.stop()
    return {"recorded": str(out), "messages": n}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--phase-s", type=float, default=10.0, help="length of each phase, s")
    p.add_argument("--cycles", type=int, default=2, help="without/with pairs")
    p.add_argument("--rate-hz", type=float, default=20.0, help="dashboard subscription rate")
    p.add_argument("--settle-s", type=float, default=3.0, help="wait after the demo is up, s")
    p.add_argument("--demo-arg", action="append", default=[], help="extra argument for hil demo (repeatable)")
    p.add_argument("--record", metavar="OUT.jsonl", help="record a session's messages instead of measuring")
    p.add_argument("--record-s", type=float, default=12.0, help="exercise time recorded, s")
    p.add_argument("--patient", default="P0042", help="patient ID for --record")
    p.add_argument("--lockstep", action="store_true", help="--record in lockstep (deterministic physics)")
    args = p.parse_args()
    result = record(args) if args.record else measure(args)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
