"""The steps of the CiA 402 driver's SDO start-up, one function each.

:meth:`drivers.cia402.driver.Cia402Drive.open` runs them in this order (blocking, before the
loop; every failure an :class:`~hil.errors.InitializationError` that names the node, the
object and what to change)::

    check_identity          0x1000 device type, 0x1018 vendor / product (/ revision / serial)
    read_drive_data         0x6502 CST supported, 0x6076 rated torque, the profile's motor data
                            (EPOS4: 0x3001, 0x3000:05, 0x3003; generic: 0x6075, 0x6073, 0x608F, 0x6091)
    encoder_counts          drive.counts_per_motor_rev against the drive's own resolution
    check_gear              drive.gear_ratio against the drive's note of its gearhead (a warning)
    read_velocity_unit      0x60A9 (or drive.velocity_unit)
    (the driver: unit scale, cyclic decode, 0x6041 statusword, PDO mapping)
    set_mode_cst            0x6060 = 10, wait for 0x6061 to show it
    set_heartbeats_and_reactions  0x1016, 0x1017, 0x6007, 0x605A (, 0x6085)
    set_current_limit       0x3001:02 (EPOS4) or 0x6073 (generic), if drive.max_current_a
    zero_targets            0x6071 = 0, 0x60B2 = 0
    joint_torque_limit      0x6071's range, 0x6072, the current limit, drive.max_torque_nm
    (the driver: initial state, NMT start)

The SDO traffic of the whole sequence is pinned frame by frame by tests/test_cia402_startup.py.
Drive units stay here and in :mod:`.codec`: what leaves a step is SI (Nm, A) or a count.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from typing import Any

from drivers.cia402 import codec as c
from drivers.cia402.config import Cia402Config
from drivers.cia402.profiles import MotorData, velocity_rev_s_per_unit
from hil.errors import InitializationError

log = logging.getLogger("drivers.cia402.driver")  # start-up logs under the driver's name

MODE_CST = 10
MODE_CST_SUPPORTED_BIT = 1 << 9  # 0x6502 bit 9
DEVICE_PROFILE_402 = 402
UNUSED_PDO_COMMS = (0x1401, 0x1402, 0x1403, 0x1802, 0x1803)
"""PDO communication objects the driver does not use: disabled at start-up."""
PDO_DISABLED = 0x8000_0000  # COB-ID bit 31: PDO not valid


class SdoSession:
    """Blocking SDO access to one node during start-up.

    Every failure is an :class:`~hil.errors.InitializationError` naming the node, the object
    (``what`` and ``0xIIII:SS``) and, for an abort, its code and text.

    Args:
        canopen: The ``canopen`` module (its exception types).
        node: The ``canopen.RemoteNode``.
        od: The node's object dictionary (what :meth:`has` looks in).
        node_id: For the messages.
    """

    def __init__(self, canopen: Any, node: Any, od: Any, node_id: int) -> None:
        self._canopen = canopen
        self._node = node
        self.od = od
        self.node_id = node_id

    def read(self, index: int, sub: int, what: str, signed: bool = False) -> int:
        """Upload ``index:sub`` as a little-endian integer."""
        n = self.node_id
        try:
            data = self._node.sdo.upload(index, sub)
        except self._canopen.SdoAbortedError as err:
            raise InitializationError(
                f"node {n}: reading {what} 0x{index:04X}:{sub:02X} aborted with "
                f"0x{err.code:08X} ({c.SDO_ABORT_TEXT.get(err.code, 'unknown abort code')})"
            ) from err
        except self._canopen.SdoCommunicationError as err:
            raise InitializationError(
                f"node {n} does not answer SDO (reading {what} 0x{index:04X}:{sub:02X}): {err}"
            ) from err
        return int.from_bytes(data, "little", signed=signed)

    def write(self, index: int, sub: int, fmt: str, value: int, what: str) -> None:
        """Download ``value`` packed as ``struct`` format ``fmt`` (little-endian) to ``index:sub``."""
        n = self.node_id
        try:
            self._node.sdo.download(index, sub, struct.pack("<" + fmt, value))
        except self._canopen.SdoAbortedError as err:
            raise InitializationError(
                f"node {n} refused {what}: writing {value} to 0x{index:04X}:{sub:02X} aborted "
                f"with 0x{err.code:08X} ({c.SDO_ABORT_TEXT.get(err.code, 'unknown abort code')})"
            ) from err
        except self._canopen.SdoCommunicationError as err:
            raise InitializationError(
                f"node {n} does not answer SDO (writing {what} 0x{index:04X}:{sub:02X}): {err}"
            ) from err

    def has(self, index: int, sub: int | None = None) -> bool:
        """The dictionary has the object (and its sub-index ``sub``)."""
        if index not in self.od:
            return False
        return sub is None or sub in self.od[index]


@dataclass
class DriveData:
    """What the drive says about its motor, in SI (None: the dictionary does not say).

    Attributes:
        rated_nm: 0x6076 motor rated torque (Nm, > 0).
        kt_motor_nm_per_a: Motor torque constant (Nm/A).
        rated_current_a: 0x6075 motor rated current (A; generic profile only).
        current_limit_a: The drive's output current limit (A).
        drive_counts: Encoder increments per motor revolution (0x3000:05, or 0x608F).
        gear: The drive's note of its gearhead (numerator, denominator: 0x3003 or 0x6091).
    """

    rated_nm: float
    kt_motor_nm_per_a: float | None = None
    rated_current_a: float | None = None
    current_limit_a: float | None = None
    drive_counts: int | None = None
    gear: tuple[int, int] | None = None


# ------------------------------------------------------------------------------ identity
def check_identity(sdo: SdoSession, cfg: Cia402Config, prof: Any) -> dict[str, Any]:
    """Device type 402, vendor and product as the profile expects; returns the identity so far."""
    device_type = check_device_type(sdo)
    vendor = sdo.read(0x1018, 1, "vendor id")
    product = sdo.read(0x1018, 2, "product code")
    check_vendor_product(sdo.node_id, cfg, prof, vendor, product)
    ident: dict[str, Any] = {"device_type": device_type, "vendor_id": vendor, "product_code": product}
    for sub, name in ((3, "revision"), (4, "serial")):
        try:
            ident[name] = sdo.read(0x1018, sub, name)
        except InitializationError as err:
            log.warning("%s", err)
    ident.update(prof.describe())
    return ident


def check_device_type(sdo: SdoSession) -> int:
    """0x1000 must name device profile 402 in its low word; returns 0x1000."""
    device_type = sdo.read(0x1000, 0, "device type")
    if device_type & 0xFFFF != DEVICE_PROFILE_402:
        raise InitializationError(
            f"node {sdo.node_id}: device type 0x{device_type:08X} is not a CiA 402 drive "
            f"(low word {device_type & 0xFFFF}, expected {DEVICE_PROFILE_402})"
        )
    return device_type


def check_vendor_product(n: int, cfg: Cia402Config, prof: Any, vendor: int, product: int) -> None:
    """The drive on the bus is the one the dictionary (or the config) names."""
    described = f"{prof.vendor_name} {prof.product_name}".strip() or "the drive it describes"
    if prof.vendor_id is not None and vendor != prof.vendor_id:
        raise InitializationError(
            f"node {n}: vendor id 0x{vendor:08X}, expected 0x{prof.vendor_id:08X} ({prof.identity_source}: "
            f"{described}); the drive on the bus is not the one {cfg.dcf_path} describes: give its own EDS "
            "as drive.dcf_path (and drive.profile), or set drive.expected_vendor_id"
        )
    if prof.product_code is not None and product != prof.product_code:
        raise InitializationError(
            f"node {n}: product code 0x{product:08X}, expected 0x{prof.product_code:08X} ({prof.identity_source}: "
            f"{described}); give this drive's EDS as drive.dcf_path, or set drive.expected_product_code "
            "(a number, or 'any')"
        )


# ------------------------------------------------------------------------------ drive data
def read_drive_data(sdo: SdoSession, cfg: Cia402Config, prof: Any, ident: dict[str, Any]) -> DriveData:
    """0x6502 (CST supported), 0x6076 rated torque, then the profile's motor data (into ``ident``)."""
    n = sdo.node_id
    supported = sdo.read(0x6502, 0, "supported drive modes")
    if not supported & MODE_CST_SUPPORTED_BIT:
        raise InitializationError(
            f"node {n}: 0x6502 = 0x{supported:08X} does not support cyclic synchronous "
            "torque (mode 10, bit 9)"
        )
    rated_raw = sdo.read(0x6076, 0, "motor rated torque")
    if rated_raw <= 0:
        raise InitializationError(f"node {n}: 0x6076 motor rated torque is {rated_raw}")
    rated_nm = rated_raw * cfg.rated_torque_unit
    ident.update(supported_modes=supported, rated_torque_unm=round(rated_nm * 1e6), rated_torque_nm=rated_nm)
    data = DriveData(rated_nm)
    if prof.spec.motor_data is MotorData.EPOS4:
        read_epos4_motor_data(sdo, data, ident)
    else:
        read_generic_motor_data(sdo, prof.spec, data, ident)
    return data


