"""ruff and mypy over the tree, with the configuration in pyproject.toml.

- ``ruff check``: every rule selected in ``[tool.ruff.lint]``, over every Python file of the
  repository. A new violation fails here; ``ignore`` holds only the deliberate choices.
- ``ruff format --check``: the tree is formatted (run ``ruff format .`` before committing).
- ``mypy``: the modules listed in ``[tool.mypy] files`` (the ones clean today). A module joins the
  list once it is clean, and the list never shrinks.

docs/design.md ("Lint and types") has the rule sets and how a module joins the mypy list.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    exe = BIN / name
    if exe.exists():
        return str(exe)
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed: it is in the test extras (pip install -e '.[test]')")
    return found


def _run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_ruff_check_is_clean():
    res = _run(_tool("ruff"), "check", "--no-cache", "--output-format", "concise", ".")
    assert res.returncode == 0, f"ruff check found:\n{res.stdout}{res.stderr}"


def test_ruff_ignores_only_the_deliberate_choices():
    # No "pending" list any more: a rule is either enforced or ignored on purpose, with its reason
    # in pyproject.toml. Widening this set is a decision to make here, not in passing.
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert set(cfg.get("ignore", [])) <= {"E501", "SIM105", "SIM108"}, cfg["ignore"]


def test_ruff_format_is_clean():
    res = _run(_tool("ruff"), "format", "--check", "--no-cache", ".")
    assert res.returncode == 0, f"ruff format would reformat (run `ruff format .`):\n{res.stdout}{res.stderr}"


def test_ruff_format_catches_an_unformatted_file(tmp_path):
    # The check can fail: the same configuration on a file the formatter would change.
    bad = tmp_path / "bad.py"
    bad.write_text("x = {  'a':1 }\n")
    res = _run(
        _tool("ruff"), "format", "--check", "--no-cache", "--config", str(ROOT / "pyproject.toml"), str(bad)
    )
    assert res.returncode == 1 and "bad.py" in res.stdout + res.stderr, res.stdout + res.stderr


def test_ruff_never_ignores_undefined_names():
    # F821 (an undefined name: a NameError waiting on a path no test took) must never be pending.
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert "F821" not in cfg.get("ignore", []) and "F" in cfg["select"]
    res = _run(_tool("ruff"), "check", "--no-cache", "--select", "F821,F811,F823,E9,F63,F7", ".")
    assert res.returncode == 0, res.stdout + res.stderr


def test_ruff_catches_an_undefined_name(tmp_path):
    # The check can fail: the same configuration on a file with the F821 of telemetry.py's past.
    bad = tmp_path / "bad.py"
    bad.write_text(
        'from __future__ import annotations\n\n\ndef f() -> "subprocess.Popen[bytes]":\n    raise SystemExit\n'
    )
    res = _run(_tool("ruff"), "check", "--no-cache", "--config", str(ROOT / "pyproject.toml"), str(bad))
    assert res.returncode == 1 and "F821" in res.stdout, res.stdout + res.stderr


def test_mypy_on_the_enforced_modules():
    files = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mypy"]["files"]
    assert "hil/core/plant.py" in files and all((ROOT / f).exists() for f in files), files
    res = _run(sys.executable, "-m", "mypy", "--no-incremental")
    assert res.returncode == 0, f"mypy on {files}:\n{res.stdout}{res.stderr}"


def test_mypy_catches_a_type_error(tmp_path):
    # The check can fail: the same configuration on a file that returns a str as an int.
    bad = tmp_path / "bad.py"
    bad.write_text("def f() -> int:\n    return 'x'\n")
    res = _run(
        sys.executable,
        "-m",
        "mypy",
        "--no-incremental",
        "--config-file",
        str(ROOT / "pyproject.toml"),
        str(bad),
    )
    assert res.returncode == 1 and "[return-value]" in res.stdout, res.stdout + res.stderr
