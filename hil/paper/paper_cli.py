"""``hil paper``: reproduce the paper's simulation study (Table III, Figs 7-10).

Example::

    hil paper --runs 10 --out out/paper                       # the paper's scenario
    hil paper --runs 10 --out out/realistic --scenario realistic

Writes ``OUT/table3.json`` (issue 2 schema), ``OUT/details.json`` and PNG figures, prints the
comparison with the paper's Table III. Defaults of every open choice are in
:class:`hil.paper.simulate.SimConfig` (and docs/research/paper.md); each has a flag here.
"""

from __future__ import annotations

import argparse
import dataclasses

from hil.core.estimators import ESTIMATORS
from hil.core.params import PAPER_PATIENT, PatientParams
from hil.core.statefilter import KINDS
from hil.errors import ConfigError
from hil.paper.reproduction import DEFAULT_T_AFTER_S, run_reproduction
from hil.paper.simulate import (
    DEFAULT_METHODS,
    INIT_MODES,
    REGRESSORS,
    SCENARIOS,
    TRAJECTORIES,
    VELOCITY_SOURCES,
    SimConfig,
)

_D = SimConfig.__dataclass_fields__


def _default(name: str):
    f = _D[name]
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``hil paper`` options to ``parser``."""
    p = parser
    p.add_argument("--runs", type=int, default=10, help="number of seeded runs (default 10)")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default="paper",
        help="paper: +-5%% noise; realistic: encoder, current noise, state filter",
    )
    p.add_argument("--seed", type=int, default=0, help="first seed; run i uses seed+i (default 0)")
    p.add_argument(
        "--duration-s", type=float, default=_default("duration_s"), help="run length (s), default %(default)s"
    )
    p.add_argument("--dt-s", type=float, default=_default("dt_s"), help="tick (s), default %(default)s")
    p.add_argument(
        "--amplitude-rad",
        type=float,
        default=_default("amplitude_rad"),
        help="ROM amplitude (rad), default %(default)s",
    )
    p.add_argument(
        "--period-s", type=float, default=_default("period_s"), help="ROM period (s), default %(default)s"
    )
    p.add_argument(
        "--centre-rad",
        type=float,
        default=_default("centre_rad"),
        help="ROM centre (rad, 0 = horizontal), default %(default)s",
    )
    p.add_argument(
        "--ramp-s",
        type=float,
        default=_default("ramp_s"),
        help="0: cosine start at rest; >0: smoothstep ramp (s), default %(default)s",
    )
    p.add_argument(
        "--settle-s",
        type=float,
        default=_default("settle_s"),
        help="hold before the exercise (s), default %(default)s",
    )
    p.add_argument(
        "--noise-pct",
        type=float,
        default=_default("noise_pct"),
        help="paper scenario: +-%% multiplicative uniform noise, default %(default)s",
    )
    p.add_argument(
        "--encoder-step-rad",
        type=float,
        default=_default("encoder_step_rad"),
        help="realistic: angle quantum (rad), default %(default).3g",
    )
    p.add_argument(
        "--current-noise-a",
        type=float,
        default=_default("current_noise_std_a"),
        help="realistic: current noise 1 sigma (A), default %(default)s",
    )
    p.add_argument(
        "--current-quantum-a",
        type=float,
        default=_default("current_quantum_a"),
        help="realistic: current resolution (A), default %(default)s",
    )
    p.add_argument(
        "--delay-samples",
        type=int,
        default=None,
        help="transport delay of the current command (ticks); default: paper 0, realistic 1",
    )
    p.add_argument(
        "--velocity-source",
        choices=VELOCITY_SOURCES,
        default=_default("velocity_source"),
        help="realistic: D-term/RTOB velocity, drive (quantised, no lag) or filter, default %(default)s",
    )
    p.add_argument(
        "--velocity-quantum",
        type=float,
        default=_default("velocity_quantum_rad_s"),
        help="realistic: drive velocity quantum (rad/s), default %(default).3g (1 motor rpm at gear 13)",
    )
    p.add_argument(
        "--trajectory",
        choices=TRAJECTORIES,
        default=_default("trajectory"),
        help="cosine (the paper's) or identification (multi-sine for information within the same ROM), default %(default)s",
    )
    p.add_argument(
        "--regressor",
        choices=REGRESSORS,
        default=_default("regressor"),
        help="realistic: acceleration regressor, default %(default)s",
    )
    p.add_argument(
        "--patient",
        default="paper",
        help="the simulated forearm: paper (Table III) or a config/patients/*.yaml file, default %(default)s",
    )
    p.add_argument(
        "--state-filter",
        choices=KINDS,
        default=_default("state_filter_kind"),
        help="realistic: state filter kind, default %(default)s",
    )
    p.add_argument(
        "--g-rec",
        type=float,
        default=_default("g_rec_rad_s"),
        help="RTOB cut-off (rad/s), default %(default)s",
    )
    p.add_argument("--kp", type=float, default=_default("kp"), help="PID P, default %(default)s")
    p.add_argument("--ki", type=float, default=_default("ki"), help="PID I, default %(default)s")
    p.add_argument("--kd", type=float, default=_default("kd"), help="PID D, default %(default)s")
    p.add_argument(
        "--lam", type=float, default=0.9998, help="RLS forgetting factor (rls, rls_pc), default %(default)s"
    )
    p.add_argument(
        "--delta", type=float, default=1e5, help="RLS P(0) = delta I (rls, rls_pc), default %(default)g"
    )
    p.add_argument("--alpha-i", type=float, default=0.03, help="ADALINE initial rate, default %(default)s")
    p.add_argument("--alpha-f", type=float, default=1e-5, help="ADALINE final rate, default %(default)g")
    p.add_argument(
        "--init", choices=INIT_MODES, default=_default("init"), help="initial weights, default %(default)s"
    )
    p.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"comma list from {sorted(ESTIMATORS)}, default %(default)s",
    )
    p.add_argument(
        "--t-after",
        default=",".join(f"{t:g}" for t in DEFAULT_T_AFTER_S),
        help="instants of 'max error after t' (s), default %(default)s",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """Build the :class:`SimConfig` from parsed options.

    Raises:
        ConfigError: A value out of range (names the option).
    """
    methods = tuple(m.strip() for m in str(args.methods).split(",") if m.strip())
    unknown = [m for m in methods if m not in ESTIMATORS]
    if unknown:
        raise ConfigError(
            f"unknown method(s) {unknown}", key="--methods", allowed=", ".join(sorted(ESTIMATORS))
        )
    est_params = {
        "rls": {"lam": args.lam, "delta": args.delta},
        "rls_pc": {"lam": args.lam, "delta": args.delta},
        "adaline": {"alpha_i": args.alpha_i, "alpha_f": args.alpha_f},
    }
    return SimConfig(
        patient=load_patient(args.patient),
        delay_samples=args.delay_samples,
        velocity_source=args.velocity_source,
        velocity_quantum_rad_s=args.velocity_quantum,
        trajectory=args.trajectory,
        regressor=args.regressor,
        scenario=args.scenario,
        duration_s=args.duration_s,
        dt_s=args.dt_s,
        amplitude_rad=args.amplitude_rad,
        period_s=args.period_s,
        centre_rad=args.centre_rad,
        ramp_s=args.ramp_s,
        settle_s=args.settle_s,
        noise_pct=args.noise_pct,
        encoder_step_rad=args.encoder_step_rad,
        current_noise_std_a=args.current_noise_a,
        current_quantum_a=args.current_quantum_a,
        state_filter_kind=args.state_filter,
        g_rec_rad_s=args.g_rec,
        kp=args.kp,
        ki=args.ki,
        kd=args.kd,
        init=args.init,
        methods=methods,
        estimator_params={k: v for k, v in est_params.items() if k in methods},
    )


def load_patient(spec: str) -> PatientParams:
    """``paper`` or a patient file (``sim: patient: {j_h_kgm2, g_h_nm, label}``, config/patients/).

    Raises:
        ConfigError: The file is missing, not YAML, or has no valid ``sim.patient`` mapping.
    """
    if spec == "paper":
        return PAPER_PATIENT
    import yaml

    try:
        with open(spec, encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except OSError as err:
        raise ConfigError(
            f"cannot read the patient file: {err.strerror}", key="--patient", source=spec
        ) from None
    except yaml.YAMLError as err:
        raise ConfigError(f"not YAML: {err}", key="--patient", source=spec) from None
    pat = (
        (doc or {}).get("sim", {}).get("patient")
        if isinstance(doc, dict) and isinstance(doc.get("sim", {}), dict)
        else None
    )
    if not isinstance(pat, dict):
        raise ConfigError(
            "no sim.patient mapping",
            key="--patient",
            source=spec,
            allowed="paper or a config/patients/*.yaml",
        )
    return PatientParams.from_mapping(pat, key="sim.patient", source=spec)


def run(args: argparse.Namespace) -> int:
    """Run the reproduction; returns 0 (errors raise HilError subclasses, reported by hil.cli)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    try:
        t_after = tuple(float(x) for x in str(args.t_after).split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"not a list of numbers: {args.t_after!r}", key="--t-after") from None
    cfg = config_from_args(args)
    console = Console()
    with Progress(
        TextColumn(f"[bold]hil paper[/] {cfg.scenario}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as prog:
        task = prog.add_task("runs", total=args.runs)
        rep = run_reproduction(
            cfg, args.runs, args.seed, t_after_s=t_after, progress=lambda d, n: prog.update(task, completed=d)
        )
    paths = rep.write(args.out, figures=not args.no_figures)
    if console.width >= 150:  # the 10-column table is unreadable when rich has to fold it
        table = Table(
            title=f"Table III: ours ({cfg.scenario}, n = {args.runs}) beside the paper's", show_lines=False
        )
        for h in rep.MARKDOWN_HEADER:
            table.add_column(h)
        for row in rep.markdown_rows():
            table.add_row(*row)
        console.print(table)
    console.print(
        f"Table III, ours ({cfg.scenario}, n = {args.runs}) beside the paper's (Markdown):\n"
        + rep.markdown(),
        markup=False,
        highlight=False,
        soft_wrap=True,
    )
    t3 = rep.table3()["methods"]
    best, rls = t3["best"]["t_2pct_s_mean"], t3.get("rls", {}).get("t_2pct_s_mean")
    fmt = lambda x: "never" if x is None else f"{x:.3f} s"  # noqa: E731
    console.print(
        f"best = {rep.best_name}: t_2pct_s_mean {fmt(best)} vs rls {fmt(rls)}; simulated in {rep.wall_s:.2f} s",
        markup=False,
        soft_wrap=True,
    )
    for p in paths:
        console.print(f"wrote {p}", markup=False, highlight=False, soft_wrap=True)
    return 0


__all__ = ["add_arguments", "run", "config_from_args", "load_patient"]
