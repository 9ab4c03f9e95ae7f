"""The hot-loop rules, checked on the code of every function marked ``@realtime`` (hil/core/hotpath.py).

The rule set (docs/design.md, "Hot-loop rules"): a real-time function contains no

- logging call (``log.*``, ``logger.*``, ``logging.*``), no ``print``;
- string formatting: f-strings, ``%`` or ``+`` on a string literal, ``.format()``, ``str()``/``repr()``/``format()``;
- comprehension or generator expression, no ``lambda``;
- literal container (list, dict or set display; a tuple display other than a 2-3 element swap/unpack,
  which CPython compiles without building a tuple); no ``list()``/``dict()``/``set()``/``tuple()``/
  ``sorted()``/``bytes()``/``bytearray()`` call;
- sleep or blocking wait (``sleep``, ``.wait``, ``.join``, ``.acquire``, ``.recv``, ``select``, ``input``);
- file I/O (``open``, ``.flush``, ``fsync``, ``.read_text`` & co., ``mkdir``);
- ``import`` statement.

A line may break a rule on purpose with ``# hot: ok <reason>`` (a cold branch: a fault path, a
once-per-session event). The escape covers the simple statement it is on (or, for a compound
statement, its header). :func:`test_escapes_are_listed` prints every escape, so that they stay visible.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import textwrap
from dataclasses import dataclass
from typing import Any

import pytest

from hil.core import hotpath

#: The modules whose real-time functions are marked; importing them fills hotpath.REGISTRY.
MODULES = (
    "hil.service.hilservice",
    "hil.service.tick.drive_state",
    "hil.service.tick.holdoff",
    "hil.service.tick.observer",
    "hil.service.tick.estimation",
    "hil.service.tick.supervise",
    "hil.service.tick.reference",
    "hil.service.tick.command",
    "hil.service.tick.record",
    "hil.service.tick.commands",
    "hil.service.tick.interaction",
    "hil.core.interaction",
    "hil.service.rtloop",
    "hil.core.statefilter",
    "hil.core.rtob",
    "hil.core.estimators",
    "hil.core.feedforward",
    "hil.core.controller",
    "hil.service.safety",
    "hil.service.plausibility",
    "hil.service.telemetry.ring",
    "drivers.cia402.codec",
    "hil.service.control",
    "drivers.cia402.driver",
)

#: What must stay marked: the tick and each stage it runs every period. Unmarking one fails here.
REQUIRED = (
    "hil.service.hilservice:HilService._tick",
    # the tick's stages (hil/service/tick), in the order the tick runs them
    "hil.service.tick.drive_state:clock",
    "hil.service.tick.drive_state:drive_state",
    "hil.service.tick.drive_state:_lockstep_miss",
    "hil.service.tick.holdoff:Holdoff.hold",
    "hil.service.tick.holdoff:Holdoff.active",
    "hil.service.tick.observer:state_filter",
    "hil.service.tick.observer:observer",
    "hil.service.tick.estimation:Estimate.update",
    "hil.service.tick.estimation:FeedForward.update",
    "hil.service.tick.supervise:supervise",
    "hil.service.tick.reference:Reference.update",
    "hil.service.tick.reference:Reference._plausibility_step",
    "hil.service.tick.reference:Reference._lowering",
    "hil.service.tick.reference:Reference._exercise",
    "hil.service.tick.reference:PidTorque.update",
    "hil.service.tick.command:command_out",
    "hil.service.tick.command:_sync_sent",
    "hil.service.tick.record:Record.update",
    "hil.service.tick.interaction:PatientTorque.update",
    "hil.service.tick.interaction:PatientTorque.exercise_torque",
    "hil.service.tick.interaction:PatientTorque._estimate",
    "hil.service.tick.interaction:PatientTorque._yield_watch",
    "hil.service.tick.interaction:PatientTorque._work_and_range",
    "hil.core.interaction:PatientTorqueObserver.update",
    "hil.core.interaction:ActivityDetector.update",
    "hil.core.interaction:YieldDetector.update",
    "hil.core.interaction:AssistAdapter.update",
    "hil.core.interaction:friction_comp_nm",
    "hil.core.interaction:wall_torque_nm",
    "hil.core.interaction:speed_brake_nm",
    "hil.core.interaction:resistive_torque_nm",
    "hil.core.interaction:assist_torque_nm",
    "hil.core.interaction:compliant_hold_torque_nm",
    "hil.core.interaction:yield_velocity_ref",
    "hil.core.interaction:dither_nm",
    "hil.service.tick.commands:control",
    "hil.service.tick.commands:control_commands",
    "hil.service.tick.commands:autostart",
    "hil.service.tick.commands:end_of_run",
    "hil.service.hilservice:ExerciseRunner.step",
    "hil.service.rtloop:RtLoop.wait_next",
    "hil.service.rtloop:RtLoop.tick_done",
    "hil.service.rtloop:LoopStats.record",
    "hil.core.statefilter:KalmanCaFilter.update",
    "hil.core.statefilter:PseudoDiffFilter.update",
    "hil.core.rtob:Rtob.update",
    "hil.core.estimators:Estimator.update",
    "hil.core.estimators:RlsEstimator._update",
    "hil.core.estimators:RlsEstimator._regressors",
    "hil.core.estimators:Estimator._ok",
    "hil.core.statefilter:KalmanCaFilter._predict",
    "hil.core.feedforward:GravityFeedForward.update",
    "hil.core.controller:Pid.update",
    "hil.core.controller:quintic_smoothstep",
    "hil.core.controller:PassiveRomTrajectory.evaluate",
    "hil.core.statefilter:_check_meas",
    "drivers.cia402.codec:UnitScale.torque_nm_to_permille",
    "hil.service.safety:Supervisor.observe",
    "hil.service.safety:Supervisor.limit",
    "hil.service.safety:Supervisor._observe_latched",
    "hil.service.safety:Supervisor._check_feedback",
    "hil.service.safety:Supervisor._check_drive",
    "hil.service.safety:Supervisor._check_loop",
    "hil.service.safety:Supervisor._check_powered",
    "hil.service.safety:Supervisor._check_motion",
    "hil.service.safety:Supervisor._check_current",
    "hil.service.safety:Supervisor._check_estimator",
    "hil.service.safety:Supervisor._progress_enabling",
    "hil.service.safety:Supervisor._progress_stopping",
    "hil.service.telemetry.ring:TelemetryRing.claim",
    "hil.service.telemetry.ring:TelemetryRing.commit",
    "hil.service.control:ControlServer.poll_command",
    "drivers.cia402.driver:Cia402Drive.poll",
    "drivers.cia402.driver:Cia402Drive.write",
    "drivers.cia402.driver:Cia402Drive.send_sync",
    "drivers.cia402.driver:Cia402Drive._on_tpdo1",
    "drivers.cia402.driver:Cia402Drive._on_tpdo2",
)

ESCAPE = re.compile(r"#\s*hot:\s*ok\b\s*(.*)")
_LOGGERS = {"log", "logger", "logging", "_log", "LOG"}
_LOG_METHODS = {"debug", "info", "warning", "warn", "error", "exception", "critical", "log"}
_BUILDERS = {
    "list",
    "dict",
    "set",
    "frozenset",
    "tuple",
    "sorted",
    "bytes",
    "bytearray",
    "str",
    "repr",
    "format",
}
_BLOCKING_ATTRS = {"sleep", "wait", "join", "acquire", "recv", "recvfrom", "recv_into", "select", "accept"}
_BLOCKING_NAMES = {"sleep", "input", "select"}
_IO_ATTRS = {
    "flush",
    "fsync",
    "read_text",
    "write_text",
    "read_bytes",
    "write_bytes",
    "mkdir",
    "makedirs",
    "readline",
    "readlines",
}
_IO_NAMES = {"open", "print", "input"}


@dataclass(frozen=True)
class Finding:
    line: int  # line number in the file
    rule: str
    text: str


def _header_span(stmt: ast.stmt) -> tuple[int, int]:
    """Lines a ``# hot: ok`` may sit on to cover ``stmt``: all of a simple statement, the header of a
    compound one."""
    body = getattr(stmt, "body", None)
    if isinstance(body, list) and body and isinstance(body[0], ast.stmt):
        return stmt.lineno, max(stmt.lineno, body[0].lineno - 1)
    return stmt.lineno, stmt.end_lineno or stmt.lineno


def _rule(node: ast.AST, parent: ast.AST | None) -> str | None:
    """The rule ``node`` breaks, or None."""
    if isinstance(node, (ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp)):
        return "comprehension"
    if isinstance(node, ast.Lambda):
        return "lambda"
    if isinstance(node, ast.JoinedStr):
        return "f-string"
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return "import"
    if isinstance(node, (ast.List, ast.Dict, ast.Set)) and not isinstance(
        getattr(node, "ctx", None), ast.Store
    ):
        return "container display"
    if isinstance(node, ast.Tuple) and isinstance(node.ctx, ast.Load):
        if all(isinstance(e, ast.Constant) for e in node.elts):
            return None  # folded into a constant at compile time
        if (
            isinstance(parent, ast.Assign)
            and len(parent.targets) == 1
            and isinstance(parent.targets[0], ast.Tuple)
            and len(parent.targets[0].elts) == len(node.elts) <= 3
        ):
            return None  # a, b = x, y: compiled to a stack swap, no tuple built
        return "tuple display"
    if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mod, ast.Add)):
        for side in (node.left, node.right):
            if isinstance(side, ast.Constant) and isinstance(side.value, (str, bytes)):
                return "string formatting"
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Name):
            if f.id in _IO_NAMES:
                return "file I/O / print"
            if (
                f.id.lstrip("_") in _BLOCKING_NAMES or f.id.lstrip("_") in _BLOCKING_ATTRS
            ):  # sleep = time.sleep
                return "blocking call"
            if f.id in _BUILDERS:
                return "container or string built"
        elif isinstance(f, ast.Attribute):
            if f.attr in _LOG_METHODS and isinstance(f.value, ast.Name) and f.value.id in _LOGGERS:
                return "logging"
            if f.attr == "format":
                return "string formatting"
            if f.attr in _BLOCKING_ATTRS:
                return "blocking call"
            if f.attr in _IO_ATTRS:
                return "file I/O / print"
    return None


def check_source(src: str, first_line: int = 1) -> tuple[list[Finding], list[Finding]]:
    """Check one function's source. Returns (violations, escapes): line numbers from ``first_line``."""
    src = textwrap.dedent(src)
    lines = src.splitlines()
    tree = ast.parse(src)
    fn = tree.body[0]
    assert isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)), type(fn)
    found: list[Finding] = []
    escaped: list[Finding] = []

    def escape_of(stmt: ast.stmt | None, line: int) -> str | None:
        spans = [(line, line)]
        if stmt is not None:
            spans.append(_header_span(stmt))
        for lo, hi in spans:
            for i in range(lo, hi + 1):
                m = ESCAPE.search(lines[i - 1])
                if m:
                    return m.group(1).strip() or "(no reason given)"
        return None

    def walk(node: ast.AST, parent: ast.AST | None, stmt: ast.stmt | None) -> None:
        for child in ast.iter_child_nodes(node):
            st = child if isinstance(child, ast.stmt) else stmt
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                found.append(Finding(child.lineno + first_line - 1, "nested def", child.name))
                continue
            rule = _rule(child, node)
            if rule is not None:
                line = getattr(child, "lineno", 0)
                why = escape_of(st, line)
                f = Finding(line + first_line - 1, rule, lines[line - 1].strip() if why is None else why)
                (found if why is None else escaped).append(f)
                if why is not None:
                    continue  # an escaped node covers what it contains
            walk(child, child, st)

    for stmt in fn.body:
        walk(ast.Module(body=[stmt], type_ignores=[]), None, None)
    return found, escaped


