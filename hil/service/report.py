"""Session reports made from the service's 1 kHz session file: a self-contained HTML page and a PDF.

The session file (``hil.service.telemetry``) holds every tick's record and the session's events; a patient
session is the stretch between its ``session_start`` and ``session_end`` events. The report is
built from that file alone, so it does not depend on a dashboard having watched (a dashboard
restart loses nothing), and it can be made again at any time with ``hil report SESSION_FILE``.

Where: ``<data_dir>/reports/<patient>/<session start, UTC>/report.html`` and ``report.pdf``, beside
the patient history (``<data_dir>/patients``). The service makes the report by itself at
``end_session`` (in a child process: the plotting never competes with the loop for the GIL).

What it shows, in clinical units (degrees, %, repetitions, local time with its zone):

- the session: patient (pseudonym), therapist, start/end in local time, duration;
- each exercise with its parameters (range, time per repetition, repetitions planned, support)
  and what was achieved: repetitions done and the range of motion counted only on the
  exercise's own trajectory (``rom_sample`` = 1: exercising, past the blend up from the rest
  angle, a fresh sample) -- the same samples, so the same numbers, as the dashboard's
  ``exercise.rom_achieved_min_rad/max_rad``;
- notes, the patient's pain (0-10) as entered in the dashboard (session events);
- the estimate the feed-forward used: "arm weight (gravity torque)" m_H g r_H [Nm] and
  "forearm inertia" J_H [kg m^2], with their standard deviation;
- progress over sessions (ROM, repetitions, support level, J_H, m_H g r_H) from the patient's
  progress history, which the report appends to (``hil.patients.store``);
- for the engineer: every estimator, safety transitions with reasons, loop timing.

The service side (:class:`SessionReports`) also handles the session-note commands (``add_note``,
``set_therapist``, ``report_pain``): each becomes a session event in the file.
"""

from __future__ import annotations

import argparse
import base64
import datetime as _dt
import html
import io
import json
import logging
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.clinical import DEFAULT_ANATOMICAL_ZERO_RAD, KIND_ALIASES, kind_name, plain_reason
from hil.errors import ConfigError, OperationError
from hil.i18n import _
from hil.service.telemetry.layout import Field

log = logging.getLogger(__name__)

#: Extra telemetry columns the service records for the report (appended to the default layout).
REPORT_FIELDS: tuple[Field, ...] = (
    Field(
        "rom_sample",
        "1",
        "1 if this sample counts towards the range of motion achieved (exercising, on "
        "the exercise's own trajectory past the blend from rest, a fresh sample)",
    ),
    Field("rep_done", "1", "repetitions done in the present or the last exercise"),
)

#: Commands that add a session event (handled by :meth:`SessionReports.session_note`).
SESSION_NOTE_COMMANDS = frozenset({"add_note", "set_therapist", "report_pain"})

#: Pain scale: 0 = no pain, 10 = worst pain imaginable (numeric rating scale).
PAIN_RANGE = (0, 10)
NOTE_MAX_CHARS = 1000
THERAPIST_MAX_CHARS = 80

#: Plain names (and explanations) of the two estimated quantities.
ARM_WEIGHT = "arm weight (gravity torque)"
ARM_WEIGHT_HELP = (
    "the torque the weight of the forearm and hand pulls at the elbow with the forearm "
    "horizontal, m_H g r_H; the gravity support carries this share of it"
)
INERTIA = "forearm inertia"
INERTIA_HELP = "how hard the forearm is to speed up or slow down at the elbow, J_H"

#: How long the service waits for its report processes at shutdown, s: within systemd's
#: TimeoutStopSec (15 s); the drive is already shut down by then. A report cut short can be
#: made again with ``hil report SESSION_FILE``.
REPORT_TIMEOUT_S = 10.0


# ------------------------------------------------------------------------------------------------
# the service side
# ------------------------------------------------------------------------------------------------


#: The exercise set-up an ``exercise_start`` event may carry beyond the trajectory (the
#: exercise contract's ``set_exercise`` arguments, SI): the report shows them and the patient's
#: next session proposes them.
EXERCISE_SETUP_KEYS = (
    "assist_max",
    "assist_min",
    "resist_damping_nms_per_rad",
    "resist_stiffness_nm_per_rad",
    "interaction_limit_nm",
)


