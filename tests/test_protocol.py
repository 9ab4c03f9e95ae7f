"""Control-socket protocol: every command's validation, reasons naming field and range, framing."""

from __future__ import annotations

import json

import pytest

from hil.errors import CommandRejected
from hil.service.protocol import (
    COMMANDS,
    MAX_LINE_BYTES,
    Command,
    LineBuffer,
    ProtocolError,
    describe_commands,
    encode_message,
    event_message,
    parse_command,
    parse_line,
    reply_message,
    snapshot_message,
    transition_event,
)

INTERFACE_COMMANDS = {
    "subscribe",
    "get_status",
    "start_exercise",
    "pause_exercise",
    "stop_exercise",
    "set_exercise",
    "set_support",
    "ack_fault",
    "estop",
    "start_session",
    "end_session",
}


def rejected(obj) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        parse_command(obj)
    assert isinstance(ei.value, CommandRejected)
    return ei.value


def test_table_covers_the_agreed_commands():
    assert set(COMMANDS) >= INTERFACE_COMMANDS
    assert {d["cmd"] for d in describe_commands()} == set(COMMANDS)
    json.dumps(describe_commands())


@pytest.mark.parametrize(
    "cmd,args",
    [
        ("subscribe", {"rate_hz": 1}),
        ("subscribe", {"rate_hz": 50.0}),
        ("get_status", {}),
        ("start_exercise", {}),
        ("pause_exercise", {}),
        ("stop_exercise", {}),
        ("set_exercise", {"amplitude_rad": 0.5}),
        ("set_exercise", {"amplitude_rad": 0.5, "period_s": 4, "centre_rad": 0.3, "repetitions": 10}),
        ("set_exercise", {"repetitions": 3.0}),
        ("set_exercise", {"kind": "identification"}),
        ("set_exercise", {"kind": "passive_rom", "amplitude_rad": 0.3}),
        ("set_support", {"level": 0}),
        ("set_support", {"level": 1}),
        ("ack_fault", {}),
        ("estop", {}),
        ("start_session", {"patient_id": "P0042"}),
        ("end_session", {}),
    ],
)
def test_valid_commands(cmd, args):
    c = parse_command({"id": 7, "cmd": cmd, "args": args}, client=3)
    assert isinstance(c, Command) and c.id == 7 and c.name == cmd and c.client == 3
    assert set(c.args) == set(args)
    for k, v in c.args.items():
        spec = {a.name: a for a in COMMANDS[cmd].args}[k]
        assert isinstance(v, {"float": float, "int": int, "str": str}[spec.kind])


def test_args_may_be_omitted_for_commands_without_arguments():
    assert parse_command({"id": 1, "cmd": "estop"}).args == {}
    assert parse_command({"id": 1, "cmd": "estop", "args": None}).args == {}


@pytest.mark.parametrize(
    "cmd,args,field,needle",
    [
        ("subscribe", {"rate_hz": 0.5}, "args.rate_hz", "[1, 50] Hz"),
        ("subscribe", {"rate_hz": 51}, "args.rate_hz", "[1, 50] Hz"),
        ("subscribe", {}, "args.rate_hz", "missing"),
        ("set_support", {"level": -0.01}, "args.level", "[0, 1]"),
        ("set_support", {"level": 1.01}, "args.level", "[0, 1]"),
        ("set_support", {"level": "half"}, "args.level", "expected a number"),
        ("set_support", {"level": True}, "args.level", "expected a number"),
        ("set_support", {"level": None}, "args.level", "expected a number"),
        ("set_exercise", {"amplitude_rad": 2.0}, "args.amplitude_rad", "[0, 1.5] rad"),
        ("set_exercise", {"period_s": 0.1}, "args.period_s", "[0.5, 60] s"),
        ("set_exercise", {"centre_rad": -3}, "args.centre_rad", "[-1.5, 2] rad"),
        ("set_exercise", {"repetitions": 0}, "args.repetitions", "integer in [1, 1000]"),
        ("set_exercise", {"repetitions": 2.5}, "args.repetitions", "expected an integer"),
        ("set_exercise", {}, "args", "at least one"),
        ("set_exercise", {"speed": 1}, "args.speed", "unknown argument"),
        (
            "set_exercise",
            {"kind": "multisine"},
            "args.kind",
            "passive, active, assisted, resistive, identification",
        ),
        ("set_exercise", {"interaction_limit_nm": 20.0}, "args.interaction_limit_nm", "[0.5, 15] Nm"),
        ("set_exercise", {"assist_max": 1.5}, "args.assist_max", "[0, 1]"),
        (
            "set_exercise",
            {"resist_stiffness_nm_per_rad": 60},
            "args.resist_stiffness_nm_per_rad",
            "[0, 50] Nm/rad",
        ),
        ("set_exercise", {"kind": 1}, "args.kind", "expected a string"),
        ("estop", {"now": True}, "args.now", "allowed: none"),
        ("start_session", {"patient_id": "Maria Meier"}, "args.patient_id", "pseudonymous"),
        ("start_session", {"patient_id": 42}, "args.patient_id", "expected a string"),
        ("start_session", {}, "args.patient_id", "missing"),
    ],
)
def test_out_of_range_and_malformed_arguments_name_the_field_and_range(cmd, args, field, needle):
    err = rejected({"id": 9, "cmd": cmd, "args": args})
    assert err.cmd_id == 9
    assert err.field == field
    assert needle in err.reason
    assert cmd in err.reason or field == "args"


