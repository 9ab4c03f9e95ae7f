"""Issue 10 at the service level: garbage on the bus, a second producer of a COB-ID, and a dead
control-server thread. Lockstep against the simulated drive, so every run is the same."""

from __future__ import annotations

import random
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import pytest
import yaml
from rigs import open_and_start, run_ticks, service_config

from hil.service.control import ControlClient
from hil.service.hilservice import HilService
from hil.service.safety import SupervisorState as S


@pytest.mark.multiprocess
def test_garbage_datagrams_on_the_bus_are_counted_and_only_a_flood_faults(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One undecodable UDP datagram on the bus's group and port (any local process can send one)
    raised CanOperationError out of drive.poll and ended the service with a traceback."""
    monkeypatch.delenv("CAN_CONFIG", raising=False)
    port = random.randrange(20000, 60000)
    bus = {"interface": "udp_multicast", "channel": mcast_group, "port": port}
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text(yaml.safe_dump({"bus": bus, "sim": {"theta0_rad": -0.7, "theta_min_rad": -0.7}}))
    sim_factory("udp_multicast", mcast_group, config=sim_cfg, lockstep=True)
    svc = HilService(service_config("unused", tmp_path, record=False, bus=bus), install_signal_handlers=False)
    attacker = can.Bus(interface="udp_multicast", channel=mcast_group, port=port, receive_own_messages=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        for _ in range(5):
            attacker._multicast.send(b"\x00not a python-can message")  # the raw datagram
        samples = svc.drive.state.sample_index
        run_ticks(svc, 300)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.drive.rx_errors == 5 and svc.drive.bus_ok
        assert svc.drive.duplicate_frames == 0  # our own echoes (udp_multicast) are not a second producer
        assert svc.drive.state.sample_index == samples + 300  # the simulated drive survived them too
        snap = svc.snapshot()["bus"]
        assert snap["rx_errors"] == 5 and snap["bus_ok"] is True
        # sustained: past drive.bus_error_limit_per_s (20) within a second, the supervisor faults
        for _ in range(40):
            attacker._multicast.send(b"\xff" * 7)
        run_ticks(svc, 20)
        assert svc.sup.state is S.FAULT and "bus" in svc.sup.reason_text().lower()
        assert "receive errors" in svc.drive.bus_fault_text
        assert svc.summary()["bus_health"]["rx_errors"] == 45
    finally:
        attacker.shutdown()
        svc.close()


@contextmanager
def _exercising_with_a_rogue(channel: str, tmp_path: Path) -> Iterator[tuple[HilService, can.BusABC]]:
    """The service exercising the arm (1500 ticks in), and a second node on its bus; both closed after."""
    svc = HilService(service_config(channel, tmp_path, record=False), install_signal_handlers=False)
    rogue = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        yield svc, rogue
    finally:
        rogue.shutdown()
        svc.close()


@pytest.mark.multiprocess
def test_a_second_producer_of_tpdo1_faults(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    """A second node sending the drive's TPDO1 COB-ID was accepted without notice."""
    with _exercising_with_a_rogue(virtual_channel, tmp_path) as (svc, rogue):
        frame = can.Message(
            arbitration_id=0x181, data=bytes.fromhex("3700000000000000"), is_extended_id=False
        )
        for _ in range(10):
            rogue.send(frame)
            run_ticks(svc, 1)
        assert svc.sup.state is S.FAULT, svc.sup.reason_text()
        assert svc.drive.duplicate_frames >= 3
        assert (
            "0x181" in svc.drive.bus_fault_text and "more TPDO1 frames than SYNCs" in svc.drive.bus_fault_text
        )


@pytest.mark.multiprocess
def test_a_sync_or_rpdo_from_someone_else_faults(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    with _exercising_with_a_rogue(virtual_channel, tmp_path) as (svc, rogue):
        for _ in range(3):
            rogue.send(can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False))
            run_ticks(svc, 1)
        assert svc.sup.state is S.FAULT
        assert "0x201" in svc.drive.bus_fault_text


@pytest.mark.multiprocess
def test_a_dead_control_server_pauses_the_exercise_and_is_restarted(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """The e-stop path died silently: clients connected but got no reply, and the exercise ran on."""
    sock = tmp_path / "run" / "control.sock"
    svc = HilService(
        service_config(
            virtual_channel, tmp_path, record=False, control={"enabled": True, "socket_path": str(sock)}
        ),
        install_signal_handlers=False,
    )

    class Boom(BaseException):
        pass

    def dies() -> dict:
        raise Boom("the server's own machinery failed")

    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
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
        run_ticks(svc, 1)  # within one tick
        assert svc.sup.state is S.HOLDING and svc.runner.paused
        assert svc.control_deaths == 1 and "control server died" in svc.last_error
        svc._restart_control()  # what housekeeping does off the tick
        assert svc.control.running
        with ControlClient(sock, timeout_s=2.0) as c:
            assert c.request("get_status")["ok"]
            i = c.send("estop")
            deadline = time.monotonic() + 3
            while svc.sup.state is not S.ESTOP and time.monotonic() < deadline:
                run_ticks(svc, 1)
                time.sleep(0.001)
            assert svc.sup.state is S.ESTOP
            assert c.wait_reply(i)["ok"]
        assert svc.summary()["control_deaths"] == 1
    finally:
        svc.close()


# -- storage failures are visible ------------------------------------------------------------------


@pytest.fixture
def tiny_fs(tmp_path: Path):
    """A 2 MB tmpfs (needs CAP_SYS_ADMIN: root here; skipped where mounting is not permitted, and
    the writer-level test below covers ENOSPC through the writer's documented seam)."""
    import subprocess

    d = tmp_path / "tiny"
    d.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=2m,mode=0700", "tmpfs", str(d)], capture_output=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode(errors='replace').strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


@pytest.mark.multiprocess
def test_a_full_disk_reaches_the_snapshot_and_the_summary_and_the_arm_stays_held(
    sim: Any, virtual_channel: str, tmp_path: Path, tiny_fs: Path
) -> None:
    """With the session on a 2 MB tmpfs the writer stopped with ENOSPC after 7 s: one log line,
    nothing in the summary JSON, the snapshot or the dashboard."""
    cfg = service_config(
        virtual_channel,
        tmp_path,
        telemetry={"data_dir": str(tiny_fs), "record": True, "min_free_s": 1.0},
        control={"enabled": True, "socket_path": str(tmp_path / "run" / "c.sock")},
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        with ControlClient(tmp_path / "run" / "c.sock", timeout_s=2.0) as client:
            client.request("subscribe", {"rate_hz": 1.0})
            run_ticks(svc, 1500)
            assert svc.sup.state is S.EXERCISING
            assert svc.snapshot()["recording"]["ok"] is True
            deadline = time.monotonic() + 60
            while svc.writer.error is None and time.monotonic() < deadline:
                run_ticks(svc, 200)
            assert svc.writer.error is not None
            run_ticks(svc, 500)
            rec = svc.snapshot()["recording"]
            assert rec["ok"] is False and rec["errno"] == 28 and "No space left" in rec["error"]
            assert rec["records_lost"] >= 500
            svc._watch_recording()  # what housekeeping does off the tick
            ev = client.wait_for(lambda m: m.get("type") == "event" and m.get("kind") == "recording_failed")
            assert ev["errno"] == 28 and ev["records_lost"] > 0
        assert svc.sup.state is S.EXERCISING  # the recording is lost, the exercise and the arm are not
        summ = svc.summary()["recording"]
        assert summ["ok"] is False and summ["records_lost"] >= rec["records_lost"]
    finally:
        svc.close()


def test_a_session_that_cannot_fit_is_refused_before_it_starts(
    virtual_channel: str, tmp_path: Path, tiny_fs: Path
) -> None:
    from hil.errors import InitializationError

    cfg = service_config(
        virtual_channel, tmp_path, telemetry={"data_dir": str(tiny_fs), "record": True, "min_free_s": 60.0}
    )
    svc = HilService(cfg, install_signal_handlers=False)
    with pytest.raises(InitializationError, match="not enough free space"):
        svc.open()
    svc.close()


def test_a_session_directory_of_another_user_is_refused(virtual_channel: str, tmp_path: Path) -> None:
    import os

    from hil.errors import InitializationError

    data = tmp_path / "data"
    (data / "sessions").mkdir(parents=True)
    os.chown(data / "sessions", 12345, 12345)
    svc = HilService(
        service_config(virtual_channel, tmp_path, telemetry={"data_dir": str(data), "record": True}),
        install_signal_handlers=False,
    )
    with pytest.raises(InitializationError, match="another user"):
        svc.open()
    svc.close()


def test_writer_error_through_the_write_seam(tmp_path: Path) -> None:
    """The same failure without a tmpfs: SessionWriter's documented write_fn seam raises
    ENOSPC after 64 KiB, as a full disk does."""
    import errno
    import os

    from hil.service.telemetry import RecordLayout, SessionWriter, TelemetryRing, default_fields

    budget = [64 * 1024]
    rng = __import__("numpy").random.default_rng(7)  # random rows: compressed chunks stay large

    def full_disk_write(fd: int, data: bytes) -> int:
        if budget[0] <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(len(data), budget[0])
        budget[0] -= n
        return os.write(fd, data[:n])

    layout = RecordLayout(default_fields(("rls",)))
    ring = TelemetryRing(layout, capacity=1024)
    w = SessionWriter(
        tmp_path / "s.rhs", ring, chunk_records=50, chunk_period_s=0.01, write_fn=full_disk_write
    ).start()
    try:
        for i in range(3000):
            row = ring.claim()
            row[:] = rng.random(len(row))
            row[0] = i * 1e-3
            ring.commit()
            if i % 100 == 0:
                time.sleep(0.005)
        deadline = time.monotonic() + 5
        while w.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
        st = w.recording_status()
        assert st["ok"] is False and st["errno"] == errno.ENOSPC
        assert st["records_written"] + st["records_lost"] == 3000
    finally:
        w.close()
