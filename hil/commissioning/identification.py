"""Robot identification (commissioning): J_n, k_t, B, F_S and m_R g r_R of the robot alone.

Model (robot only, no forearm; the plant convention of :mod:`hil.core.plant`)::

    J ddtheta = k_t I - B dtheta - F_S sign(dtheta) - g_r cos(theta)

Dividing by k_t makes it linear in four "per-ampere" parameters, identified by least squares
from the measured current and the measured angle::

    I = (J/k_t) ddtheta + (B/k_t) dtheta + (F_S/k_t) sign(dtheta) + (g_r/k_t) cos(theta)

**Scale.** The equation is homogeneous: multiplying all five parameters by the same factor gives
identical motion and current, so no experiment on the robot alone can separate J from k_t. One
quantity must be known in absolute terms. Two ways are offered (:class:`KtSource`):

- ``KNOWN``: k_t at the joint is taken as given, e.g. the drive's torque constant 0x3001:05
  (EPOS4, uNm/A) x gear ratio x gear efficiency. Its uncertainty (datasheet tolerance, typically
  +-5-10 %, plus the gear efficiency) scales every result; pass it as ``k_t_rel_uncertainty``.
- ``TEST_MASS``: the same excitation is run twice, without and with a known test mass m at a
  known radius r clamped to the link. The gravity coefficient then grows by exactly m g r (Nm):
  ``k_t = m g r / (g2/k_t - g1/k_t)``, in absolute terms, gear efficiency included. The inertia
  change (m r^2 for a point mass) is reported as a cross-check.

**Excitation** (:func:`build_excitation`), inside the configured range of motion:

1. probe: a slow +-0.15 rad sweep around the start angle; the friction-free mean current of the
   up and down passes gives the gravity torque there. If it differs from the nominal robot-only
   gravity by more than ``arm_check_tolerance_nm`` (+ ``arm_check_rel`` x nominal), something is
   attached (a patient's arm): :class:`CalibrationRefused` before any large motion.
2. friction: constant-velocity sweeps across the range in both directions at several speeds
   (B and F_S from the velocity dependence at ddtheta = 0).
3. gravity: a slow sweep up and down (m_R g r_R from the cos(theta) dependence; friction
   cancels between the directions).
4. inertia: a chirp around the centre with constant acceleration amplitude (J/k_t).

One joint least-squares fit over all samples where |dtheta| > ``v_min_rad_s`` (stiction and
reversals excluded). Angle, velocity and acceleration come from a zero-phase Savitzky-Golay
fit of the encoder angle; the current is smoothed with the same filter (phase-consistent
regression). The 95 % intervals use the residual variance inflated by the residual's lag-1
autocorrelation (effective sample size), which keeps them honest for coloured residuals.

**Safety** (:class:`ExperimentRunner`): the excitation is checked offline against the limits
before anything moves (ROM, velocity, predicted current); while running, every tick clamps the
current and aborts on angle outside ROM + margin, velocity above the limit, a tracking error
above the limit, sustained current saturation, a non-finite sample, a drive fault or an e-stop.
An abort ends with a zero command and the caller's safe-stop action (drive quick stop).
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from hil.core import validate as v
from hil.core.params import GRAVITY_M_S2, RobotParams
from hil.errors import ConfigError, HilError, OperationError

log = logging.getLogger(__name__)


class CalibrationRefused(HilError):
    """Calibration will not start or continue (arm attached, limits missing, drive not safe)."""


class CalibrationAborted(OperationError):
    """A safety limit tripped during an experiment; the motion was stopped."""


class KtSource(enum.Enum):
    """Where the absolute scale comes from (see the module docstring)."""

    KNOWN = "known"
    TEST_MASS = "test_mass"


class Phase(enum.IntEnum):
    """Excitation segment labels (stored per sample)."""

    MOVE = 0
    PROBE = 1
    FRICTION = 2
    GRAVITY = 3
    CHIRP = 4
    HOLD = 5


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExcitationConfig:
    """The experiments (YAML section ``calibration:``; all optional, defaults below).

    Attributes:
        sweep_velocities_rad_s: Constant-velocity sweep speeds, each run up and down (rad/s).
        gravity_velocity_rad_s: Speed of the slow gravity sweep (rad/s).
        sweep_margin_rad: Sweeps stay this far inside the ROM (rad).
        ramp_accel_rad_s2: Acceleration of the ramps between segments (rad/s^2).
        chirp_f0_hz: Chirp start frequency (Hz).
        chirp_f1_hz: Chirp end frequency (Hz).
        chirp_duration_s: Chirp length (s).
        chirp_accel_rad_s2: Acceleration amplitude of the chirp (rad/s^2).
        chirp_amplitude_max_rad: Largest chirp angle amplitude (rad).
        probe_amplitude_rad: Half-range of the arm-attached probe sweep (rad).
        probe_velocity_rad_s: Speed of the probe sweep (rad/s).
        arm_check_tolerance_nm: Absolute tolerance of the probe's gravity check (Nm).
        arm_check_rel: Relative tolerance (fraction of the nominal m_R g r_R).
        bandwidth_hz: Position-loop bandwidth of the excitation controller (Hz).
        v_min_rad_s: Samples slower than this are left out of the fit (rad/s).
        sg_window_s: Savitzky-Golay window (s).
        plausible_factor: Identified values outside [nominal / f, nominal * f] are refused.

    Raises:
        ConfigError: A value is out of range.
    """

    sweep_velocities_rad_s: tuple[float, ...] = (0.25, 0.5, 1.0, 1.5)
    gravity_velocity_rad_s: float = 0.1
    sweep_margin_rad: float = 0.1
    ramp_accel_rad_s2: float = 4.0
    chirp_f0_hz: float = 0.5
    chirp_f1_hz: float = 4.0
    chirp_duration_s: float = 12.0
    chirp_accel_rad_s2: float = 15.0
    chirp_amplitude_max_rad: float = 0.3
    probe_amplitude_rad: float = 0.15
    probe_velocity_rad_s: float = 0.1
    arm_check_tolerance_nm: float = 0.4
    arm_check_rel: float = 0.3
    bandwidth_hz: float = 6.0
    v_min_rad_s: float = 0.05
    sg_window_s: float = 0.041
    plausible_factor: float = 2.0

    SECTION = "calibration"

    def __post_init__(self) -> None:
        k = self.SECTION
        if not self.sweep_velocities_rad_s:
            raise ConfigError("needs at least one speed", key=f"{k}.sweep_velocities_rad_s")
        for s in self.sweep_velocities_rad_s:
            v.in_range(f"{k}.sweep_velocities_rad_s", s, 0.01, 10.0, unit="rad/s")
        v.in_range(f"{k}.gravity_velocity_rad_s", self.gravity_velocity_rad_s, 0.01, 1.0, unit="rad/s")
        v.in_range(f"{k}.sweep_margin_rad", self.sweep_margin_rad, 0.0, 1.0, unit="rad")
        v.in_range(f"{k}.ramp_accel_rad_s2", self.ramp_accel_rad_s2, 0.1, 100.0, unit="rad/s^2")
        v.in_range(f"{k}.chirp_f0_hz", self.chirp_f0_hz, 0.05, 20.0, unit="Hz")
        v.in_range(f"{k}.chirp_f1_hz", self.chirp_f1_hz, self.chirp_f0_hz, 30.0, unit="Hz")
        v.in_range(f"{k}.chirp_duration_s", self.chirp_duration_s, 0.0, 300.0, unit="s")
        v.in_range(f"{k}.chirp_accel_rad_s2", self.chirp_accel_rad_s2, 0.1, 200.0, unit="rad/s^2")
        v.in_range(f"{k}.chirp_amplitude_max_rad", self.chirp_amplitude_max_rad, 0.001, 1.5, unit="rad")
        v.in_range(f"{k}.probe_amplitude_rad", self.probe_amplitude_rad, 0.02, 0.5, unit="rad")
        v.in_range(f"{k}.probe_velocity_rad_s", self.probe_velocity_rad_s, 0.01, 1.0, unit="rad/s")
        v.in_range(f"{k}.arm_check_tolerance_nm", self.arm_check_tolerance_nm, 0.0, 20.0, unit="Nm")
        v.in_range(f"{k}.arm_check_rel", self.arm_check_rel, 0.0, 2.0)
        v.in_range(f"{k}.bandwidth_hz", self.bandwidth_hz, 0.5, 30.0, unit="Hz")
        v.in_range(f"{k}.v_min_rad_s", self.v_min_rad_s, 0.0, 1.0, unit="rad/s")
        v.in_range(f"{k}.sg_window_s", self.sg_window_s, 0.005, 0.5, unit="s")
        v.in_range(f"{k}.plausible_factor", self.plausible_factor, 1.05, 100.0)

    @classmethod
    def from_mapping(cls, data: Any, *, source: str | None = None) -> ExcitationConfig:
        """Build from the YAML ``calibration:`` mapping (unknown keys rejected)."""
        from hil.core.validate import dataclass_from_mapping

        d = dict(data or {})
        if "sweep_velocities_rad_s" in d:
            s = d["sweep_velocities_rad_s"]
            if not isinstance(s, (list, tuple)):
                raise ConfigError(
                    f"expected a list of speeds, got {s!r}",
                    key="calibration.sweep_velocities_rad_s",
                    source=source,
                )
            d["sweep_velocities_rad_s"] = tuple(s)
        return dataclass_from_mapping(cls, d, cls.SECTION, source)


@dataclass(frozen=True)
class MotionLimits:
    """The limits the excitation must honour (from the ``safety:`` section).

    Attributes:
        rom_min_rad: Lowest commanded angle (rad).
        rom_max_rad: Highest commanded angle (rad).
        rom_margin_rad: Measured angle beyond the ROM by more than this aborts (rad).
        max_velocity_rad_s: |measured velocity| above this aborts (rad/s).
        max_current_a: Current command clamp (A); the excitation's predicted peak must stay
            below 80 % of it.
        max_tracking_error_rad: |theta_ref - theta| above this aborts (rad).
    """

    rom_min_rad: float
    rom_max_rad: float
    rom_margin_rad: float
    max_velocity_rad_s: float
    max_current_a: float
    max_tracking_error_rad: float = 0.25
    tpdo_timeout_s: float = 0.05
    """No fresh sample for this long aborts (s): ``safety.tpdo_timeout_s``, the same watchdog as
    ``hil run``'s supervisor; a single late or lost sample is tolerated, as there."""

    REQUIRED = ("rom_min_rad", "rom_max_rad", "max_velocity_rad_s", "max_current_a")
    """Keys that must be written explicitly in the config's ``safety:`` section to calibrate."""

    def __post_init__(self) -> None:
        for name in (
            "rom_min_rad",
            "rom_max_rad",
            "rom_margin_rad",
            "max_velocity_rad_s",
            "max_current_a",
            "max_tracking_error_rad",
        ):
            v.finite(f"safety.{name}", getattr(self, name))
        if not self.rom_max_rad - self.rom_min_rad >= 0.3:
            raise ConfigError(
                "the ROM must span at least 0.3 rad to calibrate",
                key="safety.rom_max_rad",
                allowed=f">= {self.rom_min_rad + 0.3:g} rad",
            )
        v.positive("safety.max_velocity_rad_s", self.max_velocity_rad_s, "rad/s")
        v.positive("safety.max_current_a", self.max_current_a, "A")
        v.positive("safety.max_tracking_error_rad", self.max_tracking_error_rad, "rad")
        v.non_negative("safety.rom_margin_rad", self.rom_margin_rad, "rad")
        v.positive("safety.tpdo_timeout_s", self.tpdo_timeout_s, "s")

    @classmethod
    def from_safety_section(cls, data: Any, *, source: str | None = None) -> MotionLimits:
        """From the raw ``safety:`` mapping, parsed by :class:`hil.config.safety_limits.SafetyLimits`.

        Raises:
            CalibrationRefused: One of :attr:`REQUIRED` is not written explicitly (defaults are
                not good enough to move a robot: the ROM must be this robot's).
            ConfigError: The section is invalid.
        """
        from hil.config.safety_limits import SafetyLimits

        raw = dict(data or {})
        missing = [k for k in cls.REQUIRED if k not in raw]
        if missing:
            raise CalibrationRefused(
                f"{source or 'config'}: safety limits missing: {', '.join('safety.' + k for k in missing)}; "
                "calibration moves the robot through its range and needs this robot's own limits written out"
            )
        s = SafetyLimits.from_mapping(raw, source=source)
        return cls(
            s.rom_min_rad,
            s.rom_max_rad,
            s.rom_margin_rad,
            s.max_velocity_rad_s,
            s.max_current_a,
            s.max_tracking_error_rad,
            s.tpdo_timeout_s,
        )


