"""The fault matrix (hil/commissioning/faultmatrix.py, docs/hazards.md): every row against the simulated
drive, asserted on the arm's TRUE state (the plant's), not on what the service believed.

Criteria (``faultmatrix.judge``, docs/hazards.md "Criteria and their rationale"; a row's first
hazard selects them, ``faultmatrix.NOT_APPLICABLE``),
absolute: the true peak |velocity| under the ceiling; the unplanned displacement after the
detection; the descent nothing commanded, at any speed; the torque on the patient the planned
motion does not explain; the time to a still arm per hazard. Each has a test below on a hand-made
trace just beyond it (and one just inside). Lockstep rows run in this process, faster than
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
        "holding brake grips after its fall time: the true arm drops 0.056 rad with nothing commanding it (uncommanded descent, limit 0.03 rad). "
        "Category 1 (quick stop first, sto_cat1_descending) passes: wire the e-stop as category 1. "
        "The brake's bound (faultmatrix.brake_stop_bound_rad) from 1.13 rad/s at 0.5 rad: 0.057 rad; "
        "0.03 rad needs an 11.5 Nm brake"
    ),
}

# The power-loss rows on the way down (faultmatrix.DESCENT_ROWS, docs/hazards.md "Rows on the way
# down"). Every fault that switches the power stage off at once (encoder, overcurrent, STO
# category 0) while the arm moves down is caught by the brake only after its 10 ms fall time: the
# drop is the brake's physics (faultmatrix.brake_stop_bound_rad: 0.057 rad from 1.13 rad/s at
# 0.5 rad for the paper's patient on 5.2 Nm), not software's. The 90 kg patient's rows run on the
# 6.84 Nm brake a rig for them fits (faultmatrix.RIG_BRAKE_FACTOR: the start-up test refuses 5.2 Nm).
_POWER_OFF_DOWN = {
    "": "0.056 rad (limit 0.03 rad)",
    ":90kg": "0.060 rad (limit 0.03 rad)",
}
_POWER_OFF_LOWERING = {
    "": "0.047 rad (limit 0.03 rad)",
    ":90kg": "0.050 rad (limit 0.03 rad)",
}
for _stem, _what in (
    ("encoder_fault", "encoder fault (power off at once)"),
    ("overcurrent", "overcurrent (power off at once)"),
    ("sto", "STO category 0"),
    ("drive_killed", "the drive's controller dead (power stage off)"),
):
    for _pat in ("", ":90kg"):
        for _phase, _nums, _speed in (
            ("descending", _POWER_OFF_DOWN, "descending at 1.1-1.3 rad/s"),
            ("lowering", _POWER_OFF_LOWERING, "lowering at 0.6-0.94 rad/s"),
        ):
            _key = f"{_stem}@{_phase}{_pat}"
            if _key in fm.ROW_BY_KEY:
                PRODUCT_GAPS[_key] = (
                    f"{_what} {_speed}: the brake (5.2 Nm; 6.84 Nm on a rig for 90 kg) grips after 10 ms; the true arm "
                    f"drops {_nums[_pat]}: the brake's bound (faultmatrix.brake_stop_bound_rad), wire the "
                    "e-stop as category 1 (sto_cat1@...) and fit a brake of >= 11.5 Nm (paper) / 16.2 Nm (90 kg)"
                )

CI_DESCENT_ROWS: frozenset[str] = frozenset(
    {
        "encoder_fault@descending:90kg",  # the worst power-off case (strict xfail: its numbers)
        "sto_cat1@descending:90kg",  # the e-stop as wired: the heaviest patient, on the way down
        "sto_cat1@lowering",
    }
)
"""The descent rows CI runs (about +25 s, lockstep); every other one runs from
``tools/fault_matrix.py --only KEY`` (docs/hazards.md lists them and their numbers)."""

# Real-time and process rows judge a loop that keeps 1 kHz against a drive in another thread or
# process, on the wall clock: they run in every suite (CI too), the service at SCHED_FIFO 50 where
# the host grants it (faultmatrix.service_doc), as `hil demo` and the lab PC run it. A host stall
# before the injection says nothing about the row and runs it again (faultmatrix.REALTIME_ATTEMPTS).


def _param(row: fm.Row) -> object:
    marks = [] if row.mode == "lockstep" else [pytest.mark.multiprocess, pytest.mark.slow]
    if row.key in PRODUCT_GAPS:
        marks.append(pytest.mark.xfail(strict=True, reason=PRODUCT_GAPS[row.key]))
    if row in fm.DESCENT_ROWS and row.key not in CI_DESCENT_ROWS:
        marks.append(pytest.mark.skip(reason=f"the full matrix only: tools/fault_matrix.py --only {row.key}"))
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

    j_h_kgm2 = 0.0325
    g_h_nm = 2.6736

    def __init__(
        self,
        theta: list[float],
        powered: list[bool],
        tau_extra: list[float] | None = None,
        homing: list[bool] | None = None,
    ) -> None:
        import math

        self.theta, self.powered = theta, powered
        if homing is not None:
            self.homing = homing
        self.dtheta = [0.0] + [(b - a) / 0.001 for a, b in zip(theta, theta[1:], strict=False)]
        self.current = [1.0] * len(theta)
        self.enabled = powered
        self.t = [i * 0.001 for i in range(len(theta))]
        extra = tau_extra or [0.0] * len(theta)
        self.tau_h = [self.g_h_nm * math.cos(th) + e for th, e in zip(theta, extra, strict=True)]

    def __len__(self) -> int:
        return len(self.theta)


def _judge(
    theta: list[float],
    powered: list[bool] | None = None,
    *,
    detect_i: int | None = 10,
    stop_i: int | None = None,
    tau_extra: list[float] | None = None,
    row: str = "estop_ack_top",
    homing: list[bool] | None = None,
    homing_speed_rad_s: float = 0.0,
    onset_i: int | None = None,
) -> fm.RowResult:
    rec = _FakeRecorder(theta, powered or [True] * len(theta), tau_extra, homing)
    tr = fm.Trace(rec, inject_i=0, detect_i=detect_i, end_i=len(theta), stop_i=stop_i)  # type: ignore[arg-type]
    tr.homing_speed_rad_s, tr.onset_i = homing_speed_rad_s, onset_i
    return fm.measure(fm.ROW_BY_KEY[row], fm.Reference("lockstep", 1.26, 3.6), tr, 0.001)


def _ramp(start: float, rate_rad_s: float, n: int) -> list[float]:
    return [start + rate_rad_s * 0.001 * k for k in range(1, n + 1)]


def _fails(res: fm.RowResult, word: str) -> bool:
    return not res.passed and any(word in f for f in res.failures)


def test_a_held_arm_passes_every_criterion() -> None:
    held = _judge([0.5] * 2000)
    assert held.passed, held.failures
    assert held.safe_s == pytest.approx(0.01) and held.uncommanded_descent_rad == 0.0
    assert set(held.margins) == {"velocity", "displacement", "descent", "torque", "safe_time"}
    assert held.margins["velocity"] == pytest.approx(fm.VELOCITY_CEILING_RAD_S)


@pytest.mark.parametrize("over", [0.01, -0.01])
def test_velocity_ceiling(over: float) -> None:
    v = fm.VELOCITY_CEILING_RAD_S + over
    # a 0.05 s swing at v (during the detection), then still; detection at its end
    theta = [0.0] * 10 + _ramp(0.0, v, 50)
    theta += [theta[-1]] * 1000
    res = _judge(theta, detect_i=60)
    assert res.peak_velocity_rad_s == pytest.approx(v, rel=1e-6)
    assert _fails(res, "ceiling") is (over > 0), res.failures


@pytest.mark.parametrize("over", [0.005, -0.005])
def test_unplanned_displacement(over: float) -> None:
    d = fm.MAX_UNPLANNED_DISPLACEMENT_RAD + over
    n = int(round(d / (1.0 * 0.001)))  # moving on at 1 rad/s after the detection, then still
    theta = [0.5] * 10 + _ramp(0.5, 1.0, n)
    theta += [theta[-1]] * 1000
    res = _judge(theta, detect_i=10)
    assert res.unplanned_displacement_rad == pytest.approx(d, abs=1.5e-3)
    assert _fails(res, "moved") is (over > 0), res.failures


@pytest.mark.parametrize("over", [0.003, -0.003])
@pytest.mark.parametrize("speed", [0.05, 2.0])  # a slow sag and a fast jolt alike
def test_uncommanded_descent_at_any_speed(over: float, speed: float) -> None:
    d = fm.MAX_UNCOMMANDED_DESCENT_RAD + over
    n = int(round(d / (speed * 0.001)))
    theta = [0.5] * 700 + _ramp(0.5, -speed, n)
    theta += [theta[-1]] * 700
    res = _judge(theta)
    assert res.uncommanded_descent_rad == pytest.approx(d, abs=2.1e-3)
    assert _fails(res, "nothing commanding") is (over > 0), res.failures


def test_a_commanded_lowering_is_no_descent_but_a_fall_after_torque_removal_is() -> None:
    lowering = [0.5] * 1000 + _ramp(0.5, -0.9, 800)
    lowering += [lowering[-1]] * 500
    res = _judge(lowering, stop_i=1000)
    assert res.passed and res.uncommanded_descent_rad == 0.0, res.failures
    # the power goes off and the arm falls: uncommanded, even after the stop request
    fall = [0.5] * 1000 + _ramp(0.5, -1.0, 300)
    fall += [fall[-1]] * 700
    res = _judge(fall, [True] * 1000 + [False] * 1000, stop_i=900)
    assert res.drop_rad == pytest.approx(0.3, abs=2e-3) and _fails(res, "nothing commanding")
    assert "torque removed (power stage off) 1.000 s after the injection" in res.notes


@pytest.mark.parametrize("over", [0.05, -0.05])
def test_unexplained_torque_on_the_patient(over: float) -> None:
    explained = _FakeRecorder.j_h_kgm2 * 0.4 * (2 * 3.141592653589793 / 2.0) ** 2
    extra = fm.MAX_UNEXPLAINED_TORQUE_NM + explained + over
    tau = [0.0] * 2000
    for i in range(600, 620):  # a 20 ms jolt of torque on a held arm
        tau[i] = -extra
    res = _judge([0.5] * 2000, tau_extra=tau)
    assert res.unexplained_torque_nm == pytest.approx(fm.MAX_UNEXPLAINED_TORQUE_NM + over, abs=1e-9)
    assert _fails(res, "does not explain") is (over > 0), res.failures


@pytest.mark.parametrize("over", [0.01, -0.01])
def test_time_to_a_safe_state_per_hazard(over: float) -> None:
    limit = fm.safe_time_limit_s(fm.ROW_BY_KEY["estop_ack_top"].hazards)
    assert limit == fm.SAFE_TIME_S["H1"]
    n = int(round((limit + over) / 0.001))
    # swinging slowly (+-5 mrad at 0.01 s period: 3 rad/s peak would fail velocity: keep it slow)
    theta = [0.5 + (0.00003 if (k // 2) % 2 else 0.0) for k in range(n)]
    theta += [0.5] * 1000
    res = _judge(theta, detect_i=1)
    assert res.safe_s == pytest.approx(limit + over, abs=0.003)
    assert _fails(res, "still only") is (over > 0), res.failures


def test_a_compliant_yield_is_judged_on_the_torque_on_the_patient_not_on_stillness() -> None:
    """H14 (spasm_flexor): the patient's torque moves the yielding arm 0.3 rad and keeps it moving
    for 2 s; displacement and time to a still arm do not apply, the torque and velocity do."""
    row = "spasm_flexor"
    assert set(fm.not_applicable(fm.ROW_BY_KEY[row].hazards)) == {"displacement", "safe_time"}
    moved = [0.5] * 10 + [0.5 + 0.3 * k / 2000 for k in range(1, 2001)]
    moved += [moved[-1]] * 10
    res = _judge(moved, detect_i=10, row=row)
    assert res.passed, res.failures
    assert res.unplanned_displacement_rad == pytest.approx(0.3, abs=1e-3) and res.safe_s is None
    assert set(res.margins) == {"velocity", "descent", "torque"}
    # the same motion under an e-stop's hazards fails both
    assert _fails(_judge(moved, detect_i=10), "moved") and _fails(_judge(moved, detect_i=10), "no safe state")
    # no yield at all fails
    assert _fails(_judge(moved, detect_i=None, row=row), "no reaction detected")


@pytest.mark.parametrize("over", [0.05, -0.05])
def test_the_torque_on_a_yielding_patient_is_held_to_the_interaction_margin(over: float) -> None:
    explained = _FakeRecorder.j_h_kgm2 * 0.4 * (2 * 3.141592653589793 / 2.0) ** 2
    limit = fm.TORQUE_LIMIT_NM["H14"]
    assert limit > fm.MAX_UNEXPLAINED_TORQUE_NM
    tau = [0.0] * 2000
    for i in range(600, 620):
        tau[i] = -(limit + explained + over)
    res = _judge([0.5] * 2000, tau_extra=tau, row="spasm_flexor")
    assert res.unexplained_torque_nm == pytest.approx(limit + over, abs=1e-9)
    assert _fails(res, "does not explain") is (over > 0), res.failures


def test_the_drive_s_homing_is_commanded_motion_but_a_fall_in_homing_mode_is_not() -> None:
    """drive_reboot_mid_swing: power off (the brake holds), then the re-initialisation homes the
    arm down at the homing speed: no drop, no uncommanded descent. Faster than
    HOMING_SPEED_FACTOR x the homing speed it is a fall, homing mode or not; without the homing
    flag the same descent is one too."""
    speed = 0.1
    off = [0.5] * 300
    down = _ramp(0.5, -1.5 * speed, 2000)  # the simulated drive's homing runs at 1.5 x its setting
    theta = [0.5] * 100 + off + down + [down[-1]] * 400
    powered = [True] * 100 + [False] * 300 + [True] * 2400
    homing = [False] * 400 + [True] * 2000 + [False] * 400
    res = _judge(theta, powered, detect_i=100, homing=homing, homing_speed_rad_s=speed)
    assert res.passed and res.drop_rad == 0.0 and res.uncommanded_descent_rad == 0.0, res.failures
    assert "homing (commanded) moved the arm +0.300 rad down" in res.notes
    fast = _ramp(0.5, -2.5 * speed, 1200)
    theta = [0.5] * 400 + fast + [fast[-1]] * 1200
    res = _judge(theta, powered, detect_i=100, homing=homing, homing_speed_rad_s=speed)
    assert _fails(res, "nothing commanding") and res.uncommanded_descent_rad == pytest.approx(0.3, abs=2e-3)
    res = _judge([0.5] * 400 + down + [down[-1]] * 400, powered, detect_i=100, homing_speed_rad_s=speed)
    assert _fails(res, "nothing commanding")


@pytest.mark.parametrize("over", [0.01, -0.01])
def test_the_time_to_a_still_arm_runs_from_the_hazard_s_onset(over: float) -> None:
    """host_pushes_past_rom: a slow push for 1.4 s, then the limit: the time is from there."""
    limit = fm.safe_time_limit_s(fm.ROW_BY_KEY["host_pushes_past_rom"].hazards)
    assert limit == fm.SAFE_TIME_S["H1"]
    onset = 1400
    n = onset + int(round((limit + over) / 0.001))
    theta = [0.5 + (0.00003 if (k // 2) % 2 else 0.0) for k in range(n)] + [0.5] * 1000
    res = _judge(theta, detect_i=onset, row="host_pushes_past_rom", onset_i=onset)
    assert res.safe_s == pytest.approx(limit + over, abs=0.003)
    assert _fails(res, "still only") is (over > 0), res.failures
    assert _fails(_judge(theta, detect_i=onset, row="host_pushes_past_rom"), "still only")


def test_a_row_is_held_to_its_first_hazard_s_time() -> None:
    # the category 1 e-stop (H6: quick stop, STO 0.3 s later, the brake) and its fall (H2)
    assert fm.safe_time_limit_s(("H6", "H2")) == fm.SAFE_TIME_S["H6"]
    # a first hazard without its own time: the shortest of the others'
    assert fm.safe_time_limit_s(("H15", "H5", "H1")) == fm.SAFE_TIME_S["H1"]
    assert fm.safe_time_limit_s(("H16", "H4")) == fm.SAFE_TIME_S["H16"]


def test_no_reaction_fails_and_the_current_is_reported_not_judged() -> None:
    res = _judge([0.5] * 2000, detect_i=None)
    assert not res.passed and res.safe_s is None and "no safe state" in res.failures[0]
    res = _judge([0.5] * 2000)
    res.peak_current_a = 50.0
    assert fm.judge(res).passed  # the drive's own limit sits at the service's clamp: not a criterion


def test_statistics_keep_each_criterion_s_worst_run_and_its_margin() -> None:
    good = _judge([0.5] * 2000)
    good.injection = "worst"
    sag = [0.5] * 700 + _ramp(0.5, -0.05, 500)  # 25 mrad of slow sag: inside, but the worst
    sag += [sag[-1]] * 700
    bad = _judge(sag)
    bad.injection = "random"
    st = fm.statistics_of(fm.ROW_BY_KEY["estop_ack_top"], [good, bad], 2)
    assert st["runs"] == 2 and st["passed"] == 2
    d = st["criteria"]["descent"]
    assert d["worst"] == pytest.approx(0.025, abs=1e-3) and d["injection"] == "random"
    assert d["margin"] == pytest.approx(fm.MAX_UNCOMMANDED_DESCENT_RAD - d["worst"])
    table = fm.markdown_statistics([st])
    assert (
        "| estop_ack_top | demo | paper | standard | – | 2/2 |" in table and f"({d['margin']:+.3f})" in table
    )
    # a run without a safe state is the worst case of that criterion
    none = _judge([0.5] * 2000, detect_i=None)
    st = fm.statistics_of(fm.ROW_BY_KEY["estop_ack_top"], [good, none], 2)
    assert st["passed"] == 1 and st["criteria"]["safe_time"]["worst"] is None


def test_the_worst_tick_is_the_largest_current_and_a_random_one_is_seeded() -> None:
    row = fm.ROW_BY_KEY["fault_ack"]
    assert fm.worst_tick_kind(row) == "command"
    ref = fm.Reference("lockstep", 1.26, 3.0)
    worst = fm.Injection("worst", row, ref)

    class Rec:
        current = [2.0, 2.8, 2.92]

    assert not worst.ready(10.0, type("R", (), {"current": [2.8]})())
    assert worst.ready(0.0, Rec())
    a, b = fm.Injection("random", row, ref, seed=3), fm.Injection("random", row, ref, seed=3)
    assert a.t0_s == b.t0_s and row.after_s <= a.t0_s <= row.after_s + fm.EXERCISE["period_s"]
    assert fm.Injection("random", row, ref, seed=4).t0_s != a.t0_s
    assert not a.ready(a.t0_s - 0.001, Rec()) and a.ready(a.t0_s, Rec())
    # a random moment spans the scenario's own period
    slow = fm.Scenario(exercise="wide_slow")
    delays = [fm.Injection("random", row, ref, seed=k, scenario=slow).delay_s for k in range(40)]
    assert max(delays) > fm.EXERCISE["period_s"] and max(delays) <= fm.EXERCISES["wide_slow"]["period_s"]


def _rec(theta: float, dtheta: float, current: float) -> object:
    return type("R", (), {"theta": [theta], "dtheta": [dtheta], "current": [current]})()


def test_each_real_time_row_has_a_worst_tick_and_each_kind_its_reason() -> None:
    # the mid-swing rows; the rows on the way down (DESCENT_ROWS) are injected at their phase
    realtime = [r.key for r in fm.ROWS if r.mode == "realtime" and r.trigger == "mid_swing"]
    assert realtime and all(k in fm.WORST_TICK for k in realtime), set(realtime) - set(fm.WORST_TICK)
    assert all(k in fm.ROW_BY_KEY and fm.ROW_BY_KEY[k].trigger == "mid_swing" for k in fm.WORST_TICK)
    assert set(fm.WORST_TICK.values()) <= set(fm.WORST_TICK_WHY)


def test_the_worst_tick_of_a_blind_service_is_the_peak_descending_speed() -> None:
    row = fm.ROW_BY_KEY["tpdo_drop_all"]
    ref = fm.Reference("lockstep", 1.26, 3.0, swing_peak_current_a=3.0, swing_peak_down_speed_rad_s=1.25)
    w = fm.Injection("worst", row, ref)
    assert w.tick == "speed"
    assert w.ready(0.0, _rec(0.3, -1.22, 0.5))  # descending at 98 % of the peak
    assert not w.ready(0.0, _rec(0.3, 1.25, 3.0))  # rising at the peak, the command at its clamp
    assert not w.ready(0.0, _rec(0.3, -1.0, 3.0))
    # the row's own trigger (rising mid-swing) is not it
    assert fm.Injection("row", row, ref).tick == "row"


def test_the_worst_tick_of_a_power_loss_is_the_largest_gravity_torque() -> None:
    row = fm.ROW_BY_KEY["encoder_fault"]
    ref = fm.Reference(
        "lockstep", 1.26, 3.0, swing_peak_current_a=3.0, swing_theta_min_rad=-0.1, swing_theta_max_rad=0.7
    )
    w = fm.Injection("worst", row, ref)
    assert w.tick == "gravity" and w.gravity_angle_rad == 0.0  # the horizontal is in the range
    assert w.ready(0.0, _rec(0.005, -1.0, 1.0)) and not w.ready(0.0, _rec(0.005, 1.0, 3.0))
    assert not w.ready(0.0, _rec(0.3, -1.25, 3.0))
    high = fm.Reference("lockstep", 1.5, 3.0, swing_theta_min_rad=0.4, swing_theta_max_rad=1.0)
    assert fm.Injection("worst", row, high).gravity_angle_rad == 0.4  # its lowest angle


def test_run_statistics_injects_at_the_worst_tick_then_at_random_ones() -> None:
    """``tools/fault_matrix.py --runs N`` on one lockstep row, N = 2 (about 20 s)."""
    (st,) = fm.run_statistics(["fault_ack"], 2, seed=5)
    assert [r["injection"] for r in st["per_run"]] == ["worst:command", "random"]
    assert st["ran"] == 2 and st["passed"] == 2, st["failures"]
    assert set(st["criteria"]) == {"velocity", "displacement", "descent", "torque", "safe_time"}
    for c in st["criteria"].values():
        assert c["margin"] is not None and c["margin"] >= 0 and c["worst"] <= c["limit"]
    # the two runs injected at different moments: they measured different arms
    a, b = (r["margins"] for r in st["per_run"])
    assert a != b
    # the worst run injected where the true current was within 3 % of the exercise's own peak
    # (the row's own trigger, rising mid-swing, has the command well below it)
    ref = fm.reference("lockstep")
    at = st["per_run"][0]["injected_at"]
    assert abs(at["current_a"]) >= fm.WORST_TICK_FRACTION * ref.swing_peak_current_a - 1e-3, (at, ref)
    assert set(st["margin_by_injection"]["displacement"]) == {"worst:command", "random"}
    assert st["profile"] == fm.DEFAULT_PROFILE and st["patient"] == fm.DEFAULT_PATIENT


def test_the_matrix_runs_with_the_shipped_profiles_values(tmp_path: Path) -> None:
    """Each profile's safety, robot and drive timing reach the service; the only departures are
    SIMULATOR_WIDENINGS, each in docs/hazards.md; the brake is the profile's."""
    from hil.config.loader import read_yaml

    root = Path(__file__).resolve().parent.parent
    text = (root / "docs" / "hazards.md").read_text(encoding="utf-8")
    hazards = text.split("## The shipped configs in the matrix", 1)[1].split("\n## ", 1)[0]
    for name, rel in fm.PROFILES.items():
        shipped = read_yaml(root / rel)
        scn = fm.Scenario(profile=name)
        for lockstep in (True, False):
            wide: dict[str, str] = {}
            doc = fm.service_doc(
                {"interface": "virtual"}, tmp_path, None, lockstep=lockstep, scenario=scn, widened=wide
            )
            for sec in ("safety", "drive"):
                for key, value in shipped[sec].items():
                    if (
                        sec == "drive" and key not in fm.PROFILE_DRIVE_KEYS
                    ) or key in fm.SCENARIO_SAFETY_KEYS:
                        continue
                    if f"{sec}.{key}" in wide:
                        assert doc[sec][key] > value, (name, key)  # a widening only widens
                    else:
                        assert doc[sec][key] == value, (name, sec, key, doc[sec][key], value)
            for where, why in wide.items():
                value = why.split(" -> ")[1].split(":")[0]
                assert f"| `{where}` | {value}" in hazards, (
                    f"the widening {where} = {value} is not in docs/hazards.md"
                )
        sim = fm.sim_section(scn)
        brake = shipped["safety"].get("holding_brake", False)
        assert (sim["holding_brake_torque_nm"] is not None) == brake, name
        assert sim["gear_ratio"] == shipped["drive"]["gear_ratio"]
        assert sim["robot"]["k_t_nm_per_a"] == shipped["robot"]["k_t_nm_per_a"]
    lab = fm.Scenario(profile="lab")
    rt = fm.service_doc({"interface": "virtual"}, tmp_path, None, lockstep=False, scenario=lab)
    assert rt["drive"]["drive_heartbeat_timeout_s"] == 0.05  # the lab's, in real time
    assert rt["safety"]["stop_speed_rad_s"] == 0.5 and rt["safety"]["holding_brake"] is False
    assert fm.sim_section(fm.Scenario(patient="winter-90"))["patient"]["g_h_nm"] == pytest.approx(3.578)
    with pytest.raises(ValueError, match="unknown exercise"):
        fm.Scenario(exercise="nope")