def _marked() -> dict[str, Any]:
    for m in MODULES:
        importlib.import_module(m)
    out: dict[str, Any] = {}
    for name in hotpath.REGISTRY:
        mod, qual = name.split(":")
        obj: Any = importlib.import_module(mod)
        for part in qual.split("."):
            obj = getattr(obj, part)
        out[name] = obj
    return out


def _check(fn: Any) -> tuple[list[Finding], list[Finding]]:
    lines, start = inspect.getsourcelines(fn)
    # skip the decorator lines: the def is what we parse
    i = 0
    while lines[i].lstrip().startswith("@"):
        i += 1
    return check_source("".join(lines[i:]), start + i)


def test_required_functions_are_marked():
    marked = _marked()
    missing = [n for n in REQUIRED if n not in marked]
    assert not missing, f"real-time functions no longer marked @realtime: {missing}"


def test_marker_returns_the_function_unchanged():
    def f(x: int) -> int:
        return x + 1

    n = len(hotpath.REGISTRY)
    assert hotpath.realtime(f) is f
    assert hotpath.REGISTRY[n:] == [f"{__name__}:test_marker_returns_the_function_unchanged.<locals>.f"]
    del hotpath.REGISTRY[n:]


@pytest.mark.parametrize("name", sorted(set(REQUIRED) | set(_marked())))
def test_realtime_function_obeys_the_hot_loop_rules(name):
    fn = _marked()[name]
    found, _ = _check(fn)
    path = inspect.getsourcefile(fn)
    assert not found, "\n".join(f"{path}:{f.line}: {f.rule}: {f.text}" for f in found)


