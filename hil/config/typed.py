"""The typed view of a service config file: one strict pydantic model per section.

Each section's owner keeps its frozen, validated dataclass with ``from_mapping`` (ranges,
cross-field rules). This module derives, from the same dataclass's annotations, a pydantic v2
model in strict mode with unknown keys forbidden, and the loader checks every section against it
*before* handing the section to ``from_mapping``. So a field anyone adds to a dataclass is typed
the moment it exists, and a wrongly typed value (``g_rec_rad_s: "200"``, ``autostart: 1``) is
refused with the file, the dotted key and the expected type, instead of reaching the service as a
string.

The mapping from a Python annotation to what YAML may give for it:

* ``float``: a number; an integer is accepted (``200`` for ``200.0``), ``true``/``false`` are not.
* ``int``: an integer (not a float, not a boolean). ``bool``: ``true``/``false`` only.
* ``str``: a string. ``tuple[X, ...]``: a list of X. ``Mapping[str, X]``: a mapping.
* An :class:`enum.Enum`: one of its values. A nested dataclass: its own model (or null).

``state_filter`` and ``estimators.params`` take the constructor parameters of the filter kind and
the estimators named; their models come from those constructors' annotations. ``drive`` takes
``driver`` plus the backend's own config dataclass.

The same models give the JSON Schema for editors (:func:`service_schema`) and the generated
config reference (:func:`config_reference_markdown`, written to ``docs/config-reference.md`` by
``tools/config_reference.py``).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import inspect
import json
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Final, Literal

import pydantic
from pydantic import ConfigDict, Field

from hil.errors import ConfigError

_STRICT = ConfigDict(strict=True, extra="forbid", arbitrary_types_allowed=False)


# ------------------------------------------------------------------------------------------------
# Docstrings: the field descriptions come from each dataclass's "Attributes:" section.
# ------------------------------------------------------------------------------------------------


def attribute_docs(obj: Any) -> dict[str, str]:
    """``{name: description}`` from the Google-style ``Attributes:`` (or ``Args:``) section of
    ``obj``'s docstring; continuation lines are joined."""
    doc = inspect.getdoc(obj) or ""
    out: dict[str, str] = {}
    lines = doc.splitlines()
    in_block = False
    current: str | None = None
    base_indent = 0
    for line in lines:
        stripped = line.strip()
        if stripped in ("Attributes:", "Args:"):
            in_block, current = True, None
            continue
        if not in_block:
            continue
        if not stripped:
            current = None
            continue
        indent = len(line) - len(line.lstrip())
        if indent == 0:  # the next section ("Raises:", prose)
            in_block, current = False, None
            continue
        m = re.match(r"^(\*{0,2}\w+)(?: \([^)]*\))?: ?(.*)$", stripped)
        if m and (current is None or indent <= base_indent):
            current, base_indent = m.group(1), indent
            out[current] = m.group(2)
        elif current is not None:
            out[current] = f"{out[current]} {stripped}".strip()
    return out


# ------------------------------------------------------------------------------------------------
# Annotation -> the type YAML must give
# ------------------------------------------------------------------------------------------------


def _is_none(tp: Any) -> bool:
    return tp is type(None) or tp is None


def yaml_type(tp: Any, where: str) -> Any:
    """The pydantic (strict) type a YAML value must have for a field annotated ``tp``."""
    if tp is Any:
        return Any
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        members = tuple(yaml_type(a, where) for a in args)
        return functools.reduce(lambda a, b: a | b, members) if len(members) > 1 else members[0]
    if origin is Literal:
        return tp
    if origin in (tuple, Sequence, list, set, frozenset) or tp in (tuple, list, set, frozenset):
        item = args[0] if args else Any
        return list[yaml_type(item, where)]  # type: ignore[misc]
    if origin in (Mapping, dict) or tp in (dict, Mapping):
        val = args[1] if len(args) == 2 else Any
        return dict[str, yaml_type(val, where)]  # type: ignore[misc]
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return Literal[tuple(m.value for m in tp)]
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return dataclass_model(tp, f"{where}")
    if _is_none(tp):
        return type(None)
    if tp in (bool, int, float, str):
        return tp
    # a type YAML has no form for (a Path, a callable, ...): the owner's own validation decides
    return Any


def _json_default(value: Any) -> tuple[bool, Any]:
    """``(ok, value)``: the default as JSON, or ``ok=False`` when it has no JSON form."""
    if isinstance(value, enum.Enum):
        value = value.value
    if isinstance(value, tuple):
        value = list(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return False, None
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError):
        return False, None
    return True, value


