"""systemd's notification protocol, in the standard library: ``READY=1`` once the service can
be reached, ``WATCHDOG=1`` while its loop is healthy, ``STOPPING=1`` on the way out.

The protocol (sd_notify(3)): one datagram of newline-separated ``KEY=VALUE`` lines to the
AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` is the abstract namespace). With
``WatchdogSec=`` in the unit, systemd sets ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``) and
restarts the service when no ``WATCHDOG=1`` arrives within it.

Who pings: the housekeeping thread, never the 1 kHz tick (the tick blocks on nothing, and a
socket send may block). It pings only while the loop is *healthy*: its last tick ended less
than :data:`LOOP_STALE_S` ago. A hung tick or a stopped loop therefore stops the pings, and
systemd's restart brings the service up in IDLE (the drive's own heartbeat reaction holds the
arm meanwhile: docs/design.md, docs/hazards.md). Outside systemd ``$NOTIFY_SOCKET`` is unset and
every call here does nothing.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping, MutableMapping

log = logging.getLogger("hil.service.sdnotify")

LOOP_STALE_S = 0.5
"""A loop whose last tick ended longer ago than this is not healthy: no watchdog ping."""


class Notifier:
    """A sender of sd_notify datagrams (a no-op without an address).

    Args:
        address: The socket path (``@name`` for the abstract namespace), or None: send nothing.
        watchdog_s: systemd's watchdog interval (s), or None when the unit sets no ``WatchdogSec=``.
    """

    def __init__(self, address: str | None, watchdog_s: float | None = None) -> None:
        self.address = address or None
        self.watchdog_s = watchdog_s
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None

    @classmethod
    def from_environ(cls, environ: MutableMapping[str, str] | None = None, *, unset: bool = True) -> Notifier:
        """The notifier systemd's variables describe. ``unset`` removes them from ``environ``, so
        that the processes this one starts (the report, the CAN trace logger) do not notify
        systemd on its behalf."""
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_s = watchdog_interval_s(env)
        if unset:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(key, None)
        return cls(address, watchdog_s)

    @property
    def enabled(self) -> bool:
        """True under systemd (an address to send to)."""
        return self.address is not None

    def notify(self, message: str) -> bool:
        """Send one datagram; True when it was sent. Never raises: a lost notification must not
        stop the service (systemd's timeout or watchdog then acts)."""
        if self.address is None:
            return False
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            if self._sock is None:
                # non-blocking: a full receive queue must not stall housekeeping (EAGAIN = one lost ping)
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
                )
            self._sock.sendto(message.encode("utf-8"), target)
        except OSError as err:
            self.errors += 1
            if self.errors in (1, 10, 100):
                log.warning("sd_notify to %s failed (%d times): %s", self.address, self.errors, err)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """``READY=1`` (and a ``STATUS=`` line for ``systemctl status``)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self, status: str = "") -> bool:
        """``STOPPING=1``."""
        return self.notify("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def close(self) -> None:
        """Close the socket. Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """``$WATCHDOG_USEC`` in seconds, when it is meant for this process (``$WATCHDOG_PID``
    unset or equal to our pid), else None."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) <= 0:
        return None
    if pid and (not pid.isdigit() or int(pid) != os.getpid()):
        return None
    return int(usec) / 1e6


class LoopWatchdog:
    """Pings systemd's watchdog from the loop's health; call :meth:`poll` often (housekeeping).

    Args:
        notifier: Where the pings go.
        last_tick_ns: The ``time.perf_counter_ns()`` at which the loop's last tick ended
            (0 before the first tick).
        stale_s: The loop is healthy while its last tick is younger than this.
    """

    def __init__(
        self, notifier: Notifier, last_tick_ns: Callable[[], int], *, stale_s: float = LOOP_STALE_S
    ) -> None:
        self.notifier = notifier
        self.last_tick_ns = last_tick_ns
        self.stale_ns = int(stale_s * 1e9)
        wd = notifier.watchdog_s
        # systemd's advice: ping at half the interval (never slower than the staleness check)
        self.every_ns = int(max(0.01, min(wd / 2.0, stale_s)) * 1e9) if wd else 0
        self._next_ns = 0
        self.pings = 0
        self.withheld = 0

    def healthy(self, now_ns: int | None = None) -> bool:
        """The loop's last tick ended less than ``stale_s`` ago."""
        last = self.last_tick_ns()
        now = time.perf_counter_ns() if now_ns is None else now_ns
        return last > 0 and now - last < self.stale_ns

    def poll(self, now_ns: int | None = None) -> bool:
        """Ping if one is due and the loop is healthy; True when a ping was sent."""
        if not self.every_ns or not self.notifier.enabled:
            return False
        now = time.perf_counter_ns() if now_ns is None else now_ns
        if now < self._next_ns:
            return False
        if not self.healthy(now):  # checked again at the next poll: a recovered loop pings at once
            if self.last_tick_ns() == 0:
                return False  # not started yet (between READY and the first tick)
            self.withheld += 1
            if self.withheld == 1:
                log.error("the loop has not ticked for %.1f s: watchdog pings withheld", self.stale_ns / 1e9)
            return False
        self.withheld = 0
        self._next_ns = now + self.every_ns
        if self.notifier.notify("WATCHDOG=1"):
            self.pings += 1
            return True
        return False


__all__ = ["LOOP_STALE_S", "LoopWatchdog", "Notifier", "watchdog_interval_s"]