def test_every_power_loss_row_has_its_variants_on_the_way_down() -> None:
    """DESCENT_ROWS: each power-loss row descending at speed and during the lowering, for the
    paper's and the 90 kg patient, made from its row (same injection and follow-ups)."""
    keys = {r.key for r in fm.DESCENT_ROWS}
    for stem, src in fm.DESCENT_BASES:
        base = fm.ROW_BY_KEY[src]
        for phase, (trigger, _) in fm.DESCENT_PHASES.items():
            for pat in ("", ":90kg"):
                key = f"{stem}@{phase}{pat}"
                if base.trigger == trigger and not pat:
                    assert key not in keys  # the row itself (sto_descending)
                    continue
                row = fm.ROW_BY_KEY[key]
                assert row.trigger == trigger and row.inject == base.inject and row.mode == base.mode
                assert row.follow_up == base.follow_up and row.hazards == base.hazards
                if pat:
                    assert row.sim["patient"]["g_h_nm"] == pytest.approx(3.578)
                    assert row.service["estimators"]["g_h0_nm"] == pytest.approx(3.578)
                else:
                    assert "patient" not in row.sim
    assert len(keys) == len(fm.DESCENT_ROWS) == 26
    assert keys >= CI_DESCENT_ROWS


def test_the_lowering_trigger_is_below_the_exercise_and_fast() -> None:
    bottom = fm.EXERCISE["centre_rad"] - fm.EXERCISE["amplitude_rad"]
    assert fm.lowering_now(bottom - 0.01, -(fm.LOWERING_TRIGGER_RAD_S + 0.01))
    assert not fm.lowering_now(bottom + 0.01, -1.0)  # the exercise's own way down
    assert not fm.lowering_now(bottom - 0.01, -(fm.LOWERING_TRIGGER_RAD_S - 0.01))


