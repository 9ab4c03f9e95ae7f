"""The clinician's dashboard: a textual App that renders the service's snapshots and sends commands.

It only observes and asks, so that a dashboard can never move the arm by itself: every command goes to the service over the control socket
and the service validates it; the dashboard never talks to the drive. All socket I/O happens in the
:class:`~hil.dashboard.client.ServiceLink` thread, so a dead or hung service never blocks the UI and
a dead or hung dashboard never affects the loop.

Two views of the same data (``v`` switches):

- the **clinician view** (the default): plain language and clinical units (:mod:`hil.clinical`)
  -- every angle is elbow flexion (0 deg = full extension) from the robot's
  ``clinical.anatomical_zero_rad``, every reason and refusal one plain sentence, no rad, Nm, kg m2
  or CiA 402 word; the top line has the session clock, the therapist, the arm and the last pain
  rating; the exercise with its kind, the gravity support with the confidence of the arm's
  estimate, and the therapist's figures of the ``interaction`` mapping when the service sends it;
- the **engineer view**: every estimator with its spread, the interaction in SI, loop timing,
  bus and drive state, and the service's own words in the messages.

Every clinician text goes through the message catalogue (:mod:`hil.i18n`: English, German).

Layout (fits 80x24; larger terminals give the plot more room)::

    LINK OK  patient P0042 (left arm)  session 3:00  therapist AW  pain 2/10
    STATE  EXERCISING  moving the arm ...  why: <a plain sentence, two lines at most>
    +------------------------------+  clinician: EXERCISE / GRAVITY SUPPORT / PATIENT
    | flexion (braille) vs target  |  engineer:  EXERCISE + INTERACTION / ESTIMATES / LOOP / BUS
    +------------------------------+
    the newest messages (every one is kept: [h] shows the whole history)
    key bindings (always visible)

Keys: F1 E-STOP everywhere (a key no text field can take: it works inside every dialog, with
anything typed in it), and SPACE too on the main screen (never inside a text field); s start/resume,
p pause, t stop (stops the exercise and holds the arm; with no exercise running it lowers the arm
to rest and switches the drive off, after a confirmation), e exercise (its kind by number 1-4:
passive, active, assisted, resistive; then its set-up in degrees of flexion, with the robot's
allowed range and the fastest repetition shown and enforced), g gravity support (%), a
acknowledge a fault, n new session (patient ID, arm, therapist; the patient's last exercise is
proposed), m end session (asks first while an exercise runs; the service then writes the report),
o note, r pain (0-10), w the newest report (its path; opened with xdg-open on a desktop), v
clinician/engineer view, h message history, q quit (the service keeps running).
"""

from __future__ import annotations

import collections
import logging
import math
import re
import textwrap
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen, Screen
from textual.widgets import Input, Label, RichLog, Static

from hil.clinical import (
    EXERCISE_KINDS,
    KIND_ALIASES,
    anatomical_zero_rad,
    fmt_flexion,
    kind_name,
    plain_reason,
    theta_rad_of,
)
from hil.dashboard.client import (
    PRESENCE_PERIOD_S,
    CommandOutcome,
    LinkChange,
    LinkPhase,
    ServiceEvent,
    ServiceLink,
)
from hil.dashboard.widgets import (
    AnglePlot,
    KeyBar,
    RomTracker,
    format_bus,
    format_estimates,
    format_exercise,
    format_exercise_clinical,
    format_feedback,
    format_interaction_clinical,
    format_interaction_engineer,
    format_loop,
    format_session,
    format_state_clinical,
    format_support_clinical,
    format_top_clinical,
    local_time_text,
    num,
)
from hil.i18n import N_, _, pgettext

log = logging.getLogger(__name__)

#: The e-stop key (textual key name): a function key, which no text field ever takes, bound with
#: priority on the App, so it works on every screen and inside every dialog.
ESTOP_KEY = "f1"
#: SPACE is an e-stop too, on the main screen only (it is typed as a space in a text field).
ESTOP_KEY_MAIN = "space"

#: Hint shown when the service cannot be reached.
SERVICE_HINT = "is rehab-hil.service running?"

#: Key bindings shown on the main screen: (key as shown, label). The e-stop comes first.
#: The view key's label: the view it switches to.
VIEW_NAMES = ("clinician view", "engineer view")

KEYS_SHOWN: tuple[tuple[str, str], ...] = (
    ("F1/SPACE", "E-STOP"),
    ("s", "start"),
    ("p", "pause"),
    ("t", "stop"),
    ("e", "exercise"),
    ("g", "support"),
    ("a", "ack fault"),
    ("n", "new session"),
    ("m", "end session"),
    ("o", "note"),
    ("r", "pain"),
    ("w", "report"),
    ("v", "engineer view"),
    ("h", "history"),
    ("q", "quit"),
)

#: Commands a key sends (key -> protocol command), for the tests and the docs.
KEY_COMMANDS: dict[str, str] = {
    "f1": "estop",
    "space": "estop",
    "s": "start_exercise",
    "p": "pause_exercise",
    "t": "stop_exercise",
    "a": "ack_fault",
    "m": "end_session",
    "e": "set_exercise",
    "g": "set_support",
    "n": "start_session",
    "o": "add_note",
    "r": "report_pain",
}

#: Dialog hint line: the e-stop key, always.
ESTOP_HINT = "F1 = E-STOP (always)"

#: Support level range the dialog accepts, % (the service accepts the fraction 0..1).
SUPPORT_PCT_RANGE = (0.0, 100.0)

#: Text for a value not known.
MISSING_TEXT = "--"

#: The exercise dialog keeps the planned peak speed at most this share of the robot's velocity
#: limit (``limits.max_velocity_rad_s``: above it the robot faults): the arm lags and overshoots
#: its reference a little, and a patient may add speed of their own.
SPEED_MARGIN = 0.6

#: The contract's ranges of the exercise-kind parameters (SI) and how the dialog shows them: a
#: clinician sets a resistance in % of the strongest the robot offers, never in Nm/rad.
RESIST_DAMPING_MAX = 20.0  # resist_damping_nms_per_rad
RESIST_STIFFNESS_MAX = 50.0  # resist_stiffness_nm_per_rad
INTERACTION_LIMIT_RANGE_NM = (0.5, 15.0)  # interaction_limit_nm

#: The kinds offered by key: 1..4.
KIND_KEYS: tuple[str, ...] = ("passive", "active", "assisted", "resistive")


