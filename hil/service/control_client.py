"""The client side of the service's control socket: where the socket is, and a blocking client.

* :func:`default_socket_path` (and :data:`SYSTEM_SOCKET_PATH`): the one rule the service, the
  dashboard and the tools share for where the socket is;
* :class:`ControlClient`: a blocking client (tests, the dashboard, ``hil demo``), and
  :func:`send_estop`, the one-shot e-stop.

This module needs only the line protocol (:mod:`hil.service.protocol`) and the bottom package, never
the server (:mod:`hil.service.control`, which re-exports these names): the dashboard imports
this and the protocol, and nothing else of the service (import-linter contract in pyproject.toml).
"""

from __future__ import annotations

import collections
import itertools
import logging
import os
import socket
import stat
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from hil.errors import HilTimeoutError, NotAvailableError, OperationError
from hil.service import protocol as proto

log = logging.getLogger("hil.service.control")  # one logger for both ends of the control socket


SYSTEM_SOCKET_PATH = Path("/run/rehab-hil/control.sock")
"""The service's socket when it runs as root or as the systemd unit (``RuntimeDirectory``)."""


def default_socket_path() -> Path:
    """The control socket's default path, the same for the service and the dashboard.

    * ``/run/rehab-hil/control.sock`` (:data:`SYSTEM_SOCKET_PATH`) when running as root, or when
      ``/run/rehab-hil`` exists: the systemd unit's ``RuntimeDirectory``, so that a clinician's
      dashboard finds the system service whatever its own runtime directory is;
    * else ``$XDG_RUNTIME_DIR/rehab-hil/control.sock`` if ``XDG_RUNTIME_DIR`` is set, absolute,
      a directory, owned by this user or root and writable by nobody else (systemd's
      ``/run/user/$UID``, mode 0700);
    * else ``/tmp/rehab-hil-$UID/control.sock``.

    Whatever the path, the server refuses a socket directory that someone else could change
    when it starts (:func:`hil.config.trusted_dirs.check_trusted_dir`): a directory pre-created by
    another user is never used.
    """
    uid = os.geteuid()
    if uid == 0 or SYSTEM_SOCKET_PATH.parent.is_dir():
        return SYSTEM_SOCKET_PATH
    xdg = os.environ.get("XDG_RUNTIME_DIR", "")
    if xdg and os.path.isabs(xdg):
        try:
            st = os.stat(xdg)
            if stat.S_ISDIR(st.st_mode) and st.st_uid in (uid, 0) and not stat.S_IMODE(st.st_mode) & 0o022:
                return Path(xdg) / "rehab-hil" / "control.sock"
        except OSError:
            pass
    return Path(f"/tmp/rehab-hil-{uid}") / "control.sock"


def send_estop(path: str | Path | None = None, *, timeout_s: float = 1.0) -> dict[str, Any]:
    """One-shot e-stop: connect, send ``estop``, wait for its reply, close.

    It gets through when every ordinary slot is taken (a reserved e-stop slot accepts it).

    Returns:
        The reply message.

    Raises:
        NotAvailableError: Nothing is listening at ``path``.
        HilTimeoutError: No reply within ``timeout_s``.
        ConnectionClosed: The service closed the connection first.
    """
    with ControlClient(path, timeout_s=timeout_s) as c:
        return c.request("estop", timeout_s=timeout_s)


class ConnectionClosed(OperationError):
    """The other end of the control socket closed the connection."""


