"""The simulated patient (drivers/sim/patient.py, docs/sim-patient.md): each term of the model, its
configuration, the SDO objects 0x5F00:07..09 and the truth 0x5F02:08..0C through the simulated
drive's SDO server, and the default (passive) patient leaving the plant exactly as it was."""

from __future__ import annotations

import math
import struct
import time
from typing import Any

import can
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.cia402 import codec
from drivers.sim.config import SimDriveConfig
from drivers.sim.patient import PASSIVE_PATIENT, PatientModelConfig, SimPatient
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams
from hil.core.plant import ElbowPlant
from hil.errors import ConfigError

DT = 0.001
J_T = PAPER_ROBOT.j_kgm2 + PAPER_PATIENT.j_h_kgm2
G_H = PAPER_PATIENT.g_h_nm


def model(**keys: Any) -> PatientModelConfig:
    return PatientModelConfig.from_mapping(keys)


def patient(seed: int = 1, **keys: Any) -> SimPatient:
    return SimPatient(model(**keys), PAPER_PATIENT, j_total_kgm2=J_T, period_s=DT, seed=seed)


def drive_open_loop(p: SimPatient, seconds: float, theta=lambda t: 0.0, dtheta=lambda t: 0.0) -> list[float]:
    """Step the patient alone over a prescribed motion; the torques, one per period."""
    out = []
    for k in range(round(seconds / DT)):
        t = k * DT
        out.append(p.step(t, theta(t), dtheta(t)))
    return out


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
def test_the_default_is_passive_and_keeps_the_forearm_keys():
    c = SimDriveConfig.from_mapping({})
    assert c.patient_model == PASSIVE_PATIENT and c.patient_model.passive
    c = SimDriveConfig.from_mapping({"patient": {"j_h_kgm2": 0.05, "g_h_nm": 3.0, "label": "x"}})
    assert c.patient == PatientParams(0.05, 3.0, "x") and c.patient_model.passive
    assert SimDriveConfig.from_mapping({"patient": None}).patient_model.passive
    p = patient()
    assert (
        drive_open_loop(p, 1.0, lambda t: 0.3 * math.sin(7 * t), lambda t: 2.1 * math.cos(7 * t))
        == [0.0] * 1000
    )


def test_model_keys_sit_beside_the_forearm_keys_and_errors_name_them():
    c = SimDriveConfig.from_mapping(
        {
            "patient": {
                "g_h_nm": 3.0,
                "strength": 0.4,
                "intent": {"period_s": 3.0},
                "spasms": [{"at_s": 1.0, "torque_nm": -2.0}],
                "tremor": {"amplitude_nm": 0.1},
            }
        }
    )
    assert c.patient.g_h_nm == 3.0 and c.patient.j_h_kgm2 == PAPER_PATIENT.j_h_kgm2
    m = c.patient_model
    assert (m.strength, m.intent.period_s, m.spasms[0].torque_nm, m.tremor.amplitude_nm) == (
        0.4,
        3.0,
        -2.0,
        0.1,
    )
    assert not m.passive
    for bad, key in (
        ({"strenght": 0.4}, "sim.patient"),
        ({"strength": -0.1}, "sim.patient.strength"),
        ({"intent": {"period": 2}}, "sim.patient.intent"),
        ({"spasms": [{"torque_nm": 4.0}]}, "sim.patient.spasms"),
        ({"spasms": {"at_s": 1}}, "sim.patient.spasms"),
        ({"spasticity": {"muscles": "biceps"}}, "sim.patient.spasticity.muscles"),
        ({"tremor": {"frequency_hz": 0.0}}, "sim.patient.tremor.frequency_hz"),
        ({"g_h_nm": -1.0}, "sim.patient.g_h_nm"),
    ):
        with pytest.raises(ConfigError) as err:
            SimDriveConfig.from_mapping({"patient": bad}, source="cfg.yaml")
        assert err.value.key == key, bad
        assert err.value.source == "cfg.yaml"
    with pytest.raises(ConfigError, match="patient_model"):
        SimDriveConfig.from_mapping({"patient_model": {}})


