"""Issue 9: no unintended motion of the arm on any fault or operator action.

Each test reproduces one of the five failures the issue found on the landed main, with the real
code path (Cia402Drive <-> python-can virtual bus <-> SimDrive with the EPOS4 dictionary and the
plant) and asserts on the simulated arm's TRUE motion, read from the simulator's plant (the same
values 0x5F02 serves over SDO), never on what the service believes. Lockstep where the fault
allows it, real time where it must (stale and late feedback).

Criteria (the issue's): peak |velocity| not above the exercise's own by more than 0.3 rad/s; no
fall when torque is removed (drop <= 0.05 rad, or a controlled lowering at <= 0.5 rad/s);
|current| within the exercise's envelope.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest
from rigs import open_and_start, run_ticks, service_config

from drivers.base import DrivePhase
from hil.errors import ConfigError
from hil.service.hilservice import HilService
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

AMP, PERIOD = 0.4, 2.0  # service_config's exercise: centre 0.3 rad
EXERCISE_PEAK_RAD_S = AMP * 2.0 * math.pi / PERIOD  # 1.257 rad/s
V_MARGIN = 0.3
DROP_MAX = 0.05
LOWER_MAX_RAD_S = 0.5 * 1.875 + 0.05  # stop_speed 0.5 rad/s mean, quintic peak 1.875 x


class Truth:
    """The simulated arm's true state, sampled after every tick."""

    def __init__(self, sim: Any) -> None:
        self.plant = sim.drive.plant
        self.drive = sim.drive
        self.reset()

    def reset(self) -> None:
        p = self.plant
        self.theta0 = p.theta_rad
        self.v_max = 0.0
        self.i_max = 0.0
        self.theta_min = self.theta_max = p.theta_rad

    def sample(self) -> None:
        p = self.plant
        th, v = p.theta_rad, p.dtheta_rad_s
        self.v_max = max(self.v_max, abs(v))
        self.i_max = max(self.i_max, abs(self.drive.current_a))
        self.theta_min = min(self.theta_min, th)
        self.theta_max = max(self.theta_max, th)

    @property
    def drop(self) -> float:
        return self.theta0 - self.theta_min

    @property
    def excursion(self) -> float:
        return max(self.theta_max - self.theta0, self.theta0 - self.theta_min)


def run(svc: HilService, truth: Truth, n: int) -> None:
    for _ in range(n):
        svc.step()
        truth.sample()


def run_until(svc: HilService, truth: Truth, cond: Any, limit: int = 20000) -> None:
    for _ in range(limit):
        run(svc, truth, 1)
        if cond():
            return
    raise AssertionError(f"condition not reached in {limit} ticks: {svc.sup.state} {svc.sup.reason_text()}")


@pytest.fixture
def sim(sim_factory: Any, virtual_channel: str) -> Any:
    return sim_factory("virtual", virtual_channel, lockstep=True, theta0_rad=-0.7, theta_min_rad=-0.7)


def model_envelope_a() -> float:
    """What the exercise can need (A): gravity of robot + patient at its worst, the peak
    acceleration of the trajectory on both inertias, friction at the peak speed, + 0.5 A."""
    j, g = 0.1 + 0.0325, 0.981 + 2.6736
    a_peak = AMP * (2.0 * math.pi / PERIOD) ** 2
    return (g + j * a_peak + 0.2966 + 0.3925 * EXERCISE_PEAK_RAD_S) / 1.4 + 0.5


def _exercise_envelope(svc: HilService, truth: Truth) -> float:
    """Run a full repetition of the exercise and return its peak |true current| (A)."""
    run_until(svc, truth, lambda: svc.sup.state is S.EXERCISING and svc.runner.on_trajectory)
    truth.reset()
    run(svc, truth, int(PERIOD / svc.dt_s))
    assert truth.v_max < EXERCISE_PEAK_RAD_S + 0.1
    return truth.i_max


