"""The simulated EPOS4 drive, tested from the outside: raw frames, canopen's RemoteNode and its
BaseNode402, on an in-process ``virtual`` bus (plus one cross-process check on udp_multicast)."""

from __future__ import annotations

import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import canopen
import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.cia402 import codec
from drivers.cia402.statemachine import Cia402State, decode_statusword
from drivers.sim.config import SimDriveConfig, SimFaultConfig
from drivers.sim.drive import DCF_PATH
from hil.errors import ConfigError

DATA = Path(__file__).resolve().parent / "data"
N = 1


class Raw:
    """A raw CAN participant on the test bus (a master written by hand)."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def send(self, cob: int, data: bytes = b"", **kw: object) -> None:
        self.bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False, **kw))

    def drain(self) -> list[can.Message]:
        out = []
        while (m := self.bus.recv(0.0)) is not None:
            out.append(m)
        return out

    def wait_for(self, cob: int, timeout_s: float = 1.0) -> can.Message | None:
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            m = self.bus.recv(left)
            if m is not None and m.arbitration_id == cob:
                return m
        return None

    def nmt_state_after(self, expected: int, previous: set[int], timeout_s: float = 1.0) -> list[int]:
        """Heartbeat/boot-up states of node N until ``expected`` (returned, last). A heartbeat
        already on its way when the NMT command was sent may still carry a ``previous`` state;
        anything else before ``expected`` is a failure."""
        seen: list[int] = []
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            m = self.bus.recv(left)
            if m is None or m.arbitration_id != 0x700 + N:
                continue
            seen.append(m.data[0])
            if m.data[0] == expected:
                return seen
            assert m.data[0] in previous, f"NMT state {m.data[0]:#x} before {expected:#x}: {seen}"
        raise AssertionError(f"no NMT state {expected:#x} within {timeout_s} s: {seen}")

    def sync(self, timeout_s: float = 1.0) -> dict[int, bytes]:
        """SYNC, then collect TPDO1+TPDO2 of node N."""
        self.send(codec.COB_SYNC)
        got: dict[int, bytes] = {}
        end = time.monotonic() + timeout_s
        while len(got) < 2 and (left := end - time.monotonic()) > 0:
            m = self.bus.recv(left)
            if m is not None and m.arbitration_id in (0x181, 0x281):
                got[m.arbitration_id] = bytes(m.data)
        return got

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def raw(virtual_channel: str):
    r = Raw(virtual_channel)
    yield r
    r.close()


def configure_cst_pdos(h) -> None:
    """What a master does at start-up: the PDO layout of docs/design.md, written over SDO."""

    def u32(index, sub, value):
        h.sdo_download(index, sub, struct.pack("<I", value))

    def u8(index, sub, value):
        h.sdo_download(index, sub, struct.pack("<B", value))

    for comm, mapping, cob, entries in (
        (0x1800, 0x1A00, 0x181, codec.TPDO1_LAYOUT.mapping_values),
        (0x1801, 0x1A01, 0x281, codec.TPDO2_LAYOUT.mapping_values),
        (0x1400, 0x1600, 0x201, codec.RPDO1_LAYOUT.mapping_values),
    ):
        u32(comm, 1, cob | 0x8000_0000)
        u8(comm, 2, 1)
        u8(mapping, 0, 0)
        for i, e in enumerate(entries, 1):
            u32(mapping, i, e)
        u8(mapping, 0, len(entries))
        u32(comm, 1, cob)
    for comm in (0x1802, 0x1803, 0x1401, 0x1402, 0x1403):
        base = h.sdo_u(comm, 1)
        u32(comm, 1, base | 0x8000_0000)
    h.sdo_download(0x6060, 0, struct.pack("<b", 10))


def enable(raw: Raw, torque_pm: int = 0, offset_pm: int = 0) -> tuple[int, ...]:
    """Walk the state machine with RPDO1 + SYNC (lockstep); returns the last TPDO1 values."""
    last = None
    for cw in (0x06, 0x07, 0x0F, 0x0F):
        raw.send(0x201, codec.encode_rpdo1(cw, torque_pm, offset_pm))
        got = raw.sync()
        last = codec.decode_tpdo1(got[0x181])
    raw.send(0x201, codec.encode_rpdo1(0x0F, torque_pm, offset_pm))
    last = codec.decode_tpdo1(raw.sync()[0x181])
    return last


# ---------------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------------
def test_config_defaults_are_the_paper_robot_on_an_epos4():
    c = SimDriveConfig()
    assert c.gear_ratio == 13.0 and c.encoder_counts_per_rev == 3200
    assert c.motor_k_t_nm_per_a == pytest.approx(1.4 / 13)
    assert c.rated_torque_nm == pytest.approx(4.76 * 1.4 / 13)


def test_config_from_mapping_nested_and_errors_name_key_and_file():
    c = SimDriveConfig.from_mapping({"robot": {"j_kgm2": 0.2}, "faults": {"drop_tpdo_probability": 0.5}})
    assert c.robot.j_kgm2 == 0.2 and c.faults == SimFaultConfig(drop_tpdo_probability=0.5)
    with pytest.raises(ConfigError, match=r"sim: unknown key\(s\) \['gear'\]"):
        SimDriveConfig.from_mapping({"gear": 3})
    with pytest.raises(ConfigError, match=r"f\.yaml: sim\.faults\.drop_tpdo_probability.*\[0, 1\]"):
        SimDriveConfig.from_mapping({"faults": {"drop_tpdo_probability": 2}}, source="f.yaml")
    with pytest.raises(ConfigError, match="sim.theta0_rad"):
        SimDriveConfig(theta0_rad=2.0)
    with pytest.raises(ConfigError, match="wrong way round"):
        SimDriveConfig(theta_min_rad=1.0, theta_max_rad=0.5)
    with pytest.raises(ConfigError, match="sim.node_id"):
        SimDriveConfig(node_id=128)


def test_patient_null_means_no_patient():
    """`sim.patient: null` is nothing attached (J_H = 0, m_H g r_H = 0), not the paper's patient."""
    c = SimDriveConfig.from_mapping({"patient": None})
    assert (c.patient.j_h_kgm2, c.patient.g_h_nm) == (0.0, 0.0)
    assert SimDriveConfig.from_mapping({}).patient.g_h_nm == pytest.approx(2.6736)  # absent: the default


