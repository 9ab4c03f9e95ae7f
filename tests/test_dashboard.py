"""The clinician's dashboard, headless (``App.run_test(size=(80, 24))`` + Pilot), against a REAL
running demo service (``hil demo --socket PATH``: simulated drive + service as separate
processes), never a mock of it. A second :class:`hil.service.control.ControlClient` checks that the keys
changed the service's state.

The link's failure paths (nothing listening, a peer that accepts and then says nothing, a peer
that sends garbage or an over-long line) are tested against real sockets too: those peers are
the misbehaving services the link must survive, not stand-ins for the real one.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from rigs import load_tool

from hil.clinical import anatomical_zero_rad, has_engineering_words
from hil.dashboard.client import LinkPhase, NotConnectedError, ServiceLink, ServiceProtocolError
from hil.service.control import ControlClient

pytestmark = pytest.mark.timeout(240)

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------------------------------------
# the real demo service
# ------------------------------------------------------------------------------------------------


def short_socket_path() -> Path:
    """A fresh socket path short enough for AF_UNIX (108 bytes)."""
    d = Path("/tmp") / f"hil-dash-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    d.mkdir(mode=0o700)
    return d / "control.sock"


DEMO_ARGS: tuple[str, ...] = tuple(os.environ.get("HIL_DASHBOARD_DEMO_ARGS", "").split())


#: Lockstep (the drive steps its physics per SYNC): a loaded shared machine cannot make the loop
#: miss deadlines and trip heartbeat faults in the middle of a UI test. HIL_DASHBOARD_REALTIME=1
#: runs the same tests in real time.
LOCKSTEP = os.environ.get("HIL_DASHBOARD_REALTIME", "") != "1"


#: The UI is under test here, not the watchdogs: a machine shared by many (load 10 on 2 cores)
#: stalls the lockstep demo past its 0.25 s drive heartbeat and 0.5 s TPDO limits and ends it.
UI_TEST_WATCHDOGS = {"drive": {"drive_heartbeat_timeout_s": 3.0}, "service": {"lockstep_timeout_s": 3.0}}


#: ``tools/dashboard_load.py`` holds :class:`ServiceUnderTest` (shared with the benchmark).
TOOL: Any = load_tool("dashboard_load")


@pytest.fixture
def demo(tmp_path: Path) -> Iterator[Any]:
    """The real service + simulated drive (``hil demo`` or ``hil run`` + ``hil sim-drive``).
    Skips ONLY when those modules are not in the tree; one that exists but fails is a failure."""
    reason = TOOL.service_missing_reason()
    if reason:
        pytest.skip(reason)
    svc = TOOL.ServiceUnderTest(
        short_socket_path(), tmp_path, DEMO_ARGS, lockstep=LOCKSTEP, overrides=UI_TEST_WATCHDOGS
    ).start()
    try:
        yield svc
    finally:
        svc.stop()


def flat(text: str) -> str:
    """Whitespace-normalised text (the message area wraps long reasons)."""
    return " ".join(text.split())


def status(sock: Path) -> dict[str, Any]:
    """One snapshot through a second, independent client (hil.service.control_client.ControlClient)."""
    with ControlClient(sock, timeout_s=5.0) as c:
        r = c.request("get_status")
    assert r["ok"], r
    return r["data"]


def wait_status(
    sock: Path, pred: Callable[[dict[str, Any]], bool], what: str, timeout_s: float = 15.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    s: dict[str, Any] = {}
    while time.monotonic() < deadline:
        s = status(sock)
        if pred(s):
            return s
        time.sleep(0.1)
    raise AssertionError(
        f"service never showed {what}; last state {s.get('state')!r} "
        f"reason {s.get('state_reason')!r} exercise {s.get('exercise')!r}"
    )


async def until(pilot: Any, pred: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        await pilot.pause(0.1)
    app = pilot.app
    raise AssertionError(f"dashboard never showed {what}; view: {app.view_text!r}")


def make_app(sock: Path, tmp_path: Path, **kw: Any):
    from hil.dashboard.app import DashboardApp

    return DashboardApp(sock, **kw)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# ------------------------------------------------------------------------------------------------
# against the real demo
# ------------------------------------------------------------------------------------------------


@pytest.mark.multiprocess
@pytest.mark.slow
def test_live_numbers_change_and_both_views_fill(demo: Any, tmp_path: Path) -> None:
    app = make_app(demo.sock, tmp_path)

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "LINK OK" in app.view_text.get("top", ""), "LINK OK")
            await until(
                pilot, lambda: "arm weight" in app.view_text.get("estimates", ""), "clinician estimate"
            )
            first = dict(app.view_text)
            await pilot.press("s")
            await until(
                pilot,
                lambda: app.view_text.get("plot") != first.get("plot"),
                "changing angle",
            )
            await pilot.pause(1.0)
            v = app.view_text
            snap = app.link.latest_snapshot()[1]
            # the clinician view (default): plain words, clinical units, one estimate
            assert snap["state"].upper() in v["state"] and "why:" in v["state"]
            assert "flexion" in v["plot"] and "°" in v["plot"]
            assert re.search(r"^ *[+-]\d+°\|", v["plot"], re.M), "the plot's y axis has no unit"
            assert (
                "repetitions" in v["exercise"] and "range achieved" in v["exercise"] and "°" in v["exercise"]
            )
            assert "s each" in v["exercise"]
            for words in (
                "GRAVITY SUPPORT",
                "%",
                "arm weight (gravity torque)",
                "forearm inertia",
                "■",
            ):
                assert words in v["estimates"], words
            clinician = " ".join(v[k] for k in ("top", "state", "exercise", "estimates", "plot", "messages"))
            for jargon in ("J_H", "mgr_H", "kalman", "e-0", "jitter", "sw 0x", "ignored", "_rad"):
                assert jargon not in clinician, jargon
            assert not has_engineering_words(clinician), has_engineering_words(clinician)
            # the angles are elbow flexion: the demo's exercise (robot -0.1..0.7 rad) is 84°..130°
            zero = anatomical_zero_rad(snap)
            ex = snap["exercise"]
            want = f"{math.degrees(ex['rom_min_rad'] - zero):.0f}° - {math.degrees(ex['rom_max_rad'] - zero):.0f}°"
            assert want in v["exercise"], (want, v["exercise"])
            # the engineer view, a key away: everything
            await pilot.press("v")
            await pilot.pause(0.3)
            v = app.view_text
            assert "LOOP" in v["loop"] and "missed" in v["loop"]
            assert "BUS" in v["bus"] and "heartbeat" in v["bus"]
            for name in snap["estimates"]:
                assert name[:6] in v["estimates"]
            assert "SUPPORT" in v["estimates"] and "%" in v["estimates"]
            assert "reps" in v["exercise"] and "ROM" in v["exercise"]
            t_shown = float(v["top"].split(" t ")[1].split(" s")[0])
            assert abs(t_shown - app.link.latest_snapshot()[1]["t_s"]) < 1.0
            await pilot.press("v")
            await pilot.pause(0.3)
            assert "arm weight" in app.view_text["estimates"]

    run(body())


@pytest.mark.multiprocess
@pytest.mark.slow
def test_keys_send_the_right_commands_in_clinical_units(demo: Any, tmp_path: Path) -> None:
    app = make_app(demo.sock, tmp_path)

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "LINK OK" in app.view_text.get("top", ""), "LINK OK")
            with ControlClient(demo.sock) as c:  # hil demo autostarts the exercise: stop it first
                TOOL.ensure_stopped(c)
            # set-up dialog: the kind (1 = passive), then the range in degrees of flexion (from,
            # to), time per repetition, repetitions; the dialog shows the robot's allowed range
            await pilot.press("e")
            await pilot.pause(0.2)
            assert type(app.screen).__name__ == "ChoiceDialog"
            await pilot.press("1")
            await pilot.pause(0.2)
            dialog = app.screen
            snap = status(demo.sock)
            zero, lim = anatomical_zero_rad(snap), snap["limits"]
            lo, hi = (f"{math.degrees(lim[k] - zero):.0f}°" for k in ("rom_min_rad", "rom_max_rad"))
            assert f"allowed {lo} to {hi} of flexion" in str(dialog.query_one("#dialog-title").render())
            # a range beyond the robot's and a repetition too fast are refused in the dialog
            for field, value in (
                ("from_deg", "40"),
                ("to_deg", "100"),
                ("period_s", "3"),
                ("repetitions", "7"),
            ):
                dialog.query_one(f"#field-{field}").value = value
            await pilot.press("enter")
            await pilot.pause(0.2)
            assert f"refused (allowed: {lo[:-1]}-{hi})" in str(dialog.query_one("#dialog-error").render())
            dialog.query_one("#field-from_deg").value = "60"
            dialog.query_one("#field-period_s").value = "0.5"
            await pilot.press("enter")
            await pilot.pause(0.2)
            assert "too fast for this range" in str(dialog.query_one("#dialog-error").render())
            assert not any(o.cmd == "set_exercise" for o in app.outcomes)
            for field, value in (
                ("from_deg", "60"),
                ("to_deg", "100"),
                ("period_s", "3"),
                ("repetitions", "7"),
            ):
                dialog.query_one(f"#field-{field}").value = value
            await pilot.press("enter")
            s = wait_status(demo.sock, lambda s: s["exercise"]["rep_planned"] == 7, "7 repetitions planned")
            assert s["exercise"]["amplitude_rad"] == pytest.approx(math.radians(20.0))
            # flexion 80° is the robot's -10° with the default anatomical zero (-90°)
            assert s["exercise"]["centre_rad"] == pytest.approx(math.radians(80.0) + anatomical_zero_rad(s))
            assert s["exercise"]["period_s"] == pytest.approx(3.0)
            echo = [m for m in app.history if "-> set exercise" in m][-1]
            assert "flexion 60° to 100°" in echo and "rad" not in echo
            # support level dialog, in %
            await pilot.press("g")
            await pilot.pause(0.2)
            app.screen.query_one("#field-level_pct").value = "40"
            await pilot.press("enter")
            wait_status(demo.sock, lambda s: abs(s["support_level"] - 0.4) < 1e-9, "support 40 %")
            # start, pause, stop (a running exercise stops without a question: the arm is held)
            await pilot.press("s")
            wait_status(
                demo.sock, lambda s: s["exercise"]["running"] and not s["exercise"]["paused"], "running"
            )
            await pilot.press("p")
            wait_status(demo.sock, lambda s: s["exercise"]["paused"], "paused")
            await pilot.press("t")
            wait_status(
                demo.sock, lambda s: not s["exercise"]["running"] and not s["exercise"]["paused"], "stopped"
            )
            await until(
                pilot, lambda: sum(1 for o in app.outcomes if o.reply and o.reply.ok) >= 5, "5 OK replies"
            )
            sent = [o.cmd for o in app.outcomes]
            assert sent[:5] == [
                "set_exercise",
                "set_support",
                "start_exercise",
                "pause_exercise",
                "stop_exercise",
            ]
            s = wait_status(demo.sock, lambda s: s["state"].upper() == "HOLDING", "holding")
            # t with no exercise lowers the arm and switches the drive off: it asks; n keeps holding
            await pilot.press("t")
            await pilot.pause(0.3)
            assert type(app.screen).__name__ == "ConfirmDialog"
            await pilot.press("n")
            await pilot.pause(1.0)
            assert status(demo.sock)["state"].upper() == "HOLDING"
            assert [o.cmd for o in app.outcomes].count("stop_exercise") == 1
            await pilot.press("t")
            await pilot.pause(0.3)
            await pilot.press("y")
            wait_status(demo.sock, lambda s: s["state"].upper() in ("STOPPING", "IDLE"), "lowering")

    run(body())


@pytest.mark.multiprocess
@pytest.mark.slow
def test_estop_key_works_in_a_text_field_holding_a_space(demo: Any, tmp_path: Path) -> None:
    app = make_app(demo.sock, tmp_path)

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "LINK OK" in app.view_text.get("top", ""), "LINK OK")
            await pilot.press("s")
            wait_status(demo.sock, lambda s: s["exercise"]["running"], "running")
            # 150 % support is refused in the clinician's unit, in the dialog; nothing is sent
            await pilot.press("g")
            await pilot.pause(0.2)
            app.screen.query_one("#field-level_pct").value = "150"
            await pilot.press("enter")
            await pilot.pause(0.2)
            err = str(app.screen.query_one("#dialog-error").render())
            assert "allowed: 0-100 %" in err and "150" in err
            assert not any(o.cmd == "set_support" for o in app.outcomes)
            await pilot.press("escape")
            # a note holding spaces: SPACE types a space, it is NOT an e-stop in a text field
            await pilot.press("o")
            await pilot.pause(0.2)
            for ch in "P T":
                await pilot.press("space" if ch == " " else ch)
            await pilot.pause(0.5)
            assert app.screen.query_one("#field-text").value == "P T"
            assert status(demo.sock)["state"].upper() == "EXERCISING"
            assert not any(o.cmd == "estop" for o in app.outcomes)
            # F1 inside that text field is the e-stop
            await pilot.press("f1")
            wait_status(demo.sock, lambda s: s["state"].upper() == "ESTOP", "ESTOP", timeout_s=5.0)
            await until(pilot, lambda: "ESTOP" in app.view_text.get("state", ""), "ESTOP on screen")
            assert len(app.screen_stack) == 1, "the e-stop closes the dialog so the state is in view"
            # the repetition counter survives the e-stop
            await until(pilot, lambda: "(last exercise)" in app.view_text.get("exercise", ""), "last reps")
            # the supervisor refuses a start while in ESTOP, with its reason
            await pilot.press("s")
            await until(
                pilot, lambda: "REFUSED start exercise" in app.view_text.get("messages", ""), "refused start"
            )
            reason = [o for o in app.outcomes if o.cmd == "start_exercise"][-1].reply.reason
            assert reason and flat(reason) in flat(" ".join(app.history))
            await pilot.press("a")
            wait_status(demo.sock, lambda s: s["state"].upper() != "ESTOP", "leaving ESTOP after ack")
            # SPACE on the main screen (no text field there) is an e-stop too
            await pilot.press("space")
            wait_status(demo.sock, lambda s: s["state"].upper() == "ESTOP", "ESTOP by SPACE", timeout_s=5.0)
            # every message is kept in the history pane
            await pilot.press("h")
            await pilot.pause(0.3)
            assert type(app.screen).__name__ == "HistoryScreen"
            log_lines = "\n".join(app.screen.lines)
            assert "REFUSED start exercise" in log_lines and "E-STOP sent" in log_lines
            await pilot.press("f1")  # the e-stop from the history screen as well
            await pilot.pause(0.3)
            assert len(app.screen_stack) == 1

    run(body())


@pytest.mark.multiprocess
@pytest.mark.slow
def test_connection_loss_shows_the_last_known_state_and_reconnect_works(demo: Any, tmp_path: Path) -> None:
    app = make_app(demo.sock, tmp_path)

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "LINK OK" in app.view_text.get("top", ""), "LINK OK")
            await until(pilot, lambda: "no data" not in app.view_text.get("state", "no data"), "a state")
            # the demo's autostart passes ENABLING and HOLDING (the plausibility check) within a
            # second: wait for its long EXERCISING state, so the state shown cannot change between
            # reading it and the kill
            await until(
                pilot, lambda: "EXERCISING" in app.view_text.get("state", ""), "EXERCISING", timeout_s=20
            )
            state_before = app.view_text["state"].split("why:")[0].split()[1]
            demo.kill()
            await until(pilot, lambda: "LINK LOST" in app.view_text.get("top", ""), "LINK LOST", timeout_s=10)
            assert "NOT LIVE" in app.view_text["state"] and "LAST KNOWN" in app.view_text["state"]
            assert "STALE" in app.view_text["plot"]
            assert state_before in app.view_text["state"]
            assert "is rehab-hil.service running?" in app.view_text["top"]
            assert all(len(line) <= 80 for line in app.view_text["top"].split("\n"))
            # an e-stop that cannot be delivered says so, loudly
            await pilot.press("f1")
            await until(
                pilot, lambda: "NOT DELIVERED E-STOP" in app.view_text.get("messages", ""), "not delivered"
            )
            assert "HARDWARE E-STOP" in app.view_text["messages"]
            demo.start()
            await until(
                pilot,
                lambda: (
                    "LINK OK" in app.view_text.get("top", "")
                    and "reconnected" in app.view_text.get("top", "")
                ),
                "reconnected",
                timeout_s=30,
            )
            seq0 = app.link.latest_snapshot()[0]
            await until(pilot, lambda: app.link.latest_snapshot()[0] > seq0 + 5, "snapshots after reconnect")
            assert "NOT LIVE" not in app.view_text["state"]
            await pilot.press("s")
            wait_status(demo.sock, lambda s: s["exercise"]["running"], "running after reconnect")

    run(body())


def test_lost_link_state_is_the_last_event_not_a_stale_snapshot(tmp_path: Path) -> None:
    """The last snapshot said STOPPING, then the IDLE event came, then the link died: the
    dashboard shows IDLE as the last known state (it showed STOPPING)."""
    from hil.dashboard.client import LinkStatus, ServiceEvent

    class FakeLink:  # a link that is down, holding what a real one held (only the UI logic is tested)
        on_snapshot = None

        def __init__(self) -> None:
            self.status = LinkStatus(LinkPhase.LOST, "/x", time.monotonic(), 1, 1, "connection lost: closed")
            self.items = [
                ServiceEvent(
                    {
                        "type": "event",
                        "kind": "transition",
                        "from": "stopping",
                        "to": "idle",
                        "reason": "drive disabled",
                        "t_s": 3.0,
                    }
                )
            ]

        def latest_snapshot(self) -> tuple[int, dict]:
            return 7, {"state": "stopping", "state_reason": "stop requested", "t_s": 2.9}

        def drain(self) -> list:
            items, self.items = self.items, []
            return items

        def start(self) -> None: ...
        def close(self) -> None: ...
        def send(self, *a: Any, **k: Any) -> None: ...

    app = make_app(Path("/x"), tmp_path, link=FakeLink())

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause(0.3)
            st = app.view_text["state"]
            assert "IDLE" in st and "STOPPING" not in st and "LAST KNOWN" in st, st

    run(body())


def test_no_service_error_is_readable_with_the_hint_in_80_columns(tmp_path: Path) -> None:
    sock = short_socket_path()
    app = make_app(sock, tmp_path)

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(
                pilot, lambda: "No such file" in app.view_text.get("top", ""), "the error", timeout_s=10
            )
            top = app.view_text["top"]
            assert "NO CONNECTION" in top and "is rehab-hil.service running?" in top
            assert all(len(line) <= 80 for line in top.split("\n"))
            assert "…" not in top, "the error is cut"

    run(body())


@pytest.mark.multiprocess
@pytest.mark.slow
def test_session_notes_and_the_service_made_report(demo: Any, tmp_path: Path) -> None:
    # a session starts with the exercise stopped and over (not ramping down: elapsed_s is 0 then);
    # hil demo starts its exercise by itself, so stop until it stays stopped
    for _ in range(5):
        with ControlClient(demo.sock) as c:
            TOOL.ensure_stopped(c)
        time.sleep(1.0)
        s = status(demo.sock)
        if not s["exercise"]["running"] and not s["exercise"]["paused"] and s["exercise"]["elapsed_s"] == 0:
            break
    wait_status(demo.sock, lambda s: not s["exercise"]["running"] and s["exercise"]["elapsed_s"] == 0, "over")
    app = make_app(demo.sock, tmp_path, patient_id="P0042")

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await until(
                pilot, lambda: any(o.cmd == "start_session" for o in app.outcomes), "start_session sent"
            )
            assert app.outcomes[0].reply is not None and app.outcomes[0].reply.ok, list(app.messages)
            wait_status(
                demo.sock, lambda s: (s.get("session") or {}).get("patient_id") == "P0042", "session P0042"
            )
            await until(pilot, lambda: "P0042" in app.view_text.get("top", ""), "patient on screen")
            # note and pain through their dialogs
            await pilot.press("o")
            await pilot.pause(0.2)
            app.screen.query_one("#field-text").value = "tolerated well, no spasm"
            await pilot.press("enter")
            await pilot.press("r")
            await pilot.pause(0.2)
            app.screen.query_one("#field-level").value = "11"
            await pilot.press("enter")
            await pilot.pause(0.2)
            assert "allowed: 0-10" in str(app.screen.query_one("#dialog-error").render())
            app.screen.query_one("#field-level").value = "2"
            await pilot.press("enter")
            await until(pilot, lambda: "PAIN recorded: 2 / 10" in " ".join(app.history), "pain event")
            await pilot.press("s")
            wait_status(demo.sock, lambda s: s["exercise"]["running"], "running")
            await pilot.pause(3.0)
            # m while the exercise runs asks first; n keeps the session
            await pilot.press("m")
            await pilot.pause(0.3)
            assert type(app.screen).__name__ == "ConfirmDialog"
            await pilot.press("n")
            await pilot.pause(0.5)
            assert (status(demo.sock).get("session") or {}).get("patient_id") == "P0042"
            await pilot.press("m")
            await pilot.pause(0.3)
            await pilot.press("y")
            wait_status(demo.sock, lambda s: not (s.get("session") or {}).get("patient_id"), "session ended")
            await until(pilot, lambda: bool(app.reports), "report event", timeout_s=90)
            html = next(p for p in app.reports if p.suffix == ".html")
            assert html.is_relative_to(demo.work / "data" / "reports" / "P0042")
            text = html.read_text()
            assert "tolerated well, no spasm" in text and "pain 2 / 10" in text
            assert any("REPORT ready" in m and str(html) in m for m in app.history)
            # the ID was sent once (the --patient auto-session and nothing else)
            assert [o.cmd for o in app.outcomes].count("start_session") == 1
            # a new session through the dialog: sent once; a refused (non-pseudonymous) ID shows why
            await pilot.press("n")
            await pilot.pause(0.2)
            app.screen.query_one("#field-patient_id").value = "Maria Meier"
            await pilot.press("enter")
            await until(
                pilot, lambda: "REFUSED start session" in app.view_text.get("messages", ""), "refused ID"
            )
            await pilot.pause(1.0)
            assert [o.cmd for o in app.outcomes].count("start_session") == 2

    run(body())


# ------------------------------------------------------------------------------------------------
# the link's failure paths (no service needed)
# ------------------------------------------------------------------------------------------------


def wait_for(pred: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_link_without_a_service_reports_lost_and_refuses_to_queue(tmp_path: Path) -> None:
    sock = short_socket_path()
    with ServiceLink(sock, retry_min_s=0.05, retry_max_s=0.1) as link:
        wait_for(lambda: link.status.phase == LinkPhase.LOST and link.status.attempts >= 2, "LOST, retrying")
        assert str(sock) in link.status.last_error
        fut = link.send("estop")
        with pytest.raises(NotConnectedError, match="not connected"):
            fut.result(timeout=1.0)
        outcomes = [i for i in link.drain() if type(i).__name__ == "CommandOutcome"]
        assert outcomes and outcomes[-1].cmd == "estop" and outcomes[-1].reply is None
    assert link.status.phase == LinkPhase.CLOSED


class SilentPeer:
    """A real Unix-socket peer that accepts and then misbehaves as told (the hung/garbled service)."""

    def __init__(self, path: Path, behaviour: str) -> None:
        self.path = path
        self.behaviour = behaviour
        self.srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.srv.bind(str(path))
        self.srv.listen()
        self.srv.settimeout(0.2)
        self.accepted = 0
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                c, _ = self.srv.accept()
            except OSError:
                continue
            self.accepted += 1
            self._conns.append(c)
            if self.behaviour == "garbage":
                c.sendall(b"this is not json\n")
            elif self.behaviour == "long":
                c.sendall(b"{" + b"x" * (70 * 1024))
            elif self.behaviour == "hangs_after_subscribe":  # answers subscribe, then never a snapshot
                c.settimeout(2.0)
                line = c.recv(4096).split(b"\n")[0]
                req = json.loads(line)
                c.sendall(
                    json.dumps(
                        {"type": "reply", "id": req["id"], "ok": True, "reason": "", "data": {}}
                    ).encode()
                    + b"\n"
                )
            # "silent": read nothing, say nothing

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        for c in self._conns:
            c.close()
        self.srv.close()


@pytest.mark.parametrize(
    "behaviour,expect",
    [
        ("silent", "did not answer subscribe"),
        ("garbage", "not a JSON"),
        ("long", "over 65536 bytes"),
        ("hangs_after_subscribe", "service silent for"),
    ],
)
def test_link_survives_a_misbehaving_service(behaviour: str, expect: str) -> None:
    sock = short_socket_path()
    peer = SilentPeer(sock, behaviour)
    try:
        with ServiceLink(
            sock, reply_timeout_s=0.3, retry_min_s=0.05, stale_after_s=0.3, dead_after_s=1.0
        ) as link:
            wait_for(lambda: peer.accepted >= 2, "a reconnect after the bad connection")
            wait_for(lambda: expect in link.status.last_error, f"error {expect!r}")
            changes = [i.status.phase for i in link.drain() if type(i).__name__ == "LinkChange"]
            assert LinkPhase.CONNECTED in changes and LinkPhase.LOST in changes
            if behaviour == "hangs_after_subscribe":
                assert LinkPhase.SILENT in changes
    finally:
        peer.close()


def test_link_rejects_unencodable_arguments_without_sending() -> None:
    sock = short_socket_path()
    peer = SilentPeer(sock, "silent")
    try:
        with ServiceLink(sock, reply_timeout_s=5.0) as link:
            wait_for(lambda: link.status.phase == LinkPhase.CONNECTED, "connected")
            with pytest.raises(ServiceProtocolError, match="cannot be sent"):
                link.send("set_support", {"level": object()}).result(timeout=1.0)
            with pytest.raises(ServiceProtocolError, match="exceeds the line limit"):
                link.send("start_session", {"patient_id": "x" * 70000}).result(timeout=1.0)
    finally:
        peer.close()


def test_a_returning_patient_is_confirmed_before_their_history_is_loaded(tmp_path: Path) -> None:
    """The service refuses to load a stored history until the patient is confirmed (a typo in
    the pseudonym would load another patient's arm): the dashboard asks in plain words, sends
    the confirmation only on ``y``, and on ``n`` sends nothing more."""
    from hil.dashboard.client import CommandOutcome, LinkStatus, Reply

    refusal = (
        "refused: patient P0042 has a stored history (last session ended 2026-12-01T10:00:00+00:00: "
        "J_H 0.0410 kg m^2, m_H g r_H 2.900 Nm, kalman_iv); confirm the patient (confirm_patient_id: P0042)"
    )

    class FakeLink:  # the service's side of start_session, as hil.service.session answers it
        on_snapshot = None

        def __init__(self) -> None:
            self.status = LinkStatus(LinkPhase.CONNECTED, "/x", time.monotonic(), 1, 0, "")
            self.items: list[Any] = []
            self.sent: list[tuple[str, dict]] = []

        def latest_snapshot(self) -> tuple[int, dict]:
            return 1, {"state": "idle", "state_reason": "", "t_s": 1.0, "session": {}}

        def drain(self) -> list:
            items, self.items = self.items, []
            return items

        def start(self) -> None: ...
        def close(self) -> None: ...

        def send(self, cmd: str, args: dict) -> None:
            self.sent.append((cmd, dict(args)))
            ok = cmd != "start_session" or args.get("confirm_patient_id") == args.get("patient_id")
            reply = Reply(len(self.sent), cmd, ok, "" if ok else refusal, {}, 0.001)
            self.items.append(CommandOutcome(cmd, dict(args), reply))

    link = FakeLink()
    app = make_app(Path("/x"), tmp_path, link=link)

    async def new_session(pilot: Any) -> None:
        await pilot.press("n")
        await pilot.pause(0.2)
        app.screen.query_one("#field-patient_id").value = "P0042"
        await pilot.press("enter")
        await until(pilot, lambda: type(app.screen).__name__ == "ConfirmDialog", "the confirmation")

    async def body() -> None:
        async with app.run_test(size=(80, 24)) as pilot:
            await new_session(pilot)
            question = str(app.screen.query_one("#question").render())
            assert "P0042" in question and "2026-12-01" in question and "kg" not in question
            await pilot.press("n")
            await pilot.pause(0.3)
            assert [c for c, _ in link.sent].count("start_session") == 1  # nothing more on "no"
            await new_session(pilot)
            await pilot.press("y")
            await until(pilot, lambda: len(link.sent) == 3, "the confirmed start_session")
            assert link.sent[-1] == ("start_session", {"patient_id": "P0042", "confirm_patient_id": "P0042"})

    run(body())
