"""The tick's one exception policy (issue 24): an exception out of any stage ends in the defined
safe state (FAULT: zero command, the drive's quick stop holding the arm), the control socket keeps
answering, and the clinician can acknowledge and lower the arm. A drive request that fails
surfaces as a FAULT.

Judged on the simulated arm's TRUE motion (the plant the simulated drive integrates), in lockstep:
the in-process service and simulated drive on a virtual bus, the tick driven by hand.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from rigs import open_and_start, service_config

import hil.service.hilservice as hs
from hil.errors import InitializationError
from hil.service.control_client import ControlClient
from hil.service.hilservice import HilService
from hil.service.safety import DriveRequest, Reason
from hil.service.safety import SupervisorState as S

STAGES = (
    "clock",
    "drive_state",
    "state_filter",
    "observer",
    "estimate",
    "feedforward",
    "supervise",
    "reference",
    "pid_torque",
    "command_out",
    "record",
    "control",
)
HELD_MAX_RAD = 0.1  # docs/hazards.md: unplanned displacement after a fault
STILL_RAD_S = 0.02


class Injected(RuntimeError):
    """The injected failure (a bug in a stage)."""


def _stage_class(name: str) -> type | None:
    """The stage object's class the service composes under ``name`` (its ``name`` attribute)."""
    for v in vars(hs).values():
        if isinstance(v, type) and "update" in vars(v) and getattr(v, "name", None) == name:
            return v
    return None