class ControlClient:
    """Blocking client of the control socket (tests, the dashboard, ``hil demo``).

    Messages that arrive while :meth:`request` waits for its reply (snapshots, events, other
    replies) are kept, in order, and returned by :meth:`recv` / :meth:`messages`.

    Args:
        path: Socket path (default :func:`default_socket_path`).
        timeout_s: Default timeout for connect/request/recv (s).

    Raises:
        NotAvailableError (from :meth:`connect`): nothing is listening at ``path``.
    """

    def __init__(self, path: str | Path | None = None, *, timeout_s: float = 5.0) -> None:
        self.path = Path(path) if path is not None else default_socket_path()
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._lines = proto.LineBuffer(proto.MAX_LINE_BYTES + 1)
        self._backlog: collections.deque[dict[str, Any]] = collections.deque()
        self._ids = itertools.count(1)
        self._closed_by_peer = False
        self.hello: dict[str, Any] | None = None
        """The service's ``hello`` (protocol version, schemas) once read; never in :meth:`recv`."""

    def connect(self) -> ControlClient:
        """Connect. Returns self.

        Raises:
            NotAvailableError: No socket or nothing listening.
        """
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(self.timeout_s)
        try:
            s.connect(str(self.path))
        except (FileNotFoundError, ConnectionRefusedError) as err:
            s.close()
            raise NotAvailableError(
                f"no rehab-hil service is listening at {self.path} ({err.strerror})"
            ) from None
        except PermissionError as err:
            s.close()
            raise NotAvailableError(
                f"permission denied on {self.path}: ask for membership of its group"
            ) from err
        except OSError:
            s.close()
            raise
        self._sock = s
        return self

    def __enter__(self) -> ControlClient:
        return self.connect() if self._sock is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection. Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def send(self, cmd: str, args: Mapping[str, Any] | None = None, *, cmd_id: int | None = None) -> int:
        """Send a command without waiting. Returns its id.

        Raises:
            ConnectionClosed: Not connected or the service went away.
        """
        i = next(self._ids) if cmd_id is None else cmd_id
        self.send_raw(proto.encode_message(proto.command_message(i, cmd, args)))
        return i

    def send_raw(self, data: bytes) -> None:
        """Send raw bytes (tests use this to send malformed lines).

        Raises:
            ConnectionClosed: Not connected or the service went away.
        """
        if self._sock is None:
            raise ConnectionClosed(f"not connected to {self.path}")
        try:
            self._sock.sendall(data)
        except (BrokenPipeError, ConnectionResetError) as err:
            raise ConnectionClosed(f"service at {self.path} closed the connection") from err

    def _read_more(self, deadline: float) -> bool:
        if self._sock is None:
            raise ConnectionClosed(f"not connected to {self.path}")
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        self._sock.settimeout(remaining)
        try:
            data = self._sock.recv(65536)
        except (TimeoutError, BlockingIOError):
            return False
        except (ConnectionResetError, BrokenPipeError) as err:
            raise ConnectionClosed(f"service at {self.path} closed the connection") from err
        if not data:
            raise ConnectionClosed(f"service at {self.path} closed the connection")
        for line in self._lines.feed(data):
            try:
                msg = proto.decode_message(line)
            except ValueError:
                log.warning("control client: ignoring a malformed line from the service")
                continue
            if self.hello is None and msg.get("type") == "event" and msg.get("kind") == "hello":
                self.hello = msg  # the connection's first line: version and schemas, kept apart
                continue
            self._backlog.append(msg)
        return True

    def recv(self, timeout_s: float | None = None) -> dict[str, Any] | None:
        """Next message (reply, snapshot or event), or None on timeout.

        Raises:
            ConnectionClosed: The service closed the connection (after the backlog is empty).
        """
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while not self._backlog:
            if not self._read_more(deadline):
                return None
        return self._backlog.popleft()

    def messages(self, timeout_s: float | None = None) -> Iterator[dict[str, Any]]:
        """Yield messages until none arrives within ``timeout_s`` or the connection closes."""
        while True:
            try:
                m = self.recv(timeout_s)
            except ConnectionClosed:
                return
            if m is None:
                return
            yield m

    def request(
        self, cmd: str, args: Mapping[str, Any] | None = None, *, timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Send a command and wait for its reply; other messages are kept for :meth:`recv`.

        Returns:
            The reply message (``ok``, ``reason``, ``data``).

        Raises:
            HilTimeoutError: No reply within the timeout.
            ConnectionClosed: The service went away.
        """
        i = self.send(cmd, args)
        return self.wait_reply(i, timeout_s=timeout_s)

    def wait_reply(self, cmd_id: int, *, timeout_s: float | None = None) -> dict[str, Any]:
        """Wait for the reply with ``id == cmd_id`` (other messages stay queued).

        Raises:
            HilTimeoutError: No reply within the timeout.
            ConnectionClosed: The service went away.
        """
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        scanned = 0
        while True:
            for idx in range(scanned, len(self._backlog)):
                m = self._backlog[idx]
                if m.get("type") == "reply" and m.get("id") == cmd_id:
                    del self._backlog[idx]
                    return m
            scanned = len(self._backlog)
            if not self._read_more(deadline) and time.monotonic() >= deadline:
                raise HilTimeoutError(f"no reply to command {cmd_id} from {self.path} within the timeout")

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], *, timeout_s: float | None = None
    ) -> dict[str, Any]:
        """Consume messages until one satisfies ``predicate``; return it.

        Raises:
            HilTimeoutError: None did within the timeout.
            ConnectionClosed: The service went away.
        """
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            while self._backlog:
                m = self._backlog.popleft()
                if predicate(m):
                    return m
            if not self._read_more(deadline) and time.monotonic() >= deadline:
                raise HilTimeoutError(f"no matching message from {self.path} within the timeout")


__all__ = [
    "SYSTEM_SOCKET_PATH",
    "ConnectionClosed",
    "ControlClient",
    "default_socket_path",
    "send_estop",
]
