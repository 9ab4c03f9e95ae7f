"""Golden-byte, round-trip and saturation tests for drivers.cia402.codec and .emcy.

Expected bytes are derived by hand from CiA 301/402 (little-endian), not from the encoder.
"""

from __future__ import annotations

import math
import struct

import pytest

from drivers.cia402 import codec as c
from drivers.cia402.emcy import describe_emcy, describe_emcy_frame, describe_error_register
from hil.errors import NonFiniteError

H = bytes.fromhex


# ------------------------------------------------------------------------------ COB-IDs
def test_cob_ids_node1_and_127() -> None:
    ids = c.cob_ids(1)
    assert ids == c.CobIds(
        rpdo1=0x201, tpdo1=0x181, tpdo2=0x281, emcy=0x081, heartbeat=0x701, sdo_rx=0x601, sdo_tx=0x581
    )
    assert c.cob_ids(127).heartbeat == 0x77F
    for bad in (0, 128, -1, 1.0):
        with pytest.raises(ValueError):
            c.cob_ids(bad)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ SYNC
def test_sync_golden() -> None:
    assert c.encode_sync() == b""
    assert c.encode_sync(1) == H("01")
    assert c.encode_sync(240) == H("f0")
    assert c.decode_sync(b"") is None
    assert c.decode_sync(H("07")) == 7
    with pytest.raises(ValueError):
        c.encode_sync(0)
    with pytest.raises(ValueError):
        c.encode_sync(241)
    with pytest.raises(ValueError):
        c.decode_sync(H("0102"))


# ------------------------------------------------------------------------------ NMT / heartbeat
@pytest.mark.parametrize(
    "cmd,node,golden",
    [
        (c.NmtCommand.START, 1, "0101"),
        (c.NmtCommand.STOP, 1, "0201"),
        (c.NmtCommand.ENTER_PRE_OPERATIONAL, 0, "8000"),
        (c.NmtCommand.RESET_NODE, 5, "8105"),
        (c.NmtCommand.RESET_COMMUNICATION, 127, "827f"),
    ],
)
def test_nmt_golden(cmd: c.NmtCommand, node: int, golden: str) -> None:
    assert c.encode_nmt(cmd, node) == H(golden)
    assert c.decode_nmt(H(golden)) == (cmd, node)


def test_nmt_rejects_bad() -> None:
    with pytest.raises(ValueError):
        c.encode_nmt(0x03, 1)
    with pytest.raises(ValueError):
        c.encode_nmt(c.NmtCommand.START, 128)
    with pytest.raises(ValueError):
        c.decode_nmt(H("01"))
    with pytest.raises(ValueError):
        c.decode_nmt(H("0301"))
    with pytest.raises(ValueError):
        c.decode_nmt(H("0180"))


def test_heartbeat_golden() -> None:
    assert c.encode_heartbeat(c.NmtState.BOOTUP) == H("00")
    assert c.encode_heartbeat(c.NmtState.STOPPED) == H("04")
    assert c.encode_heartbeat(c.NmtState.OPERATIONAL) == H("05")
    assert c.encode_heartbeat(c.NmtState.PRE_OPERATIONAL) == H("7f")
    assert c.encode_heartbeat(0x05) is c.HEARTBEAT_DATA[c.NmtState.OPERATIONAL]  # built once
    assert c.decode_heartbeat(H("7f")) == 0x7F
    assert c.decode_heartbeat(H("85")) == 0x05  # node-guarding toggle bit removed
    assert not c.is_nmt_state(0x12) and c.is_nmt_state(0x7F)
    with pytest.raises(ValueError):
        c.encode_heartbeat(0x12)
    with pytest.raises(ValueError):
        c.decode_heartbeat(b"")
    with pytest.raises(ValueError):
        c.decode_heartbeat(H("0505"))


