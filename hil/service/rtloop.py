"""Real-time loop timing: absolute-deadline scheduling, jitter statistics, GC and OS set-up.

The loop runs on a fixed grid of absolute deadlines ``t0 + k * period`` on the monotonic clock
(``time.perf_counter_ns``, CLOCK_MONOTONIC on Linux). Each tick sleeps until ``spin_s`` before
its deadline, then spins on the clock until the deadline passes, so a late wake-up never shifts
later deadlines (no drift accumulation). If a tick starts so late that whole grid points have
already passed, those grid points are *skipped* (no burst of catch-up ticks, which on a CAN bus
would be a burst of SYNCs) and counted as missed.

Definitions (the same ones ``tools/bench_loop.py`` applies to every loop it measures):

* **wake-up latency** of tick k: ``start_k - deadline_k`` (ns, >= 0 for this scheduler), where
  ``start_k`` is the clock read right after the wait returns, before the tick's own work.
* **tick cost**: ``end_k - start_k``, the tick's own compute time (in lockstep this includes the
  time the tick blocks on the drive's TPDOs).
* **missed deadline**: a tick is missed if it *starts* more than ``late_threshold_s`` after its
  deadline (default: half a period) **or** *overruns*, i.e. ends after the next tick's deadline.
  Each skipped grid point also counts as one missed deadline. A tick counts at most once.
* **longest miss streak**: the longest run of consecutive missed deadlines.

Modes:

* :attr:`LoopMode.REALTIME`: the scheduler sleeps/spins to each deadline.
* :attr:`LoopMode.LOCKSTEP`: no sleeping; the tick itself blocks on the simulated drive's TPDOs
  (the drive steps its physics exactly dt per SYNC). Tick cost, tick count and rate are still
  recorded; wake-up latency is recorded as 0 and nothing is ever "missed" (there is no deadline).

Statistics live in preallocated ``array('q')`` histograms with 1 us bins (0..20 ms, one
overflow bin), so percentiles cover the *whole* run at 1 us resolution and recording a tick
allocates no GC-tracked object. The exact maximum is tracked separately.

Typical use (the service, :class:`hil.service.hilservice.HilService`)::

    report = configure_realtime(RealtimeConfig(priority=50))   # logs once what was granted
    loop = RtLoop(period_s=0.001, mode=LoopMode.REALTIME)
    with gc_frozen():
        loop.run(tick)          # tick(k: int) -> bool | None ; False stops the loop
    print(loop.summary().to_dict())

or, with the loop written out (``wait_next`` finalises the previous tick if needed)::

    with gc_frozen():
        loop.start()
        while running:
            k = loop.wait_next()
            ...                  # the tick
            loop.tick_done()
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
import resource
import sys
import time
from array import array
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any

from hil.config.loop import LoopConfig, LoopMode, RealtimeConfig  # the loop's config types (re-exported)
from hil.core.hotpath import realtime

log = logging.getLogger(__name__)

_perf_ns = time.perf_counter_ns
_sleep = time.sleep

HIST_BINS_US = 20_000
"""Histogram bins of 1 us (0 .. 19 999 us); one more bin collects everything >= 20 ms."""


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopSummary:
    """Statistics of a loop run (whole run; percentiles at 1 us resolution).

    Attributes:
        mode: "realtime" or "lockstep".
        period_s: Nominal period (s).
        ticks: Ticks executed.
        missed: Missed deadlines (late start, overrun or skipped grid point; see module doc).
        late: Ticks that started later than the late threshold.
        overruns: Ticks whose compute ended after the next deadline.
        skipped: Grid points skipped because a tick started more than a period late.
        longest_miss_streak: Longest run of consecutive missed deadlines.
        rate_hz: Achieved tick rate over the run (Hz).
        elapsed_s: First tick start to last tick end (s).
        wake_p50_us, wake_p99_us, wake_p999_us, wake_max_us: Wake-up latency (us).
        cost_p50_us, cost_p99_us, cost_max_us: Tick cost (us).
        late_threshold_us: The late threshold used (us).
    """

    mode: str
    period_s: float
    ticks: int
    missed: int
    late: int
    overruns: int
    skipped: int
    longest_miss_streak: int
    rate_hz: float
    elapsed_s: float
    wake_p50_us: float
    wake_p99_us: float
    wake_p999_us: float
    wake_max_us: float
    cost_p50_us: float
    cost_p99_us: float
    cost_max_us: float
    late_threshold_us: float

    @property
    def missed_fraction(self) -> float:
        """Missed deadlines per grid point (ticks + skipped), 0 if nothing ran."""
        n = self.ticks + self.skipped
        return self.missed / n if n else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; includes the snapshot's ``loop`` keys (docs/reference/protocol.md) (rate_hz, ticks, missed,
        wake_p50_us, wake_p99_us, wake_max_us, longest_miss_streak)."""
        d = asdict(self)
        d["missed_fraction"] = self.missed_fraction
        return d


