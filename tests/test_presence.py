"""The clinician-presence keepalive (control.presence, docs/hazards.md H6): an exercise a dashboard
watches stops along its path and the arm is held once no dashboard has been heard for
control.presence_timeout_s (1 s); an exercise started by a script with no dashboard runs on.

The service and the simulated drive run in this process in lockstep (the arm's truth is the
plant's); the dashboard is a process of its own running the dashboard's own link
(:class:`hil.dashboard.client.ServiceLink` with its keepalive, its UI beating at the dashboard's
10 Hz refresh), killed (SIGKILL) or frozen (SIGSTOP) mid-exercise. The rule is on the wall
clock, as the keepalive is."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from rigs import RESTING_SIM, run_ticks, service_config

from hil.clinical import has_engineering_words, plain_reason
from hil.service.control_client import ControlClient
from hil.service.hilservice import HilService
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

TIMEOUT_S = 1.0
TICK_MARGIN_S = 0.05
"""The rule is checked every tick; a lockstep tick on this shared host takes up to a few ms, and a
stall of the host tens of ms: the hold may come this much after the timeout."""
STILL_RAD_S = 0.02

DASHBOARD_LINK = textwrap.dedent(
    """
    import sys, time
    from hil.dashboard.client import PRESENCE_PERIOD_S, ServiceLink
    link = ServiceLink(sys.argv[1], presence_period_s=PRESENCE_PERIOD_S).start()
    print("up", flush=True)
    while True:  # the dashboard's 10 Hz refresh
        link.ui_alive()
        time.sleep(0.1)
    """
)


def _service(sim_factory, channel: str, tmp_path: Path, **control: Any) -> tuple[HilService, Any, str]:
    h = sim_factory("virtual", channel, **RESTING_SIM)
    sock = str(tmp_path / "ctl" / "control.sock")
    cfg = service_config(
        channel, tmp_path, record=False, control={"enabled": True, "socket_path": sock, **control}
    )
    svc = HilService(cfg, install_signal_handlers=False)
    svc.open()
    svc.sup.reset(0.0)
    svc.loop.start()
    return svc, h.drive, sock


def _exercising(svc: HilService) -> None:
    for _ in range(6000):
        run_ticks(svc, 1)
        if svc.sup.state is S.EXERCISING and svc.t_s > 3.0:
            return
    raise AssertionError(f"never exercising: {svc.sup.reason_text()}")


def _dashboard(sock: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", DASHBOARD_LINK, sock], stdout=subprocess.PIPE, text=True, env=os.environ.copy()
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "up"
    return proc


def _run_until_hold(svc: HilService, sim: Any, wall_limit_s: float) -> tuple[float | None, list[float]]:
    """Tick until the presence hold (monotonic time of it, or None within ``wall_limit_s``), then
    on for the pause ramp and a still arm; returns the hold's time and the true velocities after it."""
    t_end = time.monotonic() + wall_limit_s
    held_at = None
    while time.monotonic() < t_end:
        run_ticks(svc, 1)
        if svc.sup.state is S.HOLDING and svc.sup.reason is Reason.PRESENCE_LOST:
            held_at = time.monotonic()
            break
    v: list[float] = []
    if held_at is not None:
        for _ in range(1500):  # the pause ramp (0.5 s) and then the hold, in simulated time
            run_ticks(svc, 1)
            v.append(sim.plant.dtheta_rad_s)
    return held_at, v


@pytest.mark.multiprocess
@pytest.mark.realtime
@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_the_arm_holds_within_1_s_of_the_dashboard_dying_or_freezing(
    sim_factory, virtual_channel, tmp_path, how
) -> None:
    svc, sim, sock = _service(sim_factory, virtual_channel, tmp_path)
    dash = _dashboard(sock)
    try:
        _exercising(svc)
        # the dashboard watches: two keepalive timeouts of exercise, no hold
        held, _ = _run_until_hold(svc, sim, 2.0 * TIMEOUT_S)
        assert held is None and svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.control.presence_count >= 4
        assert svc.snapshot()["presence"]["watching"] is True
        assert abs(sim.plant.dtheta_rad_s) > 0.1 or abs(svc.dtheta_ref_rad_s) > 0.1  # moving
        os.kill(dash.pid, getattr(signal, how))
        gone_at = time.monotonic()
        held, v = _run_until_hold(svc, sim, 3.0 * TIMEOUT_S)
        assert held is not None, f"no hold: {svc.sup.state} ({svc.sup.reason_text()})"
        after = held - gone_at
        assert after <= TIMEOUT_S + TICK_MARGIN_S, after
        # the true arm: stops along the pause ramp, then held still (no drop, no sag)
        assert all(abs(x) < STILL_RAD_S for x in v[-300:]), max(abs(x) for x in v[-300:])
        assert svc.sup.state is S.HOLDING
        why = svc.sup.reason_text()
        assert "not heard for" in why and "(limit 1.00 s" in why, why
        plain = plain_reason(why)
        assert "dashboard" in plain and not has_engineering_words(plain), plain
        assert svc.presence_holds == 1
        print(f"{how}: held {after:.3f} s after the dashboard was gone")
    finally:
        if dash.poll() is None:
            os.kill(dash.pid, signal.SIGKILL)
        dash.wait(5)
        svc.close()