# ------------------------------------------------------------------------------ EMCY
def test_emcy_golden() -> None:
    assert c.encode_emcy(0x8130, 0x11) == H("3081110000000000")
    assert c.encode_emcy(0x2310, 0x02, H("0102030405")) == H("1023020102030405")
    frame = c.decode_emcy(H("3081110000000000"))
    assert frame == c.EmcyFrame(0x8130, 0x11, bytes(5))
    assert c.decode_emcy(H("0000000000000000")).code == 0  # error reset


def test_emcy_rejects_bad() -> None:
    for args in ((0x10000, 0), (-1, 0), (0x1000, 0x100), (0x1000, 0, bytes(6))):
        with pytest.raises(ValueError):
            c.encode_emcy(*args)
    for n in (0, 7, 9):
        with pytest.raises(ValueError):
            c.decode_emcy(bytes(n))


def test_emcy_texts() -> None:
    assert describe_emcy(0x8130) == "CAN heartbeat error"
    assert describe_emcy(0x8130, vendor="generic") == "life guard error or heartbeat error"
    assert describe_emcy(0x7390) == "missing main sensor error"
    assert describe_emcy(0x2310) == "overcurrent error"
    assert describe_emcy(0x4310) == "excess temperature drive"  # CiA 402 fallback
    assert describe_emcy(0x0000) == "error reset or no error"
    assert describe_emcy(0x8F12) == "unknown error 0x8F12 (class: monitoring)"
    assert describe_emcy(0x81AB) == "unknown error 0x81AB (class: communication)"
    assert describe_emcy(0xA123) == "unknown error 0xA123"
    assert describe_emcy(0x1_8130) == "CAN heartbeat error"  # masked to 16 bit, never raises
    assert describe_error_register(0x11) == "generic, communication"
    assert describe_error_register(0) == ""
    text = describe_emcy_frame(0x8130, 0x11, H("0100000000"))
    assert (
        text == "0x8130 CAN heartbeat error [register: generic, communication] [manufacturer: 01 00 00 00 00]"
    )


# ------------------------------------------------------------------------------ cyclic PDOs
def test_rpdo1_golden() -> None:
    # controlword 0x000F, target torque +100 = 0x0064, offset -2 = 0xFFFE
    assert c.encode_rpdo1(0x000F, 100, -2) == H("0f006400feff")
    assert c.decode_rpdo1(H("0f006400feff")) == (0x000F, 100, -2)
    assert c.encode_rpdo1(0x0006, 0, 0) == H("060000000000")
    assert c.RPDO1_SIZE == 6


def test_rpdo1_saturates_never_wraps() -> None:
    assert c.encode_rpdo1(0x0F, 40000, -40000) == H("0f00ff7f0080")
    assert c.encode_rpdo1(0x0F, 32768, -32769) == H("0f00ff7f0080")
    assert c.decode_rpdo1(c.encode_rpdo1(0x0F, 10**9, -(10**9)))[1:] == (32767, -32768)
    with pytest.raises(ValueError):
        c.encode_rpdo1(0x10000, 0, 0)
    with pytest.raises(ValueError):
        c.encode_rpdo1(-1, 0, 0)
    with pytest.raises(ValueError):
        c.decode_rpdo1(bytes(5))


def test_tpdo1_golden() -> None:
    # statusword 0x0627, position -3200 = 0xFFFFF380, torque -1 = 0xFFFF
    assert c.encode_tpdo1(0x0627, -3200, -1) == H("270680f3ffffffff")
    assert c.decode_tpdo1(H("270680f3ffffffff")) == (0x0627, -3200, -1)
    assert c.decode_tpdo1(H("3702401f00001027")) == (0x0237, 8000, 10000)
    assert c.encode_tpdo1(0x27, 2**40, 99999) == H("2700ffffff7fff7f")
    with pytest.raises(ValueError):
        c.decode_tpdo1(bytes(7))
    with pytest.raises(ValueError):
        c.encode_tpdo1(0x10000, 0, 0)