def test_config_profile_and_dictionary():
    from drivers.cia402.profiles import EPOS4_DCF, GENERIC_EDS

    assert SimDriveConfig().dcf_path == str(EPOS4_DCF)
    assert SimDriveConfig(profile="generic").dcf_path == str(GENERIC_EDS)
    with pytest.raises(ConfigError, match="sim.profile"):
        SimDriveConfig(profile="elmo")
    with pytest.raises(ConfigError, match="sim.dcf_path"):
        SimDriveConfig(dcf_path="/nonexistent.eds")


def test_cli_bad_config_exits_1_and_names_the_key():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "sim-drive",
            "--bus",
            "virtual",
            "--channel",
            "x",
            "--config",
            str(DATA / "sim_bad_key.yaml"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1
    assert "sim_bad_key.yaml" in out.stderr and "sim.robot.j_kgm2" in out.stderr


def test_cli_a_wrongly_typed_sim_key_exits_1_and_names_it(tmp_path: Path) -> None:
    """``hil sim-drive`` types its config as the service's loader does: ``"0.1"`` is not a number."""
    from hil.service.sim_cli import add_arguments, run

    cfg = tmp_path / "typed.yaml"
    cfg.write_text("sim:\n  robot:\n    j_kgm2: '0.1'\n")
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(ConfigError) as err:
        run(p.parse_args(["--bus", "virtual", "--channel", "x", "--config", str(cfg)]))
    assert err.value.key == "sim.robot.j_kgm2" and err.value.source == str(cfg)


# ---------------------------------------------------------------------------------------------
# boot, SDO, NMT
# ---------------------------------------------------------------------------------------------
def test_boot_up_message_and_epos4_identity(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel)
    # the boot-up frame was sent before our bus existed? No: Raw was created first (fixture order)
    assert h.sdo_u(0x1000, 0) == 0x00020192
    assert h.sdo_u(0x1018, 1) == 0xFB
    assert h.sdo_upload(0x1008, 0) == b"EPOS4"  # segmented upload
    assert h.sdo_u(0x6502, 0) == 933
    assert h.sdo_u(0x3001, 5) == round(1.4 / 13 * 1e6)
    assert h.sdo_u(0x3003, 1) == 13
    assert decode_statusword(h.sdo_u(0x6041, 0)) is Cia402State.SWITCH_ON_DISABLED
    boot = [m for m in raw.drain() if m.arbitration_id == 0x701]
    assert boot and bytes(boot[0].data) == b"\x00"


def test_generic_profile_serves_the_cia402_objects(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, config=DATA / "sim_generic_inertia.yaml")
    assert h.sdo_u(0x1000, 0) == 0x00020192 and h.sdo_u(0x1018, 1) == 0 and h.sdo_u(0x1018, 2) == 0x402
    assert h.sdo_u(0x6075, 0) == 3000  # mA
    assert h.sdo_u(0x6076, 0) == 323  # mNm = 3 A x 1.4 / 13 Nm/A
    assert h.sdo_u(0x6073, 0) == 2000  # per-mille of 0x6075
    assert (h.sdo_u(0x608F, 1), h.sdo_u(0x608F, 2)) == (4096, 1)
    assert (h.sdo_u(0x6091, 1), h.sdo_u(0x6091, 2)) == (13, 1)
    for index, sub in ((0x30D1, 2), (0x3001, 5), (0x60A9, 0), (0x2000, 0)):
        with pytest.raises(SdoAbortedError) as e:
            h.sdo_upload(index, sub)
        assert e.value.code == 0x0602_0000  # not in this dictionary
    h.sdo_download(0x6073, 0, struct.pack("<H", 1000))  # the master may lower the limit
    assert h.drive._current_limit_a == pytest.approx(3.0)  # noqa: SLF001 - the physics uses it
    assert h.sdo_u(0x6078, 0) == 0  # current actual, per-mille, at rest


def test_sdo_refuses_as_an_epos4_does(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel)
    cases = [
        ((0x6041, 0, b"\x00\x00"), 0x06010002),  # read-only
        ((0x1234, 0, b"\x00"), 0x06020000),  # no such object
        ((0x6060, 0, b"\x07"), 0x06090030),  # only CST is implemented
        ((0x6007, 0, b"\x09\x00"), 0x06090030),
        ((0x1A00, 1, struct.pack("<I", 0x60410010)), 0x08000022),  # mapping while TPDO1 valid
    ]
    for (index, sub, data), code in cases:
        with pytest.raises(SdoAbortedError) as err:
            h.sdo_download(index, sub, data)
        assert err.value.code == code, hex(index)
    h.sdo_download(0x6060, 0, b"\x0a")
    assert h.sdo_u(0x6061, 0) == 10
    # mapping rules: destroy the PDO first, sub 0 = 0, then only mappable objects, <= 64 bit
    h.sdo_download(0x1800, 1, struct.pack("<I", 0xC000_0181))
    with pytest.raises(SdoAbortedError) as err:
        h.sdo_download(0x1A00, 1, struct.pack("<I", 0x60410010))
    assert err.value.code == 0x06010000
    h.sdo_download(0x1A00, 0, b"\x00")
    with pytest.raises(SdoAbortedError) as err:
        h.sdo_download(0x1A00, 1, struct.pack("<I", 0x10000020))  # device type: not mappable
    assert err.value.code == 0x06040041
    for i in (1, 2, 3):
        h.sdo_download(0x1A00, i, struct.pack("<I", 0x60640020))
    with pytest.raises(SdoAbortedError) as err:
        h.sdo_download(0x1A00, 0, b"\x03")  # 96 bits
    assert err.value.code == 0x06040042


def test_nmt_states_heartbeat_and_resets(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel)
    h.sdo_download(0x1017, 0, struct.pack("<H", 20))
    h.sdo_download(0x6060, 0, b"\x0a")
    raw.drain()
    m = raw.wait_for(0x701)
    assert m is not None and m.data[0] == 0x7F
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    raw.nmt_state_after(0x05, previous={0x7F})
    assert raw.sync()  # PDOs only when operational
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.STOP, 0))  # broadcast
    raw.nmt_state_after(0x04, previous={0x05})
    assert raw.sync(0.1) == {}
    with pytest.raises(canopen.SdoCommunicationError):
        h.sdo_upload(0x1000, 0)  # no SDO in STOPPED
    raw.drain()
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.RESET_COMMUNICATION, N))
    raw.nmt_state_after(0x00, previous={0x04})  # the boot-up message
    assert h.sdo_u(0x1017, 0) == 0  # communication objects back to their values
    assert h.sdo_u(0x6060, 0) == 10  # application objects kept
    raw.drain()
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.RESET_NODE, N))
    raw.nmt_state_after(0x00, previous={0x7F})
    assert h.sdo_u(0x6060, 0) == 1  # DCF value again
    raw.send(0x000, b"\x01")  # garbled NMT: counted, ignored
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, 5))  # another node
    time.sleep(0.05)
    assert h.drive.counters.rx_malformed >= 1 and h.drive.nmt_state is codec.NmtState.PRE_OPERATIONAL


