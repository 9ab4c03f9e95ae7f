"""Linear stability analysis of the discrete position loop (PID + state filter + delay + plant).

The loop analysed is the one the service runs, linearised about rest at theta = 0 (gravity is
compensated by the feed-forward; its residual stiffness (g_r + g_h) sin(theta0) is zero at
horizontal and small elsewhere, and Coulomb friction is left out: it only adds dissipation)::

    plant      J ddtheta = u - B dtheta                      (ZOH at dt, exact discretisation)
    delay      u_applied[k] = u_cmd[k - delay_samples]       (RPDO applied at the next SYNC)
    sensor     z[k] = theta(k dt)                            (sampled at SYNC)
    filter     (theta_hat, dtheta_hat, ddtheta_hat)[k] = F(z[..k])   (its LTI model)
    PID        u_cmd[k] = J_model (kp e + I + kd (0 - dtheta_hat)),  e = 0 - theta_fb,
               I[k] = I[k-1] + ki dt e[k]                    (as :class:`hil.core.controller.Pid`)

``theta_fb`` is the measured angle (``position_source="measured"``, DESIGN's "real loop") or the
filter's angle estimate (``"filter"``). ``filter_kind`` is a :mod:`hil.core.statefilter` kind, or
``"true"`` for the idealised loop that feeds back the plant's exact velocity (what a simulation
that bypasses the sensor does).

The closed loop is one matrix; its eigenvalues are the discrete poles z_i. Each pole maps to
``s_i = ln(z_i) / dt``; frequency ``|Im s| / 2 pi`` (Hz) and damping ``zeta = -Re s / |s|``. The
*dominant* mode is the least-damped one (smallest zeta; among equal zeta the slowest), which is the
lightly damped resonance a user sees ring; ``slowest`` is the pole of largest |z|.

Findings at Table II gains (kp = 11200, kd = 630, J_model = J_n = 0.1, B = 0.3925, dt = 1 ms,
measured angle fed back; ``python -m hil.core.stability`` prints the full table):

- docs/design.md's "lightly damped mode near 45 Hz, zeta ~ 0.05" reproduces for a pseudo-derivative
  velocity with g = 200 rad/s, one-sample delay, paper plant J = 0.1325: 47.7 Hz, zeta = 0.052. On
  the bare robot (J = 0.1) the same loop is unstable (54 Hz, zeta = -0.013).
- The pseudo-derivative at g = 500 (default) gives 67.6 Hz, zeta = 0.12 (paper plant, delay 1);
  g = 1000: 83 Hz, zeta = 0.18. Higher g is better damped but passes more quantization noise.
- A constant-acceleration Kalman velocity (10-100 Hz design bandwidth) is unstable in every
  combination with one-sample delay; it needs kd below ~100 (25 Hz design) to be stable.
- The idealised loop with the exact velocity and no delay (what a simulation that bypasses the
  sensor runs) has no oscillatory mode at all (real poles).
"""

from __future__ import annotations

import cmath
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.core import validate as v
from hil.core.statefilter import KINDS, LinearFilterModel, make_state_filter

POSITION_SOURCES = ("measured", "filter")


@dataclass(frozen=True)
class Mode:
    """One closed-loop pole.

    Attributes:
        z: Discrete pole.
        freq_hz: Damped frequency |Im ln(z)| / (2 pi dt) (Hz); Nyquist for a negative real pole.
        zeta: Damping ratio -Re(s)/|s| (negative: growing); 1 for a pole at z = 0 (deadbeat).
        decay_rate_s: -Re(s) = -ln|z| / dt (1/s); negative when unstable.
    """

    z: complex
    freq_hz: float
    zeta: float
    decay_rate_s: float


