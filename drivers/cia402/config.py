"""Validated, frozen configuration of the CiA 402 driver (the YAML ``drive:`` section).

Example (``drive:`` minus the ``driver: cia402`` key)::

    drive:
      driver: cia402
      node_id: 1
      gear_ratio: 13.0
      master_heartbeat_period_s: 0.02
      drive_heartbeat_timeout_s: 0.1

Safety choices (defaults, and why):

- ``abort_connection_option`` (0x6007) = 3, "quick stop": on loss of the master's heartbeat
  (the service died or its loop hung) the drive runs its quick-stop reaction. 0 ("no action")
  is refused: a drive that keeps its last torque after the master died is the incident the
  consumer heartbeat exists to prevent. 1 (fault) runs the fault reaction and ends in FAULT
  with the power stage off; 2 (disable voltage) removes torque at once. Both let an arm that
  is being held against gravity fall.
- ``quick_stop_option`` (0x605A) = 6, "slow down on the quick-stop ramp (0x6085) and STAY in
  QUICK STOP ACTIVE": the power stage stays on after the ramp, so the drive brings the forearm
  to rest and keeps holding it instead of dropping it (options 0..4 end in SWITCH ON DISABLED,
  power off). The master can then leave QUICK STOP ACTIVE by "enable operation" (transition 16,
  power stays on) or "disable voltage" (12) once the arm is supported. Options 1, 3, 4, 7, 8
  are accepted for other robots; 0 (coast) is accepted only with ``allow_coasting_quick_stop``.
- The master heartbeat is produced *from the tick* (every N-th ``send_sync``), not from a
  timer thread: a hung or stalled loop stops the heartbeat, so the drive reacts within
  ``drive_heartbeat_timeout_s`` even if the process is still alive.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core import validate as v
from hil.errors import ConfigError

DEFAULT_DCF = Path(__file__).resolve().parent.parent / "data" / "maxon-epos4-50-15-node1.dcf"
"""The shipped maxon EPOS4 50/15 DCF (node 1)."""


@dataclass(frozen=True, slots=True)
class Cia402Config:
    """Configuration of :class:`~drivers.cia402.driver.Cia402Drive`.

    Attributes:
        node_id: CANopen node id of the drive (1..127).
        master_node_id: Node id the master's heartbeat is produced under (COB-ID
            0x700 + id) and the drive's consumer heartbeat 0x1016:01 points at (1..127,
            different from ``node_id``).
        profile: Drive profile (:data:`drivers.cia402.profiles.PROFILES`): ``epos4`` (maxon EPOS4:
            current 0x30D1:02 in mA, 0x6076 in uNm, motor data in 0x3000/0x3001/0x3003) or
            ``generic`` (any CiA 402 drive: current 0x6078 per-mille of 0x6075, 0x6076 in mNm,
            0x608F/0x6073/0x6091). The feedback objects are then chosen from what ``dcf_path``
            offers (:func:`drivers.cia402.profiles.resolve`).
        dcf_path: Object dictionary of the drive (DCF/EDS); relative paths are taken from the
            current directory. ``None``: the profile's shipped file (the EPOS4 DCF, or the
            generic CiA 402 EDS).
        gear_ratio: Motor turns per joint turn; the sign sets the direction (negative if the
            motor's positive direction is joint extension). Checked against 0x3003 where the
            drive has it (warning on mismatch; config wins). The DCF says 26:1; the simulated
            robot uses 13:1 so that joint k_t = 13 x 0.107746 = 1.40 Nm/A (the paper's k_tn).
        counts_per_motor_rev: Position increments per motor turn after quadrature; ``None``
            reads 0x3000:05 from the drive (3200 for the shipped DCF: 800-pulse MILE encoder
            x 4). When given, a differing drive value is warned about and config wins.
        expected_vendor_id: 0x1018:01 the drive must report (maxon: 0x000000FB); ``None``:
            the VendorNumber of the EDS/DCF (its [DeviceInfo]), so that the drive on the bus
            must be the one the dictionary describes.
        expected_product_code: 0x1018:02 the drive must report (EPOS4 50/15: 0x65520000);
            ``None``: the EDS/DCF's ProductNumber; ``"any"`` accepts any product of the vendor.
        current_actual_object: The current-actual object to map, e.g. ``"0x30D1:02"`` or
            ``"0x6078"``; ``None``: the profile's (EPOS4: 0x30D1:02; generic: 0x6078).
        current_actual_unit_a: A per unit of a vendor current object (``None``: the profile's,
            1e-3 = mA). 0x6078 is always per-mille of 0x6075.
        velocity_unit: Unit of 0x606C: ``si_unit_object`` (read 0x60A9), ``rpm`` or
            ``increments_per_s``; ``None``: 0x60A9 where the dictionary has it, else the
            profile's default (which then needs 0x60A9: set this key for such a drive).
        rated_torque_unit_nm: Nm per unit of 0x6076 motor rated torque (``None``: the profile's:
            EPOS4 1e-6, CiA 402 1e-3).
        master_heartbeat_period_s: Period of the master's heartbeat (s); sent every
            ``round(period / loop period)`` cycles from the tick.
        drive_heartbeat_timeout_s: Consumer heartbeat time written to the drive's 0x1016:01
            (s, 1 ms resolution, at least 2 x the master period).
        drive_producer_heartbeat_s: Drive's own heartbeat 0x1017 (s, 1 ms resolution;
            0 disables it, not recommended).
        abort_connection_option: 0x6007, 1..3 (see the module docstring).
        quick_stop_option: 0x605A, 0..8 (see the module docstring).
        allow_coasting_quick_stop: Must be True to accept ``quick_stop_option`` 0.
        quick_stop_deceleration: 0x6085 in the drive's acceleration unit (EPOS4: rpm/s of the
            motor); ``None`` leaves the drive's value.
        max_current_a: Motor current limit written to 0x3001:02 (A); ``None`` leaves the
            drive's value (9.52 A in the shipped DCF).
        max_torque_nm: Joint torque the driver never commands beyond (Nm, applied to target +
            offset); ``None`` derives it from the drive: min(0x6071 high limit in the DCF,
            current limit x k_t) x gear ratio.
        tpdo_timeout_s: In real-time use (``poll(0)``), how long after a SYNC its samples may
            be missing before ``poll`` raises HilTimeoutError (s).
        sdo_timeout_s: Per-request SDO timeout during start-up (s).
        nmt_on_shutdown: ``"pre_operational"`` (SDO stays available) or ``"stopped"``.
        vendor: EMCY text table to consult first (``"epos4"`` or ``"generic"``; ``None``: the
            profile's).
        bus_error_limit_per_s: Receive errors of the transport (python-can's ``CanOperationError``
            for an undecodable datagram, ``OSError``, ...) tolerated in any one-second window;
            above it the driver reports the bus unhealthy (``bus_ok``) and the supervisor faults.
            Fewer are counted and logged (rate-limited), and the loop goes on.
        reference: How the position is referenced (docs/commissioning-homing.md): ``"homing"``
            (an incremental encoder: the drive must report CiA 402 homing attained, 0x6041 bit 12
            in mode 6, before the service enables) or ``"absolute"`` (an absolute encoder, declared
            here: referenced from power-up, nothing checked).
        homing_at_startup: With ``reference: homing``: run homing (mode 6) during start-up when
            the drive is not referenced yet (the arm moves to an end stop, current-limited);
            False: the service refuses to enable until the drive has been homed.
        homing_method: 0x6098: -4 (current threshold, negative speed: the lower end stop), -3
            (positive speed: the upper end stop) or 37 (the present position is the home
            position); it must be in the drive's 0x60E3 list.
        home_position_rad: The joint angle of the home position (rad): the end stop's angle for
            -3/-4, the angle the arm is placed at for 37 (0x30B0). Required for homing.
        homing_speed_rad_s: Joint speed of the search (0x6099:01) and of the move away from the
            stop (0x6099:02) (rad/s).
        homing_acceleration_rad_s2: 0x609A (rad/s^2 at the joint).
        homing_current_threshold_a: 0x30B2: motor current that marks the end stop (A); with the
            current limit it bounds how hard the arm is pushed against the stop.
        homing_move_distance_rad: 0x30B1: how far the drive moves away from the stop before
            it sets the home position (rad, >= 0).
        homing_timeout_s: Start-up gives up homing after this long (s).
        position_limit_min_rad, position_limit_max_rad: The drive's own software position limits
            0x607D:01/02 (joint rad); ``None``: the service's range of motion widened by half its
            ``rom_margin_rad`` (both None and no service: not written). Leaving them is an EPOS4
            "software position limit error" (EMCY 0x8A82) and the fault reaction.
        max_speed_rad_s: 0x6080 max motor speed and 0x607F max profile velocity (joint rad/s);
            ``None``: the service's ``safety.max_velocity_rad_s``.
        estop_category: How the hardware e-stop stops the drive: 0 (it cuts the STO inputs at
            once: torque is gone, only a holding brake keeps the arm), 1 (a quick stop first, then
            STO after a delay) or None (not wired to the drive). With 0 and no holding brake
            (``safety.holding_brake: false``) the service refuses to enable: pressing it would
            drop the arm.
        following_error_window_rad: 0x6065 (joint rad; monitored by the drive in its position
            modes, homing included); ``None``: the service's ``safety.rom_margin_rad``.
        duplicate_frame_limit: Frames beyond what one producer can send (a TPDO more often
            than SYNCs were sent, a SYNC or RPDO1 of ours that we did not send) tolerated in
            any one-second window before the bus is reported unhealthy: two producers of one
            COB-ID.
    """

    node_id: int = 1
    master_node_id: int = 127
    profile: str = "epos4"
    dcf_path: str | None = None
    gear_ratio: float = 13.0
    counts_per_motor_rev: int | None = None
    expected_vendor_id: int | None = None
    expected_product_code: int | str | None = None
    current_actual_object: str | None = None
    current_actual_unit_a: float | None = None
    velocity_unit: str | None = None
    rated_torque_unit_nm: float | None = None
    master_heartbeat_period_s: float = 0.02
    drive_heartbeat_timeout_s: float = 0.1
    drive_producer_heartbeat_s: float = 0.1
    abort_connection_option: int = 3
    quick_stop_option: int = 6
    allow_coasting_quick_stop: bool = False
    quick_stop_deceleration: int | None = None
    max_current_a: float | None = None
    max_torque_nm: float | None = None
    tpdo_timeout_s: float = 0.005
    sdo_timeout_s: float = 0.5
    nmt_on_shutdown: str = "pre_operational"
    vendor: str | None = None
    bus_error_limit_per_s: int = 20
    duplicate_frame_limit: int = 3
    reference: str = "homing"
    homing_at_startup: bool = False
    homing_method: int = -4
    home_position_rad: float | None = None
    homing_speed_rad_s: float = 0.1
    homing_acceleration_rad_s2: float = 1.0
    homing_current_threshold_a: float = 1.5
    homing_move_distance_rad: float = 0.0
    homing_timeout_s: float = 30.0
    position_limit_min_rad: float | None = None
    position_limit_max_rad: float | None = None
    max_speed_rad_s: float | None = None
    following_error_window_rad: float | None = None
    estop_category: int | None = None

    SECTION = "drive"

    def __post_init__(self) -> None:
        k = self.SECTION
        v.integer(f"{k}.node_id", self.node_id, 1, 127)
        v.integer(f"{k}.master_node_id", self.master_node_id, 1, 127)
        if self.master_node_id == self.node_id:
            raise ConfigError("must differ from node_id", key=f"{k}.master_node_id")
        from drivers.cia402.profiles import PROFILES, VelocityUnit, parse_object_address

        v.one_of(f"{k}.profile", self.profile, tuple(sorted(PROFILES)))
        spec = PROFILES[self.profile]
        if self.dcf_path is None:
            object.__setattr__(self, "dcf_path", str(spec.default_dcf))
        if not isinstance(self.dcf_path, (str, Path)) or not str(self.dcf_path):
            raise ConfigError("must be a file path", key=f"{k}.dcf_path")
        if not Path(self.dcf_path).is_file():
            raise ConfigError(f"file not found: {self.dcf_path}", key=f"{k}.dcf_path")
        object.__setattr__(self, "dcf_path", str(self.dcf_path))
        g = v.finite(f"{k}.gear_ratio", self.gear_ratio)
        if not 1.0 <= abs(g) <= 1000.0:
            raise ConfigError(
                f"{g:g} is out of range",
                key=f"{k}.gear_ratio",
                allowed="1 <= |gear_ratio| <= 1000 (sign = direction)",
            )
        object.__setattr__(self, "gear_ratio", g)
        if self.counts_per_motor_rev is not None:
            v.integer(f"{k}.counts_per_motor_rev", self.counts_per_motor_rev, 4, 2**31 - 1)
        if self.expected_vendor_id is not None:
            v.integer(f"{k}.expected_vendor_id", self.expected_vendor_id, 0, 0xFFFFFFFF)
        if self.expected_product_code is not None and self.expected_product_code != "any":
            if isinstance(self.expected_product_code, str):
                raise ConfigError(
                    f"{self.expected_product_code!r} is not a product code",
                    key=f"{k}.expected_product_code",
                    allowed="0..0xFFFFFFFF, null (the EDS's) or 'any'",
                )
            v.integer(f"{k}.expected_product_code", self.expected_product_code, 0, 0xFFFFFFFF)
        if self.current_actual_object is not None:
            parse_object_address(self.current_actual_object, f"{k}.current_actual_object")
        if self.current_actual_unit_a is not None:
            object.__setattr__(
                self,
                "current_actual_unit_a",
                v.in_range(
                    f"{k}.current_actual_unit_a",
                    self.current_actual_unit_a,
                    0.0,
                    1000.0,
                    lo_open=True,
                    unit="A",
                ),
            )
        if self.velocity_unit is not None:
            v.one_of(f"{k}.velocity_unit", self.velocity_unit, tuple(u.value for u in VelocityUnit))
        if self.rated_torque_unit_nm is not None:
            object.__setattr__(
                self,
                "rated_torque_unit_nm",
                v.in_range(f"{k}.rated_torque_unit_nm", self.rated_torque_unit_nm, 1e-9, 1.0, unit="Nm"),
            )
        hb = v.in_range(
            f"{k}.master_heartbeat_period_s", self.master_heartbeat_period_s, 0.001, 10.0, unit="s"
        )
        to = v.in_range(
            f"{k}.drive_heartbeat_timeout_s", self.drive_heartbeat_timeout_s, 0.002, 65.535, unit="s"
        )
        if to < 2.0 * hb:
            raise ConfigError(
                f"{to:g} s is shorter than 2 x master_heartbeat_period_s ({2 * hb:g} s)",
                key=f"{k}.drive_heartbeat_timeout_s",
                allowed=f">= {2 * hb:g} s",
            )
        v.in_range(f"{k}.drive_producer_heartbeat_s", self.drive_producer_heartbeat_s, 0.0, 65.535, unit="s")
        v.integer(f"{k}.abort_connection_option", self.abort_connection_option, 1, 3)
        v.integer(f"{k}.quick_stop_option", self.quick_stop_option, 0, 8)
        if self.quick_stop_option == 0 and self.allow_coasting_quick_stop is not True:
            raise ConfigError(
                "0 (coast: torque off at once, an arm falls) needs allow_coasting_quick_stop: true",
                key=f"{k}.quick_stop_option",
                allowed="1..8",
            )
        if not isinstance(self.allow_coasting_quick_stop, bool):
            raise ConfigError("must be true or false", key=f"{k}.allow_coasting_quick_stop")
        if self.quick_stop_deceleration is not None:
            v.integer(f"{k}.quick_stop_deceleration", self.quick_stop_deceleration, 1, 0xFFFFFFFF)
        if self.max_current_a is not None:
            object.__setattr__(
                self,
                "max_current_a",
                v.in_range(f"{k}.max_current_a", self.max_current_a, 0.0, 1000.0, lo_open=True, unit="A"),
            )
        if self.max_torque_nm is not None:
            object.__setattr__(
                self,
                "max_torque_nm",
                v.in_range(f"{k}.max_torque_nm", self.max_torque_nm, 0.0, 1000.0, lo_open=True, unit="Nm"),
            )
        v.in_range(f"{k}.tpdo_timeout_s", self.tpdo_timeout_s, 0.0, 10.0, lo_open=True, unit="s")
        v.in_range(f"{k}.sdo_timeout_s", self.sdo_timeout_s, 0.01, 30.0, unit="s")
        v.one_of(f"{k}.nmt_on_shutdown", self.nmt_on_shutdown, ("pre_operational", "stopped"))
        if self.vendor is None:
            object.__setattr__(self, "vendor", spec.emcy_vendor)
        v.one_of(f"{k}.vendor", self.vendor, ("epos4", "generic"))
        v.integer(f"{k}.bus_error_limit_per_s", self.bus_error_limit_per_s, 0, 100_000)
        v.integer(f"{k}.duplicate_frame_limit", self.duplicate_frame_limit, 1, 100_000)
        self._check_reference(k)

    def _check_reference(self, k: str) -> None:
        v.one_of(f"{k}.reference", self.reference, ("homing", "absolute"))
        if not isinstance(self.homing_at_startup, bool):
            raise ConfigError("must be true or false", key=f"{k}.homing_at_startup")
        if isinstance(self.homing_method, bool) or self.homing_method not in (-4, -3, 37):
            raise ConfigError(
                f"{self.homing_method!r} is not a homing method the driver runs",
                key=f"{k}.homing_method",
                allowed="-4 (current threshold, negative), -3 (positive), 37 (actual position)",
            )
        if self.home_position_rad is not None:
            v.in_range(f"{k}.home_position_rad", self.home_position_rad, -6.3, 6.3, unit="rad")
        elif self.reference == "homing" and self.homing_at_startup:
            raise ConfigError(
                "homing_at_startup needs the angle of the home position (the end stop's)",
                key=f"{k}.home_position_rad",
                allowed="-6.3..6.3 rad",
            )
        v.in_range(f"{k}.homing_speed_rad_s", self.homing_speed_rad_s, 0.001, 2.0, unit="rad/s")
        v.in_range(
            f"{k}.homing_acceleration_rad_s2", self.homing_acceleration_rad_s2, 0.01, 100.0, unit="rad/s^2"
        )
        v.in_range(f"{k}.homing_current_threshold_a", self.homing_current_threshold_a, 0.01, 30.0, unit="A")
        v.in_range(f"{k}.homing_move_distance_rad", self.homing_move_distance_rad, 0.0, 1.0, unit="rad")
        v.in_range(f"{k}.homing_timeout_s", self.homing_timeout_s, 0.1, 600.0, unit="s")
        for name in ("position_limit_min_rad", "position_limit_max_rad"):
            if getattr(self, name) is not None:
                v.in_range(f"{k}.{name}", getattr(self, name), -6.3, 6.3, unit="rad")
        if (self.position_limit_min_rad is None) != (self.position_limit_max_rad is None):
            raise ConfigError("give both position limits, or neither", key=f"{k}.position_limit_min_rad")
        if (
            self.position_limit_min_rad is not None
            and self.position_limit_max_rad is not None
            and not self.position_limit_min_rad < self.position_limit_max_rad
        ):
            raise ConfigError(
                "the position limits are the wrong way round",
                key=f"{k}.position_limit_min_rad",
                allowed="position_limit_min_rad < position_limit_max_rad",
            )
        if self.estop_category is not None and (
            isinstance(self.estop_category, bool) or self.estop_category not in (0, 1)
        ):
            raise ConfigError(
                f"{self.estop_category!r} is not a stop category",
                key=f"{k}.estop_category",
                allowed="0, 1 or null",
            )
        if self.max_speed_rad_s is not None:
            v.in_range(f"{k}.max_speed_rad_s", self.max_speed_rad_s, 0.01, 100.0, unit="rad/s")
        if self.following_error_window_rad is not None:
            v.in_range(
                f"{k}.following_error_window_rad", self.following_error_window_rad, 0.001, 6.3, unit="rad"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> Cia402Config:
        """Build from the YAML ``drive:`` mapping (without ``driver:``).

        Raises:
            ConfigError: Unknown key or invalid value; names ``source``, the key and the range.
        """
        from hil.core.validate import dataclass_from_mapping

        return dataclass_from_mapping(cls, data, cls.SECTION, source)

    @property
    def profile_spec(self) -> Any:
        """The :class:`drivers.cia402.profiles.ProfileSpec` named by ``profile``."""
        from drivers.cia402.profiles import PROFILES

        return PROFILES[self.profile]

    def resolve_profile(self, od: Any) -> Any:
        """The profile against the drive's dictionary ``od`` (canopen ObjectDictionary).

        Returns:
            :class:`drivers.cia402.profiles.ResolvedProfile`.

        Raises:
            ConfigError: The dictionary lacks what the cyclic exchange needs (names the object
                and the config key that would supply it).
        """
        from drivers.cia402.profiles import VelocityUnit, parse_object_address, resolve

        obj = (
            parse_object_address(self.current_actual_object, f"{self.SECTION}.current_actual_object")
            if self.current_actual_object is not None
            else None
        )
        return resolve(
            self.profile_spec,
            od,
            source=str(self.dcf_path),
            current_object=obj,
            current_object_unit_a=self.current_actual_unit_a,
            velocity_unit=VelocityUnit(self.velocity_unit) if self.velocity_unit else None,
            vendor_id=self.expected_vendor_id,
            product_code=self.expected_product_code,
        )

    def load_od(self, node_id: int | None = None) -> Any:
        """Import ``dcf_path`` with canopen (set-up only).

        Raises:
            ConfigError: The file cannot be parsed as an EDS/DCF.
        """
        import canopen

        try:
            return canopen.import_od(str(self.dcf_path), self.node_id if node_id is None else node_id)
        except Exception as err:  # canopen raises several types for a bad file
            raise ConfigError(
                f"cannot read the object dictionary {self.dcf_path}: {err}", key=f"{self.SECTION}.dcf_path"
            ) from err

    @property
    def rated_torque_unit(self) -> float:
        """Nm per unit of 0x6076 (config, else the profile's)."""
        if self.rated_torque_unit_nm is not None:
            return float(self.rated_torque_unit_nm)
        return float(self.profile_spec.rated_torque_unit_nm)

    def heartbeat_every_n_cycles(self, period_s: float) -> int:
        """Cycles between master heartbeats for a loop period (at least 1).

        Raises:
            ConfigError: ``period_s`` is not a positive number or the heartbeat would come
                less often than half the drive's timeout.
        """
        p = v.positive("loop.period_s", period_s, unit="s")
        n = max(1, int(math.floor(self.master_heartbeat_period_s / p + 0.5)))
        if n * p * 2.0 > self.drive_heartbeat_timeout_s + 1e-12:
            raise ConfigError(
                f"a heartbeat every {n} x {p:g} s is too slow for the drive's "
                f"{self.drive_heartbeat_timeout_s:g} s timeout",
                key=f"{self.SECTION}.master_heartbeat_period_s",
            )
        return n
