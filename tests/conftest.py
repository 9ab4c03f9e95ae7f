"""Shared fixtures: leak checks for every test, and simulated drives on unique buses.

- :func:`_no_leaks` (autouse): a test fails if it leaves a python-can bus open or a non-daemon
  thread running (python-can ``test/conftest.py`` style).
- :func:`virtual_channel`, :func:`mcast_group`: a unique virtual channel name / IPv4 multicast
  group per test (several people run the suite on one machine at once).
- :func:`sim_factory`: start a simulated drive in-process (``virtual``) or as a separate process
  (``udp_multicast``, ``socketcan``), stopped at teardown.
- :func:`sim`: the usual simulated drive of the in-process service rig (tests/rigs.py): in-process on
  the test's virtual channel, lockstep, the arm resting on the lower end stop at -0.7 rad.
- :func:`require_socketcan`: skip with the reason when this kernel has no AF_CAN or no vcan0;
  inside ``tools/uml-vcan.sh`` (or with REHAB_HIL_REQUIRE_SOCKETCAN=1) fail instead, so a
  SocketCAN stage can never pass by skipping everything.
"""

from __future__ import annotations

import gc
import itertools
import os
import random
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

DATA = Path(__file__).resolve().parent / "data"
_counter = itertools.count()


def _track_buses() -> weakref.WeakSet[Any]:
    """Every python-can bus created from now on, weakly: ``BusABC.__init__`` registers it (every
    interface calls it). A walk of ``gc.get_objects()`` per test cost 0.1-0.7 s as the heap grew,
    most of the suite's time."""
    buses: weakref.WeakSet[Any] = weakref.WeakSet()
    try:
        import can
    except ImportError:  # pragma: no cover
        return buses
    init = can.BusABC.__init__

    def tracked_init(self: Any, *args: Any, **kwargs: Any) -> None:
        buses.add(self)
        init(self, *args, **kwargs)

    can.BusABC.__init__ = tracked_init  # type: ignore[method-assign]
    return buses


_BUSES = _track_buses()


def _open_buses() -> dict[int, Any]:
    def still_open() -> dict[int, Any]:
        return {id(b): b for b in list(_BUSES) if not getattr(b, "_is_shutdown", True)}

    found = still_open()
    if found:  # an unreachable bus in a reference cycle is not a leak once collected
        gc.collect()
        found = still_open()
    return found


@pytest.fixture(autouse=True)
def _no_leaks(request: pytest.FixtureRequest) -> Iterator[None]:
    """Fail the test if it leaks an open python-can bus or a non-daemon thread."""
    threads_before = set(threading.enumerate())
    buses_before = set(_open_buses())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [
            t for t in threading.enumerate() if t not in threads_before and t.is_alive() and not t.daemon
        ]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    buses = {k: b for k, b in _open_buses().items() if k not in buses_before}
    problems = []
    if leaked:
        problems.append(f"non-daemon thread(s) still running: {[t.name for t in leaked]}")
    if buses:
        problems.append(f"python-can bus(es) not shut down: {[repr(b) for b in buses.values()]}")
        for bus in buses.values():
            bus.shutdown()
    if problems:
        pytest.fail(f"{request.node.nodeid} leaked resources: " + "; ".join(problems), pytrace=False)


def _udp_rcvbuf_errors() -> int | None:
    """The kernel's count of UDP datagrams dropped on a full receive buffer (all sockets)."""
    try:
        lines = [
            ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")
        ]
        return int(lines[1][lines[0].index("RcvbufErrors")])
    except (OSError, ValueError, IndexError):
        return None


@pytest.fixture(autouse=True)
def _udp_drops(request: pytest.FixtureRequest) -> Iterator[None]:
    """Name, in a failed test's report, the UDP datagrams the host dropped while it ran: on
    udp_multicast a dropped SYNC or TPDO stalls a lockstep pair until its timeout."""
    before = _udp_rcvbuf_errors()
    yield
    after = _udp_rcvbuf_errors()
    if before is not None and after is not None and after > before:
        request.node.add_report_section(
            "teardown", "udp", f"{after - before} UDP datagrams dropped on full receive buffers (host-wide)"
        )


@pytest.fixture
def virtual_channel(request: pytest.FixtureRequest) -> str:
    """A virtual-bus channel name nobody else uses."""
    return f"rehab-{os.getpid()}-{next(_counter)}-{random.getrandbits(32):08x}"


@pytest.fixture
def mcast_group() -> str:
    """A random IPv4 multicast group in 239.255.0.0/16 (administratively scoped)."""
    rnd = random.Random(os.getpid() * 1_000_003 + time.monotonic_ns() + next(_counter))
    return f"239.255.{rnd.randint(1, 254)}.{rnd.randint(1, 254)}"


