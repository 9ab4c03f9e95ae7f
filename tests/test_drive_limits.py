"""The drive's own limits (issue 23): software position limits 0x607D, max speed 0x6080 / 0x607F
and the following-error window 0x6065, written at start-up from the config's range of motion and
speed, read back, and the simulated drive's software position limit stopping the arm when the
host commands past it (EMCY 0x8A82), judged on the simulated arm's true angle."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from rigs import RESTING_SIM, open_and_start, run_ticks, service_config

from drivers.base import BusConfig, DrivePhase
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from drivers.cia402.statemachine import Cia402State
from hil.errors import ConfigError
from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S


def test_config_refuses_half_or_reversed_position_limits() -> None:
    with pytest.raises(ConfigError, match="position_limit_min_rad"):
        Cia402Config(position_limit_min_rad=-0.5)
    with pytest.raises(ConfigError, match="wrong way round"):
        Cia402Config(position_limit_min_rad=0.5, position_limit_max_rad=-0.5)


def test_driver_writes_and_reads_back_the_limits(sim_factory, virtual_channel) -> None:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, absolute_encoder=True)
    drv = Cia402Drive(
        BusConfig("virtual", virtual_channel), Cia402Config(reference="absolute"), lockstep=True
    )
    drv.set_motion_limits_from_safety(-0.7, 1.3, 0.15, 4.0)
    drv.open()
    try:
        scale = drv.scale
        assert scale is not None
        d = h.drive
        assert d._od_int(0x607D, 1) == scale.rad_to_counts(-0.775)
        assert d._od_int(0x607D, 2) == scale.rad_to_counts(1.375)
        assert d._od_int(0x6080, 0) == d._od_int(0x607F, 0) == scale.rad_s_to_velocity(4.0)
        assert d._od_int(0x6065, 0) == scale.rad_to_counts(0.15)
        assert drv.identity["motion_limits"]["position_max_rad"] == pytest.approx(1.375)
    finally:
        drv.shutdown()


def test_sim_software_position_limit_faults_in_cst(sim_factory, virtual_channel) -> None:
    """The host pushes the arm up with a constant torque: the drive's own limit stops it."""
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM, absolute_encoder=True)
    drv = Cia402Drive(
        BusConfig("virtual", virtual_channel),
        Cia402Config(reference="absolute", position_limit_min_rad=-0.8, position_limit_max_rad=0.5),
        lockstep=True,
    )
    drv.open()
    theta_max = -math.inf
    try:
        drv.request_enable()
        for _ in range(3000):
            drv.write(6.0, 0.0)  # far more than gravity: the arm accelerates upwards
            drv.send_sync()
            st = drv.poll(1.0)
            theta_max = max(theta_max, h.drive.plant.theta_rad)
            if st.phase is DrivePhase.FAULT and h.drive.cia402_state is Cia402State.FAULT:
                break
        assert st.fault_code == 0x8A82 and "software position limit" in st.fault_text
        assert theta_max < 0.5 + 0.25, theta_max  # stopped by the drive's fault reaction
    finally:
        drv.shutdown()


def _push_up(svc: HilService, extra_nm: float) -> None:
    """A host failure its own checks miss: every command is ``extra_nm`` upwards, whatever the
    PID says (the test widens the supervisor's watchdogs: the drive's limit is the only channel)."""
    drive = svc.drive
    assert drive is not None
    inner = drive.write

    def write(torque_nm: float, offset_nm: float) -> None:  # the arm's gravity (3.655 Nm) + extra_nm
        inner(extra_nm + 3.655 * math.cos(svc.theta_rad), 0.0)

    drive.write = write  # type: ignore[method-assign]


def test_service_writes_the_drive_limits_from_its_rom(sim_factory, virtual_channel, tmp_path: Path) -> None:
    h = sim_factory("virtual", virtual_channel, **RESTING_SIM)
    blind = {"rom_margin_rad": 0.3, "max_tracking_error_rad": 2.0, "saturation_fault_s": 10.0}
    cfg = service_config(virtual_channel, tmp_path, record=False, safety=blind)
    svc = HilService(cfg, install_signal_handlers=False)
    theta_max = -math.inf
    try:
        open_and_start(svc)
        scale = svc.drive.scale  # type: ignore[union-attr]
        assert h.drive._od_int(0x607D, 2) == scale.rad_to_counts(1.3 + 0.15)
        run_ticks(svc, 2500)
        assert svc.sup.state is S.EXERCISING
        _push_up(svc, 1.0)
        for _ in range(1500):
            run_ticks(svc, 1)
            theta_max = max(theta_max, h.drive.plant.theta_rad)
        st: Any = svc.drive.state  # type: ignore[union-attr]
        assert st.fault_code == 0x8A82, st.fault_text
        assert h.drive.cia402_state is Cia402State.FAULT  # the drive's own fault reaction ran
        assert 1.45 < theta_max < 1.45 + 0.1, theta_max  # the drive's limit, not the end stop (1.6)
    finally:
        svc.close()
