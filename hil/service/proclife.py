"""Process lifetime: nothing this project starts outlives the process that started it.

Two mechanisms, because either alone leaves a gap:

* :func:`die_with_parent` is the ``preexec_fn`` :func:`hil.service.launch.spawn` (the one
  launcher) gives every child: in the child, between fork and exec, it asks Linux for
  ``PR_SET_PDEATHSIG`` = SIGTERM, so the child is sent SIGTERM when its parent dies *for any
  reason*, SIGKILL included (nothing in the parent runs then). The signal is SIGTERM, not SIGKILL, so a ``hil run`` child still performs its orderly
  stop (lower the arm, disable the drive). Caveat from prctl(2): the signal follows the death
  of the parent *thread* that forked, so start children from a long-lived thread (the main
  thread, as everything here does). If the parent died before the prctl, the child exits at
  once. A child of a parent with threads calls :func:`die_with_parent_now` itself instead.
* :func:`terminate_on_signals` turns SIGTERM and SIGHUP (SIGINT already is) into an exception in
  the main thread, so the ``finally`` blocks that stop the children run: ``kill PID``, a
  systemd stop, a closed terminal and a test harness's ``terminate()`` then end the children
  as cleanly as Ctrl-C does.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import subprocess
from collections.abc import Callable
from types import FrameType
from typing import Any

PR_SET_PDEATHSIG = 1

_libc: Any = None


def _prctl() -> Any:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc.prctl


def parent_death_preexec(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child receive ``sig`` when this process dies.

    ``sig`` is the child's orderly stop, so the child gets its default disposition back: a parent
    started in the background by a non-interactive shell (``hil run &`` in a script) inherits
    SIGINT ignored and would pass that on, and a logger stopped by SIGINT would then run until
    the SIGKILL after the stop's timeout, losing what it had not written.

    Built in the parent (libc is looked up here, not in the forked child).
    """
    prctl = _prctl()
    parent = os.getpid()

    def preexec() -> None:
        signal.signal(sig, signal.SIG_DFL)
        prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the prctl took effect
            os._exit(1)

    return preexec


def die_with_parent() -> Callable[[], None]:
    """:func:`parent_death_preexec` with SIGTERM (the orderly stop of every child here)."""
    return parent_death_preexec(signal.SIGTERM)


def die_with_parent_now(parent_pid: int, sig: int = signal.SIGTERM) -> bool:
    """In a child that was started without :func:`parent_death_preexec`: ask for ``sig`` when
    the parent dies, from now on. For a parent with threads of its own, where a ``preexec_fn`` is
    unsafe (the forked child may wait for ever on a lock another thread held): the service starts
    its report children from its housekeeping thread and each calls this first.

    Args:
        parent_pid: The parent's pid as the parent saw it (passed on the command line): if this
            process's parent is another by now, the parent died before the request took effect.

    Returns:
        False when the parent is already gone (the caller ends at once), else True. Without
        ``prctl`` (not Linux) only that check is made.
    """
    try:
        _prctl()(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        pass
    return os.getppid() == parent_pid


def stop_child(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> int:
    """End a child: ``sig`` (its orderly stop), wait up to ``timeout_s``, then SIGKILL and wait
    again. Idempotent: a child that has already exited is only reaped. Its pipes are the
    caller's to close.

    Returns:
        The exit code (negative: ended by that signal).
    """
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    return proc.returncode


class Terminated(BaseException):
    """SIGTERM or SIGHUP arrived (raised in the main thread by :func:`terminate_on_signals`).

    A BaseException, like KeyboardInterrupt, so that ``except Exception`` does not swallow it.

    Attributes:
        signum: The signal.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = signum


def terminate_on_signals(signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGHUP)) -> Callable[[], None]:
    """Raise :class:`Terminated` in the main thread on these signals; returns a function that
    restores the previous handlers. A second signal while the first is being handled is
    ignored (the cleanup is already running)."""
    old: dict[int, Any] = {}
    fired = [False]

    def handler(signum: int, frame: FrameType | None) -> None:  # noqa: ARG001
        if fired[0]:
            return
        fired[0] = True
        raise Terminated(signum)

    for s in signals:
        old[s] = signal.signal(s, handler)

    def restore() -> None:
        for s, h in old.items():
            try:
                signal.signal(s, h)
            except (ValueError, TypeError):
                pass

    return restore


__all__ = [
    "PR_SET_PDEATHSIG",
    "Terminated",
    "die_with_parent",
    "die_with_parent_now",
    "parent_death_preexec",
    "stop_child",
    "terminate_on_signals",
]
