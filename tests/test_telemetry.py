"""Telemetry ring, session file format, crash safety (kill -9), CAN trace."""

from __future__ import annotations

import gc
import math
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from array import array
from pathlib import Path

import numpy as np
import pytest

from hil.errors import ConfigError, InitializationError, OperationError
from hil.service.telemetry import (
    CHUNK_MAGIC,
    CHUNK_SHUFFLE,
    CHUNK_ZLIB,
    FLOAT32_FIELDS,
    KIND_RECORDS,
    CanTraceRecorder,
    Field,
    RecordLayout,
    SessionFormatError,
    SessionWriter,
    TelemetryRing,
    decode_records,
    default_fields,
    encode_chunk,
    encode_records,
    read_session,
)


def small_layout() -> RecordLayout:
    return RecordLayout((Field("t_s", "s"), Field("tick", "1"), Field("x", "rad")))


def fill(ring: TelemetryRing, k: int) -> None:
    row = ring.claim()
    row[0] = k * 0.001
    row[1] = float(k)
    row[2] = float(k) * 2.0
    ring.commit()


# ---------------------------------------------------------------- layout


def test_default_fields_have_estimator_columns_and_units():
    f = default_fields(["rls", "rls_pc"])
    lay = RecordLayout(f)
    for name in (
        "t_s",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "theta_ref_rad",
        "current_ref_a",
        "current_a",
        "torque_nm",
        "tau_rec_nm",
        "y_nm",
        "ff_nm",
        "support_level",
        "state_code",
        "wake_us",
        "cost_us",
        "statusword",
        "rls.j_h_kgm2",
        "rls.g_h_nm",
        "rls.var_j_h",
        "rls.var_g_h",
        "rls_pc.j_h_kgm2",
    ):
        assert name in lay
    assert lay.units[lay.index("rls.j_h_kgm2")] == "kg m^2"
    assert lay.dtype.itemsize == lay.record_size == 8 * lay.n


def test_layout_errors_are_clear():
    with pytest.raises(ConfigError, match="duplicate"):
        RecordLayout((Field("a", "1"), Field("a", "1")))
    with pytest.raises(ConfigError):
        RecordLayout(())
    with pytest.raises(ConfigError, match="telemetry.estimators"):
        default_fields(["a.b"])
    with pytest.raises(ConfigError, match="duplicate"):
        default_fields(["rls", "rls"])
    with pytest.raises(KeyError, match="no telemetry field 'nope'"):
        small_layout().index("nope")


# ---------------------------------------------------------------- ring


def test_ring_drain_in_order_across_wraparound():
    ring = TelemetryRing(small_layout(), capacity=8)
    got = []
    k = 0
    for _ in range(10):
        for _ in range(5):
            fill(ring, k)
            k += 1
        first, payload = ring.drain(3)
        got.append((first, payload))
        first, payload = ring.drain()
        got.append((first, payload))
    recs = np.frombuffer(b"".join(p for _, p in got), dtype=ring.layout.dtype)
    assert list(recs["tick"]) == list(range(50))
    assert ring.overflow == 0
    assert ring.latest()["tick"] == 49.0


def test_ring_overflow_is_counted_and_never_blocks():
    ring = TelemetryRing(small_layout(), capacity=4)
    for k in range(10):
        fill(ring, k)
    assert ring.committed == 4 and ring.overflow == 6
    _, payload = ring.drain()
    recs = np.frombuffer(payload, dtype=ring.layout.dtype)
    assert list(recs["tick"]) == [0, 1, 2, 3]  # the oldest are kept, new ones dropped
    fill(ring, 10)
    assert ring.pending() == 1


def test_ring_claim_commit_allocates_no_gc_tracked_objects():
    lay = RecordLayout(default_fields(["rls", "adaline"]))
    ring = TelemetryRing(lay, capacity=1024)
    it, ith = lay.index("t_s"), lay.index("theta_rad")
    counts = array("q", bytes(8 * 3000))
    gc.collect()
    gc.disable()
    try:
        for k in range(3000):
            row = ring.claim()
            row[it] = k * 0.001
            row[ith] = 0.5
            ring.commit()
            if ring.pending() > 512:
                ring._tail = ring._head  # consumer keeps up (no copy: we measure the producer)
            counts[k] = gc.get_count()[0]
    finally:
        gc.enable()
    assert counts[2999] == counts[100]


def test_ring_bad_capacity():
    with pytest.raises(ConfigError, match="ring_capacity"):
        TelemetryRing(small_layout(), capacity=1)


