"""tools/bench_loop.py's counting, which every loop in the comparison goes through."""

from __future__ import annotations

import numpy as np
from rigs import load_tool

BENCH = load_tool("bench_loop")
P = 1_000_000  # 1 ms in ns


def test_wakeups_clustered_at_the_first_ticks_offset_lose_no_slots() -> None:
    # an absolute-deadline loop: every start within +-50 ns of 1 us after its deadline, some
    # earlier than the very first one. Nothing was lost.
    rng = np.random.default_rng(0)
    k = np.arange(5000, dtype=np.int64)
    starts = 7 * P + k * P + 1000 + rng.integers(-50, 51, size=k.size)
    assert int(BENCH._lost_slots(starts, P).sum()) == 0


def test_a_stall_loses_exactly_the_slots_with_no_tick() -> None:
    k = np.arange(100, dtype=np.int64)
    starts = k * P + 1000
    starts = np.concatenate([starts[:40], starts[45:]])  # slots 40..44 had no tick
    lost = BENCH._lost_slots(starts, P)
    assert int(lost.sum()) == 5
    assert int(lost[40]) == 5  # attributed to the tick after the hole


def test_a_late_tick_leaves_its_own_slot_empty() -> None:
    # tick 10 starts 0.7 periods late: nearest grid point is 11, so slot 10 is empty
    starts = np.arange(20, dtype=np.int64) * P
    starts[10] += 7 * P // 10
    starts = np.delete(starts, 11)
    assert int(BENCH._lost_slots(starts, P).sum()) == 1


def test_a_drifting_relative_loop_loses_slots_to_drift() -> None:
    # start k = k * 1.01 ms: after 1000 ticks it has drifted 10 periods
    starts = np.arange(1000, dtype=np.int64) * (P + P // 100)
    # the last tick (999 x 1.01 ms = 1008.99 ms) is nearest slot 1009: 1010 slots, 1000 ticks
    assert int(BENCH._lost_slots(starts, P).sum()) == 10


def test_a_loop_that_wakes_half_a_period_late_loses_no_slots() -> None:
    # a loop whose wake-ups cluster around +0.5 period with +-100 us of jitter: late every time,
    # but it serves every slot. The slot edges must not cut through its cluster.
    rng = np.random.default_rng(1)
    k = np.arange(5000, dtype=np.int64)
    starts = k * P + P // 2 + rng.integers(-100_000, 100_001, size=k.size)
    assert int(BENCH._lost_slots(starts, P).sum()) == 0
    # ...while a stall in the middle of it still loses its slots
    assert int(BENCH._lost_slots(np.delete(starts, np.arange(2000, 2030)), P).sum()) == 30
