"""The simulated patient: the torque a person (and an obstacle) applies to the simulated joint.

The plant (:class:`hil.core.plant.ElbowPlant`) carries the forearm's inertia J_H and gravity
m_H g r_H (``sim.patient.j_h_kgm2``, ``g_h_nm``). This module adds what the person *does*:

    tau_patient = tau_voluntary + tau_spasticity + tau_spasm + tau_tremor     (the patient model)
    tau_ext     = tau_patient + tau_injected (0x5F00:07) + tau_wall (0x5F00:08/09)

``tau_ext`` is applied to the joint every physics period (zero-order hold), + = flexion (the
plant's positive direction, forearm up). It is the simulator's truth 0x5F02:08. With the default
configuration every term is exactly 0.0 and the plant is the passive one.

**Voluntary torque** (``strength`` > 0). The patient tries to follow a sinusoidal range-of-motion
target of their own, ``intent`` (what the therapist asked: the exercise's centre, amplitude and
period, from ``intent.start_s`` of simulated time; the patient does not see the service's
reference, so a harness aligns the two by configuring both alike or by calling
:meth:`SimPatient.start_intent` when it starts the exercise). The model is a human operator's:
an anticipatory feed-forward of the known rhythm (``J_T theta*''(t)``, J_T the true inertia of arm
and robot, not delayed), plus a PD feedback on the error the patient perceives ``reaction_delay_s``
late, plus a slow postural adaptation (an integral of that error, time ``adaptation_time_s``)
that learns whatever load the arm needs held (gravity not supported by the robot). The gains
follow from a closed-loop ``bandwidth_hz`` and ``damping_ratio`` on J_T. The sum is saturated at
the maximum voluntary torque::

    tau_max(n) = m_H g r_H * max(0, strength + strength_per_repetition * n) * fatigue(n)
    fatigue(n) = max(fatigue.floor, (1 - fatigue.per_repetition) ** n)

with n the repetitions of the intent completed. A patient of strength 1.0 can just hold the
unsupported forearm horizontal; 0.2 cannot lift it without support.

**Spasticity** (``spasticity.catch_velocity_rad_s`` not null): a velocity-dependent stretch
reflex. When the spastic muscles are stretched faster than the catch velocity (flexors stretch
when the elbow extends, ``dtheta < 0``), they resist with
``gain_nms_per_rad * (|dtheta| - catch)`` up to ``max_nm``, from the velocity
``reflex_delay_s`` earlier.

**Spasms**: sudden flexor (+) or extensor (-) torques with a trapezoid profile (``rise_s``,
``hold_s``, ``fall_s``): listed in ``spasms`` at a simulated time (``at_s``) or at the first
crossing of an angle (``at_rad``, after ``at_s`` if both are given), and/or drawn at random
(``random_spasms.rate_per_min``, Poisson, deterministic from the seed).

**Tremor**: ``tremor.amplitude_nm * sin(2 pi f t + phi)`` at ``tremor.frequency_hz`` (4-6 Hz
is typical of a parkinsonian rest tremor), phase phi from the seed.

**Obstacle and injected torque** (SDO, :mod:`drivers.sim.faults`): 0x5F00:07 adds a constant
torque (mNm) held until rewritten; 0x5F00:08/09 put a wall at an angle (mrad) with a stiffness
(mNm/rad, 0 = no wall) that blocks *flexion*: when theta > wall it pushes back with
``-k (theta - wall)``, and does nothing below the wall.

Everything is deterministic from ``seed`` (null: derived from ``sim.seed``). The per-period
:meth:`SimPatient.step` allocates nothing (preallocated delay lines, scalar floats).
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

from hil.core import validate as v
from hil.core.params import PatientParams
from hil.core.validate import dataclass_from_mapping
from hil.errors import ConfigError

BODY_KEYS: Final = frozenset({"j_h_kgm2", "g_h_nm", "label"})
"""Keys of ``sim.patient`` that describe the forearm (:class:`hil.core.params.PatientParams`);
every other key belongs to :class:`PatientModelConfig`."""

MAX_TORQUE_NM: Final = 50.0
"""Largest torque any patient term, the injected torque or a spasm may be configured to (Nm)."""

_SEED_SALT: Final = 0x5F02_9A71


@dataclass(frozen=True, slots=True)
class IntentConfig:
    """``sim.patient.intent``: the range-of-motion target the patient tries to follow.

    ``theta*(t) = centre + amplitude sin(2 pi (t - start_s) / period)`` for ``t >= start_s``
    (simulated time), for ``repetitions`` periods (null: for ever); outside that the patient
    makes no voluntary effort. The defaults are the service's default exercise.
    """

    centre_rad: float = 0.3
    amplitude_rad: float = 0.4
    period_s: float = 2.0
    start_s: float = 0.0
    repetitions: int | None = None

    def __post_init__(self) -> None:
        v.in_range("sim.patient.intent.centre_rad", self.centre_rad, -1.6, 1.6, unit="rad")
        v.in_range("sim.patient.intent.amplitude_rad", self.amplitude_rad, 0.0, 1.5, unit="rad")
        v.in_range("sim.patient.intent.period_s", self.period_s, 0.2, 600.0, unit="s")
        v.in_range("sim.patient.intent.start_s", self.start_s, 0.0, 1e6, unit="s")
        if self.repetitions is not None:
            v.integer("sim.patient.intent.repetitions", self.repetitions, 1, 100000)


@dataclass(frozen=True, slots=True)
class FatigueConfig:
    """``sim.patient.fatigue``: strength lost per repetition (a fraction, compounded), down to ``floor``."""

    per_repetition: float = 0.0
    floor: float = 0.2

    def __post_init__(self) -> None:
        v.in_range("sim.patient.fatigue.per_repetition", self.per_repetition, 0.0, 1.0)
        v.in_range("sim.patient.fatigue.floor", self.floor, 0.0, 1.0)


SPASTIC_MUSCLES: Final = ("flexors", "extensors", "both")


@dataclass(frozen=True, slots=True)
class SpasticityConfig:
    """``sim.patient.spasticity``: velocity-dependent stretch reflex; off while the catch velocity is null."""

    catch_velocity_rad_s: float | None = None
    gain_nms_per_rad: float = 1.0
    muscles: str = "flexors"
    reflex_delay_s: float = 0.03
    max_nm: float = 5.0

    def __post_init__(self) -> None:
        if self.catch_velocity_rad_s is not None:
            v.in_range(
                "sim.patient.spasticity.catch_velocity_rad_s",
                self.catch_velocity_rad_s,
                0.0,
                20.0,
                unit="rad/s",
            )
        v.in_range(
            "sim.patient.spasticity.gain_nms_per_rad", self.gain_nms_per_rad, 0.0, 100.0, unit="Nm s/rad"
        )
        v.one_of("sim.patient.spasticity.muscles", self.muscles, SPASTIC_MUSCLES)
        v.in_range("sim.patient.spasticity.reflex_delay_s", self.reflex_delay_s, 0.0, 0.5, unit="s")
        v.in_range("sim.patient.spasticity.max_nm", self.max_nm, 0.0, MAX_TORQUE_NM, unit="Nm")


def _check_profile(key: str, rise_s: float, hold_s: float, fall_s: float) -> None:
    v.in_range(f"{key}.rise_s", rise_s, 0.0, 60.0, unit="s")
    v.in_range(f"{key}.hold_s", hold_s, 0.0, 3600.0, unit="s")
    v.in_range(f"{key}.fall_s", fall_s, 0.0, 60.0, unit="s")


CROSSINGS: Final = ("either", "flexion", "extension")


@dataclass(frozen=True, slots=True)
class SpasmConfig:
    """One item of ``sim.patient.spasms``: a sudden torque (+ flexor, - extensor) with a trapezoid profile.

    It starts at simulated time ``at_s``, or when the joint first crosses ``at_rad`` (after
    ``at_s`` if both are given) in the direction ``crossing`` (``either``, ``flexion``: moving
    up through it, ``extension``: moving down); at least one of ``at_s``, ``at_rad`` is
    required. A ramp of 20 Nm/s to 8 Nm is ``torque_nm: 8, rise_s: 0.4``; a step is ``rise_s: 0``.
    """

    torque_nm: float = 4.0
    at_s: float | None = None
    at_rad: float | None = None
    crossing: str = "either"
    rise_s: float = 0.0
    hold_s: float = 1.0
    fall_s: float = 0.1

    def __post_init__(self) -> None:
        key = "sim.patient.spasms"
        v.in_range(f"{key}.torque_nm", self.torque_nm, -MAX_TORQUE_NM, MAX_TORQUE_NM, unit="Nm")
        if self.at_s is None and self.at_rad is None:
            raise ConfigError(
                "a spasm needs at_s or at_rad (or both)", key=key, allowed="at_s: s, at_rad: rad"
            )
        if self.at_s is not None:
            v.in_range(f"{key}.at_s", self.at_s, 0.0, 1e6, unit="s")
        if self.at_rad is not None:
            v.in_range(f"{key}.at_rad", self.at_rad, -6.3, 6.3, unit="rad")
        v.one_of(f"{key}.crossing", self.crossing, CROSSINGS)
        _check_profile(key, self.rise_s, self.hold_s, self.fall_s)


SPASM_DIRECTIONS: Final = ("flexor", "extensor", "either")


@dataclass(frozen=True, slots=True)
class RandomSpasmConfig:
    """``sim.patient.random_spasms``: spasms at Poisson times (``rate_per_min``; 0 = none), from the seed."""

    rate_per_min: float = 0.0
    torque_nm: float = 4.0
    direction: str = "either"
    rise_s: float = 0.05
    hold_s: float = 0.5
    fall_s: float = 0.2

    def __post_init__(self) -> None:
        key = "sim.patient.random_spasms"
        v.in_range(f"{key}.rate_per_min", self.rate_per_min, 0.0, 600.0, unit="1/min")
        v.in_range(f"{key}.torque_nm", self.torque_nm, 0.0, MAX_TORQUE_NM, unit="Nm")
        v.one_of(f"{key}.direction", self.direction, SPASM_DIRECTIONS)
        _check_profile(key, self.rise_s, self.hold_s, self.fall_s)


@dataclass(frozen=True, slots=True)
class TremorConfig:
    """``sim.patient.tremor``: a sinusoidal torque; off at amplitude 0."""

    amplitude_nm: float = 0.0
    frequency_hz: float = 5.0

    def __post_init__(self) -> None:
        v.in_range("sim.patient.tremor.amplitude_nm", self.amplitude_nm, 0.0, 10.0, unit="Nm")
        v.in_range("sim.patient.tremor.frequency_hz", self.frequency_hz, 0.5, 30.0, unit="Hz")


_PARTS: Final[tuple[tuple[str, type], ...]] = (
    ("intent", IntentConfig),
    ("fatigue", FatigueConfig),
    ("spasticity", SpasticityConfig),
    ("random_spasms", RandomSpasmConfig),
    ("tremor", TremorConfig),
)
"""The nested mappings of ``sim.patient`` and their types."""


@dataclass(frozen=True, slots=True)
class PatientModelConfig:
    """What the simulated patient does: the keys of ``sim.patient`` besides j_h_kgm2, g_h_nm, label.

    The default is a passive patient (strength 0, no spasticity, spasm or tremor): zero torque.
    See the module docstring for the model and docs/sim-patient.md for every key.
    """

    seed: int | None = None
    strength: float = 0.0
    strength_per_repetition: float = 0.0
    reaction_delay_s: float = 0.15
    bandwidth_hz: float = 0.5
    damping_ratio: float = 1.0
    adaptation_time_s: float | None = 1.0
    intent: IntentConfig = field(default_factory=IntentConfig)
    fatigue: FatigueConfig = field(default_factory=FatigueConfig)
    spasticity: SpasticityConfig = field(default_factory=SpasticityConfig)
    spasms: tuple[SpasmConfig, ...] = ()
    random_spasms: RandomSpasmConfig = field(default_factory=RandomSpasmConfig)
    tremor: TremorConfig = field(default_factory=TremorConfig)

    def __post_init__(self) -> None:
        if self.seed is not None:
            v.integer("sim.patient.seed", self.seed, 0, 2**63 - 1)
        v.in_range("sim.patient.strength", self.strength, 0.0, 5.0)
        v.in_range("sim.patient.strength_per_repetition", self.strength_per_repetition, -1.0, 1.0)
        v.in_range("sim.patient.reaction_delay_s", self.reaction_delay_s, 0.0, 1.0, unit="s")
        v.in_range("sim.patient.bandwidth_hz", self.bandwidth_hz, 0.05, 5.0, unit="Hz")
        v.in_range("sim.patient.damping_ratio", self.damping_ratio, 0.1, 5.0)
        if self.adaptation_time_s is not None:
            v.in_range("sim.patient.adaptation_time_s", self.adaptation_time_s, 0.05, 1000.0, unit="s")
        self._check_parts()

    def _check_parts(self) -> None:
        for name, typ in _PARTS:
            if not isinstance(getattr(self, name), typ):
                raise ConfigError("must be a mapping", key=f"sim.patient.{name}")
        if not isinstance(self.spasms, tuple) or not all(isinstance(s, SpasmConfig) for s in self.spasms):
            raise ConfigError("must be a list of spasm mappings", key="sim.patient.spasms")

    @property
    def passive(self) -> bool:
        """True if the model applies no torque at all (the default)."""
        return (
            self.strength == 0.0
            and self.strength_per_repetition <= 0.0
            and self.spasticity.catch_velocity_rad_s is None
            and not self.spasms
            and self.random_spasms.rate_per_min == 0.0
            and self.tremor.amplitude_nm == 0.0
        )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> PatientModelConfig:
        """Build from the model keys of ``sim.patient`` (nested mappings, ``spasms`` a list)."""
        if not isinstance(data, Mapping):
            raise ConfigError(
                f"expected a mapping, got {type(data).__name__}", key="sim.patient", source=source
            )
        values = dict(data)
        for name, typ in _PARTS:
            if name in values:
                values[name] = dataclass_from_mapping(typ, values[name] or {}, f"sim.patient.{name}", source)
        if "spasms" in values:
            items = values["spasms"] or []
            if not isinstance(items, (list, tuple)):
                raise ConfigError(
                    f"expected a list, got {type(items).__name__}", key="sim.patient.spasms", source=source
                )
            values["spasms"] = tuple(
                dataclass_from_mapping(SpasmConfig, item, f"sim.patient.spasms[{i}]", source)
                for i, item in enumerate(items)
            )
        allowed = {f for f in cls.__dataclass_fields__} | BODY_KEYS
        unknown = sorted(set(values) - allowed)
        if unknown:
            raise ConfigError(
                f"unknown key(s) {unknown}",
                key="sim.patient",
                allowed=", ".join(sorted(allowed)),
                source=source,
            )
        return dataclass_from_mapping(cls, values, "sim.patient", source)


PASSIVE_PATIENT: Final = PatientModelConfig()
"""The default: a patient who applies no torque."""


def split_patient_mapping(data: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a ``sim.patient`` mapping into (forearm keys, model keys)."""
    body = {k: val for k, val in data.items() if k in BODY_KEYS}
    model = {k: val for k, val in data.items() if k not in BODY_KEYS}
    return body, model


