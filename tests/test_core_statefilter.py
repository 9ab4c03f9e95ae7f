"""State filters (hil/core/statefilter.py): filterpy equivalence, LTI models, accuracy on known
trajectories, validation and failure paths.

Accuracy bounds (test_sinusoid_error_matches_prediction). Every filter is linear, so its error on
a sampled sinusoid plus measurement noise n is the sum of
  * a deterministic part: the steady-state sinusoidal error |H_rel(f) - 1| * amplitude, where
    H_rel is the filter's response relative to the ideal (1, jw, -w^2), computed from its exact
    LTI model (``relative_response``);
  * a noise part: n passed through the filter, RMS = sigma_n * sqrt(sum_k h_k^2) with h the
    impulse response of that output. Quantization of a signal moving many counts per sample
    (here ~40 counts/ms at peak speed) is white, uniform, variance q^2/12 (Widrow's model).
The RMS error must be within 10 % of sqrt(det^2/2 + noise^2) (the model is exact up to the
quantization-whiteness approximation; measured agreement is 1-3 %), and the worst error within
det + 6 * noise (Gaussian tail of a sum of many uniform terms; 6 sigma over 5000 samples). Both
assertions fail if the implementation differs from its model, if the lag is larger than
documented, or if the noise gain is.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.statefilter import (
    DEFAULT_ENCODER_STEP_RAD,
    KINDS,
    KalmanCaFilter,
    KalmanCaSteadyFilter,
    PseudoDiffFilter,
    StateFilterConfig,
    design_kalman_ca,
    make_state_filter,
    pseudo_diff_coefficients,
    relative_response,
)
from hil.errors import ConfigError, NonFiniteError

DT = 0.001
Q = DEFAULT_ENCODER_STEP_RAD


def _quantized_sinusoid(
    n: int, amp: float, f_hz: float, noise_rad: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    t = DT * np.arange(1, n + 1)
    w = 2 * math.pi * f_hz
    truth = np.vstack([amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)])
    rng = np.random.default_rng(seed)
    z = np.round((truth[0] + (rng.normal(0.0, noise_rad, n) if noise_rad else 0.0)) / Q) * Q
    return z, truth


def _run(filt, z: np.ndarray) -> np.ndarray:
    out = np.empty((3, z.size))
    for k in range(z.size):
        filt.update(float(z[k]))
        out[0, k] = filt.theta_rad
        out[1, k] = filt.dtheta_rad_s
        out[2, k] = filt.ddtheta_rad_s2
    return out


def _impulse_energy(model, n: int = 20000) -> np.ndarray:
    w = np.zeros(model.a.shape[0])
    e = np.zeros(3)
    for k in range(n):
        zk = 1.0 if k == 0 else 0.0
        y = model.c @ w + model.d[:, 0] * zk
        w = model.a @ w + model.b[:, 0] * zk
        e += y * y
    return e


def test_kalman_matches_filterpy_to_1e9() -> None:
    z, _ = _quantized_sinusoid(6000, 0.5, 0.5, 2e-5, seed=1)
    p0 = np.diag([1e-6, 1.0, 100.0])
    f = KalmanCaFilter(DT, initial_cov=(1e-6, 1.0, 100.0), bandwidth_hz=30.0)
    f.reset(0.0)
    kf = f.design.make_filterpy(0.0, p0)
    worst = 0.0
    for k in range(z.size):
        f.update(float(z[k]))
        kf.predict()
        kf.update(float(z[k]))
        est = np.array([f.theta_rad, f.dtheta_rad_s, f.ddtheta_rad_s2])
        worst = max(worst, float(np.max(np.abs(est - kf.x[:, 0]))))
        if k in (0, 10, 5999):
            assert np.allclose(f.covariance(), kf.P, rtol=1e-9, atol=1e-18)
    assert worst < 1e-9
    # Coasting is filterpy's predict() alone.
    f.coast()
    kf.predict()
    assert np.allclose([f.theta_rad, f.dtheta_rad_s, f.ddtheta_rad_s2], kf.x[:, 0], rtol=0, atol=1e-9)
    assert f.n_coasted == 1


def test_kalman_design_uses_filterpy_q_and_bandwidth_formula() -> None:
    from filterpy.common import Q_discrete_white_noise

    d = design_kalman_ca(DT, meas_std_rad=1e-5, bandwidth_hz=25.0)
    assert d.r == pytest.approx(1e-10)
    assert d.accel_change_var == pytest.approx((2 * math.pi * 25.0) ** 6 * 1e-10 * DT**2)
    assert np.array_equal(d.q, Q_discrete_white_noise(dim=3, dt=DT, var=d.accel_change_var))
    assert d.bandwidth_hz == pytest.approx(25.0)
    d2 = design_kalman_ca(DT, meas_std_rad=1e-5, accel_change_var=d.accel_change_var)
    assert np.array_equal(d2.q, d.q)


def test_steady_state_kalman_equals_time_varying_started_in_steady_state() -> None:
    z, _ = _quantized_sinusoid(3000, 0.3, 1.0, 1e-5, seed=2)
    tv = KalmanCaFilter(DT, bandwidth_hz=40.0)  # initial_cov="steady"
    ss = KalmanCaSteadyFilter(DT, bandwidth_hz=40.0)
    tv.reset(0.0)
    ss.reset(0.0)
    a, b = _run(tv, z), _run(ss, z)
    assert np.max(np.abs(a - b) / (1.0 + np.abs(b))) < 1e-9
    # and a time-varying filter from a diagonal P0 converges to the DARE posterior covariance
    f = KalmanCaFilter(DT, bandwidth_hz=40.0, initial_cov=(1e-4, 10.0, 1e4))
    f.reset(0.0)
    _run(f, z)
    _, p_post, _ = f.design.steady_state()
    assert np.allclose(f.covariance(), p_post, rtol=1e-6)


@pytest.mark.parametrize(
    ("kind", "params"),
    [
        ("kalman_ca_ss", {}),
        ("kalman_ca", {}),
        ("pseudo_diff", {}),
        ("pseudo_diff", {"discretization": "tustin", "g_vel_rad_s": 800.0}),
        ("pseudo_diff", {"discretization": "backward_euler", "g_acc_rad_s": 50.0}),
    ],
)
def test_linear_model_reproduces_per_tick_code(kind: str, params: dict) -> None:
    rng = np.random.default_rng(3)
    z = np.cumsum(rng.normal(0.0, 1e-3, 500))
    f = make_state_filter(kind, DT, **params)
    f.reset(0.0)
    got = _run(f, z)
    m = f.linear_model()
    w = np.zeros(m.a.shape[0])
    ref = np.empty_like(got)
    for k in range(z.size):
        ref[:, k] = m.c @ w + m.d[:, 0] * z[k]
        w = m.a @ w + m.b[:, 0] * z[k]
    assert np.max(np.abs(got - ref) / (1.0 + np.abs(ref))) < 1e-9


@pytest.mark.parametrize("noise_rad", [0.0, 5e-5])
@pytest.mark.parametrize(
    ("kind", "params"),
    [
        ("pseudo_diff", {}),
        ("pseudo_diff", {"g_vel_rad_s": 200.0, "g_acc_rad_s": 100.0}),
        ("kalman_ca", {}),
        ("kalman_ca", {"bandwidth_hz": 10.0}),
    ],
)
def test_sinusoid_error_matches_prediction(kind: str, params: dict, noise_rad: float) -> None:
    amp, f_hz = 0.5, 0.5  # passive ROM: 1.57 rad/s, 4.9 rad/s^2 peak
    z, truth = _quantized_sinusoid(6000, amp, f_hz, noise_rad, seed=4)
    sigma = math.sqrt(Q * Q / 12.0 + noise_rad**2)
    if kind.startswith("kalman"):
        params = {**params, "meas_std_rad": sigma}
    filt = make_state_filter(kind, DT, **params)
    filt.reset(0.0)
    est = _run(filt, z)
    model = filt.linear_model()
    w = 2 * math.pi * f_hz
    rel = relative_response(model, np.array([f_hz]))[:, 0]
    det = np.abs(rel - 1.0) * np.array([amp, amp * w, amp * w * w])
    noise = sigma * np.sqrt(_impulse_energy(model))
    err = (est - truth)[:, 1000:]  # after the start-up transient (1 s)
    rms = np.sqrt(np.mean(err**2, axis=1))
    predicted = np.sqrt(det**2 / 2.0 + noise**2)
    assert np.all(np.abs(rms / predicted - 1.0) < 0.10), (rms, predicted)
    assert np.all(np.max(np.abs(err), axis=1) <= det + 6.0 * noise), (np.max(np.abs(err), axis=1), det, noise)


def test_documented_lags() -> None:
    # pseudo_diff: each matched stage delays by dt/2 + p dt/(1 - p) (= 1/g + O(g dt^2)) at low
    # frequency: velocity 2.04 ms at g_v = 500, acceleration 2.04 + 5.02 ms with g_a = 200.
    pd = PseudoDiffFilter(DT, g_vel_rad_s=500.0, g_acc_rad_s=200.0)
    f = 0.5
    rel = relative_response(pd.linear_model(), np.array([f]))[:, 0]
    w = 2 * math.pi * f

    def lag(g: float) -> float:
        p = math.exp(-g * DT)
        return DT / 2 + p * DT / (1 - p)

    assert lag(500.0) == pytest.approx(1 / 500.0, rel=0.03)
    assert -np.angle(rel[1]) / w == pytest.approx(lag(500.0), rel=1e-3)
    assert -np.angle(rel[2]) / w == pytest.approx(lag(500.0) + lag(200.0), rel=1e-3)
    # Kalman CA: velocity ~no lag, acceleration 2/w_c, velocity gain peak ~1.6 near 0.8 w_c.
    kf = KalmanCaSteadyFilter(DT, bandwidth_hz=25.0)
    rel = relative_response(kf.linear_model(), np.array([f, 20.0]))
    assert abs(np.angle(rel[1, 0])) / w < 1e-4
    assert -np.angle(rel[2, 0]) / w == pytest.approx(2 / (2 * math.pi * 25.0), rel=0.05)
    assert abs(rel[1, 1]) == pytest.approx(1.6, abs=0.1)


def test_ramp_and_parabola_are_tracked_exactly() -> None:
    t = DT * np.arange(1, 3001)
    ramp = 0.2 + 1.3 * t
    pd = PseudoDiffFilter(DT)
    pd.reset(0.2)
    out = _run(pd, ramp)
    assert out[1, -1] == pytest.approx(1.3, rel=1e-9)
    assert abs(out[2, -1]) < 1e-6
    for disc in ("tustin", "backward_euler"):
        p = PseudoDiffFilter(DT, discretization=disc)
        p.reset(0.2)
        assert _run(p, ramp)[1, -1] == pytest.approx(1.3, rel=1e-9)
    par = 0.1 + 0.5 * t + 0.5 * 4.0 * t * t
    kf = KalmanCaSteadyFilter(DT)
    kf.reset(0.1)
    out = _run(kf, par)
    assert out[0, -1] == pytest.approx(par[-1], abs=1e-9)
    assert out[1, -1] == pytest.approx(0.5 + 4.0 * t[-1], rel=1e-7)
    assert out[2, -1] == pytest.approx(4.0, rel=1e-6)


def test_pseudo_diff_coefficients() -> None:
    p, c = pseudo_diff_coefficients(200.0, DT, "matched")
    assert p == pytest.approx(math.exp(-0.2)) and c == pytest.approx((1 - p) / DT)
    for disc in ("matched", "tustin", "backward_euler"):
        p, c = pseudo_diff_coefficients(300.0, DT, disc)
        assert c * DT / (1 - p) == pytest.approx(1.0)  # unit derivative gain at DC
    with pytest.raises(ConfigError):
        pseudo_diff_coefficients(2500.0, DT, "tustin")
    with pytest.raises(ConfigError):
        pseudo_diff_coefficients(200.0, DT, "euler")


def test_coast_pseudo_diff_continues_a_ramp() -> None:
    pd = PseudoDiffFilter(DT)
    pd.reset(0.0)
    for k in range(1, 2001):
        pd.update(0.8 * k * DT)
    pd.coast()
    assert pd.theta_rad == pytest.approx(0.8 * 2001 * DT, rel=1e-9)
    pd.update(0.8 * 2002 * DT)
    assert pd.dtheta_rad_s == pytest.approx(0.8, rel=1e-6)
    assert pd.n_coasted == 1


@pytest.mark.parametrize("kind", KINDS)
def test_non_finite_sample_raises_and_state_unchanged(kind: str) -> None:
    f = make_state_filter(kind, DT)
    f.reset(0.1)
    for k in range(20):
        f.update(0.1 + 1e-3 * k)
    before = (f.theta_rad, f.dtheta_rad_s, f.ddtheta_rad_s2)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(NonFiniteError):
            f.update(bad)
        with pytest.raises(NonFiniteError):
            f.reset(bad)
    assert (f.theta_rad, f.dtheta_rad_s, f.ddtheta_rad_s2) == before
    f.update(0.1 + 1e-3 * 20)  # still usable
    assert math.isfinite(f.ddtheta_rad_s2)
    f.reset(-0.4)
    assert (f.theta_rad, f.dtheta_rad_s, f.ddtheta_rad_s2) == (-0.4, 0.0, 0.0)


def test_per_tick_types_have_slots() -> None:
    for kind in KINDS:
        f = make_state_filter(kind, DT)
        assert not hasattr(f, "__dict__"), kind


@pytest.mark.parametrize(
    ("kind", "params", "key"),
    [
        ("kalman", {}, "state_filter.kind"),
        ("pseudo_diff", {"g_rad_s": 1.0}, "state_filter"),
        ("pseudo_diff", {"g_vel_rad_s": -1.0}, "state_filter.g_vel_rad_s"),
        ("pseudo_diff", {"g_acc_rad_s": math.nan}, "state_filter.g_acc_rad_s"),
        ("pseudo_diff", {"discretization": "zoh"}, "state_filter.discretization"),
        ("pseudo_diff", {"discretization": "tustin", "g_vel_rad_s": 3000.0}, "state_filter.g_rad_s"),
        ("kalman_ca", {"bandwidth_hz": 500.0}, "state_filter.bandwidth_hz"),
        ("kalman_ca", {"bandwidth_hz": 0.0}, "state_filter.bandwidth_hz"),
        ("kalman_ca", {"bandwidth_hz": 10.0, "accel_change_var": 1.0}, "state_filter.bandwidth_hz"),
        ("kalman_ca", {"meas_std_rad": 0.0}, "state_filter.meas_std_rad"),
        ("kalman_ca", {"accel_change_var": -1.0}, "state_filter.accel_change_var"),
        ("kalman_ca", {"initial_cov": "huge"}, "state_filter.initial_cov"),
        ("kalman_ca", {"initial_cov": (1.0, 2.0)}, "state_filter.initial_cov"),
        ("kalman_ca", {"initial_cov": (1.0, -2.0, 3.0)}, "state_filter.initial_cov[1]"),
        ("kalman_ca_ss", {"initial_cov": "steady"}, "state_filter"),
    ],
)
def test_invalid_parameters(kind: str, params: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_state_filter(kind, DT, **params)
    assert info.value.key == key


def test_invalid_dt() -> None:
    for dt in (0.0, -1e-3, math.nan, 2.0):
        with pytest.raises(ConfigError):
            make_state_filter("pseudo_diff", dt)


def test_config_section() -> None:
    cfg = StateFilterConfig.from_mapping({"kind": "kalman_ca", "bandwidth_hz": 30.0}, source="svc.yaml")
    f = cfg.build(DT)
    assert isinstance(f, KalmanCaFilter)
    assert f.describe()["bandwidth_hz"] == pytest.approx(30.0)
    assert isinstance(StateFilterConfig.from_mapping({}).build(DT), PseudoDiffFilter)
    with pytest.raises(ConfigError) as info:
        StateFilterConfig.from_mapping({"kind": "pseudo_diff", "g_vel_rad_s": -5}, source="svc.yaml")
    assert "svc.yaml" in str(info.value) and "g_vel_rad_s" in str(info.value)
    with pytest.raises(ConfigError):
        StateFilterConfig.from_mapping(["kind"], source="svc.yaml")  # type: ignore[arg-type]
