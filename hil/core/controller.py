"""Position controller, passive range-of-motion trajectory and feed-forward (paper Fig. 6).

Fig. 6 of the paper: a PID position controller produces an *acceleration* reference, and the
current reference is ``I_ref = (J_n a_ref + tau_ff) / k_tn``; ``tau_ff`` is the gravity feed-forward
``(m_R g r_R + support * m_H g r_H) cos(theta)`` with the estimated human term.

Per-tick objects (:class:`Pid`, :class:`PassiveRomTrajectory`) have ``__slots__``, do scalar math
only and allocate nothing in ``update``/``evaluate``. Constructors validate their arguments and
raise :class:`~hil.errors.ConfigError` naming the argument and its allowed range. Per-tick calls
raise :class:`~hil.errors.NonFiniteError` (state unchanged) instead of returning a NaN.

Stability: the paper's gains (P = 11200, D = 630) are aggressive for a 1 kHz loop with a one-sample
command delay. Feed the D term from the pseudo-differentiator (``pseudo_diff``, g_vel >= 500 rad/s),
not from the constant-acceleration Kalman filter, which makes the loop unstable at these gains;
see :mod:`hil.core.stability` for the closed-loop modes with each velocity source.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.errors import ConfigError, NonFiniteError

PAPER_KP = 11200.0
"""Table II proportional gain (1/s^2: rad/s^2 of acceleration reference per rad of error)."""
PAPER_KI = 0.0
"""Table II integral gain (1/s^3)."""
PAPER_KD = 630.0
"""Table II derivative gain (1/s: rad/s^2 per rad/s of velocity error)."""


@realtime
def quintic_smoothstep(u: float) -> tuple[float, float, float]:
    """Quintic smoothstep s(u) = 10u^3 - 15u^4 + 6u^5 and its derivatives s'(u), s''(u), with u
    clamped to [0, 1] (rest-to-rest: s' and s'' are 0 at both ends). Allocation-free apart from
    the returned tuple of floats."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    return (
        u2 * u * (10.0 + u * (-15.0 + 6.0 * u)),
        30.0 * u2 * (1.0 + u * (-2.0 + u)),  # hot: ok the 3-tuple result
        u * (60.0 + u * (-180.0 + 120.0 * u)),
    )


