"""``servotune hil``: run a controller file against a rig in real time, compare with simulation.

``hil run`` writes the log (CSV or Parquet), ``<log stem>.summary.json`` and, with
``--ident``, ``<log stem>.rls.json``, prints the summary and exits with the run's exit code
(0 completed, 3 safety fault, 130 Ctrl-C, 143 SIGTERM). ``hil compare`` simulates a logged
run off-line and prints Table 5.7 of the pneumatic thesis for both.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from servotune._checks import (
    check_output_path,
    check_positive_float,
    check_positive_int,
    read_json_file,
)

PROFILES = ("step", "ramp", "speed", "multi-speed")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="run a controller in the loop with a rig; compare with "
                       "simulation")
    hs = p.add_subparsers(dest="hil_command", metavar="{run,compare}",
                          parser_class=type(p))

    r = hs.add_parser("run", help="run a controller file against a rig in real time")
    r.add_argument("--rig", default="virtual",
                   help="virtual | udp://HOST:PORT[?mode=request] | nidaqmx:DEV/aiN,DEV/aoN "
                        "(default virtual; UDP samples are pushed by the server unless "
                        "?mode=request)")
    r.add_argument("--controller", required=True, help="controller JSON (pid, cascade, lti)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--profile", choices=PROFILES, default="step",
                   help="reference profile (default step)")
    g.add_argument("--reference", metavar="CSV",
                   help="reference from a log/CSV with columns t (s) and r (cm) instead of a "
                        "profile (default: use --profile)")
    r.add_argument("--duration", type=float, default=None,
                   help="seconds (default 10, or the length of --reference)")
    r.add_argument("--rate", type=float, default=None,
                   help="loop rate in Hz (default 1/controller dt)")
    r.add_argument("--disturbance", default=None, metavar="SPEC",
                   help="load disturbance at the valve: step:AMP@T or pulse:AMP@T:WIDTH "
                   "(volts, seconds) (default: none)")
    r.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, pinned CPU, GC off (warns where not permitted)")
    r.add_argument("--fast", action="store_true",
                   help="virtual rig only: lockstep, simulated clock, as fast as possible")
    r.add_argument("--calibration", metavar="GAIN,OFFSET[,VMIN,VMAX]", default=None,
                   help="sensor volts -> cm of a udp/nidaqmx rig, cm = GAIN V + OFFSET, "
                   "readings outside [VMIN, VMAX] V are a sensor fault (default: the "
                   "pneumatic thesis rig's potentiometer, RIG_CALIBRATION)")
    r.add_argument("--seed", type=int, default=0,
                   help="virtual rig sensor-noise seed (default 0)")
    r.add_argument("--log", default="run.csv", help="log file, .csv or .parquet (default "
                   "run.csv)")
    r.add_argument("--safety", metavar="JSON", help="safety limits (SafetyConfig keys) "
                   "(default: the built-in limits)")
    r.add_argument("--link-timeout", type=float, default=None, metavar="S",
                   help="a rig link silent for longer than this, in s, is a link_lost fault "
                        "(default: 0.05, riding through stalls; about 0.01 on real hardware)")
    r.add_argument("--ident", metavar="NA,NB[,NK]", default=None,
                   help="on-line RLS identification of ARX(na, nb, nk) from (u, y) (default: "
                        "off)")
    r.add_argument("--forgetting", type=float, default=1.0,
                   help="RLS forgetting factor (default: 1.0, no forgetting)")
    r.add_argument("--compare-plant", metavar="PLANT", default=None,
                   help="after the run, simulate it off-line on PLANT (virtual or a plant "
                   "JSON) and print Table 5.7 side by side (default: no comparison)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing log, summary or RLS model of an earlier run "
                        "(default: refuse)")
    r.add_argument("--plot", metavar="PNG",
                   help="write a figure of the run (default: no figure)")
    r.add_argument("--scope", metavar="[HOST:]PORT", default=None,
                   help="live page of the run (scope, gains, E-stop) at http://HOST:PORT "
                        "(default host 127.0.0.1; needs servotune[web]; default: none)")
    st = r.add_mutually_exclusive_group()
    st.add_argument("--status", dest="status", action="store_true", default=None,
                    help="live status line (default: when stderr is a terminal)")
    st.add_argument("--no-status", dest="status", action="store_false")
    r.set_defaults(func=cmd_run)

    c = hs.add_parser("compare", help="simulate a logged run off-line, Table 5.7 side by side")
    c.add_argument("log", help="run log (.csv or .parquet)")
    c.add_argument("--controller", required=True, help="the controller JSON of the run")
    c.add_argument("--plant", default="virtual",
                   help="virtual (the rig model) or a plant JSON (default virtual)")
    c.add_argument("--seed", type=int, default=None,
                   help="virtual rig noise seed (default: the run's, from its summary)")
    c.add_argument("--plot", metavar="PNG", help="write the comparison figure (default: no figure)")
    c.set_defaults(func=cmd_compare)
    p.set_defaults(func=lambda args: _no_sub(p))


def _no_sub(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def _parse_ident(spec: str, dt: float, forgetting: float):
    # loaded on use: the parser starts without the library (start-up)
    from servotune.ident import RLS

    try:
        orders = [int(x) for x in spec.split(",")]
    except ValueError:
        orders = []
    if len(orders) not in (2, 3):
        raise ValueError(f"--ident: expected NA,NB or NA,NB,NK (integers), got {spec!r}")
    na, nb = orders[:2]
    nk = orders[2] if len(orders) == 3 else 1
    return RLS(na, nb, nk, forgetting, dt=dt)


def _parse_calibration(spec: str):
    # loaded on use: the parser starts without the library (start-up)
    from servotune.hil.io.base import Calibration

    try:
        vals = [float(x) for x in spec.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 4) or not all(map(math.isfinite, vals)) or vals[0] == 0:
        raise ValueError(f"--calibration: expected GAIN,OFFSET or GAIN,OFFSET,VMIN,VMAX "
                         f"(numbers, GAIN != 0), got {spec!r}")
    if len(vals) == 4 and vals[2] >= vals[3]:
        raise ValueError(f"--calibration: expected VMIN < VMAX, got {spec!r}")
    lo, hi = (vals[2], vals[3]) if len(vals) == 4 else (-10.0, 10.0)
    return Calibration(gain=vals[0], offset=vals[1], v_min=lo, v_max=hi, unit="cm")


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"servotune: warning: {message}", file=sys.stderr, flush=True)


def _status_printer(stream):
    tty = stream.isatty()

    def show(t, r, y, u, late):
        line = (f"t {t:8.3f} s  r {r:8.4f}  y {y:8.4f}  u {u:+8.4f} V  "
                f"late {late * 1e6:7.1f} us")
        stream.write(("\r" + line) if tty else line + "\n")
        stream.flush()

    return show


def _load_plant_arg(spec: str):
    if spec == "virtual":
        return "virtual"
    # loaded on use: the parser starts without the library (start-up)
    from servotune.models.io import load_plant

    return load_plant(spec)


def cmd_run(args: argparse.Namespace) -> int:
    # loaded on use: the parser starts without the library (start-up)
    from servotune.controllers.base import load_controller
    from servotune.hil.io import parse_spec
    from servotune.hil.runner import compare, read_log_columns, run_profile
    from servotune.hil.safety import SafetyConfig

    # every input is checked here, before the first tick: nothing fails after the run
    controller = load_controller(args.controller)
    _check_gains(controller, args.controller)
    _check_one_output(controller, args.controller)
    rate = (check_positive_float("--rate", args.rate) if args.rate is not None
            else 1.0 / controller.dt)
    check_output_path("--log", args.log)
    if args.plot:
        check_output_path("--plot", args.plot, figure=True)
    _refuse_existing(args.log, args.ident is not None, args.overwrite)
    kind, _ = parse_spec(args.rig)
    if args.fast and kind != "virtual":
        raise ValueError("--fast: only with --rig virtual (a real rig runs in real time)")
    if args.duration is not None:
        check_positive_float("--duration", args.duration)
    check_positive_int("--seed", args.seed, minimum=0)
    if args.reference:
        cols = read_log_columns_tr(args.reference)
        profile = (cols["t"], cols["r"])
        duration = args.duration if args.duration is not None else float(cols["t"][-1])
    else:
        profile = args.profile
        duration = args.duration if args.duration is not None else 10.0
    safety = None
    if args.safety:
        safety = SafetyConfig.from_dict(read_json_file(args.safety, "safety"))
    if args.link_timeout is not None:  # wins over the safety file's link_timeout
        lt = check_positive_float("--link-timeout", args.link_timeout)
        safety = replace(safety or SafetyConfig(), link_timeout=lt,
                         link_lost_periods=None)
    if args.calibration and kind == "virtual":
        raise ValueError("--calibration: the virtual rig has its own (RIG_CALIBRATION)")
    calibration = None
    if kind != "virtual":
        # loaded on use: the rig model brings numba, and the parser starts without it
        from servotune.models.pneumatic import RIG_CALIBRATION

        calibration = (_parse_calibration(args.calibration) if args.calibration
                       else RIG_CALIBRATION)
    plant = _load_plant_arg(args.compare_plant) if args.compare_plant else None
    ident = _parse_ident(args.ident, 1.0 / rate, args.forgetting) if args.ident else None
    show = args.status if args.status is not None else sys.stderr.isatty()
    info = {"rig": args.rig, "profile": None if args.reference else args.profile,
            "reference_file": args.reference, "controller_file": str(args.controller)}
    with warnings.catch_warnings():
        # "--realtime: SCHED_FIFO not granted ..." as one line, when it happens
        warnings.showwarning = _one_line_warning
        page = None
        if args.scope:  # the live page: its observers and command channel join the run
            # loaded on use: only --scope needs the live page (start-up)
            from servotune.web.session import open_scope

            page = open_scope(args.scope, controller, rate_hz=rate, safety=safety)
        try:
            result = run_profile(controller, profile, duration=duration, rig=args.rig,
                                 fast=args.fast, seed=args.seed, rate_hz=rate,
                                 calibration=calibration, safety=safety, log=args.log,
                                 online_ident=ident, disturbance=args.disturbance,
                                 realtime_mode=args.realtime,
                                 status=_status_printer(sys.stderr) if show else None,
                                 info=info, **({"observers": page.observers,
                                                "commands": page.channel} if page else {}))
        finally:
            if page is not None:
                page.close()
    if show and sys.stderr.isatty():
        sys.stderr.write("\n")
    print(result.summary())
    if args.plot:
        _save(result.plot(), args.plot)
    if plant is not None and result.log_path is not None:
        position = result.info.get("rig_position_m")
        cmp = compare(read_log_columns(result.log_path), controller, plant,
                      seed=args.seed if kind == "virtual" else None,
                      rig_kw={"position": position} if kind == "virtual" else None,
                      safe_volts=result.info["safe_volts"],
                      v_min=result.info["safety"]["v_min"], v_max=result.info["safety"]["v_max"])
        print(cmp.summary())
    if result.fault is not None:
        print(f"servotune: hil run stopped: {result.fault}", file=sys.stderr)
    return result.exit_code


def _refuse_existing(log: str, ident: bool, overwrite: bool) -> None:
    """An earlier run's log, summary or RLS model is replaced only with ``--overwrite``."""
    # loaded on use: the parser starts without the library (start-up)
    from servotune.hil.log import summary_path_for

    if overwrite:
        return
    p = Path(log)
    paths = [("--log", p), ("--log", summary_path_for(p))]
    if ident:
        paths.append(("--ident", p.with_name(p.stem + ".rls.json")))
    for opt, q in paths:
        if q.exists():
            raise ValueError(f"{opt}: {q} exists (an earlier run); pass --overwrite to "
                             "replace it")


