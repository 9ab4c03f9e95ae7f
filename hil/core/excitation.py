"""An identification exercise: a multi-sine reference chosen for information.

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

It has the interface of :class:`hil.core.controller.PassiveRomTrajectory` (``evaluate(t)``, the
reference attributes, ``done``, ``repetitions_done``, ``rom_min_rad``/``rom_max_rad``) and the
same quintic amplitude ramp in and out, so the service and the simulation can run it in its place.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from hil.core import validate as v
from hil.core.controller import quintic_smoothstep
from hil.core.interaction import KIND_ALIASES, KINDS, check_kind
from hil.errors import ConfigError, NonFiniteError


def design_multisine(
    *,
    rom_min_rad: float,
    rom_max_rad: float,
    max_speed_rad_s: float,
    max_accel_rad_s2: float,
    period_s: float,
    harmonics: int,
    v_min_rad_s: float = 0.1,
    holdoff_s: float = 0.0,
    accel_scale_s2: float = 0.1,
    candidates: int = 400,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """D-optimal multi-sine: (amplitudes (rad), phases (rad), log det F per sample).

    The mask m_k drops the samples ``kalman_iv`` drops: |dtheta| < ``v_min_rad_s`` and the
    ``holdoff_s`` after them (periodically: the design repeats).

    Raises:
        ConfigError: Limits out of range (names the key).
    """
    lo = v.in_range("exercise.rom_min_rad", rom_min_rad, -1.6, 1.6, unit="rad")
    hi = v.in_range("exercise.rom_max_rad", rom_max_rad, -1.6, 1.6, unit="rad")
    if hi - lo < 0.05:
        raise ConfigError(
            "the identification exercise needs a range of motion of at least 0.05 rad",
            key="exercise.rom_max_rad",
            allowed=f"> {lo + 0.05:g} rad",
        )
    vmax = v.in_range("exercise.max_speed_rad_s", max_speed_rad_s, 0.0, 4.0, lo_open=True, unit="rad/s")
    amax = v.in_range("exercise.max_accel_rad_s2", max_accel_rad_s2, 0.0, 50.0, lo_open=True, unit="rad/s^2")
    period = v.in_range("exercise.period_s", period_s, 0.5, 60.0, unit="s")
    k_max = v.integer("exercise.harmonics", harmonics, 1, 8)
    hold = v.in_range("exercise.holdoff_s", holdoff_s, 0.0, 1.0, unit="s")
    n_cand = v.integer("exercise.candidates", candidates, 1, 100000)
    a, ph, ld = _design_cached(
        lo, hi, vmax, amax, period, k_max, float(v_min_rad_s), hold, float(accel_scale_s2), n_cand, int(seed)
    )
    return a.copy(), ph.copy(), ld


@functools.lru_cache(maxsize=32)
def _design_cached(
    lo: float,
    hi: float,
    vmax: float,
    amax: float,
    period: float,
    k_max: int,
    v_min_rad_s: float,
    holdoff_s: float,
    accel_scale_s2: float,
    candidates: int,
    seed: int,
) -> tuple[np.ndarray, np.ndarray, float]:
    # vectorised over the candidates, in batches (a set_exercise runs it in the loop's command slot:
    # cached, so a range asked for before costs nothing)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo)
    n = 500
    t = np.arange(n) * (period / n)
    hold_n = int(round(holdoff_s / (period / n)))
    w = 2.0 * np.pi * np.arange(1, k_max + 1) / period
    rng = np.random.Generator(np.random.PCG64(seed))
    amps = rng.uniform(0.0, 1.0, (candidates, k_max)) / np.arange(1, k_max + 1) ** rng.uniform(
        0.0, 2.0, (candidates, 1)
    )
    phs = rng.uniform(0.0, 2.0 * np.pi, (candidates, k_max))
    amps[0] = 0.0  # the plain sinusoid is a candidate: the design never does worse than it
    amps[0, 0] = 1.0
    phs[0] = 0.0
    best = (amps[0], phs[0], -np.inf)
    for b0 in range(0, candidates, 100):
        a = amps[b0 : b0 + 100]
        ph = phs[b0 : b0 + 100]
        arg = t[None, :, None] * w[None, None, :] + ph[:, None, :]  # (C, n, K)
        sn, cs_ = np.sin(arg), np.cos(arg)
        th = np.einsum("cnk,ck->cn", sn, a)
        dth = np.einsum("cnk,ck->cn", cs_, a * w)
        ddth = -np.einsum("cnk,ck->cn", sn, a * w * w)
        scale = np.minimum(
            np.minimum(half / np.max(np.abs(th), axis=1), vmax / np.max(np.abs(dth), axis=1)),
            amax / np.max(np.abs(ddth), axis=1),
        )[:, None]
        th, dth, ddth = centre + scale * th, scale * dth, scale * ddth
        slow = (np.abs(dth) < v_min_rad_s).astype(np.int64)
        # not slow, nor within the hold-off after a slow sample (periodic: the design repeats)
        cs = np.concatenate(
            (
                np.zeros((len(a), 1), dtype=np.int64),
                np.cumsum(np.concatenate((slow[:, n - hold_n :], slow), axis=1), axis=1),
            ),
            axis=1,
        )
        m = (cs[:, hold_n + 1 :] - cs[:, :n] == 0).astype(float)
        x1 = ddth * accel_scale_s2
        x2 = np.cos(th)
        f11 = np.sum(m * x1 * x1, axis=1) / n
        f12 = np.sum(m * x1 * x2, axis=1) / n
        f22 = np.sum(m * x2 * x2, axis=1) / n
        det = f11 * f22 - f12 * f12
        det[np.sum(m, axis=1) < n // 10] = 0.0
        ld = np.log(np.maximum(det, 1e-300))
        i = int(np.argmax(ld))
        if ld[i] > best[2]:
            best = (a[i] * scale[i, 0], ph[i].copy(), float(ld[i]))
    a_best, ph_best, ld_best = best
    if not np.isfinite(ld_best):
        raise ConfigError("no multi-sine fits these limits", key="exercise.max_speed_rad_s")
    a_best = np.asarray(a_best, dtype=float)
    a_best.flags.writeable = False
    ph_best = np.asarray(ph_best, dtype=float)
    ph_best.flags.writeable = False
    return a_best, ph_best, ld_best


def _rest_start_s(a: np.ndarray, ph: np.ndarray, period_s: float) -> float:
    """Time in [0, period) of the multi-sine's velocity zero with the largest |acceleration| (s)."""
    w = 2.0 * np.pi * np.arange(1, len(a) + 1) / period_s

    def vel(t: float) -> float:
        return float(np.cos(w * t + ph) @ (a * w))

    n = 2000
    ts = np.arange(n + 1) * (period_s / n)
    dth = np.cos(np.outer(ts, w) + ph) @ (a * w)
    best_t, best_acc = 0.0, -1.0
    for i in np.nonzero(np.sign(dth[:-1]) != np.sign(dth[1:]))[0]:
        lo, hi = float(ts[i]), float(ts[i + 1])
        for _ in range(50):  # bisection on the sign change
            mid = 0.5 * (lo + hi)
            if (vel(mid) > 0.0) == (vel(lo) > 0.0):
                lo = mid
            else:
                hi = mid
        t = 0.5 * (lo + hi)
        acc = abs(float(np.sin(w * t + ph) @ (a * w * w)))
        if acc > best_acc:
            best_t, best_acc = t, acc
    return best_t % period_s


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
        "amplitudes_rad",
        "phases_rad",
        "log_det_information",
        "max_speed_rad_s",
        "max_accel_rad_s2",
        "_lo",
        "_hi",
        "_w",
        "_a",
        "_ph",
        "_inv_ramp",
    )

    def __init__(
        self,
        *,
        rom_min_rad: float,
        rom_max_rad: float,
        max_speed_rad_s: float = 2.5,
        max_accel_rad_s2: float = 10.0,
        period_s: float = 2.0,
        harmonics: int = 4,
        repetitions: int = 3,
        ramp_s: float = 0.0,
        seed: int = 0,
    ) -> None:
        a, ph, ld = design_multisine(
            rom_min_rad=rom_min_rad,
            rom_max_rad=rom_max_rad,
            max_speed_rad_s=max_speed_rad_s,
            max_accel_rad_s2=max_accel_rad_s2,
            period_s=period_s,
            harmonics=harmonics,
            seed=seed,
        )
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
        self.amplitude_rad = 0.5 * (
            float(rom_max_rad) - float(rom_min_rad)
        )  # the range it keeps to, about the centre
        self._w = [2.0 * math.pi * (k + 1) / self.period_s for k in range(len(a))]
        self._a = [float(x) for x in a]
        if self.ramp_s == 0.0:
            # no ramp: start (and end, a whole number of periods later) at rest, on the design's
            # velocity reversal of largest |acceleration|, as the default exercise starts at rest at
            # its extreme: the velocity is continuous, the acceleration steps by at most its limit
            t0 = _rest_start_s(np.asarray(a), np.asarray(ph), self.period_s)
            ph = np.asarray(ph) + np.asarray(self._w) * t0
        self._ph = [float(x) for x in ph]
        if self.ramp_s > 0.0:
            # the envelope's derivatives add speed and acceleration during the ramps: lengthen
            # the ramp (by 25 % steps, at most to half the exercise) until the limits hold there too
            while not self._ramps_within_limits() and self.ramp_s * 1.25 <= 0.5 * self.total_s:
                self.ramp_s *= 1.25
                self._inv_ramp = 1.0 / self.ramp_s
            if not self._ramps_within_limits():
                raise ConfigError(
                    "the identification exercise is too short for its ramps within the limits",
                    key="exercise.repetitions",
                    allowed=f"> {self.repetitions}",
                )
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
                if (
                    abs(self.dtheta_ref_rad_s) > self.max_speed_rad_s * 1.0001
                    or abs(self.ddtheta_ref_rad_s2) > self.max_accel_rad_s2 * 1.0001
                    or not self._lo - 1e-9 <= self.theta_ref_rad <= self._hi + 1e-9
                ):
                    return False
        return True

    def _offset0(self) -> float:
        return (
            sum(a * math.sin(p) for a, p in zip(self._a, self._ph, strict=True))
            if self.ramp_s == 0.0
            else 0.0
        )

    @property
    def start_rad(self) -> float:
        """Angle the reference starts (and ends) at, at rest (rad): the centre with a ramp."""
        return self.centre_rad + self._offset0()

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
        for a, w, p in zip(self._a, self._w, self._ph):  # noqa: B905 - runs every tick; the tuples are built together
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
        return {
            "kind": self.kind,
            "rom_min_rad": self._lo,
            "rom_max_rad": self._hi,
            "period_s": self.period_s,
            "max_speed_rad_s": self.max_speed_rad_s,
            "max_accel_rad_s2": self.max_accel_rad_s2,
            "amplitudes_rad": self._a,
            "phases_rad": self._ph,
            "log_det_information": self.log_det_information,
            "repetitions": self.repetitions,
            "ramp_s": self.ramp_s,
        }


