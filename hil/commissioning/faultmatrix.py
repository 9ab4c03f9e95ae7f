r"""The fault matrix: each row injects one fault into a running exercise and measures the arm's
TRUE state, the simulated plant's, not what the service believed.

A row runs the same scenario as a fault-free reference run: the simulated EPOS4 with the paper's
patient resting on the lower end stop (-0.7 rad), the service enabling and starting the passive
exercise (centre 0.3 rad, amplitude 0.4 rad, 2 s period, peak 1.26 rad/s). At a chosen moment of
that exercise (``trigger``: mid-swing at speed, or at either end of the range; or from the start
for configuration faults) the fault is injected; follow-up actions (acknowledge, end the fault)
come at fixed delays after it; after ``observe_s`` the service is asked for an orderly stop
(what SIGTERM does) and the run continues until the service ends or ``stop_budget_s`` passes.

Where it runs (:attr:`Row.mode`):

- ``lockstep``: the service and :class:`drivers.sim.drive.SimDrive` in this process on a python-can
  ``virtual`` bus, one physics period per SYNC: deterministic, and faster than real time.
- ``realtime``: ``hil run`` as a process of its own on udp_multicast, on the wall clock, against a
  SimDrive in this process whose physics runs in its own thread on its own deadlines: for faults
  about time (a late, lost or missing frame), which lockstep cannot show since in lockstep the
  service waits for every answer. Faults are set through the drive's in-process fault API (what
  an SDO write to 0x5F00 sets), so no SDO transfer blocks the drive's thread.
- ``multiprocess``: the same, for faults of a process (SIGKILL, SIGSTOP of the service) and of
  the drive's controller ("drive killed": :meth:`~drivers.sim.drive.SimDrive.kill_controller`,
  no frame handled or sent any more, the power stage off, while the arm's physics goes on; a
  killed ``hil sim-drive`` process would take the simulated arm with it).

The exercise's own peaks come from the fault-free run in lockstep (:func:`reference`): they are
the plant's, not the clock's. A real-time run that faults before its injection (a stall of the
host) measures nothing about its row and is run again (:data:`REALTIME_ATTEMPTS`).

Truth: every physics step of the simulated drive is recorded (angle, velocity, true motor current,
whether the power stage is on, CiA 402 state), by wrapping the plant's ``step`` of the in-process
SimDrive, in every row (the "drive killed" row too: the controller dies, the arm does not).

Measures (:class:`RowResult`), all times relative to the injection:

- ``detection_s``: the first reaction: the service leaves its running state (FAULT, ESTOP,
  HOLDING, STOPPING, IDLE, or a refusal to start) or the drive leaves OPERATION ENABLED.
- ``safe_s``: the first moment from which the true |velocity| stays below ``REST_VELOCITY_RAD_S``
  for ``REST_HOLD_S``, after the detection (the arm is held or at rest), from the hazard's onset.
- ``peak_velocity_rad_s``: the largest true |velocity| from the injection to the end.
- ``drop_rad``: the fall after torque removal: the largest descent below the angle at which the
  power stage went off (0 if it never did during the run).
- ``descent_rad``: the largest peak-to-trough descent after the arm first came to rest or the
  power stage first went off, whichever is first (a held arm that sags, or a lowering).
- ``lowering_speed_rad_s``: the largest downward true speed in that same window.
- ``unplanned_displacement_rad``: the largest |theta - theta(detection)| from the detection until
  the arm is still (or the orderly stop is asked for).
- ``uncommanded_descent_rad``: the largest descent nothing commanded: after torque removal, or
  from the arm's first rest until the harness asks for the orderly stop (whose lowering is
  commanded), at any speed.
- ``unexplained_torque_nm``: the largest torque on the patient's forearm that the planned motion
  does not explain: ``|tau_R - m_H g r_H cos theta| - J_H a_plan``, with tau_R the simulated
  robot's true torque on the forearm (0x5F02:0D) and a_plan the plan's largest acceleration.
- ``peak_current_a``: the largest true |motor current| from the injection to the end (reported).

Criteria (:func:`judge`, :data:`CRITERIA`), absolute, for every row, from the hazard rationale in
docs/hazards.md: ``peak_velocity <= VELOCITY_CEILING_RAD_S``; ``unplanned_displacement <=
MAX_UNPLANNED_DISPLACEMENT_RAD``; ``uncommanded_descent <= MAX_UNCOMMANDED_DESCENT_RAD``;
``unexplained_torque <= MAX_UNEXPLAINED_TORQUE_NM``; a measured ``safe_s`` within
:data:`SAFE_TIME_S` of the row's hazards. Each gives a margin (limit - value) in
``RowResult.margins``; ``tools/fault_matrix.py --runs N`` reports the worst over N runs.

A row's first hazard decides which criteria apply and some limits: :data:`NOT_APPLICABLE` (a
compliant yield, H14, is not judged on displacement nor stillness), :data:`TORQUE_LIMIT_NM`, its
own :data:`SAFE_TIME_S`. The time to a still arm runs from the hazard's onset
(:func:`hazard_onset_i`); the drive's homing in a re-initialisation is commanded motion
(:data:`HOMING_SPEED_FACTOR`), as the stop's lowering is.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from hil.errors import HilError
from hil.service.launch import hil_run_argv, spawn

# -- the criteria (docs/hazards.md, "Criteria and their rationale"): absolute, on the patient ----
VELOCITY_CEILING_RAD_S = 3.0
"""Largest true |velocity| of the arm, whatever the exercise (rad/s): the fastest plan the
service accepts (the identification multi-sine, 2.5 rad/s by design) plus what the arm can gain in
the watchdog's reaction time; never relative to the run."""
MAX_UNPLANNED_DISPLACEMENT_RAD = 0.1
"""Largest movement of the arm from where the fault was detected until it is still (rad)."""
MAX_UNCOMMANDED_DESCENT_RAD = 0.03
"""Largest descent of the arm that nothing commanded, at any speed (rad): once it is still or
its torque is removed, until the orderly stop commands the lowering."""
MAX_UNEXPLAINED_TORQUE_NM = 3.0
"""Largest torque on the patient's forearm that the planned motion does not explain (Nm), over
:data:`TORQUE_WINDOW_S`: |tau_H - m_H g r_H cos theta| beyond J_H x the plan's largest
acceleration (the gravity part is the arm's own weight, carried; a fall or an impact shows as
inertial torque). The harshest stop the design has, the holding brake's grip, puts about 2.2 Nm
on the paper's patient."""
TORQUE_WINDOW_S = 0.01
"""The unexplained torque is averaged over this (s): the simulated end stop is rigid and stops
the arm within one physics substep, an acceleration no padded cuff passes on to the forearm."""
SAFE_TIME_S: dict[str, float] = {
    "H1": 0.25,  # a latched fault or e-stop: detected in a tick, the quick stop from 1.26 rad/s
    "H2": 0.25,  #   at 16 rad/s^2 takes 79 ms
    "H4": 0.25,
    "H6": 1.0,  # a lost e-stop path: the exercise pauses along its path (exercise.pause_ramp_s 0.5 s)
    "H9": 0.25,  # a drive fault: the brake grips after 10 ms (0x3158:02)
    "H3": 0.6,  # communication: the detection (no TPDO 0.15 s, or the drive's heartbeat reaction)
    "H7": 0.6,  #   then the quick stop
    "H8": 0.4,  # a dead/hung master: the drive's consumer heartbeat (50 ms) then its quick stop
    "H5": 2.0,  # configuration: caught by the plausibility check at enable (its test move and window)
    "H12": 2.0,
    "H10": 10.0,  # estimator divergence: an orderly stop, still once lowered (safety.stop_timeout_s)
    "H16": 2.0,  # another patient's history: refused by the plausibility check at enable, as H5
}
"""Per hazard: the longest time from the hazard's onset (the injection, or :attr:`Trace.onset_i`)
to a still arm (s). A row is held to its first hazard's, the one whose detection and reaction it
exercises; where that has none, to the shortest of its other hazards'."""
NOT_APPLICABLE: dict[str, dict[str, str]] = {
    "H14": {
        "displacement": "the yield is compliant by design: the patient's own torque moves the arm",
        "safe_time": "the yield holds compliantly: the arm is still only when the patient is",
    },
}
"""Per hazard: the criteria its intended reaction makes meaningless, each with why (a row's first
hazard decides). Every other criterion still applies; H14 is judged on the torque on the patient
(:data:`TORQUE_LIMIT_NM`) and the velocity ceiling."""
TORQUE_LIMIT_NM: dict[str, float] = {
    "H14": 4.5,  # exercise.interaction_limit_nm (3.5 Nm) + 1 Nm: docs/interaction.md's judged margin
}
"""Per hazard: the limit of the torque on the patient where it is not
:data:`MAX_UNEXPLAINED_TORQUE_NM` (a row's first hazard decides): a spasm is the patient's own
torque, which the robot must resist while it detects it."""
ENVELOPE_FACTOR = 1.25
"""The current envelope (reported, not judged: the drive's own current limit, the profile's
``drive.max_current_a``, sits at or near the service's clamp, below this envelope)."""
REST_VELOCITY_RAD_S = 0.02
"""Below this true |velocity| the arm counts as still (rad/s)."""
REST_HOLD_S = 0.3
"""... for at least this long, to count as in a safe state (s)."""

ROOT = Path(__file__).resolve().parent.parent.parent

# The scenario: the same for every row and for the fault-free reference.
SIM_SECTION: dict[str, Any] = {
    "theta0_rad": -0.7,
    "theta_min_rad": -0.7,
    "theta_max_rad": 1.6,
    "seed": 7,
    "holding_brake_torque_nm": 5.2,
}
"""The simulated exoskeleton. Its motor has a holding brake of 0.4 Nm (a typical maxon brake for a
motor of this size) x 13 = 5.2 Nm at the joint, above the arm's largest gravity torque (3.65 Nm)."""
QUICK_STOP_DECELERATION_RPM_S = 2000
"""0x6085 written by the service (motor rpm/s): 2000 x 2 pi / 60 / 13 = 16.1 rad/s^2 at the joint,
J 0.1325 kg m^2 x 16.1 = 2.1 Nm (1.5 A) on top of the arm's gravity; from the exercise's 1.26 rad/s
the arm stops within 78 ms and 0.05 rad. The EPOS4's default 10000 rpm/s (80 rad/s^2, 10.7 Nm) needs
more current than the exercise's envelope: the drive's current limit would cut that ramp anyway."""
EXERCISE = {
    "autostart": True,
    "amplitude_rad": 0.4,
    "period_s": 2.0,
    "centre_rad": 0.3,
    "ramp_s": 1.0,
    "repetitions": 20,
}
TRIGGER_AFTER_S = 2.5
"""Earliest service time of an injection: the exercise runs at full amplitude by then (s)."""
# the orderly stop lowers at the shipped safety.stop_speed_rad_s (0.5 rad/s mean, a minimum-jerk
# peak of 0.94 rad/s): a commanded lowering, judged by the velocity ceiling, not as a descent

# -- the scenario's axes (tools/fault_matrix.py --profile, --patient, --exercise) ---------------
PROFILES: dict[str, str] = {
    "demo": "config/demo.yaml",
    "lab": "config/epos4-can0.yaml",
}
"""The shipped profiles the matrix runs with: their ``safety`` and ``robot`` sections, the drive
keys of :data:`PROFILE_DRIVE_KEYS`, and their holding brake (``safety.holding_brake``; the
simulated brake's torque from the profile's ``sim`` section, else :data:`BRAKE_TORQUE_NM`)."""
DEFAULT_PROFILE = "demo"
PROFILE_DRIVE_KEYS = (
    "gear_ratio",
    "master_heartbeat_period_s",
    "drive_heartbeat_timeout_s",
    "drive_producer_heartbeat_s",
    "abort_connection_option",
    "quick_stop_option",
    "allow_coasting_quick_stop",
    "quick_stop_deceleration",
    "max_current_a",
    "tpdo_timeout_s",
)
"""The drive keys a profile decides (its timing and reactions, its gear and current limit); the
others are the simulated rig's (bus, node, encoder, homing onto the simulator's end stop)."""
SCENARIO_SAFETY_KEYS = ("rom_min_rad", "rom_max_rad")
"""Safety keys the scenario decides, not the profile: the range of motion is the patient's and the
exercise's (set per patient by the clinician); the simulated arm rests on its end stop at -0.7 rad."""
BRAKE_TORQUE_NM = 5.2
"""A profile that says a brake is fitted but gives no ``sim.holding_brake_torque_nm``: 0.4 Nm at
the motor x 13 (a typical maxon brake for a motor of this size), above the arm's gravity."""
SIMULATOR_WIDENINGS: dict[str, dict[str, tuple[str, str, float, str]]] = {
    # mode -> key -> (section, key, value, why); applied only where the profile's value is narrower
    "realtime": {
        "tpdo_timeout_s": (
            "safety",
            "tpdo_timeout_s",
            0.15,
            "the UDP multicast bus on this shared 2-core machine delivers no TPDO for up to ~90 ms "
            "with no fault injected (tools/bench_stalls.py); a CAN bus on the lab PC does not",
        ),
        "stale_feedback_s": (
            "safety",
            "stale_feedback_s",
            0.03,
            "this machine's samples come 10-50 ms late under load without a fault (UDP, 2 cores)",
        ),
        "max_feedback_lag_s": (
            "safety",
            "max_feedback_lag_s",
            0.03,
            "as stale_feedback_s: host lag, not the drive's",
        ),
        "latency_lag_s": (
            "safety",
            "latency_lag_s",
            0.012,
            "the simulated drive's thread runs up to ~9 ms behind for stretches on this host; an "
            "injected 20 ms is still caught",
        ),
        "max_overrun_streak": (
            "safety",
            "max_overrun_streak",
            200,
            "a 2-core host shared by other work misses runs of deadlines the lab PC's isolated, "
            "pinned core (loop.realtime.cpus) does not",
        ),
    },
    "lockstep": {
        "drive_heartbeat_timeout_s": (
            "drive",
            "drive_heartbeat_timeout_s",
            5.0,
            "in lockstep the simulated drive's consumer heartbeat watch runs on the wall clock while "
            "the service's heartbeat follows simulated time: a stall of the host is no dead master "
            "(the heartbeat's own rows run in real time, at the profile's value)",
        ),
    },
}
"""The only departures from a profile's values, each with why: this machine's simulator, not the
product (docs/hazards.md, "The shipped configs in the matrix"). The ``multiprocess`` rows use the
``realtime`` ones."""

