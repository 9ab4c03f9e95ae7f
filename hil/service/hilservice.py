"""The service: the real-time tick that joins every piece, and its life cycle.

One tick (``HilService._tick``) runs the stages of :mod:`hil.service.tick`, each a function of its
own module, exchanging values through one preallocated frame; in order::

    drive.poll            TPDOs -> DriveState (SI)            [lockstep: send_sync first, then a
                                                               bounded wait for this SYNC's TPDOs]
    state filter          theta, dtheta, ddtheta from the encoder angle
    RTOB                  y_k from current, theta, dtheta (eqs 6-9)
    estimators            W = [J_H, m_H g r_H] from x = [ddtheta, cos theta], y_k (eqs 10-20, ...)
    feed-forward          trust gate + ramp on the feeding estimator -> tau_ff_h
    supervisor.observe    watchdogs, state machine (its drive requests performed here)
    reference + PID       hold / exercise (time-warped for smooth pause/stop) -> a_ref
    supervisor.limit      the one place limits apply -> target torque, offset
    drive.write/send_sync RPDO + SYNC (+ heartbeat from the tick)
    telemetry ring        one record (no I/O)
    control commands      at most a few drained from the socket queue, answered with reasons

Nothing in the tick logs, blocks or allocates containers on the normal path (commands and
transitions are the exceptions: they are rare and bounded). A housekeeping thread, off the tick,
turns supervisor transitions into log lines, control-socket events and session-file events.

SIGTERM/SIGINT request an orderly stop: the supervisor ramps the command out (STOPPING), the
drive is disabled, then everything is shut down; a second signal, or ``shutdown_timeout_s``,
forces the drive off. At exit :meth:`HilService.run` returns a summary dict.
"""

from __future__ import annotations

import datetime as _dt
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.base import DriveABC, DrivePhase
from hil.config.loader import ServiceConfig
from hil.core import interaction as ix
from hil.core.controller import quintic_smoothstep
from hil.core.feedforward import GravityFeedForward
from hil.core.hotpath import realtime
from hil.errors import (
    CommandRejected,
    ConfigError,
    HilError,
    InitializationError,
    OperationError,
)
from hil.service.plausibility import PlausibilityCheck
from hil.service.report import REPORT_FIELDS, SESSION_NOTE_COMMANDS, SessionReports, exercise_event
from hil.service.rtloop import RtLoop, configure_realtime, gc_frozen
from hil.service.safety import TORQUE_STATES, DriveRequest, Reason, Supervisor, SupervisorState, format_reason
from hil.service.sdnotify import LoopWatchdog, Notifier
from hil.service.session import (
    end_session,
    history_mismatch,
    jsonable,
    patient_store,
    session_clinical,
    start_session,
)
from hil.service.tick.command import command_out
from hil.service.tick.commands import MAX_COMMANDS_PER_TICK, control
from hil.service.tick.drive_state import clock, drive_state
from hil.service.tick.estimation import Estimate, FeedForward
from hil.service.tick.frame import TickFrame
from hil.service.tick.holdoff import Holdoff
from hil.service.tick.interaction import InteractionState, PatientTorque
from hil.service.tick.observer import observer, state_filter
from hil.service.tick.record import STATE_CODES, Record, RecordColumns
from hil.service.tick.reference import PidTorque, Reference
from hil.service.tick.supervise import supervise

log = logging.getLogger(__name__)

STALE_PID_DECAY_S = 0.01  # longest decay of the held PID torque on stale ticks (s)
# ticks without a fresh sample after which the master heartbeat is withheld: a master that cannot
# see the drive is not in control of it (and the drive may not hear it either: lost RPDOs), so
# the drive's own heartbeat reaction (quick stop) follows once that lasts its consumer time
HEARTBEAT_PAUSE_PERIODS = 3
CAN_TRACE_DRAIN_S = 0.3  # time the raw-trace logger gets to read queued frames before it is stopped

S = SupervisorState

#: The ``set_exercise`` arguments of the patient in the loop (hil.core.interaction.InteractionParams).
INTERACTION_ARGS = (
    "assist_min",
    "assist_max",
    "resist_damping_nms_per_rad",
    "resist_stiffness_nm_per_rad",
    "interaction_limit_nm",
)

_MAX_COMMANDS_PER_TICK = MAX_COMMANDS_PER_TICK


class ExerciseRunner:
    """Runs a :class:`~hil.core.controller.PassiveRomTrajectory` on a warped clock.

    Exercise time tau advances at rate r (0..1): ``dtau/dt = r``. Pause and stop slew r to 0
    over ``pause_ramp_s``, resume slews it back to 1, so the reference velocity never jumps.
    At the start, the reference is blended from the hold angle to the trajectory's start at rest
    (its centre; the identification exercise's ``start_rad``) with a quintic over ``blend_s`` of
    exercise time; the trajectory's own clock starts after the blend, so the reference never
    leaves [hold, start]::

        theta_ref = start + (hold - start) (1 - s(tau / blend_s))      tau < blend_s
        theta_ref = traj(tau - blend_s)                                 after

    Derivatives by the chain rule (r' = dr/dt)::

        dtheta_ref  = traj'(tau) r
        ddtheta_ref = traj''(tau) r^2 + traj'(tau) r'

    Attributes:
        theta_ref_rad, dtheta_ref_rad_s, ddtheta_ref_rad_s2: Reference (rad, rad/s, rad/s^2).
        active: A trajectory is loaded and not finished/stopped.
        paused: The rate is (going) to 0 and the trajectory will resume.
        stopping: The rate is going to 0 and the exercise then ends.
        done: The trajectory finished (or a stop completed); cleared by :meth:`begin`.
        tau_s: Exercise time (s).
    """

    __slots__ = (
        "traj",
        "pause_ramp_s",
        "theta_ref_rad",
        "dtheta_ref_rad_s",
        "ddtheta_ref_rad_s2",
        "active",
        "paused",
        "stopping",
        "done",
        "tau_s",
        "rate",
        "_target",
        "_offset",
        "_blend_s",
        "_start_rad",
    )

    def __init__(self, traj: Any, pause_ramp_s: float) -> None:
        self.traj = traj
        self.pause_ramp_s = pause_ramp_s
        self.theta_ref_rad = 0.0
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0
        self.active = False
        self.paused = False
        self.stopping = False
        self.done = False
        self.tau_s = 0.0
        self.rate = 0.0
        self._target = 0.0
        self._offset = 0.0
        self._blend_s = 1.0
        self._start_rad = 0.0

    def begin(self, traj: Any, hold_rad: float, blend_speed_rad_s: float = 0.5) -> None:
        """Start ``traj`` from the hold angle (rate at 1 at once: the blend starts at rest).

        The blend lasts ``max(traj.ramp_s, 0.5 s, |hold - start| / blend_speed_rad_s)``.
        """
        self.traj = traj
        self.tau_s = 0.0
        self.rate = 1.0
        self._target = 1.0
        # the trajectory's start at rest: its centre, or where the identification exercise starts
        self._start_rad = getattr(traj, "start_rad", traj.centre_rad)
        self._offset = hold_rad - self._start_rad
        self._blend_s = max(traj.ramp_s, 0.5, abs(self._offset) / blend_speed_rad_s)
        self.active = True
        self.paused = False
        self.stopping = False
        self.done = False
        self.theta_ref_rad = hold_rad
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0

    @property
    def on_trajectory(self) -> bool:
        """True once the blend from the hold angle is over (the reference is the exercise's own)."""
        return self.active and (self._offset == 0.0 or self.tau_s >= self._blend_s)

    def pause(self) -> None:
        """Slow to a stop, keep the phase for :meth:`resume`."""
        self._target = 0.0
        self.paused = True

    def resume(self) -> None:
        """Speed back up from a pause."""
        self._target = 1.0
        self.paused = False
        self.stopping = False

    def stop(self) -> None:
        """Slow to a stop, then end the exercise (``done``)."""
        self._target = 0.0
        self.stopping = True
        self.paused = False

    @realtime
    def step(self, dt_s: float) -> None:
        """Advance one tick and set the reference."""
        if not self.active:
            return
        r0 = self.rate
        tgt = self._target
        d = dt_s / self.pause_ramp_s
        r = r0 + d if r0 < tgt else r0 - d
        if (r0 < tgt and r > tgt) or (r0 > tgt and r < tgt) or r0 == tgt:
            r = tgt
        self.rate = r
        rdot = (r - r0) / dt_s
        self.tau_s += r * dt_s
        tr = self.traj
        off = self._offset
        bl = self._blend_s
        if off != 0.0 and self.tau_s < bl:
            # the blend: from the hold angle to the trajectory's start (its centre) alone, with
            # the trajectory's clock held, so the reference stays between the two (inside the
            # ROM: a blend summed onto a running trajectory undershot the rest angle)
            s, s1, s2 = quintic_smoothstep(self.tau_s / bl)
            th = self._start_rad + off * (1.0 - s)
            dth = -off * s1 / bl
            ddth = -off * s2 / (bl * bl)
        else:
            tr.evaluate(self.tau_s - bl if off != 0.0 else self.tau_s)
            th = tr.theta_ref_rad
            dth = tr.dtheta_ref_rad_s
            ddth = tr.ddtheta_ref_rad_s2
        self.theta_ref_rad = th
        self.dtheta_ref_rad_s = dth * r
        self.ddtheta_ref_rad_s2 = ddth * r * r + dth * rdot
        if tr.done or (self.stopping and r == 0.0):
            self.done = True
            self.active = False
            self.dtheta_ref_rad_s = 0.0
            self.ddtheta_ref_rad_s2 = 0.0


