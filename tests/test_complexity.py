"""Cyclomatic complexity (ruff's C901, McCabe) of the code issue 15 split, held at 10 or less.

The simulated drive's modules (one protocol each) and the supervisor's per-tick ``observe``
with its named checks were each split from a single function of complexity 25 to 44
(``SimDrive._on_sdo_write`` 25, ``Supervisor.observe`` 44). A new branch that grows one of them
past 10 fails here; split it further instead. Other functions (``Supervisor.limit`` 22,
``SimDriveConfig.__post_init__`` 13, ...) are not held yet.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_COMPLEXITY = 10

#: Every function in these files is held.
SIM_MODULES = tuple(
    f"drivers/sim/{m}.py"
    for m in ("drive", "od", "nmt", "pdo", "cia402", "physics", "faults", "patient", "homing", "estop")
)

#: In hil/service/safety.py, these functions are held (observe and the checks it runs, in order).
SUPERVISOR_FUNCTIONS = frozenset(
    (
        "observe",
        "_observe_latched",
        "_check_feedback",
        "_check_drive",
        "_check_loop",
        "_check_powered",
        "_check_motion",
        "_check_current",
        "_check_estimator",
        "_progress_enabling",
        "_progress_stopping",
    )
)


def _ruff() -> str:
    exe = Path(sys.executable).parent / "ruff"
    found = str(exe) if exe.exists() else shutil.which("ruff")
    if found is None:
        pytest.fail("ruff is not installed: it is in the test extras (pip install -e '.[test]')")
    return found


def _too_complex(*paths: str) -> list[tuple[str, str, int]]:
    """(file, function, line) of every function above MAX_COMPLEXITY in ``paths``."""
    res = subprocess.run(
        [
            _ruff(),
            "check",
            "--no-cache",
            "--isolated",
            "--select",
            "C901",
            "--config",
            f"lint.mccabe.max-complexity={MAX_COMPLEXITY}",
            "--output-format",
            "json",
            *paths,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode in (0, 1), res.stdout + res.stderr
    out = []
    for item in json.loads(res.stdout or "[]"):
        name = item["message"].split("`")[1]  # "`name` is too complex (n > 10)"
        out.append((Path(item["filename"]).relative_to(ROOT).as_posix(), name, item["location"]["row"]))
    return out


def test_simulated_drive_modules_stay_simple():
    assert all((ROOT / m).exists() for m in SIM_MODULES), SIM_MODULES
    found = _too_complex(*SIM_MODULES)
    assert not found, f"functions above complexity {MAX_COMPLEXITY}: {found}"


def test_supervisor_observe_and_its_checks_stay_simple():
    found = [f for f in _too_complex("hil/service/safety.py") if f[1] in SUPERVISOR_FUNCTIONS]
    assert not found, f"functions above complexity {MAX_COMPLEXITY}: {found}"


def test_the_check_finds_a_complex_function(tmp_path):
    # The check can fail: a function of complexity 12.
    body = "".join(f"    if x == {i}:\n        return {i}\n" for i in range(11))
    bad = tmp_path / "bad.py"
    bad.write_text(f"def f(x):\n{body}    return -1\n")
    res = subprocess.run(
        [
            _ruff(),
            "check",
            "--no-cache",
            "--isolated",
            "--select",
            "C901",
            "--config",
            f"lint.mccabe.max-complexity={MAX_COMPLEXITY}",
            "--output-format",
            "json",
            str(bad),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    items = json.loads(res.stdout)
    assert [i["message"].split("`")[1] for i in items] == ["f"], res.stdout
