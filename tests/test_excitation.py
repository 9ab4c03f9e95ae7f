"""The identification exercise (hil/core/excitation.py): limits, information, and what it saves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.core.excitation import IdentificationTrajectory, design_multisine
from hil.errors import ConfigError, NonFiniteError


def _sampled(traj, t_end, dt=0.001):
    out = []
    for k in range(int(t_end / dt) + 1):
        traj.evaluate(k * dt)
        out.append((traj.theta_ref_rad, traj.dtheta_ref_rad_s, traj.ddtheta_ref_rad_s2))
    return np.asarray(out)


def test_reference_stays_within_rom_speed_and_acceleration_and_is_smooth():
    traj = IdentificationTrajectory(
        rom_min_rad=-0.1,
        rom_max_rad=0.7,
        max_speed_rad_s=2.5,
        max_accel_rad_s2=10.0,
        repetitions=3,
        ramp_s=0.3,
    )
    x = _sampled(traj, traj.total_s + 0.5)
    assert x[:, 0].min() >= -0.1 - 1e-9 and x[:, 0].max() <= 0.7 + 1e-9
    assert np.abs(x[:, 1]).max() <= 2.5 * 1.0001  # the ramps too (they are lengthened until so)
    assert np.abs(x[:, 2]).max() <= 10.0 * 1.0001
    # continuous: no step in the reference or its velocity at the start, the end, anywhere
    assert np.abs(np.diff(x[:, 0])).max() < 0.004 and np.abs(np.diff(x[:, 1])).max() < 0.03
    assert x[0, 1] == 0.0 and x[-1, 1] == 0.0 and traj.done and traj.repetitions_done == 3
    # numerical derivatives match the analytic ones
    d = np.gradient(x[:, 0], 0.001)
    assert np.abs(d[5:-5] - x[5:-5, 1]).max() < 0.01
    with pytest.raises(NonFiniteError):
        traj.evaluate(math.nan)


def test_design_beats_the_plain_sinusoid_in_information():
    kw = dict(rom_min_rad=-0.5, rom_max_rad=0.5, max_speed_rad_s=2.5, max_accel_rad_s2=10.0, period_s=2.0)
    _, _, ld_multi = design_multisine(harmonics=4, **kw)
    _, _, ld_sine = design_multisine(harmonics=1, candidates=1, **kw)
    assert ld_multi > ld_sine + 1.0  # e^1: almost 3x the information per sample


def test_bad_limits_are_refused():
    for bad in (
        {"rom_min_rad": 0.5, "rom_max_rad": 0.52},
        {"max_speed_rad_s": 0.0},
        {"max_accel_rad_s2": -1.0},
        {"harmonics": 9},
    ):
        kw = {"rom_min_rad": -0.5, "rom_max_rad": 0.5, **bad}
        with pytest.raises(ConfigError):
            IdentificationTrajectory(**kw)


def test_identification_exercise_cuts_the_time_to_2_percent_at_1_5_percent_current_noise():
    """Realistic scenario, 1.5 % of the peak current as noise (0.055 A), the default encoder and
    delay, the same ROM: kalman_iv's mean time to 2 % over 10 seeds is at most half that of the
    default exercise (issue 11; measured 0.82 s against 2.33 s, 0.35x). The landed design, with
    its amplitude ramp lengthened to 0.9 s to keep the limits, saved only 0.58x."""
    from hil.core import metrics as m
    from hil.paper.simulate import SimConfig, simulate_run

    def t2(trajectory):
        cfg = SimConfig(
            scenario="realistic", methods=("kalman_iv",), current_noise_std_a=0.055, trajectory=trajectory
        )
        ts = []
        for seed in range(10):
            r = simulate_run(cfg, seed)
            j, g = r.estimates["kalman_iv"]
            t = m.joint_settling_time(r.t_s, [j, g], truths=[cfg.patient.j_h_kgm2, cfg.patient.g_h_nm])
            ts.append(cfg.duration_s if t is None else t)
        return float(np.mean(ts))

    t_default, t_ident = t2("cosine"), t2("identification")
    assert t_ident <= 0.5 * t_default, (t_default, t_ident)


def test_without_a_ramp_it_starts_and_ends_at_rest_on_a_reversal_within_the_limits():
    traj = IdentificationTrajectory(rom_min_rad=-0.1, rom_max_rad=0.7, repetitions=2, ramp_s=0.0)
    x = _sampled(traj, traj.total_s + 0.2)
    assert abs(x[0, 1]) < 1e-9 and abs(x[-1, 1]) < 1e-9  # at rest at both ends
    assert x[0, 0] == pytest.approx(traj.start_rad) and x[-1, 0] == pytest.approx(traj.start_rad)
    assert x[:, 0].min() >= -0.1 - 1e-9 and x[:, 0].max() <= 0.7 + 1e-9
    assert np.abs(x[:, 1]).max() <= 2.5 * 1.0001 and np.abs(x[:, 2]).max() <= 10.0 * 1.0001
    assert (
        np.abs(np.diff(x[:, 1])).max() < 0.03
    )  # the velocity never steps (the acceleration may, within its limit)


def test_the_design_is_cached_and_cannot_be_changed_through_its_result():
    kw = dict(
        rom_min_rad=-0.5,
        rom_max_rad=0.5,
        max_speed_rad_s=2.5,
        max_accel_rad_s2=10.0,
        period_s=2.0,
        harmonics=4,
    )
    a, ph, ld = design_multisine(**kw)
    a[:] = 0.0
    b, _, ld2 = design_multisine(**kw)
    assert ld2 == ld and np.all(b != 0.0)