def socketcan_problem(channel: str = "vcan0") -> str | None:
    """Why SocketCAN on ``channel`` cannot be used here, or None if it can."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError) as err:
        return (
            f"this kernel has no AF_CAN ({err}); run these tests inside user-mode-linux: "
            "tools/uml-vcan.sh -- python -m pytest -m socketcan"
        )
    try:
        s.bind((channel,))
    except OSError as err:
        return f"SocketCAN interface {channel} is not available ({err}); create it: ip link add dev {channel} type vcan"
    finally:
        s.close()
    return None


@pytest.fixture
def require_socketcan() -> str:
    """The vcan channel to use; skip (or fail inside uml-vcan.sh) without SocketCAN."""
    channel = os.environ.get("REHAB_HIL_VCAN", "vcan0")
    problem = socketcan_problem(channel)
    if problem:
        if os.environ.get("UML_VCAN_INSIDE") or os.environ.get("REHAB_HIL_REQUIRE_SOCKETCAN") == "1":
            pytest.fail(f"SocketCAN required here but: {problem}")
        pytest.skip(problem)
    return channel


class SimHandle:
    """A running simulated drive (in-process or a process) and how to reach it."""

    def __init__(
        self, interface: str, channel: str, node_id: int, drive: Any = None, proc: Any = None
    ) -> None:
        from drivers.base import BusConfig

        self.bus_config = BusConfig(interface, channel)
        self.node_id = node_id
        self.drive = drive  # SimDrive when in-process
        self.proc = proc  # Popen when a process
        self._network: Any = None
        self._node: Any = None

    def _client(self) -> Any:
        """A separate SDO master on its own bus (opened once, closed by :meth:`stop`)."""
        if self._node is None:
            import canopen

            network = canopen.Network()
            network.NOTIFIER_CYCLE = 0.05  # quick to stop
            network.connect(
                interface=self.bus_config.interface,
                channel=self.bus_config.channel,
                receive_own_messages=False,
            )
            node = canopen.RemoteNode(self.node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = 1.0
            network.add_node(node)
            self._network, self._node = network, node
        return self._node

    def close_client(self) -> None:
        if self._network is not None:
            self._network.disconnect()
            self._network = self._node = None

    def sdo_upload(self, index: int, sub: int) -> bytes:
        """Read an object over SDO from a separate master."""
        return self._client().sdo.upload(index, sub)

    def sdo_download(self, index: int, sub: int, data: bytes) -> None:
        """Write an object over SDO from a separate master."""
        self._client().sdo.download(index, sub, data)

    def sdo_u(self, index: int, sub: int) -> int:
        return int.from_bytes(self.sdo_upload(index, sub), "little")

    def stop(self) -> None:
        self.close_client()
        if self.drive is not None:
            self.drive.stop()
        if self.proc is not None:
            from hil.service.sim_launcher import stop_process

            stop_process(self.proc)


@pytest.fixture
def sim_factory() -> Iterator[Callable[..., SimHandle]]:
    """``sim_factory(interface, channel, config=..., node_id=1, **overrides) -> SimHandle``."""
    handles: list[SimHandle] = []

    def start(
        interface: str,
        channel: str,
        *,
        config: str | Path | None = None,
        node_id: int = 1,
        lockstep: bool = True,
        **overrides: Any,
    ) -> SimHandle:
        if interface == "virtual":
            from drivers.base import BusConfig
            from drivers.sim.config import SimDriveConfig
            from drivers.sim.drive import SimDrive
            from hil.config.loader import read_yaml, section

            data = section(read_yaml(config), "sim") if config else {}
            data.update(overrides)
            data["node_id"] = node_id
            data["lockstep"] = lockstep
            drive = SimDrive(BusConfig("virtual", channel), SimDriveConfig.from_mapping(data))
            drive.start()
            handle = SimHandle("virtual", channel, node_id, drive=drive)
        else:
            from hil.service.sim_launcher import start_sim_drive_process

            if overrides:
                raise ValueError("overrides need a config file for a sim-drive process")
            proc = start_sim_drive_process(
                config, interface=interface, channel=channel, node_id=node_id, lockstep=lockstep
            )
            handle = SimHandle(interface, channel, node_id, proc=proc)
        handles.append(handle)
        return handle

    yield start
    for h in handles:
        h.stop()


@pytest.fixture
def sim(sim_factory: Callable[..., SimHandle], virtual_channel: str) -> SimHandle:
    """The rig's simulated drive (tests/rigs.py ``RESTING_SIM``) on :func:`virtual_channel`."""
    from rigs import RESTING_SIM

    return sim_factory("virtual", virtual_channel, **RESTING_SIM)
