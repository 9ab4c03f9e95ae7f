"""ElbowPlant (hil/core/plant.py) against analytic solutions.

Bounds: RK4 with 4 sub-steps of 250 us has a local error ~ (h/tau)^5/120 per sub-step, where tau is
the fastest time constant of the dynamics (here >= 0.05 s), i.e. < 1e-12 relative over the runs
below; the asserted tolerances (1e-9 .. 1e-8) leave room for rounding and nothing else. A plant
that drops part of a step (e.g. at velocity reversals) fails them by orders of magnitude.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams, RobotParams
from hil.core.plant import ElbowPlant
from hil.errors import NonFiniteError

NO_PATIENT = PatientParams(j_h_kgm2=0.0, g_h_nm=0.0, label="none")
DT = 0.001


def _robot(**kw: float) -> RobotParams:
    base = dict(j_kgm2=0.1, k_t_nm_per_a=1.4, b_nms_per_rad=0.0, f_s_nm=0.0, g_r_nm=0.0)
    base.update(kw)
    return RobotParams(**base)


def test_viscous_constant_torque_matches_exponential() -> None:
    j, b, u = 0.1325, 0.3925, 0.7
    plant = ElbowPlant(_robot(j_kgm2=0.1, b_nms_per_rad=b), PatientParams(j_h_kgm2=0.0325, g_h_nm=0.0))
    tau = j / b
    worst_w = worst_th = 0.0
    for _ in range(2000):
        plant.step(u, DT)
        t = plant.t_s
        w = u / b * (1.0 - math.exp(-t / tau))
        th = u / b * (t - tau * (1.0 - math.exp(-t / tau)))
        worst_w = max(worst_w, abs(plant.dtheta_rad_s - w))
        worst_th = max(worst_th, abs(plant.theta_rad - th))
    assert plant.t_s == pytest.approx(2.0)
    assert worst_w < 1e-10 * (u / b)
    assert worst_th < 1e-10 * (u / b) * 2.0
    # mean acceleration over the last step is exactly (w_end - w_start)/dt of the exact solution
    t1, t0 = plant.t_s, plant.t_s - DT
    exact = u / b * (math.exp(-t0 / tau) - math.exp(-t1 / tau)) / DT
    assert plant.ddtheta_rad_s2 == pytest.approx(exact, rel=1e-7)


def test_step_current_uses_torque_constant() -> None:
    a = ElbowPlant(_robot(b_nms_per_rad=0.2), NO_PATIENT)
    b = ElbowPlant(_robot(b_nms_per_rad=0.2), NO_PATIENT)
    for _ in range(50):
        a.step_current(0.5, DT)
        b.step(0.5 * 1.4, DT)
    assert a.theta_rad == b.theta_rad and a.dtheta_rad_s == b.dtheta_rad_s
    assert a.motor_torque_nm == pytest.approx(0.7)


def test_small_oscillation_pendulum_frequency() -> None:
    # Hanging at theta = -pi/2: gravity torque -(g_r+g_h) cos(theta) ~ -(g_r+g_h) (theta + pi/2).
    g_total = 0.981 + 2.6736
    plant = ElbowPlant(_robot(g_r_nm=0.981), PAPER_PATIENT, theta0_rad=-math.pi / 2 + 1e-3)
    wn = math.sqrt(g_total / plant.j_total_kgm2)
    th = np.empty(4000)
    for k in range(th.size):
        plant.step(0.0, DT)
        th[k] = plant.theta_rad + math.pi / 2
    t = DT * np.arange(1, th.size + 1)
    # Amplitude 1e-3: the nonlinear period shift is a^2/16 = 6e-8 relative -> < 1e-9 rad here.
    assert np.max(np.abs(th - 1e-3 * np.cos(wn * t))) < 5e-9
    # Period from interpolated upward zero crossings.
    idx = np.where((th[:-1] < 0) & (th[1:] >= 0))[0]
    tc = t[idx] - th[idx] * DT / (th[idx + 1] - th[idx])
    period = np.mean(np.diff(tc))
    assert period == pytest.approx(2 * math.pi / wn, rel=1e-5)


def test_large_swing_matches_high_accuracy_reference() -> None:
    from scipy.integrate import solve_ivp

    j, g, a0 = 0.1, 3.0, 0.5
    plant = ElbowPlant(_robot(j_kgm2=j, g_r_nm=g), NO_PATIENT, theta0_rad=-math.pi / 2 + a0)
    n = 3000
    th = np.empty(n)
    for k in range(n):
        plant.step(0.0, DT)
        th[k] = plant.theta_rad
    ref = solve_ivp(
        lambda _t, x: [x[1], -g * math.cos(x[0]) / j],
        [0, n * DT],
        [-math.pi / 2 + a0, 0.0],
        t_eval=DT * np.arange(1, n + 1),
        rtol=1e-12,
        atol=1e-13,
        method="DOP853",
    )
    assert np.max(np.abs(th - ref.y[0])) < 1e-9


def test_energy_conserved_without_friction_and_balanced_with_it() -> None:
    j, g = 0.1325, 3.6546
    plant = ElbowPlant(_robot(j_kgm2=j, g_r_nm=g), NO_PATIENT, theta0_rad=0.4, dtheta0_rad_s=-2.0)

    def energy(p: ElbowPlant) -> float:
        return 0.5 * j * p.dtheta_rad_s**2 + g * math.sin(p.theta_rad)  # V' = g cos(theta)

    e0 = energy(plant)
    for _ in range(10000):
        plant.step(0.0, DT)
    assert abs(energy(plant) - e0) < 1e-9 * abs(e0)

    # Viscous friction + input: E1 - E0 = int(u w) - int(B w^2), integrated with Simpson per step.
    b = 0.3925
    plant = ElbowPlant(_robot(j_kgm2=j, g_r_nm=g, b_nms_per_rad=b), NO_PATIENT, theta0_rad=0.2)
    e_start = energy(plant)
    work = 0.0
    for k in range(3000):
        u = 4.0 * math.sin(2 * math.pi * 1.3 * k * DT)
        w0 = plant.dtheta_rad_s
        # Simpson needs the mid-step velocity: a twin plant stepped half a step.
        twin = ElbowPlant(
            _robot(j_kgm2=j, g_r_nm=g, b_nms_per_rad=b),
            NO_PATIENT,
            theta0_rad=plant.theta_rad,
            dtheta0_rad_s=w0,
        )
        twin.step(u, DT / 2)
        wm = twin.dtheta_rad_s
        plant.step(u, DT)
        w1 = plant.dtheta_rad_s
        work += DT / 6 * ((u * w0 - b * w0**2) + 4 * (u * wm - b * wm**2) + (u * w1 - b * w1**2))
    assert energy(plant) - e_start == pytest.approx(work, rel=1e-6, abs=1e-8)


def test_coulomb_friction_dissipates_monotonically() -> None:
    j, g = 0.1325, 3.6546
    plant = ElbowPlant(
        _robot(j_kgm2=j, g_r_nm=g, f_s_nm=0.2966, b_nms_per_rad=0.05),
        NO_PATIENT,
        theta0_rad=-math.pi / 2 + 0.6,
    )
    prev = 0.5 * j * plant.dtheta_rad_s**2 + g * math.sin(plant.theta_rad)
    for _ in range(5000):
        plant.step(0.0, DT)
        e = 0.5 * j * plant.dtheta_rad_s**2 + g * math.sin(plant.theta_rad)
        assert e <= prev + 1e-12
        prev = e
    # It ends at rest inside the stiction band: |g cos(theta)| <= F_S.
    assert plant.dtheta_rad_s == 0.0
    assert abs(g * math.cos(plant.theta_rad)) <= 0.2966 + 1e-9


def test_stiction_holds_below_fs_and_breaks_away_above() -> None:
    fs, g = 0.2966, 3.6546
    th0 = 0.3
    hold = g * math.cos(th0)
    for frac in (0.0, 0.5, 0.99, -0.99):
        plant = ElbowPlant(_robot(f_s_nm=fs, g_r_nm=g, b_nms_per_rad=0.3925), NO_PATIENT, theta0_rad=th0)
        for _ in range(500):
            plant.step(hold + frac * fs, DT)
        assert plant.theta_rad == th0 and plant.dtheta_rad_s == 0.0 and plant.ddtheta_rad_s2 == 0.0
    for sign in (1.0, -1.0):
        plant = ElbowPlant(_robot(f_s_nm=fs, g_r_nm=g), NO_PATIENT, theta0_rad=th0)
        plant.step(hold + sign * 1.1 * fs, 1e-5)
        # Initial acceleration = (drive - F_S sign)/J (gravity change over 10 us is negligible).
        assert plant.ddtheta_rad_s2 == pytest.approx(sign * 0.1 * fs / 0.1, rel=1e-3)
        assert math.copysign(1.0, plant.dtheta_rad_s) == sign


def test_sliding_stops_at_analytic_time_and_sticks() -> None:
    # No gravity, no viscous: moving at w0 with u < F_S decelerates at (F_S - u)/J and sticks.
    fs, j, w0, u = 0.3, 0.1, 0.5, 0.1
    plant = ElbowPlant(_robot(f_s_nm=fs, j_kgm2=j), NO_PATIENT, dtheta0_rad_s=w0)
    decel = (fs - u) / j
    t_stop = w0 / decel
    th_stop = 0.5 * w0 * t_stop
    for _ in range(int(2 * t_stop / DT)):
        plant.step(u, DT)
    assert plant.dtheta_rad_s == 0.0
    # Crossing time inside a sub-step is linearly interpolated, exact for constant deceleration.
    assert plant.theta_rad == pytest.approx(th_stop, rel=1e-9)


def test_non_finite_torque_raises_and_leaves_state() -> None:
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=0.1, dtheta0_rad_s=0.2)
    plant.step(1.0, DT)
    before = (plant.theta_rad, plant.dtheta_rad_s, plant.t_s, plant.ddtheta_rad_s2)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(NonFiniteError):
            plant.step(bad, DT)
        with pytest.raises(NonFiniteError):
            plant.step(0.0, DT, external_torque_nm=bad)
        with pytest.raises(NonFiniteError):
            plant.step_current(bad, DT)
    for bad_dt in (0.0, -1e-3, math.nan):
        with pytest.raises(NonFiniteError):
            plant.step(0.0, bad_dt)
    assert (plant.theta_rad, plant.dtheta_rad_s, plant.t_s, plant.ddtheta_rad_s2) == before


def test_substeps_validated() -> None:
    with pytest.raises(ValueError):
        ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, substeps=0)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_end_stops_are_inelastic_and_release(sign: float) -> None:
    lo, hi = -0.5, 0.5
    plant = ElbowPlant(_robot(b_nms_per_rad=0.1), NO_PATIENT, theta_min_rad=lo, theta_max_rad=hi)
    for _ in range(3000):
        plant.step(sign * 2.0, DT)
        assert lo <= plant.theta_rad <= hi
    assert plant.theta_rad == (hi if sign > 0 else lo)
    assert plant.dtheta_rad_s == 0.0
    # Pushing away from the stop leaves it immediately.
    plant.step(-sign * 2.0, DT)
    assert abs(plant.theta_rad) < 0.5 and plant.dtheta_rad_s * sign < 0.0


def test_reaction_torque_is_eq9_truth() -> None:
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=0.3)
    for k in range(200):
        plant.step(4.0 + math.sin(k * DT * 20.0), DT)
    expected = PAPER_PATIENT.j_h_kgm2 * plant.ddtheta_rad_s2 + PAPER_PATIENT.g_h_nm * math.cos(
        plant.theta_rad
    )
    assert plant.reaction_torque_nm() == pytest.approx(expected, rel=1e-15)
    assert plant.gravity_torque_nm(0.0) == pytest.approx(PAPER_ROBOT.g_r_nm + PAPER_PATIENT.g_h_nm)
    assert plant.j_total_kgm2 == pytest.approx(0.1325)
