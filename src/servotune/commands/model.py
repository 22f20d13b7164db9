"""``servotune model convert | info``: continuous <-> discrete, and a model's key figures.

``identify`` writes discrete models (ARX, RLS, OE, ARMAX) or continuous ones (tfest);
``robust`` needs continuous ones and the HIL runner discrete ones: ``model convert`` joins
the stages. The arithmetic is :mod:`servotune.models.convert` (python-control, scipy).
"""

from __future__ import annotations

import argparse

from servotune._checks import check_output_path, check_positive_float, read_json_file

#: keys of a plant file that describe the model itself (the rest is provenance)
_MODEL_KEYS = {"type", "num", "den", "A", "B", "C", "D", "dt"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="convert a model between continuous and discrete, or "
                                     "show its poles, zeros, gain and margins")
    ms = p.add_subparsers(dest="model_command", metavar="{convert,info}",
                          parser_class=type(p))
    pc = ms.add_parser("convert", help="continuous <-> discrete (zoh, tustin, matched)",
                       description="Convert a model JSON file between continuous (\"dt\": 0) "
                                   "and discrete time.")
    pc.add_argument("model", metavar="IN.json", help="plant JSON file (tf or ss)")
    pc.add_argument("--to", required=True, choices=["continuous", "discrete"])
    pc.add_argument("--method", default="zoh", choices=["zoh", "tustin", "matched"],
                    help="zoh (default: exact for a sampled plant behind a DAC), tustin, "
                         "matched (pole-zero matching, SISO)")
    pc.add_argument("--dt", type=float, help="sampling period (s), for --to discrete")
    pc.add_argument("--out", required=True, metavar="OUT.json", help="model JSON to write")
    pc.set_defaults(func=run_convert)
    pi = ms.add_parser("info", help="order, poles, zeros, DC gain, stability, margins")
    pi.add_argument("model", metavar="IN.json", help="plant JSON file (tf or ss)")
    pi.set_defaults(func=run_info)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _delay_samples(delay: float, dt: float) -> int:
    k = delay / dt
    if abs(k - round(k)) > 1e-6 * max(1.0, k):
        raise ValueError(f"--dt: the model's input delay {delay:g} s is not a whole number of "
                         f"samples of {dt:g} s; choose a dt that divides it")
    return int(round(k))


def run_convert(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    import control as ct

    # loaded on use: the CLI starts without it
    from servotune.models.convert import c2d, d2c, is_discrete
    from servotune.models.io import plant_from_dict, save_plant

    check_output_path("--out", args.out)
    d = read_json_file(args.model, "model")
    sys = plant_from_dict(d)
    extra = {k: v for k, v in d.items() if k not in _MODEL_KEYS} if isinstance(d, dict) else {}
    if args.to == "discrete":
        if args.dt is None:
            raise ValueError("--dt: required with --to discrete (sampling period in s)")
        dt = check_positive_float("--dt", args.dt)
        if is_discrete(sys):
            raise ValueError(f"{args.model}: already discrete (dt = {sys.dt:g})")
        out = c2d(sys, dt, args.method)
        delay = float(extra.pop("delay", 0.0) or 0.0)
        if delay > 0:
            k = _delay_samples(delay, dt)
            out = out * ct.tf([1.0], [1.0] + [0.0] * k, dt) if k else out
            extra["delay_samples"] = k
    else:
        if args.dt is not None:
            raise ValueError("--dt: only for --to discrete (a discrete model carries its own "
                             "dt)")
        if not is_discrete(sys):
            raise ValueError(f"{args.model}: already continuous (dt = 0)")
        out = d2c(sys, args.method)
    extra["converted"] = {"from_dt": 0.0 if not is_discrete(sys) else float(sys.dt),
                          "method": args.method}
    path = save_plant(out, args.out, **extra)
    print(f"{args.model} -> {args.to} ({args.method}"
          f"{f', dt = {args.dt:g} s' if args.to == 'discrete' else ''})")
    print(f"wrote {path}")
    return 0


def run_info(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.models.convert import model_info
    from servotune.models.io import plant_from_dict

    d = read_json_file(args.model, "model")
    info = model_info(plant_from_dict(d))
    print(info.summary())
    if isinstance(d, dict) and d.get("delay"):
        print(f"input delay: {float(d['delay']):g} s")
    return 0
