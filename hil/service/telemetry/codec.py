"""The session file format: constants, and the pure encoders and decoders of its parts.

Nothing here does I/O: :mod:`.writer` appends what :func:`encode_header`, :func:`encode_chunk`
and :func:`encode_records` return; :mod:`.reader` checks a file against the same constants and
decodes its record payloads with :func:`decode_records`.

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
during the session is logged with :meth:`.writer.SessionWriter.log_event` as ``{"kind":
"estimator_reset", "name", "j_h0_kgm2", "g_h0_nm"}``; the writer stamps each event with
``record_index`` = records committed so far, and replay applies the reset just before the
update of that record. (So: reset after committing record r-1 and before the estimators'
update of the tick recorded as r; a reset done after the update but before the commit of the
same tick would be replayed one update too early.) The writer guarantees that an event stamped
r is in the file before the chunk holding record r.
"""

from __future__ import annotations

import datetime as _dt
import json
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hil import __version__
from hil.errors import ConfigError
from hil.service.telemetry.layout import STORAGE_DTYPES, RecordLayout

FILE_MAGIC = b"RHILSESS"
CHUNK_MAGIC = b"RHCK"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
CHUNK_ZLIB = 1  # record chunk flag: the payload is zlib-compressed
CHUNK_SHUFFLE = 2  # record chunk flag: column-major, each column's bytes shuffled
ZLIB_LEVEL = 1  # level 6 saves 2 % more for about 1.5x the CPU (tools/bench_session_size.py)
FORMAT_NAME = "rehab-hil-session"
KIND_RECORDS = 1
KIND_EVENT = 2
KIND_END = 3
FILE_HEAD = struct.Struct("<8sHHI")  # magic, version, flags, json_len
CHUNK_HEAD = struct.Struct("<4sHHIQII")  # magic, kind, flags, seq, first, n, length
CRC = struct.Struct("<I")  # the crc32 that ends the header and every chunk
MAX_JSON_BYTES = 16 * 1024 * 1024
_SIZES = tuple(np.dtype(dt).itemsize for dt in STORAGE_DTYPES)  # bytes of a value of each column group


def utc_now_iso() -> str:
    """Now, as the header's ``created_at`` and the end chunk's ``ended_at`` give it."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value") and hasattr(o, "name"):  # Enum
        return o.value
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def encode_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON of a header, event or end chunk (numpy scalars, paths and enums as
    their values; NaN allowed).

    Raises:
        TypeError: A value JSON cannot hold.
    """
    return json.dumps(obj, default=_json_default, allow_nan=True, separators=(",", ":")).encode("utf-8")


def encode_header(
    layout: RecordLayout,
    metadata: Mapping[str, Any],
    created_at: str | None = None,
    *,
    version: int = FORMAT_VERSION,
) -> bytes:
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
    doc.update(
        {
            "fields": layout.to_json(version),
            "created_at": created_at or utc_now_iso(),
            "software": {"name": "rehab-hil", "version": __version__},
            "metadata": dict(metadata),
        }
    )
    try:
        js = encode_json(doc)
    except (TypeError, ValueError) as err:
        raise ConfigError(
            f"session metadata is not JSON-serialisable: {err}", key="telemetry.metadata"
        ) from None
    if len(js) > MAX_JSON_BYTES:
        raise ConfigError(
            f"header JSON is {len(js)} bytes", key="telemetry.metadata", allowed=f"<= {MAX_JSON_BYTES}"
        )
    head = FILE_HEAD.pack(FILE_MAGIC, version, 0, len(js)) + js
    return head + CRC.pack(zlib.crc32(head))


def encode_chunk(kind: int, seq: int, first: int, n_records: int, payload: bytes, flags: int = 0) -> bytes:
    """Bytes of one chunk (pure; see the module docstring)."""
    head = CHUNK_HEAD.pack(CHUNK_MAGIC, kind, flags, seq, first, n_records, len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + payload + CRC.pack(crc)


def encode_records(layout: RecordLayout, rows: bytes, level: int = ZLIB_LEVEL) -> tuple[int, bytes]:
    """A version-2 record payload from ring rows (pure; off the tick).

    Args:
        layout: Record layout (its fields' storage dtypes).
        rows: n float64 ring rows, as :meth:`.ring.TelemetryRing.drain` returns them.
        level: zlib level.

    Returns:
        ``(flags, payload)``: ``CHUNK_ZLIB | CHUNK_SHUFFLE`` and the compressed columns.
    """
    n = len(rows) // layout.record_size
    cols = np.frombuffer(rows, dtype="<f8", count=n * layout.n).reshape(n, layout.n).T  # (field, record) view
    parts = []
    # a few whole-block numpy operations, not a few per field: the writer holds the GIL less
    for idx, dt, size in zip(layout.storage_groups, STORAGE_DTYPES, _SIZES, strict=True):
        if len(idx):
            with np.errstate(over="ignore"):  # a float32 field beyond 3.4e38 is stored as inf
                block = cols[idx].astype(dt, copy=False)  # the float64 group: no copy
            parts.append(block.view(np.uint8).reshape(len(idx), n, size).transpose(0, 2, 1).tobytes())
    return CHUNK_ZLIB | CHUNK_SHUFFLE, zlib.compress(b"".join(parts), level)


def decode_records(
    layout: RecordLayout, payload: Any, n: int, flags: int, out: np.ndarray | None = None
) -> np.ndarray:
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
    for idx, dt, size in zip(layout.storage_groups, STORAGE_DTYPES, _SIZES, strict=True):
        k = len(idx)
        if not k:
            continue
        block = (
            buf[at : at + k * n * size].reshape(k, size, n).transpose(0, 2, 1).copy().view(dt).reshape(k, n)
        )
        for j, i in enumerate(idx.tolist()):
            out[names[i]] = block[j]
        at += k * n * size
    return out
