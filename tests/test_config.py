"""Service config composition: the shipped profiles load, and every kind of bad file gives an
error naming the file, the key and the allowed range."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import yaml

from hil.config.loader import (
    CONFIG_DIR,
    SERVICE_SECTIONS,
    compose_service_config,
    load_service_config,
    read_yaml,
)
from hil.core.params import PatientParams
from hil.errors import ConfigError

PROFILES = ["demo.yaml", "demo-vcan.yaml", "epos4-can0.yaml"]


@pytest.mark.parametrize("name", PROFILES)
def test_shipped_profiles_load(name: str) -> None:
    cfg = load_service_config(CONFIG_DIR / name)
    assert cfg.drive.driver == "cia402"
    assert cfg.dt_s == 0.001
    assert cfg.feedforward.estimator_name() in cfg.estimators.run
    assert cfg.source.endswith(name)


def test_profiles_buses() -> None:
    assert load_service_config(CONFIG_DIR / "demo.yaml").bus.interface == "udp_multicast"
    vcan = load_service_config(CONFIG_DIR / "demo-vcan.yaml")
    assert (vcan.bus.interface, vcan.bus.channel) == ("socketcan", "vcan0")
    real = load_service_config(CONFIG_DIR / "epos4-can0.yaml")
    assert (real.bus.interface, real.bus.channel) == ("socketcan", "can0")
    assert real.sim is None and real.exercise.autostart is False
    assert real.drive.validated.abort_connection_option == 3


def test_every_section_of_the_documented_profile_is_present() -> None:
    doc = read_yaml(CONFIG_DIR / "epos4-can0.yaml")
    assert set(doc) == set(SERVICE_SECTIONS) - {"sim"}


@pytest.mark.parametrize("path", sorted((CONFIG_DIR / "patients").glob("*.yaml")), ids=lambda p: p.name)
def test_patient_examples(path: Path) -> None:
    doc = read_yaml(path)
    assert set(doc) == {"sim"} and set(doc["sim"]) == {"patient"}
    p = PatientParams.from_mapping(doc["sim"]["patient"], source=str(path))
    assert 0.02 < p.j_h_kgm2 < 0.2 and 1.0 < p.g_h_nm < 5.0


def test_minimal_config_and_precedence() -> None:
    cfg = compose_service_config({"drive": {"driver": "cia402"}})
    assert cfg.bus.interface == "udp_multicast" and not cfg.lockstep
    assert cfg.with_lockstep(True).lockstep and not cfg.lockstep  # CLI beats YAML, original untouched
    assert cfg.with_socket("/tmp/x.sock").control.socket_path == "/tmp/x.sock"
    assert cfg.with_socket(None) is cfg


def _demo() -> dict:
    return read_yaml(CONFIG_DIR / "demo.yaml")


def _with(path: tuple[str, ...], value: object) -> dict:
    doc = copy.deepcopy(_demo())
    d = doc
    for k in path[:-1]:
        d = d.setdefault(k, {})
    d[path[-1]] = value
    return doc


@pytest.mark.parametrize(
    "doc, key, fragment",
    [
        (_with(("robto",), {}), None, "unknown section"),
        (_with(("safety", "max_velocity_rad_s"), -1), "safety.max_velocity_rad_s", "allowed"),
        (_with(("safety", "typo_key"), 1), "safety.typo_key", "unknown key"),
        (_with(("bus", "interface"), "can-over-carrier-pigeon"), "bus.interface", "socketcan"),
        (_with(("drive", "driver"), "nope"), "drive.driver", "cia402"),
        (_with(("drive", "node_id"), 300), "drive.node_id", "[1, 127]"),
        (_with(("loop", "period_s"), 0.0), "loop.period_s", "allowed"),
        (_with(("loop", "mode"), "fast"), "loop.mode", "realtime"),
        (_with(("controller", "kp"), -5), "controller.kp", "allowed"),
        (_with(("state_filter", "kind"), "magic"), "state_filter.kind", "pseudo_diff"),
        (_with(("rtob", "g_rec_rad_s"), 0), "rtob.g_rec_rad_s", "allowed"),
        (_with(("estimators", "run"), ["rls", "psychic"]), "estimators.run", "adaline"),
        (_with(("estimators", "run"), []), "estimators.run", "non-empty"),
        (_with(("estimators", "params"), {"rls": {"lam": 2.0}}), "estimator.rls.lam", "allowed"),
        (_with(("estimators", "regressor"), "oracle"), "estimators.regressor", "reference"),
        (_with(("exercise", "amplitude_rad"), 3.0), "exercise.amplitude_rad", "allowed"),
        (_with(("exercise", "amplitude_rad"), 1.2), "exercise.amplitude_rad", "safety ROM"),
        (_with(("feedforward", "support_level"), 2), "feedforward.support_level", "[0, 1]"),
        (_with(("feedforward", "estimator"), "rls"), None, None),  # valid: rls is in run
        (_with(("telemetry", "can_trace"), "trace.txt"), "telemetry.can_trace", ".blf"),
        (_with(("control", "mode"), "0666"), "control.mode", "never world"),
        (_with(("service", "patient_id"), "Jane Doe"), None, "patient"),
        (_with(("service", "velocity_source"), "guess"), "service.velocity_source", "drive"),
        (_with(("safety", "tpdo_timeout_s"), 0.0015), "safety.tpdo_timeout_s", ">= 0.002"),
        (_with(("sim", "period_s"), 0.002), "sim.period_s", "0.001"),
        (_with(("sim", "patient"), {"j_h_kgm2": -1}), "patient.j_h_kgm2", "allowed"),
        ({"bus": {}}, "drive", "required section"),
    ],
)
def test_bad_values_name_file_key_and_range(
    tmp_path: Path, doc: dict, key: str | None, fragment: str | None
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    if fragment is None:
        load_service_config(path)
        return
    with pytest.raises(ConfigError) as err:
        load_service_config(path)
    text = str(err.value)
    assert str(path) in text, text
    if key is not None:
        assert err.value.key is not None and err.value.key.endswith(key), text
    assert fragment in text, text


def test_feedforward_estimator_must_run(tmp_path: Path) -> None:
    doc = _with(("feedforward", "estimator"), "adaline")
    doc["estimators"]["run"] = ["rls"]
    with pytest.raises(ConfigError) as err:
        compose_service_config(doc, source="x.yaml")
    assert err.value.key == "feedforward.estimator" and "rls" in str(err.value)


def test_yaml_syntax_error_gives_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("bus:\n  interface: virtual\n drive: [\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_service_config(path)
    assert "line" in str(err.value) and str(path) in str(err.value)


def test_missing_file_and_non_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_service_config(tmp_path / "nope.yaml")
    p = tmp_path / "list.yaml"
    p.write_text("- a\n- b\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="mapping"):
        load_service_config(p)
    p.write_text("drive: 5\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_service_config(p)
    assert err.value.key == "drive"


def test_estimators_build_and_params() -> None:
    cfg = compose_service_config(
        {
            "drive": {"driver": "cia402"},
            "estimators": {
                "run": ["rls", "adaline"],
                "params": {"rls": {"lam": 0.999}},
                "j_h0_kgm2": 0.05,
                "g_h0_nm": 2.0,
            },
            "feedforward": {"estimator": "rls"},
        }
    )
    ests = cfg.estimators.build(0.001, 200.0)
    assert [e.name for e in ests] == ["rls", "adaline"]
    assert ests[0].lam == 0.999
    assert (ests[1].j_h_kgm2, ests[1].g_h_nm) == (0.05, 2.0)
    with pytest.raises(ConfigError) as err:
        compose_service_config(
            {
                "drive": {"driver": "cia402"},
                "feedforward": {"estimator": "rls"},
                "estimators": {"run": ["rls"], "params": {"adaline": {}}},
            }
        )
    assert err.value.key == "estimators.params.adaline"


def test_bus_port_is_checked_and_udp_multicast_only() -> None:
    from drivers.base import BusConfig
    from hil.errors import ConfigError

    assert BusConfig.from_mapping({"interface": "udp_multicast", "port": 40000}).can_kwargs()["port"] == 40000
    assert "port" not in BusConfig.from_mapping({"interface": "udp_multicast"}).can_kwargs()
    with pytest.raises(ConfigError, match="bus.port"):
        BusConfig.from_mapping({"interface": "udp_multicast", "port": 80})
    with pytest.raises(ConfigError, match="udp_multicast only"):
        BusConfig.from_mapping({"interface": "socketcan", "channel": "can0", "port": 40000}, source="x.yaml")


def test_can_trace_on_a_virtual_bus_is_refused_before_anything_starts() -> None:
    from hil.config.loader import compose_service_config
    from hil.errors import ConfigError

    doc = {
        "bus": {"interface": "virtual", "channel": "x"},
        "drive": {"driver": "cia402"},
        "telemetry": {"can_trace": "/tmp/never.asc"},
    }
    with pytest.raises(ConfigError, match="telemetry.can_trace") as err:
        compose_service_config(doc, source="lab.yaml")
    assert "lab.yaml" in str(err.value)


# -- issue 10: reading a config file is total and bounded -----------------------------------------

_HOSTILE_YAML = {
    # each of these gave a traceback, hung or silently took a value before the strict loader
    "non_utf8": (b"bus:\n  channel: \xff\xfe\n", "not UTF-8"),
    "deep_flow": (b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n", "nesting deeper"),
    "deep_block": ("".join("  " * i + f"k{i}:\n" for i in range(100)).encode(), "nesting deeper"),
    "alias_bomb": (
        b"a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
        b"c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n",
        "alias",
    ),
    "duplicate_top": (b"bus:\n  port: 40000\nbus:\n  port: 40001\n", "duplicate key 'bus'"),
    "duplicate_inner": (b"bus:\n  port: 40000\n  port: 40001\n", "duplicate key 'port'"),
    "merge_key": (b"a: &x {p: 1}\nb:\n  <<: *x\n", "alias"),
    "huge_int": (b"loop:\n  period_s: " + b"9" * 5000 + b"\n", "4300 digits"),
    "yaml11_bool_tag": (b"a: !!bool yes\n", "not a YAML 1.2 boolean"),  # 2024-13-45 is a string now
    "huge_file": (b"a: 1\n" + b"#" * (2 << 20) + b"\n", "too large"),
    "control_char": (b"a: \x01\n", "invalid YAML"),  # found by tests/test_fuzz_config.py
}


@pytest.mark.parametrize("name", sorted(_HOSTILE_YAML))
def test_hostile_yaml_gives_a_config_error_naming_the_file(tmp_path: Path, name: str) -> None:
    data, expect = _HOSTILE_YAML[name]
    p = tmp_path / f"{name}.yaml"
    p.write_bytes(data)
    with pytest.raises(ConfigError) as ei:
        read_yaml(p)
    assert str(p) in str(ei.value) and expect in str(ei.value)
    with pytest.raises(ConfigError):
        load_service_config(p)


def test_anchor_without_alias_and_shipped_profiles_still_load(tmp_path: Path) -> None:
    p = tmp_path / "anchor.yaml"
    p.write_text("bus: &b\n  port: 40000\n")
    assert read_yaml(p) == {"bus": {"port": 40000}}
    for f in [*CONFIG_DIR.glob("*.yaml"), *CONFIG_DIR.glob("patients/*.yaml")]:
        assert isinstance(read_yaml(f), dict)


def test_a_directory_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="directory"):
        read_yaml(tmp_path)


# -- issue 24: a typed config, YAML 1.2 scalars, a schema and a generated reference ---------------


def test_yaml_1_2_scalars(tmp_path: Path) -> None:
    p = tmp_path / "scalars.yaml"
    p.write_text(
        "a: yes\nb: no\nc: on\nd: off\ne: 1e3\nf: 0660\ng: 0o660\nh: 2024-13-45\ni: 1_000\n"
        "j: true\nk: ~\nl: -.inf\nm: 12:30\nn: 0x1F\n"
    )
    assert read_yaml(p) == {
        "a": "yes", "b": "no", "c": "on", "d": "off", "e": 1000.0, "f": 660, "g": 0o660,
        "h": "2024-13-45", "i": "1_000", "j": True, "k": None, "l": float("-inf"), "m": "12:30", "n": 31,
    }  # fmt: skip


@pytest.mark.parametrize(
    "text, key, expected",
    [
        ("rtob:\n  g_rec_rad_s: '200'\n", "rtob.g_rec_rad_s", "a number"),
        ("exercise:\n  autostart: yes\n", "exercise.autostart", "true or false"),
        ("telemetry:\n  fsync: on\n", "telemetry.fsync", "true or false"),
        ("safety:\n  max_overrun_streak: 1e3\n", "safety.max_overrun_streak", "an integer"),
        ("drive:\n  driver: cia402\n  node_id: 1.0\n", "drive.node_id", "an integer"),
        ("loop:\n  realtime:\n    cpus: [0, '1']\n", "loop.realtime.cpus[1]", "an integer"),
        ("sim:\n  robot:\n    j_kgm2: '0.1'\n", "sim.robot.j_kgm2", "a number"),
        ("estimators:\n  params:\n    rls: {lam: '0.99'}\n", "estimators.params.rls.lam", "a number"),
        ("state_filter:\n  g_vel_rad_s: [500]\n", "state_filter.g_vel_rad_s", "a number"),
        ("rtob:\n  g_rec: 200\n", "rtob.g_rec", "g_rec_rad_s"),
        ("sim:\n  faults:\n    drop: 1\n", "sim.faults.drop", "drop_tpdo_probability"),
    ],
)
def test_a_wrong_type_names_the_file_the_key_and_the_type(
    tmp_path: Path, text: str, key: str, expected: str
) -> None:
    p = tmp_path / "typed.yaml"
    base = "" if text.startswith("drive:") else "drive:\n  driver: cia402\n"
    p.write_text(base + text)
    with pytest.raises(ConfigError) as err:
        load_service_config(p)
    assert err.value.source == str(p) and err.value.key == key, str(err.value)
    assert expected in str(err.value.allowed), str(err.value)


def test_an_integer_where_a_float_is_expected_is_accepted() -> None:
    cfg = compose_service_config({"drive": {"driver": "cia402"}, "rtob": {"g_rec_rad_s": 200}})
    assert cfg.rtob.g_rec_rad_s == 200


def test_json_schema_covers_every_section_and_forbids_unknown_keys() -> None:
    import json

    from hil.config.typed import service_schema

    schema = service_schema()
    json.dumps(schema, allow_nan=False)
    assert set(schema["properties"]) == set(SERVICE_SECTIONS)
    assert schema["required"] == ["drive"] and schema["additionalProperties"] is False
    for name, sub in schema["$defs"].items():
        if sub.get("type") == "object":
            assert sub.get("additionalProperties") is False, name
    rtob = schema["$defs"]["Rtob"]["properties"]["g_rec_rad_s"]
    assert rtob["type"] == "number" and rtob["default"] == 200.0 and "cut-off" in rtob["description"]


def test_the_config_reference_is_generated_and_names_every_key() -> None:
    from hil.config.typed import config_reference_markdown, iter_keys

    ref = Path(__file__).resolve().parent.parent / "docs" / "config-reference.md"
    text = ref.read_text(encoding="utf-8")
    assert text == config_reference_markdown(), "regenerate: python tools/config_reference.py"
    for key, *_ in iter_keys():
        assert f"| `{key}` |" in text, key
    for key in (
        "rtob.g_rec_rad_s",
        "safety.stop_speed_rad_s",
        "drive.gear_ratio",
        "sim.robot.k_t_nm_per_a",
        "sim.patient.strength",
        "sim.patient.spasms[].at_s",
    ):
        assert f"| `{key}` |" in text, key


def test_the_lab_config_k_t_is_the_dcf_motor_k_t_times_its_gear() -> None:
    """config/epos4-can0.yaml's joint k_t follows from the shipped DCF: 0x3001:05 (uNm/A) x 0x3003."""
    import configparser

    dcf = configparser.ConfigParser(strict=False)
    dcf.read(Path(__file__).resolve().parent.parent / "drivers" / "data" / "maxon-epos4-50-15-node1.dcf")
    motor_k_t = int(dcf["3001sub5"]["ParameterValue"]) * 1e-6  # Nm/A at the motor
    gear = int(dcf["3003sub1"]["ParameterValue"]) / int(dcf["3003sub2"]["ParameterValue"])
    lab = load_service_config(CONFIG_DIR / "epos4-can0.yaml")
    assert abs(lab.drive.validated.gear_ratio) == gear == 26
    assert lab.robot.k_t_nm_per_a == pytest.approx(motor_k_t * gear, rel=1e-4)
    # the current limits keep the joint torque they stand for: below the torque clamp
    assert lab.safety.max_current_a * lab.robot.k_t_nm_per_a <= lab.safety.max_torque_nm


