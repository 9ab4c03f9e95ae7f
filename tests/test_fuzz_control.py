"""Property-based (hypothesis): any bytes on the control socket give a reply or a counted
drop, never an exception out of the parser, a dead server thread or a hang. Budgets are small
for CI; raise ``max_examples`` locally to dig deeper."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.service import protocol as proto
from hil.service.control import ControlClient, ControlServer

_names = st.sampled_from([*proto.COMMANDS, "", "estop ", "ESTOP", "x" * 300])
_json_scalars = (
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text()
)
_json = st.recursive(
    _json_scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=20,
)
_commands = st.fixed_dictionaries(
    {"id": st.integers() | _json_scalars, "cmd": _names},
    optional={
        "args": st.dictionaries(
            st.sampled_from(
                [
                    "level",
                    "rate_hz",
                    "amplitude_rad",
                    "period_s",
                    "centre_rad",
                    "repetitions",
                    "patient_id",
                    "x",
                ]
            ),
            _json,
            max_size=3,
        )
        | _json
    },
)


def _encode(obj: object) -> bytes:
    try:
        return json.dumps(obj, allow_nan=True).encode()
    except (ValueError, TypeError, RecursionError):
        return b"{}"


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=2048) | _commands.map(_encode) | _json.map(_encode))
def test_parse_line_is_total(line: bytes) -> None:
    try:
        cmd = proto.parse_line(line)
    except proto.ProtocolError as err:
        assert isinstance(err.reason, str) and err.reason
        assert err.cmd_id is None or (isinstance(err.cmd_id, int) and 0 <= err.cmd_id <= proto.MAX_ID)
    else:
        assert cmd.name in proto.COMMANDS


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=512), max_size=20))
def test_line_buffer_never_holds_more_than_a_line(chunks: list[bytes]) -> None:
    buf = proto.LineBuffer(max_line=256)
    for c in chunks:
        for line in buf.feed(c):
            assert len(line) <= 256 and b"\n" not in line
        assert len(buf) <= 256


@pytest.fixture(scope="module")
def live_server():
    d = Path(tempfile.mkdtemp(prefix="fz", dir="/tmp"))
    srv = ControlServer(
        d / "c.sock",
        lambda: {"t_s": 0.0, "state": "idle"},
        max_commands_per_s=10_000,
        max_read_bytes_per_s=16 << 20,
    ).start()
    yield srv
    srv.close()
    shutil.rmtree(d, ignore_errors=True)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    payload=st.binary(max_size=4096)
    | st.lists(_commands.map(_encode), max_size=8)
    .map(b"\n".join)
    .filter(lambda p: str(proto.MAX_ID).encode() not in p)
)
def test_any_bytes_on_the_socket_then_estop_gets_through(live_server: ControlServer, payload: bytes) -> None:
    with ControlClient(live_server.path, timeout_s=3.0) as c:
        c.send_raw(payload + b"\n")
        i = c.send("estop", cmd_id=proto.MAX_ID)  # an id the fuzz payload never uses
        deadline = time.monotonic() + 3.0
        got = None
        while time.monotonic() < deadline and got is None:
            cmd = live_server.poll_command()
            while cmd is not None and not (cmd.name == "estop" and cmd.id == i and cmd.client):
                cmd = live_server.poll_command()
            got = cmd
            if got is None:
                time.sleep(0.002)
        assert got is not None, "estop did not reach the loop after the fuzz payload"
        live_server.reply(got, True, "e-stop")
        assert c.wait_reply(i)["ok"] is True
    assert live_server.running and live_server.error is None
    while live_server.poll_command() is not None:
        pass
