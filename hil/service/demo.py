"""``hil demo``: the simulated drive and the service as separate processes, a passive exercise
with online estimation and gravity support, a summary on the terminal and as JSON.

    hil demo [--config FILE] [--duration S] [--json] [-o PATH] [--socket PATH] [--lockstep] [--patient FILE]

1. The config (default ``config/demo.yaml``: udp_multicast on loopback, the embedded default)
   is validated completely before anything starts; it must have a ``sim:`` section.
2. ``hil sim-drive`` starts as its own process (SCHED_FIFO one below the service where
   permitted), then ``hil run`` as another, with ``exercise.autostart``; this process only
   watches through the control socket (rich progress) and never touches the bus.
3. udp_multicast binds every socket on the machine to one UDP port and Linux delivers every
   joined group to every socket on that port, so two buses on different groups still hear each
   other. The demo therefore gives its two processes a port of their own (``bus.port``) unless
   the config sets one or python-can's ``CAN_CONFIG`` environment variable does.
4. If udp_multicast cannot be opened (a machine without a multicast route), the demo falls
   back to the ``virtual`` bus with the simulated drive and the service *in this process*
   (separate threads, not processes). That is labelled on the terminal and in the JSON
   (``"fallback": ...``) instead of failing.

JSON (``--json`` on stdout, the progress and the table then go to stderr; ``-o PATH`` to a file), exactly: ``loop`` {rate_hz, ticks, missed, wake_p50_us, wake_p99_us,
wake_max_us}, ``truth`` {j_h, g_h} (the simulated patient), ``estimates`` {name: {j_h, g_h}},
``feedforward`` {active_s, max_nm}, ``final_state``, ``session_file`` (+ ``fallback`` only when
the fallback ran).

Exit code: 0 the service ended in IDLE, 3 it ended in FAULT/ESTOP, 1 a configuration or start-up
error, 128 + N after signal N (SIGTERM, SIGHUP).

Process lifetime: on SIGTERM, SIGINT or SIGHUP the demo asks the service for its orderly stop
(SIGTERM), then stops the simulated drive; if the demo itself is killed, both children get
SIGTERM from the kernel (``PR_SET_PDEATHSIG``, :mod:`hil.service.proclife`). Nothing is left running.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from hil.config.loader import CONFIG_DIR, compose_service_config, read_yaml
from hil.errors import ConfigError, InitializationError, NotAvailableError

DEFAULT_CONFIG = CONFIG_DIR / "demo.yaml"
LOOP_KEYS = ("rate_hz", "ticks", "missed", "wake_p50_us", "wake_p99_us", "wake_max_us")
SERVICE_STOP_TIMEOUT_S = 15.0
"""How long the demo waits for the service's orderly stop (SIGTERM) before it kills it (s)."""


HANDLES_OUTPUT = True
"""``-o`` is handled here (the table on the terminal, the JSON in the file), not by hil.cli."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil demo``."""
    parser.add_argument(
        "--config",
        default=None,
        help="config with a sim: section, or a shipped profile's name (default: the shipped demo)",
    )
    parser.add_argument(
        "--duration", type=float, default=10.0, metavar="S", help="exercise duration (s), default 10"
    )
    from hil.service.service_cli import add_json_arguments  # noqa: PLC0415

    add_json_arguments(parser, "the summary")
    parser.add_argument(
        "--socket", default=None, help="control socket path (default: a private temporary one)"
    )
    parser.add_argument("--lockstep", action="store_true", help="simulated drive and service in lockstep")
    parser.add_argument(
        "--patient",
        default=None,
        metavar="FILE",
        help="simulate this patient instead: a file, or a shipped example (patients/winter-90kg-185cm)",
    )


def build_doc(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    """The effective config document (file + --patient + --lockstep), validated.

    Raises:
        ConfigError: Bad file, missing sim: section, bad patient file or duration.
    """
    from hil.config.discovery import resolve_config

    path = resolve_config(args.config, default_profile="demo")
    src = str(path)
    doc = read_yaml(path)
    if not isinstance(doc.get("sim"), dict):
        raise ConfigError(
            "the demo needs a sim: section (the simulated drive and patient)", key="sim", source=src
        )
    if args.patient:
        args.patient = str(resolve_config(args.patient))  # a file, or a shipped one: patients/paper
        pdoc = read_yaml(args.patient)
        extra = sorted(set(pdoc) - {"sim"})
        if extra or not isinstance(pdoc.get("sim"), dict) or set(pdoc["sim"]) - {"patient"}:
            raise ConfigError(
                "a patient file holds only sim: {patient: {...}}", key="sim.patient", source=args.patient
            )
        doc = copy.deepcopy(doc)
        doc["sim"]["patient"] = pdoc["sim"]["patient"]
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"{args.duration!r}", key="--duration", allowed="(0, inf) s")
    doc = copy.deepcopy(doc)
    doc.setdefault("exercise", {})
    doc["exercise"] = dict(doc["exercise"] or {}, autostart=True)
    if args.lockstep:
        doc["loop"] = dict(doc.get("loop") or {}, mode="lockstep")
        doc["sim"]["lockstep"] = True
    else:
        mode = (doc.get("loop") or {}).get("mode", "realtime")
        doc["sim"]["lockstep"] = mode == "lockstep"
    compose_service_config(doc, source=src)  # everything validated before anything starts
    return doc, src


