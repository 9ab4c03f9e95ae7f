"""``hil doctor``: check this machine, the CAN interface and the drive; never change anything.

One report, one line per check, each PASS (green), WARN (yellow), FAIL (red) or SKIP (dim, not
applicable or not checked because an earlier check failed). The words are printed too, so the
report reads the same without colour. Every WARN and FAIL line carries the fix. The exit code is
0 when no line is FAIL.

What is checked, and how (all read-only):

- python packages: python-can, canopen, msgpack importable (import only).
- kernel CAN: ``socket(AF_CAN, SOCK_RAW, CAN_RAW)`` and ``CAN_BCM`` can be created (and closed).
- the configured interface (``socketcan``): ``ip -details -json link show dev IF`` is parsed for
  existence, UP, link type, bitrate, restart-ms, bus state (error-active/warning/passive/bus-off),
  the error counters and txqueuelen. A ``vcan`` interface has no bit timing: said so.
- ``udp_multicast``: ``ip -json route get GROUP`` (a multicast route exists), then the python-can
  bus is opened and closed (joining a group changes nothing on the system).
- permissions: the control socket's directory (writable, not world-accessible), the socket's mode,
  the ``rehab-hil`` group and whether this user is in it.
- real time: RLIMIT_RTPRIO against the configured SCHED_FIFO priority (or CAP_SYS_NICE),
  RLIMIT_MEMLOCK (or CAP_IPC_LOCK), the kernel's preemption model, the CPU frequency governor
  (``/sys/devices/system/cpu/cpu*/cpufreq/scaling_governor``), and the configured CPUs against
  ``/sys/devices/system/cpu/isolated``.
- clock: ``clock_getres(CLOCK_MONOTONIC)``, the timer slack (``/proc/self/timerslack_ns``, else
  ``prctl(PR_GET_TIMERSLACK)``) and a short sample of 1 ms sleep overshoot (informative).
- the drive (when the config names a bus and a node): through the canopen library, with **SDO
  uploads only**: device type 0x1000 (profile 402), identity 0x1018 against the config, supported
  modes 0x6502 bit 9 (cyclic synchronous torque), heartbeat producer 0x1017 and a heartbeat seen
  within the timeout (listening only), statusword 0x6041, error code 0x603F, and (maxon) the
  node-ID 0x2000 and bit-rate code 0x2001 the drive itself holds.

Read-only by construction: the drive is reached only through :class:`ReadOnlySdo`, which exposes
``upload`` and nothing else; no NMT command, SYNC, PDO or SDO download is ever sent, no
``ip link set`` is ever run. ``tests/test_doctor.py`` checks this on the wire.
"""

from __future__ import annotations

import argparse
import enum
import errno
import grp
import importlib
import json
import logging
import os
import pwd
import resource
import shutil
import socket
import stat
import struct
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.service.control_client import default_socket_path

log = logging.getLogger(__name__)

SERVICE_GROUP = "rehab-hil"
"""Group that owns the control socket (the systemd unit's ``Group=``)."""

FIX_AF_CAN = (
    "this kernel has no SocketCAN (AF_CAN, errno 97). On the lab PC use a distro kernel with the "
    "can, can-raw, can-bcm and can-dev modules (plus vcan for tests): `modprobe can can_raw can_bcm "
    "can_dev`; here, run the SocketCAN tests through `tools/uml-vcan.sh -- CMD` (user-mode-linux), "
    "or use bus.interface: udp_multicast"
)
FIX_MULTICAST_ROUTE = (
    "no multicast route: `ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo` (as root; "
    "use an IPv4 group such as 239.74.163.2), or give the machine a default route"
)

_CAN_BCM = getattr(socket, "CAN_BCM", 2)
_CAP_SYS_NICE = 23
_CAP_IPC_LOCK = 14
_PR_GET_TIMERSLACK = 30
_MEMLOCK_MIN_BYTES = 64 * 1024 * 1024


class Status(enum.Enum):
    """Outcome of one check; FAIL makes the exit code 1."""

    PASS = "PASS"
    WARN = "WARN"
    FAIL = "FAIL"
    SKIP = "SKIP"


_STYLE = {Status.PASS: "bold green", Status.WARN: "bold yellow", Status.FAIL: "bold red", Status.SKIP: "dim"}


@dataclass(frozen=True, slots=True)
class Check:
    """One line of the report.

    Attributes:
        name: Short name (``"can0 bitrate"``).
        status: :class:`Status`.
        detail: What was found.
        fix: What to do about a WARN or FAIL ("" for PASS/SKIP).
    """

    name: str
    status: Status
    detail: str
    fix: str = ""

    def to_dict(self) -> dict[str, str]:
        """JSON form."""
        return {"name": self.name, "status": self.status.value, "detail": self.detail, "fix": self.fix}


@dataclass(frozen=True)
class DriveExpectation:
    """What the config says about the drive (used only to compare; nothing is written).

    Attributes:
        node_id: CANopen node ID 1..127.
        vendor_id: Expected 0x1018:01, or None to report without comparing.
        product_code: Expected 0x1018:02, or None.
        revision_number: Expected 0x1018:03, or None.
        serial_number: Expected 0x1018:04, or None.
        counts_per_motor_rev: Encoder counts per motor turn the config assumes (0x3000:05), or None.
        producer_heartbeat_s: Drive heartbeat 0x1017 the service writes at start-up (s), or None.
        vendor: EMCY text table (``"epos4"`` or ``"generic"``).
    """

    node_id: int
    vendor_id: int | None = None
    product_code: int | None = None
    revision_number: int | None = None
    serial_number: int | None = None
    counts_per_motor_rev: int | None = None
    producer_heartbeat_s: float | None = None
    vendor: str | None = "epos4"


@dataclass(frozen=True)
class DoctorOptions:
    """Everything the doctor compares the machine against.

    Attributes:
        bus: Bus from the config (None: no config, check the machine generically).
        drive: Drive expectations (None: do not probe a drive).
        restart_ms: Expected restart-ms of a real CAN interface (None: only require > 0).
        min_txqueuelen: Smallest acceptable txqueuelen of a real CAN interface.
        heartbeat_timeout_s: How long to listen for the drive's heartbeat (s).
        sdo_timeout_s: Timeout per SDO upload (s).
        socket_path: Control socket the service will create.
        socket_group: Group expected to own the socket ("" to skip the group check).
        rt_priority: SCHED_FIFO priority the service will ask for (None: not configured).
        cpus: CPUs the service will be pinned to (None: not configured).
        lock_memory: Whether the service will mlockall.
        source: Config file, for the report header.
        realtime: The config's ``loop.realtime`` (:class:`hil.service.rtloop.RealtimeConfig`), which the
            systemd unit must agree with; None: no config.
        unit_path: systemd unit to compare with the config (None: the installed
            /etc/systemd/system/rehab-hil.service when it exists).
    """

    bus: Any = None
    drive: DriveExpectation | None = None
    restart_ms: int | None = 100
    min_txqueuelen: int = 100
    heartbeat_timeout_s: float = 1.0
    sdo_timeout_s: float = 0.5
    socket_path: Path = field(default_factory=default_socket_path)
    socket_group: str = SERVICE_GROUP
    rt_priority: int | None = 80
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = False
    source: str | None = None
    realtime: Any = None
    unit_path: Path | None = None


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


