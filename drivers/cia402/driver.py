"""CiA 402 cyclic-synchronous-torque (mode 10) driver over CANopen.

Start-up (:meth:`Cia402Drive.open`, blocking, before the loop) uses the ``canopen`` library:
a :class:`canopen.RemoteNode` with the drive's DCF, SDO for identity, drive data, PDO mapping,
mode, heartbeats, 0x6007 / 0x605A and limits, then NMT start. Its Notifier thread is stopped
before the loop; the cyclic path is raw python-can frames and the precompiled codecs of
:mod:`drivers.cia402.codec` only (no canopen object, no SDO, no extra thread).

The drive's profile (:mod:`.profiles`, ``drive.profile``) decides which objects are read and
mapped: the EPOS4's (0x30D1:02 current in mA, 0x6076 in uNm, 0x3000/0x3001/0x3003) or any CiA
402 drive's (0x6078 per-mille of 0x6075, 0x6076 in mNm, 0x608F/0x6073/0x6091), resolved against
the drive's own EDS/DCF before the bus is opened; the identity check expects what that
dictionary names unless the config says otherwise.

Cyclic frames (node id n, master node id m; see :mod:`.codec` for byte layouts; TPDO2 carries
the profile's current object, TPDO1 the torque actual where the dictionary has 0x6077)::

    send_sync():  RPDO1 0x200+n (cw, target torque, offset)  then  SYNC 0x080,
                  and every N-th call the master heartbeat 0x700+m = 0x05 (operational)
    poll():       TPDO1 0x180+n, TPDO2 0x280+n (one complete sample per SYNC),
                  EMCY 0x080+n, drive heartbeat 0x700+n; anything else is counted in
                  ``state.rx_ignored`` and dropped.

Safety notes:

- The master heartbeat is sent from the tick, not from a timer: if the loop hangs, the
  heartbeat stops and the drive runs its 0x6007 reaction (quick stop, see
  :mod:`.config`) within the consumer timeout, although the process may still be alive.
- Commands are zero while the drive is not OPERATION ENABLED (in particular during the
  enable walk), so the first RPDO the drive applies in OPERATION ENABLED carries zero torque
  and the supervisor's first ``write`` after it sees ``phase == ENABLED`` is the first real
  command (it seeds that from the present state). A stale command never reaches a
  re-enabled drive.
- A drive found in OPERATION ENABLED or QUICK STOP ACTIVE at start-up (e.g. holding the arm
  after the previous master died) is asked to (stay in) QUICK STOP ACTIVE, never dropped.
- Faults are not raised from :meth:`poll`: ``state.phase`` becomes FAULT with
  ``fault_code``/``fault_text`` from the EMCY; the supervisor decides. Leaving FAULT needs
  :meth:`request_fault_reset`.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable, Mapping
from typing import Any

from drivers.base import BusConfig, DriveABC, DrivePhase, DriveState, open_bus
from drivers.cia402 import braketest as bt
from drivers.cia402 import codec as c
from drivers.cia402 import startup as su
from drivers.cia402 import statemachine as sm
from drivers.cia402.config import Cia402Config
from drivers.cia402.emcy import describe_emcy, describe_emcy_frame
from hil.core.hotpath import realtime
from hil.errors import (
    HilTimeoutError,
    InitializationError,
    NonFiniteError,
    NotAvailableError,
    OperationError,
)

log = logging.getLogger(__name__)

S = sm.Cia402State
MODE_CST = su.MODE_CST
MODE_CST_SUPPORTED_BIT = su.MODE_CST_SUPPORTED_BIT  # 0x6502 bit 9
DEVICE_PROFILE_402 = su.DEVICE_PROFILE_402
FAULT_RESET_HOLD_CYCLES = 20
"""Cycles the fault-reset bit is held high before the attempt is given up."""
EMCY_STO = 0x8A88
"""EPOS4 "STO error": the safe torque off inputs de-energised (the hardware e-stop)."""
MAX_FRAMES_PER_POLL = 512
FIRST_SAMPLE_GRACE_S = 0.25
"""Real-time deadline for the very first sample after start-up (drives need a moment)."""
TX_ERROR_LIMIT = 10
"""Consecutive failed sends after which send_sync raises OperationError."""
BUS_WINDOW_S = 1.0
"""Window of the bus-health counters (s): receive errors and duplicate frames per window."""
RX_ERROR_LOG_S = 5.0
"""At most one log line per this long about receive errors or duplicate frames (s)."""
_U32 = struct.Struct("<I")
UnitScale_A_PER_MA = c.UnitScale.A_PER_MA


@realtime
def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


class Cia402Drive(DriveABC):
    """A CiA 402 drive (maxon EPOS4 by default, any CiA 402 drive with ``profile: generic``) in
    cyclic synchronous torque mode.

    Args:
        bus: Which CAN bus to open.
        config: Driver configuration (default :class:`Cia402Config` ()).
        period_s: Loop period (s); sets the master heartbeat interval in cycles.
        lockstep: The loop runs in lockstep with a simulated drive (informational: the
            caller passes ``timeout_s > 0`` to :meth:`poll`).

    Raises:
        ConfigError: The heartbeat period does not fit the loop period / drive timeout.

    Attributes (besides :attr:`state`):
        scale: :class:`~drivers.cia402.codec.UnitScale` in use (after :meth:`open`).
        identity: Dict of what the drive reported at start-up (vendor, product, revision,
            serial, rated torque, torque constant, the profile and its layout, ...; after
            :meth:`open`).
        profile: The :class:`~drivers.cia402.profiles.ResolvedProfile` in use (after :meth:`open`).
        heartbeat_t_s: Monotonic time of the last drive heartbeat (0.0 if none yet).
        last_emcy: Last :class:`~drivers.cia402.codec.EmcyFrame` received, or None.
        tx_errors: Frames that failed to send.
        command_clamps: Commands limited to ``max_torque_nm``.
    """

    def __init__(
        self,
        bus: BusConfig,
        config: Cia402Config | None = None,
        *,
        period_s: float = 0.001,
        lockstep: bool = False,
    ) -> None:
        super().__init__()
        self.bus_config = bus
        self.config = config if config is not None else Cia402Config()
        self.period_s = float(period_s)
        self.lockstep = bool(lockstep)
        self._hb_every = self.config.heartbeat_every_n_cycles(self.period_s)
        self._ids = c.cob_ids(self.config.node_id)
        self._bus: Any = None
        self._network: Any = None
        self._started = False
        self.scale: c.UnitScale | None = None
        self.identity: dict[str, Any] = {}
        self.heartbeat_t_s = 0.0
        self.last_emcy: c.EmcyFrame | None = None
        self.tx_errors = 0
        self._tx_errors_in_row = 0
        self.command_clamps = 0
        self._max_torque_nm = 0.0
        # cyclic state
        self._cia_state: sm.Cia402State | None = None
        self._target = S.SWITCH_ON_DISABLED
        self._reset_pending = False
        self._reset_hold = 0
        self._cw_last = 0
        self._torque_pm = 0
        self._offset_pm = 0
        self._cycle = 0
        self._rx_flags = 0
        self._pending_since: float | None = None
        self._first_sample = True
        self._dispatch: dict[int, Callable[[bytearray], None]] = {}
        self._rpdo_msg: Any = None
        self._sync_msg: Any = None
        self._hb_msg: Any = None
        # bus health: transport receive errors and duplicate producers (see poll())
        self.rx_errors = 0
        self.duplicate_frames = 0
        self.bus_fault_text = ""
        self._win_start = 0.0
        self._win_rx_errors = 0
        self._win_dups = 0
        self._last_rx_log = -1e9
        self._echoes = bus.interface == "udp_multicast"  # python-can loops our own frames back there
        self._credit_cap = max(64, int(round(1.0 / self.period_s)))
        self._credit = [
            0,
            0,
            0,
            0,
            0,
        ]  # frames still owed: TPDO1, TPDO2, SYNC echo, RPDO1 echo, heartbeat echo
        # feedback latency (SYNCs sent vs TPDO1 answers since the last re-sync) and recovery
        self._syncs_sent = 0
        self._tpdo1_rx = 0
        self._sync_base = 0
        self._rx_base = 0
        self._resume_qs = False
        # cyclic decode, from the drive profile (set by _setup_node; EPOS4 layout until then)
        self.profile: Any = None
        self._tpdo1_struct = c.TPDO1
        self._tpdo2_struct = c.TPDO2
        self._tpdo1_size = c.TPDO1_SIZE
        self._tpdo2_size = c.TPDO2_SIZE
        self._torque_in_pdo = True
        self._a_per_current_unit = UnitScale_A_PER_MA
        self._nm_per_a_joint = 0.0
        self._od: Any = None
        # the set-up, its read-back, and the drive reboots that undo them (see reinitialise)
        self.setup_verified = False
        self.reinit_required = False
        self.reboot_text = ""
        self.estop_category = self.config.estop_category
        self._safety_limits: su.MotionLimits | None = None
        # the start-up brake test (drivers/cia402/braketest.py): asked for by the service
        self._brake_plan: bt.BrakeTestPlan | None = None
        self.brake_test: bt.BrakeTestResult | None = None
        self.brake_test_text = "no brake test asked for"
        self._setup_hb_s = -math.inf
        self.on_read_back: Callable[[], None] | None = None
        """Called after each read-back of the set-up passed (the fault matrix's truth marks it)."""

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(
        cls,
        bus: BusConfig,
        section: Mapping[str, Any],
        *,
        period_s: float,
        lockstep: bool,
        source: str | None = None,
    ) -> Cia402Drive:
        """Build from the YAML ``drive:`` mapping (minus ``driver:``); does not open the bus.

        Raises:
            ConfigError: Invalid section (names ``source``, key and allowed range).
        """
        return cls(
            bus, Cia402Config.from_mapping(section, source=source), period_s=period_s, lockstep=lockstep
        )

    # ------------------------------------------------------------------ properties
    @property
    def cia402_state(self) -> sm.Cia402State | None:
        """CiA 402 state from the last statusword (None before the first)."""
        return self._cia_state

    @property
    def target_state(self) -> sm.Cia402State:
        """State the driver is walking the drive toward."""
        return self._target

    @property
    def max_torque_nm(self) -> float:
        """Joint torque limit applied to target + offset (Nm; 0 before open)."""
        return self._max_torque_nm

    @property
    def heartbeat_every_n_cycles(self) -> int:
        """Master heartbeat interval in ``send_sync`` calls."""
        return self._hb_every

    def heartbeat_age_s(self, now_s: float | None = None) -> float:
        """Seconds since the drive's last heartbeat (inf if none was seen)."""
        if self.heartbeat_t_s == 0.0:
            return math.inf
        return (time.monotonic() if now_s is None else now_s) - self.heartbeat_t_s

    # ------------------------------------------------------------------ start-up
    def _open(self) -> None:
        try:
            import can
            import canopen
        except ImportError as err:  # pragma: no cover - both are dependencies
            raise NotAvailableError(f"the cia402 driver needs python-can and canopen: {err}") from err
        cfg = self.config
        try:
            od = canopen.import_od(cfg.dcf_path, cfg.node_id)
        except Exception as err:
            raise InitializationError(f"cannot read the object dictionary {cfg.dcf_path}: {err}") from err
        self.profile = cfg.resolve_profile(od)  # ConfigError: the EDS lacks what CST needs
        self._od = od
        self._bus = open_bus(self.bus_config)
        try:
            self._configure(canopen, od)
        except BaseException:
            self._close_bus()
            raise
        self._build_cyclic(can)
        self._started = True
        log.info(
            "node %d operational: CST, %s, max torque %.3f Nm, heartbeat every %d cycles",
            cfg.node_id,
            self.scale,
            self._max_torque_nm,
            self._hb_every,
        )

    def reinitialise(self) -> None:
        """The full start-up again (SDO set-up, reference, read-back, NMT start) on the open bus,
        after the drive rebooted (:attr:`reinit_required`). Blocking, a cold path: the service
        calls it only while nothing is powered (its recovery after an acknowledged fault).

        Raises:
            InitializationError: The start-up or its read-back failed; the drive stays
                unverified and the service refuses to enable it.
        """
        import canopen

        if self._bus is None:
            raise OperationError("reinitialise() before open()")
        n = self.config.node_id
        log.warning("node %d: re-initialising after %s", n, self.reboot_text or "a request")
        self._configure(canopen, self._od)
        self.state.phase = DrivePhase.OFFLINE  # until its first TPDO1 says what it is
        self.reinit_required = False
        self.reboot_text = ""
        self.resync_feedback()
        self._rx_flags = 0
        self._pending_since = None
        self._first_sample = True
        log.warning(
            "node %d: re-initialised, %d objects read back", n, self.identity.get("objects_read_back", 0)
        )

    def _on_reboot(self, why: str) -> None:
        """The drive rebooted (or may have): its set-up and its position reference are gone."""
        if not self._started:
            return
        if not self.reinit_required:
            self.reboot_text = why
        self.reinit_required = True
        self.setup_verified = False
        self._cia_state = None  # the last statusword is of the drive before its reboot: forgotten
        if self.config.reference != "absolute":
            self.position_referenced = False
            self.reference_text = f"lost: {why}; the drive must be homed again"
        log.error(
            "node %d: %s: full start-up and read-back required before any enable", self.config.node_id, why
        )

    def _configure(self, canopen: Any, od: Any) -> None:
        cfg = self.config
        network = canopen.Network(self._bus)
        network.NOTIFIER_CYCLE = 0.05  # so that stopping the notifier is quick
        node = canopen.RemoteNode(cfg.node_id, od)
        node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
        network.add_node(node)
        network.connect()
        self._network = network
        try:
            self._setup_node(canopen, node, od)
        finally:
            if network.notifier is not None:
                network.notifier.stop(1.0)
                network.notifier = None

    def _setup_node(self, canopen: Any, node: Any, od: Any) -> None:
        """The SDO start-up sequence (:mod:`.startup` has the steps), then NMT start."""
        cfg = self.config
        n = cfg.node_id
        prof = self.profile
        motor_data = prof.spec.motor_data
        sdo = su.SdoSession(canopen, node, od, n)
        # -- NMT pre-operational, identity, drive data (SI from here on) ----------------------
        node.nmt.send_command(int(c.NmtCommand.ENTER_PRE_OPERATIONAL))
        time.sleep(0.01)
        ident = su.check_identity(sdo, cfg, prof)
        data = su.read_drive_data(sdo, cfg, prof, ident)
        counts = su.encoder_counts(n, cfg, motor_data, data.drive_counts)
        su.check_gear(n, cfg, motor_data, data.gear, ident)
        su.note_torque_constant(data.kt_motor_nm_per_a, ident)
        self.scale = c.UnitScale(
            data.rated_nm, cfg.gear_ratio, counts, su.read_velocity_unit(sdo, prof, counts)
        )
        self._set_feedback_decode(data)
        statusword = sdo.read(0x6041, 0, "statusword")
        ident["statusword_at_start"] = statusword
        if sdo.has(0x3202, 1):  # EPOS4 "STO input states": both channels energised = 0x03
            try:
                sto = sdo.read(0x3202, 1, "STO input states")
            except InitializationError as err:  # unknown: the EMCY 0x8A88 still tells
                log.warning("%s", err)
            else:
                self.sto_active = sto & 0x03 != 0x03
                ident["sto_input_states"] = sto
        # -- PDO mapping; mode, heartbeats, reactions, limits ----------------------------------
        self._map_pdos(sdo)
        su.set_mode_cst(sdo, cfg)
        su.set_heartbeats_and_reactions(sdo, cfg)
        current_limit_a = su.set_current_limit(sdo, cfg, motor_data, data)
        su.zero_targets(sdo)
        limits = self._motion_limits()
        if limits is not None:
            assert self.scale is not None
            su.set_motion_limits(sdo, limits, self.scale)
            ident["motion_limits"] = {
                "position_min_rad": limits.position_min_rad,
                "position_max_rad": limits.position_max_rad,
                "max_speed_rad_s": limits.max_speed_rad_s,
                "following_error_rad": limits.following_error_rad,
            }
        ident["output_current_limit_ma"] = (
            round(current_limit_a * 1e3) if current_limit_a is not None else None
        )
        # -- the position reference (homing), CST again -------------------------------------
        statusword = self._establish_reference(sdo, statusword, ident)
        # -- the holding brake's test (the motor against the closed brake) -------------------
        self._test_brake(sdo, motor_data, data, current_limit_a, ident)
        # -- torque limit (joint) -------------------------------------------------------------
        drive_limit_nm = abs(self.scale.permille_to_nm(su.max_torque_permille(sdo)))
        limit_nm = su.joint_torque_limit(n, cfg, drive_limit_nm, current_limit_a, data.kt_motor_nm_per_a)
        self._max_torque_nm = limit_nm
        ident["max_torque_nm"] = limit_nm
        # -- every set-up object read back, initial state, then NMT start ------------------
        ident["objects_read_back"] = self._read_back(sdo)
        self.setup_verified = True
        self._take_initial_state(statusword)
        self.identity = ident
        node.nmt.send_command(int(c.NmtCommand.START))

    def _establish_reference(self, sdo: su.SdoSession, statusword: int, ident: dict[str, Any]) -> int:
        """Is the position referenced? Read the drive's homing attained, home it if configured.

        Returns the statusword afterwards (homing powers the drive, then switches it off).
        """
        cfg = self.config
        n = cfg.node_id
        self.position_referenced = False
        if cfg.reference == "absolute":
            self.position_referenced = True
            self.reference_text = "absolute encoder (drive.reference: absolute)"
        elif not su.homing_supported(sdo):
            self.reference_text = (
                f"{cfg.dcf_path} has no homing objects (0x6098, 0x6099, 0x609A, 0x30B0..0x30B2): "
                "reference the drive another way and declare drive.reference: absolute"
            )
        elif sm.decode_statusword(statusword) in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            self.reference_text = (
                "the drive was powered at start-up: its homing state cannot be read without "
                "changing its mode; lower the arm, disable and restart the service"
            )
        else:
            attained = su.read_homing_attained(sdo, cfg)
            if attained:
                self.reference_text = "homing attained (0x6041 bit 12), kept by the drive since it was homed"
            elif cfg.homing_at_startup and self.sto_active:
                self.reference_text = (
                    "not homed: the hardware e-stop is pressed (STO), the drive cannot move; "
                    "release it and restart the service to home"
                )
            elif cfg.homing_at_startup:
                assert self.scale is not None
                self._read_back(sdo)  # homing powers the drive: its set-up verified first
                # the drive's heartbeat watch starts with our first heartbeat (homing sends it):
                # from then on every SDO request of the start-up keeps it fed
                sdo.before_request = self._setup_heartbeat
                su.write_homing_parameters(sdo, cfg, self.scale)
                try:
                    su.run_homing(sdo, cfg, self._setup_pump)
                finally:
                    sdo.before_request = None
                    # the watch restarts with the loop's first heartbeat, as it does without
                    # homing: the rest of the start-up sends none (CiA 301: a changed consumer
                    # entry waits for the next heartbeat)
                    su.restart_heartbeat_watch(sdo, cfg)
                attained = su.read_homing_attained(sdo, cfg)
                self.reference_text = (
                    f"homed at start-up (method {cfg.homing_method}, home {cfg.home_position_rad} rad)"
                    if attained
                    else "homing ran at start-up but the drive does not report homing attained"
                )
            else:
                self.reference_text = (
                    "not homed: the drive reports no homing attained (0x6041 bit 12 in mode 6); "
                    "home it (drive.homing_at_startup: true) before enabling"
                )
            self.position_referenced = attained
            su.set_mode_cst(sdo, cfg)
            statusword = sdo.read(0x6041, 0, "statusword")
        ident["position_referenced"] = self.position_referenced
        ident["reference"] = self.reference_text
        (log.info if self.position_referenced else log.warning)("node %d: %s", n, self.reference_text)
        return statusword

    def set_brake_test(self, plan: bt.BrakeTestPlan | None) -> None:
        """Test the holding brake at every start-up with ``plan`` (before :meth:`open`); None:
        no brake declared, or its test switched off (said in :attr:`brake_test_text`)."""
        self._brake_plan = plan

    @property
    def brake_test_failed(self) -> bool:
        """The brake test ran and the brake slipped: no enable."""
        return self.brake_test is not None and self.brake_test.passed is False

    @property
    def brake_untested(self) -> bool:
        """A brake test was asked for and has not passed nor failed (it could not run): no enable."""
        return self._brake_plan is not None and (self.brake_test is None or self.brake_test.passed is None)

    def _test_brake(
        self,
        sdo: su.SdoSession,
        motor_data: Any,
        data: su.DriveData,
        current_limit_a: float | None,
        ident: dict[str, Any],
    ) -> None:
        """The brake test (:mod:`.braketest`) when asked for and possible; its verdict in
        :attr:`brake_test` and :attr:`brake_test_text` (the service refuses to enable unless it passed)."""
        plan = self._brake_plan
        n = self.config.node_id
        self.brake_test = None
        if plan is None:
            self.brake_test_text = "no brake test: no holding brake declared (or safety.brake_test false)"
        elif not self.position_referenced:
            self.brake_test_text = "brake not tested: the position is not referenced"
        elif self.sto_active:
            self.brake_test_text = "brake not tested: the hardware e-stop is pressed (STO)"
        elif not bt.supported(sdo):
            self.brake_test_text = (
                f"brake not tested: {self.config.dcf_path} has no 0x60FE:01 digital outputs to hold "
                "the brake closed; test it another way, then set safety.brake_test: false"
            )
        else:
            assert self.scale is not None
            self._read_back(sdo)  # the test powers the drive: its set-up verified first
            sdo.before_request = self._setup_heartbeat
            try:
                self.brake_test = bt.run_brake_test(
                    sdo, plan, self.scale, motor_data, data, current_limit_a, self._brake_test_pump
                )
            finally:
                sdo.before_request = None
                su.restart_heartbeat_watch(sdo, self.config)
            self.brake_test_text = self.brake_test.text
        if plan is not None:
            ident["brake_test"] = self.brake_test_text
            (log.info if self.brake_test is not None and self.brake_test.passed else log.warning)(
                "node %d: %s", n, self.brake_test_text
            )

    def _brake_test_pump(self, steps: int) -> None:
        """``steps`` steps of the brake test: the master heartbeat, and in lockstep the SYNCs a
        simulated drive's physics advances on; else the time passes."""
        self._setup_heartbeat()
        if self.lockstep:
            per_step = max(1, round(bt.STEP_S / self.period_s))
            for _ in range(steps * per_step):
                self._send_raw(c.COB_SYNC, c.SYNC_DATA)
        else:
            time.sleep(steps * bt.STEP_S)

    def set_motion_limits_from_safety(
        self, rom_min_rad: float, rom_max_rad: float, rom_margin_rad: float, max_velocity_rad_s: float
    ) -> None:
        """The service's range of motion and speed, for the drive's own limits where the config
        leaves them None (before :meth:`open`): the ROM widened by half the ROM margin (so the
        drive trips before the service's own ROM fault), the speed limit, the margin as the
        following-error window."""
        self._safety_limits = su.MotionLimits(
            rom_min_rad - 0.5 * rom_margin_rad,
            rom_max_rad + 0.5 * rom_margin_rad,
            max_velocity_rad_s,
            rom_margin_rad,
        )

    def _motion_limits(self) -> su.MotionLimits | None:
        cfg = self.config
        base = self._safety_limits
        if cfg.position_limit_min_rad is not None and cfg.position_limit_max_rad is not None:
            lo, hi = cfg.position_limit_min_rad, cfg.position_limit_max_rad
        elif base is not None:
            lo, hi = base.position_min_rad, base.position_max_rad
        else:
            return None
        return su.MotionLimits(
            lo,
            hi,
            cfg.max_speed_rad_s
            if cfg.max_speed_rad_s is not None
            else (base.max_speed_rad_s if base else None),
            cfg.following_error_window_rad
            if cfg.following_error_window_rad is not None
            else (base.following_error_rad if base else None),
        )

    def _read_back(self, sdo: su.SdoSession) -> int:
        """Every set-up object written so far, read back and compared (:func:`.startup.verify_written`);
        then :attr:`on_read_back`, if set. Returns how many objects were compared."""
        count = su.verify_written(sdo)
        if self.on_read_back is not None:
            self.on_read_back()
        return count

    def _setup_heartbeat(self) -> None:
        """The master heartbeat during start-up, at most once per master heartbeat period."""
        now = time.monotonic()
        if now - self._setup_hb_s >= self.config.master_heartbeat_period_s:
            self._setup_hb_s = now
            self._send_raw(
                c.COB_HEARTBEAT_BASE + self.config.master_node_id, c.HEARTBEAT_DATA[c.NmtState.OPERATIONAL]
            )

    def _setup_pump(self) -> None:
        """Between SDO polls of a start-up move (homing): the master heartbeat, and in lockstep
        the SYNCs a simulated drive's physics advances on (10 periods); else 10 ms pass."""
        self._setup_heartbeat()
        if self.lockstep:
            for _ in range(10):
                self._send_raw(c.COB_SYNC, c.SYNC_DATA)
        else:
            time.sleep(0.01)

    def _set_feedback_decode(self, data: su.DriveData) -> None:
        """The cyclic decode of the feedback this profile maps (current unit, torque source, TPDOs)."""
        prof = self.profile
        n = self.config.node_id
        if prof.current_per_mille:
            if not data.rated_current_a:
                raise InitializationError(f"node {n}: 0x6078 is per-mille of 0x6075, which reads 0")
            self._a_per_current_unit = data.rated_current_a * 1e-3
        else:
            self._a_per_current_unit = prof.current_unit_a
        self._torque_in_pdo = prof.torque_in_pdo
        if not prof.torque_in_pdo:
            if data.kt_motor_nm_per_a is None:
                raise InitializationError(
                    f"node {n}: no 0x6077 torque actual and no torque constant to derive it"
                )
            self._nm_per_a_joint = data.kt_motor_nm_per_a * self.config.gear_ratio
        self._tpdo1_struct, self._tpdo1_size = prof.tpdo1.struct, prof.tpdo1.size
        self._tpdo2_struct, self._tpdo2_size = prof.tpdo2.struct, prof.tpdo2.size

    def _map_pdos(self, sdo: su.SdoSession) -> None:
        """RPDO1, TPDO1, TPDO2 as the profile lays them out; every other PDO disabled."""
        prof = self.profile
        self._map_pdo(sdo.write, sdo.read, sdo.has, 0x1400, 0x1600, self._ids.rpdo1, prof.rpdo, rx=True)
        self._map_pdo(sdo.write, sdo.read, sdo.has, 0x1800, 0x1A00, self._ids.tpdo1, prof.tpdo1, rx=False)
        self._map_pdo(sdo.write, sdo.read, sdo.has, 0x1801, 0x1A01, self._ids.tpdo2, prof.tpdo2, rx=False)
        su.disable_unused_pdos(sdo)

    def _take_initial_state(self, statusword: int) -> None:
        """A drive found holding (OPERATION ENABLED or QUICK STOP ACTIVE) is kept in quick stop."""
        st = sm.decode_statusword(statusword)
        self._cia_state = st
        if st in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE):
            log.warning(
                "node %d was %s at start-up; holding it in quick stop",
                self.config.node_id,
                st.value if st else st,
            )
            self._target = S.QUICK_STOP_ACTIVE
        else:
            self._target = S.SWITCH_ON_DISABLED

    def _map_pdo(
        self,
        write: Any,
        read: Any,
        has: Any,
        comm: int,
        mapping: int,
        cob: int,
        layout: c.PdoLayout,
        *,
        rx: bool,
    ) -> None:
        """CiA 301 re-mapping: disable, count 0, entries, count, sync type 1, enable."""
        if not has(comm, 1) or not has(mapping, 0):
            raise InitializationError(
                f"node {self.config.node_id}: no PDO objects 0x{comm:04X}/0x{mapping:04X}"
            )
        flags = 0 if rx else 0x4000_0000  # TPDO: no RTR
        write(comm, 1, "I", 0x8000_0000 | flags | cob, f"disabling PDO 0x{comm:04X}")
        write(mapping, 0, "B", 0, f"clearing mapping 0x{mapping:04X}")
        for i, value in enumerate(layout.mapping_values, start=1):
            write(mapping, i, "I", value, f"mapping 0x{mapping:04X}:{i}")
        write(mapping, 0, "B", len(layout.entries), f"mapping count 0x{mapping:04X}")
        write(comm, 2, "B", 1, f"transmission type (synchronous) 0x{comm:04X}")
        if not rx and has(comm, 3):
            write(comm, 3, "H", 0, f"inhibit time 0x{comm:04X}")
        write(comm, 1, "I", flags | cob, f"enabling PDO 0x{comm:04X}")

    def _build_cyclic(self, can: Any) -> None:
        ids = self._ids
        self._rpdo_msg = can.Message(
            arbitration_id=ids.rpdo1, data=bytearray(c.RPDO1_SIZE), is_extended_id=False
        )
        self._sync_msg = can.Message(arbitration_id=c.COB_SYNC, data=c.SYNC_DATA, is_extended_id=False)
        self._hb_msg = can.Message(
            arbitration_id=c.COB_HEARTBEAT_BASE + self.config.master_node_id,
            data=c.HEARTBEAT_DATA[c.NmtState.OPERATIONAL],
            is_extended_id=False,
        )
        self._dispatch = {
            ids.tpdo1: self._on_tpdo1,
            ids.tpdo2: self._on_tpdo2,
            ids.emcy: self._on_emcy,
            ids.heartbeat: self._on_heartbeat,
            # our own frames: udp_multicast hands every bus its own transmissions back; they are
            # ours, not garbage, so not rx_ignored -- but never more of them than we sent
            c.COB_SYNC: self._on_sync_echo,
            ids.rpdo1: self._on_rpdo_echo,
            c.COB_HEARTBEAT_BASE + self.config.master_node_id: self._on_hb_echo,
        }

    # ------------------------------------------------------------------ requests
    def request_enable(self) -> None:
        """Walk to OPERATION ENABLED (one controlword per cycle; faults need a reset first)."""
        self._target = S.OPERATION_ENABLED
        self._update_phase()

    def request_disable(self) -> None:
        """Walk to SWITCH ON DISABLED (power stage off: torque is gone, an unsupported arm falls)."""
        self._target = S.SWITCH_ON_DISABLED
        self._update_phase()

    def request_quick_stop(self) -> None:
        """Quick stop: the drive runs its 0x605A reaction (default: ramp, then hold)."""
        self._target = S.QUICK_STOP_ACTIVE
        self._update_phase()

    def request_resume_hold(self) -> None:
        """Back to OPERATION ENABLED from QUICK STOP ACTIVE by transition 16, torque never removed.

        CiA 402 allows transition 16 for 0x605A options 5..8 (the default 6 of this driver and
        of the EPOS4 DCF: the drive holds the arm at standstill after its ramp). The RPDO that
        carries "enable operation" also carries the command staged by :meth:`write` (normally
        zero until the drive reports OPERATION ENABLED), so the drive switches from its own
        hold straight to the supervisor's hold command. From any other state this is
        :meth:`request_enable`.
        """
        cia = self._cia_state
        self._target = S.OPERATION_ENABLED
        self._resume_qs = cia is S.QUICK_STOP_ACTIVE or cia is S.OPERATION_ENABLED
        self._update_phase()

    def request_recover(self) -> None:
        """NMT start (a drive left OPERATIONAL, e.g. by its heartbeat reaction, sends no PDOs and
        ignores RPDOs), then re-synchronise the sample counters. Rare: allocates one frame."""
        self._send_raw(c.COB_NMT, c.encode_nmt(c.NmtCommand.START, self.config.node_id))
        self.resync_feedback()
        self._rx_flags = 0
        self._pending_since = None
        self._first_sample = True  # the first sample after the restart gets the start-up grace

    def resync_feedback(self) -> None:
        """Start counting unanswered SYNCs afresh (after a recovery or an enable)."""
        self._sync_base = self._syncs_sent
        self._rx_base = self._tpdo1_rx

    @property
    def feedback_lag_periods(self) -> int:
        """SYNCs sent since :meth:`resync_feedback` minus the TPDO1 frames that answered them.

        0 or 1 on a healthy link (the answer to the last SYNC may still be on its way). A late
        link raises it by one per period of lag; a lost TPDO1 raises it by one for good (by
        counting alone a lost answer cannot be told from a late one: both are feedback faults).
        """
        d = (self._syncs_sent - self._sync_base) - (self._tpdo1_rx - self._rx_base)
        return d if d > 0 else 0

    def _on_not_operational(self) -> None:
        """The drive's heartbeat says it is not NMT OPERATIONAL: no PDOs flow, the last
        statusword is stale, so the phase is OFFLINE (never "enabled") until a TPDO1 arrives."""
        st = self.state
        if st.phase is DrivePhase.OFFLINE or not self._started:
            return
        st.phase = DrivePhase.OFFLINE
        self._resume_qs = False
        self._torque_pm = self._offset_pm = 0
        if st.fault_code == 0:
            st.fault_text = f"drive NMT state 0x{st.heartbeat_state:02X} (not operational): no PDOs"

    def request_fault_reset(self) -> None:
        """Fault reset (bit-7 rising edge, held up to 20 cycles); afterwards the drive is disabled."""
        self._reset_pending = True
        self._reset_hold = 0
        self._target = S.SWITCH_ON_DISABLED
        self._update_phase()

    # ------------------------------------------------------------------ cyclic path
    @realtime
    def write(self, torque_nm: float, offset_nm: float) -> None:
        """Stage the joint torque command (Nm) for the next SYNC.

        The sum target + offset and each part are limited to ``max_torque_nm``; while the
        drive is not OPERATION ENABLED the staged command is zero.

        Raises:
            NonFiniteError: A value is NaN or infinite (zero is staged instead).
        """
        if not (math.isfinite(torque_nm) and math.isfinite(offset_nm)):
            self._torque_pm = self._offset_pm = 0
            raise NonFiniteError(
                f"drive command not finite: torque {torque_nm!r} Nm, offset {offset_nm!r} Nm"
            )  # hot: ok fault path
        if self.state.phase is not DrivePhase.ENABLED and not self._resume_qs:
            self._torque_pm = self._offset_pm = 0
            return
        m = self._max_torque_nm
        off = _clamp(offset_nm, -m, m)
        lo = -m - off
        hi = m - off
        tq = _clamp(torque_nm, lo if lo > -m else -m, hi if hi < m else m)
        if tq != torque_nm or off != offset_nm:
            self.command_clamps += 1
        scale = self.scale
        assert scale is not None
        self._torque_pm = scale.torque_nm_to_permille(tq)
        self._offset_pm = scale.torque_nm_to_permille(off)

    @realtime
    def _next_controlword(self) -> int:
        st = self._cia_state
        if self._reset_pending:
            if st is S.FAULT:
                if self._cw_last & sm.CW_FAULT_RESET:
                    self._reset_hold += 1
                    if self._reset_hold >= FAULT_RESET_HOLD_CYCLES:
                        self._reset_pending = False
                        self.state.fault_text = (
                            self.state.fault_text + " (fault reset failed)"
                        ).lstrip()  # hot: ok once per failed reset
                        return 0x0000
                return sm.CW_FAULT_RESET
            if st is S.FAULT_REACTION_ACTIVE:
                return 0x0000
            self._reset_pending = False
        return sm.master_controlword(st, self._target)

    @realtime
    def send_sync(self) -> None:
        """Send RPDO1 (controlword + staged command), SYNC, and the heartbeat every N calls.

        Raises:
            OperationError: Sending failed ``TX_ERROR_LIMIT`` times in a row.
        """
        if self._rpdo_msg is None:
            raise OperationError("send_sync() before open()")
        cw = self._next_controlword()
        if cw == 0x000F and (self.state.phase is DrivePhase.ENABLED or self._resume_qs):
            tq, off = self._torque_pm, self._offset_pm
        else:
            tq = off = 0
        c.RPDO1.pack_into(self._rpdo_msg.data, 0, cw, tq, off)
        self._cw_last = cw
        send = self._bus.send
        ok = True
        cr = self._credit
        cap = self._credit_cap
        try:
            send(self._rpdo_msg)
            if self._echoes and cr[3] < cap:
                cr[3] += 1
            send(self._sync_msg)
            if self._echoes and cr[2] < cap:
                cr[2] += 1
            if cr[0] < cap:  # one SYNC: at most one TPDO1 and one TPDO2 answer it
                cr[0] += 1
            if cr[1] < cap:
                cr[1] += 1
        except Exception as err:  # noqa: BLE001 - can.CanError, OSError: counted, raised when persistent
            ok = False
            self._tx_failed(err)
        self._cycle += 1
        if self._cycle % self._hb_every == 0 and not self.heartbeat_paused:
            try:
                send(self._hb_msg)
                if self._echoes and cr[4] < cap:
                    cr[4] += 1
            except Exception as err:  # noqa: BLE001 - as above: counted, raised when persistent
                ok = False
                self._tx_failed(err)
        if ok:
            self._tx_errors_in_row = 0
        self._syncs_sent += 1
        self._rx_flags = 0
        if self._pending_since is None:
            self._pending_since = time.monotonic()

    def _tx_failed(self, err: BaseException) -> None:
        self.tx_errors += 1
        self._tx_errors_in_row += 1
        if self._tx_errors_in_row >= TX_ERROR_LIMIT:
            raise OperationError(f"CAN send failed {self._tx_errors_in_row} times in a row: {err}") from err

    @realtime
    def poll(self, timeout_s: float) -> DriveState:
        """Drain received frames and decode them into :attr:`state` (in place).

        Args:
            timeout_s: 0: do not wait; the samples of a SYNC may be missing for at most
                ``config.tpdo_timeout_s`` (first sample: 0.25 s) before this raises.
                > 0: wait up to this long for the samples answering the last SYNC.

        Raises:
            HilTimeoutError: The samples for the last SYNC did not arrive in time.
            OperationError: Called before :meth:`open`.
        """
        bus = self._bus
        if bus is None or not self._dispatch:
            raise OperationError("poll() before open()")
        recv = bus.recv
        handle = self._handle
        now = time.monotonic()
        if now - self._win_start >= BUS_WINDOW_S:
            self._roll_bus_window(now)
        # a drive known to have rebooted sends no TPDO until it is re-initialised: no wait for
        # one, and no timeout raised (the supervisor's feedback watchdog has already faulted)
        rebooted = self.reinit_required
        deadline = now + timeout_s if timeout_s > 0.0 and not rebooted else 0.0
        n = 0
        while n < MAX_FRAMES_PER_POLL:
            try:
                msg = recv(0.0)  # hot: ok a zero timeout: returns at once
                if msg is None:
                    if deadline == 0.0 or self._pending_since is None:
                        break
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        raise HilTimeoutError(self._timeout_text(timeout_s))
                    msg = recv(
                        remaining
                    )  # hot: ok lockstep only (timeout_s > 0): waits for the TPDOs by design
                    if msg is None:
                        continue
                handle(msg)
            except HilTimeoutError:
                raise
            except Exception as err:  # noqa: BLE001 - garbage on the bus never ends the tick
                # python-can's CanOperationError ("could not unpack received message": any local
                # process can send a datagram to the multicast group), OSError, a handler's bug
                self._rx_error(err)
            n += 1
        if self._pending_since is not None and deadline == 0.0 and not rebooted:
            limit = FIRST_SAMPLE_GRACE_S if self._first_sample else self.config.tpdo_timeout_s
            if time.monotonic() - self._pending_since > limit:
                raise HilTimeoutError(self._timeout_text(limit))
        return self.state

    def _rx_error(self, err: BaseException) -> None:
        """A receive error: counted; the bus turns unhealthy only if they are sustained."""
        self.rx_errors += 1
        self._win_rx_errors += 1
        if self._win_rx_errors > self.config.bus_error_limit_per_s and self.bus_ok:
            self.bus_ok = False
            self.bus_fault_text = (
                f"{self._win_rx_errors} receive errors within {BUS_WINDOW_S:g} s "
                f"(limit drive.bus_error_limit_per_s = {self.config.bus_error_limit_per_s}); "
                f"last: {err}"
            )
        now = time.monotonic()
        if now - self._last_rx_log >= RX_ERROR_LOG_S:  # rare and bounded: at most one line per 5 s
            self._last_rx_log = now
            log.warning(
                "node %d: CAN receive error (%d so far, %d in this window): %s: %s",
                self.config.node_id,
                self.rx_errors,
                self._win_rx_errors,
                type(err).__name__,
                err,
            )

    def _duplicate(self, cob: int, what: str) -> None:
        """A frame no single producer could have sent: two nodes send ``cob``."""
        self.duplicate_frames += 1
        self._win_dups += 1
        if self._win_dups >= self.config.duplicate_frame_limit and self.bus_ok:
            self.bus_ok = False
            self.bus_fault_text = (
                f"two producers of COB-ID 0x{cob:03X}: {what} ({self._win_dups} within {BUS_WINDOW_S:g} s)"
            )
        now = time.monotonic()
        if now - self._last_rx_log >= RX_ERROR_LOG_S:
            self._last_rx_log = now
            log.warning(
                "node %d: duplicate frame on COB-ID 0x%03X (%s); %d so far",
                self.config.node_id,
                cob,
                what,
                self.duplicate_frames,
            )

    def _roll_bus_window(self, now: float) -> None:
        """Start a new window; the bus is healthy again after a window within the limits."""
        bad = (
            self._win_rx_errors > self.config.bus_error_limit_per_s
            or self._win_dups >= self.config.duplicate_frame_limit
        )
        if not bad and not self.bus_ok:
            self.bus_ok = True
            log.warning("node %d: bus healthy again after: %s", self.config.node_id, self.bus_fault_text)
        self._win_start = now
        self._win_rx_errors = 0
        self._win_dups = 0

    def _timeout_text(self, timeout_s: float) -> str:
        missing = [name for bit, name in ((1, "TPDO1"), (2, "TPDO2")) if not self._rx_flags & bit]
        return (
            f"node {self.config.node_id}: no {'+'.join(missing)} within {timeout_s * 1e3:.1f} ms "
            f"after SYNC (sample {self.state.sample_index})"
        )

    @realtime
    def _handle(self, msg: Any) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.state.rx_ignored += 1
            return
        h = self._dispatch.get(msg.arbitration_id)
        if h is None:
            self.state.rx_ignored += 1
            return
        h(msg.data)

    @realtime
    def _on_sync_echo(self, data: bytearray) -> None:  # noqa: ARG002
        """A SYNC: the echo of ours (udp_multicast), or someone else's SYNC."""
        cr = self._credit
        if cr[2] > 0:
            cr[2] -= 1
        else:
            self._duplicate(c.COB_SYNC, "a SYNC this master did not send")

    @realtime
    def _on_rpdo_echo(self, data: bytearray) -> None:  # noqa: ARG002
        """RPDO1 of our drive: the echo of ours (udp_multicast), or another master's."""
        cr = self._credit
        if cr[3] > 0:
            cr[3] -= 1
        else:
            self._duplicate(self._ids.rpdo1, "an RPDO1 this master did not send")

    @realtime
    def _on_hb_echo(self, data: bytearray) -> None:  # noqa: ARG002
        """The master heartbeat: the echo of ours, or another node using our node id."""
        cr = self._credit
        if cr[4] > 0:
            cr[4] -= 1
        else:
            self._duplicate(
                c.COB_HEARTBEAT_BASE + self.config.master_node_id,
                "a heartbeat of this master's node id that it did not send",
            )

    @realtime
    def _on_tpdo1(self, data: bytearray) -> None:
        st = self.state
        cr = self._credit
        if cr[0] > 0:
            cr[0] -= 1
        else:
            self._duplicate(self._ids.tpdo1, "more TPDO1 frames than SYNCs")
        self._tpdo1_rx += 1  # every TPDO1 answers one SYNC, even a garbled one (feedback_lag_periods)
        if len(data) != self._tpdo1_size:
            st.rx_ignored += 1
            return
        vals = self._tpdo1_struct.unpack(data)
        sw = vals[0]
        pos = vals[1]
        cia = sm.decode_statusword(sw)
        if cia is None:
            st.rx_ignored += 1
            return
        scale = self.scale
        st.statusword = sw
        st.position_rad = pos * scale.rad_per_count  # type: ignore[union-attr]
        if self._torque_in_pdo:
            st.torque_nm = vals[2] * scale.nm_per_permille  # type: ignore[union-attr]
        if cia is not self._cia_state or st.phase is DrivePhase.OFFLINE:
            self._cia_state = cia
            self._update_phase()
        self._rx_flags |= 1
        if self._rx_flags == 3:
            self._sample_complete()

    @realtime
    def _on_tpdo2(self, data: bytearray) -> None:
        st = self.state
        cr = self._credit
        if cr[1] > 0:
            cr[1] -= 1
        else:
            self._duplicate(self._ids.tpdo2, "more TPDO2 frames than SYNCs")
        if len(data) != self._tpdo2_size:
            st.rx_ignored += 1
            return
        vel, cur = self._tpdo2_struct.unpack(data)
        st.velocity_rad_s = vel * self.scale.rad_s_per_unit  # type: ignore[union-attr]
        st.current_a = cur * self._a_per_current_unit
        if not self._torque_in_pdo:
            st.torque_nm = st.current_a * self._nm_per_a_joint
        self._rx_flags |= 2
        if self._rx_flags == 3:
            self._sample_complete()

    @realtime
    def _sample_complete(self) -> None:
        st = self.state
        st.t_s = time.monotonic()
        st.sample_index += 1
        self._rx_flags = 4  # complete; further TPDOs before the next SYNC are duplicates
        self._pending_since = None
        self._first_sample = False

    def _on_emcy(self, data: bytearray) -> None:
        st = self.state
        if len(data) != 8:
            st.rx_ignored += 1
            return
        frame = c.decode_emcy(data)
        self.last_emcy = frame
        st.emcy_count += 1
        if frame.code == 0:
            # "error reset / no error": the fault is gone, even if the TPDO with the new
            # statusword has not arrived yet (a code left here re-latched FAULT on ack)
            st.fault_code = 0
            self.sto_active = False
            if st.phase is not DrivePhase.FAULT:
                st.fault_text = ""
            return
        if frame.code == EMCY_STO:
            self.sto_active = True  # until the drive's "no error" EMCY after a reset
        st.fault_code = frame.code
        st.fault_text = describe_emcy_frame(
            frame.code, frame.register, frame.manufacturer, vendor=self.config.vendor
        )

    def _on_heartbeat(self, data: bytearray) -> None:
        st = self.state
        if len(data) != 1 or not c.is_nmt_state(data[0] & 0x7F):
            st.rx_ignored += 1
            return
        prev = st.heartbeat_state
        st.heartbeat_state = data[0] & 0x7F
        self.heartbeat_t_s = time.monotonic()
        if st.heartbeat_state != c.NmtState.OPERATIONAL:
            if st.heartbeat_state == c.NmtState.BOOTUP:
                self._on_reboot("the drive rebooted (boot-up message)")
            elif st.heartbeat_state == c.NmtState.PRE_OPERATIONAL and prev == c.NmtState.OPERATIONAL:
                self._on_reboot("the drive's heartbeat shows pre-operational after operational")
            self._on_not_operational()

    def _update_phase(self) -> None:
        st = self.state
        cia = self._cia_state
        if cia is None:
            return
        old = st.phase
        phase = sm.PHASE_BY_STATE[cia]
        if phase is DrivePhase.DISABLED and self._target is S.OPERATION_ENABLED:
            phase = DrivePhase.ENABLING
        if phase is DrivePhase.ENABLED or self._target is not S.OPERATION_ENABLED:
            self._resume_qs = False
        if phase is not DrivePhase.ENABLED and not self._resume_qs:
            self._torque_pm = self._offset_pm = 0
        if phase is DrivePhase.FAULT and old is not DrivePhase.FAULT and st.fault_code == 0:
            st.fault_text = "drive reports FAULT (no EMCY received)"
        if old is DrivePhase.FAULT and phase is not DrivePhase.FAULT:
            st.fault_code = 0
            st.fault_text = ""
        st.phase = phase

    # ------------------------------------------------------------------ tear-down
    def _shutdown(self) -> None:
        if self._bus is None:
            return
        try:
            if (
                self._started
                and self.hold_on_shutdown
                and self.state.phase not in (DrivePhase.DISABLED, DrivePhase.FAULT)
            ):  # powered, or not known (offline)
                # The arm may be away from rest and the drive can hold it: disabling the power
                # stage would let it fall. Leave the drive in its quick stop (controlword 0x0002
                # keeps QUICK STOP ACTIVE, or enters it), keep its heartbeat watch on (it sees
                # the master go and runs its 0x6007 reaction, a quick stop again) and the node
                # in OPERATIONAL. The arm is held until a service lowers it.
                for _ in range(3):
                    c.RPDO1.pack_into(self._rpdo_msg.data, 0, 0x0002, 0, 0)
                    self._bus.send(self._rpdo_msg)
                    self._bus.send(self._sync_msg)
                    time.sleep(0.002)
                log.warning(
                    "node %d: left in its quick stop, holding the arm (the service stopped "
                    "without lowering it); restart the service to lower it",
                    self.config.node_id,
                )
            elif self._started:
                self._target = S.SWITCH_ON_DISABLED
                self._reset_pending = False
                self.state.phase = (
                    DrivePhase.DISABLED if self.state.phase is not DrivePhase.FAULT else self.state.phase
                )
                for _ in range(3):  # applied at SYNC; repeat in case a frame is lost
                    c.RPDO1.pack_into(self._rpdo_msg.data, 0, 0x0000, 0, 0)
                    self._bus.send(self._rpdo_msg)
                    self._bus.send(self._sync_msg)
                    time.sleep(0.002)
                # the loop stops on purpose: switch the drive's heartbeat watch off so that a
                # clean shutdown does not leave a heartbeat error latched (best effort)
                self._raw_sdo_download(0x1016, 1, _U32.pack(0), timeout_s=0.1)
                cmd = (
                    c.NmtCommand.ENTER_PRE_OPERATIONAL
                    if self.config.nmt_on_shutdown == "pre_operational"
                    else c.NmtCommand.STOP
                )
                self._send_raw(c.COB_NMT, c.encode_nmt(cmd, self.config.node_id))
        except Exception as err:  # noqa: BLE001 - best effort at shutdown: logged, the bus closes next
            log.warning("node %d: disabling at shutdown failed: %s", self.config.node_id, err)
        finally:
            self._started = False
            self._close_bus()

    def _send_raw(self, can_id: int, data: bytes) -> None:
        import can

        self._bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _raw_sdo_download(self, index: int, subindex: int, data: bytes, *, timeout_s: float) -> bool:
        """Expedited SDO write on the raw bus (shutdown only: the notifier is gone)."""
        self._send_raw(self._ids.sdo_rx, c.encode_sdo_download(index, subindex, data))
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                log.warning(
                    "node %d: no answer to SDO write 0x%04X:%02X at shutdown",
                    self.config.node_id,
                    index,
                    subindex,
                )
                return False
            msg = self._bus.recv(remaining)
            if msg is None or msg.arbitration_id != self._ids.sdo_tx or len(msg.data) != 8:
                continue
            try:
                frame = c.decode_sdo(msg.data, from_server=True)
            except ValueError:
                continue
            if frame.index != index or frame.subindex != subindex:
                continue
            if frame.kind is c.SdoKind.ABORT:
                log.warning(
                    "node %d: SDO write 0x%04X:%02X at shutdown aborted: %s",
                    self.config.node_id,
                    index,
                    subindex,
                    c.SDO_ABORT_TEXT.get(frame.abort_code, hex(frame.abort_code)),
                )
                return False
            return frame.kind is c.SdoKind.DOWNLOAD_RESPONSE

    def _close_bus(self) -> None:
        net, self._network = self._network, None
        if net is not None and net.notifier is not None:
            try:
                net.notifier.stop(1.0)
            except Exception:  # pragma: no cover  # noqa: BLE001 - shutdown is best effort
                pass
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as err:  # pragma: no cover  # noqa: BLE001 - shutdown is best effort
                log.warning("bus shutdown failed: %s", err)


__all__ = ["Cia402Drive", "Cia402Config", "describe_emcy"]