def _field_spec(
    tp: Any, default: Any, required: bool, description: str | None, where: str, ytype: Any = None
) -> Any:
    ytype = yaml_type(tp, where) if ytype is None else ytype
    nested = isinstance(ytype, type) and issubclass(ytype, pydantic.BaseModel)
    if nested:
        ytype = ytype | None  # an empty section may be written as null
    if required:
        return (ytype, Field(description=description))
    ok, jdefault = _json_default(default)
    if ok:
        return (ytype, Field(default=jdefault, description=description, validate_default=False))
    return (ytype, Field(default=None, description=description, validate_default=False))


def _model_name(where: str) -> str:
    return "".join(p.capitalize() for p in re.split(r"[._]", where) if p) or "Root"


NOT_YAML: Final = "yaml"
"""Field metadata key: ``field(metadata={"yaml": False})`` marks a config dataclass field that
is set by its owner's ``from_mapping``, never written in a file: it is no key of the typed model,
the schema or the reference (so a file that writes it gets "unknown key")."""

YAML_IN: Final = "yaml_in"
"""Field metadata key: ``field(metadata={"yaml_in": "patient"})`` marks a field whose keys are
written inside the sibling key ``patient`` (a nested dataclass) rather than under its own name:
the field is no key itself, and its dataclass's fields are merged into the sibling's model.
``SimDriveConfig.patient_model`` is built from the keys of ``sim.patient`` this way."""


def yaml_fields(cls: type) -> list[dataclasses.Field[Any]]:
    """The fields of config dataclass ``cls`` that are keys of its YAML mapping, in order."""
    return [
        f
        for f in dataclasses.fields(cls)
        if f.init and f.metadata.get(NOT_YAML, True) is not False and YAML_IN not in f.metadata
    ]


def _merged_into(cls: type, hints: Mapping[str, Any]) -> dict[str, tuple[type, ...]]:
    """``{sibling: (dataclass, ...)}`` of the fields of ``cls`` marked :data:`YAML_IN`."""
    out: dict[str, tuple[type, ...]] = {}
    for f in dataclasses.fields(cls):
        target = f.metadata.get(YAML_IN)
        if target is None:
            continue
        tp = hints[f.name]
        siblings = {g.name for g in dataclasses.fields(cls)}
        if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)) or target not in siblings:
            raise TypeError(f"{cls.__name__}.{f.name}: yaml_in needs a dataclass field and a sibling field")
        out[target] = (*out.get(target, ()), tp)
    return out


@functools.cache
def dataclass_model(cls: type, where: str, also: tuple[type, ...] = ()) -> type[pydantic.BaseModel]:
    """A strict pydantic model of the YAML form of the config dataclass ``cls`` at key ``where``.

    ``also``: further dataclasses whose YAML keys are written in the same mapping (their fields
    follow ``cls``'s; see :data:`YAML_IN`).
    """
    spec: dict[str, Any] = {}
    for c in (cls, *also):
        hints = typing.get_type_hints(c)
        docs = attribute_docs(c)
        merged = _merged_into(c, hints)
        for f in yaml_fields(c):
            if f.name in spec:
                raise TypeError(f"{where}.{f.name}: a key of two merged dataclasses")
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = None
            key = f"{where}.{f.name}"
            ytype = None
            if f.name in merged:
                tp = _strip_none(hints[f.name])
                ytype = dataclass_model(tp, key, merged[f.name])
            spec[f.name] = _field_spec(hints[f.name], default, required, docs.get(f.name), key, ytype)
    doc = (inspect.getdoc(cls) or "").split("\n\n")[0]
    return pydantic.create_model(
        _model_name(where), __config__=ConfigDict(**_STRICT, title=where), __doc__=doc, **spec
    )


@functools.cache
def callable_model(fn: Any, where: str, skip: tuple[str, ...] = ()) -> type[pydantic.BaseModel]:
    """A strict model of the keyword parameters of ``fn`` (a class: its ``__init__``), less ``skip``."""
    target = typing.cast(Any, fn).__init__ if isinstance(fn, type) else fn
    hints = typing.get_type_hints(target)
    docs = attribute_docs(fn)
    spec: dict[str, Any] = {}
    for name, p in inspect.signature(target).parameters.items():
        if name == "self" or name in skip or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        required = p.default is inspect.Parameter.empty
        spec[name] = _field_spec(hints.get(name, Any), p.default, required, docs.get(name), f"{where}.{name}")
    return pydantic.create_model(_model_name(where), __config__=ConfigDict(**_STRICT, title=where), **spec)


# ------------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------------