EXERCISE_KINDS = (*KINDS, *KIND_ALIASES)
"""Exercise kinds (``exercise.kind``, ``set_exercise``'s ``kind``; :mod:`hil.core.interaction`):
``identification`` runs this module's identification multi-sine, every other kind the range-of-motion
cosine (:class:`hil.core.controller.PassiveRomTrajectory`), which the ``active``, ``assisted`` and
``resistive`` control laws use as the patient's target."""


def check_exercise_kind(value: Any) -> str:
    """An exercise kind of :data:`EXERCISE_KINDS`, returned as given (an alias stays an alias).

    Raises:
        ConfigError: Anything else (names the allowed kinds).
    """
    check_kind(value)
    return str(value)


def make_exercise(
    kind: str, *, amplitude_rad: float, period_s: float, centre_rad: float, repetitions: int, ramp_s: float
) -> Any:
    """The exercise's trajectory.

    ``passive`` (alias ``passive_rom``), ``active``, ``assisted``, ``resistive``: the cosine of ``amplitude_rad`` about ``centre_rad`` with the amplitude ramp
    ``ramp_s``. ``identification``: the multi-sine designed within the same range
    [centre - amplitude, centre + amplitude] (2.5 rad/s, 10 rad/s^2, 4 harmonics of ``period_s``),
    without an amplitude ramp: it starts and ends at rest on one of its velocity reversals, to which
    the service blends from the hold angle (``start_rad``).

    Raises:
        ConfigError: Unknown kind, or parameters out of range.
    """
    kind = check_kind(kind)
    if kind == "identification":
        return IdentificationTrajectory(
            rom_min_rad=centre_rad - amplitude_rad,
            rom_max_rad=centre_rad + amplitude_rad,
            period_s=period_s,
            repetitions=repetitions,
            ramp_s=0.0,
        )
    from hil.core.controller import PassiveRomTrajectory

    return PassiveRomTrajectory(amplitude_rad, period_s, centre_rad, ramp_s, repetitions)


__all__ = [
    "IdentificationTrajectory",
    "design_multisine",
    "EXERCISE_KINDS",
    "check_exercise_kind",
    "make_exercise",
]
