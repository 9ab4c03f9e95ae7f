"""The service's local control socket: a server thread (the client side, and where the socket is,
are :mod:`hil.service.control_client`; their names are re-exported here).

:class:`ControlServer` runs one thread (``selectors`` over non-blocking sockets) that accepts
any number of clients on a Unix stream socket, frames and validates their lines
(:mod:`hil.service.protocol`), answers ``subscribe``/``unsubscribe``/``get_status`` itself, and queues
every other valid command for the loop. The loop side never blocks:

* :meth:`ControlServer.poll_command` pops one queued :class:`~hil.service.protocol.Command` or returns
  None (``deque.popleft``);
* :meth:`ControlServer.reply` and :meth:`ControlServer.publish_event` append to a deque and
  poke the server thread with one non-blocking byte on a socketpair.

Snapshots are pulled by the server thread from ``snapshot_provider()`` at the fastest rate any
client subscribed to (each client gets its own rate). The provider runs on the *server* thread:
it must be quick and thread-safe (e.g. return a dict the loop replaces atomically, or read a few
attributes). An exception from it is logged (rate-limited) and the round skipped.

A client that stops reading is dropped once its output buffer exceeds ``max_out_bytes``; a
client sending a line over 64 KiB is told why and dropped; a dead client is dropped on the
next read/write error. None of this reaches the loop.

The e-stop path cannot die silently, and no client can starve it or the loop:

* every line gets a reply or a counted drop: :func:`hil.service.protocol.parse_line` is total, and any
  other exception while handling a line or a step is caught, counted (``internal_errors``) and
  logged (rate-limited); only a persistent failure of the server's own machinery ends the
  thread, and :attr:`ControlServer.error` keeps why. The service checks :attr:`running` every
  tick, pauses the exercise into HOLDING and restarts the server (:meth:`restart`);
* per client, at most ``max_commands_per_s`` commands are parsed (a token bucket; ``estop`` is
  never rate-limited), and at most ``max_read_bytes_per_s`` bytes are read: past that the
  client is not read again until its one-second window ends, so the kernel's socket buffer
  holds a flood back and the server thread's cost stays bounded;
* ``estop`` jumps the queue to the loop and is never refused as "busy";
* one process holds at most ``max_clients_per_process`` connections (``SO_PEERCRED``); when
  every slot is taken, a new connection still gets one of ``reserved_estop_slots`` slots that
  accept only ``estop`` and ``get_status`` (the oldest such connection is closed to make room,
  and an idle one after :data:`RESTRICTED_IDLE_S`). :func:`send_estop` is the one-shot client
  for that case.

Socket file: its directory must be ours (:func:`hil.config.trusted_dirs.check_trusted_dir`, like
OpenSSH's StrictModes): created 0o750 (0o770 with ``group``) if missing, refused if it or a
parent belongs to another user or is writable by others. The socket is chmod'ed to ``mode``
(0o660) and chgrp'ed to ``group`` if given. A live server already bound at the path is a clear
:class:`~hil.errors.InitializationError`; a stale socket file is removed. The socket file is
removed on close (only if it is still ours).
"""

from __future__ import annotations

import collections
import itertools
import logging
import os
import selectors
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.core.hotpath import realtime
from hil.errors import InitializationError
from hil.service import protocol as proto
from hil.service.control_client import (  # the client side (re-exported: the names stay importable from here)
    SYSTEM_SOCKET_PATH,
    ConnectionClosed,
    ControlClient,
    default_socket_path,
    send_estop,
)
from hil.service.protocol import Command

log = logging.getLogger(__name__)

SnapshotProvider = Callable[[], Mapping[str, Any]]


RESTRICTED_IDLE_S = 5.0
"""A connection in a reserved e-stop slot is closed after this long without a command (s)."""

_PEERCRED = struct.Struct("3i")


