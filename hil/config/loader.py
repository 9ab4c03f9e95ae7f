"""The one module that reads ``config/*.yaml``.

Precedence, lowest first: dataclass defaults, then the YAML file, then command-line options.
Each section of a file is owned by the component it configures, which defines a frozen,
validated dataclass with a ``from_mapping(data, source=...)`` classmethod (see
:class:`hil.core.params.RobotParams`, :class:`drivers.base.BusConfig`). This module reads the file,
gives clear errors for a missing file, bad YAML or a wrong shape, and hands each section over.

Every error is a :class:`~hil.errors.ConfigError` that names the file, the key and, where there
is one, the allowed range, and it is raised before anything moves.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from hil.config.discovery import shipped_dir
from hil.errors import ConfigError

CONFIG_DIR = shipped_dir()
"""The shipped profiles (``config/`` in a checkout, ``hil/profiles`` in the installed package)."""


MAX_CONFIG_BYTES = 1 << 20
"""Largest config file read (bytes): a profile is ~11 KiB; anything near this is not a config."""

MAX_YAML_DEPTH = 32
"""Deepest nesting of mappings/sequences accepted in a config file (a profile nests 3 deep)."""


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that is total and bounded on any input.

    * Aliases (``*name``) are refused: a config never needs them, and they are how a few
      hundred bytes expand into gigabytes (the "billion laughs" alias bomb). Anchors alone are
      harmless and accepted.
    * Duplicate keys in one mapping are refused (plain YAML silently keeps the last).
    * Nesting deeper than :data:`MAX_YAML_DEPTH` is refused before the composer recurses
      (PyYAML's recursive composer would otherwise die with ``RecursionError``).
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:  # noqa: D102 - PyYAML hook
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, f"alias *{ev.anchor} is not allowed in a config file", ev.start_mark
            )
        if self.check_event(yaml.MappingStartEvent) or self.check_event(yaml.SequenceStartEvent):
            self._depth += 1
            if self._depth > MAX_YAML_DEPTH:
                ev = self.peek_event()
                raise yaml.composer.ComposerError(
                    None, None, f"nesting deeper than {MAX_YAML_DEPTH} levels", ev.start_mark
                )
            try:
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:  # noqa: D102 - PyYAML hook
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    raise yaml.constructor.ConstructorError(
                        None, None, "merge keys (<<) are not allowed in a config file", key_node.start_mark
                    )
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.get(key)
                except TypeError:
                    continue  # unhashable: the base class reports it with its mark
                if first is not None:
                    raise yaml.constructor.ConstructorError(
                        None,
                        None,
                        f"duplicate key {key!r} (first at line {first.line + 1})",
                        key_node.start_mark,
                    )
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


# YAML 1.2 core schema for plain scalars (PyYAML implements YAML 1.1): ``yes``/``no``/``on``/
# ``off`` are strings, not booleans; ``1e3`` is a float, not a string; ``0660`` is the decimal 660
# (octal is ``0o660``); ``1_000`` and ``2024-01-01`` are strings. A config's meaning must not
# depend on which YAML version the reader happens to implement.
_CORE = "tag:yaml.org,2002:"
_CORE_BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_CORE_NULL = re.compile(r"^(?:~|null|Null|NULL|)$")
_CORE_INT = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_CORE_FLOAT = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)
_StrictLoader.yaml_implicit_resolvers = {
    first: [
        (tag, rx)
        for tag, rx in resolvers
        if tag not in {_CORE + t for t in ("bool", "int", "float", "null", "timestamp")}
    ]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_StrictLoader.add_implicit_resolver(_CORE + "bool", _CORE_BOOL, list("tTfF"))
_StrictLoader.add_implicit_resolver(_CORE + "null", _CORE_NULL, ["~", "n", "N", ""])
_StrictLoader.add_implicit_resolver(_CORE + "int", _CORE_INT, list("-+0123456789"))
_StrictLoader.add_implicit_resolver(_CORE + "float", _CORE_FLOAT, list("-+0123456789."))


def _core_scalar(loader: _StrictLoader, node: Any, pattern: re.Pattern[str], kind: str) -> str:
    value = str(loader.construct_scalar(node))
    if not pattern.match(value):
        raise yaml.constructor.ConstructorError(
            None, None, f"{value!r} is not a YAML 1.2 {kind}", node.start_mark
        )
    return value


def _construct_bool(loader: _StrictLoader, node: Any) -> bool:
    return _core_scalar(loader, node, _CORE_BOOL, "boolean").lower() == "true"


def _construct_int(loader: _StrictLoader, node: Any) -> int:
    value = _core_scalar(loader, node, _CORE_INT, "integer")
    if value.startswith("0o"):
        return int(value[2:], 8)
    if value.startswith("0x"):
        return int(value[2:], 16)
    return int(value, 10)


def _construct_float(loader: _StrictLoader, node: Any) -> float:
    value = _core_scalar(loader, node, _CORE_FLOAT, "float").lower()
    if value.endswith(".inf"):
        return -_INF if value.startswith("-") else _INF
    if value == ".nan":
        return _NAN
    return float(value)


_INF = float("inf")
_NAN = float("nan")
_StrictLoader.add_constructor(_CORE + "bool", _construct_bool)
_StrictLoader.add_constructor(_CORE + "int", _construct_int)
_StrictLoader.add_constructor(_CORE + "float", _construct_float)
_StrictLoader.add_constructor(_CORE + "timestamp", yaml.SafeLoader.yaml_constructors[_CORE + "str"])

STRICT_RESOLVERS = _StrictLoader.yaml_implicit_resolvers
"""The implicit resolvers of the strict loader (YAML 1.2 core): a dumper that uses them quotes
exactly the strings the loader would otherwise read as something else."""


def parse_yaml_text(text: str, *, source: str | None = None) -> Any:
    """Parse one YAML document with the strict loader (see :class:`_StrictLoader`).

    Total: any input gives a value or a :class:`ConfigError`, bounded in time and memory by
    the input's length (no aliases, bounded depth).

    Raises:
        ConfigError: Invalid YAML, an alias, a merge key, a duplicate key, too deep, or a
            scalar Python refuses (e.g. an integer of more than 4300 digits); the message gives
            the line and column where PyYAML knows them.
    """
    loader: _StrictLoader | None = None
    try:
        loader = _StrictLoader(text)  # the reader already refuses control characters here
        return loader.get_single_data()
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"invalid YAML{where}: {problem}", source=source) from None
    except RecursionError:
        raise ConfigError(
            f"invalid YAML: nested too deeply (allowed: <= {MAX_YAML_DEPTH} levels)", source=source
        ) from None
    except (ValueError, OverflowError, TypeError, ArithmeticError) as err:
        # scalars Python itself refuses: int('9' * 5000), a timestamp out of range, ...
        raise ConfigError(
            f"invalid YAML value: {type(err).__name__}: {str(err)[:200]}", source=source
        ) from None
    finally:
        if loader is not None:
            loader.dispose()


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file into a dict.

    Args:
        path: File to read.

    Returns:
        The top-level mapping (an empty file gives ``{}``).

    Raises:
        ConfigError: The file is missing or unreadable, larger than :data:`MAX_CONFIG_BYTES`,
            not UTF-8, not valid YAML (the error gives the line and column), uses aliases or
            merge keys, repeats a key, nests deeper than :data:`MAX_YAML_DEPTH`, or its top
            level is not a mapping.
    """
    p = Path(path)
    source = str(p)
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError("config file not found", source=source) from None
    except IsADirectoryError:
        raise ConfigError("config path is a directory, not a file", source=source) from None
    except OSError as err:
        raise ConfigError(f"cannot read config file: {err.strerror or err}", source=source) from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file too large (allowed: <= {MAX_CONFIG_BYTES} bytes)", source=source)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise ConfigError(
            f"not UTF-8: byte 0x{raw[err.start]:02X} at offset {err.start} (line {line})", source=source
        ) from None
    data = parse_yaml_text(text, source=source)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"top level must be a mapping, got {type(data).__name__}", source=source)
    return data


