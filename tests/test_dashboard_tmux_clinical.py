"""The clinician view in a real terminal (``hil dashboard`` in a private tmux server, 80x24 and
120x40) showing what the exercise CONTRACT adds: the exercise kinds chosen by key with their
parameters, and the therapist's figures from the snapshot's ``interaction`` mapping.

The service side of that contract is another branch's; until it is merged the dashboard is
driven by :class:`ContractPeer`, a control-socket peer in this process that speaks the real
wire protocol (``hil.service.protocol``: subscribe, replies, snapshot lines) and streams
snapshots shaped as the contract says, with the engineer's words in every field that has them
(a ``statusword``, reasons in rad, a TPDO fault), so the test sees that none reaches the
clinician. Every command the dashboard sends is recorded and checked. The live walk against the
real demo service is tests/test_dashboard_tmux.py's.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
import shutil
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_dashboard_tmux import Pane

from hil.clinical import has_engineering_words
from hil.service import protocol

#: The words issue 25 names: none may appear in the clinician view.
FORBIDDEN = re.compile(r"\brad\b|\bNm\b|\bTPDO\b|\bSYNC\b|\bNMT\b|\bstatusword\b", re.IGNORECASE)


def contract_snapshot(
    t_s: float, kind: str, started_at: str, last_exercise: dict[str, Any] | None = None
) -> dict[str, Any]:
    theta = 0.3 + 0.4 * math.sin(2 * math.pi * t_s / 2.0)
    return {
        "t_s": t_s,
        "state": "exercising",
        "state_reason": "drive back in OPERATION ENABLED; holding -0.7001 rad",
        "theta_rad": theta,
        "theta_ref_rad": theta + 0.01,
        "support_level": 0.8,
        "ff_active": True,
        "trusted": True,
        "ff_nm": 2.1,
        "ff_estimator": "kalman_pc",
        "estimates": {
            "kalman_pc": {
                "j_h_kgm2": 0.033,
                "g_h_nm": 2.66,
                "var_j_h": 1e-6,
                "var_g_h": 1e-4,
                "diverged": False,
            }
        },
        "exercise": {
            "running": True,
            "paused": False,
            "rep_done": 3,
            "rep_planned": 10,
            "elapsed_s": 65.0,
            "rom_min_rad": -0.1,
            "rom_max_rad": 0.7,
            "amplitude_rad": 0.4,
            "period_s": 2.0,
            "centre_rad": 0.3,
            "kind": kind,
            "rom_achieved_min_rad": -0.08,
            "rom_achieved_max_rad": 0.69,
        },
        "loop": {"rate_hz": 1000.0, "missed": 0},
        "bus": {"drive_phase": "OPERATION_ENABLED", "statusword": 0x1237, "heartbeat_age_s": 0.01},
        "session": {
            "patient_id": "P0042",
            "started_at": started_at,
            "therapist": "A. Weber",
            "side": "left",
            "pain_first": 4,
            "pain_last": 2,
            "last_exercise": last_exercise,
        },
        "clinical": {"anatomical_zero_rad": -math.pi / 2},
        "limits": {"rom_min_rad": -0.6, "rom_max_rad": 1.3, "max_velocity_rad_s": 4.0},
        "interaction": {
            "kind": kind,
            "patient_torque_nm": 1.2,
            "patient_torque_sigma_nm": 0.1,
            "interaction_limit_nm": 4.0,
            "assist_level": 0.42 if kind == "assisted" else float("nan"),
            "robot_work_share": 0.64,
            "active_rom_rad": [-0.2, 0.6],
            "yielded": False,
            "events": 2,
            "last_event": {
                "kind": "spasm",
                "angle_rad": 0.3,
                "t_s": 12.0,
                "torque_nm": 4.4,
                "text": "spasm 4.4 Nm at 0.30 rad",
            },
            "estimate_phase": "held (patient active)",
        },
    }


class ContractPeer:
    """A control-socket peer streaming contract snapshots; records the commands it gets."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.commands: list[dict[str, Any]] = []
        self.kind = "passive"
        self.last_exercise: dict[str, Any] | None = None
        self.report = path.parent / "reports" / "P0042" / "report.pdf"
        self.started_at = (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=3)).isoformat()
        self._stop = threading.Event()
        self._srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._srv.bind(str(path))
        self._srv.listen(4)
        self._srv.settimeout(0.2)
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._accept = threading.Thread(target=self._run, daemon=True)
        self._accept.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            th = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            th.start()
            self._threads.append(th)

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(0.1)
        buf = protocol.LineBuffer()
        subscribed = False
        next_s = 0.0
        with conn:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    for line in buf.feed(chunk):
                        msg = json.loads(line)
                        self.commands.append(msg)
                        if msg.get("cmd") == "subscribe":
                            subscribed = True
                        if msg.get("cmd") == "set_exercise" and "kind" in msg.get("args", {}):
                            self.kind = msg["args"]["kind"]
                        conn.sendall(protocol.encode_message(protocol.reply_message(msg["id"], True, "")))
                        if msg.get("cmd") == "end_session":  # the service's report, announced
                            ev = protocol.event_message(
                                "report",
                                ok=True,
                                patient_id="P0042",
                                html=str(self.report),
                                pdf=str(self.report),
                            )
                            conn.sendall(protocol.encode_message(ev))
                except TimeoutError:
                    pass
                except OSError:
                    return
                now = time.monotonic()
                if subscribed and now >= next_s:
                    next_s = now + 0.1
                    snap = contract_snapshot(now - self._t0, self.kind, self.started_at, self.last_exercise)
                    try:
                        conn.sendall(protocol.encode_message(protocol.snapshot_message(snap)))
                    except OSError:
                        return

    def sent(self, cmd: str) -> list[dict[str, Any]]:
        return [c.get("args", {}) for c in self.commands if c.get("cmd") == cmd]

    def close(self) -> None:
        self._stop.set()
        self._srv.close()
        self._accept.join(2)
        for th in self._threads:
            th.join(2)


