"""Gravity feed-forward from the estimated forearm parameters, gated by trust.

The human part of the gravity feed-forward is::

    tau_ff_h = gain * support * g_h_used * cos(theta)        (Nm)

where ``g_h_used`` is the last *accepted* estimate of m_H g r_H, ``support`` is the clinician's
support level (0..1, slewed), and ``gain`` ramps 0 -> 1 over ``ramp_s`` while the estimate is
trusted and back to 0 when it is not. The robot's own gravity g_r cos(theta) is known from
commissioning and added by the service; the supervisor (:mod:`hil.service.safety`) then clamps the
total offset's magnitude and slew rate: that is the one place limits are applied.

Trust (every threshold is in :class:`FeedForwardConfig`):

* **acquire** when all hold:
  - *excitation*: the smallest eigenvalue of the exponentially weighted information matrix
    E[x x^T] of the regressors x = [ddtheta (rad/s^2), cos theta] over ``excitation_window_s``
    is at least ``min_excitation``; without it J_H and m_H g r_H are not separable. ddtheta
    first passes two first-order low-passes at ``excitation_lowpass_rad_s``: a measured
    (twice-differentiated encoder) acceleration is mostly high-frequency noise, which must not
    count as excitation while the arm is held still;
  - *covariance*: sqrt(var_g_h)/|g_h| <= ``max_rel_std_g_h`` and sqrt(var_j_h)/|j_h| <=
    ``max_rel_std_j_h`` (the estimator's own variance, see :mod:`hil.core.estimators`);
  - *stability*: over ``stable_window_s`` the spread (max - min) of g_h is at most
    ``max_drift_rel`` x |g_h| and that of j_h at most ``max_drift_rel_j_h`` x |j_h|;
  - *plausibility*: g_h in [g_h_min_nm, g_h_max_nm], j_h in [j_h_min_kgm2, j_h_max_kgm2].
* **keep** while the estimate stays plausible and stable and its relative std stays below
  ``release_factor`` x the acquire thresholds. Excitation is *not* needed to keep trust (an arm
  held still gives no new information but does not make the last good estimate wrong); without
  it ``g_h_used`` is simply frozen.
* **drift detector**: trust is lost (``DRIFT``) as soon as the estimator's present estimate is
  farther than ``max_drift_from_used_rel`` (g_h) or ``max_drift_from_used_rel_j_h`` (J_H) from
  the accepted value: an estimate that walks away slowly (without excitation, on a biased
  target) passes the window spread check but not this one.
* ``g_h_used`` is refreshed from the estimator (and trust acquired) only at the stability
  window's decimation points, only while all acquire conditions hold *and* the arm is excited
  now: the same information matrix over the short ``refresh_window_s`` also reaches
  ``min_excitation`` (the long window remembers an exercise for seconds after the arm stopped), so a drifting estimate moves the feed-forward by at
  most ``max_drift_rel`` per window before trust is lost.
* A **diverged** (or non-finite) estimator latches the gate shut until :meth:`reset`: its values
  are never copied into ``g_h_used``; the feed-forward ramps out on the last accepted value.

Allocation-free per tick (scalar floats, a preallocated ring, ``__slots__``).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.errors import ConfigError

_RING = 32


class TrustStatus(enum.Enum):
    """Why the feed-forward is (not) applied."""

    TRUSTED = "trusted"
    DISABLED = "disabled in config"
    NO_EXCITATION = "insufficient excitation"
    COVARIANCE = "estimate covariance too large"
    UNSTABLE = "estimate not stable over the window"
    IMPLAUSIBLE = "estimate outside the plausible range"
    DIVERGED = "estimator diverged (latched)"
    DRIFT = "estimate drifted from the accepted value"


@dataclass(frozen=True, slots=True)
class FeedForwardConfig:
    """The ``feedforward:`` config section (see the module docstring for the trust rules).

    Attributes:
        enabled: Apply the human gravity feed-forward at all.
        estimator: Estimator whose estimate feeds it: a registry name or ``best``
            (:data:`hil.core.estimators.BEST_ESTIMATOR`).
        support_level: Initial support level 0..1 (the clinician changes it at run time).
        ramp_s: Ramp time of the gate 0 -> 1 and of support-level changes over the full range (s).
        excitation_window_s: Time constant of the information-matrix average (s).
        min_excitation: Smallest eigenvalue of E[x x^T] needed to acquire trust (mixed units,
            dominated by (rad/s^2)^2 of ddtheta for the usual trajectories).
        max_rel_std_g_h: Acquire threshold on sqrt(var_g_h)/|g_h|.
        max_rel_std_j_h: Acquire threshold on sqrt(var_j_h)/|j_h|.
        release_factor: Trust is lost when a relative std exceeds this x its acquire threshold.
        stable_window_s: Window of the stability check (s).
        max_drift_rel: Allowed spread of g_h over the window, relative to |g_h|.
        max_drift_rel_j_h: Allowed spread of j_h over the window, relative to |j_h|.
        excitation_lowpass_rad_s: Cut-off of the two low-passes on ddtheta before the excitation
            measure (rad/s); 0 = none.
        refresh_window_s: Time constant of the short information matrix (present excitation) (s).
        max_drift_from_used_rel: Drift detector: largest |g_h - g_h_used| / |g_h_used| kept trusted.
        max_drift_from_used_rel_j_h: The same for J_H.
        g_h_min_nm, g_h_max_nm: Plausible range of m_H g r_H (Nm).
        j_h_min_kgm2, j_h_max_kgm2: Plausible range of J_H (kg m^2).

    Raises:
        ConfigError: A value out of range (names the key and the allowed range).
    """

    enabled: bool = True
    estimator: str = "best"
    support_level: float = 1.0
    ramp_s: float = 1.0
    excitation_window_s: float = 2.0
    min_excitation: float = 0.05
    max_rel_std_g_h: float = 0.03
    max_rel_std_j_h: float = 0.25
    release_factor: float = 3.0
    stable_window_s: float = 1.0
    max_drift_rel: float = 0.02
    max_drift_rel_j_h: float = 0.10
    excitation_lowpass_rad_s: float = 10.0
    refresh_window_s: float = 0.25
    max_drift_from_used_rel: float = 0.02
    max_drift_from_used_rel_j_h: float = 0.05
    g_h_min_nm: float = 0.2
    g_h_max_nm: float = 20.0
    j_h_min_kgm2: float = 0.0
    j_h_max_kgm2: float = 0.5

    def __post_init__(self) -> None:
        k = "feedforward."
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"expected true/false, got {self.enabled!r}", key=k + "enabled")
        if not isinstance(self.estimator, str) or not self.estimator:
            raise ConfigError("must be an estimator name or 'best'", key=k + "estimator")
        v.in_range(k + "support_level", self.support_level, 0.0, 1.0)
        v.in_range(k + "ramp_s", self.ramp_s, 0.0, 60.0, lo_open=True, unit="s")
        v.in_range(k + "excitation_window_s", self.excitation_window_s, 0.0, 600.0, lo_open=True, unit="s")
        v.in_range(k + "min_excitation", self.min_excitation, 0.0, 1e6)
        v.in_range(k + "max_rel_std_g_h", self.max_rel_std_g_h, 0.0, 1.0, lo_open=True)
        v.in_range(k + "max_rel_std_j_h", self.max_rel_std_j_h, 0.0, 10.0, lo_open=True)
        v.in_range(k + "release_factor", self.release_factor, 1.0, 100.0)
        v.in_range(k + "stable_window_s", self.stable_window_s, 0.0, 600.0, lo_open=True, unit="s")
        v.in_range(k + "max_drift_rel", self.max_drift_rel, 0.0, 1.0, lo_open=True)
        v.in_range(k + "max_drift_rel_j_h", self.max_drift_rel_j_h, 0.0, 10.0, lo_open=True)
        v.in_range(k + "excitation_lowpass_rad_s", self.excitation_lowpass_rad_s, 0.0, 1000.0, unit="rad/s")
        v.in_range(k + "refresh_window_s", self.refresh_window_s, 0.0, 600.0, lo_open=True, unit="s")
        v.in_range(k + "max_drift_from_used_rel", self.max_drift_from_used_rel, 0.0, 1.0, lo_open=True)
        v.in_range(
            k + "max_drift_from_used_rel_j_h", self.max_drift_from_used_rel_j_h, 0.0, 10.0, lo_open=True
        )
        v.in_range(k + "g_h_min_nm", self.g_h_min_nm, 0.0, 50.0, unit="Nm")
        v.in_range(k + "g_h_max_nm", self.g_h_max_nm, 0.0, 50.0, lo_open=True, unit="Nm")
        v.in_range(k + "j_h_min_kgm2", self.j_h_min_kgm2, 0.0, 2.0, unit="kg m^2")
        v.in_range(k + "j_h_max_kgm2", self.j_h_max_kgm2, 0.0, 2.0, lo_open=True, unit="kg m^2")
        if self.g_h_max_nm <= self.g_h_min_nm:
            raise ConfigError(
                "must be above g_h_min_nm", key=k + "g_h_max_nm", allowed=f"> {self.g_h_min_nm:g} Nm"
            )
        if self.j_h_max_kgm2 <= self.j_h_min_kgm2:
            raise ConfigError(
                "must be above j_h_min_kgm2",
                key=k + "j_h_max_kgm2",
                allowed=f"> {self.j_h_min_kgm2:g} kg m^2",
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> FeedForwardConfig:
        """Build from the YAML ``feedforward:`` mapping; unknown keys are rejected.

        Raises:
            ConfigError: Unknown key or invalid value.
        """
        from hil.core.validate import dataclass_from_mapping

        return dataclass_from_mapping(cls, data, "feedforward", source)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return asdict(self)

    def estimator_name(self) -> str:
        """The registry name of the feeding estimator (``best`` resolved)."""
        if self.estimator == "best":
            from hil.core.estimators import BEST_ESTIMATOR

            return BEST_ESTIMATOR
        return self.estimator


class GravityFeedForward:
    """Trust-gated, ramped human gravity feed-forward. See the module docstring.

    Args:
        config: The ``feedforward:`` section.
        dt_s: Tick period (s).

    Attributes:
        ff_nm: Last output tau_ff_h (Nm).
        trusted: The gate is open (the target of ``gain`` is 1).
        status: :class:`TrustStatus` explaining ``trusted``.
        gain: Ramp factor 0..1.
        support_target: Support level asked for (0..1).
        support_eff: Slewed support level in use (0..1).
        g_h_used_nm: Accepted m_H g r_H (Nm) the output is built from.
        j_h_used_kgm2: Accepted J_H at the same instant (kg m^2).
        excitation: Present smallest eigenvalue of E[x x^T].
        active_s: Time with a non-zero output (s).
        max_abs_nm: Largest |ff_nm| so far (Nm).
        ever_trusted: Trust was acquired at least once.
    """

    __slots__ = (
        "cfg",
        "dt_s",
        "ff_nm",
        "trusted",
        "status",
        "gain",
        "support_target",
        "support_eff",
        "g_h_used_nm",
        "j_h_used_kgm2",
        "excitation",
        "active_s",
        "max_abs_nm",
        "ever_trusted",
        "_r11",
        "_r12",
        "_r22",
        "_a",
        "_ramp_step",
        "_dec",
        "_dec_count",
        "_ring_g",
        "_ring_j",
        "_ring_n",
        "_ring_i",
        "_stable",
        "_diverged",
        "_c_lp",
        "_lp1",
        "_lp2",
        "_lp_primed",
        "excitation_now",
        "_as",
        "_s11",
        "_s12",
        "_s22",
    )

    def __init__(self, config: FeedForwardConfig, *, dt_s: float) -> None:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ConfigError(f"dt must be > 0, got {dt_s!r}", key="loop.period_s")
        self.cfg = config
        self.dt_s = float(dt_s)
        self._a = min(1.0, self.dt_s / config.excitation_window_s)
        self._as = min(1.0, self.dt_s / config.refresh_window_s)
        g = config.excitation_lowpass_rad_s
        self._c_lp = g * self.dt_s / (1.0 + g * self.dt_s) if g > 0.0 else 1.0
        self._ramp_step = self.dt_s / config.ramp_s
        self._dec = max(1, int(round(config.stable_window_s / self.dt_s / _RING)))
        self._ring_g = [0.0] * _RING
        self._ring_j = [0.0] * _RING
        self.support_target = float(config.support_level)
        self.reset()

    def reset(self) -> None:
        """Close the gate, forget the windows and the divergence latch (new session)."""
        self.ff_nm = 0.0
        self.trusted = False
        self.status = TrustStatus.DISABLED if not self.cfg.enabled else TrustStatus.NO_EXCITATION
        self.gain = 0.0
        self.support_eff = self.support_target
        self.g_h_used_nm = 0.0
        self.j_h_used_kgm2 = 0.0
        self.excitation = 0.0
        self.active_s = 0.0
        self.max_abs_nm = 0.0
        self.ever_trusted = False
        self._r11 = self._r12 = self._r22 = 0.0
        self._lp1 = self._lp2 = 0.0
        self._lp_primed = False
        self._s11 = self._s12 = self._s22 = 0.0
        self.excitation_now = 0.0
        self._dec_count = 0
        self._ring_n = 0
        self._ring_i = 0
        self._stable = False
        self._diverged = False

    def set_support(self, level: float) -> None:
        """Set the clinician's support level (0..1); the output slews to it over ``ramp_s``.

        Raises:
            ConfigError: ``level`` is not a finite number in [0, 1].
        """
        self.support_target = v.in_range("support_level", level, 0.0, 1.0)

    @property
    def diverged_latched(self) -> bool:
        """The feeding estimator diverged since the last :meth:`reset`."""
        return self._diverged

    @realtime
    def update(
        self,
        theta_rad: float,
        ddtheta_rad_s2: float,
        j_h_kgm2: float,
        g_h_nm: float,
        var_j_h: float,
        var_g_h: float,
        diverged: bool,
        apply: bool = True,
        keep_gain: bool = False,
    ) -> float:
        """One tick: update the trust windows and return tau_ff_h (Nm). Allocation-free.

        Args:
            theta_rad: Filtered joint angle (rad).
            ddtheta_rad_s2: Filtered joint acceleration (rad/s^2) (excitation measure).
            j_h_kgm2, g_h_nm: The feeding estimator's present estimate.
            var_j_h, var_g_h: Its variances ((kg m^2)^2, Nm^2).
            diverged: Its divergence flag.
            apply: False while the service commands no torque: the trust windows keep running,
                the output is 0 and the gain restarts from 0 (ramps in again) when applied.
            keep_gain: With ``apply`` False: the gain is kept, not reset (a latched fault whose
                quick stop holds the arm with the drive's own current: the hold resumed from it
                by transition 16 needs the patient's gravity in full from its first tick, or the
                arm sags by what the ramp leaves out).

        Returns:
            The human gravity feed-forward (Nm), before the supervisor's clamps.
        """
        cfg = self.cfg
        c = math.cos(theta_rad)
        finite_in = math.isfinite(c) and math.isfinite(ddtheta_rad_s2)
        # excitation: EWMA of x x^T, x = [ddtheta, cos theta]
        if finite_in:
            if self._lp_primed:
                cl = self._c_lp
                self._lp1 += cl * (ddtheta_rad_s2 - self._lp1)
                self._lp2 += cl * (self._lp1 - self._lp2)
            else:
                self._lp1 = self._lp2 = ddtheta_rad_s2 if self._c_lp >= 1.0 else 0.0
                self._lp_primed = True
            dd = self._lp2
            a = self._a
            self._r11 += a * (dd * dd - self._r11)
            self._r12 += a * (dd * c - self._r12)
            self._r22 += a * (c * c - self._r22)
            tr = self._r11 + self._r22
            dif = self._r11 - self._r22
            self.excitation = 0.5 * (tr - math.sqrt(dif * dif + 4.0 * self._r12 * self._r12))
            a = self._as
            self._s11 += a * (dd * dd - self._s11)
            self._s12 += a * (dd * c - self._s12)
            self._s22 += a * (c * c - self._s22)
            dif = self._s11 - self._s22
            self.excitation_now = 0.5 * (
                self._s11 + self._s22 - math.sqrt(dif * dif + 4.0 * self._s12 * self._s12)
            )
        est_finite = math.isfinite(j_h_kgm2) and math.isfinite(g_h_nm)
        if diverged or not est_finite:
            self._diverged = True
        # stability window (decimated ring of the estimate)
        self._dec_count += 1
        refresh = False
        if self._dec_count >= self._dec and est_finite and not self._diverged:
            self._dec_count = 0
            i = self._ring_i
            self._ring_g[i] = g_h_nm
            self._ring_j[i] = j_h_kgm2
            self._ring_i = (i + 1) % _RING
            if self._ring_n < _RING:
                self._ring_n += 1
            self._stable = self._ring_n >= _RING and self._window_stable()
            refresh = True
        # trust decision
        if self._diverged:
            self.trusted = False
            self.status = TrustStatus.DIVERGED
        elif not cfg.enabled:
            self.trusted = False
            self.status = TrustStatus.DISABLED
        else:
            ag = abs(g_h_nm)
            aj = abs(j_h_kgm2)
            plausible = (
                cfg.g_h_min_nm <= g_h_nm <= cfg.g_h_max_nm
                and cfg.j_h_min_kgm2 <= j_h_kgm2 <= cfg.j_h_max_kgm2
            )
            rel_g = math.sqrt(var_g_h) / ag if ag > 0.0 and var_g_h >= 0.0 else math.inf
            rel_j = math.sqrt(var_j_h) / aj if aj > 0.0 and var_j_h >= 0.0 else math.inf
            cov_ok = rel_g <= cfg.max_rel_std_g_h and rel_j <= cfg.max_rel_std_j_h
            exc_ok = self.excitation >= cfg.min_excitation and self.excitation_now >= cfg.min_excitation
            if self.trusted:
                f = cfg.release_factor
                gu = self.g_h_used_nm
                ju = self.j_h_used_kgm2
                if not plausible:
                    self.trusted = False
                    self.status = TrustStatus.IMPLAUSIBLE
                elif abs(g_h_nm - gu) > cfg.max_drift_from_used_rel * abs(gu) or (
                    abs(j_h_kgm2 - ju) > cfg.max_drift_from_used_rel_j_h * abs(ju)
                ):
                    self.trusted = False
                    self.status = TrustStatus.DRIFT
                elif not self._stable:
                    self.trusted = False
                    self.status = TrustStatus.UNSTABLE
                elif rel_g > f * cfg.max_rel_std_g_h or rel_j > f * cfg.max_rel_std_j_h:
                    self.trusted = False
                    self.status = TrustStatus.COVARIANCE
                elif refresh and cov_ok and exc_ok:
                    self.g_h_used_nm = g_h_nm
                    self.j_h_used_kgm2 = j_h_kgm2
            elif not exc_ok:
                self.status = TrustStatus.NO_EXCITATION
            elif not cov_ok:
                self.status = TrustStatus.COVARIANCE
            elif not self._stable:
                self.status = TrustStatus.UNSTABLE
            elif not plausible:
                self.status = TrustStatus.IMPLAUSIBLE
            elif refresh:
                self.trusted = True
                self.ever_trusted = True
                self.status = TrustStatus.TRUSTED
                self.g_h_used_nm = g_h_nm
                self.j_h_used_kgm2 = j_h_kgm2
        # ramps
        step = self._ramp_step
        if not apply:
            if not keep_gain:
                self.gain = 0.0
        elif self.trusted:
            g = self.gain + step
            self.gain = g if g < 1.0 else 1.0
        else:
            g = self.gain - step
            self.gain = g if g > 0.0 else 0.0
        s = self.support_eff
        tgt = self.support_target
        if s < tgt:
            s = s + step if s + step < tgt else tgt
        elif s > tgt:
            s = s - step if s - step > tgt else tgt
        self.support_eff = s
        ff = self.gain * s * self.g_h_used_nm * c if finite_in and apply else 0.0
        self.ff_nm = ff
        if ff != 0.0:
            self.active_s += self.dt_s
            if abs(ff) > self.max_abs_nm:
                self.max_abs_nm = abs(ff)
        return ff

    @realtime
    def _window_stable(self) -> bool:
        rg = self._ring_g
        rj = self._ring_j
        gmin = gmax = rg[0]
        jmin = jmax = rj[0]
        for k in range(1, _RING):
            x = rg[k]
            if x < gmin:
                gmin = x
            elif x > gmax:
                gmax = x
            y = rj[k]
            if y < jmin:
                jmin = y
            elif y > jmax:
                jmax = y
        gref = abs(rg[(self._ring_i - 1) % _RING])
        jref = abs(rj[(self._ring_i - 1) % _RING])
        return (gmax - gmin) <= self.cfg.max_drift_rel * gref and (
            jmax - jmin
        ) <= self.cfg.max_drift_rel_j_h * jref

    def snapshot(self) -> dict[str, Any]:
        """State for the control socket (allocates; off the tick)."""
        return {
            "ff_nm": self.ff_nm,
            "trusted": self.trusted,
            "status": self.status.value,
            "gain": self.gain,
            "support_target": self.support_target,
            "support_eff": self.support_eff,
            "g_h_used_nm": self.g_h_used_nm,
            "excitation": self.excitation,
            "active_s": self.active_s,
            "max_abs_nm": self.max_abs_nm,
        }


__all__ = ["TrustStatus", "FeedForwardConfig", "GravityFeedForward"]
