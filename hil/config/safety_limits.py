"""The ``safety:`` config section (:class:`SafetyLimits`): every limit and watchdog threshold.

A config type: built and checked by the loader (:mod:`hil.config.loader`), used by the
supervisor (:mod:`hil.service.safety`, which re-exports it) and the plausibility check.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Final

from hil.core import validate as v
from hil.core.safety_reasons import Reason
from hil.errors import ConfigError

DIVERGENCE_ACTIONS: Final = ("fault", "stop", "warn")
"""What ``on_estimator_divergence`` may say."""

MAX_OSC_REVERSALS: Final = 64
"""The most ``osc_max_reversals`` may be: the supervisor keeps that many reversal times."""


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The ``safety:`` config section: every limit and watchdog threshold, in SI units.

    Attributes:
        rom_min_rad: Lowest angle the exercise may command (rad).
        rom_max_rad: Highest angle the exercise may command (rad).
        rom_margin_rad: Measured angle beyond the ROM by more than this -> FAULT (rad).
        max_velocity_rad_s: |measured velocity| above this while powered -> FAULT (rad/s); a plan
            whose peak is not below it is refused. 2.8: above the identification plan's 2.5, under
            the fault matrix's 3.0 rad/s ceiling (docs/hazards.md), so that the watchdog acts first.
        max_torque_nm: Clamp on |target + offset| at the joint (Nm).
        max_current_a: Clamp on the current reference |target + offset| / k_t (A).
        fault_current_a: |measured current| above this for ``fault_current_s`` -> FAULT (A).
        fault_current_s: Duration the over-current must last (s).
        max_ff_nm: Clamp on |offset| (robot + human gravity feed-forward) (Nm).
        max_ff_rate_nm_s: Slew limit on the offset (Nm/s).
        max_tracking_error_rad: |theta_ref - theta| above this while powered -> FAULT (rad).
        tpdo_timeout_s: No fresh TPDO sample for this long -> FAULT (s); the watchdog period.
        max_overrun_streak: This many consecutive missed deadlines -> FAULT.
        enable_timeout_s: Drive not ENABLED this long after the request -> FAULT (s).
        enable_ramp_s: Gravity offset ramp-in after enabling (s).
        stop_ramp_s: Command ramp-out in STOPPING, after the arm was lowered (s).
        rest_rad: Angle the arm is lowered to in STOPPING before the ramp-out (rad); None =
            ``rom_min_rad``. Must lie inside the ROM.
        stop_speed_rad_s: Mean speed of that lowering (rad/s).
        stop_timeout_s: Lowering longer than this -> ramp out where the arm is (s).
        start_max_velocity_rad_s: Enabling is refused while |velocity| exceeds this (rad/s): the
            hold angle is seeded from the present state, which must be at rest.
        disable_timeout_s: Drive not disabled this long after the stop ramp -> FAULT (s).
        on_estimator_divergence: ``fault``, ``stop`` (orderly STOPPING) or ``warn`` (the
            feed-forward alone drops it) when the feed-forward's estimator diverges while powered.
        stale_feedback_s: While powered, a tick without a fresh sample commands a bounded hold
            (gravity at the last measured angle, the PID torque decaying to zero, no feedback on
            extrapolated state); no fresh sample for this long -> FAULT (quick stop) (s).
        max_feedback_lag_s: SYNCs unanswered by a sample (counted by the driver since the last
            re-sync) x period above this while powered -> FAULT: late feedback (s).
        max_current_slew_a_s: Slew limit on the total current command |d(target + offset)/dt|/k_t
            (A/s).
        osc_current_a: A reversal of the PID current (target / k_t) counts for the oscillation
            watchdog when it swings from above +this to below -this or back (A).
        osc_window_s: ``osc_max_reversals`` such reversals within this window -> FAULT (s).
        osc_max_reversals: See ``osc_window_s``.
        saturation_fault_s: The total current command clamped at its limit this long without a
            break -> FAULT (s).
        plausibility_check: Check the drive's direction and scale against the robot model after
            each enable, before an exercise may start (:mod:`hil.service.plausibility`).
        plausibility_lift_rad: Size of the check's test move, toward the middle of the ROM (rad).
        plausibility_window_s: Hold window over which the hold torque is averaged (s).
        plausibility_ratio_min: Lowest accepted ratio of the commanded hold torque to the model's
            gravity (robot + human prior) at the held angle.
        plausibility_ratio_max: Highest accepted ratio (see ``plausibility_ratio_min``).
        plausibility_motion_tol: Accepted relative disagreement of the test move's position change
            and the integral of the drive's velocity (a wrong counts per revolution).
        plausibility_min_cos: Below this |cos theta| at the hold angle gravity says nothing about
            the drive's direction: the start is refused.
        plausibility_max_error_rad: |tracking error| during the test move above this -> the arm
            does not follow: FAULT (quick stop) (rad).
        holding_brake: A holding brake is fitted and wired to the drive's brake output (it
            engages whenever the power stage is off). Without one, a drive fault whose reaction
            switches the power stage off (encoder, overcurrent) lets the arm fall, and every
            message about it says that the arm is not held.
        brake_test: With ``holding_brake``: test the brake at every start-up of the drive (the
            motor pushes against the closed brake, drivers/cia402/braketest.py) and refuse to
            enable unless it held. Without a holding brake nothing is tested (and said).
        brake_test_factor: The brake must hold this times the heaviest expected gravity torque
            (robot ``g_r_nm`` + ``brake_test_patient_g_nm``, the forearm horizontal).
        brake_test_patient_g_nm: The heaviest patient's m_H g r_H the robot is used with (Nm);
            None: the patient prior ``estimators.g_h0_nm``.
        brake_test_duration_s: How long the full test torque is held (s).
        brake_test_max_motion_rad: The arm moving more than this against the closed brake fails
            the test (rad).
        current_envelope_margin: The current command is clamped at this times what the planned
            exercise needs (:func:`exercise_current_need_a`), and at ``max_current_a``.
        latency_lag_s: Sustained late feedback: while powered, ``latency_samples`` fresh samples
            in a row each arriving with the SYNC-to-TPDO lag (the driver's count x period) at or
            above this -> FAULT (s). A late link answers every SYNC, late, so the lag stays up
            while samples keep arriving; a stall of the host delays answers and then delivers
            them in a burst that brings the lag back down (``max_feedback_lag_s`` is the
            instantaneous limit, which a loaded host needs wide).
        latency_samples: See ``latency_lag_s``.

    Raises:
        ConfigError: A value is non-finite, out of its range, or the ROM is empty.
    """

    rom_min_rad: float = -0.6
    rom_max_rad: float = 1.3
    rom_margin_rad: float = 0.15
    max_velocity_rad_s: float = 2.8
    max_torque_nm: float = 12.0
    max_current_a: float = 8.0
    fault_current_a: float = 10.0
    fault_current_s: float = 0.05
    max_ff_nm: float = 8.0
    max_ff_rate_nm_s: float = 20.0
    max_tracking_error_rad: float = 0.25
    tpdo_timeout_s: float = 0.05
    max_overrun_streak: int = 100
    enable_timeout_s: float = 2.0
    enable_ramp_s: float = 0.5
    stop_ramp_s: float = 1.0
    rest_rad: float | None = None
    stop_speed_rad_s: float = 0.5
    stop_timeout_s: float = 10.0
    start_max_velocity_rad_s: float = 0.5
    disable_timeout_s: float = 1.0
    on_estimator_divergence: str = "stop"
    stale_feedback_s: float = 0.01
    max_feedback_lag_s: float = 0.01
    max_current_slew_a_s: float = 2000.0
    osc_current_a: float = 4.0
    osc_window_s: float = 0.5
    osc_max_reversals: int = 8
    saturation_fault_s: float = 0.1
    plausibility_check: bool = True
    plausibility_lift_rad: float = 0.1
    plausibility_window_s: float = 0.2
    plausibility_ratio_min: float = 0.62
    plausibility_ratio_max: float = 1.25
    plausibility_motion_tol: float = 0.2
    plausibility_min_cos: float = 0.3
    plausibility_max_error_rad: float = 0.06
    holding_brake: bool = False
    brake_test: bool = True
    brake_test_factor: float = 1.3
    brake_test_patient_g_nm: float | None = None
    brake_test_duration_s: float = 0.5
    brake_test_max_motion_rad: float = 0.005
    current_envelope_margin: float = 1.25
    latency_lag_s: float = 0.005
    latency_samples: int = 10

    def __post_init__(self) -> None:
        k = "safety."
        v.in_range(k + "rom_min_rad", self.rom_min_rad, -math.pi, math.pi, unit="rad")
        v.in_range(k + "rom_max_rad", self.rom_max_rad, -math.pi, math.pi, unit="rad")
        if not self.rom_max_rad > self.rom_min_rad:
            raise ConfigError(
                f"rom_max_rad {self.rom_max_rad:g} must be above rom_min_rad {self.rom_min_rad:g}",
                key=k + "rom_max_rad",
                allowed=f"({self.rom_min_rad:g}, pi] rad",
            )
        v.in_range(k + "rom_margin_rad", self.rom_margin_rad, 0.0, 1.0, unit="rad")
        v.in_range(k + "max_velocity_rad_s", self.max_velocity_rad_s, 0.0, 20.0, lo_open=True, unit="rad/s")
        v.in_range(k + "max_torque_nm", self.max_torque_nm, 0.0, 200.0, lo_open=True, unit="Nm")
        v.in_range(k + "max_current_a", self.max_current_a, 0.0, 100.0, lo_open=True, unit="A")
        v.in_range(k + "fault_current_a", self.fault_current_a, 0.0, 200.0, lo_open=True, unit="A")
        v.in_range(k + "fault_current_s", self.fault_current_s, 0.0, 10.0, unit="s")
        v.in_range(k + "max_ff_nm", self.max_ff_nm, 0.0, 100.0, unit="Nm")
        v.in_range(k + "max_ff_rate_nm_s", self.max_ff_rate_nm_s, 0.0, 1000.0, lo_open=True, unit="Nm/s")
        v.in_range(
            k + "max_tracking_error_rad", self.max_tracking_error_rad, 0.0, 2.0, lo_open=True, unit="rad"
        )
        v.in_range(k + "tpdo_timeout_s", self.tpdo_timeout_s, 0.0, 5.0, lo_open=True, unit="s")
        v.integer(k + "max_overrun_streak", self.max_overrun_streak, 1, 1_000_000)
        v.in_range(k + "enable_timeout_s", self.enable_timeout_s, 0.0, 60.0, lo_open=True, unit="s")
        v.in_range(k + "enable_ramp_s", self.enable_ramp_s, 0.0, 60.0, unit="s")
        v.in_range(k + "stop_ramp_s", self.stop_ramp_s, 0.0, 60.0, unit="s")
        if self.rest_rad is not None:
            v.in_range(k + "rest_rad", self.rest_rad, self.rom_min_rad, self.rom_max_rad, unit="rad")
        v.in_range(k + "stop_speed_rad_s", self.stop_speed_rad_s, 0.0, 5.0, lo_open=True, unit="rad/s")
        v.in_range(k + "stop_timeout_s", self.stop_timeout_s, 0.0, 600.0, lo_open=True, unit="s")
        v.in_range(
            k + "start_max_velocity_rad_s",
            self.start_max_velocity_rad_s,
            0.0,
            20.0,
            lo_open=True,
            unit="rad/s",
        )
        v.in_range(k + "disable_timeout_s", self.disable_timeout_s, 0.0, 60.0, lo_open=True, unit="s")
        v.one_of(k + "on_estimator_divergence", self.on_estimator_divergence, DIVERGENCE_ACTIONS)
        v.in_range(k + "stale_feedback_s", self.stale_feedback_s, 0.0, 1.0, lo_open=True, unit="s")
        v.in_range(k + "max_feedback_lag_s", self.max_feedback_lag_s, 0.0, 1.0, lo_open=True, unit="s")
        v.in_range(k + "max_current_slew_a_s", self.max_current_slew_a_s, 0.0, 1e6, lo_open=True, unit="A/s")
        v.in_range(k + "osc_current_a", self.osc_current_a, 0.0, 100.0, lo_open=True, unit="A")
        v.in_range(k + "osc_window_s", self.osc_window_s, 0.0, 10.0, lo_open=True, unit="s")
        v.integer(k + "osc_max_reversals", self.osc_max_reversals, 2, MAX_OSC_REVERSALS)
        v.in_range(k + "saturation_fault_s", self.saturation_fault_s, 0.0, 10.0, lo_open=True, unit="s")
        if not isinstance(self.plausibility_check, bool):
            raise ConfigError(
                f"must be true or false, got {self.plausibility_check!r}",
                key=k + "plausibility_check",
                allowed="true | false",
            )
        v.in_range(k + "plausibility_lift_rad", self.plausibility_lift_rad, 0.0, 0.5, unit="rad")
        v.in_range(k + "plausibility_window_s", self.plausibility_window_s, 0.0, 5.0, lo_open=True, unit="s")
        v.in_range(k + "plausibility_ratio_min", self.plausibility_ratio_min, 0.0, 1.0, lo_open=True)
        v.in_range(k + "plausibility_ratio_max", self.plausibility_ratio_max, 1.0, 10.0)
        v.in_range(k + "plausibility_motion_tol", self.plausibility_motion_tol, 0.0, 1.0, lo_open=True)
        v.in_range(k + "plausibility_min_cos", self.plausibility_min_cos, 0.0, 1.0)
        v.in_range(
            k + "plausibility_max_error_rad",
            self.plausibility_max_error_rad,
            0.0,
            1.0,
            lo_open=True,
            unit="rad",
        )
        if not isinstance(self.holding_brake, bool):
            raise ConfigError(
                f"must be true or false, got {self.holding_brake!r}",
                key=k + "holding_brake",
                allowed="true | false",
            )
        if not isinstance(self.brake_test, bool):
            raise ConfigError(
                f"must be true or false, got {self.brake_test!r}",
                key=k + "brake_test",
                allowed="true | false",
            )
        v.in_range(k + "brake_test_factor", self.brake_test_factor, 1.0, 5.0)
        if self.brake_test_patient_g_nm is not None:
            v.in_range(k + "brake_test_patient_g_nm", self.brake_test_patient_g_nm, 0.0, 50.0, unit="Nm")
        v.in_range(k + "brake_test_duration_s", self.brake_test_duration_s, 0.1, 10.0, unit="s")
        v.in_range(
            k + "brake_test_max_motion_rad",
            self.brake_test_max_motion_rad,
            0.0,
            0.1,
            lo_open=True,
            unit="rad",
        )
        v.in_range(k + "current_envelope_margin", self.current_envelope_margin, 1.0, 10.0)
        v.in_range(k + "latency_lag_s", self.latency_lag_s, 0.0, 1.0, lo_open=True, unit="s")
        v.integer(k + "latency_samples", self.latency_samples, 1, 100_000)
        if self.fault_current_a < self.max_current_a:
            raise ConfigError(
                f"fault_current_a {self.fault_current_a:g} is below max_current_a {self.max_current_a:g}",
                key=k + "fault_current_a",
                allowed=f">= max_current_a ({self.max_current_a:g} A)",
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str | None = None) -> SafetyLimits:
        """Build from the YAML ``safety:`` mapping; unknown keys are rejected.

        Raises:
            ConfigError: Unknown key or invalid value (names ``source`` and the key).
        """
        from hil.core.validate import dataclass_from_mapping

        return dataclass_from_mapping(cls, data, "safety", source)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (for snapshots and session headers)."""
        return asdict(self)

    @property
    def rest_angle_rad(self) -> float:
        """Where STOPPING lowers the arm (rad)."""
        return self.rom_min_rad if self.rest_rad is None else self.rest_rad

    def rom_refusal(self, low_rad: float, high_rad: float) -> Reason | None:
        """Check that an exercise range [low, high] lies inside the ROM.

        Returns:
            None if acceptable, else :attr:`Reason.REFUSED_ROM`.
        """
        if not (math.isfinite(low_rad) and math.isfinite(high_rad)):
            return Reason.REFUSED_ROM
        if low_rad < self.rom_min_rad or high_rad > self.rom_max_rad:
            return Reason.REFUSED_ROM
        return None

    def plan_refusal(self, traj: Any) -> str | None:
        """Why these limits would fault on the planned exercise ``traj``, with the number it
        exceeds; None when they would not.

        A plan is refused when its reference range leaves [rom_min_rad, rom_max_rad], or its peak
        reference speed (:func:`planned_peak_speed_rad_s`) is not below ``max_velocity_rad_s``:
        the velocity watchdog would fault mid-swing on a plan that asks for it.
        """
        lo, hi = float(traj.rom_min_rad), float(traj.rom_max_rad)
        if self.rom_refusal(lo, hi) is not None:
            return (
                f"exercise range [{lo:.4f}, {hi:.4f}] rad leaves the range of motion "
                f"[{self.rom_min_rad:.4f}, {self.rom_max_rad:.4f}] rad"
            )
        peak = planned_peak_speed_rad_s(traj)
        if not peak < self.max_velocity_rad_s:
            return (
                f"exercise peak speed {peak:.3f} rad/s is not below safety.max_velocity_rad_s "
                f"{self.max_velocity_rad_s:g} rad/s"
            )
        return None


def planned_peak_speed_rad_s(traj: Any) -> float:
    """Largest |dtheta_ref| of an exercise trajectory over its run (rad/s), before it runs.

    * A trajectory that states its design bound (``max_speed_rad_s``, the identification
      multi-sine, whose construction checks it over the ramps too) gives that bound.
    * The passive ROM cosine (``kind == "passive_rom"``): ``A w`` in the steady part, and over
      the quintic ramp-in ``A'(t) sin(w t) + A(t) w cos(w t)`` on a grid of min(1 ms, period/200)
      (the ramp-out mirrors it).
    * Any other trajectory is sampled at 1 ms over its first ramp and period (ramp-out mirrors
      ramp-in), and over the whole run if it is shorter; it is left evaluated at t = 0.
    """
    bound = getattr(traj, "max_speed_rad_s", None)
    if isinstance(bound, (int, float)) and not isinstance(bound, bool):
        return float(bound)
    if getattr(traj, "kind", None) == "passive_rom":
        amp, w, ramp = float(traj.amplitude_rad), 2.0 * math.pi / float(traj.period_s), float(traj.ramp_s)
        peak = amp * w
        if ramp > 0.0:
            step = min(0.001, float(traj.period_s) / 200.0)
            for k in range(int(ramp / step) + 1):
                t = k * step
                u = t / ramp
                env = amp * u**3 * (10.0 + u * (-15.0 + 6.0 * u))
                denv = amp / ramp * 30.0 * u * u * (1.0 + u * (-2.0 + u))
                peak = max(peak, abs(denv * math.sin(w * t) + env * w * math.cos(w * t)))
        return peak
    span = min(float(traj.total_s), float(getattr(traj, "ramp_s", 0.0)) + float(traj.period_s))
    peak = 0.0
    for k in range(int(span / 0.001) + 2):
        traj.evaluate(min(k * 0.001, span))
        peak = max(peak, abs(float(traj.dtheta_ref_rad_s)))
    traj.evaluate(0.0)
    return peak


__all__ = ["DIVERGENCE_ACTIONS", "MAX_OSC_REVERSALS", "SafetyLimits", "planned_peak_speed_rad_s"]