@pytest.fixture
def peer() -> Iterator[ContractPeer]:
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (tools/setup.sh installs it)")
    d = Path("/tmp") / f"hil-peer-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    d.mkdir(mode=0o700)
    p = ContractPeer(d / "control.sock")
    try:
        yield p
    finally:
        p.close()
        shutil.rmtree(d, ignore_errors=True)


def clinician_checks(text: str) -> None:
    bad = FORBIDDEN.findall(text)
    assert not bad, f"engineer's words {bad} in the clinician view:\n{text}"
    assert not has_engineering_words(text), text
    for needle in ("LINK OK", "patient P0042 (left arm)", "therapist A. Weber", "pain 2/10", "flexion"):
        assert needle in text, f"{needle!r} not shown:\n{text}"
    assert re.search(r"session \d+:\d\d", text), f"no session clock:\n{text}"
    # the robot's -0.7001 rad hold is 50 deg of flexion; the state's reason in plain words
    assert "50° flexion" in " ".join(text.split()), text


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("size", [(80, 24), (120, 40)], ids=["80x24", "120x40"])
def test_the_clinician_view_in_clinical_words_with_the_interaction_figures(
    peer: ContractPeer, size: tuple[int, int]
) -> None:
    keep = Path(os.environ["HIL_TMUX_CAPTURE_DIR"]) if os.environ.get("HIL_TMUX_CAPTURE_DIR") else None
    pane = Pane(peer.path, *size, False, keep)
    try:
        text = pane.wait(
            lambda t: "LINK OK" in t and "PATIENT" in t and "robot did" in t, "the contract snapshot"
        )
        pane.save("clinician-interaction", text)
        clinician_checks(text)
        flat = " ".join(text.split())
        assert "moved 79° - 124° (46°)" in flat
        assert "robot did 64 % of the work" in flat
        assert "spasms/obstacles 2" in flat and "107°" in flat
        if size[1] >= 40:  # room for every line of the panel
            assert "Spasm at 107° flexion" in flat and "estimate: arm weight kept" in flat
        # the engineer view has the numbers (and its words), a key away
        pane.keys("v")
        eng = pane.wait(lambda t: "INTERACTION" in t and "sw 0x1237" in t, "the engineer view")
        assert "Nm" in eng
        pane.keys("v")
        pane.wait(lambda t: "PATIENT" in t and "[v] engineer view" in t, "back to the clinician view")
    finally:
        pane.close()


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_each_exercise_kind_is_chosen_by_key_with_its_parameters(peer: ContractPeer) -> None:
    pane = Pane(peer.path, 80, 24, False, None)
    try:
        pane.wait(lambda t: "LINK OK" in t and "PATIENT" in t, "the contract snapshot")
        expected = {
            "1": ("passive", {}),
            "2": ("active", {"interaction_limit_nm": 2.66}),  # 100 % of the arm's 2.66 Nm
            "3": ("assisted", {"assist_max": 0.7, "assist_min": 0.2}),
            "4": ("resistive", {"resist_damping_nms_per_rad": 5.0, "resist_stiffness_nm_per_rad": 10.0}),
        }
        for key, (kind, extra) in expected.items():
            pane.keys("e")
            choice = pane.wait(lambda t: "choose the kind" in t, "the kind choice")
            assert "[3] assisted (the robot helps as much as needed)" in " ".join(choice.split())
            pane.keys(key)
            form = pane.wait(lambda t: "Exercise set-up" in t and "flexion from" in t, f"the {kind} form")
            assert not FORBIDDEN.findall(form), form
            assert "allowed 56° to 164° of flexion" in " ".join(form.split()), form
            # the yield threshold in % of the arm's weight: 4 Nm of a 2.66 Nm arm is 150 %
            assert re.search(r"robot yields above \[% of arm weight\]\s+150", form), form
            if kind == "active":
                pane.keys("Tab", "Tab", "Tab", "Tab")
                pane.type("100")
            if kind == "assisted":
                assert "most assistance [%]" in form and "least assistance [%]" in form
                pane.keys("Tab", "Tab", "Tab", "Tab")  # from, to, period, repetitions
                pane.type("70")
                pane.keys("Tab")
                pane.type("20")
            if kind == "resistive":
                assert "resistance to speed [%]" in form and "spring resistance [%]" in form
                pane.keys("Tab", "Tab", "Tab", "Tab")
                pane.type("25")  # of 20 Nm s/rad
                pane.keys("Tab")
                pane.type("20")  # of 50 Nm/rad
            pane.keys("Enter")
            pane.wait(lambda t: "Exercise set-up" not in t, "the form sent")
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and len(peer.sent("set_exercise")) < int(key):
                time.sleep(0.1)
            args = peer.sent("set_exercise")[-1]
            # passive is what runs already: its kind is not sent (an older service knows passive_rom)
            assert args.get("kind") == (None if kind == "passive" else kind), args
            # the planned range (flexion 84..130 deg) kept: the robot's -0.1..0.7 rad
            assert args["centre_rad"] == pytest.approx(0.3, abs=0.01)
            assert args["amplitude_rad"] == pytest.approx(0.4, abs=0.01)
            for name, value in extra.items():
                assert args[name] == pytest.approx(value), (name, args)
            if kind != "active":  # the threshold left as it was is not sent
                assert "interaction_limit_nm" not in args, args
            time.sleep(0.5)
        # a range the robot does not allow is refused in the form; nothing is sent
        n = len(peer.sent("set_exercise"))
        pane.keys("e")
        pane.wait(lambda t: "choose the kind" in t, "the kind choice")
        pane.keys("1")
        pane.wait(lambda t: "flexion from" in t, "the form")
        pane.type("20")
        pane.keys("Enter")
        pane.wait(lambda t: "refused (allowed: 56-164°)" in " ".join(t.split()), "the refusal in degrees")
        pane.keys("Escape")
        time.sleep(0.5)
        assert len(peer.sent("set_exercise")) == n
    finally:
        pane.close()


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_new_session_proposes_the_patients_last_exercise(peer: ContractPeer) -> None:
    # the patient's last session: assisted, flexion 70..120 deg (the robot's -20..+30 deg)
    peer.last_exercise = {
        "kind": "assisted",
        "rom_min_rad": math.radians(-20.0),
        "rom_max_rad": math.radians(30.0),
        "period_s": 3.0,
        "repetitions": 12,
        "assist_max": 0.6,
        "assist_min": 0.1,
    }
    pane = Pane(peer.path, 80, 24, False, None)
    try:
        text = pane.wait(lambda t: "PROPOSED" in t, "the proposal")
        flat = " ".join(text.split())
        assert "assisted, 70° - 120° flexion, 12 repetitions" in flat, flat
        pane.keys("e")
        pane.wait(lambda t: "choose the kind" in t, "the kind choice")
        pane.keys("3")
        form = pane.wait(lambda t: "most assistance" in t, "the assisted form, filled in")
        assert re.search(r"flexion from \[°\]\s+70\b", form) and re.search(
            r"flexion to \[°\]\s+120\b", form
        ), form
        assert re.search(r"most assistance \[%\]\s+60\b", form), form
        pane.keys("Enter")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not peer.sent("set_exercise"):
            time.sleep(0.1)
        args = peer.sent("set_exercise")[-1]
        assert args["kind"] == "assisted" and args["repetitions"] == 12 and args["period_s"] == 3.0
        assert args["centre_rad"] == pytest.approx(math.radians(5.0), abs=1e-6)
        assert args["amplitude_rad"] == pytest.approx(math.radians(25.0), abs=1e-6)
        assert (args["assist_max"], args["assist_min"]) == (pytest.approx(0.6), pytest.approx(0.1))
    finally:
        pane.close()


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_clinician_view_in_the_sites_language(peer: ContractPeer) -> None:
    peer.kind = "assisted"
    pane = Pane(peer.path, 80, 24, False, None, env="HIL_LANGUAGE=de")
    try:
        text = pane.wait(lambda t: "LINK OK" in t and "Unterstützung 42 %" in t, "the German clinician view")
        assert not FORBIDDEN.findall(text) and not has_engineering_words(text), text
        flat = " ".join(text.split())
        for needle in (
            "Patient P0042 (linker Arm)",
            "Schmerz 2/10",
            "hält den Arm bei 50° Flexion",
            "ÜBUNG LÄUFT unterstützt",
            "der Roboter leistete 64 % der Arbeit",
            "[q] beenden",  # every key, in three lines at 80 columns
            "[F1/SPACE] E-STOP",
        ):
            assert needle in flat, (needle, text)
    finally:
        pane.close()


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_report_key_shows_the_report_the_service_announced(peer: ContractPeer) -> None:
    pane = Pane(peer.path, 80, 24, False, None)
    try:
        pane.wait(lambda t: "LINK OK" in t and "PATIENT" in t, "the contract snapshot")
        pane.keys("w")  # nothing announced yet: says how to get one
        pane.wait(lambda t: "No report yet: end the session ([m])" in " ".join(t.split()), "no report yet")
        pane.keys("m")
        pane.wait(lambda t: "still RUNNING" in t, "the end-session question")  # the peer's exercise runs
        pane.keys("y")
        pane.wait(lambda t: "REPORT ready for P0042: [w] opens or prints it" in " ".join(t.split()), "ready")
        pane.keys("w")
        # no desktop in the test's terminal: the path is shown, nothing is opened
        pane.wait(lambda t: str(peer.report) in "".join(t.split()), "the report's path")
    finally:
        pane.close()
