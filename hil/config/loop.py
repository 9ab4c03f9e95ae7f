"""The loop's configuration (YAML section ``loop:``): pacing mode, timing, and what to ask of the OS.

Plain validated config types: :class:`LoopMode`, :class:`RealtimeConfig` and :class:`LoopConfig`.
The loop that uses them is :mod:`hil.service.rtloop` (which re-exports them, so
``from hil.service.rtloop import LoopConfig`` keeps working); the config loader
(:mod:`hil.config.loader`) composes them without importing the service.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from hil.core import validate as v
from hil.errors import ConfigError


class LoopMode(enum.Enum):
    """How the loop is paced."""

    REALTIME = "realtime"  # the scheduler sleeps then spins to absolute deadlines
    LOCKSTEP = "lockstep"  # no sleeping; the tick blocks on the drive's TPDOs


@dataclass(frozen=True)
class RealtimeConfig:
    """What :func:`configure_realtime` should try to obtain from the OS.

    Attributes:
        priority: SCHED_FIFO priority 1..99, or None to leave the scheduling policy alone.
        cpus: CPU indices to pin the process to, or None to leave the affinity alone.
        timer_slack_ns: Timer slack to request via prctl(PR_SET_TIMERSLACK) (ns, >= 1), or
            None to leave it (the Linux default is 50 000 ns).
        lock_memory: Try mlockall(MCL_CURRENT | MCL_FUTURE). Only attempted when
            RLIMIT_MEMLOCK is unlimited or the process is root, because MCL_FUTURE under a
            small limit makes later allocations fail.
        switch_interval_s: ``sys.setswitchinterval`` value (s), or None to leave Python's 5 ms.
            While another thread (control server, session writer) runs Python code, the loop
            thread waking from its sleep waits for the GIL up to this long; a smaller value
            bounds that wait at the cost of more GIL hand-offs.
    """

    priority: int | None = None
    cpus: tuple[int, ...] | None = None
    timer_slack_ns: int | None = 1
    lock_memory: bool = False
    switch_interval_s: float | None = None

    def __post_init__(self) -> None:
        if self.priority is not None:
            v.integer("realtime.priority", self.priority, 1, 99)
        if self.cpus is not None:
            if not self.cpus:
                raise ConfigError("must not be empty", key="realtime.cpus", allowed="CPU indices >= 0")
            for c in self.cpus:
                v.integer("realtime.cpus", c, 0, 4095)
        if self.timer_slack_ns is not None:
            v.integer("realtime.timer_slack_ns", self.timer_slack_ns, 1, 10_000_000)
        if self.switch_interval_s is not None:
            v.in_range("realtime.switch_interval_s", self.switch_interval_s, 1e-5, 0.1, unit="s")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> RealtimeConfig:
        """Build from a YAML mapping (keys: priority, cpus, timer_slack_ns, lock_memory,
        switch_interval_s).

        Raises:
            ConfigError: Unknown key or a value out of range (names the key and the range).
        """
        v.known_keys(
            "realtime",
            data,
            {"priority", "cpus", "timer_slack_ns", "lock_memory", "switch_interval_s"},
            source,
        )
        try:
            cpus = data.get("cpus")
            if cpus is not None and not isinstance(cpus, (list, tuple)):
                raise ConfigError(f"expected a list of CPU indices, got {cpus!r}", key="realtime.cpus")
            lock = data.get("lock_memory", False)
            if not isinstance(lock, bool):
                raise ConfigError(f"expected true/false, got {lock!r}", key="realtime.lock_memory")
            return cls(
                priority=data.get("priority"),
                cpus=tuple(cpus) if cpus is not None else None,
                timer_slack_ns=data.get("timer_slack_ns", 1),
                lock_memory=lock,
                switch_interval_s=data.get("switch_interval_s"),
            )
        except ConfigError as err:
            raise (err.with_source(source) if source else err) from None


@dataclass(frozen=True)
class LoopConfig:
    """Validated loop timing settings (YAML section ``loop:``).

    Attributes:
        period_s: Tick period (s), (0, 1]. 0.001 for the paper's 1 kHz.
        mode: :class:`LoopMode`.
        spin_s: Sleep until this long before the deadline, then spin (s), [0, period].
        late_threshold_s: A tick starting later than this after its deadline is missed (s);
            None means half a period.
        realtime: OS settings, see :class:`RealtimeConfig`.
    """

    period_s: float = 0.001
    mode: LoopMode = LoopMode.REALTIME
    spin_s: float = 0.0002
    late_threshold_s: float | None = None
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)

    def __post_init__(self) -> None:
        v.in_range("loop.period_s", self.period_s, 0.0, 1.0, lo_open=True, unit="s")
        v.in_range("loop.spin_s", self.spin_s, 0.0, self.period_s, unit="s")
        if self.late_threshold_s is not None:
            v.in_range(
                "loop.late_threshold_s", self.late_threshold_s, 0.0, self.period_s, lo_open=True, unit="s"
            )
        if not isinstance(self.mode, LoopMode):
            raise ConfigError(f"expected a LoopMode, got {self.mode!r}", key="loop.mode")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> LoopConfig:
        """Build from a YAML mapping (keys: period_s, mode, spin_s, late_threshold_s, realtime).

        Raises:
            ConfigError: Unknown key or a value out of range (names the key and the range).
        """
        v.known_keys("loop", data, {"period_s", "mode", "spin_s", "late_threshold_s", "realtime"}, source)
        try:
            mode = v.one_of("loop.mode", data.get("mode", "realtime"), tuple(m.value for m in LoopMode))
            rt = data.get("realtime") or {}
            if not isinstance(rt, Mapping):
                raise ConfigError("expected a mapping", key="loop.realtime")
            return cls(
                period_s=v.finite("loop.period_s", data.get("period_s", 0.001)),
                mode=LoopMode(mode),
                spin_s=v.finite("loop.spin_s", data.get("spin_s", 0.0002)),
                late_threshold_s=(
                    None
                    if data.get("late_threshold_s") is None
                    else v.finite("loop.late_threshold_s", data["late_threshold_s"])
                ),
                realtime=RealtimeConfig.from_mapping(rt),
            )
        except ConfigError as err:
            raise (err.with_source(source) if source else err) from None


__all__ = ["LoopConfig", "LoopMode", "RealtimeConfig"]
