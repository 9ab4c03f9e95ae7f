"""The product as a user installs it: the wheel outside the checkout, the lock, the extras, the version.

- ``test_the_wheel_works_outside_the_checkout`` builds the wheel, installs it into a new venv in a
  temporary directory and runs ``hil demo --lockstep --duration 2`` and ``hil doctor --print-unit
  --config epos4-can0`` from an empty directory. The new venv gets its third-party packages from the
  test venv (a ``.pth`` line to its site-packages, which is not a site directory there, so the
  checkout's editable install is not seen): what is tested is the wheel's own files.
- The lock satisfies every requirement in pyproject.toml, so ``tools/setup.sh`` installs what the
  project asks for.
- Each extra's absence gives one line that names it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from hil import extras

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements" / "lock.txt"


def _pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def _locked() -> dict[str, list[str]]:
    pins: dict[str, list[str]] = {}
    for line in LOCK.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^ ;\\]+)", line)
        if m:
            pins.setdefault(m.group(1).lower().replace("_", "-"), []).append(m.group(2))
    return pins


def test_the_lock_pins_every_requirement_of_pyproject_within_its_bounds():
    project = _pyproject()
    reqs = list(project["dependencies"])
    for items in project["optional-dependencies"].values():
        reqs += [r for r in items if not r.startswith("rehab-hil")]
    pins = _locked()
    problems = []
    for text in reqs:
        req = Requirement(text)
        name = req.name.lower().replace("_", "-")
        if name not in pins:
            problems.append(f"{name}: not in the lock")
        elif not any(req.specifier.contains(v, prereleases=True) for v in pins[name]):
            problems.append(f"{name}: lock {pins[name]} outside {req.specifier}")
    assert not problems, "run tools/lock.sh: " + "; ".join(problems)


def test_every_lock_entry_carries_hashes():
    blocks = re.split(r"\n(?=[A-Za-z0-9])", LOCK.read_text())
    entries = [b for b in blocks if re.match(r"^[A-Za-z0-9_.-]+==", b)]
    assert len(entries) > 50
    assert all("--hash=sha256:" in b for b in entries)


def test_the_lint_and_type_tools_are_pinned_exactly():
    test_extra = _pyproject()["optional-dependencies"]["test"]
    for tool in ("ruff", "mypy", "import-linter"):
        (req,) = [Requirement(r) for r in test_extra if Requirement(r).name == tool]
        assert str(req.specifier).startswith("=="), f"{tool} must be pinned exactly, got {req.specifier}"


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (whl,) = out.glob("rehab_hil-*.whl")
    return whl


def test_the_wheel_carries_the_profiles_units_and_drive_dictionaries_and_the_git_version(wheel: Path):
    # one test, so that parallel workers never build the wheel in the same tree at once
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {p.relative_to(ROOT / "config").as_posix() for p in (ROOT / "config").rglob("*") if p.is_file()}
    assert shipped, "config/ is empty"
    missing = sorted(s for s in shipped if f"hil/profiles/{s}" not in names)
    assert not missing, f"not in the wheel: {missing}"
    for f in (
        "drivers/data/maxon-epos4-50-15-node1.dcf",
        "drivers/data/generic-cia402-cst.eds",
        "hil/py.typed",
    ):
        assert f in names
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(wheel).read(meta).decode()
    assert "License-Expression: BSD-3-Clause" in text
    assert "Provides-Extra: dashboard" in text and "Provides-Extra: all" in text
    assert "Requires-Dist: scipy" in text
    assert not re.search(r"^Requires-Dist: textual[^;]*$", text, re.M), "textual must be an extra"

    version = wheel.name.split("-")[1]
    head = _git("rev-parse", "--short=7", "HEAD")
    exact = subprocess.run(
        ["git", "describe", "--tags", "--exact-match", "--match", "v*"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if exact.returncode == 0 and not _git("status", "--porcelain", "--untracked-files=no"):
        assert version == exact.stdout.strip().lstrip("v")
    else:  # between tags, or none in this clone (CI clones without tags): the commit is in the version
        # setuptools-scm writes "+g<hash>" after a tag and "+unknown.g<hash>" without one
        assert re.search(rf"[+.]g{head}", version.replace("_", "+")), (version, head)


@pytest.mark.multiprocess
@pytest.mark.slow
def test_the_wheel_works_outside_the_checkout(wheel: Path, tmp_path: Path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    # the test venv's third-party packages, without its editable rehab-hil (its .pth is not read there)
    (site / "zz_locked_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)  # a wheel is a zip laid out for site-packages (what pip does, minus scripts)
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "REHAB_HIL_CONFIG")}
    env["HOME"] = str(tmp_path / "home")
    env["XDG_CONFIG_HOME"] = str(tmp_path / "home" / ".config")
    where = subprocess.run(
        [str(py), "-c", "import hil, drivers; print(hil.__file__); print(drivers.__file__)"],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    assert str(ROOT) not in where and str(site) in where, where
    demo = subprocess.run(
        [str(py), "-m", "hil", "demo", "--lockstep", "--duration", "2", "--json", "-"],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        timeout=240,
    )
    assert demo.returncode == 0, demo.stderr[-3000:]
    unit = subprocess.run(
        [str(py), "-m", "hil", "doctor", "--print-unit", "--config", "epos4-can0"],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert unit.returncode == 0, unit.stderr[-3000:]
    assert "[Service]" in unit.stdout and "ExecStart=" in unit.stdout
    listing = subprocess.run(
        [str(py), "-m", "hil", "config", "list"],
        cwd=empty,
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    assert "epos4-can0" in listing and "patients/winter-90kg-185cm" in listing


_BLOCK = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == {module!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, _Block())
from hil.cli import main
sys.exit(main({argv!r}))
"""

# one real command per optional package, each needing it
_COMMANDS = {
    "textual": ["dashboard", "--socket", "/nonexistent/rehab-hil.sock"],
    "matplotlib": ["paper", "--runs", "1", "--duration-s", "2", "--out", "{tmp}"],
    "pyarrow": [
        "export",
        "--to",
        "parquet",
        "--out",
        "{tmp}",
        str(ROOT / "tests" / "data" / "session-v1.rhs"),
    ],
    "mcap": ["export", "--to", "mcap", "--out", "{tmp}", str(ROOT / "tests" / "data" / "session-v1.rhs")],
    "foxglove": ["bridge", "foxglove", "--socket", "/nonexistent/rehab-hil.sock"],
}


@pytest.mark.parametrize("module", sorted(_COMMANDS))
def test_a_missing_extra_says_in_one_line_which_to_install(module: str, tmp_path: Path):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in _COMMANDS[module]]
    r = subprocess.run(
        [sys.executable, "-c", _BLOCK.format(module=module, argv=argv)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    extra = extras.EXTRAS[module][0]
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and f"rehab-hil[{extra}]" in lines[0], r.stderr[-2000:]


def test_every_optional_package_maps_to_a_declared_extra():
    declared = set(_pyproject()["optional-dependencies"])
    assert {extra for extra, _ in extras.EXTRAS.values()} <= declared