def test_tpdo2_golden() -> None:
    # velocity 1300 = 0x00000514, current -4760 mA = 0xFFFFED68
    assert c.encode_tpdo2(1300, -4760) == H("1405000068edffff")
    assert c.decode_tpdo2(H("1405000068edffff")) == (1300, -4760)
    assert c.encode_tpdo2(-(2**40), 2**40) == H("00000080ffffff7f")
    with pytest.raises(ValueError):
        c.decode_tpdo2(bytes(9))


# ------------------------------------------------------------------------------ PDO mapping
def test_mapping_entries_match_dcf_values() -> None:
    # values as they stand in the shipped DCF (decimal there)
    assert c.encode_mapping_entry(0x6040, 0, 16) == 1614807056 == 0x60400010
    assert c.encode_mapping_entry(0x6041, 0, 16) == 1614872592
    assert c.encode_mapping_entry(0x6061, 0, 8) == 1616969736
    assert c.encode_mapping_entry(0x30D1, 2, 32) == 0x30D10220
    assert c.decode_mapping_entry(0x60B20010) == (0x60B2, 0, 16)
    with pytest.raises(ValueError):
        c.encode_mapping_entry(0x6040, 0, 0)
    with pytest.raises(ValueError):
        c.encode_mapping_entry(0x10000, 0, 8)


def test_standard_layouts_equal_fixed_structs() -> None:
    assert c.RPDO1_LAYOUT.mapping_values == (0x60400010, 0x60710010, 0x60B20010)
    assert c.TPDO1_LAYOUT.mapping_values == (0x60410010, 0x60640020, 0x60770010)
    assert c.TPDO2_LAYOUT.mapping_values == (0x606C0020, 0x30D10220)
    assert c.RPDO1_LAYOUT.encode((0x0F, 100, -2)) == c.encode_rpdo1(0x0F, 100, -2)
    assert c.TPDO1_LAYOUT.decode(H("270680f3ffffffff")) == (0x0627, -3200, -1)
    assert c.TPDO2_LAYOUT.decode(H("1405000068edffff")) == (1300, -4760)
    assert (c.RPDO1_LAYOUT.size, c.TPDO1_LAYOUT.size, c.TPDO2_LAYOUT.size) == (6, 8, 8)


def test_generic_layout_dcf_default_tpdo1() -> None:
    # DCF default TPDO1: statusword u16 + modes of operation display i8 -> 3 bytes
    layout = c.PdoLayout([c.MappedObject(0x6041, 0, 16, False), c.MappedObject(0x6061, 0, 8, True)])
    assert layout.size == 3
    assert layout.encode((0x0237, 10)) == H("37020a")
    assert layout.encode((0x0237, -3)) == H("3702fd")
    assert layout.decode(H("3702fd")) == (0x0237, -3)
    # saturation per type, both signed and unsigned
    assert layout.encode((70000, 200)) == H("ffff7f")
    assert layout.encode((-5, -200)) == H("000080")
    assert layout == c.PdoLayout(layout.entries) and hash(layout) == hash(c.PdoLayout(layout.entries))
    assert "0x6041:00/u16" in repr(layout)


def test_generic_layout_errors() -> None:
    with pytest.raises(ValueError):
        c.PdoLayout([])
    with pytest.raises(ValueError, match="1-bit"):
        c.PdoLayout([c.MappedObject(0x6040, 0, 1, False)])
    with pytest.raises(ValueError, match="max 64"):
        c.PdoLayout([c.MappedObject(0x6064, 0, 32, True)] * 3)
    with pytest.raises(ValueError):
        c.TPDO2_LAYOUT.encode((1,))
    with pytest.raises(ValueError):
        c.TPDO2_LAYOUT.decode(bytes(7))


