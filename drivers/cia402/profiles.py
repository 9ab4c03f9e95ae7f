"""Drive profiles: what differs between CiA 402 drives of different vendors, in one place.

CiA 402 fixes the objects of cyclic synchronous torque (0x6040/0x6041 control and status, 0x6071
target torque and 0x60B2 offset in per-mille of 0x6076, 0x6064 position, 0x606C velocity), but
leaves to the vendor:

- **the current feedback**: 0x6078 current actual value (per-mille of 0x6075 motor rated
  current, i16) where the drive has it, or a vendor object (maxon EPOS4: 0x30D1:02 in mA, i32;
  the EPOS4 has no 0x6078 and no 0x6075);
- **the torque feedback**: 0x6077 torque actual value (per-mille of 0x6076) where the drive has
  it; without it the driver reports current x the drive's torque constant;
- **the units** of 0x6076 motor rated torque (CiA 402: mNm; EPOS4: micro-Nm) and 0x6075 motor
  rated current (mA), and of 0x606C velocity (0x60A9 where the drive has it, else the vendor's
  choice: rev/min or encoder increments per second);
- **where the motor data live**: the EPOS4 keeps encoder resolution, nominal current, current
  limit, torque constant and gear in 0x3000/0x3001/0x3003; a CiA 402 drive in 0x608F position
  encoder resolution, 0x6075 rated current, 0x6073 max current (per-mille of 0x6075) and 0x6091
  gear ratio;
- **the identity** 0x1018 vendor/product, which the EDS/DCF states in its ``[DeviceInfo]``.

A :class:`ProfileSpec` states a vendor's choices (``PROFILES``: ``epos4`` and ``generic``). Against
the object dictionary of the drive's own EDS/DCF it becomes a :class:`ResolvedProfile`
(:func:`resolve`): the feedback objects that dictionary offers, the TPDO layout fitted to 8-byte
CAN frames (:func:`fit_frames`), and the identity to expect. Both the driver
(:mod:`drivers.cia402.driver`) and the simulated drive (:mod:`drivers.sim.drive`) use them, so a
simulated drive can serve a second vendor's dictionary. Nothing here touches a bus.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.cia402.codec import MappedObject, PdoLayout
from hil.errors import ConfigError

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
EPOS4_DCF = DATA_DIR / "maxon-epos4-50-15-node1.dcf"
"""maxon's EPOS4 50/15 DCF (node 1), BSD-3 licence beside it."""
GENERIC_EDS = DATA_DIR / "generic-cia402-cst.eds"
"""A minimal conformant CiA 402 drive written for this project (no vendor's file)."""

PDO_MAX_BITS = 64
"""A classic CAN frame carries 8 bytes."""
MAX_TPDOS = 4


class MotorData(enum.Enum):
    """Where a drive keeps its motor and sensor data."""

    EPOS4 = "epos4"
    """0x3000:05 sensor resolution, 0x3001 (:01 nominal mA, :02 limit mA, :05 k_t uNm/A), 0x3003 gear."""
    CIA402 = "cia402"
    """0x608F encoder increments / motor revs, 0x6075 rated mA, 0x6073 max per-mille, 0x6091 gear."""


class VelocityUnit(enum.Enum):
    """Unit of 0x606C velocity actual value."""

    SI_UNIT_OBJECT = "si_unit_object"
    """As 0x60A9 says (CiA 402 SI unit velocity; EPOS4 default rev/min)."""
    RPM = "rpm"
    """Motor rev/min."""
    INCREMENTS_PER_S = "increments_per_s"
    """Position increments per second (many drives' default user unit)."""


def velocity_rev_s_per_unit(
    unit: VelocityUnit, counts_per_motor_rev: int, si_unit_value: int | None
) -> float:
    """Motor rev/s per unit of 0x606C.

    Raises:
        ValueError: ``SI_UNIT_OBJECT`` without a (valid) 0x60A9 value.
    """
    from drivers.cia402.codec import decode_si_unit_velocity

    if unit is VelocityUnit.RPM:
        return 1.0 / 60.0
    if unit is VelocityUnit.INCREMENTS_PER_S:
        return 1.0 / counts_per_motor_rev
    if si_unit_value is None:
        raise ValueError(
            "no 0x60A9 SI unit velocity in the dictionary: set drive.velocity_unit "
            "(rpm or increments_per_s, as the drive's manual says for 0x606C)"
        )
    return decode_si_unit_velocity(si_unit_value)


