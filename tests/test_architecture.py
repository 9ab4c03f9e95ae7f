"""The direction of imports (pyproject.toml, [tool.importlinter]) is checked by import-linter."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import importlinter  # noqa: F401  (in the test extras: a missing checker fails, it does not skip)

ROOT = Path(__file__).resolve().parent.parent

# In a child process: import-linter's CLI reconfigures logging (dictConfig disables every existing
# logger), which would silence the loggers later tests capture.
_LINT = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True))"


def _lint(config: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", _LINT, str(config)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_import_contracts_hold() -> None:
    r = _lint(ROOT / "pyproject.toml")
    assert r.returncode == 0, (
        "an import-linter contract is broken (run `lint-imports`):\n" + r.stdout + r.stderr
    )


def test_a_broken_contract_fails(tmp_path: Path) -> None:
    """The check can fail: a contract the code is known to break (the service imports its loop)."""
    broken = tmp_path / "broken.toml"
    shutil.copyfile(ROOT / "pyproject.toml", broken)
    with broken.open("a") as f:
        f.write(
            "\n[[tool.importlinter.contracts]]\n"
            'name = "known false"\n'
            'type = "forbidden"\n'
            'source_modules = ["hil.service.hilservice"]\n'
            'forbidden_modules = ["hil.service.rtloop"]\n'
        )
    r = _lint(broken)
    assert r.returncode != 0 and "known false BROKEN" in r.stdout, r.stdout + r.stderr


def test_the_dashboard_client_never_loads_the_control_server() -> None:
    """At run time too: the dashboard's client finds the socket without importing the server."""
    code = (
        "import sys; from hil.dashboard import client; p = client.default_socket_path(); "
        "from hil.service import control_client; assert p == control_client.default_socket_path(); "
        "loaded = sorted(m for m in sys.modules if m.startswith('hil.service.')); "
        "assert 'hil.service.control' not in loaded, loaded; print(loaded)"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