class Pid:
    """PID position controller whose output is an acceleration reference (rad/s^2).

    ``a_ref = ddtheta_ref + kp e + I + kd de`` with ``e = theta_ref - theta``,
    ``de = dtheta_ref - dtheta`` (the derivative term uses the *supplied* velocity, so the caller
    chooses the velocity source: a state filter or the drive's velocity), and the integral term
    ``I_k = clamp(I_{k-1} + ki e_k dt, -integral_limit, +integral_limit)`` (rectangular rule,
    clamped contribution: conditional anti-windup by saturation).

    Args:
        kp: Proportional gain (1/s^2), >= 0. Default Table II 11200.
        ki: Integral gain (1/s^3), >= 0. Default Table II 0.
        kd: Derivative gain (1/s), >= 0. Default Table II 630.
        dt_s: Tick period (s), (0, 1].
        integral_limit: Clamp of the integral term's contribution (rad/s^2), >= 0.

    Attributes:
        a_ref_rad_s2: Last output (rad/s^2).
        error_rad: Last position error (rad).
        integral_rad_s2: Present integral contribution (rad/s^2).

    Raises:
        ConfigError: A gain or period out of range.
    """

    __slots__ = (
        "kp",
        "ki",
        "kd",
        "dt_s",
        "integral_limit",
        "a_ref_rad_s2",
        "error_rad",
        "integral_rad_s2",
        "_ki_dt",
    )

    def __init__(
        self,
        kp: float = PAPER_KP,
        ki: float = PAPER_KI,
        kd: float = PAPER_KD,
        dt_s: float = 0.001,
        integral_limit: float = 100.0,
    ) -> None:
        self.kp = v.in_range("controller.kp", kp, 0.0, 1e8, unit="1/s^2")
        self.ki = v.in_range("controller.ki", ki, 0.0, 1e10, unit="1/s^3")
        self.kd = v.in_range("controller.kd", kd, 0.0, 1e6, unit="1/s")
        self.dt_s = v.in_range("controller.dt_s", dt_s, 0.0, 1.0, lo_open=True, unit="s")
        self.integral_limit = v.in_range(
            "controller.integral_limit", integral_limit, 0.0, 1e6, unit="rad/s^2"
        )
        self._ki_dt = self.ki * self.dt_s
        self.a_ref_rad_s2 = 0.0
        self.error_rad = 0.0
        self.integral_rad_s2 = 0.0

    def reset(self) -> None:
        """Zero the integral and the last output."""
        self.a_ref_rad_s2 = 0.0
        self.error_rad = 0.0
        self.integral_rad_s2 = 0.0

    @realtime
    def update(
        self,
        theta_ref_rad: float,
        dtheta_ref_rad_s: float,
        theta_rad: float,
        dtheta_rad_s: float,
        ddtheta_ref_rad_s2: float = 0.0,
    ) -> float:
        """One controller tick.

        Args:
            theta_ref_rad: Reference angle (rad).
            dtheta_ref_rad_s: Reference velocity (rad/s).
            theta_rad: Fed-back angle (rad).
            dtheta_rad_s: Fed-back velocity (rad/s).
            ddtheta_ref_rad_s2: Reference acceleration, added as feed-forward (rad/s^2).

        Returns:
            The acceleration reference a_ref (rad/s^2).

        Raises:
            NonFiniteError: An input (hence the output) is NaN/inf; integral and output unchanged.
        """
        e = theta_ref_rad - theta_rad
        i = self.integral_rad_s2 + self._ki_dt * e
        lim = self.integral_limit
        if i > lim:
            i = lim
        elif i < -lim:
            i = -lim
        a = ddtheta_ref_rad_s2 + self.kp * e + i + self.kd * (dtheta_ref_rad_s - dtheta_rad_s)
        if not math.isfinite(a) or not math.isfinite(i):
            raise NonFiniteError(  # hot: ok the fault path: a non-finite PID output ends the exercise
                f"PID output {a!r} from ref ({theta_ref_rad!r}, {dtheta_ref_rad_s!r}, {ddtheta_ref_rad_s2!r}) "
                f"and feedback ({theta_rad!r}, {dtheta_rad_s!r})"
            )
        self.integral_rad_s2 = i
        self.error_rad = e
        self.a_ref_rad_s2 = a
        return a


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """YAML section ``controller:`` (gains; defaults are Table II).

    Raises:
        ConfigError: Out-of-range gains or unknown keys (naming the source file).
    """

    kp: float = PAPER_KP
    ki: float = PAPER_KI
    kd: float = PAPER_KD
    integral_limit: float = 100.0

    def __post_init__(self) -> None:
        Pid(self.kp, self.ki, self.kd, 0.001, self.integral_limit)  # validates

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> ControllerConfig:
        """Build from a mapping, rejecting unknown keys."""
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"expected a mapping, got {type(data).__name__}", key="controller", source=source
            )
        allowed = ("kp", "ki", "kd", "integral_limit")
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {unknown}", key="controller", allowed=", ".join(allowed), source=source
            )
        try:
            return cls(**dict(data))
        except ConfigError as err:
            raise (err.with_source(source) if source else err) from None

    def make_pid(self, dt_s: float) -> Pid:
        """A :class:`Pid` with these gains at tick period ``dt_s``."""
        return Pid(self.kp, self.ki, self.kd, dt_s, self.integral_limit)


