"""The dashboard's link to the service: one background thread owns the control socket.

Why a thread of its own: the UI thread must never block on socket I/O, and a hung or dead service
must never hang the UI (nor can a hung UI slow the service: the link keeps reading, and the service
drops slow clients anyway). The thread connects, subscribes, reads snapshots, events and replies,
writes queued commands with a timeout, and reconnects with a capped back-off when the connection
is lost, refused, or goes silent.

The UI side calls only non-blocking methods: :meth:`ServiceLink.send` (returns a
:class:`concurrent.futures.Future` of a :class:`Reply`), :meth:`ServiceLink.latest_snapshot`,
:meth:`ServiceLink.drain` (link changes, service events, command outcomes) and
:attr:`ServiceLink.status`.

Wire format (docs/reference/protocol.md): newline-delimited UTF-8 JSON, one object per line,
at most 64 KiB per line. Requests are ``{"id", "cmd", "args"}``; the service answers with
``{"type": "reply", ...}`` and streams ``{"type": "snapshot", ...}`` and ``{"type": "event", ...}``.
Argument ranges are validated by the service (``hil.service.protocol``), not here.
"""

from __future__ import annotations

import enum
import itertools
import logging
import math
import os
import queue
import select
import socket
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from hil.errors import HilError, HilTimeoutError, OperationError
from hil.service import control_client, protocol

log = logging.getLogger(__name__)

UI_ALIVE_S = 0.5
"""The presence keepalive goes out only while the UI has said it runs within this long (s)."""
PRESENCE_PERIOD_S = 0.25
"""The dashboard's keepalive period (s): four per second against the service's 1 s default."""

#: Maximum length of one line on the control socket (owned by hil.service.protocol).
MAX_LINE_BYTES = protocol.MAX_LINE_BYTES


#: The service's default control socket: the one rule the service and its clients share.
default_socket_path = control_client.default_socket_path


class LinkPhase(enum.Enum):
    """State of the link to the service."""

    CONNECTING = "CONNECTING"  # first attempt, not yet connected
    CONNECTED = "CONNECTED"  # connected and snapshots arriving
    SILENT = "SILENT"  # connected, but no snapshot for longer than stale_after_s
    LOST = "LOST"  # not connected; retrying
    CLOSED = "CLOSED"  # close() was called


#: Allowed link transitions (the thread only moves along these).
LINK_TRANSITIONS: dict[LinkPhase, frozenset[LinkPhase]] = {
    LinkPhase.CONNECTING: frozenset({LinkPhase.CONNECTED, LinkPhase.LOST, LinkPhase.CLOSED}),
    LinkPhase.CONNECTED: frozenset({LinkPhase.SILENT, LinkPhase.LOST, LinkPhase.CLOSED}),
    LinkPhase.SILENT: frozenset({LinkPhase.CONNECTED, LinkPhase.LOST, LinkPhase.CLOSED}),
    LinkPhase.LOST: frozenset({LinkPhase.CONNECTED, LinkPhase.LOST, LinkPhase.CLOSED}),
    LinkPhase.CLOSED: frozenset(),
}


class NotConnectedError(OperationError):
    """A command could not be sent: the link to the service is down (the reason says why)."""


class ServiceProtocolError(OperationError):
    """The service sent something that is not the agreed protocol (line too long, not JSON)."""


@dataclass(frozen=True)
class LinkStatus:
    """A snapshot of the link's state for display.

    Attributes:
        phase: The link phase.
        socket_path: The control socket path.
        since_s: ``time.monotonic()`` when the phase was entered, s.
        attempts: Failed connection attempts since the last success.
        connections: Successful connections so far (``> 1`` means it reconnected).
        last_error: Why the last connection failed or ended ('' if none).
    """

    phase: LinkPhase
    socket_path: str
    since_s: float
    attempts: int = 0
    connections: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class Reply:
    """The service's reply to one command.

    Attributes:
        id: Request id.
        cmd: Command name sent.
        ok: True if the service accepted the command.
        reason: The service's reason (why it was refused, or a note).
        data: Reply payload.
        rtt_s: Time from sending to the reply, s.
    """

    id: int
    cmd: str
    ok: bool
    reason: str
    data: Mapping[str, Any]
    rtt_s: float