def _hist_percentiles_us(hist: array, qs: tuple[float, ...], max_us: float) -> tuple[float, ...]:
    """Quantiles (0..1) of a 1 us histogram: for each q, the upper edge of the first bin whose
    cumulative count reaches ``q * total``, capped at the exact maximum (us). 0 if empty."""
    import numpy as np  # off the tick: summaries only

    c = np.cumsum(np.frombuffer(hist, dtype=np.int64))  # cumsum copies: the loop may keep writing
    total = int(c[-1])
    if total <= 0:
        return tuple(0.0 for _ in qs)
    out = []
    for q in qs:
        idx = int(np.searchsorted(c, q * total, side="left"))
        out.append(float(min(idx + 1, max_us)) if idx < HIST_BINS_US else float(max_us))
    return tuple(out)


_ZERO_HIST = array("q", bytes(8 * (HIST_BINS_US + 1)))


class LoopStats:
    """Preallocated per-tick statistics. ``record`` allocates no GC-tracked object.

    Args:
        period_ns: Nominal period (ns).
        late_threshold_ns: Start later than this after the deadline = missed (ns).
    """

    __slots__ = (
        "period_ns",
        "late_threshold_ns",
        "wake_hist",
        "cost_hist",
        "ticks",
        "missed",
        "late",
        "overruns",
        "skipped",
        "streak",
        "longest_streak",
        "wake_max_ns",
        "cost_max_ns",
        "first_start_ns",
        "last_end_ns",
        "last_wake_ns",
        "last_cost_ns",
    )

    def __init__(self, period_ns: int, late_threshold_ns: int) -> None:
        self.period_ns = period_ns
        self.late_threshold_ns = late_threshold_ns
        self.wake_hist = array("q", bytes(8 * (HIST_BINS_US + 1)))
        self.cost_hist = array("q", bytes(8 * (HIST_BINS_US + 1)))
        self.reset()

    def reset(self) -> None:
        """Zero every counter and histogram."""
        self.wake_hist[:] = _ZERO_HIST
        self.cost_hist[:] = _ZERO_HIST
        self.ticks = 0
        self.missed = 0
        self.late = 0
        self.overruns = 0
        self.skipped = 0
        self.streak = 0
        self.longest_streak = 0
        self.wake_max_ns = 0
        self.cost_max_ns = 0
        self.first_start_ns = 0
        self.last_end_ns = 0
        self.last_wake_ns = 0
        self.last_cost_ns = 0

    @realtime
    def record(
        self, wake_ns: int, cost_ns: int, missed: bool, late: bool, overrun: bool, skipped: int
    ) -> None:
        """Record one tick (called by the loop; allocation-free apart from int arithmetic).

        Args:
            wake_ns: Wake-up latency (ns).
            cost_ns: Tick cost (ns).
            missed: The tick counts as missed (late or overrun).
            late: The tick started later than the threshold.
            overrun: The tick ended after the next deadline.
            skipped: Grid points skipped before this tick (each one a missed deadline).
        """
        self.ticks += 1
        self.last_wake_ns = wake_ns
        self.last_cost_ns = cost_ns
        b = wake_ns // 1000
        self.wake_hist[b if b < HIST_BINS_US else HIST_BINS_US] += 1
        b = cost_ns // 1000
        self.cost_hist[b if b < HIST_BINS_US else HIST_BINS_US] += 1
        if wake_ns > self.wake_max_ns:
            self.wake_max_ns = wake_ns
        if cost_ns > self.cost_max_ns:
            self.cost_max_ns = cost_ns
        if skipped:
            self.skipped += skipped
            self.missed += skipped
            self.streak += skipped
        if late:
            self.late += 1
        if overrun:
            self.overruns += 1
        if missed:
            self.missed += 1
            self.streak += 1
        if self.streak > self.longest_streak:
            self.longest_streak = self.streak
        if not missed:
            self.streak = 0

    def summary(self, mode: LoopMode = LoopMode.REALTIME) -> LoopSummary:
        """Compute a :class:`LoopSummary` (uses numpy; call off the tick, e.g. 1-50 Hz)."""
        n = self.ticks
        elapsed_ns = max(self.last_end_ns - self.first_start_ns, 0)
        rate = (n / (elapsed_ns * 1e-9)) if (n > 0 and elapsed_ns > 0) else 0.0
        wmax = self.wake_max_ns / 1000.0
        cmax = self.cost_max_ns / 1000.0
        w50, w99, w999 = _hist_percentiles_us(self.wake_hist, (0.50, 0.99, 0.999), wmax)
        c50, c99 = _hist_percentiles_us(self.cost_hist, (0.50, 0.99), cmax)
        return LoopSummary(
            mode=mode.value,
            period_s=self.period_ns * 1e-9,
            ticks=n,
            missed=self.missed,
            late=self.late,
            overruns=self.overruns,
            skipped=self.skipped,
            longest_miss_streak=self.longest_streak,
            rate_hz=rate,
            elapsed_s=elapsed_ns * 1e-9,
            wake_p50_us=w50,
            wake_p99_us=w99,
            wake_p999_us=w999,
            wake_max_us=wmax,
            cost_p50_us=c50,
            cost_p99_us=c99,
            cost_max_us=cmax,
            late_threshold_us=self.late_threshold_ns / 1000.0,
        )


