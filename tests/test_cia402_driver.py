"""Cia402Drive against a second, independent implementation on a ``virtual`` bus.

The counterpart is a canopen ``LocalNode`` serving the shipped EPOS4 DCF (as canopen's own
test_local.py does), driven by the slave side of ``drivers.cia402.statemachine`` and the
generic PDO-mapping codec: it transmits TPDOs laid out from whatever mapping the master
wrote over SDO. The full simulated drive (drivers/sim, engineer D) is tested against this
driver by D's contract tests; this file covers start-up, the cyclic exchange, and failures.
"""

from __future__ import annotations

import math
import struct
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from drivers.base import BusConfig, DrivePhase
from drivers.cia402 import codec as c
from drivers.cia402 import statemachine as sm
from drivers.cia402.config import DEFAULT_DCF, Cia402Config
from drivers.cia402.driver import Cia402Drive
from hil.errors import (
    ConfigError,
    HilTimeoutError,
    InitializationError,
    NonFiniteError,
    NotAvailableError,
    OperationError,
)

S = sm.Cia402State
NODE = 1


class LocalEpos4:
    """A canopen LocalNode with the EPOS4 DCF, a CiA 402 slave state machine and CST echo.

    Physics is deliberately trivial (torque actual = applied torque, position advances with a
    fixed velocity): only the protocol is under test here.
    """

    def __init__(
        self,
        channel: str,
        *,
        vendor_id: int | None = None,
        supported_modes: int | None = None,
        answer_sync: bool = True,
        statusword_at_start: S = S.SWITCH_ON_DISABLED,
    ) -> None:
        od = canopen.import_od(str(DEFAULT_DCF), NODE)
        if vendor_id is not None:
            od[0x1018][1].default = vendor_id
            od[0x1018][1].value = vendor_id
        if supported_modes is not None:
            od[0x6502].default = supported_modes
            od[0x6502].value = supported_modes
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = self.network.create_node(NODE, od)
        self.node.nmt.state = "PRE-OPERATIONAL"
        self.sm = sm.SlaveStateMachine(quick_stop_option=6, state=statusword_at_start)
        self.lock = threading.Lock()
        self.answer_sync = answer_sync
        self.sticky_fault = False
        self.rpdo: tuple[int, int, int] | None = None
        self.applied_torque_pm = 0
        self.syncs = 0
        self.position_inc = 0
        self.rx_frames: list[tuple[int, bytes]] = []
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.network.subscribe(c.COB_SYNC, self._on_sync)
        self.network.subscribe(c.COB_RPDO1_BASE + NODE, self._on_rpdo)
        self.network.subscribe(0x77F, self._on_any)

    # object dictionary hooks
    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if index == 0x6060:
            self.node.data_store.setdefault(0x6061, {})[0] = bytes(data)
        if index == 0x6040:
            with self.lock:
                self.sm.on_controlword(struct.unpack("<H", data)[0])

    def _on_read(self, index: int, subindex: int, od: Any) -> Any:
        if index == 0x6041:
            return self.sm.statusword()
        return None

    def _u32(self, index: int, sub: int) -> int:
        return int.from_bytes(self.node.get_data(index, sub), "little")

    def layout(self, comm: int, mapping: int) -> tuple[int, c.PdoLayout | None]:
        cob = self._u32(comm, 1)
        count = self.node.get_data(mapping, 0)[0]
        if cob & 0x8000_0000 or count == 0:
            return cob, None
        entries = []
        for i in range(1, count + 1):
            index, sub, bits = c.decode_mapping_entry(self._u32(mapping, i))
            dt = (
                self.node.object_dictionary[index]
                if sub == 0
                and index in self.node.object_dictionary
                and not isinstance(
                    self.node.object_dictionary[index],
                    (canopen.objectdictionary.ODRecord, canopen.objectdictionary.ODArray),
                )
                else self.node.object_dictionary[index][sub]
            )
            signed = dt.data_type in (
                canopen.objectdictionary.INTEGER8,
                canopen.objectdictionary.INTEGER16,
                canopen.objectdictionary.INTEGER32,
            )
            entries.append(c.MappedObject(index, sub, bits, signed))
        return cob, c.PdoLayout(entries)

    # bus hooks
    def _on_any(self, can_id: int, data: bytearray, ts: float) -> None:
        self.rx_frames.append((can_id, bytes(data)))

    def _on_rpdo(self, can_id: int, data: bytearray, ts: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        _cob, layout = self.layout(0x1400, 0x1600)
        if layout is None or len(data) != layout.size:
            return
        self.rpdo = layout.decode(bytes(data))  # applied at the next SYNC (transmission type 1)

    def _on_sync(self, can_id: int, data: bytearray, ts: float) -> None:
        self.syncs += 1
        if self.node.nmt.state != "OPERATIONAL" or not self.answer_sync:
            return
        with self.lock:
            if self.rpdo is not None:
                cw, tq, off = self.rpdo
                if not (self.sticky_fault and self.sm.state is S.FAULT):
                    self.sm.on_controlword(cw)
                self.applied_torque_pm = (
                    max(-2000, min(2000, tq + off)) if self.sm.state is S.OPERATION_ENABLED else 0
                )
            self.sm.complete()
            sw = self.sm.statusword()
        self.position_inc += 10
        values = {
            0x6041: sw,
            0x6064: self.position_inc,
            0x6077: self.applied_torque_pm,
            0x606C: 130,
            (0x30D1, 2): round(self.applied_torque_pm * 512871e-6 / 0.107746),
        }
        for comm, mapping in ((0x1800, 0x1A00), (0x1801, 0x1A01)):
            cob, layout = self.layout(comm, mapping)
            if layout is None:
                continue
            vals = [values.get((e.index, e.subindex), values.get(e.index, 0)) for e in layout.entries]
            self.network.send_message(cob & 0x7FF, layout.encode(vals))

    def fault(self, code: int) -> None:
        with self.lock:
            self.sm.raise_fault()
        self.network.send_message(0x80 + NODE, c.encode_emcy(code, 0x11, b"\x01"))

    def stop(self) -> None:
        self.network.disconnect()


@pytest.fixture
def channel() -> str:
    return f"cia402-test-{uuid.uuid4().hex}"


@pytest.fixture
def epos(channel: str):
    dev = LocalEpos4(channel)
    yield dev
    dev.stop()


def wait_for(cond: Any, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def make_drive(channel: str, **cfg: Any) -> Cia402Drive:
    cfg.setdefault("sdo_timeout_s", 0.3)
    return Cia402Drive(BusConfig(interface="virtual", channel=channel), Cia402Config(**cfg), period_s=0.001)


def cycle(drive: Cia402Drive, torque_nm: float = 0.0, offset_nm: float = 0.0, timeout_s: float = 1.0):
    drive.send_sync()
    st = drive.poll(timeout_s)
    drive.write(torque_nm, offset_nm)
    return st


def enable(drive: Cia402Drive, max_cycles: int = 10) -> list[DrivePhase]:
    drive.request_enable()
    phases = []
    for _ in range(max_cycles):
        phases.append(cycle(drive).phase)
        if phases[-1] is DrivePhase.ENABLED:
            break
    return phases


# ---------------------------------------------------------------------------------- start-up
def test_startup_configures_the_drive_over_sdo(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        ds = epos.node
        assert epos.node.nmt.state == "OPERATIONAL"
        assert epos._u32(0x1016, 1) == (127 << 16) | 100
        assert int.from_bytes(ds.get_data(0x1017, 0), "little") == 100
        assert int.from_bytes(ds.get_data(0x6007, 0), "little", signed=True) == 3
        assert int.from_bytes(ds.get_data(0x605A, 0), "little", signed=True) == 6
        assert ds.get_data(0x6060, 0) == b"\x0a"
        cob, rpdo = epos.layout(0x1400, 0x1600)
        assert cob == 0x201 and rpdo == c.RPDO1_LAYOUT
        cob, tpdo1 = epos.layout(0x1800, 0x1A00)
        assert cob == 0x4000_0181 and tpdo1 == c.TPDO1_LAYOUT
        cob, tpdo2 = epos.layout(0x1801, 0x1A01)
        assert cob == 0x4000_0281 and tpdo2 == c.TPDO2_LAYOUT
        for comm in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
            assert epos._u32(comm, 1) & 0x8000_0000, hex(comm)  # unused PDOs disabled
        assert ds.get_data(0x1400, 2) == b"\x01" and ds.get_data(0x1800, 2) == b"\x01"
        assert drive.identity["vendor_id"] == 0xFB and drive.identity["product_code"] == 0x65520000
        assert drive.identity["main_sensor_resolution"] == 3200
        assert drive.scale.nm_per_permille == pytest.approx(0.512871e-3 * 13)
        assert drive.max_torque_nm == pytest.approx(13.3346, abs=1e-3)
        assert drive.state.phase is DrivePhase.OFFLINE
    assert wait_for(lambda: epos.node.nmt.state == "PRE-OPERATIONAL")  # shutdown sent NMT pre-op
    assert epos._u32(0x1016, 1) == 0  # and switched the heartbeat watch off


def test_gear_mismatch_is_warned(epos: LocalEpos4, channel: str, caplog: pytest.LogCaptureFixture) -> None:
    with make_drive(channel, gear_ratio=13.0) as drive:
        drive.open()
    assert any("0x3003 = 26:1" in r.getMessage() for r in caplog.records)


def test_identity_mismatch_raises_and_releases_bus(channel: str) -> None:
    dev = LocalEpos4(channel, vendor_id=0x1234)
    try:
        drive = make_drive(channel)
        with pytest.raises(InitializationError, match="vendor id 0x00001234, expected 0x000000FB"):
            drive.open()
        drive.shutdown()
        assert dev.node.nmt.state == "PRE-OPERATIONAL"  # never started
    finally:
        dev.stop()


def test_mode_10_not_supported_raises(channel: str) -> None:
    dev = LocalEpos4(channel, supported_modes=0x1FF)  # bits 0..8: no CST
    try:
        drive = make_drive(channel)
        with pytest.raises(InitializationError, match="mode 10"):
            drive.open()
        drive.shutdown()
    finally:
        dev.stop()


def test_no_drive_on_bus_raises_initialization_error(channel: str) -> None:
    drive = make_drive(channel, sdo_timeout_s=0.05)
    t0 = time.monotonic()
    with pytest.raises(InitializationError, match="does not answer SDO"):
        drive.open()
    assert time.monotonic() - t0 < 5.0
    drive.shutdown()


def test_from_config_validates_section(channel: str) -> None:
    bus = BusConfig(interface="virtual", channel=channel)
    d = Cia402Drive.from_config(bus, {"node_id": 2, "gear_ratio": -13.0}, period_s=0.001, lockstep=True)
    assert d.config.node_id == 2 and d.lockstep and d.heartbeat_every_n_cycles == 20
    with pytest.raises(ConfigError, match="cfg.yaml: drive.quick_stop_option"):
        Cia402Drive.from_config(
            bus, {"quick_stop_option": 0}, period_s=0.001, lockstep=False, source="cfg.yaml"
        )
    with pytest.raises(ConfigError, match="drive.abort_connection_option"):
        Cia402Drive.from_config(bus, {"abort_connection_option": 0}, period_s=0.001, lockstep=False)
    with pytest.raises(ConfigError, match="drive_heartbeat_timeout_s"):
        Cia402Drive.from_config(bus, {"drive_heartbeat_timeout_s": 0.03}, period_s=0.001, lockstep=False)
    with pytest.raises(ConfigError, match="master_node_id"):
        Cia402Drive.from_config(bus, {"master_node_id": 1}, period_s=0.001, lockstep=False)
    with pytest.raises(ConfigError, match="dcf_path"):
        Cia402Drive.from_config(bus, {"dcf_path": "/nonexistent.dcf"}, period_s=0.001, lockstep=False)


# ---------------------------------------------------------------------------------- cyclic
def test_enable_walk_zero_first_then_torque(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        st = cycle(drive)
        assert st.phase is DrivePhase.DISABLED and drive.cia402_state is S.SWITCH_ON_DISABLED
        phases = enable(drive)
        # one controlword per cycle: SOD -> RTSO -> SO -> OE
        assert phases == [DrivePhase.ENABLING, DrivePhase.ENABLING, DrivePhase.ENABLED]
        assert epos.applied_torque_pm == 0  # the cycle that enabled carried zero torque
        drive.write(1.0, 0.5)  # staged after ENABLED was seen
        cycle(drive, 1.0, 0.5)
        assert epos.applied_torque_pm == 150 + 75
        st = cycle(drive, 1.0, 0.5)
        assert st.torque_nm == pytest.approx(225 * 0.512871e-3 * 13)
        assert st.velocity_rad_s == pytest.approx(130 / 60 * 2 * math.pi / 13)
        assert st.position_rad == pytest.approx(epos.position_inc * 2 * math.pi / (3200 * 13))
        assert st.sample_index >= 6 and st.rx_ignored == 0


def test_writes_before_enabled_are_zero_and_limits_clamp(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel, max_torque_nm=5.0) as drive:
        drive.open()
        drive.request_enable()
        for _ in range(2):
            drive.send_sync()
            drive.poll(1.0)
            drive.write(9.0, 0.0)  # not ENABLED yet: ignored
        drive.send_sync()
        assert drive.poll(1.0).phase is DrivePhase.ENABLED
        assert epos.applied_torque_pm == 0
        drive.write(9.0, 3.0)  # clamped: offset 3, target 2 -> sum 5 Nm
        drive.send_sync()
        drive.poll(1.0)
        assert epos.applied_torque_pm == round(5.0 / (0.512871e-3 * 13))
        assert drive.command_clamps == 1
        drive.write(-9.0, -9.0)
        drive.send_sync()
        drive.poll(1.0)
        assert epos.applied_torque_pm == -round(5.0 / (0.512871e-3 * 13))
        with pytest.raises(NonFiniteError):
            drive.write(math.nan, 0.0)
        drive.send_sync()
        drive.poll(1.0)
        assert epos.applied_torque_pm == 0  # NaN never reaches the drive: zero staged


def test_heartbeat_every_n_cycles_from_the_tick(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel, master_heartbeat_period_s=0.005, drive_heartbeat_timeout_s=0.05) as drive:
        drive.open()
        assert drive.heartbeat_every_n_cycles == 5
        for _ in range(23):
            cycle(drive)
        deadline = time.monotonic() + 1.0
        while len(epos.rx_frames) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert epos.rx_frames == [(0x77F, b"\x05")] * 4  # cycles 5, 10, 15, 20
        time.sleep(0.05)  # no cycle -> no heartbeat: a stalled loop goes silent
        assert len(epos.rx_frames) == 4


def test_quick_stop_and_reenable_keeps_power(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        enable(drive)
        drive.request_quick_stop()
        st = cycle(drive)
        assert st.phase is DrivePhase.QUICK_STOP and epos.sm.state is S.QUICK_STOP_ACTIVE
        for _ in range(3):
            assert cycle(drive).phase is DrivePhase.QUICK_STOP  # option 6: stays, holding
        drive.request_enable()
        assert cycle(drive).phase is DrivePhase.ENABLED  # transition 16, power never off
        drive.request_disable()
        assert cycle(drive).phase is DrivePhase.DISABLED and epos.sm.state is S.SWITCH_ON_DISABLED


def test_drive_fault_decoded_and_reset(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        enable(drive)
        drive.write(2.0, 0.0)
        cycle(drive, 2.0)
        epos.fault(0x2310)
        time.sleep(0.05)
        st = cycle(drive, 2.0)
        assert st.phase is DrivePhase.FAULT
        assert st.fault_code == 0x2310
        assert st.fault_text.startswith("0x2310 overcurrent error")
        assert st.emcy_count == 1 and drive.last_emcy.manufacturer == b"\x01" + bytes(4)
        assert epos.applied_torque_pm == 0
        drive.request_enable()  # enabling a faulted drive does not reset it
        for _ in range(3):
            assert cycle(drive).phase is DrivePhase.FAULT
        drive.request_fault_reset()
        phases = [cycle(drive).phase for _ in range(3)]
        assert phases[0] is DrivePhase.DISABLED
        assert drive.cia402_state is S.SWITCH_ON_DISABLED
        assert drive.state.fault_code == 0 and drive.state.fault_text == ""
        assert enable(drive)[-1] is DrivePhase.ENABLED


def test_fault_reset_gives_up_when_fault_persists(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        cycle(drive)
        epos.fault(0x7390)
        time.sleep(0.05)
        cycle(drive)
        cycle(drive)
        assert drive.state.phase is DrivePhase.FAULT
        # a drive whose fault condition persists ignores the reset
        epos.sticky_fault = True
        drive.request_fault_reset()
        sent = []
        for _ in range(25):
            cycle(drive)
            sent.append(epos.rpdo[0])
        assert sent[0] == 0x80 and sent.count(0x80) == 20 and sent[-1] == 0x00  # held, then given up
        assert drive.state.phase is DrivePhase.FAULT
        assert drive.state.fault_text.startswith("0x7390 missing main sensor error")
        assert drive.state.fault_text.endswith("(fault reset failed)")
        epos.sticky_fault = False
        drive.request_fault_reset()  # a new request makes a new rising edge
        cycle(drive)
        cycle(drive)
        assert drive.state.phase is DrivePhase.DISABLED


def test_garbled_and_unexpected_frames_are_counted(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel) as drive:
        drive.open()
        cycle(drive)
        injector = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            bad = [
                can.Message(arbitration_id=0x181, data=bytes(5), is_extended_id=False),  # short TPDO1
                can.Message(arbitration_id=0x281, data=bytes(9 - 1)[:7], is_extended_id=False),  # short TPDO2
                can.Message(
                    arbitration_id=0x181, data=bytes.fromhex("0100000000000000"), is_extended_id=False
                ),  # invalid sw
                can.Message(arbitration_id=0x081, data=bytes(3), is_extended_id=False),  # short EMCY
                can.Message(
                    arbitration_id=0x701, data=bytes.fromhex("42"), is_extended_id=False
                ),  # bad NMT state
                can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),  # unknown id
                can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=True),  # extended id
                can.Message(arbitration_id=0x181, is_remote_frame=True, is_extended_id=False),  # RTR
                can.Message(is_error_frame=True),
            ]
            for m in bad:
                injector.send(m)
            time.sleep(0.02)
            st = drive.poll(0.0)
            assert st.rx_ignored == len(bad)
            assert st.phase is DrivePhase.DISABLED  # the invalid statusword changed nothing
            injector.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
            time.sleep(0.02)
            assert drive.poll(0.0).heartbeat_state == 5 and drive.heartbeat_age_s() < 1.0
            st = cycle(drive)
            assert st.rx_ignored == len(bad)
        finally:
            injector.shutdown()


def test_silent_drive_raises_timeout_within_one_deadline(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel, tpdo_timeout_s=0.01) as drive:
        drive.open()
        cycle(drive)
        epos.answer_sync = False
        drive.send_sync()
        t0 = time.monotonic()
        with pytest.raises(HilTimeoutError, match="no TPDO1\\+TPDO2 within 20.0 ms"):
            drive.poll(0.02)
        assert time.monotonic() - t0 < 1.0
        with pytest.raises(HilTimeoutError):  # still silent: the oldest SYNC is unanswered
            drive.poll(0.0)
        epos.answer_sync = True
        st = cycle(drive)  # the drive answers again: the driver recovers
        n = st.sample_index
        assert cycle(drive).sample_index == n + 1
        # real-time use: poll(0) raises only once tpdo_timeout_s has passed since the SYNC
        epos.answer_sync = False
        drive.send_sync()
        drive.poll(0.0)
        time.sleep(0.03)
        with pytest.raises(HilTimeoutError, match="within 10.0 ms"):
            drive.poll(0.0)


def test_startup_with_drive_holding_in_quick_stop_keeps_holding(channel: str) -> None:
    dev = LocalEpos4(channel, statusword_at_start=S.QUICK_STOP_ACTIVE)
    try:
        with make_drive(channel) as drive:
            drive.open()
            assert drive.target_state is S.QUICK_STOP_ACTIVE
            for _ in range(3):
                assert cycle(drive).phase is DrivePhase.QUICK_STOP
            assert dev.sm.state is S.QUICK_STOP_ACTIVE
    finally:
        dev.stop()


def test_shutdown_idempotent_and_cyclic_calls_after_it_fail(epos: LocalEpos4, channel: str) -> None:
    drive = make_drive(channel)
    drive.open()
    enable(drive)
    drive.shutdown()
    drive.shutdown()
    assert epos.sm.state is S.SWITCH_ON_DISABLED
    with pytest.raises(OperationError):
        drive.poll(0.0)


def test_heartbeat_interval_must_fit_the_drive_timeout() -> None:
    cfg = Cia402Config(master_heartbeat_period_s=0.04, drive_heartbeat_timeout_s=0.1)
    assert cfg.heartbeat_every_n_cycles(0.001) == 40
    assert cfg.heartbeat_every_n_cycles(0.03) == 1  # slow loop: every cycle
    with pytest.raises(ConfigError, match="too slow"):
        cfg.heartbeat_every_n_cycles(0.06)  # one heartbeat per 60 ms cycle vs 100 ms timeout
    with pytest.raises(ConfigError, match="loop.period_s"):
        cfg.heartbeat_every_n_cycles(0.0)


def test_negative_gear_flips_command_and_measurement(epos: LocalEpos4, channel: str) -> None:
    with make_drive(channel, gear_ratio=-13.0) as drive:
        drive.open()
        enable(drive)
        cycle(drive, 1.0, 0.0)
        st = cycle(drive, 1.0, 0.0)
        assert epos.applied_torque_pm == -150  # +1 Nm at the joint = -150 per-mille at the motor
        assert st.torque_nm == pytest.approx(1.0, abs=0.01)
        assert st.position_rad < 0 < epos.position_inc


# ---------------------------------------------------------------------------------- adapters
def test_any_python_can_interface_validates_with_its_own_kwargs() -> None:
    from can.interfaces import VALID_INTERFACES

    for name in ("pcan", "kvaser", "ixxat", "gs_usb", "slcan", "vector", "socketcan"):
        assert name in VALID_INTERFACES
        BusConfig.from_mapping({"interface": name, "channel": "0"})
    bus = BusConfig.from_mapping(
        {
            "interface": "pcan",
            "channel": "PCAN_USBBUS1",
            "bitrate_bps": 500_000,
            "kwargs": {"fd": False, "state": "ACTIVE"},
        },
        source="lab.yaml",
    )
    assert bus.can_kwargs() == {
        "interface": "pcan",
        "channel": "PCAN_USBBUS1",
        "receive_own_messages": False,
        "bitrate": 500_000,
        "fd": False,
        "state": "ACTIVE",
    }
    # the kernel sets a SocketCAN bitrate: python-can is not asked to
    assert "bitrate" not in BusConfig("socketcan", "can0").can_kwargs()
    with pytest.raises(ConfigError, match="bus.interface.*not a valid choice.*pcan"):
        BusConfig.from_mapping({"interface": "peak", "channel": "x"})
    with pytest.raises(ConfigError, match="bus.kwargs.bitrate.*key of its own"):
        BusConfig.from_mapping({"interface": "kvaser", "channel": "0", "kwargs": {"bitrate": 250_000}})
    with pytest.raises(ConfigError, match="bus.kwargs.x"):
        BusConfig.from_mapping({"interface": "kvaser", "channel": "0", "kwargs": {"x": {"nested": 1}}})


def test_pcan_without_its_library_fails_at_open_naming_it(tmp_path: Any) -> None:
    """`bus.interface: pcan` passes validation (the lab config loads anywhere) and fails at open
    with the interface and what to install, released cleanly (no traceback, no leaked bus)."""
    from hil.config.loader import load_service_config

    lab = Path(__file__).resolve().parent.parent / "config" / "epos4-can0.yaml"
    cfg = tmp_path / "pcan.yaml"
    cfg.write_text(
        lab.read_text()
        .replace("interface: socketcan ", "interface: pcan ", 1)
        .replace("channel: can0 ", "channel: PCAN_USBBUS1 ", 1)
    )
    svc = load_service_config(cfg)
    assert svc.bus.interface == "pcan"
    try:
        import can.interfaces.pcan.basic as basic

        basic.PCANBasic()
        pytest.skip("PCAN-Basic is installed on this machine")
    except Exception:  # noqa: BLE001 - the library is absent, as on CI
        pass
    drive = Cia402Drive(svc.bus, Cia402Config(), period_s=0.001)
    with pytest.raises(
        NotAvailableError, match=r"pcan:PCAN_USBBUS1.*'pcan' interface needs PEAK's PCAN-Basic"
    ):
        drive.open()
    drive.shutdown()
