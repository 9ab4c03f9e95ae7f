"""Reaction torque observer (RTOB), eqs 6-9 of the paper, in the Fig. 3 form.

Continuous form (Fig. 3, velocity pseudo-differentiation instead of an explicit acceleration)::

    tau_rec = g_rec/(s + g_rec) * [ k_tn I + g_rec J_n dtheta - B dtheta - F_S sign(dtheta) ]
              - g_rec J_n dtheta                                                        (6)-(8)
    y_k     = tau_rec - m_R g r_R cos(theta)                                            (9)

Since ``g/(s+g) * g - g = -g s/(s+g)``, this equals the low-passed reaction torque
``g/(s+g) [k_tn I - J_n s dtheta - friction]``, i.e. with nominal = actual parameters and no
patient force, ``tau_rec = LP(J_H ddtheta + m_H g r_H cos(theta) + m_R g r_R cos(theta))`` (eq 8).

Discretisation (stated, and chosen so that the identity above holds *exactly* in discrete time):
the low-pass ``g/(s+g)`` is discretised by backward Euler (s -> (1 - z^-1)/dt)::

    z_k = (z_{k-1} + g dt * u_k) / (1 + g dt)

Then ``LP(u + g J_n w) - g J_n w == LP(u - J_n (w_k - w_{k-1})/dt)`` sample for sample, so the
implicit acceleration is the backward difference of the velocity: exactly the plant's mean
acceleration over the last step. (An exponential/ZOH low-pass with the input at time k would scale
the J_n term by ``g dt a/(1-a)`` = 0.90 at g dt = 0.2: a 10 % J_n error, i.e. ~ -30 % on J_H.)
:func:`lowpass_coefficient` and :class:`Lowpass` expose the same filter so estimators can pass
their regressors through an identical low-pass (phase-consistent regression).

Robot-gravity removal: the literal eq 9 subtracts ``m_R g r_R cos(theta_k)`` *after* the
low-pass, which leaves a phase error of ``g_r (LP(cos) - cos)`` in y_k. By default
(``gravity_removal="filtered"``) we subtract the identically low-passed robot gravity, so that
``y_k = LP(J_H ddtheta + m_H g r_H cos theta)`` exactly (noise-free, nominal = actual);
``gravity_removal="direct"`` is the literal eq 9.

Friction is evaluated by default at the step's mean velocity ``(dtheta_k + dtheta_{k-1})/2``:
the implicit acceleration ``(dtheta_k - dtheta_{k-1})/dt`` belongs to the middle of the step, and
friction at dtheta_k would leave ``-B dt/2 * ddtheta`` in y_k, a -B dt/2 = -0.6 % bias on J_H.

Timing convention: ``update(current_a, theta_rad, dtheta_rad_s)`` at tick k takes the current
that acted during the step (k-1, k] and the angle/velocity measured at k.
"""

from __future__ import annotations

import math

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.core.params import RobotParams
from hil.errors import ConfigError

GRAVITY_REMOVAL_MODES = ("filtered", "direct")
FRICTION_VELOCITY_MODES = ("midpoint", "tick")


def lowpass_coefficient(g_rad_s: float, dt_s: float) -> float:
    """Gain ``c = g dt / (1 + g dt)`` of the backward-Euler low-pass ``z_k = z_{k-1} + c (u_k - z_{k-1})``.

    Args:
        g_rad_s: Cut-off (rad/s), > 0.
        dt_s: Sample period (s), > 0.

    Raises:
        ConfigError: A non-finite or non-positive argument.
    """
    g = v.positive("g_rec_rad_s", g_rad_s, unit="rad/s")
    dt = v.positive("dt_s", dt_s, unit="s")
    return g * dt / (1.0 + g * dt)


class Lowpass:
    """First-order low-pass ``g/(s+g)``, backward Euler: ``z_k = z_{k-1} + c (u_k - z_{k-1})``.

    The first sample initialises the state (``z_0 = u_0``, steady state) unless :meth:`reset`
    gave an explicit value.

    Args:
        g_rad_s: Cut-off (rad/s).
        dt_s: Sample period (s).

    Raises:
        ConfigError: Invalid cut-off or period.
    """

    __slots__ = ("c", "z", "_primed")

    def __init__(self, g_rad_s: float, dt_s: float) -> None:
        self.c = lowpass_coefficient(g_rad_s, dt_s)
        self.z = 0.0
        self._primed = False

    def reset(self, value: float | None = None) -> None:
        """Forget the past; with ``value`` the state starts there, else at the next input."""
        if value is None:
            self.z = 0.0
            self._primed = False
        else:
            self.z = float(value)
            self._primed = True

    @realtime
    def update(self, u: float) -> float:
        """Filter one sample and return the output (same unit as ``u``)."""
        if self._primed:
            self.z += self.c * (u - self.z)
        else:
            self.z = u
            self._primed = True
        return self.z


