"""Starting this project's child processes: one launcher for every child, and its command lines.

:func:`spawn` is the one place a child process is started from the main thread of a parent (the
demo, the fault matrix, the soak, the dashboard load, tests): the child gets SIGTERM when its
parent dies however it dies (``PR_SET_PDEATHSIG``, :func:`hil.service.proclife.die_with_parent`),
its stdin is ``/dev/null`` unless given, and by default it imports this same tree (the repository
root first on ``PYTHONPATH``), so a parent never runs its children on another checkout's code.
:func:`hil_run_argv` and :func:`sim_drive_argv` build the command lines of ``hil run`` and
``hil sim-drive``: ``spawn(hil_run_argv(cfg, socket=...), stderr=log)`` starts a service.

Stopping a child stays with :func:`hil.service.proclife.stop_child` (and
:func:`hil.service.sim_launcher.stop_process` for a drive started by
:func:`hil.service.sim_launcher.start_sim_drive_process`, which waits for its ready line).

A parent with threads of its own must not use a ``preexec_fn`` (the child between fork and exec
may deadlock on a lock another thread held): the service starts its report children without one
and each child asks for the signal itself (:func:`hil.service.proclife.die_with_parent_now`).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

REPO_ROOT = Path(__file__).resolve().parent.parent.parent
"""The checkout (or installed tree) this module belongs to: what a child imports by default."""

_Stream = int | IO[Any] | None


def hil_argv(verb: str, *args: str) -> list[str]:
    """``python -m hil.cli VERB ARGS...`` with this interpreter."""
    return [sys.executable, "-m", "hil.cli", verb, *args]


def hil_run_argv(
    config: str | os.PathLike[str],
    *,
    socket: str | os.PathLike[str] | None = None,
    summary_json: str | os.PathLike[str] | None = None,
    duration_s: float | None = None,
    lockstep: bool = False,
    data_dir: str | os.PathLike[str] | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """The command line of ``hil run``.

    Args:
        config: The service's YAML file (``--config``).
        socket: The control socket (``--socket``), or None for the config's or the default.
        summary_json: Where the run summary goes (``-o``), or None for none.
        duration_s: ``--duration`` in seconds (written as given), or None to run until stopped.
        lockstep: Pass ``--lockstep``.
        data_dir: ``--data-dir``, or None for the config's.
        extra: More arguments, last.
    """
    cmd = hil_argv("run", "--config", str(config))
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if summary_json is not None:
        cmd += ["-o", str(summary_json)]
    if socket is not None:
        cmd += ["--socket", str(socket)]
    if lockstep:
        cmd.append("--lockstep")
    if data_dir is not None:
        cmd += ["--data-dir", str(data_dir)]
    return cmd + list(extra)


def sim_drive_argv(
    config: str | os.PathLike[str] | None,
    *,
    interface: str,
    channel: str,
    node_id: int | None = None,
    lockstep: bool = False,
    extra: Sequence[str] = (),
) -> list[str]:
    """The command line of ``hil sim-drive``.

    Args:
        config: YAML file with ``bus:``/``sim:`` sections (``--config``), or None for the defaults.
        interface: python-can interface (``--bus``: ``socketcan``, ``udp_multicast``, ``virtual``).
        channel: Channel (``--channel``: ``vcan0``, a multicast group).
        node_id: CANopen node id (``--node-id``), or None for the config's ``sim.node_id``.
        lockstep: Pass ``--lockstep``.
        extra: More arguments, last (e.g. ``["--period-s", "0.002"]``).
    """
    cmd = hil_argv("sim-drive", "--bus", interface, "--channel", channel)
    if node_id is not None:
        cmd += ["--node-id", str(node_id)]
    if config is not None:
        cmd += ["--config", str(config)]
    if lockstep:
        cmd.append("--lockstep")
    return cmd + list(extra)


def child_env(env: Mapping[str, str] | None = None, *, same_tree: bool = True) -> dict[str, str]:
    """``env`` (default: this process's environment), with :data:`REPO_ROOT` first on
    ``PYTHONPATH`` when ``same_tree``."""
    out = dict(os.environ if env is None else env)
    if same_tree:
        old = out.get("PYTHONPATH")
        out["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + old if old else "")
    return out


def spawn(
    argv: Sequence[str],
    *,
    stdin: _Stream = subprocess.DEVNULL,
    stdout: _Stream = None,
    stderr: _Stream = None,
    cwd: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    text: bool = False,
    new_session: bool = False,
    stop_signal: int = signal.SIGTERM,
    same_tree: bool = True,
) -> subprocess.Popen[Any]:
    """Start a child that never outlives this process. Call it from the main thread.

    Args:
        argv: The command line (:func:`hil_run_argv`, :func:`sim_drive_argv`, or any other).
        stdin, stdout, stderr: As for :class:`subprocess.Popen` (stdin: ``/dev/null``).
        cwd: The child's working directory, or None for this process's.
        env: The child's environment (default: this process's), see :func:`child_env`.
        text: Text-mode pipes.
        new_session: Start the child in a session (and process group) of its own, so that a
            signal to the group reaches it and its own children.
        stop_signal: What the child gets when this process dies: its orderly stop (SIGTERM; a
            logger that flushes on SIGINT gets SIGINT).
        same_tree: Put :data:`REPO_ROOT` first on the child's ``PYTHONPATH``. False for a child
            that must import another checkout (a benchmark of an older tree).
    """
    from hil.service.proclife import parent_death_preexec

    return subprocess.Popen(
        list(argv),
        stdin=stdin,
        stdout=stdout,
        stderr=stderr,
        cwd=None if cwd is None else str(cwd),
        env=child_env(env, same_tree=same_tree),
        text=text,
        start_new_session=new_session,
        preexec_fn=parent_death_preexec(stop_signal),
    )


__all__ = [
    "REPO_ROOT",
    "child_env",
    "hil_argv",
    "hil_run_argv",
    "sim_drive_argv",
    "spawn",
]
