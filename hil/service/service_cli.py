"""``hil run``: the service against the drive named in a config.

    hil run --config FILE [--socket PATH] [--duration S] [--json] [-o PATH] [--lockstep]

Precedence: dataclass defaults, then the YAML file, then these options. The whole file is
validated before anything opens, so a bad file gives a clear error (file, key, allowed range)
and exit code 1 before the drive is touched. SIGTERM/SIGINT stop the service in order (the
arm is lowered, the command ramped out, the drive disabled); a second signal forces the drive's
quick stop. At exit a summary is printed: as a table, or as JSON on stdout with ``--json``;
``-o PATH`` writes the JSON to PATH as well as the table (``--json PATH`` is the deprecated
spelling of ``-o PATH``).

Exit codes: 0 the run ended in IDLE; 3 it ended in FAULT or ESTOP (the summary says why);
1 a configuration or start-up error; 130 interrupted before the loop started.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

EXIT_OK = 0
EXIT_SAFE_STATE = 3

HANDLES_OUTPUT = True
"""``-o`` is handled here (the table on the terminal, the JSON in the file), not by hil.cli."""


def add_json_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--json`` (stdout) and ``-o PATH`` (a file), with ``--json PATH`` as a deprecated alias."""
    parser.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="PATH",
        help=f"print {what} as JSON on stdout instead of the table (--json PATH: deprecated, use -o PATH)",
    )
    parser.add_argument(
        "-o", dest="output", default=None, metavar="PATH", help=f"also write {what} as JSON to PATH"
    )