@dataclass(frozen=True)
class ProfileSpec:
    """A vendor's choices (see the module docstring).

    Attributes:
        name: Profile name (``drive.profile``).
        default_dcf: The dictionary shipped for it.
        rated_torque_unit_nm: Nm per unit of 0x6076 (CiA 402: 1e-3, mNm; EPOS4: 1e-6, uNm).
        rated_current_unit_a: A per unit of 0x6075 (CiA 402: 1e-3, mA).
        current_object: Vendor current-actual object (index, subindex), or None to use 0x6078.
        current_object_unit_a: A per unit of ``current_object``.
        motor_data: :class:`MotorData`.
        velocity_unit: Default :class:`VelocityUnit` of 0x606C when 0x60A9 is absent.
        emcy_vendor: EMCY text table (:func:`drivers.cia402.emcy.describe_emcy`).
    """

    name: str
    default_dcf: Path
    rated_torque_unit_nm: float
    rated_current_unit_a: float = 1e-3
    current_object: tuple[int, int] | None = None
    current_object_unit_a: float = 1e-3
    motor_data: MotorData = MotorData.CIA402
    velocity_unit: VelocityUnit = VelocityUnit.SI_UNIT_OBJECT
    emcy_vendor: str = "generic"


PROFILES: dict[str, ProfileSpec] = {
    "epos4": ProfileSpec(
        "epos4",
        EPOS4_DCF,
        rated_torque_unit_nm=1e-6,
        current_object=(0x30D1, 0x02),
        current_object_unit_a=1e-3,
        motor_data=MotorData.EPOS4,
        velocity_unit=VelocityUnit.SI_UNIT_OBJECT,
        emcy_vendor="epos4",
    ),
    "generic": ProfileSpec(
        "generic",
        GENERIC_EDS,
        rated_torque_unit_nm=1e-3,
        current_object=None,
        motor_data=MotorData.CIA402,
        velocity_unit=VelocityUnit.SI_UNIT_OBJECT,
        emcy_vendor="generic",
    ),
}
"""The shipped profiles: maxon's EPOS4 as it is, and a generic CiA 402 drive."""


def parse_object_address(text: Any, key: str) -> tuple[int, int]:
    """``"0x30D1:02"`` (or ``"30D1sub2"``-free forms ``"0x6078"``) -> (index, subindex).

    Raises:
        ConfigError: Not an object address.
    """
    if isinstance(text, int) and not isinstance(text, bool):
        index, sub = text, 0
    elif isinstance(text, str):
        idx_text, _, sub_text = text.strip().partition(":")
        try:
            index = int(idx_text, 16) if not idx_text.lower().startswith("0x") else int(idx_text, 0)
            sub = int(sub_text, 16) if sub_text else 0
        except ValueError:
            raise ConfigError(
                f"{text!r} is not an object address", key=key, allowed="e.g. '0x30D1:02' or '0x6078'"
            ) from None
    else:
        raise ConfigError(
            f"{text!r} is not an object address", key=key, allowed="e.g. '0x30D1:02' or '0x6078'"
        )
    if not (0x1000 <= index <= 0xFFFF and 0 <= sub <= 0xFF):
        raise ConfigError(
            f"{text!r} is out of range", key=key, allowed="index 0x1000..0xFFFF, subindex 0..0xFF"
        )
    return index, sub


# ---------------------------------------------------------------------------------- OD access
def od_variable(od: Any, index: int, sub: int = 0) -> Any:
    """The variable at index:sub of a canopen ObjectDictionary, or None."""
    import canopen.objectdictionary as cod

    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, cod.ODVariable):
        return obj if sub == 0 else None
    try:
        return obj[sub]
    except KeyError:
        return None