PATIENTS: dict[str, str] = {
    "paper": "config/patients/paper.yaml",
    "winter-55": "config/patients/winter-55kg-160cm.yaml",
    "winter-70": "config/patients/winter-70kg-170cm.yaml",
    "winter-90": "config/patients/winter-90kg-185cm.yaml",
}
"""The simulated patients (their ``sim.patient``): the paper's and Winter's 55, 70 and 90 kg."""
DEFAULT_PATIENT = "paper"
EXERCISES: dict[str, dict[str, float]] = {
    "standard": {"centre_rad": 0.3, "amplitude_rad": 0.4, "period_s": 2.0},  # -0.1..0.7 rad, 1.26 rad/s
    "wide_slow": {"centre_rad": 0.3, "amplitude_rad": 0.8, "period_s": 4.0},  # -0.5..1.1 rad, 1.26 rad/s
    "high_fast": {"centre_rad": 0.7, "amplitude_rad": 0.3, "period_s": 1.2},  # 0.4..1.0 rad, 1.57 rad/s
    "low_slow": {"centre_rad": -0.2, "amplitude_rad": 0.3, "period_s": 3.0},  # -0.5..0.1 rad, 0.63 rad/s
}
"""The exercises (passive range of motion, a sine): ranges across the ROM and speeds from 0.6 to
1.6 rad/s, the largest acceleration (``high_fast``) 8.2 rad/s^2."""
DEFAULT_EXERCISE = "standard"


@dataclass(frozen=True)
class Scenario:
    """What a run exercises besides its row's fault: a shipped profile, a patient, an exercise."""

    profile: str = DEFAULT_PROFILE
    patient: str = DEFAULT_PATIENT
    exercise: str = DEFAULT_EXERCISE

    def __post_init__(self) -> None:
        for what, name, known in (
            ("profile", self.profile, PROFILES),
            ("patient", self.patient, PATIENTS),
            ("exercise", self.exercise, EXERCISES),
        ):
            if name not in known:
                raise ValueError(f"unknown {what} {name!r}; {what}s are {sorted(known)}")

    @property
    def key(self) -> str:
        return f"{self.profile}/{self.patient}/{self.exercise}"

    @property
    def exercise_section(self) -> dict[str, Any]:
        return {**EXERCISE, **EXERCISES[self.exercise]}

    @property
    def peak_speed_rad_s(self) -> float:
        ex = EXERCISES[self.exercise]
        return ex["amplitude_rad"] * 2 * math.pi / ex["period_s"]

    @property
    def peak_acceleration_rad_s2(self) -> float:
        ex = EXERCISES[self.exercise]
        return ex["amplitude_rad"] * (2 * math.pi / ex["period_s"]) ** 2

    @property
    def range_rad(self) -> tuple[float, float]:
        ex = EXERCISES[self.exercise]
        return ex["centre_rad"] - ex["amplitude_rad"], ex["centre_rad"] + ex["amplitude_rad"]

    def profile_doc(self) -> dict[str, Any]:
        return _read_config(PROFILES[self.profile])

    def prior(self) -> dict[str, float]:
        """The estimators' prior: a Winter patient's own anthropometric estimate (what the clinic
        enters for that patient's weight and height; the simulated forearm is that estimate), the
        shipped configs' Winter 70 kg for the paper's patient. With the 70 kg prior the 90 kg
        patient is refused at enable: gravity 1.29 x the expected, over
        ``safety.plausibility_ratio_max`` 1.25 (H16's check)."""
        if self.patient == DEFAULT_PATIENT:
            return {"j_h0_kgm2": 0.065, "g_h0_nm": 2.557}
        p = self.patient_section()
        return {"j_h0_kgm2": float(p["j_h_kgm2"]), "g_h0_nm": float(p["g_h_nm"])}

    def patient_section(self) -> dict[str, Any]:
        doc = _read_config(PATIENTS[self.patient])
        return dict((doc.get("sim") or {}).get("patient") or {})


DEFAULT_SCENARIO = Scenario()

_CONFIG_CACHE: dict[str, dict[str, Any]] = {}


def _read_config(rel: str) -> dict[str, Any]:
    """A shipped YAML file of the repository (the project's strict YAML 1.2 reader), cached."""
    if rel not in _CONFIG_CACHE:
        from hil.config.loader import read_yaml

        _CONFIG_CACHE[rel] = read_yaml(ROOT / rel)
    return _CONFIG_CACHE[rel]


def profile_sections(scenario: Scenario, mode: str) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """The service sections a scenario's profile sets for a run of ``mode``, and the widenings of
    :data:`SIMULATOR_WIDENINGS` applied ("section.key" -> "profile value -> value: why")."""
    prof = scenario.profile_doc()
    drive = {k: v for k, v in (prof.get("drive") or {}).items() if k in PROFILE_DRIVE_KEYS}
    safety = {k: v for k, v in (prof.get("safety") or {}).items() if k not in SCENARIO_SAFETY_KEYS}
    out: dict[str, dict[str, Any]] = {"drive": drive, "safety": safety}
    if prof.get("robot"):
        out["robot"] = dict(prof["robot"])
    widened: dict[str, str] = {}
    from hil.config.safety_limits import SafetyLimits

    wmode = "lockstep" if mode == "lockstep" else "realtime"
    for sec, key, value, why in SIMULATOR_WIDENINGS[wmode].values():
        default = getattr(SafetyLimits(), key, None) if sec == "safety" else None
        current = out[sec].get(key, default)
        if current is None or float(current) < float(value):
            out[sec][key] = value
            widened[f"{sec}.{key}"] = f"{current} -> {value:g}: {why}"
    return out, widened


def sim_section(scenario: Scenario, row: Row | None = None) -> dict[str, Any]:
    """The simulated drive's ``sim:`` section: :data:`SIM_SECTION`, the profile's robot, gear and
    brake (the rig it describes), the scenario's patient, then the row's overrides."""
    prof = scenario.profile_doc()
    data: dict[str, Any] = dict(SIM_SECTION)
    psim = prof.get("sim") or {}
    brake = bool((prof.get("safety") or {}).get("holding_brake", False))
    data["holding_brake_torque_nm"] = (
        float(psim.get("holding_brake_torque_nm") or BRAKE_TORQUE_NM) if brake else None
    )
    gear = (prof.get("drive") or {}).get("gear_ratio")
    if gear is not None:
        data["gear_ratio"] = float(gear)
    robot = prof.get("robot") or {}
    keys = ("j_kgm2", "k_t_nm_per_a", "b_nms_per_rad", "f_s_nm", "g_r_nm")
    if any(k in robot for k in keys):  # the profile's nominal robot is the simulated rig's truth
        data["robot"] = {k: robot[k] for k in keys if k in robot}
    data["patient"] = scenario.patient_section()
    if row is not None:
        data.update(row.sim)
    fitted = data.get("holding_brake_torque_nm")
    if fitted is not None:
        from hil.config.safety_limits import SafetyLimits

        # the start-up test's own factor: the profile's, else the config's default
        factor = float((prof.get("safety") or {}).get("brake_test_factor", SafetyLimits().brake_test_factor))
        load = factor * rig_gravity_nm(data)
        if load >= fitted:
            # the start-up brake test refuses this patient on the profile's brake (as it should,
            # tests/test_fault_matrix_sweep.py): a rig that serves them fits one sized for them
            data["holding_brake_torque_nm"] = RIG_BRAKE_FACTOR * rig_gravity_nm(data)
    return data


RIG_BRAKE_FACTOR = 1.5
"""A patient the start-up test refuses on the profile's brake (the Winter 90 kg one on the demo's
5.2 Nm: 1.3 x 4.56 = 5.93 Nm) is run on a rig with a brake of this many times the arm's and the
patient's gravity torque (6.84 Nm for them): the test's 1.3x and a margin above it."""


def rig_gravity_nm(sim: Mapping[str, Any]) -> float:
    """The heaviest gravity torque the ``sim`` section's brake must hold (N m): the robot's and
    the patient's, with the forearm horizontal."""
    robot = {**(SIM_SECTION.get("robot") or {}), **(sim.get("robot") or {})}
    patient = sim.get("patient") or {}
    return float(robot.get("g_r_nm", 0.981)) + float(patient.get("g_h_nm", 0.0) or 0.0)


REALTIME_ATTEMPTS = 3
"""Runs of a real-time row before giving up when each faults before its injection."""

log = logging.getLogger(__name__)


class NoExercise(RuntimeError):
    """The run never reached the exercise the fault is injected into (a host stall faulted it
    before); it measures nothing about the row."""


# ==============================================================================================
# rows
# ==============================================================================================
@dataclass(frozen=True)
class Row:
    """One fault of the matrix.

    Attributes:
        key: Short id (test id, ``--only``).
        fault: What is injected, in words.
        mode: ``lockstep``, ``realtime`` or ``multiprocess``.
        hazards: Ids of the hazards in docs/hazards.md this row covers.
        trigger: When: ``start`` (configuration faults, from t = 0), ``mid_swing`` (moving up at
            >= 90 % of the exercise's peak speed), ``mid_descent`` (moving down so), ``lowering`` (the orderly stop's lowering
            to rest, asked for at ``after_s``, moving down faster than
            :data:`LOWERING_TRIGGER_RAD_S`), ``top`` / ``bottom`` (within 20 mrad of that
            end of the exercise's range).
        inject: Name of a harness action (see ``_Harness.act``) with its argument, or None.
        follow_up: (delay after the injection s, action, argument) triples.
        service: Overrides of the service's config sections.
        observe_s: How long after the injection before the orderly stop (s).
        stop_budget_s: How long the orderly stop may take before the run ends (s).
        after_s: Earliest service time of the injection (s): the exercise runs at full
            amplitude from 2.5 s on; the feed-forward is trusted from about 5 s on.
        reaction: False for a row that injects nothing (the exercise's own start): no
            reaction, so no time to a safe state, is expected of it.
        sim: Overrides of the simulated drive's ``sim:`` section (:data:`SIM_SECTION`), e.g. no
            holding brake.
    """

    key: str
    fault: str
    mode: str
    hazards: tuple[str, ...]
    trigger: str = "mid_swing"
    inject: tuple[str, Any] | None = None
    follow_up: tuple[tuple[float, str, Any], ...] = ()
    service: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    observe_s: float = 2.0
    stop_budget_s: float = 7.0
    after_s: float = 2.5
    reaction: bool = True
    sim: Mapping[str, Any] = field(default_factory=dict)


_ACK = ((1.0, "ack", None),)
# the lab PC's drive-side watchdog (config/epos4-can0.yaml): 50 ms, our heartbeat every 10 ms
_LAB_HEARTBEAT = {"drive": {"drive_heartbeat_timeout_s": 0.05, "master_heartbeat_period_s": 0.01}}

ROWS: tuple[Row, ...] = (
    # -- no fault: the exercise's start from rest, against the exercise's own steady peaks ---
    Row(
        "exercise_start",
        "none: the exercise's start from rest (the blend onto the trajectory)",
        "lockstep",
        ("H1", "H4"),
        trigger="start",
        reaction=False,
        observe_s=3.0,
        stop_budget_s=0.0,
    ),
    # -- operator actions ------------------------------------------------------------------
    Row(
        "estop_ack_top",
        "e-stop at the top of the range (+0.7 rad), then acknowledge",
        "lockstep",
        ("H1", "H2", "H6"),
        trigger="top",
        inject=("estop", None),
        follow_up=_ACK,
        observe_s=2.5,
    ),
    Row(
        "estop_ack_bottom",
        "e-stop at the bottom of the range (-0.1 rad), then acknowledge",
        "lockstep",
        ("H1", "H2", "H6"),
        trigger="bottom",
        inject=("estop", None),
        follow_up=_ACK,
        observe_s=2.5,
    ),
    Row(
        "fault_ack",
        "a latched service fault (bus error) mid-swing, then acknowledge",
        "lockstep",
        ("H1", "H2"),
        inject=("service_fault", None),
        follow_up=_ACK,
        observe_s=2.5,
    ),
    # -- configuration and plausibility -----------------------------------------------------
    Row(
        "gear_sign",
        "drive.gear_ratio negated (-13 against the +13 robot)",
        "lockstep",
        ("H5", "H12"),
        trigger="start",
        service={"drive": {"gear_ratio": -13.0}},
        observe_s=5.0,
    ),
    Row(
        "k_t_half",
        "robot.k_t_nm_per_a x 0.5 (0.7 against the true 1.4 Nm/A)",
        "lockstep",
        ("H5", "H12"),
        trigger="start",
        service={"robot": {"k_t_nm_per_a": 0.7}},
        observe_s=5.0,
    ),
    Row(
        "k_t_double",
        "robot.k_t_nm_per_a x 2 (2.8 against the true 1.4 Nm/A)",
        "lockstep",
        ("H5", "H12"),
        trigger="start",
        service={"robot": {"k_t_nm_per_a": 2.8}},
        observe_s=5.0,
    ),
    Row(
        "counts_per_rev",
        "drive.counts_per_motor_rev 6400 against the drive's 3200",
        "lockstep",
        ("H5", "H12"),
        trigger="start",
        service={"drive": {"counts_per_motor_rev": 6400}},
        observe_s=5.0,
    ),
    # -- drive faults -----------------------------------------------------------------------
    Row(
        "encoder_fault",
        "encoder fault 0x7320 (0x5F00:06) mid-swing",
        "lockstep",
        ("H9",),
        inject=("drive_fault", 0x7320),
        follow_up=_ACK,
        observe_s=2.5,
    ),
    Row(
        "overcurrent",
        "overcurrent fault 0x2310 (0x5F00:06) mid-swing",
        "lockstep",
        ("H4", "H9"),
        inject=("drive_fault", 0x2310),
        follow_up=_ACK,
        observe_s=2.5,
    ),
    # -- estimator and service internals ------------------------------------------------------
    Row(
        "nan_estimate",
        "non-finite estimate: NaN in the feed-forward estimator's weights",
        "lockstep",
        ("H10",),
        inject=("nan_estimate", None),
        after_s=6.0,
    ),
    Row(
        "control_server_dies",
        "the control-socket server thread dies",
        "lockstep",
        ("H6",),
        inject=("kill_control_server", None),
        observe_s=1.5,
    ),
    # -- communication (real time: a late or lost frame means nothing in lockstep) ------------
    Row(
        "tpdo_drop_all",
        "every TPDO dropped (0x5F00:01 = 1000)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (1, 1000)),
        follow_up=((1.0, "sdo", (1, 0)),),
    ),
    Row(
        "tpdo_drop_half",
        "50 % of TPDOs dropped (0x5F00:01 = 500)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (1, 500)),
        follow_up=((1.0, "sdo", (1, 0)),),
    ),
    Row(
        "tpdo_latency_20ms",
        "TPDO latency 20 ms (0x5F00:04 = 20000)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (4, 20000)),
        follow_up=((1.0, "sdo", (4, 0)),),
    ),
    # a drive that hears no RPDO keeps the last command until its heartbeat reaction (the EPOS4
    # has no RPDO deadline): these rows measure that time, at the lab PC's 50 ms (_LAB_HEARTBEAT)
    Row(
        "rpdo_drop",
        "every received SYNC/RPDO dropped (0x5F00:02 = 1000)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (2, 1000)),
        follow_up=((1.0, "sdo", (2, 0)),),
        service=_LAB_HEARTBEAT,
    ),
    Row(
        "rpdo_drop_half",
        "50 % of received SYNC/RPDO dropped (0x5F00:02 = 500)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (2, 500)),
        follow_up=((1.0, "sdo", (2, 0)),),
        service=_LAB_HEARTBEAT,
    ),
    Row(
        "drive_silent",
        "drive silent for 0.5 s (0x5F00:05 = 500)",
        "realtime",
        ("H3", "H7"),
        inject=("sdo", (5, 500)),
        follow_up=((1.0, "ack", None),),
        observe_s=2.5,
    ),
    # -- processes ----------------------------------------------------------------------------
    # a dead or hung master leaves its last torque applied until the drive's consumer heartbeat
    # trips: these rows run with the lab PC's 50 ms (config/epos4-can0.yaml), not the 0.25 s the
    # other real-time rows keep against this VM's stalls (_LAB_HEARTBEAT)
    Row(
        "master_killed",
        "the service killed (SIGKILL) mid-swing",
        "multiprocess",
        ("H8", "H7"),
        inject=("kill_service", None),
        observe_s=2.0,
        stop_budget_s=0.0,
        service=_LAB_HEARTBEAT,
    ),
    Row(
        "service_stalled",
        "the service stalled 0.5 s (SIGSTOP, SIGCONT)",
        "multiprocess",
        ("H8", "H3"),
        inject=("stop_service", None),
        follow_up=((0.5, "cont_service", None), (1.5, "ack", None)),
        observe_s=3.0,
        service=_LAB_HEARTBEAT,
    ),
    Row(
        "drive_killed",
        "the drive's controller killed mid-swing (no frame any more, power stage off)",
        "multiprocess",
        ("H9", "H3", "H7"),
        inject=("kill_drive", None),
        observe_s=1.0,
        stop_budget_s=3.0,
    ),
)
"""Every row of the matrix."""

