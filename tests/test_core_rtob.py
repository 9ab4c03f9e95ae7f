"""RTOB (hil/core/rtob.py) against the analytic reaction torque of a noise-free plant."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hil.core.params import PAPER_PATIENT, PAPER_ROBOT
from hil.core.plant import ElbowPlant
from hil.core.rtob import Lowpass, Rtob, lowpass_coefficient
from hil.errors import ConfigError

DT = 0.001
G_TOT = PAPER_ROBOT.g_r_nm + PAPER_PATIENT.g_h_nm


def _run(rtob: Rtob, n: int = 6000, robot=PAPER_ROBOT, dt: float = DT):
    """Drive the true plant open loop (gravity cancelled + sinusoidal torque, keeps moving).

    Returns a list of (k, y, low-passed truth, raw truth, tau_rec, low-passed robot gravity, dtheta).
    """
    plant = ElbowPlant(robot, PAPER_PATIENT, theta0_rad=0.0)
    lp_truth = Lowpass(rtob.g_rec_rad_s, dt)
    lp_grav = Lowpass(rtob.g_rec_rad_s, dt)
    out = []
    for k in range(n):
        t = k * dt
        current = (
            G_TOT * math.cos(plant.theta_rad) + 2.0 * math.sin(2 * math.pi * 0.5 * t + 0.3) - plant.theta_rad
        ) / robot.k_t_nm_per_a
        plant.step_current(current, dt)
        y = rtob.update(current, plant.theta_rad, plant.dtheta_rad_s)
        truth = plant.reaction_torque_nm()
        out.append(
            (
                k,
                y,
                lp_truth.update(truth),
                truth,
                rtob.tau_rec_nm,
                lp_grav.update(PAPER_ROBOT.g_r_nm * math.cos(plant.theta_rad)),
                plant.dtheta_rad_s,
            )
        )
    return out


def _near_reversal(rows, k, width=30):
    """True within ``width`` ticks after a velocity sign change (at 1 ms the g_rec blip decays by (1/1.2)^30)."""
    lo, hi = max(0, k - width), min(len(rows) - 1, k + 2)
    signs = {math.copysign(1.0, r[6]) for r in rows[lo : hi + 1]}
    return len(signs) > 1


def _smooth_error(dt: float, friction_velocity: str = "midpoint") -> tuple[float, float]:
    rows = _run(
        Rtob(PAPER_ROBOT, 200.0, dt, friction_velocity=friction_velocity), n=int(round(6.0 / dt)), dt=dt
    )
    width = int(round(0.03 / dt))
    late = [r for r in rows if r[0] > width]
    smooth = [abs(r[1] - r[2]) for r in late if not _near_reversal(rows, r[0], width)]
    assert len(smooth) > 0.9 * len(late)
    return max(smooth), max(abs(r[3]) for r in late)


def test_matches_lowpassed_truth_on_noise_free_plant():
    rows = _run(Rtob(PAPER_ROBOT, 200.0, DT))
    late = [r for r in rows if r[0] > 30]
    scale = max(abs(r[3]) for r in late)
    # Away from velocity reversals the only difference is a half-step timing offset: the truth
    # (and the RTOB's friction/gravity) use theta, dtheta at the tick while the plant's mean
    # acceleration belongs to the middle of the step: O(dt), 0.2 % of the torque scale here.
    err_1ms, scale = _smooth_error(DT)
    assert err_1ms < 3e-3 * scale
    # At a reversal the plant's Coulomb friction switches inside a step, the RTOB's sign() at the
    # tick: a bounded blip (F_S times the step fraction, low-passed).
    assert max(abs(r[1] - r[2]) for r in late) < 0.2 * PAPER_ROBOT.f_s_nm + 1e-3 * scale
    rms = math.sqrt(sum((r[1] - r[2]) ** 2 for r in late) / len(late))
    assert rms < 2e-3 * scale


def test_remaining_error_is_first_order_in_dt():
    err_1ms, _ = _smooth_error(DT)
    err_05ms, _ = _smooth_error(DT / 2)
    assert 0.4 < err_05ms / err_1ms < 0.6


def test_midpoint_friction_beats_tick_friction():
    """Friction at the step's mean velocity removes the -B dt/2 ddtheta term of friction at the tick."""
    assert _smooth_error(DT, "midpoint")[0] < 0.8 * _smooth_error(DT, "tick")[0]


