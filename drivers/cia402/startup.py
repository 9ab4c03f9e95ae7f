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
    set_motion_limits       0x607D, 0x6080, 0x607F, 0x6065 (the config's, or the service's ROM)
    (the driver: the position reference, drive.reference: homing)
      read_homing_attained  0x6060 = 6, 0x6041 bit 12 (the drive keeps it while powered)
      write_homing_parameters, run_homing   0x6098, 0x6099, 0x609A, 0x30B0..2; controlword
                            bit 4 (if drive.homing_at_startup and not referenced)
      set_mode_cst          CST again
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
        self.before_request: Any = None
        """Called before every request once set (the driver keeps its heartbeat going with it)."""
        self.written: dict[tuple[int, int], tuple[str, int, str]] = {}
        """The last value written to each object: (fmt, value, what), for :func:`verify_written`."""

    def read(self, index: int, sub: int, what: str, signed: bool = False) -> int:
        """Upload ``index:sub`` as a little-endian integer."""
        n = self.node_id
        if self.before_request is not None:
            self.before_request()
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
        if self.before_request is not None:
            self.before_request()
        self.written[(index, sub)] = (fmt, value, what)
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
    set_mode(sdo, cfg, MODE_CST, "CST")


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


def restart_heartbeat_watch(sdo: SdoSession, cfg: Cia402Config) -> None:
    """0x1016:01 off, then as configured: the drive watches our heartbeat from the next one."""
    value = (cfg.master_node_id << 16) | round(cfg.drive_heartbeat_timeout_s * 1000)
    sdo.write(0x1016, 1, "I", 0, "consumer heartbeat time (off, to restart the watch)")
    sdo.write(0x1016, 1, "I", value, "consumer heartbeat time")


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
    "MODE_HOMING",
    "homing_supported",
    "read_homing_attained",
    "run_homing",
    "set_mode",
    "restart_heartbeat_watch",
    "MotionLimits",
    "set_motion_limits",
    "supported_homing_methods",
    "verify_written",
    "write_homing_parameters",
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


# ------------------------------------------------------------------------------ position reference
MODE_HOMING = 6
SW_TARGET_REACHED = 1 << 10
SW_HOMING_ATTAINED = 1 << 12
SW_HOMING_ERROR = 1 << 13
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_HOMING_START = 0x0006, 0x0007, 0x000F, 0x001F
HOMING_OBJECTS = ((0x6098, None), (0x6099, 1), (0x6099, 2), (0x609A, None))
"""The CiA 402 homing objects the driver writes (all in the shipped EPOS4 DCF)."""
EPOS4_HOMING_OBJECTS = ((0x30B0, None), (0x30B1, None), (0x30B2, None))
"""maxon's: home position, home offset move distance, current threshold (no 0x607C in the DCF)."""


def homing_supported(sdo: SdoSession) -> bool:
    """The dictionary has what homing with a current threshold needs (CiA 402 + EPOS4 objects)."""
    return all(sdo.has(i, s) for i, s in HOMING_OBJECTS + EPOS4_HOMING_OBJECTS)


def set_mode(sdo: SdoSession, cfg: Cia402Config, mode: int, what: str) -> None:
    """0x6060 = ``mode``, then wait (at least 0.5 s, or the SDO timeout) for 0x6061 to show it."""
    sdo.write(0x6060, 0, "b", mode, f"modes of operation = {mode} ({what})")
    deadline = time.monotonic() + max(0.5, cfg.sdo_timeout_s)
    while True:
        shown = sdo.read(0x6061, 0, "modes of operation display", signed=True)
        if shown == mode:
            return
        if time.monotonic() > deadline:
            raise InitializationError(f"node {sdo.node_id}: 0x6061 shows mode {shown}, not {mode} ({what})")
        time.sleep(0.01)


def read_homing_attained(sdo: SdoSession, cfg: Cia402Config) -> bool:
    """Mode 6 (homing, not started), then 0x6041 bit 12 (homing attained) without bit 13 (error).

    The drive keeps its reference while it stays powered: a restarted master reads it here.
    Leaves the drive in mode 6: the caller sets CST again.
    """
    set_mode(sdo, cfg, MODE_HOMING, "homing, to read the reference")
    sw = sdo.read(0x6041, 0, "statusword (homing attained)")
    return bool(sw & SW_HOMING_ATTAINED) and not sw & SW_HOMING_ERROR


def supported_homing_methods(sdo: SdoSession) -> list[int] | None:
    """0x60E3 supported homing methods (None: the dictionary has no such object)."""
    if not sdo.has(0x60E3, 0):
        return None
    count = sdo.read(0x60E3, 0, "supported homing methods")
    return [sdo.read(0x60E3, s, f"supported homing method {s}", signed=True) for s in range(1, count + 1)]


