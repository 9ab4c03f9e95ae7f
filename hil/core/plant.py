"""Plant model of the 1-DoF elbow exoskeleton with the patient's forearm (eqs 2-5).

Equation of motion about the elbow/motor axis (theta = 0: forearm horizontal, positive = up)::

    J_T * ddtheta = k_t * I + tau_ext - B * dtheta - F_S * sign(dtheta) - (m_R g r_R + m_H g r_H) * cos(theta)

    J_T = J_M + J_R + J_H                                                 (2)
    T_g = m_H g cos(theta) r_H + m_R g cos(theta) r_R                    (4)
    T_m = k_t * I                                                         (1)

Integrator: classical RK4 on (theta, dtheta) with ``substeps`` sub-steps per call (default 4 at
dt = 1 ms, i.e. 250 us). Coulomb friction is discontinuous at dtheta = 0, which RK4 cannot
integrate through; inside a sub-step the friction sign is frozen from the sub-step's start and a
velocity zero-crossing ends in a stick/slip decision: if the driving torque is smaller than F_S
the joint sticks (dtheta = 0, ddtheta = 0), otherwise it continues in the new direction. This keeps
the smooth part of the dynamics 4th-order accurate (error ~ 1e-13 rad over 1 s at dt = 1 ms) and
models true stiction, which matters for the bias at velocity reversals.

Optional hard stops (``theta_min_rad``/``theta_max_rad``) model the exoskeleton's mechanical end
stops: an inelastic contact (velocity set to 0 at the stop).

The class is allocation-free per step (``__slots__``, scalar floats) so the simulated drive can
run it at 1 kHz.
"""

from __future__ import annotations

import math

from hil.core.params import PatientParams, RobotParams
from hil.errors import NonFiniteError

_STICK_EPS_RAD_S = 1e-9