def section(
    doc: Mapping[str, Any], name: str, *, source: str | None = None, required: bool = False
) -> dict[str, Any]:
    """Return section ``name`` of a config document as a dict (``{}`` if absent and optional).

    Raises:
        ConfigError: The section is required and missing, or it is not a mapping.
    """
    if name not in doc or doc[name] is None:
        if required:
            raise ConfigError("required section is missing", key=name, source=source)
        return {}
    value = doc[name]
    if not isinstance(value, Mapping):
        raise ConfigError(f"must be a mapping, got {type(value).__name__}", key=name, source=source)
    return dict(value)


def check_sections(doc: Mapping[str, Any], allowed: tuple[str, ...], *, source: str | None = None) -> None:
    """Reject unknown top-level sections (a typo must not silently fall back to a default).

    Raises:
        ConfigError: A top-level key is not in ``allowed``.
    """
    unknown = sorted(str(k) for k in set(doc) - set(allowed))  # keys may be any YAML scalar (None, 1, ...)
    if unknown:
        raise ConfigError(f"unknown section(s) {unknown}", allowed=", ".join(allowed), source=source)


# ================================================================================================
# The service's configuration: every section composed from its owner's validated dataclass.
# ================================================================================================
#
# Sections and their owners (each ``from_mapping`` rejects unknown keys and names file + key):
#
#   bus           drivers.base.BusConfig                  which CAN bus
#   drive         drivers.<backend> from_config           ``driver:`` + the backend's keys
#   robot         hil.core.params.RobotParams                  NOMINAL robot (commissioning)
#   loop          hil.config.loop.LoopConfig                      period, realtime/lockstep, OS set-up
#   state_filter  hil.core.statefilter.StateFilterConfig       theta/dtheta/ddtheta from the encoder
#   controller    hil.core.controller.ControllerConfig         PID gains
#   rtob          RtobConfig (below)                      observer cut-off, friction, gravity
#   estimators    EstimatorsConfig (below)                which estimators, W(0), parameters
#   exercise      ExerciseConfig (below)                  the passive ROM exercise
#   feedforward   hil.core.feedforward.FeedForwardConfig       trust gate, ramp, support level
#   safety        hil.config.safety_limits.SafetyLimits           limits and watchdogs
#   telemetry     TelemetryConfig (below)                 data dir, session file, ring
#   control       ControlConfig (below)                   control socket
#   service       ServiceOptions (below)                  session/patient, lockstep timeout
#   sim           drivers.sim.config.SimDriveConfig       only for ``hil sim-drive``/``hil demo``;
#                                                         validated here, unused by the service

