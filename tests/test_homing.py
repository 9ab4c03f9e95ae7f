"""The position reference and the drive's reboot (issue 23): the simulated drive's incremental
encoder and CiA 402 homing (mode 6), the driver's homing at start-up and its read-back of every
set-up object, and the service's refusal to enable an unreferenced or unverified drive. Judged
on the simulated arm's true angle (the plant), never on what the service believed.

All in-process, lockstep, on a ``virtual`` bus (tests/rigs.py).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import can
import pytest
from rigs import RESTING_SIM, open_and_start, run_ticks, service_config

from drivers.base import BusConfig
from drivers.cia402 import codec
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from drivers.cia402.statemachine import Cia402State
from drivers.sim import od as sim_od
from hil.errors import InitializationError
from hil.service.hilservice import HilService
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

HOMING = {"homing_at_startup": True, "home_position_rad": -0.7}
ROM_MIN, ROM_MAX, ROM_SLACK = -0.7, 1.3, 0.05


def _driver(channel: str, **cfg: Any) -> Cia402Drive:
    return Cia402Drive(BusConfig("virtual", channel), Cia402Config(**cfg), lockstep=True)


def _first_position_rad(drv: Cia402Drive) -> float:
    for _ in range(50):
        drv.send_sync()
        st = drv.poll(1.0)
        if st.sample_index:
            return st.position_rad
    raise AssertionError("no sample")


# ---------------------------------------------------------------------------------------------
# the simulated drive
# ---------------------------------------------------------------------------------------------
def test_sim_counts_from_its_power_up_origin_and_a_reboot_loses_it(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=0.5)
    d = h.drive
    assert d.reported_angle_rad == pytest.approx(-1.2) and not d.position_referenced
    d.plant.theta_rad = -0.3  # the arm moved while the drive was powered
    bus = can.Bus(interface="virtual", channel=virtual_channel)
    try:
        bus.send(
            can.Message(
                arbitration_id=0, data=codec.encode_nmt(codec.NmtCommand.RESET_NODE, 1), is_extended_id=False
            )
        )
        m = bus.recv(1.0)
        while m is not None and m.arbitration_id != 0x701:
            m = bus.recv(1.0)
        assert m is not None and m.data[0] == 0x00  # the boot-up message
    finally:
        bus.shutdown()
    assert d.reported_angle_rad == pytest.approx(0.0)  # the counter restarted where the arm is
    assert not d.position_referenced


def test_sim_absolute_encoder_reports_the_true_angle(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, absolute_encoder=True)
    assert h.drive.position_referenced and h.drive.reported_angle_rad == pytest.approx(-0.7)


def test_sim_refuses_a_homing_method_it_does_not_model(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM)
    with pytest.raises(Exception, match="0x06090030|Invalid value"):
        h.sdo_download(0x6098, 0, struct.pack("<b", 17))
    h.sdo_download(0x6098, 0, struct.pack("<b", -4))


# ---------------------------------------------------------------------------------------------
# the driver
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset_rad", [-0.5, 0.5, 0.7])
def test_driver_homes_at_startup_onto_the_end_stop(sim_factory, virtual_channel, offset_rad):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=offset_rad)
    drv = _driver(virtual_channel, **HOMING)
    drv.open()
    try:
        assert drv.position_referenced and drv.setup_verified
        assert h.drive.position_referenced and h.drive.mode_display == 10
        assert abs(_first_position_rad(drv) - h.drive.plant.theta_rad) < 2e-3  # the TRUE angle
        assert drv.identity["objects_read_back"] > 20
    finally:
        drv.shutdown()


def test_reference_survives_a_service_restart_and_is_lost_on_reboot(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=0.5)
    first = _driver(virtual_channel, **HOMING)
    first.open()
    first.shutdown()
    again = _driver(virtual_channel)  # no homing at start-up: it reads the drive's bit 12
    again.open()
    try:
        assert again.position_referenced, again.reference_text
        assert "homing attained" in again.reference_text
        assert abs(_first_position_rad(again) - h.drive.plant.theta_rad) < 2e-3
        again._send_raw(0, codec.encode_nmt(codec.NmtCommand.RESET_NODE, 1))
        for _ in range(20):
            again.send_sync()
            try:
                again.poll(0.05)
            except Exception:  # noqa: BLE001 - no TPDO from a rebooted (pre-operational) drive
                pass
            if again.reinit_required:
                break
        assert again.reinit_required and not again.setup_verified and not again.position_referenced
        assert "lost" in again.reference_text and "boot-up" in again.reference_text
        again.reinitialise()  # no homing configured: verified, but still not referenced
        assert again.setup_verified and not again.position_referenced
    finally:
        again.shutdown()


def test_not_homed_without_homing_at_startup(sim_factory, virtual_channel):
    sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=0.5)
    drv = _driver(virtual_channel)
    drv.open()
    try:
        assert not drv.position_referenced and "not homed" in drv.reference_text
    finally:
        drv.shutdown()


def test_a_value_the_drive_does_not_keep_is_refused_at_read_back(sim_factory, virtual_channel, monkeypatch):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, absolute_encoder=True)
    d = h.drive

    def clamps(drive: Any, index: int, sub: int, value: int) -> None:  # a firmware that keeps 2
        drive._after_store(lambda: drive._store(0x605A, 0, 2))

    monkeypatch.setitem(sim_od.SDO_WRITE_HANDLERS, 0x605A, clamps)
    drv = _driver(virtual_channel, reference="absolute")
    with pytest.raises(InitializationError) as err:
        drv.open()
    text = str(err.value)
    assert "0x605A:00" in text and "wrote 6" in text and "has 2" in text and "drive.quick_stop_option" in text
    assert d.cia402_state is not Cia402State.OPERATION_ENABLED


# ---------------------------------------------------------------------------------------------
# the service, judged on the true arm
# ---------------------------------------------------------------------------------------------
def _service(channel: str, tmp_path: Path, lockstep_timeout_s: float = 0.05, **drive: Any) -> HilService:
    cfg = service_config(
        channel,
        tmp_path,
        record=False,
        drive=drive,
        service={"lockstep_timeout_s": lockstep_timeout_s},
        exercise={"repetitions": 2},
    )
    return HilService(cfg, install_signal_handlers=False)


@pytest.mark.parametrize("offset_rad", [-0.5, 0.5, 0.7])
def test_service_never_enables_an_unhomed_drive(sim_factory, virtual_channel, tmp_path, offset_rad):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=offset_rad)
    svc = _service(virtual_channel, tmp_path, lockstep_timeout_s=1.0, homing_at_startup=False)
    try:
        open_and_start(svc)
        for _ in range(300):
            run_ticks(svc, 1)
            assert h.drive.cia402_state is not Cia402State.OPERATION_ENABLED
        assert svc.sup.state is S.IDLE
        assert svc.sup.request_start(svc.t_s) is Reason.REFUSED_NOT_REFERENCED
        ok, why, _ = svc.execute("start_exercise")
        assert not ok and "not referenced" in why and "not homed" in why
        ready = svc.snapshot()["readiness"]  # what the clinician's dashboard is told
        assert ready["refusal"] == "REFUSED_NOT_REFERENCED" and not ready["position_referenced"]
        assert "not homed" in ready["text"]
        assert abs(h.drive.plant.theta_rad - (-0.7)) < 1e-3  # the true arm never moved
    finally:
        svc.close()


@pytest.mark.parametrize("offset_rad", [-0.5, 0.5, 0.7])
def test_service_homed_keeps_the_true_arm_in_its_range(sim_factory, virtual_channel, tmp_path, offset_rad):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=offset_rad)
    # lockstep: the drive's thread may be starved by a parallel test worker; 50 ms is no bound here
    svc = _service(virtual_channel, tmp_path, lockstep_timeout_s=1.0)
    lo, hi = math.inf, -math.inf
    try:
        open_and_start(svc)
        for _ in range(5000):
            run_ticks(svc, 1)
            th = h.drive.plant.theta_rad
            lo, hi = min(lo, th), max(hi, th)
        assert svc.sup.state in (S.EXERCISING, S.HOLDING), svc.sup.reason_text()
        assert hi > 0.6  # it did exercise (centre 0.3, amplitude 0.4)
        assert lo >= ROM_MIN - ROM_SLACK and hi <= ROM_MAX + ROM_SLACK
    finally:
        svc.close()


def test_reboot_mid_exercise_nothing_enables_before_the_read_back(sim_factory, virtual_channel, tmp_path):
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=0.5)
    d = h.drive
    svc = _service(virtual_channel, tmp_path)
    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
        assert svc.sup.state is S.EXERCISING
        svc.drive._send_raw(0, codec.encode_nmt(codec.NmtCommand.RESET_NODE, 1))
        enabled_unconfigured = 0
        for _ in range(400):
            run_ticks(svc, 1)
            if d.cia402_state is Cia402State.OPERATION_ENABLED and not d._consumers:
                enabled_unconfigured += 1
        assert svc.sup.state is S.FAULT and svc.drive.reinit_required
        assert svc.sup.reference_refusal() is Reason.REFUSED_NOT_VERIFIED
        ok, why, _ = svc.execute("ack_fault")
        assert ok, why
        for _ in range(600):
            run_ticks(svc, 1)
            if d.cia402_state is Cia402State.OPERATION_ENABLED and not d._consumers:
                enabled_unconfigured += 1
        assert enabled_unconfigured == 0  # never enabled with the drive's defaults (no heartbeat watch)
        assert svc.drive.setup_verified and svc.drive.position_referenced and not svc.drive.reinit_required
        assert d._consumers and d.position_referenced  # 0x1016 written again, homed again
        assert svc.sup.state is S.IDLE, svc.sup.reason_text()
        assert abs(svc.theta_rad - d.plant.theta_rad) < 5e-3  # the service's angle is the true one again
    finally:
        svc.close()


@pytest.mark.realtime  # the drive's heartbeat consumer runs on the wall clock
def test_a_service_killed_after_the_recovery_still_gets_the_drive_s_quick_stop(
    sim_factory, virtual_channel, tmp_path
):
    """After a reboot and the re-initialisation, the drive's heartbeat consumer (0x1016) and its
    reaction (0x6007) are the configured ones again: a service that dies mid-exercise after the
    recovery (no more SYNC, RPDO or heartbeat) is met by the drive's own quick stop within its
    heartbeat timeout, as before the reboot."""
    import time

    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, encoder_offset_rad=0.5)
    d = h.drive
    svc = _service(virtual_channel, tmp_path, lockstep_timeout_s=1.0)
    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
        assert svc.sup.state is S.EXERCISING
        svc.drive._send_raw(0, codec.encode_nmt(codec.NmtCommand.RESET_NODE, 1))
        run_ticks(svc, 400)
        ok, why, _ = svc.execute("ack_fault")
        assert ok, why
        run_ticks(svc, 600)
        assert svc.sup.state is S.IDLE and svc.drive.setup_verified, svc.sup.reason_text()
        ok, why, _ = svc.execute("start_exercise")
        assert ok, why
        for _ in range(3000):
            run_ticks(svc, 1)
            if svc.sup.state is S.EXERCISING and svc.t_s > 0:
                break
        run_ticks(svc, 300)
        assert svc.sup.state is S.EXERCISING and d.cia402_state is Cia402State.OPERATION_ENABLED
        assert not d._hb_lost and d._consumers  # 0x1016 written again by the re-initialisation
        timeout_s = max(d._consumers.values())
        died = time.monotonic()  # the service is dead from here: nothing ticks any more
        while time.monotonic() - died < timeout_s + 2.0:
            if d._hb_lost and d.cia402_state is not Cia402State.OPERATION_ENABLED:
                break
            time.sleep(0.005)
        reacted_s = time.monotonic() - died
        print(f"the drive reacted {reacted_s:.3f} s after the service died (heartbeat timeout {timeout_s} s)")
        assert d._hb_lost, "the drive never noticed the dead master"
        assert d.cia402_state is not Cia402State.OPERATION_ENABLED, d.cia402_state
        assert reacted_s <= timeout_s + 0.5, (reacted_s, timeout_s)
    finally:
        svc.close()
