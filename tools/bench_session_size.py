#!/usr/bin/env python3
"""Session file size and the writer's cost: format 1 (before) against format 2 (after).

Each SESSION's records are written again through :class:`hil.service.telemetry.SessionWriter`, in
format 1 (all float64, uncompressed) and in format 2 (float32 where nothing needs float64,
zlib+shuffle chunks), with the service's chunk size and fsync on, into a temporary directory.
It prints JSON: per session and format the bytes per record and per hour (at the session's
own rate, 1 / metadata.dt_s), and the writer's cost per chunk (encode, write + fsync, and
their sum: median and p99, ms). It also checks that format 2 gave back every float64 field
bit for bit (``float64_fields_identical``), which replay needs.

Usage::

    python tools/bench_session_size.py SESSION... [--chunk-records N] [--no-fsync] [--dir DIR]

Exit status 2 if a session cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from hil.service.telemetry.layout import FLOAT32_FIELDS, Field, RecordLayout
from hil.service.telemetry.reader import SessionFormatError, read_session
from hil.service.telemetry.ring import TelemetryRing
from hil.service.telemetry.writer import SessionWriter


def _ms(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"median": None, "p99": None}
    a = np.asarray(xs) * 1e3
    return {"median": round(float(np.median(a)), 4), "p99": round(float(np.percentile(a, 99)), 4)}


def rewrite(
    records: np.ndarray,
    fields: tuple[Field, ...],
    metadata: dict[str, Any],
    path: Path,
    *,
    version: int,
    chunk_records: int,
    fsync: bool,
) -> dict[str, Any]:
    """Write ``records`` as a session of ``version`` at ``path``; returns size and cost."""
    if version >= 2:
        fields = tuple(
            Field(f.name, f.unit, f.description, "<f4" if f.name in FLOAT32_FIELDS else "<f8") for f in fields
        )
    else:
        fields = tuple(Field(f.name, f.unit, f.description) for f in fields)
    layout = RecordLayout(fields)
    ring = TelemetryRing(layout, capacity=max(2, len(records) + 1))
    rows = records.astype(layout.dtype)  # float64 ring rows, as the tick writes them
    flat = rows.view(np.float64).reshape(len(rows), layout.n)
    w = SessionWriter(
        path,
        ring,
        metadata=metadata,
        chunk_records=chunk_records,
        chunk_period_s=3600.0,
        fsync=fsync,
        format_version=version,
        warn_bytes=None,
        min_free_bytes=None,
    )
    header_bytes = w.stats().bytes_written
    for r in flat:
        ring.claim()[:] = r
        ring.commit()
    st = w.start().close()  # the writer's own thread drains the ring in chunks of chunk_records
    costs = list(w.chunk_costs_s)
    enc = [c[0] for c in costs]
    wr = [c[1] for c in costs]
    n = len(records)
    body = st.bytes_written - header_bytes
    return {
        "format_version": version,
        "bytes": st.bytes_written,
        "header_bytes": header_bytes,
        "bytes_per_record": round(body / n, 2) if n else None,
        "chunks": len(costs),
        "encode_ms": _ms(enc),
        "write_fsync_ms": _ms(wr),
        "chunk_total_ms": _ms([a + b for a, b in costs]),
    }


def bench(path: Path, work: Path, *, chunk_records: int, fsync: bool) -> dict[str, Any]:
    """Both formats for one session."""
    s = read_session(path)
    meta = dict(s.header.metadata)
    rate_hz = 1.0 / float(meta.get("dt_s", 0.001))
    out: dict[str, Any] = {
        "session": str(path),
        "records": len(s.records),
        "source_format_version": s.header.version,
        "rate_hz": rate_hz,
        "seconds": round(len(s.records) / rate_hz, 3),
    }
    for version in (1, 2):
        p = work / f"{path.stem}.v{version}.rhs"
        r = rewrite(
            s.records, s.header.fields, meta, p, version=version, chunk_records=chunk_records, fsync=fsync
        )
        if r["bytes_per_record"] is not None:
            r["bytes_per_hour"] = int(r["bytes_per_record"] * rate_hz * 3600 + r["header_bytes"])
            r["gb_per_hour"] = round(r["bytes_per_hour"] / 1e9, 3)
        out[f"v{version}"] = r
        back = read_session(p).records
        if version == 2:
            f8 = [n for n in back.dtype.names if back.dtype[n] == np.float64]
            out["float64_fields"] = len(f8)
            out["float32_fields"] = len(back.dtype.names) - len(f8)
            out["float64_fields_identical"] = all(
                back[n].tobytes() == s.records[n].astype(np.float64).tobytes() for n in f8
            )
        p.unlink()
    if out["v1"].get("bytes_per_record") and out["v2"].get("bytes_per_record"):
        out["size_ratio_v1_over_v2"] = round(out["v1"]["bytes_per_record"] / out["v2"]["bytes_per_record"], 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Session file size and writer cost, format 1 against format 2.")
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument(
        "--chunk-records", type=int, default=250, help="records per chunk (the service's default: 250)"
    )
    ap.add_argument("--no-fsync", action="store_true", help="do not fsync (measures the encoding alone)")
    ap.add_argument(
        "--dir", type=Path, default=None, help="where to write the copies (default: a temporary dir)"
    )
    a = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-session-", dir=a.dir) as tmp:
        for p in a.sessions:
            try:
                results.append(bench(p, Path(tmp), chunk_records=a.chunk_records, fsync=not a.no_fsync))
            except FileNotFoundError:
                print(f"error: {p}: no such file", file=sys.stderr)
                return 2
            except SessionFormatError as err:
                print(f"error: {err}", file=sys.stderr)
                return 2
    print(
        json.dumps({"chunk_records": a.chunk_records, "fsync": not a.no_fsync, "sessions": results}, indent=2)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
