"""``servotune tune pid | cascade | rules``: PSO tuning and the classic-rules table."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _ms(value: str):
    if value.strip().lower() in ("none", "off", "0"):
        return None
    try:
        return float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'off', got {value!r}") from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plant", required=True, help="plant JSON file (servotune identify output)")
    p.add_argument("--reference", default="step",
                   choices=["step", "ramp", "speed", "multi-speed"],
                   help="reference profile, unit amplitude in cm (default: step)")
    p.add_argument("--criterion", default="itae",
                   help="itae | ise | iae | itse, or a weighted sum like 'itae+1e-4*effort' "
                        "(default: itae)")
    p.add_argument("--t-end", type=float, default=2.0, help="horizon in s (default: 2)")
    p.add_argument("--umin", type=float, default=-5.0, help="lower valve limit in V (default: -5)")
    p.add_argument("--umax", type=float, default=5.0, help="upper valve limit in V (default: 5)")
    p.add_argument("--dt", type=float, default=None, help="controller period in s, needed for a "
                   "continuous plant (default: the "
                        "plant's dt)")
    p.add_argument("--load", default=None, metavar="VOLTS[@T0]",
                   help="load disturbance step at the plant input during tuning, in V at s, e.g. "
                        "0.5@1.0; T0 defaults to half the horizon (default: none)")


def _load_disturbance(args, dt: float):
    """``--load 0.5@1.0`` -> a step of 0.5 V from t = 1.0 s over the horizon (None if unset)."""
    if not args.load:
        return None
    # loaded on use: the CLI starts without it
    from servotune.signals import load_step, time_vector

    amp, _, t0 = args.load.partition("@")
    try:
        amp_v = float(amp)
        t0_v = float(t0) if t0 else 0.5 * args.t_end
    except ValueError:
        raise ValueError(f"--load: expected VOLTS[@T0], got {args.load!r}") from None
    if not (math.isfinite(amp_v) and math.isfinite(t0_v) and 0 <= t0_v < args.t_end):
        raise ValueError(f"--load: expected a finite VOLTS and 0 <= T0 < --t-end "
                         f"({args.t_end:g} s), got {args.load!r}")
    return load_step(time_vector(args.t_end, dt), amp_v, t0_v)


def _swarm_opts(p: argparse.ArgumentParser, particles: int, iterations: int) -> None:
    p.add_argument("--ms-max", type=_ms, default=1.6,
                   help="robustness constraint Ms <= value, 'off' disables (default: 1.6)")
    p.add_argument("--particles", type=int, default=particles,
                   help=f"swarm size (default: {particles}, as in the pneumatic thesis)")
    p.add_argument("--iterations", type=int, default=iterations,
                   help=f"maximum iterations (default: {iterations})")
    p.add_argument("--patience", type=int, default=200,
                   help="early stop after this many stalled iterations, 0 for off (default: 200)")
    p.add_argument("--seed", type=int, default=None,
                   help="random seed (default: none, fresh entropy)")
    p.add_argument("--out", required=True, help="controller JSON file to write")
    p.add_argument("--plot", default=None, help="write a response figure, PNG (default: no figure)")
    p.add_argument("--quiet", action="store_true", help="no summary on stdout")
    g = p.add_argument_group("robust tuning (servotune.studies.robustness)")
    g.add_argument("--robust", type=int, default=None, metavar="N",
                   help="cost each particle on N perturbed plants (fixed set per run)")
    g.add_argument("--perturb", default=None,
                   help="perturbations of the plant, e.g. 'gain=±20%%,poles=±20%%,"
                        "delay=0:2ms' (the default)")
    g.add_argument("--robust-cost", default="mean",
                   help="mean (default), worst, or cvar:A (mean of the worst 1-A share)")
    g.add_argument("--robust-seed", type=int, default=0,
                   help="seed of the plant set (default 0)")
    g.add_argument("--scheduler", default=None,
                   help="spread the plants over a Dask cluster: processes or tcp://HOST:PORT")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="tune PID / cascade controllers (PSO, classic rules)")
    tsub = p.add_subparsers(dest="tune_command", metavar="{pid,cascade,rules}",
                            parser_class=type(p))
    pp = tsub.add_parser("pid", help="PSO tuning of a single PID (the pneumatic thesis, 5.6.1)")
    _common(pp)
    pp.add_argument("--bounds", default=None,
                    help="search box: Kp in V/cm, Ki in V/(cm s), Kd in V s/cm "
                         "(default: kp=0:50,ki=0:200,kd=0:0.05)")
    pp.add_argument("--n", type=float, default=None,
                    help="derivative filter coefficient in rad/s (default: none, pure difference)")
    _swarm_opts(pp, 200, 5000)
    pp.set_defaults(func=run_pid)

    pc = tsub.add_parser("cascade", help="PSO tuning of a cascaded PID (the pneumatic thesis, "
                         "5.6.2)")
    _common(pc)
    pc.add_argument("--mode", default="sequential", choices=["sequential", "simultaneous", "both"],
                    help="sequential (inner loop first, as in the pneumatic thesis 5.6.2), "
                         "simultaneous (all six gains), or both: run both, report which wins, "
                         "write the winner (default: sequential)")
    pc.add_argument("--bounds-outer", default=None,
                    help="outer (position -> velocity reference) search box: Kp in 1/s, Ki in "
                         "1/s^2, Kd dimensionless (default: kp=0:100,ki=0:100,kd=0:0.5)")
    pc.add_argument("--bounds-inner", default=None,
                    help="inner (velocity -> valve) search box: Kp in V s/cm, Ki in V/cm, Kd in "
                         "V s^2/cm (default: kp=0:0.5,ki=0:20,kd=0:0.001)")
    pc.add_argument("--velocity", default="derivative", choices=["derivative", "measured"],
                    help="inner measurement: filtered derivative of position, or the "
                         "plant's second output (default: derivative)")
    pc.add_argument("--nv", type=float, default=None,
                    help="velocity filter coefficient in rad/s (default: none, pure difference)")
    pc.add_argument("--vmax", type=float, default=None, help="velocity reference limit in cm/s "
                    "(default: none, unlimited)")
    _swarm_opts(pc, 500, 6000)
    pc.set_defaults(func=run_cascade)

    pr = tsub.add_parser("rules", help="classic rules vs PSO: comparison table")
    _common(pr)
    pr.add_argument("--seed-gains", action="store_true",
                    help="add the pneumatic thesis' Table 5.4 (PSO) and Table 5.8 (ZN) gains as "
                         "rows")
    pr.add_argument("--no-pso", action="store_true", help="leave out the servotune PSO row")
    pr.add_argument("--ms-max", type=_ms, default=1.6, help="Ms constraint of the PSO row, "
                    "'off' disables (default: 1.6)")
    pr.add_argument("--seed", type=int, default=0, help="random seed of the PSO row (default: 0)")
    pr.add_argument("--json", default=None, help="write the table as JSON (default: not written)")
    pr.add_argument("--plot", default=None, help="write the step responses, PNG (default: no "
                    "figure)")
    pr.set_defaults(func=run_rules)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _load(args):
    # loaded on use: the CLI starts without it
    from servotune._checks import check_output_path
    from servotune.models.io import load_plant

    # a bad output path fails before the (long) tuning run, not after it
    for flag in ("out", "json", "plot"):
        if getattr(args, flag, None):
            check_output_path(f"--{flag}", getattr(args, flag), figure=flag == "plot")
    return load_plant(args.plant)


def _period(plant, args) -> float:
    if plant.isdtime(strict=True):
        return float(plant.dt)
    if args.dt is None:
        raise ValueError("--dt: a continuous plant needs the controller period")
    return args.dt


def _save_plot(fig, path: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def _finish(args, res, *, show: bool = True, extra: dict | None = None) -> int:
    # loaded on use: the CLI starts without it
    from servotune.controllers.base import save_controller

    save_controller(res.controller, args.out, **res.report(), **(extra or {}))
    if not args.quiet:
        if show:
            print(res.summary())
        if extra and "robust" in extra:
            r = extra["robust"]
            print(f"  robust: swarm cost = {r['cost']} over {r['samples']} perturbed plants "
                  f"({r['perturb']}); figures above are for the nominal plant")
        print(f"wrote {args.out}")
    if args.plot:
        # loaded on use: the CLI starts without it
        import matplotlib

        matplotlib.use("Agg")
        _save_plot(res.plot(), args.plot)
    return 0 if res.stable else 1


class _Robust:
    """The ``--robust`` plant set and the engine behind it, closed after the tuning."""

    def __init__(self, args, plant, dt: float) -> None:
        self.set = None
        self.engine = None
        if args.robust is None:
            for flag in ("perturb", "scheduler"):
                if getattr(args, flag) is not None:
                    raise ValueError(f"--{flag}: only with --robust N")
            return
        if args.robust < 1:
            raise ValueError(f"--robust: expected an integer >= 1, got {args.robust}")
        # loaded on use: the CLI starts without it
        from servotune.studies.robustness.tuning import parse_robust_cost, robust_set

        cost = parse_robust_cost(args.robust_cost)
        if args.scheduler is not None:
            # loaded on use: the CLI starts without it
            from servotune.studies.robustness.engine import open_engine

            self.engine = open_engine(args.scheduler)
        try:
            self.set = robust_set(plant, dt, args.robust, perturb=args.perturb, cost=cost,
                                  seed=args.robust_seed, engine=self.engine)
        except BaseException:
            self.close()
            raise

    def extra(self) -> dict:
        return {} if self.set is None else {"robust": self.set.describe()}

    def close(self) -> None:
        if self.engine is not None:
            self.engine.close()
            self.engine = None


def run_pid(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.tune.pid import tune_pid

    plant = _load(args)
    dt = _period(plant, args)
    dl = _load_disturbance(args, dt)
    rob = _Robust(args, plant, dt)
    try:
        res = tune_pid(plant, args.reference, criterion=args.criterion, t_end=args.t_end,
                       dt=args.dt, bounds=args.bounds, umin=args.umin, umax=args.umax,
                       ms_max=args.ms_max, n=args.n, n_particles=args.particles,
                       max_iter=args.iterations, patience=args.patience or None,
                       seed=args.seed, load_disturbance=dl, robust=rob.set)
    finally:
        rob.close()
    return _finish(args, res, extra=rob.extra())


def run_cascade(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.tune.pid import tune_cascade

    plant = _load(args)
    dt = _period(plant, args)
    dl = _load_disturbance(args, dt)
    modes = ["sequential", "simultaneous"] if args.mode == "both" else [args.mode]
    results = {}
    rob = _Robust(args, plant, dt)
    try:
        for mode in modes:
            results[mode] = tune_cascade(
                plant, args.reference, mode=mode, criterion=args.criterion, t_end=args.t_end,
                dt=args.dt, bounds_outer=args.bounds_outer, bounds_inner=args.bounds_inner,
                umin=args.umin, umax=args.umax, vmax=args.vmax, velocity=args.velocity,
                nv=args.nv, ms_max=args.ms_max, n_particles=args.particles,
                max_iter=args.iterations, patience=args.patience or None, seed=args.seed,
                load_disturbance=dl, robust=rob.set)
    finally:
        rob.close()
    if len(results) == 1:
        return _finish(args, results[modes[0]], extra=rob.extra())
    # the winner: stable and feasible first, then the lower criterion value
    def rank(mode):
        r = results[mode]
        return (not r.stable, not r.feasible, r.value)

    best = min(results, key=rank)
    if not args.quiet:
        for mode in modes:
            print(results[mode].summary())
        other = [m for m in modes if m != best][0]
        print(f"winner: {best} ({results[best].criterion} {results[best].value:.4g} vs "
              f"{results[other].value:.4g})")
    return _finish(args, results[best], show=False, extra=rob.extra())


def run_rules(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.tune.pid import tune_pid
    from servotune.tune.rules import SEED001_GAINS, compare_rules

    plant = _load(args)
    dl = _load_disturbance(args, _period(plant, args))
    tuned = None
    if not args.no_pso:
        tuned = tune_pid(plant, args.reference, criterion=args.criterion, t_end=args.t_end,
                         dt=args.dt, umin=args.umin, umax=args.umax, ms_max=args.ms_max,
                         seed=args.seed, load_disturbance=dl)
    table = compare_rules(plant, reference=args.reference, t_end=args.t_end,
                    criterion=args.criterion, umin=args.umin, umax=args.umax, dt=args.dt,
                    extra=SEED001_GAINS if args.seed_gains else None, tuned=tuned,
                    load_disturbance=dl)
    print(table.summary())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(table.to_dict(), indent=2) + "\n")
    if args.plot:
        # loaded on use: the CLI starts without it
        import matplotlib

        matplotlib.use("Agg")
        _save_plot(table.plot(), args.plot)
    return 0