class Inject:
    """Replaces stage ``name`` (a stage object's ``update``, or a stage function in the service
    module): raises ``times`` times once armed."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, name: str, times: int | None = 1) -> None:
        self.armed = False
        self.left = times
        self.raised = 0

        def fire() -> None:
            if self.armed and (self.left is None or self.left > 0):
                if self.left is not None:
                    self.left -= 1
                self.raised += 1
                raise Injected(f"injected into {name}")

        cls = _stage_class(name)
        if cls is not None:
            orig_update = cls.update

            def update(self: Any, fr: Any) -> None:  # named self: the service names the stage from it
                fire()
                orig_update(self, fr)

            monkeypatch.setattr(cls, "update", update)
            return
        orig = getattr(hs, name)

        def stage(svc: Any, fr: Any) -> None:
            fire()
            orig(svc, fr)

        stage.__code__ = stage.__code__.replace(co_name=name, co_qualname=name)  # as the service names it
        monkeypatch.setattr(hs, name, stage)


class Arm:
    """Tick the service and follow the true arm."""

    def __init__(self, svc: HilService, sim: Any) -> None:
        self.svc, self.plant = svc, sim.drive.plant
        self.reset()

    def reset(self) -> None:
        self.theta0 = self.plant.theta_rad
        self.lo = self.hi = self.theta0
        self.v_max = 0.0

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.svc.step()
            th = self.plant.theta_rad
            self.lo, self.hi = min(self.lo, th), max(self.hi, th)
            self.v_max = max(self.v_max, abs(self.plant.dtheta_rad_s))

    def until(self, cond: Any, limit: int = 20000) -> None:
        for _ in range(limit):
            self.tick()
            if cond():
                return
        raise AssertionError(
            f"not reached in {limit} ticks: {self.svc.sup.state} {self.svc.sup.reason_text()}"
        )

    @property
    def excursion(self) -> float:
        return max(self.hi - self.theta0, self.theta0 - self.lo)


def _request(arm: Arm, client: ControlClient, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    """Send over the socket and tick until the reply comes (the tick answers commands)."""
    cid = client.send(cmd, args)
    for _ in range(2000):
        arm.tick()
        while True:
            m = client.recv(timeout_s=0.002)
            if m is None:
                break
            if m.get("type") == "reply" and m.get("id") == cid:
                return m
    raise AssertionError(f"no reply to {cmd}")


def _rig(tmp_path: Path, virtual_channel: str) -> HilService:
    sock = tmp_path / "control.sock"
    cfg = service_config(
        virtual_channel,
        tmp_path,
        record=False,
        control={"enabled": True, "socket_path": str(sock)},
        safety={"stop_speed_rad_s": 0.5},
    )
    return HilService(cfg, install_signal_handlers=False)


def _mid_swing(arm: Arm) -> None:
    svc = arm.svc
    arm.until(lambda: svc.sup.state is S.EXERCISING and svc.runner.on_trajectory)
    arm.tick(700)  # past the top, moving down at speed


@pytest.mark.parametrize("stage", STAGES)
def test_an_exception_in_a_stage_holds_the_arm_keeps_the_socket_and_lets_it_be_lowered(
    sim: Any, virtual_channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stage: str
) -> None:
    inj = Inject(monkeypatch, stage)
    svc = _rig(tmp_path, virtual_channel)
    try:
        open_and_start(svc)
        arm = Arm(svc, sim)
        _mid_swing(arm)
        arm.reset()
        inj.armed = True
        arm.tick(400)
        assert inj.raised == 1
        assert svc.sup.state is S.FAULT and svc.sup.reason is Reason.TICK_EXCEPTION, svc.sup.reason_text()
        assert svc.tick_exceptions == 1 and svc.tick_exception_stage == stage
        assert f"tick stage {stage}" in svc.last_error and "Injected" in svc.last_error
        # held by the drive's quick stop: still, and not far from where the fault found it
        assert abs(arm.plant.dtheta_rad_s) < STILL_RAD_S, arm.plant.dtheta_rad_s
        assert arm.excursion < HELD_MAX_RAD, arm.excursion
        held_at = arm.plant.theta_rad
        with ControlClient(svc.control.path, timeout_s=2.0) as c:
            status = _request(arm, c, "get_status")
            assert status["ok"], status
            reply = _request(arm, c, "ack_fault")
            assert reply["ok"], reply
            arm.until(lambda: svc.sup.state is S.HOLDING)
            assert abs(arm.plant.theta_rad - held_at) < 0.02
            reply = _request(arm, c, "stop_exercise")
            assert reply["ok"], reply
            arm.reset()
            arm.until(lambda: svc.sup.state is S.IDLE, limit=30000)
        rest = svc.cfg.safety.rest_angle_rad
        assert abs(arm.plant.theta_rad - rest) < 0.05, (arm.plant.theta_rad, rest)
        assert arm.v_max < 1.875 * 0.5 + 0.1, arm.v_max  # the controlled lowering, not a fall
    finally:
        svc.close()


def test_a_stage_failing_on_every_tick_keeps_the_arm_held_and_the_socket_answering(
    sim: Any, virtual_channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    inj = Inject(monkeypatch, "observer", times=None)
    svc = _rig(tmp_path, virtual_channel)
    try:
        open_and_start(svc)
        arm = Arm(svc, sim)
        _mid_swing(arm)
        arm.reset()
        inj.armed = True
        arm.tick(500)
        assert svc.sup.state is S.FAULT and svc.tick_exceptions == 500
        assert abs(arm.plant.dtheta_rad_s) < STILL_RAD_S and arm.excursion < HELD_MAX_RAD, arm.excursion
        with ControlClient(svc.control.path, timeout_s=2.0) as c:
            status = _request(arm, c, "get_status")
            assert status["ok"], status
            assert _request(arm, c, "estop")["ok"]
        assert abs(arm.plant.dtheta_rad_s) < STILL_RAD_S and arm.excursion < HELD_MAX_RAD
    finally:
        svc.close()


def test_a_failed_drive_request_surfaces_as_a_fault(
    sim: Any, virtual_channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = _rig(tmp_path, virtual_channel)
    try:
        open_and_start(svc)
        arm = Arm(svc, sim)
        arm.until(lambda: svc.sup.state is S.HOLDING)
        d = svc.drive

        def refuse() -> None:
            raise InitializationError("SDO abort 0x08000022 (injected)")

        monkeypatch.setattr(d, "request_resume_hold", refuse)
        svc.execute("estop")
        arm.tick(50)
        assert svc.sup.state is S.ESTOP
        ok, why, _ = svc.execute("ack_fault")
        assert ok, why
        arm.tick(5)
        assert svc.request_failures == 1 and "RESUME failed" in svc.last_error
        assert svc.sup.state is S.FAULT and svc.sup.reason is Reason.DRIVE_REQUEST_FAILED
        assert svc.sup.drive_request is DriveRequest.NONE  # its quick stop was performed
        arm.reset()
        arm.tick(300)
        assert arm.excursion < HELD_MAX_RAD and abs(arm.plant.dtheta_rad_s) < STILL_RAD_S
    finally:
        svc.close()


def test_a_command_that_raises_is_answered_then_faults(
    sim: Any, virtual_channel: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = _rig(tmp_path, virtual_channel)
    try:
        open_and_start(svc)
        arm = Arm(svc, sim)
        arm.until(lambda: svc.sup.state is S.HOLDING)
        orig = svc._dispatch

        def dispatch(name: str, args: dict[str, Any], t: float) -> Any:
            if name == "set_support":
                raise ZeroDivisionError("injected")
            return orig(name, args, t)

        monkeypatch.setattr(svc, "_dispatch", dispatch)
        with ControlClient(svc.control.path, timeout_s=2.0) as c:
            reply = _request(arm, c, "set_support", {"level": 0.5})
            assert not reply["ok"] and "internal error: ZeroDivisionError" in reply["reason"], reply
            arm.tick(5)
            assert svc.sup.state is S.FAULT and svc.tick_exception_stage == "control"
            assert _request(arm, c, "get_status")["ok"]
    finally:
        svc.close()
