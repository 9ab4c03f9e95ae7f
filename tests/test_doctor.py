"""``hil doctor``: the report here (no AF_CAN), the interface judged from real ``ip -json`` records,
the drive probe against canopen's own LocalNode serving the EPOS4 DCF on a virtual bus, and proof
on the wire that the doctor sends nothing but SDO upload requests."""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import canopen
import pytest

from hil.cli import main
from hil.commissioning.doctor import (
    Check,
    DoctorOptions,
    DriveExpectation,
    Status,
    af_can_available,
    assess_can_link,
    check_drive,
    exit_code,
    options_from_config,
    parse_cpu_list,
    run_checks,
)
from hil.errors import ConfigError

DCF = Path(__file__).resolve().parent.parent / "drivers" / "data" / "maxon-epos4-50-15-node1.dcf"
EPOS4_IDENTITY = dict(vendor_id=0xFB, product_code=0x65520000, revision_number=0x01700000)


def _by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


# -- here: no AF_CAN --------------------------------------------------------------------------


def test_af_can_line_matches_the_kernel(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "can0.yaml"
    cfg.write_text("bus:\n  interface: socketcan\n  channel: can0\n  bitrate_bps: 1000000\n")
    rc = main(["doctor", "--config", str(cfg), "--json", "--no-clock-sample"])
    rep = json.loads(capsys.readouterr().out)
    lines = {c["name"]: c for c in rep["checks"]}
    ok, _ = af_can_available()
    if ok:
        assert lines["kernel: AF_CAN"]["status"] == "PASS"
    else:  # this CI machine: red, with the fix, and the drive is not probed
        line = lines["kernel: AF_CAN"]
        assert line["status"] == "FAIL" and "errno 97" in line["detail"]
        assert "tools/uml-vcan.sh" in line["fix"] and "can-raw" in line["fix"]
        assert lines["drive"]["status"] == "SKIP"
        assert rc == 1 and rep["ok"] is False


@pytest.mark.skipif(
    af_can_available()[0], reason="this kernel has AF_CAN; the no-AF_CAN report is tested on CI machines"
)
def test_text_report_without_colour_says_fail_and_fix(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["doctor", "--no-clock-sample"]) == 1
    out = capsys.readouterr().out
    assert "\x1b[" not in out  # not a terminal: no colour codes, the words carry the meaning
    assert "FAIL kernel: AF_CAN" in out and "fix:" in out and "NOT READY" in out
    assert "PASS python: canopen" in out


def test_udp_config_does_not_need_af_can(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "udp.yaml"
    cfg.write_text(
        f"bus:\n  interface: udp_multicast\n  channel: 239.255.{uuid.uuid4().int % 250}.{uuid.uuid4().int % 250 + 1}\n"
    )
    main(["doctor", "--config", str(cfg), "--json", "--no-clock-sample"])
    lines = {c["name"]: c for c in json.loads(capsys.readouterr().out)["checks"]}
    assert lines["kernel: AF_CAN"]["status"] in ("PASS", "WARN")
    assert lines["udp_multicast: open"]["status"] in ("PASS", "FAIL")
    if lines["udp_multicast: open"]["status"] == "FAIL":
        assert "224.0.0.0/4" in lines["udp_multicast: open"]["fix"]


def test_bad_config_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("bus:\n  interface: carrier-pigeon\n")
    assert main(["doctor", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert "bus.interface" in err and "socketcan" in err and str(cfg) in err
    with pytest.raises(ConfigError, match="drive.node_id"):
        cfg.write_text("drive:\n  node_id: 300\n")
        options_from_config(cfg)


def test_parse_cpu_list() -> None:
    assert parse_cpu_list("") == set()
    assert parse_cpu_list("1,3-5\n") == {1, 3, 4, 5}
    with pytest.raises(ValueError):
        parse_cpu_list("x")


def test_isolated_cpu_not_isolated_is_warned() -> None:
    checks = _by_name(run_checks(DoctorOptions(cpus=(0,), socket_group=""), clock_samples=0))
    iso = Path("/sys/devices/system/cpu/isolated").read_text().strip()
    if "0" not in parse_cpu_list(iso):
        assert (
            checks["rt: isolated CPU"].status is Status.WARN
            and "isolcpus=0" in checks["rt: isolated CPU"].fix
        )


# -- the interface, from real `ip -details -json link show` records ---------------------------


def _can_link(**info: Any) -> dict[str, Any]:
    data = {
        "state": "ERROR-ACTIVE",
        "berr_counter": {"tx": 0, "rx": 0},
        "restart_ms": 100,
        "bittiming": {"bitrate": 1000000, "sample_point": "0.875", "tq": 12, "prop_seg": 29},
    }
    xstats = info.pop(
        "xstats", {"restarts": 0, "bus_error": 0, "error_warning": 0, "error_passive": 0, "bus_off": 0}
    )
    txqlen = info.pop("txqlen", 1000)
    flags = info.pop("flags", ["NOARP", "UP", "LOWER_UP", "ECHO"])
    data.update(info)
    return {
        "ifindex": 3,
        "ifname": "can0",
        "flags": flags,
        "mtu": 16,
        "qdisc": "pfifo_fast",
        "operstate": "UP",
        "txqlen": txqlen,
        "link_type": "can",
        "linkinfo": {"info_kind": "can", "info_data": data, "info_xstats": xstats},
    }


def _assess(link: dict[str, Any], restart_ms: int | None = 100) -> dict[str, Check]:
    return _by_name(
        assess_can_link(link, ifname="can0", bitrate_bps=1_000_000, restart_ms=restart_ms, min_txqueuelen=100)
    )


def test_healthy_can0_all_pass() -> None:
    checks = _assess(_can_link())
    assert {c.status for c in checks.values()} == {Status.PASS}, checks
    assert "1000000" in checks["can0: bitrate"].detail


@pytest.mark.parametrize(
    "change,line,status,fix_has",
    [
        (dict(state="BUS-OFF"), "can0: bus state", Status.FAIL, "termination"),
        (
            dict(state="ERROR-PASSIVE", berr_counter={"tx": 136, "rx": 0}),
            "can0: error counters",
            Status.FAIL,
            "120 Ohm",
        ),
        (
            dict(state="ERROR-WARNING", berr_counter={"tx": 0, "rx": 100}),
            "can0: bus state",
            Status.WARN,
            "120 Ohm",
        ),
        (dict(berr_counter={"tx": 5, "rx": 0}), "can0: error counters", Status.WARN, "termination"),
        (dict(bittiming={"bitrate": 500000}), "can0: bitrate", Status.FAIL, "--bitrate 1000000"),
        (dict(restart_ms=0), "can0: restart-ms", Status.WARN, "--restart-ms 100"),
        (dict(restart_ms=500), "can0: restart-ms", Status.WARN, "--restart-ms 100"),
        (dict(txqlen=10), "can0: txqueuelen", Status.WARN, "--txqueuelen 1000"),
        (dict(flags=["NOARP", "ECHO"], state="STOPPED"), "can0: up", Status.FAIL, "can0-setup.sh"),
        (dict(xstats={"bus_off": 2, "restarts": 2}), "can0: error history", Status.WARN, "termination"),
    ],
)
def test_unhealthy_can0(change: dict[str, Any], line: str, status: Status, fix_has: str) -> None:
    checks = _assess(_can_link(**change))
    assert checks[line].status is status, checks[line]
    assert fix_has in checks[line].fix
    assert exit_code(checks.values()) == (1 if any(c.status is Status.FAIL for c in checks.values()) else 0)


def test_vcan_and_non_can_links() -> None:
    vcan = {
        "ifindex": 5,
        "ifname": "vcan0",
        "flags": ["NOARP", "UP", "LOWER_UP"],
        "operstate": "UNKNOWN",
        "txqlen": 1000,
        "link_type": "can",
        "linkinfo": {"info_kind": "vcan"},
    }
    checks = _by_name(
        assess_can_link(vcan, ifname="vcan0", bitrate_bps=1_000_000, restart_ms=100, min_txqueuelen=100)
    )
    assert checks["vcan0: up"].status is Status.PASS and checks["vcan0: bit timing"].status is Status.PASS
    eth = {"ifname": "eth0", "flags": ["UP"], "link_type": "ether", "linkinfo": {}}
    checks = assess_can_link(eth, ifname="eth0", bitrate_bps=None, restart_ms=None, min_txqueuelen=100)
    assert checks[0].status is Status.FAIL and "not a CAN interface" in checks[0].detail


# -- the drive: canopen's LocalNode with the EPOS4 DCF on a virtual bus ------------------------


class FakeLessDrive:
    """A real CANopen slave (canopen.LocalNode with the shipped EPOS4 DCF) on a virtual bus, plus a
    bus sniffer recording every frame on the channel and every SDO download the slave receives."""

    def __init__(self, channel: str, node_id: int = 1, heartbeat_ms: int = 0) -> None:
        self.channel = channel
        self.node_id = node_id
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = canopen.LocalNode(node_id, canopen.import_od(str(DCF), node_id))
        self.net.add_node(self.node)
        self.writes: list[tuple[int, int, bytes]] = []
        self.node.add_write_callback(
            lambda index, subindex, od, data: self.writes.append((index, subindex, bytes(data)))
        )
        self.node.nmt.state = "PRE-OPERATIONAL"
        if heartbeat_ms:
            self.node.set_data(0x1017, 0, heartbeat_ms.to_bytes(2, "little"), check_writable=False)
            self.node.nmt.start_heartbeat(heartbeat_ms)
        self.writes.clear()
        self.sniffer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.sniffer, [self.frames.append], timeout=0.05)

    def close(self) -> None:
        self.notifier.stop()
        self.sniffer.shutdown()
        self.node.nmt.stop_heartbeat()
        self.net.disconnect()


@pytest.fixture
def drive() -> Iterator[FakeLessDrive]:
    d = FakeLessDrive(f"doctor-{uuid.uuid4().hex}")
    try:
        yield d
    finally:
        d.close()


def _opts(channel: str, **exp: Any) -> DoctorOptions:
    from drivers.base import BusConfig

    return DoctorOptions(
        bus=BusConfig(interface="virtual", channel=channel),
        drive=DriveExpectation(node_id=exp.pop("node_id", 1), **exp),
        heartbeat_timeout_s=0.3,
        sdo_timeout_s=0.3,
    )


def _assert_only_sdo_uploads(d: FakeLessDrive, node_id: int = 1) -> None:
    node_side = {0x580 + d.node_id, 0x700 + d.node_id}
    sent_by_doctor = [m for m in d.frames if m.arbitration_id not in node_side]
    assert sent_by_doctor, "the doctor sent nothing: the sniffer is not working"
    assert {m.arbitration_id for m in sent_by_doctor} == {0x600 + node_id}
    # SDO client command specifiers: 0x40 initiate upload, 0x60/0x70 upload segment, 0x80 abort.
    assert {m.data[0] & 0xF0 for m in sent_by_doctor} <= {0x40, 0x60, 0x70, 0x80}
    assert d.writes == []


def test_drive_green_with_epos4_dictionary_and_read_only(tmp_path: Path) -> None:
    d = FakeLessDrive(f"doctor-{uuid.uuid4().hex}", heartbeat_ms=50)
    try:
        state_before = d.node.nmt.state
        checks = _by_name(check_drive(_opts(d.channel, **EPOS4_IDENTITY)))
        for name in ("device type", "identity 0x1018", "mode 10 (CST)", "heartbeat", "CiA 402 state"):
            assert checks[f"drive node 1: {name}"].status is Status.PASS, checks[f"drive node 1: {name}"]
        assert "PRE-OPERATIONAL" in checks["drive node 1: heartbeat"].detail
        assert "0x000003A5" in checks["drive node 1: mode 10 (CST)"].detail
        assert (
            "switch on disabled" in checks["drive node 1: CiA 402 state"].detail
            or checks["drive node 1: CiA 402 state"].status is Status.PASS
        )
        _assert_only_sdo_uploads(d)
        assert d.node.nmt.state == state_before
    finally:
        d.close()


def test_drive_identity_mismatch_is_red(drive: FakeLessDrive) -> None:
    checks = _by_name(check_drive(_opts(drive.channel, vendor_id=0xFB, product_code=0x12345678)))
    line = checks["drive node 1: identity 0x1018"]
    assert line.status is Status.FAIL and "product_code 0x12345678" in line.detail and line.fix
    _assert_only_sdo_uploads(drive)


def test_drive_without_cst_is_red(drive: FakeLessDrive) -> None:
    drive.node.set_data(0x6502, 0, (933 & ~(1 << 9)).to_bytes(4, "little"), check_writable=False)
    drive.writes.clear()
    checks = _by_name(check_drive(_opts(drive.channel, **EPOS4_IDENTITY)))
    assert checks["drive node 1: mode 10 (CST)"].status is Status.FAIL
    assert exit_code(checks.values()) == 1


def test_drive_without_heartbeat_producer_is_a_warning(drive: FakeLessDrive) -> None:
    checks = _by_name(check_drive(_opts(drive.channel, **EPOS4_IDENTITY)))
    hb = checks["drive node 1: heartbeat"]
    assert hb.status is Status.WARN and "0x1017 = 0" in hb.detail and "EPOS Studio" in hb.fix
    assert checks["drive node 1: EPOS4 settings"].status is Status.PASS
    assert exit_code(checks.values()) == 0


def test_no_drive_at_that_node_is_red(drive: FakeLessDrive) -> None:
    checks = check_drive(_opts(drive.channel, node_id=5))
    assert len(checks) == 1 and checks[0].status is Status.FAIL
    assert "node ID" in checks[0].fix and "0x705" in checks[0].fix
    sent = [m for m in drive.frames if m.arbitration_id not in (0x581, 0x701)]
    assert {m.arbitration_id for m in sent} == {0x605}
    assert {m.data[0] & 0xF0 for m in sent} <= {0x40, 0x80}


def test_drive_in_fault_reports_code(drive: FakeLessDrive) -> None:
    drive.node.set_data(0x6041, 0, (0x0208).to_bytes(2, "little"), check_writable=False)
    drive.node.set_data(0x603F, 0, (0x8130).to_bytes(2, "little"), check_writable=False)
    drive.writes.clear()
    line = _by_name(check_drive(_opts(drive.channel, **EPOS4_IDENTITY)))["drive node 1: CiA 402 state"]
    assert line.status is Status.WARN and "fault" in line.detail and "0x8130" in line.detail
    _assert_only_sdo_uploads(drive)


def test_options_from_config_use_the_owners_parsers(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "bus:\n  interface: socketcan\n  channel: can0\n  bitrate_bps: 500000\n"
        "drive:\n  driver: cia402\n  node_id: 3\n  expected_product_code: 0x12345678\n  counts_per_motor_rev: 4096\n"
        "loop:\n  realtime:\n    priority: 70\n    cpus: [1]\n"
    )
    opts = options_from_config(cfg, restart_ms=200)
    assert opts.bus.bitrate_bps == 500000 and opts.restart_ms == 200
    assert opts.drive == DriveExpectation(
        node_id=3,
        vendor_id=0xFB,
        product_code=0x12345678,
        counts_per_motor_rev=4096,
        producer_heartbeat_s=0.1,
        vendor="epos4",
    )
    assert opts.rt_priority == 70 and opts.cpus == (1,)
    cfg.write_text("drive:\n  driver: cia402\n  node_id: 1\n  gear_ration: 13\n")
    with pytest.raises(ConfigError, match="gear_ration"):
        options_from_config(cfg)


def test_motor_data_compared_with_config(drive: FakeLessDrive) -> None:
    opts = _opts(drive.channel, **EPOS4_IDENTITY, counts_per_motor_rev=3200)
    line = _by_name(check_drive(opts))["drive node 1: motor data"]
    assert line.status is Status.PASS and "107746 uNm/A" in line.detail and "3200 counts" in line.detail
    opts = _opts(drive.channel, **EPOS4_IDENTITY, counts_per_motor_rev=4096)
    line = _by_name(check_drive(opts))["drive node 1: motor data"]
    assert line.status is Status.FAIL and "counts_per_motor_rev" in line.fix
    _assert_only_sdo_uploads(drive)


@pytest.mark.socketcan
@pytest.mark.multiprocess
def test_green_on_vcan_with_the_simulated_drive_and_nothing_changed(
    require_socketcan: str, tmp_path: Path
) -> None:
    """Inside user-mode-linux (tools/uml-vcan.sh): vcan0 + `hil sim-drive` in another process."""
    from hil.service.sim_launcher import start_sim_drive_process, stop_process

    ch = require_socketcan
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text("sim:\n  producer_heartbeat_ms: 50\n")
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(
        f"bus:\n  interface: socketcan\n  channel: {ch}\n  bitrate_bps: 1000000\n"
        "drive:\n  driver: cia402\n  node_id: 1\n"
    )
    proc = start_sim_drive_process(sim_cfg, interface="socketcan", channel=ch, ready_timeout_s=30.0)
    try:
        watched = [
            (0x1017, 0),
            (0x1016, 1),
            (0x6060, 0),
            (0x6041, 0),
            (0x1800, 1),
            (0x1A00, 0),
            (0x1600, 1),
            (0x6007, 0),
        ]

        def snapshot() -> tuple[list[bytes], str]:
            net = canopen.Network()
            net.connect(interface="socketcan", channel=ch)
            try:
                node = canopen.RemoteNode(1, canopen.ObjectDictionary())
                net.add_node(node)
                node.sdo.RESPONSE_TIMEOUT = 2.0
                values = [bytes(node.sdo.upload(i, s)) for i, s in watched]
                return values, node.nmt.wait_for_heartbeat(timeout=2.0)
            finally:
                net.disconnect()

        before = snapshot()
        opts = options_from_config(cfg, heartbeat_timeout_s=2.0)
        opts = DoctorOptions(**{**opts.__dict__, "sdo_timeout_s": 2.0})
        checks = _by_name(run_checks(opts, clock_samples=0))
        for name in (f"{ch}: exists", f"{ch}: up", f"{ch}: bit timing", "kernel: AF_CAN", "kernel: CAN_BCM"):
            assert checks[name].status is Status.PASS, checks[name]
        for name in (
            "device type",
            "identity 0x1018",
            "mode 10 (CST)",
            "heartbeat",
            "CiA 402 state",
            "motor data",
        ):
            assert checks[f"drive node 1: {name}"].status is Status.PASS, checks[f"drive node 1: {name}"]
        assert snapshot() == before  # object dictionary and NMT state unchanged
        assert proc.poll() is None
    finally:
        stop_process(proc)


# -- the systemd unit against the config (hil.config.unitfile) ----------------------------------------

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_UNIT = ROOT / "config" / "systemd" / "rehab-hil.service"
LAB_CONFIG = ROOT / "config" / "epos4-can0.yaml"


def _contradicting_config(tmp_path: Path) -> Path:
    """The lab config as it shipped before issue 13: priority 50, CPU 1, no memory lock."""
    text = LAB_CONFIG.read_text()
    for old, new in (
        ("priority: 80 ", "priority: 50 "),
        ("cpus: [2] ", "cpus: [1] "),
        ("lock_memory: true ", "lock_memory: false "),
    ):
        assert old in text
        text = text.replace(old, new, 1)
    cfg = tmp_path / "old-lab.yaml"
    cfg.write_text(text)
    return cfg


def test_doctor_names_every_unit_difference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _contradicting_config(tmp_path)
    rc = main(
        ["doctor", "--config", str(cfg), "--unit-file", str(SHIPPED_UNIT), "--json", "--no-clock-sample"]
    )
    rep = json.loads(capsys.readouterr().out)
    lines = {c["name"]: c for c in rep["checks"] if c["name"].startswith("unit:")}
    assert set(lines) == {
        "unit: CPUSchedulingPriority",
        "unit: CPUAffinity",
        "unit: isolcpus",
        "unit: LimitMEMLOCK",
    }
    assert all(c["status"] == "FAIL" for c in lines.values()) and rc == 1
    assert (
        "CPUSchedulingPriority=80 but config loop.realtime.priority = 50"
        in lines["unit: CPUSchedulingPriority"]["detail"]
    )
    assert "CPUAffinity=2 but config loop.realtime.cpus = [1]" in lines["unit: CPUAffinity"]["detail"]
    assert "isolcpus=2 nohz_full=2 rcu_nocbs=2" in lines["unit: isolcpus"]["detail"]
    assert (
        "LimitMEMLOCK=infinity but config loop.realtime.lock_memory = false"
        in lines["unit: LimitMEMLOCK"]["detail"]
    )
    assert "--print-unit" in lines["unit: CPUAffinity"]["fix"]


def test_doctor_unit_agrees_with_the_shipped_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    main(
        [
            "doctor",
            "--config",
            str(LAB_CONFIG),
            "--unit-file",
            str(SHIPPED_UNIT),
            "--json",
            "--no-clock-sample",
        ]
    )
    rep = json.loads(capsys.readouterr().out)
    lines = [c for c in rep["checks"] if c["name"].startswith("unit:")]
    assert [(c["name"], c["status"]) for c in lines] == [("unit: settings", "PASS")]


def test_print_unit_regenerates_a_unit_that_then_agrees(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _contradicting_config(tmp_path)
    assert main(["doctor", "--config", str(cfg), "--print-unit"]) == 0
    unit = tmp_path / "rehab-hil.service"
    unit.write_text(capsys.readouterr().out)
    text = unit.read_text()
    assert "CPUSchedulingPriority=50\n" in text and "CPUAffinity=1\n" in text and "LimitMEMLOCK" not in text
    assert "isolcpus=1 nohz_full=1 rcu_nocbs=1" in text
    main(["doctor", "--config", str(cfg), "--unit-file", str(unit), "--json", "--no-clock-sample"])
    rep = json.loads(capsys.readouterr().out)
    assert [c["status"] for c in rep["checks"] if c["name"].startswith("unit:")] == ["PASS"]


def test_device_node_adapter_against_private_devices(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "pcan.yaml"
    cfg.write_text(
        LAB_CONFIG.read_text()
        .replace("interface: socketcan ", "interface: pcan ", 1)
        .replace("channel: can0 ", "channel: PCAN_USBBUS1 ", 1)
    )
    main(["doctor", "--config", str(cfg), "--unit-file", str(SHIPPED_UNIT), "--json", "--no-clock-sample"])
    rep = json.loads(capsys.readouterr().out)
    lines = {c["name"]: c for c in rep["checks"]}
    assert lines["unit: PrivateDevices"]["status"] == "FAIL"
    assert "PrivateDevices=no" in lines["unit: PrivateDevices"]["fix"]
    # the vendor library is not installed here: a FAIL line naming it, not a traceback
    line = lines["pcan:PCAN_USBBUS1: open"]
    assert line["status"] == "FAIL" and "PCAN-Basic" in line["fix"] and "peak_usb" in line["fix"]
    assert main(["doctor", "--config", str(cfg), "--print-unit"]) == 0
    assert "PrivateDevices=no\n" in capsys.readouterr().out
