"""Estimators (hil/core/estimators.py): convergence on noise-free data, the paper's equations, bad input."""

from __future__ import annotations

import math

import pytest

from hil.core.estimators import (
    BEST_ESTIMATOR,
    ESTIMATORS,
    AdalineEstimator,
    Estimator,
    KalmanParameterEstimator,
    PhaseConsistentRlsEstimator,
    RlsEstimator,
    make_estimator,
)
from hil.core.rtob import Lowpass
from hil.errors import ConfigError

J_H = 0.0325
G_H = 2.6736
DT = 0.001


def _samples(n=6000, amplitude=0.5, period=2.0, lowpass_y=False, lowpass_all=False):
    """Noise-free x = [ddtheta, cos theta] and y = J_H ddtheta + g_h cos theta on a sinusoid.

    ``lowpass_y``: y through the RTOB's g_rec low-pass (what the RTOB really outputs).
    """
    w = 2 * math.pi / period
    lp = Lowpass(200.0, DT)
    out = []
    for k in range(n):
        t = k * DT
        th = amplitude * math.cos(w * t)
        a = -amplitude * w * w * math.cos(w * t)
        c = math.cos(th)
        y = J_H * a + G_H * c
        if lowpass_y:
            y = lp.update(y)
        out.append((a, c, y))
    return out


def _feed(est: Estimator, samples):
    for s in samples:
        est.update(*s)
    return est


def _rel(est):
    return abs(est.j_h_kgm2 / J_H - 1.0), abs(est.g_h_nm / G_H - 1.0)


@pytest.mark.parametrize("name, params, n", [("rls", {}, 6000), ("adaline", {"t_max_s": 10.0}, 10000)])
def test_paper_estimators_converge_on_noise_free_raw_data(name, params, n):
    """RLS in 6 s; ADALINE's decaying rate (alpha_f reached at T_max) needs T_max = 10 s for 0.1 %
    from this start (at T_max = 6 s it stops at 0.3-0.4 %, see docs/research/paper.md)."""
    est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0, **params)
    est.reset(0.065, 4.0)  # an anthropometric-looking initial guess, far from the truth
    _feed(est, _samples(n=n))
    ej, eg = _rel(est)
    assert ej < 1e-3 and eg < 1e-3, (name, est.j_h_kgm2, est.g_h_nm)
    assert not est.diverged and est.n_updates == n


@pytest.mark.parametrize("name", ["rls_pc", "kalman_pc"])
def test_phase_consistent_estimators_converge_on_lowpassed_target(name):
    """The phase-consistent ones model y = LP(W^T x): exact on the RTOB's low-passed target."""
    est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0)
    est.reset(0.065, 4.0)
    _feed(est, _samples(lowpass_y=True))
    ej, eg = _rel(est)
    assert ej < 1e-3 and eg < 1e-3, (name, est.j_h_kgm2, est.g_h_nm)


def test_phase_lag_biases_plain_rls_transiently_but_not_rls_pc():
    """On the low-passed target, plain RLS (raw x) carries a lag error early; rls_pc does not."""
    data = _samples(n=700, lowpass_y=True)
    plain = RlsEstimator()
    plain.reset(0.065, 4.0)
    pc = PhaseConsistentRlsEstimator()
    pc.reset(0.065, 4.0)
    _feed(plain, data)
    _feed(pc, data)
    assert _rel(pc)[0] < 1e-3
    assert _rel(plain)[0] > 10 * _rel(pc)[0]


def test_rls_equations_17_20_by_hand():
    """Two steps of eqs 17-20 computed independently with explicit 2x2 matrices."""
    lam, delta = 0.9, 10.0
    est = RlsEstimator(lam, delta)
    est.reset(0.1, 1.0)
    w = [0.1, 1.0]
    p = [[delta, 0.0], [0.0, delta]]
    for x, d in (((2.0, 0.5), 1.3), ((-1.0, 0.8), 0.7)):
        e = d - (x[0] * w[0] + x[1] * w[1])  # (18)
        px = [p[0][0] * x[0] + p[0][1] * x[1], p[1][0] * x[0] + p[1][1] * x[1]]
        den = 1.0 + (x[0] * px[0] + x[1] * px[1]) / lam
        L = [px[0] / lam / den, px[1] / lam / den]  # (19)
        w = [w[0] + L[0] * e, w[1] + L[1] * e]  # (17)
        xtp = [x[0] * p[0][0] + x[1] * p[1][0], x[0] * p[0][1] + x[1] * p[1][1]]
        p = [[(p[i][j] - L[i] * xtp[j]) / lam for j in range(2)] for i in range(2)]  # (20)
        est.update(x[0], x[1], d)
        assert est.error_nm == pytest.approx(e)
        assert est.j_h_kgm2 == pytest.approx(w[0]) and est.g_h_nm == pytest.approx(w[1])
        assert (est.p11, est.p12, est.p22) == pytest.approx((p[0][0], p[0][1], p[1][1]))


