"""The suite's own leak check (tests/conftest.py ``_no_leaks``) fails a test that leaves a
python-can bus open or a non-daemon thread running, and passes one that cleans up."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

PROBES = """
import threading
import can

_keep = []

def test_leaks_a_bus():
    _keep.append(can.Bus(interface="virtual", channel="leak-probe"))

def test_leaks_a_thread():
    ev = threading.Event()
    _keep.append(ev)
    threading.Thread(target=ev.wait, args=(2.5,), name="leak-probe", daemon=False).start()

def test_closes_its_bus():
    with can.Bus(interface="virtual", channel="leak-probe-2"):
        pass

def test_leaves_an_unreachable_cycle_to_the_collector():
    bus = can.Bus(interface="virtual", channel="leak-probe-3")
    bus.cycle = bus
    bus.shutdown()
"""


def test_the_leak_check_fails_leaks_and_passes_clean_tests(pytester: pytest.Pytester) -> None:
    shutil.copy(Path(__file__).with_name("conftest.py"), pytester.path / "conftest.py")
    pytester.makepyfile(test_probes=PROBES)
    res = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-q")
    res.assert_outcomes(passed=4, errors=2)
    out = res.stdout.str()
    assert "python-can bus(es) not shut down" in out and "non-daemon thread(s) still running" in out
