"""Property-based (hypothesis): any YAML document, and any bytes in a config file, give a
mapping or a ConfigError naming the file; never another exception or a hang. Every wrongly typed
value of every key of every section is refused with its file and its key."""

from __future__ import annotations

import copy
import tempfile
import types
import typing
from pathlib import Path
from typing import Any, Literal

import pydantic
import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hil.config.loader import CONFIG_DIR, STRICT_RESOLVERS, compose_service_config, read_yaml
from hil.config.typed import section_models
from hil.errors import ConfigError


class _Yaml12Dumper(yaml.SafeDumper):
    """Quotes what the strict (YAML 1.2) loader would read as a non-string (``1e3``, ``0o7``)."""

    yaml_implicit_resolvers = STRICT_RESOLVERS


_scalars = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20)
_docs = st.recursive(
    _scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=30,
)
_yaml_bits = st.sampled_from(
    [
        "a:",
        " ",
        "\n",
        "- ",
        "&x ",
        "*x",
        "<<: ",
        "!!python/name:os.system",
        "[",
        "]",
        "{",
        "}",
        ":",
        "? ",
        "'",
        '"',
        "\t",
        "9" * 50,
        "!!binary ",
        "%YAML 1.1\n",
        "---\n",
        "...\n",
        "\xff",
        "é",
        "\\",
        "#",
        "|",
        ">",
    ]
)


def _check(path: Path) -> None:
    try:
        doc = read_yaml(path)
    except ConfigError as err:
        assert str(path) in str(err)
        return
    assert isinstance(doc, dict)
    try:
        compose_service_config(doc, source=str(path))
    except ConfigError:
        pass


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=600)
    | st.lists(_yaml_bits, max_size=60).map(lambda xs: "".join(xs).encode("utf-8", "surrogatepass"))
)
@example(b"(:\n?")  # found by this test: keys None and "(" made the unknown-section message's sort raise
def test_any_bytes_in_a_config_file(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.yaml"
        p.write_bytes(data)
        _check(p)


@settings(max_examples=150, deadline=None)
@given(_docs)
def test_any_yaml_document(doc: object) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "doc.yaml"
        p.write_text(yaml.dump(doc, Dumper=_Yaml12Dumper), encoding="utf-8")
        _check(p)
        if isinstance(doc, dict):
            assert read_yaml(p) == doc  # a plain document round-trips unchanged


# -- every key of every section refuses every wrongly typed value -----------------------------------


def _accepts(tp: Any, value: Any) -> bool:
    """Whether YAML value ``value`` has type ``tp`` (written out here, apart from pydantic)."""
    if tp is Any:
        return True
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(a, value) for a in args)
    if origin is Literal:
        return any(type(value) is type(a) and value == a for a in args)
    if origin is list:
        return isinstance(value, list) and all(_accepts(args[0], v) for v in value)
    if origin is dict:
        return isinstance(value, dict)
    if isinstance(tp, type) and issubclass(tp, pydantic.BaseModel):
        return isinstance(value, dict)
    if tp is type(None):
        return value is None
    if tp is float:
        return type(value) in (int, float)
    return type(value) is tp


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, pydantic.BaseModel)


def _item(list_tp: Any) -> Any:
    """The item type of ``list[X]`` or ``list[X | None]``."""
    args = [a for a in typing.get_args(typing.get_args(list_tp)[0]) if a is not type(None)]
    return args[0] if len(args) == 1 else typing.get_args(list_tp)[0]


def _leaves() -> list[tuple[str, tuple[str, ...], Any, dict[str, Any]]]:
    """(section, path inside it, annotation, what the section needs besides) for every key."""
    out = []

    def visit(section: str, path: tuple[str, ...], model: Any, needs: dict[str, Any]) -> None:
        for name, fi in model.model_fields.items():
            if fi.annotation is Any:
                continue
            out.append((section, (*path, name), fi.annotation, needs))
            ann = fi.annotation
            if typing.get_origin(ann) in (typing.Union, types.UnionType):
                rest = [a for a in typing.get_args(ann) if a is not type(None)]
                ann = rest[0] if len(rest) == 1 else ann
            if _is_model(ann):
                visit(section, (*path, name), ann, needs)
            elif typing.get_origin(ann) is list and _is_model(_item(ann)):
                # a list of mappings: the keys of its first item, path part "[0]"
                visit(section, (*path, name, "[0]"), _item(ann), needs)

    for section, model in section_models().items():
        for m in typing.get_args(model) or (model,):
            needs = {}
            for tag in {"drive": ("driver",), "state_filter": ("kind",)}.get(section, ()):
                if tag in m.model_fields:
                    needs[tag] = typing.get_args(m.model_fields[tag].annotation)[0]
            visit(section, (), m, needs)
    return out


