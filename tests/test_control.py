"""Control socket: permissions, stale/live sockets, routing, rates, slow/dead/hostile clients."""

from __future__ import annotations

import os
import shutil
import socket
import stat
import tempfile
import threading
import time
from pathlib import Path

import pytest

from hil.errors import HilTimeoutError, InitializationError, NotAvailableError
from hil.service.control import ConnectionClosed, ControlClient, ControlServer, default_socket_path
from hil.service.protocol import MAX_LINE_BYTES, Command


@pytest.fixture
def sockdir():
    d = Path(tempfile.mkdtemp(prefix="e1ctl", dir="/tmp"))  # short: AF_UNIX paths are <= 107 bytes
    yield d
    shutil.rmtree(d, ignore_errors=True)


class Provider:
    """A snapshot provider the way the service would build one (a dict the loop replaces)."""

    def __init__(self) -> None:
        self.snapshot = {"t_s": 0.0, "state": "IDLE", "loop": {"ticks": 0}}
        self.calls = 0
        self.fail = False

    def __call__(self) -> dict:
        self.calls += 1
        if self.fail:
            raise RuntimeError("provider broke")
        return self.snapshot


@pytest.fixture
def server(sockdir):
    prov = Provider()
    srv = ControlServer(sockdir / "run" / "control.sock", prov).start()
    srv.provider = prov
    yield srv
    srv.close()
    assert not srv.running


def wait_command(srv: ControlServer, timeout_s: float = 5.0) -> Command:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        c = srv.poll_command()
        if c is not None:
            return c
        time.sleep(0.002)
    raise AssertionError("no command reached the loop")


