"""The clinician's language, in one place: anatomical angles and plain sentences.

Shared by the dashboard's clinician view and the report's clinical part (neither imports the
other; both import this, which imports only the bottom package and :mod:`hil.i18n`).

**Angles** are elbow flexion in the anatomical convention of goniometry: 0 deg = full extension,
flexion positive. The robot's joint angle ``theta`` has its 0 at the forearm horizontal; the
per-robot offset ``robot.anatomical_zero_rad`` is the joint angle at full extension, so
flexion = ``theta - anatomical_zero_rad`` (the snapshot's ``clinical.anatomical_zero_rad``).

**Reasons**: the service words its transitions and refusals for the engineer (rad, Nm, CiA 402
words). :func:`plain_reason` turns each of them into one plain sentence in degrees: every
template of :class:`hil.core.safety_reasons.Reason` has its sentence in :data:`PLAIN_REASONS`
(tests/test_clinical.py checks that none is missing), the service's other refusals are matched
by :data:`PLAIN_PATTERNS`, and anything else that carries an engineering word is replaced by a
sentence that sends the reader to the engineer view. :data:`ENGINEERING_WORDS` is the list of
words that never reach a clinician.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from typing import Any

from hil.core.safety_reasons import Reason
from hil.i18n import _

DEFAULT_ANATOMICAL_ZERO_RAD = -math.pi / 2
"""``robot.anatomical_zero_rad``'s default: the upper arm hanging vertically, full extension is
the forearm pointing down. Used only when the snapshot does not say (an older service)."""

#: Words (regular expressions, matched case-sensitively on word boundaries where it matters) that
#: belong to the engineer view only: units, CiA 402 and CAN words.
ENGINEERING_WORDS: tuple[str, ...] = (
    r"\brad\b",
    r"\brad/s\b",
    r"\bNm\b",
    r"kg ?m(²|2|\^2)",
    r"\bTPDO\b",
    r"\bRPDO\b",
    r"\bSYNCs?\b",
    r"\bNMT\b",
    r"\bstatusword\b",
    r"\bOPERATION ENABLED\b",
    r"\bEMCY\b",
    r"\bCiA\b",
    r"\bCAN\b",
    r"\b0x[0-9A-Fa-f]{2,}\b",
)
_ENGINEERING_RE = re.compile("|".join(ENGINEERING_WORDS))


def has_engineering_words(text: str) -> list[str]:
    """The engineering words in ``text`` (empty: a clinician may read it)."""
    return [m.group(0) for m in _ENGINEERING_RE.finditer(text)]


# ------------------------------------------------------------------------------------------------
# angles
# ------------------------------------------------------------------------------------------------


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def anatomical_zero_rad(snapshot: Mapping[str, Any] | None) -> float:
    """The robot's joint angle at full extension: the snapshot's ``clinical.anatomical_zero_rad``,
    else :data:`DEFAULT_ANATOMICAL_ZERO_RAD`."""
    clinical = (snapshot or {}).get("clinical")
    if isinstance(clinical, Mapping):
        v = _num(clinical.get("anatomical_zero_rad"))
        if v is not None:
            return v
    return DEFAULT_ANATOMICAL_ZERO_RAD


def flexion_deg(theta_rad: Any, zero_rad: float) -> float | None:
    """Elbow flexion (deg, 0 = full extension) of the joint angle ``theta_rad``; None if unknown."""
    v = _num(theta_rad)
    return None if v is None else math.degrees(v - zero_rad)


def theta_rad_of(flexion: float, zero_rad: float) -> float:
    """The joint angle (rad) of an elbow flexion in degrees."""
    return math.radians(flexion) + zero_rad


def fmt_flexion(theta_rad: Any, zero_rad: float, missing: str = "--") -> str:
    """``"95°"``: a joint angle as elbow flexion, whole degrees (a negative value is
    hyperextension and keeps its sign)."""
    f = flexion_deg(theta_rad, zero_rad)
    return missing if f is None else f"{f:.0f}°"


def fmt_span(span_rad: Any, missing: str = "--", spec: str = ".0f") -> str:
    """``"40°"``: an angle difference (no offset) in degrees (whole unless ``spec`` says)."""
    v = _num(span_rad)
    return missing if v is None else f"{math.degrees(v):{spec}}°"


# ------------------------------------------------------------------------------------------------
# reasons
# ------------------------------------------------------------------------------------------------

_FIELD_RE = re.compile(r"\{(\w+)(?::[^}]*)?\}")
_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?|[-+]?inf|nan"


def _template_regex(template: str) -> re.Pattern[str]:
    """A regular expression that matches ``template`` formatted with any values."""
    out = []
    pos = 0
    seen: set[str] = set()
    for m in _FIELD_RE.finditer(template):
        out.append(re.escape(template[pos : m.start()]))
        name = m.group(1)
        numeric = ":" in m.group(0)
        group = _NUMBER if numeric else ".*?"
        out.append(f"(?P<{name}>{group})" if name not in seen else f"(?P={name})")
        seen.add(name)
        pos = m.end()
    out.append(re.escape(template[pos:]))
    return re.compile("^" + "".join(out) + "$", re.DOTALL)


class _Values:
    """The numbers of one matched reason, shown in the clinician's units."""

    def __init__(self, groups: Mapping[str, str | None], zero_rad: float) -> None:
        self.g = groups
        self.zero = zero_rad

    def _f(self, key: str) -> float | None:
        return _num(self.g.get(key))

    def angle(self, key: str = "value") -> str:
        return fmt_flexion(self._f(key), self.zero, "?")

    def span(self, key: str = "value") -> str:
        return fmt_span(self._f(key), "?")

    def speed(self, key: str = "value") -> str:
        v = self._f(key)
        return "?" if v is None else f"{math.degrees(abs(v)):.0f}°/s"

    def seconds(self, key: str = "value") -> str:
        v = self._f(key)
        return "?" if v is None else f"{v:.1f} s"

    def count(self, key: str = "value") -> str:
        v = self._f(key)
        return "?" if v is None else f"{v:.0f}"

    def state(self) -> str:
        return plain_state(str(self.g.get("state") or ""))