def write_homing_parameters(sdo: SdoSession, cfg: Cia402Config, scale: c.UnitScale) -> None:
    """0x6098 method (checked against 0x60E3), 0x6099 speeds, 0x609A, 0x30B0..0x30B2, from SI."""
    n = sdo.node_id
    methods = supported_homing_methods(sdo)
    if methods is not None and cfg.homing_method not in methods:
        raise InitializationError(
            f"node {n}: drive.homing_method {cfg.homing_method} is not in the drive's 0x60E3 "
            f"supported homing methods {methods}"
        )
    home_rad = cfg.home_position_rad if cfg.home_position_rad is not None else 0.0
    speed = max(1, abs(scale.rad_s_to_velocity(cfg.homing_speed_rad_s)))
    accel = max(1, abs(scale.rad_s_to_velocity(cfg.homing_acceleration_rad_s2)))
    sdo.write(0x6098, 0, "b", cfg.homing_method, "homing method")
    sdo.write(0x6099, 1, "I", speed, "homing speed for switch search")
    sdo.write(0x6099, 2, "I", speed, "homing speed for zero search")
    sdo.write(0x609A, 0, "I", accel, "homing acceleration")
    sdo.write(0x30B2, 0, "H", round(cfg.homing_current_threshold_a * 1000), "current threshold for homing")
    sdo.write(0x30B0, 0, "i", scale.rad_to_counts(home_rad), "home position")
    sdo.write(
        0x30B1, 0, "i", abs(scale.rad_to_counts(cfg.homing_move_distance_rad)), "home offset move distance"
    )


def _walk(sdo: SdoSession, controlword: int, what: str) -> int:
    sdo.write(0x6040, 0, "H", controlword, f"controlword 0x{controlword:04X} ({what})")
    return sdo.read(0x6041, 0, "statusword")


def run_homing(sdo: SdoSession, cfg: Cia402Config, pump: Any) -> None:
    """Homing (mode 6) over SDO: enable, start (controlword bit 4), wait for bits 12 + 10, disable.

    ``pump()`` is called between statusword reads: it keeps the master heartbeat going (and, in
    lockstep, sends the SYNCs the simulated drive's physics advances on). Whatever happens the
    power stage is switched off again (controlword 0x0006, then 0x0000) before this returns.

    Raises:
        InitializationError: The drive reports a homing error, leaves OPERATION ENABLED, or homing
            takes longer than ``drive.homing_timeout_s``.
    """
    from drivers.cia402 import statemachine as sm

    n = sdo.node_id
    set_mode(sdo, cfg, MODE_HOMING, "homing")
    try:
        if sm.decode_statusword(sdo.read(0x6041, 0, "statusword")) is sm.Cia402State.FAULT:
            _walk(sdo, 0x0080, "fault reset")
        _walk(sdo, CW_SHUTDOWN, "shutdown")
        _walk(sdo, CW_SWITCH_ON, "switch on")
        sw = _walk(sdo, CW_ENABLE_OPERATION, "enable operation")
        deadline = time.monotonic() + 1.0
        while sm.decode_statusword(sw) is not sm.Cia402State.OPERATION_ENABLED:
            if time.monotonic() > deadline:
                raise InitializationError(
                    f"node {n}: homing: the drive does not enable (statusword 0x{sw:04X})"
                )
            pump()
            sw = sdo.read(0x6041, 0, "statusword")
        sdo.write(0x6040, 0, "H", CW_HOMING_START, "controlword: homing operation start")
        log.warning(
            "node %d: homing (method %d) to the end stop at %s rad: the arm moves",
            n,
            cfg.homing_method,
            cfg.home_position_rad,
        )
        deadline = time.monotonic() + cfg.homing_timeout_s
        while True:
            pump()
            sw = sdo.read(0x6041, 0, "statusword (homing)")
            if sw & SW_HOMING_ERROR:
                raise InitializationError(
                    f"node {n}: the drive reports a homing error (statusword 0x{sw:04X})"
                )
            if sm.decode_statusword(sw) is not sm.Cia402State.OPERATION_ENABLED:
                raise InitializationError(
                    f"node {n}: homing interrupted: the drive left OPERATION ENABLED (statusword 0x{sw:04X})"
                )
            if sw & SW_HOMING_ATTAINED and sw & SW_TARGET_REACHED:
                log.warning("node %d: homing attained", n)
                return
            if time.monotonic() > deadline:
                raise InitializationError(
                    f"node {n}: homing not attained within drive.homing_timeout_s = {cfg.homing_timeout_s:g} s"
                )
    finally:
        try:
            sdo.write(0x6040, 0, "H", CW_SHUTDOWN, "controlword 0x0006 (power stage off after homing)")
            sdo.write(0x6040, 0, "H", 0x0000, "controlword 0x0000 (disable voltage after homing)")
        except InitializationError as err:
            log.error("node %d: disabling after homing failed: %s", n, err)


