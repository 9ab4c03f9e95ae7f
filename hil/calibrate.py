"""``hil calibrate``: identify the robot's own J_n, k_t, B, F_S and m_R g r_R through the drive.

Run it on the robot *without* a patient's arm. The procedure and the model are in
:mod:`hil.identification`; this module connects it to a drive (any :class:`drivers.base.DriveABC`
built from the config's ``bus:``/``drive:`` sections), checks the drive is in a safe state,
runs the experiments, fits, and writes a **new** reviewed config fragment (never the active
config), plots and a JSON report.

Config sections used (each parsed by its owner): ``bus`` (BusConfig), ``drive`` (the driver's
``from_config``), ``robot`` (nominal RobotParams: feed-forward and the arm check), ``safety``
(SafetyLimits; rom_min_rad, rom_max_rad, max_velocity_rad_s, max_current_a must be written out),
``loop`` (LoopConfig: period and real-time/lockstep), ``calibration`` (ExcitationConfig).

Scale (see :mod:`hil.identification`): by default k_t is taken from the drive: 0x3001:05 torque
constant x ``drive.gear_ratio`` x ``--gear-efficiency`` (1.0 unless given), with
``--kt-rel-uncertainty`` (default 0.05) in the intervals. For k_t in absolute terms use a test
mass, in two runs::

    hil calibrate --config C --save-recording robot.npz            # nothing attached
    hil calibrate --config C --test-mass-kg 1.0 --test-mass-radius-m 0.2 --robot-recording robot.npz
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

from hil.errors import ConfigError, HilError, HilTimeoutError
from hil.identification import (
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
from hil.params import RobotParams

log = logging.getLogger(__name__)

_MAX_REL_CI95 = 0.10
"""A result whose 95 % half-width exceeds this fraction (J, k_t, g_r) is refused, not written."""


class DriveIO:
    """A :class:`drivers.base.DriveABC` as a :class:`hil.identification.JointIO`.

    The requested current is sent as a joint torque ``current x k_t_cmd`` (``k_t_cmd`` is the
    driver's own conversion constant, 0x3001:05 x gear ratio, so the drive applies that current);
    the measurement is the drive's position, velocity and *measured* current.

    Args:
        drive: An opened drive.
        period_s: Loop period (s).
        lockstep: SYNC then wait for the TPDOs (simulated drive), else real-time deadlines.
        k_t_cmd_nm_per_a: Joint torque per motor ampere the drive uses to convert commands.
    """

    def __init__(self, drive: Any, period_s: float, lockstep: bool, k_t_cmd_nm_per_a: float) -> None:
        self.drive = drive
        self.period_s = period_s
        self.lockstep = lockstep
        self.k = k_t_cmd_nm_per_a
        self._deadline = time.monotonic()
        self.stopped = False

    def cycle(self, torque_nm: float) -> Any:
        """One period with ``torque_nm``; returns the DriveState."""
        d = self.drive
        if self.lockstep:
            d.write(torque_nm, 0.0)
            d.send_sync()
            return d.poll(max(0.5, 50 * self.period_s))
        self._deadline += self.period_s
        now = time.monotonic()
        if self._deadline > now:
            time.sleep(self._deadline - now)
        else:
            self._deadline = now
        st = d.poll(0.0)
        d.write(torque_nm, 0.0)
        d.send_sync()
        return st

    def exchange(self, current_a: float) -> tuple[float, float, float]:
        from drivers.base import DrivePhase

        try:
            st = self.cycle(current_a * self.k)
        except HilTimeoutError as err:
            self.safe_stop()
            raise CalibrationAborted(f"drive stopped answering: {err}") from err
        if st.phase is not DrivePhase.ENABLED:
            self.safe_stop()
            raise CalibrationAborted(
                f"drive left OPERATION ENABLED ({st.phase.value}"
                + (f", fault 0x{st.fault_code:04X} {st.fault_text}" if st.fault_code else "") + ")")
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
        except HilError:
            log.exception("safe stop: the drive did not answer")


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
            f"the drive is in FAULT (0x{st.fault_code:04X} {st.fault_text}): remove the cause and reset it first")
    if st.phase is not DrivePhase.DISABLED:
        raise CalibrationRefused(f"the drive is {st.phase.value}, not disabled: another master may be driving it")
    return st


def _load(path: Path) -> dict[str, Any]:
    from drivers.base import BusConfig
    from hil.config import read_yaml, section
    from hil.rtloop import LoopConfig

    src = str(path)
    doc = read_yaml(path)
    drive = section(doc, "drive", source=src, required=True)
    if "driver" not in drive:
        raise ConfigError("missing", key="drive.driver", source=src)
    if "robot" not in doc:
        raise CalibrationRefused(f"{src}: no robot section: the nominal robot model is needed for the feed-forward "
                                 "and the attached-arm check (start from the datasheet values)")
    return {
        "source": src,
        "bus": BusConfig.from_mapping(section(doc, "bus", source=src, required=True), source=src),
        "driver": drive["driver"],
        "drive": {k: val for k, val in drive.items() if k != "driver"},
        "robot": RobotParams.from_mapping(section(doc, "robot", source=src), source=src),
        "limits": MotionLimits.from_safety_section(doc.get("safety"), source=src),
        "loop": LoopConfig.from_mapping(section(doc, "loop", source=src), source=src),
        "calibration": ExcitationConfig.from_mapping(section(doc, "calibration", source=src), source=src),
    }


def _out_paths(args: argparse.Namespace, config: Path) -> Path:
    stamp = _dt.datetime.now(tz=_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    out = Path(args.out) if args.out else Path(f"calibration-{stamp}.yaml")
    if out.suffix not in (".yaml", ".yml"):
        raise ConfigError("must end in .yaml", key="--out")
    if out.exists():
        raise CalibrationRefused(f"{out} exists: the result is always written to a new file")
    if out.resolve() == config.resolve():
        raise CalibrationRefused("--out names the active config: the result is a fragment to review, never written over it")
    return out


def save_recording(rec: Recording, path: Path) -> None:
    """Store a recording (npz) for the test-mass second run."""
    np.savez_compressed(path, dt_s=rec.dt_s, theta_rad=rec.theta_rad, dtheta_rad_s=rec.dtheta_rad_s,
                        current_a=rec.current_a, current_cmd_a=rec.current_cmd_a, theta_ref_rad=rec.theta_ref_rad,
                        phase=rec.phase, label=rec.label)


def load_recording(path: Path) -> Recording:
    """Load a recording written by :func:`save_recording`.

    Raises:
        ConfigError: Missing or unreadable file.
    """
    try:
        z = np.load(path)
        return Recording(float(z["dt_s"]), z["theta_rad"], z["dtheta_rad_s"], z["current_a"], z["current_cmd_a"],
                         z["theta_ref_rad"], z["phase"], str(z["label"]))
    except (OSError, KeyError, ValueError) as err:
        raise ConfigError(f"cannot read recording: {err}", key="--robot-recording", source=str(path)) from None


def fragment_text(ident: Identified, *, config: str, identity: dict[str, Any], nominal: RobotParams) -> str:
    """The reviewed config fragment (YAML with the provenance in comments)."""
    p = ident.params
    lines = [
        "# Robot identification by `hil calibrate` -- REVIEW before use.",
        f"# Date (UTC): {_dt.datetime.now(tz=_dt.timezone.utc).isoformat(timespec='seconds')}",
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
        lines.append(f"# {name:<16} {getattr(p, name):<12.6g} {ident.ci95.get(name, 0.0):<12.3g} {getattr(nominal, name):.6g}")
    lines.append("robot:")
    for name in ("j_kgm2", "k_t_nm_per_a", "b_nms_per_rad", "f_s_nm", "g_r_nm"):
        lines.append(f"  {name}: {getattr(p, name):.6g}")
    return "\n".join(lines) + "\n"


def plot_calibration(recs: list[Recording], ident: Identified, cfg: ExcitationConfig, path: Path) -> Path:
    """Recording overview, current fit and friction curve to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.identification import regressors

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
        pa = np.array([ident.params.j_kgm2, ident.params.b_nms_per_rad, ident.params.f_s_nm, ident.params.g_r_nm]) / k
        axes[1].plot(y, lw=0.6, label="measured current (fit samples)")
        axes[1].plot(X @ pa, lw=0.6, label="model")
        axes[1].set_ylabel("I (A)")
        axes[1].set_xlabel("fit sample index (samples with |dtheta| > v_min, away from reversals, in time order)")
        axes[1].legend(loc="upper right")
        w = X[:, 1]
        fr = k * (y - X[:, 0] * pa[0] - X[:, 3] * pa[3])
        axes[2].plot(w, fr, ",", alpha=0.5, label="measured friction torque")
        ws = np.linspace(w.min(), w.max(), 200)
        axes[2].plot(ws, ident.params.b_nms_per_rad * ws + ident.params.f_s_nm * np.sign(ws), label="B w + F_S sign(w)")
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
    parser.add_argument("--config", type=Path, required=True, help="service config (bus, drive, robot, safety, loop, calibration)")
    parser.add_argument("--out", type=Path, default=None, help="new YAML fragment to write (default calibration-<UTC>.yaml)")
    parser.add_argument("--yes", action="store_true", help="do not ask for the 'nothing attached' confirmation")
    parser.add_argument("--gear-efficiency", type=float, default=1.0, help="for k_t from the drive: joint k_t = 0x3001:05 x gear x this")
    parser.add_argument("--kt-nm-per-a", type=float, default=None, help="joint k_t known from elsewhere (Nm/A), instead of the drive's")
    parser.add_argument("--kt-rel-uncertainty", type=float, default=0.05, help="1-sigma relative uncertainty of that k_t")
    parser.add_argument("--save-recording", type=Path, default=None, help="also store the recording (npz) for a test-mass run")
    parser.add_argument("--test-mass-kg", type=float, default=None, help="a known test mass is attached (second run)")
    parser.add_argument("--test-mass-radius-m", type=float, default=None, help="its centre of mass from the axis (m)")
    parser.add_argument("--robot-recording", type=Path, default=None, help="the first (nothing attached) run's --save-recording file")


def run(args: argparse.Namespace) -> int:
    """Run ``hil calibrate``; 0 when a fragment was written."""
    from rich.console import Console

    from drivers import get_driver_class
    from hil.rtloop import LoopMode

    con = Console(highlight=False, soft_wrap=True)
    cfg = _load(args.config)
    out = _out_paths(args, args.config)
    mass_mode = args.test_mass_kg is not None or args.test_mass_radius_m is not None
    if mass_mode and (args.test_mass_kg is None or args.test_mass_radius_m is None or args.robot_recording is None):
        raise ConfigError("a test-mass run needs --test-mass-kg, --test-mass-radius-m and --robot-recording", key="--test-mass-kg")
    robot_rec = load_recording(args.robot_recording) if mass_mode else None
    if not args.yes:
        what = (f"the {args.test_mass_kg:g} kg test mass at {args.test_mass_radius_m:g} m and nothing else" if mass_mode
                else "NOTHING (no patient's arm, no load)")
        con.print(f"The robot will move through [{cfg['limits'].rom_min_rad:g}, {cfg['limits'].rom_max_rad:g}] rad. "
                  f"Attached must be {what}. Type 'yes' to start: ", end="")
        if input().strip().lower() != "yes":
            con.print("not started")
            return 1
    loop = cfg["loop"]
    period = loop.period_s
    lockstep = loop.mode is LoopMode.LOCKSTEP
    nominal: RobotParams = cfg["robot"]
    run_nominal = with_added_load(nominal, mass_kg=args.test_mass_kg, radius_m=args.test_mass_radius_m) if mass_mode else nominal
    estop = threading.Event()
    old = signal.signal(signal.SIGINT, lambda *_: estop.set())
    drive = get_driver_class(cfg["driver"]).from_config(cfg["bus"], cfg["drive"], period_s=period, lockstep=lockstep,
                                                         source=cfg["source"])
    try:
        drive.open()
        identity = dict(getattr(drive, "identity", {}) or {})
        gear = float(getattr(getattr(drive, "config", None), "gear_ratio", 1.0))
        kt_unm = identity.get("torque_constant_unm_a")
        if not kt_unm:
            raise CalibrationRefused("the drive reports no torque constant (0x3001:05): cannot command a current")
        k_cmd = kt_unm * 1e-6 * abs(gear)
        io = DriveIO(drive, period, lockstep, k_cmd)
        st = precheck_drive(io)
        theta0 = st.position_rad
        hold = run_nominal.g_r_nm * math.cos(theta0)
        drive.request_enable()
        st = _wait_phase(io, _enabled(), 2.0, torque_nm=hold)
        if st.phase is not _enabled():
            raise CalibrationRefused(f"the drive did not enable within 2 s ({st.phase.value})")
        con.print(f"drive enabled at {st.position_rad:.3f} rad; running the experiments "
                  f"({'lockstep' if lockstep else 'real time'}, {period * 1e3:g} ms)...")
        rec, exc, resid = run_procedure(io, st.position_rad, run_nominal, cfg["limits"], cfg["calibration"],
                                        label="mass" if mass_mode else "robot", estop=estop.is_set, dt_s=period)
        con.print(f"probe: unexplained torque {resid:.2f} Nm (nothing unexpected attached); {exc.duration_s:.0f} s of data")
        drive.request_disable()
        _wait_phase(io, _disabled(), 1.0)
    except (CalibrationAborted, CalibrationRefused) as err:
        con.print(f"[bold red]REFUSED/ABORTED[/]: {err}")
        return 1
    finally:
        signal.signal(signal.SIGINT, old)
        drive.shutdown()
    if args.save_recording:
        save_recording(rec, args.save_recording)
    ccfg = cfg["calibration"]
    if mass_mode:
        assert robot_rec is not None
        ident = scale_test_mass(fit_per_ampere([robot_rec], ccfg), fit_per_ampere([rec], ccfg),
                                mass_kg=args.test_mass_kg, radius_m=args.test_mass_radius_m)
        recs = [robot_rec, rec]
    else:
        kt = args.kt_nm_per_a if args.kt_nm_per_a is not None else k_cmd * args.gear_efficiency
        ident = scale_known_kt(fit_per_ampere([rec], ccfg), kt, args.kt_rel_uncertainty)
        if args.kt_nm_per_a is None:
            ident = Identified(ident.params, ident.ci95, ident.kt_source, ident.per_ampere, ident.notes + (
                f"k_t source: drive 0x3001:05 = {kt_unm} uNm/A x gear {abs(gear):g} x efficiency {args.gear_efficiency:g}",))
        recs = [rec]
    bad = check_plausible(ident, nominal, ccfg.plausible_factor)
    wide = [n for n in ("j_kgm2", "k_t_nm_per_a", "g_r_nm")
            if ident.ci95.get(n, 0.0) > _MAX_REL_CI95 * getattr(ident.params, n)]
    report = ident.to_dict() | {"config": cfg["source"], "identity": {k: v for k, v in identity.items() if isinstance(v, (int, float, str))},
                                "probe_residual_nm": resid, "implausible": bad, "too_uncertain": wide}
    report_path = out.with_suffix(".json")
    if bad or wide:
        report_path.write_text(json.dumps(report, indent=1))
        con.print(f"[bold red]NOT WRITTEN[/]: implausible {bad or '-'}; too uncertain {wide or '-'} (report {report_path})")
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


__all__ = ["DriveIO", "add_arguments", "fragment_text", "load_recording", "precheck_drive", "run", "save_recording"]
