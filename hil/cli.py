"""The ``hil`` command. Subcommands live in their own modules and are imported lazily, so
``hil doctor`` works on a machine where, say, textual is missing.

Each module in :data:`COMMANDS` provides ``add_arguments(parser: argparse.ArgumentParser)`` and
``run(args: argparse.Namespace) -> int`` (the process exit code).

Conventions every subcommand shares (added here, so that no module has to repeat them):

* ``-v``/``-vv`` before or after the subcommand (the counts add up);
* ``--config FILE`` on every command that reads a service config or talks to a service (the
  clients take the socket and the data directory from it), ``--data-dir DIR`` on every command
  that reads or writes the data directory;
* ``--json`` prints JSON to stdout; ``-o PATH`` writes that JSON to PATH instead;
* the exit codes are in each ``--help`` (:data:`EXIT_CODES`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from hil import __version__
from hil.errors import ConfigError, HilError
from hil.extras import MissingExtraError

COMMANDS: dict[str, tuple[str, str]] = {
    # name: (module, one-line help)
    "paper": ("hil.paper.paper_cli", "reproduce the paper's simulation study (Table III, Figs 7-10)"),
    "sim-drive": (
        "hil.service.sim_cli",
        "run the simulated CiA 402 drive (EPOS4 object dictionary) on a CAN bus",
    ),
    "run": ("hil.service.service_cli", "run the service against the drive named in a config"),
    "demo": (
        "hil.service.demo",
        "simulated drive + service as separate processes: a passive exercise with estimation",
    ),
    "status": ("hil.service.status_cli", "one snapshot of the running service (state, angle, support, loop)"),
    "estop": ("hil.service.estop_cli", "emergency stop of the running service, from any terminal"),
    "dashboard": ("hil.dashboard.cli", "the clinician's terminal dashboard (a client of the control socket)"),
    "doctor": (
        "hil.commissioning.doctor",
        "check this machine, the CAN interface and the drive; never changes anything",
    ),
    "calibrate": (
        "hil.commissioning.calibrate",
        "identify the robot's own J_n, k_t, B, F_S and m_R g r_R (no patient attached)",
    ),
    "patients": ("hil.patients.store", "list patients' parameter history (pseudonymous IDs)"),
    "export": (
        "hil.service.export",
        "session files to Parquet, CSV or MCAP, or a clinic's hive-partitioned Parquet dataset",
    ),
    "bridge": (
        "hil.service.bridge",
        "serve the control socket's snapshots live to Foxglove (WebSocket); a client, like the dashboard",
    ),
    "report": ("hil.service.report", "a session report (HTML + PDF) from the service's session file"),
    "config": (
        "hil.config.cli",
        "the shipped profiles (list, show), which config file a command reads, the schema",
    ),
    "safety-report": (
        "hil.commissioning.safety_report",
        "the safety evidence: hazard, detection, reaction, fault-matrix rows, worst case and margin",
    ),
    "completion": ("hil.completion", "print a shell completion script (bash or zsh)"),
}

#: Exit codes every command shares (argparse's 2 included).
COMMON_EXIT_CODES: dict[int, str] = {
    2: "bad arguments, or an optional package is missing (the message names the extra to install)",
    130: "interrupted (Ctrl-C)",
}

#: Each command's own exit codes (shown in its ``--help``; the CLI reference lists them too).
EXIT_CODES: dict[str, dict[int, str]] = {
    "paper": {0: "done", 1: "a bad option or output directory (the message names it)"},
    "sim-drive": {0: "stopped by SIGTERM/SIGINT", 1: "a bad config, or the bus cannot be opened"},
    "run": {
        0: "the run ended in IDLE (an orderly stop)",
        1: "a configuration or start-up error, before the drive is touched",
        3: "the run ended in FAULT or ESTOP (the summary says why)",
    },
    "demo": {
        0: "the service ended in IDLE",
        1: "a configuration or start-up error",
        3: "the service ended in FAULT or ESTOP",
        143: "stopped by a signal (128 + N: SIGTERM 143, SIGHUP 129); the children are stopped too",
    },
    "status": {
        0: "the service answered and is not in FAULT or ESTOP",
        1: "no service answered (not running, no permission on the socket, timeout)",
        3: "the service answered and is in FAULT or ESTOP",
    },
    "estop": {
        0: "the service accepted the e-stop",
        1: "no service answered: nothing was stopped (use the hardware e-stop)",
        4: "the service answered but refused (the reason is printed)",
    },
    "dashboard": {0: "the user quit (the service keeps running)", 1: "a bad option (socket, patient ID)"},
    "doctor": {0: "no line is FAIL (READY)", 1: "at least one line is FAIL (NOT READY), or a bad config"},
    "calibrate": {0: "the fit is written", 1: "refused or aborted (one line says why); nothing written"},
    "patients": {0: "done", 1: "no such patient, or a bad store or config"},
    "export": {
        0: "every session exported",
        1: "a session could not be read or written (named), or bad options",
    },
    "bridge": {0: "stopped by SIGTERM/SIGINT", 1: "a bad option"},
    "report": {0: "the report is written", 1: "the session cannot be read or the report not written"},
    "config": {0: "done", 1: "no such profile, or no config found (which)"},
    "safety-report": {0: "the report is written", 2: "the results or the hazard analysis cannot be read"},
    "completion": {0: "the script is printed"},
}

#: Commands that take ``--config`` from here when their module does not define it: the clients
#: (the config's ``control.socket_path``) and the data readers (its ``telemetry.data_dir``).
CONFIG_CLIENTS = ("status", "estop", "dashboard", "bridge", "export", "report")

#: Commands that read or write the data directory (``--data-dir``).
DATA_DIR_COMMANDS = ("run", "demo", "patients", "report", "export")

DATA_DIR_ENV = "REHAB_HIL_DATA_DIR"
"""What ``--data-dir`` sets for this process and its children (:func:`hil.config.loader.default_data_dir`)."""


def _missing_extra(err: ModuleNotFoundError) -> str | None:
    """One line naming the extra to install, when ``err`` is an optional package's absence."""
    from hil.extras import EXTRAS, missing_extra_message

    top = (err.name or "").split(".")[0]
    return missing_extra_message(top) if top in EXTRAS else None