def read_epos4_motor_data(sdo: SdoSession, data: DriveData, ident: dict[str, Any]) -> None:
    """maxon's objects: 0x3001 motor data, 0x3000:05 encoder resolution, 0x3003 gear."""
    if sdo.has(0x3001):
        ident["nominal_current_ma"] = sdo.read(0x3001, 1, "nominal current")
        data.current_limit_a = sdo.read(0x3001, 2, "output current limit") * 1e-3
        data.kt_motor_nm_per_a = sdo.read(0x3001, 5, "torque constant") * 1e-6 or None
    if sdo.has(0x3000, 5):
        data.drive_counts = sdo.read(0x3000, 5, "main sensor resolution")
        ident["main_sensor_resolution"] = data.drive_counts
    if sdo.has(0x3003, 1) and sdo.has(0x3003, 2):
        data.gear = (sdo.read(0x3003, 1, "gear numerator"), sdo.read(0x3003, 2, "gear denominator"))


def read_generic_motor_data(sdo: SdoSession, spec: Any, data: DriveData, ident: dict[str, Any]) -> None:
    """CiA 402's objects: 0x6075 rated current (k_t = 0x6076 / 0x6075), 0x6073, 0x608F, 0x6091."""
    if sdo.has(0x6075):
        rated_current_a = sdo.read(0x6075, 0, "motor rated current") * spec.rated_current_unit_a
        data.rated_current_a = rated_current_a
        ident["rated_current_ma"] = round(rated_current_a * 1e3)
        if rated_current_a > 0:
            data.kt_motor_nm_per_a = data.rated_nm / rated_current_a
            if sdo.has(0x6073):
                data.current_limit_a = sdo.read(0x6073, 0, "max current") * 1e-3 * rated_current_a
    if sdo.has(0x608F, 1) and sdo.has(0x608F, 2):
        inc = sdo.read(0x608F, 1, "position encoder resolution: increments")
        revs = sdo.read(0x608F, 2, "position encoder resolution: motor revolutions")
        if revs > 0 and inc % revs == 0:
            data.drive_counts = inc // revs
            ident["main_sensor_resolution"] = data.drive_counts
    if sdo.has(0x6091, 1) and sdo.has(0x6091, 2):
        data.gear = (
            sdo.read(0x6091, 1, "gear ratio: motor revolutions"),
            sdo.read(0x6091, 2, "gear ratio: shaft revolutions"),
        )


