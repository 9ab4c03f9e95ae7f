"""The holding brake: the simulated brake weak or failed (sim.faults.brake_holding_torque_nm,
0x5F00:0A), held closed by 0x60FE:01 bit 0, and the service's start-up brake test
(drivers/cia402/braketest.py) that refuses to enable on a brake that slips. Lockstep, in-process;
judged on the simulated arm's true motion (the plant, stepped in the drive's thread)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from canopen.sdo.exceptions import SdoAbortedError
from rigs import RESTING_SIM, run_ticks, service_config

from drivers.base import BusConfig
from drivers.sim.config import SimDriveConfig
from drivers.sim.drive import SimDrive
from hil.clinical import has_engineering_words, plain_reason
from hil.errors import ConfigError
from hil.service.hilservice import HilService, brake_test_plan
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

FITTED_NM = 5.2
PRIOR = {"g_h0_nm": 2.557}
"""The shipped configs' patient prior (the fault matrix's): 1.3 x (0.981 + 2.557) = 4.60 Nm, which
the 5.2 Nm brake holds; the rig's default prior (3.5 Nm) asks 5.83 Nm of it, more than it has."""


def _sim(**over: Any) -> SimDrive:
    data = {"lockstep": True, "holding_brake_torque_nm": FITTED_NM, **over}
    return SimDrive(BusConfig("virtual", "brake-unit"), SimDriveConfig.from_mapping(data))


def test_the_sim_brake_is_set_weak_or_failed_by_config_and_by_sdo() -> None:
    sim = _sim()
    assert sim._on_sdo_read(0x5F00, 10, None) == 5200 and sim.brake_grip_nm == FITTED_NM
    sim._write_fault_object(0x5F00, 10, 3000)  # weak
    assert sim.brake_grip_nm == pytest.approx(3.0) and sim._on_sdo_read(0x5F00, 10, None) == 3000
    sim._write_fault_object(0x5F00, 10, 0)  # failed
    assert sim.brake_grip_nm == 0.0
    with pytest.raises(SdoAbortedError):  # stronger than fitted: not a fault one can inject
        sim._write_fault_object(0x5F00, 10, 5201)
    sim._write_fault_object(0x5F00, 10, 5200)
    assert sim.brake_grip_nm == FITTED_NM
    assert _sim(faults={"brake_holding_torque_nm": 0.0}).brake_grip_nm == 0.0
    with pytest.raises(SdoAbortedError):  # no brake fitted
        _sim(holding_brake_torque_nm=None)._write_fault_object(0x5F00, 10, 0)
    with pytest.raises(ConfigError, match="brake_holding_torque_nm"):
        _sim(faults={"brake_holding_torque_nm": 6.0})
    with pytest.raises(ConfigError, match="brake_holding_torque_nm"):
        _sim(holding_brake_torque_nm=None, faults={"brake_holding_torque_nm": 1.0})


@pytest.mark.parametrize("grip_nm, holds", [(FITTED_NM, True), (0.5, False), (0.0, False)])
def test_a_weak_or_failed_brake_lets_the_arm_fall(grip_nm: float, holds: bool) -> None:
    sim = _sim(theta0_rad=0.3, patient=None, faults={"brake_holding_torque_nm": grip_nm})
    for _ in range(300):  # power stage off: the brake closed after its fall time
        sim._physics_step(0.0)
    moved = 0.3 - sim.plant.theta_rad
    assert (moved < 0.01) is holds, moved  # the robot's own 0.98 Nm of gravity at 0.3 rad


def _truth(sim: SimDrive) -> list[float]:
    """Every true angle the plant takes from now on (the physics' own step, wrapped)."""
    seen: list[float] = []
    step = sim._physics_step

    def rec(now: float) -> None:
        step(now)
        seen.append(sim.plant.theta_rad)

    sim._physics_step = rec  # type: ignore[method-assign]
    return seen


def _service(sim_factory, channel: str, tmp_path: Path, grip_nm: float | None, **safety: Any):
    sim_over: dict[str, Any] = {**RESTING_SIM, "holding_brake_torque_nm": FITTED_NM}
    if grip_nm is not None:
        sim_over["faults"] = {"brake_holding_torque_nm": grip_nm}
    h = sim_factory("virtual", channel, **sim_over)
    truth = _truth(h.drive)
    cfg = service_config(
        channel, tmp_path, record=False, safety={"holding_brake": True, **safety}, estimators=PRIOR
    )
    svc = HilService(cfg, install_signal_handlers=False)
    svc.open()
    svc.sup.reset(0.0)
    svc.loop.start()
    return svc, h.drive, truth


def test_the_brake_test_holds_1_3_times_the_heaviest_gravity_torque(tmp_path: Path) -> None:
    cfg = service_config("x", tmp_path, record=False, safety={"holding_brake": True})
    plan = brake_test_plan(cfg)
    heaviest = cfg.robot.g_r_nm + cfg.estimators.g_h0_nm
    assert plan.hold_nm == pytest.approx(1.3 * heaviest) and plan.duration_s == 0.5
    assert plan.max_motion_rad == 0.005
    cfg = service_config(
        "x", tmp_path, record=False, safety={"holding_brake": True, "brake_test_patient_g_nm": 3.6}
    )
    assert brake_test_plan(cfg).hold_nm == pytest.approx(1.3 * (cfg.robot.g_r_nm + 3.6))
    assert brake_test_plan(service_config("x", tmp_path, record=False)) is None  # no brake declared
    off = service_config("x", tmp_path, record=False, safety={"holding_brake": True, "brake_test": False})
    assert brake_test_plan(off) is None