def exercise_event(
    t_s: float,
    traj: Any,
    support_level: float,
    patient_id: str | None,
    setup: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``exercise_start`` session event: the exercise's parameters (SI) as it starts.

    Args:
        t_s: Service time, s.
        traj: The :class:`~hil.core.controller.PassiveRomTrajectory` being started.
        support_level: The clinician's support level, 0..1.
        patient_id: The open session's patient, or None.
        setup: The exercise's kind (``exercise_kind``: passive, active, assisted, resistive,
            identification) and its :data:`EXERCISE_SETUP_KEYS`, where the service has them;
            without a kind, the trajectory's own (``passive_rom`` is passive).
    """
    extra = {k: setup[k] for k in EXERCISE_SETUP_KEYS if setup and setup.get(k) is not None}
    kind = str((setup or {}).get("exercise_kind") or getattr(traj, "kind", "passive"))
    return {
        **extra,
        "exercise_kind": KIND_ALIASES.get(kind, kind),
        "kind": "exercise_start",
        "t_s": t_s,
        "amplitude_rad": traj.amplitude_rad,
        "period_s": traj.period_s,
        "centre_rad": traj.centre_rad,
        "repetitions": traj.repetitions,
        "rom_min_rad": traj.rom_min_rad,
        "rom_max_rad": traj.rom_max_rad,
        "support_level": support_level,
        "patient_id": patient_id,
    }


def check_note(text: Any) -> str:
    """A session note: non-empty text of at most :data:`NOTE_MAX_CHARS` characters.

    Raises:
        ConfigError: empty, too long or not text.
    """
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(
            "a note must be non-empty text", key="text", allowed=f"1-{NOTE_MAX_CHARS} characters"
        )
    if len(text) > NOTE_MAX_CHARS:
        raise ConfigError(
            f"the note has {len(text)} characters", key="text", allowed=f"1-{NOTE_MAX_CHARS} characters"
        )
    return text.strip()


def check_therapist(name: Any) -> str:
    """The therapist's name or initials: one line, 1-80 characters.

    Raises:
        ConfigError: empty, too long, several lines or not text.
    """
    allowed = f"1-{THERAPIST_MAX_CHARS} characters on one line"
    if not isinstance(name, str) or not name.strip() or "\n" in name or "\r" in name:
        raise ConfigError("the therapist's name must be one non-empty line", key="name", allowed=allowed)
    if len(name) > THERAPIST_MAX_CHARS:
        raise ConfigError(f"{len(name)} characters", key="name", allowed=allowed)
    return name.strip()


def report_root(data_dir: str | os.PathLike[str]) -> Path:
    """``<data_dir>/reports``: beside ``<data_dir>/patients``."""
    return Path(data_dir).expanduser() / "reports"


def report_dir_for(root: Path, patient_id: str, started_at: str) -> Path:
    """``root/<patient>/<session start as 20261218T101500Z>``.

    The name is fixed by the session (remaking a report replaces it), only ``[0-9A-Za-z._-]``.
    """
    try:
        ts = _dt.datetime.fromisoformat(started_at).astimezone(_dt.UTC)
        stamp = ts.strftime("%Y%m%dT%H%M%S.%f")[:-3] + "Z"
    except (TypeError, ValueError):
        stamp = re.sub(r"[^0-9A-Za-z._-]", "-", started_at or "unknown")
    pid = re.sub(r"[^0-9A-Za-z._-]", "-", patient_id or "") or "unattributed"
    return root / pid / stamp


@dataclass
class _Job:
    patient_id: str
    started_at: str
    out_dir: Path
    proc: subprocess.Popen[str] | None = None
    launched_s: float = 0.0


class SessionReports:
    """The service's report maker and session-note commands (off the tick, except the command
    handlers, which only queue an event).

    :meth:`schedule` is called at ``end_session``; :meth:`poll` (the housekeeping thread) starts
    one ``python -m hil.service.report`` child per ended session, reaps it and publishes a ``report``
    event (paths or the error) on the control socket; :meth:`finish` (at close, after the session
    file is closed) runs the ones still due and waits for all of them, at most
    :data:`REPORT_TIMEOUT_S`.

    Args:
        service: The :class:`~hil.service.hilservice.HilService` (its writer, control server, config).
    """

    def __init__(self, service: Any) -> None:
        self.svc = service
        self._due: list[_Job] = []
        self._running: list[_Job] = []
        #: ``report`` events published so far (for tests and the summary).
        self.done: list[dict[str, Any]] = []
        #: How long :meth:`finish` waits at close, s.
        self.finish_timeout_s = REPORT_TIMEOUT_S
        #: The open session's therapist ("" until named) and pain ratings, oldest first (the
        #: snapshot shows them; the session file holds them as events).
        self.therapist = ""
        self.pain_levels: list[int] = []

    def new_session(self) -> None:
        """A session starts: no therapist named, no pain rated yet."""
        self.therapist = ""
        self.pain_levels = []

    # -- commands -------------------------------------------------------------------------------
    def session_note(
        self, name: str, args: Mapping[str, Any], t_s: float
    ) -> tuple[bool, str, dict[str, Any] | None]:
        """``add_note {text}``, ``set_therapist {name}``, ``report_pain {level}``: a session event.

        Returns:
            ``(ok, reason, data)`` as for every command; refused without an open session.
        """
        svc = self.svc
        if svc.patient_id is None:
            return False, "refused: no session is active; start one first (patient ID)", None
        try:
            if name == "add_note":
                ev: dict[str, Any] = {"kind": "note", "text": check_note(args.get("text"))}
            elif name == "set_therapist":
                ev = {"kind": "therapist", "name": check_therapist(args.get("name"))}
            else:
                level = args.get("level")
                if (
                    isinstance(level, bool)
                    or not isinstance(level, int)
                    or not PAIN_RANGE[0] <= level <= PAIN_RANGE[1]
                ):
                    return False, f"refused: pain {level!r} (allowed: whole number 0-10)", None
                ev = {"kind": "pain", "level": level}
        except ConfigError as err:
            return False, f"refused: {err}", None
        ev.update(
            {
                "t_s": t_s,
                "patient_id": svc.patient_id,
                "wall_time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            }
        )
        if ev["kind"] == "therapist":
            self.therapist = ev["name"]
        elif ev["kind"] == "pain":
            self.pain_levels.append(int(ev["level"]))
        if svc.writer is not None:
            svc.writer.log_event(ev)
        if svc.control is not None:
            svc.control.publish_event(ev)
        return True, "", {"event": ev}

    # -- reports --------------------------------------------------------------------------------
    def _data_dir(self) -> Path:
        return self.svc.cfg.telemetry.resolved_data_dir()

    def schedule(self, patient_id: str | None, started_at: str | None) -> dict[str, Any]:
        """Queue the report of the session that is ending; returns what the reply carries
        (``report_dir``, or ``report`` = why there is none)."""
        if not patient_id or not started_at:
            return {"report": "no session"}
        if not self.svc.session_file:
            return {"report": "no report: the service records no session file (telemetry.record is off)"}
        out = report_dir_for(report_root(self._data_dir()), patient_id, started_at)
        self._due.append(_Job(patient_id, started_at, out))
        return {"report_dir": str(out)}

    def _launch(self, job: _Job) -> None:
        from hil.patients.store import default_patient_root  # noqa: PLC0415

        cmd = [
            sys.executable,
            "-m",
            "hil.service.report",
            str(self.svc.session_file),
            "--started-at",
            job.started_at,
            "--out",
            str(job.out_dir),
            "--patients-root",
            str(default_patient_root(self.svc.cfg.telemetry.data_dir)),
            "--wait-s",
            "60",
            "--parent-pid",
            str(os.getpid()),
            "--nice",
            "5",
            "--record-progress",
            "--json",
        ]
        try:
            job.proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        except OSError as err:
            self._publish(job, {"ok": False, "error": f"cannot start the report: {err}"})
            return
        job.launched_s = time.monotonic()
        self._running.append(job)

    def _publish(self, job: _Job, result: Mapping[str, Any]) -> None:
        ev = {
            "kind": "report",
            "patient_id": job.patient_id,
            "started_at": job.started_at,
            "report_dir": str(job.out_dir),
            **result,
        }
        self.done.append(ev)
        if result.get("ok"):
            log.info("session report for %s: %s", job.patient_id, result.get("html"))
        else:
            log.error("session report for %s failed: %s", job.patient_id, result.get("error"))
        if self.svc.control is not None:
            self.svc.control.publish_event(ev)

    def _reap(self, job: _Job, timeout_s: float | None) -> bool:
        proc = job.proc
        assert proc is not None
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            if timeout_s == 0:
                return False
            proc.kill()
            out, err = proc.communicate()
            self._publish(
                job,
                {
                    "ok": False,
                    "error": f"the report was not done when the service stopped; make it "
                    f"with: hil report {self.svc.session_file}",
                },
            )
            return True
        try:
            result = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        except ValueError:
            result = {}
        if proc.returncode != 0 or not result.get("ok"):
            tail = (err or "").strip().splitlines()[-1:] or [f"exit code {proc.returncode}"]
            result = {"ok": False, "error": result.get("error") or tail[0]}
        self._publish(job, result)
        return True

    def poll(self) -> None:
        """Housekeeping: start due reports, reap finished ones (never blocks)."""
        while self._due:
            self._launch(self._due.pop(0))
        still = []
        for job in self._running:
            if job.proc is not None and job.proc.poll() is not None:
                self._reap(job, None)
            else:
                still.append(job)
        self._running = still

    def finish(self, timeout_s: float | None = None) -> None:
        """At close (the session file is complete): run the due reports and wait for all, at
        most ``timeout_s`` (default :attr:`finish_timeout_s`); the rest are stopped."""
        self.poll()
        deadline = time.monotonic() + (self.finish_timeout_s if timeout_s is None else timeout_s)
        for job in self._running:
            self._reap(job, max(0.1, deadline - time.monotonic()))
        self._running = []


# ------------------------------------------------------------------------------------------------
# reading one patient session from the file
# ------------------------------------------------------------------------------------------------


@dataclass
class PatientSession:
    """One patient session cut out of a session file.

    Attributes:
        path: The session file.
        patient_id: Pseudonymous ID ("" for a file recorded without a session).
        started_at / ended_at: ISO 8601 (UTC) as the service logged them ("" if unknown).
        records: The records of the session (numpy structured array, SI units).
        events: The session's events, in order.
        complete: The session's end is in the file.
        metadata: The file header's metadata (config, estimators, feed-forward estimator).
        end_record: ``session_end`` event payload ({} if missing).
    """

    path: Path
    patient_id: str
    started_at: str
    ended_at: str
    records: Any
    events: list[dict[str, Any]]
    complete: bool
    metadata: dict[str, Any]
    end_record: dict[str, Any] = field(default_factory=dict)


def list_sessions(events: Sequence[Mapping[str, Any]]) -> list[tuple[int, int | None]]:
    """``(index of session_start, index of its session_end or None)`` in ``events``, in order."""
    out: list[tuple[int, int | None]] = []
    start: int | None = None
    for i, ev in enumerate(events):
        kind = ev.get("kind")
        if kind == "session_start":
            if start is not None:
                out.append((start, None))
            start = i
        elif kind == "session_end" and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, None))
    return out


def load_patient_session(
    path: str | os.PathLike[str],
    *,
    started_at: str | None = None,
    index: int | None = None,
    wait_s: float = 0.0,
    parent_pid: int | None = None,
) -> PatientSession:
    """Read a session file and cut out one patient session.

    Args:
        path: The session file.
        started_at: Pick the session that started at this ISO time (the service's own choice).
        index: Else pick by position (0 = first, -1 = last; default -1).
        wait_s: The file is still being written: wait up to this long for the session's end.
        parent_pid: Give up waiting when this process (the service) is gone.

    Raises:
        OperationError: unreadable file, no such session.
    """
    from hil.service.telemetry.reader import SessionFormatError, read_session  # noqa: PLC0415

    p = Path(path)
    deadline = time.monotonic() + wait_s
    while True:
        try:
            sess = read_session(p)
        except (OSError, SessionFormatError) as err:
            raise OperationError(f"cannot read the session file {p}: {err}") from err
        events = sess.events
        spans = list_sessions(events)
        pick: tuple[int, int | None] | None = None
        if started_at is not None:
            pick = next((s for s in spans if events[s[0]].get("started_at") == started_at), None)
        elif spans:
            try:
                pick = spans[-1 if index is None else index]
            except IndexError:
                raise OperationError(
                    f"{p} holds {len(spans)} patient session(s); there is no number {index}"
                ) from None
        done = pick is not None and pick[1] is not None
        if (
            done
            or sess.closed_cleanly
            or time.monotonic() >= deadline
            or (parent_pid is not None and os.getppid() != parent_pid)
        ):
            break
        time.sleep(0.25)
    meta = dict(sess.header.metadata)
    recs = sess.records
    if pick is None:
        if started_at is not None:
            raise OperationError(f"{p}: no patient session started at {started_at}")
        if not spans:  # recorded without a patient session: the whole file
            return PatientSession(
                p, "", sess.header.created_at, "", recs, list(events), sess.closed_cleanly, meta
            )
    if TYPE_CHECKING:  # no pick means no spans (or a missing start, refused above): returned there
        assert pick is not None
    s0, s1 = pick
    ev0 = events[s0]
    i0 = int(ev0.get("record_index", 0))
    i1 = int(events[s1].get("record_index", len(recs))) if s1 is not None else len(recs)
    evs = list(events[s0 : (s1 + 1) if s1 is not None else len(events)])
    end = dict(events[s1]) if s1 is not None else {}
    ended = str(end.get("ended_at") or "")
    return PatientSession(
        p,
        str(ev0.get("patient_id") or ""),
        str(ev0.get("started_at") or ""),
        ended,
        recs[i0 : max(i0, min(i1, len(recs)))],
        evs,
        s1 is not None,
        meta,
        end,
    )


# ------------------------------------------------------------------------------------------------
# the numbers
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExerciseSummary:
    """One exercise run of the session (angles in degrees, for the clinician)."""

    number: int
    t_start_s: float
    t_end_s: float
    range_min_deg: float
    range_max_deg: float
    period_s: float
    repetitions_planned: int
    repetitions_done: int
    support_pct: float
    rom_min_deg: float | None
    rom_max_deg: float | None
    rom_samples: int
    kind: str = "passive"
    #: The assisted exercise's adapted assistance (0..1) at its start and its end (the session
    #: file's ``assist_level`` column; None without it or outside assisted exercise).
    assist_start: float | None = None
    assist_end: float | None = None

    @property
    def rom_range_deg(self) -> float | None:
        """Range of motion achieved, degrees (max - min)."""
        if self.rom_min_deg is None or self.rom_max_deg is None:
            return None
        return self.rom_max_deg - self.rom_min_deg


@dataclass(frozen=True)
class SessionSummary:
    """What the report states (no I/O). Angles in degrees, support in %, times in s."""

    patient_id: str
    therapist: str
    started_at: str
    ended_at: str
    duration_s: float | None
    complete: bool
    exercises: tuple[ExerciseSummary, ...]
    repetitions_done: int
    repetitions_planned: int
    rom_min_deg: float | None
    rom_max_deg: float | None
    support_pct: float | None
    estimator: str
    g_h_nm: float | None
    sd_g_h_nm: float | None
    j_h_kgm2: float | None
    sd_j_h_kgm2: float | None
    estimators: dict[str, tuple[float | None, float | None, float | None, float | None]]
    notes: tuple[tuple[str, str], ...]
    pain: tuple[tuple[str, int], ...]
    entries: tuple[tuple[str, str], ...]
    transitions: tuple[tuple[float, str, str, str], ...]
    samples: int
    wake_p99_us: float | None
    side: str = ""
    anatomical_zero_rad: float = -math.pi / 2
    #: (exercise number, repetition number, lowest, highest angle reached in degrees of the
    #: joint) per completed repetition, on the exercise's own trajectory.
    repetitions: tuple[tuple[int, int, float, float], ...] = ()
    #: The last exercise's set-up (SI, as ``set_exercise`` takes it): the next session proposes it.
    last_exercise: dict[str, Any] | None = None
    #: The spasms and obstacles the robot yielded to (session events of kind ``interaction``):
    #: (service time s, "spasm" | "obstacle", joint angle rad or None).
    interaction_events: tuple[tuple[float, str, float | None], ...] = ()
    #: Per completed repetition, beside :attr:`repetitions`: (exercise number, repetition number,
    #: exercise kind, the robot's share of the positive work 0..1 or None, the mean assistance
    #: 0..1 or None). The share is the service's own estimate (hil/service/tick/interaction.py):
    #: the robot's power on the forearm ``y dtheta`` and the patient's ``tau_p^ dtheta``, each
    #: counted where positive.
    repetition_work: tuple[tuple[int, int, str, float | None, float | None], ...] = ()

    def flexion(self, joint_deg: float | None) -> float | None:
        """A joint angle in degrees as elbow flexion in degrees (0 = full extension)."""
        return None if joint_deg is None else joint_deg - math.degrees(self.anatomical_zero_rad)

    @property
    def rom_range_deg(self) -> float | None:
        """The session's range of motion achieved (over all its exercises), degrees."""
        if self.rom_min_deg is None or self.rom_max_deg is None:
            return None
        return self.rom_max_deg - self.rom_min_deg


def _fin(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _sd(var: Any) -> float | None:
    v = _fin(var)
    return math.sqrt(v) if v is not None and v >= 0 else None


def local_time(iso: str) -> str:
    """An ISO 8601 time as local time with its zone: ``2026-12-18 10:15:03 CET (UTC+0100)``."""
    if not iso:
        return "n/a"
    try:
        ts = _dt.datetime.fromisoformat(iso)
    except ValueError:
        return iso
    if ts.tzinfo is None:
        ts = ts.replace(tzinfo=_dt.UTC)
    loc = ts.astimezone()
    return loc.strftime("%Y-%m-%d %H:%M:%S ") + f"{loc.tzname()} (UTC{loc.strftime('%z')})"


def _event_kind(ev: Mapping[str, Any]) -> str:
    """A session ``interaction`` event's own kind (spasm, obstacle). The event's ``kind`` key is
    taken by the session file's event type, so the contract's kind travels as ``event``."""
    return str(ev.get("event") or ev.get("event_kind") or "spasm or obstacle")


def summarize(ps: PatientSession) -> SessionSummary:
    """Compute the report's numbers from a patient session.

    ROM is counted on the samples with ``rom_sample`` = 1 only (the exercise's own trajectory);
    a file without that column (older service) gets no ROM (None), never the blend's range.
    """
    import numpy as np  # noqa: PLC0415

    r = ps.records
    names = r.dtype.names or ()
    n = len(r)
    t = r["t_s"] if n else np.zeros(0)
    theta = r["theta_rad"] if n else np.zeros(0)
    rom_flag = (r["rom_sample"] > 0.5) if n and "rom_sample" in names else None
    rep_col = r["rep_done"] if n and "rep_done" in names else None
    assist_col = r["assist_level"] if n and "assist_level" in names else None
    have_work = n and all(c in names for c in ("dtheta_rad_s", "y_nm", "patient_torque_nm"))
    p_robot = np.clip(r["y_nm"] * r["dtheta_rad_s"], 0.0, None) if have_work else None
    p_patient = np.clip(r["patient_torque_nm"] * r["dtheta_rad_s"], 0.0, None) if have_work else None
    ev_ex = [ev for ev in ps.events if ev.get("kind") == "exercise_start"]
    starts = [int(ev.get("record_index", 0)) for ev in ev_ex]
    base = (
        int(ps.events[0].get("record_index", 0))
        if ps.events and ps.events[0].get("kind") == "session_start"
        else 0
    )
    exercises: list[ExerciseSummary] = []
    per_rep: list[tuple[int, int, float, float]] = []
    rep_work: list[tuple[int, int, str, float | None, float | None]] = []
    for k, ev in enumerate(ev_ex):
        ex_kind = str(ev.get("exercise_kind") or "passive")
        ex_kind = KIND_ALIASES.get(ex_kind, ex_kind)
        a = max(0, starts[k] - base)
        b = max(a, (starts[k + 1] - base) if k + 1 < len(starts) else n)
        b = min(b, n)
        lo = hi = None
        count = 0
        if rom_flag is not None and b > a:
            m = rom_flag[a:b]
            count = int(m.sum())
            if count:
                seg = theta[a:b][m]
                lo, hi = math.degrees(float(seg.min())), math.degrees(float(seg.max()))
        reps = int(rep_col[a:b].max()) if rep_col is not None and b > a else 0
        a_start = a_end = None
        if assist_col is not None and b > a:
            seg_a = assist_col[a:b]
            fin = seg_a[np.isfinite(seg_a)]
            if fin.size:
                a_start, a_end = float(fin[0]), float(fin[-1])
        if rom_flag is not None and rep_col is not None and b > a:
            m = rom_flag[a:b]
            rc = rep_col[a:b]
            th = theta[a:b]
            for rep_no in range(reps):
                sel = m & (rc == rep_no)  # rep_done counts finished ones: rep_no runs now
                if sel.any():
                    seg = th[sel]
                    per_rep.append(
                        (k + 1, rep_no + 1, math.degrees(float(seg.min())), math.degrees(float(seg.max())))
                    )
                    rep_work.append(
                        (k + 1, rep_no + 1, ex_kind, *_rep_work(p_robot, p_patient, assist_col, a, b, sel))
                    )
        exercises.append(
            ExerciseSummary(
                k + 1,
                float(t[a]) if a < n else float("nan"),
                float(t[b - 1]) if b > a else float("nan"),
                math.degrees(float(ev.get("rom_min_rad", 0.0))),
                math.degrees(float(ev.get("rom_max_rad", 0.0))),
                float(ev.get("period_s", 0.0)),
                int(ev.get("repetitions", 0)),
                reps,
                100.0 * float(ev.get("support_level", 0.0)),
                lo,
                hi,
                count,
                KIND_ALIASES.get(
                    str(ev.get("exercise_kind") or "passive"), str(ev.get("exercise_kind") or "passive")
                ),
                a_start,
                a_end,
            )
        )
    los = [e.rom_min_deg for e in exercises if e.rom_min_deg is not None]
    his = [e.rom_max_deg for e in exercises if e.rom_max_deg is not None]
    support: float | None = None
    if n and rom_flag is not None and rom_flag.any():
        support = 100.0 * float(np.median(r["support_level"][rom_flag]))
    elif exercises:
        support = exercises[-1].support_pct
    ff_name = str(ps.metadata.get("feedforward_estimator") or "")
    est_names = [e.get("name") for e in ps.metadata.get("estimators", []) if isinstance(e, Mapping)]
    estimators: dict[str, tuple[float | None, float | None, float | None, float | None]] = {}
    for name in est_names:
        if n and f"{name}.g_h_nm" in names:
            last = r[-1]
            estimators[str(name)] = (
                _fin(last[f"{name}.g_h_nm"]),
                _sd(last[f"{name}.var_g_h"]),
                _fin(last[f"{name}.j_h_kgm2"]),
                _sd(last[f"{name}.var_j_h"]),
            )
    if ff_name not in estimators and estimators:
        ff_name = next(iter(estimators))
    g, sg, j, sj = estimators.get(ff_name, (None, None, None, None))
    therapist = ""
    notes: list[tuple[str, str]] = []
    pain: list[tuple[str, int]] = []
    entries: list[tuple[str, str]] = []  # notes and pain ratings in the order entered
    transitions: list[tuple[float, str, str, str]] = []
    events: list[tuple[float, str, float | None]] = []
    for ev in ps.events:
        kind = ev.get("kind")
        when = local_time(str(ev.get("wall_time") or ""))
        if kind == "therapist":
            therapist = str(ev.get("name") or "")
        elif kind == "note":
            notes.append((when, str(ev.get("text") or "")))
            entries.append(notes[-1])
        elif kind == "pain" and isinstance(ev.get("level"), int):
            pain.append((when, int(ev["level"])))
            entries.append((when, f"pain {int(ev['level'])} / 10"))
        elif kind == "interaction":
            events.append(
                (
                    float(ev.get("t_s") or 0.0),
                    _event_kind(ev),
                    _fin(ev.get("angle_rad")),
                )
            )
        elif "from" in ev and "to" in ev:
            transitions.append(
                (
                    float(ev.get("t_s") or 0.0),
                    str(ev["from"]).upper(),
                    str(ev["to"]).upper(),
                    str(ev.get("reason") or ""),
                )
            )
    ended = ps.ended_at or str(ps.end_record.get("ended_at") or "")
    side = (
        str(ps.events[0].get("side") or "")
        if ps.events and ps.events[0].get("kind") == "session_start"
        else ""
    )
    robot_cfg = (
        (ps.metadata.get("config") or {}).get("robot")
        if isinstance(ps.metadata.get("config"), Mapping)
        else None
    )
    zero = _fin((robot_cfg or {}).get("anatomical_zero_rad")) if isinstance(robot_cfg, Mapping) else None
    last_ex: dict[str, Any] | None = None
    if ev_ex:
        last = ev_ex[-1]
        keys = ("amplitude_rad", "period_s", "centre_rad", "repetitions", "rom_min_rad", "rom_max_rad")
        last_ex = {
            k: last[k] for k in (*keys, "support_level", *EXERCISE_SETUP_KEYS) if last.get(k) is not None
        }
        # as set_exercise takes it: the kind under "kind" (the event's own "kind" is its type)
        kind = str(last.get("exercise_kind") or "passive")
        last_ex["kind"] = KIND_ALIASES.get(kind, kind)
    wake = r["wake_us"] if n and "wake_us" in names else None
    return SessionSummary(
        patient_id=ps.patient_id or "none (no session)",
        therapist=therapist,
        started_at=ps.started_at,
        ended_at=ended,
        duration_s=float(t[-1] - t[0]) if n >= 2 else None,
        complete=ps.complete,
        exercises=tuple(exercises),
        repetitions_done=sum(e.repetitions_done for e in exercises),
        repetitions_planned=sum(e.repetitions_planned for e in exercises),
        rom_min_deg=min(los) if los else None,
        rom_max_deg=max(his) if his else None,
        support_pct=support,
        estimator=ff_name,
        g_h_nm=g,
        sd_g_h_nm=sg,
        j_h_kgm2=j,
        sd_j_h_kgm2=sj,
        estimators=estimators,
        notes=tuple(notes),
        pain=tuple(pain),
        entries=tuple(entries),
        transitions=tuple(transitions),
        samples=n,
        wake_p99_us=float(np.percentile(wake, 99)) if wake is not None and n else None,
        side=side,
        anatomical_zero_rad=DEFAULT_ANATOMICAL_ZERO_RAD if zero is None else zero,
        repetitions=tuple(per_rep),
        last_exercise=last_ex,
        interaction_events=tuple(events),
        repetition_work=tuple(rep_work),
    )


def _rep_work(
    p_robot: Any, p_patient: Any, assist: Any, a: int, b: int, sel: Any
) -> tuple[float | None, float | None]:
    """The robot's share of the positive work and the mean assistance of one repetition (the
    records ``a:b`` where ``sel``); None where the file lacks the columns or nothing was done."""
    import numpy as np  # noqa: PLC0415

    share = None
    if p_robot is not None and p_patient is not None:
        wr = float(np.nansum(p_robot[a:b][sel]))
        wp = float(np.nansum(p_patient[a:b][sel]))
        share = wr / (wr + wp) if wr + wp > 0.0 else None
    lvl = None
    if assist is not None:
        seg = assist[a:b][sel]
        fin = seg[np.isfinite(seg)]
        lvl = float(fin.mean()) if fin.size else None
    return share, lvl


def confidence_text(value: float | None, sd: float | None) -> str:
    """Plain confidence of an estimate from its relative standard deviation: good (< 5 %),
    fair (< 20 %), low (otherwise or unknown)."""
    if value is None or sd is None or value == 0:
        return "low (no spread known)"
    rel = abs(sd / value)
    label = "good" if rel < 0.05 else "fair" if rel < 0.20 else "low"
    return f"{label} (±{max(1, round(100 * rel))} %)"


# ------------------------------------------------------------------------------------------------
# documents
# ------------------------------------------------------------------------------------------------


def _v(x: float | int | None, spec: str = ".1f", unit: str = "") -> str:
    if x is None:
        return "n/a"
    return f"{format(x, spec)}{unit}"


def _range_text(lo: float | None, hi: float | None) -> str:
    if lo is None or hi is None:
        return "n/a"
    return f"{lo:+.1f}° to {hi:+.1f}° ({hi - lo:.1f}°)"


def _duration(s: float | None) -> str:
    if s is None:
        return "n/a"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s"


Table = tuple[str, list[str], list[list[str]]]


#: The title that opens the report's engineering appendix: everything after it is for the
#: engineer (SI units, estimator names, the service's own reasons); nothing before it is.
ENGINEERING_APPENDIX = "Engineering appendix"


def _flex(s: SessionSummary, joint_deg: float | None) -> str:
    f = s.flexion(joint_deg)
    return "n/a" if f is None else f"{f:.0f}°"


def _flex_range(s: SessionSummary, lo: float | None, hi: float | None) -> str:
    if lo is None or hi is None:
        return _("not reached")
    return f"{_flex(s, lo)} - {_flex(s, hi)} ({hi - lo:.1f}°)"


def _previous(s: SessionSummary, progress: Sequence[Any]) -> Any | None:
    """The patient's session before this one in the progress history (None: the first)."""
    earlier = [p for p in progress if p.started_at and s.started_at and p.started_at < s.started_at]
    return earlier[-1] if earlier else None


def _delta(now: float | None, before: float | None, spec: str, unit: str) -> str:
    if now is None or before is None:
        return "n/a"
    return f"{now - before:+{spec}}{unit}"


def trend_text(values: Sequence[float | None]) -> str:
    """The trend of a series over sessions in words: the least-squares slope per session
    against 1 % of the mean (fewer than 3 values: not enough sessions)."""
    ys = [(i, v) for i, v in enumerate(values) if v is not None]
    if len(ys) < 3:
        return _("not enough sessions for a trend (3 needed)")
    n = len(ys)
    mx = sum(i for i, _v in ys) / n
    my = sum(v for _i, v in ys) / n
    sxx = sum((i - mx) ** 2 for i, _v in ys)
    slope = sum((i - mx) * (v - my) for i, v in ys) / sxx if sxx else 0.0
    if abs(slope) < 0.01 * max(abs(my), 1e-9):
        return _("stable over {n} sessions").format(n=n)
    word = _("improving") if slope > 0 else _("declining")
    return _("{word}: {slope} per session over {n} sessions").format(word=word, slope=f"{slope:+.1f}", n=n)


def report_tables(s: SessionSummary, progress: Sequence[Any] = ()) -> list[Table]:
    """The report's tables: (title, header, rows). The clinical part comes first, in clinical
    units (elbow flexion, %, minutes); the tables after :data:`ENGINEERING_APPENDIX` are the
    engineer's."""
    side = {"left": _("left"), "right": _("right")}.get(s.side, _("not entered"))
    pain_before = str(s.pain[0][1]) if s.pain else _("not entered")
    pain_after = str(s.pain[-1][1]) if len(s.pain) > 1 else _("not entered")
    session_rows = [
        [_("patient (pseudonym)"), s.patient_id],
        [_("arm"), side],
        [_("therapist"), s.therapist or _("not entered")],
        [_("start (local time)"), local_time(s.started_at)],
        [_("end (local time)"), local_time(s.ended_at) if s.ended_at else "n/a"],
        [_("duration"), _duration(s.duration_s)],
        [_("repetitions done / planned"), f"{s.repetitions_done} / {s.repetitions_planned}"],
        [_("range of motion achieved (elbow flexion)"), _flex_range(s, s.rom_min_deg, s.rom_max_deg)],
        [_("gravity support while exercising"), _v(s.support_pct, ".0f", " %")],
        [_("pain before (first rating, 0 = none, 10 = worst)"), pain_before],
        [_("pain after (last rating)"), pain_after],
        [_("all pain ratings"), ", ".join(str(p) for _w, p in s.pain) or _("not entered")],
    ]
    if not s.complete:
        session_rows.append([_("complete"), _("NO: the session's end is not in the file (service stopped?)")])
    ex_rows = [
        [
            str(e.number),
            kind_name(e.kind),
            f"{_flex(s, e.range_min_deg)} - {_flex(s, e.range_max_deg)}",
            f"{e.period_s:g} s",
            _duration(e.t_end_s - e.t_start_s if math.isfinite(e.t_end_s - e.t_start_s) else None),
            f"{e.repetitions_done} / {e.repetitions_planned}",
            _flex_range(s, e.rom_min_deg, e.rom_max_deg),
            f"{e.support_pct:.0f} %",
            "-"
            if e.assist_start is None or e.assist_end is None
            else f"{100 * e.assist_start:.0f} % → {100 * e.assist_end:.0f} %",
        ]
        for e in s.exercises
    ]
    rep_rows = [
        [str(ex), str(k), _flex(s, lo), _flex(s, hi), f"{hi - lo:.1f}°"] for ex, k, lo, hi in s.repetitions
    ]
    ranges = {(ex, k): hi - lo for ex, k, lo, hi in s.repetitions}
    work_rows = [
        [
            str(ex),
            str(k),
            kind_name(kind),
            _("the robot moved the arm")
            if kind in ("passive", "identification")
            else f"{ranges.get((ex, k), float('nan')):.1f}°",
            _v(None if share is None else 100.0 * share, ".0f", " %"),
            _v(None if lvl is None else 100.0 * lvl, ".0f", " %"),
        ]
        for ex, k, kind, share, lvl in s.repetition_work
    ]
    notes_rows = [[w, text] for w, text in s.entries]
    from hil.clinical import event_sentence  # noqa: PLC0415

    what = {"spasm": _("spasm"), "obstacle": _("obstacle")}
    yield_rows = [
        [
            f"{t:.1f} s",
            what.get(k, k),
            _flex(s, None if a is None else math.degrees(a)),
            event_sentence({"kind": k, "angle_rad": a}, s.anatomical_zero_rad),
        ]
        for t, k, a in s.interaction_events
    ]
    prev = _previous(s, progress)
    if prev is not None:
        cmp_rows = [
            [_("previous session"), local_time(prev.started_at)[:16]],
            [
                _("range of motion"),
                f"{_v(s.rom_range_deg, '.1f', '°')} ({_('before')}: {_v(prev.rom_range_deg, '.1f', '°')}, "
                f"{_delta(s.rom_range_deg, prev.rom_range_deg, '.1f', '°')})",
            ],
            [
                _("repetitions done"),
                f"{s.repetitions_done} ({_('before')}: {prev.repetitions_done}, "
                f"{s.repetitions_done - prev.repetitions_done:+d})",
            ],
            [
                _("gravity support"),
                f"{_v(s.support_pct, '.0f', ' %')} ({_('before')}: {_v(prev.support_pct, '.0f', ' %')}, "
                f"{_delta(s.support_pct, prev.support_pct, '.0f', ' %')})",
            ],
            [
                _("pain (last rating)"),
                f"{pain_after if len(s.pain) > 1 else pain_before} ({_('before')}: "
                f"{'n/a' if prev.pain is None else prev.pain})",
            ],
        ]
    else:
        cmp_rows = [[_("previous session"), _("none: this is the patient's first recorded session")]]
    trend_rows = [
        [_("range of motion"), trend_text([p.rom_range_deg for p in progress])],
        [_("repetitions done"), trend_text([float(p.repetitions_done) for p in progress])],
        [_("gravity support"), trend_text([p.support_pct for p in progress])],
    ]
    prog_rows = [
        [
            str(i),
            local_time(p.started_at)[:16],
            _v(p.rom_range_deg, ".1f", "°"),
            str(p.repetitions_done),
            _v(p.support_pct, ".0f", " %"),
            "" if p.pain is None else str(p.pain),
            "" if getattr(p, "yield_events", None) is None else str(p.yield_events),
        ]
        for i, p in enumerate(progress, start=1)
    ]
    # the patient's own range and the robot's share, where a session had active exercise
    prog_head_active: list[str] = []
    if any(getattr(p, "robot_work_pct", None) is not None for p in progress):
        prog_head_active = [_("active range"), _("robot's work")]
        for row, p in zip(prog_rows, progress, strict=True):
            row += [
                _v(getattr(p, "active_rom_deg", None), ".1f", "°"),
                _v(getattr(p, "robot_work_pct", None), ".0f", " %"),
            ]
    est_rows = [
        [
            ARM_WEIGHT,
            _v(s.g_h_nm, ".2f", " Nm"),
            _v(s.sd_g_h_nm, ".3f", " Nm"),
            confidence_text(s.g_h_nm, s.sd_g_h_nm),
        ],
        [
            INERTIA,
            _v(s.j_h_kgm2, ".4f", " kg m²"),
            _v(s.sd_j_h_kgm2, ".4f", " kg m²"),
            confidence_text(s.j_h_kgm2, s.sd_j_h_kgm2),
        ],
    ]
    eng_prog_rows = [
        [str(i), local_time(p.started_at)[:16], _v(p.g_h_nm, ".2f", " Nm"), _v(p.j_h_kgm2, ".4f", " kg m²")]
        for i, p in enumerate(progress, start=1)
    ]
    eng_rows = [
        [name, _v(g, ".4f"), _v(sg, ".2e"), _v(j, ".5f"), _v(sj, ".2e")]
        for name, (g, sg, j, sj) in s.estimators.items()
    ]
    zero = s.anatomical_zero_rad
    tr_rows = [[f"{t:.2f}", a, b, why or "-", plain_reason(why, zero)] for t, a, b, why in s.transitions]
    events_rows = [[f"{t:.1f} s", b, plain_reason(why, zero)] for t, _a, b, why in s.transitions]
    return [
        (_("Session"), [_("item"), _("value")], session_rows),
        (
            _("Exercises"),
            [
                "#",
                _("kind"),
                _("planned range (flexion)"),
                _("time per repetition"),
                _("duration"),
                _("repetitions done / planned"),
                _("range achieved (flexion)"),
                _("support"),
                _("assistance (start → end)"),
            ],
            ex_rows,
        ),
        (
            _("Range achieved per repetition"),
            [_("exercise"), _("repetition"), _("least flexion"), _("most flexion"), _("range")],
            rep_rows,
        ),
        (
            _("What the patient did per repetition"),
            [
                _("exercise"),
                _("repetition"),
                _("kind"),
                _("range the patient moved"),
                _("the robot's share of the work"),
                _("assistance"),
            ],
            work_rows,
        ),
        (_("What happened"), [_("session time"), _("state"), _("what it means")], events_rows),
        (
            _("Spasms and obstacles ({n})").format(n=len(yield_rows)),
            [_("session time"), _("kind"), _("flexion"), _("what the robot did")],
            yield_rows,
        ),
        (_("Notes and pain"), [_("local time"), _("entry")], notes_rows),
        (
            _("Comparison with the previous session"),
            [_("item"), _("this session (previous, change)")],
            cmp_rows,
        ),
        (_("Trend over sessions"), [_("item"), _("trend")], trend_rows),
        (
            _("Progress over sessions"),
            [
                "#",
                _("start"),
                _("range of motion"),
                _("repetitions"),
                _("support"),
                _("pain"),
                _("spasms/obstacles"),
                *prog_head_active,
            ],
            prog_rows,
        ),
        (
            f"{ENGINEERING_APPENDIX}: estimates used by the gravity support ({s.estimator or 'n/a'})",
            ["quantity", "value", "±1 sd", "confidence"],
            est_rows,
        ),
        (
            f"{ENGINEERING_APPENDIX}: estimates over sessions",
            ["#", "start", "m_H g r_H", "J_H"],
            eng_prog_rows,
        ),
        (
            f"{ENGINEERING_APPENDIX}: every estimator at the end",
            ["estimator", "m_H g r_H [Nm]", "sd", "J_H [kg m²]", "sd"],
            eng_rows,
        ),
        (
            f"{ENGINEERING_APPENDIX}: safety transitions",
            ["service time [s]", "from", "to", "reason", "as the clinician read it"],
            tr_rows,
        ),
    ]


def _decimate(n: int, max_points: int = 4000) -> slice:
    return slice(None, None, max(1, n // max_points))


def make_figures(
    ps: PatientSession, s: SessionSummary, progress: Sequence[Any] = ()
) -> list[tuple[str, Any]]:
    """The report's figures (matplotlib Figures, Agg; object API, no pyplot state): caption, figure."""
    import numpy as np  # noqa: PLC0415
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    def fig_of(rows: int, height_in: float) -> tuple[Any, list[Any]]:
        fig = Figure(figsize=(8.0, height_in), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
        return fig, axes

    out: list[tuple[str, Any]] = []
    r = ps.records
    n = len(r)
    if n:
        sl = _decimate(n)
        t = r["t_s"][sl] - r["t_s"][0]
        fig, (ax,) = fig_of(1, 3.6)
        zero = s.anatomical_zero_rad
        ax.plot(
            t,
            np.degrees(r["theta_ref_rad"][sl] - zero),
            color="gray",
            linestyle="--",
            linewidth=0.8,
            label=_("target"),
        )
        ax.plot(t, np.degrees(r["theta_rad"][sl] - zero), color="C0", linewidth=1.0, label=_("elbow flexion"))
        for e in s.exercises:
            if e.rom_min_deg is not None and e.rom_max_deg is not None:
                t0, t1 = e.t_start_s - r["t_s"][0], e.t_end_s - r["t_s"][0]
                ax.hlines(
                    [s.flexion(e.rom_min_deg), s.flexion(e.rom_max_deg)], t0, t1, color="C2", linewidth=1.2
                )
        ax.plot([], [], color="C2", label=_("range of motion achieved"))
        ax.set_ylabel(_("elbow flexion [°]"))
        ax.set_xlabel(_("time since the session started [s]"))
        ax.legend(loc="upper right", fontsize="small")
        ax.grid(True, alpha=0.3)
        ax.set_title(_("Elbow flexion and target"))
        out.append(
            (
                _(
                    "The elbow angle (flexion, 0° = straight arm) and its target; green: the range of motion achieved in each exercise"
                ),
                fig,
            )
        )
        if s.estimator and f"{s.estimator}.g_h_nm" in (r.dtype.names or ()):
            fig, (ax_g, ax_j, ax_s) = fig_of(3, 6.0)
            for ax, key, var, label in (
                (ax_g, "g_h_nm", "var_g_h", f"{ARM_WEIGHT} [Nm]"),
                (ax_j, "j_h_kgm2", "var_j_h", f"{INERTIA} [kg m²]"),
            ):
                y = r[f"{s.estimator}.{key}"][sl]
                sd = np.sqrt(np.clip(r[f"{s.estimator}.{var}"][sl], 0, None))
                ax.plot(t, y, color="C0")
                ax.fill_between(t, y - sd, y + sd, color="C0", alpha=0.2, linewidth=0)
                ax.set_ylabel(label, fontsize="small")
                ax.grid(True, alpha=0.3)
            ax_s.plot(t, 100.0 * r["support_level"][sl], color="black")
            ax_s.set_ylabel("gravity support [%]", fontsize="small")
            ax_s.set_xlabel("time since the session started [s]")
            ax_s.grid(True, alpha=0.3)
            ax_g.set_title("Estimates (±1 sd band) and the gravity support applied")
            out.append((f"{ENGINEERING_APPENDIX}: estimates over the session and the gravity support", fig))
        if "assist_level" in (r.dtype.names or ()) and np.isfinite(r["assist_level"]).any():
            fig, (ax,) = fig_of(1, 2.4)
            ax.plot(t, 100.0 * r["assist_level"][sl], color="C3")
            ax.set_ylabel(_("assistance [%]"))
            ax.set_xlabel(_("time since the session started [s]"))
            ax.set_ylim(0, 105)
            ax.grid(True, alpha=0.3)
            ax.set_title(_("The robot's assistance over the session (assisted exercise)"))
            out.append((_("The robot's assistance over the session: it falls as the patient does more"), fig))
        active = [w for w in s.repetition_work if w[2] not in ("passive", "identification")]
        if active:
            ranges = {(ex, k): hi - lo for ex, k, lo, hi in s.repetitions}
            x = list(range(1, len(active) + 1))
            fig, (ax_r, ax_w) = fig_of(2, 4.0)
            ax_r.plot(x, [ranges.get((ex, k), np.nan) for ex, k, *_w in active], "o-", color="C0")
            ax_r.set_ylabel(_("range moved [°]"), fontsize="small")
            ax_r.grid(True, alpha=0.3)
            ax_r.set_title(_("What the patient did per repetition"))
            nan = float("nan")
            ax_w.plot(
                x,
                [nan if w[3] is None else 100.0 * w[3] for w in active],
                "o-",
                color="C1",
                label=_("the robot's share of the work"),
            )
            if any(w[4] is not None for w in active):
                ax_w.plot(
                    x,
                    [nan if w[4] is None else 100.0 * w[4] for w in active],
                    "s--",
                    color="C3",
                    label=_("assistance"),
                )
            ax_w.set_ylim(0, 105)
            ax_w.set_ylabel("%", fontsize="small")
            ax_w.set_xlabel(_("repetition (active, assisted and resistive exercises)"))
            ax_w.legend(loc="upper right", fontsize="small")
            ax_w.grid(True, alpha=0.3)
            out.append(
                (
                    _(
                        "The range the patient moved and the robot's share of the work in each repetition: the share falls as the patient does more"
                    ),
                    fig,
                )
            )
        if "rep_done" in (r.dtype.names or ()):
            fig, (ax,) = fig_of(1, 2.4)
            ax.step(t, r["rep_done"][sl], where="post", color="C1")
            ax.set_ylabel(_("repetitions"))
            ax.set_xlabel(_("time since the session started [s]"))
            ax.grid(True, alpha=0.3)
            ax.set_title(_("Repetitions of the exercise running"))
            out.append((_("Repetitions"), fig))
    if progress:
        x = list(range(1, len(progress) + 1))
        series = [
            (_("range of motion [°]"), [p.rom_range_deg for p in progress]),
            (_("repetitions"), [p.repetitions_done for p in progress]),
            (_("support [%]"), [p.support_pct for p in progress]),
        ]
        work = [getattr(p, "robot_work_pct", None) for p in progress]
        if any(w is not None for w in work):  # sessions with active exercise
            series.append((_("robot's share of the work [%]"), work))
        fig, axes = fig_of(len(series), 1.8 * len(series) + 0.1)
        for ax, (label, ys) in zip(axes, series, strict=True):
            ax.plot(x, [np.nan if y is None else y for y in ys], "o-")
            ax.set_ylabel(label, fontsize="small")
            ax.grid(True, alpha=0.3)
            ax.set_xticks(x)
        axes[-1].set_xticklabels([local_time(p.started_at)[:10] for p in progress], fontsize=7, rotation=30)
        axes[-1].set_xlabel(_("session"))
        axes[0].set_title(_("Progress over sessions, patient {pid}").format(pid=s.patient_id))
        out.append((_("Progress over sessions"), fig))
    return out


@dataclass(frozen=True)
class ReportFiles:
    """Where a report was written."""

    directory: Path
    html: Path
    pdf: Path


def _png_base64(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


_CSS = """
@page { size: A4; margin: 15mm 14mm 18mm 14mm;
        @bottom-center { content: "page " counter(page) " of " counter(pages); font-size: 8pt; } }
body { font-family: "DejaVu Sans", sans-serif; font-size: 10pt; max-width: 60em; margin: 1em auto;
       color: #000; background: #fff; }
h1 { font-size: 15pt; } h2 { font-size: 12pt; margin-top: 1.2em; page-break-after: avoid; }
table { border-collapse: collapse; margin-bottom: 1em; width: 100%; table-layout: auto; }
td, th { border: 1px solid #999; padding: 2px 5px; text-align: left; vertical-align: top;
         overflow-wrap: break-word; word-break: normal; white-space: normal; }
tr { page-break-inside: avoid; }
img { max-width: 100%; } figure { page-break-inside: avoid; margin: 0 0 1em 0; }
.help { color: #333; font-size: 90%; }
.signoff td { height: 2.2em; } .signoff th { width: 30%; }
.appendix { page-break-before: always; }
"""


def render_html(
    s: SessionSummary, tables: Sequence[Table], figures: Sequence[tuple[str, Any]], session_file: str
) -> str:
    """The report: one self-contained HTML page (images embedded as base64 PNG; no external
    link), the source of the PDF too. The clinical part first, with a sign-off; then the
    engineering appendix on a page of its own. Nothing is cut: a cell wraps."""
    from hil.i18n import language  # noqa: PLC0415

    title = _("Session report: patient {pid}, {when}").format(
        pid=s.patient_id, when=local_time(s.started_at)[:16]
    )
    h = [
        "<!DOCTYPE html>",
        f'<html lang="{language()}"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style>",
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if not s.complete:
        h.append(
            "<p><strong>"
            + html.escape(_("Incomplete: the session's end is not in the file."))
            + "</strong></p>"
        )

    def table(name: str, head: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
        h.append(f"<h2>{html.escape(name)}</h2>")
        if not rows:
            h.append("<p>" + html.escape(_("none")) + "</p>")
            return
        h.append("<table><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head) + "</tr>")
        h.extend("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
        h.append("</table>")

    def figure(caption: str, fig: Any) -> None:
        h.append(
            f'<figure><img src="data:image/png;base64,{_png_base64(fig)}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )

    clinical = [t for t in tables if not t[0].startswith(ENGINEERING_APPENDIX)]
    engineering = [t for t in tables if t[0].startswith(ENGINEERING_APPENDIX)]
    for name, head, rows in clinical:
        table(name, head, rows)
    for caption, fig in figures:
        if not caption.startswith(ENGINEERING_APPENDIX):
            figure(caption, fig)
    h.append("<h2>" + html.escape(_("Sign-off")) + "</h2>")
    h.append('<table class="signoff">')
    for label in (_("therapist (name)"), _("signature"), _("date")):
        h.append(f"<tr><th>{html.escape(label)}</th><td></td></tr>")
    h.append("</table>")
    h.append(f'<h1 class="appendix" id="engineering">{ENGINEERING_APPENDIX}</h1>')
    h.append(
        f'<p class="help"><b>{ARM_WEIGHT}</b>: {html.escape(ARM_WEIGHT_HELP)}.<br>'
        f"<b>{INERTIA}</b>: {html.escape(INERTIA_HELP)}.<br>"
        f"Angles in the clinical part are elbow flexion = joint angle - {math.degrees(s.anatomical_zero_rad):.1f}° "
        f"(robot.anatomical_zero_rad = {s.anatomical_zero_rad:.4f} rad).</p>"
    )
    for name, head, rows in engineering:
        table(name, head, rows)
    for caption, fig in figures:
        if caption.startswith(ENGINEERING_APPENDIX):
            figure(caption, fig)
    h.append(
        f'<p class="help">Made from the service\'s session file {html.escape(session_file)} '
        f"({s.samples} samples at 1 kHz) on {html.escape(local_time(_now_iso()))}.</p>"
    )
    h.append("</body></html>")
    return "\n".join(h) + "\n"


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def write_pdf(path: Path, html_text: str) -> Path:
    """The printable PDF: the report's HTML rendered by WeasyPrint (the ``report`` extra).

    Raises:
        OperationError: WeasyPrint is not installed (names the extra).
    """
    try:
        from weasyprint import HTML  # noqa: PLC0415
    except ImportError as err:
        raise OperationError(f"the PDF needs WeasyPrint: pip install 'rehab-hil[report]' ({err})") from err
    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    logging.getLogger("fontTools").setLevel(logging.ERROR)
    HTML(string=html_text).write_pdf(str(path))
    return path


def write_report(
    ps: PatientSession,
    out_dir: str | os.PathLike[str],
    *,
    patients_root: str | os.PathLike[str] | None = None,
    record_progress: bool = True,
) -> tuple[ReportFiles, SessionSummary]:
    """Write ``report.html`` and ``report.pdf`` for one patient session into ``out_dir``.

    With ``patients_root``, the session's progress record is appended to the patient's progress
    history first (replacing an earlier one for the same session; not with ``record_progress``
    False), and the progress over all recorded sessions goes into the report.

    Raises:
        OperationError: no samples, or the files cannot be written.
    """
    if len(ps.records) == 0:
        raise OperationError(f"{ps.path}: the session of {ps.patient_id or 'nobody'} holds no samples")
    s = summarize(ps)
    progress: list[Any] = []
    if patients_root is not None and ps.patient_id:
        from hil.patients.store import PatientStore, progress_from_summary  # noqa: PLC0415

        store = PatientStore(patients_root)
        try:
            if record_progress:
                store.record_progress(progress_from_summary(s, str(ps.path)))
        except OSError as err:
            raise OperationError(
                f"cannot record the progress of {ps.patient_id} in {patients_root}: {err}"
            ) from err
        progress = store.progress(ps.patient_id)
    tables = report_tables(s, progress)
    figures = make_figures(ps, s, progress)
    out = Path(out_dir)
    html_path, pdf_path = out / "report.html", out / "report.pdf"
    try:
        out.mkdir(parents=True, exist_ok=True)
        text = render_html(s, tables, figures, str(ps.path))
        tmp = html_path.with_suffix(".html.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, html_path)
        tmp_pdf = pdf_path.with_suffix(".pdf.tmp")
        write_pdf(tmp_pdf, text)
        os.replace(tmp_pdf, pdf_path)
    except OSError as err:
        raise OperationError(f"cannot write the session report to {out}: {err}") from err
    return ReportFiles(out, html_path, pdf_path), s


# ------------------------------------------------------------------------------------------------
# `hil report SESSION_FILE` (and the service's child process)
# ------------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``hil report``."""
    parser.add_argument("session_file", type=Path, help="the service's session file (.rhs)")
    parser.add_argument(
        "--session",
        type=int,
        default=None,
        metavar="N",
        help="which patient session in the file (0 = first, -1 = last; default: last)",
    )
    parser.add_argument(
        "--started-at", default=None, help="the patient session that started at this ISO time"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (default: <data dir>/reports/<patient>/<start>)",
    )
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="the service's data directory (default: the deployed service's, else yours)",
    )
    parser.add_argument("--patients-root", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--wait-s", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--nice", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument(
        "--record-progress",
        action="store_true",
        help="add the session to the patient's progress history (replacing it if it is "
        "there); without it the history is only read, for the comparison and the trend",
    )
    parser.add_argument(
        "--language",
        choices=("en", "de"),
        default=None,
        help="the language of the clinical part (default: $HIL_LANGUAGE, else en)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")


def run(args: argparse.Namespace) -> int:
    """Run ``hil report``: 0 written, 1 failed (the error is printed)."""
    if args.parent_pid is not None:
        _die_with_parent(args.parent_pid)
    if args.nice:
        try:
            os.nice(int(args.nice))
        except OSError:
            pass
    try:
        from hil.patients.store import default_patient_root, reader_data_dir  # noqa: PLC0415

        ps = load_patient_session(
            args.session_file,
            started_at=args.started_at,
            index=args.session,
            wait_s=max(0.0, float(args.wait_s)),
            parent_pid=args.parent_pid,
        )
        data_dir = args.data_dir if args.data_dir is not None else reader_data_dir()
        out = args.out or report_dir_for(report_root(data_dir), ps.patient_id, ps.started_at)
        root = args.patients_root if args.patients_root is not None else default_patient_root(data_dir)
        from hil.i18n import set_language  # noqa: PLC0415

        try:
            set_language(args.language)
        except ValueError as err:
            raise ConfigError(str(err), key="--language") from None
        # the patient history is written only when asked (the service asks for its own report)
        files, s = write_report(
            ps, out, patients_root=root if ps.patient_id else None, record_progress=bool(args.record_progress)
        )
    except (OperationError, ConfigError) as err:
        if args.json:
            print(json.dumps({"ok": False, "error": str(err)}))
            return 1
        raise
    if args.json:
        print(
            json.dumps(
                {
                    "ok": True,
                    "html": str(files.html),
                    "pdf": str(files.pdf),
                    "patient_id": ps.patient_id,
                    "rom_min_deg": s.rom_min_deg,
                    "rom_max_deg": s.rom_max_deg,
                    "repetitions_done": s.repetitions_done,
                }
            )
        )
    else:
        print(f"report for patient {s.patient_id}, {local_time(s.started_at)}:")
        print(f"  {files.html}")
        print(f"  {files.pdf}")
    return 0


def _die_with_parent(parent_pid: int) -> None:
    """The service's report child never outlives the service: SIGTERM when it dies, and out at
    once if it is already gone (started from the housekeeping thread, so without a ``preexec_fn``)."""
    from hil.service.proclife import die_with_parent_now  # noqa: PLC0415

    if not die_with_parent_now(parent_pid):
        raise OperationError(f"the service (pid {parent_pid}) is gone; no report")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.service.report``: the service's report child (same options as ``hil report``)."""
    parser = argparse.ArgumentParser(prog="hil report", description="session report from a session file")
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except (OperationError, ConfigError) as err:
        print(f"hil report: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())


__all__ = [
    "ARM_WEIGHT",
    "INERTIA",
    "REPORT_FIELDS",
    "SESSION_NOTE_COMMANDS",
    "ExerciseSummary",
    "PatientSession",
    "ReportFiles",
    "SessionReports",
    "SessionSummary",
    "add_arguments",
    "confidence_text",
    "exercise_event",
    "list_sessions",
    "load_patient_session",
    "local_time",
    "report_dir_for",
    "report_tables",
    "run",
    "summarize",
    "write_report",
]