# ---------------------------------------------------------------- writer / reader


def test_session_round_trip_with_events_and_end(tmp_path: Path):
    ring = TelemetryRing(small_layout(), capacity=4096)
    meta = {"patient_id": "P0042", "config": {"loop": {"period_s": 0.001}}, "inf": float("inf")}
    w = SessionWriter(
        tmp_path / "a.session", ring, metadata=meta, chunk_records=100, chunk_period_s=0.02
    ).start()
    for k in range(1234):
        if k == 500:
            w.log_event({"kind": "transition", "from": "IDLE", "to": "HOLDING"})
        fill(ring, k)
        if k % 100 == 0:
            time.sleep(0.002)
    w.set_end_metadata({"loop": {"missed": 0}})
    st = w.close()
    assert st.records_written == 1234 and st.error == "" and st.ring_overflow == 0
    s = read_session(tmp_path / "a.session")
    assert s.closed_cleanly and not s.torn_tail and s.tail_reason == ""
    assert len(s.records) == 1234
    np.testing.assert_array_equal(s.records["tick"], np.arange(1234.0))
    np.testing.assert_array_equal(s.records["x"], 2.0 * np.arange(1234.0))
    assert s.header.metadata["patient_id"] == "P0042"
    assert s.header.metadata["inf"] == float("inf")
    assert s.header.names == ("t_s", "tick", "x") and s.header.unit("x") == "rad"
    assert s.header.software["name"] == "rehab-hil"
    assert s.events == [{"kind": "transition", "from": "IDLE", "to": "HOLDING", "record_index": 500}]
    assert s.end["records"] == 1234 and s.end["loop"] == {"missed": 0}
    assert s.bytes_valid == s.bytes_total == os.path.getsize(tmp_path / "a.session")
    assert w.close() == st or w.close().records_written == 1234  # idempotent


def test_writer_refuses_to_overwrite(tmp_path: Path):
    p = tmp_path / "b.session"
    p.write_bytes(b"precious")
    with pytest.raises(InitializationError, match="already exists"):
        SessionWriter(p, TelemetryRing(small_layout(), 8))
    assert p.read_bytes() == b"precious"


def test_writer_rejects_bad_settings_and_metadata(tmp_path: Path):
    ring = TelemetryRing(small_layout(), 8)
    with pytest.raises(ConfigError, match="chunk_records"):
        SessionWriter(tmp_path / "c.session", ring, chunk_records=0)
    with pytest.raises(ConfigError, match="chunk_period_s"):
        SessionWriter(tmp_path / "c.session", ring, chunk_period_s=0.0)
    with pytest.raises(ConfigError, match="JSON"):
        SessionWriter(tmp_path / "c.session", ring, metadata={"x": object()})
    assert not (tmp_path / "c.session").exists()


def test_writer_io_error_is_reported_and_tick_side_keeps_going(tmp_path: Path):
    ring = TelemetryRing(small_layout(), capacity=64)
    w = SessionWriter(tmp_path / "d.session", ring, chunk_records=10, chunk_period_s=0.01).start()
    os.close(w._fd)  # the disk goes away under the writer (EBADF on the next write)
    for k in range(500):
        fill(ring, k)  # never blocks, never raises
        if k % 20 == 0:
            time.sleep(0.001)
    deadline = time.monotonic() + 5
    while w.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert w.error is not None
    with pytest.raises(OperationError, match="session writer"):
        w.check()
    assert ring.overflow > 0
    w._fd = None
    w.close()


def _write_session(path: Path, n: int, chunk: int, version: int = 2) -> None:
    ring = TelemetryRing(small_layout(), capacity=n + 1)
    w = SessionWriter(path, ring, chunk_records=chunk, chunk_period_s=100.0, format_version=version)
    for k in range(n):
        fill(ring, k)
    w._flush_records(force=True)  # synchronous: exact chunk boundaries for the test
    os.close(w._fd)
    w._fd = None
    w._closed = True


