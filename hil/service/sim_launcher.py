"""Start the simulated drive as a separate process (for other code and for tests).

:func:`start_sim_drive_process` runs ``python -m hil.cli sim-drive ...`` and returns once the
drive has printed its ready line (booted, SDO server answering); :func:`stop_process` ends it
(SIGTERM, then SIGKILL). The child is started by :func:`hil.service.launch.spawn`: it gets
SIGTERM if this process dies first, however it dies, so no drive is orphaned. The child's stderr
goes to a temporary file whose tail is put into the error when the drive fails to start; its path
is ``proc.stderr_path``.
"""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from hil.errors import InitializationError

READY_PREFIX = "sim-drive ready:"


def start_sim_drive_process(
    config_path: str | os.PathLike[str] | None,
    *,
    interface: str,
    channel: str,
    node_id: int = 1,
    lockstep: bool = False,
    extra_args: Sequence[str] = (),
    ready_timeout_s: float = 10.0,
) -> subprocess.Popen[str]:
    """Start ``hil sim-drive`` and wait until it is ready.

    Args:
        config_path: YAML file with ``bus:``/``sim:`` sections, or None for the defaults.
        interface: python-can interface (``socketcan``, ``udp_multicast``).
        channel: Channel (``vcan0``, a multicast group).
        node_id: CANopen node id.
        lockstep: Pass ``--lockstep``.
        extra_args: More command-line arguments (e.g. ``["--period-s", "0.002"]``).
        ready_timeout_s: How long to wait for the ready line.

    Returns:
        The running process (stdout is a pipe that carries nothing more after the ready line
        until the exit summary).

    Raises:
        InitializationError: The process exited or did not become ready in time; the message
            holds the tail of its stderr.
    """
    from hil.service.launch import REPO_ROOT, sim_drive_argv, spawn

    cmd = sim_drive_argv(
        config_path,
        interface=interface,
        channel=channel,
        node_id=node_id,
        lockstep=lockstep,
        extra=extra_args,
    )
    # spawn: the drive never outlives this process, however it ends (SIGKILL included).
    # The child keeps its own copy of the stderr file; delete=False keeps the file for its tail.
    with tempfile.NamedTemporaryFile(prefix="sim-drive-", suffix=".stderr", delete=False) as err_file:
        proc = spawn(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True, cwd=REPO_ROOT)
    proc.stderr_path = err_file.name  # type: ignore[attr-defined]
    assert proc.stdout is not None
    deadline = time.monotonic() + ready_timeout_s
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                stop_process(proc)
                raise InitializationError(
                    f"simulated drive not ready after {ready_timeout_s:g} s: "
                    f"{' '.join(cmd)}\n{_tail(err_file.name)}"
                )
            if not sel.select(left):
                continue
            line = proc.stdout.readline()
            if line.startswith(READY_PREFIX):
                return proc
            if line == "":  # EOF: the process ended
                code = proc.wait(5.0)
                raise InitializationError(
                    f"simulated drive exited with code {code} before it was ready: "
                    f"{' '.join(cmd)}\n{_tail(err_file.name)}"
                )
    finally:
        sel.close()


def stop_process(proc: subprocess.Popen[str], timeout_s: float = 5.0) -> int:
    """End ``proc``: SIGTERM, wait up to ``timeout_s``, then SIGKILL. Idempotent.

    Returns:
        The exit code (negative: killed by that signal).
    """
    from hil.service.proclife import stop_child

    stop_child(proc, signal.SIGTERM, timeout_s)
    for stream in (proc.stdout, proc.stdin):
        if stream is not None:
            stream.close()
    path = getattr(proc, "stderr_path", None)
    if path and os.path.exists(path) and proc.returncode == 0:
        os.unlink(path)
    return proc.returncode


def _tail(path: str, n: int = 20) -> str:
    try:
        lines = Path(path).read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


__all__ = ["start_sim_drive_process", "stop_process", "READY_PREFIX"]
