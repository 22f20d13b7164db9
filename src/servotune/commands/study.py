"""``servotune study robustness``: a controller over many perturbed plants, on Dask."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="robustness studies over perturbed plants (Dask)")
    ssub = p.add_subparsers(dest="study_command", metavar="{robustness}", parser_class=type(p))
    pr = ssub.add_parser("robustness", help="run a controller on N perturbed plants: "
                                            "percentiles, worst cases, spec fraction")
    pr.add_argument("--controller", required=True, help="controller JSON file")
    pr.add_argument("--plant", required=True,
                    help="'virtual' (nonlinear rig), a plant JSON file, or 'ehs'")
    pr.add_argument("--samples", type=int, required=True, help="number of perturbed plants")
    pr.add_argument("--perturb", default=None,
                    help="parameters and ranges, e.g. 'supply_pressure=±15%%,"
                         "load_mass=0.5:2.0' (default: the documented plausible ranges)")
    pr.add_argument("--profile", default="step", choices=["step", "ramp", "speed",
                                                          "multi-speed"],
                    help="reference profile (virtual rig and plant JSON; default step)")
    pr.add_argument("--duration", type=float, default=None,
                    help="seconds per run (default 2; EHS 0.2)")
    pr.add_argument("--sampling", default="lhs", choices=["lhs", "random"],
                    help="Latin hypercube (default) or plain random")
    pr.add_argument("--spec", default=None,
                    help="specification, e.g. 'overshoot<=10,settling<=0.2'")
    pr.add_argument("--scheduler", default="local",
                    help="local (default: in process for small studies, else a local "
                         "Dask cluster), synchronous, processes, or tcp://HOST:PORT")
    pr.add_argument("--workers", type=int, default=None,
                    help="worker processes of a local cluster (default: one per core)")
    pr.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    pr.add_argument("--out", required=True, help="study directory")
    pr.add_argument("--resume", action="store_true",
                    help="compute only the samples missing from --out")
    pr.add_argument("--no-figures", action="store_true", help="skip the figures")
    pr.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress bar on stderr (default: when stderr is a terminal)")
    pr.add_argument("--quiet", action="store_true", help="no summary on stdout")
    pr.set_defaults(func=run_robustness)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_robustness(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.studies.robustness import StudyInterrupted, parse_spec, prepare
    from servotune.studies.robustness.engine import check_scheduler, require_dask
    from servotune.studies.robustness.study import _pa, run_study

    if args.samples is not None and args.samples < 1:
        raise ValueError(f"--samples: expected an integer >= 1, got {args.samples}")
    if args.seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: expected >= 1, got {args.workers}")
    scheduler = check_scheduler(args.scheduler)
    if scheduler in ("processes",) or scheduler.startswith("tcp://"):
        require_dask()
    _pa()
    setup, plan, config = prepare(args.controller, args.plant, perturb=args.perturb,
                                  samples=args.samples, seed=args.seed,
                                  sampling=args.sampling, profile=args.profile,
                                  duration=args.duration)
    conditions = parse_spec(args.spec, setup.kind)
    if conditions:
        config["spec"] = args.spec

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    try:
        res = run_study(setup, plan, args.out, config=config, scheduler=scheduler,
                        workers=args.workers, resume=args.resume, conditions=conditions,
                        progress=args.progress, make_figures=not args.no_figures, log=log)
    except StudyInterrupted as e:
        print(f"servotune: interrupted: {e.done} of {e.total} samples are in {e.out_dir}; "
              "the same command with --resume finishes the rest", file=sys.stderr)
        return 130
    if not args.quiet:
        print(res.summary())
        print(f"wrote {res.out_dir / 'samples.parquet'}, {res.out_dir / 'summary.json'}"
              + (f", {len(res.figures)} figures" if res.figures else ""))
    return 0