# ------------------------------------------------------------------------------ read-back
NOT_READ_BACK = frozenset((0x6040, 0x6071, 0x60B2))
"""Written at start-up but not set-up: the controlword and the (zeroed) command values."""


def config_key_of(index: int) -> str:
    """The config key whose value an object carries (for a read-back mismatch)."""
    if 0x1400 <= index <= 0x1BFF:
        return "drive.profile (the PDO layout it maps)"
    return {
        0x1016: "drive.drive_heartbeat_timeout_s and drive.master_node_id",
        0x1017: "drive.drive_producer_heartbeat_s",
        0x6007: "drive.abort_connection_option",
        0x605A: "drive.quick_stop_option",
        0x6085: "drive.quick_stop_deceleration",
        0x3001: "drive.max_current_a",
        0x6073: "drive.max_current_a",
        0x6060: "drive (mode of operation: CST)",
        0x6098: "drive.homing_method",
        0x607D: "drive.position_limit_min_rad / _max_rad (or safety.rom_min_rad / rom_max_rad)",
        0x6080: "drive.max_speed_rad_s (or safety.max_velocity_rad_s)",
        0x607F: "drive.max_speed_rad_s (or safety.max_velocity_rad_s)",
        0x6065: "drive.following_error_window_rad (or safety.rom_margin_rad)",
        0x6099: "drive.homing_speed_rad_s",
        0x609A: "drive.homing_acceleration_rad_s2",
        0x30B0: "drive.home_position_rad",
        0x30B1: "drive.homing_move_distance_rad",
        0x30B2: "drive.homing_current_threshold_a",
    }.get(index, "drive")


def verify_written(sdo: SdoSession) -> int:
    """Read back every set-up object written during start-up and compare it with what was written.

    Runs at every start-up (and after a reboot, whose start-up is the same), before the driver
    reports the set-up verified: a drive that silently kept or reverted a value (a reboot between
    write and enable, a firmware that clamps) is refused here, never enabled. Returns how many
    objects were compared.

    Raises:
        InitializationError: A value differs: names the object, both values and the config key.
    """
    n = sdo.node_id
    count = 0
    for (index, sub), (fmt, value, what) in sdo.written.items():
        if index in NOT_READ_BACK:
            continue
        signed = fmt.islower()
        got = sdo.read(index, sub, f"{what} (read-back)", signed=signed)
        mask = (1 << (8 * struct.calcsize("<" + fmt))) - 1
        if (got != value) if signed else (got & mask != value & mask):
            raise InitializationError(
                f"node {n}: read-back of {what} 0x{index:04X}:{sub:02X}: wrote {value}, the drive has "
                f"{got}; config key {config_key_of(index)}. The drive is not enabled"
            )
        count += 1
    return count


# ------------------------------------------------------------------------------ limits in the drive
@dataclass(frozen=True)
class MotionLimits:
    """The drive's own limits, SI (joint): 0x607D, 0x6080 / 0x607F, 0x6065 (None: not written)."""

    position_min_rad: float
    position_max_rad: float
    max_speed_rad_s: float | None = None
    following_error_rad: float | None = None


def set_motion_limits(sdo: SdoSession, limits: MotionLimits, scale: c.UnitScale) -> None:
    """Write the drive's own limits where the dictionary has the objects (read back later)."""
    lo = scale.rad_to_counts(limits.position_min_rad)
    hi = scale.rad_to_counts(limits.position_max_rad)
    if lo > hi:  # a negative gear ratio turns the joint's range round in counts
        lo, hi = hi, lo
    if sdo.has(0x607D, 1) and sdo.has(0x607D, 2):
        sdo.write(0x607D, 1, "i", lo, "software position limit: min")
        sdo.write(0x607D, 2, "i", hi, "software position limit: max")
    if limits.max_speed_rad_s is not None:
        speed = max(1, abs(scale.rad_s_to_velocity(limits.max_speed_rad_s)))
        if sdo.has(0x6080):
            sdo.write(0x6080, 0, "I", speed, "max motor speed")
        if sdo.has(0x607F):
            sdo.write(0x607F, 0, "I", speed, "max profile velocity")
    if limits.following_error_rad is not None and sdo.has(0x6065):
        window = max(1, abs(scale.rad_to_counts(limits.following_error_rad)))
        sdo.write(0x6065, 0, "I", window, "following error window")