def json_destination(args: argparse.Namespace, command: str) -> tuple[Path | None, bool]:
    """``(file or None, print JSON on stdout)`` from ``--json``/``-o``; checks the file's directory.

    Raises:
        ConfigError: The file's directory does not exist.
    """
    to_stdout = args.json == "-"
    path = args.output
    if args.json not in (None, "-"):
        print(
            f"hil {command}: --json PATH is deprecated; use -o PATH (--json alone prints JSON)",
            file=sys.stderr,
        )
        path = path or args.json
    if path is None:
        return None, to_stdout
    target = Path(path).expanduser()
    parent = target.resolve().parent
    if not parent.is_dir():
        raise ConfigError(f"directory {parent} does not exist", key="-o")
    return target, to_stdout


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil run``."""
    parser.add_argument(
        "--config",
        default=None,
        help="service YAML, or a shipped profile's name (`hil config list`); default: $REHAB_HIL_CONFIG, "
        "then /etc/rehab-hil/config.yaml, then ~/.config/rehab-hil/config.yaml",
    )
    parser.add_argument(
        "--socket",
        default=None,
        help="control socket path (default: control.socket_path or $XDG_RUNTIME_DIR/rehab-hil/control.sock)",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop (in order) after S seconds; default: run until SIGTERM/SIGINT",
    )
    add_json_arguments(parser, "the exit summary")
    parser.add_argument(
        "--lockstep",
        action="store_true",
        default=False,
        help="lockstep with a simulated drive started with --lockstep (overrides loop.mode)",
    )


def load(args: argparse.Namespace) -> Any:
    """Config from the file plus the command line (validated; nothing opened).

    Raises:
        ConfigError: Bad file or option.
    """
    from hil.config.discovery import resolve_config
    from hil.config.loader import load_service_config

    args.config = str(resolve_config(args.config))
    cfg = load_service_config(args.config)
    if args.lockstep:
        cfg = cfg.with_lockstep(True)
    if args.socket:
        cfg = cfg.with_socket(args.socket)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(
            f"{args.duration!r} is not a positive number of seconds", key="--duration", allowed="(0, inf) s"
        )
    data_dir = getattr(args, "data_dir", None)
    if data_dir is not None:  # the command line beats the config's telemetry.data_dir
        import dataclasses

        cfg = dataclasses.replace(
            cfg, telemetry=dataclasses.replace(cfg.telemetry, data_dir=str(Path(data_dir).expanduser()))
        )
    return cfg


def run(args: argparse.Namespace) -> int:
    """Run the service; returns the exit code (see the module docstring)."""
    from hil.service.hilservice import HilService

    cfg = load(args)
    json_file, json_stdout = json_destination(args, "run")
    svc = HilService(cfg, duration_s=args.duration)
    try:
        svc.open()
        summary = svc.run()
    finally:
        svc.close()
    from hil.service.session import jsonable  # noqa: PLC0415

    summary["config_file"] = str(args.config)
    text = json.dumps(jsonable(summary), indent=2) + "\n"
    if json_file is not None:
        json_file.write_text(text, encoding="utf-8")
    if json_stdout:
        sys.stdout.write(text)
    else:
        print_summary(summary)
    return EXIT_OK if summary["final_state"] == "idle" else EXIT_SAFE_STATE


def print_summary(
    summary: dict[str, Any], *, title: str = "hil run", truth: dict[str, float] | None = None
) -> None:
    """Print a run summary with rich (to stdout)."""
    from rich.console import Console
    from rich.table import Table

    con = Console(file=sys.stdout, highlight=False)
    lp = summary["loop"]
    n = lp["ticks"] + 0
    con.print(
        f"[bold]{title}[/bold]: final state [bold]{summary['final_state']}[/bold] "
        f"({summary.get('final_reason', '')})"
    )
    parts = (
        ""
        if "late" not in lp
        else (f": {lp['late']} late, {lp['overruns']} overrun, {lp['skipped']} grid points skipped")
    )
    con.print(
        f"loop ({lp.get('mode', '')}): {lp['rate_hz']:.1f} Hz, {n} ticks, {lp['missed']} missed "
        f"({100.0 * lp.get('missed_fraction', 0.0):.3f} %{parts}), wake-up p50 {lp['wake_p50_us']:.0f} us, "
        f"p99 {lp['wake_p99_us']:.0f} us, max {lp['wake_max_us']:.0f} us; tick cost p50 "
        f"{lp.get('cost_p50_us', 0):.0f} us, p99 {lp.get('cost_p99_us', 0):.0f} us"
    )
    t = Table(title="estimates at the end")
    t.add_column("estimator")
    t.add_column("J_H (kg m^2)", justify="right")
    t.add_column("m_H g r_H (Nm)", justify="right")
    if truth:
        t.add_column("J_H error", justify="right")
        t.add_column("g_H error", justify="right")
    t.add_column("updates", justify="right")
    t.add_column("diverged")
    for name, e in summary["estimates"].items():
        row = [name, f"{e['j_h']:.5f}", f"{e['g_h']:.4f}"]
        if truth:
            row += [
                f"{100.0 * (e['j_h'] - truth['j_h']) / truth['j_h']:+.2f} %",
                f"{100.0 * (e['g_h'] - truth['g_h']) / truth['g_h']:+.2f} %",
            ]
        row += [str(e.get("n_updates", "")), "yes" if e.get("diverged") else "no"]
        t.add_row(*row)
    if truth:
        t.add_row("[dim]truth (sim)[/dim]", f"{truth['j_h']:.5f}", f"{truth['g_h']:.4f}", "", "", "", "")
    con.print(t)
    ff = summary["feedforward"]
    con.print(
        f"gravity feed-forward ({ff.get('estimator')}): active {ff['active_s']:.2f} s, max {ff['max_nm']:.3f} Nm, "
        f"status: {ff.get('status', '')}"
    )
    for tr in summary.get("transitions", []):
        con.print(f"  {tr['t_s']:8.3f} s  {tr['from']:>10} -> {tr['to']:<10} {tr['reason']}")
    if summary.get("session_file"):
        con.print(f"session file: {summary['session_file']}")


__all__ = ["add_arguments", "add_json_arguments", "json_destination", "load", "print_summary", "run"]
