"""Real terminals: ``hil dashboard`` in a private tmux server (80x24 and 120x40, colour and
NO_COLOR) against the real demo service (lockstep), driven key by key through every key and
dialog -- the e-stop pressed inside a text field that holds a space included. Every capture must
fit the pane and show the e-stop key; the service is asked (a second client) what each key did.

``tools/dashboard_tmux.sh`` (a one-shot capture for a quick look) is checked against the
committed capture ``tests/fixtures/dashboard_tmux_80x24.txt`` by :func:`check_capture`.
Set ``HIL_TMUX_CAPTURE_DIR`` to keep the captures (the screenshots in docs/ come from it).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from rigs import load_tool

from hil.service.control import ControlClient

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "fixtures" / "dashboard_tmux_80x24.txt"
STATES = ("IDLE", "ENABLING", "HOLDING", "EXERCISING", "STOPPING", "FAULT", "ESTOP")


def check_capture(text: str, width: int = 80, height: int = 24) -> None:
    """The rules a real capture of a live dashboard's clinician view must satisfy."""
    lines = text.rstrip("\n").split("\n")
    assert len(lines) <= height, f"{len(lines)} lines: does not fit {height} rows"
    assert all(len(line) <= width for line in lines), f"a line is wider than {width} columns"
    assert "LINK OK" in text, "link state not shown as live"
    m = re.search(r"STATE\s+(\w+)\s", text)
    assert m and m.group(1) in STATES, "safety state not shown"
    assert re.search(r"flexion [+-]\d+\.\d°", text), "numeric elbow flexion not shown"
    assert re.search(r"target [+-]\d+\.\d°", text), "numeric target not shown"
    assert re.search(r"[+-]\d+°\|", text), "the plot's y axis has no unit"
    assert re.search(r"[\u2801-\u28ff]", text), "no braille plot trace"
    assert "arm weight (gravity torque)" in text and "forearm inertia" in text, "the estimate is not named"
    assert "■" in text, "no confidence indicator"
    bad = re.findall(r"\brad\b|\bNm\b|\bTPDO\b|\bSYNC\b|\bNMT\b|\bstatusword\b|kg m", text, re.IGNORECASE)
    assert not bad, f"engineer's words {bad} in the clinician view"
    assert re.search(r"GRAVITY SUPPORT \d+ %", text), "support level not shown in %"
    for label in ("EXERCISE", "repetitions", "range achieved", "s each"):
        assert label in text, f"{label!r} not shown"
    for jargon in ("J_H", "mgr_H", "jitter", "sw 0x"):
        assert jargon not in text, f"engineer's {jargon!r} in the clinician view"
    for key in (
        "[F1/SPACE] E-STOP",
        "[s] start",
        "[p] pause",
        "[t] stop",
        "[e] exercise",
        "[g] support",
        "[a] ack fault",
        "[n] new session",
        "[m] end session",
        "[o] note",
        "[r] pain",
        "[w] report",
        "[v] engineer view",
        "[h] history",
        "[q] quit",
    ):
        assert key in text, f"key binding {key!r} not on screen"


def test_committed_capture_fixture() -> None:
    check_capture(FIXTURE.read_text(encoding="utf-8"))


# ------------------------------------------------------------------------------------------------
# the live walk through every key and dialog
# ------------------------------------------------------------------------------------------------


#: The UI is under test here, not the watchdogs: a machine shared by many (load 10 on 2 cores)
#: stalls the lockstep demo past its 0.25 s drive heartbeat and 0.5 s TPDO limits and ends it.
#: In lockstep one unanswered SYNC faults at once ("no TPDO"): give the drive 10 s to answer.
UI_TEST_WATCHDOGS = {"drive": {"drive_heartbeat_timeout_s": 3.0}, "service": {"lockstep_timeout_s": 10.0}}


TOOL: Any = load_tool("dashboard_load")


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (tools/setup.sh installs it)")
    reason = TOOL.service_missing_reason()
    if reason:
        pytest.skip(reason)
    d = Path("/tmp") / f"hil-tmux-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    d.mkdir(mode=0o700)
    svc = TOOL.ServiceUnderTest(
        d / "control.sock", tmp_path_factory.mktemp("demo"), (), lockstep=True, overrides=UI_TEST_WATCHDOGS
    ).start()
    try:
        yield svc
    finally:
        svc.stop()
        shutil.rmtree(d, ignore_errors=True)


def status(sock: Path) -> dict[str, Any]:
    with ControlClient(sock, timeout_s=5.0) as c:
        r = c.request("get_status")
    assert r["ok"], r
    return r["data"]


