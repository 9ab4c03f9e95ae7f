"""hil.core.interaction: the control laws and detectors of the patient in the loop, on the pure plant.

The plant (hil.core.plant.ElbowPlant, the paper's robot and patient) is stepped with the laws'
torque plus the robot's gravity and the supported arm gravity, as the service's offset adds them,
and an external (patient) torque of the test's own.
"""

from __future__ import annotations

import math

import pytest

from hil.core import interaction as ix
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT
from hil.core.plant import ElbowPlant
from hil.core.rtob import Rtob
from hil.errors import ConfigError

DT = 0.001
TUNE = ix.InteractionTuning()
G_H = PAPER_PATIENT.g_h_nm
G_R = PAPER_ROBOT.g_r_nm


# -- kinds and parameters ------------------------------------------------------------------------
def test_kinds_and_alias() -> None:
    assert ix.check_kind("passive_rom") == "passive"
    for k in ix.KINDS:
        assert ix.check_kind(k) == k
    assert ix.kind_code("active") == ix.ACTIVE
    with pytest.raises(ConfigError, match="allowed: passive, active, assisted, resistive"):
        ix.check_kind("chirp")
    with pytest.raises(ConfigError):
        ix.check_kind(3)


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        ({"assist_min": 0.8, "assist_max": 0.5}, "exercise.assist_min"),
        ({"assist_max": 1.5}, "exercise.assist_max"),
        ({"resist_damping_nms_per_rad": 21.0}, "exercise.resist_damping_nms_per_rad"),
        ({"resist_stiffness_nm_per_rad": -1.0}, "exercise.resist_stiffness_nm_per_rad"),
        ({"interaction_limit_nm": 0.4}, "exercise.interaction_limit_nm"),
        ({"interaction_limit_nm": math.nan}, "exercise.interaction_limit_nm"),
        ({"kind": "isokinetic"}, "exercise.kind"),
    ],
)
def test_params_refused(kw: dict[str, float], key: str) -> None:
    with pytest.raises(ConfigError) as ei:
        ix.InteractionParams(**kw)  # type: ignore[arg-type]
    assert key in str(ei.value)


def test_params_alias_canonical() -> None:
    assert ix.InteractionParams(kind="passive_rom").kind == "passive"


# -- the patient's torque on the plant with the RTOB -------------------------------------------------
def _observe(
    tau_ext_nm: float, *, seconds: float = 0.3, t_on: float = 0.1
) -> list[tuple[float, float, float]]:
    """The plant held by a PD at 0.3 rad with exact gravity compensation; an external torque from
    ``t_on``. Returns (t, true external, estimate) per tick."""
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=0.3)
    rtob = Rtob(PAPER_ROBOT, 200.0, DT)
    obs = ix.PatientTorqueObserver(200.0, DT)
    out = []
    current = 0.0
    for k in range(int(seconds / DT)):
        t = k * DT
        ext = tau_ext_nm if t >= t_on else 0.0
        th, w = plant.theta_rad, plant.dtheta_rad_s
        y = rtob.update(current, th, w)
        est = obs.update(y, th, w, PAPER_PATIENT.j_h_kgm2, G_H, 0.0, 0.0)
        out.append((t, ext, est))
        tq = 300.0 * (0.3 - th) - 20.0 * w + (G_R + G_H) * math.cos(th)
        current = tq / PAPER_ROBOT.k_t_nm_per_a
        plant.step_current(current, DT, ext)
    return out


def test_patient_torque_estimate_tracks_a_step() -> None:
    rows = _observe(1.5)
    before = [abs(e) for t, _, e in rows if 0.05 < t < 0.1]
    assert max(before) < 0.05, "no patient torque: the estimate stays near 0"
    after = [e for t, _, e in rows if t > 0.13]
    assert all(abs(e - 1.5) < 0.1 for e in after), (min(after), max(after))
    t90 = next(t for t, _, e in rows if t >= 0.1 and e > 0.9 * 1.5)
    assert t90 - 0.1 < 0.02, "the RTOB's 5 ms low-pass (and one sample): 90 % within 20 ms"


def test_patient_torque_sign_is_flexion_positive() -> None:
    rows = _observe(-2.0)
    assert rows[-1][2] == pytest.approx(-2.0, abs=0.1)


def test_sigma_grows_with_the_estimate_variance() -> None:
    obs = ix.PatientTorqueObserver(200.0, DT, sigma_floor_nm=0.1)
    obs.update(0.0, 0.0, 0.0, 0.03, 2.6, 0.0, 0.0)
    assert obs.sigma_nm == pytest.approx(0.1)
    obs.update(0.0, 0.0, 0.0, 0.03, 2.6, 0.0, 0.25)  # var_g 0.25 Nm^2, cos 1: sigma sqrt(0.26)
    assert obs.sigma_nm == pytest.approx(math.sqrt(0.25 + 0.01), rel=1e-6)
    assert math.isnan(obs.update(math.nan, 0.0, 0.0, 0.03, 2.6, 0.0, 0.0))