def test_escapes_are_listed(capsys):
    rows = []
    for name, fn in sorted(_marked().items()):
        _, escaped = _check(fn)
        path = inspect.getsourcefile(fn)
        rows += [f"{path}:{e.line}: {name}: {e.rule}: {e.text}" for e in escaped]
    with capsys.disabled():
        print(f"\n# hot: ok escapes in real-time functions ({len(rows)}):")
        for r in rows:
            print("  " + r)
    for r in rows:  # an escape says why
        assert not r.endswith("(no reason given)"), r


# ---- the checker itself can fail: one synthetic function per rule -----------------------------------
_BAD = {
    "logging": "def f(x):\n    log.warning('x %s', x)\n",
    "f-string": "def f(x):\n    y = f'{x}'\n",
    "string formatting": "def f(x):\n    y = 'x=%d' % x\n",
    "comprehension": "def f(xs):\n    return sum(x for x in xs)\n",
    "container display": "def f(x):\n    return [x]\n",
    "tuple display": "def f(x, y):\n    return x, y\n",
    "lambda": "def f(xs):\n    xs.sort(key=lambda v: v)\n",
    "blocking call": "def f():\n    time.sleep(0.001)\n",
    "blocking call (alias)": "def f(bus):\n    recv = bus.recv\n    recv(0.1)\n",
    "file I/O / print": "def f():\n    print('tick')\n",
    "import": "def f():\n    import os\n",
    "container or string built": "def f(x):\n    return str(x)\n",
}


@pytest.mark.parametrize("rule", sorted(_BAD))
def test_checker_finds_each_rule(rule):
    found, escaped = check_source(_BAD[rule])
    assert [f.rule for f in found] == [rule.split(" (")[0]] and not escaped


def test_checker_honours_and_reports_an_escape():
    src = (
        "def f(x):\n"
        "    if x < 0:\n"
        "        raise ValueError(f'negative: {x}')  # hot: ok the fault path, once\n"
        "    return x\n"
    )
    found, escaped = check_source(src)
    assert not found
    assert [(e.rule, e.text) for e in escaped] == [("f-string", "the fault path, once")]


def test_checker_escape_covers_a_multiline_statement_but_not_its_neighbour():
    src = "def f(x):\n    log.error('a %s',  # hot: ok once per fault\n              x)\n    log.error('b')\n"
    found, escaped = check_source(src)
    assert [f.line for f in found] == [4] and [e.line for e in escaped] == [2]


def test_checker_allows_what_compiles_without_allocation():
    src = (
        "def f(self, x, y):\n"
        "    a, b = x, y\n"
        "    c = (1, 2)\n"
        "    if x in (1, 2):\n"
        "        self.n += 1\n"
        "    return a + b\n"
    )
    assert check_source(src) == ([], [])