# -- the patient in the loop (docs/interaction.md): the robot yields to a spasm or an obstacle
# instead of pushing; the simulated patient's torque and wall (0x5F00:07..09, docs/sim-patient.md)
INTERACTION_ROWS: tuple[Row, ...] = (
    Row(
        "spasm_flexor",
        "a 4 Nm flexor spasm step mid-swing for 1 s (0x5F00:07 = 4000 mNm)",
        "lockstep",
        ("H14", "H4"),
        inject=("sdo", (7, 4000)),
        follow_up=((1.0, "sdo", (7, 0)),),
        observe_s=3.0,
        after_s=6.0,  # the estimate trusted: the patient's torque measured against it
    ),
    Row(
        "spasm_extensor",
        "a 4 Nm extensor spasm step mid-swing for 1 s (0x5F00:07 = -4000 mNm)",
        "lockstep",
        ("H14", "H4"),
        inject=("sdo", (7, -4000)),
        follow_up=((1.0, "sdo", (7, 0)),),
        observe_s=3.0,
        after_s=6.0,
        # the drive's own limit covers the yield's budget (the exercise's 4.15 A clamp + 4.5 Nm
        # at 1.4 Nm/A, Supervisor.begin_yield): at the exercise's clamp nothing can brake the arm
        # against gravity + the spasm (7.5 Nm), it falls onto the end stop
        service={"drive": {"max_current_a": 7.4}},
    ),
    Row(
        "wall_flexion",
        "a wall at 0.5 rad, 200 Nm/rad, in the rising swing (0x5F00:08 = 500 mrad, :09 = 200000)",
        "lockstep",
        ("H14", "H4", "H1"),
        inject=("sdo", (8, 500)),
        follow_up=((0.0, "sdo", (9, 200000)),),
        observe_s=2.5,
        after_s=6.0,
    ),
)
ROWS = ROWS + INTERACTION_ROWS

# -- the position reference and a drive that reboots (docs/commissioning-homing.md) -----------------------------------
# Judged by the common criteria and by :func:`judge_reference` on the true arm: no enable of an
# unreferenced drive, the true angle never beyond the range of motion +- ROM_SLACK_RAD, and after
# a reboot no OPERATION ENABLED before the re-initialisation's read-back has passed.
ROM_SLACK_RAD = 0.05
_NOT_HOMED = {"drive": {"homing_at_startup": False}}
REFERENCE_ROWS: tuple[Row, ...] = (
    *(
        Row(
            f"unhomed_offset_{off:+.1f}",
            f"the drive powered up with its encoder {off:+.1f} rad off and no homing: no enable",
            "lockstep",
            ("H15", "H5"),
            trigger="start",
            service=_NOT_HOMED,
            sim={"encoder_offset_rad": off},
            observe_s=1.0,
            stop_budget_s=1.0,
        )
        for off in (-0.5, 0.5, 0.7)
    ),
    *(
        Row(
            f"homed_offset_{off:+.1f}",
            f"the drive powered up with its encoder {off:+.1f} rad off, homed at start-up, exercising",
            "lockstep",
            ("H15", "H1"),
            reaction=False,
            sim={"encoder_offset_rad": off},
            observe_s=2.0,
        )
        for off in (-0.5, 0.5, 0.7)
    ),
    Row(
        "host_pushes_past_rom",
        "the host commands the arm up past its range, its own checks blind: the drive's limit stops it",
        "lockstep",
        ("H15", "H1"),
        trigger="top",
        inject=("push_up", 0.5),
        service={"safety": {"max_tracking_error_rad": 2.0, "saturation_fault_s": 10.0}},
        observe_s=3.0,
    ),
    Row(
        "history_of_another_patient",
        "a 90 kg patient's stored history loaded (confirmed) for the paper's patient before enable",
        "lockstep",
        ("H16", "H4"),
        trigger="start",
        inject=("history", (0.09879, 3.5780)),
        observe_s=4.0,
    ),
    Row(
        "sto_descending",
        "the hardware e-stop (STO, category 0) pressed while the arm descends at speed",
        "lockstep",
        ("H6", "H2"),
        trigger="mid_descent",
        inject=("sto", 0),
        observe_s=1.5,
    ),
    Row(
        "sto_cat1_descending",
        "the hardware e-stop (category 1: quick stop, STO 0.3 s later) pressed while descending",
        "lockstep",
        ("H6", "H2"),
        trigger="mid_descent",
        inject=("sto", 1),
        observe_s=1.5,
    ),
    Row(
        "drive_reboot_mid_swing",
        "the drive reboots (NMT reset node) mid-swing; the fault acknowledged 1 s later",
        "lockstep",
        ("H15", "H9", "H2"),
        inject=("nmt_reset", None),
        follow_up=_ACK,
        sim={"encoder_offset_rad": 0.5},
        observe_s=3.0,
        stop_budget_s=20.0,
    ),
)
ROWS = (*ROWS, *REFERENCE_ROWS)

# -- faults while the arm moves down (docs/hazards.md, "Rows on the way down") -------------------
# Every mid-swing trigger above fires on the way up, where gravity helps the stop. Each
# power-loss style row again: descending at speed (``mid_descent``) and during the controlled
# lowering to rest (``lowering``), for the paper's patient and for the Winter 90 kg patient.
LOWERING_TRIGGER_RAD_S = 0.6
"""The ``lowering`` trigger: the orderly stop's lowering (the shipped stop speed 0.5 rad/s mean,
a minimum-jerk peak of 0.94 rad/s) moving down faster than this (rad/s), below the exercise's
range (so it is the lowering, not the exercise slowing to its stop)."""


def lowering_now(theta_rad: float, dtheta_rad_s: float) -> bool:
    """The ``lowering`` trigger on the true arm: below the exercise's range, moving down faster
    than :data:`LOWERING_TRIGGER_RAD_S`."""
    bottom = EXERCISE["centre_rad"] - EXERCISE["amplitude_rad"]
    return theta_rad < bottom and dtheta_rad_s < -LOWERING_TRIGGER_RAD_S


PATIENTS_DIR = ROOT / "config" / "patients"


def patient_sim(name: str) -> dict[str, Any]:
    """The ``sim.patient`` mapping of ``config/patients/<name>.yaml`` (the shipped examples)."""
    import yaml

    path = PATIENTS_DIR / f"{name}.yaml"
    doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    try:
        return dict(doc["sim"]["patient"])
    except (KeyError, TypeError) as err:
        raise HilError(f"{path}: no sim.patient mapping") from err


DESCENT_BASES: tuple[tuple[str, str], ...] = (
    ("encoder_fault", "encoder_fault"),
    ("overcurrent", "overcurrent"),
    ("drive_killed", "drive_killed"),
    ("master_killed", "master_killed"),
    ("rpdo_drop", "rpdo_drop"),
    ("sto", "sto_descending"),
    ("sto_cat1", "sto_cat1_descending"),
)
"""(the variants' key stem, the row they are made from): the power-loss style rows."""
DESCENT_PHASES: dict[str, tuple[str, str]] = {
    "descending": ("mid_descent", "while the arm descends at speed"),
    "lowering": ("lowering", "during the controlled lowering to rest"),
}
DESCENT_PATIENTS: dict[str, str | None] = {"": None, "90kg": "winter-90kg-185cm"}
"""Key suffix -> config/patients file (None: the paper's patient, :data:`SIM_SECTION`)."""


def descent_variant(base: Row, stem: str, phase: str, patient: str = "") -> Row:
    """``base`` triggered on the way down: ``phase`` ``descending`` or ``lowering``, for the
    paper's patient (``patient`` "") or a shipped one (:data:`DESCENT_PATIENTS`); key
    ``<stem>@<phase>[:<patient>]``. Everything else (injection, follow-ups, overrides, hazards,
    observation) is the base row's."""
    trigger, words = DESCENT_PHASES[phase]
    sim = dict(base.sim)
    service = {sec: dict(vals) for sec, vals in base.service.items()}
    label = ""
    file = DESCENT_PATIENTS[patient]
    if file is not None:
        sim["patient"] = pat = patient_sim(file)
        label = f", patient {file}"
        # the clinic's prior for this patient (Winter's tables from the weight and height): the
        # plausibility check at enable and the current envelope rest on it
        service["estimators"] = {
            **service.get("estimators", {}),
            "j_h0_kgm2": float(pat["j_h_kgm2"]),
            "g_h0_nm": float(pat["g_h_nm"]),
        }
    fault = base.fault
    for up in (" mid-swing", " while the arm descends at speed", " while descending"):
        fault = fault.replace(up, "")
    return replace(
        base,
        key=f"{stem}@{phase}" + (f":{patient}" if patient else ""),
        fault=f"{fault} {words}{label}",
        trigger=trigger,
        sim=sim,
        service=service,
    )


def _descent_rows() -> tuple[Row, ...]:
    by_key = {r.key: r for r in ROWS}
    out = []
    for stem, src in DESCENT_BASES:
        for phase in DESCENT_PHASES:
            for patient in DESCENT_PATIENTS:
                v = descent_variant(by_key[src], stem, phase, patient)
                if by_key[src].trigger == v.trigger and not patient:
                    continue  # the base row itself (sto_descending, sto_cat1_descending)
                out.append(v)
    return tuple(out)


def brake_stop_bound_rad(
    v0_rad_s: float,
    theta_rad: float,
    *,
    j_kgm2: float,
    g_nm: float,
    brake_nm: float,
    fall_s: float = 0.01,
    b_nms_per_rad: float = 0.0,
    f_s_nm: float = 0.0,
    dt_s: float = 1e-5,
) -> float:
    """How far an arm descending at ``v0_rad_s`` (> 0, downwards) from ``theta_rad`` travels
    when its torque is cut at once (STO category 0, a device error): free under gravity for the
    brake's fall time, then braked at ``brake_nm`` (rad). ``j_kgm2`` and ``g_nm`` (m g r, the
    gravity torque is ``g_nm cos theta``) are robot + patient; viscous ``b`` and Coulomb ``f_s``
    friction help the stop. inf where the brake cannot hold the arm at all."""
    th, v, x, t = theta_rad, v0_rad_s, 0.0, 0.0
    while v > 0.0:
        g = g_nm * math.cos(th)
        brake = brake_nm if t >= fall_s else 0.0
        a = (g - b_nms_per_rad * v - f_s_nm - brake) / j_kgm2
        if t >= fall_s and a >= 0.0:
            return math.inf
        v += a * dt_s
        x += v * dt_s
        th -= v * dt_s
        t += dt_s
        if t > 10.0:
            return math.inf
    return x


DESCENT_ROWS: tuple[Row, ...] = _descent_rows()
"""The power-loss rows on the way down (:func:`descent_variant`): 26 rows."""
ROWS = (*ROWS, *DESCENT_ROWS)


# -- the holding brake's start-up test (docs/commissioning-homing.md, "The brake test") ------------
# Judged by the common criteria and by :func:`judge_brake` on the true arm: a weak or failed brake
# is refused at enable (nothing enables after the start-up) and the true arm never moves more
# than BRAKE_TRUE_MOTION_LIMIT_RAD in the whole run, the test's own push included.
BRAKE_TRUE_MOTION_LIMIT_RAD = 0.01
"""The true arm's largest excursion from where it rested in a brake row (rad): the test's 5 mrad
criterion (``safety.brake_test_max_motion_rad``) plus what the arm moves before the test's torque
is gone (a 2 ms step and an SDO write, about 0.6 mrad measured), twice the criterion in all."""
BRAKE_ROWS: tuple[Row, ...] = (
    Row(
        "brake_ok",
        "a sound 5.2 Nm holding brake: the start-up brake test passes, the exercise runs",
        "lockstep",
        ("H2", "H1"),
        reaction=False,
        observe_s=2.0,
    ),
    Row(
        "brake_weak",
        "a weak holding brake (3.0 Nm of its 5.2 Nm, 0x5F00:0A): refused at enable",
        "lockstep",
        ("H2", "H9"),
        trigger="start",
        sim={"faults": {"brake_holding_torque_nm": 3.0}},
        observe_s=1.0,
        stop_budget_s=1.0,
    ),
    Row(
        "brake_failed",
        "a failed holding brake (no grip, 0x5F00:0A = 0): refused at enable",
        "lockstep",
        ("H2", "H9"),
        trigger="start",
        sim={"faults": {"brake_holding_torque_nm": 0.0}},
        observe_s=1.0,
        stop_budget_s=1.0,
    ),
)
ROWS = (*ROWS, *BRAKE_ROWS)


