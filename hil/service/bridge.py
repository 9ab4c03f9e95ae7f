"""``hil bridge foxglove``: the control socket's snapshots, live, over the Foxglove WebSocket
protocol (foxglove-sdk).

    hil bridge foxglove [--socket PATH] [--host 127.0.0.1] [--port 8765] [--rate HZ]

The bridge is a client of the control socket, like the dashboard: a process of its own, never
the loop's. It subscribes to snapshots and sends no other command. Each snapshot is split into
JSON-schema channels named like those of ``hil export --to mcap`` (``/state``, ``/estimates``,
``/command``, ``/loop``, ``/events``), plus ``/exercise``, ``/bus`` and ``/session``. So one
Foxglove layout serves a live session and a recorded one. ``log_time`` is the wall time at which
the snapshot arrived; the service's own time is ``t_s`` in every message.

When the service goes away, the bridge keeps serving. It sends Foxglove a status message
("link lost") and reconnects every ``reconnect_s``.

The server binds to 127.0.0.1 by default. The snapshots are a patient's data: ``--host`` with
another address serves them to the network, and the bridge says so on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hil.errors import HilError, NotAvailableError

log = logging.getLogger(__name__)

LOOPBACK = ("127.0.0.1", "::1", "localhost")

# topic: snapshot keys copied into it (None: the whole sub-dict under that key)
TOPICS: dict[str, tuple[str, ...] | str] = {
    "/state": ("t_s", "state", "state_reason", "theta_rad", "theta_ref_rad", "dtheta_rad_s", "current_a"),
    "/estimates": ("t_s", "ff_estimator", "estimates"),
    "/command": ("t_s", "ff_nm", "ff_human_nm", "ff_active", "ff_status", "support_level", "trusted"),
    "/loop": "loop",
    "/exercise": "exercise",
    "/bus": "bus",
    "/session": "session",
}
_DESCRIPTIONS = {
    "t_s": "service time (s)",
    "state": "supervisor state",
    "state_reason": "reason of the last transition",
    "theta_rad": "joint angle (rad)",
    "theta_ref_rad": "angle reference (rad)",
    "dtheta_rad_s": "joint velocity (rad/s)",
    "current_a": "motor current (A)",
    "ff_nm": "gravity feed-forward applied (Nm)",
    "ff_human_nm": "human part of the feed-forward (Nm)",
    "ff_active": "feed-forward applied",
    "ff_status": "feed-forward status",
    "support_level": "support level 0..1",
    "trusted": "estimate trusted",
    "ff_estimator": "estimator feeding the support",
    "estimates": "per estimator: j_h_kgm2 (kg m^2), g_h_nm (Nm), var_j_h, var_g_h, diverged",
}


def _strict(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Mapping):
        return {str(k): _strict(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_strict(v) for v in o]
    return o


def _schema(topic: str) -> dict[str, Any]:
    keys = TOPICS.get(topic)
    props: dict[str, Any] = {"t_s": {"description": _DESCRIPTIONS["t_s"]}}
    if isinstance(keys, tuple):
        props = {k: {"description": _DESCRIPTIONS.get(k, k)} for k in keys}
    elif topic == "/events":
        props.update(kind={"type": "string"}, reason={"type": "string"})
    return {"title": f"rehab_hil.live{topic.replace('/', '.')}", "type": "object", "properties": props}


def split_snapshot(snap: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """One message per topic from a control-socket snapshot (pure; non-finite numbers -> None)."""
    out: dict[str, dict[str, Any]] = {}
    t = snap.get("t_s")
    for topic, keys in TOPICS.items():
        if isinstance(keys, tuple):
            msg = {k: snap.get(k) for k in keys}
        else:
            sub = snap.get(keys)
            if not isinstance(sub, Mapping):
                continue
            msg = {"t_s": t, **sub}
        out[topic] = _strict(msg)
    return out


class FoxgloveBridge:
    """Serve a rehab-hil service's snapshots to Foxglove.

    Args:
        socket_path: Control socket (default :func:`hil.service.control.default_socket_path`).
        host: Address to bind (default loopback only).
        port: TCP port (0: any free one; :meth:`start` returns it).
        rate_hz: Snapshot rate to subscribe at (Hz; the service validates its range).
        reconnect_s: Pause between connection attempts while the service is away (s).

    Raises:
        NotAvailableError (from :meth:`start`): foxglove-sdk is not installed.
    """

    def __init__(
        self,
        socket_path: str | Path | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        rate_hz: float = 20.0,
        reconnect_s: float = 1.0,
    ) -> None:
        from hil.service.control import default_socket_path

        self.socket_path = Path(socket_path) if socket_path else default_socket_path()
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.reconnect_s = reconnect_s
        self.snapshots = 0
        self.events = 0
        self.connected = False
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}

    def start(self) -> int:
        """Start the WebSocket server. Returns the port it listens on."""
        from hil.extras import require

        foxglove = require("foxglove")
        ctx = self._context = (
            foxglove.Context()
        )  # kept: a dropped context unbinds the channels from the server
        self._server = foxglove.start_server(name="rehab-hil", host=self.host, port=self.port, context=ctx)
        for topic in (*TOPICS, "/events"):
            self._channels[topic] = foxglove.Channel(topic, schema=_schema(topic), context=ctx)
        self.port = int(self._server.port)
        return self.port

    def _status(self, message: str, warning: bool) -> None:
        import foxglove

        level = foxglove.StatusLevel.Warning if warning else foxglove.StatusLevel.Info
        try:
            self._server.publish_status(message, level, id="link")
        except Exception as err:  # noqa: BLE001 - a status is best effort
            log.debug("foxglove status: %s", err)

    def publish(self, msg: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        """Publish one control-socket message (a snapshot or an event); others are ignored."""
        t = time.time_ns() if log_time_ns is None else log_time_ns
        kind = msg.get("type")
        if kind == "snapshot":
            for topic, body in split_snapshot(msg).items():
                self._channels[topic].log(json.dumps(body, allow_nan=False), log_time=t)
            self.snapshots += 1
        elif kind == "event":
            self._channels["/events"].log(json.dumps(_strict(dict(msg)), allow_nan=False), log_time=t)
            self.events += 1

    def run(self, stop: threading.Event) -> None:
        """Connect, subscribe and publish until ``stop`` is set; reconnect when the service goes."""
        from hil.service.control import ConnectionClosed, ControlClient

        said_waiting = False
        while not stop.is_set():
            try:
                with ControlClient(self.socket_path, timeout_s=2.0) as cli:
                    reply = cli.request("subscribe", {"rate_hz": self.rate_hz})
                    if not reply.get("ok"):
                        raise NotAvailableError(f"the service refused subscribe: {reply.get('reason')}")
                    self.connected = True
                    said_waiting = False
                    log.info("bridge: connected to %s", self.socket_path)
                    self._status(f"connected to {self.socket_path}", warning=False)
                    while not stop.is_set():
                        m = cli.recv(0.5)
                        if m is not None:
                            self.publish(m)
            except (ConnectionClosed, NotAvailableError, HilError, OSError) as err:
                if self.connected or not said_waiting:
                    log.warning("bridge: link lost or no service at %s (%s); retrying", self.socket_path, err)
                    self._status(f"link lost: {err}; reconnecting", warning=True)
                self.connected = False
                said_waiting = True
                stop.wait(self.reconnect_s)
        self.connected = False

    def close(self) -> None:
        """Stop the server. Idempotent."""
        if self._server is not None:
            self._server.stop()
            self._server = None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``hil bridge``."""
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    f = sub.add_parser(
        "foxglove",
        help="Foxglove WebSocket protocol (foxglove-sdk)",
        description="serve the control socket's snapshots to Foxglove",
    )
    f.add_argument("--socket", default=None, help="control socket (default: the service's default path)")
    f.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    f.add_argument("--port", type=int, default=8765, help="TCP port (default 8765; 0: any free one)")
    f.add_argument("--rate", type=float, default=20.0, metavar="HZ", help="snapshot rate (default 20 Hz)")


def run(args: argparse.Namespace) -> int:
    """Run the bridge until SIGINT/SIGTERM; returns the exit code."""
    from hil.errors import ConfigError

    if not 0 <= args.port <= 65535:
        raise ConfigError(f"{args.port}", key="--port", allowed="0..65535")
    bridge = FoxgloveBridge(args.socket, host=args.host, port=args.port, rate_hz=args.rate)
    if args.host not in LOOPBACK:
        print(
            f"hil bridge: WARNING: serving a patient's live data on {args.host}, beyond this machine",
            file=sys.stderr,
        )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    port = bridge.start()
    print(f"hil bridge: foxglove ws://{args.host}:{port} <- {bridge.socket_path}", flush=True)
    try:
        bridge.run(stop)
    finally:
        bridge.close()
    print(f"hil bridge: stopped ({bridge.snapshots} snapshots, {bridge.events} events)", flush=True)
    return 0


__all__ = ["FoxgloveBridge", "TOPICS", "split_snapshot"]