def plain_state(state: str) -> str:
    """A safety state's name in plain words (``fault`` -> "a fault")."""
    return {
        "idle": _("drive off"),
        "enabling": _("switching on"),
        "holding": _("holding"),
        "exercising": _("exercising"),
        "stopping": _("stopping"),
        "fault": _("a fault"),
        "estop": _("the emergency stop"),
    }.get(state.strip().lower(), state)


def _chk(sentence: str) -> str:
    """``sentence`` and that the engineer must check the robot."""
    return sentence + " " + _("The engineer must check the robot (engineer view [v]).")


#: The plain sentence of every supervisor reason (``Reason`` name -> its sentence from the values).
PLAIN_REASONS: dict[str, Callable[[_Values], str]] = {
    "START": lambda v: _("The service has started."),
    "START_REQUESTED": lambda v: _("Exercise start requested."),
    "ENABLED": lambda v: _("The robot is on and holds the arm at {angle} flexion.").format(angle=v.angle()),
    "EXERCISE_STARTED": lambda v: _("The exercise has started."),
    "PAUSED": lambda v: _("The exercise is paused."),
    "EXERCISE_DONE": lambda v: _("The exercise is finished ({n} repetitions).").format(n=v.count()),
    "EXERCISE_STOPPED": lambda v: _("The exercise was stopped."),
    "STOP_REQUESTED": lambda v: _("Stop requested."),
    "STOP_TIMEOUT": lambda v: _("Lowering the arm took too long; the robot let go where the arm is."),
    "SHUTDOWN": lambda v: _("The service is shutting down."),
    "STOPPED": lambda v: _("The robot is switched off."),
    "FAULT_ACK": lambda v: _("The fault was acknowledged."),
    "ESTOP_SOCKET": lambda v: _("Emergency stop pressed on the dashboard."),
    "ESTOP_SIGNAL": lambda v: _("Emergency stop."),
    "TPDO_TIMEOUT": lambda v: _chk(_("The robot stopped: it lost contact with the motor.")),
    "OVERRUN_STREAK": lambda v: _chk(_("The robot stopped: its computer fell behind.")),
    "NON_FINITE_STATE": lambda v: _("The robot stopped: the angle sensor gave no valid reading."),
    "NON_FINITE_COMMAND": lambda v: _chk(_("The robot stopped: an internal calculation failed.")),
    "ESTIMATOR_DIVERGED": lambda v: _(
        "The arm weight estimate became unreliable; the gravity support was switched off."
    ),
    "DRIVE_FAULT": lambda v: _chk(_("The robot stopped: the motor reported a fault.")),
    "DRIVE_EMCY": lambda v: _chk(_("The motor reported a problem.")),
    "DRIVE_LOST_ENABLE": lambda v: _chk(_("The robot stopped: the motor switched off unexpectedly.")),
    "BUS_ERROR": lambda v: _chk(_("The robot stopped: the connection to the motor is disturbed.")),
    "ROM_EXCEEDED": lambda v: _(
        "The robot stopped: the arm reached {angle} flexion, beyond the allowed range (limit {limit})."
    ).format(angle=v.angle(), limit=v.angle("limit")),
    "VELOCITY_EXCEEDED": lambda v: _(
        "The robot stopped: the arm moved too fast ({speed}, limit {limit})."
    ).format(speed=v.speed(), limit=v.speed("limit")),
    "CURRENT_EXCEEDED": lambda v: _("The robot stopped: the motor had to push harder than allowed."),
    "TRACKING_ERROR": lambda v: _(
        "The robot stopped: the arm was {span} away from where it should be (limit {limit}); was the patient pushing against it?"
    ).format(span=v.span(), limit=v.span("limit")),
    "ENABLE_TIMEOUT": lambda v: _chk(_("The robot did not switch on.")),
    "DISABLE_TIMEOUT": lambda v: _chk(_("The robot did not switch off in time.")),
    "FAULT_ACK_HOLD": lambda v: _("Fault acknowledged; the robot holds the arm at {angle} flexion.").format(
        angle=v.angle()
    ),
    "RESUMED": lambda v: _("The robot is on again and holds the arm at {angle} flexion.").format(
        angle=v.angle()
    ),
    "FAULT_ACK_NO_HOLD": lambda v: _(
        "Fault acknowledged, but the robot cannot hold the arm and has no brake: SUPPORT THE ARM."
    ),
    "FAULT_ACK_BRAKE": lambda v: _("Fault acknowledged; the motor is off and the brake holds the arm."),
    "RECOVERING": lambda v: _("Fault acknowledged; the robot is being switched on again."),
    "RECOVERY_FAILED": lambda v: _chk(_("The robot could not be switched on again.")),
    "RESUME_TIMEOUT": lambda v: _chk(_("The robot still holds the arm in its emergency hold.")),
    "TICK_EXCEPTION": lambda v: _chk(
        _("The robot stopped and holds the arm: its control software had an error.")
    ),
    "DRIVE_REQUEST_FAILED": lambda v: _chk(
        _("The robot stopped and holds the arm: the motor controller did not carry out a command.")
    ),
    "STALE_FEEDBACK": lambda v: _chk(_("The robot stopped: the angle sensor stopped reporting.")),
    "FEEDBACK_LATE": lambda v: _chk(_("The robot stopped: the angle sensor reported late.")),
    "FEEDBACK_LATE_SUSTAINED": lambda v: _chk(_("The robot stopped: the angle sensor kept reporting late.")),
    "OSCILLATION": lambda v: _("The robot stopped: the motor started to shake."),
    "SATURATED": lambda v: _(
        "The robot stopped: the motor pushed at its limit for too long; was the patient pushing against it?"
    ),
    "IMPLAUSIBLE_SIGN": lambda v: _chk(
        _("The robot failed its start-up check (it moves the wrong way) and holds the arm.")
    ),
    "IMPLAUSIBLE_SCALE": lambda v: _chk(
        _("The robot failed its start-up check (its strength does not match) and lowers the arm.")
    ),
    "IMPLAUSIBLE_MOTION": lambda v: _chk(
        _("The robot failed its start-up check (its angle readings disagree) and lowers the arm.")
    ),
    "IMPLAUSIBLE_FOLLOW": lambda v: _chk(
        _("The robot failed its start-up check: the arm did not follow the test move.")
    ),
    "IMPLAUSIBLE_GRAVITY": lambda v: _(
        "The start-up check cannot be done at {angle} flexion: lower the arm towards 90° before starting."
    ).format(angle=v.angle()),
    "IMPLAUSIBLE_SATURATED": lambda v: _chk(
        _("The robot failed its start-up check (it needs more strength than planned) and lowers the arm.")
    ),
    "PLAUSIBLE": lambda v: _("The robot passed its start-up check."),
    # the patient in the loop (the exercise contract): the robot met a spasm or an obstacle
    "PRESENCE_LOST": lambda v: _(
        "The dashboard was out of contact for {seconds}: the exercise stopped and the robot holds the arm."
    ).format(seconds=v.seconds()),
    "REFUSED_NO_PRESENCE": lambda v: _("Refused: open the dashboard first; no one is watching the exercise."),
    "INTERACTION_YIELD": lambda v: _(
        "The patient pushed harder than the set limit: the robot yielded and holds the arm softly."
    ),
    "IMPLAUSIBLE_HISTORY": lambda v: _(
        "The arm weighs differently from this patient's last sessions: is it the right patient? "
        "The robot lowers the arm to rest; end the session and start it with the right patient."
    ),
    "REFUSED_NOT_REFERENCED": lambda v: _chk(_("Refused: the robot does not know its arm position yet.")),
    "REFUSED_STO": lambda v: _(
        "Refused: the emergency stop button is pressed. Release it, then start again."
    ),
    "REFUSED_STO_NO_BRAKE": lambda v: _chk(
        _("Refused: on this robot the emergency stop button would drop the arm (no brake).")
    ),
    "REFUSED_BRAKE_TEST": lambda v: _chk(
        _(
            "Refused: the arm brake failed its safety test: it let the arm move {moved} "
            "(allowed: {allowed}). The brake must be repaired before the robot may move the arm."
        ).format(moved=fmt_span(v._f("value"), "?", ".2f"), allowed=fmt_span(v._f("limit"), "?", ".2f"))
    ),
    "REFUSED_BRAKE_UNTESTED": lambda v: _chk(_("Refused: the arm brake could not be tested at start-up.")),
    "REFUSED_NOT_VERIFIED": lambda v: _chk(_("Refused: the robot restarted and is not checked yet.")),
    "REFUSED_IMPLAUSIBLE": lambda v: _chk(_("Refused: the robot failed its start-up check.")),
    "REFUSED_REVERSED": lambda v: _chk(_("Refused: the robot moves the wrong way; support the arm.")),
    "REFUSED_LATCHED": lambda v: _("Refused: acknowledge {state} first ([a]).").format(state=v.state()),
    "REFUSED_STATE": lambda v: _("Refused while {state}.").format(state=v.state()),
    "REFUSED_NOT_LATCHED": lambda v: _("Nothing to acknowledge."),
    "REFUSED_OUT_OF_ROM": lambda v: _(
        "Refused: the arm is at {angle} flexion, outside the allowed range."
    ).format(angle=v.angle()),
    "REFUSED_ROM": lambda v: _(
        "Refused: the exercise range {lo} to {hi} flexion leaves the allowed range."
    ).format(lo=v.angle(), hi=v.angle("limit")),
    "REFUSED_DRIVE_FAULT": lambda v: _chk(_("Refused: the motor still reports a fault.")),
    "REFUSED_NO_DRIVE": lambda v: _("Refused: no contact with the robot yet."),
    "REFUSED_MOVING": lambda v: _("Refused: the arm is moving ({speed}); let it come to rest first.").format(
        speed=v.speed()
    ),
}

