"""Online estimators of the forearm parameters W = [w1, w2] = [J_H, m_H g r_H] (eq 10).

Linear-in-the-parameters model (eqs 9-10, 12-13)::

    y_k = w1 * ddtheta_k + w2 * cos(theta_k),   x(k) = [ddtheta_k, cos(theta_k)]^T

Units: ddtheta in rad/s^2, cos(theta) dimensionless, y_k in Nm, so w1 = J_H in kg m^2 and
w2 = m_H g r_H in Nm.

Every estimator has one shape (:class:`Estimator`): ``update(ddtheta_rad_s2, cos_theta, y_nm)``
with the *raw* regressors (an estimator that wants phase-consistent regressors filters them
itself), ``reset(j_h0_kgm2, g_h0_nm)``, the estimate ``j_h_kgm2``/``g_h_nm``, a variance
``var_j_h``/``var_g_h``, counters and a divergence flag.

Robustness contract (the same for all):

* a non-finite sample (any of the three inputs) is rejected: ``n_rejected += 1``, state unchanged;
* if an update would make the state non-finite, or an estimate exceed ``divergence_limit`` in
  magnitude (default 1e3, i.e. J_H > 1000 kg m^2 or a 1000 Nm forearm: physically absurd), the
  update is discarded, ``diverged`` becomes True and the estimate stays frozen at the last good
  value until :meth:`Estimator.reset`. Nothing non-finite ever leaves an estimator.

Two parameters only, so the math is written out in scalar Python: at this size numpy's per-call
overhead makes it 4-17x slower, and the tick has microseconds. P is symmetric; we store p11, p12, p22.

Estimators:

* ``rls``: recursive least squares with forgetting factor, eqs 17-20, P(0) = delta I
  (Table II: lambda = 0.9998, delta = 1e5), on the raw regressors, exactly as in the paper.
* ``adaline``: ADALINE / LMS with the variable learning rate, eqs 11-16
  (Table II: alpha_i = 0.03, alpha_f = 1e-5, T_max = the training duration).
* ``rls_pc``: the same RLS (same lambda, delta) on *phase-consistent* regressors: x passes through
  the identical backward-Euler g_rec low-pass as the RTOB output (see :mod:`hil.core.rtob`), so
  ``y = LP(J_H ddtheta + g_h cos theta) = J_H LP(ddtheta) + g_h LP(cos theta)`` holds exactly.
* ``kalman_pc``: Kalman filter on the parameters (random walk with per-sample variance q, a
  measurement variance r), phase-consistent regressors, prior P0 from the spread of
  anthropometric patients instead of an arbitrary delta.
* ``kalman_iv``: ``kalman_pc`` made consistent on measured regressors (errors in variables): a
  second common low-pass on regressors and target, the reference acceleration as instrument,
  no update near velocity reversals or at rest, and no update without excitation
  (:class:`InstrumentalKalmanEstimator`).
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.core.rtob import lowpass_coefficient
from hil.errors import ConfigError

DEFAULT_DIVERGENCE_LIMIT = 1e3


class Estimator(abc.ABC):
    """Common interface of the parameter estimators.

    Attributes:
        name: Registry name (``"rls"``, ``"adaline"``, ...).
        j_h_kgm2: Current estimate of w1 = J_H (kg m^2).
        g_h_nm: Current estimate of w2 = m_H g r_H (Nm).
        var_j_h: Variance of ``j_h_kgm2`` ((kg m^2)^2); see each class for what it means.
        var_g_h: Variance of ``g_h_nm`` (Nm^2).
        error_nm: Last a-priori error e(k) = y_k - x^T W(k-1) (Nm), eqs 15/18.
        n_updates: Samples used.
        n_rejected: Non-finite samples refused.
        diverged: True once an update would have produced a non-finite/exploding state.
    """

    name: ClassVar[str] = ""
    __slots__ = (
        "j_h_kgm2",
        "g_h_nm",
        "var_j_h",
        "var_g_h",
        "error_nm",
        "n_updates",
        "n_rejected",
        "diverged",
        "divergence_limit",
        "_j0",
        "_g0",
        "_var_j0",
        "_var_g0",
    )

    def __init__(self, *, divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT) -> None:
        self.divergence_limit = v.positive(f"estimator.{self.name}.divergence_limit", divergence_limit)
        self._j0 = 0.0
        self._g0 = 0.0
        self._var_j0: float | None = None
        self._var_g0: float | None = None
        self.j_h_kgm2 = 0.0
        self.g_h_nm = 0.0
        self.var_j_h = math.inf
        self.var_g_h = math.inf
        self.error_nm = 0.0
        self.n_updates = 0
        self.n_rejected = 0
        self.diverged = False

    def reset(
        self,
        j_h0_kgm2: float,
        g_h0_nm: float,
        *,
        var_j_h0: float | None = None,
        var_g_h0: float | None = None,
    ) -> None:
        """Restart from the initial weights W(0) = [j_h0_kgm2, g_h0_nm].

        Args:
            j_h0_kgm2: Initial J_H (kg m^2).
            g_h0_nm: Initial m_H g r_H (Nm).
            var_j_h0: Prior variance of J_H ((kg m^2)^2) for estimators that weigh their prior
                (``kalman_pc``: P(0) diagonal), e.g. a patient's last session; None keeps the
                configured prior. The paper's RLS/ADALINE ignore it (P(0) = delta I, eq 17-20).
            var_g_h0: Prior variance of m_H g r_H (Nm^2), as ``var_j_h0``.

        Raises:
            ConfigError: A non-finite initial weight, or a prior variance that is not > 0.
        """
        self._j0 = v.finite(f"estimator.{self.name}.j_h0_kgm2", j_h0_kgm2)
        self._g0 = v.finite(f"estimator.{self.name}.g_h0_nm", g_h0_nm)
        self._var_j0 = None if var_j_h0 is None else v.positive(f"estimator.{self.name}.var_j_h0", var_j_h0)
        self._var_g0 = None if var_g_h0 is None else v.positive(f"estimator.{self.name}.var_g_h0", var_g_h0)
        self.j_h_kgm2 = self._j0
        self.g_h_nm = self._g0
        self.error_nm = 0.0
        self.n_updates = 0
        self.n_rejected = 0
        self.diverged = False
        self._reset_state()

    @realtime
    def update(
        self,
        ddtheta_rad_s2: float,
        cos_theta: float,
        y_nm: float,
        dtheta_rad_s: float = math.nan,
        ddtheta_ref_rad_s2: float = math.nan,
    ) -> None:
        """Use one sample (raw regressors x = [ddtheta, cos theta], target y_k).

        Args:
            ddtheta_rad_s2: Angular acceleration (rad/s^2).
            cos_theta: cos of the joint angle.
            y_nm: Modified RTOB output y_k (Nm), eq 9.
            dtheta_rad_s: Measured velocity (rad/s), for estimators that skip velocity reversals
                (``kalman_iv``); NaN = unknown. The paper's estimators ignore it.
            ddtheta_ref_rad_s2: Reference acceleration of the command that acted during the step
                (rad/s^2), the instrument of ``kalman_iv``; NaN = none. The others ignore it.
        """
        if self.diverged:
            return
        if not (math.isfinite(ddtheta_rad_s2) and math.isfinite(cos_theta) and math.isfinite(y_nm)):
            self.n_rejected += 1
            return
        self._update(ddtheta_rad_s2, cos_theta, y_nm)

    @realtime
    def _ok(self, w1: float, w2: float) -> bool:
        lim = self.divergence_limit
        # abs() < lim is False for NaN, so this also catches non-finite values.
        if abs(w1) < lim and abs(w2) < lim:
            return True
        self.diverged = True
        return False

    @abc.abstractmethod
    def _reset_state(self) -> None:
        """Reset the algorithm's own state (after W was set to W(0))."""

    @abc.abstractmethod
    def _update(self, x1: float, x2: float, y: float) -> None:
        """One finite sample."""

    def describe(self) -> dict[str, Any]:
        """Parameters of this estimator, for reports."""
        return {"name": self.name}