@dataclass(frozen=True)
class ServerStats:
    """Counters of a :class:`ControlServer`.

    Attributes:
        clients: Connected clients now.
        accepted: Connections accepted since start.
        dropped_slow: Clients dropped because their output buffer overflowed.
        dropped_protocol: Clients dropped for an over-long line.
        refused_full: Connections refused because ``max_clients`` were connected.
        commands: Valid commands received (all kinds).
        rejected: Lines refused by validation.
        queue_full: Valid commands refused because the loop's queue was full.
        snapshots_sent: Snapshot lines queued to clients.
        provider_errors: Exceptions raised by the snapshot provider.
        outbox_dropped: Replies/events dropped because the server thread fell behind.
        rate_limited: Lines dropped unparsed because their client exceeded its command rate.
        read_paused: Times a client was not read for the rest of its window (byte budget).
        restricted: Connections given a reserved e-stop slot.
        refused_process: Connections over ``max_clients_per_process`` (then restricted).
        internal_errors: Exceptions caught while handling a line or a step (never silent).
        restarts: Times :meth:`ControlServer.restart` restarted the thread.
    """

    clients: int
    accepted: int
    dropped_slow: int
    dropped_protocol: int
    refused_full: int
    commands: int
    rejected: int
    queue_full: int
    snapshots_sent: int
    provider_errors: int
    outbox_dropped: int = 0
    rate_limited: int = 0
    read_paused: int = 0
    restricted: int = 0
    refused_process: int = 0
    internal_errors: int = 0
    restarts: int = 0


class _Client:
    __slots__ = (
        "num",
        "sock",
        "lines",
        "out",
        "rate_hz",
        "next_snap",
        "writing",
        "pid",
        "uid",
        "restricted",
        "tokens",
        "tokens_t",
        "win_start",
        "win_bytes",
        "paused",
        "last_cmd_s",
        "dropped_lines",
        "last_drop_reply_s",
        "write_closed",
    )

    def __init__(
        self,
        num: int,
        sock: socket.socket,
        now: float = 0.0,
        pid: int = 0,
        uid: int = -1,
        restricted: bool = False,
        burst: float = 1.0,
    ) -> None:
        self.num = num
        self.sock = sock
        self.lines = proto.LineBuffer()
        self.out = bytearray()
        self.rate_hz = 0.0
        self.next_snap = 0.0
        self.writing = False
        self.pid = pid
        self.uid = uid
        self.restricted = restricted
        self.tokens = burst
        self.tokens_t = now
        self.win_start = now
        self.win_bytes = 0
        self.paused = False
        self.last_cmd_s = now
        self.dropped_lines = 0
        self.last_drop_reply_s = -1e9
        self.write_closed = False  # the peer stopped reading: what it sent is still served


def _peercred(sock: socket.socket) -> tuple[int, int]:
    """(pid, uid) of the peer of a Unix socket, or (0, -1) if the kernel will not say."""
    try:
        pid, uid, _gid = _PEERCRED.unpack(
            sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size)
        )
        return pid, uid
    except (OSError, AttributeError, struct.error):
        return 0, -1


_RESTRICTED_COMMANDS = frozenset(("estop", "get_status"))
_STEP_FAILURES_LIMIT = 50  # consecutive failed steps after which the thread gives up (and says why)


_LISTEN = object()
_WAKE = object()