_REASON_PATTERNS: list[tuple[re.Pattern[str], str]] = [(_template_regex(r.value), r.name) for r in Reason]

#: The service's refusals that are not supervisor reasons: pattern -> sentence from the groups.
PLAIN_PATTERNS: list[tuple[re.Pattern[str], Callable[[_Values], str]]] = [
    (
        re.compile(
            rf"^refused: exercise range \[(?P<value>{_NUMBER}), (?P<limit>{_NUMBER})\] rad leaves the range "
            rf"of motion \[(?P<lo>{_NUMBER}), (?P<hi>{_NUMBER})\] rad$"
        ),
        lambda v: _(
            "Refused: the exercise range {a} to {b} flexion leaves the allowed range {lo} to {hi}."
        ).format(a=v.angle(), b=v.angle("limit"), lo=v.angle("lo"), hi=v.angle("hi")),
    ),
    (
        re.compile(r"^refused: cannot change the exercise while it runs; stop it first$"),
        lambda v: _("Refused: stop the exercise ([t]) before changing it."),
    ),
    (
        re.compile(r"^refused: the exercise is still stopping$"),
        lambda v: _("Refused: the exercise is still stopping; wait a moment."),
    ),
    (
        re.compile(r"^refused: no session is active.*$"),
        lambda v: _("Refused: no session is open; start one first ([n])."),
    ),
    (
        re.compile(r"^refused: session for (?P<pid>\S+) is active; end it first$"),
        lambda v: _("Refused: a session for {pid} is open; end it first ([m]).").format(pid=v.g.get("pid")),
    ),
    (
        re.compile(r"^refused: stop the exercise before starting a session$"),
        lambda v: _("Refused: stop the exercise before starting a session."),
    ),
    (re.compile(r"^already exercising$"), lambda v: _("The exercise is already running.")),
    (re.compile(r"^exercise stopping$"), lambda v: _("The exercise is stopping.")),
    (re.compile(r"^e-stop$"), lambda v: _("Emergency stop.")),
    (
        re.compile(r"^refused: pain .*$"),
        lambda v: _("Refused: pain is a whole number from 0 (none) to 10 (worst)."),
    ),
    (
        re.compile(r"^(?:refused: )?(?:add_note\.)?text: .*characters.*$"),
        lambda v: _("Refused: a note has 1 to 1000 characters."),
    ),
    (
        re.compile(r"^(?:start_session\.)?patient_id: .*$"),
        lambda v: _("Refused: not a valid pseudonymous patient ID (letters, digits, at least one digit)."),
    ),
    (
        re.compile(r"^set_exercise\.kind: .*$"),
        lambda v: _(
            "Refused: the service does not offer this kind of exercise (it may be an older version)."
        ),
    ),
]

