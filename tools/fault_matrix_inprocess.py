#!/usr/bin/env python3
"""Run real-time and process rows of the fault matrix with the service IN THIS PROCESS, on its
real-time loop, against the simulated drive's own physics thread: for a host too loaded for a
service process to keep 1 kHz (tools/fault_matrix.py then reports "did not run").

    python tools/fault_matrix_inprocess.py --only drive_silent,rpdo_drop@descending [--markdown]

The process faults are emulated in process: SIGKILL of the service (``kill_service``): its loop
never runs again (the drive's heartbeat reaction takes over, as with a killed process); SIGSTOP /
SIGCONT (``stop_service``): its loop sleeps 0.5 s once; the drive's controller killed
(``kill_drive``): :meth:`drivers.sim.drive.SimDrive.kill_controller`, as in the process rows.
With a frozen service the harness (in the same thread) is frozen too: a detection it makes
(the drive leaving OPERATION ENABLED) comes at the thaw, so the time to a still arm of
``service_stalled`` is not measured here; the arm's motion (descent, drop, velocity) is. The
truth is the simulated plant's (faultmatrix.TruthRecorder), judged by faultmatrix.measure.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil.commissioning import faultmatrix as fm

DEAD_STEPS = 2500
"""A killed service's loop: this many 1 ms sleeps before the run ends (the truth goes on)."""
STALL_S = 0.5


class _Emulated(fm._InProcess):
    """faultmatrix._InProcess with the process faults emulated (see the module docstring)."""

    def __init__(self, row: fm.Row, tmp: Path) -> None:
        super().__init__(row, "realtime", tmp)
        self._freeze = False
        self._dead: int | None = None
        inner = self.svc.step

        def step() -> None:
            if self._dead is not None:
                time.sleep(0.001)
                self._dead += 1
                if self._dead >= DEAD_STEPS:
                    self.svc._done = True
                return
            if self._freeze:
                self._freeze = False
                time.sleep(STALL_S)
            inner()

        self.svc.step = step  # type: ignore[method-assign]

    def act(self, name: str, arg: Any) -> None:
        if name == "stop_service":
            self._freeze = True
        elif name == "cont_service":
            pass  # the stall ends by itself after STALL_S
        elif name == "kill_drive":
            self.sim.kill_controller()
        elif name == "kill_service":
            self._dead = 0
        else:
            super().act(name, arg)


def run(key: str, attempts: int = 5) -> fm.RowResult:
    row = fm.ROW_BY_KEY[key]
    ref = fm.reference("lockstep").for_row(row)
    for attempt in range(1, attempts + 1):
        try:
            em = _Emulated(row, Path(tempfile.mkdtemp(prefix=f"fm-inproc-{key}-")))
            tr, final = em.run()
            break
        except fm.NoExercise as err:
            if attempt == attempts:
                raise
            print(f"{key}: {err}; again", file=sys.stderr)
    res = fm.measure(row, ref, tr, 0.001)
    res.final_state = final
    res.notes += "; service in process (emulated process faults, tools/fault_matrix_inprocess.py)"
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", required=True, help="comma-separated row keys")
    ap.add_argument("--markdown", action="store_true", help="the Markdown table of tools/fault_matrix.py")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.CRITICAL)
    keys = [k.strip() for k in args.only.split(",") if k.strip()]
    unknown = [k for k in keys if k not in fm.ROW_BY_KEY]
    if unknown:
        print(f"fault_matrix_inprocess: unknown row(s) {unknown}", file=sys.stderr)
        return 2
    results = []
    for k in keys:
        res = run(k)
        print(
            f"{k}: {'PASS' if res.passed else 'FAIL'} uncommanded descent {res.uncommanded_descent_rad:.4f} rad"
            + ("" if res.passed else ": " + "; ".join(res.failures)),
            file=sys.stderr,
        )
        results.append(res)
    if args.markdown:
        print(fm.markdown(results))
    else:
        import json

        print(json.dumps([r.to_dict() for r in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
