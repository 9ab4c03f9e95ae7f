"""Drive profiles (drivers/cia402/profiles.py): the EPOS4 as it is, a generic CiA 402 drive built
from its EDS, feedback chosen from what the dictionary offers, units per vendor, identity from the
EDS or config with a clear mismatch error, and the layout fitted to 8-byte frames. End to end
against the simulated drive serving each dictionary on a ``virtual`` bus."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import canopen
import pytest
from rigs import eds_without

from drivers.base import DrivePhase
from drivers.cia402 import codec as c
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from drivers.cia402.profiles import (
    EPOS4_DCF,
    GENERIC_EDS,
    PROFILES,
    VelocityUnit,
    fit_frames,
    parse_object_address,
    resolve,
)
from hil.errors import ConfigError, InitializationError

GENERIC_DRIVE = {"profile": "generic", "velocity_unit": "increments_per_s"}


def _od(path: Path) -> Any:
    return canopen.import_od(str(path), 1)


# ---------------------------------------------------------------------------------- pure
def test_epos4_profile_is_the_shipped_layout() -> None:
    r = resolve(PROFILES["epos4"], _od(EPOS4_DCF), source=str(EPOS4_DCF))
    assert r.rpdo == c.RPDO1_LAYOUT and r.tpdo1 == c.TPDO1_LAYOUT and r.tpdo2 == c.TPDO2_LAYOUT
    assert (
        r.current == c.MappedObject(0x30D1, 2, 32, True)
        and not r.current_per_mille
        and r.current_unit_a == 1e-3
    )
    assert r.torque_in_pdo and r.velocity_unit is VelocityUnit.SI_UNIT_OBJECT
    assert (r.vendor_id, r.product_code) == (0xFB, 0x65520000) and r.vendor_name == "maxon motor ag"
    assert PROFILES["epos4"].rated_torque_unit_nm == 1e-6 and PROFILES["generic"].rated_torque_unit_nm == 1e-3


def test_generic_profile_takes_what_the_eds_offers() -> None:
    od = _od(GENERIC_EDS)
    assert 0x30D1 not in od and 0x6078 in od and 0x6075 in od and 0x6077 in od and 0x60A9 not in od
    r = resolve(PROFILES["generic"], od, source=str(GENERIC_EDS))
    assert r.tpdo1 == c.TPDO1_LAYOUT
    assert r.tpdo2 == c.PdoLayout([c.MappedObject(0x606C, 0, 32, True), c.MappedObject(0x6078, 0, 16, True)])
    assert r.tpdo2.size == 6 and r.current_per_mille
    assert (r.vendor_id, r.product_code) == (0, 0x402) and "generic-cia402-cst.eds" in r.identity_source
    # a vendor object named in config wins over 0x6078 (here: 0x6078 itself, named, per-mille)
    r2 = resolve(PROFILES["generic"], od, source="g.eds", current_object=(0x6078, 0))
    assert r2.current_per_mille
    # the EPOS4's own current object works with the generic profile when named
    r3 = resolve(
        PROFILES["generic"],
        _od(EPOS4_DCF),
        source="e.dcf",
        current_object=(0x30D1, 2),
        current_object_unit_a=1e-3,
    )
    assert r3.tpdo2 == c.TPDO2_LAYOUT and not r3.current_per_mille


def test_missing_feedback_objects_are_named() -> None:
    with pytest.raises(ConfigError, match=r"0x30D1:02 \(profile epos4\) is not in .*offers 0x6078"):
        resolve(PROFILES["epos4"], _od(GENERIC_EDS), source="generic.eds")
    with pytest.raises(
        ConfigError, match=r"no current actual value \(no 0x6078\).*drive.current_actual_object"
    ):
        resolve(PROFILES["generic"], _od(EPOS4_DCF), source="epos4.dcf")
    with pytest.raises(ConfigError, match=r"0x1000:00 \(current actual \(vendor\)\) is not PDO-mappable"):
        resolve(PROFILES["generic"], _od(EPOS4_DCF), source="epos4.dcf", current_object=(0x1000, 0))


def test_without_torque_actual_the_layout_refits(tmp_path: Path) -> None:
    eds = eds_without(GENERIC_EDS, tmp_path, 0x6077)
    od = _od(eds)
    assert 0x6077 not in od and 0x6041 in od
    r = resolve(PROFILES["generic"], od, source=str(eds))
    assert not r.torque_in_pdo and r.tpdo1.size == 6 and r.tpdo2.size == 6
    assert [e.index for e in r.tpdo1.entries] == [0x6041, 0x6064]


def test_fit_frames_next_fit_in_order() -> None:
    u16, i32, i16 = (
        c.MappedObject(0x6041, 0, 16, False),
        c.MappedObject(0x6064, 0, 32, True),
        c.MappedObject(0x6077, 0, 16, True),
    )
    v32, cur32 = c.MappedObject(0x606C, 0, 32, True), c.MappedObject(0x30D1, 2, 32, True)
    assert fit_frames([u16, i32, i16, v32, cur32]) == [(u16, i32, i16), (v32, cur32)]
    assert fit_frames([u16, i32, v32, cur32]) == [(u16, i32), (v32, cur32)]  # order kept, never reordered
    with pytest.raises(ValueError):
        fit_frames([c.MappedObject(0x1234, 0, 72, False)])


def test_object_address_and_config_keys() -> None:
    assert parse_object_address("0x30D1:02", "k") == (0x30D1, 2) and parse_object_address("0x6078", "k") == (
        0x6078,
        0,
    )
    for bad in ("30D1:zz", "0x0001", 3.5):
        with pytest.raises(ConfigError):
            parse_object_address(bad, "drive.current_actual_object")
    cfg = Cia402Config(profile="generic")
    assert cfg.dcf_path == str(GENERIC_EDS) and cfg.vendor == "generic" and cfg.rated_torque_unit == 1e-3
    assert Cia402Config().dcf_path == str(EPOS4_DCF) and Cia402Config().rated_torque_unit == 1e-6
    with pytest.raises(ConfigError, match="drive.profile"):
        Cia402Config(profile="elmo")
    with pytest.raises(ConfigError, match="drive.velocity_unit"):
        Cia402Config(velocity_unit="rad_s")
    with pytest.raises(ConfigError, match="drive.expected_product_code"):
        Cia402Config(expected_product_code="some")


# ---------------------------------------------------------------------------------- end to end
@pytest.fixture
def generic_sim(sim_factory: Any, virtual_channel: str) -> Any:
    data = Path(__file__).resolve().parent / "data" / "sim_generic_inertia.yaml"
    return sim_factory("virtual", virtual_channel, config=data)


def _drive(sim: Any, **cfg: Any) -> Cia402Drive:
    cfg.setdefault("sdo_timeout_s", 0.3)
    cfg.setdefault("drive_heartbeat_timeout_s", 1.0)
    return Cia402Drive(
        sim.bus_config, Cia402Config(node_id=sim.node_id, **cfg), period_s=0.001, lockstep=True
    )


def _cycles(d: Cia402Drive, n: int, torque_nm: float = 0.0) -> Any:
    st = d.state
    for _ in range(n):
        d.send_sync()
        st = d.poll(0.5)
        d.write(torque_nm, 0.0)
    return st


def _enable(d: Cia402Drive) -> None:
    d.request_enable()
    for _ in range(100):
        if _cycles(d, 1).phase is DrivePhase.ENABLED:
            return
    raise AssertionError(f"not enabled: {d.state}")


def test_generic_drive_units_and_current_from_6078(generic_sim: Any) -> None:
    with _drive(generic_sim, **GENERIC_DRIVE) as d:
        d.open()
        assert d.scale.nm_per_permille == pytest.approx(0.323e-3 * 13)  # 0x6076 = 323 mNm
        assert d.scale.rad_per_count == pytest.approx(2 * 3.141592653589793 / (4096 * 13))
        assert d.identity["torque_constant_nm_per_a"] == pytest.approx(0.323 / 3.0)
        assert d.max_torque_nm == pytest.approx(6.0 * 0.323 / 3.0 * 13, rel=1e-6)  # 0x6073 = 2000 per-mille
        _enable(d)
        st = _cycles(d, 50, 1.4)
        assert st.current_a == pytest.approx(1.4 / (0.323 / 3.0 * 13), abs=0.003)  # 1 per-mille = 3 mA
        assert st.torque_nm == pytest.approx(1.4, rel=0.01)
        assert st.velocity_rad_s > 0 and st.rx_ignored == 0


def test_max_current_is_written_to_6073(generic_sim: Any) -> None:
    with _drive(generic_sim, max_current_a=4.5, **GENERIC_DRIVE) as d:
        d.open()
        assert generic_sim.sdo_u(0x6073, 0) == 1500  # per-mille of 0x6075 = 3 A
        assert d.identity["output_current_limit_ma"] == 4500


def test_generic_eds_without_0x60a9_needs_the_velocity_unit(generic_sim: Any) -> None:
    d = _drive(generic_sim, profile="generic")
    with pytest.raises(InitializationError, match="no 0x60A9.*drive.velocity_unit"):
        d.open()
    d.shutdown()


def test_identity_from_the_eds_mismatch_is_clear(generic_sim: Any) -> None:
    d = _drive(generic_sim)  # the EPOS4 profile and DCF, but the drive on the bus is the generic one
    with pytest.raises(
        InitializationError,
        match=(
            r"vendor id 0x00000000, expected 0x000000FB \(vendor from maxon-epos4-50-15-node1.dcf.*maxon motor ag "
            r"EPOS4 Module 50/15\); the drive on the bus is not the one .* describes"
        ),
    ):
        d.open()
    d.shutdown()
    d = _drive(generic_sim, expected_vendor_id=0x9A, **GENERIC_DRIVE)
    with pytest.raises(
        InitializationError, match=r"expected 0x0000009A \(vendor from drive.expected_vendor_id"
    ):
        d.open()
    d.shutdown()
    d = _drive(generic_sim, expected_product_code=0x1234, **GENERIC_DRIVE)
    with pytest.raises(InitializationError, match=r"product code 0x00000402, expected 0x00001234"):
        d.open()
    d.shutdown()
    with _drive(generic_sim, expected_product_code="any", **GENERIC_DRIVE) as d:
        d.open()
        assert d.identity["product_code"] == 0x402


def test_drive_without_torque_actual_reports_current_times_kt(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    eds = eds_without(GENERIC_EDS, tmp_path, 0x6077)
    data = Path(__file__).resolve().parent / "data" / "sim_generic_inertia.yaml"
    sim = sim_factory("virtual", virtual_channel, config=data, dcf_path=str(eds))
    with _drive(sim, dcf_path=str(eds), **GENERIC_DRIVE) as d:
        d.open()
        assert d.identity["torque_feedback"].startswith("current x k_t")
        assert sim.sdo_u(0x1A00, 0) == 2  # statusword, position: 6 bytes
        _enable(d)
        st = _cycles(d, 50, -1.4)
        assert st.torque_nm == pytest.approx(-1.4, rel=0.01)
        assert st.torque_nm == pytest.approx(st.current_a * d.identity["torque_constant_nm_per_a"] * 13)


def test_bus_budget_rows_behind_the_readme() -> None:
    """tools/bench_driver.py's bus budget (worst-case stuffing): what docs/lab/can.md's table says."""
    from rigs import load_tool

    bench = load_tool("bench_driver")
    rows = {}
    for name in ("epos4", "generic"):
        _spec, prof = bench._profile_layouts(name)
        b = bench.bus_budget(
            prof,
            rate_hz=1000.0,
            bitrates=[125_000, 250_000, 500_000, 1_000_000],
            axes=[1, 2],
            n_hb=20,
            m_hb=100,
            max_load=0.8,
        )
        rows[name] = {(r["bitrate_bps"], r["axes"]): r for r in b["rows"]}
    # a standard frame of n bytes: 34 + 8n stuffed bits, worst case + floor((33 + 8n) / 4), + 13
    assert rows["epos4"][(1_000_000, 1)]["bits_per_tick_worst"] == pytest.approx(
        55 + 115 + 2 * 135 + 65 / 20 + 65 / 100
    )
    assert rows["epos4"][(1_000_000, 1)]["holds"] and not rows["epos4"][(1_000_000, 2)]["holds"]
    assert rows["generic"][(1_000_000, 2)]["holds"]  # TPDO2 of 6 bytes: 0.79
    for name in rows:
        for (br, axes), r in rows[name].items():
            assert r["holds"] == (br == 1_000_000 and (axes == 1 or name == "generic"))
    assert rows["epos4"][(500_000, 1)]["max_rate_hz"] == pytest.approx(901, abs=1)
