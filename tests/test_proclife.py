"""hil.service.proclife.stop_child: the one way a child is ended (signal, wait, then SIGKILL)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from hil.service.proclife import stop_child

# prints "ready" once its handler is in place, so that the signal cannot arrive before it
_IGNORES = "import signal, sys, time; signal.signal(signal.{sig}, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"


def _child(code: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
    return proc


def test_a_child_that_obeys_ends_by_the_signal_given() -> None:
    # the child takes SIGINT's default handler itself: this test may run under a shell that
    # started it in the background with SIGINT ignored (inherited)
    proc = _child(
        "import signal, time; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "print('ready', flush=True); time.sleep(60)"
    )
    try:
        t0 = time.monotonic()
        assert (
            stop_child(proc, signal.SIGINT, timeout_s=30.0) == -signal.SIGINT
        )  # Python re-raises it at exit
        assert time.monotonic() - t0 < 30.0  # ended by the signal, not by the SIGKILL after the timeout
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]


def test_a_child_that_ignores_the_signal_is_killed_after_the_timeout() -> None:
    proc = _child(_IGNORES.format(sig="SIGTERM"))
    try:
        t0 = time.monotonic()
        assert stop_child(proc, signal.SIGTERM, timeout_s=0.3) == -signal.SIGKILL
        assert time.monotonic() - t0 >= 0.3
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]


def test_stopping_an_ended_child_again_returns_its_code() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    proc.wait()
    assert stop_child(proc) == 3
    assert stop_child(proc) == 3


def test_parent_death_preexec_gives_the_child_its_stop_signal_back() -> None:
    """A service started as ``hil run &`` from a script has SIGINT ignored, and its children
    inherit that: the CAN trace logger, stopped by SIGINT, then ran until the SIGKILL and lost
    its trace. The preexec restores the stop signal's default in the child."""
    from hil.service.proclife import parent_death_preexec

    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a background job of a script
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(60)"],
            stdout=subprocess.PIPE,
            preexec_fn=parent_death_preexec(signal.SIGINT),
        )
    finally:
        signal.signal(signal.SIGINT, old)
    try:
        assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
        assert stop_child(proc, signal.SIGINT, timeout_s=10.0) == -signal.SIGINT
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]