# -- activity and yield detectors ------------------------------------------------------------------
def test_activity_onset_and_hangover() -> None:
    det = ix.ActivityDetector(TUNE, DT)
    for _ in range(10):
        det.update(1.0, 0.1)
    assert not det.active, "shorter than the onset"
    for _ in range(15):
        det.update(1.0, 0.1)
    assert det.active
    for _ in range(int(TUNE.activity_hangover_s / DT) - 5):
        det.update(0.0, 0.1)
    assert det.active, "inside the hangover"
    for _ in range(10):
        det.update(0.0, 0.1)
    assert not det.active


def test_activity_threshold_follows_sigma() -> None:
    det = ix.ActivityDetector(TUNE, DT)
    for _ in range(100):
        det.update(1.0, 0.5)  # 3 sigma = 1.5 Nm: 1 Nm is within the uncertainty
    assert not det.active


def test_yield_trips_fast_and_tells_a_spasm_from_an_obstacle() -> None:
    det = ix.YieldDetector(TUNE, DT, 3.0)
    trips = [det.update(k * DT, 2.9, 0.3) for k in range(200)]
    assert not any(trips), "below the limit"
    k_trip = next(k for k in range(100) if det.update(0.2 + k * DT, 3.2, 0.31))
    assert (k_trip + 1) * DT <= TUNE.yield_confirm_s + 1e-9
    assert det.tripped and det.event_torque_nm == 3.2 and det.event_angle_rad == 0.31
    # the torque persists while the robot holds compliantly: a spasm
    for k in range(int(TUNE.classify_s / DT) + 1):
        det.update(0.3 + k * DT, 3.0, 0.35)
    assert det.classified and ix.EVENT_KINDS[det.event_kind] == "spasm"
    for k in range(int(TUNE.yield_release_s / DT) + 1):
        det.update(1.0 + k * DT, 0.2, 0.35)
    assert det.released
    det.rearm()
    assert not det.tripped
    # a wall: the torque vanishes once the robot stops pushing
    while not det.update(3.0, 4.0, 0.5):
        pass
    det.update(3.001, 0.5, 0.5)
    assert det.classified and ix.EVENT_KINDS[det.event_kind] == "obstacle"


def test_yield_ignores_nan() -> None:
    det = ix.YieldDetector(TUNE, DT, 3.0)
    assert not any(det.update(k * DT, math.nan, 0.0) for k in range(100))


# -- assist as needed ---------------------------------------------------------------------------------
def test_assist_adapts_to_the_error_within_bounds() -> None:
    ad = ix.AssistAdapter(TUNE, DT, 0.1, 0.9)
    assert ad.level == 0.9, "starts assisting fully"
    for _ in range(int(20.0 / DT)):
        ad.update(0.0, DT)  # the patient keeps up: forgotten down to the lower bound
    assert ad.level == pytest.approx(0.1)
    for _ in range(int(20.0 / DT)):
        ad.update(0.2, DT)  # lagging 0.2 rad: up to the upper bound
    assert ad.level == pytest.approx(0.9)
    ad.reset(0.0, 1.0)
    for _ in range(int(60.0 / DT)):
        ad.update(0.01, DT)
    eq = TUNE.assist_gain_per_rad_s * 0.01 / TUNE.assist_forgetting_per_s
    assert ad.level == pytest.approx(eq, rel=0.02), "equilibrium gamma |e| / lambda"


# -- control laws on the plant --------------------------------------------------------------------------
def _run_active(
    patient_nm: float, support: float, seconds: float = 3.0, lo: float = -0.1, hi: float = 0.7
) -> tuple[float, float]:
    """The active law with the offset (robot gravity + support x arm gravity) and a constant
    patient torque, from rest at the lower wall; returns the true (min, max) angle."""
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=lo)
    tmin = tmax = plant.theta_rad
    for _ in range(int(seconds / DT)):
        th, w = plant.theta_rad, plant.dtheta_rad_s
        tq = (
            ix.friction_comp_nm(w, PAPER_ROBOT.b_nms_per_rad, PAPER_ROBOT.f_s_nm, TUNE)
            + ix.wall_torque_nm(th, w, lo, hi, TUNE)
            + ix.speed_brake_nm(w, TUNE)
            + (G_R + support * G_H) * math.cos(th)
        )
        plant.step(tq, DT, patient_nm)
        tmin = min(tmin, plant.theta_rad)
        tmax = max(tmax, plant.theta_rad)
    return tmin, tmax


def test_active_support_lets_a_weak_patient_lift() -> None:
    weak = 0.2 * G_H  # 0.53 Nm: above the breakaway friction, far below the arm's weight
    _, hi_sup = _run_active(weak, 1.0)
    _, hi_none = _run_active(weak, 0.0)
    assert hi_sup > 0.6, "with the arm's weight supported the patient lifts it to the upper wall"
    assert hi_none < -0.05, "without support it stays down"