def test_no_dashboard_declared_a_scripted_exercise_runs_on(sim_factory, virtual_channel, tmp_path) -> None:
    svc, sim, sock = _service(sim_factory, virtual_channel, tmp_path)
    try:
        _exercising(svc)
        with ControlClient(sock) as c:  # a script: commands, no keepalive
            assert c.request("get_status")["ok"]
        t0, w0 = svc.t_s, time.monotonic()
        while svc.t_s < t0 + 1.5 * TIMEOUT_S or time.monotonic() < w0 + 1.5 * TIMEOUT_S:  # both clocks
            run_ticks(svc, 100)
            assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.snapshot()["presence"]["watching"] is False
    finally:
        svc.close()


def _keepalive(sock: str, stop: threading.Event, sent: list[float]) -> None:
    """A dashboard's keepalive, from a thread of its own, until ``stop``; ``sent[0]``: the last."""
    with ControlClient(sock) as c:
        while not stop.is_set():
            c.request("presence")
            sent[0] = time.monotonic()
            stop.wait(0.2)


def test_a_dashboard_that_leaves_holds_the_exercise_it_watched(
    sim_factory, virtual_channel, tmp_path
) -> None:
    """In-process (a client sends the keepalive, then stops): the hold and its reason, and the
    rule off (``control.presence: off``) never holds."""
    for rule, holds in (("declared", True), ("off", False)):
        svc, sim, sock = _service(sim_factory, f"{virtual_channel}-{rule}", tmp_path / rule, presence=rule)
        stop = threading.Event()
        sent = [0.0]

        th = threading.Thread(target=_keepalive, args=(sock, stop, sent))
        th.start()
        try:
            try:
                _exercising(svc)
            finally:
                stop.set()
                th.join(5)
            last = svc.control.presence_s  # when the service heard the last one
            assert sent[0] >= last > 0.0
            held, _ = _run_until_hold(svc, sim, 1.5 * TIMEOUT_S + 0.5)
            assert (held is not None) is holds, (rule, svc.sup.reason_text())
            if held is not None:
                assert TIMEOUT_S <= held - last <= TIMEOUT_S + TICK_MARGIN_S + 0.2
        finally:
            svc.close()


def test_required_refuses_a_start_without_a_dashboard(sim_factory, virtual_channel, tmp_path) -> None:
    svc, sim, sock = _service(sim_factory, virtual_channel, tmp_path, presence="required")
    try:
        run_ticks(svc, 500)
        assert svc.sup.state is S.IDLE and svc._autostart_pending  # the autostart waits
        ok, why, _ = svc.execute("start_exercise")
        assert not ok and "no clinician's dashboard" in why, why
        with ControlClient(sock) as c:
            c.request("presence")
            run_ticks(svc, 50)
        assert svc.sup.state is not S.IDLE  # the autostart went ahead
    finally:
        svc.close()


def test_the_dashboard_link_sends_the_keepalive_only_while_its_ui_runs(tmp_path: Path) -> None:
    from hil.dashboard.client import UI_ALIVE_S, ServiceLink
    from hil.service.control import ControlServer

    srv = ControlServer(tmp_path / "ctl" / "c.sock", lambda: {"t_s": 0.0, "state": "idle"}).start()
    try:
        with ServiceLink(srv.path, presence_period_s=0.1) as link, ServiceLink(srv.path):  # the 2nd: a tool
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:  # the UI's refresh runs
                link.ui_alive()
                time.sleep(0.05)
            sent = srv.presence_count
            assert sent >= 5 and link.presence_sent >= sent
            time.sleep(UI_ALIVE_S + 0.3)  # the UI hangs: the link thread alone sends nothing
            hung = srv.presence_count
            time.sleep(0.5)
            assert srv.presence_count == hung and hung <= sent + 6
            assert time.monotonic() - srv.presence_s > 0.5
    finally:
        srv.close()
