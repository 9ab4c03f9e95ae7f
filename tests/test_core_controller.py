"""Controller (hil/core/controller.py): PID, passive ROM trajectory, Fig. 6 current reference, gravity
feed-forward; and the closed loop with the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.controller import (
    PAPER_KD,
    PAPER_KI,
    PAPER_KP,
    ControllerConfig,
    PassiveRomTrajectory,
    Pid,
    current_reference_a,
    gravity_feedforward_nm,
)
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams, RobotParams
from hil.core.plant import ElbowPlant
from hil.core.statefilter import make_state_filter
from hil.errors import ConfigError, NonFiniteError

DT = 0.001


# ---------------------------------------------------------------------------------------- PID
def test_pid_defaults_are_table_ii() -> None:
    p = Pid()
    assert (p.kp, p.ki, p.kd, p.dt_s) == (11200.0, 0.0, 630.0, 0.001)
    assert (PAPER_KP, PAPER_KI, PAPER_KD) == (11200.0, 0.0, 630.0)


def test_pid_output_formula() -> None:
    p = Pid(kp=100.0, ki=0.0, kd=10.0)
    a = p.update(0.3, 0.5, 0.1, -0.2, ddtheta_ref_rad_s2=2.0)
    assert a == pytest.approx(2.0 + 100.0 * 0.2 + 10.0 * 0.7)
    assert p.a_ref_rad_s2 == a and p.error_rad == pytest.approx(0.2)
    # The default Table II gains on a 1 mrad error.
    assert Pid().update(1e-3, 0.0, 0.0, 0.0) == pytest.approx(11.2)


def test_pid_integral_accumulates_and_clamps_both_ways() -> None:
    p = Pid(kp=0.0, ki=50.0, kd=0.0, dt_s=0.01, integral_limit=2.0)
    outs = [p.update(0.1, 0.0, 0.0, 0.0) for _ in range(3)]
    assert outs == pytest.approx([0.05, 0.10, 0.15])  # I_k = I_{k-1} + ki e dt, rectangular
    for _ in range(1000):
        p.update(0.1, 0.0, 0.0, 0.0)
    assert p.integral_rad_s2 == 2.0
    # Anti-windup: it unwinds at once when the error reverses.
    assert p.update(-0.1, 0.0, 0.0, 0.0) == pytest.approx(2.0 - 0.05)
    for _ in range(1000):
        p.update(-0.1, 0.0, 0.0, 0.0)
    assert p.integral_rad_s2 == -2.0
    p.reset()
    assert (p.integral_rad_s2, p.a_ref_rad_s2, p.error_rad) == (0.0, 0.0, 0.0)


def test_pid_non_finite_raises_and_keeps_state() -> None:
    p = Pid(ki=10.0)
    p.update(0.01, 0.0, 0.0, 0.0)
    before = (p.integral_rad_s2, p.a_ref_rad_s2, p.error_rad)
    for args in [(math.nan, 0, 0, 0), (0, math.inf, 0, 0), (0, 0, math.nan, 0), (0, 0, 0, -math.inf)]:
        with pytest.raises(NonFiniteError):
            p.update(*args)
    with pytest.raises(NonFiniteError):
        p.update(0.0, 0.0, 0.0, 0.0, ddtheta_ref_rad_s2=math.nan)
    assert (p.integral_rad_s2, p.a_ref_rad_s2, p.error_rad) == before


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        ({"kp": -1.0}, "controller.kp"),
        ({"ki": math.nan}, "controller.ki"),
        ({"kd": -0.1}, "controller.kd"),
        ({"dt_s": 0.0}, "controller.dt_s"),
        ({"integral_limit": -1.0}, "controller.integral_limit"),
        ({"kp": "high"}, "controller.kp"),
    ],
)
def test_pid_validation(kw: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        Pid(**kw)
    assert info.value.key == key


def test_controller_config() -> None:
    c = ControllerConfig.from_mapping({"kp": 5000.0, "kd": 300.0}, source="x.yaml")
    pid = c.make_pid(0.002)
    assert (pid.kp, pid.ki, pid.kd, pid.dt_s) == (5000.0, 0.0, 300.0, 0.002)
    with pytest.raises(ConfigError) as info:
        ControllerConfig.from_mapping({"kp": 1.0, "gain": 2.0}, source="x.yaml")
    assert "x.yaml" in str(info.value) and "gain" in str(info.value)
    with pytest.raises(ConfigError) as info:
        ControllerConfig.from_mapping({"kd": -5.0}, source="x.yaml")
    assert "x.yaml" in str(info.value) and "controller.kd" in str(info.value)


def test_pid_holds_against_constant_torque_with_analytic_offset() -> None:
    # PD on a plant with no gravity/friction, true velocity feedback, J_model = J: the steady
    # error under an external torque tau is tau / (J_model kp); with ki > 0 it goes to 0.
    robot = RobotParams(j_kgm2=0.1, k_t_nm_per_a=1.4, b_nms_per_rad=0.3925, f_s_nm=0.0, g_r_nm=0.0)
    patient = PatientParams(j_h_kgm2=0.0, g_h_nm=0.0)
    tau = 1.0
    for ki, expected in ((0.0, tau / (0.1 * 11200.0)), (100000.0, 0.0)):
        plant = ElbowPlant(robot, patient)
        pid = Pid(ki=ki, integral_limit=1e3)
        for _ in range(4000):
            a = pid.update(0.0, 0.0, plant.theta_rad, plant.dtheta_rad_s)
            plant.step_current(current_reference_a(a, 0.1, 1.4, 0.0), DT, external_torque_nm=tau)
        assert plant.theta_rad == pytest.approx(expected, abs=1e-7)  # tau pushes theta up
    # The integral then carries (cancels) the disturbance: J_model I = -tau.
    assert pid.integral_rad_s2 == pytest.approx(-tau / 0.1, rel=1e-4)


def test_closed_loop_tracks_passive_rom_on_paper_plant() -> None:
    # Fig. 6 loop on the paper plant (J_T = 0.1325, B, F_S, gravity) with gravity feed-forward of
    # the true parameters, the pseudo-differentiator velocity and the encoder quantization. The
    # loop is stable here (hil/core/stability.py: pseudo_diff g=500, delay 0). Tracking error bound:
    # e ~ (J_H a_ref + B w + F_S) / (J_n kp) <= (0.0325*5 + 0.3925*1.6 + 0.2966)/1120 = 0.98 mrad,
    # plus quantization; we assert 1.5 mrad.
    q = 2 * math.pi / (3200 * 4 * 13)
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT)
    traj = PassiveRomTrajectory(amplitude_rad=0.5, period_s=2.0, centre_rad=0.0, ramp_s=1.0, repetitions=3)
    filt = make_state_filter("pseudo_diff", DT)
    filt.reset(0.0)
    pid = Pid()
    worst = 0.0
    n = int(traj.total_s / DT) + 500
    for k in range(n):
        t = k * DT
        traj.evaluate(t)
        filt.update(round(plant.theta_rad / q) * q)
        a = pid.update(
            traj.theta_ref_rad,
            traj.dtheta_ref_rad_s,
            filt.theta_rad,
            filt.dtheta_rad_s,
            traj.ddtheta_ref_rad_s2,
        )
        ff = gravity_feedforward_nm(filt.theta_rad, PAPER_ROBOT.g_r_nm, PAPER_PATIENT.g_h_nm, 1.0)
        i = current_reference_a(a, PAPER_ROBOT.j_kgm2, PAPER_ROBOT.k_t_nm_per_a, ff)
        plant.step_current(i, DT)
        if k > 50:
            worst = max(worst, abs(traj.theta_ref_rad - plant.theta_rad))
    assert traj.done and traj.repetitions_done == 3
    print("worst tracking error", worst)
    assert worst < 1.5e-3
    assert abs(plant.theta_rad) < 1e-3  # back at the centre


# --------------------------------------------------------------------------------- trajectory
def _sample(traj: PassiveRomTrajectory, ts: np.ndarray) -> np.ndarray:
    out = np.empty((3, ts.size))
    for k, t in enumerate(ts):
        traj.evaluate(float(t))
        out[:, k] = (traj.theta_ref_rad, traj.dtheta_ref_rad_s, traj.ddtheta_ref_rad_s2)
    return out


def test_trajectory_analytic_derivatives_match_finite_differences() -> None:
    traj = PassiveRomTrajectory(0.8, 2.0, 0.2, 1.5, 3)
    h = 1e-5
    ts = np.linspace(0.01, traj.total_s - 0.01, 701)
    x = _sample(traj, ts)
    xp = _sample(traj, ts + h)
    xm = _sample(traj, ts - h)
    # Central differences: error h^2/6 * third derivative (< 1e-7 here), rounding eps/h ~ 1e-11.
    assert np.max(np.abs((xp[0] - xm[0]) / (2 * h) - x[1])) < 1e-6
    assert np.max(np.abs((xp[1] - xm[1]) / (2 * h) - x[2])) < 1e-5


@pytest.mark.parametrize("ramp_s", [0.5, 1.5, 3.0])
def test_trajectory_is_c2_continuous_at_start_ramp_ends_and_stop(ramp_s: float) -> None:
    traj = PassiveRomTrajectory(0.8, 2.0, -0.3, ramp_s, 3)
    eps = 1e-7
    for t0 in (0.0, ramp_s, traj.total_s - ramp_s, traj.total_s):
        before = _sample(traj, np.array([t0 - eps]))[:, 0]
        after = _sample(traj, np.array([t0 + eps]))[:, 0]
        # A jump would be O(1); continuity leaves O(eps * next derivative).
        assert np.all(np.abs(after - before) < 1e-4), (t0, before, after)
    rest = _sample(traj, np.array([-1.0, 0.0, traj.total_s, traj.total_s + 5.0]))
    assert np.all(rest[0] == -0.3) and np.all(rest[1:] == 0.0)


def test_plain_sinusoid_without_ramp_has_velocity_step() -> None:
    traj = PassiveRomTrajectory(0.5, 2.0, 0.0, 0.0, 1)
    traj.evaluate(1e-9)
    assert traj.dtheta_ref_rad_s == pytest.approx(0.5 * math.pi, rel=1e-6)


def test_trajectory_range_repetitions_and_done() -> None:
    traj = PassiveRomTrajectory(0.6, 1.5, 0.4, 0.75, 4)
    assert traj.total_s == pytest.approx(6.0)
    assert (traj.rom_min_rad, traj.rom_max_rad) == pytest.approx((-0.2, 1.0))
    ts = np.arange(0.0, 6.5, 0.001)
    reps = []
    for t in ts:
        traj.evaluate(float(t))
        assert traj.rom_min_rad - 1e-12 <= traj.theta_ref_rad <= traj.rom_max_rad + 1e-12
        reps.append(traj.repetitions_done)
        assert traj.done == (t >= 6.0)
    reps = np.array(reps)
    assert reps[0] == 0 and reps[-1] == 4
    assert np.all(np.diff(reps) >= 0)
    assert list(np.unique(reps)) == [0, 1, 2, 3, 4]
    # Increments exactly at multiples of the period.
    steps = ts[1:][np.diff(reps) == 1]
    assert steps == pytest.approx([1.5, 3.0, 4.5, 6.0], abs=1.5e-3)
    # Full amplitude is reached between the ramps: sin peak at t = 1.5*1 + 0.375.
    traj.evaluate(1.875)
    assert traj.theta_ref_rad == pytest.approx(1.0)


def test_trajectory_nan_time_raises() -> None:
    traj = PassiveRomTrajectory(0.5, 2.0)
    traj.evaluate(0.3)
    before = traj.theta_ref_rad
    with pytest.raises(NonFiniteError):
        traj.evaluate(math.nan)
    assert traj.theta_ref_rad == before


@pytest.mark.parametrize(
    ("args", "key"),
    [
        ((0.0, 2.0), "exercise.amplitude_rad"),
        ((-0.1, 2.0), "exercise.amplitude_rad"),
        ((2.0, 2.0), "exercise.amplitude_rad"),
        ((0.5, 0.1), "exercise.period_s"),
        ((0.5, math.nan), "exercise.period_s"),
        ((0.5, 2.0, 2.0), "exercise.centre_rad"),
        ((0.5, 2.0, 0.0, 1.1, 1), "exercise.ramp_s"),
        ((0.5, 2.0, 0.0, -0.1, 1), "exercise.ramp_s"),
        ((0.5, 2.0, 0.0, 0.5, 0), "exercise.repetitions"),
        ((0.5, 2.0, 0.0, 0.5, 2.5), "exercise.repetitions"),
        ((0.5, 2.0, 0.0, 0.5, True), "exercise.repetitions"),
    ],
)
def test_trajectory_validation(args: tuple, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        PassiveRomTrajectory(*args)
    assert info.value.key == key


def test_per_tick_types_have_slots() -> None:
    assert not hasattr(Pid(), "__dict__")
    assert not hasattr(PassiveRomTrajectory(0.5, 2.0), "__dict__")


# ------------------------------------------------------------------------- Fig. 6 and gravity
def test_current_reference_formula_and_failures() -> None:
    assert current_reference_a(10.0, 0.1, 1.4, 0.4) == pytest.approx((0.1 * 10.0 + 0.4) / 1.4)
    with pytest.raises(NonFiniteError):
        current_reference_a(math.nan, 0.1, 1.4, 0.0)
    with pytest.raises(NonFiniteError):
        current_reference_a(1.0, 0.1, 1.4, math.inf)
    with pytest.raises(NonFiniteError):
        current_reference_a(1.0, 0.1, 0.0, 0.0)


def test_gravity_feedforward_formula_and_failures() -> None:
    g_r, g_h = 0.981, 2.6736
    assert gravity_feedforward_nm(0.0, g_r, g_h, 1.0) == pytest.approx(g_r + g_h)
    assert gravity_feedforward_nm(0.3, g_r, g_h, 0.5) == pytest.approx((g_r + 0.5 * g_h) * math.cos(0.3))
    assert gravity_feedforward_nm(0.3, g_r, g_h, 0.0) == pytest.approx(g_r * math.cos(0.3))
    assert gravity_feedforward_nm(math.pi / 2, g_r, g_h, 1.0) == pytest.approx(0.0, abs=1e-15)
    for bad in [(math.nan, g_r, g_h, 1.0), (0.0, g_r, math.inf, 1.0), (0.0, g_r, g_h, math.nan)]:
        with pytest.raises(NonFiniteError):
            gravity_feedforward_nm(*bad)
