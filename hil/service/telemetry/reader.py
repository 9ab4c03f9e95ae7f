"""The session reader: a session file back as numpy records, its events and its end chunk.

:func:`read_session` memory-maps the file, checks the header and every chunk (magic, sequence,
length, CRC32) against :mod:`.codec`'s format, and stops cleanly at the first bad chunk: a torn
tail (a crash mid-write) is reported in :attr:`Session.tail_reason`, never raised. Both format
versions are read.
"""

from __future__ import annotations

import json
import mmap
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, OperationError
from hil.service.telemetry.codec import (
    CHUNK_HEAD,
    CHUNK_MAGIC,
    CRC,
    FILE_HEAD,
    FILE_MAGIC,
    KIND_END,
    KIND_EVENT,
    KIND_RECORDS,
    MAX_JSON_BYTES,
    READABLE_VERSIONS,
    decode_records,
)
from hil.service.telemetry.layout import Field, RecordLayout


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
    while total - pos >= CHUNK_HEAD.size + CRC.size:
        cmagic, kind, _f, _seq, _first, n, length = CHUNK_HEAD.unpack_from(data, pos)
        if cmagic != CHUNK_MAGIC or pos + CHUNK_HEAD.size + length + CRC.size > total:
            break
        if kind == KIND_RECORDS:
            if n * record_size > 1100 * length + 1024:
                break
            n_total += n
        pos += CHUNK_HEAD.size + length + CRC.size
    return n_total


def _read_header(p: Path, data: Any) -> tuple[SessionHeader, RecordLayout, int, int]:
    """The file header of ``data``, checked: ``(header, layout, record_size, first chunk's offset)``.

    Raises:
        SessionFormatError: Too short, not a session file, an unknown version, a truncated or
            corrupt header, or a record layout this reader cannot decode.
    """
    if len(data) < FILE_HEAD.size + CRC.size:
        raise SessionFormatError(f"{p}: too short for a session header ({len(data)} bytes)")
    magic, version, _flags, jlen = FILE_HEAD.unpack_from(data, 0)
    if magic != FILE_MAGIC:
        raise SessionFormatError(f"{p}: not a rehab-hil session file (magic {magic!r})")
    if version not in READABLE_VERSIONS:
        raise SessionFormatError(
            f"{p}: format version {version} (this reader knows {', '.join(map(str, READABLE_VERSIONS))})"
        )
    hend = FILE_HEAD.size + jlen
    if jlen > MAX_JSON_BYTES or hend + CRC.size > len(data):
        raise SessionFormatError(f"{p}: header truncated")
    (crc,) = CRC.unpack_from(data, hend)
    if zlib.crc32(data[:hend]) != crc:
        raise SessionFormatError(f"{p}: header CRC mismatch")
    try:
        doc = json.loads(bytes(data[FILE_HEAD.size : hend]).decode("utf-8"))
        fields = tuple(
            Field(f["name"], f["unit"], f.get("description", ""), "<f8" if version == 1 else f["dtype"])
            for f in doc["fields"]
        )
        rs = int(doc["record_size"])
        layout = RecordLayout(fields)
    except (ValueError, KeyError, TypeError, ConfigError) as err:
        raise SessionFormatError(f"{p}: header JSON invalid: {err}") from None
    if (version == 1 and (doc.get("dtype") != "<f8" or rs != 8 * len(fields))) or (
        version >= 2 and rs != layout.storage_size
    ):
        raise SessionFormatError(f"{p}: unsupported record layout (dtype {doc.get('dtype')}, size {rs})")
    header = SessionHeader(
        version=version,
        fields=fields,
        created_at=str(doc.get("created_at", "")),
        software=dict(doc.get("software", {})),
        metadata=dict(doc.get("metadata", {})),
        raw=doc,
    )
    return header, layout, rs, hend + CRC.size


def _read_session_buffer(p: Path, data: Any) -> Session:
    """:func:`read_session` on a bytes-like ``data`` (the mapped file); ``p`` names it."""
    header, layout, rs, pos = _read_header(p, data)
    version = header.version
    spans: list[tuple[int, int]] = []  # version 1: (offset, n_records) of each valid record chunk
    records = np.empty(0, dtype=layout.storage_dtype)
    if version >= 2:  # decode straight into one array, sized from a quick walk of the chunk heads
        records = np.empty(_count_records(data, pos, layout.storage_size), dtype=layout.storage_dtype)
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
        if total - pos < CHUNK_HEAD.size + CRC.size:
            reason = f"incomplete chunk head at byte {pos} ({total - pos} bytes left)"
            break
        cmagic, kind, cflags, cseq, first, n, length = CHUNK_HEAD.unpack_from(data, pos)
        if cmagic != CHUNK_MAGIC:
            reason = f"bad chunk magic at byte {pos}"
            break
        body = pos + CHUNK_HEAD.size
        if length > total - body - CRC.size:
            reason = f"chunk {cseq} at byte {pos} truncated (needs {length} payload bytes)"
            break
        (ccrc,) = CRC.unpack_from(data, body + length)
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
                    decode_records(
                        layout, data[body : body + length], n, cflags, records[n_records : n_records + n]
                    )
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
        pos = body + length + CRC.size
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
