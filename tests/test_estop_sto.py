"""The hardware e-stop as the drive's safe torque off (issue 23): category 0 (STO at once) and
category 1 (the drive's quick stop, then STO) on the simulated drive, its STO input states and
e-stop contact, and the service refusing to enable while it is pressed. Lockstep, in-process,
judged on the simulated arm's true motion."""

from __future__ import annotations

import math
from pathlib import Path

from rigs import RESTING_SIM, open_and_start, run_ticks, service_config

from drivers.cia402.statemachine import Cia402State
from hil.service.hilservice import HilService
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

BRAKE = {"holding_brake_torque_nm": 5.2}


def _exercising(sim_factory, virtual_channel: str, tmp_path: Path) -> tuple[HilService, object]:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, **BRAKE)
    # the shipped configs' patient prior: the start-up brake test asks 1.3 x (0.98 + 2.56) = 4.6 Nm
    # of the 5.2 Nm brake (the rig's default prior, 3.5 Nm, would ask more than it has)
    cfg = service_config(
        virtual_channel, tmp_path, record=False, safety={"holding_brake": True}, estimators={"g_h0_nm": 2.557}
    )
    svc = HilService(cfg, install_signal_handlers=False)
    open_and_start(svc)
    run_ticks(svc, 2600)
    assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
    return svc, h.drive


def _descending(svc: HilService, sim: object) -> None:
    for _ in range(3000):
        run_ticks(svc, 1)
        if sim.plant.dtheta_rad_s < -1.0:  # type: ignore[attr-defined]
            return
    raise AssertionError("never descending")


def test_category_0_while_descending_is_held_by_the_brake_and_refuses_enable(
    sim_factory, virtual_channel, tmp_path
):
    svc, sim = _exercising(sim_factory, virtual_channel, tmp_path)
    try:
        _descending(svc, sim)
        theta0 = sim.plant.theta_rad  # type: ignore[attr-defined]
        sim.press_estop(0)  # type: ignore[attr-defined]
        assert sim.cia402_state is Cia402State.FAULT  # type: ignore[attr-defined]
        low = theta0
        for _ in range(600):
            run_ticks(svc, 1)
            low = min(low, sim.plant.theta_rad)  # type: ignore[attr-defined]
        assert theta0 - low <= 0.05, theta0 - low  # the brake grips within its fall time
        assert svc.sup.state is S.FAULT and svc.drive.sto_active  # type: ignore[union-attr]
        assert "STO" in svc.drive.state.fault_text  # type: ignore[union-attr]
        assert sim._sto_input_states() == 0 and sim._digital_inputs() & (1 << 16)  # type: ignore[attr-defined]
        svc.execute("ack_fault")
        run_ticks(svc, 100)
        assert sim.cia402_state is Cia402State.FAULT  # type: ignore[attr-defined]  # reset refused
        assert svc.sup.reference_refusal() is Reason.REFUSED_STO
        ok, why, _ = svc.execute("start_exercise")
        assert not ok and ("e-stop" in why or "latched" in why), why
        sim.release_estop()  # type: ignore[attr-defined]
        if svc.sup.state in (S.FAULT, S.ESTOP):
            svc.execute("ack_fault")
        run_ticks(svc, 100)
        ok, why, _ = svc.execute("start_exercise")
        if not ok:  # the drive still latched its STO fault: this refusal resets it
            assert "release it, then start again" in why, why
            run_ticks(svc, 100)
            ok, why, _ = svc.execute("start_exercise")
        assert ok, why
        run_ticks(svc, 300)
        assert not svc.drive.sto_active  # type: ignore[union-attr]
        assert svc.sup.state in (S.HOLDING, S.EXERCISING), svc.sup.reason_text()
    finally:
        svc.close()


def test_category_1_quick_stops_then_removes_torque(sim_factory, virtual_channel, tmp_path):
    svc, sim = _exercising(sim_factory, virtual_channel, tmp_path)
    try:
        _descending(svc, sim)
        sim.press_estop(1, delay_s=0.3)  # type: ignore[attr-defined]
        assert sim.cia402_state is Cia402State.QUICK_STOP_ACTIVE  # type: ignore[attr-defined]
        states = []
        for _ in range(600):
            run_ticks(svc, 1)
            states.append(sim.cia402_state)  # type: ignore[attr-defined]
        first_fault = states.index(Cia402State.FAULT)
        assert 250 <= first_fault <= 350, first_fault  # STO 0.3 s after the press
        assert abs(sim.plant.dtheta_rad_s) < 0.01  # type: ignore[attr-defined]
        assert svc.drive.sto_active  # type: ignore[union-attr]
    finally:
        svc.close()


def test_sto_at_start_up_is_read_and_refuses(sim_factory, virtual_channel, tmp_path):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM)
    h.drive.press_estop(0)
    cfg = service_config(virtual_channel, tmp_path, record=False)
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        assert svc.drive.sto_active  # type: ignore[union-attr]
        assert svc.drive.identity["sto_input_states"] == 0  # type: ignore[union-attr]
        run_ticks(svc, 300)
        assert h.drive.cia402_state is not Cia402State.OPERATION_ENABLED
        assert math.isclose(h.drive.plant.theta_rad, -0.7, abs_tol=1e-3)
        assert "e-stop is pressed" in svc.drive.reference_text  # type: ignore[union-attr]  # not homed
        ok, why, _ = svc.execute("ack_fault")  # pressed: the drive refuses the fault reset
        run_ticks(svc, 100)
        assert svc.drive.sto_active and h.drive.cia402_state is Cia402State.FAULT  # type: ignore[union-attr]
        h.drive.release_estop()
        if svc.sup.state in (S.FAULT, S.ESTOP):
            svc.execute("ack_fault")
        else:  # idle: the refused start resets the drive's STO fault
            ok, why, _ = svc.execute("start_exercise")
            assert not ok and "release it, then start again" in why, why
        run_ticks(svc, 100)
        assert not svc.drive.sto_active  # type: ignore[union-attr]
        ok, why, _ = svc.execute("start_exercise")
        assert not ok and "not referenced" in why, why  # homing was impossible: restart to home
        assert h.drive.cia402_state is not Cia402State.OPERATION_ENABLED
    finally:
        svc.close()


def test_category_0_without_a_brake_is_refused_at_enable(sim_factory, virtual_channel, tmp_path):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM)
    cfg = service_config(
        virtual_channel, tmp_path, record=False, drive={"estop_category": 0}, safety={"holding_brake": False}
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 300)
        assert svc.sup.state is S.IDLE
        assert svc.sup.request_start(svc.t_s) is Reason.REFUSED_STO_NO_BRAKE
        assert h.drive.cia402_state is not Cia402State.OPERATION_ENABLED
    finally:
        svc.close()
