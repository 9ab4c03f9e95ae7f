"""The simulated CiA 402 drive: a maxon EPOS4 object dictionary served on a real CAN bus.

What a master meets on the bus is what a real EPOS4 presents:

- **Object dictionary**: the shipped DCF (``drivers/data/maxon-epos4-50-15-node1.dcf``) loaded
  with ``canopen.import_od`` and served by a ``canopen.LocalNode``'s SDO server, with the access
  types, data types and units of the real drive. Values that live in the drive (statusword,
  actual values, error code and register) are served from the simulation through a read
  callback; writes that configure the drive (PDO communication and mapping, heartbeats, 0x6007,
  0x605A, 0x6060, 0x6076, 0x3001, 0x60A9, ...) are checked as an EPOS4 checks them and refused
  with the CiA 301 abort code a real drive sends. The simulator-only objects 0x5F00..0x5F02
  (fault injection, counters, plant truth) are described in :mod:`drivers.sim.faults`.
- **NMT** (CiA 301): boot-up message, PRE-OPERATIONAL, OPERATIONAL, STOPPED, reset node (the
  application objects return to their DCF values; the arm, being physics, stays where it is)
  and reset communication; PDOs only in OPERATIONAL, SDO and EMCY not in STOPPED. Handled here
  rather than by canopen's ``NmtSlave``, which sends no boot-up on a remote reset and whose
  heartbeat timer could not be silenced by fault injection.
- **Heartbeats**: producer 0x1017, consumer 0x1016 (monitoring starts with the first heartbeat
  received). On a loss: EMCY 0x8130, error register bit 4, the 0x6007 reaction (1 fault, 2
  disable voltage, 3 quick stop per 0x605A) and the 0x1029:01 NMT reaction (0 pre-operational,
  1 none, 2 stopped). The 0x6007 reaction also runs when NMT leaves OPERATIONAL (stop,
  pre-operational, reset communication) while the power stage is on.
- **CiA 402**: the whole power state machine (``drivers.cia402.statemachine.SlaveStateMachine``),
  controlword from RPDO or SDO, statusword bits (incl. 11 internal limit and 12 "drive follows
  the command" in CST). Quick stop per 0x605A: 0 coast; 1/5 slow-down ramp 0x6084; 2/6 quick-stop
  ramp 0x6085; 3/4/7/8 at the current limit; 1..4 then switch on disabled, 5..8 stay in QUICK
  STOP ACTIVE holding the arm at standstill. Fault reaction per 0x605E (0 coast, 1 slow-down
  ramp, 2 quick-stop ramp, 3/4 current limit), then FAULT with the power stage off. Overcurrent
  and encoder faults switch the power stage off at once, as the EPOS4 does for device errors.
  The ramps are tracked by a velocity PI loop tuned to the true plant inertia (25 Hz).
  Disable operation (transition 5), shutdown (8) and disable voltage (9) switch the power stage
  off at once (0x605B/0x605C ramps are not modelled).
- **Holding brake** (``sim.holding_brake_torque_nm``; none by default). The EPOS4 drives a motor
  brake from a digital output (0x3151, "Configuration of digital outputs"; timing in 0x3158
  "Holding brake parameters": :01 rise time, :02 fall time, in ms, :03 state). Modelled: the
  brake is engaged whenever the power stage is off (disable, shutdown, FAULT after any fault
  reaction, including the immediate one of an overcurrent or encoder fault) and released while it
  is on (OPERATION ENABLED, QUICK STOP ACTIVE, FAULT REACTION ACTIVE). Engaged, it grips after the
  fall time 0x3158:02, then acts as a friction torque of up to ``holding_brake_torque_nm`` at the
  joint: it locks the joint if that stops it within the step, else it brakes at that torque.
  0x3158:03 reads 1 while engaged. Not modelled: the rise time on enable (the EPOS4 waits for it
  before OPERATION ENABLED), wear, and which output 0x3151 assigns to the brake (fitted or not is
  this config key).
- **CST** (mode 10; the only mode the simulator implements, so 0x6060 accepts only 10): torque
  = target 0x6071 + offset 0x60B2 (per-mille of 0x6076), converted to motor current with the
  drive's own torque constant 0x3001:05 and clamped at the output current limit 0x3001:02; the
  plant gets actual k_t x current (``sim.robot.k_t_nm_per_a``, which may differ from what the
  drive believes). Halt (controlword bit 8) commands zero torque.
- **PDOs** per whatever the master wrote over SDO to 0x1400../0x1600.. and 0x1800../0x1A00..,
  honouring COB-IDs, the valid bit and the transmission type (RPDO 0..240 applied at the next
  SYNC, 254/255 at once; TPDO 0 and 1..240 every n-th SYNC, 254/255 on change, limited by the
  inhibit time). The cyclic path does not use canopen's PDO machinery: payloads are packed and
  unpacked with ``drivers.cia402.codec.PdoLayout`` built from the mapping.
- **Units**: position 0x6064 in motor increments (``encoder_counts_per_rev`` per motor turn,
  absolute: 0 = forearm horizontal, as after homing), velocity 0x606C in the unit of 0x60A9
  (EPOS4 default rpm; a prefix such as 0xFD = 10^-3 is honoured), torque actual 0x6077 in
  per-mille of 0x6076 (the drive's estimate: current x its k_t), current actual 0x30D1:02 in mA.

Profiles (``sim.profile``, :mod:`drivers.cia402.profiles`): the above is the ``epos4`` profile.
With ``generic`` the drive serves the generic CiA 402 EDS (``drivers/data/generic-cia402-cst.eds``,
or ``sim.dcf_path``): motor data in 0x6075 rated current (mA), 0x6076 rated torque (mNm), 0x6073
max current (per-mille of 0x6075), 0x608F encoder resolution and 0x6091 gear; its torque constant
is 0x6076 / 0x6075; current actual 0x6078 in per-mille of 0x6075; velocity 0x606C in encoder
increments per second where the dictionary has no 0x60A9; no manufacturer objects.

Timing, two modes:

- real time: the physics advances on absolute deadlines of the monotonic clock, ``period_s``
  per step (catching up by up to 20 steps if the process was late, counted in 0x5F01:0A);
  at a SYNC the physics is brought up to date, the TPDOs report the present state, and the
  command received before the SYNC becomes active.
- lockstep: at each SYNC the TPDOs report the present state, the command received before the
  SYNC becomes active, and the physics advances exactly one period: runs are deterministic.

Either way the command a master sends with SYNC k acts from SYNC k on, and the TPDOs answering
SYNC k show the state that the commands up to SYNC k-1 produced (the one-sample delay of a real
CAN loop, see ``drivers/base.py``).

Garbage never stops the drive: malformed frames on a COB-ID it listens to are counted
(0x5F01:03; a too short RPDO also sends EMCY 0x8210, as CiA 301 asks), everything else not for
it is counted as ignored (0x5F01:02); an exception while handling a frame is logged and counted.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import random
import threading
import time
from pathlib import Path
from typing import Any, Callable, Final

import can
import canopen
import canopen.objectdictionary as cod
from canopen.sdo.exceptions import SdoAbortedError

from drivers.base import BusConfig, open_bus
from drivers.cia402 import codec
from drivers.cia402.codec import MappedObject, NmtCommand, NmtState, PdoLayout, UnitScale
from drivers.cia402.statemachine import Cia402State, SlaveStateMachine
from drivers.cia402.profiles import PROFILES, MotorData, VelocityUnit, velocity_rev_s_per_unit
from drivers.sim import faults as F
from drivers.sim.config import SimDriveConfig
from hil.errors import InitializationError, NotAvailableError
from hil.core.plant import ElbowPlant

log = logging.getLogger(__name__)

_RX_LOG_INTERVAL_S: Final = 5.0  # at most one log line per this long about bad received frames
_RX_BACKOFF_AFTER: Final = 20  # consecutive receive errors before the receive loop backs off 10 ms


class _RateLimitedLog:
    """One log line per interval at most; the rest are counted and summed into the next line."""

    __slots__ = ("interval_s", "_last_s", "_suppressed")

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last_s = -math.inf
        self._suppressed = 0

    def __call__(self, level: int, msg: str, *args: Any, exc_info: bool = False) -> None:
        now = time.monotonic()
        if now - self._last_s < self.interval_s:
            self._suppressed += 1
            return
        self._last_s = now
        extra = f" ({self._suppressed} more since the last report)" if self._suppressed else ""
        self._suppressed = 0
        log.log(level, msg + extra, *args, exc_info=exc_info)

DCF_PATH: Final = Path(__file__).resolve().parent.parent / "data" / "maxon-epos4-50-15-node1.dcf"

MODE_CST: Final = 10
SUPPORTED_MODES: Final = frozenset((MODE_CST,))

SW_CST_FOLLOWS: Final = 0x1000  # statusword bit 12 in CST: drive follows the command value

PDO_NOT_VALID: Final = 0x8000_0000
PDO_EXTENDED: Final = 0x2000_0000

ABORT_UNSUPPORTED_ACCESS: Final = 0x0601_0000
ABORT_NOT_IN_OD: Final = 0x0602_0000
ABORT_NOT_MAPPABLE: Final = 0x0604_0041
ABORT_PDO_LENGTH: Final = 0x0604_0042
ABORT_INVALID_VALUE: Final = 0x0609_0030
ABORT_VALUE_TOO_HIGH: Final = 0x0609_0031
ABORT_VALUE_TOO_LOW: Final = 0x0609_0032
ABORT_DEVICE_STATE: Final = 0x0800_0022

EMCY_PDO_LENGTH: Final = 0x8210
EMCY_COMMUNICATION: Final = 0x8100

MAX_CATCH_UP_STEPS: Final = 20
STOP_PI_BANDWIDTH_HZ: Final = 25.0
STOP_PI_INTEGRAL_HZ: Final = 2.0
STANDSTILL_RAD_S: Final = 0.01
STANDSTILL_HOLD_S: Final = 0.02
IDLE_WAKE_S: Final = 0.05


class _NmtEvent(enum.Enum):
    START = "start"
    STOP = "stop"
    PRE_OP = "pre_op"


NMT_TABLE: Final[dict[tuple[NmtState, NmtCommand], NmtState]] = {
    (NmtState.PRE_OPERATIONAL, NmtCommand.START): NmtState.OPERATIONAL,
    (NmtState.STOPPED, NmtCommand.START): NmtState.OPERATIONAL,
    (NmtState.PRE_OPERATIONAL, NmtCommand.STOP): NmtState.STOPPED,
    (NmtState.OPERATIONAL, NmtCommand.STOP): NmtState.STOPPED,
    (NmtState.OPERATIONAL, NmtCommand.ENTER_PRE_OPERATIONAL): NmtState.PRE_OPERATIONAL,
    (NmtState.STOPPED, NmtCommand.ENTER_PRE_OPERATIONAL): NmtState.PRE_OPERATIONAL,
}
"""NMT slave transitions (CiA 301 figure "NMT state diagram"); resets are handled apart
(any state -> INITIALISING -> boot-up -> PRE-OPERATIONAL). Pairs not listed: no change."""


class SimCounters:
    """Frame and event counters (also readable over SDO at 0x5F01)."""

    __slots__ = ("rx_frames", "rx_ignored", "rx_malformed", "sync_count", "tpdo_sent", "tpdo_dropped",
                 "tpdo_corrupted", "rx_dropped", "emcy_sent", "late_steps", "handler_errors", "tx_errors")

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def as_dict(self) -> dict[str, int]:
        """Plain-dict copy."""
        return {name: getattr(self, name) for name in self.__slots__}


_COUNTER_BY_SUB: Final = {1: "rx_frames", 2: "rx_ignored", 3: "rx_malformed", 4: "sync_count", 5: "tpdo_sent",
                          6: "tpdo_dropped", 7: "tpdo_corrupted", 8: "rx_dropped", 9: "emcy_sent", 10: "late_steps"}


class _Tpdo:
    __slots__ = ("number", "cob_id", "trans_type", "layout", "keys", "sync_count", "inhibit_s", "last_tx_s",
                 "last_payload")

    def __init__(self, number: int, cob_id: int, trans_type: int, layout: PdoLayout, inhibit_s: float) -> None:
        self.number = number
        self.cob_id = cob_id
        self.trans_type = trans_type
        self.layout = layout
        self.keys = tuple((e.index, e.subindex) for e in layout.entries)
        self.sync_count = 0
        self.inhibit_s = inhibit_s
        self.last_tx_s = -math.inf
        self.last_payload = b""


class _Rpdo:
    __slots__ = ("number", "cob_id", "trans_type", "layout", "keys", "pending")

    def __init__(self, number: int, cob_id: int, trans_type: int, layout: PdoLayout) -> None:
        self.number = number
        self.cob_id = cob_id
        self.trans_type = trans_type
        self.layout = layout
        self.keys = tuple((e.index, e.subindex) for e in layout.entries)
        self.pending: tuple[int, ...] | None = None


class _TxAdapter:
    """The transport the LocalNode's SDO server answers through (honours silence)."""

    __slots__ = ("_drive",)

    def __init__(self, drive: "SimDrive") -> None:
        self._drive = drive

    def send_message(self, can_id: int, data: bytes | bytearray, remote: bool = False) -> None:
        self._drive._tx(can_id, bytes(data))