@dataclass(frozen=True)
class CommandOutcome:
    """What became of a command sent by the UI: a :class:`Reply`, or an error (not connected,
    timeout, connection lost before the reply)."""

    cmd: str
    args: Mapping[str, Any]
    reply: Reply | None = None
    error: str = ""


@dataclass(frozen=True)
class LinkChange:
    """The link changed phase (drained by the UI)."""

    status: LinkStatus


@dataclass(frozen=True)
class ServiceEvent:
    """An ``{"type": "event", ...}`` message from the service."""

    message: Mapping[str, Any]


@dataclass
class _Pending:
    cmd: str
    args: Mapping[str, Any]
    future: Future
    sent_s: float = 0.0
    deadline_s: float = 0.0
    payload: bytes = b""
    internal: bool = False
    request_id: int = 0


def encode_request(request_id: int, cmd: str, args: Mapping[str, Any]) -> bytes:
    """One request line (``hil.service.protocol`` builders): ``{"id", "cmd", "args"}`` + newline, UTF-8.

    Raises:
        ServiceProtocolError: the arguments cannot be encoded as JSON or the line exceeds 64 KiB.
    """
    try:
        return protocol.encode_message(protocol.command_message(request_id, cmd, args))
    except (TypeError, ValueError) as err:
        raise ServiceProtocolError(f"command {cmd!r} cannot be sent: {err}") from err


def decode_line(line: bytes) -> dict[str, Any]:
    """Decode one line from the service into a JSON object (``hil.service.protocol.decode_message``).

    Raises:
        ServiceProtocolError: not UTF-8 JSON or not an object.
    """
    try:
        return protocol.decode_message(line)
    except (UnicodeDecodeError, ValueError) as err:
        raise ServiceProtocolError(f"not a JSON object line from the service: {err}") from err