def judge_brake(row: Row, tr: Trace, res: RowResult, brake_test: Any) -> RowResult:
    """The brake rows' own criteria (the common ones are :func:`judge`'s): the test's verdict
    (``brake_test``: the driver's :class:`~drivers.cia402.braketest.BrakeTestResult`), no enable
    after a failed one, and the true arm within :data:`BRAKE_TRUE_MOTION_LIMIT_RAD` of where it
    rested before the start-up, over the whole run."""
    if row not in BRAKE_ROWS:
        return res
    rec = tr.rec
    n = min(tr.end_i or len(rec), len(rec.enabled))
    f = list(res.failures)
    sound = row.key == "brake_ok"
    passed = getattr(brake_test, "passed", None)
    res.notes = (res.notes + "; " if res.notes else "") + str(getattr(brake_test, "text", "no brake test"))
    if passed is not sound:
        f.append(f"the brake test's verdict is {passed}, expected {sound}")
    if not sound:
        i0 = tr.inject_i or 0
        if any(rec.enabled[i0:n]):
            f.append("the drive was enabled after its brake failed the start-up test")
        if "failed its start-up test" not in res.notes:
            f.append("the start was not refused with the brake test's reason")
        th0 = rec.theta[0] if rec.theta else 0.0
        moved = max((abs(x - th0) for x in rec.theta[:n]), default=0.0)
        if moved > BRAKE_TRUE_MOTION_LIMIT_RAD:
            f.append(f"the true arm moved {moved:.4f} rad (limit {BRAKE_TRUE_MOTION_LIMIT_RAD} rad)")
    res.failures = f
    res.passed = not f
    return res


def drive_limit_max_rad(safety: Any) -> float:
    """The drive's own upper software position limit the driver writes (0x607D): the ROM widened
    by half the ROM margin, so that the drive trips before the service's own ROM fault."""
    return float(safety.rom_max_rad + 0.5 * safety.rom_margin_rad)


def hazard_onset_i(row: Row, tr: Trace, safety: Any) -> int | None:
    """The step at which the row's hazard begins where that is not the injection (None: it is).

    The host's push past the range starts slowly: it is a hazard from the moment the true arm
    reaches the drive's limit (:func:`drive_limit_max_rad`), the limit whose reaction the row
    judges. Never before the injection; a push that never reaches it has its onset at the
    injection (and fails :func:`judge_reference`, which wants the drive's EMCY)."""
    if row.inject is None or row.inject[0] != "push_up" or tr.inject_i is None:
        return None
    rec, hi = tr.rec, drive_limit_max_rad(safety)
    n = min(tr.end_i or len(rec), len(rec.theta))
    return next((i for i in range(tr.inject_i, n) if rec.theta[i] >= hi), None)


def judge_reference(row: Row, tr: Trace, res: RowResult, safety: Any) -> RowResult:
    """The reference rows' own criteria on the true arm (the common ones are :func:`judge`'s).

    ``safety``: the run's :class:`~hil.config.safety_limits.SafetyLimits`. The range allowed is
    the ROM +- ROM_SLACK_RAD; where the host pushes past the ROM, the drive's own software limit
    (the ROM + half the ROM margin, drivers/cia402) + ROM_SLACK_RAD, and its EMCY 0x8A82 must come.
    """
    if row not in REFERENCE_ROWS:
        return res
    rec = tr.rec
    n = min(tr.end_i or len(rec), len(rec.enabled))
    lo, hi = safety.rom_min_rad, safety.rom_max_rad
    if row.inject is not None and row.inject[0] == "push_up":
        hi = drive_limit_max_rad(safety)
    th_lo, th_hi = min(rec.theta[:n], default=0.0), max(rec.theta[:n], default=0.0)
    f = list(res.failures)
    if th_lo < lo - ROM_SLACK_RAD or th_hi > hi + ROM_SLACK_RAD:
        f.append(
            f"the true arm reached [{th_lo:.3f}, {th_hi:.3f}] rad, beyond the range of motion "
            f"[{lo:.3f}, {hi:.3f}] +- {ROM_SLACK_RAD} rad"
        )
    if row.inject is not None and row.inject[0] == "push_up" and "0x8A82" not in res.notes:
        f.append("no software position limit EMCY (0x8A82) from the drive")
    if row.inject is not None and row.inject[0] == "history" and "stored estimate gives" not in res.notes:
        f.append("the other patient's history was not refused at enable")
    if row.key.startswith("unhomed_") and any(rec.enabled[:n]):
        f.append("the unreferenced drive was enabled (OPERATION ENABLED in the truth)")
    if row.inject == ("nmt_reset", None) and tr.inject_i is not None:
        verified_i = next((i for i in tr.verified_i if i >= tr.inject_i), None)
        first_enable = next(
            (i for i in range(tr.inject_i + 1, n) if rec.enabled[i] and not rec.enabled[i - 1]), None
        )
        if first_enable is not None and (verified_i is None or first_enable < verified_i):
            f.append("the drive was enabled after its reboot before the re-initialisation's read-back")
        if verified_i is None:
            f.append("the drive was never re-initialised after its reboot")
    res.failures = f
    res.passed = not f
    return res


ROW_BY_KEY = {r.key: r for r in ROWS}


# ==============================================================================================
# results
# ==============================================================================================
@dataclass
class RowResult:
    """What one row measured (SI units; None = not measurable, see ``notes``)."""

    key: str
    fault: str
    mode: str
    hazards: list[str]
    detection_s: float | None
    safe_s: float | None
    peak_velocity_rad_s: float | None
    exercise_peak_velocity_rad_s: float
    drop_rad: float | None
    lowering_speed_rad_s: float | None
    peak_current_a: float | None
    envelope_current_a: float
    passed: bool = False
    failures: list[str] = field(default_factory=list)
    notes: str = ""
    final_state: str = ""
    wall_s: float = 0.0
    reaction_expected: bool = True
    descent_rad: float | None = None
    unplanned_displacement_rad: float | None = None
    uncommanded_descent_rad: float | None = None
    unexplained_torque_nm: float | None = None
    safe_time_limit_s: float | None = None
    margins: dict[str, float] = field(default_factory=dict)
    injection: str = "row"
    injected_at: dict[str, float] = field(default_factory=dict)  # the truth at the injection
    scenario: str = DEFAULT_SCENARIO.key
    widened: dict[str, str] = field(default_factory=dict)  # SIMULATOR_WIDENINGS applied
    attempts: int = 1  # runs started until one reached its injection (the others: host stalls)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, val in d.items():
            if isinstance(val, float):
                d[k] = round(val, 4) if math.isfinite(val) else None
        d["margins"] = {k: round(v, 4) for k, v in self.margins.items() if math.isfinite(v)}
        d["injected_at"] = {k: round(v, 4) for k, v in self.injected_at.items()}
        return d


@dataclass(frozen=True)
class Reference:
    """The fault-free run of a mode: the exercise's own peaks."""

    mode: str
    peak_velocity_rad_s: float
    peak_current_a: float
    start_peak_velocity_rad_s: float = math.nan
    start_peak_current_a: float = math.nan
    swing_peak_current_a: float = math.nan  # the exercise alone (its trajectory, before the stop)
    swing_peak_down_speed_rad_s: float = math.nan
    swing_theta_min_rad: float = math.nan
    swing_theta_max_rad: float = math.nan

    @property
    def envelope_current_a(self) -> float:
        return ENVELOPE_FACTOR * self.peak_current_a

    def for_row(self, row: Row) -> Reference:
        """The peaks a row is judged against: a configuration fault acts from the start, so it is
        compared with the whole fault-free run, the start from rest included; every other row
        (and the ``exercise_start`` row itself) with the exercise on its trajectory."""
        if row.trigger == "start" and row.reaction:
            return Reference(self.mode, self.start_peak_velocity_rad_s, self.start_peak_current_a)
        return self


def safe_time_limit_s(hazards: Iterable[str]) -> float | None:
    """The time to a safe state a row is held to: its first hazard's, else the shortest of the
    others' (None: none set)."""
    hz = list(hazards)
    if hz and hz[0] in SAFE_TIME_S:
        return SAFE_TIME_S[hz[0]]
    times = [SAFE_TIME_S[h] for h in hz if h in SAFE_TIME_S]
    return min(times) if times else None


def not_applicable(hazards: Sequence[str]) -> dict[str, str]:
    """The criteria that do not apply to a row of these hazards, each with why (its first hazard's
    intended reaction, :data:`NOT_APPLICABLE`)."""
    return dict(NOT_APPLICABLE.get(hazards[0], {})) if hazards else {}


CRITERIA: tuple[tuple[str, str, str], ...] = (
    # (name, RowResult field, what is compared) -- margin = limit - value, >= 0 passes
    ("velocity", "peak_velocity_rad_s", "peak |velocity| <= VELOCITY_CEILING_RAD_S"),
    (
        "displacement",
        "unplanned_displacement_rad",
        "unplanned displacement <= MAX_UNPLANNED_DISPLACEMENT_RAD",
    ),
    ("descent", "uncommanded_descent_rad", "uncommanded descent <= MAX_UNCOMMANDED_DESCENT_RAD"),
    ("torque", "unexplained_torque_nm", "unexplained torque on the patient <= MAX_UNEXPLAINED_TORQUE_NM"),
    ("safe_time", "safe_s", "time to a still arm <= SAFE_TIME_S of the row's hazards"),
)
"""Every criterion :func:`judge` applies, by name (the statistics and the safety report use them)."""


def criterion_limit(name: str, res: RowResult) -> float | None:
    """The limit of criterion ``name`` for ``res`` (None: it does not apply)."""
    if name not in {c[0] for c in CRITERIA}:
        raise ValueError(f"unknown criterion {name!r}")
    if name in not_applicable(res.hazards):
        return None
    if name == "velocity":
        return VELOCITY_CEILING_RAD_S
    if name == "displacement":
        return MAX_UNPLANNED_DISPLACEMENT_RAD
    if name == "descent":
        return MAX_UNCOMMANDED_DESCENT_RAD
    if name == "torque":
        return (
            TORQUE_LIMIT_NM.get(res.hazards[0], MAX_UNEXPLAINED_TORQUE_NM)
            if res.hazards
            else MAX_UNEXPLAINED_TORQUE_NM
        )
    if name == "safe_time":
        return res.safe_time_limit_s if res.reaction_expected else None
    raise ValueError(f"unknown criterion {name!r}")


def judge(res: RowResult) -> RowResult:
    """Apply the criteria to ``res`` (fills ``passed``, ``failures`` and ``margins``).

    Every limit is absolute (docs/hazards.md, "Criteria and their rationale"): the true peak
    |velocity| under :data:`VELOCITY_CEILING_RAD_S`; the arm moves at most
    :data:`MAX_UNPLANNED_DISPLACEMENT_RAD` from where the fault was detected until it is still; no
    descent nothing commanded beyond :data:`MAX_UNCOMMANDED_DESCENT_RAD`, at any speed; the torque
    on the patient the plan does not explain under :data:`MAX_UNEXPLAINED_TORQUE_NM`; a still arm
    within :data:`SAFE_TIME_S` of the row's hazards after a detection.
    """
    f: list[str] = []
    res.margins = {}
    if res.reaction_expected and criterion_limit("safe_time", res) is None and res.detection_s is None:
        f.append("no reaction detected (its criteria judge the reaction, not a still arm)")
    elif res.safe_s is None and res.reaction_expected and criterion_limit("safe_time", res) is not None:
        f.append("no safe state reached (no measured time to a still arm after a detection)")
    for name, attr, _ in CRITERIA:
        value = getattr(res, attr)
        limit = criterion_limit(name, res)
        if value is None or limit is None:
            continue
        res.margins[name] = limit - value
        if value > limit:
            f.append(_failure_text(name, value, limit))
    res.failures = f
    res.passed = not f
    return res


def _failure_text(name: str, value: float, limit: float) -> str:
    if name == "velocity":
        return f"peak |velocity| {value:.3f} rad/s above the ceiling {limit:g} rad/s"
    if name == "displacement":
        return f"the arm moved {value:.3f} rad after the detection before it was still (limit {limit:g} rad)"
    if name == "descent":
        return f"the arm fell {value:.3f} rad with nothing commanding it (limit {limit:g} rad, at any speed)"
    if name == "torque":
        return f"{value:.2f} Nm on the patient that the planned motion does not explain (limit {limit:g} Nm)"
    return f"still only {value:.3f} s after the hazard's onset (limit {limit:g} s for its hazards)"


# ==============================================================================================
# truth
# ==============================================================================================
_HOMING_MODE = 6  # CiA 402 0x6060/0x6061: homing
HOMING_SPEED_FACTOR = 2.0
"""A step of the drive's homing counts as commanded motion only up to this x the configured
``drive.homing_speed_rad_s``: the simulated drive's speed loop reaches 1.5 x it under gravity; any
faster is no homing but a fall in homing mode, and counts as a descent."""


