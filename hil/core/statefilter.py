"""State filters: theta, dtheta, ddtheta from a quantized, noisy encoder angle.

Every filter takes one angle sample per tick (``update(theta_meas_rad)``) and exposes
``theta_rad``, ``dtheta_rad_s`` and ``ddtheta_rad_s2``. The per-tick code is scalar pure Python,
allocation-free, with ``__slots__``; numpy/scipy are used only at construction (design) and for
analysis (:meth:`StateFilter.linear_model`, :func:`frequency_response`).

Kinds (see :func:`make_state_filter`):

``"kalman_ca"``
    Constant-acceleration Kalman filter, state x = [theta, dtheta, ddtheta], designed with filterpy::

        F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]      H = [1, 0, 0]
        Q = filterpy.common.Q_discrete_white_noise(dim=3, dt=dt, var=accel_change_var)
        R = meas_std_rad^2

    i.e. the piecewise-constant white-jerk model (Bar-Shalom p. 274): the acceleration changes by a
    random amount of variance ``accel_change_var`` ((rad/s^2)^2) each tick. The per-tick code is
    filterpy's ``predict(); update(z)`` written out on the six distinct covariance entries; it
    matches ``filterpy.kalman.KalmanFilter`` to 1e-9 (tests/test_core_statefilter.py).

    Bandwidth: in the continuous limit the steady-state filter is a type-3 tracking loop whose
    characteristic polynomial is the 3rd-order Butterworth s^3 + 2 w_c s^2 + 2 w_c^2 s + w_c^3 with
    ``w_c = (q_c / r_c)^(1/6)``, ``q_c = accel_change_var / dt`` (jerk PSD), ``r_c = R dt``; so
    ``accel_change_var = (2 pi bandwidth_hz)^6 R dt^2``; pass ``bandwidth_hz`` instead of
    ``accel_change_var`` to design by bandwidth. Relative to the true derivatives (continuous
    limit): theta_hat/theta = (2 w_c s^2 + 2 w_c^2 s + w_c^3)/D(s) and
    dtheta_hat/(s theta) = (2 w_c^2 s + w_c^3)/D(s) have no first-order lag (zero delay at low
    frequency) but a resonant peak near w_c (velocity gain 1.6 at 0.8 w_c, phase lead below w_c),
    while ddtheta_hat/(s^2 theta) = w_c^3/D(s) is a Butterworth low-pass with group delay
    2/w_c (12.7 ms at the default 25 Hz). The velocity peak is what matters for stability when the
    Kalman velocity feeds a D term (see :mod:`hil.core.stability`).

``"kalman_ca_ss"``
    The same filter with its steady-state gain (an alpha-beta-gamma filter): identical design
    parameters, gains from the discrete algebraic Riccati equation (scipy), 10 multiply-adds per
    tick, exactly linear time-invariant (the model :mod:`hil.core.stability` analyses).

``"pseudo_diff"``
    Pseudo-differentiator g s / (s + g), cascaded: dtheta = PD_gv(theta), ddtheta = PD_ga(dtheta);
    theta is passed through unfiltered. Each stage is discretised as
    ``v_k = p v_{k-1} + c (u_k - u_{k-1})`` with, per ``discretization``:

    - ``"matched"`` (default): pole matched, p = exp(-g dt), c = (1 - p)/dt;
    - ``"tustin"``: p = (2 - g dt)/(2 + g dt), c = 2 g/(2 + g dt);
    - ``"backward_euler"``: p = 1/(1 + g dt), c = g/(1 + g dt).

    All three are exact for a ramp input (unit DC gain of the derivative). Lag: each stage is a
    first-order low-pass on the true derivative, group delay 1/g at low frequency (exactly
    dt/2 + p dt/(1 - p) for the discrete stage), so the velocity lags by about 1/g_vel and the
    acceleration by 1/g_vel + 1/g_acc (defaults 500 and 200 rad/s: 2.04 ms and 7.06 ms); -3 dB
    bandwidth of each stage about g/(2 pi) Hz. Noise: white angle noise of std sigma gives
    velocity noise sigma * c * sqrt(2/(1 + p)) (439 sigma / s at g = 500: 4.8 mrad/s for the
    default encoder's quantization) and much more on the acceleration (0.94 rad/s^2 RMS with the
    defaults; the Kalman filter at 25 Hz gives 0.06 rad/s^2), so prefer ``kalman_ca`` for the
    acceleration regressor and ``pseudo_diff`` for the controller's D term (hil/core/stability.py).

Non-finite input: ``update(nan)`` raises :class:`~hil.errors.NonFiniteError` and leaves the state
unchanged; a missing sample (lost TPDO) is handled by :meth:`StateFilter.coast`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.errors import ConfigError, NonFiniteError

DEFAULT_ENCODER_STEP_RAD = 2.0 * math.pi / (3200 * 4 * 13)
"""Angle quantum of the reference encoder: 3200 lines, x4 quadrature, 13:1 gear (rad)."""

DEFAULT_MEAS_STD_RAD = DEFAULT_ENCODER_STEP_RAD / math.sqrt(12.0)
"""Standard deviation of uniform quantization noise for :data:`DEFAULT_ENCODER_STEP_RAD` (rad)."""

KINDS = ("kalman_ca", "kalman_ca_ss", "pseudo_diff")
"""Filter kinds accepted by :func:`make_state_filter`."""

DISCRETIZATIONS = ("matched", "tustin", "backward_euler")


@dataclass(frozen=True)
class LinearFilterModel:
    """Discrete LTI model of a state filter: w+ = a w + b z,  y = c w + d z.

    Input z is the measured angle (rad); outputs y = [theta, dtheta, ddtheta]. Shapes:
    a (n, n), b (n, 1), c (3, n), d (3, 1).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dt_s: float


