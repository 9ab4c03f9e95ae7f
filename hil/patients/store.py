"""Patient parameter history: each session's final forearm estimates per pseudonymous patient ID.

Storage: one append-only JSON-lines file per patient, ``<root>/<patient_id>.jsonl``. Each line is
one finished session (schema version ``v``)::

    {"v": 1, "patient_id": "P0042", "j_h_kgm2": 0.0331, "g_h_nm": 2.66, "var_j_h": 1e-6,
     "var_g_h": 1e-4, "started_at": "2026-12-12T10:00:00+00:00", "ended_at": "...",
     "session_file": "runs/....session", "estimator": "rls", "recorded_at": "..."}

Crash safety: a record is written with a single ``write`` on an ``O_APPEND`` descriptor under an
exclusive ``flock``, then ``fsync``'d (and the directory is fsync'd when the file is created), so
a crash loses at most the record being written. A torn (unterminated or unparsable) last line is
tolerated on reading (skipped, logged) and is terminated before the next append, so it can never
corrupt a later record. Corrupt lines elsewhere are skipped and counted, never silently trusted.

Identity: IDs are pseudonyms, validated by :func:`validate_patient_id` (``PATIENT_ID_RE`` plus at
least one digit, so a plain name such as ``MariaMeier`` is refused). No name, birth date or e-mail
is ever stored here; the clinic keeps the key that maps pseudonyms to people elsewhere.

The ``hil patients`` subcommand lists patients, shows one patient's history as a table (or JSON),
and can plot J_H and m_H g r_H over sessions to a PNG.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import fcntl
import json
import logging
import math
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hil.core.patient_id import PATIENT_ID_RE, validate_patient_id  # the rule lives there; re-exported
from hil.errors import ConfigError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
"""Version written into every record (``v``)."""

_J_H_MAX_KGM2 = 2.0
_G_H_MAX_NM = 50.0


def default_patient_root(data_dir: str | Path | None = None) -> Path:
    """Where patient histories live.

    Args:
        data_dir: The config's ``telemetry.data_dir``, if set: the store is ``<data_dir>/patients``.

    Returns:
        ``<data_dir>/patients``, else ``$REHAB_HIL_DATA_DIR/patients`` (``--data-dir``), else
        ``$XDG_DATA_HOME/rehab-hil/patients``, else ``~/.local/share/rehab-hil/patients``.
    """
    if data_dir is not None:
        return Path(data_dir).expanduser() / "patients"
    explicit = os.environ.get("REHAB_HIL_DATA_DIR")
    if explicit:
        return Path(explicit).expanduser() / "patients"
    xdg = os.environ.get("XDG_DATA_HOME")
    base = Path(xdg) if xdg else Path.home() / ".local" / "share"
    return base / "rehab-hil" / "patients"


#: The deployed service's data directory (systemd ``StateDirectory=rehab-hil``).
DEPLOYED_DATA_DIR = Path("/var/lib/rehab-hil")


def reader_data_dir() -> Path:
    """The data directory the clinician's tools (``hil patients``, ``hil report``) read by default:
    the deployed service's (``/var/lib/rehab-hil``, where ``rehab-hil.service`` keeps the patient
    history and the reports) when it exists, else this user's own
    (:func:`hil.config.loader.default_data_dir`, where a service run by this user writes)."""
    from hil.config.loader import default_data_dir  # noqa: PLC0415

    if os.environ.get("REHAB_HIL_DATA_DIR"):  # --data-dir: exactly that one
        return default_data_dir()
    if (DEPLOYED_DATA_DIR / "patients").is_dir() or (DEPLOYED_DATA_DIR / "reports").is_dir():
        return DEPLOYED_DATA_DIR
    return default_data_dir()


def _timestamp(key: str, value: Any) -> str:
    """Normalise a time stamp to ISO 8601 (UTC when it carries no zone)."""
    if isinstance(value, _dt.datetime):
        ts = value
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise ConfigError(f"must be finite, got {value!r}", key=key)
        ts = _dt.datetime.fromtimestamp(float(value), tz=_dt.UTC)
    elif isinstance(value, str):
        try:
            ts = _dt.datetime.fromisoformat(value)
        except ValueError:
            raise ConfigError(f"not an ISO 8601 time: {value!r}", key=key) from None
    else:
        raise ConfigError(
            f"expected a datetime, epoch seconds or ISO 8601 string, got {type(value).__name__}", key=key
        )
    if ts.tzinfo is None:
        ts = ts.replace(tzinfo=_dt.UTC)
    return ts.isoformat()


def _number(key: str, value: Any, lo: float, hi: float) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"expected a number, got {value!r}", key=key)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"expected a number, got {value!r}", key=key) from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(f"{v!r} is out of range", key=key, allowed=f"[{lo:g}, {hi:g}]")
    return v


@dataclass(frozen=True, slots=True)
class PatientEstimate:
    """One finished session's final forearm estimate.

    Attributes:
        patient_id: Pseudonymous ID.
        j_h_kgm2: Forearm inertia J_H (kg m^2).
        g_h_nm: Forearm gravity coefficient m_H g r_H (Nm).
        var_j_h: Variance (or the estimator's documented confidence proxy) of J_H ((kg m^2)^2).
        var_g_h: Variance (or proxy) of m_H g r_H (Nm^2).
        started_at: Session start, ISO 8601.
        ended_at: Session end, ISO 8601.
        session_file: Path of the session's telemetry file ("" if none).
        estimator: Name of the estimator the values come from (e.g. ``"rls"``).
        recorded_at: When this record was appended, ISO 8601.
    """

    patient_id: str
    j_h_kgm2: float
    g_h_nm: float
    var_j_h: float
    var_g_h: float
    started_at: str
    ended_at: str
    session_file: str
    estimator: str
    recorded_at: str

    @property
    def std_j_h_kgm2(self) -> float:
        """Standard deviation of J_H (kg m^2)."""
        return math.sqrt(self.var_j_h)

    @property
    def std_g_h_nm(self) -> float:
        """Standard deviation of m_H g r_H (Nm)."""
        return math.sqrt(self.var_g_h)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (with the schema version)."""
        d: dict[str, Any] = {"v": SCHEMA_VERSION}
        d.update(asdict(self))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PatientEstimate:
        """Parse one stored record.

        Raises:
            ConfigError: A field is missing or invalid, or the schema version is unknown.
        """
        if d.get("v") != SCHEMA_VERSION:
            raise ConfigError(f"unknown record version {d.get('v')!r}", key="v", allowed=str(SCHEMA_VERSION))
        try:
            return cls(
                patient_id=validate_patient_id(d["patient_id"]),
                j_h_kgm2=_number("j_h_kgm2", d["j_h_kgm2"], 0.0, _J_H_MAX_KGM2),
                g_h_nm=_number("g_h_nm", d["g_h_nm"], 0.0, _G_H_MAX_NM),
                var_j_h=_number("var_j_h", d["var_j_h"], 0.0, math.inf),
                var_g_h=_number("var_g_h", d["var_g_h"], 0.0, math.inf),
                started_at=_timestamp("started_at", d["started_at"]),
                ended_at=_timestamp("ended_at", d["ended_at"]),
                session_file=str(d.get("session_file", "")),
                estimator=str(d["estimator"]),
                recorded_at=_timestamp("recorded_at", d["recorded_at"]),
            )
        except KeyError as err:
            raise ConfigError("missing field", key=str(err.args[0])) from None


PROGRESS_VERSION = 1
"""Version of the progress records (``<root>/progress/<patient_id>.jsonl``)."""


def _opt_number(d: dict[str, Any], key: str, lo: float, hi: float) -> float | None:
    v = d.get(key)
    return None if v is None else _number(key, v, lo, hi)


@dataclass(frozen=True, slots=True)
class SessionProgress:
    """One session's outcome for the progress over sessions (written by the session report).

    Attributes:
        patient_id: Pseudonymous ID.
        started_at: Session start, ISO 8601.
        ended_at: Session end, ISO 8601 ("" if the file does not hold it).
        session_file: The session file the numbers come from.
        rom_min_deg, rom_max_deg: Range of motion achieved over the session's exercises, degrees
            (None: no exercise reached its own trajectory).
        repetitions_done, repetitions_planned: Over the session's exercises.
        support_pct: Gravity support while exercising (median), % (None: no exercise).
        g_h_nm: m_H g r_H, "arm weight (gravity torque)", Nm, at the end (None if unknown).
        j_h_kgm2: J_H, "forearm inertia", kg m^2, at the end (None if unknown).
        estimator: The estimator the two come from.
        pain: The last pain rating 0-10 entered (None if none).
        therapist: As entered ("" if not).
        exercise: The session's last exercise set-up (SI, as ``set_exercise`` takes it), which
            the next session proposes; None if none ran (or an older record).
        yield_events: Spasms and obstacles the robot yielded to (None: an older record).
        side: The arm exercised, ``left`` or ``right`` ("" if not said); the next session
            of the patient takes it when the dashboard does not say.
        anatomical_zero_rad: The robot's joint angle at full extension when the session ran
            (``robot.anatomical_zero_rad``): the ROM above is in joint degrees, the clinician
            reads flexion = joint angle - this (None: an older record).
        active_rom_deg: The largest range the patient moved in one repetition of an active,
            assisted or resistive exercise, degrees (None: none ran, or an older record).
        robot_work_pct: The robot's share of the positive work over those repetitions (their
            median), % (None: none ran, or an older record).
    """

    patient_id: str
    started_at: str
    ended_at: str
    session_file: str
    rom_min_deg: float | None
    rom_max_deg: float | None
    repetitions_done: int
    repetitions_planned: int
    support_pct: float | None
    g_h_nm: float | None
    j_h_kgm2: float | None
    estimator: str
    pain: int | None
    therapist: str
    exercise: dict[str, Any] | None = None
    yield_events: int | None = None
    side: str = ""
    anatomical_zero_rad: float | None = None
    active_rom_deg: float | None = None
    robot_work_pct: float | None = None

    @property
    def rom_range_deg(self) -> float | None:
        """Range of motion achieved, degrees."""
        if self.rom_min_deg is None or self.rom_max_deg is None:
            return None
        return self.rom_max_deg - self.rom_min_deg

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (with the schema version)."""
        d: dict[str, Any] = {"v": PROGRESS_VERSION}
        d.update(asdict(self))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SessionProgress:
        """Parse one stored record.

        Raises:
            ConfigError: A field is missing or invalid, or the version is unknown.
        """
        if d.get("v") != PROGRESS_VERSION:
            raise ConfigError(
                f"unknown record version {d.get('v')!r}", key="v", allowed=str(PROGRESS_VERSION)
            )
        try:
            pain = d.get("pain")
            if pain is not None and (
                isinstance(pain, bool) or not isinstance(pain, int) or not 0 <= pain <= 10
            ):
                raise ConfigError(f"{pain!r} is not a 0-10 rating", key="pain")
            return cls(
                patient_id=validate_patient_id(d["patient_id"]),
                started_at=_timestamp("started_at", d["started_at"]),
                ended_at=_timestamp("ended_at", d["ended_at"]) if d.get("ended_at") else "",
                session_file=str(d.get("session_file", "")),
                rom_min_deg=_opt_number(d, "rom_min_deg", -360.0, 360.0),
                rom_max_deg=_opt_number(d, "rom_max_deg", -360.0, 360.0),
                repetitions_done=int(_number("repetitions_done", d["repetitions_done"], 0, 1e6)),
                repetitions_planned=int(_number("repetitions_planned", d["repetitions_planned"], 0, 1e6)),
                support_pct=_opt_number(d, "support_pct", 0.0, 100.0),
                g_h_nm=_opt_number(d, "g_h_nm", -_G_H_MAX_NM, _G_H_MAX_NM),
                j_h_kgm2=_opt_number(d, "j_h_kgm2", -_J_H_MAX_KGM2, _J_H_MAX_KGM2),
                estimator=str(d.get("estimator", "")),
                pain=pain,
                therapist=str(d.get("therapist", "")),
                exercise=dict(d["exercise"]) if isinstance(d.get("exercise"), dict) else None,
                yield_events=(
                    int(_number("yield_events", d["yield_events"], 0, 1e6))
                    if d.get("yield_events") is not None
                    else None
                ),
                side=str(d.get("side") or "") if d.get("side") in ("left", "right") else "",
                anatomical_zero_rad=_opt_number(d, "anatomical_zero_rad", -math.pi, math.pi),
                active_rom_deg=_opt_number(d, "active_rom_deg", 0.0, 360.0),
                robot_work_pct=_opt_number(d, "robot_work_pct", 0.0, 100.0),
            )
        except KeyError as err:
            raise ConfigError("missing field", key=str(err.args[0])) from None


def progress_from_summary(s: Any, session_file: str) -> SessionProgress:
    """A :class:`SessionProgress` from a :class:`hil.service.report.SessionSummary`."""
    return SessionProgress(
        patient_id=validate_patient_id(s.patient_id),
        started_at=_timestamp("started_at", s.started_at),
        ended_at=_timestamp("ended_at", s.ended_at) if s.ended_at else "",
        session_file=session_file,
        rom_min_deg=s.rom_min_deg,
        rom_max_deg=s.rom_max_deg,
        repetitions_done=int(s.repetitions_done),
        repetitions_planned=int(s.repetitions_planned),
        support_pct=s.support_pct,
        g_h_nm=s.g_h_nm,
        j_h_kgm2=s.j_h_kgm2,
        estimator=s.estimator,
        pain=s.pain[-1][1] if s.pain else None,
        therapist=s.therapist,
        exercise=getattr(s, "last_exercise", None),
        yield_events=len(getattr(s, "interaction_events", ())),
        side=str(getattr(s, "side", "") or ""),
        anatomical_zero_rad=getattr(s, "anatomical_zero_rad", None),
        **_active_progress(s),
    )


def _active_progress(s: Any) -> dict[str, float | None]:
    """``active_rom_deg`` and ``robot_work_pct`` of a session summary's repetitions in the active
    kinds (``repetition_work`` beside ``repetitions``)."""
    import statistics

    ranges = {(ex, k): hi - lo for ex, k, lo, hi in getattr(s, "repetitions", ())}
    active = [w for w in getattr(s, "repetition_work", ()) if w[2] not in ("passive", "identification")]
    moved = [ranges[(w[0], w[1])] for w in active if (w[0], w[1]) in ranges]
    shares = [100.0 * w[3] for w in active if w[3] is not None]
    return {
        "active_rom_deg": max(moved) if moved else None,
        "robot_work_pct": statistics.median(shares) if shares else None,
    }


class PatientStore:
    """Append-only, crash-safe per-patient history of final session estimates.

    Args:
        root: Directory holding ``<patient_id>.jsonl`` files (created on first write, mode 0700).
            Default :func:`default_patient_root`.

    Attributes:
        root: The directory.
        skipped_lines: Corrupt or torn lines skipped by the last :meth:`history` call.
    """

    def __init__(self, root: str | os.PathLike[str] | None = None) -> None:
        self.root = Path(root) if root is not None else default_patient_root()
        self.skipped_lines = 0

    def _path(self, patient_id: str) -> Path:
        return self.root / f"{validate_patient_id(patient_id)}.jsonl"

    def record_session(
        self,
        patient_id: str,
        *,
        j_h_kgm2: float,
        g_h_nm: float,
        var_j_h: float,
        var_g_h: float,
        started_at: Any,
        ended_at: Any,
        session_file: str | Path | None,
        estimator: str,
    ) -> None:
        """Append one finished session's final estimate (fsync'd before returning).

        Args:
            patient_id: Pseudonymous ID (see :func:`validate_patient_id`).
            j_h_kgm2: J_H (kg m^2), finite, in [0, 2].
            g_h_nm: m_H g r_H (Nm), finite, in [0, 50].
            var_j_h: Variance of J_H, finite, >= 0.
            var_g_h: Variance of m_H g r_H, finite, >= 0.
            started_at: Session start: datetime, epoch seconds or ISO 8601 string.
            ended_at: Session end, same forms; not before ``started_at``.
            session_file: The session's telemetry file, or None.
            estimator: Estimator name (non-empty).

        Raises:
            ConfigError: An argument is invalid (nothing is written).
            OSError: The file cannot be written.
        """
        if not isinstance(estimator, str) or not estimator.strip():
            raise ConfigError("must be a non-empty string", key="estimator")
        now = _dt.datetime.now(tz=_dt.UTC).isoformat()
        rec = PatientEstimate(
            patient_id=validate_patient_id(patient_id),
            j_h_kgm2=_number("j_h_kgm2", j_h_kgm2, 0.0, _J_H_MAX_KGM2),
            g_h_nm=_number("g_h_nm", g_h_nm, 0.0, _G_H_MAX_NM),
            var_j_h=_number("var_j_h", var_j_h, 0.0, math.inf),
            var_g_h=_number("var_g_h", var_g_h, 0.0, math.inf),
            started_at=_timestamp("started_at", started_at),
            ended_at=_timestamp("ended_at", ended_at),
            session_file="" if session_file is None else str(session_file),
            estimator=estimator,
            recorded_at=now,
        )
        if _dt.datetime.fromisoformat(rec.ended_at) < _dt.datetime.fromisoformat(rec.started_at):
            raise ConfigError("session ends before it starts", key="ended_at", allowed=f">= {rec.started_at}")
        line = (json.dumps(rec.to_dict(), separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")
        self._append(self._path(patient_id), line)

    def _append(self, path: Path, line: bytes) -> None:
        created_dir = not self.root.exists()
        self.root.mkdir(parents=True, exist_ok=True, mode=0o750)
        if created_dir:
            _fsync_dir(self.root.parent)
        self._append_to(path, line)

    def _append_to(self, path: Path, line: bytes) -> None:
        created = not path.exists()
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            size = os.fstat(fd).st_size
            if size > 0:
                with open(path, "rb") as fh:
                    fh.seek(size - 1)
                    last = fh.read(1)
                if last != b"\n":
                    # A torn record from a crash: terminate it so it stays a single bad line.
                    log.warning("%s: terminating a torn last line before appending", path)
                    line = b"\n" + line
            written = os.write(fd, line)
            if written != len(line):
                raise OSError(f"short write to {path}: {written} of {len(line)} bytes")
            os.fsync(fd)
        finally:
            os.close(fd)
        if created:
            _fsync_dir(path.parent)

    def history(self, patient_id: str) -> list[PatientEstimate]:
        """All recorded sessions of a patient, oldest first (in append order).

        Torn or corrupt lines are skipped (counted in :attr:`skipped_lines`, logged).

        Raises:
            ConfigError: ``patient_id`` is not a valid pseudonymous ID.
        """
        path = self._path(patient_id)
        self.skipped_lines = 0
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return []
        out: list[PatientEstimate] = []
        lines = data.split(b"\n")
        for n, raw in enumerate(lines, start=1):
            if not raw.strip():
                continue
            try:
                rec = PatientEstimate.from_dict(json.loads(raw.decode("utf-8")))
            except (ValueError, ConfigError, AttributeError) as err:
                self.skipped_lines += 1
                torn = n == len(lines) and not data.endswith(b"\n")
                log.warning("%s line %d: %s record skipped: %s", path, n, "torn" if torn else "corrupt", err)
                continue
            if rec.patient_id != patient_id:
                self.skipped_lines += 1
                log.warning("%s line %d: record for %r skipped", path, n, rec.patient_id)
                continue
            out.append(rec)
        return out

    def last_estimate(self, patient_id: str) -> PatientEstimate | None:
        """The most recent session's estimate, or None for a new patient.

        Raises:
            ConfigError: ``patient_id`` is not a valid pseudonymous ID.
        """
        hist = self.history(patient_id)
        return hist[-1] if hist else None

    def _progress_path(self, patient_id: str) -> Path:
        return self.root / "progress" / f"{validate_patient_id(patient_id)}.jsonl"

    def record_progress(self, rec: SessionProgress) -> None:
        """Append one session's progress record (same crash safety as :meth:`record_session`).
        A later record for the same session (a report made again) replaces it on reading.

        Raises:
            ConfigError: The record does not survive its own validation (nothing is written).
            OSError: The file cannot be written.
        """
        d = rec.to_dict()
        SessionProgress.from_dict(json.loads(json.dumps(d)))  # the record must read back
        line = (json.dumps(d, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")
        path = self._progress_path(rec.patient_id)
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o750)
        self._append_to(path, line)

    def progress(self, patient_id: str) -> list[SessionProgress]:
        """The patient's sessions' progress records, oldest session first (one per session).

        Raises:
            ConfigError: ``patient_id`` is not a valid pseudonymous ID.
        """
        path = self._progress_path(patient_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return []
        by_session: dict[tuple[str, str], SessionProgress] = {}
        for n, raw in enumerate(data.split(b"\n"), start=1):
            if not raw.strip():
                continue
            try:
                rec = SessionProgress.from_dict(json.loads(raw.decode("utf-8")))
            except (ValueError, ConfigError, AttributeError, TypeError) as err:
                log.warning("%s line %d: corrupt progress record skipped: %s", path, n, err)
                continue
            if rec.patient_id == patient_id:
                by_session[(rec.session_file, rec.started_at)] = rec
        return sorted(by_session.values(), key=lambda r: r.started_at)

    def patients(self) -> list[str]:
        """Sorted IDs of all patients with a history file (files with invalid names are ignored)."""
        if not self.root.is_dir():
            return []
        ids = []
        for p in self.root.glob("*.jsonl"):
            try:
                ids.append(validate_patient_id(p.stem))
            except ConfigError:
                log.warning("ignoring %s: not a pseudonymous ID", p)
        return sorted(ids)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def plot_history(history: Iterable[PatientEstimate], path: str | Path) -> Path:
    """Plot J_H and m_H g r_H over sessions (error bars +-2 sigma) to a PNG.

    Raises:
        ConfigError: ``history`` is empty.
    """
    hist = list(history)
    if not hist:
        raise ConfigError("no sessions to plot", key="patient_id")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = list(range(1, len(hist) + 1))
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    try:
        ax1.errorbar(
            x, [h.j_h_kgm2 for h in hist], yerr=[2 * h.std_j_h_kgm2 for h in hist], fmt="o-", capsize=3
        )
        ax1.set_ylabel("J_H (kg m²)")
        ax1.set_title(f"Patient {hist[0].patient_id}: final estimates per session (±2σ)")
        ax1.grid(True, alpha=0.3)
        ax2.errorbar(
            x,
            [h.g_h_nm for h in hist],
            yerr=[2 * h.std_g_h_nm for h in hist],
            fmt="s-",
            capsize=3,
            color="C1",
        )
        ax2.set_ylabel("m_H g r_H (Nm)")
        ax2.set_xlabel("session")
        ax2.set_xticks(x, [h.started_at[:10] + f"\n#{i}" for i, h in zip(x, hist, strict=True)], fontsize=7)
        ax2.grid(True, alpha=0.3)
        fig.tight_layout()
        out = Path(path)
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out


# -- the `hil patients` subcommand ------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``hil patients``."""
    parser.add_argument("patient_id", nargs="?", help="show this patient's history (default: list patients)")
    parser.add_argument(
        "--root",
        type=Path,
        default=None,
        help="patient store directory (default: the deployed service's /var/lib/rehab-hil/patients "
        "if it exists, else your $XDG_DATA_HOME/rehab-hil/patients)",
    )
    parser.add_argument(
        "--config", type=Path, default=None, help="service config: use its telemetry.data_dir"
    )
    parser.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="PNG",
        help="plot the progress over sessions (ROM, repetitions, support, arm weight, J_H)",
    )
    parser.add_argument(
        "--engineer",
        action="store_true",
        help="add the engineer's columns to the progress table (arm weight in Nm, J_H in kg m²)",
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _root_from_args(args: argparse.Namespace) -> Path:
    if args.root is not None:
        return args.root
    if getattr(args, "data_dir", None) is not None:  # the command line beats the config
        return default_patient_root(args.data_dir)
    if args.config is not None:
        from hil.config.loader import read_yaml, section

        src = str(args.config)
        tel = section(read_yaml(args.config), "telemetry", source=src)
        data_dir = tel.get("data_dir")
        if data_dir is not None:
            if not isinstance(data_dir, str) or not data_dir:
                raise ConfigError("must be a non-empty path string", key="telemetry.data_dir", source=src)
            return default_patient_root(data_dir)
    return default_patient_root(reader_data_dir())


def run(args: argparse.Namespace) -> int:
    """Run ``hil patients``; returns the exit code (0 ok, 1 unknown patient)."""
    from rich.console import Console
    from rich.table import Table

    store = PatientStore(_root_from_args(args))
    console = Console()
    if args.patient_id is None:
        ids = store.patients()
        if args.json:
            print(json.dumps({"root": str(store.root), "patients": ids}))
            return 0
        if not ids:
            console.print(f"no patients recorded in {store.root}")
            return 0
        table = Table(title=f"patients in {store.root}")
        for col in ("patient", "sessions", "last session", "J_H (kg m²)", "m_H g r_H (Nm)"):
            table.add_column(col)
        for pid in ids:
            hist = store.history(pid)
            last = hist[-1] if hist else None
            table.add_row(
                pid,
                str(len(hist)),
                last.started_at if last else "-",
                f"{last.j_h_kgm2:.4f}" if last else "-",
                f"{last.g_h_nm:.4f}" if last else "-",
            )
        console.print(table)
        return 0

    pid = validate_patient_id(args.patient_id)
    hist = store.history(pid)
    prog = store.progress(pid)
    if prog:
        return _show_progress(console, store, pid, hist, prog, args)
    if not hist:
        msg = f"no sessions recorded for patient {pid} in {store.root}"
        if args.json:
            print(json.dumps({"patient_id": pid, "sessions": [], "error": msg}))
        else:
            console.print(msg)
        return 1
    if args.plot is not None:
        plot_history(hist, args.plot)
    if args.json:
        out: dict[str, Any] = {
            "patient_id": pid,
            "sessions": [h.to_dict() for h in hist],
            "skipped_lines": store.skipped_lines,
        }
        if args.plot is not None:
            out["plot"] = str(args.plot)
        print(json.dumps(out))
        return 0
    table = Table(title=f"patient {pid}: {len(hist)} session(s)")
    for col in (
        "#",
        "started",
        "ended",
        "estimator",
        "J_H (kg m²)",
        "±2σ",
        "m_H g r_H (Nm)",
        "±2σ",
        "session file",
    ):
        table.add_column(col)
    for i, h in enumerate(hist, start=1):
        table.add_row(
            str(i),
            h.started_at,
            h.ended_at,
            h.estimator,
            f"{h.j_h_kgm2:.4f}",
            f"{2 * h.std_j_h_kgm2:.2g}",
            f"{h.g_h_nm:.4f}",
            f"{2 * h.std_g_h_nm:.2g}",
            h.session_file or "-",
        )
    console.print(table)
    if store.skipped_lines:
        console.print(f"[yellow]WARN[/]: {store.skipped_lines} torn or corrupt line(s) skipped")
    if args.plot is not None:
        console.print(f"plot written: {args.plot}")
    return 0


def plot_progress(progress: Iterable[SessionProgress], path: str | Path) -> Path:
    """Plot ROM achieved (degrees), repetitions, support level (%), arm weight m_H g r_H (Nm) and
    forearm inertia J_H (kg m^2) over sessions to a PNG.

    Raises:
        ConfigError: no sessions.
    """
    prog = list(progress)
    if not prog:
        raise ConfigError("no sessions to plot", key="patient_id")
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(7, 9), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    x = list(range(1, len(prog) + 1))
    series: tuple[tuple[str, list[Any]], ...] = (
        ("range of motion [°]", [p.rom_range_deg for p in prog]),
        ("repetitions", [p.repetitions_done for p in prog]),
        ("support [%]", [p.support_pct for p in prog]),
        ("arm weight m_H g r_H [Nm]", [p.g_h_nm for p in prog]),
        ("forearm inertia J_H [kg m²]", [p.j_h_kgm2 for p in prog]),
    )
    axes = [fig.add_subplot(len(series), 1, i + 1) for i in range(len(series))]
    for ax, (label, ys) in zip(axes, series, strict=True):
        ax.plot(x, [math.nan if y is None else y for y in ys], "o-")
        ax.set_ylabel(label, fontsize="small")
        ax.set_xticks(x)
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"Patient {prog[0].patient_id}: progress over sessions")
    axes[-1].set_xticklabels(
        [p.started_at[:10] + f"\n#{i}" for i, p in zip(x, prog, strict=True)], fontsize=7
    )
    axes[-1].set_xlabel("session")
    out = Path(path)
    fig.savefig(out)
    return out