#: The sentence for any other engineering text.
TECHNICAL = "A technical message from the robot; the engineer view ([v]) shows it."


def plain_reason(text: Any, zero_rad: float = DEFAULT_ANATOMICAL_ZERO_RAD) -> str:
    """The service's reason ``text`` (a transition's, a refusal's, the state's) as one plain
    sentence in degrees of flexion; an unknown text without engineering words is shown as it is,
    one with them becomes :data:`TECHNICAL`."""
    s = str(text or "").strip()
    if not s:
        return ""
    for pattern, name in _REASON_PATTERNS:
        m = pattern.match(s)
        if m:
            return PLAIN_REASONS[name](_Values(m.groupdict(), zero_rad))
    for pattern, make in PLAIN_PATTERNS:
        m = pattern.match(s)
        if m:
            return make(_Values(m.groupdict(), zero_rad))
    if has_engineering_words(s):
        return _(TECHNICAL)
    return s


# ------------------------------------------------------------------------------------------------
# exercises and interaction
# ------------------------------------------------------------------------------------------------

#: The exercise kinds a clinician chooses (the service's ``kind``) and their plain names.
EXERCISE_KINDS: dict[str, str] = {
    "passive": "passive (the robot moves the arm)",
    "active": "active (the patient moves, the robot carries the arm's weight)",
    "assisted": "assisted (the robot helps as much as needed)",
    "resistive": "resistive (the patient works against resistance)",
}

