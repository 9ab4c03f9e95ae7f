"""The pseudonymous patient-ID rule, shared by the config, the protocol, the dashboard and the store.

A leaf module (it imports only :mod:`hil.errors`), so that the config can check
``service.patient_id`` without importing the patient store, which itself reads the config: that
was the config <-> patients import cycle.
"""

from __future__ import annotations

import re
from typing import Any

from hil.errors import ConfigError

PATIENT_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{2,31}$")
"""Allowed shape of a pseudonymous patient ID: 3-32 characters, letters, digits, ``_`` and ``-``."""

_ID_RULE = "3-32 characters [A-Za-z0-9_-], starting with a letter or digit, containing at least one digit (e.g. P0042)"


def validate_patient_id(s: Any) -> str:
    """Return ``s`` if it is an acceptable pseudonymous patient ID.

    The rule is :data:`PATIENT_ID_RE` plus at least one digit: pseudonyms such as ``P0042`` or
    ``site2-017`` pass; plain names (``MariaMeier``), e-mail addresses, paths and spaces fail.
    This cannot recognise every name (``maria1985`` passes): the clinic's pseudonymisation
    procedure stays responsible for that.

    Raises:
        ConfigError: ``s`` is not a string of that shape (key ``patient_id``).
    """
    if not isinstance(s, str):
        raise ConfigError(f"expected a string, got {type(s).__name__}", key="patient_id", allowed=_ID_RULE)
    if not PATIENT_ID_RE.fullmatch(s) or not any(c.isdigit() for c in s):
        shown = s if len(s) <= 40 else s[:37] + "..."
        raise ConfigError(
            f"{shown!r} is not a pseudonymous ID (names, e-mail addresses and free text are refused)",
            key="patient_id",
            allowed=_ID_RULE,
        )
    return s