@pytest.mark.parametrize("version", [1, 2])
def test_reader_stops_at_every_possible_torn_tail(tmp_path: Path, version: int):
    p = tmp_path / "e.session"
    _write_session(p, 300, 100, version)  # 3 chunks of 100, no end chunk (as after a crash)
    data = p.read_bytes()
    payload_len = [len(c[3]) for c in _walk_chunks(data)][-1]
    if version == 1:
        assert payload_len == 100 * 24
    chunk_len = 28 + payload_len + 4
    last_start = len(data) - chunk_len
    s = read_session(p)
    assert len(s.records) == 300 and not s.torn_tail and s.end is None and not s.closed_cleanly
    for cut in list(range(last_start + 1, len(data), 97)) + [len(data) - 1, last_start + 27, last_start + 28]:
        t = tmp_path / f"cut{cut}.session"
        t.write_bytes(data[:cut])
        s = read_session(t)
        assert s.torn_tail, cut
        assert len(s.records) == 200, cut
        np.testing.assert_array_equal(s.records["tick"], np.arange(200.0))
        assert s.bytes_valid == last_start


@pytest.mark.parametrize("version", [1, 2])
def test_reader_detects_corruption_in_the_last_chunk(tmp_path: Path, version: int):
    p = tmp_path / "f.session"
    _write_session(p, 300, 100, version)
    data = bytearray(p.read_bytes())
    data[-20] ^= 0x01  # one bit in the last chunk's payload
    p.write_bytes(bytes(data))
    s = read_session(p)
    assert s.torn_tail and "CRC mismatch" in s.tail_reason
    assert len(s.records) == 200


def test_reader_detects_garbage_and_bad_sequence(tmp_path: Path):
    p = tmp_path / "g.session"
    _write_session(p, 200, 100)
    good = p.read_bytes()
    p.write_bytes(good + b"\x00" * 40)
    s = read_session(p)
    assert s.torn_tail and "magic" in s.tail_reason and len(s.records) == 200
    # a well-formed chunk with the wrong sequence number (e.g. spliced from another file)
    bad = encode_chunk(KIND_RECORDS, 7, 200, 1, struct.pack("<3d", 0.0, 1.0, 2.0))
    p.write_bytes(good + bad)
    s = read_session(p)
    assert s.torn_tail and "sequence" in s.tail_reason and len(s.records) == 200


def test_reader_rejects_bad_headers(tmp_path: Path):
    p = tmp_path / "h.session"
    _write_session(p, 10, 10)
    data = bytearray(p.read_bytes())
    q = tmp_path / "h2.session"
    q.write_bytes(b"NOTASESSION" + bytes(data[11:]))
    with pytest.raises(SessionFormatError, match="not a rehab-hil session"):
        read_session(q)
    d2 = bytearray(data)
    d2[20] ^= 0xFF  # inside the header JSON
    q.write_bytes(bytes(d2))
    with pytest.raises(SessionFormatError, match="CRC"):
        read_session(q)
    d3 = bytearray(data)
    d3[8:10] = struct.pack("<H", 99)
    q.write_bytes(bytes(d3))
    with pytest.raises(SessionFormatError, match="version 99"):
        read_session(q)
    q.write_bytes(bytes(data[:10]))
    with pytest.raises(SessionFormatError, match="too short"):
        read_session(q)
    q.write_bytes(b"")
    with pytest.raises(SessionFormatError, match="too short"):
        read_session(q)
    with pytest.raises(FileNotFoundError):
        read_session(tmp_path / "absent.session")


def test_chunk_encoding_golden_layout():
    c = encode_chunk(KIND_RECORDS, 3, 42, 1, b"\x00" * 8)
    assert c[:4] == CHUNK_MAGIC
    magic, kind, flags, seq, first, n, length = struct.unpack_from("<4sHHIQII", c)
    assert (kind, flags, seq, first, n, length) == (1, 0, 3, 42, 1, 8)
    assert struct.unpack_from("<I", c, 28 + 8)[0] == zlib.crc32(c[: 28 + 8])


# ---------------------------------------------------------------- crash safety for real

_CHILD = r"""
import sys, time
from hil.service.telemetry import Field, RecordLayout, TelemetryRing, SessionWriter
lay = RecordLayout((Field("t_s", "s"), Field("tick", "1"), Field("x", "rad")))
ring = TelemetryRing(lay, capacity=1 << 16)
w = SessionWriter(sys.argv[1], ring, metadata={"child": True}, chunk_records=200, chunk_period_s=0.02).start()
k = 0
print("ready", flush=True)
while True:
    row = ring.claim(); row[0] = k * 0.001; row[1] = float(k); row[2] = 2.0 * k; ring.commit()
    k += 1
    if k % 50 == 0:
        time.sleep(0.001)
"""


