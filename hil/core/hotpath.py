"""A marker for the real-time functions: the code that runs every period of the 1 kHz tick.

``@realtime`` records the function's qualified name in :data:`REGISTRY` and returns the function
itself, unchanged: no wrapper, so there is no cost per call. ``tests/test_hotpath.py`` walks the
source of every marked function and fails on what the tick must not contain (logging, string
formatting, comprehensions, literal containers, ``lambda``, sleeps and blocking waits, file I/O,
``print``). The rule set is in ``docs/design.md`` ("Hot-loop rules").

A line that breaks a rule on purpose, on a cold branch (a fault path taken once, a start-up
check), carries ``# hot: ok <reason>``; the test lists every such escape, so they stay visible.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

__all__ = ["REGISTRY", "realtime"]

F = TypeVar("F", bound=Callable[..., object])

#: ``module:qualname`` of every function marked :func:`realtime`, in import order.
REGISTRY: list[str] = []


def realtime(fn: F) -> F:
    """Mark ``fn`` as running every tick; return it unchanged (zero run-time cost)."""
    REGISTRY.append(f"{fn.__module__}:{fn.__qualname__}")
    return fn
