"""Control-socket protocol: command table, validation, message builders, line framing.

Wire format (the control-protocol reference, docs/reference/protocol.md, is generated from this
module): newline-delimited UTF-8 JSON, one object per line, at most :data:`MAX_LINE_BYTES` bytes
per line (newline excluded).

Client -> service::

    {"id": <int>, "cmd": "<name>", "args": {...}}        # "args" may be omitted when empty

Service -> client::

    {"type": "reply", "id": <id>, "ok": bool, "reason": str, "data": {...}}
    {"type": "snapshot", ...snapshot fields...}
    {"type": "event", "kind": "transition", "from": .., "to": .., "reason": .., "t_s": ..}

Validation here is *syntactic and range* checking against :data:`COMMANDS` (a table). Whether a
valid command is acceptable in the present state is the supervisor's decision; it replies with
a reason either way. Non-finite floats in outgoing messages are sent as ``null`` (JSON has no
NaN/inf).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from hil.errors import CommandRejected, ConfigError

MAX_LINE_BYTES = 64 * 1024
"""Longest accepted line (bytes, excluding the newline), both directions."""

MAX_ID = 2**53 - 1
"""Largest accepted command id (JSON-safe integer)."""

MAX_BRACKETS = 32
"""Most ``[`` plus ``{`` accepted in one incoming line. A valid command has two; the count is an
upper bound on the nesting depth, so the JSON decoder's recursion is bounded by it (``"[" *
3000`` raised RecursionError out of the decoder)."""

MAX_NUMBER_CHARS = 40
"""Longest number literal accepted in an incoming line (characters). A 5000-digit integer made
the decoder raise a plain ValueError (Python's 4300-digit limit) and a 400-digit one overflowed
``float()``; no argument needs more than 17 significant digits."""

PROTOCOL_VERSION = 1


class ProtocolError(CommandRejected):
    """A line or command that does not pass validation.

    Attributes:
        reason: Why (names the field and the allowed range).
        cmd_id: The command's id if it could be read (so the reply can carry it), else None.
        field: The offending field ("id", "cmd", "args.level", ...), or None.
    """

    def __init__(self, reason: str, *, cmd_id: int | None = None, field: str | None = None) -> None:
        super().__init__(reason)
        self.cmd_id = cmd_id
        self.field = field


# --------------------------------------------------------------------------------------------
# Command table
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArgSpec:
    """One command argument.

    Attributes:
        name: Key in ``args``.
        kind: "float" (any JSON number, finite), "int" (JSON integer), or "str".
        lo, hi: Inclusive range for numbers (None = unbounded).
        unit: Unit for messages and help.
        required: Must be present.
        check: Extra validator for strings (raises ConfigError), e.g. the patient-ID rule.
        description: Help text.
    """

    name: str
    kind: str
    lo: float | None = None
    hi: float | None = None
    unit: str = ""
    required: bool = True
    check: Callable[[Any], Any] | None = None
    description: str = ""

    def allowed(self) -> str:
        """Human-readable allowed range."""
        if self.kind == "str":
            if self.check is None:
                return "a string"
            return (
                "a pseudonymous ID" if self.name == "patient_id" else (self.description or "a valid string")
            )
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        what = "integer" if self.kind == "int" else "number"
        return f"{what} in [{lo}, {hi}]" + (f" {self.unit}" if self.unit else "")


@dataclass(frozen=True)
class CommandSpec:
    """One command.

    Attributes:
        name: Command name.
        args: Accepted arguments.
        at_least_one: At least one argument must be given (``set_exercise``: any subset).
        server_side: Answered by the control server itself (``subscribe``, ``get_status``),
            not queued for the loop.
        description: Help text.
    """

    name: str
    args: tuple[ArgSpec, ...] = ()
    at_least_one: bool = False
    server_side: bool = False
    description: str = ""


def _patient_id(value: Any) -> str:
    from hil.core.patient_id import validate_patient_id  # lazy: keep the protocol import light

    return validate_patient_id(value)


def _note_text(value: Any) -> str:
    from hil.service.report import check_note  # lazy, as above

    return check_note(value)


def _exercise_kind(value: Any) -> str:
    from hil.core.excitation import check_exercise_kind  # lazy, as above

    return check_exercise_kind(value)


def _arm_side(value: Any) -> str:
    if value not in ("left", "right"):
        raise ConfigError(f"arm side {value!r}", key="side", allowed="left, right")
    return str(value)


def _therapist(value: Any) -> str:
    from hil.service.report import check_therapist  # lazy, as above

    return check_therapist(value)


# Ranges a command may carry at all. The service's configured limits (hil.service.safety) are tighter
# and checked by the supervisor, which refuses with its own reason.
AMPLITUDE_RAD_RANGE = (0.0, 1.5)
PERIOD_S_RANGE = (0.5, 60.0)
CENTRE_RAD_RANGE = (-1.5, 2.0)
REPETITIONS_RANGE = (1, 1000)
SUBSCRIBE_RATE_HZ_RANGE = (1.0, 50.0)

COMMANDS: dict[str, CommandSpec] = {
    c.name: c
    for c in (
        CommandSpec(
            "subscribe",
            (ArgSpec("rate_hz", "float", *SUBSCRIBE_RATE_HZ_RANGE, unit="Hz", description="snapshot rate"),),
            server_side=True,
            description="stream snapshots at rate_hz (a new subscribe replaces the rate)",
        ),
        CommandSpec("unsubscribe", (), server_side=True, description="stop the snapshot stream"),
        CommandSpec("get_status", (), server_side=True, description="reply carries one snapshot in data"),
        CommandSpec(
            "describe",
            (),
            server_side=True,
            description="reply data: the protocol version and a JSON Schema per command and event",
        ),
        CommandSpec(
            "presence",
            (),
            server_side=True,
            description="a clinician's dashboard is present (send at least every "
            "control.presence_timeout_s, 1 s by default): an exercise it watches is held when it goes silent",
        ),
        CommandSpec("start_exercise", (), description="start (or resume) the passive exercise"),
        CommandSpec("pause_exercise", (), description="pause the exercise (hold position)"),
        CommandSpec("stop_exercise", (), description="stop the exercise (ramped), back to holding"),
        CommandSpec(
            "set_exercise",
            (
                ArgSpec("amplitude_rad", "float", *AMPLITUDE_RAD_RANGE, unit="rad", required=False),
                ArgSpec("period_s", "float", *PERIOD_S_RANGE, unit="s", required=False),
                ArgSpec("centre_rad", "float", *CENTRE_RAD_RANGE, unit="rad", required=False),
                ArgSpec("repetitions", "int", *REPETITIONS_RANGE, required=False),
                ArgSpec(
                    "kind",
                    "str",
                    required=False,
                    check=_exercise_kind,
                    description="passive (alias passive_rom), active, assisted, resistive or identification",
                ),
                # the patient in the loop (hil.core.interaction; docs/interaction.md)
                ArgSpec("assist_max", "float", 0.0, 1.0, unit="(fraction)", required=False),
                ArgSpec("assist_min", "float", 0.0, 1.0, unit="(fraction)", required=False),
                ArgSpec("resist_damping_nms_per_rad", "float", 0.0, 20.0, unit="Nm s/rad", required=False),
                ArgSpec("resist_stiffness_nm_per_rad", "float", 0.0, 50.0, unit="Nm/rad", required=False),
                ArgSpec("interaction_limit_nm", "float", 0.5, 15.0, unit="Nm", required=False),
            ),
            at_least_one=True,
            description="change the exercise (any subset of its parameters)",
        ),
        CommandSpec(
            "set_support",
            (ArgSpec("level", "float", 0.0, 1.0, unit="(fraction)", description="gravity support 0..1"),),
            description="clinician support level for the gravity feed-forward",
        ),
        CommandSpec("ack_fault", (), description="acknowledge a latched fault"),
        CommandSpec("estop", (), description="emergency stop"),
        CommandSpec(
            "start_session",
            (
                ArgSpec("patient_id", "str", check=_patient_id, description="pseudonymous patient ID"),
                ArgSpec("side", "str", required=False, check=_arm_side, description="the arm: left or right"),
                ArgSpec(
                    "confirm_patient_id",
                    "str",
                    required=False,
                    check=_patient_id,
                    description="the patient ID again: confirms loading the patient's stored history",
                ),
            ),
            description="start recording a session for a patient (a stored history needs the confirmation)",
        ),
        CommandSpec("end_session", (), description="end the session"),
        # session events for the report (hil.service.report): refused by the service without a session
        CommandSpec(
            "add_note",
            (
                ArgSpec(
                    "text", "str", check=_note_text, description="free-text session note, 1-1000 characters"
                ),
            ),
            description="add a clinician's note to the session",
        ),
        CommandSpec(
            "set_therapist",
            (ArgSpec("name", "str", check=_therapist, description="therapist's name or initials, one line"),),
            description="name the therapist of the session",
        ),
        CommandSpec(
            "report_pain",
            (
                ArgSpec(
                    "level", "int", 0, 10, unit="(0 = no pain, 10 = worst)", description="pain rating 0-10"
                ),
            ),
            description="record the patient's pain rating (numeric rating scale 0-10)",
        ),
    )
}
"""The command table: name -> :class:`CommandSpec`."""


class Command:
    """A validated command, as handed to the loop by :meth:`hil.service.control.ControlServer.poll_command`.

    Attributes:
        id: Client-chosen id (echoed in the reply).
        name: Command name (a key of :data:`COMMANDS`).
        args: Validated arguments (floats as float, ints as int, strings as str).
        client: Server-side client number (0 if not from a socket).
        received_s: ``time.monotonic()`` when it was received (0.0 if unknown).
    """

    __slots__ = ("id", "name", "args", "client", "received_s")

    def __init__(
        self, id: int, name: str, args: dict[str, Any], client: int = 0, received_s: float = 0.0
    ) -> None:
        self.id = id
        self.name = name
        self.args = args
        self.client = client
        self.received_s = received_s

    def __repr__(self) -> str:
        return f"Command(id={self.id}, name={self.name!r}, args={self.args!r}, client={self.client})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Command):
            return NotImplemented
        return (self.id, self.name, self.args, self.client) == (
            other.id,
            other.name,
            other.args,
            other.client,
        )


def _check_arg(spec: ArgSpec, value: Any, cmd_id: int, cmd: str) -> Any:
    where = f"{cmd}.{spec.name}"
    field = f"args.{spec.name}"
    if spec.kind == "str":
        if not isinstance(value, str):
            raise ProtocolError(
                f"{where}: expected a string, got {type(value).__name__}", cmd_id=cmd_id, field=field
            )
        if spec.check is not None:
            try:
                value = spec.check(value)
            except ConfigError as err:
                raise ProtocolError(
                    f"{where}: {err.message}" + (f" (allowed: {err.allowed})" if err.allowed else ""),
                    cmd_id=cmd_id,
                    field=field,
                ) from None
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(
            f"{where}: expected a number, got {json.dumps(value)[:40]} (allowed: {spec.allowed()})",
            cmd_id=cmd_id,
            field=field,
        )
    if spec.kind == "int":
        if isinstance(value, float):
            if not (math.isfinite(value) and value.is_integer()):
                raise ProtocolError(
                    f"{where}: expected an integer, got {value!r} (allowed: {spec.allowed()})",
                    cmd_id=cmd_id,
                    field=field,
                )
            value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:
            value = math.inf if value > 0 else -math.inf
        if not math.isfinite(value):
            raise ProtocolError(
                f"{where}: must be finite (allowed: {spec.allowed()})", cmd_id=cmd_id, field=field
            )
    if (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi):
        raise ProtocolError(
            f"{where}: {value:g} is out of range (allowed: {spec.allowed()})", cmd_id=cmd_id, field=field
        )
    return value


def parse_command(obj: Any, *, client: int = 0, received_s: float = 0.0) -> Command:
    """Validate a decoded JSON object against :data:`COMMANDS`.

    Args:
        obj: The decoded message.
        client: Client number to stamp on the command.
        received_s: Receive time to stamp on the command (s, monotonic).

    Returns:
        The :class:`Command`.

    Raises:
        ProtocolError: Not an object, bad/missing id, unknown command, unknown/missing
            argument, wrong type or out of range; the reason names the field and the range.
    """
    if not isinstance(obj, dict):
        raise ProtocolError(f"a message must be a JSON object, got {type(obj).__name__}")
    cmd_id = obj.get("id")
    if isinstance(cmd_id, bool) or not isinstance(cmd_id, int) or not (0 <= cmd_id <= MAX_ID):
        raise ProtocolError(
            f"id: expected an integer in [0, {MAX_ID}], got {json.dumps(cmd_id)[:40]}", field="id"
        )
    extra = set(obj) - {"id", "cmd", "args"}
    if extra:
        raise ProtocolError(
            f"unknown key(s) {sorted(extra)} (allowed: id, cmd, args)", cmd_id=cmd_id, field=sorted(extra)[0]
        )
    name = obj.get("cmd")
    if not isinstance(name, str) or name not in COMMANDS:
        shown = json.dumps(name)[:40]
        raise ProtocolError(
            f"cmd: unknown command {shown} (allowed: {', '.join(COMMANDS)})", cmd_id=cmd_id, field="cmd"
        )
    spec = COMMANDS[name]
    args = obj.get("args", {})
    if args is None:
        args = {}
    if not isinstance(args, dict):
        raise ProtocolError(
            f"{name}: args must be an object, got {type(args).__name__}", cmd_id=cmd_id, field="args"
        )
    known = {a.name: a for a in spec.args}
    unknown = sorted(set(args) - set(known))
    if unknown:
        allowed = ", ".join(known) if known else "none"
        raise ProtocolError(
            f"{name}: unknown argument(s) {unknown} (allowed: {allowed})",
            cmd_id=cmd_id,
            field=f"args.{unknown[0]}",
        )
    out: dict[str, Any] = {}
    for a in spec.args:
        if a.name in args:
            out[a.name] = _check_arg(a, args[a.name], cmd_id, name)
        elif a.required:
            raise ProtocolError(
                f"{name}.{a.name}: missing (allowed: {a.allowed()})", cmd_id=cmd_id, field=f"args.{a.name}"
            )
    if spec.at_least_one and not out:
        raise ProtocolError(f"{name}: give at least one of {', '.join(known)}", cmd_id=cmd_id, field="args")
    return Command(cmd_id, name, out, client, received_s)


class _BadNumber(ValueError):
    """Raised from the decoder's number hooks (internal to :func:`parse_line`)."""


def _parse_int(text: str) -> int:
    if len(text) > MAX_NUMBER_CHARS:
        raise _BadNumber(f"number of {len(text)} digits (allowed: <= {MAX_NUMBER_CHARS} characters)")
    return int(text)


def _parse_float(text: str) -> float:
    if len(text) > MAX_NUMBER_CHARS:
        raise _BadNumber(f"number of {len(text)} characters (allowed: <= {MAX_NUMBER_CHARS})")
    return float(text)


def _parse_constant(text: str) -> float:
    raise _BadNumber(f"{text} is not JSON (allowed: finite numbers)")


_DECODER = json.JSONDecoder(parse_int=_parse_int, parse_float=_parse_float, parse_constant=_parse_constant)


def parse_line(line: bytes | str, *, client: int = 0, received_s: float = 0.0) -> Command:
    """Decode one line (without its newline) and validate it.

    Total: any bytes give a :class:`Command` or a :class:`ProtocolError`, in time bounded by the
    line's length (at most :data:`MAX_LINE_BYTES`, :data:`MAX_BRACKETS` brackets,
    :data:`MAX_NUMBER_CHARS` per number).

    Raises:
        ProtocolError: Too long, too deeply nested, not UTF-8, not JSON, a number too long, or
            any :func:`parse_command` failure.
    """
    if len(line) > MAX_LINE_BYTES:
        raise ProtocolError(f"line too long ({len(line)} bytes, allowed: <= {MAX_LINE_BYTES})")
    try:
        raw = line.encode("utf-8", "surrogatepass") if isinstance(line, str) else bytes(line)
    except UnicodeError:
        raise ProtocolError("line is not valid UTF-8") from None
    n_brackets = raw.count(b"[") + raw.count(b"{")
    if n_brackets > MAX_BRACKETS:
        raise ProtocolError(f"line has {n_brackets} brackets (allowed: <= {MAX_BRACKETS})")
    try:
        text = raw.decode("utf-8")
        obj = _DECODER.decode(text)
    except UnicodeDecodeError:
        raise ProtocolError("line is not valid UTF-8") from None
    except _BadNumber as err:
        raise ProtocolError(f"line is not acceptable JSON: {err}") from None
    except json.JSONDecodeError as err:
        raise ProtocolError(f"line is not valid JSON: {err.msg} at column {err.colno}") from None
    except (ValueError, RecursionError, OverflowError, MemoryError) as err:  # belt and braces
        raise ProtocolError(f"line is not valid JSON ({type(err).__name__})") from None
    try:
        return parse_command(obj, client=client, received_s=received_s)
    except ProtocolError:
        raise
    except Exception as err:  # noqa: BLE001 - any other failure of a validator is a refusal, never a crash
        cmd_id = obj.get("id") if isinstance(obj, dict) else None
        if isinstance(cmd_id, bool) or not isinstance(cmd_id, int) or not 0 <= cmd_id <= MAX_ID:
            cmd_id = None
        raise ProtocolError(f"command not understood ({type(err).__name__})", cmd_id=cmd_id) from None


def describe_commands() -> list[dict[str, Any]]:
    """The command table as JSON-ready dicts (for help screens and docs)."""
    out = []
    for c in COMMANDS.values():
        out.append(
            {
                "cmd": c.name,
                "description": c.description,
                "args": [
                    {
                        "name": a.name,
                        "kind": a.kind,
                        "lo": a.lo,
                        "hi": a.hi,
                        "unit": a.unit,
                        "required": a.required,
                        "allowed": a.allowed(),
                    }
                    for a in c.args
                ],
                "at_least_one": c.at_least_one,
            }
        )
    return out


@dataclass(frozen=True)
class FieldSpec:
    """One field of a service -> client event.

    Attributes:
        name: Key in the event object.
        kind: JSON type: "number", "integer", "string", "boolean", or "string|null" etc.
        description: What it is, with its unit.
        required: Always present.
    """

    name: str
    kind: str
    description: str = ""
    required: bool = True


def _session_fields() -> tuple[FieldSpec, ...]:
    return (
        FieldSpec("t_s", "number", "service time of the event, s"),
        FieldSpec("patient_id", "string", "the open session's pseudonymous patient ID"),
        FieldSpec("wall_time", "string", "UTC time, ISO 8601, seconds"),
    )


_TRANSITION_FIELDS = (
    FieldSpec(
        "from", "string", "safety state before (idle, enabling, holding, exercising, stopping, fault, estop)"
    ),
    FieldSpec("to", "string", "safety state after"),
    FieldSpec("reason", "string", "why, with the measured value and the limit"),
    FieldSpec("code", "string", "the reason's code (hil.service.safety.Reason)"),
    FieldSpec("t_s", "number", "service time, s"),
)

EVENTS: dict[str, tuple[str, tuple[FieldSpec, ...]]] = {
    "hello": (
        "the first line on every connection: the protocol version and a JSON Schema per command and event",
        (
            FieldSpec(
                "protocol_version", "integer", "PROTOCOL_VERSION; a client refuses a version it does not know"
            ),
            FieldSpec("max_line_bytes", "integer", "the longest line either side may send, bytes"),
            FieldSpec("commands", "object", "command name -> JSON Schema of its line"),
            FieldSpec("events", "object", "event kind -> JSON Schema"),
        ),
    ),
    "transition": ("the supervisor changed the safety state", _TRANSITION_FIELDS),
    "safety": (
        "a safety verdict without a state change (plausibility, recovery); from == to",
        _TRANSITION_FIELDS,
    ),
    "note": (
        "a clinician's note was added (add_note)",
        (FieldSpec("text", "string", "the note, 1-1000 characters"), *_session_fields()),
    ),
    "therapist": (
        "the session's therapist was named (set_therapist)",
        (FieldSpec("name", "string", "name or initials, one line"), *_session_fields()),
    ),
    "pain": (
        "a pain rating was recorded (report_pain)",
        (FieldSpec("level", "integer", "numeric rating scale, 0 = no pain, 10 = worst"), *_session_fields()),
    ),
    "report": (
        "the session report after end_session: written, or why not",
        (
            FieldSpec("patient_id", "string", "pseudonymous patient ID"),
            FieldSpec("started_at", "string", "the session's start, ISO 8601"),
            FieldSpec("report_dir", "string", "the report's directory"),
            FieldSpec("ok", "boolean", "the report was written"),
            FieldSpec("html", "string", "the HTML report's path (when ok)", required=False),
            FieldSpec("pdf", "string", "the PDF report's path (when ok)", required=False),
            FieldSpec("error", "string", "why there is no report (when not ok)", required=False),
        ),
    ),
    "recording_failed": (
        "the session file cannot be written any more; the exercise goes on, unrecorded",
        (
            FieldSpec("t_s", "number", "service time, s"),
            FieldSpec("error", "string", "the writer's error"),
            FieldSpec("errno", "integer|null", "the OS error number, if any"),
            FieldSpec("records_lost", "integer", "records not written so far"),
            FieldSpec("file", "string|null", "the session file"),
        ),
    ),
}
"""Every event kind the service publishes (``{"type": "event", "kind": ...}``): what it means and
its fields. The protocol reference and :func:`message_schemas` come from this table."""


def _json_type(kind: str) -> Any:
    names = {"float": "number", "int": "integer", "str": "string"}
    types = [names.get(k, k) for k in kind.split("|")]
    return types[0] if len(types) == 1 else types


def command_schema(spec: CommandSpec) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one client -> service command line."""
    props: dict[str, Any] = {}
    for a in spec.args:
        p: dict[str, Any] = {"type": _json_type(a.kind)}
        if a.kind in ("float", "int"):
            if a.lo is not None:
                p["minimum"] = a.lo if a.kind == "float" else int(a.lo)
            if a.hi is not None:
                p["maximum"] = a.hi if a.kind == "float" else int(a.hi)
        desc = a.description or a.allowed()
        p["description"] = desc + (f" ({a.unit})" if a.unit and a.unit not in desc else "")
        props[a.name] = p
    args: dict[str, Any] = {"type": "object", "properties": props, "additionalProperties": False}
    required = [a.name for a in spec.args if a.required]
    if required:
        args["required"] = required
    if spec.at_least_one:
        args["minProperties"] = 1
    top_required = ["id", "cmd"] + (["args"] if required or spec.at_least_one else [])
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": spec.name,
        "description": spec.description,
        "type": "object",
        "properties": {
            "id": {"type": "integer", "minimum": 0, "maximum": MAX_ID},
            "cmd": {"const": spec.name},
            "args": args,
        },
        "required": top_required,
        "additionalProperties": False,
    }


def event_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of one event kind (:data:`EVENTS`)."""
    description, fields = EVENTS[kind]
    props: dict[str, Any] = {"type": {"const": "event"}, "kind": {"const": kind}}
    for f in fields:
        props[f.name] = {"type": _json_type(f.kind), "description": f.description}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"event {kind}",
        "description": description,
        "type": "object",
        "properties": props,
        "required": ["type", "kind", *[f.name for f in fields if f.required]],
    }


def message_schemas() -> dict[str, Any]:
    """The protocol's version and a schema per command and per event (docs, clients)."""
    return {
        "protocol_version": PROTOCOL_VERSION,
        "max_line_bytes": MAX_LINE_BYTES,
        "commands": {name: command_schema(spec) for name, spec in COMMANDS.items()},
        "events": {kind: event_schema(kind) for kind in EVENTS},
    }


def hello_event() -> dict[str, Any]:
    """The first line the service sends on every connection: ``{"type": "event", "kind":
    "hello", "protocol_version", "max_line_bytes", "commands", "events"}`` (:func:`message_schemas`)."""
    return {"type": "event", "kind": "hello", **message_schemas()}


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------


def command_message(cmd_id: int, cmd: str, args: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Client -> service message."""
    return {"id": cmd_id, "cmd": cmd, "args": dict(args or {})}


def reply_message(
    cmd_id: int | None, ok: bool, reason: str = "", data: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Service -> client reply (``id`` is null when the request's id could not be read)."""
    return {"type": "reply", "id": cmd_id, "ok": bool(ok), "reason": str(reason), "data": dict(data or {})}


def snapshot_message(snapshot: Mapping[str, Any]) -> dict[str, Any]:
    """Service -> client snapshot (the provider's fields, plus ``type``)."""
    msg = {"type": "snapshot"}
    msg.update(snapshot)
    msg["type"] = "snapshot"
    return msg


def event_message(kind: str, **fields: Any) -> dict[str, Any]:
    """Service -> client event, e.g. ``event_message("transition", **{"from": "IDLE", "to":
    "HOLDING"}, reason="enabled", t_s=1.2)``."""
    msg: dict[str, Any] = {"type": "event", "kind": kind}
    msg.update(fields)
    return msg


def transition_event(from_state: str, to_state: str, reason: str, t_s: float) -> dict[str, Any]:
    """The supervisor's state-transition event."""
    return event_message("transition", **{"from": from_state, "to": to_state}, reason=reason, t_s=t_s)


def _sanitize(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    if hasattr(o, "item") and callable(o.item):  # numpy scalar
        return _sanitize(o.item())
    if hasattr(o, "value") and hasattr(o, "name"):  # Enum
        return _sanitize(o.value)
    return o


def encode_message(msg: Mapping[str, Any]) -> bytes:
    """One line of UTF-8 JSON with its newline; non-finite floats become null.

    Raises:
        ValueError: The encoded line exceeds :data:`MAX_LINE_BYTES`, or is not serialisable.
    """
    try:
        text = json.dumps(msg, allow_nan=False, separators=(",", ":"))
    except (ValueError, TypeError):
        text = json.dumps(_sanitize(msg), allow_nan=False, separators=(",", ":"))
    data = text.encode("utf-8")
    if len(data) > MAX_LINE_BYTES:
        raise ValueError(f"message of {len(data)} bytes exceeds the line limit of {MAX_LINE_BYTES}")
    return data + b"\n"


def decode_message(line: bytes | str) -> dict[str, Any]:
    """Decode one service -> client line (client side).

    Raises:
        ValueError: Not JSON or not an object.
    """
    obj = json.loads(line)
    if not isinstance(obj, dict):
        raise ValueError(f"expected a JSON object, got {type(obj).__name__}")
    return obj


class LineBuffer:
    """Accumulates received bytes and splits them into lines of at most ``max_line`` bytes.

    Args:
        max_line: Longest line accepted (bytes, without the newline).
    """

    __slots__ = ("_buf", "max_line", "overflowed")

    def __init__(self, max_line: int = MAX_LINE_BYTES) -> None:
        self._buf = bytearray()
        self.max_line = max_line
        self.overflowed = False

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return the complete lines (newline stripped, empty lines skipped).

        After a line longer than ``max_line`` (with or without its newline yet), ``overflowed``
        is set and the buffer is discarded: the connection should be closed.
        """
        self._buf += data
        lines: list[bytes] = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                break
            if i > self.max_line:
                self.overflowed = True
                self._buf.clear()
                return lines
            line = bytes(self._buf[:i]).rstrip(b"\r")
            del self._buf[: i + 1]
            if line.strip():
                lines.append(line)
        if len(self._buf) > self.max_line:
            self.overflowed = True
            self._buf.clear()
        return lines

    def __len__(self) -> int:
        return len(self._buf)


__all__ = [
    "AMPLITUDE_RAD_RANGE",
    "ArgSpec",
    "CENTRE_RAD_RANGE",
    "COMMANDS",
    "Command",
    "CommandSpec",
    "LineBuffer",
    "MAX_BRACKETS",
    "MAX_LINE_BYTES",
    "MAX_NUMBER_CHARS",
    "PERIOD_S_RANGE",
    "PROTOCOL_VERSION",
    "ProtocolError",
    "REPETITIONS_RANGE",
    "SUBSCRIBE_RATE_HZ_RANGE",
    "command_message",
    "decode_message",
    "describe_commands",
    "encode_message",
    "event_message",
    "EVENTS",
    "FieldSpec",
    "command_schema",
    "event_schema",
    "message_schemas",
    "hello_event",
    "parse_command",
    "parse_line",
    "reply_message",
    "snapshot_message",
    "transition_event",
]