def encoder_counts(n: int, cfg: Cia402Config, motor_data: MotorData, drive_counts: int | None) -> int:
    """Encoder increments per motor revolution: the config's, the drive's, and they must agree.

    Raises:
        InitializationError: They differ (a wrong resolution scales every angle, and so the
            ROM: refuse, never guess), or neither is known.
    """
    counts = cfg.counts_per_motor_rev
    if drive_counts is not None:
        if counts is None:
            counts = drive_counts
        elif counts != drive_counts:
            raise InitializationError(
                f"node {n}: drive.counts_per_motor_rev {counts} in the config, but the drive's "
                f"encoder resolution (0x3000:05, or 0x608F on a generic drive) is {drive_counts}; fix the config"
            )
    if counts is None or counts <= 0:
        where = "0x3000:05" if motor_data is MotorData.EPOS4 else "0x608F"
        raise InitializationError(
            f"node {n}: encoder resolution unknown (no {where}); set drive.counts_per_motor_rev"
        )
    return counts


def check_gear(
    n: int, cfg: Cia402Config, motor_data: MotorData, gear: tuple[int, int] | None, ident: dict[str, Any]
) -> None:
    """Note the drive's gear in ``ident``; warn if it differs from ``drive.gear_ratio``.

    0x3003 is only the drive's own note of the gearhead (the EPOS4 DCF says 26:1, the robot here
    has 13): a warning; a wrong gear's scale and sign are caught by the plausibility check at
    enable (hil/service/plausibility.py).
    """
    if gear is None:
        return
    num, den = gear
    ident["gear_reduction"] = (num, den)
    where = "0x3003" if motor_data is MotorData.EPOS4 else "0x6091"
    if den and not math.isclose(num / den, abs(cfg.gear_ratio), rel_tol=1e-6):
        log.warning(
            "node %d: gear_ratio %g in config, drive says %s = %d:%d; using config",
            n,
            cfg.gear_ratio,
            where,
            num,
            den,
        )


