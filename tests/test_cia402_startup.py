"""The CiA 402 driver's start-up sequence, frame by frame, against a golden record.

:meth:`Cia402Drive.open` talks SDO to the drive: identity, drive data, PDO mapping, mode,
heartbeats, reactions, limits, then NMT start. These tests run it against the simulated drive
(in-process, lockstep, ``virtual`` bus) while a passive listener on the same channel records
every frame the master sends (NMT, SDO requests), decoded to (what, index, subindex, bytes). The
record of each scenario, and what the driver made of the answers (identity in order, unit scale,
torque limit, cyclic decode, target state, or the error text), must equal the golden record in
``tests/fixtures/cia402_startup.json``, taken from the driver before its start-up was split into
steps (drivers/cia402/startup.py). A reordered, added, lost or changed SDO write fails here.

The golden record depends on what the simulated drive answers (drivers/sim). After an intended
change of the start-up sequence or of the simulator's dictionary, record it again and review the
diff::

    REHAB_HIL_RECORD_STARTUP=1 .venv/bin/python -m pytest -q tests/test_cia402_startup.py
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import can
import pytest
from rigs import eds_without

from drivers.cia402 import codec as c
from drivers.cia402 import startup as su
from drivers.cia402.config import Cia402Config
from drivers.cia402.driver import Cia402Drive
from drivers.cia402.profiles import GENERIC_EDS, MotorData
from hil.errors import HilError, InitializationError

HERE = Path(__file__).resolve().parent
GOLDEN = HERE / "fixtures" / "cia402_startup.json"
RECORD = os.environ.get("REHAB_HIL_RECORD_STARTUP") == "1"
EPOS4_SIM = HERE / "data" / "sim_inertia.yaml"
GENERIC_SIM = HERE / "data" / "sim_generic_inertia.yaml"
GENERIC = {"profile": "generic", "velocity_unit": "increments_per_s"}
MASTER_NODE = 127


def _without_6077(tmp: Path) -> Path:
    """The generic EDS without 0x6077 torque actual (the driver then derives torque from current)."""
    return eds_without(GENERIC_EDS, tmp, 0x6077)


# name -> (simulated drive's config, the simulator's overrides, the driver's drive: section)
SCENARIOS: dict[str, tuple[Path, dict[str, Any], dict[str, Any]]] = {
    "epos4": (EPOS4_SIM, {}, {}),
    "epos4-limits": (
        EPOS4_SIM,
        {},
        {
            "max_current_a": 5.0,
            "quick_stop_deceleration": 20000,
            "max_torque_nm": 4.0,
            "counts_per_motor_rev": 3200,
            "gear_ratio": -13.0,
            "abort_connection_option": 2,
            "quick_stop_option": 5,
        },
    ),
    "epos4-max-torque-above-the-drive": (EPOS4_SIM, {}, {"max_torque_nm": 100.0}),
    "epos4-counts-mismatch": (EPOS4_SIM, {}, {"counts_per_motor_rev": 4096}),
    "epos4-on-a-generic-drive": (GENERIC_SIM, {}, {}),
    "generic": (GENERIC_SIM, {}, dict(GENERIC)),
    "generic-max-current": (GENERIC_SIM, {}, {**GENERIC, "max_current_a": 4.5}),
    "generic-max-current-out-of-range": (GENERIC_SIM, {}, {**GENERIC, "max_current_a": 500.0}),
    "generic-without-velocity-unit": (GENERIC_SIM, {}, {"profile": "generic"}),
    "generic-product-mismatch": (GENERIC_SIM, {}, {**GENERIC, "expected_product_code": 0x1234}),
    "generic-without-6077": (GENERIC_SIM, {"dcf_path": "<no 6077>"}, {**GENERIC, "dcf_path": "<no 6077>"}),
}


def _decode(msg: can.Message, node_id: int) -> list[Any]:
    """One frame of the master, as a JSON-able row."""
    cob, data = msg.arbitration_id, bytes(msg.data)
    if cob == c.COB_NMT:
        return ["nmt", data[0], data[1]]
    if cob == 0x600 + node_id and len(data) == 8:
        cmd = data[0]
        index, sub = int.from_bytes(data[1:3], "little"), data[3]
        where = f"0x{index:04X}:{sub:02X}"
        if cmd & 0xE0 == 0x40:
            return ["read", where]
        if cmd & 0xE0 == 0x20 and cmd & 0x03 == 0x03:  # expedited, size given
            return ["write", where, data[4 : 8 - ((cmd >> 2) & 0x03)].hex()]
    return ["frame", f"0x{cob:03X}", data.hex()]


def _outcome(drive: Cia402Drive) -> dict[str, Any]:
    """What the driver made of the drive's answers (exact: floats round-trip through JSON)."""
    s = drive.scale
    return {
        "identity": [[k, list(v) if isinstance(v, tuple) else v] for k, v in drive.identity.items()],
        "scale": None if s is None else {k: getattr(s, k) for k in s.__slots__ if hasattr(s, k)},
        "max_torque_nm": drive.max_torque_nm,
        "a_per_current_unit": drive._a_per_current_unit,
        "torque_in_pdo": drive._torque_in_pdo,
        "nm_per_a_joint": drive._nm_per_a_joint,
        "tpdo": [
            drive._tpdo1_struct.format,
            drive._tpdo1_size,
            drive._tpdo2_struct.format,
            drive._tpdo2_size,
        ],
        "cia402_state": None if drive.cia402_state is None else drive.cia402_state.value,
        "target_state": drive.target_state.value,
    }