def _multicast_ok(bus_cfg: Any) -> str:
    """'' if the udp_multicast bus of ``bus_cfg`` (a BusConfig) opens here, else why not."""
    try:
        import can

        bus = can.Bus(**bus_cfg.can_kwargs())
        bus.shutdown()
        return ""
    except Exception as err:  # noqa: BLE001 - any failure means: fall back
        return f"{type(err).__name__}: {err}"


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit code."""
    from rich.console import Console

    from hil.service.service_cli import json_destination  # noqa: PLC0415

    json_file, json_stdout = json_destination(args, "demo")
    con = Console(highlight=False, stderr=json_stdout)  # stdout carries only the JSON then
    doc, src = build_doc(args)
    cfg = compose_service_config(doc, source=src)
    truth = {"j_h": cfg.sim.patient.j_h_kgm2, "g_h": cfg.sim.patient.g_h_nm}
    work = Path(tempfile.mkdtemp(prefix="hil-demo-"))
    fallback = ""
    if cfg.bus.interface == "virtual":
        fallback = (
            "IN-PROCESS: the config asks for the 'virtual' bus, which exists inside one process only; the "
            "simulated drive and the service run as threads of ONE process"
        )
    elif cfg.bus.interface == "udp_multicast":
        if cfg.bus.port is None and "CAN_CONFIG" not in os.environ:
            # a port of its own: other udp_multicast users on this machine must not hear this demo
            doc["bus"] = dict(doc.get("bus") or {}, port=random.randrange(20000, 60000))
            cfg = compose_service_config(doc, source=src)
        why = _multicast_ok(cfg.bus)
        if why:
            fallback = (
                f"FALLBACK: udp_multicast {cfg.bus.channel} cannot be opened here ({why}); the simulated "
                "drive and the service run on the in-process 'virtual' bus as threads of ONE process"
            )
    port = cfg.bus.port
    if port is None and cfg.bus.interface == "udp_multicast":
        try:
            port = json.loads(os.environ.get("CAN_CONFIG") or "{}").get("port")
        except (ValueError, AttributeError):
            port = None
    con.print(
        f"[bold]hil demo[/bold]: {src}, {args.duration:g} s, "
        f"{'lockstep' if cfg.lockstep else 'real time'}, bus {cfg.bus.interface} {cfg.bus.channel}"
        + (f" (port {port})" if port is not None else "")
    )
    con.print(
        f"simulated patient: J_H = {truth['j_h']:.5f} kg m^2, m_H g r_H = {truth['g_h']:.4f} Nm "
        f"({cfg.sim.patient.label})"
    )
    if fallback:
        con.print(f"[bold red]{fallback}[/bold red]")
        summary = _run_in_process(doc, src, args.duration)
    else:
        from hil.service.proclife import Terminated

        try:
            summary = _run_processes(doc, work, args, con)
        except Terminated as sig:  # both children are stopped by now (see _run_processes)
            con.print(f"hil demo: {sig}; the simulated drive and the service are stopped")
            return 128 + sig.signum
    out = {
        "loop": {k: summary["loop"][k] for k in LOOP_KEYS},
        "truth": truth,
        "estimates": {n: {"j_h": e["j_h"], "g_h": e["g_h"]} for n, e in summary["estimates"].items()},
        "feedforward": {
            "active_s": summary["feedforward"]["active_s"],
            "max_nm": summary["feedforward"]["max_nm"],
        },
        "final_state": summary["final_state"],
        "session_file": summary["session_file"],
    }
    if fallback:
        out["fallback"] = fallback
    from hil.service.service_cli import print_summary

    title = "hil demo" + (" [FALLBACK: virtual bus, one process]" if fallback else "")
    text = json.dumps(out, indent=2) + "\n"
    if json_stdout:
        sys.stdout.write(text)
    else:
        print_summary(summary, title=title, truth=truth)
    if json_file is not None:
        json_file.write_text(text, encoding="utf-8")
        con.print(f"summary JSON: {json_file}")
    return 0 if summary["final_state"] == "idle" else 3


def _set_fifo(pid: int, priority: int | None) -> None:
    if priority is None:
        return
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(max(1, priority - 1)))
    except (PermissionError, OSError, AttributeError):
        pass  # the sim then runs at normal priority (the service reports its own scheduling)


def _run_processes(doc: dict[str, Any], work: Path, args: argparse.Namespace, con: Any) -> dict[str, Any]:
    from hil.service.sim_launcher import start_sim_drive_process, stop_process

    cfg_path = work / "demo-effective.yaml"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False), encoding="utf-8")
    sock = args.socket or str(work / "control.sock")
    service_json = work / "service-summary.json"
    bus = doc.get("bus") or {}
    interface = bus.get("interface", "udp_multicast")
    channel = bus.get("channel", "239.74.163.2")
    lockstep = bool(doc["sim"].get("lockstep"))
    prio = ((doc.get("loop") or {}).get("realtime") or {}).get("priority")
    from hil.service.launch import hil_run_argv, spawn
    from hil.service.proclife import terminate_on_signals

    # SIGTERM/SIGHUP raise here like Ctrl-C does, so the finally below stops both children; if
    # this process is killed outright, PR_SET_PDEATHSIG sends them SIGTERM (no orphans either way)
    restore = terminate_on_signals()
    sim = None
    svc: subprocess.Popen[bytes] | None = None
    try:
        sim = start_sim_drive_process(
            cfg_path, interface=interface, channel=channel, lockstep=lockstep, ready_timeout_s=20.0
        )
        _set_fifo(sim.pid, prio)
        log_path = work / "service.log"
        with open(log_path, "w", encoding="utf-8") as log_file:
            svc = spawn(
                hil_run_argv(
                    cfg_path,
                    duration_s=args.duration,
                    summary_json=service_json,
                    socket=sock,
                    lockstep=lockstep,
                    data_dir=getattr(args, "data_dir", None),
                ),
                stdout=subprocess.DEVNULL,
                stderr=log_file,
            )
            _watch(svc, sock, args.duration, con)
            timeout = args.duration + 60.0
            try:
                svc.wait(timeout)
            except subprocess.TimeoutExpired:
                svc.terminate()
                svc.wait(10.0)
                raise InitializationError(f"the service did not finish within {timeout:g} s") from None
        if not service_json.exists():
            tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-15:])
            raise InitializationError(
                f"the service exited with code {svc.returncode} without a summary:\n{tail}"
            )
        return json.loads(service_json.read_text(encoding="utf-8"))
    finally:
        try:
            if svc is not None and svc.poll() is None:
                # the service's own orderly stop first (it lowers the arm and disables the drive)
                svc.terminate()
                try:
                    svc.wait(SERVICE_STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    svc.kill()
                    svc.wait(5.0)
        finally:
            if sim is not None:
                stop_process(sim)
            restore()


def _watch(svc: subprocess.Popen[bytes], sock: str, duration_s: float, con: Any) -> None:
    """Show progress from the control socket until the service exits (best effort)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from hil.service.control import ControlClient

    if not con.is_terminal:
        return  # no progress animation into a log file or a pipe
    client = None
    deadline = time.monotonic() + 15.0
    while client is None and svc.poll() is None and time.monotonic() < deadline:
        try:
            client = ControlClient(sock, timeout_s=2.0).connect()
        except Exception:  # noqa: BLE001 - not up yet
            time.sleep(0.1)
    if client is None:
        return
    try:
        client.send("subscribe", {"rate_hz": 10})
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=con,
            transient=True,
        ) as prog:
            task = prog.add_task("exercise", total=duration_s, info="")
            while svc.poll() is None:
                try:
                    msg = client.recv(timeout_s=0.5)
                except Exception:  # noqa: BLE001 - the service closed the socket at exit
                    break
                if not msg or msg.get("type") != "snapshot":
                    if msg and msg.get("type") == "event":
                        prog.console.print(
                            f"  {msg.get('t_s', 0):7.3f} s  {msg.get('from')} -> {msg.get('to')}: "
                            f"{msg.get('reason')}"
                        )
                    continue
                est = msg.get("estimates") or {}
                best: dict[str, Any] = next(iter(est.values()), {}) if est else {}
                info = (
                    f"{msg.get('state')}  theta {msg.get('theta_rad', 0):+.3f} rad  ff {msg.get('ff_nm', 0):+.2f} Nm"
                    f"{' (support on)' if msg.get('ff_active') else ''}  J_H {best.get('j_h_kgm2', 0):.4f}"
                    f"  g_H {best.get('g_h_nm', 0):.3f}"
                )
                prog.update(task, completed=min(float(msg.get("t_s") or 0.0), duration_s), info=info)
    finally:
        try:
            client.close()
        except Exception:  # noqa: BLE001
            pass


def _run_in_process(doc: dict[str, Any], src: str, duration_s: float) -> dict[str, Any]:
    """The labelled fallback: virtual bus, simulated drive and service in this process."""
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.service.hilservice import HilService

    d = copy.deepcopy(doc)
    channel = f"hil-demo-{os.getpid()}"
    d["bus"] = {"interface": "virtual", "channel": channel}
    d["control"] = dict(d.get("control") or {}, enabled=False)
    cfg = compose_service_config(d, source=src)
    sim = SimDrive(BusConfig("virtual", channel), SimDriveConfig.from_mapping(d["sim"], source=src))
    try:
        sim.start()
    except (NotAvailableError, InitializationError):
        raise
    svc = HilService(cfg, duration_s=duration_s)
    try:
        svc.open()
        return svc.run()
    finally:
        svc.close()
        sim.stop()


__all__ = ["add_arguments", "run", "build_doc", "DEFAULT_CONFIG"]