# --------------------------------------------------------------------------------------------
# The scheduler
# --------------------------------------------------------------------------------------------


class RtLoop:
    """Absolute-deadline scheduler (sleep, then spin) with jitter statistics.

    Args:
        period_s: Tick period (s), (0, 1].
        mode: :class:`LoopMode`.
        spin_s: Spin for this long before each deadline (s), [0, period_s]. Larger values cost
            CPU and buy lower latency when the OS oversleeps.
        late_threshold_s: Late-start threshold for a missed deadline (s); None = period / 2.

    Raises:
        ConfigError: A value is out of range.
    """

    __slots__ = (
        "mode",
        "period_ns",
        "spin_ns",
        "stats",
        "_lockstep",
        "_t0_ns",
        "_deadline_ns",
        "_next_deadline_ns",
        "_start_ns",
        "_wake_ns",
        "_late",
        "_skipped",
        "_in_tick",
        "_started",
        "_stop",
        "tick_index",
    )

    def __init__(
        self,
        period_s: float = 0.001,
        *,
        mode: LoopMode = LoopMode.REALTIME,
        spin_s: float = 0.0002,
        late_threshold_s: float | None = None,
    ) -> None:
        cfg = LoopConfig(period_s=period_s, mode=mode, spin_s=spin_s, late_threshold_s=late_threshold_s)
        self.mode = cfg.mode
        self.period_ns = int(round(cfg.period_s * 1e9))
        self.spin_ns = int(round(cfg.spin_s * 1e9))
        thr = cfg.late_threshold_s if cfg.late_threshold_s is not None else cfg.period_s / 2
        self.stats = LoopStats(self.period_ns, int(round(thr * 1e9)))
        self._lockstep = cfg.mode is LoopMode.LOCKSTEP
        self._t0_ns = 0
        self._deadline_ns = 0
        self._next_deadline_ns = 0
        self._start_ns = 0
        self._wake_ns = 0
        self._late = False
        self._skipped = 0
        self._in_tick = False
        self._started = False
        self._stop = False
        self.tick_index = -1

    @classmethod
    def from_config(cls, cfg: LoopConfig) -> RtLoop:
        """Build from a validated :class:`LoopConfig`."""
        return cls(cfg.period_s, mode=cfg.mode, spin_s=cfg.spin_s, late_threshold_s=cfg.late_threshold_s)

    @property
    def period_s(self) -> float:
        """Nominal period (s)."""
        return self.period_ns * 1e-9

    @property
    def deadline_ns(self) -> int:
        """Deadline of the current tick on the perf_counter_ns clock (ns)."""
        return self._deadline_ns

    def start(self, first_deadline_ns: int | None = None) -> None:
        """Set the grid origin. The first deadline is one period from now unless given.

        Args:
            first_deadline_ns: Absolute first deadline on ``time.perf_counter_ns`` (ns).
        """
        now = _perf_ns()
        first = first_deadline_ns if first_deadline_ns is not None else now + self.period_ns
        self._t0_ns = first
        self._next_deadline_ns = first
        self._in_tick = False
        self._stop = False
        self._started = True
        self.tick_index = -1
        self.stats.reset()

    def request_stop(self) -> None:
        """Ask :meth:`run` to return after the current tick (safe from a signal handler)."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        """True after :meth:`request_stop`."""
        return self._stop

    @realtime
    def wait_next(self) -> int:
        """Wait for the next deadline (real time) or return at once (lockstep).

        Returns:
            The tick index k (0, 1, 2, ...).
        """
        if not self._started:
            self.start()
        if self._in_tick:
            self.tick_done()
        if self._lockstep:
            now = _perf_ns()
            self._deadline_ns = now
            self._start_ns = now
            self._wake_ns = 0
            self._late = False
            self._skipped = 0
        else:
            deadline = self._next_deadline_ns
            remaining = deadline - _perf_ns()
            if remaining > self.spin_ns:
                _sleep((remaining - self.spin_ns) * 1e-9)  # hot: ok the deadline wait itself, between ticks
            now = _perf_ns()
            while now < deadline:
                now = _perf_ns()
            wake = now - deadline
            period = self.period_ns
            skipped = 0
            if wake >= period:
                skipped = wake // period  # grid points that already passed: skip them
            self._deadline_ns = deadline
            self._next_deadline_ns = deadline + (skipped + 1) * period
            self._start_ns = now
            self._wake_ns = wake
            self._late = wake > self.stats.late_threshold_ns
            self._skipped = skipped
        if self.stats.ticks == 0:
            self.stats.first_start_ns = self._start_ns
        self._in_tick = True
        self.tick_index += 1
        return self.tick_index

    @realtime
    def tick_done(self) -> None:
        """Mark the end of the current tick and record its statistics."""
        if not self._in_tick:
            return
        end = _perf_ns()
        self._in_tick = False
        overrun = (not self._lockstep) and end > self._next_deadline_ns
        late = self._late
        self.stats.last_end_ns = end
        self.stats.record(self._wake_ns, end - self._start_ns, late or overrun, late, overrun, self._skipped)

    def run(
        self,
        tick: Callable[[int], bool | None],
        *,
        max_ticks: int | None = None,
        duration_s: float | None = None,
    ) -> LoopSummary:
        """Run ``tick(k)`` once per period until it returns False, :meth:`request_stop` is
        called, ``max_ticks`` ticks ran, or ``duration_s`` passed.

        Exceptions raised by ``tick`` propagate (after the tick's statistics are recorded).

        Returns:
            The run's :class:`LoopSummary`.
        """
        self.start()
        limit = max_ticks if max_ticks is not None else -1
        end_ns = self._t0_ns + int(duration_s * 1e9) if duration_s is not None else 0
        n = 0
        try:
            while not self._stop:
                k = self.wait_next()
                if tick(k) is False:
                    self._stop = True
                self.tick_done()
                n += 1
                if n == limit or (end_ns and self._start_ns >= end_ns):
                    break
        finally:
            self.tick_done()
        return self.summary()

    def summary(self) -> LoopSummary:
        """Statistics so far (off the tick; see :meth:`LoopStats.summary`)."""
        return self.stats.summary(self.mode)


# --------------------------------------------------------------------------------------------
# GC and OS set-up
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def gc_frozen(collect_first: bool = True) -> Iterator[None]:
    """Freeze and disable the cyclic garbage collector for the duration of the block.

    ``gc.collect()`` (optional) then ``gc.freeze()`` moves every live object to the permanent
    generation, and ``gc.disable()`` stops automatic collections (a gen-2 pass measured
    25-30 ms on this VM). On exit the previous enabled state is restored and ``gc.unfreeze()``
    returns the frozen objects to the oldest generation.

    Args:
        collect_first: Run a full collection before freezing (s of set-up, not per tick).
    """
    was_enabled = gc.isenabled()
    if collect_first:
        gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`configure_realtime` obtained. Nothing here is ever an error.

    Attributes:
        sched_policy: Policy after the call ("SCHED_FIFO", "SCHED_OTHER", ...).
        priority: Scheduling priority after the call.
        fifo_requested, fifo_granted: SCHED_FIFO was asked for / obtained.
        affinity: CPUs the process may run on after the call.
        affinity_requested, affinity_granted: Pinning was asked for / obtained.
        timer_slack_ns: Timer slack after the call (ns), None if unknown.
        timer_slack_granted: The requested slack is in effect.
        mlockall_requested, mlockall_granted: mlockall was asked for / obtained.
        switch_interval_s: Python's GIL switch interval after the call (s).
        notes: One line per thing that was not granted, with the reason.
    """

    sched_policy: str
    priority: int
    fifo_requested: bool
    fifo_granted: bool
    affinity: tuple[int, ...]
    affinity_requested: bool
    affinity_granted: bool
    timer_slack_ns: int | None
    timer_slack_granted: bool
    mlockall_requested: bool
    mlockall_granted: bool
    switch_interval_s: float
    notes: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = asdict(self)
        d["affinity"] = list(self.affinity)
        d["notes"] = list(self.notes)
        return d

    def summary_line(self) -> str:
        """One human-readable line."""
        parts = [
            f"policy={self.sched_policy}/{self.priority}",
            f"cpus={','.join(map(str, self.affinity))}",
            f"timer_slack={self.timer_slack_ns}ns",
            f"mlockall={'yes' if self.mlockall_granted else 'no'}",
            f"gil_switch={self.switch_interval_s * 1e3:g}ms",
        ]
        s = "realtime: " + " ".join(parts)
        if self.notes:
            s += " | not granted: " + "; ".join(self.notes)
        return s


_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_POLICY_NAMES = {
    getattr(os, n): n
    for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, n)
}


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None


