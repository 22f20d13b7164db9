"""``servotune robust eps-max | ncfsyn | structured | margin | nugap``: H-infinity loop shaping.

Plants and weights are plant JSON files (``{"type": "ss" | "tf", ...}``, continuous);
``--plant ehs`` is the EHS stand-in of the EHS paper and ``--w1 ehs`` its weight, eq. (13).
Controllers are written as ``{"type": "lti", "domain": "continuous", ...}`` files, which the
HIL runner discretizes (Tustin) at ``dt``; all negative feedback, ``u = K (r - y)``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _plant(arg: str, flag: str = "--plant"):
    if arg == "ehs":
        # loaded on use: the CLI starts without it
        from servotune.models.hydraulic import ehs_plant

        return ehs_plant()
    # loaded on use: the CLI starts without it
    from servotune.models.io import load_plant

    G = load_plant(arg)
    if G.dt not in (None, 0):  # loop shaping here is continuous-time (the EHS paper)
        raise ValueError(f"{flag}: {arg} is discrete (dt = {G.dt:g}); robust needs a "
                         f"continuous model (\"dt\": 0): convert it with 'servotune model "
                         f"convert {arg} --to continuous --out MODEL_CT.json'")
    return G


def _weight(arg: str | None, which: int):
    if arg is None:
        return None
    if arg == "ehs":
        # loaded on use: the CLI starts without it
        from servotune.models.hydraulic import ehs_weights

        return ehs_weights()[which - 1]
    return _plant(arg, f"--w{which}")


def _controller_file(K, dt: float, **extra) -> dict:
    d = {"type": "lti", "domain": "continuous", "method": "tustin", "feedback": "negative",
         "dt": dt, "A": np.asarray(K.A, float).tolist(), "B": np.asarray(K.B, float).tolist(),
         "C": np.asarray(K.C, float).tolist(), "D": np.asarray(K.D, float).tolist()}
    d.update(extra)
    return d


def _load_continuous_controller(path: str):
    # loaded on use: the CLI starts without it
    import control as ct

    # loaded on use: the CLI starts without it
    from servotune._checks import read_json_file

    p = Path(path)
    d = read_json_file(p, "controller")
    if not isinstance(d, dict):
        raise ValueError(f"{p}: expected a JSON object")
    if d.get("type") == "lti":
        if d.get("domain") != "continuous":
            raise ValueError(f"{p}: margins need a continuous controller "
                             f"(\"domain\": \"continuous\")")
        if "D" not in d:
            raise ValueError(f"{p}: lti controller: missing key 'D'")
        try:
            K = ct.ss(d.get("A", []), d.get("B", []), d.get("C", []), d["D"])
        except (TypeError, ValueError) as e:
            raise ValueError(f"{p}: lti controller: bad A, B, C, D matrices ({e})") from None
        return -K if d.get("feedback") == "positive" else K
    if d.get("type") not in ("tf", "ss"):
        raise ValueError(f"{p}: --controller: expected a continuous controller (type 'lti', "
                         f"or a 'tf'/'ss' plant-format file), got type {d.get('type')!r}")
    # loaded on use: the CLI starts without it
    from servotune.models.io import plant_from_dict

    return plant_from_dict(d)


def _common(p, *, plant=True):
    if plant:
        p.add_argument("--plant", required=True, help="continuous plant JSON file, or 'ehs' "
                       "(the EHS paper's plant)")
    p.add_argument("--w1", default=None, help="pre-compensator JSON, or 'ehs' (the EHS paper's "
                   "eq. (13)) (default: "
                        "identity)")
    p.add_argument("--w2", default=None, help="post-compensator JSON (default: identity)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robust", help="H-infinity loop shaping: eps_max, ncfsyn, PSO PI, "
                                      "margins (the EHS paper)")
    rs = p.add_subparsers(dest="robust_command", metavar="{eps-max,ncfsyn,structured,"
                          "margin,nugap}", parser_class=type(p))
    pe = rs.add_parser("eps-max", help="optimal stability margin of W2 G W1")
    _common(pe)
    pe.set_defaults(func=run_eps_max)

    pn = rs.add_parser("ncfsyn", help="full-order McFarlane-Glover controller")
    _common(pn)
    pn.add_argument("--factor", type=float, default=1.1, help="gamma / gamma_min, > 1 (default: "
                    "1.1)")
    pn.add_argument("--dt", type=float, default=0.001,
                    help="controller period in s written to the file (default: 0.001)")
    pn.add_argument("--out", required=True, help="controller JSON to write")
    pn.set_defaults(func=run_ncfsyn)

    ps = rs.add_parser("structured", help="fixed-structure controller by PSO (eq. (14))")
    _common(ps)
    ps.add_argument("--structure", default="mimo-pi",
                    choices=["mimo-pi", "diag-pi", "pidf"], help="controller structure "
                             "(default: mimo-pi)")
    ps.add_argument("--pole", type=float, default=0.001, help="PI pole in rad/s, eq. (14) of "
                    "the EHS paper (default: 0.001)")
    ps.add_argument("--bound", type=float, default=60.0, help="search box: every parameter "
                    "within +/- bound (default: 60)")
    ps.add_argument("--particles", type=int, default=500, help="swarm size (default: 500)")
    ps.add_argument("--iterations", type=int, default=100,
                    help="maximum swarm iterations (default: 100)")
    ps.add_argument("--evaluations", type=int, default=50_000, help="total budget of cost "
                    "evaluations (default: 50000)")
    ps.add_argument("--seed", type=int, default=None,
                    help="random seed (default: none, fresh entropy)")
    ps.add_argument("--dt", type=float, default=0.001,
                    help="controller period in s written to the file (default: 0.001)")
    ps.add_argument("--out", required=True, help="controller JSON to write")
    ps.set_defaults(func=run_structured)

    pm = rs.add_parser("margin", help="b(Gs, W1^-1 K W2^-1) of a controller")
    _common(pm)
    pm.add_argument("--controller", required=True, help="continuous controller JSON")
    pm.set_defaults(func=run_margin)

    pg = rs.add_parser("nugap", help="Vinnicombe nu-gap between two plants")
    pg.add_argument("--plant", required=True, help="first continuous plant JSON, or 'ehs'")
    pg.add_argument("--plant2", required=True, help="second continuous plant JSON, or 'ehs'")
    pg.set_defaults(func=run_nugap)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def run_eps_max(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.robust import eps_max, shape_plant

    G = _plant(args.plant)
    W1 = _weight(args.w1, 1)
    Gs = shape_plant(G, W1 if W1 is not None else np.eye(G.ninputs), _weight(args.w2, 2))
    print(f"eps_max = {eps_max(Gs):.6g}")
    return 0


def _check_out(args) -> None:
    # loaded on use: the CLI starts without it
    from servotune._checks import check_output_path, check_positive_float

    check_positive_float("--dt", args.dt)
    check_output_path("--out", args.out)


def run_ncfsyn(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.robust import ncfsyn

    _check_out(args)
    r = ncfsyn(_plant(args.plant), _weight(args.w1, 1), _weight(args.w2, 2),
               factor=args.factor)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_controller_file(r.K, args.dt, eps=r.eps, gamma=r.gamma,
                                               eps_max=r.eps_max, order=r.order),
                              indent=2) + "\n")
    print(r.summary())
    print(f"wrote {out}")
    return 0


def run_structured(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.robust import MIMOPI, PIDF, DecentralizedPI, loopsyn_structured

    _check_out(args)
    G = _plant(args.plant)
    if args.structure == "mimo-pi":
        st = MIMOPI(G.ninputs, G.noutputs, pole=args.pole)
    elif args.structure == "diag-pi":
        st = DecentralizedPI(G.ninputs, pole=args.pole)
    else:
        st = PIDF(G.ninputs, pole=args.pole)
    if args.bound <= 0:
        raise ValueError(f"--bound: expected > 0, got {args.bound}")
    r = loopsyn_structured(G, _weight(args.w1, 1), _weight(args.w2, 2), st,
                           [(-args.bound, args.bound)] * st.n_params,
                           n_particles=args.particles, max_iter=args.iterations,
                           max_evaluations=args.evaluations, seed=args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(_controller_file(
        r.K, args.dt, eps=r.eps, params=[float(v) for v in r.x],
        structure=args.structure, evaluations=r.nfev), indent=2) + "\n")
    print(r.summary())
    print(f"wrote {out}")
    return 0


def run_margin(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.robust import shaped_margin

    G = _plant(args.plant)
    W1 = _weight(args.w1, 1)
    b = shaped_margin(G, _load_continuous_controller(args.controller),
                      W1 if W1 is not None else np.eye(G.ninputs), _weight(args.w2, 2))
    print(f"b = {b:.6g}" + ("  (closed loop unstable)" if b == 0 else ""))
    return 0


def run_nugap(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it
    from servotune.robust import nugap

    print(f"nu-gap = {nugap(_plant(args.plant), _plant(args.plant2, '--plant2')):.6g}")
    return 0
