"""hil.service.launch: the one launcher of every child, and the command lines it starts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.service import launch
from hil.service.proclife import stop_child

ROOT = Path(__file__).resolve().parent.parent


def test_the_command_lines_of_hil_run_and_hil_sim_drive() -> None:
    py = sys.executable
    assert launch.hil_run_argv("s.yaml") == [py, "-m", "hil.cli", "run", "--config", "s.yaml"]
    full = launch.hil_run_argv(
        Path("s.yaml"),
        socket="/tmp/c.sock",
        summary_json=Path("o.json"),
        duration_s=12.5,
        lockstep=True,
        data_dir="d",
        extra=["--x"],
    )
    assert full[4:] == [
        "--config", "s.yaml", "--duration", "12.5", "-o", "o.json", "--socket", "/tmp/c.sock",
        "--lockstep", "--data-dir", "d", "--x",
    ]  # fmt: skip
    assert launch.sim_drive_argv(None, interface="udp_multicast", channel="239.1.2.3") == [
        py, "-m", "hil.cli", "sim-drive", "--bus", "udp_multicast", "--channel", "239.1.2.3",
    ]  # fmt: skip
    assert launch.sim_drive_argv(
        "c.yaml", interface="virtual", channel="x", node_id=3, lockstep=True, extra=["--period-s", "0.002"]
    )[4:] == ["--bus", "virtual", "--channel", "x", "--node-id", "3", "--config", "c.yaml", "--lockstep",
              "--period-s", "0.002"]  # fmt: skip


def test_a_child_imports_this_tree_unless_told_otherwise() -> None:
    assert launch.REPO_ROOT == ROOT
    env = launch.child_env({"PYTHONPATH": "/elsewhere", "A": "1"})
    assert env["PYTHONPATH"].split(os.pathsep) == [str(ROOT), "/elsewhere"] and env["A"] == "1"
    assert launch.child_env({})["PYTHONPATH"] == str(ROOT)
    assert launch.child_env({"PYTHONPATH": "/old-tree"}, same_tree=False)["PYTHONPATH"] == "/old-tree"


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its reaper counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _wait_gone(pid: int, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


# A parent that starts a sleeping grandchild, prints its pid and the grandchild's first
# PYTHONPATH entry, then sleeps: SIGKILL ends it with no chance to clean up.
_SPAWNING_PARENT = """
import subprocess, sys
from hil.service.launch import spawn
child = spawn([sys.executable, "-c", "import os, time; print(os.environ['PYTHONPATH'].split(os.pathsep)[0], flush=True); time.sleep(120)"], stdout=subprocess.PIPE, text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
import time; time.sleep(120)
"""

# The same, with the grandchild started without a preexec_fn (as the service starts its report
# children from a thread): it asks for the parent-death signal itself.
_SELF_ASKING_PARENT = """
import os, subprocess, sys
code = "import os, sys, time; from hil.service.proclife import die_with_parent_now; ok = die_with_parent_now(int(sys.argv[1])); print(ok, flush=True); time.sleep(120)"
child = subprocess.Popen([sys.executable, "-c", code, str(os.getpid())], stdout=subprocess.PIPE, text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
import time; time.sleep(120)
"""


def _kill_parent_and_watch_the_child(code: str) -> tuple[str, bool]:
    parent = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT, env=launch.child_env()
    )
    child_pid = 0
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline().split()
        assert len(line) == 2, line
        child_pid, said = int(line[0]), line[1]
        assert _alive(child_pid)
        parent.kill()  # SIGKILL: nothing of the parent runs any more
        parent.wait(10)
        return said, _wait_gone(child_pid)
    finally:
        stop_child(parent, timeout_s=5.0)
        if parent.stdout is not None:
            parent.stdout.close()
        if child_pid and _alive(child_pid):
            os.kill(child_pid, signal.SIGKILL)


@pytest.mark.multiprocess
def test_a_spawned_child_ends_when_its_parent_is_killed_and_imports_the_parents_tree() -> None:
    first_path, gone = _kill_parent_and_watch_the_child(_SPAWNING_PARENT)
    assert first_path == str(ROOT)
    assert gone, "the spawned child outlived its SIGKILLed parent"


@pytest.mark.multiprocess
def test_a_child_that_asks_itself_ends_when_its_parent_is_killed() -> None:
    said, gone = _kill_parent_and_watch_the_child(_SELF_ASKING_PARENT)
    assert said == "True"
    assert gone, "the child outlived its SIGKILLed parent"


def test_die_with_parent_now_says_when_the_parent_is_already_another() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os; from hil.service.proclife import die_with_parent_now; "
            "print(die_with_parent_now(os.getppid()), die_with_parent_now(os.getppid() + 999983))",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=launch.child_env(),
        timeout=60,
    )
    assert r.stdout.split() == ["True", "False"], r.stderr