# ------------------------------------------------------------------------------ SDO expedited
@pytest.mark.parametrize(
    "index,sub,data,golden",
    [
        (0x6060, 0, H("0a"), "2f6060000a000000"),  # modes of operation = 10 (i8)
        (0x1017, 0, H("6400"), "2b17100064000000"),  # producer heartbeat 100 ms (u16)
        (0x1016, 1, H("96007f00"), "2316100196007f00"),  # consumer hb: node 127, 150 ms (u32)
        (0x1A00, 0, H("00"), "2f001a0000000000"),  # mapping count 0
        (0x1800, 1, H("818100"), "2700180181810000"),  # 3-byte payload (e=1, s=1, n=1)
    ],
)
def test_sdo_download_golden(index: int, sub: int, data: bytes, golden: str) -> None:
    assert c.encode_sdo_download(index, sub, data) == H(golden)
    frame = c.decode_sdo(H(golden), from_server=False)
    assert frame == c.SdoFrame(c.SdoKind.DOWNLOAD_REQUEST, index, sub, data, 0)


def test_sdo_other_frames_golden() -> None:
    assert c.encode_sdo_download_response(0x6060, 0) == H("6060600000000000")
    assert c.encode_sdo_upload_request(0x1018, 1) == H("4018100100000000")
    assert c.encode_sdo_upload_response(0x1018, 1, H("fb000000")) == H("43181001fb000000")
    assert c.encode_sdo_upload_response(0x6061, 0, H("0a")) == H("4f6160000a000000")
    assert c.encode_sdo_abort(0x1018, 1, 0x06020000) == H("8018100100000206")
    assert c.decode_sdo(H("6060600000000000"), from_server=True).kind is c.SdoKind.DOWNLOAD_RESPONSE
    assert c.decode_sdo(H("4018100100000000"), from_server=False) == c.SdoFrame(
        c.SdoKind.UPLOAD_REQUEST, 0x1018, 1, b"", 0
    )
    up = c.decode_sdo(H("43181001fb000000"), from_server=True)
    assert up == c.SdoFrame(c.SdoKind.UPLOAD_RESPONSE, 0x1018, 1, H("fb000000"), 0)
    assert c.decode_sdo(H("4b41600037020000"), from_server=True).data == H("3702")
    ab = c.decode_sdo(H("8018100100000206"), from_server=True)
    assert ab.kind is c.SdoKind.ABORT and ab.abort_code == 0x06020000
    assert c.SDO_ABORT_TEXT[ab.abort_code] == "object does not exist in the object dictionary"


def test_sdo_rejects() -> None:
    with pytest.raises(ValueError):
        c.encode_sdo_download(0x6060, 0, b"")
    with pytest.raises(ValueError):
        c.encode_sdo_download(0x6060, 0, bytes(5))
    with pytest.raises(ValueError):
        c.encode_sdo_upload_request(0x10000, 0)
    with pytest.raises(ValueError):
        c.decode_sdo(bytes(7), from_server=True)
    with pytest.raises(ValueError, match="segmented"):
        c.decode_sdo(H("4108100004000000"), from_server=True)  # segmented upload initiate
    with pytest.raises(ValueError):
        c.decode_sdo(H("e000000000000000"), from_server=True)


# ------------------------------------------------------------------------------ units
EPOS4_RATED_NM = 512871e-6  # 0x6076 = 512871 uNm


def test_si_unit_velocity() -> None:
    assert c.decode_si_unit_velocity(0x00B44700) == pytest.approx(1.0 / 60.0)  # EPOS4 default rpm
    assert c.decode_si_unit_velocity(0xFDB44700) == pytest.approx(1e-3 / 60.0)  # milli-rpm
    assert c.decode_si_unit_velocity(0x00B40300) == 1.0  # rev/s
    for bad in (0x00B50000, 0x00B44701, 0x00B40400):
        with pytest.raises(ValueError):
            c.decode_si_unit_velocity(bad)


