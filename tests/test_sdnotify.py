"""systemd notification (hil.service.sdnotify, the shipped unit's Type=notify and WatchdogSec=):
READY once the control socket is up, WATCHDOG pings from the housekeeping thread only while the
loop ticks, STOPPING on the way out. A bound AF_UNIX datagram socket stands in for systemd's
$NOTIFY_SOCKET.

Not tested here: the shipped unit under a real systemd (reaching "active", restarted by the
watchdog). The test containers have no systemd as PID 1 and no user manager; tests/test_systemd.py
verifies the unit file with systemd-analyze, and the commissioning checklist (step 10) checks it
on the lab PC.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from rigs import service_config

from hil.service.hilservice import HilService
from hil.service.sdnotify import LoopWatchdog, Notifier, watchdog_interval_s


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A datagram socket where systemd's would be: ``(address, socket)``."""
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(0.0)
    try:
        yield str(path), s
    finally:
        s.close()


class Collector:
    """Reads the fake systemd socket in a thread (its queue holds only ~10 datagrams)."""

    def __init__(self, s: socket.socket) -> None:
        self.s = s
        self.msgs: list[str] = []
        self._stop = threading.Event()
        s.settimeout(0.02)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.msgs.append(self.s.recv(4096).decode())
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return

    def stop(self) -> list[str]:
        time.sleep(0.05)
        self._stop.set()
        self._t.join(2.0)
        return self.msgs


