"""Pure CANopen / CiA 402 codecs for the cyclic path and the set-up frames.

Nothing here touches a bus: ``encode_*`` return ``bytes`` (or pack into a caller's
``bytearray``), ``decode_*`` take a bytes-like payload and return values. Every layout is a
precompiled :class:`struct.Struct` and constant frames are built once at import, so the tick
allocates as little as Python allows (one ``bytes`` per encoded frame, one tuple per decode).

Wire layout of the cyclic protocol (node id ``n``; little-endian as CANopen mandates)::

    0x080        SYNC        master, every tick     0 bytes (no counter)
    0x200 + n    RPDO1       master -> drive        controlword 0x6040 u16 | target torque 0x6071 i16
                                                     | torque offset 0x60B2 i16          (6 bytes)
    0x180 + n    TPDO1       drive -> master, SYNC  statusword 0x6041 u16 | position actual 0x6064 i32
                                                     | torque actual 0x6077 i16          (8 bytes)
    0x280 + n    TPDO2       drive -> master, SYNC  velocity actual 0x606C i32
                                                     | current actual 0x30D1:02 i32 mA   (8 bytes)
    0x080 + n    EMCY        drive, on event        error code u16 | error register u8 | 5 manuf.
    0x700 + n    heartbeat   both directions        NMT state byte
    0x000        NMT         master                 command u8 | node id u8 (0 = all)
    0x600 + n    SDO rx      master -> drive        (set-up only)
    0x580 + n    SDO tx      drive -> master        (set-up only)

Units (see :class:`UnitScale`, the one place where drive units meet SI units at the joint):

- torque: 0x6071/0x60B2/0x6077 are per-mille of 0x6076 motor rated torque (uNm on the EPOS4);
  joint Nm = per-mille / 1000 * rated_torque_Nm * gear_ratio.
- position: 0x6064 in increments of the main sensor (0x3000:05). On the shipped DCF the main
  sensor is the MILE encoder "digital incremental encoder 1" with 0x3010:01 = 800 pulses per
  turn, and 0x3000:05 = 3200 = 4 x 800, i.e. the resolution is *after* quadrature decoding
  (counts per motor revolution as seen in 0x6064). joint rad = counts / (cpr * gear) * 2 pi.
- velocity: 0x606C in the unit of 0x60A9 (EPOS4 default 0x00B44700 = rev/min of the motor,
  prefix 10^0); joint rad/s = value * 10^prefix / 60 * 2 pi / gear.
- current: 0x30D1:02 in mA; A = mA / 1000.

Signs: positive joint torque = positive motor torque = flexion (the plant convention). A drive
mounted the other way round is handled by a negative ``gear_ratio`` sign in config, never here.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Sequence
from typing import NamedTuple

from hil.core.hotpath import realtime
from hil.errors import NonFiniteError

# --------------------------------------------------------------------------------------------
# COB-IDs (CiA 301 pre-defined connection set)
# --------------------------------------------------------------------------------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY_BASE = 0x080
COB_TPDO1_BASE = 0x180
COB_RPDO1_BASE = 0x200
COB_TPDO2_BASE = 0x280
COB_RPDO2_BASE = 0x300
COB_TPDO3_BASE = 0x380
COB_RPDO3_BASE = 0x400
COB_TPDO4_BASE = 0x480
COB_RPDO4_BASE = 0x500
COB_SDO_TX_BASE = 0x580  # server (drive) -> client (master)
COB_SDO_RX_BASE = 0x600  # client (master) -> server (drive)
COB_HEARTBEAT_BASE = 0x700

I16_MIN, I16_MAX = -0x8000, 0x7FFF
I32_MIN, I32_MAX = -0x8000_0000, 0x7FFF_FFFF
U16_MAX = 0xFFFF

TWO_PI = 2.0 * math.pi


class CobIds(NamedTuple):
    """The COB-IDs of one node's cyclic and service frames."""

    rpdo1: int
    tpdo1: int
    tpdo2: int
    emcy: int
    heartbeat: int
    sdo_rx: int
    sdo_tx: int