import math as _math  # noqa: E402
import os as _os  # noqa: E402
from dataclasses import asdict as _asdict  # noqa: E402
from dataclasses import dataclass as _dataclass  # noqa: E402
from dataclasses import field as _field  # noqa: E402

from hil.core import validate as _v  # noqa: E402
from hil.core.interaction import DEFAULT_INTERACTION_LIMIT_NM, InteractionParams  # noqa: E402

SERVICE_SECTIONS: tuple[str, ...] = (
    "bus",
    "drive",
    "robot",
    "loop",
    "state_filter",
    "controller",
    "rtob",
    "estimators",
    "exercise",
    "feedforward",
    "safety",
    "telemetry",
    "control",
    "service",
    "sim",
)
"""Top-level sections a service config may have; anything else is an error."""


def _strict(cls: Any, data: Mapping[str, Any], key: str, source: str | None) -> Any:
    from hil.core.validate import dataclass_from_mapping

    return dataclass_from_mapping(cls, data, key, source)


def _bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"expected true or false, got {value!r}", key=key)
    return value


@_dataclass(frozen=True, slots=True)
class RtobConfig:
    """Section ``rtob:``: arguments of :class:`hil.core.rtob.Rtob` (the nominal robot comes from ``robot:``).

    Attributes:
        g_rec_rad_s: Observer cut-off g_rec (rad/s); Table II 200.
        friction_compensation: Subtract B dtheta + F_S sign(dtheta) inside the observer.
        gravity_removal: ``filtered`` (phase-consistent) or ``direct`` (literal eq 9).
        friction_velocity: ``midpoint`` or ``tick`` (see :class:`hil.core.rtob.Rtob`).
    """

    g_rec_rad_s: float = 200.0
    friction_compensation: bool = True
    gravity_removal: str = "filtered"
    friction_velocity: str = "midpoint"

    def __post_init__(self) -> None:
        _v.in_range("rtob.g_rec_rad_s", self.g_rec_rad_s, 1.0, 5000.0, unit="rad/s")
        _bool("rtob.friction_compensation", self.friction_compensation)
        from hil.core.rtob import GRAVITY_REMOVAL_MODES

        _v.one_of("rtob.gravity_removal", self.gravity_removal, GRAVITY_REMOVAL_MODES)
        _v.one_of("rtob.friction_velocity", self.friction_velocity, ("midpoint", "tick"))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> RtobConfig:
        """Build from the ``rtob:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "rtob", source)

    def build(self, nominal: Any, dt_s: float) -> Any:
        """A :class:`hil.core.rtob.Rtob` for the nominal robot at period ``dt_s``."""
        from hil.core.rtob import Rtob

        return Rtob(
            nominal,
            self.g_rec_rad_s,
            dt_s,
            self.friction_compensation,
            gravity_removal=self.gravity_removal,
            friction_velocity=self.friction_velocity,
        )


REGRESSORS = ("reference", "state_filter", "velocity_difference")


@_dataclass(frozen=True, slots=True)
class EstimatorsConfig:
    """Section ``estimators:``: which estimators run side by side, and from where.

    Attributes:
        run: Registry names (:data:`hil.core.estimators.ESTIMATORS`), at least one, no duplicates.
        j_h0_kgm2: Initial W(0)[0] (kg m^2) for a patient without history.
        g_h0_nm: Initial W(0)[1] (Nm) for a patient without history.
        params: Per-estimator constructor parameters, ``{name: {param: value}}``.
        warmup_s: After enabling, the estimators start this long later (RTOB and state filter
            settle first) (s).
        regressor: Source of the acceleration regressor x_1 (the paper leaves it open):
            ``velocity_difference`` (default): the backward difference of the velocity fed to
            the RTOB, measured, and the very signal the RTOB's implicit acceleration is made of
            (so regressor and target carry the same lag). ``state_filter``: the state filter's
            ddtheta, measured, lagging it by the filter's delay. A measured regressor's noise
            also enters y_k through the RTOB's -J_n ddtheta term, which biases least squares on
            it towards a smaller J_H (errors in variables: rls -80 %, kalman_pc -8 % on the
            simulated EPOS4); ``kalman_iv``, the feed-forward's estimator (``best``), is built to
            be consistent on it (the reference acceleration is its instrument) and stays so when
            the arm does not follow the reference (stalls, modes where the patient moves).
            ``reference``: the trajectory's ddtheta_ref, noise-free, valid only while the PID
            tracks the reference (the tracking-error gate bounds the difference); the paper's
            estimators need it.
        max_sample_jitter: A sample whose SYNC interval differs from the period by more than
            this fraction of it, or that follows a lost sample, is irregular: the RTOB's
            discrete model assumes exactly one period per sample (real time only).
        gap_holdoff_s: After an irregular sample the estimators pause this long (s), until the
            RTOB's low-pass (time constant 1/g_rec) has forgotten it.
        max_tracking_error_rad: With the ``reference`` regressor, samples where |theta_ref -
            theta| exceeds this are not used (and start a holdoff): the reference acceleration
            is the plant's only while the PID tracks (after a stall of the loop the arm drifts
            and the correction's acceleration is not in the reference).
    """

    run: tuple[str, ...] = ("rls", "adaline", "rls_pc", "kalman_pc", "kalman_iv")
    j_h0_kgm2: float = 0.065
    g_h0_nm: float = 3.5
    params: Mapping[str, Mapping[str, Any]] = _field(default_factory=dict)
    warmup_s: float = 0.2
    regressor: str = "velocity_difference"
    max_sample_jitter: float = 0.3
    gap_holdoff_s: float = 0.03
    max_tracking_error_rad: float = 0.01

    def __post_init__(self) -> None:
        from hil.core.estimators import ESTIMATORS

        _v.one_of("estimators.regressor", self.regressor, REGRESSORS)
        _v.in_range("estimators.max_sample_jitter", self.max_sample_jitter, 0.0, 1.0, lo_open=True)
        _v.in_range("estimators.gap_holdoff_s", self.gap_holdoff_s, 0.0, 10.0, unit="s")
        _v.in_range(
            "estimators.max_tracking_error_rad",
            self.max_tracking_error_rad,
            0.0,
            1.0,
            lo_open=True,
            unit="rad",
        )

        if isinstance(self.run, str) or not isinstance(self.run, (list, tuple)) or not self.run:
            raise ConfigError(
                "must be a non-empty list of estimator names",
                key="estimators.run",
                allowed=", ".join(sorted(ESTIMATORS)),
            )
        object.__setattr__(self, "run", tuple(self.run))
        for name in self.run:
            _v.one_of("estimators.run", name, tuple(sorted(ESTIMATORS)))
        if len(set(self.run)) != len(self.run):
            raise ConfigError(f"duplicate names in {list(self.run)}", key="estimators.run")
        _v.in_range("estimators.j_h0_kgm2", self.j_h0_kgm2, 0.0, 2.0, unit="kg m^2")
        _v.in_range("estimators.g_h0_nm", self.g_h0_nm, 0.0, 50.0, unit="Nm")
        _v.in_range("estimators.warmup_s", self.warmup_s, 0.0, 60.0, unit="s")
        if not isinstance(self.params, Mapping):
            raise ConfigError("must be a mapping {name: {param: value}}", key="estimators.params")
        for name, p in self.params.items():
            if name not in self.run:
                raise ConfigError(
                    f"parameters for {name!r}, which is not in run",
                    key=f"estimators.params.{name}",
                    allowed=", ".join(self.run),
                )
            if not isinstance(p, Mapping):
                raise ConfigError("must be a mapping", key=f"estimators.params.{name}")
        self.build(0.001, 200.0)  # validates every parameter

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> EstimatorsConfig:
        """Build from the ``estimators:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "estimators", source)

    def build(self, dt_s: float, g_rec_rad_s: float) -> list[Any]:
        """Construct and reset every estimator in :attr:`run` order."""
        from hil.core.estimators import make_estimator

        out = []
        for name in self.run:
            try:
                est = make_estimator(
                    name, dt_s=dt_s, g_rec_rad_s=g_rec_rad_s, **dict(self.params.get(name, {}))
                )
            except ConfigError as err:
                raise ConfigError(
                    err.message,
                    key=f"estimators.params.{name}" if err.key in (None, "estimator") else err.key,
                    allowed=err.allowed,
                ) from None
            est.reset(self.j_h0_kgm2, self.g_h0_nm)
            out.append(est)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return {
            "run": list(self.run),
            "j_h0_kgm2": self.j_h0_kgm2,
            "g_h0_nm": self.g_h0_nm,
            "params": {k: dict(p) for k, p in self.params.items()},
            "warmup_s": self.warmup_s,
            "regressor": self.regressor,
            "max_sample_jitter": self.max_sample_jitter,
            "gap_holdoff_s": self.gap_holdoff_s,
            "max_tracking_error_rad": self.max_tracking_error_rad,
        }


