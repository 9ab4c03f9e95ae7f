"""Configuration of the simulated drive: the YAML ``sim:`` section.

Precedence, lowest first: the defaults below, then the YAML ``sim:`` section, then the command
line of ``hil sim-drive`` (``--node-id``, ``--lockstep``, ``--period-s``).

Schema (every key optional; defaults shown)::

    sim:
      node_id: 1                   # CANopen node id 1..127
      profile: epos4               # drive profile (drivers/cia402/profiles.py): epos4 | generic
      dcf_path: null               # the dictionary it serves; null: the profile's shipped file
                                   # (the EPOS4 DCF, or the generic CiA 402 EDS)
      lockstep: false              # false: physics follows the wall clock; true: one period per SYNC
      period_s: 0.001              # physics step (s); in lockstep the step per SYNC
      substeps: 4                  # RK4 sub-steps per period
      robot:                       # ACTUAL robot (hil.core.params.RobotParams); may differ from nominal
        j_kgm2: 0.1
        k_t_nm_per_a: 1.4          # joint Nm per motor A (the physics)
        b_nms_per_rad: 0.3925
        f_s_nm: 0.2966
        g_r_nm: 0.981
      patient:                     # ACTUAL forearm (hil.core.params.PatientParams); null = no patient
        j_h_kgm2: 0.0325           # (nothing attached: J_H = 0, m_H g r_H = 0), as for hil calibrate
        g_h_nm: 2.6736
        label: ...
        strength: 0.0              # ... and what the patient does (drivers/sim/patient.py,
                                   # docs/sim-patient.md): voluntary torque, fatigue, spasticity,
                                   # spasms, tremor; the default is passive (no torque)
      gear_ratio: 13.0             # motor turns per joint turn (0x3003:01/02; generic: 0x6091)
      encoder_counts_per_rev: 3200 # motor increments per turn after quadrature (0x3000:05; generic: 0x608F)
      drive_k_t_nm_per_a: null     # the drive's own motor torque constant 0x3001:05 (Nm/A, motor
                                   # side; generic: 0x6076 / 0x6075); null = robot.k_t_nm_per_a / gear_ratio
      nominal_current_a: 4.76      # 0x3001:01 (generic: 0x6075); with drive k_t it gives 0x6076 rated torque
      current_limit_a: 9.52        # 0x3001:02 output current limit (generic: 0x6073 per-mille of 0x6075)
      theta0_rad: 0.0              # initial joint angle (0 = forearm horizontal)
      encoder_offset_rad: 0.0      # incremental encoder: at power-up the count origin is at this
                                   # true angle (the drive reports true - offset until homed,
                                   # drivers/sim/homing.py); a reboot moves it to the angle then
      absolute_encoder: false      # true: the drive reports the true angle, referenced from power-up
      dtheta0_rad_s: 0.0
      theta_min_rad: -1.2          # mechanical end stops (null = none)
      theta_max_rad: 1.6
      current_noise_a: 0.0         # std dev of the current measurement noise (A)
      encoder_noise_counts: 0.0    # std dev of encoder noise (motor increments), on top of
                                   # quantisation
      producer_heartbeat_ms: 0     # 0x1017 at boot (the master normally writes it)
      holding_brake_torque_nm: null # a holding brake on the motor, its holding torque referred to
                                   # the joint (Nm; motor-side torque x gear); null = none fitted.
                                   # Engaged whenever the power stage is off, closed after the
                                   # brake fall time 0x3158:02 (see drivers/sim/drive.py)
      seed: 1                      # RNG seed (noise, random frame drops): runs are repeatable
      faults:                      # see drivers/sim/faults.py; all off by default
        drop_tpdo_probability: 0.0     # 0..1 per TPDO
        drop_rx_probability: 0.0       # 0..1 per received SYNC/RPDO
        corrupt_tpdo_probability: 0.0  # 0..1 per TPDO (wrong length + flipped bytes)
        delay_tpdo_s: 0.0              # extra latency of every TPDO (s)
        silent_after_s: null           # simulated time (s) after which the drive sends nothing
        silent_for_s: null             # ... for this long (null = for ever)
        overcurrent_after_s: null      # simulated time (s) of an overcurrent fault (0x2310)
        encoder_fault_after_s: null    # simulated time (s) of a position sensor fault (0x7320)
        brake_holding_torque_nm: null  # the fitted brake's TRUE holding torque (Nm at the joint):
                                       # null = as fitted (holding_brake_torque_nm); below it = a
                                       # weak brake; 0 = a failed brake (no grip); also 0x5F00:0A

The defaults make the simulated drive a maxon EPOS4 50/15 (the shipped DCF) driving the paper's
robot (Table II: k_tn = 1.4 Nm/A at the joint = 0.1077 Nm/A x 13) with the paper's patient.
With ``profile: generic`` it serves the generic CiA 402 EDS instead: motor data in 0x6075/0x6076
(mNm)/0x6073/0x608F/0x6091, current actual in 0x6078 (per-mille of 0x6075), velocity 0x606C in
encoder increments per second (the EDS has no 0x60A9), no manufacturer objects.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.sim.patient import PASSIVE_PATIENT, PatientModelConfig, split_patient_mapping
from hil.core import validate as v
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams, RobotParams
from hil.core.validate import dataclass_from_mapping
from hil.errors import ConfigError

NO_PATIENT = PatientParams(j_h_kgm2=0.0, g_h_nm=0.0, label="none (sim.patient: null): nothing attached")
"""What ``sim.patient: null`` means: no forearm on the robot."""


@dataclass(frozen=True, slots=True)
class SimFaultConfig:
    """Faults injected from the configuration (the same knobs exist as SDO objects 0x5F00).

    Attributes:
        drop_tpdo_probability: Probability (0..1) that a TPDO is not sent.
        drop_rx_probability: Probability (0..1) that a received SYNC or RPDO is lost.
        corrupt_tpdo_probability: Probability (0..1) that a TPDO is sent garbled (one byte short
            and bit-flipped), as a disturbed bus would deliver it.
        delay_tpdo_s: Extra latency added to every TPDO (s).
        silent_after_s: Simulated time (s) after which the drive transmits nothing (no TPDO,
            heartbeat, EMCY or SDO answer); None = never.
        silent_for_s: Duration (s) of the silence; None = until the process ends.
        overcurrent_after_s: Simulated time (s) at which an overcurrent fault (EMCY 0x2310) is
            raised; None = never.
        encoder_fault_after_s: Simulated time (s) at which a position sensor fault (EMCY
            0x7320) is raised; None = never.
        brake_holding_torque_nm: The fitted holding brake's true holding torque at the joint
            (Nm): None = as fitted (``sim.holding_brake_torque_nm``); below that a weak brake
            (worn lining, oil); 0 = a failed brake that does not grip at all. The drive's brake
            output and 0x3158:03 behave as usual: only the grip is missing (0x5F00:0A).

    Raises:
        ConfigError: A value is out of range.
    """

    drop_tpdo_probability: float = 0.0
    drop_rx_probability: float = 0.0
    corrupt_tpdo_probability: float = 0.0
    delay_tpdo_s: float = 0.0
    silent_after_s: float | None = None
    silent_for_s: float | None = None
    overcurrent_after_s: float | None = None
    encoder_fault_after_s: float | None = None
    brake_holding_torque_nm: float | None = None

    def __post_init__(self) -> None:
        for name in ("drop_tpdo_probability", "drop_rx_probability", "corrupt_tpdo_probability"):
            v.in_range(f"sim.faults.{name}", getattr(self, name), 0.0, 1.0)
        v.in_range("sim.faults.delay_tpdo_s", self.delay_tpdo_s, 0.0, 1.0, unit="s")
        for name in ("silent_after_s", "overcurrent_after_s", "encoder_fault_after_s"):
            value = getattr(self, name)
            if value is not None:
                v.in_range(f"sim.faults.{name}", value, 0.0, 1e6, unit="s")
        if self.silent_for_s is not None:
            v.in_range("sim.faults.silent_for_s", self.silent_for_s, 0.0, 1e6, lo_open=True, unit="s")
        if self.brake_holding_torque_nm is not None:
            v.in_range(
                "sim.faults.brake_holding_torque_nm", self.brake_holding_torque_nm, 0.0, 1000.0, unit="Nm"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> SimFaultConfig:
        """Build from the ``sim.faults`` mapping; unknown keys are refused."""
        return dataclass_from_mapping(cls, data, "sim.faults", source)


@dataclass(frozen=True, slots=True)
class SimDriveConfig:
    """Everything the simulated drive needs besides the bus. See the module docstring.

    Raises:
        ConfigError: A value is out of range or inconsistent (e.g. end stops the wrong way
            round, an initial angle outside them).
    """

    node_id: int = 1
    profile: str = "epos4"
    dcf_path: str | None = None
    lockstep: bool = False
    period_s: float = 0.001
    substeps: int = 4
    robot: RobotParams = PAPER_ROBOT
    patient: PatientParams = PAPER_PATIENT
    gear_ratio: float = 13.0
    encoder_counts_per_rev: int = 3200
    drive_k_t_nm_per_a: float | None = None
    nominal_current_a: float = 4.76
    current_limit_a: float = 9.52
    theta0_rad: float = 0.0
    encoder_offset_rad: float = 0.0
    absolute_encoder: bool = False
    dtheta0_rad_s: float = 0.0
    theta_min_rad: float | None = -1.2
    theta_max_rad: float | None = 1.6
    current_noise_a: float = 0.0
    encoder_noise_counts: float = 0.0
    producer_heartbeat_ms: int = 0
    holding_brake_torque_nm: float | None = None
    seed: int = 1
    faults: SimFaultConfig = field(default_factory=SimFaultConfig)
    # written inside sim.patient, beside the forearm's keys (hil.config.typed.YAML_IN)
    patient_model: PatientModelConfig = field(default=PASSIVE_PATIENT, metadata={"yaml_in": "patient"})
    """What the patient does: the keys of ``sim.patient`` other than the forearm's (not a YAML key)."""

    def __post_init__(self) -> None:
        v.integer("sim.node_id", self.node_id, 1, 127)
        from pathlib import Path

        from drivers.cia402.profiles import PROFILES

        v.one_of("sim.profile", self.profile, tuple(sorted(PROFILES)))
        if self.dcf_path is None:
            object.__setattr__(self, "dcf_path", str(PROFILES[self.profile].default_dcf))
        if not isinstance(self.dcf_path, (str, Path)) or not Path(self.dcf_path).is_file():
            raise ConfigError(f"file not found: {self.dcf_path}", key="sim.dcf_path")
        object.__setattr__(self, "dcf_path", str(self.dcf_path))
        if not isinstance(self.lockstep, bool):
            raise ConfigError(f"expected true or false, got {self.lockstep!r}", key="sim.lockstep")
        v.in_range("sim.period_s", self.period_s, 1e-4, 0.1, unit="s")
        v.integer("sim.substeps", self.substeps, 1, 100)
        if not isinstance(self.robot, RobotParams):
            raise ConfigError("must be a robot mapping", key="sim.robot")
        if not isinstance(self.patient, PatientParams):
            raise ConfigError("must be a patient mapping", key="sim.patient")
        v.in_range("sim.gear_ratio", self.gear_ratio, 1.0, 1000.0)
        v.integer("sim.encoder_counts_per_rev", self.encoder_counts_per_rev, 4, 1 << 24)
        if self.drive_k_t_nm_per_a is not None:
            v.in_range("sim.drive_k_t_nm_per_a", self.drive_k_t_nm_per_a, 1e-4, 10.0, unit="Nm/A")
        v.in_range("sim.nominal_current_a", self.nominal_current_a, 0.01, 100.0, unit="A")
        v.in_range("sim.current_limit_a", self.current_limit_a, 0.01, 200.0, unit="A")
        v.finite("sim.theta0_rad", self.theta0_rad)
        v.in_range("sim.encoder_offset_rad", self.encoder_offset_rad, -6.3, 6.3, unit="rad")
        if not isinstance(self.absolute_encoder, bool):
            raise ConfigError(
                f"expected true or false, got {self.absolute_encoder!r}", key="sim.absolute_encoder"
            )
        if self.absolute_encoder and self.encoder_offset_rad != 0.0:
            raise ConfigError(
                "an absolute encoder has no power-up offset",
                key="sim.encoder_offset_rad",
                allowed="0 with absolute_encoder: true",
            )
        v.in_range("sim.dtheta0_rad_s", self.dtheta0_rad_s, -50.0, 50.0, unit="rad/s")
        if self.theta_min_rad is not None:
            v.in_range("sim.theta_min_rad", self.theta_min_rad, -6.3, 6.3, unit="rad")
        if self.theta_max_rad is not None:
            v.in_range("sim.theta_max_rad", self.theta_max_rad, -6.3, 6.3, unit="rad")
        if (
            self.theta_min_rad is not None
            and self.theta_max_rad is not None
            and not self.theta_min_rad < self.theta_max_rad
        ):
            raise ConfigError(
                f"end stops the wrong way round ({self.theta_min_rad} >= {self.theta_max_rad})",
                key="sim.theta_min_rad",
                allowed="theta_min_rad < theta_max_rad",
            )
        lo = self.theta_min_rad if self.theta_min_rad is not None else float("-inf")
        hi = self.theta_max_rad if self.theta_max_rad is not None else float("inf")
        if not lo <= self.theta0_rad <= hi:
            raise ConfigError(
                f"{self.theta0_rad} is outside the end stops",
                key="sim.theta0_rad",
                allowed=f"[{lo:g}, {hi:g}] rad",
            )
        v.in_range("sim.current_noise_a", self.current_noise_a, 0.0, 10.0, unit="A")
        v.in_range("sim.encoder_noise_counts", self.encoder_noise_counts, 0.0, 1e4, unit="counts")
        v.integer("sim.producer_heartbeat_ms", self.producer_heartbeat_ms, 0, 65535)
        if self.holding_brake_torque_nm is not None:
            v.in_range(
                "sim.holding_brake_torque_nm",
                self.holding_brake_torque_nm,
                0.0,
                1000.0,
                lo_open=True,
                unit="Nm",
            )
        v.integer("sim.seed", self.seed, 0, 2**63 - 1)
        if not isinstance(self.faults, SimFaultConfig):
            raise ConfigError("must be a faults mapping", key="sim.faults")
        weak = self.faults.brake_holding_torque_nm
        if weak is not None and (self.holding_brake_torque_nm is None or weak > self.holding_brake_torque_nm):
            raise ConfigError(
                f"{weak:g} Nm for a brake fitted with {self.holding_brake_torque_nm} Nm",
                key="sim.faults.brake_holding_torque_nm",
                allowed="a fitted brake (sim.holding_brake_torque_nm) and 0 .. its holding torque",
            )
        if not isinstance(self.patient_model, PatientModelConfig):
            raise ConfigError("must be a patient mapping", key="sim.patient")

    # -- derived ---------------------------------------------------------------------------
    @property
    def motor_k_t_nm_per_a(self) -> float:
        """The drive's motor torque constant (Nm/A, motor side): 0x3001:05 / 1e6."""
        if self.drive_k_t_nm_per_a is not None:
            return self.drive_k_t_nm_per_a
        return self.robot.k_t_nm_per_a / self.gear_ratio

    @property
    def rated_torque_nm(self) -> float:
        """0x6076 motor rated torque (Nm, motor side) = nominal current x drive k_t."""
        return self.nominal_current_a * self.motor_k_t_nm_per_a

    def with_overrides(self, **changes: Any) -> SimDriveConfig:
        """A copy with some fields replaced (the CLI's precedence step); validated again."""
        return dataclasses.replace(self, **{k: val for k, val in changes.items() if val is not None})

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> SimDriveConfig:
        """Build from the YAML ``sim:`` mapping (nested ``robot``, ``patient``, ``faults``).

        Raises:
            ConfigError: Unknown keys, wrong types or values out of range; the error names
                ``source``, the dotted key and the allowed range.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"expected a mapping, got {type(data).__name__}", key="sim", source=source)
        values = dict(data)
        if "patient_model" in values:  # set through sim.patient, never on its own
            raise ConfigError("unknown key(s) ['patient_model']", key="sim", source=source)
        try:
            if "robot" in values:
                values["robot"] = RobotParams.from_mapping(
                    values["robot"] or {}, key="sim.robot", source=source
                )
            if "patient" in values:
                if values["patient"] is None:  # null: nothing attached (not the default patient)
                    values["patient"] = NO_PATIENT
                else:
                    body = values["patient"]
                    if isinstance(body, Mapping):
                        body, model = split_patient_mapping(body)
                        values["patient_model"] = PatientModelConfig.from_mapping(model, source=source)
                    values["patient"] = PatientParams.from_mapping(body, key="sim.patient", source=source)
        except ConfigError as err:  # hil.core.params names its keys "robot.x": say where they are
            key = err.key if err.key is None or err.key.startswith("sim.") else f"sim.{err.key}"
            raise ConfigError(
                err.message, key=key, allowed=err.allowed, source=err.source or source
            ) from None
        if "faults" in values:
            values["faults"] = SimFaultConfig.from_mapping(values["faults"] or {}, source=source)
        return dataclass_from_mapping(cls, values, "sim", source)


__all__ = ["NO_PATIENT", "SimDriveConfig", "SimFaultConfig"]