class _PhaseConsistent:
    """Backward-Euler g_rec low-pass on both regressors, identical to :class:`hil.core.rtob.Rtob`'s.

    The first sample primes the filter at the steady state (as the RTOB's does).
    """

    __slots__ = ("c", "z1", "z2", "primed")

    def __init__(self, g_rec_rad_s: float, dt_s: float) -> None:
        self.c = lowpass_coefficient(g_rec_rad_s, dt_s)
        self.z1 = 0.0
        self.z2 = 0.0
        self.primed = False

    def reset(self) -> None:
        self.z1 = 0.0
        self.z2 = 0.0
        self.primed = False

    @realtime
    def update(self, x1: float, x2: float) -> None:
        """Filter one sample of both regressors into ``z1``, ``z2`` (in place, no allocation)."""
        if self.primed:
            self.z1 += self.c * (x1 - self.z1)
            self.z2 += self.c * (x2 - self.z2)
        else:
            self.z1 = x1
            self.z2 = x2
            self.primed = True


class RlsEstimator(Estimator):
    """Recursive least squares with forgetting factor, eqs 17-20, P(0) = delta I.

    Args:
        lam: Forgetting factor lambda, in (0, 1]; Table II: 0.9998.
        delta: Initial covariance scale, P(0) = delta I, > 0; Table II: 1e5.
        divergence_limit: See module docstring.

    ``var_j_h``/``var_g_h`` are ``s2 * P_ii`` where s2 is a running mean (memory 1/(1-lambda)
    samples) of the squared a-priori error: P alone is the covariance only up to the unknown
    noise variance.

    Raises:
        ConfigError: lambda outside (0, 1], delta <= 0, or a non-finite parameter.
    """

    name: ClassVar[str] = "rls"
    __slots__ = ("lam", "delta", "_inv_lam", "p11", "p12", "p22", "_s2", "_beta_min")

    def __init__(
        self, lam: float = 0.9998, delta: float = 1e5, *, divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT
    ) -> None:
        super().__init__(divergence_limit=divergence_limit)
        self.lam = v.in_range(f"estimator.{self.name}.lam", lam, 0.0, 1.0, lo_open=True)
        self.delta = v.positive(f"estimator.{self.name}.delta", delta)
        self._inv_lam = 1.0 / self.lam
        self._beta_min = max(1.0 - self.lam, 1e-6)
        self.p11 = self.p12 = self.p22 = self._s2 = 0.0
        self.reset(0.0, 0.0)

    def _reset_state(self) -> None:
        # P(0) = delta I
        self.p11 = self.delta
        self.p12 = 0.0
        self.p22 = self.delta
        self._s2 = 0.0
        self.var_j_h = math.inf
        self.var_g_h = math.inf

    @realtime
    def _regressors(self, x1: float, x2: float) -> tuple[float, float]:
        return x1, x2  # hot: ok a 2-tuple from the free list

    @realtime
    def _update(self, x1: float, x2: float, y: float) -> None:
        x1, x2 = self._regressors(x1, x2)
        w1 = self.j_h_kgm2
        w2 = self.g_h_nm
        il = self._inv_lam
        p11, p12, p22 = self.p11, self.p12, self.p22
        # e(k) = d(k) - x^T(k) W(k-1)                                                    (18)
        e = y - (x1 * w1 + x2 * w2)
        # P(k-1) x(k)
        px1 = p11 * x1 + p12 * x2
        px2 = p12 * x1 + p22 * x2
        # L(k) = lambda^-1 P(k-1) x(k) / (1 + lambda^-1 x^T(k) P(k-1) x(k))              (19)
        den = 1.0 + il * (x1 * px1 + x2 * px2)
        l1 = il * px1 / den
        l2 = il * px2 / den
        # W(k) = W(k-1) + L(k) e(k)                                                      (17)
        nw1 = w1 + l1 * e
        nw2 = w2 + l2 * e
        # P(k) = lambda^-1 P(k-1) - lambda^-1 L(k) x^T(k) P(k-1)                         (20)
        # (x^T P(k-1) = (P(k-1) x)^T since P is symmetric)
        np11 = il * (p11 - l1 * px1)
        np12 = il * (p12 - l1 * px2)
        np22 = il * (p22 - l2 * px2)
        if not self._ok(nw1, nw2) or not (abs(np11) < 1e300 and abs(np22) < 1e300 and abs(np12) < 1e300):
            self.diverged = True
            return
        self.j_h_kgm2 = nw1
        self.g_h_nm = nw2
        self.p11, self.p12, self.p22 = np11, np12, np22
        self.error_nm = e
        n = self.n_updates + 1
        self.n_updates = n
        beta = 1.0 / n
        if beta < self._beta_min:
            beta = self._beta_min
        self._s2 += beta * (e * e - self._s2)
        self.var_j_h = self._s2 * np11
        self.var_g_h = self._s2 * np22

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "lambda": self.lam, "delta": self.delta}