# ---------------------------------------------------------------------------------------------
# the model, term by term
# ---------------------------------------------------------------------------------------------
def test_voluntary_torque_saturates_at_strength_times_the_arms_gravity_torque():
    for strength in (0.1, 0.5, 1.0):
        p = patient(strength=strength, intent={"centre_rad": 1.5, "amplitude_rad": 0.0})
        torques = drive_open_loop(p, 0.5, theta=lambda t: -1.5)  # 3 rad below the target: full effort
        assert torques[-1] == pytest.approx(strength * G_H, rel=1e-12)
        assert p.max_voluntary_nm == pytest.approx(strength * G_H) and p.voluntary_nm == torques[-1]
        p = patient(strength=strength, intent={"centre_rad": -1.5, "amplitude_rad": 0.0})
        assert drive_open_loop(p, 0.5, theta=lambda t: 1.5)[-1] == pytest.approx(-strength * G_H, rel=1e-12)


def test_voluntary_torque_answers_an_error_after_the_reaction_delay():
    for delay in (0.1, 0.25):
        p = patient(
            strength=1.0, reaction_delay_s=delay, adaptation_time_s=None, intent={"amplitude_rad": 0.0}
        )
        torques = drive_open_loop(
            p, 1.0, theta=lambda t: 0.3 if t < 0.4 else 0.25
        )  # on target, then 50 mrad low
        changed = next(k for k, tq in enumerate(torques) if tq != torques[0]) * DT
        assert changed == pytest.approx(0.4 + delay, abs=1.5 * DT)
        assert torques[0] == 0.0 and torques[-1] == pytest.approx(J_T * (2 * math.pi * 0.5) ** 2 * 0.05)


def test_feed_forward_and_adaptation():
    # on the target the only torque is the anticipation J_T theta*'' (once the delayed
    # perception has caught up with the start)
    p = patient(strength=5.0, intent={"amplitude_rad": 0.4, "period_s": 2.0, "start_s": 0.1})
    for k in range(1000):
        t = k * DT
        th, dth, ddth = p.target(t) if t >= 0.1 else (0.3, 0.0, 0.0)
        p.step(t, th, dth)
        if t >= 0.1:
            assert p.voluntary_nm == pytest.approx(J_T * ddth, abs=1e-9), t
        else:
            assert p.voluntary_nm == 0.0
    # a constant error: the adaptation integral keeps growing the torque (without it, it stays)
    grow = patient(strength=5.0, adaptation_time_s=0.5, intent={"amplitude_rad": 0.0, "centre_rad": 0.1})
    flat = patient(strength=5.0, adaptation_time_s=None, intent={"amplitude_rad": 0.0, "centre_rad": 0.1})
    g, f = drive_open_loop(grow, 2.0), drive_open_loop(flat, 2.0)
    kp = J_T * math.pi**2
    assert f[-1] == pytest.approx(kp * 0.1) and g[-1] == pytest.approx(kp * 0.1 * (1 + 1.999 / 0.5), rel=0.01)


def test_fatigue_and_training_over_repetitions():
    p = patient(strength=0.8, fatigue={"per_repetition": 0.1, "floor": 0.5}, intent={"period_s": 0.5})
    seen = {}
    for k in range(round(5.0 / DT)):
        p.step(k * DT, 0.3, 0.0)
        seen[p.repetitions_done] = p.max_voluntary_nm
    for n in range(10):
        assert seen[n] == pytest.approx(G_H * 0.8 * max(0.5, 0.9**n)), n
    p = patient(strength=0.2, strength_per_repetition=0.06, intent={"period_s": 0.5, "repetitions": 10})
    torques = drive_open_loop(p, 6.0, theta=lambda t: -1.0)  # always far below: full effort
    assert p.repetitions_done == 11
    assert torques[round(0.25 / DT)] == pytest.approx(0.2 * G_H)
    assert torques[round(4.75 / DT)] == pytest.approx(0.74 * G_H)  # repetition 9
    assert torques[round(5.25 / DT)] == 0.0  # the ten repetitions are over: relaxed


