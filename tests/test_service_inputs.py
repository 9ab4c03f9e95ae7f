"""Issue 10 at the service level: garbage on the bus, a second producer of a COB-ID, and a dead
control-server thread. Lockstep against the simulated drive, so every run is the same."""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Any

import can
import pytest
import yaml

from hil.config import compose_service_config
from hil.control import ControlClient
from hil.safety import SupervisorState as S
from hil.service import HilService


def make_cfg(channel: str, tmp_path: Path, **sections: dict[str, Any]) -> Any:
    doc: dict[str, Any] = {
        "bus": {"interface": "virtual", "channel": channel},
        "drive": {"driver": "cia402", "drive_heartbeat_timeout_s": 1.0},
        "loop": {"mode": "lockstep"},
        "exercise": {"autostart": True, "amplitude_rad": 0.4, "period_s": 2.0, "centre_rad": 0.3},
        "telemetry": {"data_dir": str(tmp_path / "data"), "record": False},
        "control": {"enabled": False},
        "safety": {"rom_min_rad": -0.7},
    }
    for k, v in sections.items():
        doc[k] = {**doc.get(k, {}), **v}
    return compose_service_config(doc, source="test")


def _manual(svc: HilService, n: int) -> None:
    loop = svc.loop
    for _ in range(n):
        loop.wait_next()
        svc._tick()
        loop.tick_done()


def _start_manual(svc: HilService) -> None:
    svc.open()
    svc.sup.reset(0.0)
    svc.loop.start()


@pytest.mark.multiprocess
def test_garbage_datagrams_on_the_bus_are_counted_and_only_a_flood_faults(sim_factory: Any, mcast_group: str,
                                                                         tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """One undecodable UDP datagram on the bus's group and port (any local process can send one)
    raised CanOperationError out of drive.poll and ended the service with a traceback."""
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    port = random.randrange(20000, 60000)
    bus = {"interface": "udp_multicast", "channel": mcast_group, "port": port}
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text(yaml.safe_dump({"bus": bus, "sim": {"theta0_rad": -0.7, "theta_min_rad": -0.7}}))
    sim_factory("udp_multicast", mcast_group, config=sim_cfg, lockstep=True)
    svc = HilService(make_cfg("unused", tmp_path, bus=bus), install_signal_handlers=False)
    attacker = can.Bus(interface="udp_multicast", channel=mcast_group, port=port, receive_own_messages=False)
    try:
        _start_manual(svc)
        _manual(svc, 1500)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        for _ in range(5):
            attacker._multicast.send(b"\x00not a python-can message")  # the raw datagram
        samples = svc.drive.state.sample_index
        _manual(svc, 300)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.drive.rx_errors == 5 and svc.drive.bus_ok
        assert svc.drive.duplicate_frames == 0  # our own echoes (udp_multicast) are not a second producer
        assert svc.drive.state.sample_index == samples + 300  # the simulated drive survived them too
        snap = svc.snapshot()["bus"]
        assert snap["rx_errors"] == 5 and snap["bus_ok"] is True
        # sustained: past drive.bus_error_limit_per_s (20) within a second, the supervisor faults
        for _ in range(40):
            attacker._multicast.send(b"\xff" * 7)
        _manual(svc, 20)
        assert svc.sup.state is S.FAULT and "bus" in svc.sup.reason_text().lower()
        assert "receive errors" in svc.drive.bus_fault_text
        assert svc.summary()["bus_health"]["rx_errors"] == 45
    finally:
        attacker.shutdown()
        svc.close()


@pytest.mark.multiprocess
def test_a_second_producer_of_tpdo1_faults(sim_factory: Any, virtual_channel: str, tmp_path: Path) -> None:
    """A second node sending the drive's TPDO1 COB-ID was accepted without notice."""
    sim_factory("virtual", virtual_channel, lockstep=True, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(make_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    rogue = can.Bus(interface="virtual", channel=virtual_channel, receive_own_messages=False)
    try:
        _start_manual(svc)
        _manual(svc, 1500)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        frame = can.Message(arbitration_id=0x181, data=bytes.fromhex("3700000000000000"), is_extended_id=False)
        for _ in range(10):
            rogue.send(frame)
            _manual(svc, 1)
        assert svc.sup.state is S.FAULT, svc.sup.reason_text()
        assert svc.drive.duplicate_frames >= 3
        assert "0x181" in svc.drive.bus_fault_text and "more TPDO1 frames than SYNCs" in svc.drive.bus_fault_text
    finally:
        rogue.shutdown()
        svc.close()


@pytest.mark.multiprocess
def test_a_sync_or_rpdo_from_someone_else_faults(sim_factory: Any, virtual_channel: str, tmp_path: Path) -> None:
    sim_factory("virtual", virtual_channel, lockstep=True, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(make_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    rogue = can.Bus(interface="virtual", channel=virtual_channel, receive_own_messages=False)
    try:
        _start_manual(svc)
        _manual(svc, 1500)
        assert svc.sup.state is S.EXERCISING
        for _ in range(3):
            rogue.send(can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False))
            _manual(svc, 1)
        assert svc.sup.state is S.FAULT
        assert "0x201" in svc.drive.bus_fault_text
    finally:
        rogue.shutdown()
        svc.close()


@pytest.mark.multiprocess
def test_a_dead_control_server_pauses_the_exercise_and_is_restarted(sim_factory: Any, virtual_channel: str,
                                                                   tmp_path: Path) -> None:
    """The e-stop path died silently: clients connected but got no reply, and the exercise ran on."""
    sim_factory("virtual", virtual_channel, lockstep=True, theta0_rad=-0.7, theta_min_rad=-0.7)
    sock = tmp_path / "run" / "control.sock"
    svc = HilService(make_cfg(virtual_channel, tmp_path, control={"enabled": True, "socket_path": str(sock)}),
                     install_signal_handlers=False)

    class Boom(BaseException):
        pass

    def dies() -> dict:
        raise Boom("the server's own machinery failed")

    try:
        _start_manual(svc)
        _manual(svc, 1500)
        assert svc.sup.state is S.EXERCISING
        good = svc.control._provider
        svc.control._provider = dies
        with ControlClient(sock, timeout_s=2.0) as c:
            c.send("get_status")
            deadline = time.monotonic() + 3
            while svc.control.running and time.monotonic() < deadline:
                time.sleep(0.01)
        assert not svc.control.running
        svc.control._provider = good
        _manual(svc, 1)  # within one tick
        assert svc.sup.state is S.HOLDING and svc.runner.paused
        assert svc.control_deaths == 1 and "control server died" in svc.last_error
        svc._restart_control()  # what housekeeping does off the tick
        assert svc.control.running
        with ControlClient(sock, timeout_s=2.0) as c:
            assert c.request("get_status")["ok"]
            i = c.send("estop")
            deadline = time.monotonic() + 3
            while svc.sup.state is not S.ESTOP and time.monotonic() < deadline:
                _manual(svc, 1)
                time.sleep(0.001)
            assert svc.sup.state is S.ESTOP
            assert c.wait_reply(i)["ok"]
        assert svc.summary()["control_deaths"] == 1
    finally:
        svc.close()
