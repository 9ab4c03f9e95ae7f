"""The service tick in-process against the real simulated drive on a virtual bus (lockstep).

Everything here is the real code path: Cia402Drive <-> python-can virtual bus <-> SimDrive
(EPOS4 object dictionary, CiA 402, plant physics); only the bus is in-process.
"""

from __future__ import annotations

import gc
import math
from pathlib import Path
from typing import Any

import pytest
from rigs import open_and_start, run_ticks, service_config

from hil.errors import OperationError
from hil.service.hilservice import ExerciseRunner, HilService, LoweringMove
from hil.service.safety import Reason
from hil.service.safety import SupervisorState as S

TRUTH_J = 0.0325
TRUTH_G = 2.6736


def test_passive_exercise_estimates_within_3_percent_and_feedforward(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    # the reference regressor: the paper's estimators are consistent only on it (issue 11 made the
    # measured one the default; tests/test_estimation_service.py covers that)
    svc = HilService(
        service_config(virtual_channel, tmp_path, estimators={"regressor": "reference"}),
        duration_s=10.0,
        install_signal_handlers=False,
    )
    try:
        svc.open()
        summary = svc.run()
    finally:
        svc.close()
    assert summary["final_state"] == "idle", summary["final_reason"]
    for name, e in summary["estimates"].items():
        assert not e["diverged"], name
        assert abs(e["j_h"] - TRUTH_J) / TRUTH_J < 0.03, (name, e)
        assert abs(e["g_h"] - TRUTH_G) / TRUTH_G < 0.03, (name, e)
    ff = summary["feedforward"]
    assert ff["active_s"] > 5.0 and ff["ever_trusted"]
    assert abs(ff["max_nm"] - TRUTH_G) < 0.05 * TRUTH_G
    path = [(t["from"], t["to"]) for t in summary["transitions"]]
    assert path == [
        ("idle", "enabling"),
        ("enabling", "holding"),
        ("holding", "exercising"),
        ("exercising", "stopping"),
        ("stopping", "idle"),
    ]
    assert summary["loop"]["mode"] == "lockstep" and summary["loop"]["ticks"] > 10000
    lp = summary["loop"]  # the parts of "missed": in lockstep there is no deadline to miss
    assert (lp["missed"], lp["late"], lp["overruns"], lp["skipped"]) == (0, 0, 0, 0)
    assert summary["tick_errors"] == 0 and summary["tpdo_missing"] == 0
    # the session file is readable and holds every tick
    from hil.service.telemetry import read_session

    sess = read_session(summary["session_file"])
    assert len(sess.records) == summary["loop"]["ticks"]
    assert sess.header.metadata["estimators"][0]["name"] == "rls"
    # the arm was lowered to the rest angle under control before release
    assert sim.drive.plant.theta_rad < -0.3


@pytest.mark.multiprocess
def test_tick_retains_no_gc_tracked_objects(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The gen-0 count over 3000 ticks of the whole tick (drive I/O, estimation, control,
    supervisor, telemetry ring), the simulated drive in its own process.

    gc.get_count()[0] rises on each allocation of a gc-tracked container and falls on each
    deallocation: this measures containers *retained* across ticks (what would feed a collection
    pass), not what a tick allocates. tests/test_tick_allocation.py measures allocation."""
    import json
    import random

    import yaml

    monkeypatch.setenv("CAN_CONFIG", json.dumps({"port": random.randrange(20000, 60000)}))
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text(yaml.safe_dump({"sim": {"theta0_rad": -0.7, "theta_min_rad": -0.7}}), encoding="utf-8")
    sim_factory("udp_multicast", mcast_group, config=sim_cfg, lockstep=True)
    cfg = service_config(
        "unused",
        tmp_path,
        bus={"interface": "udp_multicast", "channel": mcast_group},
        telemetry={"record": False},
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 2000)
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        gc.collect()
        gc.disable()
        try:
            before = gc.get_count()[0]
            run_ticks(svc, 3000)
            grown = gc.get_count()[0] - before
        finally:
            gc.enable()
        assert svc.sup.state is S.EXERCISING
        assert svc.est_updates > 3000
    finally:
        svc.close()
    # one container per tick would be 3000; the drive's heartbeat bookkeeping makes a few
    assert grown < 100, grown


def test_commands_pause_resume_stop_estop_ack(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 1500)
        assert svc.sup.state is S.EXERCISING
        ok, reason, _ = svc.execute("set_exercise", {"amplitude_rad": 0.2})
        assert not ok and "while it runs" in reason
        ok, _, data = svc.execute("set_support", {"level": 0.5})
        assert ok and data == {"support_level": 0.5}
        ok, _, _ = svc.execute("pause_exercise")
        assert ok and svc.sup.state is S.HOLDING and svc.runner.paused
        run_ticks(svc, 800)
        assert svc.runner.rate == 0.0 and abs(svc.dtheta_ref_rad_s) < 1e-9  # slowed to rest, smoothly
        tau = svc.runner.tau_s
        ok, _, _ = svc.execute("start_exercise")
        assert ok and svc.sup.state is S.EXERCISING
        run_ticks(svc, 800)
        assert svc.runner.tau_s > tau  # resumed where it paused
        ok, _, _ = svc.execute("stop_exercise")
        assert ok and svc.sup.state is S.HOLDING
        run_ticks(svc, 800)
        assert not svc.runner.active
        # the exercise is stopped: now set_exercise is accepted, out-of-ROM is refused with a reason
        ok, reason, _ = svc.execute("set_exercise", {"amplitude_rad": 1.2, "centre_rad": 0.3})
        assert not ok and "range of motion" in reason
        ok, _, data = svc.execute("set_exercise", {"amplitude_rad": 0.2, "repetitions": 3})
        assert ok and data["exercise"]["amplitude_rad"] == 0.2
        ok, reason, _ = svc.execute("ack_fault")
        assert not ok and "nothing to acknowledge" in reason
        ok, _, _ = svc.execute("estop")
        assert ok and svc.sup.state is S.ESTOP
        run_ticks(svc, 50)
        assert svc.torque_nm == 0.0 and svc.offset_nm == 0.0
        ok, reason, _ = svc.execute("start_exercise")
        assert not ok and "latched" in reason
        # acknowledged while the drive's quick stop holds the arm: back to HOLDING where it is
        # (issue 9; it used to go IDLE and disable the drive, dropping the arm)
        theta_held = sim.drive.plant.theta_rad
        ok, reason, _ = svc.execute("ack_fault")
        assert ok and svc.sup.state is S.ENABLING and "resuming the hold" in reason, reason
        run_ticks(svc, 100)
        assert svc.sup.state is S.HOLDING, svc.sup.reason_text()
        assert abs(sim.drive.plant.theta_rad - theta_held) < 0.01
        ok, reason, _ = svc.execute("start_exercise")
        assert ok, reason
        run_ticks(svc, 300)
        assert svc.sup.state is S.EXERCISING
        assert svc.runner.traj.amplitude_rad == 0.2  # the new exercise
    finally:
        svc.close()


def test_snapshot_names_the_feedforward_estimator_and_the_rom_achieved(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    svc = HilService(
        service_config(virtual_channel, tmp_path, exercise={"ramp_s": 0.5}), install_signal_handlers=False
    )
    try:
        open_and_start(svc)
        snap = svc.snapshot()
        assert snap["ff_estimator"] == svc.ff_estimator.name and snap["ff_estimator"] in snap["estimates"]
        assert snap["exercise"]["rom_achieved_min_rad"] is None  # no exercise yet
        assert snap["exercise"]["autostart_pending"] is True
        for _ in range(200):
            run_ticks(svc, 50)
            if svc.sup.state is S.EXERCISING:
                break
        assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
        assert svc.snapshot()["exercise"]["autostart_pending"] is False
        run_ticks(svc, 10)  # the blend from the rest angle (-0.7 rad) is not part of the exercise's ROM
        assert not svc.runner.on_trajectory and svc.snapshot()["exercise"]["rom_achieved_min_rad"] is None
        run_ticks(svc, 5000)  # more than two 2 s periods at full amplitude
        ex = svc.snapshot()["exercise"]
        lo, hi = ex["rom_achieved_min_rad"], ex["rom_achieved_max_rad"]
        # the arm tracks centre 0.3 +- amplitude 0.4 rad: it reached both ends, within 10 mrad
        assert lo == pytest.approx(0.3 - 0.4, abs=0.01) and hi == pytest.approx(0.3 + 0.4, abs=0.01)
        ok, _, _ = svc.execute("stop_exercise")
        assert ok
        run_ticks(svc, 2000)
        ex = svc.snapshot()["exercise"]
        assert (ex["rom_achieved_min_rad"], ex["rom_achieved_max_rad"]) == (lo, hi)  # the last exercise's
    finally:
        svc.close()


def test_stop_in_holding_lowers_then_releases(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 500)
        svc.execute("stop_exercise")
        run_ticks(svc, 800)
        ok, _, _ = svc.execute("stop_exercise")  # in HOLDING: orderly power-down
        assert ok and svc.sup.state is S.STOPPING
        rest = svc.cfg.safety.rest_angle_rad
        refs = []
        for _ in range(8000):
            run_ticks(svc, 1)
            if svc.sup.state is S.IDLE:
                break
            refs.append(svc.theta_ref_rad)
        assert svc.sup.state is S.IDLE, svc.sup.reason_text()
        # the reference went down smoothly to the rest angle (no step bigger than a slow move)
        assert min(refs) == pytest.approx(rest, abs=1e-6)
        assert max(abs(b - a) for a, b in zip(refs, refs[1:], strict=False)) < 0.002
    finally:
        svc.close()


def test_diverging_feedforward_estimator_never_reaches_the_feedforward(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    # ADALINE whose learning rate grows past LMS stability (alpha_f > 1): it diverges mid-exercise.
    cfg = service_config(
        virtual_channel,
        tmp_path,
        feedforward={"estimator": "adaline"},
        estimators={"params": {"adaline": {"alpha_i": 0.03, "alpha_f": 3.0, "t_max_s": 4.0}}},
    )
    svc = HilService(cfg, duration_s=10.0, install_signal_handlers=False)
    try:
        svc.open()
        summary = svc.run()
    finally:
        svc.close()
    assert summary["estimates"]["adaline"]["diverged"]
    assert not summary["estimates"]["rls"]["diverged"]
    reasons = [t["reason"] for t in summary["transitions"]]
    assert any("diverged" in r for r in reasons), reasons
    assert summary["feedforward"]["status"].startswith("estimator diverged")
    # whatever the runaway estimate reached, the feed-forward never followed it
    assert summary["feedforward"]["max_nm"] <= 1.05 * TRUTH_G
    assert summary["final_state"] == "idle"


def test_session_seeds_estimators_and_records(sim: Any, virtual_channel: str, tmp_path: Path) -> None:
    from hil.patients.store import PatientStore, default_patient_root

    cfg = service_config(virtual_channel, tmp_path, exercise={"autostart": False})
    store = PatientStore(default_patient_root(cfg.telemetry.data_dir))
    store.record_session(
        "pat-001",
        j_h_kgm2=0.04,
        g_h_nm=2.5,
        var_j_h=1e-6,
        var_g_h=1e-4,
        started_at="2026-01-01T00:00:00+00:00",
        ended_at="2026-01-01T00:10:00+00:00",
        session_file="",
        estimator="rls",
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 20)
        ok, reason, _ = svc.execute(
            "start_session", {"patient_id": "pat-001", "confirm_patient_id": "pat-001"}
        )
        assert ok, reason
        assert all((e.j_h_kgm2, e.g_h_nm) == (0.04, 2.5) for e in svc.estimators)
        ok, reason, _ = svc.execute("start_session", {"patient_id": "pat-002"})
        assert not ok and "end it first" in reason
        svc.execute("start_exercise")
        run_ticks(svc, 4000)
        ok, _, rec = svc.execute("end_session")
        assert ok and rec["recorded"] is True
        ok, reason, _ = svc.execute("end_session")
        assert not ok and "no session" in reason
    finally:
        svc.close()
    hist = store.history("pat-001")
    assert len(hist) == 2 and abs(hist[-1].g_h_nm - TRUTH_G) < 0.2


def test_drive_silence_faults_at_the_first_missing_sample_in_lockstep(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    cfg = service_config(virtual_channel, tmp_path, service={"lockstep_timeout_s": 0.2})
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        run_ticks(svc, 1000)
        assert svc.sup.state is S.EXERCISING
        sim.drive.set_silent(None)  # the drive stops transmitting for ever
        ticks = 0
        while svc.sup.state is not S.FAULT and ticks < 10:
            run_ticks(svc, 1)
            ticks += 1
        assert svc.sup.state is S.FAULT and svc.sup.reason is Reason.TPDO_TIMEOUT
        assert ticks <= 2  # lockstep: the first SYNC left unanswered (a TPDO already queued may come first)
        assert "no TPDO" in svc.sup.reason_text()
        assert svc.torque_nm == 0.0 and svc.offset_nm == 0.0
        run_ticks(svc, 3)
        assert svc._done and "stopped answering" in svc.last_error  # a lockstep run without its drive ends
    finally:
        svc.close()


@pytest.mark.multiprocess
def test_step_runs_exactly_n_ticks_and_refuses_a_closed_service(
    sim: Any, virtual_channel: str, tmp_path: Path
) -> None:
    svc = HilService(service_config(virtual_channel, tmp_path), install_signal_handlers=False)
    with pytest.raises(OperationError, match="before open"):
        svc.step()
    assert svc.loop.stats.ticks == 0 and svc.t_s == 0.0
    try:
        svc.open()
        svc.sup.reset(0.0)
        svc.step(250)
        assert svc.loop.stats.ticks == 250 and svc.loop.tick_index == 249  # k = 0, 1, ..., n - 1
        assert svc.t_s == pytest.approx(250 * svc.dt_s)  # lockstep: time is the tick count
        svc.step()
        assert svc.loop.stats.ticks == 251 and svc.t_s == pytest.approx(251 * svc.dt_s)
        svc.step(0)
        assert svc.loop.stats.ticks == 251
        assert svc.sup.state is not S.IDLE  # the ticks ran the supervisor: autostart left IDLE
    finally:
        svc.close()


def test_exercise_runner_and_lowering_are_smooth() -> None:
    from hil.core.controller import PassiveRomTrajectory

    run = ExerciseRunner(PassiveRomTrajectory(0.4, 2.0, 0.3, 1.0, 2), 0.5)
    run.begin(PassiveRomTrajectory(0.4, 2.0, 0.3, 1.0, 2), -0.7, 0.5)
    prev = (run.theta_ref_rad, run.dtheta_ref_rad_s)
    assert prev == (-0.7, 0.0)
    worst_dv = 0.0
    for k in range(9000):  # the 2 s blend from rest, 2 x 2 s repetitions, the 1 s pause and its ramps
        if k == 2500:
            run.pause()
        if k == 3500:
            run.resume()
        run.step(0.001)
        worst_dv = max(worst_dv, abs(run.dtheta_ref_rad_s - prev[1]))
        assert abs(run.theta_ref_rad - prev[0]) < 0.003
        prev = (run.theta_ref_rad, run.dtheta_ref_rad_s)
        if run.done:
            break
    assert run.done and worst_dv < 0.01
    mv = LoweringMove()
    mv.begin(0.5, -0.6, 0.5)
    assert mv.duration_s == pytest.approx(2.2)
    while not mv.done:
        mv.step(0.001)
    assert mv.theta_ref_rad == pytest.approx(-0.6) and mv.dtheta_ref_rad_s == pytest.approx(0.0, abs=1e-9)
    assert math.isfinite(mv.ddtheta_ref_rad_s2)


@pytest.mark.multiprocess
def test_bus_port_and_can_trace_end_to_end(
    sim_factory: Any, mcast_group: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``bus.port`` alone (no CAN_CONFIG) puts the service, the sim drive in its own process and
    the ``telemetry.can_trace`` logger on a private UDP port: they work together, a socket on the
    same group at python-can's default port hears none of it, and the trace holds the SDO set-up
    and the cyclic frames."""
    import random

    import can
    import yaml

    monkeypatch.delenv("CAN_CONFIG", raising=False)
    port = random.randrange(20000, 60000)
    bus = {"interface": "udp_multicast", "channel": mcast_group, "port": port}
    sim_cfg = tmp_path / "sim.yaml"
    sim_cfg.write_text(
        yaml.safe_dump({"bus": bus, "sim": {"theta0_rad": -0.7, "theta_min_rad": -0.7}}), encoding="utf-8"
    )
    decoy = can.Bus(interface="udp_multicast", channel=mcast_group, receive_own_messages=False)  # port 43113
    trace = tmp_path / "trace" / "wire.asc"
    try:
        sim_factory("udp_multicast", mcast_group, config=sim_cfg, lockstep=True)
        cfg = service_config(
            "unused", tmp_path, bus=bus, telemetry={"record": False, "can_trace": str(trace)}
        )
        svc = HilService(cfg, install_signal_handlers=False)
        try:
            open_and_start(svc)
            run_ticks(svc, 1500)
            assert svc.sup.state is S.EXERCISING, svc.sup.reason_text()
            assert svc.summary()["can_trace_file"] == str(trace)
        finally:
            svc.close()
        heard = 0
        while decoy.recv(0.2) is not None:
            heard += 1
        assert heard == 0, "frames reached python-can's default port: bus.port was not used"
    finally:
        decoy.shutdown()
    ids: dict[int, int] = {}
    for msg in can.ASCReader(str(trace)):
        ids[msg.arbitration_id] = ids.get(msg.arbitration_id, 0) + 1
    assert ids.get(0x601, 0) > 5 and ids.get(0x581, 0) > 5  # SDO set-up, both directions
    # the logger is a process of its own on a UDP bus: under load the kernel may drop a datagram
    # for it, so the cyclic frames are counted to within 2 % of the 1500+ cycles
    assert ids.get(0x080, 0) >= 1470 and ids.get(0x201, 0) >= 1470 and ids.get(0x181, 0) >= 1470
    # a trace is never overwritten
    svc = HilService(cfg, install_signal_handlers=False)
    with pytest.raises(Exception, match="never overwritten"):
        svc.open()


@pytest.mark.realtime
def test_a_stall_inside_a_tick_pauses_the_estimators_from_the_late_sync(
    sim_factory: Any, virtual_channel: str, tmp_path: Path
) -> None:
    """Real time: a tick that stalls before its SYNC goes out sends that SYNC off its period.
    The estimators pause from the SYNC's *send* time, so none of the samples after it (whose
    answer may come a tick or more later) reach them within the pause."""
    import time as _time

    sim_factory("virtual", virtual_channel, lockstep=False, theta0_rad=-0.7, theta_min_rad=-0.7)
    # watchdogs wide enough that the injected 40 ms stall plus one of the VM's own cannot fault it
    cfg = service_config(
        virtual_channel,
        tmp_path,
        loop={"mode": "realtime"},
        telemetry={"record": False},
        safety={
            "tpdo_timeout_s": 0.5,
            "max_overrun_streak": 1000,
            # this test is about the estimators' pause, not the feedback watchdogs
            # (this VM under load trips them without any fault): as wide as main's
            "stale_feedback_s": 0.5,
            "max_feedback_lag_s": 0.5,
            "osc_current_a": 20.0,
            "plausibility_check": False,
        },
    )
    svc = HilService(cfg, install_signal_handlers=False)
    try:
        open_and_start(svc)
        for _ in range(100):
            run_ticks(svc, 50)
            if svc.sup.state is S.EXERCISING and svc.est_updates > 200:
                break
        assert svc.sup.state is S.EXERCISING and svc.est_updates > 200, svc.sup.reason_text()
        drive = svc.drive
        real_send = drive.send_sync
        stalled = []

        def stall_once() -> None:
            if not stalled:
                stalled.append(_time.perf_counter_ns())
                _time.sleep(0.04)  # the process stalls 40 ms between computing and sending
            real_send()

        before = svc.irregular_syncs
        drive.send_sync = stall_once
        svc.step()
        t_stalled = svc.t_s
        drive.send_sync = real_send
        assert svc.irregular_syncs == before + 1
        # the pause runs from the late SYNC's send, 40 ms after the tick's deadline
        assert svc.holdoff.until_s >= t_stalled + 0.04 + cfg.estimators.gap_holdoff_s - 0.002
        updates = svc.est_updates
        while svc.t_s < t_stalled + 0.04 + cfg.estimators.gap_holdoff_s - 0.002:
            run_ticks(svc, 1)
        assert svc.est_updates == updates, "samples within the pause reached the estimators"
        run_ticks(svc, 200)
        assert svc.est_updates > updates  # and estimation resumes afterwards
    finally:
        svc.close()