def note_torque_constant(kt_motor_nm_per_a: float | None, ident: dict[str, Any]) -> None:
    """The motor torque constant into ``ident`` (Nm/A and uNm/A), if known."""
    if kt_motor_nm_per_a is not None:
        ident["torque_constant_nm_per_a"] = kt_motor_nm_per_a
        ident["torque_constant_unm_a"] = round(kt_motor_nm_per_a * 1e6)


def read_velocity_unit(sdo: SdoSession, prof: Any, counts: int) -> float:
    """Motor rev/s per unit of 0x606C: from 0x60A9 where the dictionary has it, else the config's."""
    try:
        return velocity_rev_s_per_unit(
            prof.velocity_unit, counts, sdo.read(0x60A9, 0, "SI unit velocity") if sdo.has(0x60A9) else None
        )
    except ValueError as err:
        raise InitializationError(f"node {sdo.node_id}: {err}") from err


# ------------------------------------------------------------------------------ PDOs
def disable_unused_pdos(sdo: SdoSession) -> None:
    """Set bit 31 (not valid) of every PDO the driver does not use, where it is not set."""
    for comm in UNUSED_PDO_COMMS:
        if sdo.has(comm, 1):
            cob = sdo.read(comm, 1, f"PDO COB-ID 0x{comm:04X}")
            if not cob & PDO_DISABLED:
                sdo.write(comm, 1, "I", cob | PDO_DISABLED, f"disabling unused PDO 0x{comm:04X}")


# ------------------------------------------------------------------------------ mode, heartbeats, limits
def set_mode_cst(sdo: SdoSession, cfg: Cia402Config) -> None:
    """0x6060 = 10 (CST), then wait (at least 0.5 s, or the SDO timeout) for 0x6061 to show it."""
    sdo.write(0x6060, 0, "b", MODE_CST, "modes of operation = 10 (CST)")
    deadline = time.monotonic() + max(0.5, cfg.sdo_timeout_s)
    while True:
        mode = sdo.read(0x6061, 0, "modes of operation display", signed=True)
        if mode == MODE_CST:
            return
        if time.monotonic() > deadline:
            raise InitializationError(f"node {sdo.node_id}: 0x6061 shows mode {mode}, not 10 (CST)")
        time.sleep(0.01)


def set_heartbeats_and_reactions(sdo: SdoSession, cfg: Cia402Config) -> None:
    """Consumer (master) and producer heartbeats, 0x6007 / 0x605A reactions, 0x6085 ramp."""
    sdo.write(
        0x1016,
        1,
        "I",
        (cfg.master_node_id << 16) | round(cfg.drive_heartbeat_timeout_s * 1000),
        "consumer heartbeat time",
    )
    sdo.write(0x1017, 0, "H", round(cfg.drive_producer_heartbeat_s * 1000), "producer heartbeat time")
    sdo.write(0x6007, 0, "h", cfg.abort_connection_option, "abort connection option code")
    sdo.write(0x605A, 0, "h", cfg.quick_stop_option, "quick stop option code")
    if cfg.quick_stop_deceleration is not None:
        sdo.write(0x6085, 0, "I", cfg.quick_stop_deceleration, "quick stop deceleration")