# ---------------------------------------------------------------------------------------------
# Excitation
# ---------------------------------------------------------------------------------------------


@dataclass
class Excitation:
    """Reference trajectory sampled every ``dt_s``: arrays of equal length.

    Attributes:
        dt_s: Sample period (s).
        theta_rad, dtheta_rad_s, ddtheta_rad_s2: Reference angle, velocity, acceleration.
        phase: :class:`Phase` per sample.
        probe_slice: Samples of the arm-attached probe (start, stop).
    """

    dt_s: float
    theta_rad: np.ndarray
    dtheta_rad_s: np.ndarray
    ddtheta_rad_s2: np.ndarray
    phase: np.ndarray
    probe_slice: tuple[int, int] = (0, 0)

    @property
    def duration_s(self) -> float:
        """Length (s)."""
        return len(self.theta_rad) * self.dt_s


class _Builder:
    def __init__(self, dt_s: float, theta0: float) -> None:
        self.dt = dt_s
        self.theta = theta0
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []

    def n(self) -> int:
        return sum(len(p[0]) for p in self.parts)

    def hold(self, duration_s: float, phase: Phase = Phase.HOLD) -> None:
        k = max(1, int(round(duration_s / self.dt)))
        z = np.zeros(k)
        self.parts.append((np.full(k, self.theta), z, z.copy(), int(phase)))

    def move(self, target: float, v_max: float, a_max: float, phase: Phase) -> None:
        """Trapezoidal-velocity move to ``target`` (cruise at ``v_max``, ramps at ``a_max``)."""
        d = target - self.theta
        dist = abs(d)
        if dist < 1e-9:
            return
        s = math.copysign(1.0, d)
        t_acc = v_max / a_max
        if a_max * t_acc * t_acc > dist:  # triangular
            t_acc = math.sqrt(dist / a_max)
            v_peak = a_max * t_acc
            t_cruise = 0.0
        else:
            v_peak = v_max
            t_cruise = (dist - a_max * t_acc * t_acc) / v_max
        total = 2 * t_acc + t_cruise
        t = np.arange(1, int(math.ceil(total / self.dt)) + 1) * self.dt
        t = np.minimum(t, total)
        acc = np.where(t < t_acc, a_max, np.where(t < t_acc + t_cruise, 0.0, -a_max))
        vel = np.where(
            t < t_acc,
            a_max * t,
            np.where(t < t_acc + t_cruise, v_peak, v_peak - a_max * (t - t_acc - t_cruise)),
        )
        vel = np.maximum(vel, 0.0)
        pos = np.where(
            t < t_acc,
            0.5 * a_max * t * t,
            np.where(
                t < t_acc + t_cruise,
                0.5 * a_max * t_acc**2 + v_peak * (t - t_acc),
                dist - 0.5 * a_max * (total - t) ** 2,
            ),
        )
        self.parts.append((self.theta + s * pos, s * vel, s * acc, int(phase)))
        self.theta = target

    def chirp(self, centre: float, cfg: ExcitationConfig, phase: Phase) -> None:
        """Linear chirp f0 -> f1 with acceleration amplitude ``chirp_accel_rad_s2`` (capped in angle)."""
        if cfg.chirp_duration_s <= 0.0:
            return
        T = cfg.chirp_duration_s
        t = np.arange(int(round(T / self.dt))) * self.dt
        f = cfg.chirp_f0_hz + (cfg.chirp_f1_hz - cfg.chirp_f0_hz) * t / T
        phi = 2 * math.pi * (cfg.chirp_f0_hz * t + 0.5 * (cfg.chirp_f1_hz - cfg.chirp_f0_hz) * t * t / T)
        raw = cfg.chirp_accel_rad_s2 / (2 * math.pi * f) ** 2
        # A smooth minimum of the angle cap and the constant-acceleration amplitude: a hard
        # min() has a kink that puts a velocity step into the reference.
        cap = cfg.chirp_amplitude_max_rad
        amp = 1.0 / np.sqrt(1.0 / cap**2 + 1.0 / raw**2)
        fade = np.minimum(1.0, np.minimum(t, T - t) / min(1.0, T / 4))
        fade = 0.5 - 0.5 * np.cos(math.pi * np.clip(fade, 0.0, 1.0))
        pos = centre + amp * fade * np.sin(phi)
        vel = np.gradient(pos, self.dt)
        acc = np.gradient(vel, self.dt)
        self.parts.append((pos, vel, acc, int(phase)))
        self.theta = float(pos[-1])

    def build(self) -> Excitation:
        th = np.concatenate([p[0] for p in self.parts])
        return Excitation(
            dt_s=self.dt,
            theta_rad=th,
            dtheta_rad_s=np.concatenate([p[1] for p in self.parts]),
            ddtheta_rad_s2=np.concatenate([p[2] for p in self.parts]),
            phase=np.concatenate([np.full(len(p[0]), p[3], dtype=np.int8) for p in self.parts]),
        )