@pytest.mark.multiprocess
def test_kill_minus_9_loses_at_most_the_last_chunk(tmp_path: Path):
    p = tmp_path / "crash.session"
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(p)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        # wait until a good number of chunks are durable, then read what is there while it writes
        deadline = time.monotonic() + 30
        before = None
        while time.monotonic() < deadline:
            if p.exists() and p.stat().st_size > 60_000:
                before = read_session(p)
                if len(before.records) >= 1000:
                    break
            time.sleep(0.02)
        assert before is not None and len(before.records) >= 1000
        time.sleep(0.05)  # keep writing: the kill lands at an arbitrary point
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    after = read_session(p)
    assert after.end is None  # no clean close
    n = len(after.records)
    assert n >= len(before.records)
    np.testing.assert_array_equal(
        after.records["tick"], np.arange(float(n))
    )  # contiguous prefix, uncorrupted
    np.testing.assert_array_equal(after.records["x"], 2.0 * np.arange(float(n)))
    assert after.header.metadata == {"child": True}
    # whatever is beyond the last valid chunk is less than one chunk
    assert after.bytes_total - after.bytes_valid < 28 + 200 * 24 + 4


# ---------------------------------------------------------------- CAN trace


@pytest.mark.parametrize("suffix", [".asc", ".log", ".blf"])
def test_can_trace_recorder_writes_python_can_logs(tmp_path: Path, suffix: str):
    import can

    path = tmp_path / f"trace{suffix}"
    rec = CanTraceRecorder(path)
    t0 = time.time()
    for k in range(50):
        rec.on_frame(t0 + k * 0.001, 0x181, bytes([k, 1, 2, 3, 4, 5, 6, 7]), is_rx=True)
        rec.on_message(
            can.Message(
                timestamp=t0 + k * 0.001 + 0.0005,
                arbitration_id=0x201,
                data=bytes([k, 0, 0, 0, 0, 0]),
                is_extended_id=False,
                is_rx=False,
            )
        )
    rec.close()
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) == 100 and rec.written == 100 and rec.dropped == 0
    ids = [m.arbitration_id for m in msgs]
    assert ids.count(0x181) == 50 and ids.count(0x201) == 50
    assert bytes(msgs[-2].data)[0] == 49 or bytes(msgs[-1].data)[0] == 49


def test_can_trace_recorder_bad_path(tmp_path: Path):
    with pytest.raises(InitializationError, match="CAN trace"):
        CanTraceRecorder(tmp_path / "trace.unknownformat")


def _walk_chunks(data: bytes):
    """(kind, first, n, payload) for every chunk, in file order."""
    jlen = struct.unpack_from("<8sHHI", data, 0)[3]
    pos = 16 + jlen + 4
    while pos < len(data):
        _m, kind, _f, _seq, first, n, length = struct.unpack_from("<4sHHIQII", data, pos)
        yield kind, first, n, data[pos + 28 : pos + 28 + length]
        pos += 28 + length + 4


def test_an_event_is_always_written_before_the_record_it_precedes(tmp_path: Path):
    import json as _json

    ring = TelemetryRing(small_layout(), capacity=1 << 14)
    w = SessionWriter(tmp_path / "order.session", ring, chunk_records=5, chunk_period_s=0.001).start()
    for k in range(6000):
        if k % 7 == 3:
            w.log_event({"kind": "mark", "k": k})
        fill(ring, k)
        if k % 500 == 0:
            time.sleep(0.001)
    w.close()
    seen: set[int] = set()
    expected = {k for k in range(6000) if k % 7 == 3}
    for kind, first, n, payload in _walk_chunks((tmp_path / "order.session").read_bytes()):
        if kind == 2:
            ev = _json.loads(payload)
            assert ev["record_index"] == ev["k"]
            seen.add(ev["k"])
        elif kind == 1:
            missing = {k for k in expected if k < first + n} - seen
            assert not missing, f"records up to {first + n - 1} written before events {sorted(missing)[:5]}"
    assert seen == expected


@pytest.mark.multiprocess
def test_can_trace_process_records_the_bus_from_outside(tmp_path: Path):
    import random

    import can

    from hil.service.telemetry import start_can_trace_process, stop_can_trace_process

    group = f"239.255.{random.randint(1, 254)}.{random.randint(1, 254)}"
    # A private port: Linux delivers every group joined on a shared port to every socket bound to
    # it, so another simulated bus on python-can's default port would leak into this trace.
    port = random.randint(45000, 49000)
    path = tmp_path / "wire.asc"
    proc = start_can_trace_process(path, interface="udp_multicast", channel=group, port=port)
    try:
        with can.Bus(interface="udp_multicast", channel=group, port=port) as bus:
            time.sleep(0.2)
            for k in range(30):
                bus.send(
                    can.Message(arbitration_id=0x200 + (k % 3), data=bytes([k]) * 4, is_extended_id=False)
                )
                time.sleep(0.002)
            time.sleep(0.5)
    finally:
        rc = stop_can_trace_process(proc)
    assert proc.poll() is not None
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) == 30, rc
    assert [bytes(m.data)[0] for m in msgs] == list(range(30))