def _drain(s: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(s.recv(4096).decode())
        except BlockingIOError:
            return out


def test_ready_and_stopping_reach_the_socket(notify_socket: tuple[str, socket.socket]) -> None:
    addr, s = notify_socket
    n = Notifier(addr)
    assert n.ready("up") and n.stopping()
    assert _drain(s) == ["READY=1\nSTATUS=up", "STOPPING=1"]
    n.close()


def test_abstract_namespace_address() -> None:
    name = f"hil-test-{os.getpid()}-{time.monotonic_ns()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        assert Notifier("@" + name).notify("READY=1")
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()


def test_without_systemd_nothing_is_sent_and_nothing_raises(tmp_path: Path) -> None:
    assert not Notifier(None).ready()
    gone = Notifier(str(tmp_path / "nobody.sock"))
    assert not gone.ready() and gone.errors == 1  # a lost notification never stops the service


def test_environment_is_read_and_unset_for_children() -> None:
    env = {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}
    n = Notifier.from_environ(env)
    assert n.address == "/run/x" and n.watchdog_s == 4.0
    assert env == {}  # the report and trace processes must not notify on the service's behalf
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None  # not ours
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({}) is None


def test_watchdog_pings_only_while_the_loop_ticks(notify_socket: tuple[str, socket.socket]) -> None:
    addr, s = notify_socket
    last = [0]
    wd = LoopWatchdog(Notifier(addr, watchdog_s=1.0), lambda: last[0], stale_s=0.5)
    t0 = 10**12
    assert not wd.poll(t0)  # before the first tick: not healthy
    last[0] = t0
    assert wd.poll(t0 + 10**8)  # ticked 0.1 s ago
    assert not wd.poll(t0 + 2 * 10**8)  # not due yet: every min(1 s / 2, 0.5 s)
    last[0] = t0 + 5 * 10**8
    assert wd.poll(t0 + 6 * 10**8)  # due, and the loop ticked 0.1 s ago
    assert _drain(s) == ["WATCHDOG=1", "WATCHDOG=1"]


def test_watchdog_is_withheld_when_the_loop_stalls(notify_socket: tuple[str, socket.socket]) -> None:
    addr, s = notify_socket
    last = [10**12]
    wd = LoopWatchdog(Notifier(addr, watchdog_s=1.0), lambda: last[0], stale_s=0.5)
    assert wd.poll(last[0] + 10**8)
    assert not wd.poll(last[0] + 10**9)  # 1 s without a tick: no ping
    assert wd.withheld == 1
    last[0] += 10**9 + 10**7  # the loop ticks again: a ping at the next poll
    assert wd.poll(last[0] + 10**6)
    assert _drain(s) == ["WATCHDOG=1", "WATCHDOG=1"]


def test_no_watchdog_interval_no_pings(notify_socket: tuple[str, socket.socket]) -> None:
    addr, s = notify_socket
    wd = LoopWatchdog(Notifier(addr, watchdog_s=None), lambda: time.perf_counter_ns())
    assert not wd.poll()
    assert _drain(s) == []


def test_service_sends_ready_after_the_socket_then_pings_then_stopping(
    sim: Any,
    virtual_channel: str,
    tmp_path: Path,
    notify_socket: tuple[str, socket.socket],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The real service in lockstep: READY names the control socket (which accepts by then), the
    housekeeping thread pings while the loop runs, STOPPING at close."""
    addr, s = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", addr)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # 0.1 s: a ping every 0.05 s
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    sock = tmp_path / "run" / "control.sock"
    sock.parent.mkdir(mode=0o700)
    cfg = service_config(
        virtual_channel, tmp_path, record=False, control={"enabled": True, "socket_path": str(sock)}
    )
    svc = HilService(cfg, duration_s=3.0, install_signal_handlers=False)
    assert "NOTIFY_SOCKET" not in os.environ  # taken, not inherited by children
    try:
        svc.open()
        ready = _drain(s)
        assert len(ready) == 1 and ready[0].startswith("READY=1\nSTATUS=") and str(sock) in ready[0]
        c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        c.connect(str(sock))  # READY means a client can connect
        c.close()
        got = Collector(s)
        summary = svc.run()
    finally:
        svc.close()
    msgs = got.stop()
    pings = [m for m in msgs if m == "WATCHDOG=1"]
    assert len(pings) >= 3, msgs
    assert msgs[-1].startswith("STOPPING=1")
    assert summary["final_state"] == "idle"


def test_service_withholds_pings_when_the_loop_hangs(
    sim: Any,
    virtual_channel: str,
    tmp_path: Path,
    notify_socket: tuple[str, socket.socket],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A tick that hangs (here: the loop never ticks after its first ticks) stops the pings:
    systemd's watchdog would restart the service."""
    addr, s = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", addr)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    cfg = service_config(virtual_channel, tmp_path, record=False)
    svc = HilService(cfg, duration_s=60.0, install_signal_handlers=False)
    hung = threading.Event()
    real_tick = svc._tick
    n = [0]

    def tick() -> None:
        n[0] += 1
        if n[0] == 200:
            hung.set()
            svc._hk_stop.wait(3.0)  # hangs until the test ends it (close sets the event)
            svc._done = True
        real_tick()

    svc._tick = tick  # type: ignore[method-assign]
    try:
        svc.open()
        got = Collector(s)
        t = threading.Thread(target=svc.run, daemon=True)
        t.start()
        assert hung.wait(30.0)
        time.sleep(0.7)  # the last tick is now older than the 0.5 s staleness limit
        before = len(got.msgs)
        time.sleep(1.0)
        late = [m for m in got.msgs[before:] if m == "WATCHDOG=1"]
        assert late == [], got.msgs
        assert svc.watchdog.withheld >= 1
        assert "WATCHDOG=1" in got.msgs[:before]  # it did ping while the loop ticked
    finally:
        svc._hk_stop.set()
        t.join(10.0)
        svc.close()
        got.stop()


def test_shipped_unit_is_type_notify_with_a_watchdog() -> None:
    text = (Path(__file__).resolve().parents[1] / "config" / "systemd" / "rehab-hil.service").read_text()
    lines = {
        ln.split("=", 1)[0]: ln.split("=", 1)[1]
        for ln in text.splitlines()
        if "=" in ln and not ln.startswith("#")
    }
    assert lines["Type"] == "notify" and lines["NotifyAccess"] == "main"
    assert lines["WatchdogSec"].endswith("s") and float(lines["WatchdogSec"][:-1]) >= 1.0
    assert "commissioning.md" in text and 'README "Lab PC set-up"' not in text