@dataclass(frozen=True)
class LoopModes:
    """Result of :func:`closed_loop_modes`.

    Attributes:
        poles: All discrete closed-loop poles.
        modes: One :class:`Mode` per pole (conjugate pairs counted once, upper half), sorted by
            zeta ascending.
        spectral_radius: max |z|.
        stable: spectral_radius < 1.
        dominant: The least-damped mode.
        dominant_freq_hz: dominant.freq_hz.
        dominant_zeta: dominant.zeta.
        slowest: The pole with the largest |z|.
        matrix: The closed-loop state matrix (for simulation and tests).
        state_names: Names of the state vector entries.
    """

    poles: tuple[complex, ...]
    modes: tuple[Mode, ...]
    spectral_radius: float
    stable: bool
    dominant: Mode
    dominant_freq_hz: float
    dominant_zeta: float
    slowest: Mode
    matrix: np.ndarray
    state_names: tuple[str, ...]

    def summary(self) -> dict[str, Any]:
        """JSON-friendly summary."""
        return {
            "stable": self.stable,
            "spectral_radius": self.spectral_radius,
            "dominant_freq_hz": self.dominant_freq_hz,
            "dominant_zeta": self.dominant_zeta,
            "slowest_decay_rate_s": self.slowest.decay_rate_s,
            "slowest_freq_hz": self.slowest.freq_hz,
        }


def mode_of(z: complex, dt_s: float) -> Mode:
    """Frequency, damping and decay rate of discrete pole ``z`` at sample period ``dt_s``."""
    if abs(z) < 1e-300:
        return Mode(z=complex(z), freq_hz=0.0, zeta=1.0, decay_rate_s=math.inf)
    s = cmath.log(z) / dt_s
    wn = abs(s)
    zeta = -s.real / wn if wn > 0.0 else 1.0
    return Mode(z=complex(z), freq_hz=abs(s.imag) / (2.0 * math.pi), zeta=zeta, decay_rate_s=-s.real)


