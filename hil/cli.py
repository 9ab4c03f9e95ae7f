"""The ``hil`` command. Subcommands live in their own modules and are imported lazily, so
``hil doctor`` works on a machine where, say, textual is missing.

Each module in :data:`COMMANDS` provides ``add_arguments(parser: argparse.ArgumentParser)`` and
``run(args: argparse.Namespace) -> int`` (the process exit code).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hil import __version__
from hil.errors import HilError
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
}


def _missing_extra(err: ModuleNotFoundError) -> str | None:
    """One line naming the extra to install, when ``err`` is an optional package's absence."""
    from hil.extras import EXTRAS, missing_extra_message

    top = (err.name or "").split(".")[0]
    return missing_extra_message(top) if top in EXTRAS else None


def _build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, str | None]:
    parser = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"rehab-hil {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(p)
    return parser, chosen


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
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.command:
        parser.print_help()
        return 2
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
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