def _local(iso: str) -> str:
    try:
        return _dt.datetime.fromisoformat(iso).astimezone().strftime("%Y-%m-%d %H:%M %Z")
    except ValueError:
        return iso


def _show_progress(
    console: Any,
    store: PatientStore,
    pid: str,
    hist: list[PatientEstimate],
    prog: list[SessionProgress],
    args: argparse.Namespace,
) -> int:
    """``hil patients PID`` with progress records: the progress table (and plot)."""
    from rich.table import Table

    if args.plot is not None:
        plot_progress(prog, args.plot)
    if args.json:
        out: dict[str, Any] = {
            "patient_id": pid,
            "progress": [p.to_dict() for p in prog],
            "sessions": [h.to_dict() for h in hist],
            "skipped_lines": store.skipped_lines,
        }
        if args.plot is not None:
            out["plot"] = str(args.plot)
        print(json.dumps(out))
        return 0
    engineer = bool(getattr(args, "engineer", False))
    table = Table(title=f"patient {pid}: progress over {len(prog)} session(s)")
    cols = ["#", "start (local)", "arm", "range of motion (flexion)", "reps done/planned", "support"]
    cols += ["arm weight (Nm)", "J_H (kg m²)"] if engineer else []
    cols += ["spasms/obstacles", "pain 0-10", "therapist"]
    for col in cols:
        table.add_column(col)
    for i, p in enumerate(prog, start=1):
        # the record's ROM is in joint degrees; the clinician reads elbow flexion (0 = straight)
        zero_deg = math.degrees(p.anatomical_zero_rad if p.anatomical_zero_rad is not None else -math.pi / 2)
        rom = (
            f"{p.rom_min_deg - zero_deg:.0f}°-{p.rom_max_deg - zero_deg:.0f}° ({p.rom_range_deg:.1f}°)"
            if p.rom_range_deg is not None and p.rom_min_deg is not None and p.rom_max_deg is not None
            else "-"
        )
        row = [
            str(i),
            _local(p.started_at),
            p.side or "-",
            rom,
            f"{p.repetitions_done}/{p.repetitions_planned}",
            "-" if p.support_pct is None else f"{p.support_pct:.0f} %",
        ]
        if engineer:
            row += [
                "-" if p.g_h_nm is None else f"{p.g_h_nm:.2f}",
                "-" if p.j_h_kgm2 is None else f"{p.j_h_kgm2:.4f}",
            ]
        row += [
            "-" if p.yield_events is None else str(p.yield_events),
            "-" if p.pain is None else str(p.pain),
            p.therapist or "-",
        ]
        table.add_row(*row)
    console.print(table)
    console.print(f"store: {store.root}")
    if args.plot is not None:
        console.print(f"plot written: {args.plot}")
    return 0


__all__ = [
    "PATIENT_ID_RE",
    "PatientEstimate",
    "PatientStore",
    "SessionProgress",
    "plot_progress",
    "progress_from_summary",
    "reader_data_dir",
    "add_arguments",
    "default_patient_root",
    "plot_history",
    "run",
    "validate_patient_id",
]