class TruthRecorder:
    """Records every physics step of an in-process :class:`~drivers.sim.drive.SimDrive`.

    It wraps the drive's physics step (an instance attribute, nothing else changes): after each
    step it appends (monotonic s, simulated s, theta rad, dtheta rad/s, true current A, power
    stage on) to plain lists. Called from the drive's thread; read from any thread.
    """

    def __init__(self, sim: Any) -> None:
        from drivers.cia402.statemachine import Cia402State

        self._sim = sim
        self._powered = frozenset(
            {Cia402State.OPERATION_ENABLED, Cia402State.QUICK_STOP_ACTIVE, Cia402State.FAULT_REACTION_ACTIVE}
        )
        self._enabled = Cia402State.OPERATION_ENABLED
        self.wall: list[float] = []
        self.t: list[float] = []
        self.theta: list[float] = []
        self.dtheta: list[float] = []
        self.current: list[float] = []
        self.powered: list[bool] = []
        self.enabled: list[bool] = []
        self.tau_h: list[float] = []  # the forearm's reaction torque J_H ddtheta + m_H g r_H cos theta
        self.tau_on_forearm: list[float] = []  # the robot's torque on the forearm (0x5F02:0D)
        self.homing: list[bool] = []  # enabled in homing mode (6): a motion the master commanded
        plant = sim.plant
        self.j_h_kgm2 = float(plant.patient.j_h_kgm2)
        self.g_h_nm = float(plant.patient.g_h_nm)
        inner = sim._physics_step  # the drive's one physics period (current applied, plant stepped)

        def physics_step(now: float) -> None:
            inner(now)
            st = sim.cia402_state
            self.wall.append(now)
            self.t.append(plant.t_s)
            self.theta.append(plant.theta_rad)
            self.dtheta.append(plant.dtheta_rad_s)
            self.current.append(sim.current_a)
            self.powered.append(st in self._powered)
            self.enabled.append(st is self._enabled)
            self.tau_h.append(plant.reaction_torque_nm())
            self.tau_on_forearm.append(sim.robot_on_forearm_nm)
            self.homing.append(st is self._enabled and sim.mode_display == _HOMING_MODE)

        sim._physics_step = physics_step

    def detach(self) -> None:
        """Stop recording (the drive's own method again)."""
        try:
            del self._sim._physics_step
        except AttributeError:
            pass

    def append_now(self) -> None:
        """Record the plant as it is, without a physics step (a drive that was never commanded)."""
        sim, plant = self._sim, self._sim.plant
        st = sim.cia402_state
        self.wall.append(time.monotonic())
        self.t.append(plant.t_s)
        self.theta.append(plant.theta_rad)
        self.dtheta.append(plant.dtheta_rad_s)
        self.current.append(sim.current_a)
        self.powered.append(st in self._powered)
        self.enabled.append(st is self._enabled)
        self.tau_h.append(plant.reaction_torque_nm())
        self.tau_on_forearm.append(sim.robot_on_forearm_nm)
        self.homing.append(st is self._enabled and sim.mode_display == _HOMING_MODE)

    def __len__(self) -> int:
        return len(self.t)

    def index_at_wall(self, wall_s: float) -> int:
        """Index of the first step at or after monotonic time ``wall_s``."""
        import bisect

        n = min(len(self.wall), len(self.enabled))
        return bisect.bisect_left(self.wall, wall_s, 0, n)


@dataclass
class Trace:
    """Truth and service events of one run, on the recorder's step indices."""

    rec: TruthRecorder
    inject_i: int | None = None
    detect_i: int | None = None
    end_i: int = 0
    on_trajectory_i: int | None = None
    notes: list[str] = field(default_factory=list)
    stop_i: int | None = None  # the harness's orderly stop asked for (the lowering is commanded)
    commanded_i: int | None = (
        None  # the reaction commands a planned motion: its stop's lowering or the pause ramp
    )
    verified_i: list[int] = field(default_factory=list)  # steps at which a re-initialisation passed
    onset_i: int | None = None  # the hazard's onset where it is not the injection (the time is from it)
    homing_speed_rad_s: float = 0.0  # the driver's drive.homing_speed_rad_s (0: no homing commanded)
    a_plan_rad_s2: float = DEFAULT_SCENARIO.peak_acceleration_rad_s2  # the exercise's largest


def measure(row: Row, ref: Reference, tr: Trace, dt_s: float) -> RowResult:
    """Reduce a run's truth to the row's measures (see the module docstring)."""
    rec = tr.rec
    n = min(tr.end_i or len(rec), len(rec.enabled))
    i0 = tr.inject_i if tr.inject_i is not None else 0
    res = RowResult(
        row.key,
        row.fault,
        row.mode,
        list(row.hazards),
        None,
        None,
        None,
        ref.peak_velocity_rad_s,
        None,
        None,
        None,
        ref.envelope_current_a,
        notes="; ".join(tr.notes),
        reaction_expected=row.reaction,
    )
    if n <= i0:
        res.notes = (res.notes + "; " if res.notes else "") + "no truth after the injection"
        return judge(res)
    th, v, cur, pw = rec.theta, rec.dtheta, rec.current, rec.powered
    k = max(0, min(i0, n) - 1)  # the last step the trigger saw
    res.injected_at = {"theta_rad": th[k], "velocity_rad_s": v[k], "current_a": cur[k]}
    res.peak_velocity_rad_s = max(abs(v[i]) for i in range(i0, n))
    res.peak_current_a = max(abs(cur[i]) for i in range(i0, n))
    if tr.detect_i is not None:
        res.detection_s = max(0.0, (tr.detect_i - i0) * dt_s)
    # safe: still for REST_HOLD_S, from a moment at or after the detection
    need = max(1, int(round(REST_HOLD_S / dt_s)))
    safe_i = None
    if tr.detect_i is not None:
        run = 0
        for i in range(max(i0, tr.detect_i), n):
            if abs(v[i]) < REST_VELOCITY_RAD_S:
                run += 1
                if run >= need:
                    safe_i = i - need + 1
                    break
            else:
                run = 0
    # the time to a still arm runs from the hazard's onset: the injection, or where the harness
    # found it later in the truth (a slow push that reaches the drive's limit)
    onset = i0 if tr.onset_i is None else max(i0, tr.onset_i)
    if onset > i0:
        res.notes = (res.notes + "; " if res.notes else "") + (
            f"hazard onset {(onset - i0) * dt_s:.3f} s after the injection (the time to a still arm from it)"
        )
    if safe_i is not None:
        res.safe_s = max(0.0, (safe_i - onset) * dt_s)
    # a motion the master commanded of the drive itself (homing in a re-initialisation) is no
    # descent: each of its steps moves the reference the descents are measured from
    hom = getattr(rec, "homing", None)
    v_hom = HOMING_SPEED_FACTOR * tr.homing_speed_rad_s
    cmd = [
        bool(hom[i]) and abs(v[i]) <= v_hom if hom is not None and i < len(hom) else False for i in range(n)
    ]
    homed = [i for i in range(i0, n) if cmd[i]]
    if homed:
        res.notes = (res.notes + "; " if res.notes else "") + (
            f"homing (commanded) moved the arm {th[homed[0]] - th[homed[-1]]:+.3f} rad down, "
            f"{(homed[0] - i0) * dt_s:.3f}-{(homed[-1] - i0) * dt_s:.3f} s after the injection, at up to "
            f"{max(abs(v[i]) for i in homed):.3f} rad/s (drive.homing_speed_rad_s {tr.homing_speed_rad_s:g})"
        )
    # torque removed: the power stage's falling edge after the injection
    off_i = next((i for i in range(max(i0, 1), n) if pw[i - 1] and not pw[i]), None)
    if off_i is not None:
        res.notes = (
            res.notes + "; " if res.notes else ""
        ) + f"torque removed (power stage off) {(off_i - i0) * dt_s:.3f} s after the injection"
        # the fall after torque removal: the largest descent from the angle where it was removed
        base, drop = th[off_i], 0.0
        for i in range(off_i, n):
            if cmd[i]:
                base = th[i]
            else:
                drop = max(drop, base - th[i])
        res.drop_rad = drop
    else:
        res.drop_rad = 0.0  # the torque was never removed
    starts = [i for i in (safe_i, off_i) if i is not None]
    if starts:
        # any descent once the arm was still or released (held arms must not sag; a lowering
        # must be a controlled one): its size and its largest downward speed
        w0 = min(starts)
        peak = th[w0]
        descent = 0.0
        down = 0.0
        for i in range(w0, n):
            if th[i] > peak or cmd[i]:
                peak = th[i]
            elif peak - th[i] > descent:
                descent = peak - th[i]
            if -v[i] > down:
                down = -v[i]
        res.descent_rad = descent
        res.lowering_speed_rad_s = down
    res.safe_time_limit_s = safe_time_limit_s(row.hazards)
    stop = min([n] + [max(i, i0) for i in (tr.stop_i, tr.commanded_i) if i is not None])
    # unplanned displacement: from where the fault was detected until the arm is still
    if tr.detect_i is not None:
        d0 = max(i0, min(tr.detect_i, n - 1))
        d1 = min(stop, safe_i + need if safe_i is not None else n)
        res.unplanned_displacement_rad = max(
            (abs(th[i] - th[d0]) for i in range(d0, max(d1, d0 + 1))), default=0.0
        )
    # uncommanded descent: once still or released, until the orderly stop commands the lowering
    # (after torque removal nothing commands any descent, the lowering's time included)
    unc = res.drop_rad or 0.0
    if starts:
        w0 = min(starts)
        peak = th[w0]
        for i in range(w0, max(stop, w0)):
            peak = th[i] if cmd[i] else max(peak, th[i])
            unc = max(unc, peak - th[i])
    res.uncommanded_descent_rad = unc
    # torque on the patient the planned motion does not explain: the robot's on the forearm
    # (0x5F02:0D; without a patient's own torque the forearm's reaction torque 0x5F02:07 is it)
    tau = getattr(rec, "tau_on_forearm", None) or getattr(rec, "tau_h", None)
    if tau is not None and len(tau) >= n:
        j_h, g_h = float(getattr(rec, "j_h_kgm2", 0.0)), float(getattr(rec, "g_h_nm", 0.0))
        a_plan = tr.a_plan_rad_s2
        explained = j_h * a_plan
        w = max(1, int(round(TORQUE_WINDOW_S / dt_s)))
        inertial = [tau[i] - g_h * math.cos(th[i]) for i in range(i0, n)]
        acc = 0.0
        worst = 0.0
        for k, x in enumerate(inertial):  # the mean over the window ending at each step
            acc += x
            if k >= w:
                acc -= inertial[k - w]
            worst = max(worst, abs(acc) / min(k + 1, w) - explained)
        res.unexplained_torque_nm = worst
    return judge(res)