class LoweringMove:
    """Minimum-jerk move of the reference from where it is to the rest angle (STOPPING).

    ``theta(t) = a + (b - a) s(t / T)`` with the quintic smoothstep s; T is chosen so that the
    mean speed is ``speed_rad_s`` (peak 1.875 x that), at least 0.2 s.
    """

    __slots__ = (
        "start_rad",
        "end_rad",
        "duration_s",
        "t_s",
        "theta_ref_rad",
        "dtheta_ref_rad_s",
        "ddtheta_ref_rad_s2",
        "active",
        "done",
    )

    def __init__(self) -> None:
        self.start_rad = self.end_rad = 0.0
        self.duration_s = 1.0
        self.t_s = 0.0
        self.theta_ref_rad = self.dtheta_ref_rad_s = self.ddtheta_ref_rad_s2 = 0.0
        self.active = False
        self.done = False

    def begin(self, start_rad: float, end_rad: float, speed_rad_s: float) -> None:
        """Start a move (off the normal tick path: on the STOPPING transition)."""
        self.start_rad = start_rad
        self.end_rad = end_rad
        self.duration_s = max(0.2, abs(end_rad - start_rad) / speed_rad_s)
        self.t_s = 0.0
        self.theta_ref_rad = start_rad
        self.dtheta_ref_rad_s = 0.0
        self.ddtheta_ref_rad_s2 = 0.0
        self.active = True
        self.done = False

    @realtime
    def step(self, dt_s: float) -> None:
        """Advance one tick."""
        if not self.active:
            return
        self.t_s += dt_s
        big_t = self.duration_s
        d = self.end_rad - self.start_rad
        s, s1, s2 = quintic_smoothstep(self.t_s / big_t)
        self.theta_ref_rad = self.start_rad + d * s
        self.dtheta_ref_rad_s = d * s1 / big_t
        self.ddtheta_ref_rad_s2 = d * s2 / (big_t * big_t)
        if self.t_s >= big_t:
            self.active = False
            self.done = True


def brake_test_plan(cfg: ServiceConfig) -> Any:
    """The start-up brake test the drive runs for this config (None: no holding brake declared,
    or ``safety.brake_test: false``): the brake must hold ``safety.brake_test_factor`` x the
    heaviest expected gravity torque, the robot's ``g_r_nm`` + the heaviest patient's m_H g r_H
    (``safety.brake_test_patient_g_nm``, else the prior ``estimators.g_h0_nm``), the forearm
    horizontal, where gravity pulls hardest."""
    sl = cfg.safety
    if not (sl.holding_brake and sl.brake_test):
        return None
    from drivers.cia402.braketest import BrakeTestPlan

    g_h = sl.brake_test_patient_g_nm if sl.brake_test_patient_g_nm is not None else cfg.estimators.g_h0_nm
    return BrakeTestPlan(
        hold_nm=sl.brake_test_factor * (cfg.robot.g_r_nm + g_h),
        gravity_nm=cfg.robot.g_r_nm + cfg.estimators.g_h0_nm,
        duration_s=sl.brake_test_duration_s,
        max_motion_rad=sl.brake_test_max_motion_rad,
        max_current_a=sl.max_current_a,
    )


