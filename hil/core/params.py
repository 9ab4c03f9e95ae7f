"""Physical parameters of the robot and of the patient's forearm, in SI units.

The same dataclasses describe the *actual* plant (what the simulated drive integrates) and the
*nominal* model the RTOB and the controller use (what commissioning identified). Keeping them as
two instances of one type makes model error explicit: ``nominal != actual`` is a scenario.

Defaults are the paper's Table II. The paper does not give the robot's own gravity torque
m_R g r_R; we choose m_R = 1.0 kg at r_R = 0.10 m (0.981 Nm) and say so in docs/research/paper.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from hil.core import validate as v

GRAVITY_M_S2 = 9.81
"""Gravitational acceleration g used by the paper (m/s^2)."""


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Robot-only dynamics (motor + gear + exoskeleton link), referred to the joint.

    Attributes:
        j_kgm2: Robot inertia J_M + J_R at the joint (kg m^2); eq 3 (J_n when nominal).
        k_t_nm_per_a: Torque constant at the joint, joint torque per motor ampere (Nm/A); eq 1.
        b_nms_per_rad: Viscous friction coefficient B (Nm s/rad).
        f_s_nm: Coulomb ("static") friction magnitude F_S (Nm), applied as F_S sign(dtheta).
        g_r_nm: Robot gravity coefficient m_R g r_R (Nm); torque m_R g r_R cos(theta), eq 4.
        anatomical_zero_rad: The joint angle at the elbow's full extension (rad): the anatomical
            zero of goniometry. Everything a clinician reads shows elbow flexion, theta minus
            this, in degrees (0 = full extension, flexion positive). The robot's own 0 is the
            forearm horizontal; with the upper arm hanging vertically, full extension is the
            forearm pointing down, -pi/2. Commission it with a goniometer on each robot.

    Raises:
        ConfigError: If a value is not finite or is out of its physical range.
    """

    j_kgm2: float = 0.1
    k_t_nm_per_a: float = 1.4
    b_nms_per_rad: float = 0.3925
    f_s_nm: float = 0.2966
    g_r_nm: float = 1.0 * GRAVITY_M_S2 * 0.10
    anatomical_zero_rad: float = -math.pi / 2

    def __post_init__(self) -> None:
        v.in_range("robot.j_kgm2", self.j_kgm2, 0.0, 10.0, lo_open=True, unit="kg m^2")
        v.in_range("robot.k_t_nm_per_a", self.k_t_nm_per_a, 0.0, 100.0, lo_open=True, unit="Nm/A")
        v.in_range("robot.b_nms_per_rad", self.b_nms_per_rad, 0.0, 50.0, unit="Nm s/rad")
        v.in_range("robot.f_s_nm", self.f_s_nm, 0.0, 50.0, unit="Nm")
        v.in_range("robot.g_r_nm", self.g_r_nm, 0.0, 200.0, unit="Nm")
        v.in_range("robot.anatomical_zero_rad", self.anatomical_zero_rad, -math.pi, math.pi, unit="rad")

    @classmethod
    def from_mapping(
        cls, data: Mapping[str, Any], *, key: str = "robot", source: str | None = None
    ) -> RobotParams:
        """Build from a YAML mapping, rejecting unknown keys; errors name ``source`` and ``key``."""
        return v.dataclass_from_mapping(cls, data, key, source)

    def to_dict(self) -> dict[str, float]:
        """Plain-dict form (for JSON headers and reports)."""
        return asdict(self)


@dataclass(frozen=True, slots=True)
class PatientParams:
    """The patient's forearm (+ hand) about the elbow axis: the parameters the estimators learn.

    Attributes:
        j_h_kgm2: Forearm inertia about the elbow J_H (kg m^2); w_1 of eq 10.
        g_h_nm: Forearm gravity coefficient m_H g r_H (Nm); w_2 of eq 10.
        label: Free text describing where the numbers came from.

    Raises:
        ConfigError: If a value is not finite or is out of its physical range.
    """

    j_h_kgm2: float = 0.0325
    g_h_nm: float = 2.6736
    label: str = "paper (Table III truth implied by the RLS row)"

    def __post_init__(self) -> None:
        v.in_range("patient.j_h_kgm2", self.j_h_kgm2, 0.0, 2.0, unit="kg m^2")
        v.in_range("patient.g_h_nm", self.g_h_nm, 0.0, 50.0, unit="Nm")

    @classmethod
    def from_mapping(
        cls, data: Mapping[str, Any], *, key: str = "patient", source: str | None = None
    ) -> PatientParams:
        """Build from a YAML mapping, rejecting unknown keys; errors name ``source`` and ``key``."""
        return v.dataclass_from_mapping(cls, data, key, source)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (for JSON headers and reports)."""
        return asdict(self)


PAPER_ROBOT = RobotParams()
"""Table II robot: J_n = 0.1, k_tn = 1.4, B = 0.3925, F_S = 0.2966 (+ our m_R g r_R)."""

PAPER_PATIENT = PatientParams()
"""The paper's patient: J_H = 0.0325 kg m^2, m_H g r_H = 2.6736 Nm (Table III)."""


__all__ = ["GRAVITY_M_S2", "RobotParams", "PatientParams", "PAPER_ROBOT", "PAPER_PATIENT"]
