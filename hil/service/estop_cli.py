"""``hil estop``: the emergency stop of the running service, from any terminal or script.

    hil estop [--socket PATH] [--config FILE] [--json] [--timeout S]

A one-shot client (:func:`hil.service.control_client.send_estop`): connect, send ``estop``, wait
for the reply, close. The service keeps slots for it beyond its ordinary clients, so it gets
through when a dashboard (or a flood) holds every other connection, and it is never rate-limited.
On ESTOP the drive's quick stop holds the arm; ``ack_fault`` (the dashboard's key ``a``) releases it.

Exit codes: 0 the service accepted the e-stop; 1 no service answered (nothing is stopped: use the
hardware e-stop); 4 the service answered but refused (the reason is printed).
"""

from __future__ import annotations

import argparse
import json
import sys

from hil.service.status_cli import add_socket_arguments

EXIT_OK = 0
EXIT_UNREACHABLE = 1
EXIT_REFUSED = 4

EXIT_CODES = {
    EXIT_OK: "the service accepted the e-stop",
    EXIT_UNREACHABLE: "no service answered: nothing was stopped (use the hardware e-stop)",
    EXIT_REFUSED: "the service answered but refused (the reason is printed)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil estop``."""
    add_socket_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the service's reply as one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run ``hil estop``; returns the exit code (module docstring)."""
    from hil.errors import HilError  # noqa: PLC0415
    from hil.service.control_client import send_estop  # noqa: PLC0415

    try:
        reply = send_estop(args.socket, timeout_s=args.timeout)
    except (HilError, OSError) as err:
        print(f"hil estop: NOT STOPPED: {err}; use the hardware e-stop", file=sys.stderr)
        return EXIT_UNREACHABLE
    if args.json:
        print(json.dumps(reply, sort_keys=True))
    if not reply.get("ok"):
        print(f"hil estop: refused: {reply.get('reason', '')}", file=sys.stderr)
        return EXIT_REFUSED
    if not args.json:
        print(f"hil estop: e-stop accepted{': ' + reply['reason'] if reply.get('reason') else ''}")
    return EXIT_OK


__all__ = ["EXIT_CODES", "add_arguments", "run"]
