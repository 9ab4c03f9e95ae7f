r"""Fault injection for the simulated drive, and the simulator-only objects 0x5F00..0x5F02.

Faults come from the config (``sim.faults``, :class:`~drivers.sim.config.SimFaultConfig`) or,
at run time, from any CANopen master in another process, by SDO to these manufacturer-specific
objects. They exist only on the simulator (a real EPOS4 aborts with 0x06020000, "object does
not exist"), so a test that uses them cannot run against real hardware by mistake.

=========  ===  ======  ===========================================================================
Object     Sub  Type    Meaning
=========  ===  ======  ===========================================================================
0x5F00          RECORD  **Simulator fault injection** (rw)
\           01  u16     drop TPDO probability, per-mille (0..1000)
\           02  u16     drop received SYNC/RPDO probability, per-mille
\           03  u16     corrupt TPDO probability, per-mille (sent one byte short, bits flipped)
\           04  u32     extra TPDO latency, us
\           05  u32     go silent for this many ms of wall-clock time (0 = stop being silent;
                        0xFFFFFFFF = for ever). The SDO write that starts silence is answered;
                        nothing else is until it ends (TPDO, heartbeat, EMCY, SDO).
\           06  u16     raise a fault with this error code now: 0x2310 overcurrent, 0x7320
                        position sensor (encoder) fault, or any other code (generic device
                        fault). Reads back the last code raised this way.
\           07  i32     external joint torque, mNm (+ = flexion), held until rewritten (0 = none);
                        |value| <= 50000. Added to the simulated patient's own torque.
\           08  i32     wall angle, mrad (|value| <= 6300): the wall blocks flexion beyond it
\           09  u32     wall stiffness, mNm/rad (<= 2000000; 0 = no wall): when theta > the wall
                        angle the joint gets -stiffness x (theta - angle); nothing below it.
                        (drivers/sim/patient.py, docs/sim-patient.md)
\           0A  u32     the holding brake's true holding torque, mNm at the joint: reads what
                        grips now; a write below the fitted torque (``sim.holding_brake_torque_nm``)
                        makes the brake weak, 0 makes it fail (no grip), the fitted value restores
                        it; above it, or with no brake fitted: aborted (``sim.faults.brake_holding_torque_nm``)
0x5F01          RECORD  **Simulator counters** (ro, u32)
\           01          frames received
\           02          frames ignored (not for this node, own echoes excluded; error/remote frames)
\           03          frames malformed (a COB-ID this node listens to, but the payload is wrong)
\           04          SYNCs processed
\           05          TPDOs sent
\           06          TPDOs dropped (fault injection)
\           07          TPDOs corrupted (fault injection)
\           08          received SYNC/RPDO dropped (fault injection)
\           09          EMCY sent
\           0A          physics periods late (real-time mode: steps taken to catch up)
0x5F02          RECORD  **Simulator plant truth** (ro, REAL32), for tests from another process
\           01          joint angle theta (rad)
\           02          joint velocity (rad/s)
\           03          joint acceleration, mean over the last step (rad/s^2)
\           04          motor torque applied at the joint (Nm)
\           05          simulated time (s)
\           06          motor current, true (A)
\           07          the forearm's reaction torque J_H ddtheta + m_H g r_H cos theta (Nm)
                        (passive part only: what the RTOB observes is 07 - 08)
\           08          patient torque: the total external torque on the joint from the
                        patient, the wall and 0x5F00:07 (Nm, + = flexion)
\           09          the simulated patient's own torque: voluntary + spasticity + spasm +
                        tremor (Nm, + = flexion)
\           0A          the wall's torque (Nm, <= 0)
\           0B          the patient's voluntary torque (Nm)
\           0C          the patient's maximum voluntary torque now: strength x fatigue x
                        m_H g r_H (Nm)
\           0D          the torque the robot applies to the forearm: 07 - 08 + 0A, i.e.
                        J_H ddtheta + m_H g r_H cos theta - (patient model + 0x5F00:07)
                        (Nm, + = lifting it; the wall acts on the robot's link)
=========  ===  ======  ===========================================================================

Every fault produces what an EPOS4 produces: an EMCY with the error code and the error register
0x1001, 0x603F error code, an entry in 0x1003, the CiA 402 state FAULT (after the fault
reaction), and the statusword fault bit. A fault reset (controlword bit 7 rising edge) clears it;
the injected causes are one-shot, so the reset succeeds.
"""

from __future__ import annotations

import math
import random
from typing import Final

import canopen.objectdictionary as cod

from drivers.sim.config import SimFaultConfig

OBJ_FAULTS: Final = 0x5F00
OBJ_COUNTERS: Final = 0x5F01
OBJ_TRUTH: Final = 0x5F02

FAULT_OVERCURRENT: Final = 0x2310
"""EPOS4 "overcurrent error" (CiA 402 "continuous over current")."""
FAULT_ENCODER: Final = 0x7320
"""EPOS4 "position sensor error"."""
FAULT_HEARTBEAT: Final = 0x8130
"""CiA 301 "life guard error or heartbeat error" (EPOS4 "CAN heartbeat error")."""
FAULT_GENERIC: Final = 0x1000
FAULT_STO: Final = 0x8A88
"""EPOS4 "STO error": the safe torque off inputs de-energised (drivers/sim/estop.py)."""