class ServiceLink:
    """A self-reconnecting client of the service's control socket, run in a daemon thread.

    Args:
        socket_path: Path of the service's control socket.
        rate_hz: Snapshot rate to subscribe at, Hz (the service validates 1..50).
        connect_timeout_s: Timeout of one connection attempt, s.
        reply_timeout_s: A command without a reply after this long fails with a timeout, s.
        write_timeout_s: A write that cannot complete in this time drops the connection, s.
        stale_after_s: No snapshot for this long: phase SILENT, s.
        dead_after_s: No snapshot for this long: the connection is dropped and re-made, s.
        retry_min_s: First reconnect delay, s (doubles per failure up to ``retry_max_s``).
        retry_max_s: Longest reconnect delay, s.
        on_snapshot: Called in the link thread with every snapshot (keep it cheap; exceptions are
            logged and swallowed so they cannot kill the link).
        presence_period_s: Send the clinician-presence keepalive (the ``presence`` command) this
            often while connected, s; None: never (a tool, not a clinician's dashboard). It is
            sent only while the UI says it is alive (:meth:`ui_alive`, within
            :data:`UI_ALIVE_S`): a hung UI, like a dead or stopped process, stops it, and the
            service holds an exercise the dashboard watched (``control.presence``).
    """

    def __init__(
        self,
        socket_path: str | os.PathLike[str],
        *,
        rate_hz: float = 20.0,
        connect_timeout_s: float = 1.0,
        reply_timeout_s: float = 2.0,
        write_timeout_s: float = 1.0,
        stale_after_s: float = 1.5,
        dead_after_s: float = 5.0,
        retry_min_s: float = 0.2,
        retry_max_s: float = 2.0,
        on_snapshot: Callable[[Mapping[str, Any]], None] | None = None,
        presence_period_s: float | None = None,
    ) -> None:
        self.socket_path = str(socket_path)
        self.presence_period_s = presence_period_s
        self._ui_alive_s = -math.inf  # when the UI last said it runs (monotonic s)
        self._presence_sent_s = -math.inf
        self.presence_sent = 0
        self.rate_hz = rate_hz
        self.connect_timeout_s = connect_timeout_s
        self.reply_timeout_s = reply_timeout_s
        self.write_timeout_s = write_timeout_s
        self.stale_after_s = stale_after_s
        self.dead_after_s = dead_after_s
        self.retry_min_s = retry_min_s
        self.retry_max_s = retry_max_s
        self.on_snapshot = on_snapshot
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._status = LinkStatus(LinkPhase.CONNECTING, self.socket_path, time.monotonic())
        self._snapshot: Mapping[str, Any] | None = None
        self._snapshot_seq = 0
        self._snapshot_rx_s = 0.0
        self._outbox: queue.SimpleQueue[_Pending] = queue.SimpleQueue()
        self._inbox: queue.SimpleQueue[LinkChange | ServiceEvent | CommandOutcome] = queue.SimpleQueue()
        self._closing = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._thread: threading.Thread | None = None
        self.snapshots_received = 0

    # ---------------------------------------------------------------- UI-side API (non-blocking)
    def ui_alive(self) -> None:
        """The UI is running (called from its refresh): the presence keepalive may go out."""
        self._ui_alive_s = time.monotonic()

    def start(self) -> ServiceLink:
        """Start the link thread (idempotent). Returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="hil-dashboard-link", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the socket (idempotent); pending commands fail."""
        if self._closing.is_set():
            return
        self._closing.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout_s)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> ServiceLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def status(self) -> LinkStatus:
        """The present link status."""
        with self._lock:
            return self._status

    def latest_snapshot(self) -> tuple[int, Mapping[str, Any] | None]:
        """``(sequence number, latest snapshot or None)``; the number grows with every snapshot."""
        with self._lock:
            return self._snapshot_seq, self._snapshot

    def drain(self) -> list[LinkChange | ServiceEvent | CommandOutcome]:
        """Everything that happened since the last call, oldest first."""
        items = []
        while True:
            try:
                items.append(self._inbox.get_nowait())
            except queue.Empty:
                return items

    def send(self, cmd: str, args: Mapping[str, Any] | None = None) -> Future:
        """Queue a command for the service; never blocks.

        Returns:
            A Future resolving to the :class:`Reply`, or failing with :class:`NotConnectedError`
            (link down: the command is NOT queued for later, a stale command must never fire on
            reconnect), :class:`HilTimeoutError` (no reply in ``reply_timeout_s``) or
            :class:`ServiceProtocolError`. The outcome is also delivered through :meth:`drain`.
        """
        args = dict(args or {})
        fut: Future = Future()
        pending = _Pending(cmd, args, fut)
        phase = self.status.phase
        if phase not in (LinkPhase.CONNECTED, LinkPhase.SILENT):
            st = self.status
            why = f"not connected to the service ({st.phase.value}" + (
                f": {st.last_error})" if st.last_error else ")"
            )
            self._finish(pending, error=NotConnectedError(why))
            return fut
        try:
            pending.request_id = next(self._ids)
            pending.payload = encode_request(pending.request_id, cmd, args)
        except ServiceProtocolError as err:
            self._finish(pending, error=err)
            return fut
        self._outbox.put(pending)
        self._wake()
        return fut

    # ---------------------------------------------------------------- link thread
    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:  # pipe full (already woken) or closed
            pass

    def _set_phase(self, phase: LinkPhase, *, error: str | None = None, connected: bool = False) -> None:
        with self._lock:
            old = self._status
            if phase == old.phase and error is None:
                return
            if phase != old.phase and phase not in LINK_TRANSITIONS[old.phase]:
                log.error("link: illegal transition %s -> %s ignored", old.phase, phase)
                return
            attempts = 0 if connected else (old.attempts + 1 if phase == LinkPhase.LOST else old.attempts)
            self._status = LinkStatus(
                phase,
                self.socket_path,
                time.monotonic() if phase != old.phase else old.since_s,
                attempts,
                old.connections + (1 if connected else 0),
                old.last_error if error is None else error,
            )
            status = self._status
        self._inbox.put(LinkChange(status))

    def _finish(
        self, pending: _Pending, *, reply: Reply | None = None, error: Exception | None = None
    ) -> None:
        if pending.future.done():
            return
        if reply is not None:
            pending.future.set_result(reply)
        else:
            pending.future.set_exception(error or HilError("unknown error"))
        if not pending.internal:
            self._inbox.put(
                CommandOutcome(pending.cmd, pending.args, reply, "" if reply is not None else str(error))
            )

    def _run(self) -> None:
        delay_s = self.retry_min_s
        while not self._closing.is_set():
            sock = None
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                sock.settimeout(self.connect_timeout_s)
                sock.connect(self.socket_path)
            except OSError as err:
                if sock is not None:
                    sock.close()
                self._fail_outbox(f"not connected: {err}")
                self._set_phase(
                    LinkPhase.LOST, error=f"cannot connect to {self.socket_path}: {err.strerror or err}"
                )
                self._closing.wait(delay_s)
                delay_s = min(self.retry_max_s, delay_s * 2)
                continue
            try:
                delay_s = self.retry_min_s
                self._serve(sock)
                reason = "closed"
            except (OSError, ServiceProtocolError, HilTimeoutError) as err:
                reason = str(err) or type(err).__name__
            except Exception as err:  # never let the link thread die silently
                log.exception("link thread: unexpected error")
                reason = f"internal error: {err!r}"
            finally:
                sock.close()
            # A command queued while the connection died must not fire on the next connection.
            self._fail_outbox(f"connection lost: {reason}")
            if self._closing.is_set():
                break
            self._set_phase(LinkPhase.LOST, error=f"connection lost: {reason}")
            self._closing.wait(self.retry_min_s)
        self._fail_outbox("dashboard closing")
        with self._lock:
            old = self._status
            self._status = LinkStatus(
                LinkPhase.CLOSED,
                self.socket_path,
                time.monotonic(),
                old.attempts,
                old.connections,
                old.last_error,
            )

    def _fail_outbox(self, why: str) -> None:
        while True:
            try:
                pending = self._outbox.get_nowait()
            except queue.Empty:
                return
            self._finish(pending, error=NotConnectedError(why))

    def _serve(self, sock: socket.socket) -> None:
        sock.settimeout(self.write_timeout_s)
        pending: dict[int, _Pending] = {}
        lines = protocol.LineBuffer()
        # Subscribe first; its reply tells us the service speaks our protocol.
        sub = _Pending("subscribe", {"rate_hz": self.rate_hz}, Future(), internal=True)
        sub_id = next(self._ids)
        sub.payload = encode_request(sub_id, sub.cmd, sub.args)
        self._write(sock, sub, pending, sub_id)
        connected_at = time.monotonic()
        with self._lock:
            self._snapshot_rx_s = connected_at
        self._set_phase(LinkPhase.CONNECTED, error="", connected=True)
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                # outgoing commands
                while True:
                    try:
                        item = self._outbox.get_nowait()
                    except queue.Empty:
                        break
                    self._write(sock, item, pending, item.request_id)
                # the clinician-presence keepalive, while the UI runs
                if (
                    self.presence_period_s is not None
                    and now - self._presence_sent_s >= self.presence_period_s
                    and now - self._ui_alive_s <= UI_ALIVE_S
                ):
                    self._presence_sent_s = now
                    item = _Pending("presence", {}, Future(), internal=True)
                    pid = next(self._ids)
                    item.payload = encode_request(pid, item.cmd, item.args)
                    self._write(sock, item, pending, pid)
                    self.presence_sent += 1
                # reply deadlines
                for req_id in [i for i, p in pending.items() if p.deadline_s <= now]:
                    p = pending.pop(req_id)
                    self._finish(
                        p, error=HilTimeoutError(f"no reply to {p.cmd!r} within {self.reply_timeout_s:g} s")
                    )
                    if p.internal and p.cmd == "subscribe":  # a keepalive's lost reply is no error
                        raise HilTimeoutError(
                            f"service did not answer subscribe within {self.reply_timeout_s:g} s"
                        )
                # liveness
                with self._lock:
                    silent_s = now - self._snapshot_rx_s
                if silent_s > self.dead_after_s:
                    raise HilTimeoutError(f"service silent for {silent_s:.1f} s")
                phase = self.status.phase
                if silent_s > self.stale_after_s and phase == LinkPhase.CONNECTED:
                    self._set_phase(LinkPhase.SILENT, error=f"no snapshot for {silent_s:.1f} s")
                elif silent_s <= self.stale_after_s and phase == LinkPhase.SILENT:
                    self._set_phase(LinkPhase.CONNECTED, error="")
                readable, _, _ = select.select([sock, self._wake_r], [], [], 0.1)
                if self._wake_r in readable:
                    try:
                        os.read(self._wake_r, 4096)
                    except OSError:
                        pass
                if sock in readable:
                    chunk = sock.recv(65536)
                    if not chunk:
                        raise OSError("the service closed the connection")
                    for line in lines.feed(chunk):
                        self._dispatch(decode_line(line), pending)
                    if lines.overflowed:
                        raise ServiceProtocolError(f"line from the service over {MAX_LINE_BYTES} bytes")
        finally:
            for p in pending.values():
                self._finish(p, error=NotConnectedError(f"connection lost before the reply to {p.cmd!r}"))

    def _write(self, sock: socket.socket, item: _Pending, pending: dict[int, _Pending], req_id: int) -> None:
        item.sent_s = time.monotonic()
        item.deadline_s = item.sent_s + self.reply_timeout_s
        pending[req_id] = item
        try:
            sock.sendall(item.payload)
        except TimeoutError as err:
            raise HilTimeoutError(f"write to the service blocked for {self.write_timeout_s:g} s") from err

    def _dispatch(self, msg: dict[str, Any], pending: dict[int, _Pending]) -> None:
        kind = msg.get("type")
        if kind == "snapshot":
            now = time.monotonic()
            with self._lock:
                self._snapshot = msg
                self._snapshot_seq += 1
                self._snapshot_rx_s = now
            self.snapshots_received += 1
            if self.on_snapshot is not None:
                try:
                    self.on_snapshot(msg)
                except Exception:  # a recorder bug must not kill the link
                    log.exception("on_snapshot callback failed")
        elif kind == "reply":
            req_id = msg.get("id")
            p = pending.pop(req_id, None) if isinstance(req_id, int) else None
            if p is None:
                log.debug("reply to unknown id %r ignored", req_id)
                return
            data = msg.get("data")
            reply = Reply(
                req_id,
                p.cmd,
                bool(msg.get("ok")),
                str(msg.get("reason") or ""),
                data if isinstance(data, Mapping) else {},
                time.monotonic() - p.sent_s,
            )
            self._finish(p, reply=reply)
            if p.cmd == "presence" and not reply.ok:  # a service that has no keepalive
                log.warning("the service refused the presence keepalive: %s", reply.reason)
                self.presence_period_s = None
                return
            if p.internal and not reply.ok:
                raise ServiceProtocolError(f"the service refused subscribe: {reply.reason}")
        elif kind == "event":
            self._inbox.put(ServiceEvent(msg))
        else:
            log.debug("message of unknown type %r ignored", kind)


__all__ = [
    "CommandOutcome",
    "LINK_TRANSITIONS",
    "LinkChange",
    "LinkPhase",
    "LinkStatus",
    "MAX_LINE_BYTES",
    "NotConnectedError",
    "ServiceProtocolError",
    "Reply",
    "ServiceEvent",
    "PRESENCE_PERIOD_S",
    "ServiceLink",
    "UI_ALIVE_S",
    "decode_line",
    "default_socket_path",
    "encode_request",
]