def wait_until(pred, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError("condition not reached")


# ---------------------------------------------------------------- socket file


def test_permissions_of_socket_and_new_directory(server):
    st = os.stat(server.path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660
    assert stat.S_IMODE(os.stat(server.path.parent).st_mode) == 0o750


def test_group_ownership(sockdir):
    gid = os.getgid()
    with ControlServer(sockdir / "g" / "c.sock", Provider(), group=gid) as srv:
        assert os.stat(srv.path).st_gid == gid
        assert stat.S_IMODE(os.stat(srv.path.parent).st_mode) == 0o770
    with pytest.raises(InitializationError, match="group 'no-such-group-e1' does not exist"):
        ControlServer(sockdir / "h" / "c.sock", Provider(), group="no-such-group-e1").start()


def test_refuses_a_live_server_and_removes_a_stale_socket(server, sockdir):
    with pytest.raises(InitializationError, match="already listening"):
        ControlServer(server.path, Provider()).start()
    assert server.running  # the probe did not disturb the live server
    with ControlClient(server.path) as c:
        assert c.request("get_status")["ok"]
    # a stale socket file: bound once, its process gone
    stale = sockdir / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()
    assert stale.exists()
    with ControlServer(stale, Provider()), ControlClient(stale) as c:
        assert c.request("get_status")["ok"]
    assert not stale.exists()


def test_refuses_to_replace_a_regular_file(sockdir):
    f = sockdir / "notasocket"
    f.write_text("keep me")
    with pytest.raises(InitializationError, match="not a socket"):
        ControlServer(f, Provider()).start()
    assert f.read_text() == "keep me"


def test_close_removes_only_its_own_socket(sockdir):
    p = sockdir / "own.sock"
    srv = ControlServer(p, Provider()).start()
    srv.close()
    assert not p.exists()
    srv.close()  # idempotent
    srv2 = ControlServer(p, Provider()).start()
    os.unlink(p)  # someone replaced the path (e.g. a second service after a stale removal)
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    other.bind(str(p))
    try:
        srv2.close()
        assert p.exists(), "close() removed a socket that was not ours"
    finally:
        other.close()


def test_default_socket_path(monkeypatch, sockdir):
    # root (the systemd unit, and this test run): the system path, whatever the environment says
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(sockdir))
    if os.geteuid() == 0:
        assert default_socket_path() == Path("/run/rehab-hil/control.sock")
    # another user: the system service's runtime directory if it exists (the dashboard of a
    # clinician finds the systemd service), else the runtime dir only if it is theirs (or root's)
    # and writable by nobody else (changed by issue 10: any runtime dir was used as is)
    import hil.service.control_client as hc  # where the rule lives (hil.service.control re-exports it)

    uid = 4321
    monkeypatch.setattr(os, "geteuid", lambda: uid)
    (sockdir / "sys").mkdir()
    monkeypatch.setattr(hc, "SYSTEM_SOCKET_PATH", sockdir / "sys" / "control.sock")
    assert default_socket_path() == sockdir / "sys" / "control.sock"
    monkeypatch.setattr(hc, "SYSTEM_SOCKET_PATH", sockdir / "absent" / "control.sock")
    os.chown(sockdir, uid, -1)
    os.chmod(sockdir, 0o700)
    assert default_socket_path() == sockdir / "rehab-hil" / "control.sock"
    os.chmod(sockdir, 0o777)
    assert default_socket_path() == Path(f"/tmp/rehab-hil-{uid}/control.sock")
    os.chown(sockdir, 0, -1)
    os.chmod(sockdir, 0o755)  # root's and closed, like /run for the systemd unit (XDG_RUNTIME_DIR=%t)
    assert default_socket_path() == sockdir / "rehab-hil" / "control.sock"
    os.chown(sockdir, 12345, -1)
    assert default_socket_path() == Path(f"/tmp/rehab-hil-{uid}/control.sock")
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1234")  # missing
    assert default_socket_path() == Path(f"/tmp/rehab-hil-{uid}/control.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert default_socket_path() == Path(f"/tmp/rehab-hil-{uid}/control.sock")


# ---------------------------------------------------------------- commands and replies


def test_valid_command_reaches_the_loop_and_reply_goes_back(server):
    assert server.poll_command() is None
    with ControlClient(server.path) as c:
        i = c.send("set_support", {"level": 0.4})
        cmd = wait_command(server)
        assert cmd.name == "set_support" and cmd.args == {"level": 0.4} and cmd.id == i
        server.reply(cmd, False, "refused in state FAULT: acknowledge the fault first", {"state": "FAULT"})
        r = c.wait_reply(i)
        assert r == {
            "type": "reply",
            "id": i,
            "ok": False,
            "reason": "refused in state FAULT: acknowledge the fault first",
            "data": {"state": "FAULT"},
        }


def test_invalid_commands_are_answered_by_the_server_and_never_reach_the_loop(server):
    with ControlClient(server.path) as c:
        r = c.request("set_support", {"level": 7})
        assert r["ok"] is False and "set_support.level" in r["reason"] and "[0, 1]" in r["reason"]
        r = c.request("set_exercise", {"period_s": 0.01})
        assert r["ok"] is False and "period_s" in r["reason"] and "[0.5, 60] s" in r["reason"]
        c.send_raw(b"this is not json\n")
        r = c.wait_for(lambda m: m.get("type") == "reply" and m.get("id") is None)
        assert "not valid JSON" in r["reason"]
        r = c.request("fly")
        assert not r["ok"] and "unknown command" in r["reason"]
    time.sleep(0.05)
    assert server.poll_command() is None
    assert server.stats().rejected == 4


def test_replies_are_routed_to_the_right_client(server):
    with ControlClient(server.path) as a, ControlClient(server.path) as b:
        ia = a.send("start_exercise", cmd_id=100)
        ca = wait_command(server)
        ib = b.send("estop", cmd_id=100)  # same id, other client
        cb = wait_command(server)
        server.reply(cb, True, "ESTOP")
        server.reply(ca, False, "not enabled")
        assert b.wait_reply(ib)["reason"] == "ESTOP"
        assert a.wait_reply(ia)["reason"] == "not enabled"
        assert a.recv(0.2) is None and b.recv(0.2) is None


def test_get_status_and_subscribe_are_served_without_the_loop(server):
    server.provider.snapshot = {
        "t_s": 1.5,
        "state": "HOLDING",
        "estimates": {"rls": {"var_j_h": float("inf")}},
    }
    with ControlClient(server.path) as c:
        r = c.request("get_status")
        assert r["ok"] and r["data"]["state"] == "HOLDING"
        assert r["data"]["estimates"]["rls"]["var_j_h"] is None
        r = c.request("subscribe", {"rate_hz": 20})
        assert r["ok"] and r["data"] == {"rate_hz": 20.0}
        snap = c.wait_for(lambda m: m.get("type") == "snapshot")
        assert snap["state"] == "HOLDING" and snap["t_s"] == 1.5
        assert c.request("unsubscribe")["ok"]
    assert server.poll_command() is None


def test_each_client_gets_its_own_rate(server):
    with ControlClient(server.path) as fast, ControlClient(server.path) as slow:
        assert fast.request("subscribe", {"rate_hz": 50})["ok"]
        assert slow.request("subscribe", {"rate_hz": 2})["ok"]
        t_end = time.monotonic() + 1.5
        counts = {"fast": 0, "slow": 0}
        while time.monotonic() < t_end:
            for name, cl in (("fast", fast), ("slow", slow)):
                m = cl.recv(0.005)
                while m is not None:
                    counts[name] += m.get("type") == "snapshot"
                    m = cl.recv(0.0)
        assert counts["slow"] >= 1
        assert counts["fast"] > 5 * counts["slow"]


def test_events_reach_every_client(server):
    with ControlClient(server.path) as a, ControlClient(server.path) as b:
        a.request("get_status")
        b.request("get_status")  # both connected and registered
        server.publish_event(
            {"kind": "transition", "from": "IDLE", "to": "ENABLING", "reason": "start", "t_s": 0.1}
        )
        for cl in (a, b):
            ev = cl.wait_for(lambda m: m.get("type") == "event")
            assert ev["kind"] == "transition" and ev["to"] == "ENABLING"


def test_full_command_queue_says_busy(sockdir):
    with ControlServer(sockdir / "q.sock", Provider(), max_queue=2) as srv:
        with ControlClient(srv.path) as c:
            # (issue 10: estop is never refused as busy, so the queue is filled with other commands)
            c.send("start_exercise")
            c.send("start_exercise")
            r = c.request("start_exercise")
            assert r["ok"] is False and "busy" in r["reason"]
        assert srv.stats().queue_full == 1


def test_provider_failure_is_contained(server):
    server.provider.fail = True
    with ControlClient(server.path) as c:
        r = c.request("get_status")
        assert r["ok"] is False and "unavailable" in r["reason"]
        assert c.request("subscribe", {"rate_hz": 50})["ok"]
        time.sleep(0.1)
        server.provider.fail = False
        assert c.wait_for(lambda m: m.get("type") == "snapshot")["state"] == "IDLE"
    assert server.running and server.stats().provider_errors >= 2


# ---------------------------------------------------------------- hostile, slow and dead clients


def test_overlong_line_gets_a_reason_and_the_client_is_dropped(server):
    with ControlClient(server.path) as c:
        c.send_raw(b"x" * (MAX_LINE_BYTES + 10))
        r = c.wait_for(lambda m: m.get("type") == "reply")
        assert "line too long" in r["reason"]
        with pytest.raises(ConnectionClosed):
            c.recv(2.0)
    with ControlClient(server.path) as c2:
        assert c2.request("get_status")["ok"]
    assert server.stats().dropped_protocol == 1


def test_slow_client_is_dropped_and_nobody_else_notices(sockdir):
    prov = Provider()
    prov.snapshot = {"blob": "x" * 30000}
    with ControlServer(sockdir / "slow.sock", prov, max_out_bytes=200_000) as srv:
        hog = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        hog.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        hog.connect(str(srv.path))
        hog.sendall(b'{"id": 1, "cmd": "subscribe", "args": {"rate_hz": 50}}\n')  # ... and never reads
        try:
            with ControlClient(srv.path) as good:
                t0 = time.monotonic()
                wait_until(lambda: srv.stats().dropped_slow == 1, timeout_s=20)
                # the loop side never blocked meanwhile
                for _ in range(1000):
                    srv.poll_command()
                    srv.publish_event({"kind": "tick"})
                assert good.request("get_status", timeout_s=5)["ok"]
                assert time.monotonic() - t0 < 30
        finally:
            hog.close()


def test_hung_and_dying_clients_do_not_affect_the_server(server):
    hung = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    hung.connect(str(server.path))
    hung.sendall(b'{"id": 1, "cmd": "set_sup')  # half a line, then nothing
    dying = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dying.connect(str(server.path))
    dying.sendall(b'{"id": 2, "cmd": "estop"}\n{"id": 3, "cmd": "est')
    dying.close()  # dies mid-line, before its reply
    cmd = wait_command(server)
    assert cmd.name == "estop" and cmd.id == 2
    server.reply(cmd, True, "")  # its client is gone: dropped silently
    with ControlClient(server.path) as c:
        assert c.request("get_status")["ok"]
    hung.close()
    wait_until(lambda: server.stats().clients == 0)
    assert server.running


def test_many_clients_at_once(sockdir):
    # 20 clients of ONE process (this test's threads): the per-process cap (4 by default, tested
    # on its own) would refuse some of them whenever more than 4 overlap, as they do under load
    srv = ControlServer(sockdir / "many.sock", Provider(), max_clients=32, max_clients_per_process=20).start()
    server = srv
    results = []

    def client(k: int) -> None:
        with ControlClient(server.path) as c:
            r = c.request("set_support", {"level": 2})  # refused by validation, by the server
            results.append(r["ok"] is False and "level" in r["reason"])

    threads = [threading.Thread(target=client, args=(k,)) for k in range(20)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    srv.close()
    assert results == [True] * 20


def test_max_clients_is_enforced_with_a_reason(sockdir):
    with ControlServer(sockdir / "m.sock", Provider(), max_clients=2) as srv:
        with ControlClient(srv.path) as a, ControlClient(srv.path) as b:
            a.request("get_status")
            b.request("get_status")
            with ControlClient(srv.path) as c:
                r = c.recv(3.0)
                assert r is not None and "too many clients" in r["reason"]
        assert srv.stats().refused_full == 1


# ---------------------------------------------------------------- client


def test_client_errors(sockdir, server):
    with pytest.raises(NotAvailableError, match="no rehab-hil service is listening"):
        ControlClient(sockdir / "nothing.sock").connect()
    with ControlClient(server.path, timeout_s=0.3) as c, pytest.raises(HilTimeoutError):
        c.request("start_exercise")  # queued for a loop that never answers
    c = ControlClient(server.path).connect()
    server.close()
    with pytest.raises(ConnectionClosed):
        c.recv(2.0)
    c.close()


@pytest.mark.timeout(60)
def test_loop_side_never_blocks_even_when_the_server_thread_is_stuck(sockdir):
    import threading as _t

    gate = _t.Event()

    def stuck_provider() -> dict:
        gate.wait(30)  # a provider that hangs: the server thread is stuck inside it
        return {"t_s": 0.0}

    srv = ControlServer(sockdir / "stuck.sock", stuck_provider, max_outbox=1000).start()
    try:
        c = ControlClient(srv.path).connect()
        c.send("get_status")  # the server thread now hangs in the provider
        time.sleep(0.2)
        cmd = Command(1, "estop", {}, client=1)
        for k in range(20_000):  # would hang here (pytest timeout) if any of these blocked
            srv.reply(cmd, True, "")
            srv.publish_event({"kind": "transition", "k": k})
            assert srv.poll_command() is None
        st = srv.stats()
        assert st.outbox_dropped == 40_000 - 1000  # bounded, oldest dropped, counted
        gate.set()
        assert c.wait_reply(1, timeout_s=5)["ok"]
        c.close()
    finally:
        gate.set()
        srv.close()


def test_subscribe_above_the_services_limit_is_served_at_the_limit(sockdir):
    prov = Provider()
    srv = ControlServer(sockdir / "capped.sock", prov, max_rate_hz=5.0).start()
    try:
        with ControlClient(srv.path) as c:
            r = c.request("subscribe", {"rate_hz": 50})
            assert r["ok"] and r["data"] == {"rate_hz": 5.0, "requested_hz": 50.0}
            assert "service.snapshot_rate_hz" in r["reason"]
            assert c.request("subscribe", {"rate_hz": 2})["data"] == {"rate_hz": 2.0}  # under it: as asked
            r = c.request("subscribe", {"rate_hz": 50})
            t_end = time.monotonic() + 1.0
            n = 0
            while time.monotonic() < t_end:
                m = c.recv(0.05)
                n += m is not None and m.get("type") == "snapshot"
            assert 1 <= n <= 15  # about 5 in a second: a fifth of what was asked, not 50
    finally:
        srv.close()


# ---------------------------------------------------------------- issue 10: hostile input and capacity


def _line(obj_text: str) -> bytes:
    return obj_text.encode() + b"\n"


KILLER_LINES = [
    # each of these ended the server thread on the landed main (one line, then estop timed out)
    _line('{"id": 1, "cmd": "set_support", "args": {"level": ' + "1" * 400 + "}}"),  # OverflowError
    b"[" * 3000 + b"\n",  # RecursionError
    _line('{"id": ' + "9" * 5000 + ', "cmd": "estop"}'),  # ValueError, then AttributeError on err.msg
    _line('{"id": 2, "cmd": "set_exercise", "args": {"repetitions": ' + "7" * 4400 + "}}"),
    b'{"id": 3, "cmd": "set_support", "args": {"level": NaN}}\n',
]


@pytest.mark.parametrize("line", KILLER_LINES, ids=["float400", "nest3000", "int5000", "int4400", "nan"])
def test_no_single_line_kills_the_server(server, line):
    with ControlClient(server.path, timeout_s=2.0) as c:
        c.send_raw(line)
        r = c.wait_for(lambda m: m.get("type") == "reply")
        assert r["ok"] is False and r["reason"]
        assert server.running and server.error is None
        i = c.send("estop")
    got = _wait_cmd(server)
    assert got.name == "estop" and got.id == i


def _wait_cmd(server, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        cmd = server.poll_command()
        if cmd is not None:
            return cmd
        time.sleep(0.002)
    raise AssertionError("no command reached the loop")


def test_a_failing_step_is_counted_and_the_thread_lives(sockdir):
    """An exception inside a step (here: the snapshot encoder, fed an object it cannot encode)
    is caught and counted; the thread goes on serving estop."""

    class Weird:
        def __repr__(self) -> str:
            raise RuntimeError("cannot even repr")

    prov = Provider()
    prov.snapshot = {"t_s": 0.0, "bad": Weird()}
    with ControlServer(sockdir / "s.sock", prov) as srv, ControlClient(srv.path, timeout_s=2.0) as c:
        c.request("subscribe", {"rate_hz": 50.0})
        time.sleep(0.2)
        assert srv.running
        i = c.send("estop")
        assert _wait_cmd(srv).id == i


def test_estop_beats_a_full_queue(sockdir):
    with ControlServer(sockdir / "s.sock", Provider(), max_queue=4, max_commands_per_s=1000) as srv:
        with ControlClient(srv.path, timeout_s=2.0) as c:
            for _ in range(4):
                c.send("start_exercise")
            busy = c.request("stop_exercise")
            assert busy["ok"] is False and "busy" in busy["reason"]
            i = c.send("estop")
            deadline = time.monotonic() + 2
            while srv.stats().commands < 6 and time.monotonic() < deadline:
                time.sleep(0.005)
        first = srv.poll_command()
        assert first is not None and first.name == "estop" and first.id == i


def test_held_connections_cannot_lock_out_the_estop(sockdir):
    """32 held connections (max_clients) used to refuse the dashboard's e-stop with 'too many
    clients'; a reserved slot now takes it."""
    with ControlServer(sockdir / "s.sock", Provider(), max_clients=32, max_clients_per_process=64) as srv:
        held = []
        try:
            for _ in range(40):  # 32, and 8 more holding the reserved slots
                h = ControlClient(srv.path, timeout_s=2.0).connect()
                held.append(h)
                h.request("get_status")
            from hil.service.control import send_estop

            done = threading.Event()
            reply: list = []
            t = threading.Thread(
                target=lambda: (reply.append(send_estop(srv.path, timeout_s=3.0)), done.set())
            )
            t.start()
            cmd = _wait_cmd(srv)
            assert cmd.name == "estop"
            srv.reply(cmd, True, "e-stop")
            t.join(3.0)
            assert reply and reply[0]["ok"] is True
            # a reserved slot accepts nothing else
            with ControlClient(srv.path, timeout_s=2.0) as extra:
                refused = extra.request("start_exercise")
                assert refused["ok"] is False and "reserved e-stop slot" in refused["reason"]
                assert extra.request("get_status")["ok"] is True
            assert srv.stats().restricted >= 2
        finally:
            for h in held:
                h.close()


def test_one_process_cannot_take_every_slot(sockdir):
    with ControlServer(sockdir / "s.sock", Provider(), max_clients=32, max_clients_per_process=4) as srv:
        conns = [ControlClient(srv.path, timeout_s=2.0).connect() for _ in range(6)]
        try:
            assert conns[3].request("get_status", timeout_s=2.0)["ok"] is True
            r = conns[5].request("start_exercise")
            assert r["ok"] is False and "reserved e-stop slot" in r["reason"]
            assert srv.stats().refused_process >= 2
        finally:
            for c in conns:
                c.close()


def test_rate_limit_drops_a_flood_but_never_an_estop(sockdir):
    with ControlServer(sockdir / "s.sock", Provider(), max_commands_per_s=20, max_queue=10_000) as srv:
        with ControlClient(srv.path, timeout_s=2.0) as c:
            flood = b"".join(
                b'{"id": %d, "cmd": "set_support", "args": {"level": 0.5}}\n' % i for i in range(500)
            )
            c.send_raw(flood)
            i = c.send("estop")
            deadline = time.monotonic() + 3
            while srv.stats().rate_limited + srv.stats().commands < 501 and time.monotonic() < deadline:
                time.sleep(0.01)
            notice = c.wait_for(lambda m: m.get("type") == "reply" and "rate limited" in m.get("reason", ""))
            assert "control.max_commands_per_s" in notice["reason"]
        st = srv.stats()
        assert st.rate_limited >= 400 and st.commands <= 60
        names = []
        while (cmd := srv.poll_command()) is not None:
            names.append((cmd.name, cmd.id))
        assert ("estop", i) in names


def test_a_byte_flood_pauses_reading_that_client_only(sockdir):
    with (
        ControlServer(sockdir / "s.sock", Provider(), max_read_bytes_per_s=4096) as srv,
        ControlClient(srv.path, timeout_s=2.0) as flooder,
        ControlClient(srv.path, timeout_s=2.0) as other,
    ):
        assert flooder.request("get_status")["ok"]
        flooder._sock.setblocking(False)
        junk = b"x" * 1000 + b"\n"
        deadline = time.monotonic() + 5
        while srv.stats().read_paused < 1 and time.monotonic() < deadline:
            try:
                flooder._sock.send(junk)
            except BlockingIOError:
                time.sleep(0.05)  # the server stopped reading: the kernel buffer is full
        flooder._sock.setblocking(True)
        assert srv.stats().read_paused >= 1
        t0 = time.monotonic()
        assert other.request("get_status", timeout_s=2.0)["ok"]
        assert time.monotonic() - t0 < 2.0


def test_socket_directory_of_another_user_is_refused(sockdir):
    """A directory pre-created by another user (mode 755) used to be taken without a word; the
    other user could replace the socket and swallow the clinician's estop."""
    d = sockdir / "rehab-hil-1000"
    d.mkdir(mode=0o755)
    os.chown(d, 12345, 12345)
    with pytest.raises(InitializationError, match="belongs to another user"):
        ControlServer(d / "control.sock", Provider()).start()
    os.chown(d, os.geteuid(), -1)
    os.chmod(d, 0o777)
    with pytest.raises(InitializationError, match="writable by others"):
        ControlServer(d / "control.sock", Provider()).start()
    os.chmod(d, 0o750)
    link = sockdir / "link"
    link.symlink_to(d)
    with pytest.raises(InitializationError, match="symlink"):
        ControlServer(link / "control.sock", Provider()).start()
    with ControlServer(d / "control.sock", Provider()) as srv:
        assert srv.running


def test_a_parent_writable_by_others_is_refused(sockdir):
    parent = sockdir / "shared"
    parent.mkdir()
    os.chmod(parent, 0o777)  # no sticky bit: anyone can rename our directory away
    with pytest.raises(InitializationError, match="writable by others"):
        ControlServer(parent / "mine" / "control.sock", Provider()).start()
    os.chmod(parent, 0o1777)  # like /tmp: sticky, ours stays ours
    with ControlServer(parent / "mine" / "control.sock", Provider()) as srv:
        assert srv.running


def test_restart_after_the_thread_died(sockdir):
    class Boom(BaseException):
        pass

    prov = Provider()
    with ControlServer(sockdir / "s.sock", prov) as srv:
        with ControlClient(srv.path, timeout_s=2.0) as c:
            prov.fail = True
            orig = prov.__class__.__call__

            def die(self):  # noqa: ARG001 - the thread's own machinery failing, not a line
                raise Boom()

            prov.__class__.__call__ = die
            try:
                c.send("get_status")
                deadline = time.monotonic() + 2
                while srv.running and time.monotonic() < deadline:
                    time.sleep(0.01)
            finally:
                prov.__class__.__call__ = orig
                prov.fail = False
            assert not srv.running and isinstance(srv.error, Boom)
        srv.restart()
        assert srv.running and srv.stats().restarts == 1
        with ControlClient(srv.path, timeout_s=2.0) as c:
            assert c.request("get_status")["ok"]