ROM_START_TOLERANCE_RAD = 0.01
"""A start angle this close outside the ROM is accepted (rad). A robot at rest on its end stop,
with the ROM's lower bound at that stop, reads a few encoder counts either side of the bound
(and the stop gives a little); the first move is into the ROM anyway."""


def build_excitation(
    theta0_rad: float,
    limits: MotionLimits,
    cfg: ExcitationConfig,
    *,
    dt_s: float = 0.001,
    probe_only: bool = False,
) -> Excitation:
    """The whole reference trajectory, starting at the measured angle ``theta0_rad``.

    Raises:
        CalibrationRefused: The start angle is outside the ROM, or the excitation would need a
            velocity above 80 % of the limit.
    """
    lo = limits.rom_min_rad + cfg.sweep_margin_rad
    hi = limits.rom_max_rad - cfg.sweep_margin_rad
    tol = ROM_START_TOLERANCE_RAD
    if not limits.rom_min_rad - tol <= theta0_rad <= limits.rom_max_rad + tol:
        raise CalibrationRefused(
            f"the arm is at {theta0_rad:.4f} rad, outside the ROM [{limits.rom_min_rad:g}, {limits.rom_max_rad:g}] rad "
            f"(+-{tol:g} rad): move it inside by hand (drive disabled) first"
        )
    vmax = max(max(cfg.sweep_velocities_rad_s), cfg.gravity_velocity_rad_s, cfg.probe_velocity_rad_s)
    if vmax > 0.8 * limits.max_velocity_rad_s:
        raise CalibrationRefused(
            f"calibration speeds up to {vmax:g} rad/s exceed 80 % of safety.max_velocity_rad_s "
            f"({limits.max_velocity_rad_s:g}); lower calibration.sweep_velocities_rad_s"
        )
    a = cfg.ramp_accel_rad_s2
    b = _Builder(dt_s, theta0_rad)
    b.hold(0.3)
    # 1. probe around the start (clipped into the sweep range)
    pc = min(max(theta0_rad, lo + cfg.probe_amplitude_rad), hi - cfg.probe_amplitude_rad)
    b.move(pc, cfg.probe_velocity_rad_s * 2, a, Phase.MOVE)
    start = b.n()
    b.move(pc + cfg.probe_amplitude_rad, cfg.probe_velocity_rad_s, a, Phase.PROBE)
    b.move(pc - cfg.probe_amplitude_rad, cfg.probe_velocity_rad_s, a, Phase.PROBE)
    b.move(pc, cfg.probe_velocity_rad_s, a, Phase.PROBE)
    probe = (start, b.n())
    if not probe_only:
        # 2. friction sweeps, 3. gravity sweep
        b.move(lo, 0.5, a, Phase.MOVE)
        b.hold(0.3)
        for s in sorted(cfg.sweep_velocities_rad_s):
            b.move(hi, s, a, Phase.FRICTION)
            b.hold(0.2)
            b.move(lo, s, a, Phase.FRICTION)
            b.hold(0.2)
        b.move(hi, cfg.gravity_velocity_rad_s, a, Phase.GRAVITY)
        b.hold(0.2)
        b.move(lo, cfg.gravity_velocity_rad_s, a, Phase.GRAVITY)
        b.hold(0.2)
        # 4. chirp around the centre
        centre = 0.5 * (lo + hi)
        b.move(centre, 0.5, a, Phase.MOVE)
        b.hold(0.3)
        room = min(centre - lo, hi - centre)
        c = cfg if cfg.chirp_amplitude_max_rad <= room else _replace(cfg, chirp_amplitude_max_rad=room)
        b.chirp(centre, c, Phase.CHIRP)
        b.move(centre, 0.3, a, Phase.MOVE)
    b.hold(0.3)
    exc = b.build()
    exc.probe_slice = probe
    # the start (where the arm already is) may lie within ROM_START_TOLERANCE_RAD outside
    if (
        exc.theta_rad.min() < min(limits.rom_min_rad, theta0_rad) - 1e-9
        or exc.theta_rad.max() > max(limits.rom_max_rad, theta0_rad) + 1e-9
    ):
        raise CalibrationRefused("internal: the excitation leaves the ROM")  # cannot happen by construction
    return exc


