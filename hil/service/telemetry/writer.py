"""The session writer: a thread that drains the ring into an append-only, fsync'd session file.

:class:`SessionWriter` writes the header (:func:`.codec.encode_header`) and fsyncs it and its
directory before the first chunk, then appends one chunk per write, each fsync'd, so a crash
can only tear the last one. Events (:meth:`SessionWriter.log_event`) reach the file before the
chunk holding the record they are stamped with. :func:`session_bytes_per_s` and
:func:`check_free_space` plan a recording before it starts. The format is in :mod:`.codec`.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import shutil
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import ConfigError, InitializationError, OperationError
from hil.service.telemetry.codec import (
    CHUNK_HEAD,
    CRC,
    FORMAT_VERSION,
    KIND_END,
    KIND_EVENT,
    KIND_RECORDS,
    encode_chunk,
    encode_header,
    encode_json,
    encode_records,
    utc_now_iso,
)
from hil.service.telemetry.layout import RecordLayout
from hil.service.telemetry.ring import TelemetryRing

log = logging.getLogger(__name__)


def session_bytes_per_s(layout: RecordLayout, rate_hz: float, chunk_records: int) -> float:
    """Upper bound on the bytes a session file grows by per second of recording (records
    uncompressed, plus chunk framing): the free-space check plans with it.

    With the default fields a record is about 300 bytes uncompressed: about 1.1 GB an hour at
    1 kHz. Format 2's compressed chunks measure about a third of that
    (``tools/bench_session_size.py``), so the check errs on the safe side.
    """
    per_chunk = CHUNK_HEAD.size + CRC.size
    return rate_hz * (layout.record_size + per_chunk / max(1, chunk_records))


def check_free_space(directory: str | Path, need_bytes: float, *, what: str = "session") -> int:
    """Refuse to start a recording that cannot fit.

    Returns:
        The free bytes (for the log).

    Raises:
        InitializationError: Fewer than ``need_bytes`` are free for this user in ``directory``.
    """
    st = os.statvfs(directory)
    free = st.f_bavail * st.f_frsize
    if free < need_bytes:
        raise InitializationError(
            f"not enough free space for the {what} in {directory}: {free / 1e6:.1f} MB free, "
            f"{need_bytes / 1e6:.1f} MB needed (telemetry.min_free_s of recording, or the run's --duration); "
            f"free some space or point telemetry.data_dir elsewhere"
        )
    return free


@dataclass(frozen=True)
class WriterStats:
    """Counters of a :class:`SessionWriter`.

    Attributes:
        records_written: Records durably written (fsync'd).
        chunks_written: Chunks written (all kinds).
        bytes_written: File size after the last chunk (bytes).
        ring_overflow: Records the tick dropped because the ring was full.
        events_dropped: Events dropped because the event queue was full.
        max_fsync_s: Longest write+fsync of a chunk (s).
        error: Text of the error that stopped the writer, or "".
    """

    records_written: int
    chunks_written: int
    bytes_written: int
    ring_overflow: int
    events_dropped: int
    max_fsync_s: float
    error: str


class SessionWriter:
    """Thread draining a :class:`TelemetryRing` into an append-only, fsync'd session file.

    Args:
        path: Session file to create (must not exist; parent directories are created 0o750).
        ring: The ring the tick writes into.
        metadata: Free JSON metadata for the header (config, patient id, estimators, ...).
        chunk_records: Write a chunk as soon as this many records are pending, >= 1.
        chunk_period_s: ... or at least this often when anything is pending (s), > 0.
            A crash loses at most about one chunk: min(chunk_records, chunk_period_s x rate).
        fsync: fsync each chunk (turn off only for throw-away benchmarks).
        max_events: Bound of the event queue.
        format_version: 2 (compressed, per-field storage dtypes) or 1 (the old all-float64
            format: benchmarks and tests of old readers).
        warn_bytes: Log a warning each time the file grows past another multiple of this
            (bytes; None: never). The file is not rotated: a later part could not be replayed
            on its own, because the estimators' state is not in a header.
        min_free_bytes: Log a warning when the file system has less free space than this
            (checked at most every 10 s; None: never).
        created_at: The header's ISO-8601 UTC creation time (default: now; tests and tools that
            rewrite a session give its own).

    Attributes:
        chunk_costs_s: ``(encode_s, write_fsync_s)`` of the last 100 000 record chunks.
        write_fn: The function that writes bytes to the file descriptor, ``os.write`` (the
            default). A documented test seam: a test passes one that raises
            ``OSError(ENOSPC)`` after some bytes to stand for a full disk where it cannot mount a
            small tmpfs. The product always uses ``os.write``.

    Storage failures are never silent: any error that stops the writer is logged at once, kept
    in :attr:`error`, and reported by :meth:`recording_status` (``ok``, ``error``,
    ``records_lost``), which the service puts into every snapshot and its summary.

    Raises:
        InitializationError: The file exists or cannot be created.
        ConfigError: Bad arguments or metadata.
    """

    def __init__(
        self,
        path: str | Path,
        ring: TelemetryRing,
        *,
        metadata: Mapping[str, Any] | None = None,
        chunk_records: int = 1000,
        chunk_period_s: float = 0.5,
        fsync: bool = True,
        max_events: int = 10000,
        format_version: int = FORMAT_VERSION,
        warn_bytes: int | None = 1 << 30,
        min_free_bytes: int | None = 1 << 30,
        created_at: str | None = None,
        write_fn: Callable[[int, bytes], int] | None = None,
    ) -> None:
        self._write = os.write if write_fn is None else write_fn
        if isinstance(chunk_records, bool) or not isinstance(chunk_records, int) or chunk_records < 1:
            raise ConfigError(f"{chunk_records!r}", key="telemetry.chunk_records", allowed="integer >= 1")
        if not (
            isinstance(chunk_period_s, (int, float)) and math.isfinite(chunk_period_s) and chunk_period_s > 0
        ):
            raise ConfigError(f"{chunk_period_s!r}", key="telemetry.chunk_period_s", allowed="(0, inf) s")
        self.path = Path(path)
        self.ring = ring
        self.layout = ring.layout
        self.metadata = dict(metadata or {})
        self.chunk_records = chunk_records
        self.chunk_period_s = float(chunk_period_s)
        self.fsync = fsync
        self._events: collections.deque[dict[str, Any]] = collections.deque()
        self._max_events = max_events
        self._events_dropped = 0
        self._seq = 0
        self._records_written = 0
        self._chunks_written = 0
        self._bytes = 0
        self._max_fsync_s = 0.0
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._fd: int | None = None
        self._end_metadata: dict[str, Any] = {}
        self._closed = False
        self.created_at = created_at or utc_now_iso()
        self.format_version = format_version
        self.warn_bytes = warn_bytes
        self.min_free_bytes = min_free_bytes
        self.chunk_costs_s: collections.deque[tuple[float, float]] = collections.deque(maxlen=100_000)
        self._next_size_warn = warn_bytes if warn_bytes else None
        self._next_free_check = 0.0
        self._low_disk_warned = False
        header = encode_header(self.layout, self.metadata, self.created_at, version=format_version)
        self._open(header)

    def _open(self, header: bytes) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o750)
            fd = os.open(
                self.path,
                os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | getattr(os, "O_CLOEXEC", 0),
                0o640,
            )
        except FileExistsError:
            raise InitializationError(
                f"session file {self.path} already exists (sessions are never overwritten)"
            ) from None
        except OSError as err:
            raise InitializationError(f"cannot create session file {self.path}: {err.strerror}") from err
        try:
            os.write(fd, header)
            os.fsync(fd)
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError as err:
            os.close(fd)
            raise InitializationError(f"cannot write session header to {self.path}: {err.strerror}") from err
        self._fd = fd
        self._bytes = len(header)

    # -- API --------------------------------------------------------------------------------

    def start(self) -> SessionWriter:
        """Start the writer thread. Returns self."""
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name=f"session-writer:{self.path.name}", daemon=True
            )
            self._thread.start()
        return self

    def log_event(self, event: Mapping[str, Any]) -> None:
        """Queue a JSON event (e.g. a state transition) to be written as an event chunk.

        Callable from the tick (one dict copy and a deque append; no I/O). The writer stamps it
        with ``record_index`` = records committed to the ring at the time of the call.
        """
        if len(self._events) >= self._max_events:
            self._events_dropped += 1
            return
        ev = dict(event)
        ev.setdefault("record_index", self.ring.committed)
        self._events.append(ev)

    def set_end_metadata(self, data: Mapping[str, Any]) -> None:
        """JSON written in the end chunk at :meth:`close` (e.g. the loop summary)."""
        self._end_metadata.update(data)

    @property
    def error(self) -> BaseException | None:
        """The exception that stopped the writer thread, if any."""
        return self._error

    def check(self) -> None:
        """Raise the writer thread's error, if any (canopen ``Network.check`` style).

        Raises:
            OperationError: The writer stopped on an I/O error.
        """
        if self._error is not None:
            raise OperationError(f"session writer for {self.path} failed: {self._error}") from self._error

    @property
    def records_lost(self) -> int:
        """Records that will never reach the file: dropped by a full ring, plus, once the writer
        has stopped on an error, every record committed since the last one written."""
        lost = self.ring.overflow
        if self._error is not None:
            lost += max(0, self.ring.committed - self._records_written)
        return lost

    def recording_status(self) -> dict[str, Any]:
        """JSON-ready state of the recording, for snapshots and summaries (any thread).

        Returns:
            ``{"ok", "error", "errno", "records_written", "records_lost", "bytes_written",
            "file"}``; ``ok`` is False once the writer stopped on an error or lost records.
        """
        err = self._error
        lost = self.records_lost
        return {
            "ok": err is None and lost == 0,
            "error": "" if err is None else str(err),
            "errno": getattr(err, "errno", None),
            "records_written": self._records_written,
            "records_lost": lost,
            "bytes_written": self._bytes,
            "file": str(self.path),
        }

    def stats(self) -> WriterStats:
        """Current counters."""
        return WriterStats(
            records_written=self._records_written,
            chunks_written=self._chunks_written,
            bytes_written=self._bytes,
            ring_overflow=self.ring.overflow,
            events_dropped=self._events_dropped,
            max_fsync_s=self._max_fsync_s,
            error="" if self._error is None else str(self._error),
        )

    def close(self, timeout_s: float = 10.0) -> WriterStats:
        """Drain everything pending, write the end chunk, fsync and close. Idempotent.

        Returns:
            Final :class:`WriterStats`.
        """
        if self._closed:
            return self.stats()
        self._closed = True
        self._stop.set()
        self._wake.set()
        hung = False
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                hung = True  # e.g. fsync stuck on a dying disk: never write concurrently with it
                log.error(
                    "session writer thread did not stop within %.1f s; the end chunk is not written",
                    timeout_s,
                )
        else:
            self._flush_all()
        if hung:
            return self.stats()
        if self._error is None and self._fd is not None:
            try:
                end = {
                    "ended_at": utc_now_iso(),
                    "records": self._records_written,
                    "ring_overflow": self.ring.overflow,
                    "events_dropped": self._events_dropped,
                    **self._end_metadata,
                }
                self._write_chunk(KIND_END, self._records_written, 0, encode_json(end))
            except OSError as err:
                self._error = err
                log.error("session writer: cannot write end chunk to %s: %s", self.path, err)
        if self._fd is not None:
            try:
                os.close(self._fd)
            finally:
                self._fd = None
        return self.stats()

    def __enter__(self) -> SessionWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- thread -----------------------------------------------------------------------------

    def _write_chunk(self, kind: int, first: int, n: int, payload: bytes, flags: int = 0) -> None:
        assert self._fd is not None
        data = encode_chunk(kind, self._seq, first, n, payload, flags)
        t0 = time.monotonic()
        written = 0
        while written < len(data):  # os.write may be partial
            written += self._write(self._fd, data[written:])
        if self.fsync:
            os.fsync(self._fd)
        dt = time.monotonic() - t0
        if dt > self._max_fsync_s:
            self._max_fsync_s = dt
        self._seq += 1
        self._chunks_written += 1
        self._bytes += len(data)
        if kind == KIND_RECORDS:
            self._records_written += n
        self._check_size(t0)

    def _check_size(self, now: float) -> None:
        """Warn on a large file or a filling disk (off the tick; logging only)."""
        if self._next_size_warn is not None and self._bytes >= self._next_size_warn:
            log.warning(
                "session file %s is %.2f GB (%d records); it is not rotated",
                self.path,
                self._bytes / 1e9,
                self._records_written,
            )
            while self._next_size_warn <= self._bytes:
                self._next_size_warn += self.warn_bytes or 1
        if self.min_free_bytes is not None and now >= self._next_free_check:
            self._next_free_check = now + 10.0
            try:
                free = shutil.disk_usage(self.path.parent).free
            except OSError:
                return
            if free < self.min_free_bytes and not self._low_disk_warned:
                log.warning("only %.2f GB free where the session file %s is written", free / 1e9, self.path)
            self._low_disk_warned = free < self.min_free_bytes

    def _flush_events(self) -> None:
        while self._events:
            ev = self._events.popleft()
            self._write_chunk(KIND_EVENT, self._records_written, 0, encode_json(ev))

    def _flush_records(self, force: bool) -> None:
        while True:
            # Snapshot the producer's count first, then write the queued events, then only the
            # records up to the snapshot: an event logged before record r was committed is then
            # always in the file before the chunk holding r (a torn file never has r without it).
            head = self.ring.committed
            pending = head - self.ring.consumed
            if pending <= 0 or (not force and pending < self.chunk_records):
                return
            self._flush_events()
            first, payload = self.ring.drain(min(self.chunk_records, pending))
            n = len(payload) // self.layout.record_size
            if n:
                t0 = time.perf_counter()
                flags = 0
                if self.format_version >= 2:
                    flags, payload = encode_records(self.layout, payload)
                t1 = time.perf_counter()
                self._write_chunk(KIND_RECORDS, first, n, payload, flags)
                self.chunk_costs_s.append((t1 - t0, time.perf_counter() - t1))

    def _flush_all(self) -> None:
        # Order in the file does not matter for replay (events carry record_index).
        self._flush_events()
        self._flush_records(force=True)
        self._flush_events()

    def _run(self) -> None:
        next_t = time.monotonic() + self.chunk_period_s
        poll_s = min(0.05, self.chunk_period_s / 4)
        try:
            while not self._stop.is_set():
                self._wake.wait(poll_s)
                self._wake.clear()
                now = time.monotonic()
                if self._events:
                    self._flush_events()
                if self.ring.pending() >= self.chunk_records:
                    self._flush_records(force=False)
                if now >= next_t:
                    self._flush_records(force=True)
                    next_t = now + self.chunk_period_s
            self._flush_all()
        except Exception as err:  # noqa: BLE001 - OSError (ENOSPC, EIO, ...) or anything else: never silent
            self._error = err
            log.error(
                "session writer stopped: cannot write %s: %s; the recording is lost from record %d on "
                "(the loop goes on)",
                self.path,
                err,
                self._records_written,
            )
