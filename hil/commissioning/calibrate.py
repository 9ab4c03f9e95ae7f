"""``hil calibrate``: identify the robot's own J_n, k_t, B, F_S and m_R g r_R through the drive.

Run it on the robot *without* a patient's arm. The procedure and the model are in
:mod:`hil.commissioning.identification`; this module connects it to a drive (any :class:`drivers.base.DriveABC`
built from the config's ``bus:``/``drive:`` sections), checks the drive is in a safe state,
runs the experiments, fits, and writes a **new** reviewed config fragment (never the active
config), plots and a JSON report.

Config sections used (each parsed by its owner): ``bus`` (BusConfig), ``drive`` (the driver's
``from_config``), ``robot`` (nominal RobotParams: feed-forward and the arm check), ``safety``
(SafetyLimits; rom_min_rad, rom_max_rad, max_velocity_rad_s, max_current_a must be written out),
``loop`` (LoopConfig: period and real-time/lockstep), ``calibration`` (ExcitationConfig).

Scale (see :mod:`hil.commissioning.identification`): by default k_t is taken from the drive: 0x3001:05 torque
constant x ``drive.gear_ratio`` x ``--gear-efficiency`` (1.0 unless given), with
``--kt-rel-uncertainty`` (default 0.05) in the intervals. For k_t in absolute terms use a test
mass: in one invocation, which pauses between the run with nothing attached and the run with the
mass for the operator to attach it, or in two::

    hil calibrate --config C --test-mass-kg 1.0 --test-mass-radius-m 0.2                  # one, with the pause
    hil calibrate --config C --save-recording robot.npz                                   # or: nothing attached
    hil calibrate --config C --test-mass-kg 1.0 --test-mass-radius-m 0.2 --robot-recording robot.npz

Late frames are handled as ``hil run`` handles them (:class:`DriveIO`); every failure is one
clear line and exit 1, never a traceback. ``config/calibrate-sim.yaml`` rehearses it all on the
simulator.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.commissioning.identification import (
    CalibrationAborted,
    CalibrationRefused,
    ExcitationConfig,
    Identified,
    MotionLimits,
    Recording,
    check_plausible,
    fit_per_ampere,
    run_procedure,
    scale_known_kt,
    scale_test_mass,
    with_added_load,
)
from hil.core.params import RobotParams
from hil.errors import ConfigError, HilError, HilTimeoutError

log = logging.getLogger(__name__)

_MAX_REL_CI95 = 0.10
"""A result whose 95 % half-width exceeds this fraction (J, k_t, g_r) is refused, not written."""


class DriveIO:
    """A :class:`drivers.base.DriveABC` as a :class:`hil.commissioning.identification.JointIO`.

    The requested current is sent as a joint torque ``current x k_t_cmd`` (``k_t_cmd`` is the
    driver's own conversion constant, the drive's torque constant x gear ratio, so the drive
    applies that current); the measurement is the drive's position, velocity and *measured*
    current.

    Late frames are handled as ``hil run`` handles them. In real time a SYNC whose samples have
    not arrived by the next tick is not fatal: the tick goes on with the last state and the
    sample is marked irregular (:attr:`regular` False; the fit keeps its filter window clear of
    it), and only ``tpdo_timeout_s`` without any fresh sample (``safety.tpdo_timeout_s``, the
    supervisor's watchdog) aborts. A tick that starts more than 30 % of a period late is
    irregular too. In lockstep a SYNC unanswered within ``lockstep_timeout_s`` aborts.

    Args:
        drive: An opened drive.
        period_s: Loop period (s).
        lockstep: SYNC then wait for the TPDOs (simulated drive), else real-time deadlines.
        k_t_cmd_nm_per_a: Joint torque per motor ampere the drive uses to convert commands.
        tpdo_timeout_s: Real time: no fresh sample for this long aborts (s).
        spin_s: Real time: sleep until this long before each deadline, then spin (s), as
            :class:`hil.service.rtloop.RtLoop` does (``loop.spin_s``).
        lockstep_timeout_s: Lockstep: how long to wait for one SYNC's samples (s); in lockstep a
            stalled process only pauses the run, so this is generous.

    Attributes:
        regular: Whether the sample of the last :meth:`cycle` came on time, exactly one new one.
        irregular_samples: Count of samples that were not regular.
        poll_timeouts: Ticks whose samples had not arrived.
    """

    FIRST_SAMPLE_S = 0.25
    """Grace for the very first sample (as the driver's)."""
    LATE_FRACTION = 0.3
    """A tick starting later than this fraction of a period is irregular."""
    MAX_STALL_S = 0.02
    """A tick that starts this much after its deadline aborts: the robot ran on the held command
    for that long (the drive applies the last RPDO until the next SYNC), and chasing the
    excitation afterwards swings it toward the velocity limit. A lab PC with the real-time
    settings never stalls this long; a loaded shared host does."""
    KEEP_UP_WINDOW_S = 0.25
    """Time constant of the running fraction of irregular samples (s)."""
    KEEP_UP_MAX = 0.5
    """More than this running fraction of irregular samples aborts: a loop that cannot keep up
    (a loaded host) would track the excitation on stale samples, and its PD loop, tuned for one
    sample of delay, goes unstable; better a clear refusal than a robot swinging to a limit."""

    def __init__(
        self,
        drive: Any,
        period_s: float,
        lockstep: bool,
        k_t_cmd_nm_per_a: float,
        *,
        tpdo_timeout_s: float = 0.05,
        lockstep_timeout_s: float = 2.0,
        spin_s: float = 0.0002,
    ) -> None:
        self.drive = drive
        self.period_s = period_s
        self.spin_s = spin_s
        self.lockstep = lockstep
        self.k = k_t_cmd_nm_per_a
        self.tpdo_timeout_s = tpdo_timeout_s
        self.lockstep_timeout_s = max(lockstep_timeout_s, 50 * period_s)
        self._deadline = time.monotonic()
        self._last_index = drive.state.sample_index
        self._last_fresh_s = time.monotonic()
        self._first = True
        self.stopped = False
        self.regular = True
        self.irregular_samples = 0
        self.poll_timeouts = 0
        self.late_ticks = 0
        self.stale_ticks = 0
        self.max_stale_ms = 0.0
        self.irregular_fraction = 0.0
        self._ticks = 0
        self._alpha = min(1.0, period_s / self.KEEP_UP_WINDOW_S)

    def resync(self) -> None:
        """Restart the deadline grid now, after a deliberate pause between experiments (a fit,
        building the next excitation), which is not a stall of the loop."""
        self._deadline = time.monotonic()

    def cycle(self, torque_nm: float) -> Any:
        """One period with ``torque_nm``; returns the DriveState.

        Raises:
            CalibrationAborted: No fresh sample within the watchdog (real time), or a SYNC not
                answered (lockstep).
        """
        d = self.drive
        if self.lockstep:
            d.write(torque_nm, 0.0)
            d.send_sync()
            try:
                st = d.poll(self.lockstep_timeout_s)
            except HilTimeoutError as err:
                raise CalibrationAborted(f"the drive stopped answering SYNC (lockstep): {err}") from err
            self.regular = st.sample_index == self._last_index + 1
            self._last_index = st.sample_index
            return st
        self._deadline += self.period_s
        now = time.monotonic()
        late = False
        if self._deadline > now:
            rest = self._deadline - now - self.spin_s
            if rest > 0.0:
                time.sleep(rest)
            while time.monotonic() < self._deadline:
                pass
            now = time.monotonic()
        else:
            behind = now - self._deadline
            late = behind > self.LATE_FRACTION * self.period_s
            self._deadline = now
            self.late_ticks += late
            if behind > self.MAX_STALL_S and not self.stopped and not self._first:
                raise CalibrationAborted(
                    f"the loop stalled for {behind * 1e3:.0f} ms (more than {self.MAX_STALL_S * 1e3:.0f} ms on the held "
                    "command); calibrate on a quiet host with the real-time settings (hil doctor), or rehearse in "
                    "lockstep (loop.mode: lockstep)"
                )
        try:
            st = d.poll(0.0)
        except HilTimeoutError:
            self.poll_timeouts += 1
            st = d.state
        idx = st.sample_index
        if idx != self._last_index:
            self.regular = idx == self._last_index + 1 and not late
            self._last_index = idx
            self._last_fresh_s = now
            self._first = False
        else:
            self.regular = False
            self.stale_ticks += 1
            self.max_stale_ms = max(self.max_stale_ms, (now - self._last_fresh_s) * 1e3)
            limit = max(self.tpdo_timeout_s, self.FIRST_SAMPLE_S) if self._first else self.tpdo_timeout_s
            if now - self._last_fresh_s > limit:
                raise CalibrationAborted(
                    f"no sample from the drive for {(now - self._last_fresh_s) * 1e3:.0f} ms "
                    f"(safety.tpdo_timeout_s = {self.tpdo_timeout_s * 1e3:.0f} ms)"
                )
        if not self.regular:
            self.irregular_samples += 1
        self._ticks += 1
        self.irregular_fraction += self._alpha * ((0.0 if self.regular else 1.0) - self.irregular_fraction)
        if (
            not self.stopped
            and self._ticks * self.period_s > self.KEEP_UP_WINDOW_S
            and self.irregular_fraction > self.KEEP_UP_MAX
        ):
            raise CalibrationAborted(
                f"the loop cannot keep up in real time: {self.irregular_fraction * 100:.0f} % of the samples of the "
                f"last {self.KEEP_UP_WINDOW_S:g} s came late or not at all (a loaded host?); calibrate on a quiet "
                "host with the real-time settings (hil doctor), or rehearse in lockstep (loop.mode: lockstep)"
            )
        d.write(torque_nm, 0.0)
        d.send_sync()
        return st

    def exchange(self, current_a: float) -> tuple[float, float, float]:
        from drivers.base import DrivePhase

        try:
            st = self.cycle(current_a * self.k)
        except CalibrationAborted:
            self.safe_stop()
            raise
        if st.phase is not DrivePhase.ENABLED:
            self.safe_stop()
            raise CalibrationAborted(
                f"drive left OPERATION ENABLED ({st.phase.value}"
                + (f", fault 0x{st.fault_code:04X} {st.fault_text}" if st.fault_code else "")
                + ")"
            )
        return st.position_rad, st.velocity_rad_s, st.current_a

    def safe_stop(self) -> None:
        """Quick stop (the drive's ramp, configured to hold), for about 0.5 s of cycles."""
        if self.stopped:
            return
        self.stopped = True
        try:
            self.drive.request_quick_stop()
            for _ in range(max(1, int(0.5 / self.period_s))):
                self.cycle(0.0)
        except HilError as err:  # the drive's own heartbeat watch quick-stops it anyway
            log.warning(
                "safe stop: the drive did not answer (%s); its heartbeat timeout will quick-stop it", err
            )


def _wait_phase(io: DriveIO, want: Any, timeout_s: float, torque_nm: float = 0.0) -> Any:
    deadline = time.monotonic() + timeout_s
    n = 0
    st = io.drive.state
    while time.monotonic() < deadline or n < int(timeout_s / io.period_s):
        st = io.cycle(torque_nm)
        n += 1
        if st.phase is want:
            return st
        if n > 10 * int(timeout_s / io.period_s):
            break
    return st


def check_reference(drive: Any, holding_brake: bool = False) -> None:
    """The service's own enable check (:meth:`hil.service.safety.Supervisor.reference_refusal`)
    before calibration moves the arm: the drive's position referenced (homed, or an absolute
    encoder), its set-up read back, its safe torque off not active. An unreferenced incremental
    encoder counts from wherever the arm was at power-up, so the ROM calibration moves through
    would be off by as much.

    ``holding_brake``: the config's ``safety.holding_brake`` (a category 0 e-stop without one is
    refused, as by the service).

    Raises:
        CalibrationRefused: The service would refuse to enable this drive (its reason, and the
            drive's own words on its reference).
    """
    from hil.service.safety import SafetyLimits, Supervisor, format_reason

    sup = Supervisor(SafetyLimits(holding_brake=holding_brake), k_t_nm_per_a=1.0, dt_s=0.001)
    sup.reference_source = drive
    r = sup.reference_refusal()
    if r is not None:
        raise CalibrationRefused(
            f"{format_reason(r, 0.0, 0.0, sup.state)} ({getattr(drive, 'reference_text', '') or 'no reference'}); "
            "hil calibrate moves the arm through the range of motion only on a referenced drive"
        )


def precheck_drive(io: DriveIO) -> Any:
    """The drive must be powered off and fault-free before calibration takes it over.

    Raises:
        CalibrationRefused: The drive is in fault, already enabled, in quick stop, or silent.
    """
    from drivers.base import DrivePhase

    st = None
    for _ in range(max(5, int(0.05 / io.period_s))):
        st = io.cycle(0.0)
    if st is None or st.sample_index == 0:
        raise CalibrationRefused("the drive sends no state: not in a safe, known state")
    if st.phase is DrivePhase.FAULT:
        raise CalibrationRefused(
            f"the drive is in FAULT (0x{st.fault_code:04X} {st.fault_text}): remove the cause and reset it first"
        )
    if st.phase is not DrivePhase.DISABLED:
        raise CalibrationRefused(
            f"the drive is {st.phase.value}, not disabled: another master may be driving it"
        )
    return st


def _load(path: Path) -> dict[str, Any]:
    from drivers.base import BusConfig
    from hil.config.loader import read_yaml, section
    from hil.service.rtloop import LoopConfig

    src = str(path)
    doc = read_yaml(path)
    drive = section(doc, "drive", source=src, required=True)
    if "driver" not in drive:
        raise ConfigError("missing", key="drive.driver", source=src)
    if "robot" not in doc:
        raise CalibrationRefused(
            f"{src}: no robot section: the nominal robot model is needed for the feed-forward "
            "and the attached-arm check (start from the datasheet values)"
        )
    return {
        "source": src,
        "bus": BusConfig.from_mapping(section(doc, "bus", source=src, required=True), source=src),
        "driver": drive["driver"],
        "drive": {k: val for k, val in drive.items() if k != "driver"},
        "robot": RobotParams.from_mapping(section(doc, "robot", source=src), source=src),
        "limits": MotionLimits.from_safety_section(doc.get("safety"), source=src),
        "holding_brake": (doc.get("safety") or {}).get("holding_brake", False) is True,
        "loop": LoopConfig.from_mapping(section(doc, "loop", source=src), source=src),
        "calibration": ExcitationConfig.from_mapping(section(doc, "calibration", source=src), source=src),
    }


def _out_paths(args: argparse.Namespace, config: Path) -> Path:
    stamp = _dt.datetime.now(tz=_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.out) if args.out else Path(f"calibration-{stamp}.yaml")
    if out.suffix not in (".yaml", ".yml"):
        raise ConfigError("must end in .yaml", key="--out")
    if out.exists():
        raise CalibrationRefused(f"{out} exists: the result is always written to a new file")
    if out.resolve() == config.resolve():
        raise CalibrationRefused(
            "--out names the active config: the result is a fragment to review, never written over it"
        )
    return out


def save_recording(rec: Recording, path: Path) -> None:
    """Store a recording (npz) for the test-mass second run."""
    np.savez_compressed(
        path,
        dt_s=rec.dt_s,
        theta_rad=rec.theta_rad,
        dtheta_rad_s=rec.dtheta_rad_s,
        current_a=rec.current_a,
        current_cmd_a=rec.current_cmd_a,
        theta_ref_rad=rec.theta_ref_rad,
        phase=rec.phase,
        label=rec.label,
        valid=rec.valid if rec.valid is not None else np.ones(len(rec.theta_rad), dtype=bool),
    )


def load_recording(path: Path) -> Recording:
    """Load a recording written by :func:`save_recording`.

    Raises:
        ConfigError: Missing or unreadable file.
    """
    try:
        z = np.load(path)
        return Recording(
            float(z["dt_s"]),
            z["theta_rad"],
            z["dtheta_rad_s"],
            z["current_a"],
            z["current_cmd_a"],
            z["theta_ref_rad"],
            z["phase"],
            str(z["label"]),
            z["valid"].astype(bool) if "valid" in z.files else None,
        )
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(
            f"cannot read recording: {err}", key="--robot-recording", source=str(path)
        ) from None


def fragment_text(ident: Identified, *, config: str, identity: dict[str, Any], nominal: RobotParams) -> str:
    """The reviewed config fragment (YAML with the provenance in comments)."""
    p = ident.params
    lines = [
        "# Robot identification by `hil calibrate` -- REVIEW before use.",
        f"# Date (UTC): {_dt.datetime.now(tz=_dt.UTC).isoformat(timespec='seconds')}",
        f"# Config: {config}",
        f"# Drive: {json.dumps({k: identity[k] for k in sorted(identity) if isinstance(identity[k], (int, float, str))})}",
        f"# Scale: {ident.kt_source.value}",
    ]
    lines += [f"# {n}" for n in ident.notes]
    lines += [
        "# To use it, replace the robot: section of the service config with the one below (by hand,",
        "# after comparing it with the nominal values; this file is never applied automatically).",
        "#",
        "# field            identified   +-95 %       nominal",
    ]
    for name in ("j_kgm2", "k_t_nm_per_a", "b_nms_per_rad", "f_s_nm", "g_r_nm"):
        lines.append(
            f"# {name:<16} {getattr(p, name):<12.6g} {ident.ci95.get(name, 0.0):<12.3g} {getattr(nominal, name):.6g}"
        )
    lines.append("robot:")
    for name in ("j_kgm2", "k_t_nm_per_a", "b_nms_per_rad", "f_s_nm", "g_r_nm"):
        lines.append(f"  {name}: {getattr(p, name):.6g}")
    return "\n".join(lines) + "\n"


def plot_calibration(recs: list[Recording], ident: Identified, cfg: ExcitationConfig, path: Path) -> Path:
    """Recording overview, current fit and friction curve to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.commissioning.identification import regressors

    fig, axes = plt.subplots(3, 1, figsize=(9, 9))
    try:
        rec = recs[0]
        t = np.arange(len(rec.theta_rad)) * rec.dt_s
        axes[0].plot(t, rec.theta_ref_rad, lw=0.8, label="reference")
        axes[0].plot(t, rec.theta_rad, lw=0.8, label="measured")
        axes[0].set_ylabel("theta (rad)")
        axes[0].set_xlabel("time (s)")
        axes[0].legend(loc="upper right")
        axes[0].set_title("excitation: probe, friction sweeps, gravity sweep, chirp")
        X, y = regressors(rec, cfg)
        k = ident.params.k_t_nm_per_a
        pa = (
            np.array(
                [ident.params.j_kgm2, ident.params.b_nms_per_rad, ident.params.f_s_nm, ident.params.g_r_nm]
            )
            / k
        )
        axes[1].plot(y, lw=0.6, label="measured current (fit samples)")
        axes[1].plot(X @ pa, lw=0.6, label="model")
        axes[1].set_ylabel("I (A)")
        axes[1].set_xlabel(
            "fit sample index (samples with |dtheta| > v_min, away from reversals, in time order)"
        )
        axes[1].legend(loc="upper right")
        w = X[:, 1]
        fr = k * (y - X[:, 0] * pa[0] - X[:, 3] * pa[3])
        axes[2].plot(w, fr, ",", alpha=0.5, label="measured friction torque")
        ws = np.linspace(w.min(), w.max(), 200)
        axes[2].plot(
            ws, ident.params.b_nms_per_rad * ws + ident.params.f_s_nm * np.sign(ws), label="B w + F_S sign(w)"
        )
        axes[2].set_xlabel("dtheta (rad/s)")
        axes[2].set_ylabel("friction (Nm)")
        axes[2].legend(loc="upper left")
        fig.tight_layout()
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``hil calibrate``."""
    parser.add_argument(
        "--config",
        default=None,
        help="service config (bus, drive, robot, safety, loop, calibration): a file or a shipped profile; "
        "default: $REHAB_HIL_CONFIG, /etc/rehab-hil/config.yaml, ~/.config/rehab-hil/config.yaml",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="new YAML fragment to write (default calibration-<UTC>.yaml)"
    )
    parser.add_argument(
        "--yes", action="store_true", help="do not ask for the 'nothing attached' confirmation"
    )
    parser.add_argument(
        "--gear-efficiency",
        type=float,
        default=1.0,
        help="for k_t from the drive: joint k_t = the drive's torque constant (0x3001:05; 0x6076/0x6075) x gear x this",
    )
    parser.add_argument(
        "--kt-nm-per-a",
        type=float,
        default=None,
        help="joint k_t known from elsewhere (Nm/A), instead of the drive's",
    )
    parser.add_argument(
        "--kt-rel-uncertainty", type=float, default=0.05, help="1-sigma relative uncertainty of that k_t"
    )
    parser.add_argument(
        "--save-recording", type=Path, default=None, help="also store the recording (npz) for a test-mass run"
    )
    parser.add_argument(
        "--test-mass-kg", type=float, default=None, help="a known test mass is attached (second run)"
    )
    parser.add_argument(
        "--test-mass-radius-m", type=float, default=None, help="its centre of mass from the axis (m)"
    )
    parser.add_argument(
        "--robot-recording",
        type=Path,
        default=None,
        help="the first (nothing attached) run's --save-recording file; without it a test-mass "
        "calibration runs both, pausing between them to attach the mass",
    )
    parser.add_argument(
        "--no-pause",
        action="store_true",
        help="do not wait for the operator to attach the test mass between the two runs",
    )


def _confirm(con: Any, text: str) -> bool:
    """Ask on the terminal; True only for 'yes'. End of input counts as no."""
    con.print(text, end="")
    try:
        return input().strip().lower() == "yes"
    except EOFError:
        return False


def _one_pass(
    io: DriveIO,
    cfg: dict[str, Any],
    nominal: RobotParams,
    *,
    label: str,
    estop: threading.Event,
    con: Any,
    lockstep: bool,
    period: float,
) -> tuple[Recording, Any, float]:
    """Precheck, enable, probe + excitation, disable: one recording of the robot as it is now.

    Raises:
        CalibrationRefused / CalibrationAborted: as :func:`hil.commissioning.identification.run_procedure`.
    """
    drive = io.drive
    io.stopped = False
    st = precheck_drive(io)
    theta0 = st.position_rad
    hold = nominal.g_r_nm * math.cos(theta0)
    drive.request_enable()
    st = _wait_phase(io, _enabled(), 2.0, torque_nm=hold)
    if st.phase is not _enabled():
        raise CalibrationRefused(f"the drive did not enable within 2 s ({st.phase.value})")
    con.print(
        f"drive enabled at {st.position_rad:.3f} rad; running the experiments ({label}, "
        f"{'lockstep' if lockstep else 'real time'}, {period * 1e3:g} ms)..."
    )
    from hil.service.rtloop import gc_frozen

    with gc_frozen():  # no collector pause inside the experiments (25-30 ms for a gen-2 pass here)
        rec, exc, resid = run_procedure(
            io,
            st.position_rad,
            nominal,
            cfg["limits"],
            cfg["calibration"],
            label=label,
            estop=estop.is_set,
            dt_s=period,
        )
    con.print(
        f"probe: unexplained torque {resid:.2f} Nm (nothing unexpected attached); {exc.duration_s:.0f} s of data"
        + (
            f"; {io.irregular_samples} late or missing samples left out of the fit"
            if io.irregular_samples
            else ""
        )
    )
    drive.request_disable()
    _wait_phase(io, _disabled(), 1.0)
    return rec, exc, resid


def run(args: argparse.Namespace) -> int:
    """Run ``hil calibrate``; 0 when a fragment was written.

    With ``--test-mass-kg``/``--test-mass-radius-m`` and no ``--robot-recording`` both runs
    happen in one invocation: the robot alone, then the drive is disabled and the operator is
    asked to attach the test mass (``--no-pause`` skips that pause, for scripted rigs), then the
    run with the mass. Declining keeps the first run's recording for a later second invocation.
    """
    from rich.console import Console

    from drivers import get_driver_class
    from hil.service.rtloop import LoopMode, configure_realtime

    con = Console(highlight=False, soft_wrap=True)
    from hil.config.discovery import resolve_config

    args.config = resolve_config(args.config)
    cfg = _load(args.config)
    out = _out_paths(args, args.config)
    mass_mode = args.test_mass_kg is not None or args.test_mass_radius_m is not None
    if mass_mode and (args.test_mass_kg is None or args.test_mass_radius_m is None):
        raise ConfigError(
            "a test-mass run needs --test-mass-kg and --test-mass-radius-m", key="--test-mass-kg"
        )
    robot_rec = load_recording(args.robot_recording) if mass_mode and args.robot_recording else None
    both_runs = mass_mode and robot_rec is None
    if not args.yes:
        what = (
            f"the {args.test_mass_kg:g} kg test mass at {args.test_mass_radius_m:g} m and nothing else"
            if mass_mode and not both_runs
            else "NOTHING (no patient's arm, no load)"
        )
        if not _confirm(
            con,
            f"The robot will move through [{cfg['limits'].rom_min_rad:g}, "
            f"{cfg['limits'].rom_max_rad:g}] rad. Attached must be {what}. Type 'yes' to start: ",
        ):
            con.print("not started")
            return 1
    loop = cfg["loop"]
    period = loop.period_s
    lockstep = loop.mode is LoopMode.LOCKSTEP
    nominal: RobotParams = cfg["robot"]
    mass_nominal = (
        with_added_load(nominal, mass_kg=args.test_mass_kg, radius_m=args.test_mass_radius_m)
        if mass_mode
        else nominal
    )
    estop = threading.Event()
    old = signal.signal(signal.SIGINT, lambda *_: estop.set())
    drive = get_driver_class(cfg["driver"]).from_config(
        cfg["bus"], cfg["drive"], period_s=period, lockstep=lockstep, source=cfg["source"]
    )
    rec: Recording | None = None
    try:
        drive.open()
        check_reference(drive, cfg["holding_brake"])
        identity = dict(getattr(drive, "identity", {}) or {})
        gear = float(getattr(getattr(drive, "config", None), "gear_ratio", 1.0))
        kt_motor = identity.get("torque_constant_nm_per_a")
        if not kt_motor and identity.get("torque_constant_unm_a"):
            kt_motor = identity["torque_constant_unm_a"] * 1e-6
        if not kt_motor:
            raise CalibrationRefused(
                "the drive reports no torque constant (EPOS4 0x3001:05, or 0x6076 / 0x6075): "
                "cannot command a current"
            )
        k_cmd = kt_motor * abs(gear)
        io = DriveIO(
            drive, period, lockstep, k_cmd, tpdo_timeout_s=cfg["limits"].tpdo_timeout_s, spin_s=loop.spin_s
        )
        if not lockstep:  # what hil run asks of the OS (loop.realtime), reported once
            configure_realtime(loop.realtime, logger=log)
        if both_runs:
            robot_rec, _exc, _resid = _one_pass(
                io, cfg, nominal, label="robot", estop=estop, con=con, lockstep=lockstep, period=period
            )
            keep = out.with_suffix(".robot.npz")
            save_recording(robot_rec, keep)
            con.print(f"robot alone: done (recording {keep}). The drive is disabled.")
            if not args.no_pause and not _confirm(
                con,
                f"Attach the {args.test_mass_kg:g} kg test mass at {args.test_mass_radius_m:g} m from the axis "
                "(nothing else), then type 'yes' to continue: ",
            ):
                con.print(
                    f"stopped after the first run; to continue later: hil calibrate --config {args.config} "
                    f"--test-mass-kg {args.test_mass_kg:g} --test-mass-radius-m {args.test_mass_radius_m:g} "
                    f"--robot-recording {keep}"
                )
                return 1
        rec, exc, resid = _one_pass(
            io,
            cfg,
            mass_nominal if mass_mode else nominal,
            label="mass" if mass_mode else "robot",
            estop=estop,
            con=con,
            lockstep=lockstep,
            period=period,
        )
    except (CalibrationAborted, CalibrationRefused) as err:
        con.print(f"[bold red]REFUSED/ABORTED[/]: {err}")
        return 1
    except HilError as err:  # a drive that stops answering, a bus error: said so, never a traceback
        con.print(f"[bold red]ABORTED[/]: {type(err).__name__}: {err}")
        return 1
    finally:
        signal.signal(signal.SIGINT, old)
        drive.shutdown()
    if args.save_recording:
        save_recording(rec, args.save_recording)
    ccfg = cfg["calibration"]
    if mass_mode:
        assert robot_rec is not None
        ident = scale_test_mass(
            fit_per_ampere([robot_rec], ccfg),
            fit_per_ampere([rec], ccfg),
            mass_kg=args.test_mass_kg,
            radius_m=args.test_mass_radius_m,
        )
        recs = [robot_rec, rec]
    else:
        kt = args.kt_nm_per_a if args.kt_nm_per_a is not None else k_cmd * args.gear_efficiency
        ident = scale_known_kt(fit_per_ampere([rec], ccfg), kt, args.kt_rel_uncertainty)
        if args.kt_nm_per_a is None:
            where = (
                "0x3001:05"
                if "torque_constant_unm_a" in identity and identity.get("profile", "epos4") == "epos4"
                else "0x6076 / 0x6075"
            )
            ident = Identified(
                ident.params,
                ident.ci95,
                ident.kt_source,
                ident.per_ampere,
                ident.notes
                + (
                    f"k_t source: drive {where} = {kt_motor * 1e6:.0f} uNm/A x gear {abs(gear):g} x efficiency "
                    f"{args.gear_efficiency:g}",
                ),
            )
        recs = [rec]
    bad = check_plausible(ident, nominal, ccfg.plausible_factor)
    wide = [
        n
        for n in ("j_kgm2", "k_t_nm_per_a", "g_r_nm")
        if ident.ci95.get(n, 0.0) > _MAX_REL_CI95 * getattr(ident.params, n)
    ]
    report = ident.to_dict() | {
        "config": cfg["source"],
        "identity": {k: v for k, v in identity.items() if isinstance(v, (int, float, str))},
        "probe_residual_nm": resid,
        "implausible": bad,
        "too_uncertain": wide,
        "irregular_samples": io.irregular_samples,
        "poll_timeouts": io.poll_timeouts,
    }
    report_path = out.with_suffix(".json")
    if bad or wide:
        report_path.write_text(json.dumps(report, indent=1))
        con.print(
            f"[bold red]NOT WRITTEN[/]: implausible {bad or '-'}; too uncertain {wide or '-'} (report {report_path})"
        )
        return 1
    with open(out, "x", encoding="utf-8") as fh:  # never overwrite
        fh.write(fragment_text(ident, config=cfg["source"], identity=identity, nominal=nominal))
    report_path.write_text(json.dumps(report, indent=1))
    png = plot_calibration(recs, ident, ccfg, out.with_suffix(".png"))
    con.print(fragment_text(ident, config=cfg["source"], identity=identity, nominal=nominal))
    con.print(f"[bold green]written[/]: {out} (review it), {report_path}, {png}")
    return 0


def _enabled() -> Any:
    from drivers.base import DrivePhase

    return DrivePhase.ENABLED


def _disabled() -> Any:
    from drivers.base import DrivePhase

    return DrivePhase.DISABLED


__all__ = [
    "DriveIO",
    "add_arguments",
    "fragment_text",
    "load_recording",
    "precheck_drive",
    "run",
    "save_recording",
]