@_dataclass(frozen=True, slots=True)
class ExerciseConfig:
    """Section ``exercise:``: the passive range-of-motion exercise (:class:`hil.core.controller.PassiveRomTrajectory`).

    Attributes:
        amplitude_rad: Peak amplitude (rad).
        period_s: Period of one repetition (s).
        centre_rad: Centre angle (rad, 0 = forearm horizontal).
        ramp_s: Amplitude ramp-in/out (s); also the blend time from the hold angle to the
            trajectory at the start.
        repetitions: Repetitions per exercise.
        pause_ramp_s: Time to slow the exercise to a stop on pause/stop, and back on resume (s).
        autostart: Start the exercise by itself as soon as the drive answers (demo, tests).
        kind: ``passive`` (alias ``passive_rom``: the PID on the cosine), ``active``, ``assisted``,
            ``resistive`` (the patient in the loop, :mod:`hil.core.interaction`; docs/interaction.md)
            or ``identification``: a multi-sine within the same range, chosen for the information
            it gives the inertia estimate (:func:`hil.core.excitation.make_exercise`).
        assist_min, assist_max: ``assisted``: bounds of the adapted assistance (0..1 of the full
            impedance).
        resist_damping_nms_per_rad, resist_stiffness_nm_per_rad: ``resistive``: the viscous and
            spring resistance (0..20 Nm s/rad, 0..50 Nm/rad).
        interaction_limit_nm: The patient torque above which the robot yields (0.5..15 Nm).
    """

    amplitude_rad: float = 0.4
    period_s: float = 2.0
    centre_rad: float = 0.3
    ramp_s: float = 1.0
    repetitions: int = 10
    pause_ramp_s: float = 0.5
    autostart: bool = False
    kind: str = "passive"
    assist_min: float = 0.0
    assist_max: float = 1.0
    resist_damping_nms_per_rad: float = 1.0
    resist_stiffness_nm_per_rad: float = 0.0
    interaction_limit_nm: float = DEFAULT_INTERACTION_LIMIT_NM

    def __post_init__(self) -> None:
        _v.in_range("exercise.pause_ramp_s", self.pause_ramp_s, 0.01, 10.0, unit="s")
        _bool("exercise.autostart", self.autostart)
        self.trajectory()  # validates with the owner's ranges
        self.interaction()  # the same

    def interaction(self) -> InteractionParams:
        """The patient-in-the-loop settings of this section (:class:`hil.core.interaction.InteractionParams`)."""
        return InteractionParams(
            kind=self.kind,
            assist_min=self.assist_min,
            assist_max=self.assist_max,
            resist_damping_nms_per_rad=self.resist_damping_nms_per_rad,
            resist_stiffness_nm_per_rad=self.resist_stiffness_nm_per_rad,
            interaction_limit_nm=self.interaction_limit_nm,
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> ExerciseConfig:
        """Build from the ``exercise:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "exercise", source)

    def trajectory(self) -> Any:
        """A new trajectory of ``kind`` with these parameters (:func:`hil.core.excitation.make_exercise`)."""
        from hil.core.excitation import make_exercise

        return make_exercise(
            self.kind,
            amplitude_rad=self.amplitude_rad,
            period_s=self.period_s,
            centre_rad=self.centre_rad,
            repetitions=self.repetitions,
            ramp_s=self.ramp_s,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return _asdict(self)


def default_data_dir() -> Path:
    """``$REHAB_HIL_DATA_DIR`` (what ``hil ... --data-dir`` sets), else ``$XDG_DATA_HOME/rehab-hil``,
    else ``~/.local/share/rehab-hil``."""
    explicit = _os.environ.get("REHAB_HIL_DATA_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = _os.environ.get("XDG_DATA_HOME")
    if xdg:
        return Path(xdg) / "rehab-hil"
    return Path.home() / ".local" / "share" / "rehab-hil"


@_dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """Section ``telemetry:``: where data goes and how the session file is written.

    Attributes:
        data_dir: Root of sessions (``<data_dir>/sessions``) and patients (``<data_dir>/patients``);
            None = :func:`default_data_dir`. ``~`` is expanded.
        session_file: Explicit session file path (must not exist); None = a new time-stamped
            file under ``<data_dir>/sessions``.
        record: Write a session file at all.
        ring_capacity: Telemetry ring rows (>= 2); 8192 = 8 s of slack at 1 kHz.
        chunk_records: Write a chunk when this many records are pending.
        chunk_period_s: ... or at least this often (s). A crash loses at most one chunk.
        fsync: fsync each chunk (leave on).
        can_trace: Path of a raw CAN trace (.asc/.blf/.log), or None. ``hil run`` records it with
            python-can's ``can.logger`` in a process of its own, on the same bus, from before the
            drive is opened (its SDO set-up included) until after it is shut down; the tick does
            nothing extra. ``~`` is expanded; an existing file is refused. Not with ``virtual``.
    """

    data_dir: str | None = None
    session_file: str | None = None
    record: bool = True
    ring_capacity: int = 8192
    chunk_records: int = 250
    chunk_period_s: float = 0.25
    fsync: bool = True
    can_trace: str | None = None
    min_free_s: float = 3600.0

    def __post_init__(self) -> None:
        for k in ("data_dir", "session_file", "can_trace"):
            val = getattr(self, k)
            if val is not None and (not isinstance(val, str) or not val):
                raise ConfigError(f"expected a path or null, got {val!r}", key=f"telemetry.{k}")
        _bool("telemetry.record", self.record)
        _bool("telemetry.fsync", self.fsync)
        _v.integer("telemetry.ring_capacity", self.ring_capacity, 2, 10_000_000)
        _v.integer("telemetry.chunk_records", self.chunk_records, 1, 1_000_000)
        _v.in_range("telemetry.chunk_period_s", self.chunk_period_s, 0.001, 60.0, unit="s")
        _v.in_range("telemetry.min_free_s", self.min_free_s, 0.0, 7 * 86400.0, unit="s")
        if self.can_trace is not None and not self.can_trace.endswith((".asc", ".blf", ".log")):
            raise ConfigError(
                f"unsupported trace format {self.can_trace!r}",
                key="telemetry.can_trace",
                allowed=".asc, .blf, .log",
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> TelemetryConfig:
        """Build from the ``telemetry:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "telemetry", source)

    def resolved_data_dir(self) -> Path:
        """The data directory, ``~`` expanded."""
        return Path(self.data_dir).expanduser() if self.data_dir else default_data_dir()

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return _asdict(self)