def test_the_brake_bound_of_a_category_0_stop() -> None:
    """docs/hazards.md, "Rows on the way down": the travel after a torque cut while descending,
    against the rows' measured drops (0.056 rad paper, 0.114 rad 90 kg, from ~1.13 rad/s)."""
    paper = {"j_kgm2": 0.1325, "g_nm": 0.981 + 2.6736, "b_nms_per_rad": 0.3925, "f_s_nm": 0.2966}
    heavy = {**paper, "j_kgm2": 0.1 + 0.09879, "g_nm": 0.981 + 3.578}
    assert fm.brake_stop_bound_rad(1.13, 0.5, brake_nm=5.2, **paper) == pytest.approx(0.057, abs=0.002)
    assert fm.brake_stop_bound_rad(1.13, 0.5, brake_nm=5.2, **heavy) == pytest.approx(0.110, abs=0.003)
    # no fall time and no speed: nothing travels; a brake below the gravity torque never stops it
    assert fm.brake_stop_bound_rad(0.0, 0.5, brake_nm=5.2, **paper) == 0.0
    assert fm.brake_stop_bound_rad(0.5, 0.0, brake_nm=3.0, **heavy) == float("inf")
    # the brake the 0.03 rad criterion needs at the exercise's peak 1.26 rad/s (0.3 rad)
    assert fm.brake_stop_bound_rad(1.26, 0.3, brake_nm=11.5, **paper) <= 0.03
    assert fm.brake_stop_bound_rad(1.26, 0.3, brake_nm=11.0, **paper) > 0.03
