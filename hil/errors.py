"""One exception tree for the whole project.

Categories follow the phase in which an error happens (see python-can ``can/exceptions.py``)::

    HilError
     +-- ConfigError            bad configuration or parameter (names file, key, allowed range)
     +-- NotAvailableError      a bus, interface, package or privilege is missing
     +-- InitializationError    start-up failed (identity mismatch, SDO abort, mapping refused)
     +-- OperationError         something failed while running
     |    +-- HilTimeoutError   a deadline passed (no TPDO, no reply)
     |    +-- DriveFaultError   the drive reports a fault (code + text)
     |    +-- NonFiniteError    a NaN/inf reached a place where it must not
     +-- CommandRejected        a control-socket command refused, with its reason

Vendor errors are re-raised from one of these categories with ``raise ... from err``.
"""

from __future__ import annotations


class HilError(Exception):
    """Root of all rehab-hil errors."""


class ConfigError(HilError, ValueError):
    """A configuration value or parameter is invalid.

    Args:
        message: What is wrong.
        key: Dotted key of the offending value (e.g. ``"robot.j_n_kgm2"``), if known.
        allowed: Human-readable allowed range (e.g. ``"(0, 10] kg m^2"``), if known.
        source: File the value came from, if any.
    """

    def __init__(
        self,
        message: str,
        *,
        key: str | None = None,
        allowed: str | None = None,
        source: str | None = None,
    ) -> None:
        self.message = message
        self.key = key
        self.allowed = allowed
        self.source = source
        parts = []
        if source:
            parts.append(str(source))
        if key:
            parts.append(key)
        prefix = ": ".join(parts)
        text = f"{prefix}: {message}" if prefix else message
        if allowed:
            text += f" (allowed: {allowed})"
        super().__init__(text)

    def with_source(self, source: str) -> ConfigError:
        """Return the same error attributed to ``source`` (a file path)."""
        return ConfigError(self.message, key=self.key, allowed=self.allowed, source=source)


class NotAvailableError(HilError):
    """A required bus, interface, package or privilege is not available on this machine."""


class InitializationError(HilError):
    """Start-up of a component failed (drive identity, SDO configuration, bus open)."""


class OperationError(HilError):
    """An error while running."""


class HilTimeoutError(OperationError, TimeoutError):
    """A deadline passed: no TPDO from the drive, no SDO reply, no answer from the service."""


class NonFiniteError(OperationError, ValueError):
    """A NaN or infinite value reached a place where it must not (a sample, a command)."""


class DriveFaultError(OperationError):
    """The drive reports a fault.

    Args:
        code: CiA 301/402 error code (EMCY error code or 0x603F), e.g. ``0x8130``.
        text: Human-readable description of the code.
    """

    def __init__(self, code: int, text: str) -> None:
        self.code = code
        self.text = text
        super().__init__(f"drive fault 0x{code:04X}: {text}")


class CommandRejected(HilError):
    """A command (from the control socket or the CLI) was refused; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)
