"""Loop machinery: deadline grid, miss accounting, lockstep, GC handling, allocation, OS set-up."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import textwrap
import time
import tracemalloc
from array import array

import pytest

from hil.errors import ConfigError
from hil.service.rtloop import (
    HIST_BINS_US,
    LoopConfig,
    LoopMode,
    LoopStats,
    RealtimeConfig,
    RtLoop,
    gc_frozen,
)

PERIOD_NS = 1_000_000


# ---------------------------------------------------------------- LoopStats (deterministic)


def test_stats_percentiles_and_max_from_known_samples():
    st = LoopStats(PERIOD_NS, 500_000)
    # 1000 ticks: 990 at 10 us, 9 at 100 us, 1 at 700 us (late)
    for _ in range(990):
        st.record(10_400, 5_000, False, False, False, 0)
    for _ in range(9):
        st.record(100_000, 5_000, False, False, False, 0)
    st.record(700_000, 5_000, True, True, False, 0)
    s = st.summary()
    assert s.ticks == 1000
    assert s.wake_p50_us == 11.0  # upper edge of the 10 us bin
    assert s.wake_p99_us == 11.0  # 990th sample is still in the 10 us bin
    assert s.wake_p999_us == 101.0
    assert s.wake_max_us == 700.0
    assert s.missed == 1 and s.late == 1 and s.overruns == 0
    assert s.cost_p50_us == 5.0  # upper bin edge 6 us, capped at the exact max (5 us)


def test_stats_streaks_and_skipped_count_as_missed():
    st = LoopStats(PERIOD_NS, 500_000)
    pattern = [False, True, True, False, True, True, True, False]
    for m in pattern:
        st.record(600_000 if m else 1_000, 1_000, m, m, False, 0)
    assert st.missed == 5
    assert st.longest_streak == 3
    assert st.streak == 0
    # a tick 3.2 periods late: 3 skipped grid points + the late tick itself = 4 in a row
    st.record(3_200_000, 1_000, True, True, False, 3)
    assert st.skipped == 3
    assert st.missed == 9
    assert st.longest_streak == 4
    st.record(1_000, 1_000, False, False, False, 0)
    assert st.streak == 0


def test_stats_overflow_bin_and_empty_summary():
    st = LoopStats(PERIOD_NS, 500_000)
    s = st.summary()
    assert s.ticks == 0 and s.wake_p99_us == 0.0 and s.rate_hz == 0.0
    st.record(50_000_000, 60_000_000, True, True, True, 0)
    assert st.wake_hist[HIST_BINS_US] == 1
    s = st.summary()
    assert s.wake_max_us == 50_000.0
    assert s.wake_p50_us == 50_000.0  # overflow bin reports the exact max


# ---------------------------------------------------------------- the scheduler


@pytest.mark.realtime
def test_deadlines_lie_on_a_fixed_grid_without_drift():
    loop = RtLoop(0.001, spin_s=0.0002)
    deadlines = array("q", bytes(8 * 300))

    def tick(k: int) -> None:
        deadlines[k] = loop.deadline_ns
        if k % 50 == 7:
            time.sleep(0.0025)  # disturb: overruns must not shift the grid

    s = loop.run(tick, max_ticks=300)
    assert s.ticks == 300
    t0 = deadlines[0]
    prev = t0 - PERIOD_NS
    for k in range(300):
        off = deadlines[k] - t0
        assert off % PERIOD_NS == 0, f"tick {k} deadline off grid by {off % PERIOD_NS} ns"
        assert deadlines[k] > prev
        prev = deadlines[k]
    # every disturbed tick overran into the next period, so misses were counted
    assert s.overruns >= 6
    assert s.missed >= 6
    # the grid points that passed during a 2.5-period tick were skipped, not replayed in a burst
    assert s.skipped >= 6


@pytest.mark.realtime
def test_wake_latency_is_never_negative_and_costs_are_recorded():
    loop = RtLoop(0.0005)
    wakes = []
    s = loop.run(lambda k: wakes.append(loop.stats.last_wake_ns), max_ticks=100)
    assert s.ticks == 100
    assert min(wakes) >= 0
    assert s.wake_max_us >= s.wake_p99_us >= s.wake_p50_us >= 0
    assert s.cost_max_us > 0
    d = s.to_dict()
    for key in (
        "rate_hz",
        "ticks",
        "missed",
        "wake_p50_us",
        "wake_p99_us",
        "wake_max_us",
        "longest_miss_streak",
    ):
        assert key in d
    json.dumps(d)


def test_tick_returning_false_and_request_stop_end_the_run():
    loop = RtLoop(0.001)
    s = loop.run(lambda k: k < 9)
    assert s.ticks == 10
    loop2 = RtLoop(0.001)

    def tick(k: int) -> None:
        if k == 4:
            loop2.request_stop()

    assert loop2.run(tick).ticks == 5


def test_exception_in_tick_propagates_after_recording():
    loop = RtLoop(0.001)

    def tick(k: int) -> None:
        if k == 3:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        loop.run(tick)
    assert loop.stats.ticks == 4


def test_lockstep_never_sleeps_and_never_misses():
    # A 1 s period in real time would take 2000 s here; lockstep returns as fast as ticks go.
    loop = RtLoop(1.0, mode=LoopMode.LOCKSTEP, spin_s=0.0)
    s = loop.run(lambda k: None, max_ticks=2000)
    assert s.mode == "lockstep"
    assert s.ticks == 2000
    assert s.missed == 0 and s.skipped == 0 and s.wake_max_us == 0.0
    assert s.rate_hz > 10.0  # ticks per second of the run, far more than 1/period


def test_lockstep_records_blocking_tick_cost():
    import threading

    ev = threading.Event()
    loop = RtLoop(0.001, mode=LoopMode.LOCKSTEP, spin_s=0.0)

    def tick(k: int) -> None:
        ev.wait(0.002)  # stands for blocking on the drive's TPDOs

    s = loop.run(tick, max_ticks=20)
    assert s.cost_p50_us >= 2000.0


def test_manual_wait_next_tick_done_api():
    loop = RtLoop(0.001)
    loop.start()
    for _ in range(5):
        loop.wait_next()
        loop.tick_done()
    loop.wait_next()  # not finished explicitly: the next wait_next finalises it
    loop.wait_next()
    loop.tick_done()
    assert loop.stats.ticks == 7
    assert loop.tick_index == 6


def test_bad_loop_parameters_raise_config_error_naming_the_key():
    with pytest.raises(ConfigError, match="loop.period_s"):
        RtLoop(0.0)
    with pytest.raises(ConfigError, match="loop.spin_s"):
        RtLoop(0.001, spin_s=0.01)
    with pytest.raises(ConfigError, match="loop.late_threshold_s"):
        RtLoop(0.001, late_threshold_s=0.002)


def test_loop_config_from_mapping():
    cfg = LoopConfig.from_mapping(
        {"period_s": 0.002, "mode": "lockstep", "realtime": {"priority": 10, "cpus": [1]}}, source="x.yaml"
    )
    assert cfg.mode is LoopMode.LOCKSTEP and cfg.period_s == 0.002
    assert cfg.realtime.priority == 10 and cfg.realtime.cpus == (1,)
    loop = RtLoop.from_config(cfg)
    assert loop.period_ns == 2_000_000
    with pytest.raises(ConfigError, match=r"x.yaml.*loop.mode.*realtime, lockstep"):
        LoopConfig.from_mapping({"mode": "fast"}, source="x.yaml")
    with pytest.raises(ConfigError, match="loop.perod_s"):
        LoopConfig.from_mapping({"perod_s": 0.001})
    with pytest.raises(ConfigError, match="realtime.priority"):
        LoopConfig.from_mapping({"realtime": {"priority": 100}})
    with pytest.raises(ConfigError, match="realtime.cpus"):
        RealtimeConfig(cpus=())
    with pytest.raises(ConfigError, match="realtime.switch_interval_s"):
        LoopConfig.from_mapping({"realtime": {"switch_interval_s": 1.0}})
    with pytest.raises(ConfigError, match="realtime.lock_memory"):
        LoopConfig.from_mapping({"realtime": {"lock_memory": "yes"}})


def test_an_unknown_key_of_loop_or_realtime_names_the_key_the_file_and_the_allowed_keys():
    with pytest.raises(ConfigError) as err:
        LoopConfig.from_mapping({"period_s": 0.001, "perod_s": 0.001, "mdoe": "lockstep"}, source="x.yaml")
    assert (err.value.message, err.value.key, err.value.source) == ("unknown key", "loop.perod_s", "x.yaml")
    assert err.value.allowed == "late_threshold_s, mode, period_s, realtime, spin_s"
    with pytest.raises(ConfigError) as err:
        RealtimeConfig.from_mapping({"priorty": 10}, source="y.yaml")
    assert (err.value.message, err.value.key, err.value.source) == (
        "unknown key",
        "realtime.priorty",
        "y.yaml",
    )
    assert err.value.allowed == "cpus, lock_memory, priority, switch_interval_s, timer_slack_ns"


# ---------------------------------------------------------------- GC and allocation


def test_gc_frozen_disables_and_restores():
    assert gc.isenabled()
    with gc_frozen():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
    gc.disable()
    try:
        with gc_frozen():
            pass
        assert not gc.isenabled()  # restores the *previous* state
    finally:
        gc.enable()


def _gen0_counts_over_ticks(tick_body, n: int = 3000) -> tuple[int, int]:
    """Run the real loop (lockstep, so it is quick) and sample gc gen-0 counts inside ticks."""
    counts = array("q", bytes(8 * n))
    loop = RtLoop(0.001, mode=LoopMode.LOCKSTEP, spin_s=0.0)

    def tick(k: int) -> None:
        tick_body()
        counts[k] = gc.get_count()[0]

    with gc_frozen():
        loop.run(tick, max_ticks=n)
    return counts[100], counts[n - 1]


def test_loop_machinery_leaves_no_gc_tracked_objects_per_tick():
    def nothing() -> None:
        return None

    first, last = _gen0_counts_over_ticks(nothing)
    assert last == first, f"{last - first} GC-tracked objects accumulated over 2900 ticks"


def test_allocation_check_detects_an_allocating_tick():
    keep = []

    def leaky() -> None:
        keep.append([])

    first, last = _gen0_counts_over_ticks(leaky)
    assert last - first >= 2800


def test_realtime_loop_machinery_memory_does_not_grow():
    loop = RtLoop(0.0002, spin_s=0.0002)
    mem = array("q", bytes(8 * 2000))

    def tick(k: int) -> None:
        mem[k] = tracemalloc.get_traced_memory()[0]

    tracemalloc.start()
    try:
        with gc_frozen():
            loop.run(tick, max_ticks=2000)
    finally:
        tracemalloc.stop()
    assert mem[1999] - mem[100] < 1024, "the scheduler's per-tick path retained memory"


# ---------------------------------------------------------------- OS set-up (in a subprocess)


def _run_child(code: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_configure_realtime_reports_and_never_raises():
    rep = _run_child(
        """
        import json, os
        from hil.service.rtloop import configure_realtime, RealtimeConfig
        r = configure_realtime(RealtimeConfig(priority=1, cpus=(0,), timer_slack_ns=1, lock_memory=False,
                                              switch_interval_s=0.0005))
        d = r.to_dict()
        d["policy_now"] = os.sched_getscheduler(0)
        print(json.dumps(d))
        """
    )
    assert rep["timer_slack_granted"] is True
    # real-time tasks get no timer slack at all on recent kernels (reported as 0)
    assert rep["timer_slack_ns"] == (0 if rep["fifo_granted"] else 1) or rep["timer_slack_ns"] == 1
    assert rep["affinity"] == [0] and rep["affinity_granted"] is True
    assert rep["fifo_requested"] is True
    assert rep["switch_interval_s"] == pytest.approx(0.0005)
    if rep["fifo_granted"]:
        assert rep["sched_policy"] == "SCHED_FIFO" and rep["priority"] == 1
    else:
        assert any("SCHED_FIFO" in n for n in rep["notes"])


def test_configure_realtime_reports_what_was_refused():
    rep = _run_child(
        """
        import json, os
        from hil.service.rtloop import configure_realtime, RealtimeConfig
        r = configure_realtime(RealtimeConfig(cpus=(4095,), timer_slack_ns=1))
        print(json.dumps(r.to_dict()))
        """
    )
    assert rep["affinity_granted"] is False
    assert any("CPU affinity" in n for n in rep["notes"])
    assert rep["fifo_requested"] is False and rep["sched_policy"] == "SCHED_OTHER"
    assert rep["timer_slack_ns"] == 1 and rep["timer_slack_granted"] is True


def test_loop_config_types_live_in_the_config_layer():
    # hil.config composes them without importing the service; the loop re-exports the same objects
    import hil.config.loop as config_loop
    import hil.service.rtloop as rtloop

    for name in ("LoopConfig", "LoopMode", "RealtimeConfig"):
        assert getattr(rtloop, name) is getattr(config_loop, name)
        assert getattr(config_loop, name).__module__ == "hil.config.loop"
