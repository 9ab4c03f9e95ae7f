"""Gravity feed-forward trust gate, ramps, support level, and divergence isolation.

Driven by the real estimators (hil.core.estimators) on synthetic passive-exercise data
(y = J_H ddtheta + g_h cos theta + noise).
"""

from __future__ import annotations

import gc
import math
import random

import pytest

from hil.core.estimators import make_estimator
from hil.core.feedforward import FeedForwardConfig, GravityFeedForward, TrustStatus
from hil.errors import ConfigError

DT = 0.001
J_H = 0.0325
G_H = 2.6736


def exercise(t: float, amp: float = 0.5, period: float = 2.0, centre: float = 0.2) -> tuple[float, float]:
    w = 2 * math.pi / period
    return centre + amp * math.sin(w * t), -amp * w * w * math.sin(w * t)


def run(
    ff: GravityFeedForward,
    est,
    seconds: float,
    *,
    t0: float = 0.0,
    amp: float = 0.5,
    noise: float = 0.01,
    y_scale: float = 1.0,
    rng: random.Random | None = None,
    trace: list | None = None,
) -> float:
    rng = rng or random.Random(1)
    t = t0
    for _ in range(int(round(seconds / DT))):
        t += DT
        th, dd = exercise(t, amp=amp)
        y = (J_H * dd + G_H * math.cos(th)) * y_scale * (1.0 + noise * rng.uniform(-1, 1))
        est.update(dd, math.cos(th), y)
        out = ff.update(th, dd, est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.diverged)
        if trace is not None:
            trace.append((out, ff.g_h_used_nm, est.g_h_nm, ff.gain, ff.status))
    return t


def rls():
    e = make_estimator("rls", dt_s=DT, g_rec_rad_s=200.0)
    e.reset(0.06, 1.5)
    return e


def test_converged_estimate_is_trusted_ramped_in_and_scaled_by_support() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    trace: list = []
    t = run(ff, est, 8.0, trace=trace)
    assert ff.trusted and ff.status is TrustStatus.TRUSTED and ff.ever_trusted
    assert ff.g_h_used_nm == pytest.approx(G_H, rel=0.01)
    assert ff.gain == 1.0
    th, _ = exercise(t)
    assert ff.ff_nm == pytest.approx(ff.g_h_used_nm * math.cos(th))
    assert ff.active_s > 0.0 and ff.max_abs_nm <= G_H * 1.02
    # ramp: the gain never steps by more than dt/ramp_s
    gains = [g for _, _, _, g, _ in trace]
    assert max(abs(b - a) for a, b in zip(gains, gains[1:], strict=False)) <= DT / ff.cfg.ramp_s + 1e-12
    # nothing before trust: the first samples give zero output
    assert trace[0][0] == 0.0
    # support 40 %: slews (no jump), then settles at 0.4 x
    ff.set_support(0.4)
    prev = ff.support_eff
    run(ff, est, 0.01, t0=t)
    assert prev - ff.support_eff <= 10 * DT / ff.cfg.ramp_s + 1e-12
    t = run(ff, est, 2.0, t0=t + 0.01)
    th, _ = exercise(t)
    assert ff.support_eff == pytest.approx(0.4)
    assert ff.ff_nm == pytest.approx(0.4 * ff.g_h_used_nm * math.cos(th))


def test_no_excitation_never_trusted() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    run(ff, est, 6.0, amp=1e-4)
    assert not ff.trusted and ff.status is TrustStatus.NO_EXCITATION
    assert ff.max_abs_nm == 0.0


def test_large_covariance_never_trusted() -> None:
    ff = GravityFeedForward(FeedForwardConfig(max_rel_std_g_h=1e-6), dt_s=DT)
    est = rls()
    run(ff, est, 6.0, noise=0.05)
    assert not ff.trusted and ff.status is TrustStatus.COVARIANCE
    assert ff.max_abs_nm == 0.0


