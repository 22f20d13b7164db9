"""``servotune workbench``: a long-running HIL session driven from a page in the browser.

The loop holds the start position until told otherwise; the page (and its JSON API) sets
set-points, plays profiles, edits gains, swaps controller files of the session directory,
records logs and latches an E-stop. Ctrl-C stops the loop safely (safe state, logs closed),
exit code as ``hil run`` (0 stopped from the page, 3 safety fault, 130 Ctrl-C, 143 SIGTERM).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("workbench", help="live HIL session in the browser: scope, gains, "
                       "profiles, recordings, E-stop")
    p.add_argument("--rig", default="virtual",
                   help="virtual | udp://HOST:PORT[?mode=request] | nidaqmx:DEV/aiN,DEV/aoN "
                        "(default virtual, in real time)")
    p.add_argument("--controller", required=True,
                   help="controller JSON to start with (pid, cascade, lti)")
    p.add_argument("--dir", default=".", metavar="SESSION_DIR",
                   help="session directory: controller files and reference CSVs the page "
                        "may load, recordings written there (default: the current directory)")
    p.add_argument("--port", type=int, default=8765,
                   help="HTTP port of the page (default 8765; 0 picks a free one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; any other warns: the page "
                        "drives the rig)")
    p.add_argument("--rate", type=float, default=None,
                   help="loop rate in Hz (default 1/controller dt)")
    p.add_argument("--safety", metavar="JSON", help="safety limits (SafetyConfig keys)")
    p.add_argument("--calibration", metavar="GAIN,OFFSET[,VMIN,VMAX]", default=None,
                   help="sensor volts -> cm of a udp/nidaqmx rig (as for hil run)")
    p.add_argument("--seed", type=int, default=0, help="virtual rig sensor-noise seed")
    p.add_argument("--position", type=float, default=5.0,
                   help="virtual rig: start position of the piston in cm (default 5)")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, pinned CPU, GC off (warns where not permitted)")
    p.set_defaults(func=cmd_workbench)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"servotune: warning: {message}", file=sys.stderr, flush=True)


def cmd_workbench(args: argparse.Namespace) -> int:
    # loaded on use: the CLI starts without it (aiohttp is an optional extra)
    from servotune.web import require_web

    require_web()  # before anything else: the message names the extra
    # loaded on use: the CLI starts without it (aiohttp is an optional extra)
    from servotune._checks import check_finite_float, check_positive_float, check_positive_int
    from servotune.commands.hil import _check_gains, _check_one_output, _parse_calibration
    from servotune.hil.safety import SafetyConfig

    # the cheap checks first: loading a controller imports the control libraries
    session_dir = Path(args.dir)
    if not session_dir.is_dir():
        raise ValueError(f"--dir: {session_dir} is not a directory")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0 to 65535, got {args.port}")
    check_positive_int("--seed", args.seed, minimum=0)
    safety = SafetyConfig()
    if args.safety:
        # loaded on use: the CLI starts without it (aiohttp is an optional extra)
        from servotune._checks import read_json_file

        safety = SafetyConfig.from_dict(read_json_file(args.safety, "safety"))
    pos = check_finite_float("--position", args.position)
    if (safety.y_min is not None and pos < safety.y_min) or \
            (safety.y_max is not None and pos > safety.y_max):
        raise ValueError(f"--position: {pos:g} cm is outside the soft limits "
                         f"[{safety.y_min:g}, {safety.y_max:g}]")
    # loaded on use: the CLI starts without it (aiohttp is an optional extra)
    from servotune.controllers.base import load_controller
    from servotune.hil.io import open_backend, parse_spec
    from servotune.hil.runner import EXIT_CODES
    from servotune.web.session import WorkbenchSession

    controller = load_controller(args.controller)
    _check_gains(controller, args.controller)
    _check_one_output(controller, args.controller)
    rate = (check_positive_float("--rate", args.rate) if args.rate is not None
            else 1.0 / controller.dt)
    kind, _ = parse_spec(args.rig)
    kw: dict = {}
    reference = None  # hold the first measured position
    if kind == "virtual":
        if args.calibration:
            raise ValueError("--calibration: the virtual rig has its own (RIG_CALIBRATION)")
        kw = {"seed": args.seed, "mode": "realtime", "position": pos / 100.0}
        reference = pos
    else:
        # loaded on use: the CLI starts without it (aiohttp is an optional extra)
        from servotune.models.pneumatic import RIG_CALIBRATION

        kw["calibration"] = (_parse_calibration(args.calibration) if args.calibration
                             else RIG_CALIBRATION)
    backend = open_backend(args.rig, rate_hz=rate, **kw)
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        session = WorkbenchSession(controller, backend, reference=reference, rate_hz=rate,
                                   safety=safety, session_dir=session_dir, host=args.host,
                                   port=args.port,
                                   engine_kw={"realtime_mode": True} if args.realtime else None)
        try:
            url = session.start_web()
            print(f"workbench: {url}", file=sys.stderr, flush=True)
            end = session.run()
        finally:
            session.close()
    reason = getattr(end, "exit_reason", "stopped")
    fault = getattr(end, "fault", None)
    print(f"workbench: {reason}" + (f" ({fault})" if fault else "") +
          f"; {getattr(end, 'samples', 0)} ticks, {getattr(end, 'missed', 0)} missed")
    return EXIT_CODES.get(reason, 0)
