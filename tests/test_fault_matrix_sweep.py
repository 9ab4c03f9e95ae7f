"""The fault matrix's patients and exercises (hil/commissioning/faultmatrix.py ``Scenario``): CI's
subset of the sweep, judged by the same criteria as every row.

The whole sweep (three Winter patients x three exercises, the real-time rows N = 20 times) runs
outside CI: ``tools/safety_evidence.py --run DIR`` (docs/safety-evidence.md). Here one lockstep
row in three combinations, each patient and each exercise once, on the lab profile (no brake,
gear 26), and a power-off caught by the demo profile's brake for the heaviest patient at the
fastest exercise: about 40 s on a quiet machine.
"""

from __future__ import annotations

import pytest

from hil.commissioning import faultmatrix as fm

# each patient once and each exercise once (a Latin square's diagonal)
SUBSET = (
    fm.Scenario("lab", "winter-55", "wide_slow"),
    fm.Scenario("lab", "winter-70", "high_fast"),
    fm.Scenario("lab", "winter-90", "standard"),
)


@pytest.mark.parametrize("scn", SUBSET, ids=[s.key for s in SUBSET])
def test_a_latched_fault_at_the_worst_tick_in_each_patient_and_exercise(scn: fm.Scenario) -> None:
    res = fm.run_row("fault_ack", injection="worst", scenario=scn)
    assert res.scenario == scn.key and res.injection == "worst:command"
    assert res.passed, "; ".join(res.failures) + f" [{res.to_dict()}]"
    # the scenario was the one run: the fault-free exercise covered its own range, and the worst
    # tick was at its own peak current
    ref = fm.reference("lockstep", scenario=scn)
    lo, hi = scn.range_rad
    assert ref.swing_theta_min_rad == pytest.approx(lo, abs=0.05)
    assert ref.swing_theta_max_rad == pytest.approx(hi, abs=0.05)
    assert abs(res.injected_at["current_a"]) >= fm.WORST_TICK_FRACTION * ref.swing_peak_current_a - 1e-3


def test_the_patients_weigh_what_their_files_say() -> None:
    """The same exercise needs more current for a heavier patient (the references above, cached)."""
    need = {
        s.patient: fm.reference("lockstep", scenario=fm.Scenario("lab", s.patient, "standard"))
        for s in SUBSET[2:]
    }
    light = fm.reference("lockstep", scenario=fm.Scenario("lab", "winter-55", "standard"))
    assert need["winter-90"].swing_peak_current_a > light.swing_peak_current_a * 1.2


def test_a_power_off_with_the_brake_for_the_heaviest_patient_at_the_fastest_exercise() -> None:
    scn = fm.Scenario("demo", "winter-90", "high_fast")
    res = fm.run_row("encoder_fault", injection="worst", scenario=scn)
    assert res.injection == "worst:gravity"
    assert abs(res.injected_at["theta_rad"] - 0.4) <= fm.WORST_TICK_ANGLE_RAD + 0.01  # its lowest angle
    assert res.passed, "; ".join(res.failures) + f" [{res.to_dict()}]"
