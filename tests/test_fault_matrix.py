"""The fault matrix (hil/commissioning/faultmatrix.py, docs/hazards.md): every row against the simulated
drive, asserted on the arm's TRUE state (the plant's), not on what the service believed.

Criteria for every row (``faultmatrix.judge``): peak |velocity| at most the exercise's own (the
fault-free lockstep run of the same scenario) + 0.3 rad/s; no fall once the arm is at rest or its
torque removed (<= 0.05 rad, lowering <= 0.5 rad/s); peak |current| within 1.25 x the exercise's;
a measured time to a still arm after a detection. Lockstep rows run in this process, faster than
real time; real-time and process rows start ``hil run`` as a process (marked ``multiprocess`` and
``slow``, like tests/test_service_e2e.py).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.commissioning import faultmatrix as fm

# Rows that fail for a reason the product cannot mend, each with the numbers of its run
# (tools/fault_matrix.py); strict: the day one passes, its test XPASSes and fails, and the mark
# must go. encoder_fault and overcurrent pass with the exoskeleton's holding brake
# (faultmatrix.SIM_SECTION), estop_ack_bottom with the drive's quick stop inside the envelope.
PRODUCT_GAPS: dict[str, str] = {
    "sto_descending": (
        "STO (category 0) while descending at 1.3 rad/s: the power stage is off at once and the 5.2 Nm "
        "holding brake grips after its fall time: the true arm drops 0.056 rad (criterion 0.05). "
        "Category 1 (quick stop first, sto_cat1_descending) passes: wire the e-stop as category 1"
    ),
}

# Real-time and process rows judge a loop that keeps 1 kHz against a drive in another thread or
# process, on the wall clock: they run in every suite (CI too), the service at SCHED_FIFO 50 where
# the host grants it (faultmatrix.service_doc), as `hil demo` and the lab PC run it. A host stall
# before the injection says nothing about the row and runs it again (faultmatrix.REALTIME_ATTEMPTS).


def _param(row: fm.Row) -> object:
    marks = [] if row.mode == "lockstep" else [pytest.mark.multiprocess, pytest.mark.slow]
    if row.key in PRODUCT_GAPS:
        marks.append(pytest.mark.xfail(strict=True, reason=PRODUCT_GAPS[row.key]))
    return pytest.param(row, id=row.key, marks=marks)


@pytest.mark.parametrize("row", [_param(r) for r in fm.ROWS])
def test_fault_matrix_row(row: fm.Row, tmp_path: Path) -> None:
    res = fm.run_row(row, tmp_path)
    # the measures exist (a row that measured nothing cannot pass by it)
    assert res.peak_current_a is not None, res.notes
    assert res.peak_velocity_rad_s is not None and res.drop_rad is not None, res.notes
    assert res.passed, f"{row.fault}: " + "; ".join(res.failures) + f" [{res.to_dict()}]"


def test_every_row_names_a_hazard_of_the_analysis_and_every_hazard_a_row() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "hazards.md").read_text(encoding="utf-8")
    hazards = {h for r in fm.ROWS for h in r.hazards}
    for h in sorted(hazards):
        assert f"### {h} " in text, f"hazard {h} (used by a row) is not in docs/hazards.md"
    for r in fm.ROWS:
        assert f"test_fault_matrix_row[{r.key}]" in text, f"row {r.key} is not indexed in docs/hazards.md"
    for line in text.splitlines():
        if line.startswith("### H"):
            h = line.split()[1]
            assert h in hazards or "(no row)" in line, f"hazard {h} has no row and does not say why"


class _FakeRecorder:
    """A truth trace written by hand, for the judge's own tests."""

    def __init__(
        self, theta: list[float], dtheta: list[float], current: list[float], powered: list[bool]
    ) -> None:
        self.theta, self.dtheta, self.current, self.powered = theta, dtheta, current, powered
        self.enabled = powered
        self.t = [i * 0.001 for i in range(len(theta))]

    def __len__(self) -> int:
        return len(self.theta)


def _judge(theta: list[float], powered: list[bool], current: float = 1.0, detect_i: int = 10) -> fm.RowResult:
    dtheta = [0.0] + [(b - a) / 0.001 for a, b in zip(theta, theta[1:], strict=False)]
    rec = _FakeRecorder(theta, dtheta, [current] * len(theta), powered)
    tr = fm.Trace(rec, inject_i=0, detect_i=detect_i, end_i=len(theta))  # type: ignore[arg-type]
    return fm.measure(fm.ROW_BY_KEY["estop_ack_top"], fm.Reference("lockstep", 1.26, 3.6), tr, 0.001)


def test_the_judge_fails_a_fall_after_torque_removal_and_passes_a_held_arm() -> None:
    held = _judge([0.5] * 2000, [True] * 2000)
    assert held.passed and held.safe_s == pytest.approx(0.01) and held.drop_rad == 0.0, held.failures
    # held for 1 s, then the power goes off and the arm falls 0.3 rad at 1 rad/s
    fall = [0.5] * 1000 + [0.5 - 0.001 * k for k in range(300)] + [0.2] * 700
    res = _judge(fall, [True] * 1000 + [False] * 1000)
    assert not res.passed
    assert res.drop_rad == pytest.approx(0.3, abs=1e-6) and res.lowering_speed_rad_s == pytest.approx(1.0)
    assert "torque removed (power stage off) 1.000 s after the injection" in res.notes
    # a controlled lowering at 0.4 rad/s is allowed
    low = [0.5] * 1000 + [0.5 - 0.0004 * k for k in range(1000)] + [0.1] * 500
    res = _judge(low, [True] * 2500)
    assert res.drop_rad == 0.0 and res.descent_rad == pytest.approx(0.4, abs=1e-6)
    assert res.lowering_speed_rad_s == pytest.approx(0.4)
    assert res.passed, res.failures
    # ... at 0.6 rad/s it is a fall
    low = [0.5] * 1000 + [0.5 - 0.0006 * k for k in range(500)] + [0.2] * 500
    res = _judge(low, [True] * 2000)
    assert not res.passed and res.failures[0].startswith("the arm fell 0.300 rad at up to 0.600 rad/s")


def test_the_judge_fails_no_reaction_overspeed_and_overcurrent() -> None:
    res = _judge([0.5] * 2000, [True] * 2000, detect_i=None)  # type: ignore[arg-type]
    assert not res.passed and res.safe_s is None and "no safe state" in res.failures[0]
    fast = [0.002 * k for k in range(600)] + [1.2] * 1000
    res = _judge(fast, [True] * 1600, current=5.0)
    assert not res.passed and res.peak_velocity_rad_s == pytest.approx(2.0)
    assert any("velocity" in f for f in res.failures) and any("current" in f for f in res.failures)