def od_has(od: Any, index: int, sub: int = 0) -> bool:
    """True if the dictionary has index:sub."""
    return od_variable(od, index, sub) is not None


def _mapped(od: Any, index: int, sub: int, *, rx: bool, what: str, source: str) -> MappedObject:
    """A mappable integer object of the dictionary as a PDO entry.

    Raises:
        ConfigError: Absent, not PDO-mappable, of the wrong access, or not an 8/16/32-bit integer.
    """
    import canopen.objectdictionary as cod

    var = od_variable(od, index, sub)
    where = f"0x{index:04X}:{sub:02X} ({what})"
    if var is None:
        raise ConfigError(f"{where} is not in the dictionary {source}", key="drive.dcf_path")
    if not var.pdo_mappable:
        raise ConfigError(f"{where} is not PDO-mappable in {source}", key="drive.dcf_path")
    if (rx and not var.writable) or (not rx and not var.readable):
        raise ConfigError(
            f"{where} is {'not writable' if rx else 'not readable'} in {source}", key="drive.dcf_path"
        )
    if var.data_type not in cod.INTEGER_TYPES or len(var) not in (8, 16, 32):
        raise ConfigError(f"{where} is not an 8/16/32-bit integer in {source}", key="drive.dcf_path")
    return MappedObject(index, sub, len(var), var.data_type in cod.SIGNED_TYPES)


def fit_frames(
    entries: Sequence[MappedObject], max_bits: int = PDO_MAX_BITS
) -> list[tuple[MappedObject, ...]]:
    """Pack objects, in order, into as few frames of ``max_bits`` as next-fit allows.

    The order is kept (the statusword stays first, so the state machine sees it with the first
    frame), and an object never spans two frames.

    Raises:
        ValueError: An object is longer than a frame.
    """
    frames: list[list[MappedObject]] = []
    bits = max_bits
    for e in entries:
        if e.bit_length > max_bits:
            raise ValueError(f"0x{e.index:04X}:{e.subindex:02X} is {e.bit_length} bits, a frame {max_bits}")
        if bits + e.bit_length > max_bits:
            frames.append([])
            bits = 0
        frames[-1].append(e)
        bits += e.bit_length
    return [tuple(f) for f in frames]