def _replace(cfg: ExcitationConfig, **kw: Any) -> ExcitationConfig:
    from dataclasses import replace

    return replace(cfg, **kw)


def predicted_peak_current_a(exc: Excitation, nominal: RobotParams) -> float:
    """Largest |current| the nominal robot-only model needs for the reference (A)."""
    tau = (
        nominal.j_kgm2 * exc.ddtheta_rad_s2
        + nominal.b_nms_per_rad * exc.dtheta_rad_s
        + nominal.f_s_nm * np.sign(exc.dtheta_rad_s)
        + nominal.g_r_nm * np.cos(exc.theta_rad)
    )
    return float(np.max(np.abs(tau)) / nominal.k_t_nm_per_a)


# ---------------------------------------------------------------------------------------------
# Running an experiment
# ---------------------------------------------------------------------------------------------


class JointIO(Protocol):
    """One closed-loop sample exchange with the robot: apply a current, get the measurement."""

    def exchange(self, current_a: float) -> tuple[float, float, float]:
        """Apply ``current_a`` (A) for one period; return (theta_rad, dtheta_rad_s, current_meas_a)."""
        ...

    def safe_stop(self) -> None:
        """Bring the robot to a safe state after an abort (zero command / drive quick stop)."""
        ...


class PlantIO:
    """The in-process plant as a :class:`JointIO`, with a quantised encoder and current noise.

    Args:
        plant: An :class:`hil.core.plant.ElbowPlant` (robot + whatever is attached).
        dt_s: Period (s).
        counts_per_joint_rev: Encoder resolution at the joint (counts per joint turn).
        current_noise_a: Standard deviation of the current measurement noise (A).
        seed: Noise seed.
    """

    def __init__(
        self,
        plant: Any,
        dt_s: float = 0.001,
        *,
        counts_per_joint_rev: int = 3200 * 13,
        current_noise_a: float = 0.01,
        seed: int = 1,
    ) -> None:
        import random

        self.plant = plant
        self.dt_s = dt_s
        self._q = 2 * math.pi / counts_per_joint_rev
        self._noise = current_noise_a
        self._rng = random.Random(seed)
        self.stopped = False

    def exchange(self, current_a: float) -> tuple[float, float, float]:
        p = self.plant
        p.step_current(current_a, self.dt_s)
        th = round(p.theta_rad / self._q) * self._q
        return th, p.dtheta_rad_s, current_a + self._rng.gauss(0.0, self._noise)

    def safe_stop(self) -> None:
        self.stopped = True