class HilService:
    """The rehab-hil service: drive + estimation + control + safety + telemetry.

    Args:
        cfg: Validated configuration (:func:`hil.config.loader.load_service_config`).
        drive: An already built (not yet opened) drive; None = build it from ``cfg.drive``.
        duration_s: Stop (orderly) after this long (s); None = until a signal.
        install_signal_handlers: Handle SIGTERM/SIGINT (only from the main thread).

    Raises:
        ConfigError: An inconsistent configuration (before anything is opened).
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        drive: DriveABC | None = None,
        duration_s: float | None = None,
        install_signal_handlers: bool = True,
    ) -> None:
        self.cfg = cfg
        self.dt_s = cfg.dt_s
        self.lockstep = cfg.lockstep
        self.duration_s = duration_s
        self._install_signals = install_signal_handlers
        dt = self.dt_s
        # -- the per-tick objects (all built before anything opens: config errors first) -----
        self.filter = cfg.state_filter.build(dt)
        self.rtob = cfg.rtob.build(cfg.robot, dt)
        self.estimators = cfg.estimators.build(dt, cfg.rtob.g_rec_rad_s)
        self.est_names = tuple(e.name for e in self.estimators)
        ff_name = cfg.feedforward.estimator_name()
        self.ff_estimator = (
            self.estimators[self.est_names.index(ff_name)] if ff_name in self.est_names else None
        )
        self.ff = GravityFeedForward(cfg.feedforward, dt_s=dt)
        self.pid = cfg.controller.make_pid(dt)
        self.sup = Supervisor(cfg.safety, k_t_nm_per_a=cfg.robot.k_t_nm_per_a, dt_s=dt)
        self._env_patient = (
            cfg.estimators.j_h0_kgm2,
            cfg.estimators.g_h0_nm,
        )  # the envelope's patient (prior)
        self.current_clamp_a = self._set_current_envelope(
            cfg.exercise.amplitude_rad, cfg.exercise.period_s, cfg.exercise.centre_rad
        )
        self.plaus = PlausibilityCheck(cfg.safety, cfg.robot.g_r_nm, cfg.robot.k_t_nm_per_a)
        self._theta_meas = 0.0  # last measured (fresh-sample) angle: stale ticks hold on it
        self._fresh_t_s = 0.0  # loop time of the last fresh sample (s)
        # no fresh sample for this long: the master heartbeat is withheld (tick.supervise)
        self._hb_pause_s = HEARTBEAT_PAUSE_PERIODS * self.dt_s
        # the last PID torque decays to zero over this while stale (at most 10 ms: a torque held
        # open-loop for long would push the arm wherever it last pushed)
        self._stale_s = min(cfg.safety.stale_feedback_s, STALE_PID_DECAY_S)
        self.fresh = False
        self._have_meas = False
        self._sample_t_s = 0.0  # receive time of the last fresh sample (drive clock, s)
        self._sample_dt_s = dt
        self._wait_ns = 0  # real time: send time of the oldest SYNC no sample has answered yet (0: none)
        self.feedback_age_s = 0.0  # how long the oldest unanswered SYNC has waited for its sample (s)
        self.exercise_cfg = cfg.exercise
        self.runner = ExerciseRunner(cfg.exercise.trajectory(), cfg.exercise.pause_ramp_s)
        self._next_traj = cfg.exercise.trajectory()  # the planned exercise (set_exercise changes it)
        # the patient in the loop: the exercise kind's control law, the patient's torque, yielding
        self.interaction = InteractionState(
            cfg.exercise.interaction(), dt_s=dt, g_rec_rad_s=cfg.rtob.g_rec_rad_s, robot=cfg.robot
        )
        self.lowering = LoweringMove()
        self._rest_rad = cfg.safety.rest_angle_rad
        self._stop_speed = cfg.safety.stop_speed_rad_s
        self.loop = RtLoop.from_config(cfg.loop)
        self.drive = drive
        self.realtime_report: Any = None
        self.gil_switch_interval_s: float | None = None  # sys.getswitchinterval() while run() ticks
        # -- state read by other threads (snapshot) -------------------------------------------
        self.t_s = 0.0
        self.theta_rad = 0.0
        self.rom_achieved_min_rad = math.inf  # range of motion of the present or last exercise (rad)
        self.rom_achieved_max_rad = -math.inf
        self.dtheta_rad_s = 0.0
        self.ddtheta_rad_s2 = 0.0
        self.current_a = 0.0
        self.y_nm = 0.0
        self.tpdo_missing = 0
        self.poll_timeouts = 0
        self.irregular_syncs = 0  # SYNC intervals off the period by more than the jitter limit
        self.tick_errors = 0
        self.tick_exceptions = 0  # exceptions out of a tick stage (each one latched a FAULT)
        self.tick_exception_stage = ""  # the stage of the last one
        self.request_failures = 0  # drive requests that failed (each one latched a FAULT)
        self.last_error = ""
        self._last_sample = -1
        self._first_sample = True
        self._dtheta_prev = 0.0
        self._sync_ns = [0, 0]  # last two SYNC send times (perf_counter_ns), newest first
        self._lockstep_misses = 0
        self._period_ns = int(round(dt * 1e9))
        # After a stall the exercise clock jumps to the wall clock, up to the feedback watchdog's
        # window (a longer stall faults anyway): the drive held its last command and the arm moved
        # on meanwhile, so a reference that lags behind it (catching up a few periods per tick)
        # makes the PID brake the arm against the motion, then chase it past the ROM (measured:
        # 2.6 rad/s on the true arm, and a fault, with 10 % of the time stalled).
        self._max_step_s = max(3.0 * dt, cfg.safety.tpdo_timeout_s)
        self._jitter_ns = int(round(cfg.estimators.max_sample_jitter * dt * 1e9))
        self.holdoff = Holdoff(cfg.estimators.gap_holdoff_s)  # the estimators' pause (one owner)
        self.irregular_samples = 0
        self._inv_dt = 1.0 / dt
        self._reg_vdiff = cfg.estimators.regressor == "velocity_difference"
        self._vel_drive = cfg.service.velocity_source == "drive"
        self._prev_state = S.IDLE
        self._stop_requested = False
        self._stop_reason = Reason.SHUTDOWN
        self._stop_t_s = math.inf
        self._signals = 0
        self._done = False
        self._autostart_pending = cfg.exercise.autostart
        self._k_t = cfg.robot.k_t_nm_per_a
        self._j_model = cfg.robot.j_kgm2
        self._g_r = cfg.robot.g_r_nm
        self._lockstep_timeout_s = cfg.service.lockstep_timeout_s
        self.stalls: Any = None  # a hil.service.stalls.StallInjector, attached by tests and benchmarks only
        self._stall_ticks = 0  # lockstep ticks the injector stalled (service time includes them)
        # -- the stage objects (hil/service/tick), each with its collaborators, once -----------------
        self._s_patient = PatientTorque(
            self.interaction,
            sup=self.sup,
            runner=self.runner,
            ff=self.ff,
            ff_estimator=self.ff_estimator,
            plaus=self.plaus,
            env_patient=self._env_patient,
            on_yield=self._on_yield,
            on_yield_released=self._on_yield_released,
        )
        self._s_pid = PidTorque(
            sup=self.sup,
            pid=self.pid,
            ff=self.ff,
            ia=self.interaction,
            patient=self._s_patient,
            j_model_kgm2=cfg.robot.j_kgm2,
            g_r_nm=cfg.robot.g_r_nm,
            k_t_nm_per_a=cfg.robot.k_t_nm_per_a,
            stale_s=self._stale_s,
        )
        self._s_reference = Reference(
            sup=self.sup,
            runner=self.runner,
            plaus=self.plaus,
            lowering=self.lowering,
            ia=self.interaction,
            out=self._s_pid,
            dt_s=dt,
            lockstep=self.lockstep,
            rest_rad=self._rest_rad,
            stop_speed_rad_s=self._stop_speed,
            on_plausibility_verdict=self._plausibility_verdict,
        )
        self._s_estimate = Estimate(
            sup=self.sup,
            ia=self.interaction,
            filt=self.filter,
            estimators=self.estimators,
            holdoff=self.holdoff,
            reference=self._s_reference,
            warmup_s=cfg.estimators.warmup_s,
            track_gate_rad=cfg.estimators.max_tracking_error_rad,
            reg_ref=cfg.estimators.regressor == "reference",
        )
        self._s_feedforward = FeedForward(sup=self.sup, ff=self.ff, ff_estimator=self.ff_estimator)
        # -- telemetry / control / session -------------------------------------------------------
        self.ring: Any = None
        self.writer: Any = None
        self.control: Any = None
        self.session_file: str | None = None
        self.patient_id: str | None = None
        self.session_side: str | None = None  # the arm the session exercises (start_session side)
        self.last_exercise: dict[str, Any] | None = None  # the patient's last one (the progress history)
        self.history_g_h_nm: float | None = None  # the session's seeded estimate (hil.service.session)
        self.session_started_at: str | None = None
        self.sessions_recorded = 0
        self.reports = SessionReports(self)  # hil.service.report: reports made from the session file
        self._rom_sample = False  # this tick's sample counts towards the ROM achieved (telemetry)
        self._record: Record | None = None  # the telemetry stage, once the ring is open
        self._housekeeper: threading.Thread | None = None
        self._hk_stop = threading.Event()
        # systemd (Type=notify): READY once the socket is up, watchdog pings from the loop's health
        self.notifier = Notifier.from_environ()
        self.watchdog = LoopWatchdog(self.notifier, lambda: self.loop.stats.last_end_ns)
        self.events: list[dict[str, Any]] = []
        self._t0_ns = 0
        self._summary: dict[str, Any] | None = None
        self._can_trace_proc: Any = None
        self.can_trace_file: str | None = None
        self._opened = False
        self._old_handlers: dict[int, Any] = {}
        self.poll_errors = 0  # exceptions out of drive.poll other than its timeout (counted, survived)
        self._recording_failed = False
        self.control_deaths = 0  # control-server threads found dead by the tick (restarted off the tick)
        self._control_dead = False
        self._frame = TickFrame()  # this tick's values, stage to stage (hil/service/tick): allocated once
        # the clinician-presence keepalive (control.presence, docs/hazards.md H6): the rule, its
        # timeout, and when (monotonic s) the present exercise began (a presence heard from its
        # start - the timeout on arms the rule for it)
        self._presence_rule = cfg.control.presence if cfg.control.enabled else "off"
        self._presence_timeout_s = cfg.control.presence_timeout_s
        self._exercise_begun_s = math.inf
        self.presence_holds = 0  # exercises held because the dashboard went silent

    # ==========================================================================================
    # Life cycle
    # ==========================================================================================
    def open(self) -> None:
        """Build and open the drive, the telemetry and the control socket (blocking; before
        the loop). Everything opened is closed by :meth:`close` even if a later step fails.

        Raises:
            NotAvailableError, InitializationError: The bus, the drive or a file cannot be opened.
        """
        cfg = self.cfg
        try:
            # Real-time scheduling first: the threads started below (session writer, control
            # socket, housekeeping) inherit it, so none of them can hold the GIL while a normal
            # process has it descheduled (a priority inversion that stalled the loop 10-60 ms).
            if not self.lockstep and self.realtime_report is None:
                self.realtime_report = configure_realtime(cfg.loop.realtime, logger=log)
            if self.drive is None:
                from drivers import get_driver_class

                cls = get_driver_class(cfg.drive.driver)
                self.drive = cls.from_config(
                    cfg.bus, cfg.drive.params, period_s=self.dt_s, lockstep=self.lockstep, source=cfg.source
                )
            set_limits = getattr(self.drive, "set_motion_limits_from_safety", None)
            if set_limits is not None:  # the drive's own limits from the range of motion and speed
                sl = cfg.safety
                set_limits(sl.rom_min_rad, sl.rom_max_rad, sl.rom_margin_rad, sl.max_velocity_rad_s)
            set_brake_test = getattr(self.drive, "set_brake_test", None)
            if set_brake_test is not None:  # the start-up brake test (docs/commissioning-homing.md)
                set_brake_test(brake_test_plan(cfg))
            self._open_telemetry()
            self._open_can_trace()
            self.drive.open()
            self.sup.reference_source = self.drive  # no enable unreferenced or unverified
            if not self.drive.position_referenced:
                log.warning("position not referenced: %s", self.drive.reference_text)
            if cfg.control.enabled:
                from hil.service.control import ControlServer

                path = cfg.control.socket_path
                if path is None:
                    from hil.service.control import default_socket_path

                    path = str(default_socket_path())
                self.control = ControlServer(
                    path,
                    self.snapshot,
                    mode=int(cfg.control.mode),
                    group=cfg.control.group,
                    max_clients=cfg.control.max_clients,
                    max_rate_hz=cfg.service.snapshot_rate_hz,
                    max_commands_per_s=cfg.control.max_commands_per_s,
                    max_read_bytes_per_s=cfg.control.max_read_bytes_per_s,
                    max_clients_per_process=cfg.control.max_clients_per_process,
                    reserved_estop_slots=cfg.control.reserved_estop_slots,
                ).start()
            if cfg.service.patient_id:
                # the configuration names the patient deliberately: that is the confirmation
                reason = self._start_session(
                    cfg.service.patient_id, confirm_patient_id=cfg.service.patient_id
                )
                if reason:
                    raise ConfigError(reason, key="service.patient_id", source=cfg.source)
            self._opened = True
            sock = self.control.path if self.control is not None else "no control socket"
            self.notifier.ready(f"{sock}; state {self.sup.state.value}")
        except BaseException:
            self.close()
            raise

    def _open_can_trace(self) -> None:
        """``telemetry.can_trace``: python-can's logger in a process of its own, on the same bus,
        started before the drive so that the SDO set-up is in the trace."""
        path = self.cfg.telemetry.can_trace
        if path is None:
            return
        from hil.service.telemetry.cantrace import start_can_trace_process

        p = Path(path).expanduser()
        if p.exists():
            raise InitializationError(f"CAN trace {p} exists; a trace is never overwritten")
        bus = self.cfg.bus
        self._can_trace_proc = start_can_trace_process(
            p, interface=bus.interface, channel=bus.channel, port=bus.port
        )
        self.can_trace_file = str(p)
        log.info("raw CAN trace to %s", p)

    def _close_can_trace(self) -> None:
        proc = self._can_trace_proc
        if proc is None:
            return
        self._can_trace_proc = None
        from hil.service.telemetry.cantrace import stop_can_trace_process

        try:
            # the logger is stopped by SIGINT and drops whatever it has not read by then: give it
            # a moment to read the drive's last frames (close() runs once, off the loop)
            time.sleep(CAN_TRACE_DRAIN_S)
            rc = stop_can_trace_process(proc)
            if rc not in (0, -2, 130):
                log.error("CAN trace logger exited with %s; %s may be incomplete", rc, self.can_trace_file)
        except Exception as err:  # noqa: BLE001 - shutdown must go on
            log.error("CAN trace logger stop failed: %s", err)

    def _open_telemetry(self) -> None:
        from hil.service.telemetry.layout import INTERACTION_FIELDS, RecordLayout, default_fields
        from hil.service.telemetry.ring import TelemetryRing
        from hil.service.telemetry.writer import SessionWriter

        tcfg = self.cfg.telemetry
        layout = RecordLayout(default_fields(self.est_names, (*REPORT_FIELDS, *INTERACTION_FIELDS)))
        self.ring = TelemetryRing(layout, capacity=tcfg.ring_capacity)
        self._record = Record(
            self.ring,
            RecordColumns(layout, self.est_names),
            loop=self.loop,
            rtob=self.rtob,
            estimators=self.estimators,
            ff=self.ff,
            sup=self.sup,
            runner=self.runner,
            interaction=self.interaction,
        )
        if not tcfg.record:
            return
        if tcfg.session_file:
            path = Path(tcfg.session_file).expanduser()
        else:
            stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")
            path = tcfg.resolved_data_dir() / "sessions" / f"session-{stamp}-{os.getpid()}.rhs"
        meta = {
            "config_file": self.cfg.source,
            "config": jsonable(self.cfg.raw),
            "dt_s": self.dt_s,
            "g_rec_rad_s": self.cfg.rtob.g_rec_rad_s,
            "lockstep": self.lockstep,
            "robot_nominal": self.cfg.robot.to_dict(),
            "estimators": [
                {
                    "name": n,
                    "params": dict(self.cfg.estimators.params.get(n, {})),
                    "j_h0_kgm2": self.cfg.estimators.j_h0_kgm2,
                    "g_h0_nm": self.cfg.estimators.g_h0_nm,
                }
                for n in self.est_names
            ],
            "feedforward_estimator": self.ff_estimator.name if self.ff_estimator else None,
            "patient_id": self.cfg.service.patient_id,
            "state_codes": {st.value: int(c) for st, c in STATE_CODES.items()},
        }
        self._check_recording_space(path, layout)
        self.writer = SessionWriter(
            path,
            self.ring,
            metadata=meta,
            chunk_records=tcfg.chunk_records,
            chunk_period_s=tcfg.chunk_period_s,
            fsync=tcfg.fsync,
        ).start()
        self.session_file = str(path)

    def _check_recording_space(self, path: Path, layout: Any) -> None:
        """The session's directory must be ours (hil.config.trusted_dirs) and hold the planned recording:
        the run's duration if it has one, else ``telemetry.min_free_s``, at the measured bytes per
        second (288-byte records at 1 kHz: about 1.04 GB/h), plus 10 %."""
        from hil.config.trusted_dirs import ensure_private_dir
        from hil.service.telemetry.writer import check_free_space, session_bytes_per_s

        tcfg = self.cfg.telemetry
        ensure_private_dir(path.parent, what="session directory", mode=0o750)
        seconds = self.duration_s if self.duration_s is not None else tcfg.min_free_s
        need = 1.1 * session_bytes_per_s(layout, 1.0 / self.dt_s, tcfg.chunk_records) * seconds
        free = check_free_space(path.parent, need)
        log.info("session file %s: %.0f MB free, %.0f MB planned", path, free / 1e6, need / 1e6)

    def recording_status(self) -> dict[str, Any]:
        """The session recording's health (snapshot, summary): see SessionWriter.recording_status."""
        w = self.writer
        if w is None:
            return {
                "ok": True,
                "error": "",
                "errno": None,
                "records_written": 0,
                "records_lost": 0,
                "bytes_written": 0,
                "file": self.session_file,
                "enabled": False,
            }
        return {**w.recording_status(), "enabled": True}

    def _watch_recording(self) -> None:
        """Off the tick: the first writer error is published to every client and the session file
        log at once (the writer thread has logged it). The exercise goes on: losing the recording
        is not a reason to move or drop the arm."""
        w = self.writer
        if w is None or self._recording_failed or w.error is None:
            return
        self._recording_failed = True
        st = w.recording_status()
        self.last_error = f"recording failed: {st['error']} ({st['records_lost']} records lost so far)"
        log.error("%s; the session continues unrecorded", self.last_error)
        if self.control is not None:
            self.control.publish_event(
                {
                    "kind": "recording_failed",
                    "t_s": self.t_s,
                    "error": st["error"],
                    "errno": st["errno"],
                    "records_lost": st["records_lost"],
                    "file": st["file"],
                }
            )

    def close(self) -> None:
        """Shut down the drive (disable + release the bus), the socket and the writer. Idempotent."""
        self.notifier.stopping(f"final state {self.sup.state.value}")
        self._hk_stop.set()
        if self._housekeeper is not None:
            self._housekeeper.join(timeout=2.0)
            self._housekeeper = None
        self._drain_events()
        if self.drive is not None:
            try:
                self.drive.shutdown()
            except Exception as err:  # noqa: BLE001 - shutdown must go on
                log.error("drive shutdown failed: %s", err)
        self._close_can_trace()  # after the drive's shutdown: its last frames are in the trace
        if self.patient_id is not None:
            try:
                self._end_session()
            except Exception as err:  # noqa: BLE001
                log.error("could not record the session: %s", err)
        if self.writer is not None:
            try:
                if self._summary is not None:
                    self.writer.set_end_metadata({"summary": jsonable(self._summary)})
                self.writer.close()
            except Exception as err:  # noqa: BLE001
                log.error("session writer close failed: %s", err)
            self.writer = None
        self.reports.finish()  # the session file is complete now: make the reports still due
        if self.control is not None:
            try:
                self.control.close()
            except Exception as err:  # noqa: BLE001
                log.error("control socket close failed: %s", err)
            self.control = None
        self._restore_signals()

    def __enter__(self) -> HilService:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- signals --------------------------------------------------------------------------------
    def request_stop(self, reason: Reason = Reason.SHUTDOWN) -> None:
        """Ask for an orderly stop (thread- and signal-safe: sets flags only)."""
        self._signals += 1
        self._stop_reason = reason
        self._stop_requested = True

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002
        self.request_stop(Reason.SHUTDOWN)

    def _install_signal_handlers(self) -> None:
        if not self._install_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (
            signal.SIGTERM,
            signal.SIGINT,
            signal.SIGHUP,
        ):  # SIGHUP: a closed terminal stops it orderly
            self._old_handlers[sig] = signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            try:
                signal.signal(sig, old)
            except (ValueError, TypeError):
                pass
        self._old_handlers.clear()

    # ==========================================================================================
    # Running
    # ==========================================================================================
    def run(self) -> dict[str, Any]:
        """Run the loop until a stop completes; return the summary (see :meth:`summary`).

        Raises:
            OperationError: A failure the loop could not turn into a safe state (the drive is
                still shut down by :meth:`close`).
        """
        if not self._opened:
            self.open()
        self._install_signal_handlers()
        self._housekeeper = threading.Thread(target=self._housekeeping, name="hil-housekeeping", daemon=True)
        self._housekeeper.start()
        loop = self.loop
        self._t0_ns = time.perf_counter_ns()
        self.sup.reset(0.0)
        tick = self._tick
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(self.cfg.service.gil_switch_interval_s)
        self.gil_switch_interval_s = sys.getswitchinterval()
        try:
            with gc_frozen():
                loop.start()
                while not self._done:
                    loop.wait_next()
                    tick()
                    loop.tick_done()
        finally:
            sys.setswitchinterval(old_switch)
            loop.tick_done()
            # whatever happened: command zero and ask the drive to stop before the summary
            self._final_drive_safe()
        self._drain_events()
        self._summary = self.summary()
        return self._summary

    # -- what the stages own, read by the snapshot, the cold paths and the tests -------------------
    @property
    def hold_rad(self) -> float:
        """The angle held in HOLDING, where STOPPING lowers from (rad; the reference stage's)."""
        return self._s_reference.hold_rad

    @hold_rad.setter
    def hold_rad(self, value: float) -> None:
        self._s_reference.hold_rad = value

    @property
    def theta_ref_rad(self) -> float:
        """The last tick's reference angle (rad)."""
        return self._s_reference.theta_ref_rad

    @property
    def dtheta_ref_rad_s(self) -> float:
        """The last tick's reference velocity (rad/s)."""
        return self._s_reference.dtheta_ref_rad_s

    @property
    def ddtheta_ref_rad_s2(self) -> float:
        """The last tick's reference acceleration (rad/s^2)."""
        return self._s_reference.ddtheta_ref_rad_s2

    @property
    def est_updates(self) -> int:
        """Ticks the estimators were updated on."""
        return self._s_estimate.est_updates

    @property
    def untracked_samples(self) -> int:
        """Samples the estimators skipped for a tracking error (the reference regressor)."""
        return self._s_estimate.untracked_samples

    @property
    def ddtheta_ref_used_rad_s2(self) -> float:
        """The reference acceleration given to the estimators this tick (rad/s^2)."""
        return self._s_estimate.ddref_used_rad_s2

    @property
    def ff_h_nm(self) -> float:
        """The last tick's feed-forward of the human's gravity torque (N m)."""
        return self._s_feedforward.ff_h_nm

    @property
    def torque_nm(self) -> float:
        """The last tick's limited torque command (N m)."""
        return self._s_pid.torque_nm

    @property
    def offset_nm(self) -> float:
        """The last tick's limited torque offset (gravity and feed-forward) (N m)."""
        return self._s_pid.offset_nm

    @property
    def current_ref_a(self) -> float:
        """The motor current the last tick commanded (A)."""
        return self._s_pid.current_ref_a

    def step(self, n: int = 1) -> None:
        """Run ``n`` ticks exactly as :meth:`run`'s loop does: wait for the period, tick, account.

        The one way tests, tools and the fault matrix drive the service in-process, tick by
        tick: in lockstep each wait returns at once and the tick waits for the drive's answer to
        its SYNC, so the run is deterministic; in real time each wait sleeps to the deadline.
        Everything else :meth:`run` owns stays with the caller: no signal handlers, no
        housekeeping thread (transitions queue until :meth:`close`), no GIL switch interval, no
        frozen GC, no final safe command. Open the service and reset the supervisor first::

            svc.open()
            svc.sup.reset(0.0)
            svc.step(1000)

        Raises:
            OperationError: The service is not open (ticking a closed service would command a
                drive nobody set up).
        """
        if not self._opened:
            raise OperationError("HilService.step() before open(): open the service first")
        loop = self.loop
        tick = self._tick
        for _ in range(n):
            loop.wait_next()
            tick()
            loop.tick_done()

    def _final_drive_safe(self) -> None:
        d = self.drive
        if d is None:
            return
        try:
            d.write(0.0, 0.0)
            st = self.sup.state
            if st in TORQUE_STATES or st is S.ENABLING:
                d.request_quick_stop()
            # no orderly stop completed: a drive that still holds the arm is left holding it
            # (its quick stop) at shutdown, never disabled where the arm would fall
            d.hold_on_shutdown = st is not S.IDLE
            d.send_sync()
        except Exception as err:  # noqa: BLE001
            log.error("final safe command failed: %s", err)

    @realtime
    def _tick(self) -> None:
        """One period: the stages of hil/service/tick, in order, through the one frame."""
        fr = self._frame
        try:
            clock(self, fr)
            drive_state(self, fr)  # 1. drive state
            state_filter(self, fr)  # 2. filter and observer
            observer(self, fr)
            self._s_patient.update(fr)  # the patient's torque: holds the estimators, yields
            self._s_estimate.update(fr)  # 3. estimators and feed-forward
            self._s_feedforward.update(fr)
            supervise(self, fr)  # 4. supervisor: watchdogs and state
            self._s_reference.update(fr)  # 5. reference and PID (the supervisor's limits)
            self._s_pid.update(fr)
            command_out(self, fr)  # 6. command out
            rec = self._record
            if rec is not None:
                rec.update(fr)  # 7. telemetry
            control(self, fr)  # 8. commands, autostart, end
        except Exception as err:  # noqa: BLE001 - the tick's one exception policy
            self._on_tick_exception(err)

    def _on_tick_exception(self, err: Exception) -> None:
        """The tick's one exception policy (cold: allocates and logs, once per failing tick).

        Any exception out of any stage ends in the defined safe state: FAULT (latched), a zero
        command and the drive's quick stop, which holds the arm (0x605A = 6). The process and the
        loop go on, so the control socket keeps answering (this tick's commands are still
        served when a stage before them failed) and, after ``ack_fault``, the clinician can lower
        the arm with ``stop_exercise`` like after any fault. A stage that fails on every tick
        keeps the service in FAULT with the drive holding; the count and the last error say so.
        """
        tb = err.__traceback__
        inner = tb.tb_next if tb is not None else None
        # a stage object's ``name`` (its method is ``update``), else the stage function's name
        owner = inner.tb_frame.f_locals.get("self") if inner is not None else None
        stage = getattr(owner, "name", None) or (inner.tb_frame.f_code.co_name if inner is not None else "?")
        self.tick_exceptions += 1
        self.tick_exception_stage = stage
        self.last_error = f"internal error in tick stage {stage}: {type(err).__name__}: {err}"
        if self.tick_exceptions <= 10 or self.tick_exceptions % 1000 == 0:
            log.error("%s (%d so far)", self.last_error, self.tick_exceptions, exc_info=err)
        t = self.t_s
        sup = self.sup
        sup.fault(t, Reason.TICK_EXCEPTION)
        d = self.drive
        if d is not None:
            try:
                d.write(0.0, 0.0)
                if sup.drive_request is DriveRequest.QUICK_STOP:
                    d.request_quick_stop()
                    sup.clear_request()
                if not self.lockstep:
                    d.send_sync()
            except Exception as err2:  # noqa: BLE001 - the drive's heartbeat reaction remains
                self.tick_errors += 1
                log.error("safe command after the tick exception failed: %s", err2)
        try:
            st = sup.state
            if st is not self._prev_state:
                self._on_state_change(self._prev_state, st, t, self.theta_rad)
                self._prev_state = st
        except Exception as err3:  # noqa: BLE001 - the state is latched regardless
            log.error("state change after the tick exception failed: %s", err3)
        ctl = self.control
        if ctl is not None and stage not in ("control", "control_commands", "autostart", "end_of_run"):
            try:
                control(self, self._frame)  # commands answered, the end of the run still seen
            except Exception as err4:  # noqa: BLE001
                log.error("control stage after the tick exception failed: %s", err4)

    @realtime
    def presence_armed(self) -> bool:
        """The presence rule watches the present exercise: ``required``, or ``declared`` and a
        dashboard heard since the exercise began (or within the timeout before)."""
        rule = self._presence_rule
        if rule == "off" or self.control is None:
            return False
        if rule == "required":
            return True
        return bool(self.control.presence_s >= self._exercise_begun_s - self._presence_timeout_s)

    @realtime
    def presence_missing(self, now_s: float) -> bool:
        """No dashboard heard within ``control.presence_timeout_s`` of ``now_s`` (monotonic)."""
        ctl = self.control
        return ctl is None or now_s - ctl.presence_s > self._presence_timeout_s

    def _on_presence_lost(self, t: float, silent_s: float) -> None:
        """No dashboard for ``silent_s`` during an exercise it watched: the exercise stops along
        its path (the pause ramp) and the arm is held, with the reason the dashboard shows when
        it comes back (cold: once per exercise)."""
        self.presence_holds += 1
        self.runner.pause()
        self.sup.request_pause(t, Reason.PRESENCE_LOST, silent_s, self._presence_timeout_s)
        log.warning(
            "no clinician's dashboard heard for %.2f s (control.presence_timeout_s %.2f s): "
            "exercise stopped, holding the arm",
            silent_s,
            self._presence_timeout_s,
        )

    def _on_control_dead(self, t: float) -> None:
        """The control server's thread died: nobody can e-stop through the socket. Rare: allocates.

        The exercise pauses into HOLDING (the arm is held, never dropped: a lost e-stop path is not
        a reason to let it fall); housekeeping restarts the server off the tick."""
        self._control_dead = True
        self.control_deaths += 1
        err = self.control.error
        self.last_error = f"control server died ({err!r}); exercise paused, restarting the server"
        log.error("%s", self.last_error)
        if self.sup.state is S.EXERCISING:
            self.execute("pause_exercise")

    def _bus_health(self) -> dict[str, Any]:
        """The driver's bus-health counters (off the tick)."""
        return _bus_health_of(self.drive)

    def _restart_control(self) -> None:
        ctl = self.control
        if ctl is None or not self._control_dead:
            return
        try:
            ctl.restart()
            self._control_dead = False
            log.warning("control server restarted at %s (%d deaths so far)", ctl.path, self.control_deaths)
        except Exception as err:  # noqa: BLE001 - try again on the next round
            log.error("control server restart failed: %s", err)

    def _handle_stop_request(self, t: float) -> None:
        sup = self.sup
        if self._stop_t_s == math.inf:
            self._stop_t_s = t + self.cfg.service.shutdown_timeout_s
            sup.request_stop(t, self._stop_reason)
            self._autostart_pending = False
        if self._signals >= 2 and sup.state in TORQUE_STATES:
            sup.fault(t, Reason.SHUTDOWN)  # second signal: drop to the drive's quick stop now

    def _perform_request(self, req: DriveRequest, theta: float) -> None:
        d = self.drive
        if TYPE_CHECKING:  # opened: requests come from the tick, which runs after open()
            assert d is not None
        failed: HilError | None
        try:
            if req is DriveRequest.ENABLE:
                d.request_enable()
            elif req is DriveRequest.DISABLE:
                d.request_disable()
            elif req is DriveRequest.QUICK_STOP:
                d.request_quick_stop()
            elif req is DriveRequest.FAULT_RESET:
                d.request_fault_reset()
            elif req is DriveRequest.RESUME:
                d.request_resume_hold()  # transition 16: torque never removed
            elif req is DriveRequest.RECOVER:
                if d.reinit_required:
                    self._reinitialise_drive()  # it rebooted: the full start-up and its read-back
                else:
                    d.request_recover()  # NMT start, counters re-synchronised
                self._first_sample = True  # the filter is re-seeded from the first fresh sample
            if req is DriveRequest.ENABLE or req is DriveRequest.RESUME:
                rs = getattr(d, "resync_feedback", None)
                if rs is not None:
                    rs()
        except HilError as err:
            failed = err
        else:
            failed = None
        if self.sup.reseed:
            # Entering HOLDING from ENABLING (or STOPPING): hold where the arm is, no jump.
            self.pid.reset()
            self.hold_rad = self.sup.hold_rad
        self.sup.clear_request()
        if failed is not None:
            self._request_failed(req, failed)

    def _request_failed(self, req: DriveRequest, err: HilError) -> None:
        """A drive request failed (cold): it surfaces as a FAULT, whose quick stop holds the arm."""
        self.tick_errors += 1
        self.request_failures += 1
        self.last_error = f"drive request {req.name} failed: {err}"
        log.error("%s", self.last_error)
        self.sup.fault(self.t_s, Reason.DRIVE_REQUEST_FAILED)

    def _on_yield(self, t: float, theta: float) -> None:
        """A spasm or an obstacle (rare: from the tick): stop the trajectory, hold compliantly.

        The trajectory ends at once (no slowing: the robot must not push on along it), the
        supervisor goes to HOLDING with the reason, and the tick commands the compliant hold
        (hil/service/tick/interaction.py) until the patient's torque has relaxed."""
        ia = self.interaction
        ia.yielded = True
        ia.events += 1
        ia.yield_t_s = t
        ia.yield_v0_rad_s = self.dtheta_rad_s
        run = self.runner
        traj_active = run.active
        run.active = False
        run.done = False
        run.paused = False
        run.stopping = False
        self.hold_rad = theta
        self.pid.reset()
        det = ia.yield_det
        self.sup.begin_yield(ix.yield_budget_nm(det.limit_nm))
        if traj_active or self.sup.state is S.EXERCISING:
            self.sup.exercise_yielded(t, det.event_torque_nm, det.limit_nm)

    def _on_yield_released(self, theta: float) -> None:
        """The patient's torque relaxed (or the clinician restarts): a stiff hold where the arm is."""
        ia = self.interaction
        ia.yielded = False
        self.sup.end_yield()
        if ia.events > ia.ready:  # ended before its kind was known: the patient's torque persisted
            ia.yield_det.classified = True
            ia.ready = ia.events
        ia.yield_det.rearm()
        self.hold_rad = theta
        self.pid.reset()

    def interaction_event(self, k: int) -> dict[str, Any]:
        """The session/control event of the last yield (off the tick; contract ``last_event``)."""
        from hil.core.interaction import EVENT_KINDS, event_text

        det = self.interaction.yield_det
        return {
            "kind": EVENT_KINDS[det.event_kind],
            "angle_rad": det.event_angle_rad,
            "t_s": det.event_t_s,
            "torque_nm": det.event_torque_nm,
            "text": event_text(det.event_kind, det.event_angle_rad, det.event_torque_nm, det.limit_nm),
            "count": k,
        }

    def _reinitialise_drive(self) -> None:
        """The drive rebooted and a fault was acknowledged: its full start-up again (blocking,
        a cold path: nothing is powered). A failure keeps it unverified: enabling stays refused."""
        d = self.drive
        assert d is not None
        try:
            d.reinitialise()
        except HilError as err:
            self.last_error = f"re-initialising the drive failed: {err}"
            log.error("%s", self.last_error)
            self.tick_errors += 1

    def _plausibility_verdict(self, t: float) -> None:
        """The check at enable ended (rare): tell the supervisor, which refuses or lets go."""
        pl = self.plaus
        if TYPE_CHECKING:  # called once the check ended: there is a verdict
            assert pl.verdict is not None
        mismatch = (
            history_mismatch(self, pl.ratio, pl.g_model, pl.target_rad - pl.start_rad)
            if pl.verdict is Reason.PLAUSIBLE
            else None
        )
        if mismatch is not None:  # the drive is right, the patient's history is not theirs
            stored, measured = mismatch
            self.last_error = format_reason(Reason.IMPLAUSIBLE_HISTORY, stored, measured, self.sup.state)
            log.error("%s", self.last_error)
            self.sup.plausibility_failed(
                t, Reason.IMPLAUSIBLE_HISTORY, stored, measured, reversed_direction=False
            )
        elif pl.verdict is Reason.PLAUSIBLE:
            self.sup.plausibility_passed(t, pl.ratio, pl.motion_ratio)
        else:
            self.last_error = format_reason(pl.verdict, pl.value, pl.limit, self.sup.state)
            self.sup.plausibility_failed(
                t, pl.verdict, pl.value, pl.limit, reversed_direction=pl.reversed_direction
            )

    def _on_state_change(self, frm: SupervisorState, to: SupervisorState, t: float, theta: float) -> None:
        self._s_estimate.on_state_change(frm, to, t)
        if to is S.HOLDING:
            # after each fresh enable; after a resumed hold only if the check had not passed yet
            # (a fault during the check), or no exercise could ever start
            sup = self.sup
            if (
                frm is S.ENABLING
                and self.cfg.safety.plausibility_check
                and (sup.reason is Reason.ENABLED or (sup.reason is Reason.RESUMED and not sup.plausible))
            ):
                fe = self.ff_estimator
                g_h = fe.g_h_nm if fe is not None else self.cfg.estimators.g_h0_nm
                self.plaus.begin(t, self.sup.hold_rad, g_h)
        elif to is S.EXERCISING:
            self._exercise_begun_s = time.monotonic()  # the presence rule watches from here
            run = self.runner
            if run.active and run.paused or run.active and run.stopping:
                run.resume()
            else:
                self.pid.reset()
                if frm is S.ENABLING or not math.isfinite(self.hold_rad):
                    self.hold_rad = theta
                nt = self._next_traj
                self.interaction.begin(self.interaction.next_params)
                self.rom_achieved_min_rad = math.inf  # a new exercise: its own range of motion
                self.rom_achieved_max_rad = -math.inf
                from hil.core.excitation import (
                    make_exercise,  # a fresh copy of the plan (its design is cached)
                )

                run.begin(
                    make_exercise(
                        nt.kind,
                        amplitude_rad=nt.amplitude_rad,
                        period_s=nt.period_s,
                        centre_rad=nt.centre_rad,
                        repetitions=nt.repetitions,
                        ramp_s=nt.ramp_s,
                    ),
                    self.hold_rad,
                    self._stop_speed,
                )
                if self.writer is not None:  # the report's exercise parameters (rare: a dict is fine)
                    ia = self.interaction.params  # the patient in the loop (docs/interaction.md)
                    kind = "identification" if getattr(nt, "kind", "") == "identification" else ia.kind
                    setup = {
                        "exercise_kind": kind,
                        "interaction_limit_nm": ia.interaction_limit_nm,
                        "assist_min": ia.assist_min,
                        "assist_max": ia.assist_max,
                        "resist_damping_nms_per_rad": ia.resist_damping_nms_per_rad,
                        "resist_stiffness_nm_per_rad": ia.resist_stiffness_nm_per_rad,
                    }
                    ev = exercise_event(t, nt, self.ff.support_target, self.patient_id, setup)
                    self.writer.log_event(ev)
        elif to is S.STOPPING:
            self.lowering.active = False
            self.lowering.done = False
            if not self.runner.active:
                self.hold_rad = self.theta_ref_rad if frm in TORQUE_STATES else self.sup.hold_rad
        elif to in (S.IDLE, S.FAULT, S.ESTOP):
            if self.interaction.yielded:  # a compliant hold does not outlive the power stage
                self._on_yield_released(theta)
            self.runner.active = False
            self.runner.done = False
            self.pid.reset()
            if to is S.IDLE and frm in (S.FAULT, S.ESTOP):
                if TYPE_CHECKING:  # state changes come from the tick, which runs after open()
                    assert self.drive is not None
                try:
                    self.drive.request_disable()
                except HilError:
                    self.tick_errors += 1

    # ==========================================================================================
    # Commands (rare; may allocate)
    # ==========================================================================================
    def _handle_command(self, cmd: Any, t: float) -> None:
        try:
            ok, reason, data = self._dispatch(cmd.name, cmd.args, t)
        except CommandRejected as err:
            ok, reason, data = False, err.reason, None
        except HilError as err:
            ok, reason, data = False, str(err), None
        except Exception as err:
            # a bug behind a command: the client gets its answer, then the tick's policy faults
            self.control.reply(cmd, False, f"internal error: {type(err).__name__}: {err}", None)
            raise
        self.control.reply(cmd, ok, reason, data)

    def execute(
        self, name: str, args: dict[str, Any] | None = None
    ) -> tuple[bool, str, dict[str, Any] | None]:
        """Run a control command directly (tests, the CLI): returns (ok, reason, data)."""
        try:
            return self._dispatch(name, args or {}, self.t_s)
        except CommandRejected as err:
            return False, err.reason, None

    def _set_current_envelope(self, amplitude_rad: float, period_s: float, centre_rad: float) -> float:
        """The current clamp for the planned exercise (hil.service.safety.exercise_current_need_a)."""
        from hil.service.safety import exercise_current_need_a

        j_h, g_h = self._env_patient
        need = exercise_current_need_a(
            self.cfg.robot, j_h, g_h, amplitude_rad, period_s, centre_rad, self.cfg.safety
        )
        return self.sup.set_current_envelope(need)

    def _refuse(self, r: Reason | None, value: float = 0.0, limit: float = 0.0) -> tuple[bool, str, None]:
        if r is None:
            return True, "", None
        return False, format_reason(r, value, limit, self.sup.state), None

    def _dispatch(self, name: str, args: dict[str, Any], t: float) -> tuple[bool, str, dict[str, Any] | None]:
        sup = self.sup
        run = self.runner
        if name == "estop":
            sup.request_estop(t, Reason.ESTOP_SOCKET)
            return True, "e-stop", None
        if name == "start_exercise":
            if sup.state is S.EXERCISING and not (run.paused or run.stopping):
                return True, "already exercising", None
            if sup.state is S.HOLDING and run.active and run.stopping:
                return False, "refused: the exercise is still stopping", None
            if self.interaction.yielded and sup.state is S.HOLDING:
                self._on_yield_released(self.theta_rad)  # the clinician goes on: a new exercise
            if self._presence_rule == "required" and self.presence_missing(time.monotonic()):
                return self._refuse(Reason.REFUSED_NO_PRESENCE)
            r = sup.request_start(t)
            if r is Reason.REFUSED_MOVING:
                return self._refuse(r, abs(self.dtheta_rad_s), sup.limits.start_max_velocity_rad_s)
            if r is Reason.REFUSED_STO and self.drive is not None:
                # a fault reset never powers the drive; if the e-stop has been released the drive
                # clears its STO fault ("no error" EMCY) and the next start is not refused
                self.drive.request_fault_reset()
            if r is Reason.REFUSED_BRAKE_TEST or r is Reason.REFUSED_BRAKE_UNTESTED:
                return False, self.brake_refusal_text(r), None
            if (
                r is Reason.REFUSED_NOT_REFERENCED
                or r is Reason.REFUSED_NOT_VERIFIED
                or r is Reason.REFUSED_STO
            ):
                return False, f"{format_reason(r, 0.0, 0.0, sup.state)}: {self.reference_status()}", None
            return self._refuse(r, self.theta_rad)
        if name == "pause_exercise":
            if sup.state is not S.EXERCISING:
                return self._refuse(sup.request_pause(t))
            run.pause()
            return self._refuse(sup.request_pause(t))
        if name == "stop_exercise":
            if sup.state is S.EXERCISING:
                run.stop()
                return self._refuse(sup.request_pause(t, Reason.EXERCISE_STOPPED))
            if sup.state is S.HOLDING and run.active:
                run.stop()
                return True, "exercise stopping", None
            return self._refuse(sup.request_stop(t, Reason.STOP_REQUESTED))
        if name == "set_exercise":
            if sup.state is S.EXERCISING or run.active:
                return False, "refused: cannot change the exercise while it runs; stop it first", None
            cur = self._next_traj
            cur_ia = self.interaction.next_params
            params = {
                "amplitude_rad": args.get("amplitude_rad", cur.amplitude_rad),
                "period_s": args.get("period_s", cur.period_s),
                "centre_rad": args.get("centre_rad", cur.centre_rad),
                "repetitions": args.get("repetitions", cur.repetitions),
                "kind": args.get("kind", cur_ia.kind),
            }
            from hil.core.interaction import InteractionParams

            try:
                ia_params = InteractionParams(
                    kind=params["kind"],
                    **{k: args.get(k, getattr(cur_ia, k)) for k in INTERACTION_ARGS},
                )
            except ConfigError as err:
                return False, f"refused: {err}", None
            from hil.core.excitation import make_exercise

            ramp = min(self.exercise_cfg.ramp_s, 0.5 * params["repetitions"] * params["period_s"])
            try:
                traj = make_exercise(
                    params["kind"],
                    amplitude_rad=params["amplitude_rad"],
                    period_s=params["period_s"],
                    centre_rad=params["centre_rad"],
                    repetitions=params["repetitions"],
                    ramp_s=ramp,
                )
            except ConfigError as err:
                return False, f"refused: {err}", None
            why = sup.limits.plan_refusal(traj)  # range and peak speed, with the number exceeded
            if why is not None:
                return False, f"refused: {why}", None
            self._next_traj = traj
            self.interaction.next_params = ia_params
            self.current_clamp_a = self._set_current_envelope(
                params["amplitude_rad"], params["period_s"], params["centre_rad"]
            )
            params.update({k: getattr(ia_params, k) for k in INTERACTION_ARGS})
            return True, "", {"exercise": params}
        if name == "set_support":
            self.ff.set_support(args["level"])
            return True, "", {"support_level": self.ff.support_target}
        if name == "ack_fault":
            r = sup.ack_fault(t, self.drive.state.phase if self.drive is not None else DrivePhase.OFFLINE)
            if r is None:
                self._first_sample = True  # re-seed the filter from the next fresh sample
                return True, sup.reason_text(), None
            return self._refuse(r)
        if name == "start_session":
            refusal = self._start_session(
                args["patient_id"], args.get("side"), args.get("confirm_patient_id")
            )
            return (
                (False, refusal, None)
                if refusal
                else (True, "", {"patient_id": self.patient_id, "file": self.session_file})
            )
        if name == "end_session":
            if self.patient_id is None:
                return False, "refused: no session is active", None
            rec = self._end_session()
            return True, "", rec
        if name in SESSION_NOTE_COMMANDS:
            return self.reports.session_note(name, args, t)
        return False, f"unknown command {name!r}", None

    def brake_refusal_text(self, r: Reason) -> str:
        """A brake-test refusal with both numbers, the arm's motion against the closed brake and
        the limit (off the tick); the test's own words are in :meth:`reference_status`."""
        res = getattr(self.drive, "brake_test", None)
        moved = res.motion_rad if res is not None else 0.0
        return format_reason(r, moved, self.cfg.safety.brake_test_max_motion_rad, self.sup.state)

    def reference_status(self) -> str:
        """The drive's position reference and set-up verification, in words (off the tick)."""
        d = self.drive
        if d is None:
            return "no drive"
        parts = [d.reference_text or ("referenced" if d.position_referenced else "not referenced")]
        if d.sto_active:
            parts.insert(0, "the hardware e-stop is pressed (STO active)")
        brake = getattr(d, "brake_test_text", "")
        if brake:
            parts.append(brake)
        if not d.setup_verified:
            parts.append(
                f"set-up not verified ({getattr(d, 'reboot_text', '') or 'not read back'}): "
                "acknowledge the fault to re-initialise the drive"
            )
        return "; ".join(parts)

    def _patient_store(self) -> Any:
        return patient_store(self)

    def _start_session(
        self, patient_id: str, side: str | None = None, confirm_patient_id: str | None = None
    ) -> str:
        """Start a session; returns '' or the refusal reason (hil.service.session)."""
        refusal = start_session(self, patient_id, side, confirm_patient_id)
        if not refusal:
            self.interaction.new_session()
        return refusal

    def session_clinical(self) -> dict[str, Any]:
        """The session's therapist, arm side, pain ratings and the patient's last exercise
        (the snapshot's ``session`` mapping; hil.service.session)."""
        return session_clinical(self)

    def _end_session(self) -> dict[str, Any]:
        return end_session(self)

    # ==========================================================================================
    # Off the tick: housekeeping, snapshots, summary
    # ==========================================================================================
    def _housekeeping(self) -> None:
        while not self._hk_stop.wait(0.05):
            try:
                if self._control_dead:
                    self._restart_control()
                self._watch_recording()
                self._drain_events()
                self.reports.poll()
                self.watchdog.poll()
            except Exception as err:  # noqa: BLE001 - never kill the thread
                log.error("housekeeping: %s", err)

    def _drain_events(self) -> None:
        ia = self.interaction
        while ia.published < ia.ready:
            ia.published = ia.ready  # the last event's details (events are seconds apart)
            last = self.interaction_event(ia.ready)
            # the contract's last_event fields; its kind (spasm, obstacle) as "event"
            ev = {"type": "event", **last, "event": last["kind"], "kind": "interaction"}
            self.events.append(ev)
            log.warning("interaction: %s", last["text"])
            if self.control is not None:
                self.control.publish_event(ev)
            if self.writer is not None:
                self.writer.log_event(ev)
        for ev in self.sup.drain_events():
            self.events.append(ev)
            lvl = logging.WARNING if ev["to"] in ("fault", "estop") else logging.INFO
            log.log(lvl, "supervisor %s -> %s at %.3f s: %s", ev["from"], ev["to"], ev["t_s"], ev["reason"])
            if self.control is not None:
                self.control.publish_event(ev)
            if self.writer is not None:
                self.writer.log_event(ev)

    def snapshot(self) -> dict[str, Any]:
        """The control-socket snapshot (``get_status``, ``subscribe``; docs/reference/protocol.md). Called off the tick."""
        sup = self.sup
        ff = self.ff
        run = self.runner
        traj = run.traj if run.active else self._next_traj
        st = self.drive.state if self.drive is not None else None
        ls = self.loop.stats
        try:
            summ = ls.summary(self.loop.mode)
            loop = {
                "rate_hz": summ.rate_hz,
                "ticks": summ.ticks,
                "missed": summ.missed,
                "wake_p50_us": summ.wake_p50_us,
                "wake_p99_us": summ.wake_p99_us,
                "wake_max_us": summ.wake_max_us,
                "longest_miss_streak": summ.longest_miss_streak,
            }
        except Exception:  # noqa: BLE001 - racing the loop's counters
            loop = {}
        now = time.monotonic()
        ctl = self.control
        heard = ctl.presence_s if ctl is not None else 0.0
        return {
            "presence": {
                "rule": self._presence_rule,
                "timeout_s": self._presence_timeout_s,
                "heard_s_ago": now - heard if heard > 0.0 else None,
                "watching": sup.state is S.EXERCISING and self.presence_armed(),
                "holds": self.presence_holds,
            },
            "t_s": self.t_s,
            "state": sup.state.value,
            "state_reason": sup.reason_text(),
            "theta_rad": self.theta_rad,
            "theta_ref_rad": self.theta_ref_rad,
            "dtheta_rad_s": self.dtheta_rad_s,
            "current_a": self.current_a,
            "ff_nm": self.offset_nm,
            "ff_human_nm": self.ff_h_nm,
            "ff_active": ff.gain > 0.0,
            "ff_status": ff.status.value,
            "support_level": ff.support_target,
            "trusted": ff.trusted,
            "ff_estimator": self.ff_estimator.name if self.ff_estimator else None,
            "estimates": {
                e.name: {
                    "j_h_kgm2": e.j_h_kgm2,
                    "g_h_nm": e.g_h_nm,
                    "var_j_h": e.var_j_h,
                    "var_g_h": e.var_g_h,
                    "diverged": e.diverged,
                }
                for e in self.estimators
            },
            "exercise": {
                "running": sup.state is S.EXERCISING and not run.paused,
                "paused": run.paused,
                "rep_done": traj.repetitions_done if run.active else 0,
                "rep_planned": traj.repetitions,
                # the present or the last exercise's count: it survives an e-stop
                "last_rep_done": run.traj.repetitions_done,
                "last_rep_planned": run.traj.repetitions,
                "elapsed_s": run.tau_s if run.active else 0.0,
                "rom_min_rad": traj.rom_min_rad,
                "rom_max_rad": traj.rom_max_rad,
                "amplitude_rad": traj.amplitude_rad,
                "period_s": traj.period_s,
                "centre_rad": traj.centre_rad,
                "kind": traj.kind,
                "autostart_pending": self._autostart_pending,
                # the present or the last exercise from the end of its blend, every 1 kHz
                # sample; None before one
                "rom_achieved_min_rad": _num(self.rom_achieved_min_rad),
                "rom_achieved_max_rad": _num(self.rom_achieved_max_rad),
            },
            "interaction": self._interaction_snapshot(),
            "loop": loop,
            "bus": {
                "drive_phase": st.phase.value if st else "offline",
                "statusword": st.statusword if st else 0,
                "rx_ignored": st.rx_ignored if st else 0,
                "emcy_count": st.emcy_count if st else 0,
                "fault_code": st.fault_code if st else 0,
                "fault_text": st.fault_text if st else "",
                "heartbeat_age_s": (now - st.t_s) if st and st.t_s > 0 else None,
                **self._bus_health(),
            },
            "session": {
                "patient_id": self.patient_id,
                "started_at": self.session_started_at,
                "file": self.session_file,
                # what the clinician's screen shows beside the patient (hil.service.session)
                **self.session_clinical(),
            },
            # the anatomical convention of every angle a clinician reads (robot.anatomical_zero_rad)
            "clinical": {"anatomical_zero_rad": self.cfg.robot.anatomical_zero_rad},
            "limits": sup.limits.to_dict(),
            "recording": self.recording_status(),
            # feedback health: the angle and velocity above come from a fresh sample only when
            # fresh is true; otherwise they are the last MEASURED values, never extrapolated
            "feedback": {
                "fresh": self.fresh,
                "age_s": self.feedback_age_s,
                "latency_s": (self.drive.feedback_lag_periods * self.dt_s)
                if self.drive is not None
                else None,
                "drive_online": bool(st is not None and st.phase is not DrivePhase.OFFLINE),
            },
            "state_extrapolated": not self.fresh,
            # may the drive be enabled at all (issue 23): its position reference, its set-up read
            # back since it last booted, its safe torque off (the hardware e-stop)
            "readiness": {
                "position_referenced": bool(self.drive is not None and self.drive.position_referenced),
                "setup_verified": bool(self.drive is not None and self.drive.setup_verified),
                "sto_active": bool(self.drive is not None and self.drive.sto_active),
                "refusal": (r.name if (r := sup.reference_refusal()) is not None else None),
                "text": self.reference_status(),
            },
            "plausibility": {
                "required": sup.limits.plausibility_check,
                "passed": sup.plausible,
                "running": self.plaus.active,
                "ratio": _num(self.plaus.ratio),
                "motion_ratio": _num(self.plaus.motion_ratio),
                "current_ratio": _num(self.plaus.current_ratio),
                "verdict": self.plaus.verdict.name if self.plaus.verdict is not None else None,
                "reversed_direction": sup.reversed,
            },
        }

    def _interaction_snapshot(self) -> dict[str, Any]:
        """The snapshot's ``interaction`` mapping (CONTRACT-exercise; docs/interaction.md)."""
        from hil.core.interaction import ESTIMATE_PHASES, KINDS

        ia = self.interaction
        obs = ia.observer
        lo, hi = ia.rom_lo_rad, ia.rom_hi_rad
        return {
            "kind": KINDS[ia.kind] if self.runner.active else ia.next_params.kind,
            "patient_torque_nm": obs.tau_nm,
            "patient_torque_sigma_nm": obs.sigma_nm,
            "interaction_limit_nm": ia.yield_det.limit_nm
            if self.runner.active
            else ia.next_params.interaction_limit_nm,
            "assist_level": ia.assist_level,
            "robot_work_share": ia.robot_work_share,
            "active_rom_rad": [lo, hi] if hi >= lo else None,
            "yielded": ia.yielded,
            "events": ia.events,
            # once its kind is known (at most classify_s after the trip)
            "last_event": self.interaction_event(ia.ready) if ia.ready else None,
            "estimate_phase": ESTIMATE_PHASES[ia.estimate_phase_code],
        }

    def summary(self) -> dict[str, Any]:
        """Summary of the run (JSON-ready)."""
        ls = self.loop.summary().to_dict()
        loop = {
            k: ls[k]
            for k in (
                "rate_hz",
                "ticks",
                "missed",
                "wake_p50_us",
                "wake_p99_us",
                "wake_max_us",
                "longest_miss_streak",
                "missed_fraction",
                "late",
                "overruns",
                "skipped",
                "wake_p999_us",
                "cost_p50_us",
                "cost_p99_us",
                "cost_max_us",
                "mode",
            )
        }
        st = self.drive.state if self.drive is not None else None
        return {
            "loop": loop,
            "estimates": {
                e.name: {
                    "j_h": e.j_h_kgm2,
                    "g_h": e.g_h_nm,
                    "var_j_h": _num(e.var_j_h),
                    "var_g_h": _num(e.var_g_h),
                    "n_updates": e.n_updates,
                    "n_rejected": e.n_rejected,
                    "diverged": e.diverged,
                }
                for e in self.estimators
            },
            "feedforward": {
                "active_s": self.ff.active_s,
                "max_nm": self.ff.max_abs_nm,
                "estimator": self.ff_estimator.name if self.ff_estimator else None,
                "ever_trusted": self.ff.ever_trusted,
                "status": self.ff.status.value,
                "g_h_used_nm": self.ff.g_h_used_nm,
            },
            "final_state": self.sup.state.value,
            "final_reason": self.sup.reason_text(),
            "transitions": [
                {k: ev[k] for k in ("t_s", "from", "to", "reason")}
                for ev in self.events
                if ev.get("kind") == "transition"
            ],
            "safety_events": [
                {k: ev[k] for k in ("t_s", "code", "reason")}
                for ev in self.events
                if ev.get("kind") == "safety"
            ],
            "session_file": self.session_file,
            "can_trace_file": self.can_trace_file,
            "saturations": self.sup.saturations,
            "tpdo_missing": self.tpdo_missing,
            "irregular_samples": self.irregular_samples,
            "irregular_syncs": self.irregular_syncs,
            "untracked_samples": self.untracked_samples,
            "poll_timeouts": self.poll_timeouts,
            "tick_errors": self.tick_errors,
            "tick_exceptions": self.tick_exceptions,
            "tick_exception_stage": self.tick_exception_stage,
            "request_failures": self.request_failures,
            "last_error": self.last_error,
            "control_deaths": self.control_deaths,
            "control": _control_stats(self.control),
            "poll_errors": self.poll_errors,
            "bus_health": self._bus_health(),
            "recording": self.recording_status(),
            "ring_overflow": self.ring.overflow if self.ring is not None else 0,
            "drive": {
                "phase": st.phase.value,
                "fault_code": st.fault_code,
                "fault_text": st.fault_text,
                "emcy_count": st.emcy_count,
                "rx_ignored": st.rx_ignored,
            }
            if st
            else None,
            "realtime": self.realtime_report.to_dict() if self.realtime_report is not None else None,
            "gil_switch_interval_s": self.gil_switch_interval_s,
            "lockstep": self.lockstep,
        }


def _control_stats(ctl: Any) -> dict[str, Any] | None:
    if ctl is None:
        return None
    import dataclasses

    return dataclasses.asdict(ctl.stats())


def _bus_health_of(drive: Any) -> dict[str, Any]:
    if drive is None:
        return {"bus_ok": True, "rx_errors": 0, "duplicate_frames": 0, "bus_fault_text": ""}
    return {
        "bus_ok": bool(getattr(drive, "bus_ok", True)),
        "rx_errors": int(getattr(drive, "rx_errors", 0)),
        "duplicate_frames": int(getattr(drive, "duplicate_frames", 0)),
        "bus_fault_text": str(getattr(drive, "bus_fault_text", "")),
    }


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


__all__ = ["HilService", "ExerciseRunner", "STATE_CODES"]