def _drive_expectation(drive: Mapping[str, Any], source: str | None) -> DriveExpectation | None:
    """Node ID and identity from the config's ``drive:`` section, parsed by the driver's own
    :class:`drivers.cia402.config.Cia402Config` (the one parser of that section)."""
    if not drive:
        return None
    from drivers.cia402.config import Cia402Config
    from drivers.cia402.profiles import expected_identity

    body = {k: val for k, val in drive.items() if k != "driver"}
    cfg = Cia402Config.from_mapping(body, source=source)
    # the identity the driver will insist on: the config's, else the EDS/DCF's [DeviceInfo]
    vendor_id, product_code, _where = expected_identity(
        cfg.load_od(), cfg.expected_vendor_id, cfg.expected_product_code, str(cfg.dcf_path)
    )
    return DriveExpectation(
        node_id=cfg.node_id,
        vendor_id=vendor_id,
        product_code=product_code,
        counts_per_motor_rev=cfg.counts_per_motor_rev,
        producer_heartbeat_s=cfg.drive_producer_heartbeat_s,
        vendor=cfg.vendor,
    )


def options_from_config(path: str | Path | None, **overrides: Any) -> DoctorOptions:
    """Build :class:`DoctorOptions` from a service config (or defaults), then CLI overrides.

    Each section is parsed by its owner's dataclass (``bus`` by :class:`drivers.base.BusConfig`,
    ``loop`` by :class:`hil.service.rtloop.LoopConfig`, ``drive`` by the CiA 402 driver's config).

    Raises:
        ConfigError: The file or a section is invalid.
    """
    kw: dict[str, Any] = {}
    if path is not None:
        from drivers.base import BusConfig
        from hil.config.loader import read_yaml, section

        src = str(path)
        doc = read_yaml(path)
        kw["source"] = src
        if "bus" in doc:
            kw["bus"] = BusConfig.from_mapping(section(doc, "bus", source=src), source=src)
        if "drive" in doc:
            kw["drive"] = _drive_expectation(section(doc, "drive", source=src), src)
        if "loop" in doc:
            from hil.service.rtloop import LoopConfig

            loop = LoopConfig.from_mapping(section(doc, "loop", source=src), source=src)
            kw["rt_priority"] = loop.realtime.priority
            kw["cpus"] = loop.realtime.cpus
            kw["lock_memory"] = loop.realtime.lock_memory
            kw["realtime"] = loop.realtime
        control = section(doc, "control", source=src)
        sock = control.get("socket_path")
        if sock:
            kw["socket_path"] = Path(os.path.expandvars(str(sock))).expanduser()
    kw.update({k: val for k, val in overrides.items() if val is not None})
    return DoctorOptions(**kw)


# ---------------------------------------------------------------------------------------------
# Individual checks (each returns Check lines, never raises for a machine problem)
# ---------------------------------------------------------------------------------------------


def check_python_packages() -> list[Check]:
    """python-can, canopen and msgpack are importable."""
    out = []
    for mod, dist, why in (
        ("can", "python-can", "every CAN bus"),
        ("canopen", "canopen", "drive set-up over SDO"),
        ("msgpack", "msgpack", "the udp_multicast bus"),
    ):
        try:
            m = importlib.import_module(mod)
            out.append(Check(f"python: {dist}", Status.PASS, f"{getattr(m, '__version__', '?')} importable"))
        except ImportError as err:
            out.append(
                Check(
                    f"python: {dist}",
                    Status.FAIL,
                    f"not importable ({err}); needed for {why}",
                    f"pip install '{dist}' (or `pip install -e .` in the checkout)",
                )
            )
    return out