def test_unit_scale_factors_epos4_13_to_1() -> None:
    u = c.UnitScale(EPOS4_RATED_NM, 13.0, 3200, 1.0 / 60.0)
    # 1 per-mille = 0.512871 mNm at the motor x 13 at the joint
    assert u.nm_per_permille == pytest.approx(0.512871e-3 * 13, rel=1e-12)
    assert u.torque_nm_to_permille(1.0) == 150  # 149.985 -> 150
    assert u.torque_nm_to_permille(-1.0) == -150
    assert u.torque_nm_to_permille(10.0) == 1500  # 1499.85
    assert u.permille_to_nm(2000) == pytest.approx(13.335, abs=1e-3)  # DCF limit +-2000 pm
    # one joint turn = 3200 x 13 increments
    assert u.counts_to_rad(3200 * 13) == pytest.approx(2 * math.pi)
    assert u.counts_to_rad(-10400) == pytest.approx(-math.pi / 2)
    assert u.rad_to_counts(math.pi / 2) == 10400
    # 1300 motor rpm -> 1300/60 rev/s / 13 -> 10 pi / 3 rad/s at the joint
    assert u.velocity_to_rad_s(1300) == pytest.approx(10 * math.pi / 3)
    assert u.rad_s_to_velocity(10 * math.pi / 3) == 1300
    assert u.ma_to_a(-4760) == pytest.approx(-4.76)
    assert u.a_to_ma(4.7605) == 4761 and u.a_to_ma(-4.7605) == -4761
    assert u.permille_to_motor_nm(1000) == pytest.approx(EPOS4_RATED_NM)


def test_unit_scale_rounding_and_saturation() -> None:
    u = c.UnitScale(1.0, 1.0, 4096)  # 1 per-mille = 1 mNm exactly
    assert u.torque_nm_to_permille(0.0025) == 3  # half away from zero
    assert u.torque_nm_to_permille(-0.0025) == -3
    assert u.torque_nm_to_permille(0.0024) == 2
    assert u.torque_nm_to_permille(-0.0024) == -2
    assert u.torque_nm_to_permille(0.0) == 0
    assert u.torque_nm_to_permille(1e9) == 32767  # saturates, never wraps
    assert u.torque_nm_to_permille(-1e9) == -32768
    assert u.torque_nm_to_permille(32.7675) == 32767
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(NonFiniteError):
            u.torque_nm_to_permille(bad)
    assert u.rad_to_counts(1e30) == c.I32_MAX
    assert u.rad_s_to_velocity(-1e30) == c.I32_MIN


def test_unit_scale_negative_gear_flips_sign() -> None:
    u = c.UnitScale(EPOS4_RATED_NM, -13.0, 3200)
    assert u.torque_nm_to_permille(1.0) == -150
    assert u.counts_to_rad(3200 * 13) == pytest.approx(-2 * math.pi)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rated_torque_nm=0.0, gear_ratio=13.0, counts_per_motor_rev=3200),
        dict(rated_torque_nm=math.nan, gear_ratio=13.0, counts_per_motor_rev=3200),
        dict(rated_torque_nm=0.5, gear_ratio=0.0, counts_per_motor_rev=3200),
        dict(rated_torque_nm=0.5, gear_ratio=math.inf, counts_per_motor_rev=3200),
        dict(rated_torque_nm=0.5, gear_ratio=13.0, counts_per_motor_rev=0),
        dict(rated_torque_nm=0.5, gear_ratio=13.0, counts_per_motor_rev=3200, velocity_rev_s_per_unit=-1),
    ],
)
def test_unit_scale_rejects(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        c.UnitScale(**kwargs)


def test_roundtrip_through_structs() -> None:
    u = c.UnitScale(EPOS4_RATED_NM, 13.0, 3200)
    for tau in (-13.0, -1.234, 0.0, 0.5, 7.77):
        pm = u.torque_nm_to_permille(tau)
        _cw, t, o = c.decode_rpdo1(c.encode_rpdo1(0x0F, pm, pm))
        assert abs(u.permille_to_nm(t) - tau) <= u.nm_per_permille / 2 + 1e-12
        assert t == o == pm
    for theta in (-1.5, 0.0, 0.3, 2.0):
        sw, pos, _ = c.decode_tpdo1(c.encode_tpdo1(0x0237, u.rad_to_counts(theta), 0))
        assert abs(u.counts_to_rad(pos) - theta) <= u.rad_per_count / 2 + 1e-12
    assert struct.calcsize("<Hih") == 8