def test_implausible_estimate_never_trusted() -> None:
    ff = GravityFeedForward(FeedForwardConfig(g_h_max_nm=2.0), dt_s=DT)
    est = rls()
    run(ff, est, 6.0)
    assert not ff.trusted and ff.status is TrustStatus.IMPLAUSIBLE
    assert ff.max_abs_nm == 0.0


def test_disabled() -> None:
    ff = GravityFeedForward(FeedForwardConfig(enabled=False), dt_s=DT)
    run(ff, rls(), 6.0)
    assert ff.status is TrustStatus.DISABLED and ff.max_abs_nm == 0.0


def test_unstable_estimate_loses_trust_and_ramps_out_on_last_accepted_value() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    t = run(ff, est, 8.0)
    assert ff.trusted
    accepted = ff.g_h_used_nm
    # the patient "changes" (e.g. a weight is added): y scales by 1.5, the estimate moves
    trace: list = []
    run(ff, est, 3.0, t0=t, y_scale=1.5, trace=trace)
    statuses = {s for *_, s in trace}
    assert TrustStatus.UNSTABLE in statuses
    # while ramping out, the used value moved by at most one window's allowed drift
    used = [u for _, u, *_ in trace if True]
    assert max(used) <= accepted * (1 + 2 * ff.cfg.max_drift_rel)


def test_diverging_estimator_never_reaches_the_feedforward() -> None:
    """A healthy estimate is trusted; then the estimator runs away until it declares divergence.
    The output is built only from accepted values: it never follows the runaway and ramps out."""
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = make_estimator("adaline", dt_s=DT, g_rec_rad_s=200.0)
    est.reset(J_H, G_H)
    t = run(ff, est, 8.0, noise=0.0)
    assert ff.trusted, ff.status
    accepted = ff.g_h_used_nm
    bound = abs(accepted) * (1 + 2 * ff.cfg.max_drift_rel)
    # feed a real estimator data that makes it explode (y grows without bound)
    rng = random.Random(3)
    for k in range(20000):
        t += DT
        th, dd = exercise(t, amp=1.2, period=0.5)
        y = 10.0 ** min(k / 500.0, 200.0) * rng.uniform(-1, 1)
        est.update(dd, math.cos(th), y)
        out = ff.update(th, dd, est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.diverged)
        assert abs(out) <= bound
        assert abs(ff.g_h_used_nm) <= bound
        if est.diverged and ff.gain == 0.0:
            break
    assert est.diverged, "the test must drive the estimator into divergence"
    assert ff.status is TrustStatus.DIVERGED and ff.diverged_latched
    assert ff.gain == 0.0 and ff.ff_nm == 0.0
    # latched: a later healthy-looking estimate does not reopen the gate
    est.diverged = False
    est.reset(J_H, G_H)
    run(ff, est, 3.0, t0=t)
    assert ff.status is TrustStatus.DIVERGED and ff.ff_nm == 0.0
    ff.reset()
    assert not ff.diverged_latched


def test_non_finite_estimate_latches_divergence() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    ff.update(0.1, 1.0, math.nan, G_H, 1e-6, 1e-6, False)
    assert ff.status is TrustStatus.DIVERGED and ff.ff_nm == 0.0


def test_non_finite_angle_gives_zero_output() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    run(ff, est, 8.0)
    assert ff.trusted
    assert ff.update(math.nan, 0.0, J_H, G_H, 1e-8, 1e-8, False) == 0.0
    assert math.isfinite(ff.excitation)


def test_set_support_validates() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    for bad in (-0.1, 1.01, math.nan, "x"):
        with pytest.raises(ConfigError):
            ff.set_support(bad)  # type: ignore[arg-type]
    ff.set_support(0.0)
    assert ff.support_target == 0.0


def test_tick_allocates_no_tracked_objects() -> None:
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    gc.collect()
    gc.disable()
    try:
        before = gc.get_count()[0]
        for k in range(5000):
            ff.update(0.2 + 0.001 * k, 1.0, J_H, G_H, 1e-8, 1e-8, False)
        after = gc.get_count()[0]
    finally:
        gc.enable()
    assert after - before < 5