class ControlServer:
    """Control-socket server thread.

    Args:
        path: Socket path (see :func:`default_socket_path`).
        snapshot_provider: Returns the current snapshot fields (called on the server thread).
        mode: Permission bits of the socket file.
        group: Group name or gid to chgrp the socket (and its new directory) to, or None.
        max_clients: Connections beyond this are refused with a reason.
        max_out_bytes: A client whose unsent output exceeds this is dropped (slow/hung).
        max_queue: Commands waiting for the loop beyond this are refused ("busy").
        max_outbox: Replies/events waiting for the server thread beyond this are dropped
            (oldest first, counted in ``outbox_dropped``): a stuck server thread cannot make
            the loop's hand-offs grow memory without bound.
        max_rate_hz: Highest snapshot rate served to any one client (Hz); a ``subscribe`` above
            it is served at this rate, and its reply says so (``rate_hz`` served,
            ``requested_hz``, and a reason naming ``service.snapshot_rate_hz``).
        max_commands_per_s: Commands parsed per client per second (token bucket, burst of the
            same size); ``estop`` is exempt.
        max_read_bytes_per_s: Bytes read per client per one-second window before it is paused.
        max_clients_per_process: Connections one peer process may hold (``SO_PEERCRED``).
        reserved_estop_slots: Extra connections, beyond ``max_clients``, that accept only
            ``estop`` and ``get_status``.
        check_dir: Check the socket directory with :func:`hil.config.trusted_dirs.check_trusted_dir`.

    Raises:
        InitializationError (from :meth:`start`): a live server is bound at ``path``, the path
            exists and is not a socket, or the socket cannot be created/bound/chmod'ed.
    """

    def __init__(
        self,
        path: str | Path,
        snapshot_provider: SnapshotProvider,
        *,
        mode: int = 0o660,
        group: str | int | None = None,
        max_clients: int = 32,
        max_out_bytes: int = 1 << 20,
        max_queue: int = 256,
        max_outbox: int = 10_000,
        max_rate_hz: float = proto.SUBSCRIBE_RATE_HZ_RANGE[1],
        max_commands_per_s: float = 50.0,
        max_read_bytes_per_s: int = 64 * 1024,
        max_clients_per_process: int = 4,
        reserved_estop_slots: int = 4,
        check_dir: bool = True,
    ) -> None:
        self.path = Path(path)
        self.max_rate_hz = float(max_rate_hz)
        self._provider = snapshot_provider
        self.mode = mode
        self.group = group
        self.max_clients = max_clients
        self.max_out_bytes = max_out_bytes
        self.max_queue = max_queue
        self.max_outbox = max_outbox
        self.max_commands_per_s = float(max_commands_per_s)
        self.max_read_bytes_per_s = int(max_read_bytes_per_s)
        self.max_clients_per_process = int(max_clients_per_process)
        self.reserved_estop_slots = int(reserved_estop_slots)
        self.check_dir = bool(check_dir)
        self._cmds: collections.deque[Command] = collections.deque()
        self._outbox: collections.deque[tuple[int | None, dict[str, Any]]] = collections.deque(
            maxlen=max_outbox
        )
        self._outbox_in = 0  # hand-offs made by the loop (outbox_dropped = _outbox_in - delivered - len)
        self._outbox_out = 0
        self._clients: dict[int, _Client] = {}
        self._nums = itertools.count(1)
        self._sel: selectors.BaseSelector | None = None
        self._lsock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = False
        self._inode: tuple[int, int] | None = None
        self._last_provider_log = 0.0
        self._c = dict(
            accepted=0,
            dropped_slow=0,
            dropped_protocol=0,
            refused_full=0,
            commands=0,
            rejected=0,
            queue_full=0,
            snapshots_sent=0,
            provider_errors=0,
            rate_limited=0,
            read_paused=0,
            restricted=0,
            refused_process=0,
            internal_errors=0,
            restarts=0,
        )
        self._paused: list[_Client] = []
        self._last_internal_log = 0.0
        self.error: BaseException | None = None
        # the clinician-presence keepalive: when a dashboard was last heard (monotonic s, 0.0:
        # never), written by the server thread, read by the loop (one float: atomic)
        self.presence_s = 0.0
        self.presence_count = 0

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> ControlServer:
        """Create the socket and start the thread. Returns self.

        Raises:
            InitializationError: see the class docstring.
        """
        if self._thread is not None:
            return self
        gid = self._resolve_group()
        self._prepare_dir(gid)
        self._clear_stale()
        lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            lsock.bind(str(self.path))
            os.chmod(self.path, self.mode)
            if gid is not None:
                os.chown(self.path, -1, gid)
            lsock.listen(64)
            lsock.setblocking(False)
            st = os.stat(self.path)
            self._inode = (st.st_dev, st.st_ino)
        except OSError as err:
            lsock.close()
            raise InitializationError(f"control socket {self.path}: {err.strerror or err}") from err
        self._lsock = lsock
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(lsock, selectors.EVENT_READ, _LISTEN)
        self._sel.register(self._wake_r, selectors.EVENT_READ, _WAKE)
        self._thread = threading.Thread(target=self._run, name="control-server", daemon=True)
        self._thread.start()
        log.info(
            "control socket listening at %s (mode %o%s)",
            self.path,
            self.mode,
            f", group {self.group}" if self.group is not None else "",
        )
        return self

    def _resolve_group(self) -> int | None:
        if self.group is None:
            return None
        if isinstance(self.group, int):
            return self.group
        import grp

        try:
            return grp.getgrnam(self.group).gr_gid
        except KeyError:
            raise InitializationError(f"control socket group {self.group!r} does not exist") from None

    def _prepare_dir(self, gid: int | None) -> None:
        from hil.config.trusted_dirs import check_trusted_dir, ensure_private_dir

        d = self.path.parent
        if not self.check_dir:
            if not d.is_dir():
                d.mkdir(parents=True, mode=0o700, exist_ok=True)
            return
        if os.path.lexists(d):
            check_trusted_dir(d, what="control socket directory", group_gid=gid)
            return
        ensure_private_dir(
            d, what="control socket directory", mode=0o770 if gid is not None else 0o750, group_gid=gid
        )

    def _clear_stale(self) -> None:
        p = self.path
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise InitializationError(f"{p} exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(str(p))
        except (ConnectionRefusedError, FileNotFoundError):
            log.info("removing stale control socket %s", p)
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass
            return
        except OSError as err:
            raise InitializationError(
                f"cannot probe existing control socket {p}: {err.strerror or err}"
            ) from err
        finally:
            probe.close()
        raise InitializationError(
            f"another service is already listening on {p}; stop it or use another --socket path"
        )

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the thread, close every connection and remove the socket file. Idempotent."""
        if self._thread is None:
            return
        self._stop = True
        self._poke()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.error("control server thread did not stop within %.1f s", timeout_s)
        self._thread = None
        for c in list(self._clients.values()):
            self._drop(c, None)
        for s in (self._lsock, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._sel is not None:
            self._sel.close()
        self._lsock = self._wake_r = self._wake_w = None
        self._sel = None
        try:
            st = os.stat(self.path)
            if self._inode == (st.st_dev, st.st_ino):
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        except OSError as err:
            log.warning("cannot remove control socket %s: %s", self.path, err)

    def restart(self) -> None:
        """Close and start again (same path and settings); the counters carry on.

        Called by the service when :attr:`running` went False (the thread died); the old
        connections are closed, so clients reconnect.

        Raises:
            InitializationError: see :meth:`start`.
        """
        if self.error is not None:
            log.error("restarting the control server after: %r", self.error)
        self.close(timeout_s=1.0)
        self._stop = False
        self.error = None
        self._clients = {}
        self._paused = []
        self._cmds.clear()
        self._c["restarts"] += 1
        self.start()

    def __enter__(self) -> ControlServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """True while the server thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # -- loop side (non-blocking) -----------------------------------------------------------

    @realtime
    def poll_command(self) -> Command | None:
        """Pop the oldest queued command, or None. Never blocks."""
        if self._cmds:
            try:
                return self._cmds.popleft()
            except IndexError:
                return None
        return None

    def reply(self, cmd: Command, ok: bool, reason: str = "", data: Mapping[str, Any] | None = None) -> None:
        """Send the reply to ``cmd`` to the client that sent it (dropped if it is gone). Never blocks."""
        self._outbox_in += 1
        self._outbox.append((cmd.client, proto.reply_message(cmd.id, ok, reason, data)))
        self._poke()

    def publish_event(self, event: Mapping[str, Any]) -> None:
        """Send an event to every connected client (``type`` is set to "event"). Never blocks."""
        msg: dict[str, Any] = {"type": "event"}
        msg.update(event)
        msg["type"] = "event"
        self._outbox_in += 1
        self._outbox.append((None, msg))
        self._poke()

    def stats(self) -> ServerStats:
        """Current counters."""
        dropped = max(0, self._outbox_in - self._outbox_out - len(self._outbox))
        return ServerStats(clients=len(self._clients), outbox_dropped=dropped, **self._c)

    def _poke(self) -> None:
        w = self._wake_w
        if w is None:
            return
        try:
            w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already poked (buffer full) or closing

    # -- server thread ----------------------------------------------------------------------

    def _run(self) -> None:
        failures = 0
        try:
            while not self._stop:
                try:
                    self._step()
                    failures = 0
                except Exception as err:  # counted, logged, and the e-stop path lives on
                    failures += 1
                    self._internal_error("server step", err)
                    if failures >= _STEP_FAILURES_LIMIT:
                        raise
                    time.sleep(0.01)  # a persistent failure must not spin
        except BaseException as err:  # never silently: keep it for the owner and log it
            self.error = err
            log.exception("control server thread died")

    def _internal_error(self, where: str, err: BaseException) -> None:
        self._c["internal_errors"] += 1
        now = time.monotonic()
        if now - self._last_internal_log > 5.0:
            self._last_internal_log = now
            log.error("control server: %s failed (%d so far): %r", where, self._c["internal_errors"], err)

    def _step(self) -> None:
        assert self._sel is not None
        now = time.monotonic()
        timeout = 0.1
        for c in self._clients.values():
            if c.rate_hz > 0:
                timeout = min(timeout, max(0.0, c.next_snap - now))
        if self._paused:
            timeout = min(timeout, max(0.0, min(c.win_start for c in self._paused) + 1.0 - now))
        for key, mask in self._sel.select(timeout):
            if key.data is _LISTEN:
                self._accept()
            elif key.data is _WAKE:
                try:
                    while self._wake_r is not None and self._wake_r.recv(4096):
                        pass
                except (BlockingIOError, OSError):
                    pass
            else:
                c = key.data
                if c.num not in self._clients:
                    continue
                if mask & selectors.EVENT_READ and not c.paused:
                    self._read(c)
                if mask & selectors.EVENT_WRITE and c.num in self._clients:
                    self._flush(c)
        self._deliver_outbox()
        now = time.monotonic()
        self._snapshots(now)
        if self._paused:
            self._resume_paused(now)
        if self.reserved_estop_slots:
            for c in [
                c for c in self._clients.values() if c.restricted and now - c.last_cmd_s > RESTRICTED_IDLE_S
            ]:
                self._drop(c, "idle in a reserved e-stop slot")

    def _resume_paused(self, now: float) -> None:
        keep = []
        for c in self._paused:
            if c.num not in self._clients:
                continue
            if now - c.win_start >= 1.0:
                c.paused = False
                c.win_start = now
                c.win_bytes = 0
                self._set_events(c)
            else:
                keep.append(c)
        self._paused = keep

    def _set_events(self, c: _Client) -> None:
        if self._sel is None or c.num not in self._clients:
            return
        want_w = bool(c.out)
        c.writing = want_w
        ev = (0 if c.paused else selectors.EVENT_READ) | (selectors.EVENT_WRITE if want_w else 0)
        try:
            if ev:
                try:
                    self._sel.modify(c.sock, ev, c)
                except KeyError:
                    self._sel.register(c.sock, ev, c)
            else:
                try:
                    self._sel.unregister(c.sock)
                except KeyError:
                    pass
        except (OSError, ValueError) as err:
            self._drop(c, f"selector: {err}")

    def _accept(self) -> None:
        assert self._lsock is not None
        while True:
            try:
                sock, _ = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                log.warning("control socket accept failed: %s", err)
                return
            sock.setblocking(False)
            now = time.monotonic()
            pid, uid = _peercred(sock)
            general = [c for c in self._clients.values() if not c.restricted]
            same_proc = sum(1 for c in general if pid and c.pid == pid)
            restricted = False
            why = ""
            if len(general) >= self.max_clients:
                restricted, why = True, f"too many clients (max {self.max_clients})"
            elif same_proc >= self.max_clients_per_process:
                self._c["refused_process"] += 1
                restricted, why = (
                    True,
                    f"too many connections from process {pid} (max {self.max_clients_per_process})",
                )
            if restricted:
                res = sorted((c for c in self._clients.values() if c.restricted), key=lambda c: c.last_cmd_s)
                if self.reserved_estop_slots <= 0:
                    self._c["refused_full"] += 1
                    try:
                        sock.send(proto.encode_message(proto.reply_message(None, False, why)))
                    except OSError:
                        pass
                    sock.close()
                    continue
                if len(res) >= self.reserved_estop_slots:
                    self._drop(res[0], "reserved e-stop slot needed by a newer connection")
                self._c["refused_full"] += 1
                self._c["restricted"] += 1
            c = _Client(
                next(self._nums), sock, now, pid, uid, restricted, burst=max(1.0, self.max_commands_per_s)
            )
            self._clients[c.num] = c
            assert self._sel is not None
            self._sel.register(sock, selectors.EVENT_READ, c)
            self._c["accepted"] += 1
            # first line on every connection: the protocol version and its schemas
            self._queue(c, proto.hello_event())
            if restricted:
                self._queue(
                    c,
                    proto.reply_message(
                        None, False, f"{why}: this connection accepts only estop and get_status"
                    ),
                )
            log.debug(
                "control client %d connected (pid %d, uid %d%s)",
                c.num,
                pid,
                uid,
                ", reserved e-stop slot" if restricted else "",
            )

    def _drop(self, c: _Client, why: str | None) -> None:
        if self._clients.pop(c.num, None) is None:
            return
        if why:
            log.info("control client %d dropped: %s", c.num, why)
        try:
            if self._sel is not None:
                self._sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._drop(c, f"read error: {err}")
            return
        if not data:
            self._drop(c, None)
            return
        now = time.monotonic()
        if now - c.win_start >= 1.0:
            c.win_start = now
            c.win_bytes = 0
        c.win_bytes += len(data)
        for line in c.lines.feed(data):
            try:
                self._handle_line(c, line, now)
            except Exception as err:  # noqa: BLE001 - never let one line end the e-stop path
                self._internal_error("handling a line", err)
                self._queue(
                    c,
                    proto.reply_message(None, False, f"internal error ({type(err).__name__}); line dropped"),
                )
            if c.num not in self._clients:
                return
        if c.lines.overflowed:
            self._c["dropped_protocol"] += 1
            self._queue(
                c,
                proto.reply_message(
                    None, False, f"line too long (allowed: <= {proto.MAX_LINE_BYTES} bytes); closing"
                ),
            )
            self._flush(c)
            self._drop(c, "line too long")
            return
        if c.win_bytes > self.max_read_bytes_per_s and not c.paused:
            # the kernel's buffer holds the rest back; this client costs nothing until its window ends
            c.paused = True
            self._c["read_paused"] += 1
            self._paused.append(c)
            self._set_events(c)

    def _take_token(self, c: _Client, now: float) -> bool:
        rate = self.max_commands_per_s
        if rate <= 0:
            return True
        tok = c.tokens + (now - c.tokens_t) * rate
        c.tokens_t = now
        burst = max(1.0, rate)
        if tok > burst:
            tok = burst
        if tok >= 1.0:
            c.tokens = tok - 1.0
            return True
        c.tokens = tok
        return False

    def _rate_drop(self, c: _Client, now: float) -> None:
        self._c["rate_limited"] += 1
        c.dropped_lines += 1
        if now - c.last_drop_reply_s >= 1.0:  # one notice a second, not one a line
            c.last_drop_reply_s = now
            self._queue(
                c,
                proto.reply_message(
                    None,
                    False,
                    f"rate limited: over {self.max_commands_per_s:g} commands/s "
                    f"(control.max_commands_per_s); {c.dropped_lines} line(s) dropped so far; estop is never limited",
                ),
            )

    def _handle_line(self, c: _Client, line: bytes, now: float) -> None:
        allowed = self._take_token(c, now)
        if not allowed and b"estop" not in line:  # over the rate: dropped unparsed (cheap)
            self._rate_drop(c, now)
            return
        try:
            cmd = proto.parse_line(line, client=c.num, received_s=now)
        except proto.ProtocolError as err:
            self._c["rejected"] += 1
            self._queue(c, proto.reply_message(err.cmd_id, False, err.reason))
            return
        if not allowed and cmd.name != "estop":
            self._rate_drop(c, now)
            return
        self._c["commands"] += 1
        if c.restricted:
            if cmd.name not in _RESTRICTED_COMMANDS:
                self._queue(
                    c,
                    proto.reply_message(
                        cmd.id,
                        False,
                        "refused: this connection is in a reserved e-stop "
                        "slot (the service is full); it accepts only estop and get_status",
                    ),
                )
                return
            c.last_cmd_s = now
        if cmd.name == "estop":
            # first in line for the loop, and never refused as busy; a flood of them is bounded:
            # past twice the queue, one e-stop is already waiting at the head
            if len(self._cmds) >= 2 * self.max_queue and self._cmds and self._cmds[0].name == "estop":
                self._c["queue_full"] += 1
                self._queue(c, proto.reply_message(cmd.id, True, "e-stop already pending"))
            else:
                self._cmds.appendleft(cmd)
        elif cmd.name == "subscribe":
            asked = float(cmd.args["rate_hz"])
            c.rate_hz = min(asked, self.max_rate_hz)
            c.next_snap = now
            if c.rate_hz < asked:
                self._queue(
                    c,
                    proto.reply_message(
                        cmd.id,
                        True,
                        f"served at {c.rate_hz:g} Hz, the service's limit (service.snapshot_rate_hz)",
                        {"rate_hz": c.rate_hz, "requested_hz": asked},
                    ),
                )
            else:
                self._queue(c, proto.reply_message(cmd.id, True, "", {"rate_hz": c.rate_hz}))
        elif cmd.name == "presence":
            self.presence_s = now
            self.presence_count += 1
            self._queue(c, proto.reply_message(cmd.id, True, ""))
        elif cmd.name == "unsubscribe":
            c.rate_hz = 0.0
            self._queue(c, proto.reply_message(cmd.id, True, ""))
        elif cmd.name == "describe":
            self._queue(c, proto.reply_message(cmd.id, True, "", proto.message_schemas()))
        elif cmd.name == "get_status":
            snap = self._snapshot()
            if snap is None:
                self._queue(
                    c, proto.reply_message(cmd.id, False, "status unavailable (snapshot provider failed)")
                )
            else:
                self._queue(c, proto.reply_message(cmd.id, True, "", snap))
        elif len(self._cmds) >= self.max_queue:
            self._c["queue_full"] += 1
            self._queue(
                c, proto.reply_message(cmd.id, False, f"busy: {self.max_queue} commands waiting for the loop")
            )
        else:
            self._cmds.append(cmd)

    def _snapshot(self) -> dict[str, Any] | None:
        try:
            return dict(self._provider())
        except Exception as err:  # noqa: BLE001 - the provider is foreign code: it must not kill the server
            self._c["provider_errors"] += 1
            now = time.monotonic()
            if now - self._last_provider_log > 10.0:
                self._last_provider_log = now
                log.error("snapshot provider failed: %r", err)
            return None

    def _queue(self, c: _Client, msg: Mapping[str, Any]) -> None:
        try:
            data = proto.encode_message(msg)
        except ValueError as err:
            log.error("control message not sent: %s", err)
            return
        self._queue_bytes(c, data)

    def _queue_bytes(self, c: _Client, data: bytes) -> None:
        if c.num not in self._clients or c.write_closed:
            return
        c.out += data
        if len(c.out) > self.max_out_bytes:
            self._c["dropped_slow"] += 1
            self._drop(c, f"not reading (more than {self.max_out_bytes} bytes unsent)")
            return
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        if c.out:
            try:
                n = c.sock.send(c.out)
                del c.out[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as err:
                # A peer that closed its end (EPIPE) may still have lines in our receive buffer,
                # an e-stop among them: those are served, and the read side drops it at EOF.
                # Only its output is discarded from here on.
                log.debug("control client %d: write error (%s); reading what it sent", c.num, err)
                c.write_closed = True
                c.out.clear()
        want = bool(c.out)
        if want != c.writing and self._sel is not None:
            self._set_events(c)

    def _deliver_outbox(self) -> None:
        while self._outbox:
            try:
                target, msg = self._outbox.popleft()
            except IndexError:
                return
            self._outbox_out += 1
            try:
                data = proto.encode_message(msg)
            except ValueError as err:
                log.error("control message not sent: %s", err)
                continue
            if target is None:
                for c in list(self._clients.values()):
                    self._queue_bytes(c, data)
            else:
                client = self._clients.get(target)
                if client is not None:
                    self._queue_bytes(client, data)

    def _snapshots(self, now: float) -> None:
        due = [c for c in self._clients.values() if c.rate_hz > 0 and now >= c.next_snap]
        if not due:
            return
        snap = self._snapshot()
        data = None
        if snap is not None:
            try:
                data = proto.encode_message(proto.snapshot_message(snap))
            except ValueError as err:
                log.error("snapshot not sent: %s", err)
        for c in due:
            period = 1.0 / c.rate_hz
            c.next_snap += period
            if c.next_snap <= now:
                c.next_snap = now + period
            if data is not None:
                self._c["snapshots_sent"] += 1
                self._queue_bytes(c, data)


__all__ = [
    "RESTRICTED_IDLE_S",
    "SYSTEM_SOCKET_PATH",
    "send_estop",
    "ConnectionClosed",
    "ControlClient",
    "ControlServer",
    "ServerStats",
    "SnapshotProvider",
    "default_socket_path",
]
