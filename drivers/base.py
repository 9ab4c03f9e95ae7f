"""The drive interface the real-time loop sees.

A drive is a small abstract class (python-can ``BusABC``, opensourceleg ``ActuatorBase``):
open/configure once (blocking calls allowed), then a cyclic, non-blocking exchange per tick, then
an idempotent shutdown. Everything crossing this boundary is SI at the *joint*: rad, rad/s, Nm;
motor current in A. Drive units (per-mille, counts, rpm, mA) exist only in the driver's codecs.

Cyclic protocol, one call pair per tick (the command staged at tick k is applied at SYNC k+1,
which is the one-sample delay of a real CAN loop)::

    real time:  state = drive.poll(0.0)      # drain what arrived since the last SYNC
                ... compute ...
                drive.write(torque_nm, offset_nm)
                drive.send_sync()            # staged RPDO, then SYNC (and heartbeat when due)

    lockstep:   drive.send_sync()
                state = drive.poll(timeout_s) # block until this SYNC's TPDOs are complete
                ... compute ...
                drive.write(torque_nm, offset_nm)

Enabling and disabling are *requests*: the driver advances the controlword one step per cycle
from the statusword it last saw, so nothing in the tick ever waits on the drive's state machine.
"""

from __future__ import annotations

import abc
import enum
import logging
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

from hil.core import validate as v

log = logging.getLogger(__name__)


class DrivePhase(enum.Enum):
    """Vendor-neutral summary of the drive's power state, as the supervisor needs it."""

    OFFLINE = "offline"  # not opened, or no state received yet
    DISABLED = "disabled"  # power stage off (CiA 402: switch on disabled / ready / switched on)
    ENABLING = "enabling"  # an enable request is being walked through the state machine
    ENABLED = "enabled"  # torque is applied (CiA 402: operation enabled)
    QUICK_STOP = "quick_stop"  # the drive's own quick-stop reaction is running or done
    FAULT = "fault"  # the drive is in fault / fault reaction; see fault_code


class DriveState:
    """Latest state of the drive, in SI units at the joint. Updated *in place* by the driver.

    One instance lives for the lifetime of a driver, so the tick allocates nothing to read it.
    Copy the fields you need to keep.

    Attributes:
        t_s: Monotonic time (s) at which the newest complete sample was received.
        sample_index: Number of complete samples received so far (increments by one per SYNC
            answered); use it to tell fresh data from stale.
        position_rad: Joint angle theta (rad); 0 = forearm horizontal, positive = flexion (up).
        velocity_rad_s: Joint velocity as reported by the drive (rad/s).
        torque_nm: Joint torque actual (Nm), i.e. motor torque x gear ratio.
        current_a: Motor current actual (A).
        statusword: Raw CiA 402 statusword 0x6041 (or the vendor's equivalent).
        phase: Vendor-neutral :class:`DrivePhase`.
        fault_code: Last fault/EMCY error code (0 if none).
        fault_text: Human-readable text for ``fault_code`` ("" if none).
        emcy_count: EMCY frames received.
        rx_ignored: Frames received that were garbled, unexpected or out of sequence (counted and
            ignored, never raised).
        heartbeat_state: Last NMT state byte seen in the drive's heartbeat (-1 if never).
    """

    __slots__ = (
        "t_s",
        "sample_index",
        "position_rad",
        "velocity_rad_s",
        "torque_nm",
        "current_a",
        "statusword",
        "phase",
        "fault_code",
        "fault_text",
        "emcy_count",
        "rx_ignored",
        "heartbeat_state",
    )

    def __init__(self) -> None:
        self.t_s = 0.0
        self.sample_index = 0
        self.position_rad = 0.0
        self.velocity_rad_s = 0.0
        self.torque_nm = 0.0
        self.current_a = 0.0
        self.statusword = 0
        self.phase = DrivePhase.OFFLINE
        self.fault_code = 0
        self.fault_text = ""
        self.emcy_count = 0
        self.rx_ignored = 0
        self.heartbeat_state = -1

    def as_dict(self) -> dict[str, Any]:
        """Snapshot as a plain dict (allocates; not for the tick)."""
        d = {name: getattr(self, name) for name in self.__slots__}
        d["phase"] = self.phase.value
        return d

    def __repr__(self) -> str:
        return f"DriveState({self.as_dict()})"