#: Older or engineering names of the kinds.
KIND_ALIASES: dict[str, str] = {"passive_rom": "passive"}


def kind_name(kind: Any) -> str:
    """The plain, short name of an exercise kind (``passive_rom`` -> passive)."""
    k = KIND_ALIASES.get(str(kind or ""), str(kind or ""))
    short = {
        "passive": _("passive"),
        "active": _("active"),
        "assisted": _("assisted"),
        "resistive": _("resistive"),
        "identification": _("arm measurement"),
    }
    return short.get(k, k or "--")


def event_sentence(event: Mapping[str, Any] | None, zero_rad: float) -> str:
    """A spasm or obstacle event (the snapshot's ``interaction.last_event``, the session file's
    ``interaction`` event) in one plain sentence with its angle in flexion."""
    if not isinstance(event, Mapping):
        return ""
    kind = str(event.get("kind") or "")
    angle = fmt_flexion(event.get("angle_rad"), zero_rad, "?")
    if kind == "spasm":
        return _("Spasm at {angle} flexion: the robot yielded and holds the arm softly.").format(angle=angle)
    if kind == "obstacle":
        return _("Obstacle at {angle} flexion: the robot yielded and holds the arm softly.").format(
            angle=angle
        )
    return _("The robot yielded at {angle} flexion.").format(angle=angle)


ESTIMATE_PHASES: dict[str, str] = {
    "passive identification": "measuring the arm (patient relaxed)",
    "learning (patient passive)": "learning the arm's weight (patient relaxed)",
    "held (patient active)": "arm weight kept while the patient works",
}


def estimate_phase(phase: Any) -> str:
    """The estimate's phase (``interaction.estimate_phase``) in plain words."""
    text = ESTIMATE_PHASES.get(str(phase or ""))
    return _(text) if text else ""


__all__ = [
    "DEFAULT_ANATOMICAL_ZERO_RAD",
    "ENGINEERING_WORDS",
    "ESTIMATE_PHASES",
    "EXERCISE_KINDS",
    "KIND_ALIASES",
    "PLAIN_PATTERNS",
    "PLAIN_REASONS",
    "TECHNICAL",
    "anatomical_zero_rad",
    "estimate_phase",
    "event_sentence",
    "flexion_deg",
    "fmt_flexion",
    "fmt_span",
    "has_engineering_words",
    "kind_name",
    "plain_reason",
    "plain_state",
    "theta_rad_of",
]
