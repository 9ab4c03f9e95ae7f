"""tools/soak.py runs end to end and reports what it promises (a short run; the figures
themselves are for the report, never asserted: the machine is shared and stalls)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.multiprocess
@pytest.mark.slow
def test_soak_short_run_reports_no_crash_and_estop_latency(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "soak.py"),
            "--seconds",
            "8",
            "--baseline-s",
            "0",
            "--clients",
            "3",
            "--estop-every-s",
            "1.5",
            "--switch-interval",
            "0.0005",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=str(ROOT),
    )
    data = json.loads(out.read_text())
    assert r.returncode == 0 and data["crashes"] == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert data["estop_latency_ms"]["n"] >= 2 and data["estop_latency_ms"]["p50"] > 0
    assert data["sent"]["valid"] > 0 and data["sent"]["invalid"] > 0 and data["sent"]["frames"] > 0
    assert data["sent"]["datagrams"] > 0 and data["bus"]["rx_errors"] > 0  # counted, survived
    assert data["loop"]["ticks"] > 1000 and data["control"]["internal_errors"] == 0
    # the service's loop ran with the interval asked for (read back in the service's process)
    assert data["switch_interval_s"] == 0.0005 and data["loop"]["gil_switch_interval_s"] == 0.0005