def open_document(path: Path) -> bool:
    """Open ``path`` with the desktop's viewer (``xdg-open``), which also prints it; False
    without a desktop (no ``DISPLAY``/``WAYLAND_DISPLAY``) or without ``xdg-open``."""
    import os  # noqa: PLC0415
    import shutil  # noqa: PLC0415
    import subprocess  # noqa: PLC0415

    opener = shutil.which("xdg-open")
    if opener is None or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        subprocess.Popen(  # the viewer is the clinician's: it may outlive the dashboard
            [opener, str(path)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except OSError:
        return False
    return True


def arm_weight_nm(snapshot: Mapping[str, Any]) -> float | None:
    """The arm's gravity torque the support uses (the feed-forward estimator's), if usable: the
    reference of the yield threshold a clinician sets in % of the arm's own weight."""
    estimates = snapshot.get("estimates")
    name = snapshot.get("ff_estimator")
    est = estimates.get(name) if isinstance(estimates, Mapping) and isinstance(name, str) else None
    if not isinstance(est, Mapping) or est.get("diverged"):
        return None
    g = num(est.get("g_h_nm"))
    return g if g is not None and g > 0.2 else None


def exercise_limits(snapshot: Mapping[str, Any]) -> tuple[float | None, float | None, float | None]:
    """``(lowest, highest flexion in degrees, fastest joint speed rad/s)`` the robot allows (the
    snapshot's ``limits``); None where the snapshot does not say."""
    limits = snapshot.get("limits")
    limits = limits if isinstance(limits, Mapping) else {}
    zero = anatomical_zero_rad(snapshot)
    lo, hi = num(limits.get("rom_min_rad")), num(limits.get("rom_max_rad"))
    vmax = num(limits.get("max_velocity_rad_s"))
    return (
        None if lo is None else math.degrees(lo - zero),
        None if hi is None else math.degrees(hi - zero),
        vmax,
    )


def fastest_period_s(from_deg: float, to_deg: float, vmax_rad_s: float | None) -> float:
    """The shortest time per repetition for a range: the sinusoid's peak speed
    ``pi (to - from) / period`` kept at :data:`SPEED_MARGIN` of the velocity limit (and the
    protocol's 0.5 s)."""
    if vmax_rad_s is None or vmax_rad_s <= 0:
        return 0.5
    span_rad = math.radians(abs(to_deg - from_deg))
    return max(0.5, math.pi * span_rad / (SPEED_MARGIN * vmax_rad_s))


def check_exercise_plan(values: Mapping[str, Any], snapshot: Mapping[str, Any]) -> str:
    """Refuse, in plain words, a plan the robot would refuse or fault on: a range outside the
    allowed flexion, reversed, or too fast for the robot's speed limit. '' if acceptable."""
    a, b = values.get("from_deg"), values.get("to_deg")
    if a is None or b is None:
        return _("enter both ends of the range")
    if not a < b:
        return _("the range must go from less to more flexion (got {a}° to {b}°)").format(
            a=f"{a:g}", b=f"{b:g}"
        )
    lo, hi, vmax = exercise_limits(snapshot)
    if lo is not None and hi is not None and (a < lo - 0.5 or b > hi + 0.5):
        return _("{a}° to {b}° leaves the allowed range {lo}° to {hi}° of flexion").format(
            a=f"{a:g}", b=f"{b:g}", lo=f"{lo:.0f}", hi=f"{hi:.0f}"
        )
    period = values.get("period_s")
    fastest = fastest_period_s(a, b, vmax)
    if period is not None and period < fastest - 1e-9:
        return _("{p} s per repetition is too fast for this range: at least {f} s").format(
            p=f"{period:g}", f=f"{math.ceil(fastest * 10) / 10:g}"
        )
    return ""


class ChoiceDialog(ModalScreen[str | None]):
    """Choose one of a few options by its number key; Esc cancels; F1 is the e-stop."""

    DEFAULT_CSS = """
    ChoiceDialog { align: center middle; }
    ChoiceDialog > Vertical { width: 74; max-width: 100%; height: auto; border: heavy $accent; padding: 0 1;
                              background: $panel; }
    """

    BINDINGS = [Binding("escape", "cancel", "cancel")]

    def __init__(self, title: str, options: list[tuple[str, str]], current: str = "") -> None:
        super().__init__()
        self.dialog_title = title
        self.options = options
        self.current = current

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label(Text(self.dialog_title, style="bold"))
            for i, (key, label) in enumerate(self.options, start=1):
                mark = " *" if key == self.current else ""
                yield Label(Text.assemble((f"[{i}] ", "bold"), label + mark))
            yield Label(
                Text.assemble(
                    ("1-" + str(len(self.options)), "bold"),
                    " = " + _("choose") + "   ",
                    ("Esc", "bold"),
                    " = " + _("cancel") + "   ",
                    (ESTOP_HINT, "bold reverse"),
                )
            )

    def on_key(self, event: Any) -> None:
        key = getattr(event, "key", "")
        if key.isdigit() and 1 <= int(key) <= len(self.options):
            event.stop()
            self.dismiss(self.options[int(key) - 1][0])

    def action_cancel(self) -> None:
        self.dismiss(None)


def _section_of(snapshot: Mapping[str, Any] | None, name: str) -> Mapping[str, Any] | None:
    """``snapshot[name]`` when it is a mapping (an older service may not send it)."""
    value = (snapshot or {}).get(name)
    return value if isinstance(value, Mapping) else None


class FormField(NamedTuple):
    """One line of a :class:`FormDialog`: what is asked, how it is parsed, and its range."""

    key: str
    label: str
    initial: str
    kind: str  # "float", "int" or "str"
    lo: float | None = None
    hi: float | None = None
    unit: str = ""


#: What the new-session dialog accepts for the arm (English and German words) -> the service's side.
SIDE_WORDS: dict[str, str] = {
    "left": "left",
    "l": "left",
    "links": "left",
    "right": "right",
    "r": "right",
    "rechts": "right",
}


def current_kind(exercise: Mapping[str, Any]) -> str:
    """The snapshot's exercise kind with the alias resolved (``passive_rom`` -> passive)."""
    kind = str(exercise.get("kind") or "")
    return KIND_ALIASES.get(kind, kind)


class FormDialog(ModalScreen[dict | None]):
    """A small modal form: one line per field, Enter sends, Esc cancels, F1 is the e-stop.

    The dialog parses text to numbers (blank = leave unchanged) and checks the ranges it knows
    in the clinician's units (``lo``/``hi``); the service validates everything again and refuses
    with a reason shown in the message line.

    Args:
        title: Dialog title.
        fields: ``(key, label, initial text, kind)`` or ``(key, label, initial, kind, lo, hi, unit)``
            with kind ``"float"``, ``"int"`` or ``"str"``.
        check: Called with the parsed values; returns an error text or "" (e.g. from < to).
    """

    DEFAULT_CSS = """
    FormDialog { align: center middle; }
    FormDialog > Vertical { width: 70; max-width: 100%; height: auto; border: heavy $accent; padding: 0 1;
                            background: $panel; }
    FormDialog .row { height: 1; }
    FormDialog .row Label { width: 38; }
    FormDialog Input, FormDialog Input:focus { border: none; height: 1; width: 1fr; padding: 0 1; }
    FormDialog #dialog-error, FormDialog #dialog-title { height: auto; }
    """

    BINDINGS = [Binding("escape", "cancel", "cancel")]

    def __init__(
        self,
        title: str,
        fields: list[tuple],
        check: Callable[[dict], str] | None = None,
        *,
        require_input: bool = True,
    ) -> None:
        super().__init__()
        self.require_input = require_input
        self.dialog_title = title
        # (key, label, initial, kind) gets no range: (..., lo=None, hi=None, unit="")
        self.fields = [FormField(*f) for f in fields]
        self.check = check

    def compose(self) -> ComposeResult:
        with Vertical():
            # a Static wraps: the exercise dialog's title carries the allowed range and speed
            yield Static(Text(self.dialog_title, style="bold"), id="dialog-title")
            for field in self.fields:
                with Horizontal(classes="row"):
                    yield Label(Text(field.label))
                    yield Input(value=field.initial, id=f"field-{field.key}")
            yield Static("", id="dialog-error")
            yield Label(
                Text.assemble(
                    ("Enter", "bold"),
                    " = " + _("send") + "   ",
                    ("Esc", "bold"),
                    " = " + _("cancel") + "   ",
                    (ESTOP_HINT, "bold reverse"),
                )
            )

    def on_mount(self) -> None:
        self.query(Input).first().focus()

    def action_cancel(self) -> None:
        self.dismiss(None)

    def _error(self, text: str) -> None:
        self.query_one("#dialog-error", Static).update(Text(f"ERROR: {text}", style="bold"))

    def on_input_submitted(self, event: Input.Submitted) -> None:
        event.stop()
        values: dict[str, Any] = {}
        for key, label, _initial, kind, lo, hi, unit in self.fields:
            text = self.query_one(f"#field-{key}", Input).value.strip()
            if not text:
                continue
            name = label.split("[")[0].strip()
            try:
                if kind == "int":
                    v: Any = int(text)
                elif kind == "float":
                    v = float(text)
                    if not math.isfinite(v):
                        raise ValueError(text)
                else:
                    v = text
            except ValueError:
                what = _("a whole number") if kind == "int" else _("a number")
                self._error(_("{name} must be {what}, got {text!r}").format(name=name, what=what, text=text))
                return
            if kind != "str" and lo is not None and hi is not None and not lo <= v <= hi:
                self._error(
                    _("{name} {value} refused (allowed: {lo}-{hi})").format(
                        name=name, value=f"{text}{unit}", lo=f"{lo:g}", hi=f"{hi:g}{unit}"
                    )
                )
                return
            values[key] = v
        if not values and self.require_input:
            self._error(_("nothing entered"))
            return
        problem = self.check(values) if self.check else ""
        if problem:
            self._error(problem)
            return
        self.dismiss(values)


class ConfirmDialog(ModalScreen[bool]):
    """Asks before an action that lowers the arm, switches the drive off or ends a session:
    ``y`` does it, ``n`` or Esc does not; F1 is the e-stop here too."""

    DEFAULT_CSS = """
    ConfirmDialog { align: center middle; }
    ConfirmDialog > Vertical { width: 64; max-width: 100%; height: auto; border: heavy $warning; padding: 0 1;
                               background: $panel; }
    """

    BINDINGS = [
        Binding("y", "answer(True)", "yes"),
        Binding("n", "answer(False)", "no"),
        Binding("escape", "answer(False)", "no"),
    ]

    def __init__(self, question: str) -> None:
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(Text(self.question, style="bold"), id="question")
            yield Label(
                Text.assemble(
                    ("[y]", "bold"),
                    " " + _("yes") + "   ",
                    ("[n]", "bold"),
                    " " + _("no") + "   ",
                    (ESTOP_HINT, "bold reverse"),
                )
            )

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class HistoryScreen(Screen[None]):
    """Every message of this dashboard run (events, replies, refusals, report paths), newest at
    the bottom; ``h`` or Esc goes back, F1 is the e-stop."""

    BINDINGS = [Binding("escape", "app.pop_screen", "back"), Binding("h", "app.pop_screen", "back")]
    DEFAULT_CSS = """
    HistoryScreen #history-title, HistoryScreen #history-keys { height: 1; }
    HistoryScreen RichLog { height: 1fr; }
    """

    def __init__(self, lines: list[str]) -> None:
        super().__init__()
        self.lines = lines

    def compose(self) -> ComposeResult:
        yield Static(
            Text(_("MESSAGE HISTORY ({n} messages, oldest first)").format(n=len(self.lines)), style="bold"),
            id="history-title",
        )
        yield RichLog(id="history-log", wrap=True, markup=False, highlight=False)
        yield Static(
            Text.assemble(
                ("[F1]", "bold reverse"),
                " E-STOP  ",
                ("[h]/[Esc]", "bold"),
                " back  ",
                ("[↑↓ PgUp PgDn]", "bold"),
                " scroll",
            ),
            id="history-keys",
        )

    def on_mount(self) -> None:
        widget = self.query_one(RichLog)
        for line in self.lines:  # wrapped, a long report path included
            widget.write(Text(line))
        widget.focus()


class MainScreen(Screen[None]):
    """The dashboard's main screen: the panels and the key bindings (active only here, so no
    key of the main screen ever fires while a dialog is open)."""

    BINDINGS = [
        Binding(ESTOP_KEY_MAIN, "app.estop", "E-STOP"),
        Binding("s", "app.start", "start"),
        Binding("p", "app.pause", "pause"),
        Binding("t", "app.stop", "stop"),
        Binding("e", "app.exercise", "exercise"),
        Binding("g", "app.support", "support"),
        Binding("a", "app.ack", "ack fault"),
        Binding("n", "app.new_session", "new session"),
        Binding("m", "app.end_session", "end session"),
        Binding("o", "app.note", "note"),
        Binding("r", "app.pain", "pain"),
        Binding("w", "app.open_report", "report"),
        Binding("v", "app.toggle_view", "view"),
        Binding("h", "app.history", "history"),
        Binding("q", "app.quit_dashboard", "quit"),
    ]

    def __init__(self, window_s: float) -> None:
        super().__init__()
        self.window_s = window_s

    def compose(self) -> ComposeResult:
        yield Static("", id="top")
        yield Static("", id="state")
        with Horizontal(id="middle"):
            yield AnglePlot(id="plot", window_s=self.window_s)
            with Vertical(id="panels"):
                yield Static("", id="exercise")
                yield Static("", id="estimates")
                yield Static("", id="loop")
                yield Static("", id="bus")
        yield Static("", id="messages")
        yield KeyBar(id="keys")

    def on_mount(self) -> None:
        self.app.on_main_mounted()  # type: ignore[attr-defined]


class DashboardApp(App[int]):
    """The clinician's dashboard.

    Args:
        socket_path: The service's control socket.
        patient_id: Pseudonymous patient ID; if given and no session is open when the dashboard
            first connects, it starts a session for this patient (once).
        rate_hz: Snapshot subscription rate, Hz.
        window_s: Time span of the angle plot, s.
        link: An already constructed (not started) :class:`ServiceLink` to use instead of a new one.
        view: ``"clinician"`` (default) or ``"engineer"``.
    """

    TITLE = "rehab-hil dashboard"
    CSS = """
    MainScreen { layout: vertical; }
    #top { height: auto; max-height: 3; }
    #state { height: auto; max-height: 2; }
    #middle { height: 1fr; }
    #plot { width: 1fr; min-width: 30; }
    #panels { width: 46; }
    #panels Static { height: auto; margin-bottom: 1; }
    #panels #bus { margin-bottom: 0; }
    #messages { height: 3; }
    #keys { height: 3; }
    .stale { text-style: dim; }
    """

    BINDINGS = [
        Binding(ESTOP_KEY, "estop", "E-STOP", priority=True, key_display="F1"),
    ]

    def __init__(
        self,
        socket_path: str | Path,
        *,
        patient_id: str | None = None,
        rate_hz: float = 20.0,
        window_s: float = 10.0,
        link: ServiceLink | None = None,
        view: str = "clinician",
    ) -> None:
        super().__init__()
        self.socket_path = str(socket_path)
        self.patient_id = patient_id
        self.window_s = window_s
        self.view = view if view in ("clinician", "engineer") else "clinician"
        self._samples: collections.deque[tuple[Any, Any, Any]] = collections.deque(maxlen=5000)
        self.rom = RomTracker()
        # the clinician-presence keepalive: the service holds an exercise this dashboard
        # watches when it falls silent (control.presence, docs/hazards.md H6)
        self.link = link or ServiceLink(
            self.socket_path, rate_hz=rate_hz, presence_period_s=PRESENCE_PERIOD_S
        )
        self.link.on_snapshot = self._on_snapshot_thread
        self._seq_shown = -1
        self._view_shown = ""
        self._widgets: dict[str | None, Any] = {}  # keyed by widget id (textual types it str | None)
        self._auto_session_sent = False
        self._pending_therapist: str | None = None
        self.main: MainScreen | None = None
        #: Every message, oldest first (the history pane shows them all).
        self.history: list[str] = []
        #: The newest messages (the message area), as the engineer reads them.
        self.messages: collections.deque[str] = collections.deque(maxlen=50)
        #: The same messages as the clinician reads them (plain words, degrees of flexion).
        self.messages_clinical: collections.deque[str] = collections.deque(maxlen=50)
        #: Every message as the clinician reads it, oldest first.
        self.history_clinical: list[str] = []
        #: The exercise the new session proposes (the patient's last), until it is used.
        self.proposed_exercise: dict[str, Any] | None = None
        self._proposal_for: str | None = None
        #: Every command outcome, oldest first (for tests and for the record).
        self.outcomes: list[CommandOutcome] = []
        #: Report files the service announced (``report`` events): HTML and PDF paths.
        self.reports: list[Path] = []
        self.last_event = ""
        #: The newest transition event: (to-state, local time, snapshot seq when it arrived).
        self._last_transition: tuple[str, str, int] | None = None
        #: Plain text of each panel as last shown (``top``, ``state``, ``plot``, ``exercise``,
        #: ``estimates``, ``loop``, ``bus``, ``messages``): what the clinician sees, for tests.
        self.view_text: dict[str, str] = {}

    # ------------------------------------------------------------------ composition
    def get_default_screen(self) -> Screen:
        self.main = MainScreen(self.window_s)
        return self.main

    def on_main_mounted(self) -> None:
        """The main screen's widgets exist: keep references (while a dialog is open the active
        screen is the dialog, not the main one), start the link and the 10 Hz refresh."""
        main = self.main
        assert main is not None
        self._widgets = {
            w.id: w
            for w in main.query(
                "#top, #state, #middle, #exercise, #estimates, #loop, #bus, #messages, #plot, #keys"
            )
        }
        self._update_keys()
        self.link.start()
        self.set_interval(0.1, self._refresh)
        self._refresh()

    def on_unmount(self) -> None:
        self.link.close()

    def _update_keys(self) -> None:
        other = VIEW_NAMES[0] if self.view == "engineer" else VIEW_NAMES[1]
        self._widgets["keys"].set_keys(
            tuple((k, pgettext("key", other if k == "v" else label)) for k, label in KEYS_SHOWN)
        )

    # ------------------------------------------------------------------ link thread side
    def _on_snapshot_thread(self, snap: Mapping[str, Any]) -> None:
        """Called in the link thread for every snapshot: cheap appends only."""
        self._samples.append((snap.get("t_s"), snap.get("theta_rad"), snap.get("theta_ref_rad")))
        self.rom.feed(snap)

    def _show(self, name: str, text: Text) -> None:
        self.view_text[name] = text.plain
        self._widgets[name].update(text)

    # ------------------------------------------------------------------ UI refresh (10 Hz)
    def _say(self, text: str, plain: str | None = None) -> None:
        """A message: ``text`` for the engineer, ``plain`` (default ``text``) for the clinician."""
        now = local_time_text()
        line = f"{now} {text}"
        self.messages.append(line)
        self.history.append(line)
        plain_line = line if plain is None else f"{now} {plain}"
        self.messages_clinical.append(plain_line)
        self.history_clinical.append(plain_line)
        log.info("dashboard: %s", text)

    def _zero(self) -> float:
        return anatomical_zero_rad(self.link.latest_snapshot()[1])

    def _plain(self, reason: Any) -> str:
        return plain_reason(reason, self._zero())

    def _refresh(self) -> None:
        alive = getattr(self.link, "ui_alive", None)  # a link without the keepalive has none
        if alive is not None:
            alive()  # the presence keepalive goes out while this refresh runs
        for item in self.link.drain():
            if isinstance(item, CommandOutcome):
                self._on_outcome(item)
            elif isinstance(item, ServiceEvent):
                self._on_event(item.message)
            elif isinstance(item, LinkChange):
                self._on_link_change(item)
        plot = self._widgets["plot"]
        seq, snap = self.link.latest_snapshot()
        zero = anatomical_zero_rad(snap)
        while self._samples:
            plot.add_sample(*self._samples.popleft(), zero_rad=zero)
        status = self.link.status
        live = status.phase == LinkPhase.CONNECTED
        self._render_top(status, snap)
        self._show("state", self._state_text(snap, live))
        if seq != self._seq_shown or plot.stale == live or self._view_shown != self.view:
            self._seq_shown = seq
            self._view_shown = self.view
            if self.view == "clinician":
                self._show("exercise", format_exercise_clinical(snap, self.rom))
                self._show("estimates", format_support_clinical(snap))
                inter = format_interaction_clinical(snap)
                self._show("loop", inter if inter is not None else Text(""))
                self._widgets["loop"].display = inter is not None
                self._show("bus", Text(""))
                self._widgets["bus"].display = False
            else:
                ex = format_exercise(snap, self.rom)
                inter = format_interaction_engineer(snap)
                self._show("exercise", Text("\n").join([ex, inter]) if inter is not None else ex)
                self._show("estimates", format_estimates(snap))
                loop = format_loop(snap)
                # the sensor's freshness only when it is stale: a live one costs the row that
                # BUS needs in an 80x24 terminal, and says nothing the LOOP line does not
                stale = not bool((_section_of(snap, "feedback") or {}).get("fresh", True))
                fb = format_feedback(snap) if stale else None
                self._show("loop", Text("\n").join([loop, fb]) if fb is not None else loop)
                self._show("bus", format_bus(snap))
                for name in ("loop", "bus"):
                    self._widgets[name].display = True
        plot.stale = not live
        self._widgets["middle"].set_class(not live, "stale")
        plot.redraw()
        self.view_text["plot"] = plot.plain
        self._show("messages", self._message_text(self._widgets["messages"].size.width or 80))
        if live and snap is not None:
            self._propose_last_exercise(snap)
        if live and snap is not None and self.patient_id and not self._auto_session_sent:
            self._auto_session_sent = True
            raw = snap.get("session")
            session = raw if isinstance(raw, Mapping) else {}
            open_pid = session.get("patient_id")
            if not open_pid:
                self._send("start_session", {"patient_id": self.patient_id})
            elif open_pid != self.patient_id:
                self._say(f"NOTE session already open for patient {open_pid}, not {self.patient_id}")

    def _state_text(self, snap: Mapping[str, Any] | None, live: bool) -> Text:
        """The state line; when the link is not live, the last KNOWN state: the newest of the
        last snapshot and the last transition event (an event after the last snapshot wins)."""
        plain = self.view == "clinician"
        if live or snap is None and self._last_transition is None:
            return format_state_clinical(snap, plain=plain)
        seq = self.link.latest_snapshot()[0]
        state = None
        when = ""
        if self._last_transition is not None and self._last_transition[2] >= seq:
            state, when = self._last_transition[0], self._last_transition[1]
        text = format_state_clinical(snap, state=state, plain=plain)
        note = f" [LAST KNOWN{' at ' + when if when else ''} - NOT LIVE]"
        return Text.assemble(text, (note, "bold"))

    def _propose_last_exercise(self, snap: Mapping[str, Any]) -> None:
        """Once per session: the patient's last exercise (the service's ``session.last_exercise``)
        is proposed; the exercise dialog ([e]) opens with it filled in."""
        raw = snap.get("session")
        session = raw if isinstance(raw, Mapping) else {}
        key = f"{session.get('patient_id')}@{session.get('started_at')}"
        if not session.get("patient_id") or key == self._proposal_for:
            return
        self._proposal_for = key
        last = session.get("last_exercise")
        if not isinstance(last, Mapping):
            self.proposed_exercise = None
            return
        self.proposed_exercise = dict(last)
        zero = anatomical_zero_rad(snap)
        lo, hi = num(last.get("rom_min_rad")), num(last.get("rom_max_rad"))
        text = _(
            "PROPOSED the patient's last exercise: {kind}, {lo} - {hi} flexion, {n} repetitions; [e] to review and send"
        ).format(
            kind=kind_name(last.get("kind")),
            lo=fmt_flexion(lo, zero),
            hi=fmt_flexion(hi, zero),
            n=MISSING_TEXT
            if num(last.get("repetitions")) is None
            else int(num(last.get("repetitions")) or 0),
        )
        self._say(f"PROPOSED last exercise {dict(last)}", text)

    def _message_text(self, width: int, rows: int = 3) -> Text:
        """The newest messages that fit in ``rows`` wrapped lines, oldest first. The newest one is
        always shown from its start (``REFUSED <cmd>: <reason>``), cut with '…' only if it alone
        needs more than ``rows`` lines."""
        width = max(20, width)
        shown: list[str] = []
        source = self.messages_clinical if self.view == "clinician" else self.messages
        for msg in reversed(list(source)[-rows:]):
            lines = textwrap.wrap(msg, width=width, subsequent_indent="  ") or [""]
            if not shown and len(lines) > rows:
                lines = lines[:rows]
                lines[-1] = lines[-1][: width - 1] + "…"
            if len(shown) + len(lines) > rows:
                break
            shown = lines + shown
        return Text(
            "\n".join(shown) if shown else "no command sent yet  ([h] message history)",
            no_wrap=True,
            overflow="ellipsis",
        )

    def _render_top(self, status: Any, snap: Mapping[str, Any] | None) -> None:
        phase = status.phase
        width = max(20, self._widgets["top"].size.width or 80)
        if phase in (LinkPhase.CONNECTING, LinkPhase.LOST, LinkPhase.CLOSED):
            # not connected: what, the hint, and why -- wrapped so it fits any width (80 columns)
            age = time.monotonic() - status.since_s
            label = (
                " CONNECTING " if phase == LinkPhase.CONNECTING and not status.last_error else " LINK LOST "
            )
            if status.connections == 0:
                label = " NO CONNECTION " if status.last_error else " CONNECTING "
            head = Text(no_wrap=True, overflow="ellipsis")
            head.append(label, style="bold white on red")
            head.append(f" to the rehab-hil service - {SERVICE_HINT}")
            why = status.last_error or "waiting for the service"
            detail = f"{why} (retrying, try {status.attempts}, {age:.0f} s)"
            lines = textwrap.wrap(detail, width=width, subsequent_indent="  ")[:2]
            text = Text("\n").join([head] + [Text(line, no_wrap=True, overflow="ellipsis") for line in lines])
            self._show("top", text)
            return
        text = Text(no_wrap=True, overflow="ellipsis")
        if phase == LinkPhase.CONNECTED:
            text.append(" LINK OK ", style="bold reverse")
            if status.connections > 1:
                text.append(f" reconnected x{status.connections - 1}")
        else:
            text.append(" LINK SILENT ", style="bold reverse")
            text.append(f" {status.last_error}")
        if self.view == "clinician":
            text.append("  ")
            text.append_text(format_top_clinical(snap))
            self._show("top", text)
            return
        t_s = num((snap or {}).get("t_s"))
        text.append(f" t {t_s:.1f} s" if t_s is not None else " t --")
        text.append("  ")
        text.append_text(format_session(snap))
        self._show("top", text)

    def _on_link_change(self, change: LinkChange) -> None:
        st = change.status
        if st.phase == LinkPhase.CONNECTED:
            self._say(
                "LINK connected" + (" (reconnected)" if st.connections > 1 else "") + f" to {st.socket_path}"
            )
        elif st.phase == LinkPhase.LOST and st.attempts <= 1:
            self._say(f"LINK LOST: {st.last_error} - {SERVICE_HINT}")
        elif st.phase == LinkPhase.SILENT:
            self._say(f"LINK SILENT: {st.last_error}")

    def _on_event(self, msg: Mapping[str, Any]) -> None:
        kind = msg.get("kind")
        if kind == "transition":
            frm, to = str(msg.get("from") or "?").upper(), str(msg.get("to") or "?").upper()
            self.last_event = f"{frm} -> {to}: {msg.get('reason') or '-'}"
            self._last_transition = (to, local_time_text(), self.link.latest_snapshot()[0])
            self._say(f"STATE {self.last_event}", f"{to}: {self._plain(msg.get('reason')) or '-'}")
        elif kind == "safety":
            self._say(f"SAFETY {msg.get('reason')}", self._plain(msg.get("reason")))
        elif kind == "interaction":
            from hil.clinical import event_sentence  # noqa: PLC0415

            # the contract's kind (spasm, obstacle) travels as "event": "kind" is the event's type
            what = {**msg, "kind": msg.get("event") or msg.get("event_kind")}
            self._say(f"INTERACTION {dict(msg)}", event_sentence(what, self._zero()))
        elif kind == "report":
            if msg.get("ok"):
                for key in ("html", "pdf"):
                    if msg.get(key):
                        self.reports.append(Path(str(msg[key])))
                self._say(
                    f"REPORT ready for {msg.get('patient_id')}: {msg.get('html')} (PDF: {msg.get('pdf')})",
                    _("REPORT ready for {pid}: [w] opens or prints it").format(pid=msg.get("patient_id")),
                )
            else:
                self._say(
                    f"REPORT FAILED for {msg.get('patient_id')}: {msg.get('error')}",
                    _("REPORT FAILED for {pid}; the engineer view [v] says why").format(
                        pid=msg.get("patient_id")
                    ),
                )
        elif kind == "note":
            self._say(
                f"NOTE recorded: {msg.get('text')}", _("NOTE recorded: {text}").format(text=msg.get("text"))
            )
        elif kind == "pain":
            self._say(
                f"PAIN recorded: {msg.get('level')} / 10",
                _("PAIN recorded: {level} / 10").format(level=msg.get("level")),
            )
        elif kind == "therapist":
            self._say(
                f"THERAPIST recorded: {msg.get('name')}",
                _("THERAPIST recorded: {name}").format(name=msg.get("name")),
            )

    def _on_outcome(self, outcome: CommandOutcome) -> None:
        self.outcomes.append(outcome)
        cmd = outcome.cmd
        label = "E-STOP" if cmd == "estop" else cmd.replace("_", " ")
        if outcome.reply is None:
            extra = " - USE THE HARDWARE E-STOP" if cmd == "estop" else f" - {SERVICE_HINT}"
            plain_extra = _(" - USE THE HARDWARE E-STOP") if cmd == "estop" else " - " + _(SERVICE_HINT)
            self._say(
                f"NOT DELIVERED {label}: {outcome.error}{extra}",
                _("NOT DELIVERED {what}: no connection to the robot's service").format(what=label)
                + plain_extra,
            )
            return
        if not outcome.reply.ok:
            reason = outcome.reply.reason or "(no reason given)"
            if cmd == "start_session" and self._confirm_returning_patient(outcome.args, reason):
                return
            self._say(f"REFUSED {label}: {reason}", f"{_('REFUSED')} {label}: {self._plain(reason)}")
            return
        note = f": {outcome.reply.reason}" if outcome.reply.reason else ""
        data = outcome.reply.data
        if cmd == "end_session" and data.get("report_dir"):
            note = f": the service is writing the report to {data['report_dir']}"
        elif cmd == "end_session" and data.get("report"):
            note = f": {data['report']}"
        plain_note = f": {self._plain(outcome.reply.reason)}" if outcome.reply.reason else ""
        if cmd == "end_session" and (data.get("report_dir") or data.get("report")):
            plain_note = ": " + _("the report is being written; [w] opens it when it is ready")
        self._say(f"OK {label}{note}", f"OK {label}{plain_note}")
        if cmd == "start_session" and self._pending_therapist:
            name, self._pending_therapist = self._pending_therapist, None
            self._send("set_therapist", {"name": name})

    def _confirm_returning_patient(self, args: Mapping[str, Any], reason: str) -> bool:
        """The service refuses to load a returning patient's stored arm estimate until the
        clinician confirms who is in the chair (a typo in the pseudonym would load another
        patient's arm). Ask, and on ``y`` send the session again with the confirmation. Returns
        whether the refusal was that one (and so is handled here)."""
        pid = str(args.get("patient_id") or "")
        if "has a stored history" not in reason or not pid or args.get("confirm_patient_id"):
            return False
        m = re.search(r"last session ended (\S+?):", reason)
        when = m.group(1)[:10] if m else _("an earlier day")
        self._say(f"CONFIRM patient {pid}: {reason}", _("Confirm the patient, please."))
        question = _(
            "Patient {pid} has been treated with this robot before (last session {when}). "
            "Is the patient in the chair {pid}? Yes loads their arm's last measurement."
        ).format(pid=pid, when=when)

        def resend() -> None:
            self._send("start_session", {**args, "confirm_patient_id": pid})

        self._confirm(question, resend, N_("new session: the patient was not confirmed"))
        return True

    # ------------------------------------------------------------------ commands
    def _send(self, cmd: str, args: Mapping[str, Any] | None = None, shown: str | None = None) -> None:
        self.link.send(cmd, args or {})
        if shown is None:
            shown = ", ".join(f"{k}={v}" for k, v in (args or {}).items())
        self._say(f"-> {cmd.replace('_', ' ')} {shown}".rstrip())

    def action_estop(self) -> None:
        """E-stop: sent first, then any open dialog is closed so the state is in view."""
        self.link.send("estop", {})
        self._say("-> E-STOP sent")
        while len(self.screen_stack) > 1:
            self.pop_screen()

    def _snapshot(self) -> Mapping[str, Any]:
        return self.link.latest_snapshot()[1] or {}

    def _exercise_active(self) -> bool:
        ex = self._snapshot().get("exercise")
        return isinstance(ex, Mapping) and (bool(ex.get("running")) or bool(ex.get("paused")))

    def _confirm(self, question: str, then: Callable[[], None], refused: str) -> None:
        def done(yes: bool | None) -> None:
            if yes:
                then()
            else:
                self._say(f"CANCELLED {refused}", f"{_('CANCELLED')} {_(refused)}")

        self.push_screen(ConfirmDialog(question), done)

    def action_start(self) -> None:
        self._send("start_exercise")

    def action_pause(self) -> None:
        self._send("pause_exercise")

    def action_stop(self) -> None:
        """``t``: stops a running exercise (the arm is held); with none running the service lowers
        the arm to rest and switches the drive off -- that asks first."""
        state = str(self._snapshot().get("state") or "").upper()
        if self._exercise_active() or state not in ("HOLDING", "ENABLING"):
            self._send("stop_exercise")
            return
        self._confirm(
            _(
                "No exercise is running: stop LOWERS THE ARM to the rest position and SWITCHES THE DRIVE "
                "OFF. Lower the arm now?"
            ),
            lambda: self._send("stop_exercise", shown="(lower the arm, drive off)"),
            N_("stop (the arm stays held)"),
        )

    def action_ack(self) -> None:
        self._send("ack_fault")

    def action_end_session(self) -> None:
        """``m``: ends the session (the service writes the report); asks first while an exercise runs."""
        if self._exercise_active():
            self._confirm(
                _(
                    "The exercise is still RUNNING. End the session now? (The exercise goes on; "
                    "stop it with [t].)"
                ),
                lambda: self._send("end_session"),
                "end session",
            )
            return
        self._send("end_session")

    def action_quit_dashboard(self) -> None:
        self.exit(0)

    def action_toggle_view(self) -> None:
        self.view = "engineer" if self.view == "clinician" else "clinician"
        self._update_keys()
        self._say(f"VIEW {self.view}")
        self._refresh()

    def action_history(self) -> None:
        self.push_screen(
            HistoryScreen(list(self.history_clinical if self.view == "clinician" else self.history))
        )

    def action_open_report(self) -> None:
        """``w``: the newest session report's PDF (else its HTML): its path in the message line,
        and opened with ``xdg-open`` (the desktop's viewer, which prints) when there is a desktop."""
        if not self.reports:
            self._say(
                "REPORT none announced by the service yet",
                _("No report yet: end the session ([m]); the service writes it."),
            )
            return
        pdfs = [p for p in self.reports if p.suffix == ".pdf"]
        path = (pdfs or self.reports)[-1]
        opened = open_document(path)
        self._say(
            f"REPORT {path}" + (" (opened)" if opened else ""),
            _("REPORT {path}").format(path=path)
            + (" " + _("(opened for viewing and printing)") if opened else ""),
        )

    def action_exercise(self) -> None:
        """``e``: the exercise's kind (1-4), then its set-up in flexion degrees with the robot's
        allowed range and the fastest time per repetition shown; what would fault is refused
        in the dialog (the service checks again)."""
        snap = self._snapshot()
        ex = snap.get("exercise")
        ex = ex if isinstance(ex, Mapping) else {}
        current = KIND_ALIASES.get(str(ex.get("kind") or ""), str(ex.get("kind") or ""))
        options = [(k, _(EXERCISE_KINDS[k])) for k in KIND_KEYS]

        def chosen(kind: str | None) -> None:
            if kind:
                self._exercise_form(kind)

        self.push_screen(ChoiceDialog(_("Exercise: choose the kind"), options, current), chosen)

    def _exercise_form(self, kind: str) -> None:
        snap = self._snapshot()
        zero = anatomical_zero_rad(snap)
        ex = snap.get("exercise")
        ex = ex if isinstance(ex, Mapping) else {}
        proposal = self.proposed_exercise or {}
        src = proposal if proposal else ex
        reps = num(src.get("repetitions", src.get("rep_planned")))
        period = num(src.get("period_s"))
        lo_rad, hi_rad = num(src.get("rom_min_rad")), num(src.get("rom_max_rad"))
        lo_lim, hi_lim, vmax = exercise_limits(snap)
        lo_f = -30.0 if lo_lim is None else lo_lim
        hi_f = 180.0 if hi_lim is None else hi_lim
        allowed = (
            _("allowed {lo}° to {hi}° of flexion").format(lo=f"{lo_f:.0f}", hi=f"{hi_f:.0f}")
            if lo_lim is not None
            else ""
        )
        if lo_rad is not None and hi_rad is not None:
            fastest = fastest_period_s(math.degrees(lo_rad - zero), math.degrees(hi_rad - zero), vmax)
            allowed += "; " + _("fastest {f} s per repetition for this range").format(
                f=f"{math.ceil(fastest * 10) / 10:g}"
            )
        deg = lambda r: "" if r is None else f"{math.degrees(r - zero):.0f}"  # noqa: E731
        fields: list[tuple] = [
            ("from_deg", _("flexion from [°]"), deg(lo_rad), "float", round(lo_f), round(hi_f), "°"),
            ("to_deg", _("flexion to [°]"), deg(hi_rad), "float", round(lo_f), round(hi_f), "°"),
            (
                "period_s",
                _("time per repetition [s]"),
                "" if period is None else f"{period:g}",
                "float",
                0.5,
                60.0,
                " s",
            ),
            ("repetitions", _("repetitions"), "" if reps is None else str(int(reps)), "int", 1, 1000, ""),
        ]
        if kind == "assisted":
            fields += [
                (
                    "assist_max_pct",
                    _("most assistance [%]"),
                    f"{100 * (num(proposal.get('assist_max')) or 1.0):.0f}",
                    "float",
                    0.0,
                    100.0,
                    " %",
                ),
                (
                    "assist_min_pct",
                    _("least assistance [%]"),
                    f"{100 * (num(proposal.get('assist_min')) or 0.0):.0f}",
                    "float",
                    0.0,
                    100.0,
                    " %",
                ),
            ]
        if kind == "resistive":
            fields += [
                (
                    "damping_pct",
                    _("resistance to speed [%]"),
                    f"{100 * (num(proposal.get('resist_damping_nms_per_rad')) or 0.0) / RESIST_DAMPING_MAX:.0f}",
                    "float",
                    0.0,
                    100.0,
                    " %",
                ),
                (
                    "stiffness_pct",
                    _("spring resistance [%]"),
                    f"{100 * (num(proposal.get('resist_stiffness_nm_per_rad')) or 0.0) / RESIST_STIFFNESS_MAX:.0f}",
                    "float",
                    0.0,
                    100.0,
                    " %",
                ),
            ]
        # the yield threshold, in % of the arm's own weight: only with a service that yields
        # (an ``interaction`` mapping) and once the arm's weight is estimated
        arm_nm = arm_weight_nm(snap)
        inter = snap.get("interaction")
        limit_initial = ""
        if isinstance(inter, Mapping) and arm_nm is not None:
            now_nm = num(proposal.get("interaction_limit_nm")) or num(inter.get("interaction_limit_nm"))
            limit_initial = "" if now_nm is None else f"{100 * now_nm / arm_nm:.0f}"
            lo_nm, hi_nm = INTERACTION_LIMIT_RANGE_NM
            fields.append(
                (
                    "limit_pct",
                    _("robot yields above [% of arm weight]"),
                    limit_initial,
                    "float",
                    math.ceil(100 * lo_nm / arm_nm),
                    math.floor(100 * hi_nm / arm_nm),
                    " %",
                )
            )
        known = {
            "from_deg": None if lo_rad is None else math.degrees(lo_rad - zero),
            "to_deg": None if hi_rad is None else math.degrees(hi_rad - zero),
            "period_s": period,
        }

        def check(values: dict) -> str:
            merged = {**known, **values}
            problem = check_exercise_plan(merged, snap)
            if problem:
                return problem
            if kind == "assisted":
                a_max = values.get("assist_max_pct", 100.0)
                a_min = values.get("assist_min_pct", 0.0)
                if a_min > a_max:
                    return _("the least assistance must not exceed the most")
            return ""

        def done(values: dict | None) -> None:
            if values is None:
                return
            merged = {**known, **values}
            a, b = merged["from_deg"], merged["to_deg"]
            args: dict[str, Any] = {
                "amplitude_rad": math.radians(0.5 * (b - a)),
                "centre_rad": theta_rad_of(0.5 * (a + b), zero),
            }
            parts = [kind_name(kind), _("flexion {a}° to {b}°").format(a=f"{a:.0f}", b=f"{b:.0f}")]
            if current_kind(ex) != kind:
                args["kind"] = kind
            if merged.get("period_s") is not None:
                args["period_s"] = merged["period_s"]
                parts.append(_("{p} s per repetition").format(p=f"{merged['period_s']:g}"))
            n_reps = values.get("repetitions", reps)
            if n_reps is not None:
                args["repetitions"] = int(n_reps)
                parts.append(_("{n} repetitions").format(n=args["repetitions"]))
            if kind == "assisted":
                args["assist_max"] = values.get("assist_max_pct", 100.0) / 100.0
                args["assist_min"] = values.get("assist_min_pct", 0.0) / 100.0
                parts.append(
                    _("assistance {lo}-{hi} %").format(
                        lo=f"{100 * args['assist_min']:.0f}", hi=f"{100 * args['assist_max']:.0f}"
                    )
                )
            if kind == "resistive":
                args["resist_damping_nms_per_rad"] = (
                    values.get("damping_pct", 0.0) / 100.0 * RESIST_DAMPING_MAX
                )
                args["resist_stiffness_nm_per_rad"] = (
                    values.get("stiffness_pct", 0.0) / 100.0 * RESIST_STIFFNESS_MAX
                )
                parts.append(
                    _("resistance {d} % speed, {k} % spring").format(
                        d=f"{values.get('damping_pct', 0.0):g}", k=f"{values.get('stiffness_pct', 0.0):g}"
                    )
                )
            pct = values.get("limit_pct")
            if pct is not None and arm_nm is not None and f"{pct:.0f}" != limit_initial:
                args["interaction_limit_nm"] = pct / 100.0 * arm_nm
                parts.append(_("the robot yields above {p} % of the arm's weight").format(p=f"{pct:g}"))
            self.proposed_exercise = None
            self._send("set_exercise", args, shown=", ".join(parts))

        title = (
            _("Exercise set-up: {kind}").format(kind=kind_name(kind))
            + (f" ({allowed})" if allowed else "")
            + ". "
            + _("flexion, 0° = straight arm")
        )
        self.push_screen(FormDialog(title, fields, check, require_input=False), done)

    def action_support(self) -> None:
        level = num(self._snapshot().get("support_level"))
        fields = [
            (
                "level_pct",
                _("gravity support [%]"),
                "" if level is None else f"{100 * level:.0f}",
                "float",
                *SUPPORT_PCT_RANGE,
                " %",
            )
        ]

        def done(values: dict | None) -> None:
            if values:
                pct = values["level_pct"]
                self._send("set_support", {"level": pct / 100.0}, shown=f"{pct:g} %")

        self.push_screen(FormDialog(_("Gravity support level (0-100 %)"), fields), done)

    def action_new_session(self) -> None:
        fields = [
            ("patient_id", _("patient ID (pseudonym)"), self.patient_id or "", "str"),
            ("side", _("arm: left or right"), "", "str"),
            ("therapist", _("therapist (optional)"), "", "str"),
        ]

        def check(values: dict) -> str:
            side = str(values.get("side") or "").strip().lower()
            if side and side not in SIDE_WORDS:
                return _("the arm is left or right (got {side!r})").format(side=values.get("side"))
            return ""

        def done(values: dict | None) -> None:
            if values and values.get("patient_id"):
                self.patient_id = values["patient_id"]
                self._auto_session_sent = True  # the dialog sends it: never a second time
                self._pending_therapist = values.get("therapist") or None
                args = {"patient_id": values["patient_id"]}
                side = SIDE_WORDS.get(str(values.get("side") or "").strip().lower())
                if side:
                    args["side"] = side
                self._send("start_session", args)
            elif values:
                self._say(
                    "REFUSED new session: no patient ID entered",
                    _("REFUSED new session: no patient ID entered"),
                )

        self.push_screen(FormDialog(_("Start a session"), fields, check), done)

    def action_note(self) -> None:
        fields = [("text", _("note"), "", "str")]

        def done(values: dict | None) -> None:
            if values:
                self._send("add_note", {"text": values["text"]}, shown=repr(values["text"]))

        self.push_screen(FormDialog(_("Session note (goes into the report)"), fields), done)

    def action_pain(self) -> None:
        fields = [("level", _("pain now, 0 = none, 10 = worst"), "", "int", 0, 10, "")]

        def done(values: dict | None) -> None:
            if values:
                self._send("report_pain", {"level": values["level"]}, shown=f"{values['level']} / 10")

        self.push_screen(FormDialog(_("Patient-reported pain (0-10)"), fields), done)


__all__ = [
    "ConfirmDialog",
    "DashboardApp",
    "ESTOP_KEY",
    "FormDialog",
    "HistoryScreen",
    "KEYS_SHOWN",
    "KEY_COMMANDS",
    "MainScreen",
    "SERVICE_HINT",
]