@functools.cache
def _state_filter_models() -> dict[str, type[pydantic.BaseModel]]:
    from hil.core import statefilter

    out = {}
    for kind, (ctor, allowed) in statefilter._PARAMS.items():  # noqa: SLF001 - the filter registry
        skip = tuple(n for n in inspect.signature(ctor).parameters if n not in allowed and n != "self")
        params = callable_model(ctor, f"state_filter.{kind}", skip)
        spec: dict[str, Any] = {  # no kind means pseudo_diff (StateFilterConfig's default)
            "kind": (Literal[kind], Field(default=kind) if kind == "pseudo_diff" else Field())
        }
        spec.update({name: (fi.annotation, fi) for name, fi in params.model_fields.items()})
        out[kind] = pydantic.create_model(
            _model_name(f"state_filter_{kind}"),
            __config__=ConfigDict(**_STRICT, title=f"state_filter (kind {kind})"),
            **spec,
        )
    return out


def _estimator_params_model() -> type[pydantic.BaseModel]:
    from hil.core.estimators import ESTIMATORS

    spec: dict[str, Any] = {}
    for name, cls in ESTIMATORS.items():
        m = callable_model(cls, f"estimators.params.{name}", ("dt_s", "g_rec_rad_s"))
        spec[name] = (m | None, Field(default=None, description=f"Parameters of the {name} estimator."))
    return pydantic.create_model(
        "EstimatorsParams", __config__=ConfigDict(**_STRICT, title="estimators.params"), **spec
    )


def _estimators_model() -> type[pydantic.BaseModel]:
    from hil.config.loader import EstimatorsConfig

    base = dataclass_model(EstimatorsConfig, "estimators")
    fields = dict(base.model_fields)
    params = fields.pop("params")
    spec: dict[str, Any] = {k: (fi.annotation, fi) for k, fi in fields.items()}
    spec["params"] = (
        _estimator_params_model() | None,
        Field(default=None, description=params.description),
    )
    return pydantic.create_model(
        "Estimators", __config__=ConfigDict(**_STRICT, title="estimators"), __doc__=base.__doc__, **spec
    )


def _drive_backends() -> dict[str, type]:
    """Backend name -> its config dataclass (the same lookup :class:`DriveSection` makes)."""
    from drivers import BACKENDS
    from drivers.cia402.config import Cia402Config

    known = {"cia402": Cia402Config}
    return {name: known[name] for name in BACKENDS if name in known}


@functools.cache
def _drive_models() -> dict[str, type[pydantic.BaseModel]]:
    out = {}
    for name, cls in _drive_backends().items():
        base = dataclass_model(cls, f"drive.{name}")
        spec: dict[str, Any] = {"driver": (Literal[name], Field(description="Backend (drivers.BACKENDS)."))}
        spec.update({k: (fi.annotation, fi) for k, fi in base.model_fields.items()})
        out[name] = pydantic.create_model(
            _model_name(f"drive_{name}"),
            __config__=ConfigDict(**_STRICT, title=f"drive (driver {name})"),
            __doc__=base.__doc__,
            **spec,
        )
    return out


def _union(models: Any) -> Any:
    return functools.reduce(lambda a, b: a | b, models)


@functools.cache
def section_models() -> dict[str, Any]:
    """``{section: model}`` for every section of a service config (a union for ``drive`` and
    ``state_filter``, whose keys depend on ``driver``/``kind``)."""
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from hil.config import loader
    from hil.config.loop import LoopConfig
    from hil.config.safety_limits import SafetyLimits
    from hil.core.controller import ControllerConfig
    from hil.core.feedforward import FeedForwardConfig
    from hil.core.params import RobotParams

    sf = _state_filter_models()
    models: dict[str, Any] = {
        "bus": dataclass_model(BusConfig, "bus"),
        "drive": _union(_drive_models().values()),
        "robot": dataclass_model(RobotParams, "robot"),
        "loop": dataclass_model(LoopConfig, "loop"),
        "state_filter": _union(sf.values()),
        "controller": dataclass_model(ControllerConfig, "controller"),
        "rtob": dataclass_model(loader.RtobConfig, "rtob"),
        "estimators": _estimators_model(),
        "exercise": dataclass_model(loader.ExerciseConfig, "exercise"),
        "feedforward": dataclass_model(FeedForwardConfig, "feedforward"),
        "safety": dataclass_model(SafetyLimits, "safety"),
        "telemetry": dataclass_model(loader.TelemetryConfig, "telemetry"),
        "control": dataclass_model(loader.ControlConfig, "control"),
        "service": dataclass_model(loader.ServiceOptions, "service"),
        "sim": dataclass_model(SimDriveConfig, "sim"),
    }
    missing = set(loader.SERVICE_SECTIONS) ^ set(models)
    if missing:  # pragma: no cover - a section added to the loader without a model
        raise RuntimeError(f"sections without a typed model: {sorted(missing)}")
    return models


