"""``hil sim-drive``: run the simulated CiA 402 drive as a process of its own.

    hil sim-drive --bus {socketcan,udp_multicast,virtual} --channel NAME --node-id N \\
                  --config FILE [--lockstep] [--period-s S]

The config file's ``bus:`` and ``sim:`` sections are read (other sections, e.g. a whole service
profile, are left alone); the command line overrides them. When the drive has booted (boot-up
message sent, SDO server answering) one line ``sim-drive ready: ...`` is printed on stdout, which
:func:`hil.service.sim_launcher.start_sim_drive_process` waits for. SIGTERM or SIGINT stop it
cleanly (exit code 0).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Any

from drivers.base import BusConfig

log = logging.getLogger(__name__)

READY_PREFIX = "sim-drive ready:"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``sim-drive`` options to ``parser``."""
    parser.add_argument(
        "--bus",
        choices=BusConfig.INTERFACES,
        default=None,
        help="python-can interface (default: the config's bus.interface)",
    )
    parser.add_argument("--channel", default=None, help="channel: vcan0, a multicast group, a virtual name")
    parser.add_argument(
        "--node-id", type=int, default=None, help="CANopen node id 1..127 (default: sim.node_id)"
    )
    parser.add_argument("--config", default=None, help="YAML file with bus: and sim: sections")
    parser.add_argument(
        "--lockstep",
        action="store_true",
        default=None,
        help="advance the physics exactly one period per SYNC (deterministic)",
    )
    parser.add_argument("--period-s", type=float, default=None, help="physics period in s (default 0.001)")


def load(args: argparse.Namespace) -> tuple[BusConfig, Any]:
    """Bus and sim configuration from defaults, then the file, then the command line.

    Raises:
        ConfigError: A bad file or value (names file, key and allowed range).
    """
    from drivers.sim.config import SimDriveConfig
    from hil.config.loader import read_yaml, section

    doc: dict[str, Any] = {}
    source = None
    if args.config:
        from hil.config.discovery import resolve_config

        source = str(resolve_config(args.config))
        doc = read_yaml(source)
    bus_data = section(doc, "bus", source=source)
    if args.bus is not None:
        bus_data["interface"] = args.bus
    if args.channel is not None:
        bus_data["channel"] = args.channel
    from hil.config.typed import check_section

    check_section("bus", bus_data, source=source)  # the same typed check as the service's loader
    bus = BusConfig.from_mapping(bus_data, source=source)
    sim_data = section(doc, "sim", source=source)
    check_section("sim", sim_data, source=source)
    sim = SimDriveConfig.from_mapping(sim_data, source=source)
    sim = sim.with_overrides(
        node_id=args.node_id, lockstep=True if args.lockstep else None, period_s=args.period_s
    )
    return bus, sim


def run(args: argparse.Namespace) -> int:
    """Run the drive until SIGTERM/SIGINT; returns the exit code.

    Raises:
        ConfigError: Bad configuration.
        NotAvailableError: The bus cannot be opened.
    """
    from drivers.sim.drive import SimDrive

    bus, sim = load(args)
    if bus.interface == "virtual":
        log.warning("a 'virtual' bus exists inside one process only: no other process can reach this drive")
    drive = SimDrive(bus, sim)
    stop = threading.Event()

    def _on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)

    def _ready() -> None:
        mode = "lockstep" if sim.lockstep else "real time"
        print(
            f"{READY_PREFIX} node {sim.node_id} on {bus.interface} {bus.channel} ({mode}, period {sim.period_s:g} s)",
            flush=True,
        )

    drive.run(stop, on_ready=_ready)
    c = drive.counters
    print(
        f"sim-drive stopped: {c.sync_count} SYNC, {c.tpdo_sent} TPDO sent, {c.rx_ignored} ignored, "
        f"{c.rx_malformed} malformed, {c.late_steps} late steps",
        flush=True,
    )
    return 0