# ---------------------------------------------------------------------------------------------
# CiA 402, CST, plant
# ---------------------------------------------------------------------------------------------
def test_raw_master_enables_cst_and_torque_reaches_the_plant(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel, config=DATA / "sim_inertia.yaml")
    configure_cst_pdos(h)
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    sw, _, _ = enable(raw)
    assert decode_statusword(sw) is Cia402State.OPERATION_ENABLED and sw & 0x1000
    scale = codec.UnitScale(1.4 / 13 * 4.76, 13.0, 3200, 1 / 60)
    tau_nm = 1.2
    pm = scale.torque_nm_to_permille(tau_nm)
    v = []
    for _ in range(300):
        raw.send(0x201, codec.encode_rpdo1(0x0F, pm, 0))
        got = raw.sync()
        v.append(codec.decode_tpdo2(got[0x281]))
    # velocity slope over samples 50..299 (1 ms each) = tau / J_T
    a = (scale.velocity_to_rad_s(v[299][0]) - scale.velocity_to_rad_s(v[49][0])) / 0.250
    assert a == pytest.approx(tau_nm / 0.1325, rel=0.01)
    assert (
        v[-1][1] == round(scale.torque_nm_to_permille(tau_nm) * scale.nm_per_permille / 1.4 * 1000, -1)
        or abs(v[-1][1] / 1000 - (pm * scale.nm_per_permille) / 1.4) < 0.002
    )
    assert h.drive.plant.motor_torque_nm == pytest.approx(pm * scale.nm_per_permille, rel=1e-4)
    # negative torque decelerates: sign
    for _ in range(50):
        raw.send(0x201, codec.encode_rpdo1(0x0F, -pm, 0))
        raw.sync()
    assert h.drive.plant.ddtheta_rad_s2 == pytest.approx(-pm * scale.nm_per_permille / 0.1325, rel=1e-4)
    # target + offset clamped at the current limit 9.52 A, statusword bit 11
    raw.send(0x201, codec.encode_rpdo1(0x0F, 30000, 30000))
    raw.sync()
    sw, _, tq = codec.decode_tpdo1(raw.sync()[0x181])
    assert sw & 0x0800 and h.drive.current_a == pytest.approx(9.52)
    assert tq == 2000  # 9.52 A = 2 x nominal -> 2000 per-mille of rated torque