class StateFilter(ABC):
    """Common interface. Attributes (updated in place by :meth:`update`):

    Attributes:
        kind: Filter kind name.
        dt_s: Sample period (s).
        theta_rad: Angle estimate (rad).
        dtheta_rad_s: Velocity estimate (rad/s).
        ddtheta_rad_s2: Acceleration estimate (rad/s^2).
    """

    __slots__ = ("kind", "dt_s", "theta_rad", "dtheta_rad_s", "ddtheta_rad_s2")

    def __init__(self, kind: str, dt_s: float) -> None:
        self.kind = kind
        self.dt_s = v.in_range("state_filter.dt_s", dt_s, 0.0, 1.0, lo_open=True, unit="s")
        self.theta_rad = 0.0
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0

    @abstractmethod
    @realtime
    def update(self, theta_meas_rad: float) -> None:
        """Consume one angle sample (rad) taken dt_s after the previous one.

        Raises:
            NonFiniteError: ``theta_meas_rad`` is NaN or infinite (state unchanged).
        """

    @abstractmethod
    @realtime
    def coast(self) -> None:
        """Advance one tick without a measurement (lost sample): predict only."""

    @abstractmethod
    def reset(self, theta0_rad: float) -> None:
        """Restart at rest at ``theta0_rad`` (rad): dtheta = ddtheta = 0.

        Raises:
            NonFiniteError: ``theta0_rad`` is not finite.
        """

    @abstractmethod
    def linear_model(self) -> LinearFilterModel:
        """The filter as a discrete LTI system (steady state for Kalman kinds)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Design parameters as a plain dict (for logs and JSON headers)."""


@realtime
def _check_meas(theta_meas_rad: float, kind: str) -> None:
    if not math.isfinite(theta_meas_rad):
        raise NonFiniteError(
            f"state filter {kind}: non-finite angle sample {theta_meas_rad!r}"
        )  # hot: ok fault path