class Pane:
    """One dashboard in its own tmux server, ``width`` x ``height``."""

    def __init__(
        self, sock: Path, width: int, height: int, no_color: bool, keep: Path | None, env: str = ""
    ) -> None:
        self.server = f"hil-dash-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.width, self.height = width, height
        self.keep = keep
        self.shots = 0
        env = f"{'NO_COLOR=1 ' if no_color else ''}{env + ' ' if env else ''}TERM=xterm-256color"
        cmd = f"{env} exec {sys.executable} -m hil.cli dashboard --socket '{sock}'"
        self.tm("new-session", "-d", "-s", "dash", "-x", str(width), "-y", str(height), cmd)
        self.tm("set-option", "-t", "dash", "status", "off")
        self.tm("resize-window", "-t", "dash", "-x", str(width), "-y", str(height), check=False)

    def tm(self, *args: str, check: bool = True) -> str:
        r = subprocess.run(
            ["tmux", "-L", self.server, "-f", "/dev/null", *args],
            capture_output=True,
            text=True,
            timeout=30,
            env={k: v for k, v in os.environ.items() if k != "TMUX"},
        )
        if check:
            assert r.returncode == 0, r.stderr
        return r.stdout

    def capture(self, escapes: bool = False) -> str:
        return self.tm("capture-pane", "-p", *(["-e"] if escapes else []), "-t", "dash")

    def keys(self, *keys: str) -> None:
        for k in keys:
            self.tm("send-keys", "-t", "dash", k)
            time.sleep(0.3)

    def type(self, text: str) -> None:
        """Clear the focused text field (ctrl+u) and type ``text``, key by key."""
        self.keys("C-u", *("Space" if ch == " " else ch for ch in text))

    def wait(self, pred: Callable[[str], bool], what: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        text = ""
        while time.monotonic() < deadline:
            text = self.capture()
            if pred(text):
                self.fits(text)
                return text
            time.sleep(0.25)
        raise AssertionError(f"the dashboard never showed {what}:\n{text}")

    def fits(self, text: str) -> None:
        lines = text.rstrip("\n").split("\n")
        assert len(lines) <= self.height and all(len(line) <= self.width for line in lines), text
        assert "F1" in text and "E-STOP" in text, f"the e-stop key is not on this screen:\n{text}"

    def save(self, name: str, text: str) -> None:
        if self.keep is not None:
            self.keep.mkdir(parents=True, exist_ok=True)
            (self.keep / f"{name}-{self.width}x{self.height}.txt").write_text(text, encoding="utf-8")

    def close(self) -> None:
        self.tm("kill-server", check=False)


def chromatic_colours(raw: str) -> set[str]:
    """The non-grey colours in a capture with escapes (``tmux capture-pane -e``): 256-colour
    indices off the grey ramp and cube diagonal, and 24-bit colours with r, g, b not all equal."""
    greys_256 = {0, 7, 8, 15, 16, 59, 102, 145, 188, 231, *range(232, 256)}
    found: set[str] = set()
    for params in re.findall(r"\x1b\[([0-9;]*)m", raw):
        p = [int(x) for x in params.split(";") if x.isdigit()]
        i = 0
        while i < len(p):
            if p[i] in (38, 48) and i + 2 < len(p) and p[i + 1] == 5:
                if p[i + 2] not in greys_256:
                    found.add(f"256:{p[i + 2]}")
                i += 3
            elif p[i] in (38, 48) and i + 4 < len(p) and p[i + 1] == 2:
                if len({p[i + 2], p[i + 3], p[i + 4]}) > 1:
                    found.add(f"rgb:{p[i + 2]},{p[i + 3]},{p[i + 4]}")
                i += 5
            else:
                if 31 <= p[i] <= 36 or 41 <= p[i] <= 46 or 91 <= p[i] <= 96 or 101 <= p[i] <= 106:
                    found.add(f"ansi:{p[i]}")
                i += 1
    return found


def wait_service(
    sock: Path, pred: Callable[[dict[str, Any]], bool], what: str, timeout_s: float = 20.0
) -> dict:
    deadline = time.monotonic() + timeout_s
    s: dict[str, Any] = {}
    while time.monotonic() < deadline:
        s = status(sock)
        if pred(s):
            return s
        time.sleep(0.1)
    raise AssertionError(
        f"the service never showed {what}: state {s.get('state')!r} {s.get('state_reason')!r}"
    )


def exercise_over(s: dict[str, Any]) -> bool:
    ex = s["exercise"]
    return not ex["running"] and not ex["paused"] and ex["elapsed_s"] == 0


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(600)  # the report child runs niced: minutes on a machine at load 10
# Two runs cover both sizes and both colour modes (the full 2x2 product cost 25 s more of CI and
# found nothing the pairs do not: size and colour are independent in the layout code).
@pytest.mark.parametrize(
    ("size", "no_color"), [((80, 24), False), ((120, 40), True)], ids=["colour-80x24", "NO_COLOR-120x40"]
)
def test_every_key_and_dialog_in_a_real_terminal(demo: Any, size: tuple[int, int], no_color: bool) -> None:
    if any(p.poll() is not None for p in demo.procs):  # an earlier run's demo ended: its failure is reported
        demo.start()  # there; this run still tests the UI on a live one
    sock = demo.sock
    keep = Path(os.environ["HIL_TMUX_CAPTURE_DIR"]) if os.environ.get("HIL_TMUX_CAPTURE_DIR") else None
    with ControlClient(sock) as c:  # a known start: no e-stop latched, no exercise, no session
        for cmd in ("ack_fault", "end_session"):
            c.request(cmd)
        TOOL.ensure_stopped(c)
    wait_service(sock, exercise_over, "no exercise")
    pane = Pane(sock, *size, no_color, keep)
    try:
        main = pane.wait(
            lambda t: "LINK OK" in t and "arm weight" in t and re.search(r"flexion [+-]\d", t) is not None,
            "live data",
        )
        check_capture(main, *size)
        pane.save("clinician", main)
        hues = chromatic_colours(pane.capture(escapes=True))
        if no_color:  # textual's NO_COLOR is monochrome: greys only, the meaning is in the words
            assert not hues, f"NO_COLOR: the dashboard still sends colours {sorted(hues)[:8]}"
        else:
            assert hues, "no colour at all in a colour terminal"
        # v: the engineer view, and back
        pane.keys("v")
        eng = pane.wait(
            lambda t: "J_H" in t and "LOOP" in t and "BUS" in t and "[v] clinician view" in t,
            "the engineer view (and its key to go back)",
        )
        pane.save("engineer", eng)
        pane.keys("v")
        pane.wait(lambda t: "arm weight" in t and "[v] engineer view" in t, "the clinician view again")
        # n: new session dialog (patient ID; the therapist is optional)
        pane.keys("n")
        pane.wait(lambda t: "Start a session" in t and "F1 = E-STOP" in t, "the session dialog")
        pane.type("P0042")
        pane.keys("Enter")
        got = pane.wait(
            lambda t: (
                "patient P0042" in t
                or "REFUSED start session" in " ".join(t.split())
                or "treated with this robot before" in " ".join(t.split())
            ),
            "the session's patient on screen, or the returning patient's confirmation",
        )
        if "treated with this robot before" in " ".join(got.split()):
            # an earlier walk on this demo ended a session for P0042: its history is confirmed
            pane.save("dialog-confirm-patient", got)
            pane.keys("y")
            got = pane.wait(
                lambda t: "patient P0042" in t or "REFUSED start session" in " ".join(t.split()),
                "the session's patient on screen after the confirmation",
            )
        assert "REFUSED" not in got, got
        assert (status(sock).get("session") or {}).get("patient_id") == "P0042"
        # e: the exercise's kind by number, then its set-up in degrees of flexion; Esc cancels
        pane.keys("e")
        kinds = pane.wait(lambda t: "choose the kind" in t, "the exercise kinds")
        pane.save("dialog-exercise-kind", kinds)
        pane.keys("1")
        dlg = pane.wait(lambda t: "Exercise set-up" in t and "flexion from [°]" in t, "the exercise dialog")
        pane.save("dialog-exercise", dlg)
        pane.keys("Escape")
        pane.wait(lambda t: "Exercise set-up" not in t, "the dialog closed")
        time.sleep(0.5)
        # g: 150 % is refused in the dialog as "allowed: 0-100 %"; nothing is sent
        level = status(sock)["support_level"]
        pane.keys("g")
        pane.wait(lambda t: "Gravity support level" in t, "the support dialog")
        pane.type("150")
        pane.keys("Enter")
        pane.wait(lambda t: "allowed: 0-100 %" in t, "the refusal in %")
        assert status(sock)["support_level"] == level
        pane.keys("Escape")
        pane.wait(lambda t: "Gravity support level" not in t, "the dialog closed")
        time.sleep(0.5)  # a key right after ESC reads as Alt+key in a terminal
        # o: a note holding a space; SPACE types it, F1 inside that field is the e-stop
        pane.keys("s")
        wait_service(sock, lambda s: s["exercise"]["running"], "the exercise running")
        pane.keys("o")
        pane.wait(lambda t: "Session note" in t, "the note dialog")
        pane.keys("P", "Space", "T")  # key by key: SPACE itself is the point
        note = pane.wait(lambda t: "P T" in t, "the note with its space")
        pane.save("dialog-note", note)
        assert status(sock)["state"].upper() == "EXERCISING", "SPACE in a text field must not e-stop"
        pane.keys("F1")
        wait_service(
            sock, lambda s: s["state"].upper() == "ESTOP", "ESTOP from F1 in the text field", timeout_s=5
        )
        pane.wait(lambda t: "ESTOP" in t and "Session note" not in t, "ESTOP on screen, the dialog closed")
        pane.wait(lambda t: "(last exercise)" in t, "the repetition count kept after the e-stop")
        # a: acknowledge
        pane.keys("a")
        wait_service(sock, lambda s: s["state"].upper() != "ESTOP", "ESTOP acknowledged")
        # SPACE on the main screen (no text field) is an e-stop as well; then acknowledge again
        pane.keys("Space")
        wait_service(sock, lambda s: s["state"].upper() == "ESTOP", "ESTOP from SPACE", timeout_s=5)
        pane.keys("a")
        wait_service(sock, lambda s: s["state"].upper() != "ESTOP", "ESTOP acknowledged")
        # r: pain 0-10 (11 refused in the dialog), then 3 is recorded
        pane.keys("r")
        pane.wait(lambda t: "Patient-reported pain" in t, "the pain dialog")
        pane.type("11")
        pane.keys("Enter")
        pane.wait(lambda t: "allowed: 0-10" in t, "the pain refusal")
        pane.type("3")
        pane.keys("Enter")
        pane.wait(lambda t: "PAIN recorded: 3 / 10" in t, "the pain recorded")
        # s p t: start, pause, stop (a running exercise stops without a question)
        pane.keys("s")
        wait_service(sock, lambda s: s["exercise"]["running"], "running")
        pane.keys("p")
        wait_service(sock, lambda s: s["exercise"]["paused"], "paused")
        # m while the exercise runs (paused counts) asks first; n keeps the session
        pane.keys("m")
        pane.wait(lambda t: "still RUNNING" in t and "[y] yes" in t, "the end-session question")
        pane.keys("n")
        pane.wait(lambda t: "CANCELLED end session" in t, "the cancel")
        assert (status(sock).get("session") or {}).get("patient_id") == "P0042"
        pane.keys("t")
        wait_service(sock, exercise_over, "the exercise over")
        wait_service(sock, lambda s: s["state"].upper() == "HOLDING", "holding")
        # t with no exercise lowers the arm and switches the drive off: it asks; n keeps holding
        pane.keys("t")
        ask = pane.wait(lambda t: "LOWERS THE ARM" in t, "the lower-the-arm question")
        pane.save("dialog-confirm", ask)
        pane.keys("n")
        time.sleep(0.5)
        assert status(sock)["state"].upper() == "HOLDING"
        # m: end the session; the service writes the report and the path shows
        pane.keys("m")
        pane.wait(lambda t: "REPORT ready" in " ".join(t.split()), "the report ready", timeout_s=300)
        # w: the report's PDF (its path shown; opened with xdg-open where there is a desktop)
        pane.keys("w")
        pane.wait(lambda t: "report.pdf" in "".join(t.split()), "the report's path")
        # h: the history keeps every event, refusal and report path
        pane.keys("h")
        hist = pane.wait(
            lambda t: "MESSAGE HISTORY" in t and "report.pdf" in "".join(t.split()),
            "the history, newest at the bottom (the wrapped report path)",
        )
        pane.save("history", hist)
        pane.keys("Home")  # the oldest: nothing was dropped
        pane.wait(lambda t: "LINK connected" in t and "E-STOP sent" in t, "the oldest messages")
        pane.keys("Escape")
        pane.wait(lambda t: "MESSAGE HISTORY" not in t, "back from the history")
        time.sleep(0.5)
        # q: quit; the service keeps running
        pane.keys("q")
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and pane.tm("list-sessions", check=False).strip():
            time.sleep(0.2)
        assert not pane.tm("list-sessions", check=False).strip(), "the dashboard did not quit"
        assert status(sock)["state"]
    finally:
        pane.close()