def test_lockstep_is_deterministic(virtual_channel, sim_factory):
    traces = []
    for run in range(2):
        ch = f"{virtual_channel}-{run}"
        h = sim_factory(
            "virtual", ch, config=DATA / "sim_paper.yaml", current_noise_a=0.05, encoder_noise_counts=2.0
        )
        r = Raw(ch)
        try:
            configure_cst_pdos(h)
            r.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
            enable(r, 300)
            trace = []
            for k in range(200):
                r.send(0x201, codec.encode_rpdo1(0x0F, 300 + k, 100))
                trace.append(tuple(sorted(r.sync().items())))
            traces.append(trace)
        finally:
            r.close()
            h.stop()
    assert traces[0] == traces[1]
    assert len({t[0][1] for t in traces[0]}) > 50  # it moved


@pytest.mark.realtime
def test_real_time_physics_follows_the_clock_without_sync(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel, lockstep=False)
    t0 = h.drive.plant.t_s
    time.sleep(0.2)
    assert h.drive.plant.t_s > t0  # steps on its own deadlines, no SYNC needed
    h2 = sim_factory("virtual", virtual_channel + "b", lockstep=True)
    time.sleep(0.1)
    assert h2.drive.plant.t_s == 0.0


def test_canopen_basenode402_brings_it_to_operation_enabled(sim_factory, virtual_channel):
    """Conformance: an independent master (canopen's own CiA 402 profile) drives it."""
    sim_factory("virtual", virtual_channel)
    net = canopen.Network()
    net.connect(interface="virtual", channel=virtual_channel)
    try:
        node = canopen.BaseNode402(N, str(DCF_PATH))
        net.add_node(node)
        node.tpdo.read()
        node.rpdo.read()
        node.tpdo[1].clear()
        node.tpdo[1].add_variable(0x6041)
        node.tpdo[1].add_variable(0x6061)
        node.tpdo[1].trans_type = 1
        node.tpdo[1].enabled = True
        node.rpdo[1].clear()
        node.rpdo[1].add_variable(0x6040)
        node.rpdo[1].add_variable(0x6071)
        node.rpdo[1].trans_type = 1
        node.rpdo[1].enabled = True
        for i in (2, 3, 4):  # the DCF's other PDOs (RPDO4 maps 0x6060) are not used here
            node.rpdo[i].enabled = False
            node.tpdo[i].enabled = False
        node.tpdo.save()
        node.rpdo.save()
        node.setup_402_state_machine(read_pdos=False)
        net.sync.start(0.002)
        node.nmt.state = "OPERATIONAL"
        node.rpdo[1].start(0.002)
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
    finally:
        net.sync.stop()
        for p in node.rpdo.values():
            p.stop()
        net.disconnect()


