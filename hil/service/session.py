"""Patient sessions: the start seeds the estimators, the feed-forward and the current envelope
from the patient's last estimate; the end records the session's estimate in the patient store.

Off the tick (a control command, or :meth:`HilService.open`/``close``): these allocate, read
and write files. The state (``patient_id``, ``session_started_at``, ``sessions_recorded``) stays
on the service, which the snapshot reads.
"""

from __future__ import annotations

import datetime as _dt
import math
from typing import TYPE_CHECKING, Any

from hil.errors import ConfigError
from hil.service.safety import SupervisorState as S

if TYPE_CHECKING:
    from hil.service.hilservice import HilService

__all__ = [
    "ARM_SIDES",
    "HISTORY_TOLERANCE",
    "end_session",
    "history_mismatch",
    "jsonable",
    "patient_store",
    "session_clinical",
    "start_session",
]

#: The arm a session exercises (``start_session``'s ``side``).
ARM_SIDES = ("left", "right")


def _iso_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def jsonable(o: Any) -> Any:
    """``o`` as strict JSON values: keys as strings, tuples as lists, non-finite floats as None,
    anything else that is not a JSON scalar as its ``str`` (a config's paths, an enum)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, (str, int, float, bool)) or o is None:
        return o
    return str(o)


def patient_store(svc: HilService) -> Any:
    """The patient store under the telemetry data directory."""
    from hil.patients.store import PatientStore, default_patient_root

    return PatientStore(default_patient_root(svc.cfg.telemetry.data_dir))


def session_clinical(svc: HilService) -> dict[str, Any]:
    """The open session's therapist, arm side and pain ratings (first and last, 0-10), and the
    patient's last exercise from the progress history (None: none recorded): what the
    clinician's screen shows beside the patient and proposes for the next exercise."""
    rep = svc.reports
    pain = rep.pain_levels
    return {
        "therapist": rep.therapist or None,
        "side": svc.session_side,
        "pain_first": pain[0] if pain else None,
        "pain_last": pain[-1] if pain else None,
        "last_exercise": svc.last_exercise,
    }


def _last_recorded(svc: HilService, pid: str) -> tuple[dict[str, Any] | None, str | None]:
    """The patient's last recorded exercise (its set-up, SI) and arm side from the progress
    history (None where none is recorded)."""
    try:
        progress = patient_store(svc).progress(pid)
    except (OSError, ConfigError):
        return None, None
    exercise = next((dict(r.exercise) for r in reversed(progress) if r.exercise), None)
    side = next((r.side for r in reversed(progress) if r.side), None)
    return exercise, side


HISTORY_TOLERANCE = 0.10
"""A stored estimate whose gravity torque (robot g_R + the stored m_H g r_H) is more than this
(relative) from the arm's gravity torque the plausibility check measures at enable is refused:
another patient's history (a typo in the pseudonym). Judged on the arm's whole gravity torque,
the quantity the check measures (a hold torque); the joint's friction in the direction of the
check's test move (model f_s) is taken off it: the hold after a lift carries it (measured on the
simulated arm: +0.25 Nm of 3.66, and of 2.87 for a 55 kg patient, without the correction)."""


