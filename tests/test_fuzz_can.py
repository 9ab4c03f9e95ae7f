"""Property-based (hypothesis): any CAN frame on every COB-ID the driver and the simulated drive
listen to (and any other) is decoded, counted or dropped, never raised out of ``poll`` or out
of the simulated drive's receive loop. Budgets are small for CI."""

from __future__ import annotations

import time
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.base import BusConfig
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from hil.errors import HilTimeoutError

NODE = 1
DRIVER_IDS = [
    0x181,
    0x281,
    0x081,
    0x701,
    0x080,
    0x201,
    0x77F,
]  # TPDO1/2, EMCY, heartbeat, own SYNC/RPDO1/heartbeat
SIM_IDS = [0x000, 0x080, 0x201, 0x601, 0x77F]  # NMT, SYNC, RPDO1, SDO rx, consumer heartbeat

_frames = st.builds(
    lambda cob, data, kind: can.Message(
        arbitration_id=cob,
        data=data,
        is_extended_id=kind == "ext",
        is_remote_frame=kind == "rtr",
        is_error_frame=kind == "err",
    ),
    st.sampled_from(DRIVER_IDS + SIM_IDS) | st.integers(0, 0x7FF),
    st.binary(max_size=8),
    st.sampled_from(["std"] * 8 + ["ext", "rtr", "err"]),
)

_settings = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture
def rig(sim_factory: Any, virtual_channel: str):
    """The real driver, opened against the simulated drive on a virtual bus, plus a rogue node."""
    sim = sim_factory("virtual", virtual_channel, lockstep=True)
    drive = Cia402Drive(
        BusConfig("virtual", virtual_channel),
        Cia402Config(sdo_timeout_s=0.5, drive_heartbeat_timeout_s=2.0),
        period_s=0.001,
        lockstep=True,
    )
    drive.open()
    rogue = can.Bus(interface="virtual", channel=virtual_channel, receive_own_messages=False)
    yield sim, drive, rogue
    rogue.shutdown()
    drive.shutdown()


@_settings
@given(frames=st.lists(_frames, min_size=1, max_size=12))
def test_any_frames_reach_the_driver_and_the_sim_without_an_exception(
    rig: Any, frames: list[can.Message]
) -> None:
    sim, drive, rogue = rig
    for f in frames:
        rogue.send(f)
    drive.send_sync()
    try:
        st = drive.poll(0.5)
    except HilTimeoutError:
        st = (
            drive.state
        )  # the fuzz may have stopped the node (NMT) or garbled its answer: a timeout, not a crash
    assert st.rx_ignored >= 0 and drive.rx_errors >= 0
    assert sim.drive._thread is not None and sim.drive._thread.is_alive(), "the simulated drive's thread died"


def test_the_sim_drive_still_answers_after_the_fuzz(rig: Any) -> None:
    """Sanity of the rig: without garbage the sample arrives, and the sim counts garbage."""
    sim, drive, rogue = rig
    before = sim.drive.counters.rx_ignored
    rogue.send(can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
    drive.send_sync()
    st = drive.poll(1.0)
    assert st.sample_index >= 1
    deadline = time.monotonic() + 2
    while sim.drive.counters.rx_ignored == before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sim.drive.counters.rx_ignored > before