class PhaseConsistentRlsEstimator(RlsEstimator):
    """RLS (eqs 17-20, same lambda and delta) on regressors low-passed like the RTOB output.

    x_f = g_rec/(s+g_rec) [ddtheta, cos theta] with the RTOB's backward-Euler discretisation,
    so the model y_k = W^T x_f(k) has no phase error against the RTOB's y_k.

    Args:
        lam: Forgetting factor, (0, 1].
        delta: P(0) = delta I, > 0.
        g_rec_rad_s: The RTOB cut-off (rad/s) the regressors are filtered with.
        dt_s: Sample period (s).

    Raises:
        ConfigError: Invalid lambda, delta, cut-off or period.
    """

    name: ClassVar[str] = "rls_pc"
    __slots__ = ("_pc", "g_rec_rad_s")

    def __init__(
        self,
        lam: float = 0.9998,
        delta: float = 1e5,
        *,
        g_rec_rad_s: float = 200.0,
        dt_s: float = 0.001,
        divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT,
    ) -> None:
        self._pc = _PhaseConsistent(g_rec_rad_s, dt_s)
        self.g_rec_rad_s = float(g_rec_rad_s)
        super().__init__(lam, delta, divergence_limit=divergence_limit)

    def _reset_state(self) -> None:
        super()._reset_state()
        self._pc.reset()

    @realtime
    def _regressors(self, x1: float, x2: float) -> tuple[float, float]:
        pc = self._pc
        pc.update(x1, x2)
        return pc.z1, pc.z2  # hot: ok a 2-tuple from the free list

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["g_rec_rad_s"] = self.g_rec_rad_s
        return d


