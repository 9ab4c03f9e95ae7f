"""tools/uml-vcan.sh: a command runs with vcan0 up and its exit code comes back (0 and non-zero),
and a hung command is killed by the timeout. Boots user-mode-linux where the kernel has no
AF_CAN (runs natively where it has), so it is marked slow; the candump check is ``socketcan``."""

from __future__ import annotations

import re
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "tools" / "uml-vcan.sh"
PROBE = (
    "import socket, sys; s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW); "
    "s.bind(('vcan0',)); s.send(bytes(16)); print('AF_CAN ok'); sys.exit(int(sys.argv[1]))"
)

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def uml_works() -> None:
    out = _run("--timeout", "60", "--", sys.executable, "-c", PROBE, "0")
    if out.returncode == 125 and "XSAVE" in out.stderr:
        pytest.fail(
            "the UML kernel cannot run on this CPU: run tools/uml-vcan.sh --install-kernel\n" + out.stderr
        )
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("code", [0, 3])
def test_exit_code_of_the_command_comes_back(uml_works, code):
    out = _run("--timeout", "60", "--", sys.executable, "-c", PROBE, str(code))
    assert out.returncode == code, out.stdout + out.stderr
    assert "AF_CAN ok" in out.stdout


def test_environment_and_cwd_are_passed(uml_works):
    out = _run("--env", "REHAB_X=hello world", "--", "sh", "-c", 'echo "[$REHAB_X] $(pwd)"; test -d "$HOME"')
    assert out.returncode == 0, out.stderr
    assert f"[hello world] {ROOT}" in out.stdout


def test_hung_command_is_killed_by_the_timeout(uml_works):
    out = _run("--timeout", "3", "--", "sleep", "60", timeout=60)
    assert out.returncode == 124


def test_usage_errors():
    assert _run().returncode == 2
    assert _run("--bogus", "--", "true").returncode == 2


@pytest.mark.socketcan
def test_candump_shows_sync_rpdo_tpdo_at_the_period(require_socketcan, sim_factory):
    """Over vcan0 (inside UML in CI): the driver and the sim drive in another process; candump -t a."""
    if shutil.which("candump") is None:
        pytest.skip("candump (can-utils) is not installed")
    from drivers.base import BusConfig
    from drivers.cia402.config import Cia402Config
    from drivers.cia402.driver import Cia402Drive

    period_s = 0.004
    sim_factory("socketcan", require_socketcan, config=ROOT / "tests" / "data" / "sim_inertia.yaml")
    dump = subprocess.Popen(
        ["stdbuf", "-oL", "candump", "-t", "a", require_socketcan], stdout=subprocess.PIPE, text=True
    )
    # This test is about the frames' period, not the watchdogs: inside UML a round trip costs
    # ~160 us per frame and wake-ups are coarse, so the 5 ms TPDO watchdog and the drive's 0.1 s
    # consumer heartbeat (a miss sends the drive to pre-operational: no more TPDOs) would trip
    # now and then. The heartbeat reaction has its own test in test_drive_contract.py.
    drv = Cia402Drive(
        BusConfig("socketcan", require_socketcan),
        Cia402Config(tpdo_timeout_s=0.1, drive_heartbeat_timeout_s=1.0),
        period_s=period_s,
        lockstep=False,
    )
    try:
        drv.open()
        drv.request_enable()

        next_t = time.monotonic()
        for _ in range(500):  # real time: SYNC on the master's clock, absolute deadlines
            next_t += period_s
            drv.poll(0.0)
            drv.write(0.0, 0.0)
            drv.send_sync()
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        drv.shutdown()
        time.sleep(0.2)
        dump.send_signal(signal.SIGINT)
        text, _ = dump.communicate(timeout=10)
    stamps: dict[int, list[float]] = {}
    for line in text.splitlines():
        m = re.match(r"\s*\(([\d.]+)\)\s+\S+\s+([0-9A-F]{3})\s+\[(\d)\]", line)
        if m:
            stamps.setdefault(int(m.group(2), 16), []).append(float(m.group(1)))
    for cob in (0x080, 0x201, 0x181, 0x281):
        assert len(stamps.get(cob, [])) > 100, f"0x{cob:03X}: {len(stamps.get(cob, []))} frames"
    gaps = [b - a for a, b in zip(stamps[0x080], stamps[0x080][1:], strict=False)]
    assert statistics.median(gaps) == pytest.approx(period_s, rel=0.25)
    for cob in (0x181, 0x281):
        g = [b - a for a, b in zip(stamps[cob], stamps[cob][1:], strict=False)]
        assert statistics.median(g) == pytest.approx(period_s, rel=0.25)
