"""Optional parts of rehab-hil and the extra that installs each.

The real-time service needs only the base dependencies. What a person looks at comes with an
extra (``pip install 'rehab-hil[dashboard]'``, or ``[all]``); a command that needs a missing one
fails with one line that names it, through :func:`require`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from hil.errors import NotAvailableError

EXTRAS: dict[str, tuple[str, str]] = {
    # import name: (extra, what needs it)
    "textual": ("dashboard", "the clinician's dashboard"),
    "matplotlib": ("plots", "plots (paper figures, calibration, progress)"),
    "weasyprint": ("report", "the session report's PDF"),
    "pyarrow": ("export", "Parquet and CSV export"),
    "mcap": ("export", "MCAP export"),
    "foxglove": ("bridge", "the Foxglove live bridge"),
}


class MissingExtraError(NotAvailableError):
    """An optional package is not installed; the message names the extra that installs it."""


def missing_extra_message(module: str) -> str:
    """The one line a user reads when ``module`` is missing."""
    top = module.split(".")[0]
    extra, what = EXTRAS.get(top, ("all", "this command"))
    return f"{what} needs the package {top!r}: pip install 'rehab-hil[{extra}]' (or 'rehab-hil[all]')"


def require(module: str) -> ModuleType:
    """Import ``module``, or raise :class:`MissingExtraError` naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        top = module.split(".")[0]
        if err.name is not None and err.name.split(".")[0] != top:
            raise  # the package is there but broken inside: not a missing extra
        raise MissingExtraError(missing_extra_message(module)) from None


__all__ = ["EXTRAS", "MissingExtraError", "missing_extra_message", "require"]