def test_adaline_equations_11_16_by_hand():
    est = AdalineEstimator(0.03, 1e-5, t_max_s=0.004, dt_s=0.001)
    est.reset(0.0, 0.0)
    w = [0.0, 0.0]
    for k, (x, d) in enumerate((((1.0, 1.0), 2.0), ((0.5, 0.9), 1.5), ((-0.5, 0.95), 1.0))):
        alpha = 0.03 * (1e-5 / 0.03) ** (k * 0.001 / 0.004)  # (16), T = k dt
        a = w[0] * x[0] + w[1] * x[1]  # (11)
        e = d - a  # (15)
        w = [w[0] + 2 * alpha * e * x[0], w[1] + 2 * alpha * e * x[1]]  # (14)
        est.update(x[0], x[1], d)
        assert est.alpha == pytest.approx(alpha)
        assert (est.j_h_kgm2, est.g_h_nm) == pytest.approx(tuple(w))
    # beyond T_max the rate stays at alpha_f
    for _ in range(10):
        est.update(0.1, 1.0, 1.0)
    assert est.alpha == pytest.approx(1e-5)


def test_adaline_diverges_above_5_7_rad_s2_and_freezes():
    """LMS stability needs 2 alpha ||x||^2 < 2: with alpha_i = 0.03, |ddtheta| < ~5.7 rad/s^2."""
    assert math.sqrt(1 / 0.03 - 1) == pytest.approx(5.69, abs=0.01)
    stable = AdalineEstimator(dt_s=DT, t_max_s=6.0)
    stable.reset(0.065, 4.0)
    _feed(stable, _samples(n=2000, amplitude=0.5, period=2.0))  # peak 4.93 rad/s^2
    assert not stable.diverged
    unstable = AdalineEstimator(dt_s=DT, t_max_s=6.0)
    unstable.reset(0.065, 4.0)
    _feed(unstable, _samples(n=2000, amplitude=1.2, period=2.0))  # peak 11.8 rad/s^2
    assert unstable.diverged
    frozen = (unstable.j_h_kgm2, unstable.g_h_nm)
    assert all(math.isfinite(x) and abs(x) < unstable.divergence_limit for x in frozen)
    unstable.update(1.0, 1.0, 1.0)
    assert (unstable.j_h_kgm2, unstable.g_h_nm) == frozen
    unstable.reset(0.065, 4.0)
    assert not unstable.diverged


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_non_finite_samples_rejected_counted_never_propagated(name):
    est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0)
    est.reset(0.05, 2.0)
    data = _samples(n=300, lowpass_y=True)
    _feed(est, data[:100])
    before = (est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.n_updates)
    for bad in ((math.nan, 1.0, 1.0), (1.0, math.inf, 1.0), (1.0, 1.0, -math.inf)):
        est.update(*bad)
    assert est.n_rejected == 3
    assert (est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.n_updates) == before
    _feed(est, data[100:])
    assert math.isfinite(est.j_h_kgm2) and math.isfinite(est.g_h_nm)
    # every finite sample is used, or (kalman_iv) counted as skipped for lack of excitation
    skipped = getattr(est, "n_skipped_excitation", 0) + getattr(est, "n_skipped_reversal", 0)
    assert est.n_updates + skipped == 300 and not est.diverged


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_exploding_update_sets_diverged(name):
    est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0)
    est.reset(0.05, 2.0)
    est.update(1.0, 1.0, 1.0)
    est.update(1e150, 1.0, 1e300)  # finite but absurd: the state would explode
    assert est.diverged
    assert abs(est.j_h_kgm2) < est.divergence_limit and math.isfinite(est.g_h_nm)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"lam": 0.0},
        {"lam": 1.0001},
        {"lam": -0.5},
        {"lam": math.nan},
        {"delta": -1.0},
        {"delta": 0.0},
        {"delta": math.nan},
    ],
)
def test_rls_invalid_parameters(kwargs):
    with pytest.raises(ConfigError):
        RlsEstimator(**kwargs)
    with pytest.raises(ConfigError):
        make_estimator("rls_pc", dt_s=DT, g_rec_rad_s=200.0, **kwargs)


