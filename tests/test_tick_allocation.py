"""What the service tick allocates, measured with tracemalloc (the allocator, not the gc counters).

The whole tick runs in lockstep against the simulated drive in its own process (udp_multicast), so
only this process is traced: drive I/O (python-can), state filter, RTOB, every configured
estimator, feed-forward, supervisor, PID and the telemetry ring push. The session writer is off
(``telemetry.record: false``): it is a thread of its own, off the tick, and tracemalloc cannot
tell threads apart. The ring is still filled every tick.

What tracemalloc sees: every block requested from Python's allocators. What it cannot see:
objects served from CPython's free lists (floats, small tuples, frames in 3.11+), which cost no
allocator call. "Allocates nothing" below means "no allocator call", and that is what is measured:

- retained: traced memory after N ticks minus before, attributed by line (snapshot diff);
- transient, per tick: the peak of traced memory within the tick minus its level at the tick's
  start (``tracemalloc.reset_peak``), so a block allocated and freed inside the tick counts;
  This is a lower bound: a block allocated after one of the same size was freed in the same
  interval does not raise the peak;
- where: the same peak, per interval between the entry and exit of the tick's stages (the drive's
  poll/write/send_sync, filter, RTOB, estimators, feed-forward, supervisor, PID, ring), each
  interval charged to the innermost stage running.

Run with ``-s`` to see the figures as JSON (they are printed either way).
"""

from __future__ import annotations

import json
import random
import tracemalloc
from pathlib import Path
from typing import Any

import pytest
import yaml
from rigs import open_and_start, run_ticks, service_config

from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S

N_WARM = 2000
N = 2000
#: The stages whose allocations are python-can's (its send and receive path), reported, not bounded.
LIBRARY_STAGES = ("drive.poll", "drive.send_sync")


