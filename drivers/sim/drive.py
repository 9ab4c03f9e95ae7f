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
  0x3158:03 reads 1 while engaged. The master can hold it closed whatever the power stage does
  with 0x60FE:01 bit 0 (CiA 402 "set brake": the start-up brake test, drivers/cia402/braketest.py).
  Wear is a fault to inject: the brake's true holding torque weak or failed
  (``sim.faults.brake_holding_torque_nm``, 0x5F00:0A). Not modelled: the rise time on enable (the
  EPOS4 waits for it before OPERATION ENABLED), and which output 0x3151 assigns to the brake
  (fitted or not is this config key).
- **CST** (mode 10; with homing, mode 6, the modes the simulator implements: 0x6060 accepts
  only these; homing is described in :mod:`.homing`): torque
  = target 0x6071 + offset 0x60B2 (per-mille of 0x6076), converted to motor current with the
  drive's own torque constant 0x3001:05 and clamped at the output current limit 0x3001:02; the
  plant gets actual k_t x current (``sim.robot.k_t_nm_per_a``, which may differ from what the
  drive believes). Halt (controlword bit 8) commands zero torque.
- **PDOs** per whatever the master wrote over SDO to 0x1400../0x1600.. and 0x1800../0x1A00..,
  honouring COB-IDs, the valid bit and the transmission type (RPDO 0..240 applied at the next
  SYNC, 254/255 at once; TPDO 0 and 1..240 every n-th SYNC, 254/255 on change, limited by the
  inhibit time). The cyclic path does not use canopen's PDO machinery: payloads are packed and
  unpacked with ``drivers.cia402.codec.PdoLayout`` built from the mapping.
- **Units**: position 0x6064 in motor increments (``encoder_counts_per_rev`` per motor turn)
  from the incremental counter's origin (:mod:`.homing`: ``sim.encoder_offset_rad`` at power-up,
  the angle at a reboot, the home position after homing; ``sim.absolute_encoder``: the true angle), velocity 0x606C in the unit of 0x60A9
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

The drive is composed of one part per protocol, each in its own module (this module holds the
composition, the receive loop and the transmit path):

- :mod:`.od`: the object dictionary, the values served from the simulation, the SDO write checks;
- :mod:`.nmt`: NMT, heartbeat producer and consumer, EMCY;
- :mod:`.pdo`: the PDO engine (mapping, SYNC, TPDOs, RPDOs);
- :mod:`.cia402`: the CiA 402 power state machine, quick stop, faults, statusword;
- :mod:`.physics`: the current loop, the stop ramps, the holding brake and the plant;
- :mod:`.homing`: the incremental encoder's origin and CiA 402 homing (mode 6);
- :mod:`.estop`: the hardware e-stop: STO (category 0, or 1 after a quick stop) and its input;
- :mod:`.faults`: fault injection and the simulator-only objects 0x5F00..0x5F02;
- :mod:`.patient`: the simulated patient and obstacle (their torque on the joint).
"""

from __future__ import annotations

import collections
import logging
import math
import random
import threading
import time
from collections.abc import Callable
from typing import Any, Final

import can
import canopen

from drivers.base import BusConfig, open_bus
from drivers.cia402 import codec
from drivers.cia402.codec import NmtState
from drivers.cia402.profiles import PROFILES
from drivers.cia402.statemachine import Cia402State
from drivers.sim import faults as F
from drivers.sim.cia402 import MODE_CST, Cia402Device
from drivers.sim.config import SimDriveConfig
from drivers.sim.estop import EstopDevice
from drivers.sim.homing import HomingDevice
from drivers.sim.nmt import NMT_TABLE, NmtServices
from drivers.sim.od import DCF_PATH, ObjectDictionary
from drivers.sim.patient import SimPatient
from drivers.sim.pdo import PdoEngine, _Rpdo, _Tpdo
from drivers.sim.physics import DrivePhysics
from hil.core.plant import ElbowPlant
from hil.errors import InitializationError, NotAvailableError

log = logging.getLogger(__name__)

LOCKSTEP_TX_WAIT_S = 2.0
"""How long a lockstep drive retries a frame whose send timed out (s) before it counts it lost."""

_RX_LOG_INTERVAL_S: Final = 5.0  # at most one log line per this long about bad received frames
_RX_BACKOFF_AFTER: Final = 20  # consecutive receive errors before the receive loop backs off 10 ms
IDLE_WAKE_S: Final = 0.05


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


class SimCounters:
    """Frame and event counters (also readable over SDO at 0x5F01)."""

    __slots__ = (
        "rx_frames",
        "rx_ignored",
        "rx_malformed",
        "sync_count",
        "tpdo_sent",
        "tpdo_dropped",
        "tpdo_corrupted",
        "rx_dropped",
        "emcy_sent",
        "late_steps",
        "handler_errors",
        "tx_errors",
        "tx_retries",
    )
    # the slots' types (set to 0 in __init__)
    rx_frames: int
    rx_ignored: int
    rx_malformed: int
    sync_count: int
    tpdo_sent: int
    tpdo_dropped: int
    tpdo_corrupted: int
    rx_dropped: int
    emcy_sent: int
    late_steps: int
    handler_errors: int
    tx_errors: int
    tx_retries: int

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def as_dict(self) -> dict[str, int]:
        """Plain-dict copy."""
        return {name: getattr(self, name) for name in self.__slots__}


class _TxAdapter:
    """The transport the LocalNode's SDO server answers through (honours silence)."""

    __slots__ = ("_drive",)

    def __init__(self, drive: SimDrive) -> None:
        self._drive = drive

    def send_message(self, can_id: int, data: bytes | bytearray, remote: bool = False) -> None:
        self._drive._tx(can_id, bytes(data))


