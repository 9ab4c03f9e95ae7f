"""The patient in the loop in the real service tick, lockstep against the simulated drive and its
simulated patient (docs/interaction.md, docs/sim-patient.md).

The rig is tools/bench_interaction.py's (the benchmark's cases are these, measured over seeds):
every run starts with a passive identification until the estimate is trusted (about 5 s of
service time, about as long on the wall clock). Everything is judged on the simulated drive's TRUE
arm and TRUE patient torque.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from rigs import load_tool, service_config

from hil.errors import ConfigError
from hil.service.hilservice import HilService

bench = load_tool("bench_interaction")


# -- set_exercise and the config: the new arguments ---------------------------------------------------
def _svc(virtual_channel: str, tmp_path: Path, **exercise: Any) -> HilService:
    return HilService(
        service_config(virtual_channel, tmp_path, record=False, exercise=exercise),
        install_signal_handlers=False,
    )


def test_set_exercise_new_arguments(virtual_channel: str, tmp_path: Path) -> None:
    svc = _svc(virtual_channel, tmp_path, autostart=False)
    assert svc.snapshot()["interaction"]["kind"] == "passive"
    ok, why, data = svc.execute(
        "set_exercise",
        {"kind": "assisted", "assist_min": 0.2, "assist_max": 0.7, "interaction_limit_nm": 4.0},
    )
    assert ok, why
    assert (
        data is not None and data["exercise"]["assist_min"] == 0.2 and data["exercise"]["kind"] == "assisted"
    )
    snap = svc.snapshot()["interaction"]
    assert snap["kind"] == "assisted" and snap["interaction_limit_nm"] == 4.0
    assert snap["estimate_phase"] in ("learning (patient passive)", "held (patient active)")
    # a subset keeps the rest
    ok, why, data = svc.execute("set_exercise", {"resist_stiffness_nm_per_rad": 10.0, "kind": "resistive"})
    assert ok, why
    assert data is not None and data["exercise"]["assist_max"] == 0.7
    ok, _, _ = svc.execute("set_exercise", {"kind": "passive_rom"})
    assert ok and svc.interaction.next_params.kind == "passive"


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ({"assist_min": 0.9, "assist_max": 0.5}, "assist_min"),
        ({"interaction_limit_nm": 30.0}, "interaction_limit_nm"),
        ({"resist_damping_nms_per_rad": -1.0}, "resist_damping_nms_per_rad"),
        ({"kind": "isokinetic"}, "exercise.kind"),
    ],
)
def test_set_exercise_refuses_bad_arguments(
    virtual_channel: str, tmp_path: Path, args: dict[str, Any], words: str
) -> None:
    svc = _svc(virtual_channel, tmp_path, autostart=False)
    before = svc.interaction.next_params
    ok, why, _ = svc.execute("set_exercise", args)
    assert not ok and words in why and why.startswith("refused")
    assert svc.interaction.next_params is before, "nothing changed"


def test_protocol_checks_the_new_arguments() -> None:
    from hil.service.protocol import COMMANDS

    spec = {a.name: a for a in COMMANDS["set_exercise"].args}
    assert (spec["assist_max"].lo, spec["assist_max"].hi) == (0.0, 1.0)
    assert (spec["interaction_limit_nm"].lo, spec["interaction_limit_nm"].hi) == (0.5, 15.0)
    assert (spec["resist_stiffness_nm_per_rad"].lo, spec["resist_stiffness_nm_per_rad"].hi) == (0.0, 50.0)
    assert (spec["resist_damping_nms_per_rad"].lo, spec["resist_damping_nms_per_rad"].hi) == (0.0, 20.0)


def test_config_exercise_keys(virtual_channel: str, tmp_path: Path) -> None:
    svc = _svc(virtual_channel, tmp_path, kind="resistive", resist_stiffness_nm_per_rad=5.0)
    assert svc.interaction.params.kind == "resistive"
    assert svc.interaction.params.resist_stiffness_nm_per_rad == 5.0
    with pytest.raises(ConfigError, match="exercise.interaction_limit_nm"):
        service_config(virtual_channel, tmp_path, exercise={"interaction_limit_nm": 0.1})


# -- the modes on the true arm ---------------------------------------------------------------------
def _active_range(tmp_path: Path, support: float, strength: float = 0.2) -> dict[str, Any]:
    return bench.case_active_rom(tmp_path, 0, strength, support)


@pytest.mark.slow
def test_active_support_lets_a_weak_patient_move_the_arm(tmp_path: Path) -> None:
    """The paper's claim: with the arm's weight supported a patient at 0.2 of it moves the arm
    through the range; without, they cannot."""
    sup = _active_range(tmp_path, 1.0)
    none = _active_range(tmp_path, 0.0)
    assert sup["state"] == "exercising" and none["state"] == "exercising"
    assert sup["rom_fraction"] >= 0.9, sup
    assert none["rom_fraction"] <= 0.3, none


@pytest.mark.slow
def test_spasm_makes_the_robot_yield(tmp_path: Path) -> None:
    """A 4 Nm step mid-swing in the passive exercise: yielded within 100 ms of the true torque
    crossing the limit, no more than the limit + 1 Nm on the patient, no fault, the event in the
    snapshot and the session's events in plain words."""
    r = bench.case_disturbance(tmp_path, 0, "spasm_step", True)
    assert r["detection_delay_s"] is not None and 0.0 <= r["detection_delay_s"] <= 0.1, r
    assert r["max_torque_on_patient_nm"] <= r["limit_nm"] + 1.0, r
    assert r["state"] == "holding", r
    assert r["events"] == 1
    ev = r["last_event"]
    assert ev["kind"] == "spasm" and math.isfinite(ev["angle_rad"]) and ev["text"].startswith("Spasm at")
    (rec,) = r["session_events"]
    assert rec["kind"] == "interaction" and rec["event"] == "spasm" and rec["angle_rad"] == ev["angle_rad"]
    assert r["speed_at_end_rad_s"] < 0.1, "no runaway"