@dataclass(frozen=True, slots=True)
class BusConfig:
    """Which CAN bus to open with python-can.

    Attributes:
        interface: Any python-can interface name (``can.interfaces.VALID_INTERFACES``):
            ``socketcan`` (PEAK peak_usb, Kvaser kvaser_usb, candleLight gs_usb, slcand and
            vcan on Linux), ``udp_multicast``, ``virtual``, or a vendor-library interface such
            as ``pcan``, ``kvaser``, ``ixxat``, ``vector``, ``gs_usb`` or ``slcan``. A vendor
            library that is missing is reported when the bus is opened (:func:`open_bus`),
            not here, so a config for the lab PC validates anywhere.
        channel: Channel name (``can0``, ``vcan0``, a multicast group such as ``239.74.163.2``,
            ``PCAN_USBBUS1``, ``0`` for kvaser/ixxat, ``/dev/ttyACM0@115200`` for slcan, or any
            name for ``virtual``).
        bitrate_bps: Nominal bitrate (bit/s); used for bus-load figures and checked by
            ``hil doctor`` against the interface. On socketcan the kernel sets it (``ip link``);
            on the vendor-library interfaces (every one but socketcan, udp_multicast and
            virtual) it is passed to python-can as ``bitrate``.
        kwargs: The interface's own keyword arguments, passed through to ``can.Bus``
            unchanged (e.g. ``{fd: false}`` for pcan, ``{accept_virtual: false}`` for kvaser,
            ``{tty_baudrate: 115200}`` for slcan). ``interface``, ``channel``, ``bitrate``,
            ``receive_own_messages`` and ``port`` are refused here: they have keys of their
            own. Values must be scalars (str, int, float, bool) or lists of them.
        port: UDP port of a ``udp_multicast`` bus, [1024, 65535]; None = python-can's default
            (43113, or ``port`` in its ``CAN_CONFIG`` environment variable). Linux delivers every
            multicast group joined on a port to every socket bound to that port, so two buses on
            one machine are apart only if their *ports* differ, not just their groups.
    """

    interface: str = "udp_multicast"
    channel: str = "239.74.163.2"
    bitrate_bps: int = 1_000_000
    port: int | None = None
    kwargs: Mapping[str, Any] | None = None

    INTERFACES = ("socketcan", "udp_multicast", "virtual")
    """The interfaces that need no vendor hardware (the simulated drive's choices)."""
    KERNEL_BITRATE_INTERFACES = ("socketcan", "udp_multicast", "virtual")
    """Interfaces whose bitrate python-can does not set (``bitrate`` is not passed to them)."""
    RESERVED_KWARGS = ("interface", "channel", "bitrate", "receive_own_messages", "port")

    def __post_init__(self) -> None:
        v.one_of("bus.interface", self.interface, python_can_interfaces())
        _check_bus_kwargs(self.kwargs, self.RESERVED_KWARGS)
        if self.kwargs is not None:
            object.__setattr__(self, "kwargs", dict(self.kwargs))
        if not isinstance(self.channel, str) or not self.channel:
            from hil.errors import ConfigError

            raise ConfigError("must be a non-empty string", key="bus.channel")
        v.integer("bus.bitrate_bps", self.bitrate_bps, 10_000, 1_000_000)
        if self.port is not None:
            v.integer("bus.port", self.port, 1024, 65535)
            if self.interface != "udp_multicast":
                from hil.errors import ConfigError

                raise ConfigError(f"applies to udp_multicast only, not {self.interface}", key="bus.port")

    def can_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus`` and canopen's ``Network.connect`` (set-up only;
        allocates). Own messages are never received (the drivers count foreign frames); an
        explicit ``port`` wins over python-can's ``CAN_CONFIG``."""
        kw: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": False,
        }
        if self.port is not None:
            kw["port"] = self.port
        if self.interface not in self.KERNEL_BITRATE_INTERFACES:
            kw["bitrate"] = self.bitrate_bps
        if self.kwargs:
            kw.update(self.kwargs)
        return kw

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> BusConfig:
        """Build from a YAML mapping; errors name ``source`` and the key."""
        from hil.core.validate import dataclass_from_mapping

        return dataclass_from_mapping(cls, data, "bus", source)