def set_current_limit(
    sdo: SdoSession, cfg: Cia402Config, motor_data: MotorData, data: DriveData
) -> float | None:
    """Write ``drive.max_current_a`` where the profile keeps the limit; returns the limit in force (A).

    Without ``drive.max_current_a`` nothing is written and the drive's own limit is returned.
    """
    if cfg.max_current_a is None:
        return data.current_limit_a
    if motor_data is MotorData.EPOS4:
        sdo.write(0x3001, 2, "I", round(cfg.max_current_a * 1000), "output current limit")
        return cfg.max_current_a
    rated_current_a = data.rated_current_a
    if sdo.has(0x6073) and rated_current_a:
        pm = current_limit_permille(sdo.node_id, cfg.max_current_a, rated_current_a)
        sdo.write(0x6073, 0, "H", pm, "max current (per-mille of 0x6075)")
        return pm * 1e-3 * rated_current_a
    raise InitializationError(
        f"node {sdo.node_id}: drive.max_current_a needs 0x6073 max current and 0x6075 motor "
        f"rated current, which {cfg.dcf_path} lacks: set max_current_a: null"
    )


def current_limit_permille(n: int, max_current_a: float, rated_current_a: float) -> int:
    """0x6073 for ``max_current_a``: per-mille of 0x6075, 1..65535.

    Raises:
        InitializationError: Outside 0x6073's range.
    """
    pm = round(max_current_a / rated_current_a * 1000)
    if not 1 <= pm <= 0xFFFF:
        raise InitializationError(
            f"node {n}: max_current_a {max_current_a:g} A is {pm} per-mille of "
            f"0x6075 = {rated_current_a:g} A, outside 0x6073's range"
        )
    return pm


def zero_targets(sdo: SdoSession) -> None:
    """0x6071 target torque and 0x60B2 torque offset to 0 before NMT start."""
    sdo.write(0x6071, 0, "h", 0, "target torque = 0")
    sdo.write(0x60B2, 0, "h", 0, "torque offset = 0")


def max_torque_permille(sdo: SdoSession) -> int:
    """The largest |target torque| (per-mille of 0x6076): 0x6071's range, and 0x6072 if it is set."""
    pm_hi = 32767
    od = sdo.od
    if sdo.has(0x6071) and od[0x6071].max is not None:
        pm_hi = min(int(od[0x6071].max), -int(od[0x6071].min) if od[0x6071].min is not None else pm_hi)
    if sdo.has(0x6072):
        pm_hi = min(pm_hi, sdo.read(0x6072, 0, "max torque") or pm_hi)
    return pm_hi


def joint_torque_limit(
    n: int,
    cfg: Cia402Config,
    drive_limit_nm: float,
    current_limit_a: float | None,
    kt_motor_nm_per_a: float | None,
) -> float:
    """The joint torque limit (Nm): what the drive gives (its torque range ``drive_limit_nm``,
    and current limit x k_t x gear), at most ``drive.max_torque_nm`` (warned if that asks more)."""
    limit_nm = drive_limit_nm
    if current_limit_a and kt_motor_nm_per_a:
        limit_nm = min(limit_nm, current_limit_a * kt_motor_nm_per_a * abs(cfg.gear_ratio))
    if cfg.max_torque_nm is not None:
        if cfg.max_torque_nm > limit_nm * (1 + 1e-9):
            log.warning(
                "node %d: max_torque_nm %.3f exceeds what the drive can give (%.3f Nm)",
                n,
                cfg.max_torque_nm,
                limit_nm,
            )
        limit_nm = min(limit_nm, cfg.max_torque_nm)
    return limit_nm


__all__ = [
    "DEVICE_PROFILE_402",
    "MODE_CST",
    "MODE_CST_SUPPORTED_BIT",
    "DriveData",
    "SdoSession",
    "check_device_type",
    "check_gear",
    "check_identity",
    "check_vendor_product",
    "current_limit_permille",
    "disable_unused_pdos",
    "encoder_counts",
    "joint_torque_limit",
    "max_torque_permille",
    "note_torque_constant",
    "read_drive_data",
    "read_epos4_motor_data",
    "read_generic_motor_data",
    "read_velocity_unit",
    "set_current_limit",
    "set_heartbeats_and_reactions",
    "set_mode_cst",
    "zero_targets",
]