class AdalineEstimator(Estimator):
    """ADALINE with the LMS rule and the variable learning rate, eqs 11-16, exactly as written.

    Args:
        alpha_i: Initial learning rate, > 0; Table II: 0.03.
        alpha_f: Final learning rate, > 0; Table II: 1e-5.
        t_max_s: Total training time T_max (s), > 0 (the paper's run: 6 s).
        dt_s: Sample period (s): T = n_updates * dt_s is the current training time.
        divergence_limit: See module docstring.

    For T > T_max the rate stays at alpha_f (eq 16 evaluated at T = T_max). LMS is stable only
    while 2 alpha ||x||^2 < 2 per sample, i.e. with alpha_i = 0.03 and cos^2 <= 1 for
    |ddtheta| < sqrt(1/0.03 - 1) = 5.7 rad/s^2; beyond that W grows geometrically and the
    estimator reports ``diverged``.

    ``var_j_h``/``var_g_h`` are a confidence proxy, not a covariance: the running mean square
    a-priori error divided by (n_eff * running mean of x_i^2), n_eff = min(n, T_max/dt), i.e. the
    least-squares variance the same data would give with uncorrelated regressors.

    Raises:
        ConfigError: A non-positive or non-finite parameter.
    """

    name: ClassVar[str] = "adaline"
    __slots__ = (
        "alpha_i",
        "alpha_f",
        "t_max_s",
        "dt_s",
        "alpha",
        "_ratio",
        "_s2",
        "_sx1",
        "_sx2",
        "_n_eff_max",
    )

    def __init__(
        self,
        alpha_i: float = 0.03,
        alpha_f: float = 1e-5,
        *,
        t_max_s: float = 6.0,
        dt_s: float = 0.001,
        divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT,
    ) -> None:
        super().__init__(divergence_limit=divergence_limit)
        self.alpha_i = v.positive(f"estimator.{self.name}.alpha_i", alpha_i)
        self.alpha_f = v.positive(f"estimator.{self.name}.alpha_f", alpha_f)
        self.t_max_s = v.positive(f"estimator.{self.name}.t_max_s", t_max_s, unit="s")
        self.dt_s = v.positive(f"estimator.{self.name}.dt_s", dt_s, unit="s")
        self._ratio = self.alpha_f / self.alpha_i
        self._n_eff_max = max(1.0, self.t_max_s / self.dt_s)
        self.alpha = self.alpha_i
        self._s2 = self._sx1 = self._sx2 = 0.0
        self.reset(0.0, 0.0)

    def _reset_state(self) -> None:
        self.alpha = self.alpha_i
        self._s2 = self._sx1 = self._sx2 = 0.0
        self.var_j_h = math.inf
        self.var_g_h = math.inf

    @realtime
    def _update(self, x1: float, x2: float, y: float) -> None:
        # x(k) = [ddtheta_k, cos(theta_k)]^T                                            (12)
        # W = [w1, w2]^T                                                                 (13)
        w1 = self.j_h_kgm2
        w2 = self.g_h_nm
        t = self.n_updates * self.dt_s
        if t > self.t_max_s:
            t = self.t_max_s
        # alpha = alpha_i (alpha_f / alpha_i)^(T / T_max)                                (16)
        alpha = self.alpha_i * self._ratio ** (t / self.t_max_s)
        # a = purelin(W^T x)  (linear activation: a = W^T x)                              (11)
        a = w1 * x1 + w2 * x2
        # e(k) = d(k) - a(k),  d(k) = y_k                                                 (15)
        e = y - a
        # W(k) = W(k-1) + 2 alpha e(k) x(k)                                               (14)
        g = 2.0 * alpha * e
        nw1 = w1 + g * x1
        nw2 = w2 + g * x2
        if not self._ok(nw1, nw2):
            return
        self.j_h_kgm2 = nw1
        self.g_h_nm = nw2
        self.alpha = alpha
        self.error_nm = e
        n = self.n_updates + 1
        self.n_updates = n
        n_eff = n if n < self._n_eff_max else self._n_eff_max
        beta = 1.0 / n_eff
        self._s2 += beta * (e * e - self._s2)
        self._sx1 += beta * (x1 * x1 - self._sx1)
        self._sx2 += beta * (x2 * x2 - self._sx2)
        self.var_j_h = self._s2 / (n_eff * self._sx1) if self._sx1 > 0.0 else math.inf
        self.var_g_h = self._s2 / (n_eff * self._sx2) if self._sx2 > 0.0 else math.inf

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "alpha_i": self.alpha_i, "alpha_f": self.alpha_f, "t_max_s": self.t_max_s}


