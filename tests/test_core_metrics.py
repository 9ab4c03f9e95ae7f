"""Convergence metrics (hil/core/metrics.py) on constructed trajectories with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core import metrics as m
from hil.errors import ConfigError

T = np.arange(1, 6001) * 0.001  # 1 ms .. 6 s


def _exp(w0, w1, tau):
    return w1 + (w0 - w1) * np.exp(-T / tau)


def test_truth_settling_of_exponential():
    est = _exp(2.0, 1.0, 0.5)  # error 1 * exp(-t/0.5) falls below 2 % at t = 0.5 ln 50
    ts = m.settling_time(T, est, definition="truth", truth=1.0)
    assert ts == pytest.approx(0.5 * math.log(50.0), abs=1.5e-3)


def test_biased_estimate_never_settles_on_truth_but_does_on_final_value():
    est = _exp(2.0, 1.05, 0.5)  # settles 5 % off the truth
    assert m.settling_time(T, est, definition="truth", truth=1.0) is None
    tf = m.settling_time(T, est, definition="final")
    # within 2 % of w_final = ~1.05: error 0.95 exp(-t/0.5) < 0.021
    assert tf == pytest.approx(0.5 * math.log(0.95 / (0.02 * est[-1])), abs=2e-3)


def test_range_and_peak_definitions():
    est = _exp(3.0, 1.0, 0.5)  # w_init - w_final ~ 2, peak error ~ 2
    tr = m.settling_time(T, est, definition="range")
    tp = m.settling_time(T, est, definition="peak")
    assert tr == pytest.approx(0.5 * math.log(1.0 / 0.02), abs=2e-3)
    assert tp == pytest.approx(tr, abs=2e-3)


def test_late_excursion_resets_settling():
    est = np.full_like(T, 1.0)
    est[3000] = 1.5  # one sample out at t = 3.001 s
    assert m.settling_time(T, est, truth=1.0) == pytest.approx(T[3001])
    est[-1] = np.nan  # non-finite last sample: never settled
    assert m.settling_time(T, est, truth=1.0) is None


def test_joint_settling_is_the_later_parameter():
    a = _exp(2.0, 1.0, 0.2)
    b = _exp(2.0, 1.0, 0.6)
    tj = m.joint_settling_time(T, [a, b], truths=[1.0, 1.0])
    assert tj == m.settling_time(T, b, truth=1.0)
    assert m.joint_settling_time(T, [a, b + 1.0], truths=[1.0, 1.0]) is None


def test_max_error_after_and_final_error():
    a = _exp(2.0, 1.0, 0.5)
    b = np.full_like(T, 2.0 * 1.01)
    e = m.max_error_pct_after(T, [a, b], [1.0, 2.0], 1.0)
    assert e == pytest.approx(100.0 * math.exp(-1.0 / 0.5), rel=1e-2)
    assert m.max_error_pct_after(T, [a, b], [1.0, 2.0], 5.9) == pytest.approx(1.0, abs=1e-6)
    assert math.isnan(m.max_error_pct_after(T, [a], [1.0], 100.0))
    assert m.final_error_pct(b, 2.0) == pytest.approx(1.0)
    assert m.final_error_pct(np.array([0.9]), 1.0) == pytest.approx(-10.0)


def test_iqr_methods():
    x = list(range(1, 11))
    assert m.iqr(x) == pytest.approx(4.5)  # numpy linear: 7.75 - 3.25
    assert m.iqr(x, method="matlab") == pytest.approx(5.0)  # MATLAB prctile: 8 - 3
    assert m.iqr([3.0]) == 0.0


def test_bad_input():
    with pytest.raises(ConfigError):
        m.settling_time(T, T, definition="sometime", truth=1.0)
    with pytest.raises(ConfigError):
        m.settling_time(T, T, definition="truth")
    with pytest.raises(ConfigError):
        m.settling_time(T, T, truth=1.0, tol=0.0)
    with pytest.raises(ConfigError):
        m.settling_time_band(T, T[:-1], 0.0, 1.0)
    with pytest.raises(ConfigError):
        m.error_pct(1.0, 0.0)
    with pytest.raises(ConfigError):
        m.iqr([])
    with pytest.raises(ConfigError):
        m.iqr([1.0], method="excel")
