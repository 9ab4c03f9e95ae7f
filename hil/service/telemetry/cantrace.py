"""The raw CAN trace, recorded with python-can's own loggers (.asc, .blf, .log, .csv, .trc, ...).

Two ways, for two kinds of bus:

* :func:`start_can_trace_process` runs ``python -m can.logger`` as a separate process on the
  same bus: zero cost to the loop (for socketcan and udp_multicast, whose frames another socket
  or group member sees); :func:`stop_can_trace_process` stops it cleanly.
* :class:`CanTraceRecorder` takes the frames the service hands it (one deque append per frame
  on the tick, the logger in a thread of its own): for any bus, the in-process ``virtual`` too.

Nothing here touches the session file: the trace is a file of its own, in python-can's formats.
"""

from __future__ import annotations

import collections
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from hil.errors import InitializationError, NotAvailableError
from hil.service.proclife import parent_death_preexec, stop_child

log = logging.getLogger(__name__)


class CanTraceRecorder:
    """Record a raw CAN trace with python-can's ``can.Logger`` (.asc, .blf, .log, .csv, .trc...)
    from a thread of its own.

    The service calls :meth:`on_message` (or :meth:`on_frame`) for every frame it received or
    sent; that is one bounded ``deque.append`` and no I/O. The thread builds the ``can.Message``
    (for :meth:`on_frame`) and hands it to ``can.Logger``. Measured on this 2-core VM
    (``tools/bench_loop.py``, ``can_trace_cost``): enqueue 0.5-1.7 us per frame on the tick;
    the writer thread 5-9 us per frame (BLF ~5, ASC ~6, .log ~7, CSV ~8). At 1 kHz with ~3
    frames per tick that is 15-27 ms of CPU per second on another thread, which competes with
    the loop for a core and for the GIL: keep it off unless the raw trace is needed.

    Frames are kept by reference: a caller that reuses and mutates ``can.Message`` objects must
    pass copies (or use :meth:`on_frame`, which stores the bytes).

    Args:
        path: Trace file; the suffix picks the format (python-can ``can.Logger``).
        max_queue: Frames buffered before new ones are dropped (counted in ``dropped``).

    Raises:
        InitializationError: python-can cannot open a logger for that file.
    """

    def __init__(self, path: str | Path, *, max_queue: int = 100_000) -> None:
        import can  # python-can is a hard dependency; imported here: importing telemetry stays light

        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._logger = can.Logger(str(self.path))
        except (ValueError, OSError) as err:
            raise InitializationError(f"cannot open CAN trace {self.path}: {err}") from err
        self._can = can
        self._q: collections.deque[Any] = collections.deque()
        self._max = max_queue
        self.dropped = 0
        self.written = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-trace", daemon=True)
        self._thread.start()

    def on_message(self, msg: Any) -> None:
        """Queue a ``can.Message`` (tick-safe: one deque append)."""
        if len(self._q) >= self._max:
            self.dropped += 1
            return
        self._q.append(msg)

    def on_frame(
        self,
        timestamp_s: float,
        arbitration_id: int,
        data: bytes | bytearray,
        *,
        is_rx: bool = True,
        channel: Any = None,
    ) -> None:
        """Queue a frame given as fields (stores ``bytes(data)``; the Message is built off the tick)."""
        if len(self._q) >= self._max:
            self.dropped += 1
            return
        self._q.append((timestamp_s, arbitration_id, bytes(data), is_rx, channel))

    def _run(self) -> None:
        can = self._can
        while True:
            stopping = self._stop.wait(0.05)
            while self._q:
                item = self._q.popleft()
                if isinstance(item, tuple):
                    ts, aid, data, is_rx, ch = item
                    item = can.Message(
                        timestamp=ts,
                        arbitration_id=aid,
                        data=data,
                        is_rx=is_rx,
                        is_extended_id=aid > 0x7FF,
                        channel=ch,
                    )
                try:
                    self._logger.on_message_received(item)
                    self.written += 1
                except Exception:  # a logger error must never kill the service
                    log.exception("CAN trace: logger failed; trace stopped")
                    self._q.clear()
                    return
            if stopping:
                return

    def close(self, timeout_s: float = 5.0) -> None:
        """Flush the queue and close the trace file. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout_s)
        try:
            self._logger.stop()
        except Exception:  # pragma: no cover - defensive
            log.exception("CAN trace: error closing %s", self.path)

    def __enter__(self) -> CanTraceRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_can_trace_process(
    path: str | Path,
    *,
    interface: str,
    channel: str,
    bitrate_bps: int | None = None,
    port: int | None = None,
    ready_timeout_s: float = 10.0,
) -> subprocess.Popen[bytes]:
    """Record the raw bus with python-can's own ``can.logger`` in a *separate process*.

    This is the zero-cost way to trace from the loop's point of view: the logger opens its own
    bus on the same interface/channel (a second SocketCAN socket, or another member of the
    udp_multicast group) and sees every frame on the wire, including the ones the service
    sends, while the service process does nothing extra (no GIL sharing, no enqueue). The
    format follows the suffix (.asc, .blf, .log, .csv, .trc, ...). ``virtual`` buses are
    in-process only and cannot be traced this way: use :class:`CanTraceRecorder` there.

    Args:
        path: Trace file.
        interface: python-can interface ("socketcan", "udp_multicast").
        channel: Channel ("can0", "vcan0", or the multicast group address).
        bitrate_bps: Bitrate, for interfaces that take one.
        port: UDP port of a udp_multicast bus (None: python-can's default / ``CAN_CONFIG``).
        ready_timeout_s: How long to wait for the logger to report its bus connected (s).

    Returns:
        The logger process; stop it with :func:`stop_can_trace_process`.

    Raises:
        NotAvailableError: ``virtual`` was asked for.
        InitializationError: The logger did not start (its stderr is quoted).
    """
    if interface == "virtual":
        raise NotAvailableError("a virtual bus exists only inside one process; use CanTraceRecorder there")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "can.logger", "-i", interface, "-c", str(channel), "-f", str(p)]
    if bitrate_bps is not None:
        cmd += ["-b", str(int(bitrate_bps))]
    if port is not None:
        cmd += ["--bus-kwargs", f"port={int(port)}"]  # python-can >= 4.5
    # its own session (a Ctrl-C to the service does not cut the trace short), and SIGINT -- the
    # logger's clean stop -- if the service dies without stopping it
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        preexec_fn=parent_death_preexec(signal.SIGINT),
    )
    deadline = time.monotonic() + ready_timeout_s
    assert proc.stdout is not None
    seen = b""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
            raise InitializationError(f"CAN trace logger exited ({proc.returncode}): {err.strip()[-400:]}")
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r:
            seen += os.read(proc.stdout.fileno(), 4096)
            if b"Connected to" in seen:
                log.info("raw CAN trace of %s/%s to %s (pid %d)", interface, channel, p, proc.pid)
                return proc
    proc.send_signal(signal.SIGKILL)
    proc.wait(5)
    raise InitializationError(
        f"CAN trace logger did not connect to {interface}/{channel} within {ready_timeout_s} s"
    )


def stop_can_trace_process(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> int:
    """Stop a logger from :func:`start_can_trace_process` cleanly (SIGINT: it flushes and closes
    the file), killing it after ``timeout_s``. Returns its exit code. Idempotent."""
    rc = stop_child(proc, signal.SIGINT, timeout_s)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()
    return rc