def _trapezoid(tau_s: float, rise_s: float, hold_s: float, fall_s: float) -> float:
    """The spasm profile 0..1 at ``tau_s`` after its onset; -1.0 once it is over."""
    if tau_s < rise_s:
        return tau_s / rise_s
    tau_s -= rise_s
    if tau_s < hold_s:
        return 1.0
    tau_s -= hold_s
    if tau_s < fall_s:
        return 1.0 - tau_s / fall_s
    return -1.0


class SimPatient:
    """The run-time patient and obstacle of one simulated drive (see the module docstring).

    Args:
        config: The patient model.
        body: The forearm (its m_H g r_H scales the strength).
        j_total_kgm2: True inertia of robot and forearm, J_T (the patient's internal model).
        period_s: The physics period (s): the delay lines count in periods.
        seed: Seed of the patient's random generator (tremor phase, random spasms).

    Attributes:
        injected_nm: The torque set by SDO 0x5F00:07 (Nm), held until rewritten.
        wall_rad, wall_stiffness_nm_per_rad: The wall of 0x5F00:08/09 (stiffness 0 = no wall).
        voluntary_nm, spasticity_nm, spasm_nm, tremor_nm: The model's terms at the last step (Nm).
        model_nm: Their sum, the patient's own torque (0x5F02:09).
        wall_nm: The wall's torque at the last step (Nm, <= 0; 0x5F02:0A).
        total_nm: Everything applied to the joint at the last step (Nm; 0x5F02:08).
        max_voluntary_nm: The maximum voluntary torque now, strength x fatigue x m_H g r_H (Nm).
        repetitions_done: Repetitions of the intent completed.
        spasm_onsets_s: Simulated time of every spasm onset so far (for tests and harnesses).
    """

    __slots__ = (
        "config",
        "body",
        "period_s",
        "injected_nm",
        "wall_rad",
        "wall_stiffness_nm_per_rad",
        "voluntary_nm",
        "spasticity_nm",
        "spasm_nm",
        "tremor_nm",
        "model_nm",
        "wall_nm",
        "total_nm",
        "max_voluntary_nm",
        "repetitions_done",
        "spasm_onsets_s",
        "strength",
        "intent_start_s",
        "_rng",
        "_j",
        "_kp",
        "_kd",
        "_ki",
        "_integral",
        "_w",
        "_active",
        "_theta_line",
        "_dtheta_line",
        "_line_i",
        "_delay_n",
        "_reflex_n",
        "_spastic",
        "_tremor_w",
        "_tremor_phase",
        "_spasm_onset",
        "_spasm_armed",
        "_last_theta",
        "_random_next_s",
        "_random_onset_s",
        "_random_sign",
        "_rep_cached",
    )

    def __init__(
        self,
        config: PatientModelConfig,
        body: PatientParams,
        *,
        j_total_kgm2: float,
        period_s: float,
        seed: int,
    ) -> None:
        self.config = config
        self.body = body
        self.period_s = period_s
        self._rng = random.Random(seed ^ _SEED_SALT)
        self.injected_nm = 0.0
        self.wall_rad = 0.0
        self.wall_stiffness_nm_per_rad = 0.0
        self.voluntary_nm = 0.0
        self.spasticity_nm = 0.0
        self.spasm_nm = 0.0
        self.tremor_nm = 0.0
        self.model_nm = 0.0
        self.wall_nm = 0.0
        self.total_nm = 0.0
        self.max_voluntary_nm = 0.0
        self.repetitions_done = 0
        self.spasm_onsets_s: list[float] = []
        self.strength = config.strength
        self.intent_start_s = config.intent.start_s
        self._active = not config.passive
        w = 2.0 * math.pi * config.bandwidth_hz
        self._j = j_total_kgm2
        self._kp = j_total_kgm2 * w * w
        self._kd = 2.0 * config.damping_ratio * j_total_kgm2 * w
        self._ki = self._kp / config.adaptation_time_s if config.adaptation_time_s is not None else 0.0
        self._integral = 0.0
        self._w = 2.0 * math.pi / config.intent.period_s
        sp = config.spasticity
        self._spastic = sp.catch_velocity_rad_s is not None and sp.gain_nms_per_rad > 0.0
        self._delay_n = max(0, round(config.reaction_delay_s / period_s))
        self._reflex_n = max(0, round(sp.reflex_delay_s / period_s))
        n = max(self._delay_n, self._reflex_n) + 1
        self._theta_line = [0.0] * n
        self._dtheta_line = [0.0] * n
        self._line_i = -1  # nothing recorded yet: the first step fills the lines
        tr = config.tremor
        self._tremor_w = 2.0 * math.pi * tr.frequency_hz
        self._tremor_phase = self._rng.uniform(0.0, 2.0 * math.pi)
        self._spasm_onset = [math.nan] * len(config.spasms)
        self._spasm_armed = [True] * len(config.spasms)
        self._last_theta = math.nan
        rs = config.random_spasms
        self._random_next_s = (
            self._rng.expovariate(rs.rate_per_min / 60.0) if rs.rate_per_min > 0.0 else math.inf
        )
        self._random_onset_s = math.nan
        self._random_sign = 1.0
        self._rep_cached = -1
        self._update_strength(0)

    # -- the harness's controls -------------------------------------------------------------------
    def start_intent(self, t_s: float) -> None:
        """Start the patient's intent (repetition 0) at simulated time ``t_s`` (aligns it with an exercise)."""
        self.intent_start_s = t_s
        self._integral = 0.0
        self._rep_cached = -1

    def set_strength(self, strength: float) -> None:
        """Change the base strength (fraction of m_H g r_H) from now on; makes a passive patient active."""
        self.strength = v.in_range("sim.patient.strength", strength, 0.0, 5.0)
        self._active = True
        self._rep_cached = -1

    def set_injected_torque_nm(self, torque_nm: float) -> None:
        """The torque of 0x5F00:07 (Nm), applied from the next step until rewritten."""
        self.injected_nm = torque_nm

    def set_wall(self, angle_rad: float, stiffness_nm_per_rad: float) -> None:
        """The wall of 0x5F00:08/09: blocks flexion beyond ``angle_rad``; stiffness 0 = no wall."""
        self.wall_rad = angle_rad
        self.wall_stiffness_nm_per_rad = stiffness_nm_per_rad

    # -- the model ----------------------------------------------------------------------------------
    def _update_strength(self, reps: int) -> None:
        cfg = self.config
        base = self.strength + cfg.strength_per_repetition * reps
        fatigue = max(cfg.fatigue.floor, (1.0 - cfg.fatigue.per_repetition) ** reps)
        self.max_voluntary_nm = self.body.g_h_nm * (base if base > 0.0 else 0.0) * fatigue
        self._rep_cached = reps

    def target(self, t_s: float) -> tuple[float, float, float]:
        """The intent (theta*, dtheta*, ddtheta*) at simulated time ``t_s`` (rad, rad/s, rad/s^2)."""
        it = self.config.intent
        phase = self._w * (t_s - self.intent_start_s)
        s = math.sin(phase)
        a = it.amplitude_rad
        return it.centre_rad + a * s, a * self._w * math.cos(phase), -a * self._w * self._w * s

    def step(self, t_s: float, theta_rad: float, dtheta_rad_s: float) -> float:
        """The torque on the joint (Nm, + = flexion) for the physics period starting at ``t_s``.

        Args:
            t_s: Simulated time at the start of the period (s).
            theta_rad, dtheta_rad_s: The joint's true state then.
        """
        wall = 0.0
        k = self.wall_stiffness_nm_per_rad
        if k > 0.0 and theta_rad > self.wall_rad:
            wall = -k * (theta_rad - self.wall_rad)
        self.wall_nm = wall
        model = 0.0
        if self._active:
            model = self._model_step(t_s, theta_rad, dtheta_rad_s)
        self.model_nm = model
        total = model + self.injected_nm + wall
        self.total_nm = total
        return total

    def _model_step(self, t_s: float, theta: float, dtheta: float) -> float:
        i = self._record(theta, dtheta)
        vol = self._voluntary(t_s, i)
        spastic = self._spasticity(i) if self._spastic else 0.0
        spasm = self._listed_spasms(t_s, theta) + self._random_spasm(t_s)
        self._last_theta = theta
        amp = self.config.tremor.amplitude_nm
        tremor = amp * math.sin(self._tremor_w * t_s + self._tremor_phase) if amp > 0.0 else 0.0
        self.voluntary_nm = vol
        self.spasticity_nm = spastic
        self.spasm_nm = spasm
        self.tremor_nm = tremor
        return vol + spastic + spasm + tremor

    def _record(self, theta: float, dtheta: float) -> int:
        """Push the state into the delay lines (the first push fills them); the newest index."""
        line_th = self._theta_line
        line_w = self._dtheta_line
        n = len(line_th)
        i = self._line_i
        if i < 0:
            for j in range(n):
                line_th[j] = theta
                line_w[j] = dtheta
            i = 0
        else:
            i = (i + 1) % n
            line_th[i] = theta
            line_w[i] = dtheta
        self._line_i = i
        return i

    def _voluntary(self, t_s: float, i: int) -> float:
        """The voluntary torque: feed-forward + delayed PD + adaptation, saturated at tau_max."""
        it = self.config.intent
        since = t_s - self.intent_start_s
        if since < 0.0:
            return 0.0
        reps = int(since / it.period_s)
        if reps != self._rep_cached:
            self._update_strength(reps)
            self.repetitions_done = reps
        tau_max = self.max_voluntary_nm
        if tau_max <= 0.0 or (it.repetitions is not None and reps >= it.repetitions):
            self._integral = 0.0
            return 0.0
        d = (i - self._delay_n) % len(self._theta_line)
        theta_d = self._theta_line[d]
        dtheta_d = self._dtheta_line[d]
        a = it.amplitude_rad
        w = self._w
        phase = w * since
        ff = -self._j * a * w * w * math.sin(phase)
        phase_d = phase - w * self._delay_n * self.period_s
        if phase_d >= 0.0:
            e = it.centre_rad + a * math.sin(phase_d) - theta_d
            de = a * w * math.cos(phase_d) - dtheta_d
        else:  # what the patient perceived before the start: the target at rest at the centre
            e = it.centre_rad - theta_d
            de = -dtheta_d
        integral = min(max(self._integral + self._ki * e * self.period_s, -tau_max), tau_max)
        self._integral = integral
        return min(max(ff + self._kp * e + self._kd * de + integral, -tau_max), tau_max)

    def _spasticity(self, i: int) -> float:
        """The stretch reflex from the velocity reflex_delay_s ago."""
        sp = self.config.spasticity
        catch = sp.catch_velocity_rad_s
        assert catch is not None
        w_r = self._dtheta_line[(i - self._reflex_n) % len(self._dtheta_line)]
        torque = 0.0
        if sp.muscles != "extensors" and -w_r > catch:  # flexors stretched: the elbow extends
            torque += min(sp.gain_nms_per_rad * (-w_r - catch), sp.max_nm)
        if sp.muscles != "flexors" and w_r > catch:  # extensors stretched: the elbow flexes
            torque -= min(sp.gain_nms_per_rad * (w_r - catch), sp.max_nm)
        return torque

    def _spasm_due(self, sc: SpasmConfig, t_s: float, theta: float) -> bool:
        if sc.at_s is not None and t_s < sc.at_s:
            return False
        if sc.at_rad is None:
            return True
        last, at = self._last_theta, sc.at_rad  # last is NaN at the first step: no crossing
        up = last < at <= theta
        down = last > at >= theta
        return up if sc.crossing == "flexion" else down if sc.crossing == "extension" else up or down

    def _listed_spasms(self, t_s: float, theta: float) -> float:
        torque = 0.0
        onsets = self._spasm_onset
        for j, sc in enumerate(self.config.spasms):
            if self._spasm_armed[j] and self._spasm_due(sc, t_s, theta):
                self._spasm_armed[j] = False
                onsets[j] = t_s
                self.spasm_onsets_s.append(t_s)  # hot: ok once per spasm
            onset = onsets[j]
            if onset == onset:  # not NaN: under way
                f = _trapezoid(t_s - onset, sc.rise_s, sc.hold_s, sc.fall_s)
                if f < 0.0:
                    onsets[j] = math.nan
                else:
                    torque += sc.torque_nm * f
        return torque

    def _random_spasm(self, t_s: float) -> float:
        rs = self.config.random_spasms
        if t_s >= self._random_next_s:
            self._random_onset_s = t_s
            self.spasm_onsets_s.append(t_s)  # hot: ok once per spasm
            if rs.direction == "either":
                self._random_sign = 1.0 if self._rng.random() < 0.5 else -1.0
            else:
                self._random_sign = 1.0 if rs.direction == "flexor" else -1.0
            self._random_next_s = t_s + self._rng.expovariate(rs.rate_per_min / 60.0)
        onset = self._random_onset_s
        if onset != onset:  # NaN: none under way
            return 0.0
        f = _trapezoid(t_s - onset, rs.rise_s, rs.hold_s, rs.fall_s)
        if f < 0.0:
            self._random_onset_s = math.nan
            return 0.0
        return self._random_sign * rs.torque_nm * f


__all__ = [
    "BODY_KEYS",
    "FatigueConfig",
    "IntentConfig",
    "PASSIVE_PATIENT",
    "PatientModelConfig",
    "RandomSpasmConfig",
    "SimPatient",
    "SpasmConfig",
    "SpasticityConfig",
    "TremorConfig",
    "split_patient_mapping",
]