PRESENCE_RULES = ("declared", "required", "off")
"""``control.presence``: when the clinician-presence keepalive holds the arm."""


@_dataclass(frozen=True, slots=True)
class ControlConfig:
    """Section ``control:``: the local control socket (:class:`hil.service.control.ControlServer`).

    Attributes:
        enabled: Serve the control socket.
        socket_path: Path; None = :func:`hil.service.control.default_socket_path`. The CLI's
            ``--socket`` overrides it.
        mode: Permission bits of the socket file, as an octal string (``"0660"``) or int.
        group: Group name (or gid) allowed to connect, or None.
        max_clients: Connections beyond this get only a reserved e-stop slot.
        max_clients_per_process: Connections one peer process may hold (SO_PEERCRED).
        reserved_estop_slots: Extra connections that accept only estop and get_status.
        max_commands_per_s: Commands parsed per client per second (estop exempt).
        max_read_bytes_per_s: Bytes read per client per second before it is paused.
        presence: The clinician-presence keepalive (docs/hazards.md, H6): ``declared`` (the
            default) holds the arm when a dashboard that declared itself present for this
            exercise (the ``presence`` command) has not been heard for ``presence_timeout_s``;
            an exercise started by a script or the CLI with no dashboard is not held.
            ``required``: an exercise does not start without a present dashboard and is held
            whenever none is heard. ``off``: never held for it.
        presence_timeout_s: No ``presence`` for this long during an exercise -> the exercise
            stops along its path and the arm is held (s).
    """

    enabled: bool = True
    socket_path: str | None = None
    mode: int | str = 0o660
    group: str | int | None = None
    max_clients: int = 32
    max_clients_per_process: int = 4
    reserved_estop_slots: int = 4
    max_commands_per_s: float = 50.0
    max_read_bytes_per_s: int = 65536
    presence: str = "declared"
    presence_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        _bool("control.enabled", self.enabled)
        _v.one_of("control.presence", self.presence, PRESENCE_RULES)
        _v.in_range("control.presence_timeout_s", self.presence_timeout_s, 0.1, 60.0, unit="s")
        if self.socket_path is not None and (not isinstance(self.socket_path, str) or not self.socket_path):
            raise ConfigError(f"expected a path or null, got {self.socket_path!r}", key="control.socket_path")
        mode = self.mode
        if isinstance(mode, str):
            try:
                mode = int(mode, 8)
            except ValueError:
                raise ConfigError(
                    f"{self.mode!r} is not an octal mode", key="control.mode", allowed="0600, 0660, 0640 ..."
                ) from None
        if isinstance(mode, bool) or not isinstance(mode, int) or mode & ~0o770 or not mode & 0o600 == 0o600:
            raise ConfigError(
                f"{self.mode!r}: owner read/write required, no access for others",
                key="control.mode",
                allowed="0600..0770 (never world-accessible)",
            )
        object.__setattr__(self, "mode", mode)
        if self.group is not None and (
            isinstance(self.group, bool) or not isinstance(self.group, (str, int))
        ):
            raise ConfigError(f"expected a group name or gid, got {self.group!r}", key="control.group")
        _v.integer("control.max_clients", self.max_clients, 1, 1024)
        _v.integer("control.max_clients_per_process", self.max_clients_per_process, 1, 1024)
        _v.integer("control.reserved_estop_slots", self.reserved_estop_slots, 1, 64)
        _v.in_range("control.max_commands_per_s", self.max_commands_per_s, 1.0, 10_000.0, unit="1/s")
        _v.integer("control.max_read_bytes_per_s", self.max_read_bytes_per_s, 4096, 16 << 20)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> ControlConfig:
        """Build from the ``control:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "control", source)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form."""
        return _asdict(self)


