"""Deterministic stall injection into the service's loop: a test and benchmark seam.

A loaded lab PC deschedules the service for tens of milliseconds. Whether the estimation
survives that must be testable deterministically, so a :class:`StallPlan` (seed, fraction of
the time stalled, length of each stall) fixes in advance *when* the loop stalls, and a
:class:`StallInjector` attached to a :class:`hil.service.hilservice.HilService` performs the stalls::

    svc = HilService(cfg, ...)
    svc.stalls = StallInjector(StallPlan(seed=3, fraction=0.10, stall_s=0.03), dt_s=cfg.dt_s)

Nothing in the service's own configuration can turn it on: it is attached in code, by tests and
by ``tools/bench_estimation.py``, and is ``None`` otherwise (one attribute test per tick).

What a stall is, at the start of a tick whose time has reached the next planned start:

* **real time**: the loop thread sleeps ``stall_s`` (it is descheduled). The drive runs on, holding
  the last command; the SYNC of this tick goes out late, the loop sees late ticks and skipped grid
  points, exactly as with a real stall;
* **lockstep**: the drive is advanced ``round(stall_s / dt)`` SYNCs with the last command held and
  their samples are dropped, and service time jumps by as much (the exercise's reference with it,
  as in real time). The next sample the service sees is irregular.

Plan: stall starts are drawn from a seeded PCG64 stream as a renewal process: gaps between the end
of one stall and the start of the next are exponential with mean ``stall_s (1 - f) / f``, so the
long-run fraction of time stalled is ``f``; the first start is after ``start_after_s``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core import validate as v


@dataclass(frozen=True, slots=True)
class StallPlan:
    """When and how long the loop stalls.

    Attributes:
        seed: Seed of the stall times.
        fraction: Long-run fraction of the time stalled, in [0, 0.5].
        stall_s: Length of each stall (s), > 0.
        start_after_s: No stall before this service time (s).
        horizon_s: Stalls are planned up to this service time (s).

    Raises:
        ConfigError: A value out of range.
    """

    seed: int = 0
    fraction: float = 0.1
    stall_s: float = 0.03
    start_after_s: float = 1.0
    horizon_s: float = 3600.0

    def __post_init__(self) -> None:
        v.integer("stalls.seed", self.seed, 0, 2**63 - 1)
        v.in_range("stalls.fraction", self.fraction, 0.0, 0.5)
        v.in_range("stalls.stall_s", self.stall_s, 0.0, 10.0, lo_open=True, unit="s")
        v.in_range("stalls.start_after_s", self.start_after_s, 0.0, 1e6, unit="s")
        v.in_range("stalls.horizon_s", self.horizon_s, 0.0, 1e6, lo_open=True, unit="s")

    def starts_s(self) -> np.ndarray:
        """Planned stall start times (s), increasing."""
        if self.fraction == 0.0:
            return np.empty(0)
        rng = np.random.Generator(np.random.PCG64(self.seed))
        mean_gap = self.stall_s * (1.0 - self.fraction) / self.fraction
        out = []
        t = self.start_after_s + rng.exponential(mean_gap)
        while t < self.horizon_s:
            out.append(t)
            t += self.stall_s + rng.exponential(mean_gap)
        return np.asarray(out)


class StallInjector:
    """Performs a :class:`StallPlan` in a service's tick (see the module docstring).

    Args:
        plan: The plan.
        dt_s: The loop period (s).

    Attributes:
        n_stalls: Stalls performed.
        stalled_s: Total time stalled (s).
    """

    __slots__ = ("plan", "dt_s", "_starts", "_i", "_n_ticks", "n_stalls", "stalled_s")

    def __init__(self, plan: StallPlan, *, dt_s: float) -> None:
        self.plan = plan
        self.dt_s = v.positive("loop.period_s", dt_s, unit="s")
        self._starts = [float(x) for x in plan.starts_s()]
        self._i = 0
        self._n_ticks = max(1, int(round(plan.stall_s / self.dt_s)))
        self.n_stalls = 0
        self.stalled_s = 0.0

    def inject(self, svc: Any, t_s: float) -> float:
        """Called by the service at the start of a tick with its time; returns the (new) tick time.

        Allocation-free when no stall is due (an index compare).
        """
        starts = self._starts
        i = self._i
        if i >= len(starts) or t_s < starts[i]:
            return t_s
        while i < len(starts) and starts[i] <= t_s:  # a start inside the last stall is merged into it
            i += 1
        self._i = i
        self.n_stalls += 1
        if svc.lockstep:
            drive = svc.drive
            timeout = svc._lockstep_timeout_s
            for _ in range(self._n_ticks):
                drive.send_sync()
                drive.poll(timeout)
            svc._stall_ticks += self._n_ticks
            self.stalled_s += self._n_ticks * self.dt_s
            return t_s + self._n_ticks * self.dt_s
        t0 = time.perf_counter()
        time.sleep(self.plan.stall_s)
        self.stalled_s += time.perf_counter() - t0
        return t_s

    def summary(self) -> dict[str, Any]:
        """Plan and what was done (JSON-ready)."""
        return {
            "seed": self.plan.seed,
            "fraction": self.plan.fraction,
            "stall_s": self.plan.stall_s,
            "n_stalls": self.n_stalls,
            "stalled_s": self.stalled_s,
            "planned": len(self._starts),
            "per_stall_ticks": self._n_ticks,
            "mean_gap_s": (
                self.plan.stall_s * (1 - self.plan.fraction) / self.plan.fraction
                if self.plan.fraction > 0
                else math.inf
            ),
        }


__all__ = ["StallPlan", "StallInjector"]