# ---------------------------------------------------------------------------------------------
# heartbeat consumer, faults, garbage
# ---------------------------------------------------------------------------------------------
@pytest.mark.realtime  # a 50 ms consumer heartbeat on the wall clock: a busy worker beside it trips it early
@pytest.mark.parametrize(
    "option, state, code",
    [
        (3, Cia402State.QUICK_STOP_ACTIVE, 0),  # 0x605A = 6: ramp down, stay powered
        (1, Cia402State.FAULT, 0x8130),
        (2, Cia402State.SWITCH_ON_DISABLED, 0),
    ],
)
def test_heartbeat_loss_reacts_per_6007_and_sends_emcy_8130(
    sim_factory, virtual_channel, raw, option, state, code
):
    h = sim_factory("virtual", virtual_channel, config=DATA / "sim_paper.yaml")
    configure_cst_pdos(h)
    h.sdo_download(0x6007, 0, struct.pack("<h", option))
    h.sdo_download(0x1016, 1, struct.pack("<I", (0x7F << 16) | 50))
    raw.send(0x77F, b"\x05")  # monitoring starts with the first heartbeat
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    enable(raw, 500)
    raw.send(0x77F, b"\x05")
    for _ in range(20):  # 20 cycles with the heartbeat, then silence
        raw.send(0x201, codec.encode_rpdo1(0x0F, 500, 0))
        raw.sync()
    raw.send(0x77F, b"\x05")
    raw.drain()
    emcy = raw.wait_for(0x81, timeout_s=1.0)
    assert emcy is not None
    frame = codec.decode_emcy(emcy.data)
    assert frame.code == 0x8130 and frame.register & 0x10
    for _ in range(500):  # lockstep: the ramp runs on SYNC
        raw.send(codec.COB_SYNC)
        time.sleep(0.001)
    time.sleep(0.05)
    assert decode_statusword(h.sdo_u(0x6041, 0)) is state
    assert h.sdo_u(0x603F, 0) == code
    assert h.drive.nmt_state is codec.NmtState.PRE_OPERATIONAL  # 0x1029:01 = 0