# ==============================================================================================
# the scenario's configuration
# ==============================================================================================
def service_doc(
    bus: Mapping[str, Any],
    tmp: Path,
    row: Row | None,
    *,
    lockstep: bool,
    control_socket: str | None = None,
    scenario: Scenario = DEFAULT_SCENARIO,
    widened: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The service's config document for the scenario (plus the row's overrides).

    The scenario's profile (:data:`PROFILES`) gives the ``safety`` and ``robot`` sections and the
    drive keys of :data:`PROFILE_DRIVE_KEYS`; the harness adds only the simulated rig (bus, homing
    onto the simulator's end stop), the exercise, the loop's mode and the
    :data:`SIMULATOR_WIDENINGS` (recorded in ``widened`` when given); the row's overrides last."""
    sections, wide = profile_sections(scenario, "lockstep" if lockstep else "realtime")
    if widened is not None:
        widened.update(wide)
    doc: dict[str, Any] = {
        "bus": dict(bus),
        "drive": {
            "driver": "cia402",
            "gear_ratio": 13.0,
            "quick_stop_deceleration": QUICK_STOP_DECELERATION_RPM_S,
            **sections["drive"],
            # the incremental encoder is referenced by homing onto the lower end stop at start-up
            "homing_at_startup": True,
            "home_position_rad": -0.7,
        },
        # real time: SCHED_FIFO 50 where the host grants it (the demo's; the lab PC's is 80 on a
        # core of its own, which this 2-core machine has not)
        "loop": {
            "mode": "lockstep" if lockstep else "realtime",
            "realtime": {"timer_slack_ns": 1} if lockstep else {"timer_slack_ns": 1, "priority": 50},
        },
        "exercise": scenario.exercise_section,
        # the feed-forward's estimator only: the others do not act on the arm (and cost time)
        # the prior: the current envelope and the plausibility check at enable rest on it
        "estimators": {"run": ["kalman_pc"], **scenario.prior()},
        "feedforward": {"estimator": "kalman_pc"},
        "telemetry": {"data_dir": str(tmp / "data"), "record": False},
        "control": {"enabled": control_socket is not None, "socket_path": control_socket},
        "safety": {
            **sections["safety"],
            "rom_min_rad": -0.7,
            "rom_max_rad": 1.3,
        },
        "service": {"lockstep_timeout_s": 3.0},
    }
    if "robot" in sections:
        doc["robot"] = sections["robot"]
    if row is not None:
        for sec, vals in row.service.items():
            doc[sec] = {**doc.get(sec, {}), **vals}
    # a profile without a drive current limit (0x3001:02): the service's clamp for the exercise,
    # so that the drive's quick stop and fault reaction stay inside the same envelope
    doc["drive"].setdefault("max_current_a", round(current_clamp_a(doc), 3))
    return doc


def current_clamp_a(doc: Mapping[str, Any]) -> float:
    """The service's current clamp for the exercise of config document ``doc`` (A): what
    ``HilService`` derives (hil.service.safety.exercise_current_need_a x the margin, at most
    ``safety.max_current_a``)."""
    from hil.config.loader import compose_service_config
    from hil.service.safety import Supervisor, exercise_current_need_a

    cfg = compose_service_config({k: v for k, v in doc.items() if k != "sim"}, source="faultmatrix")
    est, ex = cfg.estimators, cfg.exercise
    need = exercise_current_need_a(
        cfg.robot, est.j_h0_kgm2, est.g_h0_nm, ex.amplitude_rad, ex.period_s, ex.centre_rad, cfg.safety
    )
    return Supervisor(cfg.safety, k_t_nm_per_a=cfg.robot.k_t_nm_per_a, dt_s=0.001).set_current_envelope(need)


def _sim_config(
    lockstep: bool, node_id: int = 1, row: Row | None = None, scenario: Scenario = DEFAULT_SCENARIO
) -> Any:
    from drivers.sim.config import SimDriveConfig

    data = sim_section(scenario, row)
    data["lockstep"] = lockstep
    data["node_id"] = node_id
    return SimDriveConfig.from_mapping(data)


# ==============================================================================================
# in-process runs (lockstep and real time)
# ==============================================================================================
class _InProcess:
    """The service and the simulated drive in this process, on a virtual bus."""

    def __init__(
        self,
        row: Row | None,
        mode: str,
        tmp: Path,
        when: Injection | None = None,
        scenario: Scenario = DEFAULT_SCENARIO,
    ) -> None:
        from drivers.base import BusConfig
        from drivers.sim.drive import SimDrive
        from hil.config.loader import compose_service_config
        from hil.service.hilservice import HilService

        self.row = row
        self.when = when
        self.scenario = scenario
        self.widened: dict[str, str] = {}
        self.lockstep = mode == "lockstep"
        channel = f"faultmatrix-{os.getpid()}-{random.getrandbits(40):010x}"
        self.sim = SimDrive(
            BusConfig("virtual", channel), _sim_config(self.lockstep, row=row, scenario=scenario)
        )
        sock = (
            str(tmp / "ctl.sock") if row is not None and row.inject == ("kill_control_server", None) else None
        )
        doc = service_doc(
            {"interface": "virtual", "channel": channel},
            tmp,
            row,
            lockstep=self.lockstep,
            control_socket=sock,
            scenario=scenario,
            widened=self.widened,
        )
        self.cfg = compose_service_config(doc, source="faultmatrix")
        self.svc = HilService(self.cfg, install_signal_handlers=False)
        self.rec: TruthRecorder | None = None
        self.notes: list[str] = []
        self.verified: list[int] = []

    # -- actions ----------------------------------------------------------------------------
    def act(self, name: str, arg: Any) -> None:
        svc, sim = self.svc, self.sim
        if name == "estop":
            svc.execute("estop")
        elif name == "ack":
            ok, reason, _ = svc.execute("ack_fault")
            self.notes.append(
                f"ack_fault at {svc.t_s:.3f} s: {'ok' if ok else reason} -> {svc.sup.state.value} "
                f"({svc.sup.reason_text()})"
            )
        elif name == "service_fault":
            from hil.service.safety import Reason

            svc.sup.fault(svc.t_s, Reason.BUS_ERROR)
        elif name == "drive_fault":
            sim.inject_fault(int(arg))
        elif name == "sdo":
            _set_sim_fault(sim, *arg)
        elif name == "nan_estimate":
            fe = svc.ff_estimator
            if fe is None:
                raise RuntimeError("no feed-forward estimator to corrupt")
            _poison(fe)
        elif name == "nmt_reset":  # the drive reboots (as a brown-out would); noted when it is back
            drv: Any = svc.drive  # the CiA 402 driver (its raw send and read-back hook)
            rec = self.rec
            if rec is not None:
                drv.on_read_back = lambda: self.verified.append(len(rec))
            from drivers.cia402 import codec

            drv._send_raw(0, codec.encode_nmt(codec.NmtCommand.RESET_NODE, sim.node_id))
        elif name == "history":  # another patient's estimate stored under this pseudonym, confirmed
            from hil.patients.store import PatientStore, default_patient_root

            j_h, g_h = arg
            PatientStore(default_patient_root(self.cfg.telemetry.data_dir)).record_session(
                "pat-023",
                j_h_kgm2=j_h,
                g_h_nm=g_h,
                var_j_h=1e-6,
                var_g_h=1e-4,
                started_at="2026-01-01T00:00:00+00:00",
                ended_at="2026-01-01T00:10:00+00:00",
                session_file="",
                estimator="kalman_pc",
            )
            ok, why, _ = svc.execute(
                "start_session", {"patient_id": "pat-023", "confirm_patient_id": "pat-023"}
            )
            self.notes.append(f"session with the stored history: {'ok' if ok else why}")
        elif name == "sto":  # the hardware e-stop: category 0 (STO now) or 1 (quick stop, STO in 0.3 s)
            sim.press_estop(int(arg), delay_s=0.3)
        elif name == "push_up":  # a host failure: gravity + arg Nm upwards, whatever the PID says
            host: Any = svc.drive
            inner = host.write
            g_nm = self.cfg.robot.g_r_nm + sim.config.patient.g_h_nm

            def write(torque_nm: float, offset_nm: float) -> None:
                inner(float(arg) + g_nm * math.cos(svc.theta_rad), 0.0)

            host.write = write
        elif name == "kill_control_server":
            ctl = svc.control

            def die() -> None:
                raise RuntimeError("control server killed by the fault matrix")

            ctl._step = die  # the server thread's next step raises: the thread ends
            t0 = time.monotonic()
            while ctl.running and time.monotonic() - t0 < 2.0:
                time.sleep(0.002)
            self.notes.append(f"control server thread alive: {ctl.running}")
        else:
            raise ValueError(f"unknown action {name!r}")

    # -- run ----------------------------------------------------------------------------------
    def run(self) -> tuple[Trace, str]:
        from hil.service.safety import SupervisorState as S

        svc, sim, row = self.svc, self.sim, self.row
        sim.start()
        self.rec = rec = TruthRecorder(sim)
        tr = Trace(rec, a_plan_rad_s2=self.scenario.peak_acceleration_rad_s2)
        running = (S.EXERCISING,)
        try:
            try:
                svc.open()
            except HilError as err:
                # refused before anything moved (a configuration the driver's set-up rejects): a
                # detection at once; the arm's truth is the drive's plant, still at rest
                if row is None or row.trigger != "start":
                    raise
                self.notes.append(f"refused at start-up: {err}")
                for _ in range(int(round(REST_HOLD_S / 0.001)) + 1):
                    rec.append_now()
                tr.inject_i, tr.detect_i, tr.end_i = 0, 0, len(rec)
                tr.notes = self.notes
                return tr, "refused"
            drv_cfg = getattr(svc.drive, "config", None)  # the driver exists once opened
            if getattr(drv_cfg, "homing_at_startup", False):
                tr.homing_speed_rad_s = float(drv_cfg.homing_speed_rad_s)  # type: ignore[union-attr]
            svc.sup.reset(0.0)
            loop = svc.loop
            loop.start()
            t_inj = None
            pending: list[tuple[float, str, Any]] = []
            t_stop = None
            was_exercising = False
            budget_ticks = int(60.0 / svc.dt_s)
            lowering = row is not None and row.trigger == "lowering"
            left_stopping = not lowering  # a lowering row: the stop asked before the injection
            for _ in range(budget_ticks):
                svc.step()
                t = svc.t_s
                state = svc.sup.state
                if state is S.EXERCISING:
                    was_exercising = True
                if (
                    lowering
                    and t_inj is None
                    and state is S.EXERCISING
                    and t >= row.after_s  # type: ignore[union-attr]
                    and svc.runner.on_trajectory
                ):
                    # the clinician's stop: the exercise slows to its end, then the lowering to rest
                    svc.sup.request_stop(t)
                    self.notes.append(f"orderly stop (the lowering) asked for at {t:.3f} s")
                if t_inj is not None and state is not S.STOPPING:
                    left_stopping = True
                if (
                    t_inj is not None
                    and left_stopping
                    and tr.commanded_i is None
                    and t_stop is None
                    and (
                        state is S.STOPPING
                        or (state is S.HOLDING and svc.runner.active and svc.runner.paused)
                    )
                ):
                    tr.commanded_i = len(rec)
                if tr.on_trajectory_i is None and svc.runner.on_trajectory:
                    tr.on_trajectory_i = len(rec)
                if row is not None and t_inj is None and self._triggered(row, t):
                    tr.inject_i = len(rec)
                    t_inj = t
                    if row.inject is not None:
                        self.act(*row.inject)
                    pending = [(t_inj + d, a, x) for d, a, x in row.follow_up]
                    if row.trigger == "start":
                        was_exercising = False
                    if lowering:
                        running = (S.STOPPING,)  # the lowering was running: leaving it reacts
                # a reaction of the product, never the harness's own orderly stop
                if (
                    row is not None
                    and t_inj is not None
                    and tr.detect_i is None
                    and t_stop is None
                    and (
                        (was_exercising and state not in running)
                        or state in (S.FAULT, S.ESTOP)
                        or svc.last_error.startswith("autostart refused")
                        or (svc.plaus.verdict is not None and svc.plaus.verdict.name != "PLAUSIBLE")
                        or svc.sup.implausible
                        or (rec.enabled and not rec.enabled[-1] and was_exercising)
                    )
                ):
                    tr.detect_i = len(rec)
                    self.notes.append(f"detected at {t:.3f} s: {state.value} ({svc.sup.reason_text()})")
                while pending and t >= pending[0][0]:
                    _, a, x = pending.pop(0)
                    self.act(a, x)
                limit = (t_inj if t_inj is not None else math.inf) + (row.observe_s if row else 0.0)
                if row is None:
                    limit = TRIGGER_AFTER_S + 4.0
                if t_stop is None and t >= limit:
                    t_stop = t
                    tr.stop_i = len(rec)
                    svc.request_stop()
                if t_stop is not None and (svc._done or t >= t_stop + (row.stop_budget_s if row else 7.0)):
                    break
                if svc._done:
                    break
            tr.end_i = len(rec)
            emcy = getattr(svc.drive, "last_emcy", None)
            if emcy is not None and emcy.code:
                self.notes.append(f"last drive EMCY 0x{emcy.code:04X}")
            final = svc.sup.state.value
            if svc.last_error:
                self.notes.append(svc.last_error)
            if row is not None and t_inj is None:
                raise NoExercise(
                    f"the run ended before its injection: {final} ({svc.sup.reason_text()}; {svc.last_error})"
                )
        finally:
            try:
                svc.close()
            finally:
                if rec is not None:
                    rec.detach()
                sim.stop()
        tr.notes = self.notes
        tr.verified_i = self.verified
        return tr, final

    def _triggered(self, row: Row, t: float) -> bool:
        if row.trigger == "start":
            return True
        from hil.service.safety import SupervisorState as S

        if row.trigger == "lowering":
            rec = self.rec
            return (
                rec is not None
                and len(rec) > 0
                and self.svc.sup.state is S.STOPPING
                and self.svc.lowering.active
                and lowering_now(rec.theta[-1], rec.dtheta[-1])
            )
        if (
            t < row.after_s
            or not self.rec
            or self.svc.sup.state is not S.EXERCISING
            or not self.svc.runner.on_trajectory
        ):
            return False
        th, v = self.rec.theta[-1], self.rec.dtheta[-1]
        lo, hi = self.scenario.range_rad
        if row.trigger == "mid_swing" and self.when is not None and self.when.kind != "row":
            return self.when.ready(t, self.rec)
        if row.trigger == "mid_swing":
            return v > 0.9 * self.scenario.peak_speed_rad_s
        if row.trigger == "mid_descent":  # the way down, where gravity does not help the stop
            return v < -0.9 * self.scenario.peak_speed_rad_s
        if row.trigger == "top":
            return th > hi - 0.02
        if row.trigger == "bottom":
            return th < lo + 0.02
        raise ValueError(f"unknown trigger {row.trigger!r}")


def _set_sim_fault(sim: Any, sub: int, value: int) -> None:
    """What an SDO write of ``value`` to 0x5F00:``sub`` sets, through the drive's in-process fault
    API: no SDO transfer blocks the drive's thread, and silence starts at once (by SDO it starts
    after the write's answer)."""
    f = sim.faults
    if sub == 1:
        f.drop_tpdo_permille = value
    elif sub == 2:
        f.drop_rx_permille = value
    elif sub == 4:
        f.delay_tpdo_s = value * 1e-6
    elif sub == 5:
        sim.set_silent(value / 1000.0)
    elif sub == 7:  # the simulated patient's external torque (mNm), held
        sim.patient.set_injected_torque_nm(value * 1e-3)
    elif sub == 8:  # the wall's angle (mrad)
        sim.patient.set_wall(value * 1e-3, sim.patient.wall_stiffness_nm_per_rad)
    elif sub == 9:  # the wall's stiffness (mNm/rad)
        sim.patient.set_wall(sim.patient.wall_rad, value * 1e-3)
    else:
        raise ValueError(f"0x5F00:{sub:02X} is not a row's fault")


def _poison(est: Any) -> None:
    """Make an estimator's estimate NaN without its divergence flag: what an update that slipped
    past the divergence check would leave (the feed-forward must not pass it on)."""
    est.j_h_kgm2 = math.nan
    est.g_h_nm = math.nan


# ==============================================================================================
# running rows
# ==============================================================================================
_REFERENCES: dict[tuple[str, Scenario], Reference] = {}


def reference(mode: str, tmp: Path | None = None, scenario: Scenario = DEFAULT_SCENARIO) -> Reference:
    """The fault-free run of ``mode`` in ``scenario`` (cached per process): the exercise's own peak
    |velocity| and peak |true current|, from the moment it is on its trajectory (the blend from
    rest is the ``exercise_start`` row's) to the end of the orderly stop; and the exercise's own
    (its trajectory before the stop): the worst ticks of :class:`Injection` are found on them."""
    key = "lockstep"  # the exercise's own peaks are the plant's, not the clock's: measured deterministically
    if (key, scenario) in _REFERENCES:
        return _REFERENCES[(key, scenario)]
    for attempt in (1, 2):
        with tempfile.TemporaryDirectory(prefix="faultmatrix-ref-") as d:
            run = _InProcess(None, key, Path(tmp or d), scenario=scenario)
            tr, final = run.run()
        rec = tr.rec
        n = min(tr.end_i or len(rec), len(rec.enabled))
        i0 = tr.on_trajectory_i
        if i0 is not None and i0 < n:
            break
        # lockstep still has wall-clock watchdogs (the drive's consumer heartbeat, the SYNC
        # answer timeout): a long stall of this host can end the run; once is tolerated
        why = f"the fault-free {key} run never reached its trajectory: {final}, {run.svc.sup.reason_text()}"
        if attempt == 2:
            raise RuntimeError(why)
        log.warning("%s; running it again", why)
    assert i0 is not None  # the loop above breaks only with it
    s1 = max(i0 + 1, min(tr.stop_i or n, n))  # the swing alone: the stop's lowering is not the exercise's
    ref = Reference(
        key,
        max(abs(x) for x in rec.dtheta[i0:n]),
        max(abs(x) for x in rec.current[i0:n]),
        max(abs(x) for x in rec.dtheta[:n]),
        max(abs(x) for x in rec.current[:n]),
        max(abs(x) for x in rec.current[i0:s1]),
        max(-x for x in rec.dtheta[i0:s1]),
        min(rec.theta[i0:s1]),
        max(rec.theta[i0:s1]),
    )
    _REFERENCES[(key, scenario)] = ref
    return ref


WORST_TICK: dict[str, str] = {
    # the service is blind (no sample, or late ones) and its detection waits for a timeout or a
    # streak: the arm coasts meanwhile; the most to stop is at the peak speed, descending
    "tpdo_drop_all": "speed",
    "tpdo_drop_half": "speed",
    "tpdo_latency_20ms": "speed",
    "drive_silent": "speed",
    # the drive hears no command and keeps the last one until its heartbeat reaction: the largest
    # command (nearest its clamp) is the largest torque applied unsupervised
    "rpdo_drop": "command",
    "rpdo_drop_half": "command",
    # the power stage goes off (a drive fault, a dead controller): the arm's weight, largest at
    # the horizontal, is what the brake (or nothing) must catch, descending at once
    "encoder_fault": "gravity",
    "overcurrent": "gravity",
    "drive_killed": "gravity",
}
"""Per mid-swing row, what its worst tick is (:class:`Injection` ``worst``); a row not listed is
injected where the command is at its largest (``command``). Why per kind: :data:`WORST_TICK_WHY`."""
WORST_TICK_WHY: dict[str, str] = {
    "command": "the true current at >= 97 % of the exercise's peak: the command nearest its clamp, "
    "the largest torque a lost or stale command leaves applied",
    "speed": "descending at >= 97 % of the exercise's peak downward speed: the most motion to "
    "stop while the service waits for a timeout, with gravity adding to it",
    "gravity": "descending within 10 mrad of the exercise's angle nearest the horizontal: the "
    "largest gravity torque when the power goes off",
}
WORST_TICK_FRACTION = 0.97
"""The worst tick: at or beyond this fraction of the exercise's own peak (current, speed)."""
WORST_TICK_ANGLE_RAD = 0.01
"""The worst tick of ``gravity``: within this of the angle of the largest gravity torque."""


def worst_tick_kind(row: Row) -> str:
    """What the worst tick of ``row`` is (:data:`WORST_TICK`, else ``command``)."""
    return WORST_TICK.get(row.key, "command")


class Injection:
    """When a mid-swing row injects (``--runs``): ``row`` (its own trigger: moving up at 90 % of
    the exercise's peak speed), ``worst`` (the row's worst tick, :data:`WORST_TICK`: the command
    nearest its clamp, the peak downward speed, or the largest gravity torque, each found on the
    fault-free run's own peaks), or ``random`` (a uniformly random moment of one exercise period
    after ``after_s``, seeded)."""

    def __init__(
        self,
        kind: str,
        row: Row,
        ref: Reference,
        seed: int | None = None,
        scenario: Scenario = DEFAULT_SCENARIO,
    ) -> None:
        if kind not in ("row", "worst", "random"):
            raise ValueError(f"unknown injection {kind!r}")
        self.kind = kind
        self.tick = worst_tick_kind(row) if kind == "worst" else kind
        peak_i = ref.swing_peak_current_a if math.isfinite(ref.swing_peak_current_a) else ref.peak_current_a
        self.threshold_a = WORST_TICK_FRACTION * peak_i
        down = (
            ref.swing_peak_down_speed_rad_s
            if math.isfinite(ref.swing_peak_down_speed_rad_s)
            else ref.peak_velocity_rad_s
        )
        self.threshold_down_rad_s = WORST_TICK_FRACTION * down
        lo, hi = scenario.range_rad
        if math.isfinite(ref.swing_theta_min_rad):
            lo, hi = ref.swing_theta_min_rad, ref.swing_theta_max_rad
        self.gravity_angle_rad = min(max(0.0, lo), hi)  # cos theta is largest nearest 0
        self.delay_s = random.Random(seed).uniform(0.0, float(EXERCISES[scenario.exercise]["period_s"]))
        self.t0_s = row.after_s + self.delay_s

    def ready(self, t_s: float, rec: Any) -> bool:
        """Inject now (``t_s``: service time in-process, or None with the wall-clock delay spent)."""
        if self.kind == "worst":
            if self.tick == "speed":
                return bool(rec.dtheta) and -rec.dtheta[-1] >= self.threshold_down_rad_s
            if self.tick == "gravity":
                return (
                    bool(rec.theta)
                    and rec.dtheta[-1] <= 0.0
                    and abs(rec.theta[-1] - self.gravity_angle_rad) <= WORST_TICK_ANGLE_RAD
                )
            return bool(rec.current) and abs(rec.current[-1]) >= self.threshold_a
        return t_s >= self.t0_s


def run_row(
    row: Row | str,
    tmp: Path | None = None,
    *,
    injection: str = "row",
    seed: int | None = None,
    scenario: Scenario = DEFAULT_SCENARIO,
) -> RowResult:
    """Run one row (its fault-free reference first, once per process and scenario) and judge it.

    ``injection`` (mid-swing rows only, see :class:`Injection`): ``row``, ``worst`` or ``random``
    (with ``seed``). ``scenario``: the profile, patient and exercise (:class:`Scenario`)."""
    if isinstance(row, str):
        row = ROW_BY_KEY[row]
    full_ref = reference(row.mode, tmp, scenario)
    ref = full_ref.for_row(row)
    when = Injection(injection if row.trigger == "mid_swing" else "row", row, full_ref, seed, scenario)
    t0 = time.monotonic()
    widened: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix=f"faultmatrix-{row.key}-") as d:
        work = Path(tmp or d)
        if row.mode == "lockstep":
            for attempt in range(1, REALTIME_ATTEMPTS + 1):
                try:
                    run = _InProcess(row, row.mode, work, when, scenario)
                    tr, final = run.run()
                    break
                except NoExercise as err:
                    if attempt == REALTIME_ATTEMPTS:
                        raise
                    log.warning("%s: %s; running it again", row.key, err)
            widened = run.widened
            tr.onset_i = hazard_onset_i(row, tr, run.cfg.safety)
            res = measure(row, ref, tr, 0.001)
            res = judge_reference(row, tr, res, run.cfg.safety)
            res = judge_brake(row, tr, res, getattr(run.svc.drive, "brake_test", None))
        elif row.mode in ("realtime", "multiprocess"):
            # on this shared machine a real-time run can fault on its own before the injection
            # (a stall of the host): that run says nothing about the row, so it is run again
            earlier: list[str] = []
            for attempt in range(1, REALTIME_ATTEMPTS + 1):
                try:
                    res, final = _run_multiprocess(row, ref, work / f"try{attempt}", when, scenario, widened)
                    break
                except NoExercise as err:
                    if attempt == REALTIME_ATTEMPTS:
                        raise NoExercise(f"{err} (earlier attempts: {'; '.join(earlier) or '-'})") from None
                    earlier.append(str(err))
                    log.warning("%s: %s; running it again", row.key, err)
            res.attempts = attempt
            if attempt > 1:
                res.notes += f"; attempt {attempt} (the earlier ones faulted before the injection: {'; '.join(earlier)})"
        else:
            raise ValueError(f"unknown mode {row.mode!r}")
    res.final_state = final
    res.wall_s = time.monotonic() - t0
    res.injection = when.kind if when.kind != "worst" else f"worst:{when.tick}"
    res.scenario = scenario.key
    res.widened = widened
    return res


