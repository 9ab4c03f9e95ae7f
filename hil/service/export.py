"""``hil export``: session files to the formats researchers' tools open, and a clinic's dataset.

    hil export SESSION... --to parquet|csv|mcap [--out DIR]
    hil export --dataset DIR [SESSION or DATA_DIR ...]

Every format keeps the records (the values :func:`hil.service.telemetry.read_session` returns, in its
dtypes), the units, the header's metadata and the events:

* **Parquet** (pyarrow): one column per field, with ``unit``, ``description`` and
  ``stored_dtype`` in each field's metadata; the schema's metadata holds ``rehab_hil.header``
  (the header JSON, metadata included), ``rehab_hil.events``, ``rehab_hil.end`` and
  ``rehab_hil.source`` (file, record count, ``torn_tail`` and why). Two derived columns are
  added: ``state`` (the supervisor state's name, from ``metadata.state_codes``) and ``time``
  (UTC timestamp, see :func:`session_start_ns`).
* **CSV** (pyarrow's writer: floats written so that they read back to the same value) with a
  sidecar ``.json`` holding the header, units, events and end chunk.
* **MCAP** (the ``mcap`` library, zstd chunks) with JSON-schema channels ``/state``,
  ``/estimates``, ``/command``, ``/loop`` and ``/events``, one message per record (per event),
  ``log_time`` = :func:`session_start_ns` + ``t_s`` in ns; the header, end chunk and source
  are MCAP metadata records. Foxglove and PlotJuggler open it as it is.
* **Dataset** (``--dataset DIR``): Parquet files partitioned the Hive way,
  ``DIR/patient=<ID>/date=<YYYY-MM-DD>/<session>-<k>.parquet``, one file per patient segment
  of a session (a segment runs from a ``session_start`` event to its ``session_end``; records
  outside one are ``patient=unassigned``, a name no pseudonym can take since a pseudonym
  holds a digit; ``date`` is the UTC date of the segment's first record). Each file adds the
  columns ``session`` (the file's stem), ``state`` and ``time``. DuckDB, Polars or Spark read
  it with no code of ours; re-exporting a session overwrites its own files only.

Non-finite numbers in JSON (MCAP messages, the sidecar, the schema metadata) are written as
``null``: JSON has no NaN. A session with a torn tail (a crash) is exported up to its last valid
chunk, and the export says so on stderr and in the metadata (``torn_tail``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import ConfigError, NotAvailableError
from hil.service.telemetry.reader import Session, SessionFormatError, read_session

FORMATS = ("parquet", "csv", "mcap")
UNASSIGNED = "unassigned"
SESSION_SUFFIXES = (".rhs", ".session")

# MCAP channel of each known field; any other field goes to /state.
CHANNEL_FIELDS: dict[str, tuple[str, ...]] = {
    "/state": (
        "t_s",
        "tick",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "theta_ref_rad",
        "current_a",
        "torque_nm",
        "state_code",
        "statusword",
    ),
    "/estimates": ("t_s", "est_update", "cos_theta", "tau_rec_nm", "y_nm"),
    "/command": ("t_s", "current_ref_a", "ff_nm", "ff_active", "support_level"),
    "/loop": ("t_s", "tick", "wake_us", "cost_us"),
    # the patient in the loop (hil.service.telemetry.layout.INTERACTION_FIELDS)
    "/interaction": (
        "t_s",
        "patient_torque_nm",
        "patient_torque_sigma_nm",
        "interaction_kind",
        "assist_level",
        "estimate_held",
        "yielded",
    ),
}
ESTIMATE_QUANTITIES = ("j_h_kgm2", "g_h_nm", "var_j_h", "var_g_h")

Progress = Callable[[str], None]


# --------------------------------------------------------------------------------------------
# What a session says about itself
# --------------------------------------------------------------------------------------------


def strict_json(o: Any) -> Any:
    """``o`` with non-finite floats replaced by None (JSON has no NaN), numpy scalars as Python."""
    if isinstance(o, (np.floating, np.integer)):
        o = o.item()
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Mapping):
        return {str(k): strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    return o


def _dumps(o: Any) -> str:
    return json.dumps(strict_json(o), allow_nan=False, separators=(",", ":"))


def session_start_ns(s: Session) -> int:
    """UTC time of ``t_s = 0`` in ns since the epoch: the header's ``created_at``.

    The file is created when the service opens its telemetry, before the drive's set-up; the
    loop's ``t_s`` starts a few seconds later at most. So absolute times are good to those
    seconds, relative times (``t_s``) to the loop's clock.

    Raises:
        SessionFormatError: ``created_at`` is missing or not ISO-8601.
    """
    try:
        t = _dt.datetime.fromisoformat(s.header.created_at)
    except (TypeError, ValueError):
        raise SessionFormatError(
            f"{s.path}: header created_at {s.header.created_at!r} is not ISO-8601"
        ) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.UTC)
    return int(round(t.timestamp() * 1e6)) * 1000


def session_truth(s: Session) -> dict[str, Any] | None:
    """The simulated patient's true J_H and m_H g r_H, where the header holds them.

    ``metadata.truth`` {"j_h_kgm2", "g_h_nm"} if present, else the config's ``sim.patient``
    (the simulated drive's patient, which ``hil demo`` writes into the effective config), else
    None (a real patient has no truth).

    Returns:
        ``{"j_h_kgm2", "g_h_nm", "source"}`` or None.
    """
    meta = s.header.metadata
    t = meta.get("truth")
    if isinstance(t, Mapping) and "j_h_kgm2" in t and "g_h_nm" in t:
        return {"j_h_kgm2": float(t["j_h_kgm2"]), "g_h_nm": float(t["g_h_nm"]), "source": "metadata.truth"}
    cfg = meta.get("config")
    sim = cfg.get("sim") if isinstance(cfg, Mapping) else None
    if not isinstance(sim, Mapping):
        return None
    try:
        from drivers.sim.config import SimDriveConfig

        p = SimDriveConfig.from_mapping(dict(sim)).patient
    except (ConfigError, TypeError, ValueError, KeyError):
        return None
    return {
        "j_h_kgm2": float(p.j_h_kgm2),
        "g_h_nm": float(p.g_h_nm),
        "source": "config sim.patient",
        "label": getattr(p, "label", ""),
    }


def state_names(s: Session) -> dict[int, str]:
    """Supervisor state code -> name, from ``metadata.state_codes``."""
    codes = s.header.metadata.get("state_codes") or {}
    if not isinstance(codes, Mapping):
        return {}
    out = {}
    for name, code in codes.items():
        try:
            out[int(code)] = str(name)
        except (TypeError, ValueError):
            continue
    return out


@dataclass(frozen=True)
class Segment:
    """Records ``[start, stop)`` of a session that belong to one patient (or to none)."""

    patient: str
    start: int
    stop: int


def patient_segments(s: Session) -> list[Segment]:
    """Split a session's records by its ``session_start``/``session_end`` events.

    A ``session_start`` at record r opens patient P's segment at r; the next ``session_end``
    (or ``session_start``) closes it. Records outside any such segment are
    :data:`UNASSIGNED`; so is the whole file when it has no such event and no
    ``metadata.patient_id``. Empty segments are left out.
    """
    n = len(s.records)
    marks: list[tuple[int, str]] = []  # (record index, patient or UNASSIGNED from there on)
    for ev in s.events:
        kind = ev.get("kind")
        if kind not in ("session_start", "session_end"):
            continue
        try:
            at = min(max(int(ev.get("record_index", 0)), 0), n)
        except (TypeError, ValueError):
            continue
        pid = str(ev.get("patient_id") or UNASSIGNED) if kind == "session_start" else UNASSIGNED
        marks.append((at, pid))
    first = s.header.metadata.get("patient_id")
    current = str(first) if first and not marks else UNASSIGNED
    segs: list[Segment] = []
    at = 0
    for idx, pid in sorted(marks, key=lambda m: m[0]):
        if idx > at:
            segs.append(Segment(current, at, idx))
        at = max(at, idx)
        current = pid
    if n > at:
        segs.append(Segment(current, at, n))
    return segs


# --------------------------------------------------------------------------------------------
# Arrow / Parquet / CSV
# --------------------------------------------------------------------------------------------


def _source(s: Session) -> dict[str, Any]:
    return {
        "file": str(s.path),
        "records": int(len(s.records)),
        "torn_tail": s.torn_tail,
        "tail_reason": s.tail_reason,
        "closed_cleanly": s.closed_cleanly,
        "format_version": s.header.version,
    }


def schema_metadata(s: Session) -> dict[bytes, bytes]:
    """The schema-level metadata every Arrow export carries (strict JSON strings)."""
    return {
        b"rehab_hil.header": _dumps(s.header.raw).encode(),
        b"rehab_hil.events": _dumps(s.events).encode(),
        b"rehab_hil.end": _dumps(s.end).encode(),
        b"rehab_hil.source": _dumps(_source(s)).encode(),
    }


def to_arrow(s: Session, start: int = 0, stop: int | None = None, *, session_column: bool = False) -> Any:
    """The records ``[start, stop)`` as a ``pyarrow.Table`` with units and metadata in the schema.

    Columns: every field (its dtype in the file), then ``state`` (dictionary-encoded name) and
    ``time`` (timestamp[ns, UTC]); with ``session_column``, ``session`` (the file's stem) first.

    Raises:
        NotAvailableError: pyarrow is not installed.
    """
    from hil.extras import require

    pa = require("pyarrow")
    rec = s.records[start:stop]
    n = len(rec)
    cols: list[Any] = []
    fields: list[Any] = []
    if session_column:
        cols.append(pa.array([s.path.stem] * n, pa.string()).dictionary_encode())
        fields.append(
            pa.field(
                "session",
                pa.dictionary(pa.int32(), pa.string()),
                metadata={"description": "session file stem"},
            )
        )
    for f in s.header.fields:
        col = np.ascontiguousarray(rec[f.name])
        cols.append(pa.array(col))
        fields.append(
            pa.field(
                f.name,
                cols[-1].type,
                metadata={"unit": f.unit, "description": f.description, "stored_dtype": f.dtype},
            )
        )
    names = state_names(s)
    if "state_code" in s.header.names:
        codes = rec["state_code"]
        labels = [names.get(int(c), str(int(c))) if math.isfinite(c) else None for c in codes.tolist()]
        cols.append(pa.array(labels, pa.string()).dictionary_encode())
        fields.append(
            pa.field(
                "state",
                pa.dictionary(pa.int32(), pa.string()),
                metadata={
                    "unit": "",
                    "description": "supervisor state (name of state_code, from metadata.state_codes)",
                },
            )
        )
    if "t_s" in s.header.names:
        t0 = session_start_ns(s)
        ns = t0 + np.round(rec["t_s"].astype(np.float64) * 1e9).astype(np.int64)
        cols.append(pa.array(ns, pa.timestamp("ns", tz="UTC")))
        fields.append(
            pa.field(
                "time",
                cols[-1].type,
                metadata={
                    "unit": "UTC",
                    "description": "header created_at + t_s (absolute time good to the drive's set-up time)",
                },
            )
        )
    return pa.Table.from_arrays(cols, schema=pa.schema(fields, metadata=schema_metadata(s)))


def to_pandas(s: Session) -> Any:
    """The session's records as a ``pandas.DataFrame`` (columns as in :func:`to_arrow`).

    Units are in ``df.attrs["units"]``, the header in ``df.attrs["header"]``, the events in
    ``df.attrs["events"]``.

    Raises:
        NotAvailableError: pandas (or pyarrow) is not installed; pandas is not a dependency of
            this project (``pip install pandas``).
    """
    try:
        import pandas  # noqa: F401
    except ImportError:
        raise NotAvailableError(
            "to_pandas needs pandas, which rehab-hil does not install (pip install pandas)"
        ) from None
    df = to_arrow(s).to_pandas()
    df.attrs["units"] = {f.name: f.unit for f in s.header.fields}
    df.attrs["header"] = s.header.raw
    df.attrs["events"] = list(s.events)
    return df


def write_parquet(s: Session, path: Path) -> Path:
    """One Parquet file of the whole session (zstd)."""
    import pyarrow.parquet as pq

    pq.write_table(to_arrow(s), path, compression="zstd")
    return path


def sidecar(s: Session) -> dict[str, Any]:
    """The CSV export's JSON sidecar: header (metadata included), units, events, end, source."""
    return strict_json(
        {
            "format": "rehab-hil-session-export",
            "header": s.header.raw,
            "units": {f.name: f.unit for f in s.header.fields},
            "events": s.events,
            "end": s.end,
            "source": _source(s),
        }
    )


def write_csv(s: Session, path: Path) -> tuple[Path, Path]:
    """A CSV of the session (header row = field names, then ``state``, ``time``) and its sidecar JSON.

    Returns:
        ``(csv_path, json_path)``; the JSON is ``path`` with the suffix ``.json``.
    """
    import pyarrow.csv as pcsv

    table = to_arrow(s)
    table = (
        table.set_column(table.schema.get_field_index("state"), "state", table.column("state").cast("string"))
        if "state" in table.column_names
        else table
    )
    pcsv.write_csv(table, path)
    side = path.with_suffix(".json")
    side.write_text(json.dumps(sidecar(s), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return path, side


# --------------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------------


def _channel_layout(s: Session) -> tuple[dict[str, list[str]], list[str]]:
    names = s.header.names
    est = [n[: -len(".j_h_kgm2")] for n in names if n.endswith(".j_h_kgm2")]
    est_cols = {f"{e}.{q}" for e in est for q in ESTIMATE_QUANTITIES}
    assigned: dict[str, list[str]] = {
        topic: [c for c in cols if c in names] for topic, cols in CHANNEL_FIELDS.items()
    }
    taken = {c for cols in CHANNEL_FIELDS.values() for c in cols} | est_cols
    assigned["/state"] += [n for n in names if n not in taken]
    # a file from before a channel's fields existed has no such channel (not one of t_s alone)
    assigned = {t: c for t, c in assigned.items() if t == "/state" or c != ["t_s"]}
    return assigned, est


def _json_schema(title: str, props: dict[str, Any]) -> bytes:
    return json.dumps(
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "type": "object",
            "properties": props,
        }
    ).encode()


def _num_schema(s: Session, name: str) -> dict[str, Any]:
    f = s.header.fields[s.header.names.index(name)]
    return {"type": ["number", "null"], "description": f"{f.description} [{f.unit}]".strip()}


def _column_strings(col: np.ndarray) -> list[str]:
    """JSON number text of each value (repr of the float64 value; non-finite: null)."""
    vals = col.astype(np.float64)
    out = list(map(repr, vals.tolist()))
    bad = np.flatnonzero(~np.isfinite(vals))
    for i in bad.tolist():
        out[i] = "null"
    return out


def write_mcap(s: Session, path: Path, progress: Progress | None = None, block: int = 20000) -> Path:
    """An MCAP file of the session with JSON-schema channels (see the module docstring).

    Raises:
        NotAvailableError: The ``mcap`` package is not installed.
    """
    from hil.extras import require

    Writer = require("mcap.writer").Writer
    layout, est = _channel_layout(s)
    names = state_names(s)
    rec = s.records
    n = len(rec)
    t0 = session_start_ns(s)
    have_t = "t_s" in s.header.names
    t_all = (
        rec["t_s"].astype(np.float64)
        if have_t
        else np.arange(n) * float(s.header.metadata.get("dt_s", 0.001))
    )
    log_ns = t0 + np.round(t_all * 1e9).astype(np.int64)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="rehab-hil")
        chans: dict[str, int] = {}
        templates: dict[str, tuple[str, list[str]]] = {}
        for topic, cols in layout.items():
            props = {c: _num_schema(s, c) for c in cols}
            parts = [f'"{c}":%s' for c in cols]
            if topic == "/state" and "state_code" in cols:
                props["state"] = {"type": ["string", "null"], "description": "supervisor state name"}
                parts.append('"state":%s')
            if topic == "/estimates" and est:
                props["estimates"] = {
                    "type": "object",
                    "properties": {
                        e: {
                            "type": "object",
                            "properties": {q: _num_schema(s, f"{e}.{q}") for q in ESTIMATE_QUANTITIES},
                        }
                        for e in est
                    },
                }
                parts.append(
                    '"estimates":{'
                    + ",".join(
                        f'"{e}":{{' + ",".join(f'"{q}":%s' for q in ESTIMATE_QUANTITIES) + "}" for e in est
                    )
                    + "}"
                )
            if not cols and topic != "/estimates":
                continue
            sid = w.register_schema(
                name=f"rehab_hil{topic.replace('/', '.')}",
                encoding="jsonschema",
                data=_json_schema(f"rehab-hil {topic}", props),
            )
            chans[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            extra = ["state"] if topic == "/state" and "state_code" in cols else []
            if topic == "/estimates":
                extra += [f"{e}.{q}" for e in est for q in ESTIMATE_QUANTITIES]
            templates[topic] = ("{" + ",".join(parts) + "}", cols + extra)
        ev_schema = w.register_schema(
            name="rehab_hil.events",
            encoding="jsonschema",
            data=_json_schema(
                "rehab-hil event",
                {
                    "kind": {"type": "string"},
                    "record_index": {"type": "integer"},
                    "t_s": {"type": ["number", "null"]},
                },
            ),
        )
        ev_chan = w.register_channel(topic="/events", message_encoding="json", schema_id=ev_schema)
        state_json = {c: json.dumps(nm) for c, nm in names.items()}
        seq = 0
        for a in range(0, n, block):
            b = min(n, a + block)
            strs: dict[str, list[str]] = {}
            for _tpl, cols in templates.values():
                for c in cols:
                    if c in strs:
                        continue
                    if c == "state":
                        codes = rec["state_code"][a:b].tolist()
                        strs[c] = [
                            state_json.get(int(x), "null") if math.isfinite(x) else "null" for x in codes
                        ]
                    else:
                        strs[c] = _column_strings(rec[c][a:b])
            times = log_ns[a:b].tolist()
            for topic, (tpl, cols) in templates.items():
                ch = chans[topic]
                for i, cells in enumerate(zip(*(strs[c] for c in cols), strict=True)):
                    w.add_message(
                        ch,
                        log_time=times[i],
                        data=(tpl % cells).encode(),
                        publish_time=times[i],
                        sequence=seq + i,
                    )
            seq += b - a
            if progress is not None:
                progress(f"{100.0 * b / n:.0f} % ({b} of {n} records)")
        for k, ev in enumerate(s.events):
            idx = int(ev.get("record_index", 0) or 0)
            t_ev = ev.get("t_s")
            if not isinstance(t_ev, (int, float)) or not math.isfinite(t_ev):
                t_ev = float(t_all[min(max(idx, 0), n - 1)]) if n else 0.0
            body = dict(ev, t_s=t_ev)
            ts = t0 + int(round(float(t_ev) * 1e9))
            w.add_message(ev_chan, log_time=ts, data=_dumps(body).encode(), publish_time=ts, sequence=k)
        w.add_metadata("rehab-hil.header", {"json": _dumps(s.header.raw)})
        w.add_metadata("rehab-hil.end", {"json": _dumps(s.end)})
        w.add_metadata("rehab-hil.source", {k: str(v) for k, v in _source(s).items()})
        w.finish()
    return path


# --------------------------------------------------------------------------------------------
# A clinic's dataset
# --------------------------------------------------------------------------------------------


def find_sessions(paths: Sequence[str | Path]) -> list[Path]:
    """Session files named, or found (``*.rhs``/``*.session``, recursively) in named directories.

    Raises:
        ConfigError: A path does not exist.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.rglob("*") if q.suffix in SESSION_SUFFIXES and q.is_file())
        elif p.exists():
            out.append(p)
        else:
            raise ConfigError(f"{p}: no such file or directory", key="SESSION")
    return out


def export_dataset_session(s: Session, out_dir: Path) -> list[Path]:
    """Write one session's patient segments into the hive-partitioned dataset at ``out_dir``.

    Returns:
        The Parquet files written (a re-export of the same session replaces them).
    """
    import pyarrow.parquet as pq

    t0 = session_start_ns(s)
    t = s.records["t_s"] if "t_s" in s.header.names else None
    written = []
    for k, seg in enumerate(patient_segments(s)):
        first_ns = t0 + (int(round(float(t[seg.start]) * 1e9)) if t is not None else 0)
        date = _dt.datetime.fromtimestamp(first_ns / 1e9, _dt.UTC).date().isoformat()
        d = out_dir / f"patient={seg.patient}" / f"date={date}"
        d.mkdir(parents=True, exist_ok=True)
        p = d / f"{s.path.stem}-{k}.parquet"
        pq.write_table(to_arrow(s, seg.start, seg.stop, session_column=True), p, compression="zstd")
        written.append(p)
    return written


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil export``."""
    parser.add_argument(
        "sessions",
        nargs="*",
        metavar="SESSION",
        help="session files (with --dataset also directories; default there: the data dir's sessions)",
    )
    parser.add_argument("--to", choices=FORMATS, default=None, help="format of a per-session export")
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="output directory (default: beside each session)"
    )
    parser.add_argument(
        "--dataset",
        default=None,
        metavar="DIR",
        help="write a hive-partitioned Parquet dataset (patient=..., date=...) here",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _say(msg: str) -> None:
    print(f"hil export: {msg}", file=sys.stderr, flush=True)


def _read(p: Path) -> Session:
    s = read_session(p)
    if s.torn_tail:
        _say(f"{p}: torn tail ({s.tail_reason}); exporting the {len(s.records)} records before it")
    elif s.end is None:
        _say(f"{p}: no end chunk (the writer did not close it); exporting all {len(s.records)} records")
    return s


def run(args: argparse.Namespace) -> int:
    """Run ``hil export``; returns the exit code (1 if any session could not be exported).

    Raises:
        ConfigError: Neither or both of --to and --dataset, no session given, a missing path.
    """
    if (args.to is None) == (args.dataset is None):
        raise ConfigError("give exactly one of --to FORMAT or --dataset DIR", key="hil export")
    sources: list[str | Path] = list(args.sessions)
    if args.dataset is not None and not sources:
        from hil.config.loader import default_data_dir

        sources = [default_data_dir() / "sessions"]
    if not sources:
        raise ConfigError("no session given", key="SESSION")
    files = find_sessions(sources)
    if not files:
        raise ConfigError(
            f"no session files (*.rhs, *.session) in {', '.join(map(str, sources))}", key="SESSION"
        )
    out = Path(args.out).expanduser() if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for p in files:
        try:
            s = _read(p)
        except FileNotFoundError:
            _say(f"{p}: no such file")
            failed += 1
            continue
        except SessionFormatError as err:
            _say(f"{err}")
            failed += 1
            continue
        long = len(s.records) >= 100_000 and not args.quiet
        progress = (lambda m, p=p: _say(f"{p.name}: {m}")) if long else None
        if long:
            _say(f"{p.name}: {len(s.records)} records to {args.to or 'the dataset'} ...")
        if args.dataset is not None:
            for f in export_dataset_session(s, Path(args.dataset).expanduser()):
                print(f)
            continue
        base = (out or p.parent) / p.stem
        if args.to == "parquet":
            print(write_parquet(s, base.with_suffix(".parquet")))
        elif args.to == "csv":
            for f in write_csv(s, base.with_suffix(".csv")):
                print(f)
        else:
            print(write_mcap(s, base.with_suffix(".mcap"), progress=progress))
    return 1 if failed else 0


__all__ = [
    "CHANNEL_FIELDS",
    "FORMATS",
    "Segment",
    "UNASSIGNED",
    "export_dataset_session",
    "find_sessions",
    "patient_segments",
    "schema_metadata",
    "session_start_ns",
    "session_truth",
    "sidecar",
    "state_names",
    "strict_json",
    "to_arrow",
    "to_pandas",
    "write_csv",
    "write_mcap",
    "write_parquet",
]
