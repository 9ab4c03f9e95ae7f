"""Stage 2b and 5b, the patient in the loop (:mod:`hil.core.interaction`; docs/interaction.md).

:meth:`PatientTorque.update` runs after the observer, before the estimators: the patient's torque from
the RTOB's y and the trusted estimate, voluntary activity (which holds the estimate), the yield
detector (a spasm or an obstacle above ``interaction_limit_nm``), the adapted assistance, the
robot's share of the work and the patient's own range of motion.

:meth:`PatientTorque.exercise_torque` is called by the PID stage (hil/service/tick/reference.py): the torque of
the exercise's control law when it is not the PID's (``active``, ``assisted``, ``resistive``, the
compliant hold after a yield), and the reference the supervisor's tracking watchdog compares with
(the arm itself where the robot does not track).

State that lives across ticks is on :class:`InteractionState` (``svc.interaction``), built once
and given to the stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from hil.core import interaction as ix
from hil.core.hotpath import realtime
from hil.service.safety import SupervisorState as S
from hil.service.tick.frame import TickFrame

__all__ = ["InteractionState", "PatientTorque"]


class InteractionState:
    """The patient in the loop, as the service keeps it (one per service).

    Attributes:
        params: The clinician's settings of the running (or next) exercise.
        kind: Its kind code (:data:`hil.core.interaction.KINDS`).
        observer, activity, yield_det, adapter: The core's estimators and detectors.
        learning: The estimators may learn this tick (a passive kind, the patient passive).
        estimate_phase_code: Index into :data:`hil.core.interaction.ESTIMATE_PHASES`.
        yielded: The robot holds compliantly after a spasm/obstacle.
        events: Spasm/obstacle events this session; ``ready`` of them have their kind known,
            ``published`` of them went out as session and control events.
        residual_nm: The patient torque the exercise does not explain (Nm).
        expected_nm: The torque the exercise expects of the patient (resistive: the resistance).
        assist_level: The assisted mode's present assistance (NaN in other kinds).
        work_robot_j, work_patient_j: Positive work this repetition (J); ``share_last`` the last
            completed repetition's robot share (NaN before one).
        rom_lo_rad, rom_hi_rad: Range the patient moved this session in the non-passive kinds.
    """

    __slots__ = (
        "params",
        "kind",
        "next_params",
        "tune",
        "observer",
        "activity",
        "yield_det",
        "adapter",
        "learning",
        "estimate_phase_code",
        "yielded",
        "events",
        "published",
        "ready",
        "residual_nm",
        "expected_nm",
        "assist_level",
        "work_robot_j",
        "work_patient_j",
        "share_last",
        "rep_seen",
        "rom_lo_rad",
        "rom_hi_rad",
        "b_nms_per_rad",
        "f_s_nm",
        "dt_s",
        "yield_t_s",
        "yield_v0_rad_s",
    )

    def __init__(self, params: ix.InteractionParams, *, dt_s: float, g_rec_rad_s: float, robot: Any) -> None:
        tune = ix.InteractionTuning()
        self.tune = tune
        self.dt_s = dt_s
        self.params = params
        self.next_params = params
        self.kind = ix.kind_code(params.kind)
        self.observer = ix.PatientTorqueObserver(g_rec_rad_s, dt_s, tune.sigma_floor_nm)
        self.activity = ix.ActivityDetector(tune, dt_s)
        self.yield_det = ix.YieldDetector(tune, dt_s, params.interaction_limit_nm)
        self.adapter = ix.AssistAdapter(tune, dt_s, params.assist_min, params.assist_max)
        self.b_nms_per_rad = robot.b_nms_per_rad
        self.f_s_nm = robot.f_s_nm
        self.learning = True
        self.estimate_phase_code = 1
        self.yielded = False
        self.events = 0
        self.published = 0
        self.ready = 0
        self.residual_nm = math.nan
        self.expected_nm = 0.0
        self.assist_level = math.nan
        self.yield_t_s = 0.0
        self.yield_v0_rad_s = 0.0
        self.new_session()

    def new_session(self) -> None:
        """Forget the session's range, work and event count (a new patient session)."""
        self.work_robot_j = 0.0
        self.work_patient_j = 0.0
        self.share_last = math.nan
        self.rep_seen = 0
        self.rom_lo_rad = math.inf
        self.rom_hi_rad = -math.inf
        self.events = 0
        self.published = 0
        self.ready = 0

    def begin(self, params: ix.InteractionParams) -> None:
        """An exercise starts with ``params`` (off the tick: on the transition to EXERCISING)."""
        self.params = params
        self.kind = ix.kind_code(params.kind)
        self.yield_det.limit_nm = params.interaction_limit_nm
        self.yield_det.rearm()
        self.adapter.reset(params.assist_min, params.assist_max)
        self.work_robot_j = 0.0
        self.work_patient_j = 0.0
        self.rep_seen = 0

    @property
    def tracks(self) -> bool:
        """The robot's PID moves the arm along the trajectory (passive, identification)."""
        return self.kind == ix.PASSIVE or self.kind == ix.IDENTIFICATION

    @property
    def free(self) -> bool:
        """The robot does not track the trajectory: the patient moves the arm (active, resistive)."""
        return self.kind == ix.ACTIVE or self.kind == ix.RESISTIVE

    @property
    def robot_work_share(self) -> float:
        """The robot's share of the positive work in the last completed repetition (else this one)."""
        if math.isfinite(self.share_last):
            return self.share_last
        tot = self.work_robot_j + self.work_patient_j
        return self.work_robot_j / tot if tot > 0.0 else math.nan