def exit_code_epilog(name: str) -> str:
    """The ``Exit codes:`` block of a command's ``--help``."""
    codes = dict(EXIT_CODES.get(name, {}))
    for code, text in COMMON_EXIT_CODES.items():
        codes.setdefault(code, text)
    return "exit codes:\n" + "\n".join(f"  {c:<4d}{t}" for c, t in sorted(codes.items()))


def _has(parser: argparse.ArgumentParser, option: str) -> bool:
    return option in parser._option_string_actions


def _add_verbose(parser: argparse.ArgumentParser) -> None:
    """``-v`` on this parser and on every nested action (``hil config list -v``)."""
    if not _has(parser, "-v"):
        parser.add_argument(
            "-v",
            "--verbose",
            action="count",
            default=argparse.SUPPRESS,  # absent: the level given before the subcommand stands
            dest="sub_verbose",
            help="more logging (-v info, -vv debug); also accepted before the subcommand",
        )
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for nested in action.choices.values():
                _add_verbose(nested)


def add_common_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    """The options every subcommand shares, where its module does not define them itself."""
    _add_verbose(parser)
    if name in CONFIG_CLIENTS and not _has(parser, "--config"):
        parser.add_argument(
            "--config",
            default=None,
            metavar="FILE",
            help="the service's config (a file or a shipped profile's name): its control.socket_path "
            "and telemetry.data_dir are the defaults here",
        )
    if name in DATA_DIR_COMMANDS and not _has(parser, "--data-dir"):
        parser.add_argument(
            "--data-dir",
            default=None,
            metavar="DIR",
            help="the data directory (sessions/, patients/, reports/); beats the config's "
            "telemetry.data_dir (default: $REHAB_HIL_DATA_DIR, else ~/.local/share/rehab-hil)",
        )
    if _has(parser, "--json") and not _has(parser, "-o"):
        parser.add_argument(
            "-o",
            dest="output",
            default=None,
            metavar="PATH",
            help="write the JSON that --json prints to PATH instead of stdout (implies --json)",
        )