@dataclass(frozen=True)
class ResolvedProfile:
    """A profile against one dictionary: what the driver maps and how it reads it.

    Attributes:
        spec: The :class:`ProfileSpec`.
        dcf_path: The dictionary it was resolved against.
        rpdo: RPDO1 layout (controlword, target torque, torque offset).
        tpdo1: TPDO1 layout: statusword, position, and torque actual when :attr:`torque_in_pdo`.
        tpdo2: TPDO2 layout: velocity, current actual.
        torque_in_pdo: The dictionary offers 0x6077 (else torque = current x the drive's k_t).
        current: The current-actual object mapped in TPDO2.
        current_per_mille: ``current`` is 0x6078, per-mille of 0x6075 (else ``current_unit_a``).
        current_unit_a: A per unit of a vendor current object.
        velocity_unit: Unit of 0x606C.
        vendor_id: 0x1018:01 to expect (config, else the dictionary's [DeviceInfo]); None: any.
        product_code: 0x1018:02 to expect; None: any.
        identity_source: Where the expected identity came from (for the mismatch error).
        vendor_name: The dictionary's VendorName ("" if none).
        product_name: The dictionary's ProductName ("" if none).
        emcy_vendor: EMCY text table.
    """

    spec: ProfileSpec
    dcf_path: str
    rpdo: PdoLayout
    tpdo1: PdoLayout
    tpdo2: PdoLayout
    torque_in_pdo: bool
    current: MappedObject
    current_per_mille: bool
    current_unit_a: float
    velocity_unit: VelocityUnit
    vendor_id: int | None
    product_code: int | None
    identity_source: str
    vendor_name: str = ""
    product_name: str = ""
    emcy_vendor: str = "generic"
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def tpdos(self) -> tuple[PdoLayout, PdoLayout]:
        """(TPDO1, TPDO2)."""
        return self.tpdo1, self.tpdo2

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary (for ``identity`` and reports)."""
        return {
            "profile": self.spec.name,
            "dcf": self.dcf_path,
            "tpdo1": repr(self.tpdo1),
            "tpdo2": repr(self.tpdo2),
            "torque_feedback": "0x6077" if self.torque_in_pdo else "current x k_t (no 0x6077)",
            "current_feedback": (
                f"0x{self.current.index:04X}:{self.current.subindex:02X}"
                + (" per-mille of 0x6075" if self.current_per_mille else f" x {self.current_unit_a:g} A")
            ),
            "velocity_unit": self.velocity_unit.value,
        }


def expected_identity(
    od: Any, vendor_id: int | None, product_code: int | str | None, source: str
) -> tuple[int | None, int | None, str]:
    """The identity to expect: the config's values, else the dictionary's [DeviceInfo]/0x1018.

    Args:
        od: canopen ObjectDictionary of the drive's EDS/DCF.
        vendor_id: ``drive.expected_vendor_id`` (None: from the dictionary).
        product_code: ``drive.expected_product_code`` (None: from the dictionary; ``"any"``: any).
        source: The dictionary's path (for the text).

    Returns:
        (vendor id or None, product code or None, where they came from).
    """
    info = getattr(od, "device_information", None)

    def from_od(attr: str, sub: int) -> int | None:
        value = getattr(info, attr, None) if info is not None else None
        if value is None:
            var = od_variable(od, 0x1018, sub)
            value = None if var is None else (var.default if var.default is not None else var.value)
        return int(value) if isinstance(value, int) else None

    parts = []
    if vendor_id is None:
        vendor_id = from_od("vendor_number", 1)
        parts.append(f"vendor from {Path(source).name}")
    else:
        parts.append("vendor from drive.expected_vendor_id")
    if product_code == "any":
        product: int | None = None
        parts.append("any product (drive.expected_product_code: any)")
    elif product_code is None:
        product = from_od("product_number", 2)
        parts.append(f"product from {Path(source).name}")
    else:
        product = int(product_code)
        parts.append("product from drive.expected_product_code")
    return vendor_id, product, ", ".join(parts)


def resolve(
    spec: ProfileSpec,
    od: Any,
    *,
    source: str,
    current_object: tuple[int, int] | None = None,
    current_object_unit_a: float | None = None,
    velocity_unit: VelocityUnit | None = None,
    vendor_id: int | None = None,
    product_code: int | str | None = None,
) -> ResolvedProfile:
    """Resolve ``spec`` against the object dictionary ``od`` (pure; no bus).

    Args:
        spec: The vendor profile.
        od: canopen ObjectDictionary (``canopen.import_od`` of the drive's EDS/DCF).
        source: The dictionary's path, for errors.
        current_object: Overrides the profile's vendor current object (config).
        current_object_unit_a: A per unit of that object (config; default: the profile's).
        velocity_unit: Overrides the unit of 0x606C (config).
        vendor_id: Expected 0x1018:01 from config (None: the dictionary's).
        product_code: Expected 0x1018:02 from config (None: the dictionary's; "any").

    Raises:
        ConfigError: The dictionary lacks an object the cyclic exchange needs (named, with the
            config key that would supply it), or the layout does not fit two 8-byte frames.
    """
    rpdo = PdoLayout(
        [
            _mapped(od, 0x6040, 0, rx=True, what="controlword", source=source),
            _mapped(od, 0x6071, 0, rx=True, what="target torque", source=source),
            _mapped(od, 0x60B2, 0, rx=True, what="torque offset", source=source),
        ]
    )
    status = _mapped(od, 0x6041, 0, rx=False, what="statusword", source=source)
    position = _mapped(od, 0x6064, 0, rx=False, what="position actual value", source=source)
    velocity = _mapped(od, 0x606C, 0, rx=False, what="velocity actual value", source=source)
    torque = None
    if od_has(od, 0x6077):
        torque = _mapped(od, 0x6077, 0, rx=False, what="torque actual value", source=source)
    vendor_obj = current_object if current_object is not None else spec.current_object
    notes: list[str] = []
    if vendor_obj is not None:
        if not od_has(od, *vendor_obj):
            raise ConfigError(
                f"the current-actual object 0x{vendor_obj[0]:04X}:{vendor_obj[1]:02X} (profile {spec.name}"
                f"{' / drive.current_actual_object' if current_object is not None else ''}) is not in {source}"
                + (
                    "; this dictionary offers 0x6078 (set drive.profile: generic, or drive.current_actual_object: '0x6078')"
                    if od_has(od, 0x6078)
                    else ""
                ),
                key="drive.current_actual_object",
            )
        current = _mapped(
            od, vendor_obj[0], vendor_obj[1], rx=False, what="current actual (vendor)", source=source
        )
        per_mille = vendor_obj == (0x6078, 0)
        unit_a = current_object_unit_a if current_object_unit_a is not None else spec.current_object_unit_a
    elif od_has(od, 0x6078):
        if not od_has(od, 0x6075):
            raise ConfigError(
                f"{source} has 0x6078 current actual (per-mille of 0x6075) but no 0x6075 motor rated "
                "current to scale it; name a current object in amperes: drive.current_actual_object",
                key="drive.current_actual_object",
            )
        current = _mapped(od, 0x6078, 0, rx=False, what="current actual value", source=source)
        per_mille = True
        unit_a = 0.0
    else:
        raise ConfigError(
            f"{source} offers no current actual value (no 0x6078) and no vendor object is named: "
            "set drive.current_actual_object (e.g. '0x30D1:02') and drive.current_actual_unit_a",
            key="drive.current_actual_object",
        )
    if per_mille and not od_has(od, 0x6075):
        raise ConfigError(
            f"0x6078 needs 0x6075 motor rated current, absent from {source}",
            key="drive.current_actual_object",
        )
    if torque is None:
        notes.append("no 0x6077 torque actual: torque reported as current x the drive's torque constant")
    order = [status, position] + ([torque] if torque is not None else []) + [velocity, current]
    frames = fit_frames(order)
    if len(frames) != 2 or frames[0][:2] != (status, position) or frames[1][0] != velocity:
        raise ConfigError(
            f"the feedback objects {[f'0x{e.index:04X}' for e in order]} do not fit TPDO1 (statusword, "
            "position[, torque]) and TPDO2 (velocity, current) of 8 bytes each",
            key="drive.current_actual_object",
        )
    if velocity_unit is not None:
        vunit = velocity_unit
    elif od_has(od, 0x60A9):
        vunit = VelocityUnit.SI_UNIT_OBJECT
    else:
        vunit = spec.velocity_unit
    vid, pid, where = expected_identity(od, vendor_id, product_code, source)
    info = getattr(od, "device_information", None)
    return ResolvedProfile(
        spec=spec,
        dcf_path=source,
        rpdo=rpdo,
        tpdo1=PdoLayout(frames[0]),
        tpdo2=PdoLayout(frames[1]),
        torque_in_pdo=torque is not None,
        current=current,
        current_per_mille=per_mille,
        current_unit_a=unit_a,
        velocity_unit=vunit,
        vendor_id=vid,
        product_code=pid,
        identity_source=where,
        vendor_name=str(getattr(info, "vendor_name", "") or ""),
        product_name=str(getattr(info, "product_name", "") or ""),
        emcy_vendor=spec.emcy_vendor,
        notes=tuple(notes),
    )


__all__ = [
    "EPOS4_DCF",
    "GENERIC_EDS",
    "MotorData",
    "PROFILES",
    "ProfileSpec",
    "ResolvedProfile",
    "VelocityUnit",
    "expected_identity",
    "fit_frames",
    "od_has",
    "od_variable",
    "parse_object_address",
    "resolve",
    "velocity_rev_s_per_unit",
]