def test_spasticity_only_above_the_catch_velocity_and_against_the_stretch():
    base = {"catch_velocity_rad_s": 1.0, "gain_nms_per_rad": 2.0, "reflex_delay_s": 0.0, "max_nm": 3.0}
    for v, flexors, extensors in (
        (-0.9, 0.0, 0.0),
        (-1.5, 1.0, 0.0),
        (-3.0, 3.0, 0.0),
        (1.5, 0.0, -1.0),
        (0.9, 0.0, 0.0),
    ):
        for muscles, want in (("flexors", flexors), ("extensors", extensors), ("both", flexors + extensors)):
            p = patient(spasticity={**base, "muscles": muscles})
            assert drive_open_loop(p, 0.05, dtheta=lambda t, v=v: v)[-1] == pytest.approx(want), (v, muscles)
            assert p.spasticity_nm == pytest.approx(want) and p.voluntary_nm == 0.0
    p = patient(spasticity={**base, "reflex_delay_s": 0.04})
    torques = drive_open_loop(p, 0.2, dtheta=lambda t: 0.0 if t < 0.1 else -2.0)
    onset = next(k for k, tq in enumerate(torques) if tq) * DT
    assert onset == pytest.approx(0.14, abs=1.5 * DT)


def test_spasms_by_time_and_by_angle_with_their_profile():
    p = patient(
        spasms=[
            {"at_s": 0.5, "torque_nm": 8.0, "rise_s": 0.4, "hold_s": 0.2, "fall_s": 0.1},  # 20 Nm/s to 8 Nm
            {"at_rad": 0.3, "at_s": 1.5, "torque_nm": -4.0, "rise_s": 0.0, "hold_s": 0.3, "fall_s": 0.0},
        ]
    )
    # the joint crosses 0.3 rad at t = 1.0 (too early for the second spasm) and again at t = 2.0
    torques = drive_open_loop(p, 3.0, theta=lambda t: 0.3 + 0.4 * math.sin(math.pi * t))
    at = lambda t: torques[round(t / DT)]  # noqa: E731
    assert at(0.499) == 0.0 and at(0.7) == pytest.approx(4.0) and at(0.9) == pytest.approx(8.0)
    assert at(1.05) == 8.0 and at(1.15) == pytest.approx(4.0, abs=0.01) and at(1.201) == 0.0
    assert p.spasm_onsets_s[0] == pytest.approx(0.5) and p.spasm_onsets_s[1] == pytest.approx(2.0, abs=2 * DT)
    assert at(2.1) == -4.0 and at(2.4) == 0.0 and len(p.spasm_onsets_s) == 2


def test_a_spasm_at_an_angle_waits_for_its_direction_of_crossing():
    p = patient(
        spasms=[
            {"at_rad": 0.5, "crossing": "extension", "torque_nm": 1.0, "hold_s": 0.05, "fall_s": 0.0},
            {"at_rad": 0.3, "crossing": "flexion", "torque_nm": 2.0, "hold_s": 0.05, "fall_s": 0.0},
        ]
    )
    # 0.5 rad is crossed going up at t = 1/6, down at 5/6; 0.3 rad going down at t = 1, up at 2
    torques = drive_open_loop(p, 2.5, theta=lambda t: 0.3 + 0.4 * math.sin(math.pi * t))
    assert p.spasm_onsets_s == [pytest.approx(5 / 6, abs=2 * DT), pytest.approx(2.0, abs=2 * DT)]
    assert torques[round(0.86 / DT)] == 1.0 and torques[round(2.02 / DT)] == 2.0
    assert sum(1 for tq in torques if tq) == pytest.approx(100, abs=2)


def test_random_spasms_follow_the_rate_and_the_seed():
    cfg = {"random_spasms": {"rate_per_min": 30.0, "hold_s": 0.1, "rise_s": 0.0, "fall_s": 0.0}}
    a, b, c = patient(seed=7, **cfg), patient(seed=7, **cfg), patient(seed=8, **cfg)
    ta, tb, tc = (drive_open_loop(p, 60.0) for p in (a, b, c))
    assert ta == tb and a.spasm_onsets_s == b.spasm_onsets_s and ta != tc
    assert 15 <= len(a.spasm_onsets_s) <= 45  # Poisson(30)
    assert {round(tq, 9) for tq in ta} == {0.0, 4.0, -4.0}  # "either": both signs