def _run(name: str, sim_factory: Any, channel: str, tmp_path: Path) -> dict[str, Any]:
    sim_config, overrides, section = SCENARIOS[name]
    section = dict(section)
    overrides = dict(overrides)
    if section.get("dcf_path") == "<no 6077>":
        section["dcf_path"] = overrides["dcf_path"] = str(_without_6077(tmp_path))
    sim = sim_factory("virtual", channel, config=sim_config, **overrides)
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        cfg = Cia402Config(node_id=sim.node_id, sdo_timeout_s=0.5, drive_heartbeat_timeout_s=1.0, **section)
        drive = Cia402Drive(sim.bus_config, cfg, period_s=0.001, lockstep=True)
        error = None
        try:
            drive.open()
        except HilError as err:
            error = f"{type(err).__name__}: {err}"
        frames = []
        while (msg := listener.recv(0.0)) is not None:
            if msg.arbitration_id in (c.COB_NMT, 0x600 + sim.node_id):
                frames.append(_decode(msg, sim.node_id))
        record: dict[str, Any] = {"frames": frames, "error": error}
        if error is None:
            record.update(_outcome(drive))
        drive.shutdown()
        return record
    finally:
        listener.shutdown()


def _dumps(golden: dict[str, Any]) -> str:
    """The golden file, one frame or one field a line (reviewable diffs)."""
    out = ["{"]
    for i, (name, rec) in enumerate(sorted(golden.items())):
        out.append(f" {json.dumps(name)}: {{")
        fields = list(rec.items())
        for j, (key, value) in enumerate(fields):
            end = "," if j < len(fields) - 1 else ""
            if key in ("frames", "identity") and value:
                rows = ",\n".join(f"   {json.dumps(v)}" for v in value)
                out.append(f"  {json.dumps(key)}: [\n{rows}\n  ]{end}")
            else:
                out.append(f"  {json.dumps(key)}: {json.dumps(value)}{end}")
        out.append(" }" + ("," if i < len(golden) - 1 else ""))
    out.append("}")
    return "\n".join(out) + "\n"