@dataclass
class Recording:
    """Measured samples of one experiment (arrays of equal length, one per period)."""

    dt_s: float
    theta_rad: np.ndarray
    dtheta_rad_s: np.ndarray
    current_a: np.ndarray
    current_cmd_a: np.ndarray
    theta_ref_rad: np.ndarray
    phase: np.ndarray
    label: str = ""
    valid: np.ndarray | None = None
    """Per sample: True where it came on time, one new sample per period (real time: a late
    SYNC, a missing or a doubled sample is False). The fit keeps a filter window clear of every
    False sample. None: all valid (lockstep, or an old recording)."""


def _near_invalid(rec: Recording, half: int) -> np.ndarray:
    """True within ``half`` samples of an invalid one (all False when every sample is valid)."""
    n = len(rec.theta_rad)
    if rec.valid is None or bool(np.all(rec.valid)):
        return np.zeros(n, dtype=bool)
    bad = (~np.asarray(rec.valid, dtype=bool)).astype(float)
    return np.convolve(bad, np.ones(2 * half + 1), mode="same") > 0


class ExperimentRunner:
    """Tracks an :class:`Excitation` with a PD loop plus nominal feed-forward, within limits.

    Args:
        io: The robot (:class:`PlantIO`, or the drive adapter of :mod:`hil.commissioning.calibrate`).
        nominal: Nominal robot parameters (feed-forward and the arm check).
        limits: Motion limits (checked every tick).
        cfg: Excitation settings (controller bandwidth, arm check tolerances).
        estop: Called every tick; returns True to abort at once (an e-stop button, SIGINT).
        saturation_ticks: Consecutive ticks at the current clamp that abort.
    """

    def __init__(
        self,
        io: JointIO,
        nominal: RobotParams,
        limits: MotionLimits,
        cfg: ExcitationConfig,
        *,
        estop: Callable[[], bool] | None = None,
        saturation_ticks: int = 100,
    ) -> None:
        self.io = io
        self.nominal = nominal
        self.limits = limits
        self.cfg = cfg
        self.estop = estop or (lambda: False)
        self.saturation_ticks = saturation_ticks
        m = nominal.j_kgm2 / nominal.k_t_nm_per_a  # A per rad/s^2
        w = 2 * math.pi * cfg.bandwidth_hz
        self.kp_a_per_rad = m * w * w
        self.kd_a_s_per_rad = 2 * 0.8 * m * w

    def run(
        self, exc: Excitation, theta0_rad: float, dtheta0_rad_s: float = 0.0, label: str = ""
    ) -> Recording:
        """Run the excitation; return the recording.

        Raises:
            CalibrationRefused: The nominal model predicts a peak current above 80 % of the limit.
            CalibrationAborted: A limit tripped (after :meth:`JointIO.safe_stop`).
        """
        peak = predicted_peak_current_a(exc, self.nominal)
        lim = self.limits
        if peak > 0.8 * lim.max_current_a:
            raise CalibrationRefused(
                f"the excitation needs about {peak:.2f} A on the nominal model, above 80 % of safety.max_current_a "
                f"({lim.max_current_a:g} A); lower calibration.chirp_accel_rad_s2 / sweep speeds"
            )
        n = len(exc.theta_rad)
        th_m = np.empty(n)
        w_m = np.empty(n)
        i_m = np.empty(n)
        i_c = np.empty(n)
        ok_m = np.ones(n, dtype=bool)
        nom = self.nominal
        jk, bk, fk, gk = (
            nom.j_kgm2 / nom.k_t_nm_per_a,
            nom.b_nms_per_rad / nom.k_t_nm_per_a,
            nom.f_s_nm / nom.k_t_nm_per_a,
            nom.g_r_nm / nom.k_t_nm_per_a,
        )
        kp, kd = self.kp_a_per_rad, self.kd_a_s_per_rad
        imax = lim.max_current_a
        lo, hi = lim.rom_min_rad - lim.rom_margin_rad, lim.rom_max_rad + lim.rom_margin_rad
        vmax, emax = lim.max_velocity_rad_s, lim.max_tracking_error_rad
        th_r, w_r, a_r = exc.theta_rad.tolist(), exc.dtheta_rad_s.tolist(), exc.ddtheta_rad_s2.tolist()
        theta, dtheta = theta0_rad, dtheta0_rad_s
        resync = getattr(self.io, "resync", None)
        if resync is not None:  # the set-up before this run was a deliberate pause, not a stall
            resync()
        sat = 0
        cos, tanh, isfinite = math.cos, math.tanh, math.isfinite
        for k in range(n):
            reason = ""
            if not (isfinite(theta) and isfinite(dtheta)):
                reason = f"non-finite sample (theta {theta!r}, dtheta {dtheta!r})"
            elif not lo <= theta <= hi:
                reason = f"angle {theta:.3f} rad outside ROM + margin [{lo:g}, {hi:g}]"
            elif abs(dtheta) > vmax:
                reason = f"velocity {dtheta:.2f} rad/s above {vmax:g}"
            elif abs(th_r[k] - theta) > emax:
                reason = f"tracking error {th_r[k] - theta:.3f} rad above {emax:g}"
            elif sat >= self.saturation_ticks:
                reason = f"current at the {imax:g} A clamp for {sat} ticks"
            elif self.estop():
                reason = "e-stop"
            if reason:
                self.io.safe_stop()
                raise CalibrationAborted(
                    f"calibration aborted at t = {k * exc.dt_s:.2f} s ({label}): {reason}"
                )
            i = (
                jk * a_r[k]
                + bk * w_r[k]
                + fk * tanh(w_r[k] / 0.01)
                + gk * cos(th_r[k])
                + kp * (th_r[k] - theta)
                + kd * (w_r[k] - dtheta)
            )
            if i > imax:
                i, sat = imax, sat + 1
            elif i < -imax:
                i, sat = -imax, sat + 1
            else:
                sat = 0
            theta, dtheta, i_meas = self.io.exchange(i)
            th_m[k], w_m[k], i_m[k], i_c[k] = theta, dtheta, i_meas, i
            ok_m[k] = getattr(self.io, "regular", True)  # the drive adapter says if it came on time
        if not np.all(np.isfinite(i_m)):
            self.io.safe_stop()
            raise CalibrationAborted(f"non-finite current measurement ({label})")
        return Recording(exc.dt_s, th_m, w_m, i_m, i_c, exc.theta_rad.copy(), exc.phase.copy(), label, ok_m)

    def check_no_arm(self, rec: Recording, exc: Excitation) -> float:
        """The probe's gravity check; returns the unexplained torque (Nm).

        The up and down passes of the probe sweep are compared at equal angles: their mean
        current has no friction in it, so k_t * mean - g_r cos(theta) is what the robot-only
        model does not explain.

        Raises:
            CalibrationRefused: The unexplained torque exceeds the bound (an arm is attached?).
        """
        a, b = exc.probe_slice
        nom = self.nominal
        th = _sg(rec.theta_rad[a:b], rec.dt_s, self.cfg.sg_window_s)[0]
        cur = _sg(rec.current_a[a:b], rec.dt_s, self.cfg.sg_window_s)[0]
        vel = exc.dtheta_rad_s[a:b]
        acc = exc.ddtheta_rad_s2[a:b]
        steady = np.abs(acc) < 1e-9
        sub = Recording(
            rec.dt_s,
            rec.theta_rad[a:b],
            rec.dtheta_rad_s[a:b],
            rec.current_a[a:b],
            rec.current_cmd_a[a:b],
            rec.theta_ref_rad[a:b],
            rec.phase[a:b],
            rec.label,
            None if rec.valid is None else rec.valid[a:b],
        )
        steady &= ~_near_invalid(sub, max(3, int(round(self.cfg.sg_window_s / rec.dt_s / 2))))
        up = steady & (vel > 0.5 * self.cfg.probe_velocity_rad_s)
        down = steady & (vel < -0.5 * self.cfg.probe_velocity_rad_s)
        if up.sum() < 20 or down.sum() < 20:
            raise CalibrationRefused("probe: not enough steady samples to check for an attached arm")
        grid = np.linspace(max(th[up].min(), th[down].min()), min(th[up].max(), th[down].max()), 15)
        iu = np.interp(grid, *_sorted(th[up], cur[up]))
        idn = np.interp(grid, *_sorted(th[down], cur[down]))
        tau = nom.k_t_nm_per_a * 0.5 * (iu + idn)
        resid = float(np.max(np.abs(tau - nom.g_r_nm * np.cos(grid))))
        bound = self.cfg.arm_check_tolerance_nm + self.cfg.arm_check_rel * nom.g_r_nm
        if resid > bound:
            raise CalibrationRefused(
                f"a reaction torque of {resid:.2f} Nm that the robot-only model does not explain (bound {bound:.2f} Nm): "
                "is a patient's arm or another load attached? Remove it and run again (or correct robot.g_r_nm / "
                "k_t_nm_per_a if the nominal values are far off)"
            )
        return resid