def python_can_interfaces() -> tuple[str, ...]:
    """Every interface name python-can knows (``can.interfaces.VALID_INTERFACES``), sorted.

    Importing ``can.interfaces`` loads no vendor library (python-can imports each backend only
    when a bus of it is opened), so this works on a machine without any adapter.
    """
    try:
        from can.interfaces import VALID_INTERFACES
    except ImportError:  # pragma: no cover - python-can is a dependency
        return BusConfig.INTERFACES
    return tuple(sorted(VALID_INTERFACES))


def _check_bus_kwargs(kwargs: Any, reserved: tuple[str, ...]) -> None:
    from hil.errors import ConfigError

    if kwargs is None:
        return
    if not isinstance(kwargs, Mapping):
        raise ConfigError(
            f"expected a mapping of python-can keyword arguments, got {type(kwargs).__name__}",
            key="bus.kwargs",
        )
    for name, value in kwargs.items():
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"{name!r} is not a keyword argument name", key="bus.kwargs")
        if name in reserved:
            raise ConfigError(
                f"{name!r} has a key of its own",
                key=f"bus.kwargs.{name}",
                allowed="bus.interface, bus.channel, bus.bitrate_bps, bus.port (receive_own_messages "
                "is always false)",
            )
        items = value if isinstance(value, list) else [value]
        if not all(x is None or isinstance(x, (str, int, float, bool)) for x in items):
            raise ConfigError(
                f"unsupported value {value!r}",
                key=f"bus.kwargs.{name}",
                allowed="a string, number, boolean, null or a list of them",
            )


INTERFACE_NEEDS: dict[str, str] = {
    "pcan": "PEAK's PCAN-Basic library (libpcanbasic.so from peak-system.com on Linux, PCANBasic.dll on "
    "Windows); on Linux a PEAK adapter also works without it as SocketCAN (kernel driver peak_usb: "
    "bus.interface socketcan, channel can0)",
    "kvaser": "Kvaser CANlib (libcanlib.so from Kvaser's Linux SDK, canlib32.dll on Windows); on Linux a Kvaser "
    "USB adapter also works without it as SocketCAN (kernel driver kvaser_usb: bus.interface socketcan)",
    "ixxat": "HMS IXXAT VCI (Windows VCI 4 driver) or the IXXAT ECI/socketcan driver on Linux",
    "vector": "Vector XL Driver Library (vxlapi64.dll; Windows only)",
    "gs_usb": "pyusb and gs_usb (pip install 'python-can[gs-usb]') and a udev rule for the device; on Linux a "
    "candleLight adapter also works as SocketCAN (kernel driver gs_usb: bus.interface socketcan)",
    "slcan": "pyserial (pip install 'python-can[serial]'); on Linux you can also attach it with slcand and use "
    "bus.interface socketcan",
    "serial": "pyserial (pip install 'python-can[serial]')",
    "robotell": "pyserial (pip install 'python-can[serial]')",
    "seeedstudio": "pyserial (pip install 'python-can[serial]')",
    "canalystii": "canalystii (pip install 'python-can[canalystii]')",
    "cantact": "cantact (pip install 'python-can[cantact]')",
    "nixnet": "NI-XNET driver and nixnet (pip install 'python-can[nixnet]')",
    "nican": "the NI-CAN driver (Windows)",
    "neovi": "python-ics (pip install 'python-can[neovi]') and Intrepid's libicsneo",
    "etas": "ETAS BOA (Windows)",
    "systec": "SYS TEC USB-CANmodul driver (Windows)",
    "usb2can": "8devices USB2CAN driver (Windows; on Linux use the usb_8dev kernel driver with socketcan)",
    "udp_multicast": "msgpack (pip install 'python-can[multicast]') and a multicast route",
    "socketcan": "a Linux kernel with AF_CAN and the interface up (ip link set can0 up type can bitrate 1000000)",
}
"""What each python-can interface needs to open, for the error at :func:`open_bus`."""