def _golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_startup_sends_the_golden_sdo_sequence(
    name: str, sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    got = _run(name, sim_factory, virtual_channel, tmp_path)
    # tuples as lists, as in the file; no path of this checkout or of this run
    text = json.dumps(got).replace(str(tmp_path), "<tmp>").replace(str(HERE.parent), "<repo>")
    got = json.loads(text)
    if RECORD:
        golden = _golden()
        golden[name] = got
        GOLDEN.write_text(_dumps(golden))
        pytest.skip(f"recorded {name} into {GOLDEN.name}")
    want = _golden().get(name)
    assert want is not None, f"no golden record of {name!r}: record it (module docstring)"
    assert got["error"] == want["error"]
    # frame by frame first: the first difference is the message
    for i, (g, w) in enumerate(zip(got["frames"], want["frames"], strict=False)):
        assert g == w, f"frame {i}: sent {g}, the golden sequence has {w}"
    assert len(got["frames"]) == len(want["frames"])
    assert got == want


def test_golden_record_covers_every_branch_of_the_sequence() -> None:
    """The record is not trivially empty: the scenarios reach every part of the start-up."""
    golden = _golden()
    assert set(golden) == set(SCENARIOS)
    full = {tuple(f[:2]) for f in golden["epos4-limits"]["frames"]}
    for where in (
        "0x1000:00",
        "0x1018:01",
        "0x1018:02",
        "0x6502:00",
        "0x6076:00",
        "0x3001:05",
        "0x3000:05",
        "0x3003:01",
        "0x60A9:00",
        "0x6041:00",
        "0x1401:01",
        "0x6061:00",
    ):
        assert ("read", where) in full, where
    for where in (
        "0x1400:01",
        "0x1600:00",
        "0x1A00:01",
        "0x1801:02",
        "0x6060:00",
        "0x1016:01",
        "0x1017:00",
        "0x6007:00",
        "0x605A:00",
        "0x6085:00",
        "0x3001:02",
        "0x6071:00",
        "0x60B2:00",
    ):
        assert ("write", where) in full, where
    assert golden["epos4-limits"]["frames"][0] == ["nmt", int(c.NmtCommand.ENTER_PRE_OPERATIONAL), 1]
    assert golden["epos4-limits"]["frames"][-1] == ["nmt", int(c.NmtCommand.START), 1]
    generic = {tuple(f[:2]) for f in golden["generic-max-current"]["frames"]}
    for where in ("0x6075:00", "0x6073:00", "0x608F:01", "0x6091:02", "0x6072:00"):
        assert ("read", where) in generic, where
    assert ("write", "0x6073:00") in generic
    assert all(
        golden[n]["error"] for n in SCENARIOS if "mismatch" in n or "range" in n or "without-velocity" in n
    )


def test_the_golden_comparison_sees_a_reordered_write(
    sim_factory: Any, virtual_channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The comparison can fail: the same two writes in the other order is another sequence."""

    def swapped(sdo: su.SdoSession) -> None:
        sdo.write(0x60B2, 0, "h", 0, "torque offset = 0")
        sdo.write(0x6071, 0, "h", 0, "target torque = 0")

    monkeypatch.setattr(su, "zero_targets", swapped)
    got = _run("epos4", sim_factory, virtual_channel, tmp_path)
    want = _golden()["epos4"]["frames"]
    i = want.index(["write", "0x6071:00", "0000"])
    assert got["frames"][i] == ["write", "0x60B2:00", "0000"] and got["frames"] != want


# ---------------------------------------------------------------------------------- the steps alone
def test_sdo_session_names_the_object_of_an_abort(sim_factory: Any, virtual_channel: str) -> None:
    import canopen

    sim = sim_factory("virtual", virtual_channel, config=EPOS4_SIM)
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05
    network.connect(interface="virtual", channel=virtual_channel, receive_own_messages=False)
    try:
        od = canopen.import_od(Cia402Config().dcf_path, sim.node_id)
        node = canopen.RemoteNode(sim.node_id, od)
        node.sdo.RESPONSE_TIMEOUT = 0.5
        network.add_node(node)
        sdo = su.SdoSession(canopen, node, od, sim.node_id)
        assert sdo.read(0x1000, 0, "device type") & 0xFFFF == 402
        assert sdo.has(0x3001, 5) and not sdo.has(0x3001, 0x7F) and not sdo.has(0x2FFF)
        with pytest.raises(
            InitializationError, match=r"node 1: reading nothing 0x2FFF:00 aborted with 0x0602000"
        ):
            sdo.read(0x2FFF, 0, "nothing")
        with pytest.raises(
            InitializationError, match=r"node 1 refused a mode: writing 3 to 0x6060:00 aborted"
        ):
            sdo.write(0x6060, 0, "b", 3, "a mode")  # the simulator implements CST only
    finally:
        network.disconnect()


def test_encoder_counts_from_the_config_or_the_drive_never_guessed() -> None:
    assert su.encoder_counts(1, Cia402Config(), MotorData.EPOS4, 3200) == 3200
    assert su.encoder_counts(1, Cia402Config(counts_per_motor_rev=4096), MotorData.EPOS4, None) == 4096
    with pytest.raises(InitializationError, match="counts_per_motor_rev 4096 in the config.* is 3200"):
        su.encoder_counts(1, Cia402Config(counts_per_motor_rev=4096), MotorData.EPOS4, 3200)
    with pytest.raises(InitializationError, match=r"no 0x608F\); set drive.counts_per_motor_rev"):
        su.encoder_counts(1, Cia402Config(profile="generic"), MotorData.CIA402, None)


def test_current_limit_in_per_mille_of_the_rated_current() -> None:
    assert su.current_limit_permille(1, 4.5, 3.0) == 1500
    for bad in (500.0, 1e-4):
        with pytest.raises(InitializationError, match="outside 0x6073's range"):
            su.current_limit_permille(1, bad, 3.0)


def test_joint_torque_limit_is_the_least_of_drive_current_and_config(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cfg = Cia402Config(gear_ratio=-13.0)
    assert su.joint_torque_limit(1, cfg, 20.0, None, None) == 20.0
    assert su.joint_torque_limit(1, cfg, 20.0, 5.0, 0.1) == pytest.approx(5.0 * 0.1 * 13)
    assert su.joint_torque_limit(1, Cia402Config(max_torque_nm=4.0), 20.0, 5.0, 0.1) == 4.0
    assert not caplog.records
    assert su.joint_torque_limit(1, Cia402Config(max_torque_nm=30.0), 20.0, None, None) == 20.0
    assert "max_torque_nm 30.000 exceeds what the drive can give (20.000 Nm)" in caplog.text


def test_gear_note_is_recorded_and_a_mismatch_only_warned(caplog: pytest.LogCaptureFixture) -> None:
    ident: dict[str, Any] = {}
    su.check_gear(1, Cia402Config(gear_ratio=-13.0), MotorData.EPOS4, (13, 1), ident)
    assert ident == {"gear_reduction": (13, 1)} and not caplog.records
    su.check_gear(1, Cia402Config(gear_ratio=13.0), MotorData.CIA402, (26, 1), ident)
    assert "drive says 0x6091 = 26:1; using config" in caplog.text
    su.check_gear(1, Cia402Config(), MotorData.EPOS4, None, {})