class PatientTorque:
    """The patient-in-the-loop stage (module docstring): :meth:`update` after the observer,
    :meth:`exercise_torque` from the PID stage.

    Args:
        ia: The patient in the loop, as the service keeps it (:class:`InteractionState`).
        sup, runner, ff, ff_estimator, plaus: The supervisor, the exercise runner, the
            feed-forward, the estimator feeding it (or None), the plausibility check.
        env_patient: The envelope's patient (J_H, m_H g r_H), the prior before any estimate.
        on_yield, on_yield_released: The service's cold paths for a yield and its end.
    """

    __slots__ = (
        "ia",
        "sup",
        "runner",
        "ff",
        "ff_estimator",
        "plaus",
        "env_patient",
        "on_yield",
        "on_yield_released",
    )

    name = "patient_torque"

    def __init__(
        self,
        ia: InteractionState,
        *,
        sup: Any,
        runner: Any,
        ff: Any,
        ff_estimator: Any,
        plaus: Any,
        env_patient: tuple[float, float],
        on_yield: Callable[[float, float], None],
        on_yield_released: Callable[[float], None],
    ) -> None:
        self.ia = ia
        self.sup = sup
        self.runner = runner
        self.ff = ff
        self.ff_estimator = ff_estimator
        self.plaus = plaus
        self.env_patient = env_patient
        self.on_yield = on_yield
        self.on_yield_released = on_yield_released

    @realtime
    def update(self, fr: TickFrame) -> None:
        """The patient's torque, the activity and yield detectors (module docstring)."""
        ia = self.ia
        state = self.sup.state
        powered = state is S.HOLDING or state is S.EXERCISING
        if fr.fresh and powered:
            tau = self._estimate(fr)
            self._yield_watch(fr, tau)
            if state is S.EXERCISING and self.runner.on_trajectory:
                self._work_and_range(fr, tau)
        elif not powered:
            ia.learning = True
            ia.residual_nm = math.nan
            ia.observer.tau_nm = math.nan

    @realtime
    def _estimate(self, fr: TickFrame) -> float:
        """tau_p^ from the trusted estimate (else the estimator's present one, else the prior); the
        activity detector; whether the estimators may learn. Returns tau_p^ (Nm)."""
        ia = self.ia
        ff = self.ff
        fe = self.ff_estimator
        if ff.ever_trusted:
            j_h = ff.j_h_used_kgm2
            g_h = ff.g_h_used_nm
        elif fe is not None:
            j_h = fe.j_h_kgm2
            g_h = fe.g_h_nm
        else:
            j_h = self.env_patient[0]
            g_h = self.env_patient[1]
        if fe is not None:
            var_j = fe.var_j_h
            var_g = fe.var_g_h
        else:
            var_j = 0.25 * j_h * j_h
            var_g = 0.25 * g_h * g_h
        tau = ia.observer.update(fr.y_nm, fr.theta_rad, fr.dtheta_rad_s, j_h, g_h, var_j, var_g)
        active = ia.activity.update(tau, ia.observer.sigma_nm)
        kind = ia.kind
        passive_kind = kind == ix.PASSIVE or kind == ix.IDENTIFICATION
        # the estimate is held while the patient is active, once it has been trusted (before, the
        # residual is measured against the prior and means nothing), and always in the kinds where
        # the patient is meant to be active
        held = ia.yielded or (not passive_kind) or (active and ff.ever_trusted)
        ia.learning = not held
        ia.estimate_phase_code = 2 if held else (0 if kind == ix.IDENTIFICATION else 1)
        return tau

    @realtime
    def _yield_watch(self, fr: TickFrame, tau: float) -> None:
        """The yield detector on the unexplained torque; the yield and its end (cold paths)."""
        ia = self.ia
        state = self.sup.state
        residual = tau - ia.expected_nm
        ia.residual_nm = residual
        armed = state is S.EXERCISING or (state is S.HOLDING and not self.plaus.active)
        if armed and ia.yield_det.update(fr.t_s, residual, fr.theta_rad):
            self.on_yield(fr.t_s, fr.theta_rad)
        elif ia.yielded and ia.yield_det.released:
            self.on_yield_released(fr.theta_rad)
        if ia.yielded and ia.yield_det.classified:
            ia.ready = ia.events  # its kind is known: the event can go out

    @realtime
    def _work_and_range(self, fr: TickFrame, tau: float) -> None:
        """Positive work of the robot (y omega: y is the torque it puts on the forearm) and of the
        patient per repetition; the range the patient moved in the non-passive kinds."""
        ia = self.ia
        run = self.runner
        w = fr.dtheta_rad_s
        pr = fr.y_nm * w
        pp = tau * w
        dt = ia.dt_s
        if pr > 0.0:
            ia.work_robot_j += pr * dt
        if pp > 0.0:
            ia.work_patient_j += pp * dt
        reps = run.traj.repetitions_done
        if reps != ia.rep_seen:
            ia.rep_seen = reps
            tot = ia.work_robot_j + ia.work_patient_j
            if tot > 0.0:
                ia.share_last = ia.work_robot_j / tot
            ia.work_robot_j = 0.0
            ia.work_patient_j = 0.0
        if ia.kind != ix.PASSIVE and ia.kind != ix.IDENTIFICATION:
            th = fr.theta_rad
            if th < ia.rom_lo_rad:
                ia.rom_lo_rad = th
            if th > ia.rom_hi_rad:
                ia.rom_hi_rad = th

    @realtime
    def exercise_torque(self, fr: TickFrame) -> float:
        """The control law's torque for this tick (Nm) where the PID is not the exercise's; NaN where it is.

        Sets ``fr.limit_ref_rad``: the reference the supervisor's tracking watchdog compares with.
        """
        ia = self.ia
        state = fr.state
        theta = fr.theta_rad
        w = fr.dtheta_rad_s
        fr.limit_ref_rad = fr.ref_rad
        ia.expected_nm = 0.0
        run = self.runner
        if ia.kind != ix.PASSIVE and ia.kind != ix.IDENTIFICATION:
            # where the robot does not carry the whole arm, the patient carries the rest of its weight
            ia.expected_nm = self.ff.g_h_used_nm * fr.cos_theta - fr.ff_h_nm
        if ia.yielded:
            fr.limit_ref_rad = theta
            lim = self.sup.limits
            inset = ia.tune.yield_wall_inset_rad
            vr = ix.yield_velocity_ref(ia.yield_v0_rad_s, fr.t_s - ia.yield_t_s, ia.tune)
            return ix.compliant_hold_torque_nm(
                theta,
                w,
                lim.rom_min_rad + inset,
                lim.rom_max_rad - inset,
                ia.b_nms_per_rad,
                ia.f_s_nm,
                ia.tune,
                vr,
            )
        if not run.active or not (state is S.EXERCISING or state is S.HOLDING or state is S.STOPPING):
            ia.assist_level = math.nan if ia.kind != ix.ASSISTED else ia.adapter.level
            return math.nan
        kind = ia.kind
        tune = ia.tune
        if kind == ix.ACTIVE or kind == ix.RESISTIVE:
            fr.limit_ref_rad = theta
            traj = run.traj
            lo = traj.rom_min_rad
            hi = traj.rom_max_rad
            tq = (
                ix.friction_comp_nm(w, ia.b_nms_per_rad, ia.f_s_nm, tune)
                + ix.dither_nm(fr.t_s, w, ia.f_s_nm, tune)
                + ix.wall_torque_nm(theta, w, lo, hi, tune)
                + ix.speed_brake_nm(w, tune)
            )
            if kind == ix.RESISTIVE:
                p = ia.params
                r = ix.resistive_torque_nm(
                    theta, w, traj.centre_rad, p.resist_stiffness_nm_per_rad, p.resist_damping_nms_per_rad
                )
                ia.expected_nm -= r  # the patient pushes against the resistance: expected, not a spasm
                tq += r
            ia.assist_level = math.nan
            return tq
        if kind == ix.ASSISTED:
            e = fr.ref_rad - theta
            if state is S.EXERCISING and run.on_trajectory and fr.fresh:
                ia.adapter.update(e, ia.dt_s)
            a = ia.adapter.level
            ia.assist_level = a
            return ix.friction_comp_nm(w, ia.b_nms_per_rad, ia.f_s_nm, tune) + ix.assist_torque_nm(
                a, e, fr.dref_rad_s - w, tune
            )
        ia.assist_level = math.nan
        return math.nan