def af_can_available() -> tuple[bool, str]:
    """Whether a raw CAN socket can be created; (ok, detail)."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "python has no socket.AF_CAN (not Linux?)"
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as err:
        return (
            False,
            f"socket(AF_CAN, SOCK_RAW, CAN_RAW) failed: errno {err.errno} ({errno.errorcode.get(err.errno or 0, '?')}, {err.strerror})",
        )
    return True, "socket(AF_CAN, SOCK_RAW, CAN_RAW) ok"


def check_af_can(bus: Any) -> list[Check]:
    """Kernel SocketCAN: CAN_RAW and CAN_BCM sockets (FAIL only when the config needs them)."""
    needed = bus is None or bus.interface == "socketcan"
    ok, detail = af_can_available()
    if not ok:
        if needed:
            return [Check("kernel: AF_CAN", Status.FAIL, detail, FIX_AF_CAN)]
        return [
            Check(
                "kernel: AF_CAN",
                Status.WARN,
                f"{detail}; not needed by this config (bus.interface = {bus.interface})",
                "needed only for can0/vcan0: " + FIX_AF_CAN,
            )
        ]
    out = [Check("kernel: AF_CAN", Status.PASS, detail)]
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, _CAN_BCM).close()
        out.append(Check("kernel: CAN_BCM", Status.PASS, "socket(AF_CAN, SOCK_DGRAM, CAN_BCM) ok"))
    except OSError as err:
        out.append(
            Check(
                "kernel: CAN_BCM",
                Status.FAIL if needed else Status.WARN,
                f"CAN_BCM socket failed: errno {err.errno} ({err.strerror}); canopen's SYNC producer and "
                "python-can send_periodic need it",
                "modprobe can_bcm",
            )
        )
    return out


def ip_link_json(ifname: str) -> tuple[dict[str, Any] | None, str]:
    """``ip -details -json link show dev IFNAME``: (link dict or None, error text)."""
    ip = shutil.which("ip")
    if ip is None:
        return None, "`ip` not found (package iproute2)"
    try:
        r = subprocess.run(
            [ip, "-details", "-json", "link", "show", "dev", ifname],
            capture_output=True,
            text=True,
            timeout=5.0,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        return None, f"`ip link show` failed: {err}"
    if r.returncode != 0:
        return None, (r.stderr.strip() or f"`ip link show` exit {r.returncode}")
    try:
        data = json.loads(r.stdout)
        return data[0], ""
    except (ValueError, IndexError, KeyError, TypeError) as err:
        return None, f"cannot parse `ip -json` output: {err}"


_BUS_STATE = {
    "ERROR-ACTIVE": (Status.PASS, "error-active (normal)"),
    "ERROR-WARNING": (Status.WARN, "error-warning (an error counter >= 96)"),
    "ERROR-PASSIVE": (Status.FAIL, "error-passive (an error counter >= 128)"),
    "BUS-OFF": (Status.FAIL, "bus-off (the controller has left the bus)"),
    "STOPPED": (Status.FAIL, "stopped (interface down)"),
    "SLEEPING": (Status.WARN, "sleeping"),
}
_FIX_BUS_ERRORS = (
    "check the wiring: 120 Ohm termination at both ends (about 60 Ohm between CAN_H and CAN_L with "
    "power off), CAN_GND connected, the drive powered and set to the same bitrate; then "
    "`ip link set can0 down; ip link set can0 up` (tools/can0-setup.sh)"
)


def assess_can_link(
    link: Mapping[str, Any],
    *,
    ifname: str,
    bitrate_bps: int | None,
    restart_ms: int | None,
    min_txqueuelen: int,
) -> list[Check]:
    """Judge one interface from its ``ip -details -json link`` record (pure; no I/O).

    Args:
        link: One element of the ``ip -json`` array.
        ifname: Interface name, for the line names.
        bitrate_bps: Configured bitrate, or None.
        restart_ms: Expected restart-ms, or None (then only > 0 is required).
        min_txqueuelen: Smallest acceptable txqueuelen.
    """
    setup = f"tools/can0-setup.sh {ifname}"
    out: list[Check] = []
    flags = list(link.get("flags") or [])
    info = link.get("linkinfo") or {}
    kind = info.get("info_kind", "")
    link_type = link.get("link_type", "")
    if link_type != "can":
        return [
            Check(
                f"{ifname}: type",
                Status.FAIL,
                f"link type {link_type!r} (kind {kind!r}), not a CAN interface",
                "bus.channel must name a CAN interface (can0, vcan0)",
            )
        ]
    up = "UP" in flags
    out.append(
        Check(
            f"{ifname}: up",
            Status.PASS if up else Status.FAIL,
            f"flags {','.join(flags)}; operstate {link.get('operstate', '?')}",
            "" if up else f"bring it up: {setup}  (or `systemctl start rehab-hil-can0`)",
        )
    )
    if kind == "vcan":
        out.append(
            Check(
                f"{ifname}: bit timing",
                Status.PASS,
                "virtual CAN (vcan): no bitrate, restart-ms or error counters to check",
            )
        )
        return out
    data = info.get("info_data") or {}
    state = str(data.get("state", "")).upper()
    st, text = _BUS_STATE.get(state, (Status.WARN, f"unknown state {state!r}"))
    out.append(
        Check(
            f"{ifname}: bus state",
            st,
            text,
            "" if st is Status.PASS else (f"{setup}" if state == "STOPPED" else _FIX_BUS_ERRORS),
        )
    )
    bt = data.get("bittiming") or {}
    actual = bt.get("bitrate")
    if bitrate_bps is None:
        out.append(
            Check(
                f"{ifname}: bitrate",
                Status.PASS if actual else Status.WARN,
                f"{actual} bit/s (not configured)",
                "" if actual else setup,
            )
        )
    elif actual == bitrate_bps:
        sp = bt.get("sample_point")
        out.append(
            Check(f"{ifname}: bitrate", Status.PASS, f"{actual} bit/s as configured (sample point {sp})")
        )
    else:
        out.append(
            Check(
                f"{ifname}: bitrate",
                Status.FAIL,
                f"{actual} bit/s, config says {bitrate_bps} bit/s",
                f"{setup} --bitrate {bitrate_bps} (and the drive's 0x2001 must match)",
            )
        )
    rms = data.get("restart_ms")
    if rms is None:
        out.append(Check(f"{ifname}: restart-ms", Status.WARN, "not reported by the driver", setup))
    elif rms == 0:
        out.append(
            Check(
                f"{ifname}: restart-ms",
                Status.WARN,
                "0: automatic bus-off recovery is off, a bus-off needs a manual restart",
                f"{setup} --restart-ms {restart_ms or 100}",
            )
        )
    elif restart_ms is not None and rms != restart_ms:
        out.append(
            Check(
                f"{ifname}: restart-ms",
                Status.WARN,
                f"{rms} ms, expected {restart_ms} ms",
                f"{setup} --restart-ms {restart_ms}",
            )
        )
    else:
        out.append(Check(f"{ifname}: restart-ms", Status.PASS, f"{rms} ms"))
    berr = data.get("berr_counter") or {}
    tx, rx = berr.get("tx"), berr.get("rx")
    if tx is None and rx is None:
        out.append(Check(f"{ifname}: error counters", Status.SKIP, "not reported by this controller"))
    else:
        worst = max(int(tx or 0), int(rx or 0))
        cs = Status.PASS if worst == 0 else (Status.WARN if worst < 96 else Status.FAIL)
        out.append(
            Check(
                f"{ifname}: error counters",
                cs,
                f"tx {tx}, rx {rx}",
                "" if cs is Status.PASS else _FIX_BUS_ERRORS,
            )
        )
    xs = info.get("info_xstats") or {}
    if xs.get("bus_off") or xs.get("restarts"):
        out.append(
            Check(
                f"{ifname}: error history",
                Status.WARN,
                f"bus-off {xs.get('bus_off', 0)}x, restarts {xs.get('restarts', 0)}x, "
                f"error-passive {xs.get('error_passive', 0)}x since the interface came up",
                _FIX_BUS_ERRORS,
            )
        )
    txq = link.get("txqlen")
    if isinstance(txq, int):
        ok = txq >= min_txqueuelen
        out.append(
            Check(
                f"{ifname}: txqueuelen",
                Status.PASS if ok else Status.WARN,
                f"{txq}" + ("" if ok else f" < {min_txqueuelen}: bursts at 1 kHz may fail with ENOBUFS"),
                "" if ok else f"{setup} --txqueuelen 1000",
            )
        )
    return out


def check_interface(opts: DoctorOptions) -> list[Check]:
    """The configured SocketCAN interface, from ``ip -details -json``; another python-can
    interface (pcan, kvaser, ...) is opened once, so a missing vendor library is a FAIL line."""
    bus = opts.bus
    if bus is not None and bus.interface not in ("socketcan", "udp_multicast", "virtual"):
        return check_library_interface(bus)
    if bus is None or bus.interface != "socketcan":
        return []
    link, err = ip_link_json(bus.channel)
    if link is None:
        missing = "does not exist" in err or "Cannot find device" in err
        fix = (
            f"create/bring it up: tools/can0-setup.sh {bus.channel} (vcan for tests: `ip link add dev vcan0 type vcan; "
            "ip link set up vcan0`, or tools/uml-vcan.sh here); check the adapter's driver is loaded (`dmesg | grep -i can`)"
            if missing
            else "install iproute2"
        )
        return [Check(f"{bus.channel}: exists", Status.FAIL, err, fix)]
    out = [
        Check(
            f"{bus.channel}: exists",
            Status.PASS,
            f"ifindex {link.get('ifindex')}, kind {(link.get('linkinfo') or {}).get('info_kind', '?')}",
        )
    ]
    out += assess_can_link(
        link,
        ifname=bus.channel,
        bitrate_bps=bus.bitrate_bps,
        restart_ms=opts.restart_ms,
        min_txqueuelen=opts.min_txqueuelen,
    )
    return out


def check_library_interface(bus: Any) -> list[Check]:
    """Open a vendor-library / serial python-can interface once (and close it at once)."""
    from drivers.base import open_bus
    from hil.errors import NotAvailableError

    name = f"{bus.interface}:{bus.channel}"
    try:
        b = open_bus(bus)
    except NotAvailableError as err:
        text = str(err)
        detail, _, needs = text.partition(". The ")
        return [
            Check(
                f"{name}: open",
                Status.FAIL,
                detail,
                ("the " + needs) if needs else "see docs/lab/can.md, CAN adapters",
            )
        ]
    try:
        info = getattr(b, "channel_info", "") or ""
    finally:
        b.shutdown()
    return [Check(f"{name}: open", Status.PASS, f"python-can opens it{(': ' + str(info)) if info else ''}")]


def check_multicast(opts: DoctorOptions) -> list[Check]:
    """udp_multicast: a route to the group and a bus that opens."""
    bus = opts.bus
    if bus is None or bus.interface != "udp_multicast":
        return []
    out = []
    ip = shutil.which("ip")
    if ip is not None:
        try:
            r = subprocess.run(
                [ip, "-json", "route", "get", bus.channel],
                capture_output=True,
                text=True,
                timeout=5.0,
                check=False,
            )
            if r.returncode == 0:
                routes = json.loads(r.stdout or "[]")
                dev = routes[0].get("dev", "?") if routes else "?"
                out.append(Check("udp_multicast: route", Status.PASS, f"{bus.channel} via {dev}"))
            else:
                out.append(
                    Check(
                        "udp_multicast: route",
                        Status.FAIL,
                        r.stderr.strip() or "no route",
                        FIX_MULTICAST_ROUTE,
                    )
                )
        except (OSError, ValueError, subprocess.TimeoutExpired) as err:
            out.append(
                Check(
                    "udp_multicast: route", Status.WARN, f"`ip route get` failed: {err}", "install iproute2"
                )
            )
    try:
        import can

        b = can.Bus(**bus.can_kwargs())
        b.shutdown()
        out.append(Check("udp_multicast: open", Status.PASS, f"python-can bus on {bus.channel} opens"))
    except Exception as err:  # noqa: BLE001 - any failure to open is the finding
        text = f"{type(err).__name__}: {err}"
        fix = (
            FIX_MULTICAST_ROUTE
            if "No such device" in text or "ENODEV" in text or "19" in text
            else ("pip install msgpack (python-can[multicast])" if "msgpack" in text else FIX_MULTICAST_ROUTE)
        )
        out.append(Check("udp_multicast: open", Status.FAIL, text, fix))
    return out


def check_permissions(opts: DoctorOptions) -> list[Check]:
    """Control socket directory and group."""
    out = []
    path = opts.socket_path
    d = path.parent
    if d.exists():
        st_d = d.stat()
        writable = os.access(d, os.W_OK | os.X_OK)
        loose = bool(st_d.st_mode & 0o007)
        detail = f"{d} mode {stat.filemode(st_d.st_mode)} owner {_user(st_d.st_uid)}:{_group(st_d.st_gid)}"
        if not writable:
            out.append(
                Check(
                    "socket: directory",
                    Status.FAIL,
                    detail + ", not writable by this user",
                    f"run the service as its owner, or `install -d -m 0750 -o {SERVICE_GROUP} -g {SERVICE_GROUP} {d}` "
                    "(systemd: RuntimeDirectory=rehab-hil does this)",
                )
            )
        elif loose:
            out.append(
                Check(
                    "socket: directory", Status.WARN, detail + ", accessible to all users", f"chmod o-rwx {d}"
                )
            )
        else:
            out.append(Check("socket: directory", Status.PASS, detail))
    else:
        anc = d
        while not anc.exists() and anc != anc.parent:
            anc = anc.parent
        ok = os.access(anc, os.W_OK | os.X_OK)
        out.append(
            Check(
                "socket: directory",
                Status.PASS if ok else Status.FAIL,
                f"{d} does not exist yet; "
                + (f"it can be created under {anc}" if ok else f"{anc} is not writable"),
                ""
                if ok
                else "set control.socket_path to a writable place, or use the systemd unit (RuntimeDirectory=rehab-hil)",
            )
        )
    if path.exists() or path.is_symlink():
        st_s = path.lstat()
        mode = stat.S_IMODE(st_s.st_mode)
        if not stat.S_ISSOCK(st_s.st_mode):
            out.append(
                Check("socket: file", Status.FAIL, f"{path} exists and is not a socket", f"remove {path}")
            )
        elif mode & 0o007 or mode & 0o660 != 0o660:
            out.append(
                Check(
                    "socket: file",
                    Status.WARN,
                    f"{path} mode {oct(mode)} (expected 0660)",
                    f"chmod 0660 {path}",
                )
            )
        else:
            out.append(
                Check("socket: file", Status.PASS, f"{path} mode {oct(mode)} group {_group(st_s.st_gid)}")
            )
    if opts.socket_group:
        g = opts.socket_group
        try:
            gr = grp.getgrnam(g)
        except KeyError:
            out.append(
                Check(
                    "socket: group",
                    Status.WARN,
                    f"group {g!r} does not exist (the systemd unit runs as {g}:{g})",
                    "systemd-sysusers config/systemd/rehab-hil.sysusers.conf  (or `groupadd --system rehab-hil; "
                    "useradd --system -g rehab-hil -G dialout -d /var/lib/rehab-hil -s /usr/sbin/nologin rehab-hil`)",
                )
            )
        else:
            me = pwd.getpwuid(os.getuid()).pw_name
            member = gr.gr_gid in os.getgroups() or os.getgid() == gr.gr_gid or me in gr.gr_mem
            out.append(
                Check(
                    "socket: group",
                    Status.PASS if member or os.getuid() == 0 else Status.WARN,
                    f"group {g} (gid {gr.gr_gid}); user {me} "
                    + ("is a member" if member else "is not a member"),
                    ""
                    if member or os.getuid() == 0
                    else f"usermod -aG {g} {me}  (then log in again) to use the dashboard",
                )
            )
    return out


def _user(uid: int) -> str:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return str(uid)


def _group(gid: int) -> str:
    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _capabilities() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return int(line.split()[1], 16)
    except (OSError, ValueError):
        pass
    return 0


def _fmt_limit(v: int) -> str:
    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def parse_cpu_list(text: str) -> set[int]:
    """Parse a kernel CPU list (``"1,3-5"``) into a set; ``""`` gives an empty set.

    Raises:
        ValueError: The text is not a CPU list.
    """
    from hil.config.unitfile import parse_cpu_set

    return parse_cpu_set(text, separators=",")


def check_realtime(opts: DoctorOptions) -> list[Check]:
    """RLIMIT_RTPRIO, RLIMIT_MEMLOCK, preemption model, governor, isolated CPUs."""
    out = []
    caps = _capabilities()
    unit = "config/systemd/rehab-hil.service"
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    want = opts.rt_priority
    if want is None:
        out.append(
            Check(
                "rt: RLIMIT_RTPRIO",
                Status.PASS if soft > 0 or caps >> _CAP_SYS_NICE & 1 else Status.WARN,
                f"{_fmt_limit(soft)} (no SCHED_FIFO priority configured: loop.realtime.priority)",
                ""
                if soft > 0 or caps >> _CAP_SYS_NICE & 1
                else f"set loop.realtime.priority and LimitRTPRIO (see {unit})",
            )
        )
    elif caps >> _CAP_SYS_NICE & 1:
        out.append(
            Check(
                "rt: RLIMIT_RTPRIO",
                Status.PASS,
                f"{_fmt_limit(soft)}; CAP_SYS_NICE held, SCHED_FIFO {want} allowed",
            )
        )
    elif soft == resource.RLIM_INFINITY or soft >= want:
        out.append(
            Check("rt: RLIMIT_RTPRIO", Status.PASS, f"{_fmt_limit(soft)} >= SCHED_FIFO priority {want}")
        )
    else:
        out.append(
            Check(
                "rt: RLIMIT_RTPRIO",
                Status.WARN,
                f"{soft} < SCHED_FIFO priority {want}: the loop will run SCHED_OTHER (more jitter, says so at start)",
                f"run under {unit} (LimitRTPRIO={want}), or add `@rehab-hil - rtprio {want}` to "
                "/etc/security/limits.d/rehab-hil.conf and log in again",
            )
        )
    soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    ok = soft == resource.RLIM_INFINITY or soft >= _MEMLOCK_MIN_BYTES or bool(caps >> _CAP_IPC_LOCK & 1)
    shown = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // 1024} KiB"
    out.append(
        Check(
            "rt: RLIMIT_MEMLOCK",
            Status.PASS if ok else (Status.WARN if opts.lock_memory else Status.PASS),
            shown
            + (
                ""
                if ok
                else (
                    " : mlockall is skipped, page faults can stall the tick"
                    if opts.lock_memory
                    else " (memory locking not configured)"
                )
            ),
            ""
            if ok or not opts.lock_memory
            else f"LimitMEMLOCK=infinity in {unit}, or `@rehab-hil - memlock unlimited` in /etc/security/limits.d/rehab-hil.conf",
        )
    )
    rt = _read("/sys/kernel/realtime")
    version = os.uname().version
    if rt == "1" or "PREEMPT_RT" in version:
        out.append(Check("rt: kernel", Status.PASS, f"PREEMPT_RT ({os.uname().release})"))
    elif "PREEMPT" in version:
        out.append(
            Check(
                "rt: kernel",
                Status.PASS,
                f"preemptible kernel ({version.split(' ')[1] if ' ' in version else version})",
            )
        )
    else:
        out.append(
            Check(
                "rt: kernel",
                Status.WARN,
                f"no PREEMPT in `{version}`: worse wake-up latency",
                "install a low-latency or PREEMPT_RT kernel (Debian: linux-image-rt-amd64)",
            )
        )
    govs: dict[str, list[int]] = {}
    for p in sorted(Path("/sys/devices/system/cpu").glob("cpu[0-9]*/cpufreq/scaling_governor")):
        g = _read(str(p))
        if g:
            govs.setdefault(g, []).append(int(p.parent.parent.name[3:]))
    if not govs:
        out.append(
            Check("rt: CPU governor", Status.SKIP, "no cpufreq in /sys (fixed clock or a VM): nothing to set")
        )
    elif set(govs) == {"performance"}:
        out.append(Check("rt: CPU governor", Status.PASS, "performance on all CPUs"))
    else:
        out.append(
            Check(
                "rt: CPU governor",
                Status.WARN,
                ", ".join(f"{g} on CPUs {c}" for g, c in govs.items()),
                "cpupower frequency-set -g performance  (Debian package linux-cpupower; persist via a unit or tuned)",
            )
        )
    iso_text = _read("/sys/devices/system/cpu/isolated")
    try:
        isolated = parse_cpu_list(iso_text or "")
    except ValueError:
        isolated = set()
    if opts.cpus is None:
        out.append(
            Check(
                "rt: isolated CPU",
                Status.SKIP,
                f"no CPU configured (loop.realtime.cpus); isolated: {iso_text or 'none'}",
            )
        )
    else:
        missing = sorted(set(opts.cpus) - isolated)
        try:
            avail = os.sched_getaffinity(0)
        except OSError:
            avail = set()
        absent = sorted(set(opts.cpus) - set(avail)) if avail else []
        if absent:
            out.append(
                Check(
                    "rt: isolated CPU",
                    Status.FAIL,
                    f"configured CPUs {absent} are not available to this process",
                    "fix loop.realtime.cpus (and CPUAffinity= in the unit)",
                )
            )
        elif missing:
            cl = ",".join(map(str, opts.cpus))
            out.append(
                Check(
                    "rt: isolated CPU",
                    Status.WARN,
                    f"CPUs {missing} are not isolated (isolated: {iso_text or 'none'})",
                    f"kernel command line `isolcpus={cl} nohz_full={cl} rcu_nocbs={cl}` (GRUB_CMDLINE_LINUX, "
                    "update-grub, reboot); CPUAffinity in the unit",
                )
            )
        else:
            out.append(Check("rt: isolated CPU", Status.PASS, f"CPUs {list(opts.cpus)} isolated"))
    return out


def check_unit(opts: DoctorOptions) -> list[Check]:
    """The systemd unit's real-time and device settings against the config (:mod:`hil.config.unitfile`).

    Every difference is a FAIL line of its own, naming the unit key, the config key and both values.
    """
    from hil.config import unitfile

    path = opts.unit_path
    if path is None:
        if not unitfile.INSTALLED_UNIT.exists():
            return [
                Check(
                    "unit: settings",
                    Status.SKIP,
                    f"{unitfile.INSTALLED_UNIT} not installed (--unit-file PATH to check one)",
                )
            ]
        path = unitfile.INSTALLED_UNIT
    if opts.realtime is None:
        return [
            Check("unit: settings", Status.SKIP, f"{path}: no config given (--config) to compare it with")
        ]
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as err:
        return [
            Check(
                "unit: settings",
                Status.FAIL,
                f"cannot read {path}: {err.strerror or err}",
                "check --unit-file",
            )
        ]
    diffs = unitfile.compare(text, opts.realtime, opts.bus)
    if not diffs:
        return [
            Check(
                "unit: settings",
                Status.PASS,
                f"{path} agrees with {opts.source or 'the config'} "
                "(priority, CPUs, timer slack, memory lock, devices)",
            )
        ]
    cfg = opts.source or "CONFIG"
    return [
        Check(
            f"unit: {d.unit_key}",
            Status.FAIL,
            f"{path}: {d.text()}",
            f"{d.fix}; or regenerate the unit: hil doctor --config {cfg} --print-unit > {path}",
        )
        for d in diffs
    ]


def timer_slack_ns() -> int | None:
    """This process's timer slack (ns) from /proc, else prctl(PR_GET_TIMERSLACK); None if unknown."""
    t = _read("/proc/self/timerslack_ns")
    if t is not None:
        try:
            return int(t)
        except ValueError:
            pass
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        v = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
        return int(v) if v >= 0 else None
    except (OSError, AttributeError):
        return None