SILENT_FOREVER_MS: Final = 0xFFFF_FFFF

# error register 0x1001 bits (CiA 301)
ERR_REG_GENERIC: Final = 0x01
ERR_REG_CURRENT: Final = 0x02
ERR_REG_COMMUNICATION: Final = 0x10
ERR_REG_PROFILE: Final = 0x20

ERROR_REGISTER_FOR: Final[dict[int, int]] = {
    FAULT_OVERCURRENT: ERR_REG_GENERIC | ERR_REG_CURRENT,
    FAULT_ENCODER: ERR_REG_GENERIC | ERR_REG_PROFILE,
    FAULT_HEARTBEAT: ERR_REG_GENERIC | ERR_REG_COMMUNICATION,
}
"""Error register bits set by each fault code (default: generic)."""

FAULT_FIELDS: Final = (
    (1, "drop TPDO probability per-mille", cod.UNSIGNED16),
    (2, "drop RX probability per-mille", cod.UNSIGNED16),
    (3, "corrupt TPDO probability per-mille", cod.UNSIGNED16),
    (4, "TPDO delay us", cod.UNSIGNED32),
    (5, "silent for ms", cod.UNSIGNED32),
    (6, "raise fault code", cod.UNSIGNED16),
    (7, "external torque mNm", cod.INTEGER32),
    (8, "wall angle mrad", cod.INTEGER32),
    (9, "wall stiffness mNm/rad", cod.UNSIGNED32),
    (10, "brake holding torque mNm", cod.UNSIGNED32),
)
COUNTER_FIELDS: Final = (
    (1, "rx frames"),
    (2, "rx ignored"),
    (3, "rx malformed"),
    (4, "sync count"),
    (5, "tpdo sent"),
    (6, "tpdo dropped"),
    (7, "tpdo corrupted"),
    (8, "rx dropped"),
    (9, "emcy sent"),
    (10, "late physics steps"),
)
TRUTH_FIELDS: Final = (
    (1, "theta rad"),
    (2, "dtheta rad/s"),
    (3, "ddtheta rad/s2"),
    (4, "motor torque at joint Nm"),
    (5, "simulated time s"),
    (6, "current true A"),
    (7, "reaction torque Nm"),
    (8, "patient torque Nm"),
    (9, "patient model torque Nm"),
    (10, "wall torque Nm"),
    (11, "voluntary torque Nm"),
    (12, "max voluntary torque Nm"),
    (13, "robot on forearm torque Nm"),
)

MAX_EXTERNAL_TORQUE_MNM: Final = 50_000
"""0x5F00:07 limit (|mNm|)."""
MAX_WALL_ANGLE_MRAD: Final = 6_300
"""0x5F00:08 limit (|mrad|)."""
MAX_WALL_STIFFNESS_MNM_PER_RAD: Final = 2_000_000
"""0x5F00:09 limit (mNm/rad): 2000 Nm/rad keeps the wall stable at the 1 ms physics step."""


def _record(index: int, name: str, fields: tuple, access: str, data_type: int | None = None) -> cod.ODRecord:
    rec = cod.ODRecord(name, index)
    sub0 = cod.ODVariable("Highest sub-index supported", index, 0)
    sub0.data_type = cod.UNSIGNED8
    sub0.access_type = "ro"
    sub0.default = len(fields)
    rec.add_member(sub0)
    for item in fields:
        sub, label = item[0], item[1]
        var = cod.ODVariable(label, index, sub)
        var.data_type = item[2] if len(item) > 2 else data_type
        var.access_type = access
        var.default = 0.0 if var.data_type == cod.REAL32 else 0
        rec.add_member(var)
    return rec


def add_simulator_objects(od: cod.ObjectDictionary) -> None:
    """Add 0x5F00 (fault injection), 0x5F01 (counters) and 0x5F02 (truth) to ``od``."""
    od.add_object(_record(OBJ_FAULTS, "Simulator fault injection", FAULT_FIELDS, "rw"))
    od.add_object(_record(OBJ_COUNTERS, "Simulator counters", COUNTER_FIELDS, "ro", cod.UNSIGNED32))
    od.add_object(_record(OBJ_TRUTH, "Simulator plant truth", TRUTH_FIELDS, "ro", cod.REAL32))


