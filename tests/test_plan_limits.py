"""``set_exercise`` (and the exercise in a config) refuses a plan the limits would fault on:
its range outside the ROM, or its peak reference speed not below ``safety.max_velocity_rad_s``;
the refusal gives the number that exceeds."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from rigs import service_config

from hil.config.safety_limits import SafetyLimits, planned_peak_speed_rad_s
from hil.core.controller import PassiveRomTrajectory
from hil.core.excitation import make_exercise
from hil.errors import ConfigError
from hil.service.hilservice import HilService


def _sampled_peak(traj: object, dt_s: float = 1e-4) -> float:
    total = traj.total_s  # type: ignore[attr-defined]
    peak = 0.0
    for k in range(int(total / dt_s) + 1):
        traj.evaluate(k * dt_s)  # type: ignore[attr-defined]
        peak = max(peak, abs(traj.dtheta_ref_rad_s))  # type: ignore[attr-defined]
    return peak


@pytest.mark.parametrize(
    "amp, period, ramp, reps",
    [(0.4, 2.0, 1.0, 10), (0.4, 2.0, 0.1, 4), (0.3, 0.4, 0.4, 3), (0.5, 1.0, 0.0, 2)],
)
def test_planned_peak_speed_of_the_cosine_is_its_true_peak(
    amp: float, period: float, ramp: float, reps: int
) -> None:
    traj = PassiveRomTrajectory(amp, period, 0.3, ramp, reps)
    assert planned_peak_speed_rad_s(traj) == pytest.approx(_sampled_peak(traj), rel=1e-3)
    if ramp >= period:
        assert planned_peak_speed_rad_s(traj) == pytest.approx(amp * 2 * math.pi / period)


def test_the_identification_exercise_gives_its_design_bound() -> None:
    traj = make_exercise(
        "identification", amplitude_rad=0.4, period_s=2.0, centre_rad=0.3, repetitions=2, ramp_s=0
    )
    peak = planned_peak_speed_rad_s(traj)
    assert peak == traj.max_speed_rad_s and _sampled_peak(traj) <= peak * 1.0001


class _Ramp:
    """A trajectory kind the helper knows nothing about: sampled."""

    kind = "custom"
    period_s = 1.0
    total_s = 1.0
    ramp_s = 0.0
    rom_min_rad = 0.0
    rom_max_rad = 0.5
    dtheta_ref_rad_s = 0.0

    def evaluate(self, t: float) -> None:
        self.dtheta_ref_rad_s = 3.0 * t  # 3 rad/s at t = 1 s


def test_an_unknown_kind_is_sampled() -> None:
    assert planned_peak_speed_rad_s(_Ramp()) == pytest.approx(3.0)


def test_plan_refusal_names_the_number_it_exceeds() -> None:
    lim = SafetyLimits(max_velocity_rad_s=2.0)
    ok = PassiveRomTrajectory(0.4, 2.0, 0.3, 1.0, 2)  # 1.257 rad/s
    assert lim.plan_refusal(ok) is None
    fast = PassiveRomTrajectory(0.4, 1.0, 0.3, 1.0, 2)  # 2.513 rad/s
    why = lim.plan_refusal(fast)
    assert why is not None and "2.513 rad/s" in why and "max_velocity_rad_s 2 rad/s" in why
    wide = PassiveRomTrajectory(1.0, 2.0, 0.3, 1.0, 2)
    why = lim.plan_refusal(wide)
    assert why is not None and "range of motion" in why and "1.3000" in why


def test_set_exercise_refuses_a_plan_faster_than_the_velocity_limit(tmp_path: Path) -> None:
    cfg = service_config("plan-unused", tmp_path, record=False, safety={"max_velocity_rad_s": 2.0})
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        before = svc._next_traj
        ok, why, _ = svc.execute("set_exercise", {"amplitude_rad": 0.4, "period_s": 1.0, "centre_rad": 0.3})
        assert not ok and "peak speed 2.513 rad/s" in why and "max_velocity_rad_s 2 rad/s" in why, why
        assert svc._next_traj is before
        ok, why, _ = svc.execute("set_exercise", {"amplitude_rad": 0.4, "period_s": 1.5, "centre_rad": 0.3})
        assert ok, why  # 1.676 rad/s
    finally:
        svc.close()


def test_a_config_whose_exercise_is_too_fast_is_refused_at_load(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        service_config(
            "plan-unused",
            tmp_path,
            record=False,
            safety={"max_velocity_rad_s": 1.0},
            exercise={"period_s": 2.0},
        )
    assert err.value.key == "exercise.period_s" and "1.257 rad/s" in str(err.value)