class PassiveRomTrajectory:
    """Sinusoidal passive range-of-motion exercise with smooth start and stop.

    ``theta_ref(t) = centre + A(t) sin(2 pi t / period)`` for ``0 <= t <= T = repetitions * period``,
    and ``theta_ref = centre`` (at rest) before 0 and after T. The amplitude envelope A(t) rises
    from 0 to ``amplitude`` over the first ``ramp_s`` seconds and falls back to 0 over the last
    ``ramp_s`` seconds with the quintic smoothstep ``s(u) = 10u^3 - 15u^4 + 6u^5`` (s, s', s''
    vanish at both ends), so theta_ref, its velocity AND its acceleration are continuous
    everywhere, including t = 0 and t = T, when ``ramp_s > 0``. ``ramp_s = 0`` gives the plain
    sinusoid (velocity jumps at the start and end; the paper's scenario). Derivatives are analytic.

    Args:
        amplitude_rad: Peak amplitude (rad), (0, 1.5].
        period_s: Period of one repetition (s), [0.2, 600].
        centre_rad: Centre angle (rad, 0 = forearm horizontal), [-1.6, 1.6].
        ramp_s: Ramp-in and ramp-out duration (s), >= 0 with 2 ramp_s <= repetitions * period.
        repetitions: Number of full periods, [1, 100000].

    Attributes:
        theta_ref_rad, dtheta_ref_rad_s, ddtheta_ref_rad_s2: Reference at the last evaluate().
        repetitions_done: Completed repetitions (0..repetitions).
        done: True once t >= repetitions * period.
        total_s: repetitions * period (s).

    Raises:
        ConfigError: An argument out of range.
    """

    kind = "passive_rom"
    __slots__ = (
        "amplitude_rad",
        "period_s",
        "centre_rad",
        "ramp_s",
        "repetitions",
        "total_s",
        "theta_ref_rad",
        "dtheta_ref_rad_s",
        "ddtheta_ref_rad_s2",
        "repetitions_done",
        "done",
        "_w",
        "_inv_ramp",
    )

    def __init__(
        self,
        amplitude_rad: float,
        period_s: float,
        centre_rad: float = 0.0,
        ramp_s: float = 1.0,
        repetitions: int = 1,
    ) -> None:
        self.amplitude_rad = v.in_range(
            "exercise.amplitude_rad", amplitude_rad, 0.0, 1.5, lo_open=True, unit="rad"
        )
        self.period_s = v.in_range("exercise.period_s", period_s, 0.2, 600.0, unit="s")
        self.centre_rad = v.in_range("exercise.centre_rad", centre_rad, -1.6, 1.6, unit="rad")
        self.repetitions = v.integer("exercise.repetitions", repetitions, 1, 100000)
        self.total_s = self.repetitions * self.period_s
        self.ramp_s = v.in_range("exercise.ramp_s", ramp_s, 0.0, 0.5 * self.total_s, unit="s")
        self._w = 2.0 * math.pi / self.period_s
        self._inv_ramp = 1.0 / self.ramp_s if self.ramp_s > 0.0 else 0.0
        self.theta_ref_rad = self.centre_rad
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0
        self.repetitions_done = 0
        self.done = False

    @property
    def rom_min_rad(self) -> float:
        """Lowest reference angle (rad)."""
        return self.centre_rad - self.amplitude_rad

    @property
    def rom_max_rad(self) -> float:
        """Highest reference angle (rad)."""
        return self.centre_rad + self.amplitude_rad

    @realtime
    def evaluate(self, t_s: float) -> None:
        """Set the reference attributes for exercise time ``t_s`` (s since the start).

        Raises:
            NonFiniteError: ``t_s`` is NaN or infinite (attributes unchanged).
        """
        if not math.isfinite(t_s):
            raise NonFiniteError(f"trajectory evaluated at t = {t_s!r} s")  # hot: ok fault path
        total = self.total_s
        if t_s <= 0.0 or t_s >= total:
            self.theta_ref_rad = self.centre_rad
            self.dtheta_ref_rad_s = 0.0
            self.ddtheta_ref_rad_s2 = 0.0
            self.done = t_s >= total
            self.repetitions_done = self.repetitions if self.done else 0
            return
        amp = self.amplitude_rad
        # Envelope A, A', A'' (quintic smoothstep ramps).
        ramp = self.ramp_s
        if ramp > 0.0 and t_s < ramp:
            u = t_s * self._inv_ramp
            sgn = 1.0
        elif ramp > 0.0 and t_s > total - ramp:
            u = (total - t_s) * self._inv_ramp
            sgn = -1.0
        else:
            u = -1.0
            sgn = 0.0
        if u >= 0.0:
            u2 = u * u
            env = amp * u2 * u * (10.0 + u * (-15.0 + 6.0 * u))
            denv = sgn * amp * self._inv_ramp * 30.0 * u2 * (1.0 + u * (-2.0 + u))
            ddenv = amp * self._inv_ramp * self._inv_ramp * u * (60.0 + u * (-180.0 + 120.0 * u))
        else:
            env = amp
            denv = 0.0
            ddenv = 0.0
        w = self._w
        ph = w * t_s
        s = math.sin(ph)
        c = math.cos(ph)
        self.theta_ref_rad = self.centre_rad + env * s
        self.dtheta_ref_rad_s = denv * s + env * w * c
        self.ddtheta_ref_rad_s2 = ddenv * s + 2.0 * denv * w * c - env * w * w * s
        self.repetitions_done = int(t_s / self.period_s)
        self.done = False