def cob_ids(node_id: int) -> CobIds:
    """COB-IDs of node ``node_id`` (1..127) in the pre-defined connection set.

    Raises:
        ValueError: ``node_id`` is outside 1..127.
    """
    if not isinstance(node_id, int) or not 1 <= node_id <= 127:
        raise ValueError(f"node id must be an integer in 1..127, got {node_id!r}")
    return CobIds(
        rpdo1=COB_RPDO1_BASE + node_id,
        tpdo1=COB_TPDO1_BASE + node_id,
        tpdo2=COB_TPDO2_BASE + node_id,
        emcy=COB_EMCY_BASE + node_id,
        heartbeat=COB_HEARTBEAT_BASE + node_id,
        sdo_rx=COB_SDO_RX_BASE + node_id,
        sdo_tx=COB_SDO_TX_BASE + node_id,
    )


# --------------------------------------------------------------------------------------------
# SYNC
# --------------------------------------------------------------------------------------------
SYNC_DATA = b""
"""SYNC payload without counter (0x1019 absent on the EPOS4)."""


def encode_sync(counter: int | None = None) -> bytes:
    """SYNC payload: empty, or one counter byte 1..240 (CiA 301 0x1019).

    Raises:
        ValueError: ``counter`` outside 1..240.
    """
    if counter is None:
        return SYNC_DATA
    if not 1 <= counter <= 240:
        raise ValueError(f"SYNC counter must be in 1..240, got {counter}")
    return bytes((counter,))


def decode_sync(data: bytes | bytearray) -> int | None:
    """Return the SYNC counter, or None for a counter-less SYNC.

    Raises:
        ValueError: More than one data byte.
    """
    n = len(data)
    if n == 0:
        return None
    if n == 1:
        return data[0]
    raise ValueError(f"SYNC has {n} data bytes (allowed 0 or 1)")