def start_session(
    svc: HilService, patient_id: str, side: str | None = None, confirm_patient_id: str | None = None
) -> str:
    """Start a session; returns '' or the refusal reason.

    ``side`` is the arm (:data:`ARM_SIDES`); None takes the patient's last recorded one, if any.

    A patient with a stored history is seeded from their last estimate only when the patient is
    confirmed (``confirm_patient_id`` equal to ``patient_id``): loading another patient's history
    by a typo raises the current envelope and the feed-forward to the wrong arm. Without the
    confirmation the session is refused, and the refusal names the history it would load.
    """
    from hil.core.patient_id import validate_patient_id

    try:
        pid = validate_patient_id(patient_id)
    except ConfigError as err:
        return f"refused: {err}"
    if side is not None and side not in ARM_SIDES:
        return f"refused: arm side {side!r} (allowed: left, right)"
    if svc.patient_id is not None:
        return f"refused: session for {svc.patient_id} is active; end it first"
    if svc.sup.state is S.EXERCISING or svc.runner.active:
        return "refused: stop the exercise before starting a session"
    last = patient_store(svc).last_estimate(pid)
    if last is not None and confirm_patient_id != pid:
        return (
            f"refused: patient {pid} has a stored history (last session ended {last.ended_at}: "
            f"J_H {last.j_h_kgm2:.4f} kg m^2, m_H g r_H {last.g_h_nm:.3f} Nm, {last.estimator}); "
            f"confirm the patient (confirm_patient_id: {pid}) to load it"
        )
    svc.patient_id = pid
    svc.history_g_h_nm = last.g_h_nm if last is not None else None
    svc.session_started_at = _iso_now()
    svc.last_exercise, last_side = _last_recorded(svc, pid)
    svc.session_side = side or last_side  # the patient's arm, unless the dashboard says
    svc.reports.new_session()
    if last is not None:
        rel = svc.cfg.service.seed_prior_rel_std
        var_j = max(last.var_j_h, (rel * last.j_h_kgm2) ** 2) if math.isfinite(last.var_j_h) else None
        var_g = max(last.var_g_h, (rel * last.g_h_nm) ** 2) if math.isfinite(last.var_g_h) else None
        for e in svc.estimators:
            e.reset(last.j_h_kgm2, last.g_h_nm, var_j_h0=var_j or None, var_g_h0=var_g or None)
            if svc.writer is not None:
                svc.writer.log_event(
                    {
                        "kind": "estimator_reset",
                        "name": e.name,
                        "j_h0_kgm2": last.j_h_kgm2,
                        "g_h0_nm": last.g_h_nm,
                    }
                )
        svc.ff.reset()
        # the current envelope for this patient: their last estimate, not the anthropometric prior
        svc._env_patient = (last.j_h_kgm2, last.g_h_nm)
        nt = svc._next_traj
        svc.current_clamp_a = svc._set_current_envelope(nt.amplitude_rad, nt.period_s, nt.centre_rad)
    if svc.writer is not None:
        svc.writer.log_event(
            {
                "kind": "session_start",
                "patient_id": pid,
                "seeded": last is not None,
                "started_at": svc.session_started_at,
                "side": svc.session_side,
            }
        )
    return ""


def end_session(svc: HilService) -> dict[str, Any]:
    """End the session: its estimate into the patient store (if usable), the reports scheduled."""
    e = svc.ff_estimator or svc.estimators[0]
    rec = {"patient_id": svc.patient_id, "j_h_kgm2": e.j_h_kgm2, "g_h_nm": e.g_h_nm, "estimator": e.name}
    if e.n_updates > 0 and not e.diverged and math.isfinite(e.var_g_h):
        patient_store(svc).record_session(
            svc.patient_id,
            j_h_kgm2=e.j_h_kgm2,
            g_h_nm=e.g_h_nm,
            var_j_h=e.var_j_h,
            var_g_h=e.var_g_h,
            started_at=svc.session_started_at or _iso_now(),
            ended_at=_iso_now(),
            session_file=svc.session_file or "",
            estimator=e.name,
        )
        svc.sessions_recorded += 1
        rec["recorded"] = True
    else:
        rec["recorded"] = False
        rec["reason"] = "no usable estimate (never updated, diverged or no covariance)"
    if svc.writer is not None:
        svc.writer.log_event({"kind": "session_end", "ended_at": _iso_now(), **jsonable(rec)})
    rec.update(svc.reports.schedule(svc.patient_id, svc.session_started_at))
    svc.patient_id = None
    svc.history_g_h_nm = None
    return rec


def history_mismatch(
    svc: HilService, ratio: float, g_model_nm: float, lift_sign: float
) -> tuple[float, float] | None:
    """(stored, measured) gravity torque of the arm (Nm: robot g_R + m_H g r_H) when the
    session's history is more than :data:`HISTORY_TOLERANCE` from what the plausibility check
    measured, else None (also without a history).

    The check's hold-torque ratio is the commanded hold torque over the model's gravity
    ``g_model_nm`` (robot + the estimate the check ran with): the arm's measured gravity torque
    is ratio x g_model, less the model's static friction f_s in the direction of the check's
    test move (``lift_sign``: +1 up, -1 down).
    """
    stored_g_h = svc.history_g_h_nm
    if stored_g_h is None or not (math.isfinite(ratio) and math.isfinite(g_model_nm)):
        return None
    stored = svc.cfg.robot.g_r_nm + stored_g_h
    measured = ratio * g_model_nm - math.copysign(svc.cfg.robot.f_s_nm, lift_sign)
    if measured > 0.0 and abs(stored - measured) <= HISTORY_TOLERANCE * measured:
        return None
    return stored, measured