class FaultInjector:
    """Run-time fault state of one simulated drive (config + SDO writes to 0x5F00).

    Args:
        config: Faults from the config file.
        seed: Seed of the random generator deciding drops and corruption (repeatable runs).

    Attributes:
        drop_tpdo_permille, drop_rx_permille, corrupt_tpdo_permille: Probabilities (per-mille).
        delay_tpdo_s: Extra TPDO latency (s).
        silent_until_s: Wall-clock (monotonic) time until which the drive is silent; 0 = not
            silent; ``inf`` = for ever.
        pending_fault: Error code waiting to be raised by the drive (0 = none).
        last_injected_fault: Last code raised through 0x5F00:06.
    """

    __slots__ = (
        "config",
        "_rng",
        "drop_tpdo_permille",
        "drop_rx_permille",
        "corrupt_tpdo_permille",
        "delay_tpdo_s",
        "silent_until_s",
        "silent_ms",
        "pending_fault",
        "last_injected_fault",
        "_silent_armed",
        "_overcurrent_armed",
        "_encoder_armed",
        "sto_at_sim_s",
        "brake_grip_nm",
    )

    def __init__(self, config: SimFaultConfig, seed: int) -> None:
        self.config = config
        self._rng = random.Random(seed ^ 0x5F00)
        self.drop_tpdo_permille = round(config.drop_tpdo_probability * 1000)
        self.drop_rx_permille = round(config.drop_rx_probability * 1000)
        self.corrupt_tpdo_permille = round(config.corrupt_tpdo_probability * 1000)
        self.delay_tpdo_s = config.delay_tpdo_s
        self.silent_until_s = 0.0
        self.silent_ms = 0
        self.pending_fault = 0
        self.last_injected_fault = 0
        self._silent_armed = config.silent_after_s is not None
        self._overcurrent_armed = config.overcurrent_after_s is not None
        self._encoder_armed = config.encoder_fault_after_s is not None
        self.sto_at_sim_s = math.inf  # a category 1 e-stop's delayed STO (drivers/sim/estop.py)
        # a weak or failed holding brake: its true holding torque (Nm); None = as fitted
        self.brake_grip_nm: float | None = config.brake_holding_torque_nm

    # -- decisions (called per frame) -----------------------------------------------------------
    def drop_tpdo(self) -> bool:
        """Decide whether this TPDO is dropped."""
        return self.drop_tpdo_permille > 0 and self._rng.random() * 1000.0 < self.drop_tpdo_permille

    def drop_rx(self) -> bool:
        """Decide whether this received SYNC/RPDO is lost."""
        return self.drop_rx_permille > 0 and self._rng.random() * 1000.0 < self.drop_rx_permille

    def corrupt_tpdo(self) -> bool:
        """Decide whether this TPDO is garbled."""
        return self.corrupt_tpdo_permille > 0 and self._rng.random() * 1000.0 < self.corrupt_tpdo_permille

    @staticmethod
    def corrupt(data: bytes) -> bytes:
        """A garbled copy of ``data``: one byte short (wrong DLC) and every bit flipped."""
        return bytes(b ^ 0xFF for b in data[:-1]) if data else b"\xff"

    def is_silent(self, now_s: float) -> bool:
        """True while the drive must not transmit anything (``now_s``: monotonic time)."""
        if self.silent_until_s == 0.0:
            return False
        if now_s < self.silent_until_s:
            return True
        self.silent_until_s = 0.0
        self.silent_ms = 0
        return False

    def set_silent_ms(self, ms: int, now_s: float) -> None:
        """Start (ms > 0) or end (ms = 0) a silence; 0xFFFFFFFF = for ever."""
        self.silent_ms = ms
        if ms == 0:
            self.silent_until_s = 0.0
        elif ms == SILENT_FOREVER_MS:
            self.silent_until_s = float("inf")
        else:
            self.silent_until_s = now_s + ms / 1000.0

    def on_sim_time(self, sim_t_s: float, now_s: float) -> None:
        """Arm the config's timed faults once simulated time reaches them."""
        cfg = self.config
        if self._silent_armed and sim_t_s >= cfg.silent_after_s:  # type: ignore[operator]
            self._silent_armed = False
            if cfg.silent_for_s is None:
                self.set_silent_ms(SILENT_FOREVER_MS, now_s)
            else:
                self.set_silent_ms(max(1, round(cfg.silent_for_s * 1000)), now_s)
        if self._overcurrent_armed and sim_t_s >= cfg.overcurrent_after_s:  # type: ignore[operator]
            self._overcurrent_armed = False
            self.pending_fault = FAULT_OVERCURRENT
        if self._encoder_armed and sim_t_s >= cfg.encoder_fault_after_s:  # type: ignore[operator]
            self._encoder_armed = False
            self.pending_fault = FAULT_ENCODER
        if sim_t_s >= self.sto_at_sim_s:
            self.sto_at_sim_s = math.inf
            self.pending_fault = FAULT_STO

    def inject(self, code: int) -> None:
        """Raise fault ``code`` at the next physics step (0x5F00:06)."""
        self.last_injected_fault = code
        if code:
            self.pending_fault = code


__all__ = [
    "FaultInjector",
    "add_simulator_objects",
    "OBJ_FAULTS",
    "OBJ_COUNTERS",
    "OBJ_TRUTH",
    "FAULT_OVERCURRENT",
    "FAULT_ENCODER",
    "FAULT_HEARTBEAT",
    "FAULT_GENERIC",
    "SILENT_FOREVER_MS",
    "ERROR_REGISTER_FOR",
    "MAX_EXTERNAL_TORQUE_MNM",
    "MAX_WALL_ANGLE_MRAD",
    "MAX_WALL_STIFFNESS_MNM_PER_RAD",
]
