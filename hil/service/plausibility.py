"""Plausibility of the drive's direction and scale against the robot model, at each enable.

Why gravity, and only gravity: a reversed gear sign mirrors BOTH the measured angle and the
applied torque (theta_m = -theta, tau = -tau_cmd), so in the measured frame the arm answers a
test move exactly as a correct one would; the dynamics differ only in the gravity term, because
cos is even. Holding still at theta_m, the loop must command

    tau_cmd = s / r x G_true cos(theta_m)          (s = +-1 direction, r = k_t,true / k_t,model)

so the ratio of the commanded hold torque to the model's gravity ``G cos theta_m`` (robot
``g_r`` + the human prior ``g_h``) is about +1 for a correct drive, about -1 for a reversed
direction, about 2 for k_t x 0.5 and about 0.5 for k_t x 2 (times G_true / G_model, which the
human prior's spread keeps within about +-20 % for adults). A wrong counts per revolution
scales the measured angle but not the drive's own velocity (0x606C, rpm): the integral of that
velocity over the test move (over the samples' own time steps), against the measured position
change, exposes it (the driver also refuses a configured
resolution that contradicts the drive's 0x3000:05 at set-up).

The check (:class:`PlausibilityCheck`), run by the service in HOLDING after every fresh enable
(never after a resumed hold), before an exercise may start:

1. **Test move**: ``plausibility_lift_rad`` toward the middle of the ROM, a quintic at half
   the mean ``stop_speed_rad_s`` (at least 0.4 s), so an arm resting on its end stop is
   lifted off it (on the stop the hold torque says nothing). |tracking error| above
   ``plausibility_max_error_rad`` -> the arm does not follow (e.g. a reversed drive pressing it
   into the stop): quick stop.
2. **Settle** 0.1 s, then **average** the commanded torque and cos theta over
   ``plausibility_window_s``.
3. **Verdict**: ratio <= 0 -> reversed direction (quick stop, latched: lowering "to rest" in a
   mirrored frame would lift the arm); ratio outside [``plausibility_ratio_min``,
   ``plausibility_ratio_max``] or the motion ratio off by more than ``plausibility_motion_tol``
   -> wrong scale (lowered under control, the direction being right); |cos theta| below
   ``plausibility_min_cos`` at the held angle -> gravity says nothing: refused with a quick stop
   (the direction is unknown, so no lowering).

Allocation-free per tick; :meth:`PlausibilityCheck.begin` is called on the enable transition.
"""

from __future__ import annotations

import math

from hil.config.safety_limits import SafetyLimits
from hil.core.controller import quintic_smoothstep
from hil.core.hotpath import realtime
from hil.service.safety import Reason

SETTLE_S = 0.1
"""Hold after the test move before the averaging window (s)."""
MIN_MOVE_S = 0.4
"""Shortest test move (s)."""
CURRENT_RATIO_TOL = 0.25
"""The measured current times the model's k_t must give the commanded hold torque within this
(relative): the drive turns the torque command into current with ITS motor data, so the hold
torque ratio above cannot see a wrong ``robot.k_t_nm_per_a``, but the current can (about 2 for
k_t x 2, 0.5 for k_t x 0.5)."""
_IDLE, _MOVE, _SETTLE, _WINDOW, _DONE = range(5)


