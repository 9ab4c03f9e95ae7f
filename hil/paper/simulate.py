"""Closed-loop offline simulation of the paper's scenario: plant + noise + state filter + RTOB +
estimators + PID (paper Figs 3, 6), deterministic for a given seed.

One tick k (period dt) of :func:`simulate_run`::

    reference    traj.evaluate(t_k)                                  (PassiveRomTrajectory)
    feedback     theta_fb, dtheta_fb  (scenario: true state | state filter on the encoder)
    PID          a_ref = Pid.update(ref, feedback)                  (Table II gains)
    current      I_k = (J_n a_ref + g_r cos theta_fb) / k_tn,  clamped to +-current_limit_a  (Fig. 6)
    plant        ElbowPlant.step_current(I_k, dt)                   (RK4, true parameters)
    measurement  theta_m, I_m (scenario noise), velocity/acceleration source (scenario)
    RTOB         y = Rtob.update(I_m, theta_m, dtheta_used)         (eqs 6-9)
    estimators   est.update(ddtheta_used, cos(theta_m), y)          (eqs 10-20, ...)

Scenarios (every choice is a field of :class:`SimConfig`, recorded in the JSON):

``paper``
    The paper's +-5 % noise, read as *multiplicative uniform* noise on the two measured signals
    the estimation sees: ``theta_m = theta (1 + 0.05 u1)``, ``I_m = I (1 + 0.05 u2)``,
    u ~ U(-1, 1) i.i.d. per sample. The controller runs on the true state (a MATLAB-style
    simulation; feeding +-5 % angle noise through P = 11200 would demand +-20 A). The RTOB's
    velocity and the acceleration regressor are the simulator's true values (the paper's
    Fig. 7 shows clean velocity and acceleration): ddtheta = plant mean acceleration over the step.
``realistic``
    No +-5 % noise. The angle is an encoder (quantized to ``encoder_step_rad``), the measured current
    has Gaussian noise (``current_noise_std_a``) and a 1 mA quantum, and the state filter
    (``state_filter_kind``) supplies theta, dtheta for the controller and the RTOB and ddtheta for
    the regressor.

Trajectory: ``theta_ref = centre + A cos(2 pi t / period)`` by default (``ramp_s = 0``): the arm
starts at rest at the top of the range, so velocity is continuous and |ddtheta| <= A (2 pi/T)^2
(4.93 rad/s^2 for the defaults 0.5 rad, 2 s, below ADALINE's 5.7 rad/s^2 stability limit). It is
:class:`hil.core.controller.PassiveRomTrajectory` evaluated a quarter period late. ``ramp_s > 0``
uses that class's smoothstep ramp from the centre instead (peak acceleration is then higher, see
docs/research/paper.md).
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from hil.core import validate as v
from hil.core.controller import PassiveRomTrajectory, Pid, current_reference_a
from hil.core.estimators import Estimator, make_estimator
from hil.core.params import PAPER_PATIENT, PAPER_ROBOT, PatientParams, RobotParams
from hil.core.plant import ElbowPlant
from hil.core.rtob import Rtob
from hil.core.statefilter import make_state_filter
from hil.errors import ConfigError

SCENARIOS = ("paper", "realistic")
INIT_MODES = ("anthropometric", "truth", "zero")

DEFAULT_METHODS = ("rls", "adaline", "rls_pc", "kalman_pc", "kalman_iv")

EPOS4_ENCODER_STEP_RAD = 2.0 * math.pi / (3200 * 13)
"""Joint angle quantum of the shipped EPOS4 set-up (rad): 0x3000:05 = 3200 motor increments per
turn *after* quadrature (the DCF's value, which the simulated drive uses), gear 13:1: 1.51e-4 rad.
The default of the ``realistic`` scenario, so the study and the simulated drive agree."""

EPOS4_VELOCITY_QUANTUM_RAD_S = 2.0 * math.pi / 60.0 / 13
"""Joint velocity quantum of the drive's velocity actual value 0x606C in the EPOS4's default unit
0x60A9 = 0x00B44700 (1 rpm of the motor) at gear 13:1 (rad/s): 8.05e-3 rad/s."""

VELOCITY_SOURCES = ("drive", "filter")
TRAJECTORIES = ("cosine", "identification")
REGRESSORS = ("state_filter", "velocity_difference")


@dataclass(frozen=True)
class SimConfig:
    """Every assumption of one simulated experiment (defaults: our reading of the paper).

    Attributes:
        scenario: ``"paper"`` or ``"realistic"``.
        duration_s: Length of a run (s); the paper: 6 s.
        dt_s: Tick (s); Table II: 1 ms.
        amplitude_rad, period_s, centre_rad: Sinusoidal passive ROM (rad, s, rad).
        ramp_s: 0 = cosine start at rest (default); > 0 = smoothstep ramp from the centre (s).
        trajectory: ``cosine`` (the paper's exercise, below) or ``identification``: the multi-sine
            of :class:`hil.core.excitation.IdentificationTrajectory` designed for information within
            the same range [centre - amplitude, centre + amplitude], ``ident_max_speed_rad_s``,
            ``ident_max_accel_rad_s2``, with ``ident_harmonics`` sines of ``period_s`` and an
            amplitude ramp of ``ident_ramp_s``.
        settle_s: Hold at the start angle before the exercise (s): PID, RTOB and state filter run,
            the estimators do not; primes the RTOB with a real history instead of a guess.
        noise_pct: Paper scenario: half-width of the multiplicative uniform noise (%).
        encoder_step_rad: Realistic scenario: angle quantum (rad); default
            :data:`EPOS4_ENCODER_STEP_RAD`, the simulated drive's.
        current_noise_std_a: Realistic scenario: current measurement noise (A, 1 sigma).
        current_quantum_a: Realistic scenario: current measurement resolution (A).
        delay_samples: Transport delay of the current command (ticks): the command computed at
            tick k acts on the plant from tick k + delay (the CAN round trip: RPDO applied at the
            next SYNC). The measured current is the applied one (the drive measures it). None =
            the scenario's default: 0 for ``paper``, 1 for ``realistic``.
        velocity_source: Realistic scenario: the velocity of the controller's D term and the RTOB,
            ``drive`` (the drive's velocity actual value: the plant's velocity quantised to
            ``velocity_quantum_rad_s``, no lag, as the simulated drive and the service's default
            ``service.velocity_source: drive``) or ``filter`` (the state filter's dtheta, which
            lags and so biases J_H through the viscous-friction term).
        velocity_quantum_rad_s: Quantum of the drive's velocity (rad/s).
        regressor: Realistic scenario: the acceleration regressor, ``velocity_difference``
            (default, as the service's: the backward difference of the RTOB's velocity, the same
            signal and so the same lag as the RTOB's implicit acceleration) or ``state_filter``
            (the state filter's ddtheta, which lags it).
        state_filter_kind: Realistic scenario: :func:`hil.core.statefilter.make_state_filter` kind.
        state_filter_params: Its parameters.
        g_rec_rad_s: RTOB cut-off (Table II: 200).
        kp, ki, kd: PID gains (Table II).
        current_limit_a: Drive current clamp (A).
        init: Initial weights: ``"anthropometric"`` (random forearm from Winter's tables, the
            paper's "random value corresponding to anthropometric data"), ``"truth"`` or ``"zero"``.
        methods: Estimator names to run (all on the same samples).
        estimator_params: Per-method keyword parameters for :func:`hil.core.estimators.make_estimator`.
        robot: The robot (actual = nominal: the paper neglects Delta J, Delta k_t).
        patient: The true forearm (the paper's pair by default).
    """

    scenario: str = "paper"
    duration_s: float = 6.0
    dt_s: float = 0.001
    amplitude_rad: float = 0.5
    period_s: float = 2.0
    centre_rad: float = 0.0
    ramp_s: float = 0.0
    trajectory: str = "cosine"
    ident_max_speed_rad_s: float = 2.5
    ident_max_accel_rad_s2: float = 10.0
    ident_harmonics: int = 4
    ident_ramp_s: float = 0.0
    settle_s: float = 0.5
    noise_pct: float = 5.0
    encoder_step_rad: float = EPOS4_ENCODER_STEP_RAD
    current_noise_std_a: float = 0.02
    current_quantum_a: float = 0.001
    delay_samples: int | None = None
    velocity_source: str = "drive"
    velocity_quantum_rad_s: float = EPOS4_VELOCITY_QUANTUM_RAD_S
    regressor: str = "velocity_difference"
    state_filter_kind: str = "pseudo_diff"
    state_filter_params: Mapping[str, Any] = field(default_factory=dict)
    g_rec_rad_s: float = 200.0
    kp: float = 11200.0
    ki: float = 0.0
    kd: float = 630.0
    current_limit_a: float = 10.0
    init: str = "anthropometric"
    methods: tuple[str, ...] = DEFAULT_METHODS
    estimator_params: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    robot: RobotParams = PAPER_ROBOT
    patient: PatientParams = PAPER_PATIENT

    def __post_init__(self) -> None:
        v.one_of("scenario", self.scenario, SCENARIOS)
        v.in_range("duration_s", self.duration_s, 0.0, 3600.0, lo_open=True, unit="s")
        v.in_range("dt_s", self.dt_s, 0.0, 0.1, lo_open=True, unit="s")
        v.in_range("ramp_s", self.ramp_s, 0.0, 0.5 * self.duration_s, unit="s")
        v.in_range("settle_s", self.settle_s, 0.0, 60.0, unit="s")
        v.in_range("noise_pct", self.noise_pct, 0.0, 100.0, unit="%")
        v.in_range("encoder_step_rad", self.encoder_step_rad, 0.0, 0.1, unit="rad")
        v.non_negative("current_noise_std_a", self.current_noise_std_a, unit="A")
        v.non_negative("current_quantum_a", self.current_quantum_a, unit="A")
        if self.delay_samples is None:
            object.__setattr__(self, "delay_samples", 1 if self.scenario == "realistic" else 0)
        v.integer("delay_samples", self.delay_samples, 0, 10)
        v.one_of("velocity_source", self.velocity_source, VELOCITY_SOURCES)
        v.one_of("trajectory", self.trajectory, TRAJECTORIES)
        v.one_of("regressor", self.regressor, REGRESSORS)
        v.non_negative("velocity_quantum_rad_s", self.velocity_quantum_rad_s, unit="rad/s")
        v.positive("g_rec_rad_s", self.g_rec_rad_s, unit="rad/s")
        v.positive("current_limit_a", self.current_limit_a, unit="A")
        v.one_of("init", self.init, INIT_MODES)
        if not self.methods:
            raise ConfigError("no estimator chosen", key="methods")
        # Build once to validate trajectory, gains, filter and estimators with their own errors.
        _make_trajectory(self)
        Pid(self.kp, self.ki, self.kd, self.dt_s)
        make_state_filter(self.state_filter_kind, self.dt_s, **dict(self.state_filter_params))
        for name in self.methods:
            _make_estimator(self, name)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (all assumptions)."""
        d = asdict(self)
        d["methods"] = list(self.methods)
        d["state_filter_params"] = dict(self.state_filter_params)
        d["estimator_params"] = {k: dict(p) for k, p in self.estimator_params.items()}
        d["peak_ref_acceleration_rad_s2"] = peak_reference_acceleration(self)
        return d


@dataclass
class RunResult:
    """Recorded signals of one run (numpy arrays of length n = duration/dt, sample k at t = (k+1) dt).

    Attributes:
        seed: RNG seed of the run.
        t_s: Time (s) of each estimator update.
        theta_rad, dtheta_rad_s, ddtheta_rad_s2: True state (ddtheta: mean over the last step).
        theta_ref_rad: Reference angle.
        current_a: Commanded (= applied) current; current_meas_a: what the RTOB saw.
        theta_meas_rad: Angle the estimation saw; ddtheta_used: acceleration regressor used.
        y_nm: RTOB output y_k; reaction_true_nm: analytic J_H ddtheta + g_h cos(theta).
        estimates: method -> (j_h array, g_h array).
        errors_nm: method -> a-priori error array.
        used: method -> bool array, the sample changed the estimator's state (its mask).
        y_oracle_nm: The target an oracle sees: J_H ddtheta + g_h cos(theta) on the TRUE state
            plus the same current-measurement error as y_k (k_t (I_m - I)), i.e. y without the
            sensor noise in the states and without the RTOB's filter and friction model.
        oracle_noise_var_nm2: Variance of that current error (Nm^2), per sample.
        initial: (J_H0, g_h0) used by every method.
        diverged: method -> bool; rejected: method -> count.
    """

    seed: int
    t_s: np.ndarray
    theta_rad: np.ndarray
    dtheta_rad_s: np.ndarray
    ddtheta_rad_s2: np.ndarray
    theta_ref_rad: np.ndarray
    current_a: np.ndarray
    current_meas_a: np.ndarray
    theta_meas_rad: np.ndarray
    ddtheta_used: np.ndarray
    y_nm: np.ndarray
    reaction_true_nm: np.ndarray
    estimates: dict[str, tuple[np.ndarray, np.ndarray]]
    errors_nm: dict[str, np.ndarray]
    initial: tuple[float, float]
    diverged: dict[str, bool]
    rejected: dict[str, int]
    ddtheta_ref_rad_s2: np.ndarray = field(default_factory=lambda: np.empty(0))
    used: dict[str, np.ndarray] = field(default_factory=dict)
    y_oracle_nm: np.ndarray = field(default_factory=lambda: np.empty(0))
    oracle_noise_var_nm2: float = 0.0


def _make_trajectory(cfg: SimConfig) -> tuple[Any, float]:
    """The reference and its time offset (quarter period for the cosine start)."""
    if cfg.trajectory == "identification":
        from hil.core.excitation import IdentificationTrajectory

        reps = max(1, int(math.ceil(cfg.duration_s / cfg.period_s)) + 1)
        return IdentificationTrajectory(
            rom_min_rad=cfg.centre_rad - cfg.amplitude_rad,
            rom_max_rad=cfg.centre_rad + cfg.amplitude_rad,
            max_speed_rad_s=cfg.ident_max_speed_rad_s,
            max_accel_rad_s2=cfg.ident_max_accel_rad_s2,
            period_s=cfg.period_s,
            harmonics=cfg.ident_harmonics,
            repetitions=reps,
            ramp_s=cfg.ident_ramp_s,
        ), 0.0
    offset = 0.25 * cfg.period_s if cfg.ramp_s == 0.0 else 0.0
    reps = max(1, int(math.ceil((cfg.duration_s + offset) / cfg.period_s)) + 1)
    traj = PassiveRomTrajectory(cfg.amplitude_rad, cfg.period_s, cfg.centre_rad, cfg.ramp_s, reps)
    return traj, offset


def peak_reference_acceleration(cfg: SimConfig) -> float:
    """max |ddtheta_ref| over the run (rad/s^2), sampled at dt."""
    traj, offset = _make_trajectory(cfg)
    peak = 0.0
    n = int(round(cfg.duration_s / cfg.dt_s))
    for k in range(n):
        traj.evaluate(k * cfg.dt_s + offset)
        peak = max(peak, abs(traj.ddtheta_ref_rad_s2))
    return peak


def _make_estimator(cfg: SimConfig, name: str) -> Estimator:
    params = dict(cfg.estimator_params.get(name, {}))
    if name == "adaline":
        params.setdefault("t_max_s", cfg.duration_s)
    return make_estimator(name, dt_s=cfg.dt_s, g_rec_rad_s=cfg.g_rec_rad_s, **params)


def initial_weights(cfg: SimConfig, seed: int) -> tuple[float, float]:
    """W(0) = [J_H0, m_H g r_H0] for a run, identical for every method and scenario.

    ``anthropometric``: one random adult forearm + hand from Winter's tables,
    ``hil.core.anthropometry.generate_patients(1, seed)[0]`` (its own PCG64 stream seeded by the run
    seed, independent of the noise stream), i.e. the paper's "random value corresponding to
    anthropometric data".
    """
    if cfg.init == "truth":
        return cfg.patient.j_h_kgm2, cfg.patient.g_h_nm
    if cfg.init == "zero":
        return 0.0, 0.0
    from hil.core.anthropometry import generate_patients

    p = generate_patients(1, seed)[0].to_patient()
    return p.j_h_kgm2, p.g_h_nm


def simulate_run(cfg: SimConfig, seed: int) -> RunResult:
    """Simulate one run of ``cfg`` with RNG ``seed`` (deterministic).

    Raises:
        ConfigError: Invalid configuration (from the components).
        NonFiniteError: A non-finite command (should not happen: it is a bug if it does).
    """
    rng = random.Random(seed)
    dt = cfg.dt_s
    n = int(round(cfg.duration_s / dt))
    robot = cfg.robot
    traj, offset = _make_trajectory(cfg)
    traj.evaluate(offset)
    theta0 = traj.theta_ref_rad
    plant = ElbowPlant(robot, cfg.patient, theta0_rad=theta0, dtheta0_rad_s=traj.dtheta_ref_rad_s)
    pid = Pid(cfg.kp, cfg.ki, cfg.kd, dt)
    rtob = Rtob(robot, cfg.g_rec_rad_s, dt)
    filt = make_state_filter(cfg.state_filter_kind, dt, **dict(cfg.state_filter_params))
    realistic = cfg.scenario == "realistic"
    q = cfg.encoder_step_rad
    vq = cfg.velocity_quantum_rad_s
    vel_drive = cfg.velocity_source == "drive"
    vdiff = cfg.regressor == "velocity_difference"
    w_used = plant.dtheta_rad_s
    qi = cfg.current_quantum_a
    sig_i = cfg.current_noise_std_a
    p_noise = cfg.noise_pct / 100.0
    j0, g0 = initial_weights(cfg, seed)
    ests = [_make_estimator(cfg, name) for name in cfg.methods]
    for e in ests:
        e.reset(j0, g0)
    if realistic:
        filt.reset(round(theta0 / q) * q if q > 0 else theta0)
    j_n = robot.j_kgm2
    k_tn = robot.k_t_nm_per_a
    g_r = robot.g_r_nm
    i_lim = cfg.current_limit_a
    g_h = cfg.patient.g_h_nm
    j_h = cfg.patient.j_h_kgm2

    cols = {
        k: np.empty(n) for k in ("t", "th", "w", "a", "ref", "i", "im", "thm", "au", "y", "yt", "yo", "ddr")
    }
    est_j = [np.empty(n) for _ in ests]
    est_g = [np.empty(n) for _ in ests]
    est_e = [np.empty(n) for _ in ests]
    est_u = [np.zeros(n, dtype=bool) for _ in ests]
    delay = int(cfg.delay_samples or 0)
    pending = [0.0] * (delay + 1)  # commands in flight (ring), the oldest acts now
    pend_i = 0
    uni = rng.uniform
    gauss = rng.gauss
    th_fb = plant.theta_rad
    w_fb = plant.dtheta_rad_s
    n_pre = int(round(cfg.settle_s / dt))
    if n_pre > 0:
        plant.dtheta_rad_s = 0.0
    for k in range(-n_pre, n):
        traj.evaluate(k * dt + offset if k >= 0 else offset)
        if k < 0:  # hold at the start angle
            traj.dtheta_ref_rad_s = 0.0
            traj.ddtheta_ref_rad_s2 = 0.0
        a_ref = pid.update(traj.theta_ref_rad, traj.dtheta_ref_rad_s, th_fb, w_fb, traj.ddtheta_ref_rad_s2)
        cur = current_reference_a(a_ref, j_n, k_tn, g_r * math.cos(th_fb))
        if cur > i_lim:
            cur = i_lim
        elif cur < -i_lim:
            cur = -i_lim
        if delay:
            if k == -n_pre:  # in flight before the start: the first command
                pending = [cur] * (delay + 1)
            pending[pend_i] = cur
            pend_i = (pend_i + 1) % (delay + 1)
            cur = pending[pend_i]  # the command sent `delay` ticks ago
        plant.step_current(cur, dt)
        th = plant.theta_rad
        if realistic:
            th_m = round(th / q) * q if q > 0.0 else th
            i_m = cur + gauss(0.0, sig_i) if sig_i > 0.0 else cur
            if qi > 0.0:
                i_m = round(i_m / qi) * qi
            filt.update(th_m)
            th_fb = filt.theta_rad
            if vel_drive:
                w_fb = round(plant.dtheta_rad_s / vq) * vq if vq > 0.0 else plant.dtheta_rad_s
            else:
                w_fb = filt.dtheta_rad_s
            a_used = (w_fb - w_used) / dt if vdiff else filt.ddtheta_rad_s2
            w_used = w_fb
        else:
            th_m = th * (1.0 + p_noise * uni(-1.0, 1.0))
            i_m = cur * (1.0 + p_noise * uni(-1.0, 1.0))
            th_fb = th
            w_fb = plant.dtheta_rad_s
            w_used = w_fb
            a_used = plant.ddtheta_rad_s2
        y = rtob.update(i_m, th_m, w_used)
        if k < 0:
            continue
        c = math.cos(th_m)
        ddr = traj.ddtheta_ref_rad_s2
        for idx, e in enumerate(ests):
            nu = e.n_updates
            e.update(a_used, c, y, w_used, ddr)
            est_j[idx][k] = e.j_h_kgm2
            est_g[idx][k] = e.g_h_nm
            est_e[idx][k] = e.error_nm
            est_u[idx][k] = e.n_updates != nu
        cols["t"][k] = (k + 1) * dt
        cols["th"][k] = th
        cols["w"][k] = plant.dtheta_rad_s
        cols["a"][k] = plant.ddtheta_rad_s2
        cols["ref"][k] = traj.theta_ref_rad
        cols["i"][k] = cur
        cols["im"][k] = i_m
        cols["thm"][k] = th_m
        cols["au"][k] = a_used
        cols["y"][k] = y
        cols["yt"][k] = j_h * plant.ddtheta_rad_s2 + g_h * math.cos(th)
        cols["yo"][k] = cols["yt"][k] + k_tn * (i_m - cur)
        cols["ddr"][k] = ddr
    return RunResult(
        seed=seed,
        t_s=cols["t"],
        theta_rad=cols["th"],
        dtheta_rad_s=cols["w"],
        ddtheta_rad_s2=cols["a"],
        theta_ref_rad=cols["ref"],
        current_a=cols["i"],
        current_meas_a=cols["im"],
        theta_meas_rad=cols["thm"],
        ddtheta_used=cols["au"],
        y_nm=cols["y"],
        reaction_true_nm=cols["yt"],
        estimates={name: (est_j[i], est_g[i]) for i, name in enumerate(cfg.methods)},
        errors_nm={name: est_e[i] for i, name in enumerate(cfg.methods)},
        initial=(j0, g0),
        diverged={name: e.diverged for name, e in zip(cfg.methods, ests, strict=True)},
        rejected={name: e.n_rejected for name, e in zip(cfg.methods, ests, strict=True)},
        ddtheta_ref_rad_s2=cols["ddr"],
        used={name: est_u[i] for i, name in enumerate(cfg.methods)},
        y_oracle_nm=cols["yo"],
        oracle_noise_var_nm2=float(np.var(cols["yo"] - cols["yt"])) if n else 0.0,
    )


def batch_least_squares(x1: np.ndarray, x2: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Offline least-squares fit of y = w1 x1 + w2 x2 over a whole run (the precision floor)."""
    a = np.column_stack([x1, x2])
    w, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(w[0]), float(w[1])


def oracle_estimates(
    r: RunResult,
    mask: np.ndarray | None = None,
    *,
    sigma_j0_kgm2: float = 0.05,
    sigma_g0_nm: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The information limit: Bayesian least squares on the simulator's TRUE states.

    At every sample k, the minimum-variance estimate from the samples 0..k that ``mask`` lets
    through (the same samples an estimator used), with the regressors x = [ddtheta, cos theta]
    of the true state, the target :attr:`RunResult.y_oracle_nm` (the true reaction torque plus
    the run's own current-measurement error), its true noise variance, and the same Gaussian
    prior as ``kalman_pc``/``kalman_iv`` (mean W(0) of the run, std ``sigma_j0_kgm2``,
    ``sigma_g0_nm``). No estimator that sees the same current noise and the same prior can be
    more precise, except by luck of a seed: it is the floor for a trajectory and a current noise.

    Args:
        r: A run of :func:`simulate_run`.
        mask: Samples used (bool, len n); None = all.
        sigma_j0_kgm2, sigma_g0_nm: Prior standard deviations.

    Returns:
        (J_H, m_H g r_H) trajectories (arrays of len n).
    """
    x1 = np.asarray(r.ddtheta_rad_s2, dtype=float)
    x2 = np.cos(np.asarray(r.theta_rad, dtype=float))
    y = np.asarray(r.y_oracle_nm, dtype=float)
    m = np.ones(x1.shape, dtype=float) if mask is None else np.asarray(mask, dtype=float)
    var = max(r.oracle_noise_var_nm2, 1e-12)
    j0, g0 = r.initial
    a11 = np.cumsum(m * x1 * x1) / var + 1.0 / sigma_j0_kgm2**2
    a12 = np.cumsum(m * x1 * x2) / var
    a22 = np.cumsum(m * x2 * x2) / var + 1.0 / sigma_g0_nm**2
    b1 = np.cumsum(m * x1 * y) / var + j0 / sigma_j0_kgm2**2
    b2 = np.cumsum(m * x2 * y) / var + g0 / sigma_g0_nm**2
    det = a11 * a22 - a12 * a12
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det


def lowpass_array(x: np.ndarray, g_rad_s: float, dt_s: float) -> np.ndarray:
    """The RTOB's backward-Euler low-pass applied to a whole array (primed at x[0])."""
    from hil.core.rtob import lowpass_coefficient

    c = lowpass_coefficient(g_rad_s, dt_s)
    out = np.empty_like(np.asarray(x, dtype=float))
    z = float(x[0])
    for i, u in enumerate(x):
        z += c * (u - z)
        out[i] = z
    return out


__all__ = [
    "SCENARIOS",
    "INIT_MODES",
    "DEFAULT_METHODS",
    "SimConfig",
    "RunResult",
    "simulate_run",
    "initial_weights",
    "peak_reference_acceleration",
    "batch_least_squares",
    "oracle_estimates",
    "lowpass_array",
    "EPOS4_ENCODER_STEP_RAD",
    "EPOS4_VELOCITY_QUANTUM_RAD_S",
    "VELOCITY_SOURCES",
]
