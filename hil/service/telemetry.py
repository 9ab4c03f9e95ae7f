"""Telemetry: a preallocated per-tick ring, a crash-safe session file, and an optional CAN trace.

Three pieces, each off the tick except the ring's two calls:

* :class:`RecordLayout` — a fixed float64 record of named fields with units
  (:func:`default_fields` gives DESIGN.md's list with one column group per estimator).
* :class:`TelemetryRing` — single-producer/single-consumer ring of records. The tick calls
  :meth:`TelemetryRing.claim` (returns a preallocated ``memoryview('d')`` row), writes fields
  by precomputed index, then :meth:`TelemetryRing.commit`. Neither call allocates a GC-tracked
  object or blocks; if the consumer is behind and the ring is full, the record goes to a scratch
  row and ``overflow`` is counted.
* :class:`SessionWriter` — a thread that drains the ring in chunks into an append-only session
  file, fsync'ing each chunk. :func:`read_session` reads it back.
* Raw CAN trace with python-can's own loggers, two ways: :func:`start_can_trace_process` runs
  ``python -m can.logger`` as a separate process on the same bus (zero cost to the loop; for
  socketcan and udp_multicast), and :class:`CanTraceRecorder` takes frames the service hands
  it (one deque append per frame on the tick, the logger in a thread; works for any bus).

Session file format, version 2 (all integers little-endian; version 1 differs where marked)::

    file header   magic  8s   b"RHILSESS"
                  version u16  2 (1: the old format, still read)
                  flags   u16  0
                  json_len u32
                  json    json_len bytes, UTF-8 (see below)
                  crc32   u32  zlib.crc32 of everything above in the header
    chunk (repeated)
                  magic   4s   b"RHCK"
                  kind    u16  1 = records, 2 = event (JSON), 3 = end (JSON)
                  flags   u16  kind 1 of version 2: 3 = CHUNK_ZLIB | CHUNK_SHUFFLE; else 0
                  seq     u32  0, 1, 2, ... (chunk sequence number)
                  first   u64  index of the first record in this chunk (kind 1), else the
                               number of records written before this chunk
                  n       u32  number of records (kind 1), else 0
                  length  u32  payload bytes as stored (version 1 kind 1: n * record_size)
                  payload length bytes (kinds 2/3: UTF-8 JSON object; kind 1: below)
                  crc32   u32  zlib.crc32 of the chunk head and payload (as stored)

Record payload (kind 1). Version 1: n rows of record_size bytes, float64 ``"<f8"`` in field
order. Version 2: each field has its own storage dtype (``"<f8"`` or ``"<f4"``, header
``fields[i].dtype``); the n records are laid out column by column, first the float64
columns in field order, then the float32 columns in field order, each column's bytes
shuffled (byte 0 of every value, then byte 1, ...: flag ``CHUNK_SHUFFLE``), and the whole
compressed with zlib (flag ``CHUNK_ZLIB``); inflated it holds exactly n * record_size bytes.
Without ``CHUNK_SHUFFLE`` the inflated payload is row-major records of the storage dtypes.
Which fields are float32 (:data:`FLOAT32_FIELDS`) is chosen so that nothing replay or the
analyses need loses a bit: the estimators' inputs and outputs, ``t_s`` and ``tick`` stay
float64; angles, currents, torques and timings are float32 (a relative resolution of 6e-8,
far below the encoder's 1.5e-4 rad and the drive's 1 mA); flags and codes are small integers,
exact in float32 (and NaN stays NaN). Measured by ``tools/bench_session_size.py``.

Header JSON: ``{"format": "rehab-hil-session", "version": 2, "dtype": "mixed" (version 1:
"<f8"), "record_size": B (bytes of one stored record), "chunk_encoding": "zlib+shuffle"
(version 2 only), "fields": [{"name", "unit", "description", "dtype"}, ...] (version 1: no
"dtype", all "<f8"), "created_at": ISO-8601 UTC, "software": {"name": "rehab-hil", "version":
...}, "metadata": {free JSON: config, patient id, estimators, ...}}``. The header is written
and fsync'd (and the directory fsync'd) before the first chunk. Chunks are only ever appended, each written with one ``write`` then ``fsync``.
A crash (kill -9, power loss) can therefore only leave the *last* chunk incomplete; the reader
verifies every chunk's magic, sequence, length and CRC32 and stops at the first bad one,
reporting ``torn_tail`` and why. A clean close writes a final ``end`` chunk.

Replay convention (``tools/replay_session.py``): ``metadata["estimators"]`` is a list of
``{"name", "params", "j_h0_kgm2", "g_h0_nm"}`` (make_estimator arguments and the initial
weights), ``metadata["dt_s"]`` and ``metadata["g_rec_rad_s"]`` are given, the fields
``ddtheta_rad_s2``, ``cos_theta``, ``y_nm`` hold exactly the values passed to
``Estimator.update`` and ``est_update`` is 1.0 on the ticks where it was called. A re-seed
during the session is logged with :meth:`SessionWriter.log_event` as ``{"kind":
"estimator_reset", "name", "j_h0_kgm2", "g_h0_nm"}``; the writer stamps each event with
``record_index`` = records committed so far, and replay applies the reset just before the
update of that record. (So: reset after committing record r-1 and before the estimators'
update of the tick recorded as r; a reset done after the update but before the commit of the
same tick would be replayed one update too early.) The writer guarantees that an event stamped
r is in the file before the chunk holding record r.
"""