class PlausibilityCheck:
    """See the module docstring.

    Args:
        limits: The ``safety:`` section (``plausibility_*``, ROM, ``stop_speed_rad_s``).
        g_r_nm: The model's robot gravity torque m_R g r_R (Nm).
        k_t_nm_per_a: The model's torque constant at the joint (Nm/A), for the current check;
            None: no current check.

    Attributes:
        active: The check is running (the service takes its reference).
        theta_ref_rad, dtheta_ref_rad_s, ddtheta_ref_rad_s2: The test move's reference.
        verdict: None while running; then the :class:`~hil.service.safety.Reason` (PLAUSIBLE or why not).
        ratio: Commanded hold torque / model gravity at the held angle (NaN before the window).
        motion_ratio: Measured position change / integral of the drive's velocity over the move.
        current_ratio: Measured current x model k_t / commanded torque over the window.
        reversed_direction: The verdict is a reversed direction.
        value, limit: The verdict's measured value and the limit it broke.
        target_rad: Where the test move ends (the service holds there afterwards).
    """

    __slots__ = (
        "lim",
        "g_r",
        "g_model",
        "active",
        "phase",
        "t0_s",
        "start_rad",
        "target_rad",
        "move_s",
        "theta_ref_rad",
        "dtheta_ref_rad_s",
        "ddtheta_ref_rad_s2",
        "verdict",
        "ratio",
        "motion_ratio",
        "reversed_direction",
        "value",
        "limit",
        "_vint",
        "_rint",
        "_sum_tau",
        "_sum_cos",
        "_n",
        "_t_phase",
        "k_t",
        "current_ratio",
        "_sum_i",
    )

    def __init__(self, limits: SafetyLimits, g_r_nm: float, k_t_nm_per_a: float | None = None) -> None:
        self.lim = limits
        self.k_t = math.nan if k_t_nm_per_a is None else float(k_t_nm_per_a)
        self.current_ratio = math.nan
        self._sum_i = 0.0
        self.g_r = float(g_r_nm)
        self.g_model = self.g_r
        self.active = False
        self.phase = _IDLE
        self.t0_s = self.start_rad = self.target_rad = 0.0
        self.move_s = MIN_MOVE_S
        self.theta_ref_rad = self.dtheta_ref_rad_s = self.ddtheta_ref_rad_s2 = 0.0
        self.verdict: Reason | None = None
        self.ratio = math.nan
        self.motion_ratio = math.nan
        self.reversed_direction = False
        self.value = self.limit = 0.0
        self._vint = self._rint = self._sum_tau = self._sum_cos = 0.0
        self._n = 0
        self._t_phase = 0.0

    def begin(self, t_s: float, hold_rad: float, g_h_prior_nm: float) -> None:
        """Start the check at the angle the drive was enabled at."""
        lim = self.lim
        mid = 0.5 * (lim.rom_min_rad + lim.rom_max_rad)
        d = lim.plausibility_lift_rad if hold_rad <= mid else -lim.plausibility_lift_rad
        self.g_model = self.g_r + (g_h_prior_nm if math.isfinite(g_h_prior_nm) else 0.0)
        self.start_rad = hold_rad
        self.target_rad = hold_rad + d
        self.move_s = max(MIN_MOVE_S, abs(d) / (0.5 * lim.stop_speed_rad_s))
        self.t0_s = t_s
        self._t_phase = 0.0
        self.phase = _MOVE
        self.active = True
        self.verdict = None
        self.ratio = self.motion_ratio = self.current_ratio = math.nan
        self.reversed_direction = False
        self.value = self.limit = 0.0
        self._vint = self._rint = self._sum_tau = self._sum_cos = self._sum_i = 0.0
        self._n = 0
        self.theta_ref_rad = hold_rad
        self.dtheta_ref_rad_s = self.ddtheta_ref_rad_s2 = 0.0
        if abs(math.cos(self.target_rad)) < lim.plausibility_min_cos:
            self._fail(Reason.IMPLAUSIBLE_GRAVITY, hold_rad, lim.plausibility_min_cos)

    def cancel(self) -> None:
        """Stop without a verdict (the state left HOLDING)."""
        self.active = False
        self.phase = _IDLE

    def _fail(self, reason: Reason, value: float, limit: float, reversed_direction: bool = False) -> None:
        self.verdict = reason
        self.value = value
        self.limit = limit
        self.reversed_direction = reversed_direction
        self.active = False
        self.phase = _DONE

    @realtime
    def step(
        self,
        dt_s: float,
        theta_rad: float,
        velocity_rad_s: float,
        torque_cmd_nm: float,
        sample_dt_s: float,
        current_a: float = math.nan,
    ) -> None:
        """Advance one tick: sets the reference, and the verdict when the check ends.

        Args:
            dt_s: Tick period (s).
            theta_rad: Measured angle (rad).
            velocity_rad_s: The drive's velocity (rad/s).
            torque_cmd_nm: Total torque commanded on the previous tick (target + offset, Nm).
            sample_dt_s: Time the drive's velocity sample stands for (s): the period in
                lockstep, the time since the previous fresh sample in real time, 0 when stale.
            current_a: Measured motor current (A) (NaN: no current check).
        """
        if not self.active:
            return
        lim = self.lim
        self._t_phase += dt_s
        if self.phase == _MOVE:
            big_t = self.move_s
            d = self.target_rad - self.start_rad
            s, s1, s2 = quintic_smoothstep(self._t_phase / big_t)
            self.theta_ref_rad = self.start_rad + d * s
            self.dtheta_ref_rad_s = d * s1 / big_t
            self.ddtheta_ref_rad_s2 = d * s2 / (big_t * big_t)
            self._vint += velocity_rad_s * sample_dt_s
            err = self.theta_ref_rad - theta_rad
            moved = theta_rad - self.start_rad
            # not following: far behind the reference AND less than half its progress (noise on
            # a loop that follows is not a verdict; the tracking watchdog covers the rest)
            if (
                abs(err) > lim.plausibility_max_error_rad
                and moved * d < 0.5 * (self.theta_ref_rad - self.start_rad) * d
            ):
                # moved against the command: the direction is reversed (e.g. pressed into a stop)
                self._fail(
                    Reason.IMPLAUSIBLE_FOLLOW,
                    abs(err),
                    lim.plausibility_max_error_rad,
                    reversed_direction=moved * d < 0.0 and abs(moved) > 0.2 * abs(d),
                )
                return
            if self._t_phase >= big_t:
                self.phase = _SETTLE
                self._t_phase = 0.0
                self.theta_ref_rad = self.target_rad
                self.dtheta_ref_rad_s = self.ddtheta_ref_rad_s2 = 0.0
            return
        if self.phase == _SETTLE:
            self._vint += velocity_rad_s * sample_dt_s
            if self._t_phase >= SETTLE_S:
                # the measured position change against the drive's own velocity (independent of
                # counts per revolution) integrated over the samples' own time steps
                moved = theta_rad - self.start_rad
                self.motion_ratio = moved / self._vint if abs(self._vint) > 1e-9 else math.nan
                self.phase = _WINDOW
                self._t_phase = 0.0
            return
        # window: average the commanded torque and the model's gravity shape
        self._sum_tau += torque_cmd_nm
        self._sum_cos += math.cos(theta_rad)
        self._sum_i += current_a
        self._n += 1
        if self._t_phase < lim.plausibility_window_s:
            return
        mean_cos = self._sum_cos / self._n
        if abs(mean_cos) < lim.plausibility_min_cos:
            self._fail(Reason.IMPLAUSIBLE_GRAVITY, theta_rad, lim.plausibility_min_cos)
            return
        self.ratio = (self._sum_tau / self._n) / (self.g_model * mean_cos)
        r = self.ratio
        if r <= 0.0:
            self._fail(Reason.IMPLAUSIBLE_SIGN, r, lim.plausibility_ratio_min, reversed_direction=True)
            return
        if r < lim.plausibility_ratio_min:
            self._fail(Reason.IMPLAUSIBLE_SCALE, r, lim.plausibility_ratio_min)
            return
        if r > lim.plausibility_ratio_max:
            self._fail(Reason.IMPLAUSIBLE_SCALE, r, lim.plausibility_ratio_max)
            return
        m = self.motion_ratio
        tol = lim.plausibility_motion_tol
        if abs(self.target_rad - self.start_rad) > 0.0 and not (1.0 - tol <= m <= 1.0 + tol):
            self._fail(Reason.IMPLAUSIBLE_MOTION, m, (1.0 - tol) if not m > 1.0 else (1.0 + tol))
            return
        if math.isfinite(self.k_t) and math.isfinite(self._sum_i) and self._sum_tau != 0.0:
            ri = self.k_t * self._sum_i / self._sum_tau
            self.current_ratio = ri
            lo, hi = 1.0 / (1.0 + CURRENT_RATIO_TOL), 1.0 + CURRENT_RATIO_TOL
            if not lo <= ri <= hi:
                self._fail(Reason.IMPLAUSIBLE_SCALE, ri, lo if ri < lo else hi)
                return
        self.verdict = Reason.PLAUSIBLE
        self.value = r
        self.limit = m
        self.active = False
        self.phase = _DONE


__all__ = ["PlausibilityCheck", "SETTLE_S", "MIN_MOVE_S", "CURRENT_RATIO_TOL"]