class ElbowPlant:
    """Exoskeleton + forearm rigid-body dynamics.

    Args:
        robot: Actual robot parameters (what the physics uses, not the nominal model).
        patient: Actual forearm parameters.
        theta0_rad: Initial angle (rad).
        dtheta0_rad_s: Initial velocity (rad/s).
        substeps: RK4 sub-steps per :meth:`step` call (>= 1).
        theta_min_rad: Lower mechanical end stop (rad), or None for none.
        theta_max_rad: Upper mechanical end stop (rad), or None for none.

    Attributes:
        t_s: Simulated time (s).
        theta_rad: Joint angle (rad).
        dtheta_rad_s: Joint velocity (rad/s).
        ddtheta_rad_s2: Joint acceleration (rad/s^2) averaged over the last step
            ((dtheta_end - dtheta_start) / dt), i.e. the "true" acceleration of the paper scenario.
        motor_torque_nm: Motor torque applied during the last step (Nm, at the joint).
    """

    __slots__ = (
        "robot",
        "patient",
        "substeps",
        "theta_min_rad",
        "theta_max_rad",
        "t_s",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "motor_torque_nm",
        "_j_total",
        "_g_total",
        "_b",
        "_fs",
    )

    def __init__(
        self,
        robot: RobotParams,
        patient: PatientParams,
        *,
        theta0_rad: float = 0.0,
        dtheta0_rad_s: float = 0.0,
        substeps: int = 4,
        theta_min_rad: float | None = None,
        theta_max_rad: float | None = None,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.robot = robot
        self.patient = patient
        self.substeps = int(substeps)
        self.theta_min_rad = theta_min_rad
        self.theta_max_rad = theta_max_rad
        self.t_s = 0.0
        self.theta_rad = float(theta0_rad)
        self.dtheta_rad_s = float(dtheta0_rad_s)
        self.ddtheta_rad_s2 = 0.0
        self.motor_torque_nm = 0.0
        self._j_total = robot.j_kgm2 + patient.j_h_kgm2  # (2)
        self._g_total = robot.g_r_nm + patient.g_h_nm  # (4) coefficient of cos(theta)
        self._b = robot.b_nms_per_rad
        self._fs = robot.f_s_nm

    @property
    def j_total_kgm2(self) -> float:
        """Total inertia J_T = J_M + J_R + J_H (kg m^2), eq 2."""
        return self._j_total

    def gravity_torque_nm(self, theta_rad: float) -> float:
        """Total gravity torque T_g (Nm) at ``theta_rad``, eq 4."""
        return self._g_total * math.cos(theta_rad)

    def reaction_torque_nm(self) -> float:
        """The forearm's reaction torque J_H ddtheta + m_H g r_H cos(theta) (Nm): y_k of eq 9."""
        return self.patient.j_h_kgm2 * self.ddtheta_rad_s2 + self.patient.g_h_nm * math.cos(self.theta_rad)

    def step_current(self, current_a: float, dt_s: float, external_torque_nm: float = 0.0) -> None:
        """Advance by ``dt_s`` with motor current ``current_a`` (A): T_m = k_t I (eq 1)."""
        self.step(self.robot.k_t_nm_per_a * current_a, dt_s, external_torque_nm)

    def step(self, motor_torque_nm: float, dt_s: float, external_torque_nm: float = 0.0) -> None:
        """Advance the plant by ``dt_s`` seconds with a constant motor torque (zero-order hold).

        Args:
            motor_torque_nm: Motor torque at the joint (Nm), held over the step.
            dt_s: Step (s), > 0.
            external_torque_nm: Torque the patient (or anything else) applies (Nm).

        Raises:
            NonFiniteError: A non-finite torque was applied; the state is left unchanged.
        """
        u = motor_torque_nm + external_torque_nm
        if not math.isfinite(u) or not dt_s > 0.0:
            raise NonFiniteError(f"plant step with torque {u!r} Nm, dt {dt_s!r} s")
        self.motor_torque_nm = motor_torque_nm
        v_start = self.dtheta_rad_s
        h = dt_s / self.substeps
        for _ in range(self.substeps):
            self._substep(u, h)
        self.ddtheta_rad_s2 = (self.dtheta_rad_s - v_start) / dt_s
        self.t_s += dt_s

    # -- internals ---------------------------------------------------------------------------
    def _accel(self, theta: float, dtheta: float, u: float, fric_sign: float) -> float:
        return (u - self._b * dtheta - self._fs * fric_sign - self._g_total * math.cos(theta)) / self._j_total

    def _substep(self, u: float, h: float, split: bool = True) -> None:
        th = self.theta_rad
        w = self.dtheta_rad_s
        if abs(w) <= _STICK_EPS_RAD_S:
            # At rest: stiction holds unless the driving torque beats F_S.
            drive = u - self._g_total * math.cos(th)
            if abs(drive) <= self._fs:
                self.dtheta_rad_s = 0.0
                return
            s = 1.0 if drive > 0.0 else -1.0
        else:
            s = 1.0 if w > 0.0 else -1.0
        a = self._accel
        k1v = a(th, w, u, s)
        k1x = w
        k2v = a(th + 0.5 * h * k1x, w + 0.5 * h * k1v, u, s)
        k2x = w + 0.5 * h * k1v
        k3v = a(th + 0.5 * h * k2x, w + 0.5 * h * k2v, u, s)
        k3x = w + 0.5 * h * k2v
        k4v = a(th + h * k3x, w + h * k3v, u, s)
        k4x = w + h * k3v
        w_new = w + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        th_new = th + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        if w_new * s < 0.0 and self._fs > 0.0:
            # Velocity reversed inside the sub-step: friction would have flipped. Stop at the
            # crossing (linear interpolation in time), then decide stick/slip there and integrate
            # the rest of the sub-step (without F_S the dynamics are smooth: no split needed).
            frac = w / (w - w_new) if w != w_new else 1.0
            th_new = th + 0.5 * w * frac * h
            w_new = 0.0
            if split and frac < 1.0:
                if self.theta_max_rad is not None and th_new > self.theta_max_rad:
                    th_new = self.theta_max_rad
                elif self.theta_min_rad is not None and th_new < self.theta_min_rad:
                    th_new = self.theta_min_rad
                self.theta_rad = th_new
                self.dtheta_rad_s = 0.0
                self._substep(u, (1.0 - frac) * h, False)
                return
        if self.theta_max_rad is not None and th_new > self.theta_max_rad:
            th_new, w_new = self.theta_max_rad, min(w_new, 0.0)
        elif self.theta_min_rad is not None and th_new < self.theta_min_rad:
            th_new, w_new = self.theta_min_rad, max(w_new, 0.0)
        self.theta_rad = th_new
        self.dtheta_rad_s = w_new