# -- 1. acknowledging an e-stop must not drop the arm ------------------------------------------
@pytest.mark.parametrize("end", ["high", "low"])
def test_estop_ack_resumes_the_hold_and_the_arm_does_not_fall(
    sim: Any, virtual_channel: str, tmp_path: Path, end: str
) -> None:
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        _exercise_envelope(svc, truth)
        plant = sim.drive.plant
        if end == "high":  # near the top of the exercise (0.7 rad), rising
            run_until(svc, truth, lambda: plant.theta_rad > 0.52 and plant.dtheta_rad_s > 0)
        else:  # near the bottom (-0.1 rad), falling
            run_until(svc, truth, lambda: plant.theta_rad < 0.0 and plant.dtheta_rad_s < 0)
        ok, _, _ = svc.execute("estop")
        assert ok
        run(svc, truth, 500)  # the drive's quick stop (0x605A = 6) stops and holds the arm
        assert svc.sup.state is S.ESTOP
        assert sim.drive.cia402_state.name == "QUICK_STOP_ACTIVE"
        truth.reset()
        ok, reason, _ = svc.execute("ack_fault")
        assert ok and "holds the arm" in reason, reason
        run(svc, truth, 2000)
        # main: ESTOP -> IDLE, drive disabled, the arm free-falls 1.2 rad at up to 5.4 rad/s
        assert truth.drop <= DROP_MAX, truth.drop
        assert truth.excursion <= DROP_MAX, truth.excursion
        assert truth.v_max <= EXERCISE_PEAK_RAD_S + V_MARGIN
        assert svc.sup.state is S.HOLDING, svc.sup.reason_text()
        assert sim.drive.cia402_state.name == "OPERATION_ENABLED"
        # lowering stays an explicit request, under control
        truth.reset()
        ok, _, _ = svc.execute("stop_exercise")
        assert ok
        run_until(svc, truth, lambda: svc.sup.state is S.IDLE, limit=15000)
        assert truth.v_max <= LOWER_MAX_RAD_S, truth.v_max
        assert plant.theta_rad < -0.6  # on its rest
    finally:
        svc.close()