@_dataclass(frozen=True, slots=True)
class ServiceOptions:
    """Section ``service:``: options of the service itself.

    Attributes:
        patient_id: Start a session for this pseudonymous patient ID at start-up (seeds the
            estimators from the patient's last estimate), or None.
        lockstep_timeout_s: In lockstep, how long a tick waits for the drive's TPDOs (s).
        shutdown_timeout_s: On SIGTERM/SIGINT, the STOPPING ramp must end within this (s),
            else the drive is disabled regardless.
        snapshot_rate_hz: Highest snapshot rate the control socket serves any one client (Hz),
            [1, 50]; a dashboard asking for more gets this, and the reply says so. Snapshots are
            built on the socket's thread, off the tick, but each one takes the GIL.
        seed_prior_rel_std: When a session starts from a patient's last estimate, the prior
            standard deviation given to estimators that weigh their prior (``kalman_pc``), as a
            fraction of each parameter: the between-session change we allow (strap position,
            oedema). The prior is max(last session's variance, (this x value)^2).
        gil_switch_interval_s: ``sys.setswitchinterval`` while the loop runs (s): how long a
            background thread (session writer, control socket) may hold the GIL when the loop
            wakes up (CPython's default 5 ms would be 5 missed deadlines).
        velocity_source: Velocity used by the PID's D term and the RTOB: ``drive`` (the drive's
            velocity actual 0x606C: no filter lag, quantised to its unit) or ``filter`` (the
            state filter's dtheta). A lagging velocity biases J_H (DESIGN: 5 ms costs +11 %)
            through the friction compensation.
    """

    patient_id: str | None = None
    lockstep_timeout_s: float = 0.5
    shutdown_timeout_s: float = 5.0
    snapshot_rate_hz: float = 50.0
    seed_prior_rel_std: float = 0.05
    velocity_source: str = "drive"
    gil_switch_interval_s: float = 0.0002

    def __post_init__(self) -> None:
        _v.in_range("service.gil_switch_interval_s", self.gil_switch_interval_s, 1e-5, 0.1, unit="s")
        _v.one_of("service.velocity_source", self.velocity_source, ("drive", "filter"))
        if self.patient_id is not None:
            from hil.core.patient_id import validate_patient_id

            validate_patient_id(self.patient_id)
        _v.in_range("service.lockstep_timeout_s", self.lockstep_timeout_s, 0.001, 60.0, unit="s")
        _v.in_range("service.shutdown_timeout_s", self.shutdown_timeout_s, 0.1, 120.0, unit="s")
        _v.in_range("service.snapshot_rate_hz", self.snapshot_rate_hz, 1.0, 50.0, unit="Hz")  # protocol max
        _v.in_range("service.seed_prior_rel_std", self.seed_prior_rel_std, 1e-4, 1.0)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> ServiceOptions:
        """Build from the ``service:`` mapping (unknown keys rejected)."""
        return _strict(cls, data, "service", source)