def test_other_invalid_parameters():
    with pytest.raises(ConfigError, match="alpha_i"):
        AdalineEstimator(alpha_i=-0.03)
    with pytest.raises(ConfigError, match="alpha_f"):
        AdalineEstimator(alpha_f=math.nan)
    with pytest.raises(ConfigError, match="t_max_s"):
        AdalineEstimator(t_max_s=0.0)
    with pytest.raises(ConfigError, match="r_nm2"):
        KalmanParameterEstimator(r_nm2=0.0)
    with pytest.raises(ConfigError, match="q_j"):
        KalmanParameterEstimator(q_j=-1.0)
    with pytest.raises(ConfigError, match="unknown estimator"):
        make_estimator("magic", dt_s=DT, g_rec_rad_s=200.0)
    with pytest.raises(ConfigError):
        make_estimator("rls", dt_s=DT, g_rec_rad_s=200.0, alpha_i=0.1)  # not an RLS parameter
    with pytest.raises(ConfigError):
        make_estimator("rls_pc", dt_s=DT, g_rec_rad_s=-1.0)
    with pytest.raises(ConfigError):
        make_estimator("rls", dt_s=0.0, g_rec_rad_s=200.0)
    est = RlsEstimator()
    with pytest.raises(ConfigError):
        est.reset(math.nan, 1.0)


def test_registry_and_best():
    assert {"rls", "adaline", BEST_ESTIMATOR} <= set(ESTIMATORS)
    for name, cls in ESTIMATORS.items():
        est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0)
        assert isinstance(est, cls) and est.name == name
        est.reset(0.04, 3.0)
        assert (est.j_h_kgm2, est.g_h_nm, est.n_updates, est.n_rejected, est.diverged) == (
            0.04,
            3.0,
            0,
            0,
            False,
        )


def test_variance_shrinks_with_data():
    for name in sorted(ESTIMATORS):
        est = make_estimator(name, dt_s=DT, g_rec_rad_s=200.0)
        est.reset(0.065, 4.0)
        data = _samples(n=3000, lowpass_y=True)
        _feed(est, data[:500])
        v1 = (est.var_j_h, est.var_g_h)
        _feed(est, data[500:])
        assert est.var_j_h <= v1[0] and est.var_g_h <= v1[1], name
        assert est.var_j_h >= 0.0 and est.var_g_h >= 0.0


def test_seeded_prior_variance_sets_kalman_p0_and_speeds_convergence():
    """A patient's last estimate with its variance (reset(..., var_j_h0=, var_g_h0=)) is weighed
    as a prior by kalman_pc: P(0) is that variance. From a seed inside the 2 % band the tight prior
    keeps the estimate there from the first sample, while the same seed with the wide
    anthropometric prior is thrown out of the band by the first, poorly exciting samples and has
    to settle again. The paper's RLS keeps P(0) = delta I."""
    seed_j, seed_g = 1.015 * J_H, 0.99 * G_H  # last session's estimate, 1.5 % / 1 % off
    var_j, var_g = (0.05 * seed_j) ** 2, (0.05 * seed_g) ** 2
    data = _samples(n=3000, lowpass_y=True)
    noise = [0.02 * math.sin(12.9898 * k) for k in range(len(data))]  # deterministic, zero-mean-ish
    data = [(a, c, y + e) for (a, c, y), e in zip(data, noise, strict=True)]

    wide = make_estimator("kalman_pc", dt_s=DT, g_rec_rad_s=200.0)
    wide.reset(seed_j, seed_g)
    tight = make_estimator("kalman_pc", dt_s=DT, g_rec_rad_s=200.0)
    tight.reset(seed_j, seed_g, var_j_h0=var_j, var_g_h0=var_g)
    assert tight.var_j_h == pytest.approx(var_j) and tight.var_g_h == pytest.approx(var_g)
    assert wide.var_j_h == pytest.approx(0.05**2)

    def settle_index(est):
        last_out = 0
        for k, s in enumerate(data):
            est.update(*s)
            j, g = _rel(est)
            if j > 0.02 or g > 0.02:
                last_out = k + 1
        return last_out

    k_wide, k_tight = settle_index(wide), settle_index(tight)
    assert k_tight < k_wide, (k_tight, k_wide)
    assert k_wide > 10  # the wide prior really leaves the band (else this test shows nothing)

    rls = make_estimator("rls", dt_s=DT, g_rec_rad_s=200.0)
    rls.reset(seed_j, seed_g, var_j_h0=var_j, var_g_h0=var_g)
    assert rls.p11 == pytest.approx(1e5) and rls.p22 == pytest.approx(
        1e5
    )  # eqs 17-20: P(0) = delta I, as the paper has it
    with pytest.raises(ConfigError):
        tight.reset(seed_j, seed_g, var_j_h0=-1.0)