def current_reference_a(
    acc_ref_rad_s2: float, j_model_kgm2: float, k_tn_nm_per_a: float, tau_ff_nm: float
) -> float:
    """Motor current reference of Fig. 6: ``I_ref = (J_model a_ref + tau_ff) / k_tn`` (A).

    Args:
        acc_ref_rad_s2: Acceleration reference from the PID (rad/s^2).
        j_model_kgm2: Inertia the controller assumes (J_n, or J_n + estimated J_H) (kg m^2).
        k_tn_nm_per_a: Nominal torque constant (Nm/A), > 0 (validated by RobotParams).
        tau_ff_nm: Feed-forward torque (Nm), e.g. :func:`gravity_feedforward_nm`.

    Raises:
        NonFiniteError: The result is NaN/inf (an input was non-finite, or k_tn = 0).
    """
    try:
        i = (j_model_kgm2 * acc_ref_rad_s2 + tau_ff_nm) / k_tn_nm_per_a
    except ZeroDivisionError:
        raise NonFiniteError("current reference with k_tn = 0") from None
    if not math.isfinite(i):
        raise NonFiniteError(
            f"current reference {i!r} A from a_ref={acc_ref_rad_s2!r}, J={j_model_kgm2!r}, tau_ff={tau_ff_nm!r}"
        )
    return i


def gravity_feedforward_nm(theta_rad: float, g_r_nm: float, g_h_nm: float, support: float) -> float:
    """Gravity feed-forward ``(g_r + support * g_h) cos(theta)`` (Nm).

    Args:
        theta_rad: Joint angle (rad, 0 = horizontal).
        g_r_nm: Robot gravity coefficient m_R g r_R (Nm).
        g_h_nm: Estimated human gravity coefficient m_H g r_H (Nm).
        support: Fraction of the human gravity to compensate, 0..1 (the supervisor ramps and
            validates it; not re-checked here).

    Raises:
        NonFiniteError: The result is NaN/inf.
    """
    tau = (g_r_nm + support * g_h_nm) * math.cos(theta_rad)
    if not math.isfinite(tau):
        raise NonFiniteError(
            f"gravity feed-forward {tau!r} Nm from theta={theta_rad!r}, g_r={g_r_nm!r}, g_h={g_h_nm!r}, "
            f"support={support!r}"
        )
    return tau


__all__ = [
    "PAPER_KP",
    "PAPER_KI",
    "PAPER_KD",
    "Pid",
    "ControllerConfig",
    "PassiveRomTrajectory",
    "current_reference_a",
    "gravity_feedforward_nm",
]