def test_ack_with_the_drive_in_fault_goes_idle_and_says_the_drive_could_not_hold(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        run_until(svc, truth, lambda: svc.sup.state is S.EXERCISING)
        sim.drive.inject_fault(0x1000)  # generic device fault: fault reaction, then power off
        run_until(
            svc,
            truth,
            lambda: svc.drive.state.phase is DrivePhase.FAULT and sim.drive.cia402_state.name == "FAULT",
            limit=3000,
        )
        assert svc.sup.state is S.FAULT
        ok, reason, _ = svc.execute("ack_fault")
        assert ok and "could not hold" in reason and "fault" in reason, reason
        assert svc.sup.state is S.IDLE
        run(svc, truth, 300)
        assert svc.sup.state is S.IDLE and svc.drive.state.phase is DrivePhase.DISABLED, svc.sup.reason_text()
    finally:
        svc.close()


# -- 2. stale feedback must never drive the PID (real time) ------------------------------------
def _realtime_cfg(channel: str, tmp_path: Path, **safety: Any) -> Any:
    # this shared 2-core VM (load 7): samples come 10-50 ms late without any fault injected, so
    # the windows are wider than the defaults (10 ms), as in config/demo.yaml
    safety = {
        "tpdo_timeout_s": 0.15,
        "max_overrun_streak": 1000,
        "stale_feedback_s": 0.03,
        "max_feedback_lag_s": 0.03,
        "plausibility_max_error_rad": 0.2,
        **safety,
    }
    # Table II's gains (P 11200, D 630) have almost no phase margin for the 5-15 ms latencies this
    # VM adds under load (the oscillation watchdog then fires before any fault is injected);
    # softer gains keep the healthy part of these tests healthy. The faults do not care.
    return service_config(
        channel,
        tmp_path,
        loop={"mode": "realtime"},
        telemetry={"record": False},
        safety=safety,
        controller={"kp": 2500.0, "kd": 250.0},
    )


def _moving(svc: HilService, sim: Any, truth: Truth) -> None:
    """Real time: into the exercise, until the arm moves at > 0.6 rad/s (the injection point).

    A loaded VM sometimes trips a feedback watchdog before any fault is injected: that is the
    loop working, so acknowledge (the hold resumes) and start again, a few times."""
    for _ in range(5):
        run_until(
            svc,
            truth,
            lambda: (
                svc.sup.state is S.FAULT
                or (svc.sup.state is S.EXERCISING and abs(sim.drive.plant.dtheta_rad_s) > 0.6)
            ),
            limit=6000,
        )
        if svc.sup.state is S.EXERCISING:
            return
        run(svc, truth, 200)
        svc.execute("ack_fault")
        run_until(svc, truth, lambda: svc.sup.state in (S.HOLDING, S.IDLE, S.FAULT), limit=3000)
        run(svc, truth, 300)
        svc.execute("start_exercise")
    raise AssertionError(f"the VM never let the loop run healthy: {svc.sup.reason_text()}")


@pytest.mark.slow
@pytest.mark.realtime
def test_dropped_tpdos_hold_then_quick_stop_no_runaway(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    sim = sim_factory("virtual", virtual_channel, lockstep=False, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(_realtime_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        envelope = model_envelope_a()
        _moving(svc, sim, truth)
        truth.reset()
        sim.drive.faults.drop_tpdo_permille = 1000  # every TPDO lost; RPDOs still arrive
        t0 = time.monotonic()
        run_until(svc, truth, lambda: svc.sup.state is S.FAULT, limit=2000)
        t_safe = time.monotonic() - t0
        run(svc, truth, 300)
        # main: the PID on extrapolated state drives 9.5 A, the arm moves 1.36 rad at 10.6 rad/s
        assert svc.sup.reason in (Reason.STALE_FEEDBACK, Reason.FEEDBACK_LATE), svc.sup.reason_text()
        assert truth.v_max <= EXERCISE_PEAK_RAD_S + V_MARGIN, truth.v_max
        assert truth.excursion <= 0.1, truth.excursion  # moving at <= 1.26 rad/s for ms, then held
        assert truth.i_max <= envelope + 1.0, (truth.i_max, envelope)
        assert sim.drive.cia402_state.name == "QUICK_STOP_ACTIVE"
        print(
            f"stale: safe state after {t_safe * 1e3:.1f} ms; excursion {truth.excursion:.4f} rad, "
            f"peak {truth.v_max:.3f} rad/s, peak current {truth.i_max:.2f} A (envelope {envelope:.2f} A)"
        )
    finally:
        svc.close()


@pytest.mark.slow
@pytest.mark.realtime
def test_the_master_heartbeat_is_withheld_while_the_drive_is_silent_before_any_latch(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """With every TPDO lost the drive may not hear us either (lost RPDOs: it keeps its last
    command until its consumer heartbeat trips). The heartbeat is withheld from the third tick
    without a fresh sample, in any state, not only once the stale-feedback fault has latched
    (30 ms here): that wait was added to the drive's own (rpdo_drop held its last command for
    77-79 ms at the lab's 50 ms heartbeat). Fresh samples bring it back."""
    sim = sim_factory("virtual", virtual_channel, lockstep=False, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(_realtime_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        drive = svc.drive
        for _attempt in range(3):
            _moving(svc, sim, truth)
            assert not drive.heartbeat_paused
            sim.drive.faults.drop_tpdo_permille = 1000
            t0 = last = time.monotonic()
            paused_at, gap_s = None, 0.0
            for _ in range(2000):
                run(svc, truth, 1)
                now = time.monotonic()
                if paused_at is None:
                    gap_s = max(gap_s, now - last)
                last = now
                if drive.heartbeat_paused and paused_at is None:
                    paused_at = (now - t0, svc.sup.state)
                if svc.sup.state is S.FAULT:
                    break
            assert paused_at is not None, "the heartbeat was never withheld"
            if gap_s < 0.01:  # a host stall of 30 ms would latch in the same tick: try again
                break
            sim.drive.faults.drop_tpdo_permille = 0
            run(svc, truth, 300)
            svc.execute("ack_fault")
            run(svc, truth, 300)
            svc.execute("start_exercise")
        # old: withheld only from the latch on; now from the third silent tick, still exercising
        assert paused_at[1] is S.EXERCISING, (paused_at, gap_s)
        assert paused_at[0] < 0.02, (paused_at, gap_s)
        sim.drive.faults.drop_tpdo_permille = 0
        run_until(svc, truth, lambda: not drive.heartbeat_paused, limit=200)
    finally:
        svc.close()


# -- 5. late feedback: oscillation at full current (real time) ---------------------------------
@pytest.mark.slow
@pytest.mark.realtime
def test_late_feedback_faults_before_the_loop_oscillates(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    sim = sim_factory("virtual", virtual_channel, lockstep=False, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(_realtime_cfg(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        envelope = model_envelope_a()
        _moving(svc, sim, truth)
        truth.reset()
        sim.drive.faults.delay_tpdo_s = 0.06  # every sample 30 ms late, consecutive indices
        run_until(svc, truth, lambda: svc.sup.state is S.FAULT, limit=2000)
        run(svc, truth, 300)
        # main: the command swings between +8 and -8 A until the velocity watchdog fires
        assert svc.sup.reason in (Reason.STALE_FEEDBACK, Reason.FEEDBACK_LATE), svc.sup.reason_text()
        assert truth.i_max <= envelope + 1.0, (truth.i_max, envelope)
        assert truth.v_max <= EXERCISE_PEAK_RAD_S + V_MARGIN, truth.v_max
    finally:
        svc.close()


@pytest.mark.slow
@pytest.mark.realtime
def test_feedback_latency_is_detected_by_counting_unanswered_syncs(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """A lag shorter than the stale window (samples keep coming, each 18 ms late, against a
    30 ms stale window) is caught by the driver's count of unanswered SYNCs (10 ms limit)."""
    sim = sim_factory("virtual", virtual_channel, lockstep=False, theta0_rad=-0.7, theta_min_rad=-0.7)
    svc = HilService(
        _realtime_cfg(virtual_channel, tmp_path, max_feedback_lag_s=0.01), install_signal_handlers=False
    )
    truth = Truth(sim)
    try:
        open_and_start(svc)
        run_until(svc, truth, lambda: svc.sup.state is S.EXERCISING)
        svc.execute("pause_exercise")  # holding: the quietest real-time state on a loaded VM
        run(svc, truth, 300)
        assert svc.sup.state is S.HOLDING, svc.sup.reason_text()
        sim.drive.faults.delay_tpdo_s = 0.018
        run_until(svc, truth, lambda: svc.sup.state is S.FAULT, limit=2000)
        assert svc.sup.reason is Reason.FEEDBACK_LATE, svc.sup.reason_text()
        assert "behind the SYNCs" in svc.sup.reason_text()
    finally:
        svc.close()


# -- 3. a reversed motor direction must be caught before any exercise --------------------------
def test_reversed_gear_is_refused_with_a_quick_stop_and_never_lifts_the_arm(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    # an absolute encoder (the sim's reports the true angle): the frame is mirrored about 0; homed
    # onto the stop it is mirrored about the stop, and the test move pushes into it (refused as
    # saturated instead, the arm never lifted: docs/hazards.md H5)
    cfg = service_config(virtual_channel, tmp_path, drive={"gear_ratio": -13.0, "reference": "absolute"})
    svc = HilService(cfg, install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        run_until(svc, truth, lambda: svc.sup.state is S.FAULT, limit=5000)
        assert svc.sup.reason is Reason.IMPLAUSIBLE_SIGN, svc.sup.reason_text()
        assert "reversed" in svc.sup.reason_text()
        assert svc.plaus.ratio < 0.0
        run(svc, truth, 2000)
        # main: the exercise runs mirrored (0.79 rad), then "lower to rest" lifts the arm 1.4 rad
        assert truth.theta_max - truth.theta0 <= 0.15, truth.theta_max  # only the 0.1 rad test move
        assert truth.v_max <= 0.5
        assert svc.rom_achieved_max_rad == -math.inf  # no exercise ever ran
        ok, reason, _ = svc.execute("ack_fault")  # acknowledging would resume a mirrored loop
        assert not ok and "reversed" in reason
        ok, reason, _ = svc.execute("start_exercise")
        assert not ok
        assert svc.snapshot()["plausibility"]["reversed_direction"] is True
    finally:
        svc.close()


@pytest.mark.parametrize("kt_factor", [0.5, 2.0])
def test_wrong_torque_constant_is_refused_and_the_arm_lowered(
    sim_factory: Any, virtual_channel: str, tmp_path: Path, kt_factor: float
) -> None:
    robot = {
        "j_kgm2": 0.1,
        "k_t_nm_per_a": 1.4 * kt_factor,
        "b_nms_per_rad": 0.3925,
        "f_s_nm": 0.2966,
        "g_r_nm": 0.981,
    }
    sim = sim_factory(
        "virtual",
        virtual_channel,
        lockstep=True,
        theta0_rad=-0.7,
        theta_min_rad=-0.7,
        robot=robot,
        drive_k_t_nm_per_a=1.4 / 13.0,
    )  # the drive believes the nominal k_t
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        run_until(svc, truth, lambda: svc.sup.state is S.STOPPING, limit=5000)
        # a drive with half the torque needs twice the current to hold: above the exercise's
        # envelope (hil.service.safety.exercise_current_need_a) before the ratio's window ends, which is
        # the same scale fault, found by the saturation of the unverified hold
        if kt_factor < 1 and svc.sup.reason is Reason.IMPLAUSIBLE_SATURATED:
            assert svc.sup.implausible and not svc.sup.plausible
        else:
            assert svc.sup.reason is Reason.IMPLAUSIBLE_SCALE, svc.sup.reason_text()
            ratio = svc.plaus.ratio
            assert (
                (ratio > svc.cfg.safety.plausibility_ratio_max)
                if kt_factor < 1
                else (ratio < svc.cfg.safety.plausibility_ratio_min)
            ), ratio
        run_until(svc, truth, lambda: svc.sup.state is S.IDLE, limit=10000)
        assert svc.rom_achieved_max_rad == -math.inf
        assert truth.v_max <= LOWER_MAX_RAD_S
    finally:
        svc.close()


# -- 4. recovery after the drive's heartbeat reaction ------------------------------------------
def test_recovery_after_the_heartbeat_reaction_without_a_restart(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    # the master heartbeat every 2 ticks: even the slow ticks of a lockstep loop without TPDOs
    # (each waits lockstep_timeout_s, 0.1 s: wide for a loaded VM) keep it within the drive's
    # consumer timeout after the ack
    cfg = service_config(
        virtual_channel,
        tmp_path,
        drive={"drive_heartbeat_timeout_s": 0.5, "master_heartbeat_period_s": 0.002},
        service={"lockstep_timeout_s": 0.1},
    )
    svc = HilService(cfg, install_signal_handlers=False)
    truth = Truth(sim)
    try:
        open_and_start(svc)
        run_until(svc, truth, lambda: svc.sup.state is S.EXERCISING)
        svc.execute("pause_exercise")
        run(svc, truth, 800)
        truth.reset()
        time.sleep(1.0)  # the service stalls: the drive's consumer heartbeat trips (EMCY 0x8130)
        run(svc, truth, 10)
        assert svc.sup.state is S.FAULT
        assert sim.drive.nmt_state.name == "PRE_OPERATIONAL"
        snap = svc.snapshot()
        assert snap["bus"]["drive_phase"] != "enabled" and snap["feedback"]["fresh"] is False
        assert abs(snap["theta_rad"] - sim.drive.plant.theta_rad) < 0.05  # not extrapolated away
        ok, reason, _ = svc.execute("ack_fault")
        assert ok and "bringing the drive back" in reason, reason
        run_until(svc, truth, lambda: svc.sup.state is S.HOLDING, limit=200)
        assert sim.drive.nmt_state.name == "OPERATIONAL"
        run(svc, truth, 500)
        assert svc.sup.state is S.HOLDING, svc.sup.reason_text()
        # main: every ack cycles FAULT -> IDLE -> FAULT "no TPDO"; the arm fell when disabled
        assert truth.drop <= DROP_MAX and truth.excursion <= DROP_MAX, (truth.drop, truth.excursion)
        ok, reason, _ = svc.execute("start_exercise")
        assert ok, reason
        run(svc, truth, 1500)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.snapshot()["feedback"]["fresh"] is True
    finally:
        svc.close()


# -- the pieces, without a drive ---------------------------------------------------------------
def _run_check(theta_of: Any, tau_nm: float, *, velocity_scale: float = 1.0, hold: float = -0.6) -> Any:
    """Drive a PlausibilityCheck with a synthetic arm: angle theta_of(ref), hold torque tau."""
    from hil.service.plausibility import PlausibilityCheck
    from hil.service.safety import SafetyLimits

    pl = PlausibilityCheck(SafetyLimits(rom_min_rad=-0.7), g_r_nm=0.981)
    pl.begin(0.0, hold, 2.557)
    dt = 0.001
    th = hold
    for _ in range(5000):
        new = theta_of(pl.theta_ref_rad)
        v = (new - th) / dt * velocity_scale
        th = new
        pl.step(dt, th, v, tau_nm * math.cos(th), dt)
        if pl.verdict is not None:
            return pl
    raise AssertionError("no verdict")


def test_plausibility_verdicts_on_a_synthetic_arm() -> None:
    g = 0.981 + 2.557
    assert _run_check(lambda r: r, g).verdict is Reason.PLAUSIBLE
    pl = _run_check(lambda r: r, -g)
    assert pl.verdict is Reason.IMPLAUSIBLE_SIGN and pl.reversed_direction
    assert _run_check(lambda r: r, 2 * g).verdict is Reason.IMPLAUSIBLE_SCALE
    assert _run_check(lambda r: r, 0.5 * g).verdict is Reason.IMPLAUSIBLE_SCALE
    # counts per revolution twice too high: the measured move is half the drive's own velocity's
    assert _run_check(lambda r: r, g, velocity_scale=2.0).verdict is Reason.IMPLAUSIBLE_MOTION
    # pressed into its stop (does not move): does not follow; moving against the command: reversed
    pl = _run_check(lambda r: -0.6, g)
    assert pl.verdict is Reason.IMPLAUSIBLE_FOLLOW and not pl.reversed_direction
    pl = _run_check(lambda r: -0.6 - (r + 0.6), g)
    assert pl.verdict is Reason.IMPLAUSIBLE_FOLLOW and pl.reversed_direction
    # near vertical gravity says nothing: refused before any move
    from hil.service.plausibility import PlausibilityCheck
    from hil.service.safety import SafetyLimits

    pl = PlausibilityCheck(SafetyLimits(rom_min_rad=-0.7), g_r_nm=0.981)
    pl.begin(0.0, 1.5, 2.557)
    assert pl.verdict is Reason.IMPLAUSIBLE_GRAVITY and not pl.active


# ---------------------------------------------------------------------------------------------
# holding brake: a drive fault whose reaction switches the power stage off (hil/commissioning/faultmatrix.py's
# lockstep scenario; truth from the simulated plant)
# ---------------------------------------------------------------------------------------------
def _encoder_fault_run(tmp_path: Path, brake: bool) -> tuple[Any, Any]:
    import dataclasses

    from hil.commissioning import faultmatrix as fm

    row = dataclasses.replace(
        fm.ROW_BY_KEY["encoder_fault"],
        sim={} if brake else {"holding_brake_torque_nm": None},
        service={} if brake else {"safety": {"holding_brake": False}},
    )
    ref = fm.reference("lockstep", tmp_path)
    run = fm._InProcess(row, "lockstep", tmp_path)
    tr, _ = run.run()
    return fm.measure(row, ref, tr, 0.001), run


def test_with_a_holding_brake_an_encoder_fault_does_not_drop_the_arm(tmp_path: Path) -> None:
    res, run = _encoder_fault_run(tmp_path, brake=True)
    assert res.drop_rad is not None and res.drop_rad <= DROP_MAX, res.notes
    assert res.peak_velocity_rad_s is not None and res.peak_velocity_rad_s <= EXERCISE_PEAK_RAD_S + V_MARGIN
    assert res.passed, res.failures
    assert "the holding brake holds the arm" in res.notes  # the acknowledgement says what holds it
    assert run.sim.brake_engaged  # power stage off, brake on (0x3158:03)


def test_without_a_brake_the_service_says_the_arm_is_not_held(tmp_path: Path) -> None:
    res, _ = _encoder_fault_run(tmp_path, brake=False)
    assert res.drop_rad is not None and res.drop_rad > 0.5  # it falls: a drive without power cannot hold
    assert "NO holding brake is fitted" in res.notes, res.notes
    from hil.service.safety import format_reason

    text = format_reason(Reason.DRIVE_FAULT, float(0x7320), 0.0, S.FAULT)
    assert text.startswith("drive fault 0x7320") and "NOT held" in text
    assert "holding brake holds" in format_reason(Reason.DRIVE_FAULT, float(0x7320), 1.0, S.FAULT)


def test_the_sim_brake_holds_a_released_arm_and_reads_on_0x3158() -> None:
    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive

    # 1 Nm + the joint's 0.3 Nm friction < the arm's 3.5 Nm gravity at +0.3 rad: it slips
    for torque, held in ((5.2, True), (None, False), (1.0, False)):
        cfg = SimDriveConfig.from_mapping(
            {"theta0_rad": 0.3, "lockstep": True, "holding_brake_torque_nm": torque}
        )
        sim = SimDrive(BusConfig("virtual", f"brake-{torque}"), cfg)
        assert sim.brake_engaged is (torque is not None) and sim._on_sdo_read(0x3158, 3, None) == int(
            torque is not None
        )
        for _ in range(300):  # power stage off: 0.3 s
            sim._physics_step(0.0)
        fell = 0.3 - sim.plant.theta_rad
        # held: only the free fall of the brake's 10 ms fall time (0x3158:02), ~2.4 mrad
        assert (fell < 0.005) is held and (held or fell > 0.1), (torque, fell)
        if held:
            assert sim.plant.dtheta_rad_s == 0.0


# ---------------------------------------------------------------------------------------------
# the current envelope: the command is bounded by what the planned exercise can need
# ---------------------------------------------------------------------------------------------
def test_the_current_clamp_is_what_the_exercise_needs(tmp_path: Path) -> None:
    from hil.core.params import PAPER_ROBOT
    from hil.service.safety import SafetyLimits, Supervisor, exercise_current_need_a

    lim = SafetyLimits(rom_min_rad=-0.7, rom_max_rad=1.3, stop_speed_rad_s=0.25)
    need = exercise_current_need_a(PAPER_ROBOT, 0.065, 3.5, AMP, PERIOD, 0.3, lim)
    # the model torque J a + B v + F_S + G cos(theta) along theta = 0.3 + 0.4 sin(w t), densely:
    # its worst is just after the bottom of the swing (accelerating up, damping, gravity near full)
    w = 2 * math.pi / PERIOD
    j, g = 0.1 + 0.065, 0.981 + 3.5
    dense = (
        max(
            abs(
                j * AMP * w * w * math.sin(x)
                + 0.3925 * AMP * w * math.cos(x)
                + g * math.cos(0.3 - AMP * math.sin(x))
            )
            for x in (2 * math.pi * k / 100_000 for k in range(100_000))
        )
        + 0.2966
    )
    assert need == pytest.approx(dense / 1.4, rel=1e-4)
    bottom = (j * AMP * w * w + g * math.cos(-0.1) + 0.2966) / 1.4
    assert (
        bottom < need < (j * AMP * w * w + 0.3925 * AMP * w + g + 0.2966) / 1.4
    )  # above the bottom, below the sum of peaks
    sup = Supervisor(lim, k_t_nm_per_a=1.4, dt_s=0.001)
    assert sup.torque_limit_nm == pytest.approx(8.0 * 1.4)  # max_current_a until an exercise is planned
    assert sup.set_current_envelope(need) == pytest.approx(lim.current_envelope_margin * need)
    assert sup.torque_limit_nm == pytest.approx(lim.current_envelope_margin * need * 1.4)
    # a faster, larger exercise needs more, but never more than max_current_a
    assert (
        sup.set_current_envelope(exercise_current_need_a(PAPER_ROBOT, 0.065, 3.5, 1.0, 0.5, 0.3, lim)) == 8.0
    )
    with pytest.raises(ConfigError, match="current need"):
        sup.set_current_envelope(math.nan)
    # the service clamps at its planned exercise's envelope, and set_exercise moves it
    cfg = service_config("envelope-unused", tmp_path, safety={"rom_max_rad": 1.3, "stop_speed_rad_s": 0.25})
    svc = HilService(cfg, install_signal_handlers=False)
    est = cfg.estimators
    base = exercise_current_need_a(cfg.robot, est.j_h0_kgm2, est.g_h0_nm, AMP, PERIOD, 0.3, cfg.safety)
    margin = cfg.safety.current_envelope_margin
    assert (
        svc.current_clamp_a == pytest.approx(margin * base) and svc.current_clamp_a < cfg.safety.max_current_a
    )
    assert svc.sup.torque_limit_nm == pytest.approx(svc.current_clamp_a * cfg.robot.k_t_nm_per_a)
    ok, why, _ = svc.execute("set_exercise", {"amplitude_rad": 0.2, "period_s": 4.0, "centre_rad": 0.3})
    assert ok, why
    assert svc.current_clamp_a < margin * base


# ---------------------------------------------------------------------------------------------
# sustained late feedback: caught in ms even where the instantaneous lag limit is wide
# ---------------------------------------------------------------------------------------------
def _lag_run(lags_ms: list[float], fresh: list[bool], **limits: Any) -> Any:
    from test_safety import DT, Rig

    from drivers.base import DrivePhase as P
    from hil.service.safety import SafetyLimits

    r = Rig(SafetyLimits(stale_feedback_s=0.03, max_feedback_lag_s=0.03, **limits))  # config/demo.yaml's
    r.to_exercising()
    for lag, fr in zip(lags_ms, fresh, strict=True):
        r.t += DT
        r.sup.observe(r.t, fr, r.theta, 0.0, 0.0, P.ENABLED, 0, 0, 0, False, True, lag * 1e-3, 0.0)
        if r.sup.state is S.FAULT:
            break
    return r


def test_a_constant_20ms_latency_faults_within_ms_with_the_demos_wide_lag_limit() -> None:
    # 20 ms latency: 20 SYNCs unanswered, then every SYNC answered 20 ms late (lag stays at 20)
    lags = [float(k) for k in range(20)] + [20.0] * 200
    fresh = [False] * 20 + [True] * 200
    r = _lag_run(lags, fresh)
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.FEEDBACK_LATE_SUSTAINED, r.sup.reason_text()
    # detected on the 10th late sample: 30 ms after the latency began, not at the 30 ms lag limit
    # (never reached) nor by another watchdog 0.5 s later
    assert r.t == pytest.approx(0.003 + 0.030, abs=0.0015)


def test_a_host_stall_with_a_burst_of_answers_is_not_late_feedback() -> None:
    # a 25 ms stall of the drive: the lag rises, then the burst of answers brings it back to 1
    lags, fresh = [], []
    for _ in range(20):
        lags += [float(k) for k in range(1, 26)] + [1.0] * 100
        fresh += [False] * 25 + [True] * 100
    r = _lag_run(lags, fresh)
    assert r.sup.state is S.EXERCISING, r.sup.reason_text()
    # a drive 4 periods late on every sample (below latency_lag_s 5 ms): not a fault either
    r = _lag_run([4.0] * 500, [True] * 500)
    assert r.sup.state is S.EXERCISING, r.sup.reason_text()


def test_a_known_patient_gets_the_envelope_of_their_last_estimate(tmp_path: Path) -> None:
    from hil.patients.store import PatientStore, default_patient_root
    from hil.service.safety import exercise_current_need_a

    cfg = service_config("envelope-patient-unused", tmp_path, exercise={"autostart": False})
    store = PatientStore(default_patient_root(cfg.telemetry.data_dir))
    store.record_session(
        "pat-090",
        j_h_kgm2=0.09,
        g_h_nm=4.6,
        var_j_h=1e-6,
        var_g_h=1e-4,
        started_at="2026-01-01T00:00:00+00:00",
        ended_at="2026-01-01T00:10:00+00:00",
        session_file="",
        estimator="kalman_pc",
    )
    svc = HilService(cfg, install_signal_handlers=False)
    before = svc.current_clamp_a
    ok, reason, _ = svc.execute("start_session", {"patient_id": "pat-090", "confirm_patient_id": "pat-090"})
    assert ok, reason
    need = exercise_current_need_a(cfg.robot, 0.09, 4.6, AMP, PERIOD, 0.3, cfg.safety)
    assert svc.current_clamp_a == pytest.approx(
        min(cfg.safety.max_current_a, cfg.safety.current_envelope_margin * need)
    )
    assert svc.current_clamp_a > before  # heavier than the prior (g_h0 3.5 Nm): a wider envelope


@pytest.mark.parametrize("seed", [0, 3])
def test_service_stalls_keep_the_true_arm_on_its_exercise(seed: int, virtual_channel: str) -> None:
    """The demo's set-up in lockstep, 10 % of the time stalled (30 ms stalls, seeded): the drive
    holds the last command through each stall and the arm moves on. The exercise's clock must
    jump with the wall clock after a stall: a reference left behind (it used to catch up 3
    periods per tick) made the PID brake the arm against its motion, then chase it: with seed 0
    the true arm reached 2.6 rad/s and the run faulted on its tracking error."""
    import argparse

    from drivers.base import BusConfig
    from drivers.sim.config import SimDriveConfig
    from drivers.sim.drive import SimDrive
    from hil.config.loader import compose_service_config
    from hil.service.demo import build_doc
    from hil.service.stalls import StallInjector, StallPlan

    doc, src = build_doc(argparse.Namespace(config=None, patient=None, duration=4.0, lockstep=True))
    doc["bus"] = {"interface": "virtual", "channel": virtual_channel}
    doc["control"] = {"enabled": False}
    doc["telemetry"] = {"record": False}
    doc["sim"] = dict(doc["sim"], lockstep=True)
    cfg = compose_service_config(doc, source=src)
    sim = SimDrive(BusConfig("virtual", virtual_channel), SimDriveConfig.from_mapping(doc["sim"], source=src))
    sim.start()
    svc = HilService(cfg, duration_s=4.0, install_signal_handlers=False)
    svc.stalls = StallInjector(StallPlan(seed=seed, fraction=0.10, stall_s=0.03), dt_s=cfg.dt_s)
    ex = cfg.exercise
    own_peak_rad_s = ex.amplitude_rad * 2.0 * math.pi / ex.period_s  # the cosine's own peak speed
    peak = 0.0
    try:
        open_and_start(svc)
        while not svc._done and svc.t_s < 4.0:  # tick by tick, to read the true arm after each
            run_ticks(svc, 1)
            peak = max(peak, abs(sim.plant.dtheta_rad_s))
    finally:
        svc.close()
        sim.stop()
    st = svc.stalls.summary()
    assert st["n_stalls"] >= 5, st
    assert svc.sup.state in (S.EXERCISING, S.IDLE, S.HOLDING), svc.sup.reason_text()
    assert peak <= own_peak_rad_s + 0.3, f"true arm {peak:.2f} rad/s, exercise's own {own_peak_rad_s:.2f}"
