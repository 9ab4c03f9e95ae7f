"""Safety supervisor: every state, every transition, every watchdog and every limit."""

from __future__ import annotations

import dataclasses
import gc
import math

import pytest

from drivers.base import DrivePhase
from hil.errors import ConfigError
from hil.service.safety import (
    TRANSITIONS,
    DriveRequest,
    Reason,
    SafetyLimits,
    Supervisor,
    format_reason,
)
from hil.service.safety import SupervisorState as S

DT = 0.001
KT = 1.4


class Rig:
    """Drives a Supervisor tick by tick with a plausible healthy drive."""

    def __init__(self, limits: SafetyLimits | None = None) -> None:
        # the plausibility check at enable is run by the service (tests/test_arm_safety.py)
        self.lim = dataclasses.replace(limits or SafetyLimits(), plausibility_check=False)
        self.sup = Supervisor(self.lim, k_t_nm_per_a=KT, dt_s=DT)
        self.t = 0.0
        self.theta = 0.2
        self.dtheta = 0.0
        self.current = 0.0
        self.phase = DrivePhase.DISABLED
        self.fault_code = 0
        self.emcy = 0
        self.streak = 0
        self.diverged = False
        self.bus_ok = True
        self.fresh = True

    def tick(self, torque: float = 0.0, offset: float = 0.0, ref: float | None = None, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT
            self.sup.observe(
                self.t,
                self.fresh,
                self.theta,
                self.dtheta,
                self.current,
                self.phase,
                self.fault_code,
                self.emcy,
                self.streak,
                self.diverged,
                self.bus_ok,
            )
            # the service performs the request, like the real one
            req = self.sup.drive_request
            if req is DriveRequest.ENABLE:
                self.phase = DrivePhase.ENABLED
            elif req is DriveRequest.DISABLE:
                self.phase = DrivePhase.DISABLED
            elif req is DriveRequest.QUICK_STOP:
                self.phase = DrivePhase.QUICK_STOP
            elif req is DriveRequest.RESUME:
                self.phase = DrivePhase.ENABLED
            elif req is DriveRequest.FAULT_RESET:
                self.phase = DrivePhase.DISABLED
                self.fault_code = 0
            self.sup.clear_request()
            self.sup.limit(self.t, torque, offset, self.theta if ref is None else ref, self.theta)

    def to_exercising(self) -> None:
        self.tick()
        assert self.sup.request_start(self.t) is None
        assert self.sup.state is S.ENABLING
        self.tick()  # the drive reports ENABLED on the next observe
        self.tick()
        assert self.sup.state is S.EXERCISING, self.sup.reason


def events(sup: Supervisor) -> list[tuple[str, str, str]]:
    return [(e["from"], e["to"], e["code"]) for e in sup.drain_events()]


def test_transition_table_is_complete_and_latches() -> None:
    assert set(TRANSITIONS) == set(S)
    # FAULT and ESTOP leave only by an acknowledgement: to IDLE, or to ENABLING (resuming the
    # hold of a drive that still holds the arm); ESTOP is reachable from everywhere.
    assert TRANSITIONS[S.FAULT] == {S.IDLE, S.ENABLING, S.ESTOP}
    assert TRANSITIONS[S.ESTOP] == {S.IDLE, S.ENABLING}
    for st in S:
        if st is not S.ESTOP:
            assert S.ESTOP in TRANSITIONS[st]
    # nothing powers the drive straight from IDLE
    assert S.HOLDING not in TRANSITIONS[S.IDLE] and S.EXERCISING not in TRANSITIONS[S.IDLE]


def test_illegal_transition_raises() -> None:
    sup = Supervisor(SafetyLimits(), k_t_nm_per_a=KT, dt_s=DT)
    with pytest.raises(AssertionError, match="illegal"):
        sup._go(0.0, S.EXERCISING, Reason.START)


def test_happy_path_start_pause_resume_stop_to_idle_with_events() -> None:
    r = Rig()
    r.to_exercising()
    assert r.sup.hold_rad == pytest.approx(0.2)  # seeded from the measured angle
    assert r.sup.request_pause(r.t) is None and r.sup.state is S.HOLDING
    assert r.sup.request_start(r.t) is None and r.sup.state is S.EXERCISING
    assert r.sup.request_stop(r.t) is None and r.sup.state is S.STOPPING
    r.tick(torque=1.0, offset=1.0, n=100)
    assert r.sup.state is S.STOPPING and r.sup.torque_nm == pytest.approx(1.0)  # lowering: full control
    r.sup.begin_ramp_out(r.t)
    assert r.sup.ramping_out
    r.tick(torque=1.0, offset=1.0, n=int(r.lim.stop_ramp_s / DT) + 5)
    assert r.sup.state is S.IDLE
    assert r.sup.torque_nm == 0.0 and r.sup.offset_nm == 0.0
    ev = events(r.sup)
    assert [(f, t) for f, t, _ in ev] == [
        ("idle", "enabling"),
        ("enabling", "holding"),
        ("holding", "exercising"),
        ("exercising", "holding"),
        ("holding", "exercising"),
        ("exercising", "stopping"),
        ("stopping", "idle"),
    ]
    assert ev[-1][2] == "STOPPED"
    assert events(r.sup) == []  # drained


def test_enable_seeds_hold_and_ramps_offset_from_zero() -> None:
    r = Rig()
    r.tick()
    r.sup.request_start(r.t)
    r.sup.request_pause(r.t)  # cancel the pending exercise: stay HOLDING
    r.tick()
    r.tick(offset=3.0)
    assert r.sup.state is S.HOLDING
    assert r.sup.reseed is False  # cleared by the service after the tick it was set
    first = r.sup.offset_nm
    assert 0.0 < first <= 3.0 * DT / r.lim.enable_ramp_s + 1e-12  # no jump: ramped in
    r.tick(offset=3.0, n=int(r.lim.enable_ramp_s / DT) + 10)
    assert r.sup.offset_nm == pytest.approx(3.0)


def test_reseed_flag_set_on_enable() -> None:
    r = Rig()
    r.tick()
    r.sup.request_start(r.t)
    r.sup.clear_request()
    r.phase = DrivePhase.ENABLED
    r.sup.observe(r.t + DT, True, 0.3, 0.0, 0.0, r.phase, 0, 0, 0, False)
    assert r.sup.reseed is True and r.sup.hold_rad == pytest.approx(0.3)


def test_enable_timeout_faults() -> None:
    r = Rig()
    r.tick()
    r.sup.request_start(r.t)
    r.sup.clear_request()
    for _ in range(int(r.lim.enable_timeout_s / DT) + 5):
        r.t += DT
        r.sup.observe(r.t, True, r.theta, 0.0, 0.0, DrivePhase.ENABLING, 0, 0, 0, False)
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.ENABLE_TIMEOUT
    assert "did not enable" in r.sup.reason_text()


def test_stop_from_enabling_disables_without_fault() -> None:
    r = Rig()
    r.tick()
    r.sup.request_start(r.t)
    r.sup.clear_request()
    assert r.sup.request_stop(r.t) is None
    assert r.sup.state is S.STOPPING and r.sup.drive_request is DriveRequest.DISABLE
    r.phase = DrivePhase.DISABLED
    r.sup.clear_request()
    r.tick()
    assert r.sup.state is S.IDLE


def test_disable_timeout_faults() -> None:
    r = Rig()
    r.to_exercising()
    r.sup.request_stop(r.t)
    r.sup.begin_ramp_out(r.t)
    for _ in range(int((r.lim.stop_ramp_s + r.lim.disable_timeout_s) / DT) + 10):
        r.t += DT
        r.sup.observe(r.t, True, r.theta, 0.0, 0.0, DrivePhase.ENABLED, 0, 0, 0, False)
        r.sup.clear_request()  # the drive ignores the disable
        r.sup.limit(r.t, 0.0, 0.0, r.theta, r.theta)
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.DISABLE_TIMEOUT


def test_stop_ramps_command_out_monotonically() -> None:
    r = Rig()
    r.to_exercising()
    r.tick(torque=2.0, offset=2.0, n=int(r.lim.enable_ramp_s / DT) + 5)
    r.sup.request_stop(r.t)
    r.sup.begin_ramp_out(r.t)
    prev = r.sup.torque_nm + r.sup.offset_nm
    assert prev == pytest.approx(4.0)
    while r.sup.state is S.STOPPING:
        r.tick(torque=2.0, offset=2.0)
        total = r.sup.torque_nm + r.sup.offset_nm
        assert total <= prev + 1e-12
        prev = total
    assert prev == 0.0


@pytest.mark.parametrize(
    "setup, reason",
    [
        (lambda r: setattr(r, "fresh", False), Reason.STALE_FEEDBACK),  # powered: ms, before TPDO_TIMEOUT
        (lambda r: setattr(r, "bus_ok", False), Reason.BUS_ERROR),
        (
            lambda r: (setattr(r, "phase", DrivePhase.FAULT), setattr(r, "fault_code", 0x8130)),
            Reason.DRIVE_FAULT,
        ),
        (lambda r: (setattr(r, "emcy", 1), setattr(r, "fault_code", 0x7320)), Reason.DRIVE_EMCY),
        (lambda r: setattr(r, "streak", 100), Reason.OVERRUN_STREAK),
        (lambda r: setattr(r, "theta", math.nan), Reason.NON_FINITE_STATE),
        (lambda r: setattr(r, "dtheta", math.inf), Reason.NON_FINITE_STATE),
        (lambda r: setattr(r, "current", math.nan), Reason.NON_FINITE_STATE),
        (lambda r: setattr(r, "phase", DrivePhase.DISABLED), Reason.DRIVE_LOST_ENABLE),
        (lambda r: setattr(r, "phase", DrivePhase.QUICK_STOP), Reason.DRIVE_LOST_ENABLE),
        (lambda r: setattr(r, "theta", r.lim.rom_max_rad + r.lim.rom_margin_rad + 0.01), Reason.ROM_EXCEEDED),
        (lambda r: setattr(r, "theta", r.lim.rom_min_rad - r.lim.rom_margin_rad - 0.01), Reason.ROM_EXCEEDED),
        (lambda r: setattr(r, "dtheta", -r.lim.max_velocity_rad_s - 0.1), Reason.VELOCITY_EXCEEDED),
        (lambda r: setattr(r, "current", r.lim.fault_current_a + 1.0), Reason.CURRENT_EXCEEDED),
    ],
)
def test_every_watchdog_latches_fault_with_quick_stop_and_zero_command(setup, reason) -> None:
    r = Rig()
    r.to_exercising()
    r.tick(torque=1.0, offset=1.0, n=10)
    assert r.sup.torque_nm != 0.0
    setup(r)
    n = int(max(r.lim.tpdo_timeout_s, r.lim.fault_current_s) / DT) + 5
    saw_quick_stop = False
    for _ in range(n):
        r.t += DT
        r.sup.observe(
            r.t,
            r.fresh,
            r.theta,
            r.dtheta,
            r.current,
            r.phase,
            r.fault_code,
            r.emcy,
            r.streak,
            r.diverged,
            r.bus_ok,
        )
        saw_quick_stop |= r.sup.drive_request is DriveRequest.QUICK_STOP
        r.sup.clear_request()
        r.sup.limit(r.t, 1.0, 1.0, r.theta if math.isfinite(r.theta) else 0.0, r.theta)
        if r.sup.state is S.FAULT:
            break
    assert r.sup.state is S.FAULT
    assert r.sup.reason is reason, r.sup.reason_text()
    assert saw_quick_stop
    assert r.sup.torque_nm == 0.0 and r.sup.offset_nm == 0.0
    assert r.sup.reason_text()  # formats
    # latched: further ticks with a healthy drive do not leave FAULT, start is refused
    r.fresh, r.bus_ok, r.theta, r.dtheta, r.current, r.streak = True, True, 0.2, 0.0, 0.0, 0
    r.phase, r.fault_code = DrivePhase.DISABLED, 0
    r.tick(torque=1.0, offset=1.0, n=50)
    assert r.sup.state is S.FAULT
    assert r.sup.request_start(r.t) is Reason.REFUSED_LATCHED
    assert r.sup.request_stop(r.t) is Reason.REFUSED_LATCHED
    assert r.sup.request_pause(r.t) is Reason.REFUSED_LATCHED
    # acknowledge -> IDLE with a fault reset, then a new start works
    assert r.sup.ack_fault(r.t) is None
    assert r.sup.state is S.IDLE and r.sup.drive_request is DriveRequest.FAULT_RESET
    r.tick()
    r.to_exercising()


def test_tpdo_watchdog_fires_within_one_period_also_in_idle() -> None:
    r = Rig()
    r.tick(n=5)
    r.fresh = False
    t_lost = r.t
    while r.sup.state is not S.FAULT:
        r.tick()
        assert r.t - t_lost <= r.lim.tpdo_timeout_s + 2 * DT
    assert r.sup.reason is Reason.TPDO_TIMEOUT
    assert "no TPDO" in r.sup.reason_text()


def test_brief_overcurrent_is_tolerated() -> None:
    r = Rig()
    r.to_exercising()
    r.current = r.lim.fault_current_a + 1
    r.tick(n=int(r.lim.fault_current_s / DT) // 2)
    r.current = 0.0
    r.tick(n=100)
    assert r.sup.state is S.EXERCISING


def test_drive_fault_in_idle_latches_and_ack_grace() -> None:
    r = Rig()
    r.phase, r.fault_code = DrivePhase.FAULT, 0x8130
    r.tick()
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.DRIVE_FAULT
    assert "0x8130" in r.sup.reason_text()
    r.sup.ack_fault(r.t)
    # the drive needs a few cycles to clear: no re-fault during the grace period
    r.sup.clear_request()
    for _ in range(5):
        r.t += DT
        r.sup.observe(r.t, True, 0.2, 0.0, 0.0, DrivePhase.FAULT, 0x8130, 0, 0, False)
    assert r.sup.state is S.IDLE
    # still faulted after the grace period -> FAULT again
    for _ in range(int(r.lim.enable_timeout_s / DT) + 5):
        r.t += DT
        r.sup.observe(r.t, True, 0.2, 0.0, 0.0, DrivePhase.FAULT, 0x8130, 0, 0, False)
    assert r.sup.state is S.FAULT


@pytest.mark.parametrize("action, state", [("fault", S.FAULT), ("stop", S.STOPPING), ("warn", S.EXERCISING)])
def test_estimator_divergence_actions(action: str, state: S) -> None:
    r = Rig(SafetyLimits(on_estimator_divergence=action))
    r.to_exercising()
    r.diverged = True
    r.tick()
    assert r.sup.state is state
    assert r.sup.warnings == 1
    if state is not S.EXERCISING:
        assert r.sup.reason is Reason.ESTIMATOR_DIVERGED


def test_estop_always_accepted_from_every_state() -> None:
    for target in S:
        r = Rig()
        if target is S.ENABLING:
            r.tick()
            r.sup.request_start(r.t)
        elif target in (S.HOLDING, S.EXERCISING, S.STOPPING):
            r.to_exercising()
            if target is S.HOLDING:
                r.sup.request_pause(r.t)
            elif target is S.STOPPING:
                r.sup.request_stop(r.t)
        elif target is S.FAULT:
            r.sup.fault(r.t, Reason.BUS_ERROR)
        elif target is S.ESTOP:
            r.sup.request_estop(r.t)
        assert r.sup.state is target
        r.sup.request_estop(r.t, Reason.ESTOP_SOCKET)
        assert r.sup.state is S.ESTOP
        assert r.sup.drive_request is DriveRequest.QUICK_STOP
        r.tick(torque=5.0, offset=5.0, n=10)
        assert r.sup.state is S.ESTOP and r.sup.torque_nm == 0.0 and r.sup.offset_nm == 0.0


def test_refusals_carry_reasons() -> None:
    r = Rig()
    # no sample seen yet
    assert r.sup.request_start(0.0) is Reason.REFUSED_NO_DRIVE
    r.tick()
    assert r.sup.request_pause(r.t) is Reason.REFUSED_STATE
    assert r.sup.ack_fault(r.t) is Reason.REFUSED_NOT_LATCHED
    assert r.sup.request_stop(r.t) is None  # no-op in IDLE
    r.dtheta = r.lim.start_max_velocity_rad_s + 0.1
    r.tick()
    assert r.sup.request_start(r.t) is Reason.REFUSED_MOVING
    r.dtheta = 0.0
    r.theta = r.lim.rom_max_rad + r.lim.rom_margin_rad + 0.1
    r.tick()
    assert r.sup.request_start(r.t) is Reason.REFUSED_OUT_OF_ROM
    assert "outside" in format_reason(Reason.REFUSED_OUT_OF_ROM, r.theta, 0.0, r.sup.state)
    assert r.lim.rom_refusal(r.lim.rom_min_rad - 0.1, 0.0) is Reason.REFUSED_ROM
    assert r.lim.rom_refusal(0.0, r.lim.rom_max_rad + 0.1) is Reason.REFUSED_ROM
    assert r.lim.rom_refusal(math.nan, 0.0) is Reason.REFUSED_ROM
    assert r.lim.rom_refusal(r.lim.rom_min_rad, r.lim.rom_max_rad) is None


def test_limits_clamp_offset_magnitude_rate_and_total_torque() -> None:
    lim = SafetyLimits(
        max_ff_nm=2.0,
        max_ff_rate_nm_s=10.0,
        max_torque_nm=5.0,
        max_current_a=3.0,
        enable_ramp_s=0.0,
        saturation_fault_s=10.0,
    )  # saturated on purpose for 1 s
    r = Rig(lim)
    r.to_exercising()
    # rate: 10 Nm/s = 0.01 Nm per tick
    r.tick(offset=100.0)
    assert r.sup.offset_nm == pytest.approx(0.01)
    r.tick(offset=100.0, n=1000)
    assert r.sup.offset_nm == pytest.approx(2.0)  # magnitude
    r.tick(offset=-100.0)
    assert r.sup.offset_nm == pytest.approx(1.99)
    # total torque limit = min(5, 3 A * 1.4) = 4.2 Nm
    assert r.sup.torque_limit_nm == pytest.approx(4.2)
    r.tick(torque=50.0, offset=-100.0, n=1000)
    assert r.sup.offset_nm == pytest.approx(-2.0)
    assert r.sup.torque_nm + r.sup.offset_nm == pytest.approx(4.2)
    r.tick(torque=-50.0, offset=-2.0)  # the total command slews at max_current_slew_a_s
    slew = lim.max_current_slew_a_s * KT * DT
    assert r.sup.torque_nm + r.sup.offset_nm == pytest.approx(4.2 - slew)
    r.tick(torque=-50.0, offset=-2.0, n=5)
    assert r.sup.torque_nm + r.sup.offset_nm == pytest.approx(-4.2)
    assert r.sup.saturations > 0


def test_tracking_error_and_non_finite_command_fault() -> None:
    r = Rig()
    r.to_exercising()
    r.tick(ref=r.theta + r.lim.max_tracking_error_rad + 0.01)
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.TRACKING_ERROR
    r2 = Rig()
    r2.to_exercising()
    r2.tick(torque=math.nan)
    assert r2.sup.state is S.FAULT and r2.sup.reason is Reason.NON_FINITE_COMMAND
    assert r2.sup.torque_nm == 0.0
    r3 = Rig()
    r3.to_exercising()
    r3.tick(offset=math.inf)
    assert r3.sup.state is S.FAULT and r3.sup.reason is Reason.NON_FINITE_COMMAND


def test_zero_command_unless_powered() -> None:
    r = Rig()
    r.tick(torque=3.0, offset=3.0, n=5)
    assert r.sup.state is S.IDLE and r.sup.torque_nm == 0.0 and r.sup.offset_nm == 0.0


def test_exercise_finished_goes_holding() -> None:
    r = Rig()
    r.to_exercising()
    r.sup.exercise_finished(r.t, 3)
    assert r.sup.state is S.HOLDING
    assert "3 repetitions" in r.sup.reason_text()


def test_event_ring_overflow_is_counted() -> None:
    r = Rig()
    r.tick()
    for _ in range(200):
        r.sup.request_estop(r.t)
        r.tick()  # a fresh sample: the acknowledgement decides at once (IDLE: the drive is off)
        r.sup.ack_fault(r.t)
    ev = r.sup.drain_events()
    assert len(ev) == 256 and r.sup.events_dropped == 400 - 256


def test_per_tick_path_allocates_no_tracked_objects() -> None:
    r = Rig()
    r.to_exercising()
    sup = r.sup
    gc.collect()
    gc.disable()
    try:
        before = gc.get_count()[0]
        t = r.t
        for _ in range(5000):
            t += DT
            sup.observe(t, True, 0.2, 0.1, 1.0, DrivePhase.ENABLED, 0, 0, 0, False, True)
            sup.limit(t, 0.5, 1.0, 0.2, 0.2)
        after = gc.get_count()[0]
    finally:
        gc.enable()
    assert sup.state is S.EXERCISING
    assert after - before < 5  # gc.get_count counts container allocations


@pytest.mark.parametrize(
    "data, key",
    [
        ({"rom_min_rad": 1.0, "rom_max_rad": 0.5}, "safety.rom_max_rad"),
        ({"max_velocity_rad_s": 0}, "safety.max_velocity_rad_s"),
        ({"max_current_a": 20, "fault_current_a": 10}, "safety.fault_current_a"),
        ({"tpdo_timeout_s": "soon"}, "safety.tpdo_timeout_s"),
        ({"max_overrun_streak": 1.5}, "safety.max_overrun_streak"),
        ({"on_estimator_divergence": "ignore"}, "safety.on_estimator_divergence"),
        ({"max_ff_nm": math.nan}, "safety.max_ff_nm"),
        ({"bogus": 1}, "safety"),
    ],
)
def test_bad_safety_config_names_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        SafetyLimits.from_mapping(data, source="x.yaml")
    assert err.value.key == key
    assert "x.yaml" in str(err.value)


def test_supervisor_rejects_bad_construction() -> None:
    with pytest.raises(ConfigError):
        Supervisor(SafetyLimits(), k_t_nm_per_a=0.0, dt_s=DT)
    with pytest.raises(ConfigError):
        Supervisor(SafetyLimits(), k_t_nm_per_a=KT, dt_s=math.nan)


def test_stop_timeout_forces_ramp_out_and_ramp_relaxes_rom_and_tracking() -> None:
    r = Rig(SafetyLimits(stop_timeout_s=0.5))
    r.to_exercising()
    r.sup.request_stop(r.t)
    r.tick(torque=1.0, n=400)
    assert not r.sup.ramping_out
    r.tick(torque=1.0, n=200)
    assert r.sup.ramping_out and r.sup.warnings == 1
    # the released arm sinks below the ROM and away from the reference: not a fault now
    r.theta = r.lim.rom_min_rad - r.lim.rom_margin_rad - 0.2
    r.tick(torque=1.0, ref=0.5, n=10)
    assert r.sup.state is S.STOPPING
    # ... but the velocity watchdog still holds
    r.dtheta = -r.lim.max_velocity_rad_s - 1
    r.tick()
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.VELOCITY_EXCEEDED


def test_rom_still_enforced_while_lowering() -> None:
    r = Rig()
    r.to_exercising()
    r.sup.request_stop(r.t)
    r.theta = r.lim.rom_min_rad - r.lim.rom_margin_rad - 0.01
    r.tick()
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.ROM_EXCEEDED


def test_rest_angle_and_bad_rest() -> None:
    assert SafetyLimits().rest_angle_rad == SafetyLimits().rom_min_rad
    assert SafetyLimits(rest_rad=0.1).rest_angle_rad == 0.1
    with pytest.raises(ConfigError) as err:
        SafetyLimits(rest_rad=3.0)
    assert err.value.key == "safety.rest_rad"


def test_oscillating_pid_current_faults_and_a_steady_one_does_not() -> None:
    r = Rig()
    r.to_exercising()
    a = (r.lim.osc_current_a + 1.0) * KT
    r.tick(torque=a, n=200)  # large but steady: no reversal
    assert r.sup.state is S.EXERCISING
    sign = 1.0
    for _ in range(r.lim.osc_max_reversals + 1):
        sign = -sign
        r.tick(torque=sign * a, n=20)  # +-5 A every 20 ms: 25 Hz
        if r.sup.state is S.FAULT:
            break
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.OSCILLATION, r.sup.reason_text()
    assert r.sup.torque_nm == 0.0


def test_sustained_saturation_faults() -> None:
    r = Rig()
    r.to_exercising()
    r.tick(torque=1e3, n=int(r.lim.saturation_fault_s / DT) + 20)
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.SATURATED


def test_late_feedback_faults_while_powered() -> None:
    r = Rig()
    r.to_exercising()
    for _ in range(3):
        r.t += DT
        r.sup.observe(
            r.t,
            True,
            r.theta,
            0.0,
            0.0,
            DrivePhase.ENABLED,
            0,
            0,
            0,
            False,
            True,
            r.lim.max_feedback_lag_s + 0.002,
        )
    assert r.sup.state is S.FAULT and r.sup.reason is Reason.FEEDBACK_LATE
    assert "behind the SYNCs" in r.sup.reason_text()


def test_ack_resumes_a_holding_drive_and_recovers_an_offline_one() -> None:
    r = Rig()
    r.to_exercising()
    r.theta = 0.4
    r.tick(n=5)
    r.sup.request_estop(r.t)
    r.current = 2.0 / KT  # the drive's quick stop holds the arm with what the model gives
    r.tick(n=5)  # the drive is in QUICK_STOP, samples fresh
    assert r.sup.ack_fault(r.t, DrivePhase.QUICK_STOP) is None
    assert r.sup.state is S.ENABLING and r.sup.resuming and r.sup.drive_request is DriveRequest.RESUME
    assert r.sup.hold_rad == pytest.approx(0.4) and r.sup.offset_gain == 1.0
    r.sup.clear_request()
    r.sup.limit(r.t, 0.0, 2.0, 0.4, 0.4)  # the hold command reaches the drive at once, in full
    assert r.sup.offset_nm == pytest.approx(2.0)
    r.phase = DrivePhase.ENABLED
    r.tick()
    assert r.sup.state is S.HOLDING and r.sup.reason is Reason.RESUMED
    # offline drive (NMT pre-operational): the ack waits for it, then completes by itself
    r.sup.request_estop(r.t)
    r.fresh = False
    r.tick(n=30)
    assert r.sup.ack_fault(r.t, DrivePhase.OFFLINE) is None
    assert r.sup.state is S.ESTOP and r.sup.drive_request is DriveRequest.RECOVER
    r.sup.clear_request()
    r.fresh, r.phase = True, DrivePhase.QUICK_STOP
    r.tick()
    assert r.sup.state is S.HOLDING or r.sup.state is S.ENABLING
    # a drive that cannot hold: IDLE, and the reason says so
    r2 = Rig()
    r2.to_exercising()
    r2.phase = DrivePhase.FAULT
    r2.tick()
    assert r2.sup.state is S.FAULT
    assert r2.sup.ack_fault(r2.t, DrivePhase.FAULT) is None
    assert r2.sup.state is S.IDLE and "could not hold" in r2.sup.reason_text()


@pytest.mark.parametrize("drive_hold_nm", [3.3, 1.2])
def test_a_resumed_hold_starts_at_the_drive_s_own_holding_torque(drive_hold_nm: float) -> None:
    """drive_silent / service_stalled: the drive's quick stop holds the arm with 3.3 Nm while the
    service's model gives 2.0 Nm (the feed-forward still ramping in): the resumed hold's first
    command is the drive's 3.3 Nm, and the difference ramps out over RESUME_BIAS_S (a model
    above the drive's hold likewise). Without it the arm sagged 0.07 rad."""
    from hil.service.safety import RESUME_BIAS_S

    r = Rig()
    r.to_exercising()
    r.theta = 0.15
    r.tick(n=5)
    r.sup.request_estop(r.t)
    r.current = drive_hold_nm / KT
    r.tick(n=5)
    assert r.sup.ack_fault(r.t, DrivePhase.QUICK_STOP) is None
    r.sup.clear_request()
    r.sup.limit(r.t, 0.0, 2.0, 0.15, 0.15)
    assert r.sup.torque_nm + r.sup.offset_nm == pytest.approx(drive_hold_nm, abs=0.005)
    r.phase = DrivePhase.ENABLED
    half = int(round(0.5 * RESUME_BIAS_S / DT))
    r.tick(0.0, 2.0, 0.15, n=half)  # each tick: the observation, then the limited command
    assert r.sup.state is S.HOLDING
    assert r.sup.offset_nm == pytest.approx(2.0 + 0.5 * (drive_hold_nm - 2.0), abs=0.01)
    r.tick(0.0, 2.0, 0.15, n=half + 5)
    assert r.sup.offset_nm == pytest.approx(2.0, abs=1e-9)


def test_a_compliant_yield_may_brake_beyond_the_exercise_envelope_but_not_the_hard_clamp() -> None:
    """While yielding in HOLDING, the clamp is the exercise's envelope + the yield's budget (an
    extensor spasm pulls the arm down with gravity), at most max_current_a k_t; otherwise (and
    after the yield, or when exercising) the envelope."""
    lim = SafetyLimits(max_torque_nm=20.0, max_current_a=5.0, enable_ramp_s=0.0, saturation_fault_s=10.0)
    r = Rig(lim)
    env_nm = r.sup.set_current_envelope(2.0) * KT  # 1.25 x 2 A = 2.5 A: 3.5 Nm
    r.to_exercising()
    assert r.sup.request_pause(r.t) is None and r.sup.state is S.HOLDING

    def total(n: int = 200) -> float:
        r.tick(torque=50.0, n=n)  # slewed up to the clamp, whichever it is
        return r.sup.torque_nm + r.sup.offset_nm

    assert total() == pytest.approx(env_nm)
    r.sup.begin_yield(2.0)
    assert total() == pytest.approx(env_nm + 2.0)
    r.sup.begin_yield(100.0)  # never beyond max_current_a k_t = 7 Nm
    assert total() == pytest.approx(5.0 * KT)
    r.sup.end_yield()
    assert total() == pytest.approx(env_nm)
    r.sup.begin_yield(math.nan)  # a bad budget adds nothing
    assert total() == pytest.approx(env_nm)
    r.sup.begin_yield(2.0)
    assert r.sup.request_start(r.t) is None and r.sup.state is S.EXERCISING
    assert total() == pytest.approx(env_nm), "the budget is the compliant hold's only"