@pytest.mark.parametrize(
    "data, key",
    [
        ({"support_level": 1.5}, "feedforward.support_level"),
        ({"ramp_s": 0}, "feedforward.ramp_s"),
        ({"enabled": "yes"}, "feedforward.enabled"),
        ({"g_h_min_nm": 5.0, "g_h_max_nm": 4.0}, "feedforward.g_h_max_nm"),
        ({"max_rel_std_g_h": -1}, "feedforward.max_rel_std_g_h"),
        ({"release_factor": 0.5}, "feedforward.release_factor"),
        ({"typo": 1}, "feedforward"),
    ],
)
def test_bad_config_names_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        FeedForwardConfig.from_mapping(data, source="f.yaml")
    assert err.value.key == key and "f.yaml" in str(err.value)


def test_estimator_name_resolves_best() -> None:
    from hil.core.estimators import BEST_ESTIMATOR

    assert FeedForwardConfig().estimator_name() == BEST_ESTIMATOR
    assert FeedForwardConfig(estimator="rls").estimator_name() == "rls"


def test_held_still_on_a_biased_target_the_drift_detector_releases_trust() -> None:
    """After an exercise the arm is held still: no excitation, and the target is biased (stiction
    holds part of the arm, +6 % here). An estimator that keeps updating (the paper's RLS) walks
    g_h away slowly, inside the window-spread limit; the drift detector releases trust when it is
    2 % from the accepted value, and the accepted value itself never follows it."""
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    run(ff, est, 8.0)
    assert ff.trusted
    used = ff.g_h_used_nm
    trace: list = []
    th = 0.3
    for _ in range(30000):
        est.update(0.0, math.cos(th), 1.06 * G_H * math.cos(th))
        ff.update(th, 0.0, est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.diverged)
        trace.append((ff.trusted, ff.status, est.g_h_nm))
    assert est.g_h_nm > 1.025 * used  # the estimator did drift (else this shows nothing)
    assert not ff.trusted
    lost = next(i for i, (tr, _, _) in enumerate(trace) if not tr)
    assert trace[lost][1] is TrustStatus.DRIFT  # then NO_EXCITATION: why it is not acquired again
    assert abs(trace[lost][2] / ff.g_h_used_nm - 1.0) <= 0.021
    # the accepted value follows the drift only while the arm was last excited (refresh window)
    assert abs(ff.g_h_used_nm / used - 1.0) < 0.025


def test_measured_acceleration_noise_is_not_excitation() -> None:
    """A still arm with a twice-differentiated encoder: ddtheta is noise of several rad/s^2 RMS.
    The low-passes keep that from counting as excitation; trust is never acquired."""
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    rng = random.Random(3)
    for _ in range(8000):
        dd = rng.gauss(0.0, 4.0)
        ff.update(0.3, dd, J_H, G_H, 1e-12, 1e-12, False)
    assert ff.excitation < ff.cfg.min_excitation and not ff.ever_trusted
    assert ff.status is TrustStatus.NO_EXCITATION


@pytest.mark.parametrize("keep_gain", [True, False])
def test_a_latched_fault_keeps_the_gain_for_the_resumed_hold(keep_gain: bool) -> None:
    """Not applied (no torque commanded): output 0. Latched with the drive's quick stop holding
    (``keep_gain``) the gain is kept, so a hold resumed from it gets the patient's gravity in
    full at once; after a power-off (IDLE) it restarts from 0 and ramps in again."""
    ff = GravityFeedForward(FeedForwardConfig(), dt_s=DT)
    est = rls()
    t = run(ff, est, 8.0)
    assert ff.gain == 1.0
    th, dd = exercise(t)
    for _ in range(500):
        out = ff.update(
            th, dd, est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.diverged, False, keep_gain
        )
        assert out == 0.0
    assert ff.gain == (1.0 if keep_gain else 0.0)
    out = ff.update(th, dd, est.j_h_kgm2, est.g_h_nm, est.var_j_h, est.var_g_h, est.diverged, True)
    assert out == pytest.approx(
        (ff.g_h_used_nm if keep_gain else DT / ff.cfg.ramp_s * ff.g_h_used_nm) * math.cos(th)
    )
