"""The simulated drive's SDO write checks, one row per object of ``drivers.sim.od.SDO_WRITE_HANDLERS``.

Each checked object is written once with a value the EPOS4 refuses (the abort code it sends) and
once with one it accepts (stored, and what the drive caches from it follows). Over the virtual
bus, through the drive's own SDO server, in lockstep.
"""

from __future__ import annotations

import pytest
from canopen.sdo.exceptions import SdoAbortedError

from drivers.sim import faults as F
from drivers.sim.od import OPTION_RANGES, POSITIVE_PARAMETERS, SDO_WRITE_HANDLERS

INVALID = 0x0609_0030
TOO_HIGH = 0x0609_0031
TOO_LOW = 0x0609_0032

#: (index, sub, refused value, abort code, accepted value)
CASES = [
    (0x6060, 0, 7, INVALID, 10),  # modes of operation: CST only
    (0x605A, 0, 9, INVALID, 6),  # quick stop option code 0..8
    (0x605A, 0, -1, INVALID, 2),
    (0x605E, 0, 5, INVALID, 4),  # fault reaction option code 0..4
    (0x6007, 0, 4, INVALID, 3),  # abort connection option code 0..3
    (0x1029, 1, 3, INVALID, 2),  # error behaviour 0..2
    (0x6076, 0, 0, TOO_LOW, 400),  # rated torque > 0
    (0x6084, 0, 0, TOO_LOW, 5000),  # slow-down deceleration > 0
    (0x6085, 0, 0, TOO_LOW, 20000),  # quick-stop deceleration > 0
    (0x3001, 1, 0, TOO_LOW, 3000),  # nominal current > 0
    (0x3001, 2, 0, TOO_LOW, 4000),  # output current limit > 0
    (0x3001, 5, 0, TOO_LOW, 40000),  # torque constant > 0
    (0x60A9, 0, 0x00B4_4701, INVALID, 0xFDB4_4700),  # SI unit velocity: rev per minute or second only
    (0x1003, 0, 1, INVALID, 0),  # error history: only 0 (clear) may be written
    (0x1800, 2, 241, INVALID, 1),  # TPDO transmission type 241..251 reserved
    (0x1400, 2, 252, INVALID, 255),  # RPDO: no RTR-only types
    (0x1800, 1, 0x2000_0181 | 0x8000_0000, INVALID, 0xC000_0181),  # no 29-bit COB-ID
    (F.OBJ_FAULTS, 1, 1001, TOO_HIGH, 0),  # drop TPDO per-mille <= 1000
    (F.OBJ_FAULTS, 4, 1_000_001, TOO_HIGH, 0),  # TPDO delay <= 1 s (us)
    (F.OBJ_FAULTS, 7, 50_001, TOO_HIGH, 1500),  # external torque |mNm| <= 50000
    (F.OBJ_FAULTS, 7, -50_001, TOO_LOW, -1500),
    (F.OBJ_FAULTS, 8, 6_301, TOO_HIGH, -200),  # wall angle |mrad| <= 6300
    (F.OBJ_FAULTS, 9, 2_000_001, TOO_HIGH, 100_000),  # wall stiffness mNm/rad <= 2000000
]


def _write(h, index: int, sub: int, value: int) -> None:
    h.sdo_download(index, sub, h.drive._obj(index, sub).encode_raw(value))


def test_every_checked_object_is_in_the_table():
    checked = {index for index, *_ in CASES}
    assert checked <= set(SDO_WRITE_HANDLERS)
    assert set(OPTION_RANGES) <= checked and POSITIVE_PARAMETERS - {0x6073, 0x6075} <= checked


@pytest.mark.parametrize(
    ("index", "sub", "bad", "code", "good"), CASES, ids=[f"{c[0]:04X}:{c[1]}={c[2]}" for c in CASES]
)
def test_write_refused_with_the_epos4_abort_code_then_accepted(
    sim_factory, virtual_channel, index, sub, bad, code, good
):
    h = sim_factory("virtual", virtual_channel)
    before = h.drive._od_int(index, sub)
    with pytest.raises(SdoAbortedError) as err:
        _write(h, index, sub, bad)
    assert err.value.code == code
    assert h.drive._od_int(index, sub) == before  # a refused write stores nothing
    _write(h, index, sub, good)
    assert h.drive._od_int(index, sub) == good


def test_accepted_writes_reach_what_the_drive_caches(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel)
    d = h.drive
    _write(h, 0x605A, 0, 2)
    _write(h, 0x605E, 0, 1)
    _write(h, 0x6007, 0, 2)
    _write(h, 0x1029, 1, 2)
    _write(h, 0x3001, 2, 2500)
    assert (d._quick_stop_option, d._fault_reaction_option, d._abort_option, d._comm_error_behaviour) == (
        2,
        1,
        2,
        2,
    )
    assert d._sm.quick_stop_option == 2
    assert d._current_limit_a == pytest.approx(2.5)
    _write(h, 0x3001, 4, 0)  # thermal time constant: not checked, stored as written
    assert d._od_int(0x3001, 4) == 0
    _write(h, F.OBJ_FAULTS, 1, 1000)
    assert d.faults.drop_tpdo_permille == 1000
    _write(h, F.OBJ_FAULTS, 7, -1500)
    _write(h, F.OBJ_FAULTS, 8, 450)
    _write(h, F.OBJ_FAULTS, 9, 80_000)
    assert (d.patient.injected_nm, d.patient.wall_rad, d.patient.wall_stiffness_nm_per_rad) == (
        -1.5,
        0.45,
        80.0,
    )


def test_writing_zero_clears_the_error_history(sim_factory, virtual_channel):
    h = sim_factory("virtual", virtual_channel)
    _write(h, F.OBJ_FAULTS, 6, F.FAULT_OVERCURRENT)  # lockstep: raised at once, pushed into 0x1003
    assert h.drive._od_int(0x1003, 0) == 1 and h.drive._od_int(0x1003, 1) == 0x2310
    _write(h, 0x1003, 0, 0)
    assert h.drive._od_int(0x1003, 0) == 0
