#!/usr/bin/env python3
"""Benchmark of the CiA 402 driver's cyclic path: frames per tick, bus load, per-tick cost.

Prints one JSON object. Sections:

- ``frames_per_tick``: from the configuration (RPDO1 + SYNC + master heartbeat / N from the
  master; TPDO1 + TPDO2 + drive heartbeat / M from the drive), and, with ``--measure-bus``,
  counted on the wire by a listener while the driver runs in lockstep against the simulated
  drive (``drivers.sim``) on a ``virtual`` bus.
- ``bus_load``: bits per tick and load at ``--bitrate`` and ``--rate-hz``. A classic CAN 2.0A
  data frame with n data bytes has 47 + 8n bits without stuffing (SOF 1, ID 11, RTR 1, IDE 1,
  r0 1, DLC 4, data 8n, CRC 15, CRC delimiter 1, ACK 2, EOF 7, intermission 3). Stuff bits are
  inserted after 5 equal bits in SOF..CRC (34 + 8n bits): worst case floor((34 + 8n - 1) / 4).
  ``exact`` stuffs the real bit stream (with the real CRC-15) of representative frames.
- ``cost_us``: per-tick driver CPU cost without bus I/O: ``write()`` (conversion, clamp) +
  controlword selection + RPDO1 pack + dispatch and decode of TPDO1 and TPDO2; median and p99
  over ``--ticks`` ticks, in microseconds. With ``--measure-bus`` also the wall time of a full
  lockstep ``send_sync()`` + ``poll()`` round trip through the virtual bus and the simulated
  drive's thread (dominated by the bus and the other thread, not by the driver).

- ``bus_budget``: the load for 125/250/500/1000 kbit/s and 1 or 2 axes (``--bitrates``,
  ``--axes``) at ``--rate-hz``, from the frames per tick of the drive profile's layout
  (``--profile epos4|generic``: TPDO2 is 8 or 6 bytes) with worst-case bit stuffing, and, with
  ``--measure-bus``, from the frame counts measured on the wire (per-axis frames times the
  axes, SYNC and the master heartbeat once). Each axis is one drive with its own RPDO1, TPDO1,
  TPDO2 and heartbeat; SYNC and the master heartbeat are shared. ``holds`` is true when the
  worst-case load is at most ``--max-load`` (0.8: a fifth of the bus left for EMCY, SDO and
  arbitration delays, so that every TPDO answering a SYNC arrives within the period);
  ``max_rate_hz`` is the loop rate at which the worst case reaches that load.

Timing figures are noisy on a shared machine; rerun on a quiet one.

Usage: ``python tools/bench_driver.py [--ticks 20000] [--measure-bus] [--rate-hz 1000] [--profile generic]``
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
import uuid
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can

from drivers.base import BusConfig, DrivePhase
from drivers.cia402 import codec as c
from drivers.cia402 import statemachine as sm
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive


# ------------------------------------------------------------------------------ CAN bit math
def _crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bits(can_id: int, data: bytes) -> dict[str, int]:
    """Exact length in bits of a CAN 2.0A data frame, with and without stuff bits."""
    n = len(data)
    bits = [0]  # SOF
    bits += [(can_id >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR, IDE, r0
    bits += [(n >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuffed = 0
    run_bit, run_len = bits[0], 1
    for b in bits[1:]:
        if b == run_bit:
            run_len += 1
            if run_len == 5:
                stuffed += 1
                run_bit, run_len = 1 - b, 1  # the stuff bit starts a new run
                continue
        else:
            run_bit, run_len = b, 1
    nominal = 47 + 8 * n
    worst = nominal + (34 + 8 * n - 1) // 4
    return {"nominal": nominal, "exact": nominal + stuffed, "worst_case": worst}


# ------------------------------------------------------------------------------ helpers
def _stats_us(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    return {
        "median_us": round(statistics.median(s) / 1e3, 3),
        "p99_us": round(s[int(0.99 * (len(s) - 1))] / 1e3, 3),
        "max_us": round(s[-1] / 1e3, 3),
        "n": len(s),
    }


def _offline_drive(cfg: Cia402Config, period_s: float) -> Cia402Drive:
    """A driver wired for its cyclic codecs only (no bus): the shipped DCF's units."""
    d = Cia402Drive(BusConfig(interface="virtual", channel="bench-offline"), cfg, period_s=period_s)
    d.scale = c.UnitScale(512871e-6, cfg.gear_ratio, 3200, 1.0 / 60.0)
    d._max_torque_nm = 13.33  # noqa: SLF001 - benchmark wiring
    d._build_cyclic(can)  # noqa: SLF001
    d._cia_state = sm.Cia402State.OPERATION_ENABLED  # noqa: SLF001
    d._target = sm.Cia402State.OPERATION_ENABLED  # noqa: SLF001
    d.state.phase = DrivePhase.ENABLED
    return d


