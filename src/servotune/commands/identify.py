"""``servotune identify``: a plant model from a CSV record (the pneumatic thesis, sections
5.3-5.5).

Discrete models (ARX, RLS, PSO output-error, ARMAX), continuous transfer functions
(``--method tfest``, SRIVC; also from an FRF file) and frequency responses
(``--method frf``, written as ``frf.csv``).
"""

from __future__ import annotations

import argparse

from servotune._checks import check_output_path, check_positive_float


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify", help="identify a plant model (ARX, RLS, PSO output-error, ARMAX, "
                         "continuous tfest) or a frequency response from data",
        description="Fit an ARX / RLS / PSO output-error / ARMAX model (num/den in "
                    "descending powers of z) or a continuous transfer function (tfest, "
                    "\"dt\": 0) to a CSV record and write model.json; or estimate the "
                    "frequency response (frf) and write frf.csv. tfest also accepts an FRF "
                    "file (columns f_hz, re, im or mag_db, phase_deg, coherence) as DATA.")
    p.add_argument("data", help="CSV file with a header row")
    p.add_argument("--u", default="u", help="input column, valve deviation in V (default: u)")
    p.add_argument("--y", default="y", help="output column, position in cm (default: y)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--t", dest="tcol", help="time column in s, uniform within 1 %% (one of --t "
                   "or --ts is required, except for an FRF file)")
    g.add_argument("--ts", type=float, help="sampling period in s when there is no time column")
    p.add_argument("--method", choices=["arx", "rls", "oe", "armax", "tfest", "frf"],
                   default="arx",
                   help="least-squares ARX, recursive least squares, output error by particle "
                        "swarm, ARMAX by prediction error, continuous transfer function by "
                        "SRIVC (tfest), or frequency-response estimate (frf) (default: arx)")
    p.add_argument("--na", type=int, default=4, help="denominator order (nf for oe) (default: 4)")
    p.add_argument("--nb", type=int, default=4, help="number of numerator coefficients "
                   "(default: 4)")
    p.add_argument("--nk", type=int, default=1, help="input delay in samples, 0 for a direct "
                   "term (default: 1)")
    p.add_argument("--nc", type=int, default=1, help="armax: number of noise-model "
                   "coefficients (default: 1)")
    p.add_argument("--np", dest="n_poles", type=int, default=2,
                   help="tfest: number of poles (default: 2)")
    p.add_argument("--nz", dest="n_zeros", type=int, default=0,
                   help="tfest: number of zeros, fewer than --np unless --proper (default: 0)")
    p.add_argument("--proper", action="store_true",
                   help="tfest: allow --nz equal to --np, a direct feedthrough (default: off)")
    p.add_argument("--delay", type=float, default=0.0,
                   help="tfest: known input delay in s, a whole number of samples (default: 0)")
    p.add_argument("--cutoff", type=float, default=None,
                   help="tfest: state-variable-filter cut-off in rad/s (default: from the data)")
    p.add_argument("--segments", type=int, default=8,
                   help="frf: Welch segments; more give less noise and coarser lines "
                        "(default: 8)")
    p.add_argument("--window", default="hann", help="frf: Welch window (default: hann)")
    p.add_argument("--band", default=None, metavar="LO,HI",
                   help="frf: keep lines in this band (Hz), e.g. the multisine's band on a "
                        "closed-loop record (default: all excited lines / up to Nyquist)")
    p.add_argument("--period", type=float, default=None,
                   help="frf: period in s of a periodic excitation (multisine): average whole "
                        "periods instead of Welch, with the noise variance per line (default: "
                        "Welch)")
    p.add_argument("--forgetting", type=float, default=1.0, help="RLS forgetting factor, 0 < "
                   "lambda <= 1 (default: 1.0, no forgetting)")
    p.add_argument("--detrend", choices=["none", "mean", "linear"], default="none",
                   help="remove mean or a line from u and y first (default: none)")
    p.add_argument("--validate-fraction", type=float, default=0.3,
                   help="last fraction of the record held out for validation (default 0.3; "
                        "0 validates on the estimation data)")
    p.add_argument("--validate-data", metavar="VAL.csv",
                   help="validate on this separate record instead (same columns; e.g. a step "
                        "or ramp test, as in the pneumatic thesis Figs. 5.4-5.7); the whole "
                        "DATA is "
                        "then used for estimation (default: hold out --validate-fraction)")
    p.add_argument("--seed", type=int, default=None, help="random seed of the swarm, oe only "
                   "(default: none, fresh entropy)")
    p.add_argument("--particles", type=int, default=500, help="swarm size, oe only (default: "
                   "500, as in the pneumatic thesis)")
    p.add_argument("--iterations", type=int, default=100,
                   help="swarm iterations, oe only (default: 100, as in the pneumatic thesis)")
    p.add_argument("--parametrization", choices=["auto", "ct", "sos", "poly"], default="auto",
                   help="oe swarm coordinates (default: auto)")
    p.add_argument("--order-scan", metavar="LO..HI",
                   help="scan na = nb over orders (e.g. 1..8; tfest: --np over the range with "
                        "every --nz < --np), rank, and use the best (default: no scan, use "
                        "--na/--nb or --np/--nz)")
    p.add_argument("--out", help="write the model JSON here; frf: the FRF CSV (default: not "
                   "written)")
    p.add_argument("--plot", metavar="FILE.png", help="write the validation figure; frf: the "
                   "Bode plot (default: no figure)")
    p.add_argument("--y-unit", default="cm",
                   help="unit of the output column on the --plot axes (default: cm, the rig's "
                        "position)")
    p.set_defaults(func=run)


