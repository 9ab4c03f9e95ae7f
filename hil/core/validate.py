"""Small validators shared by every config dataclass; each raises :class:`~hil.errors.ConfigError`
naming the key and the allowed range."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from typing import Any

from hil.errors import ConfigError


def finite(key: str, value: Any, source: str | None = None) -> float:
    """Return ``value`` as a finite float or raise ConfigError."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a number, got {value!r}", key=key, source=source) from None
    if not math.isfinite(v):
        raise ConfigError(f"must be finite, got {v!r}", key=key, source=source)
    return v


def in_range(
    key: str,
    value: Any,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    source: str | None = None,
) -> float:
    """Return ``value`` as a float inside [lo, hi] (open ends as asked) or raise ConfigError."""
    v = finite(key, value, source)
    lo_ok = lo is None or (v > lo if lo_open else v >= lo)
    hi_ok = hi is None or (v < hi if hi_open else v <= hi)
    if not (lo_ok and hi_ok):
        left = "(-inf" if lo is None else ("(" if lo_open else "[") + f"{lo:g}"
        right = "inf)" if hi is None else f"{hi:g}" + (")" if hi_open else "]")
        allowed = f"{left}, {right}" + (f" {unit}" if unit else "")
        raise ConfigError(f"{v:g} is out of range", key=key, allowed=allowed, source=source)
    return v


def positive(key: str, value: Any, unit: str = "", source: str | None = None) -> float:
    """Return ``value`` if it is a finite number > 0."""
    return in_range(key, value, 0.0, None, lo_open=True, unit=unit, source=source)


def non_negative(key: str, value: Any, unit: str = "", source: str | None = None) -> float:
    """Return ``value`` if it is a finite number >= 0."""
    return in_range(key, value, 0.0, None, unit=unit, source=source)


def integer(
    key: str, value: Any, lo: int | None = None, hi: int | None = None, source: str | None = None
) -> int:
    """Return ``value`` as an int inside [lo, hi] or raise ConfigError."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"expected an integer, got {value!r}", key=key, source=source)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{value} is out of range", key=key, allowed=f"[{lo}, {hi}]", source=source)
    return value


def one_of(key: str, value: Any, allowed: tuple[str, ...], source: str | None = None) -> str:
    """Return ``value`` if it is one of ``allowed`` or raise ConfigError."""
    if value not in allowed:
        raise ConfigError(
            f"{value!r} is not a valid choice", key=key, allowed=", ".join(allowed), source=source
        )
    return str(value)


def known_keys(section: str, data: Mapping[str, Any], allowed: set[str], source: str | None = None) -> None:
    """Raise ConfigError naming the first key of ``data`` (in its order) that is not in ``allowed``.

    Args:
        section: Dotted name of the section (the error's key is ``section.key``).
        data: The section's mapping.
        allowed: The keys the section takes.
        source: File the mapping came from.
    """
    for key in data:
        if key not in allowed:
            raise ConfigError(
                "unknown key", key=f"{section}.{key}", allowed=", ".join(sorted(allowed)), source=source
            )


def dataclass_from_mapping(cls: Any, data: Any, key: str, source: str | None = None) -> Any:
    """Build the frozen config dataclass ``cls`` from a YAML mapping, strictly.

    Unknown keys are rejected (a typo must not fall back to a default silently), and every
    :class:`ConfigError` raised by the class's own validation is attributed to ``source``.

    Args:
        cls: A dataclass whose ``__post_init__`` validates its fields.
        data: The section's mapping.
        key: Dotted name of the section (for the error).
        source: File the mapping came from.

    Raises:
        ConfigError: ``data`` is not a mapping, has unknown keys, or holds an invalid value.
    """
    if not is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping, got {type(data).__name__}", key=key, source=source)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown key(s) {unknown}", key=key, allowed=", ".join(sorted(names)), source=source
        )
    make: Any = cls  # a dataclass type (is_dataclass also accepts an instance: then TypeError below)
    try:
        return make(**dict(data))
    except ConfigError as err:
        if source and not err.source:
            raise err.with_source(source) from None
        raise
    except TypeError as err:
        raise ConfigError(str(err), key=key, source=source) from None
