"""The clinician's dashboard: a textual App that renders the service's snapshots and sends commands.

It only observes and asks, so that a dashboard can never move the arm by itself: every command goes to the service over the control socket
and the service validates it; the dashboard never talks to the drive. All socket I/O happens in the
:class:`~hil.dashboard.client.ServiceLink` thread, so a dead or hung service never blocks the UI and
a dead or hung dashboard never affects the loop.

Two views of the same data (``v`` switches):

- the **clinician view** (the default): plain language and clinical units -- the state and what
  it means, repetitions, time, the range of motion achieved and planned in degrees, the gravity
  support in %, and the one estimate the support uses, named "arm weight (gravity torque)" and
  "forearm inertia", each explained, with a confidence indicator;
- the **engineer view**: every estimator with its spread, loop timing, bus and drive state.

Layout (fits 80x24; larger terminals give the plot more room)::

    LINK OK  t 12.3 s  patient P0042 since ...                  (link + session; the error
    STATE  EXERCISING  moving the arm ...  why: ...               and a hint when not connected)
    +------------------------------+  clinician: EXERCISE / GRAVITY SUPPORT + estimate
    | angle (braille) vs target (·)|  engineer:  EXERCISE / ESTIMATES / LOOP / BUS
    +------------------------------+
    the newest messages (every one is kept: [h] shows the whole history)
    key bindings (always visible)

Keys: F1 E-STOP everywhere (a key no text field can take: it works inside every dialog, with
anything typed in it), and SPACE too on the main screen (never inside a text field); s start/resume,
p pause, t stop (stops the exercise and holds the arm; with no exercise running it lowers the arm
to rest and switches the drive off, after a confirmation), e exercise set-up (range in degrees),
g gravity support (%), a acknowledge a fault, n new session (patient ID, therapist), m end session
(asks first while an exercise runs; the service then writes the report), o note, r pain (0-10),
v clinician/engineer view, h message history, q quit (the service keeps running).
"""

from __future__ import annotations

import collections
import logging
import math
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

from hil.dashboard.client import (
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
    format_loop,
    format_session,
    format_state_clinical,
    format_support_clinical,
    local_time_text,
    num,
)

log = logging.getLogger(__name__)

#: The e-stop key (textual key name): a function key, which no text field ever takes, bound with
#: priority on the App, so it works on every screen and inside every dialog.
ESTOP_KEY = "f1"
#: SPACE is an e-stop too, on the main screen only (it is typed as a space in a text field).
ESTOP_KEY_MAIN = "space"

#: Hint shown when the service cannot be reached.
SERVICE_HINT = "is rehab-hil.service running?"

#: Key bindings shown on the main screen: (key as shown, label). The e-stop comes first.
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