def test_tremor_frequency_amplitude_and_phase_from_the_seed():
    for f in (4.0, 6.0):
        p = patient(tremor={"amplitude_nm": 0.3, "frequency_hz": f})
        torques = drive_open_loop(p, 5.0)
        ups = sum(1 for x, y in zip(torques, torques[1:], strict=False) if x < 0.0 <= y)
        assert ups == pytest.approx(5.0 * f, abs=1)
        assert max(torques) == pytest.approx(0.3, abs=1e-3) and p.tremor_nm == torques[-1]
    first = {patient(seed=s, tremor={"amplitude_nm": 0.3}).step(0.0, 0.0, 0.0) for s in range(5)}
    assert len(first) == 5


def test_a_whole_patient_is_deterministic_from_its_seed():
    cfg = dict(
        strength=0.5,
        spasticity={"catch_velocity_rad_s": 0.5},
        random_spasms={"rate_per_min": 20.0},
        tremor={"amplitude_nm": 0.2},
    )
    runs = []
    for seed in (3, 3, 4):
        p = patient(seed=seed, **cfg)
        runs.append(
            drive_open_loop(p, 10.0, lambda t: 0.3 * math.sin(3 * t), lambda t: 0.9 * math.cos(3 * t))
        )
    assert runs[0] == runs[1] and runs[0] != runs[2]


def _closed_loop(strength: float, support: float, seconds: float = 8.0) -> float:
    """The patient on the plant with a robot that cancels its own friction and gravity and
    ``support`` x the arm's gravity (an ideal active mode); the fraction of the intent's range
    of motion reached after the first 4 s."""
    robot = PAPER_ROBOT
    plant = ElbowPlant(robot, PAPER_PATIENT, theta0_rad=0.3, theta_min_rad=-1.2, theta_max_rad=1.6)
    p = patient(strength=strength)
    lo, hi = math.inf, -math.inf
    for _ in range(round(seconds / DT)):
        w, c = plant.dtheta_rad_s, math.cos(plant.theta_rad)
        motor = (
            (robot.g_r_nm + support * G_H) * c
            + robot.b_nms_per_rad * w
            + math.copysign(robot.f_s_nm, w) * (w != 0)
        )
        plant.step(motor, DT, p.step(plant.t_s, plant.theta_rad, w))
        if plant.t_s > 4.0:
            lo, hi = min(lo, plant.theta_rad), max(hi, plant.theta_rad)
    return (hi - lo) / 0.8


def test_with_gravity_support_a_weak_patient_moves_through_the_range_without_it_not():
    assert _closed_loop(0.2, support=1.0) >= 0.95
    assert _closed_loop(0.2, support=0.0) <= 0.05
    assert _closed_loop(1.0, support=0.0) >= 0.5  # a strong patient lifts the unsupported arm


