"""The simulated drive's object dictionary: stored values, served values and SDO write checks.

The dictionary is the shipped DCF (or the generic EDS, per profile) loaded with
``canopen.import_od`` and served by a ``canopen.LocalNode``'s SDO server, with the access types,
data types and units of the real drive. Values that live in the drive (statusword, actual
values, error code and register) are served from the simulation through a read callback
(:meth:`ObjectDictionary._on_sdo_read`); writes that configure the drive are checked as an EPOS4
checks them and refused with the CiA 301 abort code a real drive sends
(:meth:`ObjectDictionary._on_sdo_write`, one handler per object in :data:`SDO_WRITE_HANDLERS`).

Units of the served values: position 0x6064 in motor increments from the count origin
(:mod:`.homing`: the true angle minus ``sim.encoder_offset_rad`` until homed), velocity 0x606C in the unit of 0x60A9 (EPOS4 default rpm; a
prefix such as 0xFD = 10^-3 is honoured; encoder increments per second where the dictionary has
no 0x60A9), torque actual 0x6077 in per-mille of 0x6076 (the drive's estimate: current x its
k_t), current actual 0x30D1:02 in mA (0x6078 in per-mille of the rated current).

:class:`ObjectDictionary` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed
of; it owns ``od``, ``node`` (the LocalNode and its data store), the present-value sample
``_sample`` and the drive parameters cached from the dictionary for the physics.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import canopen.objectdictionary as cod
from canopen.sdo.exceptions import SdoAbortedError

from drivers.cia402 import codec
from drivers.cia402.codec import UnitScale
from drivers.cia402.profiles import MotorData, VelocityUnit, velocity_rev_s_per_unit
from drivers.sim import faults as F
from drivers.sim.cia402 import SUPPORTED_MODES
from drivers.sim.homing import HOMING_METHODS_MODELLED
from drivers.sim.physics import STOP_PI_BANDWIDTH_HZ, STOP_PI_INTEGRAL_HZ

DCF_PATH: Final = Path(__file__).resolve().parent.parent / "data" / "maxon-epos4-50-15-node1.dcf"

ABORT_UNSUPPORTED_ACCESS: Final = 0x0601_0000
ABORT_NOT_IN_OD: Final = 0x0602_0000
ABORT_NOT_MAPPABLE: Final = 0x0604_0041
ABORT_PDO_LENGTH: Final = 0x0604_0042
ABORT_NO_SUBINDEX: Final = 0x0609_0011
ABORT_INVALID_VALUE: Final = 0x0609_0030
ABORT_VALUE_TOO_HIGH: Final = 0x0609_0031
ABORT_VALUE_TOO_LOW: Final = 0x0609_0032
ABORT_DEVICE_STATE: Final = 0x0800_0022

_COUNTER_BY_SUB: Final = {
    1: "rx_frames",
    2: "rx_ignored",
    3: "rx_malformed",
    4: "sync_count",
    5: "tpdo_sent",
    6: "tpdo_dropped",
    7: "tpdo_corrupted",
    8: "rx_dropped",
    9: "emcy_sent",
    10: "late_steps",
}

_DYNAMIC_INDICES: Final = frozenset(
    (
        0x6041,
        0x6064,
        0x60E4,
        0x6062,
        0x6077,
        0x30D2,
        0x606C,
        0x606B,
        0x30D3,
        0x60E5,
        0x30D1,
        0x30D0,
        0x6061,
        0x6060,
        0x603F,
        0x6040,
        0x6071,
        0x60B2,
        0x1001,
        0x6078,
    )
)

OPTION_RANGES: Final[dict[int, range]] = {
    0x605A: range(0, 9),  # quick stop option code
    0x605E: range(0, 5),  # fault reaction option code
    0x6007: range(0, 4),  # abort connection option code
    0x1029: range(0, 3),  # error behaviour (communication error: pre-operational, none, stopped)
}
"""The option codes the drive accepts, per object (any other value: abort 0x06090030)."""

POSITIVE_PARAMETERS: Final = frozenset((0x6073, 0x6075, 0x6076, 0x6084, 0x6085))
"""Motor data and ramps that must be > 0 (max current, rated current and torque, decelerations)."""

MOTOR_DATA_POSITIVE_SUBS: Final = frozenset((1, 2, 5))
"""0x3001 motor data that must be > 0: nominal current, output current limit, torque constant."""


class ObjectDictionary:
    """Stored and served values, and the SDO write checks (a part of ``SimDrive``)."""

    def _obj(self, index: int, sub: int) -> cod.ODVariable:
        obj = self.od[index]
        if isinstance(obj, cod.ODVariable):
            return obj
        return obj[sub]

    def _od_int(self, index: int, sub: int) -> int:
        """Stored (or DCF) value of an object, bypassing the dynamic read callback."""
        obj = self._obj(index, sub)
        try:
            raw = self.node.data_store[index][sub]
        except KeyError:
            value = obj.value if obj.value is not None else obj.default
            return int(value) if value is not None else 0
        return obj.decode_raw(raw)

    def _store(self, index: int, sub: int, value: Any) -> None:
        obj = self._obj(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def _apply_config_values(self) -> None:
        cfg = self.config
        n = self.node_id

        put = self._store
        put(0x1014, 0, codec.COB_EMCY_BASE + n)
        put(0x1200, 1, codec.COB_SDO_RX_BASE + n)
        put(0x1200, 2, codec.COB_SDO_TX_BASE + n)
        for i, base in enumerate((0x200, 0x300, 0x400, 0x500)):
            old = self._od_int(0x1400 + i, 1)
            put(0x1400 + i, 1, (old & ~0x7FF) | (base + n))
        for i, base in enumerate((0x180, 0x280, 0x380, 0x480)):
            old = self._od_int(0x1800 + i, 1)
            put(0x1800 + i, 1, (old & ~0x7FF) | (base + n))
        put(0x1017, 0, cfg.producer_heartbeat_ms)
        gear = cfg.gear_ratio
        gear_num, gear_den = (
            (int(round(gear)), 1) if abs(gear - round(gear)) < 1e-9 else (int(round(gear * 1000)), 1000)
        )
        spec = self._spec
        if spec.motor_data is MotorData.EPOS4:
            put(0x2000, 0, n)
            put(0x3000, 5, cfg.encoder_counts_per_rev)
            put(0x3001, 1, round(cfg.nominal_current_a * 1000))
            put(0x3001, 2, round(cfg.current_limit_a * 1000))
            put(0x3001, 5, round(cfg.motor_k_t_nm_per_a * 1e6))
            put(0x6076, 0, round(cfg.rated_torque_nm / spec.rated_torque_unit_nm))
            put(0x3003, 1, gear_num)
            put(0x3003, 2, gear_den)
        else:  # CiA 402 objects: rated current (mA), rated torque (mNm), max current (per-mille)
            put(0x608F, 1, cfg.encoder_counts_per_rev)
            put(0x608F, 2, 1)
            put(0x6075, 0, round(cfg.nominal_current_a / spec.rated_current_unit_a))
            put(0x6076, 0, round(cfg.rated_torque_nm / spec.rated_torque_unit_nm))
            put(0x6073, 0, round(cfg.current_limit_a / cfg.nominal_current_a * 1000))
            put(0x6091, 1, gear_num)
            put(0x6091, 2, gear_den)

    def _reload_drive_params(self) -> None:
        """Cache the live OD values the physics uses every step."""
        cfg = self.config
        spec = self._spec
        self._rated_nm = self._od_int(0x6076, 0) * spec.rated_torque_unit_nm
        if spec.motor_data is MotorData.EPOS4:
            self._rated_current_a = self._od_int(0x3001, 1) * 1e-3
            self._kt_motor = self._od_int(0x3001, 5) * 1e-6
            self._current_limit_a = self._od_int(0x3001, 2) * 1e-3
        else:  # the drive's k_t is what its rated torque and current say
            self._rated_current_a = self._od_int(0x6075, 0) * spec.rated_current_unit_a
            self._kt_motor = self._rated_nm / self._rated_current_a
            self._current_limit_a = self._od_int(0x6073, 0) * 1e-3 * self._rated_current_a
        self._position_limit_counts = (
            (self._od_int(0x607D, 1), self._od_int(0x607D, 2)) if 0x607D in self.od else (0, 0)
        )
        self._quick_stop_option = self._od_int(0x605A, 0)
        self._fault_reaction_option = self._od_int(0x605E, 0)
        self._abort_option = self._od_int(0x6007, 0)
        self._comm_error_behaviour = self._od_int(0x1029, 1)
        if 0x60A9 in self.od:
            vel_unit = codec.decode_si_unit_velocity(self._od_int(0x60A9, 0))
        else:  # no SI unit object: this (generic) drive reports encoder increments per second
            vel_unit = velocity_rev_s_per_unit(
                VelocityUnit.INCREMENTS_PER_S, cfg.encoder_counts_per_rev, None
            )
        self._scale = UnitScale(self._rated_nm, cfg.gear_ratio, cfg.encoder_counts_per_rev, vel_unit)
        # joint rad/s^2 per (velocity unit per second at the motor: rpm/s on the EPOS4)
        acc_scale = 2.0 * math.pi * vel_unit / cfg.gear_ratio
        self._slow_down_decel = self._od_int(0x6084, 0) * acc_scale
        self._quick_stop_decel = self._od_int(0x6085, 0) * acc_scale
        self._brake_nm = cfg.holding_brake_torque_nm or 0.0
        self._brake_fall_s = self._od_int(0x3158, 2) * 1e-3 if 0x3158 in self.od else 0.0
        if hasattr(self, "_sm"):
            self._sm.quick_stop_option = self._quick_stop_option if 0 <= self._quick_stop_option <= 8 else 2
        j = self.plant.j_total_kgm2
        self._stop_kp = j * 2.0 * math.pi * STOP_PI_BANDWIDTH_HZ
        self._stop_ki = self._stop_kp * 2.0 * math.pi * STOP_PI_INTEGRAL_HZ

    def _refresh_sample(self) -> None:
        """Present values in drive units, keyed by (index, sub) (TPDOs and SDO reads)."""
        scale = self._scale
        plant = self.plant
        cfg = self.config
        if self._encoder_fault:
            counts = self._frozen_counts
        else:
            theta = plant.theta_rad - self._pos_offset_rad
            if cfg.encoder_noise_counts:
                theta += self._rng.gauss(0.0, cfg.encoder_noise_counts) * scale.rad_per_count
            counts = scale.rad_to_counts(theta)
        current = self._current_a
        if cfg.current_noise_a:
            current += self._rng.gauss(0.0, cfg.current_noise_a)
        torque_pm = codec.saturate_i16(codec.round_half_away(current * self._kt_motor / self._rated_nm * 1e3))
        velocity = scale.rad_s_to_velocity(plant.dtheta_rad_s)
        current_ma = scale.a_to_ma(current)
        s = self._sample
        s[(0x6041, 0)] = self._statusword()
        s[(0x6064, 0)] = counts
        s[(0x60E4, 1)] = counts
        s[(0x6062, 0)] = counts
        s[(0x6077, 0)] = torque_pm
        s[(0x30D2, 1)] = torque_pm
        s[(0x606C, 0)] = velocity
        s[(0x606B, 0)] = velocity
        s[(0x30D3, 1)] = velocity
        s[(0x60E5, 1)] = velocity
        s[(0x30D1, 2)] = current_ma
        s[(0x6078, 0)] = codec.saturate_i16(codec.round_half_away(current / self._rated_current_a * 1e3))
        s[(0x30D1, 1)] = current_ma
        s[(0x30D0, 0)] = scale.a_to_ma(self._current_demand_a)
        s[(0x6061, 0)] = self._mode
        s[(0x6060, 0)] = self._mode
        s[(0x603F, 0)] = self._error_code
        s[(0x6040, 0)] = self._controlword
        s[(0x6071, 0)] = self._target_pm
        s[(0x60B2, 0)] = self._offset_pm
        s[(0x1001, 0)] = self._error_register

    # ==========================================================================================
    # SDO callbacks (run in the loop thread, from SdoServer.on_request)
    # ==========================================================================================
    def _on_sdo_read(self, index: int, subindex: int, od: cod.ODVariable) -> Any:
        if index == F.OBJ_COUNTERS and subindex:
            return getattr(self.counters, _COUNTER_BY_SUB[subindex]) & 0xFFFF_FFFF
        if index == F.OBJ_TRUTH and subindex:
            p = self.plant
            return (
                p.theta_rad,
                p.dtheta_rad_s,
                p.ddtheta_rad_s2,
                p.motor_torque_nm,
                p.t_s,
                self._current_a,
                p.reaction_torque_nm(),
                self.patient.total_nm,
                self.patient.model_nm,
                self.patient.wall_nm,
                self.patient.voluntary_nm,
                self.patient.max_voluntary_nm,
                self.robot_on_forearm_nm,
            )[subindex - 1]
        if index == 0x3158 and subindex == 3:
            return int(self.brake_engaged)
        if index == 0x3202 and subindex == 1:
            return self._sto_input_states()
        if index == 0x60FD:
            return self._digital_inputs()
        if index == F.OBJ_FAULTS and subindex:
            f = self.faults
            return (
                f.drop_tpdo_permille,
                f.drop_rx_permille,
                f.corrupt_tpdo_permille,
                round(f.delay_tpdo_s * 1e6),
                f.silent_ms,
                f.last_injected_fault,
                round(self.patient.injected_nm * 1e3),
                round(self.patient.wall_rad * 1e3),
                round(self.patient.wall_stiffness_nm_per_rad * 1e3),
                round(self.brake_grip_nm * 1e3),
            )[subindex - 1]
        if index in _DYNAMIC_INDICES:
            self._refresh_sample()
            return self._sample.get((index, subindex))
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        """Check a write and apply what it changes; raises ``SdoAbortedError`` to refuse it.

        The value is stored by the LocalNode after this returns; what needs the stored value
        runs then (:meth:`_after_store`). Objects without a handler are stored unchecked.
        """
        value = od.decode_raw(data)
        handler = SDO_WRITE_HANDLERS.get(index)
        if handler is not None:
            handler(self, index, subindex, value)

    def _after_store(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the value being written is stored (LocalNode stores after callbacks)."""
        self._post_store.append(fn)

    def _write_controlword(self, index: int, subindex: int, value: int) -> None:
        self._on_controlword(value)

    def _write_mode(self, index: int, subindex: int, value: int) -> None:
        if value not in SUPPORTED_MODES:
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if value != self._mode:
            self._interrupt_homing()
        self._mode = value

    def _write_position_limit(self, index: int, subindex: int, value: int) -> None:
        self._after_store(self._reload_drive_params)

    def _write_homing_method(self, index: int, subindex: int, value: int) -> None:
        if value not in HOMING_METHODS_MODELLED:
            raise SdoAbortedError(ABORT_INVALID_VALUE)

    def _write_target_torque(self, index: int, subindex: int, value: int) -> None:
        self._target_pm = value

    def _write_torque_offset(self, index: int, subindex: int, value: int) -> None:
        self._offset_pm = value

    def _write_positive_parameter(self, index: int, subindex: int, value: int) -> None:
        if value <= 0:
            raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
        self._after_store(self._reload_drive_params)

    def _write_motor_data(self, index: int, subindex: int, value: int) -> None:
        if subindex in MOTOR_DATA_POSITIVE_SUBS:
            self._write_positive_parameter(index, subindex, value)

    def _write_velocity_unit(self, index: int, subindex: int, value: int) -> None:
        try:
            codec.decode_si_unit_velocity(value)
        except ValueError:
            raise SdoAbortedError(ABORT_INVALID_VALUE) from None
        self._after_store(self._reload_drive_params)

    def _write_option(self, index: int, subindex: int, value: int) -> None:
        if value not in OPTION_RANGES[index]:
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        self._after_store(self._reload_drive_params)

    def _write_producer_heartbeat(self, index: int, subindex: int, value: int) -> None:
        self._after_store(lambda: self._schedule_heartbeat(time.monotonic(), restart=True))

    def _write_consumer_heartbeat(self, index: int, subindex: int, value: int) -> None:
        self._pdo_dirty = True  # the run-time tables (consumers, dispatch) are rebuilt

    def _write_error_history(self, index: int, subindex: int, value: int) -> None:
        if subindex == 0:  # CiA 301: writing 0 to sub 0 clears the history; nothing else
            if value != 0:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self.node.data_store.pop(0x1003, None)

    def _write_pdo_comm(self, index: int, subindex: int, value: int) -> None:
        self._check_pdo_comm(index, subindex, value)
        self._pdo_dirty = True

    def _write_pdo_map(self, index: int, subindex: int, value: int) -> None:
        self._check_pdo_map(index, subindex, value)
        self._pdo_dirty = True

    def _write_fault_object(self, index: int, subindex: int, value: int) -> None:
        if subindex == 10:  # the brake, not a fault of the communication or the patient
            self._write_brake_grip(value)
        else:
            self._write_fault(subindex, value)

    def _write_fault(self, subindex: int, value: int) -> None:
        f = self.faults
        if subindex in (1, 2, 3):
            if value > 1000:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            if subindex == 1:
                f.drop_tpdo_permille = value
            elif subindex == 2:
                f.drop_rx_permille = value
            else:
                f.corrupt_tpdo_permille = value
        elif subindex == 4:
            if value > 1_000_000:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            f.delay_tpdo_s = value * 1e-6
        elif subindex == 5:
            self._pending_silent_ms = value  # starts after this write has been answered
        elif subindex == 6:
            f.inject(value)
            if self._lockstep and value:
                # no physics step may come (no SYNC): raise it now, as the EPOS4 would
                code, f.pending_fault = f.pending_fault, 0
                self._raise_fault(code, immediate=code in (F.FAULT_OVERCURRENT, F.FAULT_ENCODER))
        else:
            self._write_interaction(subindex, value)

    def _write_brake_grip(self, value_mnm: int) -> None:
        """0x5F00:0A: the fitted brake weak (below its rating), failed (0) or restored."""
        if self._brake_nm <= 0.0:
            raise SdoAbortedError(ABORT_INVALID_VALUE)  # no brake fitted
        if value_mnm > round(self._brake_nm * 1e3):
            raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
        self.faults.brake_grip_nm = value_mnm * 1e-3

    def _write_digital_outputs(self, index: int, subindex: int, value: int) -> None:
        """0x60FE:01 bit 0, CiA 402 "set brake": the brake closed whatever the power stage does
        (the start-up brake test holds it closed while the motor pushes against it)."""
        if subindex == 1:
            self._brake_set = bool(value & 1)

    def _write_interaction(self, subindex: int, value: int) -> None:
        """0x5F00:07..09, the torque and the wall the simulated patient's surroundings apply."""
        p = self.patient
        if subindex == 7:
            if abs(value) > F.MAX_EXTERNAL_TORQUE_MNM:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH if value > 0 else ABORT_VALUE_TOO_LOW)
            p.set_injected_torque_nm(value * 1e-3)
        elif subindex == 8:
            if abs(value) > F.MAX_WALL_ANGLE_MRAD:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH if value > 0 else ABORT_VALUE_TOO_LOW)
            p.set_wall(value * 1e-3, p.wall_stiffness_nm_per_rad)
        elif subindex == 9:
            if value > F.MAX_WALL_STIFFNESS_MNM_PER_RAD:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            p.set_wall(p.wall_rad, value * 1e-3)