@_dataclass(frozen=True, slots=True)
class DriveSection:
    """Section ``drive:``: ``driver`` names the backend (:data:`drivers.BACKENDS`), the rest is
    the backend's own section, validated by its config class at load time.

    Attributes:
        driver: Backend name.
        params: The section minus ``driver`` (handed to ``from_config``).
        validated: The backend's validated config object, if it has a ``CONFIG_CLASS`` or a
            ``drivers.<backend>.config`` class with ``from_mapping``; else None.
    """

    driver: str
    params: Mapping[str, Any]
    validated: Any = None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> DriveSection:
        """Validate the driver name and, where the backend offers one, its section.

        Raises:
            ConfigError: Missing/unknown driver or an invalid backend key.
        """
        from drivers import BACKENDS

        d = dict(data)
        name = d.pop("driver", None)
        if name is None:
            raise ConfigError(
                "missing key 'driver'", key="drive.driver", allowed=", ".join(sorted(BACKENDS)), source=source
            )
        if name not in BACKENDS:
            raise ConfigError(
                f"unknown driver {name!r}",
                key="drive.driver",
                allowed=", ".join(sorted(BACKENDS)),
                source=source,
            )
        validated = None
        if name == "cia402":
            from drivers.cia402.config import Cia402Config

            validated = Cia402Config.from_mapping(d, source=source)
        return cls(driver=name, params=d, validated=validated)


@_dataclass(frozen=True)
class ServiceConfig:
    """The whole validated service configuration (see :func:`load_service_config`)."""

    source: str | None
    bus: Any
    drive: DriveSection
    robot: Any
    loop: Any
    state_filter: Any
    controller: Any
    rtob: RtobConfig
    estimators: EstimatorsConfig
    exercise: ExerciseConfig
    feedforward: Any
    safety: Any
    telemetry: TelemetryConfig
    control: ControlConfig
    service: ServiceOptions
    sim: Any = None
    raw: Mapping[str, Any] = _field(default_factory=dict)

    @property
    def dt_s(self) -> float:
        """Tick period (s)."""
        return float(self.loop.period_s)

    @property
    def lockstep(self) -> bool:
        """The loop runs in lockstep with the (simulated) drive."""
        from hil.config.loop import LoopMode

        return self.loop.mode is LoopMode.LOCKSTEP

    def with_lockstep(self, lockstep: bool) -> ServiceConfig:
        """A copy with the loop mode set (CLI precedence: ``--lockstep`` beats YAML)."""
        import dataclasses

        from hil.config.loop import LoopMode

        mode = LoopMode.LOCKSTEP if lockstep else LoopMode.REALTIME
        return dataclasses.replace(self, loop=dataclasses.replace(self.loop, mode=mode))

    def with_socket(self, path: str | None) -> ServiceConfig:
        """A copy with the control socket path set (CLI ``--socket``)."""
        import dataclasses

        if path is None:
            return self
        return dataclasses.replace(self, control=dataclasses.replace(self.control, socket_path=str(path)))