def _service(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> HilService:
    monkeypatch.setenv("CAN_CONFIG", json.dumps({"port": random.randrange(20000, 60000)}))
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text(yaml.safe_dump({"sim": {"theta0_rad": -0.7, "theta_min_rad": -0.7}}), encoding="utf-8")
    sim_factory("udp_multicast", mcast_group, config=sim_cfg, lockstep=True)
    cfg = service_config(
        "unused",
        tmp_path,
        bus={"interface": "udp_multicast", "channel": mcast_group},
        telemetry={"record": False},
    )  # estimators: the default runs all five
    return HilService(cfg, install_signal_handlers=False)


class StageMeter:
    """Charge traced-memory peaks to the innermost running stage (wrappers on the instances)."""

    def __init__(self) -> None:
        self.bytes: dict[str, int] = {}
        self.calls: dict[str, int] = {}
        self.stack: list[str] = ["tick (own code)"]
        self.level = 0
        self.patched: list[tuple[type, str, Any]] = []

    def _close_interval(self) -> None:
        cur, peak = tracemalloc.get_traced_memory()
        top = self.stack[-1]
        self.bytes[top] = self.bytes.get(top, 0) + max(0, peak - self.level)
        tracemalloc.reset_peak()
        self.level = tracemalloc.get_traced_memory()[0]

    def wrap(self, obj: Any, attr: str, name: str) -> None:
        """Wrap ``attr`` on ``obj``'s class (the per-tick types have __slots__); :meth:`restore` undoes it."""
        cls = type(obj)
        if any(c is cls and a == attr for c, a, _ in self.patched):
            return
        fn = getattr(cls, attr)
        meter = self

        def wrapped(inst: Any, *a: Any) -> Any:
            meter._close_interval()
            meter.stack.append(name)
            meter.calls[name] = meter.calls.get(name, 0) + 1
            try:
                return fn(inst, *a)
            finally:
                meter._close_interval()
                meter.stack.pop()

        self.patched.append((cls, attr, cls.__dict__.get(attr)))
        setattr(cls, attr, wrapped)

    def restore(self) -> None:
        for cls, attr, old in reversed(self.patched):
            if old is None:
                delattr(cls, attr)
            else:
                setattr(cls, attr, old)
        self.patched.clear()


def _stages(svc: HilService, meter: StageMeter) -> None:
    meter.wrap(svc.drive, "poll", "drive.poll")
    meter.wrap(svc.drive, "write", "drive.write")
    meter.wrap(svc.drive, "send_sync", "drive.send_sync")
    meter.wrap(svc.filter, "update", "state filter")
    meter.wrap(svc.rtob, "update", "rtob")
    for e in svc.estimators:
        meter.wrap(e, "update", f"estimator {e.name}")
    meter.wrap(svc.ff, "update", "feed-forward")
    meter.wrap(svc.sup, "observe", "supervisor.observe")
    meter.wrap(svc.sup, "limit", "supervisor.limit")
    meter.wrap(svc.pid, "update", "pid")
    meter.wrap(svc.ring, "claim", "ring.claim")
    meter.wrap(svc.ring, "commit", "ring.commit")


class _Noop:
    __slots__ = ()

    def f(self) -> None:
        return None


def meter_cost_per_call(n: int = 2000) -> float:
    """Bytes the meter charges to a stage that allocates nothing: its own reading of the traced
    memory (two ints above the small-int cache per interval). Subtracted from every stage."""
    meter = StageMeter()
    obj = _Noop()
    meter.wrap(obj, "f", "noop")
    tracemalloc.start(8)
    try:
        for _ in range(50):
            obj.f()
        meter.bytes.clear()
        meter.calls.clear()
        tracemalloc.reset_peak()
        meter.level = tracemalloc.get_traced_memory()[0]
        for _ in range(n):
            obj.f()
    finally:
        tracemalloc.stop()
        meter.restore()
    return meter.bytes.get("noop", 0) / n


def measure(svc: HilService, n: int = N, per_stage: bool = False) -> dict[str, Any]:
    """Run n ticks under tracemalloc (after the caller's warm-up); the figures as a dict."""
    loop = svc.loop
    tick = svc._tick
    per_tick = [0] * n
    meter = StageMeter()
    noop = _Noop()
    if per_stage:
        _stages(svc, meter)
        meter.wrap(noop, "f", "noop")  # the meter's own cost, in the same heap state as the stages
    tracemalloc.start(8)
    try:
        run_ticks(svc, 50)  # tracemalloc's own first-use allocations
        snap0 = tracemalloc.take_snapshot()
        cur0 = tracemalloc.get_traced_memory()[0]
        for i in range(n):
            loop.wait_next()
            tracemalloc.reset_peak()
            meter.level = start = tracemalloc.get_traced_memory()[0]
            tick()
            if per_stage:
                noop.f()
                meter._close_interval()
            per_tick[i] = tracemalloc.get_traced_memory()[1] - start if not per_stage else 0
            loop.tick_done()
        cur1 = tracemalloc.get_traced_memory()[0]
        snap1 = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
        meter.restore()
    here = Path(__file__).name
    flt = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, f"*{here}")]
    diff = snap1.filter_traces(flt).compare_to(snap0.filter_traces(flt), "lineno")
    retained = [(str(d.traceback[0]), d.size_diff, d.count_diff) for d in diff if d.size_diff or d.count_diff]
    srt = sorted(per_tick)
    return {
        "ticks": n,
        "traced_memory_growth_bytes": cur1 - cur0,  # includes the snapshots' own Python objects
        "retained_bytes": sum(d.size_diff for d in diff),
        "retained_top": retained[:10],
        "transient_bytes_per_tick": {
            "median": srt[n // 2],
            "p99": srt[int(n * 0.99)],
            "max": srt[-1],
            "ticks_allocating": sum(1 for b in per_tick if b),
        },
        "stage_bytes_per_tick": {k: v / n for k, v in sorted(meter.bytes.items(), key=lambda kv: -kv[1])},
        "stage_calls_per_tick": {k: v / n for k, v in meter.calls.items()},
        "est_updates": svc.est_updates,
    }


def net_stage_bytes(staged: dict[str, Any], noise_per_call: float) -> dict[str, float]:
    """Transient bytes per tick of each stage less the meter's own cost (one interval per call). The
    tick's own code is charged one interval per stage call (the one closed at the stage's entry),
    one for the no-op probe and one at the tick's end."""
    calls = dict(staged["stage_calls_per_tick"])
    out = {}
    for name, b in staged["stage_bytes_per_tick"].items():
        n_intervals = sum(calls.values()) + 2.0 if name == "tick (own code)" else calls.get(name, 0.0)
        out[name] = round(b - noise_per_call * n_intervals, 1)
    return out


def run_measurement(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> dict:
    svc = _service(sim_factory, mcast_group, tmp_path, monkeypatch)
    try:
        open_and_start(svc)
        run_ticks(svc, N_WARM)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        updates0 = svc.est_updates
        whole = measure(svc)
        staged = measure(svc, per_stage=True)
        assert svc.sup.state is S.EXERCISING
        assert svc.est_updates - updates0 > 2 * N * 0.9  # the estimators ran in (nearly) every measured tick
    finally:
        svc.close()
    noise = staged["stage_bytes_per_tick"].pop("noop") / staged["stage_calls_per_tick"].pop("noop")
    return {
        "whole_tick": whole,
        "by_stage": staged,
        "meter_noise_bytes_per_call": noise,
        "net_stage_bytes_per_tick": net_stage_bytes(staged, noise),
    }


@pytest.mark.multiprocess
def test_tick_allocation_measured_by_tracemalloc(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    res = run_measurement(sim_factory, mcast_group, tmp_path, monkeypatch)
    with capsys.disabled():
        print("\n" + json.dumps(res, indent=1))
    whole = res["whole_tick"]
    # nothing is retained per tick: a few blocks over 2000 ticks (lazily created state), not 2000
    assert whole["retained_bytes"] < 4096, whole["retained_top"]
    net = res["net_stage_bytes_per_tick"]
    assert set(net) >= {"drive.poll", "drive.send_sync", "rtob", "pid", "supervisor.observe", "ring.claim"}, (
        net
    )
    # Our own stages: at most a small object or two per tick each (a counter past 256 is a new
    # 32-byte int per increment: CPython caches only -5..256), and little in all.
    ours = {k: v for k, v in net.items() if k not in LIBRARY_STAGES}
    assert all(v < 100.0 for v in ours.values()), ours
    assert sum(ours.values()) < 512.0, ours
    # The library's share, reported rather than hidden: python-can's udp_multicast backend packs
    # every frame with msgpack.packb (a 256 KiB buffer, freed again) and unpacks every frame read
    # into a new can.Message. On SocketCAN the receive path still builds a Message per frame.
    assert net["drive.poll"] > 0 and net["drive.send_sync"] > 0


def test_the_meter_sees_an_allocating_stage() -> None:
    # the measurement can fail: a stage that keeps a 1 KiB bytearray per call is charged ~1 KiB
    class Leaky:
        __slots__ = ("keep",)

        def __init__(self) -> None:
            self.keep: list[bytearray] = []

        def f(self) -> None:
            self.keep.append(bytearray(1024))

    meter = StageMeter()
    obj = Leaky()
    meter.wrap(obj, "f", "leaky")
    tracemalloc.start(1)
    try:
        meter.level = tracemalloc.get_traced_memory()[0]
        for _ in range(100):
            obj.f()
    finally:
        tracemalloc.stop()
        meter.restore()
    per_call = meter.bytes["leaky"] / 100
    assert 1024 <= per_call < 1400, per_call  # a 1 KiB bytearray (plus its header and the list's growth)
    assert meter_cost_per_call(200) < 100  # against the meter's own cost on a stage that allocates nothing
