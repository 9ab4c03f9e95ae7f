"""Convergence metrics of parameter estimates (offline, numpy; never called in the tick).

All functions take a time vector ``t_s`` (s, increasing) and an estimate trajectory of the same
length. Settling times are measured from the start of the run (t = ``t_s[0]``) and are ``None``
when the estimate is outside the band at the last sample ("never settles").

Definitions (``tol`` = 0.02 by default):

* ``truth`` (our headline, ``t_2pct``): the first time after which ``|w(t) - w*| <= tol |w*|`` for
  every later sample, w* the true parameter. Both parameters: the later of the two.
* ``final`` ("stepinfo-like", ``t_stepinfo``; what the paper most likely used, having MATLAB):
  the band is ``tol |w_final|`` around the final value ``w_final = w(t_end)``, i.e. the classic
  "within 2 % of the final value" settling time. It does not need the truth, and it rewards an
  estimate that settles on a biased value.
* ``range``: the current MATLAB ``stepinfo`` algorithm with data: band ``tol |w_final - w_init|``.
* ``peak``: MATLAB R2021a's wording: band ``tol * max_t |w(t) - w_final|``.

The paper's "average settling time" is ambiguous (average over runs, or over the two
parameters). We report the mean over runs of the both-parameters time (the later of the two) as
``*_s_mean``, and keep the per-parameter times in the detailed output.

IQR: ``numpy.percentile`` with linear interpolation (q75 - q25). MATLAB's ``iqr`` uses a
different quantile rule (midpoints of n equal-probability bins); for n = 10 both are reported by
:func:`iqr` (``method="matlab"``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hil.errors import ConfigError

SETTLING_DEFINITIONS = ("truth", "final", "range", "peak")


def settling_time_band(t_s: np.ndarray, est: np.ndarray, lo: float, hi: float) -> float | None:
    """First time after which ``lo <= est <= hi`` for all later samples, or None.

    Args:
        t_s: Time (s), shape (n,).
        est: Estimate, shape (n,). Non-finite samples count as outside the band.
        lo: Lower edge of the band.
        hi: Upper edge of the band.

    Raises:
        ConfigError: Shapes differ or the arrays are empty.
    """
    t_s = np.asarray(t_s, dtype=float)
    est = np.asarray(est, dtype=float)
    if t_s.shape != est.shape or t_s.ndim != 1 or t_s.size == 0:
        raise ConfigError(
            f"t_s {t_s.shape} and est {est.shape} must be equal non-empty 1-D shapes", key="metrics"
        )
    outside = ~((est >= lo) & (est <= hi))  # NaN -> outside
    if outside[-1]:
        return None
    idx = np.flatnonzero(outside)
    if idx.size == 0:
        return float(t_s[0])
    return float(t_s[idx[-1] + 1])


def settling_time(
    t_s: np.ndarray,
    est: np.ndarray,
    *,
    definition: str = "truth",
    truth: float | None = None,
    tol: float = 0.02,
) -> float | None:
    """Settling time of one parameter under one of :data:`SETTLING_DEFINITIONS`.

    Args:
        t_s: Time (s).
        est: Estimate trajectory.
        definition: ``"truth"``, ``"final"``, ``"range"`` or ``"peak"`` (see module docstring).
        truth: True value (required for ``"truth"``).
        tol: Relative band half-width (0.02 = 2 %).

    Returns:
        Settling time (s) or None if it never settles.

    Raises:
        ConfigError: Unknown definition, missing truth, tol not in (0, 1).
    """
    if not 0.0 < tol < 1.0:
        raise ConfigError(f"{tol!r} is out of range", key="metrics.tol", allowed="(0, 1)")
    est = np.asarray(est, dtype=float)
    if definition == "truth":
        if truth is None or not math.isfinite(truth):
            raise ConfigError("needs a finite truth", key="metrics.truth")
        centre, half = truth, tol * abs(truth)
    elif definition in ("final", "range", "peak"):
        centre = float(est[-1])
        if not math.isfinite(centre):
            return None
        if definition == "final":
            half = tol * abs(centre)
        elif definition == "range":
            half = tol * abs(centre - float(est[0]))
        else:
            err = np.abs(est - centre)
            half = tol * float(np.nanmax(err)) if err.size else 0.0
    else:
        raise ConfigError(
            f"unknown definition {definition!r}",
            key="metrics.definition",
            allowed=", ".join(SETTLING_DEFINITIONS),
        )
    return settling_time_band(t_s, est, centre - half, centre + half)


def joint_settling_time(
    t_s: np.ndarray,
    ests: Sequence[np.ndarray],
    *,
    definition: str = "truth",
    truths: Sequence[float] | None = None,
    tol: float = 0.02,
) -> float | None:
    """Time after which *every* parameter has settled (the latest of them), or None."""
    times = []
    for i, est in enumerate(ests):
        truth = None if truths is None else truths[i]
        ts = settling_time(t_s, est, definition=definition, truth=truth, tol=tol)
        if ts is None:
            return None
        times.append(ts)
    return max(times)


def error_pct(est: np.ndarray | float, truth: float) -> np.ndarray | float:
    """Relative error ``100 (est - truth) / truth`` (%), signed.

    Raises:
        ConfigError: truth is zero or not finite.
    """
    if not math.isfinite(truth) or truth == 0.0:
        raise ConfigError(f"truth {truth!r} must be finite and non-zero", key="metrics.truth")
    return 100.0 * (np.asarray(est, dtype=float) - truth) / truth


def max_error_pct_after(
    t_s: np.ndarray, ests: Sequence[np.ndarray], truths: Sequence[float], t_after_s: float
) -> float:
    """Largest |relative error| (%) of any parameter over ``t >= t_after_s``.

    Returns:
        The maximum (inf if any value is non-finite, nan if no sample is that late).
    """
    t_s = np.asarray(t_s, dtype=float)
    mask = t_s >= t_after_s - 1e-12
    if not mask.any():
        return math.nan
    worst = 0.0
    for est, truth in zip(ests, truths, strict=True):
        e = np.abs(error_pct(np.asarray(est, dtype=float)[mask], truth))
        m = float(np.max(e)) if np.all(np.isfinite(e)) else math.inf
        worst = max(worst, m)
    return worst


def final_error_pct(est: np.ndarray, truth: float) -> float:
    """Signed relative error (%) of the last sample."""
    return float(error_pct(float(np.asarray(est, dtype=float)[-1]), truth))


def iqr(values: Sequence[float], *, method: str = "linear") -> float:
    """Interquartile range q75 - q25 over runs.

    Args:
        values: One value per run.
        method: ``"linear"`` (numpy default) or ``"matlab"`` (MATLAB ``prctile``: the i-th sorted
            value sits at percentile 100 (i - 0.5)/n, linear in between, clamped at the ends).

    Raises:
        ConfigError: Empty input or unknown method.
    """
    x = np.sort(np.asarray(values, dtype=float))
    if x.size == 0:
        raise ConfigError("no values", key="metrics.iqr")
    if method == "linear":
        q25, q75 = np.percentile(x, [25.0, 75.0])
        return float(q75 - q25)
    if method == "matlab":
        n = x.size
        pos = 100.0 * (np.arange(1, n + 1) - 0.5) / n
        q25, q75 = np.interp([25.0, 75.0], pos, x)
        return float(q75 - q25)
    raise ConfigError(f"unknown method {method!r}", key="metrics.iqr.method", allowed="linear, matlab")


__all__ = [
    "SETTLING_DEFINITIONS",
    "settling_time_band",
    "settling_time",
    "joint_settling_time",
    "error_pct",
    "max_error_pct_after",
    "final_error_pct",
    "iqr",
]
