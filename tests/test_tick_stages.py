"""The tick as explicit stages (hil/service/tick): small, marked, and joined by one frame.

- complexity: ``HilService._tick`` and every stage stay under ruff's McCabe limit of 10, with
  ``noqa`` ignored (the old tick, 50, sat behind a ``noqa: C901``);
- every stage function (``stage(svc, fr)``) of hil/service/tick is marked ``@realtime``, so
  tests/test_hotpath.py checks its code;
- the stages exchange values only through :class:`TickFrame`'s slots: every ``fr.<name>`` a
  stage reads or writes is a slot (a misspelt one is found here, not on the cold branch that
  would raise AttributeError in the tick), and a frame cannot grow attributes.
"""

from __future__ import annotations

import ast
import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hil.core import hotpath
from hil.service.tick.frame import TickFrame

ROOT = Path(__file__).resolve().parents[1]
TICK = ROOT / "hil" / "service" / "tick"
STAGE_MODULES = sorted(p.stem for p in TICK.glob("*.py") if p.stem not in ("__init__", "frame"))


def _ruff() -> str:
    exe = Path(sys.executable).parent / "ruff"
    if exe.exists():
        return str(exe)
    found = shutil.which("ruff")
    if found is None:
        pytest.fail("ruff is not installed: it is in the test extras (pip install -e '.[test]')")
    return found


def _complex(paths: list[str], limit: int) -> list[str]:
    r = subprocess.run(
        [
            _ruff(),
            "check",
            "--no-cache",
            "--ignore-noqa",
            "--select",
            "C901",
            "--config",
            f"lint.mccabe.max-complexity={limit}",
            "--output-format",
            "concise",
            *paths,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode in (0, 1) and not r.stderr.strip(), r.stderr  # 2: ruff itself failed
    return [ln for ln in r.stdout.splitlines() if "C901" in ln]


def test_tick_and_stages_are_small() -> None:
    stages = _complex(["hil/service/tick"], 10)
    assert not stages, stages
    tick = [ln for ln in _complex(["hil/service/hilservice.py"], 10) if "`_tick`" in ln]
    assert not tick, tick


def test_the_complexity_check_can_fail() -> None:
    # the same check, at a limit the stages are known to exceed, reports them
    assert any("drive_state" in ln for ln in _complex(["hil/service/tick"], 3))


def _stage_functions() -> list[tuple[str, ast.FunctionDef]]:
    out = []
    for m in STAGE_MODULES:
        tree = ast.parse((TICK / f"{m}.py").read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and [a.arg for a in node.args.args][:1] == ["svc"]:
                out.append((m, node))
    return out


def test_every_stage_is_marked_realtime() -> None:
    for m in STAGE_MODULES:
        importlib.import_module(f"hil.service.tick.{m}")
    fns = _stage_functions()
    assert len(fns) >= 12, [f.name for _, f in fns]
    unmarked = [
        f"hil.service.tick.{m}:{f.name}"
        for m, f in fns
        if f"hil.service.tick.{m}:{f.name}" not in hotpath.REGISTRY
    ]
    assert not unmarked, unmarked


def test_stages_use_only_the_frames_slots() -> None:
    slots = set(TickFrame.__slots__)
    bad = []
    for m, fn in _stage_functions():
        if "fr" not in [a.arg for a in fn.args.args]:
            continue
        for node in ast.walk(fn):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id == "fr"
                and node.attr not in slots
            ):
                bad.append(f"{m}.{fn.name}:{node.lineno}: fr.{node.attr}")
    assert not bad, bad


def test_the_frame_cannot_grow() -> None:
    fr = TickFrame()
    assert not hasattr(fr, "__dict__")
    with pytest.raises(AttributeError):
        fr.theta = 0.0  # type: ignore[attr-defined]  # a misspelt theta_rad
