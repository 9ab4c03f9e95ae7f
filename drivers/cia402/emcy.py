"""Emergency (EMCY) and 0x603F error codes -> text: CiA 301, CiA 402 and maxon EPOS4.

:func:`describe_emcy` never raises: an unknown code falls back to its CiA 301 class
(``0x81xx`` "communication", ...), so every EMCY gets a readable text. The EPOS4 entries
follow the EPOS4 Firmware Specification's error-code list (device error codes 0x1000..0xFF21);
check a new firmware's list when adding codes.
"""

from __future__ import annotations

from typing import Final

ERROR_RESET: Final = 0x0000

CIA301_CODES: Final[dict[int, str]] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3200: "voltage inside the device",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x5000: "device hardware",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x7000: "additional modules",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8230: "DAM MPDO not processed, destination object not available",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
}
"""CiA 301 emergency error codes (table "emergency error codes"), classes and specific codes."""

CIA402_CODES: Final[dict[int, str]] = {
    0x2310: "continuous over current",
    0x2320: "short circuit / earth leakage",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x4310: "excess temperature drive",
    0x5441: "drive interlock",
    0x7121: "motor blocked",
    0x7305: "incremental sensor 1 fault",
    0x7320: "position sensor fault",
    0x8611: "following error",
    0x8612: "reference limit",
}
"""Common CiA 402 drive-profile codes."""

EPOS4_CODES: Final[dict[int, str]] = {
    0x1000: "generic error",
    0x1080: "generic initialization error",
    0x1081: "generic initialization error",
    0x1082: "generic initialization error",
    0x1083: "generic initialization error",
    0x1090: "firmware incompatibility error",
    0x2310: "overcurrent error",
    0x2320: "power stage protection error",
    0x3210: "overvoltage error",
    0x3220: "undervoltage error",
    0x4210: "thermal overload error",
    0x4380: "thermal motor overload error",
    0x5113: "logic supply voltage too low error",
    0x5280: "hardware defect error",
    0x5281: "hardware incompatibility error",
    0x5480: "hardware error",
    0x5481: "hardware error",
    0x5482: "hardware error",
    0x5483: "hardware error",
    0x6080: "sign of life error",
    0x6081: "extension 1 watchdog error",
    0x6320: "software parameter error",
    0x6380: "persistent parameter corrupt error",
    0x7320: "position sensor error",
    0x7380: "position sensor breach error",
    0x7381: "position sensor resolution error",
    0x7382: "position sensor index error",
    0x7388: "hall sensor error",
    0x7389: "hall sensor not found error",
    0x738A: "hall angle detection error",
    0x738C: "SSI sensor error",
    0x7390: "missing main sensor error",
    0x7391: "missing commutation sensor error",
    0x7392: "main sensor direction error",
    0x8110: "CAN overrun error (object lost)",
    0x8111: "CAN overrun error",
    0x8120: "CAN passive mode error",
    0x8130: "CAN heartbeat error",
    0x8150: "CAN PDO COB-ID collision",
    0x81FD: "CAN bus turned off",
    0x81FE: "CAN Rx queue overflow",
    0x81FF: "CAN Tx queue overflow",
    0x8210: "CAN PDO length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8A80: "negative limit switch error",
    0x8A81: "positive limit switch error",
    0x8A82: "software position limit error",
    0x8A88: "STO error",
    0xFF01: "system overloaded error",
    0xFF02: "watchdog error",
    0xFF0B: "system peak overloaded error",
    0xFF10: "controller gain error",
    0xFF12: "auto tuning current limit error",
    0xFF13: "auto tuning identification current error",
    0xFF14: "auto tuning data sampling error",
    0xFF15: "auto tuning sample mismatch error",
    0xFF16: "auto tuning parameter error",
    0xFF17: "auto tuning amplitude mismatch error",
    0xFF18: "auto tuning period length error",
    0xFF19: "auto tuning timeout error",
    0xFF20: "auto tuning standstill error",
    0xFF21: "auto tuning torque invalid error",
}
"""maxon EPOS4 device error codes (EPOS4 Firmware Specification, "error codes")."""

for _code in range(0x6180, 0x6191):
    EPOS4_CODES[_code] = "internal software error"
del _code

ERROR_REGISTER_BITS: Final[tuple[str, ...]] = (
    "generic",
    "current",
    "voltage",
    "temperature",
    "communication",
    "device profile specific",
    "reserved",
    "manufacturer specific",
)
"""Meaning of 0x1001 error register bits 0..7."""


def describe_emcy(code: int, *, vendor: str | None = "epos4") -> str:
    """Human-readable text for an EMCY / 0x603F error code. Never raises.

    Lookup order: the vendor's table (``"epos4"``; any other value skips it), CiA 402,
    CiA 301 specific code, then the CiA 301 class of the code (``0xXY00``, then ``0xX000``).

    Args:
        code: 16-bit error code.
        vendor: Vendor table to consult first.

    Returns:
        E.g. ``"CAN heartbeat error"`` for 0x8130, or ``"unknown error 0x8F12
        (class: monitoring)"`` when only the class is known.
    """
    code &= 0xFFFF
    if vendor == "epos4" and code in EPOS4_CODES:
        return EPOS4_CODES[code]
    if code in CIA402_CODES:
        return CIA402_CODES[code]
    if code in CIA301_CODES:
        return CIA301_CODES[code]
    for cls in (code & 0xFF00, code & 0xF000):
        if cls in CIA301_CODES:
            return f"unknown error 0x{code:04X} (class: {CIA301_CODES[cls]})"
    return f"unknown error 0x{code:04X}"


def describe_error_register(register: int) -> str:
    """Comma-separated names of the bits set in an error register (``""`` if none)."""
    return ", ".join(name for bit, name in enumerate(ERROR_REGISTER_BITS) if register & (1 << bit))


def describe_emcy_frame(
    code: int, register: int, manufacturer: bytes, *, vendor: str | None = "epos4"
) -> str:
    """One-line description of a whole EMCY frame (code text, register bits, manuf. bytes)."""
    text = f"0x{code:04X} {describe_emcy(code, vendor=vendor)}"
    regs = describe_error_register(register)
    if regs:
        text += f" [register: {regs}]"
    if any(manufacturer):
        text += f" [manufacturer: {manufacturer.hex(' ')}]"
    return text