def test_lowpass_lag_is_real_against_raw_truth():
    """Without the identical low-pass on the truth the comparison is visibly worse (phase lag)."""
    rows = _run(Rtob(PAPER_ROBOT, 200.0, DT))
    late = [r for r in rows if r[0] > 30 and not _near_reversal(rows, r[0])]
    err_lp = max(abs(r[1] - r[2]) for r in late)
    err_raw = max(abs(r[1] - r[3]) for r in late)
    assert err_raw > 5 * err_lp


def test_eq9_gravity_removal_modes():
    filt = _run(Rtob(PAPER_ROBOT, 200.0, DT), n=2000)
    direct = _run(Rtob(PAPER_ROBOT, 200.0, DT, gravity_removal="direct"), n=2000)
    for rf, rd in zip(filt[1:], direct[1:], strict=True):
        # tau_rec identical (eq 8); y differs only by how g_r cos(theta) is removed (eq 9)
        assert rf[4] == pytest.approx(rd[4], abs=1e-12)
        assert rf[1] == pytest.approx(rf[4] - rf[5], abs=1e-9)
    theta_cos_direct = [rd[4] - rd[1] for rd in direct[1:]]
    assert all(x > 0 for x in theta_cos_direct)  # g_r cos(theta) > 0 in |theta| < pi/2


def test_nominal_inertia_error_biases_output():
    """A 5 % J_n error shows up as -0.05 J_n * LP(ddtheta) in y (eq 7's Delta J term)."""
    wrong = dataclasses.replace(PAPER_ROBOT, j_kgm2=PAPER_ROBOT.j_kgm2 * 1.05)
    good = _run(Rtob(PAPER_ROBOT, 200.0, DT), n=3000)
    bad = _run(Rtob(wrong, 200.0, DT), n=3000)
    diff = max(abs(a[1] - b[1]) for a, b in zip(good[50:], bad[50:], strict=True))
    assert diff > 0.005


def test_friction_compensation_switch():
    on = _run(Rtob(PAPER_ROBOT, 200.0, DT), n=3000)
    off = _run(Rtob(PAPER_ROBOT, 200.0, DT, friction_compensation=False), n=3000)
    d = [b[1] - a[1] for a, b in zip(on[100:], off[100:], strict=True) if abs(a[6]) > 0.05]
    # without compensation y contains + B dtheta + F_S sign(dtheta) (low-passed)
    assert max(abs(x) for x in d) > PAPER_ROBOT.f_s_nm


def test_non_finite_sample_rejected_and_counted():
    r = Rtob(PAPER_ROBOT, 200.0, DT)
    r.update(2.0, 0.1, 0.5)
    y = r.update(2.0, 0.1, 0.5)
    state = (r.tau_rec_nm, r.y_nm)
    for bad in ((math.nan, 0.1, 0.5), (2.0, math.inf, 0.5), (2.0, 0.1, -math.inf)):
        assert r.update(*bad) == y
    assert r.n_rejected == 3
    assert (r.tau_rec_nm, r.y_nm) == state
    assert math.isfinite(r.update(2.0, 0.1, 0.5))


def test_reset_forgets_state():
    r = Rtob(PAPER_ROBOT, 200.0, DT)
    for _ in range(50):
        r.update(3.0, 0.0, 1.0)
    r.reset()
    y = r.update(1.0, 0.0, 0.0)
    # primed at steady state: y = k_t I - g_r cos(0)
    assert y == pytest.approx(PAPER_ROBOT.k_t_nm_per_a * 1.0 - PAPER_ROBOT.g_r_nm)


@pytest.mark.parametrize("g, dt", [(0.0, DT), (-5.0, DT), (math.nan, DT), (200.0, 0.0), (200.0, math.inf)])
def test_invalid_parameters(g, dt):
    with pytest.raises(ConfigError):
        Rtob(PAPER_ROBOT, g, dt)


def test_invalid_mode_and_type():
    with pytest.raises(ConfigError, match="gravity_removal"):
        Rtob(PAPER_ROBOT, gravity_removal="sometimes")
    with pytest.raises(ConfigError, match="friction_velocity"):
        Rtob(PAPER_ROBOT, friction_velocity="later")
    with pytest.raises(ConfigError):
        Rtob({"j_kgm2": 0.1})  # type: ignore[arg-type]


def test_lowpass_coefficient_is_backward_euler():
    c = lowpass_coefficient(200.0, 0.001)
    assert c == pytest.approx(0.2 / 1.2)
    lp = Lowpass(200.0, 0.001)
    lp.reset(0.0)
    # step response of backward Euler: 1 - (1/(1+g dt))^k
    for k in range(1, 20):
        assert lp.update(1.0) == pytest.approx(1.0 - (1.0 / 1.2) ** k)