def bench_cost(ticks: int, cfg: Cia402Config, period_s: float) -> dict[str, Any]:
    d = _offline_drive(cfg, period_s)
    ids = c.cob_ids(cfg.node_id)
    tpdo1 = can.Message(
        arbitration_id=ids.tpdo1, data=c.encode_tpdo1(0x1237, 12345, 321), is_extended_id=False
    )
    tpdo2 = can.Message(arbitration_id=ids.tpdo2, data=c.encode_tpdo2(-150, 2142), is_extended_id=False)
    handle = d._handle  # noqa: SLF001
    nextcw = d._next_controlword  # noqa: SLF001
    pack = c.RPDO1.pack_into
    buf = d._rpdo_msg.data  # noqa: SLF001
    perf = time.perf_counter_ns
    out: list[int] = [0] * ticks
    gc.collect()
    gc.disable()
    try:
        for k in range(ticks):
            t0 = perf()
            d._rx_flags = 0  # noqa: SLF001 - what send_sync does
            handle(tpdo1)
            handle(tpdo2)
            d.write(1.25, 0.5)
            pack(buf, 0, nextcw(), d._torque_pm, d._offset_pm)  # noqa: SLF001
            out[k] = perf() - t0
    finally:
        gc.enable()
    assert d.state.sample_index == ticks
    return _stats_us(out)


def bench_bus(ticks: int, cfg: Cia402Config, period_s: float) -> dict[str, Any]:
    try:
        from drivers.sim.config import SimDriveConfig
        from drivers.sim.drive import SimDrive
    except ImportError as err:
        return {"skipped": f"simulated drive not available: {err}"}
    import dataclasses

    # a 1 s consumer heartbeat, as the tests use: a shared VM stalls the process for 100+ ms at
    # times, and the 0.1 s default then quick-stops the simulated drive mid-measurement
    cfg = dataclasses.replace(cfg, drive_heartbeat_timeout_s=max(cfg.drive_heartbeat_timeout_s, 1.0))
    channel = f"bench-{uuid.uuid4().hex}"
    bus_cfg = BusConfig(interface="virtual", channel=channel)
    sim = SimDrive(
        bus_cfg,
        SimDriveConfig(
            lockstep=True,
            period_s=period_s,
            producer_heartbeat_ms=round(cfg.drive_producer_heartbeat_s * 1000),
        ),
    )
    sim.start()
    listener = None
    try:
        with Cia402Drive(bus_cfg, cfg, period_s=period_s, lockstep=True) as d:
            d.open()
            d.request_enable()
            for _ in range(20):
                d.send_sync()
                d.poll(1.0)
            listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
            perf = time.perf_counter_ns
            rt: list[int] = [0] * ticks
            gc.collect()
            gc.disable()
            try:
                for k in range(ticks):
                    t0 = perf()
                    d.send_sync()
                    d.poll(1.0)
                    d.write(0.5, 0.0)
                    rt[k] = perf() - t0
            finally:
                gc.enable()
            counts: dict[str, int] = {}
            names = {
                c.COB_SYNC: "sync",
                d._ids.rpdo1: "rpdo1",
                d._ids.tpdo1: "tpdo1",  # noqa: SLF001
                d._ids.tpdo2: "tpdo2",
                d._ids.heartbeat: "drive_heartbeat",  # noqa: SLF001
                c.COB_HEARTBEAT_BASE + cfg.master_node_id: "master_heartbeat",
            }
            while (m := listener.recv(0.0)) is not None:
                key = names.get(m.arbitration_id, f"0x{m.arbitration_id:03X}")
                counts[key] = counts.get(key, 0) + 1
            phase = d.state.phase.value
    finally:
        if listener is not None:
            listener.shutdown()
        sim.stop()
    return {
        "ticks": ticks,
        "phase_at_end": phase,
        "frames_per_tick_measured": round(sum(counts.values()) / ticks, 4),
        "frames_by_kind": counts,
        "lockstep_roundtrip": _stats_us(rt),
    }


