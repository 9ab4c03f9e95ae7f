"""``hil dashboard [--socket PATH] [--patient ID]``: the clinician's terminal dashboard.

Precedence: defaults, then the command line. The socket defaults to the deployed service's
(:func:`hil.service.control_client.default_socket_path`, the one rule both sides use). Session
reports are made by the service (``hil report``); the dashboard prints the paths the service announced.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hil.core import validate
from hil.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the dashboard's options to ``parser``."""
    from hil.dashboard.client import default_socket_path  # noqa: PLC0415

    parser.add_argument(
        "--socket",
        metavar="PATH",
        default=None,
        help=f"the service's control socket (default: {default_socket_path()})",
    )
    parser.add_argument(
        "--patient",
        metavar="ID",
        default=None,
        help="pseudonymous patient ID: starts a session for it if none is open",
    )
    parser.add_argument(
        "--rate-hz", type=float, default=20.0, help="snapshot rate to subscribe at, 1..50 Hz (default 20)"
    )
    parser.add_argument(
        "--view",
        choices=("clinician", "engineer"),
        default="clinician",
        help="the view to start in (default clinician; the key v switches)",
    )
    parser.add_argument(
        "--window-s", type=float, default=10.0, help="time span of the angle plot, s (default 10)"
    )
    parser.add_argument(
        "--language",
        choices=("en", "de"),
        default=None,
        help="the language of the clinician's texts (default: $HIL_LANGUAGE, the site's, else en)",
    )
    parser.add_argument(
        "--nice",
        type=int,
        default=10,
        help="raise the dashboard's nice value by this much (0..19, default 10): on a "
        "small machine the loop gets the CPU first",
    )


def run(args: argparse.Namespace) -> int:
    """Run the dashboard until the user quits; returns the exit code.

    Raises:
        ConfigError: a bad option (patient ID, rate, window).
    """
    patient = args.patient
    if patient is not None:
        from hil.core.patient_id import validate_patient_id  # noqa: PLC0415  (the one rule for pseudonyms)

        patient = validate_patient_id(patient)
    validate.in_range("--rate-hz", args.rate_hz, 1.0, 50.0, unit="Hz")
    validate.in_range("--window-s", args.window_s, 1.0, 600.0, unit="s")
    nice = int(validate.in_range("--nice", args.nice, 0, 19))
    if nice:
        try:
            os.nice(nice)
        except OSError as err:  # not fatal: say so once
            print(f"hil dashboard: cannot lower its priority ({err}); continuing", file=sys.stderr)
    from hil.extras import require  # noqa: PLC0415

    require("textual")  # before the terminal check: a missing extra is the first thing to fix
    from hil.i18n import LANGUAGE_ENV, set_language  # noqa: PLC0415

    try:
        set_language(getattr(args, "language", None))
    except ValueError as err:
        raise ConfigError(str(err), key=f"--language / ${LANGUAGE_ENV}") from None
    if not sys.stdout.isatty():
        raise ConfigError("the dashboard needs a terminal (stdout is not a TTY)", key="stdout")
    from hil.dashboard.app import DashboardApp  # noqa: PLC0415
    from hil.dashboard.client import default_socket_path  # noqa: PLC0415

    app = DashboardApp(
        Path(args.socket) if args.socket else default_socket_path(),
        patient_id=patient,
        rate_hz=args.rate_hz,
        view=args.view,
        window_s=args.window_s,
    )
    code = app.run()
    for path in app.reports:
        print(f"session report (made by the service): {path}")
    return int(code or 0)