class _KalmanEstimator(Estimator):
    """What ``kalman_pc`` and ``kalman_iv`` share: the random-walk model, its prior, and the step.

    Model: W(k) = W(k-1) + w(k), w ~ N(0, diag(q_j, q_g)) (random walk: slow changes of the
    forearm); y_k = x(k)^T W(k) + v(k), v ~ N(0, r). P(0) = diag(sigma_j0^2, sigma_g0^2), or the
    prior variances given to :meth:`Estimator.reset`.

    P is stored in full (p11, p12, p21, p22): with an instrument z in place of x in the gain
    (``kalman_iv``) it is not symmetric. Without one (z = x) the subclass keeps p21 = p12 before
    each step, and :meth:`_kalman_step` then computes exactly the symmetric filter.

    Args:
        r_nm2: Measurement variance r of y_k (Nm^2), > 0.
        q_j: Per-sample random-walk variance of J_H ((kg m^2)^2), >= 0.
        q_g: Per-sample random-walk variance of m_H g r_H (Nm^2), >= 0.
        sigma_j0_kgm2: Prior standard deviation of J_H (kg m^2), > 0.
        sigma_g0_nm: Prior standard deviation of m_H g r_H (Nm), > 0.
        divergence_limit: See module docstring.

    Raises:
        ConfigError: Any parameter out of range or non-finite.
    """

    __slots__ = ("r", "q_j", "q_g", "sigma_j0", "sigma_g0", "g_rec_rad_s", "p11", "p12", "p21", "p22")
    #: Skip a sample whose innovation variance is not positive (``kalman_iv``), rather than let it
    #: reach the divergence check (``kalman_pc``). Each keeps the behaviour it was measured with.
    _skip_bad_innovation: ClassVar[bool] = False

    def __init__(
        self,
        *,
        r_nm2: float,
        q_j: float,
        q_g: float,
        sigma_j0_kgm2: float,
        sigma_g0_nm: float,
        divergence_limit: float,
    ) -> None:
        super().__init__(divergence_limit=divergence_limit)
        k = f"estimator.{self.name}"
        self.r = v.positive(f"{k}.r_nm2", r_nm2, unit="Nm^2")
        self.q_j = v.non_negative(f"{k}.q_j", q_j)
        self.q_g = v.non_negative(f"{k}.q_g", q_g)
        self.sigma_j0 = v.positive(f"{k}.sigma_j0_kgm2", sigma_j0_kgm2, unit="kg m^2")
        self.sigma_g0 = v.positive(f"{k}.sigma_g0_nm", sigma_g0_nm, unit="Nm")
        self.g_rec_rad_s = 0.0
        self.p11 = self.p12 = self.p21 = self.p22 = 0.0

    def _reset_prior(self) -> None:
        """P(0) from the prior variances given to :meth:`Estimator.reset`, else from sigma_j0, sigma_g0."""
        self.p11 = self.sigma_j0 * self.sigma_j0 if self._var_j0 is None else self._var_j0
        self.p12 = self.p21 = 0.0
        self.p22 = self.sigma_g0 * self.sigma_g0 if self._var_g0 is None else self._var_g0
        self.var_j_h = self.p11
        self.var_g_h = self.p22

    @realtime
    def _kalman_step(self, x1: float, x2: float, z1: float, y: float) -> bool:
        """One predict and correct on the regressors x = [x1, x2], the instrument z = [z1, x2], target y (Nm).

        Returns True if the sample was used; False (W and P as they were) if the update would
        diverge (then ``diverged`` is set) or, with ``_skip_bad_innovation``, if the innovation
        variance S is not positive (or NaN). Without it such a sample goes on to the divergence check.
        The variances ``var_j_h``/``var_g_h`` are set to P's diagonal as it is.
        """
        w1 = self.j_h_kgm2
        w2 = self.g_h_nm
        # predict: W(k|k-1) = W(k-1), P(k|k-1) = P(k-1) + Q
        p11 = self.p11 + self.q_j
        p12 = self.p12
        p21 = self.p21
        p22 = self.p22 + self.q_g
        # innovation e = y - x^T W,  S = x^T P z + r
        e = y - (x1 * w1 + x2 * w2)
        # P z, x^T P (P is not symmetric with an instrument; with z = x and p21 = p12 these are
        # P x twice, to the last bit: a product and a sum of two terms commute exactly)
        pz1 = p11 * z1 + p12 * x2
        pz2 = p21 * z1 + p22 * x2
        xp1 = x1 * p11 + x2 * p21
        xp2 = x1 * p12 + x2 * p22
        s = x1 * pz1 + x2 * pz2 + self.r
        if not s > 0.0 and self._skip_bad_innovation:
            return False
        # gain K = P z / S, update W += K e, P -= K x^T P
        k1 = pz1 / s
        k2 = pz2 / s
        nw1 = w1 + k1 * e
        nw2 = w2 + k2 * e
        if not self._ok(nw1, nw2):
            return False
        self.j_h_kgm2 = nw1
        self.g_h_nm = nw2
        self.p11 = p11 - k1 * xp1
        self.p12 = p12 - k1 * xp2
        self.p21 = p21 - k2 * xp1
        self.p22 = p22 - k2 * xp2
        self.var_j_h = self.p11
        self.var_g_h = self.p22
        self.error_nm = e
        self.n_updates += 1
        return True

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "r_nm2": self.r,
            "q_j": self.q_j,
            "q_g": self.q_g,
            "sigma_j0_kgm2": self.sigma_j0,
            "sigma_g0_nm": self.sigma_g0,
            "g_rec_rad_s": self.g_rec_rad_s,
        }


class KalmanParameterEstimator(_KalmanEstimator):
    """Kalman filter on W with phase-consistent regressors.

    The model of :class:`_KalmanEstimator` on x_f, the regressors low-passed like the RTOB output
    (see :class:`PhaseConsistentRlsEstimator`), with no instrument (z = x_f: P symmetric).
    P(0) = diag(sigma_j0^2, sigma_g0^2): the prior spread of the initial weights (anthropometric
    patients), so the initial guess is weighed as what it is instead of being discarded by
    P(0) = 1e5 I.

    ``var_j_h``/``var_g_h`` are P's diagonal: the posterior variance under the model.

    Args:
        r_nm2: Measurement variance r of y_k (Nm^2), > 0.
        q_j: Per-sample random-walk variance of J_H ((kg m^2)^2), >= 0.
        q_g: Per-sample random-walk variance of m_H g r_H (Nm^2), >= 0.
        sigma_j0_kgm2: Prior standard deviation of J_H (kg m^2), > 0.
        sigma_g0_nm: Prior standard deviation of m_H g r_H (Nm), > 0.
        g_rec_rad_s: RTOB cut-off (rad/s).
        dt_s: Sample period (s).

    Raises:
        ConfigError: Any parameter out of range or non-finite.
    """

    name: ClassVar[str] = "kalman_pc"
    __slots__ = ("_pc",)

    def __init__(
        self,
        *,
        r_nm2: float = 2.5e-3,
        q_j: float = 1e-12,
        q_g: float = 1e-10,
        sigma_j0_kgm2: float = 0.05,
        sigma_g0_nm: float = 2.0,
        g_rec_rad_s: float = 200.0,
        dt_s: float = 0.001,
        divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT,
    ) -> None:
        super().__init__(
            r_nm2=r_nm2,
            q_j=q_j,
            q_g=q_g,
            sigma_j0_kgm2=sigma_j0_kgm2,
            sigma_g0_nm=sigma_g0_nm,
            divergence_limit=divergence_limit,
        )
        self.g_rec_rad_s = float(g_rec_rad_s)
        self._pc = _PhaseConsistent(g_rec_rad_s, dt_s)
        self.reset(0.0, 0.0)

    def _reset_state(self) -> None:
        self._reset_prior()
        self._pc.reset()

    @realtime
    def _update(self, x1: float, x2: float, y: float) -> None:
        pc = self._pc
        pc.update(x1, x2)
        self.p21 = self.p12  # no instrument: P stays symmetric
        self._kalman_step(pc.z1, pc.z2, pc.z1, y)