def test_hil_config_schema_prints_and_writes_the_schema(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from hil.config import schema_cli

    assert schema_cli.main([]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["title"] == "rehab-hil service config" and "safety" in printed["properties"]
    out = tmp_path / "config.schema.json"
    assert schema_cli.main(["-o", str(out)]) == 0
    assert json.loads(out.read_text()) == printed


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: float = 1.0


@dataclasses.dataclass(frozen=True)
class _Extra:
    b: int = 2


@dataclasses.dataclass(frozen=True)
class _Outer:
    x: _Inner = _Inner()
    hidden: int = dataclasses.field(default=0, metadata={"yaml": False})
    more: _Extra = dataclasses.field(default=_Extra(), metadata={"yaml_in": "x"})


def test_fields_marked_internal_are_no_keys_of_the_typed_model() -> None:
    """``metadata={"yaml": False}`` hides a field; ``{"yaml_in": "x"}`` merges its keys into ``x``."""
    import pydantic

    from hil.config.typed import dataclass_model

    model = dataclass_model(_Outer, "toy")
    assert set(model.model_fields) == {"x"}
    model.model_validate({"x": {"a": 2.0, "b": 3}}, strict=True)
    for bad in ({"hidden": 1}, {"more": {}}, {"x": {"b": "3"}}):
        with pytest.raises(pydantic.ValidationError):
            model.model_validate(bad, strict=True)