def _estimator(method: str, na: int, nb: int, nk: int, args, dt: float):
    # loaded on use: the CLI starts without it
    from servotune.ident import ARMAX, ARX, RLS, OutputErrorPSO

    if method == "arx":
        return ARX(na, nb, nk, dt=dt)
    if method == "armax":
        return ARMAX(na, nb, args.nc, nk, dt=dt)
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
    if args.method == "tfest" and _is_frf_file(args.data):
        return _run_tfest_frf(args)
    if args.tcol is None and args.ts is None:
        raise ValueError("--t: give the time column (--t NAME) or the sampling period "
                         "(--ts S)")
    data = load_data(args.data, u=args.u, y=args.y, t=args.tcol, ts=args.ts)
    if args.detrend == "none" and abs(data.y.mean()) > 3 * data.y.std():
        print(f"note: y has mean {data.y.mean():.4g}, {abs(data.y.mean()) / data.y.std():.0f} "
              f"standard deviations from 0; the models have no offset term, so consider "
              f"--detrend mean")
    data = data.detrend(args.detrend)
    if args.method == "frf":
        return _run_frf(args, data)
    if args.method == "tfest":
        _check_tfest_orders(args)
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
    if args.method == "tfest":
        return _run_tfest(args, data, est, val, f)
    na, nb = args.na, args.nb
    if args.order_scan:
        scan = order_scan(est.u, est.y, args.order_scan, nk=args.nk, dt=data.ts,
                          method=args.method, u_val=val.u, y_val=val.y,
                          oe_options={"seed": args.seed, "n_particles": args.particles,
                                      "max_iter": args.iterations})
        print(scan.summary())
        na = nb = scan.best
    model = _estimator(args.method, na, nb, args.nk, args, data.ts).fit(est.u, est.y)
    if args.method in ("oe", "armax"):
        print(model.summary())
    report = validate(model, val.u, val.y, t=val.t)
    label = {"arx": "ARX", "rls": "RLS", "oe": "PSO output-error",
             "armax": "ARMAX"}[args.method]
    nc = f" nc={args.nc}" if args.method == "armax" else ""
    print(f"{label} na={na} nb={nb}{nc} nk={args.nk} on validation data:")
    print(report.summary())
    if args.out:
        extra = {"method": args.method, "na": na, "nb": nb, "nk": args.nk,
                 "fit_percent": report.fit_sim, "mse": report.mse_sim,
                 "fit_percent_prediction": report.fit_pred, "detrend": args.detrend,
                 "validate_fraction": 0.0 if args.validate_data else f}
        if args.method == "oe":
            extra["seed"] = args.seed
        if args.method == "armax":
            extra.update(nc=args.nc, c=[float(v) for v in model.c_],
                         noise_variance=model.noise_variance_)
        path = save_plant(model.model_, args.out, **extra)
        print(f"wrote {path}")
    _save_figure(args.plot, lambda: report.plot(y_unit=args.y_unit))
    return 0


def _save_figure(path, make) -> None:
    if not path:
        return
    # loaded on use: the CLI starts without it
    import matplotlib

    matplotlib.use("Agg")
    fig = make()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def _is_frf_file(path: str) -> bool:
    """True when the CSV's header (after '#' comment lines) has an ``f_hz`` column."""
    # loaded on use: the CLI starts without it
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        return False
    try:
        with p.open(encoding="utf-8-sig") as fh:
            for line in fh:
                if line.strip() and not line.startswith("#"):
                    return "f_hz" in [c.strip() for c in line.replace(";", ",").split(",")]
    except (OSError, UnicodeDecodeError):
        return False
    return False


