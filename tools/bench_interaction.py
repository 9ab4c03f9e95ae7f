#!/usr/bin/env python3
"""The patient in the loop, measured on the real service tick against the simulated drive (JSON).

Each case runs :class:`hil.service.hilservice.HilService` and a :class:`drivers.sim.drive.SimDrive`
with its simulated patient (docs/sim-patient.md) in lockstep in this process, the tick driven by
hand (as tests/rigs.py and the fault matrix do): the product itself, not a re-implementation.
Everything is judged on the simulated drive's TRUE arm (``sim.plant``) and TRUE patient torque
(``sim.patient_torque_nm``, 0x5F02:08), never on what the service believed.

Every case starts with a passive identification: the passive exercise with the patient relaxed
until the feed-forward trusts the estimate (the active kinds support the arm's gravity from the
trusted estimate only). Then the measured phase (docs/interaction.md):

- ``active_rom``: ``active`` with 100 % and 0 % support, patients of strength 0.1, 0.2, 0.5, 1.0
  following the exercise: the fraction of the planned range of motion the true arm reached.
- ``transparency``: ``active`` with 100 % (and 0 %) support, the patient (a torque of this tool's
  own through 0x5F00:07's in-process control) moving the arm through the range at 0.5 rad/s: the
  residual interaction torque RMS, ``tau_ext - J_T ddtheta`` on the true plant (what the patient
  spends beyond accelerating the arm and robot) while moving.
- ``assisted``: a session in which the patient's strength rises 0.2 -> 0.8: the assistance of
  the first and last repetitions and the tracking error (true arm vs the service's reference);
  beside it, the same with the assistance held at its maximum (``assist_min = 1``).
- ``spasm_step``, ``spasm_ramp``, ``wall``: a 4 Nm step mid-swing, a 20 Nm/s ramp to 8 Nm, a wall
  at 0.5 rad (``passive`` exercise): the detection delay after the TRUE patient torque crossed the
  limit, the largest torque on the patient (the torque the robot applies to the forearm,
  0x5F02:0D, beyond carrying its weight: ``J_H ddtheta - tau_patient``, true) and whether the arm
  stayed in the range; beside each, the same with yielding off (the limit at its 15 Nm maximum).
- ``resistive``: ``resistive`` with a programmed viscous and spring resistance (and beside it
  none, D = K = 0), the patient (this tool's torque, as in ``transparency``) moving the arm
  through the range at 0.3-0.7 rad/s: the resistance the patient feels, ``tau_ext - J_T ddtheta``
  on the true plant (the arm's weight supported), fitted by least squares to
  ``D dtheta + K (theta - centre) + c``: the felt D and K against the programmed ones.
- ``yield_bound``: the IDEAL yield, on the simulated drive's own plant (its parameters and end
  stops) without the service: from mid-swing, the robot's torque exactly the arm's and its own
  gravity and friction (perfect support, zero torque of its own on the patient), the same spasm
  (step, ramp; flexor and extensor): the torque on the patient while the arm moves, and where the
  arm meets the end stop (speed, the 10 ms mean torque there, the torque resting against it). No
  yield of any controller does better while the spasm lasts: what it leaves on the forearm is the
  spasm less J_H x the forearm's acceleration, and the acceleration can only run out of range.
- ``estimate_hold``: a passive exercise with the patient active at 0.2 and 0.5 strength after the
  estimate is trusted: how far the trusted estimate (g_h) moved.

Usage::

    .venv/bin/python tools/bench_interaction.py [--seeds 10] [--cases active_rom,transparency,...]

Prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STRENGTHS = (0.1, 0.2, 0.5, 1.0)
CASES = (
    "active_rom",
    "transparency",
    "assisted",
    "spasm_step",
    "spasm_ramp",
    "wall",
    "resistive",
    "yield_bound",
    "estimate_hold",
)
EXERCISE = {"amplitude_rad": 0.4, "period_s": 2.0, "centre_rad": 0.3, "ramp_s": 1.0, "repetitions": 50}
TRUST_TIMEOUT_S = 30.0
G_H_TRUE = 2.6736  # the simulated forearm's m_H g r_H (Nm), the paper's patient


def patient_of_seed(seed: int) -> dict[str, Any]:
    """The simulated patient's variation by seed (``sim.patient`` keys): reaction delay 0.10-0.20 s,
    voluntary bandwidth 0.4-0.6 Hz, a tremor of 0-0.1 Nm at 4-6 Hz. Seed 0 is the model's default
    patient without tremor."""
    if seed == 0:
        return {}
    rnd = random.Random(seed * 7919 + 17)
    return {
        "reaction_delay_s": rnd.uniform(0.10, 0.20),
        "bandwidth_hz": rnd.uniform(0.4, 0.6),
        "tremor": {"amplitude_nm": rnd.uniform(0.0, 0.1), "frequency_hz": rnd.uniform(4.0, 6.0)},
    }


class Rig:
    """The service and the simulated drive with a simulated patient, lockstep, in this process.

    Args:
        tmp: A scratch directory.
        seed: The simulated drive's (and patient's) seed.
        patient: ``sim.patient`` keys beside the forearm's (docs/sim-patient.md).
        exercise: ``exercise`` keys over :data:`EXERCISE`.
        support: The clinician's support level.
        record: Record a session file under ``tmp/data`` (``svc.session_file``).
    """

    def __init__(
        self,
        tmp: Path,
        *,
        seed: int = 0,
        patient: dict[str, Any] | None = None,
        exercise: dict[str, Any] | None = None,
        support: float = 1.0,
        record: bool = False,
    ) -> None:
        from drivers.base import BusConfig
        from drivers.sim.config import SimDriveConfig
        from drivers.sim.drive import SimDrive
        from hil.config.loader import compose_service_config
        from hil.service.hilservice import HilService

        channel = f"bench-ia-{os.getpid()}-{random.getrandbits(40):010x}"
        pat = {
            "j_h_kgm2": 0.0325,
            "g_h_nm": G_H_TRUE,
            "seed": seed,
            **patient_of_seed(seed),
            **(patient or {}),
        }
        pat.setdefault("intent", {})
        pat["intent"] = {
            "centre_rad": EXERCISE["centre_rad"],
            "amplitude_rad": EXERCISE["amplitude_rad"],
            "period_s": EXERCISE["period_s"],
            **pat["intent"],
        }
        self.sim = SimDrive(
            BusConfig("virtual", channel),
            SimDriveConfig.from_mapping(
                {
                    "lockstep": True,
                    "theta0_rad": -0.7,
                    "theta_min_rad": -0.7,
                    "theta_max_rad": 1.6,
                    "seed": seed,
                    "patient": pat,
                }
            ),
        )
        ex = {**EXERCISE, "kind": "passive", **(exercise or {})}
        doc = {
            "bus": {"interface": "virtual", "channel": channel},
            # referenced as the product is by default: homed onto the lower end stop (where the sim's arm
            # rests) at start-up, so the service enables the drive; the homing run is part of open()
            "drive": {
                "driver": "cia402",
                "gear_ratio": 13.0,
                "drive_heartbeat_timeout_s": 5.0,
                "homing_at_startup": True,
                "home_position_rad": -0.7,
            },
            "loop": {"mode": "lockstep"},
            "exercise": {**ex, "autostart": True},
            "estimators": {"run": ["kalman_pc"], "j_h0_kgm2": 0.065, "g_h0_nm": 2.557},
            "feedforward": {"estimator": "kalman_pc", "support_level": support},
            "telemetry": {"data_dir": str(tmp / "data"), "record": record},
            "control": {"enabled": False},
            "safety": {"rom_min_rad": -0.7, "rom_max_rad": 1.3},
            "service": {"lockstep_timeout_s": 3.0},
        }
        self.cfg = compose_service_config(doc, source="bench_interaction")
        self.svc = HilService(self.cfg, install_signal_handlers=False)
        self.j_h = pat["j_h_kgm2"]
        self.j_t = self.sim.plant.j_total_kgm2
        self.strength = float(pat.get("strength", 0.0))
        self._open = False

    def __enter__(self) -> Rig:
        self.sim.start()
        svc = self.svc
        svc.open()
        svc.sup.reset(0.0)
        svc.loop.start()
        self._open = True
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.svc.close()
        finally:
            self.sim.stop()

    # -- driving ------------------------------------------------------------------------------
    def tick(self, n: int = 1, each: Any = None) -> None:
        """``n`` service ticks (each answered by one simulated drive period); ``each(rig)`` after each."""
        svc = self.svc
        for _ in range(n):
            svc.step()
            if each is not None:
                each(self)

    def until(self, cond: Any, timeout_s: float, each: Any = None) -> bool:
        """Tick until ``cond(rig)`` or ``timeout_s`` of service time; returns whether it held."""
        n = int(round(timeout_s / self.svc.dt_s))
        for _ in range(n):
            if cond(self):
                return True
            self.tick(1, each)
        return bool(cond(self))

    def state(self) -> str:
        return str(self.svc.sup.state.value)

    @property
    def theta(self) -> float:
        """The TRUE arm angle (rad)."""
        return float(self.sim.plant.theta_rad)

    def passive_identification(self) -> float:
        """The passive exercise, the patient relaxed, until the estimate is trusted; then stop it.

        Returns:
            Service time it took (s).

        Raises:
            RuntimeError: No trust within :data:`TRUST_TIMEOUT_S`, or the service faulted.
        """
        pat = self.sim.patient
        pat.set_strength(0.0)
        ok = self.until(lambda r: r.svc.ff.trusted and r.svc.ff.gain >= 1.0, TRUST_TIMEOUT_S)
        if not ok:
            raise RuntimeError(f"no trusted estimate after {TRUST_TIMEOUT_S} s (state {self.state()})")
        t = self.svc.t_s
        self.stop_exercise()
        return t

    def stop_exercise(self) -> None:
        ok, why, _ = self.svc.execute("stop_exercise")
        if not ok:
            raise RuntimeError(f"stop_exercise: {why}")
        if not self.until(lambda r: not r.svc.runner.active and r.state() == "holding", 5.0):
            raise RuntimeError(f"the exercise did not stop (state {self.state()})")

    def start(self, strength: float | None = None, **exercise: Any) -> None:
        """``set_exercise`` with ``exercise``, start it, and start the patient's intent with the
        trajectory (once the blend from the hold angle is over)."""
        svc = self.svc
        if exercise:
            ok, why, _ = svc.execute("set_exercise", exercise)
            if not ok:
                raise RuntimeError(f"set_exercise {exercise}: {why}")
        ok, why, _ = svc.execute("start_exercise")
        if not ok:
            raise RuntimeError(f"start_exercise: {why}")
        if not self.until(lambda r: r.svc.runner.on_trajectory, 10.0):
            raise RuntimeError(f"the exercise did not start (state {self.state()})")
        self.sim.patient.start_intent(self.sim.plant.t_s)
        if strength is not None:
            self.sim.patient.set_strength(strength)


# ==============================================================================================
# cases
# ==============================================================================================
def _fraction(lo: float, hi: float, plan_lo: float, plan_hi: float) -> float:
    """The share of the planned range [plan_lo, plan_hi] covered by [lo, hi]."""
    if not hi > lo:
        return 0.0
    cov = min(hi, plan_hi) - max(lo, plan_lo)
    return max(0.0, cov) / (plan_hi - plan_lo)


def case_active_rom(tmp: Path, seed: int, strength: float, support: float) -> dict[str, Any]:
    """The active kind: the share of the planned range the true arm covers over 3 repetitions."""
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        t_id = rig.passive_identification()
        rig.svc.execute("set_support", {"level": support})
        rig.start(strength, kind="active")
        lo = [math.inf]
        hi = [-math.inf]

        def watch(r: Rig) -> None:
            th = r.theta
            lo[0] = min(lo[0], th)
            hi[0] = max(hi[0], th)

        rig.tick(int(3 * EXERCISE["period_s"] / rig.svc.dt_s), watch)
        c, a = EXERCISE["centre_rad"], EXERCISE["amplitude_rad"]
        return {
            "rom_fraction": _fraction(lo[0], hi[0], c - a, c + a),
            "true_range_rad": [lo[0], hi[0]],
            "state": rig.state(),
            "identification_s": t_id,
        }


def case_transparency(tmp: Path, seed: int, support: float) -> dict[str, Any]:
    """The patient (this tool's torque) moves the arm at 0.5 rad/s through the range; residual RMS."""
    speed = 0.5
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        rig.passive_identification()
        rig.svc.execute("set_support", {"level": support})
        rig.start(0.0, kind="active")
        pat = rig.sim.patient
        plant = rig.sim.plant
        c, a = EXERCISE["centre_rad"], EXERCISE["amplitude_rad"]
        lo, hi = c - a + 0.05, c + a - 0.05
        g_h = G_H_TRUE
        # the tool's patient: a velocity loop to +-0.5 rad/s between lo and hi (turning at each end),
        # with the arm's whole weight supported by the patient when the robot gives no support
        st = {"dir": 1.0, "sq": 0.0, "n": 0, "prev_w": plant.dtheta_rad_s}
        kv = 4.0

        def patient(r: Rig) -> None:
            th = plant.theta_rad
            w = plant.dtheta_rad_s
            if th > hi:
                st["dir"] = -1.0
            elif th < lo:
                st["dir"] = 1.0
            tau = kv * (st["dir"] * speed - w) + (1.0 - support) * g_h * math.cos(th)
            # the residual of the step just done: the torque applied minus J_T ddtheta (the true plant)
            dd = (w - st["prev_w"]) / r.svc.dt_s
            st["prev_w"] = w
            if abs(abs(w) - speed) < 0.2 * speed and lo < th < hi:
                # without support the arm's weight is part of what the patient spends
                res = r.sim.patient_torque_nm - rig.j_t * dd
                st["sq"] += res * res
                st["n"] += 1
            pat.set_injected_torque_nm(tau)

        rig.tick(int(8.0 / rig.svc.dt_s), patient)
        pat.set_injected_torque_nm(0.0)
        n = st["n"]
        return {
            "residual_rms_nm": math.sqrt(st["sq"] / n) if n else math.nan,
            "samples": n,
            "state": rig.state(),
        }


def case_assisted(tmp: Path, seed: int, adaptive: bool) -> dict[str, Any]:
    """Strength rising 0.2 -> 0.8 over 10 repetitions: assistance and tracking error."""
    reps = 10
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        rig.passive_identification()
        args: dict[str, Any] = {"kind": "assisted", "repetitions": reps + 1}
        if not adaptive:
            args["assist_min"] = 1.0
            args["assist_max"] = 1.0
        else:
            args["assist_min"] = 0.0
            args["assist_max"] = 1.0
        rig.start(0.2, **args)
        pat = rig.sim.patient
        period = EXERCISE["period_s"]
        per_rep: list[dict[str, float]] = []
        svc = rig.svc
        for k in range(reps):
            pat.set_strength(0.2 + 0.6 * k / (reps - 1))
            errs: list[float] = []
            lv: list[float] = []
            work: list[float] = []

            def watch(
                r: Rig, errs: list[float] = errs, lv: list[float] = lv, work: list[float] = work
            ) -> None:
                errs.append(abs(svc.theta_ref_rad - r.theta))
                lv.append(svc.interaction.assist_level)
                work.append(abs(svc.torque_nm))

            rig.tick(int(period / svc.dt_s), watch)
            per_rep.append(
                {
                    "strength": 0.2 + 0.6 * k / (reps - 1),
                    "assist_level": statistics.fmean(lv),
                    "max_error_deg": math.degrees(max(errs)),
                    "robot_torque_mean_abs_nm": statistics.fmean(work),
                }
            )
        first, last = per_rep[0], per_rep[-1]
        return {
            "assist_first": first["assist_level"],
            "assist_last": last["assist_level"],
            "assist_fall": 1.0 - last["assist_level"] / first["assist_level"]
            if first["assist_level"] > 0
            else 0.0,
            "robot_torque_fall": 1.0 - last["robot_torque_mean_abs_nm"] / first["robot_torque_mean_abs_nm"],
            "max_error_deg": max(p["max_error_deg"] for p in per_rep),
            "per_repetition": per_rep,
            "state": rig.state(),
        }


def case_disturbance(tmp: Path, seed: int, kind: str, yield_on: bool) -> dict[str, Any]:
    """A spasm (step, ramp) or a wall during the passive exercise, with yielding on or off."""
    from hil.core.interaction import DEFAULT_INTERACTION_LIMIT_NM

    limit = DEFAULT_INTERACTION_LIMIT_NM if yield_on else 15.0
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        rig.passive_identification()
        rig.start(0.0, kind="passive", interaction_limit_nm=limit)
        svc = rig.svc
        pat = rig.sim.patient
        plant = rig.sim.plant
        # mid-swing, rising or falling (by seed), then a delay of 0-0.2 s drawn from the seed; the
        # spasm's direction by seed too (the wall blocks flexion only: it waits for the rise)
        rnd = random.Random(seed * 104729 + 3)
        up = kind == "wall" or seed % 2 == 0
        sign = 1.0 if rnd.random() < 0.5 or kind == "wall" else -1.0
        c = EXERCISE["centre_rad"]
        rig.until(
            lambda r: abs(r.theta - c) < 0.02 and r.sim.plant.dtheta_rad_s * (1.0 if up else -1.0) > 0.5, 4.0
        )
        rig.tick(int(rnd.uniform(0.0, 0.2) / svc.dt_s) if kind != "wall" else 0)
        t0 = svc.t_s
        st: dict[str, Any] = {
            "cross_t": None,
            "detect_t": None,
            "max_on_patient": 0.0,
            "max_on_patient_after": 0.0,
            "max_speed": 0.0,
            "lo": math.inf,
            "hi": -math.inf,
            "max_fore": 0.0,
        }
        if kind == "wall":
            pat.set_wall(0.5, 200.0)

        def drive(r: Rig) -> None:
            t = svc.t_s - t0
            if kind == "spasm_step":
                pat.set_injected_torque_nm(sign * 4.0 if t < 1.0 else 0.0)
            elif kind == "spasm_ramp":
                pat.set_injected_torque_nm(sign * min(8.0, 20.0 * t) if t < 1.0 else 0.0)
            w = plant.dtheta_rad_s
            tau = r.sim.patient_torque_nm
            # the torque the robot puts on the forearm (0x5F02:0D) beyond carrying its weight:
            # J_H ddtheta - tau_patient (a wall acts on the robot's link, not on the forearm)
            fore = r.sim.robot_on_forearm_nm
            on_patient = abs(fore - G_H_TRUE * math.cos(plant.theta_rad))
            st["max_fore"] = max(st["max_fore"], abs(fore))
            st["max_on_patient"] = max(st["max_on_patient"], on_patient)
            if st["cross_t"] is None and abs(tau) > limit:
                st["cross_t"] = t
            if st["detect_t"] is None and svc.interaction.yielded:
                st["detect_t"] = t
            if st["cross_t"] is not None:
                st["max_on_patient_after"] = max(st["max_on_patient_after"], on_patient)
            st["max_speed"] = max(st["max_speed"], abs(w))
            st["lo"] = min(st["lo"], plant.theta_rad)
            st["hi"] = max(st["hi"], plant.theta_rad)

        rig.tick(int(3.0 / svc.dt_s), drive)
        pat.set_injected_torque_nm(0.0)
        end_speed = abs(plant.dtheta_rad_s)
        snap = svc.snapshot()["interaction"]
        svc._drain_events()  # what the housekeeping thread does off the tick: the session events
        recorded = [e for e in svc.events if e.get("kind") == "interaction"]
        cross, det = st["cross_t"], st["detect_t"]
        return {
            "limit_nm": limit,
            "spasm_sign": sign,
            "moving_up": up,
            "crossed_at_s": cross,
            "detection_delay_s": (det - cross) if (cross is not None and det is not None) else None,
            "detected_before_cross": det is not None and cross is not None and det < cross,
            "max_torque_on_patient_nm": st["max_on_patient"],
            "over_limit_nm": st["max_on_patient"] - limit,
            "max_robot_on_forearm_nm": st["max_fore"],
            "max_speed_rad_s": st["max_speed"],
            "true_range_rad": [st["lo"], st["hi"]],
            "speed_at_end_rad_s": end_speed,
            "state": rig.state(),
            "events": snap["events"],
            "last_event": snap["last_event"],
            "session_events": recorded,
        }


RESIST_D_NMS_PER_RAD = 1.0
RESIST_K_NM_PER_RAD = 2.0
"""The benchmark's resistance: at 0.7 rad/s, 0.35 rad from the centre, 1.4 Nm on top of the arm's
weight, inside the exercise's current envelope (5.8 Nm; the envelope does not count a
resistance: 2 Nm s/rad and 5 Nm/rad saturate it at the range's lower end)."""


def case_resistive(tmp: Path, seed: int, damping: float, stiffness: float) -> dict[str, Any]:
    """The patient (this tool's torque) moves the arm against the resistive exercise; the felt
    resistance fitted to D dtheta + K (theta - centre) + c (module docstring)."""
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        rig.passive_identification()
        rig.start(
            0.0,
            kind="resistive",
            resist_damping_nms_per_rad=damping,
            resist_stiffness_nm_per_rad=stiffness,
        )
        pat = rig.sim.patient
        plant = rig.sim.plant
        c, a = EXERCISE["centre_rad"], EXERCISE["amplitude_rad"]
        lo, hi = c - a + 0.05, c + a - 0.05
        # the tool's patient: a velocity loop between lo and hi, its speed alternating 0.3 / 0.7
        # rad/s by stroke (the fit needs velocity and angle apart), turning at 3 rad/s^2: a
        # patient's turn, not a torque step the robot would take for a spasm
        st: dict[str, Any] = {"dir": 1.0, "strokes": 0, "prev_w": plant.dtheta_rad_s, "v_d": 0.0}
        rows: list[tuple[float, float, float]] = []
        kv = 4.0
        dv = 3.0 * rig.svc.dt_s

        def patient(r: Rig) -> None:
            th = plant.theta_rad
            w = plant.dtheta_rad_s
            if th > hi and st["dir"] > 0.0:
                st["dir"] = -1.0
                st["strokes"] += 1
            elif th < lo and st["dir"] < 0.0:
                st["dir"] = 1.0
                st["strokes"] += 1
            speed = 0.3 if st["strokes"] % 4 < 2 else 0.7
            target = st["dir"] * speed
            v_d = st["v_d"]
            v_d = min(v_d + dv, target) if target > v_d else max(v_d - dv, target)
            st["v_d"] = v_d
            tau = kv * (v_d - w) + damping * w + stiffness * (th - c)
            dd = (w - st["prev_w"]) / r.svc.dt_s
            st["prev_w"] = w
            if lo < th < hi and abs(w) > 0.1:
                rows.append((w, th - c, r.sim.patient_torque_nm - rig.j_t * dd))
            pat.set_injected_torque_nm(tau)

        rig.tick(int(12.0 / rig.svc.dt_s), patient)
        pat.set_injected_torque_nm(0.0)
        fit = _lstsq3(rows)
        d_hat, k_hat, c_hat = fit
        res = [y - (d_hat * w + k_hat * x + c_hat) for w, x, y in rows]
        return {
            "programmed_d_nms_per_rad": damping,
            "programmed_k_nm_per_rad": stiffness,
            "felt_d_nms_per_rad": d_hat,
            "felt_k_nm_per_rad": k_hat,
            "felt_offset_nm": c_hat,
            "fit_residual_rms_nm": math.sqrt(statistics.fmean([e * e for e in res])) if res else math.nan,
            "samples": len(rows),
            "state": rig.state(),
            "yielded": rig.svc.interaction.events,
        }


def _lstsq3(rows: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    """Least squares of y = p0 w + p1 x + p2 over ``rows`` of (w, x, y) (normal equations)."""
    import numpy as np

    if len(rows) < 3:
        return (math.nan, math.nan, math.nan)
    m = np.array(rows, dtype=float)
    a = np.column_stack([m[:, 0], m[:, 1], np.ones(len(m))])
    p, *_ = np.linalg.lstsq(a, m[:, 2], rcond=None)
    return (float(p[0]), float(p[1]), float(p[2]))


def spasm_torque_nm(kind: str, t_s: float) -> float:
    """The benchmark's spasm profile at ``t_s`` after its onset (Nm, magnitude): a 4 Nm step, or
    a 20 Nm/s ramp to 8 Nm, for 1 s."""
    if t_s >= 1.0:
        return 0.0
    return 4.0 if kind == "spasm_step" else min(8.0, 20.0 * t_s)


def case_yield_bound(tmp: Path, kind: str, sign: float, up: bool) -> dict[str, Any]:
    """The ideal yield on the simulated drive's plant (module docstring): no service, the motor
    torque exactly gravity + friction of the true plant."""
    from hil.core.plant import ElbowPlant

    rig = Rig(tmp)  # not entered: its simulated drive's plant parameters and end stops only
    src = rig.sim.plant
    c, a = EXERCISE["centre_rad"], EXERCISE["amplitude_rad"]
    v0 = a * 2.0 * math.pi / EXERCISE["period_s"] * (1.0 if up else -1.0)
    plant = ElbowPlant(
        src.robot,
        src.patient,
        theta0_rad=c,
        dtheta0_rad_s=v0,
        theta_min_rad=src.theta_min_rad,
        theta_max_rad=src.theta_max_rad,
    )
    r, pa = src.robot, src.patient
    g_tot = r.g_r_nm + pa.g_h_nm
    dt = 0.001
    win = int(round(0.01 / dt))
    ring: list[float] = []
    moving_max = 0.0
    contact: dict[str, Any] = {"t_s": None, "speed_rad_s": None, "angle_rad": None}
    at_stop_max = 0.0
    resting = 0.0
    for k in range(int(2.0 / dt)):
        t = k * dt
        tau = sign * spasm_torque_nm(kind, t)
        w = plant.dtheta_rad_s
        fs = r.f_s_nm * (1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0))
        motor = g_tot * math.cos(plant.theta_rad) + r.b_nms_per_rad * w + fs
        w_before = w
        plant.step(motor, dt, tau)
        on_patient = abs(pa.j_h_kgm2 * plant.ddtheta_rad_s2 - tau)
        ring.append(on_patient)
        if len(ring) > win:
            ring.pop(0)
        mean = statistics.fmean(ring)
        th = plant.theta_rad
        at_stop = (src.theta_min_rad is not None and th <= src.theta_min_rad) or (
            src.theta_max_rad is not None and th >= src.theta_max_rad
        )
        if at_stop and contact["t_s"] is None:
            contact = {"t_s": t, "speed_rad_s": abs(w_before), "angle_rad": th}
        if contact["t_s"] is None:
            moving_max = max(moving_max, on_patient)
        else:
            at_stop_max = max(at_stop_max, mean)
            # resting against the stop (the impact's own tick left behind), the spasm still on
            if plant.dtheta_rad_s == 0.0 and tau != 0.0 and t > contact["t_s"] + 0.02:
                resting = max(resting, on_patient)
    j_t = plant.j_total_kgm2
    return {
        "spasm_sign": sign,
        "moving_up": up,
        "max_torque_on_patient_moving_nm": moving_max,
        "inertia_bound_nm": (1.0 - pa.j_h_kgm2 / j_t) * spasm_torque_nm(kind, 0.999),
        "end_stop": contact,
        "max_torque_on_patient_at_stop_10ms_nm": at_stop_max,
        "torque_on_patient_resting_on_stop_nm": resting,
        "robot_share_of_inertia": 1.0 - pa.j_h_kgm2 / j_t,
        # what the forearm must travel to keep the torque on it at the limit + 1 Nm while the
        # spasm lasts: it accelerates at (tau - margin) / J_H the whole time (never decelerates)
        "travel_needed_for_limit_plus_1_rad": _travel_needed(kind, pa.j_h_kgm2),
        "range_available_rad": _range_left(c, src.theta_min_rad if sign < 0 else src.theta_max_rad),
    }


def _range_left(theta_rad: float, stop_rad: float | None) -> float:
    """The distance from ``theta_rad`` to an end stop (rad; inf without one)."""
    return math.inf if stop_rad is None else abs(stop_rad - theta_rad)


def _travel_needed(kind: str, j_h_kgm2: float) -> float:
    """Displacement of a forearm kept at limit + 1 Nm (4.5 Nm) under the spasm, over the spasm (rad)."""
    from hil.core.interaction import DEFAULT_INTERACTION_LIMIT_NM, YIELD_MARGIN_NM

    cap = DEFAULT_INTERACTION_LIMIT_NM + YIELD_MARGIN_NM
    dt = 0.001
    v = x = 0.0
    for k in range(int(1.0 / dt)):
        acc = max(0.0, spasm_torque_nm(kind, k * dt) - cap) / j_h_kgm2
        v += acc * dt
        x += v * dt
    return x


def case_estimate_hold(tmp: Path, seed: int, strength: float, hold: bool = True) -> dict[str, Any]:
    """After trust, the patient pushes during the passive exercise: how far the estimate moves.

    ``hold=False`` is the baseline: the activity detector blinded (its threshold out of reach),
    so the estimators learn on through the patient's torque."""
    with Rig(tmp, seed=seed, patient={"strength": 0.0}) as rig:
        svc = rig.svc
        if not hold:
            import dataclasses

            from hil.core.interaction import ActivityDetector

            ia = svc.interaction
            blind = dataclasses.replace(ia.tune, activity_threshold_nm=1e9)
            ia.activity = ActivityDetector(blind, svc.dt_s)
        pat = rig.sim.patient
        pat.set_strength(0.0)
        if not rig.until(lambda r: r.svc.ff.trusted and r.svc.ff.gain >= 1.0, TRUST_TIMEOUT_S):
            raise RuntimeError("no trusted estimate")
        fe = svc.ff_estimator
        if fe is None:
            raise RuntimeError("no feed-forward estimator")
        g0 = fe.g_h_nm
        # the patient's intent a quarter period ahead of the exercise: they push against the robot
        pat.start_intent(
            rig.sim.plant.t_s - svc.runner.tau_s + svc.runner._blend_s - 0.25 * EXERCISE["period_s"]
        )
        pat.set_strength(strength)
        held = [0, 0]
        gmax = [0.0]
        active_nm = [0.0]

        def watch(r: Rig) -> None:
            held[0] += 0 if svc.interaction.learning else 1
            held[1] += 1
            gmax[0] = max(gmax[0], abs(fe.g_h_nm - g0))
            active_nm[0] = max(active_nm[0], abs(r.sim.patient_torque_nm))

        rig.tick(int(6.0 / svc.dt_s), watch)
        return {
            "g_h_moved_rel": gmax[0] / abs(g0),
            "held_fraction": held[0] / held[1],
            "patient_torque_max_nm": active_nm[0],
            "patient_torque_max_rel_gravity": active_nm[0] / G_H_TRUE,
            "trusted_at_end": svc.ff.trusted,
            "state": rig.state(),
        }


# ==============================================================================================
def _stats(xs: list[float | None]) -> dict[str, Any]:
    v = [x for x in xs if x is not None and math.isfinite(x)]
    if not v:
        return {"n": 0, "missing": len(xs)}
    return {
        "mean": statistics.fmean(v),
        "min": min(v),
        "max": max(v),
        "n": len(v),
        "missing": len(xs) - len(v),
    }


def run(cases: tuple[str, ...], seeds: int) -> dict[str, Any]:
    out: dict[str, Any] = {"seeds": seeds, "cases": {}}
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-ia-") as d:
        tmp = Path(d)
        for case in cases:
            t0 = time.monotonic()
            res: dict[str, Any] = {}
            if case == "active_rom":
                for s in STRENGTHS:
                    row = {}
                    for sup in (1.0, 0.0):
                        rs = [case_active_rom(tmp, k, s, sup) for k in range(seeds)]
                        row[f"support_{int(sup * 100)}"] = {
                            "rom_fraction": _stats([r["rom_fraction"] for r in rs]),
                            "faulted": sum(r["state"] == "fault" for r in rs),
                        }
                    res[f"strength_{s}"] = row
                res["target"] = "strength 0.2: >= 0.90 with 100 % support, <= 0.30 with 0 %"
            elif case == "transparency":
                for sup in (1.0, 0.0):
                    rs = [case_transparency(tmp, k, sup) for k in range(seeds)]
                    res[f"support_{int(sup * 100)}"] = {
                        "residual_rms_nm": _stats([r["residual_rms_nm"] for r in rs])
                    }
                res["target"] = "<= 0.2 Nm RMS with 100 % support"
            elif case == "assisted":
                for name, adaptive in (("adaptive", True), ("fixed_full_assist", False)):
                    rs = [case_assisted(tmp, k, adaptive) for k in range(seeds)]
                    res[name] = {
                        "assist_fall": _stats([r["assist_fall"] for r in rs]),
                        "robot_torque_fall": _stats([r["robot_torque_fall"] for r in rs]),
                        "max_error_deg": _stats([r["max_error_deg"] for r in rs]),
                        "example": rs[0]["per_repetition"],
                    }
                res["target"] = "assistance falls >= 50 % from strength 0.2 to 0.8, tracking error <= 5 deg"
            elif case in ("spasm_step", "spasm_ramp", "wall"):
                for name, on in (("yield", True), ("no_yield", False)):
                    rs = [case_disturbance(tmp, k, case, on) for k in range(seeds)]
                    res[name] = {
                        "detection_delay_s": _stats([r["detection_delay_s"] for r in rs]),
                        "max_torque_on_patient_nm": _stats([r["max_torque_on_patient_nm"] for r in rs]),
                        "max_robot_on_forearm_nm": _stats([r["max_robot_on_forearm_nm"] for r in rs]),
                        "over_limit_nm": _stats([r["over_limit_nm"] for r in rs]),
                        "max_speed_rad_s": _stats([r["max_speed_rad_s"] for r in rs]),
                        "states": sorted({r["state"] for r in rs}),
                        "detected": sum(r["detection_delay_s"] is not None for r in rs),
                        "per_seed": [
                            {
                                k: r[k]
                                for k in (
                                    "spasm_sign",
                                    "moving_up",
                                    "detection_delay_s",
                                    "max_torque_on_patient_nm",
                                    "max_speed_rad_s",
                                    "true_range_rad",
                                    "state",
                                )
                            }
                            | {"event": r["last_event"]["kind"] if r["last_event"] else None}
                            for r in rs
                        ],
                        "example": rs[0],
                    }
                res["target"] = (
                    "detected <= 0.1 s after the true torque crosses the limit; on the patient <= limit + 1 Nm"
                )
            elif case == "resistive":
                for name, d_nms, k_nm in (
                    ("programmed", RESIST_D_NMS_PER_RAD, RESIST_K_NM_PER_RAD),
                    ("no_resistance", 0.0, 0.0),
                ):
                    rs = [case_resistive(tmp, s, d_nms, k_nm) for s in range(seeds)]
                    res[name] = {
                        "programmed_d_nms_per_rad": d_nms,
                        "programmed_k_nm_per_rad": k_nm,
                        "felt_d_nms_per_rad": _stats([r["felt_d_nms_per_rad"] for r in rs]),
                        "felt_k_nm_per_rad": _stats([r["felt_k_nm_per_rad"] for r in rs]),
                        "felt_d_error_nms_per_rad": _stats([r["felt_d_nms_per_rad"] - d_nms for r in rs]),
                        "felt_k_error_nm_per_rad": _stats([r["felt_k_nm_per_rad"] - k_nm for r in rs]),
                        "fit_residual_rms_nm": _stats([r["fit_residual_rms_nm"] for r in rs]),
                        "states": sorted({r["state"] for r in rs}),
                        "yield_events": sum(r["yielded"] for r in rs),
                    }
                res["target"] = "the felt D and K within 10 % of the programmed ones (none: near 0)"
            elif case == "yield_bound":
                for kind in ("spasm_step", "spasm_ramp"):
                    for sign, name in ((1.0, "flexor"), (-1.0, "extensor")):
                        res[f"{kind}_{name}"] = [
                            case_yield_bound(tmp, kind, sign, up) for up in (True, False)
                        ]
                res["target"] = (
                    "the floor of the torque on the patient for ANY yield (compare spasm_step, spasm_ramp)"
                )
            elif case == "estimate_hold":
                for s in (0.2, 0.5):
                    row = {}
                    for name, hold in (("hold", True), ("no_hold", False)):
                        rs = [case_estimate_hold(tmp, k, s, hold) for k in range(seeds)]
                        row[name] = {
                            "g_h_moved_rel": _stats([r["g_h_moved_rel"] for r in rs]),
                            "held_fraction": _stats([r["held_fraction"] for r in rs]),
                            "patient_torque_max_rel_gravity": _stats(
                                [r["patient_torque_max_rel_gravity"] for r in rs]
                            ),
                            "trusted_at_end": sum(bool(r["trusted_at_end"]) for r in rs),
                        }
                    res[f"strength_{s}"] = row
                res["target"] = "the trusted estimate moves <= 1 % while the patient is active >= 20 %"
            else:
                raise SystemExit(f"unknown case {case!r} (allowed: {', '.join(CASES)})")
            res["wall_s"] = time.monotonic() - t0
            out["cases"][case] = res
    out["wall_s"] = time.monotonic() - t_start
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds per figure (default 10)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, of {', '.join(CASES)}")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    cases = tuple(c for c in args.cases.split(",") if c)
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"unknown case(s) {bad} (allowed: {', '.join(CASES)})")
    print(json.dumps(run(cases, args.seeds), indent=1, default=lambda o: None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