def test_quick_stop_takes_over_the_applied_torque_without_a_jump(sim_factory, virtual_channel, raw):
    """The stop ramp's velocity loop starts from the torque being applied (bumpless): a load held
    at standstill (here the arm pressed onto its lower end stop) keeps its torque, instead of
    losing it while the loop's integral builds up (an arm held against gravity would drop)."""
    h = sim_factory(
        "virtual", virtual_channel, config=DATA / "sim_paper.yaml", theta0_rad=-0.7, theta_min_rad=-0.7
    )
    configure_cst_pdos(h)
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    enable(raw, -300)
    for _ in range(20):
        raw.send(0x201, codec.encode_rpdo1(0x0F, -300, 0))
        raw.sync()
    i_before = h.drive.current_a
    assert i_before < -0.5 and abs(h.drive.plant.dtheta_rad_s) < 1e-9  # at rest, pressing down
    raw.send(0x201, codec.encode_rpdo1(0x02, -300, 0))  # quick stop command
    for _ in range(50):
        raw.sync()
    assert decode_statusword(h.sdo_u(0x6041, 0)) is Cia402State.QUICK_STOP_ACTIVE  # 0x605A = 6: holds
    assert h.drive.current_a == pytest.approx(i_before, rel=0.02)


def test_injected_overcurrent_and_encoder_faults_and_reset(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel, config=DATA / "sim_paper.yaml")
    configure_cst_pdos(h)
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    enable(raw, 400)
    raw.drain()
    h.sdo_download(0x5F00, 6, struct.pack("<H", 0x2310))
    emcy = codec.decode_emcy(raw.wait_for(0x81).data)
    assert emcy.code == 0x2310 and emcy.register == 0x03
    sw, _, _ = codec.decode_tpdo1(raw.sync()[0x181])
    assert decode_statusword(sw) is Cia402State.FAULT
    assert h.sdo_u(0x603F, 0) == 0x2310 and h.sdo_u(0x1001, 0) == 0x03
    assert h.sdo_u(0x1003, 0) == 1 and h.sdo_u(0x1003, 1) == 0x2310
    assert h.drive.current_a == 0.0
    raw.send(0x201, codec.encode_rpdo1(0x80, 0, 0))  # fault reset: rising edge of bit 7
    raw.sync()
    raw.drain()
    sw, _, _ = codec.decode_tpdo1(raw.sync()[0x181])
    assert decode_statusword(sw) is Cia402State.SWITCH_ON_DISABLED
    assert h.sdo_u(0x603F, 0) == 0
    # encoder fault: position frozen while in fault
    enable(raw, 0)
    h.sdo_download(0x5F00, 6, struct.pack("<H", 0x7320))
    p1 = codec.decode_tpdo1(raw.sync()[0x181])
    for _ in range(50):
        got = raw.sync()
    p2 = codec.decode_tpdo1(got[0x181])
    assert decode_statusword(p2[0]) is Cia402State.FAULT and p1[1] == p2[1]
    assert abs(h.drive.plant.theta_rad) > 0.0  # while the arm itself moved (gravity)