from __future__ import annotations

import collections
import datetime as _dt
import json
import logging
import math
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from hil import __version__
from hil.errors import ConfigError, InitializationError, OperationError
from hil.core.hotpath import realtime

if TYPE_CHECKING:  # the CAN trace process's annotations only: imported lazily at run time
    import subprocess

log = logging.getLogger(__name__)

FILE_MAGIC = b"RHILSESS"
CHUNK_MAGIC = b"RHCK"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
CHUNK_ZLIB = 1  # record chunk flag: the payload is zlib-compressed
CHUNK_SHUFFLE = 2  # record chunk flag: column-major, each column's bytes shuffled
ZLIB_LEVEL = 1  # level 6 saves 2 % more for about 1.5x the CPU (tools/bench_session_size.py)
STORAGE_DTYPES = ("<f8", "<f4")
FORMAT_NAME = "rehab-hil-session"
KIND_RECORDS = 1
KIND_EVENT = 2
KIND_END = 3
_FILE_HEAD = struct.Struct("<8sHHI")
_CHUNK_HEAD = struct.Struct("<4sHHIQII")
_CRC = struct.Struct("<I")
MAX_JSON_BYTES = 16 * 1024 * 1024


# --------------------------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One column of the telemetry record (float64 in the ring, ``dtype`` in the file).

    Attributes:
        name: Column name (unique; ``"<estimator>.<quantity>"`` for estimator columns).
        unit: SI unit or ``"1"`` for dimensionless/codes.
        description: What it holds.
        dtype: Storage dtype in a version-2 session file, ``"<f8"`` or ``"<f4"``.
    """

    name: str
    unit: str
    description: str = ""
    dtype: str = "<f8"


ESTIMATOR_QUANTITIES: tuple[tuple[str, str, str], ...] = (
    ("j_h_kgm2", "kg m^2", "estimated J_H (w1)"),
    ("g_h_nm", "Nm", "estimated m_H g r_H (w2)"),
    ("var_j_h", "(kg m^2)^2", "covariance diagonal P11 (or the estimator's documented proxy)"),
    ("var_g_h", "Nm^2", "covariance diagonal P22 (or the estimator's documented proxy)"),
)

_BASE_FIELDS: tuple[Field, ...] = (
    Field("t_s", "s", "loop time since start of the session"),
    Field("tick", "1", "tick index"),
    Field("theta_rad", "rad", "joint angle (filtered)"),
    Field("dtheta_rad_s", "rad/s", "joint velocity"),
    Field("ddtheta_rad_s2", "rad/s^2", "acceleration regressor passed to the estimators"),
    Field("cos_theta", "1", "cos(theta) regressor passed to the estimators"),
    Field("theta_ref_rad", "rad", "trajectory reference"),
    Field("current_ref_a", "A", "motor current reference"),
    Field("current_a", "A", "motor current actual"),
    Field("torque_nm", "Nm", "joint torque actual reported by the drive"),
    Field("tau_rec_nm", "Nm", "RTOB reaction torque (eq 8)"),
    Field("y_nm", "Nm", "modified RTOB output y_k (eq 9), the estimators' target"),
    Field("est_update", "1", "1 if the estimators were updated this tick, else 0"),
    Field("ddtheta_ref_used_rad_s2", "rad/s^2",
          "reference acceleration of the command that acted during the step, given to the estimators "
          "(kalman_iv's instrument)"),
)

_TAIL_FIELDS: tuple[Field, ...] = (
    Field("ff_nm", "Nm", "gravity feed-forward applied (torque offset)"),
    Field("ff_active", "1", "1 while the feed-forward is applied or ramping"),
    Field("support_level", "1", "clinician support level 0..1"),
    Field("state_code", "1", "supervisor state code (see hil.service.safety)"),
    Field("wake_us", "us", "loop wake-up latency of this tick"),
    Field("cost_us", "us", "compute cost of the previous tick"),
    Field("statusword", "1", "drive statusword 0x6041"),
)


# Stored as float32 (version 2): not read by replay (dtheta_rad_s is: kalman_iv's reversal gate), and float32's resolution is far below the
# quantity's own quantum or noise; flags and codes are small integers (exact in float32).
FLOAT32_FIELDS = frozenset({
    "theta_rad", "theta_ref_rad", "current_ref_a", "current_a", "torque_nm", "tau_rec_nm",
    "est_update", "ff_nm", "ff_active", "support_level", "state_code", "wake_us", "cost_us", "statusword",
})


def default_fields(estimator_names: Sequence[str], extra: Sequence[Field] = ()) -> tuple[Field, ...]:
    """DESIGN.md's per-tick record, with four columns per estimator.

    Args:
        estimator_names: Estimator names; each adds ``<name>.j_h_kgm2``, ``<name>.g_h_nm``,
            ``<name>.var_j_h``, ``<name>.var_g_h``.
        extra: More fields appended at the end.

    Returns:
        The field tuple for :class:`RecordLayout`.

    Raises:
        ConfigError: Duplicate or malformed names.
    """
    est: list[Field] = []
    for name in estimator_names:
        if not isinstance(name, str) or not name or "." in name:
            raise ConfigError(f"bad estimator name {name!r}", key="telemetry.estimators", allowed="non-empty, no '.'")
        for q, unit, desc in ESTIMATOR_QUANTITIES:
            est.append(Field(f"{name}.{q}", unit, f"{name}: {desc}"))
    stored = tuple(Field(f.name, f.unit, f.description, "<f4") if f.name in FLOAT32_FIELDS else f
                   for f in (*_BASE_FIELDS, *_TAIL_FIELDS))
    base, tail = stored[: len(_BASE_FIELDS)], stored[len(_BASE_FIELDS):]
    fields = (*base, *est, *tail, *extra)
    RecordLayout(fields)  # validates
    return fields


class RecordLayout:
    """Fixed float64 layout of named fields (the ring's), and the file's storage layout.

    Attributes:
        dtype, record_size: The ring's all-float64 record (numpy structured dtype, bytes).
        storage_dtype, storage_size: One record as a version-2 file stores it (each field's
            ``dtype``).
        storage_groups: Indices of the float64 fields, then of the float32 fields.

    Args:
        fields: Columns, in order.

    Raises:
        ConfigError: No fields, duplicate names, a non-string name/unit, or a storage dtype
            other than ``"<f8"``/``"<f4"``.
    """

    __slots__ = ("fields", "names", "units", "n", "record_size", "dtype", "storage_dtype", "storage_size",
                 "storage_groups", "_index")

    def __init__(self, fields: Sequence[Field]) -> None:
        if not fields:
            raise ConfigError("at least one field is required", key="telemetry.fields")
        names = []
        for f in fields:
            if not isinstance(f, Field) or not isinstance(f.name, str) or not f.name or not isinstance(f.unit, str):
                raise ConfigError(f"bad field {f!r}", key="telemetry.fields", allowed="Field(name: str, unit: str)")
            if f.dtype not in STORAGE_DTYPES:
                raise ConfigError(f"field {f.name!r}: storage dtype {f.dtype!r}", key="telemetry.fields",
                                  allowed=" or ".join(STORAGE_DTYPES))
            names.append(f.name)
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"duplicate field names {sorted(dup)}", key="telemetry.fields")
        self.fields = tuple(fields)
        self.names = tuple(names)
        self.units = tuple(f.unit for f in fields)
        self.n = len(fields)
        self.record_size = 8 * self.n
        self.dtype = np.dtype([(n, "<f8") for n in names])
        self.storage_dtype = np.dtype([(f.name, f.dtype) for f in fields])
        self.storage_size = self.storage_dtype.itemsize
        # (float64 field indices, float32 field indices): the order of a version-2 payload
        self.storage_groups = (np.array([i for i, f in enumerate(fields) if f.dtype == "<f8"], dtype=np.intp),
                               np.array([i for i, f in enumerate(fields) if f.dtype == "<f4"], dtype=np.intp))
        self._index = {n: i for i, n in enumerate(names)}

    def index(self, name: str) -> int:
        """Column index of ``name`` (compute once, outside the tick).

        Raises:
            KeyError: No such field (the message lists the fields).
        """
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no telemetry field {name!r}; fields: {', '.join(self.names)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def to_json(self, version: int = 2) -> list[dict[str, str]]:
        """Field list as written in the session header (version 1: without ``dtype``)."""
        if version == 1:
            return [{"name": f.name, "unit": f.unit, "description": f.description} for f in self.fields]
        return [{"name": f.name, "unit": f.unit, "description": f.description, "dtype": f.dtype} for f in self.fields]


# --------------------------------------------------------------------------------------------
# Ring
# --------------------------------------------------------------------------------------------


class TelemetryRing:
    """Single-producer (the tick) / single-consumer (the writer) ring of float64 records.

    Tick use (indices computed once, outside the tick)::

        I_THETA = layout.index("theta_rad")
        row = ring.claim()          # preallocated memoryview('d'), len = layout.n
        row[I_THETA] = theta_rad    # ... every field you have; others keep stale values
        ring.commit()

    A claimed row still holds the values of the record written into that slot ``capacity``
    ticks earlier: write every field every tick (fields you have no value for: NaN). Neither
    call allocates a GC-tracked object, blocks, or takes a lock (the GIL orders the counter
    update after the row writes). When the ring is full the record is written to a scratch row and dropped:
    ``overflow`` counts those.

    Args:
        layout: Record layout.
        capacity: Number of records (rows), >= 2. At 1 kHz, 8192 is 8 s of slack.

    Raises:
        ConfigError: Bad capacity.
    """

    __slots__ = ("layout", "capacity", "_buf", "_mv", "_rows", "_scratch", "_head", "_tail", "_slot", "_dropping", "overflow")

    def __init__(self, layout: RecordLayout, capacity: int = 8192) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise ConfigError(f"{capacity!r} is not a valid capacity", key="telemetry.ring_capacity", allowed="integer >= 2")
        self.layout = layout
        self.capacity = capacity
        n = layout.n
        self._buf = bytearray(capacity * layout.record_size)
        self._mv = memoryview(self._buf).cast("d")
        self._rows = [self._mv[i * n : (i + 1) * n] for i in range(capacity)]
        self._scratch = memoryview(bytearray(layout.record_size)).cast("d")
        self._head = 0  # records committed (producer-owned)
        self._tail = 0  # records consumed (consumer-owned)
        self._slot = self._rows[0]
        self._dropping = False
        self.overflow = 0

    # -- producer (tick) --------------------------------------------------------------------

    @realtime
    def claim(self) -> memoryview:
        """Return the row to fill for this tick (allocation-free).

        Returns:
            A ``memoryview`` of ``layout.n`` float64 values.
        """
        head = self._head
        if head - self._tail >= self.capacity:
            self._dropping = True
            return self._scratch
        self._dropping = False
        return self._rows[head % self.capacity]

    @realtime
    def commit(self) -> None:
        """Publish the claimed row (or count it as overflow if the ring was full)."""
        if self._dropping:
            self.overflow += 1
            self._dropping = False
        else:
            self._head += 1

    # -- consumer ---------------------------------------------------------------------------

    @property
    def committed(self) -> int:
        """Records committed since creation."""
        return self._head

    @property
    def consumed(self) -> int:
        """Records taken by the consumer since creation."""
        return self._tail

    def pending(self) -> int:
        """Records committed but not yet consumed."""
        return self._head - self._tail

    def drain(self, max_records: int | None = None) -> tuple[int, bytes]:
        """Take up to ``max_records`` committed records (consumer side, off the tick).

        Returns:
            ``(first_record_index, payload)`` where payload holds the rows in order as raw
            little-endian float64 bytes (possibly empty).
        """
        tail = self._tail
        head = self._head
        n = head - tail
        if max_records is not None:
            n = min(n, max_records)
        if n <= 0:
            return tail, b""
        rs = self.layout.record_size
        cap = self.capacity
        start = tail % cap
        first = min(n, cap - start)
        out = bytes(self._buf[start * rs : (start + first) * rs])
        if first < n:
            out += bytes(self._buf[0 : (n - first) * rs])
        self._tail = tail + n
        return tail, out

    def latest(self) -> dict[str, float] | None:
        """The most recent committed record as a dict (off the tick; may race one write)."""
        head = self._head
        if head == 0:
            return None
        row = self._rows[(head - 1) % self.capacity]
        return dict(zip(self.layout.names, row.tolist()))


# --------------------------------------------------------------------------------------------
# Session file: writing
# --------------------------------------------------------------------------------------------


def _utc_now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value") and hasattr(o, "name"):  # Enum
        return o.value
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, default=_json_default, allow_nan=True, separators=(",", ":")).encode("utf-8")


def encode_header(layout: RecordLayout, metadata: Mapping[str, Any], created_at: str | None = None, *,
                  version: int = FORMAT_VERSION) -> bytes:
    """Bytes of a file header (pure; see the module docstring).

    Args:
        layout: Record layout.
        metadata: Free JSON metadata.
        created_at: ISO-8601 UTC time (default: now).
        version: Format version, 2 (default) or 1 (all float64, uncompressed: benchmarks and
            tests of old files).

    Raises:
        ConfigError: Metadata not JSON-serialisable or too large, or an unknown version.
    """
    if version not in READABLE_VERSIONS:
        raise ConfigError(f"format version {version!r}", key="telemetry.format_version", allowed="1 or 2")
    doc: dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": version,
        "dtype": "<f8" if version == 1 else "mixed",
        "record_size": layout.record_size if version == 1 else layout.storage_size,
    }
    if version >= 2:
        doc["chunk_encoding"] = "zlib+shuffle"
    doc.update({
        "fields": layout.to_json(version),
        "created_at": created_at or _utc_now_iso(),
        "software": {"name": "rehab-hil", "version": __version__},
        "metadata": dict(metadata),
    })
    try:
        js = _dumps(doc)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"session metadata is not JSON-serialisable: {err}", key="telemetry.metadata") from None
    if len(js) > MAX_JSON_BYTES:
        raise ConfigError(f"header JSON is {len(js)} bytes", key="telemetry.metadata", allowed=f"<= {MAX_JSON_BYTES}")
    head = _FILE_HEAD.pack(FILE_MAGIC, version, 0, len(js)) + js
    return head + _CRC.pack(zlib.crc32(head))


def session_bytes_per_s(layout: RecordLayout, rate_hz: float, chunk_records: int) -> float:
    """Upper bound on the bytes a session file grows by per second of recording (records
    uncompressed, plus chunk framing): the free-space check plans with it.

    With the default fields a record is about 300 bytes uncompressed: about 1.1 GB an hour at
    1 kHz. Format 2's compressed chunks measure about a third of that
    (``tools/bench_session_size.py``), so the check errs on the safe side.
    """
    per_chunk = _CHUNK_HEAD.size + _CRC.size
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
            f"free some space or point telemetry.data_dir elsewhere")
    return free


def encode_chunk(kind: int, seq: int, first: int, n_records: int, payload: bytes, flags: int = 0) -> bytes:
    """Bytes of one chunk (pure; see the module docstring)."""
    head = _CHUNK_HEAD.pack(CHUNK_MAGIC, kind, flags, seq, first, n_records, len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + payload + _CRC.pack(crc)


def encode_records(layout: RecordLayout, rows: bytes, level: int = ZLIB_LEVEL) -> tuple[int, bytes]:
    """A version-2 record payload from ring rows (pure; off the tick).

    Args:
        layout: Record layout (its fields' storage dtypes).
        rows: n float64 ring rows, as :meth:`TelemetryRing.drain` returns them.
        level: zlib level.

    Returns:
        ``(flags, payload)``: ``CHUNK_ZLIB | CHUNK_SHUFFLE`` and the compressed columns.
    """
    n = len(rows) // layout.record_size
    cols = np.frombuffer(rows, dtype="<f8", count=n * layout.n).reshape(n, layout.n).T  # (field, record) view
    parts = []
    # a few whole-block numpy operations, not a few per field: the writer holds the GIL less
    f8, f4 = layout.storage_groups
    if len(f8):
        parts.append(cols[f8].view(np.uint8).reshape(len(f8), n, 8).transpose(0, 2, 1).tobytes())
    if len(f4):
        with np.errstate(over="ignore"):  # a float32 field beyond 3.4e38 is stored as inf
            c4 = cols[f4].astype("<f4")
        parts.append(c4.view(np.uint8).reshape(len(f4), n, 4).transpose(0, 2, 1).tobytes())
    return CHUNK_ZLIB | CHUNK_SHUFFLE, zlib.compress(b"".join(parts), level)


def decode_records(layout: RecordLayout, payload: Any, n: int, flags: int, out: np.ndarray | None = None) -> np.ndarray:
    """Records of a version-2 record payload, in ``layout.storage_dtype`` (pure).

    Args:
        layout: Record layout.
        payload: The chunk's payload as stored.
        n: Records in the chunk.
        flags: The chunk's flags.
        out: Array of ``n`` records of ``layout.storage_dtype`` to decode into (default: a new one).

    Raises:
        ValueError: The payload does not inflate to ``n`` records (zlib.error is a ValueError
            subclass here: it is re-raised as one).
    """
    raw: Any = payload
    if flags & CHUNK_ZLIB:
        try:
            raw = zlib.decompress(payload)
        except zlib.error as err:
            raise ValueError(f"zlib: {err}") from None
    if len(raw) != n * layout.storage_size:
        raise ValueError(f"{len(raw)} bytes inflated, {n} records need {n * layout.storage_size}")
    if out is None:
        out = np.empty(n, dtype=layout.storage_dtype)
    if not flags & CHUNK_SHUFFLE:
        out[:] = np.frombuffer(raw, dtype=layout.storage_dtype, count=n)
        return out
    buf = np.frombuffer(raw, dtype=np.uint8)
    at = 0
    names = layout.names
    for idx, dt, size in zip(layout.storage_groups, ("<f8", "<f4"), (8, 4)):
        k = len(idx)
        if not k:
            continue
        block = buf[at : at + k * n * size].reshape(k, size, n).transpose(0, 2, 1).copy().view(dt).reshape(k, n)
        for j, i in enumerate(idx.tolist()):
            out[names[i]] = block[j]
        at += k * n * size
    return out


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
        if not (isinstance(chunk_period_s, (int, float)) and math.isfinite(chunk_period_s) and chunk_period_s > 0):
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
        self.created_at = created_at or _utc_now_iso()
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
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | getattr(os, "O_CLOEXEC", 0), 0o640)
        except FileExistsError:
            raise InitializationError(f"session file {self.path} already exists (sessions are never overwritten)") from None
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

    def start(self) -> "SessionWriter":
        """Start the writer thread. Returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"session-writer:{self.path.name}", daemon=True)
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
        return {"ok": err is None and lost == 0, "error": "" if err is None else str(err),
                "errno": getattr(err, "errno", None), "records_written": self._records_written,
                "records_lost": lost, "bytes_written": self._bytes, "file": str(self.path)}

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
                log.error("session writer thread did not stop within %.1f s; the end chunk is not written", timeout_s)
        else:
            self._flush_all()
        if hung:
            return self.stats()
        if self._error is None and self._fd is not None:
            try:
                end = {"ended_at": _utc_now_iso(), "records": self._records_written, "ring_overflow": self.ring.overflow,
                       "events_dropped": self._events_dropped, **self._end_metadata}
                self._write_chunk(KIND_END, self._records_written, 0, _dumps(end))
            except OSError as err:
                self._error = err
                log.error("session writer: cannot write end chunk to %s: %s", self.path, err)
        if self._fd is not None:
            try:
                os.close(self._fd)
            finally:
                self._fd = None
        return self.stats()

    def __enter__(self) -> "SessionWriter":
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
            log.warning("session file %s is %.2f GB (%d records); it is not rotated", self.path, self._bytes / 1e9,
                        self._records_written)
            while self._next_size_warn <= self._bytes:
                self._next_size_warn += self.warn_bytes or 1
        if self.min_free_bytes is not None and now >= self._next_free_check:
            self._next_free_check = now + 10.0
            try:
                import shutil

                free = shutil.disk_usage(self.path.parent).free
            except OSError:
                return
            if free < self.min_free_bytes and not self._low_disk_warned:
                log.warning("only %.2f GB free where the session file %s is written", free / 1e9, self.path)
            self._low_disk_warned = free < self.min_free_bytes

    def _flush_events(self) -> None:
        while self._events:
            ev = self._events.popleft()
            self._write_chunk(KIND_EVENT, self._records_written, 0, _dumps(ev))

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
            log.error("session writer stopped: cannot write %s: %s; the recording is lost from record %d on "
                      "(the loop goes on)", self.path, err, self._records_written)


# --------------------------------------------------------------------------------------------
# Session file: reading
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionHeader:
    """Decoded file header.

    Attributes:
        version: Format version.
        fields: Field list.
        created_at: ISO-8601 UTC creation time.
        software: ``{"name", "version"}``.
        metadata: Free metadata as written.
        raw: The whole header JSON.
    """

    version: int
    fields: tuple[Field, ...]
    created_at: str
    software: dict[str, Any]
    metadata: dict[str, Any]
    raw: dict[str, Any]

    @property
    def names(self) -> tuple[str, ...]:
        """Field names in order."""
        return tuple(f.name for f in self.fields)

    def unit(self, name: str) -> str:
        """Unit of field ``name``."""
        for f in self.fields:
            if f.name == name:
                return f.unit
        raise KeyError(name)


@dataclass
class Session:
    """A session file read back.

    Attributes:
        path: File read.
        header: Decoded header.
        records: numpy structured array, one field per column: float64 for a version-1 file;
            for version 2 each field's storage dtype (float64, or float32 for
            :data:`FLOAT32_FIELDS`).
        events: Event chunks in order (dicts, each with ``record_index``).
        end: The end chunk's JSON, or None if the file was not closed cleanly.
        torn_tail: True if reading stopped at an incomplete or corrupt chunk.
        tail_reason: Why reading stopped early ("" if it did not).
        n_chunks: Valid chunks read.
        bytes_valid: Bytes of the file covered by the header and valid chunks.
        bytes_total: File size.
    """

    path: Path
    header: SessionHeader
    records: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    torn_tail: bool = False
    tail_reason: str = ""
    n_chunks: int = 0
    bytes_valid: int = 0
    bytes_total: int = 0

    @property
    def closed_cleanly(self) -> bool:
        """True if the end chunk is present and nothing is torn."""
        return self.end is not None and not self.torn_tail


class SessionFormatError(OperationError):
    """A session file's header is unreadable (not a session file, wrong version, corrupt)."""


def read_session(path: str | Path) -> Session:
    """Read a session file, stopping cleanly at a torn or corrupt chunk.

    The file is memory-mapped and every chunk's CRC is checked in place, so a long session
    costs one copy (the returned records), not three.

    Args:
        path: Session file.

    Returns:
        A :class:`Session`; check ``torn_tail``/``tail_reason``.

    Raises:
        SessionFormatError: The header is missing, corrupt, or of an unknown version.
        FileNotFoundError: No such file.
    """
    import mmap

    p = Path(path)
    with open(p, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            return _read_session_buffer(p, b"")
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            mv = memoryview(mm)
            try:
                return _read_session_buffer(p, mv)
            finally:
                mv.release()


def _count_records(data: Any, pos: int, record_size: int) -> int:
    """Sum of the record counts in the chunk heads from ``pos``, for sizing the result (no CRC
    check). It stops at the first head that is not whole in the file or whose count could not
    come from its payload (zlib inflates at most ~1032:1), so a torn or garbled head cannot
    make the reader allocate more than the file could hold."""
    total = len(data)
    n_total = 0
    while total - pos >= _CHUNK_HEAD.size + _CRC.size:
        cmagic, kind, _f, _seq, _first, n, length = _CHUNK_HEAD.unpack_from(data, pos)
        if cmagic != CHUNK_MAGIC or pos + _CHUNK_HEAD.size + length + _CRC.size > total:
            break
        if kind == KIND_RECORDS:
            if n * record_size > 1100 * length + 1024:
                break
            n_total += n
        pos += _CHUNK_HEAD.size + length + _CRC.size
    return n_total


def _read_session_buffer(p: Path, data: Any) -> Session:
    """:func:`read_session` on a bytes-like ``data`` (the mapped file); ``p`` names it."""
    if len(data) < _FILE_HEAD.size + _CRC.size:
        raise SessionFormatError(f"{p}: too short for a session header ({len(data)} bytes)")
    magic, version, _flags, jlen = _FILE_HEAD.unpack_from(data, 0)
    if magic != FILE_MAGIC:
        raise SessionFormatError(f"{p}: not a rehab-hil session file (magic {magic!r})")
    if version not in READABLE_VERSIONS:
        raise SessionFormatError(f"{p}: format version {version} (this reader knows {', '.join(map(str, READABLE_VERSIONS))})")
    hend = _FILE_HEAD.size + jlen
    if jlen > MAX_JSON_BYTES or hend + _CRC.size > len(data):
        raise SessionFormatError(f"{p}: header truncated")
    (crc,) = _CRC.unpack_from(data, hend)
    if zlib.crc32(data[:hend]) != crc:
        raise SessionFormatError(f"{p}: header CRC mismatch")
    try:
        doc = json.loads(bytes(data[_FILE_HEAD.size : hend]).decode("utf-8"))
        fields = tuple(Field(f["name"], f["unit"], f.get("description", ""), "<f8" if version == 1 else f["dtype"])
                       for f in doc["fields"])
        rs = int(doc["record_size"])
        layout = RecordLayout(fields)
    except (ValueError, KeyError, TypeError, ConfigError) as err:
        raise SessionFormatError(f"{p}: header JSON invalid: {err}") from None
    if (version == 1 and (doc.get("dtype") != "<f8" or rs != 8 * len(fields))) or (
            version >= 2 and rs != layout.storage_size):
        raise SessionFormatError(f"{p}: unsupported record layout (dtype {doc.get('dtype')}, size {rs})")
    header = SessionHeader(
        version=version,
        fields=fields,
        created_at=str(doc.get("created_at", "")),
        software=dict(doc.get("software", {})),
        metadata=dict(doc.get("metadata", {})),
        raw=doc,
    )

    pos = hend + _CRC.size
    spans: list[tuple[int, int]] = []  # version 1: (offset, n_records) of each valid record chunk
    records = np.empty(0, dtype=layout.storage_dtype)
    if version >= 2:  # decode straight into one array, sized from a quick walk of the chunk heads
        records = np.empty(_count_records(data, hend + _CRC.size, layout.storage_size), dtype=layout.storage_dtype)
    events: list[dict[str, Any]] = []
    end: dict[str, Any] | None = None
    seq = 0
    n_records = 0
    reason = ""
    total = len(data)
    while pos < total:
        if end is not None:
            reason = f"data after the end chunk at byte {pos}"
            break
        if total - pos < _CHUNK_HEAD.size + _CRC.size:
            reason = f"incomplete chunk head at byte {pos} ({total - pos} bytes left)"
            break
        cmagic, kind, cflags, cseq, first, n, length = _CHUNK_HEAD.unpack_from(data, pos)
        if cmagic != CHUNK_MAGIC:
            reason = f"bad chunk magic at byte {pos}"
            break
        body = pos + _CHUNK_HEAD.size
        if length > total - body - _CRC.size:
            reason = f"chunk {cseq} at byte {pos} truncated (needs {length} payload bytes)"
            break
        (ccrc,) = _CRC.unpack_from(data, body + length)
        if zlib.crc32(data[body : body + length], zlib.crc32(data[pos:body])) != ccrc:  # views: no copy
            reason = f"chunk {cseq} at byte {pos}: CRC mismatch"
            break
        if cseq != seq:
            reason = f"chunk at byte {pos}: sequence {cseq}, expected {seq}"
            break
        if kind == KIND_RECORDS:
            if first != n_records or (version == 1 and length != n * rs):
                reason = f"chunk {cseq} at byte {pos}: inconsistent record count/index"
                break
            if version == 1:
                spans.append((body, n))
            else:
                try:
                    if n_records + n > len(records):
                        raise ValueError("more records than the chunk heads announced")
                    decode_records(layout, data[body : body + length], n, cflags, records[n_records : n_records + n])
                except ValueError as err:
                    reason = f"chunk {cseq} at byte {pos}: bad record payload ({err})"
                    break
            n_records += n
        elif kind in (KIND_EVENT, KIND_END):
            try:
                obj = json.loads(bytes(data[body : body + length]).decode("utf-8"))
            except ValueError:
                reason = f"chunk {cseq} at byte {pos}: invalid JSON"
                break
            if kind == KIND_EVENT:
                events.append(obj)
            else:
                end = obj
        else:
            reason = f"chunk {cseq} at byte {pos}: unknown kind {kind}"
            break
        pos = body + length + _CRC.size
        seq += 1
    if version == 1:
        records = np.empty(n_records, dtype=layout.dtype)
        at = 0
        for off, n in spans:  # one copy into the result; the file itself is memory-mapped
            records[at : at + n] = np.frombuffer(data, dtype=layout.dtype, count=n, offset=off)
            at += n
    else:
        records = records[:n_records]
    return Session(
        path=p,
        header=header,
        records=records,
        events=events,
        end=end,
        torn_tail=bool(reason),
        tail_reason=reason,
        n_chunks=seq,
        bytes_valid=pos,
        bytes_total=total,
    )


# --------------------------------------------------------------------------------------------
# Optional raw CAN trace through python-can's own loggers
# --------------------------------------------------------------------------------------------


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
        import can  # python-can is a hard dependency; imported here to keep telemetry light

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

    def on_frame(self, timestamp_s: float, arbitration_id: int, data: bytes | bytearray, *, is_rx: bool = True,
                 channel: Any = None) -> None:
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
                    item = can.Message(timestamp=ts, arbitration_id=aid, data=data, is_rx=is_rx,
                                       is_extended_id=aid > 0x7FF, channel=ch)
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

    def __enter__(self) -> "CanTraceRecorder":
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
) -> "subprocess.Popen[bytes]":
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
    import select
    import signal as _signal
    import subprocess
    import sys

    from hil.errors import NotAvailableError

    if interface == "virtual":
        raise NotAvailableError("a virtual bus exists only inside one process; use CanTraceRecorder there")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "can.logger", "-i", interface, "-c", str(channel), "-f", str(p)]
    if bitrate_bps is not None:
        cmd += ["-b", str(int(bitrate_bps))]
    if port is not None:
        cmd += ["--bus-kwargs", f"port={int(port)}"]  # python-can >= 4.5
    from hil.service.proclife import parent_death_preexec

    # its own session (a Ctrl-C to the service does not cut the trace short), and SIGINT -- the
    # logger's clean stop -- if the service dies without stopping it
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=parent_death_preexec(_signal.SIGINT))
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
    proc.send_signal(_signal.SIGKILL)
    proc.wait(5)
    raise InitializationError(f"CAN trace logger did not connect to {interface}/{channel} within {ready_timeout_s} s")


def stop_can_trace_process(proc: "subprocess.Popen[bytes]", timeout_s: float = 5.0) -> int:
    """Stop a logger from :func:`start_can_trace_process` cleanly (SIGINT: it flushes and closes
    the file), killing it after ``timeout_s``. Returns its exit code. Idempotent."""
    import signal as _signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(_signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()
    return proc.returncode


__all__ = [
    "CanTraceRecorder",
    "Field",
    "RecordLayout",
    "Session",
    "SessionFormatError",
    "SessionHeader",
    "SessionWriter",
    "TelemetryRing",
    "WriterStats",
    "FLOAT32_FIELDS",
    "decode_records",
    "default_fields",
    "check_free_space",
    "encode_chunk",
    "session_bytes_per_s",
    "encode_header",
    "encode_records",
    "read_session",
    "start_can_trace_process",
    "stop_can_trace_process",
]