def compose_service_config(doc: Mapping[str, Any], *, source: str | None = None) -> ServiceConfig:
    """Validate a parsed config document into a :class:`ServiceConfig`.

    Raises:
        ConfigError: Unknown section, unknown key, invalid value, or an inconsistency between
            sections (names the file, the key and the allowed range).
    """
    from drivers.base import BusConfig
    from hil.config.loop import LoopConfig
    from hil.config.safety_limits import SafetyLimits
    from hil.core.controller import ControllerConfig
    from hil.core.feedforward import FeedForwardConfig
    from hil.core.params import RobotParams
    from hil.core.statefilter import StateFilterConfig

    check_sections(doc, SERVICE_SECTIONS, source=source)

    def sec(name: str, builder: Any, required: bool = False) -> Any:
        data = section(doc, name, source=source, required=required)
        from hil.config.typed import check_section

        check_section(name, data, source=source)  # types first: every field typed from its annotation
        try:
            return builder(data, source=source)
        except ConfigError as err:
            if source and not err.source:
                raise err.with_source(source) from None
            raise

    bus = sec("bus", BusConfig.from_mapping)
    drive = sec("drive", DriveSection.from_mapping, required=True)
    robot = sec("robot", lambda d, source: RobotParams.from_mapping(d, source=source))
    loop = sec("loop", LoopConfig.from_mapping)
    state_filter = sec("state_filter", StateFilterConfig.from_mapping)
    controller = sec("controller", ControllerConfig.from_mapping)
    rtob = sec("rtob", RtobConfig.from_mapping)
    estimators = sec("estimators", EstimatorsConfig.from_mapping)
    exercise = sec("exercise", ExerciseConfig.from_mapping)
    feedforward = sec("feedforward", FeedForwardConfig.from_mapping)
    safety = sec("safety", SafetyLimits.from_mapping)
    telemetry = sec("telemetry", TelemetryConfig.from_mapping)
    control = sec("control", ControlConfig.from_mapping)
    service = sec("service", ServiceOptions.from_mapping)
    sim = None
    if doc.get("sim") is not None:
        from drivers.sim.config import SimDriveConfig

        sim = sec("sim", SimDriveConfig.from_mapping)

    # -- cross-section checks -------------------------------------------------------------------
    ff_name = feedforward.estimator_name()
    if feedforward.enabled and ff_name not in estimators.run:
        raise ConfigError(
            f"feed-forward estimator {ff_name!r} is not in estimators.run {list(estimators.run)}",
            key="feedforward.estimator",
            allowed=", ".join(("best", *estimators.run)),
            source=source,
        )
    refusal = safety.rom_refusal(
        exercise.centre_rad - exercise.amplitude_rad, exercise.centre_rad + exercise.amplitude_rad
    )
    if refusal is not None:
        raise ConfigError(
            f"exercise range [{exercise.centre_rad - exercise.amplitude_rad:g}, "
            f"{exercise.centre_rad + exercise.amplitude_rad:g}] rad leaves the safety ROM",
            key="exercise.amplitude_rad",
            allowed=f"centre +- amplitude inside [{safety.rom_min_rad:g}, {safety.rom_max_rad:g}] rad",
            source=source,
        )
    too_fast = safety.plan_refusal(exercise.trajectory())
    if too_fast is not None:
        raise ConfigError(
            too_fast,
            key="exercise.period_s",
            allowed=f"a plan whose peak speed is below safety.max_velocity_rad_s {safety.max_velocity_rad_s:g} rad/s",
            source=source,
        )
    if safety.tpdo_timeout_s < 2.0 * loop.period_s:
        raise ConfigError(
            f"{safety.tpdo_timeout_s:g} s is under two loop periods",
            key="safety.tpdo_timeout_s",
            allowed=f">= {2.0 * loop.period_s:g} s",
            source=source,
        )
    if drive.validated is not None and hasattr(drive.validated, "heartbeat_every_n_cycles"):
        try:
            drive.validated.heartbeat_every_n_cycles(loop.period_s)
        except ConfigError as err:
            raise err.with_source(source) if source else err from None
    if telemetry.can_trace is not None and bus.interface == "virtual":
        raise ConfigError(
            "a virtual bus exists inside one process only; the raw trace is recorded by "
            "python-can's logger in a process of its own",
            key="telemetry.can_trace",
            allowed="null with bus.interface virtual (socketcan or udp_multicast for a trace)",
            source=source,
        )
    if sim is not None and sim.period_s != loop.period_s:
        raise ConfigError(
            f"sim.period_s {sim.period_s:g} differs from loop.period_s {loop.period_s:g}",
            key="sim.period_s",
            allowed=f"{loop.period_s:g} s",
            source=source,
        )
    if not _math.isfinite(robot.k_t_nm_per_a):  # pragma: no cover - validated by RobotParams
        raise ConfigError("non-finite", key="robot.k_t_nm_per_a", source=source)
    return ServiceConfig(
        source=source,
        bus=bus,
        drive=drive,
        robot=robot,
        loop=loop,
        state_filter=state_filter,
        controller=controller,
        rtob=rtob,
        estimators=estimators,
        exercise=exercise,
        feedforward=feedforward,
        safety=safety,
        telemetry=telemetry,
        control=control,
        service=service,
        sim=sim,
        raw=dict(doc),
    )


def load_service_config(path: str | Path) -> ServiceConfig:
    """Read and validate a service config file; nothing is opened or moved.

    Args:
        path: YAML file (see ``config/demo.yaml`` for every section).

    Returns:
        The validated :class:`ServiceConfig`.

    Raises:
        ConfigError: The file is missing, is not YAML, or any section/key is invalid; the
            message names the file, the key and the allowed range.
    """
    src = str(path)
    return compose_service_config(read_yaml(path), source=src)
