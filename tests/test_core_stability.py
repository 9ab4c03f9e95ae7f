"""Closed-loop stability analysis (hil/core/stability.py) against time-domain simulation with the real
per-tick objects, against the continuous limit, and docs/design.md's claims."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from hil.core.stability import (
    closed_loop_modes,
    max_stable_kd,
    mode_of,
    simulate_closed_loop,
    stability_table,
    zoh_double_integrator,
)
from hil.errors import ConfigError

DT = 0.001
JN, B = 0.1, 0.3925
J_PAPER = 0.1325  # J_n + paper J_H
KP, KD = 11200.0, 630.0

CASES = [
    ("true", None, 0, "measured"),
    ("true", None, 1, "measured"),
    ("pseudo_diff", {"g_vel_rad_s": 200.0}, 1, "measured"),
    ("pseudo_diff", {}, 2, "measured"),
    ("pseudo_diff", {"discretization": "tustin"}, 0, "measured"),
    ("kalman_ca_ss", {}, 1, "measured"),
    ("kalman_ca_ss", {"bandwidth_hz": 100.0}, 0, "filter"),
    ("kalman_ca", {}, 1, "measured"),  # time-varying filter started in steady state
]


@pytest.mark.parametrize(("kind", "params", "delay", "pos"), CASES)
def test_matrix_reproduces_object_simulation(kind: str, params: dict | None, delay: int, pos: str) -> None:
    """The linearised loop is the loop: same samples as plant + filter + Pid + delay queue."""
    modes = closed_loop_modes(
        kind, params, KP, 0.0, KD, J_PAPER, B, DT, delay, j_model_kgm2=JN, position_source=pos
    )
    n = 400
    y = simulate_closed_loop(
        kind,
        params,
        KP,
        0.0,
        KD,
        J_PAPER,
        B,
        DT,
        delay,
        n_steps=n,
        theta0_rad=0.01,
        j_model_kgm2=JN,
        position_source=pos,
    )
    x = np.zeros(modes.matrix.shape[0])
    x[0] = 0.01
    lin = np.empty(n)
    for k in range(n):
        lin[k] = x[0]
        x = modes.matrix @ x
    scale = np.maximum(np.abs(lin), 1e-2)
    assert np.max(np.abs(y - lin) / scale) < 1e-8


def _ar_poles(y: np.ndarray, order: int) -> np.ndarray:
    """Poles of the least-squares linear predictor y[k] = sum_i a_i y[k-i] (Prony)."""
    rows = np.column_stack([y[order - i - 1 : y.size - i - 1] for i in range(order)])
    a, *_ = np.linalg.lstsq(rows, y[order:], rcond=None)
    return np.roots(np.r_[1.0, -a])


@pytest.mark.parametrize(("kind", "params", "delay", "pos"), CASES[:6])
def test_identified_poles_from_time_response_match(
    kind: str, params: dict | None, delay: int, pos: str
) -> None:
    modes = closed_loop_modes(
        kind, params, KP, 0.0, KD, J_PAPER, B, DT, delay, j_model_kgm2=JN, position_source=pos
    )
    y = simulate_closed_loop(
        kind, params, KP, 0.0, KD, J_PAPER, B, DT, delay, n_steps=300, j_model_kgm2=JN, position_source=pos
    )
    est = _ar_poles(y / np.max(np.abs(y)), modes.matrix.shape[0])
    for z in (modes.dominant.z, modes.slowest.z):
        assert np.min(np.abs(est - z)) < 1e-5
        assert np.min(np.abs(est - z.conjugate())) < 1e-5


def test_growth_rate_and_frequency_of_unstable_kalman_loop() -> None:
    """Envelope growth and zero-crossing frequency of the simulated response = dominant mode."""
    m = closed_loop_modes("kalman_ca_ss", {}, KP, 0.0, KD, J_PAPER, B, DT, 1, j_model_kgm2=JN)
    assert not m.stable
    y = simulate_closed_loop(
        "kalman_ca_ss", {}, KP, 0.0, KD, J_PAPER, B, DT, 1, n_steps=600, theta0_rad=1e-6, j_model_kgm2=JN
    )
    t = DT * np.arange(y.size)
    late = slice(300, 600)
    yl, tl = y[late], t[late]
    idx = np.where(np.sign(yl[:-1]) != np.sign(yl[1:]))[0]
    tc = tl[idx] - yl[idx] * DT / (yl[idx + 1] - yl[idx])
    freq = 1.0 / (2.0 * np.mean(np.diff(tc)))
    peaks = [np.max(np.abs(yl[i0:i1])) for i0, i1 in zip(idx[:-1], idx[1:], strict=True)]
    growth = np.polyfit(tc[:-1], np.log(peaks), 1)[0]
    assert freq == pytest.approx(m.dominant_freq_hz, rel=0.01)
    assert growth == pytest.approx(-m.dominant.decay_rate_s, rel=0.03)


def test_continuous_limit_matches_pd_characteristic_polynomial() -> None:
    dt = 1e-6
    m = closed_loop_modes("true", None, KP, 0.0, KD, J_PAPER, B, dt, 0, j_model_kgm2=JN)
    r = JN / J_PAPER
    s_expected = np.roots([1.0, KD * r + B / J_PAPER, KP * r])
    s_got = np.array([cmath.log(z) / dt for z in m.poles])
    for s in s_expected:
        assert np.min(np.abs(s_got - s) / abs(s)) < 1e-3


def test_zoh_discretisation() -> None:
    ad, bd = zoh_double_integrator(0.2, 0.5, 0.01)
    a = 0.5 / 0.2
    assert ad[1, 1] == pytest.approx(math.exp(-a * 0.01))
    assert bd[1, 0] == pytest.approx((1 - math.exp(-a * 0.01)) / 0.5)
    ad0, bd0 = zoh_double_integrator(0.2, 0.0, 0.01)
    assert bd0[0, 0] == pytest.approx(0.01**2 / (2 * 0.2)) and ad0[0, 1] == pytest.approx(0.01)


def test_mode_of_round_trip() -> None:
    zeta, wn = 0.05, 2 * math.pi * 45.0
    s = complex(-zeta * wn, wn * math.sqrt(1 - zeta**2))
    m = mode_of(cmath.exp(s * DT), DT)
    assert m.zeta == pytest.approx(zeta, rel=1e-9)
    assert m.freq_hz == pytest.approx(45.0 * math.sqrt(1 - zeta**2), rel=1e-9)
    assert m.decay_rate_s == pytest.approx(zeta * wn, rel=1e-9)
    assert mode_of(0.0, DT).zeta == 1.0
    assert mode_of(-0.5, DT).freq_hz == pytest.approx(500.0)


def test_design_claims() -> None:
    """docs/design.md: measured angle, one-sample delay, Table II gains: a lightly damped ~45 Hz mode
    (zeta ~ 0.05) with a pseudo-derivative velocity; unstable with a CA-Kalman velocity."""
    pd = closed_loop_modes(
        "pseudo_diff", {"g_vel_rad_s": 200.0}, KP, 0.0, KD, J_PAPER, B, DT, 1, j_model_kgm2=JN
    )
    assert pd.stable
    assert 44.0 < pd.dominant_freq_hz < 50.0 and 0.04 < pd.dominant_zeta < 0.065
    for bw in (10.0, 25.0, 50.0, 100.0):
        for j in (JN, J_PAPER, 0.1649):
            m = closed_loop_modes(
                "kalman_ca_ss", {"bandwidth_hz": bw}, KP, 0.0, KD, j, B, DT, 1, j_model_kgm2=JN
            )
            assert not m.stable, (bw, j)
    # The idealised loop of a simulation that feeds back the exact velocity is well damped.
    ideal = closed_loop_modes("true", None, KP, 0.0, KD, J_PAPER, B, DT, 0, j_model_kgm2=JN)
    assert ideal.stable and ideal.dominant_zeta > 0.9


def test_stable_kd_window() -> None:
    win = max_stable_kd(
        "pseudo_diff", {"g_vel_rad_s": 200.0}, KP, J_PAPER, B, DT, 1, kd_hi=2000.0, j_model_kgm2=JN
    )
    assert win is not None
    lo, hi = win
    assert lo < KD < hi
    assert (
        closed_loop_modes(
            "pseudo_diff", {"g_vel_rad_s": 200.0}, KP, 0.0, hi * 1.01, J_PAPER, B, DT, 1, j_model_kgm2=JN
        ).stable
        is False
    )
    assert (
        closed_loop_modes(
            "pseudo_diff", {"g_vel_rad_s": 200.0}, KP, 0.0, hi * 0.99, J_PAPER, B, DT, 1, j_model_kgm2=JN
        ).stable
        is True
    )
    # With the default Kalman velocity (25 Hz) only a far smaller D gain is stable at kp = 11200
    # (about 10..98 on the paper plant with one-sample delay); Table II's 630 is outside.
    win = max_stable_kd("kalman_ca_ss", {}, KP, J_PAPER, B, DT, 1, kd_hi=2000.0, j_model_kgm2=JN)
    assert win is not None
    assert 5.0 < win[0] < 20.0 and 80.0 < win[1] < 120.0 and win[1] < KD


def test_integral_gain_adds_a_state() -> None:
    m0 = closed_loop_modes("true", None, KP, 0.0, KD, J_PAPER, B, DT, 1)
    m1 = closed_loop_modes("true", None, KP, 5000.0, KD, J_PAPER, B, DT, 1)
    assert len(m1.poles) == len(m0.poles) + 1 and "integral" in m1.state_names
    assert m1.stable


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        ({"filter_kind": "butterworth"}, "stability.filter_kind"),
        ({"kp": -1.0}, "stability.kp"),
        ({"j_kgm2": 0.0}, "stability.j_kgm2"),
        ({"dt_s": 0.0}, "stability.dt_s"),
        ({"delay_samples": -1}, "stability.delay_samples"),
        ({"delay_samples": 1.5}, "stability.delay_samples"),
        ({"position_source": "encoder"}, "stability.position_source"),
        ({"filter_params": {"g_vel_rad_s": -3.0}, "filter_kind": "pseudo_diff"}, "state_filter.g_vel_rad_s"),
    ],
)
def test_validation(kw: dict, key: str) -> None:
    args = {
        "filter_kind": "true",
        "filter_params": None,
        "kp": KP,
        "ki": 0.0,
        "kd": KD,
        "j_kgm2": J_PAPER,
        "b": B,
        "dt_s": DT,
        "delay_samples": 1,
    }
    pos = kw.pop("position_source", "measured")
    args.update(kw)
    with pytest.raises(ConfigError) as info:
        closed_loop_modes(**args, position_source=pos)
    assert info.value.key == key


def test_table_covers_sources_plants_and_delays() -> None:
    rows = stability_table()
    assert len(rows) == 10 * 3 * 2
    by = {(r["source"], r["plant"], r["delay_samples"]): r for r in rows}
    r = by[("pseudo_diff g=200", "paper patient J=0.1325", 1)]
    assert r["stable"] and 44 < r["dominant_freq_hz"] < 50
    assert not by[("kalman_ca 25 Hz (default)", "paper patient J=0.1325", 1)]["stable"]