class SimDrive(
    ObjectDictionary, NmtServices, PdoEngine, Cia402Device, DrivePhysics, HomingDevice, EstopDevice
):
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
        patient: :class:`drivers.sim.patient.SimPatient`, the simulated patient and obstacle
            (``sim.patient``, 0x5F00:07..09); its torque is the truth 0x5F02:08.

    Raises:
        InitializationError: The DCF cannot be loaded.
    """

    def __init__(
        self, bus_config: BusConfig, sim_config: SimDriveConfig, *, bus: can.BusABC | None = None
    ) -> None:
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
            sim_config.robot,
            sim_config.patient,
            theta0_rad=sim_config.theta0_rad,
            dtheta0_rad_s=sim_config.dtheta0_rad_s,
            substeps=sim_config.substeps,
            theta_min_rad=sim_config.theta_min_rad,
            theta_max_rad=sim_config.theta_max_rad,
        )
        model = sim_config.patient_model
        self.patient = SimPatient(
            model,
            sim_config.patient,
            j_total_kgm2=self.plant.j_total_kgm2,
            period_s=sim_config.period_s,
            seed=sim_config.seed if model.seed is None else model.seed,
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
        self._reset_application(power_up=True)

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
                hint = (
                    " (udp_multicast needs a multicast route: in a loopback-only namespace run "
                    "'ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo')"
                )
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
        self._thread = threading.Thread(
            target=self._run_guarded, name=f"sim-drive-{self.node_id}", daemon=False
        )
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

    def run(
        self, stop_event: threading.Event | None = None, on_ready: Callable[[], None] | None = None
    ) -> None:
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

    def __enter__(self) -> SimDrive:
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
    def _reset_application(self, power_up: bool = False) -> None:
        """Power-on / reset node: every object to its DCF value, then the config's values; the
        incremental encoder's reference is lost (:mod:`.homing`)."""
        self.node.data_store.clear()
        self._apply_config_values()
        self._reset_drive_state()
        self._reset_position_reference(power_up)
        self._reset_estop()
        self._reset_communication_state()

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

    def _rebuild(self) -> None:
        """Rebuild the run-time tables from the OD (after a PDO / heartbeat / NMT change)."""
        n = self.node_id
        self._rebuild_pdos()
        self._rebuild_consumers()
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
            if self._delayed and self._delayed[0][0] < deadline:
                deadline = self._delayed[0][0]
            deadline = self._heartbeat_deadline(deadline)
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

    def _on_time(self, now: float) -> None:
        """Everything that is due by ``now``: physics steps, heartbeats, delayed TPDOs, silence."""
        if not self._lockstep:
            self._catch_up_physics(now)
        self._produce_heartbeat(now)
        self._flush_delayed(now)
        self._check_consumers(now)
        if self._pending_silent_ms is not None:
            self.faults.set_silent_ms(self._pending_silent_ms, now)
            self._pending_silent_ms = None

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
        except Exception:  # noqa: BLE001 - a frame must never stop the drive
            self.counters.handler_errors += 1
            self.counters.rx_malformed += 1
            self._frame_log(
                logging.ERROR, "error handling frame 0x%03X %s", cob, bytes(msg.data).hex(), exc_info=True
            )
        if self._pdo_dirty:
            self._rebuild()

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
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        # in lockstep a frame that is not sent is an answer the master waits for until its
        # lockstep timeout: retry for up to LOCKSTEP_TX_WAIT_S, as a CAN controller retransmits
        # until the frame is acknowledged (a udp_multicast send blocks while the host's receivers
        # are behind); in real time a frame that late is worthless, and the physics must go on
        deadline = time.monotonic() + (LOCKSTEP_TX_WAIT_S if self._lockstep else 0.0)
        while True:
            try:
                bus.send(msg, timeout=0.05)
                return True
            except can.CanTimeoutError as err:
                if time.monotonic() < deadline and not self._dead:
                    self.counters.tx_retries += 1
                    continue
                failure: can.CanError = err
            except can.CanError as err:
                failure = err
            break
        self.counters.tx_errors += 1
        if self.counters.tx_errors == 1 or self.counters.tx_errors % 1000 == 0:
            log.warning("transmit of 0x%03X failed (%d so far): %r", can_id, self.counters.tx_errors, failure)
        return False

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

    @property
    def patient_torque_nm(self) -> float:
        """The patient's torque applied in the last physics step (Nm, + = flexion; 0x5F02:08):
        the simulated patient's own, the wall's and the injected torque (0x5F00:07) together."""
        return self.patient.total_nm

    @property
    def robot_on_forearm_nm(self) -> float:
        """The torque the robot applied to the forearm in the last physics step (Nm, + = lifting
        it; 0x5F02:0D): the forearm's reaction torque J_H ddtheta + m_H g r_H cos theta less the
        patient's own torque (the model's and 0x5F00:07's; the wall acts on the robot's link)."""
        p = self.patient
        return self.plant.reaction_torque_nm() - (p.total_nm - p.wall_nm)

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


__all__ = ["SimDrive", "SimCounters", "DCF_PATH", "NMT_TABLE", "MODE_CST"]