LEAVES = _leaves()
_BASE = read_yaml(CONFIG_DIR / "demo.yaml")
_values = (
    st.text(max_size=6)
    | st.booleans()
    | st.integers(-3, 3)
    | st.floats(allow_nan=False, width=32)
    | st.none()
    | st.lists(st.integers(0, 3) | st.text(max_size=2), max_size=2)
    | st.dictionaries(st.text(max_size=2), st.integers(), max_size=1)
)


def _dotted(section: str, path: tuple[str, ...]) -> str:
    """``sim.patient.spasms[0].at_s``: list indices join without a dot, as the errors name them."""
    key = section
    for part in path:
        key += part if part.startswith("[") else f".{part}"
    return key


def test_every_section_has_typed_keys() -> None:
    sections = {leaf[0] for leaf in LEAVES}
    assert sections == set(section_models())
    keys = {_dotted(s, p) for s, p, _, _ in LEAVES}
    for key in (
        "rtob.g_rec_rad_s",
        "sim.robot.j_kgm2",
        "drive.gear_ratio",
        "loop.realtime.cpus",
        "estimators.params.rls.lam",
        "state_filter.g_vel_rad_s",
        "safety.max_velocity_rad_s",
        "sim.patient.j_h_kgm2",
        "sim.patient.strength",
        "sim.patient.intent.period_s",
        "sim.patient.spasms",
        "sim.patient.spasms[0].at_s",
    ):
        assert key in keys
    # an internal field (set by its owner's from_mapping, hil.config.typed.YAML_IN) is no key
    assert not any(k == "sim.patient_model" or k.startswith("sim.patient_model.") for k in keys)
    assert len(keys) > 200


def test_an_internal_field_in_a_file_is_an_unknown_key() -> None:
    doc = copy.deepcopy(_BASE)
    doc.setdefault("sim", {})["patient_model"] = {"strength": 0.5}
    with pytest.raises(ConfigError, match="unknown key") as err:
        compose_service_config(doc, source="typed.yaml")
    assert err.value.key == "sim.patient_model"
    # the same keys where they belong are taken, as the patient model's
    doc = copy.deepcopy(_BASE)
    doc.setdefault("sim", {})["patient"] = {"strength": 0.5, "spasms": [{"at_s": 1.0, "torque_nm": -2.0}]}
    cfg = compose_service_config(doc, source="typed.yaml")
    assert cfg.sim is not None
    assert cfg.sim.patient_model.strength == 0.5 and cfg.sim.patient_model.spasms[0].torque_nm == -2.0


@pytest.mark.parametrize("leaf", LEAVES, ids=[_dotted(s, p) for s, p, _, _ in LEAVES])
@settings(max_examples=8, deadline=None)
@given(data=st.data())
def test_a_wrongly_typed_value_is_refused_with_its_key(leaf: Any, data: Any) -> None:
    section, path, tp, needs = leaf
    value = data.draw(_values.filter(lambda v: not _accepts(tp, v)), label="value")
    doc = copy.deepcopy(_BASE)
    sec = doc.setdefault(section, {})
    if section == "state_filter" and sec.get("kind", "pseudo_diff") != needs.get("kind"):
        sec = doc[section] = {"kind": needs["kind"]}
    for i, part in enumerate(path[:-1]):
        if part == "[0]":
            continue  # entered below, with the list that holds it
        if path[i + 1] == "[0]":  # a list of mappings: the wrong value goes in its first item
            items = sec.get(part)
            if not (isinstance(items, list) and items and isinstance(items[0], dict)):
                sec[part] = [{}]
            sec = sec[part][0]
        else:
            if not isinstance(sec.get(part), dict):
                sec[part] = {}
            sec = sec[part]
    sec[path[-1]] = value
    key = _dotted(section, path)
    with pytest.raises(ConfigError) as err:
        compose_service_config(doc, source="typed.yaml")
    assert err.value.source == "typed.yaml"
    assert err.value.key is not None
    assert err.value.key == key or err.value.key.startswith(key + "["), str(err.value)
