"""Telemetry: a preallocated per-tick ring, a crash-safe session file, and an optional CAN trace.

One module a job (as python-can's ``can.io`` has one a log format):

* :mod:`.layout` — :class:`RecordLayout`, the fixed float64 record of named fields with units
  (:func:`default_fields` gives the service's record, one column group per estimator), and the
  storage dtype of each field in the file (:data:`FLOAT32_FIELDS`).
* :mod:`.ring` — :class:`TelemetryRing`, the single-producer/single-consumer ring of records.
  The tick calls :meth:`TelemetryRing.claim` (a preallocated ``memoryview('d')`` row), writes
  fields by precomputed index, then :meth:`TelemetryRing.commit`. Neither call allocates a
  GC-tracked object or blocks; if the consumer is behind and the ring is full, the record goes to
  a scratch row and ``overflow`` is counted.
* :mod:`.codec` — the session file format (its specification is that module's docstring) and
  the pure encoders and decoders of its header, chunks and record payloads.
* :mod:`.writer` — :class:`SessionWriter`, a thread that drains the ring in chunks into an
  append-only session file, fsync'ing each chunk; the free-space planning of a recording.
* :mod:`.reader` — :func:`read_session` reads a session file back, stopping cleanly at a torn tail.
* :mod:`.cantrace` — the raw CAN trace with python-can's own loggers, in a process of its own
  (:func:`start_can_trace_process`) or from frames the service hands over (:class:`CanTraceRecorder`).

Only the ring's two calls run on the tick. The code of the project imports each name from its
module; this package re-exports the public names, the API that scripts and the tests use
(``from hil.service.telemetry import read_session``).
"""

from hil.service.telemetry.cantrace import CanTraceRecorder, start_can_trace_process, stop_can_trace_process
from hil.service.telemetry.codec import (
    CHUNK_MAGIC,
    CHUNK_SHUFFLE,
    CHUNK_ZLIB,
    KIND_RECORDS,
    decode_records,
    encode_chunk,
    encode_header,
    encode_records,
)
from hil.service.telemetry.layout import FLOAT32_FIELDS, Field, RecordLayout, default_fields
from hil.service.telemetry.reader import Session, SessionFormatError, SessionHeader, read_session
from hil.service.telemetry.ring import TelemetryRing
from hil.service.telemetry.writer import SessionWriter, WriterStats, check_free_space, session_bytes_per_s

__all__ = [
    "CHUNK_MAGIC",
    "CHUNK_SHUFFLE",
    "CHUNK_ZLIB",
    "FLOAT32_FIELDS",
    "KIND_RECORDS",
    "CanTraceRecorder",
    "Field",
    "RecordLayout",
    "Session",
    "SessionFormatError",
    "SessionHeader",
    "SessionWriter",
    "TelemetryRing",
    "WriterStats",
    "check_free_space",
    "decode_records",
    "default_fields",
    "encode_chunk",
    "encode_header",
    "encode_records",
    "read_session",
    "session_bytes_per_s",
    "start_can_trace_process",
    "stop_can_trace_process",
]
