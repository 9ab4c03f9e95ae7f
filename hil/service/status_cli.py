"""``hil status``: one snapshot of the running service, for a terminal without the dashboard
and for scripts.

    hil status [--socket PATH] [--config FILE] [--json] [-o PATH] [--timeout S]

It connects to the control socket, asks ``get_status`` once and closes: it never subscribes and
sends no command that moves anything, so it is safe to run beside the dashboard and from cron or
a monitoring probe. Without ``--json`` it prints a few lines in engineering units (the lab
engineer's view); with ``--json`` the whole snapshot as one JSON object (the fields are in the
control-protocol reference, docs/reference/protocol.md).

Exit codes: 0 the service answered and is not in FAULT or ESTOP; 3 it answered and is in FAULT
or ESTOP (the reason is printed); 1 no service answered (not running, permission, timeout).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

EXIT_OK = 0
EXIT_UNREACHABLE = 1
EXIT_SAFE_STATE = 3

EXIT_CODES = {
    EXIT_OK: "the service answered and is not in FAULT or ESTOP",
    EXIT_UNREACHABLE: "no service answered (not running, no permission on the socket, timeout)",
    EXIT_SAFE_STATE: "the service answered and is in FAULT or ESTOP",
}


def add_socket_arguments(parser: argparse.ArgumentParser) -> None:
    """``--socket`` and ``--timeout``, shared with ``hil estop``."""
    from hil.service.control_client import default_socket_path  # noqa: PLC0415

    parser.add_argument(
        "--socket",
        metavar="PATH",
        default=None,
        help=f"the service's control socket (default: --config's control.socket_path, else {default_socket_path()})",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="give up after S seconds without an answer (default 2)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil status``."""
    add_socket_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the whole snapshot as one JSON object")


def _deg(rad: Any) -> str:
    if not isinstance(rad, (int, float)) or not math.isfinite(rad):
        return "--"
    return f"{math.degrees(rad):+.1f} deg ({rad:+.4f} rad)"


def format_status(snap: dict[str, Any]) -> list[str]:
    """The human-readable lines of ``hil status`` (engineering units)."""
    ex = snap.get("exercise") or {}
    sess = snap.get("session") or {}
    loop = snap.get("loop") or {}
    bus = snap.get("bus") or {}
    lines = [
        f"state      {str(snap.get('state', '?')).upper()}: {snap.get('state_reason', '')}",
        f"angle      {_deg(snap.get('theta_rad'))}, target {_deg(snap.get('theta_ref_rad'))}",
        f"exercise   {'running' if ex.get('running') else 'paused' if ex.get('paused') else 'not running'}, "
        f"repetitions {ex.get('rep_done', 0)} of {ex.get('rep_planned', '?')}",
        f"support    {100.0 * float(snap.get('support_level') or 0.0):.0f} %, feed-forward "
        f"{'on' if snap.get('ff_active') else 'off'} ({snap.get('ff_status', '')})",
        f"session    {sess.get('patient_id') or 'none'}",
        f"loop       {loop.get('rate_hz', 0.0):.0f} Hz, {loop.get('missed', 0)} missed of {loop.get('ticks', 0)}",
        f"drive      {bus.get('drive_phase', '?')}, statusword 0x{int(bus.get('statusword') or 0):04X}",
    ]
    est = (snap.get("estimates") or {}).get(snap.get("ff_estimator") or "")
    if est:
        lines.insert(
            4,
            f"estimate   {snap.get('ff_estimator')}: J_H {est.get('j_h_kgm2', float('nan')):.4f} kg m^2, "
            f"m_H g r_H {est.get('g_h_nm', float('nan')):.3f} Nm",
        )
    return lines


def run(args: argparse.Namespace) -> int:
    """Run ``hil status``; returns the exit code (module docstring)."""
    from hil.errors import HilError  # noqa: PLC0415
    from hil.service.control_client import ControlClient  # noqa: PLC0415

    try:
        with ControlClient(args.socket, timeout_s=args.timeout) as client:
            reply = client.request("get_status", timeout_s=args.timeout)
    except (HilError, OSError) as err:
        print(f"hil status: {err}", file=sys.stderr)
        return EXIT_UNREACHABLE
    snap = dict(reply.get("data") or {})
    if not reply.get("ok"):
        print(f"hil status: refused: {reply.get('reason', '')}", file=sys.stderr)
        return EXIT_UNREACHABLE
    if args.json:
        print(json.dumps(snap, sort_keys=True))
    else:
        print("\n".join(format_status(snap)))
    return EXIT_SAFE_STATE if snap.get("state") in ("fault", "estop") else EXIT_OK


__all__ = ["EXIT_CODES", "add_arguments", "add_socket_arguments", "format_status", "run"]