def open_bus(bus: BusConfig) -> Any:
    """Open ``bus`` with python-can (set-up only; blocking).

    Raises:
        NotAvailableError: The interface's library, driver or device is missing, or the channel
            cannot be opened; the message names the interface, the channel and what to install.
    """
    from hil.errors import NotAvailableError

    try:
        import can
    except ImportError as err:  # pragma: no cover - python-can is a dependency
        raise NotAvailableError(f"python-can is not installed: {err}") from err
    try:
        return can.Bus(**bus.can_kwargs())
    except Exception as err:  # vendor backends raise OSError, NameError, CanError, ...
        needs = INTERFACE_NEEDS.get(bus.interface, f"the python-can backend {bus.interface!r} and its driver")
        raise NotAvailableError(
            f"cannot open CAN bus {bus.interface}:{bus.channel}: {type(err).__name__}: {err}. "
            f"The {bus.interface!r} interface needs {needs}"
        ) from err


class DriveABC(abc.ABC):
    """A motor drive as the loop sees it. Subclasses implement the ``_``-prefixed hooks.

    Thread-safety: all methods are called from the loop's thread only, except
    :meth:`shutdown`, which may also run from a signal handler's deferred path.
    """

    bus_ok: bool = True
    """False while the driver judges the bus unhealthy (sustained receive errors, two producers
    of one COB-ID, ...); the service passes it to the supervisor every tick. A plain attribute:
    reading it costs nothing."""

    heartbeat_paused: bool = False
    """Set by the service while it has lost the drive's feedback in FAULT/ESTOP: the master
    heartbeat is withheld, so a drive that no longer hears our commands (lost RPDOs) runs its
    own heartbeat reaction (0x6007: quick stop, which holds the arm) instead of applying the
    last command for ever. Cleared as soon as a fresh sample arrives."""

    position_referenced: bool = True
    """The drive's position is referenced to the joint (an absolute encoder, or an incremental one
    after homing); the service refuses to enable while it is False. Drivers of incremental
    encoders set it at start-up and clear it when the drive reboots (drivers/cia402)."""

    reference_text: str = ""
    """Why the position is (not) referenced, for the clinician and the log."""

    setup_verified: bool = True
    """The drive's safety-critical set-up was written and read back since it last booted; the
    service refuses to enable while it is False."""

    sto_active: bool = False
    """The drive reports its safe torque off active (the hardware e-stop pressed): it cannot
    produce torque; the service refuses to enable and tells the clinician."""

    estop_category: int | None = None
    """The hardware e-stop's stop category on this drive (0: STO at once, 1: quick stop then
    STO, None: not wired to the drive), from the driver's configuration."""

    reinit_required: bool = False
    """The drive rebooted: its full start-up must run again (:meth:`reinitialise`) before enable."""

    def reinitialise(self) -> None:
        """Run the drive's start-up again after it rebooted (blocking; drivers that can reboot)."""
        raise NotImplementedError(f"{type(self).__name__} cannot re-initialise a drive")

    hold_on_shutdown: bool = False
    """Set by the service when it exits without an orderly stop (FAULT, ESTOP, or a powered
    state): :meth:`shutdown` then leaves a powered drive in its quick stop, which holds the arm,
    instead of disabling the power stage (which lets it fall)."""

    def __init__(self) -> None:
        self._is_shutdown = False
        self._is_open = False
        self.state = DriveState()

    if TYPE_CHECKING:  # declared for the type checker only: a registered driver defines it

        @classmethod
        def from_config(
            cls,
            bus: BusConfig,
            section: Mapping[str, Any],
            *,
            period_s: float,
            lockstep: bool,
            source: str | None = None,
        ) -> Self:
            """The driver built from its configuration section (what :func:`drivers.get_driver_class`
            callers use)."""
            ...

    # -- set-up (blocking allowed) -------------------------------------------------------------
    def open(self) -> None:
        """Connect to and configure the drive. Blocking; never call it from the tick.

        Raises:
            NotAvailableError: The bus or a required package is missing.
            InitializationError: The drive does not answer, its identity does not match, or it
                refuses the configuration.
        """
        self._open()
        self._is_open = True

    @abc.abstractmethod
    def _open(self) -> None: ...

    # -- cyclic path (non-blocking except poll's bounded wait) ---------------------------------
    @abc.abstractmethod
    def write(self, torque_nm: float, offset_nm: float) -> None:
        """Stage the joint torque command for the next SYNC.

        Args:
            torque_nm: Target joint torque (Nm), already limited by the safety supervisor.
            offset_nm: Torque offset (Nm), the gravity feed-forward, already limited.
        """

    @abc.abstractmethod
    def send_sync(self) -> None:
        """Transmit the staged command, then SYNC (and the master heartbeat when it is due)."""

    @abc.abstractmethod
    def poll(self, timeout_s: float) -> DriveState:
        """Receive and decode frames; return :attr:`state` (updated in place).

        Args:
            timeout_s: 0 to drain what is queued without waiting; > 0 to wait at most this long
                for the samples answering the last SYNC.

        Raises:
            HilTimeoutError: ``timeout_s > 0`` and the samples did not arrive in time.
        """

    @abc.abstractmethod
    def request_enable(self) -> None:
        """Ask for OPERATION ENABLED; the cyclic path walks the state machine there."""

    @abc.abstractmethod
    def request_disable(self) -> None:
        """Ask for the power stage off (CiA 402 'disable voltage' / 'shutdown')."""

    @abc.abstractmethod
    def request_quick_stop(self) -> None:
        """Ask for the drive's quick-stop reaction (configured by 0x605A)."""

    @abc.abstractmethod
    def request_fault_reset(self) -> None:
        """Ask for a fault reset (controlword bit 7 rising edge)."""

    # -- recovery and feedback health (defaults for drives without them) -----------------------
    def request_resume_hold(self) -> None:
        """Back to torque control from the drive's quick stop without removing torque.

        A CiA 402 drive takes QUICK STOP ACTIVE -> OPERATION ENABLED (transition 16) and the
        RPDO carrying that controlword already carries the staged command, so the arm the
        quick stop holds is never released. Default: :meth:`request_enable`.
        """
        self.request_enable()

    def request_recover(self) -> None:  # noqa: B027 - a deliberate no-op default, not abstract
        """Bring a drive that left its cyclic state (e.g. NMT PRE-OPERATIONAL after its
        heartbeat reaction) back: NMT start, sample counters re-synchronised. Default: nothing."""

    @property
    def feedback_lag_periods(self) -> int:
        """SYNCs sent since the last re-synchronisation that no sample has answered yet
        (0 for a drive that does not count them)."""
        return 0

    # -- tear-down ----------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Disable the drive if possible and release the bus. Idempotent.

        With :attr:`hold_on_shutdown` a drive that is still powered is left in its quick stop
        (holding) rather than disabled."""
        if self._is_shutdown:
            return
        self._is_shutdown = True
        try:
            self._shutdown()
        finally:
            self._is_open = False

    @abc.abstractmethod
    def _shutdown(self) -> None: ...

    def __enter__(self) -> DriveABC:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.shutdown()

    def __del__(self) -> None:
        if getattr(self, "_is_open", False) and not getattr(self, "_is_shutdown", True):
            warnings.warn(f"{type(self).__name__} was not properly shut down", ResourceWarning, stacklevel=2)