def configure_realtime(
    cfg: RealtimeConfig | None = None, *, logger: logging.Logger | None = None
) -> RealtimeReport:
    """Ask the OS for real-time treatment of this process; never raises.

    Tries, in order: SCHED_FIFO at ``cfg.priority``, CPU affinity ``cfg.cpus``,
    prctl(PR_SET_TIMERSLACK, ``cfg.timer_slack_ns``) via ctypes, mlockall(MCL_CURRENT |
    MCL_FUTURE) when ``cfg.lock_memory`` (only if RLIMIT_MEMLOCK is unlimited or euid is 0).
    What was not granted is collected in ``notes``; the report is logged once (INFO if all
    requested settings were granted, else WARNING).

    Args:
        cfg: What to ask for; default :class:`RealtimeConfig` (timer slack only).
        logger: Logger for the one report line (default: this module's).

    Returns:
        A :class:`RealtimeReport`.
    """
    cfg = cfg or RealtimeConfig()
    lg = logger or log
    notes: list[str] = []
    libc = _libc()

    fifo_granted = False
    if cfg.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            fifo_granted = True
        except (OSError, AttributeError) as err:
            notes.append(
                f"SCHED_FIFO {cfg.priority}: {getattr(err, 'strerror', None) or err} "
                f"(needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {cfg.priority})"
            )

    affinity_granted = False
    if cfg.cpus is not None:
        try:
            os.sched_setaffinity(0, cfg.cpus)
            affinity_granted = True
        except (OSError, AttributeError, ValueError) as err:
            notes.append(f"CPU affinity {list(cfg.cpus)}: {getattr(err, 'strerror', None) or err}")
    try:
        affinity = tuple(sorted(os.sched_getaffinity(0)))
    except (OSError, AttributeError):
        affinity = ()

    slack: int | None = None
    slack_granted = False
    if libc is not None:
        try:
            if cfg.timer_slack_ns is not None:
                rc = libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(cfg.timer_slack_ns), 0, 0, 0)
                if rc != 0:
                    notes.append(f"timer slack {cfg.timer_slack_ns} ns: {os.strerror(ctypes.get_errno())}")
            got = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
            slack = int(got) if got >= 0 else None
            # Recent kernels report 0 slack for real-time (SCHED_FIFO/RR) tasks: they get none.
            slack_granted = cfg.timer_slack_ns is not None and (
                slack == cfg.timer_slack_ns or (fifo_granted and slack == 0)
            )
        except (AttributeError, OSError) as err:
            notes.append(f"timer slack: prctl unavailable ({err})")
    elif cfg.timer_slack_ns is not None:
        notes.append("timer slack: libc not found")

    mlock_granted = False
    if cfg.lock_memory:
        soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
            notes.append(
                f"mlockall: skipped, RLIMIT_MEMLOCK is {soft // 1024} KiB (MCL_FUTURE would make "
                "later allocations fail); raise it in limits.conf"
            )
        elif libc is None:
            notes.append("mlockall: libc not found")
        else:
            rc = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE)
            if rc == 0:
                mlock_granted = True
            else:
                notes.append(f"mlockall: {os.strerror(ctypes.get_errno())}")

    if cfg.switch_interval_s is not None:
        sys.setswitchinterval(cfg.switch_interval_s)

    try:
        pol = os.sched_getscheduler(0)
        policy = _POLICY_NAMES.get(pol, str(pol))
        prio = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        policy, prio = "unknown", 0

    report = RealtimeReport(
        sched_policy=policy,
        priority=prio,
        fifo_requested=cfg.priority is not None,
        fifo_granted=fifo_granted,
        affinity=affinity,
        affinity_requested=cfg.cpus is not None,
        affinity_granted=affinity_granted,
        timer_slack_ns=slack,
        timer_slack_granted=slack_granted,
        mlockall_requested=cfg.lock_memory,
        mlockall_granted=mlock_granted,
        switch_interval_s=sys.getswitchinterval(),
        notes=tuple(notes),
    )
    (lg.warning if notes else lg.info)("%s", report.summary_line())
    return report


def restore_normal_scheduling() -> None:
    """Return this process to SCHED_OTHER (e.g. before spawning helpers); never raises."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


__all__ = [
    "HIST_BINS_US",
    "LoopConfig",
    "LoopMode",
    "LoopStats",
    "LoopSummary",
    "RealtimeConfig",
    "RealtimeReport",
    "RtLoop",
    "configure_realtime",
    "gc_frozen",
    "restore_normal_scheduling",
]


def _self_check() -> None:  # pragma: no cover - manual
    loop = RtLoop(0.001)
    with gc_frozen():
        s = loop.run(lambda k: None, max_ticks=2000)
    print(s.to_dict())


if __name__ == "__main__":  # pragma: no cover
    _self_check()