def _add_command(sub: Any, name: str, *, load: bool) -> argparse.ArgumentParser:
    module_name, help_text = COMMANDS[name]
    p: argparse.ArgumentParser = sub.add_parser(
        name,
        help=help_text,
        description=help_text,
        epilog=exit_code_epilog(name),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    if load:
        importlib.import_module(module_name).add_arguments(p)
        add_common_arguments(p, name)
    return p


def _top_parser() -> tuple[argparse.ArgumentParser, Any]:
    parser = argparse.ArgumentParser(
        prog="hil",
        description=__doc__.splitlines()[0] if __doc__ else None,
        epilog=exit_code_epilog(""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"rehab-hil {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser, sub


def _build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, str | None]:
    parser, sub = _top_parser()
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name in COMMANDS:
        _add_command(sub, name, load=name == chosen)
    return parser, chosen


def build_full_parser() -> argparse.ArgumentParser:
    """The whole tree, every subcommand's options loaded (the CLI reference, shell completion).

    Raises:
        ImportError: A subcommand's module cannot be imported (an extra is missing).
    """
    parser, sub = _top_parser()
    for name in COMMANDS:
        _add_command(sub, name, load=True)
    return parser


def journald_stderr() -> bool:
    """True when stderr is the journal's stream (systemd sets ``$JOURNAL_STREAM`` to its
    ``device:inode``), so log lines need no timestamp of their own: the journal adds one."""
    value = os.environ.get("JOURNAL_STREAM", "")
    dev, _, ino = value.partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


def log_format() -> str:
    """The log line format: plain under journald, with a timestamp elsewhere."""
    if journald_stderr():
        return "%(levelname)s %(name)s: %(message)s"
    return "%(asctime)s %(levelname)s %(name)s: %(message)s"


def _apply_config_defaults(args: argparse.Namespace) -> None:
    """``--config`` on a client or data reader: the socket and data directory it names."""
    if args.command not in CONFIG_CLIENTS or getattr(args, "config", None) is None:
        return
    from hil.config.discovery import resolve_config  # noqa: PLC0415
    from hil.config.loader import ControlConfig, TelemetryConfig, read_yaml, section  # noqa: PLC0415

    # a client needs only these two sections (each validated); a drive-less copy of the
    # service's file is enough on a clinician's PC
    src = str(resolve_config(args.config))
    doc = read_yaml(src)
    control = ControlConfig.from_mapping(section(doc, "control", source=src), source=src)
    telemetry = TelemetryConfig.from_mapping(section(doc, "telemetry", source=src), source=src)
    if hasattr(args, "socket") and args.socket is None and control.socket_path is not None:
        args.socket = control.socket_path
    if telemetry.data_dir is not None and getattr(args, "data_dir", None) is None:
        args.data_dir = telemetry.data_dir


@contextlib.contextmanager
def _data_dir_env(args: argparse.Namespace) -> Iterator[None]:
    """``--data-dir``: ``$REHAB_HIL_DATA_DIR`` for the command and the processes it starts."""
    data_dir = getattr(args, "data_dir", None)
    if data_dir is None:
        yield
        return
    path = Path(data_dir).expanduser()
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path} is not a directory", key="--data-dir")
    old = os.environ.get(DATA_DIR_ENV)
    os.environ[DATA_DIR_ENV] = str(path.resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(DATA_DIR_ENV, None)
        else:
            os.environ[DATA_DIR_ENV] = old


@contextlib.contextmanager
def _json_output(args: argparse.Namespace, command_owns_it: bool) -> Iterator[None]:
    """``-o PATH``: what ``--json`` prints goes to PATH (commands that do not handle it themselves)."""
    path = getattr(args, "output", None)
    if path is None or command_owns_it:
        yield
        return
    target = Path(path).expanduser()
    if not target.parent.is_dir():
        raise ConfigError(f"directory {target.parent} does not exist", key="-o")
    args.json = True
    with target.open("w", encoding="utf-8") as f:
        out: TextIO = f
        with contextlib.redirect_stdout(out):
            yield


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``hil`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser, chosen = _build_parser(argv)
    except ImportError as err:
        hint = _missing_extra(err) if isinstance(err, ModuleNotFoundError) else None
        print(f"hil: {hint}" if hint else f"hil: cannot load this command: {err}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    verbose = args.verbose + getattr(args, "sub_verbose", 0)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)], format=log_format()
    )
    if not args.command:
        parser.print_help()
        return 2
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        _apply_config_defaults(args)
        with _data_dir_env(args), _json_output(args, getattr(module, "HANDLES_OUTPUT", False)):
            return int(module.run(args) or 0)
    except MissingExtraError as err:
        print(f"hil {args.command}: {err}", file=sys.stderr)
        return 2
    except HilError as err:
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as err:
        hint = _missing_extra(err)
        if hint is None:
            raise
        print(f"hil {args.command}: {hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