class SimDrive:
    """A simulated EPOS4 on a python-can bus (see the module docstring).

    Args:
        bus_config: Which bus to open (``socketcan``, ``udp_multicast``, ``virtual``).
        sim_config: Drive, plant, timing and fault configuration.
        bus: An already open python-can bus to use instead of opening one (not shut down by
            :meth:`stop`).

    Attributes:
        plant: The physics (:class:`hil.core.plant.ElbowPlant`), readable for in-process tests.
        counters: :class:`SimCounters`.
        faults: :class:`drivers.sim.faults.FaultInjector` (the in-process test API).

    Raises:
        InitializationError: The DCF cannot be loaded.
    """

    def __init__(self, bus_config: BusConfig, sim_config: SimDriveConfig, *, bus: can.BusABC | None = None) -> None:
        self.bus_config = bus_config
        self.config = sim_config
        self.node_id = sim_config.node_id
        self._bus = bus
        self._own_bus = bus is None
        self._frame_log = _RateLimitedLog(_RX_LOG_INTERVAL_S)
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.counters = SimCounters()
        self.faults = F.FaultInjector(sim_config.faults, sim_config.seed)
        self._rng = random.Random(sim_config.seed)
        self.plant = ElbowPlant(
            sim_config.robot, sim_config.patient, theta0_rad=sim_config.theta0_rad,
            dtheta0_rad_s=sim_config.dtheta0_rad_s, substeps=sim_config.substeps,
            theta_min_rad=sim_config.theta_min_rad, theta_max_rad=sim_config.theta_max_rad,
        )
        self._spec = PROFILES[sim_config.profile]
        dcf = sim_config.dcf_path or str(self._spec.default_dcf)
        try:
            od = canopen.import_od(str(dcf), self.node_id)
        except Exception as err:  # canopen raises several types for a bad file
            raise InitializationError(f"cannot load the drive's object dictionary {dcf}: {err}") from err
        F.add_simulator_objects(od)
        self.od = od
        self.node = canopen.LocalNode(self.node_id, od)
        # NMT and heartbeats are run here (see the module docstring): detach canopen's NmtSlave
        # from 0x1017 writes, which would start its own periodic heartbeat task.
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_read_callback(self._on_sdo_read)
        self.node.add_write_callback(self._on_sdo_write)
        self._tx_adapter = _TxAdapter(self)
        self.node.sdo.network = self._tx_adapter  # type: ignore[assignment]
        self._period_s = sim_config.period_s
        self._lockstep = sim_config.lockstep
        self._delayed: collections.deque[tuple[float, int, bytes]] = collections.deque()
        self._dead = False  # kill_controller(): nothing handled or sent any more; the plant goes on
        self._post_store: list[Callable[[], None]] = []
        self._sample: dict[tuple[int, int], int] = {}
        self._reset_application()

    # ==========================================================================================
    # life cycle
    # ==========================================================================================
    def open_bus(self) -> None:
        """Open the configured bus (done by :meth:`start` / :meth:`run` if needed).

        Raises:
            NotAvailableError: python-can cannot open it (no AF_CAN, no multicast route, ...).
        """
        if self._bus is not None:
            return
        bc = self.bus_config
        try:
            self._bus = open_bus(bc)
        except NotAvailableError as err:
            hint = ""
            if bc.interface == "udp_multicast":
                hint = (" (udp_multicast needs a multicast route: in a loopback-only namespace run "
                        "'ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo')")
            elif bc.interface == "socketcan":
                hint = " (this kernel may have no AF_CAN: run inside tools/uml-vcan.sh)"
            raise NotAvailableError(f"{err}{hint}") from err

    def start(self, ready_timeout_s: float = 5.0) -> None:
        """Open the bus, boot (boot-up message) and serve in a background thread.

        Raises:
            NotAvailableError: The bus cannot be opened.
            InitializationError: The drive did not come up within ``ready_timeout_s``.
        """
        if self._thread is not None:
            raise RuntimeError("SimDrive already started")
        self.open_bus()
        self._stop_event.clear()
        self._thread = threading.Thread(target=self._run_guarded, name=f"sim-drive-{self.node_id}", daemon=False)
        self._thread.start()
        if not self._ready.wait(ready_timeout_s):
            self.stop()
            raise InitializationError("simulated drive did not boot in time")
        if self._error is not None:
            err = self._error
            self.stop()
            raise InitializationError(f"simulated drive failed at start: {err}") from err

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving, join the thread and close the bus if this object opened it. Idempotent."""
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("sim drive thread did not stop within %.1f s", timeout_s)
            self._thread = None
        if self._own_bus and self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    def run(self, stop_event: threading.Event | None = None, on_ready: Callable[[], None] | None = None) -> None:
        """Serve in the calling thread until ``stop_event`` is set (the CLI's main loop).

        Raises:
            NotAvailableError: The bus cannot be opened.
        """
        self.open_bus()
        if stop_event is not None:
            self._stop_event = stop_event
        try:
            self._serve(on_ready)
        finally:
            if self._own_bus and self._bus is not None:
                self._bus.shutdown()
                self._bus = None

    def __enter__(self) -> "SimDrive":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run_guarded(self) -> None:
        try:
            self._serve(self._ready.set)
        except BaseException as err:  # keep it for start(); never kill the interpreter
            self._error = err
            log.exception("simulated drive stopped on an error")
            self._ready.set()

    # ==========================================================================================
    # reset / initial values
    # ==========================================================================================
    def _reset_application(self) -> None:
        """Power-on / reset node: every object to its DCF value, then the config's values."""
        self.node.data_store.clear()
        self._apply_config_values()
        self._reset_drive_state()
        self._reset_communication_state()

    def _apply_config_values(self) -> None:
        cfg = self.config
        n = self.node_id

        put = self._store
        put(0x1014, 0, codec.COB_EMCY_BASE + n)
        put(0x1200, 1, codec.COB_SDO_RX_BASE + n)
        put(0x1200, 2, codec.COB_SDO_TX_BASE + n)
        for i, base in enumerate((0x200, 0x300, 0x400, 0x500)):
            old = self._od_int(0x1400 + i, 1)
            put(0x1400 + i, 1, (old & ~0x7FF) | (base + n))
        for i, base in enumerate((0x180, 0x280, 0x380, 0x480)):
            old = self._od_int(0x1800 + i, 1)
            put(0x1800 + i, 1, (old & ~0x7FF) | (base + n))
        put(0x1017, 0, cfg.producer_heartbeat_ms)
        gear = cfg.gear_ratio
        gear_num, gear_den = (int(round(gear)), 1) if abs(gear - round(gear)) < 1e-9 else (int(round(gear * 1000)), 1000)
        spec = self._spec
        if spec.motor_data is MotorData.EPOS4:
            put(0x2000, 0, n)
            put(0x3000, 5, cfg.encoder_counts_per_rev)
            put(0x3001, 1, round(cfg.nominal_current_a * 1000))
            put(0x3001, 2, round(cfg.current_limit_a * 1000))
            put(0x3001, 5, round(cfg.motor_k_t_nm_per_a * 1e6))
            put(0x6076, 0, round(cfg.rated_torque_nm / spec.rated_torque_unit_nm))
            put(0x3003, 1, gear_num)
            put(0x3003, 2, gear_den)
        else:  # CiA 402 objects: rated current (mA), rated torque (mNm), max current (per-mille)
            put(0x608F, 1, cfg.encoder_counts_per_rev)
            put(0x608F, 2, 1)
            put(0x6075, 0, round(cfg.nominal_current_a / spec.rated_current_unit_a))
            put(0x6076, 0, round(cfg.rated_torque_nm / spec.rated_torque_unit_nm))
            put(0x6073, 0, round(cfg.current_limit_a / cfg.nominal_current_a * 1000))
            put(0x6091, 1, gear_num)
            put(0x6091, 2, gear_den)

    def _reset_drive_state(self) -> None:
        self._sm = SlaveStateMachine(quick_stop_option=self._od_int(0x605A, 0))
        self._sm.complete()  # transition 1: self-test passed -> SWITCH ON DISABLED
        self._controlword = 0
        self._target_pm = 0
        self._offset_pm = 0
        self._mode = self._od_int(0x6060, 0)
        self._error_code = 0
        self._error_register = 0
        self._encoder_fault = False
        self._frozen_counts = 0
        self._current_a = 0.0
        self._current_demand_a = 0.0
        self._internal_limit = False
        self._stop_ramp_active = False
        self._stop_v_ref = 0.0
        self._stop_integral = 0.0
        self._stop_decel = 0.0
        self._standstill_s = 0.0
        self._brake_off_s = 0.0  # how long the power stage has been off (the brake's fall time runs)
        self._reload_drive_params()

    def _reset_communication_state(self) -> None:
        self._nmt = NmtState.BOOTUP
        self._consumers: dict[int, float] = {}
        self._hb_last_rx: dict[int, float] = {}
        self._hb_lost: set[int] = set()
        self._next_hb_tx_s = math.inf
        self._pdo_dirty = True
        self._hb_dirty = True
        self._pending_silent_ms: int | None = None
        self._tpdos: list[_Tpdo] = []
        self._rpdos: list[_Rpdo] = []
        self._dispatch: dict[int, Callable[[can.Message], None]] = {}
        self._own_ids: frozenset[int] = frozenset()
        self._sync_cob = codec.COB_SYNC
        self._rebuild()

    def _reload_drive_params(self) -> None:
        """Cache the live OD values the physics uses every step."""
        cfg = self.config
        spec = self._spec
        self._rated_nm = self._od_int(0x6076, 0) * spec.rated_torque_unit_nm
        if spec.motor_data is MotorData.EPOS4:
            self._rated_current_a = self._od_int(0x3001, 1) * 1e-3
            self._kt_motor = self._od_int(0x3001, 5) * 1e-6
            self._current_limit_a = self._od_int(0x3001, 2) * 1e-3
        else:  # the drive's k_t is what its rated torque and current say
            self._rated_current_a = self._od_int(0x6075, 0) * spec.rated_current_unit_a
            self._kt_motor = self._rated_nm / self._rated_current_a
            self._current_limit_a = self._od_int(0x6073, 0) * 1e-3 * self._rated_current_a
        self._quick_stop_option = self._od_int(0x605A, 0)
        self._fault_reaction_option = self._od_int(0x605E, 0)
        self._abort_option = self._od_int(0x6007, 0)
        self._comm_error_behaviour = self._od_int(0x1029, 1)
        if 0x60A9 in self.od:
            vel_unit = codec.decode_si_unit_velocity(self._od_int(0x60A9, 0))
        else:  # no SI unit object: this (generic) drive reports encoder increments per second
            vel_unit = velocity_rev_s_per_unit(VelocityUnit.INCREMENTS_PER_S, cfg.encoder_counts_per_rev, None)
        self._scale = UnitScale(self._rated_nm, cfg.gear_ratio, cfg.encoder_counts_per_rev, vel_unit)
        # joint rad/s^2 per (velocity unit per second at the motor: rpm/s on the EPOS4)
        acc_scale = 2.0 * math.pi * vel_unit / cfg.gear_ratio
        self._slow_down_decel = self._od_int(0x6084, 0) * acc_scale
        self._quick_stop_decel = self._od_int(0x6085, 0) * acc_scale
        self._brake_nm = cfg.holding_brake_torque_nm or 0.0
        self._brake_fall_s = self._od_int(0x3158, 2) * 1e-3 if 0x3158 in self.od else 0.0
        if hasattr(self, "_sm"):
            self._sm.quick_stop_option = self._quick_stop_option if 0 <= self._quick_stop_option <= 8 else 2
        j = self.plant.j_total_kgm2
        self._stop_kp = j * 2.0 * math.pi * STOP_PI_BANDWIDTH_HZ
        self._stop_ki = self._stop_kp * 2.0 * math.pi * STOP_PI_INTEGRAL_HZ

    # ==========================================================================================
    # OD helpers
    # ==========================================================================================
    def _obj(self, index: int, sub: int) -> cod.ODVariable:
        obj = self.od[index]
        if isinstance(obj, cod.ODVariable):
            return obj
        return obj[sub]

    def _od_int(self, index: int, sub: int) -> int:
        """Stored (or DCF) value of an object, bypassing the dynamic read callback."""
        obj = self._obj(index, sub)
        try:
            raw = self.node.data_store[index][sub]
        except KeyError:
            value = obj.value if obj.value is not None else obj.default
            return int(value) if value is not None else 0
        return obj.decode_raw(raw)

    def _store(self, index: int, sub: int, value: Any) -> None:
        obj = self._obj(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    # ==========================================================================================
    # PDO / heartbeat configuration -> run-time tables
    # ==========================================================================================
    def _rebuild(self) -> None:
        """Rebuild dispatch tables from the OD (after a PDO / heartbeat / NMT change)."""
        n = self.node_id
        self._tpdos = []
        self._rpdos = []
        for i in range(4):
            cob = self._od_int(0x1800 + i, 1)
            layout = self._safe_layout(0x1A00 + i)
            if cob & PDO_NOT_VALID or cob & PDO_EXTENDED or layout is None:
                continue
            inhibit_s = self._od_int(0x1800 + i, 3) * 100e-6
            self._tpdos.append(_Tpdo(i + 1, cob & 0x7FF, self._od_int(0x1800 + i, 2), layout, inhibit_s))
        for i in range(4):
            cob = self._od_int(0x1400 + i, 1)
            layout = self._safe_layout(0x1600 + i)
            if cob & PDO_NOT_VALID or cob & PDO_EXTENDED or layout is None:
                continue
            self._rpdos.append(_Rpdo(i + 1, cob & 0x7FF, self._od_int(0x1400 + i, 2), layout))
        self._consumers = {}
        for sub in range(1, self._od_int(0x1016, 0) + 1):
            value = self._od_int(0x1016, sub)
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if ms and 1 <= node <= 127:
                self._consumers[node] = ms / 1000.0
        self._hb_last_rx = {k: v for k, v in self._hb_last_rx.items() if k in self._consumers}
        self._hb_lost &= set(self._consumers)
        self._sync_cob = self._od_int(0x1005, 0) & 0x7FF
        dispatch: dict[int, Callable[[can.Message], None]] = {
            codec.COB_NMT: self._on_nmt,
            self._sync_cob: self._on_sync,
            codec.COB_SDO_RX_BASE + n: self._on_sdo,
        }
        for node in self._consumers:
            dispatch[codec.COB_HEARTBEAT_BASE + node] = self._on_heartbeat
        for rpdo in self._rpdos:
            dispatch[rpdo.cob_id] = self._make_rpdo_handler(rpdo)
        self._dispatch = dispatch
        self._own_ids = frozenset(
            [codec.COB_SDO_TX_BASE + n, codec.COB_EMCY_BASE + n, codec.COB_HEARTBEAT_BASE + n]
            + [t.cob_id for t in self._tpdos]
        )
        self._pdo_dirty = False

    def _safe_layout(self, map_index: int) -> PdoLayout | None:
        try:
            return self._layout(map_index)
        except (KeyError, ValueError) as err:
            log.warning("PDO mapping 0x%04X unusable, PDO disabled: %s", map_index, err)
            return None

    def _layout(self, map_index: int) -> PdoLayout | None:
        count = self._od_int(map_index, 0)
        if count == 0:
            return None
        entries = []
        for sub in range(1, count + 1):
            index, subindex, bits = codec.decode_mapping_entry(self._od_int(map_index, sub))
            obj = self._obj(index, subindex)
            entries.append(MappedObject(index, subindex, bits, obj.data_type in cod.SIGNED_TYPES))
        return PdoLayout(entries)

    def _check_mapping(self, map_index: int, count: int) -> None:
        """Validate the first ``count`` entries of a mapping object (SDO abort on error)."""
        rx = map_index < 0x1A00
        total = 0
        for sub in range(1, count + 1):
            index, subindex, bits = codec.decode_mapping_entry(self._od_int(map_index, sub))
            obj = self._mappable(index, subindex, bits, rx)
            total += len(obj)
        if total > 64:
            raise SdoAbortedError(ABORT_PDO_LENGTH)

    def _mappable(self, index: int, subindex: int, bits: int, rx: bool) -> cod.ODVariable:
        if index not in self.od:
            raise SdoAbortedError(ABORT_NOT_IN_OD)
        try:
            obj = self._obj(index, subindex)
        except KeyError:
            raise SdoAbortedError(0x0609_0011) from None
        if not obj.pdo_mappable or (rx and not obj.writable) or (not rx and not obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if obj.data_type not in cod.INTEGER_TYPES or len(obj) != bits or bits not in (8, 16, 32):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        return obj

    # ==========================================================================================
    # the loop
    # ==========================================================================================
    def _serve(self, on_ready: Callable[[], None] | None) -> None:
        bus = self._bus
        assert bus is not None
        self._boot()
        if on_ready is not None:
            on_ready()
        now = time.monotonic()
        self._next_step_s = now + self._period_s
        stop = self._stop_event
        recv = bus.recv
        rx_log = _RateLimitedLog(_RX_LOG_INTERVAL_S)
        errors_in_row = 0
        while not stop.is_set():
            now = time.monotonic()
            deadline = now + IDLE_WAKE_S
            if not self._lockstep and self._next_step_s < deadline:
                deadline = self._next_step_s
            if self._next_hb_tx_s < deadline:
                deadline = self._next_hb_tx_s
            if self._delayed and self._delayed[0][0] < deadline:
                deadline = self._delayed[0][0]
            for node, last in self._hb_last_rx.items():
                expiry = last + self._consumers[node]
                if node not in self._hb_lost and expiry < deadline:
                    deadline = expiry
            timeout = deadline - now
            try:
                msg = recv(timeout if timeout > 0.0 else 0.0)
            except Exception as err:  # noqa: BLE001 - garbage on the bus (an undecodable datagram) never stops the drive
                self.counters.handler_errors += 1
                self.counters.rx_malformed += 1
                rx_log(logging.WARNING, "bus receive failed: %s: %s", type(err).__name__, err)
                errors_in_row += 1
                if errors_in_row >= _RX_BACKOFF_AFTER:  # the bus itself is broken, not one datagram
                    errors_in_row = 0
                    stop.wait(0.01)
                self._on_time(time.monotonic())
                continue
            errors_in_row = 0
            if msg is not None:
                self._on_frame(msg)
            self._on_time(time.monotonic())
        log.info("simulated drive %d stopped", self.node_id)

    def _boot(self) -> None:
        """INITIALISING -> boot-up message -> PRE-OPERATIONAL."""
        self._nmt = NmtState.BOOTUP
        self._tx(codec.COB_HEARTBEAT_BASE + self.node_id, codec.HEARTBEAT_DATA[NmtState.BOOTUP])
        self._nmt = NmtState.PRE_OPERATIONAL
        self._schedule_heartbeat(time.monotonic(), restart=True)
        log.info("simulated drive %d booted (pre-operational)", self.node_id)

    def _on_time(self, now: float) -> None:
        if not self._lockstep:
            steps = 0
            while now >= self._next_step_s:
                if steps >= MAX_CATCH_UP_STEPS:
                    lag = int((now - self._next_step_s) / self._period_s) + 1
                    self.counters.late_steps += lag
                    self._next_step_s += lag * self._period_s
                    break
                self._physics_step(now)
                self._next_step_s += self._period_s
                steps += 1
            if steps > 1:
                self.counters.late_steps += steps - 1
        if now >= self._next_hb_tx_s:
            if self._nmt is not NmtState.BOOTUP:
                self._tx(codec.COB_HEARTBEAT_BASE + self.node_id, codec.HEARTBEAT_DATA[self._nmt])
            self._schedule_heartbeat(now)
        while self._delayed and self._delayed[0][0] <= now:
            _, cob, data = self._delayed.popleft()
            self._tx(cob, data, now=now)
        for node, last in self._hb_last_rx.items():
            if node not in self._hb_lost and now > last + self._consumers[node]:
                self._hb_lost.add(node)
                self._on_heartbeat_lost(node)
                break  # the dict may have changed (NMT reaction)
        if self._pending_silent_ms is not None:
            self.faults.set_silent_ms(self._pending_silent_ms, now)
            self._pending_silent_ms = None

    def _schedule_heartbeat(self, now: float, restart: bool = False) -> None:
        period_ms = self._od_int(0x1017, 0)
        if period_ms == 0:
            self._next_hb_tx_s = math.inf
        elif restart or self._next_hb_tx_s == math.inf:
            self._next_hb_tx_s = now + period_ms / 1000.0
        else:
            self._next_hb_tx_s += period_ms / 1000.0
            if self._next_hb_tx_s < now:  # we were late: do not send a burst
                self._next_hb_tx_s = now + period_ms / 1000.0

    # ==========================================================================================
    # receive path
    # ==========================================================================================
    def _on_frame(self, msg: can.Message) -> None:
        if self._dead:
            return
        self.counters.rx_frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.counters.rx_ignored += 1
            return
        cob = msg.arbitration_id
        handler = self._dispatch.get(cob)
        if handler is None:
            if cob not in self._own_ids:
                self.counters.rx_ignored += 1
            else:
                self.counters.rx_frames -= 1  # our own echo (udp_multicast): not traffic for us
            return
        try:
            handler(msg)
        except Exception:  # a frame must never stop the drive
            self.counters.handler_errors += 1
            self.counters.rx_malformed += 1
            self._frame_log(logging.ERROR, "error handling frame 0x%03X %s", cob, bytes(msg.data).hex(), exc_info=True)
        if self._pdo_dirty:
            self._rebuild()

    def _on_nmt(self, msg: can.Message) -> None:
        try:
            command, node = codec.decode_nmt(msg.data)
        except ValueError:
            self.counters.rx_malformed += 1
            return
        if node not in (0, self.node_id):
            self.counters.rx_ignored += 1
            return
        now = time.monotonic()
        if command is NmtCommand.RESET_NODE:
            self._abort_connection_reaction(EMCY_COMMUNICATION)
            self._reset_application()
            self._boot()
            return
        if command is NmtCommand.RESET_COMMUNICATION:
            self._abort_connection_reaction(EMCY_COMMUNICATION)
            for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.node.data_store[index]
            self._apply_config_values()
            self._reload_drive_params()
            self._reset_communication_state()
            self._boot()
            return
        new = NMT_TABLE.get((self._nmt, command), self._nmt)
        if new is self._nmt:
            return
        if self._nmt is NmtState.OPERATIONAL:
            self._abort_connection_reaction(EMCY_COMMUNICATION)
        log.info("node %d NMT %s -> %s", self.node_id, self._nmt.name, new.name)
        self._nmt = new
        for rpdo in self._rpdos:
            rpdo.pending = None
        if self._od_int(0x1017, 0):
            self._tx(codec.COB_HEARTBEAT_BASE + self.node_id, codec.HEARTBEAT_DATA[new], now=now)

    def _on_sdo(self, msg: can.Message) -> None:
        if self._nmt is NmtState.STOPPED:
            self.counters.rx_ignored += 1
            return
        if len(msg.data) != 8:
            self.counters.rx_malformed += 1
            return
        self._post_store.clear()
        self.node.sdo.on_request(msg.arbitration_id, bytes(msg.data), msg.timestamp)
        for fn in self._post_store:
            fn()
        self._post_store.clear()

    def _on_heartbeat(self, msg: can.Message) -> None:
        try:
            codec.decode_heartbeat(msg.data)
        except ValueError:
            self.counters.rx_malformed += 1
            return
        node = msg.arbitration_id - codec.COB_HEARTBEAT_BASE
        self._hb_last_rx[node] = time.monotonic()
        self._hb_lost.discard(node)

    def _make_rpdo_handler(self, rpdo: _Rpdo) -> Callable[[can.Message], None]:
        def handler(msg: can.Message) -> None:
            if self._nmt is not NmtState.OPERATIONAL:
                self.counters.rx_ignored += 1
                return
            data = msg.data
            size = rpdo.layout.size
            if len(data) < size:
                self.counters.rx_malformed += 1
                self._emcy(EMCY_PDO_LENGTH, self._error_register | F.ERR_REG_COMMUNICATION)
                return
            if self.faults.drop_rx():
                self.counters.rx_dropped += 1
                return
            values = rpdo.layout.decode(bytes(data[:size]))
            if rpdo.trans_type <= 240:
                rpdo.pending = values
            else:
                self._apply_rpdo(rpdo.keys, values)
        return handler

    def _apply_rpdo(self, keys: tuple[tuple[int, int], ...], values: tuple[int, ...]) -> None:
        for key, value in zip(keys, values):
            if key == (0x6040, 0):
                self._on_controlword(value)
            elif key == (0x6071, 0):
                self._target_pm = value
            elif key == (0x60B2, 0):
                self._offset_pm = value
            elif key == (0x6060, 0):
                if value in SUPPORTED_MODES:
                    self._mode = value
            else:
                self._store(key[0], key[1], value)

    def _on_sync(self, msg: can.Message) -> None:
        if len(msg.data) > 1:
            self.counters.rx_malformed += 1
            return
        if self.faults.drop_rx():
            self.counters.rx_dropped += 1
            return
        self.counters.sync_count += 1
        now = time.monotonic()
        if not self._lockstep:
            self._on_time(now)  # physics up to date before sampling
        if self._nmt is NmtState.OPERATIONAL:
            self._refresh_sample()
            for tpdo in self._tpdos:
                tt = tpdo.trans_type
                if tt == 0:
                    self._send_tpdo(tpdo, now)
                elif tt <= 240:
                    tpdo.sync_count += 1
                    if tpdo.sync_count >= tt:
                        tpdo.sync_count = 0
                        self._send_tpdo(tpdo, now)
            for rpdo in self._rpdos:
                if rpdo.pending is not None:
                    values, rpdo.pending = rpdo.pending, None
                    self._apply_rpdo(rpdo.keys, values)
        if self._lockstep:
            self._physics_step(now)

    # ==========================================================================================
    # transmit path
    # ==========================================================================================
    def _tx(self, can_id: int, data: bytes, *, now: float | None = None) -> bool:
        if self._dead:
            return False
        if self.faults.silent_until_s and self.faults.is_silent(time.monotonic() if now is None else now):
            return False
        bus = self._bus
        if bus is None:
            return False
        try:
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False), timeout=0.05)
        except can.CanError as err:
            self.counters.tx_errors += 1
            if self.counters.tx_errors == 1 or self.counters.tx_errors % 1000 == 0:
                log.warning("transmit of 0x%03X failed (%d so far): %s", can_id, self.counters.tx_errors, err)
            return False
        return True

    def _send_tpdo(self, tpdo: _Tpdo, now: float) -> None:
        sample = self._sample
        values = [sample[k] if k in sample else self._od_int(k[0], k[1]) for k in tpdo.keys]
        payload = tpdo.layout.encode(values)
        tpdo.last_payload = payload
        tpdo.last_tx_s = now
        faults = self.faults
        if faults.drop_tpdo():
            self.counters.tpdo_dropped += 1
            return
        if faults.corrupt_tpdo():
            self.counters.tpdo_corrupted += 1
            payload = faults.corrupt(payload)
        if faults.delay_tpdo_s > 0.0:
            self._delayed.append((now + faults.delay_tpdo_s, tpdo.cob_id, payload))
            self.counters.tpdo_sent += 1
            return
        if self._tx(tpdo.cob_id, payload, now=now):
            self.counters.tpdo_sent += 1

    def _send_event_tpdos(self, now: float) -> None:
        for tpdo in self._tpdos:
            if tpdo.trans_type >= 254 and now - tpdo.last_tx_s >= tpdo.inhibit_s:
                sample = self._sample
                values = [sample[k] if k in sample else self._od_int(k[0], k[1]) for k in tpdo.keys]
                if tpdo.layout.encode(values) != tpdo.last_payload:
                    self._send_tpdo(tpdo, now)

    def _emcy(self, code: int, register: int) -> None:
        if self._nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            cob = self._od_int(0x1014, 0)
            if not cob & PDO_NOT_VALID and self._tx(cob & 0x7FF, codec.encode_emcy(code, register)):
                self.counters.emcy_sent += 1

    # ==========================================================================================
    # CiA 402 and physics
    # ==========================================================================================
    def _on_controlword(self, controlword: int) -> None:
        before = self._sm.state
        self._controlword = controlword
        after = self._sm.on_controlword(controlword)
        if after is before:
            return
        self._on_state_change(before, after)

    def _on_state_change(self, before: Cia402State, after: Cia402State) -> None:
        log.info("node %d CiA 402 %s -> %s", self.node_id, before.name, after.name)
        if before is Cia402State.FAULT and after is Cia402State.SWITCH_ON_DISABLED:
            self._error_code = 0
            self._error_register = 0
            self._encoder_fault = False
            self._emcy(0x0000, 0)
        if after is Cia402State.OPERATION_ENABLED:
            self._stop_ramp_active = False
        elif after is Cia402State.QUICK_STOP_ACTIVE:
            self._begin_stop(self._quick_stop_option, quick_stop=True)

    def _begin_stop(self, option: int, *, quick_stop: bool) -> None:
        """Start a stop ramp: quick stop (0x605A option) or fault reaction (0x605E option)."""
        if quick_stop:
            kind = {0: 0, 1: 1, 2: 2, 3: 3, 4: 3, 5: 1, 6: 2, 7: 3, 8: 3}.get(option, 2)
        else:
            kind = {0: 0, 1: 1, 2: 2, 3: 3, 4: 3}.get(option, 2)
        if kind == 0:
            self._stop_ramp_active = False
            self._sm.complete()  # coast: power off at once
            return
        self._stop_decel = {1: self._slow_down_decel, 2: self._quick_stop_decel, 3: math.inf}[kind]
        self._stop_v_ref = self.plant.dtheta_rad_s
        # bumpless: the velocity PI takes over from the torque being applied, so the load it was
        # holding (gravity) does not make the arm sag while the integral builds up (15 mrad here)
        kt_joint = self._kt_motor * self.config.gear_ratio
        torque_limit = self._current_limit_a * kt_joint
        self._stop_integral = min(max(self._current_a * kt_joint, -torque_limit), torque_limit)
        self._standstill_s = 0.0
        self._stop_ramp_active = True

    def _raise_fault(self, code: int, *, immediate: bool) -> None:
        if self._sm.state is Cia402State.FAULT and self._error_code:
            return
        register = F.ERROR_REGISTER_FOR.get(code, F.ERR_REG_GENERIC)
        self._error_code = code
        self._error_register |= register
        self._push_error_history(code)
        self._emcy(code, self._error_register)
        before = self._sm.state
        power_on = self._sm.power_stage_on
        self._sm.raise_fault()
        if code == F.FAULT_ENCODER:
            self._encoder_fault = True
            self._frozen_counts = self._scale.rad_to_counts(self.plant.theta_rad)
        log.warning("node %d fault 0x%04X (%s -> fault)", self.node_id, code, before.name)
        if immediate or not power_on:
            self._stop_ramp_active = False
            self._sm.complete()  # FAULT REACTION ACTIVE -> FAULT
        else:
            self._begin_stop(self._fault_reaction_option, quick_stop=False)

    def _push_error_history(self, code: int) -> None:
        count = self._od_int(0x1003, 0)
        depth = len(self.od[0x1003]) - 1
        for sub in range(min(count + 1, depth), 1, -1):
            self._store(0x1003, sub, self._od_int(0x1003, sub - 1))
        self._store(0x1003, 1, code)
        self._store(0x1003, 0, min(count + 1, depth))

    def _abort_connection_reaction(self, code: int) -> None:
        """0x6007 reaction to a communication loss, while the power stage is on."""
        if not self._sm.power_stage_on or self._sm.state is Cia402State.FAULT_REACTION_ACTIVE:
            return
        option = self._abort_option
        if option == 1:
            self._raise_fault(code, immediate=False)
        elif option == 2:
            self._on_controlword(0x0000)  # disable voltage
        elif option == 3:
            self._on_controlword(0x0002)  # quick stop

    def _on_heartbeat_lost(self, node: int) -> None:
        log.warning("node %d: heartbeat of node %d lost", self.node_id, node)
        self._error_register |= F.ERR_REG_GENERIC | F.ERR_REG_COMMUNICATION
        if self._abort_option != 1:  # the fault path sends its own EMCY
            self._push_error_history(F.FAULT_HEARTBEAT)
            self._emcy(F.FAULT_HEARTBEAT, self._error_register)
        self._abort_connection_reaction(F.FAULT_HEARTBEAT)
        behaviour = self._comm_error_behaviour
        if behaviour == 0 and self._nmt is NmtState.OPERATIONAL:
            self._nmt = NmtState.PRE_OPERATIONAL
        elif behaviour == 2:
            self._nmt = NmtState.STOPPED

    def _physics_step(self, now: float) -> None:
        dt = self._period_s
        plant = self.plant
        faults = self.faults
        faults.on_sim_time(plant.t_s, now)
        if faults.pending_fault:
            code, faults.pending_fault = faults.pending_fault, 0
            self._raise_fault(code, immediate=code in (F.FAULT_OVERCURRENT, F.FAULT_ENCODER))
        state = self._sm.state
        limit = self._current_limit_a
        if state is Cia402State.OPERATION_ENABLED:
            if self._mode == MODE_CST and not self._controlword & 0x0100:
                demand = (self._target_pm + self._offset_pm) * 1e-3 * self._rated_nm / self._kt_motor
            else:
                demand = 0.0
        elif self._stop_ramp_active and state in (Cia402State.QUICK_STOP_ACTIVE, Cia402State.FAULT_REACTION_ACTIVE):
            demand = self._stop_current(dt, limit)
        else:
            demand = 0.0
        if demand > limit:
            current, self._internal_limit = limit, True
        elif demand < -limit:
            current, self._internal_limit = -limit, True
        else:
            current, self._internal_limit = demand, False
        self._current_demand_a = demand
        self._current_a = current
        motor_nm = plant.robot.k_t_nm_per_a * current
        if self._brake_nm > 0.0 and not self._sm.power_stage_on:
            self._brake_off_s += dt
            if self._brake_off_s >= self._brake_fall_s:
                motor_nm += self._brake_torque(motor_nm, dt)
        else:
            self._brake_off_s = 0.0
        plant.step(motor_nm, dt)
        if self._tpdos and self._nmt is NmtState.OPERATIONAL and any(t.trans_type >= 254 for t in self._tpdos):
            self._refresh_sample()
            self._send_event_tpdos(now)

    def _brake_torque(self, motor_nm: float, dt: float) -> float:
        """The closed holding brake's torque at the joint (Nm): a friction of up to its rating.

        If the brake can stop the joint within this step (and hold it against the load), the
        joint is locked: its velocity is zeroed and the brake cancels the load exactly, so the
        plant's own stiction keeps it still. Otherwise the brake slips at its full torque.
        """
        plant = self.plant
        v = plant.dtheta_rad_s
        load = motor_nm - plant.gravity_torque_nm(plant.theta_rad)
        need = -plant.j_total_kgm2 * v / dt - load
        cap = self._brake_nm
        if -cap <= need <= cap:
            plant.dtheta_rad_s = 0.0
            return -load
        return cap if need > 0.0 else -cap

    @property
    def brake_engaged(self) -> bool:
        """A holding brake is fitted and engaged (power stage off; 0x3158:03)."""
        return self._brake_nm > 0.0 and not self._sm.power_stage_on

    def _stop_current(self, dt: float, limit: float) -> float:
        """Velocity PI tracking the stop ramp to standstill; returns the current demand (A)."""
        plant = self.plant
        v = plant.dtheta_rad_s
        step = self._stop_decel * dt
        if abs(self._stop_v_ref) <= step:
            self._stop_v_ref = 0.0
        else:
            self._stop_v_ref -= step if self._stop_v_ref > 0 else -step
        err = self._stop_v_ref - v
        kt_joint = self._kt_motor * self.config.gear_ratio
        torque_limit = limit * kt_joint
        self._stop_integral += self._stop_ki * err * dt
        if self._stop_integral > torque_limit:
            self._stop_integral = torque_limit
        elif self._stop_integral < -torque_limit:
            self._stop_integral = -torque_limit
        torque = self._stop_kp * err + self._stop_integral
        if self._stop_v_ref == 0.0 and abs(v) < STANDSTILL_RAD_S:
            self._standstill_s += dt
            if self._standstill_s >= STANDSTILL_HOLD_S:
                state = self._sm.state
                if state is Cia402State.FAULT_REACTION_ACTIVE or (
                    state is Cia402State.QUICK_STOP_ACTIVE and self._quick_stop_option not in (5, 6, 7, 8)
                ):
                    self._stop_ramp_active = False
                    self._sm.complete()
                    return 0.0
        else:
            self._standstill_s = 0.0
        return torque / kt_joint

    # ==========================================================================================
    # values in drive units
    # ==========================================================================================
    def _statusword(self) -> int:
        sm = self._sm
        sw = sm.statusword(internal_limit=self._internal_limit and sm.state is Cia402State.OPERATION_ENABLED,
                           warning=bool(self._error_register) and sm.state is not Cia402State.FAULT)
        if sm.state is Cia402State.OPERATION_ENABLED and self._mode == MODE_CST:
            sw |= SW_CST_FOLLOWS
        return sw

    def _refresh_sample(self) -> None:
        """Present values in drive units, keyed by (index, sub) (TPDOs and SDO reads)."""
        scale = self._scale
        plant = self.plant
        cfg = self.config
        if self._encoder_fault:
            counts = self._frozen_counts
        else:
            theta = plant.theta_rad
            if cfg.encoder_noise_counts:
                theta += self._rng.gauss(0.0, cfg.encoder_noise_counts) * scale.rad_per_count
            counts = scale.rad_to_counts(theta)
        current = self._current_a
        if cfg.current_noise_a:
            current += self._rng.gauss(0.0, cfg.current_noise_a)
        torque_pm = codec.saturate_i16(codec.round_half_away(current * self._kt_motor / self._rated_nm * 1e3))
        velocity = scale.rad_s_to_velocity(plant.dtheta_rad_s)
        current_ma = scale.a_to_ma(current)
        s = self._sample
        s[(0x6041, 0)] = self._statusword()
        s[(0x6064, 0)] = counts
        s[(0x60E4, 1)] = counts
        s[(0x6062, 0)] = counts
        s[(0x6077, 0)] = torque_pm
        s[(0x30D2, 1)] = torque_pm
        s[(0x606C, 0)] = velocity
        s[(0x606B, 0)] = velocity
        s[(0x30D3, 1)] = velocity
        s[(0x60E5, 1)] = velocity
        s[(0x30D1, 2)] = current_ma
        s[(0x6078, 0)] = codec.saturate_i16(codec.round_half_away(current / self._rated_current_a * 1e3))
        s[(0x30D1, 1)] = current_ma
        s[(0x30D0, 0)] = scale.a_to_ma(self._current_demand_a)
        s[(0x6061, 0)] = self._mode
        s[(0x6060, 0)] = self._mode
        s[(0x603F, 0)] = self._error_code
        s[(0x6040, 0)] = self._controlword
        s[(0x6071, 0)] = self._target_pm
        s[(0x60B2, 0)] = self._offset_pm
        s[(0x1001, 0)] = self._error_register

    # ==========================================================================================
    # SDO callbacks (run in the loop thread, from SdoServer.on_request)
    # ==========================================================================================
    def _on_sdo_read(self, index: int, subindex: int, od: cod.ODVariable) -> Any:
        if index == F.OBJ_COUNTERS and subindex:
            return getattr(self.counters, _COUNTER_BY_SUB[subindex]) & 0xFFFF_FFFF
        if index == F.OBJ_TRUTH and subindex:
            p = self.plant
            return (p.theta_rad, p.dtheta_rad_s, p.ddtheta_rad_s2, p.motor_torque_nm, p.t_s, self._current_a,
                    p.reaction_torque_nm())[subindex - 1]
        if index == 0x3158 and subindex == 3:
            return int(self.brake_engaged)
        if index == F.OBJ_FAULTS and subindex:
            f = self.faults
            return (f.drop_tpdo_permille, f.drop_rx_permille, f.corrupt_tpdo_permille,
                    round(f.delay_tpdo_s * 1e6), f.silent_ms, f.last_injected_fault)[subindex - 1]
        if index in _DYNAMIC_INDICES:
            self._refresh_sample()
            return self._sample.get((index, subindex))
        return None

    def _on_sdo_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == 0x6040:
            self._on_controlword(value)
        elif index == 0x6060:
            if value not in SUPPORTED_MODES:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._mode = value
        elif index == 0x6071:
            self._target_pm = value
        elif index == 0x60B2:
            self._offset_pm = value
        elif index in (0x6073, 0x6075, 0x6076, 0x6084, 0x6085) or (index == 0x3001 and subindex in (1, 2, 5)):
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
            self._after_store(self._reload_drive_params)
        elif index == 0x60A9:
            try:
                codec.decode_si_unit_velocity(value)
            except ValueError:
                raise SdoAbortedError(ABORT_INVALID_VALUE) from None
            self._after_store(self._reload_drive_params)
        elif index == 0x605A:
            if not 0 <= value <= 8:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._after_store(self._reload_drive_params)
        elif index == 0x605E:
            if not 0 <= value <= 4:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._after_store(self._reload_drive_params)
        elif index == 0x6007:
            if not 0 <= value <= 3:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._after_store(self._reload_drive_params)
        elif index == 0x1029:
            if not 0 <= value <= 2:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._after_store(self._reload_drive_params)
        elif index == 0x1017:
            self._after_store(lambda: self._schedule_heartbeat(time.monotonic(), restart=True))
        elif index == 0x1016:
            self._pdo_dirty = True
        elif index == 0x1003 and subindex == 0:
            if value != 0:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self.node.data_store.pop(0x1003, None)
        elif 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
            self._check_pdo_comm(index, subindex, value)
            self._pdo_dirty = True
        elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            self._check_pdo_map(index, subindex, value)
            self._pdo_dirty = True
        elif index == F.OBJ_FAULTS:
            self._write_fault(subindex, value)

    def _after_store(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the value being written is stored (LocalNode stores after callbacks)."""
        self._post_store.append(fn)

    def _check_pdo_comm(self, index: int, subindex: int, value: int) -> None:
        rx = index < 0x1800
        if subindex == 1:
            old = self._od_int(index, 1)
            if value & PDO_EXTENDED:
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            if not old & PDO_NOT_VALID and not value & PDO_NOT_VALID and (old & 0x7FF) != (value & 0x7FF):
                raise SdoAbortedError(ABORT_INVALID_VALUE)  # CiA 301: no new CAN-ID while valid
            if not value & PDO_NOT_VALID:
                count = self._od_int((0x1600 if rx else 0x1A00) + (index & 0x3), 0)
                if count:
                    self._check_mapping((0x1600 if rx else 0x1A00) + (index & 0x3), count)
        elif subindex == 2:
            allowed = value <= 240 or value in ((254, 255) if rx else (252, 253, 254, 255))
            if not allowed:
                raise SdoAbortedError(ABORT_INVALID_VALUE)

    def _check_pdo_map(self, index: int, subindex: int, value: int) -> None:
        rx = index < 0x1A00
        comm = (0x1400 if rx else 0x1800) + (index & 0x3)
        if not self._od_int(comm, 1) & PDO_NOT_VALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: destroy the PDO first
        if subindex == 0:
            if value > len(self.od[index]) - 1:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            if value:
                self._check_mapping(index, value)
        else:
            if self._od_int(index, 0) != 0:
                raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # CiA 301: sub 0 = 0 first
            if value:
                mi, ms, bits = codec.decode_mapping_entry(value)
                self._mappable(mi, ms, bits, rx)

    def _write_fault(self, subindex: int, value: int) -> None:
        f = self.faults
        if subindex in (1, 2, 3):
            if value > 1000:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            if subindex == 1:
                f.drop_tpdo_permille = value
            elif subindex == 2:
                f.drop_rx_permille = value
            else:
                f.corrupt_tpdo_permille = value
        elif subindex == 4:
            if value > 1_000_000:
                raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
            f.delay_tpdo_s = value * 1e-6
        elif subindex == 5:
            self._pending_silent_ms = value  # starts after this write has been answered
        elif subindex == 6:
            f.inject(value)
            if self._lockstep and value:
                # no physics step may come (no SYNC): raise it now, as the EPOS4 would
                code, f.pending_fault = f.pending_fault, 0
                self._raise_fault(code, immediate=code in (F.FAULT_OVERCURRENT, F.FAULT_ENCODER))

    # ==========================================================================================
    # in-process test API and introspection
    # ==========================================================================================
    @property
    def cia402_state(self) -> Cia402State:
        """Present CiA 402 state."""
        return self._sm.state

    @property
    def nmt_state(self) -> NmtState:
        """Present NMT state."""
        return self._nmt

    @property
    def mode_display(self) -> int:
        """0x6061 modes of operation display."""
        return self._mode

    @property
    def error_code(self) -> int:
        """0x603F error code (0 if none)."""
        return self._error_code

    @property
    def current_a(self) -> float:
        """Motor current applied in the last physics step (A)."""
        return self._current_a

    def inject_fault(self, code: int) -> None:
        """Raise fault ``code`` at the next physics step (same as SDO 0x5F00:06)."""
        self.faults.inject(code)

    def kill_controller(self) -> None:
        """The drive's controller dies (a crash, its logic supply lost) while the arm, being
        physics, goes on: from now on no frame is handled or sent (no TPDO, heartbeat, EMCY or
        SDO answer), and the power stage is off at once (a dead controller drives no current; its
        brake output drops, so a fitted holding brake engages). Unlike killing a ``hil sim-drive``
        process, the simulated arm survives, so its truth can be measured. Not reversible."""
        self._dead = True
        self._stop_ramp_active = False
        self._sm.state = Cia402State.NOT_READY_TO_SWITCH_ON

    def set_silent(self, duration_s: float | None) -> None:
        """Go silent for ``duration_s`` (None: for ever; 0: end the silence)."""
        if duration_s is None:
            self.faults.set_silent_ms(F.SILENT_FOREVER_MS, time.monotonic())
        else:
            self.faults.set_silent_ms(round(duration_s * 1000), time.monotonic())


_DYNAMIC_INDICES: Final = frozenset((0x6041, 0x6064, 0x60E4, 0x6062, 0x6077, 0x30D2, 0x606C, 0x606B, 0x30D3, 0x60E5,
                                     0x30D1, 0x30D0, 0x6061, 0x6060, 0x603F, 0x6040, 0x6071, 0x60B2, 0x1001,
                                     0x6078))


__all__ = ["SimDrive", "SimCounters", "DCF_PATH", "NMT_TABLE", "MODE_CST"]