@pytest.mark.slow
def test_without_yield_the_robot_pushes_through_a_spasm(tmp_path: Path) -> None:
    """The same spasm with the limit at its maximum: no event, the exercise pushes on."""
    r = bench.case_disturbance(tmp_path, 0, "spasm_step", False)
    assert r["detection_delay_s"] is None and r["events"] == 0 and r["state"] == "exercising"


@pytest.mark.slow
def test_wall_is_an_obstacle(tmp_path: Path) -> None:
    r = bench.case_disturbance(tmp_path, 0, "wall", True)
    assert r["detection_delay_s"] is not None and r["detection_delay_s"] <= 0.1
    assert r["last_event"]["kind"] == "obstacle", r["last_event"]
    assert r["true_range_rad"][1] < 0.6, "the robot did not push the arm through the wall"
    assert r["state"] == "holding"


@pytest.mark.slow
def test_estimate_held_while_the_patient_is_active(tmp_path: Path) -> None:
    r = bench.case_estimate_hold(tmp_path, 0, 0.5)
    assert r["patient_torque_max_rel_gravity"] >= 0.2
    assert r["held_fraction"] > 0.9
    assert r["g_h_moved_rel"] <= 0.01, r
    assert r["trusted_at_end"]


@pytest.mark.slow
def test_assisted_withdraws_as_the_patient_gets_stronger(tmp_path: Path) -> None:
    r = bench.case_assisted(tmp_path, 0, True)
    assert r["assist_fall"] >= 0.5, r["per_repetition"]
    assert r["max_error_deg"] <= 5.0
    assert r["state"] == "exercising"


@pytest.mark.slow
def test_snapshot_and_record_columns_while_active(tmp_path: Path) -> None:
    with bench.Rig(tmp_path, seed=1, patient={"strength": 0.0}) as rig:
        rig.passive_identification()
        rig.start(0.5, kind="resistive", resist_stiffness_nm_per_rad=2.0)
        rig.tick(1500)
        svc = rig.svc
        snap = svc.snapshot()["interaction"]
        assert snap["kind"] == "resistive" and snap["estimate_phase"] == "held (patient active)"
        assert math.isfinite(snap["patient_torque_nm"]) and snap["patient_torque_sigma_nm"] > 0.0
        lo, hi = snap["active_rom_rad"]
        assert hi > lo
        assert 0.0 <= snap["robot_work_share"] <= 1.0
        # the estimate against the truth: within a few sigma of the true patient torque
        assert abs(snap["patient_torque_nm"] - rig.sim.patient_torque_nm) < 0.5
        row = svc.ring.latest()  # the telemetry record of the last tick
        assert row is not None
        assert row["interaction_kind"] == 3.0 and row["estimate_held"] == 1.0 and row["yielded"] == 0.0
        assert row["patient_torque_nm"] == pytest.approx(snap["patient_torque_nm"], abs=0.2)
        assert math.isnan(row["assist_level"])


