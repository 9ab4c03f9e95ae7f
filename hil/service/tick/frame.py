"""The one object the tick's stages exchange values through, allocated once per service.

Every stage reads what the stages before it wrote and writes its own results into the same
:class:`TickFrame`: nothing is passed as a tuple or a container, nothing is allocated per tick.
The frame holds this tick's values only; what must survive to the next tick (the filter's seed,
the last fresh sample, the held PID torque, ...) stays on the service, where other threads and
the tests read it.
"""

from __future__ import annotations

from typing import Any

from hil.service.safety import SupervisorState

__all__ = ["TickFrame"]


class TickFrame:
    """This tick's values, stage by stage (SI units).

    Attributes:
        t_s: Tick time on the deadline grid (lockstep: tick count x period) (s).
        elapsed_s: Exercise-clock step of this tick, at most svc._max_step_s (s).
        st: The drive's state after this tick's poll (a :class:`drivers.base.DriveState`).
        fresh: A new sample arrived this tick.
        theta_rad: Angle the tick works with: filtered on a fresh sample, else the last measured (rad).
        dtheta_rad_s: Velocity (the filter's or the drive's, per ``service.velocity_source``) (rad/s).
        ddtheta_rad_s2: Acceleration regressor given to the estimators and the feed-forward (rad/s^2).
        cos_theta: cos(theta_rad), 0 for a non-finite angle.
        current_a: Measured motor current (A).
        y_nm: RTOB output y_k (N m).
        fb_age_s: How long the oldest unanswered SYNC has waited for its sample (s).
        est_update: The estimators were updated this tick.
        ff_h_nm: Feed-forward of the human's gravity torque (N m).
        diverged: The feeding estimator diverged (or the feed-forward latched it).
        state: Supervisor state after the supervisor stage.
        hold_like: ENABLING while resuming a hold from the drive's quick stop (torque is commanded).
        ref_rad, dref_rad_s, ddref_rad_s2: The reference of this tick (rad, rad/s, rad/s^2).
        offset_nm: Torque offset after the supervisor's limits (N m).
        limit_ref_rad: The reference the supervisor's tracking watchdog compares with: ``ref_rad``,
            or the arm's angle where the exercise does not track (hil/service/tick/interaction.py).
        rom_sample: This tick's sample counts towards the range of motion achieved.
        ddref_used_rad_s2: The reference acceleration given to the estimators (rad/s^2).
        current_ref_a: The motor current the limited torque and offset command (A).
        have_meas: A fresh sample has arrived since the filter was seeded.
        sample_dt_s: The drive-clock interval between the last two fresh samples (s).
    """

    __slots__ = (
        "t_s",
        "elapsed_s",
        "st",
        "fresh",
        "theta_rad",
        "dtheta_rad_s",
        "ddtheta_rad_s2",
        "cos_theta",
        "current_a",
        "y_nm",
        "fb_age_s",
        "est_update",
        "ff_h_nm",
        "diverged",
        "state",
        "hold_like",
        "ref_rad",
        "dref_rad_s",
        "ddref_rad_s2",
        "offset_nm",
        "limit_ref_rad",
        "rom_sample",
        "ddref_used_rad_s2",
        "current_ref_a",
        "have_meas",
        "sample_dt_s",
    )

    def __init__(self) -> None:
        self.t_s = 0.0
        self.elapsed_s = 0.0
        self.st: Any = None
        self.fresh = False
        self.theta_rad = 0.0
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0
        self.cos_theta = 1.0
        self.current_a = 0.0
        self.y_nm = 0.0
        self.fb_age_s = 0.0
        self.est_update = False
        self.ff_h_nm = 0.0
        self.diverged = False
        self.state = SupervisorState.IDLE
        self.hold_like = False
        self.ref_rad = 0.0
        self.dref_rad_s = 0.0
        self.ddref_rad_s2 = 0.0
        self.offset_nm = 0.0
        self.limit_ref_rad = 0.0
        self.rom_sample = False
        self.ddref_used_rad_s2 = 0.0
        self.current_ref_a = 0.0
        self.have_meas = False
        self.sample_dt_s = 0.0