def test_silence_drop_and_corruption_injection(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel, config=DATA / "sim_paper.yaml")
    configure_cst_pdos(h)
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    assert len(raw.sync()) == 2
    h.sdo_download(0x5F00, 5, struct.pack("<I", 300))  # answered, then silent for 300 ms
    time.sleep(0.02)
    assert raw.sync(0.1) == {}
    time.sleep(0.35)
    assert len(raw.sync()) == 2
    h.sdo_download(0x5F00, 1, struct.pack("<H", 1000))
    assert raw.sync(0.1) == {}
    h.sdo_download(0x5F00, 1, struct.pack("<H", 0))
    h.sdo_download(0x5F00, 3, struct.pack("<H", 1000))
    got = raw.sync()
    assert got and all(len(d) == 7 for d in got.values())  # one byte short: a decoder must refuse
    h.sdo_download(0x5F00, 3, struct.pack("<H", 0))
    counters = [h.sdo_u(0x5F01, i) for i in range(1, 11)]
    assert counters[5] >= 2 and counters[6] >= 2  # dropped, corrupted


def test_garbage_is_counted_never_fatal(sim_factory, virtual_channel, raw):
    h = sim_factory("virtual", virtual_channel)
    configure_cst_pdos(h)
    raw.send(0x000, codec.encode_nmt(codec.NmtCommand.START, N))
    time.sleep(0.02)
    raw.drain()
    garbage = [
        (0x201, b"\x0f"),  # RPDO too short -> EMCY 0x8210
        (0x080, b"\x01\x02\x03"),  # SYNC with 3 bytes
        (0x601, b"\x40\x00"),  # SDO of 2 bytes
        (0x601, b"\xff" * 8),  # unknown SDO command specifier -> abort, not a crash
        (0x77F, b""),  # heartbeat without a state
        (0x000, b"\x99\x01"),  # unknown NMT command
        (0x123, b"\x00" * 8),  # not ours
    ]
    for cob, data in garbage:
        raw.send(cob, data)
    raw.send(0x201, b"", is_remote_frame=True)
    raw.bus.send(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01", is_extended_id=True))
    emcy = raw.wait_for(0x81)
    assert emcy is not None and codec.decode_emcy(emcy.data).code == 0x8210
    time.sleep(0.05)
    c = h.drive.counters
    assert c.rx_malformed >= 3 and c.rx_ignored >= 3
    assert h.sdo_u(0x1000, 0) == 0x00020192  # still serving
    assert len(raw.sync()) == 2


@pytest.mark.multiprocess
def test_sim_drive_process_over_udp_multicast(sim_factory, mcast_group):
    from hil.service.sim_launcher import stop_process

    h = sim_factory("udp_multicast", mcast_group, config=DATA / "sim_paper.yaml")
    assert h.sdo_u(0x1018, 1) == 0xFB
    h.sdo_download(0x5F00, 6, struct.pack("<H", 0x1234))
    assert h.sdo_u(0x5F00, 6) == 0x1234
    assert stop_process(h.proc) == 0


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_a_send_that_times_out_is_retried_in_lockstep_and_dropped_in_real_time(
    sim_factory: Any, virtual_channel: str, lockstep: bool
) -> None:
    """A udp_multicast send blocks while the host's receivers are behind. In lockstep a lost
    TPDO is an answer the master waits for until its lockstep timeout (seen: 'no TPDO from the
    drive for 10.000 s' after one 'transmit of 0x181 failed'), so the drive retries, as a CAN
    controller retransmits; in real time it drops the late frame and its physics goes on."""
    drive = sim_factory("virtual", virtual_channel, lockstep=lockstep).drive
    bus = drive._bus
    real_send = bus.send
    sent: list[int] = []
    timeouts = {"left": 3}

    def send(msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == 0x7E5 and timeouts["left"] > 0:
            timeouts["left"] -= 1
            raise can.CanTimeoutError()
        sent.append(msg.arbitration_id)
        real_send(msg, timeout)

    bus.send = send
    try:
        ok = drive._tx(0x7E5, bytes(8))
    finally:
        bus.send = real_send
    c = drive.counters
    if lockstep:
        assert ok and sent == [0x7E5]
        assert (c.tx_retries, c.tx_errors) == (3, 0)
    else:
        assert not ok and sent == []
        assert (c.tx_retries, c.tx_errors) == (0, 1)