def test_a_brake_too_weak_for_the_expected_patient_is_refused(sim_factory, virtual_channel, tmp_path) -> None:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, holding_brake_torque_nm=FITTED_NM)
    cfg = service_config(virtual_channel, tmp_path, record=False, safety={"holding_brake": True})
    svc = HilService(cfg, install_signal_handlers=False)
    svc.open()
    try:  # the default prior 3.5 Nm: 5.83 Nm asked of a sound 5.2 Nm brake
        res = svc.drive.brake_test  # type: ignore[union-attr]
        assert res is not None and res.passed is False and res.hold_nm > FITTED_NM
        assert svc.sup.reference_refusal() is Reason.REFUSED_BRAKE_TEST
        assert h.drive.cia402_state.name != "OPERATION_ENABLED"
    finally:
        svc.close()


def test_a_sound_brake_passes_and_the_exercise_starts(sim_factory, virtual_channel, tmp_path) -> None:
    svc, sim, truth = _service(sim_factory, virtual_channel, tmp_path, None)
    try:
        res = svc.drive.brake_test  # type: ignore[union-attr]
        assert res is not None and res.passed is True, svc.drive.brake_test_text  # type: ignore[union-attr]
        assert res.motion_rad < 0.005 and res.hold_nm > 4.0
        assert max(truth) - min(truth) < 0.005, (min(truth), max(truth))  # the true arm, homing included
        run_ticks(svc, 400)
        assert svc.sup.state in (S.ENABLING, S.HOLDING, S.EXERCISING), svc.sup.reason_text()
        assert "brake test passed" in svc.reference_status()
    finally:
        svc.close()


@pytest.mark.parametrize("grip_nm", [3.0, 0.0], ids=["weak", "failed"])
def test_a_weak_or_failed_brake_is_refused_at_enable(sim_factory, virtual_channel, tmp_path, grip_nm) -> None:
    svc, sim, truth = _service(sim_factory, virtual_channel, tmp_path, grip_nm)
    try:
        res = svc.drive.brake_test  # type: ignore[union-attr]
        assert res is not None and res.passed is False, svc.drive.brake_test_text  # type: ignore[union-attr]
        assert res.motion_rad > 0.005
        start = -0.7
        print("true arm", min(truth) - start, max(truth) - start, res.motion_rad)
        assert max(abs(t - start) for t in truth) < 0.03, max(truth)  # the true arm: a few mrad
        run_ticks(svc, 200)
        assert svc.sup.state is S.IDLE and not any(
            st for st in [sim.cia402_state.name == "OPERATION_ENABLED"]
        )
        assert svc.sup.reference_refusal() is Reason.REFUSED_BRAKE_TEST
        ok, why, _ = svc.execute("start_exercise")
        assert not ok and "failed its start-up test" in why and "(limit 0.0050 rad)" in why, why
        assert f"moved {res.motion_rad:.4f} rad" in why
        plain = plain_reason(why)
        assert "brake" in plain and not has_engineering_words(plain), plain
        assert "autostart refused" in svc.last_error and "brake" in svc.last_error
    finally:
        svc.close()


def test_no_brake_declared_no_test_and_it_says_so(sim_factory, virtual_channel, tmp_path) -> None:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM)
    cfg = service_config(virtual_channel, tmp_path, record=False)
    svc = HilService(cfg, install_signal_handlers=False)
    svc.open()
    try:
        assert svc.drive.brake_test is None and not svc.drive.brake_untested  # type: ignore[union-attr]
        assert "no brake test" in svc.drive.brake_test_text  # type: ignore[union-attr]
        assert svc.sup.reference_refusal() is None
        assert h.drive.faults.brake_grip_nm is None
    finally:
        svc.close()


def test_judge_brake_fails_an_enable_a_motion_or_a_verdict_it_should_not() -> None:
    """The brake rows' own criteria on hand-made traces (tools/fault_matrix.py runs the rows)."""
    from types import SimpleNamespace

    from hil.commissioning import faultmatrix as fm

    row = fm.ROW_BY_KEY["brake_weak"]
    refused = "autostart refused: refused: the holding brake failed its start-up test: ..."

    def judged(
        theta: list[float], enabled: list[bool], passed: bool | None, notes: str = refused
    ) -> list[str]:
        rec = SimpleNamespace(theta=theta, enabled=enabled)
        tr = fm.Trace(rec, inject_i=2, end_i=len(theta))  # type: ignore[arg-type]
        res = fm.RowResult(
            row.key, row.fault, row.mode, list(row.hazards), 0.0, 0.0, 0.1, 1.26, 0.0, 0.0, 0.0, 6.5
        )
        res.notes = notes
        return fm.judge_brake(row, tr, res, SimpleNamespace(passed=passed, text="brake test FAILED")).failures

    rest = [-0.7] * 10
    assert judged(rest, [False] * 10, False) == []
    assert any("enabled" in f for f in judged(rest, [False] * 5 + [True] * 5, False))
    assert any("moved" in f for f in judged([-0.7] * 5 + [-0.685] * 5, [False] * 10, False))
    assert any("verdict" in f for f in judged(rest, [False] * 10, True))
    assert any("not refused" in f for f in judged(rest, [False] * 10, False, notes="idle"))
    assert fm.BRAKE_TRUE_MOTION_LIMIT_RAD == 2 * 0.005
