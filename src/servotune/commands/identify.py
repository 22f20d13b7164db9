"""``servotune identify``: a plant model from a CSV record (seed 001 sections 5.3-5.5)."""

from __future__ import annotations

import argparse

from servotune._checks import check_output_path, check_positive_float


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify", help="identify a discrete plant model (ARX, RLS, PSO output-error) from data",
        description="Fit an ARX / RLS / PSO output-error model to a CSV record and write "
                    "model.json (num/den in descending powers of z).")
    p.add_argument("data", help="CSV file with a header row")
    p.add_argument("--u", default="u", help="input column (default: u)")
    p.add_argument("--y", default="y", help="output column (default: y)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--t", dest="tcol", help="time column (s), uniform within 1 %%")
    g.add_argument("--ts", type=float, help="sampling period (s) when there is no time column")
    p.add_argument("--method", choices=["arx", "rls", "oe"], default="arx")
    p.add_argument("--na", type=int, default=4, help="denominator order (nf for oe)")
    p.add_argument("--nb", type=int, default=4, help="number of numerator coefficients")
    p.add_argument("--nk", type=int, default=1, help="input delay in samples (0: direct term)")
    p.add_argument("--forgetting", type=float, default=1.0, help="RLS forgetting factor")
    p.add_argument("--detrend", choices=["none", "mean", "linear"], default="none",
                   help="remove mean or a line from u and y first (default: none)")
    p.add_argument("--validate-fraction", type=float, default=0.3,
                   help="last fraction of the record held out for validation (default 0.3; "
                        "0 validates on the estimation data)")
    p.add_argument("--validate-data", metavar="VAL.csv",
                   help="validate on this separate record instead (same columns; e.g. a step "
                        "or ramp test, seed 001 Figs. 5.4-5.7); the whole DATA is then used "
                        "for estimation")
    p.add_argument("--seed", type=int, default=None, help="random seed of the swarm (oe)")
    p.add_argument("--particles", type=int, default=500, help="swarm size (oe; seed 001: 500)")
    p.add_argument("--iterations", type=int, default=100,
                   help="swarm iterations (oe; seed 001: 100)")
    p.add_argument("--parametrization", choices=["auto", "ct", "sos", "poly"], default="auto",
                   help="oe swarm coordinates (default auto)")
    p.add_argument("--order-scan", metavar="LO..HI",
                   help="scan na = nb over orders (e.g. 1..8), rank, and use the best")
    p.add_argument("--out", help="write the model JSON here")
    p.add_argument("--plot", metavar="FILE.png", help="write the validation figure")
    p.set_defaults(func=run)


def _estimator(method: str, na: int, nb: int, nk: int, args, dt: float):
    # loaded on use: the CLI starts without it
    from servotune.ident import ARX, RLS, OutputErrorPSO

    if method == "arx":
        return ARX(na, nb, nk, dt=dt)
    if method == "rls":
        return RLS(na, nb, nk, forgetting=args.forgetting, dt=dt)
    return OutputErrorPSO(na, nb, nk, dt=dt, seed=args.seed, n_particles=args.particles,
                          max_iter=args.iterations, parametrization=args.parametrization)


def run(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.ident import load_data, order_scan, validate
    from servotune.models.io import save_plant

    if args.ts is not None:
        check_positive_float("--ts", args.ts)
    if args.out:
        check_output_path("--out", args.out)
    if args.plot:
        check_output_path("--plot", args.plot, figure=True)
    data = load_data(args.data, u=args.u, y=args.y, t=args.tcol, ts=args.ts)
    if args.detrend == "none" and abs(data.y.mean()) > 3 * data.y.std():
        print(f"note: y has mean {data.y.mean():.4g}, {abs(data.y.mean()) / data.y.std():.0f} "
              f"standard deviations from 0; the models have no offset term, so consider "
              f"--detrend mean")
    data = data.detrend(args.detrend)
    f = args.validate_fraction
    if not 0 <= f < 1:
        raise ValueError(f"--validate-fraction: expected a number in [0, 1), got {f}")
    if args.validate_data:
        est = data
        val = load_data(args.validate_data, u=args.u, y=args.y, t=args.tcol, ts=args.ts)
        val = val.detrend(args.detrend)
        if abs(val.ts - data.ts) > 0.01 * data.ts:
            raise ValueError(f"--validate-data: sampling period {val.ts:g} s differs from "
                             f"the estimation data's {data.ts:g} s")
        where = f"{args.validate_data}"
    else:
        est, val = data.split(f) if f > 0 else (data, data)
        where = "same data" if f == 0 else f"last {100 * f:g} %"
    print(f"data: {args.data}: {len(data)} samples, Ts = {data.ts:g} s; estimation "
          f"{len(est)}, validation {len(val)} ({where})")
    na, nb = args.na, args.nb
    if args.order_scan:
        scan = order_scan(est.u, est.y, args.order_scan, nk=args.nk, dt=data.ts,
                          method=args.method, u_val=val.u, y_val=val.y,
                          oe_options={"seed": args.seed, "n_particles": args.particles,
                                      "max_iter": args.iterations})
        print(scan.summary())
        na = nb = scan.best
    model = _estimator(args.method, na, nb, args.nk, args, data.ts).fit(est.u, est.y)
    if args.method == "oe":
        print(model.summary())
    report = validate(model, val.u, val.y, t=val.t)
    label = {"arx": "ARX", "rls": "RLS", "oe": "PSO output-error"}[args.method]
    print(f"{label} na={na} nb={nb} nk={args.nk} on validation data:")
    print(report.summary())
    if args.out:
        extra = {"method": args.method, "na": na, "nb": nb, "nk": args.nk,
                 "fit_percent": report.fit_sim, "mse": report.mse_sim,
                 "fit_percent_prediction": report.fit_pred, "detrend": args.detrend,
                 "validate_fraction": 0.0 if args.validate_data else f}
        if args.method == "oe":
            extra["seed"] = args.seed
        path = save_plant(model.model_, args.out, **extra)
        print(f"wrote {path}")
    if args.plot:
        # loaded on use: the CLI starts without it
        import matplotlib

        matplotlib.use("Agg")
        fig = report.plot()
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0