# ------------------------------------------------------------------------------------------------
# Kalman design (numpy/filterpy, construction time only)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KalmanDesign:
    """Matrices of the constant-acceleration Kalman filter (numpy, design time only).

    Attributes:
        dt_s: Sample period (s).
        meas_std_rad: Measurement noise standard deviation (rad); R = meas_std_rad^2.
        accel_change_var: ``var`` passed to ``Q_discrete_white_noise`` ((rad/s^2)^2 per tick).
        f: State transition (3, 3).
        h: Measurement row (1, 3).
        q: Process noise covariance (3, 3).
        r: Measurement noise variance (rad^2).
    """

    dt_s: float
    meas_std_rad: float
    accel_change_var: float
    f: np.ndarray = field(repr=False)
    h: np.ndarray = field(repr=False)
    q: np.ndarray = field(repr=False)
    r: float

    @property
    def bandwidth_hz(self) -> float:
        """Continuous-limit Butterworth radius (q_c/r_c)^(1/6) / 2 pi (Hz)."""
        w = (self.accel_change_var / (self.r * self.dt_s**2)) ** (1.0 / 6.0)
        return w / (2.0 * math.pi)

    def steady_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Steady-state (prior covariance, posterior covariance, gain K (3,)) from the DARE."""
        from scipy.linalg import solve_discrete_are

        p_prior = solve_discrete_are(self.f.T, self.h.T, self.q, np.array([[self.r]]))
        # Polish with the Riccati recursion itself so the result is its floating-point fixed point
        # (the per-tick filter started here then stays put to ~1e-12 instead of drifting ~1e-8).
        for _ in range(500):
            s = (self.h @ p_prior @ self.h.T).item() + self.r
            k = (p_prior @ self.h.T) / s
            p_post = p_prior - k @ (self.h @ p_prior)
            p_prior = self.f @ p_post @ self.f.T + self.q
            p_prior = 0.5 * (p_prior + p_prior.T)
        s = (self.h @ p_prior @ self.h.T).item() + self.r
        k = (p_prior @ self.h.T).ravel() / s
        p_post = p_prior - np.outer(k, self.h @ p_prior)
        return p_prior, 0.5 * (p_post + p_post.T), k

    def make_filterpy(self, theta0_rad: float, p0: np.ndarray) -> Any:
        """A ``filterpy.kalman.KalmanFilter`` with this design (the reference implementation)."""
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.x = np.array([[theta0_rad], [0.0], [0.0]])
        kf.F = self.f.copy()
        kf.H = self.h.copy()
        kf.Q = self.q.copy()
        kf.R = np.array([[self.r]])
        kf.P = np.array(p0, dtype=float).copy()
        return kf


def design_kalman_ca(
    dt_s: float,
    *,
    meas_std_rad: float = DEFAULT_MEAS_STD_RAD,
    accel_change_var: float | None = None,
    bandwidth_hz: float | None = None,
) -> KalmanDesign:
    """Design the constant-acceleration Kalman filter with filterpy.

    Args:
        dt_s: Sample period (s).
        meas_std_rad: Angle measurement noise std (rad), > 0 (quantization: step/sqrt(12)).
        accel_change_var: Process noise ``var`` of ``Q_discrete_white_noise`` ((rad/s^2)^2 per
            tick). Exclusive with ``bandwidth_hz``.
        bandwidth_hz: Design by bandwidth instead: accel_change_var = (2 pi f)^6 R dt^2.
            Default 25 Hz if neither is given.

    Raises:
        ConfigError: Out-of-range or conflicting parameters.
    """
    from filterpy.common import Q_discrete_white_noise

    dt = v.in_range("state_filter.dt_s", dt_s, 0.0, 1.0, lo_open=True, unit="s")
    std = v.in_range("state_filter.meas_std_rad", meas_std_rad, 0.0, 1.0, lo_open=True, unit="rad")
    r = std * std
    if accel_change_var is not None and bandwidth_hz is not None:
        raise ConfigError(
            "give accel_change_var or bandwidth_hz, not both",
            key="state_filter.bandwidth_hz",
            allowed="one of accel_change_var, bandwidth_hz",
        )
    if accel_change_var is None:
        nyq = 0.5 / dt
        bw = 25.0 if bandwidth_hz is None else bandwidth_hz
        bw = v.in_range("state_filter.bandwidth_hz", bw, 0.0, nyq, lo_open=True, hi_open=True, unit="Hz")
        accel_change_var = (2.0 * math.pi * bw) ** 6 * r * dt * dt
    var = v.in_range(
        "state_filter.accel_change_var", accel_change_var, 0.0, 1e30, lo_open=True, unit="(rad/s^2)^2"
    )
    f = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    h = np.array([[1.0, 0.0, 0.0]])
    q = np.asarray(Q_discrete_white_noise(dim=3, dt=dt, var=var), dtype=float)
    return KalmanDesign(dt_s=dt, meas_std_rad=std, accel_change_var=var, f=f, h=h, q=q, r=r)


def _initial_cov(design: KalmanDesign, initial_cov: Any) -> np.ndarray:
    if isinstance(initial_cov, str):
        v.one_of("state_filter.initial_cov", initial_cov, ("steady",))
        return design.steady_state()[1]
    try:
        vals = [float(x) for x in initial_cov]
    except TypeError:
        raise ConfigError(
            f"expected 'steady' or 3 variances, got {initial_cov!r}",
            key="state_filter.initial_cov",
            allowed="'steady' or [var_theta rad^2, var_dtheta (rad/s)^2, var_ddtheta (rad/s^2)^2]",
        ) from None
    if len(vals) != 3:
        raise ConfigError(
            f"expected 3 variances, got {len(vals)}",
            key="state_filter.initial_cov",
            allowed="'steady' or [var_theta, var_dtheta, var_ddtheta]",
        )
    for i, x in enumerate(vals):
        v.in_range(f"state_filter.initial_cov[{i}]", x, 0.0, 1e30, lo_open=True)
    return np.diag(vals)


# ------------------------------------------------------------------------------------------------
# Kalman CA, time-varying (matches filterpy)
# ------------------------------------------------------------------------------------------------
class KalmanCaFilter(StateFilter):
    """Constant-acceleration Kalman filter, scalar per-tick implementation of filterpy's
    ``KalmanFilter.predict(); update(z)`` (see module docstring).

    Args:
        dt_s: Sample period (s).
        meas_std_rad: Measurement noise std (rad).
        accel_change_var: Process noise variance per tick ((rad/s^2)^2), or
        bandwidth_hz: design bandwidth (Hz) (exclusive; default 25 Hz).
        initial_cov: ``"steady"`` (steady-state posterior covariance, default) or three variances
            [rad^2, (rad/s)^2, (rad/s^2)^2] for a diagonal P0 after :meth:`reset`.

    Attributes:
        design: The :class:`KalmanDesign`.
        var_theta, var_dtheta, var_ddtheta: Current posterior variances.
        n_coasted: Number of ticks advanced without a measurement.

    Raises:
        ConfigError: Invalid parameters.
    """

    __slots__ = (
        "design",
        "_p0",
        "_dt",
        "_h",
        "_q00",
        "_q01",
        "_q02",
        "_q11",
        "_q12",
        "_q22",
        "_r",
        "_p00",
        "_p01",
        "_p02",
        "_p11",
        "_p12",
        "_p22",
        "n_coasted",
    )

    def __init__(
        self,
        dt_s: float,
        *,
        meas_std_rad: float = DEFAULT_MEAS_STD_RAD,
        accel_change_var: float | None = None,
        bandwidth_hz: float | None = None,
        initial_cov: Any = "steady",
    ) -> None:
        super().__init__("kalman_ca", dt_s)
        self.design = design_kalman_ca(
            self.dt_s, meas_std_rad=meas_std_rad, accel_change_var=accel_change_var, bandwidth_hz=bandwidth_hz
        )
        p0 = _initial_cov(self.design, initial_cov)
        self._p0 = tuple(float(x) for x in (p0[0, 0], p0[0, 1], p0[0, 2], p0[1, 1], p0[1, 2], p0[2, 2]))
        q = self.design.q
        self._dt = self.dt_s
        self._h = 0.5 * self.dt_s * self.dt_s
        self._q00, self._q01, self._q02 = float(q[0, 0]), float(q[0, 1]), float(q[0, 2])
        self._q11, self._q12, self._q22 = float(q[1, 1]), float(q[1, 2]), float(q[2, 2])
        self._r = self.design.r
        self.n_coasted = 0
        self.reset(0.0)

    @property
    def var_theta(self) -> float:
        """Posterior variance of theta (rad^2)."""
        return self._p00

    @property
    def var_dtheta(self) -> float:
        """Posterior variance of dtheta ((rad/s)^2)."""
        return self._p11

    @property
    def var_ddtheta(self) -> float:
        """Posterior variance of ddtheta ((rad/s^2)^2)."""
        return self._p22

    def covariance(self) -> np.ndarray:
        """The full 3x3 posterior covariance (allocates; not for the tick)."""
        a, b, c, d, e, f = self._p00, self._p01, self._p02, self._p11, self._p12, self._p22
        return np.array([[a, b, c], [b, d, e], [c, e, f]])

    def reset(self, theta0_rad: float) -> None:
        _check_meas(theta0_rad, self.kind)
        self.theta_rad = float(theta0_rad)
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0
        self._p00, self._p01, self._p02, self._p11, self._p12, self._p22 = self._p0
        self.n_coasted = 0

    @realtime
    def _predict(self) -> None:
        # x = F x
        dt = self._dt
        h = self._h
        x2 = self.ddtheta_rad_s2
        x1 = self.dtheta_rad_s
        self.theta_rad = self.theta_rad + dt * x1 + h * x2
        self.dtheta_rad_s = x1 + dt * x2
        # P = F P F' + Q, on the six distinct entries. Rows of F P:
        p00, p01, p02 = self._p00, self._p01, self._p02  # in threes: compiled without building a tuple
        p11, p12, p22 = self._p11, self._p12, self._p22
        r00 = p00 + dt * p01 + h * p02
        r01 = p01 + dt * p11 + h * p12
        r02 = p02 + dt * p12 + h * p22
        r11 = p11 + dt * p12
        r12 = p12 + dt * p22
        self._p00 = r00 + dt * r01 + h * r02 + self._q00
        self._p01 = r01 + dt * r02 + self._q01
        self._p02 = r02 + self._q02
        self._p11 = r11 + dt * r12 + self._q11
        self._p12 = r12 + self._q12
        self._p22 = p22 + self._q22

    @realtime
    def update(self, theta_meas_rad: float) -> None:
        _check_meas(theta_meas_rad, self.kind)
        self._predict()
        # S = H P H' + R; K = P H' / S; y = z - H x; x = x + K y
        p00, p01, p02 = self._p00, self._p01, self._p02
        r = self._r
        s = p00 + r
        k0 = p00 / s
        k1 = p01 / s
        k2 = p02 / s
        y = theta_meas_rad - self.theta_rad
        self.theta_rad += k0 * y
        self.dtheta_rad_s += k1 * y
        self.ddtheta_rad_s2 += k2 * y
        # P = (I - K H) P (I - K H)' + K R K'  ==  P - p0 p0' / S (first row/column with the
        # cancellation-free form p0j * R / S).
        rs = r / s
        self._p00 = p00 * rs
        self._p01 = p01 * rs
        self._p02 = p02 * rs
        self._p11 -= k1 * p01
        self._p12 -= k1 * p02
        self._p22 -= k2 * p02

    @realtime
    def coast(self) -> None:
        self._predict()
        self.n_coasted += 1

    def linear_model(self) -> LinearFilterModel:
        _, _, k = self.design.steady_state()
        return _kalman_linear_model(self.design, k)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "dt_s": self.dt_s,
            "meas_std_rad": self.design.meas_std_rad,
            "accel_change_var": self.design.accel_change_var,
            "bandwidth_hz": self.design.bandwidth_hz,
        }


def _kalman_linear_model(design: KalmanDesign, k: np.ndarray) -> LinearFilterModel:
    # x_k = (I - K H) F x_{k-1} + K z_k ; state w_k = x_{k-1}; output y_k = x_k.
    a = (np.eye(3) - np.outer(k, design.h)) @ design.f
    b = k.reshape(3, 1)
    return LinearFilterModel(a=a, b=b, c=a.copy(), d=b.copy(), dt_s=design.dt_s)


# ------------------------------------------------------------------------------------------------
# Kalman CA, steady-state gain (alpha-beta-gamma)
# ------------------------------------------------------------------------------------------------
class KalmanCaSteadyFilter(StateFilter):
    """Constant-acceleration Kalman filter with its steady-state gain (alpha-beta-gamma form).

    Same arguments as :class:`KalmanCaFilter` except ``initial_cov``.

    Attributes:
        gain: Steady-state Kalman gain (k_theta, k_dtheta, k_ddtheta).
    """

    __slots__ = ("design", "gain", "_dt", "_h", "_k0", "_k1", "_k2", "n_coasted")

    def __init__(
        self,
        dt_s: float,
        *,
        meas_std_rad: float = DEFAULT_MEAS_STD_RAD,
        accel_change_var: float | None = None,
        bandwidth_hz: float | None = None,
    ) -> None:
        super().__init__("kalman_ca_ss", dt_s)
        self.design = design_kalman_ca(
            self.dt_s, meas_std_rad=meas_std_rad, accel_change_var=accel_change_var, bandwidth_hz=bandwidth_hz
        )
        _, _, k = self.design.steady_state()
        self.gain = (float(k[0]), float(k[1]), float(k[2]))
        self._k0, self._k1, self._k2 = self.gain
        self._dt = self.dt_s
        self._h = 0.5 * self.dt_s * self.dt_s
        self.n_coasted = 0

    def reset(self, theta0_rad: float) -> None:
        _check_meas(theta0_rad, self.kind)
        self.theta_rad = float(theta0_rad)
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0
        self.n_coasted = 0

    @realtime
    def update(self, theta_meas_rad: float) -> None:
        _check_meas(theta_meas_rad, self.kind)
        a = self.ddtheta_rad_s2
        w = self.dtheta_rad_s
        th = self.theta_rad + self._dt * w + self._h * a
        w = w + self._dt * a
        y = theta_meas_rad - th
        self.theta_rad = th + self._k0 * y
        self.dtheta_rad_s = w + self._k1 * y
        self.ddtheta_rad_s2 = a + self._k2 * y

    @realtime
    def coast(self) -> None:
        a = self.ddtheta_rad_s2
        self.theta_rad += self._dt * self.dtheta_rad_s + self._h * a
        self.dtheta_rad_s += self._dt * a
        self.n_coasted += 1

    def linear_model(self) -> LinearFilterModel:
        return _kalman_linear_model(self.design, np.array(self.gain))

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "dt_s": self.dt_s,
            "meas_std_rad": self.design.meas_std_rad,
            "accel_change_var": self.design.accel_change_var,
            "bandwidth_hz": self.design.bandwidth_hz,
            "gain": list(self.gain),
        }


# ------------------------------------------------------------------------------------------------
# Pseudo-differentiator
# ------------------------------------------------------------------------------------------------
def pseudo_diff_coefficients(
    g_rad_s: float, dt_s: float, discretization: str = "matched"
) -> tuple[float, float]:
    """(p, c) of the discrete stage v_k = p v_{k-1} + c (u_k - u_{k-1}) for g s/(s+g).

    Raises:
        ConfigError: Unknown discretization, or g dt >= 2 with ``"tustin"`` (pole <= -1... ringing).
    """
    v.one_of("state_filter.discretization", discretization, DISCRETIZATIONS)
    gdt = g_rad_s * dt_s
    if discretization == "matched":
        p = math.exp(-gdt)
        return p, (1.0 - p) / dt_s
    if discretization == "tustin":
        if gdt >= 2.0:
            raise ConfigError(
                f"g*dt = {gdt:g} >= 2 gives a non-positive Tustin pole (ringing)",
                key="state_filter.g_rad_s",
                allowed=f"< {2.0 / dt_s:g} rad/s with tustin",
            )
        return (2.0 - gdt) / (2.0 + gdt), 2.0 * g_rad_s / (2.0 + gdt)
    return 1.0 / (1.0 + gdt), g_rad_s / (1.0 + gdt)


class PseudoDiffFilter(StateFilter):
    """Cascaded pseudo-differentiator (see module docstring).

    Args:
        dt_s: Sample period (s).
        g_vel_rad_s: Cut-off of the velocity stage g_v (rad/s), default 500.
        g_acc_rad_s: Cut-off of the acceleration stage g_a (rad/s), default 200.
        discretization: ``"matched"`` (default), ``"tustin"`` or ``"backward_euler"``.

    Raises:
        ConfigError: Invalid parameters.
    """

    __slots__ = (
        "g_vel_rad_s",
        "g_acc_rad_s",
        "discretization",
        "_pv",
        "_cv",
        "_pa",
        "_ca",
        "_z_prev",
        "n_coasted",
    )

    def __init__(
        self,
        dt_s: float,
        *,
        g_vel_rad_s: float = 500.0,
        g_acc_rad_s: float = 200.0,
        discretization: str = "matched",
    ) -> None:
        super().__init__("pseudo_diff", dt_s)
        hi = 20.0 / self.dt_s
        self.g_vel_rad_s = v.in_range(
            "state_filter.g_vel_rad_s", g_vel_rad_s, 0.0, hi, lo_open=True, unit="rad/s"
        )
        self.g_acc_rad_s = v.in_range(
            "state_filter.g_acc_rad_s", g_acc_rad_s, 0.0, hi, lo_open=True, unit="rad/s"
        )
        self.discretization = v.one_of("state_filter.discretization", discretization, DISCRETIZATIONS)
        self._pv, self._cv = pseudo_diff_coefficients(self.g_vel_rad_s, self.dt_s, discretization)
        self._pa, self._ca = pseudo_diff_coefficients(self.g_acc_rad_s, self.dt_s, discretization)
        self.n_coasted = 0
        self.reset(0.0)

    def reset(self, theta0_rad: float) -> None:
        _check_meas(theta0_rad, self.kind)
        self.theta_rad = float(theta0_rad)
        self._z_prev = self.theta_rad
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0
        self.n_coasted = 0

    @realtime
    def update(self, theta_meas_rad: float) -> None:
        _check_meas(theta_meas_rad, self.kind)
        v_prev = self.dtheta_rad_s
        v_new = self._pv * v_prev + self._cv * (theta_meas_rad - self._z_prev)
        self.ddtheta_rad_s2 = self._pa * self.ddtheta_rad_s2 + self._ca * (v_new - v_prev)
        self.dtheta_rad_s = v_new
        self._z_prev = theta_meas_rad
        self.theta_rad = theta_meas_rad

    @realtime
    def coast(self) -> None:
        # No sample: extrapolate the angle with the last velocity and feed that as the sample, so
        # velocity/acceleration carry on smoothly and the next real sample differences correctly.
        self.update(self.theta_rad + self.dt_s * self.dtheta_rad_s)
        self.n_coasted += 1

    def linear_model(self) -> LinearFilterModel:
        pv, cv, pa, ca = self._pv, self._cv, self._pa, self._ca
        # state w = [z_{k-1}, v_{k-1}, a_{k-1}]
        # v_k = pv w1 + cv (z - w0);  a_k = pa w2 + ca (v_k - w1)
        # rows: v_k = [-cv, pv, 0] w + cv z;  a_k = [-ca cv, ca (pv - 1), pa] w + ca cv z
        cvr = np.array([-cv, pv, 0.0])
        car = np.array([-ca * cv, ca * (pv - 1.0), pa])
        a = np.vstack([np.zeros(3), cvr, car])
        b = np.array([[1.0], [cv], [ca * cv]])
        c = np.vstack([np.zeros(3), cvr, car])
        d = np.array([[1.0], [cv], [ca * cv]])
        return LinearFilterModel(a=a, b=b, c=c, d=d, dt_s=self.dt_s)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "dt_s": self.dt_s,
            "g_vel_rad_s": self.g_vel_rad_s,
            "g_acc_rad_s": self.g_acc_rad_s,
            "discretization": self.discretization,
        }


# ------------------------------------------------------------------------------------------------
# Factory, config, analysis
# ------------------------------------------------------------------------------------------------
_PARAMS: dict[str, tuple[Callable[..., StateFilter], tuple[str, ...]]] = {
    "kalman_ca": (KalmanCaFilter, ("meas_std_rad", "accel_change_var", "bandwidth_hz", "initial_cov")),
    "kalman_ca_ss": (KalmanCaSteadyFilter, ("meas_std_rad", "accel_change_var", "bandwidth_hz")),
    "pseudo_diff": (PseudoDiffFilter, ("g_vel_rad_s", "g_acc_rad_s", "discretization")),
}


def make_state_filter(kind: str, dt_s: float, **params: Any) -> StateFilter:
    """Build a state filter by kind name.

    Args:
        kind: One of :data:`KINDS`.
        dt_s: Sample period (s).
        **params: Kind-specific design parameters (see the classes).

    Raises:
        ConfigError: Unknown kind, unknown parameter, or a parameter out of range.
    """
    v.one_of("state_filter.kind", kind, KINDS)
    cls, allowed = _PARAMS[kind]
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ConfigError(
            f"unknown parameter(s) {unknown} for kind {kind!r}",
            key="state_filter",
            allowed=", ".join(allowed),
        )
    return cls(dt_s, **params)


@dataclass(frozen=True)
class StateFilterConfig:
    """YAML section ``state_filter:``: ``kind`` plus that kind's parameters.

    Example::

        state_filter:
          kind: pseudo_diff
          g_vel_rad_s: 500.0
          g_acc_rad_s: 200.0
    """

    kind: str = "pseudo_diff"
    params: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> StateFilterConfig:
        """Validate (by building a filter at dt = 1 ms) and return the config.

        Raises:
            ConfigError: Naming ``source``, the key and the allowed values.
        """
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"expected a mapping, got {type(data).__name__}", key="state_filter", source=source
            )
        d = dict(data)
        kind = d.pop("kind", "pseudo_diff")
        cfg = cls(kind=kind, params=d)
        try:
            cfg.build(0.001)
        except ConfigError as err:
            raise (err.with_source(source) if source else err) from None
        except TypeError as err:
            raise ConfigError(str(err), key="state_filter", source=source) from None
        return cfg

    def build(self, dt_s: float) -> StateFilter:
        """The configured filter at sample period ``dt_s``."""
        return make_state_filter(self.kind, dt_s, **dict(self.params))


def frequency_response(model: LinearFilterModel, f_hz: np.ndarray) -> np.ndarray:
    """Complex response of the three outputs to the measured angle, shape (3, len(f_hz)).

    Divide row 1 by j w and row 2 by -w^2 to get the response relative to an ideal
    differentiator.
    """
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    n = model.a.shape[0]
    out = np.empty((3, f.size), dtype=complex)
    for i, fi in enumerate(f):
        z = np.exp(2j * math.pi * fi * model.dt_s)
        x = np.linalg.solve(z * np.eye(n) - model.a, model.b)
        out[:, i] = (model.c @ x + model.d).ravel()
    return out


def relative_response(model: LinearFilterModel, f_hz: np.ndarray) -> np.ndarray:
    """Response relative to the ideal (1, j w, -w^2) outputs, shape (3, len(f_hz)).

    ``abs`` gives the gain error factor; ``angle`` the phase error (negative = lag). The ideal
    derivative of a *sampled* signal is taken as the continuous one at the sample instants.
    """
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    h = frequency_response(model, f)
    w = 2.0 * math.pi * f
    return np.vstack([h[0], h[1] / (1j * w), h[2] / (-(w**2))])


__all__ = [
    "DEFAULT_ENCODER_STEP_RAD",
    "DEFAULT_MEAS_STD_RAD",
    "KINDS",
    "DISCRETIZATIONS",
    "LinearFilterModel",
    "StateFilter",
    "KalmanDesign",
    "design_kalman_ca",
    "KalmanCaFilter",
    "KalmanCaSteadyFilter",
    "PseudoDiffFilter",
    "pseudo_diff_coefficients",
    "make_state_filter",
    "StateFilterConfig",
    "frequency_response",
    "relative_response",
]
