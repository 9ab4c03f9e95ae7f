"""One driver-contract suite, run against the simulated drive on every transport and against a
real drive when ``REHAB_HIL_REAL_DRIVE=<socketcan channel>:<node id>`` (e.g. ``can0:1``) names one
(a drive of another vendor: ``REHAB_HIL_REAL_PROFILE=generic`` and ``REHAB_HIL_REAL_DCF=its.eds``).

Two drive profiles (``drivers/cia402/profiles.py``): the simulated EPOS4 (maxon's DCF), and the
simulated generic CiA 402 drive serving ``drivers/data/generic-cia402-cst.eds`` (current 0x6078,
0x6076 in mNm, velocity in increments/s, no 0x30D1), each on every transport.

Transports: ``virtual`` (sim in-process), ``udp_multicast`` (sim in another process),
``socketcan`` vcan0 (sim in another process; marked ``socketcan``: CI runs it inside UML with
``tools/uml-vcan.sh -- python -m pytest -m socketcan``), ``real``. All in lockstep at 1 kHz
except ``real`` (the real drive has its own clock; the loop then polls each SYNC's TPDOs with a
timeout). Tests that need the simulator's fault injection (objects 0x5F00..) skip on ``real``.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path

import can
import pytest

from drivers.base import BusConfig, DrivePhase
from drivers.cia402.codec import decode_emcy
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from drivers.cia402.statemachine import Cia402State, decode_statusword
from hil.errors import HilTimeoutError

DATA = Path(__file__).resolve().parent / "data"
CONFIG = DATA / "sim_inertia.yaml"
GENERIC_CONFIG = DATA / "sim_generic_inertia.yaml"
J_TOTAL = 0.1325  # sim_inertia.yaml: J_R + J_H, no gravity, no friction
REAL = os.environ.get("REHAB_HIL_REAL_DRIVE", "")
PERIOD_S = 0.001
# the driver's view of each simulated profile (what a lab's drive: section would say)
PROFILE_DRIVE = {
    "epos4": {},
    "generic": {"profile": "generic", "velocity_unit": "increments_per_s"},
}
SIM_CONFIG = {"epos4": CONFIG, "generic": GENERIC_CONFIG}

TRANSPORTS = [
    pytest.param(("virtual", "epos4"), id="virtual"),
    pytest.param(("udp_multicast", "epos4"), id="udp_multicast", marks=pytest.mark.multiprocess),
    pytest.param(
        ("socketcan", "epos4"), id="socketcan", marks=[pytest.mark.socketcan, pytest.mark.multiprocess]
    ),
    pytest.param(("virtual", "generic"), id="virtual-generic"),
    pytest.param(("udp_multicast", "generic"), id="udp_multicast-generic", marks=pytest.mark.multiprocess),
    pytest.param(
        ("socketcan", "generic"),
        id="socketcan-generic",
        marks=[pytest.mark.socketcan, pytest.mark.multiprocess],
    ),
    pytest.param(
        ("real", os.environ.get("REHAB_HIL_REAL_PROFILE", "epos4")),
        id="real",
        marks=[
            pytest.mark.socketcan,
            pytest.mark.skipif(
                not REAL,
                reason="no real drive: set REHAB_HIL_REAL_DRIVE=can0:1 to run the contract against one",
            ),
        ],
    ),
]


class Target:
    def __init__(self, kind: str, bus: BusConfig, node_id: int, sim=None, profile: str = "epos4") -> None:
        self.kind, self.bus, self.node_id, self.sim, self.profile = kind, bus, node_id, sim, profile

    def drive_config(self, **kw) -> Cia402Config:
        extra = dict(PROFILE_DRIVE.get(self.profile, {"profile": self.profile}))
        if self.kind == "real" and os.environ.get("REHAB_HIL_REAL_DCF"):
            extra["dcf_path"] = os.environ["REHAB_HIL_REAL_DCF"]
        return Cia402Config(node_id=self.node_id, **extra, **kw)

    @property
    def is_sim(self) -> bool:
        return self.sim is not None


@pytest.fixture(params=TRANSPORTS)
def target(request, sim_factory, virtual_channel, mcast_group):
    kind, profile = request.param
    config = SIM_CONFIG.get(profile, CONFIG)
    if kind == "virtual":
        sim = sim_factory("virtual", virtual_channel, config=config)
    elif kind == "udp_multicast":
        sim = sim_factory("udp_multicast", mcast_group, config=config)
    elif kind == "socketcan":
        channel = request.getfixturevalue("require_socketcan")
        sim = sim_factory("socketcan", channel, config=config)
    else:
        channel, _, node = REAL.partition(":")
        return Target("real", BusConfig("socketcan", channel), int(node or 1), profile=profile)
    return Target(kind, sim.bus_config, sim.node_id, sim, profile=profile)


@pytest.fixture
def drive(target):
    # The drive's consumer heartbeat runs on the wall clock, while in lockstep the master sends
    # its heartbeat every N *cycles*: a loaded shared VM that stalls either process for a few
    # hundred ms would trip it mid-test. 1 s for the simulated drives, 0.3 s for a real one (the
    # EPOS4 profile uses 0.1 s). The heartbeat-loss test bounds the reaction by this timeout.
    hb_s = 0.3 if target.kind == "real" else 1.0
    drv = Cia402Drive(
        target.bus,
        target.drive_config(drive_heartbeat_timeout_s=hb_s),
        period_s=PERIOD_S,
        lockstep=target.is_sim,
    )
    drv.open()
    yield drv
    drv.shutdown()


def cycle(drv: Cia402Drive, n: int, torque_nm: float = 0.0, offset_nm: float = 0.0, timeout_s: float = 0.5):
    """n lockstep cycles: SYNC, wait for its TPDOs, command."""
    st = drv.state
    for _ in range(n):
        drv.send_sync()
        st = drv.poll(timeout_s)
        drv.write(torque_nm, offset_nm)
    return st


def enable(drv: Cia402Drive) -> None:
    drv.request_enable()
    for _ in range(100):
        if cycle(drv, 1).phase is DrivePhase.ENABLED:
            return
    raise AssertionError(f"not enabled: {drv.state}")


def needs_sim(target: Target) -> None:
    if not target.is_sim:
        pytest.skip("needs the simulator's fault injection (objects 0x5F00..)")


def listen(bus_cfg: BusConfig) -> can.BusABC:
    return can.Bus(interface=bus_cfg.interface, channel=bus_cfg.channel, receive_own_messages=False)


class TestDriveContract:
    def test_startup_to_operation_enabled_in_cst(self, drive, target):
        enable(drive)
        st = drive.state
        assert decode_statusword(st.statusword) is Cia402State.OPERATION_ENABLED
        assert st.statusword & 0x1000  # CST: the drive follows the command value (mode 10)
        assert drive.identity["profile"] == target.profile
        if target.is_sim and target.profile == "generic":  # what the second dictionary offers
            assert drive.identity["current_feedback"] == "0x6078:00 per-mille of 0x6075"
            assert drive.identity["tpdo2"] == "PdoLayout(0x606C:00/i32, 0x6078:00/i16)"
            assert (
                drive.identity["main_sensor_resolution"] == 4096
                and drive.identity["rated_current_ma"] == 3000
            )

    def test_current_is_measured_in_amperes(self, drive, target):
        """The current feedback (0x30D1:02 mA, or 0x6078 per-mille of 0x6075) decodes to amperes."""
        enable(drive)
        tau = 1.0 if target.is_sim else float(os.environ.get("REHAB_HIL_REAL_TORQUE_NM", "0.2"))
        st = cycle(drive, 20, tau)
        k_t = drive.identity["torque_constant_nm_per_a"] * abs(drive.config.gear_ratio)
        assert st.current_a == pytest.approx(tau / k_t, rel=0.02 if target.is_sim else 0.2)
        cycle(drive, 20, -tau)

    @pytest.mark.slow
    def test_cyclic_exchange_5s_at_1khz_lockstep(self, drive, target):
        enable(drive)
        first = drive.state.sample_index
        for k in range(5000):
            drive.send_sync()
            st = drive.poll(0.5)
            assert st.sample_index == first + k + 1
            drive.write(0.0, 0.0)
        assert st.phase is DrivePhase.ENABLED
        # on udp_multicast every bus hears its own frames (VCAN.md): the driver drops its own
        # COB-IDs, so nothing may be counted as ignored on any transport
        assert st.rx_ignored == 0

    def test_torque_reaches_the_plant_with_sign_and_scale(self, drive, target):
        enable(drive)
        tau = 1.0 if target.is_sim else float(os.environ.get("REHAB_HIL_REAL_TORQUE_NM", "0.2"))
        for sign in (1.0, -1.0):
            cycle(drive, 20, 0.0)
            v0 = drive.state.velocity_rad_s
            cycle(drive, 10, sign * tau)  # the command acts one sample late
            v1 = drive.state.velocity_rad_s
            cycle(drive, 200, sign * tau)
            v2 = drive.state.velocity_rad_s
            a = (v2 - v1) / (200 * PERIOD_S)
            assert a * sign > 0, (v0, v1, v2)
            if target.is_sim:
                assert a == pytest.approx(sign * tau / J_TOTAL, rel=0.02)
                assert drive.state.torque_nm == pytest.approx(sign * tau, rel=0.01)
            cycle(drive, 200, -sign * tau)  # back to about rest

    def test_clean_shutdown_leaves_the_drive_disabled(self, drive, target):
        enable(drive)
        cycle(drive, 10, 0.5)
        drive.shutdown()
        if target.is_sim:
            time.sleep(0.1)
            state = decode_statusword(target.sim.sdo_u(0x6041, 0))
            assert state in (
                Cia402State.SWITCH_ON_DISABLED,
                Cia402State.READY_TO_SWITCH_ON,
                Cia402State.SWITCHED_ON,
            )

    # -- failure paths -------------------------------------------------------------------------
    def test_master_stops_sending_drive_reacts_per_6007_with_emcy_8130(self, drive, target):
        enable(drive)
        cycle(drive, 20, 0.3)
        spy = listen(target.bus)
        try:
            t_stop = time.monotonic()  # from here on the master sends nothing: no SYNC, no heartbeat
            emcy = None
            while time.monotonic() - t_stop < 10 * drive.config.drive_heartbeat_timeout_s:
                m = spy.recv(0.05)
                if m is not None and m.arbitration_id == 0x80 + target.node_id:
                    emcy = decode_emcy(bytes(m.data))
                    break
            assert emcy is not None and emcy.code == 0x8130
        finally:
            spy.shutdown()
        if target.is_sim:
            if target.kind == "virtual":
                assert (
                    target.sim.drive.cia402_state is Cia402State.QUICK_STOP_ACTIVE
                )  # 0x6007 = 3, 0x605A = 6
            else:
                assert decode_statusword(target.sim.sdo_u(0x6041, 0)) is Cia402State.QUICK_STOP_ACTIVE

    def test_silent_drive_raises_timeout_within_one_deadline(self, drive, target):
        needs_sim(target)
        enable(drive)
        cycle(drive, 5)
        target.sim.sdo_download(0x5F00, 5, struct.pack("<I", 2000))
        time.sleep(0.05)
        drive.send_sync()
        with pytest.raises(HilTimeoutError):
            drive.poll(0.05)

    def test_garbled_frames_are_counted_and_ignored(self, drive, target):
        needs_sim(target)
        enable(drive)
        spy = listen(target.bus)
        try:
            n = target.node_id
            for cob, data in (
                (0x180 + n, b"\x01\x02"),
                (0x280 + n, b""),
                (0x80 + n, b"\x01"),
                (0x700 + n, b"\x05\x05"),
                (0x200 + n, b"\x0f"),
                (0x080, b"\x01\x02\x03"),
                (0x555, b"\xff" * 8),
            ):
                spy.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        finally:
            spy.shutdown()
        time.sleep(0.05)
        st = cycle(drive, 50)
        assert st.rx_ignored >= 3
        assert target.sim.sdo_u(0x5F01, 3) >= 2  # the drive counted its share
        target.sim.sdo_download(0x5F00, 3, struct.pack("<H", 1000))  # every TPDO garbled
        time.sleep(0.02)
        before = drive.state.rx_ignored
        drive.send_sync()
        with pytest.raises(HilTimeoutError):
            drive.poll(0.05)
        assert drive.state.rx_ignored > before
        target.sim.sdo_download(0x5F00, 3, struct.pack("<H", 0))

    def test_drive_fault_is_decoded_and_reset(self, drive, target):
        needs_sim(target)
        enable(drive)
        cycle(drive, 5, 0.2)
        target.sim.sdo_download(0x5F00, 6, struct.pack("<H", 0x2310))
        st = None
        for _ in range(50):
            st = cycle(drive, 1)
            if st.phase is DrivePhase.FAULT and st.fault_code:
                break
        assert st.phase is DrivePhase.FAULT and st.fault_code == 0x2310
        assert "overcurrent" in st.fault_text.lower().replace(
            "over current", "overcurrent"
        )  # EPOS4 / CiA 301 text
        drive.request_fault_reset()
        cycle(drive, 10)
        enable(drive)
        assert drive.state.phase is DrivePhase.ENABLED