class FormField(NamedTuple):
    """One line of a :class:`FormDialog`: what is asked, how it is parsed, and its range."""

    key: str
    label: str
    initial: str
    kind: str  # "float", "int" or "str"
    lo: float | None = None
    hi: float | None = None
    unit: str = ""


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
    FormDialog .row Label { width: 30; }
    FormDialog Input, FormDialog Input:focus { border: none; height: 1; width: 1fr; padding: 0 1; }
    FormDialog #dialog-error { height: auto; }
    """

    BINDINGS = [Binding("escape", "cancel", "cancel")]

    def __init__(self, title: str, fields: list[tuple], check: Callable[[dict], str] | None = None) -> None:
        super().__init__()
        self.dialog_title = title
        # (key, label, initial, kind) gets no range: (..., lo=None, hi=None, unit="")
        self.fields = [FormField(*f) for f in fields]
        self.check = check

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label(Text(self.dialog_title, style="bold"))
            for field in self.fields:
                with Horizontal(classes="row"):
                    yield Label(Text(field.label))
                    yield Input(value=field.initial, id=f"field-{field.key}")
            yield Static("", id="dialog-error")
            yield Label(
                Text.assemble(
                    ("Enter", "bold"),
                    " = send   ",
                    ("Esc", "bold"),
                    " = cancel   ",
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
                what = "a whole number" if kind == "int" else "a number"
                self._error(f"{name} must be {what}, got {text!r}")
                return
            if kind != "str" and lo is not None and hi is not None and not lo <= v <= hi:
                self._error(f"{name} {text}{unit} refused (allowed: {lo:g}-{hi:g}{unit})")
                return
            values[key] = v
        if not values:
            self._error("nothing entered")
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
                    ("[y]", "bold"), " yes   ", ("[n]", "bold"), " no   ", (ESTOP_HINT, "bold reverse")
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
            Text(f"MESSAGE HISTORY ({len(self.lines)} messages, oldest first)", style="bold"),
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
    #state { height: 1; }
    #middle { height: 1fr; }
    #plot { width: 1fr; min-width: 30; }
    #panels { width: 42; }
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
        self.link = link or ServiceLink(self.socket_path, rate_hz=rate_hz)
        self.link.on_snapshot = self._on_snapshot_thread
        self._seq_shown = -1
        self._view_shown = ""
        self._widgets: dict[str | None, Any] = {}  # keyed by widget id (textual types it str | None)
        self._auto_session_sent = False
        self._pending_therapist: str | None = None
        self.main: MainScreen | None = None
        #: Every message, oldest first (the history pane shows them all).
        self.history: list[str] = []
        #: The newest messages (the message area).
        self.messages: collections.deque[str] = collections.deque(maxlen=50)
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
        other = "clinician view" if self.view == "engineer" else "engineer view"
        self._widgets["keys"].set_keys(tuple((k, other if k == "v" else label) for k, label in KEYS_SHOWN))

    # ------------------------------------------------------------------ link thread side
    def _on_snapshot_thread(self, snap: Mapping[str, Any]) -> None:
        """Called in the link thread for every snapshot: cheap appends only."""
        self._samples.append((snap.get("t_s"), snap.get("theta_rad"), snap.get("theta_ref_rad")))
        self.rom.feed(snap)

    def _show(self, name: str, text: Text) -> None:
        self.view_text[name] = text.plain
        self._widgets[name].update(text)

    # ------------------------------------------------------------------ UI refresh (10 Hz)
    def _say(self, text: str) -> None:
        line = f"{local_time_text()} {text}"
        self.messages.append(line)
        self.history.append(line)
        log.info("dashboard: %s", text)

    def _refresh(self) -> None:
        for item in self.link.drain():
            if isinstance(item, CommandOutcome):
                self._on_outcome(item)
            elif isinstance(item, ServiceEvent):
                self._on_event(item.message)
            elif isinstance(item, LinkChange):
                self._on_link_change(item)
        plot = self._widgets["plot"]
        while self._samples:
            plot.add_sample(*self._samples.popleft())
        seq, snap = self.link.latest_snapshot()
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
                self._show("loop", Text(""))
                self._show("bus", Text(""))
            else:
                self._show("exercise", format_exercise(snap, self.rom))
                self._show("estimates", format_estimates(snap))
                loop = format_loop(snap)
                fb = format_feedback(snap)
                self._show("loop", Text("\n").join([loop, fb]) if fb is not None else loop)
                self._show("bus", format_bus(snap))
            for name in ("loop", "bus"):
                self._widgets[name].display = self.view == "engineer"
        plot.stale = not live
        self._widgets["middle"].set_class(not live, "stale")
        plot.redraw()
        self.view_text["plot"] = plot.plain
        self._show("messages", self._message_text(self._widgets["messages"].size.width or 80))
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
        if live or snap is None and self._last_transition is None:
            return format_state_clinical(snap)
        seq = self.link.latest_snapshot()[0]
        state = None
        when = ""
        if self._last_transition is not None and self._last_transition[2] >= seq:
            state, when = self._last_transition[0], self._last_transition[1]
        text = format_state_clinical(snap, state=state)
        note = f" [LAST KNOWN{' at ' + when if when else ''} - NOT LIVE]"
        return Text.assemble(text, (note, "bold"))

    def _message_text(self, width: int, rows: int = 3) -> Text:
        """The newest messages that fit in ``rows`` wrapped lines, oldest first. The newest one is
        always shown from its start (``REFUSED <cmd>: <reason>``), cut with '…' only if it alone
        needs more than ``rows`` lines."""
        width = max(20, width)
        shown: list[str] = []
        for msg in reversed(list(self.messages)[-rows:]):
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
            self._say(f"STATE {self.last_event}")
        elif kind == "report":
            if msg.get("ok"):
                for key in ("html", "pdf"):
                    if msg.get(key):
                        self.reports.append(Path(str(msg[key])))
                self._say(
                    f"REPORT ready for {msg.get('patient_id')}: {msg.get('html')} (PDF: {msg.get('pdf')})"
                )
            else:
                self._say(f"REPORT FAILED for {msg.get('patient_id')}: {msg.get('error')}")
        elif kind == "note":
            self._say(f"NOTE recorded: {msg.get('text')}")
        elif kind == "pain":
            self._say(f"PAIN recorded: {msg.get('level')} / 10")
        elif kind == "therapist":
            self._say(f"THERAPIST recorded: {msg.get('name')}")

    def _on_outcome(self, outcome: CommandOutcome) -> None:
        self.outcomes.append(outcome)
        cmd = outcome.cmd
        label = "E-STOP" if cmd == "estop" else cmd.replace("_", " ")
        if outcome.reply is None:
            extra = " - USE THE HARDWARE E-STOP" if cmd == "estop" else f" - {SERVICE_HINT}"
            self._say(f"NOT DELIVERED {label}: {outcome.error}{extra}")
            return
        if not outcome.reply.ok:
            self._say(f"REFUSED {label}: {outcome.reply.reason or '(no reason given)'}")
            return
        note = f": {outcome.reply.reason}" if outcome.reply.reason else ""
        data = outcome.reply.data
        if cmd == "end_session" and data.get("report_dir"):
            note = f": the service is writing the report to {data['report_dir']}"
        elif cmd == "end_session" and data.get("report"):
            note = f": {data['report']}"
        self._say(f"OK {label}{note}")
        if cmd == "start_session" and self._pending_therapist:
            name, self._pending_therapist = self._pending_therapist, None
            self._send("set_therapist", {"name": name})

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
                self._say(f"CANCELLED {refused}")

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
            "No exercise is running: stop LOWERS THE ARM to the rest position and SWITCHES THE DRIVE "
            "OFF. Lower the arm now?",
            lambda: self._send("stop_exercise", shown="(lower the arm, drive off)"),
            "stop (the arm stays held)",
        )

    def action_ack(self) -> None:
        self._send("ack_fault")

    def action_end_session(self) -> None:
        """``m``: ends the session (the service writes the report); asks first while an exercise runs."""
        if self._exercise_active():
            self._confirm(
                "The exercise is still RUNNING. End the session now? (The exercise goes on; "
                "stop it with [t].)",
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
        self.push_screen(HistoryScreen(list(self.history)))

    def action_exercise(self) -> None:
        ex = self._snapshot().get("exercise")
        ex = ex if isinstance(ex, Mapping) else {}
        reps = num(ex.get("rep_planned"))
        period = num(ex.get("period_s"))
        lo, hi = num(ex.get("rom_min_rad")), num(ex.get("rom_max_rad"))
        fields = [
            (
                "from_deg",
                "range of motion from [°]",
                "" if lo is None else f"{math.degrees(lo):.0f}",
                "float",
                -90.0,
                120.0,
                "°",
            ),
            (
                "to_deg",
                "range of motion to [°]",
                "" if hi is None else f"{math.degrees(hi):.0f}",
                "float",
                -90.0,
                120.0,
                "°",
            ),
            (
                "period_s",
                "time per repetition [s]",
                "" if period is None else f"{period:g}",
                "float",
                0.5,
                60.0,
                " s",
            ),
            ("repetitions", "repetitions", "" if reps is None else str(int(reps)), "int", 1, 1000, ""),
        ]

        def check(values: dict) -> str:
            a = values.get("from_deg", None if lo is None else math.degrees(lo))
            b = values.get("to_deg", None if hi is None else math.degrees(hi))
            if ("from_deg" in values or "to_deg" in values) and (a is None or b is None):
                return "enter both ends of the range"
            if a is not None and b is not None and not a < b:
                return f"the range must go from a smaller to a larger angle (got {a:g}° to {b:g}°)"
            return ""

        def done(values: dict | None) -> None:
            if not values:
                return
            args: dict[str, Any] = {}
            parts = []
            if "from_deg" in values or "to_deg" in values:
                a = values.get("from_deg", math.degrees(lo or 0.0))
                b = values.get("to_deg", math.degrees(hi or 0.0))
                args["amplitude_rad"] = math.radians(0.5 * (b - a))
                args["centre_rad"] = math.radians(0.5 * (a + b))
                parts.append(f"range {a:+.0f}° to {b:+.0f}° ({b - a:.0f}°)")
            if "period_s" in values:
                args["period_s"] = values["period_s"]
                parts.append(f"{values['period_s']:g} s per repetition")
            if "repetitions" in values:
                args["repetitions"] = values["repetitions"]
                parts.append(f"{values['repetitions']} repetitions")
            self._send("set_exercise", args, shown=", ".join(parts))

        self.push_screen(FormDialog("Exercise set-up (blank = unchanged)", fields, check), done)

    def action_support(self) -> None:
        level = num(self._snapshot().get("support_level"))
        fields = [
            (
                "level_pct",
                "gravity support [%]",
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

        self.push_screen(FormDialog("Gravity support level (0-100 %)", fields), done)

    def action_new_session(self) -> None:
        fields = [
            ("patient_id", "patient ID (pseudonym)", self.patient_id or "", "str"),
            ("therapist", "therapist (optional)", "", "str"),
        ]

        def done(values: dict | None) -> None:
            if values and values.get("patient_id"):
                self.patient_id = values["patient_id"]
                self._auto_session_sent = True  # the dialog sends it: never a second time
                self._pending_therapist = values.get("therapist") or None
                self._send("start_session", {"patient_id": values["patient_id"]})
            elif values:
                self._say("REFUSED new session: no patient ID entered")

        self.push_screen(FormDialog("Start a session", fields), done)

    def action_note(self) -> None:
        fields = [("text", "note", "", "str")]

        def done(values: dict | None) -> None:
            if values:
                self._send("add_note", {"text": values["text"]}, shown=repr(values["text"]))

        self.push_screen(FormDialog("Session note (goes into the report)", fields), done)

    def action_pain(self) -> None:
        fields = [("level", "pain now, 0 = none, 10 = worst", "", "int", 0, 10, "")]

        def done(values: dict | None) -> None:
            if values:
                self._send("report_pain", {"level": values["level"]}, shown=f"{values['level']} / 10")

        self.push_screen(FormDialog("Patient-reported pain (0-10)", fields), done)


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