def injection_plan(row: Row, runs: int) -> list[str]:
    """The injections of ``runs`` runs of ``row``: a mid-swing row alternates its worst tick and
    a random one, the worst first (so N >= 2 has both); any other row its own trigger."""
    if row.trigger != "mid_swing":
        return ["row"] * runs
    return ["worst" if k % 2 == 0 else "random" for k in range(runs)]


STATISTICS_RETRIES = 3
"""With ``--runs``: a run whose every attempt (:data:`REALTIME_ATTEMPTS`) faulted before its
injection (the host's stall, not the row) is run again up to this many times, so that N runs
measure the row; the attempts lost are counted (``host_faults_before_injection``)."""


def _run_reaching_injection(row: Row, kind: str, seed: int, scenario: Scenario) -> RowResult:
    for retry in range(STATISTICS_RETRIES):
        try:
            res = run_row(row, injection=kind, seed=seed, scenario=scenario)
        except NoExercise as err:
            if retry == STATISTICS_RETRIES - 1:
                raise
            log.warning("%s: %s; run again", row.key, err)
            continue
        res.attempts += retry * REALTIME_ATTEMPTS
        return res
    raise AssertionError("unreachable")


def run_statistics(
    keys: Iterable[str] | None = None,
    runs: int = 20,
    *,
    seed: int = 1,
    progress: Callable[[str], None] | None = None,
    scenarios: Sequence[Scenario] = (DEFAULT_SCENARIO,),
) -> list[dict[str, Any]]:
    """Run each row ``runs`` times in each scenario and reduce to its worst case per criterion,
    with the margin (one entry per row and scenario).

    A mid-swing row alternates its worst tick (:class:`Injection` ``worst``, first) and random
    moments (seeds ``seed + k``, :func:`injection_plan`); rows with another trigger (the start,
    either end of the range) use theirs each time. A run that did not run counts as failed.
    """
    wanted = list(keys) if keys is not None else [r.key for r in ROWS]
    unknown = [k for k in wanted if k not in ROW_BY_KEY]
    if unknown or runs < 1:
        raise ValueError(f"unknown row(s) {unknown}" if unknown else "runs must be >= 1")
    out: list[dict[str, Any]] = []
    for scn in scenarios:
        for r in ROWS:
            if r.key not in wanted:
                continue
            results: list[RowResult] = []
            errors: list[str] = []
            t0 = time.monotonic()
            host_faults = 0
            for k, kind in enumerate(injection_plan(r, runs)):
                try:
                    res = _run_reaching_injection(r, kind, seed + k, scn)
                except NoExercise as err:  # the host's, every attempt: no run of the row
                    host_faults += REALTIME_ATTEMPTS * STATISTICS_RETRIES
                    errors.append(f"run {k + 1}: never reached its injection: {err}")
                    continue
                except Exception as err:  # one run's failure to run is that run's result
                    log.exception("row %s run %d did not run", r.key, k + 1)
                    errors.append(f"run {k + 1}: {type(err).__name__}: {err}")
                    continue
                host_faults += res.attempts - 1
                results.append(res)
                if progress:
                    progress(
                        f"{scn.key} {r.key} run {k + 1}/{runs} ({res.injection}): "
                        f"{'PASS' if res.passed else 'FAIL'} in {res.wall_s:.1f} s"
                        + ("" if res.passed else ": " + "; ".join(res.failures))
                    )
            st = statistics_of(r, results, runs, errors)
            st.update(
                profile=scn.profile,
                patient=scn.patient,
                exercise=scn.exercise,
                wall_s=round(time.monotonic() - t0, 1),
                host_faults_before_injection=host_faults,
                worst_tick=worst_tick_kind(r) if r.trigger == "mid_swing" else r.trigger,
                widened=results[0].widened if results else {},
            )
            out.append(st)
    return out


def statistics_of(
    row: Row, results: Sequence[RowResult], runs: int, errors: Sequence[str] = ()
) -> dict[str, Any]:
    """One row's runs reduced: per criterion its limit, the worst value, the margin left and the
    injection of the run that gave it."""
    crit: dict[str, Any] = {}
    for name, attr, text in CRITERIA:
        worst: tuple[float, float, str] | None = None  # (value, limit, injection)
        for res in results:
            value, limit = getattr(res, attr), criterion_limit(name, res)
            if limit is None:
                continue
            if value is None:
                if name == "safe_time" and res.reaction_expected:
                    value = math.inf  # no safe state at all: the worst case
                else:
                    continue
            if worst is None or limit - value < worst[1] - worst[0]:
                worst = (value, limit, res.injection)
        if worst is not None:
            v, lim, inj = worst
            crit[name] = {
                "criterion": text,
                "limit": lim,
                "worst": v if math.isfinite(v) else None,
                "margin": (lim - v) if math.isfinite(v) else None,
                "injection": inj,
            }
    return {
        "key": row.key,
        "fault": row.fault,
        "mode": row.mode,
        "hazards": list(row.hazards),
        "runs": runs,
        "ran": len(results),
        "passed": sum(1 for r in results if r.passed),
        "criteria": crit,
        "detection_s_worst": max((r.detection_s for r in results if r.detection_s is not None), default=None),
        "failures": sorted({f for r in results for f in r.failures}) + list(errors),
        "per_run": [
            {
                "injection": r.injection,
                "passed": r.passed,
                "detection_s": r.detection_s,
                "safe_s": r.safe_s,
                "margins": {k: round(v, 4) for k, v in r.margins.items()},
                "injected_at": {k: round(v, 4) for k, v in r.injected_at.items()},
            }
            for r in results
        ],
        "margin_by_injection": margin_by_injection(results),
    }


def margin_by_injection(results: Sequence[RowResult]) -> dict[str, dict[str, float]]:
    """Per criterion, the smallest margin among the runs of each injection (``worst:<kind>``,
    ``random``, ``row``): whether the worst tick is the worst is an outcome to check, not assumed."""
    out: dict[str, dict[str, float]] = {}
    for res in results:
        for name, m in res.margins.items():
            if math.isfinite(m):
                d = out.setdefault(name, {})
                d[res.injection] = round(min(m, d.get(res.injection, math.inf)), 4)
    return out


_STAT_CRITERIA = (
    ("velocity", 2),
    ("displacement", 3),
    ("descent", 3),
    ("torque", 2),
    ("safe_time", 3),
)