def test_non_finite_numbers_are_refused():
    err = rejected({"id": 1, "cmd": "set_support", "args": {"level": float("nan")}})
    assert "finite" in err.reason
    with pytest.raises(ProtocolError, match="finite|out of range"):
        parse_line(b'{"id": 1, "cmd": "set_support", "args": {"level": Infinity}}')


@pytest.mark.parametrize(
    "obj,field,needle",
    [
        ([1, 2], None, "JSON object"),
        ({"cmd": "estop"}, "id", "id: expected an integer"),
        ({"id": -1, "cmd": "estop"}, "id", "id: expected"),
        ({"id": True, "cmd": "estop"}, "id", "id: expected"),
        ({"id": "1", "cmd": "estop"}, "id", "id: expected"),
        ({"id": 2**60, "cmd": "estop"}, "id", "id: expected"),
        ({"id": 1, "cmd": "launch"}, "cmd", "unknown command"),
        ({"id": 1}, "cmd", "unknown command"),
        ({"id": 1, "cmd": "estop", "extra": 1}, "extra", "unknown key"),
        ({"id": 1, "cmd": "set_support", "args": [0.5]}, "args", "must be an object"),
    ],
)
def test_envelope_errors(obj, field, needle):
    err = rejected(obj)
    assert err.field == field and needle in err.reason


def test_parse_line_errors():
    with pytest.raises(ProtocolError, match="not valid JSON"):
        parse_line(b"{nope")
    with pytest.raises(ProtocolError, match="UTF-8"):
        parse_line(b'{"id": 1, "cmd": "\xff"}')
    with pytest.raises(ProtocolError, match="too long"):
        parse_line(b"x" * (MAX_LINE_BYTES + 1))
    assert parse_line('{"id": 3, "cmd": "estop"}').name == "estop"


def test_messages_and_encoding():
    r = reply_message(5, False, "refused: FAULT latched", {"state": "FAULT"})
    assert r == {
        "type": "reply",
        "id": 5,
        "ok": False,
        "reason": "refused: FAULT latched",
        "data": {"state": "FAULT"},
    }
    s = snapshot_message({"t_s": 1.0, "type": "bogus", "estimates": {"rls": {"var_j_h": float("inf")}}})
    assert s["type"] == "snapshot"
    line = encode_message(s)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line)["estimates"]["rls"]["var_j_h"] is None  # JSON has no inf
    e = transition_event("HOLDING", "FAULT", "no TPDO for 20 ms", 12.5)
    assert e == {
        "type": "event",
        "kind": "transition",
        "from": "HOLDING",
        "to": "FAULT",
        "reason": "no TPDO for 20 ms",
        "t_s": 12.5,
    }
    assert event_message("note", text="x")["kind"] == "note"
    with pytest.raises(ValueError, match="line limit"):
        encode_message({"blob": "x" * MAX_LINE_BYTES})


def test_line_buffer_framing():
    lb = LineBuffer(max_line=20)
    assert lb.feed(b'{"a"') == []
    assert lb.feed(b':1}\r\n\n{"b":2}\n{"c"') == [b'{"a":1}', b'{"b":2}']
    assert len(lb) == 4 and not lb.overflowed
    assert lb.feed(b":3}\n") == [b'{"c":3}']
    lb2 = LineBuffer(max_line=20)
    lb2.feed(b"y" * 21)  # no newline yet but already too long
    assert lb2.overflowed and len(lb2) == 0
    lb3 = LineBuffer(max_line=20)
    assert lb3.feed(b"ok\n" + b"z" * 25 + b"\n") == [b"ok"]
    assert lb3.overflowed


# -- issue 10: parse_line is total ----------------------------------------------------------------


@pytest.mark.parametrize(
    "line, fragment",
    [
        (
            b'{"id": 1, "cmd": "set_support", "args": {"level": ' + b"1" * 400 + b"}}",
            "digits",
        ),  # was OverflowError
        (b'{"id": 1, "cmd": "set_support", "args": {"level": 0.' + b"1" * 400 + b"}}", "characters"),
        (b"[" * 3000, "brackets"),  # was RecursionError
        (b'{"id": ' + b"9" * 5000 + b', "cmd": "estop"}', "digits"),  # was AttributeError on err.msg
        (b'{"id": 1, "cmd": "set_support", "args": {"level": Infinity}}', "Infinity"),
        (b'{"id": 1, "cmd": "estop", "args": {"x": "\xed\xa0\x80"}}', "UTF-8"),
    ],
)
def test_parse_line_refuses_hostile_lines(line: bytes, fragment: str) -> None:
    with pytest.raises(ProtocolError) as ei:
        parse_line(line)
    assert fragment in ei.value.reason


def test_parse_command_bounds_a_huge_integer_argument() -> None:
    with pytest.raises(ProtocolError, match="must be finite|out of range"):
        parse_command({"id": 1, "cmd": "set_support", "args": {"level": 10**400}})