SdoWriteHandler = Callable[[ObjectDictionary, int, int, int], None]
"""``handler(drive, index, subindex, value)``: check an SDO write (abort) and apply it."""

SDO_WRITE_HANDLERS: Final[dict[int, SdoWriteHandler]] = {
    0x6040: ObjectDictionary._write_controlword,
    0x6060: ObjectDictionary._write_mode,
    0x6098: ObjectDictionary._write_homing_method,
    0x607D: ObjectDictionary._write_position_limit,
    0x6071: ObjectDictionary._write_target_torque,
    0x60B2: ObjectDictionary._write_torque_offset,
    **{index: ObjectDictionary._write_positive_parameter for index in POSITIVE_PARAMETERS},
    0x3001: ObjectDictionary._write_motor_data,
    0x60A9: ObjectDictionary._write_velocity_unit,
    **{index: ObjectDictionary._write_option for index in OPTION_RANGES},
    0x1017: ObjectDictionary._write_producer_heartbeat,
    0x1016: ObjectDictionary._write_consumer_heartbeat,
    0x1003: ObjectDictionary._write_error_history,
    **{index: ObjectDictionary._write_pdo_comm for index in (*range(0x1400, 0x1404), *range(0x1800, 0x1804))},
    **{index: ObjectDictionary._write_pdo_map for index in (*range(0x1600, 0x1604), *range(0x1A00, 0x1A04))},
    F.OBJ_FAULTS: ObjectDictionary._write_fault_object,
    0x60FE: ObjectDictionary._write_digital_outputs,
}
"""The objects whose SDO writes the drive checks or acts on, by index (others: stored as written)."""