# --------------------------------------------------------------------------------------------
# NMT and heartbeat
# --------------------------------------------------------------------------------------------
class NmtCommand(enum.IntEnum):
    """NMT command specifiers (CiA 301 7.2.8.3.1)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT states as carried in the heartbeat byte (CiA 301 7.2.8.3.2.1)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


_NMT = struct.Struct("<BB")
_NMT_COMMANDS = frozenset(int(c) for c in NmtCommand)
_NMT_STATES = frozenset(int(s) for s in NmtState)


def encode_nmt(command: NmtCommand | int, node_id: int) -> bytes:
    """NMT command frame payload (send on COB-ID 0x000): ``[command, node_id]``.

    Args:
        command: One of :class:`NmtCommand`.
        node_id: Target node 1..127, or 0 for all nodes.

    Raises:
        ValueError: Unknown command or node id out of range.
    """
    if int(command) not in _NMT_COMMANDS:
        raise ValueError(f"unknown NMT command 0x{int(command):02X}")
    if not 0 <= node_id <= 127:
        raise ValueError(f"NMT node id must be in 0..127, got {node_id}")
    return _NMT.pack(int(command), node_id)


def decode_nmt(data: bytes | bytearray) -> tuple[NmtCommand, int]:
    """Decode an NMT command payload into (command, node id).

    Raises:
        ValueError: Wrong length, unknown command or node id > 127.
    """
    if len(data) != 2:
        raise ValueError(f"NMT frame has {len(data)} bytes (expected 2)")
    cmd, node = _NMT.unpack(data)
    if cmd not in _NMT_COMMANDS:
        raise ValueError(f"unknown NMT command 0x{cmd:02X}")
    if node > 127:
        raise ValueError(f"NMT node id {node} > 127")
    return NmtCommand(cmd), node


HEARTBEAT_DATA = {s: bytes((int(s),)) for s in NmtState}
"""Constant heartbeat payloads per NMT state (built once)."""


def encode_heartbeat(state: NmtState | int) -> bytes:
    """Heartbeat payload for ``state`` (send on 0x700 + node id; the master's own id too).

    Raises:
        ValueError: ``state`` is not an NMT state.
    """
    try:
        return HEARTBEAT_DATA[NmtState(int(state))]
    except ValueError:
        raise ValueError(f"not an NMT state: 0x{int(state):02X}") from None


def decode_heartbeat(data: bytes | bytearray) -> int:
    """Return the NMT state byte of a heartbeat (bit 7, the node-guarding toggle, removed).

    Returns:
        The state as an int (compare with :class:`NmtState`); unknown values are returned as
        they are so that the caller can count them.

    Raises:
        ValueError: Payload is not exactly one byte.
    """
    if len(data) != 1:
        raise ValueError(f"heartbeat has {len(data)} bytes (expected 1)")
    return data[0] & 0x7F


def is_nmt_state(value: int) -> bool:
    """True if ``value`` is a defined NMT state byte."""
    return value in _NMT_STATES


# --------------------------------------------------------------------------------------------
# EMCY
# --------------------------------------------------------------------------------------------
_EMCY = struct.Struct("<HB5s")


class EmcyFrame(NamedTuple):
    """A decoded emergency frame."""

    code: int
    """Error code (CiA 301 table 21 / CiA 402 / vendor), 0x0000 = error reset."""
    register: int
    """Error register 0x1001 bits at the time of the EMCY."""
    manufacturer: bytes
    """Five manufacturer-specific bytes."""


def encode_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """EMCY payload: code u16, error register u8, manufacturer bytes zero-padded to 5.

    Raises:
        ValueError: Values out of range or more than 5 manufacturer bytes.
    """
    if not 0 <= code <= U16_MAX:
        raise ValueError(f"EMCY code must be u16, got {code}")
    if not 0 <= register <= 0xFF:
        raise ValueError(f"EMCY error register must be u8, got {register}")
    if len(manufacturer) > 5:
        raise ValueError(f"EMCY manufacturer field is 5 bytes at most, got {len(manufacturer)}")
    return _EMCY.pack(code, register, bytes(manufacturer))


def decode_emcy(data: bytes | bytearray) -> EmcyFrame:
    """Decode an EMCY payload.

    Raises:
        ValueError: Payload is not 8 bytes.
    """
    if len(data) != 8:
        raise ValueError(f"EMCY has {len(data)} bytes (expected 8)")
    code, register, manuf = _EMCY.unpack(data)
    return EmcyFrame(code, register, manuf)


# --------------------------------------------------------------------------------------------
# Cyclic PDOs (fixed layouts used by the driver)
# --------------------------------------------------------------------------------------------
RPDO1 = struct.Struct("<Hhh")
"""controlword u16, target torque i16 (per-mille), torque offset i16 (per-mille): 6 bytes."""
TPDO1 = struct.Struct("<Hih")
"""statusword u16, position actual i32 (inc), torque actual i16 (per-mille): 8 bytes."""
TPDO2 = struct.Struct("<ii")
"""velocity actual i32 (0x60A9 unit), current actual i32 (mA): 8 bytes."""

RPDO1_SIZE = RPDO1.size
TPDO1_SIZE = TPDO1.size
TPDO2_SIZE = TPDO2.size


def saturate_i16(value: int) -> int:
    """Clamp an int to the i16 range (never wraps)."""
    return I16_MIN if value < I16_MIN else (I16_MAX if value > I16_MAX else value)


def saturate_i32(value: int) -> int:
    """Clamp an int to the i32 range (never wraps)."""
    return I32_MIN if value < I32_MIN else (I32_MAX if value > I32_MAX else value)


def encode_rpdo1(controlword: int, target_torque_pm: int, torque_offset_pm: int) -> bytes:
    """RPDO1 payload. Torques are saturated to i16 (never wrapped).

    Raises:
        ValueError: ``controlword`` is not a u16.
    """
    if not 0 <= controlword <= U16_MAX:
        raise ValueError(f"controlword must be u16, got {controlword}")
    return RPDO1.pack(controlword, saturate_i16(target_torque_pm), saturate_i16(torque_offset_pm))


def decode_rpdo1(data: bytes | bytearray) -> tuple[int, int, int]:
    """Return (controlword, target torque per-mille, torque offset per-mille).

    Raises:
        ValueError: Payload is not 6 bytes.
    """
    if len(data) != RPDO1_SIZE:
        raise ValueError(f"RPDO1 has {len(data)} bytes (expected {RPDO1_SIZE})")
    return RPDO1.unpack(data)


def encode_tpdo1(statusword: int, position_inc: int, torque_pm: int) -> bytes:
    """TPDO1 payload (the drive's side). Position saturates to i32, torque to i16.

    Raises:
        ValueError: ``statusword`` is not a u16.
    """
    if not 0 <= statusword <= U16_MAX:
        raise ValueError(f"statusword must be u16, got {statusword}")
    return TPDO1.pack(statusword, saturate_i32(position_inc), saturate_i16(torque_pm))


def decode_tpdo1(data: bytes | bytearray) -> tuple[int, int, int]:
    """Return (statusword, position actual inc, torque actual per-mille).

    Raises:
        ValueError: Payload is not 8 bytes.
    """
    if len(data) != TPDO1_SIZE:
        raise ValueError(f"TPDO1 has {len(data)} bytes (expected {TPDO1_SIZE})")
    return TPDO1.unpack(data)


def encode_tpdo2(velocity: int, current_ma: int) -> bytes:
    """TPDO2 payload (the drive's side); both values saturate to i32."""
    return TPDO2.pack(saturate_i32(velocity), saturate_i32(current_ma))


def decode_tpdo2(data: bytes | bytearray) -> tuple[int, int]:
    """Return (velocity actual in 0x60A9 units, current actual mA).

    Raises:
        ValueError: Payload is not 8 bytes.
    """
    if len(data) != TPDO2_SIZE:
        raise ValueError(f"TPDO2 has {len(data)} bytes (expected {TPDO2_SIZE})")
    return TPDO2.unpack(data)


# --------------------------------------------------------------------------------------------
# Generic PDO mapping (0x16xx / 0x1Axx entries)
# --------------------------------------------------------------------------------------------
class MappedObject(NamedTuple):
    """One entry of a PDO mapping."""

    index: int
    subindex: int
    bit_length: int
    signed: bool


_FORMAT = {
    (8, False): "B",
    (8, True): "b",
    (16, False): "H",
    (16, True): "h",
    (32, False): "I",
    (32, True): "i",
    (64, False): "Q",
    (64, True): "q",
}


def encode_mapping_entry(index: int, subindex: int, bit_length: int) -> int:
    """The u32 written to 0x16xx/0x1Axx sub n: ``index << 16 | subindex << 8 | bit_length``.

    Raises:
        ValueError: A field is out of range.
    """
    if not 0 <= index <= 0xFFFF or not 0 <= subindex <= 0xFF or not 1 <= bit_length <= 64:
        raise ValueError(f"bad mapping entry 0x{index:04X}:{subindex} / {bit_length} bit")
    return (index << 16) | (subindex << 8) | bit_length


def decode_mapping_entry(value: int) -> tuple[int, int, int]:
    """Split a mapping u32 into (index, subindex, bit length)."""
    return (value >> 16) & 0xFFFF, (value >> 8) & 0xFF, value & 0xFF


class PdoLayout:
    """A PDO's payload layout built from its mapping entries.

    The simulated drive builds one from whatever the master wrote to 0x16xx/0x1Axx; the master
    uses the fixed ones below. Only byte-aligned 8/16/32/64-bit objects are supported (what the
    EPOS4 maps for CST); a PDO carries at most 8 bytes.

    Args:
        entries: Mapped objects in mapping order.

    Raises:
        ValueError: Empty mapping, an unsupported bit length, or more than 64 bits in total.
    """

    __slots__ = ("entries", "_struct", "size")

    def __init__(self, entries: Sequence[MappedObject]) -> None:
        entries = tuple(MappedObject(*e) for e in entries)
        if not entries:
            raise ValueError("a PDO mapping needs at least one entry")
        fmt = "<"
        for e in entries:
            try:
                fmt += _FORMAT[(e.bit_length, bool(e.signed))]
            except KeyError:
                raise ValueError(
                    f"0x{e.index:04X}:{e.subindex}: {e.bit_length}-bit objects are not supported "
                    "(allowed 8, 16, 32, 64)"
                ) from None
        st = struct.Struct(fmt)
        if st.size > 8:
            raise ValueError(f"PDO mapping is {st.size * 8} bits (max 64)")
        self.entries = entries
        self._struct = st
        self.size = st.size

    @property
    def struct(self) -> struct.Struct:
        """The precompiled little-endian layout (for a driver's cyclic decode)."""
        return self._struct

    @property
    def mapping_values(self) -> tuple[int, ...]:
        """The u32 values to write to sub 1..n of the mapping object."""
        return tuple(encode_mapping_entry(e.index, e.subindex, e.bit_length) for e in self.entries)

    def encode(self, values: Sequence[int]) -> bytes:
        """Pack ``values`` (one int per entry), saturating each to its type's range.

        Raises:
            ValueError: Wrong number of values.
        """
        if len(values) != len(self.entries):
            raise ValueError(f"expected {len(self.entries)} values, got {len(values)}")
        out = []
        for e, val in zip(self.entries, values, strict=True):
            bits = e.bit_length
            if e.signed:
                lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
            else:
                lo, hi = 0, (1 << bits) - 1
            val = int(val)
            out.append(lo if val < lo else (hi if val > hi else val))
        return self._struct.pack(*out)

    def decode(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack a payload.

        Raises:
            ValueError: Payload length differs from :attr:`size`.
        """
        if len(data) != self.size:
            raise ValueError(f"PDO has {len(data)} bytes (mapping needs {self.size})")
        return self._struct.unpack(data)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PdoLayout) and other.entries == self.entries

    def __hash__(self) -> int:
        return hash(self.entries)

    def __repr__(self) -> str:
        inner = ", ".join(
            f"0x{e.index:04X}:{e.subindex:02X}/{'i' if e.signed else 'u'}{e.bit_length}" for e in self.entries
        )
        return f"PdoLayout({inner})"


RPDO1_MAPPING = (
    MappedObject(0x6040, 0x00, 16, False),  # controlword
    MappedObject(0x6071, 0x00, 16, True),  # target torque (per-mille)
    MappedObject(0x60B2, 0x00, 16, True),  # torque offset (per-mille)
)
TPDO1_MAPPING = (
    MappedObject(0x6041, 0x00, 16, False),  # statusword
    MappedObject(0x6064, 0x00, 32, True),  # position actual value (inc)
    MappedObject(0x6077, 0x00, 16, True),  # torque actual value (per-mille)
)
TPDO2_MAPPING = (
    MappedObject(0x606C, 0x00, 32, True),  # velocity actual value (0x60A9 unit)
    MappedObject(0x30D1, 0x02, 32, True),  # current actual value (mA, EPOS4)
)
RPDO1_LAYOUT = PdoLayout(RPDO1_MAPPING)
TPDO1_LAYOUT = PdoLayout(TPDO1_MAPPING)
TPDO2_LAYOUT = PdoLayout(TPDO2_MAPPING)

# --------------------------------------------------------------------------------------------
# SDO expedited transfers (set-up only; CiA 301 7.2.4.3)
# --------------------------------------------------------------------------------------------
_SDO = struct.Struct("<BHB4s")
_SDO_U32 = struct.Struct("<BHBI")

SDO_CCS_DOWNLOAD_INITIATE = 1  # client command specifier, bits 7..5
SDO_CCS_UPLOAD_INITIATE = 2
SDO_SCS_UPLOAD_INITIATE = 2  # server command specifier
SDO_SCS_DOWNLOAD_INITIATE = 3
SDO_CS_ABORT = 4


class SdoKind(enum.Enum):
    """What an SDO frame is."""

    DOWNLOAD_REQUEST = "download_request"
    DOWNLOAD_RESPONSE = "download_response"
    UPLOAD_REQUEST = "upload_request"
    UPLOAD_RESPONSE = "upload_response"
    ABORT = "abort"


class SdoFrame(NamedTuple):
    """A decoded expedited SDO frame (or abort)."""

    kind: SdoKind
    index: int
    subindex: int
    data: bytes
    """Payload bytes (1..4, size-indicated) for expedited transfers, else b""."""
    abort_code: int
    """Abort code for :attr:`SdoKind.ABORT`, else 0."""


def _expedited_header(cs: int, n: int) -> int:
    if not 1 <= n <= 4:
        raise ValueError(f"an expedited SDO carries 1..4 bytes, got {n}")
    # cs(3) | 0 | n(2) = 4 - size | e = 1 | s = 1
    return (cs << 5) | ((4 - n) << 2) | 0x03


def encode_sdo_download(index: int, subindex: int, data: bytes) -> bytes:
    """Expedited SDO download request (master -> 0x600 + n), size indicated.

    Example: write i8 10 to 0x6060:00 -> ``2F 60 60 00 0A 00 00 00`` (0x2B for 2 bytes,
    0x27 for 3, 0x23 for 4).

    Raises:
        ValueError: ``data`` is not 1..4 bytes, or index/subindex out of range.
    """
    _check_address(index, subindex)
    return _SDO.pack(_expedited_header(SDO_CCS_DOWNLOAD_INITIATE, len(data)), index, subindex, bytes(data))


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    """Server's download acknowledgement (drive -> 0x580 + n): ``60 ii ii ss 00 00 00 00``."""
    _check_address(index, subindex)
    return _SDO.pack(SDO_SCS_DOWNLOAD_INITIATE << 5, index, subindex, b"")


def encode_sdo_upload_request(index: int, subindex: int) -> bytes:
    """Upload (read) request (master -> 0x600 + n): ``40 ii ii ss 00 00 00 00``."""
    _check_address(index, subindex)
    return _SDO.pack(SDO_CCS_UPLOAD_INITIATE << 5, index, subindex, b"")


def encode_sdo_upload_response(index: int, subindex: int, data: bytes) -> bytes:
    """Expedited upload response (drive -> 0x580 + n), size indicated.

    Raises:
        ValueError: ``data`` is not 1..4 bytes.
    """
    _check_address(index, subindex)
    return _SDO.pack(_expedited_header(SDO_SCS_UPLOAD_INITIATE, len(data)), index, subindex, bytes(data))


def encode_sdo_abort(index: int, subindex: int, abort_code: int) -> bytes:
    """SDO abort transfer (either direction): ``80 ii ii ss cc cc cc cc``."""
    _check_address(index, subindex)
    return _SDO_U32.pack(SDO_CS_ABORT << 5, index, subindex, abort_code & 0xFFFF_FFFF)


def _check_address(index: int, subindex: int) -> None:
    if not 0 <= index <= 0xFFFF or not 0 <= subindex <= 0xFF:
        raise ValueError(f"bad object address 0x{index:X}:{subindex}")


def decode_sdo(data: bytes | bytearray, *, from_server: bool) -> SdoFrame:
    """Decode an expedited SDO request/response or an abort.

    Args:
        data: 8-byte payload.
        from_server: True for frames on 0x580 + n (drive -> master), False for 0x600 + n.

    Raises:
        ValueError: Not 8 bytes, a segmented/block transfer, or an unknown command specifier.
    """
    if len(data) != 8:
        raise ValueError(f"SDO frame has {len(data)} bytes (expected 8)")
    head, index, sub, payload = _SDO.unpack(data)
    cs = head >> 5
    if cs == SDO_CS_ABORT:
        return SdoFrame(SdoKind.ABORT, index, sub, b"", _SDO_U32.unpack(data)[3])
    expedited = bool(head & 0x02)
    size_indicated = bool(head & 0x01)
    n = 4 - ((head >> 2) & 0x03) if size_indicated else 4
    if from_server:
        if cs == SDO_SCS_DOWNLOAD_INITIATE:
            return SdoFrame(SdoKind.DOWNLOAD_RESPONSE, index, sub, b"", 0)
        if cs == SDO_SCS_UPLOAD_INITIATE:
            if not expedited:
                raise ValueError(f"segmented SDO upload of 0x{index:04X}:{sub} not supported")
            return SdoFrame(SdoKind.UPLOAD_RESPONSE, index, sub, payload[:n], 0)
    else:
        if cs == SDO_CCS_DOWNLOAD_INITIATE:
            if not expedited:
                raise ValueError(f"segmented SDO download of 0x{index:04X}:{sub} not supported")
            return SdoFrame(SdoKind.DOWNLOAD_REQUEST, index, sub, payload[:n], 0)
        if cs == SDO_CCS_UPLOAD_INITIATE:
            return SdoFrame(SdoKind.UPLOAD_REQUEST, index, sub, b"", 0)
    raise ValueError(f"unsupported SDO command byte 0x{head:02X}")


SDO_ABORT_TEXT: dict[int, str] = {
    0x0503_0000: "toggle bit not alternated",
    0x0504_0000: "SDO protocol timed out",
    0x0504_0001: "client/server command specifier not valid or unknown",
    0x0601_0000: "unsupported access to an object",
    0x0601_0001: "attempt to read a write only object",
    0x0601_0002: "attempt to write a read only object",
    0x0602_0000: "object does not exist in the object dictionary",
    0x0604_0041: "object cannot be mapped to the PDO",
    0x0604_0042: "the number and length of the objects to be mapped would exceed PDO length",
    0x0604_0043: "general parameter incompatibility reason",
    0x0606_0000: "access failed due to a hardware error",
    0x0607_0010: "data type does not match, length of service parameter does not match",
    0x0609_0011: "sub-index does not exist",
    0x0609_0030: "invalid value for parameter",
    0x0609_0031: "value of parameter written too high",
    0x0609_0032: "value of parameter written too low",
    0x0800_0000: "general error",
    0x0800_0020: "data cannot be transferred or stored to the application",
    0x0800_0021: "data cannot be transferred because of local control",
    0x0800_0022: "data cannot be transferred because of the present device state",
}
"""CiA 301 SDO abort codes -> text."""


# --------------------------------------------------------------------------------------------
# Unit conversions (the one place)
# --------------------------------------------------------------------------------------------
SI_UNIT_REVOLUTION = 0xB4
SI_UNIT_MINUTE = 0x47
SI_UNIT_SECOND = 0x03


def decode_si_unit_velocity(value: int) -> float:
    """Motor revolutions per second represented by one unit of 0x606C, from 0x60A9.

    0x60A9 = prefix (i8, power of ten) << 24 | numerator unit << 16 | denominator unit << 8.
    EPOS4 default 0x00B44700 = 10^0 rev/min -> 1/60 rev/s per unit; 0xFDB44700 = 10^-3 rpm.

    Raises:
        ValueError: The unit is not rev per minute or rev per second.
    """
    prefix = (value >> 24) & 0xFF
    if prefix >= 0x80:
        prefix -= 0x100
    num = (value >> 16) & 0xFF
    den = (value >> 8) & 0xFF
    if num != SI_UNIT_REVOLUTION or den not in (SI_UNIT_MINUTE, SI_UNIT_SECOND) or value & 0xFF:
        raise ValueError(f"0x60A9 = 0x{value:08X} is not rev/min or rev/s")
    per_s = 60.0 if den == SI_UNIT_MINUTE else 1.0
    return (10.0**prefix) / per_s


@realtime
def round_half_away(x: float) -> int:
    """Round to the nearest int, halves away from zero (symmetric for +/- commands)."""
    return int(x + 0.5) if x >= 0.0 else -int(0.5 - x)


class UnitScale:
    """Conversions between drive units and SI at the joint, precomputed once.

    Args:
        rated_torque_nm: 0x6076 motor rated torque in Nm (EPOS4 stores uNm: divide by 1e6).
        gear_ratio: Motor turns per joint turn (signed: negative if the motor turns the other
            way than the joint's positive direction).
        counts_per_motor_rev: Position increments per motor revolution (0x3000:05, after
            quadrature).
        velocity_rev_s_per_unit: Motor rev/s per unit of 0x606C (:func:`decode_si_unit_velocity`).

    Raises:
        ValueError: A factor is zero, negative where it must be positive, or non-finite.
    """

    __slots__ = (
        "rated_torque_nm",
        "gear_ratio",
        "counts_per_motor_rev",
        "velocity_rev_s_per_unit",
        "nm_per_permille",
        "permille_per_nm",
        "rad_per_count",
        "count_per_rad",
        "rad_s_per_unit",
        "unit_per_rad_s",
        "nm_per_amp_motor",
    )

    A_PER_MA = 1e-3

    def __init__(
        self,
        rated_torque_nm: float,
        gear_ratio: float,
        counts_per_motor_rev: int,
        velocity_rev_s_per_unit: float = 1.0 / 60.0,
    ) -> None:
        for name, value in (
            ("rated_torque_nm", rated_torque_nm),
            ("counts_per_motor_rev", counts_per_motor_rev),
            ("velocity_rev_s_per_unit", velocity_rev_s_per_unit),
        ):
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not math.isfinite(gear_ratio) or gear_ratio == 0:
            raise ValueError(f"gear_ratio must be finite and non-zero, got {gear_ratio!r}")
        self.rated_torque_nm = float(rated_torque_nm)
        self.gear_ratio = float(gear_ratio)
        self.counts_per_motor_rev = int(counts_per_motor_rev)
        self.velocity_rev_s_per_unit = float(velocity_rev_s_per_unit)
        # joint Nm per per-mille of rated motor torque
        self.nm_per_permille = self.rated_torque_nm * 1e-3 * self.gear_ratio
        self.permille_per_nm = 1.0 / self.nm_per_permille
        # joint rad per motor increment
        self.rad_per_count = TWO_PI / (self.counts_per_motor_rev * self.gear_ratio)
        self.count_per_rad = 1.0 / self.rad_per_count
        # joint rad/s per 0x606C unit
        self.rad_s_per_unit = self.velocity_rev_s_per_unit * TWO_PI / self.gear_ratio
        self.unit_per_rad_s = 1.0 / self.rad_s_per_unit

    # -- master direction ------------------------------------------------------------------
    @realtime
    def torque_nm_to_permille(self, torque_nm: float) -> int:
        """Joint Nm -> per-mille of rated motor torque, rounded half away, saturated to i16.

        Raises:
            NonFiniteError: ``torque_nm`` is NaN or infinite.
        """
        x = torque_nm * self.permille_per_nm
        if not math.isfinite(x):  # NaN as well as both infinities, and no tuple built per call
            raise NonFiniteError(f"torque command is not finite: {torque_nm!r} Nm")  # hot: ok fault path
        if x >= I16_MAX:
            return I16_MAX
        if x <= I16_MIN:
            return I16_MIN
        return round_half_away(x)

    def permille_to_nm(self, permille: int) -> float:
        """Per-mille of rated motor torque -> joint Nm."""
        return permille * self.nm_per_permille

    def counts_to_rad(self, counts: int) -> float:
        """Motor increments -> joint rad."""
        return counts * self.rad_per_count

    def velocity_to_rad_s(self, value: int) -> float:
        """0x606C units -> joint rad/s."""
        return value * self.rad_s_per_unit

    @staticmethod
    def ma_to_a(current_ma: int) -> float:
        """mA -> A."""
        return current_ma * 1e-3

    # -- drive direction (the simulated drive) -----------------------------------------------
    def rad_to_counts(self, theta_rad: float) -> int:
        """Joint rad -> motor increments (rounded, saturated to i32)."""
        return saturate_i32(round_half_away(theta_rad * self.count_per_rad))

    def rad_s_to_velocity(self, dtheta_rad_s: float) -> int:
        """Joint rad/s -> 0x606C units (rounded, saturated to i32)."""
        return saturate_i32(round_half_away(dtheta_rad_s * self.unit_per_rad_s))

    @staticmethod
    def a_to_ma(current_a: float) -> int:
        """A -> mA (rounded, saturated to i32)."""
        return saturate_i32(round_half_away(current_a * 1e3))

    def permille_to_motor_nm(self, permille: int) -> float:
        """Per-mille -> motor-side Nm (before the gear)."""
        return permille * self.rated_torque_nm * 1e-3

    def __repr__(self) -> str:
        return (
            f"UnitScale(rated_torque_nm={self.rated_torque_nm}, gear_ratio={self.gear_ratio}, "
            f"counts_per_motor_rev={self.counts_per_motor_rev}, "
            f"velocity_rev_s_per_unit={self.velocity_rev_s_per_unit})"
        )