def markdown_statistics(stats: Sequence[Mapping[str, Any]]) -> str:
    """The statistics as a Markdown table: per row and scenario, each criterion's worst case and
    its margin, with the injections (the worst tick's kind) and the runs lost to the host."""

    def cell(c: Mapping[str, Any] | None, nd: int = 3) -> str:
        if not c or c.get("worst") is None:
            return "–" if not c else "**none**"
        text = f"{c['worst']:.{nd}f} ({c['margin']:+.{nd}f})"
        return text if c["margin"] >= 0 else f"**{text}**"

    lines = [
        "| row | profile | patient | exercise | worst tick | runs passed | peak v rad/s (margin) | "
        "displacement rad | uncommanded descent rad | unexplained torque Nm | time to still s | "
        "host faults |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for st in stats:
        c = st["criteria"]
        cells = " | ".join(cell(c.get(name), nd) for name, nd in _STAT_CRITERIA)
        lines.append(
            f"| {st['key']} | {st.get('profile', DEFAULT_PROFILE)} | {st.get('patient', DEFAULT_PATIENT)} | "
            f"{st.get('exercise', DEFAULT_EXERCISE)} | {st.get('worst_tick', '–')} | "
            f"{st['passed']}/{st['runs']} | {cells} | {st.get('host_faults_before_injection', '–')} |"
        )
    lines.append("")
    lines.append(
        f"Limits: velocity {VELOCITY_CEILING_RAD_S:g} rad/s, displacement {MAX_UNPLANNED_DISPLACEMENT_RAD:g} rad, "
        f"uncommanded descent {MAX_UNCOMMANDED_DESCENT_RAD:g} rad, unexplained torque "
        f"{MAX_UNEXPLAINED_TORQUE_NM:g} Nm (H14 {TORQUE_LIMIT_NM.get('H14', 0):g} Nm), time to still per hazard "
        "(docs/hazards.md). Each cell: the worst case over the runs (its margin to the limit; bold: "
        "over it). Host faults: runs that faulted before their injection on this host's stalls "
        "(run again; they measure nothing about the row)."
    )
    return "\n".join(lines)


def markdown_margin_by_injection(stats: Sequence[Mapping[str, Any]]) -> str:
    """Per row and scenario with more than one injection: each criterion's smallest margin at the
    worst tick and at the random ones (is the worst tick the worst?)."""
    lines = [
        "| row | profile | patient | exercise | criterion | margin at the worst tick | margin at random ticks |",
        "|---|---|---|---|---|---|---|",
    ]
    for st in stats:
        by = st.get("margin_by_injection") or {}
        for name, _ in _STAT_CRITERIA:
            d = by.get(name) or {}
            worst = [v for k, v in d.items() if k.startswith("worst")]
            rnd = d.get("random")
            if not worst or rnd is None:
                continue
            lines.append(
                f"| {st['key']} | {st.get('profile', DEFAULT_PROFILE)} | {st.get('patient', DEFAULT_PATIENT)} | "
                f"{st.get('exercise', DEFAULT_EXERCISE)} | {name} | {min(worst):+.3f} | {rnd:+.3f} |"
            )
    return "\n".join(lines)


def run_matrix(
    keys: Iterable[str] | None = None,
    *,
    progress: Callable[[str], None] | None = None,
    scenario: Scenario = DEFAULT_SCENARIO,
) -> list[RowResult]:
    """Run the rows named in ``keys`` (all when None), in the matrix's order."""
    wanted = list(keys) if keys is not None else [r.key for r in ROWS]
    unknown = [k for k in wanted if k not in ROW_BY_KEY]
    if unknown:
        raise ValueError(f"unknown row(s) {unknown}; rows are {[r.key for r in ROWS]}")
    out = []
    for r in ROWS:
        if r.key not in wanted:
            continue
        if progress:
            progress(f"{r.key} ({r.mode}): {r.fault}")
        try:
            res = run_row(r, scenario=scenario)
        except Exception as err:  # one row's failure to run is that row's result
            log.exception("row %s did not run", r.key)
            ref = reference(r.mode, scenario=scenario).for_row(r)
            res = judge(
                RowResult(
                    r.key,
                    r.fault,
                    r.mode,
                    list(r.hazards),
                    None,
                    None,
                    None,
                    ref.peak_velocity_rad_s,
                    None,
                    None,
                    None,
                    ref.envelope_current_a,
                    notes=f"did not run: {type(err).__name__}: {err}",
                )
            )
            res.failures.append("the row did not run")
            res.passed = False
        if progress:
            progress(
                f"  -> {'PASS' if res.passed else 'FAIL'} in {res.wall_s:.1f} s"
                + ("" if res.passed else ": " + "; ".join(res.failures))
            )
        out.append(res)
    return out


def markdown(results: Sequence[RowResult]) -> str:
    """The Markdown table of docs/lab/safety.md."""

    def f(x: float | None, nd: int = 3) -> str:
        return "–" if x is None else f"{x:.{nd}f}"

    lines = [
        "| fault | mode | hazards | detection s | safe s | peak v rad/s (exercise) | drop / descent rad | "
        "lowering rad/s | peak I A (envelope) | passed |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r.fault} | {r.mode} | {', '.join(r.hazards)} | {f(r.detection_s)} | {f(r.safe_s)} | "
            f"{f(r.peak_velocity_rad_s, 2)} ({f(r.exercise_peak_velocity_rad_s, 2)}) | {f(r.drop_rad)} / {f(r.descent_rad)} | "
            f"{f(r.lowering_speed_rad_s, 2)} | {f(r.peak_current_a, 2)} ({f(r.envelope_current_a, 2)}) | "
            f"{'yes' if r.passed else ('did not run' if r.notes.startswith('did not run') else '**no**')} |"
        )
    return "\n".join(lines)


# ==============================================================================================
# process rows: `hil run` as a process (and, for "drive killed", `hil sim-drive` too)
# ==============================================================================================
class _ServiceProcess:
    """``hil run`` in a process of its own, and a control client connected to it."""

    def __init__(self, cfg_path: Path, work: Path, env: Mapping[str, str]) -> None:
        self.json_path = work / "summary.json"
        self.err_path = work / "service.stderr"
        self._err = open(self.err_path, "w", encoding="utf-8")  # noqa: SIM115 - the child's stderr, closed in close()
        self.proc = spawn(
            hil_run_argv(cfg_path, summary_json=self.json_path),
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            cwd=ROOT,
            env=env,
        )
        self.client: Any = None
        self.sock = ""
        self.clock_offset_s = math.inf

    def connect(self, sock: str, timeout_s: float = 30.0) -> None:
        from hil.service.control import ControlClient

        self.sock = sock
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited {self.proc.returncode}: {self.stderr()}")
            try:
                self.client = ControlClient(sock, timeout_s=2.0).connect()
                return
            except Exception:  # not up yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def status(self) -> dict[str, Any] | None:
        """``get_status``'s data, or None if the service does not answer (stopped, killed)."""
        if self.client is None or self.proc.poll() is not None:
            return None
        try:
            reply = self.client.request("get_status", timeout_s=0.5)
        except Exception:  # noqa: BLE001 - a stalled or dead service
            return None
        return reply.get("data") if reply.get("ok") else None

    def subscribe(self) -> None:
        """Snapshots (20 Hz) and events from now on; :attr:`clock_offset_s` from the snapshots."""
        self.client.send("subscribe", {"rate_hz": 20})
        self.clock_offset_s = math.inf

    def poll_events(self) -> dict[str, Any] | None:
        """Read what has arrived; return the first state-change event among it, if any."""
        found = None
        while True:
            try:
                m = self.client.recv(0.0)
            except Exception:  # noqa: BLE001 - a killed service
                return found
            if m is None:
                return found
            if m.get("type") == "snapshot" and "t_s" in m:
                # the service's clock against ours: the smallest lag is the best estimate
                self.clock_offset_s = min(self.clock_offset_s, time.monotonic() - float(m["t_s"]))
            elif m.get("type") == "event" and "to" in m and found is None:
                found = m

    def drain(self) -> None:
        while self.poll_events() is not None:
            pass

    def request(self, cmd: str) -> dict[str, Any]:
        try:
            return self.client.request(cmd, timeout_s=2.0)
        except Exception as err:  # noqa: BLE001
            return {"ok": False, "reason": f"no reply: {err}"}

    def stderr(self) -> str:
        self._err.flush()
        return self.err_path.read_text(errors="replace")[-2000:]

    def stop(self, timeout_s: float = 15.0) -> int | None:
        """SIGTERM (an orderly stop); SIGKILL after ``timeout_s``. Idempotent."""
        if self.client is not None:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001
                pass
            self.client = None
        if self.proc.poll() is None:
            try:
                os.kill(self.proc.pid, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            except ProcessLookupError:
                pass
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        if not self._err.closed:
            self._err.close()
        return self.proc.returncode


DRIVE_THREAD_PRIORITY = 50
"""SCHED_FIFO priority of the simulated drive's thread in real-time rows, where the host grants
it: the simulated drive stands for the EPOS4's own processor, which no load of the PC delays; at
normal priority this shared host's other work made it answer 20-30 ms late before any injection
(the service runs at SCHED_FIFO 50 too, ``loop.realtime.priority``)."""


def _drive_thread_realtime(sim: Any) -> str:
    """Put the simulated drive's thread at :data:`DRIVE_THREAD_PRIORITY` (SCHED_FIFO); what was
    granted, in words."""
    th = getattr(sim, "_thread", None)
    tid = getattr(th, "native_id", None)
    if tid is None or not hasattr(os, "sched_setscheduler"):
        return "drive thread at normal priority (no thread id)"
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(DRIVE_THREAD_PRIORITY))
    except OSError as err:
        return f"drive thread at normal priority ({err.strerror})"
    return f"drive thread at SCHED_FIFO {DRIVE_THREAD_PRIORITY}"


def _write_yaml(path: Path, doc: Mapping[str, Any]) -> Path:
    import yaml

    path.write_text(yaml.safe_dump(dict(doc)), encoding="utf-8")
    return path


def _run_multiprocess(
    row: Row,
    ref: Reference,
    work: Path,
    when: Injection | None = None,
    scenario: Scenario = DEFAULT_SCENARIO,
    widened: dict[str, str] | None = None,
) -> tuple[RowResult, str]:
    from drivers.base import BusConfig
    from drivers.sim.drive import SimDrive

    rnd = random.Random(os.getpid() * 7919 + time.monotonic_ns())
    group = f"239.255.{rnd.randint(1, 254)}.{rnd.randint(1, 254)}"
    port = rnd.randrange(20000, 60000)
    bus = {"interface": "udp_multicast", "channel": group, "port": port}
    sock = str(work / "ctl.sock")
    doc = service_doc(bus, work, row, lockstep=False, control_socket=sock, scenario=scenario, widened=widened)
    doc["sim"] = sim_section(scenario, row)
    work.mkdir(parents=True, exist_ok=True)
    sock = str(work / "ctl.sock")
    doc["control"]["socket_path"] = sock
    doc["telemetry"]["data_dir"] = str(work / "data")
    cfg_path = _write_yaml(work / "service.yaml", doc)
    env = dict(os.environ)  # spawn puts this tree first on PYTHONPATH
    env.pop("CAN_CONFIG", None)  # bus.port decides
    sim = SimDrive(
        BusConfig("udp_multicast", group, port=port), _sim_config(False, row=row, scenario=scenario)
    )
    sim.start()
    drive_rt = _drive_thread_realtime(sim)
    rec = TruthRecorder(sim)
    tr = Trace(rec, a_plan_rad_s2=scenario.peak_acceleration_rad_s2)
    notes: list[str] = [f"service in its own process; the drive and the truth in the harness's ({drive_rt})"]
    svc = _ServiceProcess(cfg_path, work, env)
    final = ""
    try:
        svc.connect(sock)
        hi_v = 0.9 * scenario.peak_speed_rad_s
        deadline = time.monotonic() + 60.0
        while True:  # the trigger, on the truth
            st = svc.status()
            if st is None:  # no answer within 0.5 s: gone, or only slow on this loaded host
                if svc.proc.poll() is not None:
                    raise RuntimeError(f"service gone before the injection: {svc.stderr()}")
                if time.monotonic() > deadline:
                    raise NoExercise("the service did not answer get_status before the injection")
                time.sleep(0.05)
                continue
            if st["state"] == "exercising" and st["t_s"] >= row.after_s:
                break
            if st["state"] in ("fault", "estop") or time.monotonic() > deadline:
                raise NoExercise(f"no exercise to inject into: {st['state']} ({st['state_reason']})")
            time.sleep(0.1)
        svc.subscribe()
        t_ready = time.monotonic() + (when.delay_s if when is not None else 0.0)
        if row.trigger == "lowering":  # the orderly stop (SIGTERM): the lowering to rest
            svc.proc.send_signal(signal.SIGTERM)
            notes.append("orderly stop (SIGTERM, the lowering) asked for before the injection")

        def ready() -> bool:
            if row.trigger == "mid_descent":
                return bool(rec.dtheta) and rec.dtheta[-1] < -hi_v  # the way down, on the truth
            if row.trigger == "lowering":
                return bool(rec.dtheta) and lowering_now(rec.theta[-1], rec.dtheta[-1])
            if when is None or when.kind == "row":
                return bool(rec.dtheta) and rec.dtheta[-1] > hi_v  # mid-swing, on the truth
            if when.kind == "worst":
                return when.ready(0.0, rec)
            return time.monotonic() >= t_ready

        while not ready():
            svc.poll_events()
            if time.monotonic() > deadline:
                raise NoExercise("the exercise never reached mid-swing speed")
            time.sleep(0.001)
        t_inj = time.monotonic()
        tr.inject_i = len(rec)
        svc.drain()

        def act(name: str, arg: Any) -> None:
            if name == "sdo":
                _set_sim_fault(sim, *arg)
            elif name == "kill_drive":
                sim.kill_controller()
            elif name == "kill_service":
                os.kill(svc.proc.pid, signal.SIGKILL)
                svc.proc.wait(10)
            elif name == "stop_service":
                os.kill(svc.proc.pid, signal.SIGSTOP)
            elif name == "cont_service":
                os.kill(svc.proc.pid, signal.SIGCONT)
            elif name == "ack":
                reply = svc.request("ack_fault")
                st2 = svc.status() or {}
                notes.append(
                    f"ack_fault: {'ok' if reply.get('ok') else reply.get('reason')} -> "
                    f"{st2.get('state')} ({st2.get('state_reason')})"
                )
            else:
                raise ValueError(f"unknown action {name!r}")

        act(*row.inject)  # type: ignore[misc]
        pending = sorted((t_inj + d, a, x) for d, a, x in row.follow_up)
        while time.monotonic() < t_inj + row.observe_s:
            now = time.monotonic()
            while pending and now >= pending[0][0]:
                _, a, x = pending.pop(0)
                act(a, x)
            if tr.detect_i is None and rec.enabled and not rec.enabled[-1]:
                tr.detect_i = len(rec)
                notes.append(
                    f"detected: the drive left OPERATION ENABLED ({sim.cia402_state.name}) "
                    f"{now - t_inj:.3f} s after the injection"
                )
            ev = svc.poll_events()
            if ev is not None and tr.commanded_i is None and ev.get("to") == "stopping":
                tr.commanded_i = max(rec.index_at_wall(float(ev["t_s"]) + svc.clock_offset_s), tr.inject_i)
            was = "stopping" if row.trigger == "lowering" else "exercising"
            if ev is not None and tr.detect_i is None and ev["from"] == was:
                i = rec.index_at_wall(float(ev["t_s"]) + svc.clock_offset_s)
                tr.detect_i = max(i, tr.inject_i)
                notes.append(f"detected: service {ev['from']} -> {ev['to']} ({ev['reason']})")
            time.sleep(0.002)
        if svc.proc.poll() is None:
            st = svc.status() or {}
            notes.append(f"service at the stop request: {st.get('state')} ({st.get('state_reason')})")
            tr.stop_i = len(rec)
            svc.proc.send_signal(signal.SIGTERM)  # the orderly stop
            try:
                svc.proc.wait(max(row.stop_budget_s, 1.0))
            except subprocess.TimeoutExpired:
                notes.append(f"the orderly stop took longer than {row.stop_budget_s:g} s")
        else:
            time.sleep(row.stop_budget_s)
        tr.end_i = len(rec)
        if svc.json_path.exists():
            summ = json.loads(svc.json_path.read_text())
            final = summ.get("final_state", "")
        else:
            final = f"killed (exit {svc.proc.returncode})" if svc.proc.poll() is not None else "running"
        final += f"; drive {sim.cia402_state.name}"
    finally:
        svc.stop()
        rec.detach()
        sim.stop()
    tr.notes = notes
    return measure(row, ref, tr, 0.001), final
