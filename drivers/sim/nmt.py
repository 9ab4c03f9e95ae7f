"""The simulated drive's CiA 301 network services: NMT, heartbeats and EMCY.

- **NMT**: boot-up message, PRE-OPERATIONAL, OPERATIONAL, STOPPED (:data:`NMT_TABLE`), reset
  node (the application objects return to their DCF values; the arm, being physics, stays where
  it is) and reset communication. Handled here rather than by canopen's ``NmtSlave``, which sends
  no boot-up on a remote reset and whose heartbeat timer could not be silenced by fault injection.
- **Heartbeats**: producer 0x1017, consumer 0x1016 (monitoring starts with the first heartbeat
  received). On a loss: EMCY 0x8130, error register bit 4, the 0x6007 reaction and the 0x1029:01
  NMT reaction (0 pre-operational, 1 none, 2 stopped).
- **EMCY**: sent in PRE-OPERATIONAL and OPERATIONAL on the COB-ID of 0x1014.

:class:`NmtServices` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of; it
owns ``_nmt``, ``_consumers``, ``_hb_last_rx``, ``_hb_lost`` and ``_next_hb_tx_s`` and uses the
object dictionary (:mod:`.od`), the CiA 402 reactions (:mod:`.cia402`) and the drive's transmit
path (``_tx``).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Final

import can

from drivers.cia402 import codec
from drivers.cia402.codec import NmtCommand, NmtState
from drivers.sim import faults as F
from drivers.sim.pdo import PDO_NOT_VALID

log = logging.getLogger(__name__)

EMCY_COMMUNICATION: Final = 0x8100

NMT_TABLE: Final[dict[tuple[NmtState, NmtCommand], NmtState]] = {
    (NmtState.PRE_OPERATIONAL, NmtCommand.START): NmtState.OPERATIONAL,
    (NmtState.STOPPED, NmtCommand.START): NmtState.OPERATIONAL,
    (NmtState.PRE_OPERATIONAL, NmtCommand.STOP): NmtState.STOPPED,
    (NmtState.OPERATIONAL, NmtCommand.STOP): NmtState.STOPPED,
    (NmtState.OPERATIONAL, NmtCommand.ENTER_PRE_OPERATIONAL): NmtState.PRE_OPERATIONAL,
    (NmtState.STOPPED, NmtCommand.ENTER_PRE_OPERATIONAL): NmtState.PRE_OPERATIONAL,
}


class NmtServices:
    """NMT slave, heartbeat producer and consumer, EMCY producer (a part of ``SimDrive``)."""

    def _boot(self) -> None:
        """INITIALISING -> boot-up message -> PRE-OPERATIONAL."""
        self._nmt = NmtState.BOOTUP
        self._tx(codec.COB_HEARTBEAT_BASE + self.node_id, codec.HEARTBEAT_DATA[NmtState.BOOTUP])
        self._nmt = NmtState.PRE_OPERATIONAL
        self._schedule_heartbeat(time.monotonic(), restart=True)
        log.info("simulated drive %d booted (pre-operational)", self.node_id)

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

    def _produce_heartbeat(self, now: float) -> None:
        """Send the heartbeat when it is due (0x1017)."""
        if now >= self._next_hb_tx_s:
            if self._nmt is not NmtState.BOOTUP:
                self._tx(codec.COB_HEARTBEAT_BASE + self.node_id, codec.HEARTBEAT_DATA[self._nmt])
            self._schedule_heartbeat(now)

    def _heartbeat_deadline(self, deadline: float) -> float:
        """The earlier of ``deadline`` and the next heartbeat to send or to expect (s, monotonic)."""
        if self._next_hb_tx_s < deadline:
            deadline = self._next_hb_tx_s
        for node, last in self._hb_last_rx.items():
            expiry = last + self._consumers[node]
            if node not in self._hb_lost and expiry < deadline:
                deadline = expiry
        return deadline

    def _rebuild_consumers(self) -> None:
        """The heartbeat consumers from 0x1016 (node -> timeout in s)."""
        self._consumers = {}
        for sub in range(1, self._od_int(0x1016, 0) + 1):
            value = self._od_int(0x1016, sub)
            node, ms = (value >> 16) & 0xFF, value & 0xFFFF
            if ms and 1 <= node <= 127:
                self._consumers[node] = ms / 1000.0
        self._hb_last_rx = {k: v for k, v in self._hb_last_rx.items() if k in self._consumers}
        self._hb_lost &= set(self._consumers)

    def _on_heartbeat(self, msg: can.Message) -> None:
        try:
            codec.decode_heartbeat(msg.data)
        except ValueError:
            self.counters.rx_malformed += 1
            return
        node = msg.arbitration_id - codec.COB_HEARTBEAT_BASE
        self._hb_last_rx[node] = time.monotonic()
        self._hb_lost.discard(node)

    def _check_consumers(self, now: float) -> None:
        """Declare a monitored node lost once its heartbeat is overdue (one per call)."""
        for node, last in self._hb_last_rx.items():
            if node not in self._hb_lost and now > last + self._consumers[node]:
                self._hb_lost.add(node)
                self._on_heartbeat_lost(node)
                break  # the dict may have changed (NMT reaction)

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

    def _emcy(self, code: int, register: int) -> None:
        if self._nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            cob = self._od_int(0x1014, 0)
            if not cob & PDO_NOT_VALID and self._tx(cob & 0x7FF, codec.encode_emcy(code, register)):
                self.counters.emcy_sent += 1