def _model_for(name: str, data: Mapping[str, Any]) -> type[pydantic.BaseModel] | None:
    """The one model that applies to ``data`` in section ``name`` (None: the owner reports it)."""
    if name == "drive":
        backend = data.get("driver")
        # missing/unknown driver: None, and DriveSection names the allowed ones
        return _drive_models().get(backend) if isinstance(backend, str) else None
    if name == "state_filter":
        kind = data.get("kind", "pseudo_diff")
        sf = _state_filter_models()
        return sf.get(kind) if isinstance(kind, str) else None
    model = section_models().get(name)
    return model if isinstance(model, type) else None


# ------------------------------------------------------------------------------------------------
# Checking
# ------------------------------------------------------------------------------------------------

_TYPE_WORDS = {
    bool: "true or false",
    int: "an integer",
    float: "a number",
    str: "a string",
    type(None): "null",
}


def describe(tp: Any) -> str:
    """What a value of YAML type ``tp`` looks like, in words (for the error's ``allowed``)."""
    if tp is Any:
        return "any value"
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(describe(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(json.dumps(a) for a in args)
    if origin is list:
        return f"a list (each item {describe(args[0])})" if args and args[0] is not Any else "a list"
    if origin is dict:
        return "a mapping"
    if isinstance(tp, type) and issubclass(tp, pydantic.BaseModel):
        return "a mapping"
    return _TYPE_WORDS.get(tp, getattr(tp, "__name__", repr(tp)))


def _walk(model: Any, loc: tuple[Any, ...]) -> tuple[list[str], Any, type[pydantic.BaseModel] | None]:
    """Follow a pydantic error location through the models: the dotted key parts it names, the
    annotation there, and the model that owns the last key."""
    parts: list[str] = []
    tp: Any = model
    owner: type[pydantic.BaseModel] | None = None
    for item in loc:
        base = _strip_none(tp)
        if isinstance(base, type) and issubclass(base, pydantic.BaseModel) and item in base.model_fields:
            owner = base
            parts.append(str(item))
            tp = base.model_fields[str(item)].annotation
        elif typing.get_origin(base) is list and isinstance(item, int):
            parts.append(f"[{item}]")
            tp = typing.get_args(base)[0] if typing.get_args(base) else Any
        elif typing.get_origin(base) is dict and isinstance(item, str):
            parts.append(item)
            tp = typing.get_args(base)[1] if len(typing.get_args(base)) == 2 else Any
        else:
            break  # a union member's tag or an unknown key: stop here
    return parts, tp, owner


def _strip_none(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return tp


def _join(section: str, parts: list[str]) -> str:
    key = section
    for p in parts:
        key += p if p.startswith("[") else f".{p}"
    return key


def _value_at(data: Any, loc: tuple[Any, ...]) -> Any:
    for item in loc:
        try:
            data = data[item]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def _to_config_error(
    name: str, model: Any, data: Mapping[str, Any], err: pydantic.ValidationError, source: str | None
) -> ConfigError:
    errors = err.errors(include_url=False)
    extra = [e for e in errors if e["type"] == "extra_forbidden"]
    first = extra[0] if extra else errors[0]
    loc = tuple(first["loc"])
    parts, tp, owner = _walk(model, loc)
    if first["type"] == "extra_forbidden":
        bad = loc[len(parts)] if len(parts) < len(loc) else loc[-1]
        key = _join(name, [*parts, str(bad)])
        here = _strip_none(tp) if parts else model
        allowed_names = (
            sorted(here.model_fields)
            if isinstance(here, type) and issubclass(here, pydantic.BaseModel)
            else []
        )
        return ConfigError("unknown key", key=key, allowed=", ".join(allowed_names) or None, source=source)
    key = _join(name, parts)
    if first["type"] == "missing":
        return ConfigError("missing key", key=key, allowed=describe(tp), source=source)
    value = _value_at(data, tuple(loc[: len(parts)]))
    if isinstance(value, (Mapping, list)) and first["type"] not in ("dict_type", "list_type", "model_type"):
        value = first.get("input")
    return ConfigError(
        f"wrong type: got {value!r} ({type(value).__name__})",
        key=key,
        allowed=describe(tp),
        source=source,
    )


def check_section(name: str, data: Mapping[str, Any], *, source: str | None = None) -> None:
    """Check the types of section ``name`` of a service config; nothing is built.

    Raises:
        ConfigError: A value has the wrong type, or a key is unknown; names ``source``, the
            dotted key and the expected type.
    """
    if not data:
        return  # nothing to type (defaults); an empty required section is its owner's error
    for section, tag in (("drive", "driver"), ("state_filter", "kind")):
        if name == section and tag in data and not isinstance(data[tag], str):
            value = data[tag]
            raise ConfigError(
                f"wrong type: got {value!r} ({type(value).__name__})",
                key=f"{section}.{tag}",
                allowed="a string",
                source=source,
            )
    model = _model_for(name, data)
    if model is None:
        return
    try:
        model.model_validate(dict(data), strict=True)
    except pydantic.ValidationError as err:
        raise _to_config_error(name, model, data, err, source) from None


# ------------------------------------------------------------------------------------------------
# JSON Schema and the reference
# ------------------------------------------------------------------------------------------------


def service_model() -> type[pydantic.BaseModel]:
    """One model of a whole service config file (for the schema; the loader checks per section)."""
    spec: dict[str, Any] = {
        name: (m | None, Field(default=None, description=_section_doc(m)))
        for name, m in section_models().items()
    }
    spec["drive"] = (section_models()["drive"], Field(description=_section_doc(section_models()["drive"])))
    return pydantic.create_model(
        "ServiceConfigFile", __config__=ConfigDict(**_STRICT, title="rehab-hil service config"), **spec
    )


def _section_doc(model: Any) -> str:
    members = typing.get_args(model) or (model,)
    return (members[0].__doc__ or "").strip().replace("\n", " ")


def service_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a service config file, for editors (YAML language
    servers read it from a ``# yaml-language-server: $schema=...`` comment)."""
    schema = service_model().model_json_schema(mode="validation")
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def iter_keys() -> list[tuple[str, str, Any, str]]:
    """Every documented key: ``(dotted key, expected type, default or None, description)``."""
    out: list[tuple[str, str, Any, str]] = []

    def visit(prefix: str, model: type[pydantic.BaseModel]) -> None:
        for fname, fi in model.model_fields.items():
            key = f"{prefix}.{fname}"
            inner = _strip_none(fi.annotation)
            nested = isinstance(inner, type) and issubclass(inner, pydantic.BaseModel)
            default = None if fi.is_required() else fi.default
            if key not in seen:
                seen.add(key)
                out.append((key, describe(fi.annotation), default, fi.description or ""))
            if nested:
                visit(key, inner)
            item = _strip_none(typing.get_args(inner)[0]) if typing.get_origin(inner) is list else None
            if isinstance(item, type) and issubclass(item, pydantic.BaseModel):
                visit(f"{key}[]", item)  # the keys of each item of a list of mappings

    seen: set[str] = set()
    for name, model in section_models().items():
        for m in typing.get_args(model) or (model,):
            visit(name, m)
    return out


def config_reference_markdown() -> str:
    """The config reference (``docs/config-reference.md``), generated from the models."""
    lines = [
        "# Config reference",
        "",
        "<!-- Generated by tools/config_reference.py from hil/config/typed.py; do not edit. -->",
        "",
        "Every key of a service config file (`config/*.yaml`), its type, its default and what it does.",
        "Types are strict: a number where a number is expected (an integer is accepted for a float),",
        "`true`/`false` for a switch (YAML 1.2: `yes`, `no`, `on`, `off` are strings), and an unknown",
        "key is an error naming the file and the key. Ranges are checked by each section's owner after",
        "the types. `key[].item` is a key of each mapping in the list `key`. The JSON Schema for",
        "editors: `hil config schema` (or `python -m hil.config.schema_cli`).",
        "",
    ]
    section = None
    for key, typ, default, desc in iter_keys():
        top = key.split(".")[0]
        if top != section:
            section = top
            lines += [
                "",
                f"## `{top}`",
                "",
                "| key | type | default | description |",
                "| --- | --- | --- | --- |",
            ]
        d = "" if default is None else f"`{json.dumps(default)}`"
        text = desc.replace("|", "\\|")
        lines.append(f"| `{key}` | {typ.replace('|', chr(92) + '|')} | {d} | {text} |")
    lines.append("")
    return "\n".join(lines)


__all__ = [
    "attribute_docs",
    "check_section",
    "config_reference_markdown",
    "dataclass_model",
    "describe",
    "iter_keys",
    "NOT_YAML",
    "YAML_IN",
    "yaml_fields",
    "section_models",
    "service_schema",
    "yaml_type",
]
