"""The simulated drive's PDO engine (CiA 301): mapping, SYNC, TPDOs and RPDOs.

PDOs run per whatever the master wrote over SDO to 0x1400../0x1600.. and 0x1800../0x1A00..,
honouring COB-IDs, the valid bit and the transmission type (RPDO 0..240 applied at the next
SYNC, 254/255 at once; TPDO 0 and 1..240 every n-th SYNC, 254/255 on change, limited by the
inhibit time). The cyclic path does not use canopen's PDO machinery: payloads are packed and
unpacked with :class:`drivers.cia402.codec.PdoLayout` built from the mapping. The SDO write
checks of the PDO objects (:meth:`PdoEngine._check_pdo_comm`, :meth:`PdoEngine._check_pdo_map`)
refuse what an EPOS4 refuses, with its abort codes.

:class:`PdoEngine` is one of the parts :class:`drivers.sim.drive.SimDrive` is composed of; it
owns ``_tpdos``, ``_rpdos``, ``_sync_cob`` and ``_delayed`` (TPDOs held back by fault injection)
and uses the object dictionary (:mod:`.od`), the sample of present values and the drive's
transmit path.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Final

import can
import canopen.objectdictionary as cod
from canopen.sdo.exceptions import SdoAbortedError

from drivers.cia402 import codec
from drivers.cia402.codec import MappedObject, NmtState, PdoLayout
from drivers.sim import faults as F
from drivers.sim.cia402 import SUPPORTED_MODES
from drivers.sim.od import (
    ABORT_DEVICE_STATE,
    ABORT_INVALID_VALUE,
    ABORT_NO_SUBINDEX,
    ABORT_NOT_IN_OD,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE_TOO_HIGH,
)

log = logging.getLogger(__name__)

PDO_NOT_VALID: Final = 0x8000_0000
PDO_EXTENDED: Final = 0x2000_0000

EMCY_PDO_LENGTH: Final = 0x8210


class _Tpdo:
    __slots__ = (
        "number",
        "cob_id",
        "trans_type",
        "layout",
        "keys",
        "sync_count",
        "inhibit_s",
        "last_tx_s",
        "last_payload",
    )

    def __init__(
        self, number: int, cob_id: int, trans_type: int, layout: PdoLayout, inhibit_s: float
    ) -> None:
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


class PdoEngine:
    """PDO mapping, SYNC handling, TPDO production, RPDO consumption (a part of ``SimDrive``)."""

    def _rebuild_pdos(self) -> None:
        """The TPDO and RPDO tables and the SYNC COB-ID from the OD (valid, mapped PDOs only)."""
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
        self._sync_cob = self._od_int(0x1005, 0) & 0x7FF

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
            raise SdoAbortedError(ABORT_NO_SUBINDEX) from None
        if not obj.pdo_mappable or (rx and not obj.writable) or (not rx and not obj.readable):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        if obj.data_type not in cod.INTEGER_TYPES or len(obj) != bits or bits not in (8, 16, 32):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        return obj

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
        for key, value in zip(keys, values, strict=True):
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
        """SYNC: physics brought up to date, TPDOs sent, pending RPDOs applied, (lockstep) one step."""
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
            self._send_sync_tpdos(now)
            self._apply_sync_rpdos()
        if self._lockstep:
            self._physics_step(now)

    def _send_sync_tpdos(self, now: float) -> None:
        """At a SYNC: the synchronous TPDOs (type 0 at each SYNC, 1..240 at every n-th)."""
        for tpdo in self._tpdos:
            tt = tpdo.trans_type
            if tt == 0:
                self._send_tpdo(tpdo, now)
            elif tt <= 240:
                tpdo.sync_count += 1
                if tpdo.sync_count >= tt:
                    tpdo.sync_count = 0
                    self._send_tpdo(tpdo, now)

    def _apply_sync_rpdos(self) -> None:
        """At a SYNC: the synchronous RPDOs received since the last one become active."""
        for rpdo in self._rpdos:
            if rpdo.pending is not None:
                values, rpdo.pending = rpdo.pending, None
                self._apply_rpdo(rpdo.keys, values)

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

    def _flush_delayed(self, now: float) -> None:
        """Send the TPDOs held back by the injected delay whose time has come."""
        while self._delayed and self._delayed[0][0] <= now:
            _, cob, data = self._delayed.popleft()
            self._tx(cob, data, now=now)
