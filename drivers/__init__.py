"""Drive drivers, registered by name and imported lazily (python-can ``BACKENDS``).

A config names the driver (``drive.driver: cia402``); the class is imported only when that drive
is built, so a missing vendor package fails then, with :class:`~hil.errors.NotAvailableError`,
never at import time.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from hil.errors import ConfigError, NotAvailableError

if TYPE_CHECKING:
    from drivers.base import DriveABC

BACKENDS: dict[str, tuple[str, str]] = {
    "cia402": ("drivers.cia402.driver", "Cia402Drive"),
}
"""Driver name -> (module, class)."""


def get_driver_class(name: str) -> type[DriveABC]:
    """Return the driver class registered as ``name``.

    Raises:
        ConfigError: No driver of that name is registered.
        NotAvailableError: The module (or a package it needs) cannot be imported.
    """
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise ConfigError(
            f"unknown driver {name!r}", key="drive.driver", allowed=", ".join(sorted(BACKENDS))
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise NotAvailableError(f"driver {name!r} cannot be loaded: {err}") from err
    cls: type[DriveABC] = getattr(module, class_name)
    return cls
