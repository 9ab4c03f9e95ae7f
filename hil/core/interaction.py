"""The patient in the loop: the patient's torque, the exercise control laws, and a robot that yields.

Pure control laws and detectors (no I/O, no clocks: time comes in as arguments), allocation-free
per tick (``__slots__``, scalar floats). The service (hil/service/tick/interaction.py) wires them
into the tick; the supervisor's clamps still apply to whatever they command.

**The patient's torque** (+ = flexion, the positive angle direction). The RTOB's output is the
load the motor feels beyond the robot's own model (hil/core/rtob.py)::

    y = LP(J_H ddtheta + m_H g r_H cos theta - tau_p)

so with the trusted estimate (J_H^, g_H^) and the same low-pass LP (backward Euler at g_rec) on
the acceleration (the backward difference of the velocity, as the RTOB's implicit one) and on
cos theta::

    tau_p^ = J_H^ LP(ddtheta) + g_H^ LP(cos theta) - y
    sigma^2 = var_J LP(ddtheta)^2 + var_g LP(cos theta)^2 + sigma_floor^2

``sigma_floor_nm`` stands for what the estimators' variances do not hold: the robot's own model
error (friction, inertia) and the current's noise.

**Exercise kinds** (the torque on top of the service's gravity offset ``g_r cos theta +
tau_ff_h``, where tau_ff_h is the arm's estimated gravity times the support level):

- ``passive``: the service's stiff PID on the trajectory (unchanged; ``passive_rom`` is an alias).
- ``active``: friction compensation (with a stiction dither at rest) + soft walls at the
  exercise's range of motion + a speed brake above ``free_speed_rad_s``; the patient's own torque
  moves the arm.
- ``assisted``: ``a (K e + D de)`` around the trajectory, with the assistance ``a`` adapted to
  the tracking error with a forgetting factor (Emken et al. 2005's error-based adaptation in
  continuous time, ``da/dt = gamma |e|_lp - lambda a``), within [assist_min, assist_max]; plus the
  active mode's friction compensation.
- ``resistive``: ``-D dtheta - K (theta - centre)`` + friction compensation + walls.
- ``identification``: like passive (the PID on the multi-sine).

**Yielding**: the part of the patient's torque the exercise does not explain (the resistive
mode's resistance is expected) above ``interaction_limit_nm`` for ``confirm_s`` trips the
:class:`YieldDetector`; the service then stops the trajectory and holds compliantly
(:func:`compliant_hold_torque_nm`: friction compensation, damping, walls; gravity support stays).
The event is an *obstacle* when the torque vanished within ``classify_s`` once the robot stopped
pushing (a wall resists only while pushed), else a *spasm* (the patient's own torque persists).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.core import validate as v
from hil.core.hotpath import realtime
from hil.errors import ConfigError

KINDS = ("passive", "active", "assisted", "resistive", "identification")
"""Exercise kinds (``exercise.kind``, ``set_exercise``'s ``kind``)."""
KIND_ALIASES = {"passive_rom": "passive"}
"""Old names still accepted."""
PASSIVE, ACTIVE, ASSISTED, RESISTIVE, IDENTIFICATION = range(5)
"""Kind codes (the index in :data:`KINDS`; the telemetry's ``interaction_kind``)."""

ESTIMATE_PHASES = ("passive identification", "learning (patient passive)", "held (patient active)")
"""``estimate_phase`` of the snapshot, by :attr:`PatientInteraction.estimate_phase_code`."""

EVENT_KINDS = ("spasm", "obstacle")

DEFAULT_INTERACTION_LIMIT_NM = 3.5
"""Default patient-torque limit (docs/interaction.md gives the reasoning)."""
YIELD_MARGIN_NM = 1.0
"""The judged margin above the interaction limit: the torque on the patient stays within
limit + this while the robot yields (docs/interaction.md)."""


def yield_budget_nm(limit_nm: float) -> float:
    """What a compliant yield may need beyond the exercise's current envelope (Nm): braking the
    arm against the patient's torque up to ``limit_nm`` + :data:`YIELD_MARGIN_NM`. An extensor
    spasm pulls the arm down with gravity, so the robot's weight support and that braking add up
    (4 Nm near horizontal: 3.5 + 4 Nm, above the 5.8 Nm envelope of the default exercise); a
    flexor spasm unloads the robot instead. The supervisor adds it to the clamp while yielding
    (``Supervisor.begin_yield``), never beyond ``max_current_a``."""
    return limit_nm + YIELD_MARGIN_NM


def check_kind(value: object) -> str:
    """The canonical exercise kind of ``value`` (an alias gives its canonical name).

    Raises:
        ConfigError: Not one of :data:`KINDS` or :data:`KIND_ALIASES` (names the allowed kinds).
    """
    if isinstance(value, str):
        value = KIND_ALIASES.get(value, value)
    if not isinstance(value, str) or value not in KINDS:
        raise ConfigError(
            f"unknown exercise kind {value!r}",
            key="exercise.kind",
            allowed=", ".join((*KINDS, *KIND_ALIASES)),
        )
    return value


def kind_code(kind: str) -> int:
    """The code of ``kind`` (canonical or alias) in :data:`KINDS`."""
    return KINDS.index(check_kind(kind))


@dataclass(frozen=True, slots=True)
class InteractionParams:
    """What the clinician sets for the patient in the loop (``exercise:`` keys, ``set_exercise``).

    Attributes:
        kind: Exercise kind (:data:`KINDS`).
        assist_min, assist_max: Bounds of the assisted mode's assistance (fraction of the full
            impedance ``assist_stiffness_nm_per_rad``).
        resist_damping_nms_per_rad, resist_stiffness_nm_per_rad: The resistive mode's
            viscous and spring resistance (spring about the exercise's centre).
        interaction_limit_nm: Unexplained patient torque above which the robot yields.

    Raises:
        ConfigError: A value out of its range (names the key).
    """

    kind: str = "passive"
    assist_min: float = 0.0
    assist_max: float = 1.0
    resist_damping_nms_per_rad: float = 1.0
    resist_stiffness_nm_per_rad: float = 0.0
    interaction_limit_nm: float = DEFAULT_INTERACTION_LIMIT_NM

    def __post_init__(self) -> None:
        k = "exercise."
        object.__setattr__(self, "kind", check_kind(self.kind))
        v.in_range(k + "assist_min", self.assist_min, 0.0, 1.0)
        v.in_range(k + "assist_max", self.assist_max, 0.0, 1.0)
        if self.assist_min > self.assist_max:
            raise ConfigError(
                f"assist_min {self.assist_min:g} is above assist_max {self.assist_max:g}",
                key=k + "assist_min",
                allowed=f"[0, assist_max = {self.assist_max:g}]",
            )
        v.in_range(
            k + "resist_damping_nms_per_rad", self.resist_damping_nms_per_rad, 0.0, 20.0, unit="Nm s/rad"
        )
        v.in_range(
            k + "resist_stiffness_nm_per_rad", self.resist_stiffness_nm_per_rad, 0.0, 50.0, unit="Nm/rad"
        )
        v.in_range(k + "interaction_limit_nm", self.interaction_limit_nm, 0.5, 15.0, unit="Nm")


@dataclass(frozen=True, slots=True)
class InteractionTuning:
    """Fixed gains of the control laws and detectors (not clinician settings).

    Attributes:
        friction_comp_fraction: Share of the nominal friction the robot cancels (< 1 keeps the
            joint passive when the real friction is lower than the nominal).
        friction_smooth_rad_s: Coulomb compensation ``F_S tanh(dtheta / this)`` (no chatter at rest).
        dither_fraction, dither_hz: At rest (|dtheta| below ``friction_smooth_rad_s``) the active
            and resistive laws add a square wave of this fraction of F_S at this frequency: the
            robot's stiction would otherwise swallow a patient torque below F_S (0.30 Nm, more
            than a patient at 0.1 of the paper's arm's weight has), and the RTOB cannot see a
            torque that stiction holds. Its motion is about 1e-4 rad.
        wall_stiffness_nm_per_rad, wall_damping_nms_per_rad: Soft virtual walls at the exercise's
            range of motion (active, resistive, compliant hold).
        free_speed_rad_s, speed_brake_nms_per_rad: Above this speed a damping brakes the arm
            (active, resistive, compliant hold): an arm that falls or is flung stays below the
            supervisor's velocity limit.
        assist_stiffness_nm_per_rad, assist_damping_nms_per_rad: The assisted mode's full impedance.
        assist_gain_per_rad_s: gamma of ``da/dt = gamma |e|_lp - lambda a`` (1/(rad s)).
        assist_forgetting_per_s: lambda (1/s): the assistance's memory is 1/lambda.
        assist_error_lowpass_s: Time constant of |e|_lp (s).
        yield_damping_nms_per_rad: Damping of the compliant hold: no stiffness, so the arm goes
            where the patient takes it, at 0.2 rad/s beyond the braking band under a 4 Nm spasm
            (the arm does not hit the range's end at speed: an impact is what would hurt).
        yield_stop_s: The damping acts on the velocity relative to the arm's velocity at the
            yield, slewed to zero over this (s): braking a moving arm at once would itself push
            on the patient (20 Nm s/rad x 1.26 rad/s = 25 Nm).
        activity_threshold_nm, activity_k_sigma: Voluntary activity: |tau_p| above
            max(threshold, k sigma).
        activity_onset_s, activity_hangover_s: It must last this long to count; it counts on this
            long after.
        sigma_floor_nm: Model uncertainty of the patient's torque beyond the estimate's.
        yield_confirm_s: The unexplained torque must stay above the limit this long to trip.
        yield_release_s: Below half the limit this long: the compliant hold ends (the robot holds
            where the arm is).
        yield_wall_inset_rad: The compliant hold's walls: the safety range of motion inset by this
            (rad): a spasm may take the arm beyond the exercise's range, never to the supervisor's.
        classify_s: After a trip, the torque gone below half the limit within this (s) while the
            robot held compliantly was an obstacle (it pushed back only while pushed); else a spasm.
    """

    friction_comp_fraction: float = 0.9
    friction_smooth_rad_s: float = 0.02
    dither_fraction: float = 0.8
    dither_hz: float = 25.0
    wall_stiffness_nm_per_rad: float = 40.0
    wall_damping_nms_per_rad: float = 2.0
    free_speed_rad_s: float = 1.5
    speed_brake_nms_per_rad: float = 5.0
    assist_stiffness_nm_per_rad: float = 100.0
    assist_damping_nms_per_rad: float = 5.0
    assist_gain_per_rad_s: float = 4.0
    assist_forgetting_per_s: float = 0.15
    assist_error_lowpass_s: float = 0.2
    yield_damping_nms_per_rad: float = 20.0
    yield_stop_s: float = 0.25
    yield_wall_inset_rad: float = 0.05
    classify_s: float = 0.25
    activity_threshold_nm: float = 0.3
    activity_k_sigma: float = 3.0
    activity_onset_s: float = 0.02
    activity_hangover_s: float = 0.5
    sigma_floor_nm: float = 0.1
    yield_confirm_s: float = 0.004
    yield_release_s: float = 1.0


# -- control laws (pure functions) ---------------------------------------------------------------
@realtime
def friction_comp_nm(
    dtheta_rad_s: float, b_nms_per_rad: float, f_s_nm: float, tune: InteractionTuning
) -> float:
    """The share of the robot's own friction it cancels (Nm, in the direction of motion)."""
    fs = f_s_nm * math.tanh(dtheta_rad_s / tune.friction_smooth_rad_s)
    return tune.friction_comp_fraction * (b_nms_per_rad * dtheta_rad_s + fs)


@realtime
def dither_nm(t_s: float, dtheta_rad_s: float, f_s_nm: float, tune: InteractionTuning) -> float:
    """The stiction dither (``dither_fraction`` x F_S square wave at ``dither_hz``), at rest only."""
    if dtheta_rad_s > tune.friction_smooth_rad_s or dtheta_rad_s < -tune.friction_smooth_rad_s:
        return 0.0
    ph = t_s * tune.dither_hz
    a = tune.dither_fraction * f_s_nm
    return a if ph - math.floor(ph) < 0.5 else -a


@realtime
def wall_torque_nm(
    theta_rad: float, dtheta_rad_s: float, lo_rad: float, hi_rad: float, tune: InteractionTuning
) -> float:
    """Soft walls at [lo, hi]: a spring and a damper inside the wall only (0 between them)."""
    k = tune.wall_stiffness_nm_per_rad
    d = tune.wall_damping_nms_per_rad
    if theta_rad < lo_rad:
        return k * (lo_rad - theta_rad) - (d * dtheta_rad_s if dtheta_rad_s < 0.0 else 0.0)
    if theta_rad > hi_rad:
        return k * (hi_rad - theta_rad) - (d * dtheta_rad_s if dtheta_rad_s > 0.0 else 0.0)
    return 0.0


@realtime
def speed_brake_nm(dtheta_rad_s: float, tune: InteractionTuning) -> float:
    """A damping on the speed beyond ``free_speed_rad_s`` (0 below it)."""
    vf = tune.free_speed_rad_s
    if dtheta_rad_s > vf:
        return -tune.speed_brake_nms_per_rad * (dtheta_rad_s - vf)
    if dtheta_rad_s < -vf:
        return -tune.speed_brake_nms_per_rad * (dtheta_rad_s + vf)
    return 0.0


@realtime
def resistive_torque_nm(
    theta_rad: float, dtheta_rad_s: float, centre_rad: float, stiffness: float, damping: float
) -> float:
    """The programmed resistance ``-D dtheta - K (theta - centre)`` (Nm)."""
    return -damping * dtheta_rad_s - stiffness * (theta_rad - centre_rad)


@realtime
def assist_torque_nm(level: float, error_rad: float, derror_rad_s: float, tune: InteractionTuning) -> float:
    """The assisted mode's impedance ``a (K e + D de)`` (Nm)."""
    return level * (
        tune.assist_stiffness_nm_per_rad * error_rad + tune.assist_damping_nms_per_rad * derror_rad_s
    )


@realtime
def compliant_hold_torque_nm(
    theta_rad: float,
    dtheta_rad_s: float,
    lo_rad: float,
    hi_rad: float,
    b_nms_per_rad: float,
    f_s_nm: float,
    tune: InteractionTuning,
    v_ref_rad_s: float = 0.0,
) -> float:
    """The robot yielding: no stiffness, friction cancelled, walls at [lo, hi], and a damping on
    the speed outside the band between 0 and ``v_ref`` (the arm's velocity at the yield, slewing
    to 0): it brakes, never pushes."""
    lo_v = v_ref_rad_s if v_ref_rad_s < 0.0 else 0.0
    hi_v = v_ref_rad_s if v_ref_rad_s > 0.0 else 0.0
    w = dtheta_rad_s
    excess = w - hi_v if w > hi_v else (w - lo_v if w < lo_v else 0.0)
    return (
        friction_comp_nm(dtheta_rad_s, b_nms_per_rad, f_s_nm, tune)
        - tune.yield_damping_nms_per_rad * excess
        + wall_torque_nm(theta_rad, dtheta_rad_s, lo_rad, hi_rad, tune)
        + speed_brake_nm(dtheta_rad_s, tune)
    )


class AssistAdapter:
    """Error-based assist-as-needed adaptation with a forgetting factor.

    ``da/dt = gamma |e|_lp - lambda a``, a clamped to [assist_min, assist_max]: the assistance
    grows while the patient lags the trajectory and is forgotten at rate lambda while they keep up
    (in equilibrium ``a = gamma |e| / lambda``).

    Attributes:
        level: Present assistance 0..1.
        error_lp_rad: |e| low-passed (rad).
    """

    __slots__ = ("tune", "lo", "hi", "level", "error_lp_rad", "_c")

    def __init__(
        self, tune: InteractionTuning, dt_s: float, lo: float, hi: float, level0: float | None = None
    ) -> None:
        self.tune = tune
        self._c = min(1.0, dt_s / tune.assist_error_lowpass_s)
        self.lo = lo
        self.hi = hi
        self.level = hi if level0 is None else min(max(level0, lo), hi)
        self.error_lp_rad = 0.0

    def reset(self, lo: float, hi: float) -> None:
        """New bounds; the assistance starts at the upper bound (assist first, then withdraw)."""
        self.lo = lo
        self.hi = hi
        self.level = hi
        self.error_lp_rad = 0.0

    @realtime
    def update(self, error_rad: float, dt_s: float) -> float:
        """One tick with tracking error ``error_rad``; returns the new level."""
        self.error_lp_rad += self._c * (abs(error_rad) - self.error_lp_rad)
        t = self.tune
        a = self.level + dt_s * (
            t.assist_gain_per_rad_s * self.error_lp_rad - t.assist_forgetting_per_s * self.level
        )
        if a < self.lo:
            a = self.lo
        elif a > self.hi:
            a = self.hi
        self.level = a
        return a


# -- estimation of the patient's torque ------------------------------------------------------------
class PatientTorqueObserver:
    """tau_p^ and its sigma from the RTOB's y (module docstring).

    Args:
        g_rec_rad_s: The RTOB's cut-off (the same low-pass on the regressors).
        dt_s: Tick period (s).
        sigma_floor_nm: Model uncertainty floor (Nm).

    Attributes:
        tau_nm: The patient's torque estimate (Nm, + = flexion); NaN before the first update.
        sigma_nm: Its 1-sigma uncertainty (Nm).
        ddtheta_lp_rad_s2, cos_lp: The low-passed regressors.
    """

    __slots__ = (
        "_c",
        "_inv_dt",
        "floor_nm",
        "tau_nm",
        "sigma_nm",
        "ddtheta_lp_rad_s2",
        "cos_lp",
        "_w_prev",
        "_primed",
    )

    def __init__(self, g_rec_rad_s: float, dt_s: float, sigma_floor_nm: float = 0.1) -> None:
        g = v.positive("rtob.g_rec_rad_s", g_rec_rad_s, unit="rad/s")
        dt = v.positive("dt_s", dt_s, unit="s")
        self._c = g * dt / (1.0 + g * dt)
        self._inv_dt = 1.0 / dt
        self.floor_nm = sigma_floor_nm
        self.reset()

    def reset(self) -> None:
        """Unknown until the next update (the regressors' low-passes restart from it)."""
        self.tau_nm = math.nan
        self.sigma_nm = math.nan
        self.ddtheta_lp_rad_s2 = 0.0
        self.cos_lp = 1.0
        self._w_prev = 0.0
        self._primed = False

    @realtime
    def update(
        self,
        y_nm: float,
        theta_rad: float,
        dtheta_rad_s: float,
        j_h_kgm2: float,
        g_h_nm: float,
        var_j_h: float,
        var_g_h: float,
    ) -> float:
        """One fresh sample; returns tau_p^ (Nm). Non-finite inputs leave it NaN for this tick."""
        c = math.cos(theta_rad)
        if not (math.isfinite(c) and math.isfinite(dtheta_rad_s) and math.isfinite(y_nm)):
            self.tau_nm = math.nan
            self.sigma_nm = math.nan
            return math.nan
        if self._primed:
            dd = (dtheta_rad_s - self._w_prev) * self._inv_dt
            k = self._c
            self.ddtheta_lp_rad_s2 += k * (dd - self.ddtheta_lp_rad_s2)
            self.cos_lp += k * (c - self.cos_lp)
        else:
            self._primed = True
            self.ddtheta_lp_rad_s2 = 0.0
            self.cos_lp = c
        self._w_prev = dtheta_rad_s
        dd = self.ddtheta_lp_rad_s2
        cl = self.cos_lp
        tau = j_h_kgm2 * dd + g_h_nm * cl - y_nm
        vj = var_j_h if var_j_h > 0.0 else 0.0
        vg = var_g_h if var_g_h > 0.0 else 0.0
        f = self.floor_nm
        self.tau_nm = tau
        self.sigma_nm = math.sqrt(vj * dd * dd + vg * cl * cl + f * f)
        return tau


class ActivityDetector:
    """Voluntary activity from the residual: |tau_p^| above max(threshold, k sigma) for
    ``activity_onset_s``; active then until it has been below for ``activity_hangover_s``.

    Attributes:
        active: The patient is (or just was) active: the estimate is held.
    """

    __slots__ = ("tune", "dt_s", "active", "_above_s", "_below_s")

    def __init__(self, tune: InteractionTuning, dt_s: float) -> None:
        self.tune = tune
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        """Passive, no history."""
        self.active = False
        self._above_s = 0.0
        self._below_s = 0.0

    @realtime
    def update(self, tau_nm: float, sigma_nm: float) -> bool:
        """One tick; a NaN torque counts as not above (the state is kept)."""
        t = self.tune
        thr = t.activity_k_sigma * sigma_nm
        if not thr > t.activity_threshold_nm:
            thr = t.activity_threshold_nm
        if abs(tau_nm) > thr:
            self._above_s += self.dt_s
            self._below_s = 0.0
            if self._above_s >= t.activity_onset_s:
                self.active = True
        else:
            self._above_s = 0.0
            self._below_s += self.dt_s
            if self._below_s >= t.activity_hangover_s:
                self.active = False
        return self.active


class YieldDetector:
    """A spasm or an obstacle: the unexplained patient torque above the limit (module docstring).

    Attributes:
        limit_nm: The interaction limit (Nm).
        tripped: The limit was crossed (latched until :meth:`rearm`).
        event_kind: 0 spasm, 1 obstacle (:data:`EVENT_KINDS`), once ``classified``.
        classified: The tripped event's kind is known (``classify_s`` after the trip at most).
        event_t_s, event_angle_rad, event_torque_nm: When, where, and the torque at the trip.
        released: While tripped, the torque has stayed below half the limit for ``yield_release_s``.
    """

    __slots__ = (
        "tune",
        "dt_s",
        "limit_nm",
        "tripped",
        "released",
        "event_kind",
        "event_t_s",
        "event_angle_rad",
        "event_torque_nm",
        "classified",
        "_above_s",
        "_below_s",
        "_since_s",
    )

    def __init__(self, tune: InteractionTuning, dt_s: float, limit_nm: float) -> None:
        self.tune = tune
        self.dt_s = dt_s
        self.limit_nm = limit_nm
        self.event_kind = 0
        self.event_t_s = math.nan
        self.event_angle_rad = math.nan
        self.event_torque_nm = math.nan
        self.rearm()

    def rearm(self) -> None:
        """Watch again (after the compliant hold ended, or a new exercise)."""
        self.tripped = False
        self.released = False
        self.classified = False
        self._above_s = 0.0
        self._below_s = 0.0
        self._since_s = 0.0

    @realtime
    def update(self, t_s: float, residual_nm: float, theta_rad: float) -> bool:
        """One tick; returns True on the tick it trips (an edge)."""
        lim = self.limit_nm
        a = abs(residual_nm)
        if self.tripped:
            if not self.classified:
                self._since_s += self.dt_s
                if a < 0.5 * lim:
                    self.event_kind = 1
                    self.classified = True
                elif self._since_s >= self.tune.classify_s:
                    self.event_kind = 0
                    self.classified = True
            if a < 0.5 * lim:
                self._below_s += self.dt_s
                if self._below_s >= self.tune.yield_release_s:
                    self.released = True
            else:
                self._below_s = 0.0
                self.released = False
            return False
        if a > lim:
            self._above_s += self.dt_s
            if self._above_s >= self.tune.yield_confirm_s:
                self.event_kind = 0
                self.classified = False
                self._since_s = 0.0
                self.event_t_s = t_s
                self.event_angle_rad = theta_rad
                self.event_torque_nm = residual_nm
                self.tripped = True
                self._below_s = 0.0
                return True
        else:
            self._above_s = 0.0
        return False


@realtime
def yield_velocity_ref(v0_rad_s: float, since_s: float, tune: InteractionTuning) -> float:
    """The compliant hold's velocity reference: ``v0 (1 - t / yield_stop_s)``, then 0."""
    k = 1.0 - since_s / tune.yield_stop_s
    return v0_rad_s * k if k > 0.0 else 0.0


def event_text(kind: int, angle_rad: float, torque_nm: float, limit_nm: float) -> str:
    """One plain sentence for the clinician about a yield event (off the tick)."""
    deg = math.degrees(angle_rad)
    direction = "flexion" if torque_nm > 0.0 else "extension"
    if kind == 1:
        what = f"Obstacle at {deg:.0f}° elbow angle"
        why = f"the arm met a resistance of {abs(torque_nm):.1f} Nm ({direction})"
    else:
        what = f"Spasm at {deg:.0f}° elbow angle"
        why = f"a sudden {direction} torque of {abs(torque_nm):.1f} Nm"
    return (
        f"{what}: {why}, above the {limit_nm:.1f} Nm interaction limit; "
        "the robot stopped the exercise and is holding the arm gently."
    )


__all__ = [
    "ACTIVE",
    "ASSISTED",
    "DEFAULT_INTERACTION_LIMIT_NM",
    "ESTIMATE_PHASES",
    "EVENT_KINDS",
    "IDENTIFICATION",
    "KINDS",
    "KIND_ALIASES",
    "PASSIVE",
    "RESISTIVE",
    "ActivityDetector",
    "AssistAdapter",
    "InteractionParams",
    "InteractionTuning",
    "PatientTorqueObserver",
    "YieldDetector",
    "assist_torque_nm",
    "check_kind",
    "compliant_hold_torque_nm",
    "dither_nm",
    "event_text",
    "friction_comp_nm",
    "kind_code",
    "resistive_torque_nm",
    "speed_brake_nm",
    "wall_torque_nm",
    "yield_budget_nm",
    "yield_velocity_ref",
    "YIELD_MARGIN_NM",
]
