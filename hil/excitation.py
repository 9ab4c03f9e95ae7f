"""An identification exercise: a multi-sine reference chosen for information (issue 11).

The default passive exercise is one sinusoid: its acceleration regressor is a single frequency,
strongly correlated with cos(theta), and half of its most informative samples (the acceleration
peaks) fall on velocity reversals, where the friction model is wrong and ``kalman_iv`` does not
learn. :class:`IdentificationTrajectory` instead sums ``harmonics`` sines of a base period,
with amplitudes and phases that maximise the determinant of the Fisher information of the
estimation model (D-optimal design)::

    F = sum_k m_k x_k x_k^T,  x_k = [ddtheta_k s_J, cos(theta_k)],  m_k = 1 if |dtheta_k| >= v_min

(s_J = ``accel_scale_s2`` makes both entries dimensionless; m_k masks the samples the estimator
skips) over one period, subject to the clinician's limits: the range of motion [rom_min, rom_max],
|dtheta| <= ``max_speed_rad_s`` and |ddtheta| <= ``max_accel_rad_s2``. The search is a seeded
random search over amplitudes and phases (numpy, at construction only); every candidate is
scaled to the tightest of the three limits, so the chosen reference always respects them.

It has the interface of :class:`hil.controller.PassiveRomTrajectory` (``evaluate(t)``, the
reference attributes, ``done``, ``repetitions_done``, ``rom_min_rad``/``rom_max_rad``) and the
same quintic amplitude ramp in and out, so the service and the simulation can run it in its place.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil import validate as v
from hil.errors import ConfigError, NonFiniteError
from hil.controller import quintic_smoothstep


def design_multisine(
    *,
    rom_min_rad: float,
    rom_max_rad: float,
    max_speed_rad_s: float,
    max_accel_rad_s2: float,
    period_s: float,
    harmonics: int,
    v_min_rad_s: float = 0.1,
    accel_scale_s2: float = 0.1,
    candidates: int = 400,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """D-optimal multi-sine: (amplitudes (rad), phases (rad), log det F per sample).

    Raises:
        ConfigError: Limits out of range (names the key).
    """
    lo = v.in_range("exercise.rom_min_rad", rom_min_rad, -1.6, 1.6, unit="rad")
    hi = v.in_range("exercise.rom_max_rad", rom_max_rad, -1.6, 1.6, unit="rad")
    if hi - lo < 0.05:
        raise ConfigError("the identification exercise needs a range of motion of at least 0.05 rad",
                          key="exercise.rom_max_rad", allowed=f"> {lo + 0.05:g} rad")
    vmax = v.in_range("exercise.max_speed_rad_s", max_speed_rad_s, 0.0, 4.0, lo_open=True, unit="rad/s")
    amax = v.in_range("exercise.max_accel_rad_s2", max_accel_rad_s2, 0.0, 50.0, lo_open=True, unit="rad/s^2")
    period = v.in_range("exercise.period_s", period_s, 0.5, 60.0, unit="s")
    k_max = v.integer("exercise.harmonics", harmonics, 1, 8)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    n = 1000
    t = np.arange(n) * (period / n)
    w = 2.0 * np.pi * np.arange(1, k_max + 1) / period
    rng = np.random.Generator(np.random.PCG64(seed))
    best = (None, None, -np.inf)
    for i in range(candidates):
        if i == 0:  # the plain sinusoid is a candidate: the design never does worse than it
            a = np.zeros(k_max)
            a[0] = 1.0
            ph = np.zeros(k_max)
        else:
            a = rng.uniform(0.0, 1.0, k_max) / np.arange(1, k_max + 1) ** rng.uniform(0.0, 2.0)
            ph = rng.uniform(0.0, 2.0 * np.pi, k_max)
        arg = np.outer(t, w) + ph
        th = np.sin(arg) @ a
        dth = np.cos(arg) @ (a * w)
        ddth = -np.sin(arg) @ (a * w * w)
        scale = min(half / np.max(np.abs(th)), vmax / np.max(np.abs(dth)), amax / np.max(np.abs(ddth)))
        th, dth, ddth = centre + scale * th, scale * dth, scale * ddth
        m = np.abs(dth) >= v_min_rad_s
        if m.sum() < n // 10:
            continue
        x = np.stack([ddth[m] * accel_scale_s2, np.cos(th[m])])
        f = x @ x.T / n
        ld = float(np.log(max(np.linalg.det(f), 1e-300)))
        if ld > best[2]:
            best = (a * scale, ph, ld)
    assert best[0] is not None
    return np.asarray(best[0]), np.asarray(best[1]), best[2]


class IdentificationTrajectory:
    """Multi-sine identification exercise within the clinician's limits (module docstring).

    Args:
        rom_min_rad, rom_max_rad: Range of motion the reference stays in (rad).
        max_speed_rad_s: Largest |dtheta_ref| (rad/s).
        max_accel_rad_s2: Largest |ddtheta_ref| (rad/s^2).
        period_s: Base period (s); the reference repeats with it.
        harmonics: Number of sines (1..8).
        repetitions: Periods to run.
        ramp_s: Quintic amplitude ramp in and out (s).
        seed: Seed of the design search.

    Raises:
        ConfigError: A limit or parameter out of range.
    """

    kind = "identification"
    __slots__ = ("amplitude_rad", "period_s", "centre_rad", "ramp_s", "repetitions", "total_s", "theta_ref_rad",
                 "dtheta_ref_rad_s", "ddtheta_ref_rad_s2", "repetitions_done", "done", "amplitudes_rad",
                 "phases_rad", "log_det_information", "max_speed_rad_s", "max_accel_rad_s2", "_lo", "_hi", "_w",
                 "_a", "_ph", "_inv_ramp")

    def __init__(self, *, rom_min_rad: float, rom_max_rad: float, max_speed_rad_s: float = 2.5,
                 max_accel_rad_s2: float = 10.0, period_s: float = 2.0, harmonics: int = 4, repetitions: int = 3,
                 ramp_s: float = 0.0, seed: int = 0) -> None:
        a, ph, ld = design_multisine(rom_min_rad=rom_min_rad, rom_max_rad=rom_max_rad,
                                     max_speed_rad_s=max_speed_rad_s, max_accel_rad_s2=max_accel_rad_s2,
                                     period_s=period_s, harmonics=harmonics, seed=seed)
        self.repetitions = v.integer("exercise.repetitions", repetitions, 1, 100000)
        self.period_s = float(period_s)
        self.total_s = self.repetitions * self.period_s
        self.ramp_s = v.in_range("exercise.ramp_s", ramp_s, 0.0, 0.5 * self.total_s, unit="s")
        self._inv_ramp = 1.0 / self.ramp_s if self.ramp_s > 0.0 else 0.0
        self._lo = float(rom_min_rad)
        self._hi = float(rom_max_rad)
        self.centre_rad = 0.5 * (self._lo + self._hi)
        self.max_speed_rad_s = float(max_speed_rad_s)
        self.max_accel_rad_s2 = float(max_accel_rad_s2)
        self.amplitudes_rad = a
        self.phases_rad = ph
        self.log_det_information = ld
        self.amplitude_rad = float(np.sum(np.abs(a)))  # a bound of the excursion (for reports)
        self._w = [2.0 * math.pi * (k + 1) / self.period_s for k in range(len(a))]
        self._a = [float(x) for x in a]
        self._ph = [float(x) for x in ph]
        if self.ramp_s > 0.0:
            # the envelope's derivatives add speed and acceleration during the ramps: lengthen
            # the ramp (by 25 % steps, at most to half the exercise) until the limits hold there too
            while not self._ramps_within_limits() and self.ramp_s * 1.25 <= 0.5 * self.total_s:
                self.ramp_s *= 1.25
                self._inv_ramp = 1.0 / self.ramp_s
            if not self._ramps_within_limits():
                raise ConfigError("the identification exercise is too short for its ramps within the limits",
                                  key="exercise.repetitions", allowed=f"> {self.repetitions}")
        self.theta_ref_rad = self.centre_rad + self._offset0()
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0
        self.repetitions_done = 0
        self.done = False

    def _ramps_within_limits(self) -> bool:
        dt = 0.001
        n = int(self.ramp_s / dt) + 1
        for t0 in (0.0, self.total_s - self.ramp_s):
            for k in range(n + 1):
                self.evaluate(t0 + k * dt)
                if (abs(self.dtheta_ref_rad_s) > self.max_speed_rad_s * 1.0001
                        or abs(self.ddtheta_ref_rad_s2) > self.max_accel_rad_s2 * 1.0001
                        or not self._lo - 1e-9 <= self.theta_ref_rad <= self._hi + 1e-9):
                    return False
        return True

    def _offset0(self) -> float:
        return sum(a * math.sin(p) for a, p in zip(self._a, self._ph)) if self.ramp_s == 0.0 else 0.0

    @property
    def rom_min_rad(self) -> float:
        """Lower edge of the range the design keeps to (rad)."""
        return self._lo

    @property
    def rom_max_rad(self) -> float:
        """Upper edge of the range the design keeps to (rad)."""
        return self._hi

    def evaluate(self, t_s: float) -> None:
        """Set the reference for exercise time ``t_s`` (s); at rest at the ends.

        Raises:
            NonFiniteError: ``t_s`` is not finite (attributes unchanged).
        """
        if not math.isfinite(t_s):
            raise NonFiniteError(f"trajectory evaluated at t = {t_s!r} s")
        total = self.total_s
        if t_s <= 0.0 or t_s >= total:
            t_c = 0.0 if t_s <= 0.0 else total
            self.done = t_s >= total
            self.repetitions_done = self.repetitions if self.done else 0
            if self.ramp_s > 0.0:
                self.theta_ref_rad = self.centre_rad
                self.dtheta_ref_rad_s = 0.0
                self.ddtheta_ref_rad_s2 = 0.0
                return
            t_s = t_c
        th = dth = ddth = 0.0
        for a, w, p in zip(self._a, self._w, self._ph):
            s = math.sin(w * t_s + p)
            c = math.cos(w * t_s + p)
            th += a * s
            dth += a * w * c
            ddth -= a * w * w * s
        ramp = self.ramp_s
        if ramp > 0.0 and (t_s < ramp or t_s > total - ramp):
            u = t_s * self._inv_ramp if t_s < ramp else (total - t_s) * self._inv_ramp
            sgn = 1.0 if t_s < ramp else -1.0
            e, de, dde = quintic_smoothstep(u)
            de *= sgn * self._inv_ramp
            dde *= self._inv_ramp * self._inv_ramp
            th, dth, ddth = e * th, de * th + e * dth, dde * th + 2.0 * de * dth + e * ddth
        self.theta_ref_rad = self.centre_rad + th
        self.dtheta_ref_rad_s = dth
        self.ddtheta_ref_rad_s2 = ddth
        if not self.done:
            self.repetitions_done = min(self.repetitions, int(t_s / self.period_s))

    def describe(self) -> dict[str, Any]:
        """The design, JSON-ready."""
        return {"kind": self.kind, "rom_min_rad": self._lo, "rom_max_rad": self._hi, "period_s": self.period_s,
                "max_speed_rad_s": self.max_speed_rad_s, "max_accel_rad_s2": self.max_accel_rad_s2,
                "amplitudes_rad": self._a, "phases_rad": self._ph, "log_det_information": self.log_det_information,
                "repetitions": self.repetitions, "ramp_s": self.ramp_s}


__all__ = ["IdentificationTrajectory", "design_multisine"]