class Rtob:
    """Reaction torque observer with friction compensation and robot-gravity removal.

    Args:
        nominal: The robot's nominal (identified) parameters: J_n, k_tn, B, F_S, m_R g r_R.
        g_rec_rad_s: Observer cut-off g_rec (rad/s); Table II: 200.
        dt_s: Sample period (s).
        friction_compensation: Subtract ``B dtheta + F_S sign(dtheta)`` inside the filter.
        gravity_removal: ``"filtered"`` (default, phase-consistent) or ``"direct"`` (literal eq 9).
        friction_velocity: ``"midpoint"`` (default): friction at the mean of this and the previous
            velocity sample, i.e. over the same step as the backward-difference acceleration
            (removes a ``-B dt/2`` bias on J_H, -0.6 % at Table II values); ``"tick"``: at dtheta_k.

    Attributes:
        tau_rec_nm: Estimated reaction torque incl. robot gravity (Nm), eq 8.
        y_nm: Modified RTOB output (Nm), eq 9: the estimators' target.
        n_rejected: Samples refused because an input was not finite.

    Raises:
        ConfigError: Invalid cut-off, period or mode.
    """

    __slots__ = (
        "nominal",
        "g_rec_rad_s",
        "dt_s",
        "friction_compensation",
        "gravity_removal",
        "tau_rec_nm",
        "y_nm",
        "n_rejected",
        "_c",
        "_gj",
        "_k_t",
        "_b",
        "_fs",
        "_g_r",
        "_z",
        "_zg",
        "_primed",
        "_filtered_gravity",
        "_midpoint",
        "_w_prev",
    )

    def __init__(
        self,
        nominal: RobotParams,
        g_rec_rad_s: float = 200.0,
        dt_s: float = 0.001,
        friction_compensation: bool = True,
        *,
        gravity_removal: str = "filtered",
        friction_velocity: str = "midpoint",
    ) -> None:
        if not isinstance(nominal, RobotParams):
            raise ConfigError(f"expected RobotParams, got {type(nominal).__name__}", key="rtob.nominal")
        self.nominal = nominal
        self._c = lowpass_coefficient(g_rec_rad_s, dt_s)
        self.g_rec_rad_s = float(g_rec_rad_s)
        self.dt_s = float(dt_s)
        self.friction_compensation = bool(friction_compensation)
        self.gravity_removal = v.one_of("rtob.gravity_removal", gravity_removal, GRAVITY_REMOVAL_MODES)
        self._filtered_gravity = self.gravity_removal == "filtered"
        self._midpoint = (
            v.one_of("rtob.friction_velocity", friction_velocity, FRICTION_VELOCITY_MODES) == "midpoint"
        )
        self._gj = self.g_rec_rad_s * nominal.j_kgm2
        self._k_t = nominal.k_t_nm_per_a
        self._b = nominal.b_nms_per_rad if friction_compensation else 0.0
        self._fs = nominal.f_s_nm if friction_compensation else 0.0
        self._g_r = nominal.g_r_nm
        self.n_rejected = 0
        self.reset()

    def reset(self) -> None:
        """Forget the filter state; the next sample primes it (outputs start at the steady state)."""
        self.tau_rec_nm = 0.0
        self.y_nm = 0.0
        self._z = 0.0
        self._zg = 0.0
        self._w_prev = 0.0
        self._primed = False

    @realtime
    def update(self, current_a: float, theta_rad: float, dtheta_rad_s: float) -> float:
        """Process one sample and return y_k (Nm).

        Args:
            current_a: Motor current that acted over the last step (A, joint-referred via k_tn).
            theta_rad: Measured angle at this tick (rad).
            dtheta_rad_s: Measured/estimated velocity at this tick (rad/s).

        Returns:
            y_k (Nm), eq 9. If an input is not finite the sample is rejected (counted in
            ``n_rejected``), the state is unchanged and the previous y_k is returned.
        """
        if not (math.isfinite(current_a) and math.isfinite(theta_rad) and math.isfinite(dtheta_rad_s)):
            self.n_rejected += 1
            return self.y_nm
        w = dtheta_rad_s
        if self._midpoint and self._primed:
            w = 0.5 * (w + self._w_prev)
        self._w_prev = dtheta_rad_s
        if w > 0.0:
            fric = self._b * w + self._fs
        elif w < 0.0:
            fric = self._b * w - self._fs
        else:
            fric = 0.0
        gjw = self._gj * dtheta_rad_s
        # Input of the low-pass in Fig. 3: k_tn I + g_rec J_n dtheta - friction(dtheta)   (6)
        u = self._k_t * current_a + gjw - fric
        grav_r = self._g_r * math.cos(theta_rad)  # m_R g r_R cos(theta), eq 4/9
        if self._primed:
            self._z += self._c * (u - self._z)
            self._zg += self._c * (grav_r - self._zg)
        else:
            self._z = u
            self._zg = grav_r
            self._primed = True
        # tau_rec = g_rec/(s+g_rec)[...] - g_rec J_n dtheta                                  (8)
        self.tau_rec_nm = self._z - gjw
        # y_k = tau_rec - m_R g r_R cos(theta)                                               (9)
        if self._filtered_gravity:
            self.y_nm = self.tau_rec_nm - self._zg
        else:
            self.y_nm = self.tau_rec_nm - grav_r
        return self.y_nm


__all__ = ["Rtob", "Lowpass", "lowpass_coefficient", "GRAVITY_REMOVAL_MODES", "FRICTION_VELOCITY_MODES"]
