"""``servotune rig``: the virtual servo-pneumatic rig (serve, record, info).

- ``rig serve``: the rig model as a real-time UDP server (:mod:`servotune.hil.rig.server`).
- ``rig record``: identification data from the virtual rig (in-process, as fast as the
  CPU allows) or from a rig server (``udp://host:port``, in real time), written as CSV
  with columns ``t, u, u_volts, y, y_volts, e`` for ``servotune identify --u u --y y
  --t t``.
- ``rig info``: every parameter with unit and source, and the linearization at
  mid-stroke next to the pneumatic thesis' identified model (sec. 5.5).

The excitation of ``rig record`` (the pneumatic thesis' sec. 5.3 ran the rig "open loop"; an
open-loop cylinder is an integrator and drifts into a stop within a second): a low-gain
proportional loop holds the piston around the reference (mid-stroke), and the excitation
signal ``e`` is added to the valve command::

    u_volts[k] = 5 V + kp (r - y[k]) + e[k],   u[k] = u_volts[k] - 5 V

The recorded ``u`` is the valve deviation actually applied, so ``u -> y`` is the plant's
input-output pair (closed-loop data: the sensor noise also reaches ``u`` through ``kp``;
with the default ``kp`` = 0.5 V/cm the noise part of ``u`` is 0.6 mV rms against a 0.5 V
excitation, so the ARX bias is negligible).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from servotune._checks import (
    check_finite_float,
    check_output_path,
)
from servotune.hil.rig.server import add_arguments, serve_args
from servotune.signals import crest_factor

__all__ = ["register"]

#: the excitation signals of ``rig record`` (servotune.hil.record.SIGNALS, kept here so the
#: parser does not import the recorder and its plant at start-up)
SIGNALS = ("prbs", "multisine", "chirp", "steps")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="virtual servo-pneumatic rig: serve, record, info")
    rs = p.add_subparsers(dest="rig_command", metavar="ACTION", parser_class=type(p))

    ps = rs.add_parser("serve", help="run the rig model as a real-time UDP server")
    add_arguments(ps)
    ps.set_defaults(func=_serve)

    pr = rs.add_parser("record", help="record identification data (CSV)")
    pr.add_argument("--rig", default="virtual",
                    help="virtual or udp://HOST:PORT[?mode=request] (default: virtual)")
    pr.add_argument("--signal", default="prbs", choices=SIGNALS,
                    help="excitation: PRBS, periodic Schroeder multisine (for identify --method "
                         "frf --period), logarithmic chirp, or random steps (default: prbs)")
    pr.add_argument("--band", default=None, metavar="LO,HI",
                    help="multisine/chirp band in Hz (default: 0.1,20)")
    pr.add_argument("--period", type=float, default=None,
                    help="multisine period in s, the frequency resolution is 1/period; chirp: "
                         "one sweep (default: 10 s or the record, whichever is shorter)")
    pr.add_argument("--duration", type=float, default=20.0, help="record length in s (default: 20)")
    pr.add_argument("--dt", type=float, default=0.001, help="sampling period in s (default: 0.001)")
    pr.add_argument("--amplitude", type=float, default=0.5,
                    help="excitation amplitude in V of valve deviation (default: 0.5)")
    pr.add_argument("--kp", type=float, default=0.5,
                    help="stabilizing P gain in V/cm (default: 0.5)")
    pr.add_argument("--reference", type=float, default=5.0, help="held position in cm (default: 5)")
    pr.add_argument("--hold", type=float, default=None,
                    help="PRBS bit / shortest step length in s (default: 0.02 for prbs, 0.2 "
                         "otherwise)")
    pr.add_argument("--settle", type=float, default=1.0, help="loop-only lead-in in s (default: 1)")
    pr.add_argument("--seed", type=int, default=0, help="excitation and noise seed (default: 0)")
    pr.add_argument("--params", default=None,
                    help="virtual rig parameter JSON (default: the built-in rig)")
    pr.add_argument("--no-reset", action="store_true", help="do not reset the rig first")
    pr.add_argument("--plot", default=None, help="also save a figure, PNG/PDF (default: no figure)")
    pr.add_argument("--log", default=None,
                    help="also write the loop's run log, .csv or .parquet, with the columns of "
                         "hil run (default: none)")
    pr.add_argument("--overwrite", action="store_true",
                    help="replace an existing --log file (default: refuse)")
    pr.add_argument("--link-timeout", type=float, default=0.05, metavar="S",
                    help="end the record when a udp rig is silent for longer, in s (default: "
                         "0.05)")
    pr.add_argument("--out", required=True, help="CSV file to write")
    pr.set_defaults(func=_record)

    pi = rs.add_parser("info", help="parameters and linearization of the virtual rig")
    pi.add_argument("--params", default=None,
                    help="rig parameter JSON (default: the built-in rig)")
    pi.add_argument("--position", type=float, default=5.0, help="rest position in cm (default: 5)")
    pi.add_argument("--write-params", default=None, help="write the parameters as JSON "
                    "(default: not written)")
    pi.add_argument("--plot", default=None, help="save the Bode comparison figure (default: no "
                    "figure)")
    pi.set_defaults(func=_info)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _serve(args: argparse.Namespace) -> int:
    serve_args(args)
    return 0


def _record(args: argparse.Namespace) -> int:
    out = check_output_path("--out", args.out, mkdir=False)
    if args.plot:
        check_output_path("--plot", args.plot, figure=True)
    if args.log:
        check_output_path("--log", args.log)
        if not args.overwrite and Path(args.log).exists():
            raise ValueError(f"--log: {args.log} exists; pass --overwrite to replace it")
    from servotune.hil.record import record  # the recorder and its plant load on use only

    band = _band(args.band)
    # no rig server, a guard trip or a link lost mid-record: ValueError, one line, exit 2
    res = record(args.rig, args.signal, args.duration, dt=args.dt,
                 amplitude=args.amplitude, kp=args.kp, reference=args.reference,
                 hold=args.hold, settle=args.settle, seed=args.seed,
                 params=args.params, reset=not args.no_reset, log=args.log,
                 link_timeout=args.link_timeout, band=band, period=args.period)
    res.to_csv(out)
    print(res.summary())
    if args.signal in ("multisine", "chirp"):
        lo, hi = band or (0.1, min(20.0, 0.2 / args.dt))
        per = (min(10.0, args.duration) if args.period is None else args.period) \
            if args.signal == "multisine" or args.period is not None else None
        print(f"excitation band {lo:g} .. {hi:g} Hz" + (f", period {per:g} s" if per else "")
              + f", crest factor {crest_factor(res.e):.2f}")
    print(f"wrote {out} (columns t,u,u_volts,y,y_volts,e; for servotune identify: "
          "--u u --y y --t t)")
    if res.log_path:
        print(f"run log {res.log_path}")
    if args.plot:
        import matplotlib  # matplotlib loads only when a figure is written

        matplotlib.use("Agg")
        res.plot().savefig(args.plot, dpi=120)
    return 0


def _band(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--band: expected LO,HI in Hz (e.g. 0.1,20), got {text!r}") from None
    return lo, hi


def _info(args: argparse.Namespace) -> int:
    # loaded on use: the rig model brings numba, and the parser starts without it
    from servotune.models.pneumatic import PneumaticRig, RigParams

    if args.write_params:
        check_output_path("--write-params", args.write_params)
    if args.plot:
        check_output_path("--plot", args.plot, figure=True)
    params = RigParams.load(args.params) if args.params else RigParams()
    stroke_cm = 100.0 * params.cylinder.stroke
    pos = check_finite_float("--position", args.position)
    if not 0.0 < pos < stroke_cm:
        raise ValueError(f"--position: expected a position inside the stroke (0, "
                         f"{stroke_cm:g}) cm, got {pos:g}")
    rig = PneumaticRig(params, seed=0)
    print(params.describe())
    lin = rig.linearize(args.position / 100.0, dt=0.001)
    print()
    print(lin.summary())
    for f, z in lin.modes():
        print(f"  mode {f:8.3f} Hz, damping {z:.3f}")
    if args.write_params:
        params.save(args.write_params)
    if args.plot:
        import matplotlib  # matplotlib loads only when a figure is written

        matplotlib.use("Agg")
        lin.plot().savefig(args.plot, dpi=120)
    return 0