def check_clock(samples: int = 200) -> list[Check]:
    """Clock resolution, timer slack, and a short sleep-overshoot sample (informative)."""
    out = []
    res = time.clock_getres(time.CLOCK_MONOTONIC)
    if res <= 1e-6:
        out.append(Check("clock: CLOCK_MONOTONIC", Status.PASS, f"resolution {res * 1e9:.0f} ns"))
    else:
        out.append(
            Check(
                "clock: CLOCK_MONOTONIC",
                Status.FAIL if res > 1e-4 else Status.WARN,
                f"resolution {res * 1e6:.0f} us: no high-resolution timers",
                "use a kernel with CONFIG_HIGH_RES_TIMERS (any distro kernel)",
            )
        )
    slack = timer_slack_ns()
    if slack is None:
        out.append(
            Check(
                "clock: timer slack",
                Status.WARN,
                "cannot read it",
                "needs Linux >= 4.6 (/proc/self/timerslack_ns)",
            )
        )
    else:
        out.append(
            Check(
                "clock: timer slack",
                Status.PASS if slack <= 50_000 else Status.WARN,
                f"{slack} ns for new processes (the service lowers its own with prctl(PR_SET_TIMERSLACK); "
                "SCHED_FIFO threads have none)",
                ""
                if slack <= 50_000
                else "something raised the default slack (systemd TimerSlackNSec=?); "
                "set TimerSlackNSec=1 in the unit",
            )
        )
    if samples > 0:
        over = []
        for _ in range(samples):
            t0 = time.perf_counter_ns()
            time.sleep(0.001)
            over.append(time.perf_counter_ns() - t0 - 1_000_000)
        over.sort()
        p50, p99 = over[len(over) // 2] / 1000, over[int(len(over) * 0.99) - 1] / 1000
        out.append(
            Check(
                "clock: sleep(1 ms) overshoot",
                Status.PASS if p99 < 500 else Status.WARN,
                f"p50 {p50:.0f} us, p99 {p99:.0f} us over {samples} sleeps (informative; noisy on a shared machine)",
                "" if p99 < 500 else "machine busy or no RT privileges: see the rt: lines",
            )
        )
    return out


class ReadOnlySdo:
    """The doctor's only handle on the drive: SDO *uploads*, nothing else.

    Args:
        sdo: A canopen ``SdoClient``.
        timeout_s: Response timeout per upload (s).
    """

    __slots__ = ("_sdo",)

    def __init__(self, sdo: Any, timeout_s: float) -> None:
        sdo.RESPONSE_TIMEOUT = timeout_s
        sdo.MAX_RETRIES = 1
        self._sdo = sdo

    def upload(self, index: int, subindex: int) -> bytes:
        """Read one object (raises canopen's SdoAbortedError / SdoCommunicationError)."""
        return bytes(self._sdo.upload(index, subindex))

    def u32(self, index: int, subindex: int = 0) -> int:
        """Read an unsigned integer object of up to 4 bytes."""
        data = self.upload(index, subindex)
        return int.from_bytes(data[:4], "little", signed=False)

    def i16(self, index: int, subindex: int = 0) -> int:
        """Read a signed 16-bit object."""
        return struct.unpack_from("<h", self.upload(index, subindex).ljust(2, b"\0"))[0]


_NMT_NAMES = {0: "BOOTUP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_EPOS4_BITRATE = {
    0: 1_000_000,
    1: 800_000,
    2: 500_000,
    3: 250_000,
    4: 125_000,
    6: 50_000,
    7: 20_000,
    9: "automatic",
}
_MAXON_VENDOR_ID = 0xFB


def _cia402_state(sw: int) -> str:
    """Statusword -> CiA 402 state name, from the driver's state machine table."""
    from drivers.cia402.statemachine import decode_statusword

    state = decode_statusword(sw)
    return "unknown" if state is None else state.value.replace("_", " ")


def check_drive(opts: DoctorOptions) -> list[Check]:
    """Probe the drive with SDO uploads and by listening for its heartbeat (read-only)."""
    bus, exp = opts.bus, opts.drive
    if bus is None or exp is None:
        return [Check("drive", Status.SKIP, "no bus/drive in the config (use --config FILE)")]
    if bus.interface == "socketcan" and not af_can_available()[0]:
        return [Check("drive", Status.SKIP, "not checked: no AF_CAN (see kernel: AF_CAN)")]
    try:
        import canopen
        from canopen.sdo.exceptions import SdoError
    except ImportError as err:
        return [Check("drive", Status.SKIP, f"not checked: canopen missing ({err})")]
    n = exp.node_id
    who = f"drive node {n}"
    net = canopen.Network()
    try:
        net.connect(**bus.can_kwargs())
    except Exception as err:  # noqa: BLE001 - the failure to open is the finding
        return [
            Check(
                f"{who}: bus",
                Status.FAIL,
                f"cannot open {bus.interface}:{bus.channel}: {err}",
                "fix the interface lines above",
            )
        ]
    out: list[Check] = []
    try:
        node = canopen.RemoteNode(n, canopen.ObjectDictionary())
        net.add_node(node)
        sdo = ReadOnlySdo(node.sdo, opts.sdo_timeout_s)
        try:
            dev_type = sdo.u32(0x1000)
        except SdoError as err:
            return [
                Check(
                    f"{who}: SDO",
                    Status.FAIL,
                    f"no SDO answer to 0x1000 ({err})",
                    "check the drive is powered, its node ID (0x2000 / DIP switches) equals drive.node_id, its bitrate "
                    "(0x2001) equals bus.bitrate_bps, and the termination; then `candump can0` should show "
                    f"0x{0x700 + n:03X} heartbeats or boot-up",
                )
            ]
        profile = dev_type & 0xFFFF
        out.append(
            Check(
                f"{who}: device type",
                Status.PASS if profile == 402 else Status.FAIL,
                f"0x1000 = 0x{dev_type:08X} (profile {profile})",
                "" if profile == 402 else "not a CiA 402 drive: check drive.node_id",
            )
        )
        ident: dict[str, int | None] = {}
        for sub, name in (
            (1, "vendor_id"),
            (2, "product_code"),
            (3, "revision_number"),
            (4, "serial_number"),
        ):
            try:
                ident[name] = sdo.u32(0x1018, sub)
            except SdoError:
                ident[name] = None
        text = ", ".join(f"{k} 0x{v:08X}" if v is not None else f"{k} ?" for k, v in ident.items())
        wrong = [k for k in ident if getattr(exp, k) is not None and ident[k] != getattr(exp, k)]
        if wrong:
            out.append(
                Check(
                    f"{who}: identity 0x1018",
                    Status.FAIL,
                    text + "; config expects " + ", ".join(f"{k} 0x{getattr(exp, k):08X}" for k in wrong),
                    "wrong drive or node ID, or update drive.identity in the config after checking the drive",
                )
            )
        elif all(getattr(exp, k) is None for k in ident):
            out.append(
                Check(
                    f"{who}: identity 0x1018",
                    Status.WARN,
                    text + " (config names no identity to compare)",
                    "add the identity to the config's drive section so a swapped drive is refused",
                )
            )
        else:
            out.append(Check(f"{who}: identity 0x1018", Status.PASS, text + " matches the config"))
        try:
            modes = sdo.u32(0x6502)
            cst = bool(modes >> 9 & 1)
            out.append(
                Check(
                    f"{who}: mode 10 (CST)",
                    Status.PASS if cst else Status.FAIL,
                    f"0x6502 = 0x{modes:08X}: cyclic synchronous torque "
                    + ("supported" if cst else "NOT supported"),
                    ""
                    if cst
                    else "this drive/firmware cannot run mode 10; update the firmware or use another drive",
                )
            )
        except SdoError as err:
            out.append(
                Check(
                    f"{who}: mode 10 (CST)", Status.FAIL, f"0x6502 unreadable ({err})", "not a CiA 402 drive?"
                )
            )
        try:
            hb_ms = sdo.u32(0x1017) & 0xFFFF
        except SdoError:
            hb_ms = None
        wait_s = max(opts.heartbeat_timeout_s, 3.0 * (hb_ms or 0) / 1000.0)
        try:
            state = node.nmt.wait_for_heartbeat(timeout=wait_s)
            out.append(
                Check(
                    f"{who}: heartbeat",
                    Status.PASS,
                    f"seen within {wait_s * 1000:.0f} ms, NMT {state} (0x1017 = {hb_ms} ms)",
                )
            )
        except Exception:  # noqa: BLE001 - canopen raises NmtError on timeout
            if hb_ms == 0:
                later = (
                    f"the service writes 0x1017 = {exp.producer_heartbeat_s * 1000:.0f} ms at start-up "
                    "(drive.drive_producer_heartbeat_s), so this is expected before `hil run`; "
                    if exp.producer_heartbeat_s
                    else ""
                )
                out.append(
                    Check(
                        f"{who}: heartbeat",
                        Status.WARN,
                        f"none in {wait_s * 1000:.0f} ms: producer heartbeat 0x1017 = 0 (off, the EPOS4 default)",
                        later
                        + "to see it here, set 'Producer heartbeat time' in EPOS Studio and store parameters",
                    )
                )
            else:
                out.append(
                    Check(
                        f"{who}: heartbeat",
                        Status.FAIL,
                        f"none in {wait_s * 1000:.0f} ms although 0x1017 = {hb_ms} ms",
                        "bus overload or a broken receive path: check candump and the error counters",
                    )
                )
        try:
            sw = sdo.u32(0x6041) & 0xFFFF
            st_name = _cia402_state(sw)
            fault = st_name.startswith("fault")
            detail = f"0x6041 = 0x{sw:04X} ({st_name})"
            if fault:
                try:
                    code = sdo.u32(0x603F) & 0xFFFF
                    detail += f"; error code 0x603F = 0x{code:04X} ({_fault_text(code, exp.vendor)})"
                except SdoError:
                    pass
            out.append(
                Check(
                    f"{who}: CiA 402 state",
                    Status.WARN if fault else Status.PASS,
                    detail,
                    "read the error in EPOS Studio, remove its cause; the service resets faults only on "
                    "an acknowledged request"
                    if fault
                    else "",
                )
            )
        except SdoError as err:
            out.append(
                Check(
                    f"{who}: CiA 402 state", Status.FAIL, f"0x6041 unreadable ({err})", "not a CiA 402 drive?"
                )
            )
        if ident.get("vendor_id") == _MAXON_VENDOR_ID:
            try:
                node_cfg = sdo.u32(0x2000) & 0xFF
                br_code = sdo.u32(0x2001) & 0xFFFF
                br = _EPOS4_BITRATE.get(br_code, f"code {br_code}")
                ok = br == "automatic" or br == bus.bitrate_bps or bus.interface != "socketcan"
                out.append(
                    Check(
                        f"{who}: EPOS4 settings",
                        Status.PASS if ok and node_cfg in (0, n) else Status.WARN,
                        f"0x2000 node-ID {node_cfg} (0 = DIP switches), 0x2001 CAN bit rate {br}",
                        ""
                        if ok and node_cfg in (0, n)
                        else "set them in EPOS Studio (Communication > CAN) to match the config",
                    )
                )
            except SdoError:
                pass
            out.extend(_epos4_motor_data(sdo, exp, who, SdoError))
    finally:
        try:
            net.disconnect()
        except Exception:
            log.debug("disconnect failed", exc_info=True)
    return out


def _epos4_motor_data(
    sdo: ReadOnlySdo, exp: DriveExpectation, who: str, sdo_error: type[Exception]
) -> list[Check]:
    """EPOS4 motor and sensor data (read-only), compared with the config where it has them."""
    try:
        nominal_ma = sdo.u32(0x3001, 1)
        kt_unm_per_a = sdo.u32(0x3001, 5)
        rated_unm = sdo.u32(0x6076)
        cpr = sdo.u32(0x3000, 5)
    except sdo_error as err:
        return [
            Check(
                f"{who}: motor data",
                Status.WARN,
                f"cannot read 0x3001/0x6076/0x3000 ({err})",
                "enter the motor and sensor data in EPOS Studio (Startup Wizard)",
            )
        ]
    out = []
    text = (
        f"0x3001:01 nominal current {nominal_ma} mA, 0x3001:05 torque constant {kt_unm_per_a} uNm/A, "
        f"0x6076 rated torque {rated_unm} uNm, 0x3000:05 sensor resolution {cpr} counts/turn"
    )
    bad = [
        n for n, val in (("0x3001:05", kt_unm_per_a), ("0x6076", rated_unm), ("0x3000:05", cpr)) if val == 0
    ]
    if bad:
        out.append(
            Check(
                f"{who}: motor data",
                Status.FAIL,
                text + f"; {', '.join(bad)} zero",
                "run the EPOS Studio Startup Wizard (motor type, motor data, encoder) and store parameters",
            )
        )
    elif exp.counts_per_motor_rev is not None and exp.counts_per_motor_rev != cpr:
        out.append(
            Check(
                f"{who}: motor data",
                Status.FAIL,
                text + f"; config drive.counts_per_motor_rev = {exp.counts_per_motor_rev}",
                "make drive.counts_per_motor_rev equal 0x3000:05 (or remove it: the driver then reads it)",
            )
        )
    else:
        out.append(Check(f"{who}: motor data", Status.PASS, text))
    return out


def _fault_text(code: int, vendor: str | None) -> str:
    from drivers.cia402.emcy import describe_emcy

    return describe_emcy(code, vendor=vendor)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def run_checks(opts: DoctorOptions, *, clock_samples: int = 200) -> list[Check]:
    """Run every check in report order.

    Args:
        opts: What to compare against.
        clock_samples: Number of 1 ms sleeps for the overshoot sample (0 to skip).
    """
    checks: list[Check] = []
    for fn in (
        check_python_packages,
        lambda: check_af_can(opts.bus),
        lambda: check_interface(opts),
        lambda: check_multicast(opts),
        lambda: check_permissions(opts),
        lambda: check_realtime(opts),
        lambda: check_unit(opts),
        lambda: check_clock(clock_samples),
        lambda: check_drive(opts),
    ):
        try:
            checks.extend(fn())
        except Exception as err:  # a crashing check must not hide the others
            log.exception("check crashed")
            checks.append(
                Check(
                    "doctor",
                    Status.FAIL,
                    f"a check crashed: {type(err).__name__}: {err}",
                    "report this as a bug with `hil -vv doctor`",
                )
            )
    return checks


def exit_code(checks: Iterable[Check]) -> int:
    """0 if no check is FAIL, else 1."""
    return 1 if any(c.status is Status.FAIL for c in checks) else 0


def summary(checks: Sequence[Check]) -> dict[str, int]:
    """Counts per status."""
    return {s.value.lower(): sum(1 for c in checks if c.status is s) for s in Status}


def render(checks: Sequence[Check], *, console: Any = None, title: str = "") -> None:
    """Print the report with rich (colour when the terminal has it, words always)."""
    from rich.console import Console
    from rich.markup import escape

    con = console or Console(highlight=False, soft_wrap=True)
    if title:
        con.print(f"[bold]{escape(title)}[/]")
    width = max((len(c.name) for c in checks), default=10)
    for c in checks:
        con.print(
            f"[{_STYLE[c.status]}]{c.status.value}[/] {escape(c.name.ljust(width))}  {escape(c.detail)}"
        )
        if c.fix and c.status in (Status.WARN, Status.FAIL):
            con.print(f"     {' ' * width}  [{_STYLE[c.status]}]fix:[/] {escape(c.fix)}")
    s = summary(checks)
    verdict = "[bold red]NOT READY[/]" if s["fail"] else "[bold green]READY[/]"
    con.print(f"{verdict}: {s['pass']} pass, {s['warn']} warn, {s['fail']} fail, {s['skip']} skipped")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``hil doctor``."""
    parser.add_argument(
        "--config",
        default=None,
        help="service config to check against: a file, or a shipped profile's name (e.g. epos4-can0)",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable report")
    parser.add_argument(
        "--restart-ms", type=int, default=None, help="expected restart-ms of the CAN interface (default 100)"
    )
    parser.add_argument(
        "--heartbeat-timeout-ms",
        type=int,
        default=None,
        help="how long to listen for the drive's heartbeat (default 1000)",
    )
    parser.add_argument(
        "--cpu", type=int, action="append", default=None, help="CPU the loop will be pinned to (repeatable)"
    )
    parser.add_argument(
        "--socket", type=Path, default=None, help="control socket path (default: the service's)"
    )
    parser.add_argument(
        "--no-clock-sample", action="store_true", help="skip the 0.3 s sleep-overshoot sample"
    )
    parser.add_argument(
        "--unit-file",
        type=Path,
        default=None,
        help="systemd unit to compare with --config (default: /etc/systemd/system/rehab-hil.service if installed)",
    )
    parser.add_argument(
        "--print-unit",
        action="store_true",
        help="print the unit (--unit-file, else the shipped one) with --config's real-time settings, and exit",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``hil doctor``; exit 0 when no line is FAIL."""
    if args.config is not None:
        from hil.config.discovery import resolve_config

        args.config = resolve_config(args.config)
    opts = options_from_config(
        args.config,
        restart_ms=args.restart_ms,
        heartbeat_timeout_s=None if args.heartbeat_timeout_ms is None else args.heartbeat_timeout_ms / 1000.0,
        cpus=tuple(args.cpu) if args.cpu else None,
        socket_path=args.socket,
        unit_path=getattr(args, "unit_file", None),
    )
    if getattr(args, "print_unit", False):
        return print_unit(opts)
    checks = run_checks(opts, clock_samples=0 if args.no_clock_sample else 200)
    code = exit_code(checks)
    if args.json:
        print(
            json.dumps(
                {
                    "config": opts.source,
                    "ok": code == 0,
                    "summary": summary(checks),
                    "checks": [c.to_dict() for c in checks],
                },
                indent=1,
            )
        )
    else:
        render(checks, title=f"hil doctor ({opts.source or 'no config: generic machine checks'})")
    return code


def print_unit(opts: DoctorOptions) -> int:
    """Print the unit with the config's real-time settings (``--print-unit``); 0, or 1 on error."""
    import sys

    from hil.config import unitfile

    if opts.realtime is None:
        print("hil doctor --print-unit: needs --config with a loop: section", file=sys.stderr)
        return 1
    template = opts.unit_path or unitfile.SHIPPED_UNIT
    try:
        text = Path(template).read_text(encoding="utf-8")
    except OSError as err:
        print(
            f"hil doctor --print-unit: cannot read the template {template}: {err.strerror or err} "
            "(give one with --unit-file)",
            file=sys.stderr,
        )
        return 1
    sys.stdout.write(unitfile.render(text, opts.realtime, opts.bus))
    return 0


__all__ = [
    "Check",
    "DoctorOptions",
    "DriveExpectation",
    "ReadOnlySdo",
    "Status",
    "add_arguments",
    "assess_can_link",
    "check_drive",
    "check_unit",
    "print_unit",
    "exit_code",
    "options_from_config",
    "parse_cpu_list",
    "run",
    "run_checks",
]