class _Lowpass2:
    """Backward-Euler low-pass of one signal, primed at its first sample (allocation-free)."""

    __slots__ = ("c", "z", "primed")

    def __init__(self, c: float) -> None:
        self.c = c
        self.z = 0.0
        self.primed = False

    @realtime
    def update(self, u: float) -> float:
        if self.primed:
            self.z += self.c * (u - self.z)
        else:
            self.z = u
            self.primed = True
        return self.z


INSTRUMENTS = ("reference", "none")
"""``kalman_iv`` instruments: the reference acceleration, or none (the regressor is its own)."""


class InstrumentalKalmanEstimator(_KalmanEstimator):
    """Kalman parameter estimator that stays consistent on measured regressors (errors in variables).

    The acceleration regressor of a real loop is the encoder angle differentiated twice. Its
    noise n enters the regressor and, through the RTOB's -J_n ddtheta term, the target as well:
    y = J_H x - (J_n + J_H) LP(n) + ..., so least squares on x is biased towards a smaller (even
    negative) J_H, in proportion to var(n)/var(x). Four measures, each chosen by measurement
    (docs/research/estimation.md):

    1. **Phase consistency**: x passes through the RTOB's g_rec low-pass, as in ``kalman_pc``.
    2. **A second common low-pass** (``lp_rad_s``) on both regressors, the instrument *and* the
       target. A common linear filter keeps y = W^T x exact; at the default 30 rad/s (10x the
       exercise's 3.1 rad/s) it removes most of the differentiated quantisation noise, which
       lives at high frequency.
    3. **Instrumental variables** (``instrument="reference"``): the gain uses z = [LP(ddtheta_ref),
       LP(cos theta)] in place of x, P(k) = P(k|k-1) - K x^T P(k|k-1), K = P z / (x^T P z + r).
       The reference is uncorrelated with the sensor noise, so the estimate is consistent
       whatever the noise, and it does not assume that the arm follows the reference (a stalled
       loop, a patient who resists): it only needs the two to be correlated. A sample without a
       finite reference uses x as its own instrument (plain Kalman).
    4. **No update near a velocity reversal or at rest** (``v_min_rad_s``, ``reversal_holdoff_s``):
       the RTOB models Coulomb friction as F_S sign(dtheta); at a reversal, and while the arm
       rests on stiction, that model is wrong by up to F_S, and the reversals coincide with the
       acceleration peaks. Samples with |dtheta| < v_min, and those up to the hold-off after
       them (the low-passes' memory), are not used. An unknown velocity (NaN) is not gated.

    **Excitation.** ``excitation`` is the smallest eigenvalue of the exponentially weighted
    (time constant ``excitation_window_s``, normalised by the weight accumulated so far, so that
    it is the mean since the start until the window is full) information matrix E[x x^T] of the filtered
    regressors, with x_1 scaled by ``excitation_scale_s2`` (s^2, so that both entries are
    dimensionless). Below ``min_excitation`` the sample is not used: W and P stay as they are
    (no information gained without excitation), so an arm held still cannot drift the estimate.

    ``var_j_h``/``var_g_h`` are P's diagonal (the posterior variance under the model). The
    filters run on every sample, used or not. Counters: ``n_skipped_reversal``,
    ``n_skipped_excitation``; ``last_used`` tells whether the last sample was used.

    Args:
        r_nm2: Measurement variance r of the target's white noise per sample (Nm^2), > 0.
        q_j, q_g: Per-used-sample random-walk variances of J_H and m_H g r_H, >= 0.
        sigma_j0_kgm2, sigma_g0_nm: Prior standard deviations, > 0.
        g_rec_rad_s: RTOB cut-off (rad/s).
        dt_s: Sample period (s).
        lp_rad_s: Cut-off of the second common low-pass (rad/s), >= 0 (0 = off).
        instrument: ``"reference"`` or ``"none"``.
        v_min_rad_s: Velocity below which samples are not used (rad/s), >= 0 (0 = off).
        reversal_holdoff_s: Samples this long after one below v_min are not used either (s).
        excitation_window_s: Time constant of the information matrix (s), > 0.
        excitation_scale_s2: Scale of the acceleration regressor in the excitation (s^2), > 0.
        min_excitation: Smallest eigenvalue needed to use a sample (dimensionless), >= 0.

    Raises:
        ConfigError: Any parameter out of range or non-finite.
    """

    name: ClassVar[str] = "kalman_iv"
    _skip_bad_innovation: ClassVar[bool] = True
    __slots__ = (
        "lp_rad_s",
        "instrument",
        "v_min_rad_s",
        "reversal_holdoff_s",
        "excitation_window_s",
        "excitation_scale_s2",
        "min_excitation",
        "excitation",
        "n_skipped_reversal",
        "n_skipped_excitation",
        "last_used",
        "_use_ref",
        "_c1",
        "_c2",
        "_f",
        "_hold_n",
        "_skip",
        "_a",
        "_r11",
        "_r12",
        "_r22",
        "_wsum",
    )

    def __init__(
        self,
        *,
        r_nm2: float = 2.5e-3,
        q_j: float = 0.0,
        q_g: float = 0.0,
        sigma_j0_kgm2: float = 0.05,
        sigma_g0_nm: float = 2.0,
        g_rec_rad_s: float = 200.0,
        dt_s: float = 0.001,
        lp_rad_s: float = 30.0,
        instrument: str = "reference",
        v_min_rad_s: float = 0.1,
        reversal_holdoff_s: float = 0.1,
        excitation_window_s: float = 1.0,
        excitation_scale_s2: float = 0.1,
        min_excitation: float = 0.02,
        divergence_limit: float = DEFAULT_DIVERGENCE_LIMIT,
    ) -> None:
        super().__init__(
            r_nm2=r_nm2,
            q_j=q_j,
            q_g=q_g,
            sigma_j0_kgm2=sigma_j0_kgm2,
            sigma_g0_nm=sigma_g0_nm,
            divergence_limit=divergence_limit,
        )
        k = f"estimator.{self.name}"
        self.g_rec_rad_s = v.positive(f"{k}.g_rec_rad_s", g_rec_rad_s, unit="rad/s")
        dt = v.positive(f"{k}.dt_s", dt_s, unit="s")
        self.lp_rad_s = v.in_range(f"{k}.lp_rad_s", lp_rad_s, 0.0, 0.5 * math.pi / dt, unit="rad/s")
        self.instrument = v.one_of(f"{k}.instrument", instrument, INSTRUMENTS)
        self.v_min_rad_s = v.in_range(f"{k}.v_min_rad_s", v_min_rad_s, 0.0, 10.0, unit="rad/s")
        self.reversal_holdoff_s = v.in_range(
            f"{k}.reversal_holdoff_s", reversal_holdoff_s, 0.0, 10.0, unit="s"
        )
        self.excitation_window_s = v.in_range(
            f"{k}.excitation_window_s", excitation_window_s, 0.0, 600.0, lo_open=True, unit="s"
        )
        self.excitation_scale_s2 = v.positive(f"{k}.excitation_scale_s2", excitation_scale_s2, unit="s^2")
        self.min_excitation = v.in_range(f"{k}.min_excitation", min_excitation, 0.0, 1.0)
        self._use_ref = self.instrument == "reference"
        self._c1 = lowpass_coefficient(self.g_rec_rad_s, dt)
        self._c2 = lowpass_coefficient(self.lp_rad_s, dt) if self.lp_rad_s > 0.0 else 1.0
        c1, c2 = self._c1, self._c2
        # stage 1 (g_rec) on x1, x2, z1; stage 2 (lp) on x1, x2, z1, y
        self._f = (
            _Lowpass2(c1),
            _Lowpass2(c1),
            _Lowpass2(c1),
            _Lowpass2(c2),
            _Lowpass2(c2),
            _Lowpass2(c2),
            _Lowpass2(c2),
        )
        self._hold_n = int(round(self.reversal_holdoff_s / dt))
        self._a = min(1.0, dt / self.excitation_window_s)
        self.excitation = 0.0
        self.n_skipped_reversal = 0
        self.n_skipped_excitation = 0
        self.last_used = False
        self._skip = 0
        self._r11 = self._r12 = self._r22 = self._wsum = 0.0
        self.reset(0.0, 0.0)

    def _reset_state(self) -> None:
        self._reset_prior()
        for f in self._f:
            f.z = 0.0
            f.primed = False
        self.excitation = 0.0
        self.n_skipped_reversal = 0
        self.n_skipped_excitation = 0
        self.last_used = False
        self._skip = 0
        self._r11 = self._r12 = self._r22 = self._wsum = 0.0

    @realtime
    def update(
        self,
        ddtheta_rad_s2: float,
        cos_theta: float,
        y_nm: float,
        dtheta_rad_s: float = math.nan,
        ddtheta_ref_rad_s2: float = math.nan,
    ) -> None:
        """One sample; see :meth:`Estimator.update` (velocity and reference are used here)."""
        self.last_used = False
        if self.diverged:
            return
        if not (math.isfinite(ddtheta_rad_s2) and math.isfinite(cos_theta) and math.isfinite(y_nm)):
            self.n_rejected += 1
            return
        f1x1, f1x2, f1z1, f2x1, f2x2, f2z1, f2y = self._f
        x1 = f2x1.update(f1x1.update(ddtheta_rad_s2))
        x2 = f2x2.update(f1x2.update(cos_theta))
        y = f2y.update(y_nm)
        if self._use_ref and math.isfinite(ddtheta_ref_rad_s2):
            z1 = f2z1.update(f1z1.update(ddtheta_ref_rad_s2))
        else:
            z1 = x1
        # excitation: smallest eigenvalue of E[x x^T], x = [s ddtheta_f, cos_f]
        a = self._a
        xs = x1 * self.excitation_scale_s2
        r11 = self._r11 + a * (xs * xs - self._r11)
        r12 = self._r12 + a * (xs * x2 - self._r12)
        r22 = self._r22 + a * (x2 * x2 - self._r22)
        dif = r11 - r22
        disc = dif * dif + 4.0 * r12 * r12
        if not (abs(r11) < 1e300 and abs(r22) < 1e300 and disc < 1e300 and abs(y) < 1e300):
            self.diverged = True  # an absurd sample would poison the window: frozen until reset
            return
        self._r11, self._r12, self._r22 = r11, r12, r22
        self._wsum += a * (1.0 - self._wsum)  # weight of the window so far: a mean from the start
        self.excitation = 0.5 * (r11 + r22 - math.sqrt(disc)) / self._wsum
        # velocity reversal / rest: friction model wrong, skip and hold off
        if dtheta_rad_s == dtheta_rad_s and -self.v_min_rad_s < dtheta_rad_s < self.v_min_rad_s:
            self._skip = self._hold_n + 1
        if self._skip > 0:
            self._skip -= 1
            self.n_skipped_reversal += 1
            return
        if self.excitation < self.min_excitation:
            self.n_skipped_excitation += 1
            return
        if not self._kalman_step(x1, x2, z1, y):
            return
        if not self.p11 > 0.0:
            self.var_j_h = 0.0  # a variance, even where rounding took P's diagonal below zero
        if not self.p22 > 0.0:
            self.var_g_h = 0.0
        self.last_used = True

    def _update(self, x1: float, x2: float, y: float) -> None:  # pragma: no cover - update() is overridden
        self.update(x1, x2, y)

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d.update(
            lp_rad_s=self.lp_rad_s,
            instrument=self.instrument,
            v_min_rad_s=self.v_min_rad_s,
            reversal_holdoff_s=self.reversal_holdoff_s,
            excitation_window_s=self.excitation_window_s,
            excitation_scale_s2=self.excitation_scale_s2,
            min_excitation=self.min_excitation,
        )
        return d