def zoh_double_integrator(j_kgm2: float, b_nms_per_rad: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of J ddtheta = u - B dtheta: (Ad (2,2), Bd (2,1)) for x = [theta, dtheta]."""
    from scipy.linalg import expm

    ac = np.array([[0.0, 1.0], [0.0, -b_nms_per_rad / j_kgm2]])
    bc = np.array([[0.0], [1.0 / j_kgm2]])
    m = np.zeros((3, 3))
    m[:2, :2] = ac
    m[:2, 2:] = bc
    e = expm(m * dt_s)
    return e[:2, :2], e[:2, 2:]


def filter_model(
    filter_kind: str, filter_params: Mapping[str, Any] | None, dt_s: float
) -> LinearFilterModel | None:
    """LTI model of a state filter kind (None for ``"true"``); cached per (kind, params, dt).

    Raises:
        ConfigError: Invalid kind or parameters.
    """
    if filter_kind == "true":
        return None
    items = tuple(sorted((filter_params or {}).items()))
    try:
        hash(items)
    except TypeError:
        return make_state_filter(filter_kind, dt_s, **dict(filter_params or {})).linear_model()
    return _cached_filter_model(filter_kind, items, float(dt_s))


@functools.lru_cache(maxsize=64)
def _cached_filter_model(kind: str, items: tuple[tuple[str, Any], ...], dt_s: float) -> LinearFilterModel:
    return make_state_filter(kind, dt_s, **dict(items)).linear_model()


def closed_loop_matrix(
    filter_kind: str,
    filter_params: Mapping[str, Any] | None,
    kp: float,
    ki: float,
    kd: float,
    j_kgm2: float,
    b: float,
    dt_s: float,
    delay_samples: int = 1,
    *,
    j_model_kgm2: float | None = None,
    position_source: str = "measured",
) -> tuple[np.ndarray, tuple[str, ...]]:
    """The closed-loop state matrix A_cl (state[k+1] = A_cl state[k]) and its state names.

    State: [theta, dtheta, filter states..., integral (if ki > 0), u[k-1], ..., u[k-d]].
    Arguments as in :func:`closed_loop_modes`.

    Raises:
        ConfigError: Invalid arguments.
    """
    v.one_of("stability.filter_kind", filter_kind, ("true",) + KINDS)
    v.one_of("stability.position_source", position_source, POSITION_SOURCES)
    kp = v.in_range("stability.kp", kp, 0.0, None)
    ki = v.in_range("stability.ki", ki, 0.0, None)
    kd = v.in_range("stability.kd", kd, 0.0, None)
    j = v.positive("stability.j_kgm2", j_kgm2, "kg m^2")
    b = v.non_negative("stability.b", b, "Nm s/rad")
    dt = v.in_range("stability.dt_s", dt_s, 0.0, 1.0, lo_open=True, unit="s")
    d = v.integer("stability.delay_samples", delay_samples, 0, 100)
    jm = j if j_model_kgm2 is None else v.positive("stability.j_model_kgm2", j_model_kgm2, "kg m^2")
    if filter_kind == "true" and position_source == "filter":
        position_source = "measured"

    ad, bd = zoh_double_integrator(j, b, dt)
    fm = filter_model(filter_kind, filter_params, dt)
    nf = 0 if fm is None else fm.a.shape[0]
    ni = 1 if ki > 0.0 else 0
    n = 2 + nf + ni + d
    i_f = 2
    i_i = 2 + nf
    i_u = 2 + nf + ni
    names = (
        ["theta", "dtheta"]
        + [f"filter{i}" for i in range(nf)]
        + (["integral"] if ni else [])
        + [f"u[k-{i + 1}]" for i in range(d)]
    )

    # Feedback signals as rows over the state (they depend on theta[k] directly via D of the filter).
    def sel(i: int) -> np.ndarray:
        r = np.zeros(n)
        r[i] = 1.0
        return r

    theta_row = sel(0)
    if fm is None:
        theta_fb = theta_row
        omega_fb = sel(1)
    else:

        def out_row(k: int) -> np.ndarray:
            r = np.zeros(n)
            r[i_f : i_f + nf] = fm.c[k]
            r[0] += fm.d[k, 0]
            return r

        omega_fb = out_row(1)
        theta_fb = theta_row if position_source == "measured" else out_row(0)
    # e = -theta_fb ; I[k] = I[k-1] + ki dt e ; u = jm (kp e + I[k] - kd omega_fb)
    e_row = -theta_fb
    i_row = (sel(i_i) if ni else np.zeros(n)) + ki * dt * e_row
    u_row = jm * (kp * e_row + i_row - kd * omega_fb)

    a = np.zeros((n, n))
    # plant
    applied = u_row if d == 0 else sel(i_u + d - 1)
    a[0:2, :] = np.outer(ad[:, 0], theta_row) + np.outer(ad[:, 1], sel(1)) + np.outer(bd[:, 0], applied)
    # filter: w+ = Af w + bf z, z = theta[k]
    if fm is not None:
        a[i_f : i_f + nf, i_f : i_f + nf] = fm.a
        a[i_f : i_f + nf, 0] += fm.b[:, 0]
    if ni:
        a[i_i, :] = i_row
    if d > 0:
        a[i_u, :] = u_row
        for k in range(1, d):
            a[i_u + k, i_u + k - 1] = 1.0
    return a, tuple(names)


def closed_loop_modes(
    filter_kind: str,
    filter_params: Mapping[str, Any] | None,
    kp: float,
    ki: float,
    kd: float,
    j_kgm2: float,
    b: float,
    dt_s: float,
    delay_samples: int = 1,
    *,
    j_model_kgm2: float | None = None,
    position_source: str = "measured",
) -> LoopModes:
    """Poles, dominant mode and stability of the discrete closed position loop.

    Args:
        filter_kind: ``"true"`` or a :mod:`hil.core.statefilter` kind (its D-term velocity source).
        filter_params: Parameters for :func:`hil.core.statefilter.make_state_filter` (or None).
        kp, ki, kd: PID gains (1/s^2, 1/s^3, 1/s) of :class:`hil.core.controller.Pid`.
        j_kgm2: Plant inertia (kg m^2), J_n + J_H of the actual plant.
        b: Viscous friction (Nm s/rad).
        dt_s: Tick period (s).
        delay_samples: Transport delay of the command in ticks (1 = applied at the next SYNC).
        j_model_kgm2: Inertia the controller multiplies a_ref by (default: ``j_kgm2``).
        position_source: ``"measured"`` or ``"filter"`` angle in the P term.

    Returns:
        :class:`LoopModes`.

    Raises:
        ConfigError: Invalid arguments.
    """
    a, names = closed_loop_matrix(
        filter_kind,
        filter_params,
        kp,
        ki,
        kd,
        j_kgm2,
        b,
        dt_s,
        delay_samples,
        j_model_kgm2=j_model_kgm2,
        position_source=position_source,
    )
    poles = np.linalg.eigvals(a)
    modes_all = [mode_of(complex(z), dt_s) for z in poles if z.imag >= -1e-12]
    modes = tuple(sorted(modes_all, key=lambda m: (m.zeta, -abs(m.z))))
    rho = float(np.max(np.abs(poles)))
    slowest = max(modes_all, key=lambda m: abs(m.z))
    dom = modes[0]
    return LoopModes(
        poles=tuple(complex(z) for z in poles),
        modes=modes,
        spectral_radius=rho,
        stable=rho < 1.0,
        dominant=dom,
        dominant_freq_hz=dom.freq_hz,
        dominant_zeta=dom.zeta,
        slowest=slowest,
        matrix=a,
        state_names=names,
    )


def max_stable_kd(
    filter_kind: str,
    filter_params: Mapping[str, Any] | None,
    kp: float,
    j_kgm2: float,
    b: float,
    dt_s: float,
    delay_samples: int = 1,
    *,
    kd_hi: float = 5000.0,
    **kwargs: Any,
) -> tuple[float, float] | None:
    """The interval [kd_min, kd_max] of D gains (ki = 0) for which the loop is stable, by scan and
    bisection, or None if no kd in [0, kd_hi] stabilises it. Assumes the stable set is one interval
    (true for every case in :func:`stability_table`); the scan step is kd_hi/400.
    """
    grid = np.linspace(0.0, kd_hi, 401)
    ok = [
        closed_loop_modes(
            filter_kind, filter_params, kp, 0.0, float(k), j_kgm2, b, dt_s, delay_samples, **kwargs
        ).stable
        for k in grid
    ]
    if not any(ok):
        return None
    idx = [i for i, s in enumerate(ok) if s]
    lo_i, hi_i = idx[0], idx[-1]

    def edge(a: float, b_: float, stable_at_a: bool) -> float:
        for _ in range(30):
            m = 0.5 * (a + b_)
            s = closed_loop_modes(
                filter_kind, filter_params, kp, 0.0, m, j_kgm2, b, dt_s, delay_samples, **kwargs
            ).stable
            if s == stable_at_a:
                a = m
            else:
                b_ = m
        return 0.5 * (a + b_)

    kd_min = 0.0 if lo_i == 0 else edge(float(grid[lo_i]), float(grid[lo_i - 1]), True)
    kd_max = kd_hi if hi_i == len(grid) - 1 else edge(float(grid[hi_i]), float(grid[hi_i + 1]), True)
    return kd_min, kd_max


def simulate_closed_loop(
    filter_kind: str,
    filter_params: Mapping[str, Any] | None,
    kp: float,
    ki: float,
    kd: float,
    j_kgm2: float,
    b: float,
    dt_s: float,
    delay_samples: int = 1,
    *,
    n_steps: int = 2000,
    theta0_rad: float = 0.01,
    j_model_kgm2: float | None = None,
    position_source: str = "measured",
    k_t_nm_per_a: float = 1.4,
    substeps: int = 4,
) -> np.ndarray:
    """Time-domain run of the same loop with the real per-tick objects (no linear algebra).

    Uses :class:`hil.core.plant.ElbowPlant` (RK4, gravity and Coulomb friction set to zero so the loop
    is the linear one analysed), the :mod:`hil.core.statefilter` object, :class:`hil.core.controller.Pid`,
    :func:`hil.core.controller.current_reference_a` and a ``delay_samples``-deep command queue. The plant
    starts at rest at ``theta0_rad``, the filter at rest at 0 (so every mode is excited), the
    reference is 0. A ``"true"`` filter feeds back the plant's exact angle and velocity.

    Returns:
        theta (rad) at each tick, shape (n_steps,).

    Raises:
        ConfigError: Invalid arguments.
        NonFiniteError: The run blew up past float range (an unstable loop run too long).
    """
    from hil.core.controller import Pid, current_reference_a
    from hil.core.params import PatientParams, RobotParams
    from hil.core.plant import ElbowPlant

    v.one_of("stability.filter_kind", filter_kind, ("true",) + KINDS)
    v.one_of("stability.position_source", position_source, POSITION_SOURCES)
    d = v.integer("stability.delay_samples", delay_samples, 0, 100)
    n = v.integer("stability.n_steps", n_steps, 1, 10_000_000)
    jm = j_kgm2 if j_model_kgm2 is None else j_model_kgm2
    robot = RobotParams(j_kgm2=j_kgm2, k_t_nm_per_a=k_t_nm_per_a, b_nms_per_rad=b, f_s_nm=0.0, g_r_nm=0.0)
    plant = ElbowPlant(
        robot, PatientParams(j_h_kgm2=0.0, g_h_nm=0.0, label="none"), theta0_rad=theta0_rad, substeps=substeps
    )
    filt = (
        None if filter_kind == "true" else make_state_filter(filter_kind, dt_s, **dict(filter_params or {}))
    )
    if filt is not None:
        filt.reset(0.0)
    pid = Pid(kp, ki, kd, dt_s, integral_limit=1e6)
    queue = [0.0] * d  # ring of commanded currents, oldest at index head
    head = 0
    out = np.empty(n)
    for k in range(n):
        z = plant.theta_rad
        out[k] = z
        if filt is None:
            th_fb, om_fb = z, plant.dtheta_rad_s
        else:
            filt.update(z)
            th_fb = z if position_source == "measured" else filt.theta_rad
            om_fb = filt.dtheta_rad_s
        a_ref = pid.update(0.0, 0.0, th_fb, om_fb)
        i_cmd = current_reference_a(a_ref, jm, k_t_nm_per_a, 0.0)
        if d:
            i_apply = queue[head]
            queue[head] = i_cmd
            head = (head + 1) % d
        else:
            i_apply = i_cmd
        plant.step_current(i_apply, dt_s)
    return out


TABLE_SOURCES: tuple[tuple[str, str, dict[str, Any] | None], ...] = (
    ("true velocity (ideal)", "true", None),
    ("pseudo_diff g=200", "pseudo_diff", {"g_vel_rad_s": 200.0}),
    ("pseudo_diff g=500 (default)", "pseudo_diff", {"g_vel_rad_s": 500.0}),
    ("pseudo_diff g=1000", "pseudo_diff", {"g_vel_rad_s": 1000.0}),
    ("pseudo_diff g=2000", "pseudo_diff", {"g_vel_rad_s": 2000.0}),
    ("kalman_ca 10 Hz", "kalman_ca_ss", {"bandwidth_hz": 10.0}),
    ("kalman_ca 25 Hz (default)", "kalman_ca_ss", {"bandwidth_hz": 25.0}),
    ("kalman_ca 50 Hz", "kalman_ca_ss", {"bandwidth_hz": 50.0}),
    ("kalman_ca 100 Hz", "kalman_ca_ss", {"bandwidth_hz": 100.0}),
    ("kalman_ca 200 Hz", "kalman_ca_ss", {"bandwidth_hz": 200.0}),
)
"""Velocity sources of :func:`stability_table` (label, filter kind, params)."""

TABLE_PLANTS: tuple[tuple[str, float], ...] = (
    ("no patient J=0.1", 0.1),
    ("paper patient J=0.1325", 0.1 + 0.0325),
    ("Winter 70kg/1.70m J=0.1649", 0.1 + 0.06488),
)
"""Plant inertias of :func:`stability_table` (label, J_n + J_H in kg m^2)."""


def stability_table(
    kp: float = 11200.0,
    ki: float = 0.0,
    kd: float = 630.0,
    *,
    j_model_kgm2: float = 0.1,
    b: float = 0.3925,
    dt_s: float = 0.001,
    delays: tuple[int, ...] = (0, 1),
    position_source: str = "measured",
) -> list[dict[str, Any]]:
    """Closed-loop modes for every velocity source x plant x delay (Table II gains by default).

    The controller multiplies a_ref by ``j_model_kgm2`` (J_n, as Fig. 6); the plant inertia is
    J_n + J_H. Returns one dict per combination.
    """
    rows = []
    for label, kind, params in TABLE_SOURCES:
        for plabel, j in TABLE_PLANTS:
            for d in delays:
                m = closed_loop_modes(
                    kind,
                    params,
                    kp,
                    ki,
                    kd,
                    j,
                    b,
                    dt_s,
                    d,
                    j_model_kgm2=j_model_kgm2,
                    position_source=position_source,
                )
                rows.append(
                    {
                        "source": label,
                        "kind": kind,
                        "params": params,
                        "plant": plabel,
                        "j_kgm2": j,
                        "delay_samples": d,
                        **m.summary(),
                    }
                )
    return rows


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.core.stability [--json] [--kp ..] [--kd ..] [--position-source ..]``: print the table."""
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m hil.core.stability", description=main.__doc__)
    ap.add_argument("--kp", type=float, default=11200.0)
    ap.add_argument("--ki", type=float, default=0.0)
    ap.add_argument("--kd", type=float, default=630.0)
    ap.add_argument("--dt-s", type=float, default=0.001)
    ap.add_argument("--position-source", choices=POSITION_SOURCES, default="measured")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    rows = stability_table(args.kp, args.ki, args.kd, dt_s=args.dt_s, position_source=args.position_source)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"Closed-loop least-damped mode: kp={args.kp:g} ki={args.ki:g} kd={args.kd:g}, "
        f"J_model=0.1, B=0.3925, dt={args.dt_s:g} s, theta fed back: {args.position_source}"
    )
    t.add_column("velocity source")
    for plabel, _ in TABLE_PLANTS:
        for d in (0, 1):
            t.add_column(f"{plabel}\ndelay {d}", justify="right")
    by = {(r["source"], r["plant"], r["delay_samples"]): r for r in rows}
    for label, _, _ in TABLE_SOURCES:
        cells = []
        for plabel, _ in TABLE_PLANTS:
            for d in (0, 1):
                r = by[(label, plabel, d)]
                txt = f"{r['dominant_freq_hz']:.1f} Hz z={r['dominant_zeta']:.3f}"
                cells.append(txt if r["stable"] else f"[red]UNSTABLE {txt}[/red]")
        t.add_row(label, *cells)
    Console().print(t)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = [
    "Mode",
    "LoopModes",
    "POSITION_SOURCES",
    "mode_of",
    "zoh_double_integrator",
    "filter_model",
    "closed_loop_matrix",
    "closed_loop_modes",
    "max_stable_kd",
    "simulate_closed_loop",
    "stability_table",
    "TABLE_SOURCES",
    "TABLE_PLANTS",
]