def _sorted(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    o = np.argsort(x)
    return x[o], y[o]


# ---------------------------------------------------------------------------------------------
# Fit
# ---------------------------------------------------------------------------------------------


def _sg_kernels(half: int, order: int, dt: float) -> np.ndarray:
    """Savitzky-Golay convolution kernels for derivatives 0..2 (rows)."""
    x = np.arange(-half, half + 1, dtype=float)
    A = np.vander(x, order + 1, increasing=True)
    pinv = np.linalg.pinv(A)  # (order+1, window)
    return np.vstack([pinv[0], pinv[1] / dt, 2.0 * pinv[2] / dt**2])


def _sg(
    y: np.ndarray, dt: float, window_s: float, order: int = 3
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-phase Savitzky-Golay value, first and second derivative (edges: nearest valid)."""
    half = max(order, int(round(window_s / dt / 2)))
    if len(y) < 2 * half + 1:
        raise ConfigError(
            f"recording too short ({len(y)} samples) for the {2 * half + 1}-sample filter",
            key="calibration.sg_window_s",
        )
    k = _sg_kernels(half, order, dt)
    out = []
    for row in k:
        # correlation with the kernel = convolution with the reversed kernel
        full = np.convolve(y, row[::-1], mode="same")
        full[:half] = full[half]
        full[-half:] = full[-half - 1]
        out.append(full)
    return out[0], out[1], out[2]


PER_AMPERE_NAMES = ("j_over_kt", "b_over_kt", "fs_over_kt", "g_over_kt")


@dataclass(frozen=True)
class PerAmpereFit:
    """Least-squares result in per-ampere units (parameter / k_t).

    Attributes:
        values: [J/k_t (A s^2/rad), B/k_t (A s/rad), F_S/k_t (A), g_r/k_t (A)].
        cov: 4x4 covariance (autocorrelation-inflated).
        n_samples: Samples used.
        n_effective: Effective independent samples (lag-1 autocorrelation).
        residual_rms_a: RMS of the current residual (A).
        condition: Condition number of the scaled regressor matrix.
    """

    values: np.ndarray
    cov: np.ndarray
    n_samples: int
    n_effective: float
    residual_rms_a: float
    condition: float

    def std(self) -> np.ndarray:
        """Standard deviations of :attr:`values`."""
        return np.sqrt(np.diag(self.cov))


def regressors(
    rec: Recording, cfg: ExcitationConfig, *, trim_s: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) for the fit: X = [ddtheta, dtheta, sign(dtheta), cos(theta)], y = current (A).

    Only samples with |dtheta| > v_min are used; the first and last ``trim_s`` are dropped.
    """
    th, w, a = _sg(rec.theta_rad, rec.dt_s, cfg.sg_window_s)
    cur = _sg(rec.current_a, rec.dt_s, cfg.sg_window_s)[0]
    c = np.cos(th)
    cs = _sg(c, rec.dt_s, cfg.sg_window_s)[0]  # the same low-pass on every regressor
    sgs = np.sign(w)
    half = max(3, int(round(cfg.sg_window_s / rec.dt_s / 2)))
    # Keep a filter window clear of every reversal and stop: there the filtered current mixes
    # both friction signs (and stiction), which the model cannot represent.
    flips = np.zeros(len(w))
    flips[1:] = (np.diff(sgs) != 0) | (np.abs(w[1:]) <= cfg.v_min_rad_s)
    near = np.convolve(flips, np.ones(2 * half + 1), mode="same") > 0
    near |= _near_invalid(rec, half)  # late or missing samples (real time): their derivatives are wrong
    mask = (np.abs(w) > cfg.v_min_rad_s) & ~near
    trim = int(round(trim_s / rec.dt_s))
    mask[:trim] = False
    mask[len(mask) - trim :] = False
    X = np.column_stack([a, w, sgs, cs])[mask]
    return X, cur[mask]


def fit_per_ampere(recs: Sequence[Recording], cfg: ExcitationConfig) -> PerAmpereFit:
    """Joint least squares over one or more recordings of the same robot (numpy only).

    Raises:
        ConfigError: Too few usable samples, or the regressors are not excited (singular).
    """
    Xs, ys = zip(*(regressors(r, cfg) for r in recs), strict=True)
    X = np.vstack(Xs)
    y = np.concatenate(ys)
    n = len(y)
    if n < 200:
        raise ConfigError(f"only {n} usable samples: the experiments did not move enough", key="calibration")
    scale = np.linalg.norm(X, axis=0)
    if np.any(scale == 0):
        raise ConfigError(
            "a regressor is never excited (ddtheta, dtheta, sign or cos theta)", key="calibration"
        )
    Xn = X / scale
    sv = np.linalg.svd(Xn, compute_uv=False)
    cond = float(sv[0] / sv[-1])
    if cond > 1e6:
        raise ConfigError(
            f"the experiment does not separate the parameters (condition {cond:.3g})", key="calibration"
        )
    p, *_ = np.linalg.lstsq(Xn, y, rcond=None)
    r = y - Xn @ p
    rho = float(np.corrcoef(r[:-1], r[1:])[0, 1]) if n > 10 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    n_eff = n * (1 - rho) / (1 + rho)
    sigma2 = float(r @ r) / max(1.0, n - 4)
    cov_n = sigma2 * np.linalg.inv(Xn.T @ Xn) * (n / max(n_eff, 5.0))
    values = p / scale
    cov = cov_n / np.outer(scale, scale)
    return PerAmpereFit(values, cov, n, n_eff, float(math.sqrt(float(r @ r) / n)), cond)


@dataclass(frozen=True)
class Identified:
    """The robot's identified parameters with 95 % confidence half-widths.

    Attributes:
        params: :class:`RobotParams` (validated).
        ci95: Half-width of the 95 % interval per field name of RobotParams.
        kt_source: How the scale was fixed.
        per_ampere: The per-ampere fit(s) behind it.
        notes: Assumptions and cross-checks, for the report.
    """

    params: RobotParams
    ci95: dict[str, float]
    kt_source: KtSource
    per_ampere: tuple[PerAmpereFit, ...]
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "robot": self.params.to_dict(),
            "ci95": dict(self.ci95),
            "kt_source": self.kt_source.value,
            "notes": list(self.notes),
            "per_ampere": [
                {
                    "values": dict(zip(PER_AMPERE_NAMES, f.values.tolist(), strict=True)),
                    "std": dict(zip(PER_AMPERE_NAMES, f.std().tolist(), strict=True)),
                    "n_samples": f.n_samples,
                    "n_effective": f.n_effective,
                    "residual_rms_a": f.residual_rms_a,
                    "condition": f.condition,
                }
                for f in self.per_ampere
            ],
        }


_FIELDS = ("j_kgm2", "b_nms_per_rad", "f_s_nm", "g_r_nm")


def scale_known_kt(fit: PerAmpereFit, k_t_nm_per_a: float, k_t_rel_uncertainty: float = 0.0) -> Identified:
    """Absolute parameters from a per-ampere fit and a k_t taken as known.

    Args:
        fit: The robot-only fit.
        k_t_nm_per_a: Joint torque constant (Nm/A), e.g. 0x3001:05 x gear ratio x efficiency.
        k_t_rel_uncertainty: Relative 1-sigma uncertainty of that k_t (e.g. 0.05).

    Raises:
        ConfigError: k_t not positive, or the results are not physical.
    """
    v.positive("calibration.k_t_nm_per_a", k_t_nm_per_a, "Nm/A")
    v.non_negative("calibration.k_t_rel_uncertainty", k_t_rel_uncertainty)
    vals = fit.values * k_t_nm_per_a
    std = fit.std() * k_t_nm_per_a
    # Combined relative variance: fit + k_t (independent).
    tot = np.sqrt(std**2 + (vals * k_t_rel_uncertainty) ** 2)
    params = _robot(vals, k_t_nm_per_a)
    ci = {f: 1.96 * float(s) for f, s in zip(_FIELDS, tot, strict=True)}
    ci["k_t_nm_per_a"] = 1.96 * k_t_nm_per_a * k_t_rel_uncertainty
    note = (
        f"k_t = {k_t_nm_per_a:.5g} Nm/A taken as known (relative 1-sigma {k_t_rel_uncertainty:g}); every other "
        "value scales with it"
    )
    return Identified(params, ci, KtSource.KNOWN, (fit,), (note,))


def scale_test_mass(
    fit_robot: PerAmpereFit,
    fit_mass: PerAmpereFit,
    *,
    mass_kg: float,
    radius_m: float,
    mass_inertia_kgm2: float | None = None,
) -> Identified:
    """Absolute parameters from a robot-only fit and a fit with a known test mass.

    Args:
        fit_robot: Fit without the mass.
        fit_mass: Fit with the mass clamped at ``radius_m`` (same excitation).
        mass_kg: Test mass (kg).
        radius_m: Distance of its centre of mass from the joint axis (m).
        mass_inertia_kgm2: Its inertia about the joint, if known (default: point mass m r^2),
            used only for the cross-check.

    Raises:
        ConfigError: Bad mass/radius, or the gravity coefficient did not grow (mass not attached?).
    """
    v.positive("calibration.test_mass_kg", mass_kg, "kg")
    v.positive("calibration.test_mass_radius_m", radius_m, "m")
    dg_nm = mass_kg * GRAVITY_M_S2 * radius_m
    g1, g2 = fit_robot.values[3], fit_mass.values[3]
    s1, s2 = fit_robot.std()[3], fit_mass.std()[3]
    diff = g2 - g1
    sdiff = math.hypot(s1, s2)
    if diff <= 5 * sdiff or diff <= 0:
        raise ConfigError(
            f"the gravity term grew by {diff:.4g} A (+-{sdiff:.2g}) with the test mass: was it attached? "
            f"(expected about {dg_nm:.3g} Nm / k_t)",
            key="calibration.test_mass_kg",
        )
    k_t = dg_nm / diff
    k_rel = sdiff / diff
    vals = fit_robot.values * k_t
    std = np.sqrt((fit_robot.std() * k_t) ** 2 + (vals * k_rel) ** 2)
    params = _robot(vals, k_t)
    ci = {f: 1.96 * float(s) for f, s in zip(_FIELDS, std, strict=True)}
    ci["k_t_nm_per_a"] = 1.96 * k_t * k_rel
    j_add = mass_kg * radius_m**2 if mass_inertia_kgm2 is None else mass_inertia_kgm2
    dj = (fit_mass.values[0] - fit_robot.values[0]) * k_t
    notes = (
        f"k_t from a test mass {mass_kg:g} kg at {radius_m:g} m: m g r = {dg_nm:.4g} Nm, "
        f"gravity term +{diff:.5g} A -> k_t = {k_t:.5g} Nm/A (+-{1.96 * k_t * k_rel:.2g}, 95 %)",
        f"cross-check: inertia grew by {dj:.4g} kg m^2 with the mass, expected {j_add:.4g} kg m^2 "
        f"({'point mass m r^2' if mass_inertia_kgm2 is None else 'given'})",
    )
    return Identified(params, ci, KtSource.TEST_MASS, (fit_robot, fit_mass), notes)


def with_added_load(nominal: RobotParams, *, mass_kg: float, radius_m: float) -> RobotParams:
    """Nominal model with a test mass clamped on (point mass: + m r^2, + m g r).

    Used for the feed-forward and the load check of the test-mass run, so the known mass is not
    mistaken for an attached arm.
    """
    v.positive("calibration.test_mass_kg", mass_kg, "kg")
    v.positive("calibration.test_mass_radius_m", radius_m, "m")
    from dataclasses import replace

    return replace(
        nominal,
        j_kgm2=nominal.j_kgm2 + mass_kg * radius_m**2,
        g_r_nm=nominal.g_r_nm + mass_kg * GRAVITY_M_S2 * radius_m,
    )


def _robot(vals: np.ndarray, k_t: float) -> RobotParams:
    j, b, f, g = (float(x) for x in vals)
    if j <= 0:
        raise ConfigError(
            f"identified inertia {j:.4g} kg m^2 is not positive: the chirp did not excite it",
            key="robot.j_kgm2",
        )
    return RobotParams(
        j_kgm2=j, k_t_nm_per_a=float(k_t), b_nms_per_rad=max(b, 0.0), f_s_nm=max(f, 0.0), g_r_nm=max(g, 0.0)
    )


def check_plausible(ident: Identified, nominal: RobotParams, factor: float) -> list[str]:
    """Fields outside [nominal / factor, nominal * factor] (friction terms below 0.05 Nm ignored)."""
    bad = []
    for name in ("j_kgm2", "k_t_nm_per_a", "b_nms_per_rad", "f_s_nm", "g_r_nm"):
        got, nom = getattr(ident.params, name), getattr(nominal, name)
        if nom <= 0.05 and got <= 0.05 * factor:
            continue
        if not (nom / factor <= got <= nom * factor):
            bad.append(f"{name} = {got:.4g} (nominal {nom:.4g})")
    return bad


# ---------------------------------------------------------------------------------------------
# Whole procedure on a JointIO
# ---------------------------------------------------------------------------------------------


@dataclass
class CalibrationRun:
    """Everything one procedure produced (for plots and the report)."""

    excitation: Excitation
    recordings: list[Recording] = field(default_factory=list)
    probe_residual_nm: list[float] = field(default_factory=list)


def run_procedure(
    io: JointIO,
    theta0_rad: float,
    nominal: RobotParams,
    limits: MotionLimits,
    cfg: ExcitationConfig,
    *,
    label: str,
    estop: Callable[[], bool] | None = None,
    dt_s: float = 0.001,
    check_arm: bool = True,
) -> tuple[Recording, Excitation, float]:
    """Probe (arm check) then the full excitation, as one continuous motion.

    Returns:
        (recording, excitation, probe residual Nm).

    Raises:
        CalibrationRefused: The probe finds an attached load (after stopping), or limits refuse.
        CalibrationAborted: A limit tripped.
    """
    runner = ExperimentRunner(io, nominal, limits, cfg, estop=estop)
    probe = build_excitation(theta0_rad, limits, cfg, dt_s=dt_s, probe_only=True)
    rec_p = runner.run(probe, theta0_rad, label=f"{label} probe")
    resid = float("nan")
    if check_arm:
        try:
            resid = runner.check_no_arm(rec_p, probe)
        except CalibrationRefused:
            io.safe_stop()
            raise
    th = float(rec_p.theta_rad[-1])
    w = float(rec_p.dtheta_rad_s[-1])
    exc = build_excitation(th, limits, cfg, dt_s=dt_s)
    rec = runner.run(exc, th, w, label=label)
    return rec, exc, resid


__all__ = [
    "CalibrationAborted",
    "CalibrationRefused",
    "Excitation",
    "ExcitationConfig",
    "ExperimentRunner",
    "Identified",
    "JointIO",
    "KtSource",
    "MotionLimits",
    "PerAmpereFit",
    "Phase",
    "PlantIO",
    "ROM_START_TOLERANCE_RAD",
    "Recording",
    "build_excitation",
    "check_plausible",
    "fit_per_ampere",
    "predicted_peak_current_a",
    "run_procedure",
    "scale_known_kt",
    "scale_test_mass",
    "with_added_load",
]