# -- kalman_iv: measured regressors (issue 11) ----------------------------------------------------
def _realistic_final_errors(step_rad, methods=("kalman_pc", "kalman_iv"), seeds=range(3), **kw):
    from hil.paper.simulate import SimConfig, simulate_run

    cfg = SimConfig(scenario="realistic", methods=methods, encoder_step_rad=step_rad, duration_s=6.0, **kw)
    out = {m: [] for m in methods}
    for s in seeds:
        r = simulate_run(cfg, s)
        for m in methods:
            j, g = r.estimates[m]
            out[m].append((j[-1] / cfg.patient.j_h_kgm2 - 1.0, g[-1] / cfg.patient.g_h_nm - 1.0))
    return out


def test_kalman_iv_is_consistent_on_a_coarse_encoder_where_kalman_pc_is_biased():
    """Errors in variables: at 2e-4 rad (a 2048-count encoder at gear 15), the twice-differentiated
    angle's noise biases kalman_pc's J_H by several per cent; kalman_iv (second common low-pass,
    reference instrument, no update at reversals) stays within 1 %."""
    out = _realistic_final_errors(2e-4)
    pc_j = sum(e[0] for e in out["kalman_pc"]) / 3
    iv = out["kalman_iv"]
    assert pc_j < -0.03, pc_j  # the bias this estimator exists to remove (else the test shows nothing)
    for ej, eg in iv:
        assert abs(ej) < 0.01 and abs(eg) < 0.005, iv


def test_kalman_iv_gains_no_information_at_rest_or_without_excitation():
    """Held still with a biased target (stiction): W and P stay; the counters say why."""
    est = make_estimator("kalman_iv", dt_s=DT, g_rec_rad_s=200.0)
    _feed(est, _samples(n=3000, lowpass_y=True))
    w = (est.j_h_kgm2, est.g_h_nm)
    p = (est.p11, est.p12, est.p21, est.p22)
    n = est.n_updates
    assert n > 1000
    c = math.cos(0.3)
    for _ in range(5000):  # at rest: velocity 0, y carries 0.2 Nm of stiction
        est.update(0.0, c, G_H * c + 0.2, 0.0, 0.0)
    assert (
        (est.j_h_kgm2, est.g_h_nm) == w and (est.p11, est.p12, est.p21, est.p22) == p and est.n_updates == n
    )
    assert est.n_skipped_reversal >= 5000
    for _ in range(5000):  # moving at constant speed (no reversal) but no acceleration: no excitation
        est.update(0.0, c, G_H * c + 0.2, 0.5, 0.0)
    assert (est.j_h_kgm2, est.g_h_nm) == w and est.n_updates == n
    assert est.n_skipped_excitation > 3000 and est.excitation < est.min_excitation


def test_kalman_iv_instrument_ignores_regressor_noise():
    """Regressor noise that also enters y (the RTOB's -J_n ddtheta): the reference instrument
    keeps J_H, plain regression (instrument none, no second low-pass) loses it."""
    import random

    rng = random.Random(1)
    data = _samples(n=12000, lowpass_y=False)
    noisy = []
    for a, c, y in data:
        n = rng.gauss(0.0, 3.0)
        noisy.append((a + n, c, y - 0.1 * n, 1.0, a))  # x1 = a + n, y = J_H a - J_n n + g cos
    iv = make_estimator("kalman_iv", dt_s=DT, g_rec_rad_s=200.0, v_min_rad_s=0.0, lp_rad_s=0.0)
    plain = make_estimator(
        "kalman_iv", dt_s=DT, g_rec_rad_s=200.0, v_min_rad_s=0.0, lp_rad_s=0.0, instrument="none"
    )
    for est in (iv, plain):
        est.reset(0.05, 3.0)
        for s in noisy:
            est.update(*s)
    assert abs(iv.j_h_kgm2 / J_H - 1.0) < 0.05, (iv.j_h_kgm2, plain.j_h_kgm2)
    assert plain.j_h_kgm2 / J_H - 1.0 < -0.3, (iv.j_h_kgm2, plain.j_h_kgm2)


def test_kalman_iv_rejects_bad_parameters_and_samples():
    for bad in (
        {"lp_rad_s": -1.0},
        {"instrument": "trajectory"},
        {"v_min_rad_s": math.nan},
        {"excitation_window_s": 0.0},
        {"min_excitation": 2.0},
        {"r_nm2": 0.0},
    ):
        with pytest.raises(ConfigError):
            make_estimator("kalman_iv", dt_s=DT, g_rec_rad_s=200.0, **bad)
    est = make_estimator("kalman_iv", dt_s=DT, g_rec_rad_s=200.0)
    est.reset(0.04, 3.0)
    est.update(math.nan, 1.0, 1.0)
    est.update(1.0, 1.0, math.inf, 1.0, 1.0)
    assert est.n_rejected == 2 and (est.j_h_kgm2, est.g_h_nm) == (0.04, 3.0)