def _profile_layouts(name: str) -> Any:
    """The shipped dictionary of profile ``name`` resolved (the layouts the driver maps)."""
    from drivers.cia402.profiles import PROFILES

    cfg = Cia402Config(profile=name, velocity_unit="increments_per_s" if name == "generic" else None)
    return PROFILES[name], cfg.resolve_profile(cfg.load_od())


def bus_budget(
    profile: Any,
    *,
    rate_hz: float,
    bitrates: list[int],
    axes: list[int],
    n_hb: int,
    m_hb: int,
    max_load: float,
    measured: dict[str, int] | None = None,
    measured_ticks: int = 0,
) -> dict[str, Any]:
    """Bus load per (bitrate, axes), worst-case stuffing; see the module docstring."""
    ids = c.cob_ids(1)
    per_axis = {  # frames per tick, bits per frame (worst case), for one drive
        "rpdo1": (1.0, frame_bits(ids.rpdo1, bytes(profile.rpdo.size))["worst_case"]),
        "tpdo1": (1.0, frame_bits(ids.tpdo1, bytes(profile.tpdo1.size))["worst_case"]),
        "tpdo2": (1.0, frame_bits(ids.tpdo2, bytes(profile.tpdo2.size))["worst_case"]),
        "drive_heartbeat": ((1.0 / m_hb) if m_hb else 0.0, frame_bits(ids.heartbeat, b"\x05")["worst_case"]),
    }
    shared = {
        "sync": (1.0, frame_bits(c.COB_SYNC, b"")["worst_case"]),
        "master_heartbeat": (1.0 / n_hb, frame_bits(0x77F, b"\x05")["worst_case"]),
    }
    bits_axis = sum(r * b for r, b in per_axis.values())
    bits_shared = sum(r * b for r, b in shared.values())
    meas_axis = meas_shared = None
    if measured and measured_ticks:
        rate = {k: v / measured_ticks for k, v in measured.items()}
        meas_axis = sum(rate.get(k, 0.0) * b for k, (_, b) in per_axis.items())
        meas_shared = sum(rate.get(k, 0.0) * b for k, (_, b) in shared.items())
    rows = []
    for br in bitrates:
        for n in axes:
            bits = bits_shared + n * bits_axis
            load = bits * rate_hz / br
            row: dict[str, Any] = {
                "bitrate_bps": br,
                "axes": n,
                "frames_per_tick": round(
                    sum(r for r, _ in shared.values()) + n * sum(r for r, _ in per_axis.values()), 4
                ),
                "bits_per_tick_worst": round(bits, 1),
                "load_worst": round(load, 4),
                "holds": load <= max_load,
                "max_rate_hz": round(max_load * br / bits, 1),
            }
            if meas_axis is not None and meas_shared is not None:
                row["load_measured_frames"] = round((meas_shared + n * meas_axis) * rate_hz / br, 4)
            rows.append(row)
    return {
        "profile": profile.spec.name,
        "frame_bytes": {"rpdo1": profile.rpdo.size, "tpdo1": profile.tpdo1.size, "tpdo2": profile.tpdo2.size},
        "rate_hz": rate_hz,
        "max_load": max_load,
        "rows": rows,
        "holds_at_rate": [f"{r['bitrate_bps'] // 1000} kbit/s x {r['axes']}" for r in rows if r["holds"]],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    ap.add_argument(
        "--measure-bus", action="store_true", help="also run against the simulated drive on a virtual bus"
    )
    ap.add_argument(
        "--profile",
        choices=("epos4", "generic"),
        default="epos4",
        help="drive profile whose PDO layout sets the frame sizes of bus_budget",
    )
    ap.add_argument("--bitrates", type=int, nargs="+", default=[125_000, 250_000, 500_000, 1_000_000])
    ap.add_argument("--axes", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--max-load", type=float, default=0.8, help="worst-case load that still holds the rate")
    args = ap.parse_args(argv)
    period_s = 1.0 / args.rate_hz
    cfg = Cia402Config()
    n_hb = cfg.heartbeat_every_n_cycles(period_s)
    m_hb = max(1, round(cfg.drive_producer_heartbeat_s / period_s)) if cfg.drive_producer_heartbeat_s else 0
    ids = c.cob_ids(cfg.node_id)
    frames = {
        "rpdo1": (1.0, frame_bits(ids.rpdo1, c.encode_rpdo1(0x000F, 187, 75))),
        "sync": (1.0, frame_bits(c.COB_SYNC, b"")),
        "master_heartbeat": (1.0 / n_hb, frame_bits(0x700 + cfg.master_node_id, b"\x05")),
        "tpdo1": (1.0, frame_bits(ids.tpdo1, c.encode_tpdo1(0x1237, -12345, 187))),
        "tpdo2": (1.0, frame_bits(ids.tpdo2, c.encode_tpdo2(-150, 2142))),
        "drive_heartbeat": ((1.0 / m_hb) if m_hb else 0.0, frame_bits(ids.heartbeat, b"\x05")),
    }
    bits = {k: sum(rate * fb[k] for rate, fb in frames.values()) for k in ("nominal", "exact", "worst_case")}
    load = {k: round(v * args.rate_hz / args.bitrate, 4) for k, v in bits.items()}
    result: dict[str, Any] = {
        "rate_hz": args.rate_hz,
        "bitrate_bps": args.bitrate,
        "frames_per_tick": {
            "total": round(sum(rate for rate, _ in frames.values()), 4),
            "master": round(2 + 1 / n_hb, 4),
            "drive": round(2 + ((1 / m_hb) if m_hb else 0.0), 4),
            "detail": {k: {"per_tick": round(rate, 4), "bits": fb} for k, (rate, fb) in frames.items()},
        },
        "bus_load": {
            "bits_per_tick": {k: round(v, 2) for k, v in bits.items()},
            "load_fraction": load,
            "formula": "bits = 47 + 8n (+ stuff bits: exact from the real bit stream; worst floor((34+8n-1)/4)); "
            "load = sum(frames/tick x bits) x rate / bitrate",
        },
        "cost_us": {"encode_decode_per_tick": bench_cost(args.ticks, cfg, period_s)},
        "note": "timings are from a shared, noisy machine; medians/p99 are indicative only",
    }
    if args.measure_bus:
        result["bus_run"] = bench_bus(min(args.ticks, 5000), cfg, period_s)
    run = result.get("bus_run") or {}
    _spec, resolved = _profile_layouts(args.profile)
    result["bus_budget"] = bus_budget(
        resolved,
        rate_hz=args.rate_hz,
        bitrates=args.bitrates,
        axes=args.axes,
        n_hb=n_hb,
        m_hb=m_hb,
        max_load=args.max_load,
        measured=run.get("frames_by_kind"),
        measured_ticks=run.get("ticks", 0),
    )
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