def test_can_trace_process_refuses_virtual(tmp_path: Path):
    from hil.errors import NotAvailableError
    from hil.service.telemetry import start_can_trace_process

    with pytest.raises(NotAvailableError, match="virtual"):
        start_can_trace_process(tmp_path / "x.asc", interface="virtual", channel="x")


# ---------------------------------------------------------------- format version 2: size


DATA = Path(__file__).resolve().parent / "data"


def _fill_default(ring: TelemetryRing, n: int, seed: int = 3) -> np.ndarray:
    """n records of the service's layout with awkward values; returns what the tick wrote."""
    rnd = np.random.default_rng(seed)
    lay = ring.layout
    wrote = np.empty(n, dtype=lay.dtype)
    for k in range(n):
        row = ring.claim()
        vals = rnd.normal(size=lay.n) * 10.0 ** rnd.integers(-6, 6, size=lay.n)
        vals[lay.index("tick")] = k
        vals[lay.index("t_s")] = k * 0.001
        vals[lay.index("state_code")] = k % 7
        vals[lay.index("statusword")] = 0x1237 if k % 3 else 0x0637
        if k % 11 == 0:
            vals[lay.index("rls.var_j_h")] = float("inf")
            vals[lay.index("theta_rad")] = float("nan")
            vals[lay.index("y_nm")] = float("nan")
        for i, v in enumerate(vals):
            row[i] = float(v)
        wrote[k] = tuple(vals)
        ring.commit()
    return wrote


def test_v2_keeps_every_float64_field_bit_for_bit_and_float32_fields_as_float32(tmp_path: Path):
    lay = RecordLayout(default_fields(["rls", "kalman_pc"]))
    assert {f.name for f in lay.fields if f.dtype == "<f4"} == set(FLOAT32_FIELDS)
    for name in ("t_s", "tick", "ddtheta_rad_s2", "cos_theta", "y_nm", "rls.j_h_kgm2", "kalman_pc.var_g_h"):
        assert lay.fields[lay.index(name)].dtype == "<f8", name  # what replay reads stays float64
    ring = TelemetryRing(lay, capacity=4096)
    w = SessionWriter(tmp_path / "v2.rhs", ring, chunk_records=333, chunk_period_s=100.0)
    wrote = _fill_default(ring, 2000)
    w.close()
    s = read_session(tmp_path / "v2.rhs")
    assert s.header.version == 2 and s.closed_cleanly and len(s.records) == 2000
    assert s.header.raw["record_size"] == lay.storage_size < lay.record_size
    for f in lay.fields:
        got = s.records[f.name]
        assert got.dtype == np.dtype(f.dtype), f.name
        want = wrote[f.name].astype(f.dtype)
        assert got.tobytes() == want.tobytes(), f.name  # bit for bit, NaN and inf included
    for name in ("state_code", "statusword"):  # small integers survive float32 exactly
        np.testing.assert_array_equal(s.records[name].astype(np.float64), wrote[name])


def test_v2_is_smaller_than_v1_on_the_same_records(tmp_path: Path):
    lay = RecordLayout(default_fields(["rls", "kalman_pc"]))
    sizes = {}
    for version in (1, 2):
        ring = TelemetryRing(lay, capacity=4096)
        w = SessionWriter(
            tmp_path / f"v{version}.rhs",
            ring,
            chunk_records=500,
            chunk_period_s=100.0,
            format_version=version,
            fsync=False,
        )
        t = np.arange(3000) * 0.001
        for k in range(3000):  # smooth signals, as a session has
            row = ring.claim()
            for i in range(lay.n):
                row[i] = math.sin(t[k] * (1 + i)) if i != 1 else float(k)
            ring.commit()
        w.close()
        sizes[version] = (tmp_path / f"v{version}.rhs").stat().st_size
        assert len(read_session(tmp_path / f"v{version}.rhs").records) == 3000
    assert sizes[2] < 0.8 * sizes[1], sizes