def _check_one_output(controller, path) -> None:
    n_out = getattr(controller, "n_outputs", 1)
    if n_out != 1:
        raise ValueError(f"--controller: {path} has {n_out} outputs; the rig has one valve "
                         f"(expected a single-output controller)")


def _check_gains(controller, path) -> None:
    """Negative PID gains are positive feedback on the rig (more valve volts, piston out)."""
    # loaded on use: the parser starts without the library (start-up)
    from servotune.controllers import PID, CascadePID

    loops = ([("", controller)] if isinstance(controller, PID) else
             [("outer ", controller.outer), ("inner ", controller.inner)]
             if isinstance(controller, CascadePID) else [])
    for where, pid in loops:
        for name in ("kp", "ki", "kd"):
            if getattr(pid, name) < 0:
                raise ValueError(f"--controller: {path}: {where}{name} = {getattr(pid, name):g}; "
                                 f"expected >= 0 (a negative gain is positive feedback on "
                                 f"the rig)")


def read_log_columns_tr(path: str) -> dict[str, np.ndarray]:
    # loaded on use: the parser starts without the library (start-up)
    from servotune.hil.log import read_log

    cols = read_log(path)
    if "t" not in cols or "r" not in cols:
        raise ValueError(f"{path}: --reference needs columns t and r")
    if cols["t"].size < 2:
        raise ValueError(f"{path}: --reference needs at least 2 samples")
    bad = np.flatnonzero(~(np.diff(cols["t"]) > 0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{path}: --reference: column t must increase, got t = "
                         f"{cols['t'][i]:g} then {cols['t'][i + 1]:g} (samples {i}, {i + 1})")
    return cols


def cmd_compare(args: argparse.Namespace) -> int:
    # loaded on use: the parser starts without the library (start-up)
    from servotune.controllers.base import load_controller
    from servotune.hil.log import read_summary, summary_path_for
    from servotune.hil.runner import compare

    controller = load_controller(args.controller)
    _check_one_output(controller, args.controller)
    seed = None if args.seed is None else check_positive_int("--seed", args.seed, minimum=0)
    if args.plot:
        check_output_path("--plot", args.plot, figure=True)
    safe, v_min, v_max = 5.0, 0.0, 10.0
    rig_kw = None
    sp = summary_path_for(args.log)
    if sp.is_file():
        s = read_summary(sp)
        if seed is None:
            seed = s.get("rig_seed")
        if s.get("rig_position_m") is not None:
            rig_kw = {"position": s["rig_position_m"]}
        safe = s.get("safe_volts", safe)
        v_min = s.get("safety", {}).get("v_min", v_min)
        v_max = s.get("safety", {}).get("v_max", v_max)
    cmp = compare(args.log, controller, _load_plant_arg(args.plant), seed=seed,
                  rig_kw=rig_kw, safe_volts=safe, v_min=v_min, v_max=v_max)
    print(cmp.summary())
    if args.plot:
        _save(cmp.plot(), args.plot)
    return 0


def _save(fig, path: str) -> None:
    import matplotlib.pyplot as plt  # matplotlib loads only when a figure is written

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