@pytest.mark.slow
def test_yield_event_and_columns_in_the_session_file(tmp_path: Path) -> None:
    """The session file holds the interaction event (kind, angle, plain text) and the new columns."""
    from hil.service.telemetry.reader import read_session

    with bench.Rig(tmp_path, seed=0, patient={"strength": 0.0}, record=True) as rig:
        rig.passive_identification()
        rig.start(0.0, kind="passive")
        rig.sim.patient.set_injected_torque_nm(4.0)
        assert rig.until(lambda r: r.svc.interaction.yielded, 0.5)
        rig.tick(400)  # the spasm persists: classified
        rig.sim.patient.set_injected_torque_nm(0.0)
        rig.tick(100)
        rig.svc._drain_events()  # what the housekeeping thread does off the tick
        path = rig.svc.session_file
    assert path is not None
    s = read_session(path)
    evs = [e for e in s.events if e.get("kind") == "interaction"]
    assert len(evs) == 1 and evs[0]["event"] == "spasm", evs
    assert math.isfinite(evs[0]["angle_rad"]) and "elbow angle" in evs[0]["text"]
    start = [e for e in s.events if e.get("kind") == "exercise_start"]
    assert start[-1]["exercise_kind"] == "passive" and start[-1]["interaction_limit_nm"] == 3.5
    yielded = s.records["yielded"]
    assert yielded.max() == 1.0 and s.records["estimate_held"].max() == 1.0


@pytest.mark.slow
def test_an_extensor_spasm_lowers_the_yielding_arm_without_a_fault(tmp_path: Path) -> None:
    """A 4 Nm extensor spasm near horizontal (seed 2: rising, extensor): gravity and the spasm
    pull the arm down together; the yield lets it go down damped, within the limit + 1 Nm on the
    patient, no saturation FAULT, and the arm stops once the spasm ends."""
    r = bench.case_disturbance(tmp_path, 2, "spasm_step", True)
    assert r["spasm_sign"] < 0 and r["moving_up"], r
    assert r["detection_delay_s"] is not None and r["detection_delay_s"] <= 0.1, r
    assert r["max_torque_on_patient_nm"] <= r["limit_nm"] + 1.0, r
    assert r["state"] == "holding", r
    assert r["true_range_rad"][0] < 0.25, "the yield let the arm go down"
    assert r["max_speed_rad_s"] < 1.5 and r["speed_at_end_rad_s"] < 0.1, "no runaway"


def test_the_ideal_yield_to_a_held_8_nm_spasm_runs_out_of_range(tmp_path: Path) -> None:
    """The bound docs/interaction.md states: zero robot torque of its own leaves (1 - J_H/J_T) of
    the spasm on the forearm while it moves, then the arm meets the end stop fast and rests on
    it with the whole spasm; keeping 4.5 Nm would need far more travel than the range has."""
    r = bench.case_yield_bound(tmp_path, "spasm_ramp", -1.0, True)
    assert r["max_torque_on_patient_moving_nm"] <= r["inertia_bound_nm"] + 0.05, r
    assert r["end_stop"]["t_s"] is not None and r["end_stop"]["speed_rad_s"] > 3.0, r
    assert r["torque_on_patient_resting_on_stop_nm"] == pytest.approx(8.0, abs=0.05), r
    assert r["travel_needed_for_limit_plus_1_rad"] > 10.0 * r["range_available_rad"], r


@pytest.mark.slow
def test_the_patient_feels_the_programmed_resistance(tmp_path: Path) -> None:
    """resistive: the felt D and K (fitted on the true plant) are the programmed ones (D plus
    the robot's uncancelled friction); without resistance both are near 0."""
    r = bench.case_resistive(tmp_path, 0, 1.0, 2.0)
    assert r["state"] == "exercising" and r["yielded"] == 0, r
    assert r["felt_k_nm_per_rad"] == pytest.approx(2.0, rel=0.05), r
    assert r["felt_d_nms_per_rad"] == pytest.approx(1.0, abs=0.2), r
    none = bench.case_resistive(tmp_path, 0, 0.0, 0.0)
    assert abs(none["felt_k_nm_per_rad"]) < 0.1 and abs(none["felt_d_nms_per_rad"]) < 0.2, none