def test_a_version_1_file_written_by_the_old_code_still_reads(tmp_path: Path):
    # tests/data/session-v1.rhs was written by the format-1 writer before format 2 existed
    s = read_session(DATA / "session-v1.rhs")
    assert s.header.version == 1 and s.closed_cleanly and len(s.records) == 200
    assert all(s.records.dtype[n] == np.float64 for n in s.records.dtype.names)
    np.testing.assert_array_equal(s.records["tick"], np.arange(200.0))
    assert s.header.metadata["patient_id"] == "P0001"
    assert s.events[0]["kind"] == "transition" and s.events[0]["record_index"] == 100
    # and the format-1 writer (kept for benchmarks) writes the same kind of file
    ring = TelemetryRing(small_layout(), 64)
    w = SessionWriter(tmp_path / "old.rhs", ring, format_version=1, chunk_records=10, chunk_period_s=100.0)
    for k in range(25):
        fill(ring, k)
    w.close()
    old = read_session(tmp_path / "old.rhs")
    assert (
        old.header.version == 1
        and old.header.raw["dtype"] == "<f8"
        and "chunk_encoding" not in old.header.raw
    )
    np.testing.assert_array_equal(old.records["x"], 2.0 * np.arange(25.0))


def test_record_payload_golden_layout():
    lay = RecordLayout((Field("b", "1", dtype="<f4"), Field("a", "1")))
    rows = struct.pack("<4d", 2.0, 1.0, 4.0, 3.0)  # records (b=2, a=1), (b=4, a=3): float64 columns go first
    flags, payload = encode_records(lay, rows)
    assert flags == CHUNK_ZLIB | CHUNK_SHUFFLE == 3
    raw = zlib.decompress(payload)
    a = struct.pack("<2d", 1.0, 3.0)
    b = struct.pack("<2f", 2.0, 4.0)
    want = bytes(a[i + 8 * r] for i in range(8) for r in range(2)) + bytes(
        b[i + 4 * r] for i in range(4) for r in range(2)
    )
    assert raw == want
    rec = decode_records(lay, payload, 2, flags)
    assert (
        rec["a"].tolist() == [1.0, 3.0] and rec["b"].tolist() == [2.0, 4.0] and rec.dtype["b"] == np.float32
    )
    with pytest.raises(ValueError, match="records need"):
        decode_records(lay, payload, 3, flags)


def test_a_record_chunk_that_does_not_inflate_ends_the_valid_prefix(tmp_path: Path):
    p = tmp_path / "z.rhs"
    _write_session(p, 200, 100)
    data = p.read_bytes()
    bad = encode_chunk(
        KIND_RECORDS, 2, 200, 100, b"not zlib at all", CHUNK_ZLIB | CHUNK_SHUFFLE
    )  # a valid CRC
    p.write_bytes(data + bad)
    s = read_session(p)
    assert s.torn_tail and "bad record payload" in s.tail_reason and len(s.records) == 200
    np.testing.assert_array_equal(s.records["tick"], np.arange(200.0))


def test_writer_warns_when_the_file_grows_and_records_its_cost(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
):
    ring = TelemetryRing(small_layout(), 4096)
    w = SessionWriter(
        tmp_path / "big.rhs",
        ring,
        chunk_records=100,
        chunk_period_s=100.0,
        warn_bytes=2000,
        min_free_bytes=1 << 62,
        fsync=False,
    )
    with caplog.at_level("WARNING", logger="hil.service.telemetry"):
        for k in range(3000):
            fill(ring, k)
        w._flush_records(force=True)
    w.close()
    size = (tmp_path / "big.rhs").stat().st_size
    warnings = [r.getMessage() for r in caplog.records]
    assert 1 <= sum("it is not rotated" in m for m in warnings) <= size // 2000
    assert sum("free where the session file" in m for m in warnings) == 1  # once, not per chunk
    assert len(w.chunk_costs_s) == 30 and all(e >= 0 and wr >= 0 for e, wr in w.chunk_costs_s)


def test_a_garbled_record_count_cannot_make_the_reader_allocate_a_huge_array(tmp_path: Path):
    p = tmp_path / "huge.rhs"
    _write_session(p, 200, 100)
    data = p.read_bytes()
    # a CRC-valid chunk that claims 4e9 records in 15 bytes
    p.write_bytes(
        data + encode_chunk(KIND_RECORDS, 2, 200, 0xFFFFFFF0, b"x" * 15, CHUNK_ZLIB | CHUNK_SHUFFLE)
    )
    s = read_session(p)
    assert s.torn_tail and "bad record payload" in s.tail_reason and len(s.records) == 200