def test_active_walls_hold_the_arm_in_the_range() -> None:
    lo, hi = _run_active(2.0, 1.0)
    # the speed brake keeps the impact soft: the overshoot stays a few centiradians past the
    # wall's static deflection (2 Nm / 40 Nm/rad = 0.05 rad)
    assert hi < 0.7 + 2.0 / TUNE.wall_stiffness_nm_per_rad + 0.06, "the wall takes the patient's torque"
    assert lo > -0.1 - 0.02


def test_active_law_is_transparent_at_constant_speed() -> None:
    """At 0.5 rad/s the law cancels nearly all of the robot's friction: the patient spends little."""
    tq = ix.friction_comp_nm(0.5, PAPER_ROBOT.b_nms_per_rad, PAPER_ROBOT.f_s_nm, TUNE)
    friction = PAPER_ROBOT.b_nms_per_rad * 0.5 + PAPER_ROBOT.f_s_nm
    assert friction - tq < 0.2
    assert friction - tq > 0.0, "less than all of it: the joint stays passive"


def test_resistive_law_resists() -> None:
    assert ix.resistive_torque_nm(0.5, 0.0, 0.3, 10.0, 2.0) == pytest.approx(-2.0)
    assert ix.resistive_torque_nm(0.3, 1.0, 0.3, 10.0, 2.0) == pytest.approx(-2.0)
    assert ix.resistive_torque_nm(0.3, 0.0, 0.3, 10.0, 2.0) == 0.0


def test_assist_law_pulls_to_the_reference() -> None:
    assert ix.assist_torque_nm(0.5, 0.01, 0.0, TUNE) == pytest.approx(
        0.5 * TUNE.assist_stiffness_nm_per_rad * 0.01
    )
    assert ix.assist_torque_nm(0.0, 0.1, 1.0, TUNE) == 0.0


def test_compliant_hold_brakes_and_never_pushes() -> None:
    b, fs = PAPER_ROBOT.b_nms_per_rad, PAPER_ROBOT.f_s_nm
    for v0 in (-1.2, 0.0, 1.2):
        for w in (-2.0, -0.5, 0.0, 0.5, 2.0):
            vr = ix.yield_velocity_ref(v0, 0.1, TUNE)
            tq = ix.compliant_hold_torque_nm(0.3, w, -0.6, 1.2, b, fs, TUNE, vr)
            tq -= ix.friction_comp_nm(w, b, fs, TUNE)
            assert tq * w <= 1e-12, (v0, w, tq)  # inside the walls: it only ever resists the motion
    assert ix.yield_velocity_ref(1.0, TUNE.yield_stop_s + 0.01, TUNE) == 0.0


def test_compliant_hold_yields_to_a_spasm_on_the_plant() -> None:
    """A 4 Nm spasm on the held arm: it moves the arm (the robot gives way), slowly, and the
    torque the robot puts on the patient's forearm stays at the spasm's."""
    plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=0.3)
    b, fs = PAPER_ROBOT.b_nms_per_rad, PAPER_ROBOT.f_s_nm
    worst = 0.0
    for _ in range(int(1.0 / DT)):
        th, w = plant.theta_rad, plant.dtheta_rad_s
        tq = ix.compliant_hold_torque_nm(th, w, -0.65, 1.25, b, fs, TUNE) + (G_R + G_H) * math.cos(th)
        w0 = plant.dtheta_rad_s
        plant.step(tq, DT, 4.0)
        dd = (plant.dtheta_rad_s - w0) / DT
        worst = max(worst, abs(PAPER_PATIENT.j_h_kgm2 * dd - 4.0))
    assert plant.theta_rad > 0.45, "the arm went with the spasm"
    assert plant.dtheta_rad_s < 4.0 / TUNE.yield_damping_nms_per_rad + 0.05, "at the damper's speed"
    assert worst <= 4.0 + 1e-6


def test_event_text_is_plain() -> None:
    txt = ix.event_text(0, math.radians(30.0), 4.2, 3.5)
    assert txt.startswith("Spasm at 30° elbow angle") and "4.2 Nm" in txt and "3.5 Nm" in txt
    assert ix.event_text(1, 0.5, -4.0, 3.5).startswith("Obstacle at 29°")


def test_dither_frees_a_patient_weaker_than_stiction() -> None:
    """0.25 Nm (below F_S = 0.30 Nm) on the supported arm at rest: stuck without the dither,
    moving with it."""

    def run(dither: bool) -> float:
        plant = ElbowPlant(PAPER_ROBOT, PAPER_PATIENT, theta0_rad=0.3)
        b, fs = PAPER_ROBOT.b_nms_per_rad, PAPER_ROBOT.f_s_nm
        for k in range(int(1.0 / DT)):
            th, w = plant.theta_rad, plant.dtheta_rad_s
            tq = ix.friction_comp_nm(w, b, fs, TUNE) + (G_R + G_H) * math.cos(th)
            if dither:
                tq += ix.dither_nm(k * DT, w, fs, TUNE)
            plant.step(tq, DT, 0.25)
        return plant.theta_rad - 0.3

    assert abs(run(False)) < 1e-6
    assert run(True) > 0.05
    assert ix.dither_nm(0.0, 1.0, 0.3, TUNE) == 0.0, "only at rest"