def _check_tfest_orders(args) -> None:
    # loaded on use: the CLI starts without it
    from servotune._checks import check_positive_int

    n = check_positive_int("--np", args.n_poles)
    m = check_positive_int("--nz", args.n_zeros, minimum=0)
    if m > n or (m == n and not args.proper):
        raise ValueError(f"--nz: expected fewer zeros than --np ({n}) for a strictly proper "
                         f"model, got {m}" + ("" if m > n else "; add --proper to allow "
                                              "--nz = --np"))


def _tfest_extra(model, **more) -> dict:
    return {"method": "tfest", "np": model.n_poles, "nz": model.n_zeros,
            "delay": model.delay, "cutoff": model.cutoff_, "stable": model.stable_, **more}


def _run_tfest(args, data, est, val, f) -> int:
    # loaded on use: the CLI starts without it
    from servotune.ident import TFEst, tf_order_scan, validate

    n, m = args.n_poles, args.n_zeros
    if args.order_scan:
        scan = tf_order_scan(est.u, est.y, val.u, val.y, args.order_scan, dt=data.ts,
                             delay=args.delay, cutoff=args.cutoff)
        print(scan.summary())
        n, m = scan.best
    model = TFEst(n, m, delay=args.delay, proper=args.proper, cutoff=args.cutoff,
                  dt=data.ts).fit(est.u, est.y)
    print(model.summary())
    report = validate(model, val.u, val.y, t=val.t)
    print(f"tfest np={n} nz={m} on validation data:")
    print(report.summary())
    if args.out:
        # loaded on use: the CLI starts without it
        from servotune.models.io import save_plant

        path = save_plant(model.model_, args.out, **_tfest_extra(
            model, fit_percent=report.fit_sim, mse=report.mse_sim, detrend=args.detrend,
            validate_fraction=0.0 if args.validate_data else f))
        print(f"wrote {path}")
    _save_figure(args.plot, report.plot)
    return 0


def _run_tfest_frf(args) -> int:
    # loaded on use: the CLI starts without it
    from servotune.ident import TFEst, read_frf

    _check_tfest_orders(args)
    frf = read_frf(args.data)
    print(f"data: {args.data}: FRF, {frf.f.size} lines {frf.f[0]:g} .. {frf.f[-1]:g} Hz"
          + (f", records sampled at {frf.dt:g} s (zero-order hold modelled)" if frf.dt
             else ""))
    model = TFEst(args.n_poles, args.n_zeros, delay=args.delay, proper=args.proper,
                  cutoff=args.cutoff).fit_frf(frf)
    print(model.summary())
    # loaded on use: the CLI starts without it
    from servotune.models.convert import model_info

    print(model_info(model.model_).summary())
    if args.out:
        # loaded on use: the CLI starts without it
        from servotune.models.io import save_plant

        path = save_plant(model.model_, args.out, **_tfest_extra(model, data="frf",
                                                                 frf_cost=model.cost_))
        print(f"wrote {path}")
    _save_figure(args.plot, lambda: frf.plot(model=model.model_ if not frf.dt
                                                   else model.sampled_model_))
    return 0


def _run_frf(args, data) -> int:
    # loaded on use: the CLI starts without it
    from servotune.ident import frf_periodic, frf_welch

    band = None
    if args.band is not None:
        try:
            band = tuple(float(v) for v in args.band.split(","))
        except ValueError:
            band = ()
        if len(band) != 2 or not 0 <= band[0] < band[1]:
            raise ValueError(f"--band: expected LO,HI in Hz with 0 <= LO < HI, got "
                             f"{args.band!r}")

    if args.period is not None:
        period = check_positive_float("--period", args.period)
        n = int(round(period / data.ts))
        if abs(n * data.ts - period) > 1e-6 * period:
            raise ValueError(f"--period: {period:g} s is not a whole number of samples of "
                             f"{data.ts:g} s")
        frf = frf_periodic(data.u, data.y, data.ts, n, band=band)
    else:
        frf = frf_welch(data.u, data.y, data.ts, segments=args.segments, window=args.window,
                        f_max=None if band is None else band[1])
        if band is not None:
            from dataclasses import replace

            keep = frf.f >= band[0]
            if not keep.any():
                raise ValueError(f"--band: no FRF line in {band[0]:g} .. {band[1]:g} Hz")
            frf = replace(frf, f=frf.f[keep], h=frf.h[keep], coherence=frf.coherence[keep])
    print(f"data: {args.data}: {len(data)} samples, Ts = {data.ts:g} s")
    print(frf.summary())
    if args.out:
        print(f"wrote {frf.to_csv(args.out)}")
    _save_figure(args.plot, frf.plot)
    return 0