# ---------------------------------------------------------------------------------------------
# through the simulated drive: SDO 0x5F00:07..09, truth 0x5F02:08..0C
# ---------------------------------------------------------------------------------------------
class _Sync:
    """SYNCs on the test's virtual bus: in lockstep each is one physics period."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def steps(self, drive: Any, n: int) -> None:
        for _ in range(n):
            t0 = drive.plant.t_s
            self.bus.send(can.Message(arbitration_id=codec.COB_SYNC, data=b"", is_extended_id=False))
            end = time.monotonic() + 2.0
            while drive.plant.t_s == t0 and time.monotonic() < end:
                time.sleep(0.0002)
            assert drive.plant.t_s > t0

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def sync(virtual_channel: str):
    s = _Sync(virtual_channel)
    yield s
    s.close()


def _i32(x: int) -> bytes:
    return struct.pack("<i", x)


def _truth(h: Any, sub: int) -> float:
    return struct.unpack("<f", h.sdo_upload(0x5F02, sub))[0]


def test_injected_torque_reaches_the_plant_and_the_truth(sim_factory, virtual_channel, sync):
    # no forearm, no end stops: the robot alone, unpowered, from horizontal
    h = sim_factory("virtual", virtual_channel, patient=None, theta_min_rad=None, theta_max_rad=None)
    d = h.drive
    h.sdo_download(0x5F00, 7, _i32(1500))
    assert struct.unpack("<i", h.sdo_upload(0x5F00, 7))[0] == 1500
    assert d.patient_torque_nm == 0.0  # takes effect at the next physics step
    sync.steps(d, 1)
    robot = d.config.robot
    want = (1.5 - robot.f_s_nm - robot.g_r_nm) / robot.j_kgm2  # from rest, friction against the rise
    assert d.plant.ddtheta_rad_s2 == pytest.approx(want, rel=2e-3)
    assert d.patient_torque_nm == 1.5 and _truth(h, 8) == pytest.approx(1.5)
    assert _truth(h, 9) == 0.0 and _truth(h, 10) == 0.0  # not the patient's, not a wall
    assert d.plant.motor_torque_nm == 0.0  # the truth's motor torque is the motor's alone
    h.sdo_download(0x5F00, 7, _i32(-2500))  # held until rewritten
    sync.steps(d, 3)
    assert _truth(h, 8) == pytest.approx(-2.5) and struct.unpack("<i", h.sdo_upload(0x5F00, 7))[0] == -2500
    h.sdo_download(0x5F00, 7, _i32(0))
    sync.steps(d, 1)
    assert _truth(h, 8) == 0.0


def test_the_wall_blocks_flexion_beyond_its_angle(sim_factory, virtual_channel, sync):
    h = sim_factory("virtual", virtual_channel, patient=None, theta0_rad=0.3)
    d = h.drive
    h.sdo_download(0x5F00, 8, _i32(200))
    h.sdo_download(0x5F00, 9, struct.pack("<I", 100_000))  # 100 Nm/rad
    assert (h.sdo_u(0x5F00, 8), h.sdo_u(0x5F00, 9)) == (200, 100_000)
    sync.steps(d, 1)
    assert _truth(h, 10) == pytest.approx(-100.0 * 0.1, rel=1e-6) and _truth(h, 8) == _truth(h, 10)
    assert d.plant.ddtheta_rad_s2 < -50.0  # pushed back
    h.sdo_download(0x5F00, 8, _i32(500))  # the joint is below the wall now: nothing
    sync.steps(d, 1)
    assert _truth(h, 10) == 0.0 and d.patient.wall_nm == 0.0
    h.sdo_download(0x5F00, 8, _i32(-200))
    h.sdo_download(0x5F00, 9, struct.pack("<I", 0))  # stiffness 0: no wall, wherever it is
    sync.steps(d, 1)
    assert _truth(h, 10) == 0.0


def test_injection_writes_out_of_range_are_refused(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel)
    for sub, data, code in (
        (7, _i32(50_001), 0x0609_0031),
        (7, _i32(-50_001), 0x0609_0032),
        (8, _i32(6_301), 0x0609_0031),
        (8, _i32(-6_301), 0x0609_0032),
        (9, struct.pack("<I", 2_000_001), 0x0609_0031),
    ):
        with pytest.raises(SdoAbortedError) as err:
            h.sdo_download(0x5F00, sub, data)
        assert err.value.code == code
        assert h.sdo_u(0x5F00, sub) == 0
    h.sdo_download(0x5F00, 7, _i32(-50_000))
    assert h.drive.patient.injected_nm == -50.0


def test_the_patient_models_truth_over_sdo(sim_factory, virtual_channel, sync):
    h = sim_factory(
        "virtual",
        virtual_channel,
        theta0_rad=-1.0,
        patient={
            "strength": 0.5,
            "intent": {"centre_rad": 1.5, "amplitude_rad": 0.0},
            "tremor": {"amplitude_nm": 0.1},
        },
    )
    d = h.drive
    sync.steps(d, 5)
    p = d.patient
    assert p.voluntary_nm == pytest.approx(0.5 * G_H)  # far below the target: full effort
    for sub, value in ((8, p.total_nm), (9, p.model_nm), (11, p.voluntary_nm), (12, 0.5 * G_H)):
        assert _truth(h, sub) == pytest.approx(value, rel=1e-6), sub
    assert p.model_nm == p.voluntary_nm + p.tremor_nm and p.tremor_nm != 0.0
    h.sdo_download(0x5F00, 7, _i32(-1000))
    h.sdo_download(0x5F00, 8, _i32(-1200))  # a wall the arm is beyond
    h.sdo_download(0x5F00, 9, struct.pack("<I", 10_000))
    sync.steps(d, 1)
    assert -10.0 * 0.3 < p.wall_nm < 0.0  # 10 Nm/rad, the arm about 0.2 rad beyond the wall
    assert _truth(h, 8) == pytest.approx(p.model_nm - 1.0 + p.wall_nm, rel=1e-6)
    # the torque the robot applies to the forearm: its reaction less the patient's own torques
    reaction = d.plant.reaction_torque_nm()
    assert reaction == pytest.approx(_truth(h, 7), rel=1e-6)
    assert _truth(h, 13) == pytest.approx(reaction - (p.model_nm - 1.0), rel=1e-6)
    assert d.robot_on_forearm_nm == reaction - (p.total_nm - p.wall_nm)


def test_the_holding_brake_holds_against_the_patient(sim_factory, virtual_channel, sync):
    for brake_nm, moves in ((10.0, False), (None, True)):
        ch = f"{virtual_channel}-{brake_nm}"
        s = _Sync(ch)
        try:
            h = sim_factory("virtual", ch, patient=None, theta0_rad=0.3, holding_brake_torque_nm=brake_nm)
            h.sdo_download(0x5F00, 7, _i32(4000))
            s.steps(h.drive, 200)
            moved = abs(h.drive.plant.theta_rad - 0.3)
            # the brake grips after its fall time (0x3158:02), then holds 4 Nm up against gravity
            assert moved > 0.05 if moves else moved < 0.005 and h.drive.plant.dtheta_rad_s == 0.0
        finally:
            s.close()


def test_the_default_patient_leaves_the_drives_plant_exactly_as_the_plant_alone(sim_factory, virtual_channel):
    from test_sim_drive import N, Raw, configure_cst_pdos, enable

    h = sim_factory("virtual", virtual_channel, theta0_rad=0.2, current_noise_a=0.05)
    d = h.drive
    rec: list[tuple[float, float, float, float]] = []
    inner = d._physics_step

    def physics_step(now: float) -> None:
        inner(now)
        rec.append((d.plant.motor_torque_nm, d.plant.theta_rad, d.plant.dtheta_rad_s, d.patient_torque_nm))

    d._physics_step = physics_step
    raw = Raw(virtual_channel)
    try:
        configure_cst_pdos(h)
        raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
        enable(raw, 300)
        for k in range(300):
            raw.send(0x201, codec.encode_rpdo1(0x0F, 300 + 3 * k, 0))
            raw.sync()
    finally:
        raw.close()
    cfg = d.config
    ref = ElbowPlant(
        cfg.robot,
        cfg.patient,
        theta0_rad=cfg.theta0_rad,
        substeps=cfg.substeps,
        theta_min_rad=cfg.theta_min_rad,
        theta_max_rad=cfg.theta_max_rad,
    )
    assert len(rec) > 300 and len({r[1] for r in rec}) > 200  # it moved
    for motor, theta, dtheta, patient_nm in rec:
        ref.step(motor, cfg.period_s)
        assert (ref.theta_rad, ref.dtheta_rad_s, patient_nm) == (theta, dtheta, 0.0)


def test_the_torque_on_a_still_forearm_is_its_weight_less_the_patients_push(
    sim_factory, virtual_channel, sync
):
    h = sim_factory("virtual", virtual_channel, theta0_rad=0.0, holding_brake_torque_nm=20.0)
    d = h.drive
    h.sdo_download(0x5F00, 7, _i32(1000))  # the patient pushes up with 1 Nm
    sync.steps(d, 200)  # the brake has gripped: the arm is still
    assert d.plant.dtheta_rad_s == 0.0 and d.plant.ddtheta_rad_s2 == 0.0
    want = G_H * math.cos(d.plant.theta_rad) - 1.0
    assert d.robot_on_forearm_nm == pytest.approx(want) and _truth(h, 13) == pytest.approx(want, rel=1e-6)
    assert abs(d.plant.theta_rad) < 0.01