ESTIMATORS: dict[str, type] = {
    RlsEstimator.name: RlsEstimator,
    AdalineEstimator.name: AdalineEstimator,
    PhaseConsistentRlsEstimator.name: PhaseConsistentRlsEstimator,
    KalmanParameterEstimator.name: KalmanParameterEstimator,
    InstrumentalKalmanEstimator.name: InstrumentalKalmanEstimator,
}
"""Registry: name -> class."""

BEST_ESTIMATOR: str = "kalman_iv"
"""The estimator measured best on real sensors (measured regressors, coarse encoder, current
noise, transport delay; docs/research/estimation.md). On the paper's simulator-clean
regressors ``kalman_pc`` is faster; ``hil paper`` names the best of each scenario by measurement."""

# Which constructor keywords each estimator accepts from make_estimator's common arguments.
_TAKES_DT = {
    AdalineEstimator,
    PhaseConsistentRlsEstimator,
    KalmanParameterEstimator,
    InstrumentalKalmanEstimator,
}
_TAKES_GREC = {PhaseConsistentRlsEstimator, KalmanParameterEstimator, InstrumentalKalmanEstimator}


def make_estimator(name: str, *, dt_s: float, g_rec_rad_s: float, **params: Any) -> Estimator:
    """Build an estimator by registry name.

    Args:
        name: One of :data:`ESTIMATORS`.
        dt_s: Sample period (s); passed to those that need it.
        g_rec_rad_s: RTOB cut-off (rad/s); passed to the phase-consistent ones.
        **params: Estimator-specific parameters (e.g. ``lam``, ``delta``, ``alpha_i``).

    Returns:
        A new estimator; call :meth:`Estimator.reset` with the initial weights before use.

    Raises:
        ConfigError: Unknown name, unknown parameter, or a parameter out of range.
    """
    cls = ESTIMATORS.get(name)
    if cls is None:
        raise ConfigError(
            f"unknown estimator {name!r}", key="estimator", allowed=", ".join(sorted(ESTIMATORS))
        )
    kwargs = dict(params)
    if cls in _TAKES_DT:
        kwargs["dt_s"] = dt_s
    else:
        v.positive("dt_s", dt_s, unit="s")
    if cls in _TAKES_GREC:
        kwargs["g_rec_rad_s"] = g_rec_rad_s
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(str(err), key=f"estimator.{name}") from None


__all__ = [
    "Estimator",
    "RlsEstimator",
    "PhaseConsistentRlsEstimator",
    "AdalineEstimator",
    "KalmanParameterEstimator",
    "InstrumentalKalmanEstimator",
    "INSTRUMENTS",
    "ESTIMATORS",
    "BEST_ESTIMATOR",
    "make_estimator",
]
